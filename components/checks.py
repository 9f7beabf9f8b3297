"""Argument checks shared by every layer: each returns the clean value or raises a ``ValueError`` that
names the parameter and what is allowed. Imports nothing of the kit, so every layer can use it.

:func:`check_finite` is the one data check: it stops a run at the first NaN or infinity in its numbers.

The recipes' configs call the same functions with the flag as the name (``check_positive(lr, "--lr")``),
so a bad value is refused at parse time with the message a library user of the component gets.

Every check here refuses NaN: a comparison such as ``lr <= 0`` is False for NaN and lets it through, so
each check tests that the value lies *inside* its range (``not 0 < x``), never that it lies outside.
"""

from __future__ import annotations

import math
import numbers
import operator
import os

import numpy as np
import torch

__all__ = [
    "check_unit_interval",
    "check_discount",
    "check_choice",
    "check_non_negative",
    "check_positive",
    "check_finite_number",
    "check_interval",
    "check_count",
    "check_seed",
    "check_allocation",
    "SEED_MAX",
    "check_positive_int",
    "check_sizes",
    "check_size_argument",
    "check_bounds",
    "check_last_dim",
    "NonFiniteError",
    "check_finite",
    "PROBABILITY_ATOL",
    "IndexRangeError",
    "check_float_tensor",
    "check_finite_tensor",
    "check_flags",
    "check_float_pair",
    "check_same_shape",
    "check_action_values",
    "check_probabilities",
    "check_probability_rows",
    "check_tensor_in_range",
    "check_indices",
    "check_lambda",
]

SEED_MAX = 2**63 - 1
"""Largest seed the kit takes. ``torch.manual_seed`` takes ``[-2**63, 2**64 - 1]`` and NumPy's
``SeedSequence`` any integer ``>= 0``; the kit takes their common part that also fits an int64 tensor
(checkpoints and TorchRL's envs hold seeds as int64) with room for the per-copy seeds ``seed + i``."""


def _as_float(value, name: str, allowed: str) -> float:
    """``float(value)``, or a ``ValueError`` saying what ``name`` must be."""
    if isinstance(value, bool):
        raise ValueError(f"{name} must be {allowed}, got {value!r}")
    try:
        return float(value)
    except (TypeError, ValueError, RuntimeError):  # RuntimeError: a tensor with more than one element
        raise ValueError(f"{name} must be {allowed}, got {value!r}") from None


def check_unit_interval(value, name: str) -> float:
    """``value`` as a float after checking that it lies in [0, 1] (γ, λ, ε, probabilities)."""
    number = _as_float(value, name, "a number in [0, 1]")
    if not 0.0 <= number <= 1.0:  # also rejects NaN
        raise ValueError(f"{name} must lie in [0, 1], got {number}")
    return number


def check_discount(gamma, name: str = "gamma") -> float:
    """``gamma`` as a float after checking that it is a discount factor γ in [0, 1] (Sutton & Barto, 2nd ed., §3.3)."""
    return check_unit_interval(gamma, name)


def check_choice(value, name: str, allowed) -> str:
    """``value`` after checking that it is one of the strings ``allowed`` (a bootstrap, a correction, a reduction)."""
    if not isinstance(value, str) or value not in allowed:
        raise ValueError(f"{name} must be one of {', '.join(map(repr, allowed))}, got {value!r}")
    return value


def check_non_negative(value, name: str) -> float:
    """``value`` as a finite float >= 0 (tolerances, step sizes that may be 0)."""
    number = _as_float(value, name, "a number >= 0")
    if not (number >= 0 and math.isfinite(number)):
        raise ValueError(f"{name} must be a finite number >= 0, got {number}")
    return number


def check_positive(value, name: str, *, allow_inf: bool = False) -> float:
    """``value`` as a float > 0 (tolerances, step sizes, scales); finite unless ``allow_inf``
    (``max_grad_norm=inf``: no clipping)."""
    number = _as_float(value, name, "a number > 0")
    if math.isnan(number) or (math.isinf(number) and not allow_inf):
        raise ValueError(f"{name} must be a {'' if allow_inf else 'finite '}number > 0, got {number}")
    if not number > 0:
        raise ValueError(f"{name} must be > 0, got {number}")
    return number


def check_finite_number(value, name: str) -> float:
    """``value`` as a float after checking that it is a finite number (initial values, rewards)."""
    number = _as_float(value, name, "a finite number")
    if not math.isfinite(number):
        raise ValueError(f"{name} must be a finite number, got {number}")
    return number


