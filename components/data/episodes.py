"""Whole episodes of batched runs: :class:`EpisodeBuffer` holds each run's current episode and hands
out the episodes that just ended, padded, with a mask of the valid steps.

Monte-Carlo methods learn from *complete* episodes: the return ``G_t`` of a step is only known once
its episode has ended (Sutton & Barto, 2nd ed., §5.1; lecture note 000, "GLIE Monte-Carlo Control":
"sample the k-th episode, then for each S_t, A_t in the episode update Q"). With independent runs as a
batch dimension (DESIGN.md), every run ends its episodes at its own time: after step 3 run 0 may have
finished a 3-step episode while run 1 is in the middle of a 7-step one. The buffer keeps one row per
run, writes each run's transition at that run's own write index, and whenever some runs end an
episode returns their episodes -- one row per run, time last, zero-padded, with ``mask`` marking the
valid steps and False everywhere in the rows of runs that did not finish -- then starts those runs
afresh. Nothing loops over runs in Python: one step is one indexed write for all runs.

The transitions, the TensorDict storage and the padded layout (zero padding plus a ``mask``, as
:func:`torchrl.collectors.utils.split_trajectories`) are TorchRL's; why its replay buffers and collectors do
not fit one row per run is in :doc:`/design` ("Where the kit does not use TorchRL's part").
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey

__all__ = ["EpisodeBuffer", "EPISODE_KEYS", "collect_episodes"]

EPISODE_KEYS: tuple[NestedKey, ...] = (
    "observation",
    "action",
    "action_log_prob",
    ("next", "observation"),
    ("next", "reward"),
    ("next", "done"),
    ("next", "terminated"),
    ("next", "truncated"),
)
"""The keys an :class:`EpisodeBuffer` stores by default: TorchRL's transition keys plus the behaviour
policy's log-probability (``action_log_prob``, written by :class:`~components.modules.EpsilonGreedyActor`)."""


