"""Replay buffers (components/data/replay.py): sampling shapes, priorities that change what is drawn,
slices inside one episode, memory-mapped storage, save and restore, the n-step completeness mask, errors."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from components.data import (REPLAY_FILES, complete_returns_mask, load_replay, make_replay_buffer, sample_batch,
                             sample_slices, save_replay)


def _episodes(lengths, obs_dim=3):
    """Transitions of consecutive episodes with the collector's trajectory ids and step counts."""
    traj, step, done = [], [], []
    for i, length in enumerate(lengths):
        traj += [i] * length
        step += list(range(length))
        done += [False] * (length - 1) + [True]
    n = len(traj)
    return TensorDict(
        observation=torch.randn(n, obs_dim), action=torch.randint(3, (n,)),
        step_count=torch.tensor(step).unsqueeze(-1),
        collector=TensorDict(traj_ids=torch.tensor(traj), batch_size=[n]),
        next=TensorDict(reward=torch.randn(n, 1), done=torch.tensor(done).unsqueeze(-1),
                        terminated=torch.zeros(n, 1, dtype=torch.bool), batch_size=[n]),
        batch_size=[n])


def test_uniform_transitions_are_reproducible_with_a_generator():
    data = _episodes([50, 50])
    samples = []
    for _ in range(2):
        buffer = make_replay_buffer(1000, 16, generator=torch.Generator().manual_seed(3))
        buffer.extend(data)
        samples.append(buffer.sample()["index"])
    assert samples[0].shape == (16,)
    torch.testing.assert_close(samples[0], samples[1])


@pytest.mark.parametrize("slice_len", [None, 4])
def test_priorities_change_what_is_sampled(slice_len):
    """Give a few entries a priority 1000 times the others': they must come up far more often than uniformly."""
    torch.manual_seed(0)
    data = _episodes([100] * 4)
    buffer = make_replay_buffer(1000, 32, slice_len=slice_len, prioritized=True, alpha=1.0, beta=1.0)
    buffer.extend(data)
    favoured = torch.arange(0, 400, 40)  # 10 of 400 entries
    priority = torch.full((400,), 1e-3)
    priority[favoured] = 1.0
    buffer.update_priority(torch.arange(400), priority)
    hits = total = 0
    weights_seen = []
    for _ in range(50):
        sample = buffer.sample() if slice_len is None else sample_slices(buffer)
        index = sample["index"].reshape(-1) if slice_len is None else sample["index"][:, 0]
        hits += torch.isin(index, favoured).sum().item()
        total += index.numel()
        weights_seen.append(sample["priority_weight"].reshape(-1))
    # uniform sampling would give 10/400 = 2.5% (slices: starts near the favoured entries, ~10%)
    assert hits / total > 0.5, hits / total
    weights = torch.cat(weights_seen)
    assert weights.max() <= 1.0 + 1e-6 and weights.min() < 0.1  # rare (low-priority) draws are down-weighted


@pytest.mark.parametrize("prioritized", [False, True])
def test_cached_episode_boundaries_give_the_samples_of_recomputed_ones(prioritized):
    """The cache must be cleared by every write: extend past capacity (the storage wraps), sample and
    update priorities in between, and the cached buffer must draw exactly what the uncached one draws."""
    buffers = [make_replay_buffer(300, 20, slice_len=4, prioritized=prioritized, cache_boundaries=cache,
                                  generator=torch.Generator().manual_seed(5)) for cache in (True, False)]
    rng = torch.Generator().manual_seed(6)  # episode lengths and priorities
    first_episode = 0
    for write in range(8):
        episode_lengths = torch.randint(5, 40, (3,), generator=rng).tolist()
        data = _episodes(episode_lengths)
        data["collector", "traj_ids"] += first_episode
        first_episode += len(episode_lengths)
        for buffer in buffers:
            buffer.extend(data)
        for _ in range(3):
            samples = [sample_slices(buffer) for buffer in buffers]
            torch.testing.assert_close(samples[0]["index"], samples[1]["index"])
            if prioritized:
                priority = torch.rand(samples[0].numel(), generator=rng) + 0.01
                for buffer, sample in zip(buffers, samples):
                    buffer.update_priority(sample["index"].reshape(-1), priority)
    assert buffers[0]._sampler.cache_values and not buffers[1]._sampler.cache_values
    if prioritized:  # the part that loops over episodes was kept, not recomputed
        assert "preceding_stop_idx" in buffers[0]._sampler._cache and not buffers[1]._sampler._cache


