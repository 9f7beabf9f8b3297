"""Off-policy learning: the functional targets, the target policy and ActionValueLoss's corrected λ-returns.

* ``components/functional/off_policy.py`` against slow Python loops on random trajectories with
  terminations and truncations in the middle (NaN stored where a next state is terminal: it must be
  ignored), written in a *different* form from the library where one exists: the λ-return as Munos et
  al.'s sum of trace-weighted TD errors, not the backward recursion;
* identities: λ = 0 is Expected SARSA, π = μ makes IS and Retrace the on-policy return, tree backup with
  a greedy π is Watkins's Q(λ), which is the max-bootstrapped λ-return cut at the first exploratory
  action; and exact expectations over every action sequence of a small chain: importance sampling is
  unbiased, and ``Q^π`` is the fixed point of every correction;
* the loss: its keys, λ = 0 against the one-step Expected SARSA target, one SGD step on a QTable against the tabular update
  by hand, a linear head and an MLP, batched runs, gradients, masks and errors.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import zlib

import pytest
import torch
from random_data import random_flags
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn

from components.functional import (
    discounted_returns,
    expected_sarsa_targets,
    expected_values,
    greedy_probabilities,
    lambda_returns,
    n_step_returns,
    td_targets,
)
from components.functional.importance import log_importance_ratios
from components.functional.off_policy import (
    CORRECTIONS,
    off_policy_lambda_returns,
    off_policy_n_step_sarsa_returns,
    off_policy_state_lambda_returns,
    off_policy_td_targets,
    trace_coefficients,
)
from components.functional import epsilon_greedy_probabilities
from components.modules import QTable
from components.modules.target_policy import TargetPolicy
from components.objectives import ActionValueLoss

GAMMAS = [0.0, 0.6, 1.0]
LAMBDAS = [0.0, 0.5, 1.0]
SHAPES = [((3,), 1), ((3,), 9), ((2, 2), 25)]
SHAPE_IDS = [f"B{list(batch)}-T{T}" for batch, T in SHAPES]
N_ACTIONS = 3
NAN = float("nan")


def seed_of(*parameters) -> int:
    return zlib.crc32(repr(parameters).encode())


# ---------------------------------------------------------------------------------------------------
# Random data (inconsistent values: every input independent)
# ---------------------------------------------------------------------------------------------------


@dataclasses.dataclass
class Data:
    rewards: torch.Tensor
    values: torch.Tensor  # V(s_t) or Q(s_t, a_t)
    next_values: torch.Tensor  # NaN where terminated
    terminated: torch.Tensor
    done: torch.Tensor
    ratios: torch.Tensor  # ρ_t, some 0, some > 1
    next_ratios: torch.Tensor  # NaN where terminated
    coefficients: torch.Tensor  # c_t, some 0, some > 1
    next_q_values: torch.Tensor  # [*B, T, A], NaN where terminated
    next_probabilities: torch.Tensor


def random_data(batch_shape, T, seed) -> Data:
    generator = torch.Generator().manual_seed(seed)
    shape = (*batch_shape, T)

    def normal(*size):
        return torch.randn(size, generator=generator, dtype=torch.float64)

    def nonnegative():
        x = 2 * torch.rand(shape, generator=generator, dtype=torch.float64)
        x.view(-1)[::4] = 0.0
        return x

    done, terminated = random_flags(shape, generator)
    nan = torch.tensor(NAN, dtype=torch.float64)
    return Data(
        rewards=normal(*shape),
        values=normal(*shape),
        next_values=torch.where(terminated, nan, normal(*shape)),
        terminated=terminated,
        done=done,
        ratios=nonnegative(),
        next_ratios=torch.where(terminated, nan, nonnegative()),
        coefficients=nonnegative(),
        next_q_values=torch.where(terminated[..., None], nan, normal(*shape, N_ACTIONS)),
        next_probabilities=torch.softmax(2 * normal(*shape, N_ACTIONS), -1),
    )


def rows(x):
    return x.reshape(-1, x.shape[-1]).tolist()


def loop_over_batch(row_function, shape, *tensors):
    per_row = [row_function(*row) for row in zip(*(rows(tensor) for tensor in tensors))]
    return torch.tensor(per_row, dtype=torch.float64).reshape(shape)


def episode_end(t, done, terminated):
    end = t
    while not (done[end] or terminated[end]) and end < len(done) - 1:
        end += 1
    return end


# ---------------------------------------------------------------------------------------------------
# Slow references
# ---------------------------------------------------------------------------------------------------


def loop_off_policy_td_target(r, v, term, rho, gamma):
    return rho * (r if term else r + gamma * v)


def loop_n_step_sarsa(t, n, rewards, next_values, next_ratios, terminated, done, gamma, expected):
    """G_{t:t+n} as an explicit sum; the weight as the book's product over the actions a_{t+1}, ..."""
    last = min(t + n - 1, episode_end(t, done, terminated))
    total = sum(gamma ** (k - t) * rewards[k] for k in range(t, last + 1))
    if not terminated[last]:
        total += gamma ** (last - t + 1) * next_values[last]
    weight = 1.0
    for k in range(t, last):  # a_{k+1}, followed inside the sum
        weight *= next_ratios[k]
    if not terminated[last] and not expected:  # a_{last+1}, bootstrapped from
        weight *= next_ratios[last]
    return total, weight


def loop_off_policy_lambda(t, rewards, q_taken, next_expected, coefficients, terminated, done, gamma):
    """Munos et al.'s form: G_t = Q_t + Σ_{k=t}^{e} γ^{k-t} (c_{t+1} ⋯ c_k) δ_k, δ_k = r_k + γ V̄_{k+1} − Q_k."""
    end = episode_end(t, done, terminated)
    total, trace = q_taken[t], 1.0
    for k in range(t, end + 1):
        if k > t:
            trace *= gamma * coefficients[k]
        bootstrap = 0.0 if terminated[k] else next_expected[k]
        total += trace * (rewards[k] + gamma * bootstrap - q_taken[k])
    return total


def loop_state_lambda_recursive(rewards, values, next_values, ratios, terminated, done, gamma, lmbda):
    """S&B eq. 12.22 written literally, one step at a time from the end."""
    T = len(rewards)
    out = [0.0] * T
    for t in reversed(range(T)):
        bootstrap = 0.0 if terminated[t] else next_values[t]
        continuation = bootstrap if episode_end(t, done, terminated) == t else out[t + 1]
        out[t] = ratios[t] * (rewards[t] + gamma * ((1 - lmbda) * bootstrap + lmbda * continuation)) \
            + (1 - ratios[t]) * values[t]
    return out


# ---------------------------------------------------------------------------------------------------
# Functional vs loops
# ---------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("batch_shape, T", SHAPES, ids=SHAPE_IDS)
@pytest.mark.parametrize("gamma", GAMMAS)
def test_off_policy_td_targets_match_loop(gamma, batch_shape, T):
    d = random_data(batch_shape, T, seed_of("td", gamma, batch_shape, T))
    actual = off_policy_td_targets(d.rewards, d.next_values, d.terminated, d.ratios, gamma)

    def row(r, v, term, rho):
        return [loop_off_policy_td_target(*x, gamma) for x in zip(r, v, term, rho)]

    torch.testing.assert_close(actual, loop_over_batch(row, d.rewards.shape, d.rewards, d.next_values,
                                                       d.terminated, d.ratios))
    assert (actual[d.ratios == 0] == 0).all()  # π never takes a_t: the lecture's target is 0


@pytest.mark.parametrize("expected", [False, True], ids=["sampled", "expected"])
@pytest.mark.parametrize("batch_shape, T", SHAPES, ids=SHAPE_IDS)
@pytest.mark.parametrize("n", [1, 2, 4, 30])
@pytest.mark.parametrize("gamma", GAMMAS)
def test_off_policy_n_step_sarsa_matches_loop(gamma, n, batch_shape, T, expected):
    d = random_data(batch_shape, T, seed_of("n-step", gamma, n, batch_shape, T, expected))
    returns, weights = off_policy_n_step_sarsa_returns(d.rewards, d.next_values, d.next_ratios, d.terminated,
                                                       d.done, gamma, n, expected=expected)

    def row(r, v, rho, term, done):
        return [loop_n_step_sarsa(t, n, r, v, rho, term, done, gamma, expected) for t in range(T)]

    reference = loop_over_batch(row, (*d.rewards.shape, 2), d.rewards, d.next_values, d.next_ratios,
                                d.terminated, d.done)
    torch.testing.assert_close(returns, reference[..., 0])
    torch.testing.assert_close(weights, reference[..., 1])


