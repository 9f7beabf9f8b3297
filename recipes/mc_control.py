"""GLIE Monte-Carlo control: learn Q from complete episodes with ε-greedy exploration that decays to 0 (note 000; S&B §5.3-5.4).

Every episode of every run, with the ε-greedy policy of the current Q (lecture note 000)::

    sample the k-th episode S_1, A_1, R_2, ..., S_T with π = ε-greedy(Q)
    for each (S_t, A_t) in it (first visits, or every visit):
        N(S_t, A_t) ← N(S_t, A_t) + 1
        Q(S_t, A_t) ← Q(S_t, A_t) + (1 / N(S_t, A_t)) (G_t − Q(S_t, A_t))
    ε ← 1/k                        (--schedule episodes)
    or, per state, ε(s) = N0 / (N0 + N(s))  (--schedule state-visits, the default)

Both schedules are GLIE. The lecture's ε = 1/k ends exploration for all states at once after ~ln k
exploratory episodes; on blackjack that freezes the estimates of rarely seen states and stalls near 80%
agreement with Figure 5.2. Decaying ε per state (N0 = 100, as in the course's Easy21 assignment) keeps
exploring the rare states and recovers the figure.

`--exploring-starts` is Monte-Carlo ES (Sutton & Barto §5.3) instead: every episode starts from a
uniformly random state and first action, and the agent is greedy after that. The learned greedy policy
is compared with the exact optimum (value iteration on the task's model): on blackjack, the book's
Figure 5.2::

    python -m recipes mc_control                        # blackjack: 10 agents x 500 000 episodes
    python -m recipes mc_control --preset book          # 10 agents x 2 000 000 episodes: Figure 5.2
    python -m recipes mc_control --schedule episodes    # the lecture's ε_k = 1/k
    python -m recipes mc_control --preset exploring-starts   # the book's method for Figure 5.2
    python -m recipes mc_control --task gridworld-4x3 --every-visit --envs-per-run 10 --episodes 20000
"""

from __future__ import annotations

import dataclasses
import math
from typing import ClassVar, Literal

import torch
import tyro
from tensordict.nn import TensorDictSequential
from torchrl.envs import StepCounter, TransformedEnv

from components.data.episodes import EpisodeBuffer
from components.envs import make_env
from components.modules import ConstantSchedule, EpsilonGreedyActor, GlieSchedule, QTable, StateVisitSchedule
from components.objectives.mc_control import MCControlLoss
from components.io import Preset, FiniteTaskConfig, RunDir, check_counts, parse_config, plot_curves
from components.checks import check_finite
from components.loops import seed_everything
from components.functional import standard_error
from components.loops.online import CHECKPOINT_EVERY_S, ProgressSignal
from components.io.reporting import OptimalPolicyCheck, report_solution

# What the buffer keeps of every transition: what the loss reads, and the behaviour log-probability.
EPISODE_KEYS_USED = ["observation", "action", "action_log_prob", ("next", "reward"), ("next", "done"),
                     ("next", "terminated"), ("next", "truncated")]


