"""n-step SARSA: update towards the n-step return, bootstrapping n steps ahead (lecture 000, Sutton & Barto §7.2).

    q_t^(n) = R_{t+1} + γ R_{t+2} + … + γ^{n−1} R_{t+n} + γ^n Q(S_{t+n}, A_{t+n})
    Q(S_t, A_t) ← Q(S_t, A_t) + α [q_t^(n) − Q(S_t, A_t)]

Each pair is updated n steps after it was visited (at episode ends the last pairs are updated with
returns cut at the end); n = 1 is SARSA and n = ∞ Monte-Carlo control::

    python -m recipes nstep_sarsa --task windy-gridworld --n-steps 4
"""


from __future__ import annotations

import dataclasses

from components.io import TDControlConfig, parse_config
from components.io.td_control import run_td_control


@dataclasses.dataclass
class Config(TDControlConfig):
    """n-step SARSA (or n-step Expected SARSA / Q-learning with --bootstrap)."""

    n_steps: int = 4
    alpha: float = 0.2
    episodes: int = 30
    """Budget: episodes per run (fewer than SARSA's default: each step also updates the pair n steps back)."""


def main(argv: list[str] | None = None) -> dict:
    """Run the recipe with command-line arguments ``argv`` (default: ``sys.argv[1:]``); returns the summary.

    The steps (build -> train -> report) are the TD-control family's, :mod:`components.io.td_control`."""
    return run_td_control(parse_config(Config, argv), "nstep_sarsa")


if __name__ == "__main__":
    main()
