"""Checkpoints (components/io/checkpoint.py): loaded as data only (planted pickles never run), written
as one unit, verified against their manifest on load (truncated, empty, random, missing, added, mixed
files), the previous one used when a save was cut short, and the experiment checks of --resume."""

from __future__ import annotations

import json
import pickle
import random
import shutil

import numpy as np
import pytest
import torch

from components.io.checkpoint import (
    CheckpointError,
    ExperimentMismatchError,
    check_same_experiment,
    experiment_differences,
    open_checkpoint,
    random_states_to_tensors,
    tensors_to_random_states,
)
from components.loops.seeding import global_random_states, restore_global_random_states
from recipes import dqn

TINY = ["--task", "cartpole-balance", "--action-repeat", "4", "--hidden", "16", "--batch-size", "32",
        "--buffer-size", "5000", "--learning-starts", "100", "--updates-per-step", "0.25", "--eval-every", "1000",
        "--eval-episodes", "1", "--no-progress"]


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """Two finished TINY runs of the same experiment: 1000 env steps (250 agent steps) and 2000."""
    root = tmp_path_factory.mktemp("runs")
    for name, frames in (("short", "1000"), ("long", "2000")):
        dqn.main([*TINY, "--out", str(root / name), "--frames", frames])
    return root


@pytest.fixture
def run(runs, tmp_path):
    """A copy of the short run, free to damage."""
    return shutil.copytree(runs / "short", tmp_path / "run")


def _fix_sizes(folder):
    """Rewrite the manifest's file sizes to what is on disk (what a careless or hostile edit would do)."""
    manifest = json.loads((folder / "manifest.json").read_text())
    manifest["files"] = {name: (folder / name).stat().st_size for name in manifest["files"]}
    (folder / "manifest.json").write_text(json.dumps(manifest))


