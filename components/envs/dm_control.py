"""dm-control suite tasks as a fast, batched TorchRL environment: ``make_env("cheetah-run", 4)``.

:class:`DMControl` runs any task of ``dm_control.suite.ALL_TASKS`` under the name ``domain-task``
(``cartpole-swingup``, ``ball_in_cup-catch``, ``humanoid_CMU-run``, ...; :func:`list_dm_control_tasks`).
``batch_size=[n]`` builds ``n`` independent dm_control environments stepped in a Python loop (the
physics is single-threaded C; a loop over copies is what a vectorised dm_control env does anyway).

Keys and specs (TorchRL's names):

* ``observation`` -- float32 ``[*batch, D]``: the arrays of dm_control's observation dict
  concatenated **in the dict's own order** (the task's ``get_observation`` order, e.g. walker:
  ``orientations`` (14), ``height`` (1), ``velocity`` (9)), each flattened in C order, cast from
  float64. :attr:`DMControl.observation_layout` names the slice of every entry.
* ``action`` -- float32 ``[*batch, A]``, a :class:`~torchrl.data.Bounded` spec built from the
  dm_env ``BoundedArray`` (for every suite task ``[-1, 1]``). MuJoCo clamps out-of-range controls.
* ``("next", "reward")`` -- float32 ``[*batch, 1]``.
* ``done`` / ``terminated`` / ``truncated`` -- bool ``[*batch, 1]``. dm-control suite episodes end
  only by their time limit (1000 agent steps for every task but ``lqr``): dm_env marks that last step
  with discount 1, so it is **truncated** (bootstrap from it), never terminated. A last step with
  discount 0 (only ``lqr`` when it reaches its goal) is **terminated**. ``max_steps=k`` replaces the
  task's time limit with ``k`` agent steps (also truncation).
* ``episode_reward`` (float32 ``[*batch, 1]``) and ``step_count`` (int64 ``[*batch, 1]``) --
  bookkeeping with the semantics of TorchRL's :class:`~torchrl.envs.RewardSum` and
  :class:`~torchrl.envs.StepCounter`: 0 after a reset; ``("next", "episode_reward")`` is the return
  of the episode up to and including this step, ``("next", "step_count")`` the steps taken so far.
  At a ``done`` step they are the finished episode's return and length. They are observation
  entries, so ``step_mdp`` carries them to the root like any observation.

Seeding: copy ``i`` draws its initial states from ``numpy.random.RandomState(s_i)`` with
``s_i = spawn_seeds(seed, n)[i]`` (:func:`~components.functional.sampling.spawn_seeds`), so the same
seed gives the same episodes for the same actions, copy 0 of a batch behaves as an unbatched env with
that seed, and ``set_seed`` takes effect at the next reset. Random actions (``env.rollout`` without a
policy) come from torch's global generator, as in TorchRL: seed it with ``torch.manual_seed``.

Why not TorchRL's :class:`torchrl.envs.DMControlEnv`: its per-step work costs several times the physics step
of the cheap tasks (measured and profiled in :doc:`/continuous`, "Throughput of the dm-control bridge").
What this class does instead:

* the observation is written straight into a float32 numpy buffer (one slice assignment per
  entry, the cast happens in the copy) and handed to torch with ``torch.from_numpy`` (no copy, no
  spec ``encode``); reward and flags likewise;
* ``_step`` builds its output TensorDict once, complete (no ``_complete_done`` or reward reshape
  needed), and :meth:`step` skips ``EnvBase``'s post-processing (``_step_proc_data``) for it;
  per-step spec checks (``run_type_checks``) stay off; the mutable state sits in a plain object
  (``EnvBase`` is an ``nn.Module``, whose ``__setattr__`` costs microseconds);
* :meth:`fast_rand_action` draws the very numbers ``Bounded.rand`` would, without the Composite /
  TensorDict round trip; :meth:`step_and_maybe_reset` (what TorchRL's generic rollout and
  collectors call) builds the next root tensordict directly (what ``step_mdp`` would give) and only
  calls ``maybe_reset`` when a copy is done;
* :meth:`rollout` with random actions (no policy) or given ``actions`` takes a fast path: all
  actions are drawn in one call, the loop steps the dm_control envs and writes into preallocated
  ``[*batch, T, ...]`` numpy arrays, and a single TensorDict is built at the end -- the same keys,
  shapes, dtypes, values, auto-resets, ``break_when_any_done`` and ``"time"`` dim name as
  :meth:`EnvBase.rollout` for the same actions (tests compare the two, with TorchRL's own methods).
  Anything else (a policy, a callback, ``tensordict=``, ``out=``, ...) goes through TorchRL's
  rollout, which then uses the cheaper ``step_and_maybe_reset``.

A per-step API cannot reach the raw loop on the cheap tasks (some TensorDict work per step remains);
batch collection should use ``rollout`` or a batch of copies, which pays that work once for all of them.

Import order: import the kit (or tensordict / torchrl; torch alone is not enough) *before* dm_control.
dm_control with ``MUJOCO_GL=egl`` loads Mesa's LLVM; importing triton (which tensordict does) after that
segfaults, so ``components.envs`` refuses to load in that order with an ``ImportError`` that says so
(``components/_import_guard.py``).
"""

