"""Plots every recipe shares: learning curves averaged over independent runs, episodes against time steps.

Recipes run without a screen and save PNGs, so :func:`use_agg_backend` (called by
``RunDir.create``) picks matplotlib's non-interactive "Agg" backend unless a backend was
already chosen (``MPLBACKEND``, a matplotlibrc, a notebook, or an earlier ``plt.figure()``).
"""

from __future__ import annotations

import os

import matplotlib
import numpy as np
import torch

__all__ = ["episodes_vs_steps", "plot_curves", "plot_greedy_and_training_returns", "use_agg_backend"]


def use_agg_backend() -> None:
    """Select matplotlib's "Agg" backend, unless a backend has been chosen already.

    Agg draws to files only: no window ever opens, and it works on machines without a display.
    """
    if "MPLBACKEND" in os.environ:
        return
    try:
        current = matplotlib.get_backend(auto_select=False)  # None: nothing chosen yet
    except TypeError:  # matplotlib < 3.10 has no auto_select argument
        current = matplotlib.rcParams._get_backend_or_none()
    if current is None:
        matplotlib.use("Agg")


def _as_numpy(values) -> np.ndarray:
    if isinstance(values, torch.Tensor):
        values = values.detach().cpu()
    return np.asarray(values, dtype=float)


def plot_curves(
    x,
    ys: dict,
    xlabel: str = "",
    ylabel: str = "",
    title: str = "",
    *,
    ax=None,
):
    """Plot one curve per entry of ``ys``: the mean over runs with a shaded ±1 standard-error band.

    Args:
        x: the x values, shape ``[T]`` (tensor, array or list), or ``None`` for ``0 .. T-1``.
        ys: label -> values of shape ``[runs, T]`` (one row per independent run) or ``[T]``
            (a single run). With more than one run the line is the mean over runs and the band
            is mean ± standard error (sample standard deviation / sqrt(runs)). A single run
            is drawn as a plain line.
        xlabel, ylabel, title: axis labels and title.
        ax: draw into these axes instead of a new figure.

    Returns:
        The matplotlib ``Figure``. Save it with ``run.save_figure(fig, "name")``.

    Raises:
        ValueError: if a curve is not 1-D or 2-D, or its length differs from ``x``'s.
    """
    import matplotlib.pyplot as plt

    if ax is None:
        fig, ax = plt.subplots(figsize=(6.4, 4.0))
    else:
        fig = ax.figure

    run_counts = set()
    for label, values in ys.items():
        values = _as_numpy(values)
        if values.ndim == 1:
            values = values[None, :]  # one run
        if values.ndim != 2:
            raise ValueError(
                f"curve {label!r} must have shape [runs, T] or [T], got {tuple(values.shape)}"
            )
        n_runs, length = values.shape
        xs = np.arange(length) if x is None else _as_numpy(x)
        if xs.shape != (length,):
            raise ValueError(
                f"curve {label!r} has {length} points but x has shape {tuple(xs.shape)}"
            )
        mean = values.mean(axis=0)
        (line,) = ax.plot(xs, mean, label=label)
        if n_runs > 1:
            run_counts.add(n_runs)
            stderr = values.std(axis=0, ddof=1) / np.sqrt(n_runs)
            ax.fill_between(xs, mean - stderr, mean + stderr, color=line.get_color(), alpha=0.2, linewidth=0)

    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    if title:
        ax.set_title(title)
    if ys:
        ax.legend()
    if run_counts:  # say what the band means, in the corner of the plot
        over = f" over {run_counts.pop()} runs" if len(run_counts) == 1 else ""
        ax.text(0.99, 0.01, f"mean ± 1 standard error{over}", transform=ax.transAxes,
                ha="right", va="bottom", fontsize="small", color="0.4")
    ax.grid(alpha=0.3)
    return fig


def episodes_vs_steps(steps_so_far: torch.Tensor, label: str, task: str):
    """S&B Figure 6.3: episodes completed (y) against time steps (x), mean over runs.

    ``steps_so_far`` ``[runs, K]``: the time step at which each run's k-th episode ended.
    """
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.5, 3.6))
    episodes = torch.arange(1, steps_so_far.shape[1] + 1)
    ax.plot(steps_so_far.mean(0).numpy(), episodes.numpy(), label=label)
    ax.set_xlabel("time steps")
    ax.set_ylabel("episodes")
    ax.set_title(f"{label} on {task}")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    return fig


def plot_greedy_and_training_returns(evaluations, history, title: str, *, greedy_label: str = "greedy policy",
                                     training_label: str = "training episodes"):
    """A deep recipe's ``returns.png``: the greedy evaluations ``[(env_steps, return), ...]`` as a curve and the
    training episodes ``[(env_steps, return), ...]`` as dots, against env steps."""
    x = torch.tensor([e[0] for e in evaluations])
    fig = plot_curves(x, {greedy_label: torch.tensor([[e[1] for e in evaluations]])}, "env steps", "return", title)
    if history:
        steps, returns = torch.tensor(history).T
        fig.axes[0].plot(steps, returns, ".", alpha=0.4, label=training_label)
        fig.axes[0].legend()
    return fig
