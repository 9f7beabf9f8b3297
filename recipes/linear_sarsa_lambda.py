"""Linear SARSA(λ) with tile coding: semi-gradient TD control on features, with eligibility traces (S&B §10.1, §12.7).

The lectures' approximate Q-learning writes Q as a weighted sum of features and moves the weights along
them (note 001 "Approximate Q-learning", note 004 "Function approximation"); with traces every recently
active feature shares the TD error (S&B §12.7, the book's Figure 12.10 on mountain car)::

    Q(s, a) = w_aᵀ φ(s)                            φ: the active tiles of several tilings of the observation
    δ ← R + γ Q(S', A') − Q(S, A)                  (--bootstrap q_learning: R + γ max_a Q(S', a) − Q(S, A))
    e ← γλ e + ∇_w Q(S, A)                         (--trace replacing: the active features' traces = 1)
    w ← w + α δ e

The same ActionValueLoss, ε-greedy actor and trace updater as the tabular SARSA(λ), over a LinearQ head
instead of a table (with one-hot features the two give identical numbers); the traces are kept only
where they are non-zero (SparseTraceUpdater, the same numbers as the dense updater). Actions of
continuous-action tasks are discretized, bounds included (--action-bins 3: {−1, 0, +1} per dimension).
α is given per active tile, as the book does: the step size is α / (active tiles). Several λ values run
one after the other; the plots show the return and the steps per episode against episodes, mean ± s.e.
over runs, and the summary gives the greedy policy's return after training.

Fields left unset take the task's settings (TASK_SETTINGS below): the book's settings on mountain car; on
dm-control action repeat 4, optimistic Q and tilings over single dimensions and pairs as well. Budgets
are small by default; the full-size runs are presets::

    python -m recipes linear_sarsa_lambda                                   # cartpole-balance, λ = 0.9, 5 episodes
    python -m recipes linear_sarsa_lambda --preset benchmark                # 500 episodes: above 900
    python -m recipes linear_sarsa_lambda --preset book                     # the book's Example 10.1, 10 x 30 episodes
    python -m recipes linear_sarsa_lambda --task cartpole-swingup --episodes 300 --video
    python -m recipes linear_sarsa_lambda --task mountain-car               # λ = 0 and 0.9, 4 x 10 episodes
    python -m recipes linear_sarsa_lambda --task mountain-car --episodes 50 --lmbda 0 0.68 0.84 0.92 0.96  # Fig. 12.10
    python -m recipes linear_sarsa_lambda --task mountain-car --lmbda 0 --episodes 500 --runs 100          # Fig. 10.2

The lectures' approximate Q-learning (note 001 "Approximate Q-Learning", note 003 "Feature-based
representations") is this recipe with the Q-learning bootstrap and λ = 0, where the trace is the
gradient f(S, A) and the update the plain w ← w + α δ f::

    Q(s, a) = Σ_i w_i f_i(s, a)
    δ ← R + γ max_a' Q(S', a') − Q(S, A)
    w_i ← w_i + α δ f_i(S, A)

    python -m recipes linear_sarsa_lambda --preset approx_q_learning                          # cartpole-balance
    python -m recipes linear_sarsa_lambda --preset approx_q_learning --task mountain-car --features rbf --alpha 0.2
"""

from __future__ import annotations

import dataclasses
from typing import ClassVar, NamedTuple

import torch
from tensordict.nn import TensorDictSequential

from components.envs import make_env, task_kind
from components.modules import EpsilonGreedyActor
from components.objectives import ActionValueLoss, EligibilityTraceUpdater, SparseTraceUpdater, control_trace_step
from components.io import BaseConfig, Preset, RunDir, check_counts, parse_config, plot_curves
from components.loops import seed_everything
from components.functional import standard_error
from components.modules.features import FEATURE_KINDS, TILE_GROUPS, linear_q_network
from components.envs.wrappers import observation_ranges, with_discrete_actions
from components.loops.evaluation import evaluate_policy
from components.loops.online import OnlineProgress, run_online_control
from components.text import format_table
from components.io.video import record_episode


