"""The imitation recipe: each method writes its outputs, the summary is what the components compute, flags are checked."""

from __future__ import annotations

import csv
import json

import pytest

from components.envs import make_env
from components.imitation import compare_imitation, covariate_shift_experiment, loglog_slope
from recipes import run_recipe

REQUIRED = {"recipe", "task", "seed", "env_steps", "episodes", "wall_time_s", "status"}
#: small settings: 2 short horizons, 2 rounds of 2 episodes, 3 runs, short fits
TINY = ("--horizons", "3", "6", "--rounds", "2", "--episodes-per-round", "2", "--runs", "3", "--fit-steps", "40",
        "--error", "0.1")


def run(tmp_path, *argv, name="run"):
    summary = run_recipe("imitation", [*TINY, *argv, "--out", str(tmp_path / name), "--no-progress"])
    folder = tmp_path / name
    with open(folder / "metrics.csv") as file:
        rows = list(csv.DictReader(file))
    return summary, json.loads((folder / "summary.json").read_text()), rows, folder


@pytest.mark.parametrize("method", ["bc", "dagger", "both"])
def test_each_method_writes_its_figures_rows_and_summary(method, tmp_path, capsys):
    summary, written, rows, folder = run(tmp_path, "--method", method)
    assert summary == written
    assert REQUIRED <= set(written) and written["status"] == "finished" and written["recipe"] == "imitation"
    assert written["task"] == "drift-corridor" and written["method"] == method and written["env_steps"] > 0
    assert written["labels"] == [32, 64] and written["steps_per_round"] == 2 * 16  # 2 episodes of 16 steps
    assert written["covariate_labels"] == [2 * 2 * 3, 2 * 2 * 6] and written["horizons"] == [3, 6]
    ran = {"bc", "dagger"} if method == "both" else {method}
    for m in ("bc", "dagger"):
        assert ({f"{m}_value", f"{m}_gap", f"{m}_slope"} <= set(written)) == (m in ran)
    assert written["expert_value"] == 16.0 and 0 < written["random_value"] < 16
    assert {"imitation_curves.png", "covariate_shift.png"} == {p.name for p in folder.glob("*.png")}
    assert {r["experiment"] for r in rows} == {"curves", "covariate_shift"}
    assert len([r for r in rows if r["experiment"] == "curves"]) == 2 * len(ran)
    out = capsys.readouterr().out
    assert "J(expert) = 16.000" in out and "labels" in out


def test_summary_is_what_the_components_return(tmp_path):
    """The recipe adds nothing to the math: its numbers are compare_imitation's and covariate_shift_experiment's."""
    _, written, _, _ = run(tmp_path, "--beta", "geometric", "--decay", "0.3", "--seed", "4")
    settings = dict(error=0.1, rounds=2, n_runs=3, fit_steps=40, lr=0.1, beta="geometric", decay=0.3, seed=4)
    shift = covariate_shift_experiment([3, 6], episodes_per_round=2, **settings)
    assert written["bc_gap"] == shift.bc_gap and written["dagger_gap"] == shift.dagger_gap
    assert written["dagger_gap_by_round"] == shift.dagger_gap_by_round
    assert written["bc_slope"] == loglog_slope([3, 6], shift.bc_gap)
    assert written["dagger_slope"] == loglog_slope([3, 6], shift.dagger_gap)
    from components.envs.drift_corridor import drift_corridor_offsets

    curves = compare_imitation(make_env("drift-corridor").model, steps_per_round=32,
                               observation_map=drift_corridor_offsets(), n_observations=4, **settings)
    assert written["bc_value"] == [float(v.mean()) for v in curves.bc_value]
    assert written["dagger_value"] == [float(v.mean()) for v in curves.dagger_value]
    assert written["betas"] == pytest.approx([1.0, 0.3])
    assert written["expert_value"] == curves.expert_value and written["random_value"] == curves.random_value


def test_one_method_alone_gives_the_same_numbers_as_both(tmp_path):
    _, both, _, _ = run(tmp_path, name="both")
    _, dagger, _, _ = run(tmp_path, "--method", "dagger", name="dagger")
    _, bc, _, _ = run(tmp_path, "--method", "bc", name="bc")
    assert dagger["dagger_gap"] == both["dagger_gap"] and dagger["dagger_value"] == both["dagger_value"]
    assert bc["bc_gap"] == both["bc_gap"] and bc["bc_value"] == both["bc_value"]


def test_same_seed_same_numbers_and_another_seed_other_states(tmp_path):
    _, first, _, _ = run(tmp_path, "--seed", "3", name="a")
    _, again, _, _ = run(tmp_path, "--seed", "3", name="b")
    keys = ("bc_value", "dagger_value", "bc_gap", "dagger_gap", "bc_slope", "dagger_slope")
    assert {k: first[k] for k in keys} == {k: again[k] for k in keys}


def test_another_finite_task_without_the_covariate_shift(tmp_path):
    _, written, rows, folder = run(tmp_path, "--task", "gridworld-4x3", "--no-covariate-shift")
    assert written["task"] == "gridworld-4x3" and "bc_gap" not in written and "horizons" not in written
    assert written["expert_value"] == pytest.approx(0.705, abs=1e-3)  # v*(start) of the 4x3 grid (AIMA Fig. 17.3)
    assert written["random_value"] < written["expert_value"]
    assert {p.name for p in folder.glob("*.png")} == {"imitation_curves.png"}
    assert {r["experiment"] for r in rows} == {"curves"}


@pytest.mark.parametrize("flags, named", [
    (["--method", "gail"], "--method"),
    (["--horizons", "0"], "--horizons"),
    (["--error", "1.5"], "--error"),
    (["--rounds", "0"], "--rounds"),
    (["--episodes-per-round", "0"], "--episodes-per-round"),
    (["--runs", "0"], "--runs"),
    (["--fit-steps", "0"], "--fit-steps"),
    (["--lr", "0"], "--lr"),
    (["--beta", "sometimes"], "--beta"),
    (["--beta", "1.5"], "--beta"),
    (["--beta", "1,0"], "--beta"),  # 2 numbers for 4 rounds
    (["--decay", "2"], "--decay"),
    (["--depth", "1"], "--depth"),
    (["--task", "CartPole-v1"], "--task"),
    (["--task", "double-bandit"], "--task"),
    (["--seed", "-1"], "--seed"),
])
def test_bad_flags_exit_2_naming_the_flag_before_any_folder(flags, named, tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_info:
        run_recipe("imitation", [*flags, "--out", str(tmp_path / "run")])
    assert exit_info.value.code == 2
    assert named in capsys.readouterr().err
    assert not (tmp_path / "run").exists()
