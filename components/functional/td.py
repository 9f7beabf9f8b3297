"""One-step TD errors and targets: TD(0), SARSA, Expected SARSA, Q-learning.

All four targets are the same sum, ``r_t + γ (1 - terminated_t) · (value of s_{t+1})``; they differ only in
how the value of the next state is estimated (lecture note 000 "Relationship between DP and TD"):

==================  ===============================================  =====================
target              value of ``s_{t+1}``                             Sutton & Barto 2nd ed.
==================  ===============================================  =====================
TD(0)               ``V(s_{t+1})``                                   §6.1, eq. 6.2
SARSA               ``Q(s_{t+1}, a_{t+1})``, the action taken next   §6.4, eq. 6.7
Expected SARSA      ``Σ_a π(a|s_{t+1}) Q(s_{t+1}, a)``               §6.6, eq. 6.9
Q-learning          ``max_a Q(s_{t+1}, a)``                          §6.5, eq. 6.8
==================  ===============================================  =====================

Shapes and flags follow the package conventions (:mod:`components.functional`): per-step tensors are
``[*B, T]``; action values and probabilities are ``[*B, T, A]``. This module also holds the input checks
shared by :mod:`~components.functional.returns` and :mod:`~components.functional.traces`, and
:func:`_bootstrap_values`, the one place where termination zeroes the bootstrap.
"""

from __future__ import annotations


import torch

from components.checks import check_count as _check_count
from components.checks import check_non_negative as _check_non_negative
from components.checks import check_unit_interval as _check_unit_interval

__all__ = [
    "td_targets",
    "td_errors",
    "sarsa_targets",
    "expected_sarsa_targets",
    "q_learning_targets",
    "expected_values",
    "greedy_probabilities",
]

_PROBABILITY_ATOL = 1e-5  # the slack FiniteModel and the planners allow on probability rows


# ---------------------------------------------------------------------------------------------------
# One-step targets
# ---------------------------------------------------------------------------------------------------


def td_targets(rewards, next_values, terminated, gamma: float) -> torch.Tensor:
    """One-step TD target, shared by TD(0), SARSA, Expected SARSA and Q-learning.

    ``target_t = r_t + γ (1 - terminated_t) v_{t+1}``

    where ``v_{t+1} = next_values[..., t]`` is whatever estimate of the value of ``s_{t+1}`` the method
    uses (Sutton & Barto, 2nd ed., §6.1, eq. 6.2 for ``v_{t+1} = V(s_{t+1})``). Where ``terminated`` is
    True, ``next_values`` is ignored (it may even be NaN): the value of a terminal state is 0.

    Args:
        rewards: ``r_t = R_{t+1}``, shape ``[*B, T]``.
        next_values: value estimate of ``s_{t+1}``, shape ``[*B, T]``.
        terminated: True where ``s_{t+1}`` is terminal, shape ``[*B, T]``.
        gamma: discount γ in [0, 1].

    Returns:
        the targets, shape ``[*B, T]``.
    """
    return _one_step_targets(rewards, next_values, terminated, gamma, "next_values")


def td_errors(rewards, values, next_values, terminated, gamma: float) -> torch.Tensor:
    """TD error ``δ_t = r_t + γ (1 - terminated_t) V(s_{t+1}) - V(s_t)``.

    Sutton & Barto, 2nd ed., §6.1, eq. 6.5: the error of ``V(s_t)`` against the one-step target
    :func:`td_targets`. With action values (``values = Q(s_t, a_t)``, ``next_values = Q(s_{t+1},
    a_{t+1})``) it is SARSA's error, the ``δ_t`` of SARSA(λ) (§12.7).

    Args:
        rewards: ``r_t``, shape ``[*B, T]``.
        values: ``V(s_t)``, shape ``[*B, T]``.
        next_values: ``V(s_{t+1})``, shape ``[*B, T]``; ignored where terminated.
        terminated: True where ``s_{t+1}`` is terminal, shape ``[*B, T]``.
        gamma: discount γ in [0, 1].

    Returns:
        ``δ``, shape ``[*B, T]``.
    """
    targets = td_targets(rewards, next_values, terminated, gamma)
    values = _as_float_tensor(values, "values")
    _check_same_shape(targets.shape, values=values)
    return targets - values.to(torch.promote_types(targets.dtype, values.dtype))


def sarsa_targets(rewards, next_action_values, terminated, gamma: float) -> torch.Tensor:
    """SARSA target ``r_t + γ (1 - terminated_t) Q(s_{t+1}, a_{t+1})``.

    Sutton & Barto, 2nd ed., §6.4, eq. 6.7: bootstrap from the action the policy actually takes next,
    which makes SARSA on-policy.

    Args:
        rewards: ``r_t``, shape ``[*B, T]``.
        next_action_values: ``Q(s_{t+1}, a_{t+1})``, shape ``[*B, T]``; ignored where terminated.
        terminated: True where ``s_{t+1}`` is terminal, shape ``[*B, T]``.
        gamma: discount γ in [0, 1].

    Returns:
        the targets, shape ``[*B, T]``.
    """
    return _one_step_targets(rewards, next_action_values, terminated, gamma, "next_action_values")


