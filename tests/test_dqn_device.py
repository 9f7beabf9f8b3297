"""dqn's --device: the learner on the device, a CPU copy of the policy acting, what moves between them and when.

The machine has no GPU, so the device is the CPU here; the split into a learner and an acting copy, which a
GPU run takes, is forced on the CPU by making ``acting_copy`` always copy: the run must then be the very run
of the shared network (a stale copy, or one refreshed at the wrong time, acts differently)."""

from __future__ import annotations


import pytest
import torch

from components.data import sample_batch
from components.io import parse_config
from recipes import dqn
from fakes import force_acting_copy

TINY = ["--task", "cartpole-balance", "--action-repeat", "4", "--hidden", "16", "--batch-size", "32",
        "--buffer-size", "5000", "--learning-starts", "100", "--updates-per-step", "0.25", "--eval-every", "1000",
        "--eval-episodes", "1", "--no-progress"]


def _run(tmp_path, name, *flags):
    return dqn.main([*TINY, "--out", str(tmp_path / name), *flags])


def _filled_buffer(config, make_env, policy, loss, steps: int = 400):
    """The recipe's replay memory holding ``steps`` collected steps (with the collector's trajectory ids)."""
    from components.loops.collection import flat_batch, make_collector

    buffer = dqn.build_replay(config)
    collector = make_collector("single", make_env, policy, frames_per_batch=steps, seed=0)
    buffer.extend(flat_batch(next(iter(collector))).select(*dqn.replay_keys(config, loss)))
    collector.shutdown()
    return buffer


def _metrics(tmp_path, name):
    return (tmp_path / name / "metrics.csv").read_text()


def _force_split(monkeypatch) -> list:
    """The GPU layout on the CPU: the policy acts with a deep copy of the network, not the network itself;
    returns the (network, copy) pairs made."""
    return force_acting_copy(monkeypatch, dqn)


@pytest.mark.parametrize("device", ["cpu", "auto", "CPU"])
def test_explicit_and_automatic_devices_run_the_same_run_here(tmp_path, device):
    summary = _run(tmp_path, device, "--frames", "1000", "--device", device)
    assert summary["status"] == "finished" and summary["updates"] == 62
    baseline = _run(tmp_path, "default", "--frames", "1000")
    assert _metrics(tmp_path, device) == _metrics(tmp_path, "default")
    assert summary["greedy_return"] == baseline["greedy_return"]


@pytest.mark.parametrize("device, named", [("tpu", "must be one of auto, cpu, cuda"), ("cuda:3", "not available"),
                                           ("mps", "not available")])
def test_an_unknown_or_unavailable_device_is_one_line_naming_what_is_available(tmp_path, capsys, device, named):
    with pytest.raises(SystemExit) as exit_info:
        _run(tmp_path, "run", "--device", device)
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert "--device" in err and named in err and "available here: cpu" in err
    assert not (tmp_path / "run").exists()


def test_the_learner_lives_on_the_requested_device_and_the_policy_acts_on_the_cpu(tmp_path):
    config = parse_config(dqn.Config, [*TINY, "--device", "cpu", "--out", str(tmp_path / "unused")])
    make_env, env, network, policy, loss = dqn.build_agent(config, 0)
    device = config.torch_device()
    assert device == torch.device("cpu")
    tensors = [*network.parameters(), *loss.parameters(), *loss.buffers()]
    assert tensors and all(t.device == device for t in tensors)
    assert all(p.device.type == "cpu" for p in policy[0].parameters())
    optimizer = dqn.make_optimizer(loss, config.lr)
    buffer = _filled_buffer(config, make_env, policy, loss)
    seen = []
    real_forward = type(loss).forward

    def spy(self, sample):
        seen.append(sample)
        return real_forward(self, sample)

    type(loss).forward = spy
    try:
        dqn.update(config, loss, optimizer, dqn.FusedSoftUpdate(loss, tau=config.tau), buffer, 0, device)
    finally:
        type(loss).forward = real_forward
    assert all(leaf.device == device for leaf in seen[0].values(include_nested=True, leaves_only=True))
    states = [v for s in optimizer.state.values() for v in s.values() if isinstance(v, torch.Tensor)]
    assert states and all(t.device == device for t in states)


def test_the_replay_memory_can_live_on_the_device(tmp_path):
    config = parse_config(dqn.Config, [*TINY, "--replay-on-device", "--out", str(tmp_path / "unused")])
    assert dqn.build_replay(config).storage.device == config.torch_device()
    with pytest.raises(SystemExit):
        _run(tmp_path, "memmap", "--replay-on-device", "--storage", "memmap")


@pytest.mark.parametrize("flags", [[], ["--head", "joint", "--n-steps", "1", "--no-prioritized"]])
def test_acting_with_a_copy_refreshed_after_each_batch_is_the_same_run(tmp_path, monkeypatch, flags):
    """The GPU layout (learner and acting copy apart, forced on the CPU) gives the run of one shared network:
    the copy is refreshed after every batch's gradient steps, before the collector acts again."""
    shared = _run(tmp_path, "shared", "--frames", "2000", *flags)
    copies = _force_split(monkeypatch)
    split = _run(tmp_path, "split", "--frames", "2000", *flags)
    assert len(copies) == 1  # the policy acted with a copy of the network
    assert _metrics(tmp_path, "split") == _metrics(tmp_path, "shared")
    assert split["greedy_return"] == shared["greedy_return"] and split["updates"] == shared["updates"] > 0


