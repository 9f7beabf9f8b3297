"""PPO and A2C on rollouts (components.objectives.ppo): GAE written into a rollout (a truncated episode
bootstraps, a terminated one does not), the clipped objective against its formula on hand-made ratios and
advantages, the ratio of 1 before the first step, and the epochs' bookkeeping."""

from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type

from components.modules import MLPQ
from components.modules.policies import mlp_categorical_policy, softmax_table_policy
from components.objectives.ppo import GeneralizedAdvantages, a2c_loss, optimize_epochs, ppo_loss


class ConstantCritic(torch.nn.Module):
    """v̂(s) = value[s] for integer observations (a lookup table without parameters to learn)."""

    in_keys, out_keys = ["observation"], ["state_value"]

    def __init__(self, values):
        super().__init__()
        self.table = torch.as_tensor(values, dtype=torch.float32)

    def forward(self, tensordict):
        tensordict.set("state_value", self.table[tensordict.get("observation")].unsqueeze(-1))
        return tensordict


def rollout(observations, next_observations, rewards, terminated, truncated):
    t = len(rewards)
    done = torch.tensor(terminated) | torch.tensor(truncated)
    return TensorDict({
        "observation": torch.tensor([observations]),
        "next": TensorDict({"observation": torch.tensor([next_observations]),
                            "reward": torch.tensor([rewards], dtype=torch.float32).unsqueeze(-1),
                            "terminated": torch.tensor([terminated]).unsqueeze(-1),
                            "truncated": torch.tensor([truncated]).unsqueeze(-1),
                            "done": done.unsqueeze(0).unsqueeze(-1)}, [1, t]),
    }, [1, t])


@pytest.mark.parametrize("lmbda", [0.0, 0.5, 1.0])
def test_a_truncated_episode_bootstraps_and_a_terminated_one_does_not(lmbda):
    """Two one-step episodes in a row: states 0 -> 1 truncated (the time limit), then 2 -> 3 terminated.
    v̂ = (1, 10, 2, 100): the first advantage is r + γ v̂(1) − v̂(0), the second r − v̂(2) (no v̂(3)),
    whatever λ (nothing flows across the episode's end)."""
    gamma = 0.9
    data = rollout([0, 2], [1, 3], [0.5, 1.0], terminated=[False, True], truncated=[True, False])
    GeneralizedAdvantages(ConstantCritic([1.0, 10.0, 2.0, 100.0]), gamma=gamma, lmbda=lmbda)(data)
    advantage = data.get("advantage").squeeze(-1)[0]
    torch.testing.assert_close(advantage, torch.tensor([0.5 + gamma * 10.0 - 1.0, 1.0 - 2.0]))
    torch.testing.assert_close(data.get("value_target").squeeze(-1)[0], advantage + torch.tensor([1.0, 2.0]))
    torch.testing.assert_close(data.get("state_value").squeeze(-1)[0], torch.tensor([1.0, 2.0]))  # for value clipping


def test_without_truncation_bootstrap_a_time_limit_is_a_termination():
    data = rollout([0, 2], [1, 3], [0.5, 1.0], terminated=[False, True], truncated=[True, False])
    GeneralizedAdvantages(ConstantCritic([1.0, 10.0, 2.0, 100.0]), gamma=0.9, lmbda=0.9,
                          bootstrap_truncation=False)(data)
    torch.testing.assert_close(data.get("advantage").squeeze(-1)[0], torch.tensor([0.5 - 1.0, 1.0 - 2.0]))


def test_within_an_episode_the_advantage_is_the_lambda_sum_of_td_errors():
    gamma, lmbda = 0.9, 0.5
    values = [1.0, 2.0, 3.0, 4.0]
    data = rollout([0, 1, 2], [1, 2, 3], [1.0, 0.0, 2.0], terminated=[False, False, False],
                   truncated=[False, False, False])  # the rollout ends mid-episode: bootstrap from v̂(3)
    GeneralizedAdvantages(ConstantCritic(values), gamma=gamma, lmbda=lmbda)(data)
    deltas = [1.0 + gamma * 2 - 1, 0.0 + gamma * 3 - 2, 2.0 + gamma * 4 - 3]
    expected = [deltas[0] + gamma * lmbda * deltas[1] + (gamma * lmbda) ** 2 * deltas[2],
                deltas[1] + gamma * lmbda * deltas[2], deltas[2]]
    torch.testing.assert_close(data.get("advantage").squeeze(-1)[0], torch.tensor(expected))


def test_a_non_finite_reward_is_named():
    data = rollout([0], [1], [float("nan")], terminated=[True], truncated=[False])
    with pytest.raises(ValueError, match="rewards"):
        GeneralizedAdvantages(ConstantCritic([0.0, 0.0]), gamma=0.9, lmbda=0.9)(data)
    with pytest.raises(ValueError, match="lmbda"):
        GeneralizedAdvantages(ConstantCritic([0.0]), gamma=0.9, lmbda=1.5)


