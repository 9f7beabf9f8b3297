"""SARSA: on-policy TD control with an ε-greedy policy (lecture 000, Sutton & Barto §6.4).

After every step the visited pair moves towards the SARSA target, the reward plus the value of the
action actually chosen next::

    Q(S, A) ← Q(S, A) + α [R + γ Q(S', A') − Q(S, A)]

`--target expected_sarsa` or `q_learning` swaps the bootstrap value for Σ π(a|S') Q(S', a) or
max_a Q(S', a); `--n-steps n` uses the n-step return. `--runs N` trains N independent agents in one
batched run; the plots show their mean and standard error::

    python -m recipes sarsa --task windy-gridworld --episodes 170 --runs 10

`--engine fused` runs the same one-step algorithm on a finite MDP through the compiled engine
(:class:`~components.runtime.fused_control.FusedTabularControl`): a minute to compile, then about 10x a
plain-Python loop, for experiments with thousands of runs::

    python -m recipes q_learning --engine fused --runs 10000 --episodes 500 --no-compare
"""

from __future__ import annotations

import dataclasses
from typing import ClassVar

import torch
from tensordict.nn import TensorDictSequential

from components.envs import make_env, task_kind
from components.functional import epsilon_greedy_probabilities
from components.modules import EpsilonGreedyActor, QTable
from components.objectives.td_control import TD_CONTROL_TARGETS, TDControlLoss
from components.runtime import Preset, RunDir, TabularTaskConfig, check_counts, parse_config, plot_curves, seed_everything, standard_error
from components.runtime.approximation import make_tabular_env
from components.runtime.evaluation import evaluate_policy
from components.runtime.fused_control import FusedTabularControl
from components.runtime.episodes import EpisodeCurveLog, final_returns
from components.runtime.online import OnlineProgress, run_online_control
from components.runtime.video import record_episode
from components.runtime.reporting import learned_states, report_solution


ENGINES = ("composed", "fused")


@dataclasses.dataclass
class Config(TabularTaskConfig):
    """Tabular TD control (SARSA, Expected SARSA, Q-learning; one-step or n-step) with ε-greedy exploration."""

    PRESETS: ClassVar[dict[str, Preset]] = {
        "book": Preset(("--task", "windy-gridworld", "--episodes", "170", "--runs", "10"),
                       "S&B Example 6.5 / Figure 6.3: SARSA on the windy gridworld, 10 runs x 170 episodes"),
    }

    task: str = "windy-gridworld"
    """Task: a finite MDP (windy-gridworld, Example 6.5; cliff-walking, Example 6.6; ...), or a continuous one
    (mountain-car, CartPole-v1, cartpole-balance, ...) through state and action discretization."""

    target: str = "sarsa"
    """Bootstrap of the TD target: sarsa, expected_sarsa or q_learning."""

    n_steps: int = 1
    """n of the n-step return (1 = one-step TD)."""

    episodes: int = 50
    """Budget: episodes per run (--preset book: 170, the book's Figure 6.3)."""

    runs: int = 10
    """Independent runs (agents), stepped as one batch."""

    alpha: float = 0.5
    """Step size α."""

    epsilon: float = 0.1
    """Exploration rate ε of the ε-greedy behaviour policy."""

    init: float = 0.0
    """Initial value of every Q(s, a) (positive values explore optimistically)."""

    max_steps: int = 1_000_000
    """Safety cap on batched env steps (a policy that never reaches the goal stops here)."""

    engine: str = "composed"
    """composed: the kit's modules and losses stepped by run_online_control (any task, n-step); fused: one
    compiled step on bare tensors (finite MDPs, one-step targets; compiling takes about a minute)."""

    def __post_init__(self):
        from components.checks import check_finite_number, check_interval, check_unit_interval
        from components.runtime.config import check_tables_fit

        super().__post_init__()
        if self.target not in TD_CONTROL_TARGETS:
            raise ValueError(f"--target must be one of {', '.join(TD_CONTROL_TARGETS)}, got {self.target!r}")
        if self.engine not in ENGINES:
            raise ValueError(f"--engine must be one of {', '.join(ENGINES)}, got {self.engine!r}")
        if self.engine == "fused" and (task_kind(self.task) != "finite" or self.n_steps != 1):
            raise ValueError(f"--engine fused runs one-step targets on finite MDPs; got --task {self.task} "
                             f"--n-steps {self.n_steps} (use --engine composed)")
        check_interval(self.alpha, "--alpha", 0, 1, open_low=True)
        check_unit_interval(self.epsilon, "--epsilon")
        check_finite_number(self.init, "--init")
        check_counts(("--n-steps", self.n_steps), ("--episodes", self.episodes), ("--runs", self.runs),
                     ("--max-steps", self.max_steps))
        check_tables_fit("--runs", self.runs, self.task, "S, A")


