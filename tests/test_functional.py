"""The functional layer (components.functional) against slow, obvious Python loops and known identities.

The loops below go over batch elements and time one by one and compute every return from its
definition, episode by episode: an n-step return as an explicit sum, a λ-return as the weighted average
of the n-step returns of its episode (never by the backward recursion the library uses).

The random trajectories have terminations and truncations in the middle, episodes of every length,
and the three ways a trajectory can end (cut while running, truncated, terminated). Where a step is
terminated its next value is NaN: the library must ignore it.
"""

from __future__ import annotations

import dataclasses
import math
import zlib

import pytest
import torch
from random_data import random_flags
from torchrl.objectives.value.functional import td0_return_estimate, td1_return_estimate, td_lambda_return_estimate

from components.functional import (
    accumulating_trace,
    bootstrap_values,
    epsilon_greedy_probabilities,
    epsilon_greedy_probabilities_unchecked,
    greedy_probabilities_unchecked,
    softmax_probabilities,
    softmax_probabilities_unchecked,
    discounted_returns,
    dutch_trace,
    expected_sarsa_targets,
    expected_values,
    greedy_probabilities,
    lambda_returns,
    n_step_returns,
    q_learning_targets,
    replacing_trace,
    reset_traces,
    sarsa_targets,
    td_errors,
    td_targets,
)

GAMMAS = [0.0, 0.5, 0.9, 1.0]
LAMBDAS = [0.0, 0.3, 0.8, 1.0]
HORIZONS = [1, 2, 3, 5, 20]
# (batch shape, trajectory length T)
SHAPES = [((3,), 1), ((3,), 7), ((3,), 30), ((2, 2), 1), ((2, 2), 7), ((2, 2), 30)]
SHAPE_IDS = [f"B{list(batch)}-T{T}" for batch, T in SHAPES]
N_ACTIONS = 4


# ---------------------------------------------------------------------------------------------------
# Random data
# ---------------------------------------------------------------------------------------------------


@dataclasses.dataclass
class Trajectory:
    rewards: torch.Tensor
    values: torch.Tensor  # V(s_t)
    next_values: torch.Tensor  # V(s_{t+1}), NaN where terminated
    terminated: torch.Tensor
    done: torch.Tensor
    next_q_values: torch.Tensor  # Q(s_{t+1}, ·), [*B, T, A], NaN where terminated
    next_probabilities: torch.Tensor  # π(·|s_{t+1}), [*B, T, A]


def random_trajectory(batch_shape, T, seed=0) -> Trajectory:
    generator = torch.Generator().manual_seed(seed)
    shape = (*batch_shape, T)

    def normal(*size):
        return torch.randn(size, generator=generator, dtype=torch.float64)

    done, terminated = random_flags(shape, generator)

    next_q_values = normal(*shape, N_ACTIONS)
    next_probabilities = torch.softmax(2 * normal(*shape, N_ACTIONS), dim=-1)
    nan = torch.tensor(math.nan, dtype=torch.float64)
    return Trajectory(
        rewards=normal(*shape),
        values=normal(*shape),
        next_values=torch.where(terminated, nan, normal(*shape)),
        terminated=terminated,
        done=done,
        next_q_values=torch.where(terminated[..., None], nan, next_q_values),
        next_probabilities=next_probabilities,
    )


def seed_of(*parameters) -> int:
    """A seed that depends on the test's parameters, the same in every run (unlike hash())."""
    return zlib.crc32(repr(parameters).encode())


# ---------------------------------------------------------------------------------------------------
# Slow, obvious references: one batch row at a time, one step at a time
# ---------------------------------------------------------------------------------------------------


def rows(x: torch.Tensor) -> list:
    """A [*B, T] tensor as a list of rows (lists of Python numbers), one per batch element."""
    return x.reshape(-1, x.shape[-1]).tolist()


def loop_over_batch(row_function, shape, *tensors) -> torch.Tensor:
    """Call ``row_function`` on each batch element's rows of ``tensors`` and stack the results."""
    per_row = [row_function(*row) for row in zip(*(rows(tensor) for tensor in tensors))]
    return torch.tensor(per_row, dtype=torch.float64).reshape(shape)


def episode_end(t, done, terminated) -> int:
    """The last step of t's episode inside the trajectory (the trajectory's last step if it never ends)."""
    end = t
    while not (done[end] or terminated[end]) and end < len(done) - 1:
        end += 1
    return end


def loop_n_step_return(t, n, rewards, next_values, terminated, done, gamma) -> float:
    """G_{t:t+n}: at most n rewards of t's episode, then the value of where they led unless terminal."""
    last = min(t + n - 1, episode_end(t, done, terminated))
    total = sum(gamma ** (k - t) * rewards[k] for k in range(t, last + 1))
    if not terminated[last]:
        total += gamma ** (last - t + 1) * next_values[last]
    return total


def loop_monte_carlo_return(t, rewards, done, gamma, next_values=None, terminated=None) -> float:
    """G_t: all rewards to the end of t's episode; plus the value there if bootstrapping and not terminal."""
    terminated = terminated or [False] * len(rewards)
    end = episode_end(t, done, terminated)
    total = sum(gamma ** (k - t) * rewards[k] for k in range(t, end + 1))
    if next_values is not None and not terminated[end]:
        total += gamma ** (end - t + 1) * next_values[end]
    return total


