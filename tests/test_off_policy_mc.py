"""Off-policy Monte-Carlo by importance sampling: the functional layer, the incremental loss, the recipe.

* Functional (``components.functional.importance_sampling``) against plain Python loops on random
  trajectories of concatenated episodes, and the identities that hold exactly: π = μ gives ratios 1 and
  the on-policy returns / averages; per-decision = per-episode IS where only the last reward is non-zero;
  per-decision and per-episode IS have the same expectation (checked exactly by enumerating a small tree
  of episodes, not by sampling).
* The loss (``OffPolicyMCLoss``): one SGD step with lr 1 is the book's update, by hand; batches of several
  episodes (per row, per run, with revisits) equal the book's sequential loop (prediction, and control
  within a row); parallel rows in control follow the documented semantics; π = μ equals the on-policy
  MC losses; the μ = 0 coverage error.
* Statistics on blackjack, Example 5.4 (ordinary IS unbiased, weighted IS better early, both errors
  falling), and a smoke run of the recipe.
"""

from __future__ import annotations

import csv
import json
import math

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictSequential

from components.data.episodes import collect_episodes
from components.envs import FiniteMDP, blackjack_state, make_env, stick_from_policy
from components.functional import discounted_returns
from components.functional.importance import log_importance_ratios
from components.functional.importance_sampling import (
    cumulative_ratios,
    importance_weighted_returns,
    log_cumulative_ratios,
    ordinary_importance_sampling,
    per_decision_returns,
    weighted_importance_sampling,
)
from components.modules import EpsilonGreedyActor, QTable, VTable
from components.objectives.mc_control import MCControlLoss
from components.objectives.off_policy_mc import OffPolicyMCLoss
from components.objectives.prediction import MCPredictionLoss
from components.planning import policy_evaluation
from components.loops.threads import single_thread
from recipes import run_recipe

NEG_INF = float("-inf")


# ----------------------------------------------------------------------------------------------- helpers
def close(actual, expected):
    torch.testing.assert_close(actual, torch.tensor(expected, dtype=actual.dtype))


def random_trajectory(shape, seed, zero_ratio=0.1):
    """Random rewards, log-ratios (some −inf), done flags [*shape]."""
    g = torch.Generator().manual_seed(seed)
    rewards = torch.randn(shape, generator=g, dtype=torch.float64)
    log_ratios = torch.randn(shape, generator=g, dtype=torch.float64) * 0.7
    log_ratios[torch.rand(shape, generator=g) < zero_ratio] = NEG_INF
    done = torch.rand(shape, generator=g) < 0.3
    return rewards, log_ratios, done


def episodes_of_row(done_row):
    """[(start, stop)] of the episodes of one row (the trajectory's end ends the last one)."""
    spans, start = [], 0
    for t, d in enumerate(done_row):
        if d or t == len(done_row) - 1:
            spans.append((start, t))
            start = t + 1
    return spans


def loop_cumulative(log_ratios, done, exclusive):
    out = torch.empty_like(log_ratios)
    for row in range(log_ratios.shape[0]):
        for start, stop in episodes_of_row(done[row].tolist()):
            for t in range(start, stop + 1):
                first = t + 1 if exclusive else t
                out[row, t] = sum((log_ratios[row, k].item() for k in range(first, stop + 1)), 0.0)
    return out


def loop_returns(rewards, log_ratios, done, gamma):
    """(ρ_{t:e} G_t, G̃_t) by the definitions: sums over the rest of the episode."""
    weighted, per_decision = torch.empty_like(rewards), torch.empty_like(rewards)
    for row in range(rewards.shape[0]):
        for start, stop in episodes_of_row(done[row].tolist()):
            for t in range(start, stop + 1):
                ratio = math.prod(math.exp(log_ratios[row, k].item()) for k in range(t, stop + 1))
                G = sum(gamma ** (k - t) * rewards[row, k].item() for k in range(t, stop + 1))
                weighted[row, t] = ratio * G
                per_decision[row, t] = sum(
                    gamma ** (k - t) * math.prod(math.exp(log_ratios[row, j].item()) for j in range(t, k + 1))
                    * rewards[row, k].item() for k in range(t, stop + 1))
    return weighted, per_decision


def episodes_td(states, actions, log_mu, rewards, done, terminated=None, mask=None):
    """A tensordict [*B, T] of episodes as the kit stores them (TorchRL's [*B, T, 1] rewards and flags)."""
    done = torch.as_tensor(done, dtype=torch.bool)
    terminated = done if terminated is None else torch.as_tensor(terminated, dtype=torch.bool)
    data = {"observation": torch.as_tensor(states), "action": torch.as_tensor(actions),
            "action_log_prob": torch.as_tensor(log_mu, dtype=torch.float64),
            "next": {"reward": torch.as_tensor(rewards, dtype=torch.float64).unsqueeze(-1),
                     "done": done.unsqueeze(-1), "terminated": terminated.unsqueeze(-1),
                     "truncated": (done & ~terminated).unsqueeze(-1)}}
    if mask is not None:
        data["mask"] = torch.as_tensor(mask, dtype=torch.bool)
    return TensorDict(data, batch_size=done.shape)