@pytest.mark.parametrize("batch_shape, T", SHAPES, ids=SHAPE_IDS)
@pytest.mark.parametrize("gamma", GAMMAS)
def test_off_policy_lambda_returns_match_the_sum_of_trace_weighted_td_errors(gamma, batch_shape, T):
    d = random_data(batch_shape, T, seed_of("lambda", gamma, batch_shape, T))
    next_expected = expected_values(d.next_q_values, d.next_probabilities)  # NaN where terminated
    actual = off_policy_lambda_returns(d.rewards, d.values, next_expected, d.coefficients, d.terminated,
                                       d.done, gamma)

    def row(r, q, v, c, term, done):
        return [loop_off_policy_lambda(t, r, q, v, c, term, done, gamma) for t in range(T)]

    expected = loop_over_batch(row, d.rewards.shape, d.rewards, d.values, next_expected, d.coefficients,
                               d.terminated, d.done)
    torch.testing.assert_close(actual, expected)
    assert not actual.isnan().any()


@pytest.mark.parametrize("batch_shape, T", SHAPES, ids=SHAPE_IDS)
@pytest.mark.parametrize("lmbda", LAMBDAS)
@pytest.mark.parametrize("gamma", GAMMAS)
def test_off_policy_state_lambda_returns_match_the_books_recursion(gamma, lmbda, batch_shape, T):
    d = random_data(batch_shape, T, seed_of("state", gamma, lmbda, batch_shape, T))
    actual = off_policy_state_lambda_returns(d.rewards, d.values, d.next_values, d.ratios, d.terminated, d.done,
                                             gamma, lmbda)

    def row(r, v, nv, rho, term, done):
        return loop_state_lambda_recursive(r, v, nv, rho, term, done, gamma, lmbda)

    expected = loop_over_batch(row, d.rewards.shape, d.rewards, d.values, d.next_values, d.ratios,
                               d.terminated, d.done)
    torch.testing.assert_close(actual, expected)


@pytest.mark.parametrize("lmbda", [0.0, 0.7, 1.0])
@pytest.mark.parametrize("gamma", [0.5, 1.0])
def test_state_lambda_return_with_a_fixed_value_function_is_the_sum_of_weighted_td_errors(gamma, lmbda):
    """S&B eq. 12.24, exact when V is one fixed function: next_values[t] = values[t+1] inside an episode."""
    d = random_data((3,), 25, seed_of("state-sum", gamma, lmbda))
    values, next_values = d.values, d.next_values.clone()
    ends = d.done | d.terminated
    inside = ~ends[:, :-1]
    next_values[:, :-1] = torch.where(inside, values[:, 1:], next_values[:, :-1])
    actual = off_policy_state_lambda_returns(d.rewards, values, next_values, d.ratios, d.terminated, d.done,
                                             gamma, lmbda)

    def row(r, v, nv, rho, term, done):
        out = []
        for t in range(len(r)):
            total, weight = v[t], 1.0
            for k in range(t, episode_end(t, done, term) + 1):
                weight *= rho[k] * ((gamma * lmbda) if k > t else 1.0)
                total += weight * (r[k] + (0.0 if term[k] else gamma * nv[k]) - v[k])
            out.append(total)
        return out

    torch.testing.assert_close(actual, loop_over_batch(row, d.rewards.shape, d.rewards, values, next_values,
                                                       d.ratios, d.terminated, d.done))


# ---------------------------------------------------------------------------------------------------
# Trace coefficients
# ---------------------------------------------------------------------------------------------------


def random_policy_pair(shape, seed):
    """π(a_t|s_t) (some 0) and μ(a_t|s_t) > 0 of the actions taken, and their log-ratios."""
    generator = torch.Generator().manual_seed(seed)
    target = torch.rand(shape, generator=generator, dtype=torch.float64)
    target.view(-1)[::5] = 0.0
    target.view(-1)[1::7] = 1.0
    behaviour = torch.rand(shape, generator=generator, dtype=torch.float64) * 0.95 + 0.05
    return target, behaviour, log_importance_ratios(target.log(), behaviour.log())


@pytest.mark.parametrize("lmbda", LAMBDAS)
def test_trace_coefficients_of_each_correction_match_their_formulas(lmbda):
    target, behaviour, log_ratios = random_policy_pair((4, 11), seed_of("c", lmbda))
    for t_prob, b_prob, correction_values in zip(target.view(-1).tolist(), behaviour.view(-1).tolist(),
                                           zip(*(trace_coefficients(correction, lmbda, target_probs=target,
                                                                    log_ratios=log_ratios).view(-1).tolist()
                                                 for correction in CORRECTIONS))):
        rho = t_prob / b_prob
        expected = {"is": lmbda * rho, "tree_backup": lmbda * t_prob, "retrace": lmbda * min(1.0, rho),
                    "q_lambda": lmbda * (1.0 if t_prob > 0 else 0.0)}
        for correction, value in zip(CORRECTIONS, correction_values):
            assert value == pytest.approx(expected[correction], rel=1e-12, abs=1e-15), correction
    # ratios and log-ratios give the same coefficients
    for correction in ("is", "retrace"):
        torch.testing.assert_close(trace_coefficients(correction, lmbda, ratios=log_ratios.exp()),
                                   trace_coefficients(correction, lmbda, log_ratios=log_ratios))


def test_retrace_coefficients_never_exceed_lambda_and_are_the_smallest_safe_choice():
    target, behaviour, log_ratios = random_policy_pair((50, 40), 7)
    log_ratios = log_ratios * 3  # ratios up to e^9: IS traces explode, Retrace's stay bounded
    for lmbda in (0.0, 0.3, 0.9, 1.0):
        retrace = trace_coefficients("retrace", lmbda, log_ratios=log_ratios)
        importance = trace_coefficients("is", lmbda, log_ratios=log_ratios)
        assert (retrace >= 0).all() and (retrace <= lmbda).all()
        assert (retrace <= importance).all()
        assert (importance > lmbda).any() or lmbda == 0.0  # the test data does exceed λ for IS
        assert (trace_coefficients("tree_backup", lmbda, target_probs=target) <= lmbda).all()
        q = trace_coefficients("q_lambda", lmbda, target_probs=target)
        assert ((q == 0) | (q == lmbda)).all()
    huge = torch.tensor([800.0, -800.0, float("-inf")])  # exp(800) overflows float64
    torch.testing.assert_close(trace_coefficients("retrace", 0.9, log_ratios=huge),
                               torch.tensor([0.9, 0.9 * math.exp(-800), 0.0]))


@pytest.mark.parametrize("lmbda", LAMBDAS)
def test_on_policy_importance_sampling_and_retrace_traces_are_lambda(lmbda):
    target, _, _ = random_policy_pair((3, 6), 1)
    target = target.clamp_min(0.1)
    log_ratios = log_importance_ratios(target.log(), target.log())  # π = μ
    for correction in ("is", "retrace"):
        torch.testing.assert_close(trace_coefficients(correction, lmbda, log_ratios=log_ratios),
                                   torch.full_like(target, lmbda))


def test_per_step_lambda_tensor():
    target, _, log_ratios = random_policy_pair((2, 5), 3)
    lambdas = torch.rand(2, 5, dtype=torch.float64)
    torch.testing.assert_close(trace_coefficients("retrace", lambdas, log_ratios=log_ratios),
                               lambdas * log_ratios.exp().clamp(max=1))


