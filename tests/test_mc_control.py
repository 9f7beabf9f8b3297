"""GLIE Monte-Carlo control: the episode buffer, the loss, the GLIE schedule in the loop, the recipe.

Contract tests (keys, shapes, masks, gradients), exactness tests (one SGD step with lr 1 is the
lecture's incremental mean, checked by hand and against a plain Python loop), and a reproduction test
on blackjack against the exact optimal policy (value iteration, which equals the book's Figure 5.2).
"""

from __future__ import annotations

import collections
import csv
import json

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictSequential

from components.data.episodes import EpisodeBuffer
from components.envs import make_env
from components.modules import EpsilonGreedyActor, GlieSchedule, QTable
from components.objectives.mc_control import MCControlLoss, first_visit_mask
from recipes import run_recipe


# ----------------------------------------------------------------------------------------------- helpers
def transition(observation, action, reward, done, terminated=None, log_prob=None):
    """One batched transition as env.step writes it (lists: one entry per run)."""
    n = len(observation)
    done = torch.tensor(done, dtype=torch.bool).reshape(n, 1)
    terminated = done.clone() if terminated is None else torch.tensor(terminated, dtype=torch.bool).reshape(n, 1)
    return TensorDict({
        "observation": torch.tensor(observation),
        "action": torch.tensor(action),
        "action_log_prob": torch.zeros(n) if log_prob is None else torch.tensor(log_prob, dtype=torch.float),
        "next": {"observation": torch.tensor(observation) + 1, "reward": torch.tensor(reward, dtype=torch.float).reshape(n, 1),
                 "done": done, "terminated": terminated, "truncated": done & ~terminated},
    }, batch_size=[n])


def episodes_td(states, actions, rewards, done, mask=None, terminated=None):
    """Padded episodes [*B, T] from nested lists (float64 rewards)."""
    states = torch.tensor(states)
    done = torch.tensor(done, dtype=torch.bool)
    data = {
        "observation": states, "action": torch.tensor(actions),
        "next": {"reward": torch.tensor(rewards, dtype=torch.float64).unsqueeze(-1), "done": done.unsqueeze(-1),
                 "terminated": (done if terminated is None else torch.tensor(terminated)).unsqueeze(-1)},
    }
    if mask is not None:
        data["mask"] = torch.tensor(mask, dtype=torch.bool)
    return TensorDict(data, batch_size=states.shape)


def sgd_step(loss_module, table, episodes):
    optimizer = torch.optim.SGD(table.parameters(), lr=1.0)
    optimizer.zero_grad()
    out = loss_module(episodes)
    out["loss_mc"].backward()
    optimizer.step()
    return out


# ----------------------------------------------------------------------------------------------- EpisodeBuffer
def test_buffer_pads_episodes_of_different_lengths_with_the_right_mask():
    # Run 0 plays episodes of 2 and 1 steps, run 1 one of 3 steps, run 2 one of 1 step then one of 2.
    buffer = EpisodeBuffer(3, max_len=4)
    steps = [  # (observation, done) per run
        ([10, 20, 30], [False, False, True]),
        ([11, 21, 31], [True, False, False]),
        ([12, 22, 32], [True, True, True]),
    ]
    outputs = [buffer.add(transition(obs, [1, 1, 1], [1.0, 2.0, 3.0], done)) for obs, done in steps]

    first = outputs[0]  # only run 2 finished: a 1-step episode
    assert first.batch_size == (3, 1)
    assert first["mask"].tolist() == [[False], [False], [True]]
    assert first["observation"].tolist() == [[0], [0], [30]]  # rows of unfinished runs are zero

    second = outputs[1]  # run 0 finished its 2-step episode
    assert second.batch_size == (3, 2)
    assert second["mask"].tolist() == [[True, True], [False, False], [False, False]]
    assert second["observation"][0].tolist() == [10, 11]
    assert second["next", "done"][0].squeeze(-1).tolist() == [False, True]
    assert second["next", "reward"][0].squeeze(-1).tolist() == [1.0, 1.0]

    third = outputs[2]  # everyone: run 0 a new 1-step episode, run 1 its 3 steps, run 2 its second (2 steps)
    assert third.batch_size == (3, 3)
    assert third["mask"].tolist() == [[True, False, False], [True, True, True], [True, True, False]]
    assert third["observation"].tolist() == [[12, 0, 0], [20, 21, 22], [31, 32, 0]]
    assert not third["next", "done"][~third["mask"]].any()  # padding is zero / False
    assert buffer.lengths.tolist() == [0, 0, 0]
    assert buffer.episodes_completed.tolist() == [2, 1, 2]


