"""Policies for policy gradients (components/modules/policies.py): closed forms, independence of runs,
deterministic actions, sampling frequencies, bounds and bad inputs."""

from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type

from components.checks import IndexRangeError
from components.modules import (ActionFeatureLogits, LinearQ, MLPQ, QTable, action_feature_softmax_policy,
                                gaussian_policy, mlp_categorical_policy, policy_entropy, policy_head,
                                policy_probabilities, softmax_linear_policy, softmax_table_policy)

RUNS, S, A, F = 3, 5, 4, 6


def _gen(seed):
    return torch.Generator().manual_seed(seed)


def _randomise(actor, seed=0):
    """Random parameters (the factories start at a uniform policy, where every closed form is trivial)."""
    g = _gen(seed)
    with torch.no_grad():
        for p in actor.parameters():
            p.copy_(torch.randn(p.shape, generator=g, dtype=p.dtype))
    return actor


# --------------------------------------------------------------------------- softmax policies: closed forms
def _table_case():
    actor = _randomise(softmax_table_policy(S, A, [RUNS]))
    obs = torch.tensor([[0, 4], [2, 2], [3, 1]])  # a trajectory [runs, T]
    theta = policy_head(actor).table
    h = torch.stack([theta[r, obs[r]] for r in range(RUNS)])  # by hand: h(s, a) = θ[run, s, a]
    return actor, TensorDict(observation=obs, batch_size=[RUNS]), h


def _linear_case(sparse=False):
    actor = _randomise(softmax_linear_policy(F, A, [RUNS], sparse=sparse))
    W = policy_head(actor).weight
    if sparse:  # two active tiles per state
        idx = torch.tensor([[[0, 3], [1, 5]], [[2, 4], [0, 1]], [[5, 5], [3, 2]]])
        h = torch.stack([torch.stack([W[r, idx[r, t]].sum(0) for t in range(2)]) for r in range(RUNS)])
        return actor, TensorDict(features=idx, batch_size=[RUNS]), h
    phi = torch.randn(RUNS, 2, F, generator=_gen(5))
    h = torch.einsum("rtf,rfa->rta", phi, W)
    return actor, TensorDict(features=phi, batch_size=[RUNS]), h


def _action_feature_case():
    actor = _randomise(action_feature_softmax_policy(F, A, [RUNS]))
    theta = policy_head(actor).theta
    x = torch.randn(RUNS, 2, A, F, generator=_gen(6))
    h = torch.einsum("rtaf,rf->rta", x, theta)  # h(s, a) = θᵀ x(s, a)
    return actor, TensorDict(action_features=x, batch_size=[RUNS]), h


def _mlp_case():
    torch.manual_seed(0)
    actor = mlp_categorical_policy(4, 2, hidden=(8,))
    obs = torch.randn(7, 4, generator=_gen(7))
    net = policy_head(actor)
    h = net.advantage(net.trunk(obs))  # the network's outputs, read around the actor
    return actor, TensorDict(observation=obs, batch_size=[7]), h


CASES = {"table": _table_case, "linear": _linear_case, "linear-sparse": lambda: _linear_case(True),
         "action-features": _action_feature_case, "mlp": _mlp_case}


@pytest.mark.parametrize("case", CASES)
def test_softmax_log_prob_and_entropy_match_the_closed_forms(case):
    actor, td, h = CASES[case]()
    out = actor(td.copy())
    assert set(out.keys()) >= {"action", "action_log_prob", "logits"}
    action = out["action"]
    assert action.dtype == torch.int64 and action.shape == h.shape[:-1]
    log_pi = h - h.logsumexp(-1, keepdim=True)  # log π = h − logsumexp h (eq. 13.2)
    expected = log_pi.gather(-1, action.unsqueeze(-1)).squeeze(-1)
    torch.testing.assert_close(out["action_log_prob"], expected)
    pi = log_pi.exp()
    torch.testing.assert_close(policy_entropy(actor, td), -(pi * log_pi).sum(-1))
    torch.testing.assert_close(policy_probabilities(actor, td), pi)
    torch.testing.assert_close(actor.get_dist(out).log_prob(action), expected)  # re-scored from the stored action


