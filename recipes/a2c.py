"""Advantage actor-critic (A2C, synchronous) with a Gaussian policy on dm-control, batched envs.

Lecture 004 ("actor-critic"); Mnih et al. (2016), "Asynchronous methods for deep reinforcement learning"
(A2C is its synchronous, batched variant), with Stable-Baselines3's defaults::

    for each iteration:
        run π for T = 32 steps in each of N = 8 envs                     TorchRL Collector over a batched env
        Â ← the n-step return minus v̂ (GAE with λ = 1, bootstrapped     GeneralizedAdvantages
             from v̂ at the batch's end and at time limits)
        one gradient step on the whole batch:                            A2CLoss (TorchRL)
            −mean Â log π_θ(a|s) + c_v mean (v̂(s) − target)² − c_e H
        with Adam, the gradient norm clipped to 0.5; the step size annealed over --frames

It is PPO without the ratio and the epochs: each batch is used once, by the policy that collected it, so the
plain policy gradient is unbiased and needs no clipping. The policy, the critic, the loop, evaluations,
checkpoints and ``--resume`` are the on-policy template's (components.io.on_policy)::

    python -m recipes a2c                                  # cartpole-balance, a first look (20k env steps)
    python -m recipes a2c --task cartpole-swingup --frames 1000000
    python -m recipes a2c --device cuda                    # learn on a GPU (the envs step on the CPU)
"""

from __future__ import annotations

import dataclasses
from typing import ClassVar

from components.io.on_policy import OnPolicyConfig, OnPolicyParts, run_on_policy
from components.objectives.ppo import a2c_loss, optimize_epochs


@dataclasses.dataclass
class Config(OnPolicyConfig):
    """A2C with a tanh-Gaussian policy on a dm-control task, Stable-Baselines3's defaults."""

    METHOD: ClassVar[str] = "A2C"

    steps_per_env: int = 32
    """Steps of each env per iteration (one gradient step per batch of --num-envs x --steps-per-env; SB3: 5
    steps of each env, here 32 so that a batch is worth its Python overhead)."""

    lr: float = 7e-4
    """Adam's step size (SB3's, with RMSprop)."""

    lmbda: float = 1.0
    """GAE's λ (1: the n-step return to the batch's end, SB3's default)."""

    normalize_advantage: bool = False
    """Standardise the advantages over the batch (SB3: no)."""


def make_update(config: Config, parts: OnPolicyParts):
    """The iteration's update: one gradient step of A2CLoss on the whole batch."""
    loss = a2c_loss(parts.actor, parts.critic, entropy_coeff=config.entropy_coeff, critic_coeff=config.critic_coeff)

    def update(batch):
        if config.normalize_advantage:
            from components.functional import normalize_advantages

            batch.set("advantage", normalize_advantages(batch.get("advantage")))
        stats = optimize_epochs(batch, loss, parts.optimizer, epochs=1, minibatch_size=config.batch_steps,
                                max_grad_norm=config.max_grad_norm, generator=parts.shuffle)
        return {key: stats.means[key] for key in ("loss_objective", "loss_critic")}, stats.gradient_steps

    return update


def main(argv: list[str] | None = None) -> dict:
    """Run the recipe with command-line arguments ``argv`` (default: ``sys.argv[1:]``); returns the summary."""
    return run_on_policy("a2c", Config, argv, make_update)


if __name__ == "__main__":
    main()
