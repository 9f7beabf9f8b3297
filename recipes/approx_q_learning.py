"""Approximate Q-learning: one-step Q-learning on features, w ← w + α δ f (notes 001 and 003; S&B §10.1 with a max target).

The lectures' approximate Q-learning (note 001 "Approximate Q-Learning", note 003 "Feature-based
representations")::

    Q(s, a) = Σ_i w_i f_i(s, a)
    δ ← R + γ max_a' Q(S', a') − Q(S, A)
    w_i ← w_i + α δ f_i(S, A)

with the features f of tile coding (default) or radial basis functions over the observation. It is
linear_sarsa_lambda with the Q-learning target and λ = 0: the same loss, head and loop::

    python -m recipes approx_q_learning                                      # cartpole-balance (its task settings)
    python -m recipes approx_q_learning --task mountain-car
    python -m recipes approx_q_learning --task mountain-car --features rbf --alpha 0.2
"""

from __future__ import annotations

import dataclasses

from recipes.linear_sarsa_lambda import Config as LinearConfig
from recipes.linear_sarsa_lambda import main as linear_main


@dataclasses.dataclass
class Config(LinearConfig):
    """Approximate (linear, semi-gradient) one-step Q-learning on tile-coded or RBF features."""

    target: str = "q_learning"
    lmbda: tuple[float, ...] = (0.0,)
    trace: str = "accumulating"  # with λ = 0 the trace is the gradient f(S, A): the plain update w ← w + α δ f


def main(argv: list[str] | None = None) -> dict:
    """Run the recipe with command-line arguments ``argv`` (default: ``sys.argv[1:]``); returns the summary."""
    return linear_main(argv, config_class=Config, recipe="approx_q_learning")


if __name__ == "__main__":
    main()