def test_buffer_returns_none_until_an_episode_ends_and_keeps_partial_episodes():
    buffer = EpisodeBuffer([2], max_len=5)
    assert buffer.add(transition([1, 2], [0, 0], [0.0, 0.0], [False, False])) is None
    assert buffer.lengths.tolist() == [1, 1]
    out = buffer.add(transition([3, 4], [0, 0], [0.0, 0.0], [False, True]))
    assert out["mask"].tolist() == [[False, False], [True, True]]
    assert buffer.lengths.tolist() == [2, 0]  # run 0 keeps its partial episode, run 1 starts afresh
    out = buffer.add(transition([5, 6], [0, 0], [0.0, 0.0], [True, True]))
    assert out["observation"].tolist() == [[1, 3, 5], [6, 0, 0]]


def test_buffer_episodes_match_each_runs_own_transitions_on_a_batched_env():
    n = 6
    env = make_env("blackjack", batch_size=[n], seed=3)
    policy = TensorDictSequential(QTable(env.n_states, env.n_actions, [n]),
                                  EpsilonGreedyActor(env.n_actions, 1.0, [n], generator=torch.Generator().manual_seed(0)))
    buffer = EpisodeBuffer(n, max_len=12)
    current = [[] for _ in range(n)]  # the slow way: one Python list per run
    expected, got = [[] for _ in range(n)], [[] for _ in range(n)]
    td = env.reset()
    for _ in range(60):
        policy(td)
        td, next_td = env.step_and_maybe_reset(td)
        for i in range(n):
            current[i].append((int(td["observation"][i]), int(td["action"][i]), float(td["next", "reward"][i])))
            if td["next", "done"][i]:
                expected[i].append(current[i])
                current[i] = []
        episodes = buffer.add(td)
        if episodes is not None:
            for i in range(n):
                mask = episodes["mask"][i]
                if mask.any():
                    length = int(mask.sum())
                    assert mask[:length].all() and not mask[length:].any()  # a prefix
                    assert episodes["next", "done"][i, length - 1] and not episodes["next", "done"][i, : length - 1].any()
                    got[i].append(list(zip(episodes["observation"][i, :length].tolist(),
                                           episodes["action"][i, :length].tolist(),
                                           episodes["next", "reward"][i, :length, 0].tolist())))
                    assert "action_log_prob" in episodes.keys()
        td = next_td
    assert got == expected
    assert sum(map(len, got)) > 20


def test_buffer_overflow_raises_and_leaves_the_buffer_unchanged():
    buffer = EpisodeBuffer(2, max_len=2)
    buffer.add(transition([1, 2], [0, 0], [0.0, 0.0], [False, True]))
    buffer.add(transition([3, 4], [0, 0], [0.0, 0.0], [False, False]))
    with pytest.raises(ValueError, match=r"longer than max_len=2.*run\(s\) \[0\]"):
        buffer.add(transition([5, 6], [0, 0], [0.0, 0.0], [True, False]))
    assert buffer.lengths.tolist() == [2, 1]


def test_buffer_grows_to_hold_long_episodes_up_to_max_len():
    buffer = EpisodeBuffer(2, max_len=40)  # the storage starts small and doubles
    for t in range(35):
        out = buffer.add(transition([t, 100 + t], [0, 1], [1.0, 2.0], [t == 34, t == 3]))
        if t == 3:
            assert out["observation"][1].tolist() == [100, 101, 102, 103]
    assert out.batch_size == (2, 35)
    assert out["observation"][0].tolist() == list(range(35))
    assert out["mask"][0].all() and not out["mask"][1].any()


