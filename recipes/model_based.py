"""Model-based learning: estimate T̂ and R̂ from random-policy experience, then plan on them (note 003).

The learned model, from counts N of observed transitions::

    T̂(s,a,s') = N(s,a,s') / N(s,a)        R̂(s,a,s') = mean reward observed on s --a--> s'

"Learn an approximate model based on experiences; solve for values as if the learned model were
correct." Every `--runs` independent agent collects `--frames` steps with a uniformly random policy;
at log-spaced points each solves its estimated MDP by value iteration, and the greedy policy it finds is
scored on the *true* model. The curve shows how that policy's true value approaches the optimum::

    python -m recipes model_based --task gridworld-4x3 --frames 20000 --runs 20
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import torch
from torchrl.collectors import Collector
from torchrl.envs.utils import RandomPolicy

from components.envs import make_env
from components.planning import ModelEstimate, greedy_action_mask, policy_evaluation, value_iteration
from components.io import FiniteTaskConfig, RunDir, check_counts, parse_config, plot_curves
from components.loops import seed_everything
from components.functional import standard_error
from components.io.reporting import report_solution


@dataclasses.dataclass
class Config(FiniteTaskConfig):
    """Model-based learning from random-policy experience on a built-in finite MDP."""

    frames: int = 20_000
    """Budget: environment steps of experience per run."""

    runs: int = 20
    """Independent runs (agents), stepped as one batch; curves show their mean ± standard error."""

    evaluations: int = 15
    """How many times (log-spaced in experience) to plan on the estimate and score the policy."""

    chunk: int = 100
    """Steps per run collected between two updates of the counts."""

    eval_sweeps: int = 1000
    """Sweeps when scoring a planned policy on the true model. A policy that never ends an episode
    (possible early on) is scored by its value over this many steps."""

    def __post_init__(self):
        from components.io.config import check_tables_fit

        super().__post_init__()
        check_counts(("--frames", self.frames), ("--runs", self.runs), ("--evaluations", self.evaluations),
                     ("--chunk", self.chunk), ("--eval-sweeps", self.eval_sweeps))
        check_tables_fit("--runs", self.runs, self.task, "S, A, S")  # the counts of the estimated model


def evaluation_points(frames: int, chunk: int, count: int) -> list[int]:
    """Log-spaced multiples of ``chunk`` up to ``frames`` (always including the last)."""
    chunks = max(1, frames // chunk)
    points = torch.logspace(0, torch.log10(torch.tensor(float(chunks))).item(), count).round().long()
    return sorted({int(p) * chunk for p in points})


class Reference(NamedTuple):
    """What the learned plans are scored against: the true model, its optimum, and the planning settings."""

    model: object
    optimal_actions: torch.Tensor
    optimal_value: float
    live: torch.Tensor
    gamma: float
    horizon: int


def build(config: Config):
    """The batched env, the reference (the optimum planned on the true model), the estimated model's counts
    and the random policy's collector."""
    env = make_env(config.task, batch_size=[config.runs], seed=config.seed)
    true_model = env.model
    horizon = env.max_steps or 10_000  # finite-horizon tasks are planned over their horizon
    gamma = true_model.gamma if config.gamma is None else config.gamma
    optimal = value_iteration(true_model, gamma=gamma, max_sweeps=horizon)
    reference = Reference(true_model, greedy_action_mask(optimal.q_values, atol=1e-6),
                          float(true_model.initial @ optimal.values), ~true_model.terminal, gamma, horizon)
    estimate = ModelEstimate(env.n_states, env.n_actions, run_shape=[config.runs])
    collector = Collector(env, RandomPolicy(env.action_spec), frames_per_batch=config.runs * config.chunk,
                          total_frames=config.runs * config.frames)
    return reference, estimate, collector


