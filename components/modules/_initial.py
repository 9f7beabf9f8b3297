"""The initial values of tables and linear heads: ``init`` (a number or a tensor) filled into a new
parameter of a given shape, with the checks both share."""

from __future__ import annotations

import torch

from components.checks import check_allocation, check_finite_number


def filled(init: torch.Tensor, shape, what: str, shape_text: str) -> torch.Tensor:
    """A new tensor of ``shape`` filled by broadcasting ``init`` (already in the wanted dtype).

    Refuses, with a ``ValueError`` naming ``init`` or the shape: a NaN or infinite ``init`` (checked
    before the copy, so it costs nothing for a number), an ``init`` that does not broadcast to ``shape``,
    and a ``shape`` that needs more memory than the machine has (instead of an allocator error).

    Args:
        what: the thing being built, for the memory message ("the Q-table", "the weights").
        shape_text: the names of the dimensions, e.g. ``"[*batch_shape, n_states, n_actions]"``.
    """
    if init.ndim == 0:
        check_finite_number(init.item(), "init")
    elif not torch.isfinite(init).all():
        raise ValueError("init must be finite (no NaN or infinity)")
    try:
        view = init.expand(shape)
    except RuntimeError:
        raise ValueError(f"init must be a number or a tensor broadcastable to {what}'s shape {list(shape)} "
                         f"({shape_text}), got shape {list(init.shape)}") from None
    check_allocation(shape, init.element_size(), what,
                     hint="use fewer independent runs (batch_shape; the recipes' --runs) or a smaller table")
    return view.clone()
