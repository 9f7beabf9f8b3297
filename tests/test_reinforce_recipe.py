"""The reinforce recipe: smoke runs on every task kind, its outputs and flags, and (slow) the book's Figures 13.1-13.2."""

from __future__ import annotations

import csv
import json

import pytest
import torch

from recipes import run_recipe

REQUIRED = {"recipe", "task", "seed", "env_steps", "episodes", "wall_time_s", "status"}


def run(tmp_path, *argv):
    summary = run_recipe("reinforce", [*argv, "--out", str(tmp_path / "run"), "--no-progress"])
    folder = tmp_path / "run"
    with open(folder / "metrics.csv") as file:
        rows = list(csv.DictReader(file))
    return summary, json.loads((folder / "summary.json").read_text()), rows, folder


def test_short_corridor_smoke(tmp_path):
    summary, written, rows, folder = run(tmp_path, "--runs", "3", "--episodes", "4")
    assert REQUIRED <= set(written) and written["status"] == "finished" and written["recipe"] == "reinforce"
    assert written["task"] == "short-corridor" and written["episodes"] == 3 * 3 * 4 and written["env_steps"] > 0
    names = ["reinforce_2^-12", "reinforce_2^-13", "reinforce_2^-14"]
    for name in names:
        assert f"final_mean_return_{name}" in written and f"final_mean_return_{name}_se" in written
        assert 0 < written[f"final_p_right_{name}"] < 1
        assert f"policy_value_{name}" in written
    assert written["optimal_value"] == pytest.approx(-11.657, abs=1e-3)
    assert written["optimal_p_right"] == pytest.approx(0.5858, abs=1e-4)
    assert len(rows) == 4 and {f"return_{n}" for n in names} | {f"p_right_{n}" for n in names} <= set(rows[0])
    assert {"returns.png", "action_probabilities.png"} <= {p.name for p in folder.glob("*.png")}
    state = torch.load(folder / "checkpoint.pt", weights_only=True)
    assert state["actor"]["weight"].shape[0] == 9 and state["p_right"].shape == (9, 4)


def test_per_run_step_sizes_make_each_run_step_with_its_own_alpha():
    """The hook multiplies run i's gradient by α_i: one SGD step at lr = 1 moves run i by α_i times its own gradient,
    whatever the other runs did (the loss sums over runs, so run i's gradient is its own REINFORCE estimate)."""
    from components.loops import play_episodes
    from components.loops.policy_agents import build_policy_agents, per_run_step_sizes
    from components.objectives import PolicyGradientLoss

    torch.manual_seed(0)
    agents = build_policy_agents("short-corridor", 4, seed=3, p_init=0.3)
    weight = agents.actor_head.weight
    trajectory, _ = play_episodes(agents.env, agents.actor, max_steps=1000)
    loss = PolicyGradientLoss(agents.actor, gamma=1.0)
    (own,) = torch.autograd.grad(loss(trajectory.clone())["loss_actor"], weight)
    alphas = torch.tensor([0.5, 0.25, 0.125, 0.0])
    per_run_step_sizes(agents.actor_head, alphas)
    before = weight.detach().clone()
    optimizer = torch.optim.SGD(agents.actor_head.parameters(), lr=1.0)
    loss(trajectory.clone())["loss_actor"].backward()
    optimizer.step()
    torch.testing.assert_close(weight.detach() - before, -alphas.view(4, 1, 1) * own)
    assert own[:3].abs().sum() > 0 and torch.equal(weight.detach()[3], before[3])


def test_the_book_start(tmp_path):
    """Every run starts at θ = (−1.47, 1.47), π(right) = 1/(1 + e^2.94) ≈ 0.050; an update moves θ_right and θ_left
    oppositely (x(s, right) + x(s, left) = [1, 1], so Σ_a ∇ ln π(a) = 0)."""
    _, written, _, folder = run(tmp_path, "--runs", "2", "--episodes", "1", "--alpha", "0.001", "0.002")
    theta = torch.load(folder / "checkpoint.pt", weights_only=True)["actor"]["weight"].squeeze(-1)
    start = torch.tensor([-1.47, 1.47])
    step = theta - start
    assert step.abs().min() > 0
    # x(s, right) and x(s, left) sum to [1, 1]: Σ_a ∇ ln π = 0 moves both preferences oppositely
    torch.testing.assert_close(step.sum(-1), torch.zeros(4), atol=1e-6, rtol=0)
    assert written["settings"][1]["alpha"] == 0.002


def test_baseline_smoke_compares_with_plain_reinforce(tmp_path):
    _, written, rows, folder = run(tmp_path, "--baseline", "--runs", "2", "--episodes", "3")
    assert "final_mean_return_baseline_2^-9_w_2^-6" in written and "final_mean_return_reinforce_2^-13" in written
    assert "return_baseline_2^-9_w_2^-6" in rows[0]
    state = torch.load(folder / "checkpoint.pt", weights_only=True)
    critic = next(v for k, v in state["critic"].items() if k.endswith("table"))
    assert critic[:2].abs().sum() > 0 and critic[2:].abs().sum() == 0  # the plain runs' v̂ stays 0: no baseline


