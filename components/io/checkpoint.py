"""Checkpoints of a deep training run (off-policy with its replay, or on-policy): written as one unit, loaded as data, resumed only into the same experiment.

A run's state is more than its weights: the optimizer's moments, the target network, the exploration
schedule and the actor's generator, the replay buffer with its sampler, the collector's counters, the
global random generators, and the env. :func:`save_training` writes all of it into one folder of the run
folder; :func:`open_checkpoint` finds and verifies it, :func:`load_training` puts it back into freshly
built parts, and :func:`check_same_experiment` refuses to continue a run under a different config.

Layout (inside the run folder; ``config.json``, ``metrics.csv`` and the figures stay beside it)::

    checkpoint/               the newest complete checkpoint
        manifest.json         format version, reason, agent steps, transitions stored, metrics rows,
                              and the size of every other file in the folder
        state.pt              weights, optimizer, actor, collector, random generators, the loop's state
        replay/               the replay buffer (components.data.save_replay): replay.json,
                              transitions.pt (only the filled part), sampler.pt (priorities, generator)
    checkpoint.tmp/           a checkpoint being written (ignored when loading, removed by the next save)
    checkpoint.old/           the previous checkpoint, kept until the new one is in place

A save writes ``checkpoint.tmp/`` completely (the manifest last), renames ``checkpoint/`` to
``checkpoint.old/``, renames ``checkpoint.tmp/`` to ``checkpoint/`` and only then removes
``checkpoint.old/``. Each rename is atomic, so at every moment one complete, consistent pair of state and
replay exists: the replay can never be newer than the state. On load, the manifest is checked against
the files (every file listed, none missing, none added, each of its size; every ``.pt`` file readable
with ``weights_only=True``; the transitions and steps it names are those of the state and replay). If ``checkpoint/`` is missing or fails the check and
``checkpoint.old/`` passes it (a crash during a save), that one is used with a warning; otherwise a
:class:`CheckpointError` says what is wrong, where, and what to do.

Saved files are data, never code: ``state.pt`` and the replay's ``.pt`` files hold only tensors, numbers,
strings, lists and dicts and are read with ``torch.load(weights_only=True)``; the random generators'
states are stored as tensors (:func:`random_states_to_tensors`). A planted pickle is refused, not run.

The env is the subtle part. A TorchRL collector resets its env when an episode ends, inside the step that
ended it, so a checkpoint taken at an episode end has already drawn the next episode's start. The kit's
dm-control env remembers its reset generator's state from *before* each reset
(:meth:`~components.envs.DMControl.reset_random_states`): restored, followed by ``collector.reset()``, it
draws the very same start. With that, a run stopped at an episode end and resumed is the uninterrupted
run, weight for weight (``tests/test_dqn_recipe.py``). Envs without it (gymnasium tasks, worker
processes) start a fresh episode on resume.
"""

from __future__ import annotations

import csv
import dataclasses
import itertools
import json
import os
import pathlib
import shutil
import warnings
from collections.abc import Iterable, Mapping

import numpy as np
import torch
from torchrl.collectors import Collector
from torchrl.envs import TransformedEnv

from components.data.replay import load_replay, read_replay_meta, save_replay
from components.loops.collection import sync_weights
from components.io.rundir import json_text, to_jsonable
from components.loops.seeding import global_random_states, restore_global_random_states

__all__ = ["save_training", "open_checkpoint", "Checkpoint", "load_training", "check_same_experiment", "experiment_differences",
           "saved_config", "check_resume", "copy_saved_metrics", "random_states_to_tensors", "tensors_to_random_states", "CheckpointError",
           "ExperimentMismatchError", "CHECKPOINT_DIR", "FORMAT_VERSION", "RUNTIME_FLAGS"]

CHECKPOINT_DIR = "checkpoint"
FORMAT_VERSION = 1
MANIFEST = "manifest.json"
STATE_FILE = "state.pt"
LEGACY_FILE = "checkpoint.pt"  # the pickled checkpoints of kit versions before format 1

RUNTIME_FLAGS = frozenset({"out", "resume", "progress", "threads", "debug", "logger", "video", "preset", "device"})
"""Flags of every recipe that say where and how a run shows its progress, or where it computes, not what it
computes: a resumed run may change them (a run saved on a GPU resumes on the CPU). A recipe adds its own budget flags (``--frames``, evaluation and checkpoint cadence).
(``--preset`` only names flags; the values it set are compared one by one.)"""


