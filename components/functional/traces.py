"""Eligibility traces: one-step updates of the backward view of TD(λ) and SARSA(λ).

A trace ``e`` has one entry per parameter and remembers how recently and how often each parameter
took part in an estimate. After each step the backward view moves every parameter in proportion
to its trace: ``w ← w + α δ_t e_t`` (Sutton & Barto, 2nd ed., §12.2; lecture note 000 "Backward view
Sarsa(λ)"). The functions here compute ``e_t`` from ``e_{t-1}`` and the current gradient ``x_t``:

* :func:`accumulating_trace` -- TD(λ) and SARSA(λ): ``e ← γλ e + x``.
* :func:`replacing_trace` -- binary features and tables: ``e ← γλ e``, then ``e = 1`` where ``x = 1``.
* :func:`dutch_trace` -- true online TD(λ): ``e ← γλ e + (1 - α γλ eᵀx) x``.
* :func:`reset_traces` -- ``e ← 0`` for the runs whose episode starts.

Shapes. ``trace`` and ``features`` have the same shape ``[*R, *F]``: ``*R`` a batch of independent runs
(possibly empty), ``*F`` the parameter shape. For a tabular ``V`` the gradient ``x`` of ``V(s_t)`` is the
one-hot of ``s_t`` (``*F = [S]``); for a tabular ``Q`` it is the one-hot of ``(s_t, a_t)`` (``*F = [S, A]``);
for linear features it is the feature vector ``x(s_t)`` (``*F = [d]``). All functions are elementwise
except :func:`dutch_trace`, which needs ``eᵀx`` and therefore must be told how many trailing dims are
``*F``. Each function returns a new tensor and leaves its inputs unchanged.
"""

from __future__ import annotations

import torch

from components.checks import check_flags, check_float_tensor, check_non_negative, check_unit_interval

__all__ = ["accumulating_trace", "replacing_trace", "dutch_trace", "reset_traces"]


def accumulating_trace(trace, features, gamma: float, lmbda: float) -> torch.Tensor:
    """Accumulating trace ``e_t = γλ e_{t-1} + x_t``.

    Sutton & Barto, 2nd ed., §12.2 eq. 12.5 (TD(λ), with ``x_t = ∇v̂(s_t)``) and §12.7 (SARSA(λ), with
    ``x_t = ∇q̂(s_t, a_t)``). A state visited twice gets a trace above 1. Summed over an episode, the
    updates ``α δ_t e_t`` with this trace equal the offline λ-return updates (§12.2).

    Args:
        trace: ``e_{t-1}``, shape ``[*R, *F]``.
        features: ``x_t``, same shape (bool or 0/1 one-hots are fine).
        gamma: discount γ in [0, 1].
        lmbda: trace decay λ in [0, 1].

    Returns:
        ``e_t``, same shape as ``trace``.
    """
    trace, features = _check_trace_and_features(trace, features)
    decay = _decay(gamma, lmbda)
    return decay * trace + features


def replacing_trace(trace, features, gamma: float, lmbda: float, clear_other_actions: bool = False) -> torch.Tensor:
    """Replacing trace: ``e_t = 1`` where ``x_t = 1``, else ``γλ e_{t-1}``.

    Sutton & Barto, 2nd ed., §12.5 eq. 12.12 (Singh & Sutton, 1996), defined for binary features
    (tables, tile coding): a revisited feature's trace is reset to 1 instead of growing above 1.
    When each feature is active at most once per episode it equals :func:`accumulating_trace`.

    ``clear_other_actions=True`` is the tabular SARSA(λ) variant of Singh & Sutton (1996) and of the
    book's first edition (§7.8): on a visit to ``(s, a)`` the traces of the other actions of state ``s``
    are set to 0, ``e(s, a') = 0`` for ``a' ≠ a``. The last dim of ``trace`` is then taken to be the
    action, and the dims before it (after the runs) the state, e.g. ``[n_runs, S, A]``.

    Args:
        trace: ``e_{t-1}``, shape ``[*R, *F]``.
        features: ``x_t``, same shape, binary (0/1 or bool).
        gamma: discount γ in [0, 1].
        lmbda: trace decay λ in [0, 1].
        clear_other_actions: also zero the traces of the other actions of each visited state.

    Returns:
        ``e_t``, same shape as ``trace``.
    """
    trace, features = _check_trace_and_features(trace, features)
    if not ((features == 0) | (features == 1)).all():
        raise ValueError("features must be binary (0 or 1) for a replacing trace; use accumulating_trace otherwise")
    decayed = _decay(gamma, lmbda) * trace
    if clear_other_actions:
        if trace.ndim < 2:
            raise ValueError(
                f"clear_other_actions needs a trace of shape [*R, *S, A] (actions last), got shape {tuple(trace.shape)}"
            )
        state_visited = (features != 0).any(-1, keepdim=True)
        # A visited state's row becomes the one-hot of the action taken: 1 there, 0 for the others.
        return torch.where(state_visited, features, decayed)
    return torch.where(features != 0, features, decayed)


