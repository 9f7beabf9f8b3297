"""Dynamic programming on a known finite model, or on one estimated from experience (model-based learning).

* :mod:`components.planning.dp` -- Bellman backups, policy evaluation, policy iteration, value
  iteration, Q-value iteration and policy extraction (Sutton & Barto, 2nd ed., chapter 4; lecture
  notes 001, 003, 004). All work on a batch of MDPs at once and return a :class:`PlanningResult`.
* :mod:`components.planning.model_learning` -- model-based learning (note 003): count transitions,
  normalise to ``T̂`` and ``R̂``, and plan on the estimate.
* :mod:`components.planning.policy_gradient` -- exact ``v_π`` of a stochastic policy by one linear solve,
  the objective ``J(θ)`` and its exact gradient by autograd (Sutton & Barto chapter 13), and the short
  corridor's closed form (Example 13.1).
* :mod:`components.planning.random_policy` -- :func:`random_policy_task`: a prediction experiment's env,
  random policy and that policy's exact values.
"""

from components.planning.dp import (
    PlanningResult,
    bellman_expectation_backup,
    bellman_optimality_backup,
    greedy_action_mask,
    greedy_policy_from_q,
    greedy_policy_from_v,
    policy_evaluation,
    policy_iteration,
    q_from_v,
    q_value_iteration,
    value_iteration,
)
from components.planning.model_learning import ModelEstimate, estimate_model
from components.planning.policy_gradient import (
    SHORT_CORRIDOR_OPTIMAL_P,
    SHORT_CORRIDOR_OPTIMAL_VALUE,
    exact_policy_gradient,
    policy_objective,
    policy_state_values,
    short_corridor_start_value,
)
from components.planning.random_policy import random_policy_task

__all__ = [
    "PlanningResult",
    "q_from_v",
    "bellman_expectation_backup",
    "bellman_optimality_backup",
    "policy_evaluation",
    "policy_iteration",
    "value_iteration",
    "q_value_iteration",
    "greedy_policy_from_v",
    "greedy_policy_from_q",
    "greedy_action_mask",
    "ModelEstimate",
    "estimate_model",
    "random_policy_task",
    "policy_state_values",
    "policy_objective",
    "exact_policy_gradient",
    "short_corridor_start_value",
    "SHORT_CORRIDOR_OPTIMAL_P",
    "SHORT_CORRIDOR_OPTIMAL_VALUE",
]
