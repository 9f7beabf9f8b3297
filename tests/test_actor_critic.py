"""Actor-critic (S&B §13.5-13.6): ActorCriticLoss and ActorCriticTraces against the book's boxes computed by
hand, TorchRL's A2CLoss with its TD(0) estimator, and run_online_actor_critic on the random walk (a fixed
policy: the critic learns v_π) and the short corridor (Example 13.1: p(right) rises)."""

from __future__ import annotations

import math

import pytest
import torch
from fakes import RecordingBar
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictSequential
from torchrl.modules import ProbabilisticActor
from torchrl.objectives import A2CLoss, ValueEstimators

from components.envs import make_env, random_walk_model, short_corridor_model
from components.loops import EpisodeStats, play_episodes, run_online_actor_critic
from components.modules import QTable, VTable, policy_head, softmax_table_policy
from components.objectives import ActorCriticLoss, ActorCriticTraces, PolicyGradientLoss
from components.planning import policy_state_values, short_corridor_start_value

S, A = 4, 2
F64 = torch.float64


def tabular(n_runs, logits=None, values=None, n_states=S, n_actions=A, dtype=F64):
    """A softmax table policy and a VTable critic, ``[n_runs, S, A]`` and ``[n_runs, S]``."""
    actor = softmax_table_policy(n_states, n_actions, [n_runs], dtype=dtype)
    critic = VTable(n_states, batch_shape=[n_runs], dtype=dtype)
    with torch.no_grad():
        if logits is not None:
            policy_head(actor).table.copy_(logits)
        if values is not None:
            critic.table.copy_(values)
    return actor, critic


def transitions(observation, action, reward, next_observation, terminated, truncated, step_count=None):
    """A batch of single transitions ``[n_runs]`` as the online loop builds it."""
    terminated, truncated = torch.tensor(terminated), torch.tensor(truncated)
    data = {"observation": torch.tensor(observation), "action": torch.tensor(action),
            "next": {"observation": torch.tensor(next_observation), "reward": torch.tensor(reward, dtype=F64)[:, None],
                     "terminated": terminated[:, None], "truncated": truncated[:, None],
                     "done": (terminated | truncated)[:, None]}}
    if step_count is not None:
        data["step_count"] = torch.tensor(step_count)
    return TensorDict(data, batch_size=[len(observation)])


def box_update(logits, values, td, gamma, alpha_actor, alpha_critic, discount_steps=True):
    """The one-step actor-critic box (§13.5) run by run in Python: δ, w[S] += α^w δ, θ[S] += α^θ I δ (e_A − π(·|S))."""
    theta, w = logits.clone(), values.clone()
    for run in range(logits.shape[0]):
        s, a = td["observation"][run].item(), td["action"][run].item()
        s_next, r = td["next", "observation"][run].item(), td["next", "reward"][run, 0].item()
        bootstrap = 0.0 if td["next", "terminated"][run, 0] else values[run, s_next].item()
        delta = r + gamma * bootstrap - values[run, s].item()
        I = gamma ** td["step_count"][run].item() if discount_steps else 1.0
        pi = torch.softmax(logits[run, s], -1)
        w[run, s] += alpha_critic * delta
        theta[run, s] += alpha_actor * I * delta * (torch.nn.functional.one_hot(torch.tensor(a), A).to(F64) - pi)
    return theta, w


def hand_batch():
    """Three runs: an ordinary step (t = 2), a terminating step (t = 0: no bootstrap), a truncated step (t = 5:
    bootstrap from v̂(S'))."""
    return transitions([0, 2, 1], [1, 0, 1], [-1.0, 2.0, 0.5], [1, 3, 2], [False, True, False], [False, False, True],
                       step_count=[2, 0, 5])


def sgd_step(loss, actor, critic, td, alpha_actor, alpha_critic):
    optimizers = [torch.optim.SGD(actor.parameters(), lr=alpha_actor), torch.optim.SGD(critic.parameters(), lr=alpha_critic)]
    out = loss(td)
    for o in optimizers:
        o.zero_grad()
    (out["loss_actor"] + out["loss_value"]).backward()
    for o in optimizers:
        o.step()
    return out


