"""Exploration schedules: how ε changes as each independent run gains experience.

Every schedule keeps two counters per run, tensors of shape ``batch_shape`` (e.g. ``[n_runs]``):

* ``env_steps`` -- environment steps taken so far (advanced by :meth:`EpsilonSchedule.step`),
* ``episodes`` -- episodes finished so far (advanced by :meth:`EpsilonSchedule.episode_done`),

and computes ε for every run from them with :meth:`EpsilonSchedule.value`:

==============================  ======================================================  ================
schedule                        ε for a run                                             clock
==============================  ======================================================  ================
:class:`ConstantSchedule`       ``ε``                                                   --
:class:`LinearSchedule`         ``start + (end − start) · min(t, steps) / steps``       env steps ``t``
:class:`ExponentialSchedule`    ``max(end, start · decay^t)``                           env steps ``t``
:class:`GlieSchedule`           ``min(1, scale / k)``, ``k`` = current episode, from 1  episodes
:class:`StateVisitSchedule`     ``n0 / (n0 + N(s))``, ``N(s)`` = visits of the state    visits of ``s``
==============================  ======================================================  ================

``GlieSchedule`` is the lecture's ε_k = 1/k of GLIE Monte-Carlo control (lecture note 000, "GLIE";
Sutton & Barto, 2nd ed., §5.3-5.4): ε → 0, so the policy becomes greedy in the limit, while every action
keeps a non-zero probability in every episode, so every pair is explored infinitely often.
``StateVisitSchedule`` is GLIE too, with ε decaying per *state* rather than per episode; it is the only
schedule whose ε depends on the state, so the actor asks it with :meth:`EpsilonSchedule.value_at`.

Schedules are ``nn.Module`` s whose counters are buffers: ``state_dict()`` / ``load_state_dict()`` save and
restore a run's progress, and a schedule inside :class:`~components.modules.EpsilonGreedyActor` is saved
with the actor's own ``state_dict()``. The configuration (``start``, ``end``, ...) comes from the
constructor, as a network's architecture does, and is not part of the state dict.

Hyperparameters may be numbers or tensors broadcastable to ``batch_shape`` -- e.g.
``ConstantSchedule(torch.tensor([0.0, 0.01, 0.1]).repeat_interleave(100), batch_shape=[300])`` runs
three ε values with 100 runs each as one batch (Sutton & Barto, Figure 2.2).

The counters only move when the training loop says so (``schedule.step()``, ``schedule.episode_done(done)``,
or the same methods of the actor): calling the policy, e.g. for evaluation, never advances ε.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

from components.checks import check_count, check_tensor_in_range

__all__ = [
    "EpsilonSchedule",
    "ConstantSchedule",
    "LinearSchedule",
    "ExponentialSchedule",
    "GlieSchedule",
    "StateVisitSchedule",
]


class EpsilonSchedule(nn.Module):
    """Base class: per-run counters ``env_steps`` and ``episodes`` (int64, shape ``batch_shape``).

    Subclasses implement :meth:`value`. ``batch_shape=()`` is one schedule (one ε) shared by all runs.
    """

    def __init__(self, batch_shape: Sequence[int] | torch.Size = ()):
        super().__init__()
        self.batch_shape = torch.Size(batch_shape)
        self.register_buffer("env_steps", torch.zeros(self.batch_shape, dtype=torch.long))
        self.register_buffer("episodes", torch.zeros(self.batch_shape, dtype=torch.long))

    #: True for schedules whose ε depends on the state (:class:`StateVisitSchedule`): the actor then
    #: calls :meth:`value_at` with the observation instead of :meth:`value`.
    per_state: bool = False

    def value(self) -> torch.Tensor:
        """ε of every run now, shape ``batch_shape``, each in [0, 1]."""
        raise NotImplementedError

    def value_at(self, states: torch.Tensor) -> torch.Tensor:
        """ε for every entry of ``states`` ``[*batch_shape, *extra]`` (integer state indices), same shape.

        For a schedule whose ε does not depend on the state this is :meth:`value` broadcast over ``*extra``.
        """
        value = self.value().expand(self.batch_shape)
        return value.reshape(*value.shape, *([1] * (states.ndim - value.ndim))).expand(states.shape)

    def count_visits(self, states: torch.Tensor, mask: torch.Tensor | None = None) -> None:
        """Count a visit of ``states`` (``[*batch_shape, *extra]``, where ``mask`` is True).

        Only :class:`StateVisitSchedule` keeps visit counts; every other schedule ignores this, so a
        training loop may call it whatever the schedule.
        """

    def forward(self) -> torch.Tensor:
        return self.value()

    def step(self, n: int | torch.Tensor = 1) -> None:
        """Count ``n`` environment steps in every run.

        Args:
            n: a non-negative integer, or an integer/bool tensor broadcastable to ``batch_shape`` giving each
                run's count (e.g. a mask of the runs that actually stepped).
        """
        self.env_steps += self._per_run_count(n, "n")

    def episode_done(self, mask: torch.Tensor | bool) -> None:
        """Count finished episodes: one in every run where ``mask`` is True, or ``mask[run]`` of them
        when ``mask`` is an integer tensor (an agent that plays several games at once).

        Args:
            mask: bool or non-negative integer counts, shape ``batch_shape``; TorchRL's
                ``("next", "done")`` of shape ``[*batch_shape, 1]`` is accepted as well.
        """
        mask = torch.as_tensor(mask, device=self.episodes.device)
        if mask.dtype != torch.bool and (mask.is_floating_point() or mask.is_complex() or (mask < 0).any()):
            raise ValueError(f"mask must be a bool tensor or non-negative integer counts, got {mask.dtype}")
        if mask.shape == (*self.batch_shape, 1):
            mask = mask.squeeze(-1)
        if mask.shape != self.batch_shape:
            raise ValueError(
                f"mask must have shape batch_shape = {list(self.batch_shape)} (or [*batch_shape, 1]), "
                f"got {list(mask.shape)}"
            )
        self.episodes += mask.long()

    def reset(self) -> None:
        """Set every run's counters back to 0 (a fresh experiment)."""
        self.env_steps.zero_()
        self.episodes.zero_()

    # -------------------------------------------------------------- helpers for subclasses
    def _register_hyperparameter(self, name: str, value, low: float, high: float, *, open_low: bool = False):
        """Check that ``value`` lies in [low, high] (or (low, high]) and keep it as a tensor of shape ``batch_shape``."""
        tensor = check_tensor_in_range(value, name, low, high, open_low=open_low)
        try:
            tensor = tensor.expand(self.batch_shape).clone()
        except RuntimeError:
            raise ValueError(
                f"{name} must be a number or a tensor broadcastable to batch_shape = {list(self.batch_shape)}, "
                f"got shape {list(tensor.shape)}"
            ) from None
        # Not persistent: the configuration comes from the constructor, the state dict holds the progress.
        self.register_buffer(name, tensor, persistent=False)

    def _per_run_count(self, n, name: str) -> torch.Tensor:
        n = torch.as_tensor(n, device=self.env_steps.device)
        if n.is_floating_point() or n.is_complex():
            raise ValueError(f"{name} must be an integer (or integer/bool tensor) of steps, got dtype {n.dtype}")
        n = n.long()
        if (n < 0).any():
            raise ValueError(f"{name} must be non-negative, got {n.min().item()}")
        try:
            return n.expand(self.batch_shape)
        except RuntimeError:
            raise ValueError(
                f"{name} must be a number or a tensor broadcastable to batch_shape = {list(self.batch_shape)}, "
                f"got shape {list(n.shape)}"
            ) from None

    def extra_repr(self) -> str:
        return f"batch_shape={list(self.batch_shape)}"


