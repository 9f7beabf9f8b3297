"""Trust-region policy optimisation (TRPO) with a Gaussian policy on dm-control, batched envs.

Lecture 004 ("trust regions"); Schulman et al. (2015), "Trust region policy optimization", with
sb3-contrib's defaults::

    for each iteration:
        run π_old for T steps in each of N envs                          TorchRL Collector over a batched env
        Â ← GAE(γ, λ) with v̂ of π_old, standardised over the batch      GeneralizedAdvantages
        g ← ∇_θ L(θ_old),  L(θ) = mean r_θ Â,  r_θ = π_θ(a|s) / π_old(a|s)
        x ← F⁻¹ g by conjugate gradient on Fisher-vector products        TrustRegionUpdate (the kit's: TorchRL
        Δθ ← √(2δ / xᵀFx) x                                                has no TRPO)
        θ ← θ_old + β^k Δθ for the first k with mean KL ≤ δ and L improved (else θ stays θ_old)
        fit v̂ to the targets: --critic-epochs of mini-batches of ½ (v̂ − target)², Adam

The natural gradient's step is set by how far the policy may move (the KL radius δ), not by a learning rate:
the step size is the critic's only. The policy, the critic, the loop, evaluations, checkpoints and ``--resume``
are the on-policy template's (components.io.on_policy)::

    python -m recipes trpo                                 # cartpole-balance, a first look (20k env steps)
    python -m recipes trpo --task cartpole-swingup --frames 1000000
    python -m recipes trpo --max-kl 0.02
    python -m recipes trpo --device cuda                   # learn on a GPU (the envs step on the CPU)
"""

from __future__ import annotations

import dataclasses
from typing import ClassVar

from components.functional import normalize_advantages
from components.io.on_policy import OnPolicyConfig, OnPolicyParts, run_on_policy
from components.objectives.ppo import optimize_epochs
from components.objectives.trust_region import TrustRegionUpdate, ValueRegressionLoss


@dataclasses.dataclass
class Config(OnPolicyConfig):
    """TRPO with a tanh-Gaussian policy on a dm-control task, sb3-contrib's defaults."""

    METHOD: ClassVar[str] = "TRPO"

    lr: float = 1e-3
    """Adam's step size of the critic (the policy's step is set by --max-kl)."""

    max_kl: float = 0.01
    """δ: the largest mean KL(π_old ‖ π_new) of a step."""

    damping: float = 0.1
    """Added to the Fisher matrix in the conjugate-gradient solve."""

    cg_iterations: int = 15
    """Conjugate-gradient iterations."""

    backtrack_ratio: float = 0.8
    """The line search's shrinking factor β."""

    max_backtracks: int = 10
    """The line search's longest try (β^10 ≈ 0.1 of the full step)."""

    critic_epochs: int = 10
    """Passes of the critic's regression over each batch."""

    critic_minibatch_size: int = 128
    """Steps per gradient step of the critic."""

    def __post_init__(self):
        from components.checks import check_interval, check_positive
        from components.io.config import check_counts

        super().__post_init__()
        check_positive(self.max_kl, "--max-kl")
        check_positive(self.damping, "--damping")
        check_interval(self.backtrack_ratio, "--backtrack-ratio", 0, 1, open_low=True, open_high=True)
        check_counts(("--cg-iterations", self.cg_iterations), ("--critic-epochs", self.critic_epochs),
                     ("--critic-minibatch-size", self.critic_minibatch_size))
        check_counts(("--max-backtracks", self.max_backtracks), minimum=0)


def make_update(config: Config, parts: OnPolicyParts):
    """The iteration's update: one trust-region step of the policy, then the critic's regression."""
    trust_region = TrustRegionUpdate(parts.actor, max_kl=config.max_kl, damping=config.damping,
                                     cg_iterations=config.cg_iterations, backtrack_ratio=config.backtrack_ratio,
                                     max_backtracks=config.max_backtracks)
    critic_loss = ValueRegressionLoss(parts.critic)

    def update(batch):
        if config.normalize_advantage:
            batch.set("advantage", normalize_advantages(batch.get("advantage")))
        step = trust_region.step(batch)
        critic = optimize_epochs(batch, critic_loss, parts.optimizer, epochs=config.critic_epochs,
                                 minibatch_size=config.critic_minibatch_size, max_grad_norm=None,
                                 generator=parts.shuffle)
        return {"kl": step.kl, "surrogate_gain": step.improvement, "step_accepted": int(step.accepted),
                "backtracks": step.backtracks, "loss_critic": critic.last["loss_value"]}, critic.gradient_steps

    return update


def main(argv: list[str] | None = None) -> dict:
    """Run the recipe with command-line arguments ``argv`` (default: ``sys.argv[1:]``); returns the summary."""
    return run_on_policy("trpo", Config, argv, make_update, optimize_actor=False)


if __name__ == "__main__":
    main()
