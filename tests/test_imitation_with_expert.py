"""Imitation of a trained run in its own env: CheckpointExpert's env and joint actions, compare_imitation_with_expert, the recipe's --expert."""

from __future__ import annotations

import json

import pytest
import torch
from tensordict import TensorDict

from components.envs.discretize import joint_action_table
from components.imitation import CallableExpert, CheckpointExpert, compare_imitation, compare_imitation_with_expert
from components.loops import evaluate_policy
from recipes import run_recipe

#: a few hundred env steps of dqn: an expert that acts (not a good one), in seconds
DQN_TINY = ["--action-repeat", "4", "--hidden", "16", "--batch-size", "32", "--buffer-size", "5000",
            "--learning-starts", "100", "--updates-per-step", "0.25", "--eval-every", "1000", "--eval-episodes", "1",
            "--no-progress", "--frames", "400"]
#: the comparison at its smallest: 2 students, 2 rounds of one 40-step episode, one evaluation episode
SMALL = dict(n_runs=2, rounds=2, episodes_per_round=1, episode_steps=40, fit_steps=30, eval_episodes=1)


@pytest.fixture(scope="module")
def reacher_run(tmp_path_factory):
    """A decoupled dqn run on reacher-easy: two action dimensions, so joint indices are not the bins themselves."""
    folder = tmp_path_factory.mktemp("dqn") / "reacher"
    run_recipe("dqn", ["--task", "reacher-easy", *DQN_TINY, "--out", str(folder)])
    return folder


@pytest.fixture(scope="module")
def balance_run(tmp_path_factory):
    folder = tmp_path_factory.mktemp("dqn") / "balance"
    run_recipe("dqn", ["--task", "cartpole-balance", *DQN_TINY, "--out", str(folder)])
    return folder


@pytest.fixture(scope="module")
def ppo_run(tmp_path_factory):
    """A few PPO iterations on cartpole-balance: a continuous expert (its mean action, normalised observations)."""
    folder = tmp_path_factory.mktemp("ppo") / "balance"
    run_recipe("ppo", ["--frames", "2048", "--num-envs", "2", "--steps-per-env", "256", "--eval-every", "2048",
                       "--eval-episodes", "1", "--no-progress", "--out", str(folder)])
    return folder


def test_joint_actions_are_the_decoupled_bins_raveled_and_send_the_same_continuous_action(reacher_run):
    decoupled, joint = CheckpointExpert(reacher_run), CheckpointExpert(reacher_run, joint_actions=True)
    assert decoupled.decoupled and decoupled.n_actions == 3 and joint.n_actions == 3 ** 2
    observations = decoupled.make_env([7], seed=3).reset().get("observation")
    noise = torch.randn(50, observations.shape[-1], generator=torch.Generator().manual_seed(0))
    td = TensorDict(observation=torch.cat([observations, noise.to(observations.dtype)]), batch_size=[57])
    bins = decoupled(td.clone())["action"]  # [B, 2]
    index = joint(td.clone())["action"]  # [B]
    assert bins.shape == (57, 2) and index.shape == (57,)
    assert torch.equal(index, bins[:, 0] * 3 + bins[:, 1])
    factorized_env, joint_env = decoupled.make_env([1]), joint.make_env([1])
    per_dimension = factorized_env.transform.bins
    sent_by_bins = torch.stack([per_dimension[d][bins[:, d]] for d in range(2)], -1)
    assert torch.equal(joint_action_table(joint_env.transform.bins)[index], sent_by_bins)
    assert joint_env.action_spec.space.n == 9


def test_a_decoupled_run_on_a_discrete_task_loads_as_the_recipe_built_it(tmp_path):
    """dqn's default head is decoupled, which a discrete task (CartPole) ignores: the expert must read an MLPQ."""
    folder = tmp_path / "cartpole"
    run_recipe("dqn", ["--task", "CartPole-v1", "--action-repeat", "1", *DQN_TINY[2:], "--out", str(folder)])
    expert = CheckpointExpert(folder, joint_actions=True)
    assert json.loads((folder / "config.json").read_text())["head"] == "decoupled"
    assert not expert.decoupled and expert.n_actions == 2
    env = expert.make_env([3])
    actions = expert(env.reset())["action"]
    assert actions.shape == (3,) and set(actions.tolist()) <= {0, 1}


