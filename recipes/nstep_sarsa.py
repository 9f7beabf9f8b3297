"""n-step SARSA: update towards the n-step return, bootstrapping n steps ahead (lecture 000, Sutton & Barto §7.2).

    q_t^(n) = R_{t+1} + γ R_{t+2} + … + γ^{n−1} R_{t+n} + γ^n Q(S_{t+n}, A_{t+n})
    Q(S_t, A_t) ← Q(S_t, A_t) + α [q_t^(n) − Q(S_t, A_t)]

Each pair is updated n steps after it was visited (at episode ends the last pairs are updated with
returns cut at the end); n = 1 is SARSA and n = ∞ Monte-Carlo control::

    python -m recipes nstep_sarsa --task windy-gridworld --n-steps 4
"""


from __future__ import annotations

import dataclasses

from components.io import RunDir, TDControlConfig, parse_config
from components.io.reporting import report_control
from components.loops import seed_everything
from components.loops.online import OnlineProgress
from components.loops.tabular_control import build_fused_control, build_tabular_control, train_tabular_control


@dataclasses.dataclass
class Config(TDControlConfig):
    """n-step SARSA (or n-step Expected SARSA / Q-learning with --bootstrap)."""

    n_steps: int = 4
    alpha: float = 0.2
    episodes: int = 30
    """Budget: episodes per run (fewer than SARSA's default: each step also updates the pair n steps back)."""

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


def main(argv: list[str] | None = None) -> dict:
    """Run the recipe with command-line arguments ``argv`` (default: ``sys.argv[1:]``); returns the summary."""
    config = parse_config(Config, argv)
    seed_everything(config.seed)
    with RunDir.create("nstep_sarsa", config) as run_dir:
        agent, fused = build(config)
        stats, q_table, tracker = train(config, agent, fused, run_dir)
        return run_dir.write_summary(**report(config, run_dir, agent, stats, q_table, tracker))


if __name__ == "__main__":
    main()