# ---------------------------------------------------------------------------------------------------
# Identities
# ---------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("batch_shape, T", SHAPES, ids=SHAPE_IDS)
@pytest.mark.parametrize("gamma", GAMMAS)
def test_one_step_identities(gamma, batch_shape, T):
    d = random_data(batch_shape, T, seed_of("identities", gamma, batch_shape, T))
    ones = torch.ones_like(d.rewards)
    # ρ = 1: the lecture's off-policy TD target is the TD(0) target.
    torch.testing.assert_close(off_policy_td_targets(d.rewards, d.next_values, d.terminated, ones, gamma),
                               td_targets(d.rewards, d.next_values, d.terminated, gamma))
    # λ = 0 (c = 0): every off-policy λ-return is the Expected SARSA target.
    next_expected = expected_values(d.next_q_values, d.next_probabilities)
    torch.testing.assert_close(
        off_policy_lambda_returns(d.rewards, d.values, next_expected, torch.zeros_like(ones), d.terminated,
                                  d.done, gamma),
        expected_sarsa_targets(d.rewards, d.next_q_values, d.next_probabilities, d.terminated, gamma))
    # λ = 0 of the state version: V + ρ (r + γV' − V), the book's error-weighted one-step update.
    torch.testing.assert_close(
        off_policy_state_lambda_returns(d.rewards, d.values, d.next_values, d.ratios, d.terminated, d.done,
                                        gamma, 0.0),
        d.values + d.ratios * (td_targets(d.rewards, d.next_values, d.terminated, gamma) - d.values))


@pytest.mark.parametrize("batch_shape, T", SHAPES, ids=SHAPE_IDS)
@pytest.mark.parametrize("lmbda", LAMBDAS)
@pytest.mark.parametrize("gamma", GAMMAS)
def test_unit_ratios_give_the_on_policy_returns(gamma, lmbda, batch_shape, T):
    d = random_data(batch_shape, T, seed_of("unit", gamma, lmbda, batch_shape, T))
    ones = torch.ones_like(d.rewards)
    torch.testing.assert_close(
        off_policy_state_lambda_returns(d.rewards, d.values, d.next_values, ones, d.terminated, d.done, gamma, lmbda),
        lambda_returns(d.rewards, d.next_values, d.terminated, d.done, gamma, lmbda))
    for n in (1, 3):
        returns, weights = off_policy_n_step_sarsa_returns(d.rewards, d.next_values, ones, d.terminated, d.done,
                                                           gamma, n)
        torch.testing.assert_close(returns, n_step_returns(d.rewards, d.next_values, d.terminated, d.done, gamma, n))
        torch.testing.assert_close(weights, ones)
    # n = 1: the weight is the ratio of the next action (1 before a termination, 1 for Expected SARSA)
    _, weights = off_policy_n_step_sarsa_returns(d.rewards, d.next_values, d.next_ratios, d.terminated, d.done,
                                                 gamma, 1)
    torch.testing.assert_close(weights, torch.where(d.terminated, 1.0, d.next_ratios))
    _, weights = off_policy_n_step_sarsa_returns(d.rewards, d.next_values, d.next_ratios, d.terminated, d.done,
                                                 gamma, 1, expected=True)
    torch.testing.assert_close(weights, ones)


# A tabular trajectory: consistent states (s_{t+1} of step t is the state of step t+1 inside an episode),
# one Q-table per batch row, actions of a behaviour policy μ.
S = 5


@dataclasses.dataclass
class Tabular:
    observation: torch.Tensor  # [*B, T]
    action: torch.Tensor
    next_observation: torch.Tensor
    next_action: torch.Tensor  # a_{t+1}; inside an episode the action of step t+1
    rewards: torch.Tensor
    terminated: torch.Tensor
    done: torch.Tensor
    q: torch.Tensor  # [*B, S, A]
    behaviour: torch.Tensor  # μ[*B, S, A]

    def values_of(self, observation, action=None):
        """Q(s, ·) [*B, T, A] or Q(s, a) [*B, T] from each row's table."""
        rows_q = self.q.reshape(-1, S, N_ACTIONS)
        flat = observation.reshape(rows_q.shape[0], -1)
        out = torch.stack([rows_q[i][flat[i]] for i in range(rows_q.shape[0])]).reshape(*observation.shape, N_ACTIONS)
        return out if action is None else out.gather(-1, action.unsqueeze(-1)).squeeze(-1)

    def behaviour_probs(self, observation):
        rows_mu = self.behaviour.reshape(-1, S, N_ACTIONS)
        flat = observation.reshape(rows_mu.shape[0], -1)
        return torch.stack([rows_mu[i][flat[i]] for i in range(rows_mu.shape[0])]).reshape(
            *observation.shape, N_ACTIONS)


def tabular_trajectory(batch_shape, T, seed, greedy_actions=False) -> Tabular:
    generator = torch.Generator().manual_seed(seed)
    shape = (*batch_shape, T)
    done, terminated = random_flags(shape, generator)
    q = torch.randn(*batch_shape, S, N_ACTIONS, generator=generator, dtype=torch.float64)
    behaviour = torch.softmax(torch.randn(*batch_shape, S, N_ACTIONS, generator=generator, dtype=torch.float64), -1)
    observation = torch.randint(S, shape, generator=generator)
    next_observation = torch.randint(S, shape, generator=generator)
    ends = done | terminated
    flat_obs, flat_next, flat_ends = observation.view(-1, T), next_observation.view(-1, T), ends.view(-1, T)
    for t in range(T - 1):
        flat_obs[:, t + 1] = torch.where(flat_ends[:, t], flat_obs[:, t + 1], flat_next[:, t])
    data = Tabular(observation, None, next_observation, None,
                   torch.randn(shape, generator=generator, dtype=torch.float64), terminated, done, q, behaviour)
    if greedy_actions:
        action = data.values_of(observation).argmax(-1)
        next_action = data.values_of(next_observation).argmax(-1)
    else:
        action = torch.multinomial(data.behaviour_probs(observation).reshape(-1, N_ACTIONS), 1,
                                   generator=generator).reshape(shape)
        next_action = torch.multinomial(data.behaviour_probs(next_observation).reshape(-1, N_ACTIONS), 1,
                                        generator=generator).reshape(shape)
    flat_action, flat_next_action = action.view(-1, T), next_action.view(-1, T)
    flat_next_action[:, :-1] = torch.where(flat_ends[:, :-1], flat_next_action[:, :-1], flat_action[:, 1:])
    data.action, data.next_action = action, next_action
    return data


@pytest.mark.parametrize("lmbda", LAMBDAS)
@pytest.mark.parametrize("gamma", GAMMAS)
def test_on_policy_c_lambda_with_sampled_bootstrap_is_sarsa_lambda(gamma, lmbda):
    """V̄ replaced by the sampled Q(s', a') and c = λ: the recursion is SARSA(λ)'s λ-return."""
    d = tabular_trajectory((3,), 25, seed_of("sarsa", gamma, lmbda))
    q_taken = d.values_of(d.observation, d.action)
    next_q_taken = d.values_of(d.next_observation, d.next_action)
    actual = off_policy_lambda_returns(d.rewards, q_taken, next_q_taken, torch.full_like(q_taken, lmbda),
                                       d.terminated, d.done, gamma)
    torch.testing.assert_close(actual, lambda_returns(d.rewards, next_q_taken, d.terminated, d.done, gamma, lmbda))


@pytest.mark.parametrize("lmbda", LAMBDAS)
@pytest.mark.parametrize("gamma", GAMMAS)
def test_tree_backup_with_a_greedy_target_is_watkins_q_lambda(gamma, lmbda):
    """Watkins's Q(λ) (S&B §12.10): the λ-return of max-bootstraps, cut at the first non-greedy action."""
    d = tabular_trajectory((3,), 30, seed_of("watkins", gamma, lmbda))
    q_taken = d.values_of(d.observation, d.action)
    next_q = d.values_of(d.next_observation)
    greedy_taken = greedy_probabilities(d.values_of(d.observation)).gather(-1, d.action.unsqueeze(-1)).squeeze(-1)
    next_max = expected_values(next_q, greedy_probabilities(next_q))
    tree_backup = off_policy_lambda_returns(d.rewards, q_taken, next_max,
                                            trace_coefficients("tree_backup", lmbda, target_probs=greedy_taken),
                                            d.terminated, d.done, gamma)
    watkins = off_policy_lambda_returns(d.rewards, q_taken, next_max,
                                        trace_coefficients("q_lambda", lmbda, target_probs=greedy_taken),
                                        d.terminated, d.done, gamma)
    torch.testing.assert_close(tree_backup, watkins)
    # The same return from lambda_returns: an exploratory a_{t+1} ends the "episode" after step t.
    exploratory_next = torch.zeros_like(d.done)
    exploratory_next[:, :-1] = greedy_taken[:, 1:] == 0
    assert exploratory_next.any() and not exploratory_next.all()
    torch.testing.assert_close(watkins, lambda_returns(d.rewards, next_q.amax(-1), d.terminated,
                                                       d.done | exploratory_next, gamma, lmbda))


