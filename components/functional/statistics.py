"""Statistics over independent runs: the standard error that every plot band, table and reproduction check uses."""

from __future__ import annotations

import torch

__all__ = ["standard_error"]


def standard_error(values, dim: int = 0) -> float | torch.Tensor:
    """Standard error of the mean over independent runs along ``dim``: sample std / sqrt(n); 0 for one run.

    Returns a float for 1-D input, else a tensor. The same definition as the bands of :func:`plot_curves`.
    """
    values = torch.as_tensor(values, dtype=torch.float64)
    n = values.shape[dim]
    se = values.std(dim=dim) / n ** 0.5 if n > 1 else torch.zeros_like(values.select(dim, 0))
    return se.item() if se.ndim == 0 else se