def test_the_clipped_objective_is_its_formula_on_hand_made_ratios():
    """π_θ(a|s) from a softmax table; the stored log-probabilities are set so that the ratios are the given r."""
    epsilon = 0.2
    actor = softmax_table_policy(2, 2)
    with torch.no_grad():
        actor.module[0].table.copy_(torch.tensor([[0.3, -0.2], [1.0, 0.0]]))
    observation = torch.tensor([0, 0, 1, 1, 0, 1])
    action = torch.tensor([0, 1, 0, 1, 1, 0])
    ratios = torch.tensor([0.5, 0.9, 1.0, 1.1, 1.5, 2.0])
    advantages = torch.tensor([1.0, -1.0, 2.0, 0.5, -2.0, 1.0])
    with torch.no_grad():
        log_pi = torch.log_softmax(actor.module[0].table, -1)[observation, action]
    batch = TensorDict({"observation": observation, "action": action, "action_log_prob": log_pi - ratios.log(),
                        "advantage": advantages.unsqueeze(-1), "value_target": torch.zeros(6, 1)}, [6])
    loss = ppo_loss(actor, ConstantCritic([0.0, 0.0]), clip_epsilon=epsilon, entropy_coeff=0.0,
                    normalize_advantage=False)
    loss.entropy_bonus = False
    out = loss(batch)
    expected = -torch.minimum(ratios * advantages, ratios.clamp(1 - epsilon, 1 + epsilon) * advantages).mean()
    torch.testing.assert_close(out.get("loss_objective"), expected)
    clipped = ((ratios - 1).abs() > epsilon).float().mean()
    torch.testing.assert_close(out.get("clip_fraction"), clipped)


def categorical_rollout(seed: int, n: int = 256):
    torch.manual_seed(seed)
    actor = mlp_categorical_policy(4, 3, hidden=(16, 16))
    critic = MLPQ(4, 1, (16,), activation="tanh", observation_key="observation", action_value_key="state_value")
    batch = TensorDict({"observation": torch.randn(n, 4)}, [n])
    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
        actor(batch)
    batch.set("advantage", torch.randn(n, 1))
    batch.set("value_target", torch.randn(n, 1))
    return actor, critic, batch


def test_the_ratio_is_one_before_the_first_step_and_the_epochs_count_their_steps():
    actor, critic, batch = categorical_rollout(0)
    loss = ppo_loss(actor, critic)
    optimizer = torch.optim.Adam([*actor.parameters(), *critic.parameters()], lr=3e-3)
    stats = optimize_epochs(batch, loss, optimizer, epochs=4, minibatch_size=64,
                            generator=torch.Generator().manual_seed(0))
    assert stats.gradient_steps == 4 * math.ceil(256 / 64)
    assert stats.first["kl_approx"] == pytest.approx(0.0, abs=1e-6) and stats.first["clip_fraction"] == 0.0
    assert stats.first["mean_ratio"] == pytest.approx(1.0, abs=1e-6)
    assert stats.means["kl_approx"] > 1e-5  # later mini-batches see a policy that has moved
    with torch.no_grad():
        after = loss(batch.copy())
    assert after.get("loss_objective") < stats.first["loss_objective"]  # the surrogate improved on the batch


def test_a2c_is_one_step_on_the_whole_batch():
    actor, critic, batch = categorical_rollout(1)
    optimizer = torch.optim.SGD([*actor.parameters(), *critic.parameters()], lr=0.1)
    stats = optimize_epochs(batch, a2c_loss(actor, critic), optimizer, epochs=1, minibatch_size=256,
                            max_grad_norm=None)
    assert stats.gradient_steps == 1 and set(stats.means) == {"loss_objective", "loss_critic"}
    log_prob = batch.get("action_log_prob")
    expected = -(batch.get("advantage").squeeze(-1) * log_prob).mean()  # before the step, π_θ = π_old
    assert stats.first["loss_objective"] == pytest.approx(float(expected), rel=1e-5)


@pytest.mark.parametrize("kwargs, name", [({"epochs": 0}, "epochs"), ({"minibatch_size": 0}, "minibatch_size"),
                                          ({"max_grad_norm": 0.0}, "max_grad_norm")])
def test_bad_epoch_arguments_are_named(kwargs, name):
    actor, critic, batch = categorical_rollout(0, n=8)
    optimizer = torch.optim.Adam(actor.parameters())
    with pytest.raises(ValueError, match=name):
        optimize_epochs(batch, ppo_loss(actor, critic), optimizer, **kwargs)


def test_bad_loss_arguments_are_named():
    actor, critic, _ = categorical_rollout(0, n=8)
    for kwargs, name in [({"clip_epsilon": 1.0}, "clip_epsilon"), ({"entropy_coeff": -1}, "entropy_coeff"),
                         ({"critic_coeff": -0.1}, "critic_coeff"), ({"clip_value": 0}, "clip_value")]:
        with pytest.raises(ValueError, match=name):
            ppo_loss(actor, critic, **kwargs)
