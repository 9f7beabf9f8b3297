"""Deep Q-learning parts: the Q-network heads and DeepQLoss.

* heads: shapes, the dueling identity, composition with the kit's ε-greedy actor and TorchRL's
  QValueModule, errors;
* DeepQLoss: its one-step joint targets against TorchRL's DQNLoss (plain and double); n-step, decoupled
  and Retrace / Q(λ) targets against slow loops written here from the papers' formulas; identities
  (Retrace with λ = 0 is one-step; Q(λ) over greedy actions is the max-bootstrapped λ-return); contracts:
  target parameters get no gradient and move only when TorchRL's updater steps, priorities and weights,
  masks, errors.
"""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictSequential
from torch import nn
from torchrl.data import Categorical
from torchrl.modules import QValueActor, QValueModule
from torchrl.objectives import DQNLoss, HardUpdate, SoftUpdate

from components.functional import lambda_returns
from components.modules import DecoupledQ, EpsilonGreedyActor, MLPQ, joint_action_value
from components.objectives import DeepQLoss

OBS, A, D, K = 4, 3, 2, 3


# ---------------------------------------------------------------------------------------------- heads
def test_heads_write_action_values_of_the_right_shape():
    obs = torch.randn(5, 7, OBS)
    joint = MLPQ(OBS, A, (16, 16))(TensorDict(observation=obs, batch_size=[5, 7]))
    assert joint["action_value"].shape == (5, 7, A)
    decoupled = DecoupledQ(OBS, D, K, (16,))(TensorDict(observation=obs, batch_size=[5, 7]))
    assert decoupled["action_value"].shape == (5, 7, D, K)


@pytest.mark.parametrize("head", [lambda: MLPQ(OBS, A, (8,), dueling=True), lambda: DecoupledQ(OBS, D, K, (8,), dueling=True)])
def test_dueling_heads_are_value_plus_mean_centred_advantage(head):
    torch.manual_seed(0)
    net = head()
    obs = torch.randn(6, OBS)
    q = net.action_values(obs)
    value = net.value(net.trunk(obs))  # V(s), [6, 1]
    # Q − mean_a Q = A − mean_a A, and mean_a Q = V  (Wang et al. 2016, eq. 9), per dimension
    expected = value.reshape(6, *([1] * (q.ndim - 1))).expand(*q.shape[:-1], 1).squeeze(-1)
    torch.testing.assert_close(q.mean(-1), expected)


def test_joint_action_value_of_a_decoupled_head_is_the_mean_over_dimensions():
    q = torch.randn(5, D, K)
    action = torch.randint(K, (5, D))
    expected = torch.stack([sum(q[i, d, action[i, d]] for d in range(D)) / D for i in range(5)])
    torch.testing.assert_close(joint_action_value(q, action, decoupled=True), expected)
    torch.testing.assert_close(joint_action_value(q[:, 0], action[:, 0], decoupled=False),
                               q[torch.arange(5), 0, action[:, 0]])
    with pytest.raises(ValueError, match="do not fit"):
        joint_action_value(q, action[:, 0], decoupled=True)


def test_decoupled_head_explores_each_dimension_with_the_epsilon_greedy_actor():
    net = DecoupledQ(OBS, D, K, (8,))
    actor = EpsilonGreedyActor(K, 0.2, generator=torch.Generator().manual_seed(0))
    out = TensorDictSequential(net, actor)(TensorDict(observation=torch.randn(500, OBS), batch_size=[500]))
    assert out["action"].shape == (500, D) and out["action_log_prob"].shape == (500, D)
    greedy = out["action_value"].argmax(-1)
    # each dimension is greedy with probability 1 − ε + ε/K = 0.8667, independently
    agreement = (out["action"] == greedy).float().mean(0)
    assert torch.all((agreement - (0.8 + 0.2 / K)).abs() < 0.05), agreement


def test_heads_work_with_torchrl_q_value_module():
    net = MLPQ(OBS, A, (8,))
    policy = TensorDictSequential(net, QValueModule(action_space="categorical", spec=Categorical(A)))
    out = policy(TensorDict(observation=torch.randn(4, OBS), batch_size=[4]))
    torch.testing.assert_close(out["action"], out["action_value"].argmax(-1))


