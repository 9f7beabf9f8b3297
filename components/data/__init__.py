"""Data containers for batched runs: online n-step windows and per-run episode buffers.

* :class:`NStepWindow` -- the last n transitions of every run, for online n-step updates.
* :class:`EpisodeBuffer` -- each run's current episode; finished episodes come out padded with a mask.
* :func:`make_replay_buffer` -- experience replay on ``torchrl.data``: uniform or prioritized, in memory or
  memory-mapped, single transitions or episode slices (:func:`sample_slices`, :func:`complete_returns_mask`).
* :func:`collect_episodes` -- one whole episode of every batch element by one TorchRL rollout, with its mask.
"""

from components.data.episodes import EPISODE_KEYS, EpisodeBuffer, collect_episodes
from components.data.window import NStepWindow
from components.data.replay import STORAGES, complete_returns_mask, make_replay_buffer, sample_slices, save_replay

__all__ = ["NStepWindow", "EpisodeBuffer", "EPISODE_KEYS", "collect_episodes", "make_replay_buffer", "sample_slices",
           "complete_returns_mask", "save_replay", "STORAGES"]