def loop_lambda_return(t, rewards, next_values, terminated, done, gamma, lambdas) -> float:
    """G^λ_t as the weighted average of the n-step returns G_{t:t+n}, n = 1 .. N, of t's episode.

    For a constant λ the weights are the book's (1-λ) λ^{n-1} for n < N and λ^{N-1} for the last,
    N-step return (§12.1). With one λ per step, the weight of G_{t:t+n} is the product of the λ's of
    the n-1 steps continued past, times (1 - λ) of the step where it stops.
    """
    n_steps_left = episode_end(t, done, terminated) - t + 1
    total, weight_of_continuing = 0.0, 1.0
    for n in range(1, n_steps_left + 1):
        lambda_here = lambdas[t + n - 1]
        weight = weight_of_continuing * ((1 - lambda_here) if n < n_steps_left else 1.0)
        total += weight * loop_n_step_return(t, n, rewards, next_values, terminated, done, gamma)
        weight_of_continuing *= lambda_here
    return total


def loop_one_step_target(reward, next_value, terminated, gamma) -> float:
    return reward if terminated else reward + gamma * next_value


# ---------------------------------------------------------------------------------------------------
# Returns vs loops
# ---------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("bootstrap", [False, True], ids=["no-bootstrap", "bootstrap"])
@pytest.mark.parametrize("batch_shape, T", SHAPES, ids=SHAPE_IDS)
@pytest.mark.parametrize("gamma", GAMMAS)
def test_discounted_returns_match_loop(gamma, batch_shape, T, bootstrap):
    data = random_trajectory(batch_shape, T, seed_of("mc", gamma, batch_shape, T))
    shape = data.rewards.shape
    if bootstrap:
        actual = discounted_returns(data.rewards, data.done, gamma, data.next_values, data.terminated)

        def row_returns(rewards, done, next_values, terminated):
            return [loop_monte_carlo_return(t, rewards, done, gamma, next_values, terminated) for t in range(T)]

        expected = loop_over_batch(row_returns, shape, data.rewards, data.done, data.next_values, data.terminated)
    else:
        actual = discounted_returns(data.rewards, data.done, gamma)

        def row_returns(rewards, done):
            return [loop_monte_carlo_return(t, rewards, done, gamma) for t in range(T)]

        expected = loop_over_batch(row_returns, shape, data.rewards, data.done)
    torch.testing.assert_close(actual, expected)


@pytest.mark.parametrize("batch_shape, T", SHAPES, ids=SHAPE_IDS)
@pytest.mark.parametrize("n", HORIZONS)
@pytest.mark.parametrize("gamma", GAMMAS)
def test_n_step_returns_match_loop(gamma, n, batch_shape, T):
    data = random_trajectory(batch_shape, T, seed_of("n-step", gamma, n, batch_shape, T))
    actual = n_step_returns(data.rewards, data.next_values, data.terminated, data.done, gamma, n)

    def row_returns(rewards, next_values, terminated, done):
        return [loop_n_step_return(t, n, rewards, next_values, terminated, done, gamma) for t in range(T)]

    expected = loop_over_batch(
        row_returns, data.rewards.shape, data.rewards, data.next_values, data.terminated, data.done
    )
    torch.testing.assert_close(actual, expected)


@pytest.mark.parametrize("batch_shape, T", SHAPES, ids=SHAPE_IDS)
@pytest.mark.parametrize("lmbda", LAMBDAS)
@pytest.mark.parametrize("gamma", GAMMAS)
def test_lambda_returns_match_weighted_average_of_n_step_returns(gamma, lmbda, batch_shape, T):
    data = random_trajectory(batch_shape, T, seed_of("lambda", gamma, lmbda, batch_shape, T))
    actual = lambda_returns(data.rewards, data.next_values, data.terminated, data.done, gamma, lmbda)

    def row_returns(rewards, next_values, terminated, done):
        lambdas = [lmbda] * T
        return [loop_lambda_return(t, rewards, next_values, terminated, done, gamma, lambdas) for t in range(T)]

    expected = loop_over_batch(
        row_returns, data.rewards.shape, data.rewards, data.next_values, data.terminated, data.done
    )
    torch.testing.assert_close(actual, expected)


@pytest.mark.parametrize("batch_shape, T", SHAPES, ids=SHAPE_IDS)
@pytest.mark.parametrize("gamma", GAMMAS)
def test_lambda_returns_with_one_lambda_per_step_match_loop(gamma, batch_shape, T):
    data = random_trajectory(batch_shape, T, seed_of("lambda-per-step", gamma, batch_shape, T))
    generator = torch.Generator().manual_seed(seed_of("lambdas", gamma, T))
    lambdas = torch.rand(data.rewards.shape, generator=generator, dtype=torch.float64)
    lambdas.view(-1)[::3] = 0.0  # include the extremes, where traces are cut or never decay
    lambdas.view(-1)[1::5] = 1.0
    actual = lambda_returns(data.rewards, data.next_values, data.terminated, data.done, gamma, lambdas)

    def row_returns(rewards, next_values, terminated, done, lambdas):
        return [loop_lambda_return(t, rewards, next_values, terminated, done, gamma, lambdas) for t in range(T)]

    expected = loop_over_batch(
        row_returns, data.rewards.shape, data.rewards, data.next_values, data.terminated, data.done, lambdas
    )
    torch.testing.assert_close(actual, expected)


