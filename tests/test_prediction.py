"""Model-free prediction: MC and TD losses, n-step transitions, eligibility-trace updaters, the recipes.

Tiers (DESIGN.md): contract tests (keys, shapes, independence of runs, where gradients go), reference
tests (one SGD step equals the lecture's tabular update written as a plain loop; the backward view
equals the forward view; true online TD(λ) equals the online λ-return algorithm), a reproduction of
Sutton & Barto's Example 6.2 (TD beats MC on the 5-state random walk) and smoke runs of the recipes.
"""

from __future__ import annotations

import csv
import json
import math

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModuleBase
from torch import nn
from torchrl.envs.utils import RandomPolicy

from components.envs import make_env
from components.functional import n_step_returns, td_errors
from components.modules import VTable
from components.objectives.prediction import MCPredictionLoss, TDPredictionLoss, n_step_transitions
from components.objectives.traces import EligibilityTraceUpdater, TrueOnlineTDLambda
from recipes import run_recipe

F64 = torch.float64


# ---------------------------------------------------------------------------------------------------
# Helpers
# ---------------------------------------------------------------------------------------------------


def trajectory(obs, next_obs, rewards, terminated, truncated=None, mask=None):
    """A TorchRL-layout trajectory [*B, T] from plain lists/tensors."""
    obs = torch.as_tensor(obs)
    terminated = torch.as_tensor(terminated, dtype=torch.bool)
    truncated = torch.zeros_like(terminated) if truncated is None else torch.as_tensor(truncated, dtype=torch.bool)
    data = {
        "observation": obs,
        "next": {
            "observation": torch.as_tensor(next_obs),
            "reward": torch.as_tensor(rewards, dtype=F64).unsqueeze(-1),
            "done": (terminated | truncated).unsqueeze(-1),
            "terminated": terminated.unsqueeze(-1),
            "truncated": truncated.unsqueeze(-1),
        },
    }
    if mask is not None:
        data["collector"] = {"mask": torch.as_tensor(mask, dtype=torch.bool)}
    return TensorDict(data, batch_size=obs.shape[: terminated.ndim])


def random_walk(n_runs, steps, seed=0, task="random-walk-5"):
    env = make_env(task, batch_size=[n_runs], seed=seed)
    return env.rollout(steps, RandomPolicy(env.action_spec), break_when_any_done=False)


def total_loss(output):
    """Sum of the ``loss_*`` entries (TorchRL's convention: ``loss_mc`` or ``loss_td`` here)."""
    return sum(value for key, value in output.items() if key.startswith("loss_"))


def sgd_step(loss, module, tensordict, lr):
    optimizer = torch.optim.SGD(module.parameters(), lr=lr)
    optimizer.zero_grad()
    total_loss(loss(tensordict)).backward()
    optimizer.step()


def episodes_of(td, run):
    """Split run `run` of a trajectory into lists of (s, r, s', terminated) per episode (complete ones only)."""
    episodes, current = [], []
    obs, nxt = td["observation"][run].tolist(), td["next", "observation"][run].tolist()
    rew = td["next", "reward"][run].squeeze(-1).tolist()
    term = td["next", "terminated"][run].squeeze(-1).tolist()
    done = td["next", "done"][run].squeeze(-1).tolist()
    for t in range(len(obs)):
        current.append((obs[t], rew[t], nxt[t], term[t]))
        if done[t]:
            episodes.append(current)
            current = []
    return episodes, current


class LinearV(TensorDictModuleBase):
    """v(s) = w_run · x(s) (+ b_run): a linear head batched over runs, reading feature observations."""

    def __init__(self, n_runs, d, bias=False, seed=0):
        super().__init__()
        generator = torch.Generator().manual_seed(seed)
        self.in_keys, self.out_keys = ["observation"], ["state_value"]
        self.weight = nn.Parameter(0.3 * torch.randn(n_runs, d, dtype=F64, generator=generator))
        self.bias = nn.Parameter(torch.full((n_runs,), 0.1, dtype=F64)) if bias else None

    def forward(self, td):
        x = td["observation"]
        w = self.weight.reshape(self.weight.shape[0], *([1] * (x.ndim - 2)), -1)
        v = (x * w).sum(-1)
        if self.bias is not None:
            v = v + self.bias.reshape(-1, *([1] * (v.ndim - 1)))
        td.set("state_value", v.unsqueeze(-1))
        return td


# ---------------------------------------------------------------------------------------------------
# Contract tests
# ---------------------------------------------------------------------------------------------------


def test_td_loss_keys_shapes_and_value_target():
    V = VTable(7, batch_shape=[3], init=0.5)
    loss = TDPredictionLoss(V)
    assert set(loss.in_keys) == {"observation", ("next", "observation"), ("next", "reward"), ("next", "done"),
                                 ("next", "terminated")}
    td = random_walk(3, 12)
    out = loss(td)
    assert out["loss_td"].shape == () and loss.out_keys == ["loss_td"]
    assert td["value_target"].shape == (3, 12, 1)
    # Renamed keys are read: rewards under ("next", "r").
    td2 = td.clone()
    td2.rename_key_(("next", "reward"), ("next", "r"))
    loss.set_keys(reward="r")
    assert torch.equal(loss(td2)["loss_td"], out["loss_td"])
    with pytest.raises(ValueError, match="not an accepted tensordict key"):
        loss.set_keys(rewards="r")
    with pytest.raises(KeyError, match="reward"):
        TDPredictionLoss(V)(td2)


