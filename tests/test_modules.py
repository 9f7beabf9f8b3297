"""Contract tests for components.modules: tabular heads, ε-greedy actor, ε schedules.

Keys read and written, shapes for acting ``[n_runs]`` and trajectories ``[n_runs, T]``, independence of
runs, composition with TorchRL (QValueModule, QValueActor, rollouts, Collector), ε-greedy probabilities
against a plain loop and against sampled frequencies, determinism, schedules and error messages.
"""

from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictSequential
from torchrl.data import Categorical, OneHot
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import QValueActor, QValueModule

from components.envs import make_env
from components.modules import (
    ConstantSchedule,
    EpsilonGreedyActor,
    ExponentialSchedule,
    GlieSchedule,
    LinearSchedule,
    QTable,
    StateVisitSchedule,
    VTable,
)
from components.functional import epsilon_greedy_probabilities

N_STATES, N_ACTIONS, N_RUNS, T = 7, 4, 3, 5


def random_states(*shape, seed=0):
    return torch.randint(N_STATES, shape, generator=torch.Generator().manual_seed(seed))


def random_qtable(batch_shape=(N_RUNS,), seed=0) -> QTable:
    init = torch.randn(*batch_shape, N_STATES, N_ACTIONS, generator=torch.Generator().manual_seed(seed))
    return QTable(N_STATES, N_ACTIONS, batch_shape, init=init)


def plain_epsilon_greedy(q_row: list[float], epsilon: float) -> list[float]:
    """The lecture's definition, one state at a time."""
    best = max(q_row)
    greedy = [a for a, q in enumerate(q_row) if q == best]
    return [epsilon / len(q_row) + ((1 - epsilon) / len(greedy) if a in greedy else 0.0) for a in range(len(q_row))]


# ---------------------------------------------------------------------------------------------------
# QTable / VTable
# ---------------------------------------------------------------------------------------------------


def test_qtable_keys_and_shapes_acting_and_trajectory():
    qtable = random_qtable()
    assert qtable.in_keys == ["observation"] and qtable.out_keys == ["action_value"]
    assert isinstance(qtable.table, torch.nn.Parameter) and qtable.table.shape == (N_RUNS, N_STATES, N_ACTIONS)

    acting = qtable(TensorDict(observation=random_states(N_RUNS), batch_size=[N_RUNS]))
    assert acting["action_value"].shape == (N_RUNS, N_ACTIONS)

    states = random_states(N_RUNS, T, seed=1)
    trajectory = qtable(TensorDict(observation=states, batch_size=[N_RUNS, T]))
    assert trajectory["action_value"].shape == (N_RUNS, T, N_ACTIONS)
    for run in range(N_RUNS):  # run i reads table[i]
        for t in range(T):
            assert torch.equal(trajectory["action_value"][run, t], qtable.table[run, states[run, t]])


def test_qtable_without_runs_and_with_two_batch_dims():
    single = QTable(N_STATES, N_ACTIONS, init=torch.arange(N_STATES * N_ACTIONS, dtype=torch.float32).reshape(N_STATES, N_ACTIONS))
    states = random_states(T)
    assert torch.equal(single(observation=states), single.table[states])
    assert single(observation=torch.tensor(3)).shape == (N_ACTIONS,)

    grid = QTable(N_STATES, N_ACTIONS, batch_shape=[2, 3], init=torch.randn(2, 3, N_STATES, N_ACTIONS))
    states = random_states(2, 3, T).to(torch.int32)  # any integer dtype
    values = grid(observation=states)
    assert values.shape == (2, 3, T, N_ACTIONS)
    assert torch.equal(values[1, 2, 4], grid.table[1, 2, states[1, 2, 4]])


def test_vtable_writes_state_value_with_trailing_dim_one():
    vtable = VTable(N_STATES, [N_RUNS], init=torch.randn(N_RUNS, N_STATES))
    assert vtable.in_keys == ["observation"] and vtable.out_keys == ["state_value"]
    assert vtable.table.shape == (N_RUNS, N_STATES)
    states = random_states(N_RUNS, T)
    td = vtable(TensorDict(observation=states, batch_size=[N_RUNS, T]))
    assert td["state_value"].shape == (N_RUNS, T, 1)
    assert torch.equal(td["state_value"][2, 3, 0], vtable.table[2, states[2, 3]])
    assert vtable(observation=states[:, 0]).shape == (N_RUNS, 1)


