"""SARSA: on-policy TD control with an ε-greedy policy (lecture 000, Sutton & Barto §6.4).

After every step the visited pair moves towards the SARSA target, the reward plus the value of the
action actually chosen next::

    Q(S, A) ← Q(S, A) + α [R + γ Q(S', A') − Q(S, A)]

`--bootstrap expected_sarsa` or `q_learning` swaps the bootstrap value for Σ π(a|S') Q(S', a) or
max_a Q(S', a); `--n-steps n` uses the n-step return. `--runs N` trains N independent agents in one
batched run; the plots show their mean and standard error::

    python -m recipes sarsa --task windy-gridworld --episodes 170 --runs 10

`--engine fused` runs the same one-step algorithm on a finite MDP through the compiled engine
(:class:`~components.loops.fused_control.FusedTabularControl`): it compiles first, then runs many times faster
than a plain-Python loop (docs/benchmarks.rst), for experiments with thousands of runs::

    python -m recipes q_learning --engine fused --runs 10000 --episodes 500 --no-compare
"""

from __future__ import annotations

import dataclasses
from typing import ClassVar

from components.io import Preset, TDControlConfig, parse_config
from components.io.td_control import run_td_control


@dataclasses.dataclass
class Config(TDControlConfig):
    """Tabular TD control (SARSA, Expected SARSA, Q-learning; one-step or n-step) with ε-greedy exploration."""

    PRESETS: ClassVar[dict[str, Preset]] = {
        "book": Preset(("--task", "windy-gridworld", "--episodes", "170", "--runs", "10"),
                       "S&B Example 6.5 / Figure 6.3: SARSA on the windy gridworld, 10 runs x 170 episodes"),
    }

    episodes: int = 50
    """Budget: episodes per run (--preset book: 170, the book's Figure 6.3)."""


def main(argv: list[str] | None = None) -> dict:
    """Run the recipe with command-line arguments ``argv`` (default: ``sys.argv[1:]``); returns the summary.

    The steps (build -> train -> report) are the TD-control family's, :mod:`components.io.td_control`."""
    return run_td_control(parse_config(Config, argv), "sarsa")


if __name__ == "__main__":
    main()
