"""--device for the on-policy recipes (ppo, a2c, trpo; components.io.on_policy): the flag, its errors, where the
built parts live, the acting copy's weight sync (the split forced on the CPU), resume across devices, and the
host reads of one iteration's update.

The machine running these may have no GPU: the learner/acting split is forced on the CPU by making
``acting_copy`` return a deep copy, so the collector and the evaluations run another module than the learner,
exactly as on a GPU; a run with it must be the unsplit run, number for number.
"""

from __future__ import annotations

import collections
import csv
import json
import pathlib
import sys

import pytest
import torch

pytest.importorskip("dm_control")

from components.io import on_policy, parse_config  # noqa: E402
from components.io.on_policy import build_on_policy  # noqa: E402
from components.loops.devices import available_devices, resolve_device  # noqa: E402
from components.loops.seeding import seed_everything  # noqa: E402
from recipes import a2c, ppo, trpo  # noqa: E402
from fakes import force_acting_copy  # noqa: E402

RECIPES = {"ppo": ppo, "a2c": a2c, "trpo": trpo}
ROOT = pathlib.Path(__file__).resolve().parents[1]
CPU = torch.device("cpu")

#: the issue's tiny run: 4 iterations of 2 envs x 128 steps, evaluated at 0 and 1024 env steps
SMALL = ["--frames", "1024", "--num-envs", "2", "--steps-per-env", "128", "--eval-every", "1024", "--eval-episodes",
         "1", "--no-progress"]
#: tests/test_on_policy_recipes.py's: episodes of 50 steps, 4 envs x 25 steps per batch (every second batch ends
#: at episode ends, where a checkpoint is written)
TINY = ["--num-envs", "4", "--steps-per-env", "25", "--max-steps", "50", "--hidden", "16", "16", "--eval-every",
        "200", "--eval-episodes", "1", "--no-progress"]
FAST = {"ppo": ["--epochs", "2", "--minibatch-size", "32"], "a2c": [], "trpo": ["--critic-epochs", "2"]}


def _rows(folder):
    with open(folder / "metrics.csv") as file:
        return list(csv.DictReader(file))


def _weights(folder):
    return torch.load(folder / "checkpoint" / "state.pt", weights_only=True)["loss"]


def _assert_same_run(a: dict, b: dict, folder_a, folder_b):
    for key in ("env_steps", "iterations", "updates", "episodes", "greedy_return", "final_train_return",
                "evaluations"):
        assert a[key] == b[key] or (a[key] != a[key] and b[key] != b[key]), key  # NaN: no episode finished
    assert (folder_a / "metrics.csv").read_text() == (folder_b / "metrics.csv").read_text()
    wa, wb = _weights(folder_a), _weights(folder_b)
    assert wa.keys() == wb.keys()
    for name, value in wa.items():
        torch.testing.assert_close(wb[name], value, rtol=0, atol=0, msg=name)


@pytest.fixture
def forced_split(monkeypatch):
    """``acting_copy`` always copies (as for a GPU learner), on the CPU; records the copies made."""
    return force_acting_copy(monkeypatch, on_policy)


@pytest.mark.parametrize("recipe", ["ppo", "a2c", "trpo"])
def test_cpu_and_auto_both_run(tmp_path, recipe):
    summaries = {device: RECIPES[recipe].main([*SMALL, "--device", device, "--out", str(tmp_path / device)])
                 for device in ("cpu", "auto")}
    for device, summary in summaries.items():
        assert summary["status"] == "finished" and summary["env_steps"] == 1024 and summary["iterations"] == 4
        assert json.loads((tmp_path / device / "config.json").read_text())["device"] == device
        assert [e[0] for e in summary["evaluations"]] == [0, 1024]
    if resolve_device("auto") == CPU:  # auto is the CPU here: the same run
        _assert_same_run(summaries["cpu"], summaries["auto"], tmp_path / "cpu", tmp_path / "auto")


@pytest.mark.parametrize("recipe", ["ppo", "a2c", "trpo"])
@pytest.mark.parametrize("device", ["tpu", "cuda:3"])
def test_an_unknown_or_unavailable_device_is_named_before_any_run_folder(tmp_path, capsys, recipe, device):
    if device in available_devices():
        pytest.skip(f"this machine has {device}")
    with pytest.raises(SystemExit) as exit_info:
        RECIPES[recipe].main([*SMALL, "--device", device, "--out", str(tmp_path / "x")])
    assert exit_info.value.code == 2
    # the message is one line (the parser boxes and wraps it): unwrap the box to read it
    message = " ".join(line.strip("│╭╮╰╯─ \n") for line in capsys.readouterr().err.splitlines())
    assert "--device" in message and repr(device) in message and "available here: cpu" in message, message
    assert not (tmp_path / "x").exists()