def test_table_probabilities_of_every_state_are_the_softmax_of_the_table():
    actor = _randomise(softmax_table_policy(S, A, [RUNS]))
    probs = policy_probabilities(actor)
    assert probs.shape == (RUNS, S, A)
    torch.testing.assert_close(probs, torch.softmax(policy_head(actor).table, -1))


def test_initial_preferences_are_configurable():
    init = torch.tensor([0.0, 1.0, 2.0, 3.0])  # broadcast over runs and states
    actor = softmax_table_policy(S, A, [RUNS], init=init)
    torch.testing.assert_close(policy_probabilities(actor), torch.softmax(init, 0).expand(RUNS, S, A))
    assert torch.allclose(policy_probabilities(softmax_table_policy(S, A, [RUNS], init=2.0)), torch.tensor(1 / A))


def test_short_corridor_action_features_equal_a_linear_policy_over_one_constant_feature():
    """Example 13.1: x(s, right) = [1, 0], x(s, left) = [0, 1] (left = 0, right = 1 as in the kit's task)."""
    theta = torch.tensor([[0.3, -0.4], [2.0, 1.0]])  # two runs
    book = action_feature_softmax_policy(2, 2, [2], init=theta)
    x = torch.tensor([[0.0, 1.0], [1.0, 0.0]])  # rows: left, right
    p_book = policy_probabilities(book, x.expand(2, 2, 2))
    torch.testing.assert_close(p_book[:, 1], torch.softmax(theta, -1)[:, 0])  # p(right) = softmax(θ)_right
    # (a) with one constant feature: W[0, left] = θ_left, W[0, right] = θ_right
    linear = softmax_linear_policy(1, 2, [2], init=torch.stack([theta[:, 1], theta[:, 0]], -1).unsqueeze(1))
    torch.testing.assert_close(policy_probabilities(linear, torch.ones(2, 1)), p_book)


# --------------------------------------------------------------------------- independent runs
@pytest.mark.parametrize("case", ["table", "linear", "linear-sparse", "action-features"])
def test_runs_are_independent(case):
    actor, td, _ = CASES[case]()
    before = policy_probabilities(actor, td)[0].detach().clone()
    with torch.no_grad():
        for p in actor.parameters():
            p[1:] += torch.randn(p[1:].shape, generator=_gen(11))  # change every run but run 0 (not by a constant:
            # that would shift every preference equally and leave the softmax as it was)
    after = policy_probabilities(actor, td)
    torch.testing.assert_close(after[0], before)
    assert not torch.allclose(after[1], policy_probabilities(CASES[case]()[0], td)[1])  # run 1 did change
    actor.zero_grad()
    actor(td.copy())["action_log_prob"][0].sum().backward()
    for p in actor.parameters():
        assert p.grad[0].abs().sum() > 0
        assert p.grad[1:].abs().sum() == 0


def test_the_table_gradient_of_a_log_prob_is_the_softmax_score_at_the_row_read():
    actor = _randomise(softmax_table_policy(S, A, [RUNS]))
    td = actor(TensorDict(observation=torch.tensor([2, 0, 4]), batch_size=[RUNS]))
    td["action_log_prob"].sum().backward()
    table = policy_head(actor).table
    for r, s in enumerate([2, 0, 4]):
        score = -torch.softmax(table[r, s].detach(), -1)  # ∂ ln π(a|s)/∂θ[s, b] = 1[a = b] − π(b|s)
        score[td["action"][r]] += 1
        torch.testing.assert_close(table.grad[r, s], score)
        others = torch.ones(S, dtype=torch.bool)
        others[s] = False
        assert (table.grad[r, others] == 0).all()