class ConstantSchedule(EpsilonSchedule):
    """ε stays fixed: ``ε_t = epsilon`` (Sutton & Barto, 2nd ed., §2.2; lecture note 000).

    Args:
        epsilon: in [0, 1]; a number or a tensor broadcastable to ``batch_shape`` (one ε per run).
        batch_shape: independent runs, e.g. ``[n_runs]``.
    """

    def __init__(self, epsilon: float | torch.Tensor, batch_shape: Sequence[int] | torch.Size = ()):
        super().__init__(batch_shape)
        self._register_hyperparameter("epsilon", epsilon, 0.0, 1.0)

    def value(self) -> torch.Tensor:
        return self.epsilon.clone()

    def extra_repr(self) -> str:
        return f"epsilon={_short(self.epsilon)}, " + super().extra_repr()


class LinearSchedule(EpsilonSchedule):
    """ε moves linearly from ``start`` to ``end`` over ``steps`` environment steps, then stays at ``end``.

    ``ε_t = start + (end − start) · min(t, steps) / steps``, ``t`` = the run's environment steps so far.
    This is what :class:`torchrl.modules.EGreedyModule` does (``eps_init``, ``eps_end``,
    ``annealing_num_steps``), here per run.

    Args:
        start: ε at ``t = 0``, in [0, 1].
        end: ε from ``t = steps`` on, in [0, 1] (it may be above ``start``).
        steps: length of the ramp in environment steps, a positive integer.
        batch_shape: independent runs.
    """

    def __init__(self, start: float | torch.Tensor, end: float | torch.Tensor, steps: int,
                 batch_shape: Sequence[int] | torch.Size = ()):
        super().__init__(batch_shape)
        self.steps = check_count(steps, "steps (the length of the ramp)")
        self._register_hyperparameter("start", start, 0.0, 1.0)
        self._register_hyperparameter("end", end, 0.0, 1.0)

    def value(self) -> torch.Tensor:
        fraction = self.env_steps.clamp(max=self.steps).to(self.start.dtype) / self.steps
        return self.start + (self.end - self.start) * fraction

    def extra_repr(self) -> str:
        return f"start={_short(self.start)}, end={_short(self.end)}, steps={self.steps}, " + super().extra_repr()


