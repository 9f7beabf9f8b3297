"""The policy-gradient weights (components.functional.policy_gradient) against loops, identities and TorchRL.

The random trajectories hold terminations and truncations in the middle and the three ways a trajectory
can end (cut while running, truncated, terminated); the next value of a terminated step is NaN, which
the library must ignore.
"""

from __future__ import annotations

import math
import zlib

import pytest
import torch
from random_data import random_flags
from torchrl.objectives.value.functional import generalized_advantage_estimate

from components.functional import (
    discounted_returns,
    episode_discounts,
    generalized_advantage_estimates,
    generalized_advantage_estimates_unchecked,
    lambda_returns,
    normalize_advantages,
    td_errors,
)

GAMMAS = [0.0, 0.5, 0.9, 1.0]
LAMBDAS = [0.0, 0.3, 0.95, 1.0]
SHAPES = [((3,), 1), ((3,), 8), ((2, 3), 25)]
SHAPE_IDS = [f"B{list(batch)}-T{T}" for batch, T in SHAPES]


def seed_of(*parameters) -> int:
    return zlib.crc32(repr(parameters).encode())


def random_trajectory(batch_shape, T, seed, consistent=False, nan_at_terminal=True):
    """rewards, values, next_values, terminated, done of shape [*batch_shape, T] (at least 3 rows).

    ``consistent``: ``next_values[t] == values[t+1]`` inside every episode, as in a rollout (the next
    value of a truncated step or of the trajectory's last step is free).
    """
    generator = torch.Generator().manual_seed(seed)
    shape = (*batch_shape, T)

    def normal():
        return torch.randn(shape, generator=generator, dtype=torch.float64)

    done, terminated = random_flags(shape, generator)
    rewards, values, next_values = normal(), normal(), normal()
    if consistent:
        following = torch.cat([values[..., 1:], next_values[..., -1:]], dim=-1)
        next_values = torch.where(done, next_values, following)
    if nan_at_terminal:
        next_values = torch.where(terminated, torch.tensor(math.nan, dtype=torch.float64), next_values)
    return rewards, values, next_values, terminated, done


def loop_gae(rewards, values, next_values, terminated, done, gamma, lambdas):
    """Â_t = Σ_k (Π_{j<k} γ λ_{t+j}) δ_{t+k} over t's episode, each δ from its definition; one row at a time."""
    shape = rewards.shape
    T = shape[-1]
    out = []
    for r, v, nv, term, d, lam in zip(*(x.reshape(-1, T).tolist() for x in
                                       (rewards, values, next_values, terminated, done, lambdas))):
        deltas = [r[t] + (0.0 if term[t] else gamma * nv[t]) - v[t] for t in range(T)]
        row = []
        for t in range(T):
            total, weight, k = 0.0, 1.0, t
            while True:
                total += weight * deltas[k]
                if d[k] or term[k] or k == T - 1:
                    break
                weight *= gamma * lam[k]
                k += 1
            row.append(total)
        out.append(row)
    return torch.tensor(out, dtype=torch.float64).reshape(shape)


# ---------------------------------------------------------------------------------------------------
# GAE against the loop
# ---------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("batch_shape, T", SHAPES, ids=SHAPE_IDS)
@pytest.mark.parametrize("lmbda", LAMBDAS)
@pytest.mark.parametrize("gamma", GAMMAS)
def test_gae_matches_loop(gamma, lmbda, batch_shape, T):
    data = random_trajectory(batch_shape, T, seed_of("gae", gamma, lmbda, batch_shape, T))
    actual = generalized_advantage_estimates(*data, gamma, lmbda)
    expected = loop_gae(*data, gamma, torch.full_like(data[0], lmbda))
    assert torch.isfinite(actual).all()  # the NaN next values of terminated steps never leak
    torch.testing.assert_close(actual, expected)


@pytest.mark.parametrize("batch_shape, T", SHAPES, ids=SHAPE_IDS)
def test_gae_with_one_lambda_per_step_matches_loop(batch_shape, T):
    data = random_trajectory(batch_shape, T, seed_of("gae-per-step", batch_shape, T))
    lambdas = torch.rand(data[0].shape, generator=torch.Generator().manual_seed(T), dtype=torch.float64)
    lambdas.view(-1)[::4] = 0.0
    actual = generalized_advantage_estimates(*data, 0.9, lambdas)
    torch.testing.assert_close(actual, loop_gae(*data, 0.9, lambdas))


