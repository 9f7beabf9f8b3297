"""Proximal policy optimisation (PPO, clipped surrogate) with a Gaussian policy on dm-control, batched envs.

Lecture 004 ("TRPO/PPO"); Schulman et al. (2017), "Proximal policy optimization algorithms", Algorithm 1,
with the details of CleanRL's ``ppo_continuous_action`` (its defaults are this recipe's)::

    for each iteration:
        run π_old for T steps in each of N envs                          TorchRL Collector over a batched env
        Â ← GAE(γ, λ) with v̂ of π_old;  target ← Â + v̂                 GeneralizedAdvantages (once per batch)
        for K epochs, for shuffled mini-batches of M steps:              optimize_epochs
            r ← π_θ(a|s) / π_old(a|s)
            minimise −min(r Â, clip(r, 1 − ε, 1 + ε) Â)                   ClipPPOLoss (TorchRL): loss_objective
                     + c_v (v̂(s) − target)²  (v̂ clipped to ε of the old)                       loss_critic
                     − c_e H(π_θ(·|s))                                                          loss_entropy
            with Adam, the gradient norm clipped to 0.5
        anneal the learning rate linearly towards 0 over --frames

The policy is ``a = tanh(u)``, ``u ~ N(μ_θ(s), σ²)`` with a state-independent σ (the kit's ``gaussian_policy``:
TorchRL's TanhNormal, so the stored log-probability is that of the action sent), μ and v̂ two 64-64 tanh
MLPs with orthogonal initialisation, observations normalised by running statistics. What differs from
CleanRL, and why: a time limit bootstraps from v̂ of the last observation (every dm-control episode ends at
its 1000-step limit, which is not a terminal state; ``--no-bootstrap-truncation`` is CleanRL's choice), N = 8
envs of 256 steps instead of one of 2048 (the same 2048 steps per batch, stepped as one batched simulation),
and no reward normalisation. The loop, evaluations, checkpoints and ``--resume`` are the on-policy template's
(components.io.on_policy)::

    python -m recipes ppo                                  # cartpole-balance, a first look (20k env steps)
    python -m recipes ppo --task cartpole-swingup --frames 1000000
    python -m recipes ppo --no-bootstrap-truncation       # CleanRL's treatment of the time limit
    python -m recipes ppo --device cuda                    # learn on a GPU (the envs step on the CPU)
    python -m recipes ppo --resume runs/ppo/cartpole-balance-seed0 --frames 100000
"""

from __future__ import annotations

import dataclasses
from typing import ClassVar

from components.io.on_policy import OnPolicyConfig, OnPolicyParts, run_on_policy
from components.objectives.ppo import optimize_epochs, ppo_loss


@dataclasses.dataclass
class Config(OnPolicyConfig):
    """PPO with a tanh-Gaussian policy and GAE on a dm-control task, CleanRL's defaults."""

    METHOD: ClassVar[str] = "PPO"

    epochs: int = 10
    """Passes over each batch."""

    minibatch_size: int = 64
    """Steps per gradient step (CleanRL: 2048 / 32 mini-batches)."""

    clip_epsilon: float = 0.2
    """ε of the clipped ratio."""

    clip_value: float | None = 0.2
    """Clip v̂ to within this of the value at collection (CleanRL's clip_vloss); none: unclipped."""

    def __post_init__(self):
        from components.checks import check_positive
        from components.io.config import check_counts

        super().__post_init__()
        check_counts(("--epochs", self.epochs), ("--minibatch-size", self.minibatch_size))
        if not 0 < self.clip_epsilon < 1:
            raise ValueError(f"--clip-epsilon must be in (0, 1), got {self.clip_epsilon}")
        if self.clip_value is not None:
            check_positive(self.clip_value, "--clip-value")
        if self.minibatch_size > self.batch_steps:
            raise ValueError(f"--minibatch-size {self.minibatch_size} is larger than a batch (--num-envs x "
                             f"--steps-per-env = {self.batch_steps})")


def make_update(config: Config, parts: OnPolicyParts):
    """The iteration's update: ``--epochs`` passes of shuffled mini-batches on the clipped surrogate loss."""
    loss = ppo_loss(parts.actor, parts.critic, clip_epsilon=config.clip_epsilon, entropy_coeff=config.entropy_coeff,
                    critic_coeff=config.critic_coeff, clip_value=config.clip_value,
                    normalize_advantage=config.normalize_advantage)

    def update(batch):
        stats = optimize_epochs(batch, loss, parts.optimizer, epochs=config.epochs,
                                minibatch_size=config.minibatch_size, max_grad_norm=config.max_grad_norm,
                                generator=parts.shuffle)
        logged = {key: stats.means[key] for key in ("loss_objective", "loss_critic", "kl_approx", "clip_fraction")
                  if key in stats.means}
        return logged, stats.gradient_steps

    return update


def main(argv: list[str] | None = None) -> dict:
    """Run the recipe with command-line arguments ``argv`` (default: ``sys.argv[1:]``); returns the summary."""
    return run_on_policy("ppo", Config, argv, make_update)


if __name__ == "__main__":
    main()
