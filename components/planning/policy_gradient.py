"""Exact policy values, the objective ``J(θ)`` and its gradient on a known finite model, by one linear solve.

Iterative policy evaluation (:func:`~components.planning.dp.policy_evaluation`) approaches ``v_π`` sweep
by sweep; here the Bellman equation of a stochastic policy is solved at once (Sutton & Barto, 2nd ed.,
§4.1, eq. 4.4 in matrix form):

``(I - γ P_π) v_π = r_π``  on the non-terminal states, ``v_π = 0`` on the terminal ones,

with ``P_π[s, s'] = Σ_a π(a|s) P[s, a, s']`` and ``r_π[s] = Σ_a π(a|s) Σ_s' P[s, a, s'] R[s, a, s']``.
``torch.linalg.solve`` is differentiable, so ``J(θ) = Σ_s d_0(s) v_π(s)`` (§13.2, eq. 13.4 for the
episodic case, averaged over the start distribution) and its exact gradient ``∇_θ J`` come from
autograd: :func:`exact_policy_gradient`, the reference a sampled policy gradient (REINFORCE, §13.3;
actor-critic, §13.5) is checked against.

The short corridor of Example 13.1 has a closed form: :func:`short_corridor_start_value`,
:data:`SHORT_CORRIDOR_OPTIMAL_P` and :data:`SHORT_CORRIDOR_OPTIMAL_VALUE`.

Shapes: ``probabilities`` are ``[*B, S, A]``, values ``[*B, S]``, ``J`` is ``[*B]``; ``*B`` is any batch of
policies broadcastable against the model's batch. ``gamma=None`` means ``model.gamma``. The solve runs in
float64; results come back in the wider of the model's and ``probabilities``' dtypes.
"""

from __future__ import annotations

import math

import torch

from components.checks import check_discount, check_float_tensor, check_probability_rows
from components.envs.model import FiniteModel

__all__ = [
    "policy_state_values",
    "policy_objective",
    "exact_policy_gradient",
    "short_corridor_start_value",
    "SHORT_CORRIDOR_OPTIMAL_P",
    "SHORT_CORRIDOR_OPTIMAL_VALUE",
]

SHORT_CORRIDOR_OPTIMAL_P = 2.0 - math.sqrt(2.0)
"""The best probability of "right" in the short corridor (Sutton & Barto Example 13.1), ``2 - √2 ≈ 0.5858``:
the root in (0, 1) of ``p² - 4p + 2 = 0``, where ``d v_start / dp = 0``."""

SHORT_CORRIDOR_OPTIMAL_VALUE = -6.0 - 4.0 * math.sqrt(2.0)
"""The value of the start state under :data:`SHORT_CORRIDOR_OPTIMAL_P`, ``-(6 + 4√2) ≈ -11.657`` (the book's
figure in Example 13.1, about -11.6)."""