def test_round_one_of_dagger_is_behaviour_clonings_first_episode_and_the_values_are_greedy_returns(balance_run):
    expert = CheckpointExpert(balance_run, joint_actions=True)
    result = compare_imitation_with_expert(expert, **SMALL, seed=4)
    assert result.labels == [40, 80] and result.bc_labels == [40, 80] and result.betas == [1.0, 0.0]
    # the same data (β_1 = 1: the expert's own first episode) and the same initial student: the same learner
    assert torch.equal(result.bc_value[0], result.dagger_value[0])
    assert not torch.equal(result.bc_value[1], result.dagger_value[1])  # round 2: the learner drove
    # the expert's value is its greedy return on the evaluation env's start states
    env = expert.make_env([2], seed=5)
    env.set_seed(5)
    assert result.expert_value == pytest.approx(float(evaluate_policy(env, expert).mean()))
    assert result.random_value != result.expert_value  # (a 400-step expert is no better than random on balance)
    again = compare_imitation_with_expert(expert, **SMALL, seed=4)
    assert again.expert_value == result.expert_value and again.random_value == result.random_value
    assert all(torch.equal(a, b) for a, b in zip(again.dagger_value, result.dagger_value))
    other = compare_imitation_with_expert(expert, **SMALL, seed=5)
    assert not all(torch.equal(a, b) for a, b in zip(other.bc_value, result.bc_value))


def test_behaviour_cloning_budgets_and_methods(balance_run):
    expert = CheckpointExpert(balance_run, joint_actions=True)
    bc_only = compare_imitation_with_expert(expert, **SMALL, seed=4, methods=["bc"], bc_episodes=[2])
    assert bc_only.dagger_value is None and bc_only.bc_labels == [80] and len(bc_only.bc_value) == 1
    both = compare_imitation_with_expert(expert, **SMALL, seed=4)
    assert torch.equal(bc_only.bc_value[0], both.bc_value[1])  # budgets are fitted from scratch, alone or not


def test_bad_input_is_named(balance_run, tmp_path):
    expert = CheckpointExpert(balance_run, joint_actions=True)
    with pytest.raises(ValueError, match="bc_episodes must be at most"):
        compare_imitation_with_expert(expert, **SMALL, bc_episodes=[3])
    with pytest.raises(ValueError, match="make_env"):
        compare_imitation_with_expert(CallableExpert(lambda o: torch.zeros(o.shape[:-1], dtype=torch.long), 3),
                                      **SMALL)
    with pytest.raises(ValueError, match="methods"):
        compare_imitation_with_expert(expert, **SMALL, methods=["bc", "gail"])
    with pytest.raises(ValueError, match="eval_episodes"):
        compare_imitation_with_expert(expert, **{**SMALL, "eval_episodes": 0})


def test_a_continuous_expert_gets_gaussian_students_and_the_objective_reaches_every_fit(ppo_run):
    """A PPO expert's float actions are learned by tanh-Gaussian students (a softmax student could not score them);
    the two behaviour-cloning objectives give different students from the same data."""
    expert = CheckpointExpert(ppo_run)
    assert expert.continuous
    results = {objective: compare_imitation_with_expert(expert, **SMALL, seed=1, objective=objective)
               for objective in ("likelihood", "mean_squared_error")}
    for result in results.values():
        assert torch.equal(result.bc_value[0], result.dagger_value[0])
        assert all(torch.isfinite(v).all() for v in [*result.bc_value, *result.dagger_value])
    assert results["likelihood"].expert_value == results["mean_squared_error"].expert_value
    assert not torch.equal(results["likelihood"].bc_value[1], results["mean_squared_error"].bc_value[1])


def test_the_finite_comparison_still_gives_its_documented_numbers():
    """compare_imitation now runs through imitation_curves: the recipe docstring's drift-corridor numbers."""
    from components.envs import make_env
    from components.envs.drift_corridor import drift_corridor_offsets
    from components.imitation import expert_episode_length

    model = make_env("drift-corridor").model
    offsets = drift_corridor_offsets()
    result = compare_imitation(model, steps_per_round=10 * expert_episode_length(model), rounds=4, n_runs=10,
                               error=0.03, fit_steps=300, lr=0.1, seed=0, observation_map=offsets,
                               n_observations=int(offsets.max()) + 1)
    assert [round(float(v.mean()), 3) for v in result.dagger_value] == [14.224, 15.670, 15.672, 15.672]
    assert [round(float(v.mean()), 3) for v in result.bc_value] == [14.224] * 4


def test_the_recipe_with_an_expert_writes_the_comparisons_numbers(balance_run, tmp_path):
    flags = ["--expert", str(balance_run), "--runs", "2", "--rounds", "2", "--episodes-per-round", "1",
             "--eval-episodes", "1", "--fit-steps", "30", "--seed", "4", "--no-covariate-shift", "--no-progress"]
    summary = run_recipe("imitation", [*flags, "--out", str(tmp_path / "run")])
    expert = CheckpointExpert(balance_run, joint_actions=True)
    result = compare_imitation_with_expert(expert, n_runs=2, rounds=2, episodes_per_round=1, fit_steps=30,
                                           lr=3e-3, eval_episodes=1, seed=4)
    assert summary["task"] == "cartpole-balance" and summary["labels"] == result.labels
    assert summary["steps_per_round"] == expert.make_env().base_env.episode_steps
    assert summary["dagger_value"] == [float(v.mean()) for v in result.dagger_value]
    assert summary["bc_value_per_run"] == [[float(x) for x in v] for v in result.bc_value]
    assert summary["expert_value"] == result.expert_value
    assert summary["env_steps"] == 2 * 2 * result.labels[-1] * 4  # two methods, two runs, the action repeat
    assert {p.name for p in (tmp_path / "run").glob("*.png")} == {"imitation_curves.png"}