@dataclasses.dataclass
class Config(FiniteTaskConfig):
    """GLIE Monte-Carlo control (or Monte-Carlo ES) on a built-in finite MDP."""

    task: str = "blackjack"
    """Finite-MDP task: blackjack (default), gridworld-4x3, cliff-walking, ... (see the docs' task list)."""

    episodes: int = 500_000
    """Budget: episodes per run (each agent learns from exactly this many; --preset book: 2 000 000)."""

    PRESETS: ClassVar[dict[str, Preset]] = {
        "book": Preset(("--task", "blackjack", "--episodes", "2000000", "--runs", "10"),
                       "S&B Figure 5.2 by GLIE MC control (ε per state): blackjack, 10 agents x 2 000 000 episodes"),
        "exploring-starts": Preset(("--task", "blackjack", "--exploring-starts", "--episodes", "2000000", "--runs", "10"),
                                   "S&B Figure 5.2 by the book's own method, Monte-Carlo ES, 10 agents x 2 000 000 episodes"),
    }

    runs: int = 10
    """Independent agents, stepped as one batch; curves show their mean ± standard error."""

    envs_per_run: int = 1000
    """Episodes each agent plays at the same time (parallel copies of the env). 1 is the lecture's loop:
    one episode, one update. With more, every update averages the returns of all the agent's episodes
    that ended at that step (exactly: the weights are 1/N), and ε_k counts all of its episodes, so the
    first envs-per-run episodes are played with ε = 1. Use fewer for tasks with long episodes."""

    first_visit: tyro.conf.FlagCreatePairsOff[bool] = False
    """First-visit Monte-Carlo: only the first visit of a pair in an episode counts. It is used unless
    --every-visit is given, so this flag only states the choice."""

    every_visit: tyro.conf.FlagCreatePairsOff[bool] = False
    """Every-visit Monte-Carlo: every visit counts. (Blackjack never revisits a state: the same there.)"""

    exploring_starts: bool = False
    """Monte-Carlo ES (book §5.3): start every episode from a uniformly random state and first action,
    then act greedily (ε = 0), instead of GLIE ε-greedy from the task's start distribution."""

    schedule: Literal["state-visits", "episodes"] = "state-visits"
    """GLIE exploration: "state-visits" is ε(s) = N0 / (N0 + N(s)) with N(s) the run's visits of s;
    "episodes" is the lecture's ε_k = min(1, scale / k) in the run's k-th episode."""

    n0: float = 100.0
    """N0 of the state-visits schedule: ε(s) = 1/2 after N0 visits of s."""

    epsilon_scale: float = 1.0
    """Scale of the episodes schedule ε_k = min(1, scale / k); 1 is the lecture's 1/k."""

    alpha: float | None = None
    """Constant step size in (0, 1]; default: the sample average 1/N(s, a) of GLIE Monte-Carlo."""

    max_steps: int | None = None
    """Time limit per episode (the episode is truncated). Default: the task's own, else 1000."""

    near_tie: float = 0.02
    """States whose two best optimal actions differ by less than this in Q* are near-ties: the headline
    agreement leaves them out (on blackjack 5 of 200 states at 0.02)."""

    evaluations: int = 50
    """Points on the learning curves."""

    def __post_init__(self):
        from components.checks import check_interval, check_non_negative, check_positive
        from components.io.config import check_tables_fit

        super().__post_init__()
        check_counts(("--episodes", self.episodes), ("--runs", self.runs), ("--envs-per-run", self.envs_per_run),
                     ("--evaluations", self.evaluations), ("--max-steps", self.max_steps))
        check_tables_fit("--runs", self.runs, self.task, "S, A")
        if self.first_visit and self.every_visit:
            raise ValueError("--first-visit and --every-visit exclude each other: give one of them")
        check_positive(self.epsilon_scale, "--epsilon-scale")
        check_positive(self.n0, "--n0")
        if self.alpha is not None:
            check_interval(self.alpha, "--alpha", 0, 1, open_low=True)
        check_non_negative(self.near_tie, "--near-tie")


@dataclasses.dataclass
class Agents:
    """``runs`` x ``envs_per_run`` copies of the task, the optimum to compare with, and per run a Q-table, the
    ε-greedy actor, the MC loss, SGD and the buffer that hands over finished episodes."""

    base: object
    env: object
    check: OptimalPolicyCheck
    q: QTable
    actor: EpsilonGreedyActor
    loss: MCControlLoss
    optimizer: torch.optim.Optimizer
    buffer: EpisodeBuffer
    gamma: float


def build(config: Config, generator: torch.Generator) -> Agents:
    """The envs (with a step counter for the time limit), the optimum (value iteration on the task's model,
    and its clear-cut states), and the modules: a Q-table per run, the ε-greedy actor (GLIE per state or per
    episode, or greedy for exploring starts), the loss, and SGD with lr 1 (the loss's weights 1/N are the
    step sizes)."""
    n, E = config.runs, config.envs_per_run
    base = make_env(config.task, batch_size=[n, E], seed=config.seed)
    S, A, model = base.n_states, base.n_actions, base.model
    gamma = base.gamma if config.gamma is None else config.gamma
    time_limit = config.max_steps or base.max_steps or 1000
    # StepCounter keeps its count in the tensordict, so set_state (exploring starts) cannot disturb it.
    env = TransformedEnv(base, StepCounter(max_steps=time_limit))
    check = OptimalPolicyCheck(model, gamma=gamma, near_tie=config.near_tie, max_sweeps=base.max_steps or 10_000)
    q = QTable(S, A, batch_shape=[n])
    if config.exploring_starts:
        schedule = ConstantSchedule(0.0, [n])
    elif config.schedule == "state-visits":
        schedule = StateVisitSchedule(S, config.n0, [n])
    else:
        schedule = GlieSchedule(config.epsilon_scale, [n])
    actor = EpsilonGreedyActor(A, schedule, [n], generator=generator)
    loss_module = MCControlLoss(q, gamma=gamma, first_visit=not config.every_visit, alpha=config.alpha)
    optimizer = torch.optim.SGD(q.parameters(), lr=1.0)
    buffer = EpisodeBuffer([n, E], max_len=time_limit, keys=EPISODE_KEYS_USED)
    return Agents(base, env, check, q, actor, loss_module, optimizer, buffer, gamma)