@pytest.mark.parametrize("lmbda", LAMBDAS)
@pytest.mark.parametrize("gamma", GAMMAS)
def test_greedy_behaviour_makes_every_correction_the_on_policy_return(gamma, lmbda):
    """μ = π = greedy: every c is λ and V̄(s') = Q(s', a'), so all four are SARSA(λ) = Q-learning's λ-return."""
    d = tabular_trajectory((3,), 25, seed_of("greedy", gamma, lmbda), greedy_actions=True)
    q_taken = d.values_of(d.observation, d.action)
    next_q = d.values_of(d.next_observation)
    pi_taken = greedy_probabilities(d.values_of(d.observation)).gather(-1, d.action.unsqueeze(-1)).squeeze(-1)
    log_ratios = log_importance_ratios(pi_taken.log(), torch.zeros_like(pi_taken))  # μ(a|s) = 1
    next_max = next_q.amax(-1)
    on_policy = lambda_returns(d.rewards, next_max, d.terminated, d.done, gamma, lmbda)
    for correction in CORRECTIONS:
        c = trace_coefficients(correction, lmbda, target_probs=pi_taken, log_ratios=log_ratios)
        torch.testing.assert_close(off_policy_lambda_returns(d.rewards, q_taken, next_max, c, d.terminated, d.done,
                                                             gamma), on_policy)
    if lmbda == 1.0:
        torch.testing.assert_close(on_policy, discounted_returns(d.rewards, d.done, gamma, next_max, d.terminated))


# ---------------------------------------------------------------------------------------------------
# Exact expectations over every action sequence of a small chain
# ---------------------------------------------------------------------------------------------------

CHAIN_T = 4


def chain(seed, deterministic_target=False):
    """States s_t = t (actions do not move the agent), rewards R[t, a], π and μ per state; s_T = CHAIN_T."""
    generator = torch.Generator().manual_seed(seed)
    rewards = torch.randn(CHAIN_T, 2, generator=generator, dtype=torch.float64)
    q = torch.randn(CHAIN_T + 1, 2, generator=generator, dtype=torch.float64)
    pi = torch.softmax(torch.randn(CHAIN_T + 1, 2, generator=generator, dtype=torch.float64), -1)
    if deterministic_target:
        pi = torch.nn.functional.one_hot(torch.randint(2, (CHAIN_T + 1,), generator=generator), 2).double()
    mu = torch.softmax(torch.randn(CHAIN_T + 1, 2, generator=generator, dtype=torch.float64), -1)
    return rewards, q, pi, mu


def sequences(first_action, length):
    """All action sequences a_0 .. a_{length-1} with a_0 fixed, as a [N, length] tensor."""
    rest = list(itertools.product((0, 1), repeat=length - 1))
    return torch.tensor([(first_action, *r) for r in rest])


def chain_returns(rewards, q, pi, actions, c_of, gamma, terminated_at_end):
    """off_policy_lambda_returns on every sequence of the chain; c_of(t, a) gives the trace coefficients."""
    t_index = torch.arange(CHAIN_T)
    r = rewards[t_index, actions]
    q_taken = q[t_index, actions]
    next_expected = (pi[1:] * q[1:]).sum(-1).expand_as(r)
    c = c_of(t_index, actions)
    terminated = torch.zeros_like(r, dtype=torch.bool)
    terminated[:, -1] = terminated_at_end
    return off_policy_lambda_returns(r, q_taken, next_expected, c, terminated, terminated.clone(), gamma)


def probability_of(policy, actions, start=1):
    t_index = torch.arange(start, actions.shape[-1])
    return policy[t_index, actions[:, start:]].prod(-1)


@pytest.mark.parametrize("terminated_at_end", [False, True], ids=["cut", "terminated"])
@pytest.mark.parametrize("lmbda", [0.4, 1.0])
def test_importance_sampling_return_is_unbiased_for_the_on_policy_return(lmbda, terminated_at_end):
    rewards, q, pi, mu = chain(seed_of("unbiased", lmbda, terminated_at_end))
    gamma = 0.9
    for a0 in (0, 1):
        actions = sequences(a0, CHAIN_T)
        off = chain_returns(rewards, q, pi, actions, lambda t, a: lmbda * pi[t, a] / mu[t, a], gamma, terminated_at_end)
        on = chain_returns(rewards, q, pi, actions, lambda t, a: torch.full(a.shape, lmbda, dtype=torch.float64),
                           gamma, terminated_at_end)
        expected_off = (probability_of(mu, actions) * off[:, 0]).sum()
        expected_on = (probability_of(pi, actions) * on[:, 0]).sum()
        assert expected_off.item() == pytest.approx(expected_on.item(), rel=1e-10)
        # and the traces really mattered: a wrong index for c (c_t instead of c_{t+1}) would not be unbiased
        shifted = chain_returns(rewards, q, pi, actions,
                                lambda t, a: lmbda * torch.cat([(pi[t, a] / mu[t, a])[:, 1:], torch.ones(len(a), 1,
                                                                dtype=torch.float64)], 1), gamma, terminated_at_end)
        assert (probability_of(mu, actions) * shifted[:, 0]).sum().item() != pytest.approx(expected_on.item(), rel=1e-6)


@pytest.mark.parametrize("correction", CORRECTIONS)
def test_q_pi_is_the_fixed_point_of_every_correction(correction):
    """Munos et al. 2016: for any traces c, E_μ[G_t | s_t, a_t] = Q^π(s_t, a_t) when Q = Q^π."""
    rewards, q, pi, mu = chain(seed_of("fixed-point", correction), deterministic_target=(correction == "q_lambda"))
    gamma, lmbda = 0.8, 0.9
    q_pi = q.clone()  # Q^π of the chain, by backward DP from the bootstrap values at s_T
    for t in reversed(range(CHAIN_T)):
        q_pi[t] = rewards[t] + gamma * (pi[t + 1] * q_pi[t + 1]).sum()

    def c_of(t, a):
        return trace_coefficients(correction, lmbda, target_probs=pi[t, a], ratios=None if correction not in ("is", "retrace")
                                  else pi[t, a] / mu[t, a])

    for a0 in (0, 1):
        actions = sequences(a0, CHAIN_T)
        returns = chain_returns(rewards, q_pi, pi, actions, c_of, gamma, False)
        assert (probability_of(mu, actions) * returns[:, 0]).sum().item() == pytest.approx(q_pi[0, a0].item(), rel=1e-10)
        # with Q ≠ Q^π, tree backup and Retrace are biased for a one-sample target (not the fixed point)
        if correction in ("tree_backup", "retrace"):
            biased = chain_returns(rewards, q, pi, actions, c_of, gamma, False)
            on = chain_returns(rewards, q, pi, actions, lambda t, a: torch.full(a.shape, lmbda, dtype=torch.float64),
                               gamma, False)
            assert (probability_of(mu, actions) * biased[:, 0]).sum().item() != pytest.approx(
                (probability_of(pi, actions) * on[:, 0]).sum().item(), rel=1e-6)


@pytest.mark.parametrize("n", [1, 2, 3, 6])
def test_weighted_n_step_sarsa_return_is_unbiased(n):
    rewards, q, pi, mu = chain(seed_of("n-step-unbiased", n))
    gamma = 0.9
    for a0 in (0, 1):
        actions = sequences(a0, CHAIN_T + 1)  # a_0 .. a_T: a_T is the bootstrap action at the trajectory's end
        t_index = torch.arange(CHAIN_T)
        r = rewards[t_index, actions[:, :-1]]
        next_q = q[t_index + 1, actions[:, 1:]]
        next_ratios = (pi / mu)[t_index + 1, actions[:, 1:]]
        flags = torch.zeros_like(r, dtype=torch.bool)
        returns, weights = off_policy_n_step_sarsa_returns(r, next_q, next_ratios, flags, flags, gamma, n)
        on, _ = off_policy_n_step_sarsa_returns(r, next_q, torch.ones_like(r), flags, flags, gamma, n)
        off_mean = (probability_of(mu, actions) * weights[:, 0] * returns[:, 0]).sum()
        on_mean = (probability_of(pi, actions) * on[:, 0]).sum()
        assert off_mean.item() == pytest.approx(on_mean.item(), rel=1e-10)


