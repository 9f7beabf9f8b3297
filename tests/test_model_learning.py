"""Model-based learning (components.planning.model_learning): counts, T̂, R̂ and planning on them."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from components.envs.model import FiniteModel
from components.planning import ModelEstimate, estimate_model, policy_evaluation, value_iteration


def transitions_td(state, action, next_state, reward, terminated) -> TensorDict:
    """Transitions with TorchRL's keys; reward and terminated get their trailing dim of 1."""
    state = torch.as_tensor(state)
    return TensorDict(
        {
            "observation": state,
            "action": torch.as_tensor(action),
            "next": {
                "observation": torch.as_tensor(next_state),
                "reward": torch.as_tensor(reward, dtype=torch.float32).unsqueeze(-1),
                "terminated": torch.as_tensor(terminated, dtype=torch.bool).unsqueeze(-1),
            },
        },
        batch_size=state.shape,
    )


# ---------------------------------------------------------------------------------------------------
# The example of lecture note 003
# ---------------------------------------------------------------------------------------------------

STATES = ("A", "B", "C", "D", "E", "x")
ACTIONS = ("north", "east", "exit")
EPISODES = [
    [("B", "east", "C", -1), ("C", "east", "D", -1), ("D", "exit", "x", +10)],
    [("B", "east", "C", -1), ("C", "east", "D", -1), ("D", "exit", "x", +10)],
    [("E", "north", "C", -1), ("C", "east", "D", -1), ("D", "exit", "x", +10)],
    [("E", "north", "C", -1), ("C", "east", "A", -1), ("A", "exit", "x", -10)],
]


def note_003_transitions() -> TensorDict:
    """The four observed episodes as a [4 episodes, 3 steps] TensorDict."""
    s = [[STATES.index(step[0]) for step in episode] for episode in EPISODES]
    a = [[ACTIONS.index(step[1]) for step in episode] for episode in EPISODES]
    s_next = [[STATES.index(step[2]) for step in episode] for episode in EPISODES]
    r = [[step[3] for step in episode] for episode in EPISODES]
    done = [[step[2] == "x" for step in episode] for episode in EPISODES]
    return transitions_td(s, a, s_next, r, done)


def test_note_003_learned_model():
    model = estimate_model(
        note_003_transitions(), len(STATES), len(ACTIONS), gamma=1.0, state_names=STATES, action_names=ACTIONS
    )
    A, B, C, D, E, x = range(6)
    north, east, exit_ = range(3)
    assert model.P[B, east, C] == 1.0
    assert model.P[C, east, D] == 0.75
    assert model.P[C, east, A] == 0.25
    assert model.R[B, east, C] == -1
    assert model.R[C, east, D] == -1
    assert model.R[D, exit_, x] == +10
    assert model.R[A, exit_, x] == -10
    assert model.terminal.tolist() == [False, False, False, False, False, True]
    assert model.P[B, north, B] == 1.0 and model.R[B, north].abs().sum() == 0  # never tried: self-loop, 0

    # Solving the learned model for the observed policy gives values consistent across states:
    # B and E both go to C, so unlike direct evaluation (B = +8, E = -2) they get the same value.
    observed_policy = torch.tensor([exit_, east, east, exit_, north, exit_])
    result = policy_evaluation(model, observed_policy)
    assert result.converged
    torch.testing.assert_close(result.values, torch.tensor([-10.0, 3.0, 4.0, 10.0, 3.0, 0.0]))


def test_note_003_estimate_pools_episodes_and_counts_everything():
    estimate = ModelEstimate.from_transitions(note_003_transitions(), 6, 3)
    assert estimate.run_shape == ()
    assert estimate.counts.sum() == 12
    assert estimate.visits[2, 1] == 4  # C, east
    assert estimate.terminated_arrivals.tolist() == [0, 0, 0, 0, 0, 4]
    assert estimate.transition_probabilities[0, 0].sum() == 0  # A, north never tried
    assert estimate.transition_probabilities.dtype == estimate.mean_rewards.dtype == torch.float64


# ---------------------------------------------------------------------------------------------------
# Statistics on a random MDP
# ---------------------------------------------------------------------------------------------------

N_STATES, N_ACTIONS, N_TRANSITIONS = 6, 3, 200_000


def random_mdp(seed) -> FiniteModel:
    generator = torch.Generator().manual_seed(seed)
    P = torch.rand(N_STATES, N_ACTIONS, N_STATES, generator=generator) ** 2
    P = P / P.sum(-1, keepdim=True)
    R = torch.randn(N_STATES, N_ACTIONS, N_STATES, generator=generator)
    terminal = torch.zeros(N_STATES, dtype=torch.bool)
    terminal[-1] = True
    return FiniteModel.from_tensors(P, R, terminal, gamma=0.9)