@pytest.mark.parametrize("flags, named", [
    (["--expert", "nowhere"], "--expert"),
    (["--task", "cartpole-swingup"], "--task"),
    (["--eval-episodes", "0"], "--eval-episodes"),
    (["--hidden", "64", "32"], "--hidden"),
    (["--objective", "hinge"], "--objective"),
])
def test_bad_expert_flags_exit_2_naming_the_flag(flags, named, balance_run, tmp_path, capsys):
    if flags[0] != "--expert":
        flags = ["--expert", str(balance_run), *flags]
    with pytest.raises(SystemExit) as exit_info:
        run_recipe("imitation", [*flags, "--out", str(tmp_path / "run")])
    assert exit_info.value.code == 2
    assert named in capsys.readouterr().err
    assert not (tmp_path / "run").exists()


def test_the_benchmark_prints_the_recipes_numbers_as_a_table(balance_run, tmp_path, capsys):
    """benchmarks/imitation_dm_control.py (loaded from its file: benchmarks/ is not a package) with a given expert."""
    import importlib.util
    import pathlib

    path = pathlib.Path(__file__).parents[1] / "benchmarks" / "imitation_dm_control.py"
    spec = importlib.util.spec_from_file_location("imitation_dm_control", path)
    benchmark = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(benchmark)
    figure = tmp_path / "figure.png"
    summary = benchmark.main(["--expert", str(balance_run), "--runs", "2", "--rounds", "1", "--eval-episodes", "1",
                              "--out", str(tmp_path / "bench"), "--figure", str(figure)])
    out = capsys.readouterr().out
    bc, dagger = summary["bc_value_per_run"][0], summary["dagger_value_per_run"][0]
    assert bc == dagger  # one round: DAgger's data are the expert's first episode
    assert f"| 1 | {summary['labels'][0]} | {benchmark.mean_se(bc)} | {benchmark.mean_se(dagger)} |" in out
    assert figure.is_file() and f"expert {summary['expert_value']:.0f}" in out
    assert benchmark.mean_se([1.0, 3.0]) == "2 ± 1"


# --------------------------------------------------------------------------- --device
FINITE_TINY = ["--horizons", "3", "6", "--rounds", "2", "--episodes-per-round", "2", "--runs", "3", "--fit-steps",
               "40", "--error", "0.1", "--no-progress"]


@pytest.mark.parametrize("device", ["cpu", "auto"])
def test_the_recipe_takes_a_device_and_gives_the_same_numbers_here(tmp_path, device):
    default = run_recipe("imitation", [*FINITE_TINY, "--out", str(tmp_path / "default")])
    given = run_recipe("imitation", [*FINITE_TINY, "--device", device, "--out", str(tmp_path / device)])
    for key in ("bc_value", "dagger_value", "bc_gap", "dagger_gap", "expert_value"):
        assert given[key] == default[key], key


@pytest.mark.parametrize("device, named", [("tpu", "must be one of"), ("cuda:3", "not available")])
def test_an_unknown_or_unavailable_device_exits_2_naming_it(tmp_path, capsys, device, named):
    with pytest.raises(SystemExit) as exit_info:
        run_recipe("imitation", ["--device", device, "--out", str(tmp_path / "run")])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert "--device" in err and named in err and "available here: cpu" in err
    assert not (tmp_path / "run").exists()


def test_learners_apart_from_their_acting_copies_learn_the_same(tmp_path, monkeypatch, balance_run):
    """The GPU layout forced on the CPU: DAgger's learner plays as a copy refreshed after every fit, and the
    evaluations score copies; the numbers are those of the shared learner (a stale copy would play the previous
    round's policy)."""
    from components.imitation import comparison, dagger
    from fakes import force_acting_copy

    expert = CheckpointExpert(balance_run, joint_actions=True)
    shared = compare_imitation_with_expert(expert, **SMALL, seed=4)
    copies = force_acting_copy(monkeypatch, dagger, comparison)
    split = compare_imitation_with_expert(expert, **SMALL, seed=4, device="cpu")
    assert copies
    assert all(torch.equal(a, b) for a, b in zip(split.dagger_value, shared.dagger_value))
    assert all(torch.equal(a, b) for a, b in zip(split.bc_value, shared.bc_value))
