"""What planning and tabular recipes show at the end: the solution as text, as a picture, as JSON; the tabular
control recipes' curves, greedy policies and summary numbers (:func:`report_control`), and their comparison
of bootstraps on one task (:func:`compare_bootstraps`, the book's Figure 6.4)."""

from __future__ import annotations

import torch

from components.envs.drawing import most_likely_path, path_caption

__all__ = ["greedy_trajectory", "report_solution", "plot_convergence", "OptimalPolicyCheck", "learned_states",
           "report_control", "compare_bootstraps"]


def greedy_trajectory(env, policy, max_steps: int = 100) -> torch.Tensor:
    """States visited by one episode of the deterministic ``policy`` (``[S]`` action table).

    Uses TorchRL's ``env.rollout`` with the table wrapped as a TensorDict module; the env must be
    unbatched. Returns the start state followed by every next state.
    """
    from tensordict.nn import TensorDictModule

    policy = torch.as_tensor(policy, dtype=torch.long).reshape(-1)
    actor = TensorDictModule(lambda observation: policy[observation], in_keys=["observation"], out_keys=["action"])
    rollout = env.rollout(max_steps, policy=actor)
    return torch.cat([rollout["observation"][:1], rollout["next", "observation"]])


def plot_convergence(deltas, xlabel: str = "sweep", title: str = ""):
    """Semi-log plot of ``max |V_{k+1} - V_k|`` per sweep."""
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.2))
    steps = range(1, len(deltas) + 1)
    ax.semilogy(steps, [max(d, 1e-300) for d in deltas], marker="." if len(deltas) < 50 else None)
    ax.set_xlabel(xlabel)
    ax.set_ylabel("max |ΔV|")
    ax.set_title(title)
    ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    return fig


def report_planning(run, env, result, *, method: str, task: str, gamma: float, unit: str, status: str) -> dict:
    """What a planning recipe shows of a :class:`~components.planning.PlanningResult`: the change per ``unit``
    (sweep or iteration) as metrics rows, one line with the ``status``, the solution (:func:`report_solution`)
    and the value of the start distribution. Returns :func:`report_solution`'s summary numbers."""
    for k, change in enumerate(result.deltas, start=1):
        run.log(**{unit: k, "max_value_change": change})
    print(f"{method} on {task} (γ = {gamma:g}): {result.sweeps} {unit}s, {status}\n")
    shown = report_solution(run, env, result.values, result.policy, deltas=result.deltas, xlabel=unit,
                            title=f"{method}: {task}, γ = {gamma:g}")
    print(f"\nvalue of the start distribution: {shown['start_value']:.4f}   (outputs in {run.path})")
    return shown


def report_solution(run, env, values, policy, *, deltas=None, title: str = "", xlabel: str = "sweep",
                    print_text: bool = True, visited=None) -> dict:
    """Print and save a solved MDP: ``solution.txt``, ``solution.json``, ``policy.png`` (values,
    greedy arrows and, for grid tasks, the policy's most likely path) and ``convergence.png``.

    ``visited`` (``[S]`` bool, grid tasks) marks the states a learner saw; the others are drawn as unvisited.

    Returns ``{"start_value": Σ_s d0(s) V(s)}``, the value of the task's start distribution.
    """
    values = torch.as_tensor(values)
    policy = torch.as_tensor(policy)
    text = env.describe(values, policy)
    if print_text:
        print(text)
    run.save_text("solution.txt", text + "\n")
    model = env.model
    run.save_json("solution.json", {
        "state_names": list(model.state_names) if model.state_names else list(range(model.n_states)),
        "action_names": list(model.action_names) if model.action_names else list(range(model.n_actions)),
        "values": values, "policy": policy,
    })
    trajectory, picture_title, grid = None, title, {}
    if hasattr(env, "layout"):  # a grid: the most likely path, not one sampled episode that may slip (issue 23)
        trajectory = most_likely_path(env.model, policy)
        picture_title = f"{title}\n{path_caption(env.model, policy)}"
        grid = {"visited": visited}
    run.save_figure(env.render(values=values, policy=policy, trajectory=trajectory, title=picture_title, **grid),
                    "policy.png")
    if deltas:
        run.save_figure(plot_convergence(deltas, xlabel=xlabel, title=title), "convergence.png")
    return {"start_value": float((model.initial.to(values.dtype) * values).sum())}