def train(config: Config, run: RunDir, agents: Agents, generator: torch.Generator) -> dict:
    """Play until every run has learned from ``config.episodes`` episodes, one MC update per batch of finished
    episodes; the learning curves (each run's greedy policy when it has learned from ``point`` episodes, and
    the mean return of the episodes it played in each window) go to metrics.csv as their points complete.
    The tables are checkpointed every minute and when the run is stopped early."""
    n, E, budget = config.runs, config.envs_per_run, config.episodes
    base, env, q, actor = agents.base, agents.env, agents.q, agents.actor
    A = base.n_actions
    live_states, clear_states, agreement = agents.check.decision_states, agents.check.clear_states, agents.check.agreement
    policy = TensorDictSequential(q, actor)

    window = max(1, budget // config.evaluations)
    points = torch.arange(window, budget + 1, window)
    curve_all = torch.full((n, len(points)), float("nan"), dtype=torch.float64)
    curve_clear = curve_all.clone()
    return_sum, return_count = torch.zeros(n, len(points), dtype=torch.float64), torch.zeros(n, len(points))
    next_point = torch.zeros(n, dtype=torch.long)
    finished = torch.zeros(n, dtype=torch.long)  # episodes each run has learned from
    episode_return = torch.zeros(n, E, dtype=torch.float64)

    def exploring_start(td, starting):
        """Put the episodes that start now into a uniformly random live state; return random first actions."""
        state = live_states[torch.randint(len(live_states), (n, E), generator=generator)]
        base.set_state(torch.where(starting, state, base.state))
        td["observation"] = base.state
        return torch.randint(A, (n, E), generator=generator)

    logged = 0  # points of the curves written to metrics.csv so far

    def log_points(upto: int):
        """Metrics: one row per point of the curves (means over runs), for the points before ``upto``."""
        nonlocal logged
        if upto <= logged:
            return
        returns = (return_sum / return_count.clamp_min(1)).float()
        for j in range(logged, upto):
            run.log(episodes=points[j].item(), policy_agreement=curve_all[:, j].mean().item(),
                    policy_agreement_clear=curve_clear[:, j].mean().item(), mean_return=returns[:, j].mean().item(),
                    mean_return_se=standard_error(returns[:, j]))
        logged = upto

    run.keep(lambda: save_tables(run, agents), every_s=CHECKPOINT_EVERY_S)  # and when the run is stopped early
    bar = run.progress(total=budget, desc="episodes per run", unit="ep")
    signal = ProgressSignal(bar)  # postfix: mean return of the episodes that just ended
    td = env.reset()
    starting = torch.ones(n, E, dtype=torch.bool)
    steps = updates = 0
    while (finished < budget).any():
        first_action = exploring_start(td, starting) if config.exploring_starts else None
        with torch.no_grad():
            policy(td)
        actor.count_visits(td["observation"])  # N(s) of the state-visits schedule
        if first_action is not None:  # MC-ES: the first action is forced, uniformly random
            td["action"] = torch.where(starting, first_action, td["action"])
            uniform = torch.full_like(td["action_log_prob"], -math.log(A))  # log μ(a|s) = log(1/A)
            td["action_log_prob"] = torch.where(starting, uniform, td["action_log_prob"])
        td, next_td = env.step_and_maybe_reset(td)
        steps += 1
        done = td["next", "done"].reshape(n, E)
        episode_return += td["next", "reward"].reshape(n, E)
        episodes = agents.buffer.add(td)
        if episodes is not None:
            # Each run learns from exactly `budget` episodes: later ones (and their returns) do not count.
            counted = done & (done.long().cumsum(-1) <= budget - finished.unsqueeze(-1))
            episodes["mask"] &= counted.unsqueeze(-1)
            agents.optimizer.zero_grad()
            loss = agents.loss(episodes)["loss_mc"]
            check_finite(steps, loss=loss)
            loss.backward()
            agents.optimizer.step()
            updates += 1
            bins = (finished // window).clamp_max(len(points) - 1).unsqueeze(-1).expand(n, E)
            return_sum.scatter_add_(1, bins, torch.where(counted, episode_return, 0.0))
            return_count.scatter_add_(1, bins, counted.float())
            finished += counted.sum(-1)
            actor.episode_done(counted.sum(-1))  # GLIE's k: the episodes this run has finished
            for _ in range(len(points)):  # record the runs that reached their next point(s) of the curve
                hit = (next_point < len(points)) & (finished >= points[next_point.clamp_max(len(points) - 1)])
                if not hit.any():
                    break
                rows, cols = hit.nonzero().squeeze(-1), next_point[hit]
                values = q.table.detach()[rows]
                curve_all[rows, cols], curve_clear[rows, cols] = agreement(values, live_states), agreement(values, clear_states)
                next_point += hit.long()
            # A point's row is final once every run has passed it (the last one takes the episodes after it).
            log_points(min(int(next_point.min()), len(points) - 1))
            run.record_progress(env_steps=steps * n * E, episodes=int(finished.sum()), updates=updates)
            bar.update(int(finished.min()) - bar.n)
            signal.show(lambda: {"return": episode_return[counted].mean()})
        episode_return = torch.where(done, 0.0, episode_return)
        starting = done
        td = next_td
    bar.close()
    log_points(len(points))
    return dict(points=points, window=window, curve_all=curve_all, curve_clear=curve_clear,
                returns=(return_sum / return_count.clamp_min(1)).float(), steps=steps, updates=updates,
                finished=finished)


def save_tables(run: RunDir, agents: Agents):
    run.save_checkpoint({"q": agents.q.state_dict(), "loss": agents.loss.state_dict(), "actor": agents.actor.state_dict()})


def report(config: Config, run: RunDir, agents: Agents, trained: dict) -> dict:
    """The learning curves, the learned greedy policies valued exactly on the task's model (run 0's drawn and
    printed, next to the optimum), the tables, and the summary numbers."""
    n, E, budget = config.runs, config.envs_per_run, config.episodes
    check = agents.check
    live_states, clear_states, optimal_value = check.decision_states, check.clear_states, check.optimal_value
    points, returns = trained["points"], trained["returns"]
    fig = plot_curves(points, {"all decision states": trained["curve_all"],
                               f"clear-cut states (Q* gap ≥ {config.near_tie:g})": trained["curve_clear"]},
                      "episodes per run", "greedy action optimal (fraction of states)",
                      f"Monte-Carlo control: {config.task}")
    run.save_figure(fig, "policy_agreement.png")
    fig = plot_curves(points, {"episodes played (ε-greedy)": returns}, "episodes per run",
                      f"mean return per episode (windows of {trained['window']})", f"Monte-Carlo control: {config.task}")
    fig.axes[0].axhline(optimal_value, color="black", linestyle="--", linewidth=1, label="optimal policy")
    fig.axes[0].legend(loc="lower right")
    run.save_figure(fig, "returns.png")

    values = agents.q.values
    greedy = values.argmax(-1)
    greedy_value = check.greedy_values(values)
    final_all, final_clear = check.agreement(values, live_states), check.agreement(values, clear_states)
    single = make_env(config.task, seed=config.seed)
    print(f"\nrun 0 after {budget} episodes: greedy policy and max_a Q (compare the book's Figure 5.2)")
    report_solution(run, single, values[0].max(-1).values, greedy[0],
                    title=f"Monte-Carlo control, run 0, {budget} episodes: {config.task}")
    run.save_figure(single.render(values=check.optimal.values, policy=check.optimal.policy,
                                  title=f"optimal (value iteration): {config.task}"), "optimal_policy.png")
    save_tables(run, agents)

    def mean_se(x):
        return x.mean().item(), standard_error(x)

    (agree, agree_se), (agree_clear, agree_clear_se) = mean_se(final_all), mean_se(final_clear)
    value_mean, value_se = mean_se(greedy_value.float())
    print(f"\ngreedy action optimal in {agree:.1%} ± {agree_se:.1%} of {len(live_states)} decision states, "
          f"{agree_clear:.1%} ± {agree_clear_se:.1%} of the {len(clear_states)} without near-ties "
          f"(mean ± s.e. over {n} runs)\nvalue of the greedy policy {value_mean:.4f} ± {value_se:.4f}, "
          f"optimal {optimal_value:.4f}   (outputs in {run.path})")
    return dict(
        env_steps=trained["steps"] * n * E, episodes=int(trained["finished"].sum()), runs=n, envs_per_run=E,
        episodes_per_run=budget,
        policy_agreement_clear=agree_clear, policy_agreement_clear_se=agree_clear_se,
        policy_agreement=agree, policy_agreement_se=agree_se,
        fraction_runs_optimal_clear=(final_clear == 1).float().mean().item(),
        near_tie=config.near_tie, clear_states=len(clear_states), decision_states=len(live_states),
        greedy_policy_value=value_mean, greedy_policy_value_se=value_se, optimal_value=optimal_value,
        final_mean_return=returns[:, -1].mean().item(), gamma=agents.gamma, first_visit=not config.every_visit,
        exploring_starts=config.exploring_starts, schedule="constant 0" if config.exploring_starts else config.schedule,
        updates=trained["updates"],
    )


def main(argv: list[str] | None = None) -> dict:
    """Run the recipe with command-line arguments argv (default: sys.argv[1:]); returns the summary."""
    config = parse_config(Config, argv)
    generator = seed_everything(config.seed)
    agents = build(config, generator)
    with RunDir.create("mc_control", config) as run:
        trained = train(config, run, agents, generator)
        return run.write_summary(**report(config, run, agents, trained))


if __name__ == "__main__":
    main()