def test_mc_loss_keys_and_shape_errors():
    V = VTable(7, batch_shape=[2], init=0.0)
    loss = MCPredictionLoss(V)
    assert {"observation", ("next", "reward"), ("next", "terminated"), ("next", "truncated")} <= set(loss.in_keys)
    td = random_walk(2, 30)
    out = loss(td)
    assert set(out.keys()) == {"loss_mc", "num_returns"}
    assert td["value_target"].shape == (2, 30, 1)
    bad = td.clone()
    bad.set(("next", "reward"), torch.zeros(2, 30, 2))
    with pytest.raises(ValueError, match="reward"):
        loss(bad)


@pytest.mark.parametrize("make_loss", [
    lambda V: TDPredictionLoss(V), lambda V: TDPredictionLoss(V, n=3), lambda V: TDPredictionLoss(V, lmbda=0.7),
    lambda V: MCPredictionLoss(V, first_visit=False), lambda V: MCPredictionLoss(V, sample_average=True),
])
def test_gradients_reach_only_visited_rows_and_runs_are_independent(make_loss):
    td = random_walk(3, 40, seed=3)
    V = VTable(7, batch_shape=[3], init=torch.rand(3, 7, generator=torch.Generator().manual_seed(0)))
    total_loss(make_loss(V)(td)).backward()
    grad = V.table.grad
    for run in range(3):
        visited = torch.zeros(7, dtype=torch.bool)
        visited[td["observation"][run]] = True
        assert (grad[run][~visited] == 0).all()  # never-visited rows (terminal states included) untouched
    # Each run's gradient is the one it gets alone.
    for run in range(3):
        alone = VTable(7, batch_shape=[1], init=V.values[run:run + 1])
        total_loss(make_loss(alone)(td[run:run + 1].clone())).backward()
        torch.testing.assert_close(alone.table.grad[0], grad[run])


def test_losses_accept_a_linear_head_and_a_state_value_without_trailing_dim():
    x = torch.randn(2, 5, 3, dtype=F64)
    td = trajectory(x, torch.randn(2, 5, 3, dtype=F64), torch.randn(2, 5), [[0, 0, 1, 0, 1]] * 2)
    head = LinearV(2, 3)
    TDPredictionLoss(head, gamma=0.9, lmbda=0.5)(td)["loss_td"].backward()
    assert head.weight.grad.abs().sum() > 0

    class Flat(LinearV):
        def forward(self, td):
            super().forward(td)
            td.set("state_value", td["state_value"].squeeze(-1))
            return td

    flat = Flat(2, 3)
    TDPredictionLoss(flat, gamma=0.9, lmbda=0.5)(td.clone())["loss_td"].backward()
    torch.testing.assert_close(flat.weight.grad, head.weight.grad)


def test_validity_mask_leaves_positions_out():
    td = random_walk(2, 20)
    V = VTable(7, batch_shape=[2], init=0.5)
    full = TDPredictionLoss(V)(td.clone())["loss_td"]
    td.set(("collector", "mask"), torch.zeros(2, 20, dtype=torch.bool))
    assert TDPredictionLoss(V)(td.clone())["loss_td"] == 0
    assert MCPredictionLoss(V)(td.clone())["num_returns"] == 0
    loss = TDPredictionLoss(V)
    loss.loss_mask_key = None  # TorchRL's switch: ignore masks
    assert loss(td.clone())["loss_td"] == full


def test_bad_arguments_are_named():
    V = VTable(7, batch_shape=[2])
    with pytest.raises(ValueError, match="gamma"):
        TDPredictionLoss(V, gamma=1.5)
    with pytest.raises(ValueError, match="not both"):
        TDPredictionLoss(V, n=3, lmbda=0.5)
    with pytest.raises(ValueError, match="n must be"):
        TDPredictionLoss(V, n=0)
    with pytest.raises(ValueError, match="lmbda"):
        TDPredictionLoss(V, lmbda=torch.tensor([0.5, 1.2]))
    with pytest.raises(ValueError, match="step_size"):
        MCPredictionLoss(V, sample_average=True, step_size=0.1)
    with pytest.raises(ValueError, match="step_size"):
        TDPredictionLoss(V, step_size=torch.ones(3, 1))(random_walk(2, 5))
    with pytest.raises(ValueError, match="step_size"):  # would widen runs [1, 2] to [3, 2]
        TDPredictionLoss(VTable(7, batch_shape=[1, 2]), step_size=torch.ones(3, 1))(random_walk(2, 5).unsqueeze(0))
    with pytest.raises(ValueError, match="lmbda"):
        TDPredictionLoss(VTable(7, batch_shape=[1, 2]), lmbda=torch.ones(3, 1))(random_walk(2, 5).unsqueeze(0))
    with pytest.raises(ValueError, match="n_states"):
        MCPredictionLoss(LinearV(2, 3), sample_average=True)


# ---------------------------------------------------------------------------------------------------
# One SGD step equals the tabular update written as a loop
# ---------------------------------------------------------------------------------------------------


