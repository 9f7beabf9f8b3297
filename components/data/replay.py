"""Experience replay on ``torchrl.data``: uniform or prioritized, in memory or memory-mapped, transitions or slices.

Lecture notes 001 and 004 ("Deep Q-learning"): store every transition ``(s, a, r, s')`` in a replay memory
and learn from mini-batches sampled from it, which breaks the correlation of consecutive steps and reuses
each experience many times (Lin 1992; Mnih et al. 2015). :func:`make_replay_buffer` assembles TorchRL's
parts for the three uses of the kit's deep agents:

* **transitions** (``slice_len=None``): a batch ``[batch_size]`` of single steps, for one-step targets;
* **slices** (``slice_len=L``): ``[batch_size // L, L]`` runs of ``L`` consecutive steps of one episode
  (time last, as a rollout), for n-step, Q(λ) and Retrace targets computed at update time with the
  *current* target network (:class:`~components.objectives.DeepQLoss`). Slices never cross an episode
  boundary (TorchRL's :class:`~torchrl.data.SliceSampler` with ``strict_length=True``: episodes are told
  apart by the collector's ``("collector", "traj_ids")``). n-step *transitions* therefore need no
  precomputed reward sums: a slice of ``L ≥ n`` steps holds them, and :func:`complete_returns_mask`
  says which steps of it have their whole n-step return inside the slice;
* **prioritized** (``prioritized=True``): proportional prioritized replay (Schaul et al. 2016): step ``i``
  is drawn with probability ``p_i^α / Σ_j p_j^α``, ``p_i = |δ_i| + ε``, and the sample carries the
  importance weights ``w_i = (N P(i))^{−β} / max_j w_j`` under ``priority_weight``. After a loss wrote
  ``td_error`` into the sample, ``buffer.update_tensordict_priority(sample)`` stores the new
  priorities. (TorchRL's sum trees are a compiled extension; with the pinned torch they load, and
  ``tests/test_replay.py`` checks that priorities change what is drawn.)

Storage is :class:`~torchrl.data.LazyTensorStorage` (RAM) or :class:`~torchrl.data.LazyMemmapStorage`
(``storage="memmap"``: tensors in memory-mapped files under ``scratch_dir``, for buffers larger than
RAM is comfortable with: a million dm-control transitions of walker are about 200 MB). A resumed run
needs the buffer back (contents, write cursor, sampler state and priorities, generator): :func:`save_replay`
and :func:`load_replay` write and read them as tensors and JSON only, never a pickle (TorchRL's
``buffer.dumps`` / ``loads`` unpickle ``prefetch.pkl`` and write the whole capacity, filled or not).

:func:`sample_batch` draws one training sample (transitions or slices) and refuses to draw a batch from
fewer stored transitions than its size: TorchRL samples with replacement and would repeat them silently.

What this module adds to TorchRL is the choice of parts and the checks: TorchRL's
``PrioritizedSliceSampler`` has no ``output_layout`` option, so :func:`sample_slices` reshapes its
flat output to ``[slices, L]`` itself.
"""

from __future__ import annotations

import json
import logging
import pathlib

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import (
    LazyMemmapStorage,
    LazyTensorStorage,
    PrioritizedSampler,
    PrioritizedSliceSampler,
    RandomSampler,
    SliceSampler,
    TensorDictPrioritizedReplayBuffer,
    TensorDictReplayBuffer,
)

from components.checks import check_count, check_unit_interval

__all__ = ["make_replay_buffer", "sample_batch", "sample_slices", "complete_returns_mask", "save_replay", "load_replay",
           "read_replay_meta", "REPLAY_FILES", "STORAGES", "TRAJECTORY_KEY"]

STORAGES = ("memory", "memmap")
TRAJECTORY_KEY: NestedKey = ("collector", "traj_ids")


class _DropStorageInitMessage(logging.Filter):
    """Drops TorchRL's "Initialized LazyTensorStorage with ... shape" INFO record (and the memmap one).

    TorchRL logs it at the first write into a lazy storage, on stdout and in colour, so it lands in the
    middle of a recipe's progress bar. Only this record is dropped: TorchRL's other messages still show.
    """

    PREFIXES = ("Initialized LazyTensorStorage", "Initialized LazyMemmapStorage")

    def filter(self, record: logging.LogRecord) -> bool:
        return not str(record.msg).startswith(self.PREFIXES)


def _quiet_storage_init() -> None:
    """Installs :class:`_DropStorageInitMessage` on the ``torchrl`` logger once (the kit's buffers are all built here)."""
    torchrl_logger = logging.getLogger("torchrl")
    if not any(isinstance(f, _DropStorageInitMessage) for f in torchrl_logger.filters):
        torchrl_logger.addFilter(_DropStorageInitMessage())