def test_gradient_reaches_only_the_rows_read_and_only_that_run():
    qtable = random_qtable()
    states = torch.tensor([[1, 1, 4], [2, 2, 2], [0, 0, 0]])  # [n_runs, T]
    loss_run0 = qtable(observation=states)[0].pow(2).sum()
    loss_run0.backward()
    grad = qtable.table.grad
    assert grad[1:].abs().sum() == 0  # run 1 and 2 untouched
    read = torch.zeros(N_STATES, dtype=torch.bool)
    read[[1, 4]] = True
    assert grad[0, ~read].abs().sum() == 0 and (grad[0, read] != 0).all()
    # state 1 was read twice: the gradient adds up both reads
    assert torch.allclose(grad[0, 1], 2 * 2 * qtable.table[0, 1].detach())


def test_sgd_on_half_squared_error_is_the_lecture_update_in_every_run():
    """Q(S,A) ← Q(S,A) + α(target − Q(S,A)) for each run, from one SGD step of Σ_runs ½(target − Q)²."""
    alpha = 0.1
    qtable = random_qtable()
    before = qtable.values
    states, actions = torch.tensor([3, 0, 6]), torch.tensor([1, 2, 0])
    target = torch.tensor([1.0, -2.0, 0.5])
    chosen = qtable(observation=states).gather(-1, actions.unsqueeze(-1)).squeeze(-1)
    optimizer = torch.optim.SGD(qtable.parameters(), lr=alpha)
    (0.5 * (target - chosen).pow(2)).sum().backward()
    optimizer.step()
    expected = before.clone()
    runs = torch.arange(N_RUNS)
    expected[runs, states, actions] += alpha * (target - before[runs, states, actions])
    assert torch.allclose(qtable.values, expected)


def test_optimistic_and_tensor_init_values_and_reset():
    optimistic = QTable(N_STATES, N_ACTIONS, [N_RUNS], init=5.0)
    assert torch.equal(optimistic.values, torch.full((N_RUNS, N_STATES, N_ACTIONS), 5.0))
    assert torch.equal(optimistic(observation=random_states(N_RUNS)), torch.full((N_RUNS, N_ACTIONS), 5.0))

    shared = torch.randn(N_STATES, N_ACTIONS)  # one init broadcast to every run
    qtable = QTable(N_STATES, N_ACTIONS, [N_RUNS], init=shared)
    assert torch.equal(qtable.values, shared.expand(N_RUNS, -1, -1))
    with torch.no_grad():
        qtable.table.add_(1.0)
    qtable.reset_parameters()
    assert torch.equal(qtable.values, shared.expand(N_RUNS, -1, -1))

    with pytest.raises(ValueError, match="init"):
        QTable(N_STATES, N_ACTIONS, [N_RUNS], init=torch.zeros(N_STATES + 1, N_ACTIONS))


def test_values_is_a_detached_copy():
    qtable = random_qtable()
    values = qtable.values
    assert not values.requires_grad and values.shape == qtable.table.shape
    values.zero_()
    assert qtable.table.abs().sum() > 0


def test_table_errors_name_the_key_and_the_allowed_range():
    qtable = QTable(N_STATES, N_ACTIONS, [N_RUNS])
    with pytest.raises(IndexError, match=r"'observation'.*\[0, 6\]"):
        qtable(observation=torch.tensor([0, 7, 1]))
    with pytest.raises(IndexError, match=r"'observation'.*\[0, 6\]"):
        qtable(observation=torch.tensor([0, -1, 1]))
    with pytest.raises(ValueError, match="'observation'.*integer"):
        qtable(observation=torch.tensor([0.0, 1.0, 2.0]))
    with pytest.raises(ValueError, match="'observation'.*batch_shape"):
        qtable(observation=torch.tensor([0, 1]))  # 2 runs given, the table has 3
    with pytest.raises(IndexError, match="'obs'"):
        QTable(N_STATES, N_ACTIONS, observation_key="obs")(obs=torch.tensor([N_STATES]))
    with pytest.raises(ValueError, match="n_actions"):
        QTable(N_STATES, 0)