def train(config: Config, *, sparse_grad: bool = True):
    """Build the env, the Q-table, the ε-greedy actor, the loss and the SGD optimizer for online TD control.

    ``sparse_grad=True`` makes each SGD step touch only the rows read, not every run's whole table
    (:class:`~components.modules.QTable`); an updater that keeps dense traces of the gradient passes False.

    Returns ``(env, q_table, actor, loss, optimizer)``.
    """
    env = make_tabular_env(config.task, [config.runs], seed=config.seed, state_bins=config.state_bins,
                           action_bins=config.action_bins, action_repeat=config.action_repeat)
    gamma = env.gamma if config.gamma is None else config.gamma
    q_table = QTable(env.n_states, env.n_actions, batch_shape=[config.runs], init=config.init, sparse_grad=sparse_grad)
    actor = EpsilonGreedyActor(env.n_actions, config.epsilon, batch_shape=[config.runs],
                               generator=torch.Generator().manual_seed(config.seed))
    loss = TDControlLoss(q_table, target=config.target, gamma=gamma, n_steps=config.n_steps,
                         target_policy=lambda q: epsilon_greedy_probabilities(q, actor.epsilon))
    optimizer = torch.optim.SGD(q_table.parameters(), lr=config.alpha)
    return env, q_table, actor, loss, optimizer


def learn(config: Config, progress=None, tracker: OnlineProgress | None = None):
    """Train with ``config.engine``; returns ``(stats, q_table, env, actor)``.

    The fused engine's tables come back as a :class:`~components.modules.QTable` (and the env and actor that
    :func:`train` builds), so that what follows the training is the same for both engines. A ``tracker``
    follows the composed engine's training in the run folder (curve, progress, Q-table checkpoints).
    """
    env, q_table, actor, loss, optimizer = train(config)
    if config.engine == "composed":
        if tracker is not None:
            tracker.watch(q=q_table)
        stats = run_online_control(env, q_table, actor, loss, optimizer, episodes=config.episodes,
                                   n_steps=config.n_steps, progress=progress, max_steps=config.max_steps,
                                   on_episode_end=tracker)
        return stats, q_table, env, actor
    engine = FusedTabularControl(make_env(config.task), runs=config.runs, bootstrap=config.target, alpha=config.alpha,
                                 epsilon=config.epsilon, gamma=config.gamma, init=config.init, seed=config.seed)
    print(f"{config.target}: compiling the fused step (about a minute), then {config.runs} runs")
    stats = engine.run(config.episodes, progress=progress, max_steps=config.max_steps)
    q_table = QTable(env.n_states, env.n_actions, batch_shape=[config.runs], init=engine.q_values)
    return stats, q_table, env, actor


