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
  (``status: "failed"`` plus ``error``), is stopped with Ctrl-C (``status: "interrupted"``) or
  with SIGTERM (``status: "terminated"``); ``env_steps`` and ``episodes`` then report the progress
  the recipe recorded with :meth:`RunDir.record_progress`,
* PNG figures, JSON and text files the recipe saves.

The life of a run folder:

* **Claiming.** A folder belongs to the run that created its ``config.json`` with ``O_EXCL``
  (exactly one process can). A derived folder (``runs/<recipe>/<task>-seed<seed>``) that already
  exists is never reused, even if empty; an explicit ``--out`` that exists and is empty is
  claimed the same way. Either way a taken folder moves the run on to ``<folder>-1``, ``-2``, ...
  so runs started at the same moment always get distinct folders.
* **Signals.** While a run is open (main thread only) SIGTERM raises :class:`RunTerminated`, a
  subclass of ``KeyboardInterrupt``: every ``except KeyboardInterrupt`` path (saving a checkpoint)
  runs for SIGTERM too. Further SIGTERMs while the run is stopping are ignored (with a note on
  stderr), so that a scheduler repeating the signal cannot break the final save; SIGKILL still
  works. The previous SIGTERM handler is restored when the run closes.
* **Partial work.** :meth:`RunDir.keep` registers a function that saves what the run has so far
  (tables, curves); it is called every ``every_s`` seconds from :meth:`RunDir.record_progress`
  and once more if the run stops early (Ctrl-C, SIGTERM, an error).
* **Files.** JSON and text files are written atomically (temporary file, then rename), with the
  permissions of an ordinary new file (``0o666`` minus the umask). JSON never holds NaN or
  infinity: non-finite floats are written as ``null`` (standard JSON has no NaN), and any that
  slipped through would make ``json.dumps(..., allow_nan=False)`` fail loudly.
"""

from __future__ import annotations

import csv
import dataclasses
import enum
import json
import os
import pathlib
import math
import re
import signal
import sys
import tempfile
import threading
import time

import numpy as np
import torch
from tqdm import tqdm

from components.checks import NonFiniteError
from .loggers import check_loggers, open_run_logger
from .plots import use_agg_backend

__all__ = ["RunDir", "RunFolderError", "RunTerminated", "Timer", "json_text", "to_jsonable", "RUNS_ROOT"]

RUNS_ROOT = pathlib.Path("runs")
"""Default parent of all run folders, relative to the current directory."""

RUNS_CREATED: list[pathlib.Path] = []
"""Folders claimed by :meth:`RunDir.create` in this process, oldest first (the command line reads it
to say where a stopped run's files are)."""


class RunTerminated(KeyboardInterrupt):
    """The run received SIGTERM (from a scheduler, ``timeout``, ``kill``).

    A subclass of ``KeyboardInterrupt`` so that code that saves its work on Ctrl-C does the same here.
    """


class RunFolderError(ValueError):
    """The run folder (``--out``) cannot be used: the message names the path and what to do."""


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
    and have no dimensions. Dict keys become strings. NaN and infinity become ``None`` (JSON
    ``null``): bare ``NaN`` is not valid JSON and most readers refuse it.

    Raises:
        TypeError: for a type it does not know, naming the type.
    """
    if isinstance(obj, float):  # (np.float64 too: it subclasses float)
        return float(obj) if math.isfinite(obj) else None
    if obj is None or isinstance(obj, (bool, int, str)):
        return obj
    if isinstance(obj, torch.Tensor):
        return to_jsonable(obj.detach().cpu().tolist())
    if isinstance(obj, np.ndarray):
        return to_jsonable(obj.tolist())
    if isinstance(obj, np.generic):  # np.float32(1.5), np.int64(3), np.bool_(True), ...
        return to_jsonable(obj.item())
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


def json_text(obj) -> str:
    """``obj`` as indented JSON text (see :func:`to_jsonable`); never NaN or Infinity."""
    return json.dumps(to_jsonable(obj), indent=2, allow_nan=False) + "\n"


def _umask() -> int:
    """The process's umask: read from /proc on Linux; elsewhere set and put back (which a thread creating a
    file at that very moment could notice, hence /proc first)."""
    try:
        with open("/proc/self/status", encoding="ascii") as status:
            for line in status:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    umask = os.umask(0o022)
    os.umask(umask)
    return umask


def _new_file_mode() -> int:
    """The permissions ``open()`` gives a new file: ``0o666`` minus the process's umask."""
    return 0o666 & ~_umask()


def _atomic_write_text(path: pathlib.Path, text: str) -> None:
    """Write ``text`` to a temporary file next to ``path``, then rename it over ``path``.

    A crash in the middle leaves either the old file or the new one, never half a file. The file
    gets the mode of an ordinary new file (``mkstemp`` alone would give 0600).
    """
    fd, tmp_name = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        os.fchmod(fd, _new_file_mode())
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