class EpisodeBuffer:
    """The current episode of every run, and the episodes that just ended, padded with a mask.

    Call :meth:`add` after every batched environment step with the step's transitions (the
    tensordict ``env.step`` returns, batch ``[*batch_shape]``). It writes run ``i``'s transition at
    run ``i``'s write index. When some runs' ``("next", "done")`` is True it returns their episodes::

        buffer = EpisodeBuffer(n_runs, max_len=100)
        td = env.reset()
        while ...:
            policy(td)
            td, next_td = env.step_and_maybe_reset(td)
            episodes = buffer.add(td)              # None, or the episodes that ended at this step
            if episodes is not None:
                loss = loss_module(episodes)["loss_mc"]   # e.g. MCControlLoss
                ...
            td = next_td

    The returned tensordict has batch ``[*batch_shape, T]`` where ``T`` is the length of the longest
    episode that ended at this step (at most ``max_len``): row ``i`` holds run ``i``'s finished
    episode in steps ``0 .. length_i - 1``, in the order played, time last as in TorchRL rollouts.
    ``mask`` (bool ``[*batch_shape, T]``) is True exactly at those steps; every other entry -- padding,
    and the whole row of a run that did not finish -- is zero (False for flags) and masked out. The
    finished runs are then reset: their next transition starts a new episode at index 0. Runs that did
    not finish keep their partial episode.

    An episode counts as ended whenever ``("next", "done")`` is True, i.e. also when it was truncated by
    a time limit (``("next", "truncated")`` then tells the two apart; Monte-Carlo returns of a
    truncated episode stop at the cut).

    Args:
        batch_shape: the batch of envs, one episode in progress each: ``n_runs`` or ``[n_runs]``, or
            ``[n_runs, n_envs]`` for several envs per run (each row of the output is then one env's
            episode, and ``MCControlLoss`` gives run ``i`` the update of all of its rows).
        max_len: the longest episode the buffer can hold, in steps. The storage starts with room for 16
            steps and doubles as episodes get longer, so a generous ``max_len`` costs nothing until it
            is needed. An episode that gets longer raises ``ValueError``; give the env a time limit
            (``make_env(..., max_steps=...)`` or TorchRL's :class:`~torchrl.envs.StepCounter`) no
            larger than ``max_len`` if episodes can be long.
        keys: the entries stored. Default :data:`EPISODE_KEYS`; the keys of ``("next", ...)`` that are
            missing from the transitions (``("next", "observation")``, ``("next", "truncated")``) and
            ``action_log_prob`` are optional, the others are required. A key given explicitly is
            required.
        done_key: the flag that ends an episode.
        mask_key: the key of the mask written into the returned episodes.

    Attributes:
        lengths: ``[*batch_shape]`` number of steps of every run's current (unfinished) episode.
        episodes_completed: ``[*batch_shape]`` number of episodes every run has completed.
    """

    _OPTIONAL_KEYS = {"action_log_prob", ("next", "observation"), ("next", "truncated")}
    _INITIAL_CAPACITY = 16  # steps; the storage doubles when an episode gets longer, up to max_len

    def __init__(
        self,
        batch_shape: int | Sequence[int] | torch.Size,
        max_len: int,
        *,
        keys: Sequence[NestedKey] | None = None,
        done_key: NestedKey = ("next", "done"),
        mask_key: NestedKey = "mask",
        device: torch.device | str | None = None,
    ):
        if isinstance(batch_shape, int):
            batch_shape = (batch_shape,)
        self.batch_shape = torch.Size(batch_shape)
        if any(int(n) < 1 for n in self.batch_shape):
            raise ValueError(f"batch_shape must have positive sizes, got {list(self.batch_shape)}")
        if isinstance(max_len, bool) or int(max_len) != max_len or max_len < 1:
            raise ValueError(f"max_len must be a positive integer (steps per episode), got {max_len!r}")
        self.max_len = int(max_len)
        self._explicit_keys = keys is not None
        self.keys = [_as_key(k) for k in (EPISODE_KEYS if keys is None else keys)]
        self.done_key = _as_key(done_key)
        if self.done_key not in self.keys:
            self.keys.append(self.done_key)
        self.mask_key = mask_key
        self.device = device
        self._n = self.batch_shape.numel()
        self._storage: TensorDictBase | None = None  # [n, capacity <= max_len], from the first transition
        self._stored_keys: list[NestedKey] = []
        self._lengths = torch.zeros(self._n, dtype=torch.long, device=device)
        self._completed = torch.zeros(self._n, dtype=torch.long, device=device)
        self._time = torch.arange(self.max_len, device=device)

    # ------------------------------------------------------------------ state
    @property
    def lengths(self) -> torch.Tensor:
        return self._lengths.reshape(self.batch_shape).clone()

    @property
    def episodes_completed(self) -> torch.Tensor:
        return self._completed.reshape(self.batch_shape).clone()

    def reset(self, mask: torch.Tensor | None = None) -> None:
        """Drop the current episode of every run (or of the runs where ``mask`` is True), e.g. after
        the env was reset outside the normal flow of episodes."""
        if mask is None:
            self._lengths.zero_()
            return
        mask = self._run_mask(torch.as_tensor(mask), "mask")
        self._lengths = torch.where(mask, torch.zeros_like(self._lengths), self._lengths)

    # ------------------------------------------------------------------ the one call per step
    def add(self, transition: TensorDictBase) -> TensorDictBase | None:
        """Append one transition per run; return the episodes that ended with it, or ``None``.

        Args:
            transition: batch ``[*batch_shape]``, holding the stored keys (``env.step`` output).

        Returns:
            ``None`` if no run's episode ended at this step; else the padded episodes
            ``[*batch_shape, T]`` with ``mask`` (see the class docstring).

        Raises:
            ValueError: the batch is not ``batch_shape``, or an episode would exceed ``max_len`` (the
                buffer is then unchanged).
            KeyError: a required key is missing.
        """
        if not isinstance(transition, TensorDictBase):
            raise TypeError(f"transition must be a TensorDict, got {type(transition).__name__}")
        if transition.batch_size != self.batch_shape:
            raise ValueError(
                f"transition must have batch_size {list(self.batch_shape)} (one transition per run), "
                f"got {list(transition.batch_size)}"
            )
        step = self._select(transition).reshape(self._n)
        if self._storage is None:
            capacity = min(self.max_len, self._INITIAL_CAPACITY)
            self._storage = step.unsqueeze(1).expand(self._n, capacity).clone().zero_()
        full = self._lengths >= self.max_len
        if full.any():
            runs = full.nonzero().squeeze(-1)[:10].tolist()
            raise ValueError(
                f"an episode is longer than max_len={self.max_len} steps (run(s) {runs} "
                f"{'have' if len(runs) > 1 else 'has'} not ended after {self.max_len} steps). Build the buffer "
                f"with a larger max_len, or give the env a time limit of at most max_len steps "
                f"(make_env(..., max_steps=...) or torchrl.envs.StepCounter)"
            )
        capacity = self._storage.batch_size[1]
        if int(self._lengths.max()) >= capacity:  # grow the time axis (doubling, up to max_len)
            extra = min(capacity, self.max_len - capacity)
            self._storage = torch.cat([self._storage, self._storage[:, :extra].clone().zero_()], dim=1)
        runs = torch.arange(self._n, device=self._lengths.device)
        self._storage[runs, self._lengths] = step
        self._lengths = self._lengths + 1

        done = step.get(self.done_key).reshape(self._n, -1).any(-1)
        if not done.any():
            return None
        longest = int(self._lengths[done].max())
        valid = done.unsqueeze(-1) & (self._time[:longest] < self._lengths.unsqueeze(-1))  # [n, T]
        episodes = self._storage[:, :longest].apply(lambda x: _masked(x, valid))
        episodes.set(self.mask_key, valid)
        self._lengths = torch.where(done, torch.zeros_like(self._lengths), self._lengths)
        self._completed = self._completed + done.long()
        return episodes.reshape(*self.batch_shape, longest)

    # ------------------------------------------------------------------ helpers
    def _select(self, transition: TensorDictBase) -> TensorDictBase:
        if self._storage is not None:  # the keys are known: the fast path of every later step
            try:
                step = transition.select(*self._stored_keys, strict=True)
            except KeyError:
                missing = [k for k in self._stored_keys if k not in transition.keys(include_nested=True)]
                raise KeyError(
                    f"the transition lacks the key(s) {missing}, which earlier transitions had and the episode "
                    f"buffer stores"
                ) from None
            return step if self.device is None else step.to(self.device)
        present = set(transition.keys(include_nested=True, leaves_only=True))
        present = {_as_key(k) for k in present}
        missing = [k for k in self.keys if k not in present]
        required = missing if self._explicit_keys else [k for k in missing if k not in self._OPTIONAL_KEYS]
        if required:
            raise KeyError(
                f"the transition lacks the key(s) {required}, which the episode buffer stores; it has "
                f"{sorted(map(str, present))}. Pass keys=[...] to store other entries"
            )
        self._stored_keys = [k for k in self.keys if k in present]
        step = transition.select(*self._stored_keys)
        if self.device is not None:
            step = step.to(self.device)
        return step

    def _run_mask(self, mask: torch.Tensor, name: str) -> torch.Tensor:
        if mask.dtype != torch.bool:
            raise ValueError(f"{name} must be a bool tensor, got dtype {mask.dtype}")
        if mask.shape == (*self.batch_shape, 1):
            mask = mask.squeeze(-1)
        if mask.shape != self.batch_shape:
            raise ValueError(f"{name} must have shape {list(self.batch_shape)}, got {list(mask.shape)}")
        return mask.reshape(self._n).to(self._lengths.device)

    def __repr__(self) -> str:
        return (f"EpisodeBuffer(batch_shape={list(self.batch_shape)}, max_len={self.max_len}, "
                f"keys={self.keys}, mask_key={self.mask_key!r})")