def run(config: Config, recipe: str) -> dict:
    """Train, then log, plot and summarise; shared by the sarsa, expected_sarsa, q_learning and nstep_sarsa recipes."""
    seed_everything(config.seed)
    with RunDir.create(recipe, config) as run_dir:
        bar = run_dir.progress(total=config.episodes, desc=f"{config.target} episodes", unit="ep")
        # Curve rows, progress and Q-table checkpoints as the runs go: a stopped run keeps them.
        tracker = OnlineProgress(run_dir, env_steps_per_step=config.runs * config.action_repeat)
        stats, q_table, env, actor = learn(config, bar, tracker)
        tracker(stats)  # (the fused engine reports only at its end)
        tracker.watch(q=q_table).save()
        label = config.target if config.n_steps == 1 else f"{config.n_steps}-step {config.target}"
        summary = report_control(run_dir, config, stats, q_table, label, env=env, actor=actor, curve=tracker.curve)
        if config.video:
            print(f"video: {record_episode(env, TensorDictSequential(q_table, actor), run_dir.path / 'greedy_policy.gif')}")
        summary.update(target=config.target, n_steps=config.n_steps)
        return run_dir.write_summary(**summary)


def report_control(run_dir, config, stats, q_table, label: str, *, env=None, actor=None, curve=None) -> dict:
    """What every tabular control recipe shows at the end: one metrics row per episode index (those the
    :class:`~components.runtime.episodes.EpisodeCurveLog` ``curve`` has not written yet), the return curve
    and Figure 6.3's episodes-vs-steps, run 0's greedy policy, and the summary numbers (returned, not yet
    written). On a continuous task (which has a time limit) with ``env`` and ``actor`` given, also the
    greedy policy's return, one episode per run."""
    (curve or EpisodeCurveLog(run_dir.log)).update(stats)
    returns = stats.completed_returns()
    lengths = stats.lengths[:, : returns.shape[1]]
    steps_so_far = lengths.cumsum(1).double()  # [runs, K] time step at which each episode ended
    run_dir.save_figure(plot_curves(None, {label: returns}, "episode", "sum of rewards during episode",
                                    f"{label} on {config.task}: α={config.alpha}, ε={config.epsilon}"), "returns")
    run_dir.save_figure(episodes_vs_steps(steps_so_far, label, config.task), "episodes_vs_steps")

    if task_kind(config.task) == "finite":  # a finite MDP can print and draw the greedy policy
        greedy_values, greedy_policy = q_table.values[0].max(-1)
        single = make_env(config.task, seed=config.seed)
        print(f"{label} on {config.task}, run 0's greedy policy after {returns.shape[1]} episodes:")
        report_solution(run_dir, single, greedy_values, greedy_policy, title=f"{label} (run 0): greedy policy",
                        visited=learned_states(q_table.values[0], config.init))

    last, window = final_returns(returns)
    total_steps = steps_so_far[:, -1]  # per run: time steps its budgeted episodes took
    summary = dict(
        # env steps: the simulator's control steps (with --action-repeat k, k per agent step)
        env_steps=stats.steps * config.runs * config.action_repeat, agent_steps=stats.steps * config.runs,
        episodes=stats.total_episodes, runs=config.runs,
        final_mean_return=last.mean().item(), final_mean_return_se=standard_error(last),
        time_steps_mean=total_steps.mean().item(), time_steps_se=standard_error(total_steps),
        episodes_in_first_8000_steps=(steps_so_far <= 8000).sum(1).double().mean().item(),
    )
    if env is not None and task_kind(config.task) != "finite":
        greedy = evaluate_policy(env, TensorDictSequential(q_table, actor), max_steps=100_000).mean(1)
        summary.update(greedy_return=greedy.mean().item(), greedy_return_se=standard_error(greedy))
        print(f"greedy policy's return (one episode per run): {summary['greedy_return']:.1f} "
              f"± {summary['greedy_return_se']:.1f}")
    print(f"mean return {window}: {summary['final_mean_return']:.2f} "
          f"± {summary['final_mean_return_se']:.2f}; episodes completed in the first 8000 steps: "
          f"{summary['episodes_in_first_8000_steps']:.1f}")
    return summary