_quiet_storage_init()


def make_replay_buffer(capacity: int, batch_size: int, *, slice_len: int | None = None, prioritized: bool = False,
                       alpha: float = 0.6, beta: float = 0.4, storage: str = "memory",
                       scratch_dir: str | pathlib.Path | None = None, trajectory_key: NestedKey = TRAJECTORY_KEY,
                       generator: torch.Generator | None = None, cache_boundaries: bool = True,
                       device: str | torch.device = "cpu") -> TensorDictReplayBuffer:
    """A TorchRL replay buffer of ``capacity`` transitions that samples ``batch_size`` of them at a time.

    Args:
        capacity: transitions kept (the oldest are overwritten first).
        batch_size: transitions per sample; with ``slice_len`` a multiple of it (``batch_size // slice_len``
            slices).
        slice_len: ``None`` for single transitions, else the length ``L`` of the sampled slices.
        prioritized: proportional prioritized replay with exponents ``alpha`` (how much priorities count,
            0 = uniform) and ``beta`` (importance-weight correction, 1 = full).
        storage: ``"memory"`` or ``"memmap"`` (files under ``scratch_dir``, a temporary folder if ``None``).
        trajectory_key: the key that tells episodes apart, for slices (the collector's trajectory ids).
        generator: a ``torch.Generator`` for sampling (the same seed gives the same batches).
        cache_boundaries: slices: keep the episode boundaries (and, prioritized, the steps that cannot
            start a slice) between writes instead of recomputing them at every sample (TorchRL's
            ``cache_values``; ``extend`` clears the cache, so the samples are the same either way). Finding
            them scans the whole storage, and the prioritized sampler then loops in Python over the stored
            episodes: at 250k stored steps that doubled the cost of a dqn gradient step.
        device: where a ``"memory"`` storage keeps the transitions (default the CPU; a learner's GPU to sample
            without a host-to-device copy per update); a ``"memmap"`` storage is on the CPU only.

    Returns:
        a ``TensorDictReplayBuffer`` (``TensorDictPrioritizedReplayBuffer`` for prioritized transitions).
        ``extend`` it with collector batches; ``sample()`` returns ``[batch_size]`` transitions, and
        :func:`sample_slices` returns ``[slices, L]`` slices.

    Raises:
        ValueError: a count that is not a positive integer, ``batch_size`` above ``capacity`` or not a
            multiple of ``slice_len``, ``alpha`` or ``beta`` outside [0, 1], an unknown ``storage``, a
            ``"memmap"`` storage on another device than the CPU.
    """
    for name, value in (("capacity", capacity), ("batch_size", batch_size)):
        check_count(value, name)
    if batch_size > capacity:
        raise ValueError(f"batch_size ({batch_size}) must not exceed capacity ({capacity})")
    if slice_len is not None:
        check_count(slice_len, "slice_len")
        if batch_size % slice_len:
            raise ValueError(f"batch_size ({batch_size}) must be a multiple of slice_len ({slice_len}): a sample "
                             f"holds batch_size // slice_len whole slices")
    alpha, beta = check_unit_interval(alpha, "alpha"), check_unit_interval(beta, "beta")
    if storage not in STORAGES:
        raise ValueError(f"storage must be one of {', '.join(map(repr, STORAGES))}, got {storage!r}")
    device = torch.device(device)
    if storage == "memory":
        store = LazyTensorStorage(capacity, device=device)
    elif device.type != "cpu":
        raise ValueError(f"storage 'memmap' keeps its files on the CPU: device must be the CPU, got {str(device)!r}")
    else:
        store = LazyMemmapStorage(capacity, scratch_dir=None if scratch_dir is None else str(scratch_dir))

    if slice_len is None:
        if prioritized:
            return TensorDictPrioritizedReplayBuffer(alpha=alpha, beta=beta, storage=store, batch_size=batch_size,
                                                     generator=generator)
        return TensorDictReplayBuffer(storage=store, sampler=RandomSampler(), batch_size=batch_size,
                                      generator=generator)
    # truncated_key=None: TorchRL would otherwise mark the last step of every slice as truncated and done,
    # which hides where episodes really end (the loss bootstraps at a slice end anyway).
    slices = dict(slice_len=slice_len, traj_key=trajectory_key, strict_length=True, truncated_key=None,
                  cache_values=bool(cache_boundaries))
    if prioritized:
        sampler = PrioritizedSliceSampler(max_capacity=capacity, alpha=alpha, beta=beta, **slices)
    else:
        sampler = SliceSampler(**slices)
    buffer = TensorDictReplayBuffer(storage=store, sampler=sampler, batch_size=batch_size, generator=generator)
    buffer.slice_len = slice_len  # read by sample_slices
    return buffer