def expected_sarsa_targets(rewards, next_q_values, next_probabilities, terminated, gamma: float) -> torch.Tensor:
    """Expected SARSA target ``r_t + γ (1 - terminated_t) Σ_a π(a|s_{t+1}) Q(s_{t+1}, a)``.

    Sutton & Barto, 2nd ed., §6.6, eq. 6.9: the expectation of SARSA's target over the next action,
    which removes the variance of sampling ``a_{t+1}``. With the greedy policy
    (:func:`greedy_probabilities`) it is the Q-learning target.

    Args:
        rewards: ``r_t``, shape ``[*B, T]``.
        next_q_values: ``Q(s_{t+1}, ·)``, shape ``[*B, T, A]``; ignored where terminated.
        next_probabilities: ``π(·|s_{t+1})`` of the target policy, shape ``[*B, T, A]``, non-negative rows
            summing to 1 (within 1e-5).
        terminated: True where ``s_{t+1}`` is terminal, shape ``[*B, T]``.
        gamma: discount γ in [0, 1].

    Returns:
        the targets, shape ``[*B, T]``.
    """
    rewards = _as_float_tensor(rewards, "rewards")
    next_q_values = _check_action_values(next_q_values, rewards.shape, "next_q_values")
    next_values = _expected_values(next_q_values, next_probabilities, "next_q_values", "next_probabilities")
    return _one_step_targets(rewards, next_values, terminated, gamma, "next_q_values")


def q_learning_targets(rewards, next_q_values, terminated, gamma: float) -> torch.Tensor:
    """Q-learning target ``r_t + γ (1 - terminated_t) max_a Q(s_{t+1}, a)``.

    Sutton & Barto, 2nd ed., §6.5, eq. 6.8: bootstrap from the greedy action whatever action the
    behaviour policy takes next, which makes Q-learning off-policy.

    Args:
        rewards: ``r_t``, shape ``[*B, T]``.
        next_q_values: ``Q(s_{t+1}, ·)``, shape ``[*B, T, A]``; ignored where terminated.
        terminated: True where ``s_{t+1}`` is terminal, shape ``[*B, T]``.
        gamma: discount γ in [0, 1].

    Returns:
        the targets, shape ``[*B, T]``.
    """
    rewards = _as_float_tensor(rewards, "rewards")
    next_q_values = _check_action_values(next_q_values, rewards.shape, "next_q_values")
    return _one_step_targets(rewards, next_q_values.amax(-1), terminated, gamma, "next_q_values")


# ---------------------------------------------------------------------------------------------------
# Helpers on action values
# ---------------------------------------------------------------------------------------------------


def expected_values(q_values, probabilities) -> torch.Tensor:
    """State values under a policy: ``V(s) = Σ_a π(a|s) Q(s, a)`` over the last dim.

    Sutton & Barto, 2nd ed., §3.5 (``v_π`` in terms of ``q_π`` and ``π``).

    Args:
        q_values: ``Q(s, ·)``, shape ``[..., A]``.
        probabilities: ``π(·|s)``, same shape, non-negative rows summing to 1 (within 1e-5).

    Returns:
        ``V``, shape ``[...]``.
    """
    return _expected_values(q_values, probabilities, "q_values", "probabilities")


def greedy_probabilities(q_values) -> torch.Tensor:
    """The greedy policy of ``Q`` as probabilities, uniform over tied maxima.

    ``π(a|s) = 1 / |argmax|`` if ``Q(s, a) = max_a' Q(s, a')``, else 0. Ties are exact (a fresh table of
    zeros is uniform). ``Σ_a π(a|s) Q(s, a) = max_a Q(s, a)``, so Expected SARSA with this policy is
    Q-learning (Sutton & Barto, 2nd ed., §6.6).

    Args:
        q_values: ``Q(s, ·)``, shape ``[..., A]``.

    Returns:
        probabilities of the same shape and dtype.
    """
    q_values = _as_float_tensor(q_values, "q_values")
    is_greedy = (q_values == q_values.amax(-1, keepdim=True)).to(q_values.dtype)
    return is_greedy / is_greedy.sum(-1, keepdim=True)


# ---------------------------------------------------------------------------------------------------
# Internals, shared with returns.py and traces.py
# ---------------------------------------------------------------------------------------------------