@pytest.mark.parametrize("std", ["parameter", "state"])
def test_gaussian_runs_are_independent(std):
    actor = _randomise(gaussian_policy(F, 2, [RUNS], std=std))
    td = TensorDict(features=torch.randn(RUNS, F, generator=_gen(1)), batch_size=[RUNS])
    loc0, scale0 = (v[0].detach().clone() for v in (actor(td.copy())["loc"], actor(td.copy())["scale"]))
    with torch.no_grad():
        for p in actor.parameters():
            p[1:] += 1.0
    out = actor(td.copy())
    torch.testing.assert_close(out["loc"][0], loc0)
    torch.testing.assert_close(out["scale"][0], scale0)
    actor.zero_grad()
    out["action_log_prob"][0].backward()
    for p in actor.parameters():
        assert p.grad[0].abs().sum() > 0 and p.grad[1:].abs().sum() == 0


def test_an_mlp_gaussian_per_run_is_each_runs_own_network():
    """runs=n: run i's loc, scale and log-density are those of a one-network policy holding run i's weights, on
    observations [n, *extra, obs]; run i's loss reaches only run i's slice of every parameter."""
    torch.manual_seed(0)
    low, high = torch.tensor([-1.0, 0.0]), torch.tensor([1.0, 4.0])
    actor = _randomise(gaussian_policy(4, 2, network="mlp", runs=RUNS, hidden=(8, 8), low=low, high=high))
    head = policy_head(actor)
    assert head.log_std.shape == (RUNS, 2)
    obs = torch.randn(RUNS, 5, 4, generator=_gen(2))
    td = actor(TensorDict(observation=obs, batch_size=[RUNS, 5]))
    assert td["loc"].shape == td["scale"].shape == td["action"].shape == (RUNS, 5, 2)
    assert td["action_log_prob"].shape == (RUNS, 5)
    stacked = dict(head.mean.networks.params.flatten_keys(".").items())
    for i in range(RUNS):
        alone = gaussian_policy(4, 2, network="mlp", hidden=(8, 8), low=low, high=high)
        weights = {"module.0.log_std": head.log_std[i]}
        for layer, name in (("0", "trunk.0"), ("2", "trunk.2"), ("4", "advantage")):
            for kind in ("weight", "bias"):
                weights[f"module.0.mean.{name}.{kind}"] = stacked[f"{layer}.{kind}"][i]
        alone.load_state_dict(weights)
        mine = alone(TensorDict(observation=obs[i], action=td["action"][i], batch_size=[5]))
        torch.testing.assert_close(td["loc"][i], mine["loc"])
        torch.testing.assert_close(td["scale"][i], mine["scale"])
        torch.testing.assert_close(actor.get_dist(td).log_prob(td["action"])[i],
                                   alone.get_dist(mine).log_prob(td["action"][i]), rtol=1e-5, atol=1e-5)
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            torch.testing.assert_close(actor(td.copy())["action"][i], alone(mine.copy())["action"])
    for i in range(RUNS):
        actor.zero_grad()
        actor.get_dist(td).log_prob(td["action"])[i].sum().backward()
        for name, p in actor.named_parameters():
            others = [j for j in range(RUNS) if j != i]
            assert p.grad[i].abs().sum() > 0, name
            assert p.grad[others].abs().sum() == 0, name


# --------------------------------------------------------------------------- Gaussian policies
def test_unbounded_gaussian_log_prob_and_entropy_are_those_of_a_normal():
    actor = _randomise(gaussian_policy(F, 2, [RUNS]))
    phi = torch.randn(RUNS, 5, F, generator=_gen(2))  # a trajectory [runs, T, F]
    td = actor(TensorDict(features=phi, batch_size=[RUNS]))
    head = policy_head(actor)
    mu = torch.einsum("rtf,rfd->rtd", phi, head.mean.weight)
    sigma = head.log_std.exp().unsqueeze(1).expand_as(mu)
    torch.testing.assert_close(td["loc"], mu)
    torch.testing.assert_close(td["scale"], sigma)
    a = td["action"]
    assert a.shape == (RUNS, 5, 2) and td["action_log_prob"].shape == (RUNS, 5)
    closed = (-(a - mu) ** 2 / (2 * sigma**2) - sigma.log() - 0.5 * math.log(2 * math.pi)).sum(-1)  # eq. 13.19
    torch.testing.assert_close(td["action_log_prob"], closed)
    torch.testing.assert_close(policy_entropy(actor, td), (0.5 * torch.log(2 * math.pi * math.e * sigma**2)).sum(-1))


