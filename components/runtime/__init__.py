"""What every recipe shares: config -> CLI, run folder, metrics, loggers, plots, checkpoints, the loops, collectors.

A recipe's ``main`` reads, top to bottom::

    def main(argv=None) -> dict:
        config = parse_config(Config, argv)
        generator = seed_everything(config.seed)
        with RunDir.create("my_recipe", config) as run:
            bar = run.progress(total=config.episodes, desc="episodes")
            for episode in range(config.episodes):
                ...
                check_finite(episode, loss=loss)
                run.log(episode=episode, ret=episode_return)
                bar.update()
            run.save_figure(plot_curves(None, {"return": returns}, "episode", "return"), "returns")
            return run.write_summary(env_steps=steps, episodes=config.episodes, final_return=...)

Modules:

* :mod:`.config` -- :class:`BaseConfig` (``--task --seed --out --progress``), :func:`parse_config`.
* :mod:`.seeding` -- :func:`seed_everything`.
* :mod:`.rundir` -- :class:`RunDir` (``config.json``, ``metrics.csv``, ``summary.json``, figures),
  :class:`Timer`, :func:`to_jsonable`.
* :mod:`.plots` -- :func:`plot_curves` (mean ± standard error over runs), :func:`use_agg_backend`.
* :mod:`.tables` -- :func:`format_table`.
* :mod:`.checks` -- :func:`check_finite`, :class:`NonFiniteError`.
* :mod:`.loggers` -- ``--logger tensorboard|wandb``: :class:`RunLogger` (TorchRL's loggers fed by the run),
  :func:`check_loggers`.
"""

# Before anything that imports tensordict: refuse the import order that segfaults (dm_control with EGL first).
from components._import_guard import check_import_order

check_import_order("components.runtime")

from .checks import NonFiniteError, check_finite
from .config import (BaseConfig, FiniteTaskConfig, PlanningConfig, Preset, TabularTaskConfig, check_counts, parse_config,
                     preset_argv, presets_of)
from .loggers import LOGGERS, RunLogger, check_loggers
from .plots import plot_curves, standard_error, use_agg_backend
from .rundir import RUNS_ROOT, RunDir, RunFolderError, RunTerminated, Timer, to_jsonable
from .seeding import seed_everything
from .tables import format_table

__all__ = [
    "BaseConfig",
    "FiniteTaskConfig",
    "LOGGERS",
    "PlanningConfig",
    "Preset",
    "TabularTaskConfig",
    "NonFiniteError",
    "RunLogger",
    "RUNS_ROOT",
    "RunDir",
    "RunFolderError",
    "RunTerminated",
    "Timer",
    "check_counts",
    "check_finite",
    "check_loggers",
    "format_table",
    "parse_config",
    "preset_argv",
    "presets_of",
    "plot_curves",
    "seed_everything",
    "standard_error",
    "to_jsonable",
    "use_agg_backend",
]
