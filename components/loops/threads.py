"""Run small-tensor loops on one CPU thread.

Tabular and linear agents step through thousands of tiny tensor operations (a few thousand numbers
each). Splitting such an operation over two threads costs more in synchronisation than it saves
(:doc:`/benchmarks`). Deep-learning recipes with big matrices should keep the default.
"""

from __future__ import annotations

import contextlib

import torch

__all__ = ["single_thread", "torch_threads"]


@contextlib.contextmanager
def torch_threads(n: int):
    """``with torch_threads(n): ...`` runs the block with ``torch.set_num_threads(n)``, then restores (a deep
    recipe's ``--threads``)."""
    previous = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(previous)


def single_thread():
    """``with single_thread(): ...`` runs the block with ``torch.set_num_threads(1)``, then restores."""
    return torch_threads(1)