# ---------------------------------------------------------------------------------------------------
# Composition with TorchRL's Q-value machinery
# ---------------------------------------------------------------------------------------------------


def test_qvalue_module_and_qvalue_actor_pick_the_argmax():
    qtable = random_qtable()
    states = random_states(N_RUNS, T)
    expected_action = qtable.values[torch.arange(N_RUNS)[:, None], states].argmax(-1)

    policy = TensorDictSequential(qtable, QValueModule(spec=Categorical(N_ACTIONS)))
    td = policy(TensorDict(observation=states, batch_size=[N_RUNS, T]))
    assert torch.equal(td["action"], expected_action)

    actor = QValueActor(qtable, spec=Categorical(N_ACTIONS))
    td = actor(TensorDict(observation=states, batch_size=[N_RUNS, T]))
    assert torch.equal(td["action"], expected_action)
    assert td["chosen_action_value"].shape == (N_RUNS, T, 1)
    # DQN's loss differentiates chosen_action_value: the gradient lands only at (run, s, argmax a).
    td["chosen_action_value"].sum().backward()
    touched = qtable.table.grad != 0
    assert touched.sum() == len({(r, int(s)) for r in range(N_RUNS) for s in states[r]})
    runs = torch.arange(N_RUNS)[:, None].expand(-1, T)
    assert touched[runs, states, expected_action].all()


# ---------------------------------------------------------------------------------------------------
# ε-greedy probabilities and the actor
# ---------------------------------------------------------------------------------------------------


def test_epsilon_greedy_probabilities_match_the_plain_definition():
    q_values = torch.tensor([[1.0, 1.0, 0.0, 0.0], [0.0, 3.0, 1.0, 3.0], [2.0, 2.0, 2.0, 2.0], [-1.0, 0.0, -5.0, 4.0]])
    for epsilon in (0.0, 0.2, 1.0):
        probabilities = epsilon_greedy_probabilities(q_values, epsilon)
        for row in range(len(q_values)):
            expected = torch.tensor(plain_epsilon_greedy(q_values[row].tolist(), epsilon))
            assert torch.allclose(probabilities[row], expected)
    assert torch.allclose(epsilon_greedy_probabilities(q_values[0], 0.2), torch.tensor([0.45, 0.45, 0.05, 0.05]))


def test_epsilon_lines_up_with_the_leading_run_dims():
    # n_runs == T on purpose: torch's right-aligned broadcasting would silently pair ε with time.
    q_values = torch.randn(3, 3, N_ACTIONS)
    epsilon = torch.tensor([0.0, 0.5, 1.0])
    probabilities = epsilon_greedy_probabilities(q_values, epsilon)
    for run in range(3):
        for t in range(3):
            expected = torch.tensor(plain_epsilon_greedy(q_values[run, t].tolist(), float(epsilon[run])))
            assert torch.allclose(probabilities[run, t], expected)
    with pytest.raises(ValueError, match="epsilon"):
        epsilon_greedy_probabilities(q_values, torch.tensor([0.1, 0.2]))
    with pytest.raises(ValueError, match="epsilon"):
        epsilon_greedy_probabilities(q_values, 1.5)