# ---------------------------------------------------------------------------------------------------
# One-step targets vs loops
# ---------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("batch_shape, T", SHAPES, ids=SHAPE_IDS)
@pytest.mark.parametrize("gamma", GAMMAS)
def test_one_step_targets_match_loop(gamma, batch_shape, T):
    data = random_trajectory(batch_shape, T, seed_of("one-step", gamma, batch_shape, T))
    shape = data.rewards.shape

    def row_targets(rewards, next_values, terminated):
        return [loop_one_step_target(r, v, term, gamma) for r, v, term in zip(rewards, next_values, terminated)]

    def row_errors(rewards, values, next_values, terminated):
        return [
            loop_one_step_target(r, v_next, term, gamma) - v
            for r, v, v_next, term in zip(rewards, values, next_values, terminated)
        ]

    expected = loop_over_batch(row_targets, shape, data.rewards, data.next_values, data.terminated)
    torch.testing.assert_close(td_targets(data.rewards, data.next_values, data.terminated, gamma), expected)
    torch.testing.assert_close(sarsa_targets(data.rewards, data.next_values, data.terminated, gamma), expected)
    torch.testing.assert_close(
        td_errors(data.rewards, data.values, data.next_values, data.terminated, gamma),
        loop_over_batch(row_errors, shape, data.rewards, data.values, data.next_values, data.terminated),
    )


@pytest.mark.parametrize("batch_shape, T", SHAPES, ids=SHAPE_IDS)
@pytest.mark.parametrize("gamma", GAMMAS)
def test_expected_sarsa_and_q_learning_targets_match_loop(gamma, batch_shape, T):
    data = random_trajectory(batch_shape, T, seed_of("action-values", gamma, batch_shape, T))
    q_rows = data.next_q_values.reshape(-1, T, N_ACTIONS).tolist()
    p_rows = data.next_probabilities.reshape(-1, T, N_ACTIONS).tolist()
    expected_sarsa, q_learning = [], []
    for rewards, terminated, q_row, p_row in zip(rows(data.rewards), rows(data.terminated), q_rows, p_rows):
        expected_sarsa.append([])
        q_learning.append([])
        for t in range(T):
            expected_next = sum(p * q for p, q in zip(p_row[t], q_row[t]))
            expected_sarsa[-1].append(loop_one_step_target(rewards[t], expected_next, terminated[t], gamma))
            q_learning[-1].append(loop_one_step_target(rewards[t], max(q_row[t]), terminated[t], gamma))
    shape = data.rewards.shape
    torch.testing.assert_close(
        expected_sarsa_targets(data.rewards, data.next_q_values, data.next_probabilities, data.terminated, gamma),
        torch.tensor(expected_sarsa, dtype=torch.float64).reshape(shape),
    )
    torch.testing.assert_close(
        q_learning_targets(data.rewards, data.next_q_values, data.terminated, gamma),
        torch.tensor(q_learning, dtype=torch.float64).reshape(shape),
    )


def test_expected_values_and_greedy_probabilities_match_loop():
    generator = torch.Generator().manual_seed(3)
    # Small integers make ties between actions common.
    q_values = torch.randint(0, 3, (2, 5, N_ACTIONS), generator=generator).to(torch.float64)
    probabilities = torch.softmax(torch.randn(2, 5, N_ACTIONS, generator=generator, dtype=torch.float64), -1)
    greedy, expected = [], []
    for q_row, p_row in zip(q_values.reshape(-1, N_ACTIONS).tolist(), probabilities.reshape(-1, N_ACTIONS).tolist()):
        best = max(q_row)
        n_best = sum(q == best for q in q_row)
        greedy.append([1 / n_best if q == best else 0.0 for q in q_row])
        expected.append(sum(p * q for p, q in zip(p_row, q_row)))
    torch.testing.assert_close(
        greedy_probabilities(q_values), torch.tensor(greedy, dtype=torch.float64).reshape(q_values.shape)
    )
    torch.testing.assert_close(
        expected_values(q_values, probabilities), torch.tensor(expected, dtype=torch.float64).reshape(2, 5)
    )
    assert (greedy_probabilities(q_values) == 0.5).any(), "the data should contain ties"


def test_softmax_probabilities_match_the_plain_definition_and_line_up_per_run_temperatures():
    q_values = torch.tensor([[[1.0, 2.0, 0.0], [0.0, 0.0, 0.0]], [[3.0, -1.0, 2.0], [5.0, 5.0, 4.0]]])  # [2, 2, 3]
    temperature = torch.tensor([0.5, 2.0])  # one τ per run (the leading dim)
    expected = [[[math.exp(q / tau) for q in row] for row in run] for run, tau in zip(q_values.tolist(), [0.5, 2.0])]
    expected = torch.tensor([[[e / sum(row) for e in row] for row in run] for run in expected])
    torch.testing.assert_close(softmax_probabilities(q_values, temperature), expected)
    torch.testing.assert_close(softmax_probabilities(q_values[0], 0.5), expected[0])
    assert torch.equal(softmax_probabilities(q_values, 1.0), softmax_probabilities_unchecked(q_values, 1.0))
    # a large τ approaches the uniform policy, a small one the greedy one
    torch.testing.assert_close(softmax_probabilities(q_values, 1e6), torch.full_like(q_values, 1 / 3), atol=1e-5, rtol=0)
    torch.testing.assert_close(softmax_probabilities(q_values[:1, :1], 1e-3), torch.tensor([[[0.0, 1.0, 0.0]]]))
    for bad in (0.0, -1.0, float("nan"), float("inf"), torch.tensor([1.0, 0.0])):
        with pytest.raises(ValueError, match="temperature"):
            softmax_probabilities(q_values, bad)
    with pytest.raises(ValueError, match="temperature.*line up"):
        softmax_probabilities(q_values, torch.ones(3))


