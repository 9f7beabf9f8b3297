"""REINFORCE (S&B §13.3-13.4): PolicyGradientLoss against the formula and the book's box, TorchRL's
ReinforceLoss, and the episodic loop on the short corridor (Example 13.1)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from fakes import RecordingBar
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictSequential
from torchrl.modules import ProbabilisticActor
from torchrl.objectives import ReinforceLoss, ValueEstimators

from components.envs import make_env
from components.loops import EpisodeStats, play_episodes, run_episodic_policy_gradient
from components.modules import QTable, VTable
from components.objectives import PolicyGradientLoss, episode_step_index

S, A = 3, 2


def softmax_actor(n_runs, n_states=S, n_actions=A, logits=None, out_key="logits"):
    """A tabular softmax policy π(a|s) ∝ exp θ[run, s, a]: a QTable writing ``logits`` in a ProbabilisticActor."""
    table = QTable(n_states, n_actions, batch_shape=[n_runs], out_key=out_key)
    if logits is not None:
        with torch.no_grad():
            table.table.copy_(logits)
    actor = ProbabilisticActor(table, in_keys=[out_key], distribution_class=torch.distributions.Categorical,
                               return_log_prob=True)
    return actor, table


def hand_trajectory():
    """Two runs, T = 4. Run 0: one 3-step episode, then a padded step (huge reward, masked out).
    Run 1: two 2-step episodes (the γ^t exponent restarts at the second)."""
    observation = torch.tensor([[0, 1, 2, 1], [2, 0, 1, 1]])
    action = torch.tensor([[1, 0, 1, 0], [0, 0, 1, 1]])
    reward = torch.tensor([[1.0, -2.0, 3.0, 1e6], [0.5, 2.0, -1.0, 4.0]])
    done = torch.tensor([[False, False, True, False], [False, True, False, True]])
    mask = torch.tensor([[True, True, True, False], [True, True, True, True]])
    td = TensorDict({
        "observation": observation, "action": action,
        "next": {"reward": reward.unsqueeze(-1), "done": done.unsqueeze(-1)},
        "collector": {"mask": mask},
    }, batch_size=[2, 4])
    return td, observation, action, reward, done, mask


def hand_loss(logits, values, observation, action, reward, done, mask, gamma, discount_steps, reduction):
    """The formula, step by step in Python: −Σ_t w_t γ^t (G_t − b(S_t)) ln π(A_t|S_t) and Σ_t w_t ½ (G_t − v̂)²."""
    log_pi = torch.log_softmax(logits, -1)
    actor_terms, value_terms = [], []
    for run in range(2):
        T = int(mask[run].sum())
        starts = [0] + [t + 1 for t in range(T - 1) if done[run, t]]
        for t in range(T):
            end = next(k for k in range(t, T) if done[run, k] or k == T - 1)
            G = sum(gamma ** (k - t) * reward[run, k].item() for k in range(t, end + 1))
            t_in_episode = t - max(s for s in starts if s <= t)
            s, a = observation[run, t].item(), action[run, t].item()
            b = 0.0 if values is None else values[run, s].item()
            factor = gamma ** t_in_episode if discount_steps else 1.0
            actor_terms.append(-factor * (G - b) * log_pi[run, s, a].item())
            value_terms.append(0.5 * (G - b) ** 2)
    reduce = sum if reduction == "sum" else (lambda x: sum(x) / len(x))
    return reduce(actor_terms), reduce(value_terms)


@pytest.mark.parametrize("discount_steps", [True, False])
@pytest.mark.parametrize("baseline", [False, True])
@pytest.mark.parametrize("reduction", ["sum", "mean"])
def test_loss_equals_the_formula_by_hand(discount_steps, baseline, reduction):
    torch.manual_seed(0)
    gamma = 0.9
    logits = torch.randn(2, S, A)
    actor, _ = softmax_actor(2, logits=logits)
    critic, values = None, None
    if baseline:
        values = torch.randn(2, S)
        critic = VTable(S, batch_shape=[2])
        with torch.no_grad():
            critic.table.copy_(values)
    loss = PolicyGradientLoss(actor, critic, gamma=gamma, discount_steps=discount_steps, reduction=reduction)
    td, *data = hand_trajectory()
    out = loss(td)
    expected_actor, expected_value = hand_loss(logits, values, *data, gamma, discount_steps, reduction)
    assert out["loss_actor"].item() == pytest.approx(expected_actor, rel=1e-5)
    if baseline:
        assert out["loss_value"].item() == pytest.approx(expected_value, rel=1e-5)
    else:
        assert "loss_value" not in out.keys()
    assert td["advantage"][0, 3] == 0 and td["value_target"][0, 3] == 0  # the padded step


def test_padding_changes_nothing_and_step_index_restarts_per_episode():
    torch.manual_seed(1)
    actor, _ = softmax_actor(2, logits=torch.randn(2, S, A))
    loss = PolicyGradientLoss(actor, gamma=0.9)
    td, *_ = hand_trajectory()
    before = loss(td.clone())["loss_actor"]
    td["next", "reward"][0, 3] = float("nan")  # a padded step may hold anything
    td["action"][0, 3] = 1
    assert loss(td)["loss_actor"].item() == pytest.approx(before.item())
    done = torch.tensor([[False, False, True, False], [False, True, False, True]])
    mask = torch.tensor([[True, True, True, False], [False, True, True, True]])
    assert episode_step_index(done, mask).tolist() == [[0, 1, 2, 0], [0, 0, 0, 1]]


def test_one_sgd_step_is_the_books_reinforce_update():
    """θ ← θ + α Σ_t γ^t G_t ∇ ln π(A_t|S_t), with ∇_θ(s,·) ln π(a|s) = e_a − π(·|s) (softmax in table entries)."""
    torch.manual_seed(2)
    gamma, alpha = 0.8, 0.1
    logits = torch.randn(2, S, A)
    actor, table = softmax_actor(2, logits=logits)
    loss = PolicyGradientLoss(actor, gamma=gamma)  # discount_steps=True, reduction="sum": the box
    td, observation, action, reward, done, mask = hand_trajectory()
    optimizer = torch.optim.SGD(table.parameters(), lr=alpha)
    optimizer.zero_grad()
    loss(td)["loss_actor"].backward()
    optimizer.step()

    expected = logits.clone()
    pi = torch.softmax(logits, -1)
    for run in range(2):
        T, t0 = int(mask[run].sum()), 0
        for t in range(T):
            end = next(k for k in range(t, T) if done[run, k] or k == T - 1)
            G = sum(gamma ** (k - t) * reward[run, k].item() for k in range(t, end + 1))
            s, a = observation[run, t].item(), action[run, t].item()
            grad_log_pi = torch.nn.functional.one_hot(torch.tensor(a), A).float() - pi[run, s]
            expected[run, s] += alpha * gamma ** (t - t0) * G * grad_log_pi
            if done[run, t]:
                t0 = t + 1
    torch.testing.assert_close(table.table.detach(), expected)


def test_runs_are_independent():
    torch.manual_seed(3)
    actor, table = softmax_actor(2, logits=torch.randn(2, S, A))
    critic = VTable(S, batch_shape=[2])
    loss = PolicyGradientLoss(actor, critic, gamma=0.9)

    def gradients(td):
        table.zero_grad(), critic.zero_grad()
        out = loss(td)
        (out["loss_actor"] + out["loss_value"]).backward()
        return table.table.grad.clone(), critic.table.grad.clone()

    td, *_ = hand_trajectory()
    grad, value_grad = gradients(td.clone())
    other = td.clone()
    other["next", "reward"][1] = torch.tensor([[9.0], [-7.0], [5.0], [3.0]])
    other["action"][1] = 1 - other["action"][1]
    other["collector", "mask"][1, 2:] = False
    grad_other, value_grad_other = gradients(other)
    torch.testing.assert_close(grad_other[0], grad[0])
    torch.testing.assert_close(value_grad_other[0], value_grad[0])
    assert not torch.allclose(grad_other[1], grad[1])


# ----------------------------------------------------------------------------- TorchRL's ReinforceLoss
def corridor_episodes(n_runs=6, seed=0):
    torch.manual_seed(seed)
    env = make_env("short-corridor", batch_size=[n_runs], seed=seed)
    actor, _ = softmax_actor(n_runs, n_states=4, logits=torch.randn(n_runs, 4, 2))
    critic = VTable(4, batch_shape=[n_runs])
    with torch.no_grad():
        critic.table.normal_()
    trajectory, mask = play_episodes(env, actor, max_steps=200)
    return actor, critic, trajectory, mask


@pytest.mark.parametrize("gamma", [0.9, 1.0])
def test_actor_loss_equals_torchrl_reinforce_with_td1(gamma):
    actor, critic, trajectory, mask = corridor_episodes()
    assert (~mask).any() and mask[:, 0].all()  # episodes of several lengths, padded
    ours = PolicyGradientLoss(actor, critic, gamma=gamma, discount_steps=False, reduction="mean")
    theirs = ReinforceLoss(actor, critic, functional=False)
    # TorchRL vmaps the critic over time by default; the VTable's index check (.item()) cannot be vmapped.
    theirs.make_value_estimator(ValueEstimators.TD1, gamma=gamma, deactivate_vmap=True)
    our_loss = ours(trajectory.clone())["loss_actor"]
    their_loss = theirs(trajectory.clone())["loss_actor"]
    torch.testing.assert_close(our_loss, their_loss)
    # The book's γ^t factor is what TorchRL leaves out: with γ < 1 the two differ.
    booked = PolicyGradientLoss(actor, critic, gamma=gamma, discount_steps=True, reduction="mean")
    assert torch.isclose(booked(trajectory.clone())["loss_actor"], their_loss).item() == (gamma == 1.0)


# ----------------------------------------------------------------------------- the episodic loop
def constant_feature_actor(n_runs, p_right):
    """Example 13.1's agent cannot tell the states apart: one table row (a constant feature) for every state."""
    feature = TensorDictModule(lambda observation: torch.zeros_like(observation), in_keys=["observation"],
                               out_keys=["feature"])
    table = QTable(1, 2, batch_shape=[n_runs], observation_key="feature", out_key="logits")
    with torch.no_grad():
        table.table[..., 1] = math.log(p_right / (1 - p_right))
    actor = ProbabilisticActor(TensorDictSequential(feature, table), in_keys=["logits"],
                               distribution_class=torch.distributions.Categorical, return_log_prob=True)
    return actor, table


