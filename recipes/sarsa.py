"""SARSA: on-policy TD control with an ε-greedy policy (lecture 000, Sutton & Barto §6.4).

After every step the visited pair moves towards the SARSA target, the reward plus the value of the
action actually chosen next::

    Q(S, A) ← Q(S, A) + α [R + γ Q(S', A') − Q(S, A)]

`--bootstrap expected_sarsa` or `q_learning` swaps the bootstrap value for Σ π(a|S') Q(S', a) or
max_a Q(S', a); `--n-steps n` uses the n-step return. `--runs N` trains N independent agents in one
batched run; the plots show their mean and standard error::

    python -m recipes sarsa --task windy-gridworld --episodes 170 --runs 10

`--engine fused` runs the same one-step algorithm on a finite MDP through the compiled engine
(:class:`~components.loops.fused_control.FusedTabularControl`): a minute to compile, then about 10x a
plain-Python loop, for experiments with thousands of runs::

    python -m recipes q_learning --engine fused --runs 10000 --episodes 500 --no-compare
"""

from __future__ import annotations

import dataclasses
from typing import ClassVar

from components.io import Preset, RunDir, TDControlConfig, parse_config
from components.io.reporting import report_control
from components.loops import seed_everything
from components.loops.online import OnlineProgress
from components.loops.tabular_control import build_fused_control, build_tabular_control, train_tabular_control


@dataclasses.dataclass
class Config(TDControlConfig):
    """Tabular TD control (SARSA, Expected SARSA, Q-learning; one-step or n-step) with ε-greedy exploration."""

    PRESETS: ClassVar[dict[str, Preset]] = {
        "book": Preset(("--task", "windy-gridworld", "--episodes", "170", "--runs", "10"),
                       "S&B Example 6.5 / Figure 6.3: SARSA on the windy gridworld, 10 runs x 170 episodes"),
    }

    episodes: int = 50
    """Budget: episodes per run (--preset book: 170, the book's Figure 6.3)."""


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
    with RunDir.create("sarsa", config) as run_dir:
        agent, fused = build(config)
        stats, q_table, tracker = train(config, agent, fused, run_dir)
        return run_dir.write_summary(**report(config, run_dir, agent, stats, q_table, tracker))


if __name__ == "__main__":
    main()
