"""Multi-step returns: Monte-Carlo, n-step and λ-returns over trajectories of concatenated episodes.

Each function is the target of one family of methods (Sutton & Barto, 2nd ed.; lecture notes 000
"n-step Sarsa", "Forward view Sarsa(λ)" and 004 "n-step TD", "TD(λ)"):

* :func:`discounted_returns` -- Monte-Carlo prediction and control (§5.1), REINFORCE (§13.3).
* :func:`n_step_returns` -- n-step TD (§7.1) and n-step SARSA (§7.2).
* :func:`lambda_returns` -- the forward view of TD(λ) and SARSA(λ) (§12.1), offline λ-return algorithm.

Shapes, flags and the time index follow the package conventions (:mod:`components.functional`). In
book notation, ``rewards[..., t]`` is ``R_{t+1}`` and ``next_values[..., t]`` is ``V(S_{t+1})``. Every
return stops at the end of its episode: nothing after a ``done`` step enters it.
"""

from __future__ import annotations

import torch

from components.checks import (
    check_count,
    check_flags,
    check_float_pair,
    check_float_tensor,
    check_lambda,
    check_same_shape,
    check_unit_interval,
)
from components.functional.td import bootstrap_values

__all__ = ["discounted_returns", "n_step_returns", "lambda_returns"]


def discounted_returns(rewards, done, gamma: float, next_values=None, terminated=None) -> torch.Tensor:
    """Monte-Carlo return, the discounted sum of the rewards to the end of the episode.

    ``G_t = r_t + γ G_{t+1}``  within an episode, that is
    ``G_t = r_t + γ r_{t+1} + ... + γ^{e-t} r_e``  where ``e`` is the last step of ``t``'s episode in
    the trajectory (Sutton & Barto, 2nd ed., §3.3 eq. 3.8-3.9; used by Monte-Carlo methods, §5.1).

    Where the trajectory holds the whole episode (it ended in a terminal state) this is the book's
    ``G_t``. Where it does not -- the episode was truncated by a time limit, or is still running at the
    trajectory's end -- there are two choices:

    * without ``next_values``: the return stops there, as if the episode had terminated (the
      reward-to-go of the rewards seen; what REINFORCE on time-limited episodes usually does);
    * with ``next_values`` and ``terminated``: the rest of the episode is estimated by its value,
      ``G_t = r_t + ... + γ^{e-t} r_e + γ^{e-t+1} V(s_{e+1})`` unless ``s_{e+1}`` is terminal. This is the
      λ = 1 case of :func:`lambda_returns` and the n = ∞ case of :func:`n_step_returns`.

    Args:
        rewards: ``r_t``, shape ``[*B, T]``.
        done: True where the episode ended after step ``t``, for any reason, shape ``[*B, T]``.
        gamma: discount γ in [0, 1].
        next_values: optional ``V(s_{t+1})``, shape ``[*B, T]``; read only at truncated steps and at the
            trajectory's last step.
        terminated: True where ``s_{t+1}`` is terminal, shape ``[*B, T]``; required with ``next_values``
            (and only used with it). A terminated step counts as done.

    Returns:
        ``G``, shape ``[*B, T]``.
    """
    gamma = check_unit_interval(gamma, "gamma")
    if (next_values is None) != (terminated is None):
        raise ValueError(
            "next_values and terminated go together: pass both to bootstrap truncated episodes and the "
            "trajectory's end from next_values, or neither to stop every return at its episode's end; "
            f"got next_values={'None' if next_values is None else 'a tensor'} and "
            f"terminated={'None' if terminated is None else 'a tensor'}"
        )
    if next_values is None:
        rewards = check_float_tensor(rewards, "rewards")
        done = check_flags(done, "done")
        check_same_shape(rewards.shape, done=done)
        # Nothing to bootstrap from: every end, including the trajectory's, counts as terminal.
        bootstrap = torch.zeros_like(rewards)
        episode_ends = done
    else:
        rewards, bootstrap, episode_ends = _check_trajectory(rewards, next_values, terminated, done)
    return _lambda_recursion(rewards, bootstrap, episode_ends, gamma, 1.0)


