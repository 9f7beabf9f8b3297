"""Dynamic programming on a known finite model: policy evaluation, policy iteration, value iteration.

Every planner here applies one of two *Bellman backups* again and again, each time to all states at once
(a synchronous sweep). With ``T(s, a, s') = P[s, a, s']`` and ``R(s, a, s')`` from a
:class:`~components.envs.model.FiniteModel` (lecture notes 001, 003 and 004; Sutton & Barto, 2nd ed.,
chapter 4):

* expectation backup (policy evaluation, S&B §4.1):
  ``V_{k+1}(s) = Σ_a π(a|s) Σ_s' T(s,a,s') [R(s,a,s') + γ V_k(s')]``
* optimality backup (value iteration, S&B §4.4):
  ``V_{k+1}(s) = max_a Σ_s' T(s,a,s') [R(s,a,s') + γ V_k(s')]``

Both are built from the one-step lookahead :func:`q_from_v`. Policy extraction (S&B §4.2, "policy
improvement") is the argmax of that lookahead.

Conventions shared by all functions:

* Shapes: ``P`` and ``R`` are ``[*B, S, A, S]``, values ``V`` are ``[*B, S]``, action values ``Q`` are
  ``[*B, S, A]`` and a deterministic policy is ``[*B, S]`` of action indices. ``*B`` is any batch of
  MDPs (or of value tables / policies broadcastable against it); nothing loops over states, actions or
  batch elements.
* Terminal states have value 0: the value of a terminal state is forced to 0 wherever it is read.
* ``gamma=None`` means the model's own discount ``model.gamma``.
* Planners stop when ``max |V_{k+1}(s) - V_k(s)| < tol``, the maximum taken over all states *and* all
  MDPs of the batch (so a batch stops together, when its slowest member has converged). ``tol`` is
  absolute, in units of reward.
* Planners compute in float64 (a tolerance of 1e-8 is below float32 resolution for values of order 10)
  and return tensors in the model's dtype.

TorchRL has no dynamic-programming planners, hence this module.
"""

from __future__ import annotations

import dataclasses
import math

import torch

from components.checks import check_count, check_discount, check_non_negative, check_positive, check_probability_rows
from components.envs.model import FiniteModel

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
]



@dataclasses.dataclass(frozen=True)
class PlanningResult:
    """What every planner returns.

    Attributes:
        values: state values ``V(s)``, shape ``[*B, S]``; 0 at terminal states.
        q_values: action values ``Q(s, a) = Σ_s' T(s,a,s') [R(s,a,s') + γ V(s')]``, shape ``[*B, S, A]``.
            For value iteration and Q-iteration ``values == q_values.max(-1)`` exactly.
        policy: greedy policy of ``q_values``, shape ``[*B, S]``, dtype long. Actions within ``tol`` of
            the best count as tied and the lowest index wins (values are only accurate to about ``tol``).
            For :func:`policy_evaluation` this is the *improved* policy, not the one evaluated.
        sweeps: number of sweeps done (for :func:`policy_iteration`: number of evaluate-improve
            iterations).
        converged: whether the stopping criterion ``max |ΔV| < tol`` was met before the sweep budget ran
            out (for policy iteration: the policy became stable and its last evaluation converged).
        deltas: ``max |V_{k+1} - V_k|`` after each sweep, over all states and batch elements, for
            plotting convergence (for :func:`q_value_iteration`: ``max |Q_{k+1} - Q_k|``; for policy
            iteration: the change of the evaluated values per iteration).
    """

    values: torch.Tensor
    q_values: torch.Tensor
    policy: torch.Tensor
    sweeps: int
    converged: bool
    deltas: list[float]


# ---------------------------------------------------------------------------------------------------
# Bellman backups: small pure functions
# ---------------------------------------------------------------------------------------------------


