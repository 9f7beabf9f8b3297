"""SARSA(λ) and Watkins's Q(λ): TD control with eligibility traces over a table or features (S&B §12.7, §12.10).

Lecture 000 "Backward view Sarsa(λ)"; with tile coding Sutton & Barto §10.1 and Figure 12.10.

Every step credits all recently active parameters at once, in proportion to their trace::

    δ ← R + γ Q(S', A') − Q(S, A)                  (Watkins: R + γ max_a Q(S', a) − Q(S, A))
    e ← γλ e + ∇Q(S, A)                            (a table: e(S, A) += 1; --trace replacing: = 1)
    Q ← Q + α δ e                                  (every parameter with a trace)
    Watkins's Q(λ) only: e ← 0 when A' is not greedy (the trace of the greedy policy is broken)

The value head is an option (``--features``): ``table`` (a Q-table: finite MDPs, or a continuous task cut
into ``--state-bins`` cells), ``one_hot`` (a linear head over one-hot states: the same numbers as the table,
S&B §9.3), ``tiles`` (tile coding, the book's mountain car) or ``rbf`` (radial basis functions). The linear
heads write Q(s, a) = w_aᵀ φ(s), and the trace is the gradient φ(s) in column a. The same ActionValueLoss,
ε-greedy actor, trace updater and online loop serve every head; only the report differs: a table's greedy
policy is printed and drawn, features get the steps-per-episode table and greedy returns of every λ.

Fields left unset take the head's and the task's settings (TASK_SETTINGS): the book's on mountain car;
on dm-control action repeat 4, optimistic Q and tilings over pairs of dimensions. Full-size runs are presets::

    python -m recipes sarsa_lambda                                  # windy gridworld, a table, λ = 0.9
    python -m recipes sarsa_lambda --bootstrap q_learning           # Watkins's Q(λ)
    python -m recipes sarsa_lambda --task cartpole-balance          # tile coding, 5 episodes: a first look
    python -m recipes sarsa_lambda --preset benchmark               # 500 episodes on cartpole-balance: above 900
    python -m recipes sarsa_lambda --preset book                    # the book's Example 10.1, 10 x 30 episodes
    python -m recipes sarsa_lambda --task mountain-car --episodes 50 --lmbda 0 0.68 0.84 0.92 0.96  # Fig. 12.10

The lectures' approximate Q-learning (note 001 "Approximate Q-Learning", note 003 "Feature-based
representations") is the Q-learning bootstrap with λ = 0 on features, where the trace is the gradient
f(S, A) and the update w_i ← w_i + α δ f_i(S, A)::

    python -m recipes sarsa_lambda --preset approx_q_learning                        # cartpole-balance
    python -m recipes sarsa_lambda --preset approx_q_learning --task mountain-car --features rbf --alpha 0.2
"""

from __future__ import annotations

import dataclasses
from typing import ClassVar, NamedTuple

import torch
from tensordict.nn import TensorDictSequential

from components.envs import make_env, task_kind
from components.envs.wrappers import make_tabular_env, observation_ranges, with_discrete_actions
from components.functional import standard_error
from components.io import Preset, RunDir, check_counts, parse_config, plot_curves
from components.io.config import TabularTaskConfig, check_tables_fit
from components.io.reporting import report_control
from components.io.video import record_episode
from components.loops import seed_everything
from components.loops.evaluation import evaluate_policy
from components.loops.online import OnlineProgress, run_online_control
from components.modules import EpsilonGreedyActor, QTable
from components.modules.features import TILE_GROUPS, linear_q_network, one_hot_q_network
from components.objectives import ActionValueLoss, EligibilityTraceUpdater, SparseTraceUpdater, control_trace_step
from components.text import format_table

#: The value heads: a Q-table, and linear heads over one-hot states, tile coding or RBF features.
HEADS = ("table", "one_hot", "tiles", "rbf")
TABLE_HEADS = ("table", "one_hot")

