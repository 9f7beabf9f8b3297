"""Imitation learning: behaviour cloning and DAgger against an optimal expert, with exact values and the covariate shift (note 004).

Behaviour cloning is supervised learning of the expert's labels on the expert's own states; DAgger (Ross,
Gordon & Bagnell, 2011, Algorithm 3.1) runs the learner, has the expert label the states it visits,
aggregates and retrains::

    D ← ∅
    for i = 1 … N:
        run π_i = β_i π* + (1 − β_i) π̂_i;  D ← D ∪ {(s, π*(s)) : s visited};  π̂_{i+1} ← fit on D

On a finite task the expert is the optimal policy (value iteration), the learners softmax tables with a
per-step error ε (with probability ε a uniformly random action), one per run, and every value is exact
(one linear solve per policy), so the curves carry no sampling noise. Two experiments
(components.imitation.compare_imitation and covariate_shift_experiment; the recipe adds no math):

* on --task, J(learner) against the expert labels per run (behaviour cloning fitted at each round's budget
  on the expert's trajectories, DAgger after each round), with J(expert) and J(uniformly random policy);
* on the drift corridor, the gap J(expert) − J(learner) against the horizon T at equal label budgets
  (--rounds × --episodes-per-round × T): behaviour cloning's grows about as ε T² (Ross & Bagnell, 2010),
  DAgger's as ε T; log-log slopes fitted.

Measured with the defaults (``python -m recipes imitation``, seed 0, one thread: 24-26 s): on the 16-step drift
corridor J(expert) = 16 and J(random) = 1.594; behaviour cloning reaches 14.224 at every budget from 160 to 640
labels per run (the expert shows only the road, so more of its labels teach nothing new), DAgger 14.224 (round
1 is behaviour cloning's data), then 15.670, 15.672, 15.672. The gaps at T = 5, 10, 20, 40 are 0.243, 0.780,
2.640, 9.083 for behaviour cloning and 0.126, 0.205, 0.412, 0.820 for DAgger (log-log slopes 1.74 and 0.91).
``episodes`` in summary.json counts episodes of the expert's expected length (exact on the drift corridor).

With ``--expert <run folder>`` the learning curves come from a trained run instead (a ``dqn`` run's greedy
policy, or a ``ppo``/``a2c``/``trpo`` run's mean action, components.imitation.CheckpointExpert) in that run's own
env (its dm-control or gymnasium task): one small MLP student per run (--hidden; a softmax over a ``dqn`` expert's
joint actions, a tanh-Gaussian for a continuous expert), a round is --episodes-per-round episodes of the task's
length, and each learner's value is its mean greedy return over --eval-episodes episodes, the same start states
for every learner (components.imitation.compare_imitation_with_expert). Measured against a 100k-step ``dqn`` run on
cartpole-swingup (greedy 808; 10 students, 5 rounds of one episode, seeds 0 and 1, 407 s and 325 s): behaviour
cloning 471/612 after one episode and 739/769 after five, DAgger the same after one and 812/785 after five, the
expert 821/817; against a 1M-step ``ppo`` run (greedy 865) with tanh-Gaussian students, behaviour cloning 796/762
after five episodes and DAgger 865/865 from round 3 on (docs/benchmarks.rst, "Imitation on dm-control")::

    python -m recipes imitation                                  # both methods, both experiments (~25 s)
    python -m recipes imitation --method dagger --beta geometric --decay 0.5
    python -m recipes imitation --task gridworld-4x3 --no-covariate-shift
    python -m recipes imitation --expert runs/dqn/cartpole-swingup-seed0 --rounds 5 --episodes-per-round 1 --no-covariate-shift
"""

from __future__ import annotations

import dataclasses
import pathlib

import torch

from components.checks import check_count, check_positive, check_unit_interval
from components.envs import TASKS, make_env
from components.envs.drift_corridor import drift_corridor_offsets
from components.imitation import (BC_OBJECTIVES, BETA_SCHEDULES, CheckpointExpert, beta_schedule, compare_imitation,
                                  compare_imitation_with_expert, covariate_shift_experiment, expert_episode_length,
                                  loglog_slope)