def q_from_v(model: FiniteModel, V: torch.Tensor, gamma: float | None = None) -> torch.Tensor:
    """One-step lookahead from state values to action values.

    ``Q(s, a) = Σ_s' T(s, a, s') [R(s, a, s') + γ V(s')]  =  r(s, a) + γ Σ_s' T(s, a, s') V(s')``

    with ``V(s') = 0`` forced for terminal ``s'`` (lecture note 003 "Bellman equations"; Sutton &
    Barto, 2nd ed., §4.2, eq. 4.6).

    Args:
        model: the MDP, ``P`` and ``R`` of shape ``[*B, S, A, S]``.
        V: state values, shape ``[*B, S]`` (any batch broadcastable against the model's).
        gamma: discount in [0, 1]; ``None`` uses ``model.gamma``.

    Returns:
        ``Q`` of shape ``[*B, S, A]``, in the wider of the model's and ``V``'s dtypes.
    """
    gamma = _resolve_gamma(model, gamma)
    V = _check_values(model, V)
    dtype = torch.promote_types(model.P.dtype, V.dtype)
    return _lookahead(model.P.to(dtype), model.expected_reward.to(dtype), model.terminal, V.to(dtype), gamma)


def bellman_expectation_backup(
    model: FiniteModel, V: torch.Tensor, policy: torch.Tensor, gamma: float | None = None
) -> torch.Tensor:
    """One sweep of iterative policy evaluation.

    ``V_{k+1}(s) = Σ_a π(a|s) Σ_s' T(s, a, s') [R(s, a, s') + γ V_k(s')]``

    (lecture note 003 "Policy evaluation"; Sutton & Barto, 2nd ed., §4.1, eq. 4.5). For a deterministic
    policy the sum over actions is the single term ``a = π(s)``.

    Args:
        model: the MDP.
        V: current values ``V_k``, shape ``[*B, S]``.
        policy: action indices ``[*B, S]`` (integer dtype) or action probabilities ``[*B, S, A]``
            (floating dtype, rows non-negative and summing to 1).
        gamma: discount in [0, 1]; ``None`` uses ``model.gamma``.

    Returns:
        ``V_{k+1}`` of shape ``[*B, S]``.
    """
    probabilities = _policy_probabilities(model, policy, "policy")
    Q = q_from_v(model, V, gamma)
    return (probabilities.to(Q.dtype) * Q).sum(-1)


def bellman_optimality_backup(model: FiniteModel, V: torch.Tensor, gamma: float | None = None) -> torch.Tensor:
    """One sweep of value iteration.

    ``V_{k+1}(s) = max_a Σ_s' T(s, a, s') [R(s, a, s') + γ V_k(s')]``

    (lecture note 003 "Value iteration"; Sutton & Barto, 2nd ed., §4.4, eq. 4.10).

    Args:
        model: the MDP.
        V: current values ``V_k``, shape ``[*B, S]``.
        gamma: discount in [0, 1]; ``None`` uses ``model.gamma``.

    Returns:
        ``V_{k+1}`` of shape ``[*B, S]``.
    """
    return q_from_v(model, V, gamma).amax(-1)


# ---------------------------------------------------------------------------------------------------
# Policy extraction
# ---------------------------------------------------------------------------------------------------


def greedy_action_mask(Q: torch.Tensor, atol: float = 0.0) -> torch.Tensor:
    """All greedy actions: ``mask[..., s, a]`` is True where ``Q(s, a) >= max_a' Q(s, a') - atol``.

    Useful to compare with a textbook policy that has ties (a grid world where going up or right is
    equally good). Shape ``[*B, S, A]``, dtype bool; every state has at least one True.
    """
    Q = torch.as_tensor(Q)
    if Q.ndim < 2 or not Q.is_floating_point():
        raise ValueError(f"Q must be a floating tensor of shape [*batch, S, A], got {Q.dtype} {tuple(Q.shape)}")
    atol = check_non_negative(atol, "atol")
    return Q >= Q.amax(-1, keepdim=True) - atol


