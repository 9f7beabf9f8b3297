"""Feature math as tensor functions: row-major index arithmetic, tile coding and radial basis functions.

Sutton & Barto, 2nd ed., §9.5.4 (tile coding) and §9.5.5 (radial basis functions); the TensorDict modules
that compute them inside a value network are in :mod:`components.modules.features`.

Index order. Everything that turns per-dimension indices into one index is **row-major** (C order, the
last dimension varies fastest), as :func:`ravel_index` / :func:`unravel_index` and
``numpy.ravel_multi_index`` do: with sizes ``(n_0, ..., n_{d-1})`` the index of ``(k_0, ..., k_{d-1})``
is ``Σ_i k_i Π_{j>i} n_j``. The joint action table, the state cells and the RBF centre grid all follow it.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch

from components.checks import check_bounds, check_last_dim, check_positive_int, check_sizes

__all__ = ["ravel_index", "unravel_index", "cartesian_grid", "tile_offsets", "tile_coordinates", "tile_indices",
           "tile_coordinates_to_indices", "tile_features", "rbf_features"]


def ravel_index(indices: torch.Tensor, sizes: Sequence[int]) -> torch.Tensor:
    """One row-major index from per-dimension indices: ``Σ_i k_i Π_{j>i} n_j``.

    Args:
        indices: integer tensor ``[..., d]`` with ``0 <= indices[..., i] < sizes[i]`` (not checked).
        sizes: ``(n_0, ..., n_{d-1})``.

    Returns:
        int64 ``[...]``.
    """
    sizes = check_sizes(sizes, None, "sizes")
    check_last_dim(indices, len(sizes), "indices")
    strides = [math.prod(sizes[i + 1:]) for i in range(len(sizes))]
    return (indices.long() * torch.tensor(strides, dtype=torch.long, device=indices.device)).sum(-1)


def unravel_index(index: torch.Tensor, sizes: Sequence[int]) -> torch.Tensor:
    """The inverse of :func:`ravel_index`: int64 ``[..., d]`` per-dimension indices of a row-major index ``[...]``."""
    sizes = check_sizes(sizes, None, "sizes")
    return torch.stack(torch.unravel_index(index.long(), sizes), -1)


def cartesian_grid(values: Sequence[torch.Tensor]) -> torch.Tensor:
    """All combinations of per-dimension values, row-major: ``[Π n_i, d]``; row ``ravel_index(k)`` is
    ``(values[0][k_0], ..., values[d-1][k_{d-1}])``."""
    values = [torch.as_tensor(v).reshape(-1) for v in values]
    if not values or any(v.numel() == 0 for v in values):
        raise ValueError("cartesian_grid needs at least one dimension and at least one value per dimension")
    mesh = torch.meshgrid(*values, indexing="ij")
    return torch.stack([m.reshape(-1) for m in mesh], -1)


_HASH_PRIME = 2_147_483_647  # 2^31 − 1; every product below stays under 2^62, so int64 is exact
_HASH_MULTIPLIER = 1_000_003


def tile_offsets(num_tilings: int, d: int) -> torch.Tensor:
    """The asymmetric offsets of the tilings, in units of ``1 / num_tilings`` of a tile width.

    Tiling ``t`` is displaced by ``t · (1, 3, 5, ..., 2d − 1)`` fundamental units ``w / num_tilings``
    (taken modulo one tile), the displacement vector Sutton & Barto recommend (§9.5.4, after Miller and
    Glanz, 1996): uniform offsets ``t · (1, 1, ...)`` would align all tilings along the diagonal.
    Returns int64 ``[num_tilings, d]``.
    """
    t = torch.arange(check_positive_int(num_tilings, "num_tilings"))[:, None]
    odd = 2 * torch.arange(check_positive_int(d, "d")) + 1
    return (t * odd) % num_tilings


def tile_coordinates(x, low, high, num_tilings: int, sizes: tuple[int, ...]) -> torch.Tensor:
    """Integer tile coordinates ``[..., num_tilings, d]``, entry ``[t, i]`` in ``[0, tiles_per_dim_i]``."""
    low, high = low.to(x.device), high.to(x.device)
    scaled = ((x.double() - low) / (high - low)).clamp(0.0, 1.0)
    units = torch.tensor(sizes, dtype=torch.float64, device=x.device)
    q = torch.floor(scaled * units * num_tilings).long()  # position in 1/num_tilings tile units
    return torch.div(q[..., None, :] + tile_offsets(num_tilings, len(sizes)).to(x.device), num_tilings,
                     rounding_mode="floor")


def tile_indices(
    x: torch.Tensor,
    low,
    high,
    num_tilings: int = 8,
    tiles_per_dim: int | Sequence[int] = 8,
    size: int | None = None,
) -> torch.Tensor:
    """Active tile of every tiling: tile coding (Sutton & Barto, 2nd ed., §9.5.4), the idea of Sutton's tiles3.

    Each dimension's range ``[low_i, high_i]`` is cut into ``tiles_per_dim_i`` tiles of width ``w_i``;
    tiling ``t`` is that grid shifted by ``−offset[t, i] · w_i / num_tilings`` (:func:`tile_offsets`), so
    each tiling needs ``tiles_per_dim_i + 1`` tiles per dimension to cover the range. A point activates
    exactly one tile in each tiling. Observations are clipped to the range first. Computed in float64 and
    integers: ``q_i = floor(clip((x_i − low_i)/(high_i − low_i), 0, 1) · tiles_per_dim_i · num_tilings)``,
    coordinate ``c[t, i] = (q_i + offset[t, i]) // num_tilings``.

    Without hashing (``size=None``) the index is exact and collision-free:
    ``t · Π_i (tiles_per_dim_i + 1) + ravel_index(c[t], tiles_per_dim + 1)``, in
    ``[0, num_tilings · Π_i (tiles_per_dim_i + 1))``. With ``size`` the coordinates ``(t, c[t, 0], ...)``
    are hashed (a polynomial hash modulo the prime 2³¹ − 1, then modulo ``size``) into ``[0, size)``: memory
    no longer grows as ``tiles^d``, at the price of random collisions (unlike tiles3's index hash table,
    which hands out fresh indices until full, a stateless hash cannot be vectorised otherwise). Choose
    ``size`` several times the number of tiles actually visited.

    Args:
        x: observations ``[..., d]``.
        low, high: ranges ``[d]``.
        num_tilings: number of tilings ``n``; the book recommends a power of 2 with ``n >= 4 d``.
        tiles_per_dim: tiles across the range per dimension (tile width ``(high_i − low_i) / tiles_per_dim_i``).
        size: optional hash size.

    Returns:
        int64 ``[..., num_tilings]``, entry ``t`` the active feature of tiling ``t``.
    """
    low, high = check_bounds(low, high, "tile-coding ranges")
    num_tilings = check_positive_int(num_tilings, "num_tilings")
    sizes = check_sizes(tiles_per_dim, low.numel(), "tiles_per_dim")
    check_last_dim(x, low.numel(), "observation")
    if x.is_floating_point() and torch.isnan(x).any():
        raise ValueError("observation holds NaN; a NaN has no tile")
    coords = tile_coordinates(x, low, high, num_tilings, sizes)  # [..., n, d]
    return tile_coordinates_to_indices(coords, num_tilings, sizes, None if size is None else check_positive_int(size, "size"))


def tile_coordinates_to_indices(coords, num_tilings: int, sizes: tuple[int, ...], size: int | None) -> torch.Tensor:
    """Tile coordinates ``[..., n, d]`` -> the index of each tiling's tile ``[..., n]`` (exact or hashed)."""
    tiling = torch.arange(num_tilings, device=coords.device)
    if size is None:
        per_tiling = [n + 1 for n in sizes]
        return tiling * math.prod(per_tiling) + ravel_index(coords, per_tiling)
    h = tiling.expand(coords.shape[:-1])
    for i in range(len(sizes)):
        h = (h * _HASH_MULTIPLIER + coords[..., i]) % _HASH_PRIME
    return h % size