def test_the_kernels_compute_what_the_checked_functions_compute():
    """The unchecked kernels are the checked functions' math: same numbers on valid input, no checks."""
    generator = torch.Generator().manual_seed(5)
    q_values = torch.randint(0, 3, (4, 6, N_ACTIONS), generator=generator).float()
    epsilon = torch.tensor([0.0, 0.1, 0.5, 1.0])
    assert torch.equal(epsilon_greedy_probabilities(q_values, epsilon),
                       epsilon_greedy_probabilities_unchecked(q_values, epsilon[:, None, None]))
    assert torch.equal(greedy_probabilities(q_values), greedy_probabilities_unchecked(q_values))
    assert torch.equal(greedy_probabilities(q_values), epsilon_greedy_probabilities(q_values, 0.0))
    # the bootstrap rule: zero where terminated, even over a NaN; the value where only truncated
    next_values = torch.tensor([1.5, float("nan"), -2.0])
    terminated = torch.tensor([False, True, False])
    assert bootstrap_values(next_values, terminated).tolist() == [1.5, 0.0, -2.0]


# ---------------------------------------------------------------------------------------------------
# Identities
# ---------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("batch_shape, T", SHAPES, ids=SHAPE_IDS)
@pytest.mark.parametrize("gamma", GAMMAS)
def test_lambda_one_is_bootstrapped_monte_carlo_return(gamma, batch_shape, T):
    data = random_trajectory(batch_shape, T, seed_of("lambda=1", gamma, batch_shape, T))
    torch.testing.assert_close(
        lambda_returns(data.rewards, data.next_values, data.terminated, data.done, gamma, 1.0),
        discounted_returns(data.rewards, data.done, gamma, data.next_values, data.terminated),
    )


@pytest.mark.parametrize("batch_shape, T", SHAPES, ids=SHAPE_IDS)
@pytest.mark.parametrize("gamma", GAMMAS)
def test_lambda_zero_and_one_step_are_the_td_target(gamma, batch_shape, T):
    data = random_trajectory(batch_shape, T, seed_of("lambda=0", gamma, batch_shape, T))
    one_step = td_targets(data.rewards, data.next_values, data.terminated, gamma)
    torch.testing.assert_close(
        lambda_returns(data.rewards, data.next_values, data.terminated, data.done, gamma, 0.0), one_step
    )
    torch.testing.assert_close(
        n_step_returns(data.rewards, data.next_values, data.terminated, data.done, gamma, 1), one_step
    )


@pytest.mark.parametrize("batch_shape, T", SHAPES, ids=SHAPE_IDS)
@pytest.mark.parametrize("gamma", GAMMAS)
def test_n_step_return_beyond_the_episode_is_the_monte_carlo_return(gamma, batch_shape, T):
    data = random_trajectory(batch_shape, T, seed_of("n>=T", gamma, batch_shape, T))
    monte_carlo = discounted_returns(data.rewards, data.done, gamma, data.next_values, data.terminated)
    for n in (T, T + 3):  # no episode in the trajectory is longer than T
        torch.testing.assert_close(
            n_step_returns(data.rewards, data.next_values, data.terminated, data.done, gamma, n), monte_carlo
        )


@pytest.mark.parametrize("lmbda", [0.3, 0.8])
@pytest.mark.parametrize("gamma", GAMMAS)
def test_per_step_lambda_tensor_of_one_value_equals_the_number(gamma, lmbda):
    data = random_trajectory((2, 2), 30, seed_of("lambda-tensor", gamma, lmbda))
    args = (data.rewards, data.next_values, data.terminated, data.done, gamma)
    torch.testing.assert_close(
        lambda_returns(*args, torch.full_like(data.rewards, lmbda)), lambda_returns(*args, lmbda)
    )


@pytest.mark.parametrize("lmbda", LAMBDAS)
@pytest.mark.parametrize("gamma", GAMMAS)
def test_lambda_return_of_a_terminated_episode_is_the_weighted_sum_of_n_step_returns(gamma, lmbda):
    """§12.1 eq. 12.3: G^λ_t = (1-λ) Σ_{n=1}^{T-t-1} λ^{n-1} G_{t:t+n} + λ^{T-t-1} G_t, one episode."""
    T = 8
    data = random_trajectory((3,), T, seed_of("single-episode", gamma, lmbda))
    done = torch.zeros(3, T, dtype=torch.bool)
    done[:, -1] = True
    terminated = done.clone()
    next_values = torch.where(terminated, math.nan, data.values)
    args = (data.rewards, next_values, terminated, done, gamma)

    steps_left = T - 1 - torch.arange(T, dtype=torch.float64)
    weighted_sum = lmbda**steps_left * discounted_returns(data.rewards, done, gamma)
    for n in range(1, T):
        starts_covered = torch.arange(T) < T - n  # the n-step return of t is a weighted term for n < T - t
        weighted_sum = weighted_sum + torch.where(
            starts_covered, (1 - lmbda) * lmbda ** (n - 1) * n_step_returns(*args, n), 0.0
        )
    torch.testing.assert_close(lambda_returns(*args, lmbda), weighted_sum.to(torch.float64))


@pytest.mark.parametrize("gamma", GAMMAS)
def test_expected_sarsa_under_the_greedy_policy_is_q_learning(gamma):
    data = random_trajectory((2, 2), 30, seed_of("greedy", gamma))
    q_values = torch.round(data.next_q_values * 2) / 2  # ties between actions are frequent
    greedy = greedy_probabilities(q_values.nan_to_num(0.0))
    torch.testing.assert_close(
        expected_sarsa_targets(data.rewards, q_values, greedy, data.terminated, gamma),
        q_learning_targets(data.rewards, q_values, data.terminated, gamma),
    )


