"""Off-policy Monte-Carlo: ordinary vs weighted importance sampling (Example 5.4) and off-policy MC control (§5.7).

The behaviour policy μ plays; the values of another, target policy π are learned from its episodes by
reweighting every return with the ratio of the rest of its episode, W = Π_k π(A_k|S_k)/μ(A_k|S_k)
(lecture note 000, "Importance Sampling for Off-Policy Monte-Carlo"; Sutton & Barto §5.5-5.7). For each
episode, backwards from its end, with G ← 0, W ← 1::

    G ← γ G + R_{t+1}
    C(S_t) ← C(S_t) + W;  V(S_t) ← V(S_t) + (W / C(S_t)) (G − V(S_t))     weighted IS (eq. 5.7-5.8)
    N(S_t) ← N(S_t) + 1;  V(S_t) ← V(S_t) + (1 / N(S_t)) (W G − V(S_t))   ordinary IS (eq. 5.5)
    (W includes ρ_t for V(S_t); for Q(S_t, A_t) it is multiplied in after the update)

(a) Prediction, the book's Example 5.4 / Figure 5.3 (blackjack only): every episode starts in the state
player sum 13, usable ace, dealer showing 2; μ is uniformly random, π sticks on 20 or 21 and hits
otherwise. The mean squared error of V(s) against the exact v_π(s) = −0.27726 (policy evaluation on
the model), averaged over --runs runs, is drawn against the number of episodes on a log axis.

(b) Control, the §5.7 box: π is greedy with respect to Q itself; the loop over an episode stops at the
first step (from the end) where A_t ≠ argmax_a Q(S_t, a), else W ← W / μ(A_t|S_t). μ is ε-greedy with
respect to Q (--behaviour-epsilon 1, the default, is uniformly random). The learned greedy policy is
compared with the optimum from value iteration, on the states where the optimum is clear-cut::

    python -m recipes off_policy_mc                                  # both parts, blackjack, small
    python -m recipes off_policy_mc --preset book                    # Figure 5.3's 100 runs x 10 000 episodes
    python -m recipes off_policy_mc --task short-corridor --init -100 --control-episodes 20000

--task chooses the task of the control part (any built-in finite MDP whose episodes terminate); the
prediction part needs blackjack's state and runs only with --task blackjack. Off-policy MC control learns
only from the tails of episodes in which μ happened to act greedily, so it is slow on tasks with long
episodes (gridworld-4x3: about 60% of the greedy actions right after 5000 random episodes per run).
"""

from __future__ import annotations

import dataclasses
from typing import ClassVar
import math

import torch
from tensordict.nn import TensorDictSequential

from components.envs import TASKS, FiniteMDP, blackjack_state, make_env, stick_from_policy
from components.modules import EpsilonGreedyActor, QTable, VTable
from components.objectives.off_policy_mc import IS_WEIGHTINGS, OffPolicyMCLoss
from components.planning import policy_evaluation
from components.io import Preset, FiniteTaskConfig, RunDir, check_counts, parse_config, plot_curves
from components.checks import check_finite
from components.loops import seed_everything
from components.functional import standard_error
from components.loops.online import CHECKPOINT_EVERY_S
from components.io.reporting import OptimalPolicyCheck, report_solution
from components.loops.threads import single_thread
from components.data.episodes import collect_episodes

START = blackjack_state(13, 2, True)  # Example 5.4: player sum 13, usable ace, dealer showing 2


