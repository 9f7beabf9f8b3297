"""Experiment tracking: a run's metrics, config and videos sent to TensorBoard or Weights & Biases too.

``--logger`` (a field of :class:`~components.io.config.BaseConfig`) names where a run reports
besides ``metrics.csv``, which :class:`~components.io.rundir.RunDir` always writes:

* ``csv`` (the default): ``metrics.csv`` only, nothing else;
* ``tensorboard``: TorchRL's :class:`~torchrl.record.loggers.TensorboardLogger`, event files in
  ``<run folder>/tensorboard`` (``tensorboard --logdir runs``);
* ``wandb``: TorchRL's :class:`~torchrl.record.loggers.WandbLogger`, files in ``<run folder>/wandb``,
  offline unless the user set ``WANDB_MODE`` (``wandb sync <run folder>/wandb/offline-run-*`` uploads).

Several at once: ``--logger tensorboard wandb``. What each tracker receives:

* **scalars** -- every numeric column of every :meth:`RunDir.log` row (the values metrics.csv holds;
  strings, booleans and empty cells are skipped), under the column's name. The step of a row is its
  first column among :data:`STEP_COLUMNS` (``env_steps``, then ``episode``, ``episodes``, ``sweep``,
  ``iteration``), else the row's index in metrics.csv (0, 1, 2, ...);
* **hyperparameters** -- the config, as ``config.json`` holds it (lists and ``None`` as JSON text), logged
  when the run starts;
* **videos** -- each GIF :func:`~components.io.video.record_episode` writes, at the last step logged.

TensorBoard and W&B are optional: ``pip install -e ".[tracking]"``. :func:`check_loggers` refuses a
name that is not a tracker and a tracker whose package is missing, with one line naming the flag and
the extra; :func:`~components.io.config.parse_config` and :meth:`RunDir.create` call it, so a
run never starts without its tracker.
"""

from __future__ import annotations

import importlib
import json
import math
import os
import pathlib
from typing import Literal

__all__ = ["LOGGERS", "LoggerName", "RunLogger", "STEP_COLUMNS", "check_loggers", "open_run_logger", "logger_for"]

LoggerName = Literal["csv", "tensorboard", "wandb"]
LOGGERS: tuple[str, ...] = ("csv", "tensorboard", "wandb")
"""The values ``--logger`` accepts."""

_PACKAGES = {"tensorboard": "tensorboard", "wandb": "wandb"}
"""The package each tracker needs (``csv`` needs none)."""

INSTALL_HINT = 'pip install -e ".[tracking]"'

STEP_COLUMNS: tuple[str, ...] = ("env_steps", "episode", "episodes", "sweep", "iteration")
"""The columns that give a metrics row's step, in order of preference."""

_open_loggers: list["RunLogger"] = []
"""The run loggers not closed yet, so that :func:`logger_for` finds the one of a file's run folder."""


def _importable(package: str) -> bool:
    try:
        importlib.import_module(package)
    except ImportError:
        return False
    return True


def check_loggers(names) -> tuple[str, ...]:
    """Return ``names`` as a tuple after checking each is in :data:`LOGGERS` and its package is installed.

    Raises:
        ValueError: an unknown name (naming ``--logger`` and the choices), or a tracker whose package is
            missing (naming the package and the extra to install). One line each.
    """
    names = (names,) if isinstance(names, str) else tuple(names)
    for name in names:
        if name not in LOGGERS:
            raise ValueError(f"--logger {name!r} is not a logger; choose from {', '.join(LOGGERS)} (several at once: "
                             "--logger tensorboard wandb)")
    for name in names:
        package = _PACKAGES.get(name)
        if package is not None and not _importable(package):
            raise ValueError(f"--logger {name} needs the package {package!r}, which is not installed; "
                             f"install the tracking extra: {INSTALL_HINT}")
    return names


def _hparams(config) -> dict:
    """The config as a flat dict of numbers, strings and booleans (what TensorBoard's hparams accept)."""
    from .rundir import to_jsonable

    values = to_jsonable(config)
    if not isinstance(values, dict):
        values = {"config": values}
    return {key: value if isinstance(value, (bool, int, float, str)) else json.dumps(value)
            for key, value in values.items()}


def _scalars(row: dict) -> dict[str, float]:
    """The numeric cells of one metrics row (booleans, strings and empty cells left out)."""
    return {key: value for key, value in row.items()
            if isinstance(value, (int, float)) and not isinstance(value, bool)}