def sample_transitions(model: FiniteModel, n, seed, reward_noise=1.0) -> TensorDict:
    """i.i.d. transitions from non-terminal states under the uniform random policy, sampled from P."""
    generator = torch.Generator().manual_seed(seed)
    live_states = (~model.terminal).nonzero().squeeze(-1)
    state = live_states[torch.randint(len(live_states), (n,), generator=generator)]
    action = torch.randint(model.n_actions, (n,), generator=generator)
    next_state = torch.multinomial(model.P[state, action], 1, generator=generator).squeeze(-1)
    reward = model.R[state, action, next_state] + reward_noise * torch.randn(n, generator=generator)
    return transitions_td(state, action, next_state, reward, model.terminal[next_state])


@pytest.fixture(scope="module")
def true_model_and_data():
    model = random_mdp(seed=0)
    return model, sample_transitions(model, N_TRANSITIONS, seed=1)


def test_estimated_transition_probabilities_and_rewards_converge(true_model_and_data):
    model, data = true_model_and_data
    estimate = ModelEstimate.from_transitions(data, N_STATES, N_ACTIONS)
    live = ~model.terminal
    visits = estimate.visits[live].double().unsqueeze(-1)  # [live S, A, 1], about 11k each
    P = model.P[live].double()
    P_hat = estimate.transition_probabilities[live]
    # Each T̂(s, a, s') is a binomial proportion: standard error sqrt(p (1 - p) / N(s, a)).
    assert ((P_hat - P).abs() <= 5 * (P * (1 - P) / visits).sqrt() + 1e-12).all()

    # Each R̂(s, a, s') is a mean of R(s, a, s') plus unit Gaussian noise: standard error 1 / sqrt(N).
    counts = estimate.counts[live].double()
    seen = counts > 0
    R_error = (estimate.mean_rewards[live] - model.R[live].double()).abs()
    assert (R_error[seen] <= 5 / counts[seen].sqrt()).all()
    assert seen[P * visits >= 10].all()  # all but the rarest outcomes were observed

    learned = estimate.to_model(gamma=0.9)
    assert torch.equal(learned.terminal, model.terminal)


def test_planning_on_the_estimate_finds_the_true_optimal_policy(true_model_and_data):
    model, data = true_model_and_data
    truth = value_iteration(model)
    gaps = truth.q_values.topk(2, dim=-1).values
    clear = (gaps[..., 0] - gaps[..., 1] > 0.05) | model.terminal
    assert clear.all(), "the test needs an MDP without near-ties"

    plan = value_iteration(estimate_model(data, N_STATES, N_ACTIONS, gamma=0.9))
    assert torch.equal(plan.policy, truth.policy)
    torch.testing.assert_close(plan.values, truth.values, atol=0.1, rtol=0)

    # With a handful of transitions the estimate, and hence the plan, is still poor.
    few = value_iteration(estimate_model(data[:30], N_STATES, N_ACTIONS, gamma=0.9))
    assert (few.values - truth.values).abs().max() > 0.1


def test_independent_runs_get_separate_estimates():
    models = [random_mdp(seed) for seed in (10, 11, 12)]
    runs = torch.stack([sample_transitions(m, 2_000, seed=20 + i) for i, m in enumerate(models)])  # [3, 2000]
    together = ModelEstimate.from_transitions(runs, N_STATES, N_ACTIONS, run_dims=1)
    assert together.counts.shape == (3, N_STATES, N_ACTIONS, N_STATES)
    for i in range(3):
        alone = ModelEstimate.from_transitions(runs[i], N_STATES, N_ACTIONS)
        assert torch.equal(together.counts[i], alone.counts)
        torch.testing.assert_close(together.reward_sums[i], alone.reward_sums)
    pooled = ModelEstimate.from_transitions(runs, N_STATES, N_ACTIONS)  # run_dims=0: one model for all
    assert torch.equal(pooled.counts, together.counts.sum(0))

    learned = together.to_model(gamma=0.9, initial=models[0].initial)  # one start distribution for all runs
    assert learned.batch_shape == (3,)
    assert torch.equal(learned.initial, models[0].initial.expand(3, N_STATES))
    plans = value_iteration(learned)
    for i in range(3):
        alone = value_iteration(estimate_model(runs[i], N_STATES, N_ACTIONS, gamma=0.9))
        torch.testing.assert_close(plans.values[i], alone.values, atol=1e-6, rtol=0)


def test_run_dims_two_and_time_pooled():
    data = sample_transitions(random_mdp(3), 2 * 3 * 50, seed=4).reshape(2, 3, 50)
    estimate = ModelEstimate.from_transitions(data, N_STATES, N_ACTIONS, run_dims=2)
    assert estimate.counts.shape[:2] == (2, 3)
    assert torch.equal(estimate.counts[1, 2], ModelEstimate.from_transitions(data[1, 2], N_STATES, N_ACTIONS).counts)
    assert (estimate.counts.sum((-3, -2, -1)) == 50).all()