def test_sampled_action_frequencies_match_the_probabilities_including_ties():
    # Three runs with their own ε and Q rows (two with ties), 40 000 samples of each.
    q_rows = torch.tensor([[1.0, 1.0, 0.0, 0.0], [0.0, 3.0, 1.0, 3.0], [5.0, 0.0, 0.0, 0.0]])
    epsilon = torch.tensor([0.2, 0.5, 0.1])
    n_samples = 40_000
    actor = EpsilonGreedyActor(N_ACTIONS, ConstantSchedule(epsilon, [3]), [3],
                               generator=torch.Generator().manual_seed(0))
    q_values = q_rows[:, None, :].expand(3, n_samples, N_ACTIONS)
    action, _ = actor(action_value=q_values)
    assert action.shape == (3, n_samples) and action.dtype == torch.long
    expected = epsilon_greedy_probabilities(q_rows, epsilon)
    assert torch.allclose(expected[0], torch.tensor([0.45, 0.45, 0.05, 0.05]))
    for run in range(3):
        frequency = torch.bincount(action[run], minlength=N_ACTIONS) / n_samples
        tolerance = 5 * torch.sqrt(expected[run] * (1 - expected[run]) / n_samples)  # 5 standard errors
        assert ((frequency - expected[run]).abs() <= tolerance + 1e-12).all(), (run, frequency, expected[run])


def test_log_prob_and_probs_are_those_of_the_behaviour_policy():
    actor = EpsilonGreedyActor(N_ACTIONS, 0.3, [N_RUNS], probs_key="action_probs",
                               generator=torch.Generator().manual_seed(1))
    assert actor.in_keys == ["action_value"]
    assert actor.out_keys == ["action", "action_log_prob", "action_probs"]
    q_values = torch.randint(0, 3, (N_RUNS, T, N_ACTIONS)).float()  # small integers: many ties
    td = actor(TensorDict(action_value=q_values, batch_size=[N_RUNS, T]))
    expected_probs = epsilon_greedy_probabilities(q_values, 0.3)
    assert torch.allclose(td["action_probs"], expected_probs)
    chosen = expected_probs.gather(-1, td["action"].unsqueeze(-1)).squeeze(-1)
    assert td["action_log_prob"].shape == (N_RUNS, T)
    assert torch.allclose(td["action_log_prob"], chosen.log())
    assert (chosen > 0).all()


def test_deterministic_exploration_is_greedy_with_lowest_index_and_log_prob_zero():
    actor = EpsilonGreedyActor(N_ACTIONS, 1.0, probs_key="action_probs")  # ε = 1: fully random otherwise
    q_values = torch.tensor([[0.0, 2.0, 2.0, 1.0], [3.0, 3.0, 3.0, 3.0], [0.0, 0.0, 0.0, 1.0]]).repeat(50, 1)
    for exploration in (ExplorationType.DETERMINISTIC, ExplorationType.MODE):
        with set_exploration_type(exploration):
            action, log_prob, probs = actor(action_value=q_values)
        assert torch.equal(action, torch.tensor([1, 0, 3]).repeat(50))
        assert torch.equal(log_prob, torch.zeros(150))
        assert torch.equal(probs, torch.nn.functional.one_hot(action, N_ACTIONS).float())
    with set_exploration_type(ExplorationType.RANDOM):
        action, _, _ = actor(action_value=q_values)
    assert not torch.equal(action, torch.tensor([1, 0, 3]).repeat(50))


def test_same_generator_seed_gives_the_same_actions_and_checkpoint_resumes_them():
    q_values = torch.zeros(N_RUNS, 200, N_ACTIONS)  # all tied: every draw is random

    def actor(seed):
        return EpsilonGreedyActor(N_ACTIONS, 0.5, [N_RUNS], generator=torch.Generator().manual_seed(seed))

    first, second, other = actor(0), actor(0), actor(1)
    assert torch.equal(first(action_value=q_values)[0], second(action_value=q_values)[0])
    assert not torch.equal(first(action_value=q_values)[0], other(action_value=q_values)[0])

    checkpoint = first.state_dict()  # holds the generator's state
    expected_next = first(action_value=q_values)[0]
    resumed = actor(123)
    resumed.load_state_dict(checkpoint)
    assert torch.equal(resumed(action_value=q_values)[0], expected_next)