class Payload:
    """Unpickling this creates a marker file: what a planted pickle could do instead."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


def test_a_checkpoint_opens_and_names_its_progress(run):
    checkpoint = open_checkpoint(run)
    assert checkpoint.path == run / "checkpoint"
    assert checkpoint.manifest["agent_steps"] == checkpoint.state["agent_steps"] == 250
    assert checkpoint.manifest["transitions"] == 250 and checkpoint.manifest["reason"] == "finished"


@pytest.mark.parametrize("damage, message", [
    (lambda f: f.write_bytes(f.read_bytes()[:1000]), "has 1000 bytes"),                        # truncated
    (lambda f: f.write_bytes(b""), "has 0 bytes"),                                             # empty
])
def test_a_truncated_or_empty_state_file_is_refused(run, damage, message):
    damage(run / "checkpoint" / "state.pt")
    with pytest.raises(CheckpointError, match=message) as error:
        open_checkpoint(run)
    assert "state.pt" in str(error.value) and "\n" not in str(error.value)


@pytest.mark.parametrize("name", ["state.pt", "replay/transitions.pt", "replay/sampler.pt"])
def test_random_bytes_of_the_right_size_are_refused(run, name):
    path = run / "checkpoint" / name
    path.write_bytes(random.Random(0).randbytes(path.stat().st_size))
    with pytest.raises(CheckpointError, match="cannot be read as plain data") as error:
        open_checkpoint(run)
    assert name.split("/")[-1] in str(error.value)


@pytest.mark.parametrize("name", ["replay/sampler.pt", "replay/replay.json", "manifest.json"])
def test_a_missing_part_is_refused(run, name):
    (run / "checkpoint" / name).unlink()
    with pytest.raises(CheckpointError, match="missing") as error:
        open_checkpoint(run)
    assert name.split("/")[-1] in str(error.value)


def test_a_missing_replay_folder_is_refused(run):
    shutil.rmtree(run / "checkpoint" / "replay")
    with pytest.raises(CheckpointError, match="replay.* is missing"):
        open_checkpoint(run)


def test_a_replay_of_another_moment_is_refused_even_with_matching_sizes(run, runs):
    """A replay of 500 transitions beside a state at agent step 250 (the old layout accepted that silently):
    state and replay must be one checkpoint."""
    shutil.rmtree(run / "checkpoint" / "replay")
    shutil.copytree(runs / "long" / "checkpoint" / "replay", run / "checkpoint" / "replay")
    with pytest.raises(CheckpointError, match="bytes"):  # the manifest's sizes catch it first
        open_checkpoint(run)
    _fix_sizes(run / "checkpoint")
    with pytest.raises(CheckpointError, match="holds 500 transitions .* not one checkpoint"):
        open_checkpoint(run)


def test_a_save_cut_short_keeps_the_previous_pair(tmp_path, monkeypatch):
    """A crash while the second checkpoint is written (its replay already on disk) leaves the first,
    complete checkpoint in place: the replay is never newer than the state."""
    real_save = torch.save
    saves = {"state": 0}

    def failing_save(obj, file, *args, **kwargs):
        if str(file).endswith("state.pt"):
            saves["state"] += 1
            if saves["state"] == 2:
                raise OSError("No space left on device")
        return real_save(obj, file, *args, **kwargs)

    monkeypatch.setattr(torch, "save", failing_save)
    with pytest.raises(OSError, match="No space"):
        dqn.main([*TINY, "--out", str(tmp_path / "run"), "--frames", "2000", "--checkpoint-every", "1000"])
    monkeypatch.setattr(torch, "save", real_save)
    assert (tmp_path / "run" / "checkpoint.tmp" / "replay" / "transitions.pt").exists()  # the newer replay
    checkpoint = open_checkpoint(tmp_path / "run")
    assert checkpoint.path.name == "checkpoint"
    assert checkpoint.state["agent_steps"] == checkpoint.manifest["transitions"] == 250


def test_leftover_tmp_and_old_folders_beside_a_complete_checkpoint_are_ignored(run, recwarn):
    shutil.copytree(run / "checkpoint", run / "checkpoint.tmp")
    (run / "checkpoint.tmp" / "manifest.json").unlink()      # an incomplete save
    shutil.copytree(run / "checkpoint", run / "checkpoint.old")
    (run / "checkpoint.old" / "state.pt").write_bytes(b"")   # whatever it holds, the newest is used
    assert open_checkpoint(run).path == run / "checkpoint"
    assert not [w for w in recwarn if "checkpoint" in str(w.message)]


def test_a_crash_between_the_renames_falls_back_to_the_previous_checkpoint_with_a_warning(run):
    """checkpoint/ was renamed to checkpoint.old/, checkpoint.tmp/ not yet to checkpoint/."""
    (run / "checkpoint").rename(run / "checkpoint.old")
    shutil.copytree(run / "checkpoint.old", run / "checkpoint.tmp")
    with pytest.warns(UserWarning, match="using the previous complete one, checkpoint.old/"):
        checkpoint = open_checkpoint(run)
    assert checkpoint.path == run / "checkpoint.old"


def test_a_corrupt_newest_checkpoint_falls_back_to_a_complete_previous_one(run):
    shutil.copytree(run / "checkpoint", run / "checkpoint.old")
    (run / "checkpoint" / "state.pt").write_bytes(b"")
    with pytest.warns(UserWarning, match="newest checkpoint is unusable .*state.pt"):
        assert open_checkpoint(run).path == run / "checkpoint.old"


def test_when_no_checkpoint_is_usable_one_line_says_what_where_and_what_to_do(run):
    shutil.copytree(run / "checkpoint", run / "checkpoint.old")
    (run / "checkpoint" / "state.pt").write_bytes(b"")
    (run / "checkpoint.old" / "replay" / "sampler.pt").unlink()
    with pytest.raises(CheckpointError) as error:
        open_checkpoint(run)
    message = str(error.value)
    assert "\n" not in message and message.startswith(f"--resume {run}:")
    assert "state.pt" in message and "sampler.pt" in message and "start a new run" in message


@pytest.mark.parametrize("writer", ["pickle", "torch.save"])
def test_a_planted_pickle_as_the_state_file_does_not_run(run, tmp_path, writer):
    marker = tmp_path / "pwned"
    state = run / "checkpoint" / "state.pt"
    if writer == "pickle":
        state.write_bytes(pickle.dumps(Payload(marker)))
    else:
        torch.save({"state": {"agent_steps": 250}, "loss": Payload(marker)}, state)
    _fix_sizes(run / "checkpoint")
    with pytest.raises(CheckpointError, match="state.pt cannot be read as plain data"):
        open_checkpoint(run)
    assert not marker.exists()


def test_a_planted_pickle_in_the_replay_folder_does_not_run(run, tmp_path):
    """TorchRL's buffer.loads unpickled replay/prefetch.pkl; a file the manifest does not list is refused."""
    marker = tmp_path / "pwned"
    (run / "checkpoint" / "replay" / "prefetch.pkl").write_bytes(pickle.dumps(Payload(marker)))
    with pytest.raises(CheckpointError, match="prefetch.pkl does not belong to the checkpoint"):
        open_checkpoint(run)
    assert not marker.exists()


