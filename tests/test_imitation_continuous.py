"""Imitation learning with continuous actions (components.imitation): Gaussian behaviour cloning by likelihood and
by the mean action's squared error, DAgger with a continuous expert, and CheckpointExpert on a ppo run."""

from __future__ import annotations

import copy
import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules.distributions import TanhNormal

from components.envs import make_env
from components.imitation import (BC_OBJECTIVES, TANH_LABEL_MARGIN, BehaviourCloningLoss, CallableExpert,
                                  CheckpointExpert, TabularExpert, fit_behaviour_cloning, run_dagger)
from components.modules import gaussian_policy, mlp_categorical_policy, policy_head
from components.planning import value_iteration

RUNS, N, F, D = 2, 6, 3, 2
LOW, HIGH = torch.tensor([-1.0, 0.0]), torch.tensor([1.0, 4.0])


def _gen(seed):
    return torch.Generator().manual_seed(seed)


def _randomise(actor, seed=0):
    with torch.no_grad():
        g = _gen(seed)
        for p in actor.parameters():
            p.copy_(0.5 * torch.randn(p.shape, generator=g, dtype=p.dtype))
    return actor


def _linear_case(bounded, dtype=torch.float32):
    """A linear Gaussian learner [RUNS] with random weights, features [RUNS, N, F] and labels [RUNS, N, D] inside
    the bounds; returns the actor, the data, μ [RUNS, N, D] and σ [RUNS, 1, D] by hand."""
    bounds = dict(low=LOW, high=HIGH) if bounded else {}
    actor = _randomise(gaussian_policy(F, D, [RUNS], dtype=dtype, **bounds))
    features = torch.randn(RUNS, N, F, generator=_gen(1), dtype=dtype)
    labels = (LOW + (HIGH - LOW) * torch.rand(RUNS, N, D, generator=_gen(2))).to(dtype)
    head = policy_head(actor)
    mu = torch.einsum("rnf,rfd->rnd", features, head.mean.weight.detach())
    sigma = head.log_std.detach().exp().unsqueeze(1)
    return actor, TensorDict(features=features, action=labels, batch_size=[RUNS, N]), mu, sigma


def _per_run_mean(per_sample):
    """The loss's reduction: the mean over the samples (last dim), summed over the runs."""
    return per_sample.mean(-1).sum()


# --------------------------------------------------------------------------- the two objectives, by hand
def test_likelihood_of_an_unbounded_gaussian_is_the_normal_log_density():
    actor, data, mu, sigma = _linear_case(bounded=False)
    a = data["action"]
    log_density = (-0.5 * ((a - mu) / sigma) ** 2 - sigma.log() - 0.5 * math.log(2 * math.pi)).sum(-1)
    loss = BehaviourCloningLoss(actor)(data)["loss_bc"]
    torch.testing.assert_close(loss, _per_run_mean(-log_density))
    assert loss.shape == ()


