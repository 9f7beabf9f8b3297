"""Bad input is refused before anything runs (issue 17, items 7, 10 and 12): a recipe's bad flag exits with
code 2 at parse time, naming the flag, before its run folder exists; a library call with a bad argument
raises a ValueError naming the argument and what is allowed."""

from __future__ import annotations

import json
import math

import pytest
import torch

from components.checks import SEED_MAX, check_allocation, check_interval, check_positive, check_seed
from components.envs import FiniteMDP, FiniteModel, GridWorld, make_env
from components.modules import LinearQ, QTable, VTable
from components.planning import greedy_policy_from_q, policy_evaluation, policy_iteration, q_value_iteration, value_iteration
from recipes import available_recipes, load_recipe

TOO_MANY_RUNS = "100000000"  # 10^8 runs: tables of 10^10 entries and more, beyond any machine's memory

BAD_FLAGS = [
    ("value_iteration", ["--tol", "nan"], "--tol"),
    ("policy_iteration", ["--tol", "inf"], "--tol"),
    ("sarsa", ["--init", "nan"], "--init"),
    ("sarsa", ["--init", "inf"], "--init"),
    ("sarsa", ["--alpha", "nan"], "--alpha"),
    ("sarsa", ["--epsilon", "nan"], "--epsilon"),
    ("sarsa", ["--seed", "-1"], "--seed"),
    ("sarsa", ["--seed", str(2**63)], "--seed"),
    ("sarsa", ["--runs", "1e8"], "--runs"),
    ("sarsa", ["--runs", TOO_MANY_RUNS], "--runs"),
    ("q_learning", ["--init", "-inf"], "--init"),
    ("sarsa_lambda", ["--task", "mountain-car", "--alpha", "nan"], "--alpha"),
    ("sarsa_lambda", ["--task", "mountain-car", "--alpha", "inf"], "--alpha"),
    ("sarsa_lambda", ["--task", "mountain-car", "--init", "nan"], "--init"),
    ("sarsa_lambda", ["--task", "mountain-car", "--observation-low", "-inf", "0", "--observation-high", "1", "1"],
     "--observation-low"),
    ("mc_control", ["--epsilon-scale", "nan"], "--epsilon-scale"),
    ("mc_control", ["--n0", "nan"], "--n0"),
    ("mc_control", ["--near-tie", "nan"], "--near-tie"),
    ("mc_control", ["--runs", TOO_MANY_RUNS], "--runs"),
    ("mc_prediction", ["--init", "nan"], "--init"),
    ("td_prediction", ["--init", "inf"], "--init"),
    ("off_policy_mc", ["--init", "nan"], "--init"),
    ("off_policy_mc", ["--near-tie", "nan"], "--near-tie"),
    ("off_policy_td", ["--alpha", "nan"], "--alpha"),
    ("model_based", ["--runs", TOO_MANY_RUNS], "--runs"),
    ("dqn", ["--priority-beta", "5"], "--priority-beta"),
    ("dqn", ["--priority-alpha", "nan"], "--priority-alpha"),
    ("dqn", ["--priority-alpha", "1.5"], "--priority-alpha"),
    ("dqn", ["--buffer-size", "10"], "--buffer-size"),
    ("dqn", ["--updates-per-step", "inf"], "--updates-per-step"),
    ("dqn", ["--lr", "inf"], "--lr"),
    ("dqn", ["--hidden", "0"], "--hidden"),
    ("dqn", ["--task", "CartPole-v1", "--action-repeat", "2"], "--action-repeat"),
    ("dqn", ["--resume", "/nonexistent"], "--resume"),
]


def _refused_before_the_run(recipe, flags, tmp_path, monkeypatch, capsys) -> str:
    """Run the recipe on ``flags``; assert it exits with 2 and creates no folder; return its stderr."""
    monkeypatch.chdir(tmp_path)  # the default output folder runs/... would land here
    with pytest.raises(SystemExit) as exit_info:
        load_recipe(recipe).main([*flags, "--out", str(tmp_path / "run"), "--no-progress"])
    assert exit_info.value.code == 2
    assert list(tmp_path.iterdir()) == []  # no run folder, no "failed" leftover
    return " ".join(capsys.readouterr().err.replace("│", " ").split())


@pytest.mark.parametrize("recipe, flags, flag", BAD_FLAGS, ids=[f"{r} {' '.join(f)}" for r, f, _ in BAD_FLAGS])
def test_a_bad_flag_value_is_refused_at_parse_time_by_name(recipe, flags, flag, tmp_path, monkeypatch, capsys):
    message = _refused_before_the_run(recipe, flags, tmp_path, monkeypatch, capsys)
    assert flag in message