# ----------------------------------------------------------------------------- the loss: the box of §13.5
@pytest.mark.parametrize("discount_steps", [True, False])
def test_one_sgd_step_is_the_books_one_step_actor_critic_update(discount_steps):
    torch.manual_seed(0)
    gamma, alpha_actor, alpha_critic = 0.9, 0.3, 0.2
    logits, values = torch.randn(3, S, A, dtype=F64), torch.randn(3, S, dtype=F64)
    values[1, 3] = 100.0  # the terminal state's entry: a bootstrap from it would show
    actor, critic = tabular(3, logits, values)
    td = hand_batch()
    loss = ActorCriticLoss(actor, critic, gamma=gamma, discount_steps=discount_steps)
    out = sgd_step(loss, actor, critic, td, alpha_actor, alpha_critic)
    theta, w = box_update(logits, values, td, gamma, alpha_actor, alpha_critic, discount_steps)
    torch.testing.assert_close(policy_head(actor).table.detach(), theta)
    torch.testing.assert_close(critic.table.detach(), w)
    # δ written as the advantage: run 1 terminated (no bootstrap), run 2 truncated (bootstraps)
    expected_delta = torch.tensor([-1.0 + gamma * values[0, 1] - values[0, 0], 2.0 - values[1, 2],
                                   0.5 + gamma * values[2, 2] - values[2, 1]], dtype=F64)
    torch.testing.assert_close(td["advantage"], expected_delta)
    torch.testing.assert_close(out["loss_value"], 0.5 * expected_delta.pow(2).sum())


def test_trajectories_give_the_sum_of_their_transitions():
    """[2, T] trajectories with a mask, t counted from the done flags, equal the same steps as one transition
    batch with step_count; the padded step (NaN reward) changes nothing."""
    torch.manual_seed(1)
    gamma = 0.8
    actor, critic = tabular(2, torch.randn(2, S, A, dtype=F64), torch.randn(2, S, dtype=F64))
    observation = torch.tensor([[0, 1, 2, 0], [1, 2, 0, 1]])
    next_observation = torch.tensor([[1, 2, 3, 0], [2, 3, 1, 3]])
    action = torch.tensor([[1, 0, 1, 0], [0, 1, 1, 0]])
    reward = torch.tensor([[1.0, -1.0, 2.0, float("nan")], [0.5, 1.0, -2.0, 3.0]], dtype=F64)
    terminated = torch.tensor([[False, False, True, False], [False, True, False, False]])
    truncated = torch.tensor([[False, False, False, False], [False, False, False, True]])
    mask = torch.tensor([[True, True, True, False], [True, True, True, True]])
    trajectory = TensorDict({
        "observation": observation, "action": action, "collector": {"mask": mask},
        "next": {"observation": next_observation, "reward": reward[..., None], "terminated": terminated[..., None],
                 "done": (terminated | truncated)[..., None]},
    }, batch_size=[2, 4])
    loss = ActorCriticLoss(actor, critic, gamma=gamma)
    ours = loss(trajectory)
    step_count = torch.tensor([[0, 1, 2, 0], [0, 1, 0, 1]])
    expected = {"loss_actor": 0.0, "loss_value": 0.0}
    for t in range(4):  # each time step as a batch of transitions [2], with its t and mask
        column = trajectory[:, t].clone()
        column.set("step_count", step_count[:, t])
        out = loss(column)
        for key in expected:
            expected[key] = expected[key] + out[key]
    torch.testing.assert_close(ours["loss_actor"], expected["loss_actor"])
    torch.testing.assert_close(ours["loss_value"], expected["loss_value"])
    assert trajectory["advantage"][0, 3] == 0


def test_runs_are_independent():
    torch.manual_seed(2)
    actor, critic = tabular(3, torch.randn(3, S, A, dtype=F64), torch.randn(3, S, dtype=F64))
    loss = ActorCriticLoss(actor, critic, gamma=0.9)

    def gradients(td):
        actor.zero_grad(), critic.zero_grad()
        out = loss(td)
        (out["loss_actor"] + out["loss_value"]).backward()
        return policy_head(actor).table.grad.clone(), critic.table.grad.clone()

    grad, value_grad = gradients(hand_batch())
    other = hand_batch()
    other["next", "reward"][1:] = torch.tensor([[7.0], [-3.0]], dtype=F64)
    other["action"][1:] = 1 - other["action"][1:]
    other["step_count"][2] = 0
    grad_other, value_grad_other = gradients(other)
    torch.testing.assert_close(grad_other[0], grad[0])
    torch.testing.assert_close(value_grad_other[0], value_grad[0])
    assert not torch.allclose(grad_other[1:], grad[1:])