@pytest.mark.parametrize("call, message", [
    (lambda: MLPQ(0, 3), "observation_dim"),
    (lambda: MLPQ(4, 0), "n_actions"),
    (lambda: MLPQ(4, 3, ()), "hidden"),
    (lambda: MLPQ(4, 3, activation="gelu2"), "activation"),
    (lambda: DecoupledQ(4, 2, bins=0), "bins"),
    (lambda: MLPQ(4, 3, (8,)).action_values(torch.zeros(2, 5)), "expects observations"),
])
def test_heads_reject_bad_arguments(call, message):
    with pytest.raises(ValueError, match=message):
        call()


# ---------------------------------------------------------------------------------------------- data
def _batch(B, T, *, decoupled=False, seed=0, done_at=None, terminated_at=None):
    g = torch.Generator().manual_seed(seed)
    action = torch.randint(K if decoupled else A, (B, T, D) if decoupled else (B, T), generator=g)
    log_prob = -torch.rand(action.shape, generator=g) - 0.1
    done = torch.zeros(B, T, 1, dtype=torch.bool)
    terminated = torch.zeros(B, T, 1, dtype=torch.bool)
    if done_at is not None:
        done[:, done_at] = True
    if terminated_at is not None:
        done[:, terminated_at] = True
        terminated[:, terminated_at] = True
    return TensorDict(
        observation=torch.randn(B, T, OBS, generator=g), action=action, action_log_prob=log_prob,
        next=TensorDict(observation=torch.randn(B, T, OBS, generator=g), reward=torch.randn(B, T, 1, generator=g),
                        done=done, terminated=terminated, batch_size=[B, T]),
        batch_size=[B, T])


def _perturbed_target(loss):
    """Make w⁻ differ from w, so tests can tell which network a value came from."""
    with torch.no_grad():
        for p in loss.target_value_network_params.values(True, True):
            p.add_(0.3 * torch.randn_like(p))


def _q(net, obs, params):
    with params.to_module(net):
        return net.action_values(obs)


# ---------------------------------------------------------------------------------------------- loss
@pytest.mark.parametrize("double", [False, True])
def test_one_step_joint_targets_equal_torchrls_dqn_loss(double):
    torch.manual_seed(0)
    net = MLPQ(OBS, A, (16, 16))
    ours = DeepQLoss(net, gamma=0.9, double=double)
    torchrl_net = QValueActor(nn.Sequential(net.trunk, net.advantage), in_keys=["observation"], spec=Categorical(A))
    theirs = DQNLoss(torchrl_net, action_space="categorical", double_dqn=double, delay_value=True)
    theirs.make_value_estimator(gamma=0.9)
    # same online weights; give both the same (perturbed) target weights
    _perturbed_target(ours)
    with torch.no_grad():
        for (name, p), q in zip(theirs.target_value_network_params.items(True, True),
                                ours.target_value_network_params.values(True, True)):
            p.copy_(q)
    batch = _batch(32, 1, terminated_at=None)
    batch["next", "terminated"][:5] = True
    batch["next", "done"][:5] = True
    flat = batch.squeeze(-1).clone()
    ours(batch)
    theirs(flat)
    # DQNLoss writes (Q − y)² as its priority, DeepQLoss |Q − y|
    torch.testing.assert_close(batch["td_error"].squeeze(-1) ** 2, flat["td_error"].reshape(32), rtol=1e-5, atol=1e-6)


def test_n_step_targets_match_a_loop_with_the_target_network():
    torch.manual_seed(1)
    net = MLPQ(OBS, A, (16,))
    gamma, n = 0.9, 3
    loss = DeepQLoss(net, gamma=gamma, n_steps=n, double=True)
    _perturbed_target(loss)
    batch = _batch(4, 6, seed=2)
    batch["next", "terminated"][0, 2] = batch["next", "done"][0, 2] = True  # termination mid-slice
    batch["next", "done"][1, 1] = True                                       # truncation mid-slice
    target = loss.targets(batch)
    next_obs = batch["next", "observation"]
    online = _q(net, next_obs, loss.value_network_params.data)
    behind = _q(net, next_obs, loss.target_value_network_params)
    bootstrap = behind.gather(-1, online.argmax(-1, keepdim=True)).squeeze(-1)  # Q⁻(s', argmax Q(s'))
    r = batch["next", "reward"].squeeze(-1)
    term, done = batch["next", "terminated"].squeeze(-1), batch["next", "done"].squeeze(-1)
    for b in range(4):
        for t in range(6):
            g, k = 0.0, t
            while True:
                g += gamma ** (k - t) * r[b, k]
                if term[b, k]:
                    break
                if done[b, k] or k == 5 or k == t + n - 1:
                    g += gamma ** (k - t + 1) * bootstrap[b, k]
                    break
                k += 1
            torch.testing.assert_close(target[b, t], g, rtol=1e-5, atol=1e-5)


