"""REINFORCE: the Monte-Carlo policy gradient, with or without a learned state-value baseline.

Sutton & Barto, 2nd ed., §13.3 (box "REINFORCE: Monte-Carlo Policy-Gradient Control (episodic)") and §13.4
(box "REINFORCE with Baseline (episodic)", p. 330); lecture note 004, "REINFORCE", "reward-to-go",
"baselines". For every step ``t`` of an episode the box updates

    ``δ ← G_t − v̂(S_t, w)``
    ``w ← w + α^w δ ∇v̂(S_t, w)``
    ``θ ← θ + α^θ γ^t δ ∇ ln π(A_t|S_t, θ)``

with ``G_t`` the reward-to-go (:func:`~components.functional.discounted_returns`) and, without a baseline,
``v̂ = 0``. :class:`PolicyGradientLoss` is the loss whose gradient is that update, summed over the steps:

    ``loss_actor = − Σ_t w_t γ^t (G_t − b(S_t)) ln π(A_t|S_t, θ)``   (``G_t − b`` held fixed)
    ``loss_value = Σ_t w_t ½ (G_t − v̂(S_t, w))²``                    (only with a critic)

``w_t`` is 1 at the valid steps and 0 at padding (the mask), ``b = v̂`` detached (or 0). So one
``torch.optim.SGD`` step with ``lr=α^θ`` on the actor's parameters and ``lr=α^w`` on the critic's, after
``(loss_actor + loss_value).backward()``, is the box's update of a whole episode (all its steps' terms
computed from the parameters before the episode, as the book's θ changes only by ``O(α²)`` within one).
The critic's term has no ``γ^t``: the book's box puts ``γ^t`` on the actor's update only.

``discount_steps=False`` drops the ``γ^t`` factor (what most implementations do, TorchRL's included: the
estimator is then biased for the discounted objective, see Thomas 2014 "Bias in natural actor-critic
algorithms", but weighs late steps as much as early ones); ``γ = 1`` makes the two the same.

**Independent runs.** Runs are leading batch dimensions: ``[n_runs, T]`` trajectories of a
``QTable(S, A, batch_shape=[n_runs])`` policy. ``reduction="sum"`` (the default) sums over runs and steps,
so each run's gradient is exactly its own REINFORCE update whatever the other runs did; ``"mean"``
divides by the number of valid steps (mini-batches of a network shared by all episodes).

**The log-probabilities** are recomputed from the actor on the stored observations and actions,
``actor.get_dist(td).log_prob(action)``, so they carry the gradient of the current θ; a stored
``action_log_prob`` (the behaviour's, written when acting) is only checked.

**The advantage** ``G_t − b(S_t)`` is computed by :meth:`PolicyGradientLoss.targets` (the Monte-Carlo
return) and :func:`baseline_advantages`; the one-step actor-critic (§13.5,
:class:`~components.objectives.ActorCriticLoss`) replaces only the target by ``R_{t+1} + γ v̂(S_{t+1}, w)``
and multiplies by the running ``I = γ^t`` the same way (:meth:`PolicyGradientLoss.step_terms`).

What is TorchRL's and what is not: the loss is a TorchRL :class:`~torchrl.objectives.LossModule` with its
keys (``action``, ``action_log_prob``, ``state_value``, ``advantage``, ``value_target``, ``("next",
"reward")``, ``("next", "done")``, the validity mask ``("collector", "mask")``) and outputs (``loss_actor``,
``loss_value``), and it scores actions with the actor's ``get_dist`` as TorchRL's ``ReinforceLoss`` does.
That loss is not used because it needs a critic and a value estimator (no baseline-free REINFORCE), has no
``γ^t`` factor, averages (the batched tabular runs need a sum) and fits its critic with a smooth-L1 loss by
default. With a critic, ``discount_steps=False`` and ``reduction="mean"`` the actor losses are equal on
complete episodes with TorchRL's TD(1) (Monte-Carlo) estimator (``tests/test_reinforce.py``); on an episode
truncated by a time limit they differ: TD(1) bootstraps from ``v̂`` of the last state, this loss cuts the
return there (the reward-to-go of the rewards seen).
"""

from __future__ import annotations

import dataclasses

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.objectives import LossModule

from components.checks import check_choice, check_discount
from components.functional import discounted_returns
from components.objectives._inputs import per_step_entry

__all__ = ["PolicyGradientLoss", "baseline_advantages", "episode_step_index", "REDUCTIONS"]

REDUCTIONS = ("sum", "mean")
"""The values of ``reduction=``: the sum over runs and steps (each run's own update) or the mean over valid steps."""