def test_actor_uses_each_runs_epsilon_from_its_schedule():
    schedule = GlieSchedule(batch_shape=[N_RUNS])
    actor = EpsilonGreedyActor(N_ACTIONS, schedule, [N_RUNS], probs_key="action_probs")
    q_values = torch.tensor([1.0, 0.0, 0.0, 0.0]).expand(N_RUNS, T, N_ACTIONS)
    for _ in range(3):
        actor.episode_done(torch.tensor([True, False, False]))
    actor.episode_done(torch.tensor([[False], [True], [False]]))  # TorchRL's ("next", "done") shape
    assert torch.allclose(actor.epsilon, torch.tensor([1 / 4, 1 / 2, 1.0]))
    probs = actor(action_value=q_values)[-1]
    for run, epsilon in enumerate([1 / 4, 1 / 2, 1.0]):
        expected = torch.tensor(plain_epsilon_greedy([1.0, 0.0, 0.0, 0.0], epsilon))
        assert torch.allclose(probs[run], expected.expand(T, -1))


def test_actor_accepts_a_categorical_spec_and_a_shared_schedule():
    actor = EpsilonGreedyActor(Categorical(N_ACTIONS, shape=[N_RUNS]), ConstantSchedule(0.1), [N_RUNS])
    assert actor.n_actions == N_ACTIONS
    assert torch.allclose(actor.epsilon, torch.full((N_RUNS,), 0.1))
    with pytest.raises(TypeError, match="Categorical"):
        EpsilonGreedyActor(OneHot(N_ACTIONS))


def test_actor_errors_name_the_problem():
    with pytest.raises(ValueError, match=r"epsilon must lie in \[0, 1\], got 1.5"):
        EpsilonGreedyActor(N_ACTIONS, 1.5)
    with pytest.raises(ValueError, match="batch_shape"):
        EpsilonGreedyActor(N_ACTIONS, GlieSchedule(batch_shape=[2]), [N_RUNS])
    actor = EpsilonGreedyActor(N_ACTIONS, 0.1, [N_RUNS])
    with pytest.raises(ValueError, match="'action_value'.*n_actions=4"):
        actor(action_value=torch.zeros(N_RUNS, N_ACTIONS + 1))
    with pytest.raises(ValueError, match="'action_value'.*batch_shape"):
        actor(action_value=torch.zeros(N_RUNS + 1, N_ACTIONS))
    with pytest.raises(ValueError, match="'action_value'.*NaN"):
        actor(action_value=torch.full((N_RUNS, N_ACTIONS), float("nan")))


# ---------------------------------------------------------------------------------------------------
# Schedules
# ---------------------------------------------------------------------------------------------------


def test_glie_epsilon_is_one_over_the_current_episode_per_run():
    schedule = GlieSchedule(batch_shape=[N_RUNS])
    assert torch.equal(schedule.value(), torch.ones(N_RUNS))  # episode k = 1: ε = 1
    for k in range(1, 6):
        schedule.episode_done(torch.tensor([True, False, False]))
        schedule.step()  # env steps do not move a GLIE schedule
        assert torch.allclose(schedule.value(), torch.tensor([1 / (k + 1), 1.0, 1.0]))
    scaled = GlieSchedule(scale=0.5, batch_shape=[2])
    scaled.episode_done(torch.tensor([False, True]))
    assert torch.allclose(scaled.value(), torch.tensor([0.5, 0.25]))
    with pytest.raises(ValueError, match="mask"):
        schedule.episode_done(torch.tensor([True, False]))


def test_linear_schedule_values_by_env_steps():
    schedule = LinearSchedule(1.0, 0.1, steps=100, batch_shape=[2])
    assert torch.allclose(schedule.value(), torch.tensor([1.0, 1.0]))
    schedule.step(torch.tensor([25, 50]))  # per-run step counts
    assert torch.allclose(schedule.value(), torch.tensor([0.775, 0.55]))
    schedule.step(100)
    assert torch.allclose(schedule.value(), torch.tensor([0.1, 0.1]))  # stays at end
    rising = LinearSchedule(0.0, 0.5, steps=10)
    rising.step(4)
    assert math.isclose(rising.value().item(), 0.2, rel_tol=1e-6)