@dataclasses.dataclass
class Config(FiniteTaskConfig):
    """Off-policy Monte-Carlo by importance sampling: prediction (Example 5.4) and control (§5.7)."""

    task: str = "blackjack"
    """Task of the control part (a finite MDP whose episodes terminate). The prediction part runs only on blackjack."""

    PRESETS: ClassVar[dict[str, Preset]] = {
        "book": Preset(("--task", "blackjack", "--runs", "100", "--episodes", "10000", "--control-episodes", "500000"),
                       "S&B Example 5.4 / Figure 5.3 (100 runs x 10 000 episodes) and off-policy MC control "
                       "(10 agents x 500 000 episodes)"),
    }

    runs: int = 20
    """Prediction: independent runs (the book's Figure 5.3 averages 100: --preset book)."""

    episodes: int = 1000
    """Prediction: episodes per run (the book: 10 000, --preset book)."""

    control_runs: int = 10
    """Control: independent agents."""

    control_episodes: int = 100_000
    """Control: episodes per agent (--preset book: 500 000)."""

    envs_per_run: int = 1000
    """Control: episodes each agent plays at once between updates. Their cut-off tests A_t ≠ π(S_t) use Q as
    it was before the update (plus the episode's own updates); the value updates themselves are exact.
    1 is the book's loop exactly (slow)."""

    behaviour_epsilon: float = 1.0
    """Control: the behaviour policy is ε-greedy with respect to the learned Q; 1 = uniformly random."""

    control_weighting: str = "weighted"
    """Control: weighted (the book's §5.7 box) or ordinary importance sampling."""

    init: float = 0.0
    """Control: initial Q(s, a). Learning needs episode tails that the greedy target would play: where every
    return is negative (short-corridor, cliff-walking) Q = 0 keeps untried actions greedy and nothing is
    learned; start below the worst return instead (e.g. --init -100)."""

    near_tie: float = 0.02
    """States whose two best optimal actions differ by less than this in Q* are near-ties, left out of the
    headline agreement (on blackjack 5 of 200 states)."""

    max_steps: int | None = None
    """Control: time limit per episode (cut episodes are not learned from). Default: the task's own, else 1000."""

    points_per_decade: int = 10
    """Prediction: points of the error curve per factor of 10 in episodes (the updates between are batched, exactly)."""

    def __post_init__(self):
        from components.checks import check_finite_number, check_non_negative
        from components.io.config import check_tables_fit

        super().__post_init__()
        check_counts(("--runs", self.runs), ("--episodes", self.episodes), ("--control-runs", self.control_runs),
                     ("--control-episodes", self.control_episodes), ("--envs-per-run", self.envs_per_run),
                     ("--points-per-decade", self.points_per_decade), ("--max-steps", self.max_steps))
        if not 0.0 < self.behaviour_epsilon <= 1.0:
            raise ValueError(f"--behaviour-epsilon must lie in (0, 1] (μ must cover π), got {self.behaviour_epsilon}")
        check_finite_number(self.init, "--init")
        check_non_negative(self.near_tie, "--near-tie")
        check_tables_fit("--runs", self.runs, "blackjack", "S")  # the prediction part runs on blackjack
        check_tables_fit("--control-runs", self.control_runs, self.task, "S, A")
        if self.control_weighting not in IS_WEIGHTINGS:
            raise ValueError(f"--control-weighting must be one of {', '.join(IS_WEIGHTINGS)}, "
                             f"got {self.control_weighting!r}")
        if TASKS[self.task].max_steps is not None:
            raise ValueError(f"--task {self.task} ends its episodes by a time limit, not in a terminal state: "
                             "Monte-Carlo methods need episodes that terminate")


def sgd_step(loss_module, optimizer, episodes, step: int) -> int:
    """One update: the loss's weights (W/C, or 1/N) make SGD with learning rate 1 the book's incremental rule.
    Returns the number of steps updated."""
    optimizer.zero_grad()
    out = loss_module(episodes)
    check_finite(step, loss=out["loss_mc"])
    out["loss_mc"].backward()
    optimizer.step()
    return int(out["updates"])


def log_spaced(n: int, per_decade: int) -> list[int]:
    """1 ≤ k ≤ n, about ``per_decade`` per factor of 10, always including 1 and n."""
    count = per_decade * math.log10(max(n, 1)) + 1
    return sorted({round(10 ** (i / per_decade)) for i in range(int(count))} | {1, n})


@dataclasses.dataclass
class Prediction:
    """Part (a), Example 5.4: ``runs`` x ``chunk`` copies of blackjack started in the example's state, the
    uniformly random μ, and per IS weighting a V-table per run, its loss (π = stick on 20 or 21) and SGD."""

    env: FiniteMDP
    behaviour: TensorDictSequential
    tables: dict[str, VTable]
    losses: dict[str, OffPolicyMCLoss]
    optimizers: dict[str, torch.optim.Optimizer]
    true_value: float
    """v_π(START) by policy evaluation on the model."""
    points: list[int]
    """Episodes per run after which the error is measured (log-spaced)."""
    chunk: int
    """Episodes per run collected at once."""


@dataclasses.dataclass
class Control:
    """Part (b), the §5.7 box: ``control_runs`` x ``envs_per_run`` copies of the task, the optimum to compare
    with, and per agent a Q-table, the ε-greedy μ, the loss (greedy π) and SGD."""

    env: object
    check: OptimalPolicyCheck
    q: QTable
    behaviour: TensorDictSequential
    loss: OffPolicyMCLoss
    optimizer: torch.optim.Optimizer
    gamma: float
    time_limit: int


