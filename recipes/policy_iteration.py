"""Policy iteration: evaluate the policy, make it greedy, repeat until it is stable (notes 001, 003, 004).

The two alternating steps::

    evaluate:  V^π(s) = Σ_s' P(s'|s,π(s)) [R(s,π(s),s') + γ V^π(s')]    (Sutton & Barto §4.1, §4.3)
    improve:   π'(s)  = argmax_a Σ_s' P(s'|s,a) [R(s,a,s') + γ V^π(s')]

Prints the values and the policy, and writes them with a picture and the per-iteration value change::

    python -m recipes policy_iteration --task gridworld-4x3
"""

from __future__ import annotations

import dataclasses

from components.envs import make_env
from components.planning import policy_iteration
from components.io import PlanningConfig, RunDir, parse_config
from components.loops import seed_everything
from components.io.reporting import report_planning


@dataclasses.dataclass
class Config(PlanningConfig):
    """Policy iteration on a built-in finite MDP, starting from "action 0 everywhere"."""

    max_iterations: int = 1000
    """Budget: at most this many evaluate-improve iterations."""

    max_sweeps: int = 10_000
    """At most this many sweeps in each policy evaluation. With γ = 1 a policy that never reaches a
    terminal state has no finite value; its evaluation stops here and the next improvement fixes it."""

    def __post_init__(self):
        super().__post_init__()
        if self.max_iterations < 1 or self.max_sweeps < 1:
            raise ValueError("--max-iterations and --max-sweeps must be at least 1, "
                             f"got {self.max_iterations} and {self.max_sweeps}")


def build(config: Config):
    """The task: a finite MDP that carries its model."""
    return make_env(config.task, seed=config.seed)


def train(config: Config, env):
    """Policy iteration on the task's model from "action 0 everywhere": values, policy, change per iteration."""
    return policy_iteration(env.model, gamma=config.gamma, tol=config.tol, max_iterations=config.max_iterations,
                            max_sweeps=config.max_sweeps)


def report(config: Config, run: RunDir, env, result) -> dict:
    """The change per iteration (metrics.csv), the solution as text, JSON and pictures, and the summary numbers."""
    gamma = env.gamma if config.gamma is None else config.gamma
    status = "policy stable" if result.converged else "stopped before the policy was stable"
    shown = report_planning(run, env, result, method="policy iteration", task=config.task, gamma=gamma,
                            unit="iteration", status=status)
    return dict(iterations=result.sweeps, converged=result.converged, gamma=gamma, **shown)


def main(argv: list[str] | None = None) -> dict:
    """Run the recipe with command-line arguments argv (default: sys.argv[1:]); returns the summary."""
    config = parse_config(Config, argv)
    seed_everything(config.seed)
    env = build(config)
    with RunDir.create("policy_iteration", config) as run:
        result = train(config, env)
        return run.write_summary(**report(config, run, env, result))


if __name__ == "__main__":
    main()
