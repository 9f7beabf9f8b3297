"""Monte-Carlo prediction: learn V^π from complete episodes, first- or every-visit, 1/N or constant α (notes 001, 002, 004).

For every episode of every run, once it has ended (Sutton & Barto §5.1; "direct evaluation" in note 001)::

    G ← return following each visit of s (the first visit only, with --first-visit)
    N(s) ← N(s) + 1,   V(s) ← V(s) + (1/N(s)) (G − V(s))     the incremental mean (the default)
    V(s) ← V(s) + α (G − V(s))                               constant-α MC, with --alpha α (§6.1)

The policy evaluated is the task's only action on the random walks and the uniformly random policy on
other tasks. `--runs` independent agents learn in one batch; the RMS error against the exact values
(policy evaluation on the task's model) is averaged over states and shown as mean ± standard error over
runs, and the final estimates are drawn against the true values (the book's Example 6.2, left)::

    python -m recipes mc_prediction                                  # random-walk-5, 100 episodes, 100 runs
    python -m recipes mc_prediction --no-first-visit --alpha 0.02
    python -m recipes mc_prediction --task gridworld-4x3 --episodes 500
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import torch

from components.data.episodes import collect_episodes
from components.envs import TASKS
from components.modules import VTable
from components.objectives.prediction import MCPredictionLoss
from components.planning import random_policy_task
from components.io import FiniteTaskConfig, RunDir, check_counts, parse_config, plot_curves
from components.checks import check_finite
from components.loops import seed_everything
from components.functional import rms_error, standard_error


@dataclasses.dataclass
class Config(FiniteTaskConfig):
    """Monte-Carlo prediction of the values of a fixed policy on a built-in finite MDP."""

    task: str = "random-walk-5"
    """Finite-MDP task whose episodes terminate: random-walk-5 (default), random-walk-19, gridworld-4x3, blackjack, ..."""

    episodes: int = 100
    """Budget: episodes per run."""

    runs: int = 100
    """Independent agents, stepped as one batch; curves show their mean ± standard error."""

    first_visit: bool = True
    """First-visit MC (only the first visit of a state in an episode counts); --no-first-visit: every-visit MC."""

    alpha: float | None = None
    """Constant step size α. Default: the sample average, step 1/N(s)."""

    init: float = 0.0
    """Initial value estimate of every state."""

    max_steps: int = 10_000
    """An episode still running after this many steps is cut; its steps have no return and are not used."""

    def __post_init__(self):
        from components.checks import check_finite_number, check_interval
        from components.io.config import check_tables_fit

        super().__post_init__()
        check_counts(("--episodes", self.episodes), ("--runs", self.runs), ("--max-steps", self.max_steps))
        if self.alpha is not None:
            check_interval(self.alpha, "--alpha", 0, 1, open_low=True)
        check_finite_number(self.init, "--init")
        check_tables_fit("--runs", self.runs, self.task, "S")
        if TASKS[self.task].max_steps is not None:
            raise ValueError(f"--task {self.task} ends its episodes by a time limit, not in a terminal state: "
                             "Monte-Carlo prediction needs episodes that terminate")


def plot_values(snapshots: dict, true_values, live, names, title: str):
    """Estimated values of run 0 after some episodes, against the true values (Example 6.2, left)."""
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    states = live.nonzero().squeeze(-1)
    x = torch.arange(len(states))
    for episodes, values in snapshots.items():
        ax.plot(x, values[states], marker="o", markersize=3, label=f"after {episodes} episodes")
    ax.plot(x, true_values[states], color="black", linewidth=2, label="true values")
    if len(states) <= 26:
        ax.set_xticks(x, [names[s] for s in states.tolist()] if names else states.tolist())
    ax.set_xlabel("state")
    ax.set_ylabel("estimated value (run 0)")
    ax.set_title(title)
    ax.legend(fontsize="small")
    ax.grid(alpha=0.3)
    return fig


class Prediction(NamedTuple):
    """The task with its random policy's exact values, and the agents: one V-table per run, the MC loss, SGD."""

    env: object
    gamma: float
    policy: object
    true_values: torch.Tensor
    values: VTable
    loss: MCPredictionLoss
    optimizer: torch.optim.Optimizer


