"""The ppo recipe: outputs, the exact resume, Ctrl-C, the observation normaliser (saved, restored, frozen at
evaluation), the truncation flag, bad flags."""

from __future__ import annotations

import csv
import json

import pytest
import torch

pytest.importorskip("dm_control")

from components.io import on_policy  # noqa: E402
from components.io.checkpoint import ExperimentMismatchError  # noqa: E402
from components.objectives.ppo import GeneralizedAdvantages  # noqa: E402
from recipes import ppo  # noqa: E402

#: Episodes of 50 agent steps (--max-steps), 4 envs x 25 steps per batch: every second batch ends at episode ends.
TINY = ["--num-envs", "4", "--steps-per-env", "25", "--max-steps", "50", "--epochs", "2", "--minibatch-size", "32",
        "--hidden", "16", "16", "--eval-every", "200", "--eval-episodes", "1", "--no-progress"]


def _run(tmp_path, name, *flags):
    return ppo.main([*TINY, "--out", str(tmp_path / name), *flags])


def _state(folder):
    return torch.load(folder / "checkpoint" / "state.pt", weights_only=True)


def test_ppo_runs_and_writes_its_outputs(tmp_path):
    summary = _run(tmp_path, "run", "--frames", "400")
    assert summary["status"] == "finished" and summary["env_steps"] == 400 and summary["iterations"] == 4
    assert summary["updates"] == 4 * 2 * (100 // 32 + 1) and summary["episodes"] == 4 * 400 // (4 * 50)
    assert [e[0] for e in summary["evaluations"]] == [0, 200, 400]
    for name in ("config.json", "metrics.csv", "summary.json", "returns.png", "checkpoint/manifest.json",
                 "checkpoint/state.pt"):
        assert (tmp_path / "run" / name).is_file(), name
    assert not (tmp_path / "run" / "checkpoint" / "replay").exists()  # on-policy: nothing to replay
    with open(tmp_path / "run" / "metrics.csv") as file:
        rows = [r for r in csv.DictReader(file) if r["iteration"]]
    assert len(rows) == 4 and all(float(r["clip_fraction"]) >= 0 for r in rows)
    lrs = [float(r["lr"]) for r in rows]  # annealed linearly: lr · (1 − done / budget) before each batch
    assert lrs == pytest.approx([3e-4 * (1 - k / 4) for k in range(4)])


def test_a_resumed_run_equals_an_uninterrupted_one(tmp_path):
    """Stopped at 200 env steps (a batch that ends at every env's episode end) and resumed to 400, the run ends
    with the very weights, normaliser statistics and metrics of one run to 400. (--no-anneal-lr: the step size
    anneals over --frames, which differs between the two parts here; a run resumed with its own --frames, as
    after Ctrl-C, keeps its schedule.)"""
    whole = _run(tmp_path, "whole", "--frames", "400", "--no-anneal-lr")
    _run(tmp_path, "first", "--frames", "200", "--checkpoint-every", "100", "--no-anneal-lr")
    resumed = _run(tmp_path, "second", "--frames", "400", "--resume", str(tmp_path / "first"), "--no-anneal-lr")
    for key in ("env_steps", "updates", "episodes", "greedy_return", "final_train_return", "evaluations"):
        assert resumed[key] == whole[key], key
    a, b = _state(tmp_path / "whole"), _state(tmp_path / "second")
    for name, value in a["loss"].items():
        torch.testing.assert_close(b["loss"][name], value, rtol=0, atol=0, msg=name)
    for name, value in a["extra"]["obs_norm"].items():
        torch.testing.assert_close(b["extra"]["obs_norm"][name], value, rtol=0, atol=0, msg=name)
    assert (tmp_path / "second" / "metrics.csv").read_text() == (tmp_path / "whole" / "metrics.csv").read_text()


def test_the_normaliser_is_saved_and_frozen_at_evaluation(tmp_path, monkeypatch):
    """The checkpoint holds the training env's statistics (counted over every env step and reset); the evaluation
    env plays with a frozen copy of them, so its episodes do not move the statistics."""
    seen = []
    real = on_policy.evaluate_policy

    def recording(env, policy, **kwargs):
        norm = env.transform
        before = {k: v.clone() for k, v in norm.state_dict().items()}
        out = real(env, policy, **kwargs)
        after = norm.state_dict()
        seen.append((norm.frozen, all(torch.equal(before[k], after[k]) for k in before), before))
        return out

    monkeypatch.setattr(on_policy, "evaluate_policy", recording)
    _run(tmp_path, "run", "--frames", "200")
    assert [frozen and unchanged for frozen, unchanged, _ in seen] == [True, True]
    saved = _state(tmp_path / "run")["extra"]["obs_norm"]
    steps_per_env = 200 // 4  # one 50-step episode each: the first reset, 50 steps, the reset that ended it
    assert int(saved["count"]) == 4 * (1 + steps_per_env + steps_per_env // 50)
    torch.testing.assert_close(seen[-1][2]["mean"], saved["mean"])  # the same statistics


def test_without_normalisation_there_is_no_normaliser(tmp_path):
    _run(tmp_path, "run", "--frames", "100", "--no-obs-norm")
    assert "obs_norm" not in _state(tmp_path / "run")["extra"]


def test_the_reward_scale_scales_what_the_learner_sees_not_the_reported_returns(tmp_path, monkeypatch):
    seen = []
    real = GeneralizedAdvantages.__call__

    def recording(self, rollout):
        seen.append(rollout.copy())
        return real(self, rollout)

    monkeypatch.setattr(GeneralizedAdvantages, "__call__", recording)
    summary = _run(tmp_path, "run", "--frames", "200", "--reward-scale", "0.5")
    batch = seen[0]  # the first 25 steps of each env's first episode
    rewards = batch.get(("next", "reward")).squeeze(-1)
    torch.testing.assert_close(rewards.cumsum(-1), 0.5 * batch.get(("next", "episode_reward")).squeeze(-1))
    with open(tmp_path / "run" / "metrics.csv") as file:
        returns = [float(r["train_return"]) for r in csv.DictReader(file) if r.get("train_return") not in ("", "nan")]
    assert returns and summary["final_train_return"] > 0
    total = sum(float(b.get(("next", "reward")).sum()) for b in seen)
    assert total == pytest.approx(0.5 * sum(r * 4 for r in returns), rel=1e-4)  # 4 envs end each episode together


def test_the_truncation_flag_reaches_the_advantages(tmp_path, monkeypatch):
    """Every episode here ends by its time limit: bootstrapping there or not changes the first update."""
    outcomes = {}
    for flag in ([], ["--no-bootstrap-truncation"]):
        summary = _run(tmp_path, f"run{len(flag)}", "--frames", "200", *flag)  # the 2nd batch ends at the limit
        outcomes[bool(flag)] = _state(tmp_path / f"run{len(flag)}")["loss"]
        assert summary["status"] == "finished"
    differ = [k for k in outcomes[False] if not torch.equal(outcomes[False][k], outcomes[True][k])]
    assert any(k.startswith("critic") for k in differ) and any(k.startswith("actor") for k in differ)


def test_ctrl_c_saves_a_checkpoint_to_resume_from(tmp_path, monkeypatch):
    calls = {"n": 0}
    real = ppo.optimize_epochs

    def interrupted(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 3:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setattr(ppo, "optimize_epochs", interrupted)
    with pytest.raises(KeyboardInterrupt):
        _run(tmp_path, "run", "--frames", "1000")
    checkpoint = _state(tmp_path / "run")
    assert checkpoint["reason"] == "interrupted" and checkpoint["state"]["iterations"] == 2


def test_a_nan_in_the_loss_stops_the_run_naming_it(tmp_path, monkeypatch):
    real = GeneralizedAdvantages.__call__

    def poisoned(self, rollout):
        out = real(self, rollout)
        rollout.set("advantage", torch.full_like(rollout.get("advantage"), float("nan")))
        return out

    monkeypatch.setattr(GeneralizedAdvantages, "__call__", poisoned)
    with pytest.raises(ValueError, match="non-finite loss_objective at gradient step 0"):
        _run(tmp_path, "run", "--frames", "100")


@pytest.mark.parametrize("flags, name", [
    (["--task", "CartPole-v1"], "--task"), (["--clip-epsilon", "1.5"], "--clip-epsilon"), (["--lr", "0"], "--lr"),
    (["--minibatch-size", "5000"], "--minibatch-size"), (["--lmbda", "2"], "--lmbda"), (["--num-envs", "0"],
                                                                                          "--num-envs"),
])
def test_bad_flags_are_named(tmp_path, capsys, flags, name):
    with pytest.raises(SystemExit) as exit_info:
        ppo.main([*flags, "--out", str(tmp_path / "x")])
    assert exit_info.value.code == 2 and name in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


def test_resume_refuses_another_experiment(tmp_path):
    _run(tmp_path, "first", "--frames", "100")
    with pytest.raises(ExperimentMismatchError, match="--lr was 0.0003, now 0.001"):
        _run(tmp_path, "second", "--frames", "200", "--resume", str(tmp_path / "first"), "--lr", "1e-3")
    assert not (tmp_path / "second").exists()
    summary = json.loads((tmp_path / "first" / "summary.json").read_text())
    assert summary["env_steps"] == 100


@pytest.mark.slow
def test_ppo_learns_cartpole_swingup_far_above_a_random_policy(tmp_path):
    """The recipe's defaults on cartpole-swingup for 100k env steps (about 2 minutes). Measured with
    `python -m recipes ppo --task cartpole-swingup --frames 100000 --eval-every 50000 --eval-episodes 10 --seed S`:
    greedy returns 164.8, 167.1, 196.0 and 212.3 for seeds 0-3 (mean 185, standard deviation 23); the bound is
    that mean less three standard deviations, 116. A uniformly random policy, measured here on 10 episodes, scores
    about 39 (cartpole-balance would not do: doing nothing there already scores about 700)."""
    from components.envs import make_env
    from components.loops import evaluate_policy

    summary = ppo.main(["--task", "cartpole-swingup", "--frames", "100000", "--eval-every", "50000",
                        "--eval-episodes", "10", "--no-progress", "--out", str(tmp_path / "run")])
    env = make_env("cartpole-swingup", batch_size=[10], seed=1)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        random_return = float(evaluate_policy(env, lambda td: env.rand_action(td)).mean())
    assert summary["task"] == "cartpole-swingup" and summary["env_steps"] >= 100_000
    assert summary["greedy_return"] >= 185 - 3 * 23, summary["greedy_return"]
    assert summary["greedy_return"] >= 3 * random_return, (summary["greedy_return"], random_return)
