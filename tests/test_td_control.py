"""TD control with ActionValueLoss: the lecture's tabular updates, the n-step window, the online loop."""

import pytest
import torch
from tensordict import TensorDict

from components.data.window import NStepWindow
from components.envs import FiniteMDP, make_env
from components.modules import EpsilonGreedyActor, QTable, TargetPolicy
from components.objectives import ActionValueLoss
from components.loops.online import run_online_control

S, A = 4, 3


def transitions(n_runs=2, T=1, seed=0, terminated_at=None):
    g = torch.Generator().manual_seed(seed)
    td = TensorDict({
        "observation": torch.randint(S, (n_runs, T), generator=g),
        "action": torch.randint(A, (n_runs, T), generator=g),
        "next": TensorDict({
            "observation": torch.randint(S, (n_runs, T), generator=g),
            "action": torch.randint(A, (n_runs, T), generator=g),
            "reward": torch.randn(n_runs, T, 1, generator=g),
            "done": torch.zeros(n_runs, T, 1, dtype=torch.bool),
            "terminated": torch.zeros(n_runs, T, 1, dtype=torch.bool),
        }, batch_size=[n_runs, T]),
    }, batch_size=[n_runs, T])
    if terminated_at is not None:
        run, t = terminated_at
        td["next", "done"][run, t] = True
        td["next", "terminated"][run, t] = True
    return td


def random_table(n_runs=2, seed=1):
    g = torch.Generator().manual_seed(seed)
    return QTable(S, A, batch_shape=[n_runs], init=torch.randn(n_runs, S, A, generator=g))


def sgd_step(q_table, loss_module, td, alpha):
    optimizer = torch.optim.SGD(q_table.parameters(), lr=alpha)
    optimizer.zero_grad()
    loss_module(td)["loss_td"].backward()
    optimizer.step()


@pytest.mark.parametrize("bootstrap", ["sarsa", "expected_sarsa", "q_learning"])
@pytest.mark.parametrize("terminal", [False, True])
def test_one_sgd_step_is_the_lecture_update(bootstrap, terminal):
    q_table = random_table()
    before = q_table.values.clone()
    td = transitions(terminated_at=(1, 0) if terminal else None)
    probs = torch.softmax(torch.randn(2, 1, A), -1)
    td["next", "action_probs"] = probs
    gamma, alpha = 0.9, 0.3
    sgd_step(q_table, ActionValueLoss(q_table, bootstrap=bootstrap, gamma=gamma), td, alpha)

    expected = before.clone()
    for run in range(2):
        s, a = td["observation"][run, 0].item(), td["action"][run, 0].item()
        s2, a2 = td["next", "observation"][run, 0].item(), td["next", "action"][run, 0].item()
        r = td["next", "reward"][run, 0, 0].item()
        if td["next", "terminated"][run, 0, 0]:
            value = 0.0
        elif bootstrap == "sarsa":
            value = before[run, s2, a2].item()
        elif bootstrap == "q_learning":
            value = before[run, s2].max().item()
        else:
            value = (probs[run, 0] * before[run, s2]).sum().item()
        expected[run, s, a] += alpha * (r + gamma * value - before[run, s, a])
    torch.testing.assert_close(q_table.values, expected)


def test_expected_sarsa_with_greedy_target_is_q_learning():
    td = transitions(T=5, seed=3)
    q_table = random_table(seed=4)
    greedy = ActionValueLoss(q_table, bootstrap="expected_sarsa", gamma=0.8, target_policy=TargetPolicy("greedy"))(td.clone())
    q_learning = ActionValueLoss(q_table, bootstrap="q_learning", gamma=0.8)(td.clone())
    torch.testing.assert_close(greedy["loss_td"], q_learning["loss_td"])


