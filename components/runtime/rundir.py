"""The output folder of one recipe run: config, metrics, plots, summary.

Every recipe uses it the same way::

    config = parse_config(Config, argv)
    with RunDir.create("value_iteration", config) as run:
        for sweep in range(config.max_sweeps):
            ...
            run.log(sweep=sweep, delta=delta)
        run.save_figure(fig, "values")
        return run.write_summary(sweeps=sweep + 1)

The folder then holds

* ``config.json``  -- the config the run was started with,
* ``metrics.csv``  -- one row per :meth:`RunDir.log` call, written to disk at once,
* ``summary.json`` -- ``recipe``, ``task``, ``seed``, ``status``, ``env_steps``, ``episodes``,
  ``wall_time_s`` and the recipe's results. It is written even when the run crashes
  (``status: "failed"`` plus ``error``) or is stopped with Ctrl-C (``status: "interrupted"``),
* PNG figures, JSON and text files the recipe saves.
"""

from __future__ import annotations

import csv
import dataclasses
import enum
import json
import os
import pathlib
import re
import sys
import tempfile
import time

import numpy as np
import torch
from tqdm import tqdm

from .loggers import check_loggers, open_run_logger
from .plots import use_agg_backend

__all__ = ["RunDir", "Timer", "to_jsonable", "RUNS_ROOT"]

RUNS_ROOT = pathlib.Path("runs")
"""Default parent of all run folders, relative to the current directory."""


class Timer:
    """A wall clock that starts when created. ``elapsed()`` returns seconds as a float."""

    def __init__(self):
        self.start = time.perf_counter()

    def elapsed(self) -> float:
        return time.perf_counter() - self.start


# ----------------------------------------------------------------------------------------------
# Converting values for JSON and CSV
# ----------------------------------------------------------------------------------------------


def to_jsonable(obj):
    """Return ``obj`` with tensors, NumPy values, paths and dataclasses turned into JSON types.

    Tensors and arrays become (nested) lists, or a plain number when they hold one element
    and have no dimensions. Dict keys become strings. NaN and infinity stay floats (Python's
    ``json`` writes them as ``NaN`` / ``Infinity`` and reads them back).

    Raises:
        TypeError: for a type it does not know, naming the type.
    """
    if obj is None or isinstance(obj, (bool, int, float, str)):
        return obj
    if isinstance(obj, torch.Tensor):
        return obj.detach().cpu().tolist()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):  # np.float32(1.5), np.int64(3), np.bool_(True), ...
        return obj.item()
    if isinstance(obj, pathlib.PurePath):
        return str(obj)
    if isinstance(obj, enum.Enum):
        return to_jsonable(obj.value)
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return to_jsonable(dataclasses.asdict(obj))
    if isinstance(obj, dict):
        return {str(key): to_jsonable(value) for key, value in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(value) for value in obj]
    raise TypeError(f"cannot convert a {type(obj).__name__} to JSON: {obj!r}")


def _to_csv_value(key: str, value):
    """A single number or string for one metrics.csv cell (one-element tensors become numbers)."""
    if isinstance(value, (torch.Tensor, np.ndarray)):
        n_entries = value.numel() if isinstance(value, torch.Tensor) else value.size
        if n_entries == 1:
            return value.item()
        raise ValueError(
            f"metric {key!r} must be a single number, got a tensor of shape {tuple(value.shape)}; "
            "log a reduction such as .mean() instead"
        )
    if isinstance(value, np.generic):
        return value.item()
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    raise ValueError(f"metric {key!r} must be a number or a string, got {type(value).__name__}")


def _atomic_write_text(path: pathlib.Path, text: str) -> None:
    """Write ``text`` to a temporary file next to ``path``, then rename it over ``path``.

    A crash in the middle leaves either the old file or the new one, never half a file.
    """
    fd, tmp_name = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as file:
            file.write(text)
        os.replace(tmp_name, path)
    except BaseException:
        if os.path.exists(tmp_name):
            os.remove(tmp_name)
        raise


def _folder_name(text: str) -> str:
    """``text`` with every character that is awkward in a folder name replaced by ``_``."""
    return re.sub(r"[^A-Za-z0-9._-]", "_", text) or "run"


def _claim_folder(wanted: pathlib.Path) -> pathlib.Path:
    """Create and return ``wanted``, or ``wanted-1``, ``wanted-2``, ... if it is already used.

    An existing *empty* folder counts as free (so ``--out`` may point at a folder made for it).
    ``mkdir`` either creates a folder or fails, so two runs started at the same moment never
    get the same folder.
    """
    wanted.parent.mkdir(parents=True, exist_ok=True)
    suffix = 0
    while True:
        candidate = wanted if suffix == 0 else wanted.with_name(f"{wanted.name}-{suffix}")
        try:
            candidate.mkdir()
            return candidate
        except FileExistsError:
            if candidate.is_dir() and not any(candidate.iterdir()):
                return candidate
        suffix += 1