def test_td0_step_equals_the_tabular_update_and_online_td0_matches_the_lecture_loop():
    td = random_walk(2, 25, seed=1)
    init = torch.rand(2, 7, dtype=F64, generator=torch.Generator().manual_seed(1))
    alpha, gamma = 0.1, 0.9
    # One step on the whole trajectory: every update from the values before the step.
    V = VTable(7, batch_shape=[2], init=init)
    sgd_step(TDPredictionLoss(V, gamma=gamma), V, td, alpha)
    expected = init.clone()
    for run in range(2):
        for t in range(25):
            s, r, s2, term = (td["observation"][run, t].item(), td["next", "reward"][run, t].item(),
                              td["next", "observation"][run, t].item(), td["next", "terminated"][run, t].item())
            target = r + (0.0 if term else gamma * init[run, s2].item())
            expected[run, s] += alpha * (target - init[run, s])
    torch.testing.assert_close(V.values, expected)
    # Online TD(0): one transition at a time, V(S) ← V(S) + α [R + γ V(S') − V(S)] (lecture 001, 004).
    V = VTable(7, batch_shape=[2], init=init)
    loss = TDPredictionLoss(V, gamma=gamma)
    for t in range(25):
        sgd_step(loss, V, td[:, t:t + 1], alpha)
    online = init.clone()
    for run in range(2):
        for t in range(25):
            s, r, s2, term = (td["observation"][run, t].item(), td["next", "reward"][run, t].item(),
                              td["next", "observation"][run, t].item(), td["next", "terminated"][run, t].item())
            online[run, s] += alpha * (r + (0.0 if term else gamma * online[run, s2]) - online[run, s])
    torch.testing.assert_close(V.values, online)


def _n_step_return_by_hand(rewards, next_values, stops_terminal, ends, t, n, gamma):
    """G_{t:t+n} of Sutton & Barto eq. 7.1 from lists, cut at the episode's or trajectory's end."""
    G, k = 0.0, 0
    while True:
        G += gamma ** k * rewards[t + k]
        last = ends[t + k] or t + k == len(rewards) - 1 or k == n - 1
        if last:
            return G + (0.0 if stops_terminal[t + k] else gamma ** (k + 1) * next_values[t + k])
        k += 1


@pytest.mark.parametrize("n", [2, 4, 30])
def test_offline_n_step_step_equals_the_tabular_update(n):
    td = random_walk(2, 30, seed=2)
    init = torch.rand(2, 7, dtype=F64, generator=torch.Generator().manual_seed(2))
    alpha, gamma = 0.2, 0.95
    V = VTable(7, batch_shape=[2], init=init)
    sgd_step(TDPredictionLoss(V, gamma=gamma, n=n), V, td, alpha)
    expected = init.clone()
    for run in range(2):
        rewards = td["next", "reward"][run].squeeze(-1).tolist()
        nv = init[run][td["next", "observation"][run]].tolist()
        term = td["next", "terminated"][run].squeeze(-1).tolist()
        done = td["next", "done"][run].squeeze(-1).tolist()
        for t in range(30):
            s = td["observation"][run, t].item()
            expected[run, s] += alpha * (_n_step_return_by_hand(rewards, nv, term, done, t, n, gamma) - init[run, s])
    torch.testing.assert_close(V.values, expected)


def test_offline_lambda_return_step_equals_the_weighted_n_step_average():
    """G^λ_t = (1 − λ) Σ_n λ^{n−1} G_{t:t+n} + λ^{N−1} G_{t:t+N} (eq. 12.3/12.9), summed by hand."""
    td = random_walk(2, 30, seed=4)
    init = torch.rand(2, 7, dtype=F64, generator=torch.Generator().manual_seed(4))
    alpha, gamma, lam = 0.1, 0.9, 0.6
    V = VTable(7, batch_shape=[2], init=init)
    sgd_step(TDPredictionLoss(V, gamma=gamma, lmbda=lam), V, td, alpha)
    expected = init.clone()
    for run in range(2):
        rewards = td["next", "reward"][run].squeeze(-1).tolist()
        nv = init[run][td["next", "observation"][run]].tolist()
        term = td["next", "terminated"][run].squeeze(-1).tolist()
        done = td["next", "done"][run].squeeze(-1).tolist()
        for t in range(30):
            N = next(k for k in range(1, 31 - t) if done[t + k - 1] or t + k == 30)  # steps to the end
            G = sum((1 - lam) * lam ** (m - 1) * _n_step_return_by_hand(rewards, nv, term, done, t, m, gamma)
                    for m in range(1, N)) + lam ** (N - 1) * _n_step_return_by_hand(rewards, nv, term, done, t, N, gamma)
            s = td["observation"][run, t].item()
            expected[run, s] += alpha * (G - init[run, s])
    torch.testing.assert_close(V.values, expected)