def test_decoupled_targets_bootstrap_from_the_mean_of_per_dimension_values():
    torch.manual_seed(3)
    net = DecoupledQ(OBS, D, K, (16,))
    gamma = 0.95
    loss = DeepQLoss(net, gamma=gamma, double=True)
    _perturbed_target(loss)
    batch = _batch(8, 1, decoupled=True, seed=4)
    target = loss.targets(batch)
    next_obs = batch["next", "observation"]
    online = _q(net, next_obs, loss.value_network_params.data)      # [8, 1, D, K]
    behind = _q(net, next_obs, loss.target_value_network_params)
    for b in range(8):
        value = sum(behind[b, 0, d, online[b, 0, d].argmax()] for d in range(D)) / D   # DecQN eq. 4
        expected = batch["next", "reward"][b, 0, 0] + gamma * value
        torch.testing.assert_close(target[b, 0], expected, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("decoupled", [False, True])
def test_retrace_matches_its_definition_and_lambda_zero_is_one_step(decoupled):
    torch.manual_seed(5)
    net = DecoupledQ(OBS, D, K, (16,)) if decoupled else MLPQ(OBS, A, (16,))
    gamma, lmbda, T = 0.9, 0.8, 5
    loss = DeepQLoss(net, gamma=gamma, correction="retrace", lmbda=lmbda, double=True)
    _perturbed_target(loss)
    batch = _batch(3, T, decoupled=decoupled, seed=6)
    # make some actions greedy (c > 0) for the online network
    with torch.no_grad():
        greedy = _q(net, batch["observation"], loss.value_network_params.data).argmax(-1)
    batch["action"][:, ::2] = greedy[:, ::2]
    target = loss.targets(batch)
    obs, next_obs = batch["observation"], batch["next", "observation"]
    online_next = _q(net, next_obs, loss.value_network_params.data)
    behind_next = _q(net, next_obs, loss.target_value_network_params)
    behind = _q(net, obs, loss.target_value_network_params)
    a = batch["action"]
    v_next = joint_action_value(behind_next, online_next.argmax(-1), decoupled=decoupled)
    q_taken = joint_action_value(behind, a, decoupled=decoupled)
    is_greedy = greedy == a
    mu = batch["action_log_prob"]
    if decoupled:
        is_greedy, mu = is_greedy.all(-1), mu.sum(-1)
    # c = λ min(1, π/μ) with the greedy π: λ min(1, 1/μ) = λ where greedy, 0 elsewhere
    c = torch.where(is_greedy, lmbda * torch.clamp(1.0 / mu.exp(), max=1.0), torch.zeros(()))
    r = batch["next", "reward"].squeeze(-1)
    # Munos et al.: y_t = Q⁻(s_t,a_t) + Σ_k γ^{k−t} (Π_{i=t+1..k} c_i) δ_k, δ_k = r_k + γ V̄(s_{k+1}) − Q⁻(s_k, a_k)
    delta = r + gamma * v_next - q_taken
    for b in range(3):
        for t in range(T):
            y, weight = q_taken[b, t], 1.0
            for k in range(t, T):
                if k > t:
                    weight = weight * gamma * c[b, k]
                y = y + weight * delta[b, k]
            torch.testing.assert_close(target[b, t], y, rtol=1e-4, atol=1e-4)
    one_step = DeepQLoss(net, gamma=gamma, correction="retrace", lmbda=0.0)
    one_step.target_value_network_params.update_(loss.target_value_network_params)
    torch.testing.assert_close(one_step.targets(batch), r + gamma * v_next, rtol=1e-5, atol=1e-5)


def test_q_lambda_over_greedy_actions_is_the_max_bootstrapped_lambda_return():
    torch.manual_seed(7)
    net = MLPQ(OBS, A, (16,))
    gamma, lmbda, T = 0.9, 0.7, 6
    loss = DeepQLoss(net, gamma=gamma, correction="q_lambda", lmbda=lmbda, double=False, delay_value=False)
    batch = _batch(2, T, seed=8)
    batch["next", "observation"][:, :-1] = batch["observation"][:, 1:]  # a real trajectory: s_{t+1} follows s_t
    with torch.no_grad():
        batch["action"] = net.action_values(batch["observation"]).argmax(-1)  # every action greedy
        v_next = net.action_values(batch["next", "observation"]).amax(-1)
    expected = lambda_returns(batch["next", "reward"].squeeze(-1), v_next, batch["next", "terminated"].squeeze(-1),
                              batch["next", "done"].squeeze(-1), gamma, lmbda)
    torch.testing.assert_close(loss.targets(batch), expected, rtol=1e-5, atol=1e-5)


def test_only_online_parameters_get_gradients_and_the_target_moves_only_when_the_updater_steps():
    torch.manual_seed(9)
    loss = DeepQLoss(MLPQ(OBS, A, (16,)), gamma=0.9, n_steps=2)
    updater = HardUpdate(loss, value_network_update_interval=2)
    optimizer = torch.optim.SGD(loss.parameters(), lr=0.1)
    target_before = loss.target_value_network_params.clone()
    online_before = loss.value_network_params.clone()
    out = loss(_batch(8, 3))
    out["loss_td"].backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in loss.value_network_params.values(True, True))
    assert all(not p.requires_grad or p.grad is None for p in loss.target_value_network_params.values(True, True))
    optimizer.step()
    assert not torch.allclose(loss.value_network_params["advantage", "weight"], online_before["advantage", "weight"])
    torch.testing.assert_close(loss.target_value_network_params.to_dict(), target_before.to_dict())
    updater.step()  # 1 of 2: no copy yet
    torch.testing.assert_close(loss.target_value_network_params.to_dict(), target_before.to_dict())
    updater.step()  # 2 of 2: w⁻ ← w
    torch.testing.assert_close(loss.target_value_network_params["advantage", "weight"],
                               loss.value_network_params["advantage", "weight"].data)
    soft = SoftUpdate(loss, tau=0.5)
    with torch.no_grad():
        loss.value_network_params["advantage", "weight"].add_(1.0)
    before = loss.target_value_network_params["advantage", "weight"].clone()
    soft.step()  # w⁻ ← (1 − τ) w⁻ + τ w
    torch.testing.assert_close(loss.target_value_network_params["advantage", "weight"], before + 0.5)