#: What a table head takes for the fields the command line leaves unset (S&B Example 6.5's windy gridworld).
TABLE_SETTINGS = dict(lmbda=(0.9,), trace="accumulating", alpha=0.1, epsilon=0.1, episodes=100, runs=10, init=0.0,
                      action_repeat=1, state_bins=6)

#: What the feature heads take, per task (as RL Zoo keeps tuned hyperparameters per environment). Mountain
#: car gets the book's (§10.1, §12.7); dm-control tasks get action repeat, optimism and tilings over pairs of
#: dimensions; cartpole-balance also narrows the tile ranges to where balancing happens (cart within ±1.5,
#: pole within ±0.4 of upright by its sine, velocities ±2 and ±3): outside them the edge tiles stand for
#: "fallen", and the tiles inside are fine enough to tell pushing left from right. Measured in
#: benchmarks/dm_control_learning.py. The budgets are the small defaults; the full-size runs are the presets.
TASK_SETTINGS = {
    "features": dict(trace="replacing", alpha=0.5),
    "mountain-car": dict(lmbda=(0.0, 0.9), epsilon=0.0, episodes=10, runs=4, gamma=1.0, tile_groups="full",
                         max_steps=5000, action_repeat=1),
    "dm_control": dict(lmbda=(0.9,), epsilon=0.05, episodes=5, runs=4, gamma=0.99, tile_groups="pairs",
                       action_repeat=4),
    "gym": dict(lmbda=(0.9,), epsilon=0.05, episodes=100, runs=4, gamma=0.99, tile_groups="pairs", action_repeat=1),
    "cartpole-balance": dict(observation_low=(-1.5, -1.0, -0.4, -2.0, -3.0), observation_high=(1.5, 1.0, 0.4, 2.0, 3.0)),
}

SAFETY_CAP = 1_000_000
"""Batched steps after which training stops however many episodes are left (a policy that never ends)."""


def default_features(task: str) -> str:
    """The head a task gets when ``--features`` is left unset: a table on finite MDPs, tile coding elsewhere."""
    return "table" if task_kind(task) == "finite" else "tiles"


def task_settings(task: str, features: str) -> dict:
    """The settings ``task`` and the head ``features`` give the fields the command line leaves unset."""
    if features in TABLE_HEADS:
        return dict(TABLE_SETTINGS)
    kind = task_kind(task)
    settings = dict(TASK_SETTINGS["features"])
    settings.update(TASK_SETTINGS["mountain-car" if kind == "mountain_car" else kind] if kind != "finite" else {})
    settings.update(TASK_SETTINGS.get(task, {}))
    return settings