def test_offline_lambda_return_applied_step_by_step_is_eq_12_4():
    """targets() once, then a precomputed_targets loss on t = 0, 1, ...: w_{t+1} = w_t + α [G^λ_t − v(S_t, w_t)]."""
    td = one_episode(2, seed=14, task="random-walk-19")
    init = torch.rand(2, 21, dtype=F64, generator=torch.Generator().manual_seed(14))
    alpha, gamma, lam = 0.5, 1.0, 0.8
    V = VTable(21, batch_shape=[2], init=init)
    targets = TDPredictionLoss(V, gamma=gamma, lmbda=lam).targets(td)  # from the values at the episode's end
    update = TDPredictionLoss(V, precomputed_targets=True)
    assert set(update.in_keys) == {"observation", "value_target"}
    for t in range(td.shape[1]):
        sgd_step(update, V, td[:, t:t + 1], alpha)
    expected = init.clone()
    for run in range(2):
        for t in range(td.shape[1]):
            if td["collector", "mask"][run, t]:
                s = td["observation"][run, t].item()
                expected[run, s] += alpha * (targets[run, t].item() - expected[run, s])
    torch.testing.assert_close(V.values, expected)
    with pytest.raises(ValueError, match="precomputed_targets"):
        TDPredictionLoss(V, lmbda=0.5, precomputed_targets=True)
    with pytest.raises(KeyError, match="value_target"):
        update(random_walk(2, 3, task="random-walk-19"))


def test_per_run_lambda_and_step_size_equal_separate_runs():
    td = random_walk(1, 40, seed=5).expand(3, 1, 40)
    lambdas, alphas = torch.tensor([0.0, 0.5, 1.0]), torch.tensor([0.1, 0.2, 0.3])
    V = VTable(7, batch_shape=[3, 1], init=0.5, dtype=F64)
    sgd_step(TDPredictionLoss(V, lmbda=lambdas[:, None], step_size=alphas[:, None]), V, td, 1.0)
    for i in range(3):
        single = VTable(7, batch_shape=[1], init=0.5, dtype=F64)
        sgd_step(TDPredictionLoss(single, lmbda=float(lambdas[i])), single, td[i].clone(), float(alphas[i]))
        torch.testing.assert_close(V.values[i], single.values)


def _mc_returns_by_hand(episode, gamma):
    G, out = 0.0, []
    for s, r, _, _ in reversed(episode):
        G = r + gamma * G
        out.append((s, G))
    return out[::-1]


@pytest.mark.parametrize("first_visit", [True, False])
def test_constant_alpha_mc_step_equals_the_tabular_update(first_visit):
    td = random_walk(2, 40, seed=6)
    init = torch.rand(2, 7, dtype=F64, generator=torch.Generator().manual_seed(6))
    alpha, gamma = 0.05, 0.9
    V = VTable(7, batch_shape=[2], init=init)
    sgd_step(MCPredictionLoss(V, gamma=gamma, first_visit=first_visit), V, td, alpha)
    expected = init.clone()
    for run in range(2):
        complete, _ = episodes_of(td, run)
        for episode in complete:
            seen = set()
            for s, G in _mc_returns_by_hand(episode, gamma):
                if first_visit and s in seen:
                    continue
                seen.add(s)
                expected[run, s] += alpha * (G - init[run, s])
    torch.testing.assert_close(V.values, expected)


@pytest.mark.parametrize("first_visit", [True, False])
def test_sample_average_mc_is_the_exact_mean_of_all_returns(first_visit):
    """1/N weights: V(s) is the mean of every return counted so far, however the episodes are batched."""
    gamma = 0.9
    V = VTable(7, batch_shape=[2], init=torch.tensor(0.37, dtype=F64))
    loss = MCPredictionLoss(V, gamma=gamma, first_visit=first_visit, sample_average=True)
    returns = {(run, s): [] for run in range(2) for s in range(7)}
    for chunk in range(3):  # three batches, each with several episodes per run and a cut one at the end
        td = random_walk(2, 35, seed=10 + chunk)
        sgd_step(loss, V, td, 1.0)
        for run in range(2):
            for episode in episodes_of(td, run)[0]:
                seen = set()
                for s, G in _mc_returns_by_hand(episode, gamma):
                    if not (first_visit and s in seen):
                        returns[run, s].append(G)
                    seen.add(s)
    for (run, s), samples in returns.items():
        expected = sum(samples) / len(samples) if samples else 0.37
        assert V.values[run, s].item() == pytest.approx(expected, abs=1e-12)
        assert loss.visit_counts[run, s].item() == len(samples)
    # The counts are part of the state_dict.
    restored = MCPredictionLoss(VTable(7, batch_shape=[2]), sample_average=True)
    restored.load_state_dict(loss.state_dict())
    assert torch.equal(restored.visit_counts, loss.visit_counts)
    loss.reset_counts()
    assert loss.visit_counts.sum() == 0


