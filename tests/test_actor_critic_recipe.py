"""The actor_critic recipe: smoke runs on every task kind, --lmbda 0 = the one-step run, outputs and flags, and (slow)
learning on the 4x3 grid measured by the exact value of the learned policies."""

from __future__ import annotations

import csv
import json

import pytest
import torch

from recipes import run_recipe

REQUIRED = {"recipe", "task", "seed", "env_steps", "episodes", "wall_time_s", "status"}


def run(tmp_path, *argv, name="run"):
    summary = run_recipe("actor_critic", [*argv, "--out", str(tmp_path / name), "--no-progress"])
    folder = tmp_path / name
    with open(folder / "metrics.csv") as file:
        rows = list(csv.DictReader(file))
    return summary, json.loads((folder / "summary.json").read_text()), rows, folder


def test_gridworld_default_task_smoke(tmp_path):
    summary, written, rows, folder = run(tmp_path, "--runs", "2", "--episodes", "3")
    assert REQUIRED <= set(written) and written["status"] == "finished" and written["recipe"] == "actor_critic"
    assert written["task"] == "gridworld-4x3" and written["episodes"] == 2 * 2 * 3 and written["env_steps"] > 0
    assert written["lmbda"] is None and written["optimal_value"] == pytest.approx(0.705, abs=1e-3)
    for name in ("ac_0.2_w_0.2", "ac_2^0_w_0.2"):
        for key in ("final_mean_return", "mean_return", "policy_value"):
            assert f"{key}_{name}" in written and f"{key}_{name}_se" in written
        assert f"return_{name}" in rows[0] and f"return_{name}_se" in rows[0]
    assert len(rows) == 3
    assert {"returns.png", "action_probabilities.png", "action_probabilities.txt", "config.json"} <= \
        {p.name for p in folder.iterdir()}
    state = torch.load(folder / "checkpoint.pt", weights_only=True)
    assert state["actor"]["table"].shape[0] == 4 and state["critic"]["table"].shape[0] == 4
    assert state["critic"]["table"].abs().sum() > 0  # the critic learned


def test_short_corridor_smoke_records_p_right_per_episode(tmp_path):
    _, written, rows, folder = run(tmp_path, "--task", "short-corridor", "--runs", "3", "--episodes", "4")
    names = ["ac_2^-9_w_2^-4", "ac_2^-7_w_2^-4"]
    for name in names:
        assert 0 < written[f"final_p_right_{name}"] < 1 and f"policy_value_{name}" in written
    assert len(rows) == 4 and {f"p_right_{n}" for n in names} <= set(rows[0])
    state = torch.load(folder / "checkpoint.pt", weights_only=True)
    assert state["p_right"].shape == (6, 4) and not state["p_right"].isnan().any()
    assert state["critic"]["table"].shape == (6, 4)  # the critic sees the corridor's 4 states (the actor does not)
    assert (folder / "action_probabilities.png").exists()


@pytest.mark.parametrize("task", ["gridworld-4x3", "short-corridor"])
def test_lambda_zero_is_the_one_step_run(tmp_path, task):
    """Same seed: the traces at λ = 0 take the same actions as the one-step SGD step of ActorCriticLoss (returns,
    env steps and the critic equal exactly); θ agrees to float32 rounding (α·((Iδ)·∇ln π) against α·δ·(I·∇ln π):
    measured 5e-7 after 3 runs x 40 episodes), and so J(θ) to a relative 1e-5 (the corridor's J is steep at small
    π(right): 1.3e-5 apart at J = −28)."""
    flags = ["--task", task, "--runs", "3", "--episodes", "10", "--seed", "5"]
    _, one, rows, a = run(tmp_path, *flags, name="one")
    _, zero, rows_zero, b = run(tmp_path, *flags, "--lmbda", "0", name="zero")
    assert zero["lmbda"] == 0 and one["env_steps"] == zero["env_steps"] and one["episodes"] == zero["episodes"]
    for key, value in one.items():
        if key.startswith(("final_mean_return_", "mean_return_", "policy_value_", "final_p_right_")):
            other = zero[key.replace("_ac_", "_ac_lambda_0_")]
            assert other == (value if "return" in key else pytest.approx(value, rel=1e-5, abs=1e-5)), key
    for row, row_zero in zip(rows, rows_zero, strict=True):
        assert [v for k, v in row.items() if k.startswith("return")] == \
            [v for k, v in row_zero.items() if k.startswith("return")]
    state, state_zero = (torch.load(f / "checkpoint.pt", weights_only=True) for f in (a, b))
    assert torch.equal(state["episode_stats"]["returns"], state_zero["episode_stats"]["returns"])
    torch.testing.assert_close(state_zero["critic"], state["critic"], rtol=0, atol=1e-6)
    torch.testing.assert_close(state_zero["actor"], state["actor"], rtol=0, atol=1e-5)