class ExponentialSchedule(EpsilonSchedule):
    """ε decays geometrically per environment step down to a floor: ``ε_t = max(end, start · decay^t)``.

    Args:
        start: ε at ``t = 0``, in [0, 1].
        end: the floor, in [0, start].
        decay: factor per environment step, in (0, 1].
        batch_shape: independent runs.
    """

    def __init__(self, start: float | torch.Tensor, end: float | torch.Tensor, decay: float | torch.Tensor,
                 batch_shape: Sequence[int] | torch.Size = ()):
        super().__init__(batch_shape)
        self._register_hyperparameter("start", start, 0.0, 1.0)
        self._register_hyperparameter("end", end, 0.0, 1.0)
        self._register_hyperparameter("decay", decay, 0.0, 1.0, open_low=True)
        if (self.end > self.start).any():
            raise ValueError(
                f"end must not exceed start (ε = max(end, start·decay^t) would be end throughout), "
                f"got start={_short(self.start)}, end={_short(self.end)}"
            )

    def value(self) -> torch.Tensor:
        return torch.maximum(self.end, self.start * self.decay.pow(self.env_steps.to(self.decay.dtype)))

    def extra_repr(self) -> str:
        return (f"start={_short(self.start)}, end={_short(self.end)}, decay={_short(self.decay)}, "
                + super().extra_repr())


class GlieSchedule(EpsilonSchedule):
    """GLIE exploration: ``ε_k = min(1, scale / k)`` in the ``k``-th episode of each run (``k`` = 1, 2, ...).

    With ``scale = 1`` this is the lecture's ``ε ← 1/k`` of GLIE Monte-Carlo control (lecture note 000,
    "GLIE Monte-Carlo Control"; Sutton & Barto, 2nd ed., §5.3-5.4): the first episode is fully random,
    after ``k`` finished episodes a run explores with ε = scale/(k+1). Every run counts its own episodes,
    so runs whose episodes have different lengths are each at their own ``k``. ``scale > 1`` explores for
    longer; ε is capped at 1 until ``k ≥ scale``.

    Args:
        scale: the numerator, a positive number (or tensor broadcastable to ``batch_shape``).
        batch_shape: independent runs.
    """

    def __init__(self, scale: float | torch.Tensor = 1.0, batch_shape: Sequence[int] | torch.Size = ()):
        super().__init__(batch_shape)
        self._register_hyperparameter("scale", scale, 0.0, float("inf"), open_low=True)

    def value(self) -> torch.Tensor:
        current_episode = (self.episodes + 1).to(self.scale.dtype)
        return (self.scale / current_episode).clamp(max=1.0)

    def extra_repr(self) -> str:
        return f"scale={_short(self.scale)}, " + super().extra_repr()