#: The settings a field takes when the command line leaves it unset, per task (as RL Zoo keeps tuned
#: hyperparameters per environment). Mountain car gets the book's (§10.1, §12.7); dm-control tasks get
#: action repeat, optimism and tilings over pairs of dimensions; cartpole-balance also narrows the tile
#: ranges to where balancing happens (cart within ±1.5, pole within ±0.4 of upright by its sine,
#: velocities ±2 and ±3): outside them the edge tiles stand for "fallen", and the tiles inside are fine
#: enough to tell pushing left from right. These settings are measured in benchmarks/dm_control_learning.py.
#: The budgets (episodes, runs) are the small defaults (a minute or so); the full-size runs are the
#: presets of :class:`Config` (``--preset book``: the book's mountain car; ``--preset benchmark``: 500
#: episodes on cartpole-balance, the run that clears 900).
TASK_SETTINGS = {
    "mountain-car": dict(lmbda=(0.0, 0.9), epsilon=0.0, episodes=10, runs=4, gamma=1.0, tile_groups="full",
                         max_steps=5000, action_repeat=1),
    "dm_control": dict(lmbda=(0.9,), epsilon=0.05, episodes=5, runs=4, gamma=0.99, tile_groups="pairs",
                       action_repeat=4),
    "gym": dict(lmbda=(0.9,), epsilon=0.05, episodes=100, runs=4, gamma=0.99, tile_groups="pairs", action_repeat=1),
    "cartpole-balance": dict(observation_low=(-1.5, -1.0, -0.4, -2.0, -3.0), observation_high=(1.5, 1.0, 0.4, 2.0, 3.0)),
}


def task_settings(task: str) -> dict:
    """The settings ``task`` gives the fields the command line leaves unset: those of its kind (mountain
    car, gymnasium, dm-control), updated with the task's own entry of :data:`TASK_SETTINGS`."""
    kind = task_kind(task)
    settings = dict(TASK_SETTINGS["mountain-car" if kind == "mountain_car" else kind]) if kind != "finite" else {}
    settings.update(TASK_SETTINGS.get(task, {}))
    return settings


