"""Importance-sampling Monte-Carlo: ratio products, importance-weighted and per-decision returns, and the
ordinary and weighted estimators, over trajectories of concatenated episodes.

Off-policy Monte-Carlo evaluates a target policy π from episodes of a behaviour policy μ by reweighting
each return with the probability ratio of the rest of its episode (lecture note 000, "Importance Sampling
for Off-Policy Monte-Carlo"; note 004, "On-policy and off-policy learning"; Sutton & Barto, 2nd ed.,
§5.5-5.9). The per-step log-ratios ``log ρ_t = log π(A_t|S_t) − log μ(A_t|S_t)`` come from
:func:`~components.functional.importance.log_importance_ratios`, which also reports a behaviour
probability 0 for an action the target takes; everything here works from them, in log space where it can
(a product of 200 ratios of 4 is ``2^400``, beyond float64).

=======================================  ==========================================================  ==============
function                                 quantity                                                    S&B 2nd ed.
=======================================  ==========================================================  ==============
:func:`log_cumulative_ratios`            ``log ρ_{t:e} = Σ_{k=t}^{e} log ρ_k``                       eq. 5.3
:func:`cumulative_ratios`                ``ρ_{t:e} = Π_{k=t}^{e} ρ_k``                               eq. 5.3
:func:`importance_weighted_returns`      ``ρ_{t:e} G_t`` (per-episode importance sampling)           eq. 5.4-5.5
:func:`per_decision_returns`             ``G̃_t = ρ_t (r_t + γ G̃_{t+1})``                             §5.9 eq. 5.15
:func:`ordinary_importance_sampling`     ``Σ_i ρ_i G_i / n``                                         eq. 5.5
:func:`weighted_importance_sampling`     ``Σ_i ρ_i G_i / Σ_i ρ_i`` (0 if ``Σ_i ρ_i = 0``)             eq. 5.6
=======================================  ==========================================================  ==============

``e`` is the last step of ``t``'s episode in the trajectory (the book's ``T − 1``). Shapes, flags and the
time index follow the package conventions (:mod:`components.functional`): per-step inputs are ``[*B, T]``,
time last; ``rewards[..., t]`` is the book's ``R_{t+1}``; nothing after a ``done`` enters a product or a
return of an earlier episode. A trajectory that ends without ``done`` ends its last episode there (the
products and returns use the steps seen). These are Monte-Carlo quantities: there is no bootstrap, so a
truncated episode's "return" is only the rewards up to the cut.

**Log-ratio inputs.** ``log_ratios`` are finite or ``−inf`` (``ρ = 0``: the target never takes the
action). NaN and ``+inf`` are refused. The estimators take ``log ρ`` of whole samples (e.g.
``log_cumulative_ratios(...)[..., 0]`` for episodes that start at ``t = 0``).

The incremental, tabular form of these estimators (``C ← C + W``, ``V ← V + (W/C)(G − V)``, §5.6 eq.
5.7-5.8) is :class:`~components.objectives.off_policy_mc.OffPolicyMCLoss`.
"""

from __future__ import annotations

import torch

from components.checks import check_flags, check_float_tensor, check_same_shape, check_unit_interval
from components.functional.returns import discounted_returns

__all__ = [
    "log_cumulative_ratios",
    "cumulative_ratios",
    "importance_weighted_returns",
    "per_decision_returns",
    "ordinary_importance_sampling",
    "weighted_importance_sampling",
]