def test_buffer_reset_drops_the_current_episodes_of_the_masked_runs():
    buffer = EpisodeBuffer(3, max_len=4)
    buffer.add(transition([1, 2, 3], [0, 0, 0], [0.0] * 3, [False] * 3))
    buffer.reset(torch.tensor([True, False, False]))
    assert buffer.lengths.tolist() == [0, 1, 1]
    out = buffer.add(transition([4, 5, 6], [0, 0, 0], [0.0] * 3, [True] * 3))
    assert out["observation"].tolist() == [[4, 0], [2, 5], [3, 6]]
    buffer.reset()
    assert buffer.lengths.tolist() == [0, 0, 0]


def test_buffer_errors_name_the_problem():
    buffer = EpisodeBuffer(2, max_len=3)
    with pytest.raises(ValueError, match="batch_size \\[2\\]"):
        buffer.add(transition([1, 2, 3], [0, 0, 0], [0.0] * 3, [False] * 3))
    incomplete = transition([1, 2], [0, 0], [0.0, 0.0], [False, False]).exclude("action")
    with pytest.raises(KeyError, match="action"):
        buffer.add(incomplete)
    with pytest.raises(ValueError, match="max_len"):
        EpisodeBuffer(2, max_len=0)


# ----------------------------------------------------------------------------------------------- first visits
def test_first_visit_mask_matches_a_python_loop():
    generator = torch.Generator().manual_seed(0)
    states = torch.randint(0, 3, (4, 12), generator=generator)
    actions = torch.randint(0, 2, (4, 12), generator=generator)
    done = torch.rand(4, 12, generator=generator) < 0.2
    mask = torch.rand(4, 12, generator=generator) < 0.85
    got = first_visit_mask(states, actions, done=done, mask=mask)
    for b in range(4):
        seen = set()
        for t in range(12):
            pair = (int(states[b, t]), int(actions[b, t]))
            expected = bool(mask[b, t]) and pair not in seen
            if mask[b, t]:
                seen.add(pair)
            assert bool(got[b, t]) == expected, (b, t)
            if done[b, t]:
                seen = set()
    # States only (for V): the first visit of each state.
    assert first_visit_mask(torch.tensor([2, 1, 2, 1, 0])).tolist() == [True, True, False, False, True]


# ----------------------------------------------------------------------------------------------- MCControlLoss
def test_loss_declares_its_keys_and_writes_targets_and_weights():
    q = QTable(3, 2, batch_shape=[1], dtype=torch.float64)
    loss_module = MCControlLoss(q, gamma=0.9)
    for key in ("observation", "action", ("next", "reward"), ("next", "done"), ("next", "terminated"), "mask"):
        assert key in loss_module.in_keys
    assert loss_module.out_keys == ["loss_mc", "updates"]
    episodes = episodes_td([[0, 1]], [[1, 0]], [[0.0, 1.0]], [[False, True]])
    out = loss_module(episodes)
    assert set(out.keys()) == {"loss_mc", "updates"} and out["loss_mc"].shape == ()
    assert int(out["updates"]) == 2
    assert torch.allclose(episodes["value_target"], torch.tensor([[0.9, 1.0]], dtype=torch.float64))
    assert episodes["mc_weight"].tolist() == [[1.0, 1.0]]

    renamed = episodes_td([[0, 1]], [[1, 0]], [[0.0, 1.0]], [[False, True]]).rename_key_(("next", "reward"), ("next", "r"))
    loss_module.set_keys(reward=("next", "r"), value_target="G")
    loss_module(renamed)
    assert "G" in renamed.keys() and ("next", "r") in loss_module.in_keys
    with pytest.raises(ValueError, match="not an accepted tensordict key"):
        loss_module.set_keys(rewards="r")


