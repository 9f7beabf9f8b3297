"""SparseTraceUpdater: the dense updater's numbers, at the cost of the active features only."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from components.envs import make_env
from components.modules import EpsilonGreedyActor, LinearQ, QTable
from components.objectives import ActionValueLoss, EligibilityTraceUpdater, SparseTraceUpdater, control_trace_step
from components.loops.online import run_online_control

RUNS, F, A, K = 3, 40, 3, 4


def drive_both(trace, steps=60, capacity=None, gamma=0.95, lmbda=0.9, alpha=0.1, seed=0):
    """The same random visits, TD errors, resets and cuts through a dense and a sparse updater."""
    generator = torch.Generator().manual_seed(seed)
    dense_head = LinearQ(F, A, batch_shape=[RUNS], sparse=True)
    sparse_head = LinearQ(F, A, batch_shape=[RUNS], sparse=True)
    dense = EligibilityTraceUpdater(dense_head, gamma=gamma, lmbda=lmbda, trace=trace, alpha=alpha)
    sparse = SparseTraceUpdater(sparse_head, gamma=gamma, lmbda=lmbda, trace=trace, alpha=alpha, capacity=capacity)
    for t in range(steps):
        # Distinct tiles per step, as one tile per tiling without collisions.
        rows = torch.stack([torch.randperm(F, generator=generator)[:K] for _ in range(RUNS)])
        action = torch.randint(A, (RUNS,), generator=generator)
        delta = torch.randn(RUNS, generator=generator)
        q = dense_head(TensorDict(features=rows, batch_size=[RUNS]))["action_value"]
        dense.step(q.gather(-1, action.unsqueeze(-1)).squeeze(-1), delta)
        sparse.step_rows(rows, action, delta)
        if t % 17 == 16:  # episodes end in some runs
            done = torch.rand(RUNS, generator=generator) < 0.5
            dense.reset(done)
            sparse.reset(done)
        if t % 11 == 5:
            cut = torch.rand(RUNS, generator=generator) < 0.5
            dense.cut(cut)
            sparse.cut(cut)
    return dense, dense_head, sparse, sparse_head


@pytest.mark.parametrize("trace", ["accumulating", "replacing"])
def test_with_room_for_every_trace_the_weights_and_traces_equal_the_dense_updaters(trace):
    dense, dense_head, sparse, sparse_head = drive_both(trace, capacity=F * A)
    assert torch.allclose(sparse.dense_traces(), dense.traces["weight"], atol=1e-6)
    assert torch.allclose(sparse_head.weight, dense_head.weight, atol=1e-5)
    assert dense_head.weight.abs().sum() > 1.0  # the updates did something


def test_the_default_capacity_keeps_every_trace_above_the_tolerance():
    dense, dense_head, sparse, sparse_head = drive_both("replacing", lmbda=0.5, gamma=0.9)
    # γλ = 0.45: a trace below 1e-4 is 12 steps old; 4 rows per step -> 4 · 13 entries kept.
    assert sparse.index.shape == (RUNS, K * 13)
    kept = sparse.dense_traces()
    big = dense.traces["weight"] >= 1e-4
    assert torch.allclose(kept[big], dense.traces["weight"][big])
    assert torch.allclose(sparse_head.weight, dense_head.weight, atol=1e-4)


def test_a_small_capacity_keeps_the_largest_traces():
    dense, _, sparse, _ = drive_both("accumulating", capacity=10, lmbda=1.0, gamma=1.0, steps=5)
    kept = sparse.dense_traces()
    assert (kept > 0).sum(dim=(1, 2)).le(10).all()
    # The most recent visits (trace 1 each, at least 4) are among the kept ones.
    assert (kept >= 1).sum(dim=(1, 2)).ge(K).all()


def test_per_run_step_sizes_and_decays_follow_the_dense_updater():
    alpha = torch.tensor([0.1, 0.2, 0.3])
    lmbda = torch.tensor([0.0, 0.5, 0.9])
    dense, dense_head, sparse, sparse_head = drive_both("replacing", capacity=F * A, alpha=alpha, lmbda=lmbda)
    assert torch.allclose(sparse_head.weight, dense_head.weight, atol=1e-5)


def test_learning_false_adds_no_trace():
    head = LinearQ(F, A, batch_shape=[RUNS], sparse=True)
    sparse = SparseTraceUpdater(head, gamma=1.0, lmbda=0.9, alpha=1.0)
    rows = torch.tensor([[0, 1], [2, 3], [4, 5]])
    sparse.step_rows(rows, torch.tensor([0, 1, 2]), torch.ones(RUNS), learning=torch.tensor([True, False, True]))
    assert head.weight[1].abs().sum() == 0
    assert head.weight[0, 0, 0] == 1.0 and head.weight[0, 1, 0] == 1.0 and head.weight[2, 5, 2] == 1.0


def test_sparse_traces_give_the_tabular_sarsa_lambda_numbers_on_a_q_table():
    runs, episodes = 3, 20

    def learn(make_traces):
        env = make_env("gridworld-4x3", batch_size=[runs], seed=3)
        table = QTable(env.n_states, env.n_actions, batch_shape=[runs])
        actor = EpsilonGreedyActor(env.n_actions, 0.1, [runs], generator=torch.Generator().manual_seed(3))
        loss = ActionValueLoss(table, bootstrap="sarsa", gamma=1.0)
        traces = make_traces(table)
        stats = run_online_control(env, table, actor, loss, None, episodes=episodes, choose_next_first=True,
                                   after_update=lambda batch, output: control_trace_step(traces, table, batch, output))
        return stats, table.table.detach().clone()

    dense_stats, dense_q = learn(lambda q: EligibilityTraceUpdater(q, gamma=1.0, lmbda=0.9, trace="replacing", alpha=0.2))
    sparse_stats, sparse_q = learn(lambda q: SparseTraceUpdater(q, gamma=1.0, lmbda=0.9, trace="replacing", alpha=0.2,
                                                                rows_key="observation"))
    assert torch.equal(dense_stats.lengths, sparse_stats.lengths)
    assert torch.allclose(dense_q, sparse_q, atol=1e-6) and dense_q.abs().sum() > 0


def test_tile_coded_sarsa_lambda_recipe_gives_the_same_numbers_with_sparse_and_dense_traces():
    from recipes.sarsa_lambda import Config, build, train

    results = {}
    for storage in ("sparse", "dense"):
        config = Config(task="mountain-car", episodes=2, runs=2, trace_storage=storage)
        agent = build(config, 0.9)
        stats = train(config, agent)
        results[storage] = (stats.lengths[:, :2].clone(), agent.head.weight.detach().clone())
    assert torch.equal(results["sparse"][0], results["dense"][0])
    assert torch.allclose(results["sparse"][1], results["dense"][1], atol=1e-5)


def test_bad_arguments_are_named():
    head = LinearQ(F, A, batch_shape=[RUNS], sparse=True)
    with pytest.raises(ValueError, match="dutch"):
        SparseTraceUpdater(head, gamma=1.0, lmbda=0.9, trace="dutch")
    with pytest.raises(ValueError, match="capacity"):
        SparseTraceUpdater(head, gamma=1.0, lmbda=0.9, capacity=0)
    with pytest.raises(ValueError, match="tolerance"):
        SparseTraceUpdater(head, gamma=1.0, lmbda=0.9, tolerance=2.0)
    with pytest.raises(ValueError, match=r"\[n_runs, F, A\]"):
        SparseTraceUpdater(torch.zeros(RUNS, F, requires_grad=True), gamma=1.0, lmbda=0.9)
    sparse = SparseTraceUpdater(head, gamma=1.0, lmbda=0.9)
    with pytest.raises(IndexError, match="rows"):
        sparse.step_rows(torch.full((RUNS, 2), F), torch.zeros(RUNS, dtype=torch.long), torch.zeros(RUNS))
    with pytest.raises(ValueError, match="action"):
        sparse.step_rows(torch.zeros(RUNS, 2, dtype=torch.long), torch.zeros(RUNS + 1, dtype=torch.long), torch.zeros(RUNS))
    with pytest.raises(TypeError, match="step_rows"):
        sparse.step(torch.zeros(RUNS, requires_grad=True), torch.zeros(RUNS))
    with pytest.raises(ValueError, match="td_error"):
        sparse.step_rows(torch.zeros(RUNS, 2, dtype=torch.long), torch.zeros(RUNS, dtype=torch.long),
                         torch.full((RUNS,), float("nan")))


def test_state_dict_round_trip_continues_identically():
    _, _, sparse, head = drive_both("replacing", steps=10)
    copy = SparseTraceUpdater(head, gamma=0.95, lmbda=0.9, alpha=0.1)
    copy.load_state_dict(sparse.state_dict())
    assert torch.equal(copy.dense_traces(), sparse.dense_traces())


@pytest.mark.parametrize("storage", ["dense", "sparse"])
def test_a_tile_read_twice_in_one_step_gets_a_replacing_trace_of_one(storage):
    """Hashed tile coding can map two tilings onto one feature; a replacing trace treats it as active."""
    head = LinearQ(10, 2, batch_shape=[1], sparse=True)
    rows = torch.tensor([[3, 3, 5]])
    if storage == "dense":
        updater = EligibilityTraceUpdater(head, gamma=1.0, lmbda=0.9, trace="replacing", alpha=0.1)
        q = head(TensorDict(features=rows, batch_size=[1]))["action_value"]
        updater.step(q[:, 0], torch.ones(1))
        traces = updater.traces["weight"]
    else:
        updater = SparseTraceUpdater(head, gamma=1.0, lmbda=0.9, trace="replacing", alpha=0.1)
        updater.step_rows(rows, torch.tensor([0]), torch.ones(1))
        traces = updater.dense_traces()
    assert traces[0, 3, 0] == 1.0 and traces[0, 5, 0] == 1.0 and traces.sum() == 2.0
    assert torch.allclose(head.weight[0, 3, 0], torch.tensor(0.1))
