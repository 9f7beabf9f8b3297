"""Monte-Carlo control: the GLIE Monte-Carlo update of ``Q`` from complete episodes, as a TorchRL loss.

Lecture note 000, "GLIE Monte-Carlo Control" (Sutton & Barto, 2nd ed., §5.3-5.4): sample the k-th
episode with the ε-greedy policy of the current ``Q``; for each step ``(S_t, A_t)`` of the episode

    ``N(S_t, A_t) ← N(S_t, A_t) + 1``
    ``Q(S_t, A_t) ← Q(S_t, A_t) + (1 / N(S_t, A_t)) (G_t − Q(S_t, A_t))``

then ``ε ← 1/k`` and ``π ← ε-greedy(Q)``. ``G_t`` is the discounted return to the end of the episode
(:func:`~components.functional.discounted_returns`). *First-visit* MC uses only the first time each
pair occurs in an episode, *every-visit* MC every occurrence (§5.1; note 002). The ``1/N`` step size
makes ``Q(s, a)`` the sample average of the returns seen after ``(s, a)``; a constant step size ``α``
instead weighs recent returns more (§2.5, "tracking a non-stationary problem", which the returns of
an improving policy are).

:class:`MCControlLoss` writes that update as a loss, as the kit does for every update rule
(DESIGN.md, "One update rule for tables, features and networks"):
``L = Σ_t w_t · ½ (G_t − Q(S_t, A_t))²`` with a weight ``w_t`` per step, summed -- not averaged --
over steps and over independent runs, so that **one SGD step with learning rate 1 is exactly the
lecture's update** in every run. The exploration half of GLIE lives in the actor:
:class:`~components.modules.EpsilonGreedyActor` with :class:`~components.modules.GlieSchedule`
(``ε_k = 1/k`` per run; call ``actor.episode_done(done)`` at episode ends). Episodes come from
:class:`~components.data.EpisodeBuffer`.

TorchRL has no Monte-Carlo control loss: its value estimators (``TD1Estimator``) give ``G_t`` but no
first-visit selection and no visit counts, and its losses average over the batch (``reduction="mean"``),
which would divide every run's update by the batch size.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.objectives import LossModule

from components.checks import check_discount
from components.functional import discounted_returns

__all__ = ["MCControlLoss", "first_visit_mask", "sample_average_weights"]


def first_visit_mask(states: torch.Tensor, actions: torch.Tensor | None = None, done: torch.Tensor | None = None,
                     mask: torch.Tensor | None = None) -> torch.Tensor:
    """True at the first occurrence of each pair ``(s, a)`` (or each state ``s``) within its episode.

    First-visit Monte-Carlo (Sutton & Barto, 2nd ed., §5.1) averages, for every pair, only the return
    that follows its *first* visit in each episode; every-visit MC uses them all.

    Args:
        states: integer state indices ``[*B, T]``, time last.
        actions: integer actions ``[*B, T]``; ``None`` for first visits of states (MC prediction of V).
        done: True where the episode ends after step ``t`` ``[*B, T]``: later steps of the same row
            belong to the next episode and may first-visit the same pairs again. ``None``: each row is
            one episode.
        mask: True at valid steps ``[*B, T]``; invalid steps (padding) are never first visits and do
            not hide later visits. ``None``: all steps valid.

    Returns:
        bool ``[*B, T]``.

    Computed without loops: sort each row's (episode, pair) keys (stably, so the earliest visit comes
    first within a group of equal keys) and mark where a new key starts.
    """
    states = torch.as_tensor(states)
    if states.ndim == 0 or states.is_floating_point() or states.dtype == torch.bool:
        raise ValueError(f"states must be an integer tensor [*B, T], got {states.dtype} of shape {list(states.shape)}")
    key = states.long()
    if actions is not None:
        actions = torch.as_tensor(actions).long()
        if actions.shape != states.shape:
            raise ValueError(f"actions must have the shape of states {list(states.shape)}, got {list(actions.shape)}")
        n_actions = int(actions.max()) + 1 if actions.numel() else 1
        key = key * n_actions + actions
    valid = torch.ones_like(key, dtype=torch.bool) if mask is None else torch.as_tensor(mask).bool()
    if valid.shape != states.shape:
        raise ValueError(f"mask must have the shape of states {list(states.shape)}, got {list(valid.shape)}")
    if key.shape[-1] == 0:
        return valid.clone()
    if done is not None:
        done = torch.as_tensor(done).bool()
        if done.shape != states.shape:
            raise ValueError(f"done must have the shape of states {list(states.shape)}, got {list(done.shape)}")
        episode = done.long().cumsum(-1) - done.long()  # index of each step's episode within its row
        key = episode * (int(key.max()) + 1) + key
    # Invalid steps get keys of their own (larger than any real key, one per position).
    time = torch.arange(key.shape[-1], device=key.device).expand_as(key)
    key = torch.where(valid, key, int(key.max()) + 1 + time)
    sorted_key, order = torch.sort(key, dim=-1, stable=True)
    starts = torch.ones_like(sorted_key, dtype=torch.bool)
    starts[..., 1:] = sorted_key[..., 1:] != sorted_key[..., :-1]
    first = torch.zeros_like(starts).scatter_(-1, order, starts)
    return first & valid


def sample_average_weights(pairs: torch.Tensor, selected: torch.Tensor, counts: torch.Tensor,
                           dtype: torch.dtype | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Weights ``1 / N_after(s, a)`` that turn one SGD step (lr 1) into the exact incremental mean.

    Args:
        pairs: flat pair indices ``s · A + a`` ``[R, M]`` (``R`` independent runs, ``M`` steps each).
        selected: bool ``[R, M]``, the steps whose returns enter the update.
        counts: visit counts ``N`` before the update ``[R, S · A]`` (integer).
        dtype: dtype of the weights (default: the default dtype).

    Returns:
        ``(weights [R, M], counts_after [R, S · A])``: ``weights = 1 / N_after(pair)`` at selected steps
        and 0 elsewhere, where ``N_after = N + (number of selected steps of the pair in this update)``.
    """
    dtype = dtype or torch.get_default_dtype()
    added = torch.zeros_like(counts).scatter_add_(-1, pairs, selected.to(counts.dtype))
    counts_after = counts + added
    n_after = counts_after.gather(-1, pairs).to(dtype)
    weights = torch.where(selected, 1.0 / n_after.clamp_min(1), torch.zeros((), dtype=dtype, device=n_after.device))
    return weights, counts_after