@dataclasses.dataclass
class Config(TabularTaskConfig):
    """SARSA(λ) (--bootstrap sarsa) or Watkins's Q(λ) (--bootstrap q_learning) over a table or features."""

    PRESETS: ClassVar[dict[str, Preset]] = {
        "book": Preset(("--task", "mountain-car", "--episodes", "30", "--runs", "10"),
                       "S&B Example 10.1 on mountain car: semi-gradient SARSA and SARSA(0.9), 10 runs x 30 episodes"),
        "benchmark": Preset(("--task", "cartpole-balance", "--episodes", "500", "--runs", "4", "--eval-episodes", "5"),
                            "tile-coded SARSA(0.9) above 900 on cartpole-balance, 4 runs x 500 episodes (docs/continuous.rst)"),
        "approx_q_learning": Preset(("--task", "cartpole-balance", "--bootstrap", "q_learning", "--lmbda", "0",
                                     "--trace", "accumulating"),
                                    "the lectures' approximate Q-learning (notes 001, 003): one-step Q-learning on "
                                    "features, w ← w + α δ f"),
    }

    task: str = "windy-gridworld"
    """Task: a finite MDP (windy-gridworld, cliff-walking, ...), mountain-car (the book's, Example 10.1), a
    gymnasium classic-control id or a dm-control task (cartpole-balance, ...)."""

    features: str | None = None
    """Value head: table, one_hot (a linear head over one-hot states: the table's numbers), tiles (tile coding)
    or rbf (radial basis functions). Default: table on finite MDPs, tiles elsewhere. table and one_hot run on
    continuous tasks through --state-bins cells per dimension."""

    bootstrap: str = "sarsa"
    """Bootstrap of the TD target: sarsa (SARSA(λ)) or q_learning (Watkins's Q(λ): traces cut after exploratory
    actions; with λ = 0 on features the lectures' approximate Q-learning, --preset approx_q_learning)."""

    lmbda: tuple[float, ...] | None = None
    """Trace decays λ in [0, 1] (0: one-step SARSA; 1: every visited pair shares the whole error). Several values
    (features only) run one after the other. Default: 0.9; 0 and 0.9 on mountain car."""

    trace: str | None = None
    """Eligibility trace: accumulating (e += ∇Q) or replacing (e = 1 for the active features). Default:
    accumulating for tables, replacing for features (the book's choice for Figure 12.10)."""

    alpha: float | None = None
    """Step size α; with tile coding the step size times the number of tilings (the book's α·8 axis: the step
    is alpha / tilings). Default: 0.1 for tables, 0.5 for features."""

    epsilon: float | None = None
    """ε of the ε-greedy behaviour. Default: 0.1 for tables; with features 0 on mountain car (Q = 0 is
    optimistic when rewards are −1), 0.05 elsewhere."""

    episodes: int | None = None
    """Budget: episodes per run. Default: 100 for tables; with features 10 on mountain car, 5 on dm-control
    and 100 on gymnasium tasks (--preset book: 30 on mountain car; --preset benchmark: 500 on cartpole-balance)."""

    runs: int | None = None
    """Independent runs, stepped as one batch. Default: 10 for tables, 4 with features (--preset book: 10)."""

    init: float | None = None
    """Initial Q(s, a) everywhere; optimism drives exploration. Default: 0; with features on dm-control
    action_repeat / (1 − γ), the largest possible return (rewards lie in [0, 1] per control step)."""

    max_steps: int | None = None
    """Time limit per episode in agent steps (truncation). Default: none on finite MDPs, 5000 on mountain car
    with features; elsewhere the task's own (dm-control: 1000 control steps)."""

    action_repeat: int | None = None
    """dm-control tasks: control steps per agent step (the action is repeated, rewards summed). Default: 4 with
    features (at 100 Hz one action's effect is too small for Q to tell actions apart), 1 for tables."""

    state_bins: int | None = None
    """table and one_hot on continuous tasks: uniform cells per observation dimension (default 6)."""

    tilings: int = 8
    """Tile coding: number of offset tilings."""

    tiles: int = 8
    """Tile coding: tiles per observation dimension."""

    tile_groups: str | None = None
    """Tile coding over which subsets of the dimensions: full (one tiling of all), singles (also each
    dimension alone) or pairs (also each pair). Default: full on mountain car, pairs elsewhere."""

    observation_low: tuple[float, ...] | None = None
    """Tile coding and RBF: the lower end of the observation ranges, one value per dimension (with
    --observation-high). Default: the task's ranges; on cartpole-balance the balancing region."""

    observation_high: tuple[float, ...] | None = None
    """Tile coding and RBF: the upper end of the observation ranges (with --observation-low)."""

    trace_storage: str = "sparse"
    """Tile coding: sparse keeps traces only where they are non-zero (much faster with many features); dense
    keeps one trace per weight (RBF features and tables always do). Same numbers."""

    eval_episodes: int = 1
    """Features: after training, greedy episodes per run (no exploration) whose mean return the summary reports."""

    def __post_init__(self):
        from components.checks import check_finite_number, check_interval, check_positive, check_unit_interval

        try:
            kind = task_kind(self.task)
        except ValueError as error:
            raise ValueError(f"--task: {error}") from None
        if self.features is None:
            self.features = default_features(self.task)
        if self.features not in HEADS:
            raise ValueError(f"--features must be one of {', '.join(HEADS)}, got {self.features!r}")
        table = self.features in TABLE_HEADS
        if kind == "finite" and not table:
            raise ValueError(f"--features {self.features} needs a continuous observation to code; {self.task!r} is "
                             f"a finite MDP: use --features table or one_hot")
        if table and (self.observation_low is not None or self.observation_high is not None):
            raise ValueError("--observation-low/--observation-high set the ranges of tile coding and RBF features; "
                             f"--features {self.features} cuts the observation into --state-bins cells instead")
        if not table and self.state_bins is not None:
            raise ValueError(f"--state-bins cuts observations into cells for --features table or one_hot; "
                             f"--features {self.features} codes them continuously (see --tiles)")
        user_ranges = self.observation_low is not None or self.observation_high is not None
        for name, value in task_settings(self.task, self.features).items():  # what the command line left unset
            if name.startswith("observation_") and user_ranges:
                continue  # the ranges come as a pair: one given on the command line keeps the task's out
            if getattr(self, name) is None:
                setattr(self, name, value)
        if self.init is None:
            self.init = round(self.action_repeat / (1.0 - self.gamma), 9) if kind == "dm_control" and self.gamma < 1 else 0.0
        if self.tile_groups is None:
            self.tile_groups = "pairs"
        if self.state_bins is None:
            self.state_bins = TABLE_SETTINGS["state_bins"]
        super().__post_init__()
        check_counts(("--episodes", self.episodes), ("--runs", self.runs), ("--tilings", self.tilings),
                     ("--tiles", self.tiles), ("--max-steps", self.max_steps), ("--eval-episodes", self.eval_episodes))
        if self.bootstrap not in ("sarsa", "q_learning"):
            raise ValueError(f"--bootstrap must be sarsa (SARSA(λ)) or q_learning (Watkins's Q(λ)), got {self.bootstrap!r}")
        if not self.lmbda or any(not 0.0 <= x <= 1.0 for x in self.lmbda):
            raise ValueError(f"--lmbda must be values in [0, 1], got {list(self.lmbda)}")
        if table and len(self.lmbda) != 1:
            raise ValueError(f"--lmbda takes one value with --features {self.features} (its report draws one greedy "
                             f"policy); got {list(self.lmbda)}: run the recipe once per λ")
        if self.trace not in ("accumulating", "replacing"):
            raise ValueError(f"--trace must be accumulating or replacing, got {self.trace!r}")
        if self.features == "rbf" and self.trace == "replacing":
            raise ValueError("--trace replacing needs binary features (tile coding); with --features rbf use "
                             "--trace accumulating")
        if self.tile_groups not in TILE_GROUPS:
            raise ValueError(f"--tile-groups must be one of {', '.join(TILE_GROUPS)}, got {self.tile_groups!r}")
        if (self.observation_low is None) != (self.observation_high is None):
            raise ValueError("--observation-low and --observation-high go together: give both or neither")
        for flag, values in (("--observation-low", self.observation_low), ("--observation-high", self.observation_high)):
            for value in values or ():
                check_finite_number(value, flag)
        if self.observation_low is not None and (
                len(self.observation_low) != len(self.observation_high)
                or any(not lo < hi for lo, hi in zip(self.observation_low, self.observation_high))):
            raise ValueError(f"--observation-low must be below --observation-high in every dimension, got "
                             f"{list(self.observation_low)} and {list(self.observation_high)}")
        if self.trace_storage not in ("sparse", "dense"):
            raise ValueError(f"--trace-storage must be sparse or dense, got {self.trace_storage!r}")
        check_finite_number(self.init, "--init")
        if table:  # a table's α is the fraction of the error it corrects: above 1 it overshoots
            check_interval(self.alpha, "--alpha", 0, 1, open_low=True)
            check_tables_fit("--runs", self.runs, self.task, "S, A")
        else:
            check_positive(self.alpha, "--alpha")
        check_unit_interval(self.epsilon, "--epsilon")


