"""Model-free prediction: Monte-Carlo and TD losses that learn ``V^π`` from trajectories of a fixed policy.

Every method here is the lectures' update ``V(s) ← V(s) + α (target − V(s))`` written as one gradient step
of ``½ (target − V(s))²`` (DESIGN.md, "One update rule for tables, features and networks"). With a
:class:`~components.modules.VTable` and ``torch.optim.SGD(lr=α)`` one ``loss.backward(); optimizer.step()``
is exactly the tabular update; with features or a network it is the semi-gradient update of Sutton &
Barto §9.3. Losses are **summed**, never averaged, over independent runs and time steps, so each run's
update is its own lecture update whatever the batch.

==============================  ==========================================  ==========================
loss                            target of ``V(S_t)``                        Sutton & Barto, 2nd ed.
==============================  ==========================================  ==========================
:class:`MCPredictionLoss`       ``G_t`` of a complete episode               §5.1, §6.1 eq. 6.1
:class:`TDPredictionLoss`       ``R_{t+1} + γ V(S_{t+1})``                  §6.1 eq. 6.2 (TD(0))
``TDPredictionLoss(n=n)``       ``G_{t:t+n}``                               §7.1 eqs. 7.1-7.2
``TDPredictionLoss(lmbda=λ)``   ``G^λ_t``                                   §12.1 eqs. 12.3-12.4
==============================  ==========================================  ==========================

The online backward view (TD(λ) with eligibility traces, true online TD(λ)) is not a loss but an
updater: :class:`~components.objectives.traces.EligibilityTraceUpdater`.

Inputs are TorchRL trajectories: a TensorDict ``[*B, T]`` with time last, ``observation``,
``("next", "observation")``, ``("next", "reward")`` ``[*B, T, 1]``, ``("next", "done")``,
``("next", "terminated")``. The targets come from :mod:`components.functional`. Positions to leave out
(padding, steps after a run's last episode) are marked False in TorchRL's validity mask
``("collector", "mask")`` (the key :class:`~torchrl.data.SliceSampler` writes; see
``LossModule.loss_mask_key``).

**Per-run step sizes.** ``step_size`` (a number or a tensor broadcastable to the run dims ``*B``)
multiplies each run's terms of the loss: with ``SGD(lr=1)`` run ``b`` then takes the step ``α_b``.
A sweep over α is one batch, e.g. tables of batch shape ``[n_alphas, n_runs]`` with
``step_size=alphas[:, None]``.

Why not TorchRL's pieces: its value losses average over the batch (which changes each run's step size),
it has no first-visit or ``1/N`` Monte-Carlo loss, and its ``MultiStep`` bootstraps from a terminal state
``n`` steps ahead, which :func:`n_step_transitions` does not.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import math

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import dispatch
from tensordict.utils import NestedKey
from torchrl.objectives import AUTO_LOSS_MASK_KEYS, LossModule

from components.checks import check_count, check_discount, check_tensor_in_range, check_unit_interval
from components.functional import discounted_returns, lambda_returns, n_step_returns, td_targets
from components.objectives.mc_control import first_visit_mask, sample_average_weights

__all__ = ["MCPredictionLoss", "TDPredictionLoss", "n_step_transitions"]


# ---------------------------------------------------------------------------------------------------
# Shared plumbing
# ---------------------------------------------------------------------------------------------------


class _PredictionLoss(LossModule):
    """What both prediction losses share: the value network, keys, validity mask, per-run step size."""

    def __init__(self, value_network, gamma: float, step_size):
        super().__init__()
        if not hasattr(value_network, "in_keys"):
            raise TypeError(
                "value_network must be a TensorDict module with in_keys (e.g. a VTable, or a TensorDictModule "
                f"writing 'state_value'), got {type(value_network).__name__}"
            )
        self.value_network = value_network
        self.gamma = check_discount(gamma)
        self.reduction = "sum"
        if step_size is None:
            self.step_size = None
        else:
            step_size = check_tensor_in_range(torch.as_tensor(step_size, dtype=torch.get_default_dtype()),
                                              "step_size", 0.0, math.inf)
            self.register_buffer("step_size", step_size)

    # TorchRL calls this from set_keys(); the prediction losses have no value estimator to forward to.
    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    def _state_values(self, tensordict: TensorDictBase) -> torch.Tensor:
        """``V`` of the observations in ``tensordict`` (root or ``"next"``), shape ``tensordict.batch_size``."""
        inputs = tensordict.select(*self.value_network.in_keys, strict=False)
        missing = [key for key in self.value_network.in_keys if key not in inputs.keys(True)]
        if missing:
            raise KeyError(f"{type(self).__name__}: the value network reads {missing}, which the tensordict lacks")
        out = self.value_network(inputs)
        values = out.get(self.tensor_keys.value, None)
        if values is None:
            raise KeyError(
                f"{type(self).__name__}: the value network did not write {self.tensor_keys.value!r} "
                "(set_keys(value=...) names the key it writes)"
            )
        return _per_step(values, tensordict.batch_size, self.tensor_keys.value)

    def _per_step(self, tensordict: TensorDictBase, key: NestedKey, flags: bool = False) -> torch.Tensor:
        value = tensordict.get(key, None)
        if value is None:
            raise KeyError(f"{type(self).__name__} needs the key {key!r} in its input tensordict")
        value = _per_step(value, tensordict.batch_size, key)
        return value.bool() if flags else value

    def _valid(self, tensordict: TensorDictBase) -> torch.Tensor:
        """Positions that count: TorchRL's validity mask(s) where present (``loss_mask_key``), else all."""
        key = self.loss_mask_key
        keys = () if key is None else AUTO_LOSS_MASK_KEYS if key == "auto" else (key,)
        valid = torch.ones(tensordict.batch_size, dtype=torch.bool, device=tensordict.device)
        for key in keys:
            mask = tensordict.get(key, None)
            if mask is not None:
                valid = valid & _per_step(mask, tensordict.batch_size, key).bool()
        return valid

    def _step_weights(self, batch_shape: torch.Size) -> torch.Tensor | float:
        """``step_size`` shaped to broadcast against ``[*B, T]`` (one value per run, the same at every t)."""
        if self.step_size is None:
            return 1.0
        alpha = self.step_size
        run_shape = batch_shape[:-1]
        checked = self.__dict__.setdefault("_checked_run_shapes", set())
        if (tuple(alpha.shape), tuple(run_shape)) not in checked:
            try:
                if torch.broadcast_shapes(alpha.shape, run_shape) != run_shape:
                    raise RuntimeError
            except RuntimeError:
                raise ValueError(
                    f"step_size of shape {tuple(alpha.shape)} must broadcast to the run dims {tuple(run_shape)} "
                    f"of the trajectory {tuple(batch_shape)} (time, the last dim, is added here)"
                ) from None
            checked.add((tuple(alpha.shape), tuple(run_shape)))
        return alpha.reshape(alpha.shape + (1,))


