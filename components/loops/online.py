"""The online agent-environment loop of TD control, for a batch of independent runs.

Lecture 000's SARSA box, with the runs as a batch dimension::

    Initialise Q(s, a); for each episode: initialise S, choose A from S (ε-greedy in Q)
        repeat: take A, observe R, S'
                choose A' from S' (ε-greedy in Q)                      <- before the update (SARSA)
                Q(S, A) ← Q(S, A) + α [R + γ Q(S', A') − Q(S, A)]       <- loss.backward(); optimizer.step()
                S ← S'; A ← A'
        until S is terminal

Q-learning and Expected SARSA do not need ``A'`` for their target, and the book chooses the next
action *after* the update; :func:`run_online_control` does the same (``loss.needs_next_action`` says
which). With ``n_steps > 1`` the transitions wait in an :class:`~components.data.NStepWindow` until
their n-step return is complete.

Each run stops learning when it has finished its ``episodes``; the batch steps on until every run is
done (the extra steps of early finishers change nothing and are not recorded).

:class:`OnlineProgress` keeps the run folder up to date while the loop runs (pass it as
``on_episode_end``): the learning curve goes to metrics.csv as episodes complete, the progress to the
summary, and the tables to a checkpoint at intervals and when the run is stopped early.

:class:`ProgressSignal` puts the latest learning signal (return, loss, ε) into a progress bar's postfix,
as SB3 and CleanRL users are used to seeing; :func:`run_online_control` shows the mean return of the
last finished episode of the runs there, and the deep and Monte-Carlo recipes use the same helper.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping

import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictSequential

from components.data.window import NStepWindow
from components.checks import check_finite
from components.loops.episodes import EpisodeCurveLog, EpisodeStats
from components.loops.threads import single_thread

__all__ = ["EpisodeBar", "OnlineProgress", "ProgressSignal", "last_episode_return", "run_online_control", "reset_finished"]

POSTFIX_EVERY_S = 0.5
"""Seconds between two updates of a progress bar's postfix by :class:`ProgressSignal` (the first is immediate)."""


class ProgressSignal:
    """Shows the latest learning signal in a tqdm-like bar's postfix (``return=-17.3, loss=0.021, ε=0.05``).

    ``show(values)`` takes a mapping or a function returning one; it does something at most every
    :data:`POSTFIX_EVERY_S` seconds, and only then calls the function and the bar's ``set_postfix``
    (with ``refresh=False``: the bar redraws on its own schedule). Between updates a call costs one clock
    read, so a loop can call it every step. With ``bar=None`` it does nothing. Values that are None or
    not finite (no episode finished yet) are left out.
    """

    def __init__(self, bar, every_s: float | None = None, clock: Callable[[], float] = time.monotonic):
        self.bar, self.clock = bar, clock
        self.every_s = POSTFIX_EVERY_S if every_s is None else float(every_s)
        self._last = -math.inf

    def show(self, values: Mapping | Callable[[], Mapping], force: bool = False) -> bool:
        """Put ``values`` in the postfix if the interval has passed (or ``force``); returns whether it did."""
        if self.bar is None:
            return False
        now = self.clock()
        if not force and now - self._last < self.every_s:
            return False
        self._last = now
        values = values() if callable(values) else values
        shown = {}
        for name, value in values.items():
            value = value.item() if isinstance(value, torch.Tensor) else value
            if value is None or (isinstance(value, float) and not math.isfinite(value)):
                continue
            shown[name] = f"{value:.4g}" if isinstance(value, float) else value
        self.bar.set_postfix(shown, refresh=False)
        return True


class EpisodeBar:
    """Advances a tqdm-like bar by the episodes the slowest run has finished (of ``episodes``), for
    :func:`run_online_control` and :class:`~components.loops.fused_control.FusedTabularControl`.
    With ``bar=None`` it does nothing."""

    def __init__(self, bar, episodes: int):
        self.bar, self.episodes, self.shown = bar, int(episodes), 0

    def update(self, finished: torch.Tensor) -> None:
        """``finished``: ``[n_runs]`` episodes finished by each run so far."""
        if self.bar is None:
            return
        slowest = int(finished.min().clamp_max(self.episodes))
        if slowest > self.shown:
            self.bar.update(slowest - self.shown)
            self.shown = slowest


def last_episode_return(stats: EpisodeStats) -> float:
    """Mean over runs of each run's last finished episode's return (NaN before any run has finished one)."""
    finished = stats.finished.clamp_max(stats.max_episodes)
    runs = (finished > 0).nonzero().squeeze(-1)
    if runs.numel() == 0:
        return math.nan
    return stats.returns[runs, finished[runs] - 1].mean().item()