def test_first_and_every_visit_masks_on_a_hand_made_trajectory():
    #        episode 1 (terminates)   | ep. 2 (truncated) | ep. 3 (cut by the end)
    obs = [[1, 2, 1, 3, 2, 3,           2, 2, 1,            1, 1]]
    nxt = [[2, 1, 3, 2, 3, 0,           2, 1, 4,            1, 2]]
    term = [[0, 0, 0, 0, 0, 1,          0, 0, 0,            0, 0]]
    trunc = [[0, 0, 0, 0, 0, 0,         0, 0, 1,            0, 0]]
    td = trajectory(torch.tensor(obs), torch.tensor(nxt), torch.ones(1, 11), term, trunc)
    V = VTable(5, batch_shape=[1])
    every = MCPredictionLoss(V, first_visit=False).used_steps(td)
    assert every.int().tolist() == [[1] * 6 + [0] * 5]  # only the terminated episode is complete
    first = [[1, 1, 0, 1, 0, 0] + [0] * 5]
    assert MCPredictionLoss(V, first_visit=True).used_steps(td).int().tolist() == first
    with_truncated = MCPredictionLoss(V, first_visit=True, count_truncated=True).used_steps(td)
    assert with_truncated.int().tolist() == [[1, 1, 0, 1, 0, 0, 1, 0, 1, 0, 0]]
    # Feature observations (here one-hot) are compared as whole vectors: the same first visits.
    features = td.clone()
    features.set("observation", torch.nn.functional.one_hot(td["observation"], 5).double())
    assert MCPredictionLoss(LinearV(1, 5), first_visit=True).used_steps(features).int().tolist() == first
    # A masked-out step is no visit: the next visit of its state becomes the first.
    masked = td.clone()
    masked.set(("collector", "mask"), torch.tensor([[1, 1, 1, 0, 1, 1, 1, 1, 1, 1, 1]], dtype=torch.bool))
    assert MCPredictionLoss(V, first_visit=True).used_steps(masked).int().tolist() == [[1, 1, 0, 0, 0, 1] + [0] * 5]


# ---------------------------------------------------------------------------------------------------
# Online n-step TD from n-step transitions
# ---------------------------------------------------------------------------------------------------


def test_n_step_transitions_give_the_n_step_returns():
    td = random_walk(3, 60, seed=7, task="random-walk-19")
    values = torch.randn(3, 21, dtype=F64)
    for gamma in (1.0, 0.9):
        next_values = values.gather(1, td["next", "observation"])
        stacked = n_step_transitions(td, [1, 3, 8, 100], gamma)
        assert stacked.batch_size == (4, 3, 60)
        for i, n in enumerate((1, 3, 8, 100)):
            expected = n_step_returns(td["next", "reward"].squeeze(-1), next_values, td["next", "terminated"].squeeze(-1),
                                      td["next", "done"].squeeze(-1), gamma, n)
            macro = stacked[i]
            boot = torch.where(macro["next", "terminated"].squeeze(-1), 0.0, values.gather(1, macro["next", "observation"]))
            got = macro["next", "reward"].squeeze(-1) + gamma ** macro["steps_to_next_obs"] * boot
            torch.testing.assert_close(got, expected, atol=1e-6, rtol=1e-6)  # float32 rewards
    V = VTable(21, batch_shape=[3])
    with pytest.raises(ValueError, match="steps_to_next_obs"):
        TDPredictionLoss(V, n=2)(stacked[1])


@pytest.mark.parametrize("n", [1, 3, 16])
def test_online_n_step_td_equals_the_books_algorithm(n):
    """Sutton & Barto §7.1 box: at time t update τ = t − n + 1 with G_{τ:τ+n} from the current V."""
    td = random_walk(2, 400, seed=8, task="random-walk-19")  # episodes from the centre last ~100 steps
    assert td["next", "done"].any(-2).all(), "each run needs a complete episode to compare"
    alpha, gamma = 0.3, 1.0
    V = VTable(21, batch_shape=[2], init=0.0, dtype=F64)
    loss = TDPredictionLoss(V, gamma=gamma)
    macro = n_step_transitions(td, n, gamma)
    expected = []
    for run in range(2):
        values = [0.0] * 21
        for episode in episodes_of(td, run)[0]:
            T = len(episode)
            for tau in range(T):  # the book's order; after termination the tail updates follow one by one
                G = sum(gamma ** (i - tau) * episode[i][1] for i in range(tau, min(tau + n, T)))
                if tau + n < T:
                    G += gamma ** n * values[episode[tau + n][0]]
                values[episode[tau][0]] += alpha * (G - values[episode[tau][0]])
        expected.append(values)
        # Stop comparing after the last complete episode (later updates belong to the cut one).
    last_complete = [int(td["next", "done"][run].squeeze(-1).nonzero().max()) for run in range(2)]
    for tau in range(max(last_complete) + 1):
        step = macro[:, tau:tau + 1].clone()
        step.set(("collector", "mask"), torch.tensor([[tau <= last_complete[0]], [tau <= last_complete[1]]]))
        sgd_step(loss, V, step, alpha)
    torch.testing.assert_close(V.values, torch.tensor(expected, dtype=F64))


# ---------------------------------------------------------------------------------------------------
# Eligibility traces
# ---------------------------------------------------------------------------------------------------


def one_episode(n_runs, seed, task="random-walk-5", steps=400):
    """A trajectory whose every run holds exactly one complete episode (padding masked out)."""
    env = make_env(task, batch_size=[n_runs], seed=seed)
    td = env.rollout(steps, RandomPolicy(env.action_spec), break_when_any_done=False, break_when_all_done=True)
    done = td["next", "done"].squeeze(-1)
    td.set(("collector", "mask"), (done.long().cumsum(-1) - done.long()) == 0)
    return td


