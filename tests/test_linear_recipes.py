"""SARSA(λ) over features (tile coding, RBF) and approximate Q-learning, on mountain car, gymnasium and
dm-control (through action discretization and features); the tabular TD-control recipes on continuous tasks."""

from __future__ import annotations

import json

import pytest
import torch

from components.envs import make_env
from recipes import run_recipe

TINY = ["--episodes", "2", "--runs", "2", "--max-steps", "200", "--no-progress"]


def test_tile_coded_sarsa_lambda_smoke_on_mountain_car(tmp_path, capsys):
    summary = run_recipe("sarsa_lambda", TINY + ["--task", "mountain-car", "--lmbda", "0", "0.9",
                                                        "--out", str(tmp_path)])
    out = capsys.readouterr().out
    for lmbda in ("0", "0.9"):  # a greedy run cut at the 200-step cap returns exactly -200 (reward -1 per step)
        stuck = summary[f"greedy_runs_not_terminated_lambda_{lmbda}"]
        assert 0 <= stuck <= 2 and (summary[f"greedy_return_lambda_{lmbda}"] == -200) == (stuck == 2)
        note = f"λ = {lmbda}: {stuck} of 2 runs' greedy policies did not reach the goal (a terminal state) within 200 steps"
        assert (note in out) == (stuck > 0), out
    assert json.loads((tmp_path / "summary.json").read_text()) == summary and summary["status"] == "finished"
    assert summary["task"] == "mountain-car" and summary["episodes"] == 2 * 2 * 2
    for lmbda in ("0", "0.9"):
        assert 1 <= summary[f"mean_steps_per_episode_lambda_{lmbda}"] <= 200
    assert (tmp_path / "steps_per_episode.png").stat().st_size > 1000 and (tmp_path / "returns.png").stat().st_size > 1000
    weights = torch.load(tmp_path / "checkpoint.pt", weights_only=True)["weights"]
    assert weights["λ = 0.9"].shape == (2, 8 * 9 * 9, 3)  # 8 tilings of (8 + 1)^2 tiles, 3 actions
    assert weights["λ = 0.9"].abs().sum() > 0


def test_approx_q_learning_is_the_q_learning_bootstrap_with_rbf_features(tmp_path):
    summary = run_recipe("sarsa_lambda", ["--preset", "approx_q_learning", *TINY, "--task", "mountain-car",
                                                 "--features", "rbf", "--alpha", "0.1", "--out", str(tmp_path)])
    config = json.loads((tmp_path / "config.json").read_text())
    assert summary["recipe"] == "sarsa_lambda" and config["preset"] == "approx_q_learning"
    assert config["bootstrap"] == "q_learning" and config["trace"] == "accumulating"
    assert summary["lmbda"] == [0.0]


@pytest.mark.parametrize("task", ["cartpole-balance", "MountainCar-v0"])
def test_linear_recipes_run_on_dm_control_and_gymnasium_tasks(tmp_path, task):
    summary = run_recipe("sarsa_lambda", ["--task", task, "--episodes", "1", "--runs", "2", "--max-steps", "30",
                                                 "--lmbda", "0.5", "--epsilon", "0.1", "--no-progress",
                                                 "--out", str(tmp_path)])
    assert summary["task"] == task and summary["agent_steps"] >= 2 * 30 - 2
    repeat = 4 if task == "cartpole-balance" else 1  # the dm-control preset repeats each action 4 times
    assert summary["action_repeat"] == repeat and summary["env_steps"] == repeat * summary["agent_steps"]
    weights = torch.load(tmp_path / "checkpoint.pt", weights_only=True)["weights"]["λ = 0.5"]
    n_actions = 3  # cartpole: one action dimension in 3 bins {−1, 0, +1}; MountainCar-v0: 3 actions
    assert weights.shape[0] == 2 and weights.shape[-1] == n_actions


@pytest.mark.parametrize("flags, name", [(["--lmbda", "1.5"], "--lmbda"), (["--features", "fourier"], "--features"),
                                         (["--bootstrap", "expected_sarsa"], "--bootstrap"), (["--alpha", "0"], "--alpha"),
                                         (["--features", "rbf"], "--trace accumulating")])
def test_bad_flags_are_named(tmp_path, capsys, flags, name):
    with pytest.raises(SystemExit) as exit_info:
        run_recipe("sarsa_lambda", flags + ["--task", "mountain-car", "--out", str(tmp_path)])
    assert exit_info.value.code == 2 and name in capsys.readouterr().err


