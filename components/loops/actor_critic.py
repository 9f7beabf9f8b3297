"""The online loop of actor-critic methods, for a batch of independent runs.

Sutton & Barto's one-step actor-critic box (2nd ed., §13.5; §13.6 with eligibility traces), with the runs
as a batch dimension::

    Loop for each episode:
        initialise S (first state of the episode); I ← 1
        loop while S is not terminal:
            A ~ π(·|S, θ); take A, observe S', R                      <- actor (sampling, no grad); env.step
            δ ← R + γ v̂(S', w) − v̂(S, w)                              <- the loss (or the traces' step)
            w ← w + α^w δ ∇v̂(S, w);  θ ← θ + α^θ I δ ∇ ln π(A|S, θ)   <- optimizers' step() (or the traces)
            I ← γ I;  S ← S'

``I = γ^t`` is kept as the step count ``t`` of every run's episode, written into each transition under the
loss's ``step_count`` key (0 at an episode's first step). Finished runs are reset in place
(:func:`~components.loops.online.reset_finished`, as :func:`~components.loops.online.run_online_control`
does), and each run stops learning when it has finished its ``episodes`` (its transitions are masked
out of the update); the batch steps on until every run is done.

**Devices** (``device``, :mod:`components.loops.devices`). The learner updates after every step, so the policy
that acts must have its weights of this very step: on a device the learner acts there itself (a CPU copy
would need the weights copied back after every step). The env steps on the CPU, and per step two transfers
are inherent in an online learner: the sampled action comes back to the CPU for ``env.step``, and the step's
outcome (``"next"``: S', R, the done flags) goes to the device, where the update runs and where S' is read to
act at the next step. At the steps where some run's episode ends, the root with the reset observations goes to
the device as well (once, whole). The step counts ``t`` and the learning mask live on the device; the episode
statistics read the CPU's copy of the outcome, so nothing is read back for them. With ``device`` None or the
CPU nothing moves: the loop is the CPU loop it was.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type, step_mdp

from components.checks import check_count, check_finite
from components.loops.devices import ACTING_DEVICE
from components.loops.episodes import EpisodeStats
from components.loops.online import EpisodeBar, ProgressSignal, last_episode_return, reset_finished
from components.loops.threads import single_thread

__all__ = ["run_online_actor_critic"]


def run_online_actor_critic(env, actor, loss_or_updater, optimizers=None, *, episodes: int,
                            max_steps: int | None = None, progress=None, on_episode_end=None,
                            device: torch.device | str | None = None) -> EpisodeStats:
    """Run an online actor-critic until every run has finished ``episodes`` episodes.

    Args:
        env: a batched environment, ``batch_size = [n_runs]`` (terminated and truncated flags: a truncated
            step bootstraps, a terminated one does not).
        actor: a TorchRL probabilistic actor (e.g. :func:`~components.modules.softmax_table_policy`); it acts
            with ``ExplorationType.RANDOM`` (sampling) and no gradient.
        loss_or_updater: an :class:`~components.objectives.ActorCriticLoss` (the sum of its ``loss_*`` outputs
            is backpropagated and every optimizer stepped after each batched step), or an updater with
            ``step(transition)`` and ``reset(mask)`` such as :class:`~components.objectives.ActorCriticTraces`
            (then ``optimizers`` must be None). Its ``tensor_keys`` name the mask and step-count keys written.
        optimizers: one torch optimizer or several (e.g. ``SGD(actor.parameters(), lr=α^θ)`` and
            ``SGD(critic.parameters(), lr=α^w)``); only with a loss.
        episodes: episodes per run (the budget).
        max_steps: optional cap on batched env steps, a safety net for policies that never finish.
        progress: an optional tqdm-like bar, advanced by finished episodes of the slowest run, its postfix
            showing the mean return of the runs' last finished episodes.
        on_episode_end: optional ``on_episode_end(stats)`` called after every step in which an episode ended.
        device: where ``actor`` and the learner (its critic, optimizers or traces) are: the actor acts there and
            the update runs there, the env steps on the CPU (see the module for what moves). Default None: the
            CPU, nothing moves.

    Returns:
        the :class:`~components.loops.episodes.EpisodeStats` of all runs.

    Raises:
        ValueError: optimizers missing for a loss, or given with an updater; a bad ``episodes`` or ``max_steps``.
        NonFiniteError: the loss became NaN or infinite (names the batched step).
    """
    episodes = check_count(episodes, "episodes")
    if max_steps is not None:
        max_steps = check_count(max_steps, "max_steps")
    is_updater = hasattr(loss_or_updater, "step") and hasattr(loss_or_updater, "reset")
    if is_updater and optimizers is not None:
        raise ValueError(f"{type(loss_or_updater).__name__} updates the parameters itself: pass optimizers=None")
    if not is_updater:
        if optimizers is None:
            raise ValueError("a loss needs optimizers (e.g. SGD over the actor's and the critic's parameters)")
        optimizers = [optimizers] if isinstance(optimizers, torch.optim.Optimizer) else list(optimizers)
    n_runs = env.batch_size.numel()
    stats = EpisodeStats(n_runs, episodes)
    with single_thread():
        _loop(env, actor, loss_or_updater, is_updater, optimizers, stats, episodes, max_steps, progress,
              on_episode_end, ACTING_DEVICE if device is None else torch.device(device))
    return stats


def _loop(env, actor, learner, is_updater: bool, optimizers: Sequence | None, stats: EpisodeStats, episodes: int,
          max_steps, progress, on_episode_end, device: torch.device) -> None:
    n_runs = env.batch_size.numel()
    keys = learner.tensor_keys
    bar, signal = EpisodeBar(progress, episodes), ProgressSignal(progress)
    apart = device != ACTING_DEVICE  # the learner acts on another device than the env's
    step_count = torch.zeros(n_runs, dtype=torch.long, device=device)  # t of every run's episode: I = γ^t
    if is_updater:
        learner.reset()
    td = env.reset()
    acting_td = td.to(device) if apart else td  # the learner's view of the root (on the CPU: td itself)
    learning = stats.finished < episodes  # runs past their budget stop learning (changes when an episode ends)
    learning_here = learning.to(device)
    while not stats.all_finished:
        if max_steps is not None and stats.steps >= max_steps:
            break
        with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
            acting_td = actor(acting_td)
        if apart:
            td.set(env.action_key, acting_td.get(env.action_key).to(ACTING_DEVICE))  # to the CPU env
        else:
            td = acting_td
        td = env.step(td)
        next_td = td.get("next")
        if apart:
            step_td = acting_td.set("next", next_td.to(device))  # the step's outcome to the learner
        else:
            step_td = td

        if learning.any():
            transition = step_td.copy()  # shallow: the loss writes its outputs there, not into td
            transition.set(keys.step_count, step_count.clone())
            transition.set(keys.mask, learning_here)
            if is_updater:
                learner.step(transition)
            else:
                output = learner(transition)
                total = sum(output.get(key) for key in output.keys() if key.startswith("loss_"))
                check_finite(stats.steps, loss=total)
                for optimizer in optimizers:
                    optimizer.zero_grad()
                total.backward()
                for optimizer in optimizers:
                    optimizer.step()

        done = next_td.get("done").reshape(n_runs)
        done_here = step_td.get(("next", "done")).reshape(n_runs)  # done itself on the CPU
        stats.update(next_td.get("reward"), done)
        if is_updater:
            learner.reset(done_here | ~learning_here)  # new episodes start with z = 0
        step_count = torch.where(done_here, torch.zeros_like(step_count), step_count + 1)
        any_done = bool(done.any())
        if any_done:
            if on_episode_end is not None:
                on_episode_end(stats)
            signal.show(lambda: {"return": last_episode_return(stats)})

        root = step_mdp(td, keep_other=False, exclude_action=True, exclude_reward=True)  # S ← S'
        if any_done:
            reset_finished(env, root, done)
            learning = stats.finished < episodes
            learning_here = learning.to(device)
        td = root
        if apart:  # S' is on the device already, unless some runs were reset
            acting_td = (root.to(device) if any_done else
                         step_mdp(step_td, keep_other=False, exclude_action=True, exclude_reward=True))
        else:
            acting_td = td
        bar.update(stats.finished)
    signal.show(lambda: {"return": last_episode_return(stats)}, force=True)
