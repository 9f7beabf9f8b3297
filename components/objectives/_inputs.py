"""Reading a loss's per-step inputs from a TensorDict: one rule for every loss over trajectories."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey


def per_step_entry(tensordict: TensorDictBase, key: NestedKey, owner: str) -> torch.Tensor:
    """``tensordict[key]`` as ``[*B, T]`` (the batch shape): TorchRL's trailing dim of 1 (rewards, flags,
    scalar actions) is dropped.

    Raises:
        KeyError: the key is missing (naming ``owner``, the loss that needs it).
        ValueError: the entry has another number of elements than the batch.
    """
    value = tensordict.get(key, None)
    if value is None:
        raise KeyError(f"{owner} needs {key!r} in the input")
    shape = tensordict.batch_size
    if value.shape != shape:
        if value.numel() != shape.numel():
            raise ValueError(f"{key!r} must have shape {list(shape)} (or with a trailing 1), got {list(value.shape)}")
        value = value.reshape(shape)
    return value