def test_done_cuts_the_sum_and_truncation_bootstraps_by_hand():
    # One row, T = 3: step 0 truncated (bootstraps from 10), step 1 terminated (no bootstrap), step 2 cut.
    rewards = torch.tensor([[1.0, 2.0, 3.0]])
    values = torch.tensor([[0.5, 0.25, 4.0]])
    next_values = torch.tensor([[10.0, math.nan, 7.0]])
    terminated = torch.tensor([[False, True, False]])
    done = torch.tensor([[True, True, False]])
    gamma, lmbda = 0.5, 0.5
    actual = generalized_advantage_estimates(rewards, values, next_values, terminated, done, gamma, lmbda)
    expected = torch.tensor([[1 + 0.5 * 10 - 0.5, 2 - 0.25, 3 + 0.5 * 7 - 4]])
    torch.testing.assert_close(actual, expected)
    # Without the done flags the sums run on: step 0 then collects (γλ) δ_1.
    continued = generalized_advantage_estimates(rewards, values, torch.tensor([[0.25, 1.0, 7.0]]),
                                                torch.zeros_like(done), torch.zeros_like(done), gamma, lmbda)
    delta = torch.tensor([1 + 0.125 - 0.5, 2 + 0.5 - 0.25, 3 + 3.5 - 4])
    torch.testing.assert_close(continued[0, 1], delta[1] + 0.25 * delta[2])
    torch.testing.assert_close(continued[0, 0], delta[0] + 0.25 * delta[1] + 0.0625 * delta[2])


def test_a_terminated_step_counts_as_done():
    rewards, values, next_values, terminated, done = random_trajectory((3,), 25, 13)
    assert (terminated & done).any()
    expected = generalized_advantage_estimates(rewards, values, next_values, terminated, done, 0.9, 0.8)
    actual = generalized_advantage_estimates(rewards, values, next_values, terminated, done & ~terminated, 0.9, 0.8)
    torch.testing.assert_close(actual, expected)


# ---------------------------------------------------------------------------------------------------
# Identities: λ-return minus the value; λ = 1 Monte-Carlo; λ = 0 TD error
# ---------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("batch_shape, T", SHAPES, ids=SHAPE_IDS)
@pytest.mark.parametrize("lmbda", LAMBDAS)
@pytest.mark.parametrize("gamma", GAMMAS)
def test_gae_is_lambda_return_minus_value(gamma, lmbda, batch_shape, T):
    rewards, values, next_values, terminated, done = data = random_trajectory(
        batch_shape, T, seed_of("gae-lambda", gamma, lmbda, batch_shape, T), consistent=True)
    expected = lambda_returns(rewards, next_values, terminated, done, gamma, lmbda) - values
    torch.testing.assert_close(generalized_advantage_estimates(*data, gamma, lmbda), expected)


