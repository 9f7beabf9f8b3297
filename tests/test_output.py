"""Stray output: what the kit prints besides its own results (issue 23, items 6 and 9)."""

from __future__ import annotations

import ast
import logging
import pathlib
import re

import pytest
import torch
from tensordict import TensorDict

ROOT = pathlib.Path(__file__).resolve().parents[1]
TUTORIALS = sorted((ROOT / "docs" / "tutorials").glob("plot_*.py"))

# Calls that return None, so sphinx-gallery has nothing to echo when a cell ends with one.
SILENT_CALLS = {"print", "show", "tight_layout", "set_xscale", "set_yscale", "savefig", "close"}


def _cells(path: pathlib.Path) -> list[str]:
    return re.split(r"^# %%.*$", path.read_text(), flags=re.M)


@pytest.mark.parametrize("path", TUTORIALS, ids=lambda p: p.stem)
def test_tutorial_cells_do_not_end_with_an_echoed_expression(path):
    """sphinx-gallery prints the repr of a cell's last expression (``<Figure size ...>``, ``(-100.0, 0.0)``)."""
    for cell in _cells(path):
        body = ast.parse(cell).body
        if not body or not isinstance(body[-1], ast.Expr) or isinstance(body[-1].value, ast.Constant):
            continue
        last = body[-1].value
        name = None
        if isinstance(last, ast.Call):
            name = last.func.attr if isinstance(last.func, ast.Attribute) else getattr(last.func, "id", None)
        assert name in SILENT_CALLS, f"{path.name}: a cell ends with `{ast.unparse(last)[:80]}`, whose value is echoed"


def test_replay_buffer_does_not_log_storage_initialisation():
    """TorchRL's "Initialized LazyTensorStorage" INFO line is dropped; its other records still pass."""
    from components.data import make_replay_buffer

    records: list[logging.LogRecord] = []

    class Keep(logging.Handler):
        def emit(self, record):
            records.append(record)

    torchrl_logger = logging.getLogger("torchrl")
    handler, level = Keep(level=logging.DEBUG), torchrl_logger.level
    torchrl_logger.addHandler(handler)
    torchrl_logger.setLevel(logging.INFO)
    try:
        buffer = make_replay_buffer(16, 4)
        buffer.extend(TensorDict({"observation": torch.zeros(8, 3)}, batch_size=[8]))
        torchrl_logger.info("another message")
    finally:
        torchrl_logger.removeHandler(handler)
        torchrl_logger.setLevel(level)
    messages = [r.getMessage() for r in records]
    assert messages == ["another message"], messages