def p_right(table):
    return torch.softmax(table.table.detach()[:, 0], -1)[:, 1]


def test_play_episodes_gives_exactly_one_episode_per_run():
    env = make_env("short-corridor", batch_size=[8], seed=4)
    actor, _ = constant_feature_actor(8, p_right=0.5)
    trajectory, mask = play_episodes(env, actor, max_steps=1000)
    done = trajectory["next", "done"].squeeze(-1)
    lengths = mask.sum(-1)
    for run in range(8):
        n = int(lengths[run])
        assert mask[run, :n].all() and not mask[run, n:].any()  # one block from the start
        assert done[run, n - 1] and not done[run, : n - 1].any()  # ends with done, no done before
        assert trajectory["next", "terminated"][run, n - 1].item()  # the goal, not a cut
        assert trajectory["next", "observation"][run, n - 1].item() == 3
    assert int(lengths.max()) == mask.shape[-1]  # the rollout stopped when the last run finished
    assert not trajectory["action_log_prob"].requires_grad


def test_play_episodes_cuts_at_max_steps_and_marks_truncated():
    env = make_env("short-corridor", batch_size=[16], seed=5)
    actor, _ = constant_feature_actor(16, p_right=0.05)  # episodes of ~100 steps on average
    trajectory, mask = play_episodes(env, actor, max_steps=3)
    assert mask.shape[-1] == 3 and mask.all()  # reaching G takes at least 3 steps: no run is done earlier
    cut = ~trajectory["next", "terminated"][:, -1, 0]
    assert cut.any()
    assert trajectory["next", "truncated"][:, -1, 0].tolist() == cut.tolist()
    assert trajectory["next", "done"][:, -1, 0].all()