@dataclasses.dataclass
class Parts:
    """The two parts; ``prediction`` is None unless --task blackjack."""

    prediction: Prediction | None
    control: Control


def build(config: Config, generator: torch.Generator) -> Parts:
    """The parts of both experiments. The two behaviour policies draw from ``generator`` (prediction first)."""
    return Parts(build_prediction(config, generator) if config.task == "blackjack" else None,
                 build_control(config, generator))


def build_prediction(config: Config, generator: torch.Generator) -> Prediction:
    """Example 5.4's envs, μ, the tables, losses and SGD of both weightings, v_π(START) and the points."""
    base = make_env("blackjack")
    S, A, n, budget = base.n_states, base.n_actions, config.runs, config.episodes
    model = base.model.starting_in(START)  # every episode starts in the example's state
    target = stick_from_policy(20)  # π: stick on 20 or 21, hit otherwise
    true_value = policy_evaluation(model, target).values[START].item()
    chunk = min(budget, 1000)
    env = FiniteMDP(model, batch_size=[n, chunk], seed=config.seed)
    behaviour = TensorDictSequential(QTable(S, A, [n]), EpsilonGreedyActor(A, 1.0, [n], generator=generator))
    tables = {w: VTable(S, [n], dtype=torch.float64) for w in IS_WEIGHTINGS}
    losses = {w: OffPolicyMCLoss(tables[w], gamma=1.0, target_policy=torch.eye(A)[target], weighting=w)
              for w in IS_WEIGHTINGS}
    optimizers = {w: torch.optim.SGD(tables[w].parameters(), lr=1.0) for w in IS_WEIGHTINGS}
    return Prediction(env, behaviour, tables, losses, optimizers, true_value,
                      log_spaced(budget, config.points_per_decade), chunk)


def build_control(config: Config, generator: torch.Generator) -> Control:
    """The §5.7 box's envs, the optimum (value iteration on the task's model), Q, μ, the loss and SGD."""
    n, E = config.control_runs, min(config.envs_per_run, config.control_episodes)
    env = make_env(config.task, batch_size=[n, E], seed=config.seed + 1, max_steps=config.max_steps)
    S, A, model = env.n_states, env.n_actions, env.model
    gamma = env.gamma if config.gamma is None else config.gamma
    time_limit = config.max_steps or env.max_steps or 1000
    check = OptimalPolicyCheck(model, gamma=gamma, near_tie=config.near_tie, max_sweeps=env.max_steps or 10_000)
    q = QTable(S, A, batch_shape=[n], init=config.init, dtype=torch.float64)
    behaviour = TensorDictSequential(q, EpsilonGreedyActor(A, config.behaviour_epsilon, [n], generator=generator))
    loss_module = OffPolicyMCLoss(q, gamma=gamma, target_policy="greedy", weighting=config.control_weighting)
    optimizer = torch.optim.SGD(q.parameters(), lr=1.0)
    return Control(env, check, q, behaviour, loss_module, optimizer, gamma, time_limit)


def train(config: Config, run: RunDir, parts: Parts) -> dict:
    """Run part (a) (if built), then part (b), each for its budget; returns what :func:`report` draws."""
    trained = {}
    if parts.prediction is not None:
        trained["prediction"] = train_prediction(config, run, parts.prediction)
    trained["control"] = train_control(config, run, parts.control)
    return trained


def train_prediction(config: Config, run: RunDir, part: Prediction) -> dict:
    """Example 5.4: both weightings learn from the same episodes; the squared error of V(START) and the mean
    estimate over runs at every point."""
    n, budget, chunk, points = config.runs, config.episodes, part.chunk, part.points
    errors = {w: torch.zeros(n, len(points), dtype=torch.float64) for w in IS_WEIGHTINGS}
    estimates = {w: torch.zeros(n, len(points), dtype=torch.float64) for w in IS_WEIGHTINGS}
    bar = run.progress(total=budget, desc="prediction episodes per run", unit="ep")
    seen, steps, batch = 0, 0, None
    for stop in sorted(set(points) | set(range(chunk, budget, chunk))):
        if seen % chunk == 0:  # a fresh chunk of `chunk` episodes per run, one per env copy
            batch = collect_episodes(part.env, part.behaviour, max_steps=100)
        episodes = batch[:, seen % chunk: (stop - 1) % chunk + 1]  # episodes seen+1 .. stop of every run
        steps += int(episodes["collector", "mask"].sum())
        for w in IS_WEIGHTINGS:
            sgd_step(part.losses[w], part.optimizers[w], episodes, stop)
        bar.update(stop - seen)
        seen = stop
        run.record_progress(env_steps=steps, episodes=seen * n)
        if stop in points:
            j = points.index(stop)
            for w in IS_WEIGHTINGS:
                estimates[w][:, j] = part.tables[w].values[:, START]
                errors[w][:, j] = (estimates[w][:, j] - part.true_value) ** 2
    bar.close()
    return dict(errors=errors, estimates=estimates, steps=steps)


