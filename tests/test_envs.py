"""Finite MDPs: specs, sampling against the model, batching, seeding, partial resets, input checks."""

import random

import matplotlib
import matplotlib.text
import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import StepCounter, TransformedEnv
from torchrl.envs.utils import check_env_specs

from components.envs import (
    TASKS,
    FiniteMDP,
    FiniteModel,
    GridWorld,
    blackjack_decode,
    blackjack_model,
    blackjack_state,
    make_env,
)
from components.envs.blackjack import DRAW, HIT, LOSE, STICK, WIN

matplotlib.use("Agg")


def random_model(n_states=5, n_actions=3, seed=0, n_terminal=1):
    g = torch.Generator().manual_seed(seed)
    P = torch.rand(n_states, n_actions, n_states, generator=g) ** 3
    P = P / P.sum(-1, keepdim=True)
    R = torch.randn(n_states, n_actions, n_states, generator=g)
    terminal = torch.zeros(n_states, dtype=torch.bool)
    terminal[n_states - n_terminal:] = True
    return FiniteModel.from_tensors(P, R, terminal, gamma=0.9)


@pytest.mark.parametrize("task", sorted(TASKS))
@pytest.mark.parametrize("batch_size", [(), (3,), (2, 2)])
def test_check_env_specs_every_task(task, batch_size):
    env = make_env(task, batch_size)
    check_env_specs(env)
    assert env.batch_size == torch.Size(batch_size)
    rollout = env.rollout(5, break_when_any_done=False)
    assert rollout["observation"].dtype == torch.long
    assert rollout.shape == torch.Size(batch_size) + (5,)


def empirical_next_state(env, state, action, n):
    """Step ``n`` copies of a batched env once from ``state`` with ``action``; return s' and rewards."""
    env.set_state(state)
    td = TensorDict({"action": torch.full((n,), action)}, batch_size=[n])
    out = env.step(td)["next"]
    return out["observation"], out["reward"].squeeze(-1)


def assert_matches_model(env, pairs, n=4000, sigmas=6.0):
    for state, action in pairs:
        next_state, reward = empirical_next_state(env, state, action, n)
        freq = torch.bincount(next_state, minlength=env.n_states).double() / n
        p = env.P[state, action].double()
        tolerance = sigmas * (p * (1 - p) / n).sqrt() + 1e-9
        assert ((freq - p).abs() <= tolerance).all(), (env.name, state, action, (freq - p).abs().max())
        # Rewards are the model's R[s, a, s'] for the sampled s'.
        assert torch.allclose(reward, env.R[state, action, next_state])


@pytest.mark.parametrize("task", sorted(TASKS))
def test_sampled_transitions_match_P(task):
    env = make_env(task, 4000, seed=1)
    live = (~env.terminal).nonzero().squeeze(-1).tolist()
    pairs = [(s, a) for s in live for a in range(env.n_actions)]
    if len(pairs) > 60:  # keep large tasks fast: a deterministic sample of pairs
        pairs = random.Random(0).sample(pairs, 60)
    assert_matches_model(env, pairs)


def test_blackjack_every_pair_matches_P():
    env = make_env("blackjack", 3000, seed=2)
    pairs = [(s, a) for s in range(200) for a in (STICK, HIT)]
    assert_matches_model(env, pairs, n=3000)


def test_initial_distribution_is_sampled():
    env = make_env("blackjack", 20000, seed=3)
    start = env.reset()["observation"]
    freq = torch.bincount(start, minlength=env.n_states).double() / 20000
    p = env.initial.double()
    assert ((freq - p).abs() <= 6 * (p * (1 - p) / 20000).sqrt() + 1e-9).all()


# --------------------------------------------------------------------------- blackjack's exact model
def draw_card(rng):
    return min(rng.randint(1, 13), 10)


def simulate_stick(player_sum, dealer_card, rng):
    """Play the dealer's hand card by card, as the rules say; return 'win', 'draw' or 'lose'."""
    hard, ace = dealer_card, dealer_card == 1
    while True:
        total = hard + 10 if ace and hard + 10 <= 21 else hard
        if total >= 17:
            break
        card = draw_card(rng)
        hard, ace = hard + card, ace or card == 1
    if total > 21 or total < player_sum:
        return "win"
    return "draw" if total == player_sum else "lose"