def baseline_advantages(targets: torch.Tensor, baseline: torch.Tensor | None) -> torch.Tensor:
    """``δ_t = target_t − b(S_t)`` (detached): the weight of ``∇ ln π(A_t|S_t)`` in the policy gradient.

    ``targets`` is ``G_t`` for REINFORCE (§13.3-13.4); ``baseline`` ``v̂(S_t, w)`` or None for ``b = 0``.
    """
    if baseline is None:
        return targets.detach()
    return (targets - baseline).detach()


def episode_step_index(done: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
    """``t`` of every step in its own episode, ``[*B, T]`` int64: 0 at the trajectory's first step, after a
    ``done`` and at the first valid step after invalid ones (``mask``), then counting up.

    This is the exponent of the box's ``γ^t`` when a trajectory holds several episodes one after another.
    """
    done = done.bool()
    index = torch.arange(done.shape[-1], device=done.device).expand(done.shape)
    start = torch.zeros_like(done)
    start[..., 0] = True
    start[..., 1:] = done[..., :-1]
    if mask is not None:
        start[..., 1:] |= mask[..., 1:] & ~mask[..., :-1]
    last_start = torch.where(start, index, torch.zeros_like(index)).cummax(-1).values
    return index - last_start


class PolicyGradientLoss(LossModule):
    """REINFORCE (§13.3) or REINFORCE with a state-value baseline (§13.4): ``loss_actor`` (+ ``loss_value``).

    Input: a TensorDict ``[*B, T]`` with time last holding whole episodes (one or several per row; the last
    step of each ``done``, or cut by the trajectory's end or the mask): the actor's in-keys (e.g.
    ``observation``), ``action``, ``("next", "reward")``, ``("next", "done")`` (a trailing dim of 1 is
    dropped), optionally the mask ``("collector", "mask")`` of the valid steps (what
    :func:`~components.data.collect_episodes` and TorchRL's ``SliceSampler`` write) and the stored
    ``action_log_prob``.

    Args:
        actor: a TorchRL probabilistic actor (``ProbabilisticActor``): ``actor.get_dist(td)`` gives
            ``π(·|S_t, θ)`` for every step.
        critic: None (no baseline, ``b = 0``), or a TensorDict module writing ``state_value`` ``v̂(S_t, w)``
            (e.g. a :class:`~components.modules.VTable`): then the baseline ``b = v̂`` (detached in the actor's
            term) and ``loss_value`` trains it towards ``G_t``.
        gamma: discount γ in [0, 1] of the returns (and of ``γ^t``).
        discount_steps: multiply step ``t``'s actor term by ``γ^t``, ``t`` counted from its episode's start
            (the book's box); False leaves it out.
        reduction: ``"sum"`` or ``"mean"`` (:data:`REDUCTIONS`).

    Output: a TensorDict with ``loss_actor`` and, with a critic, ``loss_value`` (scalars: backpropagate
    their sum). Written into the input: ``value_target`` (``G_t``) and ``advantage`` (``G_t − b(S_t)``),
    ``[*B, T]``, detached, 0 outside the mask.

    Raises:
        ValueError: (at construction) an unknown reduction, γ outside [0, 1], an actor without ``get_dist``;
            (when called) no valid step in some run (an empty episode), a non-finite reward or value, a
            taken action of probability 0 under the stored or the recomputed policy (log-prob −inf), a
            log-probability of another shape than ``[*B, T]``; each names the key.
        KeyError: a key the loss needs is missing.
    """

    @dataclasses.dataclass
    class _AcceptedKeys:
        """Keys the loss reads and writes (all settable with :meth:`set_keys`).

        Attributes:
            action: the action taken, scored by the actor's distribution.
            action_log_prob: the stored ``log π(A_t|S_t)`` of the acting policy (optional; only checked).
            value: where the critic writes ``v̂(S_t, w)``.
            reward, done: read under ``"next"``, as TorchRL writes them.
            mask: the valid steps (optional; default all), TorchRL's ``("collector", "mask")``.
            advantage, value_target: where ``G_t − b(S_t)`` and ``G_t`` are written.
        """

        action: NestedKey = "action"
        action_log_prob: NestedKey = "action_log_prob"
        value: NestedKey = "state_value"
        reward: NestedKey = "reward"
        done: NestedKey = "done"
        mask: NestedKey = ("collector", "mask")
        advantage: NestedKey = "advantage"
        value_target: NestedKey = "value_target"

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys

    def __init__(self, actor, critic=None, *, gamma: float = 1.0, discount_steps: bool = True,
                 reduction: str = "sum"):
        super().__init__()
        if not hasattr(actor, "get_dist"):
            raise ValueError(f"actor must be a TorchRL probabilistic actor with get_dist (e.g. ProbabilisticActor), "
                             f"got {type(actor).__name__}")
        if critic is not None and not hasattr(critic, "in_keys"):
            raise ValueError(f"critic must be a TensorDict module with in_keys writing 'state_value' (e.g. a VTable), "
                             f"or None for no baseline, got {type(critic).__name__}")
        self.actor_network = actor
        self.critic_network = critic
        self.gamma = check_discount(gamma)
        self.discount_steps = bool(discount_steps)
        self.reduction = check_choice(reduction, "reduction", REDUCTIONS)

    @property
    def out_keys(self) -> list[str]:
        return ["loss_actor"] + (["loss_value"] if self.critic_network is not None else [])

    # TorchRL calls this from set_keys(); there is no value estimator to forward keys to.
    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    # ------------------------------------------------------------------ inputs
    def _per_step(self, tensordict: TensorDictBase, key: NestedKey) -> torch.Tensor:
        return per_step_entry(tensordict, key, type(self).__name__)

    def valid_steps(self, tensordict: TensorDictBase) -> torch.Tensor:
        """The mask ``[*B, T]`` (all True without one). Raises ValueError if a run has no valid step."""
        key = self.tensor_keys.mask
        if tensordict.get(key, None) is None:
            return torch.ones(tensordict.batch_size, dtype=torch.bool, device=tensordict.device)
        mask = self._per_step(tensordict, key).bool()
        empty = ~mask.any(-1)
        if empty.any():
            runs = empty.nonzero().tolist()
            raise ValueError(f"{type(self).__name__}: an empty episode: the mask {key!r} has no valid step in run(s) "
                             f"{runs[:5]}{' ...' if len(runs) > 5 else ''}; every run needs at least one step")
        return mask

    def _check_finite(self, values: torch.Tensor, mask: torch.Tensor, key: NestedKey) -> None:
        bad = mask & ~torch.isfinite(values)
        if bad.any():
            where = bad.nonzero()[0].tolist()
            raise ValueError(f"{type(self).__name__}: non-finite {key!r} at valid step {where} "
                             f"({int(bad.sum())} of {int(mask.sum())} valid steps): {values[tuple(where)].item()}")

    def targets(self, tensordict: TensorDictBase, mask: torch.Tensor) -> torch.Tensor:
        """``G_t`` ``[*B, T]``, the reward-to-go of each step's episode (no gradient), 0 outside the mask.

        An episode ends at a ``done``, at the last valid step before padding and at the trajectory's end.
        """
        rewards = self.rewards(tensordict, mask)
        done = self._per_step(tensordict, ("next", self.tensor_keys.done)).bool()
        ends = done.clone()
        ends[..., :-1] |= mask[..., :-1] & ~mask[..., 1:]  # the last valid step before padding ends its episode
        returns = discounted_returns(rewards, ends, self.gamma)
        return torch.where(mask, returns, torch.zeros_like(returns))

    def rewards(self, tensordict: TensorDictBase, mask: torch.Tensor) -> torch.Tensor:
        """``R_{t+1}`` ``[*B, T]`` (floating, no gradient), checked finite at the valid steps, 0 outside the mask."""
        key = ("next", self.tensor_keys.reward)
        rewards = self._per_step(tensordict, key)
        rewards = rewards if rewards.is_floating_point() else rewards.to(torch.get_default_dtype())
        self._check_finite(rewards, mask, key)
        return torch.where(mask, rewards.detach(), torch.zeros_like(rewards))

    def state_values(self, tensordict: TensorDictBase, mask: torch.Tensor) -> torch.Tensor:
        """``v̂(S_t, w)`` ``[*B, T]`` of the critic (with its gradient)."""
        critic = self.critic_network
        inputs = tensordict.select(*critic.in_keys, strict=False)
        missing = [key for key in critic.in_keys if inputs.get(key, None) is None]
        if missing:
            raise KeyError(f"{type(self).__name__}: the critic reads {missing}, which the input lacks")
        values = critic(inputs).get(self.tensor_keys.value, None)
        if values is None:
            raise KeyError(f"{type(self).__name__}: the critic did not write {self.tensor_keys.value!r} "
                           f"(set_keys(value=...) names the key it writes)")
        if values.shape != tensordict.batch_size:
            if values.numel() != tensordict.batch_size.numel():
                raise ValueError(f"{type(self).__name__}: the critic's {self.tensor_keys.value!r} has shape "
                                 f"{list(values.shape)}, expected {list(tensordict.batch_size)} (or with a trailing 1)")
            values = values.reshape(tensordict.batch_size)
        self._check_finite(values.detach(), mask, self.tensor_keys.value)
        return values

    def log_probabilities(self, tensordict: TensorDictBase, mask: torch.Tensor) -> torch.Tensor:
        """``ln π(A_t|S_t, θ)`` ``[*B, T]`` recomputed from the actor (with its gradient)."""
        keys = self.tensor_keys
        action = tensordict.get(keys.action, None)
        if action is None:
            raise KeyError(f"{type(self).__name__} needs {keys.action!r} in the input")
        stored = tensordict.get(keys.action_log_prob, None)
        if stored is not None and stored.numel() == mask.numel():
            impossible = mask & (stored.detach().reshape(mask.shape) == float("-inf"))
            if impossible.any():
                raise ValueError(f"{type(self).__name__}: the stored {keys.action_log_prob!r} is −inf (probability 0) "
                                 f"for the {keys.action!r} taken at step {impossible.nonzero()[0].tolist()}: the "
                                 f"acting policy could not have taken it")
        inputs = tensordict.select(*self.actor_network.in_keys, strict=False)
        log_prob = self.actor_network.get_dist(inputs).log_prob(action)
        if log_prob.shape != mask.shape:
            if log_prob.numel() != mask.numel():
                raise ValueError(f"{type(self).__name__}: the log-probability of {keys.action!r} has shape "
                                 f"{list(log_prob.shape)}, expected {list(mask.shape)} (one per step; for a "
                                 f"multi-dimensional action use a distribution over the whole action, e.g. "
                                 f"torch.distributions.Independent)")
            log_prob = log_prob.reshape(mask.shape)
        bad = mask & ~torch.isfinite(log_prob.detach())
        if bad.any():
            raise ValueError(f"{type(self).__name__}: the actor gives the {keys.action!r} taken at step "
                             f"{bad.nonzero()[0].tolist()} probability 0 (log-prob −inf) or a non-finite "
                             f"log-probability: ln π(A_t|S_t) and its gradient are undefined there")
        return log_prob

    def step_discounts(self, tensordict: TensorDictBase, mask: torch.Tensor) -> torch.Tensor | float:
        """``γ^t`` ``[*B, T]`` with ``t`` the step's index in its episode (1 with ``discount_steps=False``)."""
        if not self.discount_steps or self.gamma == 1.0:
            return 1.0
        done = self._per_step(tensordict, ("next", self.tensor_keys.done)).bool()
        exponent = episode_step_index(done, mask)
        return torch.full(mask.shape, self.gamma, dtype=torch.get_default_dtype(), device=mask.device).pow(exponent)

    def _reduce(self, per_step: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        per_step = torch.where(mask, per_step, torch.zeros_like(per_step))  # select: padding may hold inf/NaN
        if self.reduction == "sum":
            return per_step.sum()
        return per_step.sum() / mask.sum().clamp_min(1)

    # ------------------------------------------------------------------ loss
    def step_terms(self, tensordict: TensorDictBase) -> dict[str, torch.Tensor | float | None]:
        """The per-step pieces of the loss, ``[*B, T]``: ``mask``; ``target`` (``G_t``, detached, 0 outside
        the mask); ``value`` (``v̂(S_t, w)`` with its gradient, None without a critic); ``advantage``
        (``target − b(S_t)``, detached); ``log_prob`` (``ln π(A_t|S_t, θ)`` with its gradient);
        ``step_discount`` (``γ^t``, or the number 1.0). :meth:`forward` reduces them; an updater (e.g.
        eligibility traces) can use them per step."""
        if tensordict.batch_dims < 1:
            raise ValueError(f"{type(self).__name__} needs trajectories [*B, T] with time last, got batch_size "
                             f"{list(tensordict.batch_size)}")
        mask = self.valid_steps(tensordict)
        targets = self.targets(tensordict, mask)
        values = self.state_values(tensordict, mask) if self.critic_network is not None else None
        if values is not None:
            targets = targets.to(values.dtype)
        advantage = baseline_advantages(targets, values)
        log_prob = self.log_probabilities(tensordict, mask)
        return {"mask": mask, "target": targets, "value": values, "advantage": advantage, "log_prob": log_prob,
                "step_discount": self.step_discounts(tensordict, mask)}

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        keys = self.tensor_keys
        terms = self.step_terms(tensordict)
        mask, targets, values, advantage, log_prob = (terms[k] for k in ("mask", "target", "value", "advantage",
                                                                          "log_prob"))
        weight = (advantage * terms["step_discount"]).to(log_prob.dtype)
        out = {"loss_actor": self._reduce(-weight * log_prob, mask)}
        if values is not None:
            out["loss_value"] = self._reduce(0.5 * (targets - values).pow(2), mask)
        zero = torch.zeros_like(advantage)
        tensordict.set(keys.value_target, torch.where(mask, targets, zero).detach())
        tensordict.set(keys.advantage, torch.where(mask, advantage, zero))
        return TensorDict(out, batch_size=[])