def greedy_policy_from_q(Q: torch.Tensor, atol: float = 0.0) -> torch.Tensor:
    """Policy extraction from action values: ``π(s) = argmax_a Q(s, a)``. No model needed.

    Lecture note 003, "Computing actions from Q-values"; Sutton & Barto, 2nd ed., §4.2.
    Ties -- actions within ``atol`` of the best -- go to the lowest action index, so the result is
    deterministic.

    Returns:
        action indices of shape ``[*B, S]``, dtype long.

    Raises:
        ValueError: if ``Q`` holds NaN (no action is greedy there: the argmax would be an index that does
            not exist).
    """
    if torch.isnan(Q).any():
        raise ValueError("Q contains NaN: a state whose action values are NaN has no greedy action")
    mask = greedy_action_mask(Q, atol)
    n_actions = mask.shape[-1]
    action_index = torch.arange(n_actions, device=mask.device)
    # Lowest greedy index: put n_actions where an action is not greedy, then take the minimum.
    return torch.where(mask, action_index, n_actions).amin(-1)


def greedy_policy_from_v(
    model: FiniteModel, V: torch.Tensor, gamma: float | None = None, atol: float = 0.0
) -> torch.Tensor:
    """Policy extraction from state values by one-step lookahead (needs the model).

    ``π_V(s) = argmax_a Σ_s' T(s, a, s') [R(s, a, s') + γ V(s')]``

    Lecture note 003, "Computing actions from values"; Sutton & Barto, 2nd ed., §4.2, eq. 4.9.
    Ties within ``atol`` go to the lowest action index.

    Returns:
        action indices of shape ``[*B, S]``, dtype long.
    """
    return greedy_policy_from_q(q_from_v(model, V, gamma), atol)


# ---------------------------------------------------------------------------------------------------
# Planners
# ---------------------------------------------------------------------------------------------------


def policy_evaluation(
    model: FiniteModel,
    policy: torch.Tensor,
    gamma: float | None = None,
    tol: float = 1e-8,
    max_sweeps: int = 10_000,
) -> PlanningResult:
    """Iterative policy evaluation: the value ``V^π`` of a fixed policy.

    Starting from ``V_0 = 0``, repeat the expectation backup on all states at once
    (Sutton & Barto, 2nd ed., §4.1, eq. 4.5; lecture note 001 "Policy evaluation"):

    ``V_{k+1}(s) = Σ_a π(a|s) Σ_s' T(s, a, s') [R(s, a, s') + γ V_k(s')]``

    until ``max |V_{k+1} - V_k| < tol`` over all states and batch elements. With ``γ = 1`` this
    converges only if the policy reaches a terminal state (or earns 0 forever); otherwise the sweep
    budget runs out and ``converged`` is False (after ``max_sweeps = H`` sweeps the values are then the
    ``H``-step values of the policy).

    Args:
        model: the MDP.
        policy: action indices ``[*B, S]`` (integer dtype) or action probabilities ``[*B, S, A]``
            (floating dtype). Its batch may differ from the model's if the two broadcast, e.g. ten
            policies ``[10, S]`` evaluated on one model.
        gamma: discount in [0, 1]; ``None`` uses ``model.gamma``.
        tol: stopping threshold on ``max |ΔV|``, > 0.
        max_sweeps: sweep budget, >= 1.

    Returns:
        :class:`PlanningResult` with ``values = V^π``, ``q_values = Q^π`` and ``policy`` the greedy
        (improved) policy with respect to ``Q^π``.
    """
    gamma = _resolve_gamma(model, gamma)
    tol = check_positive(tol, "tol")
    max_sweeps = check_count(max_sweeps, "max_sweeps")
    probabilities = _policy_probabilities(model, policy, "policy")
    P, r, terminal = _float64_parts(model)
    batch_shape = torch.broadcast_shapes(model.batch_shape, probabilities.shape[:-2])
    V = P.new_zeros(*batch_shape, model.n_states)

    V, sweeps, converged, deltas = _evaluate(P, r, terminal, probabilities, gamma, V, tol, max_sweeps)
    Q = _lookahead(P, r, terminal, V, gamma)
    return _result(model, V, Q, sweeps, converged, deltas, tol)


