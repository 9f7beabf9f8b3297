"""Linear value heads over features: :class:`LinearQ` (``Q(s, a) = w_aᵀ φ(s)``) and :class:`LinearV`.

The lectures' approximate Q-learning (note 001 "Approximate Q-learning", note 003 "Feature-based
representations", note 004 "Function approximation") writes a value as a weighted sum of features,

    ``Q(s, a) = Σ_i w_i f_i(s, a)``,   and learns with   ``w_i ← w_i + α δ f_i(s, a)``,

``δ`` the TD error. With one weight vector per action, ``f_i(s, a) = φ_i(s) 1[a = action of w]``, this is
``Q(s, ·) = φ(s)ᵀ W`` with ``W`` of shape ``[F, A]``; the gradient of ``Q(s, a)`` with respect to ``W``
is ``φ(s)`` in column ``a``, so one SGD step of the kit's losses ``½ (target − Q(s, a))²`` with step size
α *is* that update (Sutton & Barto, 2nd ed., §9.3-9.4, eq. 9.7; §10.1 for control). The same losses
and the same trace updater (:class:`~components.objectives.EligibilityTraceUpdater`) therefore train a
table, these heads and a network: a table is the linear case with one-hot features (§9.3), and
``LinearQ`` over one-hot features gives exactly the tabular numbers (``tests/test_linear.py``).

Two feature layouts are read:

* **dense** (default): ``features`` is a float tensor ``[*batch_shape, *extra, F]``, e.g. radial basis
  features; ``Q = φ @ W``.
* **sparse binary** (``sparse=True``): ``features`` holds the *indices* of the active binary features,
  an integer tensor ``[*batch_shape, *extra, k]``, e.g. the ``k`` active tiles of tile coding (one per
  tiling); ``Q = Σ_j W[index_j]``. This is the same linear function as the dense one-hot-sum, without
  building a mostly-zero vector of length ``F``, and its gradient reaches only the ``k`` active rows.

As the tables do, the heads keep one weight matrix per independent run (``batch_shape=[n_runs]``), so a
figure over 100 runs is one batched run and a loss summed over runs gives each run its own update.

TorchRL's ``nn.Linear``-based MLPs would do the dense case for one run, but not a batch of independent
runs (one weight matrix each) nor the sparse-index case, hence these heads.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase, dispatch
from tensordict.utils import NestedKey
from torch import nn

from components.checks import check_count, check_indices
from components.modules._initial import filled

__all__ = ["LinearHead", "LinearQ", "LinearV"]


class LinearHead(TensorDictModuleBase):
    """What the linear heads share: one weight ``[*batch_shape, F, width]`` per run and the read
    :meth:`linear_values` (dense ``φ @ W`` or sparse ``Σ_j W[index_j]``); subclasses say which key they write."""

    def __init__(self, n_features: int, width: int | None, batch_shape, init, sparse: bool,
                 feature_key: NestedKey, out_key: NestedKey, dtype):
        super().__init__()
        self.n_features = check_count(n_features, "n_features")
        self.batch_shape = torch.Size(batch_shape)
        self.sparse = bool(sparse)
        self.feature_key, self.out_key = feature_key, out_key
        self.in_keys, self.out_keys = [feature_key], [out_key]
        self._width = width
        shape = (*self.batch_shape, self.n_features, width or 1)
        init = torch.as_tensor(init, dtype=dtype or torch.get_default_dtype())
        if not init.dtype.is_floating_point:
            raise ValueError(f"dtype must be a floating dtype, got {init.dtype}")
        weight = filled(init, shape, "the weights", "[*batch_shape, n_features, n_actions or 1]")
        self.register_buffer("_init", weight.clone(), persistent=False)
        self.weight = nn.Parameter(weight)

    def reset_parameters(self) -> None:
        """Refill the weights with ``init`` (a fresh experiment)."""
        with torch.no_grad():
            self.weight.copy_(self._init)

    def linear_values(self, features: torch.Tensor) -> torch.Tensor:
        """``φ @ W`` (dense) or ``Σ_j W[index_j]`` (sparse), ``[*batch_shape, *extra, width]``."""
        key, n = self.feature_key, len(self.batch_shape)
        if features.shape[:n] != self.batch_shape or features.ndim < n + 1:
            raise ValueError(f"{key!r} must have shape [*batch_shape, ..., features] with batch_shape "
                             f"{list(self.batch_shape)} (run i reads weights i), got {list(features.shape)}")
        extra = features.shape[n:-1]
        width = self.weight.shape[-1]
        if self.sparse:
            check_indices(features, self.n_features, repr(key), "indices of the active features (sparse=True)")
            k = features.shape[-1]
            flat = features.long().reshape(*self.batch_shape, -1)  # [*batch_shape, N·k]
            rows = self.weight.gather(-2, flat.unsqueeze(-1).expand(*flat.shape, width))
            return rows.reshape(*self.batch_shape, *extra, k, width).sum(-2)
        if not features.is_floating_point():
            raise ValueError(f"{key!r} must be a floating feature vector (dense), got dtype {features.dtype}; "
                             "for indices of active binary features (tile coding) use sparse=True")
        if features.shape[-1] != self.n_features:
            raise ValueError(f"{key!r} must have {self.n_features} features in its last dim, got {features.shape[-1]}")
        flat = features.to(self.weight.dtype).reshape(*self.batch_shape, -1, self.n_features)  # [*b, N, F]
        return torch.matmul(flat, self.weight).reshape(*self.batch_shape, *extra, width)

    def __repr__(self) -> str:
        return (f"{type(self).__name__}(weight_shape={list(self.weight.shape)}, sparse={self.sparse}, "
                f"in_keys={self.in_keys}, out_keys={self.out_keys})")


class LinearQ(LinearHead):
    """Linear action values ``Q(s, ·) = φ(s)ᵀ W`` as a TensorDict module, one ``W`` per independent run.

    Reads ``features`` (dense ``[*batch_shape, *extra, F]`` floats, or with ``sparse=True`` the indices of
    the active binary features ``[*batch_shape, *extra, k]``) and writes ``action_value``
    ``[*batch_shape, *extra, n_actions]``. Put a feature module before it (``TensorDictSequential(
    TileCoder(...), LinearQ(...))``) so that it reads from ``observation`` like a table, and the kit's
    losses, actors and trace updaters use it unchanged.

    Args:
        n_features: number of features ``F`` (for tile coding: the total number of tiles).
        n_actions: number of actions ``A``.
        batch_shape: independent runs, e.g. ``[n_runs]``.
        init: initial weight (number or tensor broadcastable to ``[*batch_shape, F, A]``). With ``k`` active
            binary features every initial value is ``k · init``: optimistic initialisation divides by ``k``.
        sparse: read active-feature indices instead of a dense feature vector.
        feature_key: key read. out_key: key written.
        dtype: dtype of the weights (default ``torch.get_default_dtype()``).

    Attributes:
        weight: the ``nn.Parameter`` ``[*batch_shape, F, A]``.
    """

    def __init__(self, n_features: int, n_actions: int, batch_shape: Sequence[int] | torch.Size = (),
                 init: float | torch.Tensor = 0.0, *, sparse: bool = False, feature_key: NestedKey = "features",
                 out_key: NestedKey = "action_value", dtype: torch.dtype | None = None):
        self.n_actions = check_count(n_actions, "n_actions")
        super().__init__(n_features, self.n_actions, batch_shape, init, sparse, feature_key, out_key, dtype)

    @dispatch(auto_batch_size=False)
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict.set(self.out_key, self.linear_values(tensordict.get(self.feature_key)))
        return tensordict


class LinearV(LinearHead):
    """Linear state values ``V(s) = wᵀ φ(s)`` as a TensorDict module, one ``w`` per independent run.

    Reads ``features`` as :class:`LinearQ` does and writes ``state_value`` ``[*batch_shape, *extra, 1]``
    (TorchRL's trailing dim of 1). The weight is ``[*batch_shape, F, 1]``. For semi-gradient TD and
    Monte-Carlo prediction (Sutton & Barto, 2nd ed., §9.3; lecture note 004, "MC and TD weight updates").
    """

    def __init__(self, n_features: int, batch_shape: Sequence[int] | torch.Size = (), init: float | torch.Tensor = 0.0,
                 *, sparse: bool = False, feature_key: NestedKey = "features", out_key: NestedKey = "state_value",
                 dtype: torch.dtype | None = None):
        super().__init__(n_features, None, batch_shape, init, sparse, feature_key, out_key, dtype)

    @dispatch(auto_batch_size=False)
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict.set(self.out_key, self.linear_values(tensordict.get(self.feature_key)))
        return tensordict