class SpyLoss(torch.nn.Module):
    """Records the trajectories a loss receives."""

    def __init__(self, loss):
        super().__init__()
        self.loss, self.seen = loss, []

    def forward(self, td):
        out = self.loss(td)
        self.seen.append(td.clone())
        return out


def test_episodic_loop_records_the_masked_episodes_and_improves_the_short_corridor():
    """From p(right) = 0.1, J(p) rises with p (its maximum is at p ≈ 0.59, Example 13.1), so REINFORCE's
    expected step increases p(right); with 64 runs the mean over runs does, and most runs' p does."""
    P = np.array([[0.1, -0.1, 0], [-0.1, 1, -0.9], [0, -0.9, 1]])  # v = -1 + P_π v at p = 0.1, as equations
    slope = np.linalg.solve(P, -np.ones(3))[0]
    P2 = np.array([[0.11, -0.11, 0], [-0.11, 1, -0.89], [0, -0.89, 1]])
    assert np.linalg.solve(P2, -np.ones(3))[0] > slope  # J(0.11) > J(0.1): the right direction is up

    torch.manual_seed(6)
    n_runs, episodes = 64, 4
    env = make_env("short-corridor", batch_size=[n_runs], seed=6)
    actor, table = constant_feature_actor(n_runs, p_right=0.1)
    spy = SpyLoss(PolicyGradientLoss(actor, gamma=1.0))
    ends = []
    stats = run_episodic_policy_gradient(env, actor, spy, torch.optim.SGD(table.parameters(), lr=2e-3),
                                         episodes=episodes, max_steps=1000, on_episode_end=ends.append)
    assert isinstance(stats, EpisodeStats) and len(ends) == episodes
    assert stats.finished.tolist() == [episodes] * n_runs
    for k, trajectory in enumerate(spy.seen):
        mask = trajectory["collector", "mask"]
        rewards = trajectory["next", "reward"].squeeze(-1)
        torch.testing.assert_close(stats.returns[:, k], torch.where(mask, rewards, 0.0).sum(-1).double())
        assert stats.lengths[:, k].tolist() == mask.sum(-1).tolist()
    after = p_right(table)
    assert after.mean() > 0.13
    assert (after > 0.1).float().mean() > 0.7