@pytest.mark.parametrize("player_sum,dealer_card", [(20, 10), (13, 2), (18, 1), (21, 7), (16, 6)])
def test_blackjack_stick_model_matches_card_simulation(player_sum, dealer_card):
    model = blackjack_model()
    rng = random.Random(player_sum * 100 + dealer_card)
    n = 40000
    outcomes = [simulate_stick(player_sum, dealer_card, rng) for _ in range(n)]
    state = blackjack_state(player_sum, dealer_card, False)
    for name, index in (("win", WIN), ("draw", DRAW), ("lose", LOSE)):
        p = model.P[state, STICK, index].item()
        freq = outcomes.count(name) / n
        assert abs(freq - p) <= 5 * (p * (1 - p) / n) ** 0.5 + 1e-9, (name, freq, p)


def test_blackjack_hit_model():
    model = blackjack_model()
    s = blackjack_state(13, 2, True)
    # From 13 with a usable ace a ten makes 23 -> the ace counts 1 -> 13 without usable ace.
    assert model.P[s, HIT, blackjack_state(13, 2, False)].item() == pytest.approx(4 / 13)
    assert model.P[s, HIT, LOSE].item() == 0.0  # a usable ace cannot bust on one card
    s = blackjack_state(20, 5, False)
    assert model.P[s, HIT, blackjack_state(21, 5, False)].item() == pytest.approx(1 / 13)
    assert model.P[s, HIT, LOSE].item() == pytest.approx(12 / 13)
    assert blackjack_decode(blackjack_state(17, 9, True)) == (17, 9, True)
    assert blackjack_decode(WIN) == "win"
    assert model.initial.sum().item() == pytest.approx(1.0)
    # Every state with sum 12..21 can be a start state, e.g. 12 from a pair of sixes.
    assert (model.initial[:200] > 0).all()


# --------------------------------------------------------------------------- batching, seeding, resets
def test_same_seed_same_episodes_and_copies_independent():
    def run(seed):
        env = make_env("gridworld-4x3", 8, seed=seed)
        env.reset()
        states = []
        for t in range(30):
            td = env.step(TensorDict({"action": torch.full((8,), t % 4)}, batch_size=[8]))
            states.append(td["next", "observation"])
            env.reset(TensorDict({"_reset": td["next", "done"]}, batch_size=[8]))
        return torch.stack(states)

    a, b, c = run(0), run(0), run(1)
    assert torch.equal(a, b)
    assert not torch.equal(a, c)
    # Copies get their own draws: with the same actions they still part ways.
    assert not all(torch.equal(a[:, 0], a[:, i]) for i in range(1, 8))


@pytest.mark.parametrize("seed", [0, 11])
def test_env_stream_does_not_draw_in_step_with_a_generator_of_the_same_seed(seed):
    # Two generators seeded with the same number draw the same uniforms. Seeded with the raw seed, this
    # env's coin-flip start would copy the actor's first coin flips exactly (agreement 1.0).
    n = 20000
    coin_start = FiniteModel.from_tensors(torch.eye(2).unsqueeze(1), torch.zeros(2, 1, 2),
                                          initial=torch.tensor([0.5, 0.5]))
    starts = FiniteMDP(coin_start, batch_size=[n], seed=seed).reset()["observation"]
    actor_flips = (torch.rand(n, generator=torch.Generator().manual_seed(seed)) >= 0.5).long()
    agreement = (starts == actor_flips).double().mean().item()
    assert abs(agreement - 0.5) < 6 * (0.25 / n) ** 0.5
    # ...and the env's own seed still fixes its episodes.
    again = FiniteMDP(coin_start, batch_size=[n], seed=seed).reset()["observation"]
    assert torch.equal(starts, again)


def test_mountain_car_stream_does_not_draw_in_step_with_a_generator_of_the_same_seed():
    from components.envs import MountainCar

    n, seed = 20000, 3
    positions = MountainCar([n], seed=seed).reset()["observation"][:, 0].double()
    uniforms = torch.rand(n, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)
    correlation = torch.corrcoef(torch.stack([positions, uniforms]))[0, 1].item()
    assert abs(correlation) < 6 / n ** 0.5  # the raw seed gives correlation 1