@pytest.mark.parametrize("gamma", GAMMAS)
def test_td_errors_are_targets_minus_values(gamma):
    data = random_trajectory((3,), 30, seed_of("delta", gamma))
    torch.testing.assert_close(
        td_errors(data.rewards, data.values, data.next_values, data.terminated, gamma),
        td_targets(data.rewards, data.next_values, data.terminated, gamma) - data.values,
    )


def test_a_terminated_step_counts_as_done_even_if_done_is_false():
    data = random_trajectory((3,), 30, seed=11)
    done_without_terminations = data.done & ~data.terminated
    for returns in (
        lambda done: lambda_returns(data.rewards, data.next_values, data.terminated, done, 0.9, 0.8),
        lambda done: n_step_returns(data.rewards, data.next_values, data.terminated, done, 0.9, 5),
        lambda done: discounted_returns(data.rewards, done, 0.9, data.next_values, data.terminated),
    ):
        torch.testing.assert_close(returns(done_without_terminations), returns(data.done))


@pytest.mark.parametrize("table_shape", [(5,), (4, 3)], ids=["V-table", "Q-table"])
@pytest.mark.parametrize("lmbda", LAMBDAS)
@pytest.mark.parametrize("gamma", GAMMAS)
def test_offline_lambda_return_updates_equal_accumulating_trace_updates(gamma, lmbda, table_shape):
    """Offline equivalence of the forward and backward views (§12.2), on a table held fixed.

    Σ_t α (G^λ_t - V(s_t)) x_t  ==  Σ_t α δ_t e_t  with accumulating traces reset at every episode start,
    where x_t is the one-hot of the visited cell (a state for V, a state-action pair for Q).
    """
    n_runs, T, alpha = 3, 30, 0.1
    n_cells = math.prod(table_shape)
    generator = torch.Generator().manual_seed(seed_of("offline", gamma, lmbda, table_shape))
    table = torch.randn(n_runs, n_cells, generator=generator, dtype=torch.float64)
    cells = torch.randint(n_cells, (n_runs, T), generator=generator)  # the cell visited at step t
    next_cells = torch.randint(n_cells, (n_runs, T), generator=generator)  # where a done step led
    done = torch.rand(n_runs, T, generator=generator) < 0.2
    terminated = done & (torch.rand(n_runs, T, generator=generator) < 0.5)
    done[:, 10] = terminated[:, 10] = True
    done[:, 20], terminated[:, 20] = True, False
    # Inside an episode, step t leads to the cell visited at step t + 1.
    next_cells[:, :-1] = torch.where(done[:, :-1], next_cells[:, :-1], cells[:, 1:])
    rewards = torch.randn(n_runs, T, generator=generator, dtype=torch.float64)
    values = table.gather(1, cells)
    next_values = torch.where(terminated, math.nan, table.gather(1, next_cells))
    features = torch.nn.functional.one_hot(cells, n_cells).to(torch.float64).reshape(n_runs, T, *table_shape)

    # Forward view: each visited cell moves towards its λ-return.
    targets = lambda_returns(rewards, next_values, terminated, done, gamma, lmbda)
    forward_update = alpha * ((targets - values).reshape(n_runs, T, *([1] * len(table_shape))) * features).sum(1)

    # Backward view: each TD error moves every cell in proportion to its trace.
    deltas = td_errors(rewards, values, next_values, terminated, gamma)
    trace = torch.zeros(n_runs, *table_shape, dtype=torch.float64)
    backward_update = torch.zeros_like(trace)
    for t in range(T):
        episode_starts = done[:, t - 1] if t > 0 else torch.ones(n_runs, dtype=torch.bool)
        trace = reset_traces(trace, episode_starts)
        trace = accumulating_trace(trace, features[:, t], gamma, lmbda)
        backward_update += alpha * deltas[:, t].reshape(n_runs, *([1] * len(table_shape))) * trace

    torch.testing.assert_close(backward_update, forward_update)


# ---------------------------------------------------------------------------------------------------
# Traces
# ---------------------------------------------------------------------------------------------------


def random_binary_features(shape, seed, p=0.3):
    generator = torch.Generator().manual_seed(seed)
    return (torch.rand(shape, generator=generator) < p).to(torch.float64)


def random_trace(shape, seed):
    return torch.rand(shape, generator=torch.Generator().manual_seed(seed), dtype=torch.float64) * 3


@pytest.mark.parametrize("lmbda", LAMBDAS)
@pytest.mark.parametrize("gamma", GAMMAS)
def test_accumulating_and_replacing_traces_match_loop(gamma, lmbda):
    shape = (3, 4, 5)
    trace, features = random_trace(shape, 1), random_binary_features(shape, 2)
    old_trace = trace.clone()
    elements = list(zip(trace.flatten().tolist(), features.flatten().tolist()))
    accumulating = [gamma * lmbda * e + x for e, x in elements]
    replacing = [1.0 if x == 1 else gamma * lmbda * e for e, x in elements]
    torch.testing.assert_close(
        accumulating_trace(trace, features, gamma, lmbda),
        torch.tensor(accumulating, dtype=torch.float64).reshape(shape),
    )
    torch.testing.assert_close(
        replacing_trace(trace, features, gamma, lmbda),
        torch.tensor(replacing, dtype=torch.float64).reshape(shape),
    )
    assert torch.equal(trace, old_trace), "trace functions must not modify their input"


