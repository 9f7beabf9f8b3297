"""Eligibility traces kept only where they are non-zero: the backward view at the cost of the active features.

:class:`~components.objectives.EligibilityTraceUpdater` keeps one trace entry per parameter and touches
all of them every step. For a linear head over tile coding that is ``runs × features × actions`` entries
(65 536 hashed tiles × 3 actions × 4 runs on cartpole: 786 432) to decay, replace and add per step,
although only the last few dozen steps' active tiles have a trace worth the name: with ``γλ = 0.89`` a
tile unvisited for 80 steps has ``e < 10⁻⁴``. Sutton's own tile-coding programs keep a short list of the
features with non-zero traces for this reason (Sutton & Barto, 2nd ed., §12.7 on mountain car; the
"traces" lists of Sutton's ``tiles3`` examples).

:class:`SparseTraceUpdater` does the same for one weight ``W`` of shape ``[n_runs, F, A]`` whose
estimate reads a few rows per step (a sparse :class:`~components.modules.LinearQ`: the active tiles; a
:class:`~components.modules.QTable`: the state). Per run it keeps at most ``capacity`` entries
``(flat index, e)``. Every step it

1. merges the entries with the step's active ``(row, action)`` pairs ``x`` (sorted, duplicates summed),
2. applies the *same* trace rule as the dense updater to the merged values
   (:func:`~components.functional.accumulating_trace` or :func:`~components.functional.replacing_trace`
   on the value list instead of the full tensor),
3. keeps the ``capacity`` largest traces, and
4. adds ``α δ e`` to the weights at those entries only (``scatter_add_``).

With ``capacity`` at least the number of entries that are ever non-zero in an episode the weights equal
the dense updater's to rounding (``tests/test_sparse_traces.py``); below that, the smallest traces are
dropped. The default keeps every entry whose trace could still be ``≥ tolerance`` after a run of
distinct visits: ``k · ⌈log(tolerance) / log(γλ)⌉`` entries for ``k`` active rows per step.

TorchRL has no backward-view traces, dense or sparse (its ``TDLambdaEstimator`` is the forward view).
"""

from __future__ import annotations

import math

import torch
from tensordict.utils import NestedKey

from components.functional import accumulating_trace, replacing_trace
from components.objectives.traces import EligibilityTraceUpdater, broadcast_to_param

__all__ = ["SparseTraceUpdater"]

SPARSE_TRACES = ("accumulating", "replacing")
"""The traces a sparse updater keeps (a dutch trace needs ``eᵀx`` over every entry)."""