class StateVisitSchedule(EpsilonSchedule):
    """GLIE exploration per state: ``ε(s) = n0 / (n0 + N(s))``, ``N(s)`` the run's visits of ``s`` so far.

    A state seen often is exploited, a rarely seen one still explored. This decays like ``1/N(s)``, the
    GLIE example of Singh, Jaakkola, Littman & Szepesvári (2000, "Convergence results for single-step
    on-policy reinforcement-learning algorithms", §3.1): wherever every state is visited infinitely often,
    ``ε(s) → 0`` (greedy in the limit) while ``Σ_N n0/(n0 + N) = ∞`` (every action tried infinitely often).
    It is the schedule of David Silver's Easy21 assignment to the lecture course (``N0 = 100``).

    **Why it exists beside** :class:`GlieSchedule`. With ``ε_k = 1/k`` per episode, exploration ends for
    every state at once, after ~``ln k`` exploratory episodes, whether a state has been seen or not. On
    blackjack that freezes the estimates of the action not chosen early in the rare states: GLIE Monte-Carlo
    control with ``1/k`` stalls at about 80% agreement with the book's optimal policy even after 10^6
    episodes (``tests/test_mc_control.py``), while ``N0/(N0 + N(s))`` recovers Figure 5.2.

    Visits are counted by the training loop with :meth:`count_visits` (the counts move only when the loop
    says so, as every schedule's clock does); they are buffers, saved in ``state_dict()``.

    Args:
        n_states: number of states ``S`` (states are integer indices in ``[0, S)``).
        n0: the constant ``N0 > 0``; ε(s) = 1/2 after ``N0`` visits of ``s``. A number or a tensor
            broadcastable to ``batch_shape``.
        batch_shape: independent runs.
    """

    per_state = True

    def __init__(self, n_states: int, n0: float | torch.Tensor = 100.0, batch_shape: Sequence[int] | torch.Size = ()):
        super().__init__(batch_shape)
        self.n_states = check_count(n_states, "n_states")
        self._register_hyperparameter("n0", n0, 0.0, float("inf"), open_low=True)
        self.register_buffer("visits", torch.zeros(*self.batch_shape, n_states, dtype=torch.long))

    def value(self) -> torch.Tensor:
        raise TypeError(
            "StateVisitSchedule's ε depends on the state: call value_at(states) (the ε-greedy actor does this "
            "itself), or epsilon_of_states() for the ε of every state"
        )

    def epsilon_of_states(self) -> torch.Tensor:
        """ε of every state of every run, shape ``[*batch_shape, S]``."""
        n0 = self.n0.unsqueeze(-1)
        return n0 / (n0 + self.visits.to(n0.dtype))

    def value_at(self, states: torch.Tensor) -> torch.Tensor:
        flat = self._flat_states(states)
        epsilon = self.epsilon_of_states().gather(-1, flat)
        return epsilon.reshape(states.shape)

    def count_visits(self, states: torch.Tensor, mask: torch.Tensor | None = None) -> None:
        flat = self._flat_states(states)
        ones = torch.ones_like(flat)
        if mask is not None:
            mask = torch.as_tensor(mask, device=flat.device)
            if mask.shape != states.shape:
                raise ValueError(f"mask must have the shape of states {list(states.shape)}, got {list(mask.shape)}")
            ones = mask.reshape(flat.shape).long()
        self.visits.scatter_add_(-1, flat, ones)

    def reset(self) -> None:
        super().reset()
        self.visits.zero_()

    def _flat_states(self, states: torch.Tensor) -> torch.Tensor:
        states = torch.as_tensor(states, device=self.visits.device)
        if states.is_floating_point() or states.dtype == torch.bool:
            raise ValueError(f"states must be integer state indices, got dtype {states.dtype}")
        if states.shape[: len(self.batch_shape)] != self.batch_shape:
            raise ValueError(f"states must have shape [*batch_shape, ...] = {list(self.batch_shape)} + [...], "
                             f"got {list(states.shape)}")
        if states.numel() and (states.min() < 0 or states.max() >= self.n_states):
            raise IndexError(f"states must lie in [0, {self.n_states - 1}], got values from {states.min().item()} "
                             f"to {states.max().item()}")
        return states.long().reshape(*self.batch_shape, -1)

    def extra_repr(self) -> str:
        return f"n_states={self.n_states}, n0={_short(self.n0)}, " + super().extra_repr()


def _short(tensor: torch.Tensor) -> str:
    """A number, or the distinct values of a tensor, for messages and reprs."""
    distinct = tensor.unique().tolist()
    if len(distinct) == 1:
        return f"{distinct[0]:g}"
    shown = ", ".join(f"{value:g}" for value in distinct[:5])
    return f"[{shown}{', ...' if len(distinct) > 5 else ''}]"
