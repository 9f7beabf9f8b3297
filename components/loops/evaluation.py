"""Greedy evaluation: the return of a trained policy's episodes without exploration.

Training returns of an ε-greedy agent include its exploratory actions; what a policy *is worth* is the
return of its greedy episodes. DQN-style benchmarks report this "evaluation return" (greedy or nearly so)
at fixed numbers of env steps, and so do the kit's learning benchmarks. :func:`evaluate_policy` plays
``episodes`` episodes in every copy of a batched env under ``ExplorationType.DETERMINISTIC`` (so the kit's
:class:`~components.modules.EpsilonGreedyActor` acts greedily) and returns each copy's returns.
"""

from __future__ import annotations

import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type

from components.checks import check_count
from components.loops.online import reset_finished
from components.loops.threads import single_thread

__all__ = ["evaluate_policy", "GreedyMilestones"]


def evaluate_policy(env, policy, *, episodes: int = 1, max_steps: int = 100_000, with_terminated: bool = False):
    """Returns ``[n_copies, episodes]`` of ``policy`` acting deterministically in the batched ``env``.

    Every copy plays ``episodes`` complete episodes (copies that finish early are reset on their own
    and wait once they have played their share). ``max_steps`` is a time limit on each round of
    episodes, for a policy that never ends one (a greedy mountain-car policy that is stuck): an episode
    still running then is cut there and its return so far counts.

    With ``with_terminated=True`` it returns ``(returns, terminated)``: ``terminated [n_copies, episodes]``
    is True where the episode ended by termination (a goal reached, a fall), False where the env's time
    limit or ``max_steps`` cut it.

    Raises:
        ValueError: ``episodes`` or ``max_steps`` below 1, or an env that is not batched (``batch_size=[n]``).
    """
    check_count(episodes, "episodes")
    check_count(max_steps, "max_steps")
    if len(env.batch_size) != 1:
        raise ValueError(f"env must be batched with batch_size=[n_copies], got {list(env.batch_size)}")
    n = env.batch_size[0]
    returns = torch.zeros(n, episodes, dtype=torch.float64)
    terminated = torch.zeros(n, episodes, dtype=torch.bool)
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC), single_thread():
        for k in range(episodes):
            td = env.reset()
            running = torch.ones(n, dtype=torch.bool)
            for _ in range(max_steps):
                td = env.step(policy(td))
                reward = td.get(("next", "reward")).reshape(n).double()
                returns[:, k] += torch.where(running, reward, torch.zeros_like(reward))
                if with_terminated:
                    terminated[:, k] |= running & td.get(("next", "terminated")).reshape(n)
                running &= ~td.get(("next", "done")).reshape(n)
                if not running.any():
                    break
                root = td.get("next").exclude("reward")
                done = td.get(("next", "done")).reshape(n)
                if done.any():  # a finished copy restarts (its steps no longer count) so the batch can go on
                    reset_finished(env, root, done)
                td = root
    return (returns, terminated) if with_terminated else returns


class GreedyMilestones:
    """An ``on_episode_end(stats)`` callback: every ``every`` episodes (of the slowest run), the greedy return of
    each run's policy on a separate env, and the first episode count at which it reached ``threshold``.

    This is how a "solved" criterion such as CartPole-v1's 475 is measured on independent runs: each run's
    policy (its own parameters) plays ``episodes`` greedy episodes in its copy of ``env``, a batched env with one
    copy per run that training never touches (so an online learner's episodes are not interrupted).

    Args:
        env: the evaluation env, ``batch_size = [n_runs]``.
        policy: the runs' policy (acting greedily under ``ExplorationType.DETERMINISTIC``).
        every: episodes between evaluations.
        threshold: the greedy return (mean over the ``episodes``) that counts as reached.
        episodes: greedy episodes per evaluation.
        max_steps: time limit of a greedy episode.

    Attributes:
        reached: ``[n_runs]`` the episode count at the first evaluation at or above ``threshold`` (0: not yet).
        history: ``[(episodes, greedy returns [n_runs])]`` of every evaluation.
    """

    def __init__(self, env, policy, *, every: int, threshold: float, episodes: int = 1, max_steps: int = 100_000):
        self.env, self.policy = env, policy
        self.every = check_count(every, "every")
        self.episodes, self.max_steps = check_count(episodes, "episodes"), check_count(max_steps, "max_steps")
        self.threshold = float(threshold)
        self.reached = torch.zeros(env.batch_size[0], dtype=torch.long)
        self.history: list[tuple[int, torch.Tensor]] = []

    def __call__(self, stats) -> None:
        done = int(stats.finished.min())
        if done < self.every * (len(self.history) + 1):
            return
        greedy = evaluate_policy(self.env, self.policy, episodes=self.episodes, max_steps=self.max_steps).mean(1)
        self.history.append((done, greedy))
        first = (self.reached == 0) & (greedy >= self.threshold)
        self.reached[first] = done

    @property
    def all_reached(self) -> bool:
        return bool((self.reached > 0).all())
