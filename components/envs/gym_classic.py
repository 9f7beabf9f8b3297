"""Gymnasium classic control (``CartPole-v1``, ``MountainCar-v0``, ``Acrobot-v1``) as a batched TorchRL env.

:class:`GymClassic` is a thin wrapper in the style of :class:`~components.envs.dm_control.DMControl`
(it shares its :class:`~components.envs.dm_control.LoopedEnv` machinery): ``batch_size=[n]`` copies
made with ``gymnasium.make`` and stepped in a Python loop, a flat float32 ``observation``, an integer
``action`` with a :class:`~torchrl.data.Categorical` spec (``int64 [*batch]``, the index of the
discrete action, like the finite MDPs), float32 ``("next", "reward")`` ``[*batch, 1]``,
``terminated`` from the task (the pole fell, the car reached the flag, the acrobot swung up),
``truncated`` from gymnasium's ``TimeLimit`` (500 / 200 / 500 steps, or ``max_steps``), and the
``episode_reward`` / ``step_count`` bookkeeping of ``DMControl``.

Why not TorchRL's :class:`~torchrl.envs.GymEnv`: its per-step conversions cost many times a classic-control
step; this wrapper writes into numpy buffers and has the fast
:meth:`~components.envs.dm_control.LoopedEnv.rollout` (measured in :doc:`/continuous`).

Seeding: copy ``i``'s first reset after ``set_seed(seed)`` is ``reset(seed=s_i)``
(``s_i = SeedSequence(seed).generate_state(n)[i]``), later resets continue that generator.
"""

from __future__ import annotations

import difflib
import math
from collections.abc import Sequence

import numpy as np
import torch
from torchrl.data import Categorical

from components.envs.dm_control import LoopedEnv

__all__ = ["GymClassic", "GYM_CLASSIC_TASKS"]

GYM_CLASSIC_TASKS: dict[str, str] = {
    "CartPole-v1": "gymnasium cart-pole: keep the pole up, +1 per step, 2 actions, 500 steps",
    "MountainCar-v0": "gymnasium mountain car (Sutton & Barto Example 10.1): -1 per step, 3 actions, 200 steps",
    "Acrobot-v1": "gymnasium acrobot: swing the tip above the bar, -1 per step, 3 actions, 500 steps",
}
"""The gymnasium ids :func:`~components.envs.tasks.make_env` routes here, with a line about each."""


class GymClassic(LoopedEnv):
    """A gymnasium classic-control task (Box observation, Discrete action) as a batched TorchRL env.

    Args:
        task: a gymnasium id, one of :data:`GYM_CLASSIC_TASKS` (other ids with a flat Box observation
            and a Discrete action work too).
        batch_size: copies, e.g. ``[8]``.
        seed: seed of the copies' first reset (``None``: 0).
        max_steps: time limit (``max_episode_steps`` of ``gymnasium.make``); default the task's own.
        make_kwargs: extra keyword arguments of ``gymnasium.make``.
        device: where the tensors live.
    """

    _discrete = True

    def __init__(self, task: str, batch_size: Sequence[int] | int = (), *, seed: int | None = 0,
                 max_steps: int | None = None, make_kwargs: dict | None = None, device=None):
        import gymnasium as gym

        if task not in gym.registry:
            close = difflib.get_close_matches(str(task), list(GYM_CLASSIC_TASKS), n=3)
            hint = f" Did you mean {', '.join(repr(c) for c in close)}?" if close else ""
            raise ValueError(f"unknown gymnasium task {task!r}.{hint} Classic control: {', '.join(GYM_CLASSIC_TASKS)}")
        if max_steps is not None and (int(max_steps) != max_steps or max_steps < 1):
            raise ValueError(f"max_steps must be a positive integer or None, got {max_steps!r}")
        if isinstance(batch_size, int):
            batch_size = (batch_size,)
        super().__init__(device=device, batch_size=torch.Size(batch_size))
        kwargs = dict(make_kwargs or {})
        if max_steps is not None:
            kwargs["max_episode_steps"] = int(max_steps)
        n = math.prod(self.batch_size)
        self._envs = [gym.make(task, **kwargs) for _ in range(n)]
        env = self._envs[0]
        if not isinstance(env.action_space, gym.spaces.Discrete) or not isinstance(
                env.observation_space, gym.spaces.Box):
            raise ValueError(f"{task}: GymClassic needs a Box observation and a Discrete action, got "
                             f"{env.observation_space} and {env.action_space}")
        if env.action_space.start != 0:
            raise ValueError(f"{task}: Discrete actions must start at 0, got start={env.action_space.start}")
        self.name = task
        self.max_steps = max_steps
        self._obs_dim = math.prod(env.observation_space.shape)
        self._action_spec_1 = Categorical(int(env.action_space.n), shape=(), dtype=torch.long)
        self._limit = None  # gymnasium's TimeLimit truncates
        self._episode_steps = env.spec.max_episode_steps if env.spec is not None else None
        self._seeds: list[int | None] = [None] * n
        self._finish_init(seed)

    @property
    def episode_steps(self) -> int | None:
        """The time limit in steps (gymnasium's ``max_episode_steps``)."""
        return self._episode_steps

    @property
    def gym_envs(self) -> list:
        """The underlying gymnasium environment of every copy."""
        return list(self._envs)

    @property
    def n_actions(self) -> int:
        return int(self._action_spec_1.space.n)

    def render(self, index: int = 0) -> np.ndarray:
        """An RGB frame ``uint8 [H, W, 3]`` of copy ``index`` (gymnasium's ``rgb_array``; needs pygame)."""
        from gymnasium.error import DependencyNotInstalled

        env = self._envs[index].unwrapped
        env.render_mode = "rgb_array"
        try:
            return env.render()
        except DependencyNotInstalled as err:
            raise ImportError(f"rendering {self.name} needs pygame (pip install 'gymnasium[classic-control]')") from err

    def _copy_reset(self, i, row):
        seed, self._seeds[i] = self._seeds[i], None
        obs, _ = self._envs[i].reset(seed=seed)
        row[:] = obs.ravel()

    def _copy_step(self, i, action, row):
        obs, reward, terminated, truncated, _ = self._envs[i].step(action)
        row[:] = obs.ravel()
        return reward, terminated, truncated

    def _copy_seed(self, i, seed):
        self._seeds[i] = seed

    def __repr__(self) -> str:
        return (f"GymClassic(task={self.name!r}, batch_size={tuple(self.batch_size)}, "
                f"observation={self._obs_dim}, n_actions={self.n_actions}, episode_steps={self._episode_steps})")