@pytest.mark.parametrize("first_visit", [True, False])
def test_one_sgd_step_with_lr_1_is_the_incremental_mean_by_hand(first_visit):
    # Episode 1: (s0, a0) r=1 -> (s1, a1) r=0 -> (s0, a0) r=2, end; γ = 0.5.
    # Returns: G_2 = 2, G_1 = 0 + 0.5·2 = 1, G_0 = 1 + 0.5·1 = 1.5.
    q = QTable(3, 2, batch_shape=[1], init=5.0, dtype=torch.float64)  # the initial 5 must be forgotten
    loss_module = MCControlLoss(q, gamma=0.5, first_visit=first_visit)
    sgd_step(loss_module, q, episodes_td([[0, 1, 0]], [[0, 1, 0]], [[1.0, 0.0, 2.0]], [[False, False, True]]))
    first = 1.5 if first_visit else (1.5 + 2.0) / 2  # every visit: the mean of both returns, weight 1/N_after = 1/2
    assert q.table[0, 0, 0].item() == pytest.approx(first, abs=1e-12)
    assert q.table[0, 1, 1].item() == pytest.approx(1.0, abs=1e-12)
    assert q.table[0, 2].tolist() == [5.0, 5.0] and q.table[0, 0, 1].item() == 5.0 and q.table[0, 1, 0].item() == 5.0
    assert loss_module.counts[0, 0, 0].item() == (1 if first_visit else 2)

    # Episode 2 (padded to 3 steps): (s0, a0) r=-3, end. G = -3.
    sgd_step(loss_module, q, episodes_td([[0, 0, 0]], [[0, 0, 0]], [[-3.0, 0.0, 0.0]], [[True, False, False]],
                                         mask=[[True, False, False]]))
    expected = (1.5 - 3.0) / 2 if first_visit else (1.5 + 2.0 - 3.0) / 3
    assert q.table[0, 0, 0].item() == pytest.approx(expected, abs=1e-12)
    assert q.table[0, 1, 1].item() == pytest.approx(1.0, abs=1e-12)  # untouched
    assert loss_module.counts.sum().item() == (3 if first_visit else 4)


def test_constant_alpha_is_the_constant_step_size_update():
    q = QTable(2, 2, batch_shape=[1], init=1.0, dtype=torch.float64)
    loss_module = MCControlLoss(q, gamma=1.0, alpha=0.1)
    sgd_step(loss_module, q, episodes_td([[0, 1]], [[1, 0]], [[0.0, 3.0]], [[False, True]]))
    assert q.table[0, 0, 1].item() == pytest.approx(1.0 + 0.1 * (3.0 - 1.0))
    assert q.table[0, 1, 0].item() == pytest.approx(1.0 + 0.1 * (3.0 - 1.0))
    with pytest.raises(ValueError, match="alpha"):
        MCControlLoss(q, gamma=1.0, alpha=1.5)
    with pytest.raises(ValueError, match="gamma"):
        MCControlLoss(q, gamma=1.2)


@pytest.mark.parametrize("first_visit", [True, False])
def test_episode_by_episode_updates_equal_the_sample_mean_of_a_python_loop(first_visit):
    # Random episodes (revisits included) for 3 runs; run i's Q must be the mean of its own returns.
    S, A, n, gamma = 4, 2, 3, 0.9
    generator = torch.Generator().manual_seed(1)
    q = QTable(S, A, batch_shape=[n], dtype=torch.float64)
    loss_module = MCControlLoss(q, gamma=gamma, first_visit=first_visit)
    returns_seen = [collections.defaultdict(list) for _ in range(n)]
    for _ in range(15):
        lengths = torch.randint(1, 7, (n,), generator=generator)
        T = int(lengths.max())
        states = torch.randint(0, S, (n, T), generator=generator)
        actions = torch.randint(0, A, (n, T), generator=generator)
        rewards = torch.randn(n, T, generator=generator, dtype=torch.float64)
        time = torch.arange(T)
        mask = (time < lengths.unsqueeze(-1)) & (torch.rand(n, 1, generator=generator) < 0.8)  # some runs idle
        done = mask & (time == lengths.unsqueeze(-1) - 1)
        episodes = episodes_td(states.tolist(), actions.tolist(), (rewards * mask).tolist(), done.tolist(), mask.tolist())
        sgd_step(loss_module, q, episodes)
        for i in range(n):
            if not mask[i].any():
                continue
            length, g, seen = int(lengths[i]), 0.0, []
            for t in reversed(range(length)):
                g = rewards[i, t].item() + gamma * g
                seen.append(((int(states[i, t]), int(actions[i, t])), g, t))
            firsts = {}
            for pair, g, t in seen:  # reversed time: the last assignment is the first visit
                firsts[pair] = g
            for pair, g, t in seen:
                if not first_visit:
                    returns_seen[i][pair].append(g)
            if first_visit:
                for pair, g in firsts.items():
                    returns_seen[i][pair].append(g)
    for i in range(n):
        for s in range(S):
            for a in range(A):
                values = returns_seen[i][(s, a)]
                expected = sum(values) / len(values) if values else 0.0
                assert q.table[i, s, a].item() == pytest.approx(expected, abs=1e-10), (i, s, a)
                assert loss_module.counts[i, s, a].item() == len(values)


