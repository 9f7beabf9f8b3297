"""Statistics over independent runs: the standard error that every plot band, table and reproduction check uses,
the RMS error of value estimates, and the moving average of learning curves."""

from __future__ import annotations

import torch

__all__ = ["moving_average", "rms_error", "standard_error"]


def standard_error(values, dim: int = 0) -> float | torch.Tensor:
    """Standard error of the mean over independent runs along ``dim``: sample std / sqrt(n); 0 for one run.

    Returns a float for 1-D input, else a tensor. The same definition as the bands of :func:`plot_curves`.
    """
    values = torch.as_tensor(values, dtype=torch.float64)
    n = values.shape[dim]
    se = values.std(dim=dim) / n ** 0.5 if n > 1 else torch.zeros_like(values.select(dim, 0))
    return se.item() if se.ndim == 0 else se


def rms_error(values: torch.Tensor, true_values: torch.Tensor, live: torch.Tensor) -> torch.Tensor:
    """Root mean squared error of ``values`` over the states ``live`` (``[S]`` bool, e.g. the non-terminal
    ones), one number per run: ``[..., S] -> [...]`` (S&B Figures 6.2, 7.2, 12.3)."""
    return (values - true_values).pow(2)[..., live].mean(-1).sqrt()


def moving_average(curves: torch.Tensor, window: int = 10) -> torch.Tensor:
    """Trailing moving average of ``window`` points over the last dimension of ``curves`` ``[runs, T]`` (before
    the first point the curve is extended with its first value); the book smooths its Figure 6.4 curves this way."""
    kernel = torch.ones(1, 1, window, dtype=curves.dtype) / window
    padded = torch.nn.functional.pad(curves.unsqueeze(1), (window - 1, 0), mode="replicate")
    return torch.nn.functional.conv1d(padded, kernel).squeeze(1)