def train_control(config: Config, run: RunDir, part: Control) -> dict:
    """The §5.7 box, one update per batch of ``envs_per_run`` episodes per agent; after each, the fraction of
    decision states (all, and the clear-cut ones) where the greedy action is optimal."""
    n, E, budget = config.control_runs, min(config.envs_per_run, config.control_episodes), config.control_episodes
    check = part.check
    before = {key: run.results.get(key, 0) for key in ("env_steps", "episodes")}  # the prediction part's
    batches = math.ceil(budget / E)
    curve = {"all": torch.zeros(n, batches, dtype=torch.float64), "clear": torch.zeros(n, batches, dtype=torch.float64)}
    x, steps, updates = [], 0, 0
    bar = run.progress(total=budget, desc=f"control episodes per run ({config.task})", unit="ep")
    for i in range(batches):
        episodes = collect_episodes(part.env, part.behaviour, part.time_limit)
        keep = min(E, budget - i * E)  # the last batch may use only some of the copies
        episodes = episodes[:, :keep]
        steps += int(episodes["collector", "mask"].sum())
        updates += sgd_step(part.loss, part.optimizer, episodes, i)
        x.append(i * E + keep)
        curve["all"][:, i] = check.agreement(part.q.values, check.decision_states)
        curve["clear"][:, i] = check.agreement(part.q.values, check.clear_states)
        run.record_progress(env_steps=before["env_steps"] + steps, episodes=before["episodes"] + n * x[-1])
        bar.update(keep)
    bar.close()
    return dict(x=x, curve=curve, steps=steps, updates=updates, envs_per_run=E)


def save_tables(run: RunDir, parts: Parts):
    """The checkpoint: the tables (and the control loss's importance-sampling counts) of both parts."""
    kept = {}
    if parts.prediction is not None:
        kept["prediction"] = {w: table.state_dict() for w, table in parts.prediction.tables.items()}
    kept["control"] = {"q": parts.control.q.state_dict(), "loss": parts.control.loss.state_dict()}
    run.save_checkpoint(kept)


def report(config: Config, run: RunDir, parts: Parts, trained: dict) -> dict:
    """The curves of both parts (metrics.csv rows, mse.png, policy_agreement.png), run 0's greedy policy, and
    the summary numbers."""
    summary = {}
    if parts.prediction is not None:
        summary.update(report_prediction(config, run, parts.prediction, trained["prediction"]))
    summary.update(report_control(config, run, parts.control, trained["control"]))
    episodes = (summary.get("prediction_runs", 0) * summary.get("prediction_episodes", 0)
                + config.control_runs * config.control_episodes)
    return dict(env_steps=summary.get("prediction_env_steps", 0) + summary["control_env_steps"],
                episodes=episodes, **summary)


def report_prediction(config: Config, run: RunDir, part: Prediction, trained: dict) -> dict:
    """Example 5.4 / Figure 5.3: the mean squared error of both weightings against episodes (log axis)."""
    n, budget, points, true_value = config.runs, config.episodes, part.points, part.true_value
    errors, estimates, steps = trained["errors"], trained["estimates"], trained["steps"]
    for j, episodes in enumerate(points):
        row = {"part": "prediction", "episodes": episodes}
        for w in IS_WEIGHTINGS:
            row.update({f"mse_{w}": errors[w][:, j].mean().item(), f"mse_{w}_se": standard_error(errors[w][:, j]),
                        f"mean_estimate_{w}": estimates[w][:, j].mean().item()})
        run.log(**row)
    fig = plot_curves(torch.tensor(points), {f"{w} importance sampling": errors[w] for w in IS_WEIGHTINGS},
                      "episodes (log scale)", f"mean squared error (average over {n} runs)",
                      "Example 5.4: V(player 13, usable ace, dealer 2), π = stick on 20/21, μ random")
    fig.axes[0].set_xscale("log")
    run.save_figure(fig, "mse.png")

    results = {"true_value": true_value, "prediction_runs": n, "prediction_episodes": budget, "prediction_env_steps": steps}
    shown = [k for k in (1, 10, 100, 1000, 10_000) if k <= budget]
    for w in IS_WEIGHTINGS:
        results[f"final_mse_{w}"] = errors[w][:, -1].mean().item()
        results[f"final_mse_{w}_se"] = standard_error(errors[w][:, -1])
        results[f"final_mean_estimate_{w}"] = estimates[w][:, -1].mean().item()
        results[f"final_mean_estimate_{w}_se"] = standard_error(estimates[w][:, -1])
        results[f"mse_{w}_at"] = {k: errors[w][:, points.index(k)].mean().item() for k in shown}
        print(f"{w:>8} IS: MSE " + ", ".join(f"{v:.4f} after {k}" for k, v in results[f"mse_{w}_at"].items())
              + f"; mean estimate {results[f'final_mean_estimate_{w}']:.4f} (true {true_value:.5f})")
    return results


