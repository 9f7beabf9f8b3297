"""Exact policy values, J(θ) and ∇J (components.planning.policy_gradient) against iterative policy
evaluation, finite differences, the policy-gradient theorem and the short corridor's closed form."""

from __future__ import annotations

import math

import pytest
import torch

from components.envs.grid_world import build_grid_model
from components.envs.model import FiniteModel
from components.envs.tasks import GRID_4X3, double_bandit_model, short_corridor_model
from components.planning import (
    SHORT_CORRIDOR_OPTIMAL_P,
    SHORT_CORRIDOR_OPTIMAL_VALUE,
    exact_policy_gradient,
    policy_evaluation,
    policy_objective,
    policy_state_values,
    short_corridor_start_value,
)

LEFT, RIGHT = 0, 1
# (n_states, n_actions, gamma, n_terminal); γ = 1 only with terminal states (every policy is proper:
# every transition probability of the random models is positive).
CASES = [(2, 2, 0.0, 0), (5, 3, 0.5, 1), (6, 4, 0.9, 0), (7, 3, 1.0, 2), (12, 4, 0.99, 3), (9, 2, 1.0, 1)]


def random_model(n_states, n_actions, gamma, n_terminal, seed=0, batch=()) -> FiniteModel:
    generator = torch.Generator().manual_seed(seed)
    P = torch.rand(*batch, n_states, n_actions, n_states, generator=generator, dtype=torch.float64) ** 4
    P = P / P.sum(-1, keepdim=True)
    R = torch.randn(*batch, n_states, n_actions, n_states, generator=generator, dtype=torch.float64)
    terminal = torch.zeros(n_states, dtype=torch.bool)
    terminal[n_states - n_terminal:] = True
    initial = torch.rand(n_states, generator=generator, dtype=torch.float64).masked_fill(terminal, 0.0)
    return FiniteModel.from_tensors(P, R, terminal, initial / initial.sum(), gamma=gamma)


def random_logits(shape, seed):
    return 2 * torch.randn(shape, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)


def corridor_probabilities(p):
    """π(right|s) = p in every state (the agent cannot tell the states apart): [*p.shape, 4, 2]."""
    p = torch.as_tensor(p, dtype=torch.float64)
    return torch.stack([1 - p, p], dim=-1)[..., None, :].expand(*p.shape, 4, 2)


def corridor_policy(theta):
    """The book's parameterisation (Example 13.1): h(s, right) = θ_0, h(s, left) = θ_1, π = softmax(h)."""
    return torch.softmax(torch.stack([theta[..., 1], theta[..., 0]], dim=-1), dim=-1)[..., None, :].expand(
        *theta.shape[:-1], 4, 2)


def finite_difference_gradient(function, theta, eps=1e-6):
    gradient = torch.zeros_like(theta)
    for index in range(theta.numel()):
        step = torch.zeros_like(theta)
        step.view(-1)[index] = eps
        gradient.view(-1)[index] = (function(theta + step) - function(theta - step)).sum() / (2 * eps)
    return gradient


# ---------------------------------------------------------------------------------------------------
# v_π against iterative policy evaluation
# ---------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("n_states, n_actions, gamma, n_terminal", CASES)
def test_values_match_policy_evaluation_on_random_mdps(n_states, n_actions, gamma, n_terminal):
    model = random_model(n_states, n_actions, gamma, n_terminal, seed=n_states)
    probabilities = torch.softmax(random_logits((n_states, n_actions), n_states), -1)
    expected = policy_evaluation(model, probabilities, tol=1e-12, max_sweeps=100_000)
    assert expected.converged
    values = policy_state_values(model, probabilities)
    torch.testing.assert_close(values, expected.values, atol=1e-9, rtol=0)
    assert (values[model.terminal] == 0).all()


@pytest.mark.parametrize("gamma", [0.9, 1.0])
def test_values_match_policy_evaluation_on_the_4x3_grid(gamma):
    model, _ = build_grid_model(GRID_4X3, terminal_rewards={"+": 1.0, "-": -1.0}, living_reward=-0.04, noise=0.2,
                                gamma=gamma)
    probabilities = torch.softmax(random_logits((model.n_states, model.n_actions), 3), -1)
    expected = policy_evaluation(model, probabilities, tol=1e-12, max_sweeps=100_000)
    assert expected.converged
    values = policy_state_values(model, probabilities)
    assert values.dtype == torch.float64
    torch.testing.assert_close(values, expected.values.double(), atol=1e-6, rtol=0)  # the model is float32
    assert values.abs().max() > 0.1  # not a trivially zero answer


