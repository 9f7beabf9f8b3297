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


def test_one_hot_features_give_the_tables_numbers(tmp_path):
    """A linear head over one-hot states is a table (S&B §9.3): the same curve rows and the same greedy
    values, to the bit, through the same loss, actor and trace updater."""
    argv = COMMON + ["--lmbda", "0.8", "--trace", "replacing"]
    table, values_table, policy_table = final_table(tmp_path / "t", "sarsa_lambda", argv + ["--features", "table"])
    one_hot, values_one_hot, policy_one_hot = final_table(tmp_path / "o", "sarsa_lambda", argv + ["--features", "one_hot"])
    assert torch.equal(values_table, values_one_hot) and torch.equal(policy_table, policy_one_hot)
    rows = [(tmp_path / kind / "sarsa_lambda" / "metrics.csv").read_text() for kind in ("t", "o")]
    assert rows[0] == rows[1] and rows[0].count("\n") > 15
    assert (table["features"], one_hot["features"]) == ("table", "one_hot")
    assert table["final_mean_return"] == one_hot["final_mean_return"]


def test_the_head_sets_the_defaults_and_refuses_flags_of_other_heads():
    from recipes.sarsa_lambda import Config

    windy = Config()
    assert (windy.features, windy.lmbda, windy.trace, windy.alpha, windy.episodes, windy.runs) == (
        "table", (0.9,), "accumulating", 0.1, 100, 10)
    car = Config(task="mountain-car")
    assert (car.features, car.lmbda, car.trace, car.alpha, car.gamma) == ("tiles", (0.0, 0.9), "replacing", 0.5, 1.0)
    assert Config(task="mountain-car", features="table").state_bins == 6
    for kwargs, flag in ((dict(features="tiles"), "finite MDP"), (dict(lmbda=(0.0, 0.9)), "--lmbda takes one value"),
                         (dict(task="mountain-car", state_bins=4), "--state-bins"),
                         (dict(observation_low=(0.0,), observation_high=(1.0,)), "--observation-low"),
                         (dict(alpha=1.5), "--alpha"), (dict(features="grid"), "--features")):
        with pytest.raises(ValueError, match=flag):
            Config(**kwargs)
    assert Config(task="mountain-car", alpha=1.5).alpha == 1.5  # α per tiling: above 1 is the book's axis