def n_step_returns(rewards, next_values, terminated, done, gamma: float, n: int) -> torch.Tensor:
    """n-step return: n rewards, then the value of the state reached.

    ``G_{t:t+n} = r_t + γ r_{t+1} + ... + γ^{n-1} r_{t+n-1} + γ^n V(s_{t+n})``

    (Sutton & Barto, 2nd ed., §7.1 eq. 7.1; with ``Q(s_{t+n}, a_{t+n})`` as ``next_values`` it is the
    n-step SARSA return of §7.2 eq. 7.4). In this package's indexing ``V(s_{t+n})`` is
    ``next_values[..., t+n-1]``.

    If ``t``'s episode ends at a step ``e < t+n-1`` the sum stops there: ``G_{t:t+n} = r_t + ... +
    γ^{e-t} r_e + γ^{e-t+1} V(s_{e+1})`` with ``V(s_{e+1}) = 0`` if ``s_{e+1}`` is terminal (the book's
    ``G_{t:t+n} = G_t`` for ``t+n ≥ T``) and ``V(s_{e+1}) = next_values[..., e]`` if the episode was
    truncated or the trajectory ends at ``e``. So ``n = 1`` is :func:`~components.functional.td_targets`
    and ``n ≥`` the episode length is the bootstrapped :func:`discounted_returns`.

    Args:
        rewards: ``r_t``, shape ``[*B, T]``.
        next_values: ``V(s_{t+1})`` (or ``Q(s_{t+1}, a_{t+1})``), shape ``[*B, T]``; ignored where terminated.
        terminated: True where ``s_{t+1}`` is terminal, shape ``[*B, T]``.
        done: True where the episode ended after step ``t`` (terminated or truncated), shape ``[*B, T]``.
        gamma: discount γ in [0, 1].
        n: number of rewards before bootstrapping, an integer >= 1.

    Returns:
        ``G_{t:t+n}``, shape ``[*B, T]``.
    """
    gamma = check_unit_interval(gamma, "gamma")
    n = check_count(n, "n")
    rewards, bootstrap, episode_ends = _check_trajectory(rewards, next_values, terminated, done)
    if rewards.shape[-1] == 0:
        return rewards.clone()
    # A return may run up to the end of its episode or of the trajectory, whichever comes first.
    stops = episode_ends.clone()
    stops[..., -1] = True

    returns = torch.zeros_like(rewards)
    # still_inside[..., t]: step t+k belongs to t's episode and lies inside the trajectory.
    still_inside = torch.ones_like(stops)
    for k in range(min(n, rewards.shape[-1])):
        reward_k = shift_left(rewards, k, fill=0.0)  # reward_k[..., t] = rewards[..., t+k]
        stops_k = shift_left(stops, k, fill=True)
        bootstrap_k = shift_left(bootstrap, k, fill=0.0)
        returns = returns + torch.where(still_inside, gamma**k * reward_k, 0.0)
        bootstraps_here = still_inside & (stops_k | (k == n - 1))
        returns = returns + torch.where(bootstraps_here, gamma ** (k + 1) * bootstrap_k, 0.0)
        still_inside = still_inside & ~stops_k
    return returns


