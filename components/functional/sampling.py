"""Drawing from categorical distributions by inverse CDF, with a seeded generator.

One uniform ``u`` per draw, scaled by the row's total mass, picks the first index whose cumulative
probability exceeds it: ``index = #{j : cdf_j <= u}``. Because ``u < cdf[-1]`` the draw lands on an
index of positive probability even when round-off leaves the total a hair below 1: a zero-probability
entry is never drawn.

Used by :class:`~components.envs.FiniteMDP` for its transitions and start states. Rows up to 16 entries
are counted with one broadcast comparison, longer ones binary-searched (``torch.searchsorted``); both
give the same index.
"""

from __future__ import annotations

import torch

__all__ = ["sample_from_cdf"]

# Rows up to this length are counted with one broadcast comparison; longer ones are binary-searched.
_COMPARE_UP_TO = 16


def sample_from_cdf(cdf: torch.Tensor, shape: torch.Size | tuple | None = None,
                    generator: torch.Generator | None = None) -> torch.Tensor:
    """Indices drawn from cumulative distributions ``cdf`` (non-decreasing along the last dim).

    Args:
        cdf: ``[*shape, K]`` (one distribution per draw) or ``[K]`` (shared by all draws).
        shape: the shape of the draws; default ``cdf.shape[:-1]``.
        generator: the ``torch.Generator`` of the uniform draws (``None``: torch's global one).

    Returns:
        int64 indices in ``[0, K - 1]`` of shape ``shape``.
    """
    shape = cdf.shape[:-1] if shape is None else torch.Size(shape)
    uniform = torch.rand(shape + (1,), generator=generator, dtype=cdf.dtype, device=cdf.device) * cdf[..., -1:]
    if cdf.shape[-1] <= _COMPARE_UP_TO:
        index = (cdf <= uniform).sum(-1)
    else:
        index = torch.searchsorted(cdf, uniform, right=True).squeeze(-1)
    return index.clamp_max(cdf.shape[-1] - 1)