def test_traces_smoke(tmp_path):
    _, written, _, _ = run(tmp_path, "--lmbda", "0.8", "--runs", "2", "--episodes", "3", "--alpha", "0.5")
    assert written["lmbda"] == 0.8 and "policy_value_ac_lambda_0.8_2^-1_w_0.2" in written


def test_cartpole_smoke(tmp_path):
    _, written, rows, folder = run(tmp_path, "--task", "CartPole-v1", "--runs", "2", "--episodes", "2",
                                   "--hidden", "16")
    assert written["episodes"] == 4 and "greedy_return_ac_0.0005_w_0.01" in written and written["runs_independent"]
    assert len(rows) == 2 and (folder / "checkpoint.pt").exists()


def test_cartpole_lambda_one_is_reinforce_with_a_baseline(tmp_path):
    """On a network --lmbda trains from whole episodes with the λ-return as the target (ActorCriticLoss(lmbda=),
    Adam). At λ = 1 the λ-return of an episode that terminates is its return, so the run is the reinforce
    recipe's --baseline run at the same step sizes and seed: the same episodes and the same parameters (to float32
    rounding of the two return recursions). Untrained CartPole episodes last 9-40 steps: none is cut at 500."""
    flags = ["--task", "CartPole-v1", "--runs", "2", "--episodes", "3", "--hidden", "16", "--alpha", "0.01",
             "--alpha-w", "0.02", "--seed", "3"]
    _, written, rows, folder = run(tmp_path, *flags, "--lmbda", "1")
    assert written["lmbda"] == 1 and len(rows) == 3 and written["episodes"] == 6
    assert "greedy_return_ac_lambda_1_0.01_w_0.02" in written
    run_recipe("reinforce", [*flags, "--baseline", "--out", str(tmp_path / "reinforce"), "--no-progress"])
    reinforce = json.loads((tmp_path / "reinforce" / "summary.json").read_text())
    assert reinforce["env_steps"] == written["env_steps"]
    ours, theirs = (torch.load(f / "checkpoint.pt", weights_only=True) for f in (folder, tmp_path / "reinforce"))
    assert torch.equal(ours["episode_stats"]["returns"], theirs["episode_stats"]["returns"])
    torch.testing.assert_close(ours["actor"], theirs["actor"], rtol=0, atol=1e-5)
    torch.testing.assert_close(ours["critic"], theirs["critic"], rtol=0, atol=1e-5)


def test_cartpole_lambda_differs_from_one_step_and_from_lambda_one(tmp_path):
    """The same first episodes (same seed) give different critics after the update at λ = 0, 0.9 and 1: λ reaches
    the target."""
    flags = ["--task", "CartPole-v1", "--runs", "2", "--episodes", "3", "--hidden", "16", "--seed", "3"]
    states = {}
    for lmbda in ("0", "0.9", "1"):
        _, written, _, folder = run(tmp_path, *flags, "--lmbda", lmbda, name=f"l{lmbda}")
        states[lmbda] = torch.load(folder / "checkpoint.pt", weights_only=True)["critic"]
    first = next(iter(states["0"]))
    assert not torch.allclose(states["0"][first], states["0.9"][first])
    assert not torch.allclose(states["0.9"][first], states["1"][first])