def value_iteration(
    model: FiniteModel,
    gamma: float | None = None,
    tol: float = 1e-8,
    max_sweeps: int = 10_000,
) -> PlanningResult:
    """Value iteration: the optimal values ``V*`` and a greedy (optimal) policy.

    Starting from ``V_0 = 0`` ("no time steps left means an expected reward sum of zero", note 003),
    repeat the optimality backup on all states at once (Sutton & Barto, 2nd ed., §4.4, eq. 4.10):

    ``Q_{k+1}(s, a) = Σ_s' T(s, a, s') [R(s, a, s') + γ V_k(s')]``,   ``V_{k+1}(s) = max_a Q_{k+1}(s, a)``

    until ``max |V_{k+1} - V_k| < tol`` over all states and batch elements.

    ``V_k`` is the optimal value with ``k`` steps to go. So with ``γ = 1`` and no terminal states (a
    finite-horizon task such as the double bandit of note 003) ``max_sweeps = H`` returns the
    ``H``-step values and their optimal first actions, with ``converged=False``: that is intended.

    Args:
        model: the MDP.
        gamma: discount in [0, 1]; ``None`` uses ``model.gamma``.
        tol: stopping threshold on ``max |ΔV|``, > 0.
        max_sweeps: sweep budget, >= 1.

    Returns:
        :class:`PlanningResult` with the last ``V_k``, its ``Q_k`` (``values == q_values.max(-1)``) and
        the greedy policy of ``Q_k``.
    """
    gamma = _resolve_gamma(model, gamma)
    tol = check_positive(tol, "tol")
    max_sweeps = check_count(max_sweeps, "max_sweeps")
    P, r, terminal = _float64_parts(model)
    V = P.new_zeros(*model.batch_shape, model.n_states)

    deltas: list[float] = []
    converged = False
    for _ in range(max_sweeps):
        Q = _lookahead(P, r, terminal, V, gamma)
        V_next = Q.amax(-1)
        deltas.append((V_next - V).abs().max().item())
        V = V_next
        if deltas[-1] < tol:
            converged = True
            break
        if not math.isfinite(deltas[-1]):
            break  # overflowed: _result says so
    return _result(model, V, Q, len(deltas), converged, deltas, tol)


def q_value_iteration(
    model: FiniteModel,
    gamma: float | None = None,
    tol: float = 1e-8,
    max_sweeps: int = 10_000,
) -> PlanningResult:
    """Q-value iteration: value iteration on action values.

    Starting from ``Q_0 = 0``, repeat on all state-action pairs at once (lecture note 003
    "Q-iteration"; the Bellman optimality equation for ``q*``, Sutton & Barto, 2nd ed., §3.6):

    ``Q_{k+1}(s, a) = Σ_s' T(s, a, s') [R(s, a, s') + γ max_a' Q_k(s', a')]``

    until ``max |Q_{k+1} - Q_k| < tol`` over all state-action pairs and batch elements (note: the
    criterion, and ``deltas``, are on ``Q`` here). ``max_a Q_k`` is the ``V_k`` of
    :func:`value_iteration`, so both give the same values; what Q-iteration adds is that its result
    gives a policy without the model (:func:`greedy_policy_from_q`), which is what Q-learning learns
    from samples.

    Args and returns: as :func:`value_iteration`.
    """
    gamma = _resolve_gamma(model, gamma)
    tol = check_positive(tol, "tol")
    max_sweeps = check_count(max_sweeps, "max_sweeps")
    P, r, terminal = _float64_parts(model)
    Q = P.new_zeros(*model.batch_shape, model.n_states, model.n_actions)

    deltas: list[float] = []
    converged = False
    for _ in range(max_sweeps):
        Q_next = _lookahead(P, r, terminal, Q.amax(-1), gamma)
        deltas.append((Q_next - Q).abs().max().item())
        Q = Q_next
        if deltas[-1] < tol:
            converged = True
            break
        if not math.isfinite(deltas[-1]):
            break
    return _result(model, Q.amax(-1), Q, len(deltas), converged, deltas, tol)