def check_interval(value, name: str, low: float, high: float, *, open_low: bool = False,
                   open_high: bool = False) -> float:
    """``value`` as a float after checking that it lies between ``low`` and ``high`` (each end included
    unless ``open_low`` / ``open_high``): ``check_interval(alpha, "alpha", 0, 1, open_low=True)`` is (0, 1]."""
    text = f"{'(' if open_low else '['}{low:g}, {high:g}{')' if open_high else ']'}"
    number = _as_float(value, name, f"a number in {text}")
    above = number > low if open_low else number >= low
    below = number < high if open_high else number <= high
    if not (above and below):  # also rejects NaN
        raise ValueError(f"{name} must lie in {text}, got {number}")
    return number


def check_count(value, name: str, minimum: int = 1) -> int:
    """``value`` as an int after checking that it is an integer >= ``minimum`` (sizes, counts, n of n-step
    returns). Python and NumPy integers and integer 0-d tensors pass; bools, floats and other types do not."""
    try:
        count = operator.index(value)
    except TypeError:
        raise ValueError(f"{name} must be an integer >= {minimum}, got {value!r}") from None
    if isinstance(value, bool) or count < minimum:
        raise ValueError(f"{name} must be an integer >= {minimum}, got {value!r}")
    return count


def check_seed(value, name: str = "seed") -> int:
    """``value`` as an int after checking that it is an integer in ``[0, SEED_MAX]`` (see :data:`SEED_MAX`)."""
    allowed = f"{name} must be an integer in [0, 2**63 - 1], got {value!r}"
    try:
        seed = operator.index(value)
    except TypeError:
        raise ValueError(allowed) from None
    if isinstance(value, bool) or not 0 <= seed <= SEED_MAX:
        raise ValueError(allowed)
    return seed


def _machine_memory() -> int | None:
    """Bytes of physical memory of this machine, or None where the OS does not say."""
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        return None


def check_allocation(shape, itemsize: int, name: str, hint: str = "") -> None:
    """Refuse a tensor of ``shape`` and ``itemsize`` bytes per entry that needs more than this machine's
    physical memory (the limit), before allocating it.

    Without the check a huge table fails inside the allocator with an unhelpful message (or, with
    memory overcommit, gets the process killed while it is filled). ``hint`` says which input to
    reduce (a recipe's ``--runs``, a table's ``batch_shape``).
    """
    needed = math.prod(int(n) for n in shape) * itemsize
    limit = _machine_memory()
    if limit is not None and needed > limit:
        raise ValueError(f"{name}: shape {list(shape)} needs {_gigabytes(needed)} of memory, more than this "
                         f"machine's {_gigabytes(limit)}" + (f"; {hint}" if hint else ""))


def _gigabytes(n_bytes: int) -> str:
    return f"{n_bytes / 2**30:.3g} GiB"


# ----------------------------------------------------------------------------- sizes, ranges and shapes
def check_sizes(num, d: int | None, name: str, minimum: int = 1) -> tuple[int, ...]:
    """``num`` (an int for every dimension, or one int per dimension) as a tuple of ``d`` ints >= minimum."""
    if isinstance(num, torch.Tensor):
        num = num.tolist()
    if isinstance(num, (int, float)) and not isinstance(num, bool):
        if d is None:
            raise ValueError(f"{name}={num!r} is one number, but the number of dimensions is not known yet")
        num = [num] * d
    try:
        sizes = tuple(num)
    except TypeError:
        raise TypeError(f"{name} must be an int or a sequence of ints, got {num!r}") from None
    if d is not None and len(sizes) != d:
        raise ValueError(f"{name} must have one entry per dimension ({d}), got {len(sizes)}: {list(sizes)}")
    if not sizes or any(isinstance(n, bool) or int(n) != n or n < minimum for n in sizes):
        raise ValueError(f"{name} must be integers >= {minimum}, got {list(sizes)}")
    return tuple(int(n) for n in sizes)


def check_size_argument(num, name: str) -> None:
    """Check an int-or-sequence size argument before the number of dimensions is known."""
    if isinstance(num, (int, float)) and not isinstance(num, bool):
        check_positive_int(num, name)
    else:
        check_sizes(num, None, name)


