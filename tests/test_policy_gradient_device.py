"""--device for the policy-gradient recipes (reinforce, actor_critic): the flag, its errors, where the built parts
live, and the learner/acting split.

The machine running these may have no GPU. reinforce's split (a CPU copy of the actor plays the episodes, the
learner updates, the copy takes its weights) is forced on the CPU by making ``acting_copy`` return a deep copy:
the run must then be the shared run, number for number (and it is not without the weight copy). actor_critic's
online learner acts on its own device; its two-device path (the root to the device, the action back, the
step's outcome to the device) is taken on the CPU by passing ``cpu:0``, which torch counts as another device
than ``cpu`` (the tensors stay in host memory).
"""

from __future__ import annotations

import csv
import json

import pytest
import torch

from components.io import parse_config
from components.loops import policy_agents, run_online_actor_critic, seed_everything
from components.loops.devices import available_devices, resolve_device
from recipes import actor_critic, reinforce
from fakes import force_acting_copy

CPU = torch.device("cpu")
RECIPES = {"reinforce": reinforce, "actor_critic": actor_critic}

#: tiny runs of every task kind the flag matters for: a corridor (per-run step sizes), a table with a critic,
#: CartPole's per-run MLPs (Adam), and actor-critic's traces
RUNS = {
    "reinforce": [["--runs", "2", "--episodes", "3"],
                  ["--task", "gridworld-4x3", "--baseline", "--runs", "2", "--episodes", "3"],
                  ["--task", "CartPole-v1", "--baseline", "--runs", "2", "--episodes", "2", "--hidden", "16"]],
    "actor_critic": [["--runs", "2", "--episodes", "3"],
                     ["--runs", "2", "--episodes", "3", "--lmbda", "0.8"],
                     ["--task", "CartPole-v1", "--runs", "2", "--episodes", "2", "--hidden", "16"],
                     ["--task", "CartPole-v1", "--runs", "2", "--episodes", "2", "--hidden", "16", "--lmbda", "0.9"]],
}
CASES = [(recipe, flags) for recipe, runs in RUNS.items() for flags in runs]
IDS = [f"{recipe}-{'-'.join(f.lstrip('-') for f in flags[:2])}-{len(flags)}" for recipe, flags in CASES]

#: summary fields that are not the run's numbers
NOT_NUMBERS = {"wall_time_s", "config", "status", "out", "path"}


def _run(tmp_path, recipe, name, *flags):
    summary = RECIPES[recipe].main([*flags, "--out", str(tmp_path / name), "--no-progress"])
    return summary, tmp_path / name


def _assert_same_run(a, b):
    (summary_a, folder_a), (summary_b, folder_b) = a, b
    numbers = {k: v for k, v in summary_a.items() if k not in NOT_NUMBERS}
    assert numbers == {k: summary_b[k] for k in numbers}
    assert (folder_a / "metrics.csv").read_text() == (folder_b / "metrics.csv").read_text()
    wa, wb = (torch.load(f / "checkpoint.pt", weights_only=True) for f in (folder_a, folder_b))
    for part in ("actor", "critic"):
        assert wa.get(part, {}).keys() == wb.get(part, {}).keys()
        for name, value in wa.get(part, {}).items():
            torch.testing.assert_close(wb[part][name], value, rtol=0, atol=0, msg=f"{part}.{name}")


@pytest.mark.parametrize("recipe, flags", CASES, ids=IDS)
def test_cpu_and_auto_run_the_run_without_the_flag(tmp_path, recipe, flags):
    default = _run(tmp_path, recipe, "default", *flags)
    for device in ("cpu", "auto"):
        run = _run(tmp_path, recipe, device, *flags, "--device", device)
        assert run[0]["status"] == "finished"
        assert json.loads((run[1] / "config.json").read_text())["device"] == device
        if device == "cpu" or resolve_device("auto") == CPU:  # auto is the CPU here: the same run
            _assert_same_run(default, run)


@pytest.mark.parametrize("recipe", list(RECIPES))
@pytest.mark.parametrize("device", ["tpu", "cuda:3"])
def test_an_unknown_or_unavailable_device_exits_2_before_any_run_folder(tmp_path, capsys, recipe, device):
    if device in available_devices():
        pytest.skip(f"this machine has {device}")
    with pytest.raises(SystemExit) as exit_info:
        RECIPES[recipe].main(["--device", device, "--out", str(tmp_path / "x")])
    assert exit_info.value.code == 2
    message = " ".join(line.strip("│╭╮╰╯─ \n") for line in capsys.readouterr().err.splitlines())
    assert "--device" in message and repr(device) in message and "available" in message, message
    assert not (tmp_path / "x").exists()


def test_a_tile_coded_policy_learns_on_the_cpu_and_auto_means_the_cpu_there(tmp_path):
    config = parse_config(reinforce.Config, ["--task", "cartpole-balance", "--out", str(tmp_path / "x")])
    assert config.device == "auto" and config.torch_device() == CPU
    agents = policy_agents.build_policy_agents("cartpole-balance", 1)
    with pytest.raises(ValueError, match="CPU only"):
        agents.to("cpu:0")  # another device than the env's, as a GPU would be


def _tensors(*modules):
    return [t for m in modules if m is not None for t in (*m.parameters(), *m.buffers())]


@pytest.mark.parametrize("recipe, flags", [("reinforce", ["--baseline"]),
                                           ("reinforce", ["--task", "CartPole-v1", "--baseline", "--hidden", "16"]),
                                           ("actor_critic", []), ("actor_critic", ["--lmbda", "0.8"]),
                                           ("actor_critic", ["--task", "CartPole-v1", "--hidden", "16"])])
