"""CartPole-v1 with MLP policies: how many episodes REINFORCE with a baseline and actor-critic need to reach a
greedy return of 475, on independent seeds trained side by side.

Each method trains ``--seeds`` independent agents in one batch (one MLP policy and one MLP critic per run,
:class:`~components.modules.RunMLP`; Adam, a loss summed over runs, so each run learns as if alone) from
one whole episode per update (:func:`~components.loops.run_episodic_policy_gradient`):

* ``reinforce_baseline`` -- :class:`~components.objectives.PolicyGradientLoss` with the critic as baseline (§13.4);
* ``actor_critic`` -- :class:`~components.objectives.ActorCriticLoss`, the one-step TD error as the advantage
  (§13.5), on the same whole episodes ("batch actor-critic", lecture 004);
* ``actor_critic_lambda`` -- the same with the λ-return as the target (``lmbda=0.95``): GAE(0.95) advantages,
  the forward view of actor-critic with eligibility traces (§13.6).

Every ``--every`` episodes each run's policy plays ``--eval-episodes`` greedy episodes on an env of its own
(:class:`~components.loops.GreedyMilestones`); a run has *reached* 475 at the first evaluation whose mean is
at least 475. The baseline measured in the same run is a uniformly random policy's return. Prints a
Markdown table (episodes each seed took, or "not within the budget") and the wall time::

    python benchmarks/policy_gradient_cartpole.py                       # 5 seeds, 600 episodes at most
    python benchmarks/policy_gradient_cartpole.py --methods reinforce_baseline --budget 400
    python benchmarks/policy_gradient_cartpole.py --device cuda         # learn on the GPU, act on the CPU

``--device`` (default cpu, where the documented numbers were measured; auto, cuda, cuda:N, mps): the networks,
the losses and Adam on the device; a CPU copy of each policy plays the episodes and the greedy evaluations, the
trajectories move to the device once per update (:func:`~components.loops.run_episodic_policy_gradient`).
"""

from __future__ import annotations

import argparse
import time

import torch

from components.envs import make_env
from components.loops import GreedyMilestones, resolve_device, run_episodic_policy_gradient, seed_everything
from components.loops.policy_agents import build_policy_agents
from components.objectives import ActorCriticLoss, PolicyGradientLoss

METHODS = {"reinforce_baseline": (PolicyGradientLoss, {}), "actor_critic": (ActorCriticLoss, {}),
           "actor_critic_lambda": (ActorCriticLoss, {"lmbda": 0.95})}
"""Each method's loss and its options: REINFORCE with a baseline, one-step actor-critic, and actor-critic with
the λ-return (λ = 0.95) as the target, i.e. GAE(0.95) advantages."""
THRESHOLD = 475.0


class Reached(Exception):
    """Raised by the callback when every run has reached the threshold: training stops early."""


def train_until_solved(method: str, seeds: int, budget: int, *, seed: int = 0, every: int = 25, eval_episodes: int = 3,
                       alpha: float = 0.001, alpha_w: float = 0.003, device: str = "cpu") -> GreedyMilestones:
    """Train ``seeds`` runs of ``method`` on CartPole-v1 for at most ``budget`` episodes, learning on ``device``
    (the acting copy of the policies plays and is evaluated on the CPU); the milestones."""
    seed_everything(seed)
    agents = build_policy_agents("CartPole-v1", seeds, seed=seed, baseline=True).to(resolve_device(device))
    loss_class, options = METHODS[method]
    loss = loss_class(agents.actor, agents.critic, gamma=agents.gamma, discount_steps=False, reduction="sum", **options)
    optimizers = [torch.optim.Adam(agents.actor.parameters(), lr=alpha),
                  torch.optim.Adam(agents.critic.parameters(), lr=alpha_w)]
    milestones = GreedyMilestones(make_env("CartPole-v1", batch_size=[seeds], seed=seed + 1_000_003), agents.acting,
                                  every=every, threshold=THRESHOLD, episodes=eval_episodes, max_steps=500)

    def evaluate(stats):
        milestones(stats)
        if milestones.all_reached:
            raise Reached

    try:
        run_episodic_policy_gradient(agents.env, agents.actor, loss, optimizers, episodes=budget, max_steps=500,
                                     on_episode_end=evaluate, acting_actor=agents.acting, device=agents.device)
    except Reached:
        pass
    return milestones


def random_return(seeds: int, seed: int) -> float:
    """The mean return of a uniformly random policy, one episode per copy (the baseline of this benchmark)."""
    seed_everything(seed)  # the random actions come from torch's global generator
    env = make_env("CartPole-v1", batch_size=[seeds], seed=seed + 2_000_003)
    rollout = env.rollout(500, break_when_any_done=False, break_when_all_done=True)
    done = rollout["next", "done"].squeeze(-1).long()
    valid = (done.cumsum(-1) - done) == 0
    return float((rollout["next", "reward"].squeeze(-1) * valid).sum(-1).mean())


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--methods", nargs="+", default=list(METHODS), choices=list(METHODS))
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--budget", type=int, default=600, help="episodes per run at most")
    parser.add_argument("--every", type=int, default=25)
    parser.add_argument("--eval-episodes", type=int, default=3)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--alpha", type=float, default=0.001, help="Adam's learning rate of the actor")
    parser.add_argument("--alpha-w", type=float, default=0.003, help="Adam's learning rate of the critic")
    parser.add_argument("--device", default="cpu",
                        help="where the networks learn: cpu (the documented numbers), auto, cuda, cuda:N or mps")
    args = parser.parse_args(argv)
    try:
        resolve_device(args.device)
    except ValueError as error:
        parser.error(str(error))
    print(f"random policy: return {random_return(args.seeds, args.seed):.1f} (one episode per copy)")
    print(f"\n| method | episodes to a greedy {THRESHOLD:g} per seed | seeds reached | wall time |\n|---|---|---|---|")
    for method in args.methods:
        start = time.perf_counter()
        milestones = train_until_solved(method, args.seeds, args.budget, seed=args.seed, every=args.every,
                                        eval_episodes=args.eval_episodes, alpha=args.alpha, alpha_w=args.alpha_w,
                                        device=args.device)
        episodes = ", ".join(str(int(k)) if k else f"> {args.budget}" for k in milestones.reached)
        print(f"| {method} | {episodes} | {int((milestones.reached > 0).sum())} of {args.seeds} | "
              f"{time.perf_counter() - start:.0f} s |", flush=True)


if __name__ == "__main__":
    main()
