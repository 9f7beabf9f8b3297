"""SARSA(λ) and Watkins's Q(λ): TD control with backward-view eligibility traces (lecture 000, Sutton & Barto §12.7, §12.10).

Every step credits all recently visited pairs at once, in proportion to their trace::

    δ ← R + γ Q(S', A') − Q(S, A)                  (Watkins: R + γ max_a Q(S', a) − Q(S, A))
    e ← γλ e + ∇Q(S, A)                            (for a table: e(S, A) += 1; --trace replacing: = 1)
    Q ← Q + α δ e                                  (all pairs)
    Watkins's Q(λ) only: e ← 0 when A' is not greedy (the trace of the greedy policy is broken)

Traces are an updater, not a loss (components.objectives.EligibilityTraceUpdater): the TD error
comes from the same ActionValueLoss as SARSA's::

    python -m recipes sarsa_lambda --task windy-gridworld --lmbda 0.9 --alpha 0.1
    python -m recipes sarsa_lambda --target q_learning          # Watkins's Q(λ)
"""

from __future__ import annotations

import dataclasses

from tensordict.nn import TensorDictSequential

from components.objectives.traces import EligibilityTraceUpdater, control_trace_step
from components.io import RunDir, parse_config
from components.loops import seed_everything
from components.loops.online import OnlineProgress, run_online_control
from components.io.video import record_episode
from recipes.sarsa import Config as SarsaConfig
from recipes.sarsa import report_control, train


@dataclasses.dataclass
class Config(SarsaConfig):
    """SARSA(λ) (--target sarsa) or Watkins's Q(λ) (--target q_learning) with eligibility traces."""

    lmbda: float = 0.9
    """Trace decay λ in [0, 1] (0: one-step SARSA; 1: every visited pair shares the whole error)."""

    trace: str = "accumulating"
    """Eligibility trace: accumulating (e += ∇Q) or replacing (e = 1 for the visited pair)."""

    alpha: float = 0.1
    episodes: int = 100

    def __post_init__(self):
        super().__post_init__()
        if self.target not in ("sarsa", "q_learning"):
            raise ValueError(f"--target must be sarsa (SARSA(λ)) or q_learning (Watkins's Q(λ)), got {self.target!r}")
        if not 0.0 <= self.lmbda <= 1.0:
            raise ValueError(f"--lmbda must lie in [0, 1], got {self.lmbda}")
        if self.trace not in ("accumulating", "replacing"):
            raise ValueError(f"--trace must be accumulating or replacing, got {self.trace!r}")
        if self.n_steps != 1:
            raise ValueError("--n-steps must be 1: traces replace n-step returns here")
        if self.engine != "composed":
            raise ValueError("--engine must be composed: the fused engine has no eligibility traces")


def main(argv: list[str] | None = None) -> dict:
    """Run the recipe with command-line arguments ``argv`` (default: ``sys.argv[1:]``); returns the summary."""
    config = parse_config(Config, argv)
    seed_everything(config.seed)
    # The env, Q-table, ε-greedy actor and TD loss are SARSA's; the traces replace its optimizer. The traces
    # are dense [runs, S, A] tensors, so a sparse gradient would only be densified again every step.
    env, q_table, actor, loss, _ = train(config, sparse_grad=False)
    gamma = loss.gamma
    traces = EligibilityTraceUpdater(q_table, gamma=gamma, lmbda=config.lmbda, trace=config.trace, alpha=config.alpha)
    watkins = config.target == "q_learning"

    def apply_traces(batch, output):
        """e ← γλ e + ∇Q(S, A); Q ← Q + α δ e; reset at episode ends; Watkins: cut after exploration."""
        control_trace_step(traces, q_table, batch, output, watkins=watkins)

    name = "Watkins's Q(λ)" if watkins else "SARSA(λ)"
    with RunDir.create("sarsa_lambda", config) as run_dir:
        bar = run_dir.progress(total=config.episodes, desc=f"{name} episodes", unit="ep")
        # Curve rows, progress and Q-table checkpoints as the runs go: a stopped run keeps them.
        tracker = OnlineProgress(run_dir, env_steps_per_step=config.runs * config.action_repeat).watch(q=q_table)
        stats = run_online_control(env, q_table, actor, loss, None, episodes=config.episodes, progress=bar,
                                   max_steps=config.max_steps, after_update=apply_traces, choose_next_first=True,
                                   on_episode_end=tracker)
        tracker.save()
        summary = report_control(run_dir, config, stats, q_table, f"{name}, λ={config.lmbda}, {config.trace}",
                                 env=env, actor=actor, curve=tracker.curve)
        if config.video:
            print(f"video: {record_episode(env, TensorDictSequential(q_table, actor), run_dir.path / 'greedy_policy.gif')}")
        summary.update(target=config.target, lmbda=config.lmbda, trace=config.trace)
        return run_dir.write_summary(**summary)


if __name__ == "__main__":
    main()