def policy_state_values(model: FiniteModel, probabilities, gamma: float | None = None) -> torch.Tensor:
    """``v_π`` of a stochastic policy by one linear solve of its Bellman equation.

    ``(I - γ P_π) v_π = r_π`` restricted to the non-terminal states, ``v_π(s) = 0`` for terminal ``s``,
    where ``P_π[s, s'] = Σ_a π(a|s) P[s, a, s']`` and ``r_π[s] = Σ_a π(a|s) Σ_s' P[s, a, s'] R[s, a, s']``
    (Sutton & Barto, 2nd ed., §4.1, eq. 4.4; the fixed point that :func:`~components.planning.dp.policy_evaluation`
    iterates towards). Differentiable with respect to ``probabilities``.

    Args:
        model: the MDP, ``P`` and ``R`` of shape ``[*B, S, A, S]``.
        probabilities: ``π(a|s)``, shape ``[*B, S, A]`` (a batch broadcastable against the model's), rows
            non-negative and summing to 1 (within 1e-5; used as given, not renormalised, so that the
            gradient is the gradient of the expression above).
        gamma: discount in [0, 1]; ``None`` uses ``model.gamma``.

    Returns:
        ``v_π``, shape ``[*B, S]``, 0 at terminal states, in the wider of the model's and ``probabilities``'
        dtypes (computed in float64).

    Raises:
        ValueError: for a bad shape, bad probability rows, a batch that does not broadcast, γ outside
            [0, 1]; and, naming ``probabilities``, for an improper policy with γ = 1 (from some state it never
            reaches a terminal state, so the system is singular and the values are not finite).
    """
    gamma = check_discount(model.gamma if gamma is None else gamma, "gamma")
    probabilities = _check_probabilities(model, probabilities)
    dtype = torch.promote_types(model.P.dtype, probabilities.dtype)
    pi = probabilities.to(torch.float64)
    P = model.P.to(torch.float64)
    expected_reward = (P * model.R.to(torch.float64)).sum(-1)  # r(s, a), [*B, S, A]
    P_pi = (pi[..., :, :, None] * P).sum(-2)  # [*B, S, S']
    r_pi = (pi * expected_reward).sum(-1)  # [*B, S]
    batch_shape = torch.broadcast_shapes(model.batch_shape, probabilities.shape[:-2])
    n_states = model.n_states
    P_pi = P_pi.expand(*batch_shape, n_states, n_states)
    r_pi = r_pi.expand(*batch_shape, n_states)
    terminal = model.terminal.expand(*batch_shape, n_states)

    if gamma == 1.0:
        _check_proper(P_pi.detach(), terminal)
    eye = torch.eye(n_states, dtype=torch.float64, device=P.device)
    # Terminal rows become v(s) = 0; the other rows are (I - γ P_π) v = r_π (their terminal columns multiply 0).
    system = torch.where(terminal[..., :, None], eye, eye - gamma * P_pi)
    rhs = torch.where(terminal, torch.zeros((), dtype=torch.float64, device=P.device), r_pi)
    values, info = torch.linalg.solve_ex(system, rhs)
    if (info != 0).any() or not torch.isfinite(values).all():
        raise ValueError(_IMPROPER.format(gamma=gamma))
    return values.to(dtype)


def policy_objective(model: FiniteModel, probabilities, gamma: float | None = None) -> torch.Tensor:
    """The policy-gradient objective ``J(θ) = Σ_s d_0(s) v_π(s)``, the expected return from the start.

    Sutton & Barto, 2nd ed., §13.2, eq. 13.4: ``J(θ) = v_{π_θ}(s_0)`` in the episodic case, here averaged
    over the model's start distribution ``d_0 = model.initial``.

    Args and raises: as :func:`policy_state_values`.

    Returns:
        ``J``, shape ``[*B]`` (a 0-d tensor for one policy on one model), differentiable with respect to
        ``probabilities``.
    """
    values = policy_state_values(model, probabilities, gamma)
    return (model.initial.to(values.dtype) * values).sum(-1)


def exact_policy_gradient(model: FiniteModel, policy_probabilities_fn, theta, gamma: float | None = None):
    """The objective and its exact gradient, ``(J(θ), ∇_θ J(θ))``, by autograd through the linear solve.

    The right-hand side of the policy-gradient theorem (Sutton & Barto, 2nd ed., §13.2, eq. 13.5), computed
    without sampling: what REINFORCE's sampled gradient (§13.3) estimates.

    Args:
        model: the MDP.
        policy_probabilities_fn: ``θ -> π_θ``, a differentiable function returning probabilities
            ``[*B, S, A]`` (e.g. ``lambda theta: torch.softmax(theta, -1)`` for a tabular softmax policy
            with ``θ`` of shape ``[S, A]``).
        theta: the parameters, a floating tensor of any shape; not modified (a detached copy is
            differentiated).
        gamma: discount in [0, 1]; ``None`` uses ``model.gamma``.

    Returns:
        ``(J, grad)``: ``J`` of shape ``[*B]`` (detached) and ``grad`` of the shape of ``theta``, the gradient
        of ``J.sum()`` -- for a batch of policies with parameters of their own (``θ`` of shape
        ``[*B, ...]``), that is each policy's own gradient.

    Raises:
        ValueError: as :func:`policy_state_values` (an improper policy with γ = 1 names ``probabilities``).
    """
    theta = check_float_tensor(theta, "theta").detach().clone().requires_grad_(True)
    with torch.enable_grad():
        objective = policy_objective(model, policy_probabilities_fn(theta), gamma)
        (gradient,) = torch.autograd.grad(objective.sum(), theta)
    return objective.detach(), gradient