from components.io import DeviceConfig, RunDir, parse_config, plot_curves
from components.loops import seed_everything

METHOD_CHOICES = ("bc", "dagger", "both")


@dataclasses.dataclass
class Config(DeviceConfig):
    """Behaviour cloning and DAgger on a finite task with exact values, or against a trained run's policy; the
    covariate-shift experiment on the drift corridor."""

    task: str | None = None
    """Finite task of the learning curves (default drift-corridor; gridworld-4x3, cliff-walking, windy-gridworld, ...).
    With --expert: the expert's task (give none, or the same)."""

    expert: pathlib.Path | None = None
    """A trained run's folder (dqn, ppo, a2c, trpo): the learning curves imitate its policy in its own env, with MLP
    students and greedy returns, instead of the finite task's optimal policy with exact values."""

    method: str = "both"
    """bc (behaviour cloning), dagger, or both."""

    covariate_shift: bool = True
    """Also run the covariate-shift experiment (the gap against the horizon on the drift corridor)."""

    horizons: tuple[int, ...] = (5, 10, 20, 40)
    """Covariate shift: the drift corridor's horizons T."""

    depth: int = 3
    """Covariate shift: the drift corridor's ditch offset (>= 2)."""

    error: float = 0.03
    """The learners' per-step error ε in [0, 1]: a uniformly random action with probability ε."""

    rounds: int = 4
    """DAgger's rounds N; behaviour cloning is fitted at each round's label budget."""

    episodes_per_round: int = 10
    """Expert-length episodes of labels per round and run (the curves: the expert's expected episode length, 16
    steps on drift-corridor; the covariate shift: T steps)."""

    runs: int = 10
    """Independent runs (one learner table and one env copy each, one batch)."""

    fit_steps: int | None = None
    """Adam steps of each behaviour-cloning fit (every DAgger round refits on the whole dataset); default 300 for
    the tables, 1000 for the MLP students of --expert."""

    lr: float | None = None
    """Adam's step size; default 0.1 for the tables, 0.003 for the MLP students of --expert."""

    hidden: tuple[int, ...] = (64, 64)
    """--expert: the students' hidden widths (one width for every layer)."""

    eval_episodes: int = 5
    """--expert: greedy episodes per run of each learner's evaluation."""

    objective: str = "likelihood"
    """--expert: the students' behaviour-cloning loss: likelihood (−ln π(a*|s): the cross-entropy of a softmax,
    the log-density of a Gaussian) or mean_squared_error (of a Gaussian's mean action; continuous experts only)."""

    beta: str = "first"
    """DAgger's β schedule: first (β_1 = 1, then 0), geometric (β_i = decay^(i−1)), a number in [0, 1], or one
    number per round separated by commas (1,0.5,0,0)."""

    decay: float = 0.5
    """The geometric schedule's p."""

    def __post_init__(self):
        super().__post_init__()
        if self.expert is not None:
            self._check_expert()
        elif self.task is None:
            self.task = "drift-corridor"
        if self.fit_steps is None:
            self.fit_steps = 300 if self.expert is None else 1000
        if self.lr is None:
            self.lr = 0.1 if self.expert is None else 3e-3
        if self.expert is None and self.task not in TASKS:  # with --expert the run's own env: no model needed
            raise ValueError(f"--task {self.task!r} is not a finite-MDP task (exact values need the task's model); "
                             f"choose one of {', '.join(TASKS)}, or imitate a trained run with --expert")
        if self.expert is None and TASKS[self.task].max_steps is not None:
            raise ValueError(f"--task {self.task} ends by a time limit, not in its model: exact values need a task "
                             f"whose episodes end in terminal states")
        if self.method not in METHOD_CHOICES:
            raise ValueError(f"--method must be one of {', '.join(METHOD_CHOICES)}, got {self.method!r}")
        if self.covariate_shift and not self.horizons:
            raise ValueError("--horizons needs at least one horizon T (or --no-covariate-shift)")
        for T in self.horizons:
            check_count(T, "--horizons")
        check_count(self.depth, "--depth", minimum=2)
        check_unit_interval(self.error, "--error")
        if self.objective not in BC_OBJECTIVES:
            raise ValueError(f"--objective must be one of {', '.join(BC_OBJECTIVES)}, got {self.objective!r}")
        for flag in ("rounds", "episodes_per_round", "runs", "fit_steps", "eval_episodes"):
            check_count(getattr(self, flag), "--" + flag.replace("_", "-"))
        if not self.hidden or len(set(self.hidden)) > 1:
            raise ValueError(f"--hidden must give one width for every layer (e.g. 64 64), got {list(self.hidden)}")
        for width in self.hidden:
            check_count(width, "--hidden")
        check_positive(self.lr, "--lr")
        check_unit_interval(self.decay, "--decay")
        try:
            beta_schedule(self.beta_value(), self.rounds, self.decay)
        except ValueError as error:
            raise ValueError(f"--beta: {error}") from None

    def _check_expert(self) -> None:
        """--expert names a run a CheckpointExpert loads (its errors, as one-line flag errors), --task agrees."""
        try:
            expert = CheckpointExpert(self.expert)
        except (FileNotFoundError, ValueError) as error:
            raise ValueError(f"--expert: {error}") from None
        if self.task is not None and self.task != expert.config["task"]:
            raise ValueError(f"--task {self.task!r} is not the task of --expert {str(self.expert)!r} "
                             f"({expert.config['task']!r}): give no --task with --expert, or the same")
        self.task = expert.config["task"]

    def methods(self) -> list[str]:
        return ["bc", "dagger"] if self.method == "both" else [self.method]

    def beta_value(self):
        """--beta as :func:`~components.imitation.beta_schedule` takes it: a name, a number or a list."""
        if self.beta in BETA_SCHEDULES:
            return self.beta
        try:
            numbers = [float(b) for b in self.beta.split(",")]
        except ValueError:
            raise ValueError(f"--beta must be one of {', '.join(BETA_SCHEDULES)}, a number in [0, 1] or one number "
                             f"per round separated by commas, got {self.beta!r}") from None
        return numbers[0] if len(numbers) == 1 else numbers