def test_update_mask_and_runs_are_independent():
    q_table = random_table()
    before = q_table.values.clone()
    td = transitions()
    td["update_mask"] = torch.tensor([[True], [False]])
    sgd_step(q_table, ActionValueLoss(q_table, bootstrap="q_learning", gamma=1.0), td, 0.5)
    assert torch.equal(q_table.values[1], before[1])  # masked run untouched
    changed = (q_table.values[0] != before[0]).nonzero().tolist()
    assert changed == [[td["observation"][0, 0].item(), td["action"][0, 0].item()]]  # only (s, a) of run 0


def test_n_step_target_is_the_books_n_step_return():
    q_table = random_table()
    td = transitions(T=3, seed=5)
    td["update_mask"] = torch.tensor([[True, False, False], [True, False, False]])
    out = ActionValueLoss(q_table, bootstrap="sarsa", gamma=0.9, n_steps=3)(td)
    q = q_table.values
    for run in range(2):
        r = td["next", "reward"][run, :, 0]
        s3, a3 = td["next", "observation"][run, 2].item(), td["next", "action"][run, 2].item()
        g = r[0] + 0.9 * r[1] + 0.81 * r[2] + 0.729 * q[run, s3, a3]
        s0, a0 = td["observation"][run, 0].item(), td["action"][run, 0].item()
        assert out["td_error"][run, 0].item() == pytest.approx((g - q[run, s0, a0]).item(), abs=1e-5)
        assert out["td_error"][run, 1:].abs().sum() == 0  # not due: not updated


def test_errors_name_the_parameter():
    q_table = random_table()
    with pytest.raises(ValueError, match="bootstrap"):
        ActionValueLoss(q_table, bootstrap="watkins")
    with pytest.raises(ValueError, match="n_steps"):
        ActionValueLoss(q_table, n_steps=0)
    with pytest.raises(ValueError, match="gamma"):
        ActionValueLoss(q_table, gamma=2.0)
    td = transitions()
    del td["next", "action"]
    with pytest.raises(KeyError, match="next action"):
        ActionValueLoss(q_table, bootstrap="sarsa")(td)
    with pytest.raises(KeyError, match="target-policy"):
        ActionValueLoss(q_table, bootstrap="expected_sarsa")(transitions())


# --------------------------------------------------------------------------- the n-step window
def step(n_runs, done):
    return TensorDict({"observation": torch.zeros(n_runs, dtype=torch.long),
                       "next": TensorDict({"done": torch.tensor(done).reshape(n_runs, 1)}, batch_size=[n_runs])},
                      batch_size=[n_runs])


def test_window_is_due_when_full_or_at_episode_end():
    window = NStepWindow(3, n_runs=2)
    due = []
    for done in ([False, False], [False, True], [False, False], [False, False], [True, False]):
        window.push(step(2, done))
        d = window.due()
        due.append(d.tolist())
        window.discard(d)
    # Run 0: the window fills at step 3 -> oldest due; at step 4 the next oldest; at step 5 the
    # episode ends -> the three remaining entries are due.
    assert [row[0] for row in due] == [[False] * 3, [False] * 3, [True, False, False], [True, False, False],
                                       [True, True, True]]
    # Run 1: its episode ends at step 2 -> both entries due at once; its next episode fills the
    # window again at step 5.
    assert [row[1] for row in due] == [[False] * 3, [False, True, True], [False] * 3, [False] * 3,
                                       [True, False, False]]


# --------------------------------------------------------------------------- the online loop
def corridor():
    """0 -> 1 -> 2 -> 3 (terminal) with action 1; action 0 stays. Reward -1 per step."""
    P = torch.zeros(4, 2, 4)
    for s in range(3):
        P[s, 0, s] = 1.0
        P[s, 1, s + 1] = 1.0
    terminal = torch.tensor([False, False, False, True])
    return P, -torch.ones(4, 2), terminal, torch.tensor([1.0, 0, 0, 0])