def test_exponential_schedule_values_by_env_steps():
    schedule = ExponentialSchedule(1.0, 0.05, decay=0.9, batch_shape=[2])
    schedule.step(torch.tensor([1, 10]))
    assert torch.allclose(schedule.value(), torch.tensor([0.9, 0.9**10]))
    schedule.step(1000)
    assert torch.allclose(schedule.value(), torch.tensor([0.05, 0.05]))  # the floor


def test_constant_schedule_ignores_the_clock_and_takes_per_run_values():
    schedule = ConstantSchedule(torch.tensor([0.0, 0.01, 0.1]), batch_shape=[3])
    schedule.step(1000)
    schedule.episode_done(torch.ones(3, dtype=torch.bool))
    assert torch.allclose(schedule.value(), torch.tensor([0.0, 0.01, 0.1]))


@pytest.mark.parametrize("make", [
    lambda: LinearSchedule(1.0, 0.1, 50, [N_RUNS]),
    lambda: ExponentialSchedule(1.0, 0.01, 0.95, [N_RUNS]),
    lambda: GlieSchedule(1.0, [N_RUNS]),
])
def test_schedule_state_dict_round_trip(make):
    schedule = make()
    schedule.step(torch.tensor([3, 7, 11]))
    schedule.episode_done(torch.tensor([True, False, True]))
    schedule.episode_done(torch.tensor([True, False, False]))
    restored = make()
    assert not torch.allclose(restored.value(), schedule.value())
    restored.load_state_dict(schedule.state_dict())
    assert torch.equal(restored.env_steps, torch.tensor([3, 7, 11]))
    assert torch.equal(restored.episodes, torch.tensor([2, 0, 1]))
    assert torch.equal(restored.value(), schedule.value())
    restored.reset()
    assert torch.equal(restored.value(), make().value())


def test_schedule_errors_name_the_parameter():
    with pytest.raises(ValueError, match=r"epsilon must lie in \[0, 1\], got 1.5"):
        ConstantSchedule(1.5)
    with pytest.raises(ValueError, match="start"):
        LinearSchedule(-0.1, 0.0, 10)
    with pytest.raises(ValueError, match="end"):
        LinearSchedule(1.0, 2.0, 10)
    with pytest.raises(ValueError, match="steps"):
        LinearSchedule(1.0, 0.1, 0)
    with pytest.raises(ValueError, match="decay"):
        ExponentialSchedule(1.0, 0.1, 0.0)
    with pytest.raises(ValueError, match="end must not exceed start"):
        ExponentialSchedule(0.1, 0.5, 0.9)
    with pytest.raises(ValueError, match="scale"):
        GlieSchedule(0.0)
    with pytest.raises(ValueError, match="epsilon"):
        ConstantSchedule(torch.tensor([0.1, 0.2]), batch_shape=[3])
    with pytest.raises(ValueError, match="non-negative"):
        ConstantSchedule(0.1).step(-1)


# ---------------------------------------------------------------------------------------------------
# End to end: a tabular ε-greedy policy in a batched rollout and a TorchRL Collector
# ---------------------------------------------------------------------------------------------------


def tabular_policy(env, n_runs, schedule=0.1, seed=0):
    return TensorDictSequential(
        QTable(env.n_states, env.n_actions, [n_runs]),
        EpsilonGreedyActor(env.n_actions, schedule, [n_runs], generator=torch.Generator().manual_seed(seed)),
    )


def test_rollout_with_qtable_and_epsilon_greedy_policy():
    n_runs = 4
    env = make_env("cliff-walking", batch_size=[n_runs])
    policy = tabular_policy(env, n_runs)
    assert policy.in_keys == ["observation"]
    trajectory = env.rollout(20, policy)
    steps = trajectory.shape[-1]
    assert trajectory.batch_size == (n_runs, steps) and 1 <= steps <= 20
    assert trajectory["action_value"].shape == (n_runs, steps, env.n_actions)
    assert trajectory["action"].dtype == torch.long
    assert ((trajectory["action"] >= 0) & (trajectory["action"] < env.n_actions)).all()
    # A zero table ties all actions: the ε-greedy policy is uniform whatever ε is.
    assert torch.allclose(trajectory["action_log_prob"], torch.full((n_runs, steps), math.log(1 / env.n_actions)))
    # The same seeds give the same trajectory.
    again = make_env("cliff-walking", batch_size=[n_runs]).rollout(20, tabular_policy(env, n_runs))
    assert torch.equal(again["action"], trajectory["action"])