class SparseTraceUpdater(EligibilityTraceUpdater):
    """Accumulating or replacing traces over the active rows of one ``[n_runs, F, A]`` weight, kept sparse.

    Args:
        weight: the parameter ``W`` ``[n_runs, F, A]`` (e.g. ``LinearQ.weight``, ``QTable`` values), or a
            module with exactly one parameter of that shape.
        gamma, lmbda, alpha: as for :class:`~components.objectives.EligibilityTraceUpdater` (numbers or
            one value per run).
        trace: ``"accumulating"`` or ``"replacing"`` (dutch traces need ``eᵀx`` over all entries: use the
            dense updater).
        rows_key: the key of the value network's output that holds the active rows, ``[n_runs, k]``
            integers (``"features"`` for a sparse ``LinearQ`` after a tile coder; ``"observation"`` for a
            Q-table, one row). :func:`~components.objectives.control_trace_step` reads it.
        capacity: entries kept per run; default from ``tolerance`` (see the module docstring), at most
            ``F · A``.
        tolerance: the smallest trace the default capacity is sized to keep.
        check_finite: raise if an updated weight becomes NaN or infinite.

    Attributes:
        index: ``[n_runs, capacity]`` flat indices ``row · A + action`` of the kept entries (``None``
            before the first step). value: their traces ``e``, same shape (0 for unused slots).
    """

    def __init__(self, weight, gamma, lmbda, trace: str = "replacing", alpha=0.1, *, rows_key: NestedKey = "features",
                 capacity: int | None = None, tolerance: float = 1e-4, check_finite: bool = True):
        if trace not in SPARSE_TRACES:
            raise ValueError(f"trace must be one of {', '.join(map(repr, SPARSE_TRACES))} for sparse traces, got {trace!r} "
                             "(dutch traces: use EligibilityTraceUpdater)")
        super().__init__(weight, gamma, lmbda, trace=trace, alpha=alpha, batch_dims=1, check_finite=check_finite)
        if len(self.params) != 1:
            raise ValueError(f"sparse traces need exactly one weight [n_runs, F, A], got parameters {list(self.params)}")
        self.name, self.weight = next(iter(self.params.items()))
        if self.weight.ndim != 3:
            raise ValueError(f"weight must have shape [n_runs, F, A], got {list(self.weight.shape)}")
        if capacity is not None and (isinstance(capacity, bool) or not isinstance(capacity, int) or capacity < 1):
            raise ValueError(f"capacity must be a positive integer or None, got {capacity!r}")
        if not 0.0 < tolerance < 1.0:
            raise ValueError(f"tolerance must lie in (0, 1), got {tolerance}")
        self.rows_key = rows_key
        self.capacity, self.tolerance = capacity, float(tolerance)
        self.traces = {}  # the dense traces of the parent are not kept
        self.index: torch.Tensor | None = None
        self.value: torch.Tensor | None = None

    # ------------------------------------------------------------------ the update
    def step_rows(self, rows: torch.Tensor, action: torch.Tensor, td_error, learning=None) -> None:
        """One backward-view step: ``e ← γλ e`` merged with ``x``, then ``W ← W + α δ e``.

        Args:
            rows: ``[n_runs, k]`` (or ``[n_runs]``) integer rows of ``W`` that the estimate read this step.
            action: ``[n_runs]`` the action taken, the column of ``W``.
            td_error: ``δ`` ``[n_runs]``.
            learning: optional bool ``[n_runs]``: runs where it is False add no new trace (their ``x`` = 0).
        """
        n_runs, n_rows, n_actions = self.weight.shape
        rows = torch.as_tensor(rows)
        if rows.ndim == 1:
            rows = rows.unsqueeze(-1)
        if rows.ndim != 2 or rows.shape[0] != n_runs or rows.is_floating_point():
            raise ValueError(f"rows must be integers of shape [n_runs, k] with n_runs = {n_runs}, got "
                             f"{rows.dtype} {list(rows.shape)}")
        action = torch.as_tensor(action).reshape(-1)
        if action.shape != (n_runs,):
            raise ValueError(f"action must have shape [n_runs] = [{n_runs}], got {list(action.shape)}")
        if rows.numel() and (rows.min() < 0 or rows.max() >= n_rows):
            raise IndexError(f"rows outside [0, {n_rows - 1}]")
        if action.numel() and (action.min() < 0 or action.max() >= n_actions):
            raise IndexError(f"action outside [0, {n_actions - 1}]")
        delta = self._run_tensor(td_error, "td_error")
        k = rows.shape[1]
        if self.index is None:
            self._allocate(k)
        new_index = rows.long() * n_actions + action.long().unsqueeze(-1)  # [n_runs, k]
        new_x = torch.ones(new_index.shape, dtype=self.value.dtype)
        if learning is not None:
            new_x = new_x * self._run_mask(learning, "learning").unsqueeze(-1).to(new_x.dtype)
        self._merge(new_index, new_x)
        self._apply(delta)

    def step(self, estimate, td_error) -> None:
        raise TypeError("SparseTraceUpdater needs the active rows, not an autograd estimate: call "
                        "step_rows(rows, action, td_error) (control_trace_step does)")

    def accumulate(self, estimate):
        raise TypeError("SparseTraceUpdater has no dense gradients; call step_rows(rows, action, td_error)")

    def apply(self, td_error) -> None:
        """``W ← W + α δ e`` with the current traces (without adding a new visit)."""
        if self.index is not None:
            self._apply(self._run_tensor(td_error, "td_error"))

    # ------------------------------------------------------------------ per-episode bookkeeping
    def reset(self, episode_start_mask=None) -> None:
        """``e ← 0`` for the runs whose episode starts (bool ``[n_runs]``), or for all runs if None."""
        if self.value is None:
            return
        if episode_start_mask is None:
            self.value.zero_()
            return
        mask = self._run_mask(episode_start_mask, "episode_start_mask")
        self.value = self.value.masked_fill(mask.unsqueeze(-1), 0.0)

    # ------------------------------------------------------------------ views and state
    def dense_traces(self) -> torch.Tensor:
        """The traces as the dense updater holds them, ``[n_runs, F, A]`` (for inspection and tests)."""
        dense = torch.zeros(self.weight.shape[0], self.weight[0].numel(), dtype=self.weight.dtype)
        if self.index is not None:
            dense.scatter_add_(1, self.index, self.value.to(dense.dtype))
        return dense.reshape(self.weight.shape)

    def state_dict(self) -> dict:
        return {"index": None if self.index is None else self.index.clone(),
                "value": None if self.value is None else self.value.clone()}

    def load_state_dict(self, state: dict) -> None:
        index, value = state["index"], state["value"]
        if (index is None) != (value is None) or (index is not None and (index.shape != value.shape
                                                                         or index.shape[0] != self.weight.shape[0])):
            raise ValueError("sparse trace state does not fit: index and value must both be [n_runs, capacity]")
        self.index = None if index is None else index.clone()
        self.value = None if value is None else value.clone()

    # ------------------------------------------------------------------ internals
    def _allocate(self, active_per_step: int) -> None:
        n_runs, n_rows, n_actions = self.weight.shape
        capacity = self.capacity
        if capacity is None:
            decay = self.gamma * self.lmbda
            decay = float(decay.max()) if isinstance(decay, torch.Tensor) else float(decay)
            if decay >= 1.0:
                steps = n_rows * n_actions  # no decay: a trace never fades, keep everything
            elif decay <= 0.0:
                steps = 1
            else:
                steps = math.ceil(math.log(self.tolerance) / math.log(decay)) + 1
            capacity = active_per_step * steps
        capacity = min(capacity, n_rows * n_actions)
        self.index = torch.zeros(n_runs, capacity, dtype=torch.long)
        self.value = torch.zeros(n_runs, capacity, dtype=self.weight.dtype)

    def _merge(self, new_index: torch.Tensor, new_x: torch.Tensor) -> None:
        """Union of the kept entries and the new visits, the trace rule on the union, then the largest kept."""
        n_runs, capacity = self.index.shape
        decay = self.gamma * self.lmbda
        per_run_decay = isinstance(decay, torch.Tensor)
        gamma, lmbda = (1.0, 1.0) if per_run_decay else (self.gamma, self.lmbda)
        old_value = broadcast_to_param(decay, self.value, 1) * self.value if per_run_decay else self.value

        index = torch.cat([self.index, new_index], 1)  # [n_runs, C + k]
        old = torch.cat([old_value, torch.zeros_like(new_x)], 1)
        visits = torch.cat([torch.zeros_like(old_value), new_x], 1)
        index, order = index.sort(1)
        old, visits = old.gather(1, order), visits.gather(1, order)
        # One slot per distinct index: slot = number of distinct indices before it.
        starts = torch.ones_like(index, dtype=torch.bool)
        starts[:, 1:] = index[:, 1:] != index[:, :-1]
        slot = starts.long().cumsum(1) - 1
        union_index = torch.zeros_like(index).scatter_(1, slot, index)
        union_old = torch.zeros_like(old).scatter_add_(1, slot, old)
        union_x = torch.zeros_like(visits).scatter_add_(1, slot, visits)
        if self.trace == "accumulating":
            traces = accumulating_trace(union_old, union_x, gamma, lmbda)
        else:
            # A row read twice in one step (two tilings hashed onto one feature) is still just active: e = 1.
            traces = replacing_trace(union_old, union_x.clamp_max(1.0), gamma, lmbda)
        if traces.shape[1] > capacity:
            traces, keep = traces.topk(capacity, dim=1, sorted=False)
            union_index = union_index.gather(1, keep)
        # Unused slots have e = 0 and index 0: they add nothing where they point.
        self.index, self.value = union_index, traces

    def _apply(self, delta: torch.Tensor) -> None:
        scale = self.alpha * delta if isinstance(self.alpha, float) else self.alpha.to(delta.dtype).reshape(-1) * delta
        flat = self.weight.view(self.weight.shape[0], -1)
        with torch.no_grad():
            flat.scatter_add_(1, self.index, scale.unsqueeze(-1).to(flat.dtype) * self.value.to(flat.dtype))
        if self.check_finite and not torch.isfinite(flat.gather(1, self.index)).all():
            raise FloatingPointError(f"parameter {self.name!r} became NaN or infinite after a trace update "
                                     "(step size too large?)")

    def __repr__(self) -> str:
        return (f"{type(self).__name__}(trace={self.trace!r}, weight={list(self.weight.shape)}, rows_key={self.rows_key!r}, "
                f"capacity={None if self.index is None else self.index.shape[1]}, gamma={self.gamma}, "
                f"lmbda={self.lmbda}, alpha={self.alpha})")