def test_state_dependent_std_is_std_init_times_exp_of_a_linear_function():
    actor = gaussian_policy(F, 2, [RUNS], std="state", std_init=0.7)
    phi = torch.randn(RUNS, F, generator=_gen(3))
    torch.testing.assert_close(actor(TensorDict(features=phi, batch_size=[RUNS]))["scale"], torch.full((RUNS, 2), 0.7))
    _randomise(actor)
    w_sigma = policy_head(actor).log_std_head.weight
    expected = 0.7 * torch.einsum("rf,rfd->rd", phi, w_sigma).exp()  # eq. 13.20
    torch.testing.assert_close(actor(TensorDict(features=phi, batch_size=[RUNS]))["scale"], expected)


def test_mlp_gaussian_std_starts_at_std_init_in_both_std_modes():
    torch.manual_seed(0)
    obs = torch.randn(6, 3, generator=_gen(4))
    for std in ("parameter", "state"):
        actor = gaussian_policy(3, 2, network="mlp", std=std, std_init=0.3, hidden=(8,))
        td = actor(TensorDict(observation=obs, batch_size=[6]))
        assert td["loc"].shape == td["scale"].shape == td["action"].shape == (6, 2)
        torch.testing.assert_close(td["scale"], torch.full((6, 2), 0.3))


def test_the_gaussian_log_prob_carries_the_score_function_gradient():
    """REINFORCE needs ∇_μ ln π(a|s) = (a − μ)/σ² · φ at the action taken; a reparameterised draw gives 0."""
    actor = _randomise(gaussian_policy(F, 1, [RUNS]))
    phi = torch.randn(RUNS, F, generator=_gen(8))
    td = actor(TensorDict(features=phi, batch_size=[RUNS]))
    assert not td["action"].requires_grad
    td["action_log_prob"].sum().backward()
    head = policy_head(actor)
    mu, sigma, a = td["loc"].detach(), td["scale"].detach(), td["action"]
    torch.testing.assert_close(head.mean.weight.grad, phi.unsqueeze(-1) * ((a - mu) / sigma**2).unsqueeze(1))
    reparameterized = gaussian_policy(F, 1, [RUNS], reparameterize=True)
    assert reparameterized(TensorDict(features=phi, batch_size=[RUNS]))["action"].requires_grad


def test_bounded_gaussian_stores_the_log_prob_of_the_action_sent_and_stays_in_bounds():
    low, high = torch.tensor([-2.0, 0.0]), torch.tensor([1.0, 3.0])
    actor = gaussian_policy(1, 2, [4000], low=low, high=high, std_init=0.5, init=torch.tensor([[2.0, -1.0]]))
    td = actor(TensorDict(features=torch.ones(4000, 1), batch_size=[4000]))
    a = td["action"]
    spec = actor.spec["action"]
    assert spec.is_in(a) and ((a > low) & (a < high)).all()
    torch.testing.assert_close(actor.get_dist(td).log_prob(a), td["action_log_prob"], rtol=1e-4, atol=1e-4)
    # closed form: u = atanh((a − c)/r) ~ N(μ, σ²), log π(a) = log N(u) − Σ log(r (1 − tanh² u))
    c, r = (high + low) / 2, (high - low) / 2
    u = torch.atanh((a - c) / r)
    normal = torch.distributions.Normal(td["loc"], td["scale"])
    closed = (normal.log_prob(u) - torch.log(r * (1 - torch.tanh(u) ** 2))).sum(-1)
    torch.testing.assert_close(td["action_log_prob"], closed, rtol=1e-3, atol=1e-3)
    # a density of the action: it integrates to 1 over the box (grid over one run's box)
    grid = [torch.linspace(float(lo) + 1e-4, float(hi) - 1e-4, 800) for lo, hi in zip(low, high)]
    mesh = torch.stack(torch.meshgrid(*grid, indexing="ij"), -1)
    one = gaussian_policy(1, 2, low=low, high=high, std_init=0.5, init=torch.tensor([[2.0, -1.0]]))
    dist = one.get_dist(one(TensorDict(features=torch.ones(1), batch_size=[])))
    cell = (grid[0][1] - grid[0][0]) * (grid[1][1] - grid[1][0])
    assert (dist.log_prob(mesh).exp().sum() * cell).item() == pytest.approx(1.0, abs=0.02)