@pytest.mark.parametrize("lmbda", [0.0, 0.5, 1.0])
def test_state_lambda_return_with_control_variates_is_unbiased(lmbda):
    rewards, q, pi, mu = chain(seed_of("state-unbiased", lmbda))
    v = q[:, 0]  # any fixed V
    gamma = 0.9
    actions = torch.tensor(list(itertools.product((0, 1), repeat=CHAIN_T)))  # a_0 too: ρ_0 enters
    t_index = torch.arange(CHAIN_T)
    r = rewards[t_index, actions]
    ratios = (pi / mu)[t_index, actions]
    values, next_values = v[:-1].expand_as(r), v[1:].expand_as(r)
    flags = torch.zeros_like(r, dtype=torch.bool)
    off = off_policy_state_lambda_returns(r, values, next_values, ratios, flags, flags, gamma, lmbda)
    on = lambda_returns(r, next_values, flags, flags, gamma, lmbda)
    off_mean = (probability_of(mu, actions, start=0) * off[:, 0]).sum()
    on_mean = (probability_of(pi, actions, start=0) * on[:, 0]).sum()
    assert off_mean.item() == pytest.approx(on_mean.item(), rel=1e-10)
    td = off_policy_td_targets(r, next_values, flags, ratios, gamma)  # the lecture's one-step target too
    assert (probability_of(mu, actions, start=0) * td[:, 0]).sum().item() == pytest.approx(
        (probability_of(pi, actions, start=0) * td_targets(r, next_values, flags, gamma)[:, 0]).sum().item(), rel=1e-10)


# ---------------------------------------------------------------------------------------------------
# Functional errors
# ---------------------------------------------------------------------------------------------------

_Z = torch.zeros(2, 3)
_F = torch.zeros(2, 3, dtype=torch.bool)


@pytest.mark.parametrize("message, call", [
    ("gamma", lambda: off_policy_td_targets(_Z, _Z, _F, _Z, 1.5)),
    ("ratios has shape", lambda: off_policy_td_targets(_Z, _Z, _F, torch.zeros(2, 4), 0.9)),
    ("ratios must be finite and >= 0", lambda: off_policy_td_targets(_Z, _Z, _F, -torch.ones(2, 3), 0.9)),
    ("n must be an integer", lambda: off_policy_n_step_sarsa_returns(_Z, _Z, _Z, _F, _F, 0.9, 0)),
    ("next_ratios must be finite", lambda: off_policy_n_step_sarsa_returns(_Z, _Z, _Z + NAN, _F, _F, 0.9, 2)),
    ("correction must be one of", lambda: trace_coefficients("vtrace", 0.9, ratios=_Z)),
    ("exactly one of ratios= or log_ratios=", lambda: trace_coefficients("retrace", 0.9)),
    ("exactly one of ratios= or log_ratios=", lambda: trace_coefficients("is", 0.9, ratios=_Z, log_ratios=_Z)),
    ("needs target_probs", lambda: trace_coefficients("tree_backup", 0.9, ratios=_Z)),
    ("target_probs must be probabilities", lambda: trace_coefficients("q_lambda", 0.9, target_probs=_Z + 2)),
    ("lmbda must lie in", lambda: trace_coefficients("retrace", 1.2, ratios=_Z)),
    ("lmbda as a tensor", lambda: trace_coefficients("retrace", torch.zeros(3), ratios=_Z)),
    ("log_ratios must be finite or", lambda: trace_coefficients("is", 0.9, log_ratios=_Z + NAN)),
    ("overflows", lambda: trace_coefficients("is", 0.9, log_ratios=_Z + 1e4)),
    ("coefficients must be finite", lambda: off_policy_lambda_returns(_Z, _Z, _Z, _Z - 1, _F, _F, 0.9)),
    ("next_expected_values has shape", lambda: off_policy_lambda_returns(_Z, _Z, torch.zeros(3), _Z, _F, _F, 0.9)),
    ("squeeze", lambda: off_policy_lambda_returns(_Z, _Z, _Z, _Z, _F, _F.unsqueeze(-1), 0.9)),
    ("lmbda must lie in", lambda: off_policy_state_lambda_returns(_Z, _Z, _Z, _Z + 1, _F, _F, 0.9, -0.1)),
    ("terminated must be boolean", lambda: off_policy_lambda_returns(_Z, _Z, _Z, _Z, _Z + 2, _F, 0.9)),
])
def test_bad_input_raises_value_error_naming_the_argument(message, call):
    with pytest.raises(ValueError, match=message):
        call()


def test_a_terminated_step_counts_as_done_even_if_done_is_false():
    d = random_data((3,), 25, 99)
    done_without_terminations = d.done & ~d.terminated
    assert (done_without_terminations != d.done).any()
    next_expected = expected_values(d.next_q_values, d.next_probabilities)
    for done in (d.done, done_without_terminations):
        results = [
            off_policy_lambda_returns(d.rewards, d.values, next_expected, d.coefficients, d.terminated, done, 0.9),
            off_policy_state_lambda_returns(d.rewards, d.values, d.next_values, d.ratios, d.terminated, done, 0.9, 0.7),
            *off_policy_n_step_sarsa_returns(d.rewards, d.next_values, d.next_ratios, d.terminated, done, 0.9, 4),
        ]
        if done is d.done:
            reference = results
        else:
            for actual, expected in zip(results, reference):
                torch.testing.assert_close(actual, expected)


def test_dtypes_are_promoted_and_empty_trajectories_pass():
    z32, z64 = torch.zeros(2, 3), torch.zeros(2, 3, dtype=torch.float64)
    assert off_policy_lambda_returns(z32, z32, z64, z32, _F, _F, 0.9).dtype == torch.float64
    assert off_policy_lambda_returns(z32, z32, z32, z32, _F, _F, 0.9).dtype == torch.float32
    empty = torch.zeros(2, 0)
    flags = torch.zeros(2, 0, dtype=torch.bool)
    assert off_policy_lambda_returns(empty, empty, empty, empty, flags, flags, 0.9).shape == (2, 0)
    assert off_policy_n_step_sarsa_returns(empty, empty, empty, flags, flags, 0.9, 3)[1].shape == (2, 0)


# ---------------------------------------------------------------------------------------------------
# TargetPolicy
# ---------------------------------------------------------------------------------------------------


def test_value_based_target_policies_match_their_formulas():
    q = torch.tensor([[[1.0, 3.0, 3.0], [0.5, -1.0, 0.0]], [[0.0, 0.0, 0.0], [2.0, 1.0, -2.0]]])  # ties included
    torch.testing.assert_close(TargetPolicy("greedy").probabilities(q), greedy_probabilities(q))
    assert TargetPolicy("greedy").probabilities(q)[0, 0].tolist() == [0.0, 0.5, 0.5]
    epsilon = torch.tensor([0.1, 0.5])  # one ε per run (leading dim)
    torch.testing.assert_close(TargetPolicy("epsilon_greedy", epsilon=epsilon).probabilities(q),
                               epsilon_greedy_probabilities(q, epsilon))
    soft = TargetPolicy("softmax", temperature=0.5).probabilities(q)
    torch.testing.assert_close(soft, (q / 0.5).exp() / (q / 0.5).exp().sum(-1, keepdim=True))
    cold = TargetPolicy("softmax", temperature=1e-3).probabilities(q)
    torch.testing.assert_close(cold, greedy_probabilities(q))
    policy = TargetPolicy("epsilon_greedy", epsilon=0.3)
    log_pi = policy.log_prob(torch.tensor([[1, 0], [2, 0]]), q)
    assert log_pi[0, 0].item() == pytest.approx(math.log(0.1 + 0.7 / 2))
    assert log_pi[0, 1].item() == pytest.approx(math.log(0.1 + 0.7))
    assert TargetPolicy("greedy").log_prob(torch.tensor([0]), q[0, :1])[0].item() == float("-inf")