def test_partial_reset_only_touches_masked_copies():
    env = make_env("cliff-walking", 4)
    env.reset()
    env.set_state(torch.tensor([5, 6, 7, 8]))
    mask = torch.tensor([[True], [False], [True], [False]])
    out = env.reset(TensorDict({"_reset": mask, "observation": env.state}, batch_size=[4]))
    start = env.layout.state_of(3, 0)
    assert out["observation"].tolist() == [start, 6, start, 8]
    assert env.state.tolist() == [start, 6, start, 8]


def test_reset_copies_is_the_partial_reset_without_torchrls_bookkeeping():
    """reset_copies(mask) draws the same start states as env.reset with a _reset mask (a random start
    distribution, two envs seeded alike), keeps the other copies' states and clocks, and returns False flags."""
    P = torch.full((4, 2, 4), 0.25)
    model = FiniteModel.from_tensors(P, torch.zeros(4, 2, 4), torch.tensor([False, False, False, True]),
                                     torch.tensor([0.2, 0.3, 0.5, 0.0]))
    envs = [FiniteMDP(model, [50], seed=3, max_steps=5) for _ in range(2)]
    for env in envs:
        env.reset()
        env.step(TensorDict(action=torch.zeros(50, dtype=torch.long), batch_size=[50]))
    mask = torch.arange(50) % 3 == 0
    before = envs[0].state
    by_torchrl = envs[0].reset(TensorDict({"_reset": mask.unsqueeze(-1), "observation": before}, batch_size=[50]))
    fast = envs[1].reset_copies(mask)
    assert torch.equal(fast["observation"], by_torchrl["observation"]) and torch.equal(envs[1].state, envs[0].state)
    assert torch.equal(fast["observation"][~mask], before[~mask])
    assert not (fast["observation"][mask] == before[mask]).all()  # fresh draws (the start distribution is random)
    for key in ("done", "terminated", "truncated"):
        assert fast[key].shape == (50, 1) and not fast[key].any()
    # the kept copies keep their clocks: one more step truncates none of them yet (limit 5, 2 steps taken)
    step = envs[1].step(TensorDict(action=torch.zeros(50, dtype=torch.long), batch_size=[50]))
    assert not step["next", "truncated"].any()


def test_termination_and_truncation_flags():
    env = make_env("double-bandit", 2)
    rollout = env.rollout(100, break_when_any_done=False)
    assert rollout["next", "truncated"][:, -1].all() and not rollout["next", "truncated"][:, :-1].any()
    assert not rollout["next", "terminated"].any()
    env = make_env("random-walk-5", 1000, seed=4)
    rollout = env.rollout(1, break_when_any_done=False)
    # From C one step never ends the walk; the step counter is off.
    assert not rollout["next", "done"].any()
    env = make_env("gridworld-4x3", 1, max_steps=3)
    rollout = env.rollout(3, break_when_any_done=False)
    assert rollout["next", "done"][..., -1, :].all()


def test_works_inside_torchrl_transforms_and_keeps_its_model():
    env = TransformedEnv(make_env("gridworld-4x3", 2), StepCounter(max_steps=5))
    check_env_specs(env)
    assert env.P.shape == (11, 4, 11)  # the model is readable through the transform
    assert env.gamma == 1.0


# --------------------------------------------------------------------------- grid worlds
def test_grid_walls_block_and_noise_slips():
    env = GridWorld.from_text(["S.", "#."], terminal_rewards={}, noise=0.2, living_reward=-1.0)
    layout = env.layout
    s = layout.state_of(0, 0)
    down, right = env.model.action_names.index("down"), env.model.action_names.index("right")
    # Down into the wall: stays with 0.8; slips left (off the grid: stays) and right with 0.1 each.
    assert env.P[s, down, s].item() == pytest.approx(0.9)
    assert env.P[s, down, layout.state_of(0, 1)].item() == pytest.approx(0.1)
    assert env.P[s, right, layout.state_of(0, 1)].item() == pytest.approx(0.8)
    reachable = env.P[s, right] > 0
    assert torch.all(env.R[s, right][reachable] == -1.0)


def test_exit_variant_pays_reward_on_exit():
    env = make_env("gridworld-4x3-exit")
    plus = env.layout.state_of(0, 3)
    exited = env.n_states - 1
    assert not env.terminal[plus] and env.terminal[exited]
    assert torch.all(env.P[plus, :, exited] == 1.0) and torch.all(env.R[plus, :, exited] == 1.0)


