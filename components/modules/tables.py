"""Lookup tables as TensorDict value heads: :class:`QTable` (``Q(s, a)``) and :class:`VTable` (``V(s)``).

A table is one ``nn.Parameter``; reading it for the states in a tensordict is a ``gather``. Because the
table is a parameter, the lectures' tabular update

    ``Q(S, A) ← Q(S, A) + α (target − Q(S, A))``

is one gradient step of ``½ (target − Q(S, A))²`` with step size α (``torch.optim.SGD(lr=α)``): the
gradient is ``−(target − Q(S, A))`` at the entry read and zero everywhere else. Tabular, linear and deep
agents therefore share the same losses (DESIGN.md, "One update rule for tables, features and networks";
Sutton & Barto, 2nd ed., §9.3: a table is the linear case with one-hot features).

Independent runs are a leading batch dimension (DESIGN.md, "Independent runs are a batch dimension"):
``QTable(S, A, batch_shape=[n_runs])`` holds ``n_runs`` separate tables in one ``[n_runs, S, A]``
parameter, and run ``i`` reads only ``table[i]``. A loss summed over runs then gives every run exactly
its own lecture update.

**Sparse gradients.** With ``sparse_grad=True`` the gradient of ``table`` is a sparse tensor holding only
the rows read, as ``nn.Embedding(sparse=True)`` gives (PyTorch's own lookup needs a 2-D weight, the
batched table is ``[*batch_shape, S, A]``, hence :class:`_SparseRowLookup`). One SGD step then costs as
much as the rows read, not the whole ``[n_runs, S, A]`` table: a batched step of 10 000 runs on cliff
walking spends most of its time zero-filling, scatter-adding and adding the dense gradient otherwise
(``benchmarks/tabular_q_learning.py``). The update is the same; ``torch.optim.SGD`` (without momentum
or weight decay) and ``torch.optim.SparseAdam`` take sparse gradients, ``Adam`` does not.

TorchRL has no tabular heads (its Q-value actors expect a network producing ``action_value``), hence this
module. The tables write TorchRL's keys, so TorchRL's :class:`~torchrl.modules.QValueModule` /
:class:`~torchrl.modules.QValueActor`, the kit's :class:`EpsilonGreedyActor`, rollouts and collectors
compose with them unchanged.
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

__all__ = ["QTable", "VTable"]


class _LookupTable(TensorDictModuleBase):
    """What :class:`QTable` and :class:`VTable` share: the parameter, the checked lookup, ``values``.

    The parameter ``table`` has shape ``[*batch_shape, n_states, *row_shape]`` (``row_shape`` is ``[A]``
    for Q, ``[]`` for V).
    """

    def __init__(
        self,
        n_states: int,
        row_shape: tuple[int, ...],
        batch_shape: Sequence[int] | torch.Size,
        init: float | torch.Tensor,
        observation_key: NestedKey,
        out_key: NestedKey,
        dtype: torch.dtype | None,
        sparse_grad: bool = False,
    ):
        super().__init__()
        if not isinstance(sparse_grad, bool):
            raise TypeError(f"sparse_grad must be True or False, got {sparse_grad!r}")
        self.sparse_grad = sparse_grad
        self.n_states = check_count(n_states, "n_states")
        self.batch_shape = torch.Size(batch_shape)
        self.observation_key = observation_key
        self.out_key = out_key
        self.in_keys = [observation_key]
        self.out_keys = [out_key]
        self._has_action_dim = bool(row_shape)

        shape = (*self.batch_shape, self.n_states, *row_shape)
        # A Python number is kept in float64 until it meets the table's dtype (0.37 stays 0.37 in float64).
        number_init = isinstance(init, (int, float)) and not isinstance(init, bool)
        init = torch.as_tensor(init, dtype=torch.float64) if number_init else torch.as_tensor(init)
        if dtype is None:
            dtype = init.dtype if init.is_floating_point() and not number_init else torch.get_default_dtype()
        if not dtype.is_floating_point:
            raise ValueError(f"dtype must be a floating dtype, got {dtype}")
        init = filled(init.to(dtype), shape, "the Q-table" if row_shape else "the V-table",
                      f"[*batch_shape, n_states{', n_actions' if row_shape else ''}]")
        # Kept (not saved in state_dict) so that reset_parameters() can start a fresh experiment.
        self.register_buffer("_init", init, persistent=False)
        self.table = nn.Parameter(init.clone())

    @property
    def values(self) -> torch.Tensor:
        """A detached copy of the table, for plotting and printing (changing it does not change the table)."""
        return self.table.detach().clone()

    def reset_parameters(self) -> None:
        """Refill the table with ``init`` (also called by ``reset_parameters_recursive()``)."""
        with torch.no_grad():
            self.table.copy_(self._init)

    def _lookup(self, observation: torch.Tensor) -> torch.Tensor:
        """``table[run, observation[run, ...]]`` for every run, shape ``[*batch_shape, *extra, width]``.

        ``width`` is ``A`` for a Q-table and 1 for a V-table (TorchRL's trailing dim of ``state_value``).
        One ``gather`` over the flattened extra dimensions reads a whole trajectory ``[n_runs, T]`` at once;
        the backward of ``gather`` is a scatter-add, so gradients land only at the entries read.
        """
        self._check_observation(observation)
        extra_shape = observation.shape[len(self.batch_shape):]
        if self.sparse_grad and torch.is_grad_enabled() and self.table.requires_grad:  # (no graph: the plain gather)
            rows = _SparseRowLookup.apply(self.table, observation.long(), len(self.batch_shape))
            return rows.reshape(*self.batch_shape, *extra_shape, -1)
        table = self.table if self._has_action_dim else self.table.unsqueeze(-1)  # [*batch_shape, S, width]
        width = table.shape[-1]
        flat_index = observation.long().reshape(*self.batch_shape, -1)  # [*batch_shape, N]; gather wants int64
        rows = table.gather(-2, flat_index.unsqueeze(-1).expand(*flat_index.shape, width))
        return rows.reshape(*self.batch_shape, *extra_shape, width)

    def _check_observation(self, observation: torch.Tensor) -> None:
        key = self.observation_key
        check_indices(observation, self.n_states, repr(key), "state indices",
                      hint="Features or one-hot observations need a linear or network head.")
        if observation.shape[: len(self.batch_shape)] != self.batch_shape:
            raise ValueError(
                f"{key!r} must have shape [*batch_shape, ...] = [{', '.join(map(str, self.batch_shape))}, ...] "
                f"(run i reads table i), got shape {list(observation.shape)}"
            )

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(table_shape={list(self.table.shape)}, batch_shape={list(self.batch_shape)}, "
            f"in_keys={self.in_keys}, out_keys={self.out_keys})"
        )


class _SparseRowLookup(torch.autograd.Function):
    """``table[run, observation[run, ...]]`` whose backward is a sparse COO gradient of the rows read.

    ``table`` is ``[*B, S, *row]`` (``row`` = ``[A]`` or ``[]``), ``observation`` ``[*B, *extra]`` integer.
    Returns ``[*B, N, width]`` (``N`` = the extra elements, ``width`` = ``A`` or 1). The gradient has one
    sparse entry per element read (repeats are summed when it is applied, as a dense scatter-add would).
    """

    @staticmethod
    def forward(ctx, table, observation, batch_dims):
        batch_shape, n_states = table.shape[:batch_dims], table.shape[batch_dims]
        row_shape = table.shape[batch_dims + 1:]
        runs = batch_shape.numel()
        flat_states = observation.reshape(runs, -1)                                   # [runs, N]
        per_run = flat_states.shape[1]
        run_index = torch.arange(runs, device=table.device).unsqueeze(-1).expand(runs, per_run)
        flat_rows = (run_index * n_states + flat_states).reshape(-1)                   # [runs * N]
        rows = table.reshape(runs * n_states, *row_shape).index_select(0, flat_rows)
        ctx.batch_shape, ctx.table_shape, ctx.row_shape = batch_shape, table.shape, row_shape
        ctx.save_for_backward(run_index, flat_states)
        return rows.reshape(*batch_shape, per_run, -1)

    @staticmethod
    def backward(ctx, grad_rows):
        run_index, flat_states = ctx.saved_tensors
        flat_runs = run_index.reshape(-1)
        if len(ctx.batch_shape) <= 1:
            batch_index = (flat_runs,)[:len(ctx.batch_shape)]  # no run dim, or the run number itself
        else:  # several run dims: the flat run number back to its coordinates
            batch_index = torch.unravel_index(flat_runs, ctx.batch_shape)
        indices = torch.stack([*batch_index, flat_states.reshape(-1)])                # [len(B) + 1, runs * N]
        values = grad_rows.reshape(-1, *ctx.row_shape)
        # One read per run (acting, one-step updates) gives sorted, unique indices: already coalesced, which
        # spares the optimizer a sort.
        grad = torch.sparse_coo_tensor(indices, values, ctx.table_shape, check_invariants=False,
                                       is_coalesced=flat_states.shape[1] == 1)
        return grad, None, None


class QTable(_LookupTable):
    """An action-value table ``Q(s, a)`` as a TensorDict module, one table per independent run.

    Reads ``observation`` (integer state indices, shape ``[*batch_shape, *extra]``) and writes
    ``action_value`` ``[*batch_shape, *extra, n_actions]``, the row ``Q(s, ·)`` of each state:
    ``action_value[i, ...] = table[i, observation[i, ...]]``. ``*extra`` is empty while acting
    (``[n_runs]``) and ``[T]`` for a trajectory (``[n_runs, T]``, time last, as TorchRL rollouts give it).

    Follow it with TorchRL's :class:`~torchrl.modules.QValueModule` for the greedy action (or use
    ``QValueActor(QTable(...), spec=Categorical(n_actions))``), or with :class:`EpsilonGreedyActor` to
    explore (Sutton & Barto, 2nd ed., §2.2 and §5.4; lecture note 000, "ε-greedy exploration").

    Args:
        n_states: number of states ``S``; observations must lie in ``[0, S - 1]``.
        n_actions: number of actions ``A``.
        batch_shape: independent runs, e.g. ``[n_runs]``; ``()`` for a single table.
        init: initial value of every entry, or a tensor broadcastable to ``[*batch_shape, S, A]``. A large
            value (e.g. ``+5`` when rewards are at most 0 or 1) is *optimistic initialisation*, which makes a
            greedy learner try every action (Sutton & Barto, §2.6). Terminal-state rows are never used as
            bootstrap targets (the kit's targets zero the bootstrap on termination), so they may keep
            ``init``; pass a tensor with zero rows there if you want plots to show 0.
        observation_key: key of the state indices.
        out_key: key written, TorchRL's ``"action_value"`` by default.
        dtype: dtype of the table; default: ``init``'s floating dtype, else ``torch.get_default_dtype()``.
        sparse_grad: give ``table`` a sparse gradient (the rows read only), for fast SGD steps on large
            batches of runs (see the module docstring); default False (a dense gradient, which any
            optimizer takes).

    Attributes:
        table: the ``nn.Parameter`` ``[*batch_shape, S, A]``.
        values: a detached copy of ``table``, for plots.

    Raises:
        ValueError: (when called) the observation is not an integer tensor, or its leading dims are not ``batch_shape``.
        IndexError: a state index lies outside ``[0, S - 1]`` (a :class:`~components.checks.IndexRangeError`,
            also a ``ValueError``; the message names the key and the range).

    Example:
        >>> q = QTable(n_states=48, n_actions=4, batch_shape=[10], init=0.0)
        >>> td = q(TensorDict(observation=torch.zeros(10, dtype=torch.long), batch_size=[10]))
        >>> td["action_value"].shape
        torch.Size([10, 4])
    """

    def __init__(
        self,
        n_states: int,
        n_actions: int,
        batch_shape: Sequence[int] | torch.Size = (),
        init: float | torch.Tensor = 0.0,
        *,
        observation_key: NestedKey = "observation",
        out_key: NestedKey = "action_value",
        dtype: torch.dtype | None = None,
        sparse_grad: bool = False,
    ):
        self.n_actions = check_count(n_actions, "n_actions")
        super().__init__(n_states, (self.n_actions,), batch_shape, init, observation_key, out_key, dtype,
                         sparse_grad)

    @dispatch(auto_batch_size=False)
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict.set(self.out_key, self._lookup(tensordict.get(self.observation_key)))
        return tensordict


class VTable(_LookupTable):
    """A state-value table ``V(s)`` as a TensorDict module, one table per independent run.

    Reads ``observation`` (integer state indices ``[*batch_shape, *extra]``) and writes ``state_value``
    ``[*batch_shape, *extra, 1]`` -- TorchRL's convention: a state value has a trailing dimension of 1,
    like rewards and TorchRL's value networks. The parameter ``table`` itself is ``[*batch_shape, S]``.

    Used for tabular prediction: TD(0), TD(λ) and Monte-Carlo evaluation (Sutton & Barto, 2nd ed., §5.1,
    §6.1, §12.1; lecture note 000 and 002).

    Args:
        n_states: number of states ``S``.
        batch_shape: independent runs, e.g. ``[n_runs]``.
        init: initial value, or a tensor broadcastable to ``[*batch_shape, S]``.
        observation_key: key of the state indices.
        out_key: key written, TorchRL's ``"state_value"`` by default.
        dtype: dtype of the table (as for :class:`QTable`).
        sparse_grad: a sparse gradient of the entries read (as for :class:`QTable`).

    Raises:
        ValueError: (when called) as :class:`QTable`.
    """

    def __init__(
        self,
        n_states: int,
        batch_shape: Sequence[int] | torch.Size = (),
        init: float | torch.Tensor = 0.0,
        *,
        observation_key: NestedKey = "observation",
        out_key: NestedKey = "state_value",
        dtype: torch.dtype | None = None,
        sparse_grad: bool = False,
    ):
        super().__init__(n_states, (), batch_shape, init, observation_key, out_key, dtype, sparse_grad)

    @dispatch(auto_batch_size=False)
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict.set(self.out_key, self._lookup(tensordict.get(self.observation_key)))
        return tensordict