def build(config: Config):
    """The task's model, what the learner sees (the offset on the drift corridor, else the state) and the
    labels per round (``--episodes-per-round`` × the expert's expected episode length); with --expert no model
    (``(None, None, None, None)``: the curves count the run's own episodes)."""
    if config.expert is not None:
        return None, None, None, None
    model = make_env(config.task).model
    observation_map = n_observations = None
    if config.task == "drift-corridor":  # a driver sees the offset, not the time (as in the covariate shift)
        observation_map = drift_corridor_offsets()
        n_observations = int(observation_map.max()) + 1
    steps_per_round = config.episodes_per_round * expert_episode_length(model)
    return model, observation_map, n_observations, steps_per_round


def train(config: Config, run: RunDir, model, observation_map, n_observations, steps_per_round):
    """The learning curves on --task, then (unless --no-covariate-shift) the gap against the horizon."""
    bar = run.progress(total=1 + config.covariate_shift, desc="experiments")
    if config.expert is not None:
        curves = compare_imitation_with_expert(
            CheckpointExpert(config.expert, joint_actions=True), n_runs=config.runs, rounds=config.rounds,
            episodes_per_round=config.episodes_per_round, hidden=config.hidden, fit_steps=config.fit_steps,
            lr=config.lr, beta=config.beta_value(), decay=config.decay, eval_episodes=config.eval_episodes,
            seed=config.seed, methods=config.methods(), objective=config.objective, device=config.torch_device())
    else:
        curves = compare_imitation(model, n_runs=config.runs, error=config.error, rounds=config.rounds,
                                   steps_per_round=steps_per_round, fit_steps=config.fit_steps, lr=config.lr,
                                   beta=config.beta_value(), decay=config.decay, seed=config.seed,
                                   observation_map=observation_map, n_observations=n_observations,
                                   methods=config.methods(), name=config.task, device=config.torch_device())
    bar.update()
    shift = None
    if config.covariate_shift:
        shift = covariate_shift_experiment(config.horizons, error=config.error, depth=config.depth,
                                           rounds=config.rounds, episodes_per_round=config.episodes_per_round,
                                           n_runs=config.runs, fit_steps=config.fit_steps, lr=config.lr,
                                           beta=config.beta_value(), decay=config.decay, seed=config.seed,
                                           methods=config.methods(), device=config.torch_device())
        bar.update()
    return curves, shift


