"""RunMLP: one MLP per independent run, evaluated and trained as one batch."""

from __future__ import annotations

import copy

import pytest
import torch
from tensordict import TensorDict

from components.modules import RunMLP, mlp_categorical_policy, policy_head

RUNS, IN, OUT = 3, 4, 2


def test_shapes_while_acting_and_on_trajectories():
    net = RunMLP(IN, OUT, RUNS, (16, 16))
    assert net(TensorDict(observation=torch.randn(RUNS, IN), batch_size=[RUNS]))["logits"].shape == (RUNS, OUT)
    assert net.values(torch.randn(RUNS, 7, IN)).shape == (RUNS, 7, OUT)
    value = RunMLP(IN, 1, RUNS, (16,), out_key="state_value", squeeze=True)
    assert value.values(torch.randn(RUNS, 7, IN)).shape == (RUNS, 7)


def test_run_i_reads_only_its_own_input_and_weights():
    torch.manual_seed(0)
    net = RunMLP(IN, OUT, RUNS, (16, 16))
    x = torch.randn(RUNS, 5, IN)
    before = net.values(x).detach()
    moved = x.clone()
    moved[1] += 1.0
    changed = (net.values(moved).detach() - before).abs().sum((1, 2))
    assert changed[1] > 0 and changed[0] == 0 and changed[2] == 0
    net.zero_grad()
    net.values(x)[0].sum().backward()
    for parameter in net.parameters():  # every parameter is stacked over runs: only run 0's slice has a gradient
        assert parameter.grad[0].abs().sum() > 0 and parameter.grad[1:].abs().sum() == 0


def test_runs_differ_at_initialisation():
    net = RunMLP(IN, OUT, RUNS, (16,))
    out = net.values(torch.ones(RUNS, IN)).detach()
    assert not torch.allclose(out[0], out[1])


def test_a_batched_adam_training_is_the_separate_trainings():
    """Adam is element-wise: a loss summed over runs trains each run as if it were alone."""
    torch.manual_seed(1)
    net = RunMLP(IN, 1, RUNS, (8, 8), squeeze=True)
    alone = [copy.deepcopy(net) for _ in range(RUNS)]
    x, y = torch.randn(RUNS, 10, IN), torch.randn(RUNS, 10)
    optimizer = torch.optim.Adam(net.parameters(), lr=0.01)
    optimizers = [torch.optim.Adam(m.parameters(), lr=0.01) for m in alone]
    for _ in range(20):
        optimizer.zero_grad()
        ((net.values(x) - y) ** 2).mean(-1).sum().backward()
        optimizer.step()
        for i, (m, opt) in enumerate(zip(alone, optimizers)):
            opt.zero_grad()
            ((m.values(x)[i] - y[i]) ** 2).mean().backward()  # only run i's loss: the others' weights idle
            opt.step()
    for i, m in enumerate(alone):
        for batched, separate in zip(net.parameters(), m.parameters()):
            torch.testing.assert_close(batched[i], separate[i], rtol=1e-5, atol=1e-6)


def test_a_categorical_policy_per_run():
    actor = mlp_categorical_policy(IN, OUT, (16, 16), runs=RUNS)
    out = actor(TensorDict(observation=torch.randn(RUNS, IN), batch_size=[RUNS]))
    assert out["action"].shape == (RUNS,) and out["action_log_prob"].shape == (RUNS,)
    assert isinstance(policy_head(actor), RunMLP)


def test_bad_inputs_are_named():
    net = RunMLP(IN, OUT, RUNS)
    with pytest.raises(ValueError, match="observation"):
        net.values(torch.randn(RUNS + 1, IN))
    with pytest.raises(ValueError, match="observation"):
        net.values(torch.randn(RUNS, IN + 1))
    with pytest.raises(ValueError, match="hidden"):
        RunMLP(IN, OUT, RUNS, (16, 8))
    with pytest.raises(ValueError, match="activation"):
        RunMLP(IN, OUT, RUNS, activation="sigmoid")
    with pytest.raises(ValueError, match="n_runs"):
        RunMLP(IN, OUT, 0)