@pytest.mark.parametrize("recipe", ["ppo", "a2c", "trpo"])
def test_the_learner_and_the_batch_are_on_the_requested_device(tmp_path, monkeypatch, recipe):
    """The actor, the critic, GAE's critic, the loss modules, Adam's moments after a step and every tensor of the
    batch the update gets are on --device; the acting copy on the CPU (here the actor itself)."""
    module, seen = RECIPES[recipe], {}
    real_make_update = module.make_update

    def recording_make_update(config, parts):
        update = real_make_update(config, parts)

        def recording_update(batch):
            seen["batch"] = {str(key): value.device for key, value in batch.items(True, True)}
            out = update(batch)
            seen["parts"] = parts
            seen["adam"] = {name: value.device for state in parts.optimizer.state.values()
                            for name, value in state.items() if torch.is_tensor(value)}
            return out

        return recording_update

    losses = []
    for name in ("ppo_loss", "a2c_loss"):
        if hasattr(module, name):
            def recording_loss(*args, _real=getattr(module, name), **kwargs):
                losses.append(_real(*args, **kwargs))
                return losses[-1]

            monkeypatch.setattr(module, name, recording_loss)
    monkeypatch.setattr(module, "make_update", recording_make_update)
    module.main([*TINY, *FAST[recipe], "--frames", "100", "--device", "cpu", "--out", str(tmp_path / "run")])

    parts = seen["parts"]
    assert parts.device == CPU
    assert parts.acting is parts.actor  # the CPU: no copy
    assert parts.advantages.critic is parts.critic
    for owner in (parts.actor, parts.critic, *losses):
        for name, tensor in [*owner.named_parameters(), *owner.named_buffers()]:
            assert tensor.device == CPU, name
    assert set(seen["batch"].values()) == {CPU} and "advantage" in seen["batch"]
    # Adam's moments on the device ("step" is PyTorch's own CPU counter unless Adam is capturable)
    assert {"exp_avg", "exp_avg_sq"} <= set(seen["adam"]) and seen["adam"]["exp_avg"] == CPU
    assert seen["adam"]["exp_avg_sq"] == CPU
    assert (recipe != "ppo") or losses, "the PPO loss was not built through recipes.ppo.ppo_loss"


@pytest.mark.parametrize("recipe", ["ppo", "a2c", "trpo"])
def test_a_run_with_a_separate_acting_copy_is_the_same_run(tmp_path, monkeypatch, forced_split, recipe):
    """The collector and the evaluations run a copy of the policy, refreshed after each update: the numbers
    are those of the run where they share the module. Without the refresh (copy_weights_ a no-op) the copy
    acts with the initial weights and the run differs: the check can fail."""
    flags = [*TINY, *FAST[recipe], "--frames", "400", "--device", "cpu"]
    with monkeypatch.context() as unsplit:
        unsplit.setattr(on_policy, "acting_copy", lambda module, device: module)
        whole = RECIPES[recipe].main([*flags, "--out", str(tmp_path / "shared")])
    split = RECIPES[recipe].main([*flags, "--out", str(tmp_path / "split")])
    (learner, acting), = forced_split
    assert acting is not learner and not any(a is b for a, b in zip(acting.parameters(), learner.parameters()))
    _assert_same_run(whole, split, tmp_path / "shared", tmp_path / "split")

    monkeypatch.setattr(on_policy, "copy_weights_", lambda learner, acting: None)
    RECIPES[recipe].main([*flags, "--out", str(tmp_path / "stale")])
    assert (tmp_path / "stale" / "metrics.csv").read_text() != (tmp_path / "shared" / "metrics.csv").read_text()


@pytest.mark.parametrize("recipe", ["ppo", "a2c", "trpo"])
@pytest.mark.parametrize("first_device, second_device", [("cpu", "auto"), ("auto", "cpu")])
def test_a_run_resumed_on_another_device_with_a_separate_acting_copy_continues_identically(
        tmp_path, monkeypatch, forced_split, recipe, first_device, second_device):
    """Saved with one --device and resumed with the other (the split forced in both parts: the learner loads the
    checkpoint, the acting copy is refreshed from it), the run ends as the uninterrupted unsplit one."""
    flags = [*TINY, *FAST[recipe], "--no-anneal-lr"]
    with monkeypatch.context() as unsplit:
        unsplit.setattr(on_policy, "acting_copy", lambda module, device: module)
        whole = RECIPES[recipe].main([*flags, "--frames", "400", "--device", "cpu", "--out", str(tmp_path / "whole")])
    RECIPES[recipe].main([*flags, "--frames", "200", "--checkpoint-every", "100", "--device", first_device,
                          "--out", str(tmp_path / "first")])
    resumed = RECIPES[recipe].main([*flags, "--frames", "400", "--device", second_device, "--resume",
                                    str(tmp_path / "first"), "--out", str(tmp_path / "second")])
    assert len(forced_split) == 2
    _assert_same_run(whole, resumed, tmp_path / "whole", tmp_path / "second")