def train(config: Config, run: RunDir, reference: Reference, estimate: ModelEstimate, collector) -> dict:
    """Count the random policy's transitions; at log-spaced points plan on each run's estimate as if it were
    correct and score the plan on the true MDP (one metrics row each). Returns the last plan and the curve."""
    true_model, S, A = reference.model, estimate.n_states, estimate.n_actions
    points = set(evaluation_points(config.frames, config.chunk, config.evaluations))
    bar = run.progress(total=config.frames, desc="experience", unit="step")
    steps, episodes, curve_steps, curve_values = 0, 0, [], []
    for batch in collector:  # [runs, chunk] transitions, continuing across batches
        estimate.update(batch)
        steps += config.chunk
        episodes += int(batch["next", "done"].sum())
        run.record_progress(env_steps=steps * config.runs, episodes=episodes)
        bar.update(config.chunk)
        if steps not in points:
            continue
        learned = estimate.to_model(gamma=reference.gamma, initial=true_model.initial)
        planned = value_iteration(learned, max_sweeps=reference.horizon)
        scored = policy_evaluation(true_model, planned.policy, gamma=reference.gamma,
                                   max_sweeps=min(reference.horizon, config.eval_sweeps))
        value = scored.values @ true_model.initial  # [runs]
        chosen_is_optimal = reference.optimal_actions.expand(config.runs, S, A).gather(
            -1, planned.policy.unsqueeze(-1)).squeeze(-1)
        fraction_optimal = (chosen_is_optimal | ~reference.live).all(-1).float().mean().item()
        model_error = 0.5 * (learned.P - true_model.P).abs().sum(-1)[:, reference.live].mean().item()
        curve_steps.append(steps)
        curve_values.append(value)
        run.log(env_steps=steps, planned_policy_value=value.mean().item(),
                planned_policy_value_se=standard_error(value),
                optimal_value=reference.optimal_value, fraction_runs_optimal=fraction_optimal,
                model_total_variation=model_error)
        bar.set_postfix(value=f"{value.mean().item():.3f}", optimal=f"{fraction_optimal:.2f}")
    collector.shutdown()
    bar.close()
    return dict(steps=steps, episodes=episodes, curve_steps=curve_steps, curve_values=curve_values, planned=planned,
                fraction_optimal=fraction_optimal, model_error=model_error)


def report(config: Config, run: RunDir, reference: Reference, trained: dict) -> dict:
    """The learning curve against the optimum, run 0's plan, and the summary numbers."""
    steps, planned, fraction_optimal = trained["steps"], trained["planned"], trained["fraction_optimal"]
    optimal_value = reference.optimal_value
    values = torch.stack(trained["curve_values"], dim=1)  # [runs, evaluations]
    fig = plot_curves(trained["curve_steps"], {"planned policy (true value)": values}, "env steps of experience per run",
                      "value of the start distribution", f"model-based learning: {config.task}")
    fig.axes[0].axhline(optimal_value, color="black", linestyle="--", linewidth=1, label="optimal")
    fig.axes[0].set_xscale("log")
    fig.axes[0].legend()
    run.save_figure(fig, "learning_curve.png")

    final = values[:, -1]
    print(f"after {steps} steps per run: planned policy's true value {final.mean().item():.4f} "
          f"± {standard_error(final):.4f} "
          f"(optimum {optimal_value:.4f}); {fraction_optimal:.0%} of {config.runs} runs plan an optimal policy\n")
    print("run 0's plan on its estimated model:")
    single = make_env(config.task, seed=config.seed)
    report_solution(run, single, planned.values[0], planned.policy[0], title=f"model-based plan (run 0): {config.task}")
    return dict(env_steps=steps * config.runs, episodes=trained["episodes"], runs=config.runs, frames_per_run=steps,
                planned_policy_value=final.mean().item(), optimal_value=optimal_value,
                fraction_runs_optimal=fraction_optimal, model_total_variation=trained["model_error"],
                gamma=reference.gamma)


def main(argv: list[str] | None = None) -> dict:
    """Run the recipe with command-line arguments argv (default: sys.argv[1:]); returns the summary."""
    config = parse_config(Config, argv)
    seed_everything(config.seed)
    with RunDir.create("model_based", config) as run:
        reference, estimate, collector = build(config)
        trained = train(config, run, reference, estimate, collector)
        return run.write_summary(**report(config, run, reference, trained))


if __name__ == "__main__":
    main()