def sample_slices(buffer: TensorDictReplayBuffer) -> TensorDictBase:
    """One sample of a slice buffer as ``[batch_size // L, L]`` (time last), whatever the sampler's layout.

    Raises:
        ValueError: ``buffer`` was not made with ``slice_len`` by :func:`make_replay_buffer`, or it holds
            fewer transitions than ``batch_size`` (see :func:`sample_batch`).
    """
    slice_len = getattr(buffer, "slice_len", None)
    if slice_len is None:
        raise ValueError("sample_slices needs a buffer made by make_replay_buffer(..., slice_len=L); "
                         "use buffer.sample() for transitions")
    _check_enough_stored(buffer)
    sample = buffer.sample()
    return sample.reshape(-1, slice_len)


def complete_returns_mask(done: torch.Tensor, n: int) -> torch.Tensor:
    """Which steps of slices ``[*B, L]`` have their whole n-step return inside the slice.

    Step ``t`` is complete when ``t + n ≤ L`` (all n rewards and the bootstrap state are in the slice) or
    when the episode ends within the slice at or after ``t`` (the return stops there anyway; slices from
    :func:`make_replay_buffer` end where an episode ends). Updating only these steps makes every target
    a true n-step return rather than a shorter one cut by the slice's end.

    Args:
        done: ``("next", "done")`` of the slices, ``[*B, L]`` or ``[*B, L, 1]``.
        n: the n of the n-step return, a positive integer.
    """
    check_count(n, "n")
    if done.ndim > 2 and done.shape[-1] == 1:  # [*B, L, 1], TorchRL's layout of flags
        done = done.squeeze(-1)
    done = done.bool()
    length = done.shape[-1]
    index = torch.arange(length, device=done.device)
    # ends_later[..., t]: an episode end at some step >= t of the slice
    ends_later = done.flip(-1).cummax(-1).values.flip(-1)
    return (index + n <= length) | ends_later


def sample_batch(buffer: TensorDictReplayBuffer) -> TensorDictBase:
    """One training sample: ``[batch_size]`` transitions, or ``[batch_size // L, L]`` slices of a slice buffer.

    TorchRL samples with replacement, so a buffer holding 5 transitions would return a batch of 32 made of
    repeats of them without a word; the kit refuses instead (a batch of repeats is rarely what was meant,
    and a recipe that samples that early has too small a warm-up).

    Raises:
        ValueError: the buffer holds fewer transitions than ``batch_size``.
    """
    _check_enough_stored(buffer)
    if getattr(buffer, "slice_len", None) is None:
        return buffer.sample()
    return sample_slices(buffer)


def _check_enough_stored(buffer) -> None:
    stored, batch_size = len(buffer), buffer.batch_size
    if stored < batch_size:
        raise ValueError(f"the replay buffer holds {stored} transitions, fewer than batch_size ({batch_size}): "
                         f"a sample would repeat them; collect at least batch_size steps before sampling")


# --- saving and restoring --------------------------------------------------------------------------

REPLAY_FILES = ("replay.json", "transitions.pt", "sampler.pt")
"""The files :func:`save_replay` writes into its folder."""


def _plain_tensors(data: TensorDictBase) -> dict:
    """``data`` as nested dicts of ordinary tensors (memory-mapped leaves copied), which
    ``torch.load(weights_only=True)`` reads back."""
    return {key: (_plain_tensors(value) if isinstance(value, TensorDictBase)
                  else value.as_subclass(torch.Tensor).clone())
            for key, value in data.items()}


def _sampler_kind(sampler) -> str:
    for kind, cls in (("prioritized_slice", PrioritizedSliceSampler), ("slice", SliceSampler),
                      ("prioritized", PrioritizedSampler), ("uniform", RandomSampler)):
        if isinstance(sampler, cls):
            return kind
    raise TypeError(f"save_replay supports the samplers make_replay_buffer builds, not {type(sampler).__name__}")