def plain_td_control(init, alpha, gamma, episodes, target):
    """The lecture's SARSA and Q-learning boxes, greedy (ε = 0, no ties), in plain Python."""
    q = [row[:] for row in init]

    def greedy(s):
        return max(range(2), key=lambda b: q[s][b])

    for _ in range(episodes):
        s = 0
        a = greedy(s)
        while s != 3:
            s2 = s + 1 if a == 1 else s
            if target == "sarsa":  # choose A' from S', then update towards Q(S', A')
                a2 = greedy(s2) if s2 != 3 else 0
                bootstrap = 0.0 if s2 == 3 else q[s2][a2]
                q[s][a] += alpha * (-1.0 + gamma * bootstrap - q[s][a])
            else:  # update towards max Q(S', ·), then choose the next action from the updated Q
                bootstrap = 0.0 if s2 == 3 else max(q[s2])
                q[s][a] += alpha * (-1.0 + gamma * bootstrap - q[s][a])
                a2 = greedy(s2) if s2 != 3 else 0
            s, a = s2, a2
    return q


@pytest.mark.parametrize("sparse_grad", [False, True])
@pytest.mark.parametrize("target", ["sarsa", "q_learning"])
def test_online_loop_matches_the_plain_python_algorithm(target, sparse_grad):
    init = [[0.3, 0.0], [0.2, 0.1], [0.05, 0.0], [0.0, 0.0]]  # greedy first stays put: some learning needed
    env = FiniteMDP.from_tensors(*corridor(), batch_size=[3])
    q_table = QTable(4, 2, batch_shape=[3], init=torch.tensor(init).expand(3, 4, 2), sparse_grad=sparse_grad)
    actor = EpsilonGreedyActor(2, 0.0, batch_shape=[3])
    loss = ActionValueLoss(q_table, bootstrap=target, gamma=0.9)
    optimizer = torch.optim.SGD(q_table.parameters(), lr=0.5)
    stats = run_online_control(env, q_table, actor, loss, optimizer, episodes=6)
    expected = torch.tensor(plain_td_control(init, 0.5, 0.9, 6, target))
    for run in range(3):
        torch.testing.assert_close(q_table.values[run], expected)
    assert stats.finished.tolist() == [6, 6, 6]
    assert (stats.returns == -stats.lengths.double()).all()


@pytest.mark.parametrize("target, n_steps", [("sarsa", 1), ("q_learning", 1), ("expected_sarsa", 1), ("sarsa", 3)])
def test_a_sparse_gradient_table_learns_exactly_what_a_dense_one_does(target, n_steps):
    """Same seeds, ε-greedy on cliff walking: every action and every update agree (n = 3 reads a window)."""
    tables = []
    for sparse_grad in (False, True):
        env = make_env("cliff-walking", batch_size=[6], seed=1)
        q_table = QTable(env.n_states, env.n_actions, batch_shape=[6], sparse_grad=sparse_grad)
        actor = EpsilonGreedyActor(env.n_actions, 0.2, batch_shape=[6], generator=torch.Generator().manual_seed(2))
        softmax = TargetPolicy("softmax", temperature=1.0) if target == "expected_sarsa" else None
        loss = ActionValueLoss(q_table, bootstrap=target, gamma=0.95, n_steps=n_steps, target_policy=softmax)
        stats = run_online_control(env, q_table, actor, loss, torch.optim.SGD(q_table.parameters(), lr=0.4),
                                   episodes=4, n_steps=n_steps)
        tables.append((q_table.values, stats.lengths))
    assert (tables[0][0] != 0).any()
    torch.testing.assert_close(tables[1][0], tables[0][0])
    assert torch.equal(tables[1][1], tables[0][1])