def _slope(horizons, gaps):
    try:
        return loglog_slope(horizons, gaps)
    except ValueError:  # one horizon, or a gap of 0 (ε = 0): no slope to fit
        return None


def report_curves(config: Config, run: RunDir, curves) -> dict:
    """J against the labels and against DAgger's rounds, with the expert and the random policy; metrics rows."""
    import matplotlib.pyplot as plt

    value_label = "exact J(learner)" if config.expert is None else "mean greedy return"
    title = (f"Imitation on {config.task}: ε = {config.error}, {config.runs} runs" if config.expert is None else
             f"Imitation of a trained {CheckpointExpert(config.expert).recipe} agent on {config.task}: "
             f"{config.runs} MLP students, {config.eval_episodes} greedy episode{'s' if config.eval_episodes != 1 else ''} each")

    values = {"behaviour cloning": curves.bc_value, "DAgger": curves.dagger_value}
    values = {name: torch.stack(v, -1) for name, v in values.items() if v is not None}  # [runs, rounds]
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    plot_curves(curves.labels, values, "expert labels per run", value_label, ax=axes[0])
    if "DAgger" in values:
        plot_curves(range(1, config.rounds + 1), {"DAgger": values["DAgger"]}, "DAgger round", value_label,
                    ax=axes[1])
        axes[1].set_xticks(range(1, config.rounds + 1))
    else:
        axes[1].set_visible(False)
    for ax in axes:
        ax.axhline(curves.expert_value, color="k", ls="--", lw=1, label="expert")
        ax.axhline(curves.random_value, color="0.5", ls=":", lw=1, label="uniformly random")
        ax.legend()
    fig.suptitle(title)
    run.save_figure(fig, "imitation_curves")
    for name, v in values.items():
        for i, labels in enumerate(curves.labels):
            run.log(experiment="curves", method=name, round=i + 1, labels=labels, value=float(v[:, i].mean()),
                    value_se=float(v[:, i].std() / len(v[:, i]) ** 0.5) if len(v) > 1 else 0.0,
                    expert=curves.expert_value, random=curves.random_value)
    out = dict(labels=curves.labels, expert_value=curves.expert_value, random_value=curves.random_value)
    for key, per_budget in (("bc", curves.bc_value), ("dagger", curves.dagger_value)):
        if per_budget is not None:
            out[f"{key}_value"] = [float(v.mean()) for v in per_budget]
            out[f"{key}_value_per_run"] = [[float(x) for x in v] for v in per_budget]
    if curves.dagger_value is not None:
        out["betas"] = curves.betas
    return out