CHECKPOINT_EVERY_S = 60.0
"""Seconds between the checkpoints :class:`OnlineProgress` writes while a run trains (tables are small)."""


class OnlineProgress:
    """Follows :func:`run_online_control` in a :class:`~components.io.RunDir`, so that a stopped run keeps its work.

    Pass it as ``on_episode_end``; it is then called after every step in which an episode ended, and

    * writes the learning curve as it goes (an :class:`~components.loops.episodes.EpisodeCurveLog`:
      one metrics.csv row per episode index, once every run has finished it; ``curve=False`` skips it),
    * records ``env_steps`` and ``episodes`` so far with :meth:`RunDir.record_progress`,
    * once :meth:`watch` has named the modules to keep, saves them (their ``state_dict``) and the episode
      statistics to ``checkpoint`` every ``every_s`` seconds and when the run stops early (Ctrl-C,
      SIGTERM, an error). Call :meth:`save` at the end for the final checkpoint.

    Args:
        run_dir: the run's folder.
        env_steps_per_step: env steps one batched step counts (runs x action repeat).
        curve: whether to log the learning curve rows.
        env_steps_before, episodes_before: progress of earlier parts of the same run (added).
        checkpoint: file name of the checkpoint in the run folder.
        every_s: seconds between checkpoints.
    """

    def __init__(self, run_dir, *, env_steps_per_step: int = 1, curve: bool = True, env_steps_before: int = 0,
                 episodes_before: int = 0, checkpoint: str = "checkpoint.pt", every_s: float = CHECKPOINT_EVERY_S):
        self.run_dir = run_dir
        self.env_steps_per_step = int(env_steps_per_step)
        self.curve = EpisodeCurveLog(run_dir.log) if curve else None
        self.env_steps_before, self.episodes_before = int(env_steps_before), int(episodes_before)
        self.checkpoint, self.every_s = checkpoint, every_s
        self.stats: EpisodeStats | None = None
        self.modules: dict = {}

    def watch(self, **modules) -> "OnlineProgress":
        """Name the modules a checkpoint holds (``q=q_table``); from now on they are kept. Returns self."""
        if not self.modules:
            self.run_dir.keep(self.save, every_s=self.every_s)
        self.modules.update(modules)
        return self

    def __call__(self, stats: EpisodeStats) -> None:
        self.stats = stats
        if self.curve is not None:
            self.curve.update(stats)
        self.run_dir.record_progress(**self.progress())

    def progress(self) -> dict:
        """``env_steps`` and ``episodes`` so far, earlier parts included."""
        steps, episodes = (self.stats.steps, self.stats.total_episodes) if self.stats is not None else (0, 0)
        return {"env_steps": self.env_steps_before + steps * self.env_steps_per_step,
                "episodes": self.episodes_before + episodes}

    def save(self) -> dict:
        """Write the checkpoint now (the watched modules and the episode statistics); returns the progress."""
        state = {name: module.state_dict() for name, module in self.modules.items()}
        if self.stats is not None:
            state["episode_stats"] = self.stats.state_dict()
        self.run_dir.save_checkpoint(state, self.checkpoint)
        return self.progress()


def reset_finished(env, root, done: torch.Tensor):
    """Reset the copies of a batched ``env`` whose episode is ``done`` (bool ``[n]``), in place in ``root``.

    ``root`` is the next step's root tensordict; its ``observation`` and done flags are replaced by the
    reset's for those copies. The observation goes along with the ``_reset`` mask because a stateless env
    reads the other copies' states from it. An env with a ``reset_copies(mask)`` method
    (:meth:`FiniteMDP.reset_copies <components.envs.FiniteMDP.reset_copies>`) is reset by it, the same
    reset without TorchRL's generic bookkeeping. Returns ``root``.
    """
    reset_copies = getattr(env, "reset_copies", None)
    if reset_copies is not None:
        reset = reset_copies(done)
    else:
        reset = env.reset(TensorDict({"_reset": done.unsqueeze(-1), "observation": root.get("observation")},
                                     batch_size=[done.shape[0]]))
    root.set("observation", reset.get("observation"))
    for key in ("done", "terminated", "truncated"):
        root.set(key, reset.get(key))
    return root