@pytest.mark.parametrize("lam", [0.0, 0.5, 0.9, 1.0])
def test_accumulating_traces_with_fixed_values_sum_to_the_offline_lambda_return_update(lam):
    """§12.2: over an episode, Σ_t α δ_t e_t with V held fixed equals Σ_t α (G^λ_t − V(S_t)) ∇V(S_t)."""
    td = one_episode(3, seed=9)
    init = torch.rand(3, 7, dtype=F64, generator=torch.Generator().manual_seed(9))
    alpha, gamma = 0.1, 0.95
    offline = VTable(7, batch_shape=[3], init=init)
    sgd_step(TDPredictionLoss(offline, gamma=gamma, lmbda=lam), offline, td.clone(), alpha)

    V = VTable(7, batch_shape=[3], init=init)
    updater = EligibilityTraceUpdater(V, gamma=gamma, lmbda=lam, alpha=alpha)
    total = torch.zeros(3, 7, dtype=F64)
    valid = td["collector", "mask"]
    for t in range(td.shape[1]):
        step = td[:, t]
        value = V(step.select("observation"))["state_value"].squeeze(-1)
        next_value = V.values.gather(1, step["next", "observation"].unsqueeze(-1)).squeeze(-1)
        delta = td_errors(step["next", "reward"].squeeze(-1), value.detach(), next_value,
                          step["next", "terminated"].squeeze(-1), gamma)
        updater.accumulate(value)
        total += alpha * torch.where(valid[:, t], delta, 0.0).unsqueeze(-1) * updater.traces["table"]
    torch.testing.assert_close(init + total, offline.values)


def test_lambda_one_is_every_visit_monte_carlo():
    td = one_episode(4, seed=11)
    init = torch.rand(4, 7, dtype=F64, generator=torch.Generator().manual_seed(11))
    by_td, by_mc = VTable(7, batch_shape=[4], init=init), VTable(7, batch_shape=[4], init=init)
    sgd_step(TDPredictionLoss(by_td, gamma=0.9, lmbda=1.0), by_td, td.clone(), 0.1)
    sgd_step(MCPredictionLoss(by_mc, gamma=0.9, first_visit=False), by_mc, td.clone(), 0.1)
    torch.testing.assert_close(by_td.values, by_mc.values)


def online_lambda_return(x, rewards, gamma, lam, alpha, w0):
    """The online λ-return algorithm by its definition (van Seijen & Sutton 2014; S&B §12.4, eq. 12.10).

    x: [T+1, d] features of S_0..S_T (x_T = 0: terminal); rewards [T]. For each horizon h = 1..T redo all
    updates t < h from the episode's start w_0 with the truncated λ-returns G^λ_{t:h}, whose n-step
    returns bootstrap with the weights of their time, v(S_{t+n}, w_{t+n-1}). Returns [w_0, w_1, ..., w_T].
    """
    T = len(rewards)
    W = [w0.clone()]

    def n_step(t, n, h):
        G = sum(gamma ** i * rewards[t + i] for i in range(n))
        if t + n < T:
            G += gamma ** n * (W[t + n - 1] @ x[t + n])
        return G

    for h in range(1, T + 1):
        w = w0.clone()
        for t in range(h):
            N = h - t
            G = sum((1 - lam) * lam ** (n - 1) * n_step(t, n, h) for n in range(1, N)) + lam ** (N - 1) * n_step(t, N, h)
            w = w + alpha * (G - w @ x[t]) * x[t]
        W.append(w)
    return W


@pytest.mark.parametrize("lam,alpha", [(0.0, 0.3), (0.6, 0.2), (0.9, 0.5), (1.0, 0.1)])
def test_true_online_td_lambda_equals_the_online_lambda_return_algorithm(lam, alpha):
    generator = torch.Generator().manual_seed(12)
    T, d, gamma = 9, 4, 0.9
    x = torch.randn(T + 1, d, dtype=F64, generator=generator)
    x[T] = 0.0
    rewards = torch.randn(T, dtype=F64, generator=generator).tolist()
    head = LinearV(1, d, seed=3)
    w0 = head.weight.detach()[0].clone()
    expected = online_lambda_return(x, rewards, gamma, lam, alpha, w0)

    updater = TrueOnlineTDLambda(head, gamma=gamma, lmbda=lam, alpha=alpha)
    for t in range(T):
        step = TensorDict(observation=x[t].reshape(1, d), batch_size=[1])
        value = head(step)["state_value"].squeeze(-1)
        terminal = t == T - 1
        next_value = torch.zeros(1, dtype=F64) if terminal else (head.weight.detach() @ x[t + 1]).reshape(1)
        delta = td_errors(torch.tensor([rewards[t]], dtype=F64), value.detach(), next_value,
                          torch.tensor([terminal]), gamma)
        updater.step(value, delta, next_value)
        torch.testing.assert_close(head.weight.detach()[0], expected[t + 1], atol=1e-6, rtol=0)


