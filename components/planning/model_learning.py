"""Model-based learning: estimate a finite MDP from observed transitions, then plan on the estimate.

Lecture note 003, "Model-based learning":

1. Learn an empirical MDP model: count outcomes ``s'`` for each ``(s, a)``, normalise to give
   ``T̂(s, a, s')``, and discover each ``R̂(s, a, s')`` when ``(s, a, s')`` is experienced.
2. Solve the learned MDP as if it were correct, e.g. with value iteration.

The count-and-normalise estimate is the maximum-likelihood model; planning on it as if it were exact is
what Sutton & Barto (2nd ed., §6.3) call the *certainty-equivalence* estimate (see also §8.1 on models
and planning)::

    N(s, a, s')  = number of observed transitions s --a--> s'
    T̂(s, a, s') = N(s, a, s') / Σ_s'' N(s, a, s'')
    R̂(s, a, s') = (sum of the rewards observed on s --a--> s') / N(s, a, s')

Transitions come as a TensorDict with TorchRL's keys (``observation``, ``action``,
``("next", "observation")``, ``("next", "reward")``, ``("next", "terminated")``) and any batch shape.
Its leading ``run_dims`` dimensions are independent runs, each with its own estimate (a batched
rollout of 100 runs gives 100 models, planned in one call); all further dimensions, such as time, are
pooled. Example::

    estimate = ModelEstimate.from_transitions(rollout, n_states, n_actions, run_dims=1)
    result = value_iteration(estimate.to_model(gamma=0.9))   # one plan per run
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Literal

import torch
from tensordict import TensorDictBase

from components.envs.model import FiniteModel

__all__ = ["ModelEstimate", "estimate_model"]

OBSERVATION_KEY = "observation"
ACTION_KEY = "action"
NEXT_OBSERVATION_KEY = ("next", "observation")
REWARD_KEY = ("next", "reward")
TERMINATED_KEY = ("next", "terminated")


class ModelEstimate:
    """Counts of observed transitions, turned into a :class:`~components.envs.model.FiniteModel` on demand.

    Attributes:
        counts: ``N[..., s, a, s']``, how often ``s --a--> s'`` was observed, shape
            ``[*run_shape, S, A, S]``, dtype long.
        reward_sums: sum of the rewards observed on each ``s --a--> s'``, same shape, float64.
        terminated_arrivals: ``[*run_shape, S]``, how often an arrival in ``s'`` was flagged
            ``("next", "terminated")``.

    Call :meth:`update` as data comes in (it adds to the counts), then :meth:`to_model`.
    """

    def __init__(
        self,
        n_states: int,
        n_actions: int,
        run_shape: Sequence[int] = (),
        device: torch.device | str | None = None,
    ):
        if n_states < 1 or n_actions < 1:
            raise ValueError(f"n_states and n_actions must be >= 1, got {n_states} and {n_actions}")
        self.n_states = int(n_states)
        self.n_actions = int(n_actions)
        self.run_shape = torch.Size(run_shape)
        shape = (*self.run_shape, self.n_states, self.n_actions, self.n_states)
        self.counts = torch.zeros(shape, dtype=torch.long, device=device)
        self.reward_sums = torch.zeros(shape, dtype=torch.float64, device=device)
        self.terminated_arrivals = torch.zeros(
            (*self.run_shape, self.n_states), dtype=torch.long, device=device
        )

    @classmethod
    def from_transitions(
        cls,
        transitions: TensorDictBase,
        n_states: int,
        n_actions: int,
        run_dims: int = 0,
        mask: torch.Tensor | None = None,
    ) -> "ModelEstimate":
        """Count the transitions of one TensorDict; its first ``run_dims`` dims are independent runs."""
        if not 0 <= run_dims <= transitions.batch_dims:
            raise ValueError(
                f"run_dims must lie in [0, {transitions.batch_dims}] (the transitions' batch dims), "
                f"got {run_dims}"
            )
        estimate = cls(n_states, n_actions, transitions.batch_size[:run_dims], device=transitions.device)
        return estimate.update(transitions, mask)

    # ------------------------------------------------------------------ counting
    def update(self, transitions: TensorDictBase, mask: torch.Tensor | None = None) -> "ModelEstimate":
        """Add the transitions of a TensorDict to the counts; returns ``self``.

        Args:
            transitions: batch shape ``[*run_shape, ...]``. ``observation``, ``action`` and
                ``("next", "observation")`` hold indices (shape of the batch, optionally with a
                trailing 1) or one-hot vectors; ``("next", "reward")`` and ``("next", "terminated")``
                have shape ``[..., 1]`` (or that of the batch).
            mask: optional boolean tensor of the batch shape; only transitions where it is True count
                (e.g. the valid steps of padded trajectories).
        """
        batch_size = transitions.batch_size
        n_runs_dims = len(self.run_shape)
        if batch_size[:n_runs_dims] != self.run_shape:
            raise ValueError(
                f"transitions have batch shape {tuple(batch_size)}, whose first {n_runs_dims} dims must be "
                f"the runs {tuple(self.run_shape)} of this estimate"
            )
        S, A = self.n_states, self.n_actions
        device = self.counts.device
        state = _read_index(transitions, OBSERVATION_KEY, S).to(device)
        action = _read_index(transitions, ACTION_KEY, A).to(device)
        next_state = _read_index(transitions, NEXT_OBSERVATION_KEY, S).to(device)
        reward = _read_scalar(transitions, REWARD_KEY).to(device, torch.float64)
        terminated = _read_scalar(transitions, TERMINATED_KEY).to(device, torch.bool)
        if not torch.isfinite(reward).all():
            raise ValueError(f"transitions[{REWARD_KEY!r}] contains NaN or infinite rewards")

        # One flat index per transition into counts.view(-1), so a single index_add_ counts them all.
        n_runs = math.prod(self.run_shape)
        run = torch.arange(n_runs, device=device).reshape(*self.run_shape, *[1] * (len(batch_size) - n_runs_dims))
        run = run.expand(batch_size)
        transition_index = (((run * S + state) * A + action) * S + next_state).reshape(-1)
        arrival_index = (run * S + next_state).reshape(-1)
        reward, terminated = reward.reshape(-1), terminated.reshape(-1)
        if mask is not None:
            mask = torch.as_tensor(mask, device=device)
            if mask.shape != batch_size or mask.dtype != torch.bool:
                raise ValueError(
                    f"mask must be a bool tensor of shape {tuple(batch_size)}, got {mask.dtype} {tuple(mask.shape)}"
                )
            keep = mask.reshape(-1)
            transition_index, arrival_index = transition_index[keep], arrival_index[keep]
            reward, terminated = reward[keep], terminated[keep]

        self.counts.view(-1).index_add_(0, transition_index, torch.ones_like(transition_index))
        self.reward_sums.view(-1).index_add_(0, transition_index, reward)
        self.terminated_arrivals.view(-1).index_add_(0, arrival_index, terminated.long())
        return self

    # ------------------------------------------------------------------ estimates
    @property
    def visits(self) -> torch.Tensor:
        """``N(s, a) = Σ_s' N(s, a, s')``, shape ``[*run_shape, S, A]``."""
        return self.counts.sum(-1)

    @property
    def transition_probabilities(self) -> torch.Tensor:
        """``T̂(s, a, s') = N(s, a, s') / N(s, a)``, float64; rows of unvisited ``(s, a)`` are all 0."""
        visits = self.visits.unsqueeze(-1)
        return self.counts.to(torch.float64) / visits.clamp_min(1)

    @property
    def mean_rewards(self) -> torch.Tensor:
        """``R̂(s, a, s')``, the mean observed reward, float64; 0 where ``s --a--> s'`` was never seen."""
        return self.reward_sums / self.counts.clamp_min(1)

    @property
    def observed_terminal(self) -> torch.Tensor:
        """``[*run_shape, S]`` bool: states that some transition arrived in with ``terminated`` True."""
        return self.terminated_arrivals > 0

    def to_model(
        self,
        gamma: float,
        terminal: torch.Tensor | None = None,
        initial: torch.Tensor | None = None,
        unvisited: Literal["self_loop", "uniform"] = "self_loop",
        state_names: Sequence[str] | None = None,
        action_names: Sequence[str] | None = None,
    ) -> FiniteModel:
        """The estimated MDP, one per run: ``P = T̂``, ``R = R̂``.

        Args:
            gamma: discount of the task, in [0, 1] (the data does not tell it).
            terminal: states known to be terminal, ``[S]`` or ``[*run_shape, S]``; they are added to the
                states observed as terminated on arrival. Terminal states get self-loops with reward 0,
                whatever transitions out of them were observed.
            initial: start distribution ``[S]`` or ``[*run_shape, S]`` (default: uniform over
                non-terminal states).
            unvisited: what an ``(s, a)`` never tried does in the estimate. ``"self_loop"`` (default):
                stays in ``s`` with reward 0, i.e. "unknown, assume nothing happens". ``"uniform"``: moves
                to a uniformly random state with reward 0. Note that with ``γ = 1`` and negative rewards
                a planner will prefer a 0-reward self-loop forever to any real action, so collect data
                for every action (or plan with ``γ < 1``) before trusting the plan.
            state_names / action_names: labels for the model.

        Returns:
            a :class:`FiniteModel` with batch shape ``run_shape``, in the default dtype.
        """
        if unvisited not in ("self_loop", "uniform"):
            raise ValueError(f"unvisited must be 'self_loop' or 'uniform', got {unvisited!r}")
        S = self.n_states
        device = self.counts.device
        visited = (self.visits > 0).unsqueeze(-1)
        if unvisited == "self_loop":
            guess = torch.eye(S, dtype=torch.float64, device=device).unsqueeze(-2)  # [S, 1, S'], s' = s
        else:
            guess = torch.full((S, 1, S), 1.0 / S, dtype=torch.float64, device=device)
        P = torch.where(visited, self.transition_probabilities, guess)
        R = torch.where(visited, self.mean_rewards, 0.0)

        is_terminal = self.observed_terminal
        if terminal is not None:
            terminal = torch.as_tensor(terminal, dtype=torch.bool, device=device)
            try:
                is_terminal = is_terminal | terminal
            except RuntimeError:
                raise ValueError(
                    f"terminal must have shape [{S}] or {tuple(self.run_shape) + (S,)}, got {tuple(terminal.shape)}"
                ) from None
            if is_terminal.shape != self.observed_terminal.shape:
                raise ValueError(
                    f"terminal must have shape [{S}] or {tuple(self.run_shape) + (S,)}, got {tuple(terminal.shape)}"
                )
        if initial is not None:
            initial = torch.as_tensor(initial, device=device)
            if initial.shape == (S,):
                initial = initial.expand(*self.run_shape, S)
        dtype = torch.get_default_dtype()
        return FiniteModel.from_tensors(
            P.to(dtype),
            R.to(dtype),
            terminal=is_terminal,
            initial=initial,
            gamma=gamma,
            state_names=state_names,
            action_names=action_names,
        )

    def __repr__(self) -> str:
        return (
            f"ModelEstimate(n_states={self.n_states}, n_actions={self.n_actions}, "
            f"run_shape={tuple(self.run_shape)}, transitions={self.counts.sum().item()})"
        )


def estimate_model(
    transitions: TensorDictBase,
    n_states: int,
    n_actions: int,
    *,
    gamma: float,
    run_dims: int = 0,
    mask: torch.Tensor | None = None,
    terminal: torch.Tensor | None = None,
    initial: torch.Tensor | None = None,
    unvisited: Literal["self_loop", "uniform"] = "self_loop",
    state_names: Sequence[str] | None = None,
    action_names: Sequence[str] | None = None,
) -> FiniteModel:
    """Count-and-normalise estimate of a finite MDP from a TensorDict of transitions (note 003).

    Shorthand for ``ModelEstimate.from_transitions(transitions, n_states, n_actions, run_dims,
    mask).to_model(gamma, ...)``; see :class:`ModelEstimate` for the arguments. Plan on the result with
    any planner, e.g. ``value_iteration(estimate_model(...))``.
    """
    estimate = ModelEstimate.from_transitions(transitions, n_states, n_actions, run_dims=run_dims, mask=mask)
    return estimate.to_model(
        gamma,
        terminal=terminal,
        initial=initial,
        unvisited=unvisited,
        state_names=state_names,
        action_names=action_names,
    )


# ------------------------------------------------------------------ reading TensorDict entries
def _get(transitions: TensorDictBase, key) -> torch.Tensor:
    if key not in transitions.keys(include_nested=True):
        raise ValueError(f"transitions have no entry {key!r}; expected TorchRL keys {_ALL_KEYS}")
    return transitions.get(key)


def _read_index(transitions: TensorDictBase, key, n: int) -> torch.Tensor:
    """An index entry as a long tensor of the batch shape.

    Accepts indices ``[*batch]`` or ``[*batch, 1]``, or one-hot vectors ``[*batch, n]``.
    """
    value = _get(transitions, key)
    batch_size = transitions.batch_size
    if n > 1 and value.shape == batch_size + (n,):
        is_one_hot = ((value == 0) | (value == 1)).all() and (value.sum(-1) == 1).all()
        if not is_one_hot:
            raise ValueError(f"transitions[{key!r}] has shape {tuple(value.shape)} but is not one-hot")
        index = value.to(torch.long).argmax(-1)
    else:
        if value.shape == batch_size + (1,):
            value = value.squeeze(-1)
        if value.shape != batch_size or value.dtype == torch.bool or value.is_floating_point() or value.is_complex():
            raise ValueError(
                f"transitions[{key!r}] must hold integer indices of shape {tuple(batch_size)} (or with a "
                f"trailing 1) or one-hot vectors of length {n}, got {value.dtype} {tuple(value.shape)}"
            )
        index = value.to(torch.long)
    if ((index < 0) | (index >= n)).any():
        raise ValueError(
            f"transitions[{key!r}] must lie in [0, {n}), got values from {index.min().item()} to {index.max().item()}"
        )
    return index


def _read_scalar(transitions: TensorDictBase, key) -> torch.Tensor:
    value = _get(transitions, key)
    batch_size = transitions.batch_size
    if value.shape == batch_size + (1,):
        value = value.squeeze(-1)
    if value.shape != batch_size:
        raise ValueError(
            f"transitions[{key!r}] must have shape {tuple(batch_size) + (1,)}, got {tuple(value.shape)}"
        )
    return value


_ALL_KEYS = (OBSERVATION_KEY, ACTION_KEY, NEXT_OBSERVATION_KEY, REWARD_KEY, TERMINATED_KEY)