def build(config: Config) -> Prediction:
    """The random walk, its random policy and true values; one table per run, the MC loss and plain SGD
    (lr 1 with the 1/N weights, else α)."""
    env, gamma, policy, true_values = random_policy_task(config.task, config.runs, seed=config.seed, gamma=config.gamma)
    V = VTable(env.n_states, batch_shape=[config.runs], init=config.init, dtype=torch.float64)
    loss = MCPredictionLoss(V, gamma=gamma, first_visit=config.first_visit, sample_average=config.alpha is None)
    optimizer = torch.optim.SGD(V.parameters(), lr=1.0 if config.alpha is None else config.alpha)
    return Prediction(env, gamma, policy, true_values, V, loss, optimizer)


def train(config: Config, run: RunDir, agent: Prediction):
    """One episode per run at a time, each followed by one MC update; the RMS error after every episode
    (one metrics row each). Returns the errors ``[runs, episodes]``, run 0's values after some episodes and
    the env steps taken."""
    V, live = agent.values, ~agent.env.model.terminal
    shown_after = {k for k in (1, 10, 100, 1000, 10000) if k < config.episodes} | {config.episodes}
    snapshots = {0: V.values[0].clone()}
    errors = torch.zeros(config.runs, config.episodes, dtype=torch.float64)
    env_steps = 0
    bar = run.progress(total=config.episodes, desc="episodes")
    for episode in range(1, config.episodes + 1):
        batch = collect_episodes(agent.env, agent.policy, config.max_steps)  # the k-th episode of every run
        agent.optimizer.zero_grad()
        out = agent.loss(batch)
        out["loss_mc"].backward()
        agent.optimizer.step()  # V(S_t) ← V(S_t) + w (G_t − V(S_t)) at every used step
        check_finite(episode, loss=out["loss_mc"], values=V.table)
        env_steps += int(batch["collector", "mask"].sum())
        run.record_progress(env_steps=env_steps, episodes=episode * config.runs)
        errors[:, episode - 1] = rms_error(V.values, agent.true_values, live)
        mean, se = errors[:, episode - 1].mean().item(), standard_error(errors[:, episode - 1])
        run.log(episode=episode, rms_error=mean, rms_error_se=se, returns_used=int(out["num_returns"]))
        if episode in shown_after:
            snapshots[episode] = V.values[0].clone()
        bar.set_postfix(rms=f"{mean:.4f}")
        bar.update()
    bar.close()
    return errors, snapshots, env_steps


def report(config: Config, run: RunDir, agent: Prediction, errors, snapshots, env_steps: int) -> dict:
    """The RMS-error curve, run 0's values against the true ones, and the summary numbers."""
    model, V, live = agent.env.model, agent.values, ~agent.env.model.terminal
    kind = f"{'first' if config.first_visit else 'every'}-visit MC, " + (
        "step 1/N" if config.alpha is None else f"α = {config.alpha:g}")
    fig = plot_curves(torch.arange(1, config.episodes + 1), {kind: errors}, "episodes",
                      "RMS error (averaged over states)", f"Monte-Carlo prediction: {config.task}")
    run.save_figure(fig, "rms_error.png")
    run.save_figure(plot_values(snapshots, agent.true_values, live, model.state_names,
                                f"{kind}: {config.task}"), "values.png")
    final = errors[:, -1]
    run.save_json("values.json", {"state_names": model.state_names, "true_values": agent.true_values,
                                  "estimates_mean_over_runs": V.values.mean(0), "estimates_run0": V.values[0]})
    print(f"{kind} on {config.task}: RMS error after {config.episodes} episodes "
          f"{final.mean().item():.4f} ± {standard_error(final):.4f} (mean ± standard error over {config.runs} runs)")
    return dict(env_steps=env_steps, episodes=config.episodes * config.runs, runs=config.runs, gamma=agent.gamma,
                method=kind, final_rms_error=final.mean().item(), final_rms_error_se=standard_error(final))


def main(argv: list[str] | None = None) -> dict:
    """Run the recipe with command-line arguments argv (default: sys.argv[1:]); returns the summary."""
    config = parse_config(Config, argv)
    seed_everything(config.seed)
    agent = build(config)
    with RunDir.create("mc_prediction", config) as run:
        errors, snapshots, env_steps = train(config, run, agent)
        return run.write_summary(**report(config, run, agent, errors, snapshots, env_steps))


if __name__ == "__main__":
    main()