# ----------------------------------------------------------------------------------------------
# RunDir
# ----------------------------------------------------------------------------------------------


class RunDir:
    """The output folder of one recipe run. Use it as a context manager (``with ... as run``).

    Attributes:
        path: the folder.
        recipe: the recipe name.
        config: the config the run was created with.
        results: a dict the recipe may fill as it goes (``run.results["best_return"] = ...``).
            If the run crashes or is interrupted, these are what ``summary.json`` reports.
        timer: wall clock started by :meth:`create`.
    """

    def __init__(self, path: pathlib.Path, recipe: str, config):
        """Use :meth:`create` instead; this only stores the arguments."""
        self.path = pathlib.Path(path)
        self.recipe = recipe
        self.config = config
        self.results: dict = {}
        self.timer = Timer()
        self.summary_written = False
        self._metrics_file = None
        self._metrics_writer = None
        self._metric_keys: list[str] = []
        self._progress_bars: list = []
        self.logger = None  # the run's TensorBoard / W&B trackers (--logger), set by create()

    # --- creation -----------------------------------------------------------------------------

    @classmethod
    def create(cls, recipe: str, config) -> "RunDir":
        """Make the run folder, write ``config.json`` and start the wall clock.

        The folder is ``config.out`` if set, else ``runs/<recipe>/<task>-seed<seed>``. If it
        already exists and is not empty, the first free ``<folder>-1``, ``<folder>-2``, ... is
        used instead: a previous run is never overwritten. The folder used is printed to stderr.

        Also selects matplotlib's non-interactive "Agg" backend if no backend was chosen yet
        (see :func:`components.runtime.plots.use_agg_backend`).
        """
        out = getattr(config, "out", None)
        if out is None:
            task = getattr(config, "task", "") or "run"
            seed = getattr(config, "seed", 0)
            out = RUNS_ROOT / _folder_name(recipe) / f"{_folder_name(task)}-seed{seed}"
        check_loggers(getattr(config, "logger", ()))  # --logger: refuse a missing package before any folder exists
        path = _claim_folder(pathlib.Path(out))
        use_agg_backend()
        run = cls(path, recipe, config)
        run.save_json("config.json", config)
        run.logger = open_run_logger(path, recipe, config)  # --logger: TensorBoard / W&B (None for csv)
        print(f"[{recipe}] writing to {path}", file=sys.stderr)
        return run

    # --- context manager ----------------------------------------------------------------------

    def __enter__(self) -> "RunDir":
        return self

    def __exit__(self, exc_type, exc, traceback) -> bool:
        """Write ``summary.json`` whatever happened, close files, and let any exception go on.

        * no exception: status ``"finished"`` (only if :meth:`write_summary` was not called),
        * ``KeyboardInterrupt`` (Ctrl-C): status ``"interrupted"``,
        * any other exception: status ``"failed"``.

        After an exception, ``error`` holds ``"TypeName: message"``.
        """
        try:
            if exc_type is None:
                if not self.summary_written:
                    self.write_summary()
            else:
                status = "interrupted" if issubclass(exc_type, KeyboardInterrupt) else "failed"
                error = f"{exc_type.__name__}: {exc}" if str(exc) else exc_type.__name__
                try:
                    self._write_summary_file(status, self.results, error=error)
                except Exception as summary_error:  # never hide the original exception
                    print(f"[{self.recipe}] could not write summary.json: {summary_error}", file=sys.stderr)
        finally:
            self.close()
        return False  # re-raise the exception, if any

    def close(self) -> None:
        """Close the progress bars and metrics.csv. Safe to call more than once."""
        for bar in self._progress_bars:
            bar.close()
        self._progress_bars = []
        if self._metrics_file is not None:
            self._metrics_file.close()
            self._metrics_file = None
            self._metrics_writer = None
        if self.logger is not None:  # --logger: flush and close TensorBoard / W&B
            self.logger.close()

    # --- metrics ------------------------------------------------------------------------------

    def log(self, **metrics) -> None:
        """Append one row to ``metrics.csv`` and flush it to disk at once.

        The columns are the keys of the first row. A later row may bring new keys: they are
        added as new columns at the right (the file is rewritten once with the wider header;
        earlier rows get empty cells there). A row that lacks some columns gets empty cells.
        Values must be numbers, strings, or one-element tensors/arrays.

        Read it back with ``csv.DictReader`` (all values come back as strings) or
        ``pandas.read_csv``.
        """
        if not metrics:
            return
        row = {key: _to_csv_value(key, value) for key, value in metrics.items()}
        new_keys = [key for key in row if key not in self._metric_keys]
        if self._metrics_writer is None or new_keys:
            self._open_metrics(self._metric_keys + new_keys)
        self._metrics_writer.writerow(row)
        self._metrics_file.flush()
        if self.logger is not None:  # --logger: the same row to TensorBoard / W&B
            self.logger.log_row(row)

    def _open_metrics(self, keys: list[str]) -> None:
        """(Re)open metrics.csv for appending with columns ``keys``.

        If the file already has rows with fewer columns, rewrite it with the new header first.
        """
        metrics_path = self.path / "metrics.csv"
        if self._metrics_file is not None:
            self._metrics_file.close()
        old_rows = []
        if metrics_path.exists():
            with open(metrics_path, newline="", encoding="utf-8") as file:
                old_rows = list(csv.DictReader(file))
        with open(metrics_path, "w", newline="", encoding="utf-8") as file:
            writer = csv.DictWriter(file, fieldnames=keys)
            writer.writeheader()
            writer.writerows(old_rows)
        self._metric_keys = list(keys)
        self._metrics_file = open(metrics_path, "a", newline="", encoding="utf-8")
        self._metrics_writer = csv.DictWriter(self._metrics_file, fieldnames=self._metric_keys)

    # --- files --------------------------------------------------------------------------------

    def save_figure(self, fig, name: str, dpi: int = 120) -> pathlib.Path:
        """Save a matplotlib figure as ``<name>.png`` (``.png`` added if missing), then close it."""
        import matplotlib.pyplot as plt

        path = self.path / (name if name.endswith(".png") else f"{name}.png")
        fig.savefig(path, dpi=dpi, bbox_inches="tight")
        plt.close(fig)
        return path

    def save_json(self, name: str, obj) -> pathlib.Path:
        """Write ``obj`` as indented JSON (see :func:`to_jsonable`), atomically."""
        path = self.path / name
        _atomic_write_text(path, json.dumps(to_jsonable(obj), indent=2) + "\n")
        return path

    def save_text(self, name: str, text: str) -> pathlib.Path:
        """Write a text file, atomically."""
        path = self.path / name
        _atomic_write_text(path, text)
        return path

    def save_checkpoint(self, obj, name: str = "checkpoint.pt") -> pathlib.Path:
        """``torch.save`` ``obj`` (e.g. a dict of state_dicts), atomically.

        Because the new file replaces the old one only once it is complete, a crash while saving
        keeps the last good checkpoint.
        """
        path = self.path / name
        tmp_path = path.with_name(f".{path.name}.tmp")
        torch.save(obj, tmp_path)
        os.replace(tmp_path, path)
        return path

    # --- summary ------------------------------------------------------------------------------

    @property
    def wall_time_s(self) -> float:
        """Seconds since :meth:`create`."""
        return self.timer.elapsed()

    def write_summary(self, **results) -> dict:
        """Write ``summary.json`` with status ``"finished"`` and return it as a dict.

        ``results`` are merged into :attr:`results` first. The summary holds ``recipe``, ``task``,
        ``seed``, ``status``, ``env_steps``, ``episodes``, ``wall_time_s``, then every result.
        ``env_steps`` and ``episodes`` are 0 unless given (planning recipes take no env steps).
        """
        self.results.update(results)
        summary = self._write_summary_file("finished", self.results)
        self.summary_written = True
        return summary

    def _write_summary_file(self, status: str, results: dict, error: str | None = None) -> dict:
        summary = {
            "recipe": self.recipe,
            "task": getattr(self.config, "task", ""),
            "seed": getattr(self.config, "seed", 0),
            "status": status,
            "env_steps": 0,
            "episodes": 0,
            "wall_time_s": 0.0,
        }
        summary.update(results)
        # These are the run's facts; a result with the same name does not replace them.
        summary["recipe"] = self.recipe
        summary["task"] = getattr(self.config, "task", "")
        summary["seed"] = getattr(self.config, "seed", 0)
        summary["status"] = status
        summary["wall_time_s"] = round(self.wall_time_s, 3)
        if error is not None:
            summary["error"] = error
        summary = to_jsonable(summary)
        self.save_json("summary.json", summary)
        return summary

    # --- progress bars ------------------------------------------------------------------------

    def progress(self, total: int | None = None, desc: str = "", unit: str = "it"):
        """A tqdm progress bar on stderr, hidden when ``config.progress`` is False or stderr is not a terminal.

        Use ``bar.update(n)`` and ``bar.set_postfix(loss=...)``. A hidden bar accepts the same
        calls and does nothing. Bars are closed when the run ends.
        """
        bar = tqdm(
            total=total,
            desc=desc,
            unit=unit,
            # None: tqdm hides the bar when stderr is not a terminal (CI logs, pipes).
            disable=None if getattr(self.config, "progress", True) else True,
            file=sys.stderr,
            dynamic_ncols=True,
        )
        self._progress_bars.append(bar)
        return bar

    def __repr__(self) -> str:
        return f"RunDir({str(self.path)!r})"