def lambda_returns(rewards, next_values, terminated, done, gamma: float, lmbda) -> torch.Tensor:
    """λ-return: the average of all n-step returns with weights ``(1 - λ) λ^{n-1}``.

    ``G^λ_t = (1 - λ) Σ_{n=1}^{N-1} λ^{n-1} G_{t:t+n} + λ^{N-1} G_{t:t+N}``

    where ``N`` is the number of steps from ``t`` to the end of its episode in the trajectory (Sutton &
    Barto, 2nd ed., §12.1 eq. 12.3; for an episode cut by a time limit or by the trajectory's end this is
    the truncated λ-return of §12.3 eq. 12.9, whose last term bootstraps). It is computed backwards in
    time by the recursion (§12.8, the recursive form with a state-dependent λ and constant γ)

    ``G^λ_t = r_t + γ (1 - terminated_t) [(1 - λ_t) V(s_{t+1}) + λ_t G^λ_{t+1}]``

    where at the last step of an episode (``done_t``) or of the trajectory ``G^λ_{t+1}`` is replaced by
    ``V(s_{t+1})``. ``λ = 0`` gives the one-step TD target, ``λ = 1`` the bootstrapped Monte-Carlo
    return (:func:`discounted_returns` with ``next_values``).

    Args:
        rewards: ``r_t``, shape ``[*B, T]``.
        next_values: ``V(s_{t+1})`` (or ``Q(s_{t+1}, a_{t+1})`` for SARSA(λ)), shape ``[*B, T]``; ignored
            where terminated.
        terminated: True where ``s_{t+1}`` is terminal, shape ``[*B, T]``.
        done: True where the episode ended after step ``t`` (terminated or truncated), shape ``[*B, T]``.
        gamma: discount γ in [0, 1].
        lmbda: λ in [0, 1], a number or a tensor of shape ``[*B, T]`` for a per-step λ (for off-policy
            traces, e.g. ``λ · min(1, ρ)``). ``lmbda[..., t]`` is the book's ``λ_{t+1}``: it belongs to
            ``s_{t+1}`` and weighs continuing past ``s_{t+1}`` against stopping at ``V(s_{t+1})``. At
            the last step of an episode it is not used.

    Returns:
        ``G^λ``, shape ``[*B, T]``.
    """
    gamma = check_unit_interval(gamma, "gamma")
    rewards, bootstrap, episode_ends = _check_trajectory(rewards, next_values, terminated, done)
    lmbda = check_lambda(lmbda, rewards)
    return _lambda_recursion(rewards, bootstrap, episode_ends, gamma, lmbda)


# ---------------------------------------------------------------------------------------------------
# Internals
# ---------------------------------------------------------------------------------------------------


def _lambda_recursion(rewards, bootstrap, episode_ends, gamma: float, lmbda) -> torch.Tensor:
    """``G_t = r_t + γ [(1 - λ_t) b_t + λ_t G_{t+1}]`` backwards, ``G_{t+1} := b_t`` at an episode end.

    ``bootstrap`` ``b_t`` is already 0 where ``s_{t+1}`` is terminal. ``lmbda`` is a float or a tensor
    like ``rewards``.
    """
    n_steps = rewards.shape[-1]
    if n_steps == 0:
        return rewards.clone()
    returns = []
    following_return = bootstrap[..., -1]  # the trajectory's last step bootstraps
    for t in reversed(range(n_steps)):
        lmbda_t = lmbda[..., t] if isinstance(lmbda, torch.Tensor) else lmbda
        continuation = torch.where(episode_ends[..., t], bootstrap[..., t], following_return)
        following_return = rewards[..., t] + gamma * ((1 - lmbda_t) * bootstrap[..., t] + lmbda_t * continuation)
        returns.append(following_return)
    return torch.stack(returns[::-1], dim=-1)


def _check_trajectory(rewards, next_values, terminated, done):
    """Checked ``rewards``, ``bootstrap`` (next values, 0 where terminated) and episode ends."""
    rewards, next_values = check_float_pair(rewards, next_values, "next_values")
    terminated = check_flags(terminated, "terminated")
    done = check_flags(done, "done")
    check_same_shape(rewards.shape, next_values=next_values, terminated=terminated, done=done)
    return rewards, bootstrap_values(next_values, terminated), done | terminated


def shift_left(x: torch.Tensor, k: int, fill) -> torch.Tensor:
    """``x[..., t + k]`` at index ``t``, with ``fill`` past the end of the time axis."""
    if k == 0:
        return x
    padding = torch.full((*x.shape[:-1], k), fill, dtype=x.dtype, device=x.device)
    return torch.cat([x[..., k:], padding], dim=-1)