def test_gae_is_lambda_return_minus_value_with_one_lambda_per_step():
    rewards, values, next_values, terminated, done = data = random_trajectory((4,), 30, 7, consistent=True)
    lambdas = torch.rand(rewards.shape, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    expected = lambda_returns(rewards, next_values, terminated, done, 0.95, lambdas) - values
    torch.testing.assert_close(generalized_advantage_estimates(*data, 0.95, lambdas), expected)


@pytest.mark.parametrize("gamma", GAMMAS)
def test_gae_with_lambda_one_is_monte_carlo_return_minus_value(gamma):
    rewards, values, next_values, terminated, done = data = random_trajectory((2, 3), 25, 11, consistent=True)
    expected = discounted_returns(rewards, done, gamma, next_values, terminated) - values
    torch.testing.assert_close(generalized_advantage_estimates(*data, gamma, 1.0), expected)


@pytest.mark.parametrize("gamma", GAMMAS)
def test_gae_with_lambda_zero_is_td_error(gamma):
    rewards, values, next_values, terminated, done = data = random_trajectory((2, 3), 25, 12)
    expected = td_errors(rewards, values, next_values, terminated, gamma)
    torch.testing.assert_close(generalized_advantage_estimates(*data, gamma, 0.0), expected)


# ---------------------------------------------------------------------------------------------------
# TorchRL
# ---------------------------------------------------------------------------------------------------


def torchrl_gae(rewards, values, next_values, terminated, done, gamma, lmbda):
    """TorchRL's GAE on the kit's [*B, T] tensors (it wants [*B, T, 1] and time_dim=-2)."""
    advantage, value_target = generalized_advantage_estimate(
        gamma, lmbda, values[..., None], next_values[..., None], rewards[..., None], done[..., None],
        terminated[..., None], time_dim=-2)
    return advantage.squeeze(-1), value_target.squeeze(-1)


@pytest.mark.parametrize("batch_shape, T", SHAPES, ids=SHAPE_IDS)
@pytest.mark.parametrize("lmbda", [0.0, 0.875, 1.0])
@pytest.mark.parametrize("gamma", [0.5, 0.75, 1.0])
def test_gae_equals_torchrl(gamma, lmbda, batch_shape, T):
    # TorchRL multiplies the next value by (1 - terminated), so a NaN there would poison it: finite values.
    # Its done must include the terminations (its λ-sum is cut by done only), as the kit's done does here.
    # γ and λ are exact in float32: TorchRL rounds γ and γλ to float32 (next test).
    rewards, values, next_values, terminated, done = random_trajectory(
        batch_shape, T, seed_of("torchrl", gamma, lmbda, batch_shape, T), nan_at_terminal=False)
    done = done | terminated
    advantage, value_target = torchrl_gae(rewards, values, next_values, terminated, done, gamma, lmbda)
    actual = generalized_advantage_estimates(rewards, values, next_values, terminated, done, gamma, lmbda)
    torch.testing.assert_close(actual, advantage, atol=1e-12, rtol=0)
    torch.testing.assert_close(actual + values, value_target, atol=1e-12, rtol=0)


def test_torchrl_rounds_gamma_to_float32_on_float64_data():
    # TorchRL forms γ (1 - terminated) and γλ (1 - done) from int flags: float32 tensors even for float64
    # data. With γ = 0.99 its float64 advantages match the kit's computed with float32(γ), float32(γλ).
    rewards, values, next_values, terminated, done = random_trajectory((2, 3), 40, 3, nan_at_terminal=False)
    done = done | terminated
    gamma, lmbda = 0.99, 0.9
    advantage, _ = torchrl_gae(rewards, values, next_values, terminated, done, gamma, lmbda)
    exact = generalized_advantage_estimates(rewards, values, next_values, terminated, done, gamma, lmbda)
    assert (exact - advantage).abs().max() > 1e-9  # the rounding shows
    gamma32 = torch.tensor(gamma, dtype=torch.float32).item()
    gamma_lambda32 = torch.tensor(gamma * lmbda, dtype=torch.float32).item()
    rounded = generalized_advantage_estimates(rewards, values, next_values, terminated, done, gamma32,
                                              gamma_lambda32 / gamma32)
    torch.testing.assert_close(rounded, advantage, atol=1e-12, rtol=0)


def test_kernel_traces_in_one_graph():
    rewards, values, next_values, terminated, done = random_trajectory((3,), 8, 5)
    compiled = torch.compile(generalized_advantage_estimates_unchecked, backend="eager", fullgraph=True)
    expected = generalized_advantage_estimates(rewards, values, next_values, terminated, done, 0.9, 0.8)
    torch.testing.assert_close(compiled(rewards, values, next_values, terminated, done | terminated, 0.9, 0.8),
                               expected)


def test_dtypes_are_kept():
    rewards, values, next_values, terminated, done = (
        x.float() if x.is_floating_point() else x for x in random_trajectory((3,), 8, 6))
    assert generalized_advantage_estimates(rewards, values, next_values, terminated, done, 0.9, 0.8).dtype == torch.float32
    widened = generalized_advantage_estimates(rewards, values.double(), next_values, terminated, done, 0.9, 0.8)
    assert widened.dtype == torch.float64


# ---------------------------------------------------------------------------------------------------
# The episodic γ^t
# ---------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("gamma", GAMMAS)
@pytest.mark.parametrize("batch_shape, T", SHAPES, ids=SHAPE_IDS)
def test_episode_discounts_match_loop(batch_shape, T, gamma):
    *_, done = random_trajectory(batch_shape, T, seed_of("discounts", batch_shape, T))
    expected = []
    for row in done.reshape(-1, T).tolist():
        t, factors = 0, []
        for d in row:
            factors.append(gamma**t)
            t = 0 if d else t + 1
        expected.append(factors)
    expected = torch.tensor(expected, dtype=torch.get_default_dtype()).reshape(done.shape)
    torch.testing.assert_close(episode_discounts(done, gamma), expected)


def test_episode_discounts_by_hand():
    done = torch.tensor([False, False, True, True, False, False])
    torch.testing.assert_close(episode_discounts(done, 0.5), torch.tensor([1.0, 0.5, 0.25, 1.0, 1.0, 0.5]))
    torch.testing.assert_close(episode_discounts(done.int(), 0.0), torch.tensor([1.0, 0.0, 0.0, 1.0, 1.0, 0.0]))


# ---------------------------------------------------------------------------------------------------
# Normalisation
# ---------------------------------------------------------------------------------------------------


def test_normalize_advantages_has_mean_zero_and_std_one():
    advantages = 5.0 + 3.0 * torch.randn(4, 50, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    normalized = normalize_advantages(advantages)
    torch.testing.assert_close(normalized.mean(), torch.tensor(0.0, dtype=torch.float64), atol=1e-12, rtol=0)
    torch.testing.assert_close(normalized.std(), torch.tensor(1.0, dtype=torch.float64), atol=1e-7, rtol=0)
    # An affine map of the advantages with a positive scale does not change the result.
    torch.testing.assert_close(normalize_advantages(7.0 * advantages - 2.0), normalized, atol=1e-7, rtol=0)


def test_normalize_advantages_uses_only_valid_entries_and_zeroes_the_others():
    generator = torch.Generator().manual_seed(1)
    advantages = torch.randn(3, 20, generator=generator, dtype=torch.float64)
    mask = torch.rand(3, 20, generator=generator) < 0.6
    advantages[~mask] = 1e6  # padding: must not enter the mean or the std
    advantages[0, 0], mask[0, 0] = math.nan, False  # nor a NaN stored there
    normalized = normalize_advantages(advantages, mask)
    valid = advantages[mask]
    torch.testing.assert_close(normalized[mask], (valid - valid.mean()) / (valid.std() + 1e-8))
    assert (normalized[~mask] == 0).all()
    torch.testing.assert_close(normalized[mask].std(), torch.tensor(1.0, dtype=torch.float64), atol=1e-7, rtol=0)


@pytest.mark.parametrize(
    "kwargs, name",
    [
        (dict(advantages=torch.tensor([1.0])), "at least 2"),
        (dict(advantages=torch.tensor([1.0, 2.0]), mask=torch.tensor([True, False])), "at least 2"),
        (dict(advantages=torch.tensor([1.0, 2.0]), mask=torch.tensor([True])), "mask"),
        (dict(advantages=torch.tensor([1.0, math.inf, 2.0])), "advantages"),
        (dict(advantages=torch.tensor([1.0, 2.0]), eps=-1.0), "eps"),
    ],
)
def test_normalize_advantages_bad_inputs(kwargs, name):
    with pytest.raises(ValueError, match=name):
        normalize_advantages(**kwargs)


# ---------------------------------------------------------------------------------------------------
# Bad inputs
# ---------------------------------------------------------------------------------------------------


def gae_arguments(**changes):
    rewards, values, next_values, terminated, done = random_trajectory((3,), 8, 9)
    arguments = dict(rewards=rewards, values=values, next_values=next_values, terminated=terminated, done=done,
                     gamma=0.9, lmbda=0.8)
    arguments.update(changes)
    return arguments


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_rewards_and_values_are_refused(bad):
    arguments = gae_arguments()
    for name in ("rewards", "values"):
        broken = arguments[name].clone()
        broken[1, 3] = bad
        with pytest.raises(ValueError, match=f"^{name} must be finite"):
            generalized_advantage_estimates(**{**arguments, name: broken})


def test_non_finite_next_value_is_refused_only_where_it_is_read():
    arguments = gae_arguments()
    terminated, next_values = arguments["terminated"], arguments["next_values"].clone()
    read = (~terminated).nonzero()[0].tolist()
    next_values[tuple(read)] = math.nan
    with pytest.raises(ValueError, match="^next_values must be finite where they are read"):
        generalized_advantage_estimates(**{**arguments, "next_values": next_values})
    assert torch.isnan(arguments["next_values"][terminated]).all()  # the NaN stored at terminal states are fine
    assert torch.isfinite(generalized_advantage_estimates(**arguments)).all()


@pytest.mark.parametrize("name", ["values", "next_values", "terminated", "done"])
def test_mismatched_shapes_name_the_argument(name):
    arguments = gae_arguments()
    with pytest.raises(ValueError, match=f"^{name} has shape"):
        generalized_advantage_estimates(**{**arguments, name: arguments[name][..., :-1]})


def test_torchrl_shaped_input_gets_the_squeeze_hint():
    arguments = gae_arguments()
    with pytest.raises(ValueError, match="squeeze the last dim"):
        generalized_advantage_estimates(**{**arguments, "values": arguments["values"][..., None]})


@pytest.mark.parametrize("lmbda", [-0.1, 1.5, math.nan, "0.5x", torch.full((3, 8), 1.2), torch.full((3,), 0.5)])
def test_lambda_outside_the_unit_interval_is_refused(lmbda):
    with pytest.raises(ValueError, match="lmbda"):
        generalized_advantage_estimates(**gae_arguments(lmbda=lmbda))


@pytest.mark.parametrize("gamma", [-0.1, 1.01, math.nan])
def test_gamma_outside_the_unit_interval_is_refused(gamma):
    with pytest.raises(ValueError, match="gamma"):
        generalized_advantage_estimates(**gae_arguments(gamma=gamma))
    with pytest.raises(ValueError, match="gamma"):
        episode_discounts(torch.zeros(3, dtype=torch.bool), gamma)


def test_flags_must_be_zero_or_one():
    arguments = gae_arguments()
    with pytest.raises(ValueError, match="^done must be boolean"):
        generalized_advantage_estimates(**{**arguments, "done": arguments["done"].double() * 2})
    with pytest.raises(ValueError, match="^done must be boolean"):
        episode_discounts(torch.tensor([0, 2]), 0.9)
    with pytest.raises(ValueError, match="^done must have shape"):
        episode_discounts(torch.tensor(True), 0.9)
