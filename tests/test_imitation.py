"""Imitation learning (components.imitation): experts, demonstrations, behaviour cloning, DAgger, covariate shift."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule

from components.envs import FiniteMDP, make_env
from components.envs.drift_corridor import (STEER_BACK, STRAIGHT, drift_corridor_model, drift_corridor_offsets)
from components.imitation import (BehaviourCloningLoss, CallableExpert, Demonstrations, TabularExpert, beta_schedule,
                                  collect_demonstrations, covariate_shift_experiment, exact_policy_value,
                                  fit_behaviour_cloning, learner_table, loglog_slope, softmax_table_learner,
                                  run_dagger, state_probabilities)
from components.modules import mlp_categorical_policy, policy_head, policy_probabilities, softmax_table_policy
from components.planning import value_iteration


def optimal_expert(model):
    return TabularExpert(value_iteration(model).policy, model.n_actions, name="optimal")


def every_live_state(model, run_shape=()):
    """A labelled state set: every non-terminal state once, labelled by the optimal expert."""
    expert = optimal_expert(model)
    live = (~model.terminal).nonzero().squeeze(-1).expand(*run_shape, -1)
    data = expert(TensorDict({"observation": live.clone()}, batch_size=live.shape))
    demonstrations = Demonstrations(live.shape[-1], run_shape)
    demonstrations.extend(data)
    return demonstrations, expert, live


# --------------------------------------------------------------------------- experts
def test_tabular_expert_writes_the_planners_actions_and_probabilities():
    model = make_env("gridworld-4x3").model
    policy = value_iteration(model).policy
    expert = TabularExpert(policy, model.n_actions)
    states = torch.arange(model.n_states)
    assert torch.equal(expert(TensorDict(observation=states, batch_size=[model.n_states]))["action"], policy)
    probabilities = torch.nn.functional.one_hot(policy, model.n_actions).float() * 0.7 + 0.3 / model.n_actions
    out = TabularExpert(probabilities)(TensorDict(observation=states, batch_size=[model.n_states]))
    assert torch.equal(out["action"], policy) and torch.allclose(out["action_probabilities"], probabilities)


def test_callable_expert_wraps_a_function_and_a_tensordict_module():
    double = CallableExpert(lambda obs: obs % 2, 2, name="parity")
    td = double(TensorDict(observation=torch.arange(5), batch_size=[5]))
    assert td["action"].tolist() == [0, 1, 0, 1, 0]
    module = TensorDictModule(lambda obs: 1 - obs % 2, in_keys=["observation"], out_keys=["action"])
    assert CallableExpert(module, 2)(TensorDict(observation=torch.arange(3), batch_size=[3]))["action"].tolist() == \
        [1, 0, 1]


@pytest.mark.parametrize("make_expert", [
    lambda: CallableExpert(lambda obs: obs + 3, 3, name="off by three"),
    lambda: CallableExpert(TensorDictModule(lambda obs: -obs - 1, in_keys=["observation"], out_keys=["action"]), 3,
                           name="off by three"),
])
def test_an_expert_acting_outside_the_action_space_is_refused_naming_it_and_the_range(make_expert):
    with pytest.raises(ValueError, match=r"expert 'off by three' returned actions outside the action space: "
                                         r"they must lie in \[0, 2\]"):
        make_expert()(TensorDict(observation=torch.arange(4), batch_size=[4]))


def test_a_tabular_expert_checks_its_table_and_the_states_it_reads():
    with pytest.raises(ValueError, match=r"expert 'tabular expert' returned actions .* \[0, 3\]"):
        TabularExpert(torch.tensor([0, 7, 1]), n_actions=4)
    with pytest.raises(ValueError, match=r"rows of policy must sum to 1"):
        TabularExpert(torch.tensor([[0.5, 0.6]]))
    with pytest.raises(ValueError, match=r"reads states in \[0, 2\] under 'observation'"):
        TabularExpert(torch.tensor([0, 1, 1]))(TensorDict(observation=torch.tensor([3]), batch_size=[1]))
    with pytest.raises(ValueError, match=r"CallableExpert|expert must be a callable"):
        CallableExpert(42, 2)


# --------------------------------------------------------------------------- demonstrations
def test_demonstrations_count_labels_and_round_trip_through_a_file(tmp_path):
    env = make_env("gridworld-4x3", [3], seed=5)
    expert = optimal_expert(env.model)
    data = collect_demonstrations(env, expert, 12)
    assert data.labels == 12 and data.data.batch_size == torch.Size([3, 12])
    assert torch.equal(data.data["action"], expert.actions[data.data["observation"]])
    assert torch.equal(data.data["behaviour_action"], data.data["action"])  # the expert drove
    loaded = Demonstrations.load(data.save(tmp_path / "demos.pt"))
    assert loaded.labels == 12 and (loaded.data == data.data).all()
    (tmp_path / "other.pt").write_bytes(b"")
    torch.save({"weights": torch.zeros(2)}, tmp_path / "other.pt")
    with pytest.raises(ValueError, match="is not a demonstrations file"):
        Demonstrations.load(tmp_path / "other.pt")
    with pytest.raises(ValueError, match="capacity 12 cannot take 1 more"):
        data.extend(data.data[..., :1])


def test_an_empty_dataset_is_refused_by_training():
    learner = softmax_table_policy(4, 2)
    with pytest.raises(ValueError, match="demonstrations is empty"):
        fit_behaviour_cloning(learner, Demonstrations(5))
    with pytest.raises(ValueError, match="demonstrations is empty"):
        fit_behaviour_cloning(learner, TensorDict(observation=torch.zeros(0, dtype=torch.long),
                                                  action=torch.zeros(0, dtype=torch.long), batch_size=[0]))
    with pytest.raises(ValueError, match="empty"):
        BehaviourCloningLoss(learner)(TensorDict(observation=torch.zeros(0, dtype=torch.long),
                                                 action=torch.zeros(0, dtype=torch.long), batch_size=[0]))


# --------------------------------------------------------------------------- behaviour cloning
def test_behaviour_cloning_loss_is_the_cross_entropy_of_the_labels_summed_over_runs():
    learner = softmax_table_policy(3, 2, [2])
    with torch.no_grad():
        policy_head(learner).table.copy_(torch.randn(2, 3, 2, generator=torch.Generator().manual_seed(0)))
    data = TensorDict(observation=torch.tensor([[0, 1, 2], [2, 2, 0]]), action=torch.tensor([[1, 0, 1], [0, 1, 1]]),
                      batch_size=[2, 3])
    log_pi = torch.log_softmax(policy_head(learner).table, -1)
    expected = sum(-log_pi[r, data["observation"][r], data["action"][r]].mean() for r in range(2))
    assert torch.allclose(BehaviourCloningLoss(learner)(data)["loss_bc"], expected)


@pytest.mark.parametrize("task", ["gridworld-4x3", "cliff-walking", "drift-corridor"])
@pytest.mark.parametrize("optimizer, lr", [("adam", 0.1), ("sgd", 50.0)])
def test_behaviour_cloning_on_every_state_recovers_the_experts_policy(task, optimizer, lr):
    model = make_env(task).model
    demonstrations, expert, live = every_live_state(model, [3])
    learner = softmax_table_policy(model.n_states, model.n_actions, [3])
    fit_behaviour_cloning(learner, demonstrations, optimizer=optimizer, lr=lr)
    learned = policy_head(learner).table.argmax(-1)
    assert torch.equal(learned[:, live[0]], expert.actions[live])


def test_a_batched_learners_runs_are_independent():
    model = make_env("gridworld-4x3").model
    g = torch.Generator().manual_seed(1)
    observation = torch.randint(0, model.n_states, (4, 30), generator=g)
    action = torch.randint(0, model.n_actions, (4, 30), generator=g)
    batch = softmax_table_policy(model.n_states, model.n_actions, [4])
    fit_behaviour_cloning(batch, TensorDict(observation=observation, action=action, batch_size=[4, 30]), steps=50)
    for run in (0, 3):
        alone = softmax_table_policy(model.n_states, model.n_actions, [1])
        fit_behaviour_cloning(alone, TensorDict(observation=observation[run:run + 1], action=action[run:run + 1],
                                                batch_size=[1, 30]), steps=50)
        assert torch.allclose(policy_head(alone).table[0], policy_head(batch).table[run], atol=1e-6)


def test_behaviour_cloning_fits_an_mlp_categorical_policy():
    torch.manual_seed(0)
    observation = torch.tensor([[0.0, 0.0], [0.0, 1.0], [1.0, 0.0], [1.0, 1.0]]).repeat(4, 1)
    action = (observation[:, 0] != observation[:, 1]).long() + observation[:, 0].long()  # 0, 1, 2, 1: not linear
    learner = mlp_categorical_policy(2, 3, hidden=(32,))
    fit = fit_behaviour_cloning(learner, TensorDict(observation=observation, action=action, batch_size=[16]),
                                steps=400, lr=0.02)
    assert fit.loss < 0.05
    assert torch.equal(policy_probabilities(learner, observation).argmax(-1), action)


def test_behaviour_cloning_fits_a_linear_softmax_policy_and_a_q_head_read_as_a_policy():
    """The other learners the kit has: softmax over linear preferences θ_aᵀ φ(s) (one W per run), and a Q-network's
    action values read as logits (a Boltzmann policy over Q; an MLPQ writing ``logits``), both fit the labels."""
    from components.modules import MLPQ, categorical_actor, softmax_linear_policy

    torch.manual_seed(0)
    features = torch.eye(4).repeat(2, 3, 1)  # [2 runs, 12 samples, 4 one-hot features]
    action = torch.tensor([[2, 0, 1, 2] * 3, [1, 1, 0, 2] * 3])
    linear = softmax_linear_policy(4, 3, [2])
    fit_behaviour_cloning(linear, TensorDict(features=features, action=action, batch_size=[2, 12]), steps=300, lr=0.1)
    probabilities = policy_probabilities(linear, TensorDict(features=features, batch_size=[2, 12]))
    assert torch.equal(probabilities.argmax(-1), action)
    observation = torch.randn(30, 3)
    action = (observation[:, 0] > 0).long() + (observation[:, 1] > 0).long()  # 0, 1 or 2
    q_head = categorical_actor(MLPQ(3, 3, (32, 32), action_value_key="logits"), 3)
    fit_behaviour_cloning(q_head, TensorDict(observation=observation, action=action, batch_size=[30]), steps=500,
                          lr=0.01)
    assert (policy_probabilities(q_head, observation).argmax(-1) == action).float().mean() >= 0.95


# --------------------------------------------------------------------------- DAgger
def test_beta_schedules():
    assert beta_schedule("first", 4) == [1.0, 0.0, 0.0, 0.0]
    assert beta_schedule("geometric", 4, decay=0.5) == [1.0, 0.5, 0.25, 0.125]
    assert beta_schedule(0.3, 2) == [0.3, 0.3]
    assert beta_schedule([1, 0.5], 2) == [1.0, 0.5]


def test_daggers_dataset_holds_the_states_each_round_visited_labelled_by_the_expert():
    T, depth, steps, rounds = 6, 3, 60, 3
    model = drift_corridor_model(T, depth)
    offsets = drift_corridor_offsets(T, depth)
    env = FiniteMDP(model, [4], seed=2)
    expert = optimal_expert(model)
    learner = softmax_table_learner(depth + 1, 3, [4], error=0.3, observation_map=offsets)
    records, data = run_dagger(env, expert, learner, rounds=rounds, steps_per_round=steps, beta="first", seed=3)
    assert [r.labels for r in records] == [steps, 2 * steps, 3 * steps] == [r.dataset_size for r in records]
    assert [r.new_labels for r in records] == [steps] * rounds and data.labels == rounds * steps
    d = data.data
    assert torch.equal(d["action"], expert.actions[d["observation"]])  # every state labelled by the expert
    # Each round's states are a trajectory of the acting policy: every step follows the model from the one before
    # (the corridor is deterministic; an episode restarts after T steps).
    for i in range(rounds):
        obs, acted = d["observation"][:, i * steps:(i + 1) * steps], d["behaviour_action"][:, i * steps:(i + 1) * steps]
        within = (torch.arange(steps - 1) + 1) % T != 0
        followed = model.P[obs[:, :-1], acted[:, :-1], obs[:, 1:]]
        assert (followed[:, within] == 1).all() and (obs[:, ~torch.cat([torch.tensor([False]), within])] == 0).all()
    assert d["expert_acted"][:, :steps].all() and not d["expert_acted"][:, steps:].any()  # β = 1, 0, 0
    x = offsets[d["observation"]]
    assert (x[:, :steps] == 0).all()  # round 1: the expert drove and never left the road
    assert (x[:, steps:] > 0).any()  # later rounds: the learner left it, and the expert said how to come back
    assert (d["action"][x == 0] == STRAIGHT).all() and (d["action"][(x > 0) & (x < depth)] == STEER_BACK).all()


def test_daggers_records_follow_the_geometric_schedule_and_keep_each_rounds_learner():
    env = make_env("drift-corridor", [2], seed=1)
    learner = softmax_table_policy(env.n_states, env.n_actions, [2])
    records, _ = run_dagger(env, optimal_expert(env.model), learner, rounds=3, steps_per_round=8, beta="geometric",
                        decay=0.5, fit_steps=20)
    assert [r.beta for r in records] == [1.0, 0.5, 0.25]
    assert torch.equal(records[-1].learner_state["module.0.table"], policy_head(learner).table.detach())
    assert not torch.equal(records[0].learner_state["module.0.table"],
                           records[-1].learner_state["module.0.table"])


def test_dagger_with_beta_one_in_every_round_collects_behaviour_clonings_data():
    rounds, steps = 3, 7
    env = make_env("gridworld-4x3", [2], seed=11)  # stochastic: the same seed must give the same episodes
    expert = optimal_expert(env.model)
    learner = softmax_table_policy(env.n_states, env.n_actions, [2])
    _, aggregated = run_dagger(env, expert, learner, rounds=rounds, steps_per_round=steps, beta=1.0, fit_steps=30,
                               from_scratch=True)
    env = make_env("gridworld-4x3", [2], seed=11)
    cloned = Demonstrations(rounds * steps, [2])
    for _ in range(rounds):
        collect_demonstrations(env, expert, steps, into=cloned)
    assert aggregated.data["expert_acted"].all()
    assert (aggregated.data.exclude("expert_acted") == cloned.data).all()
    bc = softmax_table_policy(env.n_states, env.n_actions, [2])
    fit_behaviour_cloning(bc, cloned, steps=30)
    assert torch.equal(policy_head(bc).table, policy_head(learner).table)  # and the same learner


def test_exact_value_is_the_finite_horizon_return_of_the_learner():
    T, depth = 4, 3
    model = drift_corridor_model(T, depth)
    learner = softmax_table_learner(depth + 1, 3, [2], error=0.2, observation_map=drift_corridor_offsets(T, depth))
    with torch.no_grad():
        learner_table(learner).copy_(torch.randn(2, depth + 1, 3, generator=torch.Generator().manual_seed(4)))
    probabilities = state_probabilities(learner, model.n_states, [2]).detach()
    # plain backward induction over (t, x)
    for run in range(2):
        v = [0.0] * (depth + 1)
        for t in reversed(range(T)):
            new = []
            for x in range(depth + 1):
                s = t * (depth + 1) + x
                total = 0.0
                for a in range(3):
                    s2 = int(model.P[s, a].argmax())
                    x2 = s2 - (t + 1) * (depth + 1)
                    total += probabilities[run, s, a].item() * (float(model.R[s, a, s2]) + (v[x2] if t + 1 < T else 0))
                new.append(total)
            v = new
        assert exact_policy_value(model, learner, [2])[run].item() == pytest.approx(v[0], abs=1e-5)


def test_daggers_value_beats_behaviour_clonings_and_its_gap_grows_slower_with_the_horizon():
    result = covariate_shift_experiment((5, 10, 20), error=0.03, rounds=4, episodes_per_round=10, n_runs=4, seed=0)
    assert result.expert_value == [5.0, 10.0, 20.0]
    for bc, dg in zip(result.bc_value, result.dagger_value):
        assert (dg > bc).all()  # every run, every horizon, at the same number of expert labels
    bc_growth = result.bc_gap[-1] / result.bc_gap[0]
    dagger_growth = result.dagger_gap[-1] / result.dagger_gap[0]
    assert bc_growth > 2 * dagger_growth
    assert loglog_slope(result.horizons, result.bc_gap) > 1.5
    assert loglog_slope(result.horizons, result.dagger_gap) < 1.2


@pytest.mark.slow
def test_the_full_covariate_shift_experiment_shows_quadratic_against_linear_growth():
    result = covariate_shift_experiment()  # horizons 5, 10, 20, 40; ε = 0.03; 10 runs; 4 rounds of 10 episodes
    assert loglog_slope(result.horizons, result.bc_gap) > 1.6
    assert 0.8 < loglog_slope(result.horizons, result.dagger_gap) < 1.1


def test_the_covariate_shift_experiment_is_deterministic_given_its_seed():
    a = covariate_shift_experiment((4,), rounds=2, episodes_per_round=5, n_runs=2, seed=7, error=0.2)
    b = covariate_shift_experiment((4,), rounds=2, episodes_per_round=5, n_runs=2, seed=7, error=0.2)
    assert a.bc_gap == b.bc_gap and a.dagger_gap == b.dagger_gap and a.dagger_gap_by_round == b.dagger_gap_by_round


# --------------------------------------------------------------------------- bad input
@pytest.mark.parametrize("call, match", [
    (lambda: beta_schedule(1.5, 3), r"beta must lie in \[0, 1\]"),
    (lambda: beta_schedule("linear", 3), r"beta must be one of 'first', 'geometric'"),
    (lambda: beta_schedule([1.0, 0.5], 3), r"one number per round \(3\)"),
    (lambda: beta_schedule([1.0, float("nan")], 2), r"beta\[1\] must lie in \[0, 1\]"),
    (lambda: beta_schedule("geometric", 3, decay=2), r"decay must lie in \[0, 1\]"),
    (lambda: beta_schedule("first", 0), r"rounds must be an integer >= 1"),
    (lambda: fit_behaviour_cloning(softmax_table_policy(2, 2), TensorDict(observation=torch.tensor([0]),
                                   action=torch.tensor([1]), batch_size=[1]), optimizer="rmsprop"),
     r"optimizer must be one of 'adam', 'sgd'"),
    (lambda: fit_behaviour_cloning(softmax_table_policy(2, 2), TensorDict(observation=torch.tensor([0]),
                                   action=torch.tensor([1]), batch_size=[1]), lr=0), r"lr must be > 0"),
    (lambda: fit_behaviour_cloning(softmax_table_policy(2, 2), TensorDict(observation=torch.tensor([0]),
                                   action=torch.tensor([1]), batch_size=[1]), steps=0), r"steps must be an integer"),
    (lambda: softmax_table_learner(3, 2, error=1.5), r"error must lie in \[0, 1\]"),
    (lambda: drift_corridor_model(horizon=0), r"horizon must be an integer >= 1"),
    (lambda: drift_corridor_model(depth=1), r"depth must be an integer >= 2"),
    (lambda: loglog_slope([1], [1.0]), r"same length >= 2"),
    (lambda: covariate_shift_experiment((), n_runs=1), r"horizons must hold at least one"),
    (lambda: covariate_shift_experiment((4,), error=-0.1), r"error must lie in \[0, 1\]"),
])
def test_bad_parameters_are_refused_naming_them(call, match):
    with pytest.raises(ValueError, match=match):
        call()


@pytest.mark.parametrize("kwargs, match", [
    (dict(rounds=0, steps_per_round=5), r"rounds must be an integer >= 1"),
    (dict(rounds=2, steps_per_round=0), r"steps_per_round must be an integer >= 1"),
    (dict(rounds=2, steps_per_round=5, beta=-0.5), r"beta must lie in \[0, 1\]"),
    (dict(rounds=2, steps_per_round=5, lr=-1.0), r"lr must be > 0"),
    (dict(rounds=2, steps_per_round=5, seed=-1), r"seed must be an integer in \[0, 2\*\*63 - 1\]"),
    (dict(rounds=2, steps_per_round=5, fit_steps=0), r"fit_steps must be an integer >= 1"),
    (dict(rounds=2, steps_per_round=5, demonstrations=Demonstrations(8, [2])), r"capacity of at least 10"),
])
def test_dagger_refuses_bad_parameters_before_it_runs(kwargs, match):
    env = make_env("drift-corridor", [2])
    learner = softmax_table_policy(env.n_states, env.n_actions, [2])
    with pytest.raises(ValueError, match=match):
        run_dagger(env, optimal_expert(env.model), learner, **kwargs)


def test_dagger_stops_at_an_expert_that_labels_outside_the_action_space():
    env = make_env("drift-corridor", [2])
    learner = softmax_table_policy(env.n_states, env.n_actions, [2])
    wrong = CallableExpert(lambda obs: torch.full_like(obs, 3), 3, name="four-armed")
    with pytest.raises(ValueError, match=r"expert 'four-armed' returned actions outside .* \[0, 2\]"):
        run_dagger(env, wrong, learner, rounds=2, steps_per_round=4)


# --------------------------------------------------------------------------- an expert from a dqn checkpoint
DQN_TINY = ["--task", "cartpole-balance", "--action-repeat", "4", "--hidden", "16", "--batch-size", "32",
            "--buffer-size", "5000", "--learning-starts", "100", "--updates-per-step", "0.25", "--eval-every", "1000",
            "--eval-episodes", "1", "--no-progress", "--frames", "300"]


@pytest.fixture(scope="module", params=["decoupled", "joint"])
def dqn_run(request, tmp_path_factory):
    """A tiny dqn run (300 frames) of each head: its folder and flags."""
    from recipes import dqn

    folder = tmp_path_factory.mktemp("dqn") / request.param
    flags = [*DQN_TINY, "--head", request.param, *(["--dueling"] if request.param == "joint" else [])]
    dqn.main([*flags, "--out", str(folder)])
    return folder, flags


def test_checkpoint_expert_acts_as_the_trained_dqn_agent_greedily(dqn_run):
    """The same greedy actions as the recipe's own agent (built by dqn.build_agent, the checkpoint loaded) on the
    same observations: the states of an episode and random ones."""
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    from components.imitation import CheckpointExpert
    from components.io import parse_config
    from recipes import dqn

    folder, flags = dqn_run
    config = parse_config(dqn.Config, [*flags, "--out", str(folder.parent / "unused")])
    _, env, network, policy, loss = dqn.build_agent(config, config.seed)
    loss.load_state_dict(torch.load(folder / "checkpoint" / "state.pt", weights_only=True)["loss"])
    observations = env.rollout(40).get("observation")
    noise = torch.randn(60, observations.shape[-1], generator=torch.Generator().manual_seed(1))
    observations = torch.cat([observations, noise.to(observations.dtype)])
    td = TensorDict(observation=observations, batch_size=[len(observations)])
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        agent = policy(td.clone())["action"]
    expert = CheckpointExpert(folder)
    labelled = expert(td.clone())["action"]
    assert labelled.dtype == torch.long and torch.equal(labelled, agent.long())
    values = network(td.clone())["action_value"]
    assert torch.equal(labelled, values.argmax(-1))
    assert expert.config["head"] in flags


def test_checkpoint_expert_refuses_another_recipes_run_and_a_missing_checkpoint(dqn_run, tmp_path):
    from components.imitation import CheckpointExpert
    from recipes import run_recipe

    folder, _ = dqn_run
    other = tmp_path / "planning"
    assert run_recipe("value_iteration", ["--out", str(other), "--no-progress"])["recipe"] == "value_iteration"
    with pytest.raises(ValueError, match="'value_iteration' recipe.*dqn"):
        CheckpointExpert(other)
    with pytest.raises(FileNotFoundError, match="no such folder"):
        CheckpointExpert(tmp_path / "nowhere")
    empty = tmp_path / "empty"
    empty.mkdir()
    (empty / "summary.json").write_text((folder / "summary.json").read_text())
    with pytest.raises(FileNotFoundError, match="no checkpoint/state.pt"):
        CheckpointExpert(empty)


# --------------------------------------------------------------------------- compare_imitation
def test_expected_episode_length_is_the_horizon_and_minus_the_return_of_a_minus_one_per_step_task():
    from components.imitation import expected_episode_length, expert_episode_length
    from components.planning import policy_objective

    assert expert_episode_length(drift_corridor_model(7, 3)) == 7
    model = make_env("short-corridor").model  # −1 per step, γ = 1: the return is minus the length
    probabilities = torch.tensor([0.4, 0.6], dtype=model.P.dtype).expand(model.n_states, 2)
    torch.testing.assert_close(expected_episode_length(model, probabilities), -policy_objective(model, probabilities))


def test_compare_imitation_bc_budgets_are_fits_on_the_first_labels_and_its_inputs_are_checked():
    from components.imitation import compare_imitation

    model = make_env("gridworld-4x3").model
    kwargs = dict(n_runs=2, error=0.1, rounds=2, steps_per_round=6, fit_steps=50, seed=3)
    curves = compare_imitation(model, methods=["bc"], **kwargs)
    assert curves.labels == [6, 12] and curves.bc_labels == [6, 12] and curves.dagger_value is None
    env = FiniteMDP(model, [2], seed=3)
    data = collect_demonstrations(env, optimal_expert(model), 12).data
    learner = softmax_table_learner(model.n_states, model.n_actions, [2], error=0.1)
    fit_behaviour_cloning(learner, data[..., :6], steps=50, lr=0.1)
    torch.testing.assert_close(curves.bc_value[0], exact_policy_value(model, learner, [2]))
    assert curves.random_value < curves.expert_value == pytest.approx(0.705, abs=1e-3)
    with pytest.raises(ValueError, match="bc_budgets"):
        compare_imitation(model, bc_budgets=[13], **kwargs)
    with pytest.raises(ValueError, match="methods"):
        compare_imitation(model, methods=["gail"], **kwargs)
