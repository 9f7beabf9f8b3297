"""The dqn recipe: smoke runs of its variants, checkpoint and resume equal to an uninterrupted run,
Ctrl-C saves, NaN stops with the step and the key, bad flags."""

from __future__ import annotations

import json

import pytest
import torch
from tensordict import TensorDict

from components.data import REPLAY_FILES
from components.checks import NonFiniteError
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
    for name in ("config.json", "metrics.csv", "summary.json", "returns.png", "checkpoint/manifest.json",
                 "checkpoint/state.pt", *(f"checkpoint/replay/{part}" for part in REPLAY_FILES)):
        assert (tmp_path / "run" / name).is_file(), name
    assert not (tmp_path / "run" / "checkpoint.tmp").exists() and not (tmp_path / "run" / "checkpoint.old").exists()
    assert summary["head"] == ("joint" if "joint" in flags else "decoupled")
    # where the time went: collecting and updating, both measured, together within the run's wall time
    assert summary["collect_s"] > 0 and summary["update_s"] > 0
    assert summary["collect_s"] + summary["update_s"] <= summary["wall_time_s"]


def test_the_replay_memory_keeps_what_the_loss_reads_and_not_what_the_collector_writes_for_itself(tmp_path):
    """The stored keys are the loss's in_keys (and the trajectory ids of slices): the policy's action values,
    step counts and running returns stay out of the replay memory."""
    config = dqn.parse_config(dqn.Config, TINY + ["--out", str(tmp_path)])
    _, _, _, _, loss = dqn.build_agent(config, 0)
    keys = dqn.replay_keys(config, loss)
    assert ("next", "observation") in keys and ("collector", "traj_ids") in keys and ("next", "done") in keys
    assert "action_value" not in keys and "step_count" not in keys and ("next", "episode_reward") not in keys
    one_step = dqn.parse_config(dqn.Config, TINY + ["--n-steps", "1", "--out", str(tmp_path)])
    _, _, _, _, one_step_loss = dqn.build_agent(one_step, 0)
    assert ("collector", "traj_ids") not in dqn.replay_keys(one_step, one_step_loss)  # transitions, not slices
    retrace = dqn.parse_config(dqn.Config, TINY + ["--correction", "retrace", "--out", str(tmp_path)])
    _, _, _, _, retrace_loss = dqn.build_agent(retrace, 0)
    assert "action_log_prob" in dqn.replay_keys(retrace, retrace_loss)  # μ(a|s) for the importance ratios


def test_a_gymnasium_task_trains_with_the_default_flags_and_a_joint_head(tmp_path):
    """CartPole-v1 with nothing but --task (and a small budget): the action repeat defaults to 1 for gymnasium,
    and --head decoupled (the default) has nothing to decouple in a discrete action space: the summary, like the
    figure's title, names the joint head that trained."""
    summary = dqn.main(["--task", "CartPole-v1", "--frames", "300", "--learning-starts", "100", "--eval-every",
                        "300", "--eval-episodes", "1", "--no-progress", "--out", str(tmp_path / "cp")])
    assert summary["status"] == "finished" and summary["action_repeat"] == 1 and summary["env_steps"] == 300
    assert summary["head"] == "joint" and summary["greedy_return"] >= 8


def test_video_of_the_greedy_policy(tmp_path, capsys):
    from PIL import Image

    _run(tmp_path, "run", "--frames", "1000", "--video")
    gif = tmp_path / "run" / "greedy_policy.gif"
    assert gif.exists() and "video:" in capsys.readouterr().out
    with Image.open(gif) as image:
        assert image.n_frames > 10 and image.size == (320, 240)


def _state(folder):
    """The state.pt of a run folder's checkpoint, loaded as data only."""
    return torch.load(folder / "checkpoint" / "state.pt", weights_only=True)


