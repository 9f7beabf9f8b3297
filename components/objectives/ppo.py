"""Proximal policy optimisation and advantage actor-critic on batches of rollouts: advantages, losses, epochs.

Lecture 004 ("actor-critic", "TRPO/PPO"); Schulman, Wolski, Dhariwal, Radford & Klimov (2017), "Proximal policy
optimization algorithms", eq. 7 and Algorithm 1; Mnih et al. (2016), "Asynchronous methods for deep
reinforcement learning" (A2C is its synchronous variant). One iteration of either method:

1. collect ``T`` steps in each of ``N`` envs with the current policy ``π_old`` (storing ``action_log_prob``);
2. :class:`GeneralizedAdvantages`: ``Â_t`` by GAE(λ) (:func:`~components.functional.generalized_advantage_estimates`)
   with the critic ``v̂`` of ``π_old``'s iteration, and the critic's target ``Â_t + v̂(s_t)`` (the λ-return);
   once per batch, before the epochs, as in the paper's Algorithm 1 and CleanRL (TorchRL's sota scripts
   recompute it every epoch);
3. minimise over a few epochs of shuffled mini-batches (:func:`optimize_epochs`)

   * PPO (:func:`ppo_loss`, TorchRL's :class:`~torchrl.objectives.ClipPPOLoss`):
     ``L^CLIP(θ) = −mean_t min(r_t(θ) Â_t, clip(r_t(θ), 1 − ε, 1 + ε) Â_t)``, ``r_t = π_θ(a_t|s_t) / π_old(a_t|s_t)``,
     plus ``c_v mean_t (v̂(s_t) − target_t)²`` and ``−c_e H(π_θ(·|s_t))``;
   * A2C (:func:`a2c_loss`, TorchRL's :class:`~torchrl.objectives.A2CLoss`): ``−mean_t Â_t log π_θ(a_t|s_t)`` and the
     same critic and entropy terms, one epoch of one mini-batch (the whole batch).

**Truncation bootstraps, termination does not.** Every dm-control episode ends at its 1000-step time limit,
which is not a terminal state: ``δ_t = r_t + γ (1 − terminated_t) v̂(s_{t+1}) − v̂(s_t)`` uses the true last
observation (TorchRL keeps it under ``("next", "observation")``; the reset's observation is the next row's
root), and the GAE sum stops at the episode's end (``done``). CleanRL's PPO treats the time limit as a
termination (``next_done`` zeroes the bootstrap); the kit does not.

**What is TorchRL's.** The two losses are TorchRL's, configured here (their keys are the kit's: ``action``,
``action_log_prob``, ``advantage``, ``value_target``, ``state_value``); the advantages are the kit's GAE
(tested equal to TorchRL's ``generalized_advantage_estimate`` in ``tests/test_pg_functional.py``), computed
on the kit's trajectory layout with its checks (a non-finite reward or value is an error naming the key).
The critic coefficient: CleanRL's ``0.5 · vf_coef · mean (v − R)²`` with ``vf_coef = 0.5`` is
``critic_coeff = 0.25`` on TorchRL's ``mean (v − R)²``.
"""

from __future__ import annotations

import dataclasses
import math

import torch
from tensordict import TensorDictBase
from torchrl.objectives import A2CLoss, ClipPPOLoss

from components.checks import check_count, check_discount, check_non_negative, check_positive, check_unit_interval
from components.functional import generalized_advantage_estimates

__all__ = ["GeneralizedAdvantages", "ppo_loss", "a2c_loss", "optimize_epochs", "EpochStats"]