def check_bounds(low, high, name: str = "low/high") -> tuple[torch.Tensor, torch.Tensor]:
    """``low``/``high`` as float64 1-D tensors of equal length, finite, ``low < high`` everywhere."""
    low = torch.as_tensor(low, dtype=torch.float64).reshape(-1)
    high = torch.as_tensor(high, dtype=torch.float64).reshape(-1)
    if low.shape != high.shape:
        raise ValueError(f"{name}: low and high must have the same length, got {low.numel()} and {high.numel()}")
    if not (torch.isfinite(low).all() and torch.isfinite(high).all()):
        raise ValueError(f"{name} must be finite, got low={low.tolist()}, high={high.tolist()}")
    if not (low < high).all():
        bad = (~(low < high)).nonzero().squeeze(-1).tolist()
        raise ValueError(
            f"{name}: low must be < high in every dimension; dimensions {bad} have low={low[bad].tolist()}, "
            f"high={high[bad].tolist()}"
        )
    return low, high


def check_last_dim(x: torch.Tensor, d: int, name: str) -> None:
    if x.ndim == 0 or x.shape[-1] != d:
        raise ValueError(f"{name} must have shape [..., {d}] (one entry per dimension), got {list(x.shape)}")


def check_positive_int(value, name: str) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or int(value) != value or value < 1:
        raise ValueError(f"{name} must be a positive integer, got {value!r}")
    return int(value)


# ----------------------------------------------------------------------------- data checks during a run
class NonFiniteError(ValueError):
    """A NaN or infinity appeared. ``step`` and ``key`` say when and where."""

    def __init__(self, message: str, *, step: int, key: str):
        super().__init__(message)
        self.step = step
        self.key = key


def _count_non_finite(value) -> tuple[int, int]:
    """Return (number of NaN/inf entries, number of entries) of a tensor, array or number."""
    if isinstance(value, torch.Tensor):
        if not (value.is_floating_point() or value.is_complex()):
            return 0, value.numel()  # integer and bool tensors cannot hold NaN or inf
        bad = ~torch.isfinite(value.detach())
        return int(bad.sum()), value.numel()
    if isinstance(value, np.ndarray):
        if not np.issubdtype(value.dtype, np.inexact):
            return 0, value.size
        return int((~np.isfinite(value)).sum()), value.size
    if isinstance(value, numbers.Number):
        return (0 if math.isfinite(abs(value)) else 1), 1
    raise TypeError(f"check_finite expects tensors, arrays or numbers, got {type(value).__name__}")


def check_finite(step: int, **tensors) -> None:
    """Raise :class:`NonFiniteError` if any value holds a NaN or an infinity.

    Call it on the quantities of an update (loss, targets, parameters...) so a run that blows up
    stops at the first bad step instead of silently training on NaN::

        check_finite(step, loss=loss, q_values=q)

    Values may be tensors, NumPy arrays, Python numbers, or TensorDicts (every leaf is checked
    and named like ``batch[('next', 'reward')]``). Keys are checked in the order given. The float tensors'
    counts of bad entries are read from their device in one transfer per device (one host synchronisation
    per call on a GPU, whatever the number of tensors).

    Raises:
        NonFiniteError: names the step and the key, e.g.
            ``"non-finite value in 'loss' at step 120: 1 of 1 entries are NaN or inf"``.
    """
    from tensordict import TensorDictBase

    leaves = []
    for key, value in tensors.items():
        if isinstance(value, TensorDictBase):  # imported lazily: the functional layer needs no tensordict
            # Nested keys are tuples such as ("next", "reward"): name them batch[('next', 'reward')].
            leaves += [(f"{key}[{sub_key!r}]", leaf)
                       for sub_key, leaf in value.items(include_nested=True, leaves_only=True)]
        else:
            leaves.append((key, value))
    bad = [None] * len(leaves)
    by_device: dict = {}
    for i, (_, leaf) in enumerate(leaves):
        if isinstance(leaf, torch.Tensor) and (leaf.is_floating_point() or leaf.is_complex()):
            by_device.setdefault(leaf.device, []).append(i)
        else:
            bad[i] = _count_non_finite(leaf)[0]
    for indices in by_device.values():
        counts = torch.stack([(~torch.isfinite(leaves[i][1].detach())).sum() for i in indices]).tolist()
        for i, count in zip(indices, counts):
            bad[i] = count
    for (name, leaf), n_bad in zip(leaves, bad):
        if n_bad:
            n_total = leaf.numel() if isinstance(leaf, torch.Tensor) else _count_non_finite(leaf)[1]
            raise NonFiniteError(
                f"non-finite value in '{name}' at step {step}: "
                f"{n_bad} of {n_total} entries are NaN or inf",
                step=step,
                key=name,
            )