def test_discrete_actions_and_ranges_for_the_linear_agents():
    from torchrl.envs.utils import check_env_specs

    from components.envs import make_env
    from components.modules.features import linear_q_network
    from components.envs.wrappers import observation_ranges, with_discrete_actions

    car = make_env("mountain-car", batch_size=[2])
    assert with_discrete_actions(car)[1] == 3 and with_discrete_actions(car)[0] is car  # already discrete
    low, high = observation_ranges(car)  # the spec's bounds, exactly
    assert low.tolist() == pytest.approx([-1.2, -0.07]) and high.tolist() == pytest.approx([0.5, 0.07])
    cartpole, n_actions = with_discrete_actions(make_env("cartpole-balance", batch_size=[2], max_steps=20), 3)
    assert n_actions == 3
    check_env_specs(cartpole)
    network, head = linear_q_network(*observation_ranges(cartpole), n_actions, 2)  # measured on random rollouts
    out = network(cartpole.reset())
    assert out["action_value"].shape == (2, 3) and head.sparse
    with pytest.raises(ValueError, match="action_bins"):
        with_discrete_actions(make_env("cartpole-balance"), 1)


@pytest.mark.slow
def test_tile_coded_sarsa_lambda_on_mountain_car_reproduces_the_books_ordering(tmp_path):
    # `python -m recipes sarsa_lambda --episodes 50 --seed S` (8 tilings of 8 x 8, α = 0.5/8, ε = 0,
    # Q = 0, replacing traces, 10 runs): steps per episode averaged over the first 50 episodes
    # λ = 0: 284.2 ± 1.2 (seed 0), 283.1 ± 1.3 (seed 1); λ = 0.9: 211.2 ± 2.6, 214.6 ± 3.5. The book's
    # Figure 12.10 (first 50 episodes, 100 runs) has the same ordering at this α: λ near 0.9 needs far fewer
    # steps than λ = 0. Tolerances: ~4 standard errors of the 10-run means around the measured values.
    summary = run_recipe("sarsa_lambda", ["--task", "mountain-car", "--episodes", "50", "--out", str(tmp_path),
                                                 "--no-progress"])
    one_step, traces = summary["mean_steps_per_episode_lambda_0"], summary["mean_steps_per_episode_lambda_0.9"]
    assert one_step == pytest.approx(283.6, abs=6), one_step
    assert traces == pytest.approx(213.0, abs=13), traces
    assert traces < one_step - 50
    lengths = torch.load(tmp_path / "checkpoint.pt", weights_only=True)["lengths"]
    for curve in lengths.values():  # learning: the first episode takes far longer than the last ten
        assert curve[:, 0].mean() > 3 * curve[:, -10:].mean()


@pytest.mark.parametrize("recipe", ["sarsa", "expected_sarsa", "nstep_sarsa", "sarsa_lambda", "q_learning"])
def test_tabular_td_control_recipes_run_on_dm_control_through_discretization(tmp_path, recipe):
    table = ["--features", "table"] if recipe == "sarsa_lambda" else []  # (its default on this task: tile coding)
    summary = run_recipe(recipe, ["--task", "cartpole-balance", "--episodes", "1", "--runs", "2", "--state-bins", "3",
                                  "--epsilon", "0.1", "--no-progress", "--out", str(tmp_path), *table])
    assert summary["status"] == "finished" and summary["task"] == "cartpole-balance"
    assert summary["env_steps"] >= 2 * 1000  # dm-control's episodes: 1000 steps, truncated
    if recipe != "q_learning":  # (q_learning compares three targets by default)
        assert summary["final_mean_return"] > 0


def test_tabular_env_of_a_continuous_task_has_integer_states_and_actions():
    from torchrl.envs.utils import check_env_specs

    from components.envs.wrappers import CONTINUOUS_GAMMA, make_tabular_env

    env = make_tabular_env("mountain-car", [3], state_bins=10, max_steps=50)
    assert (env.n_states, env.n_actions, env.gamma) == (100, 3, CONTINUOUS_GAMMA)
    check_env_specs(env)
    trajectory = env.rollout(20)
    assert trajectory["observation"].dtype == torch.int64
    assert 0 <= int(trajectory["observation"].min()) and int(trajectory["observation"].max()) < 100
    finite = make_tabular_env("cliff-walking", [3], state_bins=10)
    assert finite.n_states == make_env("cliff-walking").n_states and not hasattr(finite, "transform")  # as they are
    with pytest.raises(SystemExit):
        run_recipe("mc_control", ["--task", "cartpole-balance", "--no-progress"])  # needs the exact model


def test_video_of_the_greedy_policy_on_a_dm_control_task(tmp_path, capsys):
    from PIL import Image

    run_recipe("sarsa_lambda", ["--task", "cartpole-swingup", "--episodes", "1", "--runs", "2", "--max-steps", "40",
                                       "--lmbda", "0.5", "--epsilon", "0.1", "--video", "--no-progress",
                                       "--out", str(tmp_path)])
    video = Image.open(tmp_path / "greedy_policy.gif")
    assert 15 <= video.n_frames <= 20 and video.size == (320, 240)  # every 2nd of 40 steps (identical ones fold)
    assert not list(tmp_path.glob("*.partial"))
    with pytest.raises(SystemExit) as exit_info:
        run_recipe("sarsa_lambda", ["--task", "mountain-car", "--video", "--out", str(tmp_path / "x"),
                                           "--no-progress"])
    assert exit_info.value.code == 2 and "--video needs a dm-control task" in capsys.readouterr().err


