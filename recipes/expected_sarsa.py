"""Expected SARSA: bootstrap from the expected value of the next state under the ε-greedy policy (lecture 002, S&B §6.6).

    Q(S, A) ← Q(S, A) + α [R + γ Σ_a π(a|S') Q(S', a) − Q(S, A)]

Averaging over the next action removes SARSA's sampling noise in A', so larger step sizes work;
with a greedy π it is Q-learning::

    python -m recipes expected_sarsa --task cliff-walking --episodes 500 --runs 10
"""


from __future__ import annotations

import dataclasses
from typing import ClassVar

from components.io import Preset, TDControlConfig, parse_config
from components.io.td_control import run_td_control


@dataclasses.dataclass
class Config(TDControlConfig):
    """Expected SARSA with an ε-greedy target policy (the behaviour policy itself)."""

    PRESETS: ClassVar[dict[str, Preset]] = {
        "book": Preset(("--task", "cliff-walking", "--episodes", "500", "--runs", "20"),
                       "S&B Example 6.6: Expected SARSA on cliff walking, 20 runs x 500 episodes"),
    }

    task: str = "cliff-walking"
    bootstrap: str = "expected_sarsa"
    episodes: int = 100
    runs: int = 10


def main(argv: list[str] | None = None) -> dict:
    """Run the recipe with command-line arguments ``argv`` (default: ``sys.argv[1:]``); returns the summary.

    The steps (build -> train -> report) are the TD-control family's, :mod:`components.io.td_control`."""
    return run_td_control(parse_config(Config, argv), "expected_sarsa")


if __name__ == "__main__":
    main()