def test_likelihood_of_a_bounded_gaussian_is_torchrls_tanh_normal_log_prob():
    actor, data, mu, sigma = _linear_case(bounded=True)
    log_prob = TanhNormal(mu, sigma.expand_as(mu), low=LOW, high=HIGH).log_prob(data["action"])
    torch.testing.assert_close(BehaviourCloningLoss(actor, "likelihood")(data)["loss_bc"], _per_run_mean(-log_prob))
    # and TorchRL's density is the closed form: u* = atanh((a* − c)/r), ln N(u*; μ, σ²) − Σ ln(r (1 − tanh² u*))
    c, r = (HIGH + LOW) / 2, (HIGH - LOW) / 2
    u = torch.atanh((data["action"] - c) / r)
    closed = (torch.distributions.Normal(mu, sigma).log_prob(u) - torch.log(r * (1 - torch.tanh(u) ** 2))).sum(-1)
    torch.testing.assert_close(log_prob, closed, rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize("bounded", [False, True])
def test_mean_squared_error_is_the_squared_distance_of_the_deterministic_action(bounded):
    actor, data, mu, _ = _linear_case(bounded)
    mean_action = (HIGH + LOW) / 2 + (HIGH - LOW) / 2 * torch.tanh(mu) if bounded else mu
    expected = _per_run_mean(((mean_action - data["action"]) ** 2).sum(-1))
    loss = BehaviourCloningLoss(actor, "mean_squared_error")(data)["loss_bc"]
    torch.testing.assert_close(loss, expected)
    with set_exploration_type(ExplorationType.DETERMINISTIC):  # ā is the action the actor sends deterministically
        torch.testing.assert_close(actor(data.copy())["action"], mean_action)
    loss.backward()  # the squared error trains the mean alone
    head = policy_head(actor)
    assert head.mean.weight.grad.abs().sum() > 0 and head.log_std.grad is None


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_a_label_at_or_just_beyond_a_bound_is_scored_clamped_into_the_box(dtype):
    """At a bound the tanh-Gaussian's density is 0; the loss scores c ± (1 − δ) r instead, finite, with gradients."""
    actor, data, mu, sigma = _linear_case(bounded=True, dtype=dtype)
    labels = data["action"].clone()
    labels[0, 0] = HIGH.to(dtype)  # both dimensions at their upper bound
    labels[1, 2] = LOW.to(dtype)
    labels[1, 3, 0] = 1.0 + 1e-6  # beyond by float rounding
    data["action"] = labels
    loss = BehaviourCloningLoss(actor)(data)["loss_bc"]
    assert torch.isfinite(loss)
    loss.backward()
    assert all(torch.isfinite(p.grad).all() for p in actor.parameters())
    c, r = ((HIGH + LOW) / 2).to(dtype), ((HIGH - LOW) / 2).to(dtype)
    inner = (1 - TANH_LABEL_MARGIN) * r
    clamped = torch.minimum(torch.maximum(labels, c - inner), c + inner)
    assert (clamped != labels).sum() == 5
    log_prob = TanhNormal(mu, sigma.expand_as(mu), low=LOW.to(dtype), high=HIGH.to(dtype)).log_prob(clamped)
    torch.testing.assert_close(loss.detach(), _per_run_mean(-log_prob))


def test_labels_outside_the_bounds_of_wrong_shape_or_not_finite_are_refused_naming_the_key():
    actor, data, _, _ = _linear_case(bounded=True)
    wrong = data.clone()
    wrong["action"][0, 1, 1] = 4.5
    with pytest.raises(ValueError, match=r"label under 'action' lies outside the actor.s bounds .density 0 under its tanh-Gaussian.: \[-1, 0\] to \[1, 4\]"):
        BehaviourCloningLoss(actor)(wrong)
    BehaviourCloningLoss(actor, "mean_squared_error")(wrong)  # a squared error to an unreachable target is defined
    wrong["action"][0, 1, 1] = float("nan")
    for objective in BC_OBJECTIVES:
        with pytest.raises(ValueError, match="label under 'action' is NaN or infinite"):
            BehaviourCloningLoss(actor, objective)(wrong)
    narrow = TensorDict(features=data["features"], action=data["action"][..., :1], batch_size=[RUNS, N])
    for objective in BC_OBJECTIVES:
        with pytest.raises(ValueError, match=r"labels under 'action' must have the shape of the actor's actions "
                                             r"\[2, 6, 2\], got \[2, 6, 1\]"):
            BehaviourCloningLoss(actor, objective)(narrow)


def test_a_categorical_actor_has_no_mean_action_and_an_unknown_objective_is_named():
    categorical = mlp_categorical_policy(F, 2, hidden=(8,))
    data = TensorDict(observation=torch.randn(5, F), action=torch.tensor([0, 1, 1, 0, 1]), batch_size=[5])
    with pytest.raises(ValueError, match="objective='mean_squared_error' needs an actor with a mean action.*Categorical"):
        BehaviourCloningLoss(categorical, "mean_squared_error")
    with pytest.raises(ValueError, match="objective='mean_squared_error' needs an actor with a mean action"):
        fit_behaviour_cloning(categorical, data, objective="mean_squared_error")

    class Logits(torch.nn.Module):  # an actor that does not say its distribution: refused when called
        def get_dist(self, td):
            return torch.distributions.Categorical(logits=td["logits"])

    with pytest.raises(ValueError, match="needs an actor with a mean action .*; the actor's distribution is Categorical"):
        BehaviourCloningLoss(Logits(), "mean_squared_error")(TensorDict(logits=torch.zeros(5, 2),
                                                                         action=data["action"], batch_size=[5]))
    for call in (lambda: BehaviourCloningLoss(categorical, "l1"),
                 lambda: fit_behaviour_cloning(categorical, data, objective="l1")):
        with pytest.raises(ValueError, match="objective must be one of 'likelihood', 'mean_squared_error', got 'l1'"):
            call()
    env = make_env("drift-corridor", [2])
    learner = mlp_categorical_policy(1, env.n_actions, hidden=(8,))
    expert = TabularExpert(value_iteration(env.model).policy, env.n_actions)
    with pytest.raises(ValueError, match="objective must be one of"):  # before it runs
        run_dagger(env, expert, learner, rounds=1, steps_per_round=2, objective="l1")


def test_dagger_passes_its_objective_on_to_the_fit():
    """A categorical learner with the squared error fails in DAgger's first fit: the objective reached it."""
    env = make_env("drift-corridor", [2])
    from components.modules import softmax_table_policy

    learner = softmax_table_policy(env.n_states, env.n_actions, [2])
    expert = TabularExpert(value_iteration(env.model).policy, env.n_actions)
    run_dagger(env, expert, learner, rounds=1, steps_per_round=3)
    with pytest.raises(ValueError, match="objective='mean_squared_error' needs an actor with a mean action"):
        run_dagger(env, expert, learner, rounds=1, steps_per_round=3, objective="mean_squared_error")


# --------------------------------------------------------------------------- fitting a known expert
W_EXPERT = torch.tensor([[1.2, -0.7, 0.4], [-0.3, 0.9, 1.1]])  # a* = tanh(W s): D = 2, F = 3


def _linear_expert_data(n=256, seed=3):
    observation = torch.randn(n, F, generator=_gen(seed))
    return TensorDict(observation=observation, action=torch.tanh(observation @ W_EXPERT.T), batch_size=[n])


def _mean_action(actor, observation):
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        return actor(TensorDict(observation=observation, batch_size=observation.shape[:-1]))["action"]


@pytest.mark.parametrize("network, tolerance", [("linear", 2e-3), ("mlp", 6e-2)])
def test_mean_squared_error_cloning_recovers_a_tanh_linear_expert(network, tolerance):
    torch.manual_seed(0)
    data = _linear_expert_data()
    student = gaussian_policy(F, D, network=network, hidden=(32, 32), low=-1.0, high=1.0, in_key="observation")
    before = (_mean_action(student, data["observation"]) - data["action"]).abs().max()
    fit = fit_behaviour_cloning(student, data, objective="mean_squared_error", steps=600, lr=0.02)
    test = _linear_expert_data(64, seed=4)  # states it was not fitted on
    error = (_mean_action(student, test["observation"]) - test["action"]).abs().max()
    assert before > 0.5 and error < tolerance and fit.loss < tolerance ** 2 * D
    if network == "linear":  # the student's family holds the expert: its weights are W
        torch.testing.assert_close(policy_head(student).mean.weight.detach().T, W_EXPERT, atol=2e-2, rtol=0)


def test_likelihood_cloning_moves_the_mean_to_the_experts_and_shrinks_sigma():
    torch.manual_seed(0)
    data = _linear_expert_data()
    student = gaussian_policy(F, D, low=-1.0, high=1.0, in_key="observation", std_init=0.5)
    fit_behaviour_cloning(student, data, objective="likelihood", steps=400, lr=0.02)
    test = _linear_expert_data(64, seed=4)
    assert (_mean_action(student, test["observation"]) - test["action"]).abs().max() < 0.02
    assert (policy_head(student).log_std.exp() < 0.1).all()


@pytest.mark.parametrize("objective", BC_OBJECTIVES)
def test_runs_fitted_together_are_the_runs_fitted_alone(objective):
    torch.manual_seed(1)
    observation = torch.randn(3, 40, F, generator=_gen(5))
    action = torch.tanh(torch.randn(3, 40, 1, generator=_gen(6)))
    batch = gaussian_policy(F, 1, network="mlp", runs=3, hidden=(8, 8), low=-1.0, high=1.0)
    initial = copy.deepcopy(batch.state_dict())
    fit_behaviour_cloning(batch, TensorDict(observation=observation, action=action, batch_size=[3, 40]),
                          objective=objective, steps=40, lr=0.02)
    moved = False
    for run in range(3):
        alone = gaussian_policy(F, 1, network="mlp", runs=1, hidden=(8, 8), low=-1.0, high=1.0)
        alone.load_state_dict({k: v[run:run + 1] for k, v in initial.items()})
        fit_behaviour_cloning(alone, TensorDict(observation=observation[run:run + 1], action=action[run:run + 1],
                                                batch_size=[1, 40]), objective=objective, steps=40, lr=0.02)
        for (name, together), single in zip(batch.state_dict().items(), alone.state_dict().values()):
            torch.testing.assert_close(together[run:run + 1], single, rtol=1e-5, atol=1e-6, msg=name)
            moved |= not torch.allclose(together[run], initial[name][run])
    assert moved


# --------------------------------------------------------------------------- an expert from a ppo checkpoint
PPO_FLAGS = ["--frames", "4096", "--num-envs", "2", "--steps-per-env", "256", "--eval-every", "4096",
             "--eval-episodes", "1", "--no-progress"]


@pytest.fixture(scope="module")
def ppo_run(tmp_path_factory):
    """A tiny ppo run (4096 frames on cartpole-balance, about 20 s): its folder."""
    from recipes import ppo

    folder = tmp_path_factory.mktemp("ppo") / "run"
    ppo.main([*PPO_FLAGS, "--out", str(folder)])
    return folder


def test_checkpoint_expert_sends_the_ppo_runs_own_greedy_action(ppo_run):
    """The same actions as the recipe's actor (rebuilt by build_on_policy, the checkpoint loaded, the observations
    normalised by the saved statistics) under DETERMINISTIC exploration: on a rollout's states and random ones."""
    from components.envs.normalize import RunningObservationNorm
    from components.io import parse_config
    from components.io.on_policy import build_on_policy
    from recipes import ppo

    config = parse_config(ppo.Config, [*PPO_FLAGS, "--out", str(ppo_run.parent / "unused")])
    parts = build_on_policy(config)
    payload = torch.load(ppo_run / "checkpoint" / "state.pt", weights_only=True)
    parts.networks().load_state_dict(payload["loss"])
    norm = RunningObservationNorm(payload["extra"]["obs_norm"]["mean"].shape[-1])
    norm.load_state_dict(payload["extra"]["obs_norm"])
    norm.freeze()  # the saved statistics, not updated by what is compared

    expert = CheckpointExpert(ppo_run)
    env = expert.make_env([2], seed=7)
    rollout = env.rollout(30, expert)
    observations = rollout.get("observation").reshape(-1, rollout.get("observation").shape[-1])
    noise = 2 * torch.randn(40, observations.shape[-1], generator=_gen(8)).to(observations.dtype)
    for obs in (observations, noise, noise.reshape(4, 10, -1)):  # [*B, obs] of any batch shape
        td = TensorDict(observation=obs, batch_size=obs.shape[:-1])
        labelled = expert(td.clone())["action"]
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            own = parts.actor(TensorDict(observation=norm._apply_transform(obs), batch_size=obs.shape[:-1]))["action"]
        assert labelled.dtype == own.dtype and labelled.is_floating_point()
        assert labelled.shape == (*obs.shape[:-1], 1)
        torch.testing.assert_close(labelled, own, rtol=0, atol=1e-6)
        assert ((labelled >= expert.low.float()) & (labelled <= expert.high.float())).all()
    assert labelled.std() > 0  # not a constant action: the comparison sees the network
    assert rollout.get("action").shape == (2, 30, 1)


def test_checkpoint_experts_env_has_the_experts_bounds(ppo_run):
    expert = CheckpointExpert(ppo_run)
    assert expert.continuous and expert.recipe == "ppo" and expert.normaliser is not None
    env = expert.make_env([2])
    assert env.batch_size == (2,)
    spec = env.action_spec
    assert spec.shape == (2, 1)
    torch.testing.assert_close(spec.space.low[0].double(), expert.low)
    torch.testing.assert_close(spec.space.high[0].double(), expert.high)
    observation = env.reset().get("observation")
    assert spec.is_in(expert(TensorDict(observation=observation, batch_size=[2]))["action"])


def test_dagger_clones_the_ppo_expert_by_the_mean_squared_error(ppo_run):
    """Continuous DAgger end to end: the dataset holds the expert's actions on the visited states, and the
    per-run learner's mean action moves to them."""
    expert = CheckpointExpert(ppo_run)
    env = expert.make_env([2], seed=3)
    observation_dim = env.observation_spec["observation"].shape[-1]
    learner = gaussian_policy(observation_dim, 1, network="mlp", runs=2, hidden=(32, 32), low=expert.low,
                              high=expert.high)
    records, demonstrations = run_dagger(env, expert, learner, rounds=2, steps_per_round=40, fit_steps=150, lr=0.01,
                                         objective="mean_squared_error")
    data = demonstrations.data
    assert data.batch_size == (2, 80) and data["action"].shape == (2, 80, 1)
    torch.testing.assert_close(expert(data.select("observation").clone())["action"], data["action"])
    def error(actor):
        return BehaviourCloningLoss(actor, "mean_squared_error")(data)["loss_bc"].item()

    start = gaussian_policy(observation_dim, 1, network="mlp", runs=2, hidden=(32, 32), low=expert.low,
                            high=expert.high)
    assert error(learner) < 0.1 * error(start)
    assert records[-1].fit.loss == pytest.approx(error(learner), rel=0.2, abs=1e-6)


# --------------------------------------------------------------------------- continuous experts check their actions
def test_a_continuous_expert_outside_its_bounds_or_nan_is_refused_naming_the_range():
    obs = TensorDict(observation=torch.zeros(4, 3), batch_size=[4])
    outside = CallableExpert(lambda o: torch.full((*o.shape[:-1], 1), 2.0), None, low=[-1.0], high=[1.0], name="two")
    with pytest.raises(ValueError, match=r"expert 'two' returned actions outside the action space: they must lie in "
                                         r"\[-1\] to \[1\], got values from 2 to 2"):
        outside(obs)
    nan = CallableExpert(lambda o: torch.full((*o.shape[:-1], 1), float("nan")), None, low=[-1.0], high=[1.0],
                         name="nan")
    with pytest.raises(ValueError, match="expert 'nan' returned a NaN or infinite action"):
        nan(obs)
    inside = CallableExpert(lambda o: torch.full((*o.shape[:-1], 1), 1.0), None, low=[-1.0], high=[1.0])
    assert torch.equal(inside(obs)["action"], torch.ones(4, 1))