def test_table_target_policy_reads_the_state_and_writes_its_key():
    table = torch.tensor([[0.2, 0.8], [1.0, 0.0], [0.5, 0.5]])
    policy = TargetPolicy("table", table=table)
    td = TensorDict({"observation": torch.tensor([[2, 0], [1, 1]])}, batch_size=[2, 2])
    policy(td)
    torch.testing.assert_close(td["target_action_probs"], table[td["observation"]])
    assert policy.in_keys == ["observation"] and policy.out_keys == ["target_action_probs"]
    assert policy.log_prob(torch.tensor([1, 1]), observation=torch.tensor([1, 0])).tolist() == [
        float("-inf"), pytest.approx(math.log(0.8))]
    per_run = torch.stack([table, table.flip(-1)])  # [runs, S, A]
    probs = TargetPolicy("table", table=per_run).probabilities(observation=torch.tensor([[0, 1], [0, 1]]))
    torch.testing.assert_close(probs, torch.stack([table[[0, 1]], table.flip(-1)[[0, 1]]]))
    q_td = TensorDict({"action_value": torch.zeros(2, 3)}, batch_size=[2])
    TargetPolicy("greedy", out_key="pi")(q_td)
    torch.testing.assert_close(q_td["pi"], torch.full((2, 3), 1 / 3))
    assert TargetPolicy("greedy").is_deterministic and not TargetPolicy("softmax", temperature=1).is_deterministic
    assert TargetPolicy("table", table=torch.eye(2)).is_deterministic and not policy.is_deterministic
    assert TargetPolicy("epsilon_greedy", epsilon=0.0).is_deterministic
    assert "table" in repr(policy)


@pytest.mark.parametrize("message, make", [
    ("family must be one of", lambda: TargetPolicy("boltzmann")),
    ("needs epsilon", lambda: TargetPolicy("epsilon_greedy")),
    ("temperature applies to family='softmax' only", lambda: TargetPolicy("greedy", temperature=1.0)),
    ("epsilon must", lambda: TargetPolicy("epsilon_greedy", epsilon=1.5)),
    ("temperature must be > 0", lambda: TargetPolicy("softmax", temperature=0.0)),
    ("needs table", lambda: TargetPolicy("table")),
    ("sums to 0.9", lambda: TargetPolicy("table", table=torch.tensor([[0.5, 0.5], [0.4, 0.5]]))),
    ("negative or non-finite", lambda: TargetPolicy("table", table=torch.tensor([[1.5, -0.5]]))),
    ("negative or non-finite", lambda: TargetPolicy("table", table=torch.tensor([[NAN, 1.0]]))),
    ("shape \\[S, A\\]", lambda: TargetPolicy("table", table=torch.tensor([0.5, 0.5]))),
    ("pass observation=", lambda: TargetPolicy("table", table=torch.eye(2)).probabilities(torch.zeros(2))),
    ("outside \\[0, 1\\]", lambda: TargetPolicy("table", table=torch.eye(2)).probabilities(observation=torch.tensor([2]))),
    ("integer state indices", lambda: TargetPolicy("table", table=torch.eye(2)).probabilities(observation=torch.zeros(1))),
    ("pass q_values=", lambda: TargetPolicy("greedy").probabilities()),
])
def test_target_policy_errors_are_clear(message, make):
    with pytest.raises(ValueError, match=message):
        make()


# ---------------------------------------------------------------------------------------------------
# ActionValueLoss with a correction
# ---------------------------------------------------------------------------------------------------

LOSS_S, LOSS_A = 4, 3


