"""What a run reads and writes: configuration and CLI, run folder, metrics, loggers, plots, reports, checkpoints.

Video (``--video``) and the TD-control family's recipe steps live here too.

A recipe's ``main`` reads, top to bottom::

    def main(argv=None) -> dict:
        config = parse_config(Config, argv)
        generator = seed_everything(config.seed)                  # components.loops
        with RunDir.create("my_recipe", config) as run:
            bar = run.progress(total=config.episodes, desc="episodes")
            for episode in range(config.episodes):
                ...
                check_finite(episode, loss=loss)                   # components.checks
                run.log(episode=episode, ret=episode_return)
                bar.update()
            run.save_figure(plot_curves(None, {"return": returns}, "episode", "return"), "returns")
            return run.write_summary(env_steps=steps, episodes=config.episodes, final_return=...)

Modules:

* :mod:`.config` -- :class:`BaseConfig` (``--task --seed --out --progress --preset``), :class:`Preset`,
  :func:`parse_config`.
* :mod:`.rundir` -- :class:`RunDir` (``config.json``, ``metrics.csv``, ``summary.json``, figures),
  :class:`Timer`, :func:`to_jsonable`.
* :mod:`.loggers` -- ``--logger tensorboard|wandb``: :class:`RunLogger` (TorchRL's loggers fed by the run).
* :mod:`.plots` -- :func:`plot_curves` (mean ± standard error over runs), :func:`episodes_vs_steps` (Figure 6.3),
  :func:`use_agg_backend`.
* :mod:`.video` -- :func:`record_episode` (``--video``).
* :mod:`.reporting` -- what the tabular recipes print and draw about a learned solution, and the tabular
  control recipes' report (:func:`~.reporting.report_control`, :func:`~.reporting.compare_bootstraps`).
* :mod:`.policy_gradient` -- the policy-gradient recipes' report (:func:`~.policy_gradient.report_policy_gradient`:
  return curves per step size against v*, action probabilities, headline numbers) and
  :class:`~.policy_gradient.PolicyProgress` (progress and checkpoints while they train).
* :mod:`.td_control` -- the steps (build -> train -> report) of the sarsa, expected_sarsa, nstep_sarsa and
  q_learning recipes, written once: :func:`~.td_control.run_td_control`.
* :mod:`.checkpoint` -- :func:`save_training` / :func:`load_training` (``--resume``).
* :mod:`.on_policy` -- the steps of the ppo, a2c and trpo recipes, written once: their flags
  (:class:`~.on_policy.OnPolicyConfig`), parts, loop, checkpoints and report (:func:`~.on_policy.run_on_policy`).
"""

# Before anything that imports tensordict: refuse the import order that segfaults (dm_control with EGL first).
from components._import_guard import check_import_order

check_import_order("components.io")

from .config import (ENGINES, BaseConfig, DeviceConfig, FiniteTaskConfig, PlanningConfig, Preset, TabularTaskConfig,
                     TDControlConfig, check_counts, parse_config, preset_argv, presets_of)
from .loggers import LOGGERS, RunLogger, check_loggers
from .plots import episodes_vs_steps, plot_curves, use_agg_backend
from .rundir import RUNS_ROOT, RunDir, RunFolderError, RunTerminated, Timer, to_jsonable

__all__ = [
    "BaseConfig",
    "FiniteTaskConfig",
    "DeviceConfig",
    "LOGGERS",
    "PlanningConfig",
    "Preset",
    "TabularTaskConfig",
    "TDControlConfig",
    "ENGINES",
    "RunLogger",
    "RUNS_ROOT",
    "RunDir",
    "RunFolderError",
    "RunTerminated",
    "Timer",
    "check_counts",
    "check_loggers",
    "parse_config",
    "preset_argv",
    "presets_of",
    "episodes_vs_steps",
    "plot_curves",
    "use_agg_backend",
]
