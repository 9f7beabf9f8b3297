"""Mountain Car (Sutton & Barto, 2nd ed., §10.1, Example 10.1) as a batched, pure-torch TorchRL environment.

An under-powered car sits in a valley and must reach the top of the hill on the right. Gravity is
stronger than the engine, so the car has to rock back and forth to build up momentum. The state is the
position ``x`` and the velocity ``ẋ``; the three actions are full throttle reverse, zero throttle and full
throttle forward, ``A ∈ {-1, 0, +1}`` (action indices 0, 1, 2). The book's dynamics:

    ẋ_{t+1} = bound[ẋ_t + 0.001 A_t − 0.0025 cos(3 x_t)],     ẋ ∈ [−0.07, 0.07]
    x_{t+1} = bound[x_t + ẋ_{t+1}],                            x ∈ [−1.2, 0.5]

When ``x_{t+1}`` reaches the left bound the velocity is reset to zero; when it reaches the right bound
(``x_{t+1} ≥ 0.5``) the goal is reached and the episode terminates. The reward is −1 on every step, γ = 1,
and each episode starts at a position drawn uniformly from ``[−0.6, −0.4)`` with zero velocity.
Gymnasium's ``MountainCar-v0`` uses the same equations and start, with a 200-step time limit (the book
has none), and clips the position at 0.6 instead of 0.5, which only changes the last, terminal observation.

Every step of every copy is one tensor expression, so ``batch_size=[100]`` runs 100 independent copies
(100 runs of an experiment) for the price of one. The state is kept in float64, as the book's and
Gymnasium's reference implementations compute it, and reported as a float32 ``observation``.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from components.functional.sampling import spawn_seeds

__all__ = ["MountainCar"]


class MountainCar(EnvBase):
    """Sutton & Barto's Mountain Car with ``batch_size`` independent copies.

    Keys (TorchRL's): ``observation`` is ``[position, velocity]`` (float32, ``[*batch, 2]``), ``action`` the
    integer throttle index 0 = reverse, 1 = zero, 2 = forward (int64, ``[*batch]``; the throttle is
    ``action - 1``), ``("next", "reward")`` is −1 (``[*batch, 1]``), ``done``/``terminated``/``truncated``
    ``[*batch, 1]``. An episode terminates when the car reaches ``x = 0.5``; it is truncated only by a time
    limit (``max_steps`` or a :class:`torchrl.envs.StepCounter` transform). Copies reset independently
    (``"_reset"`` mask), so TorchRL rollouts and collectors with auto-reset work.

    A uniformly random policy rarely reaches the goal (about a third of its episodes end within 20 000
    steps), and a greedy agent with a poor value estimate may never reach it, so pass ``max_steps``
    (Gymnasium uses 200) or cap ``rollout(max_steps=...)`` when an episode must end. The book's runs have
    no time limit: its agents start with optimistic values (zero, while every reward is −1), which
    drives them to the goal. Hence the default ``None``.

    Args:
        batch_size: shape of the batch of independent copies, e.g. ``[100]``.
        max_steps: optional time limit; the step that reaches it is marked ``truncated`` (not terminated).
        seed: seed of the env's own random generator (start positions); the same seed gives the same episodes.
        name: task name shown in messages.

    Attributes:
        gamma: the task's discount factor (1.0).
        n_actions: 3.
        throttles: the throttle of each action index, ``tensor([-1., 0., 1.])``.
        low, high: the observation bounds ``[−1.2, −0.07]`` and ``[0.5, 0.07]`` (also in the Bounded spec,
            so :class:`~components.envs.discretize.StateDiscretizer` and tile coders can read them).
    """

    MIN_POSITION = -1.2
    MAX_POSITION = 0.5
    MAX_SPEED = 0.07
    GOAL_POSITION = 0.5
    FORCE = 0.001
    GRAVITY = 0.0025
    START_LOW = -0.6
    START_HIGH = -0.4

    gamma = 1.0
    n_actions = 3
    batch_locked = True

    def __init__(
        self,
        batch_size: Sequence[int] | torch.Size = (),
        *,
        max_steps: int | None = None,
        seed: int | None = 0,
        name: str = "mountain-car",
        device=None,
    ):
        if max_steps is not None and (isinstance(max_steps, bool) or int(max_steps) != max_steps or max_steps < 1):
            raise ValueError(f"max_steps must be a positive integer or None, got {max_steps!r}")
        super().__init__(device=device, batch_size=torch.Size(batch_size))
        self.max_steps = None if max_steps is None else int(max_steps)
        self.name = name
        self.throttles = torch.tensor([-1.0, 0.0, 1.0])
        self.low = torch.tensor([self.MIN_POSITION, -self.MAX_SPEED])
        self.high = torch.tensor([self.MAX_POSITION, self.MAX_SPEED])
        self._position = torch.zeros(self.batch_size, dtype=torch.float64)
        self._velocity = torch.zeros(self.batch_size, dtype=torch.float64)
        self._steps = torch.zeros(self.batch_size, dtype=torch.long)
        self._rng = torch.Generator()
        self._make_specs()
        self.set_seed(0 if seed is None else seed)

    # ------------------------------------------------------------------ state, for tests and exploring starts
    @property
    def state(self) -> torch.Tensor:
        """The current ``[position, velocity]`` of every copy, float64 ``[*batch, 2]`` (a copy)."""
        return torch.stack([self._position, self._velocity], -1)

    def set_state(self, position, velocity=0.0, mask=None) -> None:
        """Put copies of the car at ``position`` with ``velocity`` (numbers or tensors broadcastable to ``batch_size``).

        Positions must lie in ``[−1.2, 0.5)`` (0.5 is the terminal goal) and velocities in ``[−0.07, 0.07]``;
        values within float32 rounding (1e-6) outside the bounds, as a float32 observation may hold, are
        clipped onto them. With a bool ``mask`` of shape ``batch_size`` only those copies move (and restart
        their step count).
        """
        position = torch.as_tensor(position, dtype=torch.float64).expand(self.batch_size).clone()
        velocity = torch.as_tensor(velocity, dtype=torch.float64).expand(self.batch_size).clone()
        slack = 1e-6
        position = torch.where((position < self.MIN_POSITION) & (position >= self.MIN_POSITION - slack),
                               torch.full_like(position, self.MIN_POSITION), position)
        velocity = torch.where((velocity.abs() > self.MAX_SPEED) & (velocity.abs() <= self.MAX_SPEED + slack),
                               velocity.sign() * self.MAX_SPEED, velocity)
        if mask is None:
            mask = torch.ones(self.batch_size, dtype=torch.bool)
        mask = torch.as_tensor(mask, dtype=torch.bool).reshape(self.batch_size)
        bad_x = ((position < self.MIN_POSITION) | (position >= self.GOAL_POSITION))[mask]
        if bad_x.any():
            raise ValueError(
                f"position must lie in [{self.MIN_POSITION}, {self.GOAL_POSITION}) (the goal is terminal), "
                f"got {position[mask][bad_x][:5].tolist()}"
            )
        bad_v = (velocity.abs() > self.MAX_SPEED)[mask]
        if bad_v.any():
            raise ValueError(
                f"velocity must lie in [{-self.MAX_SPEED}, {self.MAX_SPEED}], got {velocity[mask][bad_v][:5].tolist()}"
            )
        self._position = torch.where(mask, position, self._position)
        self._velocity = torch.where(mask, velocity, self._velocity)
        self._steps = torch.where(mask, torch.zeros_like(self._steps), self._steps)

    # ------------------------------------------------------------------ TorchRL plumbing
    def _make_specs(self) -> None:
        batch = self.batch_size
        self.observation_spec = Composite(
            observation=Bounded(
                self.low.expand(*batch, 2).clone(), self.high.expand(*batch, 2).clone(),
                shape=(*batch, 2), dtype=torch.float32,
            ),
            shape=batch,
        )
        self.action_spec = Categorical(self.n_actions, shape=batch, dtype=torch.long)
        self.reward_spec = Unbounded(shape=(*batch, 1), dtype=torch.float32)
        done = Categorical(2, shape=(*batch, 1), dtype=torch.bool)
        self.done_spec = Composite(done=done, terminated=done.clone(), truncated=done.clone(), shape=batch)

    def _set_seed(self, seed: int | None) -> None:
        self._rng.manual_seed(spawn_seeds(seed, 1)[0])  # not seed itself: see spawn_seeds

    def _observation(self) -> torch.Tensor:
        return torch.stack([self._position, self._velocity], -1).to(torch.float32)

    def _reset(self, tensordict: TensorDictBase | None) -> TensorDictBase:
        uniform = torch.rand(self.batch_size, generator=self._rng, dtype=torch.float64)
        fresh = self.START_LOW + (self.START_HIGH - self.START_LOW) * uniform
        reset_mask = None
        if tensordict is not None and "_reset" in tensordict.keys():
            reset_mask = tensordict.get("_reset").reshape(self.batch_size)
        if reset_mask is None:
            reset_mask = torch.ones(self.batch_size, dtype=torch.bool)
        self._position = torch.where(reset_mask, fresh, self._position)
        self._velocity = torch.where(reset_mask, torch.zeros_like(self._velocity), self._velocity)
        self._steps = torch.where(reset_mask, torch.zeros_like(self._steps), self._steps)
        false = torch.zeros(*self.batch_size, 1, dtype=torch.bool)
        return TensorDict(
            {"observation": self._observation(), "done": false, "terminated": false.clone(),
             "truncated": false.clone()},
            batch_size=self.batch_size,
        )

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get("action").reshape(self.batch_size).long()
        if ((action < 0) | (action >= self.n_actions)).any():
            raise ValueError(
                f"'action' must be 0 (reverse), 1 (zero throttle) or 2 (forward), got {action.unique().tolist()}"
            )
        throttle = (action - 1).to(torch.float64)
        x, v = self._position, self._velocity
        v = (v + self.FORCE * throttle - self.GRAVITY * torch.cos(3 * x)).clamp(-self.MAX_SPEED, self.MAX_SPEED)
        x = (x + v).clamp(self.MIN_POSITION, self.MAX_POSITION)
        v = torch.where(x <= self.MIN_POSITION, torch.zeros_like(v), v)  # inelastic wall on the left
        self._position, self._velocity = x, v
        self._steps = self._steps + 1
        terminated = x >= self.GOAL_POSITION
        if self.max_steps is None:
            truncated = torch.zeros_like(terminated)
        else:
            truncated = (self._steps >= self.max_steps) & ~terminated
        return TensorDict(
            {
                "observation": self._observation(),
                "reward": torch.full((*self.batch_size, 1), -1.0, dtype=torch.float32),
                "done": (terminated | truncated).unsqueeze(-1),
                "terminated": terminated.unsqueeze(-1),
                "truncated": truncated.unsqueeze(-1),
            },
            batch_size=self.batch_size,
        )

    def __repr__(self) -> str:
        return f"MountainCar(name={self.name!r}, batch_size={tuple(self.batch_size)}, max_steps={self.max_steps})"
