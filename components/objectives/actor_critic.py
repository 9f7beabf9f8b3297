"""One-step actor-critic, as a loss and with eligibility traces as an updater.

Sutton & Barto, 2nd ed., §13.5 (box "One-step Actor–Critic (episodic)") and §13.6 (box "Actor–Critic with
Eligibility Traces (episodic)"). Per step, with ``I = γ^t`` (``t`` counted from the episode's start)::

    δ ← R + γ v̂(S', w) − v̂(S, w)           (v̂(S', w) = 0 if S' is terminal)
    w ← w + α^w δ ∇v̂(S, w)
    θ ← θ + α^θ I δ ∇ ln π(A|S, θ)
    I ← γ I

:class:`ActorCriticLoss` is the loss whose SGD step is that update: REINFORCE with baseline
(:class:`~components.objectives.PolicyGradientLoss`) with the Monte-Carlo target ``G_t`` replaced by the
one-step target ``R_{t+1} + γ (1 − terminated) v̂(S_{t+1}, w)``, held fixed (semi-gradient):

    ``loss_value = Σ ½ (R + γ (1 − terminated) v̂(S') − v̂(S))²``   (the bootstrap detached)
    ``loss_actor = − Σ I δ ln π(A|S, θ)``                           (δ detached)

A time-limit truncation is not a termination: a truncated step bootstraps from ``v̂(S')``.

``lmbda=λ`` replaces the one-step target by the λ-return of whole episodes (§12.1, eq. 12.3: the forward view of
the traces of §13.6), ``G^λ_t = R_{t+1} + γ (1 − terminated) [(1 − λ) v̂(S_{t+1}) + λ G^λ_{t+1}]``, so the
advantage ``G^λ_t − v̂(S_t)`` is the generalized advantage estimate (GAE, Schulman et al. 2016); λ = 0 is the
one-step update, λ = 1 REINFORCE with a baseline. This is the actor-critic a network trained with Adam can use
(the backward-view traces are SGD steps).

:class:`ActorCriticTraces` is the box of §13.6: two :class:`~components.objectives.EligibilityTraceUpdater` s,
one over the critic's parameters (``z^w ← γλ^w z^w + ∇v̂(S, w)``, ``w ← w + α^w δ z^w``) and one over
the actor's (``z^θ ← γλ^θ z^θ + I ∇ ln π(A|S, θ)``, ``θ ← θ + α^θ δ z^θ``), fed with the per-run
estimates ``v̂(S)`` and ``I ln π(A|S)`` and the TD error ``δ`` that :class:`ActorCriticLoss` computes.
With ``λ^w = λ^θ = 0`` it is the one-step update.

**I = γ^t.** On trajectories ``[*B, T]`` that start at an episode's start, ``t`` is counted from the done
flags (:func:`~components.objectives.episode_step_index`). A batch of single transitions ``[n_runs]``
(what an online loop has, each run in its own episode at its own step) carries ``t`` in ``step_count``
(TorchRL's ``StepCounter`` key: the number of steps before this one in the episode), which is then used
whatever the batch shape.
"""

from __future__ import annotations

import dataclasses

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey

from components.checks import check_unit_interval
from components.functional import lambda_returns, td_targets
from components.objectives.policy_gradient import PolicyGradientLoss
from components.objectives.traces import EligibilityTraceUpdater

__all__ = ["ActorCriticLoss", "ActorCriticTraces"]