def report_control(config: Config, run: RunDir, part: Control, trained: dict) -> dict:
    """The §5.7 box: agreement with the optimal policy against episodes, run 0's greedy policy drawn and
    printed, and the value of every agent's greedy policy."""
    n, budget, check = config.control_runs, config.control_episodes, part.check
    live_states, clear_states = check.decision_states, check.clear_states
    x, curve, steps = trained["x"], trained["curve"], trained["steps"]
    for i, episodes in enumerate(x):
        run.log(part="control", episodes=episodes, policy_agreement=curve["all"][:, i].mean().item(),
                policy_agreement_clear=curve["clear"][:, i].mean().item())
    fig = plot_curves(torch.tensor(x), {"all decision states": curve["all"],
                                        f"clear-cut states (Q* gap ≥ {config.near_tie:g})": curve["clear"]},
                      "episodes per run", "greedy action optimal (fraction of states)",
                      f"off-policy MC control ({config.control_weighting} IS, "
                      f"ε_μ = {config.behaviour_epsilon:g}): {config.task}")
    run.save_figure(fig, "policy_agreement.png")

    values = part.q.values
    greedy = values.argmax(-1)
    greedy_value = check.greedy_values(values)
    single = make_env(config.task, seed=config.seed)
    print(f"\nrun 0 after {budget} episodes of off-policy MC control: greedy policy and max_a Q")
    report_solution(run, single, values[0].max(-1).values, greedy[0], title=f"off-policy MC control, run 0: {config.task}")
    agree, agree_clear = curve["all"][:, -1], curve["clear"][:, -1]
    optimal_value = check.optimal_value
    print(f"greedy action optimal in {agree.mean():.1%} ± {standard_error(agree):.1%} of {len(live_states)} decision "
          f"states, {agree_clear.mean():.1%} ± {standard_error(agree_clear):.1%} of the {len(clear_states)} clear-cut "
          f"ones; value of the greedy policy {greedy_value.mean():.4f} ± {standard_error(greedy_value):.4f}, "
          f"optimal {optimal_value:.4f} (mean ± s.e. over {n} runs)")
    return dict(control_runs=n, control_episodes=budget, control_env_steps=steps, control_updates=trained["updates"],
                envs_per_run=trained["envs_per_run"], behaviour_epsilon=config.behaviour_epsilon,
                control_weighting=config.control_weighting,
                policy_agreement=agree.mean().item(), policy_agreement_se=standard_error(agree),
                policy_agreement_clear=agree_clear.mean().item(), policy_agreement_clear_se=standard_error(agree_clear),
                greedy_policy_value=greedy_value.mean().item(), greedy_policy_value_se=standard_error(greedy_value),
                optimal_value=optimal_value, decision_states=len(live_states), clear_states=len(clear_states),
                near_tie=config.near_tie)


def main(argv: list[str] | None = None) -> dict:
    """Run the recipe with command-line arguments argv (default: sys.argv[1:]); returns the summary."""
    config = parse_config(Config, argv)
    generator = seed_everything(config.seed)
    with RunDir.create("off_policy_mc", config) as run, single_thread():  # small tensors: one thread is faster
        parts = build(config, generator)
        run.keep(lambda: save_tables(run, parts), every_s=CHECKPOINT_EVERY_S)  # at intervals and on an early stop
        trained = train(config, run, parts)
        save_tables(run, parts)
        return run.write_summary(**report(config, run, parts, trained))


if __name__ == "__main__":
    main()
