"""evaluate_policy: greedy returns of a batched env, every copy playing whole episodes."""

from __future__ import annotations

import pytest
import torch
from tensordict.nn import TensorDictModule, TensorDictSequential

from components.envs import make_env
from components.modules import EpsilonGreedyActor, QTable
from components.planning import value_iteration
from components.loops.evaluation import evaluate_policy


def optimal_policy(env, runs: int, epsilon: float):
    """An ε-greedy actor over Q* (from value iteration) for each of ``runs`` copies; also returns V*."""
    result = value_iteration(env.model, tol=1e-10)
    table = QTable(env.n_states, env.n_actions, batch_shape=[runs])
    with torch.no_grad():
        table.table.copy_(result.q_values.float().expand(runs, *result.q_values.shape))
    return TensorDictSequential(table, EpsilonGreedyActor(env.n_actions, epsilon, [runs])), result.values


def test_greedy_policy_of_the_optimal_q_earns_the_optimal_value_on_a_deterministic_grid():
    env = make_env("cliff-walking", batch_size=[3], seed=0)
    policy, _ = optimal_policy(env, 3, epsilon=1.0)  # ε = 1 in training; evaluation is greedy anyway
    returns = evaluate_policy(env, policy, episodes=2)
    assert returns.shape == (3, 2)
    assert torch.allclose(returns, torch.full((3, 2), -13.0, dtype=torch.float64))  # the cliff's optimal path


def test_copies_that_finish_early_wait_for_the_others():
    # The 4x3 grid is stochastic: copies reach a terminal after different numbers of steps. Each return
    # must be one whole episode: a terminal reward (+1 or -1) plus -0.04 per earlier step, nothing more.
    env = make_env("gridworld-4x3", batch_size=[16], seed=1)
    returns = evaluate_policy(env, optimal_policy(env, 16, epsilon=0.5)[0], episodes=2)
    living_steps = torch.minimum((1 - returns) / 0.04, (-1 - returns).abs() / 0.04)
    assert torch.allclose(living_steps, living_steps.round(), atol=1e-3)
    assert len(set(living_steps.round().flatten().tolist())) > 1  # the copies did finish at different times


def test_mean_greedy_return_is_the_optimal_value_of_the_start_state():
    """Rewards after a copy's episode ended, or a lost episode, would bias the mean away from V*(start)."""
    runs, episodes = 200, 5
    env = make_env("gridworld-4x3", batch_size=[runs], seed=2)
    policy, values = optimal_policy(env, runs, epsilon=0.0)
    returns = evaluate_policy(env, policy, episodes=episodes)
    start = int(env.model.initial.argmax())
    standard_error = returns.std() / (runs * episodes) ** 0.5
    assert abs(returns.mean() - values[start]) < 4 * standard_error


def test_a_policy_that_never_finishes_is_cut_at_max_steps():
    env = make_env("mountain-car", batch_size=[2])
    coast = TensorDictModule(lambda obs: torch.ones(obs.shape[:-1], dtype=torch.long), in_keys=["observation"],
                             out_keys=["action"])
    returns = evaluate_policy(env, coast, max_steps=50)
    assert torch.equal(returns, torch.full((2, 1), -50.0, dtype=torch.float64))


def test_bad_arguments_are_named():
    env = make_env("mountain-car", batch_size=[2])
    with pytest.raises(ValueError, match="episodes"):
        evaluate_policy(env, None, episodes=0)
    with pytest.raises(ValueError, match="max_steps"):
        evaluate_policy(env, None, max_steps=0)
    with pytest.raises(ValueError, match="batch_size"):
        evaluate_policy(make_env("mountain-car"), None)