def test_true_online_with_per_run_hyperparameters_and_two_parameters():
    """Runs batched with their own λ and α, and a head with weight and bias (eᵀx over both), equal
    separate runs of the single-vector algorithm with features [x, 1]."""
    generator = torch.Generator().manual_seed(13)
    T, d, gamma = 7, 3, 0.95
    lambdas, alphas = torch.tensor([0.3, 0.8, 1.0]), torch.tensor([0.2, 0.1, 0.4])
    x = torch.randn(T + 1, d, dtype=F64, generator=generator)
    x[T] = 0.0
    rewards = torch.randn(T, dtype=F64, generator=generator)
    head = LinearV(3, d, bias=True, seed=4)
    w0 = torch.cat([head.weight.detach(), head.bias.detach().unsqueeze(-1)], -1)  # [3, d+1]
    updater = TrueOnlineTDLambda(head, gamma=gamma, lmbda=lambdas, alpha=alphas)
    for t in range(T):
        step = TensorDict(observation=x[t].expand(3, d), batch_size=[3])
        value = head(step)["state_value"].squeeze(-1)
        terminal = t == T - 1
        with torch.no_grad():
            next_value = torch.zeros(3, dtype=F64) if terminal else head(TensorDict(observation=x[t + 1].expand(3, d), batch_size=[3]))["state_value"].squeeze(-1)
        delta = td_errors(rewards[t].expand(3), value.detach(), next_value, torch.tensor([terminal] * 3), gamma)
        updater.step(value, delta, next_value)
    features = torch.cat([x, torch.ones(T + 1, 1, dtype=F64)], -1)
    features[T] = 0.0
    for run in range(3):
        expected = online_lambda_return(features, rewards.tolist(), gamma, float(lambdas[run]), float(alphas[run]), w0[run])[-1]
        got = torch.cat([head.weight.detach()[run], head.bias.detach()[run:run + 1]])
        torch.testing.assert_close(got, expected, atol=1e-6, rtol=0)


def test_dutch_trace_with_per_run_alpha_matches_the_functional_one():
    from components.functional import dutch_trace

    V = VTable(5, batch_shape=[2], dtype=F64)
    updater = EligibilityTraceUpdater(V, gamma=0.9, lmbda=0.8, trace="dutch", alpha=torch.tensor([0.1, 0.5]))
    states = [[1, 2], [1, 1], [3, 1]]
    reference = torch.zeros(2, 5, dtype=F64)
    for s in states:
        value = V(TensorDict(observation=torch.tensor(s), batch_size=[2]))["state_value"]
        updater.accumulate(value)
        x = torch.nn.functional.one_hot(torch.tensor(s), 5).double()
        reference = torch.stack([dutch_trace(reference[i], x[i], 0.9, 0.8, a, feature_dims=1) for i, a in enumerate((0.1, 0.5))])
    torch.testing.assert_close(updater.traces["table"], reference)


def test_replacing_traces_reset_and_cut():
    V = VTable(4, batch_shape=[2], dtype=F64)
    updater = EligibilityTraceUpdater(V, gamma=1.0, lmbda=0.5, trace="replacing", alpha=1.0)
    for s in ([1, 2], [1, 3], [1, 3]):
        updater.accumulate(V(TensorDict(observation=torch.tensor(s), batch_size=[2]))["state_value"])
    assert updater.traces["table"].tolist() == [[0, 1, 0, 0], [0, 0, 0.25, 1]]
    updater.apply(torch.tensor([2.0, -1.0]))  # θ ← θ + α δ e
    assert V.values.tolist() == [[0, 2, 0, 0], [0, 0, -0.25, -1]]
    updater.cut(torch.tensor([False, True]))
    assert updater.traces["table"].tolist() == [[0, 1, 0, 0], [0, 0, 0, 0]]
    updater.reset()
    assert updater.traces["table"].abs().sum() == 0
    accumulating = EligibilityTraceUpdater(V, gamma=1.0, lmbda=0.5, alpha=1.0)
    for s in ([1, 2], [1, 2]):
        accumulating.accumulate(V(TensorDict(observation=torch.tensor(s), batch_size=[2]))["state_value"])
    assert accumulating.traces["table"].tolist() == [[0, 1.5, 0, 0], [0, 0, 1.5, 0]]
    assert set(accumulating.state_dict()["traces"]) == {"table"}


def test_trace_updater_errors_name_the_parameters():
    class Shared(nn.Module):
        def __init__(self):
            super().__init__()
            self.table = nn.Parameter(torch.zeros(3, 5))
            self.scale = nn.Parameter(torch.ones(()))

    with pytest.raises(ValueError, match="'scale'"):
        EligibilityTraceUpdater(Shared(), gamma=1.0, lmbda=0.5)
    with pytest.raises(ValueError, match="'b'.*'a'"):
        EligibilityTraceUpdater({"a": nn.Parameter(torch.zeros(3, 5)), "b": nn.Parameter(torch.zeros(4, 5))}, 1.0, 0.5)
    with pytest.raises(ValueError, match="'frozen'"):
        EligibilityTraceUpdater({"frozen": torch.zeros(3, 5)}, 1.0, 0.5)
    with pytest.raises(ValueError, match="trace"):
        EligibilityTraceUpdater(VTable(5, batch_shape=[3]), 1.0, 0.5, trace="forward")
    with pytest.raises(ValueError, match="lmbda"):
        EligibilityTraceUpdater(VTable(5, batch_shape=[3]), 1.0, 1.5)
    with pytest.raises(ValueError, match="alpha"):
        EligibilityTraceUpdater(VTable(5, batch_shape=[3]), 1.0, 0.5, alpha=torch.ones(4))
    with pytest.raises(ValueError, match="lmbda"):  # would widen the runs [1, 3] to [2, 3]
        EligibilityTraceUpdater(VTable(5, batch_shape=[1, 3]), 1.0, torch.full((2, 1), 0.5), batch_dims=2)
    V = VTable(5, batch_shape=[3])
    updater = EligibilityTraceUpdater(V, 1.0, 0.5, alpha=1e38)
    with pytest.raises(ValueError, match="with grad"):
        updater.accumulate(V.values[:, 0])
    with pytest.raises(ValueError, match="td_error"):
        updater.apply(torch.zeros(2))
    updater.accumulate(V(TensorDict(observation=torch.tensor([1, 1, 1]), batch_size=[3]))["state_value"])
    with pytest.raises(FloatingPointError, match="'table'"):
        updater.apply(torch.full((3,), 1e38))
    with pytest.raises(ValueError, match="next_estimate"):
        TrueOnlineTDLambda(VTable(5, batch_shape=[3]), 1.0, 0.5).step(torch.zeros(3, requires_grad=True), torch.zeros(3))