from __future__ import annotations

import difflib
import functools
import math
import os
from collections.abc import Sequence

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase, is_tensor_collection
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from components.functional.sampling import spawn_seeds

__all__ = ["DMControl", "LoopedEnv", "list_dm_control_tasks", "parse_dm_control_name"]


class _LoopState:
    """The per-copy state of a :class:`LoopedEnv` (a plain object: cheap attribute writes)."""

    __slots__ = ("obs", "term", "trunc", "ret", "count")

    def __init__(self, obs, term, trunc, ret, count):
        self.obs, self.term, self.trunc, self.ret, self.count = obs, term, trunc, ret, count


class LoopedEnv(EnvBase):
    """Machinery shared by :class:`DMControl` and :class:`~components.envs.gym_classic.GymClassic`.

    ``prod(batch_size)`` Python environments ("copies") stepped in a loop, a flat float32
    ``observation``, ``episode_reward`` / ``step_count`` bookkeeping, partial resets (``_reset``) and
    partial steps (``_step``), and a fast :meth:`rollout` for random or given actions. A subclass
    sets ``self._obs_dim``, ``self._action_spec_1`` (the spec of one copy's action), ``self._limit``
    (a time limit this class enforces, or ``None``), then calls :meth:`_finish_init`, and implements

    * ``_copy_reset(i, row)``: reset copy ``i``, write its observation into the float32 array ``row``;
    * ``_copy_step(i, action, row) -> (reward, terminated, truncated)``: step copy ``i`` with its
      numpy action and write the next observation into ``row``;
    * ``_copy_seed(i, seed)``: seed copy ``i`` for its next reset.

    Copies whose episode ended must be reset (``_reset`` mask) before they are stepped again, as
    TorchRL's rollouts and collectors do.
    """

    batch_locked = True

    # ------------------------------------------------------------------ set-up
    def _finish_init(self, seed: int | None) -> None:
        n, batch = math.prod(self.batch_size), tuple(self.batch_size)
        self._n = n
        self._shape_obs, self._shape_1 = (*batch, self._obs_dim), (*batch, 1)
        self._first = (0,) * (len(batch) + 1)  # index of the single entry of a [*batch, 1] array when n == 1
        # The mutable state lives in a plain object: EnvBase is an nn.Module, whose __setattr__ costs µs.
        # Arrays handed to torch (obs, term, trunc) are replaced, never written in place (copy-on-write).
        self._state = _LoopState(obs=np.zeros(self._shape_obs, np.float32), term=np.zeros(self._shape_1, bool),
                                 trunc=np.zeros(self._shape_1, bool), ret=np.zeros(n, np.float64),
                                 count=np.zeros(n, np.int64))
        self._action_shape = tuple(self._action_spec_1.shape)
        self._action_dtype = torch.long if self._discrete else torch.float32
        self._make_specs()
        self.set_seed(0 if seed is None else seed)

    def _make_specs(self) -> None:
        batch = self.batch_size
        spec1 = self._action_spec_1
        if self._discrete:
            self.action_spec = Categorical(spec1.space.n, shape=batch, dtype=torch.long)
        else:
            self.action_spec = Bounded(spec1.space.low.expand(*batch, *spec1.shape),
                                       spec1.space.high.expand(*batch, *spec1.shape),
                                       shape=(*batch, *spec1.shape), dtype=torch.float32)
            low, high = self.action_spec.space.low, self.action_spec.space.high
            self._rand_bounds = (low.clone(), high.clone(), high - low)
        self.observation_spec = Composite(
            observation=Unbounded((*batch, self._obs_dim), dtype=torch.float32),
            episode_reward=Unbounded((*batch, 1), dtype=torch.float32),
            step_count=Bounded(0, torch.iinfo(torch.int64).max if self._limit is None else self._limit,
                               shape=(*batch, 1), dtype=torch.int64),
            shape=batch,
        )
        self.reward_spec = Unbounded((*batch, 1), dtype=torch.float32)
        done = Categorical(2, shape=(*batch, 1), dtype=torch.bool)
        self.done_spec = Composite(done=done, terminated=done.clone(), truncated=done.clone(), shape=batch)

    def _set_seed(self, seed: int | None) -> None:
        if seed is None:
            return
        for i, s in enumerate(spawn_seeds(seed, self._n)):
            self._copy_seed(i, s)

    # ------------------------------------------------------------------ conversions
    def _actions_numpy(self, action: torch.Tensor, lead: tuple = ()) -> np.ndarray:
        """The action tensor as a numpy array ``[*lead, n, *action_shape]`` (a view when possible)."""
        if action.requires_grad:
            action = action.detach()
        if action.dtype is not self._action_dtype:
            action = action.to(self._action_dtype)
        if not action.is_cpu:
            action = action.cpu()
        return action.numpy().reshape(*lead, self._n, *self._action_shape)

    def _output(self, obs, term, trunc, reward=None) -> TensorDictBase:
        state = self._state
        out = {
            "observation": torch.from_numpy(obs),
            "episode_reward": torch.from_numpy(state.ret.astype(np.float32).reshape(self._shape_1)),
            "step_count": torch.from_numpy(state.count.reshape(self._shape_1).copy()),
            "done": torch.from_numpy(term | trunc),
            "terminated": torch.from_numpy(term),
            "truncated": torch.from_numpy(trunc),
        }
        if reward is not None:
            out["reward"] = torch.from_numpy(reward)
        return TensorDict(out, batch_size=self.batch_size, device=self.device)

    def fast_rand_action(self, tensordict: TensorDictBase | None = None):
        """:meth:`EnvBase.rand_action`, drawing the very same numbers without the Composite round trip.

        A method of its own rather than an override of ``rand_action``: TorchRL's ``TransformedEnv``
        refuses to sample actions from a base env that overrides ``rand_action`` as soon as a transform
        changes the action (an action discretizer does), so ``rand_action`` stays TorchRL's."""
        if self._discrete:
            action = self.action_spec.rand()
        else:  # what Bounded.rand computes: uniform_() * (high - low) + low, clamped to [low, high]
            low, high, span = self._rand_bounds
            action = torch.empty(low.shape).uniform_().mul_(span).add_(low).clamp_(low, high)
        if tensordict is None:
            return TensorDict({"action": action}, batch_size=self.batch_size, device=self.device)
        tensordict.set("action", action)
        return tensordict

    # ------------------------------------------------------------------ reset / step
    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        n, state = self._n, self._state
        mask = None
        if tensordict is not None and "_reset" in tensordict.keys():
            mask = tensordict.get("_reset").reshape(n).cpu().numpy()
            if mask.all():
                mask = None
        if mask is None:
            obs = np.empty(self._shape_obs, np.float32)
            rows = obs.reshape(n, self._obs_dim)
            for i in range(n):
                self._copy_reset(i, rows[i])
            state.ret[:] = 0.0
            state.count[:] = 0
            term, trunc = np.zeros(self._shape_1, bool), np.zeros(self._shape_1, bool)
        else:
            obs, term, trunc = state.obs.copy(), state.term.copy(), state.trunc.copy()
            rows = obs.reshape(n, self._obs_dim)
            for i in np.flatnonzero(mask).tolist():
                self._copy_reset(i, rows[i])
            state.ret[mask] = 0.0
            state.count[mask] = 0
            term.reshape(n)[mask] = False
            trunc.reshape(n)[mask] = False
        state.obs, state.term, state.trunc = obs, term, trunc
        return self._output(obs, term, trunc)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        n, state, copy_step = self._n, self._state, self._copy_step
        actions = self._actions_numpy(tensordict.get("action"))
        partial = None
        if "_step" in tensordict.keys():  # (`in keys()` is much cheaper than `get(key, None)` for a missing key)
            partial = tensordict.get("_step").reshape(n).cpu().numpy()
            if partial.all():
                partial = None
        reward = np.zeros(self._shape_1, np.float32)
        if partial is None:
            obs = np.empty(self._shape_obs, np.float32)
            term, trunc = np.zeros(self._shape_1, bool), np.zeros(self._shape_1, bool)
        else:  # copies not stepped keep their observation and flags, with reward 0
            obs, term, trunc = state.obs.copy(), state.term.copy(), state.trunc.copy()
        if n == 1 and partial is None:  # the common case, without vector ops
            r, te, tr = copy_step(0, actions[0], obs.reshape(-1))
            first = self._first
            reward[first] = r
            state.ret[0] += r
            count = state.count[0] = state.count[0] + 1
            if te:
                term[first] = True
            elif tr or (self._limit is not None and count >= self._limit):
                trunc[first] = True
        else:
            rows, rewards = obs.reshape(n, self._obs_dim), np.zeros(n)  # float64: returns add exact rewards
            terms, truncs = term.reshape(n), trunc.reshape(n)
            for i in (range(n) if partial is None else np.flatnonzero(partial).tolist()):
                r, te, tr = copy_step(i, actions[i], rows[i])
                rewards[i] = r
                if te:
                    terms[i] = True
                elif tr:
                    truncs[i] = True
            reward.reshape(n)[:] = rewards
            state.ret += rewards
            state.count += 1 if partial is None else partial
            if self._limit is not None:
                trunc |= (state.count.reshape(self._shape_1) >= self._limit) & ~term
        state.obs, state.term, state.trunc = obs, term, trunc
        return self._output(obs, term, trunc, reward)

    def step(self, tensordict: TensorDictBase) -> TensorDictBase:
        """:meth:`EnvBase.step` without its post-processing, which ``_step``'s output never needs.

        Inputs with a ``"_step"`` mask or a preset ``"next"`` entry go through ``EnvBase.step``.
        """
        keys = tensordict.keys()
        if tensordict.batch_size != self.batch_size or "_step" in keys or "next" in keys:
            return super().step(tensordict)  # TorchRL's shape error, partial steps, preset "next"
        tensordict.set("next", self._step(tensordict))
        return tensordict

    _MDP_EXCLUDED = frozenset({"next", "done", "terminated", "truncated", "reward", "_reset"})
    _MDP_FROM_NEXT = ("observation", "episode_reward", "step_count", "done", "terminated", "truncated")

    def step_and_maybe_reset(self, tensordict: TensorDictBase) -> tuple[TensorDictBase, TensorDictBase]:
        """:meth:`EnvBase.step_and_maybe_reset` with a cheaper ``step_mdp`` and no reset check when nothing is done.

        The next root tensordict holds what TorchRL's ``step_mdp`` puts there (every root entry but
        ``next``, the done entries and the reward, then the observation, bookkeeping and done entries of
        ``next``); copies that are done are reset by TorchRL's ``maybe_reset``. Falls back to TorchRL's
        method for compiled envs, native auto-reset, post-step hooks, other devices or tensordict types.
        """
        if (type(tensordict) is not TensorDict or tensordict.device != self.device
                or self._post_step_mdp_hooks is not None or "_compiled_step_and_maybe_reset" in self.__dict__
                or self.__dict__.get("_torchrl_native_autoreset", False)):
            return super().step_and_maybe_reset(tensordict)
        tensordict = self.step(tensordict)
        next_td = tensordict.get("next")
        excluded = self._MDP_EXCLUDED
        source = {key: value.copy() if is_tensor_collection(value) else value
                  for key, value in tensordict.items() if key not in excluded}
        for key in self._MDP_FROM_NEXT:
            source[key] = next_td.get(key)
        names = tensordict.names if tensordict._has_names() else None
        tensordict_ = TensorDict(source, batch_size=tensordict.batch_size, device=tensordict.device, names=names)
        if next_td.get("done").any():
            tensordict_ = self.maybe_reset(tensordict_)
        return tensordict, tensordict_

    # ------------------------------------------------------------------ fast rollout
    def rollout(self, max_steps: int, policy=None, callback=None, *, actions=None, auto_reset: bool = True,
                break_when_any_done: bool | None = None, break_when_all_done: bool | None = None,
                tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        """:meth:`EnvBase.rollout`, with a fast path for random actions (no ``policy``) or ``actions``.

        The fast path runs when no ``policy``, ``callback`` or ``tensordict`` is given, ``auto_reset``
        is on, ``break_when_all_done`` is off and no other keyword than ``return_contiguous`` is
        passed (the result is always contiguous); it returns what TorchRL's
        rollout returns for the same actions. Random actions are drawn from the action spec in one call,
        which gives the same numbers as ``rand_action`` step after step (torch's CPU generator fills
        tensors serially), so with the same torch seed the fast path reproduces TorchRL's rollout exactly.
        Every other call is TorchRL's rollout.
        """
        generic = (policy is not None or callback is not None or tensordict is not None or not auto_reset
                   or break_when_all_done or not set(kwargs) <= {"return_contiguous"}
                   or (actions is not None and not isinstance(actions, torch.Tensor | Sequence)))
        if generic:
            return super().rollout(max_steps, policy, callback, actions=actions, auto_reset=auto_reset,
                                   break_when_any_done=break_when_any_done,
                                   break_when_all_done=break_when_all_done, tensordict=tensordict, **kwargs)
        if break_when_any_done is None:
            break_when_any_done = True
        if actions is not None:
            if not isinstance(actions, torch.Tensor):
                actions = torch.stack([torch.as_tensor(a) for a in actions])
            max_steps = min(max_steps, actions.shape[0])
        self.reset()
        if actions is None:
            actions = self.action_spec.rand(torch.Size([max_steps]))  # [T, *batch, *action_shape]
        return self._fast_rollout(int(max_steps), actions[:max_steps], break_when_any_done)

    def _fast_rollout(self, T: int, actions: torch.Tensor, break_when_any_done: bool) -> TensorDictBase:
        n, dim, limit, batch = self._n, self._obs_dim, self._limit, tuple(self.batch_size)
        act = self._actions_numpy(actions, lead=(T,))  # [T, n, *a]
        # outputs laid out [n, T, ...] (time last in the batch, as TorchRL's rollouts)
        obs = np.empty((n, T, dim), np.float32)
        next_obs = np.empty((n, T, dim), np.float32)
        reward = np.zeros((n, T, 1), np.float32)
        next_ret = np.empty((n, T, 1), np.float32)
        next_count = np.empty((n, T, 1), np.int64)
        term = np.zeros((n, T, 1), bool)
        trunc = np.zeros((n, T, 1), bool)
        state = self._state
        obs[:, 0] = state.obs.reshape(n, dim)
        resets = []  # (copy, t) of copies reset after step t (their root entries at t+1 are the reset's)
        ret = [0.0] * n
        count = [0] * n
        copy_step, copy_reset = self._copy_step, self._copy_reset
        t_end = T
        for t in range(T):
            any_done = False
            for i in range(n):
                r, te, tr = copy_step(i, act[t, i], next_obs[i, t])
                reward[i, t, 0] = r
                ret[i] += r
                count[i] += 1
                next_ret[i, t, 0] = ret[i]
                next_count[i, t, 0] = count[i]
                if te:
                    term[i, t, 0] = True
                elif tr or (limit is not None and count[i] >= limit):
                    trunc[i, t, 0] = True
                else:
                    continue
                any_done = True
                if not break_when_any_done and t < T - 1:
                    copy_reset(i, obs[i, t + 1])
                    ret[i] = 0.0
                    count[i] = 0
                    resets.append((i, t + 1))
            if any_done and break_when_any_done:
                t_end = t + 1
                break
        if t_end < T:
            obs, next_obs, reward, next_ret, next_count, term, trunc = (
                a[:, :t_end] for a in (obs, next_obs, reward, next_ret, next_count, term, trunc))
            actions = actions[:t_end]
        # root entries at t+1 are the next entries at t, except right after a reset
        root_ret = np.zeros_like(next_ret)
        root_count = np.zeros_like(next_count)
        if t_end > 1:
            root_ret[:, 1:] = next_ret[:, :-1]
            root_count[:, 1:] = next_count[:, :-1]
            if not resets:
                obs[:, 1:] = next_obs[:, :-1]
            else:
                keep = np.ones((n, t_end), bool)
                for i, t in resets:
                    keep[i, t] = False
                    root_ret[i, t] = 0.0
                    root_count[i, t] = 0
                keep[:, 0] = False
                obs[keep] = next_obs[:, :-1][keep[:, 1:]]
        root_ret[:, 0] = state.ret.reshape(n, 1)
        root_count[:, 0] = state.count.reshape(n, 1)
        # the env's own state after the rollout: the last step, not reset (as TorchRL's rollout)
        state.obs = next_obs[:, -1].reshape(*batch, dim).copy()
        state.term = term[:, -1].reshape(*batch, 1).copy()
        state.trunc = trunc[:, -1].reshape(*batch, 1).copy()
        state.ret[:] = ret  # the last step is never followed by a reset: these are its running values
        state.count[:] = count

        def shaped(a):
            return torch.from_numpy(a.reshape(*batch, t_end, *a.shape[2:]))

        false = torch.zeros((*batch, t_end, 1), dtype=torch.bool)
        action = actions.to(self.action_spec.dtype).movedim(0, len(batch)).contiguous()
        terminated, truncated = shaped(term), shaped(trunc)
        out = TensorDict(
            {
                "observation": shaped(obs),
                "episode_reward": shaped(root_ret),
                "step_count": shaped(root_count),
                "action": action,
                "done": false,
                "terminated": false.clone(),
                "truncated": false.clone(),
                "next": TensorDict(
                    {"observation": shaped(next_obs), "episode_reward": shaped(next_ret),
                     "step_count": shaped(next_count), "reward": shaped(reward),
                     "done": terminated | truncated, "terminated": terminated, "truncated": truncated},
                    batch_size=(*batch, t_end),
                ),
            },
            batch_size=(*batch, t_end),
        )
        out.refine_names(..., "time")
        return out

    # ------------------------------------------------------------------ to implement
    def _copy_reset(self, i: int, row: np.ndarray) -> None:
        raise NotImplementedError

    def _copy_step(self, i: int, action: np.ndarray, row: np.ndarray) -> tuple[float, bool, bool]:
        raise NotImplementedError

    def _copy_seed(self, i: int, seed: int) -> None:
        raise NotImplementedError


# ---------------------------------------------------------------------------------------------- dm-control
def _suite():
    """``dm_control.suite``, imported on first use, with ``MUJOCO_GL=egl`` unless the caller chose a backend."""
    os.environ.setdefault("MUJOCO_GL", "egl")  # headless rendering; dm_control reads it at import
    from dm_control import suite

    return suite


@functools.lru_cache(maxsize=1)
def _suite_tasks() -> tuple[tuple[str, str], ...]:
    return tuple(_suite().ALL_TASKS)


def list_dm_control_tasks() -> list[str]:
    """Every dm-control suite task as ``"domain-task"`` (``dm_control.suite.ALL_TASKS``), e.g. ``"cheetah-run"``."""
    return [f"{domain}-{task}" for domain, task in _suite_tasks()]


def parse_dm_control_name(name: str) -> tuple[str, str]:
    """``"ball_in_cup-catch"`` -> ``("ball_in_cup", "catch")``; a ValueError names the closest tasks."""
    names = list_dm_control_tasks()
    if name not in names:
        close = difflib.get_close_matches(str(name), names, n=3)
        hint = f" Did you mean {', '.join(repr(c) for c in close)}?" if close else ""
        raise ValueError(f"unknown dm-control task {name!r}.{hint} Available: {', '.join(names)}")
    domain, task = name.split("-", 1)
    return domain, task


class DMControl(LoopedEnv):
    """A dm-control suite task as a batched TorchRL environment (see the module docstring for keys).

    Args:
        task: ``"domain-task"``, e.g. ``"cartpole-swingup"`` (:func:`list_dm_control_tasks`).
        batch_size: copies of the task, e.g. ``[8]``: 8 independent dm_control environments.
        seed: seeds the copies' initial-state generators (``None``: 0).
        max_steps: episode length in agent steps, replacing the task's own time limit (1000 steps for
            most tasks); the last step is truncated.
        task_kwargs: extra keyword arguments of the suite task (e.g. ``{"time_limit": 5}``).
        environment_kwargs: extra keyword arguments of ``dm_control.rl.control.Environment``
            (e.g. ``{"n_sub_steps": 2}``).
        action_repeat: control steps of the task per agent step (dm-control's usual "action repeat",
            TorchRL's ``FrameSkipTransform``): the action is applied ``action_repeat`` times and the
            rewards are summed; a repeat stops early where the episode ends. ``step_count`` and
            ``max_steps`` count agent steps, so a 1000-step task with ``action_repeat=4`` has 250 agent
            steps per episode and the same return scale. TorchRL's transform keeps stepping after the
            episode's last step and builds a TensorDict per repeat; here the repeat is a loop over the
            simulator inside one agent step.
        device: where the tensors live (the physics runs on the CPU).
    """

    _discrete = False

    def __init__(self, task: str, batch_size: Sequence[int] | int = (), *, seed: int | None = 0,
                 max_steps: int | None = None, task_kwargs: dict | None = None,
                 environment_kwargs: dict | None = None, action_repeat: int = 1, device=None):
        domain, task_name = parse_dm_control_name(task)
        if max_steps is not None and (int(max_steps) != max_steps or max_steps < 1):
            raise ValueError(f"max_steps must be a positive integer or None, got {max_steps!r}")
        if isinstance(action_repeat, bool) or not isinstance(action_repeat, int) or action_repeat < 1:
            raise ValueError(f"action_repeat must be a positive integer, got {action_repeat!r}")
        if isinstance(batch_size, int):
            batch_size = (batch_size,)
        super().__init__(device=device, batch_size=torch.Size(batch_size))
        suite = _suite()
        from dm_env import StepType

        self.name = task
        self.domain, self.task_name = domain, task_name
        self.max_steps = max_steps
        self.action_repeat = action_repeat
        kwargs = dict(task_kwargs or {})
        if max_steps is not None:
            kwargs["time_limit"] = float("inf")  # this class counts the steps
        n = math.prod(self.batch_size)
        self._envs = [suite.load(domain, task_name, task_kwargs={**kwargs, "random": 0},
                                 environment_kwargs=environment_kwargs) for _ in range(n)]
        self._LAST = StepType.LAST
        env = self._envs[0]
        self._layout = []
        start = 0
        for key, array_spec in env.observation_spec().items():
            shape = tuple(array_spec.shape)
            size = math.prod(shape)
            self._layout.append((key, slice(start, start + size), shape, len(shape) > 1))
            start += size
        self._obs_dim = start
        spec = env.action_spec()
        low = torch.tensor(np.broadcast_to(spec.minimum, spec.shape), dtype=torch.float32)
        high = torch.tensor(np.broadcast_to(spec.maximum, spec.shape), dtype=torch.float32)
        self._action_spec_1 = Bounded(low, high, shape=tuple(spec.shape), dtype=torch.float32)
        self._limit = max_steps
        own_limit = env._step_limit  # what dm_control computes from the time limit (float, may be inf)
        self._episode_steps = max_steps if max_steps is not None else (
            None if own_limit == float("inf") else int(math.ceil(math.ceil(own_limit) / action_repeat)))
        self._reset_random_states: list = [None] * math.prod(self.batch_size)
        self._finish_init(seed)

    # ------------------------------------------------------------------ information
    @property
    def observation_layout(self) -> dict[str, tuple[slice, tuple[int, ...]]]:
        """Observation entry -> (its slice of ``observation``, its dm_control shape), in order."""
        return {key: (sl, shape) for key, sl, shape, _ in self._layout}

    @property
    def episode_steps(self) -> int | None:
        """Agent steps per episode (the time limit), ``None`` if unlimited (``lqr``)."""
        return self._episode_steps

    @property
    def control_timestep(self) -> float:
        """Seconds of simulated time per agent step."""
        return float(self._envs[0].control_timestep())

    @property
    def dm_envs(self) -> list:
        """The underlying ``dm_control.rl.control.Environment`` of every copy."""
        return list(self._envs)

    def render(self, height: int = 240, width: int = 320, camera_id: int | str = 0, index: int = 0) -> np.ndarray:
        """An RGB frame (``uint8 [height, width, 3]``) of copy ``index`` from camera ``camera_id``.

        Camera 0 is the task's first camera (the tracking camera for the walkers and cheetah); tasks
        whose model defines no camera fall back to the free camera (-1).
        """
        physics = self._envs[index].physics
        if isinstance(camera_id, int) and camera_id >= 0 and physics.model.ncam == 0:
            camera_id = -1
        return physics.render(height=height, width=width, camera_id=camera_id)

    # ------------------------------------------------------------------ the copies
    def _write_obs(self, observation, row) -> None:
        for key, sl, _, flatten in self._layout:
            value = observation[key]
            row[sl] = value.ravel() if flatten else value

    def _copy_reset(self, i, row):
        self._reset_random_states[i] = self._envs[i].task._random.get_state()
        self._write_obs(self._envs[i].reset().observation, row)

    def reset_random_states(self) -> list:
        """Each copy's reset generator (``task.random``) as it was just before that copy's last reset.

        A resumed run restores them with :meth:`set_reset_random_states` and resets: the copies then
        start the very episodes they started after the checkpoint (a checkpoint taken at episode ends
        needs nothing else of the env to continue exactly)."""
        return list(self._reset_random_states)

    def set_reset_random_states(self, states: Sequence) -> None:
        """Restore states from :meth:`reset_random_states`; takes effect at each copy's next reset."""
        if len(states) != self._n or any(state is None for state in states):
            raise ValueError(f"states must hold one reset generator state per copy ({self._n}), as "
                             f"reset_random_states() returns after a reset")
        for env, state in zip(self._envs, states):
            env.task._random.set_state(state)

    def _copy_step(self, i, action, row):
        env = self._envs[i]
        ts = env.step(action)
        if ts.reward is None:
            raise RuntimeError(f"{self.name}: copy {i} was stepped before a reset or after its episode ended; "
                               "reset it first (env.reset(), or a '_reset' mask for some copies)")
        if self.action_repeat > 1:
            reward = ts.reward
            for _ in range(self.action_repeat - 1):
                if ts.step_type is self._LAST:
                    break
                ts = env.step(action)
                reward = reward + ts.reward
            ts = ts._replace(reward=reward)
        observation = ts.observation
        for key, sl, _, flatten in self._layout:
            value = observation[key]
            row[sl] = value.ravel() if flatten else value
        if ts.step_type is self._LAST:
            if ts.discount == 0:
                return ts.reward, True, False
            return ts.reward, False, True
        return ts.reward, False, False

    def _copy_seed(self, i, seed):
        self._envs[i].task._random = np.random.RandomState(seed)

    def __repr__(self) -> str:
        repeat = f", action_repeat={self.action_repeat}" if self.action_repeat > 1 else ""
        return (f"DMControl(task={self.name!r}, batch_size={tuple(self.batch_size)}, "
                f"observation={self._obs_dim}, action={tuple(self._action_spec_1.shape)}, "
                f"episode_steps={self._episode_steps}{repeat})")