def test_batched_runs_are_independent():
    episodes = episodes_td([[0, 1, 1], [2, 2, 0]], [[1, 0, 0], [0, 1, 1]], [[1.0, -1.0, 0.0], [0.5, 2.0, 0.0]],
                           [[False, True, False], [False, False, True]], mask=[[True, True, False], [True, True, True]])
    q_batched = QTable(3, 2, batch_shape=[2], init=0.3, dtype=torch.float64)
    sgd_step(MCControlLoss(q_batched, gamma=0.9), q_batched, episodes)
    for i in range(2):
        q_single = QTable(3, 2, batch_shape=[1], init=0.3, dtype=torch.float64)
        sgd_step(MCControlLoss(q_single, gamma=0.9), q_single, episodes[i : i + 1])
        assert torch.allclose(q_batched.table[i], q_single.table[0], atol=1e-12)


def test_gradients_reach_only_the_updated_entries():
    # Run 0 visits (0,1) twice (first visit only counts) and pads with state 0 / action 0; run 1 is idle.
    q = QTable(4, 2, batch_shape=[2], init=0.5, dtype=torch.float64)
    loss_module = MCControlLoss(q, gamma=1.0, first_visit=True)
    episodes = episodes_td([[0, 3, 0, 0], [1, 1, 1, 1]], [[1, 0, 1, 0], [1, 1, 1, 1]], [[1.0, 1.0, 1.0, 0.0], [5.0] * 4],
                           [[False, False, True, False], [False] * 4],
                           mask=[[True, True, True, False], [False] * 4])
    loss_module(episodes)["loss_mc"].backward()
    grad = q.table.grad
    updated = torch.zeros_like(grad, dtype=torch.bool)
    updated[0, 0, 1] = updated[0, 3, 0] = True
    assert (grad[updated] != 0).all()
    assert (grad[~updated] == 0).all()
    # The first visit of (0, 1) has G = 3 and weight 1: gradient -(3 - 0.5).
    assert grad[0, 0, 1].item() == pytest.approx(-(3.0 - 0.5))


def test_truncated_episodes_can_be_skipped():
    q = QTable(2, 2, batch_shape=[2], dtype=torch.float64)
    loss_module = MCControlLoss(q, gamma=1.0, skip_truncated=True)
    # Run 0 terminates, run 1 is cut by a time limit (done but not terminated).
    episodes = episodes_td([[0, 1], [0, 1]], [[0, 0], [0, 0]], [[1.0, 1.0], [1.0, 1.0]],
                           [[False, True], [False, True]], terminated=[[False, True], [False, False]])
    sgd_step(loss_module, q, episodes)
    assert q.table[0, 0, 0].item() == 2.0 and q.table[0, 1, 0].item() == 1.0
    assert (q.table[1] == 0).all()
    # By default the return of the cut episode stops at the cut.
    q2 = QTable(2, 2, batch_shape=[2], dtype=torch.float64)
    sgd_step(MCControlLoss(q2, gamma=1.0), q2, episodes)
    assert q2.table[1, 0, 0].item() == 2.0