def test_a_pickled_checkpoint_of_the_old_layout_is_not_loaded(tmp_path, capsys):
    """A folder with the old checkpoint.pt (a pickle) and replay/prefetch.pkl: refused, nothing runs, and the
    recipe stops before it makes a run folder."""
    folder = tmp_path / "old"
    (folder / "replay").mkdir(parents=True)
    marker = tmp_path / "pwned"
    torch.save({"state": Payload(marker)}, folder / "checkpoint.pt")
    (folder / "replay" / "prefetch.pkl").write_bytes(pickle.dumps(Payload(marker)))
    with pytest.raises(CheckpointError, match="checkpoint.pt was written by an older version .* pickle"):
        dqn.main([*TINY, "--out", str(tmp_path / "new"), "--frames", "2000", "--resume", str(folder)])
    assert not marker.exists() and not (tmp_path / "new").exists()


def test_a_planted_pickle_is_refused_by_the_recipe_before_it_makes_a_folder(run, tmp_path):
    marker = tmp_path / "pwned"
    (run / "checkpoint" / "state.pt").write_bytes(pickle.dumps(Payload(marker)))
    _fix_sizes(run / "checkpoint")
    with pytest.raises(CheckpointError, match="state.pt"):
        dqn.main([*TINY, "--out", str(tmp_path / "new"), "--frames", "2000", "--resume", str(run)])
    assert not marker.exists() and not (tmp_path / "new").exists()


def test_random_generator_states_round_trip_as_tensors():
    random.seed(1), np.random.seed(2), torch.manual_seed(3)
    np.random.normal()  # NumPy's cached Gaussian is part of its state
    saved = random_states_to_tensors(global_random_states())
    buffer = __import__("io").BytesIO()
    torch.save(saved, buffer)
    buffer.seek(0)
    loaded = torch.load(buffer, weights_only=True)
    expected = (random.random(), np.random.normal(), torch.rand(()).item())
    restore_global_random_states(tensors_to_random_states(loaded))
    assert (random.random(), np.random.normal(), torch.rand(()).item()) == expected


def test_experiment_differences_skip_runtime_and_budget_flags_and_name_absent_ones():
    saved = {"task": "a", "hidden": [16], "frames": 10, "out": "x", "progress": True, "old_flag": 1}
    new = {"task": "a", "hidden": (32,), "frames": 99, "out": "y", "progress": False, "new_flag": 2}
    assert experiment_differences(saved, new, may_differ=["frames"]) == [
        ("hidden", [16], [32]), ("new_flag", "(absent)", 2), ("old_flag", 1, "(absent)")]


def test_check_same_experiment_lists_every_difference_in_one_line(tmp_path):
    (tmp_path / "config.json").write_text(json.dumps({"task": "a", "gamma": 0.99, "seed": 0}))
    check_same_experiment(tmp_path, {"task": "a", "gamma": 0.99, "seed": 0})
    with pytest.raises(ExperimentMismatchError) as error:
        check_same_experiment(tmp_path, {"task": "b", "gamma": 0.9, "seed": 0})
    assert str(error.value) == (f"--resume {tmp_path}: a different experiment (--gamma was 0.99, now 0.9; --task was "
                                f"'a', now 'b'); resume with the saved values or start a new run")
    with pytest.raises(CheckpointError, match="cannot read its config.json"):
        check_same_experiment(tmp_path / "nowhere", {})
