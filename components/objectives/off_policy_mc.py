"""Off-policy Monte-Carlo prediction and control by importance sampling, in the book's incremental form.

Sutton & Barto, 2nd ed., §5.6-5.7 (lecture note 000, "Off-Policy Learning", "Importance Sampling for
Off-Policy Monte-Carlo"; note 004, "On-policy and off-policy learning"). Episodes come from a behaviour
policy μ whose log-probabilities ``log μ(A_t|S_t)`` are stored with every step (``action_log_prob``).
For each episode, backwards from its last step, with ``G ← 0``, ``W ← 1``:

**Off-policy MC prediction** (the §5.6 box; estimates ``q_π``, or ``v_π`` with a V-table)::

    G ← γ G + R_{t+1}
    C(S_t, A_t) ← C(S_t, A_t) + W
    Q(S_t, A_t) ← Q(S_t, A_t) + (W / C(S_t, A_t)) (G − Q(S_t, A_t))          (eq. 5.7-5.8)
    W ← W π(A_t|S_t) / μ(A_t|S_t);  stop the episode if W = 0

For ``V(S_t)`` the ratio ``ρ_t`` enters before the update (``W_t = ρ_{t:T−1}``, eq. 5.6); for
``Q(S_t, A_t)`` after it (``W_t = ρ_{t+1:T−1}``: the action is given). ``Q(s, a)`` is then the weighted
importance-sampling estimate ``Σ W G / Σ W`` of all returns seen after ``(s, a)``.

**Off-policy MC control** (the §5.7 box): the same with π greedy with respect to ``Q`` itself,
``π(S_t) = argmax_a Q(S_t, a)`` (ties to the lowest action index), evaluated right after the update of
``Q(S_t, A_t)``; if ``A_t ≠ π(S_t)`` the episode stops there, else ``W ← W / μ(A_t|S_t)``. It learns only
from the tails of episodes in which the behaviour policy acted greedily. Where ``Q`` starts above every
return (0 on a task whose rewards are all negative) the untried actions stay greedy, every tail is cut at
its last step and nothing else is learned: start ``Q`` below the worst return.

**Ordinary importance sampling** (``weighting="ordinary"``, eq. 5.5) is the incremental sample average
of ``W G`` instead: ``N(S_t, A_t) ← N + 1``, ``Q ← Q + (1/N)(W G − Q)``, and every visit counts, also
those with ``W = 0`` (their target is 0), so ``Q(s, a) = Σ W G / n``. For control the target is 0 at the
steps earlier in the episode than the cut-off.

Why not TorchRL: its off-policy corrections (V-trace, PPO's clipped ratio) are per-step corrections of TD
targets averaged over the batch, not Monte-Carlo estimates with cumulative weights ``C`` and a greedy cut-off.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.objectives import LossModule

from components.checks import check_discount
from components.functional import discounted_returns
from components.functional.importance import log_importance_ratios, log_probabilities_of_actions
from components.functional.importance_sampling import log_cumulative_ratios

__all__ = ["OffPolicyMCLoss", "IS_WEIGHTINGS"]

IS_WEIGHTINGS = ("ordinary", "weighted")
"""The two estimators: ordinary (``N ← N + 1``, target ``W G``; eq. 5.5) and weighted (``C ← C + W``,
step ``W/C``; eq. 5.6-5.8)."""


class OffPolicyMCLoss(LossModule):
    """Off-policy Monte-Carlo prediction (§5.6) or control (§5.7) by importance sampling, as the loss
    ``Σ_t w_t · ½ (y_t − Q(S_t, A_t))²`` whose SGD step with learning rate 1 is the book's update.

    **The weights.** Every update of a pair (``(s, a)`` for a Q-table, ``s`` for a V-table) brings a weight
    ``ω`` and a target ``y``: ``ω = W``, ``y = G`` for weighted IS; ``ω = 1``, ``y = W G`` for ordinary IS.
    The buffer ``cumulative_weights`` holds the book's ``C`` (the visit count ``N`` for ordinary IS), one
    table per run. After all updates of a call the book's incremental rule has made ``Q`` the
    ``ω``-weighted average of all targets so far,

        ``Q' = (C Q + Σ_j ω_j y_j) / (C + Σ_j ω_j) = Q + Σ_j (ω_j / C') (y_j − Q)``,  ``C' = C + Σ_j ω_j``,

    whatever the order of the updates, so the loss weight of update ``j`` is ``w_j = ω_j / C'`` (0 where
    ``ω_j = 0``) and one step of ``torch.optim.SGD(lr=1)`` gives exactly ``Q'``. For one update this is
    eq. 5.8, ``C ← C + W; Q ← Q + (W/C)(G − Q)``. A pair never updated with ``ω > 0`` keeps its initial
    value; the first ``W > 0`` replaces it by ``G`` (weight ``W/W = 1``). As with
    :class:`~components.objectives.MCControlLoss`, the loss is summed over steps and runs (run ``i`` reads
    and writes only table ``i``), and each call *consumes* its episodes (it adds to ``C``): call it once
    per batch of new episodes, then take the SGD step.

    **Batch semantics.** Prediction (a fixed target policy): the weights ``W`` do not depend on ``Q``, so
    any batch -- several episodes per row, several rows (parallel episodes) per run, revisits -- gives
    exactly the result of the book's updates one episode after another. Control (``target_policy=
    "greedy"``): where an episode stops depends on ``Q`` as updated so far. Within one **row** (the last
    batch dim before time, e.g. one run's stream of concatenated episodes) episodes are processed exactly
    as the book does, one after another in time order, each backwards, every cut-off test seeing all
    earlier updates of the row (also revisits within an episode). **Rows are parallel**: the cut-off
    tests of a row do not see the updates of the other rows of the same run in the same call (they see
    ``Q`` and ``C`` as they were before the call, plus their own row's updates); the updates of all rows
    are then combined exactly as above. So batches ``[n_runs, T]`` (one row per run) are the book's
    sequential algorithm; ``[n_runs, n_envs, T]`` from parallel envs is "each episode tests against the
    greedy policy of the ``Q`` before the call", as parallel actors would.

    **Which steps.** Only complete episodes: those that end in a terminal state inside the batch (or,
    with ``count_truncated``, by a time limit). Steps masked out (``mask``, else TorchRL's
    ``("collector", "mask")``) are left out and end the episode before them. The book's algorithms are
    every-visit, and so is this loss.

    Reads (``set_keys``; defaults in brackets): ``observation`` [``"observation"``], ``action``
    [``"action"``], ``behaviour_log_prob`` [``"action_log_prob"``, ``log μ(A_t|S_t)``], ``reward``
    [``("next", "reward")``], ``done``, ``terminated``, ``truncated`` [under ``"next"``], ``mask``
    [``"mask"``], and what the value network reads. Writes into the input: ``value_target``
    [``"value_target"``] = ``y``, ``weight`` [``"mc_weight"``] = ``w``, ``importance_weight``
    [``"importance_weight"``] = the ``W`` used (0 where the episode had stopped or the step is unused).

    Returns ``TensorDict(loss_mc=..., updates=...)``; ``updates`` counts the steps with ``ω > 0``.

    Args:
        value_network: a :class:`~components.modules.QTable` (writes ``action_value``) or, for prediction
            of state values, a :class:`~components.modules.VTable` (writes ``state_value``); any module
            writing one of these keys for integer states works. Its ``batch_shape`` are the runs.
        gamma: discount γ in [0, 1].
        target_policy: ``"greedy"`` for control (π greedy with respect to the network's own ``Q``), or
            the target's probabilities ``π(a|s)``, a tensor ``[S, A]`` or ``[*batch_shape, S, A]`` (one
            per run), for prediction.
        weighting: ``"weighted"`` (the default, eq. 5.6-5.8) or ``"ordinary"`` (eq. 5.5).
        n_states, n_actions: size of ``C``; default ``value_network.n_states`` / ``.n_actions``.
        count_truncated: also learn from episodes ended by a time limit (their return stops at the cut).

    Example (control, the §5.7 box)::

        q = QTable(S, A, batch_shape=[n_runs], dtype=torch.float64)
        loss_module = OffPolicyMCLoss(q, gamma=env.gamma, target_policy="greedy")
        optimizer = torch.optim.SGD(q.parameters(), lr=1.0)
        episodes = collect_episodes(env, behaviour, max_steps)   # stores action_log_prob
        optimizer.zero_grad(); loss_module(episodes)["loss_mc"].backward(); optimizer.step()
    """

    @dataclass
    class _AcceptedKeys:
        """Keys the loss reads and writes, set with ``loss.set_keys(name=key)``.

        Attributes:
            observation: integer state indices. Defaults to ``"observation"``.
            action: integer actions taken. Defaults to ``"action"``.
            behaviour_log_prob: ``log μ(A_t|S_t)`` of the policy that acted. Defaults to ``"action_log_prob"``.
            action_value: written by a Q network, ``[..., A]``. Defaults to ``"action_value"``.
            state_value: written by a V network, ``[..., 1]``. Defaults to ``"state_value"``.
            reward: defaults to ``("next", "reward")``.
            done: defaults to ``("next", "done")``.
            terminated: defaults to ``("next", "terminated")``.
            truncated: defaults to ``("next", "truncated")``.
            mask: valid steps. Defaults to ``"mask"`` (then ``("collector", "mask")``).
            value_target: where ``y`` is written. Defaults to ``"value_target"``.
            weight: where ``w`` is written. Defaults to ``"mc_weight"``.
            importance_weight: where ``W`` is written. Defaults to ``"importance_weight"``.
        """

        observation: NestedKey = "observation"
        action: NestedKey = "action"
        behaviour_log_prob: NestedKey = "action_log_prob"
        action_value: NestedKey = "action_value"
        state_value: NestedKey = "state_value"
        reward: NestedKey = ("next", "reward")
        done: NestedKey = ("next", "done")
        terminated: NestedKey = ("next", "terminated")
        truncated: NestedKey = ("next", "truncated")
        mask: NestedKey = "mask"
        value_target: NestedKey = "value_target"
        weight: NestedKey = "mc_weight"
        importance_weight: NestedKey = "importance_weight"

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys
    out_keys = ["loss_mc", "updates"]

    def __init__(
        self,
        value_network: torch.nn.Module,
        *,
        gamma: float,
        target_policy: str | torch.Tensor = "greedy",
        weighting: str = "weighted",
        n_states: int | None = None,
        n_actions: int | None = None,
        count_truncated: bool = False,
    ):
        super().__init__()
        self.value_network = value_network
        self.gamma = check_discount(gamma, "gamma")
        if weighting not in IS_WEIGHTINGS:
            raise ValueError(f"weighting must be one of {', '.join(IS_WEIGHTINGS)}, got {weighting!r}")
        self.weighting = weighting
        self.count_truncated = bool(count_truncated)
        self.batch_shape = torch.Size(getattr(value_network, "batch_shape", ()))
        writes = list(getattr(value_network, "out_keys", []))
        if "action_value" in writes:
            self.action_values = True
        elif "state_value" in writes:
            self.action_values = False
        else:
            raise ValueError("value_network must write 'action_value' (a Q-table) or 'state_value' (a V-table); "
                             f"its out_keys are {writes}")
        self.n_states = int(n_states if n_states is not None else getattr(value_network, "n_states", 0))
        n_actions = n_actions if n_actions is not None else getattr(value_network, "n_actions", None)
        if isinstance(target_policy, str):
            if target_policy != "greedy":
                raise ValueError(f"target_policy must be 'greedy' (control) or a tensor of probabilities "
                                 f"π(a|s) [S, A] (prediction), got {target_policy!r}")
            if not self.action_values:
                raise ValueError("control (target_policy='greedy') needs action values: use a Q-table")
            self.control = True
        else:
            self.control = False
            probabilities = torch.as_tensor(target_policy, dtype=torch.float64)
            n_actions = n_actions if n_actions is not None else probabilities.shape[-1]
            self._check_target(probabilities, int(n_actions))
            self.register_buffer("target_probabilities", probabilities)
        if self.n_states < 1 or n_actions is None:
            raise ValueError("the cumulative weights C need n_states and n_actions: pass them, or use a "
                             "QTable / VTable (which have them)")
        self.n_actions = int(n_actions)
        shape = (*self.batch_shape, self.n_states) + ((self.n_actions,) if self.action_values else ())
        self.register_buffer("cumulative_weights", torch.zeros(shape, dtype=torch.float64))

    def _check_target(self, probabilities: torch.Tensor, n_actions: int) -> None:
        expected = [(self.n_states, n_actions), (*self.batch_shape, self.n_states, n_actions)]
        if tuple(probabilities.shape) not in expected:
            raise ValueError(f"target_policy must have shape [S, A] = {list(expected[0])} or "
                             f"[*batch_shape, S, A] = {list(expected[1])}, got {list(probabilities.shape)}")
        if not torch.isfinite(probabilities).all() or (probabilities < 0).any() or \
                ((probabilities.sum(-1) - 1).abs() > 1e-6).any():
            raise ValueError("target_policy must hold probabilities: non-negative rows that sum to 1 over actions")

    # ---------------------------------------------------------------- keys
    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass  # no value estimator: the returns and ratios come from components.functional

    @property
    def in_keys(self) -> list[NestedKey]:
        keys = self.tensor_keys
        read = [keys.observation, keys.action, keys.behaviour_log_prob, keys.reward, keys.done, keys.terminated,
                keys.mask]
        if self.count_truncated:
            read.append(keys.truncated)
        return list(dict.fromkeys([*read, *getattr(self.value_network, "in_keys", [])]))

    def reset_counts(self) -> None:
        """Forget ``C`` (the cumulative weights, or visit counts for ordinary IS): a fresh experiment."""
        self.cumulative_weights.zero_()

    # ---------------------------------------------------------------- the loss
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        keys, runs = self.tensor_keys, self.batch_shape
        shape = tensordict.batch_size
        if tensordict.batch_dims < len(runs) + 1 or shape[: len(runs)] != runs:
            raise ValueError(f"episodes must have batch [*batch_shape, ..., T] = [{', '.join(map(str, runs))}, ..., T] "
                             f"(runs first, time last), got batch_size {list(shape)}")
        states = _flat(tensordict.get(keys.observation), shape, keys.observation)
        actions = _flat(tensordict.get(keys.action), shape, keys.action)
        for name, x, size in (("observation", states, self.n_states), ("action", actions, self.n_actions)):
            if x.is_floating_point() or x.dtype == torch.bool:
                raise ValueError(f"{name!r} must hold integer indices, got dtype {x.dtype}")
            if x.numel() and (x.min() < 0 or x.max() >= size):
                raise IndexError(f"{name!r} holds indices outside [0, {size - 1}]")
        states, actions = states.long(), actions.long()
        valid = self._valid_steps(tensordict, shape)
        behaviour = _flat(tensordict.get(keys.behaviour_log_prob), shape, keys.behaviour_log_prob).to(torch.float64)
        behaviour = torch.where(valid, behaviour, 0.0)  # padding: any finite number

        # Episodes: a step ends one if done or terminated, or if the next step is missing or masked out.
        terminated = _flat(tensordict.get(keys.terminated), shape, keys.terminated).bool()
        done = _flat(tensordict.get(keys.done), shape, keys.done).bool() | terminated
        next_valid = torch.zeros_like(valid)
        next_valid[..., :-1] = valid[..., 1:]
        end = done | ~valid | ~next_valid
        good_end = valid & (done if self.count_truncated else terminated)
        selected = valid & _ends_well(end, good_end)
        rewards = _flat(tensordict.get(keys.reward), shape, keys.reward).to(torch.float64)
        returns = discounted_returns(torch.where(valid, rewards, 0.0), end, self.gamma)

        # Current estimates: Q(S_t, ·) [*shape, A] or V(S_t) [*shape].
        net_in = tensordict.select(*getattr(self.value_network, "in_keys", [keys.observation]), strict=False)
        out = self.value_network(net_in)
        value_key = keys.action_value if self.action_values else keys.state_value
        values = out.get(value_key, None)
        if values is None:
            raise KeyError(f"the value network did not write {value_key!r}")
        if self.action_values:
            if values.shape != (*shape, self.n_actions):
                raise ValueError(f"{value_key!r} must have shape {list(shape) + [self.n_actions]}, got {list(values.shape)}")
            estimate = values.gather(-1, actions.unsqueeze(-1)).squeeze(-1)
        else:
            estimate = _flat(values, shape, value_key)

        # W_t: the ratio of the rest of the episode (after A_t for Q, from A_t on for V).
        n_runs = runs.numel()
        row_shape = (n_runs, -1, shape[-1])  # [R, rows per run, T]
        if self.control:
            log_ratios = log_importance_ratios(torch.zeros_like(behaviour), behaviour)  # π(A_t|S_t) = 1 while greedy
        else:
            target = self.target_probabilities.to(torch.float64)
            target = target.expand(*runs, *target.shape[-2:]).reshape(n_runs, self.n_states, self.n_actions)
            pi_rows = target.gather(1, states.reshape(n_runs, -1, 1).expand(-1, -1, self.n_actions))
            log_target = log_probabilities_of_actions(pi_rows.reshape(*shape, self.n_actions), actions)
            log_ratios = log_importance_ratios(torch.where(valid, log_target, 0.0), behaviour)
        W = log_cumulative_ratios(log_ratios, end, exclusive=self.action_values).exp()

        pairs = states * self.n_actions + actions if self.action_values else states
        C = self.cumulative_weights.reshape(n_runs, -1)
        if self.control:
            q_rows = values.detach().to(torch.float64).reshape(*row_shape, self.n_actions)
            omega, targets, W_used = self._greedy_cutoffs(states.reshape(row_shape), actions.reshape(row_shape), q_rows,
                                                          W.reshape(row_shape), returns.reshape(row_shape),
                                                          selected.reshape(row_shape), end.reshape(row_shape), C)
            omega, targets, W_used = (x.reshape(shape) for x in (omega, targets, W_used))
        else:
            W_used = torch.where(selected, W, 0.0)
            omega = W_used if self.weighting == "weighted" else selected.to(torch.float64)
            targets = returns if self.weighting == "weighted" else W_used * returns

        if not torch.isfinite(W_used).all():
            raise ValueError("an importance weight W overflowed float64 (a very long episode with large ratios): "
                             "shorten the episodes (a time limit) or use a behaviour policy closer to the target")
        # w = ω / C' with C' = C + Σ ω over the run's updates of the pair (the derivation is in the class doc).
        with torch.no_grad():
            flat_pairs = pairs.reshape(n_runs, -1)
            C_after = C.scatter_add(-1, flat_pairs, omega.reshape(n_runs, -1))
            total = C_after.gather(-1, flat_pairs).reshape(shape)
            weights = torch.where(omega > 0, omega / total.clamp_min(torch.finfo(torch.float64).tiny), 0.0)
            self.cumulative_weights.copy_(C_after.reshape(self.cumulative_weights.shape))
        dtype = estimate.dtype
        error = torch.where(omega > 0, targets.to(dtype) - estimate, torch.zeros((), dtype=dtype))
        loss = (weights.to(dtype) * 0.5 * error.pow(2)).sum()

        tensordict.set(keys.value_target, targets.to(dtype))
        tensordict.set(keys.weight, weights.to(dtype))
        tensordict.set(keys.importance_weight, W_used.to(dtype))
        return TensorDict({"loss_mc": loss, "updates": (omega > 0).sum()}, batch_size=[])

    def _greedy_cutoffs(self, states, actions, q_values, W, returns, selected, end, C):
        """The §5.7 inner loop, row by row: which steps are updated before ``A_t ≠ argmax_a Q(S_t, a)``.

        All inputs are ``[R, M, T]`` (``q_values`` ``[R, M, T, A]``), ``C`` is ``[R, S·A]``. Returns ``ω``,
        ``y`` and the ``W`` used, ``[R, M, T]``. One Python step per position of the processing order
        (episodes in time order, each backwards), all rows at once. Each row sees ``Q`` and ``C`` from
        before the call plus its own updates so far, kept as sums ``Σ ω`` and ``Σ ω y`` per (row, state,
        action) touched: the current ``Q(s, a) = (C Q + Σ ω y) / (C + Σ ω)``.
        """
        R, M, T = states.shape
        A = self.n_actions
        rows = R * M
        flat = [x.reshape(rows, T) for x in (states, actions, W, returns, selected, end)]
        states, actions, W, returns, selected, end = flat
        q_values = q_values.reshape(rows, T, A)
        C0 = C.reshape(R, self.n_states, A).gather(1, states.reshape(R, M * T, 1).expand(-1, -1, A))
        C0 = C0.reshape(rows, T, A)  # C(S_t, ·) before the call

        # Processing order: within each episode [start, stop] the step at position p is stop + start − p.
        time = torch.arange(T, device=states.device).expand(rows, T)
        stop = torch.where(end, time, T).flip(-1).cummin(-1).values.flip(-1)
        start = torch.cat([torch.zeros_like(time[:, :1]), torch.where(end, time + 1, 0)[:, :-1]], -1).cummax(-1).values
        order = start + stop - time
        # Compact ids of the (row, state) entries touched, for the per-row sums.
        _, ids = torch.unique(torch.arange(rows, device=states.device).unsqueeze(-1) * self.n_states + states,
                              return_inverse=True)
        per_step = [x.gather(-1, order) for x in (states, actions, W, returns, selected, end, ids)]
        _, actions_p, W_p, returns_p, selected_p, first_p, ids_p = per_step
        q_p = q_values.gather(1, order.unsqueeze(-1).expand(-1, -1, A))
        C_p = C0.gather(1, order.unsqueeze(-1).expand(-1, -1, A))
        weight_sum = torch.zeros(int(ids.max()) + 1 if ids.numel() else 0, A, dtype=torch.float64, device=states.device)
        target_sum = torch.zeros_like(weight_sum)
        omega_p, targets_p, used_p = (torch.zeros(rows, T, dtype=torch.float64, device=states.device) for _ in range(3))

        going = torch.ones(rows, dtype=torch.bool, device=states.device)
        ordinary = self.weighting == "ordinary"
        for p in range(T):
            going = going | first_p[:, p]  # an episode's last step is processed first: W = 1 again
            sel, action, index = selected_p[:, p], actions_p[:, p], ids_p[:, p]
            w_now = torch.where(going & sel, W_p[:, p], 0.0)
            omega = sel.to(torch.float64) if ordinary else w_now
            target = w_now * returns_p[:, p] if ordinary else returns_p[:, p]
            weight_sum.index_put_((index, action), omega, accumulate=True)
            target_sum.index_put_((index, action), omega * target, accumulate=True)
            omega_p[:, p], targets_p[:, p], used_p[:, p] = omega, target, w_now
            # The greedy test, with Q(S_t, ·) as updated so far by this row.
            numerator = C_p[:, p] * q_p[:, p] + target_sum[index]
            denominator = C_p[:, p] + weight_sum[index]
            q_now = torch.where(denominator > 0, numerator / denominator.clamp_min(torch.finfo(torch.float64).tiny),
                                q_p[:, p])
            going = going & (~sel | (q_now.argmax(-1) == action))

        inverse = torch.empty_like(order).scatter_(-1, order, time)  # position of step t
        return tuple(x.gather(-1, inverse).reshape(R, M, T) for x in (omega_p, targets_p, used_p))

    def _valid_steps(self, tensordict: TensorDictBase, shape: torch.Size) -> torch.Tensor:
        mask = tensordict.get(self.tensor_keys.mask, default=None)
        if mask is None:
            mask = tensordict.get(("collector", "mask"), default=None)
        if mask is None:
            return torch.ones(shape, dtype=torch.bool, device=tensordict.device)
        return _flat(mask, shape, "mask").bool()

    def extra_repr(self) -> str:
        mode = "control (greedy target)" if self.control else "prediction"
        kind = "Q(s, a)" if self.action_values else "V(s)"
        return f"{mode} of {kind}, {self.weighting} IS, gamma={self.gamma:g}, batch_shape={list(self.batch_shape)}"


def _ends_well(end: torch.Tensor, good_end: torch.Tensor) -> torch.Tensor:
    """True at the steps whose episode (up to the next ``end``) ends at a step where ``good_end`` holds."""
    n_time = end.shape[-1]
    if n_time == 0:
        return end.clone()
    time = torch.arange(n_time, device=end.device)
    stop = torch.where(end, time, n_time - 1).flip(-1).cummin(-1).values.flip(-1)
    return good_end.gather(-1, stop)


def _flat(x: torch.Tensor, shape: torch.Size, name) -> torch.Tensor:
    """A per-step entry as ``[*shape]``: TorchRL's trailing dim of 1 (rewards, flags) is dropped."""
    if x is None:
        raise KeyError(f"OffPolicyMCLoss needs the key {name!r} in its input tensordict")
    if x.shape == shape:
        return x
    if x.shape == (*shape, 1):
        return x.squeeze(-1)
    raise ValueError(f"{name!r} must have shape {list(shape)} or {list(shape) + [1]}, got {list(x.shape)}")