def policy_iteration(
    model: FiniteModel,
    gamma: float | None = None,
    tol: float = 1e-8,
    max_iterations: int = 1_000,
    max_sweeps: int = 10_000,
    initial_policy: torch.Tensor | None = None,
) -> PlanningResult:
    """Policy iteration: alternate policy evaluation and greedy policy improvement.

    Sutton & Barto, 2nd ed., §4.3; lecture notes 001 and 003. Starting from ``initial_policy``
    (default: action 0 everywhere):

    1. evaluation: ``V^{π_i}`` by :func:`policy_evaluation` (warm-started from the previous values);
    2. improvement: ``π_{i+1}(s) = argmax_a Σ_s' T(s,a,s') [R(s,a,s') + γ V^{π_i}(s')]``;

    until the policy is stable. A state switches action only if the best action beats its current one
    by more than ``tol``. Switching on any tie would let the policy flip forever between equally good
    actions, the bug Sutton & Barto point out in their Exercise 4.4; and differences below ``tol`` are
    within the accuracy of the evaluation anyway.

    With ``γ = 1`` every policy met on the way should reach a terminal state; an evaluation that does
    not converge within ``max_sweeps`` makes ``converged`` False.

    Args:
        model: the MDP.
        gamma: discount in [0, 1]; ``None`` uses ``model.gamma``.
        tol: stopping threshold of each evaluation and switching margin of the improvement, > 0.
        max_iterations: budget of evaluate-improve iterations, >= 1.
        max_sweeps: sweep budget of each evaluation, >= 1.
        initial_policy: action indices ``[*B, S]`` to start from.

    Returns:
        :class:`PlanningResult`; ``values`` are ``V^π`` of the final policy, ``sweeps`` counts
        iterations, ``deltas[i]`` is ``max |V^{π_i} - V^{π_{i-1}}|`` (with ``V^{π_{-1}} = 0``).
    """
    gamma = _resolve_gamma(model, gamma)
    tol = check_positive(tol, "tol")
    max_iterations = check_count(max_iterations, "max_iterations")
    max_sweeps = check_count(max_sweeps, "max_sweeps")
    P, r, terminal = _float64_parts(model)
    batch_shape, n_states, n_actions = model.batch_shape, model.n_states, model.n_actions
    if initial_policy is None:
        policy = torch.zeros(*batch_shape, n_states, dtype=torch.long, device=P.device)
    else:
        if _is_stochastic(initial_policy):
            raise ValueError("initial_policy must be a table of action indices [*batch, S], not probabilities")
        _policy_probabilities(model, initial_policy, "initial_policy")  # validates
        policy = torch.as_tensor(initial_policy, device=P.device).long()
        batch_shape = torch.broadcast_shapes(batch_shape, policy.shape[:-1])
        policy = policy.expand(*batch_shape, n_states)

    V = P.new_zeros(*batch_shape, n_states)
    deltas: list[float] = []
    converged = False
    for _ in range(max_iterations):
        probabilities = torch.nn.functional.one_hot(policy, n_actions).to(P.dtype)
        V_next, _, evaluation_converged, _ = _evaluate(P, r, terminal, probabilities, gamma, V, tol, max_sweeps)
        deltas.append((V_next - V).abs().max().item())
        V = V_next
        Q = _lookahead(P, r, terminal, V, gamma)
        if not math.isfinite(deltas[-1]):
            break
        current_action_value = Q.gather(-1, policy.unsqueeze(-1)).squeeze(-1)
        improvable = Q.amax(-1) > current_action_value + tol
        if not improvable.any():
            converged = evaluation_converged
            break
        policy = torch.where(improvable, greedy_policy_from_q(Q, atol=tol), policy)
    return _result(model, V, Q, len(deltas), converged, deltas, tol)


# ---------------------------------------------------------------------------------------------------
# Internals
# ---------------------------------------------------------------------------------------------------


def _lookahead(
    P: torch.Tensor, expected_reward: torch.Tensor, terminal: torch.Tensor, V: torch.Tensor, gamma: float
) -> torch.Tensor:
    """``Q(s, a) = r(s, a) + γ Σ_s' P(s'|s, a) V(s')`` with ``V = 0`` on terminal states; all tensors one dtype."""
    V = torch.where(terminal, torch.zeros((), dtype=V.dtype, device=V.device), V)
    # [*B, S, A, S'] @ [*B, 1, S', 1] -> [*B, S, A, 1]
    expected_next_value = (P @ V[..., None, :, None]).squeeze(-1)
    return expected_reward + gamma * expected_next_value


