"""Q-learning: off-policy TD control, bootstrapping from the greedy action (lecture 000, Sutton & Barto §6.5).

    Q(S, A) ← Q(S, A) + α [R + γ max_a Q(S', a) − Q(S, A)]

By default it runs the notes' cliff-walking comparison (Example 6.6) on a small budget (30 episodes);
`--preset book` runs it at full size (20 runs x 500 episodes): Q-learning learns the optimal path along
the cliff edge but, exploring with ε = 0.1, falls off now and then, so its online return is worse than
SARSA's safer path; Expected SARSA does better than both. `--no-compare` trains Q-learning alone::

    python -m recipes q_learning                        # the comparison, 10 runs x 30 episodes
    python -m recipes q_learning --preset book          # the comparison at full size
    python -m recipes q_learning --no-compare --episodes 500
"""


from __future__ import annotations

import dataclasses
from typing import ClassVar

from components.io import Preset, TDControlConfig, parse_config
from components.io.td_control import run_td_control


@dataclasses.dataclass
class Config(TDControlConfig):
    """Q-learning, and by default its comparison with SARSA and Expected SARSA on cliff walking."""

    PRESETS: ClassVar[dict[str, Preset]] = {
        "book": Preset(("--task", "cliff-walking", "--episodes", "500", "--runs", "20"),
                       "S&B Example 6.6: SARSA, Q-learning and Expected SARSA on cliff walking, 20 runs x 500 episodes"),
    }

    task: str = "cliff-walking"
    bootstrap: str = "q_learning"
    episodes: int = 30
    runs: int = 10
    compare: bool = True
    """Also train SARSA and Expected SARSA with the same settings and plot the three together."""


def main(argv: list[str] | None = None) -> dict:
    """Run the recipe with command-line arguments ``argv`` (default: ``sys.argv[1:]``); returns the summary."""
    config = parse_config(Config, argv)
    return run_td_control(config, "q_learning", compare_bootstraps=config.compare)


if __name__ == "__main__":
    main()