def test_loss_reads_torchrl_collector_trajectories():
    # One shared Q-table (no runs) learning from TorchRL's own padded complete trajectories, whose
    # valid steps are marked by ("collector", "mask").
    from torchrl.collectors import Collector

    env = make_env("blackjack", batch_size=[4], seed=0)
    q = QTable(env.n_states, env.n_actions, dtype=torch.float64)
    policy = TensorDictSequential(q, EpsilonGreedyActor(env.n_actions, 1.0, generator=torch.Generator().manual_seed(0)))
    collector = Collector(env, policy, frames_per_batch=8, total_frames=200, trajs_per_batch=6, traj_format="padded",
                          auto_register_policy_transforms=False)
    loss_module = MCControlLoss(q, gamma=1.0)
    try:
        batch = next(iter(collector))
    finally:
        collector.shutdown()
    assert "mask" not in batch.keys() and ("collector", "mask") in batch.keys(include_nested=True)
    out = loss_module(batch)
    valid = batch["collector", "mask"].reshape(batch.batch_size)
    assert int(out["updates"]) == int(valid.sum()) == int(loss_module.counts.sum())
    assert (batch["mc_weight"][~valid] == 0).all()


# ----------------------------------------------------------------------------------------------- GLIE in the loop
def test_glie_epsilon_of_a_run_after_k_episodes_is_one_over_k_plus_one():
    n = 5
    env = make_env("blackjack", batch_size=[n], seed=0)
    q = QTable(env.n_states, env.n_actions, [n])
    actor = EpsilonGreedyActor(env.n_actions, GlieSchedule(batch_shape=[n]), [n], generator=torch.Generator().manual_seed(0))
    policy = TensorDictSequential(q, actor)
    buffer = EpisodeBuffer(n, max_len=12)
    assert torch.allclose(actor.epsilon, torch.ones(n))  # the first episode is fully random
    td = env.reset()
    for _ in range(40):
        with torch.no_grad():
            policy(td)
        td, next_td = env.step_and_maybe_reset(td)
        buffer.add(td)
        actor.episode_done(td["next", "done"])
        k = buffer.episodes_completed
        assert torch.allclose(actor.epsilon, 1.0 / (k + 1).float())
        td = next_td
    assert (buffer.episodes_completed >= 10).all() and len(set(buffer.episodes_completed.tolist())) > 1


# ----------------------------------------------------------------------------------------------- the recipe
def read_outputs(folder):
    summary = json.loads((folder / "summary.json").read_text())
    with open(folder / "metrics.csv") as f:
        rows = list(csv.DictReader(f))
    return summary, json.loads((folder / "config.json").read_text()), rows


def test_recipe_smoke_on_blackjack(tmp_path):
    summary = run_recipe("mc_control", ["--episodes", "40", "--runs", "3", "--envs-per-run", "4", "--evaluations", "4",
                                        "--out", str(tmp_path), "--no-progress"])
    saved, config, rows = read_outputs(tmp_path)
    assert summary == saved and summary["status"] == "finished"
    assert {"recipe", "task", "seed", "env_steps", "episodes", "wall_time_s", "policy_agreement_clear",
            "policy_agreement", "greedy_policy_value", "optimal_value"} <= set(summary)
    assert summary["task"] == "blackjack" and summary["episodes"] == 3 * 40
    assert summary["decision_states"] == 200 and summary["clear_states"] == 195
    assert 0.0 <= summary["policy_agreement_clear"] <= 1.0
    assert summary["optimal_value"] == pytest.approx(-0.0466, abs=1e-3)
    assert config["episodes"] == 40 and config["first_visit"] is False and config["every_visit"] is False
    assert [int(r["episodes"]) for r in rows] == [10, 20, 30, 40]
    for picture in ("policy.png", "optimal_policy.png", "policy_agreement.png", "returns.png"):
        assert (tmp_path / picture).stat().st_size > 1000
    assert (tmp_path / "checkpoint.pt").exists()