# --------------------------------------------------------------------------- host reads of one iteration
READS = ("item", "tolist", "cpu", "__bool__", "__float__", "__int__")
"""The tensor methods that read a value on the host (a synchronisation when the tensor is on a GPU)."""


def _count_reads(monkeypatch, function) -> dict[str, int]:
    """Run ``function`` counting the calls of :data:`READS` by who made them: ``kit`` (this repository's code),
    ``torchrl`` and ``torch`` (PyTorch itself, e.g. Adam's per-parameter ``step.item()``)."""
    counts = collections.Counter()
    with monkeypatch.context() as patch:
        for name in READS:
            real = getattr(torch.Tensor, name)

            def counted(self, *args, _real=real, **kwargs):
                caller = sys._getframe(1).f_code.co_filename
                installed = "site-packages" in caller  # (a virtual environment may sit inside the checkout)
                counts["kit" if caller.startswith(str(ROOT)) and not installed else "torchrl" if "/torchrl/" in caller
                       else "torch" if "/torch/" in caller else "other"] += 1
                return _real(self, *args, **kwargs)

            patch.setattr(torch.Tensor, name, counted)
        function()
    return dict(counts)


def _iteration_reads(monkeypatch, recipe: str, flags: list[str]) -> dict[str, int]:
    """The reads of one iteration's learning: the advantages and the update, on a collected batch of 2 x 64
    steps (the collection, on the CPU, not counted)."""
    module = RECIPES[recipe]
    config = parse_config(module.Config, ["--num-envs", "2", "--steps-per-env", "64", "--hidden", "16", "16",
                                          "--no-progress", "--out", "unused", *flags])
    seed_everything(config.seed)
    parts = build_on_policy(config, optimize_actor=recipe != "trpo")
    try:
        batch = next(iter(parts.collector)).to(parts.device)
    finally:
        parts.collector.shutdown()
    update = module.make_update(config, parts)
    return _count_reads(monkeypatch, lambda: (parts.advantages(batch), update(batch)))


GAE_READS = 3
"""GeneralizedAdvantages' finiteness checks of the rewards, values and next values (one ``int`` each)."""


def test_ppo_reads_the_host_a_fixed_number_of_times_per_iteration(monkeypatch):
    """The kit's code reads the host 4 times per iteration whatever the number of mini-batches and epochs: 3 in
    GAE's checks, 1 in optimize_epochs (all its statistics at once). What TorchRL's ClipPPOLoss (its
    ``if self.clip_value`` and TanhNormal's bound checks) and Adam (its CPU step counters) read is per
    gradient step, with nothing per iteration besides."""
    reads = {(epochs, minibatch): _iteration_reads(monkeypatch, "ppo", ["--epochs", str(epochs), "--minibatch-size",
                                                                        str(minibatch)])
             for epochs, minibatch in ((1, 64), (1, 16), (3, 16))}  # 2, 8 and 24 gradient steps
    for counts in reads.values():
        assert counts.get("kit", 0) == GAE_READS + 1, reads
        assert counts.get("other", 0) == 0, reads
    steps = {(1, 64): 2, (1, 16): 8, (3, 16): 24}
    per_step = {key: (counts.get("torchrl", 0) + counts.get("torch", 0)) / steps[key] for key, counts in reads.items()}
    assert len(set(per_step.values())) == 1, per_step  # proportional to the gradient steps: no per-iteration extra


def test_a2c_reads_the_host_a_fixed_number_of_times_per_iteration(monkeypatch):
    counts = _iteration_reads(monkeypatch, "a2c", [])
    assert counts.get("kit", 0) == GAE_READS + 1, counts


def test_trpo_reads_the_host_a_bounded_number_of_times_per_iteration(monkeypatch):
    """TRPO decides on the host: the gradient's check, each conjugate-gradient iteration's convergence test,
    the curvature, each line-search try (TrustRegionUpdate.step: at most cg_iterations + max_backtracks + 3),
    besides GAE's checks, the batch's advantage standardisation (2: its checks) and optimize_epochs' one read
    for the critic: a bound that does not grow with the critic's mini-batches (measured: 23)."""
    cg, backtracks = 15, 10  # the recipe's defaults
    bound = GAE_READS + 2 + cg + backtracks + 3 + 1
    reads = [_iteration_reads(monkeypatch, "trpo", ["--critic-epochs", str(epochs), "--critic-minibatch-size",
                                                    str(minibatch)])
             for epochs, minibatch in ((1, 64), (3, 16))]  # 2 and 24 gradient steps of the critic
    assert reads[0]["kit"] == reads[1]["kit"] <= bound, reads