@pytest.mark.parametrize("flags", [[], ["--no-prioritized"], ["--storage", "memmap"]])
def test_a_resumed_run_equals_an_uninterrupted_one(tmp_path, flags):
    """Stopped after two episodes and resumed for a third, the run ends with the very weights of one run
    of three episodes (the env's reset generators, the actor's and the buffer's generators, the global
    ones, the optimizer and the schedule all continue where they were), and its metrics.csv is the
    uninterrupted run's, row for row (the rows up to the checkpoint in their order, the losses of the
    gradient steps since the last episode carried over)."""
    whole = _run(tmp_path, "whole", "--frames", "3000", *flags)
    _run(tmp_path, "first", "--frames", "2000", "--checkpoint-every", "1000", *flags)
    resumed = _run(tmp_path, "second", "--frames", "3000", "--resume", str(tmp_path / "first"), *flags)
    for key in ("env_steps", "updates", "episodes", "greedy_return", "final_train_return", "evaluations"):
        assert resumed[key] == whole[key], key
    a, b = _state(tmp_path / "whole"), _state(tmp_path / "second")
    for name, value in a["loss"].items():
        torch.testing.assert_close(b["loss"][name], value, rtol=0, atol=0, msg=name)
    assert (tmp_path / "second" / "metrics.csv").read_text() == (tmp_path / "whole" / "metrics.csv").read_text()


def test_a_checkpoint_keeps_the_losses_since_the_last_logged_episode(tmp_path, monkeypatch):
    """Interrupted mid-episode, the checkpoint keeps the losses of the gradient steps since the last logged
    episode, which the next episode's row averages (the old code lost them; a resumed run's first loss
    then differed). The 25 updates due at the 100th agent step all come before the first episode ends."""
    calls = {"n": 0}
    real_update = dqn.update

    def interrupted_update(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 20:
            raise KeyboardInterrupt
        return real_update(*args, **kwargs)

    monkeypatch.setattr(dqn, "update", interrupted_update)
    with pytest.raises(KeyboardInterrupt):
        _run(tmp_path, "run", "--frames", "2000")
    assert len(_state(tmp_path / "run")["state"]["losses"]) == 19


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
    checkpoint = _state(tmp_path / "run")
    assert checkpoint["reason"] == "interrupted" and checkpoint["state"]["updates"] == 9
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["status"] == "interrupted"
    # the progress actually made (item 6), not 0 (no episode has ended yet)
    assert summary["updates"] == 9 and summary["agent_steps"] == checkpoint["state"]["agent_steps"] > 0
    assert summary["env_steps"] == 4 * summary["agent_steps"] and summary["episodes"] == 0
    monkeypatch.setattr(dqn, "update", real_update)
    resumed = _run(tmp_path, "again", "--frames", "1000", "--resume", str(tmp_path / "run"))
    assert resumed["status"] == "finished" and resumed["updates"] >= 9


def test_a_nan_stops_the_run_with_the_step_and_the_key(tmp_path, monkeypatch):
    real_forward = dqn.DeepQLoss.forward

    def poisoned(self, tensordict):
        out = real_forward(self, tensordict)
        if getattr(self, "_calls", 0) == 4:
            out["loss_td"] = out["loss_td"] * float("nan")
        self._calls = getattr(self, "_calls", 0) + 1
        return out

    monkeypatch.setattr(dqn.DeepQLoss, "forward", poisoned)
    with pytest.raises(NonFiniteError, match="'loss' at step 4") as error:
        _run(tmp_path, "run", "--frames", "1000")
    assert error.value.step == 4 and error.value.key == "loss"
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["status"] == "failed"
    # the progress made before the failure: 4 good updates, the steps collected up to the failing batch
    assert summary["updates"] == 4 and summary["agent_steps"] == 100 and summary["env_steps"] == 400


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


def test_resume_from_a_folder_without_a_checkpoint_says_so_before_making_a_folder(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match="no checkpoint/ there"):
        _run(tmp_path, "run", "--frames", "1000", "--resume", str(tmp_path / "empty"))
    with pytest.raises(SystemExit) as exit_info:  # not a folder at all: refused with the other flags
        _run(tmp_path, "run", "--frames", "1000", "--resume", str(tmp_path / "nonexistent"))
    assert exit_info.value.code == 2
    assert not (tmp_path / "run").exists()


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory):
    """A TINY run of 1000 env steps (one episode), to resume from."""
    folder = tmp_path_factory.mktemp("dqn") / "first"
    dqn.main([*TINY, "--out", str(folder), "--frames", "1000"])
    return folder