def test_priorities_weights_and_masks():
    torch.manual_seed(10)
    loss = DeepQLoss(MLPQ(OBS, A, (16,)), gamma=0.9)
    batch = _batch(6, 2)
    out = loss(batch)
    torch.testing.assert_close(batch["td_error"], out["td_error"].abs())
    per_step = 0.5 * out["td_error"] ** 2
    torch.testing.assert_close(out["loss_td"], per_step.mean())
    weighted = batch.clone()
    weighted["priority_weight"] = torch.arange(6.0)[:, None].expand(6, 2)  # importance weights of a prioritized sample
    torch.testing.assert_close(loss(weighted)["loss_td"], (per_step * torch.arange(6.0)[:, None]).mean())
    masked = batch.clone()
    masked["update_mask"] = torch.tensor([[True, False]] * 6)
    out_masked = loss(masked)
    torch.testing.assert_close(out_masked["loss_td"], per_step[:, 0].sum() / 6)
    assert (out_masked["td_error"][:, 1] == 0).all()
    huber = DeepQLoss(MLPQ(OBS, A, (16,)), gamma=0.9, loss_function="smooth_l1")
    huber.value_network_params.update_(loss.value_network_params)
    huber.target_value_network_params.update_(loss.target_value_network_params)
    delta = out["td_error"]
    expected = torch.where(delta.abs() < 1, 0.5 * delta ** 2, delta.abs() - 0.5).mean()
    torch.testing.assert_close(huber(batch.clone())["loss_td"], expected)


@pytest.mark.parametrize("kwargs, message", [
    (dict(correction="vtrace"), "correction"),
    (dict(correction="retrace", n_steps=3), "exclude each other"),
    (dict(n_steps=0), "n_steps"),
    (dict(gamma=1.5), "gamma"),
    (dict(lmbda=-0.1), "lmbda"),
    (dict(loss_function="l1"), "loss_function"),
])
def test_loss_rejects_bad_arguments(kwargs, message):
    with pytest.raises(ValueError, match=message):
        DeepQLoss(MLPQ(OBS, A, (8,)), **kwargs)


def test_loss_names_missing_keys():
    loss = DeepQLoss(MLPQ(OBS, A, (8,)), correction="retrace")
    batch = _batch(2, 3)
    del batch["action_log_prob"]
    with pytest.raises(KeyError, match="action_log_prob"):
        loss(batch)
    with pytest.raises(ValueError, match="time dimension"):
        loss(_batch(1, 1)[0, 0])