# ----------------------------------------------------------------------------- traces: the box of §13.6
def test_traces_with_lambda_zero_are_the_one_step_loss_in_the_online_loop():
    """Same seed, env and episodes: the tables after 30 episodes per run agree to 1e-12 (float64), not to the
    bit: the loss's SGD step computes α·((Iδ)·∇ln π), the traces α·δ·(I·∇ln π), another rounding order.
    The episode returns are equal exactly: every run took the same actions."""
    def run(learner_factory):
        torch.manual_seed(3)
        env = make_env("short-corridor", batch_size=[8], seed=3)
        actor, critic = tabular(8)
        learner, optimizers = learner_factory(actor, critic)
        stats = run_online_actor_critic(env, actor, learner, optimizers, episodes=30)
        return policy_head(actor).table.detach(), critic.table.detach(), stats

    def one_step(actor, critic):
        return ActorCriticLoss(actor, critic, gamma=0.9), [torch.optim.SGD(actor.parameters(), lr=0.05),
                                                           torch.optim.SGD(critic.parameters(), lr=0.2)]

    def traces(actor, critic):
        return ActorCriticTraces(actor, critic, gamma=0.9, lmbda_actor=0.0, lmbda_critic=0.0, alpha_actor=0.05,
                                 alpha_critic=0.2), None

    theta, w, stats = run(one_step)
    theta_z, w_z, stats_z = run(traces)
    assert torch.equal(stats.returns, stats_z.returns) and torch.equal(stats.lengths, stats_z.lengths)
    assert not torch.equal(theta, torch.zeros_like(theta))
    torch.testing.assert_close(theta_z, theta, rtol=0, atol=1e-12)
    torch.testing.assert_close(w_z, w, rtol=0, atol=1e-12)


def test_traces_on_a_hand_built_episode_are_the_books_box():
    """A 3-step episode 0 → 1 → 2 → terminal (state 3) in two runs with different actions, rewards and λ."""
    torch.manual_seed(4)
    gamma, lam_actor, lam_critic, alpha_actor, alpha_critic = 0.9, 0.7, 0.5, 0.3, 0.2
    logits, values = torch.randn(2, S, A, dtype=F64), torch.randn(2, S, dtype=F64)
    actor, critic = tabular(2, logits, values)
    traces = ActorCriticTraces(actor, critic, gamma=gamma, lmbda_actor=lam_actor, lmbda_critic=lam_critic,
                               alpha_actor=alpha_actor, alpha_critic=alpha_critic)
    actions = [[1, 0], [0, 0], [1, 1]]
    rewards = [[-1.0, 0.5], [2.0, -1.0], [1.0, 3.0]]
    for t in range(3):
        td = transitions([t, t], actions[t], rewards[t], [t + 1, t + 1], [t == 2] * 2, [False] * 2, step_count=[t, t])
        traces.step(td)

    theta, w = logits.clone(), values.clone()  # the box, run by run, updating as it goes
    for run in range(2):
        z_theta, z_w, I = torch.zeros(S, A, dtype=F64), torch.zeros(S, dtype=F64), 1.0
        for t in range(3):
            s, a, r = t, actions[t][run], rewards[t][run]
            v_next = 0.0 if t == 2 else w[run, s + 1].item()
            delta = r + gamma * v_next - w[run, s].item()
            z_w = gamma * lam_critic * z_w + torch.nn.functional.one_hot(torch.tensor(s), S).to(F64)
            grad_log_pi = torch.zeros(S, A, dtype=F64)
            grad_log_pi[s] = torch.nn.functional.one_hot(torch.tensor(a), A).to(F64) - torch.softmax(theta[run, s], -1)
            z_theta = gamma * lam_actor * z_theta + I * grad_log_pi
            w[run] += alpha_critic * delta * z_w
            theta[run] += alpha_actor * delta * z_theta
            I *= gamma
    torch.testing.assert_close(critic.table.detach(), w)
    torch.testing.assert_close(policy_head(actor).table.detach(), theta)
    # and λ made a difference: the one-step box from the same start gives other tables
    assert not torch.allclose(w[:, 0], values[:, 0] + alpha_critic * (rewards[0][0] + gamma * values[:, 1] - values[:, 0]))


