"""SARSA(λ) and Watkins's Q(λ) recipe: identities with one-step SARSA, outputs."""

import json

import pytest
import torch

from recipes import run_recipe


def final_table(tmp_path, name, argv):
    summary = run_recipe(name, argv + ["--out", str(tmp_path / name), "--no-progress"])
    solution = json.loads((tmp_path / name / "solution.json").read_text())
    return summary, torch.tensor(solution["values"]), torch.tensor(solution["policy"])


COMMON = ["--task", "cliff-walking", "--episodes", "15", "--runs", "3", "--alpha", "0.5", "--seed", "4"]


def test_lambda_zero_is_one_step_sarsa(tmp_path):
    """λ = 0 leaves only e = ∇Q(S, A): the traces update is SARSA's update, number for number."""
    _, values_traces, policy_traces = final_table(tmp_path, "sarsa_lambda", COMMON + ["--lmbda", "0"])
    _, values_sarsa, policy_sarsa = final_table(tmp_path, "sarsa", COMMON)
    torch.testing.assert_close(values_traces, values_sarsa)
    assert torch.equal(policy_traces, policy_sarsa)


def test_watkins_with_a_greedy_policy_is_sarsa_lambda(tmp_path):
    """With ε = 0 every A' is greedy: no trace is ever cut and max Q(S', ·) = Q(S', A')."""
    greedy = COMMON + ["--epsilon", "0", "--lmbda", "0.8", "--max-steps", "3000"]
    _, watkins, _ = final_table(tmp_path / "w", "sarsa_lambda", greedy + ["--bootstrap", "q_learning"])
    _, sarsa_lambda, _ = final_table(tmp_path / "s", "sarsa_lambda", greedy)
    torch.testing.assert_close(watkins, sarsa_lambda)


def test_traces_speed_up_learning_on_windy_gridworld(tmp_path):
    """λ = 0.9 propagates each reward back along the path: the first episodes end sooner than with λ = 0."""
    argv = ["--task", "windy-gridworld", "--episodes", "10", "--runs", "8", "--alpha", "0.1", "--seed", "1"]
    with_traces = run_recipe("sarsa_lambda", argv + ["--lmbda", "0.9", "--out", str(tmp_path / "a"), "--no-progress"])
    without = run_recipe("sarsa_lambda", argv + ["--lmbda", "0", "--out", str(tmp_path / "b"), "--no-progress"])
    difference = without["time_steps_mean"] - with_traces["time_steps_mean"]
    assert difference > 3 * (without["time_steps_se"] ** 2 + with_traces["time_steps_se"] ** 2) ** 0.5


def test_bad_flags(tmp_path, capsys):
    for argv, flag in ((["--lmbda", "1.5"], "--lmbda"), (["--trace", "dutch"], "--trace"),
                       (["--bootstrap", "expected_sarsa"], "--bootstrap")):
        with pytest.raises(SystemExit) as exit_info:
            run_recipe("sarsa_lambda", argv + ["--out", str(tmp_path / "x")])
        assert exit_info.value.code == 2 and flag in capsys.readouterr().err
