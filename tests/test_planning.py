"""Dynamic programming (components.planning.dp) against plain-Python loops and known answers."""

from __future__ import annotations

import contextlib

import pytest
import torch

from components.envs.model import FiniteModel
from components.planning import (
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

ATOL = 1e-6
TOL = 1e-10  # planner tolerance in the reference comparisons, far below ATOL

# (n_states, n_actions, gamma, n_terminal): every S in {2, 5, 13}, A in {1, 3, 4}, γ in {0, .5, .9, .99},
# with and without terminal states.
CASES = [
    (2, 1, 0.0, 0),
    (2, 3, 0.5, 1),
    (2, 4, 0.9, 0),
    (5, 1, 0.99, 1),
    (5, 3, 0.9, 0),
    (5, 4, 0.99, 2),
    (13, 1, 0.5, 0),
    (13, 3, 0.9, 3),
    (13, 4, 0.99, 0),
    (13, 4, 0.0, 2),
]


# ---------------------------------------------------------------------------------------------------
# Random MDPs and the plain-Python reference
# ---------------------------------------------------------------------------------------------------


@contextlib.contextmanager
def default_dtype(dtype):
    previous = torch.get_default_dtype()
    torch.set_default_dtype(dtype)
    try:
        yield
    finally:
        torch.set_default_dtype(previous)


def random_model(n_states, n_actions, gamma, n_terminal=0, seed=0, dtype=torch.float64) -> FiniteModel:
    """A random MDP: skewed transition rows, Gaussian rewards R(s, a, s'), the last states terminal."""
    generator = torch.Generator().manual_seed(seed)
    P = torch.rand(n_states, n_actions, n_states, generator=generator, dtype=torch.float64) ** 4
    P = P / P.sum(-1, keepdim=True)
    R = torch.randn(n_states, n_actions, n_states, generator=generator, dtype=torch.float64)
    terminal = torch.zeros(n_states, dtype=torch.bool)
    terminal[n_states - n_terminal :] = True
    return FiniteModel.from_tensors(P.to(dtype), R.to(dtype), terminal, gamma=gamma)  # keeps the dtype


def random_policy_table(model, seed, stochastic):
    generator = torch.Generator().manual_seed(seed)
    if stochastic:
        weights = torch.rand(model.n_states, model.n_actions, generator=generator, dtype=torch.float64)
        return weights / weights.sum(-1, keepdim=True)
    return torch.randint(model.n_actions, (model.n_states,), generator=generator)


def as_lists(model):
    return model.P.tolist(), model.R.tolist(), model.terminal.tolist()


def reference_q(P, R, terminal, V, gamma):
    """Q(s,a) = Σ_s' P(s'|s,a) [R(s,a,s') + γ V(s')], V(terminal) = 0, by loops over s, a, s'."""
    n_states, n_actions = len(P), len(P[0])
    Q = [[0.0] * n_actions for _ in range(n_states)]
    for s in range(n_states):
        for a in range(n_actions):
            total = 0.0
            for s_next in range(n_states):
                v_next = 0.0 if terminal[s_next] else V[s_next]
                total += P[s][a][s_next] * (R[s][a][s_next] + gamma * v_next)
            Q[s][a] = total
    return Q


def max_abs_change(old, new):
    return max(abs(x - y) for x, y in zip(old, new))


def reference_value_iteration(model, gamma, tol):
    P, R, terminal = as_lists(model)
    V = [0.0] * len(P)
    while True:
        Q = reference_q(P, R, terminal, V, gamma)
        V_next = [max(Q[s]) for s in range(len(P))]
        delta = max_abs_change(V, V_next)
        V = V_next
        if delta < tol:
            return V, Q


def reference_policy_evaluation(model, policy, gamma, tol, V=None):
    """policy: list of action indices or list of rows of probabilities."""
    P, R, terminal = as_lists(model)
    n_states, n_actions = len(P), len(P[0])
    if not isinstance(policy[0], list):
        policy = [[1.0 if a == policy[s] else 0.0 for a in range(n_actions)] for s in range(n_states)]
    V = [0.0] * n_states if V is None else V
    while True:
        Q = reference_q(P, R, terminal, V, gamma)
        V_next = [sum(policy[s][a] * Q[s][a] for a in range(n_actions)) for s in range(n_states)]
        delta = max_abs_change(V, V_next)
        V = V_next
        if delta < tol:
            return V


def reference_policy_iteration(model, gamma, tol):
    """Sutton & Barto §4.3, switching only on a strict improvement by more than tol (their Exercise 4.4)."""
    P, R, terminal = as_lists(model)
    n_states, n_actions = len(P), len(P[0])
    policy = [0] * n_states
    V = [0.0] * n_states
    while True:
        V = reference_policy_evaluation(model, policy, gamma, tol, V)
        Q = reference_q(P, R, terminal, V, gamma)
        stable = True
        for s in range(n_states):
            best = max(Q[s])
            if best > Q[s][policy[s]] + tol:
                policy[s] = min(a for a in range(n_actions) if Q[s][a] >= best - tol)
                stable = False
        if stable:
            return V, policy


def clear_winner_states(Q, margin=1e-4):
    """Mask of states whose best action beats the second best by more than ``margin``."""
    if Q.shape[-1] == 1:
        return torch.ones(Q.shape[:-1], dtype=torch.bool)
    top2 = Q.topk(2, dim=-1).values
    return (top2[..., 0] - top2[..., 1]) > margin


def assert_close(actual, expected, atol=ATOL):
    expected = torch.as_tensor(expected, dtype=actual.dtype)
    torch.testing.assert_close(actual, expected, atol=atol, rtol=0)


# ---------------------------------------------------------------------------------------------------
# Backups and policy extraction
# ---------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("n_states, n_actions, gamma, n_terminal", CASES)
def test_q_from_v_matches_loops_and_ignores_values_of_terminal_states(n_states, n_actions, gamma, n_terminal):
    model = random_model(n_states, n_actions, gamma, n_terminal, seed=1)
    V = torch.randn(n_states, generator=torch.Generator().manual_seed(2), dtype=torch.float64)  # nonzero everywhere
    expected = reference_q(*as_lists(model), V.tolist(), gamma)
    assert_close(q_from_v(model, V), expected, atol=1e-12)
    assert_close(bellman_optimality_backup(model, V), [max(row) for row in expected], atol=1e-12)
    if n_terminal:
        assert (q_from_v(model, V)[model.terminal] == 0).all()


def test_q_from_v_gamma_argument_overrides_model_gamma():
    model = random_model(5, 3, 0.9, seed=3)
    V = torch.ones(5, dtype=torch.float64)
    assert_close(q_from_v(model, V, 0.5), reference_q(*as_lists(model), V.tolist(), 0.5), atol=1e-12)


@pytest.mark.parametrize("stochastic", [False, True])
def test_bellman_expectation_backup_matches_loops(stochastic):
    model = random_model(5, 3, 0.9, n_terminal=1, seed=4)
    policy = random_policy_table(model, seed=5, stochastic=stochastic)
    V = torch.randn(5, generator=torch.Generator().manual_seed(6), dtype=torch.float64)
    Q = reference_q(*as_lists(model), V.tolist(), 0.9)
    probabilities = policy.tolist() if stochastic else torch.nn.functional.one_hot(policy, 3).tolist()
    expected = [sum(p * q for p, q in zip(probabilities[s], Q[s])) for s in range(5)]
    assert_close(bellman_expectation_backup(model, V, policy), expected, atol=1e-12)


def test_greedy_policy_breaks_ties_towards_lowest_index_and_atol_widens_ties():
    Q = torch.tensor(
        [[1.0, 3.0, 3.0], [5.0, 5.0, 5.0], [2.0, 2.0 + 1e-9, 0.0], [0.0, -1.0, 4.0]], dtype=torch.float64
    )
    assert greedy_policy_from_q(Q).tolist() == [1, 0, 1, 2]
    assert greedy_policy_from_q(Q, atol=1e-6).tolist() == [1, 0, 0, 2]
    assert greedy_action_mask(Q).tolist() == [
        [False, True, True],
        [True, True, True],
        [False, True, False],
        [False, False, True],
    ]
    assert greedy_action_mask(Q, atol=1e-6)[2].tolist() == [True, True, False]
    assert greedy_policy_from_q(Q).dtype == torch.long


def test_greedy_policy_from_v_is_one_step_lookahead():
    model = random_model(13, 4, 0.9, n_terminal=2, seed=7)
    V = torch.randn(13, generator=torch.Generator().manual_seed(8), dtype=torch.float64)
    Q = reference_q(*as_lists(model), V.tolist(), 0.9)
    expected = [max(range(4), key=lambda a: (Q[s][a], -a)) for s in range(13)]  # lowest index among ties
    assert greedy_policy_from_v(model, V).tolist() == expected


# ---------------------------------------------------------------------------------------------------
# Planners against the reference
# ---------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("n_states, n_actions, gamma, n_terminal", CASES)
def test_value_iteration_matches_reference(n_states, n_actions, gamma, n_terminal):
    model = random_model(n_states, n_actions, gamma, n_terminal, seed=10 + n_states)
    result = value_iteration(model, tol=TOL)
    V, Q = reference_value_iteration(model, gamma, TOL)
    assert isinstance(result, PlanningResult)
    assert result.converged and result.sweeps == len(result.deltas)
    assert result.deltas[-1] < TOL and all(delta >= TOL for delta in result.deltas[:-1])
    assert_close(result.values, V)
    assert_close(result.q_values, Q)
    assert torch.equal(result.values, result.q_values.amax(-1))
    assert result.policy.dtype == torch.long and result.policy.shape == (n_states,)
    assert (result.values[model.terminal] == 0).all()


@pytest.mark.parametrize("stochastic", [False, True])
@pytest.mark.parametrize("n_states, n_actions, gamma, n_terminal", CASES)
def test_policy_evaluation_matches_reference(n_states, n_actions, gamma, n_terminal, stochastic):
    model = random_model(n_states, n_actions, gamma, n_terminal, seed=20 + n_states)
    policy = random_policy_table(model, seed=21, stochastic=stochastic)
    result = policy_evaluation(model, policy, tol=TOL)
    assert result.converged
    assert_close(result.values, reference_policy_evaluation(model, policy.tolist(), gamma, TOL))


@pytest.mark.parametrize("n_states, n_actions, gamma, n_terminal", [c for c in CASES if c[2] < 1])
def test_policy_evaluation_matches_linear_solve(n_states, n_actions, gamma, n_terminal):
    """V^π solves (I - γ P_π) V = r_π exactly (with P_π's terminal columns zeroed, as V(terminal) = 0)."""
    model = random_model(n_states, n_actions, gamma, n_terminal, seed=30 + n_states)
    policy = random_policy_table(model, seed=31, stochastic=True)
    P_pi = torch.einsum("sa,sat->st", policy, model.P) * (~model.terminal).double()
    r_pi = torch.einsum("sa,sa->s", policy, model.expected_reward)
    exact = torch.linalg.solve(torch.eye(n_states, dtype=torch.float64) - gamma * P_pi, r_pi)
    assert_close(policy_evaluation(model, policy, tol=TOL).values, exact)


@pytest.mark.parametrize("n_states, n_actions, gamma, n_terminal", CASES)
def test_policy_iteration_matches_reference(n_states, n_actions, gamma, n_terminal):
    model = random_model(n_states, n_actions, gamma, n_terminal, seed=40 + n_states)
    result = policy_iteration(model, tol=TOL)
    V, policy = reference_policy_iteration(model, gamma, TOL)
    assert result.converged
    assert_close(result.values, V)
    clear = clear_winner_states(result.q_values)
    assert result.policy[clear].tolist() == torch.tensor(policy)[clear].tolist()


@pytest.mark.parametrize("n_states, n_actions, gamma, n_terminal", CASES)
def test_policy_iteration_value_iteration_and_q_iteration_agree(n_states, n_actions, gamma, n_terminal):
    model = random_model(n_states, n_actions, gamma, n_terminal, seed=50 + n_states)
    by_vi = value_iteration(model, tol=TOL)
    by_qi = q_value_iteration(model, tol=TOL)
    by_pi = policy_iteration(model, tol=TOL)
    for other in (by_qi, by_pi):
        assert other.converged
        assert_close(other.values, by_vi.values)
        assert_close(other.q_values, by_vi.q_values)
    clear = clear_winner_states(by_vi.q_values)
    assert torch.equal(by_qi.policy[clear], by_vi.policy[clear])
    assert torch.equal(by_pi.policy[clear], by_vi.policy[clear])
    # Policy iteration needs far fewer (evaluate + improve) iterations than value iteration needs sweeps.
    assert by_pi.sweeps <= by_vi.sweeps


def test_optimal_policy_evaluates_to_optimal_values_and_bellman_residual_vanishes():
    for seed, (n_states, n_actions, gamma, n_terminal) in enumerate(CASES):
        model = random_model(n_states, n_actions, gamma, n_terminal, seed=60 + seed)
        optimal = value_iteration(model, tol=TOL)
        assert_close(policy_evaluation(model, optimal.policy, tol=TOL).values, optimal.values)
        Q = reference_q(*as_lists(model), optimal.values.tolist(), gamma)
        residual = max(abs(max(Q[s]) - optimal.values[s].item()) for s in range(n_states))
        assert residual < ATOL


# ---------------------------------------------------------------------------------------------------
# Batches
# ---------------------------------------------------------------------------------------------------


def test_batch_of_mdps_gives_the_same_answers_as_each_alone():
    models = [random_model(5, 3, 0.9, n_terminal=seed % 2, seed=70 + seed) for seed in range(4)]
    batch = FiniteModel.stack(models)
    policies = torch.stack([random_policy_table(m, seed=71, stochastic=True) for m in models])
    planners = {
        "value_iteration": lambda m: value_iteration(m, tol=TOL),
        "q_value_iteration": lambda m: q_value_iteration(m, tol=TOL),
        "policy_iteration": lambda m: policy_iteration(m, tol=TOL),
    }
    for name, plan in planners.items():
        together = plan(batch)
        assert together.values.shape == (4, 5) and together.q_values.shape == (4, 5, 3)
        assert together.policy.shape == (4, 5)
        for i, model in enumerate(models):
            alone = plan(model)
            assert_close(together.values[i], alone.values)
            assert_close(together.q_values[i], alone.q_values)
            assert torch.equal(together.policy[i], alone.policy), name
        # The batch stops when its slowest member has converged.
        assert together.sweeps == max(plan(model).sweeps for model in models)
    together = policy_evaluation(batch, policies, tol=TOL)
    for i, model in enumerate(models):
        assert_close(together.values[i], policy_evaluation(model, policies[i], tol=TOL).values)


def test_batch_of_policies_on_one_model():
    model = random_model(13, 4, 0.9, n_terminal=2, seed=80)
    policies = torch.randint(4, (6, 13), generator=torch.Generator().manual_seed(81))
    together = policy_evaluation(model, policies, tol=TOL)
    assert together.values.shape == (6, 13)
    for i in range(6):
        assert_close(together.values[i], policy_evaluation(model, policies[i], tol=TOL).values)


# ---------------------------------------------------------------------------------------------------
# Known answers and special cases
# ---------------------------------------------------------------------------------------------------


def double_bandit() -> FiniteModel:
    """Note 003's double bandit: states (win, lose); blue (0) pays 1, red (1) pays 2 w.p. 0.75, else 0."""
    P = torch.zeros(2, 2, 2)
    P[:, 0, 0] = 1.0  # blue: $1, always "win"
    P[:, 1, 0], P[:, 1, 1] = 0.75, 0.25  # red: win ($2) or lose ($0)
    R = torch.zeros(2, 2, 2)
    R[:, 0, 0] = 1.0
    R[:, 1, 0] = 2.0
    return FiniteModel.from_tensors(P, R, gamma=1.0, state_names=("win", "lose"), action_names=("blue", "red"))


@pytest.mark.parametrize("planner", [value_iteration, q_value_iteration])
def test_finite_horizon_double_bandit_gives_150_over_100_steps(planner):
    result = planner(double_bandit(), max_sweeps=100)
    assert_close(result.values, [150.0, 150.0], atol=1e-4)
    assert result.policy.tolist() == [1, 1]  # red
    assert result.sweeps == 100 and not result.converged
    one_step = planner(double_bandit(), max_sweeps=1)
    assert_close(one_step.values, [1.5, 1.5])
    assert_close(one_step.q_values, [[1.0, 1.5], [1.0, 1.5]])


def test_policy_iteration_does_not_flip_between_equally_good_actions():
    """Action 1 is a copy of action 0: starting from action 1, no switch is a strict improvement."""
    base = random_model(5, 2, 0.9, seed=90)
    P = torch.cat([base.P[:, :1], base.P[:, :1]], dim=1)
    R = torch.cat([base.R[:, :1], base.R[:, :1]], dim=1)
    with default_dtype(torch.float64):
        model = FiniteModel.from_tensors(P, R, gamma=0.9)
    result = policy_iteration(model, tol=TOL, initial_policy=torch.ones(5, dtype=torch.long))
    assert result.converged and result.sweeps == 1
    assert result.policy.tolist() == [0] * 5  # reported greedy policy: lowest index among the ties
    assert greedy_action_mask(result.q_values).all()


def test_gamma_one_episodic_chain():
    """A corridor 0 -> 1 -> 2 -> 3 (terminal), reward -1 per step: V = (-3, -2, -1, 0) with γ = 1."""
    P = torch.zeros(4, 1, 4)
    for s in range(3):
        P[s, 0, s + 1] = 1.0
    P[3, 0, 3] = 1.0
    model = FiniteModel.from_tensors(P, -torch.ones(4, 1), terminal=[False, False, False, True], gamma=1.0)
    for result in (value_iteration(model), policy_iteration(model), q_value_iteration(model),
                   policy_evaluation(model, torch.zeros(4, dtype=torch.long))):
        assert result.converged
        assert_close(result.values, [-3.0, -2.0, -1.0, 0.0])


def test_float32_model_is_planned_in_float64_and_returned_in_float32():
    model32 = random_model(13, 4, 0.99, seed=100, dtype=torch.float32)
    model64 = random_model(13, 4, 0.99, seed=100, dtype=torch.float64)
    result32, result64 = value_iteration(model32), value_iteration(model64)
    assert result32.values.dtype == result32.q_values.dtype == torch.float32
    assert result32.converged and result32.deltas[-1] < 1e-8
    torch.testing.assert_close(result32.values.double(), result64.values, atol=1e-4, rtol=0)


def test_deltas_shrink_geometrically_for_value_iteration():
    """The optimality backup is a γ-contraction in the max norm: Δ_{k+1} <= γ Δ_k."""
    result = value_iteration(random_model(13, 3, 0.9, seed=110))
    deltas = torch.tensor(result.deltas, dtype=torch.float64)
    assert (deltas[1:] <= 0.9 * deltas[:-1] + 1e-12).all()


# ---------------------------------------------------------------------------------------------------
# Errors
# ---------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "call, name",
    [
        (lambda m: value_iteration(m, gamma=1.5), "gamma"),
        (lambda m: value_iteration(m, gamma=-0.1), "gamma"),
        (lambda m: policy_iteration(m, gamma=2.0), "gamma"),
        (lambda m: q_from_v(m, torch.zeros(3), gamma=-1.0), "gamma"),
        (lambda m: value_iteration(m, tol=0.0), "tol"),
        (lambda m: q_value_iteration(m, tol=-1e-3), "tol"),
        (lambda m: policy_evaluation(m, torch.zeros(3, dtype=torch.long), tol=0.0), "tol"),
        (lambda m: value_iteration(m, max_sweeps=0), "max_sweeps"),
        (lambda m: policy_iteration(m, max_iterations=0), "max_iterations"),
        (lambda m: policy_evaluation(m, torch.tensor([0, 1, 2])), "policy"),  # action 2 of 2
        (lambda m: policy_evaluation(m, torch.tensor([0, -1, 0])), "policy"),
        (lambda m: policy_evaluation(m, torch.zeros(4, dtype=torch.long)), "policy"),  # 4 states of 3
        (lambda m: policy_evaluation(m, torch.tensor([[0.5, 0.6], [1.0, 0.0], [0.0, 1.0]])), "policy"),
        (lambda m: policy_evaluation(m, torch.tensor([[1.5, -0.5], [1.0, 0.0], [0.0, 1.0]])), "policy"),
        (lambda m: policy_evaluation(m, torch.ones(3, dtype=torch.bool)), "policy"),
        (lambda m: bellman_expectation_backup(m, torch.zeros(3), torch.full((3, 2), 0.4)), "policy"),
        (lambda m: policy_iteration(m, initial_policy=torch.full((3, 2), 0.5)), "initial_policy"),
        (lambda m: q_from_v(m, torch.zeros(4)), "V"),
        (lambda m: greedy_policy_from_q(torch.zeros(3, 2), atol=-1.0), "atol"),
    ],
)
def test_errors_name_the_parameter(call, name):
    model = random_model(3, 2, 0.9, seed=120)
    with pytest.raises(ValueError, match=rf"\b{name}\b"):
        call(model)