def test_windy_and_cliff_dynamics():
    env = make_env("windy-gridworld")
    layout, right = env.layout, env.model.action_names.index("right")
    # Moving right from column 6 (wind 2) from row 3 lands two rows up in column 7.
    assert env.P[layout.state_of(3, 6), right, layout.state_of(1, 7)].item() == 1.0
    env = make_env("windy-gridworld-stochastic")
    row = env.P[layout.state_of(3, 6), right]
    assert torch.allclose(row[[layout.state_of(r, 7) for r in (0, 1, 2)]], torch.full((3,), 1 / 3))
    env = make_env("cliff-walking")
    start = env.layout.state_of(3, 0)
    assert env.P[start, right, start].item() == 1.0 and env.R[start, right, start].item() == -100.0


def test_grid_draws_and_prints():
    env = make_env("gridworld-4x3")
    values = torch.linspace(-1, 1, env.n_states)
    policy = torch.zeros(env.n_states, dtype=torch.long)
    fig = env.render(values=values, policy=policy, trajectory=[8, 5, 0, 1, 2, 3])
    ax = fig.axes[0]
    assert len([t for t in ax.texts if isinstance(t, matplotlib.text.Annotation)]) == 9  # one arrow per non-terminal cell
    assert len(ax.lines) == 1  # the trajectory
    text = env.format_policy(policy)
    assert text.splitlines()[1].split() == ["↑", "#", "↑", "-1"]
    env = make_env("blackjack")
    fig = env.render(values=torch.zeros(env.n_states), policy=torch.ones(env.n_states, dtype=torch.long))
    assert len(fig.axes) == 6  # policy and value, with and without a usable ace, plus two colour bars
    env = make_env("random-walk-5")
    fig = env.render(values=torch.arange(7.0), policy=torch.zeros(7, dtype=torch.long))
    assert [p.get_height() for p in fig.axes[0].patches] == [1.0, 2.0, 3.0, 4.0, 5.0]  # terminals skipped


# --------------------------------------------------------------------------- bad input
def test_bad_input_raises_value_error_naming_the_problem():
    P = torch.full((3, 2, 3), 1 / 3)
    R = torch.zeros(3, 2)
    with pytest.raises(ValueError, match="sum to 1"):
        FiniteModel.from_tensors(P * 1.1, R)
    bad = P.clone()
    bad[0, 0] = torch.tensor([1.5, -0.5, 0.0])
    with pytest.raises(ValueError, match="negative"):
        FiniteModel.from_tensors(bad, R)
    with pytest.raises(ValueError, match="gamma"):
        FiniteModel.from_tensors(P, R, gamma=1.5)
    with pytest.raises(ValueError, match="gamma"):
        FiniteModel.from_tensors(P, R, gamma=-0.1)
    with pytest.raises(ValueError, match="R must have shape"):
        FiniteModel.from_tensors(P, torch.zeros(3, 3))
    with pytest.raises(ValueError, match="S, A, S"):
        FiniteModel.from_tensors(torch.full((3, 2, 4), 0.25), R)
    with pytest.raises(ValueError, match="terminal must have shape"):
        FiniteModel.from_tensors(P, R, terminal=torch.zeros(4, dtype=torch.bool))
    with pytest.raises(ValueError, match="initial puts probability on a terminal"):
        FiniteModel.from_tensors(P, R, terminal=torch.tensor([True, False, False]), initial=torch.ones(3))
    with pytest.raises(ValueError, match="unknown task 'gridworld-4x4'.*gridworld-4x3"):
        make_env("gridworld-4x4")
    with pytest.raises(ValueError, match="unknown map characters"):
        GridWorld.from_text(["S.x"])
    with pytest.raises(ValueError, match="equal length"):
        GridWorld.from_text(["S..", "."])
    with pytest.raises(ValueError, match="noise"):
        GridWorld.from_text(["S."], noise=2.0)
    with pytest.raises(ValueError, match="state must not be terminal"):
        make_env("random-walk-5").set_state(0)


def test_reward_table_r_s_a_is_accepted_and_terminal_rows_absorb():
    P = torch.full((3, 2, 3), 1 / 3)
    R = torch.tensor([[1.0, 2.0], [3.0, 4.0], [5.0, 6.0]])
    model = FiniteModel.from_tensors(P, R, terminal=torch.tensor([False, False, True]))
    assert torch.equal(model.R[1, 0], torch.full((3,), 3.0))
    assert torch.equal(model.P[2, :, 2], torch.ones(2)) and (model.R[2] == 0).all()
    assert torch.allclose(model.expected_reward[0], torch.tensor([1.0, 2.0]))
    env = FiniteMDP(model, batch_size=[2])
    check_env_specs(env)