def test_recipe_exploring_starts_every_visit_on_a_grid_world(tmp_path):
    summary = run_recipe("mc_control", ["--task", "gridworld-4x3", "--exploring-starts", "--every-visit",
                                        "--episodes", "30", "--runs", "2", "--envs-per-run", "1", "--evaluations", "3",
                                        "--out", str(tmp_path), "--no-progress"])
    assert summary["task"] == "gridworld-4x3" and summary["exploring_starts"] and not summary["first_visit"]
    assert summary["decision_states"] == 9 and summary["episodes"] == 60
    assert (tmp_path / "policy.png").exists()


def test_recipe_same_seed_same_numbers_and_bad_flags(tmp_path, capsys):
    argv = ["--episodes", "30", "--runs", "2", "--envs-per-run", "3", "--evaluations", "3", "--no-progress"]
    a = run_recipe("mc_control", argv + ["--out", str(tmp_path / "a")])
    b = run_recipe("mc_control", argv + ["--out", str(tmp_path / "b")])
    assert a["policy_agreement"] == b["policy_agreement"] and a["env_steps"] == b["env_steps"]
    for flags, name in ((["--first-visit", "--every-visit"], "--every-visit"), (["--episodes", "0"], "--episodes"),
                        (["--alpha", "2"], "--alpha")):
        with pytest.raises(SystemExit) as exit_info:
            run_recipe("mc_control", flags + ["--out", str(tmp_path / "x")])
        assert exit_info.value.code == 2
        assert name in capsys.readouterr().err


# ----------------------------------------------------------------------------------------------- reproduction
def per_run_results(folder):
    """Per run, from the saved Q-tables: the fraction of clear-cut decision states (|Q*(s, stick) -
    Q*(s, hit)| >= 0.02) whose greedy action is optimal, and the exact value of the greedy policy.
    Computed here from value iteration (which equals the book's Figure 5.2, tests/test_textbook_values.py),
    independently of the recipe's own bookkeeping."""
    from components.planning import greedy_action_mask, policy_evaluation, value_iteration

    model = make_env("blackjack").model
    optimal = value_iteration(model)
    q_star = optimal.q_values[:200]
    clear = (q_star[:, 0] - q_star[:, 1]).abs() >= 0.02
    assert int(clear.sum()) == 195
    table = torch.load(folder / "checkpoint.pt")["q"]["table"]
    greedy = table.argmax(-1)
    optimal_action = greedy_action_mask(optimal.q_values)[:200]
    agree = optimal_action.expand(len(table), -1, -1).gather(-1, greedy[:, :200].unsqueeze(-1)).squeeze(-1)
    value = policy_evaluation(model, greedy).values @ model.initial
    return agree[:, clear].float().mean(-1), value, float(model.initial @ optimal.values)


@pytest.mark.slow
def test_monte_carlo_es_recovers_the_books_figure_5_2_except_at_near_ties(tmp_path):
    # Monte-Carlo ES (book §5.3, how Figure 5.2 was made): 8 agents x 500 000 episodes, 1000 at a time.
    # Measured (seeds 0, 1, 2; 8 runs each): mean agreement on the 195 clear-cut states 99.3%, 99.5%,
    # 99.2% (s.e. 0.1-0.2%), lowest single run 98.5%; greedy-policy value -0.0474, -0.0470, -0.0472
    # (optimum -0.0466), worst single run -0.0491. (With 10^6 episodes: 99.8-99.9%, every run >= 99.5%.)
    # Tolerances: ~3 run-to-run standard deviations below the measured values.
    summary = run_recipe("mc_control", ["--exploring-starts", "--runs", "8", "--envs-per-run", "1000",
                                        "--episodes", "500000", "--out", str(tmp_path), "--no-progress"])
    agree, value, optimal_value = per_run_results(tmp_path)
    assert agree.mean() >= 0.985 and agree.min() >= 0.97, agree.tolist()
    assert (value >= optimal_value - 0.005).all() and value.mean() >= optimal_value - 0.002, value.tolist()
    assert summary["policy_agreement_clear"] == pytest.approx(agree.mean().item(), abs=1e-6)