class GeneralizedAdvantages:
    """Write ``state_value``, ``advantage`` (GAE(λ)) and ``value_target`` into a rollout ``[*B, T]``, no gradient.

    ``Â_t = Σ_k (γλ)^k δ_{t+k}`` within the episode, ``δ_t = r_t + γ (1 − terminated_t) v̂(s_{t+1}) − v̂(s_t)``,
    and ``value_target_t = Â_t + v̂(s_t)`` (Schulman et al. 2016, eq. 16; the λ-return of Sutton & Barto
    §12.1). ``advantage`` and ``value_target`` are written ``[*B, T, 1]`` (TorchRL's layout).

    Args:
        critic: a module reading the observation keys and writing ``state_value`` (``[*B, T]`` or ``[*B, T, 1]``).
        gamma: discount γ in [0, 1].
        lmbda: λ in [0, 1] (0.95 in PPO's and CleanRL's defaults).
        value_key: the critic's output key.
        bootstrap_truncation: True (the default): a step cut by a time limit bootstraps from ``v̂`` of its last
            observation; False treats it as a termination (CleanRL's choice; for the ablation).

    Raises:
        ValueError: γ or λ outside [0, 1]; (when called) a rollout without a time dimension, non-finite
            rewards or values (naming the key).
    """

    def __init__(self, critic, *, gamma: float, lmbda: float, value_key="state_value", bootstrap_truncation: bool = True):
        self.critic = critic
        self.gamma = check_discount(gamma, "gamma")
        self.lmbda = check_unit_interval(lmbda, "lmbda")
        self.value_key = value_key
        self.bootstrap_truncation = bool(bootstrap_truncation)

    def values(self, tensordict: TensorDictBase, shape: torch.Size) -> torch.Tensor:
        """``v̂`` of the observations in ``tensordict`` (the critic run on a copy), reshaped to ``shape``."""
        with torch.no_grad():
            return self.critic(tensordict.copy()).get(self.value_key).reshape(shape)

    def __call__(self, rollout: TensorDictBase) -> TensorDictBase:
        if rollout.batch_dims < 1 or rollout.batch_size[-1] < 1:
            raise ValueError(f"GeneralizedAdvantages needs a rollout [*B, T] with T >= 1 (time last), got batch "
                             f"{list(rollout.batch_size)}")
        shape = rollout.batch_size
        rewards = rollout.get(("next", "reward")).reshape(shape)
        terminated = rollout.get(("next", "terminated")).reshape(shape)
        done = rollout.get(("next", "done")).reshape(shape)
        if not self.bootstrap_truncation:
            terminated = done
        with torch.no_grad():
            stored = self.critic(rollout.copy()).get(self.value_key)  # v̂ at collection (PPO's value clipping)
        rollout.set(self.value_key, stored)
        values = stored.reshape(shape)
        next_values = self.values(rollout.get("next"), shape)
        advantages = generalized_advantage_estimates(rewards, values, next_values, terminated, done, self.gamma,
                                                     self.lmbda)
        rollout.set("advantage", advantages.unsqueeze(-1).to(values.dtype))
        rollout.set("value_target", (advantages + values).unsqueeze(-1).to(values.dtype))
        return rollout


def ppo_loss(actor, critic, *, clip_epsilon: float = 0.2, entropy_coeff: float = 0.0, critic_coeff: float = 0.25,
             clip_value: float | None = None, normalize_advantage: bool = True) -> ClipPPOLoss:
    """PPO's clipped surrogate loss (TorchRL's ``ClipPPOLoss``) with CleanRL's defaults (see the module).

    Args:
        actor: a ``ProbabilisticActor`` (the kit's categorical or Gaussian policies).
        critic: a module writing ``state_value``.
        clip_epsilon: ε of ``clip(r, 1 − ε, 1 + ε)``, in (0, 1).
        entropy_coeff: ``c_e`` of the entropy bonus (CleanRL: 0 for continuous actions).
        critic_coeff: ``c_v`` of ``mean (v̂ − target)²`` (0.25 = CleanRL's 0.5 · vf_coef 0.5).
        clip_value: clip ``v̂`` to within this of the value stored at collection (PPO2's value clipping;
            CleanRL clips at ε by default), or None.
        normalize_advantage: standardise ``Â`` over each mini-batch (CleanRL, PPO2).

    Outputs (of the loss): ``loss_objective``, ``loss_critic``, ``loss_entropy`` and the diagnostics
    ``clip_fraction``, ``kl_approx``, ``entropy``, ``ESS``.
    """
    check_positive(clip_epsilon, "clip_epsilon")
    if clip_epsilon >= 1:
        raise ValueError(f"clip_epsilon must be in (0, 1), got {clip_epsilon!r}")
    check_non_negative(entropy_coeff, "entropy_coeff")
    check_non_negative(critic_coeff, "critic_coeff")
    if clip_value is not None:
        clip_value = check_positive(clip_value, "clip_value")
    return ClipPPOLoss(actor, critic, clip_epsilon=clip_epsilon, entropy_bonus=True, entropy_coeff=entropy_coeff,
                       critic_coeff=critic_coeff, loss_critic_type="l2", normalize_advantage=bool(normalize_advantage),
                       clip_value=clip_value)


def a2c_loss(actor, critic, *, entropy_coeff: float = 0.0, critic_coeff: float = 0.25) -> A2CLoss:
    """The advantage actor-critic loss (TorchRL's ``A2CLoss``): ``−mean Â log π``, ``c_v mean (v̂ − target)²``,
    ``−c_e H`` (see the module)."""
    check_non_negative(entropy_coeff, "entropy_coeff")
    check_non_negative(critic_coeff, "critic_coeff")
    return A2CLoss(actor, critic, entropy_bonus=entropy_coeff > 0, entropy_coeff=entropy_coeff,
                   critic_coeff=critic_coeff, loss_critic_type="l2")


