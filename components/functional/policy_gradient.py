"""The per-step weights of policy-gradient methods: advantages, the episodic discount ``γ^t``, normalisation.

A policy-gradient loss is ``-Σ_t w_t log π(a_t|s_t)``; the methods differ in the weight ``w_t``
(Sutton & Barto, 2nd ed., chapter 13; lecture 004 "reward-to-go"):

* the *reward-to-go* ``G_t`` of REINFORCE (§13.3) -- that is :func:`~components.functional.discounted_returns`,
  not repeated here; with a baseline (§13.4) ``G_t - V(s_t)``;
* the one-step TD error ``δ_t`` of the one-step actor-critic (§13.5) --
  :func:`~components.functional.td_errors`;
* the generalized advantage estimate :func:`generalized_advantage_estimates` (Schulman et al. 2016), the
  ``(γλ)``-discounted sum of TD errors, which runs from ``δ_t`` (λ = 0) to ``G_t - V(s_t)`` (λ = 1); it is
  the λ-return of §12.1 minus the value, the weight of actor-critic with eligibility traces (§13.5) in
  its forward view.

The episodic policy-gradient theorem puts a further factor ``γ^t`` in front of every step, ``t`` counted
from the start of the episode (§13.3, the REINFORCE box): :func:`episode_discounts`. Most implementations
drop it. :func:`normalize_advantages` is the standardisation that PPO implementations apply to the weights.

Shapes, flags and the time index follow the package conventions (:mod:`components.functional`): per-step
tensors are ``[*B, T]``, time last; ``terminated`` zeroes the bootstrap, truncation does not; nothing flows
across a ``done``.
"""

from __future__ import annotations

import torch

from components.checks import (
    check_finite_tensor,
    check_flags,
    check_float_pair,
    check_float_tensor,
    check_lambda,
    check_non_negative,
    check_same_shape,
    check_unit_interval,
)
from components.functional.td import bootstrap_values

__all__ = [
    "generalized_advantage_estimates",
    "generalized_advantage_estimates_unchecked",
    "episode_discounts",
    "normalize_advantages",
]


def generalized_advantage_estimates(rewards, values, next_values, terminated, done, gamma: float,
                                    lmbda) -> torch.Tensor:
    """Generalized advantage estimate: the ``(γλ)``-discounted sum of the TD errors to the episode's end.

    ``Â_t = Σ_{k=0}^{e-t} (γλ)^k δ_{t+k}``,   ``δ_t = r_t + γ (1 - terminated_t) V(s_{t+1}) - V(s_t)``

    where ``e`` is the last step of ``t``'s episode in the trajectory (Schulman et al. 2016, "High-dimensional
    continuous control using generalized advantage estimation", eq. 16; the TD error is Sutton & Barto, 2nd
    ed., §6.1 eq. 6.5). Computed backwards: ``Â_t = δ_t + γ λ_t (1 - done_t) Â_{t+1}``, and ``Â = δ`` at the
    trajectory's last step. A terminated step's ``δ`` has no bootstrap; a truncated one (done, not
    terminated) and the trajectory's last step bootstrap from ``next_values``.

    When ``next_values[..., t] == values[..., t+1]`` inside every episode (as in a rollout), this is the
    λ-return minus the value, ``Â_t = G^λ_t - V(s_t)`` (:func:`~components.functional.lambda_returns` with
    the same arguments, Sutton & Barto §12.1): ``λ = 0`` gives the TD error ``δ_t``
    (:func:`~components.functional.td_errors`), ``λ = 1`` the Monte-Carlo return minus the value
    ``G_t - V(s_t)`` (:func:`~components.functional.discounted_returns` with ``next_values``, §13.4). The
    sum of ``δ`` above is the definition, whatever ``next_values`` holds.

    Args:
        rewards: ``r_t``, shape ``[*B, T]``, finite.
        values: ``V(s_t)``, shape ``[*B, T]``, finite.
        next_values: ``V(s_{t+1})``, shape ``[*B, T]``; ignored (may be NaN) where terminated, finite elsewhere.
        terminated: True where ``s_{t+1}`` is terminal, shape ``[*B, T]``.
        done: True where the episode ended after step ``t`` (terminated or truncated), shape ``[*B, T]``;
            a terminated step counts as done.
        gamma: discount γ in [0, 1].
        lmbda: λ in [0, 1], a number or a ``[*B, T]`` tensor (one λ per step, as
            :func:`~components.functional.lambda_returns` takes it: ``lmbda[..., t]`` weighs continuing past
            ``s_{t+1}``; expand a per-run λ ``[*B]`` with ``lmbda[..., None].expand_as(rewards)``).

    Returns:
        ``Â``, shape ``[*B, T]``, in the wider dtype of ``rewards``, ``values`` and ``next_values``.

    Raises:
        ValueError: naming the argument, for shapes that differ from ``rewards``', NaN or infinite rewards,
            values or (read) next values, flags that are not 0/1, γ or λ outside [0, 1].
    """
    gamma = check_unit_interval(gamma, "gamma")
    rewards, next_values = check_float_pair(rewards, next_values, "next_values")
    values = check_float_tensor(values, "values")
    terminated = check_flags(terminated, "terminated")
    done = check_flags(done, "done")
    check_same_shape(rewards.shape, values=values, next_values=next_values, terminated=terminated, done=done)
    dtype = torch.promote_types(rewards.dtype, values.dtype)
    rewards, values, next_values = rewards.to(dtype), values.to(dtype), next_values.to(dtype)
    check_finite_tensor(rewards, "rewards")
    check_finite_tensor(values, "values")
    check_finite_tensor(next_values, "next_values", where=~terminated)
    lmbda = check_lambda(lmbda, rewards)
    return generalized_advantage_estimates_unchecked(rewards, values, next_values, terminated, done | terminated,
                                                     gamma, lmbda)


