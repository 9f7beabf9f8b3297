"""Feature maps as TensorDict modules: tile coding, radial basis functions, one-hot; the linear Q-network over them.

Lecture notes 001 and 003, "approximate Q-learning with features": ``Q_w(s, a) = Σ_i w_i f_i(s, a)``
(Sutton & Barto, 2nd ed., §9.5). Each module reads ``observation`` and writes ``features`` by calling the
tensor function of :mod:`components.functional.features`:

* :class:`TileCoder` / :func:`~components.functional.tile_indices` -- tile coding (§9.5.4): ``num_tilings``
  offset grids, one active tile per tiling, as indices ``[..., num_tilings]`` or a binary feature vector;
  :class:`TileCoderGroups` -- several tile coders over subsets of the dimensions, one index space.
* :class:`RBFFeatures` / :func:`~components.functional.rbf_features` -- Gaussian radial basis functions (§9.5.5).
* :class:`OneHotFeatures` -- one-hot of an integer state: a linear head over it *is* a table (§9.3).
* :func:`linear_q_network` -- ``observation → features → Q(s, ·)``, a :class:`~components.modules.LinearQ`
  with one weight matrix per independent run over tile coding or RBF features.

TorchRL has no tile coding, RBF or one-hot feature modules; these are the kit's own.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase, TensorDictSequential, dispatch
from tensordict.utils import NestedKey

from components.checks import check_bounds, check_last_dim, check_positive_int, check_sizes
from components.functional.features import (cartesian_grid, rbf_features, tile_coordinates,
                                            tile_coordinates_to_indices, tile_features, tile_indices)
from components.modules.linear import LinearQ

__all__ = ["TileCoder", "TileCoderGroups", "RBFFeatures", "OneHotFeatures", "FEATURE_KINDS", "TILE_GROUPS",
           "tile_groups", "linear_q_network", "one_hot_q_network"]


class TileCoder(TensorDictModuleBase):
    """Tile-coding features as a TensorDict module (Sutton & Barto, 2nd ed., §9.5.4).

    Reads ``observation`` ``[..., d]`` and writes, depending on ``output``:

    * ``"features"`` (default): the binary vector ``features`` ``[..., n_features]`` (float32), exactly
      ``num_tilings`` ones (:func:`tile_features`), for a linear head ``Q(s, ·) = W x(s)``;
    * ``"indices"``: the sparse form ``tile_indices`` int64 ``[..., num_tilings]`` (:func:`tile_indices`),
      for a head that sums ``w[indices]`` (cheaper when ``n_features`` is large);
    * ``"both"``.

    With ``num_tilings = n`` tilings the value of a state is the sum of ``n`` weights, so the book's step
    size for tile coding is ``α = α₀ / n`` (e.g. ``0.1 / 8``), §9.5.4. The book's Mountain Car agent
    (Example 10.1) uses 8 tilings of 8 x 8 tiles: ``TileCoder(*observation_bounds(env), 8, 8)``.

    Args:
        low, high: ranges ``[d]``; observations outside are clipped to the range.
        num_tilings: tilings ``n`` (book: a power of 2, at least ``4 d``).
        tiles_per_dim: tiles across the range in each dimension.
        size: optional hash size (see :func:`tile_indices`); ``n_features`` is then ``size``.
        output: ``"features"``, ``"indices"`` or ``"both"``.
        in_key, features_key, indices_key: keys read and written.
        dtype: dtype of ``features``.

    Attributes:
        n_features: ``num_tilings · Π_i (tiles_per_dim_i + 1)`` without hashing, else ``size``.
    """

    OUTPUTS = ("features", "indices", "both")

    def __init__(
        self,
        low,
        high,
        num_tilings: int = 8,
        tiles_per_dim: int | Sequence[int] = 8,
        *,
        size: int | None = None,
        output: str = "features",
        in_key: NestedKey = "observation",
        features_key: NestedKey = "features",
        indices_key: NestedKey = "tile_indices",
        dtype: torch.dtype = torch.float32,
    ):
        super().__init__()
        low, high = check_bounds(low, high, "tile-coding ranges")
        self.register_buffer("low", low)
        self.register_buffer("high", high)
        self.num_tilings = check_positive_int(num_tilings, "num_tilings")
        self.tiles_per_dim = check_sizes(tiles_per_dim, low.numel(), "tiles_per_dim")
        self.size = None if size is None else check_positive_int(size, "size")
        if output not in self.OUTPUTS:
            raise ValueError(f"output must be one of {self.OUTPUTS}, got {output!r}")
        self.output = output
        self.dtype = dtype
        self.in_key, self.features_key, self.indices_key = in_key, features_key, indices_key
        self.in_keys = [in_key]
        self.out_keys = {"features": [features_key], "indices": [indices_key], "both": [features_key, indices_key]}[output]

    @property
    def n_features(self) -> int:
        if self.size is not None:
            return self.size
        return self.num_tilings * math.prod(n + 1 for n in self.tiles_per_dim)

    def indices(self, observation: torch.Tensor) -> torch.Tensor:
        """The active tiles ``[..., num_tilings]`` of observations ``[..., d]``."""
        return tile_indices(observation, self.low, self.high, self.num_tilings, self.tiles_per_dim, self.size)

    @dispatch(auto_batch_size=False)
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        idx = self.indices(tensordict.get(self.in_key))
        if self.output in ("indices", "both"):
            tensordict.set(self.indices_key, idx)
        if self.output in ("features", "both"):
            tensordict.set(self.features_key, tile_features(idx, self.n_features, self.dtype))
        return tensordict

    def __repr__(self) -> str:
        return (f"TileCoder(num_tilings={self.num_tilings}, tiles_per_dim={self.tiles_per_dim}, size={self.size}, "
                f"n_features={self.n_features}, in_keys={self.in_keys}, out_keys={self.out_keys})")


class TileCoderGroups(TensorDictModuleBase):
    """Tile codings over several subsets of the observation's dimensions, as one set of active tiles.

    Sutton & Barto (2nd ed., §9.5.4) note that tilings need not cover all dimensions: tilings over one
    dimension ("stripes") generalise along all the others, and combining tilings over single dimensions,
    pairs and the full space lets a linear value learn coarse trends fast and details later. (Sutton's
    1996 acrobot agent used tilings over all four variables, over every three, two and one of them.)
    On cartpole this matters: the advantage of pushing left or right is close to linear in the state,
    which sums of one-dimensional tilings represent exactly, while a tiling of all five dimensions needs
    far more visits per tile.

    Each group is one :class:`TileCoder` over ``observation[..., dims]``; the module writes the
    concatenation of the groups' active tiles, each group's indices offset past the previous groups'
    features, so ``tile_indices`` ``[..., num_tilings]`` indexes one weight table of ``n_features``
    rows (for ``LinearQ(..., sparse=True)``).

    Args:
        low, high: ranges ``[d]`` of the full observation (each group takes its dims' ranges).
        groups: a sequence of ``(dims, num_tilings, tiles_per_dim)`` or ``(dims, num_tilings,
            tiles_per_dim, size)``; ``dims`` a sequence of observation indices, ``size`` an optional hash
            size for that group (as :class:`TileCoder`).
        in_key, indices_key: keys read and written.

    Attributes:
        coders: the groups' :class:`TileCoder` modules. n_features: total features. num_tilings: active
            tiles per observation (the sum of the groups' tilings; the step size is ``α / num_tilings``).
    """

    def __init__(self, low, high, groups, *, in_key: NestedKey = "observation",
                 indices_key: NestedKey = "tile_indices"):
        super().__init__()
        low, high = check_bounds(low, high, "tile-coding ranges")
        d = low.numel()
        groups = list(groups)
        if not groups:
            raise ValueError("groups must list at least one (dims, num_tilings, tiles_per_dim) group")
        coders, dims_list = [], []
        for k, group in enumerate(groups):
            if not isinstance(group, Sequence) or len(group) not in (3, 4):
                raise ValueError(f"groups[{k}] must be (dims, num_tilings, tiles_per_dim[, size]), got {group!r}")
            dims, tilings, tiles = group[0], group[1], group[2]
            size = group[3] if len(group) == 4 else None
            dims = [int(i) for i in dims] if isinstance(dims, Sequence) else None
            if not dims or any(not 0 <= i < d for i in dims) or len(set(dims)) != len(dims):
                raise ValueError(f"groups[{k}] dims must be distinct observation indices in [0, {d - 1}], got {group[0]!r}")
            coders.append(TileCoder(low[dims], high[dims], tilings, tiles, size=size, output="indices"))
            dims_list.append(torch.tensor(dims))
        self.coders = torch.nn.ModuleList(coders)
        self._d = d
        self.groups = [(tuple(x.tolist()), c.num_tilings, c.tiles_per_dim, c.size) for x, c in zip(dims_list, coders)]
        offsets = torch.tensor([0] + [c.n_features for c in coders]).cumsum(0)[:-1]
        self.n_features = sum(c.n_features for c in coders)
        self.num_tilings = sum(c.num_tilings for c in coders)
        # Groups of the same shape (e.g. all the single dimensions) are coded in one batched call:
        # bucket -> (group positions, dims [G, k], low [G, k], high [G, k], offsets [G]).
        buckets: dict[tuple, list[int]] = {}
        for g, c in enumerate(coders):
            buckets.setdefault((len(dims_list[g]), c.num_tilings, c.tiles_per_dim, c.size), []).append(g)
        self._buckets = [(key, members, torch.stack([dims_list[g] for g in members]),
                          torch.stack([coders[g].low for g in members]), torch.stack([coders[g].high for g in members]),
                          offsets[members]) for key, members in buckets.items()]
        order = [g for _, members, *_ in self._buckets for g in members]
        # position of group g's tilings in the bucketed concatenation, to restore the groups' order
        starts = torch.tensor([0] + [coders[g].num_tilings for g in order]).cumsum(0)
        where = {g: range(int(starts[i]), int(starts[i + 1])) for i, g in enumerate(order)}
        self._restore = None if order == sorted(order) else torch.tensor([j for g in range(len(coders)) for j in where[g]])
        self.in_key, self.indices_key = in_key, indices_key
        self.in_keys, self.out_keys = [in_key], [indices_key]

    def indices(self, observation: torch.Tensor) -> torch.Tensor:
        """The active tiles of every group, offset into one table, ``[..., num_tilings]``."""
        check_last_dim(observation, self._d, "observation")
        if observation.is_floating_point() and torch.isnan(observation).any():
            raise ValueError("observation holds NaN; a NaN has no tile")
        parts = []
        for (k, tilings, tiles, size), members, dims, low, high, offsets in self._buckets:
            x = observation[..., dims]  # [..., G, k]
            coords = tile_coordinates(x, low, high, tilings, tiles)  # [..., G, n, k]
            index = tile_coordinates_to_indices(coords, tilings, tiles, size) + offsets[:, None]  # [..., G, n]
            parts.append(index.flatten(-2))
        out = torch.cat(parts, -1) if len(parts) > 1 else parts[0]
        return out if self._restore is None else out[..., self._restore]

    @dispatch(auto_batch_size=False)
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict.set(self.indices_key, self.indices(tensordict.get(self.in_key)))
        return tensordict

    def __repr__(self) -> str:
        return f"TileCoderGroups(groups={self.groups}, n_features={self.n_features}, num_tilings={self.num_tilings})"


class RBFFeatures(TensorDictModuleBase):
    """Gaussian radial-basis features on a grid of centres (Sutton & Barto, 2nd ed., §9.5.5).

    Reads ``observation`` ``[..., d]`` and writes ``features`` ``[..., n_features]``,
    ``features[..., k] = exp(−Σ_i (x_i − c_{k,i})² / (2 σ_i²))`` (:func:`rbf_features`). The centres form a
    row-major grid, ``num_centres[i]`` evenly spaced values per dimension from ``low_i`` to ``high_i``
    inclusive (one centre: the midpoint). Widths are per dimension, in the observation's units, so
    dimensions of very different scale (Mountain Car's position and velocity) each get a sensible width.

    Args:
        low, high: ranges ``[d]`` of the centre grid (observations outside are not clipped).
        num_centres: centres per dimension.
        sigma: width, a number or ``[d]``; default: the spacing of the centres per dimension
            (``(high_i − low_i) / (num_centres_i − 1)``, the whole range for one centre).
        in_key, out_key: keys read and written.
        dtype: dtype of the features.

    Attributes:
        centres: ``[n_features, d]``; sigma: ``[d]``; n_features: ``Π_i num_centres[i]``.
    """

    def __init__(
        self,
        low,
        high,
        num_centres: int | Sequence[int] = 5,
        sigma=None,
        *,
        in_key: NestedKey = "observation",
        out_key: NestedKey = "features",
        dtype: torch.dtype = torch.float32,
    ):
        super().__init__()
        low, high = check_bounds(low, high, "RBF ranges")
        sizes = check_sizes(num_centres, low.numel(), "num_centres")
        axes = [torch.linspace(lo, hi, n, dtype=torch.float64) if n > 1 else ((lo + hi) / 2 * torch.ones(1, dtype=torch.float64))
                for lo, hi, n in zip(low.tolist(), high.tolist(), sizes)]
        if sigma is None:
            sigma = torch.tensor([(hi - lo) / (n - 1) if n > 1 else hi - lo
                                  for lo, hi, n in zip(low.tolist(), high.tolist(), sizes)], dtype=torch.float64)
        sigma = torch.as_tensor(sigma, dtype=torch.float64).expand(low.numel()).clone()
        if not (sigma > 0).all():
            raise ValueError(f"sigma must be positive, got {sigma.tolist()}")
        self.num_centres = sizes
        self.dtype = dtype
        self.register_buffer("centres", cartesian_grid(axes).to(dtype))
        self.register_buffer("sigma", sigma.to(dtype))
        self.in_key, self.out_key = in_key, out_key
        self.in_keys, self.out_keys = [in_key], [out_key]

    @property
    def n_features(self) -> int:
        return self.centres.shape[0]

    @dispatch(auto_batch_size=False)
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        x = tensordict.get(self.in_key).to(self.dtype)
        tensordict.set(self.out_key, rbf_features(x, self.centres, self.sigma))
        return tensordict

    def __repr__(self) -> str:
        return (f"RBFFeatures(num_centres={self.num_centres}, sigma={self.sigma.tolist()}, "
                f"in_keys={self.in_keys}, out_keys={self.out_keys})")


class OneHotFeatures(TensorDictModuleBase):
    """One-hot features of an integer state: ``features[..., s] = 1`` for ``observation == s``.

    A linear head over one-hot features is exactly a table (Sutton & Barto, 2nd ed., §9.3: tabular methods
    are the linear case with one-hot features), so linear and tabular agents can be compared on the same
    finite task, or behind a :class:`StateDiscretizer`.

    Args:
        n_states: number of states; observations must lie in ``[0, n_states − 1]``.
        in_key, out_key: keys read (int64 ``[...]``) and written (``[..., n_states]``).
        dtype: dtype of the features.

    Raises (when called):
        ValueError: the observation is not an integer tensor. IndexError: an index is out of range.
    """

    def __init__(
        self,
        n_states: int,
        *,
        in_key: NestedKey = "observation",
        out_key: NestedKey = "features",
        dtype: torch.dtype = torch.float32,
    ):
        super().__init__()
        self.n_states = check_positive_int(n_states, "n_states")
        self.dtype = dtype
        self.in_key, self.out_key = in_key, out_key
        self.in_keys, self.out_keys = [in_key], [out_key]

    @property
    def n_features(self) -> int:
        return self.n_states

    @dispatch(auto_batch_size=False)
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        state = tensordict.get(self.in_key)
        if state.is_floating_point() or state.is_complex() or state.dtype == torch.bool:
            raise ValueError(f"{self.in_key!r} must hold integer state indices for one-hot features, got {state.dtype}")
        if state.numel() and (state.min() < 0 or state.max() >= self.n_states):
            outside = state[(state < 0) | (state >= self.n_states)].unique()
            raise IndexError(f"{self.in_key!r} holds states outside [0, {self.n_states - 1}]: {outside[:10].tolist()}")
        tensordict.set(self.out_key, torch.nn.functional.one_hot(state.long(), self.n_states).to(self.dtype))
        return tensordict

    def __repr__(self) -> str:
        return f"OneHotFeatures(n_states={self.n_states}, in_keys={self.in_keys}, out_keys={self.out_keys})"


# =========================================================================== a linear Q-network over features
FEATURE_KINDS = ("tiles", "rbf")

TILE_GROUPS = ("full", "singles", "pairs")
"""Which subsets of the observation's dimensions get tilings (:func:`tile_groups`)."""


def tile_groups(n_dims: int, groups: str, tilings: int, tiles: int, max_features: int):
    """The ``(dims, num_tilings, tiles_per_dim[, size])`` groups of a
    :class:`~components.modules.TileCoderGroups` (Sutton & Barto, 2nd ed., §9.5.4):

    * ``"full"``: one group, ``tilings`` tilings of ``tiles`` tiles over all ``n_dims`` dimensions;
    * ``"singles"``: also ``tilings`` tilings over each dimension alone, with ``2 · tiles`` tiles (a 1-D
      tiling is cheap, so it can be finer);
    * ``"pairs"``: also ``tilings`` tilings of ``tiles`` x ``tiles`` over every pair of dimensions.

    The full group is hashed into ``max_features`` features when it has more tiles than that.
    """
    if groups not in TILE_GROUPS:
        raise ValueError(f"groups must be one of {', '.join(TILE_GROUPS)}, got {groups!r}")
    exact = tilings * (tiles + 1) ** n_dims  # tiles_per_dim + 1 per dim: the offset tilings overhang
    full = (tuple(range(n_dims)), tilings, tiles) + ((max_features,) if exact > max_features else ())
    result = [full]
    if groups in ("singles", "pairs") and n_dims > 1:
        result += [((i,), tilings, 2 * tiles) for i in range(n_dims)]
    if groups == "pairs" and n_dims > 2:
        result += [((i, j), tilings, tiles) for i in range(n_dims) for j in range(i + 1, n_dims)]
    return result


def linear_q_network(low, high, n_actions: int, runs: int, *, features: str = "tiles",
                     tilings: int = 8, tiles: int = 8, groups: str = "full", rbf_centres: int = 5,
                     init: float = 0.0, max_features: int = 65_536):
    """The value network ``observation → features → Q(s, ·)`` of a linear agent, one weight set per run.

    Args:
        low, high: the observation's ranges ``[d]`` (e.g. :func:`~components.envs.observation_ranges` of the env).
        n_actions: number of discrete actions.
        runs: independent runs (the head's ``batch_shape``).
        features: ``"tiles"`` (tile coding, sparse: the head reads the active tile of every tiling) or
            ``"rbf"`` (Gaussian radial basis functions on a grid, dense).
        tilings, tiles: tile coding's number of tilings and tiles per dimension (the book's mountain car:
            8 tilings of 8 x 8).
        groups: tile coding: which subsets of the dimensions get tilings, ``"full"``, ``"singles"`` or
            ``"pairs"`` (:func:`tile_groups`).
        rbf_centres: RBF centres per dimension.
        init: initial value of ``Q`` (for tile coding spread over the active features; for RBF the
            initial weight).
        max_features: tile coding: where the tilings have more tiles than this (8 tilings of 9^5 tiles on
            cartpole's 5 dimensions: 472 392), the tiles are hashed into this many features, as Sutton's
            tiles3 does with its index hash table; mountain car's 648 are used as they are.

    Returns:
        ``(network, head)``: a ``TensorDictSequential`` reading ``observation`` and writing
        ``action_value``, and its :class:`~components.modules.LinearQ` (whose ``weight`` the optimizer or
        the trace updater trains).
    """
    if features not in FEATURE_KINDS:
        raise ValueError(f"features must be one of {', '.join(FEATURE_KINDS)}, got {features!r}")
    if features == "tiles":
        coder = TileCoderGroups(low, high, tile_groups(len(low), groups, tilings, tiles, max_features))
        head = LinearQ(coder.n_features, n_actions, batch_shape=[runs], init=init / coder.num_tilings,
                       sparse=True, feature_key=coder.out_keys[0])
    else:
        coder = RBFFeatures(low, high, num_centres=rbf_centres)
        head = LinearQ(coder.n_features, n_actions, batch_shape=[runs], init=init, feature_key=coder.out_keys[0])
    return TensorDictSequential(coder, head), head


def one_hot_q_network(n_states: int, n_actions: int, runs: int, *, init: float = 0.0):
    """The value network ``observation → one-hot features → Q(s, ·)`` over integer states, one weight set per run.

    ``Q(s, a) = w_aᵀ φ(s)`` with ``φ(s)`` the one-hot vector of ``s`` is ``W[s, a]``: a table written as a
    linear function (Sutton & Barto, 2nd ed., §9.3), so SGD and the trace updaters give it exactly the
    numbers of a :class:`~components.modules.QTable` with the same ``init`` (``tests/test_linear.py``).

    Returns:
        ``(network, head)``: a ``TensorDictSequential`` reading ``observation`` and writing ``action_value``,
        and its dense :class:`~components.modules.LinearQ` (``weight`` ``[runs, n_states, n_actions]``).
    """
    features = OneHotFeatures(n_states)
    head = LinearQ(n_states, n_actions, batch_shape=[runs], init=init, feature_key=features.out_keys[0])
    return TensorDictSequential(features, head), head