def report_shift(config: Config, run: RunDir, shift) -> dict:
    """The gap against T on log-log axes with the fitted slopes and ∝T, ∝T² references; metrics rows and a table."""
    import matplotlib.pyplot as plt

    T = shift.horizons
    gaps = {"behaviour cloning": shift.bc_gap, "DAgger": shift.dagger_gap}
    gaps = {name: g for name, g in gaps.items() if g is not None}
    slopes = {name: _slope(T, g) for name, g in gaps.items()}
    fig, ax = plt.subplots(figsize=(6.4, 4.4))
    for name, g in gaps.items():
        slope = "" if slopes[name] is None else f", slope {slopes[name]:.2f}"
        ax.plot(T, g, "o-", label=f"{name}{slope}")
    anchor = [g for g in gaps.values() if g[0] > 0]
    if anchor:
        base = min(g[0] for g in anchor)
        ax.plot(T, [base * t / T[0] for t in T], color="0.6", ls="--", lw=1, label="∝ T")
        ax.plot(T, [base * (t / T[0]) ** 2 for t in T], color="0.6", ls=":", lw=1, label="∝ T²")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xticks(T, [str(t) for t in T])
    ax.set_xticks([], minor=True)
    ax.set_xlabel("horizon T")
    ax.set_ylabel("gap J(expert) − J(learner)")
    ax.set_title(f"Covariate shift on the drift corridor: ε = {config.error}, equal label budgets")
    ax.grid(alpha=0.3, which="both")
    ax.legend()
    run.save_figure(fig, "covariate_shift")
    rows = shift.table()
    for row in rows:
        run.log(experiment="covariate_shift", **row)
    header = "     T   labels   expert" + "".join(f" {k:>11}" for k in ("bc_gap", "dagger_gap") if k in rows[0])
    print(header)
    for row in rows:
        print(f"{row['horizon']:>6} {row['labels']:>8} {row['expert']:>8.2f}"
              + "".join(f" {row[k]:>11.3f}" for k in ("bc_gap", "dagger_gap") if k in row))
    out = dict(horizons=T, covariate_labels=shift.labels, covariate_expert_value=shift.expert_value)
    if shift.bc_gap is not None:
        out.update(bc_gap=shift.bc_gap, bc_slope=slopes["behaviour cloning"])
    if shift.dagger_gap is not None:
        out.update(dagger_gap=shift.dagger_gap, dagger_slope=slopes["DAgger"],
                   dagger_gap_by_round=shift.dagger_gap_by_round)
    return out


def report(config: Config, run: RunDir, curves, shift, steps_per_round: int) -> dict:
    """The figures, metrics rows, printed table and summary numbers of both experiments."""
    results = report_curves(config, run, curves)
    print(f"{config.task}: J(expert) = {curves.expert_value:.3f}, J(random) = {curves.random_value:.3f}")
    for key, name in (("bc_value", "behaviour cloning"), ("dagger_value", "DAgger")):
        if key in results:
            print(f"  {name:<18} J at {curves.labels} labels: " + ", ".join(f"{v:.3f}" for v in results[key]))
    n_methods = len(config.methods())
    # the labelled (training) interaction; an expert's env steps count its action repeat, as its own run did
    repeat = 1 if config.expert is None else int(CheckpointExpert(config.expert).config.get("action_repeat", 1))
    env_steps = n_methods * config.runs * curves.labels[-1] * repeat
    episodes = n_methods * config.runs * config.rounds * config.episodes_per_round
    if shift is not None:
        results.update(report_shift(config, run, shift))
        env_steps += n_methods * config.runs * sum(shift.labels)
        episodes += n_methods * config.runs * config.rounds * config.episodes_per_round * len(shift.horizons)
    return dict(env_steps=env_steps, episodes=episodes, method=config.method, steps_per_round=curves.labels[0],
                runs=config.runs, error=config.error, **results)


def main(argv: list[str] | None = None) -> dict:
    """Run the recipe with command-line arguments ``argv`` (default: ``sys.argv[1:]``); returns the summary."""
    config = parse_config(Config, argv)
    seed_everything(config.seed)
    model, observation_map, n_observations, steps_per_round = build(config)
    with RunDir.create("imitation", config) as run:
        curves, shift = train(config, run, model, observation_map, n_observations, steps_per_round)
        return run.write_summary(**report(config, run, curves, shift, steps_per_round))


if __name__ == "__main__":
    main()