class CheckpointError(RuntimeError):
    """A checkpoint that cannot be used: corrupt, incomplete, of another format, or not the experiment."""


class ExperimentMismatchError(CheckpointError, ValueError):
    """``--resume`` with flags that define a different experiment than the saved run's."""


# --- random generators as tensors --------------------------------------------------------------------


def _numpy_state_to_tensors(state) -> dict:
    name, keys, pos, has_gauss, cached = state
    return {"name": str(name), "keys": torch.from_numpy(np.asarray(keys, dtype=np.int64)), "pos": int(pos),
            "has_gauss": int(has_gauss), "cached_gaussian": float(cached)}


def _tensors_to_numpy_state(state: dict) -> tuple:
    return (state["name"], state["keys"].numpy().astype(np.uint32), state["pos"], state["has_gauss"],
            state["cached_gaussian"])


def random_states_to_tensors(states: dict) -> dict:
    """What :func:`~components.loops.seeding.global_random_states` returns, as plain data and tensors.

    Python's state is a tuple of 625 ints and NumPy's holds an array: neither loads with
    ``torch.load(weights_only=True)`` as it is. Undo with :func:`tensors_to_random_states`.
    """
    version, words, gauss = states["python"]
    return {"python": {"version": int(version), "words": torch.tensor(words, dtype=torch.int64), "gauss": gauss},
            "numpy": _numpy_state_to_tensors(states["numpy"]), "torch": states["torch"].clone()}


def tensors_to_random_states(states: dict) -> dict:
    """The inverse of :func:`random_states_to_tensors` (for ``restore_global_random_states``)."""
    python = states["python"]
    return {"python": (python["version"], tuple(python["words"].tolist()), python["gauss"]),
            "numpy": _tensors_to_numpy_state(states["numpy"]), "torch": states["torch"]}


# --- the env's reset generators ------------------------------------------------------------------


def _base(env):
    return env.base_env if isinstance(env, TransformedEnv) else env


def _reset_states(collector):
    """What reproduces the last reset of a single collector's dm-control env (as tensors), or ``None``."""
    base = _base(collector.env) if isinstance(collector, Collector) else None
    if not hasattr(base, "reset_random_states"):
        return None
    return [_numpy_state_to_tensors(state) for state in base.reset_random_states()]


# --- writing ----------------------------------------------------------------------------------------