class TraceControl(NamedTuple):
    """One batch of agents with one trace decay λ: the env, the value network (observation → action_value),
    its trained head (the table, or the linear weights), the ε-greedy actor, the TD loss and the trace
    updater that replaces an optimizer."""

    env: object
    network: object
    head: object
    actor: EpsilonGreedyActor
    loss: ActionValueLoss
    traces: object


def build(config: Config, lmbda: float) -> TraceControl:
    """``config.runs`` agents with trace decay ``lmbda`` and ``config.features``'s value head on ``config.task``."""
    repeat = {"action_repeat": config.action_repeat} if config.action_repeat != 1 else {}
    if config.features in TABLE_HEADS:  # integer states: the task's own, or --state-bins cells
        env = make_tabular_env(config.task, [config.runs], seed=config.seed, state_bins=config.state_bins,
                               action_bins=config.action_bins, max_steps=config.max_steps, **repeat)
        n_actions, gamma, alpha = env.n_actions, env.gamma if config.gamma is None else config.gamma, config.alpha
        if config.features == "table":  # dense gradient: the traces are dense [runs, S, A] tensors anyway
            network = head = QTable(env.n_states, n_actions, batch_shape=[config.runs], init=config.init)
        else:
            network, head = one_hot_q_network(env.n_states, n_actions, config.runs, init=config.init)
    else:
        env = make_env(config.task, batch_size=[config.runs], seed=config.seed, max_steps=config.max_steps, **repeat)
        env, n_actions = with_discrete_actions(env, config.action_bins)
        network, head = linear_q_network(*feature_ranges(config, env), n_actions, config.runs,
                                         features=config.features, tilings=config.tilings, tiles=config.tiles,
                                         groups=config.tile_groups, init=config.init)
        gamma = config.gamma
        alpha = config.alpha / (network[0].num_tilings if config.features == "tiles" else 1)  # α / active tiles
    actor = EpsilonGreedyActor(n_actions, config.epsilon, [config.runs],
                               generator=torch.Generator().manual_seed(config.seed))
    loss = ActionValueLoss(network, bootstrap=config.bootstrap, gamma=gamma)
    if config.features == "tiles" and config.trace_storage == "sparse":
        traces = SparseTraceUpdater(head, gamma=gamma, lmbda=lmbda, trace=config.trace, alpha=alpha,
                                    rows_key=head.feature_key)
    else:
        traces = EligibilityTraceUpdater(head, gamma=gamma, lmbda=lmbda, trace=config.trace, alpha=alpha)
    return TraceControl(env, network, head, actor, loss, traces)