def compare_targets(config: Config, recipe: str, targets=TD_CONTROL_TARGETS) -> dict:
    """Train one batch of runs per target on the same task and seed; one figure with all curves
    (the book's Figure 6.4 comparison on cliff walking)."""
    seed_everything(config.seed)
    with RunDir.create(recipe, config) as run_dir:
        curves, results, before = {}, {}, {"env_steps": 0, "episodes": 0}
        for target in targets:
            variant = dataclasses.replace(config, target=target)
            bar = run_dir.progress(total=config.episodes, desc=f"{target} episodes", unit="ep")
            tracker = OnlineProgress(run_dir, env_steps_per_step=config.runs, curve=False, checkpoint=f"checkpoint_{target}.pt",
                                     env_steps_before=before["env_steps"], episodes_before=before["episodes"])
            stats, q_table, env, actor = learn(variant, bar, tracker)
            tracker(stats)
            tracker.watch(q=q_table).save()
            before = tracker.progress()
            returns = stats.completed_returns()
            curves[target] = returns
            if config.video:
                record_episode(env, TensorDictSequential(q_table, actor), run_dir.path / f"greedy_policy_{target}.gif")
            last, window = final_returns(returns)
            results[f"{target}_final_mean_return"] = last.mean().item()
            results[f"{target}_final_mean_return_se"] = standard_error(last)
            results[f"{target}_env_steps"] = stats.steps * config.runs
            if task_kind(config.task) == "finite":
                single = make_env(config.task, seed=config.seed)
                greedy_values, greedy_policy = q_table.values[0].max(-1)
                grid = {"visited": learned_states(q_table.values[0], config.init)} if hasattr(single, "layout") else {}
                run_dir.save_figure(single.render(values=greedy_values, policy=greedy_policy, **grid,
                                                  title=f"{target} (run 0): greedy policy"), f"policy_{target}")
            print(f"{target:>15}: mean return {window} "
                  f"{results[f'{target}_final_mean_return']:.2f} ± {results[f'{target}_final_mean_return_se']:.2f}")
        k = min(c.shape[1] for c in curves.values())
        for episode in range(k):
            run_dir.log(episode=episode + 1, **{f"{t}_mean_return": c[:, episode].mean().item() for t, c in curves.items()})
        fig = plot_curves(None, {t: smooth(c[:, :k]) for t, c in curves.items()}, "episode",
                          "sum of rewards during episode (10-episode moving average)",
                          f"{config.task}: α={config.alpha}, ε={config.epsilon}, {config.runs} runs")
        if task_kind(config.task) == "finite":  # the book's window for cliff walking's returns
            fig.axes[0].set_ylim(-100, 0)
        run_dir.save_figure(fig, "comparison")
        env_steps = sum(v for key, v in results.items() if key.endswith("_env_steps"))
        return run_dir.write_summary(env_steps=env_steps, episodes=config.episodes * config.runs * len(targets),
                                     runs=config.runs, **results)


def smooth(returns: torch.Tensor, window: int = 10) -> torch.Tensor:
    """Moving average over episodes (the book smooths its Figure 6.4 curves the same way)."""
    kernel = torch.ones(1, 1, window, dtype=returns.dtype) / window
    padded = torch.nn.functional.pad(returns.unsqueeze(1), (window - 1, 0), mode="replicate")
    return torch.nn.functional.conv1d(padded, kernel).squeeze(1)


def episodes_vs_steps(steps_so_far: torch.Tensor, label: str, task: str):
    """Book Figure 6.3: episodes completed (y) against time steps (x), mean over runs."""
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.5, 3.6))
    episodes = torch.arange(1, steps_so_far.shape[1] + 1)
    ax.plot(steps_so_far.mean(0).numpy(), episodes.numpy(), label=label)
    ax.set_xlabel("time steps")
    ax.set_ylabel("episodes")
    ax.set_title(f"{label} on {task}")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    return fig


def main(argv: list[str] | None = None) -> dict:
    """Run the recipe with command-line arguments ``argv`` (default: ``sys.argv[1:]``); returns the summary."""
    return run(parse_config(Config, argv), "sarsa")


if __name__ == "__main__":
    main()
