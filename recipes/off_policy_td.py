"""Off-policy TD(λ): learn Q^π of one policy from the data of another, comparing the corrections (note 000; S&B §12.9-12.10).

The behaviour policy μ (uniformly random by default) generates the data; the target policy π (ε-greedy
with respect to the optimal action values, ε = 0.1 by default) is the one whose action values are
learned. Every step's target is the general off-policy λ-return

    G_t = r_t + γ [ Σ_a π(a|s_{t+1}) Q(s_{t+1}, a) + c_{t+1} (G_{t+1} − Q(s_{t+1}, a_{t+1})) ]

with the trace coefficient c of each correction, ρ = π(a|s)/μ(a|s)::

    one-step     c = 0             Expected SARSA: no trace at all
    is           c = λ ρ           per-decision importance sampling: unbiased, but ρ > 1/λ makes it explode
    tree_backup  c = λ π(a|s)      never above λ, but cuts the trace even where μ = π
    retrace      c = λ min(1, ρ)   never above λ, keeps the whole trace where μ = π
    q_lambda     c = λ 1[a = π(s)] Watkins's Q(λ), for a deterministic π (--target-epsilon 0)

and Q(s_t, a_t) ← Q(s_t, a_t) + α (G_t − Q(s_t, a_t)) for every step of a segment of the behaviour's
trajectory. Because μ is fixed, every correction learns from the same data. The error is the RMS over
all non-terminal (s, a) of Q − Q^π, with Q^π from policy evaluation on the task's model::

    python -m recipes off_policy_td                                   # gridworld-4x3, 20 runs x 5 000 steps
    python -m recipes off_policy_td --preset book                     # 20 runs x 20 000 steps
    python -m recipes off_policy_td --lmbda 0.5 --behaviour-epsilon 0.5
    python -m recipes off_policy_td --target-epsilon 0 --corrections one-step tree_backup retrace q_lambda
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple
from typing import ClassVar

import torch
from tensordict.nn import TensorDictSequential

from components.envs import make_env
from components.modules import EpsilonGreedyActor, QTable, TargetPolicy
from components import objectives
from components.objectives import ActionValueLoss
from components.planning import policy_evaluation, q_value_iteration
from components.io import FiniteTaskConfig, Preset, RunDir, check_counts, parse_config, plot_curves
from components.loops import seed_everything
from components.functional import standard_error
from components.text import format_table

CORRECTIONS = ("one-step", *objectives.CORRECTIONS)
DIVERGED = 1e6  # |Q| beyond this: the run has diverged (the task's returns are orders of magnitude smaller)


@dataclasses.dataclass
class Config(FiniteTaskConfig):
    """Off-policy TD(λ) prediction of Q^π from a fixed behaviour policy, one curve per correction."""

    task: str = "gridworld-4x3"
    """Finite-MDP task (gridworld-4x3, cliff-walking, windy-gridworld, ...)."""

    PRESETS: ClassVar[dict[str, Preset]] = {
        "book": Preset(("--task", "gridworld-4x3", "--frames", "20000", "--runs", "20"),
                       "the corrections compared at the full budget of the off-policy tutorial, 20 runs x 20 000 steps"),
    }

    frames: int = 5000
    """Budget: behaviour steps per run (the same data for every correction; --preset book: 20 000)."""

    runs: int = 20
    """Independent runs, stepped as one batch; curves show their mean ± standard error."""

    corrections: tuple[str, ...] = ("one-step", "is", "tree_backup", "retrace")
    """Corrections to compare: one-step, is, tree_backup, retrace, q_lambda (q_lambda needs --target-epsilon 0)."""

    lmbda: float = 0.9
    """λ of the traces (one-step ignores it)."""

    alpha: float = 0.05
    """Constant step size."""

    segment: int = 16
    """Steps per update: the λ-returns of a segment look ahead to its end and bootstrap there."""

    behaviour_epsilon: float = 1.0
    """μ = ε-greedy with respect to Q* with this ε; 1 is the uniformly random policy."""

    target_epsilon: float = 0.1
    """π = ε-greedy with respect to Q* with this ε; 0 is the optimal (deterministic) policy."""

    evaluations: int = 50
    """Points on the learning curves."""

    def __post_init__(self):
        from components.checks import check_interval, check_unit_interval
        from components.io.config import check_tables_fit

        super().__post_init__()
        check_counts(("--frames", self.frames), ("--runs", self.runs), ("--segment", self.segment),
                     ("--evaluations", self.evaluations))
        for flag, value in (("--lmbda", self.lmbda), ("--behaviour-epsilon", self.behaviour_epsilon),
                            ("--target-epsilon", self.target_epsilon)):
            check_unit_interval(value, flag)
        check_interval(self.alpha, "--alpha", 0, 1, open_low=True)
        check_tables_fit("--runs", self.runs, self.task, "S, A")
        unknown = [c for c in self.corrections if c not in CORRECTIONS]
        if unknown or not self.corrections:
            raise ValueError(f"--corrections must be some of {', '.join(CORRECTIONS)}, got {list(self.corrections)}")
        if "q_lambda" in self.corrections and self.target_epsilon > 0:
            raise ValueError("--corrections q_lambda is Watkins's Q(λ), for a deterministic target policy: "
                             "use --target-epsilon 0, or compare tree_backup / retrace instead")
        if self.behaviour_epsilon == 0 and self.target_epsilon > 0:
            raise ValueError("--behaviour-epsilon 0 is a greedy behaviour that never takes the actions the ε-greedy "
                             "target policy takes (no coverage): use --behaviour-epsilon > 0")


def behaviour_data(config, env, q_star: torch.Tensor, generator: torch.Generator):
    """The behaviour's trajectory ``[runs, frames]``: ε-greedy(Q*) with ε = behaviour_epsilon, storing
    ``action_log_prob`` = log μ(a|s) with every step (episodes restart automatically)."""
    S, A, n = env.n_states, env.n_actions, config.runs
    behaviour = TensorDictSequential(
        QTable(S, A, batch_shape=[n], init=q_star),
        EpsilonGreedyActor(A, config.behaviour_epsilon, [n], generator=generator),
    )
    with torch.no_grad():
        return env.rollout(config.frames, behaviour, break_when_any_done=False)


def train_correction(config, correction: str, data, target_policy, q_pi, live, gamma, points, kept=None):
    """Q-tables of all runs learned with one correction from ``data``; returns the RMS-error curve
    ``[runs, len(points)]`` (NaN from where a run diverged) and the final tables. ``kept`` (a dict) receives
    ``{correction: curve}`` while the curve is filled, for a run that is stopped early."""
    n, S, A = config.runs, q_pi.shape[0], q_pi.shape[1]
    q = QTable(S, A, batch_shape=[n], dtype=torch.float64)
    trace_correction, lmbda = ("tree_backup", 0.0) if correction == "one-step" else (correction, config.lmbda)
    loss_module = ActionValueLoss(q, bootstrap="expected_sarsa", target_policy=target_policy,
                                  correction=trace_correction, gamma=gamma, lmbda=lmbda)
    optimizer = torch.optim.SGD(q.parameters(), lr=config.alpha)
    curve = torch.full((n, len(points)), float("nan"), dtype=torch.float64)
    diverged = torch.zeros(n, dtype=torch.bool)
    next_point = 0
    if kept is not None:
        kept[correction] = curve
    for start in range(0, config.frames, config.segment):
        segment = data[:, start:start + config.segment].clone()
        segment["update_mask"] = (~diverged).unsqueeze(-1).expand(segment.batch_size)
        optimizer.zero_grad()
        loss_module(segment)["loss_td"].backward()
        optimizer.step()
        with torch.no_grad():  # a diverged run stops learning; its curve stays NaN from here on
            blown = ~q.table.isfinite().all(-1).all(-1) | (q.table.abs().amax((-1, -2)) > DIVERGED)
            diverged |= blown
            q.table[diverged] = 0.0
        frames_done = min(start + config.segment, config.frames)
        while next_point < len(points) and frames_done >= points[next_point]:
            error = (q.values - q_pi)[:, live].pow(2).mean((-1, -2)).sqrt()
            curve[:, next_point] = torch.where(diverged, float("nan"), error)
            next_point += 1
    return curve, q.values, diverged


class Problem(NamedTuple):
    """The batched env and the two policies as data: π = ε-greedy(Q*) as a table and its exact values Q^π,
    the discount, the non-terminal states and the behaviour steps at which the error is measured."""

    env: object
    q_star: torch.Tensor
    target_table: torch.Tensor
    target_policy: TargetPolicy
    q_pi: torch.Tensor
    gamma: float
    live: torch.Tensor
    points: torch.Tensor


def build(config: Config) -> Problem:
    """The env, π = ε-greedy(Q*) as a table (ties in Q* go to the first action, so that ε = 0 is one
    deterministic policy), its exact action values Q^π and the evaluation points."""
    env = make_env(config.task, batch_size=[config.runs], seed=config.seed)
    model = env.model
    gamma = model.gamma if config.gamma is None else config.gamma
    q_star = q_value_iteration(model, gamma=gamma).q_values
    greedy = torch.nn.functional.one_hot(q_star.argmax(-1), env.n_actions).to(q_star.dtype)
    target_table = config.target_epsilon / env.n_actions + (1 - config.target_epsilon) * greedy  # [S, A]
    q_pi = policy_evaluation(model, target_table, gamma=gamma).q_values
    window = max(config.segment, config.frames // config.evaluations)
    points = torch.arange(window, config.frames + 1, window)
    return Problem(env, q_star, target_table, TargetPolicy("table", table=target_table), q_pi, gamma, ~model.terminal,
                   points)


def train(config: Config, run: RunDir, problem: Problem, data):
    """Learn Q^π from ``data`` with every correction in turn (train_correction); returns the RMS-error curves
    and the number of diverged runs per correction. A run stopped early keeps the curves so far."""
    curves, diverged_runs, kept = {}, {}, {}

    def save_partial():  # a run stopped early keeps the curves so far (NaN where not reached)
        run.save_checkpoint({"q_pi": problem.q_pi, "target_policy": problem.target_table, "points": problem.points,
                             "rms_error_curves": {**kept, **curves}})

    run.keep(save_partial)
    bar = run.progress(total=len(config.corrections), desc="corrections", unit="correction")
    for correction in config.corrections:
        curves[correction], _, diverged = train_correction(config, correction, data, problem.target_policy, problem.q_pi,
                                                           problem.live, problem.gamma, problem.points, kept)
        diverged_runs[correction] = int(diverged.sum())
        bar.update(1)
    bar.close()
    return curves, diverged_runs


def report(config: Config, run: RunDir, problem: Problem, data, curves: dict, diverged_runs: dict) -> dict:
    """The error curves (metrics.csv and a figure), the data and curves (checkpoint), the table of early and
    final errors, and the summary numbers."""
    points = problem.points
    for j, frames in enumerate(points.tolist()):
        row = {"frames": frames}
        for correction, curve in curves.items():
            row[f"rms_error_{correction}"] = curve[:, j].nanmean().item()
        run.log(**row)
    label = {c: c if c == "one-step" else f"{c} (λ = {config.lmbda:g})" for c in config.corrections}
    fig = plot_curves(points, {label[c]: curve.float() for c, curve in curves.items()},
                      "behaviour steps per run", "RMS error of Q against Q^π",
                      f"off-policy TD on {config.task}: μ ε = {config.behaviour_epsilon:g}, π ε = {config.target_epsilon:g}")
    fig.axes[0].set_yscale("log")
    run.save_figure(fig, "rms_error.png")
    run.save_checkpoint({"data": data, "q_pi": problem.q_pi, "target_policy": problem.target_table, "points": points,
                         "rms_error_curves": curves})

    # Headline: the error early (after a quarter of the budget) and at the end, over runs that did not diverge.
    early = max(0, len(points) // 4 - 1)
    results, rows = {}, []
    for c in config.corrections:
        row = [c]
        for name, j in (("early", early), ("final", len(points) - 1)):
            errors = curves[c][:, j][~curves[c][:, j].isnan()]
            mean = errors.mean().item() if len(errors) else None
            se = standard_error(errors) if len(errors) > 1 else None
            results[f"{name}_rms_error_{c}"], results[f"{name}_rms_error_{c}_se"] = mean, se
            row.append("diverged" if mean is None else f"{mean:.4f} ± {se or 0:.4f}")
        results[f"diverged_runs_{c}"] = diverged_runs[c]
        rows.append(row + [f"{diverged_runs[c]} of {config.runs}"])
    print("\nRMS error of Q against Q^π (mean ± s.e. over the runs that did not diverge)")
    print(format_table(rows, ["correction", f"after {points[early].item()} steps", f"after {points[-1].item()} steps",
                              "diverged"]))
    print(f"(outputs in {run.path})")
    return dict(env_steps=config.frames * config.runs, episodes=int(data["next", "done"].sum()), runs=config.runs,
                corrections=list(config.corrections), lmbda=config.lmbda, alpha=config.alpha,
                behaviour_epsilon=config.behaviour_epsilon, target_epsilon=config.target_epsilon,
                gamma=problem.gamma, early_frames=points[early].item(), **results)


def main(argv: list[str] | None = None) -> dict:
    """Run the recipe with command-line arguments argv (default: sys.argv[1:]); returns the summary."""
    config = parse_config(Config, argv)
    generator = seed_everything(config.seed)
    problem = build(config)
    with RunDir.create("off_policy_td", config) as run:
        data = behaviour_data(config, problem.env, problem.q_star.float(), generator)
        run.record_progress(env_steps=config.frames * config.runs, episodes=int(data["next", "done"].sum()))
        curves, diverged_runs = train(config, run, problem, data)
        return run.write_summary(**report(config, run, problem, data, curves, diverged_runs))


if __name__ == "__main__":
    main()