def feature_ranges(config: Config, env) -> tuple[torch.Tensor, torch.Tensor]:
    """The observation ranges the features cover: ``--observation-low/high`` if given, else the env's."""
    if config.observation_low is None:
        return observation_ranges(env)
    dims = env.observation_spec["observation"].shape[-1]
    if len(config.observation_low) != dims:
        raise ValueError(f"--observation-low/--observation-high need {dims} values for {config.task}'s "
                         f"observation, got {len(config.observation_low)}")
    return (torch.tensor(config.observation_low, dtype=torch.float64),
            torch.tensor(config.observation_high, dtype=torch.float64))


def train(config: Config, agent: TraceControl, progress=None, tracker: OnlineProgress | None = None):
    """``config.episodes`` episodes per run, the traces updating Q after every step; returns the episode
    statistics. A ``tracker`` follows the training in the run folder (curve, progress, checkpoints of the head)."""
    if tracker is not None:
        tracker.watch(**{"q" if config.features == "table" else "head": agent.head})
    watkins = config.bootstrap == "q_learning"
    return run_online_control(
        agent.env, agent.network, agent.actor, agent.loss, None, episodes=config.episodes, progress=progress,
        max_steps=SAFETY_CAP, choose_next_first=True, on_episode_end=tracker,
        after_update=lambda batch, output: control_trace_step(agent.traces, agent.network, batch, output, watkins=watkins))