def test_traces_runs_are_independent_and_masked_runs_do_not_move():
    torch.manual_seed(5)
    logits, values = torch.randn(3, S, A, dtype=F64), torch.randn(3, S, dtype=F64)
    results = []
    for variant in range(2):
        actor, critic = tabular(3, logits, values)
        traces = ActorCriticTraces(actor, critic, gamma=0.9, lmbda_actor=0.8, lmbda_critic=0.8, alpha_actor=0.1,
                                   alpha_critic=0.1)
        for t in range(3):
            td = hand_batch()
            td["step_count"] += t
            if variant == 1:
                td["next", "reward"][1] += 5.0
                td["action"][1] = 1 - td["action"][1]
            td["collector", "mask"] = torch.tensor([True, True, False])
            traces.step(td)
        results.append((policy_head(actor).table.detach().clone(), critic.table.detach().clone()))
    (theta0, w0), (theta1, w1) = results
    torch.testing.assert_close(theta1[0], theta0[0])
    torch.testing.assert_close(w1[0], w0[0])
    assert not torch.allclose(w1[1], w0[1])
    torch.testing.assert_close(theta0[2], logits[2])  # the masked run
    torch.testing.assert_close(w0[2], values[2])


def test_traces_refuse_shared_parameters():
    actor = softmax_table_policy(S, A, [2])
    critic = TensorDictModule(lambda x: x, in_keys=["observation"], out_keys=["state_value"])
    critic.table = policy_head(actor).table  # a parameter of both
    with pytest.raises(ValueError, match="share parameters"):
        ActorCriticTraces(actor, critic, gamma=0.9, lmbda_actor=0.5, lmbda_critic=0.5, alpha_actor=0.1,
                          alpha_critic=0.1)


# ----------------------------------------------------------------------------- the critic learns v_π
@pytest.mark.parametrize("lmbda", [None, 0.6])
def test_critic_converges_to_v_pi_on_the_random_walk(lmbda):
    """Random walk (Example 6.2, values started at 0.5 as there), its one action (a fixed policy, α^θ = 0): the
    critic is TD(0) (or TD(λ) through the traces) and after 300 episodes its mean over 32 runs is within 0.05 of
    v_π = k/6 (from policy_state_values), from an initial error of up to 0.33. The tolerance: constant-α TD's
    mean keeps an O(α) bias, left states low and right states high (an independent NumPy TD(0) over 4000 runs
    gives −0.027 … +0.026 at α = 0.1, so about 0.013 at α^w = 0.05), plus the noise of a mean of 32 runs (standard
    error ≤ 0.013 here): 0.05 is that bias and about 3 standard errors."""
    torch.manual_seed(6)
    n_runs = 32
    env = make_env("random-walk-5", batch_size=[n_runs], seed=6)
    actor, critic = tabular(n_runs, values=torch.full((n_runs, 7), 0.5, dtype=F64), n_states=7, n_actions=1)
    if lmbda is None:
        learner = ActorCriticLoss(actor, critic, gamma=1.0)
        optimizers = [torch.optim.SGD(actor.parameters(), lr=0.0), torch.optim.SGD(critic.parameters(), lr=0.05)]
    else:
        learner = ActorCriticTraces(actor, critic, gamma=1.0, lmbda_actor=lmbda, lmbda_critic=lmbda, alpha_actor=0.0,
                                    alpha_critic=0.05)
        optimizers = None
    stats = run_online_actor_critic(env, actor, learner, optimizers, episodes=300)
    assert (stats.finished >= 300).all()
    v_pi = policy_state_values(random_walk_model(), torch.ones(7, 1, dtype=F64))
    torch.testing.assert_close(v_pi[1:6], torch.arange(1, 6, dtype=F64) / 6)
    error = critic.table.detach()[:, 1:6] - v_pi[1:6]
    assert error.mean(0).abs().max() < 0.05
    assert (error.pow(2).mean(-1).sqrt() < 0.25).all()  # and every run is near (Figure 6.2: RMS ≈ 0.05-0.15)


# ----------------------------------------------------------------------------- learning direction
def constant_state_actor(n_runs, p_right):
    """Example 13.1's agent cannot tell the states apart: one table row, read through a constant observation."""
    feature = TensorDictModule(lambda observation: torch.zeros_like(observation), in_keys=["observation"],
                               out_keys=["feature"])
    table = QTable(1, 2, batch_shape=[n_runs], observation_key="feature", out_key="logits", dtype=F64)
    with torch.no_grad():
        table.table[..., 1] = math.log(p_right / (1 - p_right))
    actor = ProbabilisticActor(TensorDictSequential(feature, table), in_keys=["logits"],
                               distribution_class=torch.distributions.Categorical, return_log_prob=True)
    return actor, table