class OptimalPolicyCheck:
    """How close the greedy policies of learned Q-tables are to the optimum of a finite MDP.

    Value iteration on the task's exact model gives ``Q*``; a state's optimal actions are those within
    ``1e-6`` of its best (ties: either is optimal). The **clear-cut** states are the decision
    (non-terminal) states whose two best optimal actions differ by at least ``near_tie`` in ``Q*``: where
    they differ by less, a learner needs a very large number of returns to tell them apart, so headline
    agreements leave those near-ties out (on blackjack 5 of 200 states at 0.02). Used by the tabular
    control recipes that compare with the optimum.

    Args:
        model: the task's :class:`~components.envs.FiniteModel`.
        gamma: discount; ``None`` uses the model's.
        near_tie: the ``Q*`` gap below which a state is a near-tie, >= 0.
        max_sweeps: sweep budget of value iteration and of the policy evaluations.

    Attributes:
        optimal: the :class:`~components.planning.PlanningResult` of value iteration.
        optimal_value: ``Σ_s d0(s) V*(s)``, the optimal value of the start distribution.
        decision_states, clear_states: state indices (int64).
    """

    def __init__(self, model, gamma: float | None = None, near_tie: float = 0.02, max_sweeps: int = 10_000):
        from components.planning import greedy_action_mask, value_iteration

        if near_tie < 0:
            raise ValueError(f"near_tie must be >= 0, got {near_tie}")
        self.model, self.gamma, self.max_sweeps = model, gamma, max_sweeps
        self.optimal = value_iteration(model, gamma=gamma, max_sweeps=max_sweeps)
        self.optimal_actions = greedy_action_mask(self.optimal.q_values, atol=1e-6)  # [S, A]
        decision = ~model.terminal
        n_actions = self.optimal.q_values.shape[-1]
        top2 = self.optimal.q_values.topk(min(2, n_actions), dim=-1).values
        clear = decision & ((top2[:, 0] - top2[:, -1]) >= near_tie) if n_actions > 1 else decision
        self.decision_states = decision.nonzero().squeeze(-1)
        self.clear_states = clear.nonzero().squeeze(-1)
        self.optimal_value = float(model.initial @ self.optimal.values)

    def agreement(self, q_values: torch.Tensor, states: torch.Tensor | None = None) -> torch.Tensor:
        """``[runs]``: the fraction of ``states`` (default: the clear-cut ones) where the greedy action of
        ``q_values`` ``[runs, S, A]`` (lowest index on ties) is optimal."""
        states = self.clear_states if states is None else states
        greedy = q_values[:, states].argmax(-1, keepdim=True)
        optimal = self.optimal_actions[states].expand(len(q_values), -1, -1)
        return optimal.gather(-1, greedy).squeeze(-1).double().mean(-1)

    def greedy_values(self, q_values: torch.Tensor) -> torch.Tensor:
        """``[runs]``: the exact value (policy evaluation on the model, start distribution) of each
        run's greedy policy."""
        from components.planning import policy_evaluation

        greedy = q_values.argmax(-1)
        values = policy_evaluation(self.model, greedy, gamma=self.gamma, max_sweeps=self.max_sweeps).values
        return values @ self.model.initial


def learned_states(q_values: torch.Tensor, init: float) -> torch.Tensor:
    """``[S]`` bool: the states whose Q-values ``[S, A]`` moved from their initial value ``init``.

    These are the states one run learned from, for the picture to draw the others as unvisited rather
    than as a bright ``init``. (A visited state's values move in the kit's grid tasks: every step costs.)
    """
    return (q_values.detach() != init).any(-1)


def report_control(run_dir, stats, q_table, label: str, *, task: str, alpha: float, epsilon: float, seed: int = 0,
                   init: float = 0.0, action_repeat: int = 1, env=None, actor=None, curve=None,
                   video: bool = False) -> dict:
    """What every tabular control recipe shows at the end: one metrics row per episode index (those the
    :class:`~components.loops.episodes.EpisodeCurveLog` ``curve`` has not written yet), the return curve
    and Figure 6.3's episodes-vs-steps, run 0's greedy policy, and the summary numbers (returned, not yet
    written). On a continuous task (which has a time limit) with ``env`` and ``actor`` given, also the
    greedy policy's return, one episode per run; with ``video``, a film of run 0's greedy policy.

    ``stats`` and ``q_table`` are the training's (:func:`~components.loops.train_tabular_control`); ``task``,
    ``alpha``, ``epsilon``, ``seed``, ``init`` and ``action_repeat`` are the settings it ran with (for titles,
    the greedy policy's picture and the env-step count)."""
    from tensordict.nn import TensorDictSequential

    from components.envs import make_env, task_kind
    from components.functional import standard_error
    from components.loops.episodes import EpisodeCurveLog, final_returns
    from components.loops.evaluation import evaluate_policy

    from .plots import episodes_vs_steps, plot_curves
    from .video import record_episode

    (curve or EpisodeCurveLog(run_dir.log)).update(stats)
    returns = stats.completed_returns()
    runs = returns.shape[0]
    lengths = stats.lengths[:, : returns.shape[1]]
    steps_so_far = lengths.cumsum(1).double()  # [runs, K] time step at which each episode ended
    run_dir.save_figure(plot_curves(None, {label: returns}, "episode", "sum of rewards during episode",
                                    f"{label} on {task}: α={alpha}, ε={epsilon}"), "returns")
    run_dir.save_figure(episodes_vs_steps(steps_so_far, label, task), "episodes_vs_steps")

    if task_kind(task) == "finite":  # a finite MDP can print and draw the greedy policy
        greedy_values, greedy_policy = q_table.values[0].max(-1)
        single = make_env(task, seed=seed)
        print(f"{label} on {task}, run 0's greedy policy after {returns.shape[1]} episodes:")
        report_solution(run_dir, single, greedy_values, greedy_policy, title=f"{label} (run 0): greedy policy",
                        visited=learned_states(q_table.values[0], init))

    last, window = final_returns(returns)
    total_steps = steps_so_far[:, -1]  # per run: time steps its budgeted episodes took
    summary = dict(
        # env steps: the simulator's control steps (with --action-repeat k, k per agent step)
        env_steps=stats.steps * runs * action_repeat, agent_steps=stats.steps * runs,
        episodes=stats.total_episodes, runs=runs,
        final_mean_return=last.mean().item(), final_mean_return_se=standard_error(last),
        time_steps_mean=total_steps.mean().item(), time_steps_se=standard_error(total_steps),
        episodes_in_first_8000_steps=(steps_so_far <= 8000).sum(1).double().mean().item(),
    )
    if env is not None and task_kind(task) != "finite":
        greedy = evaluate_policy(env, TensorDictSequential(q_table, actor), max_steps=100_000).mean(1)
        summary.update(greedy_return=greedy.mean().item(), greedy_return_se=standard_error(greedy))
        print(f"greedy policy's return (one episode per run): {summary['greedy_return']:.1f} "
              f"± {summary['greedy_return_se']:.1f}")
    print(f"mean return {window}: {summary['final_mean_return']:.2f} "
          f"± {summary['final_mean_return_se']:.2f}; episodes completed in the first 8000 steps: "
          f"{summary['episodes_in_first_8000_steps']:.1f}")
    if video:
        print(f"video: {record_episode(env, TensorDictSequential(q_table, actor), run_dir.path / 'greedy_policy.gif')}")
    return summary


