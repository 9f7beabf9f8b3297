"""The model of a finite MDP as plain tensors: ``P[s, a, s']``, ``R[s, a, s']``, terminal mask, start distribution.

Lecture notes 001 and 003 define an MDP by a set of states, a set of actions, a transition function
``T(s, a, s') = P(s' | s, a)``, a reward function ``R(s, a, s')`` and a discount γ; note 004 writes the
same transition function as a tensor. :class:`FiniteModel` is exactly that, plus which states end an
episode and where episodes start. Planners (:mod:`components.planning`) read it, the
:class:`~components.envs.FiniteMDP` environment samples from it, and model-based learning estimates one.

Any number of leading batch dimensions is allowed (``P`` of shape ``[*B, S, A, S]``), so a batch of
MDPs -- for instance the models estimated by 100 independent runs -- is planned in one call.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import torch

from components.checks import PROBABILITY_ATOL, check_discount

__all__ = ["FiniteModel"]


@dataclasses.dataclass(frozen=True)
class FiniteModel:
    """A finite MDP's dynamics and rewards.

    Attributes:
        P: transition probabilities ``P[..., s, a, s'] = p(s' | s, a)``, shape ``[*B, S, A, S]``.
        R: expected reward of the transition ``R[..., s, a, s']``, shape ``[*B, S, A, S]``.
        terminal: ``terminal[..., s]`` is True where an episode ends on arrival, shape ``[*B, S]``.
            Terminal states have value 0; their rows of ``P`` are self-loops with reward 0.
        initial: start-state distribution, shape ``[*B, S]``, zero on terminal states.
        gamma: the task's discount factor γ in [0, 1].
        state_names / action_names: labels used when printing tables and policies.

    Build one with :meth:`from_tensors`, which checks and normalises its input; the constructor
    itself trusts its arguments.
    """

    P: torch.Tensor
    R: torch.Tensor
    terminal: torch.Tensor
    initial: torch.Tensor
    gamma: float = 1.0
    state_names: tuple[str, ...] | None = None
    action_names: tuple[str, ...] | None = None

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_tensors(
        cls,
        P,
        R,
        terminal=None,
        initial=None,
        gamma: float = 1.0,
        state_names: Sequence[str] | None = None,
        action_names: Sequence[str] | None = None,
    ) -> "FiniteModel":
        """Check and build a model.

        Args:
            P: ``[*B, S, A, S]`` transition probabilities. Rows of non-terminal states must be
                non-negative and sum to 1; rows of terminal states are ignored (replaced by self-loops).
            R: ``[*B, S, A, S]`` rewards ``r(s, a, s')`` or ``[*B, S, A]`` rewards ``r(s, a)``
                (broadcast over ``s'``).
            terminal: ``[*B, S]`` (or ``[S]``, shared by the batch) boolean mask; default: no terminal state.
            initial: ``[*B, S]`` (or ``[S]``) start distribution, summing to 1; default: uniform over
                non-terminal states.
            gamma: discount factor in [0, 1].

        Raises:
            ValueError: naming the offending argument, for wrong shapes (also no state or no action),
                negative, non-finite or non-normalised probabilities (rows of ``P`` and ``initial`` must
                sum to 1 within 1e-5), non-finite rewards, a start distribution on terminal states, or γ
                outside [0, 1].
        """
        P = torch.as_tensor(P)
        if not P.is_floating_point():  # keep float64 models float64; integers become the default dtype
            P = P.to(torch.get_default_dtype())
        if P.ndim < 3:
            raise ValueError(f"P must have shape [*batch, S, A, S], got shape {tuple(P.shape)}")
        n_states, n_actions = P.shape[-3], P.shape[-2]
        if n_states < 1 or n_actions < 1:
            raise ValueError(f"P must have at least one state and one action (shape [*batch, S, A, S] with "
                             f"S, A >= 1), got shape {tuple(P.shape)}")
        if P.shape[-1] != n_states:
            raise ValueError(
                f"P must have shape [*batch, S, A, S] with the same S first and last, "
                f"got shape {tuple(P.shape)}"
            )
        batch = P.shape[:-3]

        R = torch.as_tensor(R, dtype=P.dtype, device=P.device)
        if R.shape == batch + (n_states, n_actions):
            R = R.unsqueeze(-1).expand(*batch, n_states, n_actions, n_states)
        elif R.shape != P.shape:
            raise ValueError(
                f"R must have shape {tuple(P.shape)} (r(s, a, s')) or "
                f"{tuple(batch + (n_states, n_actions))} (r(s, a)), got shape {tuple(R.shape)}"
            )
        if not torch.isfinite(R).all():
            raise ValueError("R contains NaN or infinite rewards")

        if terminal is None:
            terminal = torch.zeros(*batch, n_states, dtype=torch.bool, device=P.device)
        terminal = torch.as_tensor(terminal, dtype=torch.bool, device=P.device)
        if terminal.shape == (n_states,):  # one mask for the whole batch
            terminal = terminal.expand(*batch, n_states)
        if terminal.shape != batch + (n_states,):
            raise ValueError(
                f"terminal must have shape {tuple(batch + (n_states,))}, got {tuple(terminal.shape)}"
            )

        if not torch.isfinite(P).all():
            raise ValueError("P contains NaN or infinite probabilities")
        live = ~terminal[..., :, None, None].expand_as(P)
        if (P[live] < 0).any():
            where = ((P < 0).any(-1).any(-1) & ~terminal).nonzero()[0].tolist()
            batch_text = f" of batch element {tuple(where[:-1])}" if where[:-1] else ""
            raise ValueError(f"P has negative probabilities (first in state {where[-1]}{batch_text})")
        row_sums = P.sum(-1)
        bad_rows = ((row_sums - 1).abs() > PROBABILITY_ATOL) & ~terminal[..., :, None]
        if bad_rows.any():
            idx = bad_rows.nonzero()[0].tolist()
            raise ValueError(
                f"rows of P must sum to 1 over s' for every non-terminal state: "
                f"P[{', '.join(map(str, idx))}, :] sums to {row_sums[tuple(idx)].item():.6g}"
            )

        # Terminal states absorb with reward 0, so any planner may sweep over them unchanged.
        eye = torch.eye(n_states, dtype=P.dtype, device=P.device)[:, None, :].expand(n_states, n_actions, n_states)
        term3 = terminal[..., :, None, None]
        P = torch.where(term3, eye, P / row_sums.clamp_min(1e-12).unsqueeze(-1)).contiguous()
        R = torch.where(term3, torch.zeros_like(R), R).contiguous()

        if initial is None:
            initial = (~terminal).to(P.dtype)
            if (initial.sum(-1) == 0).any():
                raise ValueError("every state is terminal: there is nowhere to start an episode")
            initial = initial / initial.sum(-1, keepdim=True)
        initial = torch.as_tensor(initial, dtype=P.dtype, device=P.device)
        if initial.shape == (n_states,):  # one start distribution for the whole batch
            initial = initial.expand(*batch, n_states)
        if initial.shape != batch + (n_states,):
            raise ValueError(
                f"initial must have shape {tuple(batch + (n_states,))}, got {tuple(initial.shape)}"
            )
        if not torch.isfinite(initial).all():
            raise ValueError("initial contains NaN or infinite probabilities")
        if (initial < 0).any():
            raise ValueError("initial must be a distribution over the states: it has negative probabilities")
        if (initial[terminal] > 0).any():
            raise ValueError("initial puts probability on a terminal state; episodes must start elsewhere")
        initial_sums = initial.sum(-1, keepdim=True)
        bad_sums = (initial_sums - 1).abs() > PROBABILITY_ATOL
        if bad_sums.any():
            raise ValueError(f"initial must sum to 1 (a distribution over the states, within {PROBABILITY_ATOL:g}), "
                             f"got a sum of {initial_sums[bad_sums][0].item():.6g}")
        initial = initial / initial_sums  # exactly 1 after the check's slack

        gamma = check_discount(gamma)
        if state_names is not None and len(state_names) != n_states:
            raise ValueError(f"state_names has {len(state_names)} names for {n_states} states")
        if action_names is not None and len(action_names) != n_actions:
            raise ValueError(f"action_names has {len(action_names)} names for {n_actions} actions")
        return cls(
            P=P,
            R=R,
            terminal=terminal,
            initial=initial,
            gamma=gamma,
            state_names=tuple(state_names) if state_names is not None else None,
            action_names=tuple(action_names) if action_names is not None else None,
        )

    # ------------------------------------------------------------------ shapes
    @property
    def n_states(self) -> int:
        return self.P.shape[-3]

    @property
    def n_actions(self) -> int:
        return self.P.shape[-2]

    @property
    def batch_shape(self) -> torch.Size:
        return self.P.shape[:-3]

    @property
    def expected_reward(self) -> torch.Tensor:
        """``r(s, a) = Σ_s' P(s'|s,a) R(s,a,s')``, shape ``[*B, S, A]``."""
        return (self.P * self.R).sum(-1)

    def __getitem__(self, index) -> "FiniteModel":
        """Index the batch dimensions: ``models[3]`` is the fourth MDP of a batch."""
        if not self.batch_shape:
            raise IndexError("this FiniteModel has no batch dimension to index")
        return dataclasses.replace(
            self, P=self.P[index], R=self.R[index], terminal=self.terminal[index], initial=self.initial[index]
        )

    @staticmethod
    def stack(models: Sequence["FiniteModel"]) -> "FiniteModel":
        """Stack models of the same size into one with a leading batch dimension."""
        if not models:
            raise ValueError("models must contain at least one FiniteModel")
        first = models[0]
        shapes = {tuple(m.P.shape) for m in models}
        if len(shapes) != 1:
            raise ValueError(f"models must all have the same P shape, got {sorted(shapes)}")
        gammas = {m.gamma for m in models}
        if len(gammas) != 1:
            raise ValueError(f"models must share one gamma to be stacked, got {sorted(gammas)}")
        return dataclasses.replace(
            first,
            P=torch.stack([m.P for m in models]),
            R=torch.stack([m.R for m in models]),
            terminal=torch.stack([m.terminal for m in models]),
            initial=torch.stack([m.initial for m in models]),
        )

    def starting_in(self, state: int) -> "FiniteModel":
        """The same MDP with every episode starting in ``state`` (the initial distribution one-hot there).

        For experiments about one state, e.g. Sutton & Barto's Example 5.4 (off-policy evaluation of one
        blackjack state); ``FiniteMDP.set_state`` instead moves chosen copies of a running env.
        """
        if isinstance(state, bool) or not isinstance(state, int) or not 0 <= state < self.n_states:
            raise ValueError(f"state must be an integer in [0, {self.n_states - 1}], got {state!r}")
        if bool(self.terminal[..., state].any()):
            raise ValueError(f"state {state} is terminal: an episode cannot start there")
        initial = torch.zeros_like(self.initial)
        initial[..., state] = 1.0
        return dataclasses.replace(self, initial=initial)

    def expand(self, *batch: int) -> "FiniteModel":
        """Add leading batch dimensions (a view, no copy)."""
        return dataclasses.replace(
            self,
            P=self.P.expand(*batch, *self.P.shape),
            R=self.R.expand(*batch, *self.R.shape),
            terminal=self.terminal.expand(*batch, *self.terminal.shape),
            initial=self.initial.expand(*batch, *self.initial.shape),
        )