def test_loop_steps_every_optimizer_with_its_own_step_size():
    torch.manual_seed(7)
    n_runs = 4
    env = make_env("short-corridor", batch_size=[n_runs], seed=7)
    actor, table = constant_feature_actor(n_runs, p_right=0.5)
    critic = VTable(4, batch_shape=[n_runs])
    loss = PolicyGradientLoss(actor, critic, gamma=1.0)
    optimizers = [torch.optim.SGD(table.parameters(), lr=1e-3), torch.optim.SGD(critic.parameters(), lr=0.01)]
    spy = SpyLoss(loss)
    run_episodic_policy_gradient(env, actor, spy, optimizers, episodes=1, max_steps=1000)
    trajectory = spy.seen[0]
    # w ← w + α^w Σ_t (G_t − v̂(S_t)) at each visited S_t (v̂ = 0 before the update)
    expected = torch.zeros(n_runs, 4)
    mask, G = trajectory["collector", "mask"], trajectory["value_target"]
    for run in range(n_runs):
        for t in range(int(mask[run].sum())):
            expected[run, trajectory["observation"][run, t]] += 0.01 * G[run, t]
    torch.testing.assert_close(critic.table.detach(), expected)
    assert not torch.equal(table.table.detach()[:, 0, 0], table.table.detach()[:, 0, 1])