def sgd_step(loss_module, table, td):
    optimizer = torch.optim.SGD(table.parameters(), lr=1.0)
    optimizer.zero_grad()
    out = loss_module(td)
    out["loss_mc"].backward()
    optimizer.step()
    return out


def random_episodes(R, M, T, S, A, seed, p_done=0.25):
    """Random episode data [R, M, T] over few states (revisits), with masks, truncations and an unfinished tail."""
    g = torch.Generator().manual_seed(seed)
    states = torch.randint(S, (R, M, T), generator=g)
    actions = torch.randint(A, (R, M, T), generator=g)
    log_mu = torch.log(torch.rand(R, M, T, generator=g, dtype=torch.float64) * 0.8 + 0.1)
    rewards = torch.randn(R, M, T, generator=g, dtype=torch.float64)
    done = torch.rand(R, M, T, generator=g) < p_done
    terminated = done & (torch.rand(R, M, T, generator=g) < 0.8)  # the rest are truncations
    length = torch.randint(T // 2, T + 1, (R, M), generator=g)
    mask = torch.arange(T) < length.unsqueeze(-1)
    done, terminated = done & mask, terminated & mask
    return states, actions, log_mu, rewards, done, terminated, mask


def book_loop(episodes, Q, C, gamma, weighting, target=None, state_values=False):
    """The book's boxes (S&B §5.6 off-policy MC prediction, §5.7 off-policy MC control), one episode after
    another, in plain Python. ``episodes``: lists of (s, a, r, log μ). ``Q``, ``C``: nested lists (copied).
    ``target``: π(a|s) as nested lists for prediction, None for control (greedy, lowest index on ties).
    Returns (Q, C, updates) with updates = [(key, ω, y)] in the order made."""
    Q, C = json.loads(json.dumps(Q)), json.loads(json.dumps(C))
    updates = []

    def get(table, key):
        return table[key] if state_values else table[key[0]][key[1]]

    def put(table, key, value):
        if state_values:
            table[key] = value
        else:
            table[key[0]][key[1]] = value

    for episode in episodes:
        G, W, stopped = 0.0, 1.0, False
        for s, a, r, log_mu in reversed(episode):
            G = gamma * G + r
            mu = math.exp(log_mu)
            key = s if state_values else (s, a)
            if state_values:
                W *= target[s][a] / mu  # V(S_t): ρ_t enters before the update
            if weighting == "weighted":
                if stopped or W == 0:
                    break
                omega, y = W, G
            else:
                omega, y = 1.0, (0.0 if stopped else W) * G
            put(C, key, get(C, key) + omega)
            put(Q, key, get(Q, key) + omega / get(C, key) * (y - get(Q, key)))
            updates.append((key, omega, y))
            if target is None:  # control: stop once A_t is not greedy for the updated Q
                greedy = max(range(len(Q[s])), key=lambda b: Q[s][b])
                if a != greedy:
                    stopped = True
                W /= mu
            elif not state_values:
                W *= target[s][a] / mu  # Q(S_t, A_t): ρ_t after the update
    return Q, C, updates


def complete_episodes(states, actions, log_mu, rewards, done, terminated, mask, count_truncated=False):
    """The episodes of one row the loss learns from: ended inside the row by termination (or truncation)."""
    episodes, current = [], []
    for t in range(len(states)):
        if not mask[t]:
            current = []
            continue
        current.append((int(states[t]), int(actions[t]), float(rewards[t]), float(log_mu[t])))
        if done[t] or terminated[t]:
            if terminated[t] or count_truncated:
                episodes.append(current)
            current = []
    return episodes


# ----------------------------------------------------------------------------------------------- functional
@pytest.mark.parametrize("exclusive", [False, True])
def test_log_cumulative_ratios_match_a_python_loop(exclusive):
    _, log_ratios, done = random_trajectory((4, 15), seed=1)
    out = log_cumulative_ratios(log_ratios, done, exclusive=exclusive)
    expected = loop_cumulative(log_ratios, done, exclusive)
    assert torch.equal(out.isinf(), expected.isinf())
    finite = expected.isfinite()
    torch.testing.assert_close(out[finite], expected[finite])
    torch.testing.assert_close(cumulative_ratios(log_ratios, done, exclusive=exclusive), expected.exp())
    # Any batch shape: [2, 2, T] is the same as its rows.
    torch.testing.assert_close(log_cumulative_ratios(log_ratios.reshape(2, 2, 15), done.reshape(2, 2, 15),
                                                     exclusive=exclusive).reshape(4, 15), out)


def test_nothing_crosses_an_episode_end():
    log_ratios = torch.tensor([[math.log(2.0), NEG_INF, math.log(3.0), math.log(5.0)]], dtype=torch.float64)
    done = torch.tensor([[False, True, False, True]])
    close(cumulative_ratios(log_ratios, done), [[0.0, 0.0, 15.0, 5.0]])
    close(cumulative_ratios(log_ratios, done, exclusive=True), [[0.0, 1.0, 5.0, 1.0]])


def test_importance_weighted_and_per_decision_returns_match_python_loops():
    rewards, log_ratios, done = random_trajectory((3, 12), seed=2)
    weighted, per_decision = loop_returns(rewards, log_ratios, done, 0.9)
    torch.testing.assert_close(importance_weighted_returns(rewards, log_ratios, done, 0.9), weighted)
    torch.testing.assert_close(per_decision_returns(rewards, log_ratios, done, 0.9), per_decision)


def test_estimators_match_python_loops_with_masks_and_running():
    g = torch.Generator().manual_seed(3)
    returns = torch.randn(5, 20, generator=g, dtype=torch.float64)
    log_ratios = torch.randn(5, 20, generator=g, dtype=torch.float64)
    log_ratios[torch.rand(5, 20, generator=g) < 0.2] = NEG_INF
    mask = torch.rand(5, 20, generator=g) < 0.8
    ordinary, weighted = torch.zeros(5, 20, dtype=torch.float64), torch.zeros(5, 20, dtype=torch.float64)
    for row in range(5):
        num = den = n = 0.0
        for k in range(20):
            if mask[row, k]:
                rho = math.exp(log_ratios[row, k].item())
                num, den, n = num + rho * returns[row, k].item(), den + rho, n + 1
            ordinary[row, k] = num / n if n else 0.0
            weighted[row, k] = num / den if den else 0.0
    torch.testing.assert_close(ordinary_importance_sampling(returns, log_ratios, mask=mask, running=True), ordinary)
    torch.testing.assert_close(weighted_importance_sampling(returns, log_ratios, mask=mask, running=True), weighted)
    torch.testing.assert_close(ordinary_importance_sampling(returns, log_ratios, mask=mask), ordinary[:, -1])
    torch.testing.assert_close(weighted_importance_sampling(returns, log_ratios, mask=mask), weighted[:, -1])
    # Samples along another dim.
    torch.testing.assert_close(weighted_importance_sampling(returns.T, log_ratios.T, dim=0, mask=mask.T), weighted[:, -1])


def test_estimators_in_log_space_and_empty_cases():
    returns = torch.tensor([1.0, -2.0, 3.0], dtype=torch.float64)
    huge = torch.tensor([800.0, 801.0, NEG_INF], dtype=torch.float64)  # ratios e^800: beyond float64 one by one
    e = math.e
    assert weighted_importance_sampling(returns, huge).item() == pytest.approx((1 - 2 * e) / (1 + e))
    assert ordinary_importance_sampling(returns, huge - 800).item() == pytest.approx((1 - 2 * e) / 3)
    none = torch.full((3,), NEG_INF, dtype=torch.float64)
    assert weighted_importance_sampling(returns, none).item() == 0.0  # the book: 0 if the denominator is 0
    assert ordinary_importance_sampling(returns, none).item() == 0.0
    assert ordinary_importance_sampling(returns, huge, mask=torch.zeros(3, dtype=torch.bool)).item() == 0.0
    with pytest.raises(ValueError, match="NaN or \\+inf"):
        weighted_importance_sampling(returns, torch.tensor([0.0, float("nan"), 0.0]))
    with pytest.raises(ValueError, match="NaN or \\+inf"):
        log_cumulative_ratios(torch.tensor([[0.0, float("inf")]]), torch.tensor([[False, True]]))


def test_pi_equal_to_mu_gives_ratios_one_and_the_on_policy_quantities():
    rewards, _, done = random_trajectory((3, 14), seed=4)
    log_mu = torch.log(torch.rand(3, 14, dtype=torch.float64) * 0.9 + 0.05)
    log_ratios = log_importance_ratios(log_mu, log_mu)  # π = μ
    assert torch.equal(cumulative_ratios(log_ratios, done), torch.ones(3, 14, dtype=torch.float64))
    on_policy = discounted_returns(rewards, done, 0.95)
    torch.testing.assert_close(importance_weighted_returns(rewards, log_ratios, done, 0.95), on_policy)
    torch.testing.assert_close(per_decision_returns(rewards, log_ratios, done, 0.95), on_policy)
    mean = on_policy.mean(-1)
    torch.testing.assert_close(ordinary_importance_sampling(on_policy, log_ratios), mean)
    torch.testing.assert_close(weighted_importance_sampling(on_policy, log_ratios), mean)


def test_per_decision_equals_per_episode_where_only_the_last_reward_is_nonzero():
    rewards, log_ratios, done = random_trajectory((3, 16), seed=5)
    done[:, -1] = True
    rewards = torch.where(done, rewards, 0.0)  # blackjack: only the outcome pays
    torch.testing.assert_close(per_decision_returns(rewards, log_ratios, done, 0.8),
                               importance_weighted_returns(rewards, log_ratios, done, 0.8))


def test_per_decision_and_per_episode_have_the_same_expectation_exactly():
    # All 2^4 action sequences of a 4-step episode with a reward for every (step, action), with their
    # probabilities under μ: E_μ[G̃_0] = E_μ[ρ_{0:3} G_0] = E_π[G_0] exactly (S&B eq. 5.14-5.15), while
    # the two differ sequence by sequence.
    T, gamma = 4, 0.9
    g = torch.Generator().manual_seed(6)
    reward_table = torch.randn(T, 2, generator=g, dtype=torch.float64)
    mu = torch.rand(T, generator=g, dtype=torch.float64) * 0.6 + 0.2  # μ(action 1) at step t
    pi = torch.rand(T, generator=g, dtype=torch.float64)
    sequences = torch.tensor([[(k >> t) & 1 for t in range(T)] for k in range(2 ** T)])
    probability = lambda p: torch.where(sequences == 1, p, 1 - p)  # noqa: E731
    rewards = reward_table[torch.arange(T), sequences]
    log_ratios = probability(pi).log() - probability(mu).log()
    done = torch.zeros_like(sequences, dtype=torch.bool)
    done[:, -1] = True
    weight_mu = probability(mu).prod(-1)
    per_decision = (weight_mu * per_decision_returns(rewards, log_ratios, done, gamma)[:, 0]).sum()
    per_episode = (weight_mu * importance_weighted_returns(rewards, log_ratios, done, gamma)[:, 0]).sum()
    on_policy = (probability(pi).prod(-1) * discounted_returns(rewards, done, gamma)[:, 0]).sum()
    torch.testing.assert_close(per_decision, on_policy)
    torch.testing.assert_close(per_episode, on_policy)
    assert not torch.allclose(per_decision_returns(rewards, log_ratios, done, gamma),
                              importance_weighted_returns(rewards, log_ratios, done, gamma))


# ----------------------------------------------------------------------------------------------- the loss, by hand
def test_one_sgd_step_is_the_books_weighted_update_by_hand():
    # S&B §5.6 box, γ = 0.9, μ = 1/2 everywhere, π deterministic and taking every action below: ρ = 2.
    # Episode 1: (s0, a0, 0), (s1, a1, 0), (s2, a0, 1). Backwards: G = 1, 0.9, 0.81 with W = 1, 2, 4, so
    # C = 1, 2, 4 and each first update sets Q = G (weight W/C = 1).
    target = torch.tensor([[1.0, 0.0], [0.0, 1.0], [1.0, 0.0]])
    q = QTable(3, 2, [1], init=0.5, dtype=torch.float64)
    loss = OffPolicyMCLoss(q, gamma=0.9, target_policy=target)
    half = math.log(0.5)
    first = episodes_td([[0, 1, 2]], [[0, 1, 0]], [[half] * 3], [[0.0, 0.0, 1.0]], [[False, False, True]])
    sgd_step(loss, q, first)
    close(q.values[0], [[0.81, 0.5], [0.5, 0.9], [1.0, 0.5]])
    assert loss.cumulative_weights[0].tolist() == [[4.0, 0.0], [0.0, 2.0], [1.0, 0.0]]
    assert first["importance_weight"][0].tolist() == [4.0, 2.0, 1.0]
    assert first["mc_weight"][0].tolist() == [1.0, 1.0, 1.0]
    # Episode 2: (s1, a1, −1). C(s1, a1) = 2 + 1, Q = 0.9 + (1/3)(−1 − 0.9) = (2 · 0.9 − 1) / 3.
    second = episodes_td([[1]], [[1]], [[half]], [[-1.0]], [[True]])
    out = sgd_step(loss, q, second)
    assert q.values[0, 1, 1].item() == pytest.approx(0.8 / 3)
    assert second["mc_weight"][0].tolist() == pytest.approx([1 / 3])
    assert out["updates"].item() == 1


def test_one_sgd_step_is_the_books_ordinary_update_by_hand():
    # Ordinary IS, the same episodes: N counts visits, the target is W G: 4 · 0.81, 2 · 0.9, 1 · 1.
    target = torch.tensor([[1.0, 0.0], [0.0, 1.0], [1.0, 0.0]])
    q = QTable(3, 2, [1], dtype=torch.float64)
    loss = OffPolicyMCLoss(q, gamma=0.9, target_policy=target, weighting="ordinary")
    half = math.log(0.5)
    sgd_step(loss, q, episodes_td([[0, 1, 2]], [[0, 1, 0]], [[half] * 3], [[0.0, 0.0, 1.0]], [[False, False, True]]))
    close(q.values[0], [[3.24, 0.0], [0.0, 1.8], [1.0, 0.0]])
    # A second visit of (s1, a1) with return −1, W = 1: N = 2, Q = 1.8 + (1/2)(−1 − 1.8) = 0.4. A visit of
    # (s0, a1), an action π never takes, then ρ_0 = 0 for nothing before it: its own W is the rest's ratio.
    sgd_step(loss, q, episodes_td([[1]], [[1]], [[half]], [[-1.0]], [[True]]))
    assert q.values[0, 1, 1].item() == pytest.approx(0.4)
    assert loss.cumulative_weights[0].tolist() == [[1.0, 0.0], [0.0, 2.0], [1.0, 0.0]]


def test_control_stops_where_the_action_is_not_greedy_by_hand():
    # S&B §5.7 box, γ = 1, μ(a|s) = 1/4. Episode (s0, a1, 0) → (s1, a0, 0) → (s2, a1, 1).
    # t = 2: C(s2, a1) = 1, Q(s2, a1) = 1 > Q(s2, a0) = 0.5: greedy, W = 4.
    # t = 1: C(s1, a0) = 4, Q(s1, a0) = 1 < Q(s1, a1) = 2: not greedy, stop. (s0, a1) is not updated.
    init = torch.tensor([[[0.0, 0.0], [0.0, 2.0], [0.5, 0.0]]], dtype=torch.float64)
    q = QTable(3, 2, [1], init=init, dtype=torch.float64)
    loss = OffPolicyMCLoss(q, gamma=1.0)
    quarter = math.log(0.25)
    td = episodes_td([[0, 1, 2]], [[1, 0, 1]], [[quarter] * 3], [[0.0, 0.0, 1.0]], [[False, False, True]])
    out = sgd_step(loss, q, td)
    assert q.values[0].tolist() == [[0.0, 0.0], [1.0, 2.0], [0.5, 1.0]]
    assert td["importance_weight"][0].tolist() == [0.0, 4.0, 1.0]
    assert loss.cumulative_weights[0].tolist() == [[0.0, 0.0], [4.0, 0.0], [0.0, 1.0]]
    assert out["updates"].item() == 2


# ----------------------------------------------------------------------------------------------- the loss vs the book's loop
def _row_data(data, r, m):
    return [x[r, m].tolist() for x in data]


@pytest.mark.parametrize("weighting", ["weighted", "ordinary"])
@pytest.mark.parametrize("state_values", [False, True])
@pytest.mark.parametrize("seed", [0, 1])
def test_prediction_on_many_episodes_per_call_equals_the_sequential_book_loop(weighting, state_values, seed):
    R, M, T, S, A = 3, 2, 16, 4, 2
    data = random_episodes(R, M, T, S, A, seed=seed)
    g = torch.Generator().manual_seed(100 + seed)
    target = torch.rand(R, S, A, generator=g, dtype=torch.float64)
    target[torch.rand(R, S, A, generator=g) < 0.3] = 0.0  # π never takes some actions: W = 0 there
    target[..., 0] += 0.01
    target = target / target.sum(-1, keepdim=True)
    init = torch.randn(R, S, A, generator=g, dtype=torch.float64)
    table = VTable(S, [R], init=init[..., 0], dtype=torch.float64) if state_values else \
        QTable(S, A, [R], init=init, dtype=torch.float64)
    loss = OffPolicyMCLoss(table, gamma=0.9, target_policy=target, weighting=weighting, n_actions=A)
    td = episodes_td(*data)
    initial = table.values.clone()
    sgd_step(loss, table, td)
    for r in range(R):
        episodes = [ep for m in range(M) for ep in complete_episodes(*_row_data(data, r, m))]
        start_C = [0.0] * S if state_values else [[0.0] * A for _ in range(S)]
        Q, C, updates = book_loop(episodes, initial[r].tolist(), start_C, 0.9, weighting, target[r].tolist(), state_values)
        torch.testing.assert_close(table.values[r], torch.tensor(Q, dtype=torch.float64))
        torch.testing.assert_close(loss.cumulative_weights[r], torch.tensor(C, dtype=torch.float64))


@pytest.mark.parametrize("weighting", ["weighted", "ordinary"])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_control_on_one_row_per_run_equals_the_sequential_book_loop(weighting, seed):
    # [R, T]: each run's row holds several episodes in a row, with revisits; the greedy cut-off of each step
    # sees all updates before it, exactly the §5.7 box episode after episode. Two calls in a row too.
    R, T, S, A = 4, 40, 3, 2
    states, actions, log_mu, rewards, done, terminated, mask = (x.squeeze(1) for x in random_episodes(R, 1, T, S, A, seed))
    g = torch.Generator().manual_seed(50 + seed)
    q = QTable(S, A, [R], init=torch.randn(R, S, A, generator=g, dtype=torch.float64), dtype=torch.float64)
    loss = OffPolicyMCLoss(q, gamma=0.95, weighting=weighting)
    Q = q.values.tolist()
    C = [[[0.0] * A for _ in range(S)] for _ in range(R)]
    n_updates = 0
    for call in range(2):
        sl = slice(call * T // 2, (call + 1) * T // 2)
        data = [x[:, sl] for x in (states, actions, log_mu, rewards, done, terminated, mask)]
        out = sgd_step(loss, q, episodes_td(*data))
        for r in range(R):
            episodes = complete_episodes(*[x[r].tolist() for x in data])
            Q[r], C[r], updates = book_loop(episodes, Q[r], C[r], 0.95, weighting)
            n_updates += sum(omega > 0 for _, omega, _ in updates)
        torch.testing.assert_close(q.values, torch.tensor(Q, dtype=torch.float64))
        torch.testing.assert_close(loss.cumulative_weights, torch.tensor(C, dtype=torch.float64))
    assert n_updates > 10


@pytest.mark.parametrize("weighting", ["weighted", "ordinary"])
def test_control_with_parallel_rows_follows_the_documented_semantics(weighting):
    # [R, M, T]: each row runs the book's loop from Q and C as they were before the call (plus its own
    # updates) to decide where its episodes stop; all rows' updates are then combined as weighted averages.
    R, M, T, S, A = 3, 4, 12, 3, 2
    data = random_episodes(R, M, T, S, A, seed=7)
    g = torch.Generator().manual_seed(8)
    init = torch.randn(R, S, A, generator=g, dtype=torch.float64)
    q = QTable(S, A, [R], init=init, dtype=torch.float64)
    loss = OffPolicyMCLoss(q, gamma=1.0, weighting=weighting)
    with torch.no_grad():
        loss.cumulative_weights.copy_(torch.rand(R, S, A, generator=g, dtype=torch.float64) * 3)
    C0 = loss.cumulative_weights.clone()
    sgd_step(loss, q, episodes_td(*data))
    for r in range(R):
        numerator, weight = (C0[r] * init[r]).tolist(), C0[r].tolist()
        for m in range(M):
            episodes = complete_episodes(*_row_data(data, r, m))
            _, _, updates = book_loop(episodes, init[r].tolist(), C0[r].tolist(), 1.0, weighting)
            for (s, a), omega, y in updates:
                numerator[s][a] += omega * y
                weight[s][a] += omega
        expected = torch.where(torch.tensor(weight) > 0, torch.tensor(numerator) / torch.tensor(weight).clamp_min(1e-300),
                               init[r])
        torch.testing.assert_close(q.values[r], expected)
        torch.testing.assert_close(loss.cumulative_weights[r], torch.tensor(weight, dtype=torch.float64))


def test_pi_equal_to_mu_equals_the_on_policy_monte_carlo_losses():
    # Random-policy blackjack episodes, target = the behaviour policy (uniform): every W = 1, so both
    # weightings are the every-visit sample average of the returns -- MCPredictionLoss (V) and
    # MCControlLoss (Q) with 1/N step sizes.
    n = 4
    env = make_env("blackjack", batch_size=[n, 50], seed=1)
    S, A = env.n_states, env.n_actions
    behaviour = TensorDictSequential(QTable(S, A, [n]),
                                     EpsilonGreedyActor(A, 1.0, [n], generator=torch.Generator().manual_seed(0)))
    batch = collect_episodes(env, behaviour, max_steps=20).reshape(n, -1)  # one row per run: episodes in a row
    uniform = torch.full((S, A), 0.5)
    v_on = VTable(S, [n], dtype=torch.float64)
    q_on = QTable(S, A, [n], dtype=torch.float64)
    sgd_step(MCPredictionLoss(v_on, gamma=1.0, first_visit=False, sample_average=True), v_on, batch.clone())
    sgd_step(MCControlLoss(q_on, gamma=1.0, first_visit=False), q_on, batch.clone())
    for weighting in ("weighted", "ordinary"):
        v, q = VTable(S, [n], dtype=torch.float64), QTable(S, A, [n], dtype=torch.float64)
        sgd_step(OffPolicyMCLoss(v, gamma=1.0, target_policy=uniform, weighting=weighting), v, batch.clone())
        sgd_step(OffPolicyMCLoss(q, gamma=1.0, target_policy=uniform, weighting=weighting), q, batch.clone())
        torch.testing.assert_close(v.values, v_on.values)
        torch.testing.assert_close(q.values, q_on.values)


# ----------------------------------------------------------------------------------------------- contract and errors
def test_loss_contract_keys_gradients_and_incomplete_episodes():
    # Row 0: a complete episode, then one cut by the row's end (no terminal: left out). Row 1: a truncated
    # episode (left out unless count_truncated).
    q = QTable(4, 2, [2], dtype=torch.float64)
    loss = OffPolicyMCLoss(q, gamma=1.0)
    td = episodes_td([[0, 1, 2], [3, 3, 0]], [[0, 0, 0], [1, 1, 0]], [[math.log(0.5)] * 3] * 2,
                     [[1.0, 1.0, 1.0], [1.0, 1.0, 0.0]], [[True, False, False], [False, True, False]],
                     terminated=[[True, False, False], [False, False, False]],
                     mask=[[True, True, True], [True, True, False]])
    out = loss(td)
    out["loss_mc"].backward()
    assert set(out.keys()) == {"loss_mc", "updates"} and out["updates"].item() == 1
    grad = q.table.grad
    assert grad[0, 0, 0].item() == -1.0 and (grad != 0).sum().item() == 1  # only Q(s0, a0) of run 0 moves
    for key in ("value_target", "mc_weight", "importance_weight"):
        assert td[key].shape == (2, 3)
    assert td["mc_weight"].tolist() == [[1.0, 0.0, 0.0], [0.0, 0.0, 0.0]]
    counted = OffPolicyMCLoss(QTable(4, 2, [2], dtype=torch.float64), gamma=1.0, count_truncated=True)
    assert counted(td)["updates"].item() == 3  # + both steps of the truncated one: (s3, a1) twice, W = 1 then 2
    assert td["importance_weight"][1].tolist() == [2.0, 1.0, 0.0]
    # Keys are TorchRL-style configurable.
    renamed = td.clone().rename_key_("action_log_prob", "mu_log_prob")
    other = OffPolicyMCLoss(QTable(4, 2, [2], dtype=torch.float64), gamma=1.0)
    other.set_keys(behaviour_log_prob="mu_log_prob")
    assert other(renamed)["updates"].item() == 1
    assert "mu_log_prob" in other.in_keys


def test_a_behaviour_probability_zero_for_an_action_the_target_takes_is_an_error():
    target = torch.tensor([[0.0, 1.0], [1.0, 0.0]])
    loss = OffPolicyMCLoss(QTable(2, 2, [1], dtype=torch.float64), gamma=1.0, target_policy=target)
    td = episodes_td([[0, 1]], [[1, 0]], [[math.log(0.5), NEG_INF]], [[0.0, 1.0]], [[False, True]])
    with pytest.raises(ValueError, match="behaviour probability 0 for an action the target policy takes"):
        loss(td)
    # μ = 0 where π = 0 too is harmless: ρ = 0.
    ok = episodes_td([[0, 1]], [[1, 1]], [[math.log(0.5), NEG_INF]], [[0.0, 1.0]], [[False, True]])
    assert loss(ok)["updates"].item() == 1  # Q(s1, a1) with W = 1; then W = 0 stops the episode
    control = OffPolicyMCLoss(QTable(2, 2, [1], dtype=torch.float64), gamma=1.0)
    with pytest.raises(ValueError, match="behaviour probability 0"):
        control(td)


def test_bad_arguments_are_reported():
    q = QTable(3, 2, [2])
    with pytest.raises(ValueError, match="weighting must be one of ordinary, weighted"):
        OffPolicyMCLoss(q, gamma=1.0, weighting="per-decision")
    with pytest.raises(ValueError, match="needs action values"):
        OffPolicyMCLoss(VTable(3, [2]), gamma=1.0)
    with pytest.raises(ValueError, match="must have shape"):
        OffPolicyMCLoss(q, gamma=1.0, target_policy=torch.full((4, 2), 0.5))
    with pytest.raises(ValueError, match="sum to 1"):
        OffPolicyMCLoss(q, gamma=1.0, target_policy=torch.full((3, 2), 0.7))
    with pytest.raises(ValueError, match="gamma"):
        OffPolicyMCLoss(q, gamma=1.5)
    loss = OffPolicyMCLoss(q, gamma=1.0)
    with pytest.raises(ValueError, match="runs first, time last"):
        loss(episodes_td([[0, 1]], [[0, 0]], [[0.0, 0.0]], [[0.0, 1.0]], [[False, True]]))


# ----------------------------------------------------------------------------------------------- statistics (Example 5.4)
EARLY = tuple(range(1, 11))  # the first 10 episodes, one point each
POINTS = EARLY + (100, 1000)


def example_5_4_estimates(runs: int, seed: int, points=POINTS):
    """Ordinary and weighted IS estimates of V(player 13, usable ace, dealer 2) (S&B Example 5.4) after each
    number of episodes in ``points``, ``[runs, len(points)]`` each, from the loss on a V-table; and v_π."""
    base = make_env("blackjack")
    S, A = base.n_states, base.n_actions
    start = blackjack_state(13, 2, True)
    model = base.model.starting_in(start)  # every episode starts in the example's state
    target = stick_from_policy(20)
    true_value = policy_evaluation(model, target).values[start].item()
    chunk = 100
    env = FiniteMDP(model, batch_size=[runs, chunk], seed=seed)
    behaviour = TensorDictSequential(QTable(S, A, [runs]),
                                     EpsilonGreedyActor(A, 1.0, [runs], generator=torch.Generator().manual_seed(seed)))
    tables = {w: VTable(S, [runs], dtype=torch.float64) for w in ("ordinary", "weighted")}
    losses = {w: OffPolicyMCLoss(t, gamma=1.0, target_policy=torch.eye(A)[target], weighting=w) for w, t in tables.items()}
    estimates = {w: torch.zeros(runs, len(points), dtype=torch.float64) for w in tables}
    seen, batch = 0, None
    with single_thread():
        for j, stop in enumerate(points):
            while seen < stop:
                if seen % chunk == 0:
                    batch = collect_episodes(env, behaviour, max_steps=30)
                part = batch[:, seen % chunk: min(chunk, seen % chunk + stop - seen)]
                for w in tables:
                    sgd_step(losses[w], tables[w], part)
                seen += part.batch_size[1]
            for w in tables:
                estimates[w][:, j] = tables[w].values[:, start]
    return estimates, true_value


@pytest.fixture(scope="module")
def example_5_4():
    return example_5_4_estimates(runs=300, seed=11)  # about 2 s


def test_the_exact_value_of_example_5_4(example_5_4):
    _, true_value = example_5_4
    assert true_value == pytest.approx(-0.27726, abs=2e-4)  # the book's estimate from 10^8 episodes


def test_ordinary_importance_sampling_is_unbiased_on_example_5_4(example_5_4):
    # The mean over runs of the ordinary estimate after 1000 episodes lies within 4 standard errors (from the
    # runs) of v_π. Measured with `example_5_4_estimates(300, seed)` for seeds 11-18: z = (mean − v_π) / SE
    # from −0.9 to 1.8 (an earlier variant of the helper, other episodes: −2.0 to 2.0); ρG is heavy-tailed,
    # hence 4 rather than 3.
    estimates, true_value = example_5_4
    final = estimates["ordinary"][:, -1]
    se = final.std() / math.sqrt(len(final))
    assert abs(final.mean().item() - true_value) < 4 * se.item()


def test_weighted_importance_sampling_has_lower_error_early_and_both_errors_fall(example_5_4):
    # Measured with `example_5_4_estimates(300, seed)` for seeds 11-18: MSE after 1 / 10 / 100 / 1000 episodes
    # 6.5-12.6 / 0.74-1.23 / 0.088-0.114 / 0.0092-0.0113 for ordinary IS (its exact value is
    # Var_μ(ρ G) / n = 10.16 / n, from the model) and 0.15-0.21 / 0.44-0.56 / 0.080-0.100 / 0.0088-0.0104
    # for weighted IS; averaged over the first 10 episodes 2.3-3.4 (ordinary) against 0.37-0.44 (weighted).
    estimates, true_value = example_5_4
    mse = {w: ((e - true_value) ** 2).mean(0) for w, e in estimates.items()}
    early = len(EARLY)
    assert mse["weighted"][:early].mean() < mse["ordinary"][:early].mean() / 3
    for w in mse:
        assert mse[w][-1] < mse[w][early - 1] / 20  # after 1000 episodes vs after 10
        assert mse[w][-1] < 0.02
    assert 10.16 / 1000 / 1.5 < mse["ordinary"][-1] < 10.16 / 1000 * 1.5


# ----------------------------------------------------------------------------------------------- the recipe
def test_recipe_writes_its_outputs_on_a_tiny_budget(tmp_path):
    summary = run_recipe("off_policy_mc", ["--runs", "4", "--episodes", "30", "--control-runs", "2",
                                           "--control-episodes", "300", "--envs-per-run", "100",
                                           "--points-per-decade", "3", "--out", str(tmp_path), "--no-progress"])
    assert json.loads((tmp_path / "summary.json").read_text()) == summary and summary["status"] == "finished"
    assert {"recipe", "task", "seed", "env_steps", "episodes", "wall_time_s", "true_value", "final_mse_ordinary",
            "final_mse_weighted", "mse_ordinary_at", "mse_weighted_at", "policy_agreement_clear",
            "policy_agreement", "greedy_policy_value", "optimal_value"} <= set(summary)
    assert summary["episodes"] == 4 * 30 + 2 * 300 and summary["env_steps"] > summary["episodes"]
    assert set(summary["mse_ordinary_at"]) == {"1", "10"}
    assert summary["true_value"] == pytest.approx(-0.27726, abs=2e-4)
    assert summary["decision_states"] == 200 and summary["clear_states"] == 195
    with open(tmp_path / "metrics.csv") as f:
        rows = list(csv.DictReader(f))
    prediction = [int(r["episodes"]) for r in rows if r["part"] == "prediction"]
    assert prediction[0] == 1 and prediction[-1] == 30
    assert [int(r["episodes"]) for r in rows if r["part"] == "control"] == [100, 200, 300]
    for picture in ("mse.png", "policy_agreement.png", "policy.png"):
        assert (tmp_path / picture).stat().st_size > 1000
    assert (tmp_path / "checkpoint.pt").exists() and (tmp_path / "config.json").exists()


def test_recipe_on_another_task_runs_the_control_part_only(tmp_path):
    summary = run_recipe("off_policy_mc", ["--task", "gridworld-4x3", "--control-runs", "2", "--control-episodes", "40",
                                           "--envs-per-run", "20", "--out", str(tmp_path), "--no-progress"])
    assert summary["task"] == "gridworld-4x3" and "final_mse_weighted" not in summary
    assert summary["decision_states"] == 9 and summary["episodes"] == 80


def test_recipe_bad_flags_exit_with_code_2():
    for flags in (["--behaviour-epsilon", "0"], ["--control-weighting", "both"], ["--episodes", "0"]):
        with pytest.raises(SystemExit) as exit_info:
            run_recipe("off_policy_mc", flags + ["--no-progress"])
        assert exit_info.value.code == 2


@pytest.mark.slow
def test_recipe_book_preset_reproduces_figure_5_3_and_learns_blackjack_off_policy(tmp_path):
    # `python -m recipes off_policy_mc --preset book --seed S` (S = 0, 1, 2): control agreement on the 195 clear-cut states
    # 98.2%, 98.5%, 97.8% (s.e. 0.2-0.3% over 10 agents); greedy-policy value -0.0475, -0.0473, -0.0476
    # against the optimum -0.0466 (s.e. 0.0001). Prediction (seed 0, 100 runs): MSE after 1 / 10 / 100 /
    # 1000 / 10 000 episodes 5.88 / 0.81 / 0.083 / 0.011 / 0.0012 (ordinary; exactly 10.16 / n in
    # expectation) and 0.21 / 0.48 / 0.076 / 0.0099 / 0.0011 (weighted), the shape of Figure 5.3.
    # Tolerances: ~3 standard errors below the measured means; the MSE of ordinary IS within 40% of
    # 10.16 / n (its run-to-run spread at 100 runs, from the fast tests above).
    summary = run_recipe("off_policy_mc", ["--preset", "book", "--out", str(tmp_path), "--no-progress"])
    assert summary["policy_agreement_clear"] >= 0.97, summary["policy_agreement_clear"]
    assert summary["greedy_policy_value"] >= summary["optimal_value"] - 0.003
    mse_ordinary, mse_weighted = summary["mse_ordinary_at"], summary["mse_weighted_at"]
    assert mse_weighted["1"] < mse_ordinary["1"] / 5 and mse_weighted["10"] < mse_ordinary["10"]
    for episodes in ("100", "1000", "10000"):
        assert mse_ordinary[episodes] == pytest.approx(10.16 / int(episodes), rel=0.4)
        assert mse_weighted[episodes] < 1.2 * mse_ordinary[episodes]
    assert summary["final_mean_estimate_ordinary"] == pytest.approx(summary["true_value"],
                                                                    abs=4 * summary["final_mean_estimate_ordinary_se"])