def tile_features(indices: torch.Tensor, n_features: int, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """The dense binary feature vector of active tile indices: ``[..., num_tilings]`` → ``[..., n_features]``.

    Entry ``j`` counts the tilings whose active tile is ``j`` (1 for each active tile; 2 or more only where
    hashing made two tilings collide), so ``features @ w == w[indices].sum(-1)`` always.
    """
    n_features = check_positive_int(n_features, "n_features")
    out = torch.zeros(*indices.shape[:-1], n_features, dtype=dtype, device=indices.device)
    return out.scatter_add_(-1, indices.long(), torch.ones(indices.shape, dtype=dtype, device=indices.device))


# =========================================================================== RBF: function
def rbf_features(x: torch.Tensor, centres: torch.Tensor, sigma) -> torch.Tensor:
    """Gaussian radial basis features (Sutton & Barto, 2nd ed., §9.5.5).

    ``features[..., k] = exp(−Σ_i (x_i − c_{k,i})² / (2 σ_i²))``: the book's ``exp(−‖s − c_k‖² / 2σ²)``
    with one width per dimension (a scalar ``sigma`` is the book's isotropic case).

    Args:
        x: ``[..., d]``.
        centres: ``[K, d]``.
        sigma: a positive number or ``[d]``.

    Returns:
        ``[..., K]`` in the dtype of ``x`` (float32 for integer input).
    """
    check_last_dim(centres, x.shape[-1] if x.ndim else 1, "centres")
    dtype = x.dtype if x.is_floating_point() else torch.float32
    sigma = torch.as_tensor(sigma, dtype=dtype, device=x.device)
    if not (sigma > 0).all():
        raise ValueError(f"sigma must be positive, got {sigma.tolist()}")
    diff = (x.to(dtype)[..., None, :] - centres.to(device=x.device, dtype=dtype)) / sigma
    return torch.exp(-0.5 * diff.square().sum(-1))
