"""Seeding: one call that makes a run reproducible on the same machine."""

from __future__ import annotations

import random

import numpy as np
import torch

from components.checks import check_seed

__all__ = ["seed_everything", "global_random_states", "restore_global_random_states"]


def seed_everything(seed: int) -> torch.Generator:
    """Seed Python's ``random``, NumPy's global generator and torch's global generator.

    Args:
        seed: an int in ``[0, 2**63 - 1]`` (:func:`components.checks.check_seed`, the range every
            recipe's ``--seed`` takes). NumPy's global generator only accepts ``0 <= seed < 2**32``,
            so it gets ``seed % 2**32``.

    Returns:
        A fresh ``torch.Generator`` seeded with ``seed``. Pass it to the parts that draw random
        numbers (``torch.rand(..., generator=g)``) when you want their stream to be independent
        of everything else that uses the global generator.
    """
    if isinstance(seed, bool) or not isinstance(seed, int):
        raise TypeError(f"seed must be an int, got {type(seed).__name__}: {seed!r}")
    check_seed(seed, "seed")
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)
    generator = torch.Generator()
    generator.manual_seed(seed)
    return generator


def global_random_states() -> dict:
    """The states of Python's ``random``, NumPy's global and torch's global generator, for a checkpoint."""
    return {"python": random.getstate(), "numpy": np.random.get_state(), "torch": torch.get_rng_state()}


def restore_global_random_states(states: dict) -> None:
    """Restore what :func:`global_random_states` returned, so a resumed run draws the numbers it would have."""
    random.setstate(states["python"])
    np.random.set_state(states["numpy"])
    torch.set_rng_state(states["torch"])