class ActorCriticLoss(PolicyGradientLoss):
    """One-step actor-critic (§13.5): ``loss_actor = −Σ I δ ln π(A|S, θ)`` and ``loss_value = Σ ½ δ²``
    with ``δ = R + γ (1 − terminated) v̂(S') − v̂(S)``, the bootstrap ``v̂(S')`` detached.

    One ``torch.optim.SGD`` step with ``lr=α^θ`` on the actor and ``lr=α^w`` on the critic after
    ``(loss_actor + loss_value).backward()`` is the box's update of every transition in the batch (for a
    batch of one transition per run, with ``reduction="sum"``, exactly each run's own step).

    TorchRL's ``A2CLoss`` with its ``TD0`` estimator has the same actor term up to the reduction and the
    ``γ^t`` factor (``discount_steps=False, reduction="mean"`` equal it, ``tests/test_actor_critic.py``); the kit
    has its own because A2CLoss has no ``γ^t`` (the book's ``I``), always averages (batched tabular runs
    need a sum) and fits its critic with a smooth-L1 loss by default, not the ``½ δ²`` whose SGD step is
    ``w ← w + α^w δ ∇v̂``.

    Input: a TensorDict of transitions, ``[n_runs]`` with ``step_count`` or ``[*B, T]`` trajectories with time
    last (starting at episode starts, or with ``step_count``): the actor's and the critic's in-keys (e.g.
    ``observation``) at the root and under ``"next"``, ``action``, ``("next", "reward")``, ``("next",
    "terminated")``, ``("next", "done")`` (for ``t`` on trajectories), optionally the mask ``("collector",
    "mask")`` of the valid steps and the stored ``action_log_prob`` (only checked). A trailing dim of 1 is
    dropped.

    Args:
        actor: a TorchRL probabilistic actor (``get_dist``), e.g. :func:`~components.modules.softmax_table_policy`.
        critic: a TensorDict module writing ``state_value`` ``v̂(S, w)``, e.g. a :class:`~components.modules.VTable`.
        gamma: discount γ in [0, 1] of the target and of ``I = γ^t``.
        discount_steps: multiply the actor's term by ``I = γ^t`` (the book's box); False leaves it out.
        reduction: ``"sum"`` (each run's own update) or ``"mean"`` over the valid steps.
        lmbda: None (the one-step target), or λ in [0, 1]: the λ-return of whole episodes as the target (the
            advantage is then GAE(λ)); needs trajectories ``[*B, T]``.

    Output: ``loss_actor`` and ``loss_value`` (scalars). Written into the input: ``value_target``
    (``R + γ (1 − terminated) v̂(S')``) and ``advantage`` (``δ``), detached, 0 outside the mask.

    Raises:
        ValueError: those of :class:`PolicyGradientLoss` (each names the key: a non-finite reward or value,
            a taken action of probability 0, shapes that do not fit the batch), no critic, a one-dim batch
            without ``step_count`` when ``I`` is needed (runs or time? give ``step_count`` or ``[1, T]``), a
            negative or non-integer ``step_count``.
        KeyError: a key the loss needs is missing (``("next", "terminated")``, the critic's in-keys under ``"next"``).
    """

    @dataclasses.dataclass
    class _AcceptedKeys(PolicyGradientLoss._AcceptedKeys):
        """The keys of :class:`PolicyGradientLoss`, and

        Attributes:
            terminated: read under ``"next"``: ``S'`` is terminal (no bootstrap). Truncation is not read.
            step_count: ``t``, the steps before this one in its episode (optional on trajectories).
        """

        terminated: NestedKey = "terminated"
        step_count: NestedKey = "step_count"

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys

    def __init__(self, actor, critic, *, gamma: float, discount_steps: bool = True, reduction: str = "sum",
                 lmbda: float | None = None):
        if critic is None:
            raise ValueError("ActorCriticLoss needs a critic writing 'state_value' (e.g. a VTable): the one-step "
                             "target R + γ v̂(S') bootstraps from it")
        super().__init__(actor, critic, gamma=gamma, discount_steps=discount_steps, reduction=reduction)
        self.lmbda = None if lmbda is None else check_unit_interval(lmbda, "lmbda")

    def targets(self, tensordict: TensorDictBase, mask: torch.Tensor) -> torch.Tensor:
        """``R_{t+1} + γ (1 − terminated) v̂(S_{t+1}, w)`` ``[*B, T]`` (with ``lmbda``: the λ-return ``G^λ_t``), no
        gradient, 0 outside the mask."""
        rewards = self.rewards(tensordict, mask)
        terminated = self._per_step(tensordict, ("next", self.tensor_keys.terminated)).bool()
        next_td = tensordict.get("next", None)
        if next_td is None:
            raise KeyError(f"{type(self).__name__} needs 'next' in the input (the critic reads S' there)")
        with torch.no_grad():
            next_values = self.state_values(next_td, mask & ~terminated)
        if self.lmbda is None:
            targets = td_targets(rewards.to(next_values.dtype), next_values, terminated, self.gamma)
        else:
            targets = self._lambda_returns(tensordict, rewards.to(next_values.dtype), next_values, terminated, mask)
        return torch.where(mask, targets, torch.zeros_like(targets))

    def _lambda_returns(self, tensordict, rewards, next_values, terminated, mask) -> torch.Tensor:
        """``G^λ_t = R_{t+1} + γ (1 − terminated) [(1 − λ) v̂(S_{t+1}) + λ G^λ_{t+1}]`` within each episode
        (:func:`~components.functional.lambda_returns`; the last valid step before padding ends its episode)."""
        if tensordict.batch_dims < 2:
            raise ValueError(f"{type(self).__name__}(lmbda={self.lmbda}): λ-returns need trajectories [*B, T] "
                             f"(whole episodes, time last), got a batch {list(tensordict.batch_size)} of transitions")
        done = self._per_step(tensordict, ("next", self.tensor_keys.done)).bool()
        ends = done | terminated
        ends[..., :-1] |= mask[..., :-1] & ~mask[..., 1:]
        next_values = torch.where(mask & ~terminated, next_values, torch.zeros_like(next_values))
        return lambda_returns(rewards, next_values, terminated, ends, self.gamma, self.lmbda)

    def step_discounts(self, tensordict: TensorDictBase, mask: torch.Tensor) -> torch.Tensor | float:
        """``I = γ^t`` ``[*B, T]`` (float64), ``t`` from ``step_count`` if present, else counted along the
        trajectory's last dim from its done flags; 1.0 with ``discount_steps=False`` or γ = 1."""
        if not self.discount_steps or self.gamma == 1.0:
            return 1.0
        key = self.tensor_keys.step_count
        if tensordict.get(key, None) is None:
            if tensordict.batch_dims < 2:
                raise ValueError(f"{type(self).__name__}: a batch of one dim {list(tensordict.batch_size)} without "
                                 f"{key!r}: I = γ^t needs each step's t. Give {key!r} (a batch of transitions, one "
                                 f"per run) or a trajectory [1, T] (t counted from its start)")
            return super().step_discounts(tensordict, mask).to(torch.float64)
        count = self._per_step(tensordict, key)
        if count.is_floating_point() or count.dtype == torch.bool or bool((mask & (count < 0)).any()):
            raise ValueError(f"{type(self).__name__}: {key!r} must hold integer step counts >= 0, got dtype "
                             f"{count.dtype} and values from {count.min().item()} to {count.max().item()}")
        exponent = torch.where(mask, count, torch.zeros_like(count))
        return torch.full(mask.shape, self.gamma, dtype=torch.float64, device=mask.device).pow(exponent)


