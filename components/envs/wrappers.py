"""A task as a value-based agent needs it: discrete actions for any env, integer states for a table, observation ranges.

A value-based agent needs a finite action set, a tabular one a finite state set too. For a task with
continuous actions (dm-control) :func:`with_discrete_actions` puts a
:class:`~components.envs.JointActionDiscretizer` in front of it, so that ``action`` is an index whose bins
include the bounds (e.g. {−1, 0, +1} per dimension); :func:`make_tabular_env` also bins the observation
(:class:`~components.envs.StateDiscretizer`) so that a Q-table learns on cartpole.

Observation ranges (:func:`observation_ranges`) come from the spec where it is bounded (mountain car) and
otherwise from random rollouts (:func:`~components.envs.estimate_ranges`, with quantiles and a margin so
that rare outliers do not stretch the grid; values outside are clipped to the edge cells).
"""

from __future__ import annotations

import torch
from torchrl.data import Categorical
from torchrl.envs import TransformedEnv

from components.checks import check_count
from components.envs.discretize import (FactorizedActionDiscretizer, JointActionDiscretizer, StateDiscretizer,
                                        estimate_ranges, observation_bounds)
from components.envs.tasks import make_env, task_kind

__all__ = ["CONTINUOUS_GAMMA", "n_actions_of", "with_discrete_actions", "make_discrete_action_env", "observation_ranges",
           "make_tabular_env"]

CONTINUOUS_GAMMA = 0.99
"""Discount of tabular agents on the continuous tasks, whose episodes end by a time limit (dm-control's
1000 steps) or take hundreds of steps: with γ = 1 a truncated episode's values would grow with its length."""


def n_actions_of(env) -> int | None:
    """The number of discrete actions of ``env`` (``None`` if its actions are continuous)."""
    spec = env.action_spec
    return int(spec.n) if isinstance(spec, Categorical) else getattr(env, "n_actions", None)


def with_discrete_actions(env, action_bins: int = 3):
    """``env`` itself if its actions are discrete, else ``env`` behind a joint action discretizer with
    ``action_bins`` values per dimension (the bounds included). Returns ``(env, n_actions)``."""
    n_actions = n_actions_of(env)
    if n_actions is not None:
        return env, n_actions
    check_count(action_bins, "action_bins (the two bounds at least)", minimum=2)
    discretizer = JointActionDiscretizer(action_bins)
    env = TransformedEnv(env, discretizer)
    return env, discretizer.n_actions


def make_discrete_action_env(task: str, batch_size=(), *, seed: int = 0, action_repeat: int = 1,
                             action_bins: int = 3, factorized: bool = False):
    """``task`` with discrete actions, as the ``dqn`` recipe's agent acts in it (and an expert loaded from one).

    ``factorized=True`` (DecQN's decoupled head): a :class:`~components.envs.FactorizedActionDiscretizer`, one bin
    index per action dimension, ``action`` ``[*B, D]``; otherwise :func:`with_discrete_actions`' joint index over
    every combination, ``action`` ``[*B]``. A task with discrete actions keeps its own either way.
    ``action_repeat`` is passed on only when it is not 1 (gymnasium tasks take no other value).
    """
    env = make_env(task, batch_size, seed=seed, **({"action_repeat": action_repeat} if action_repeat != 1 else {}))
    if factorized and env.action_spec.dtype.is_floating_point:
        return TransformedEnv(env, FactorizedActionDiscretizer(action_bins))
    return with_discrete_actions(env, action_bins)[0]


def observation_ranges(env, *, steps: int = 2000, quantiles=(0.01, 0.99), margin: float = 0.1):
    """``(low, high)`` float64 ``[d]``: the observation spec's bounds if they are finite, else measured on
    ``steps`` random steps (``quantiles`` of the data, widened by ``margin`` of the range on each side).

    A :class:`~torchrl.envs.TransformedEnv` is measured on its base env: its random actions are its own (an
    action discretizer in front cannot invert them), and the observation is the same."""
    if isinstance(env, TransformedEnv):
        env = env.base_env
    try:
        low, high = observation_bounds(env)
        if torch.isfinite(low).all() and torch.isfinite(high).all():
            return low, high
    except (TypeError, ValueError, AttributeError):
        pass  # an unbounded spec: measure instead
    return estimate_ranges(env, steps, quantiles=quantiles, margin=margin)


def make_tabular_env(task: str, batch_size, *, seed: int = 0, state_bins: int = 6, action_bins: int = 3,
                     max_steps: int | None = None, action_repeat: int = 1):
    """A task as a tabular agent sees it: integer states and actions, and ``n_states``, ``n_actions``, ``gamma``.

    A finite-MDP task is returned as :func:`~components.envs.make_env` builds it. Any other task (mountain
    car, gymnasium, dm-control) is wrapped: continuous actions by :func:`with_discrete_actions`
    (``action_bins`` per dimension, the bounds included), and the observation by a
    :class:`~components.envs.StateDiscretizer` with ``state_bins`` uniform cells per dimension over
    :func:`observation_ranges` (values outside are clipped into the edge cells). So a Q-table of
    ``state_bins^d`` states learns on cartpole (``action_repeat``: dm-control's, see
    :class:`~components.envs.DMControl`); the attributes ``n_states``, ``n_actions`` and ``gamma``
    (:data:`CONTINUOUS_GAMMA`) are set on the returned env as the finite MDPs have them.
    """
    env = make_env(task, batch_size=batch_size, seed=seed, max_steps=max_steps,
                   **({"action_repeat": action_repeat} if action_repeat != 1 else {}))
    if task_kind(task) == "finite":
        return env
    check_count(state_bins, "state_bins")
    low, high = observation_ranges(env)
    env, n_actions = with_discrete_actions(env, action_bins)
    discretizer = StateDiscretizer(state_bins, low, high)
    env = env.append_transform(discretizer) if isinstance(env, TransformedEnv) else TransformedEnv(env, discretizer)
    env.n_states, env.n_actions, env.gamma = discretizer.n_states, n_actions, CONTINUOUS_GAMMA
    return env