def loss_trajectory(n_runs=2, T=8, seed=0, mu_zero_at=None):
    """A consistent tabular trajectory [n_runs, T] from a random behaviour policy μ per state, with a
    termination and a truncation in the middle of every run."""
    g = torch.Generator().manual_seed(seed)
    mu = torch.softmax(torch.randn(n_runs, LOSS_S, LOSS_A, generator=g), -1)
    done = torch.zeros(n_runs, T, dtype=torch.bool)
    terminated = torch.zeros(n_runs, T, dtype=torch.bool)
    done[:, T // 3] = terminated[:, T // 3] = True
    done[:, 2 * T // 3] = True
    observation = torch.zeros(n_runs, T, dtype=torch.long)
    next_observation = torch.randint(LOSS_S, (n_runs, T), generator=g)
    action = torch.zeros(n_runs, T, dtype=torch.long)
    state = torch.randint(LOSS_S, (n_runs,), generator=g)
    for t in range(T):
        observation[:, t] = state
        action[:, t] = torch.multinomial(mu[torch.arange(n_runs), state], 1, generator=g).squeeze(-1)
        state = torch.where(done[:, t], torch.randint(LOSS_S, (n_runs,), generator=g), next_observation[:, t])
    log_mu = mu[torch.arange(n_runs)[:, None], observation, action].log()
    if mu_zero_at is not None:
        log_mu[mu_zero_at] = float("-inf")
    return TensorDict({
        "observation": observation,
        "action": action,
        "action_log_prob": log_mu,
        "next": TensorDict({
            "observation": next_observation,
            "reward": torch.randn(n_runs, T, 1, generator=g),
            "done": done.unsqueeze(-1),
            "terminated": terminated.unsqueeze(-1),
            "truncated": (done & ~terminated).unsqueeze(-1),
        }, batch_size=[n_runs, T]),
    }, batch_size=[n_runs, T])


def random_q_table(n_runs=2, seed=1, batch=True):
    g = torch.Generator().manual_seed(seed)
    init = torch.randn(n_runs, LOSS_S, LOSS_A, generator=g)
    return QTable(LOSS_S, LOSS_A, batch_shape=[n_runs] if batch else [], init=init if batch else init[0])


def hand_epsilon_greedy(row, epsilon):
    best = max(row)
    greedy = [a for a, v in enumerate(row) if v == best]
    return [epsilon / len(row) + ((1 - epsilon) / len(greedy) if a in greedy else 0.0) for a in range(len(row))]


def hand_updated_table(q, td, correction, epsilon, gamma, lmbda, alpha, mask=None):
    """The offline off-policy λ-return update Q(s_t, a_t) += α (G_t − Q(s_t, a_t)), in plain Python."""
    q = q.tolist()
    new = [[row[:] for row in table] for table in q]
    n_runs, T = td.batch_size
    for run in range(n_runs):
        s, a = td["observation"][run].tolist(), td["action"][run].tolist()
        s2 = td["next", "observation"][run].tolist()
        r = td["next", "reward"][run, :, 0].tolist()
        done, term = td["next", "done"][run, :, 0].tolist(), td["next", "terminated"][run, :, 0].tolist()
        mu = td["action_log_prob"][run].exp().tolist()
        table = q[run]

        def pi(state):
            return hand_epsilon_greedy(table[state], epsilon)

        returns = [0.0] * T
        for t in reversed(range(T)):
            bootstrap = 0.0 if term[t] else sum(p * v for p, v in zip(pi(s2[t]), table[s2[t]]))
            if t == T - 1 or done[t]:
                returns[t] = r[t] + gamma * bootstrap
                continue
            p_next, mu_next = pi(s[t + 1])[a[t + 1]], mu[t + 1]
            c = {"is": lmbda * p_next / mu_next, "retrace": lmbda * min(1.0, p_next / mu_next),
                 "tree_backup": lmbda * p_next, "q_lambda": lmbda * (p_next > 0)}[correction]
            returns[t] = r[t] + gamma * (bootstrap + c * (returns[t + 1] - table[s[t + 1]][a[t + 1]]))
        for t in range(T):
            if mask is None or mask[run][t]:
                new[run][s[t]][a[t]] += alpha * (returns[t] - table[s[t]][a[t]])
    return torch.tensor(new)


def sgd_step(module, loss, td, alpha):
    optimizer = torch.optim.SGD(module.parameters(), lr=alpha)
    optimizer.zero_grad()
    out = loss(td)
    out["loss_td"].backward()
    optimizer.step()
    return out


@pytest.mark.parametrize("correction", ["is", "tree_backup", "retrace"])
@pytest.mark.parametrize("lmbda", [0.0, 0.8, 1.0])
def test_one_sgd_step_on_a_q_table_is_the_offline_lambda_return_update(correction, lmbda):
    td = loss_trajectory(seed=seed_of("sgd", correction, lmbda))
    q_table = random_q_table()
    before = q_table.values.clone()
    loss = ActionValueLoss(q_table, bootstrap="expected_sarsa", target_policy=TargetPolicy("epsilon_greedy", epsilon=0.2), correction=correction,
                           gamma=0.9, lmbda=lmbda)
    sgd_step(q_table, loss, td, alpha=0.3)
    expected = hand_updated_table(before, td, correction, 0.2, 0.9, lmbda, 0.3)
    torch.testing.assert_close(q_table.values, expected, rtol=1e-5, atol=1e-5)


def test_one_sgd_step_of_watkins_q_lambda_with_an_update_mask():
    td = loss_trajectory(seed=5, T=10)
    q_table = random_q_table(seed=6)
    before = q_table.values.clone()
    mask = torch.rand(2, 10, generator=torch.Generator().manual_seed(0)) < 0.6
    td["update_mask"] = mask
    loss = ActionValueLoss(q_table, bootstrap="expected_sarsa", target_policy=TargetPolicy("greedy"), correction="q_lambda", gamma=0.95, lmbda=0.7)
    out = sgd_step(q_table, loss, td, alpha=0.5)
    expected = hand_updated_table(before, td, "q_lambda", 0.0, 0.95, 0.7, 0.5, mask=mask.tolist())
    torch.testing.assert_close(q_table.values, expected, rtol=1e-5, atol=1e-5)
    assert (out["td_error"][~mask] == 0).all() and (out["td_error"][mask] != 0).all()


@pytest.mark.parametrize("correction, policy", [
    (correction, policy) for correction in CORRECTIONS for policy in ("greedy", "epsilon_greedy", "softmax")
    if correction != "q_lambda" or policy == "greedy"  # Watkins's Q(λ) needs a deterministic target policy
])
def test_lambda_zero_is_td_control_expected_sarsa(correction, policy):
    target_policy = {"greedy": TargetPolicy("greedy"), "epsilon_greedy": TargetPolicy("epsilon_greedy", epsilon=0.3),
                     "softmax": TargetPolicy("softmax", temperature=0.7)}[policy]
    td = loss_trajectory(seed=seed_of("lambda0", correction, policy))
    q_table = random_q_table(seed=2)
    out = ActionValueLoss(q_table, bootstrap="expected_sarsa", target_policy=target_policy, correction=correction, gamma=0.8, lmbda=0.0)(td.clone())
    reference = ActionValueLoss(q_table, bootstrap="expected_sarsa", gamma=0.8, target_policy=target_policy)(td.clone())
    torch.testing.assert_close(out["td_error"], reference["td_error"])
    torch.testing.assert_close(out["loss_td"], reference["loss_td"])
    if policy == "greedy":
        q_learning = ActionValueLoss(q_table, bootstrap="q_learning", gamma=0.8)(td.clone())
        torch.testing.assert_close(out["loss_td"], q_learning["loss_td"])


def test_loss_contract_keys_shapes_and_reduction():
    td = loss_trajectory()
    q_table = random_q_table()
    loss = ActionValueLoss(q_table, bootstrap="expected_sarsa", target_policy=TargetPolicy("greedy"), correction="retrace", gamma=0.9, lmbda=0.9)
    out = loss(td)
    assert set(out.keys()) == {"loss_td", "td_error"}
    assert out["loss_td"].shape == () and out["td_error"].shape == (2, 8)
    assert out["loss_td"].requires_grad and not out["td_error"].requires_grad
    torch.testing.assert_close(td["td_error"], out["td_error"].abs())  # priority written into the input
    torch.testing.assert_close(out["loss_td"], 0.5 * out["td_error"].pow(2).sum())
    mean = ActionValueLoss(q_table, bootstrap="expected_sarsa", target_policy=TargetPolicy("greedy"), correction="retrace", gamma=0.9, lmbda=0.9, reduction="mean")(td.clone())
    torch.testing.assert_close(mean["loss_td"], out["loss_td"] / 16)
    returns = loss.targets(td)
    torch.testing.assert_close(out["td_error"], returns - q_table(td.clone())["action_value"].gather(
        -1, td["action"].unsqueeze(-1)).squeeze(-1).detach())
    loss.set_keys(priority="priority")
    loss(td)
    assert "priority" in td.keys()


def test_gradients_reach_only_the_updated_entries_and_targets_are_detached():
    td = loss_trajectory(T=10, seed=3)
    td["update_mask"] = torch.tensor([[True, False] * 5, [False, True] * 5])
    q_table = random_q_table(seed=4)
    out = ActionValueLoss(q_table, bootstrap="expected_sarsa", target_policy=TargetPolicy("epsilon_greedy", epsilon=0.1), correction="retrace",
                          gamma=0.9, lmbda=1.0)(td)
    out["loss_td"].backward()
    grad = q_table.table.grad
    expected = torch.zeros_like(grad)  # −(G − Q) summed at each updated (run, s_t, a_t), nothing else
    for run in range(2):
        for t in range(10):
            if td["update_mask"][run, t]:
                expected[run, td["observation"][run, t], td["action"][run, t]] -= out["td_error"][run, t]
    torch.testing.assert_close(grad, expected)


def test_batched_runs_are_independent():
    td = loss_trajectory(n_runs=3, seed=8)
    q_table = QTable(LOSS_S, LOSS_A, batch_shape=[3], init=torch.randn(3, LOSS_S, LOSS_A))
    policy = TargetPolicy("softmax", temperature=0.5)
    batched = ActionValueLoss(q_table, bootstrap="expected_sarsa", target_policy=policy, correction="is", gamma=0.9, lmbda=0.6)(td.clone())
    for run in range(3):
        single = QTable(LOSS_S, LOSS_A, batch_shape=[1], init=q_table.values[run:run + 1])
        alone = ActionValueLoss(single, bootstrap="expected_sarsa", target_policy=policy, correction="is", gamma=0.9, lmbda=0.6)(td[run:run + 1].clone())
        torch.testing.assert_close(batched["td_error"][run:run + 1], alone["td_error"])
    # changing run 2's rewards changes nothing in runs 0 and 1
    other = td.clone()
    other["next", "reward"][2] += 10
    changed = ActionValueLoss(q_table, bootstrap="expected_sarsa", target_policy=policy, correction="is", gamma=0.9, lmbda=0.6)(other)
    torch.testing.assert_close(changed["td_error"][:2], batched["td_error"][:2])
    assert not torch.allclose(changed["td_error"][2], batched["td_error"][2])


def one_hot_inputs(td):
    features = td.clone()
    features["observation"] = nn.functional.one_hot(td["observation"], LOSS_S).float()
    features["next", "observation"] = nn.functional.one_hot(td["next", "observation"], LOSS_S).float()
    return features


@pytest.mark.parametrize("correction", CORRECTIONS)
def test_a_linear_head_on_one_hot_features_is_the_table(correction):
    """Same loss, same update, for a linear head on one-hot features (S&B §9.3: tables are linear)."""
    td = loss_trajectory(seed=seed_of("linear", correction))
    table = random_q_table(batch=False, seed=9)  # one table shared by the two parallel envs
    linear = nn.Linear(LOSS_S, LOSS_A, bias=False)
    with torch.no_grad():
        linear.weight.copy_(table.values.T)
    head = TensorDictModule(linear, in_keys=["observation"], out_keys=["action_value"])
    policy = TargetPolicy("greedy")
    tabular_out = sgd_step(table, ActionValueLoss(table, bootstrap="expected_sarsa", target_policy=policy, correction=correction, gamma=0.9, lmbda=0.8),
                           td.clone(), 0.4)
    linear_out = sgd_step(head, ActionValueLoss(head, bootstrap="expected_sarsa", target_policy=policy, correction=correction, gamma=0.9, lmbda=0.8),
                          one_hot_inputs(td), 0.4)
    torch.testing.assert_close(linear_out["loss_td"], tabular_out["loss_td"])
    torch.testing.assert_close(linear_out["td_error"], tabular_out["td_error"])
    torch.testing.assert_close(linear.weight.detach().T, table.values)


def test_an_mlp_value_network_gets_the_semi_gradient_of_the_same_targets():
    torch.manual_seed(0)
    td = one_hot_inputs(loss_trajectory(seed=11))
    mlp = nn.Sequential(nn.Linear(LOSS_S, 16), nn.Tanh(), nn.Linear(16, LOSS_A))
    network = TensorDictModule(mlp, in_keys=["observation"], out_keys=["action_value"])
    policy = TargetPolicy("epsilon_greedy", epsilon=0.2)
    loss = ActionValueLoss(network, bootstrap="expected_sarsa", target_policy=policy, correction="retrace", gamma=0.9, lmbda=0.9)
    out = loss(td.clone())
    out["loss_td"].backward()
    grads = [p.grad.clone() for p in mlp.parameters()]
    # the same targets by hand from the functional layer, held fixed
    mlp.zero_grad()
    q = mlp(td["observation"])
    with torch.no_grad():
        next_q = mlp(td["next", "observation"])
        pi = policy.probabilities(q)
        log_ratios = log_importance_ratios(policy.log_prob(td["action"], q), td["action_log_prob"])
        targets = off_policy_lambda_returns(
            td["next", "reward"].squeeze(-1), q.gather(-1, td["action"].unsqueeze(-1)).squeeze(-1),
            expected_values(next_q, policy.probabilities(next_q)),
            trace_coefficients("retrace", 0.9, log_ratios=log_ratios),
            td["next", "terminated"].squeeze(-1), td["next", "done"].squeeze(-1), 0.9)
    assert pi.shape == q.shape
    q_taken = q.gather(-1, td["action"].unsqueeze(-1)).squeeze(-1)
    (0.5 * (targets - q_taken).pow(2)).sum().backward()
    for param, grad in zip(mlp.parameters(), grads):
        torch.testing.assert_close(param.grad, grad)
        assert grad.abs().sum() > 0


def test_on_policy_data_makes_importance_sampling_and_retrace_agree():
    """π = μ (the stored log μ is the target's own ε-greedy log π): ρ = 1, so c = λ for both."""
    td = loss_trajectory(seed=12)
    q_table = random_q_table(seed=13)
    policy = TargetPolicy("epsilon_greedy", epsilon=0.4)
    td["action_log_prob"] = policy.log_prob(td["action"], q_table(td.clone())["action_value"].detach())
    outs = {c: ActionValueLoss(q_table, bootstrap="expected_sarsa", target_policy=policy, correction=c, gamma=0.9, lmbda=0.7)(td.clone())["td_error"]
            for c in ("is", "retrace", "tree_backup")}
    torch.testing.assert_close(outs["is"], outs["retrace"])
    assert not torch.allclose(outs["is"], outs["tree_backup"])  # tree backup cuts traces even on-policy


def test_greedy_behaviour_makes_every_correction_sarsa_lambda():
    """μ = π = greedy: ρ = π(a|s) = 1, all four corrections give SARSA(λ)'s λ-return."""
    td = loss_trajectory(seed=14, T=12)
    q_table = random_q_table(seed=15)
    q_now = q_table(td.clone())["action_value"].detach()
    td["action"] = q_now.argmax(-1)  # the greedy action everywhere (random Q: no ties)
    td["action_log_prob"] = torch.zeros(2, 12)
    next_q = q_table(td["next"].clone())["action_value"].detach()
    on_policy = lambda_returns(td["next", "reward"].squeeze(-1), next_q.amax(-1), td["next", "terminated"].squeeze(-1),
                               td["next", "done"].squeeze(-1), 0.9, 0.8)
    for correction in CORRECTIONS:
        loss = ActionValueLoss(q_table, bootstrap="expected_sarsa", target_policy=TargetPolicy("greedy"), correction=correction, gamma=0.9, lmbda=0.8)
        torch.testing.assert_close(loss.targets(td.clone()), on_policy)


def test_tree_backup_with_greedy_target_equals_watkins_in_the_loss():
    td = loss_trajectory(seed=16, T=12)
    q_table = random_q_table(seed=17)
    outs = [ActionValueLoss(q_table, bootstrap="expected_sarsa", target_policy=TargetPolicy("greedy"), correction=c, gamma=0.9, lmbda=0.9)(td.clone())
            for c in ("tree_backup", "q_lambda")]
    torch.testing.assert_close(outs[0]["td_error"], outs[1]["td_error"])


def test_a_table_target_policy_evaluates_a_fixed_policy():
    td = loss_trajectory(seed=18)
    q_table = random_q_table(seed=19)
    table = torch.softmax(torch.randn(LOSS_S, LOSS_A), -1)
    loss = ActionValueLoss(q_table, bootstrap="expected_sarsa", target_policy=TargetPolicy("table", table=table), correction="retrace", gamma=0.9, lmbda=0.0)
    out = loss(td.clone())
    next_q = q_table(td["next"].clone())["action_value"].detach()
    expected = expected_sarsa_targets(td["next", "reward"].squeeze(-1), next_q, table[td["next", "observation"]],
                                      td["next", "terminated"].squeeze(-1), 0.9)
    q_taken = q_table(td.clone())["action_value"].detach().gather(-1, td["action"].unsqueeze(-1)).squeeze(-1)
    torch.testing.assert_close(out["td_error"], expected - q_taken)


def test_behaviour_probability_zero_is_reported_through_the_loss():
    td = loss_trajectory(seed=20, mu_zero_at=(1, 3))
    q_table = random_q_table()
    for correction in ("is", "retrace"):
        loss = ActionValueLoss(q_table, bootstrap="expected_sarsa", target_policy=TargetPolicy("epsilon_greedy", epsilon=0.1), correction=correction, lmbda=0.9)
        with pytest.raises(ValueError, match=r"behaviour probability 0.*\[1, 3\].*coverage"):
            loss(td.clone())
    # tree backup and Q(λ) never divide by μ: they need no action_log_prob at all
    del td["action_log_prob"]
    out = ActionValueLoss(q_table, bootstrap="expected_sarsa", target_policy=TargetPolicy("epsilon_greedy", epsilon=0.1), correction="tree_backup")(td.clone())
    assert torch.isfinite(out["loss_td"])
    with pytest.raises(KeyError, match="action_log_prob"):
        ActionValueLoss(q_table, bootstrap="expected_sarsa", target_policy=TargetPolicy("greedy"), correction="retrace")(td.clone())


@pytest.mark.parametrize("message, make", [
    ("correction must be one of", lambda q: ActionValueLoss(q, bootstrap="expected_sarsa", target_policy=TargetPolicy("greedy"), correction="vtrace")),
    ("gamma", lambda q: ActionValueLoss(q, bootstrap="expected_sarsa", target_policy=TargetPolicy("greedy"), correction="retrace", gamma=1.1)),
    ("lmbda", lambda q: ActionValueLoss(q, bootstrap="expected_sarsa", target_policy=TargetPolicy("greedy"), correction="retrace", lmbda=-0.5)),
    ("reduction", lambda q: ActionValueLoss(q, bootstrap="expected_sarsa", target_policy=TargetPolicy("greedy"), correction="retrace", reduction="max")),
    ("deterministic target policy", lambda q: ActionValueLoss(q, bootstrap="expected_sarsa", target_policy=TargetPolicy("epsilon_greedy", epsilon=0.1),
                                                              correction="q_lambda")),
    ("must be a components.modules.TargetPolicy", lambda q: ActionValueLoss(q, bootstrap="expected_sarsa", target_policy=greedy_probabilities)),
])
def test_loss_errors_name_the_argument(message, make):
    with pytest.raises(ValueError, match=message):
        make(random_q_table())


def test_loss_needs_a_time_dimension():
    td = loss_trajectory()[0, 0]
    with pytest.raises(ValueError, match="time dimension"):
        ActionValueLoss(random_q_table(), bootstrap="expected_sarsa", target_policy=TargetPolicy("greedy"), correction="retrace")(td)