@pytest.mark.slow
def test_glie_mc_control_with_one_over_k_learns_blackjack_but_stalls_short_of_the_optimum(tmp_path):
    # The lecture's GLIE schedule ε_k = 1/k: 8 agents x 100 000 episodes, 100 at a time.
    # Measured (seeds 0, 1, 2): mean agreement on the clear-cut states 74.2%, 74.7%, 72.4% (s.e. ~1%,
    # single runs 68-80%), up from 63% after the first 2000 episodes; greedy-policy value -0.107,
    # -0.105, -0.103 (s.e. 0.005) -- no better than "always stick" (-0.106), far from the optimum
    # (-0.0466). It does not reach Figure 5.2: ε = 1/k explores in only ~ln k episodes, so estimates
    # of the action not chosen early stay frozen (80.0% ± 0.7% after 10^6 episodes, 10 agents x 1000).
    # Monte-Carlo ES (above) and GLIE per state (below) do reach it. Tolerances: ~3 standard errors below
    # the measured means.
    summary = run_recipe("mc_control", ["--schedule", "episodes", "--runs", "8", "--envs-per-run", "100",
                                        "--episodes", "100000", "--out", str(tmp_path), "--no-progress"])
    agree, value, optimal_value = per_run_results(tmp_path)
    _, _, rows = read_outputs(tmp_path)
    first = float(rows[0]["policy_agreement_clear"])
    assert agree.mean() >= 0.69 and agree.min() >= 0.6, agree.tolist()
    assert agree.mean() >= first + 0.05
    assert value.mean() >= -0.125 and (value < optimal_value - 0.01).all(), value.tolist()
    assert float(rows[-1]["mean_return"]) > float(rows[0]["mean_return"])
    assert summary["episodes"] == 8 * 100000


@pytest.mark.slow
def test_glie_mc_control_per_state_recovers_figure_5_2_except_at_near_ties(tmp_path):
    # The recipe's book preset: GLIE with ε(s) = 100 / (100 + N(s)), 10 agents x 2 000 000 episodes.
    # Measured (seeds 0, 1, 2; `python -m recipes mc_control --preset book --seed S`): agreement on the 195 states with
    # |Q* gap| >= 0.02: 97.4%, 97.1%, 97.2% (s.e. ~0.3%, lowest single run 94.9%); on the 170 with gap
    # >= 0.1: 99.7%, 99.4%, 99.6% (lowest run 98.8%); greedy-policy value -0.0505, -0.0511, -0.0501
    # (optimum -0.0466). The remaining errors are states whose non-greedy action got a few hundred
    # returns, too few to resolve gaps under ~0.1. Tolerances: ~3 standard errors below the means.
    summary = run_recipe("mc_control", ["--preset", "book", "--out", str(tmp_path), "--no-progress"])
    assert summary["schedule"] == "state-visits" and summary["episodes_per_run"] == 2_000_000
    agree, value, optimal_value = per_run_results(tmp_path)
    assert agree.mean() >= 0.96 and agree.min() >= 0.93, agree.tolist()
    model = make_env("blackjack").model
    from components.planning import greedy_action_mask, value_iteration

    q_star = value_iteration(model).q_values[:200]
    wide_gap = (q_star[:, 0] - q_star[:, 1]).abs() >= 0.1
    greedy = torch.load(tmp_path / "checkpoint.pt")["q"]["table"][:, :200].argmax(-1)
    optimal = greedy_action_mask(value_iteration(model).q_values)[:200]
    agree_wide = optimal.expand(len(greedy), -1, -1).gather(-1, greedy.unsqueeze(-1)).squeeze(-1)[:, wide_gap]
    assert agree_wide.float().mean() >= 0.985, agree_wide.float().mean(-1).tolist()
    assert value.mean() >= optimal_value - 0.008, value.tolist()