def test_gamma_argument_overrides_the_models():
    model = random_model(5, 3, 1.0, 1, seed=4)
    probabilities = torch.softmax(random_logits((5, 3), 4), -1)
    expected = policy_evaluation(model, probabilities, gamma=0.5, tol=1e-12).values
    torch.testing.assert_close(policy_state_values(model, probabilities, gamma=0.5), expected, atol=1e-9, rtol=0)
    assert (policy_state_values(model, probabilities) - expected).abs().max() > 1e-3


def test_dtype_is_the_wider_of_model_and_probabilities():
    model = short_corridor_model()  # float32
    assert policy_state_values(model, corridor_probabilities(0.5).float()).dtype == torch.float32
    assert policy_state_values(model, corridor_probabilities(0.5)).dtype == torch.float64


# ---------------------------------------------------------------------------------------------------
# J and its gradient
# ---------------------------------------------------------------------------------------------------


def test_objective_averages_the_values_over_the_start_distribution():
    model = random_model(6, 3, 0.9, 1, seed=8)
    probabilities = torch.softmax(random_logits((6, 3), 8), -1)
    values = policy_evaluation(model, probabilities, tol=1e-12).values
    expected = sum(model.initial[s].item() * values[s].item() for s in range(6))
    torch.testing.assert_close(policy_objective(model, probabilities), torch.tensor(expected, dtype=torch.float64))
    assert policy_objective(model, probabilities).shape == ()


@pytest.mark.parametrize("n_states, n_actions, gamma, n_terminal", CASES)
def test_gradient_of_tabular_softmax_matches_finite_differences(n_states, n_actions, gamma, n_terminal):
    model = random_model(n_states, n_actions, gamma, n_terminal, seed=10 + n_states)
    theta = random_logits((n_states, n_actions), 10 + n_states)

    def policy(t):
        return torch.softmax(t, -1)

    J, gradient = exact_policy_gradient(model, policy, theta)
    torch.testing.assert_close(J, policy_objective(model, policy(theta)))
    expected = finite_difference_gradient(lambda t: policy_objective(model, policy(t)), theta)
    torch.testing.assert_close(gradient, expected, atol=1e-6, rtol=1e-6)
    assert gradient.abs().max() > 1e-3
    assert not J.requires_grad and not theta.requires_grad


@pytest.mark.parametrize("gamma", [0.5, 0.9, 1.0])
def test_gradient_is_the_policy_gradient_theorem(gamma):
    # ∇J = Σ_s η(s) Σ_a q_π(s, a) ∇π(a|s), η = d_0ᵀ (I - γ P_π)⁻¹ the discounted state visits (S&B §13.2).
    model = random_model(6, 3, gamma, 2, seed=20)
    theta = random_logits((6, 3), 20)
    pi = torch.softmax(theta, -1)
    _, gradient = exact_policy_gradient(model, lambda t: torch.softmax(t, -1), theta)
    values = policy_state_values(model, pi)
    q = (model.P * (model.R + gamma * values.masked_fill(model.terminal, 0.0))).sum(-1)
    live = ~model.terminal
    P_pi = torch.einsum("sa,sat->st", pi, model.P)[live][:, live]
    eta = torch.linalg.solve(torch.eye(int(live.sum()), dtype=torch.float64) - gamma * P_pi.T, model.initial[live])
    # softmax: ∂π(a|s)/∂θ(s, b) = π(a|s) (1[a = b] - π(b|s)), so the theorem gives η(s) π(b|s) (q(s,b) - v(s)).
    expected = torch.zeros_like(theta)
    expected[live] = eta[:, None] * pi[live] * (q[live] - values[live, None])
    torch.testing.assert_close(gradient, expected, atol=1e-10, rtol=1e-8)


