"""The steps of the tabular TD-control recipes: build -> train -> report, written once for the family.

``sarsa``, ``expected_sarsa``, ``nstep_sarsa`` and ``q_learning`` are one algorithm with different defaults
(lecture notes 000 and 002; Sutton & Barto, 2nd ed., §6.4-6.6 and §7.2): each recipe declares its
:class:`~components.io.TDControlConfig` subclass (defaults and presets) and calls :func:`run_td_control`.
The steps read as a recipe does:

* :func:`build` -- the agent (env, Q-table, ε-greedy actor, :class:`~components.objectives.ActionValueLoss`,
  SGD) from :func:`~components.loops.build_tabular_control`, and with ``--engine fused`` the compiled engine;
* :func:`train` -- ``--episodes`` episodes per run through :func:`~components.loops.train_tabular_control`,
  the curve, progress and Q-table checkpoints written to the run folder as the runs go;
* :func:`report` -- curves, run 0's greedy policy and the summary numbers
  (:func:`~components.io.reporting.report_control`);
* :func:`compare` -- one batch per bootstrap with the same settings, the book's Figure 6.4 comparison
  (:func:`~components.io.reporting.compare_bootstraps`).
"""

from __future__ import annotations

import dataclasses

from components.io.config import TDControlConfig
from components.io.reporting import compare_bootstraps, report_control
from components.io.rundir import RunDir
from components.loops.online import OnlineProgress
from components.loops.seeding import seed_everything
from components.loops.tabular_control import build_fused_control, build_tabular_control, train_tabular_control
from components.objectives import BOOTSTRAPS

__all__ = ["build", "train", "report", "compare", "run_td_control"]


def build(config: TDControlConfig):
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


def train(config: TDControlConfig, agent, fused, run_dir: RunDir):
    """``config.episodes`` episodes per run; curve rows, progress and Q-table checkpoints go to the run folder
    as the runs go (a stopped run keeps them). Returns ``(stats, q_table, tracker)``."""
    bar = run_dir.progress(total=config.episodes, desc=f"{config.bootstrap} episodes", unit="ep")
    tracker = OnlineProgress(run_dir, env_steps_per_step=config.runs * config.action_repeat)
    stats, q_table = train_tabular_control(agent, config.episodes, n_steps=config.n_steps, max_steps=config.max_steps,
                                           progress=bar, tracker=tracker, fused=fused)
    return stats, q_table, tracker


def report(config: TDControlConfig, run_dir: RunDir, agent, stats, q_table, tracker) -> dict:
    """Curves, run 0's greedy policy and the summary numbers (see report_control)."""
    label = config.bootstrap if config.n_steps == 1 else f"{config.n_steps}-step {config.bootstrap}"
    summary = report_control(run_dir, stats, q_table, label, task=config.task, alpha=config.alpha,
                             epsilon=config.epsilon, seed=config.seed, init=config.init,
                             action_repeat=config.action_repeat, env=agent.env, actor=agent.actor,
                             curve=tracker.curve, video=config.video)
    return dict(summary, bootstrap=config.bootstrap, n_steps=config.n_steps)


def compare(config: TDControlConfig, run_dir: RunDir) -> dict:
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


def run_td_control(config: TDControlConfig, recipe: str, *, compare_bootstraps: bool = False) -> dict:
    """A TD-control recipe's ``main`` after parsing: seed, open the run folder ``recipe``, then build, train and
    report (or, with ``compare_bootstraps``, :func:`compare`); returns the summary it writes."""
    seed_everything(config.seed)
    with RunDir.create(recipe, config) as run_dir:
        if compare_bootstraps:
            return run_dir.write_summary(**compare(config, run_dir))
        agent, fused = build(config)
        stats, q_table, tracker = train(config, agent, fused, run_dir)
        return run_dir.write_summary(**report(config, run_dir, agent, stats, q_table, tracker))
