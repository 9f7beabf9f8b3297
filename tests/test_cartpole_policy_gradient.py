"""CartPole-v1 with MLP policies: REINFORCE with a baseline and actor-critic with λ-returns reach a greedy return of
475 on 5 independent seeds.

The training is benchmarks/policy_gradient_cartpole.py's (loaded from there, so the test and the benchmark measure
one thing): 5 runs in one batch, one MLP policy and one MLP critic per run (RunMLP), Adam (0.001 actor, 0.003
critic), one whole episode per update, the γ^t factor off; every 25 episodes each run's greedy policy plays 3
episodes on an env of its own, and a run has reached 475 at the first evaluation whose mean is at least 475.
"""

from __future__ import annotations

import importlib.util
import pathlib

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("policy_gradient_cartpole",
                                               ROOT / "benchmarks" / "policy_gradient_cartpole.py")
cartpole = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(cartpole)

BUDGET = 400
"""Episodes per run. Measured (`python benchmarks/policy_gradient_cartpole.py --methods reinforce_baseline`,
seed 0): the five seeds reached 475 after 200, 200, 100, 150 and 200 episodes (79 s); the budget is twice the
slowest."""


@pytest.mark.slow
def test_reinforce_with_a_baseline_balances_cartpole_on_five_seeds():
    milestones = cartpole.train_until_solved("reinforce_baseline", seeds=5, budget=BUDGET, seed=0)
    assert milestones.all_reached, f"episodes to 475 per seed (0: not within {BUDGET}): {milestones.reached.tolist()}"
    greedy = milestones.history[-1][1]
    assert (greedy >= 475).sum() >= 4, greedy.tolist()  # the policies stay good, not one lucky evaluation


LAMBDA_BUDGET = 450
"""Measured (`python benchmarks/policy_gradient_cartpole.py --methods actor_critic_lambda`, seed 0): the five seeds
reached 475 after 150, 200, 100, 225 and 150 episodes (190 s); the budget is twice the slowest. (The one-step
actor-critic reached it on 1 of 5 seeds within 600: docs/benchmarks.rst.)"""


@pytest.mark.slow
def test_actor_critic_with_lambda_returns_balances_cartpole_on_five_seeds():
    milestones = cartpole.train_until_solved("actor_critic_lambda", seeds=5, budget=LAMBDA_BUDGET, seed=0)
    assert milestones.all_reached, (f"episodes to 475 per seed (0: not within {LAMBDA_BUDGET}): "
                                    f"{milestones.reached.tolist()}")
    greedy = milestones.history[-1][1]
    assert (greedy >= 475).sum() >= 4, greedy.tolist()


def test_milestones_record_the_first_evaluation_at_the_threshold():
    import torch

    from components.loops import GreedyMilestones
    from components.loops.episodes import EpisodeStats

    class Fixed(torch.nn.Module):  # a policy whose greedy return is known: always push right
        def forward(self, td):
            td.set("action", torch.ones(td.batch_size, dtype=torch.long))
            return td

    from components.envs import make_env
    env = make_env("CartPole-v1", batch_size=[2], seed=0)
    milestones = GreedyMilestones(env, Fixed(), every=2, threshold=5.0, episodes=1, max_steps=500)
    stats = EpisodeStats(2, 10)
    milestones(stats)  # no episode finished yet: no evaluation
    assert milestones.history == []
    stats.finished[:] = 2
    milestones(stats)
    (episodes, greedy), = milestones.history
    assert episodes == 2 and (greedy > 5).all() and (greedy < 20).all()  # always right falls within ~10 steps
    assert milestones.reached.tolist() == [2, 2] and milestones.all_reached
    milestones.threshold = 1e9
    stats.finished[:] = 4
    milestones(stats)
    assert len(milestones.history) == 2 and milestones.reached.tolist() == [2, 2]  # the first time is kept