@pytest.mark.parametrize("lmbda", LAMBDAS)
@pytest.mark.parametrize("gamma", GAMMAS)
def test_replacing_trace_clearing_other_actions_matches_loop(gamma, lmbda):
    n_runs, n_states, n_actions = 3, 6, 4
    generator = torch.Generator().manual_seed(5)
    trace = random_trace((n_runs, n_states, n_actions), 4)
    # One visited (state, action) per run, as in tabular SARSA(λ).
    states = torch.randint(n_states, (n_runs,), generator=generator)
    actions = torch.randint(n_actions, (n_runs,), generator=generator)
    features = torch.zeros(n_runs, n_states, n_actions, dtype=torch.float64)
    features[torch.arange(n_runs), states, actions] = 1.0

    expected = trace.clone()
    for run in range(n_runs):
        for s in range(n_states):
            for a in range(n_actions):
                if s == states[run]:
                    expected[run, s, a] = 1.0 if a == actions[run] else 0.0
                else:
                    expected[run, s, a] = gamma * lmbda * trace[run, s, a]
    torch.testing.assert_close(replacing_trace(trace, features, gamma, lmbda, clear_other_actions=True), expected)


@pytest.mark.parametrize("alpha", [0.0, 0.1, 0.5])
@pytest.mark.parametrize("lmbda", LAMBDAS)
@pytest.mark.parametrize("gamma", GAMMAS)
def test_dutch_trace_matches_loop(gamma, lmbda, alpha):
    # Features [n_runs, d] (feature_dims=1) and a Q table [n_runs, S, A] (feature_dims=2).
    for shape, feature_dims in (((3, 5), 1), ((3, 4, 2), 2)):
        trace = random_trace(shape, 6)
        features = torch.randn(shape, generator=torch.Generator().manual_seed(7), dtype=torch.float64)
        expected = []
        for e_run, x_run in zip(trace.reshape(3, -1).tolist(), features.reshape(3, -1).tolist()):
            dot = sum(e * x for e, x in zip(e_run, x_run))
            expected.append([gamma * lmbda * e + (1 - alpha * gamma * lmbda * dot) * x for e, x in zip(e_run, x_run)])
        torch.testing.assert_close(
            dutch_trace(trace, features, gamma, lmbda, alpha, feature_dims=feature_dims),
            torch.tensor(expected, dtype=torch.float64).reshape(shape),
        )


@pytest.mark.parametrize("lmbda", LAMBDAS)
@pytest.mark.parametrize("gamma", GAMMAS)
def test_dutch_trace_with_zero_step_size_is_the_accumulating_trace(gamma, lmbda):
    for shape, feature_dims in (((3, 5), 1), ((3, 4, 2), 2), ((2, 2, 6), 1)):
        trace, features = random_trace(shape, 8), random_trace(shape, 9)
        torch.testing.assert_close(
            dutch_trace(trace, features, gamma, lmbda, 0.0, feature_dims=feature_dims),
            accumulating_trace(trace, features, gamma, lmbda),
        )


def run_traces(trace_function, features, episode_starts):
    """Traces after each step of a [n_runs, T, *F] feature sequence, reset at episode starts."""
    trace = torch.zeros_like(features[:, 0])
    traces = []
    for t in range(features.shape[1]):
        trace = trace_function(reset_traces(trace, episode_starts[:, t]), features[:, t])
        traces.append(trace)
    return torch.stack(traces, dim=1)


@pytest.mark.parametrize("table_shape", [(12,), (4, 3)], ids=["V-table", "Q-table"])
@pytest.mark.parametrize("lmbda", LAMBDAS)
@pytest.mark.parametrize("gamma", GAMMAS)
def test_replacing_equals_accumulating_when_no_cell_is_revisited_in_an_episode(gamma, lmbda, table_shape):
    n_runs, episode_length, n_episodes = 3, 6, 3
    n_cells = math.prod(table_shape)
    generator = torch.Generator().manual_seed(seed_of("no-revisit", table_shape))
    # Each episode visits distinct cells; later episodes may revisit cells of earlier ones.
    cells = torch.cat(
        [
            torch.stack([torch.randperm(n_cells, generator=generator)[:episode_length] for _ in range(n_runs)])
            for _ in range(n_episodes)
        ],
        dim=1,
    )
    features = torch.nn.functional.one_hot(cells, n_cells).to(torch.float64).reshape(n_runs, -1, *table_shape)
    episode_starts = (torch.arange(cells.shape[1]) % episode_length == 0).expand(n_runs, -1)

    accumulating = run_traces(lambda e, x: accumulating_trace(e, x, gamma, lmbda), features, episode_starts)
    replacing = run_traces(lambda e, x: replacing_trace(e, x, gamma, lmbda), features, episode_starts)
    torch.testing.assert_close(replacing, accumulating)

    if len(table_shape) == 2 and gamma * lmbda > 0:
        # Sanity: without the resets, revisits across episodes make the two traces differ.
        no_resets = torch.zeros_like(episode_starts)
        assert not torch.allclose(
            run_traces(lambda e, x: replacing_trace(e, x, gamma, lmbda), features, no_resets),
            run_traces(lambda e, x: accumulating_trace(e, x, gamma, lmbda), features, no_resets),
        )