def _one_step_targets(rewards, next_values, terminated, gamma, next_values_name: str) -> torch.Tensor:
    gamma = _check_unit_interval(gamma, "gamma")
    rewards, next_values = _float_pair(rewards, next_values, next_values_name)
    terminated = _as_flags(terminated, "terminated")
    _check_same_shape(rewards.shape, **{next_values_name: next_values, "terminated": terminated})
    return rewards + gamma * _bootstrap_values(next_values, terminated)


def _bootstrap_values(next_values: torch.Tensor, terminated: torch.Tensor) -> torch.Tensor:
    """``next_values`` with 0 where ``s_{t+1}`` is terminal.

    Termination zeroes the bootstrap, truncation does not: this is the one place that does it.
    ``torch.where`` (not a multiplication by ``1 - terminated``) so that NaN or inf stored for a
    terminal next state cannot leak into a target.
    """
    return torch.where(terminated, torch.zeros((), dtype=next_values.dtype, device=next_values.device), next_values)


def _expected_values(q_values, probabilities, q_name: str, probabilities_name: str) -> torch.Tensor:
    q_values = _as_float_tensor(q_values, q_name)
    probabilities = _check_probabilities(probabilities, q_values.shape, probabilities_name)
    dtype = torch.promote_types(q_values.dtype, probabilities.dtype)
    return (probabilities.to(dtype) * q_values.to(dtype)).sum(-1)


def _check_probabilities(probabilities, expected_shape: torch.Size, name: str) -> torch.Tensor:
    probabilities = _as_float_tensor(probabilities, name)
    if probabilities.shape != expected_shape:
        raise ValueError(
            f"{name} must have the shape of the action values, {tuple(expected_shape)}, "
            f"got {tuple(probabilities.shape)}"
        )
    if not torch.isfinite(probabilities).all() or (probabilities < 0).any():
        raise ValueError(f"{name} has negative or non-finite probabilities")
    sums = probabilities.sum(-1)
    off = (sums - 1).abs() > _PROBABILITY_ATOL
    if off.any():
        index = off.nonzero()[0].tolist()
        raise ValueError(
            f"{name} must sum to 1 over actions (the last dim): {name}[{', '.join(map(str, index))}, :] "
            f"sums to {sums[tuple(index)].item():.6g}"
        )
    return probabilities


def _check_action_values(q_values, per_step_shape: torch.Size, name: str) -> torch.Tensor:
    q_values = _as_float_tensor(q_values, name)
    if q_values.shape[:-1] != per_step_shape or q_values.ndim == 0:
        raise ValueError(
            f"{name} must have shape [*B, T, A] = {tuple(per_step_shape)} + (A,) to match rewards "
            f"{tuple(per_step_shape)}, got {tuple(q_values.shape)}"
        )
    return q_values


def _as_float_tensor(x, name: str) -> torch.Tensor:
    """``x`` as a floating tensor (integers become the default dtype; float dtypes are kept)."""
    if x is None:
        raise ValueError(f"{name} is required, got None")
    x = torch.as_tensor(x)
    if x.dtype == torch.bool or x.is_complex():
        raise ValueError(f"{name} must be a real floating tensor, got dtype {x.dtype}")
    if not x.is_floating_point():
        x = x.to(torch.get_default_dtype())
    return x


def _float_pair(rewards, next_values, next_values_name: str) -> tuple[torch.Tensor, torch.Tensor]:
    """``rewards`` and ``next_values`` as tensors of one floating dtype (the wider of the two)."""
    rewards = _as_float_tensor(rewards, "rewards")
    next_values = _as_float_tensor(next_values, next_values_name)
    dtype = torch.promote_types(rewards.dtype, next_values.dtype)
    return rewards.to(dtype), next_values.to(dtype)


def _as_flags(x, name: str) -> torch.Tensor:
    """``x`` as a bool tensor; numeric 0/1 flags are accepted."""
    if x is None:
        raise ValueError(f"{name} is required, got None")
    x = torch.as_tensor(x)
    if x.dtype != torch.bool:
        if not ((x == 0) | (x == 1)).all():
            raise ValueError(f"{name} must be boolean flags (or 0/1), got values other than 0 and 1")
        x = x != 0
    return x


def _check_same_shape(expected_shape: torch.Size, **tensors: torch.Tensor) -> None:
    """All per-step inputs share the shape of ``rewards``, ``[*B, T]`` with time last."""
    if len(expected_shape) == 0:
        raise ValueError("rewards must have shape [*B, T] (time last), got a scalar")
    for name, tensor in tensors.items():
        if tensor.shape != expected_shape:
            hint = ""
            if tensor.shape == expected_shape + (1,) or tensor.shape + (1,) == expected_shape:
                hint = " (TorchRL stores rewards and done flags as [*B, T, 1]: squeeze the last dim first)"
            raise ValueError(
                f"{name} has shape {tuple(tensor.shape)} but rewards has shape {tuple(expected_shape)}; "
                f"every per-step input must have the same shape [*B, T], time last{hint}"
            )