def test_the_built_parts_are_on_the_requested_device(tmp_path, recipe, flags):
    module = RECIPES[recipe]
    config = parse_config(module.Config, [*flags, "--device", "cpu", "--out", str(tmp_path / "x")])
    device = config.torch_device()
    assert device == CPU
    agents, learner, optimizers = module.build(config, config.settings())
    assert agents.device == device and agents.acting is agents.actor  # the CPU: the actor acts itself
    tensors = _tensors(agents.actor, agents.critic)
    if hasattr(learner, "parameters"):
        tensors += _tensors(learner)
    else:  # the traces, and their step sizes
        for traces in (learner.actor_traces, learner.critic_traces):
            tensors += [*traces.traces.values(), traces.alpha]
    assert tensors and all(t.device == device for t in tensors)
    if agents.probe is not None:
        assert agents.probe.device == device
    for optimizer in optimizers or []:
        assert all(p.device == device for group in optimizer.param_groups for p in group["params"])


@pytest.fixture
def forced_split(monkeypatch):
    """``acting_copy`` always copies (as for a GPU learner), on the CPU; records the copies made."""
    return force_acting_copy(monkeypatch, policy_agents)


@pytest.mark.parametrize("flags", RUNS["reinforce"], ids=["corridor", "table", "cartpole"])
def test_reinforce_acting_with_a_copy_refreshed_after_each_update_is_the_same_run(tmp_path, forced_split, flags):
    with pytest.MonkeyPatch.context() as patch:  # the shared run first, without the split
        patch.setattr(policy_agents, "acting_copy", lambda module, device: module)
        shared = _run(tmp_path, "reinforce", "shared", *flags)
    split = _run(tmp_path, "reinforce", "split", *flags)
    assert forced_split and all(acting is not learner for learner, acting in forced_split)
    _assert_same_run(shared, split)


def test_reinforce_with_a_stale_acting_copy_is_another_run(tmp_path, forced_split, monkeypatch):
    """The check above can fail: without the weight copy after each update the copy plays the initial policy."""
    from components.loops import episodic

    flags = RUNS["reinforce"][1]
    shared = _run(tmp_path, "reinforce", "shared", *flags)
    monkeypatch.setattr(episodic, "copy_weights_", lambda learner, acting: None)
    stale = _run(tmp_path, "reinforce", "stale", *flags)
    assert (shared[1] / "metrics.csv").read_text() != (stale[1] / "metrics.csv").read_text()


def _online_run(device, *flags):
    config = parse_config(actor_critic.Config, [*flags, "--runs", "2", "--episodes", "4", "--out", "unused"])
    seed_everything(config.seed)
    agents, learner, optimizers = actor_critic.build(config, config.settings())
    stats = run_online_actor_critic(agents.env, agents.actor, learner, optimizers, episodes=config.episodes,
                                    device=device)
    return stats, agents.state_dict()


@pytest.mark.parametrize("flags", [[], ["--lmbda", "0.8"], ["--task", "CartPole-v1", "--hidden", "16"]],
                         ids=["one-step", "traces", "cartpole"])
@pytest.mark.parametrize("device", [CPU, torch.device("cpu:0")], ids=["cpu", "two-device-path"])
def test_actor_critic_on_an_explicit_device_is_the_run_of_none(flags, device):
    (stats, weights), (stats_none, weights_none) = _online_run(device, *flags), _online_run(None, *flags)
    assert stats.steps == stats_none.steps > 0
    for name in ("returns", "lengths", "finished"):
        torch.testing.assert_close(getattr(stats, name), getattr(stats_none, name), rtol=0, atol=0, msg=name)
    for part, state in weights_none.items():
        for name, value in state.items():
            torch.testing.assert_close(weights[part][name], value, rtol=0, atol=0, msg=f"{part}.{name}")


def test_actor_critic_acting_copy_takes_the_trained_weights_for_the_evaluations(tmp_path, forced_split):
    """The online learner acts itself; the CPU copy the evaluations run is refreshed after training."""
    flags = ["--task", "CartPole-v1", "--runs", "2", "--episodes", "2", "--hidden", "16"]
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(policy_agents, "acting_copy", lambda module, device: module)
        shared = _run(tmp_path, "actor_critic", "shared", *flags)
    split = _run(tmp_path, "actor_critic", "split", *flags)
    assert forced_split
    _assert_same_run(shared, split)
    with open(split[1] / "action_probabilities.csv") as file, open(shared[1] / "action_probabilities.csv") as other:
        assert list(csv.reader(file)) == list(csv.reader(other))


def _benchmark():
    import importlib.util
    import pathlib

    path = pathlib.Path(__file__).resolve().parents[1] / "benchmarks" / "policy_gradient_cartpole.py"
    spec = importlib.util.spec_from_file_location("policy_gradient_cartpole", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_cartpole_benchmark_takes_device_and_names_a_bad_one(capsys, forced_split):
    cartpole = _benchmark()
    options = dict(seeds=2, budget=3, every=1, eval_episodes=1)
    split = cartpole.train_until_solved("reinforce_baseline", device="cpu", **options)
    assert forced_split  # the acting copy played and was evaluated
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(policy_agents, "acting_copy", lambda module, device: module)
        shared = cartpole.train_until_solved("reinforce_baseline", **options)
    assert split.reached.tolist() == shared.reached.tolist()
    assert [(done, g.tolist()) for done, g in split.history] == [(done, g.tolist()) for done, g in shared.history]
    assert len(split.history) == 3
    with pytest.raises(SystemExit) as exit_info:
        cartpole.main(["--device", "tpu"])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert "--device" in err and "available" in err