@pytest.mark.parametrize("lmbda", LAMBDAS)
@pytest.mark.parametrize("gamma", GAMMAS)
def test_replacing_with_cleared_actions_equals_accumulating_when_no_state_is_revisited(gamma, lmbda):
    n_runs, n_states, n_actions, n_episodes = 3, 5, 3, 3
    generator = torch.Generator().manual_seed(seed_of("no-state-revisit"))
    # Each episode visits every state once, in a random order.
    states = torch.cat(
        [
            torch.stack([torch.randperm(n_states, generator=generator) for _ in range(n_runs)])
            for _ in range(n_episodes)
        ],
        dim=1,
    )
    actions = torch.randint(n_actions, states.shape, generator=generator)
    features = torch.nn.functional.one_hot(states * n_actions + actions, n_states * n_actions)
    features = features.to(torch.float64).reshape(n_runs, -1, n_states, n_actions)
    episode_starts = (torch.arange(states.shape[1]) % n_states == 0).expand(n_runs, -1)
    def replacing(e, x):
        return replacing_trace(e, x, gamma, lmbda, clear_other_actions=True)

    torch.testing.assert_close(
        run_traces(replacing, features, episode_starts),
        run_traces(lambda e, x: accumulating_trace(e, x, gamma, lmbda), features, episode_starts),
    )


def test_reset_traces_zeroes_exactly_the_runs_that_start():
    trace = random_trace((2, 3, 4, 5), 10)
    mask = torch.tensor([[True, False, False], [False, True, True]])
    reset = reset_traces(trace, mask)
    for i in range(2):
        for j in range(3):
            expected = torch.zeros(4, 5, dtype=torch.float64) if mask[i, j] else trace[i, j]
            torch.testing.assert_close(reset[i, j], expected)
    torch.testing.assert_close(reset_traces(trace, torch.tensor([False, True])), torch.stack([trace[0], 0 * trace[1]]))


# ---------------------------------------------------------------------------------------------------
# Episode boundaries
# ---------------------------------------------------------------------------------------------------


def test_rewards_and_values_of_the_next_episode_never_leak():
    T, huge = 10, 1e9
    done = torch.zeros(2, T, dtype=torch.bool)
    terminated = torch.zeros(2, T, dtype=torch.bool)
    done[:, 3] = terminated[:, 3] = True  # episode 1: steps 0-3, terminated
    done[:, 6] = True  # episode 2: steps 4-6, truncated; episode 3: steps 7-9, cut
    rewards = torch.ones(2, T, dtype=torch.float64)
    next_values = torch.where(terminated, math.nan, torch.ones(2, T, dtype=torch.float64))
    for first_step_of_next_episode in (4, 7):
        rewards[:, first_step_of_next_episode] = huge
        next_values[:, first_step_of_next_episode] = huge
    args = (rewards, next_values, terminated, done, 1.0)
    all_returns = {
        "monte carlo": discounted_returns(rewards, done, 1.0),
        "bootstrapped monte carlo": discounted_returns(rewards, done, 1.0, next_values, terminated),
        "n-step": n_step_returns(*args, 20),
        "lambda=0.8": lambda_returns(*args, 0.8),
        "lambda=1": lambda_returns(*args, 1.0),
    }
    for name, returns in all_returns.items():
        before_the_huge_steps = returns[:, [0, 1, 2, 3, 5, 6, 8, 9]]
        assert torch.isfinite(returns).all(), name
        assert (before_the_huge_steps.abs() < 100).all(), f"{name} leaks across a done: {returns}"
    torch.testing.assert_close(all_returns["monte carlo"][0, :4], torch.tensor([4.0, 3, 2, 1], dtype=torch.float64))


# ---------------------------------------------------------------------------------------------------
# TorchRL agrees where it overlaps, dtypes
# ---------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("lmbda", LAMBDAS)
@pytest.mark.parametrize("gamma", GAMMAS)
def test_agrees_with_torchrl_value_estimators(gamma, lmbda):
    data = random_trajectory((3,), 30, seed_of("torchrl", gamma, lmbda))
    # TorchRL multiplies by (1 - terminated), so NaN would leak there; give it finite values.
    next_values = data.next_values.nan_to_num(0.0)
    rewards, terminated, done = data.rewards, data.terminated, data.done

    def torchrl(x):  # TorchRL wants [*B, T, 1], time at -2
        return x.unsqueeze(-1)

    torch.testing.assert_close(
        lambda_returns(rewards, next_values, terminated, done, gamma, lmbda),
        td_lambda_return_estimate(
            gamma, lmbda, torchrl(next_values), torchrl(rewards), torchrl(done), torchrl(terminated)
        ).squeeze(-1),
    )
    torch.testing.assert_close(
        discounted_returns(rewards, done, gamma, next_values, terminated),
        td1_return_estimate(
            gamma, torchrl(next_values), torchrl(rewards), torchrl(done), torchrl(terminated)
        ).squeeze(-1),
    )
    torch.testing.assert_close(
        td_targets(rewards, next_values, terminated, gamma),
        td0_return_estimate(gamma, torchrl(next_values), torchrl(rewards), torchrl(terminated)).squeeze(-1),
    )


@pytest.mark.parametrize("dtype", [torch.float32, torch.float16, torch.bfloat16])
def test_float_dtypes_are_kept(dtype):
    data = random_trajectory((3,), 7, seed=12)
    flags = (data.terminated, data.done)

    def compute(rewards, values, next_values, next_q_values):
        return {
            "td_errors": td_errors(rewards, values, next_values, data.terminated, 0.9),
            "q_learning_targets": q_learning_targets(rewards, next_q_values, data.terminated, 0.9),
            "n_step_returns": n_step_returns(rewards, next_values, *flags, 0.9, 3),
            "lambda_returns": lambda_returns(rewards, next_values, *flags, 0.9, 0.8),
            "discounted_returns": discounted_returns(rewards, data.done, 0.9),
            "accumulating_trace": accumulating_trace(values, data.done, 0.9, 0.8),
        }

    reference = compute(data.rewards, data.values, data.next_values, data.next_q_values)
    low = compute(*(x.to(dtype) for x in (data.rewards, data.values, data.next_values, data.next_q_values)))
    for name, result in low.items():
        assert result.dtype == dtype, name
        torch.testing.assert_close(result.to(torch.float64), reference[name], atol=0.1, rtol=0.05, msg=name)


