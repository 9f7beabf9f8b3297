"""The episodic loop of Monte-Carlo policy gradients (REINFORCE) over a batch of independent runs.

Sutton & Barto's REINFORCE box (2nd ed., §13.3, §13.4), with the runs as a batch dimension::

    Loop for each episode:
        generate an episode S_0, A_0, R_1, ..., S_{T−1}, A_{T−1}, R_T following π(·|·, θ)   <- play_episodes
        loop for each step t = 0, ..., T − 1:                                             <- loss.backward()
            G ← Σ_{k=t+1}^{T} γ^{k−t−1} R_k;  δ ← G − v̂(S_t, w)
            w ← w + α^w δ ∇v̂(S_t, w);  θ ← θ + α^θ γ^t δ ∇ ln π(A_t|S_t, θ)             <- optimizers' step()

Every run plays one whole episode; the runs that finish early wait (their later steps are masked out)
until the last one has finished; then one update from all runs' episodes
(:class:`~components.objectives.PolicyGradientLoss` summed over runs gives each run its own update).

**Stepping.** :func:`play_episodes` is TorchRL's ``env.rollout(max_steps, policy,
break_when_any_done=False, break_when_all_done=True)`` through :func:`components.data.collect_episodes`:
in torchrl 0.15 a sub-env that is done is not stepped again (TorchRL's partial steps; its later rows
repeat its last transition) and the rollout stops once every sub-env is done, so the mask "not after the
run's first done" (``("collector", "mask")``) marks exactly one episode per run. The actions are sampled
(``ExplorationType.RANDOM``) without gradients: the loss recomputes the log-probabilities.

**Time limit.** An episode still running after ``max_steps`` steps is cut there: its last step is marked
``("next", "truncated")`` and ``("next", "done")``, and its return is the sum of the rewards up to the
cut (the reward-to-go stops there; nothing is bootstrapped).

**Devices** (:mod:`components.loops.devices`). The episodes are played in the CPU env by ``acting_actor``
(the actor itself by default; a CPU copy of it for a learner on a GPU). Per batch of episodes, two things cross
between the CPU and ``device``: the trajectory goes to the device once, after the episode statistics are read
from it on the CPU, for the loss and the update (the loss rescores the actions with ``actor.get_dist``, so the
gradients reach the learner); after the update the acting copy takes the learner's weights once
(:func:`~components.loops.devices.copy_weights_`, one copy per tensor). Nothing crosses per env step, and the
NaN check of the loss is the update's one read back to the host. On the CPU nothing moves and nothing is copied.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from torchrl.envs.utils import ExplorationType, set_exploration_type

from components.checks import check_count, check_finite
from components.data.episodes import collect_episodes
from components.loops.devices import copy_weights_
from components.loops.episodes import EpisodeStats
from components.loops.online import ProgressSignal, last_episode_return

__all__ = ["play_episodes", "run_episodic_policy_gradient", "MASK_KEY"]

MASK_KEY = ("collector", "mask")
"""Where :func:`play_episodes` writes the valid steps (TorchRL's key, which the Monte-Carlo losses read)."""


def play_episodes(env, policy, max_steps: int, *, greedy: bool = False) -> tuple[TensorDictBase, torch.Tensor]:
    """One whole episode of every run, sampled from ``policy``: ``(trajectory [*batch, T], mask [*batch, T])``.

    ``T`` is the longest episode (at most ``max_steps``); ``mask`` is True at the steps of each run's
    episode and False after it ended (also stored in the trajectory under :data:`MASK_KEY`). An episode
    cut by ``max_steps`` has its last step marked truncated and done. ``greedy=True`` acts with the policy's
    deterministic action (``ExplorationType.DETERMINISTIC``: the mode of a categorical) instead of a sample.
    """
    max_steps = check_count(max_steps, "max_steps")
    exploration = ExplorationType.DETERMINISTIC if greedy else ExplorationType.RANDOM
    with torch.no_grad(), set_exploration_type(exploration):
        trajectory = collect_episodes(env, policy, max_steps)
    mask = trajectory.get(MASK_KEY)
    done = trajectory.get(("next", "done"))
    cut = mask[..., -1] & ~done[..., -1, :].reshape(mask.shape[:-1])  # still running at the last step
    if cut.any():
        truncated = trajectory.get(("next", "truncated"), torch.zeros_like(done))
        last = (Ellipsis, -1, slice(None))
        truncated[last] |= cut.unsqueeze(-1)
        done[last] |= cut.unsqueeze(-1)
        trajectory.set(("next", "truncated"), truncated)
        trajectory.set(("next", "done"), done)
    return trajectory, mask


def run_episodic_policy_gradient(env, actor, loss_module, optimizers, *, episodes: int, max_steps: int,
                                 progress=None, on_episode_end=None, acting_actor=None,
                                 device: torch.device | str | None = None) -> EpisodeStats:
    """Play ``episodes`` episodes in every run, with one policy-gradient update after each batch of episodes.

    Args:
        env: a batched environment, ``batch_size = [n_runs]``.
        actor: a TorchRL probabilistic actor (e.g. a ``ProbabilisticActor`` over a
            :class:`~components.modules.QTable` writing ``logits``); it acts and is scored by the loss.
        loss_module: a :class:`~components.objectives.PolicyGradientLoss` (or any loss reading the
            trajectory and its mask); the sum of its ``loss_*`` outputs is backpropagated.
        optimizers: one torch optimizer or several, each stepped after every update: e.g.
            ``SGD(actor.parameters(), lr=α^θ)`` and ``SGD(critic.parameters(), lr=α^w)``, the book's two
            step sizes.
        episodes: episodes per run (= updates).
        max_steps: the longest episode; one still running then is cut (truncated, see the module).
        progress: an optional tqdm-like bar, advanced by one per batch of episodes, its postfix showing the
            mean return of the last episodes.
        on_episode_end: optional ``on_episode_end(stats)`` called after each update (and after the acting
            copy took its weights).
        acting_actor: the policy that plays the episodes in the (CPU) env, a copy of ``actor`` with the same
            parameters (:func:`~components.loops.devices.acting_copy`); it takes ``actor``'s weights after every
            update. Default: ``actor`` itself (the learner acts; nothing is copied).
        device: where the trajectory goes for the loss and the update: the learner's device (``actor``'s,
            ``loss_module``'s and the optimizers'). Default None: it stays where the env made it (the CPU).

    Returns:
        the :class:`~components.loops.episodes.EpisodeStats` of all runs: the undiscounted return and length
        of every run's every episode.

    Raises:
        NonFiniteError: the loss became NaN or infinite (names the episode as the step).
    """
    episodes = check_count(episodes, "episodes")
    if isinstance(optimizers, torch.optim.Optimizer):
        optimizers = [optimizers]
    optimizers: Sequence[torch.optim.Optimizer] = list(optimizers)
    n_runs = env.batch_size.numel()
    stats = EpisodeStats(n_runs, episodes)
    signal = ProgressSignal(progress)
    acting_actor = actor if acting_actor is None else acting_actor
    device = None if device is None else torch.device(device)
    for episode in range(episodes):
        trajectory, mask = play_episodes(env, acting_actor, max_steps)
        rewards = trajectory.get(("next", "reward")).reshape(mask.shape)
        returns = torch.where(mask, rewards, torch.zeros_like(rewards)).sum(-1)
        stats.record(returns.reshape(n_runs), mask.sum(-1).reshape(n_runs), steps=mask.shape[-1])

        if device is not None and trajectory.device != device:
            trajectory = trajectory.to(device)  # the batch's one transfer to the learner
        output = loss_module(trajectory)
        total = sum(output.get(key) for key in output.keys() if key.startswith("loss_"))
        check_finite(episode, loss=total)
        for optimizer in optimizers:
            optimizer.zero_grad()
        total.backward()
        for optimizer in optimizers:
            optimizer.step()
        copy_weights_(actor, acting_actor)  # the next episodes are played with the new weights

        if progress is not None:
            progress.update(1)
        signal.show(lambda: {"return": last_episode_return(stats)})
        if on_episode_end is not None:
            on_episode_end(stats)
    signal.show(lambda: {"return": last_episode_return(stats)}, force=True)
    return stats