# ---------------------------------------------------------------------------------------------------
# Tensor checks: what the functional layer's checked wrappers, the modules and the environments call
# before the unchecked kernels (which must not branch on data, so that torch.compile can trace them).
# torch is imported when a tensor check first runs, so that the number checks above stay light.
# ---------------------------------------------------------------------------------------------------

PROBABILITY_ATOL = 1e-5
"""The slack allowed on a probability row's sum (as :class:`~components.envs.FiniteModel` and the planners)."""


class IndexRangeError(ValueError, IndexError):
    """An index tensor holds values outside ``[0, n - 1]``: a ``ValueError`` (bad input) that is also an
    ``IndexError`` (what indexing out of range raises in Python and torch)."""


def check_float_tensor(x, name: str):
    """``x`` as a real floating tensor (integers become the default dtype; float dtypes are kept)."""
    if x is None:
        raise ValueError(f"{name} is required, got None")
    x = torch.as_tensor(x)
    if x.dtype == torch.bool or x.is_complex():
        raise ValueError(f"{name} must be a real floating tensor, got dtype {x.dtype}")
    if not x.is_floating_point():
        x = x.to(torch.get_default_dtype())
    return x


def check_finite_tensor(x, name: str, where=None):
    """Check that the tensor ``x`` holds no NaN or infinity (only at the entries where the bool tensor
    ``where`` is True, if given: a next value stored for a terminal state may be NaN); returns ``x``.

    An argument check, for inputs of a checked function (``rewards`` of an advantage estimate); during a
    run, :func:`check_finite` names the step instead.
    """
    bad = ~torch.isfinite(x)
    if where is not None:
        bad = bad & where
    n_bad = int(bad.sum())
    if n_bad:
        scope = "" if where is None else " where they are read"
        raise ValueError(f"{name} must be finite{scope}: {n_bad} of {x.numel()} entries are NaN or inf")
    return x


def check_float_pair(rewards, next_values, next_values_name: str):
    """``rewards`` and ``next_values`` checked with :func:`check_float_tensor` and cast to one floating
    dtype, the wider of the two."""
    rewards = check_float_tensor(rewards, "rewards")
    next_values = check_float_tensor(next_values, next_values_name)
    dtype = torch.promote_types(rewards.dtype, next_values.dtype)
    return rewards.to(dtype), next_values.to(dtype)


def check_flags(x, name: str):
    """``x`` as a bool tensor; numeric 0/1 flags are accepted."""
    if x is None:
        raise ValueError(f"{name} is required, got None")
    x = torch.as_tensor(x)
    if x.dtype != torch.bool:
        if not ((x == 0) | (x == 1)).all():
            raise ValueError(f"{name} must be boolean flags (or 0/1), got values other than 0 and 1")
        x = x != 0
    return x


def check_same_shape(expected_shape, **tensors) -> None:
    """Every tensor has the shape of ``rewards``, ``expected_shape`` = ``[*B, T]`` with time last."""
    if len(expected_shape) == 0:
        raise ValueError("rewards must have shape [*B, T] (time last), got a scalar")
    for name, tensor in tensors.items():
        if tensor.shape != expected_shape:
            hint = ""
            if tensor.shape == expected_shape + (1,) or tensor.shape + (1,) == expected_shape:
                hint = " (TorchRL stores rewards and done flags as [*B, T, 1]: squeeze the last dim first)"
            raise ValueError(
                f"{name} has shape {tuple(tensor.shape)} but rewards has shape {tuple(expected_shape)}; "
                f"every per-step input must have the same shape [*B, T], time last{hint}"
            )


def check_action_values(q_values, per_step_shape, name: str):
    """``q_values`` as a floating tensor of shape ``[*per_step_shape, A]`` (``Q(s, ·)`` of every step)."""
    q_values = check_float_tensor(q_values, name)
    if q_values.shape[:-1] != per_step_shape or q_values.ndim == 0:
        raise ValueError(
            f"{name} must have shape [*B, T, A] = {tuple(per_step_shape)} + (A,) to match rewards "
            f"{tuple(per_step_shape)}, got {tuple(q_values.shape)}"
        )
    return q_values


def check_probabilities(probabilities, expected_shape, name: str):
    """``probabilities`` as a floating tensor of ``expected_shape`` whose rows (the last dim) are
    non-negative, finite and sum to 1 within :data:`PROBABILITY_ATOL`."""
    probabilities = check_float_tensor(probabilities, name)
    if probabilities.shape != expected_shape:
        raise ValueError(
            f"{name} must have the shape of the action values, {tuple(expected_shape)}, "
            f"got {tuple(probabilities.shape)}"
        )
    check_probability_rows(probabilities, name)
    return probabilities


