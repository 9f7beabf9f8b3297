"""Smoke and behaviour tests of the recipes: flags, outputs, printed tables, learning of model_based."""

import csv
import json
import subprocess
import sys

import pytest

from recipes import available_recipes, run_recipe

REQUIRED_SUMMARY_KEYS = {"recipe", "task", "seed", "env_steps", "episodes", "wall_time_s", "status"}


def read_outputs(folder):
    summary = json.loads((folder / "summary.json").read_text())
    config = json.loads((folder / "config.json").read_text())
    with open(folder / "metrics.csv") as f:
        rows = list(csv.DictReader(f))
    return summary, config, rows


def test_first_recipes_are_listed():
    assert {"value_iteration", "policy_iteration", "model_based"} <= set(available_recipes())


@pytest.mark.parametrize("recipe", ["value_iteration", "policy_iteration"])
def test_planning_recipe_prints_and_saves_the_4x3_solution(recipe, tmp_path, capsys):
    summary = run_recipe(recipe, ["--task", "gridworld-4x3", "--out", str(tmp_path), "--no-progress"])
    printed = capsys.readouterr().out
    assert "0.812" in printed and "0.388" in printed  # the value table
    assert "→    →    →    +1" in printed  # the policy
    summary_file, config, rows = read_outputs(tmp_path)
    assert summary == summary_file
    assert REQUIRED_SUMMARY_KEYS <= set(summary) and summary["status"] == "finished"
    assert summary["converged"] is True
    assert summary["start_value"] == pytest.approx(0.705, abs=1e-3)
    assert config["task"] == "gridworld-4x3"
    assert len(rows) == summary.get("sweeps", summary.get("iterations"))  # one metrics row per sweep/iteration
    if recipe == "value_iteration":
        assert float(rows[-1]["max_value_change"]) < 1e-8  # stopped by the tolerance
    for picture in ("policy.png", "convergence.png"):
        assert (tmp_path / picture).stat().st_size > 1000
    solution = json.loads((tmp_path / "solution.json").read_text())
    assert len(solution["values"]) == 11 and solution["action_names"][0] == "up"


@pytest.mark.parametrize("task", ["blackjack", "double-bandit", "random-walk-19", "windy-gridworld-stochastic"])
def test_value_iteration_runs_on_other_tasks(task, tmp_path):
    summary = run_recipe("value_iteration", ["--task", task, "--out", str(tmp_path), "--no-progress"])
    assert summary["task"] == task
    assert (tmp_path / "policy.png").exists()
    if task == "double-bandit":  # finite horizon: 100 sweeps are its exact 100-step values
        assert summary["sweeps"] == 100 and summary["start_value"] == pytest.approx(150.0)


def test_bad_flags_exit_with_code_2_naming_the_flag(tmp_path, capsys):
    for argv, flag in ((["--gamma", "1.5"], "--gamma"), (["--task", "gridworld-9x9"], "--task"),
                       (["--tol", "0"], "--tol")):
        with pytest.raises(SystemExit) as exit_info:
            run_recipe("value_iteration", argv + ["--out", str(tmp_path / "x")])
        assert exit_info.value.code == 2
        assert flag in capsys.readouterr().err


def test_model_based_planned_policy_approaches_the_optimum(tmp_path):
    summary = run_recipe("model_based", ["--task", "gridworld-4x3", "--frames", "20000", "--runs", "8",
                                         "--out", str(tmp_path), "--no-progress"])
    _, _, rows = read_outputs(tmp_path)
    first_gap = float(rows[0]["optimal_value"]) - float(rows[0]["planned_policy_value"])
    last_gap = summary["optimal_value"] - summary["planned_policy_value"]
    # After 100 random steps the plan is poor; after 20000 per run it is within 1% of the optimum
    # (the standard error over runs measured at this budget is about 0.001).
    assert first_gap > 0.1
    assert 0 <= last_gap < 0.01
    assert summary["env_steps"] == 8 * 20000 and summary["episodes"] > 100
    assert float(rows[-1]["model_total_variation"]) < float(rows[0]["model_total_variation"]) / 5
    assert (tmp_path / "learning_curve.png").stat().st_size > 1000


def test_same_seed_same_numbers(tmp_path):
    argv = ["--task", "cliff-walking", "--frames", "2000", "--runs", "3", "--no-progress"]
    a = run_recipe("model_based", argv + ["--out", str(tmp_path / "a")])
    b = run_recipe("model_based", argv + ["--out", str(tmp_path / "b")])
    c = run_recipe("model_based", argv[:-1] + ["--seed", "1", "--no-progress", "--out", str(tmp_path / "c")])
    assert a["planned_policy_value"] == b["planned_policy_value"]
    assert a["model_total_variation"] == b["model_total_variation"]
    assert a["model_total_variation"] != c["model_total_variation"]