def test_bounded_gaussian_entropy_is_estimated_from_samples():
    """With a small σ, tanh is nearly linear over the draws: H ≈ H(N(μ, σ²)) + log(r (1 − tanh² μ))."""
    torch.manual_seed(0)
    actor = gaussian_policy(1, 1, low=-1.0, high=1.0, std_init=0.05, init=0.3)
    td = TensorDict(features=torch.ones(1), batch_size=[])
    expected = 0.5 * math.log(2 * math.pi * math.e * 0.05**2) + math.log(1 - math.tanh(0.3) ** 2)
    entropy = policy_entropy(actor, td, num_samples=4000)
    assert entropy.item() == pytest.approx(expected, abs=0.01)
    entropy.backward()  # differentiable (pathwise): d/dlog σ of the estimate ≈ 1
    assert policy_head(actor).log_std.grad.item() == pytest.approx(1.0, abs=0.05)


# --------------------------------------------------------------------------- deterministic actions
def test_deterministic_exploration_takes_the_argmax_and_the_mean():
    table = _randomise(softmax_table_policy(S, A, [RUNS]))
    obs = torch.tensor([1, 3, 0])
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        action = table(TensorDict(observation=obs, batch_size=[RUNS]))["action"]
    theta = policy_head(table).table
    assert action.tolist() == [int(theta[r, obs[r]].argmax()) for r in range(RUNS)]

    mlp_actor, td, h = _mlp_case()
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        assert mlp_actor(td)["action"].tolist() == h.argmax(-1).tolist()

    gauss = _randomise(gaussian_policy(F, 2, [RUNS]))
    features = TensorDict(features=torch.randn(RUNS, F, generator=_gen(9)), batch_size=[RUNS])
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        td = gauss(features.copy())
    torch.testing.assert_close(td["action"], td["loc"])

    low, high = torch.tensor([-2.0, 0.0]), torch.tensor([1.0, 3.0])
    bounded = _randomise(gaussian_policy(F, 2, [RUNS], low=low, high=high))
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        td = bounded(features.copy())
    torch.testing.assert_close(td["action"], (high + low) / 2 + (high - low) / 2 * td["loc"].tanh())


# --------------------------------------------------------------------------- sampling
def test_sampled_action_frequencies_match_the_probabilities():
    torch.manual_seed(0)
    n = 20_000
    actor = softmax_table_policy(2, 3, init=torch.tensor([[0.0, 1.0, 2.0], [0.0, 0.0, 0.0]]))
    action = actor(TensorDict(observation=torch.zeros(n, dtype=torch.long), batch_size=[n]))["action"]
    p = torch.softmax(torch.tensor([0.0, 1.0, 2.0]), 0)
    frequency = torch.bincount(action, minlength=3) / n
    assert ((frequency - p).abs() <= 4 * (p * (1 - p) / n).sqrt()).all(), (frequency, p)


def test_gaussian_samples_have_the_policy_mean_and_std():
    torch.manual_seed(0)
    n = 20_000
    actor = gaussian_policy(1, 1, [n], std_init=0.5, init=1.5)
    a = actor(TensorDict(features=torch.ones(n, 1), batch_size=[n]))["action"]
    assert abs(a.mean().item() - 1.5) <= 4 * 0.5 / math.sqrt(n)
    assert abs(a.std().item() - 0.5) <= 4 * 0.5 / math.sqrt(2 * n)


