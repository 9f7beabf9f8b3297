"""Value iteration: solve a known finite MDP by repeated Bellman optimality backups (notes 001, 003, 004).

The backup, applied to every state at once until no value changes::

    V_{k+1}(s) = max_a Σ_s' P(s'|s,a) [R(s,a,s') + γ V_k(s')]          (Sutton & Barto §4.4)

then extract the greedy policy π(s) = argmax_a Q(s, a). Prints the values and the policy, and writes
them with a picture and the convergence curve into the run folder::

    python -m recipes value_iteration --task gridworld-4x3
"""

from __future__ import annotations

import dataclasses

from components.envs import make_env
from components.planning import value_iteration
from components.io import PlanningConfig, RunDir, parse_config
from components.loops import seed_everything
from components.io.reporting import report_planning


@dataclasses.dataclass
class Config(PlanningConfig):
    """Value iteration on a built-in finite MDP (see `python -m recipes list` and the docs' task list)."""

    max_sweeps: int | None = None
    """Budget: at most this many sweeps. Default: 10000, or the task's horizon if it has one
    (double-bandit: 100 sweeps give the exact 100-step values)."""

    def __post_init__(self):
        super().__post_init__()
        if self.max_sweeps is not None and self.max_sweeps < 1:
            raise ValueError(f"--max-sweeps must be at least 1, got {self.max_sweeps}")


def build(config: Config):
    """The task (a finite MDP that carries its model) and the sweep budget."""
    env = make_env(config.task, seed=config.seed)
    return env, config.max_sweeps or env.max_steps or 10_000


def train(config: Config, env, max_sweeps: int):
    """Value iteration on the task's model: the values, the greedy policy and the change per sweep."""
    return value_iteration(env.model, gamma=config.gamma, tol=config.tol, max_sweeps=max_sweeps)


def report(config: Config, run: RunDir, env, result) -> dict:
    """The change per sweep (metrics.csv), the solution as text, JSON and pictures, and the summary numbers."""
    gamma = env.gamma if config.gamma is None else config.gamma
    status = "converged" if result.converged else "stopped at the sweep budget"
    shown = report_planning(run, env, result, method="value iteration", task=config.task, gamma=gamma,
                            unit="sweep", status=status)
    return dict(sweeps=result.sweeps, converged=result.converged, gamma=gamma, **shown)


def main(argv: list[str] | None = None) -> dict:
    """Run the recipe with command-line arguments argv (default: sys.argv[1:]); returns the summary."""
    config = parse_config(Config, argv)
    seed_everything(config.seed)
    env, max_sweeps = build(config)
    with RunDir.create("value_iteration", config) as run:
        result = train(config, env, max_sweeps)
        return run.write_summary(**report(config, run, env, result))


if __name__ == "__main__":
    main()