# ---------------------------------------------------------------------------------------------------
# Monte-Carlo prediction
# ---------------------------------------------------------------------------------------------------


class MCPredictionLoss(_PredictionLoss):
    """Monte-Carlo prediction: move ``V(S_t)`` towards the return ``G_t`` of complete episodes.

    ``loss = Σ_{b, t used} w_{b,t} · ½ (G_{b,t} − V(S_{b,t}))²``,  ``G_t = R_{t+1} + γ R_{t+2} + ... + γ^{T-t-1} R_T``

    (Sutton & Barto, 2nd ed., §5.1 "first-visit MC prediction" and every-visit MC; §6.1 eq. 6.1
    "constant-α MC"; lecture notes 002 and 004 "Monte-Carlo policy evaluation", 001 "direct evaluation").
    Returns come from :func:`~components.functional.discounted_returns`, without bootstrapping.

    **Which steps are used.** Only steps of *complete* episodes, those that end in a terminal state
    inside the trajectory: the steps of an episode cut by the trajectory's end have no return yet and are
    left out (call the loss again once the episode has finished). An episode ended by a time limit
    (``("next", "truncated")``) is left out too, unless ``count_truncated=True`` makes its end count as
    the episode's end. Positions marked False in ``("collector", "mask")`` are left out. With
    ``first_visit=True`` only the first visit of each state in each episode of each run is used
    (:func:`~components.objectives.mc_control.first_visit_mask`, shared with MC control; feature
    observations are compared as whole vectors); with ``first_visit=False`` every visit is.

    **Step sizes.** Three ways:

    * ``sample_average=True``: the incremental mean of the lectures, ``N(s) ← N(s) + 1``,
      ``V(s) ← V(s) + (1/N(s)) (G − V(s))``, so ``V(s)`` is the average of all returns seen from ``s``.
      Use ``SGD(lr=1)``. The counts ``N`` are the buffer :attr:`visit_counts` ``[*batch_shape, n_states]``
      (saved in ``state_dict``); each call of the loss adds the visits it trains on. When a batch
      holds ``k`` returns ``G_1..G_k`` of one state (every-visit, or several episodes), each gets the weight
      ``1/N_after`` with ``N_after = N_before + k``. Then one SGD step with ``lr=1`` gives

      ``V ← V + Σ_i (G_i − V) / N_after = (N_before · V + Σ_i G_i) / (N_before + k)``,

      which is the sample mean of all ``N_before + k`` returns when ``V`` was the mean of the first
      ``N_before`` -- the same as ``k`` incremental updates one after the other. Needs integer
      observations in ``[0, n_states)``.
    * ``step_size=α`` (a number, or a tensor broadcastable to the run dims for one α per run):
      weight α, use ``SGD(lr=1)``.
    * neither: weight 1, use ``SGD(lr=α)``: constant-α MC, ``V(s) ← V(s) + α (G − V(s))``.

    With a constant step size, several returns of one state in one batch add up, ``V ← V + α Σ_i
    (G_i − V)`` (all computed from the ``V`` before the batch), which differs from updating after each
    visit by ``O(α²)``.

    Args:
        value_network: writes ``state_value`` ``[*B, T, 1]`` (or ``[*B, T]``) for the ``[*B, T]``
            observations, e.g. ``VTable(S, batch_shape=[n_runs])``.
        gamma: discount γ in [0, 1].
        first_visit: count only the first visit of a state per episode (else every visit).
        sample_average: step size ``1/N(s)`` (see above).
        step_size: per-run step size folded into the loss (see above); not with ``sample_average``.
        n_states: number of states, for the counts; default ``value_network.n_states``.
        batch_shape: run dims of the counts; default ``value_network.batch_shape``.
        count_truncated: an episode ended by a time limit counts as complete (its return is the sum of the
            rewards up to the limit).

    Keys (``set_keys``): ``observation`` (visits, first-visit test), ``value`` (``"state_value"``, written by
    the network), ``reward``, ``done``, ``terminated``, ``truncated`` (read under ``"next"``), ``value_target``
    (written: ``G`` ``[*B, T, 1]``, NaN where not used).

    Returns (forward): ``TensorDict(loss_mc=..., num_returns=...)``, ``num_returns`` the number of returns
    trained on.
    """

    @dataclass
    class _AcceptedKeys:
        """Keys of :class:`MCPredictionLoss` (TorchRL's names; rewards and flags are read under ``"next"``)."""

        observation: NestedKey = "observation"
        value: NestedKey = "state_value"
        reward: NestedKey = "reward"
        done: NestedKey = "done"
        terminated: NestedKey = "terminated"
        truncated: NestedKey = "truncated"
        value_target: NestedKey = "value_target"

    default_keys = _AcceptedKeys
    out_keys = ["loss_mc", "num_returns"]

    def __init__(
        self,
        value_network,
        *,
        gamma: float = 1.0,
        first_visit: bool = True,
        sample_average: bool = False,
        step_size: float | torch.Tensor | None = None,
        n_states: int | None = None,
        batch_shape: Sequence[int] | None = None,
        count_truncated: bool = False,
    ):
        if sample_average and step_size is not None:
            raise ValueError("sample_average=True sets the step size to 1/N(s); do not pass step_size as well")
        super().__init__(value_network, gamma, step_size)
        self.first_visit = bool(first_visit)
        self.sample_average = bool(sample_average)
        self.count_truncated = bool(count_truncated)
        if self.sample_average:
            n_states = n_states if n_states is not None else getattr(value_network, "n_states", None)
            batch_shape = batch_shape if batch_shape is not None else getattr(value_network, "batch_shape", None)
            if n_states is None or batch_shape is None:
                raise ValueError(
                    "sample_average=True keeps one count per run and state: pass n_states and batch_shape "
                    "(they default to value_network.n_states and value_network.batch_shape, which this network lacks)"
                )
            self.n_states = int(n_states)
            self.register_buffer("visit_counts", torch.zeros(*batch_shape, self.n_states, dtype=torch.long))
        else:
            self.n_states = n_states

    @property
    def in_keys(self):
        keys = self.tensor_keys
        return list(dict.fromkeys([
            keys.observation, *self.value_network.in_keys,
            ("next", keys.reward), ("next", keys.done), ("next", keys.terminated), ("next", keys.truncated),
        ]))

    def reset_counts(self) -> None:
        """Forget the visit counts ``N`` (a fresh experiment). Does not touch the value network."""
        if self.sample_average:
            self.visit_counts.zero_()

    def reset(self) -> None:
        self.reset_counts()

    def used_steps(self, tensordict: TensorDictBase) -> torch.Tensor:
        """Bool ``[*B, T]``: the steps whose returns this loss trains on (complete episodes, first visits)."""
        keys = self.tensor_keys
        nxt = tensordict.get("next")
        terminated = self._per_step(nxt, keys.terminated, flags=True)
        done = self._per_step(nxt, keys.done, flags=True) | terminated
        truncated = nxt.get(keys.truncated, None)
        truncated = (done & ~terminated) if truncated is None else _per_step(truncated, nxt.batch_size, keys.truncated).bool()
        ends_well = terminated | (truncated & done) if self.count_truncated else terminated
        valid = self._valid(tensordict)
        used = valid & _ends_in(done, ends_well)
        if self.first_visit:  # masked-out steps are no visits: they do not hide later ones
            states = _state_ids(tensordict.get(keys.observation), tensordict.batch_dims)
            used = used & first_visit_mask(states, done=done, mask=valid)
        return used

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        keys = self.tensor_keys
        nxt = tensordict.get("next")
        values = self._state_values(tensordict)
        rewards = self._per_step(nxt, keys.reward)
        rewards = rewards.to(torch.promote_types(rewards.dtype, values.dtype))  # returns in the wider dtype
        done = self._per_step(nxt, keys.done, flags=True) | self._per_step(nxt, keys.terminated, flags=True)
        returns = discounted_returns(rewards, done, self.gamma)  # stops at every episode end, no bootstrap
        used = self.used_steps(tensordict)

        if self.sample_average:
            weights = self._count_and_weigh(tensordict.get(keys.observation), used, values.dtype)
        else:
            weights = self._step_weights(tensordict.batch_size)
        squared = 0.5 * weights * (returns - values) ** 2
        loss = torch.where(used, squared, torch.zeros((), dtype=squared.dtype, device=squared.device)).sum()
        tensordict.set(keys.value_target, torch.where(used, returns, float("nan")).unsqueeze(-1))
        return TensorDict(loss_mc=loss, num_returns=used.sum())

    def _count_and_weigh(self, observation: torch.Tensor, used: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
        """Add the used visits to ``N`` and return ``1 / N_after(s_t)`` per step (0 where unused)."""
        counts = self.visit_counts
        run_shape, n_states = counts.shape[:-1], counts.shape[-1]
        if observation.shape != used.shape or observation.is_floating_point() or observation.dtype == torch.bool:
            raise ValueError(
                f"sample_average=True counts visits per state: {self.tensor_keys.observation!r} must hold integer "
                f"state indices of shape {tuple(used.shape)}, got dtype {observation.dtype} shape {tuple(observation.shape)}"
            )
        if used.shape[:-1] != run_shape:
            raise ValueError(
                f"the trajectory's run dims {tuple(used.shape[:-1])} differ from the counts' batch shape "
                f"{tuple(run_shape)} (the value network's batch_shape)"
            )
        observation = observation.long()
        if observation.numel() and (observation.min() < 0 or observation.max() >= n_states):
            raise IndexError(f"{self.tensor_keys.observation!r} holds states outside [0, {n_states - 1}]")
        flat_obs = observation.reshape(-1, observation.shape[-1])
        flat_counts = counts.view(-1, n_states)
        # N_after = N_before + (visits in this batch); weight 1/N_after (the derivation is in the class doc).
        weights, counts_after = sample_average_weights(flat_obs, used.reshape(flat_obs.shape), flat_counts, dtype)
        flat_counts.copy_(counts_after)
        return weights.reshape(used.shape)


# ---------------------------------------------------------------------------------------------------
# TD prediction
# ---------------------------------------------------------------------------------------------------


class TDPredictionLoss(_PredictionLoss):
    """TD prediction: TD(0), n-step TD and the offline λ-return, as ``Σ ½ (target − V(S_t))²``.

    The target of ``V(S_t)`` (Sutton & Barto, 2nd ed.; lecture note 004 "TD policy evaluation", "n-step
    TD", "TD(λ)"; note 001 "TD learning"):

    * default (``n=1``): ``R_{t+1} + γ V(S_{t+1})``, :func:`~components.functional.td_targets` (§6.1, eq. 6.2);
    * ``n=n``: ``G_{t:t+n}``, :func:`~components.functional.n_step_returns` (§7.1, eqs. 7.1-7.2);
    * ``lmbda=λ``: ``G^λ_t``, :func:`~components.functional.lambda_returns` (§12.1, eqs. 12.3-12.4).

    The values in the targets are computed with the current parameters, detached (semi-gradient, §9.3):
    only ``V(S_t)`` is differentiated, so one ``SGD(lr=α)`` step is ``V(S_t) ← V(S_t) + α (target − V(S_t))``
    at every used step ``t`` of every run, all from the parameters before the step. Termination zeroes
    the bootstrap, truncation and the trajectory's end do not.

    * **Online TD(0)**: pass one transition at a time (``T = 1``).
    * **Offline n-step TD / λ-return algorithm** (§7.1 and §12.1 "offline λ-return algorithm"): pass a
      complete episode and step once at its end; every update then uses the values of the episode's start.
    * **Online n-step TD** (§7.1, the book's algorithm and Figure 7.2): build the n-step transitions of a
      trajectory once with :func:`n_step_transitions` and feed them one time step at a time to the
      default (``n=1``) loss, in order. The loss reads TorchRL's ``steps_to_next_obs`` and discounts the
      bootstrap by ``γ^steps``; since the target of ``S_τ`` is formed with the values current at that
      update, this is exactly the book's online algorithm.
    * **The offline λ-return algorithm as the book writes it** (§12.1, eq. 12.4: ``w_{t+1} = w_t +
      α [G^λ_t − v̂(S_t, w_t)] ∇v̂(S_t, w_t)`` for ``t = 0, ..., T−1`` at the episode's end): compute the
      targets once with :meth:`targets` of a ``lmbda`` loss (they go to ``value_target``), then step a
      ``precomputed_targets=True`` loss on ``t = 0, 1, ...`` in turn. One step on the whole episode
      instead sums the updates, all from the values before it: the form whose sum accumulating TD(λ)
      reproduces (§12.2), but a state visited ``k`` times then moves by ``k α`` at once, which diverges on
      long episodes for large α.

    Args:
        value_network: writes ``state_value`` for ``observation`` and, under ``"next"``, for
            ``("next", "observation")``.
        gamma: discount γ in [0, 1].
        n: number of rewards before bootstrapping (an integer >= 1).
        lmbda: λ in [0, 1] for λ-return targets, a number or a tensor broadcastable to the run dims
            (one λ per run, for sweeps). Not together with ``n > 1``.
        step_size: optional per-run step size folded into the loss (use ``SGD(lr=1)``), a number or a
            tensor broadcastable to the run dims.
        precomputed_targets: read the targets from the input's ``value_target`` (``[*B, T, 1]`` or
            ``[*B, T]``, written by :meth:`targets` or by a TorchRL value estimator) instead of computing them;
            then only the value network's inputs and ``value_target`` are read.

    Keys (``set_keys``): ``value`` (``"state_value"``), ``reward``, ``done``, ``terminated`` (read under
    ``"next"``), ``steps_to_next_obs`` (optional, root), ``value_target`` (written, ``[*B, T, 1]``; read
    with ``precomputed_targets``).

    Returns (forward): ``TensorDict(loss_td=...)``.
    """

    @dataclass
    class _AcceptedKeys:
        """Keys of :class:`TDPredictionLoss` (TorchRL's names; rewards and flags are read under ``"next"``)."""

        value: NestedKey = "state_value"
        reward: NestedKey = "reward"
        done: NestedKey = "done"
        terminated: NestedKey = "terminated"
        steps_to_next_obs: NestedKey = "steps_to_next_obs"
        value_target: NestedKey = "value_target"

    default_keys = _AcceptedKeys
    out_keys = ["loss_td"]

    def __init__(
        self,
        value_network,
        *,
        gamma: float = 1.0,
        n: int = 1,
        lmbda: float | torch.Tensor | None = None,
        step_size: float | torch.Tensor | None = None,
        precomputed_targets: bool = False,
    ):
        super().__init__(value_network, gamma, step_size)
        self.precomputed_targets = bool(precomputed_targets)
        n = check_count(n, "n")
        if lmbda is not None and n != 1:
            raise ValueError(f"choose n-step targets (n={n}) or λ-returns (lmbda), not both")
        if self.precomputed_targets and (lmbda is not None or n != 1):
            raise ValueError("precomputed_targets=True reads the targets from value_target: n and lmbda do not apply")
        self.n = n
        if lmbda is None or not isinstance(lmbda, torch.Tensor):
            self.lmbda = None if lmbda is None else check_unit_interval(lmbda, "lmbda")
        else:
            check_tensor_in_range(lmbda, "lmbda", 0.0, 1.0)
            self.register_buffer("lmbda", lmbda.to(torch.get_default_dtype()))

    @property
    def in_keys(self):
        keys = self.tensor_keys
        value_keys = list(self.value_network.in_keys)
        if self.precomputed_targets:
            return list(dict.fromkeys([*value_keys, keys.value_target]))
        return list(dict.fromkeys([
            *value_keys, *[("next", *_as_tuple(key)) for key in value_keys],
            ("next", keys.reward), ("next", keys.done), ("next", keys.terminated),
        ]))

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        if self.precomputed_targets:
            targets = self._per_step(tensordict, self.tensor_keys.value_target).detach()
        else:
            targets = self.targets(tensordict)
        values = self._state_values(tensordict)
        squared = 0.5 * self._step_weights(tensordict.batch_size) * (targets.to(values.dtype) - values) ** 2
        valid = self._valid(tensordict)
        loss = torch.where(valid, squared, torch.zeros((), dtype=squared.dtype, device=squared.device)).sum()
        return TensorDict(loss_td=loss)

    def targets(self, tensordict: TensorDictBase) -> torch.Tensor:
        """The detached targets ``[*B, T]`` (also written to ``value_target`` ``[*B, T, 1]``)."""
        keys = self.tensor_keys
        nxt = tensordict.get("next")
        rewards = self._per_step(nxt, keys.reward)
        terminated = self._per_step(nxt, keys.terminated, flags=True)
        with torch.no_grad():
            next_values = self._state_values(nxt)
        steps = tensordict.get(keys.steps_to_next_obs, None)
        if steps is not None:
            # n-step transitions (n_step_transitions, TorchRL's MultiStep): the bootstrap is γ^steps V(s').
            if self.n != 1 or self.lmbda is not None:
                raise ValueError(
                    f"the tensordict holds {keys.steps_to_next_obs!r} (n-step transitions): use the one-step "
                    "loss (n=1, no lmbda) on it, the rewards are already summed"
                )
            discount = self.gamma ** _per_step(steps, tensordict.batch_size, keys.steps_to_next_obs).to(next_values.dtype)
            targets = td_targets(rewards, discount * next_values, terminated, 1.0)
        elif self.lmbda is not None:
            done = self._per_step(nxt, keys.done, flags=True)
            targets = lambda_returns(rewards, next_values, terminated, done, self.gamma, self._lambda(rewards))
        elif self.n > 1:
            done = self._per_step(nxt, keys.done, flags=True)
            targets = n_step_returns(rewards, next_values, terminated, done, self.gamma, self.n)
        else:
            targets = td_targets(rewards, next_values, terminated, self.gamma)
        targets = targets.detach()
        tensordict.set(keys.value_target, targets.unsqueeze(-1))
        return targets

    def _lambda(self, rewards: torch.Tensor):
        if not isinstance(self.lmbda, torch.Tensor):
            return self.lmbda
        lmbda = self.lmbda
        run_shape = rewards.shape[:-1]
        try:
            if torch.broadcast_shapes(lmbda.shape, run_shape) != run_shape:
                raise RuntimeError
        except RuntimeError:
            raise ValueError(f"lmbda of shape {tuple(lmbda.shape)} must broadcast to the run dims {tuple(run_shape)}") from None
        return lmbda.reshape(lmbda.shape + (1,)).to(rewards.dtype).expand(rewards.shape)


# ---------------------------------------------------------------------------------------------------
# Trajectory helpers
# ---------------------------------------------------------------------------------------------------


def n_step_transitions(trajectory: TensorDictBase, n, gamma: float) -> TensorDictBase:
    """The n-step transitions ``S_τ → S_{τ+m}`` of a trajectory ``[*B, T]``, for online n-step TD.

    Position τ of the result holds the transition from ``S_τ`` over ``m`` steps, ``m = min(n, steps to
    the end of τ's episode, steps to the trajectory's end)``:

    * ``("next", "reward")``: ``R_{τ+1} + γ R_{τ+2} + ... + γ^{m-1} R_{τ+m}``,
    * every other ``"next"`` entry (``observation``, ``done``, ``terminated``, ``truncated``, ...): that of
      step ``τ + m − 1``, so ``terminated`` says whether ``S_{τ+m}`` is terminal,
    * ``steps_to_next_obs``: ``m`` (TorchRL's key, read by :class:`TDPredictionLoss` to discount the
      bootstrap by ``γ^m``).

    So ``reward + γ^m (1 − terminated) V(S_{τ+m})`` is the n-step return ``G_{τ:τ+n}`` of Sutton & Barto
    §7.1 (eq. 7.1), cut at the episode's end like :func:`~components.functional.n_step_returns`. The
    reward sums are differences of Monte-Carlo returns (``G_τ − γ^m G_{τ+m}`` inside an episode): one
    pass of :func:`~components.functional.discounted_returns`, whatever ``n``. Other root entries are kept.

    Args:
        trajectory: TorchRL trajectory ``[*B, T]``, time last.
        n: an integer >= 1, or a sequence of them: the result then has a leading dim, one slice per ``n``
            (``[len(n), *B, T]``), which lets a sweep over ``n`` run as one batch.
        gamma: discount γ in [0, 1].
    """
    several = not isinstance(n, int)
    ns = list(n) if several else [n]
    ns = [check_count(value, "n") for value in ns]
    gamma = check_discount(gamma)
    batch_shape = trajectory.batch_size
    if len(batch_shape) == 0:
        raise ValueError("the trajectory must have a time dim (batch_size [*B, T])")
    nxt = trajectory.get("next")
    reward = nxt.get("reward")
    rewards = _per_step(reward, batch_shape, "reward").to(torch.float64)
    done = _per_step(nxt.get("done"), batch_shape, "done").bool() | _per_step(nxt.get("terminated"), batch_shape, "terminated").bool()
    n_time = batch_shape[-1]
    time = torch.arange(n_time, device=rewards.device)
    # The last step of τ's episode inside the trajectory: the next done at or after τ (or T - 1).
    stops = done.clone()
    stops[..., -1] = True
    episode_last = torch.where(stops, time, n_time).flip(-1).cummin(-1).values.flip(-1)
    returns = discounted_returns(rewards, stops, gamma)
    returns_after = torch.cat([returns[..., 1:], torch.zeros_like(returns[..., :1])], -1)  # G_{τ+1}

    results = []
    for value in ns:
        last = torch.minimum(time + value - 1, episode_last)  # τ + m − 1
        steps = last - time + 1
        # Σ_{k<m} γ^k R_{τ+k+1} = G_τ − γ^m G_{τ+m} when the window ends inside the episode, else G_τ.
        inside = last < episode_last
        window_sum = torch.where(inside, returns - gamma ** steps.to(rewards.dtype) * returns_after.gather(-1, last), returns)
        out = trajectory.clone(False)
        moved = nxt.exclude("reward").apply(lambda x: x.gather(len(batch_shape) - 1, _expand_index(last, x)))
        out.get("next").update(moved)
        out.set(("next", "reward"), window_sum.to(reward.dtype).reshape(reward.shape))
        out.set("steps_to_next_obs", steps)
        results.append(out)
    return torch.stack(results) if several else results[0]


# ---------------------------------------------------------------------------------------------------
# Internals
# ---------------------------------------------------------------------------------------------------


def _per_step(value: torch.Tensor, batch_shape: torch.Size, key) -> torch.Tensor:
    """``value`` as ``[*B, T]``: TorchRL's trailing dim of 1 (rewards, flags, state values) is dropped."""
    if value.shape == batch_shape:
        return value
    if value.shape == batch_shape + (1,):
        return value.squeeze(-1)
    raise ValueError(f"{key!r} must have shape {tuple(batch_shape)} or {tuple(batch_shape) + (1,)}, got {tuple(value.shape)}")


def _state_ids(observation: torch.Tensor, batch_dims: int) -> torch.Tensor:
    """Integer ids ``[*B, T]`` of the observations: the states themselves, or for feature observations
    ``[*B, T, *F]`` one id per distinct feature vector (exact equality), so that first visits of states
    seen through features are found like those of table states."""
    if observation.ndim == batch_dims and not observation.is_floating_point() and observation.dtype != torch.bool:
        return observation
    batch_shape = observation.shape[:batch_dims]
    rows = observation.reshape(batch_shape.numel(), -1)
    _, ids = torch.unique(rows, dim=0, return_inverse=True)
    return ids.reshape(batch_shape)


def _ends_in(done: torch.Tensor, good_end: torch.Tensor) -> torch.Tensor:
    """True where the step's episode ends inside the trajectory at a step where ``good_end`` holds."""
    n_time = done.shape[-1]
    time = torch.arange(n_time, device=done.device)
    next_end = torch.where(done, time, n_time).flip(-1).cummin(-1).values.flip(-1)  # n_time: no end
    ended = next_end < n_time
    return ended & good_end.gather(-1, next_end.clamp_max(n_time - 1))


def _expand_index(index: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    extra = x.ndim - index.ndim
    return index.reshape(index.shape + (1,) * extra).expand(index.shape + x.shape[index.ndim:])


def _as_tuple(key) -> tuple:
    return key if isinstance(key, tuple) else (key,)

