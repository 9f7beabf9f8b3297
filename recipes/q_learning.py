"""Q-learning: off-policy TD control, bootstrapping from the greedy action (lecture 000, Sutton & Barto §6.5).

    Q(S, A) ← Q(S, A) + α [R + γ max_a Q(S', a) − Q(S, A)]

By default it runs the notes' cliff-walking comparison (Example 6.6) on a small budget (30 episodes);
`--preset book` runs it at full size (20 runs x 500 episodes): Q-learning learns the optimal path along
the cliff edge but, exploring with ε = 0.1, falls off now and then, so its online return is worse than
SARSA's safer path; Expected SARSA does better than both. `--no-compare` trains Q-learning alone::

    python -m recipes q_learning                        # the comparison, 10 runs x 30 episodes
    python -m recipes q_learning --preset book          # the comparison at full size
    python -m recipes q_learning --no-compare --episodes 500
"""


from __future__ import annotations

import dataclasses
from typing import ClassVar

from components.io import Preset, RunDir, TDControlConfig, parse_config
from components.io.reporting import compare_bootstraps, report_control
from components.objectives import BOOTSTRAPS
from components.loops import seed_everything
from components.loops.online import OnlineProgress
from components.loops.tabular_control import build_fused_control, build_tabular_control, train_tabular_control


@dataclasses.dataclass
class Config(TDControlConfig):
    """Q-learning, and by default its comparison with SARSA and Expected SARSA on cliff walking."""

    PRESETS: ClassVar[dict[str, Preset]] = {
        "book": Preset(("--task", "cliff-walking", "--episodes", "500", "--runs", "20"),
                       "S&B Example 6.6: SARSA, Q-learning and Expected SARSA on cliff walking, 20 runs x 500 episodes"),
    }

    task: str = "cliff-walking"
    bootstrap: str = "q_learning"
    episodes: int = 30
    runs: int = 10
    compare: bool = True
    """Also train SARSA and Expected SARSA with the same settings and plot the three together."""

def build(config: Config):
    """The agent (env, Q-table, ε-greedy actor, loss, SGD optimizer) and, with --engine fused, the compiled engine."""
    agent = build_tabular_control(config.task, config.runs, seed=config.seed, bootstrap=config.bootstrap,
                                  n_steps=config.n_steps, alpha=config.alpha, epsilon=config.epsilon, init=config.init,
                                  gamma=config.gamma, state_bins=config.state_bins, action_bins=config.action_bins,
                                  action_repeat=config.action_repeat)
    fused = None
    if config.engine == "fused":
        fused = build_fused_control(config.task, config.runs, seed=config.seed, bootstrap=config.bootstrap,
                                    alpha=config.alpha, epsilon=config.epsilon, init=config.init, gamma=config.gamma)
    return agent, fused


def train(config: Config, agent, fused, run_dir: RunDir):
    """``config.episodes`` episodes per run; curve rows, progress and Q-table checkpoints go to the run folder
    as the runs go (a stopped run keeps them). Returns ``(stats, q_table, tracker)``."""
    bar = run_dir.progress(total=config.episodes, desc=f"{config.bootstrap} episodes", unit="ep")
    tracker = OnlineProgress(run_dir, env_steps_per_step=config.runs * config.action_repeat)
    stats, q_table = train_tabular_control(agent, config.episodes, n_steps=config.n_steps, max_steps=config.max_steps,
                                           progress=bar, tracker=tracker, fused=fused)
    return stats, q_table, tracker


def report(config: Config, run_dir: RunDir, agent, stats, q_table, tracker) -> dict:
    """Curves, run 0's greedy policy and the summary numbers (see report_control)."""
    label = config.bootstrap if config.n_steps == 1 else f"{config.n_steps}-step {config.bootstrap}"
    summary = report_control(run_dir, stats, q_table, label, task=config.task, alpha=config.alpha,
                             epsilon=config.epsilon, seed=config.seed, init=config.init,
                             action_repeat=config.action_repeat, env=agent.env, actor=agent.actor,
                             curve=tracker.curve, video=config.video)
    return dict(summary, bootstrap=config.bootstrap, n_steps=config.n_steps)


def compare(config: Config, run_dir: RunDir) -> dict:
    """Train one batch per bootstrap (sarsa, expected_sarsa, q_learning) with the same settings; the
    comparison's figure and summary numbers (see compare_bootstraps)."""
    def learn(bootstrap, progress, tracker):
        variant = dataclasses.replace(config, bootstrap=bootstrap)
        agent, fused = build(variant)
        stats, q_table = train_tabular_control(agent, config.episodes, n_steps=config.n_steps,
                                               max_steps=config.max_steps, progress=progress, tracker=tracker,
                                               fused=fused)
        return stats, q_table, agent.env, agent.actor

    return compare_bootstraps(run_dir, learn, BOOTSTRAPS, task=config.task, runs=config.runs, episodes=config.episodes,
                              alpha=config.alpha, epsilon=config.epsilon, seed=config.seed, init=config.init,
                              video=config.video)


def main(argv: list[str] | None = None) -> dict:
    """Run the recipe with command-line arguments ``argv`` (default: ``sys.argv[1:]``); returns the summary."""
    config = parse_config(Config, argv)
    seed_everything(config.seed)
    with RunDir.create("q_learning", config) as run_dir:
        if config.compare:
            return run_dir.write_summary(**compare(config, run_dir))
        agent, fused = build(config)
        stats, q_table, tracker = train(config, agent, fused, run_dir)
        return run_dir.write_summary(**report(config, run_dir, agent, stats, q_table, tracker))


if __name__ == "__main__":
    main()
