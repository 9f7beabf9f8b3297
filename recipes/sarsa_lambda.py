"""SARSA(λ) and Watkins's Q(λ): TD control with backward-view eligibility traces (lecture 000, Sutton & Barto §12.7, §12.10).

Every step credits all recently visited pairs at once, in proportion to their trace::

    δ ← R + γ Q(S', A') − Q(S, A)                  (Watkins: R + γ max_a Q(S', a) − Q(S, A))
    e ← γλ e + ∇Q(S, A)                            (for a table: e(S, A) += 1; --trace replacing: = 1)
    Q ← Q + α δ e                                  (all pairs)
    Watkins's Q(λ) only: e ← 0 when A' is not greedy (the trace of the greedy policy is broken)

Traces are an updater, not a loss (components.objectives.EligibilityTraceUpdater): the TD error
comes from the same ActionValueLoss as SARSA's::

    python -m recipes sarsa_lambda --task windy-gridworld --lmbda 0.9 --alpha 0.1
    python -m recipes sarsa_lambda --bootstrap q_learning          # Watkins's Q(λ)
"""

from __future__ import annotations

import dataclasses

from components.io import RunDir, TDControlConfig, parse_config
from components.io.reporting import report_control
from components.loops import seed_everything
from components.loops.online import OnlineProgress, run_online_control
from components.loops.tabular_control import build_tabular_control
from components.objectives.traces import EligibilityTraceUpdater, control_trace_step


@dataclasses.dataclass
class Config(TDControlConfig):
    """SARSA(λ) (--bootstrap sarsa) or Watkins's Q(λ) (--bootstrap q_learning) with eligibility traces."""

    lmbda: float = 0.9
    """Trace decay λ in [0, 1] (0: one-step SARSA; 1: every visited pair shares the whole error)."""

    trace: str = "accumulating"
    """Eligibility trace: accumulating (e += ∇Q) or replacing (e = 1 for the visited pair)."""

    alpha: float = 0.1
    episodes: int = 100

    def __post_init__(self):
        super().__post_init__()
        if self.bootstrap not in ("sarsa", "q_learning"):
            raise ValueError(f"--bootstrap must be sarsa (SARSA(λ)) or q_learning (Watkins's Q(λ)), got {self.bootstrap!r}")
        if not 0.0 <= self.lmbda <= 1.0:
            raise ValueError(f"--lmbda must lie in [0, 1], got {self.lmbda}")
        if self.trace not in ("accumulating", "replacing"):
            raise ValueError(f"--trace must be accumulating or replacing, got {self.trace!r}")
        if self.n_steps != 1:
            raise ValueError("--n-steps must be 1: traces replace n-step returns here")
        if self.engine != "composed":
            raise ValueError("--engine must be composed: the fused engine has no eligibility traces")


def build(config: Config):
    """SARSA's env, Q-table, ε-greedy actor and TD loss; the traces replace its optimizer. The traces are
    dense [runs, S, A] tensors, so a sparse gradient would only be densified again every step."""
    agent = build_tabular_control(config.task, config.runs, seed=config.seed, bootstrap=config.bootstrap,
                                  alpha=config.alpha, epsilon=config.epsilon, init=config.init, gamma=config.gamma,
                                  state_bins=config.state_bins, action_bins=config.action_bins,
                                  action_repeat=config.action_repeat, sparse_grad=False)
    traces = EligibilityTraceUpdater(agent.q_table, gamma=agent.loss.gamma, lmbda=config.lmbda, trace=config.trace,
                                     alpha=config.alpha)
    return agent, traces


def train(config: Config, agent, traces, run_dir: RunDir):
    """``config.episodes`` episodes per run, the traces updating Q after every step; curve rows, progress and
    Q-table checkpoints go to the run folder as the runs go. Returns ``(stats, tracker)``."""
    watkins = config.bootstrap == "q_learning"

    def apply_traces(batch, output):
        """e ← γλ e + ∇Q(S, A); Q ← Q + α δ e; reset at episode ends; Watkins: cut after exploration."""
        control_trace_step(traces, agent.q_table, batch, output, watkins=watkins)

    bar = run_dir.progress(total=config.episodes, desc=f"{algorithm(config)} episodes", unit="ep")
    tracker = OnlineProgress(run_dir, env_steps_per_step=config.runs * config.action_repeat).watch(q=agent.q_table)
    stats = run_online_control(agent.env, agent.q_table, agent.actor, agent.loss, None, episodes=config.episodes,
                               progress=bar, max_steps=config.max_steps, after_update=apply_traces,
                               choose_next_first=True, on_episode_end=tracker)
    tracker.save()
    return stats, tracker


def report(config: Config, run_dir: RunDir, agent, stats, tracker) -> dict:
    """Curves, run 0's greedy policy and the summary numbers (see report_control)."""
    summary = report_control(run_dir, stats, agent.q_table, f"{algorithm(config)}, λ={config.lmbda}, {config.trace}",
                             task=config.task, alpha=config.alpha, epsilon=config.epsilon, seed=config.seed,
                             init=config.init, action_repeat=config.action_repeat, env=agent.env, actor=agent.actor,
                             curve=tracker.curve, video=config.video)
    return dict(summary, bootstrap=config.bootstrap, lmbda=config.lmbda, trace=config.trace)


def algorithm(config: Config) -> str:
    return "Watkins's Q(λ)" if config.bootstrap == "q_learning" else "SARSA(λ)"


def main(argv: list[str] | None = None) -> dict:
    """Run the recipe with command-line arguments ``argv`` (default: ``sys.argv[1:]``); returns the summary."""
    config = parse_config(Config, argv)
    seed_everything(config.seed)
    with RunDir.create("sarsa_lambda", config) as run_dir:
        agent, traces = build(config)
        stats, tracker = train(config, agent, traces, run_dir)
        return run_dir.write_summary(**report(config, run_dir, agent, stats, tracker))


if __name__ == "__main__":
    main()