def test_default_command_of_the_readme(tmp_path):
    """`python -m recipes value_iteration` (the Quickstart) prints the values and policy, in a subprocess."""
    done = subprocess.run([sys.executable, "-m", "recipes", "value_iteration", "--out", str(tmp_path / "vi")],
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert "0.812" in done.stdout and "greedy policy" in done.stdout
    assert (tmp_path / "vi" / "summary.json").exists()


@pytest.mark.parametrize("recipe,extra", [
    ("sarsa", ["--task", "windy-gridworld"]),
    ("q_learning", ["--task", "cliff-walking"]),
    ("q_learning", ["--task", "cliff-walking", "--no-compare"]),
    ("expected_sarsa", ["--task", "gridworld-4x3"]),
    ("nstep_sarsa", ["--task", "cliff-walking", "--n-steps", "3"]),
    ("q_learning", ["--task", "cliff-walking", "--no-compare", "--engine", "fused"]),  # compiles: ~1 min
])
def test_td_control_recipes_smoke(recipe, extra, tmp_path):
    summary = run_recipe(recipe, extra + ["--episodes", "4", "--runs", "2", "--out", str(tmp_path), "--no-progress"])
    summary_file, config, rows = read_outputs(tmp_path)
    assert REQUIRED_SUMMARY_KEYS <= set(summary_file) and summary_file["status"] == "finished"
    assert summary["env_steps"] > 0 and summary["episodes"] >= 8
    assert len(rows) == 4  # one row per episode index
    pictures = {p.name for p in tmp_path.glob("*.png")}
    assert ("comparison.png" in pictures) if "--no-compare" not in extra and recipe == "q_learning" \
        else {"returns.png", "episodes_vs_steps.png", "policy.png"} <= pictures


def test_td_control_flags_are_checked(tmp_path, capsys):
    for argv, flag in ((["--bootstrap", "watkins"], "--bootstrap"), (["--alpha", "0"], "--alpha"),
                       (["--epsilon", "1.5"], "--epsilon"), (["--n-steps", "0"], "--n-steps"),
                       (["--engine", "turbo"], "--engine must be one of"),
                       (["--engine", "fused", "--n-steps", "2"], "--engine fused runs"),
                       (["--engine", "fused", "--task", "mountain-car"], "--engine fused runs")):
        with pytest.raises(SystemExit) as exit_info:
            run_recipe("sarsa", argv + ["--out", str(tmp_path / "x")])
        assert exit_info.value.code == 2
        assert flag in capsys.readouterr().err
    with pytest.raises(SystemExit) as exit_info:  # traces are not in the fused engine: sarsa_lambda has no --engine
        run_recipe("sarsa_lambda", ["--engine", "fused", "--out", str(tmp_path / "x")])
    assert exit_info.value.code == 2 and "--engine" in capsys.readouterr().err


# --- runs that stop early report the progress they made and keep their work ------------------------


def _fail(*args, **kwargs):
    raise RuntimeError("failed after training")


@pytest.mark.parametrize("recipe, module, flags, episodes", [
    ("sarsa", "components.io.td_control", ["--episodes", "6", "--runs", "2"], 12),  # its report step
    ("sarsa_lambda", "recipes.sarsa_lambda", ["--episodes", "6", "--runs", "2"], 12),
    ("mc_control", "recipes.mc_control", ["--episodes", "200", "--runs", "2", "--envs-per-run", "50",
                                          "--evaluations", "4"], 400),
])
def test_a_run_that_fails_after_training_reports_its_progress_and_keeps_its_tables(
        recipe, module, flags, episodes, tmp_path, monkeypatch):
    """The summary of a failed run says how far it got (it said env_steps 0, episodes 0), the curve rows
    are in metrics.csv and the tables in the checkpoint."""
    import importlib

    import torch

    loaded = importlib.import_module(module)
    monkeypatch.setattr(loaded, "report_control" if recipe != "mc_control" else "report_solution", _fail)
    with pytest.raises(RuntimeError, match="failed after training"):
        run_recipe(recipe, [*flags, "--out", str(tmp_path / "run"), "--no-progress"])
    summary, _, rows = read_outputs(tmp_path / "run")
    assert summary["status"] == "failed" and summary["episodes"] == episodes and summary["env_steps"] > 0
    assert len(rows) >= 4
    state = torch.load(tmp_path / "run" / "checkpoint.pt", weights_only=True)
    assert state["q"]["table"].shape[0] == 2


def test_a_prediction_run_that_fails_reports_its_progress(tmp_path, monkeypatch):
    import recipes.mc_prediction as mc_prediction

    monkeypatch.setattr(mc_prediction, "plot_curves", _fail)
    with pytest.raises(RuntimeError):
        run_recipe("mc_prediction", ["--episodes", "5", "--runs", "3", "--out", str(tmp_path / "run"), "--no-progress"])
    summary, _, rows = read_outputs(tmp_path / "run")
    assert summary["status"] == "failed" and summary["episodes"] == 15 and summary["env_steps"] >= 15
    assert len(rows) == 5