def _try_claim(folder: pathlib.Path) -> bool:
    """Create ``folder/config.json`` with ``O_EXCL``; True if this process did (the folder is then ours)."""
    try:
        fd = os.open(folder / "config.json", os.O_WRONLY | os.O_CREAT | os.O_EXCL, _new_file_mode())
    except FileExistsError:
        return False
    os.close(fd)
    return True


def _claim_folder(wanted: pathlib.Path, explicit: bool) -> pathlib.Path:
    """Create and claim ``wanted``, or ``wanted-1``, ``wanted-2``, ... if it is taken; return it.

    A folder is claimed by creating its ``config.json`` with ``O_EXCL`` (:func:`_try_claim`), which
    exactly one process can do, so runs started at the same moment never share a folder. A folder
    this call creates is claimed at once; an existing folder only if it is the explicit ``--out``
    (``explicit``, not a ``-<n>`` variant) and empty, so that ``--out`` may point at a folder made for it.
    """
    wanted.parent.mkdir(parents=True, exist_ok=True)
    suffix = 0
    while True:
        candidate = wanted if suffix == 0 else wanted.with_name(f"{wanted.name}-{suffix}")
        try:
            candidate.mkdir()
            created = True
        except FileExistsError:
            created = False
        if created or (explicit and suffix == 0 and candidate.is_dir() and not any(candidate.iterdir())):
            if _try_claim(candidate):
                return candidate
        suffix += 1


def _claim_run_folder(out, recipe: str, config) -> pathlib.Path:
    """The run folder for ``config.out`` (or the derived default), claimed; :class:`RunFolderError` if impossible."""
    explicit = out is not None
    if explicit:
        wanted = pathlib.Path(out)
        if str(out) == "" or wanted.name in ("", "."):  # the parser reads --out "" as "."
            raise RunFolderError(f"--out must name a folder to create (or an empty one), got {str(out)!r} "
                                 "(--out \"\" reads as '.'); give a path such as runs/my-run")
    else:
        task = getattr(config, "task", "") or "run"
        seed = getattr(config, "seed", 0)
        wanted = RUNS_ROOT / _folder_name(recipe) / f"{_folder_name(task)}-seed{seed}"
    try:
        return _claim_folder(wanted, explicit)
    except OSError as error:
        what = f"--out {wanted}" if explicit else f"the run folder {wanted}"
        reason = error.strerror or str(error)
        if error.filename is not None and pathlib.Path(error.filename) != wanted:
            reason += f": {error.filename}"
        raise RunFolderError(f"cannot create {what} ({reason}); give --out a folder you can write to") from error


# ----------------------------------------------------------------------------------------------
# RunDir
# ----------------------------------------------------------------------------------------------