def algorithm(config: Config) -> str:
    return "Watkins's Q(λ)" if config.bootstrap == "q_learning" else "SARSA(λ)"


def evaluate(config: Config, agent: TraceControl):
    """The greedy policy's returns after training, ``config.eval_episodes`` episodes per run ``[runs, episodes]``,
    and whether each episode ended in a terminal state."""
    return evaluate_policy(agent.env, TensorDictSequential(agent.network, agent.actor), episodes=config.eval_episodes,
                           max_steps=config.max_steps or 100_000, with_terminated=True)


def report_table(config: Config, run: RunDir, agent: TraceControl, stats, tracker) -> dict:
    """A table head: the curves, run 0's greedy policy and the summary numbers (see report_control)."""
    q_table = agent.head if config.features == "table" else QTable(
        agent.env.n_states, agent.env.n_actions, batch_shape=[config.runs], init=agent.head.weight.detach())
    (lmbda,) = config.lmbda
    summary = report_control(run, stats, q_table, f"{algorithm(config)}, λ={lmbda}, {config.trace}",
                             task=config.task, alpha=config.alpha, epsilon=config.epsilon, seed=config.seed,
                             init=config.init, action_repeat=config.action_repeat, env=agent.env, actor=agent.actor,
                             curve=tracker.curve, video=config.video)
    return dict(summary, bootstrap=config.bootstrap, lmbda=lmbda, trace=config.trace, features=config.features)


def unfinished_note(label: str, count: int, runs: int, max_steps: int | None) -> str:
    """The summary's line on greedy policies whose evaluation episodes did not end by termination.

    Such a policy (a mountain car rocking at the bottom of the valley) is cut at the step cap, so its
    return is the cut episode's and the mean greedy return mixes two kinds of run: say so next to it.
    """
    cap = f"{max_steps} steps" if max_steps else "the step limit"
    return (f"{label}: {count} of {runs} runs' greedy policies did not reach the goal (a terminal state) within "
            f"{cap}; the greedy return counts their cut episodes")