def log_cumulative_ratios(log_ratios, done, *, exclusive: bool = False) -> torch.Tensor:
    """Log of the importance ratio of the rest of the episode, ``log ρ_{t:e} = Σ_{k=t}^{e} log ρ_k``.

    The product ``ρ_{t:T−1} = Π_{k=t}^{T−1} π(A_k|S_k) / μ(A_k|S_k)`` of Sutton & Barto, 2nd ed., §5.5 eq.
    5.3 is the ratio of the probabilities of the trajectory after ``S_t`` under π and μ; in log space it
    is a reverse cumulative sum, restarted at every episode end (computed backwards over ``T``):
    ``L_t = log ρ_t + L_{t+1}`` within an episode, ``L_e = log ρ_e`` at its last step ``e``.

    With ``exclusive=True`` the step's own ratio is left out: ``log ρ_{t+1:e}`` (0 at ``e``). That is the
    weight ``W`` of an *action*-value update ``Q(S_t, A_t)``, where ``A_t`` is given (§5.6, the
    "Off-policy MC prediction" box: update ``Q(S_t, A_t)`` with ``W``, then ``W ← W ρ_t``).

    Args:
        log_ratios: ``log ρ_t`` ``[*B, T]`` (finite or ``−inf``), e.g. from
            :func:`~components.functional.importance.log_importance_ratios`.
        done: True where the episode ends after step ``t`` ``[*B, T]``.
        exclusive: leave out ``log ρ_t`` itself.

    Returns:
        ``[*B, T]`` in ``log_ratios``' dtype; ``−inf`` where a later ratio in the episode is 0.
    """
    log_ratios, done = _check_log_ratio_trajectory(log_ratios, done)
    n_steps = log_ratios.shape[-1]
    out = torch.empty_like(log_ratios)
    following = torch.zeros_like(log_ratios[..., 0]) if n_steps else None  # log ρ_{t+1:e}
    for t in reversed(range(n_steps)):
        following = torch.where(done[..., t], 0.0, following)
        if exclusive:
            out[..., t] = following
            following = following + log_ratios[..., t]
        else:
            following = following + log_ratios[..., t]
            out[..., t] = following
    return out


def cumulative_ratios(log_ratios, done, *, exclusive: bool = False) -> torch.Tensor:
    """``ρ_{t:e} = Π_{k=t}^{e} ρ_k`` (or ``ρ_{t+1:e}`` with ``exclusive``): ``exp`` of
    :func:`log_cumulative_ratios`, which see (Sutton & Barto, 2nd ed., §5.5 eq. 5.3). ``[*B, T]``, >= 0."""
    return log_cumulative_ratios(log_ratios, done, exclusive=exclusive).exp()


def importance_weighted_returns(rewards, log_ratios, done, gamma: float) -> torch.Tensor:
    """Per-episode importance sampling: the return reweighted by the ratio of the rest of the episode.

    ``ρ_{t:e} G_t``,  ``G_t = r_t + γ r_{t+1} + ... + γ^{e−t} r_e``

    (Sutton & Barto, 2nd ed., §5.5 eq. 5.4: ``E_μ[ρ_{t:T−1} G_t | S_t = s] = v_π(s)``; the terms of the
    ordinary estimator eq. 5.5; lecture note 000's ``G_t^{π/μ}``). Zero where a ratio of the rest of the
    episode is 0.

    Args:
        rewards: ``r_t`` ``[*B, T]``.
        log_ratios: ``log ρ_t`` ``[*B, T]``.
        done: episode ends ``[*B, T]``.
        gamma: discount γ in [0, 1].

    Returns:
        ``[*B, T]`` in the wider floating dtype of ``rewards`` and ``log_ratios``.
    """
    gamma, rewards, log_ratios, done = _check_rewards_and_log_ratios(rewards, log_ratios, done, gamma)
    returns = discounted_returns(rewards, done, gamma)
    return log_cumulative_ratios(log_ratios, done).exp() * returns


