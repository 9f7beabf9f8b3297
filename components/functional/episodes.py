"""Per-run episode bookkeeping as an unchecked kernel: running returns and lengths, finished episodes.

Learning curves average "sum of rewards during episode" over independent runs, episode by episode
(Sutton & Barto, 2nd ed., Figure 6.4). With the runs as a batch dimension every run finishes its
episodes at its own time, so run ``i``'s ``k``-th episode is recorded in column ``k`` of a
``[n_runs, max_episodes]`` table. :func:`update_episode_statistics` adds one step of every run; it has no
data-dependent branch (a run that records nothing writes its old value back), so ``torch.compile``
traces it. :class:`~components.runtime.episodes.EpisodeStats` (the composed loop) and
:class:`~components.runtime.fused_control.FusedTabularControl` (the compiled engine) both call it.
"""

from __future__ import annotations

import torch

__all__ = ["update_episode_statistics"]


def update_episode_statistics(returns: torch.Tensor, lengths: torch.Tensor, finished: torch.Tensor,
                              episode_return: torch.Tensor, episode_length: torch.Tensor, reward: torch.Tensor,
                              done: torch.Tensor):
    """One step of every run: ``G ← G + R``, ``L ← L + 1``; where the episode is done, record ``(G, L)`` in
    column ``finished`` (if it is below ``max_episodes``), count it and restart ``G`` and ``L`` at 0.

    Args:
        returns: ``[n_runs, max_episodes]`` returns of the finished episodes, updated in place.
        lengths: ``[n_runs, max_episodes]`` their lengths, updated in place.
        finished: int64 ``[n_runs]``, episodes finished so far.
        episode_return: ``[n_runs]`` undiscounted return of the current episodes so far (``returns``' dtype).
        episode_length: int64 ``[n_runs]``, steps of the current episodes so far.
        reward: ``[n_runs]`` this step's rewards. done: bool ``[n_runs]``, episodes ended at this step.

    Returns:
        ``(episode_return, episode_length, finished)`` after the step (new tensors).
    """
    episode_return = episode_return + reward
    episode_length = episode_length + 1
    max_episodes = returns.shape[-1]
    # Every run writes column min(finished, max_episodes - 1); a run that records nothing writes back the
    # value it read there, so there is no data-dependent indexing.
    column = finished.clamp_max(max_episodes - 1).unsqueeze(-1)
    recorded = (done & (finished < max_episodes)).unsqueeze(-1)
    returns.scatter_(-1, column, torch.where(recorded, episode_return.unsqueeze(-1), returns.gather(-1, column)))
    lengths.scatter_(-1, column, torch.where(recorded, episode_length.unsqueeze(-1), lengths.gather(-1, column)))
    finished = finished + done
    episode_return = torch.where(done, 0.0, episode_return)
    episode_length = torch.where(done, 0, episode_length)
    return episode_return, episode_length, finished