@pytest.mark.parametrize("use_traces", [False, True])
def test_short_corridor_p_right_rises_from_0_1(use_traces):
    """At p = 0.1 the exact gradient of J(p) = v_start(p) is positive (J(0.11) > J(0.1); the maximum is at
    p ≈ 0.59). The actor sees one constant state, the critic (a VTable) the true state; with the critic started at
    v_π (so δ is an unbiased advantage, γ = 1), the expected actor-critic step is that gradient: over 64 runs
    p(right) rises (to about 0.24 on average after 8 episodes with these seeds; every run rose)."""
    assert short_corridor_start_value(0.11) > short_corridor_start_value(0.1)
    torch.manual_seed(7)
    n_runs = 64
    env = make_env("short-corridor", batch_size=[n_runs], seed=7)
    actor, table = constant_state_actor(n_runs, 0.1)
    critic = VTable(4, batch_shape=[n_runs], dtype=F64)
    pi = torch.tensor([[0.9, 0.1]] * 4, dtype=F64)
    with torch.no_grad():
        critic.table.copy_(policy_state_values(short_corridor_model(), pi))
    if use_traces:
        learner, optimizers = ActorCriticTraces(actor, critic, gamma=1.0, lmbda_actor=0.5, lmbda_critic=0.5,
                                                alpha_actor=2e-3, alpha_critic=0.01), None
    else:
        learner = ActorCriticLoss(actor, critic, gamma=1.0)
        optimizers = [torch.optim.SGD(table.parameters(), lr=2e-3), torch.optim.SGD(critic.parameters(), lr=0.01)]
    run_online_actor_critic(env, actor, learner, optimizers, episodes=8)
    after = torch.softmax(table.table.detach()[:, 0], -1)[:, 1]
    assert after.mean() > 0.15
    assert (after > 0.1).double().mean() > 0.9


# ----------------------------------------------------------------------------- TorchRL's A2CLoss
@pytest.mark.parametrize("gamma", [0.9, 1.0])
def test_actor_loss_equals_torchrl_a2c_with_td0(gamma):
    """Corridor episodes of several lengths, padded, some truncated by the time limit: TorchRL's TD(0) bootstraps
    at truncation as this loss does, so the actor terms agree (discount_steps=False, "mean"), and A2C's L2
    critic loss is twice loss_value."""
    torch.manual_seed(8)
    n_runs = 6
    env = make_env("short-corridor", batch_size=[n_runs], seed=8)
    actor, critic = tabular(n_runs, torch.randn(n_runs, S, A), torch.randn(n_runs, S), dtype=torch.float32)
    trajectory, mask = play_episodes(env, actor, max_steps=12)
    assert (~mask).any() and trajectory["next", "truncated"].any() and trajectory["next", "terminated"].any()
    ours = ActorCriticLoss(actor, critic, gamma=gamma, discount_steps=False, reduction="mean")
    theirs = A2CLoss(actor, critic, entropy_bonus=False, loss_critic_type="l2", functional=False)
    theirs.make_value_estimator(ValueEstimators.TD0, gamma=gamma, deactivate_vmap=True)
    our_out, their_out = ours(trajectory.clone()), theirs(trajectory.clone())
    torch.testing.assert_close(our_out["loss_actor"], their_out["loss_objective"])
    torch.testing.assert_close(2 * our_out["loss_value"], their_out["loss_critic"])
    # The book's I = γ^t is what TorchRL leaves out: with γ < 1 the two differ.
    booked = ActorCriticLoss(actor, critic, gamma=gamma, reduction="mean")
    assert torch.isclose(booked(trajectory.clone())["loss_actor"], their_out["loss_objective"]).item() == (gamma == 1.0)


