"""Argument checks shared by every layer: each returns the clean value or raises a ``ValueError`` that
names the parameter and what is allowed. Imports nothing heavy, so the pure functional layer can use it.

The recipes' configs call the same functions with the flag as the name (``check_positive(lr, "--lr")``),
so a bad value is refused at parse time with the message a library user of the component gets.

Every check here refuses NaN: a comparison such as ``lr <= 0`` is False for NaN and lets it through, so
each check tests that the value lies *inside* its range (``not 0 < x``), never that it lies outside.
"""

from __future__ import annotations

import math
import operator
import os

__all__ = [
    "check_unit_interval",
    "check_discount",
    "check_choice",
    "check_non_negative",
    "check_positive",
    "check_finite_number",
    "check_interval",
    "check_all_in_interval",
    "check_count",
    "check_seed",
    "check_allocation",
    "SEED_MAX",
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


def check_all_in_interval(values, name: str, low: float, high: float):
    """``values`` (a tensor or array) after checking that every entry is a finite number in [``low``, ``high``]
    (per-run step sizes, per-step λ). NaN and infinities are refused; works without importing torch."""
    inside = (values >= low) & (values <= high) & (abs(values) != math.inf)  # NaN fails every comparison
    if not bool(inside.all()):
        text = f"[{low:g}, {high:g}]" if math.isfinite(high) else f"[{low:g}, inf)"
        raise ValueError(f"{name} must hold finite numbers in {text}, got values from {float(values.min()):g} to "
                         f"{float(values.max()):g}")
    return values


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