def _as_key(key: NestedKey) -> NestedKey:
    """``("a",)`` and ``"a"`` name the same entry: keep one spelling (strings for top-level keys)."""
    if isinstance(key, tuple) and len(key) == 1:
        return key[0]
    return key


def _masked(x: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """``x`` ``[n, T, ...]`` with every entry outside ``valid`` ``[n, T]`` set to zero (False)."""
    valid = valid.reshape(valid.shape + (1,) * (x.ndim - valid.ndim))
    return torch.where(valid, x, torch.zeros((), dtype=x.dtype, device=x.device))


def collect_episodes(env, policy, max_steps: int) -> TensorDictBase:
    """One episode per batch element of ``env``, all at once: a trajectory ``[*batch, T]`` (``T`` = the
    longest episode, at most ``max_steps``) whose ``("collector", "mask")`` is True at the steps of each
    element's first episode and False after it ended.

    TorchRL's ``env.rollout(..., break_when_any_done=False, break_when_all_done=True)`` plays until every
    element has finished an episode (in torchrl 0.15 an element that finished is not stepped again: its
    later rows repeat its last transition, which the mask hides);
    the mask is the layout :class:`EpisodeBuffer` hands out and the Monte-Carlo losses read. An episode
    still running after ``max_steps`` steps is cut there (its last step is not ``done``).
    """
    batch = env.rollout(max_steps, policy, break_when_any_done=False, break_when_all_done=True)
    done = batch["next", "done"].squeeze(-1).long()
    batch.set(("collector", "mask"), done.cumsum(-1) - done == 0)
    return batch
