"""The dqn recipe: smoke runs of its variants, checkpoint and resume equal to an uninterrupted run,
Ctrl-C saves, NaN stops with the step and the key, bad flags."""

from __future__ import annotations

import csv
import json

import pytest
import torch
from tensordict import TensorDict

from components.runtime import NonFiniteError
from recipes import dqn

# cartpole-balance with action repeat 4: one episode is 250 agent steps = 1000 env steps
TINY = ["--task", "cartpole-balance", "--action-repeat", "4", "--hidden", "16", "--batch-size", "32",
        "--buffer-size", "5000", "--learning-starts", "100", "--updates-per-step", "0.25", "--eval-every", "1000",
        "--eval-episodes", "1", "--no-progress"]


def _run(tmp_path, name, *flags):
    return dqn.main([*TINY, "--out", str(tmp_path / name), *flags])


@pytest.mark.parametrize("flags", [
    [],                                                                       # decoupled, double, 3-step
    ["--head", "joint", "--n-steps", "1", "--no-double"],                     # the lecture's DQN
    ["--correction", "retrace", "--slice-len", "4", "--no-prioritized", "--dueling"],
    ["--storage", "memmap", "--n-steps", "2"],
])
def test_dqn_runs_and_writes_its_outputs(tmp_path, flags):
    summary = _run(tmp_path, "run", "--frames", "1000", *flags)
    assert summary["status"] == "finished" and summary["env_steps"] == 1000 and summary["agent_steps"] == 250
    assert summary["episodes"] == 1 and summary["updates"] == int(250 * 0.25)
    assert [e[0] for e in summary["evaluations"]] == [0, 1000]
    for name in ("config.json", "metrics.csv", "summary.json", "checkpoint.pt", "returns.png"):
        assert (tmp_path / "run" / name).exists(), name
    assert (tmp_path / "run" / "replay").is_dir()


def test_video_of_the_greedy_policy(tmp_path, capsys):
    from PIL import Image

    _run(tmp_path, "run", "--frames", "1000", "--video")
    gif = tmp_path / "run" / "greedy_policy.gif"
    assert gif.exists() and "video:" in capsys.readouterr().out
    with Image.open(gif) as image:
        assert image.n_frames > 10 and image.size == (320, 240)


@pytest.mark.parametrize("flags", [[], ["--no-prioritized"]])
def test_a_resumed_run_equals_an_uninterrupted_one(tmp_path, flags):
    """Stopped after two episodes and resumed for a third, the run ends with the very weights of one run
    of three episodes (the env's reset generators, the actor's and the buffer's generators, the global
    ones, the optimizer and the schedule all continue where they were)."""
    whole = _run(tmp_path, "whole", "--frames", "3000", *flags)
    _run(tmp_path, "first", "--frames", "2000", *flags)
    resumed = _run(tmp_path, "second", "--frames", "3000", "--resume", str(tmp_path / "first"), *flags)
    for key in ("env_steps", "updates", "episodes", "greedy_return", "final_train_return", "evaluations"):
        assert resumed[key] == whole[key], key
    a = torch.load(tmp_path / "whole" / "checkpoint.pt", weights_only=False)
    b = torch.load(tmp_path / "second" / "checkpoint.pt", weights_only=False)
    for name, value in a["loss"].items():
        torch.testing.assert_close(b["loss"][name], value, rtol=0, atol=0, msg=name)
    # the resumed folder holds the whole run's episodes
    with open(tmp_path / "second" / "metrics.csv") as file:
        rows = [r for r in csv.DictReader(file) if r["train_return"]]
    assert [float(r["train_return"]) for r in rows] == pytest.approx([h[1] for h in a["state"]["history"]])


