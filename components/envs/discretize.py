"""Discretizers: tabular and value-based agents on continuous tasks, as TorchRL transforms.

Value-based agents need a finite action set and, for tables, a finite state set. This module provides
both as TorchRL transforms (they change what the environment shows the agent), each calling a pure tensor
function of the same name. Features for linear agents (tile coding, RBF, one-hot) are not a change of the
environment but part of the value network: :mod:`components.modules.features`.

Actions (TorchRL transforms on a continuous-action env; the agent's ``action`` is an int64 index, the
base env receives the continuous action):

* :class:`JointActionDiscretizer` -- one index over *all combinations* of per-dimension bins,
  ``Categorical(prod(num_bins))``: a plain Q-table or Q-network with one output per joint action.
  For low-dimensional actions (the count grows as ``n^d``).
* :class:`FactorizedActionDiscretizer` -- one index *per dimension*, ``[*batch, d]``, for decoupled
  per-dimension Q-heads (one ``n``-way head per action dimension).

Bin values are evenly spaced and include both bounds: 3 bins on ``[−1, 1]`` are ``{−1, 0, +1}``
("bang-off-bang" control), 2 bins are ``{−1, +1}`` (bang-bang).

States:

* :class:`StateDiscretizer` (transform) / :func:`discretize_state` (function) -- uniform bins per
  observation dimension, clipped to the given ranges, mapped to *one* integer state index (row-major)
  so :class:`~components.modules.QTable` works unchanged; ranges from the observation spec, given by
  hand, or measured by :func:`estimate_ranges` on random rollouts.

Index order. The joint action table and the state cells are **row-major** (C order, the last dimension
varies fastest), as :func:`~components.functional.ravel_index` and ``numpy.ravel_multi_index``.

Batching. Every function and transform works on any leading dims ``[..., d]`` at once; nothing loops over
batch elements (loops run over the ``d`` dimensions or the tilings only where shapes are ragged).

Why not TorchRL's :class:`~torchrl.envs.transforms.ActionDiscretizer`: its bins never include both bounds,
a 1-D action becomes a ``MultiCategorical`` that ``QValueActor`` rejects, and it has no joint action set
(:doc:`/continuous`, "Why the kit has its own action discretizers"); the kit's transforms reuse its
inverse path and specs.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Bounded, Categorical, MultiCategorical
from torchrl.envs import EnvBase
from torchrl.envs.transforms import Transform
from torchrl.envs.transforms.utils import _set_missing_tolerance

from components.checks import check_bounds, check_last_dim, check_positive_int, check_size_argument, check_sizes
from components.functional.features import cartesian_grid, ravel_index

__all__ = [
    # pure functions
    "uniform_action_bins",
    "joint_action_table",
    "nearest_bin_indices",
    "state_bin_indices",
    "discretize_state",
    "cell_centres",
    "observation_bounds",
    "estimate_ranges",
    # transforms
    "JointActionDiscretizer",
    "FactorizedActionDiscretizer",
    "StateDiscretizer",
]


# =========================================================================== actions: functions
def uniform_action_bins(low, high, num_bins: int | Sequence[int] = 3) -> list[torch.Tensor]:
    """Evenly spaced action values per dimension, both bounds included: ``linspace(low_i, high_i, n_i)``.

    3 bins on ``[−1, 1]`` give ``{−1, 0, 1}``; 2 bins give ``{−1, 1}``; 5 bins ``{−1, −½, 0, ½, 1}``.
    One bin gives the midpoint ``(low_i + high_i) / 2`` (to freeze a dimension at its centre).

    Args:
        low, high: action bounds, ``[d]`` (numbers for ``d = 1``).
        num_bins: bins per dimension, one int for all or one per dimension.

    Returns:
        a list of ``d`` float64 tensors, entry ``i`` of shape ``[num_bins[i]]``, increasing.
    """
    low, high = check_bounds(low, high, "action bounds")
    sizes = check_sizes(num_bins, low.numel(), "num_bins")
    return [
        torch.linspace(lo, hi, n, dtype=torch.float64) if n > 1 else ((low[i] + high[i]) / 2).reshape(1)
        for i, (lo, hi, n) in enumerate(zip(low.tolist(), high.tolist(), sizes))
    ]


def joint_action_table(bins: Sequence[torch.Tensor]) -> torch.Tensor:
    """The joint action set: every combination of per-dimension bin values, ``[Π n_i, d]``, row-major.

    Row ``j`` is the continuous action of joint index ``j``; its per-dimension bin indices are
    ``unravel_index(j, [n_0, ..., n_{d-1}])`` (the last dimension varies fastest).
    """
    return cartesian_grid(bins)


def nearest_bin_indices(actions: torch.Tensor, bins: Sequence[torch.Tensor]) -> torch.Tensor:
    """Per-dimension index of the bin value nearest to each action component (ties: the lower bin).

    Maps continuous actions (e.g. demonstrations) onto the discrete set; on bin values it inverts the
    lookup exactly. ``actions`` ``[..., d]`` → int64 ``[..., d]``.
    """
    check_last_dim(actions, len(bins), "actions")
    columns = []
    for i, values in enumerate(bins):
        values = values.to(device=actions.device, dtype=torch.float64)
        distance = (actions[..., i, None].double() - values).abs()
        columns.append(distance.argmin(-1))
    return torch.stack(columns, -1)


# =========================================================================== states: functions
def state_bin_indices(x: torch.Tensor, low, high, num_bins: int | Sequence[int]) -> torch.Tensor:
    """Per-dimension uniform bin of each observation component, clipped to the range.

    Dimension ``i`` splits ``[low_i, high_i]`` into ``n_i`` equal cells; ``k_i = floor((x_i − low_i) /
    (high_i − low_i) · n_i)``, clipped to ``[0, n_i − 1]``, so values below ``low_i`` fall in the first cell,
    values at or above ``high_i`` in the last.

    Args:
        x: observations ``[..., d]`` (any real dtype; computed in float64).
        low, high: ranges ``[d]``.
        num_bins: cells per dimension.

    Returns:
        int64 ``[..., d]``.

    Raises:
        ValueError: ``x`` holds NaN (a NaN has no cell), or shapes do not match.
    """
    low, high = check_bounds(low, high, "state ranges")
    sizes = check_sizes(num_bins, low.numel(), "num_bins")
    check_last_dim(x, low.numel(), "observation")
    if x.is_floating_point() and torch.isnan(x).any():
        raise ValueError("observation holds NaN; a NaN cannot be discretized")
    low, high = low.to(x.device), high.to(x.device)
    n = torch.tensor(sizes, dtype=torch.float64, device=x.device)
    scaled = (x.double() - low) / (high - low)
    return torch.floor(scaled * n).clamp(min=torch.zeros_like(n), max=n - 1).long()


def discretize_state(x: torch.Tensor, low, high, num_bins: int | Sequence[int]) -> torch.Tensor:
    """One integer state index per observation: :func:`state_bin_indices`, then :func:`ravel_index`.

    ``x`` ``[..., d]`` → int64 ``[...]`` in ``[0, Π n_i − 1]`` (row-major over the dimensions), ready for
    :class:`~components.modules.QTable` (state aggregation, S&B §9.3).
    """
    low_t, _ = check_bounds(low, high, "state ranges")
    sizes = check_sizes(num_bins, low_t.numel(), "num_bins")
    return ravel_index(state_bin_indices(x, low, high, sizes), sizes)


def cell_centres(low, high, num_bins: int | Sequence[int]) -> torch.Tensor:
    """The centre of every state cell, ``[Π n_i, d]`` float64, row ``s`` for state index ``s``.

    For plots of a learned table over the state space (``values[s]`` at ``cell_centres(...)[s]``).
    """
    low, high = check_bounds(low, high, "state ranges")
    sizes = check_sizes(num_bins, low.numel(), "num_bins")
    width = (high - low) / torch.tensor(sizes, dtype=torch.float64)
    return cartesian_grid([low[i] + (torch.arange(n, dtype=torch.float64) + 0.5) * width[i] for i, n in enumerate(sizes)])


def _event_bounds(spec, batch_ndim: int, what: str) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-dimension bounds ``[d]`` of a Bounded spec of shape ``[*batch, d]`` or ``[*batch]``."""
    if not isinstance(spec, Bounded):
        raise TypeError(
            f"the {what} spec is {type(spec).__name__}, which has no bounds; pass low and high "
            f"(or measure them with estimate_ranges)"
        )
    event = spec.shape[batch_ndim:]
    if len(event) > 1:
        raise ValueError(f"the {what} must be a vector [*batch, d] or a scalar [*batch], got event shape {list(event)}")
    d = event[0] if event else 1
    low = spec.space.low.expand(spec.shape).reshape(-1, d).double()
    high = spec.space.high.expand(spec.shape).reshape(-1, d).double()
    if not ((low == low[:1]).all() and (high == high[:1]).all()):
        raise ValueError(f"the {what} bounds differ across the batch; pass low and high explicitly")
    return low[0], high[0]