def test_collector_with_tabular_policy_writes_the_behaviour_log_prob():
    from torchrl.collectors import Collector

    n_runs = 2
    env = make_env("cliff-walking", batch_size=[n_runs])
    policy = tabular_policy(env, n_runs, schedule=GlieSchedule(batch_shape=[n_runs]))
    collector = Collector(env, policy, frames_per_batch=20, total_frames=20, auto_register_policy_transforms=False)
    try:
        batch = next(iter(collector))
    finally:
        collector.shutdown()
    assert batch.batch_size == (n_runs, 10)
    assert batch["action_log_prob"].shape == (n_runs, 10)
    assert torch.allclose(batch["action_log_prob"], torch.full((n_runs, 10), math.log(1 / env.n_actions)))


def test_glie_counts_several_episodes_per_call():
    from components.modules import GlieSchedule

    schedule = GlieSchedule(batch_shape=[3])
    schedule.episode_done(torch.tensor([0, 4, 9]))  # an agent playing several games at once
    torch.testing.assert_close(schedule.value(), torch.tensor([1.0, 1 / 5, 1 / 10]))
    with pytest.raises(ValueError, match="non-negative integer counts"):
        schedule.episode_done(torch.tensor([-1, 0, 0]))
    with pytest.raises(ValueError, match="non-negative integer counts"):
        schedule.episode_done(torch.tensor([0.5, 0.0, 0.0]))


def test_number_init_is_exact_in_a_float64_table():
    from components.modules import VTable

    assert VTable(3, init=0.37, dtype=torch.float64).values[0].item() == 0.37
    assert VTable(3, init=0.37).values.dtype == torch.get_default_dtype()


# ----------------------------------------------------------------------------------------------- GLIE per state
def test_state_visit_schedule_counts_visits_per_run_and_state():
    schedule = StateVisitSchedule(N_STATES, n0=2.0, batch_shape=[2])
    schedule.count_visits(torch.tensor([[0, 0, 3], [1, 1, 1]]))
    schedule.count_visits(torch.tensor([[3], [1]]), mask=torch.tensor([[True], [False]]))
    expected_visits = torch.zeros(2, N_STATES, dtype=torch.long)
    expected_visits[0, 0], expected_visits[0, 3], expected_visits[1, 1] = 2, 2, 3
    assert torch.equal(schedule.visits, expected_visits)
    epsilon = schedule.value_at(torch.tensor([[0, 3, 5], [1, 0, 1]]))
    assert torch.allclose(epsilon, torch.tensor([[2 / 4, 2 / 4, 1.0], [2 / 5, 1.0, 2 / 5]]))
    assert torch.allclose(schedule.epsilon_of_states()[1, 1], torch.tensor(2 / 5))
    schedule.episode_done(torch.tensor([True, True]))  # episodes and env steps do not move it
    schedule.step(10)
    assert torch.allclose(schedule.value_at(torch.tensor([[0], [1]])), torch.tensor([[0.5], [0.4]]))


def test_actor_with_a_per_state_schedule_explores_each_state_by_its_own_visits():
    schedule = StateVisitSchedule(N_STATES, n0=1.0, batch_shape=[N_RUNS])
    actor = EpsilonGreedyActor(N_ACTIONS, schedule, [N_RUNS], probs_key="action_probs")
    assert actor.in_keys == ["action_value", "observation"]
    states = torch.tensor([[0, 1], [0, 1], [2, 2]])
    actor.count_visits(torch.tensor([[0, 0, 0], [1, 1, 1], [2, 2, 2]]))  # 3 visits: ε = 1/4
    q_values = torch.tensor([1.0, 0.0, 0.0, 0.0]).expand(N_RUNS, 2, N_ACTIONS)
    probs = actor(TensorDict(action_value=q_values, observation=states, batch_size=[N_RUNS]))["action_probs"]
    for run, row_epsilons in enumerate([[1 / 4, 1.0], [1.0, 1 / 4], [1 / 4, 1 / 4]]):
        for j, epsilon in enumerate(row_epsilons):
            expected = torch.tensor(plain_epsilon_greedy([1.0, 0.0, 0.0, 0.0], epsilon))
            assert torch.allclose(probs[run, j], expected)
    with pytest.raises(TypeError, match="value_at"):
        actor.epsilon
    with pytest.raises(ValueError, match="observation"):
        actor(TensorDict(action_value=q_values, observation=states[:, :1], batch_size=[N_RUNS]))


