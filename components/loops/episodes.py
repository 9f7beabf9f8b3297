"""Per-run episode bookkeeping for batched runs: returns, lengths and counts, without a Python loop.

Learning curves in the book average "sum of rewards during episode" over many independent runs, episode
by episode (Figure 6.4), or count completed episodes against time steps (Figure 6.3). With the runs as a
batch dimension, every run finishes its episodes at its own time; :class:`EpisodeStats` records each
run's k-th episode in column k of a ``[n_runs, max_episodes]`` table so that the mean over runs of
column k is the book's curve.
"""

from __future__ import annotations

import torch

from components.functional.episodes import update_episode_statistics
from components.functional.statistics import standard_error

__all__ = ["EpisodeCurveLog", "EpisodeStats", "final_returns", "FINAL_WINDOW"]

FINAL_WINDOW = 100
"""Episodes at the end of a run whose returns a summary averages."""


class EpisodeStats:
    """Running episode returns and lengths of ``n_runs`` independent runs.

    Call :meth:`update` after every batched env step with that step's rewards and done flags; it calls the
    kernel :func:`~components.functional.update_episode_statistics`, as the compiled engine does.

    Attributes:
        returns: ``[n_runs, max_episodes]`` undiscounted return of each run's k-th finished episode
            (NaN where a run has not finished that many episodes).
        lengths: ``[n_runs, max_episodes]`` number of steps of those episodes (0 where unfinished).
        finished: ``[n_runs]`` number of episodes each run has finished.
        steps: total env steps taken by each run (all runs step together, so one number).
    """

    def __init__(self, n_runs: int, max_episodes: int):
        if n_runs < 1 or max_episodes < 1:
            raise ValueError(f"n_runs and max_episodes must be >= 1, got {n_runs} and {max_episodes}")
        self.n_runs = int(n_runs)
        self.max_episodes = int(max_episodes)
        # One spare last column each, where update_episode_statistics writes the runs that record nothing.
        self._returns = torch.full((self.n_runs, self.max_episodes + 1), float("nan"), dtype=torch.float64)
        self._lengths = torch.zeros(self.n_runs, self.max_episodes + 1, dtype=torch.long)
        self.finished = torch.zeros(self.n_runs, dtype=torch.long)
        self.steps = 0
        self._current_return = torch.zeros(self.n_runs, dtype=torch.float64)
        self._current_length = torch.zeros(self.n_runs, dtype=torch.long)

    @property
    def returns(self) -> torch.Tensor:
        return self._returns[:, : self.max_episodes]

    @returns.setter
    def returns(self, value: torch.Tensor) -> None:
        self._returns = _with_spare_column(torch.as_tensor(value, dtype=torch.float64), float("nan"))

    @property
    def lengths(self) -> torch.Tensor:
        return self._lengths[:, : self.max_episodes]

    @lengths.setter
    def lengths(self, value: torch.Tensor) -> None:
        self._lengths = _with_spare_column(torch.as_tensor(value, dtype=torch.long), 0)

    def update(self, reward: torch.Tensor, done: torch.Tensor) -> torch.Tensor:
        """Add one step of every run; returns the ``[n_runs]`` mask of runs whose episode just ended.

        Args:
            reward: ``[n_runs]`` or ``[n_runs, 1]`` rewards of this step.
            done: ``[n_runs]`` or ``[n_runs, 1]`` episode-ended flags (terminated or truncated).
        """
        reward = reward.reshape(self.n_runs).to(torch.float64)
        done = done.reshape(self.n_runs).bool()
        self.steps += 1
        self._current_return, self._current_length, self.finished = update_episode_statistics(
            self._returns, self._lengths, self.finished, self._current_return, self._current_length, reward, done)
        return done

    def record(self, returns: torch.Tensor, lengths: torch.Tensor, steps: int | None = None) -> None:
        """Record one whole episode of every run at once (for loops that play whole episodes, e.g.
        :func:`~components.loops.episodic.run_episodic_policy_gradient`).

        Args:
            returns: ``[n_runs]`` undiscounted returns of the episodes.
            lengths: ``[n_runs]`` their numbers of steps.
            steps: env steps the batch took (default: the longest episode; runs step together).

        Raises:
            ValueError: a run has an unfinished episode from :meth:`update` (it would be mixed in).
        """
        if bool((self._current_length != 0).any()):
            raise ValueError("EpisodeStats.record: some runs have an episode in progress (from update()); "
                             "record whole episodes only between episodes")
        returns = torch.as_tensor(returns).reshape(self.n_runs).to(torch.float64)
        lengths = torch.as_tensor(lengths).reshape(self.n_runs).to(torch.long)
        column = self.finished.clamp_max(self.max_episodes)  # the spare last column takes what does not fit
        run = torch.arange(self.n_runs)
        self._returns[run, column] = returns
        self._lengths[run, column] = lengths
        self.finished = self.finished + 1
        self.steps += int(lengths.max()) if steps is None else int(steps)

    @property
    def all_finished(self) -> bool:
        """Whether every run has finished ``max_episodes`` episodes."""
        return bool((self.finished >= self.max_episodes).all())

    @property
    def total_episodes(self) -> int:
        return int(self.finished.sum())

    def completed_returns(self) -> torch.Tensor:
        """``[n_runs, K]`` returns of the first K episodes, K = the fewest any run has finished."""
        k = int(self.finished.min().clamp_max(self.max_episodes))
        return self.returns[:, :k]

    def state_dict(self) -> dict:
        return {"returns": self.returns.contiguous(), "lengths": self.lengths.contiguous(), "finished": self.finished, "steps": self.steps,
                "current_return": self._current_return, "current_length": self._current_length}

    def load_state_dict(self, state: dict) -> None:
        self.returns, self.lengths, self.finished = state["returns"], state["lengths"], state["finished"]
        self.steps = state["steps"]
        self._current_return, self._current_length = state["current_return"], state["current_length"]