def check_probability_rows(probabilities, name: str):
    """Check that the rows (the last dim) of the floating tensor ``probabilities`` are non-negative, finite and
    sum to 1 within :data:`PROBABILITY_ATOL`; returns their sums (e.g. to renormalise exactly)."""
    if not torch.isfinite(probabilities).all() or (probabilities < 0).any():
        raise ValueError(f"{name} has negative or non-finite probabilities")
    sums = probabilities.sum(-1)
    off = (sums - 1).abs() > PROBABILITY_ATOL
    if off.any():
        index = off.nonzero()[0].tolist()
        raise ValueError(
            f"rows of {name} must sum to 1 over actions (the last dim): {name}[{', '.join(map(str, index))}, :] "
            f"sums to {sums[tuple(index)].item():.6g}"
        )
    return sums


def check_tensor_in_range(value, name: str, low: float, high: float, *, open_low: bool = False):
    """``value`` (a number or a tensor) as a floating tensor after checking that every entry lies in
    ``[low, high]`` (``(low, high]`` with ``open_low``); ``high`` may be ``inf`` (then the interval is open)."""
    interval = f"{'(' if open_low else '['}{low:g}, {high:g}{')' if high == float('inf') else ']'}"
    try:
        tensor = torch.as_tensor(value)
    except (TypeError, ValueError, RuntimeError):
        raise ValueError(f"{name} must be a number in {interval}, got {value!r}") from None
    if tensor.dtype == torch.bool or tensor.is_complex():
        raise ValueError(f"{name} must be a number in {interval}, got {value!r}")
    if not tensor.is_floating_point():
        tensor = tensor.to(torch.get_default_dtype())
    below = tensor <= low if open_low else tensor < low
    if not tensor.isfinite().all() or below.any() or (tensor > high).any():
        distinct = tensor.unique().tolist()
        shown = (f"{distinct[0]:g}" if len(distinct) == 1 else
                 "[" + ", ".join(f"{v:g}" for v in distinct[:5]) + (", ...]" if len(distinct) > 5 else "]"))
        raise ValueError(f"{name} must lie in {interval}, got {shown}")
    return tensor


def check_lambda(lmbda, rewards):
    """λ of a λ-return as a float in [0, 1], or as a tensor of the shape of ``rewards`` ``[*B, T]`` (one λ
    per step), then in ``rewards``' device and dtype."""
    if isinstance(lmbda, torch.Tensor) and lmbda.ndim > 0:
        lmbda = check_float_tensor(lmbda, "lmbda")
        if lmbda.shape != rewards.shape:
            raise ValueError(
                f"lmbda as a tensor must have the shape of rewards, {tuple(rewards.shape)} ([*B, T], one λ "
                f"per step), got {tuple(lmbda.shape)}"
            )
        if not ((lmbda >= 0) & (lmbda <= 1)).all():  # also rejects NaN
            raise ValueError(
                f"lmbda must lie in [0, 1] at every step, got values from {lmbda.min().item()} to "
                f"{lmbda.max().item()}"
            )
        return lmbda.to(device=rewards.device, dtype=rewards.dtype)
    return check_unit_interval(lmbda, "lmbda")


def check_indices(x, n: int, name: str, what: str = "indices", hint: str = ""):
    """``x`` as an int64 tensor after checking that it holds integer ``what`` in ``[0, n - 1]``.

    A floating, complex or bool tensor is refused with a ``ValueError`` (``hint``, if given, is added: what
    to use instead); values outside the range with an :class:`IndexRangeError` (a ``ValueError`` and an
    ``IndexError``) naming ``name`` and the range. One reduction (``aminmax``) for the range, not a Python
    loop.
    """
    x = torch.as_tensor(x)
    if x.is_floating_point() or x.is_complex() or x.dtype == torch.bool:
        raise ValueError(f"{name} must hold integer {what} in [0, {n - 1}], got dtype {x.dtype}"
                         + (f". {hint}" if hint else ""))
    if x.numel():
        low, high = (v.item() for v in torch.aminmax(x))
        if low < 0 or high >= n:
            raise IndexRangeError(f"{name} must hold {what} in [0, {n - 1}], got values from {low} to {high}")
    return x.long()