# ---------------------------------------------------------------------------------------------------
# Details
# ---------------------------------------------------------------------------------------------------


def test_update_accumulates_and_mask_selects():
    data = sample_transitions(random_mdp(5), 1_000, seed=6)
    once = ModelEstimate.from_transitions(data, N_STATES, N_ACTIONS)
    twice = ModelEstimate(N_STATES, N_ACTIONS).update(data[:400]).update(data[400:])
    assert torch.equal(once.counts, twice.counts)
    torch.testing.assert_close(once.reward_sums, twice.reward_sums)
    assert torch.equal(once.terminated_arrivals, twice.terminated_arrivals)

    mask = torch.zeros(1_000, dtype=torch.bool)
    mask[:400] = True
    masked = ModelEstimate.from_transitions(data, N_STATES, N_ACTIONS, mask=mask)
    assert torch.equal(masked.counts, ModelEstimate.from_transitions(data[:400], N_STATES, N_ACTIONS).counts)


def test_index_formats_trailing_one_and_one_hot_give_the_same_counts():
    data = sample_transitions(random_mdp(7), 500, seed=8)
    plain = ModelEstimate.from_transitions(data, N_STATES, N_ACTIONS).counts
    trailing = data.clone()
    trailing["observation"] = data["observation"].unsqueeze(-1)
    trailing["action"] = data["action"].unsqueeze(-1)
    one_hot = data.clone()
    one_hot["observation"] = torch.nn.functional.one_hot(data["observation"], N_STATES).bool()
    one_hot["action"] = torch.nn.functional.one_hot(data["action"], N_ACTIONS)
    one_hot["next", "observation"] = torch.nn.functional.one_hot(data["next", "observation"], N_STATES).float()
    for variant in (trailing, one_hot):
        assert torch.equal(ModelEstimate.from_transitions(variant, N_STATES, N_ACTIONS).counts, plain)


def test_unvisited_pairs_and_known_terminal_states():
    # Only state 0, action 1 was ever tried: 0 --1--> 1 with reward 2.
    data = transitions_td([0, 0], [1, 1], [1, 1], [2.0, 2.0], [False, False])
    estimate = ModelEstimate.from_transitions(data, 3, 2)
    self_loop = estimate.to_model(gamma=0.5)
    assert self_loop.P[0, 1].tolist() == [0.0, 1.0, 0.0] and self_loop.R[0, 1, 1] == 2.0
    assert self_loop.P[0, 0].tolist() == [1.0, 0.0, 0.0] and self_loop.P[1, 1].tolist() == [0.0, 1.0, 0.0]
    assert self_loop.R[0, 0].abs().sum() == 0
    uniform = estimate.to_model(gamma=0.5, unvisited="uniform")
    torch.testing.assert_close(uniform.P[2, 0], torch.full((3,), 1 / 3))
    assert uniform.P[0, 1].tolist() == [0.0, 1.0, 0.0]

    known = estimate.to_model(gamma=0.5, terminal=torch.tensor([False, False, True]))
    assert known.terminal.tolist() == [False, False, True]
    assert not self_loop.terminal.any()


@pytest.mark.parametrize(
    "change, match",
    [
        (lambda td: td.exclude("action"), "action"),
        (lambda td: td.exclude(("next", "terminated")), "terminated"),
        (lambda td: td.set("action", torch.full_like(td["action"], 3)), "action"),
        (lambda td: td.set("observation", td["observation"].float()), "observation"),
        (lambda td: td.set(("next", "observation"), -td["next", "observation"] - 1), "observation"),
    ],
)
def test_bad_transitions_raise_errors_naming_the_key(change, match):
    data = change(sample_transitions(random_mdp(9), 10, seed=10))
    with pytest.raises(ValueError, match=match):
        ModelEstimate.from_transitions(data, N_STATES, N_ACTIONS)


def test_bad_arguments_raise_errors():
    data = sample_transitions(random_mdp(9), 10, seed=10)
    with pytest.raises(ValueError, match="run_dims"):
        ModelEstimate.from_transitions(data, N_STATES, N_ACTIONS, run_dims=2)
    with pytest.raises(ValueError, match="runs"):
        ModelEstimate(N_STATES, N_ACTIONS, run_shape=(4,)).update(data)
    with pytest.raises(ValueError, match="unvisited"):
        ModelEstimate.from_transitions(data, N_STATES, N_ACTIONS).to_model(gamma=0.9, unvisited="zero")
    with pytest.raises(ValueError, match="gamma"):
        estimate_model(data, N_STATES, N_ACTIONS, gamma=1.1)
    with pytest.raises(ValueError, match="mask"):
        ModelEstimate.from_transitions(data, N_STATES, N_ACTIONS, mask=torch.ones(3, dtype=torch.bool))