def row_step(row: dict, index: int) -> int:
    """The step a metrics row is logged at: its first :data:`STEP_COLUMNS` column holding a finite number, else ``index``."""
    for column in STEP_COLUMNS:
        value = row.get(column)
        if isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value):
            return int(value)
    return index


class RunLogger:
    """The TorchRL loggers of one run, fed by :class:`~components.io.rundir.RunDir`.

    Build it with :func:`open_run_logger`. :meth:`log_row` receives every metrics.csv row,
    :meth:`log_gif` every video, :meth:`close` flushes and closes the loggers (RunDir calls it when the
    run ends, also after a crash or Ctrl-C).

    Attributes:
        path: the run folder.
        loggers: ``{name: TorchRL logger}``.
        last_step: the step of the last row logged (videos are logged there).
    """

    def __init__(self, path: pathlib.Path, loggers: dict):
        self.path = pathlib.Path(path)
        self.loggers = dict(loggers)
        self.rows = 0
        self.last_step = 0
        _open_loggers.append(self)

    def log_hparams(self, config) -> None:
        """Log the config as the run's hyperparameters."""
        hparams = _hparams(config)
        for logger in self.loggers.values():
            logger.log_hparams(hparams)

    def log_row(self, row: dict) -> None:
        """Log the numeric cells of one metrics.csv row at the row's step (see :func:`row_step`)."""
        step = row_step(row, self.rows)
        self.rows += 1
        self.last_step = step
        scalars = _scalars(row)
        if scalars:
            for logger in self.loggers.values():
                logger.log_metrics(scalars, step=step)

    def log_gif(self, name: str, gif_path, *, height: int, width: int) -> None:
        """Log the GIF file ``gif_path`` as the video ``name`` at :attr:`last_step`.

        The GIF the kit encoded with Pillow goes as it is: to TensorBoard as the animated image summary
        ``add_video`` would write, to W&B as ``wandb.Video(<file>)``. Why not TorchRL's ``log_video``: it
        encodes frames through ``moviepy.editor``, which moviepy 2 no longer has (TensorBoard then logs nothing).
        """
        gif_bytes = pathlib.Path(gif_path).read_bytes()
        for kind, logger in self.loggers.items():
            if kind == "tensorboard":
                from tensorboard.compat.proto.summary_pb2 import Summary

                image = Summary.Image(height=height, width=width, colorspace=3, encoded_image_string=gif_bytes)
                summary = Summary(value=[Summary.Value(tag=name, image=image)])
                logger.experiment._get_file_writer().add_summary(summary, self.last_step)
            elif kind == "wandb":
                import wandb

                logger.experiment.log({name: wandb.Video(str(gif_path), format="gif")})

    def flush(self) -> None:
        for logger in self.loggers.values():
            logger.flush()

    def close(self) -> None:
        """Flush and close every logger. Safe to call more than once."""
        if self in _open_loggers:
            _open_loggers.remove(self)
        loggers, self.loggers = self.loggers, {}
        for logger in loggers.values():
            logger.close()


def open_run_logger(path, recipe: str, config) -> RunLogger | None:
    """The :class:`RunLogger` for ``config.logger`` in the run folder ``path``, with the config logged; None for ``csv`` only.

    Raises:
        ValueError: from :func:`check_loggers`.
    """
    names = check_loggers(getattr(config, "logger", ()) or ())
    path = pathlib.Path(path)
    loggers = {}
    if "tensorboard" in names:
        from torchrl.record.loggers import TensorboardLogger

        loggers["tensorboard"] = TensorboardLogger(exp_name="tensorboard", log_dir=str(path))
    if "wandb" in names:
        from torchrl.record.loggers import WandbLogger

        os.environ.setdefault("WANDB_MODE", "offline")  # nothing leaves the machine unless the user asked
        # WandbLogger's own offline=True would overwrite a WANDB_MODE the user set, hence the variable.
        loggers["wandb"] = WandbLogger(exp_name=f"{recipe}/{path.name}", save_dir=str(path), project="rl-lecture-kit")
    if not loggers:
        return None
    run_logger = RunLogger(path, loggers)
    run_logger.log_hparams(config)
    return run_logger


def logger_for(file) -> RunLogger | None:
    """The open :class:`RunLogger` whose run folder holds ``file`` (the innermost one), or None.

    :func:`~components.io.video.record_episode` uses it to send a video written into a run folder
    to that run's trackers, without the recipe passing the logger along.
    """
    file = pathlib.Path(file).resolve()
    holders = [logger for logger in _open_loggers if file.is_relative_to(logger.path.resolve())]
    return max(holders, key=lambda logger: len(logger.path.resolve().parts), default=None)