@pytest.mark.parametrize("recipe", sorted(available_recipes()))
@pytest.mark.parametrize("seed", ["-1", str(SEED_MAX + 1)])
def test_every_recipe_refuses_a_seed_outside_the_shared_range(recipe, seed, tmp_path, monkeypatch, capsys):
    message = _refused_before_the_run(recipe, ["--seed", seed], tmp_path, monkeypatch, capsys)
    assert "--seed" in message


def test_too_many_runs_names_the_flag_and_the_memory_needed(tmp_path, monkeypatch, capsys):
    message = _refused_before_the_run("sarsa", ["--runs", TOO_MANY_RUNS], tmp_path, monkeypatch, capsys)
    assert f"--runs {TOO_MANY_RUNS}" in message and "GiB of memory" in message and "broadcast" not in message


def test_dqn_runs_on_a_gymnasium_task_with_its_default_action_repeat(tmp_path):
    from recipes import dqn

    summary = dqn.main(["--task", "CartPole-v1", "--hidden", "16", "--batch-size", "32", "--buffer-size", "5000",
                        "--learning-starts", "100", "--updates-per-step", "0.25", "--eval-every", "1000",
                        "--eval-episodes", "1", "--no-progress", "--frames", "300", "--out", str(tmp_path / "run")])
    assert summary["status"] == "finished" and summary["env_steps"] == 300
    assert json.loads((tmp_path / "run" / "config.json").read_text())["action_repeat"] == 1


def test_dqn_action_repeat_default_depends_on_the_task():
    from recipes import dqn

    assert dqn.Config(task="CartPole-v1").action_repeat == 1
    assert dqn.Config(task="cartpole-balance").action_repeat == 2
    assert dqn.Config(task="cartpole-balance", action_repeat=4).action_repeat == 4


# ------------------------------------------------------------------------------------------------ checks


def test_the_shared_checks_refuse_nan_and_infinity():
    with pytest.raises(ValueError, match=r"alpha must lie in \(0, 1\], got nan"):
        check_interval(float("nan"), "alpha", 0, 1, open_low=True)
    with pytest.raises(ValueError, match="lr must be a finite number > 0, got nan"):
        check_positive(float("nan"), "lr")
    with pytest.raises(ValueError, match="lr must be > 0, got -1.0"):
        check_positive(-1, "lr")
    with pytest.raises(ValueError, match="max_grad_norm must be a number > 0, got nan"):
        check_positive(float("nan"), "max_grad_norm", allow_inf=True)
    with pytest.raises(ValueError, match="lr must be a finite number > 0, got inf"):
        check_positive(float("inf"), "lr")
    assert check_positive(float("inf"), "max_grad_norm", allow_inf=True) == math.inf
    assert check_seed(0) == 0 and check_seed(SEED_MAX) == SEED_MAX
    for bad in (-1, SEED_MAX + 1, 1.5, True):
        with pytest.raises(ValueError, match="seed must be an integer"):
            check_seed(bad)
    with pytest.raises(ValueError, match=r"the table: shape \[1000000, 1000000, 1000\] needs .* GiB"):
        check_allocation([10**6, 10**6, 1000], 4, "the table")


def test_seeds_at_the_ends_of_the_range_are_accepted_by_torch_and_numpy():
    import numpy as np

    for seed in (0, SEED_MAX):
        torch.Generator().manual_seed(seed)
        np.random.SeedSequence(seed)


# ------------------------------------------------------------------------------------------------ components


@pytest.mark.parametrize("module", [
    lambda init: QTable(5, 2, init=init),
    lambda init: VTable(5, init=init),
    lambda init: LinearQ(4, 2, init=init),
])
@pytest.mark.parametrize("init", [float("nan"), float("inf")])
def test_heads_refuse_a_non_finite_init(module, init):
    with pytest.raises(ValueError, match="init must be a finite number"):
        module(init)


def test_a_table_too_large_for_the_machine_says_how_much_memory_it_needs():
    with pytest.raises(ValueError, match=r"the Q-table: shape \[100000000, 70, 4\] needs .* GiB.*--runs"):
        QTable(70, 4, batch_shape=[10**8])
    with pytest.raises(ValueError, match="broadcastable"):  # a wrong shape is still reported as one
        QTable(3, 2, init=torch.zeros(4))


