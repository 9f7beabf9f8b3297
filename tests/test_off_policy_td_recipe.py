"""The off_policy_td recipe: outputs, identities between corrections, and what the comparison shows."""

from __future__ import annotations

import csv
import json

import pytest
import torch

from components.envs import make_env
from components.planning import policy_evaluation
from recipes import run_recipe

TINY = ["--frames", "480", "--runs", "3", "--evaluations", "5", "--no-progress"]


def test_recipe_smoke_writes_its_outputs(tmp_path):
    summary = run_recipe("off_policy_td", TINY + ["--out", str(tmp_path)])
    saved = json.loads((tmp_path / "summary.json").read_text())
    assert summary == saved and summary["status"] == "finished"
    assert summary["recipe"] == "off_policy_td" and summary["task"] == "gridworld-4x3"
    assert summary["env_steps"] == 480 * 3 and summary["episodes"] > 0
    for correction in ("one-step", "is", "tree_backup", "retrace"):
        assert summary[f"final_rms_error_{correction}"] > 0
        assert summary[f"diverged_runs_{correction}"] == 0
    with open(tmp_path / "metrics.csv") as f:
        rows = list(csv.DictReader(f))
    assert [int(r["frames"]) for r in rows] == [96, 192, 288, 384, 480]
    assert (tmp_path / "rms_error.png").stat().st_size > 1000
    checkpoint = torch.load(tmp_path / "checkpoint.pt", weights_only=True)
    assert checkpoint["data"].batch_size == torch.Size([3, 480])


def test_the_data_is_the_behaviour_policys_and_q_pi_is_exact(tmp_path):
    run_recipe("off_policy_td", TINY + ["--behaviour-epsilon", "0.5", "--out", str(tmp_path)])
    checkpoint = torch.load(tmp_path / "checkpoint.pt", weights_only=True)
    data, q_pi, target = checkpoint["data"], checkpoint["q_pi"], checkpoint["target_policy"]
    # μ = 0.5-greedy over 4 actions: log μ is log(0.625) for the greedy action, log(0.125) otherwise.
    log_mu = data["action_log_prob"].exp()
    assert set(log_mu.unique().round(decimals=6).tolist()) <= {0.625, 0.125, 0.5 / 4 + 0.5 / 2, 0.5 / 4 + 0.5 / 3, 0.25}
    # π = 0.1-greedy with respect to Q*: rows sum to 1, the greedy action has 0.925.
    assert torch.allclose(target.sum(-1), torch.ones(len(target), dtype=target.dtype))
    assert torch.allclose(target.amax(-1), torch.full((len(target),), 0.925, dtype=target.dtype))
    model = make_env("gridworld-4x3").model
    assert torch.allclose(q_pi, policy_evaluation(model, target).q_values)


def test_with_a_deterministic_target_tree_backup_retrace_and_q_lambda_coincide(tmp_path):
    # π deterministic: c = λπ(a|s) = λ min(1, π/μ) = λ 1[a = π(s)], so the three learn the same Q exactly.
    summary = run_recipe("off_policy_td", TINY + ["--target-epsilon", "0", "--corrections", "tree_backup", "retrace",
                                                  "q_lambda", "is", "--out", str(tmp_path)])
    curves = torch.load(tmp_path / "checkpoint.pt", weights_only=True)["rms_error_curves"]
    assert torch.allclose(curves["tree_backup"], curves["retrace"], rtol=0, atol=1e-12)
    assert torch.allclose(curves["tree_backup"], curves["q_lambda"], rtol=0, atol=1e-12)
    assert not torch.allclose(curves["tree_backup"], curves["is"])
    assert summary["final_rms_error_q_lambda"] == pytest.approx(summary["final_rms_error_retrace"], abs=1e-12)


@pytest.mark.parametrize("flags, name", [
    (["--corrections", "q_lambda"], "--target-epsilon 0"),
    (["--corrections", "vtrace"], "--corrections"),
    (["--lmbda", "1.5"], "--lmbda"),
    (["--alpha", "0"], "--alpha"),
    (["--behaviour-epsilon", "0"], "coverage"),
])
def test_bad_flags_are_named(tmp_path, capsys, flags, name):
    with pytest.raises(SystemExit) as exit_info:
        run_recipe("off_policy_td", flags + ["--out", str(tmp_path)])
    assert exit_info.value.code == 2
    assert name in capsys.readouterr().err


@pytest.mark.slow
def test_traces_learn_faster_than_one_step_and_importance_sampling_is_the_noisiest(tmp_path):
    # The book preset: gridworld-4x3, μ uniform, π 0.1-greedy(Q*), λ = 0.9, α = 0.05, 20 runs x 20 000 steps.
    # Measured (`python -m recipes off_policy_td --preset book --seed S`, S = 0, 1, 2), RMS error after 4800 steps:
    # one-step 0.464, 0.464, 0.449 (s.e. ~0.009); tree backup 0.377, 0.366, 0.358; Retrace 0.356, 0.343,
    # 0.335; IS 0.31-0.58 (s.e. 0.05-0.22). After 20 000 steps: one-step, tree backup and Retrace all
    # 0.045-0.056 (s.e. 0.003), IS 0.18-0.35 (s.e. 0.03-0.12), no run diverged.
    # The comparisons are paired (every correction learns from the same data), so they are tested on the
    # per-run differences, with tolerances of ~3 standard errors of those differences.
    summary = run_recipe("off_policy_td", ["--preset", "book", "--out", str(tmp_path), "--no-progress"])
    checkpoint = torch.load(tmp_path / "checkpoint.pt", weights_only=True)
    curves, points = checkpoint["rms_error_curves"], checkpoint["points"]
    early = int((points == summary["early_frames"]).nonzero())

    def paired(a, b, j):
        difference = curves[a][:, j] - curves[b][:, j]
        return difference.mean().item(), difference.std().item() / len(difference) ** 0.5

    gain, se = paired("one-step", "retrace", early)  # measured ~0.11
    assert gain > 3 * se and gain > 0.05, (gain, se)
    gain, se = paired("one-step", "tree_backup", early)  # measured ~0.09
    assert gain > 3 * se and gain > 0.04, (gain, se)
    gain, se = paired("tree_backup", "retrace", early)  # measured ~0.02: Retrace keeps more of the trace
    assert gain > 0, (gain, se)
    assert summary["final_rms_error_is"] > 2 * summary["final_rms_error_retrace"]
    assert curves["is"][:, -1].std() > 5 * curves["retrace"][:, -1].std()  # the variance of IS
    assert summary["final_rms_error_retrace"] < summary["early_rms_error_one-step"] / 5  # errors fall