def dutch_trace(trace, features, gamma: float, lmbda: float, alpha: float, *, feature_dims: int) -> torch.Tensor:
    """Dutch trace of true online TD(λ): ``e_t = γλ e_{t-1} + (1 - α γλ e_{t-1}ᵀ x_t) x_t``.

    Sutton & Barto, 2nd ed., §12.5 eq. 12.11 (van Seijen & Sutton, 2014). ``e_{t-1}ᵀ x_t`` is the dot
    product over the parameter dims, one number per run. With ``α = 0`` it is the accumulating trace.

    Args:
        trace: ``e_{t-1}``, shape ``[*R, *F]``.
        features: ``x_t``, same shape.
        gamma: discount γ in [0, 1].
        lmbda: trace decay λ in [0, 1].
        alpha: the step size α of the updates that use this trace, >= 0.
        feature_dims: keyword-only, required: how many trailing dims are parameter dims ``*F`` (the rest
            are runs). ``1`` for features ``[n_runs, d]`` or a V table ``[n_runs, S]``; ``2`` for a
            Q table ``[n_runs, S, A]``. There is no default because a wrong one silently computes
            ``eᵀx`` per row instead of per run.

    Returns:
        ``e_t``, same shape as ``trace``.
    """
    trace, features = _check_trace_and_features(trace, features)
    alpha = check_non_negative(alpha, "alpha")
    if isinstance(feature_dims, bool) or not isinstance(feature_dims, int) or not 1 <= feature_dims <= trace.ndim:
        raise ValueError(
            f"feature_dims must be an integer from 1 to trace.ndim = {trace.ndim} (the number of trailing "
            f"parameter dims), got {feature_dims!r}"
        )
    decay = _decay(gamma, lmbda)
    parameter_dims = tuple(range(-feature_dims, 0))
    overlap = (trace * features).sum(dim=parameter_dims, keepdim=True)  # e_{t-1}ᵀ x_t, per run
    return decay * trace + (1 - alpha * decay * overlap) * features


def reset_traces(trace, episode_start_mask) -> torch.Tensor:
    """Zero the traces of the runs whose episode starts: ``e ← 0`` where ``episode_start_mask``.

    A trace carries credit within one episode only (``E_0(s, a) = 0`` at the start of every episode in
    the SARSA(λ) algorithm, lecture note 000; ``z_{-1} = 0``, Sutton & Barto, 2nd ed., §12.2).

    Args:
        trace: shape ``[*R, *F]``.
        episode_start_mask: bool, shape ``[*R]`` (the leading dims of ``trace``): True for the runs whose
            next update is the first step of a new episode.

    Returns:
        the trace with those runs zeroed, same shape.
    """
    trace = check_float_tensor(trace, "trace")
    episode_start_mask = check_flags(episode_start_mask, "episode_start_mask").to(trace.device)
    if episode_start_mask.shape != trace.shape[: episode_start_mask.ndim]:
        raise ValueError(
            f"episode_start_mask must have the shape of the run dims of trace (its leading dims), got "
            f"{tuple(episode_start_mask.shape)} for a trace of shape {tuple(trace.shape)}"
        )
    mask = episode_start_mask.reshape(episode_start_mask.shape + (1,) * (trace.ndim - episode_start_mask.ndim))
    return torch.where(mask, torch.zeros((), dtype=trace.dtype, device=trace.device), trace)


# ---------------------------------------------------------------------------------------------------
# Internals
# ---------------------------------------------------------------------------------------------------


def _decay(gamma, lmbda) -> float:
    return check_unit_interval(gamma, "gamma") * check_unit_interval(lmbda, "lmbda")


def _check_trace_and_features(trace, features) -> tuple[torch.Tensor, torch.Tensor]:
    trace = check_float_tensor(trace, "trace")
    if features is None:
        raise ValueError("features is required, got None")
    features = torch.as_tensor(features, device=trace.device)
    if features.shape != trace.shape:
        raise ValueError(
            f"features must have the shape of trace, {tuple(trace.shape)}, got {tuple(features.shape)}"
        )
    if features.is_complex():
        raise ValueError(f"features must be real, got dtype {features.dtype}")
    return trace, features.to(trace.dtype)
