"""Random trajectory flags shared by the tests of the functional layer (not a test module)."""

from __future__ import annotations

import torch


def random_flags(shape, generator: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    """``done`` and ``terminated`` ``[*B, T]`` (at least 3 rows): random episode ends, and the cases every
    return must handle: with ``T >= 7`` a termination and a truncation in the middle of every row, and the
    three ways a trajectory ends in rows 0-2: cut while the episode runs, truncated, terminated."""
    T = shape[-1]
    done = torch.rand(shape, generator=generator) < 0.3
    terminated = done & (torch.rand(shape, generator=generator) < 0.5)
    flat_done, flat_terminated = done.view(-1, T), terminated.view(-1, T)
    if T >= 7:
        flat_done[:, T // 3] = flat_terminated[:, T // 3] = True
        flat_done[:, 2 * T // 3], flat_terminated[:, 2 * T // 3] = True, False
    flat_done[0, -1], flat_terminated[0, -1] = False, False
    flat_done[1, -1], flat_terminated[1, -1] = True, False
    flat_done[2, -1], flat_terminated[2, -1] = True, True
    return done, terminated