# --------------------------------------------------------------------------- heads and bad input
def test_the_heads_are_the_kits_and_an_optimizer_reaches_them():
    assert isinstance(policy_head(softmax_table_policy(S, A, [RUNS])), QTable)
    assert isinstance(policy_head(softmax_linear_policy(F, A, [RUNS])), LinearQ)
    assert isinstance(policy_head(action_feature_softmax_policy(F, A, [RUNS])), ActionFeatureLogits)
    assert isinstance(policy_head(mlp_categorical_policy(4, 2)), MLPQ)
    actor = softmax_table_policy(S, A, [RUNS])
    optimizer = torch.optim.SGD(actor.parameters(), lr=0.5)
    (-actor(TensorDict(observation=torch.tensor([0, 1, 2]), batch_size=[RUNS]))["action_log_prob"].sum()).backward()
    optimizer.step()
    assert policy_head(actor).table.abs().sum() > 0


def test_bad_inputs_are_refused_with_the_key_or_parameter_named():
    table = softmax_table_policy(S, A, [RUNS])
    with pytest.raises(IndexRangeError, match="'observation'.*\\[0, 4\\]"):
        table(TensorDict(observation=torch.tensor([0, 5, 1]), batch_size=[RUNS]))
    with pytest.raises(ValueError, match="'observation' must hold integer"):
        table(TensorDict(observation=torch.tensor([0.0, 1.0, 2.0]), batch_size=[RUNS]))
    with pytest.raises(ValueError, match=f"'features' must have {F} features"):
        softmax_linear_policy(F, A, [RUNS])(TensorDict(features=torch.zeros(RUNS, F + 1), batch_size=[RUNS]))
    with pytest.raises(ValueError, match="'features' must have 6 features"):
        gaussian_policy(F, 1, [RUNS])(TensorDict(features=torch.zeros(RUNS, 2), batch_size=[RUNS]))
    with pytest.raises(ValueError, match="'action_features' must have 4 actions"):
        action_feature_softmax_policy(F, A, [RUNS])(TensorDict(action_features=torch.zeros(RUNS, 3, F),
                                                               batch_size=[RUNS]))
    with pytest.raises(ValueError, match="'action_features' must have shape"):
        action_feature_softmax_policy(F, A, [RUNS])(TensorDict(action_features=torch.zeros(RUNS, F),
                                                               batch_size=[RUNS]))
    with pytest.raises(ValueError, match="'observation'"):
        mlp_categorical_policy(4, 2)(TensorDict(observation=torch.zeros(3, 5), batch_size=[3]))
    for std_init in (0.0, -1.0, float("nan")):
        with pytest.raises(ValueError, match="std_init"):
            gaussian_policy(F, 1, std_init=std_init)
    with pytest.raises(ValueError, match="low and high must be given together"):
        gaussian_policy(F, 1, low=-1.0)
    with pytest.raises(ValueError, match="low must be < high"):
        gaussian_policy(F, 1, low=1.0, high=1.0)
    with pytest.raises(ValueError, match="high must be a number or have one entry per action dimension \\(2\\)"):
        gaussian_policy(F, 2, low=-1.0, high=[1.0, 2.0, 3.0])
    with pytest.raises(ValueError, match="std must be one of"):
        gaussian_policy(F, 1, std="learned")
    with pytest.raises(ValueError, match="batch_shape must be \\(\\) for network='mlp'"):
        gaussian_policy(4, 1, [RUNS], network="mlp")
    with pytest.raises(ValueError, match="runs is for network='mlp'"):
        gaussian_policy(4, 1, network="linear", runs=RUNS)
    with pytest.raises(ValueError, match="runs needs std='parameter'"):
        gaussian_policy(4, 1, network="mlp", std="state", runs=RUNS)
    with pytest.raises(ValueError, match="runs must be an integer >= 1"):
        gaussian_policy(4, 1, network="mlp", runs=0)
    with pytest.raises(ValueError, match="'observation' of shape \\[n_runs=3"):
        gaussian_policy(4, 1, network="mlp", runs=RUNS)(TensorDict(observation=torch.zeros(2, 4), batch_size=[2]))
    with pytest.raises(ValueError, match="inputs are required"):
        policy_probabilities(softmax_linear_policy(F, A, [RUNS]))
