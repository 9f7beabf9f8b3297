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
``[*B, T]``; action values and probabilities are ``[*B, T, A]``. The argument checks come from
:mod:`components.checks`; :func:`bootstrap_values` is the one place where termination zeroes the bootstrap,
an unchecked kernel that every target (and the compiled engine,
:class:`~components.loops.fused_control.FusedTabularControl`) calls.
"""

from __future__ import annotations


import torch

from components.checks import (
    check_action_values,
    check_flags,
    check_float_pair,
    check_float_tensor,
    check_probabilities,
    check_same_shape,
    check_unit_interval,
)

__all__ = [
    "td_targets",
    "td_errors",
    "sarsa_targets",
    "expected_sarsa_targets",
    "q_learning_targets",
    "expected_values",
    "bootstrap_values",
]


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
    values = check_float_tensor(values, "values")
    check_same_shape(targets.shape, values=values)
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
    (:func:`~components.functional.greedy_probabilities`) it is the Q-learning target.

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
    rewards = check_float_tensor(rewards, "rewards")
    next_q_values = check_action_values(next_q_values, rewards.shape, "next_q_values")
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
    rewards = check_float_tensor(rewards, "rewards")
    next_q_values = check_action_values(next_q_values, rewards.shape, "next_q_values")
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


# ---------------------------------------------------------------------------------------------------
# The bootstrap rule (a kernel), and what the targets share
# ---------------------------------------------------------------------------------------------------


def bootstrap_values(next_values: torch.Tensor, terminated: torch.Tensor) -> torch.Tensor:
    """``next_values`` with 0 where ``s_{t+1}`` is terminal: ``(1 − terminated_t) · v_{t+1}``.

    Termination zeroes the bootstrap, truncation does not (Sutton & Barto, 2nd ed., §3.4: the value of a
    terminal state is 0; a time limit is not part of the task): this is the one place that does it.
    ``torch.where`` (not a multiplication by ``1 - terminated``) so that a NaN or inf stored for a terminal
    next state cannot leak into a target.

    An unchecked kernel (no data-dependent branch, ``torch.compile`` traces it): ``next_values`` floating
    and ``terminated`` bool, of shapes that broadcast (``[*B, T]`` each); returns their broadcast shape.
    """
    return torch.where(terminated, torch.zeros((), dtype=next_values.dtype, device=next_values.device), next_values)


def _one_step_targets(rewards, next_values, terminated, gamma, next_values_name: str) -> torch.Tensor:
    gamma = check_unit_interval(gamma, "gamma")
    rewards, next_values = check_float_pair(rewards, next_values, next_values_name)
    terminated = check_flags(terminated, "terminated")
    check_same_shape(rewards.shape, **{next_values_name: next_values, "terminated": terminated})
    return rewards + gamma * bootstrap_values(next_values, terminated)


def _expected_values(q_values, probabilities, q_name: str, probabilities_name: str) -> torch.Tensor:
    q_values = check_float_tensor(q_values, q_name)
    probabilities = check_probabilities(probabilities, q_values.shape, probabilities_name)
    dtype = torch.promote_types(q_values.dtype, probabilities.dtype)
    return (probabilities.to(dtype) * q_values.to(dtype)).sum(-1)