def per_decision_returns(rewards, log_ratios, done, gamma: float) -> torch.Tensor:
    """Per-decision importance sampling: each reward weighted only by the ratios of the actions before it.

    ``G̃_t = ρ_t (r_t + γ G̃_{t+1})`` within an episode, ``G̃_e = ρ_e r_e`` at its last step, that is
    ``G̃_t = ρ_t r_t + γ ρ_t ρ_{t+1} r_{t+1} + ... + γ^{e−t} ρ_{t:e} r_e``

    (Sutton & Barto, 2nd ed., §5.9 eq. 5.15 for ``h = T``, computed backwards over ``T``). It has the
    expectation of the per-episode :func:`importance_weighted_returns` ``ρ_{t:e} G_t``, since a ratio
    after a reward has expectation 1 given the past (eq. 5.13-5.14), and usually a smaller variance.
    Where only the last reward of each episode is non-zero (blackjack) the two are equal; with π = μ
    both are ``G_t``. The ordinary estimator from them is the plain mean ``Σ_i G̃_i / n``.

    Args:
        rewards: ``r_t`` ``[*B, T]``.
        log_ratios: ``log ρ_t`` ``[*B, T]``.
        done: episode ends ``[*B, T]``.
        gamma: discount γ in [0, 1].

    Returns:
        ``[*B, T]`` in the wider floating dtype of ``rewards`` and ``log_ratios``.
    """
    gamma, rewards, log_ratios, done = _check_rewards_and_log_ratios(rewards, log_ratios, done, gamma)
    ratios = log_ratios.exp()
    out = torch.empty_like(rewards)
    following = torch.zeros_like(rewards[..., 0]) if rewards.shape[-1] else None  # G̃_{t+1}
    for t in reversed(range(rewards.shape[-1])):
        following = torch.where(done[..., t], 0.0, following)
        following = ratios[..., t] * (rewards[..., t] + gamma * following)
        out[..., t] = following
    return out


def ordinary_importance_sampling(returns, log_ratios, dim: int = -1, mask=None, *, running: bool = False):
    """Ordinary importance sampling: the plain average of the reweighted returns.

    ``V = Σ_{i=1}^{n} ρ_i G_i / n``  (Sutton & Barto, 2nd ed., §5.5 eq. 5.5)

    over the ``n`` samples (episodes, or visits of a state) along ``dim``, ``ρ_i = ρ_{t:T(t)−1}`` the ratio
    of the rest of sample ``i``'s episode. Unbiased for ``v_π``, but its variance can be unbounded.

    Args:
        returns: ``G_i``, any shape.
        log_ratios: ``log ρ_i``, the same shape (finite or ``−inf``).
        dim: the dimension of the samples.
        mask: optional bool, the same shape: the samples that count (others are left out of the sum and of ``n``).
        running: return the estimate after each of the first ``k = 1, 2, ...`` samples along ``dim``
            (the shape of ``returns``; a learning curve over episodes, like the book's Figure 5.3), instead
            of the estimate from all of them (``dim`` reduced).

    Returns:
        The estimate in the wider floating dtype of the inputs; 0 where ``n = 0``. Computed in log space
        (``log Σ ρ G⁺`` and ``log Σ ρ G⁻`` by ``logsumexp``), so products that overflow one by one do not
        overflow unless the estimate itself does.
    """
    returns, log_ratios, mask = _check_samples(returns, log_ratios, mask)
    positive, negative = _log_weighted_sums(returns, log_ratios, mask, dim, running)
    if running:
        count = mask.to(returns.dtype).cumsum(dim)
    else:
        count = mask.to(returns.dtype).sum(dim)
    total = positive.exp() - negative.exp()
    return torch.where(count > 0, total / count.clamp_min(1), torch.zeros((), dtype=returns.dtype))