def _evaluate(P, r, terminal, probabilities, gamma, V, tol, max_sweeps):
    """Sweeps of the expectation backup from ``V``; returns (V, sweeps, converged, deltas)."""
    deltas: list[float] = []
    for _ in range(max_sweeps):
        V_next = (probabilities * _lookahead(P, r, terminal, V, gamma)).sum(-1)
        deltas.append((V_next - V).abs().max().item())
        V = V_next
        if deltas[-1] < tol:
            return V, len(deltas), True, deltas
        if not math.isfinite(deltas[-1]):
            break
    return V, len(deltas), False, deltas


def _float64_parts(model: FiniteModel):
    P = model.P.to(torch.float64)
    return P, (P * model.R.to(torch.float64)).sum(-1), model.terminal


def _result(model, V, Q, sweeps, converged, deltas, tol) -> PlanningResult:
    dtype = model.P.dtype
    values, q_values = V.to(dtype), Q.to(dtype)
    if not torch.isfinite(q_values).all():
        largest = model.expected_reward.abs().max().item()
        raise ValueError(
            f"the values overflowed: after {sweeps} sweeps some values are infinite or NaN in {dtype} (largest "
            f"|r(s, a)| = {largest:.3g}); rescale the rewards, use gamma < 1, or give the model in float64"
        )
    return PlanningResult(
        values=values,
        q_values=q_values,
        policy=greedy_policy_from_q(Q, atol=tol),
        sweeps=sweeps,
        converged=converged,
        deltas=deltas,
    )


def _resolve_gamma(model: FiniteModel, gamma: float | None) -> float:
    return check_discount(model.gamma if gamma is None else gamma, "gamma")


def _check_values(model: FiniteModel, V) -> torch.Tensor:
    V = torch.as_tensor(V, device=model.P.device)
    if V.ndim < 1 or V.shape[-1] != model.n_states or not V.is_floating_point():
        raise ValueError(
            f"V must be a floating tensor of shape [*batch, {model.n_states}], got {V.dtype} {tuple(V.shape)}"
        )
    _check_broadcast(model, V.shape[:-1], "V")
    return V


def _check_broadcast(model: FiniteModel, batch_shape, name: str) -> None:
    try:
        torch.broadcast_shapes(model.batch_shape, batch_shape)
    except RuntimeError:
        raise ValueError(
            f"{name} has batch shape {tuple(batch_shape)}, which does not broadcast with the model's "
            f"batch shape {tuple(model.batch_shape)}"
        ) from None


def _is_stochastic(policy) -> bool:
    return torch.as_tensor(policy).is_floating_point()


def _policy_probabilities(model: FiniteModel, policy, name: str) -> torch.Tensor:
    """Check a policy table and return it as probabilities ``π(a|s)`` of shape ``[*B, S, A]``, float64."""
    n_states, n_actions = model.n_states, model.n_actions
    policy = torch.as_tensor(policy, device=model.P.device)
    if policy.dtype == torch.bool or policy.is_complex():
        raise ValueError(
            f"{name} must be action indices [*batch, S] (integer) or probabilities [*batch, S, A] "
            f"(floating), got dtype {policy.dtype}"
        )
    if policy.is_floating_point():
        if policy.ndim < 2 or policy.shape[-2:] != (n_states, n_actions):
            raise ValueError(
                f"{name} as probabilities must have shape [*batch, {n_states}, {n_actions}], "
                f"got {tuple(policy.shape)}"
            )
        row_sums = check_probability_rows(policy, name)
        probabilities = policy.to(torch.float64) / row_sums.to(torch.float64).unsqueeze(-1)
    else:
        if policy.ndim < 1 or policy.shape[-1] != n_states:
            raise ValueError(
                f"{name} as action indices must have shape [*batch, {n_states}], got {tuple(policy.shape)}"
            )
        if ((policy < 0) | (policy >= n_actions)).any():
            raise ValueError(
                f"{name} must hold action indices in [0, {n_actions}), "
                f"got values from {policy.min().item()} to {policy.max().item()}"
            )
        probabilities = torch.nn.functional.one_hot(policy.long(), n_actions).to(torch.float64)
    _check_broadcast(model, probabilities.shape[:-2], name)
    return probabilities
