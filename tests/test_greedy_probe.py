"""The learned action probabilities the policy-gradient recipes write for tasks without a table (CartPole, dm-control):
GreedyProbe's numbers against closed forms, its states from a greedy episode, and the recipes' files against the
checkpoint they saved."""

from __future__ import annotations

import csv
import math

import pytest
import torch

from components.io.policy_gradient import GreedyProbe, action_labels
from components.loops.episodic import MASK_KEY, play_episodes
from components.loops.policy_agents import build_policy_agents
from components.modules.policies import policy_probabilities
from recipes import run_recipe


def hand_probe() -> GreedyProbe:
    probabilities = torch.tensor([[[0.5, 0.5], [1.0, 0.0]], [[0.9, 0.1], [0.2, 0.8]]])
    mask = torch.tensor([[True, True], [True, False]])  # run 1's episode lasted one step
    return GreedyProbe(torch.zeros(2, 2, 3), probabilities, mask)


def test_greedy_probability_and_entropy_are_masked_means_of_the_closed_forms():
    probe = hand_probe()
    torch.testing.assert_close(probe.greedy_probability(), torch.tensor([0.75, 0.9]))
    h_09 = -(0.9 * math.log(0.9) + 0.1 * math.log(0.1))
    torch.testing.assert_close(probe.entropy(), torch.tensor([math.log(2) / 2, h_09]))  # 0 log 0 = 0, not NaN


def test_cat_pads_the_shorter_episodes_and_keeps_each_runs_numbers():
    longer = GreedyProbe(torch.ones(1, 3, 3), torch.tensor([[[0.6, 0.4], [0.7, 0.3], [0.8, 0.2]]]),
                         torch.tensor([[True, True, True]]))
    both = GreedyProbe.cat([hand_probe(), longer])
    assert both.probabilities.shape == (3, 3, 2) and both.observations.shape == (3, 3, 3)
    assert both.mask.tolist() == [[True, True, False], [True, False, False], [True, True, True]]
    torch.testing.assert_close(both.greedy_probability(), torch.tensor([0.75, 0.9, 0.7]))


def test_record_reads_the_policy_at_the_states_of_its_own_greedy_episode():
    torch.manual_seed(0)
    agents = build_policy_agents("CartPole-v1", 3, seed=4, hidden=(8, 8))
    probe = GreedyProbe.record(agents, max_steps=200)
    assert probe.probabilities.shape[:2] == probe.mask.shape and probe.probabilities.shape[-1] == 2
    torch.testing.assert_close(probe.probabilities.sum(-1), torch.ones(probe.mask.shape))
    with torch.no_grad():
        again = policy_probabilities(agents.actor, probe.observations)
    torch.testing.assert_close(again, probe.probabilities)
    # the same greedy episodes, replayed: every action taken was the most probable one
    torch.manual_seed(0)
    agents_again = build_policy_agents("CartPole-v1", 3, seed=4, hidden=(8, 8))
    trajectory, mask = play_episodes(agents_again.env, agents_again.actor, 200, greedy=True)
    assert torch.equal(mask, trajectory.get(MASK_KEY))
    taken = trajectory.get("action").reshape(mask.shape)
    with torch.no_grad():
        greedy = policy_probabilities(agents_again.actor, trajectory).argmax(-1)
    assert torch.equal(taken[mask], greedy[mask])
    lengths = mask.sum(-1)
    assert (lengths >= 8).all() and (lengths < 200).all()  # an untrained greedy CartPole policy falls over


def test_a_uniform_policy_is_one_over_a_sure_with_entropy_ln_a():
    pytest.importorskip("dm_control")
    agents = build_policy_agents("cartpole-balance", 2, action_repeat=4)  # a tile-coded softmax at θ = 0
    probe = GreedyProbe.record(agents, max_steps=10)
    torch.testing.assert_close(probe.greedy_probability(), torch.full((2,), 1 / 3))
    torch.testing.assert_close(probe.entropy(), torch.full((2,), math.log(3)))
    assert action_labels(agents) == ["u=-1", "u=0", "u=1"]


@pytest.mark.parametrize("recipe, extra", [("reinforce", ["--baseline"]), ("actor_critic", []),
                                           ("actor_critic", ["--lmbda", "0.9"])])
def test_the_recipes_write_the_probabilities_of_the_policy_they_saved(tmp_path, recipe, extra):
    folder = tmp_path / "run"
    summary = run_recipe(recipe, ["--task", "CartPole-v1", "--runs", "2", "--episodes", "2", "--hidden", "16",
                                  "--seed", "2", *extra, "--out", str(folder), "--no-progress"])
    assert (folder / "action_probabilities.png").exists()
    with open(folder / "action_probabilities.csv") as file:
        rows = list(csv.DictReader(file))
    assert {"run", "setting", "step", "observation_0", "observation_3", "p_push left", "p_push right"} <= set(rows[0])
    assert {row["run"] for row in rows} == {"0", "1"}
    observations = torch.tensor([[float(row[f"observation_{d}"]) for d in range(4)] for row in rows])
    written = torch.tensor([[float(row["p_push left"]), float(row["p_push right"])] for row in rows])
    runs = torch.tensor([int(row["run"]) for row in rows])
    # the saved actor, loaded into a fresh one, gives the same probabilities at the written states
    agents = build_policy_agents("CartPole-v1", 2, hidden=(16,), baseline=True)
    agents.actor_head.load_state_dict(torch.load(folder / "checkpoint.pt", weights_only=True)["actor"])
    with torch.no_grad():
        for run in (0, 1):
            states = observations[runs == run]
            inputs = torch.zeros(2, len(states), 4)
            inputs[run] = states
            expected = policy_probabilities(agents.actor, inputs)[run]
            torch.testing.assert_close(written[runs == run], expected, atol=2e-5, rtol=0)
    name = next(key for key in summary if key.startswith("greedy_action_probability_") and not key.endswith("_se"))
    sure = written.max(-1).values
    means = torch.stack([sure[runs == r].mean() for r in (0, 1)])
    assert summary[name] == pytest.approx(means.mean().item(), abs=1e-4)
    setting = name.removeprefix("greedy_action_probability_")
    assert 0 <= summary[f"policy_entropy_{setting}"] <= math.log(2)