def test_a_split_run_resumed_on_another_device_string_equals_an_uninterrupted_one(tmp_path, monkeypatch):
    """Saved with --device cpu and the acting copy apart, resumed with --device auto: the acting copy is
    refreshed from the loaded learner, and the continued run is the uninterrupted one."""
    whole = _run(tmp_path, "whole", "--frames", "3000", "--device", "cpu")
    _force_split(monkeypatch)
    _run(tmp_path, "first", "--frames", "2000", "--checkpoint-every", "1000", "--device", "cpu")
    resumed = _run(tmp_path, "second", "--frames", "3000", "--resume", str(tmp_path / "first"), "--device", "auto")
    for key in ("env_steps", "updates", "episodes", "greedy_return", "evaluations"):
        assert resumed[key] == whole[key], key
    assert _metrics(tmp_path, "second") == _metrics(tmp_path, "whole")


class _HostReads:
    """Counts the tensor methods that read a value back to the host (a synchronisation on a GPU), except on the
    tensors of ``host_tensors``: Adam's step counts, which torch keeps on the CPU whatever the parameters'
    device (its single-tensor path reads them with ``.item()``; reading a CPU tensor waits for nothing)."""

    METHODS = ("item", "tolist", "cpu", "numpy", "__bool__", "__float__", "__int__")

    def __init__(self, monkeypatch, host_tensors=()):
        self.calls = []
        host = {id(t) for t in host_tensors}
        for name in self.METHODS:
            real = getattr(torch.Tensor, name)

            def counted(tensor, *args, _real=real, _name=name, **kwargs):
                if id(tensor) not in host:
                    self.calls.append(_name)
                return _real(tensor, *args, **kwargs)

            monkeypatch.setattr(torch.Tensor, name, counted)


def _host_reads_per_update(tmp_path, monkeypatch, flags) -> tuple[list, list]:
    """The host reads of 3 gradient steps on sampled batches (sampling itself left out), and their losses."""
    config = parse_config(dqn.Config, [*TINY, *flags, "--out", str(tmp_path / "unused")])
    make_env, _, network, policy, loss = dqn.build_agent(config, 0)
    optimizer = dqn.make_optimizer(loss, config.lr)
    target_updater = dqn.FusedSoftUpdate(loss, tau=config.tau)
    buffer = _filled_buffer(config, make_env, policy, loss)
    samples = [sample_batch(buffer) for _ in range(4)]
    with monkeypatch.context() as patch:
        patch.setattr(dqn, "sample_batch", lambda _: samples.pop(0))
        patch.setattr(buffer, "update_tensordict_priority", lambda td: None, raising=False)
        dqn.update(config, loss, optimizer, target_updater, buffer, 0, config.torch_device())  # Adam's state exists
        steps = [state["step"] for state in optimizer.state.values()]
        assert all(step.device.type == "cpu" for step in steps)
        reads = _HostReads(patch, host_tensors=steps)
        losses = [dqn.update(config, loss, optimizer, target_updater, buffer, step, config.torch_device())
                  for step in range(1, 4)]
    return reads.calls, losses


@pytest.mark.parametrize("flags", [[], ["--no-prioritized"], ["--head", "joint", "--n-steps", "1", "--no-double"],
                                   ["--batch-size", "128", "--n-steps", "1"]])
def test_a_gradient_step_reads_one_value_back_to_the_host(tmp_path, monkeypatch, flags):
    """Per update, after sampling: the NaN check's one read of the loss and TD errors together, nothing else
    (the loss is returned as a tensor and read when logged). Prioritized replay's priority update is the
    replay's own (its sum tree is on the CPU; the priorities move there once), left out by replacing it."""
    calls, losses = _host_reads_per_update(tmp_path, monkeypatch, flags)
    assert calls == ["tolist"] * 3, calls
    assert all(isinstance(value, torch.Tensor) and value.ndim == 0 and not value.requires_grad for value in losses)
    assert dqn.mean_loss(losses) == pytest.approx(sum(float(v) for v in losses) / 3)
    assert dqn.mean_loss([]) != dqn.mean_loss([])  # NaN: no gradient step since the last episode


def test_a_retrace_step_reads_a_bounded_number_whatever_the_batch(tmp_path, monkeypatch):
    """Retrace's coefficients go through the functional layer's checked wrappers, which check the log-probabilities
    and coefficients they are given (9 reads per update); a bound, not a count that grows with the batch."""
    flags = ["--no-prioritized", "--correction", "retrace", "--slice-len", "4"]
    small, _ = _host_reads_per_update(tmp_path, monkeypatch, flags)
    large, _ = _host_reads_per_update(tmp_path, monkeypatch, [*flags, "--batch-size", "128"])
    assert len(small) == len(large) <= 3 * 10 and small.count("tolist") == 3