# ---------------------------------------------------------------------------------------------------
# Reproduction: Sutton & Barto Example 6.2
# ---------------------------------------------------------------------------------------------------


def test_td_beats_constant_alpha_mc_on_the_random_walk_as_in_example_6_2(tmp_path):
    """After 100 episodes, averaged over 100 runs: TD(0) α=0.05 has a lower RMS error than the best MC α.

    ``python -m recipes td_prediction`` (the default, seed 0; every method and α learns from the same
    episodes of a run, so TD − MC differences are paired) measured, mean ± standard error over runs:
    TD α=0.05: 0.0362 ± 0.0014; MC α = 0.01, 0.02, 0.03, 0.04: 0.0963 ± 0.0025, 0.0869 ± 0.0045,
    0.1032 ± 0.0054, 0.1197 ± 0.0061. The best MC is α = 0.02, and the paired difference TD − MC(0.02)
    is −0.051 ± 0.0041. Seeds 1-3: TD 0.0348-0.0356, best MC (always α = 0.02) 0.079-0.088, differences
    −0.044 to −0.053 with standard errors 0.0036-0.0045. The margin asserted, 0.02, leaves the observed
    gap 0.03 = 7 standard errors of room: a failure means TD lost its advantage, not bad luck. The range
    checks are as wide (about ±7 standard errors around the measured means).
    """
    summary = run_recipe("td_prediction", ["--out", str(tmp_path), "--no-progress"])
    td_error = summary["final_rms_error"]["td"]["0.05"]
    mc_errors = summary["final_rms_error"]["mc"]
    best_mc = min(mc_errors.values())
    assert summary["episodes"] == 100 * 100 and summary["runs"] == 100
    assert td_error < best_mc - 0.02
    assert 0.025 < td_error < 0.05 and 0.06 < best_mc < 0.11
    assert min(mc_errors, key=mc_errors.get) == "0.02"


# ---------------------------------------------------------------------------------------------------
# Recipes: smoke runs on a tiny budget
# ---------------------------------------------------------------------------------------------------


def read_outputs(folder):
    summary = json.loads((folder / "summary.json").read_text())
    config = json.loads((folder / "config.json").read_text())
    with open(folder / "metrics.csv") as file:
        rows = list(csv.DictReader(file))
    return summary, config, rows


REQUIRED = {"recipe", "task", "seed", "env_steps", "episodes", "wall_time_s", "status"}


@pytest.mark.parametrize("argv,pictures", [
    (["--first-visit"], ["rms_error.png", "values.png"]),
    (["--no-first-visit", "--alpha", "0.05"], ["rms_error.png", "values.png"]),
    (["--task", "gridworld-4x3"], ["rms_error.png", "values.png"]),
])
def test_mc_prediction_recipe_smoke(tmp_path, argv, pictures):
    summary = run_recipe("mc_prediction", [*argv, "--episodes", "5", "--runs", "2", "--out", str(tmp_path), "--no-progress"])
    file_summary, config, rows = read_outputs(tmp_path)
    assert summary == file_summary and REQUIRED <= set(summary) and summary["status"] == "finished"
    assert summary["episodes"] == 10 and len(rows) == 5
    assert math.isfinite(summary["final_rms_error"])
    for picture in pictures:
        assert (tmp_path / picture).stat().st_size > 1000


def test_mc_prediction_refuses_a_task_without_terminating_episodes(tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_info:
        run_recipe("mc_prediction", ["--task", "double-bandit", "--out", str(tmp_path)])
    assert exit_info.value.code == 2 and "--task" in capsys.readouterr().err


@pytest.mark.parametrize("experiment,picture", [("td-vs-mc", "rms_error.png"), ("nstep", "nstep.png"),
                                                ("lambda", "lambda.png")])
def test_td_prediction_recipe_smoke(tmp_path, experiment, picture):
    summary = run_recipe("td_prediction", ["--experiment", experiment, "--episodes", "5", "--runs", "2",
                                           "--out", str(tmp_path), "--no-progress"])
    file_summary, config, rows = read_outputs(tmp_path)
    assert summary == file_summary and REQUIRED <= set(summary) and summary["status"] == "finished"
    assert config["experiment"] == experiment and rows
    assert (tmp_path / picture).stat().st_size > 1000
    assert "final_rms_error" in summary or "best" in summary