@dataclasses.dataclass
class EpochStats:
    """What :func:`optimize_epochs` did: the mean of each loss output over its mini-batches, the first
    mini-batch's outputs (before any step in this batch: the ratio is exactly 1 there), the last one's, and
    the number of gradient steps."""

    means: dict[str, float]
    first: dict[str, float]
    last: dict[str, float]
    gradient_steps: int


def optimize_epochs(batch: TensorDictBase, loss_module, optimizer: torch.optim.Optimizer, *, epochs: int = 10,
                    minibatch_size: int = 64, max_grad_norm: float | None = 0.5,
                    generator: torch.Generator | None = None) -> EpochStats:
    """``epochs`` passes over ``batch`` (flattened) in shuffled mini-batches, one gradient step on the sum of the
    loss module's ``loss_*`` outputs per mini-batch, gradients clipped to ``max_grad_norm`` (CleanRL: 0.5).

    The advantages and targets in ``batch`` are not recomputed (see the module); ``generator`` draws the
    shuffles (seed it to make a run reproducible). It is a CPU generator whatever the batch's device (the
    same mini-batches on every device): each epoch's permutation moves to the batch's device once.

    **One host read per call.** The gradient steps never wait for the device: each step's outputs (and the
    sum it minimises) are kept as device tensors, and read back together after the last step (one
    ``tolist``), for the statistics and for the finiteness check. A non-finite loss is therefore reported
    after the epochs, naming the first gradient step where it occurred (the steps after it ran on non-finite
    weights; the error stops the run; if one of them fails on those weights, that error is reported as
    caused by the first non-finite loss). What TorchRL's losses and PyTorch's Adam read per step is theirs
    (``tests/test_on_policy_device.py`` counts both).

    Raises:
        ValueError: counts below 1, a non-positive ``max_grad_norm``, an empty batch, a non-finite loss
            (naming the output and the gradient step).
    """
    epochs = check_count(epochs, "epochs")
    minibatch_size = check_count(minibatch_size, "minibatch_size")
    if max_grad_norm is not None:
        max_grad_norm = check_positive(max_grad_norm, "max_grad_norm")
    if batch.batch_size.numel() == 0:
        raise ValueError("optimize_epochs: the batch is empty")
    flat = batch.reshape(-1)
    n = len(flat)
    parameters = [p for group in optimizer.param_groups for p in group["params"]]
    keys: list[str] = []
    rows: list[torch.Tensor] = []  # per gradient step, on the device: [the minimised sum, the mean of each output]
    try:
        for _ in range(epochs):
            order = torch.randperm(n, generator=generator).to(flat.device)
            for start in range(0, n, minibatch_size):
                output = loss_module(flat[order[start:start + minibatch_size]].copy())
                if not keys:
                    keys = list(output.keys())
                total = sum(output.get(key) for key in keys if key.startswith("loss_"))
                optimizer.zero_grad()
                total.backward()
                if max_grad_norm is not None:
                    torch.nn.utils.clip_grad_norm_(parameters, max_grad_norm)
                optimizer.step()
                rows.append(torch.stack([total.detach().float(),
                                         *(output.get(key).detach().float().mean() for key in keys)]))
    except Exception as error:  # a step on weights made non-finite by an earlier one: name that one
        if rows:
            _check_finite(torch.stack(rows).tolist(), keys, cause=error)
        raise
    table = torch.stack(rows).tolist()  # the one host read
    _check_finite(table, keys)
    sums = dict.fromkeys(keys, 0.0)
    for _, *values in table:  # summed in step order, as Python floats
        for key, value in zip(keys, values):
            sums[key] += value
    steps = len(table)
    return EpochStats({k: v / steps for k, v in sums.items()}, dict(zip(keys, table[0][1:])),
                      dict(zip(keys, table[-1][1:])), steps)


def _check_finite(table: list[list[float]], keys: list[str], cause: BaseException | None = None) -> None:
    """Raise naming the first gradient step of ``table`` (rows ``[the minimised sum, *the outputs]``) whose sum
    is not finite, and its non-finite ``loss_*`` outputs."""
    for step, (total, *values) in enumerate(table):
        if not math.isfinite(total):
            bad = [key for key, value in zip(keys, values) if key.startswith("loss_") and not math.isfinite(value)]
            raise ValueError(f"optimize_epochs: non-finite {', '.join(bad) or 'loss sum'} at gradient step "
                             f"{step}") from cause