def save_replay(buffer: TensorDictReplayBuffer, folder: str | pathlib.Path) -> pathlib.Path:
    """Write what ``buffer`` holds into ``folder`` (created; it must not exist yet) as plain data.

    TorchRL's ``buffer.dumps`` pickles part of the state (``prefetch.pkl``) and writes the full capacity;
    loading a pickle from a folder runs whatever code it names. This writes only data, and only the filled
    part of the storage:

    * ``transitions.pt`` -- the stored transitions ``0 .. len(buffer) - 1`` (nested dicts of tensors);
    * ``sampler.pt`` -- the sampling generator's state and, prioritized, the priorities of the stored
      items (the sum- and min-tree leaves) and the largest priority seen (what new items get);
    * ``replay.json`` -- the number stored, the writer's cursor and count, the slot written last (slice
      samplers cut episodes there once the writer has wrapped), the capacity and the sampler kind.

    Slice samplers keep no state besides a cache of episode boundaries, recomputed after a restore
    (TorchRL's ``SliceSampler.state_dict`` is empty too). Read back with :func:`load_replay`.
    """
    folder = pathlib.Path(folder)
    folder.mkdir(parents=True, exist_ok=False)
    stored = len(buffer)
    sampler, kind = buffer._sampler, _sampler_kind(buffer._sampler)
    writer = buffer._writer.state_dict()
    transitions = _plain_tensors(buffer._storage[:stored]) if stored else {}
    torch.save(transitions, folder / "transitions.pt")
    sampler_state = {"generator": None if buffer._rng is None else buffer._rng.get_state()}
    if kind.startswith("prioritized"):
        index = torch.arange(stored)
        value, position = sampler._max_priority
        sampler_state.update(sum_tree=torch.as_tensor(sampler._sum_tree[index]).clone(),
                             min_tree=torch.as_tensor(sampler._min_tree[index]).clone(),
                             max_priority=None if value is None else torch.as_tensor(value).clone(),
                             max_priority_index=None if position is None else torch.as_tensor(position).clone())
    torch.save(sampler_state, folder / "sampler.pt")
    meta = {"stored": stored, "capacity": buffer._storage.max_size, "sampler": kind,
            "cursor": int(writer["_cursor"]), "write_count": int(writer.get("_write_count", stored)),
            "last_written": buffer._storage._last_cursor_index}
    (folder / "replay.json").write_text(json.dumps(meta, indent=2) + "\n")
    return folder


def read_replay_meta(folder: str | pathlib.Path) -> dict:
    """The ``replay.json`` of a folder written by :func:`save_replay` (what it holds, without loading it)."""
    return json.loads((pathlib.Path(folder) / "replay.json").read_text())


def load_replay(buffer: TensorDictReplayBuffer, folder: str | pathlib.Path) -> None:
    """Put what :func:`save_replay` wrote into ``folder`` back into an *empty* ``buffer`` built as the saved one.

    Reads JSON and ``torch.load(weights_only=True)`` only: nothing in the folder can run code.

    Raises:
        ValueError: the buffer is not empty, or its capacity or sampler differ from the saved one's, or
            the files do not agree (a count that is not the number of transitions stored).
    """
    folder = pathlib.Path(folder)
    meta = read_replay_meta(folder)
    kind = _sampler_kind(buffer._sampler)
    if len(buffer):
        raise ValueError(f"load_replay needs an empty buffer, this one holds {len(buffer)} transitions")
    if meta["capacity"] != buffer._storage.max_size or meta["sampler"] != kind:
        raise ValueError(f"{folder}: saved from a buffer of capacity {meta['capacity']} with a {meta['sampler']} "
                         f"sampler; this one has capacity {buffer._storage.max_size} and a {kind} sampler")
    stored = meta["stored"]
    transitions = torch.load(folder / "transitions.pt", weights_only=True)
    sampler_state = torch.load(folder / "sampler.pt", weights_only=True)
    if stored:
        data = TensorDict(transitions, batch_size=[stored])
        buffer._storage.set(torch.arange(stored), data)
    if len(buffer) != stored:
        raise ValueError(f"{folder}: replay.json says {stored} transitions, transitions.pt holds {len(buffer)}")
    buffer._writer.load_state_dict({"_cursor": meta["cursor"], "_write_count": meta["write_count"]})
    # the slot written last: slice samplers end an episode there when the writer has wrapped
    buffer._storage._set_last_cursor(meta["last_written"])
    if sampler_state["generator"] is not None:
        buffer._rng.set_state(sampler_state["generator"])
    if kind.startswith("prioritized") and stored:
        sampler = buffer._sampler
        index = torch.arange(stored)
        sampler._sum_tree[index] = sampler_state["sum_tree"]
        sampler._min_tree[index] = sampler_state["min_tree"]
        if sampler_state["max_priority"] is not None:
            sampler._max_priority = (sampler_state["max_priority"], sampler_state["max_priority_index"])
    if isinstance(buffer._sampler, SliceSampler) and getattr(buffer._sampler, "_cache", None) is not None:
        buffer._sampler._cache.clear()  # episode boundaries: recomputed from the restored storage
