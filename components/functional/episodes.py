"""Per-run episode bookkeeping as an unchecked kernel: running returns and lengths, finished episodes.

Learning curves average "sum of rewards during episode" over independent runs, episode by episode
(Sutton & Barto, 2nd ed., Figure 6.4). With the runs as a batch dimension every run finishes its
episodes at its own time, so run ``i``'s ``k``-th episode is recorded in column ``k`` of a
``[n_runs, max_episodes]`` table. :func:`update_episode_statistics` adds one step of every run. It has no
data-dependent branch or indexing, so ``torch.compile`` traces it: every run writes at every step, those
that record nothing into a spare last column of the tables (a write without a read, which stays in
cache). The writes are an index assignment, which inductor compiles into a store per run (a ``scatter_``
into the tables, the same numbers, made it copy them whole at every step). :class:`~components.loops.episodes.EpisodeStats` (the composed loop) and
:class:`~components.loops.fused_control.FusedTabularControl` (the compiled engine) both call it.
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
        returns: ``[n_runs, max_episodes + 1]`` returns of the finished episodes, updated in place; the last
            column is scratch (the runs that record nothing write there).
        lengths: ``[n_runs, max_episodes + 1]`` their lengths, the same layout.
        finished: int64 ``[n_runs]``, episodes finished so far.
        episode_return: ``[n_runs]`` undiscounted return of the current episodes so far (``returns``' dtype).
        episode_length: int64 ``[n_runs]``, steps of the current episodes so far.
        reward: ``[n_runs]`` this step's rewards. done: bool ``[n_runs]``, episodes ended at this step.

    Returns:
        ``(episode_return, episode_length, finished)`` after the step (new tensors).
    """
    episode_return = episode_return + reward
    episode_length = episode_length + 1
    max_episodes = returns.shape[-1] - 1
    column = torch.where(done & (finished < max_episodes), finished, max_episodes)
    run = torch.arange(returns.shape[0], device=returns.device)
    returns[run, column] = episode_return
    lengths[run, column] = episode_length
    finished = finished + done
    episode_return = torch.where(done, 0.0, episode_return)
    episode_length = torch.where(done, 0, episode_length)
    return episode_return, episode_length, finished
