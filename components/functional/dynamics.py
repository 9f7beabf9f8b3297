"""One step of a finite MDP, for a batch of copies, as an unchecked kernel.

A finite MDP (Sutton & Barto, 2nd ed., §3.1) moves from ``S_t`` with ``A_t`` to ``S_{t+1} ~ p(·|S_t, A_t)``
and pays ``R_{t+1} = R[S_t, A_t, S_{t+1}]``; an episode *terminates* when it enters a terminal state and is
*truncated* (not terminated) by a time limit. :func:`finite_mdp_step` does this for every copy of a batch
in one tensor expression, and :func:`finite_mdp_start` draws the start states. The next state is drawn by
inverse CDF (:func:`~components.functional.sampling.sample_from_cdf`), or looked up when the model is
deterministic (every ``P[s, a]`` one-hot, as in cliff walking and the grid worlds): the draw would land on
the same state for every uniform, so a deterministic step draws nothing.

Both functions are kernels: no checks and no data-dependent Python branch, so ``torch.compile`` traces
them (the branch between lookup and draw depends on the model, not on the data). The environment,
:class:`~components.envs.FiniteMDP`, checks its actions and calls them in ``_step`` and ``_reset``; the
compiled engine, :class:`~components.loops.fused_control.FusedTabularControl`, calls the same kernels
with uniforms it drew beforehand. :func:`finite_dynamics` prepares the tables once.
"""

from __future__ import annotations

from typing import NamedTuple

import torch

from components.functional.sampling import sample_from_cdf

__all__ = ["FiniteDynamics", "finite_dynamics", "finite_mdp_start", "finite_mdp_step"]


class FiniteDynamics(NamedTuple):
    """The tables a finite-MDP step reads (built by :func:`finite_dynamics`).

    Attributes:
        terminal: ``[S]`` bool, the terminal states.
        start_cdf: ``[S]`` cumulative start distribution (its last entry set to 1 against round-off).
        transition_cdf: ``[S, A, S]`` cumulative ``P[s, a, ·]`` (last entries set to 1).
        rewards: ``[S, A, S]`` ``R[s, a, s']`` in the default floating dtype.
        fixed_start: ``[]`` int64, the start state when the start distribution is one-hot; else None.
        next_states: ``[S, A]`` int64, the next state of each pair when the model is deterministic; else None.
        next_rewards: ``[S, A]`` the reward of each pair when the model is deterministic; else None.
        max_steps: the time limit (the step that reaches it is truncated), or None.
    """

    terminal: torch.Tensor
    start_cdf: torch.Tensor
    transition_cdf: torch.Tensor
    rewards: torch.Tensor
    fixed_start: torch.Tensor | None
    next_states: torch.Tensor | None
    next_rewards: torch.Tensor | None
    max_steps: int | None


def finite_dynamics(P: torch.Tensor, R: torch.Tensor, terminal: torch.Tensor, initial: torch.Tensor,
                    max_steps: int | None = None) -> FiniteDynamics:
    """The tables of :class:`FiniteDynamics` from a model: ``P`` and ``R`` ``[S, A, S]``, ``terminal`` and
    ``initial`` ``[S]`` (already checked, e.g. by :class:`~components.envs.FiniteModel`)."""
    transition_cdf = P.cumsum(-1).contiguous()
    transition_cdf[..., -1] = 1.0  # guard against round-off: every uniform draw lands in some s'
    start_cdf = initial.cumsum(-1).contiguous()
    start_cdf[-1] = 1.0
    rewards = R.to(torch.get_default_dtype()).contiguous()
    next_states = deterministic_outcome(transition_cdf)
    next_rewards = None if next_states is None else rewards.gather(-1, next_states.unsqueeze(-1)).squeeze(-1)
    return FiniteDynamics(terminal.contiguous(), start_cdf, transition_cdf, rewards,
                          deterministic_outcome(start_cdf), next_states, next_rewards,
                          None if max_steps is None else int(max_steps))


def deterministic_outcome(cdf: torch.Tensor) -> torch.Tensor | None:
    """The index every inverse-CDF draw from ``cdf`` ``[..., S]`` lands on, or None if it depends on the draw.

    When all cumulative probabilities are 0 or 1 the sampler gives the same index for every ``u`` in
    [0, 1): the number of leading zeros (``S - 1`` at most). (A check of the model, not a kernel.)
    """
    if not bool(((cdf == 0) | (cdf == 1)).all()):
        return None
    return (cdf == 0).sum(-1).clamp_max(cdf.shape[-1] - 1)


def finite_mdp_start(dynamics: FiniteDynamics, shape: torch.Size | tuple, *, uniform: torch.Tensor | None = None,
                     generator: torch.Generator | None = None) -> torch.Tensor:
    """``S_0 ~ initial`` for every copy: int64 ``shape``.

    The fixed start state when there is one (no draw); otherwise an inverse-CDF draw with ``uniform``
    (``shape``, in [0, 1)) or, without it, a uniform drawn from ``generator``.
    """
    if dynamics.fixed_start is not None:
        return dynamics.fixed_start.expand(shape).clone()
    return sample_from_cdf(dynamics.start_cdf, shape, generator, uniform=uniform)


def finite_mdp_step(dynamics: FiniteDynamics, state: torch.Tensor, action: torch.Tensor, elapsed: torch.Tensor, *,
                    uniform: torch.Tensor | None = None, generator: torch.Generator | None = None):
    """One step of every copy: ``S' ~ P[S, A, ·]``, ``R = R[S, A, S']``, the flags and the episode clock.

    Args:
        dynamics: the model's tables (:func:`finite_dynamics`).
        state: int64 ``[*B]``, the current states (not terminal).
        action: int64 ``[*B]`` in ``[0, A - 1]`` (unchecked: the caller checks).
        elapsed: int64 ``[*B]``, the steps taken in the current episodes.
        uniform: optional ``[*B]`` uniforms in [0, 1) for the draw of ``S'`` (ignored by a deterministic
            model); without it a stochastic model draws them from ``generator``.

    Returns:
        ``(next_state, reward, terminated, truncated, elapsed + 1)``, each ``[*B]``: ``terminated`` where
        ``S'`` is terminal, ``truncated`` where the time limit is reached and ``S'`` is not terminal
        (``done = terminated | truncated``).
    """
    if dynamics.next_states is not None:
        next_state = dynamics.next_states[state, action]
        reward = dynamics.next_rewards[state, action]
    else:
        next_state = sample_from_cdf(dynamics.transition_cdf[state, action], state.shape, generator, uniform=uniform)
        reward = dynamics.rewards[state, action, next_state]
    elapsed = elapsed + 1
    terminated = dynamics.terminal[next_state]
    if dynamics.max_steps is None:
        truncated = torch.zeros_like(terminated)
    else:
        truncated = (elapsed >= dynamics.max_steps) & ~terminated
    return next_state, reward, terminated, truncated, elapsed