def run_online_control(env, value_network, actor, loss_module, optimizer, *, episodes: int, n_steps: int = 1,
                       progress=None, max_steps: int | None = None, after_update=None,
                       choose_next_first: bool | None = None, on_episode_end=None) -> EpisodeStats:
    """Run online TD control until every run has finished ``episodes`` episodes.

    Args:
        env: a batched environment, ``batch_size = [n_runs]``, with integer or feature observations.
        value_network: writes ``action_value`` from ``observation`` (QTable, linear head, ...).
        actor: reads ``action_value``, writes ``action`` (e.g. :class:`~components.modules.EpsilonGreedyActor`);
            its ``step()`` and ``episode_done(mask)`` are called to advance its ε schedule.
        loss_module: a :class:`~components.objectives.ActionValueLoss` (or any loss with the same keys and a
            ``needs_next_action`` attribute) whose ``loss_td`` is minimised.
        optimizer: a torch optimizer over the value network's parameters; SGD with ``lr = α`` gives
            the lecture's update. Ignored if ``after_update`` takes over the update.
        episodes: episodes per run (the budget).
        n_steps: n of n-step methods (1 = one-step).
        progress: an optional tqdm-like bar; it is advanced by finished episodes (of the slowest run), and
            its postfix shows ``return``, the mean of the runs' last finished episodes (:class:`ProgressSignal`).
        max_steps: optional cap on batched env steps, a safety net for policies that never finish.
        after_update: optional ``after_update(batch, loss_output)`` called after each update, e.g. to
            apply eligibility traces instead of the plain gradient step.
        choose_next_first: choose ``A'`` before the update (default: ``loss_module.needs_next_action``,
            i.e. for SARSA). Watkins's Q(λ) also needs it first, to know whether ``A'`` is greedy.
        on_episode_end: optional ``on_episode_end(stats)`` called after every step in which an episode
            ended, e.g. an :class:`OnlineProgress` that writes the curve and checkpoints as the run goes.

    Returns:
        the :class:`~components.loops.episodes.EpisodeStats` of all runs.
    """
    n_runs = env.batch_size[0]
    policy = TensorDictSequential(value_network, actor)
    stats = EpisodeStats(n_runs, episodes)
    window = NStepWindow(n_steps, n_runs)
    choose_first = getattr(loss_module, "needs_next_action", False) if choose_next_first is None else choose_next_first

    with single_thread():
        _loop(env, policy, actor, loss_module, optimizer, stats, window, episodes, choose_first, progress,
              max_steps, after_update, on_episode_end)
    return stats


def _loop(env, policy, actor, loss_module, optimizer, stats, window, episodes, choose_first, progress,
          max_steps, after_update, on_episode_end) -> None:
    n_runs = env.batch_size[0]
    td = env.reset()
    with torch.no_grad():
        policy(td)
    bar = EpisodeBar(progress, episodes)
    signal = ProgressSignal(progress)
    while not stats.all_finished:
        if max_steps is not None and stats.steps >= max_steps:
            break
        td = env.step(td)
        next_td = td.get("next")
        if choose_first:
            with torch.no_grad():
                policy(next_td)  # A' from S', written to ("next", "action")
        window.push(td)
        batch = window.data.copy()  # shallow: the loss writes td_error, the window keeps its keys
        due = window.due()
        learning = (stats.finished < episodes)[:, None]  # runs past their budget stop learning
        due_and_learning = due & learning
        if due_and_learning.any():
            batch.set("update_mask", due_and_learning)
            output = loss_module(batch)
            check_finite(stats.steps, loss=output["loss_td"])
            if after_update is None:
                optimizer.zero_grad()
                output["loss_td"].backward()
                optimizer.step()
            else:
                after_update(batch, output)
        window.discard(due)

        done = next_td.get("done").reshape(n_runs)
        any_done = bool(done.any())
        stats.update(next_td.get("reward"), done)
        actor.step()
        actor.episode_done(done)
        if any_done:
            if on_episode_end is not None:
                on_episode_end(stats)
            signal.show(lambda: {"return": last_episode_return(stats)})

        # S ← S', A ← A' (chosen now for Q-learning and Expected SARSA); reset finished runs.
        root = next_td.exclude("reward").clone()
        if any_done:
            reset_finished(env, root, done)
        if choose_first:  # A' was chosen before the update; only runs that restarted need a new action
            if any_done:
                with torch.no_grad():
                    fresh = policy(root.clone())
                for key in fresh.keys():
                    if key not in ("observation", "done", "terminated", "truncated"):
                        old, new = root.get(key), fresh.get(key)
                        restarted = done.reshape(n_runs, *([1] * (old.ndim - 1)))
                        root.set(key, torch.where(restarted, new, old))
        else:
            with torch.no_grad():
                root = policy(root)
        td = root

        bar.update(stats.finished)
    signal.show(lambda: {"return": last_episode_return(stats)}, force=True)  # the bar's last word is current