def short_corridor_start_value(p):
    """The start state's value in the short corridor (Sutton & Barto Example 13.1) when "right" has
    probability ``p`` in every state.

    ``v_start(p) = (2p - 4) / (p (1 - p))``,  ``0 < p < 1``

    from the three Bellman equations (reward -1 per step, γ = 1; the middle state switches the actions):
    ``v_1 = -1 + p v_2 + (1-p) v_1``, ``v_2 = -1 + p v_1 + (1-p) v_3``, ``v_3 = -1 + (1-p) v_2`` give
    ``v_2 = (p - 3) / (p (1 - p))`` and ``v_1 = v_2 - 1/p``. Maximal at ``p* = 2 - √2``
    (:data:`SHORT_CORRIDOR_OPTIMAL_P`), where ``v_start = -(6 + 4√2) ≈ -11.657``; ``-∞`` at ``p = 0`` and
    ``p = 1`` (the agent never leaves).

    Args:
        p: a number or a floating tensor of probabilities in (0, 1).

    Returns:
        ``v_start(p)``, a float for a number, a tensor of ``p``'s shape for a tensor.
    """
    return (2 * p - 4) / (p * (1 - p))


# ---------------------------------------------------------------------------------------------------
# Internals
# ---------------------------------------------------------------------------------------------------

_IMPROPER = ("probabilities describe an improper policy for gamma = {gamma}: the Bellman system is singular or "
             "its values are not finite. With gamma = 1 the policy must reach a terminal state with probability "
             "1 from every state (or use gamma < 1)")


def _check_probabilities(model: FiniteModel, probabilities) -> torch.Tensor:
    probabilities = check_float_tensor(probabilities, "probabilities")
    n_states, n_actions = model.n_states, model.n_actions
    if probabilities.ndim < 2 or probabilities.shape[-2:] != (n_states, n_actions):
        raise ValueError(f"probabilities must have shape [*batch, {n_states}, {n_actions}] (π(a|s) for every "
                         f"state and action of the model), got {tuple(probabilities.shape)}")
    check_probability_rows(probabilities.detach(), "probabilities")
    try:
        torch.broadcast_shapes(model.batch_shape, probabilities.shape[:-2])
    except RuntimeError:
        raise ValueError(f"probabilities has batch shape {tuple(probabilities.shape[:-2])}, which does not "
                         f"broadcast with the model's batch shape {tuple(model.batch_shape)}") from None
    return probabilities


def _check_proper(P_pi: torch.Tensor, terminal: torch.Tensor) -> None:
    """Raise unless every state reaches a terminal state under ``P_π`` (``[*B, S, S]``, bool ``terminal`` ``[*B, S]``).

    Reachability, not numbers: a tiny probability of leaving a loop is still proper (the solve then judges
    the numbers), and an exactly closed loop is caught even where rounding hides the singularity.
    """
    edges = P_pi > 0
    reaches = terminal.clone()
    for _ in range(terminal.shape[-1]):
        grown = reaches | (edges & reaches[..., None, :]).any(-1)
        if torch.equal(grown, reaches):
            break
        reaches = grown
    if not reaches.all():
        index = (~reaches).nonzero()[0].tolist()
        where = f"state {index[-1]}" + (f" of batch element {tuple(index[:-1])}" if index[:-1] else "")
        raise ValueError(_IMPROPER.format(gamma=1.0) + f"; from {where} it never terminates")
