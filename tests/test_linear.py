"""Linear heads over features: contract tests, and one-hot features reproduce the tabular agents exactly."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictSequential

from components.envs import make_env
from components.functional import epsilon_greedy_probabilities
from components.modules import EpsilonGreedyActor, LinearQ, LinearV, QTable
from components.objectives import TDControlLoss
from components.runtime.online import run_online_control

N_RUNS, F, A = 3, 5, 4


def test_dense_linear_q_is_features_times_weights_per_run():
    head = LinearQ(F, A, batch_shape=[N_RUNS])
    with torch.no_grad():
        head.weight.copy_(torch.randn(N_RUNS, F, A, generator=torch.Generator().manual_seed(0)))
    features = torch.randn(N_RUNS, 7, F, generator=torch.Generator().manual_seed(1))  # a trajectory [runs, T, F]
    q = head(TensorDict(features=features, batch_size=[N_RUNS]))["action_value"]
    assert q.shape == (N_RUNS, 7, A)
    for run in range(N_RUNS):
        for t in range(7):
            expected = [sum(features[run, t, i].item() * head.weight[run, i, a].item() for i in range(F)) for a in range(A)]
            assert q[run, t].tolist() == pytest.approx(expected, abs=1e-5)


def test_sparse_linear_q_sums_the_rows_of_the_active_features_and_only_they_get_gradients():
    head = LinearQ(F, A, batch_shape=[N_RUNS], sparse=True, init=0.5)
    active = torch.tensor([[0, 2], [1, 1], [4, 3]])  # two active binary features per run (tile indices)
    q = head(TensorDict(features=active, batch_size=[N_RUNS]))["action_value"]
    assert torch.allclose(q, torch.full((N_RUNS, A), 1.0))  # k · init
    q[:, 1].sum().backward()
    gradient = head.weight.grad
    for run in range(N_RUNS):
        for i in range(F):
            expected = float((active[run] == i).sum())  # a feature active twice counts twice
            assert gradient[run, i].tolist() == [0.0, expected, 0.0, 0.0]


def test_linear_v_writes_state_value_with_a_trailing_dim():
    head = LinearV(F, batch_shape=[N_RUNS], init=1.0)
    out = head(TensorDict(features=torch.ones(N_RUNS, F), batch_size=[N_RUNS]))["state_value"]
    assert out.shape == (N_RUNS, 1) and torch.allclose(out, torch.full((N_RUNS, 1), float(F)))


def test_bad_inputs_are_named():
    head = LinearQ(F, A, batch_shape=[N_RUNS])
    with pytest.raises(ValueError, match="batch_shape"):
        head(TensorDict(features=torch.ones(2, F), batch_size=[2]))
    with pytest.raises(ValueError, match="sparse=True"):
        head(TensorDict(features=torch.ones(N_RUNS, F, dtype=torch.long), batch_size=[N_RUNS]))
    with pytest.raises(ValueError, match="5 features"):
        head(TensorDict(features=torch.ones(N_RUNS, F + 1), batch_size=[N_RUNS]))
    sparse = LinearQ(F, A, batch_shape=[N_RUNS], sparse=True)
    with pytest.raises(IndexError, match=r"\[0, 4\]"):
        sparse(TensorDict(features=torch.full((N_RUNS, 1), F), batch_size=[N_RUNS]))
    with pytest.raises(ValueError, match="n_features"):
        LinearQ(0, A)
    with pytest.raises(ValueError, match="init"):
        LinearQ(F, A, init=torch.zeros(2, 2, 2))


def one_hot_linear_q(n_states, n_actions, runs, sparse):
    """A linear head over one-hot features of the integer state: a table in disguise (S&B §9.3)."""
    if sparse:
        features = TensorDictModule(lambda s: s.unsqueeze(-1), in_keys=["observation"], out_keys=["features"])
    else:
        features = TensorDictModule(lambda s: torch.nn.functional.one_hot(s, n_states).float(),
                                    in_keys=["observation"], out_keys=["features"])
    head = LinearQ(n_states, n_actions, batch_shape=[runs], sparse=sparse)
    return TensorDictSequential(features, head), head


@pytest.mark.parametrize("target", ["sarsa", "expected_sarsa", "q_learning"])
@pytest.mark.parametrize("sparse", [False, True])
def test_linear_td_control_on_one_hot_features_gives_exactly_the_tabular_numbers(target, sparse):
    runs, episodes, alpha = 3, 30, 0.5

    def learn(make_value_network):
        env = make_env("gridworld-4x3", batch_size=[runs], seed=7)
        network, weights = make_value_network(env)
        actor = EpsilonGreedyActor(env.n_actions, 0.1, [runs], generator=torch.Generator().manual_seed(7),
                                   probs_key="action_probs")
        loss = TDControlLoss(network, target=target, gamma=1.0,
                             target_policy=lambda q: epsilon_greedy_probabilities(q, 0.1))
        optimizer = torch.optim.SGD(network.parameters(), lr=alpha)
        stats = run_online_control(env, network, actor, loss, optimizer, episodes=episodes)
        return stats, weights()

    def table(env):
        q = QTable(env.n_states, env.n_actions, batch_shape=[runs])
        return q, lambda: q.table.detach()

    def linear(env):
        network, head = one_hot_linear_q(env.n_states, env.n_actions, runs, sparse)
        return network, lambda: head.weight.detach()

    table_stats, table_q = learn(table)
    linear_stats, linear_q = learn(linear)
    assert torch.equal(table_stats.lengths, linear_stats.lengths)
    assert torch.equal(table_q, linear_q)
    assert table_q.abs().sum() > 0  # something was learned


@pytest.mark.parametrize("kind", ["accumulating", "replacing"])
@pytest.mark.parametrize("target", ["sarsa", "q_learning"])
def test_linear_sarsa_lambda_and_watkins_on_one_hot_features_give_exactly_the_tabular_numbers(kind, target):
    from components.objectives import EligibilityTraceUpdater, control_trace_step

    runs, episodes = 3, 20

    def learn(network, weights):
        env = make_env("gridworld-4x3", batch_size=[runs], seed=3)
        actor = EpsilonGreedyActor(env.n_actions, 0.1, [runs], generator=torch.Generator().manual_seed(3))
        loss = TDControlLoss(network, target=target, gamma=1.0)
        traces = EligibilityTraceUpdater(network, gamma=1.0, lmbda=0.9, kind=kind, alpha=0.2)
        stats = run_online_control(env, network, actor, loss, None, episodes=episodes, choose_next_first=True,
                                   after_update=lambda batch, output: control_trace_step(
                                       traces, network, batch, output, watkins=target == "q_learning"))
        return stats, weights.detach().clone()

    n_states, n_actions = make_env("gridworld-4x3").n_states, make_env("gridworld-4x3").n_actions
    table = QTable(n_states, n_actions, batch_shape=[runs])
    network, head = one_hot_linear_q(n_states, n_actions, runs, sparse=True)
    table_stats, table_q = learn(table, table.table)
    linear_stats, linear_q = learn(network, head.weight)
    assert torch.equal(table_stats.lengths, linear_stats.lengths)
    assert torch.equal(table_q, linear_q) and table_q.abs().sum() > 0
