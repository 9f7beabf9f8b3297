"""components.functional.sampling: inverse-CDF draws against the probabilities they are drawn from."""

from __future__ import annotations

import pytest
import torch

from components.functional import sample_categorical, sample_from_cdf, spawn_seeds


def frequencies(draws: torch.Tensor, k: int) -> torch.Tensor:
    return torch.bincount(draws.reshape(-1), minlength=k).double() / draws.numel()


@pytest.mark.parametrize("k", [4, 40])  # a broadcast comparison up to 16 entries, a binary search beyond
def test_draw_frequencies_match_per_row_probabilities(k):
    n = 40_000
    generator = torch.Generator().manual_seed(0)
    probabilities = torch.rand(k, generator=generator) ** 3  # uneven, some nearly zero
    probabilities[k // 2] = 0.0
    probabilities /= probabilities.sum()
    draws = sample_categorical(probabilities.expand(n, k), generator)
    assert draws.shape == (n,) and draws.dtype == torch.long
    p = probabilities.double()
    tolerance = 6 * (p * (1 - p) / n).sqrt() + 1e-12  # 6 binomial standard errors
    assert ((frequencies(draws, k) - p).abs() <= tolerance).all()
    assert not (draws == k // 2).any()


@pytest.mark.parametrize("k", [3, 30])
def test_a_shared_cdf_is_drawn_for_the_given_shape(k):
    n = 30_000
    probabilities = torch.arange(1, k + 1, dtype=torch.float64)
    probabilities /= probabilities.sum()
    draws = sample_from_cdf(probabilities.cumsum(-1), (100, n // 100), torch.Generator().manual_seed(1))
    assert draws.shape == (100, n // 100)
    tolerance = 6 * (probabilities * (1 - probabilities) / n).sqrt()
    assert ((frequencies(draws, k) - probabilities).abs() <= tolerance).all()


@pytest.mark.parametrize("k", [3, 30])
def test_a_total_below_one_never_lands_on_a_zero_probability_entry(k):
    """Round-off can leave a row's total a hair under 1; an unscaled uniform above it would pick the last
    entry even though its probability is 0 (here 1 draw in 10 000 would)."""
    probabilities = torch.zeros(k)
    probabilities[0], probabilities[1] = 0.25, 0.7499
    draws = sample_categorical(probabilities.expand(200_000, k), torch.Generator().manual_seed(2))
    assert set(draws.unique().tolist()) == {0, 1}


def test_the_same_generator_seed_gives_the_same_draws():
    probabilities = torch.softmax(torch.randn(500, 5), -1)
    first = sample_categorical(probabilities, torch.Generator().manual_seed(3))
    again = sample_categorical(probabilities, torch.Generator().manual_seed(3))
    other = sample_categorical(probabilities, torch.Generator().manual_seed(4))
    assert torch.equal(first, again) and not torch.equal(first, other)


def test_spawned_seeds_are_reproducible_prefix_stable_and_not_the_seed():
    seeds = spawn_seeds(7, 4)
    assert seeds == spawn_seeds(7, 4) and spawn_seeds(7, 2) == seeds[:2]
    assert len(set(seeds)) == 4 and 7 not in seeds and spawn_seeds(8, 1) != seeds[:1]
    assert all(0 <= s < 2**32 for s in seeds)
    assert spawn_seeds(-1, 1) == spawn_seeds(2**64 - 1, 1)  # negative seeds wrap instead of failing


def test_named_streams_differ_from_the_environments_and_from_each_other():
    env_seeds, actor, replay = spawn_seeds(7, 3), spawn_seeds(7, 3, "actor"), spawn_seeds(7, 3, "replay")
    assert actor == spawn_seeds(7, 3, "actor") and spawn_seeds(7, 1, "actor") == actor[:1]
    assert not set(actor) & set(env_seeds) and not set(actor) & set(replay) and not set(replay) & set(env_seeds)
    assert spawn_seeds(8, 1, "actor") != actor[:1]


@pytest.mark.parametrize("seed, n, error", [(1.5, 1, TypeError), (True, 1, TypeError), (0, -1, ValueError)])
def test_spawn_seeds_rejects_bad_input_by_name(seed, n, error):
    with pytest.raises(error, match="seed must be an int" if error is TypeError else "n must be"):
        spawn_seeds(seed, n)


@pytest.mark.parametrize("stream", ["", 3])
def test_spawn_seeds_rejects_a_bad_stream_name(stream):
    with pytest.raises(ValueError, match="stream must be None or a non-empty str"):
        spawn_seeds(0, 1, stream)