def test_ctrl_c_saves_a_checkpoint_to_resume_from(tmp_path, monkeypatch):
    calls = {"n": 0}
    real_update = dqn.update

    def interrupted_update(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 10:
            raise KeyboardInterrupt
        return real_update(*args, **kwargs)

    monkeypatch.setattr(dqn, "update", interrupted_update)
    with pytest.raises(KeyboardInterrupt):
        _run(tmp_path, "run", "--frames", "2000")
    checkpoint = torch.load(tmp_path / "run" / "checkpoint.pt", weights_only=False)
    assert checkpoint["reason"] == "interrupted" and checkpoint["state"]["updates"] == 9
    assert json.loads((tmp_path / "run" / "summary.json").read_text())["status"] == "interrupted"
    monkeypatch.setattr(dqn, "update", real_update)
    resumed = _run(tmp_path, "again", "--frames", "1000", "--resume", str(tmp_path / "run"))
    assert resumed["status"] == "finished" and resumed["updates"] >= 9


def test_a_nan_stops_the_run_with_the_step_and_the_key(tmp_path, monkeypatch):
    real_forward = dqn.DeepQLoss.forward

    def poisoned(self, tensordict):
        out = real_forward(self, tensordict)
        if getattr(self, "_calls", 0) == 4:
            out["loss"] = out["loss"] * float("nan")
        self._calls = getattr(self, "_calls", 0) + 1
        return out

    monkeypatch.setattr(dqn.DeepQLoss, "forward", poisoned)
    with pytest.raises(NonFiniteError, match="'loss' at step 4") as error:
        _run(tmp_path, "run", "--frames", "1000")
    assert error.value.step == 4 and error.value.key == "loss"
    assert json.loads((tmp_path / "run" / "summary.json").read_text())["status"] == "failed"


@pytest.mark.parametrize("flags, message", [
    (["--task", "cliff-walking"], "finite MDP"),
    (["--head", "wide"], "--head"),
    (["--gamma", "1.5"], "--gamma"),
    (["--frames", "0"], "--frames"),
    (["--correction", "vtrace"], "correction"),
])
def test_bad_flags_are_named(tmp_path, capsys, flags, message):
    with pytest.raises(SystemExit) as exit_info:
        dqn.main([*TINY, "--out", str(tmp_path / "x"), *flags])
    assert exit_info.value.code == 2
    assert message in " ".join(capsys.readouterr().err.replace("│", " ").split())


def test_resume_from_a_folder_without_a_checkpoint_says_so(tmp_path):
    with pytest.raises(FileNotFoundError, match="no checkpoint.pt"):
        _run(tmp_path, "run", "--frames", "1000", "--resume", str(tmp_path))


def _needs(kind):
    if kind == "ray":
        pytest.importorskip("ray", reason='Ray is the optional extra ".[ray]" (.ci/run installs it)')


@pytest.fixture
def shut_down_ray():
    yield
    try:
        import ray
    except ImportError:
        return
    ray.shutdown()


@pytest.mark.parametrize("kind", ["multi", "ray"])
def test_dqn_runs_with_worker_processes(tmp_path, kind, shut_down_ray):
    _needs(kind)
    summary = _run(tmp_path, "run", "--frames", "2000", "--collector", kind, "--workers", "2")
    assert summary["status"] == "finished" and summary["env_steps"] == 2000 and summary["updates"] > 0
    assert summary["episodes"] == 2  # 250 agent steps per worker: each finishes one episode


@pytest.mark.parametrize("kind", ["multi", "ray"])
def test_worker_collectors_get_the_trained_weights_and_their_slices_stay_consecutive(kind, shut_down_ray):
    """Multi-process and Ray collectors (a local Ray instance): batches [workers, T], the workers act with
    the weights sent by sync_weights, and slices sampled from the flattened batches are consecutive steps."""
    _needs(kind)
    from components.data import make_replay_buffer, sample_slices
    from components.runtime.collection import flat_batch, make_collector, sync_weights

    make_agent_env, _, network, policy, _ = dqn.build(dqn.Config(hidden=(8,), action_repeat=4, collector=kind), 0)
    collector = make_collector(kind, make_agent_env, policy, frames_per_batch=100, seed=0, workers=2)
    buffer = make_replay_buffer(1000, 40, slice_len=5)
    try:
        iterator = iter(collector)
        batch = next(iterator)
        assert batch.batch_size == (2, 50)
        buffer.extend(flat_batch(batch))
        with torch.no_grad():
            network.advantage.bias.add_(100.0)  # a change the workers only see after sync_weights
        sync_weights(collector)
        batch = next(iterator)
        with torch.no_grad():
            expected = network.action_values(batch["observation"])
        torch.testing.assert_close(batch["action_value"], expected)  # the workers acted with the new weights
        buffer.extend(flat_batch(batch))
    finally:
        collector.shutdown()
    for _ in range(10):
        sample = sample_slices(buffer)
        steps = sample["step_count"].squeeze(-1)
        assert (steps[:, 1:] - steps[:, :-1] == 1).all()
        assert (sample["collector", "traj_ids"] == sample["collector", "traj_ids"][:, :1]).all()


@pytest.mark.slow
def test_dqn_learns_cartpole_balance_far_above_a_random_policy(tmp_path):
    # `python benchmarks/dqn_dm_control.py --tasks cartpole-balance --seeds 0 1 2 --frames 40000` (the recipe's
    # defaults: prioritized replay, 2 evaluation episodes) measured greedy returns after 40k env steps of
    # 937, 972 and 957 for seeds 0-2 (mean 955, standard deviation 18), against 274 for a uniformly random
    # policy over the same bins (10 episodes). The bound is that mean less three standard deviations, 902,
    # 3.3 times the random policy's return. (With uniform replay, the default until 2026-12-14, 100k-step
    # runs of the same seeds were at 973, 951 and 912 after 40k env steps.)
    summary = dqn.main(["--frames", "40000", "--out", str(tmp_path / "run"), "--no-progress"])
    assert summary["task"] == "cartpole-balance" and summary["env_steps"] == 40_000
    assert summary["greedy_return"] >= 955 - 3 * 18, summary["greedy_return"]


def load_benchmark_script():
    """benchmarks/dqn_dm_control.py as a module (benchmarks/ is not a package)."""
    import importlib.util
    import pathlib

    path = pathlib.Path(__file__).parents[1] / "benchmarks" / "dqn_dm_control.py"
    spec = importlib.util.spec_from_file_location("dqn_dm_control", path)
    benchmark = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(benchmark)
    return benchmark


def test_the_benchmark_report_names_the_flags_its_runs_were_trained_with(tmp_path):
    """``--report`` reads each run's config.json: a table of --no-prioritized runs must not say "defaults"."""
    import dataclasses

    benchmark = load_benchmark_script()
    for name, changes, expected in [("plain", {}, []), ("uniform", {"prioritized": False, "seed": 3}, ["--no-prioritized"]),
                                    ("no_double", {"double": False, "n_steps": 5}, ["--no-double", "--n-steps 5"])]:
        config = dataclasses.asdict(dqn.Config(task="cartpole-balance", **changes))
        folder = tmp_path / name
        folder.mkdir()
        (folder / "config.json").write_text(json.dumps(config, default=str))
        assert benchmark.non_default_flags(folder) == expected


def test_the_benchmark_random_baseline_acts_in_the_runs_bins(monkeypatch):
    """The random policy of the report's table must use the bins, head and action repeat its runs used."""
    benchmark = load_benchmark_script()
    built = []

    class OneStepEnv:  # stands in for the dm-control env: one step of reward 2
        def rollout(self, *args, **kwargs):
            return TensorDict({"next": {"reward": torch.full((1, 1), 2.0)}}, batch_size=[1])

    monkeypatch.setattr(benchmark.dqn, "make_training_env", lambda *args: built.append(args) or OneStepEnv())
    assert benchmark.random_return("cartpole-balance", {"action_bins": 5, "head": "joint", "action_repeat": 4},
                                   episodes=2) == 2.0
    assert built[-1][:4] == ("cartpole-balance", 4, "joint", 5)
    benchmark.random_return("cartpole-balance", {}, episodes=1)
    assert built[-1][1:4] == (dqn.Config.action_repeat, dqn.Config.head, dqn.Config.action_bins)


def test_the_actor_and_the_replay_draw_from_streams_of_their_own(tmp_path):
    """Seeded with the run's seed itself, the actor's generator would replay torch's global stream (which
    initialised the network) and the replay sampler's: each component gets a named stream instead."""
    config = dqn.parse_config(dqn.Config, [*TINY, "--seed", "5"])
    *_, policy, _ = dqn.build(config, config.seed)
    actor_state = policy[1].generator.get_state()
    replay_state = dqn.build_replay(config)._rng.get_state()
    same_seed = torch.Generator().manual_seed(5).get_state()
    assert not torch.equal(actor_state, same_seed) and not torch.equal(replay_state, same_seed)
    assert not torch.equal(actor_state, replay_state)