def _fsync(path: pathlib.Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _file_sizes(folder: pathlib.Path) -> dict[str, int]:
    """Every file under ``folder`` but the manifest, by its path relative to ``folder`` (``/``-separated)."""
    return {path.relative_to(folder).as_posix(): path.stat().st_size
            for path in sorted(folder.rglob("*")) if path.is_file() and path.name != MANIFEST}


def _siblings(run_path: pathlib.Path) -> tuple[pathlib.Path, pathlib.Path, pathlib.Path]:
    final = pathlib.Path(run_path) / CHECKPOINT_DIR
    return final, final.with_name(final.name + ".tmp"), final.with_name(final.name + ".old")


def save_training(run, *, state: dict, loss, actor, optimizer, buffer, collector, reason: str,
                  extra: dict | None = None) -> pathlib.Path:
    """Write the run's whole training state into ``run.path / "checkpoint"`` as one unit (see the module).

    Args:
        run: the :class:`~components.io.RunDir`.
        state: the loop's own counters and histories: plain data (numbers, strings, lists, dicts, tensors).
            Its ``agent_steps`` and ``metrics_rows`` (if present) go into the manifest too.
        loss: the loss module (online and target parameters).
        actor: the exploring actor (its schedule and generator are in its ``state_dict``).
        optimizer, buffer, collector: as built by the recipe; ``buffer`` None for an on-policy run (no replay).
        reason: why (``"periodic"``, ``"finished"``, ``"interrupted"``), stored with it.
        extra: more state of the recipe's own (plain data and tensors, e.g. observation-normalisation
            statistics), returned by :func:`load_training` as ``checkpoint.payload["extra"]``.

    Returns:
        the checkpoint folder.
    """
    final, tmp, old = _siblings(run.path)
    shutil.rmtree(tmp, ignore_errors=True)  # a save that crashed earlier
    tmp.mkdir()
    if buffer is not None:
        save_replay(buffer, tmp / "replay")
    payload = {"state": state, "loss": loss.state_dict(), "actor": actor.state_dict(),
               "optimizer": optimizer.state_dict(), "collector": collector.state_dict(),
               "env_reset_states": _reset_states(collector), "random": random_states_to_tensors(global_random_states()),
               "reason": reason, "extra": extra or {}}
    torch.save(payload, tmp / STATE_FILE)
    manifest = {"format": "rl-lecture-kit checkpoint", "version": FORMAT_VERSION, "reason": reason,
                "agent_steps": state.get("agent_steps"), "transitions": len(buffer) if buffer is not None else None,
                "metrics_rows": state.get("metrics_rows"), "files": _file_sizes(tmp)}
    for name in manifest["files"]:
        _fsync(tmp / name)
    (tmp / MANIFEST).write_text(json_text(manifest))  # the run folder's JSON rules: never NaN
    _fsync(tmp / MANIFEST)
    if final.exists():
        shutil.rmtree(old, ignore_errors=True)
        final.rename(old)
    tmp.rename(final)
    _fsync(final.parent)
    shutil.rmtree(old, ignore_errors=True)
    return final


# --- reading ----------------------------------------------------------------------------------------


@dataclasses.dataclass
class Checkpoint:
    """A verified checkpoint: its folder, its manifest, and the loaded ``state.pt``."""

    path: pathlib.Path
    manifest: dict
    payload: dict

    @property
    def state(self) -> dict:
        """The loop's state as it was saved."""
        return self.payload["state"]


def _leaves(data):
    if isinstance(data, dict):
        for value in data.values():
            yield from _leaves(value)
    else:
        yield data


def _read(file: pathlib.Path, read):
    """``read(file)``, any error (a torch.load that refuses a pickle, bad JSON) as one CheckpointError line."""
    try:
        return read(file)
    except Exception as error:
        first_line = str(error).strip().splitlines()[0] if str(error).strip() else ""
        raise CheckpointError(f"{file} cannot be read as plain data ({type(error).__name__}: {first_line[:200]}); "
                              f"nothing in it was run") from None


def _verify(path: pathlib.Path) -> Checkpoint:
    """Check one checkpoint folder against its manifest and load its state; raise CheckpointError if it fails."""
    manifest_path = path / MANIFEST
    if not manifest_path.is_file():
        raise CheckpointError(f"{manifest_path} is missing (the checkpoint was not completely written)")
    try:
        manifest = json.loads(manifest_path.read_text())
        files, version = manifest["files"], manifest["version"]
    except (ValueError, KeyError, TypeError, UnicodeDecodeError) as error:
        raise CheckpointError(f"{manifest_path} is not a checkpoint manifest ({error})") from None
    if version != FORMAT_VERSION:
        raise CheckpointError(f"{manifest_path}: format version {version!r}, this kit reads version {FORMAT_VERSION}")
    present = _file_sizes(path)
    for name in sorted(set(files) | set(present)):
        if name not in present:
            raise CheckpointError(f"{path / name} is missing (listed in {MANIFEST})")
        if name not in files:
            raise CheckpointError(f"{path / name} does not belong to the checkpoint (not in {MANIFEST}); "
                                  f"it is not loaded: remove it, or resume from another checkpoint")
        if present[name] != files[name]:
            raise CheckpointError(f"{path / name} has {present[name]} bytes, {MANIFEST} says {files[name]} "
                                  f"(truncated or overwritten)")
    # onto the CPU, whatever device saved it: load_state_dict then copies each tensor to its module's device
    payload = _read(path / STATE_FILE, lambda file: torch.load(file, weights_only=True, map_location="cpu"))
    if manifest.get("transitions") is None:  # an on-policy run: no replay was saved
        replay = {"stored": None}
    else:
        replay = _read(path / "replay" / "replay.json", lambda file: read_replay_meta(file.parent))
    if not isinstance(replay, dict):
        raise CheckpointError(f"{path / 'replay' / 'replay.json'} does not describe a replay buffer")
    for name in files:  # the replay's tensor files: readable as data (memory-mapped, so not read twice)
        if name.endswith(".pt") and name != STATE_FILE:
            data = _read(path / name, lambda file: torch.load(file, weights_only=True, mmap=True))
            if name.endswith("transitions.pt") and any(
                    not isinstance(leaf, torch.Tensor) or leaf.ndim == 0 or len(leaf) != replay.get("stored")
                    for leaf in _leaves(data)):
                raise CheckpointError(f"{path / name} does not hold the {replay.get('stored')} transitions "
                                      f"replay.json names")
    if not isinstance(payload, dict) or "state" not in payload:
        raise CheckpointError(f"{path / STATE_FILE} is not a training checkpoint")
    state = payload["state"]
    if replay.get("stored") != manifest.get("transitions") or state.get("agent_steps") != manifest.get("agent_steps"):
        raise CheckpointError(f"{path}: the replay holds {replay.get('stored')} transitions and the state is at agent "
                              f"step {state.get('agent_steps')}, but {MANIFEST} says {manifest.get('transitions')} "
                              f"and {manifest.get('agent_steps')}: state and replay are not one checkpoint")
    return Checkpoint(path, manifest, payload)


def open_checkpoint(folder, flag: str = "--resume") -> Checkpoint:
    """The newest complete checkpoint of the run folder ``folder``, verified and loaded.

    Uses ``checkpoint/``; if that is missing or fails its check, ``checkpoint.old/`` (a save was
    interrupted) with a warning.

    Raises:
        FileNotFoundError: ``folder`` does not exist or holds no checkpoint.
        CheckpointError: the checkpoint is corrupt or incomplete, or is the pickled ``checkpoint.pt`` of
            an older kit version (not loaded: unpickling can run code).
    """
    folder = pathlib.Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(f"{flag} {folder}: no such folder (give the folder of an earlier run)")
    final, _, old = _siblings(folder)
    if not final.exists() and not old.exists():
        if (folder / LEGACY_FILE).exists():
            raise CheckpointError(f"{flag} {folder}: its {LEGACY_FILE} was written by an older version of the kit as a "
                                  f"pickle, which is not loaded (unpickling can run code); start a new run")
        raise FileNotFoundError(f"{flag} {folder}: no {CHECKPOINT_DIR}/ there (a run writes one at its checkpoints, "
                                f"at its end and on Ctrl-C)")
    errors = [] if final.exists() else [f"{final} is missing: a save was interrupted"]
    for candidate in (final, old):
        if not candidate.exists():
            continue
        try:
            checkpoint = _verify(candidate)
        except CheckpointError as error:
            errors.append(str(error))
            continue
        if errors:
            warnings.warn(f"{flag} {folder}: the newest checkpoint is unusable ({errors[0]}); using the previous "
                          f"complete one, {candidate.name}/, at agent step {checkpoint.manifest['agent_steps']}",
                          stacklevel=2)
        return checkpoint
    raise CheckpointError(f"{flag} {folder}: {errors[0]}" + (f"; and {errors[1]}" if len(errors) > 1 else "")
                          + "; resume from another run folder or start a new run")


def load_training(checkpoint: Checkpoint, *, loss, actor, optimizer, buffer, collector) -> dict:
    """Load a checkpoint from :func:`open_checkpoint` into the parts (built as for a new run, the buffer empty;
    None for an on-policy run); returns the saved loop ``state`` (the recipe's ``extra`` state is
    ``checkpoint.payload["extra"]``)."""
    payload = checkpoint.payload
    if (buffer is None) != (checkpoint.manifest.get("transitions") is None):
        raise CheckpointError(f"{checkpoint.path}: the checkpoint {'has no' if buffer is not None else 'has a'} replay "
                              f"buffer, the run to resume {'has one' if buffer is not None else 'has none'}")
    loss.load_state_dict(payload["loss"])
    actor.load_state_dict(payload["actor"])
    optimizer.load_state_dict(payload["optimizer"])
    if buffer is not None:
        load_replay(buffer, checkpoint.path / "replay")
    collector.load_state_dict(payload["collector"])
    if payload["env_reset_states"] is not None:  # the next episode starts as it did after the checkpoint
        _base(collector.env).set_reset_random_states([_tensors_to_numpy_state(s) for s in payload["env_reset_states"]])
    collector.reset()
    sync_weights(collector)
    restore_global_random_states(tensors_to_random_states(payload["random"]))
    return payload["state"]


def check_resume(config, recipe: str, *, may_differ: Iterable[str], env_steps_per_agent_step: int = 1):
    """``--resume``, checked before a new run folder is made: ``(checkpoint, None)`` to continue from, or
    ``(None, summary)`` when the run already holds ``--frames`` env steps (it says so; nothing to train), or
    ``(None, None)`` without ``--resume``.

    Raises:
        FileNotFoundError, CheckpointError: those of :func:`open_checkpoint`.
        ExperimentMismatchError: flags other than ``may_differ`` (and the runtime flags) differ.
    """
    if config.resume is None:
        return None, None
    checkpoint = open_checkpoint(config.resume)
    check_same_experiment(config.resume, config, may_differ=may_differ)
    done = checkpoint.manifest["agent_steps"] * env_steps_per_agent_step
    if done >= config.frames:
        print(f"--frames {config.frames}: already reached, {config.resume} holds {done} env steps; nothing to "
              f"do (give a larger --frames to continue)")
        return None, {"recipe": recipe, "status": "budget_reached", "env_steps": done, "resume": str(config.resume)}
    return checkpoint, None


def copy_saved_metrics(checkpoint: Checkpoint, run, rows: int) -> None:
    """Copy the first ``rows`` rows of the checkpointed run's ``metrics.csv`` into ``run`` (a resumed run's folder
    holds the whole run, in the order it was logged), each cell as the number it was logged as.

    Raises:
        CheckpointError: the saved run's metrics.csv cannot be read or has fewer rows than the checkpoint names.
    """
    try:
        with open(checkpoint.path.parent / "metrics.csv", newline="", encoding="utf-8") as file:
            saved = list(itertools.islice(csv.DictReader(file), rows))
    except OSError as error:
        raise CheckpointError(f"--resume {checkpoint.path.parent}: cannot read its metrics.csv ({error.strerror}); "
                              f"the resumed run would lack the history") from None
    if len(saved) < rows:
        raise CheckpointError(f"--resume {checkpoint.path.parent}: metrics.csv has {len(saved)} rows, the checkpoint "
                              f"was saved after {rows}; the run's history is incomplete")
    for row in saved:
        run.log(**{key: _number(text) for key, text in row.items() if text != ""})


def _number(text: str):
    """A metrics.csv cell as the number it was logged as (the csv module wrote ``str(value)``, which this
    reads back exactly), so that a copied row is written as it was and reaches --logger as a number."""
    for kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            pass
    return text


# --- the same experiment ----------------------------------------------------------------------------


def saved_config(folder, flag: str = "--resume") -> dict:
    """The ``config.json`` of a run folder, as a dict.

    Raises:
        CheckpointError: it is missing or not a JSON object.
    """
    path = pathlib.Path(folder) / "config.json"
    try:
        config = json.loads(path.read_text())
    except (OSError, ValueError) as error:
        raise CheckpointError(f"{flag} {folder}: cannot read its config.json ({type(error).__name__}); the run's "
                              f"flags are needed to check that the resumed run is the same experiment") from None
    if not isinstance(config, dict):
        raise CheckpointError(f"{flag} {folder}: config.json does not hold a config")
    return config


_ABSENT = "(absent)"


def experiment_differences(saved: Mapping, new, may_differ: Iterable[str] = ()) -> list[tuple[str, object, object]]:
    """The flags in which config ``new`` (a dataclass or a dict) defines another experiment than ``saved``.

    Every field counts except :data:`RUNTIME_FLAGS` and ``may_differ``; values are compared as
    ``config.json`` holds them (tuples as lists, paths as strings). Returns ``(field, saved, new)`` triples,
    ``"(absent)"`` for a field one of them lacks.
    """
    new = to_jsonable(new)
    skip = RUNTIME_FLAGS | set(may_differ)
    return [(name, saved.get(name, _ABSENT), new.get(name, _ABSENT)) for name in sorted(set(saved) | set(new))
            if name not in skip and saved.get(name, _ABSENT) != new.get(name, _ABSENT)]


def _flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def check_same_experiment(folder, config, may_differ: Iterable[str] = (), flag: str = "--resume") -> None:
    """Refuse to resume the run in ``folder`` under a ``config`` that defines another experiment.

    Args:
        folder: the run folder being resumed (its ``config.json`` is read).
        config: the new run's config.
        may_differ: the recipe's budget flags (field names) that a resumed run may change, besides
            :data:`RUNTIME_FLAGS`.

    Raises:
        ExperimentMismatchError: listing every differing flag with its saved and its new value.
    """
    differences = experiment_differences(saved_config(folder, flag), config, may_differ)
    if differences:
        listed = "; ".join(f"{_flag(name)} was {saved!r}, now {new!r}" for name, saved, new in differences)
        raise ExperimentMismatchError(f"{flag} {folder}: a different experiment ({listed}); resume with the saved "
                                      f"values or start a new run")
