"""A tabular TD-control agent from plain settings, and its training on either engine (S&B §6.4-6.6, §7.2).

:func:`build_tabular_control` assembles what SARSA, Expected SARSA, Q-learning (one-step or n-step) and
SARSA(λ) share: the batched env (a finite MDP, or a continuous task made tabular by
:func:`~components.envs.make_tabular_env`), the Q-table, the ε-greedy actor, the
:class:`~components.objectives.ActionValueLoss` and the SGD optimizer whose step is α.
:func:`train_tabular_control` trains it with :func:`~components.loops.run_online_control`, or with the
compiled :class:`~components.loops.FusedTabularControl` that :func:`build_fused_control` builds with the
same settings (finite MDPs, one-step bootstraps)::

    agent = build_tabular_control("cliff-walking", runs=10, bootstrap="q_learning", alpha=0.5, epsilon=0.1)
    stats, q_table = train_tabular_control(agent, episodes=100)
"""

from __future__ import annotations

from typing import NamedTuple

import torch

from components.envs import make_env
from components.envs.wrappers import make_tabular_env
from components.modules import EpsilonGreedyActor, QTable, TargetPolicy
from components.objectives import ActionValueLoss

from .episodes import EpisodeStats
from .fused_control import FusedTabularControl
from .online import OnlineProgress, run_online_control

__all__ = ["TabularControl", "build_fused_control", "build_tabular_control", "train_tabular_control"]


class TabularControl(NamedTuple):
    """The parts of a tabular TD-control agent, in the order :func:`run_online_control` takes them."""

    env: object
    q_table: QTable
    actor: EpsilonGreedyActor
    loss: ActionValueLoss
    optimizer: torch.optim.Optimizer


def build_tabular_control(task: str, runs: int, *, seed: int = 0, bootstrap: str = "sarsa", n_steps: int = 1,
                          alpha: float = 0.5, epsilon: float = 0.1, init: float = 0.0, gamma: float | None = None,
                          state_bins: int = 6, action_bins: int = 3, action_repeat: int = 1,
                          sparse_grad: bool = True) -> TabularControl:
    """The env, Q-table, ε-greedy actor, loss and SGD optimizer of ``runs`` independent TD-control agents.

    Args:
        task: a finite-MDP task, or a continuous one discretized with ``state_bins`` cells per observation
            dimension and ``action_bins`` values per action dimension (``action_repeat``: dm-control only).
        runs: independent agents, stepped as one batch.
        seed: seeds the env and the actor's random stream.
        bootstrap: ``"sarsa"``, ``"expected_sarsa"`` (under the ε-greedy policy itself) or ``"q_learning"``.
        n_steps: n of the n-step return.
        alpha: step size α (the SGD learning rate: with the sum reduction one step is the tabular update).
        epsilon: exploration rate ε of the behaviour policy.
        init: initial value of every Q(s, a).
        gamma: discount; ``None`` takes the task's.
        sparse_grad: each SGD step touches only the rows read (:class:`~components.modules.QTable`); an
            updater that keeps dense traces of the gradient passes False.
    """
    env = make_tabular_env(task, [runs], seed=seed, state_bins=state_bins, action_bins=action_bins,
                           action_repeat=action_repeat)
    gamma = env.gamma if gamma is None else gamma
    q_table = QTable(env.n_states, env.n_actions, batch_shape=[runs], init=init, sparse_grad=sparse_grad)
    actor = EpsilonGreedyActor(env.n_actions, epsilon, batch_shape=[runs], generator=torch.Generator().manual_seed(seed))
    target_policy = TargetPolicy("epsilon_greedy", epsilon=epsilon) if bootstrap == "expected_sarsa" else None
    loss = ActionValueLoss(q_table, bootstrap=bootstrap, gamma=gamma, n_steps=n_steps, target_policy=target_policy)
    optimizer = torch.optim.SGD(q_table.parameters(), lr=alpha)
    return TabularControl(env, q_table, actor, loss, optimizer)


def train_tabular_control(agent: TabularControl, episodes: int, *, n_steps: int = 1, max_steps: int | None = None,
                          progress=None, tracker: OnlineProgress | None = None,
                          fused: FusedTabularControl | None = None) -> tuple[EpisodeStats, QTable]:
    """Train ``agent`` for ``episodes`` episodes per run; returns ``(stats, q_table)``.

    With ``fused`` (a :class:`FusedTabularControl` built with the same settings) the compiled engine trains
    instead, and its tables come back as a :class:`~components.modules.QTable`, so that what follows is the
    same for both engines. A ``tracker`` follows the training in the run folder (curve, progress, Q-table
    checkpoints); the fused engine reports to it only at its end.
    """
    if fused is None:
        if tracker is not None:
            tracker.watch(q=agent.q_table)
        stats = run_online_control(*agent, episodes=episodes, n_steps=n_steps, progress=progress, max_steps=max_steps,
                                   on_episode_end=tracker)
        q_table = agent.q_table
    else:
        print(f"{fused.bootstrap}: compiling the fused step (about a minute), then {fused.runs} runs")
        stats = fused.run(episodes, progress=progress, max_steps=max_steps)
        q_table = QTable(agent.env.n_states, agent.env.n_actions, batch_shape=[fused.runs], init=fused.q_values)
    if tracker is not None:
        tracker(stats)
        tracker.watch(q=q_table).save()
    return stats, q_table


def build_fused_control(task: str, runs: int, *, seed: int = 0, bootstrap: str = "sarsa", alpha: float = 0.5,
                 epsilon: float = 0.1, init: float = 0.0, gamma: float | None = None) -> FusedTabularControl:
    """The compiled engine with the settings of :func:`build_tabular_control` (finite MDPs, one-step)."""
    return FusedTabularControl(make_env(task), runs=runs, bootstrap=bootstrap, alpha=alpha, epsilon=epsilon, gamma=gamma,
                               init=init, seed=seed)
