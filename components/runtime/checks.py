"""Checks that stop training as soon as numbers go bad."""

from __future__ import annotations

import math
import numbers

import numpy as np
import torch
from tensordict import TensorDictBase

__all__ = ["NonFiniteError", "check_finite"]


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
    and named like ``batch[('next', 'reward')]``). Keys are checked in the order given.

    Raises:
        NonFiniteError: names the step and the key, e.g.
            ``"non-finite value in 'loss' at step 120: 1 of 1 entries are NaN or inf"``.
    """
    for key, value in tensors.items():
        if isinstance(value, TensorDictBase):
            # Nested keys are tuples such as ("next", "reward"): name them batch[('next', 'reward')].
            leaves = [
                (f"{key}[{sub_key!r}]", leaf)
                for sub_key, leaf in value.items(include_nested=True, leaves_only=True)
            ]
        else:
            leaves = [(key, value)]
        for name, leaf in leaves:
            n_bad, n_total = _count_non_finite(leaf)
            if n_bad:
                raise NonFiniteError(
                    f"non-finite value in '{name}' at step {step}: "
                    f"{n_bad} of {n_total} entries are NaN or inf",
                    step=step,
                    key=name,
                )