# ---------------------------------------------------------------------------------------------------
# Errors name the argument
# ---------------------------------------------------------------------------------------------------

_DATA = random_trajectory((3,), 7, seed=13)
_R, _V, _NV, _TERM, _DONE = _DATA.rewards, _DATA.values, _DATA.next_values, _DATA.terminated, _DATA.done
_Q, _P = _DATA.next_q_values, _DATA.next_probabilities
_TRACE = torch.zeros(3, 4)
_X = torch.zeros(3, 4)
_X[:, 1] = 1.0

BAD_CALLS = {
    "gamma 1.5 (discounted)": ("gamma", lambda: discounted_returns(_R, _DONE, 1.5)),
    "gamma 1.5 (n-step)": ("gamma", lambda: n_step_returns(_R, _NV, _TERM, _DONE, 1.5, 2)),
    "gamma -0.1 (lambda)": ("gamma", lambda: lambda_returns(_R, _NV, _TERM, _DONE, -0.1, 0.5)),
    "gamma 1.5 (td target)": ("gamma", lambda: td_targets(_R, _NV, _TERM, 1.5)),
    "gamma nan (q-learning)": ("gamma", lambda: q_learning_targets(_R, _Q, _TERM, math.nan)),
    "gamma 1.5 (trace)": ("gamma", lambda: accumulating_trace(_TRACE, _X, 1.5, 0.5)),
    "lmbda -0.1": ("lmbda", lambda: lambda_returns(_R, _NV, _TERM, _DONE, 0.9, -0.1)),
    "lmbda 1.2 in a tensor": ("lmbda", lambda: lambda_returns(_R, _NV, _TERM, _DONE, 0.9, torch.full_like(_R, 1.2))),
    "lmbda tensor of the wrong shape": ("lmbda", lambda: lambda_returns(_R, _NV, _TERM, _DONE, 0.9, torch.zeros(3))),
    "lmbda -0.1 (replacing trace)": ("lmbda", lambda: replacing_trace(_TRACE, _X, 0.9, -0.1)),
    "lmbda 2 (dutch trace)": ("lmbda", lambda: dutch_trace(_TRACE, _X, 0.9, 2.0, 0.1, feature_dims=1)),
    "n = 0": (r"\bn\b", lambda: n_step_returns(_R, _NV, _TERM, _DONE, 0.9, 0)),
    "n = 2.5": (r"\bn\b", lambda: n_step_returns(_R, _NV, _TERM, _DONE, 0.9, 2.5)),
    "next_values too short": ("next_values", lambda: lambda_returns(_R, _NV[:, :-1], _TERM, _DONE, 0.9, 0.5)),
    "done with TorchRL's trailing dim": ("done", lambda: n_step_returns(_R, _NV, _TERM, _DONE[..., None], 0.9, 2)),
    "terminated of another batch": ("terminated", lambda: td_targets(_R, _NV, _TERM[:2], 0.9)),
    "values mismatched": ("values", lambda: td_errors(_R, _V[:2], _NV, _TERM, 0.9)),
    "next_action_values mismatched": ("next_action_values", lambda: sarsa_targets(_R, _NV.T, _TERM, 0.9)),
    "next_q_values without actions": ("next_q_values", lambda: q_learning_targets(_R, _NV, _TERM, 0.9)),
    "next_values without terminated": ("terminated", lambda: discounted_returns(_R, _DONE, 0.9, _NV)),
    "negative probabilities": (
        "next_probabilities",
        lambda: expected_sarsa_targets(_R, _Q, _P - 0.5 * _P.amax(-1, keepdim=True), _TERM, 0.9),
    ),
    "probabilities summing to 0.9": (
        "next_probabilities",
        lambda: expected_sarsa_targets(_R, _Q, 0.9 * _P, _TERM, 0.9),
    ),
    "probabilities of another shape": (
        "next_probabilities",
        lambda: expected_sarsa_targets(_R, _Q, _P[..., :2], _TERM, 0.9),
    ),
    "expected_values bad probabilities": ("probabilities", lambda: expected_values(_Q, 2 * _P)),
    "features of another shape": ("features", lambda: accumulating_trace(_TRACE, _X[:2], 0.9, 0.5)),
    "non-binary features for a replacing trace": ("features", lambda: replacing_trace(_TRACE, 0.5 * _X, 0.9, 0.5)),
    "alpha -1": ("alpha", lambda: dutch_trace(_TRACE, _X, 0.9, 0.5, -1.0, feature_dims=1)),
    "feature_dims 0": ("feature_dims", lambda: dutch_trace(_TRACE, _X, 0.9, 0.5, 0.1, feature_dims=0)),
    "feature_dims 3 for a 2-d trace": ("feature_dims", lambda: dutch_trace(_TRACE, _X, 0.9, 0.5, 0.1, feature_dims=3)),
    "episode_start_mask of another shape": (
        "episode_start_mask",
        lambda: reset_traces(_TRACE, torch.ones(4, dtype=torch.bool)),
    ),
}


@pytest.mark.parametrize("parameter, call", BAD_CALLS.values(), ids=BAD_CALLS.keys())
def test_bad_input_raises_value_error_naming_the_parameter(parameter, call):
    with pytest.raises(ValueError, match=parameter):
        call()