class RunDir:
    """The output folder of one recipe run. Use it as a context manager (``with ... as run``).

    Attributes:
        path: the folder.
        recipe: the recipe name.
        config: the config the run was created with.
        results: a dict the recipe may fill as it goes (``run.results["best_return"] = ...``, or
            :meth:`record_progress`). If the run crashes or is interrupted, these are what
            ``summary.json`` reports.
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
        self._keepers: list = []  # [save function, every_s, time of its last call]
        self._stopping = False
        self._previous_sigterm = None
        self._sigterm_installed = False

    # --- creation -----------------------------------------------------------------------------

    @classmethod
    def create(cls, recipe: str, config) -> "RunDir":
        """Make the run folder, write ``config.json`` and start the wall clock.

        The folder is ``config.out`` if set, else ``runs/<recipe>/<task>-seed<seed>``. If it is
        taken (it exists, and for ``--out``: is not empty or another run claimed it first), the
        first free ``<folder>-1``, ``<folder>-2``, ... is used instead: a previous run is never
        overwritten, and two runs never share a folder. The folder used is printed to stderr.

        In the main thread, also installs the SIGTERM handler (see the module docstring) until
        :meth:`close`. Selects matplotlib's non-interactive "Agg" backend if no backend was chosen
        yet (see :func:`components.io.plots.use_agg_backend`).

        Raises:
            RunFolderError: ``--out`` is empty or ``.``, or the folder cannot be created (naming
                ``--out``, the path and the reason), before anything is written.
        """
        check_loggers(getattr(config, "logger", ()))  # --logger: refuse a missing package before any folder exists
        path = _claim_run_folder(getattr(config, "out", None), recipe, config)
        RUNS_CREATED.append(path)
        use_agg_backend()
        run = cls(path, recipe, config)
        run.save_json("config.json", config)
        run.logger = open_run_logger(path, recipe, config)  # --logger: TensorBoard / W&B (None for csv)
        print(f"[{recipe}] writing to {path}", file=sys.stderr)
        run._install_sigterm_handler()
        return run

    # --- signals ------------------------------------------------------------------------------

    def _install_sigterm_handler(self) -> None:
        """Make SIGTERM raise :class:`RunTerminated` while this run is open (main thread only)."""
        if threading.current_thread() is not threading.main_thread():
            return  # signal handlers can only be set from the main thread
        self._previous_sigterm = signal.signal(signal.SIGTERM, self._on_sigterm)
        self._sigterm_installed = True

    def _on_sigterm(self, signum, frame) -> None:
        if self._stopping:  # already stopping: let the save in progress finish
            print(f"[{self.recipe}] SIGTERM again: still saving, ignored (SIGKILL stops at once)", file=sys.stderr)
            return
        self._stopping = True
        raise RunTerminated(f"SIGTERM (signal {signum})")

    def _restore_sigterm_handler(self) -> None:
        if self._sigterm_installed:
            signal.signal(signal.SIGTERM, self._previous_sigterm if self._previous_sigterm is not None
                          else signal.SIG_DFL)
            self._sigterm_installed = False

    # --- context manager ----------------------------------------------------------------------

    def __enter__(self) -> "RunDir":
        return self

    def __exit__(self, exc_type, exc, traceback) -> bool:
        """Write ``summary.json`` whatever happened, close files, and let any exception go on.

        * no exception: status ``"finished"`` (only if :meth:`write_summary` was not called),
        * :class:`RunTerminated` (SIGTERM): status ``"terminated"``,
        * ``KeyboardInterrupt`` (Ctrl-C): status ``"interrupted"``,
        * any other exception: status ``"failed"``.

        After an exception, the functions given to :meth:`keep` save the partial work first (except
        after a :class:`~components.checks.NonFiniteError`: what they would save holds the NaN, and the
        last good checkpoint must stay), and ``error`` holds ``"TypeName: message"``.
        """
        try:
            if exc_type is None:
                if not self.summary_written:
                    self.write_summary()
            else:
                self._stopping = True  # a SIGTERM from now on must not break the saving
                if issubclass(exc_type, RunTerminated):
                    status = "terminated"
                elif issubclass(exc_type, KeyboardInterrupt):
                    status = "interrupted"
                else:
                    status = "failed"
                error = f"{exc_type.__name__}: {exc}" if str(exc) else exc_type.__name__
                if not issubclass(exc_type, NonFiniteError):  # NaN tables must not replace the last good checkpoint
                    self._save_kept(final=True)
                try:
                    self._write_summary_file(status, self.results, error=error)
                except Exception as summary_error:  # never hide the original exception
                    print(f"[{self.recipe}] could not write summary.json: {summary_error}", file=sys.stderr)
        finally:
            self.close()
        return False  # re-raise the exception, if any

    def close(self) -> None:
        """Close the progress bars and metrics.csv, restore the SIGTERM handler. Safe to call more than once."""
        self._restore_sigterm_handler()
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

    # --- progress and partial work -----------------------------------------------------------

    def record_progress(self, **progress) -> None:
        """Record the progress made so far (``env_steps=``, ``episodes=``, ...) in :attr:`results`.

        Call it as the run goes (e.g. after every episode or batch): a run stopped early then
        reports this progress in ``summary.json``. Also calls the functions given to :meth:`keep`
        whose interval has passed.
        """
        self.results.update(progress)
        if self._keepers:
            self._save_kept(final=False)

    def keep(self, save, every_s: float | None = None) -> None:
        """Keep the run's partial work: call ``save()`` if the run stops early, and every ``every_s`` seconds.

        ``save()`` writes what the run has so far (metrics rows, a table, a checkpoint); it may return
        a dict of results to merge into :attr:`results`. It is called

        * once when the run ends with an exception (Ctrl-C, SIGTERM, an error other than
          :class:`~components.checks.NonFiniteError`), before summary.json,
        * from :meth:`record_progress` when ``every_s`` seconds have passed since its last call
          (``None``: only on an early stop).

        An error inside ``save`` on an early stop is reported on stderr and never hides the original one.
        """
        if every_s is not None and not every_s > 0:
            raise ValueError(f"every_s must be > 0 seconds or None, got {every_s}")
        self._keepers.append([save, every_s, self.timer.elapsed()])

    def _save_kept(self, final: bool) -> None:
        """Call the functions given to :meth:`keep`: those that are due, or (``final``) all of them."""
        now = self.timer.elapsed()
        for keeper in self._keepers:
            save, every_s, last = keeper
            if not final and (every_s is None or now - last < every_s):
                continue
            keeper[2] = now
            if not final:
                self.results.update(save() or {})
                continue
            try:
                self.results.update(save() or {})
            except Exception as error:  # noqa: BLE001 -- the run's own exception matters more
                print(f"[{self.recipe}] could not save the partial results: {type(error).__name__}: {error}",
                      file=sys.stderr)

    # --- files --------------------------------------------------------------------------------

    def save_figure(self, fig, name: str, dpi: int = 120) -> pathlib.Path:
        """Save a matplotlib figure as ``<name>.png`` (``.png`` added if missing), then close it."""
        import matplotlib.pyplot as plt

        path = self.path / (name if name.endswith(".png") else f"{name}.png")
        fig.savefig(path, dpi=dpi, bbox_inches="tight")
        plt.close(fig)
        return path

    def save_json(self, name: str, obj) -> pathlib.Path:
        """Write ``obj`` as indented JSON (see :func:`to_jsonable`; NaN and infinity become ``null``), atomically."""
        path = self.path / name
        _atomic_write_text(path, json_text(obj))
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