def weighted_importance_sampling(returns, log_ratios, dim: int = -1, mask=None, *, running: bool = False):
    """Weighted importance sampling: the ratio-weighted average of the returns.

    ``V = Σ_{i=1}^{n} ρ_i G_i / Σ_{i=1}^{n} ρ_i``, and 0 if the denominator is 0
    (Sutton & Barto, 2nd ed., §5.5 eq. 5.6). Biased (towards ``v_μ`` for few samples: with one sample it
    is that sample's return) but consistent, with bounded variance when returns are bounded; usually much
    lower error early on (Example 5.4, Figure 5.3). Its incremental form, eq. 5.7-5.8, is
    :class:`~components.objectives.off_policy_mc.OffPolicyMCLoss`.

    Args and returns: as :func:`ordinary_importance_sampling`; 0 where every ratio is 0 (or ``n = 0``).
    Computed as ``exp(log Σ ρ G⁺ − log Σ ρ) − exp(log Σ ρ G⁻ − log Σ ρ)``: the weights are normalised in
    log space, so ratios of any size work.
    """
    returns, log_ratios, mask = _check_samples(returns, log_ratios, mask)
    positive, negative = _log_weighted_sums(returns, log_ratios, mask, dim, running)
    log_ratios = torch.where(mask, log_ratios, float("-inf"))
    log_total = torch.logcumsumexp(log_ratios, dim) if running else torch.logsumexp(log_ratios, dim)
    some_weight = log_total > float("-inf")
    safe_total = torch.where(some_weight, log_total, 0.0)
    estimate = (positive - safe_total).exp() - (negative - safe_total).exp()
    return torch.where(some_weight, estimate, torch.zeros((), dtype=returns.dtype))


# ---------------------------------------------------------------------------------------------------
# Internals
# ---------------------------------------------------------------------------------------------------


def _check_log_ratios(log_ratios, name: str = "log_ratios") -> torch.Tensor:
    log_ratios = check_float_tensor(log_ratios, name)
    if log_ratios.isnan().any() or (log_ratios == float("inf")).any():
        raise ValueError(
            f"{name} must be finite or −inf (a ratio of 0), without NaN or +inf; compute them with "
            "log_importance_ratios, which reports a behaviour probability of 0 for an action the target takes"
        )
    return log_ratios


def _check_rewards_and_log_ratios(rewards, log_ratios, done, gamma):
    """Checked ``gamma``, and ``rewards``, ``log_ratios`` (both in their wider floating dtype) and ``done``."""
    gamma = check_unit_interval(gamma, "gamma")
    rewards = check_float_tensor(rewards, "rewards")
    log_ratios, done = _check_log_ratio_trajectory(log_ratios, done)
    check_same_shape(rewards.shape, log_ratios=log_ratios, done=done)
    dtype = torch.promote_types(rewards.dtype, log_ratios.dtype)
    return gamma, rewards.to(dtype), log_ratios.to(dtype), done


def _check_log_ratio_trajectory(log_ratios, done) -> tuple[torch.Tensor, torch.Tensor]:
    log_ratios = _check_log_ratios(log_ratios)
    done = check_flags(done, "done").to(log_ratios.device)
    check_same_shape(log_ratios.shape, done=done)
    return log_ratios, done


def _check_samples(returns, log_ratios, mask):
    returns = check_float_tensor(returns, "returns")
    log_ratios = _check_log_ratios(log_ratios)
    if returns.shape != log_ratios.shape:
        raise ValueError(f"returns and log_ratios must have the same shape (one ratio per return), got "
                         f"{tuple(returns.shape)} and {tuple(log_ratios.shape)}")
    if not torch.isfinite(returns).all():
        raise ValueError("returns must be finite")
    if mask is None:
        mask = torch.ones_like(returns, dtype=torch.bool)
    else:
        mask = check_flags(mask, "mask").to(returns.device)
        if mask.shape != returns.shape:
            raise ValueError(f"mask must have the shape of returns {tuple(returns.shape)}, got {tuple(mask.shape)}")
    dtype = torch.promote_types(returns.dtype, log_ratios.dtype)
    return returns.to(dtype), log_ratios.to(dtype), mask


def _log_weighted_sums(returns, log_ratios, mask, dim: int, running: bool):
    """``log Σ ρ G⁺`` and ``log Σ ρ G⁻`` over ``dim`` (cumulative with ``running``), ``−inf`` for empty sums."""
    minus_inf = torch.full((), float("-inf"), dtype=returns.dtype, device=returns.device)
    reduce = torch.logcumsumexp if running else torch.logsumexp
    sums = []
    for part in (returns.clamp_min(0), (-returns).clamp_min(0)):
        log_terms = torch.where(mask & (part > 0), log_ratios + part.log(), minus_inf)
        sums.append(reduce(log_terms, dim))
    return sums