def test_slices_are_consecutive_steps_of_one_episode():
    torch.manual_seed(1)
    buffer = make_replay_buffer(1000, 40, slice_len=5)
    buffer.extend(_episodes([7, 30, 12, 9]))
    for _ in range(20):
        sample = sample_slices(buffer)
        assert sample.batch_size == (8, 5)
        traj = sample["collector", "traj_ids"]
        assert (traj == traj[:, :1]).all()                                   # one episode per slice
        steps = sample["step_count"].squeeze(-1)
        assert (steps[:, 1:] - steps[:, :-1] == 1).all()                      # consecutive steps
        done = sample["next", "done"].squeeze(-1)
        assert not done[:, :-1].any()                                         # an episode end only at a slice's end
        # the sampler must not invent ends: a slice ends in done only where its episode really ends
        lengths = torch.tensor([7, 30, 12, 9])[traj[:, -1]]
        torch.testing.assert_close(done[:, -1], steps[:, -1] == lengths - 1)


def test_memmap_storage_writes_files_and_a_saved_buffer_samples_the_same(tmp_path):
    data = _episodes([60, 40])
    buffer = make_replay_buffer(500, 16, storage="memmap", scratch_dir=tmp_path / "scratch",
                                generator=torch.Generator().manual_seed(0))
    buffer.extend(data)
    assert any((tmp_path / "scratch").rglob("*.memmap"))
    save_replay(buffer, tmp_path / "saved")
    restored = make_replay_buffer(500, 16, storage="memmap", scratch_dir=tmp_path / "scratch2",
                                  generator=torch.Generator().manual_seed(99))
    load_replay(restored, tmp_path / "saved")
    assert len(restored) == 100
    torch.testing.assert_close(restored[:100]["observation"], data["observation"])
    first, again = buffer.sample(), restored.sample()  # the generator's state came back too
    torch.testing.assert_close(first["observation"], again["observation"])


def _same_draws(a, b, draws=5, slices=False):
    for _ in range(draws):
        x, y = (sample_slices(a), sample_slices(b)) if slices else (a.sample(), b.sample())
        torch.testing.assert_close(x["index"], y["index"])
        if "priority_weight" in x.keys():
            torch.testing.assert_close(x["priority_weight"], y["priority_weight"])


@pytest.mark.parametrize("slice_len, prioritized", [(None, False), (None, True), (4, False), (4, True)])
def test_a_restored_buffer_continues_as_the_saved_one(tmp_path, slice_len, prioritized):
    """Past its capacity (the writer has wrapped) and with priorities updated, a buffer saved and loaded
    into a fresh one draws the same samples and overwrites the same slots as the original."""
    def make():
        return make_replay_buffer(150, 16, slice_len=slice_len, prioritized=prioritized,
                                  generator=torch.Generator().manual_seed(1))
    buffer = make()
    data = _episodes([40, 50, 30, 60])  # 180 steps into 150 slots
    buffer.extend(data)
    if prioritized:
        buffer.update_priority(torch.arange(150), torch.rand(150, generator=torch.Generator().manual_seed(2)) + 0.1)
    save_replay(buffer, tmp_path / "saved")
    restored = make()
    load_replay(restored, tmp_path / "saved")
    assert len(restored) == 150 and restored._writer._cursor == buffer._writer._cursor == 30
    _same_draws(buffer, restored, slices=slice_len is not None)
    more = _episodes([20])
    more["collector", "traj_ids"] += 4
    for b in (buffer, restored):
        b.extend(more.clone())
    torch.testing.assert_close(restored[:150]["observation"], buffer[:150]["observation"])
    _same_draws(buffer, restored, slices=slice_len is not None)


