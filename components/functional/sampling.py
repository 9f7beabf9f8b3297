"""Drawing from categorical distributions by inverse CDF, with a seeded generator; seeds for the generators.

One uniform ``u`` per draw, scaled by the row's total mass, picks the first index whose cumulative
probability exceeds it: ``index = #{j : cdf_j <= u}``. Because ``u < cdf[-1]`` the draw lands on an
index of positive probability even when round-off leaves the total a hair below 1: a zero-probability
entry is never drawn.

Used by the finite-MDP step for transitions and start states (:mod:`~components.functional.dynamics`), by
:class:`~components.modules.EpsilonGreedyActor` for its actions (:func:`sample_categorical`), and by
:class:`~components.loops.fused_control.FusedTabularControl` with uniforms it drew beforehand: no
data-dependent branch, so ``torch.compile`` traces it. Rows up to
16 entries are counted with one broadcast comparison, longer ones binary-searched
(``torch.searchsorted``); both give the same index.

Why not ``torch.multinomial``: for the many short rows of batched tabular agents (``[n_runs, A]``) it
draws through ``exponential_``, several times the cost of a uniform draw and a comparison
(:doc:`/benchmarks`); both give a sample of the same distribution.

:func:`spawn_seeds` gives a component the seed of its own random stream. Two ``torch.Generator`` objects
seeded with the same integer produce the same stream, so an environment seeded with ``seed`` and an actor
whose generator is ``torch.Generator().manual_seed(seed)`` would draw the same uniforms in lock step: a
start-state or card draw then copies an exploration coin flip. That biased an importance-sampling estimate
by 80 standard errors in this kit once. The environments therefore seed their generator with
``spawn_seeds(seed, 1)[0]``, never with ``seed`` itself; a generator made by the recipe (the actor's,
``torch.Generator().manual_seed(seed)``) then has a stream of its own. A recipe with more than one
generator of its own names them (``spawn_seeds(seed, 1, stream="replay")``), so that no two are seeded
with the same integer.
"""

from __future__ import annotations

import zlib

import numpy as np
import torch

__all__ = ["sample_from_cdf", "sample_categorical", "spawn_seeds"]

# Rows up to this length are counted with one broadcast comparison; longer ones are binary-searched.
_COMPARE_UP_TO = 16


def sample_from_cdf(cdf: torch.Tensor, shape: torch.Size | tuple | None = None,
                    generator: torch.Generator | None = None, uniform: torch.Tensor | None = None) -> torch.Tensor:
    """Indices drawn from cumulative distributions ``cdf`` (non-decreasing along the last dim).

    Args:
        cdf: ``[*shape, K]`` (one distribution per draw) or ``[K]`` (shared by all draws).
        shape: the shape of the draws; default ``cdf.shape[:-1]``.
        generator: the ``torch.Generator`` of the uniform draws (``None``: torch's global one).
        uniform: optional uniforms in [0, 1) of shape ``shape``, used instead of drawing them (a compiled
            loop draws its uniforms for many steps at once, outside the graph).

    Returns:
        int64 indices in ``[0, K - 1]`` of shape ``shape``.
    """
    shape = cdf.shape[:-1] if shape is None else torch.Size(shape)
    if uniform is None:
        uniform = torch.rand(shape + (1,), generator=generator, dtype=cdf.dtype, device=cdf.device)
    else:
        uniform = uniform.reshape(shape + (1,)).to(cdf.dtype)
    uniform = uniform * cdf[..., -1:]
    if cdf.shape[-1] <= _COMPARE_UP_TO:
        index = (cdf <= uniform).sum(-1)
    else:
        index = torch.searchsorted(cdf, uniform, right=True).squeeze(-1)
    return index.clamp_max(cdf.shape[-1] - 1)


def sample_categorical(probabilities: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
    """One index per row of ``probabilities`` ``[*B, K]`` (non-negative, summing to about 1): ``[*B]`` int64."""
    return sample_from_cdf(probabilities.cumsum(-1), generator=generator)


def spawn_seeds(seed: int, n: int, stream: str | None = None) -> list[int]:
    """``n`` 32-bit seeds derived from ``seed``, statistically independent of it and of each other.

    NumPy's ``SeedSequence`` hashes the seed, so the derived streams do not line up with a generator
    seeded with ``seed`` itself. Prefix-stable: the first seeds are the same for every ``n``, so copy 0 of
    a batch of environments sees the same episodes whatever the batch size.

    ``stream`` names a family of seeds: ``spawn_seeds(seed, n, "replay")`` hashes the name into the
    ``SeedSequence``'s spawn key, so its seeds are independent of ``spawn_seeds(seed, n)`` (the
    environments') and of every other name. A recipe with several generators of its own (the actor's,
    the replay sampler's) gives each a name instead of seeding them all with ``seed``.

    Args:
        seed: any int; a negative one is taken modulo ``2**64`` (``SeedSequence`` needs ``seed >= 0``).
        n: how many seeds, ``n >= 0``.
        stream: ``None`` (the environments' family) or a non-empty name.
    """
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)):
        raise TypeError(f"seed must be an int, got {type(seed).__name__}: {seed!r}")
    if n < 0:
        raise ValueError(f"n must be >= 0, got {n}")
    if stream is not None and (not isinstance(stream, str) or not stream):
        raise ValueError(f"stream must be None or a non-empty str, got {stream!r}")
    # crc32, not hash(): the same name must give the same seeds in every process.
    spawn_key = () if stream is None else (zlib.crc32(stream.encode()),)
    return [int(s) for s in np.random.SeedSequence(int(seed) % 2**64, spawn_key=spawn_key).generate_state(n)]