def test_tabular_recipes_film_the_greedy_policy_on_dm_control(tmp_path, capsys):
    from PIL import Image

    run_recipe("sarsa_lambda", ["--task", "cartpole-swingup", "--episodes", "1", "--runs", "2", "--state-bins", "3",
                                "--features", "table", "--video", "--no-progress", "--out", str(tmp_path)])
    # 1000 steps, every 2nd frame: 500 (Pillow merges identical consecutive frames, so a few may fold)
    assert 450 <= Image.open(tmp_path / "greedy_policy.gif").n_frames <= 500
    with pytest.raises(SystemExit) as exit_info:
        run_recipe("sarsa", ["--task", "cliff-walking", "--video", "--out", str(tmp_path / "x"), "--no-progress"])
    assert exit_info.value.code == 2 and "--video needs a dm-control task" in capsys.readouterr().err


def test_task_settings_fill_what_the_command_line_leaves_unset():
    from recipes.sarsa_lambda import Config

    balance = Config(task="cartpole-balance")
    assert (balance.gamma, balance.epsilon, balance.action_repeat, balance.tile_groups) == (0.99, 0.05, 4, "pairs")
    assert balance.init == pytest.approx(4 / (1 - 0.99))  # the largest return: optimism
    assert balance.observation_low == (-1.5, -1.0, -0.4, -2.0, -3.0) and balance.max_steps is None
    swingup = Config(task="cartpole-swingup")
    assert swingup.observation_low is None and (swingup.episodes, swingup.runs) == (5, 4)  # ranges measured
    car = Config(task="mountain-car")
    assert (car.gamma, car.epsilon, car.init, car.max_steps, car.tile_groups, car.lmbda) == (
        1.0, 0.0, 0.0, 5000, "full", (0.0, 0.9))
    assert (car.episodes, car.runs) == (10, 4)  # a small budget; --preset book is the book's 30 x 10
    mine = Config(task="cartpole-balance", gamma=0.9, action_repeat=2, init=1.0, tile_groups="full")
    assert (mine.gamma, mine.action_repeat, mine.init, mine.tile_groups) == (0.9, 2, 1.0, "full")
    assert Config(task="cartpole-balance", gamma=0.9, action_repeat=2).init == pytest.approx(20.0)
    with pytest.raises(ValueError, match="--action-repeat"):
        Config(task="mountain-car", action_repeat=4)
    with pytest.raises(ValueError, match="finite MDP"):
        Config(task="gridworld-4x3", features="tiles")
    with pytest.raises(ValueError, match="go together"):  # half a pair does not take the other half from the preset
        Config(task="cartpole-balance", observation_low=(0.0,) * 5)
    with pytest.raises(ValueError, match="5 values"):
        from recipes.sarsa_lambda import build
        build(Config(task="cartpole-balance", observation_low=(0.0,), observation_high=(1.0,), episodes=1, runs=1), 0.9)


@pytest.mark.slow
def test_tile_coded_sarsa_lambda_balances_the_cartpole_with_its_preset(tmp_path):
    # The target: >= 900 on cartpole-balance for the linear agent. The preset (500 episodes of
    # 1000 env steps, action repeat 4, Q0 = 400, tilings over all dimensions, each one and each pair,
    # α = 0.5 / 128, λ = 0.9, ε = 0.05) measured, with `python -m recipes sarsa_lambda --runs 4
    # --eval-episodes 5 --seed S`: greedy return 915 ± 14 (S = 0), 931 ± 9 (S = 1), 911 ± 16 (S = 2), so
    # 919 over 12 runs with a per-run standard deviation of about 26; the last ten training episodes
    # (ε-greedy) averaged 912 and 915 (S = 1, 2). A random policy earns 223 with the same action repeat.
    # The greedy bound is the target less two standard errors of a 2-run mean (2 · 26 / √2 ≈ 37).
    # The ε-greedy training return (mean of each run's last ten episodes) has a heavy lower tail: one
    # exploratory action can drop the pole, and one failed episode costs its run up to 100 of the
    # ten-episode mean. With --seed 10 --runs 8 it measured 907 ± 9 (per-run sd 26, all runs clean), yet
    # this test's two runs (seed 0) gave 816 once the actor's random stream changed: about two failed
    # episodes among twenty. So the training bound is a learning check, not a reproduction: 907 less four
    # failed episodes among the twenty (4 · 1000 / 20 = 200), far above the random policy's 223.
    summary = run_recipe("sarsa_lambda", ["--preset", "benchmark", "--runs", "2", "--eval-episodes", "1",
                                                "--out", str(tmp_path), "--no-progress"])
    assert summary["task"] == "cartpole-balance" and summary["env_steps"] == 500 * 1000 * 2
    assert summary["greedy_return_lambda_0.9"] >= 900 - 37, summary["greedy_return_lambda_0.9"]
    assert summary["final_mean_return_lambda_0.9"] >= 907 - 200, summary["final_mean_return_lambda_0.9"]