def test_dm_control_smoke_with_video_and_traces(tmp_path):
    pytest.importorskip("dm_control")
    _, written, _, folder = run(tmp_path, "--task", "cartpole-balance", "--runs", "2", "--episodes", "1",
                                "--max-steps", "20", "--video", "--lmbda", "0.5")
    assert written["env_steps"] == 2 * 20 * 4  # agent steps x action repeat
    assert "greedy_return_ac_lambda_0.5_0.01_w_0.004" in written and (folder / "greedy_policy.gif").exists()


@pytest.mark.parametrize("argv, flag", [
    (["--alpha", "0"], "--alpha"), (["--alpha-w", "-1"], "--alpha-w"), (["--lmbda", "1.5"], "--lmbda"),
    (["--task", "CartPole-v1", "--lmbda", "-0.5"], "--lmbda"), (["--task", "CartPole-v1", "--alpha", "0.1", "0.2"],
                                                                "--alpha"),
    (["--p-right", "0.2"], "--p-right"), (["--task", "short-corridor", "--p-right", "1"], "--p-right"),
    (["--optimizer", "adam"], "--optimizer"), (["--video"], "--video"), (["--task", "nowhere"], "--task"),
    (["--runs", "0"], "--runs"), (["--gamma", "2"], "--gamma"), (["--floor", "0.7"], "--floor"),
    (["--action-repeat", "2"], "--action-repeat"),
])
def test_bad_flags_name_the_flag_and_leave_no_run_folder(tmp_path, capsys, argv, flag):
    with pytest.raises(SystemExit) as exit_info:
        run_recipe("actor_critic", argv + ["--out", str(tmp_path / "x")])
    assert exit_info.value.code == 2 and flag in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


# ----------------------------------------------------------------------------- learning (slow)
@pytest.mark.slow
@pytest.mark.parametrize("lmbda", [None, "0.8"])
def test_actor_critic_approaches_the_optimum_on_the_4x3_grid(tmp_path, lmbda):
    """From the uniform policy (J = −1.587) to near v* = 0.705 in 1000 episodes (~25 s each), one-step and λ = 0.8.

    Measured with `python -m recipes actor_critic --runs 10 --episodes 1000 --alpha 1 [--lmbda 0.8] --seed S`,
    the exact J(θ) of the 10 learned softmax tables (policy_objective), S = 1, 2, 3: one-step mean 0.7014, 0.7000,
    0.6943 (s.e. 0.0002, 0.0014, 0.0027; the worst run 0.6813), λ = 0.8: 0.6969, 0.6975, 0.6984 (s.e. ~0.002; the
    worst run 0.6796). The bounds: the mean within 0.03 of v* (about 3 times the worst seed's gap of 0.011), every
    run above 0.6 (the worst measured 0.68, two thirds of the way from there to 0.6 would still be 99 % of the way
    up from the start)."""
    from components.envs import make_env
    from components.planning import policy_objective, value_iteration

    argv = ["--runs", "10", "--episodes", "1000", "--alpha", "1", "--seed", "1"] + (["--lmbda", lmbda] if lmbda else [])
    _, written, _, folder = run(tmp_path, *argv)
    model = make_env("gridworld-4x3").model
    uniform = torch.full((model.n_states, model.n_actions), 1.0 / model.n_actions, dtype=torch.float64)
    start = policy_objective(model, uniform, 1.0).item()
    optimum = (model.initial.double() * value_iteration(model, 1.0).values).sum().item()
    assert start == pytest.approx(-1.587, abs=1e-3) and written["optimal_value"] == pytest.approx(optimum)
    theta = torch.load(folder / "checkpoint.pt", weights_only=True)["actor"]["table"].double()
    values = policy_objective(model, torch.softmax(theta, -1), 1.0)  # [runs]: J(θ) of every learned policy
    name = "ac_2^0_w_0.2" if lmbda is None else f"ac_lambda_{lmbda}_2^0_w_0.2"
    assert written[f"policy_value_{name}"] == pytest.approx(values.mean().item(), abs=1e-5)
    assert optimum - 0.03 < values.mean().item() <= optimum + 1e-9
    assert values.min().item() > 0.6