def report_features(config: Config, run: RunDir, trained: dict, last: TraceControl) -> dict:
    """Feature heads: the curves of every λ (metrics rows, figures), the weights, the table of steps and greedy
    returns, and the summary numbers. ``trained``: label -> ``(lmbda, stats, head, greedy_returns, reached)``;
    ``last``: the agent of the last λ (its greedy policy is filmed with --video)."""
    lengths, returns, results, weights, greedy, unfinished, env_steps = {}, {}, {}, {}, {}, {}, 0
    for label, (lmbda, stats, head, greedy_returns, reached) in trained.items():
        lengths[label] = stats.lengths[:, :config.episodes].double()
        returns[label] = stats.completed_returns()
        weights[label] = head.weight.detach().clone()
        env_steps += stats.steps * config.runs
        per_run_mean = lengths[label].mean(1)  # steps per episode over all episodes, per run
        results[f"mean_steps_per_episode_lambda_{lmbda:g}"] = per_run_mean.mean().item()
        results[f"mean_steps_per_episode_lambda_{lmbda:g}_se"] = standard_error(per_run_mean)
        final = returns[label][:, -min(10, returns[label].shape[1]):].mean(1)
        results[f"final_mean_return_lambda_{lmbda:g}"] = final.mean().item()
        results[f"final_mean_return_lambda_{lmbda:g}_se"] = standard_error(final)
        greedy[label] = greedy_returns.mean(1)
        if task_kind(config.task) != "dm_control":  # dm-control tasks have no terminal state, only a time limit
            unfinished[label] = int((~reached.all(1)).sum())
            results[f"greedy_runs_not_terminated_lambda_{lmbda:g}"] = unfinished[label]
        results[f"greedy_return_lambda_{lmbda:g}"] = greedy[label].mean().item()
        results[f"greedy_return_lambda_{lmbda:g}_se"] = standard_error(greedy[label])

    for k in range(config.episodes):
        run.log(episode=k + 1, **{f"steps_{label}": v[:, k].mean().item() for label, v in lengths.items()},
                **{f"return_{label}": v[:, k].mean().item() for label, v in returns.items() if k < v.shape[1]})
    run.save_figure(plot_curves(None, returns, "episode", "return of the episode", f"linear {config.bootstrap}(λ): "
                                f"{config.task}"), "returns.png")
    fig = plot_curves(torch.arange(1, config.episodes + 1), lengths, "episode", "steps per episode",
                      f"linear {config.bootstrap}(λ), {config.features}, α = {config.alpha:g}/{config.tilings}: {config.task}")
    fig.axes[0].set_yscale("log")
    run.save_figure(fig, "steps_per_episode.png")
    run.save_checkpoint({"weights": weights, "lengths": lengths})
    if config.video:
        policy = TensorDictSequential(last.network, last.actor)
        print(f"video: {record_episode(last.env, policy, run.path / 'greedy_policy.gif', max_steps=config.max_steps or 1000)}")

    rows = [[label, f"{v.mean(1).mean():.1f} ± {standard_error(v.mean(1)):.1f}", f"{v[:, -1].mean():.1f}",
             f"{greedy[label].mean():.1f} ± {standard_error(greedy[label]):.1f}"] for label, v in lengths.items()]
    print(f"\nsteps per episode and greedy return, mean ± s.e. over {config.runs} runs ({config.task})")
    print(format_table(rows, ["λ", f"steps, averaged over {config.episodes} episodes", "steps, last episode",
                              f"greedy return ({config.eval_episodes} episode(s) per run)"]))
    for label, count in unfinished.items():
        if count:
            print(unfinished_note(label, count, config.runs, config.max_steps))
    print(f"(outputs in {run.path})")
    # env steps count the simulator's control steps (dm-control's convention: an action repeated 4
    # times is 4 env steps); agent steps count decisions.
    return dict(env_steps=env_steps * config.action_repeat, agent_steps=env_steps, action_repeat=config.action_repeat,
                episodes=config.episodes * config.runs * len(config.lmbda), runs=config.runs,
                lmbda=list(config.lmbda), alpha=config.alpha, features=config.features, **results)


def main(argv: list[str] | None = None) -> dict:
    """Run the recipe with command-line arguments ``argv`` (default: ``sys.argv[1:]``); returns the summary."""
    config = parse_config(Config, argv)
    seed_everything(config.seed)
    with RunDir.create("sarsa_lambda", config) as run:
        if config.features in TABLE_HEADS:  # one λ; the curve rows and Q checkpoints are written as the runs go
            agent = build(config, config.lmbda[0])
            bar = run.progress(total=config.episodes, desc=f"{algorithm(config)} episodes", unit="ep")
            tracker = OnlineProgress(run, env_steps_per_step=config.runs * config.action_repeat)
            stats = train(config, agent, bar, tracker)
            tracker.save()
            return run.write_summary(**report_table(config, run, agent, stats, tracker))
        trained, env_steps, agent = {}, 0, None
        for lmbda in config.lmbda:
            bar = run.progress(total=config.episodes, desc=f"λ = {lmbda:g} episodes", unit="ep")
            # Progress and each λ's weights and episode statistics as the runs go: a stopped run keeps them.
            tracker = OnlineProgress(run, env_steps_per_step=config.runs * config.action_repeat, curve=False,
                                     env_steps_before=env_steps * config.action_repeat,
                                     episodes_before=len(trained) * config.episodes * config.runs,
                                     checkpoint=f"checkpoint_lambda_{lmbda:g}.pt")
            agent = build(config, lmbda)
            stats = train(config, agent, bar, tracker)
            tracker.save()
            bar.close()
            env_steps += stats.steps * config.runs
            trained[f"λ = {lmbda:g}"] = (lmbda, stats, agent.head, *evaluate(config, agent))
        return run.write_summary(**report_features(config, run, trained, agent))


if __name__ == "__main__":
    main()