def test_batched_probabilities_give_per_batch_results():
    model = random_model(5, 3, 0.9, 1, seed=30)
    theta = random_logits((4, 5, 3), 30)
    probabilities = torch.softmax(theta, -1)
    values = policy_state_values(model, probabilities)
    assert values.shape == (4, 5)
    J, gradient = exact_policy_gradient(model, lambda t: torch.softmax(t, -1), theta)
    assert J.shape == (4,) and gradient.shape == theta.shape
    for i in range(4):
        torch.testing.assert_close(values[i], policy_state_values(model, probabilities[i]))
        J_i, gradient_i = exact_policy_gradient(model, lambda t: torch.softmax(t, -1), theta[i])
        torch.testing.assert_close(J[i], J_i)
        torch.testing.assert_close(gradient[i], gradient_i)
    assert (J.max() - J.min()) > 1e-3  # the policies differ


def test_batch_of_models_with_one_policy():
    models = random_model(5, 3, 0.9, 1, seed=31, batch=(3,))
    probabilities = torch.softmax(random_logits((5, 3), 31), -1)
    values = policy_state_values(models, probabilities)
    assert values.shape == (3, 5)
    for i in range(3):
        torch.testing.assert_close(values[i], policy_evaluation(models[i], probabilities, tol=1e-12).values,
                                   atol=1e-9, rtol=0)


# ---------------------------------------------------------------------------------------------------
# The short corridor (Sutton & Barto Example 13.1)
# ---------------------------------------------------------------------------------------------------

PROBABILITIES_OF_RIGHT = [0.001, 0.1, 0.3, 0.5, SHORT_CORRIDOR_OPTIMAL_P, 0.8, 0.95, 0.999]


@pytest.mark.parametrize("p", PROBABILITIES_OF_RIGHT)
def test_short_corridor_values_have_the_closed_form(p):
    values = policy_state_values(short_corridor_model(), corridor_probabilities(p))
    v2 = (p - 3) / (p * (1 - p))
    expected = torch.tensor([short_corridor_start_value(p), v2, -1 + (1 - p) * v2, 0.0], dtype=torch.float64)
    torch.testing.assert_close(values, expected, atol=1e-9, rtol=1e-12)
    torch.testing.assert_close(policy_objective(short_corridor_model(), corridor_probabilities(p)), expected[0])


def test_short_corridor_closed_form_works_on_tensors_and_by_hand():
    p = torch.tensor([0.5, 0.25], dtype=torch.float64)
    torch.testing.assert_close(short_corridor_start_value(p), torch.tensor([-12.0, -3.5 / 0.1875], dtype=torch.float64))
    assert short_corridor_start_value(0.5) == -12.0


def test_short_corridor_optimum():
    assert SHORT_CORRIDOR_OPTIMAL_P == pytest.approx(0.5858, abs=1e-4)
    assert SHORT_CORRIDOR_OPTIMAL_VALUE == pytest.approx(-11.657, abs=1e-3)
    model = short_corridor_model()
    assert policy_objective(model, corridor_probabilities(SHORT_CORRIDOR_OPTIMAL_P)).item() == pytest.approx(
        SHORT_CORRIDOR_OPTIMAL_VALUE, abs=1e-10)
    # p* maximises J over a fine grid of p (one batched solve), and beats its neighbours.
    grid = torch.linspace(0.01, 0.99, 9801, dtype=torch.float64)
    J = policy_objective(model, corridor_probabilities(grid))
    assert J.shape == grid.shape
    assert abs(grid[J.argmax()].item() - SHORT_CORRIDOR_OPTIMAL_P) < 2e-4
    assert (J <= SHORT_CORRIDOR_OPTIMAL_VALUE + 1e-12).all()
    for p in (SHORT_CORRIDOR_OPTIMAL_P - 1e-3, SHORT_CORRIDOR_OPTIMAL_P + 1e-3):
        assert short_corridor_start_value(p) < SHORT_CORRIDOR_OPTIMAL_VALUE


