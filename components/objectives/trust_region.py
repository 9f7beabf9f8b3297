"""Trust-region policy optimisation (TRPO): a natural-gradient step whose size is set by the KL it may cost.

Schulman, Levine, Moritz, Jordan & Abbeel (2015), "Trust region policy optimization" (sections 5-6 and
appendix C); lecture 004, "trust regions". With the policy ``π_old`` that collected a batch and the
advantages ``Â`` of its steps, TRPO solves

    ``maximise_θ  L(θ) = mean_t [ π_θ(a_t|s_t) / π_old(a_t|s_t) · Â_t ]``    (the surrogate; ``L(θ_old) = 0`` for
    normalised advantages, its gradient at ``θ_old`` the policy gradient ``g``)
    ``subject to  KL̄(θ) = mean_t KL(π_old(·|s_t) ‖ π_θ(·|s_t)) ≤ δ``

approximately: the surrogate linearised and the KL to second order, ``KL̄ ≈ ½ Δθᵀ F Δθ`` with ``F`` the
Fisher information (the Hessian of ``KL̄`` at ``θ_old``), give the step

    ``Δθ = √(2δ / xᵀ F x) · x``,  ``x = F⁻¹ g``   (the natural gradient, scaled to the edge of the KL ball).

Three pieces make that computable for a network with many parameters, and each is a function here:

* :func:`fisher_vector_product` -- ``F v`` without forming ``F``: the gradient of ``(∇KL̄)ᵀ v`` (a double
  backward), plus ``damping · v`` for a well-posed solve;
* :func:`conjugate_gradient` -- ``x ≈ F⁻¹ g`` from products ``F v`` only (Nocedal & Wright, "Numerical
  optimization", Algorithm 5.2), ten iterations as in the paper;
* :class:`TrustRegionUpdate` -- the step and the backtracking line search: ``θ_old + β^k Δθ`` for
  ``k = 0, 1, ...`` is accepted at the first ``k`` whose exact ``KL̄`` is at most ``δ`` and whose surrogate
  improves; if none is, the policy is left as it was.

**The KL** is computed from what the policy's head writes, so it is exact for the kit's policies:
``logits`` (a categorical: ``Σ_a p_old (log p_old − log p)``) or ``loc`` and ``scale`` (a diagonal
Gaussian, summed over action dimensions). A tanh-squashed Gaussian (:func:`~components.modules.gaussian_policy`
with bounds) has the same KL as the Gaussian under the squash, because KL divergence does not change under
an invertible map of the variable; so its KL is the Gaussian's too.

**The critic** is fitted by regression on the value targets, a separate step (:meth:`TrustRegionUpdate.fit_critic`),
as in the paper's experiments (and OpenAI Baselines' TRPO): the trust region constrains the policy only.

TorchRL 0.15 has no TRPO (its losses are first-order: PPO, A2C, REINFORCE), hence the kit's own. The
surrogate reads TorchRL's keys (``action``, ``action_log_prob`` stored when acting, ``advantage``).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import torch
from tensordict import TensorDict, TensorDictBase
from torch.nn.utils import parameters_to_vector

from components.checks import check_count, check_interval, check_non_negative, check_positive
from components.objectives.ppo import optimize_epochs

__all__ = ["conjugate_gradient", "fisher_vector_product", "policy_kl", "TrustRegionUpdate", "TrustRegionStep",
           "ValueRegressionLoss"]


def conjugate_gradient(matrix_vector_product: Callable[[torch.Tensor], torch.Tensor], b: torch.Tensor, *,
                       iterations: int = 10, residual_tol: float = 1e-10) -> torch.Tensor:
    """``x ≈ A⁻¹ b`` for a symmetric positive-definite ``A`` given only as ``v ↦ A v`` (conjugate gradient).

    Nocedal & Wright, "Numerical optimization" (2nd ed.), Algorithm 5.2: from ``x_0 = 0``, residual
    ``r_0 = b``, direction ``p_0 = r_0``,

        ``α_k = r_kᵀ r_k / p_kᵀ A p_k``;  ``x_{k+1} = x_k + α_k p_k``;  ``r_{k+1} = r_k − α_k A p_k``;
        ``p_{k+1} = r_{k+1} + (r_{k+1}ᵀ r_{k+1} / r_kᵀ r_k) p_k``,

    stopping after ``iterations`` products or once ``r_kᵀ r_k < residual_tol``. In exact arithmetic it
    solves an ``n``-dimensional system in ``n`` iterations; TRPO stops at 10 (an approximate natural gradient
    is enough: the line search checks the real KL). The convergence test is read on the host, once per
    iteration (on a GPU: a synchronisation per iteration, at most ``iterations``).

    Raises:
        ValueError: ``iterations`` below 1, a negative ``residual_tol``, or ``b`` not a 1-d floating tensor.
    """
    iterations = check_count(iterations, "iterations")
    residual_tol = check_non_negative(residual_tol, "residual_tol")
    if not isinstance(b, torch.Tensor) or b.ndim != 1 or not b.is_floating_point():
        raise ValueError(f"b must be a 1-d floating tensor (a flat parameter vector), got "
                         f"{type(b).__name__ if not isinstance(b, torch.Tensor) else f'{b.dtype} {list(b.shape)}'}")
    x = torch.zeros_like(b)
    r = b.clone()
    p = b.clone()
    r_dot = r @ r
    for _ in range(iterations):
        if r_dot < residual_tol:
            break
        a_p = matrix_vector_product(p)
        alpha = r_dot / (p @ a_p)
        x += alpha * p
        r -= alpha * a_p
        r_dot_next = r @ r
        p = r + (r_dot_next / r_dot) * p
        r_dot = r_dot_next
    return x


def policy_kl(old: TensorDictBase, new: TensorDictBase) -> torch.Tensor:
    """``KL(π_old(·|s) ‖ π_new(·|s))`` per state ``[*batch]``, from the heads' outputs (see the module).

    ``old`` and ``new`` hold ``logits`` (categorical) or ``loc`` and ``scale`` (diagonal Gaussian, before any
    tanh squash), ``old`` detached.

    Raises:
        KeyError: neither ``logits`` nor ``loc``/``scale`` in ``new``.
    """
    if "logits" in new.keys():
        log_p_old = torch.log_softmax(old.get("logits"), -1)
        log_p_new = torch.log_softmax(new.get("logits"), -1)
        return (log_p_old.exp() * (log_p_old - log_p_new)).sum(-1)
    if "loc" in new.keys() and "scale" in new.keys():
        mu_old, sigma_old = old.get("loc"), old.get("scale")
        mu_new, sigma_new = new.get("loc"), new.get("scale")
        per_dim = (torch.log(sigma_new / sigma_old) + (sigma_old ** 2 + (mu_old - mu_new) ** 2) / (2 * sigma_new ** 2)
                   - 0.5)
        return per_dim.sum(-1)
    raise KeyError(f"policy_kl needs the policy head's 'logits' or 'loc' and 'scale'; got keys "
                   f"{sorted(str(k) for k in new.keys())}")


def fisher_vector_product(mean_kl: Callable[[], torch.Tensor], parameters: list[torch.nn.Parameter],
                          vector: torch.Tensor, *, damping: float = 0.0) -> torch.Tensor:
    """``(F + damping·I) v`` with ``F = ∇²KL̄`` at the current parameters, by a double backward.

    ``mean_kl()`` returns the mean KL from the (detached) old policy to the current one, which is 0 with a
    zero gradient at ``θ = θ_old``; its Hessian there is the Fisher information matrix of the policy
    averaged over the batch's states. ``F v = ∇_θ [(∇_θ KL̄)ᵀ v]``: one backward with ``create_graph=True``,
    one more for the product, no ``n × n`` matrix.

    Args:
        mean_kl: a closure recomputing ``KL̄(θ_old ‖ θ)`` with a graph to ``parameters``.
        parameters: the policy's parameters (the order of ``vector``'s entries, as ``parameters_to_vector``).
        vector: ``v``, flat.
        damping: added multiple of ``v`` (Levenberg-Marquardt style; the paper's CG uses 0.1).
    """
    damping = check_non_negative(damping, "damping")
    kl = mean_kl()
    grads = torch.autograd.grad(kl, parameters, create_graph=True)
    flat_grad = torch.cat([g.reshape(-1) for g in grads])
    product = torch.autograd.grad(flat_grad @ vector, parameters)
    return torch.cat([p.reshape(-1) for p in product]) + damping * vector


def _write_parameters(vector: torch.Tensor, parameters: list[torch.nn.Parameter]) -> None:
    """Copy the flat ``vector`` into ``parameters`` (in ``parameters_to_vector``'s order), in place.

    Each parameter keeps its own storage and device. (``torch.nn.utils.vector_to_parameters`` instead points
    every parameter's ``.data`` at a slice of ``vector``: the network then computes on views of a temporary
    whose alignment differs from a fresh tensor's, so a copy of it -- a CPU acting copy, a run resumed from a
    checkpoint -- can compute other last bits.)"""
    offset = 0
    with torch.no_grad():
        for parameter in parameters:
            n = parameter.numel()
            parameter.copy_(vector[offset:offset + n].view_as(parameter))
            offset += n


@dataclasses.dataclass
class TrustRegionStep:
    """What one :meth:`TrustRegionUpdate.step` did.

    Attributes:
        accepted: a step was taken (False: the policy is unchanged).
        kl: the exact mean KL of the accepted step (0 if none).
        improvement: the surrogate's gain ``L(θ_new) − L(θ_old)`` (0 if none).
        expected_improvement: the linear model's gain of the full step, ``gᵀ Δθ``.
        backtracks: the line search's ``k`` of the accepted step (the number of halvings tried if none was).
    """

    accepted: bool
    kl: float
    improvement: float
    expected_improvement: float
    backtracks: int


class TrustRegionUpdate:
    """TRPO's policy update for a TorchRL probabilistic actor (see the module for the equations).

    Args:
        actor: a ``ProbabilisticActor`` whose head writes ``logits`` or ``loc``/``scale`` (the kit's policies).
        max_kl: the trust region's radius δ (mean KL per state; the paper's 0.01).
        damping: the Fisher matrix's damping in the conjugate-gradient solve (0.1).
        cg_iterations: conjugate-gradient iterations (10).
        backtrack_ratio: the line search's factor β in (0, 1) (0.8).
        max_backtracks: the line search's longest try ``k`` (10: the smallest step is ``β^10 ≈ 0.1`` of the full one).
        log_prob_key, advantage_key: the keys of the stored behaviour log-probabilities and the advantages.

    Raises:
        ValueError: naming the argument, for a non-positive ``max_kl``, a negative ``damping``, ``backtrack_ratio``
            outside (0, 1), counts below 1 (``max_backtracks`` below 0).
    """

    def __init__(self, actor, *, max_kl: float = 0.01, damping: float = 0.1, cg_iterations: int = 10,
                 backtrack_ratio: float = 0.8, max_backtracks: int = 10, log_prob_key="action_log_prob",
                 advantage_key="advantage"):
        self.actor = actor
        self.max_kl = check_positive(max_kl, "max_kl")
        self.damping = check_non_negative(damping, "damping")
        self.cg_iterations = check_count(cg_iterations, "cg_iterations")
        self.backtrack_ratio = check_interval(backtrack_ratio, "backtrack_ratio", 0, 1, open_low=True, open_high=True)
        self.max_backtracks = check_count(max_backtracks, "max_backtracks", minimum=0)
        self.log_prob_key, self.advantage_key = log_prob_key, advantage_key
        self.parameters = [p for p in actor.parameters() if p.requires_grad]

    def _head_outputs(self, batch: TensorDictBase) -> TensorDictBase:
        """The distribution parameters the head writes on ``batch`` (a copy: the batch is not written to)."""
        return self.actor.module[0](batch.copy())  # a ProbabilisticActor: the modules before its distribution

    def surrogate(self, batch: TensorDictBase) -> torch.Tensor:
        """``L(θ) = mean_t exp(log π_θ(a_t|s_t) − log π_old(a_t|s_t)) · Â_t`` (with a graph to θ)."""
        dist = self.actor.get_dist(batch.copy())
        log_prob = dist.log_prob(batch.get("action"))
        if log_prob.shape != batch.get(self.log_prob_key).shape:
            log_prob = log_prob.reshape(batch.get(self.log_prob_key).shape)
        ratio = torch.exp(log_prob - batch.get(self.log_prob_key).detach())
        advantage = batch.get(self.advantage_key).detach().reshape(ratio.shape)
        return (ratio * advantage).mean()

    def mean_kl(self, batch: TensorDictBase, old: TensorDictBase) -> torch.Tensor:
        """``KL̄ = mean_t KL(π_old(·|s_t) ‖ π_θ(·|s_t))`` (:func:`policy_kl`), with a graph to θ."""
        return policy_kl(old, self._head_outputs(batch)).mean()

    def step(self, batch: TensorDictBase) -> TrustRegionStep:
        """One TRPO update of the actor on ``batch`` (its ``action``, stored ``action_log_prob`` and ``advantage``).

        **Host reads.** Unlike a first-order update, TRPO has to decide on the host, and each decision reads a
        few numbers from the learner's device: whether the gradient is finite and non-zero (one read), whether
        the conjugate gradient has converged (one read per iteration, at most ``cg_iterations``), the
        curvature ``xᵀFx`` with the expected and the current surrogate (one read), then one read per try of
        the line search (its KL and surrogate; at most ``max_backtracks + 1``). At most
        ``cg_iterations + max_backtracks + 3`` reads per step, whatever the batch's size; the critic's
        regression (:func:`~components.objectives.ppo.optimize_epochs`) adds one.

        Raises:
            ValueError: a non-finite surrogate gradient or a Fisher matrix that is not positive along the
                natural gradient (naming which).
        """
        with torch.no_grad():
            old = self._head_outputs(batch).detach()
        start = parameters_to_vector(self.parameters).detach().clone()

        surrogate = self.surrogate(batch)
        grads = torch.autograd.grad(surrogate, self.parameters)
        g = torch.cat([x.reshape(-1) for x in grads]).detach()
        finite, nonzero = torch.stack([torch.isfinite(g).all(), g.any()]).tolist()  # host read 1
        if not finite:
            raise ValueError("TRPO: the surrogate's gradient is not finite (check the advantages and log-probabilities)")
        if not nonzero:  # nothing to improve: no direction to step in
            return TrustRegionStep(False, 0.0, 0.0, 0.0, 0)

        def fvp(v):
            return fisher_vector_product(lambda: self.mean_kl(batch, old), self.parameters, v,
                                         damping=self.damping).detach()

        direction = conjugate_gradient(fvp, g, iterations=self.cg_iterations)  # host reads: one per iteration
        curvature = direction @ fvp(direction)
        full_step = torch.sqrt(2 * self.max_kl / curvature) * direction
        curvature_value, expected, old_value = torch.stack(  # host read: one
            [curvature, g @ full_step, surrogate.detach()]).tolist()
        if not (curvature_value > 0):
            raise ValueError(f"TRPO: the damped Fisher matrix is not positive along the natural gradient "
                             f"(xᵀFx = {curvature_value:.3g}); raise damping")

        with torch.no_grad():
            for k in range(self.max_backtracks + 1):
                _write_parameters(start + self.backtrack_ratio ** k * full_step, self.parameters)
                kl, value = torch.stack([self.mean_kl(batch, old), self.surrogate(batch)]).tolist()  # one per try
                improvement = value - old_value
                if kl <= self.max_kl and improvement > 0:
                    return TrustRegionStep(True, kl, improvement, expected, k)
            _write_parameters(start, self.parameters)
        return TrustRegionStep(False, 0.0, 0.0, expected, self.max_backtracks + 1)

    @staticmethod
    def fit_critic(critic, batch: TensorDictBase, optimizer: torch.optim.Optimizer, *, epochs: int = 5,
                   minibatch_size: int = 64, generator: torch.Generator | None = None,
                   value_key="state_value", target_key="value_target") -> float:
        """Regress the critic on the value targets: ``epochs`` passes of shuffled mini-batches of
        ``½ (v̂(s) − target)²`` (:func:`~components.objectives.optimize_epochs` over a
        :class:`ValueRegressionLoss`, no gradient clipping). Returns the last mini-batch's mean loss.

        Raises:
            ValueError: counts below 1, an empty batch.
        """
        stats = optimize_epochs(batch, ValueRegressionLoss(critic, value_key=value_key, target_key=target_key),
                                optimizer, epochs=epochs, minibatch_size=minibatch_size, max_grad_norm=None,
                                generator=generator)
        return stats.last["loss_value"]


class ValueRegressionLoss(torch.nn.Module):
    """``loss_value = mean ½ (v̂(s) − target)²`` of a critic on a batch (TRPO's critic fit, by regression)."""

    def __init__(self, critic, *, value_key="state_value", target_key="value_target"):
        super().__init__()
        self.critic, self.value_key, self.target_key = critic, value_key, target_key

    def forward(self, batch: TensorDictBase) -> TensorDictBase:
        values = self.critic(batch).get(self.value_key)
        target = batch.get(self.target_key).reshape(values.shape).detach()
        return TensorDict({"loss_value": 0.5 * (values - target).pow(2).mean()}, [])