def generalized_advantage_estimates_unchecked(rewards: torch.Tensor, values: torch.Tensor, next_values: torch.Tensor,
                                              terminated: torch.Tensor, episode_ends: torch.Tensor, gamma: float,
                                              lmbda) -> torch.Tensor:
    """The kernel of :func:`generalized_advantage_estimates`: ``Â_t = δ_t + γ λ_t (1 - end_t) Â_{t+1}``.

    Unchecked (no data-dependent branch, ``torch.compile`` traces it; the loop runs over the static ``T``):
    ``rewards``, ``values`` and ``next_values`` floating of one dtype, ``terminated`` and ``episode_ends``
    (``done | terminated``) bool, all of shape ``[*B, T]``; ``gamma`` a float, ``lmbda`` a float or a
    ``[*B, T]`` tensor of the rewards' dtype.
    """
    deltas = rewards + gamma * bootstrap_values(next_values, terminated) - values
    n_steps = rewards.shape[-1]
    if n_steps == 0:  # a static shape, not data
        return deltas
    advantages = []
    following = torch.zeros_like(deltas[..., -1])  # nothing follows the trajectory's last step
    for t in reversed(range(n_steps)):
        lmbda_t = lmbda[..., t] if isinstance(lmbda, torch.Tensor) else lmbda
        following = deltas[..., t] + torch.where(episode_ends[..., t], 0.0, gamma * lmbda_t * following)
        advantages.append(following)
    return torch.stack(advantages[::-1], dim=-1)


def episode_discounts(done, gamma: float) -> torch.Tensor:
    """The factor ``γ^t`` of the episodic policy-gradient theorem, ``t`` counted from each episode's start.

    REINFORCE's update is ``θ ← θ + α γ^t G_t ∇ ln π(A_t|S_t, θ)`` (Sutton & Barto, 2nd ed., §13.3, the
    box "REINFORCE: Monte-Carlo Policy-Gradient Control (episodic)"): the gradient of ``J(θ) = v_π(s_0)``
    weighs a step ``t`` steps into the episode by ``γ^t``. ``t`` restarts at 0 after every ``done``; the
    first step of the trajectory is taken as the first step of an episode (a trajectory that starts in
    the middle of an episode gets that episode's factors off by ``γ^{steps before}``).

    Args:
        done: True where the episode ended after step ``t`` (for any reason), shape ``[*B, T]``.
        gamma: discount γ in [0, 1]; ``γ = 1`` gives ones.

    Returns:
        ``γ^t``, shape ``[*B, T]``, in the default dtype (``0^0 = 1``: with ``γ = 0`` only first steps count).
    """
    gamma = check_unit_interval(gamma, "gamma")
    done = check_flags(done, "done")
    if done.ndim == 0:
        raise ValueError("done must have shape [*B, T] (time last), got a scalar")
    index = torch.arange(done.shape[-1], device=done.device)
    starts = torch.cat([torch.ones_like(done[..., :1]), done[..., :-1]], dim=-1)
    episode_start = torch.where(starts, index, 0).cummax(-1).values
    steps = (index - episode_start).to(torch.get_default_dtype())
    return torch.pow(torch.tensor(gamma, dtype=steps.dtype, device=steps.device), steps)


def normalize_advantages(advantages, mask=None, eps: float = 1e-8) -> torch.Tensor:
    """Standardised advantages ``(Â - mean) / (std + eps)`` over all valid entries.

    Not in the book: a variance-reduction heuristic of PPO implementations (OpenAI Baselines, Stable
    Baselines3, CleanRL standardise each minibatch's advantages), which fixes the scale of the policy
    gradient whatever the scale of the rewards. It changes the gradient's direction only through the
    subtracted mean, which acts as a baseline.

    The mean and the standard deviation (with Bessel's correction, ``torch.std``'s default and what those
    implementations use) are taken over every entry of ``advantages`` where ``mask`` is True -- one mean for
    the whole batch, not one per run or per step.

    Args:
        advantages: ``Â``, any shape with at least two entries, finite where valid.
        mask: optional bool tensor of the shape of ``advantages``, True at valid entries (e.g. steps that
            exist in a padded batch), at least two of them. Default: every entry.
        eps: added to the standard deviation, >= 0.

    Returns:
        the standardised advantages, shape and dtype of ``advantages``; **0 where** ``mask`` **is False**
        (so padded steps contribute nothing to a loss).
    """
    advantages = check_float_tensor(advantages, "advantages")
    eps = check_non_negative(eps, "eps")
    if mask is None:
        mask = torch.ones_like(advantages, dtype=torch.bool)
    else:
        mask = check_flags(mask, "mask")
        if mask.shape != advantages.shape:
            raise ValueError(f"mask must have the shape of advantages, {tuple(advantages.shape)}, "
                             f"got {tuple(mask.shape)}")
    n_valid = int(mask.sum())
    if n_valid < 2:
        raise ValueError(f"normalize_advantages needs at least 2 valid entries (a standard deviation), got "
                         f"{n_valid}: advantages has {advantages.numel()} entries and mask selects {n_valid}")
    check_finite_tensor(advantages, "advantages", where=mask)
    valid = advantages[mask]
    normalized = (advantages - valid.mean()) / (valid.std() + eps)
    return torch.where(mask, normalized, torch.zeros((), dtype=advantages.dtype, device=advantages.device))