@dataclasses.dataclass
class Config(BaseConfig):
    """Linear SARSA(λ) (or Watkins's Q(λ)) on tile-coded features, for one or several λ."""

    PRESETS: ClassVar[dict[str, Preset]] = {
        "book": Preset(("--task", "mountain-car", "--episodes", "30", "--runs", "10"),
                       "S&B Example 10.1 on mountain car: semi-gradient SARSA and SARSA(0.9), 10 runs x 30 episodes"),
        "benchmark": Preset(("--task", "cartpole-balance", "--episodes", "500", "--runs", "4", "--eval-episodes", "5"),
                            "the linear agent above 900 on cartpole-balance, 4 runs x 500 episodes (docs/continuous.rst)"),
        "approx_q_learning": Preset(("--bootstrap", "q_learning", "--lmbda", "0", "--trace", "accumulating"),
                                    "the lectures' approximate Q-learning (notes 001, 003): one-step Q-learning on "
                                    "features, w ← w + α δ f"),
    }

    task: str = "cartpole-balance"
    """Task: a dm-control task (cartpole-balance, cartpole-swingup, ...), mountain-car (the book's,
    Example 10.1) or a gymnasium classic-control id. Fields left unset take the task's settings (TASK_SETTINGS)."""

    lmbda: tuple[float, ...] | None = None
    """Trace decays λ to compare (0: one-step semi-gradient SARSA, the book's Figure 10.2). Task default: 0 and
    0.9 on mountain car, 0.9 elsewhere."""

    bootstrap: str = "sarsa"
    """Bootstrap of the TD target: sarsa (SARSA(λ)) or q_learning (Watkins's Q(λ): traces cut after exploratory
    actions; with λ = 0 the lectures' approximate Q-learning, --preset approx_q_learning)."""

    trace: str = "replacing"
    """Eligibility trace: replacing (the book's choice for Figure 12.10) or accumulating."""

    alpha: float = 0.5
    """Step size times the number of active tiles (the book's α·8 axis): the step size is alpha / tiles."""

    epsilon: float | None = None
    """ε of the ε-greedy behaviour. Task default: 0 on mountain car (Q = 0 is optimistic when rewards are −1),
    0.05 elsewhere."""

    episodes: int | None = None
    """Budget: episodes per run. Task default: 10 on mountain car, 5 on dm-control, 100 on gymnasium
    tasks (--preset book: 30 on mountain car; --preset benchmark: 500 on cartpole-balance, where the curve
    flattens, at about 920)."""

    runs: int | None = None
    """Independent runs, stepped as one batch. Task default: 4 (--preset book: 10)."""

    gamma: float | None = None
    """Discount. Task default: 1 on mountain car (episodic, −1 per step), 0.99 elsewhere."""

    init: float | None = None
    """Initial Q(s, a) of every state and action. Optimism drives exploration. Task default: 0 on mountain car
    (optimistic when rewards are −1); on dm-control action_repeat / (1 − γ), the largest possible return
    (rewards lie in [0, 1] per control step); 0 on gymnasium tasks."""

    features: str = "tiles"
    """Features: tiles (tile coding) or rbf (Gaussian radial basis functions)."""

    tilings: int = 8
    """Tile coding: number of offset tilings."""

    tiles: int = 8
    """Tile coding: tiles per observation dimension."""

    tile_groups: str | None = None
    """Tile coding over which subsets of the dimensions: full (one tiling of all), singles (also each
    dimension alone, 2·tiles tiles), pairs (also every pair). α is divided by all active tiles. Task default:
    full on mountain car (the book's 8 tilings of 8 x 8), pairs elsewhere."""

    observation_low: tuple[float, ...] | None = None
    """Lower ends of the feature ranges, one per observation dimension (default: the task's settings, else
    the spec's bounds, else measured on random rollouts). Values outside are clipped into the edge tiles."""

    observation_high: tuple[float, ...] | None = None
    """Upper ends of the feature ranges (given together with --observation-low)."""

    action_bins: int = 3
    """Bins per action dimension for continuous actions (the bounds are two of them)."""

    trace_storage: str = "sparse"
    """sparse: keep traces only where they are non-zero (tile coding; much faster with many features);
    dense: one trace per weight (EligibilityTraceUpdater; RBF features always use it). Same numbers."""

    max_steps: int | None = None
    """Time limit per episode in agent steps (truncation). Task default: 5000 on mountain car (which has none);
    elsewhere the task's own (dm-control: 1000 control steps)."""

    action_repeat: int | None = None
    """dm-control tasks: control steps per agent step (the action is repeated, rewards summed). Task default: 4
    (at 100 Hz the effect of one action is too small for Q to tell actions apart); 1 elsewhere."""

    eval_episodes: int = 1
    """After training, greedy episodes per run (no exploration) whose mean return the summary reports."""

    video: bool = False
    """dm-control tasks: after training, film one episode of run 0's greedy policy (last λ) as greedy_policy.gif."""

    def __post_init__(self):
        from components.checks import check_finite_number, check_positive

        super().__post_init__()
        if task_kind(self.task) == "finite":  # (an unknown task fails in task_kind, naming the known ones)
            raise ValueError(f"--task {self.task!r} is a finite MDP; the linear recipes tile continuous "
                             "observations (mountain-car, gymnasium or dm-control tasks). On finite MDPs use "
                             "sarsa_lambda or q_learning (a table is LinearQ over one-hot features)")
        user_ranges = self.observation_low is not None or self.observation_high is not None
        for name, value in task_settings(self.task).items():  # what the command line left unset
            if name.startswith("observation_") and user_ranges:
                continue  # the ranges come as a pair: one given on the command line keeps the task's out
            if getattr(self, name) is None:
                setattr(self, name, value)
        if self.init is None:
            dm_control = task_kind(self.task) == "dm_control" and self.gamma < 1.0
            self.init = round(self.action_repeat / (1.0 - self.gamma), 9) if dm_control else 0.0
        check_counts(("--episodes", self.episodes), ("--runs", self.runs), ("--tilings", self.tilings),
                     ("--eval-episodes", self.eval_episodes),
                     ("--tiles", self.tiles), ("--max-steps", self.max_steps), ("--action-repeat", self.action_repeat))
        if not self.lmbda or any(not 0.0 <= x <= 1.0 for x in self.lmbda):
            raise ValueError(f"--lmbda must be values in [0, 1], got {list(self.lmbda)}")
        if self.bootstrap not in ("sarsa", "q_learning"):
            raise ValueError(f"--bootstrap must be sarsa or q_learning, got {self.bootstrap!r}")
        if self.trace not in ("replacing", "accumulating"):
            raise ValueError(f"--trace must be replacing or accumulating, got {self.trace!r}")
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
        if self.features not in FEATURE_KINDS:
            raise ValueError(f"--features must be one of {', '.join(FEATURE_KINDS)}, got {self.features!r}")
        if self.features == "rbf" and self.trace == "replacing":
            raise ValueError("--trace replacing needs binary features (tile coding); with --features rbf use "
                             "--trace accumulating")
        if self.trace_storage not in ("sparse", "dense"):
            raise ValueError(f"--trace-storage must be sparse or dense, got {self.trace_storage!r}")
        check_finite_number(self.init, "--init")
        check_positive(self.alpha, "--alpha")
        if not 0.0 <= self.epsilon <= 1.0:
            raise ValueError(f"--epsilon must lie in [0, 1], got {self.epsilon}")
        if not 0.0 <= self.gamma <= 1.0:
            raise ValueError(f"--gamma must lie in [0, 1], got {self.gamma}")
        task_kind(self.task)  # an unknown task fails here, naming the known ones
        if self.action_repeat != 1 and task_kind(self.task) != "dm_control":
            raise ValueError(f"--action-repeat applies to dm-control tasks; {self.task!r} is not one")
        if self.video and task_kind(self.task) != "dm_control":
            raise ValueError(f"--video needs a dm-control task (they render headless); {self.task!r} does not render")