@pytest.mark.parametrize("p", [0.2, 0.5, SHORT_CORRIDOR_OPTIMAL_P, 0.9])
def test_short_corridor_gradient_with_the_books_two_features(p):
    theta = torch.tensor([math.log(p / (1 - p)), 0.0], dtype=torch.float64)  # softmax gives π(right) = p
    J, gradient = exact_policy_gradient(short_corridor_model(), corridor_policy, theta)
    torch.testing.assert_close(J, torch.tensor(short_corridor_start_value(p), dtype=torch.float64))
    expected = finite_difference_gradient(lambda t: policy_objective(short_corridor_model(), corridor_policy(t)), theta)
    torch.testing.assert_close(gradient, expected, atol=1e-6, rtol=1e-6)
    # By hand: dJ/dθ_0 = v'(p) p (1 - p) = -dJ/dθ_1, v'(p) = (2p² - 8p + 4) / (p (1 - p))², zero at p*.
    dv_dp = (2 * p * p - 8 * p + 4) / (p * (1 - p)) ** 2
    by_hand = torch.tensor([dv_dp * p * (1 - p), -dv_dp * p * (1 - p)], dtype=torch.float64)
    torch.testing.assert_close(gradient, by_hand, atol=1e-9, rtol=1e-9)
    if p == SHORT_CORRIDOR_OPTIMAL_P:
        assert gradient.abs().max() < 1e-9


# ---------------------------------------------------------------------------------------------------
# Improper policies and bad inputs
# ---------------------------------------------------------------------------------------------------

IMPROPER = r"probabilities .*gamma = 1.*terminal state with probability 1"


@pytest.mark.parametrize("p", [0.0, 1.0])
def test_a_policy_that_never_terminates_is_refused_with_gamma_one(p):
    # p = 0: "left" forever bumps into the wall of S1; p = 1: S1 -> S2 -> S1 -> ... (S2 switches the actions).
    model = short_corridor_model()
    with pytest.raises(ValueError, match=IMPROPER):
        policy_state_values(model, corridor_probabilities(p))
    with pytest.raises(ValueError, match=IMPROPER):
        exact_policy_gradient(model, lambda t: corridor_probabilities(t), torch.tensor(p, dtype=torch.float64))
    # With discounting the same policy has finite values: -1 per step forever is -1 / (1 - γ).
    assert policy_state_values(model, corridor_probabilities(p), gamma=0.9)[0].item() == pytest.approx(-10.0)


def test_an_improper_state_away_from_the_start_is_refused_and_named():
    # S3 (index 2) of a batch's second policy loops on itself: "left" there goes to S2, "right" to the goal;
    # a policy that is proper in S1 and S2 but takes S3 -> S2 -> S3 never ends from S3.
    probabilities = corridor_probabilities(torch.tensor([0.5, 0.5], dtype=torch.float64)).clone()
    probabilities[1, 1] = torch.tensor([1.0, 0.0], dtype=torch.float64)  # S2: left moves right, to S3
    probabilities[1, 2] = torch.tensor([1.0, 0.0], dtype=torch.float64)  # S3: left moves back to S2
    with pytest.raises(ValueError, match=IMPROPER + r".*batch element \(1,\)"):
        policy_state_values(short_corridor_model(), probabilities)
    assert torch.isfinite(policy_state_values(short_corridor_model(), probabilities[:1])).all()


def test_a_model_without_terminal_states_is_refused_with_gamma_one():
    model = double_bandit_model()
    with pytest.raises(ValueError, match=IMPROPER):
        policy_state_values(model, torch.full((2, 2), 0.5))
    values = policy_state_values(model, torch.full((2, 2), 0.5), gamma=0.5)
    assert values.tolist() == pytest.approx([2.5, 2.5])  # r_π = 1.25 per step, / (1 - γ)


@pytest.mark.parametrize(
    "probabilities, gamma, match",
    [
        (torch.full((4, 3), 1 / 3), None, r"probabilities must have shape \[\*batch, 4, 2\]"),
        (torch.full((2,), 0.5), None, r"probabilities must have shape"),
        (torch.full((4, 2), 0.6), None, r"rows of probabilities must sum to 1"),
        (torch.tensor([[1.5, -0.5]] * 4), None, r"probabilities has negative"),
        (torch.full((4, 2), 0.5, dtype=torch.float64), 1.5, r"gamma"),
        (torch.ones(4, 2, dtype=torch.bool), None, r"probabilities must be a real floating tensor"),
    ],
)
def test_bad_inputs_name_the_argument(probabilities, gamma, match):
    with pytest.raises(ValueError, match=match):
        policy_state_values(short_corridor_model(), probabilities, gamma)


def test_a_batch_that_does_not_broadcast_is_refused():
    models = random_model(5, 3, 0.9, 1, seed=40, batch=(3,))
    with pytest.raises(ValueError, match="probabilities has batch shape"):
        policy_state_values(models, torch.full((2, 5, 3), 1 / 3, dtype=torch.float64))