def test_a_saved_buffer_holds_only_what_is_stored(tmp_path):
    """Item 12: 100 transitions in a buffer of a million are saved as 100, not as the whole capacity."""
    buffer = make_replay_buffer(1_000_000, 16, prioritized=True)
    buffer.extend(_episodes([100], obs_dim=20))
    save_replay(buffer, tmp_path / "saved")
    assert sorted(p.name for p in (tmp_path / "saved").iterdir()) == sorted(REPLAY_FILES)
    size = sum(p.stat().st_size for p in (tmp_path / "saved").iterdir())
    assert size < 100_000, size  # a million transitions of 20 floats would be over 80 MB
    restored = make_replay_buffer(1_000_000, 16, prioritized=True)
    load_replay(restored, tmp_path / "saved")
    assert len(restored) == 100


def test_loading_a_replay_runs_no_pickle(tmp_path):
    """A planted pickle as transitions.pt is refused by torch.load(weights_only=True), and its code never runs."""
    import pickle

    buffer = make_replay_buffer(100, 4)
    buffer.extend(_episodes([10]))
    save_replay(buffer, tmp_path / "saved")
    marker = tmp_path / "pwned"

    class Payload:
        def __reduce__(self):
            return (open, (str(marker), "w"))

    (tmp_path / "saved" / "transitions.pt").write_bytes(pickle.dumps(Payload()))
    with pytest.raises(pickle.UnpicklingError):
        load_replay(make_replay_buffer(100, 4), tmp_path / "saved")
    assert not marker.exists()


def test_load_replay_refuses_a_buffer_of_another_kind(tmp_path):
    buffer = make_replay_buffer(100, 4, prioritized=True)
    buffer.extend(_episodes([10]))
    save_replay(buffer, tmp_path / "saved")
    with pytest.raises(ValueError, match="prioritized sampler"):
        load_replay(make_replay_buffer(100, 4), tmp_path / "saved")
    with pytest.raises(ValueError, match="capacity 100"):
        load_replay(make_replay_buffer(200, 4, prioritized=True), tmp_path / "saved")


@pytest.mark.parametrize("slice_len", [None, 4])
def test_sampling_more_than_is_stored_is_refused(slice_len):
    """Item 10: TorchRL would draw a batch of 32 from 5 stored transitions with replacement; the kit refuses."""
    buffer = make_replay_buffer(100, 32, slice_len=slice_len)
    buffer.extend(_episodes([5]))
    with pytest.raises(ValueError, match=r"holds 5 transitions, fewer than batch_size \(32\)"):
        sample_batch(buffer)
    buffer.extend(_episodes([40]))
    assert sample_batch(buffer).numel() == 32


def test_complete_returns_mask():
    done = torch.tensor([[False, False, False, False, False],
                         [False, False, False, False, True]])
    expected = torch.tensor([[True, True, True, False, False],   # t + 3 <= 5
                             [True, True, True, True, True]])    # the episode ends inside: all complete
    torch.testing.assert_close(complete_returns_mask(done, 3), expected)
    torch.testing.assert_close(complete_returns_mask(done.unsqueeze(-1), 3), expected)
    assert complete_returns_mask(done, 1)[0].all()


@pytest.mark.parametrize("kwargs, message", [
    (dict(capacity=0, batch_size=1), "capacity"),
    (dict(capacity=10, batch_size=20), "exceed"),
    (dict(capacity=100, batch_size=10, slice_len=3), "multiple of slice_len"),
    (dict(capacity=100, batch_size=10, alpha=1.5), "alpha"),
    (dict(capacity=100, batch_size=10, storage="disk"), "storage"),
])
def test_bad_arguments(kwargs, message):
    with pytest.raises(ValueError, match=message):
        make_replay_buffer(**kwargs)


def test_sample_slices_needs_a_slice_buffer():
    with pytest.raises(ValueError, match="slice_len"):
        sample_slices(make_replay_buffer(10, 2))