class ActorCriticTraces:
    """Actor-critic with eligibility traces (§13.6), one step per call, batched over independent runs.

    Per call, for the transition of every run (``I = γ^t`` and ``δ`` as in :class:`ActorCriticLoss`)::

        z^w ← γλ^w z^w + ∇v̂(S, w);         w ← w + α^w δ z^w
        z^θ ← γλ^θ z^θ + I ∇ ln π(A|S, θ);  θ ← θ + α^θ δ z^θ

    Both traces are :class:`EligibilityTraceUpdater` s (the critic's over ``critic``'s parameters with
    ``λ^w, α^w``; the actor's over ``actor``'s with ``λ^θ, α^θ``): the actor's estimate is ``I ln π(A|S, θ)``
    of every run, the critic's ``v̂(S, w)``, both with the TD error ``δ``; the gradients are taken before
    either parameter moves. Runs outside the mask (``("collector", "mask")``) get δ = 0 and no gradient.
    Call :meth:`reset` with the runs whose episode ended (the loop does), so that each episode starts with
    ``z = 0``.

    Args:
        actor, critic: as for :class:`ActorCriticLoss`, each with parameters of ``batch_dims`` leading run dims
            (tables or linear heads over runs) and none shared.
        gamma: discount γ in [0, 1].
        lmbda_actor, lmbda_critic: λ^θ and λ^w in [0, 1].
        alpha_actor, alpha_critic: α^θ and α^w >= 0.
        discount_steps: the actor's ``I = γ^t`` factor (False: ``I = 1``).
        trace: the trace of both updaters (``"accumulating"``, the book's; see :data:`~components.objectives.TRACES`).
        batch_dims: run dims of the parameters.

    Attributes:
        loss: the :class:`ActorCriticLoss` that computes δ, ``v̂(S)`` and ``ln π(A|S)`` (its keys are the inputs').
        actor_traces, critic_traces: the two updaters.
    """

    def __init__(self, actor, critic, *, gamma: float, lmbda_actor, lmbda_critic, alpha_actor, alpha_critic,
                 discount_steps: bool = True, trace: str = "accumulating", batch_dims: int = 1):
        self.loss = ActorCriticLoss(actor, critic, gamma=gamma, discount_steps=discount_steps)
        shared = {id(p) for p in actor.parameters()} & {id(p) for p in critic.parameters()}
        if shared:
            raise ValueError("ActorCriticTraces: the actor and the critic share parameters; each needs its own "
                             "trace (z^θ and z^w), so their parameters must be disjoint")
        self.actor_traces = EligibilityTraceUpdater(actor, gamma, lmbda_actor, trace, alpha_actor, batch_dims)
        self.critic_traces = EligibilityTraceUpdater(critic, gamma, lmbda_critic, trace, alpha_critic, batch_dims)

    @property
    def tensor_keys(self):
        return self.loss.tensor_keys

    def step(self, transition: TensorDictBase) -> TensorDictBase:
        """One update from a batch of transitions ``[*run_shape]``; returns ``td_error`` (δ) and
        ``value_target`` per run (detached, 0 outside the mask)."""
        terms = self.loss.step_terms(transition)
        mask, log_prob = terms["mask"], terms["log_prob"]
        value = torch.where(mask, terms["value"], torch.zeros_like(terms["value"]))
        discount = terms["step_discount"]
        discount = discount.to(log_prob.dtype) if isinstance(discount, torch.Tensor) else discount
        actor_estimate = torch.where(mask, discount * log_prob, torch.zeros_like(log_prob))
        delta = torch.where(mask, terms["advantage"], torch.zeros_like(terms["advantage"]))
        self.critic_traces.accumulate(value)  # both gradients before either parameter moves
        self.actor_traces.accumulate(actor_estimate)
        self.critic_traces.apply(delta)
        self.actor_traces.apply(delta)
        return TensorDict({"td_error": delta, "value_target": terms["target"].detach()},
                          batch_size=transition.batch_size)

    def reset(self, episode_start_mask=None) -> None:
        """``z^w ← 0`` and ``z^θ ← 0`` for the runs in the mask (bool ``[*run_shape]``), all runs if None."""
        self.actor_traces.reset(episode_start_mask)
        self.critic_traces.reset(episode_start_mask)

    def state_dict(self) -> dict:
        return {"actor": self.actor_traces.state_dict(), "critic": self.critic_traces.state_dict()}

    def load_state_dict(self, state: dict) -> None:
        self.actor_traces.load_state_dict(state["actor"])
        self.critic_traces.load_state_dict(state["critic"])

    def __repr__(self) -> str:
        return f"{type(self).__name__}(actor={self.actor_traces!r}, critic={self.critic_traces!r})"