def compare_bootstraps(run_dir, learn, bootstraps, *, task: str, runs: int, episodes: int, alpha: float,
                       epsilon: float, seed: int = 0, init: float = 0.0, video: bool = False) -> dict:
    """Train one batch of ``runs`` runs per bootstrap on the same task and seed; one figure with all curves
    (the book's Figure 6.4 comparison on cliff walking), each bootstrap's greedy policy, and the summary
    numbers per bootstrap (returned, not yet written).

    ``learn(bootstrap, progress, tracker)`` trains one batch and returns ``(stats, q_table, env, actor)``;
    the other arguments are the settings it runs with."""
    from tensordict.nn import TensorDictSequential

    from components.envs import make_env, task_kind
    from components.functional import moving_average, standard_error
    from components.loops.episodes import final_returns
    from components.loops.online import OnlineProgress

    from .plots import plot_curves
    from .video import record_episode

    curves, results, before = {}, {}, {"env_steps": 0, "episodes": 0}
    for bootstrap in bootstraps:
        bar = run_dir.progress(total=episodes, desc=f"{bootstrap} episodes", unit="ep")
        tracker = OnlineProgress(run_dir, env_steps_per_step=runs, curve=False, checkpoint=f"checkpoint_{bootstrap}.pt",
                                 env_steps_before=before["env_steps"], episodes_before=before["episodes"])
        stats, q_table, env, actor = learn(bootstrap, bar, tracker)
        before = tracker.progress()
        returns = stats.completed_returns()
        curves[bootstrap] = returns
        if video:
            record_episode(env, TensorDictSequential(q_table, actor), run_dir.path / f"greedy_policy_{bootstrap}.gif")
        last, window = final_returns(returns)
        results[f"{bootstrap}_final_mean_return"] = last.mean().item()
        results[f"{bootstrap}_final_mean_return_se"] = standard_error(last)
        results[f"{bootstrap}_env_steps"] = stats.steps * runs
        if task_kind(task) == "finite":
            single = make_env(task, seed=seed)
            greedy_values, greedy_policy = q_table.values[0].max(-1)
            grid = {"visited": learned_states(q_table.values[0], init)} if hasattr(single, "layout") else {}
            run_dir.save_figure(single.render(values=greedy_values, policy=greedy_policy, **grid,
                                              title=f"{bootstrap} (run 0): greedy policy"), f"policy_{bootstrap}")
        print(f"{bootstrap:>15}: mean return {window} "
              f"{results[f'{bootstrap}_final_mean_return']:.2f} ± {results[f'{bootstrap}_final_mean_return_se']:.2f}")
    k = min(c.shape[1] for c in curves.values())
    for episode in range(k):
        run_dir.log(episode=episode + 1, **{f"{b}_mean_return": c[:, episode].mean().item() for b, c in curves.items()})
    fig = plot_curves(None, {b: moving_average(c[:, :k]) for b, c in curves.items()}, "episode",
                      "sum of rewards during episode (10-episode moving average)",
                      f"{task}: α={alpha}, ε={epsilon}, {runs} runs")
    if task_kind(task) == "finite":  # the book's window for cliff walking's returns
        fig.axes[0].set_ylim(-100, 0)
    run_dir.save_figure(fig, "comparison")
    env_steps = sum(v for key, v in results.items() if key.endswith("_env_steps"))
    return dict(env_steps=env_steps, episodes=episodes * runs * len(bootstraps), runs=runs, **results)