@pytest.mark.parametrize("flags, differences", [
    (["--task", "cartpole-swingup"], ["--task was 'cartpole-balance', now 'cartpole-swingup'"]),
    (["--hidden", "32", "--n-steps", "2"], ["--hidden was [16], now [32]", "--n-steps was 3, now 2",
                                            "--slice-len was 5, now 3"]),
    (["--no-prioritized", "--gamma", "0.9"], ["--gamma was 0.99, now 0.9", "--prioritized was True, now False"]),
])
def test_resume_refuses_another_experiment_listing_the_differences(tmp_path, finished_run, flags, differences):
    from components.io.checkpoint import ExperimentMismatchError

    with pytest.raises(ExperimentMismatchError) as error:
        _run(tmp_path, "run", "--frames", "2000", "--resume", str(finished_run), *flags)
    message = str(error.value)
    assert "\n" not in message and str(finished_run) in message
    for difference in differences:
        assert difference in message
    assert message.count(" was ") == len(differences)  # nothing else is listed
    assert not (tmp_path / "run").exists()


def test_resume_may_change_the_budget_flags(tmp_path, finished_run):
    summary = _run(tmp_path, "run", "--frames", "2000", "--resume", str(finished_run), "--eval-every", "500",
                   "--checkpoint-every", "700", "--threads", "1")
    assert summary["status"] == "finished" and summary["env_steps"] == 2000


def test_resume_with_a_budget_already_reached_says_so_and_trains_nothing(tmp_path, finished_run, capsys):
    summary = _run(tmp_path, "run", "--frames", "800", "--resume", str(finished_run))
    assert summary["status"] == "budget_reached" and summary["env_steps"] == 1000
    assert "--frames 800: already reached" in capsys.readouterr().out
    assert not (tmp_path / "run").exists()


def test_the_checkpoint_loads_as_data_only(finished_run):
    """Everything in state.pt (weights, optimizer, actor, collector, random generators as tensors, the env's
    reset generators) loads with weights_only=True."""
    checkpoint = _state(finished_run)
    assert {"loss", "actor", "optimizer", "collector", "random", "env_reset_states", "state"} <= set(checkpoint)
    assert checkpoint["random"]["numpy"]["keys"].dtype == torch.int64
    assert checkpoint["random"]["torch"].dtype == torch.uint8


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


@pytest.mark.xdist_group("worker_processes")
@pytest.mark.parametrize("kind", ["multi", "ray"])
def test_dqn_runs_with_worker_processes(tmp_path, kind, shut_down_ray):
    _needs(kind)
    summary = _run(tmp_path, "run", "--frames", "2000", "--collector", kind, "--workers", "2")
    assert summary["status"] == "finished" and summary["env_steps"] == 2000 and summary["updates"] > 0
    assert summary["episodes"] == 2  # 250 agent steps per worker: each finishes one episode


@pytest.mark.xdist_group("worker_processes")
@pytest.mark.parametrize("kind", ["multi", "ray"])
def test_worker_collectors_get_the_trained_weights_and_their_slices_stay_consecutive(kind, shut_down_ray):
    """Multi-process and Ray collectors (a local Ray instance): batches [workers, T], the workers act with
    the weights sent by sync_weights, and slices sampled from the flattened batches are consecutive steps."""
    _needs(kind)
    from components.data import make_replay_buffer, sample_slices
    from components.loops.collection import flat_batch, make_collector, sync_weights

    make_agent_env, _, network, policy, _ = dqn.build_agent(dqn.Config(hidden=(8,), action_repeat=4, collector=kind), 0)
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
    *_, policy, _ = dqn.build_agent(config, config.seed)
    actor_state = policy[1].generator.get_state()
    replay_state = dqn.build_replay(config)._rng.get_state()
    same_seed = torch.Generator().manual_seed(5).get_state()
    assert not torch.equal(actor_state, same_seed) and not torch.equal(replay_state, same_seed)
    assert not torch.equal(actor_state, replay_state)