class LinearControl(NamedTuple):
    """One batch of linear agents with one trace decay λ: the env, the features-and-head network, the head
    (the weights), the ε-greedy actor, the TD loss and the trace updater that replaces an optimizer."""

    env: object
    network: TensorDictSequential
    head: object
    actor: EpsilonGreedyActor
    loss: ActionValueLoss
    traces: object


def build(config: Config, lmbda: float) -> LinearControl:
    """``config.runs`` agents with trace decay ``lmbda`` on ``config.task``'s discretized actions and features."""
    repeat = {"action_repeat": config.action_repeat} if config.action_repeat != 1 else {}
    env = make_env(config.task, batch_size=[config.runs], seed=config.seed, max_steps=config.max_steps, **repeat)
    env, n_actions = with_discrete_actions(env, config.action_bins)
    if config.observation_low is None:
        low, high = observation_ranges(env)
    else:
        dims = env.observation_spec["observation"].shape[-1]
        if len(config.observation_low) != dims:
            raise ValueError(f"--observation-low/--observation-high need {dims} values for {config.task}'s "
                             f"observation, got {len(config.observation_low)}")
        low = torch.tensor(config.observation_low, dtype=torch.float64)
        high = torch.tensor(config.observation_high, dtype=torch.float64)
    network, head = linear_q_network(low, high, n_actions, config.runs, features=config.features,
                                     tilings=config.tilings, tiles=config.tiles, groups=config.tile_groups,
                                     init=config.init)
    actor = EpsilonGreedyActor(n_actions, config.epsilon, [config.runs],
                               generator=torch.Generator().manual_seed(config.seed))
    loss = ActionValueLoss(network, bootstrap=config.bootstrap, gamma=config.gamma)
    step_size = config.alpha / (network[0].num_tilings if config.features == "tiles" else 1)  # α / active tiles
    if config.features == "tiles" and config.trace_storage == "sparse":
        traces = SparseTraceUpdater(head, gamma=config.gamma, lmbda=lmbda, trace=config.trace, alpha=step_size,
                                    rows_key=head.feature_key)
    else:
        traces = EligibilityTraceUpdater(head, gamma=config.gamma, lmbda=lmbda, trace=config.trace, alpha=step_size)
    return LinearControl(env, network, head, actor, loss, traces)


def train(config: Config, agent: LinearControl, progress=None, tracker: OnlineProgress | None = None):
    """``config.episodes`` episodes per run, the traces updating the weights after every step; returns the
    episode statistics. A ``tracker`` follows the training in the run folder (progress, checkpoints of the weights)."""
    if tracker is not None:
        tracker.watch(head=agent.head)
    watkins = config.bootstrap == "q_learning"
    return run_online_control(
        agent.env, agent.network, agent.actor, agent.loss, None, episodes=config.episodes, progress=progress,
        choose_next_first=True, on_episode_end=tracker,
        after_update=lambda batch, output: control_trace_step(agent.traces, agent.network, batch, output, watkins=watkins))


def unfinished_note(label: str, count: int, runs: int, max_steps: int | None) -> str:
    """The summary's line on greedy policies whose evaluation episodes did not end by termination.

    Such a policy (a mountain car rocking at the bottom of the valley) is cut at the step cap, so its
    return is the cut episode's and the mean greedy return mixes two kinds of run: say so next to it.
    """
    cap = f"{max_steps} steps" if max_steps else "the step limit"
    return (f"{label}: {count} of {runs} runs' greedy policies did not reach the goal (a terminal state) within "
            f"{cap}; the greedy return counts their cut episodes")


def evaluate(config: Config, agent: LinearControl):
    """The greedy policy's returns after training, ``config.eval_episodes`` episodes per run ``[runs, episodes]``,
    and whether each episode ended in a terminal state."""
    return evaluate_policy(agent.env, TensorDictSequential(agent.network, agent.actor), episodes=config.eval_episodes,
                           max_steps=config.max_steps or 100_000, with_terminated=True)


def report(config: Config, run: RunDir, trained: dict, last: LinearControl) -> dict:
    """The curves of every λ (metrics rows, figures), the weights, the table of steps and greedy returns, and
    the summary numbers (returned, not yet written). ``trained``: label -> ``(lmbda, stats, head, greedy_returns,
    reached)``; ``last``: the agent of the last λ (its greedy policy is filmed with --video)."""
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
                lmbda=list(config.lmbda), alpha=config.alpha, **results)


def main(argv: list[str] | None = None) -> dict:
    """Run the recipe with command-line arguments ``argv`` (default: ``sys.argv[1:]``); returns the summary."""
    config = parse_config(Config, argv)
    seed_everything(config.seed)
    with RunDir.create("linear_sarsa_lambda", config) as run:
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
        return run.write_summary(**report(config, run, trained, agent))

if __name__ == "__main__":
    main()