# ----------------------------------------------------------------------------- bad inputs
def test_an_action_of_probability_zero_is_refused():
    logits = torch.zeros(2, S, A)
    logits[0, 1, 0] = float("-inf")  # run 0 never takes action 0 in state 1; the trajectory does (t = 1)
    actor, _ = softmax_actor(2, logits=logits)
    loss = PolicyGradientLoss(actor, gamma=0.9)
    td, *_ = hand_trajectory()
    with pytest.raises(ValueError, match=r"'action' taken at step \[0, 1\] probability 0"):
        loss(td)
    td["collector", "mask"][0, 1:] = False  # the impossible step masked out: no error
    loss(td)


def test_a_stored_log_prob_of_minus_infinity_is_refused():
    actor, _ = softmax_actor(2)
    td, *_ = hand_trajectory()
    log_prob = torch.full((2, 4), -0.7)
    log_prob[1, 2] = float("-inf")
    td["action_log_prob"] = log_prob
    with pytest.raises(ValueError, match="'action_log_prob'.*−inf"):
        PolicyGradientLoss(actor)(td)


def test_a_non_finite_reward_is_refused():
    actor, _ = softmax_actor(2)
    td, *_ = hand_trajectory()
    td["next", "reward"][1, 1] = float("inf")
    with pytest.raises(ValueError, match=r"non-finite \('next', 'reward'\)"):
        PolicyGradientLoss(actor)(td)


def test_an_empty_episode_is_refused():
    actor, _ = softmax_actor(2)
    td, *_ = hand_trajectory()
    td["collector", "mask"][1] = False
    with pytest.raises(ValueError, match=r"empty episode.*\('collector', 'mask'\).*\[\[1\]\]"):
        PolicyGradientLoss(actor)(td)


def test_bad_settings_are_refused():
    actor, _ = softmax_actor(2)
    with pytest.raises(ValueError, match="reduction"):
        PolicyGradientLoss(actor, reduction="none")
    with pytest.raises(ValueError, match="gamma"):
        PolicyGradientLoss(actor, gamma=1.5)
    with pytest.raises(ValueError, match="get_dist"):
        PolicyGradientLoss(QTable(S, A))
    td, *_ = hand_trajectory()
    with pytest.raises(KeyError, match="'action'"):
        PolicyGradientLoss(actor)(td.exclude("action"))


def test_loop_advances_the_progress_bar_once_per_batch_of_episodes():
    env = make_env("short-corridor", batch_size=[3], seed=8)
    actor, table = constant_feature_actor(3, p_right=0.5)
    bar = RecordingBar()
    optimizer = torch.optim.SGD(table.parameters(), lr=0.0)
    stats = run_episodic_policy_gradient(env, actor, PolicyGradientLoss(actor), optimizer, episodes=3, max_steps=100,
                                         progress=bar)
    assert bar.n == 3
    assert float(bar.postfix["return"]) == pytest.approx(stats.returns[:, -1].mean().item(), rel=1e-3)


def test_keys_can_be_renamed():
    actor, _ = softmax_actor(2, logits=torch.randn(2, S, A))
    td, *_ = hand_trajectory()
    expected = PolicyGradientLoss(actor, gamma=0.9)(td.clone())["loss_actor"]
    renamed = td.rename_key_(("collector", "mask"), "valid").rename_key_(("next", "reward"), ("next", "r"))
    loss = PolicyGradientLoss(actor, gamma=0.9)
    loss.set_keys(mask="valid", reward="r", advantage="delta")
    torch.testing.assert_close(loss(renamed)["loss_actor"], expected)
    assert "delta" in renamed.keys()