# ----------------------------------------------------------------------------- the loop
def test_loop_records_episodes_reports_and_stops_learning_when_done():
    torch.manual_seed(9)
    env = make_env("short-corridor", batch_size=[3], seed=9)
    actor, critic = tabular(3)
    loss = ActorCriticLoss(actor, critic, gamma=0.9)
    seen = []

    class Spy(torch.nn.Module):
        tensor_keys = loss.tensor_keys

        def forward(self, td):
            seen.append(td.clone())
            return loss(td)

    ends, bar = [], RecordingBar()
    stats = run_online_actor_critic(env, actor, Spy(), torch.optim.SGD(critic.parameters(), lr=0.1), episodes=4,
                                    progress=bar, on_episode_end=ends.append)
    assert isinstance(stats, EpisodeStats) and stats.finished.min() >= 4 and bar.n == 4 and ends
    # I = γ^t: step_count counts from 0 in every episode of every run
    lengths = stats.lengths
    for run in range(3):
        counts = [td["step_count"][run].item() for td in seen if td["collector", "mask"][run]]
        expected = [t for n in lengths[run].tolist() for t in range(n)]
        assert counts == expected
    assert not seen[-1]["collector", "mask"].all()  # the early finishers were masked out at the end
    assert float(bar.postfix["return"]) == pytest.approx(stats.returns[:, -1].mean().item(), rel=1e-3)


def test_loop_refuses_wrong_arguments():
    env = make_env("short-corridor", batch_size=[2], seed=0)
    actor, critic = tabular(2)
    traces = ActorCriticTraces(actor, critic, gamma=0.9, lmbda_actor=0.5, lmbda_critic=0.5, alpha_actor=0.1,
                               alpha_critic=0.1)
    with pytest.raises(ValueError, match="optimizers=None"):
        run_online_actor_critic(env, actor, traces, torch.optim.SGD(critic.parameters(), lr=0.1), episodes=1)
    with pytest.raises(ValueError, match="needs optimizers"):
        run_online_actor_critic(env, actor, ActorCriticLoss(actor, critic, gamma=0.9), episodes=1)
    stats = run_online_actor_critic(env, actor, traces, episodes=1000, max_steps=5)
    assert stats.steps == 5


# ----------------------------------------------------------------------------- bad inputs
def test_a_non_finite_reward_is_refused():
    actor, critic = tabular(3)
    td = hand_batch()
    td["next", "reward"][1] = float("nan")
    with pytest.raises(ValueError, match=r"non-finite \('next', 'reward'\)"):
        ActorCriticLoss(actor, critic, gamma=0.9)(td)


def test_a_non_finite_bootstrap_is_refused_but_ignored_at_termination():
    values = torch.zeros(3, S, dtype=F64)
    values[1, 3] = float("nan")  # run 1's S' = 3 is terminal: not read
    actor, critic = tabular(3, values=values)
    loss = ActorCriticLoss(actor, critic, gamma=0.9)
    loss(hand_batch())
    with torch.no_grad():
        critic.table[2, 2] = float("inf")  # run 2's S' = 2, truncated: bootstrapped
    with pytest.raises(ValueError, match="non-finite 'state_value'"):
        loss(hand_batch())


def test_an_action_of_probability_zero_is_refused():
    logits = torch.zeros(3, S, A, dtype=F64)
    logits[2, 1, 1] = float("-inf")  # run 2 takes action 1 in state 1
    actor, critic = tabular(3, logits)
    td = hand_batch()
    with pytest.raises(ValueError, match=r"'action' taken at step \[2\] probability 0"):
        ActorCriticLoss(actor, critic, gamma=0.9)(td)
    td["collector", "mask"] = torch.tensor([True, True, False])
    ActorCriticLoss(actor, critic, gamma=0.9)(td)


def test_wrong_shapes_and_missing_keys_are_refused():
    actor, critic = tabular(3)
    loss = ActorCriticLoss(actor, critic, gamma=0.9)
    td = hand_batch()
    td["step_count"] = torch.zeros(3, 2, dtype=torch.long)
    with pytest.raises(ValueError, match=r"'step_count' must have shape \[3\]"):
        loss(td)
    td = hand_batch()
    td["step_count"] = torch.tensor([0.0, 1.0, 2.0])
    with pytest.raises(ValueError, match="integer step counts"):
        loss(td)
    with pytest.raises(ValueError, match="one dim.*'step_count'"):
        loss(hand_batch().exclude("step_count"))
    ActorCriticLoss(actor, critic, gamma=0.9, discount_steps=False)(hand_batch().exclude("step_count"))  # no I needed
    with pytest.raises(KeyError, match="'terminated'"):
        loss(hand_batch().exclude(("next", "terminated")))
    with pytest.raises(KeyError, match="observation"):
        loss(hand_batch().exclude(("next", "observation")))
    with pytest.raises(ValueError, match="needs a critic"):
        ActorCriticLoss(actor, None, gamma=0.9)
    with pytest.raises(ValueError, match="gamma"):
        ActorCriticLoss(actor, critic, gamma=1.5)
    traces = ActorCriticTraces(actor, critic, gamma=0.9, lmbda_actor=0.5, lmbda_critic=0.5, alpha_actor=0.1,
                               alpha_critic=0.1)
    two = hand_batch()[:2]
    with pytest.raises(ValueError, match=r"'observation' must have shape"):  # two transitions for three runs
        traces.step(two)