def test_gridworld_smoke(tmp_path):
    _, written, rows, folder = run(tmp_path, "--task", "gridworld-4x3", "--baseline", "--runs", "2", "--episodes", "3")
    assert written["optimal_value"] == pytest.approx(0.705, abs=1e-3)
    assert "policy_value_baseline_0.4_w_0.1" in written and len(rows) == 3
    assert (folder / "action_probabilities.png").exists() and (folder / "action_probabilities.txt").exists()


def test_cartpole_smoke(tmp_path):
    _, written, rows, folder = run(tmp_path, "--task", "CartPole-v1", "--runs", "2", "--episodes", "2",
                                   "--alpha", "0.01", "0.02", "--baseline", "--hidden", "16")
    assert written["episodes"] == 8 and "greedy_return_baseline_0.01_w_0.003" in written
    assert "greedy_return_baseline_0.02_w_0.003" in written
    assert written["runs_independent"]  # one network per run (RunMLP)
    assert (folder / "checkpoint.pt").exists()


def test_dm_control_smoke_with_video(tmp_path):
    pytest.importorskip("dm_control")
    _, written, _, folder = run(tmp_path, "--task", "cartpole-balance", "--runs", "2", "--episodes", "1",
                                "--max-steps", "20", "--video", "--baseline")
    assert written["env_steps"] == 2 * 20 * 4  # agent steps x action repeat
    assert "greedy_return_baseline_0.05_w_0.1" in written and (folder / "greedy_policy.gif").exists()


@pytest.mark.parametrize("argv, flag", [
    (["--alpha", "0"], "--alpha"), (["--alpha-w", "-1"], "--alpha-w"), (["--compare-alpha", "0.1"], "--compare-alpha"),
    (["--p-right", "1.5"], "--p-right"), (["--task", "gridworld-4x3", "--p-right", "0.2"], "--p-right"),
    (["--optimizer", "adam"], "--optimizer"), (["--video"], "--video"), (["--task", "nowhere"], "--task"),
    (["--runs", "0"], "--runs"), (["--gamma", "2"], "--gamma"), (["--preset", "nope"], "--preset"),
])
def test_bad_flags_name_the_flag_and_leave_no_run_folder(tmp_path, capsys, argv, flag):
    with pytest.raises(SystemExit) as exit_info:
        run_recipe("reinforce", argv + ["--out", str(tmp_path / "x")])
    assert exit_info.value.code == 2 and flag in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


# ----------------------------------------------------------------------------- reproductions (slow)
@pytest.mark.slow
def test_figure_13_1_reinforce_approaches_v_star(tmp_path):
    """REINFORCE at α = 2^-12 from the book's start approaches v* = −11.66 with π(right) near p* = 0.586 (~60 s).

    Measured with `python -m recipes reinforce --runs 20 --episodes 1000 --alpha 0.000244140625 --seed S`:
    last-100 mean return −12.11 ± 0.18, −12.02 ± 0.20, −11.76 ± 0.22 (S = 1, 2, 3); final π(right) 0.564, 0.566,
    0.551 (± 0.01); exact J(θ) −11.754, −11.786, −11.793 (± 0.04). 100 runs give −11.89 ± 0.08 (--preset book).
    The bounds are about 4 seed-to-seed spreads (~0.2 in return, 0.01 in p, 0.04 in J) around those.
    """
    _, written, _, _ = run(tmp_path, "--runs", "20", "--episodes", "1000", "--alpha", str(2**-12), "--seed", "1")
    name = "reinforce_2^-12"
    assert -12.9 < written[f"final_mean_return_{name}"] < -11.0
    assert abs(written[f"final_p_right_{name}"] - 0.586) < 0.07
    assert -12.0 < written[f"policy_value_{name}"] <= -11.6568  # v* is the best any p can do


@pytest.mark.slow
def test_figure_13_2_the_baseline_learns_faster(tmp_path):
    """With a baseline (α^θ = 2^-9, α^w = 2^-6) the mean return over all episodes (the area under the curve) is
    far above REINFORCE's at 2^-13, and the last episodes are near v* (~40 s).

    Measured with `python -m recipes reinforce --baseline --runs 20 --episodes 300 --seed S`, S = 1, 2, 3: mean over
    the 300 episodes −15.71 ± 0.84, −15.20 ± 0.59, −14.67 ± 0.41 with the baseline against −30.98 ± 0.65,
    −31.79 ± 0.62, −32.11 ± 0.84 without; the baseline's last 100: −11.81 ± 0.16, −12.41 ± 0.21, −12.17 ± 0.24.
    """
    _, written, _, _ = run(tmp_path, "--baseline", "--runs", "20", "--episodes", "300", "--seed", "1")
    based, plain = written["mean_return_baseline_2^-9_w_2^-6"], written["mean_return_reinforce_2^-13"]
    se = (written["mean_return_baseline_2^-9_w_2^-6_se"] ** 2 + written["mean_return_reinforce_2^-13_se"] ** 2) ** 0.5
    assert based - plain > max(10.0, 5 * se)
    assert -13.2 < written["final_mean_return_baseline_2^-9_w_2^-6"] < -11.0
