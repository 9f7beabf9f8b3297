"""Importance-sampling ratios ``ρ = π(a|s) / μ(a|s)``, computed in log space with the μ = 0 case reported.

Off-policy learning evaluates a *target* policy π from data of a *behaviour* policy μ (lecture note 000,
"Off-Policy Learning", "Importance Sampling"; Sutton & Barto, 2nd ed., §5.5). An expectation under π is an
expectation under μ reweighted by

    ``ρ_t = π(A_t|S_t) / μ(A_t|S_t)``   (S&B eq. 5.3 for one step; products of them for whole episodes),

which needs *coverage*: ``π(a|s) > 0`` implies ``μ(a|s) > 0``. Every transition the kit collects stores
``log μ(A_t|S_t)`` (key ``action_log_prob``, written by the actor that chose the action), so ratios can be
computed later against any target policy.

**Log space.** Products of ratios over an episode under- and overflow quickly (blackjack with a random
behaviour policy has ratios of 2 per step; a 200-step grid episode ``2^200``); sums of log-ratios do not.
``log ρ = log π − log μ``.

**The three cases at one step**

* ``π > 0``, ``μ > 0``: ``log ρ = log π − log μ``, finite.
* ``π = 0`` (``log π = −inf``): ``ρ = 0`` -- the target policy would never have taken this action, so the
  rest of the episode carries no weight. This holds even where ``μ = 0`` too (the action could not have
  been taken; a stored impossible action is harmless when π also excludes it).
* ``π > 0``, ``μ = 0``: coverage is violated; the data claims the behaviour policy took an action it
  could not take, or the stored log-probabilities are wrong. ``ρ`` would be infinite: this is reported as
  an error naming the first offending index, never divided by.
"""

from __future__ import annotations

import torch

from components.checks import check_float_tensor

__all__ = ["log_importance_ratios", "importance_ratios", "log_probabilities_of_actions"]


def log_importance_ratios(target_log_probs, behaviour_log_probs) -> torch.Tensor:
    """Per-step log importance ratios ``log ρ_t = log π(A_t|S_t) − log μ(A_t|S_t)``.

    Sutton & Barto, 2nd ed., §5.5 eq. 5.3 (the per-step factor of the episode ratio); lecture note 000,
    "Importance Sampling for Off-Policy Monte-Carlo / TD".

    Args:
        target_log_probs: ``log π(A_t|S_t)``, any shape; ``−inf`` where π gives the action probability 0.
        behaviour_log_probs: ``log μ(A_t|S_t)``, the same shape (e.g. the stored ``action_log_prob``).

    Returns:
        ``log ρ`` in the wider floating dtype of the two: ``−inf`` where ``π = 0`` (whatever μ), finite
        elsewhere.

    Raises:
        ValueError: the shapes differ; a log-probability is NaN or ``+inf`` or above 0 (beyond rounding,
            1e-6); or ``μ = 0`` where ``π > 0`` (coverage violated), naming the first such index.
    """
    target = _check_log_probabilities(target_log_probs, "target_log_probs")
    behaviour = _check_log_probabilities(behaviour_log_probs, "behaviour_log_probs")
    if target.shape != behaviour.shape:
        raise ValueError(
            f"target_log_probs and behaviour_log_probs must have the same shape, got {tuple(target.shape)} "
            f"and {tuple(behaviour.shape)}"
        )
    dtype = torch.promote_types(target.dtype, behaviour.dtype)
    target, behaviour = target.to(dtype), behaviour.to(dtype)
    target_impossible = target == float("-inf")
    uncovered = (behaviour == float("-inf")) & ~target_impossible
    if uncovered.any():
        index = uncovered.nonzero()[0].tolist()
        where = ", ".join(map(str, index))
        raise ValueError(
            f"behaviour probability 0 for an action the target policy takes: at index [{where}] "
            f"μ(a|s) = 0 but π(a|s) = {target[tuple(index)].exp().item():.6g}. Importance sampling needs "
            "coverage (π(a|s) > 0 must imply μ(a|s) > 0); check the stored action_log_prob and the "
            "behaviour policy's exploration"
        )
    minus_inf = torch.full((), float("-inf"), dtype=dtype, device=target.device)
    # where(), not subtraction, so that −inf − (−inf) = NaN never appears where both are 0.
    return torch.where(target_impossible, minus_inf, target - torch.where(target_impossible, 0.0, behaviour))


def importance_ratios(target_log_probs, behaviour_log_probs) -> torch.Tensor:
    """Per-step importance ratios ``ρ_t = π(A_t|S_t) / μ(A_t|S_t)`` = ``exp(log ρ_t)``.

    See :func:`log_importance_ratios` for the arguments, the π = 0 and μ = 0 cases and the errors.
    Returns ``ρ >= 0``, 0 where ``π = 0``.
    """
    return log_importance_ratios(target_log_probs, behaviour_log_probs).exp()


def log_probabilities_of_actions(probabilities, actions) -> torch.Tensor:
    """``log π(A_t|S_t)``: the log of ``probabilities[..., A_t]`` for the stored actions.

    Args:
        probabilities: ``π(·|S_t)``, shape ``[*B, A]``, non-negative.
        actions: integer action indices, shape ``[*B]``, in ``[0, A)``.

    Returns:
        ``[*B]``, ``−inf`` where the probability is 0.
    """
    probabilities = check_float_tensor(probabilities, "probabilities")
    actions = torch.as_tensor(actions, device=probabilities.device)
    if actions.is_floating_point() or actions.dtype == torch.bool:
        raise ValueError(f"actions must be integer indices, got dtype {actions.dtype}")
    if probabilities.ndim == 0 or probabilities.shape[:-1] != actions.shape:
        raise ValueError(
            f"probabilities must have shape [*B, A] with *B = actions' shape {tuple(actions.shape)}, "
            f"got {tuple(probabilities.shape)}"
        )
    n_actions = probabilities.shape[-1]
    if ((actions < 0) | (actions >= n_actions)).any():
        raise ValueError(f"actions must lie in [0, {n_actions}), got values from {actions.min().item()} "
                         f"to {actions.max().item()}")
    if (probabilities < 0).any() or not torch.isfinite(probabilities).all():
        raise ValueError("probabilities must be finite and non-negative")
    return probabilities.gather(-1, actions.long().unsqueeze(-1)).squeeze(-1).log()


def _check_log_probabilities(x, name: str) -> torch.Tensor:
    x = check_float_tensor(x, name)
    if x.isnan().any() or (x > 1e-6).any():
        raise ValueError(f"{name} must be log-probabilities: <= 0, −inf allowed, no NaN; "
                         f"got values up to {x.nan_to_num(nan=float('inf')).max().item():.6g}")
    return x