def observation_bounds(env: EnvBase, key: NestedKey = "observation") -> tuple[torch.Tensor, torch.Tensor]:
    """The per-dimension bounds ``(low, high)`` (float64 ``[d]``) of a Bounded observation spec of ``env``.

    Use them for :class:`TileCoder` and :class:`RBFFeatures`, e.g.
    ``TileCoder(*observation_bounds(MountainCar()), num_tilings=8, tiles_per_dim=8)``.
    """
    return _event_bounds(env.observation_spec[key], len(env.batch_size), f"observation {key!r}")


def estimate_ranges(
    env: EnvBase,
    steps: int = 1000,
    *,
    quantiles: tuple[float, float] = (0.0, 1.0),
    key: NestedKey = "observation",
    policy=None,
    margin: float = 0.0,
    seed: int | None = 0,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Observation ranges measured on rollouts (by default with uniformly random actions).

    Runs ``env.rollout(steps, policy, break_when_any_done=False)`` (done copies restart; a batched env gives
    ``steps × batch`` samples), pools every ``observation`` and ``("next", observation)``, and returns the
    per-dimension ``quantiles`` (``(0, 1)``: min and max; e.g. ``(0.01, 0.99)`` ignores rare outliers), each
    side widened by ``margin × (high − low)``. The random actions come from the action spec, drawn under
    ``torch.random.fork_rng`` seeded with ``seed``, so the global RNG is untouched and a freshly built env
    gives the same ranges every time (the env's own generator does advance).

    Random rollouts cover only the states a random policy reaches: in Mountain Car they never see the
    high speeds of a good policy, so prefer the spec's bounds where the task has them.

    Returns:
        ``(low, high)``: float64 ``[d]`` (``d = 1`` for a scalar observation).
    """
    steps = check_positive_int(steps, "steps")
    q_low, q_high = (float(q) for q in quantiles)
    if not 0.0 <= q_low < q_high <= 1.0:
        raise ValueError(f"quantiles must satisfy 0 <= low < high <= 1, got {quantiles!r}")
    if margin < 0:
        raise ValueError(f"margin must be >= 0, got {margin!r}")
    with torch.random.fork_rng(devices=[]):
        if seed is not None:
            torch.manual_seed(seed)
        data = env.rollout(steps, policy, break_when_any_done=False)
    spec = env.observation_spec[key]
    d = math.prod(spec.shape[len(env.batch_size):])
    samples = torch.cat([data.get(key).reshape(-1, d), data.get(("next", key)).reshape(-1, d)]).double()
    ranges = torch.quantile(samples, torch.tensor([q_low, q_high], dtype=torch.float64), dim=0)
    low, high = ranges[0], ranges[1]
    width = high - low
    return low - margin * width, high + margin * width


# =========================================================================== action transforms
class _BinnedActions(Transform):
    """What the joint and factorized action discretizers share: the bins and the inverse to continuous.

    The bins are fixed at construction when ``low``/``high`` or ``bin_values`` are given, otherwise read
    from the base env's Bounded action spec when the transform is appended to an env.
    """

    def __init__(self, num_bins, low, high, bin_values, action_key: NestedKey):
        super().__init__(in_keys_inv=[action_key], out_keys_inv=[action_key])
        self.action_key = action_key
        self._num_bins_arg = num_bins
        self._scalar = False  # a scalar base action [*batch] (event shape []) instead of [*batch, d]
        self._base_dtype = torch.get_default_dtype()
        self._spec_seen = False
        if bin_values is not None:
            if low is not None or high is not None:
                raise ValueError("pass either bin_values or low/high, not both")
            bins = [torch.as_tensor(v, dtype=torch.float64).reshape(-1) for v in bin_values]
            if not bins or any(b.numel() == 0 for b in bins):
                raise ValueError("bin_values needs at least one value for every action dimension")
            if any((b[1:] <= b[:-1]).any() or not torch.isfinite(b).all() for b in bins):
                raise ValueError(f"bin_values must be finite and strictly increasing per dimension, got "
                                 f"{[b.tolist() for b in bins]}")
            self._set_bins(bins)
        elif low is not None or high is not None:
            if low is None or high is None:
                raise ValueError("pass both low and high (or neither, to read them from the env's action spec)")
            self._set_bins(uniform_action_bins(low, high, num_bins))
        else:
            check_size_argument(num_bins, "num_bins")
            self._bins = None

    # ------------------------------------------------------------------ the bins
    def _set_bins(self, bins: list[torch.Tensor]) -> None:
        self._bins = bins
        self._build()

    def _build(self) -> None:  # pragma: no cover - overridden
        raise NotImplementedError

    def _ensure_bins(self) -> None:
        if not self._spec_seen and self.parent is not None:
            _ = self.container.full_action_spec  # runs transform_input_spec (bins, scalar action, dtype)
        if self._bins is None:
            raise RuntimeError(
                f"{type(self).__name__} has no bins yet: append it to an env with a Bounded action spec "
                f"(TransformedEnv(env, {type(self).__name__}(...))) or pass low/high or bin_values"
            )

    @property
    def bins(self) -> list[torch.Tensor]:
        """The action values of each dimension: a list of ``d`` float64 tensors ``[num_bins[i]]``."""
        self._ensure_bins()
        return [b.clone() for b in self._bins]

    @property
    def num_bins(self) -> tuple[int, ...]:
        """Bins per action dimension."""
        self._ensure_bins()
        return tuple(b.numel() for b in self._bins)

    @property
    def action_dim(self) -> int:
        """Number of continuous action dimensions ``d``."""
        self._ensure_bins()
        return len(self._bins)

    # ------------------------------------------------------------------ TorchRL plumbing
    def transform_input_spec(self, input_spec):
        input_spec = input_spec.clone()
        batch = input_spec["full_action_spec"].shape
        spec = input_spec["full_action_spec", self.action_key]
        if not spec.dtype.is_floating_point:
            raise TypeError(
                f"{type(self).__name__} discretizes a continuous action, but the env's {self.action_key!r} spec "
                f"is already {type(spec).__name__} with dtype {spec.dtype}"
            )
        event = spec.shape[len(batch):]
        if len(event) > 1:
            raise ValueError(f"the action must be a vector [*batch, d] or a scalar [*batch], got event shape {list(event)}")
        d = event[0] if event else 1
        self._scalar = not event
        self._base_dtype = spec.dtype
        self._spec_seen = True
        if self._bins is None:
            low, high = _event_bounds(spec, len(batch), f"action {self.action_key!r}")
            self._set_bins(uniform_action_bins(low, high, self._num_bins_arg))
        elif len(self._bins) != d:
            raise ValueError(f"the bins have {len(self._bins)} action dimensions, the env's action has {d}")
        elif isinstance(spec, Bounded):
            low, high = _event_bounds(spec, len(batch), f"action {self.action_key!r}")
            for i, b in enumerate(self._bins):
                if b.min() < low[i] - 1e-12 or b.max() > high[i] + 1e-12:
                    raise ValueError(
                        f"bin values of dimension {i} ({b.tolist()}) leave the action bounds "
                        f"[{low[i].item()}, {high[i].item()}]"
                    )
        input_spec["full_action_spec", self.action_key] = self._discrete_spec(batch, spec.device)
        return input_spec

    def _discrete_spec(self, batch: torch.Size, device):  # pragma: no cover - overridden
        raise NotImplementedError

    def _inv_apply_transform(self, action: torch.Tensor) -> torch.Tensor:
        self._ensure_bins()
        continuous = self.to_continuous(action)
        if self._scalar:
            continuous = continuous.squeeze(-1)
        return continuous.to(self._base_dtype)

    def _check_index(self, index: torch.Tensor, n: torch.Tensor | int, what: str) -> None:
        if index.is_floating_point() or index.dtype == torch.bool:
            raise ValueError(f"{self.action_key!r} must hold integer action indices, got dtype {index.dtype}")
        if index.numel() and ((index < 0) | (index >= n)).any():
            raise IndexError(f"{self.action_key!r} holds {what} outside [0, n - 1] (n = {n if isinstance(n, int) else n.tolist()}): "
                             f"got {index.unique()[:10].tolist()}")


class JointActionDiscretizer(_BinnedActions):
    """A continuous action space as one finite set: every combination of per-dimension bins.

    On a :class:`~torchrl.envs.TransformedEnv` the agent's ``action`` is an int64 index ``[*batch]`` with
    spec ``Categorical(n_actions)``, ``n_actions = Π_i num_bins[i]``; the base env receives the continuous
    action ``table[index]`` (``[*batch, d]``, or ``[*batch]`` for a scalar action spec, in the base spec's
    dtype). The index is row-major over the dimensions (:func:`joint_action_table`). Any Q-table or
    Q-network with ``n_actions`` outputs, TorchRL's :class:`~torchrl.modules.QValueActor` and the kit's
    ε-greedy actors work unchanged. See the module docstring for what this fixes in TorchRL's
    ``ActionDiscretizer``.

    Args:
        num_bins: bins per dimension (one int for all, or one per dimension); values evenly spaced, bounds
            included (:func:`uniform_action_bins`): 3 = ``{low, mid, high}``.
        low, high: action bounds ``[d]``; default: the base env's Bounded action spec.
        bin_values: explicit values per dimension instead (a sequence of increasing sequences).
        action_key: the action key (the same key holds the index for the agent and the continuous action
            for the base env).

    Attributes:
        n_actions: number of joint actions.
        table: float64 ``[n_actions, d]``, the continuous action of each index.
        bins, num_bins, action_dim: the per-dimension values, their counts, ``d``.

    Example:
        >>> env = TransformedEnv(PointMass(), JointActionDiscretizer(3))   # 2-D action in [-1, 1]^2
        >>> env.action_spec                                                # Categorical(n=9)
        >>> env.transform.table[5]                                         # tensor([0., 1.])
    """

    def __init__(
        self,
        num_bins: int | Sequence[int] = 3,
        *,
        low=None,
        high=None,
        bin_values: Sequence[Sequence[float]] | None = None,
        action_key: NestedKey = "action",
    ):
        super().__init__(num_bins, low, high, bin_values, action_key)

    def _build(self) -> None:
        self._table = joint_action_table(self._bins)

    @property
    def n_actions(self) -> int:
        self._ensure_bins()
        return self._table.shape[0]

    @property
    def table(self) -> torch.Tensor:
        self._ensure_bins()
        return self._table.clone()

    def _discrete_spec(self, batch, device):
        return Categorical(self.n_actions, shape=batch, dtype=torch.long, device=device)

    def to_continuous(self, index: torch.Tensor) -> torch.Tensor:
        """Joint indices ``[...]`` → continuous actions float64 ``[..., d]``."""
        self._ensure_bins()
        self._check_index(index, self.n_actions, "joint action indices")
        return self._table.to(index.device)[index.long()]

    def to_index(self, action: torch.Tensor) -> torch.Tensor:
        """Continuous actions ``[..., d]`` → the joint index of the nearest bin in each dimension, int64 ``[...]``."""
        self._ensure_bins()
        return ravel_index(nearest_bin_indices(action, self._bins), self.num_bins)

    def __repr__(self) -> str:
        bins = self.num_bins if self._bins is not None else self._num_bins_arg
        return f"{type(self).__name__}(num_bins={bins}, action_key={self.action_key!r})"


class FactorizedActionDiscretizer(_BinnedActions):
    """A continuous action space discretized per dimension: one bin index for each action dimension.

    On a :class:`~torchrl.envs.TransformedEnv` the agent's ``action`` is int64 ``[*batch, d]``, entry ``i``
    the bin of dimension ``i``; the base env receives ``(bins[0][a_0], ..., bins[d−1][a_{d−1}])``. This is
    the action space of decoupled per-dimension Q-heads (one ``n``-way head per dimension, Q(s, a) the mean
    of the heads' values; Seyde et al., 2023, "Solving continuous control via Q-learning"): ``d · n``
    outputs instead of ``n^d``.

    The spec is ``Categorical(n, shape=[*batch, d])`` when every dimension has ``n`` bins (the default):
    TorchRL's :class:`~torchrl.modules.QValueActor` (``spec=env.action_spec_unbatched, strict_shape=False``;
    its default strict shape check expects one action per row of ``action_value``) then takes the argmax
    per dimension of an ``action_value`` ``[*batch, d, n]`` and writes ``chosen_action_value``
    ``[*batch, d, 1]``. With different counts per dimension it is ``MultiCategorical(num_bins,
    shape=[*batch, d])`` (random actions are right, but QValueActor rejects MultiCategorical).

    Args:
        num_bins, low, high, bin_values, action_key: as for :class:`JointActionDiscretizer`.

    Attributes:
        n_actions: bins per dimension (the largest count if dimensions differ): the width of a head.
        table: float64 ``[d, n_actions]``, row ``i`` the values of dimension ``i`` (NaN past ``num_bins[i]``).
        bins, num_bins, action_dim: the per-dimension values, their counts, ``d``.
    """

    def __init__(
        self,
        num_bins: int | Sequence[int] = 3,
        *,
        low=None,
        high=None,
        bin_values: Sequence[Sequence[float]] | None = None,
        action_key: NestedKey = "action",
    ):
        super().__init__(num_bins, low, high, bin_values, action_key)

    def _build(self) -> None:
        width = max(b.numel() for b in self._bins)
        table = torch.full((len(self._bins), width), float("nan"), dtype=torch.float64)
        for i, b in enumerate(self._bins):
            table[i, : b.numel()] = b
        self._table = table
        self._nvec = torch.tensor([b.numel() for b in self._bins], dtype=torch.long)

    @property
    def n_actions(self) -> int:
        self._ensure_bins()
        return self._table.shape[1]

    @property
    def table(self) -> torch.Tensor:
        self._ensure_bins()
        return self._table.clone()

    def _discrete_spec(self, batch, device):
        d = self.action_dim
        if (self._nvec == self._nvec[0]).all():
            return Categorical(int(self._nvec[0]), shape=(*batch, d), dtype=torch.long, device=device)
        spec = MultiCategorical(self._nvec.clone(), shape=(d,), dtype=torch.long, device=device, remove_singleton=False)
        return spec.expand(*batch, d) if batch else spec

    def to_continuous(self, index: torch.Tensor) -> torch.Tensor:
        """Per-dimension indices ``[..., d]`` → continuous actions float64 ``[..., d]``."""
        self._ensure_bins()
        check_last_dim(index, self.action_dim, self.action_key)
        self._check_index(index, self._nvec.to(index.device), "bin indices")
        table = self._table.to(index.device).expand(*index.shape[:-1], *self._table.shape)
        return table.gather(-1, index.long().unsqueeze(-1)).squeeze(-1)

    def to_index(self, action: torch.Tensor) -> torch.Tensor:
        """Continuous actions ``[..., d]`` → the index of the nearest bin per dimension, int64 ``[..., d]``."""
        self._ensure_bins()
        return nearest_bin_indices(action, self._bins)

    def __repr__(self) -> str:
        bins = self.num_bins if self._bins is not None else self._num_bins_arg
        return f"{type(self).__name__}(num_bins={bins}, action_key={self.action_key!r})"


# =========================================================================== state transform
class StateDiscretizer(Transform):
    """Continuous observations as one integer state index, so tabular agents run on continuous tasks.

    Replaces the float ``observation`` ``[*batch, d]`` (or ``[*batch]``) by
    :func:`discretize_state` of it, int64 ``[*batch]`` in ``[0, n_states − 1]``, at reset and at every
    step; the spec becomes ``Categorical(n_states)``, so :class:`~components.modules.QTable` reads it
    directly (state aggregation, Sutton & Barto §9.3). Uniform cells per dimension, values outside the
    range clipped into the edge cells, row-major index (the last dimension varies fastest). Called on a
    tensordict outside an env (``discretizer(td)``, e.g. on replay-buffer data) it transforms ``in_key``
    the same way.

    Args:
        num_bins: cells per dimension (one int for all, or one per dimension).
        low, high: ranges ``[d]``; default: the base env's Bounded observation spec (e.g. Mountain Car's
            ``[−1.2, 0.5] × [−0.07, 0.07]``); or measure them with :func:`estimate_ranges`.
        in_key: the float observation key.
        out_key: where the index is written; default ``in_key`` (the float observation is replaced).

    Attributes:
        n_states: ``Π_i num_bins[i]``.
        low, high, num_bins: the ranges and the cell counts.
        centres: float64 ``[n_states, d]``, the centre of every cell (:func:`cell_centres`).

    Example:
        >>> env = TransformedEnv(MountainCar(), StateDiscretizer(10))   # 10 x 10 cells, ranges from the spec
        >>> q = QTable(env.transform.n_states, 3)
    """

    def __init__(
        self,
        num_bins: int | Sequence[int],
        low=None,
        high=None,
        *,
        in_key: NestedKey = "observation",
        out_key: NestedKey | None = None,
    ):
        out_key = in_key if out_key is None else out_key
        super().__init__(in_keys=[in_key], out_keys=[out_key])
        self.in_key, self.out_key = in_key, out_key
        self._num_bins_arg = num_bins
        self._scalar = False  # a scalar observation [*batch] instead of [*batch, d]; set from the spec
        self._spec_seen = False
        if low is not None or high is not None:
            if low is None or high is None:
                raise ValueError("pass both low and high (or neither, to read them from the observation spec)")
            self._set_ranges(*check_bounds(low, high, "state ranges"))
        else:
            self._low = self._high = None
            self._num_bins = None
            check_size_argument(num_bins, "num_bins")

    def _set_ranges(self, low: torch.Tensor, high: torch.Tensor) -> None:
        self._num_bins = check_sizes(self._num_bins_arg, low.numel(), "num_bins")
        self._low, self._high = low, high

    def _ensure_ranges(self) -> None:
        if not self._spec_seen and self.parent is not None:
            _ = self.container.full_observation_spec  # runs transform_observation_spec (ranges, scalar obs)
        if self._low is None:
            raise RuntimeError(
                "StateDiscretizer has no ranges yet: append it to an env with a Bounded observation spec "
                "or pass low and high (estimate_ranges measures them)"
            )

    @property
    def low(self) -> torch.Tensor:
        self._ensure_ranges()
        return self._low.clone()

    @property
    def high(self) -> torch.Tensor:
        self._ensure_ranges()
        return self._high.clone()

    @property
    def num_bins(self) -> tuple[int, ...]:
        self._ensure_ranges()
        return self._num_bins

    @property
    def n_states(self) -> int:
        return math.prod(self.num_bins)

    @property
    def centres(self) -> torch.Tensor:
        self._ensure_ranges()
        return cell_centres(self._low, self._high, self._num_bins)

    def _apply_transform(self, observation: torch.Tensor) -> torch.Tensor:
        self._ensure_ranges()
        if self._scalar:
            observation = observation.unsqueeze(-1)
        return discretize_state(observation, self._low, self._high, self._num_bins)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        with _set_missing_tolerance(self, True):
            tensordict_reset = self._call(tensordict_reset)
        return tensordict_reset

    def transform_observation_spec(self, observation_spec):
        batch = observation_spec.shape
        spec = observation_spec[self.in_key]
        event = spec.shape[len(batch):]
        if len(event) > 1:
            raise ValueError(f"StateDiscretizer needs a vector observation [*batch, d], got event shape {list(event)}")
        d = event[0] if event else 1
        self._scalar = not event
        self._spec_seen = True
        if self._low is None:
            self._set_ranges(*_event_bounds(spec, len(batch), f"observation {self.in_key!r}"))
        elif self._low.numel() != d:
            raise ValueError(f"the ranges have {self._low.numel()} dimensions, the observation {self.in_key!r} has {d}")
        observation_spec[self.out_key] = Categorical(self.n_states, shape=batch, dtype=torch.long, device=spec.device)
        return observation_spec

    def __repr__(self) -> str:
        bins = self._num_bins if self._num_bins is not None else self._num_bins_arg
        return f"StateDiscretizer(num_bins={bins}, in_key={self.in_key!r}, out_key={self.out_key!r})"