def test_random_model_env_matches_P():
    env = FiniteMDP(random_model(6, 3, seed=5), batch_size=[5000], seed=7)
    assert_matches_model(env, [(s, a) for s in range(5) for a in range(3)], n=5000)


def test_model_keeps_float64_and_stack_checks_gamma():
    P = torch.full((3, 2, 3), 1 / 3, dtype=torch.float64)
    model = FiniteModel.from_tensors(P, torch.zeros(3, 2), gamma=0.9)
    assert model.P.dtype == model.R.dtype == model.initial.dtype == torch.float64
    other = FiniteModel.from_tensors(P, torch.zeros(3, 2), gamma=0.5)
    with pytest.raises(ValueError, match="share one gamma"):
        FiniteModel.stack([model, other])
    batch = FiniteModel.stack([model, model])
    assert batch.batch_shape == (2,) and torch.equal(batch[1].P, model.P)
    bad = torch.full((2, 3, 2, 3), 1 / 3)
    bad[1, 2, 0] = torch.tensor([1.5, -0.5, 0.0])
    with pytest.raises(ValueError, match=r"state 2 of batch element \(1,\)"):
        FiniteModel.from_tensors(bad, torch.zeros(2, 3, 2))


def test_set_state_with_a_mask_moves_only_those_copies():
    env = make_env("cliff-walking", 3, max_steps=5)
    env.reset()
    env.step(TensorDict({"action": torch.zeros(3, dtype=torch.long)}, batch_size=[3]))  # one step in
    before = env.state
    env.set_state(torch.tensor([5, 6, 7]), mask=torch.tensor([True, False, True]))
    assert env.state.tolist() == [5, before[1].item(), 7]
    assert env._steps.tolist() == [0, 1, 0]  # the unmoved copy keeps its time in the episode


def test_starting_in_one_state_and_the_stick_from_policy():
    from components.envs import stick_from_policy

    model = make_env("blackjack").model
    start = blackjack_state(13, 2, True)
    one_state = model.starting_in(start)
    assert one_state.initial[start] == 1 and one_state.initial.sum() == 1
    assert torch.equal(one_state.P, model.P) and model.initial[start] < 1  # the original is untouched
    env = FiniteMDP(one_state, batch_size=[50], seed=0)
    assert (env.reset()["observation"] == start).all()
    with pytest.raises(ValueError, match="terminal"):
        model.starting_in(int(model.terminal.nonzero()[0]))
    with pytest.raises(ValueError, match="state must be"):
        model.starting_in(10_000)
    policy = stick_from_policy(18)
    assert policy[blackjack_state(17, 5, False)] == HIT and policy[blackjack_state(18, 5, True)] == STICK
    with pytest.raises(ValueError, match="threshold"):
        stick_from_policy(30)


def test_a_deterministic_model_steps_by_lookup_and_draws_no_random_numbers():
    """Cliff walking's P is one-hot: its steps (and its fixed start) must not consume the env's generator,
    while a stochastic task's steps do; the transitions themselves are checked against P above."""
    for task, deterministic in (("cliff-walking", True), ("random-walk-5", False)):
        env = make_env(task, 64, seed=0)
        td = env.reset()
        before = env._rng.get_state()
        for _ in range(3):
            td["action"] = torch.zeros(64, dtype=torch.long)
            td = env.step(td)["next"]
        assert torch.equal(env._rng.get_state(), before) == deterministic, task


def test_deterministic_outcomes_are_the_models_one_hot_rows_and_none_when_stochastic():
    env = make_env("cliff-walking")
    next_state, reward = env.deterministic_outcomes
    assert torch.equal(next_state, env.P.argmax(-1))
    assert torch.equal(reward, env.R.gather(-1, env.P.argmax(-1, keepdim=True)).squeeze(-1))
    next_state[0, 0] = 5  # a copy: the env's own table is untouched
    assert torch.equal(env.deterministic_outcomes[0], env.P.argmax(-1))
    assert make_env("random-walk-5").deterministic_outcomes is None