def test_online_loop_counts_episodes_per_run_and_stops_learning_after_budget():
    env = make_env("cliff-walking", batch_size=[4], seed=0)
    q_table = QTable(env.n_states, env.n_actions, batch_shape=[4])
    actor = EpsilonGreedyActor(env.n_actions, 0.1, batch_shape=[4], generator=torch.Generator().manual_seed(0))
    loss = ActionValueLoss(q_table, bootstrap="sarsa", gamma=1.0)
    stats = run_online_control(env, q_table, actor, loss, torch.optim.SGD(q_table.parameters(), lr=0.5), episodes=5)
    assert (stats.finished >= 5).all() and stats.returns.shape == (4, 5)
    assert not torch.isnan(stats.returns).any()
    assert (stats.returns <= -13).all()  # no episode can beat the shortest path


# --------------------------------------------------------------------------- reproductions (slow)
def per_run_statistics(values: torch.Tensor):
    values = values.double()
    return values.mean().item(), values.std().item(), values.std().item() / len(values) ** 0.5


@pytest.mark.slow
def test_sarsa_windy_gridworld_episodes_in_8000_steps_match_figure_6_3():
    """Sutton & Barto Figure 6.3 (ε = 0.1, α = 0.5, Q = 0): about 170 episodes after 8000 time steps.

    The book's curve is one run; measured here, the per-run spread of that count is σ ≈ 10 episodes
    (100 runs: mean 160.9, σ 9.8, min 130, max 183). A single run lies within 2σ of the mean 95% of the
    time, so the book's 170 must lie within 2σ of our mean over runs.
    """
    from components.loops.tabular_control import build_tabular_control

    agent = build_tabular_control("windy-gridworld", runs=40, seed=3, bootstrap="sarsa", alpha=0.5, epsilon=0.1)
    stats = run_online_control(*agent, episodes=200)
    episodes_by_8000 = (stats.lengths.cumsum(1) <= 8000).sum(1)
    mean, sigma, se = per_run_statistics(episodes_by_8000)
    assert abs(mean - 170) <= 2 * sigma, (mean, sigma)
    assert 5 <= sigma <= 20  # the spread the tolerance rests on


@pytest.mark.slow
def test_cliff_walking_sarsa_vs_q_learning_vs_expected_sarsa():
    """Sutton & Barto Example 6.6 / Figure 6.4 (ε = 0.1, α = 0.5): online return per episode settles
    near -25 for SARSA and near -50 for Q-learning; van Seijen et al. (2009) and the book's Figure 6.3
    (2nd ed.) put Expected SARSA above both.

    Measured here over the last 100 of 300 episodes, per-run spread σ ≈ 3.5 (SARSA) and ≈ 7 (Q-learning)
    (20 runs × 500 episodes: SARSA -26.0 ± 0.8 s.e., Expected SARSA -21.1 ± 0.5, Q-learning -48.1 ± 1.5).
    The book's curves are single smoothed runs, so each must lie within 2σ of our mean; Expected SARSA
    must beat both by more than 2 standard errors of the difference.
    """
    from components.loops.tabular_control import build_tabular_control

    results = {}
    for bootstrap in ("sarsa", "q_learning", "expected_sarsa"):
        agent = build_tabular_control("cliff-walking", runs=12, seed=11, bootstrap=bootstrap, alpha=0.5, epsilon=0.1)
        stats = run_online_control(*agent, episodes=300)
        results[bootstrap] = per_run_statistics(stats.returns[:, -100:].mean(1))
    (sarsa, sarsa_sigma, sarsa_se), (q, q_sigma, q_se), (expected, _, expected_se) = (
        results["sarsa"], results["q_learning"], results["expected_sarsa"])
    assert abs(sarsa - (-25)) <= 2 * sarsa_sigma, results
    assert abs(q - (-50)) <= 2 * q_sigma, results
    assert expected - sarsa > 2 * (sarsa_se ** 2 + expected_se ** 2) ** 0.5, results
    assert expected - q > 2 * (q_se ** 2 + expected_se ** 2) ** 0.5, results
    assert sarsa - q > 2 * (sarsa_se ** 2 + q_se ** 2) ** 0.5, results