class MCControlLoss(LossModule):
    """GLIE Monte-Carlo control (lecture note 000): ``Q(S_t, A_t) ← Q(S_t, A_t) + w (G_t − Q(S_t, A_t))``
    from complete episodes, as the loss ``Σ_t w_t · ½ (G_t − Q(S_t, A_t))²``.

    **The weights.** With ``alpha=None`` (the default) ``w_t = 1 / N_after(S_t, A_t)``, where the
    visit counts ``N`` are a buffer of the loss (``counts``, ``[*batch_shape, S, A]``, one table per
    run) and ``N_after`` counts this update's visits too. Why ``1/N_after`` for *every* visit of a
    pair, even when one update holds several of them (every-visit MC, or several episodes per row):
    let the pair have ``N`` earlier returns with mean ``Q`` and let this update bring ``c`` new returns
    ``G_1, ..., G_c``. Their joint sample mean is

        ``Q' = (N Q + Σ_j G_j) / (N + c) = Q + (1 / (N + c)) Σ_j (G_j − Q)``.

    The loss ``Σ_j w_j ½ (G_j − Q)²`` has gradient ``∂L/∂Q = −Σ_j w_j (G_j − Q)``, so one SGD step with
    learning rate 1, ``Q ← Q − ∂L/∂Q``, is ``Q'`` exactly when every ``w_j = 1/(N + c) = 1/N_after``.
    For ``c = 1`` this is the lecture's ``N ← N + 1; Q ← Q + (1/N)(G − Q)``. (Weighting the ``j``-th new
    visit by ``1/(N + j)``, as applying the lecture's rule one visit at a time would, is wrong in a
    single simultaneous step: from ``N = 0``, ``Q = 0`` two returns of 1 would give
    ``1 + ½ = 1.5`` instead of 1.) A first visit (``N = 0``) has weight 1: the initial value is
    forgotten and ``Q`` becomes the plain average of the returns.

    With a constant ``alpha``, ``w_t = α``: the constant-α MC update of §5.4/§6.1
    (``Q ← Q + α Σ_j (G_j − Q)`` when a pair occurs ``c > 1`` times in one update: the simultaneous
    version, which differs from applying α one visit at a time by ``O(α²)``).

    The loss is a **sum** over steps and runs: runs are independent (run ``i`` reads and writes only
    table ``i`` of a :class:`~components.modules.QTable` with ``batch_shape=[n_runs]``), so the sum gives
    each run its own exact update. Use ``torch.optim.SGD(q.parameters(), lr=1.0)`` (no momentum, no
    weight decay) for the lecture's rule.

    **Side effect.** Each call counts the visits it updates (``counts += visits``) -- it *consumes*
    the episodes, as the lecture's ``N ← N + 1`` does: call it once per batch of new episodes, and
    follow it with the SGD step. ``reset_counts()`` starts afresh.

    Reads (keys set with :meth:`set_keys`; defaults in brackets): ``observation`` [``"observation"``],
    ``action`` [``"action"``], ``reward`` [``("next", "reward")``], ``done`` [``("next", "done")``],
    ``terminated`` [``("next", "terminated")``], ``truncated`` [``("next", "truncated")``, only with
    ``skip_truncated``] and the valid-step ``mask`` [``"mask"``, written by
    :class:`~components.data.EpisodeBuffer`; TorchRL's ``("collector", "mask")`` is used if it is
    absent; all steps are valid if neither is there], plus whatever ``value_network`` reads. Episodes
    are ``[*batch_shape, ..., T]``, time last; a row may hold several episodes one after another.

    Writes into the input tensordict: ``value_target`` [``"value_target"``] = ``G_t`` and
    ``weight`` [``"mc_weight"``] = ``w_t`` (0 at steps that are not updated), for inspection.

    Returns a tensordict (no batch dims) with ``loss_mc`` (the scalar to differentiate; TorchRL's
    ``loss_*`` naming, like :class:`~components.objectives.ActionValueLoss`'s ``loss_td``) and ``updates``
    (how many returns entered the update, over all runs, detached).

    Args:
        value_network: module writing ``action_value`` ``[..., A]`` from ``observation``, e.g. a
            :class:`~components.modules.QTable`. Its ``batch_shape`` (if any) are the independent runs.
        gamma: discount γ in [0, 1] for ``G_t``; use the task's (``env.gamma``).
        first_visit: first-visit (True, the default) or every-visit (False) Monte-Carlo.
        alpha: constant step size in (0, 1]; ``None`` for the sample average ``1/N``.
        n_states, n_actions: size of the count table; default ``value_network.n_states`` /
            ``.n_actions`` (a ``QTable`` has them). Required for ``alpha=None``.
        skip_truncated: leave out episodes that did not terminate (cut by a time limit, or still running
            at the row's end). By default their returns stop at the cut (the rewards seen), as
            :func:`~components.functional.discounted_returns` does without bootstrap values.

    Example:
        >>> q = QTable(env.n_states, env.n_actions, batch_shape=[n_runs])
        >>> loss_module = MCControlLoss(q, gamma=env.gamma)
        >>> optimizer = torch.optim.SGD(q.parameters(), lr=1.0)
        >>> episodes = buffer.add(td)          # EpisodeBuffer: the episodes that just ended
        >>> if episodes is not None:
        ...     optimizer.zero_grad()
        ...     loss_module(episodes)["loss_mc"].backward()
        ...     optimizer.step()                # Q(s,a) is now the mean of its returns
    """

    @dataclass
    class _AcceptedKeys:
        """Keys the loss reads and writes, set with ``loss.set_keys(name=key)``.

        Attributes:
            observation: integer state indices. Defaults to ``"observation"``.
            action: integer actions taken. Defaults to ``"action"``.
            action_value: written by the value network, ``[..., A]``. Defaults to ``"action_value"``.
            reward: reward of each step. Defaults to ``("next", "reward")``.
            done: the episode ended after the step. Defaults to ``("next", "done")``.
            terminated: the next state is terminal. Defaults to ``("next", "terminated")``.
            truncated: cut by a time limit (read with ``skip_truncated``). Defaults to ``("next", "truncated")``.
            mask: valid steps of padded episodes. Defaults to ``"mask"``.
            value_target: where ``G_t`` is written. Defaults to ``"value_target"``.
            weight: where the per-step weight ``w_t`` is written. Defaults to ``"mc_weight"``.
        """

        observation: NestedKey = "observation"
        action: NestedKey = "action"
        action_value: NestedKey = "action_value"
        reward: NestedKey = ("next", "reward")
        done: NestedKey = ("next", "done")
        terminated: NestedKey = ("next", "terminated")
        truncated: NestedKey = ("next", "truncated")
        mask: NestedKey = "mask"
        value_target: NestedKey = "value_target"
        weight: NestedKey = "mc_weight"

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys
    out_keys = ["loss_mc", "updates"]

    def __init__(
        self,
        value_network: torch.nn.Module,
        *,
        gamma: float,
        first_visit: bool = True,
        alpha: float | None = None,
        n_states: int | None = None,
        n_actions: int | None = None,
        skip_truncated: bool = False,
    ):
        super().__init__()
        self.value_network = value_network
        self.gamma = check_discount(gamma, "gamma")
        self.first_visit = bool(first_visit)
        if alpha is not None and not (0.0 < float(alpha) <= 1.0):
            raise ValueError(f"alpha must lie in (0, 1] (or be None for the sample average 1/N), got {alpha!r}")
        self.alpha = None if alpha is None else float(alpha)
        self.skip_truncated = bool(skip_truncated)
        self.batch_shape = torch.Size(getattr(value_network, "batch_shape", ()))
        n_states = n_states if n_states is not None else getattr(value_network, "n_states", None)
        n_actions = n_actions if n_actions is not None else getattr(value_network, "n_actions", None)
        if (n_states is None or n_actions is None) and self.alpha is None:
            raise ValueError(
                "the sample-average update (alpha=None) keeps visit counts N(s, a) and needs n_states and "
                "n_actions: pass them, use a QTable (which has them), or give a constant alpha"
            )
        self.n_states = None if n_states is None else int(n_states)
        self.n_actions = None if n_actions is None else int(n_actions)
        if self.n_states is not None and self.n_actions is not None:
            counts = torch.zeros(*self.batch_shape, self.n_states, self.n_actions, dtype=torch.long)
        else:
            counts = torch.zeros(0, dtype=torch.long)
        self.register_buffer("counts", counts)

    # ---------------------------------------------------------------- keys
    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass  # no value estimator: the returns come from components.functional

    @property
    def in_keys(self) -> list[NestedKey]:
        keys = self.tensor_keys
        read = [keys.observation, keys.action, keys.reward, keys.done, keys.terminated, keys.mask]
        if self.skip_truncated:
            read.append(keys.truncated)
        for key in getattr(self.value_network, "in_keys", []):
            if key not in read:
                read.append(key)
        return read

    def reset_counts(self) -> None:
        """Forget all visit counts (a fresh experiment; ``Q`` itself is reset by the value network)."""
        self.counts.zero_()

    # ---------------------------------------------------------------- the loss
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        keys = self.tensor_keys
        runs = self.batch_shape
        if tensordict.batch_dims < len(runs) + 1 or tensordict.batch_size[: len(runs)] != runs:
            raise ValueError(
                f"episodes must have batch [*batch_shape, ..., T] = [{', '.join(map(str, runs))}, ..., T] "
                f"(runs first, time last), got batch_size {list(tensordict.batch_size)}"
            )
        shape = tensordict.batch_size
        states = tensordict.get(keys.observation)
        if states.shape != shape:
            raise ValueError(f"{keys.observation!r} must hold one state index per step, shape {list(shape)}, "
                             f"got {list(states.shape)}")
        actions = _flat(tensordict.get(keys.action), shape, "action")

        # Q(S_t, A_t): the value network reads the states; gather the actions taken.
        q_input = tensordict.select(*getattr(self.value_network, "in_keys", [keys.observation]), strict=False)
        q_values = self.value_network(q_input).get(keys.action_value)
        if q_values.shape[:-1] != shape:
            raise ValueError(f"{keys.action_value!r} must have shape [*batch, A] = {list(shape)} + [A], "
                             f"got {list(q_values.shape)}")
        n_actions = q_values.shape[-1]
        if actions.numel() and (actions.min() < 0 or actions.max() >= n_actions):
            raise IndexError(f"{keys.action!r} holds actions outside [0, {n_actions - 1}]")
        chosen = q_values.gather(-1, actions.long().unsqueeze(-1)).squeeze(-1)
        dtype = chosen.dtype

        # G_t, in Q's dtype. A return never runs into padding: the last valid step of a row ends its episode.
        valid = self._valid_steps(tensordict, shape)
        terminated = _flat(tensordict.get(keys.terminated), shape, "terminated").bool()
        done = _flat(tensordict.get(keys.done), shape, "done").bool() | terminated
        next_valid = torch.zeros_like(valid)
        next_valid[..., :-1] = valid[..., 1:]
        episode_end = done | (valid & ~next_valid)
        rewards = _flat(tensordict.get(keys.reward), shape, "reward").to(dtype)
        rewards = torch.where(valid, rewards, torch.zeros((), dtype=dtype))
        returns = discounted_returns(rewards, episode_end, self.gamma)

        # Which returns enter the update: valid steps; first visits only; terminated episodes only.
        selected = valid
        if self.first_visit:
            selected = first_visit_mask(states, actions, done=episode_end, mask=valid)
        if self.skip_truncated:
            selected = selected & self._in_terminated_episode(shape, episode_end, terminated)

        weights = self._weights(states, actions, selected, dtype)
        error = torch.where(selected, returns - chosen, torch.zeros((), dtype=dtype))
        loss = (weights * 0.5 * error.pow(2)).sum()

        tensordict.set(keys.value_target, returns.detach())
        tensordict.set(keys.weight, weights.detach())
        return TensorDict({"loss_mc": loss, "updates": selected.sum().detach()}, batch_size=[])

    def _valid_steps(self, tensordict: TensorDictBase, shape: torch.Size) -> torch.Tensor:
        mask = tensordict.get(self.tensor_keys.mask, default=None)
        if mask is None:
            mask = tensordict.get(("collector", "mask"), default=None)
        if mask is None:
            return torch.ones(shape, dtype=torch.bool, device=tensordict.device)
        return _flat(mask, shape, "mask").bool()

    def _in_terminated_episode(self, shape, episode_end, terminated) -> torch.Tensor:
        """True at steps whose episode ends by termination (not a time limit, not the row's end)."""
        ended_terminal = episode_end & terminated
        # Episode index of each step within its row, and whether that episode's last step terminated.
        episode = episode_end.long().cumsum(-1) - episode_end.long()
        per_episode = torch.zeros(*shape[:-1], shape[-1] + 1, dtype=torch.long, device=episode.device)
        per_episode.scatter_add_(-1, episode, ended_terminal.long())
        return per_episode.gather(-1, episode).bool()

    def _weights(self, states, actions, selected, dtype) -> torch.Tensor:
        if self.alpha is not None:
            weights = torch.where(selected, torch.tensor(self.alpha, dtype=dtype),
                                  torch.zeros((), dtype=dtype))
            if self.counts.numel():
                with torch.no_grad():
                    self._count(states, actions, selected)
            return weights
        S, A = self.n_states, self.n_actions
        if states.numel() and (states.min() < 0 or states.max() >= S):
            raise IndexError(f"{self.tensor_keys.observation!r} holds states outside [0, {S - 1}]")
        n_runs = self.batch_shape.numel()
        pairs = (states.long() * A + actions.long()).reshape(n_runs, -1)
        counts = self.counts.reshape(n_runs, S * A)
        with torch.no_grad():
            weights, counts_after = sample_average_weights(pairs, selected.reshape(n_runs, -1), counts, dtype)
            self.counts.copy_(counts_after.reshape(self.counts.shape))
        return weights.reshape(selected.shape)

    def _count(self, states, actions, selected) -> None:
        n_runs = self.batch_shape.numel()
        pairs = (states.long() * self.n_actions + actions.long()).reshape(n_runs, -1)
        counts = self.counts.reshape(n_runs, -1)
        counts = counts.scatter_add(-1, pairs, selected.reshape(n_runs, -1).long())
        self.counts.copy_(counts.reshape(self.counts.shape))

    def extra_repr(self) -> str:
        rule = "1/N (sample average)" if self.alpha is None else f"alpha={self.alpha:g}"
        return (f"gamma={self.gamma:g}, {'first' if self.first_visit else 'every'}-visit, step size {rule}, "
                f"batch_shape={list(self.batch_shape)}")


def _flat(x: torch.Tensor, shape: torch.Size, name: str) -> torch.Tensor:
    """A per-step entry as ``[*shape]``: TorchRL's trailing dim of 1 (rewards, flags) is dropped."""
    if x.shape == shape:
        return x
    if x.shape == (*shape, 1):
        return x.squeeze(-1)
    raise ValueError(f"{name!r} must have shape {list(shape)} or {list(shape) + [1]}, got {list(x.shape)}")