# ----------------------------------------------------------------------------- λ-return targets (forward view)
def _corridor_batch(seed=3, runs=8, max_steps=10):
    """Episodes of a random tabular softmax policy on the short corridor, some cut by the time limit, and a random
    V-table critic."""
    from components.loops import play_episodes
    from components.modules import softmax_table_policy

    torch.manual_seed(seed)
    env = make_env("short-corridor", batch_size=[runs], seed=seed, max_steps=max_steps)
    actor = softmax_table_policy(4, 2, [runs], init=torch.randn(runs, 4, 2))
    critic = VTable(4, batch_shape=[runs], init=torch.randn(runs, 4))
    trajectory, mask = play_episodes(env, actor, max_steps=max_steps)
    return actor, critic, trajectory, mask


def test_lambda_zero_is_the_one_step_loss_and_lambda_one_is_reinforce_with_a_baseline():
    actor, critic, trajectory, mask = _corridor_batch()
    one_step = ActorCriticLoss(actor, critic, gamma=0.9)(trajectory.clone())
    lambda_zero = ActorCriticLoss(actor, critic, gamma=0.9, lmbda=0.0)(trajectory.clone())
    for key in ("loss_actor", "loss_value"):
        torch.testing.assert_close(lambda_zero[key], one_step[key])
    terminated = trajectory["next", "terminated"].squeeze(-1)
    complete = (mask & terminated).any(-1)  # runs whose episode ended in the goal (no time-limit bootstrap)
    assert complete.any() and (~complete).any()
    reinforce = PolicyGradientLoss(actor, critic, gamma=0.9)
    lambda_one = ActorCriticLoss(actor, critic, gamma=0.9, lmbda=1.0)
    first, second = trajectory.clone(), trajectory.clone()
    reinforce(first), lambda_one(second)
    for key in ("value_target", "advantage"):  # equal on whole episodes; a cut one bootstraps only with λ-returns
        torch.testing.assert_close(second[key][complete], first[key][complete])
        assert not torch.allclose(second[key][~complete], first[key][~complete])


def test_lambda_return_advantages_are_gae():
    from components.functional import generalized_advantage_estimates

    actor, critic, trajectory, mask = _corridor_batch(seed=5)
    lam, gamma = 0.7, 0.95
    loss = ActorCriticLoss(actor, critic, gamma=gamma, lmbda=lam)
    out = trajectory.clone()
    loss(out)
    with torch.no_grad():
        values = critic(trajectory.select("observation").clone())["state_value"].reshape(mask.shape)
        next_values = critic(trajectory["next"].select("observation").clone())["state_value"].reshape(mask.shape)
    rewards = trajectory["next", "reward"].squeeze(-1)
    terminated = trajectory["next", "terminated"].squeeze(-1)
    done = trajectory["next", "done"].squeeze(-1) | ~mask
    gae = generalized_advantage_estimates(torch.where(mask, rewards, 0.0), values, next_values, terminated, done,
                                          gamma, lam)
    torch.testing.assert_close(out["advantage"], torch.where(mask, gae, 0.0))
    assert out["advantage"][mask].abs().sum() > 0


def test_lambda_needs_trajectories_and_a_lambda_in_the_unit_interval():
    actor, critic, trajectory, _ = _corridor_batch()
    with pytest.raises(ValueError, match="lmbda"):
        ActorCriticLoss(actor, critic, gamma=0.9, lmbda=1.5)
    step = trajectory[:, 0].clone()
    step["step_count"] = torch.zeros(step.batch_size, dtype=torch.long)
    with pytest.raises(ValueError, match="trajectories"):
        ActorCriticLoss(actor, critic, gamma=0.9, lmbda=0.5)(step)
