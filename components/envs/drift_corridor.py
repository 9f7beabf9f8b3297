"""The drift corridor: a finite-horizon road where one mistake leads off the expert's path and the verge drifts outwards.

The covariate-shift example of imitation learning (lecture note 004, "Imitation learning ... usually doesn't
work due to drift: small mistakes add up, and take the system far from trained states"; Ross & Bagnell,
2010, and Ross, Gordon & Bagnell, 2011, §2) as a finite MDP whose values can be computed exactly.

A car drives ``T`` steps (the horizon) along a road; every step moves it one segment on, whatever it does,
so every episode lasts exactly ``T`` steps. Across the road it is at an *offset* ``x``:

* ``x = 0``, on the road: ``straight`` keeps it there; ``steer back`` and ``steer out`` over-steer it onto
  the verge, ``x = 1``.
* ``1 ≤ x < depth``, on the verge: ``steer back`` brings it one lane back, ``x − 1``; any other action lets
  the camber drift it further out, ``x + 1``.
* ``x = depth``, the ditch: stuck until the end of the episode.

Each step that ends on the road pays +1, so an expert that never leaves the road earns ``J = T``. An expert
that drives perfectly shows only the road: a learner that copies it has never seen the verge, acts there at
random, and once off the road more often drifts into the ditch (2 of 3 actions lead out) than finds its way
back; every mistake at step ``t`` then costs about ``T − t`` and the gap grows with ``T²``. A learner that
has been shown how to steer back loses about one step per mistake: a gap that grows with ``T``.

The state is ``(t, x)``, index ``t · (depth + 1) + x``, plus one terminal state reached after step ``T``
(index ``T · (depth + 1)``), so that ``γ = 1`` values are finite-horizon returns.
:func:`drift_corridor_offsets` gives the offset ``x`` of every state: what a driver sees, for a learner
that does not know the time.
"""

from __future__ import annotations

import torch

from components.checks import check_count
from components.envs.model import FiniteModel

__all__ = ["drift_corridor_model", "drift_corridor_offsets", "DRIFT_CORRIDOR_ACTIONS", "STEER_BACK", "STRAIGHT",
           "STEER_OUT"]

STEER_BACK, STRAIGHT, STEER_OUT = 0, 1, 2
DRIFT_CORRIDOR_ACTIONS = ("steer back", "straight", "steer out")
"""The drift corridor's actions by index: ``steer back`` (0), ``straight`` (1), ``steer out`` (2)."""


def drift_corridor_model(horizon: int = 16, depth: int = 3) -> FiniteModel:
    """The drift corridor of horizon ``T`` as a :class:`FiniteModel` (deterministic, γ = 1, start on the road at t = 0).

    ``x_{t+1} = 0`` if ``x_t = 0`` and ``a = straight``; ``x_t − 1`` if ``0 < x_t < depth`` and
    ``a = steer back``; ``depth`` if ``x_t = depth``; else ``min(x_t + 1, depth)``. Reward
    ``r_{t+1} = 1[x_{t+1} = 0]``; after step ``T`` the episode ends.

    Args:
        horizon: ``T`` >= 1, the number of steps of every episode.
        depth: the ditch's offset, >= 2 (at least one verge lane between road and ditch).

    Returns:
        the model, ``S = T · (depth + 1) + 1`` states (the last terminal), 3 actions
        (:data:`DRIFT_CORRIDOR_ACTIONS`), with state names ``"t=.. x=.."``.

    Raises:
        ValueError: ``horizon`` not an integer >= 1, ``depth`` not an integer >= 2.
    """
    horizon = check_count(horizon, "horizon")
    depth = check_count(depth, "depth", minimum=2)
    lanes = depth + 1
    n_states = horizon * lanes + 1
    end = n_states - 1
    x = torch.arange(lanes)
    # next offset for every (x, a), [lanes, 3]
    drifted = (x + 1).clamp(max=depth)
    next_x = torch.stack([torch.where((x > 0) & (x < depth), x - 1, drifted), drifted, drifted], dim=-1)
    next_x[0, STRAIGHT] = 0
    next_x[depth, :] = depth
    P = torch.zeros(n_states, 3, n_states)
    R = torch.zeros(n_states, 3, n_states)
    for t in range(horizon):
        rows = t * lanes + x  # [lanes]
        targets = (t + 1) * lanes + next_x if t + 1 < horizon else torch.full_like(next_x, end)
        P[rows[:, None], torch.arange(3), targets] = 1.0
        R[rows[:, None], torch.arange(3), targets] = (next_x == 0).float()
    terminal = torch.zeros(n_states, dtype=torch.bool)
    terminal[end] = True
    initial = torch.zeros(n_states)
    initial[0] = 1.0
    names = [f"t={t} x={i}" for t in range(horizon) for i in range(lanes)] + ["end"]
    return FiniteModel.from_tensors(P, R, terminal, initial, gamma=1.0, state_names=names,
                                    action_names=list(DRIFT_CORRIDOR_ACTIONS))


def drift_corridor_offsets(horizon: int = 16, depth: int = 3) -> torch.Tensor:
    """The offset ``x`` of every state of :func:`drift_corridor_model` ``(horizon, depth)``, ``[S]`` int64 (0 for the end state).

    A learner that reads ``offsets[state]`` instead of the state sees the road as a driver does, without the
    time: ``depth + 1`` observations, so what it learns at one step it knows at every step.
    """
    horizon = check_count(horizon, "horizon")
    depth = check_count(depth, "depth", minimum=2)
    return torch.cat([torch.arange(depth + 1).repeat(horizon), torch.zeros(1, dtype=torch.long)])