def _two_state_model_parts():
    P = torch.zeros(2, 2, 2)
    P[:, :, 1] = 1.0
    return P, torch.zeros(2, 2)


@pytest.mark.parametrize("initial, message", [
    (torch.tensor([float("nan"), 1.0]), "initial contains NaN or infinite"),
    (torch.tensor([float("inf"), 0.0]), "initial contains NaN or infinite"),
    (torch.tensor([0.25, 0.25]), "initial must sum to 1 .* got a sum of 0.5"),
    (torch.tensor([-0.5, 1.5]), "initial must be a distribution"),
])
def test_from_tensors_refuses_a_bad_start_distribution(initial, message):
    P, R = _two_state_model_parts()
    with pytest.raises(ValueError, match=message):
        FiniteModel.from_tensors(P, R, initial=initial)


def test_from_tensors_refuses_a_model_without_actions():
    with pytest.raises(ValueError, match="at least one state and one action"):
        FiniteModel.from_tensors(torch.zeros(2, 0, 2), torch.zeros(2, 0))


def test_from_tensors_keeps_accepting_a_distribution_and_defaults():
    P, R = _two_state_model_parts()
    model = FiniteModel.from_tensors(P, R, initial=torch.tensor([0.3, 0.7]))
    assert torch.allclose(model.initial, torch.tensor([0.3, 0.7]))
    assert torch.allclose(FiniteModel.from_tensors(P, R).initial, torch.tensor([0.5, 0.5]))


@pytest.mark.parametrize("action, message", [
    (torch.tensor([-1, 0]), r"'action' must hold action indices in \[0, 3\], got values from -1 to 0"),
    (torch.tensor([5, 0]), r"'action' must hold action indices in \[0, 3\], got values from 0 to 5"),
    (torch.tensor([0.7, 0.0]), r"'action' must hold integer action indices in \[0, 3\], got dtype torch.float32"),
])
def test_finite_mdp_step_refuses_an_action_that_does_not_exist(action, message):
    env = make_env("cliff-walking", batch_size=[2])
    td = env.reset()
    td["action"] = action
    with pytest.raises(ValueError, match=message):
        env.step(td)


def test_finite_mdp_step_still_takes_every_valid_action():
    env = make_env("cliff-walking", batch_size=[4])
    td = env.reset()
    td["action"] = torch.arange(4)
    assert env.step(td)["next", "observation"].shape == (4,)


@pytest.mark.parametrize("planner", [
    value_iteration, q_value_iteration, policy_iteration,
    lambda model: policy_evaluation(model, torch.zeros(2, dtype=torch.long)),
])
def test_planners_refuse_values_that_overflow(planner):
    P, _ = _two_state_model_parts()
    P[:] = 0.0
    P[:, :, 0] = 1.0  # a loop that never ends, paying 1e38 a step, γ = 1: the values overflow float32
    model = FiniteModel.from_tensors(P, torch.full((2, 2), 1e38), gamma=1.0)
    with pytest.raises(ValueError, match="the values overflowed"):
        planner(model)


def test_greedy_policy_refuses_nan_action_values():
    with pytest.raises(ValueError, match="Q contains NaN"):
        greedy_policy_from_q(torch.tensor([[0.0, float("nan")], [float("nan"), float("nan")]]))


@pytest.mark.parametrize("rows, kwargs, message", [
    ("S..G", dict(terminal_rewards={"G": 1.0}), "rows must be a sequence of strings"),
    (["S..G"], dict(terminal_rewards={".": 1.0}), "terminal_rewards keys must be single map characters"),
    (["S.GG"], dict(terminal_rewards={"GG": 1.0}), "terminal_rewards keys must be single map characters"),
    (["S..G"], dict(terminal_rewards={"G": float("nan")}), r"terminal_rewards\['G'\] must be a finite number"),
    (["S..G"], dict(terminal_rewards={"G": 1.0}, wind=[0, 0.5, 0, 0]), "wind must hold integer strengths"),
    (["S..G"], dict(terminal_rewards={"G": 1.0}, living_reward=float("inf")), "living_reward must be a finite"),
])
def test_grid_from_text_refuses_a_bad_map(rows, kwargs, message):
    with pytest.raises(ValueError, match=message):
        GridWorld.from_text(rows, **kwargs)


def test_grid_with_several_start_cells_starts_uniformly_among_them():
    env = GridWorld.from_text(["S.SG"], terminal_rewards={"G": 1.0})
    assert isinstance(env, FiniteMDP)
    assert env.initial.tolist() == [0.5, 0.0, 0.5, 0.0]
