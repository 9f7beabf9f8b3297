"""`FiniteMDP`: a batched TorchRL environment that samples from a :class:`FiniteModel`.

Every step of every copy is one vectorised draw ``s' ~ P[s, a, :]`` (inverse-CDF sampling,
:func:`~components.functional.sampling.sample_from_cdf`), so ``batch_size=[1000]`` steps a thousand
independent copies -- a thousand independent runs of an experiment -- for the price of one tensor
operation, with no Python loop. A deterministic model (every ``P[s, a]`` one-hot) is not sampled at all:
its next states and rewards are looked up, and its steps draw no random numbers.

The environment is a plain :class:`torchrl.envs.EnvBase`, so TorchRL's rollouts, collectors, transforms
and ``check_env_specs`` work on it. Its model stays readable: ``env.P``, ``env.R``, ``env.terminal``,
``env.initial``, ``env.gamma`` and ``env.model`` (the :class:`FiniteModel`) are what planners and tests
use.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from components.envs.model import FiniteModel
from components.checks import check_indices
from components.functional.dynamics import FiniteDynamics, finite_dynamics, finite_mdp_start, finite_mdp_step
from components.functional.sampling import spawn_seeds

__all__ = ["FiniteMDP"]


class FiniteMDP(EnvBase):
    """A finite MDP as a TorchRL environment with ``batch_size`` independent copies.

    Keys (TorchRL's): ``observation`` is the integer state index (``int64``, ``[*batch]``),
    ``action`` the integer action index (``[*batch]``), ``("next", "reward")`` ``[*batch, 1]``,
    ``done``/``terminated``/``truncated`` ``[*batch, 1]``. An episode terminates when it enters a
    terminal state; it is truncated only by a time limit (``max_steps`` or a
    :class:`torchrl.envs.StepCounter` transform).

    Args:
        model: the MDP's tensors (``FiniteModel``, unbatched). Use :meth:`from_tensors` to build the
            env straight from ``P``, ``R``, ... tensors.
        batch_size: shape of the batch of independent copies, e.g. ``[100]`` for 100 runs.
        max_steps: optional time limit; the step that reaches it is marked ``truncated``.
        seed: seed of the env's own random generator (the same seed gives the same episodes); the generator
            is seeded with ``spawn_seeds(seed, 1)[0]``, so it never draws in step with one seeded with ``seed``.
        render_fn: optional ``render_fn(env, values=None, policy=None, trajectory=None, ax=None, title=None)``
            returning a matplotlib Figure; default: a bar chart of the values
            (:func:`~components.envs.drawing.draw_state_values`).
        name: task name shown in messages and plots.
    """

    batch_locked = True

    def __init__(
        self,
        model: FiniteModel,
        batch_size: Sequence[int] | torch.Size = (),
        *,
        max_steps: int | None = None,
        seed: int | None = 0,
        render_fn=None,
        name: str = "finite-mdp",
        device=None,
    ):
        if not isinstance(model, FiniteModel):
            raise TypeError(f"model must be a FiniteModel, got {type(model).__name__}")
        if model.batch_shape:
            raise ValueError(
                "FiniteMDP takes one model (no batch dimensions); its copies come from batch_size. "
                f"Got a model with batch shape {tuple(model.batch_shape)}"
            )
        if max_steps is not None and (int(max_steps) != max_steps or max_steps < 1):
            raise ValueError(f"max_steps must be a positive integer or None, got {max_steps!r}")
        super().__init__(device=device, batch_size=torch.Size(batch_size))
        self.model = model
        self.max_steps = max_steps
        self.name = name
        self._render_fn = render_fn
        # The step's tables (cumulative P, and for a deterministic model -- every row of P one-hot, as in the
        # grid worlds and cliff walking -- the next state and reward of each pair, looked up without a draw).
        self._dynamics = finite_dynamics(model.P, model.R, model.terminal, model.initial, max_steps)
        self._state = torch.zeros(self.batch_size, dtype=torch.long)
        self._steps = torch.zeros(self.batch_size, dtype=torch.long)
        self._rng = torch.Generator()
        self._make_specs()
        self.set_seed(0 if seed is None else seed)

    @classmethod
    def from_tensors(cls, P, R, terminal=None, initial=None, gamma=1.0, *, state_names=None,
                     action_names=None, **env_kwargs) -> "FiniteMDP":
        """Check the tensors (see :meth:`FiniteModel.from_tensors`) and build the environment."""
        model = FiniteModel.from_tensors(
            P, R, terminal, initial, gamma, state_names=state_names, action_names=action_names
        )
        return cls(model, **env_kwargs)

    # ------------------------------------------------------------------ the model, readable
    @property
    def P(self) -> torch.Tensor:
        """Transition probabilities ``P[s, a, s']``."""
        return self.model.P

    @property
    def R(self) -> torch.Tensor:
        """Rewards ``R[s, a, s']``."""
        return self.model.R

    @property
    def terminal(self) -> torch.Tensor:
        """Terminal-state mask ``[S]``."""
        return self.model.terminal

    @property
    def initial(self) -> torch.Tensor:
        """Start-state distribution ``[S]``."""
        return self.model.initial

    @property
    def gamma(self) -> float:
        """The task's discount factor."""
        return self.model.gamma

    @property
    def n_states(self) -> int:
        return self.model.n_states

    @property
    def n_actions(self) -> int:
        return self.model.n_actions

    @property
    def dynamics(self) -> FiniteDynamics:
        """The tables :func:`~components.functional.finite_mdp_step` reads (cumulative ``P``, rewards, the
        deterministic outcomes if any, the time limit): the step this env takes, for engines that run it
        on bare tensors (:class:`~components.loops.fused_control.FusedTabularControl`). Do not modify."""
        return self._dynamics

    @property
    def deterministic_outcomes(self) -> tuple[torch.Tensor, torch.Tensor] | None:
        """``(next_state, reward)``, both ``[S, A]``, when every ``P[s, a]`` is one-hot; else None.

        What the env steps by for a deterministic model (cliff walking, the grid worlds); plain-Python
        baselines and planners can read the same tables.
        """
        if self._dynamics.next_states is None:
            return None
        return self._dynamics.next_states.clone(), self._dynamics.next_rewards.clone()

    @property
    def fixed_start(self) -> int | None:
        """The start state when the start distribution is one-hot (every reset draws nothing); else None."""
        fixed_start = self._dynamics.fixed_start
        return None if fixed_start is None else int(fixed_start)

    @property
    def state(self) -> torch.Tensor:
        """The current state of every copy (a copy of the internal tensor)."""
        return self._state.clone()

    def set_state(self, state, mask=None) -> None:
        """Put copies of the env into the given state (exploring starts, or testing one transition).

        ``state`` is an integer or a tensor broadcastable to ``batch_size``; terminal states are refused.
        With a bool ``mask`` of shape ``batch_size`` only those copies move (and restart their step
        count); the others keep their state and their time in the episode.
        """
        state = torch.as_tensor(state, dtype=torch.long).expand(self.batch_size).clone()
        if mask is None:
            mask = torch.ones(self.batch_size, dtype=torch.bool)
        mask = torch.as_tensor(mask, dtype=torch.bool).reshape(self.batch_size)
        if ((state < 0) | (state >= self.n_states))[mask].any():
            raise ValueError(f"state must lie in [0, {self.n_states - 1}], got {state[mask].unique().tolist()}")
        if self.terminal[state.clamp(0, self.n_states - 1)][mask].any():
            raise ValueError("state must not be terminal: an episode cannot continue from a terminal state")
        self._state = torch.where(mask, state, self._state)
        self._steps = torch.where(mask, torch.zeros_like(self._steps), self._steps)

    def render(self, values=None, policy=None, trajectory=None, ax=None, title=None):
        """Draw the task's values, greedy policy and a trajectory; returns a matplotlib Figure."""
        render_fn = self._render_fn
        if render_fn is None:
            from components.envs.drawing import draw_state_values as render_fn
        return render_fn(self, values=values, policy=policy, trajectory=trajectory, ax=ax, title=title)

    def describe(self, values=None, policy=None, decimals: int = 3) -> str:
        """A text table of the state values and the greedy actions (terminal states left out).

        Grid worlds and blackjack override this with pictures in text (grids of numbers and arrows).
        """
        from components.text import format_table

        live = (~self.terminal).nonzero().squeeze(-1).tolist()
        header, rows = ["state"], [[self.model.state_names[s] if self.model.state_names else str(s)] for s in live]
        if values is not None:
            values = torch.as_tensor(values).reshape(-1)
            header.append("value")
            for row, s in zip(rows, live):
                row.append(f"{values[s].item():.{decimals}f}")
        if policy is not None:
            policy = torch.as_tensor(policy).reshape(-1)
            header.append("greedy action")
            for row, s in zip(rows, live):
                a = int(policy[s])
                row.append(self.model.action_names[a] if self.model.action_names else str(a))
        return format_table(rows, header=header)

    # ------------------------------------------------------------------ TorchRL plumbing
    def _make_specs(self) -> None:
        batch = self.batch_size
        self.observation_spec = Composite(
            observation=Categorical(self.n_states, shape=batch, dtype=torch.long), shape=batch
        )
        self.action_spec = Categorical(self.n_actions, shape=batch, dtype=torch.long)
        reward_low = float(self.R.min())
        reward_high = float(self.R.max())
        if reward_low < reward_high:
            self.reward_spec = Bounded(reward_low, reward_high, shape=(*batch, 1))
        else:
            self.reward_spec = Unbounded(shape=(*batch, 1))
        done = Categorical(2, shape=(*batch, 1), dtype=torch.bool)
        self.done_spec = Composite(done=done, terminated=done.clone(), truncated=done.clone(), shape=batch)

    def _set_seed(self, seed: int | None) -> None:
        self._rng.manual_seed(spawn_seeds(seed, 1)[0])  # not seed itself: see spawn_seeds

    def reset_copies(self, mask: torch.Tensor) -> TensorDictBase:
        """Start new episodes in the copies where ``mask`` (bool, ``batch_size`` or ``[*batch_size, 1]``) is
        True; the others keep their state and their time in the episode.

        Returns what ``env.reset(TensorDict(_reset=mask, ...))`` returns -- ``observation`` of every copy
        (the fresh start states where reset) and the done flags, all False -- and draws the same start
        states, without TorchRL's generic bookkeeping of a partial reset (for a batched loop that resets
        finished copies at nearly every step, :func:`~components.loops.online.reset_finished`).
        """
        return self._reset_where(torch.as_tensor(mask, dtype=torch.bool).reshape(self.batch_size))

    def _reset(self, tensordict: TensorDictBase | None) -> TensorDictBase:
        reset_mask = None
        if tensordict is not None and "_reset" in tensordict.keys():
            reset_mask = tensordict.get("_reset").reshape(self.batch_size)
        return self._reset_where(reset_mask)

    def _reset_where(self, reset_mask: torch.Tensor | None) -> TensorDictBase:
        fresh = finite_mdp_start(self._dynamics, self.batch_size, generator=self._rng)
        if reset_mask is None:
            self._state = fresh
            self._steps = torch.zeros_like(self._steps)
        else:
            self._state = torch.where(reset_mask, fresh, self._state)
            self._steps = torch.where(reset_mask, torch.zeros_like(self._steps), self._steps)
        false = torch.zeros(*self.batch_size, 1, dtype=torch.bool)
        return TensorDict(
            {"observation": self._state.clone(), "done": false, "terminated": false.clone(),
             "truncated": false.clone()},
            batch_size=self.batch_size,
        )

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = check_indices(tensordict.get("action"), self.n_actions, "'action'", "action indices")
        next_state, reward, terminated, truncated, self._steps = finite_mdp_step(
            self._dynamics, self._state, action.reshape(self.batch_size), self._steps, generator=self._rng)
        self._state = next_state
        return TensorDict(
            {
                "observation": next_state.clone(),
                "reward": reward.unsqueeze(-1),
                "done": (terminated | truncated).unsqueeze(-1),
                "terminated": terminated.unsqueeze(-1),
                "truncated": truncated.unsqueeze(-1),
            },
            batch_size=self.batch_size,
        )

    def __repr__(self) -> str:
        return (
            f"FiniteMDP(name={self.name!r}, n_states={self.n_states}, n_actions={self.n_actions}, "
            f"gamma={self.gamma}, batch_size={tuple(self.batch_size)}, max_steps={self.max_steps})"
        )