def test_other_schedules_ignore_visit_counts_and_broadcast_value_at():
    schedule = GlieSchedule(batch_shape=[2])
    schedule.count_visits(torch.tensor([[0], [1]]))
    schedule.episode_done(torch.tensor([True, False]))
    assert torch.allclose(schedule.value_at(torch.zeros(2, 3, dtype=torch.long)),
                          torch.tensor([[0.5] * 3, [1.0] * 3]))


def test_state_visit_schedule_state_dict_round_trip_and_errors():
    schedule = StateVisitSchedule(N_STATES, batch_shape=[2])
    schedule.count_visits(torch.tensor([[0, 6], [2, 2]]))
    restored = StateVisitSchedule(N_STATES, batch_shape=[2])
    restored.load_state_dict(schedule.state_dict())
    assert torch.equal(restored.visits, schedule.visits)
    restored.reset()
    assert restored.visits.sum() == 0
    with pytest.raises(ValueError, match="n0"):
        StateVisitSchedule(N_STATES, n0=0.0)
    with pytest.raises(ValueError, match="n_states"):
        StateVisitSchedule(0)
    with pytest.raises(IndexError, match=r"\[0, 6\]"):
        schedule.count_visits(torch.tensor([[7], [0]]))
    with pytest.raises(ValueError, match="integer"):
        schedule.value_at(torch.zeros(2, 1))
    with pytest.raises(ValueError, match="mask"):
        schedule.count_visits(torch.tensor([[0], [0]]), mask=torch.tensor([True, True]))


@pytest.mark.parametrize("make", [lambda **kw: QTable(N_STATES, N_ACTIONS, **kw), lambda **kw: VTable(N_STATES, **kw)],
                         ids=["QTable", "VTable"])
@pytest.mark.parametrize("batch_shape, extra", [((), ()), ((), (T,)), ((N_RUNS,), ()), ((N_RUNS,), (T,)), ((2, 3), (T,))])
def test_sparse_grad_gives_the_dense_gradient_and_update_with_only_the_rows_read(make, batch_shape, extra):
    probe = make(batch_shape=batch_shape)
    init = torch.randn(probe.table.shape, generator=torch.Generator().manual_seed(5))
    dense, sparse = make(batch_shape=batch_shape, init=init), make(batch_shape=batch_shape, init=init, sparse_grad=True)
    states = random_states(*batch_shape, *extra, seed=6)  # a trajectory reads some states twice
    outputs = []
    for table in (dense, sparse):
        values = table(TensorDict(observation=states, batch_size=batch_shape)).get(table.out_key)
        weights = torch.arange(values.numel(), dtype=values.dtype).reshape(values.shape)
        (values.pow(2) * weights).sum().backward()
        outputs.append(values)
    torch.testing.assert_close(outputs[1], outputs[0])
    assert sparse.table.grad.is_sparse and not dense.table.grad.is_sparse
    assert sparse.table.grad._nnz() == states.numel()  # one entry per read, not one per table entry
    torch.testing.assert_close(sparse.table.grad.to_dense(), dense.table.grad)
    for table in (dense, sparse):
        torch.optim.SGD(table.parameters(), lr=0.3).step()
    torch.testing.assert_close(sparse.table.detach(), dense.table.detach())


def test_sparse_grad_must_be_a_bool():
    with pytest.raises(TypeError, match="sparse_grad must be True or False"):
        QTable(N_STATES, N_ACTIONS, sparse_grad="yes")