def _with_spare_column(table: torch.Tensor, fill) -> torch.Tensor:
    """``table`` ``[n_runs, K]`` with one more column filled with ``fill`` (the scratch column of the kernel)."""
    return torch.cat([table, table.new_full((table.shape[0], 1), fill)], dim=1)


class EpisodeCurveLog:
    """Writes the learning curve of an :class:`EpisodeStats` to metrics.csv while the runs go.

    Each call of :meth:`update` logs one row per episode index k that every run has now finished
    (and that was not logged yet): ``episode`` (k), ``mean_return``, ``return_se`` (standard error over
    runs), ``mean_length`` and ``mean_time_steps`` (the time step at which the k-th episode ended, Figure
    6.3's x axis), means over runs. Calling it at every episode end writes the same rows as calling it
    once at the end, but a run stopped early keeps the curve so far.

    Args:
        log: where a row goes, e.g. :meth:`RunDir.log`.
    """

    def __init__(self, log):
        self.log = log
        self.logged = 0  # episode indices written so far
        self._time_steps = None  # [n_runs] time step at which the last logged episode ended

    def update(self, stats: EpisodeStats) -> int:
        """Log the rows of the episode indices every run has finished since the last call; return how many."""
        k = int(stats.finished.min().clamp_max(stats.max_episodes))
        if k <= self.logged:
            return 0
        returns, lengths = stats.returns[:, self.logged:k], stats.lengths[:, self.logged:k]
        if self._time_steps is None:
            self._time_steps = torch.zeros(stats.n_runs, dtype=torch.long)
        time_steps = self._time_steps.unsqueeze(1) + lengths.cumsum(1)
        return_se = standard_error(returns)
        for j in range(k - self.logged):
            self.log(episode=self.logged + j + 1, mean_return=returns[:, j].mean().item(),
                     return_se=float(return_se[j]), mean_length=lengths[:, j].double().mean().item(),
                     mean_time_steps=time_steps[:, j].double().mean().item())
        new_rows, self._time_steps, self.logged = k - self.logged, time_steps[:, -1], k
        return new_rows


def final_returns(returns: torch.Tensor, window: int = FINAL_WINDOW) -> tuple[torch.Tensor, str]:
    """Per-run mean of the last ``window`` episodes of ``returns [runs, episodes]``, and the words for it.

    The words are "over the last 100 episodes", or "over all 60 episodes" when the run had no more.
    """
    n = returns.shape[1]
    words = f"over the last {window} episodes" if n > window else ("over the one episode" if n == 1 else f"over all {n} episodes")
    return returns[:, -min(window, n):].mean(1), words
