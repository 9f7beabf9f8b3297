"""The a2c and trpo recipes (the on-policy template of components.io.on_policy, which tests/test_ppo_recipe.py
tests through ppo): what each iteration does, the exact resume for each, bad flags."""

from __future__ import annotations

import csv

import pytest
import torch

pytest.importorskip("dm_control")

from recipes import a2c, ppo, trpo  # noqa: E402

TINY = ["--num-envs", "4", "--steps-per-env", "25", "--max-steps", "50", "--hidden", "16", "16", "--eval-every",
        "200", "--eval-episodes", "1", "--no-progress"]
RECIPES = {"a2c": a2c, "trpo": trpo, "ppo": ppo}


def _run(tmp_path, recipe, name, *flags):
    extra = ["--epochs", "2", "--minibatch-size", "32"] if recipe == "ppo" else []
    return RECIPES[recipe].main([*TINY, *extra, "--out", str(tmp_path / name), *flags])


def _rows(folder):
    with open(folder / "metrics.csv") as file:
        return [row for row in csv.DictReader(file) if row.get("iteration")]


def _state(folder):
    return torch.load(folder / "checkpoint" / "state.pt", weights_only=True)


def test_a2c_takes_one_gradient_step_per_batch(tmp_path):
    summary = _run(tmp_path, "a2c", "run", "--frames", "400")
    assert summary["iterations"] == 4 and summary["updates"] == 4 and summary["status"] == "finished"
    rows = _rows(tmp_path / "run")
    assert len(rows) == 4 and all(row["loss_objective"] and row["loss_critic"] for row in rows)


def test_trpo_keeps_every_accepted_step_inside_the_kl_radius(tmp_path):
    summary = _run(tmp_path, "trpo", "run", "--frames", "400", "--max-kl", "0.005", "--critic-epochs", "2",
                   "--critic-minibatch-size", "50")
    assert summary["iterations"] == 4 and summary["updates"] == 4 * 2 * 2  # the critic's steps
    rows = _rows(tmp_path / "run")
    accepted = [row for row in rows if row["step_accepted"] == "1"]
    assert accepted, "no trust-region step was accepted"
    for row in accepted:
        assert 0 < float(row["kl"]) <= 0.005 * (1 + 1e-6) and float(row["surrogate_gain"]) > 0


def test_trpo_moves_the_policy_by_the_trust_region_not_by_adam(tmp_path):
    """Adam holds the critic's parameters only: its state has one entry per critic tensor."""
    _run(tmp_path, "trpo", "run", "--frames", "100", "--critic-epochs", "1")
    state = _state(tmp_path / "run")
    n_critic = sum(1 for key in state["loss"] if key.startswith("critic"))
    assert len(state["optimizer"]["state"]) == n_critic
    assert any(key.startswith("actor") for key in state["loss"])


@pytest.mark.parametrize("recipe", ["a2c", "trpo"])
def test_a_resumed_run_equals_an_uninterrupted_one(tmp_path, recipe):
    flags = ["--no-anneal-lr"] + (["--critic-epochs", "2"] if recipe == "trpo" else [])
    whole = _run(tmp_path, recipe, "whole", "--frames", "400", *flags)
    _run(tmp_path, recipe, "first", "--frames", "200", "--checkpoint-every", "100", *flags)
    resumed = _run(tmp_path, recipe, "second", "--frames", "400", "--resume", str(tmp_path / "first"), *flags)
    for key in ("env_steps", "updates", "episodes", "greedy_return", "evaluations"):
        assert resumed[key] == whole[key], key
    a, b = _state(tmp_path / "whole"), _state(tmp_path / "second")
    for name, value in a["loss"].items():
        torch.testing.assert_close(b["loss"][name], value, rtol=0, atol=0, msg=name)
    assert (tmp_path / "second" / "metrics.csv").read_text() == (tmp_path / "whole" / "metrics.csv").read_text()


@pytest.mark.parametrize("recipe, flags, name", [
    ("trpo", ["--max-kl", "0"], "--max-kl"), ("trpo", ["--backtrack-ratio", "1"], "--backtrack-ratio"),
    ("trpo", ["--cg-iterations", "0"], "--cg-iterations"), ("a2c", ["--lmbda", "1.5"], "--lmbda"),
    ("a2c", ["--task", "gridworld-4x3"], "--task"),
])
def test_bad_flags_are_named(tmp_path, capsys, recipe, flags, name):
    with pytest.raises(SystemExit) as exit_info:
        RECIPES[recipe].main([*flags, "--out", str(tmp_path / "x")])
    assert exit_info.value.code == 2 and name in capsys.readouterr().err
    assert not (tmp_path / "x").exists()
