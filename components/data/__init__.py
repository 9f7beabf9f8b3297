"""Data for batched runs: n-step windows, per-run episode buffers, and experience replay on torchrl.data.

* :class:`NStepWindow` -- the last n transitions of every run, for online n-step updates.
* :class:`EpisodeBuffer` -- each run's current episode; finished episodes come out padded with a mask.
* :func:`make_replay_buffer` -- experience replay on ``torchrl.data``: uniform or prioritized, in memory or
  memory-mapped, single transitions or episode slices (:func:`sample_batch`, :func:`sample_slices`,
  :func:`complete_returns_mask`), saved and restored as plain data (:func:`save_replay`, :func:`load_replay`).
* :func:`collect_episodes` -- one whole episode of every batch element by one TorchRL rollout, with its mask.
"""

from components.data.episodes import EPISODE_KEYS, EpisodeBuffer, collect_episodes
from components.data.window import NStepWindow
from components.data.replay import (REPLAY_FILES, STORAGES, complete_returns_mask, load_replay, make_replay_buffer,
                                    read_replay_meta, sample_batch, sample_slices, save_replay)

__all__ = ["NStepWindow", "EpisodeBuffer", "EPISODE_KEYS", "collect_episodes", "make_replay_buffer", "sample_batch",
           "sample_slices", "complete_returns_mask", "save_replay", "load_replay", "read_replay_meta", "REPLAY_FILES",
           "STORAGES"]
