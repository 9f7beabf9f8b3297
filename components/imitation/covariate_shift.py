"""The covariate-shift experiment: behaviour cloning's gap grows with T², DAgger's with T, at equal label budgets.

Lecture note 004: behaviour cloning tends to fail by drift, each small mistake taking the learner further from
the states it was trained on; Ross & Bagnell (2010, Theorem 2.1): a learner with per-step error ε on the
expert's state distribution can lose ``J(π*) − J(π̂) ≤ T² ε`` (and, on examples like this one, does lose
order ``ε T²``), because after a mistake at step ``t`` it is in states it was never trained on for the
remaining ``T − t`` steps; DAgger (Ross, Gordon & Bagnell, 2011, §3) trains on the learner's own
states and loses order ``u ε T``, ``u`` what one mistake costs (here about one step off the road).

:func:`covariate_shift_experiment` measures both on the drift corridor
(:mod:`components.envs.drift_corridor`): for each horizon ``T``, the expert is the optimal policy (value
iteration), the learners are softmax tables over the offset (what a driver sees) with the per-step error ε
of :class:`~components.imitation.learners.UniformActionMixture`, one per independent run; behaviour cloning
gets ``rounds × episodes_per_round × T`` labels from the expert's own episodes, DAgger the same number from
``rounds`` rounds (``β = "first"``). Every value is exact (one linear solve per policy), so the only
randomness is which states the learners visit, fixed by ``seed``; :func:`loglog_slope` fits the growth exponent.

The fitted exponents come out a little under 2 and about 1 (``covariate_shift_experiment()``: 1.74 for
behaviour cloning, 0.91 for DAgger): at small ``T`` the mistake's own step, a linear term, is a large part of
behaviour cloning's gap, and once ``ε T`` nears 1 its gap bends towards ``T`` (it cannot lose more than all of it).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence

import torch

from components.checks import check_choice, check_count, check_seed, check_unit_interval
from components.envs.drift_corridor import drift_corridor_model, drift_corridor_offsets
from components.functional.sampling import spawn_seeds
from components.imitation.comparison import METHODS, compare_imitation

__all__ = ["CovariateShiftResult", "covariate_shift_experiment", "loglog_slope"]


@dataclasses.dataclass(frozen=True)
class CovariateShiftResult:
    """What :func:`covariate_shift_experiment` returns, one entry per horizon.

    Attributes:
        horizons: the horizons ``T``.
        labels: expert labels per run, the same for both methods (``rounds × episodes_per_round × T``).
        expert_value: ``J(π*)`` (``T``: the expert never leaves the road).
        bc_value / dagger_value: the learners' exact ``J``, ``[n_runs]`` per horizon (None: the method was not run).
        bc_gap / dagger_gap: ``J(π*) − J``, averaged over runs (None: not run).
        dagger_gap_by_round: DAgger's mean gap after each round, per horizon (None: not run).
    """

    horizons: list[int]
    labels: list[int]
    expert_value: list[float]
    bc_value: list[torch.Tensor] | None
    dagger_value: list[torch.Tensor] | None
    bc_gap: list[float] | None
    dagger_gap: list[float] | None
    dagger_gap_by_round: list[list[float]] | None

    def table(self) -> list[dict]:
        """One row per horizon: ``horizon``, ``labels``, ``expert``, and ``bc_gap``, ``dagger_gap`` for the methods run."""
        rows = []
        for i, (T, n, j) in enumerate(zip(self.horizons, self.labels, self.expert_value)):
            row = dict(horizon=T, labels=n, expert=j)
            if self.bc_gap is not None:
                row["bc_gap"] = self.bc_gap[i]
            if self.dagger_gap is not None:
                row["dagger_gap"] = self.dagger_gap[i]
            rows.append(row)
        return rows


def covariate_shift_experiment(horizons: Sequence[int] = (5, 10, 20, 40), *, error: float = 0.03, depth: int = 3,
                               rounds: int = 4, episodes_per_round: int = 10, n_runs: int = 10, fit_steps: int = 300,
                               lr: float = 0.1, beta="first", decay: float = 0.5, seed: int = 0,
                               methods: Sequence[str] = METHODS, device="cpu") -> CovariateShiftResult:
    """Behaviour cloning and DAgger on the drift corridor at each horizon, equal label budgets, exact values.

    Each horizon is one :func:`~components.imitation.comparison.compare_imitation` on
    :func:`~components.envs.drift_corridor.drift_corridor_model` ``(T, depth)``, the learners seeing the offset
    (:func:`~components.envs.drift_corridor.drift_corridor_offsets`), behaviour cloning fitted once at the
    whole budget.

    Args:
        horizons: the horizons ``T`` (integers >= 1).
        error: the learners' per-step error ε in [0, 1] (a uniformly random action with probability ε).
        depth: the corridor's ditch offset (>= 2).
        rounds: DAgger's rounds ``N``; behaviour cloning gets the same labels in one go.
        episodes_per_round: episodes (of ``T`` steps) per DAgger round and run.
        n_runs: independent runs (a batch: one env copy and one table per run).
        fit_steps, lr: each fit's Adam steps and step size.
        beta, decay: DAgger's β schedule (:func:`~components.imitation.dagger.beta_schedule`; default ``"first"``).
        seed: the env's seed and DAgger's sampling stream (a named stream per horizon).
        methods: which of ``"bc"``, ``"dagger"`` to run (the other's fields are None).
        device: where the learners' tables learn (:func:`~components.imitation.comparison.compare_imitation`).

    Returns:
        a :class:`CovariateShiftResult`.

    Raises:
        ValueError: naming the parameter, for a horizon, count, ε, β, method or seed out of range.
    """
    horizons = [check_count(T, "horizons") for T in horizons]
    if not horizons:
        raise ValueError("horizons must hold at least one horizon T >= 1")
    error = check_unit_interval(error, "error")
    rounds = check_count(rounds, "rounds")
    episodes_per_round = check_count(episodes_per_round, "episodes_per_round")
    n_runs = check_count(n_runs, "n_runs")
    seed = check_seed(seed)
    methods = [check_choice(m, "methods", METHODS) for m in methods]
    env_seeds = spawn_seeds(seed, len(horizons), stream="covariate_shift")
    out = {key: [] for key in ("labels", "expert_value", "bc_value", "dagger_value", "bc_gap", "dagger_gap",
                               "dagger_gap_by_round")}
    for T, env_seed in zip(horizons, env_seeds):
        steps = episodes_per_round * T
        comparison = compare_imitation(drift_corridor_model(T, depth), n_runs=n_runs, error=error, rounds=rounds,
                                       steps_per_round=steps, fit_steps=fit_steps, lr=lr, beta=beta, decay=decay,
                                       seed=env_seed, observation_map=drift_corridor_offsets(T, depth),
                                       n_observations=depth + 1, methods=methods, bc_budgets=[rounds * steps],
                                       name="drift-corridor", device=device)
        expert_value = comparison.expert_value
        out["labels"].append(comparison.labels[-1])
        out["expert_value"].append(expert_value)
        if comparison.bc_value is not None:
            out["bc_value"].append(comparison.bc_value[-1])
            out["bc_gap"].append(float((expert_value - comparison.bc_value[-1]).mean()))
        if comparison.dagger_value is not None:
            out["dagger_value"].append(comparison.dagger_value[-1])
            out["dagger_gap"].append(float((expert_value - comparison.dagger_value[-1]).mean()))
            out["dagger_gap_by_round"].append([float((expert_value - v).mean()) for v in comparison.dagger_value])
    if "bc" not in methods:
        out.update(bc_value=None, bc_gap=None)
    if "dagger" not in methods:
        out.update(dagger_value=None, dagger_gap=None, dagger_gap_by_round=None)
    return CovariateShiftResult(horizons=horizons, **out)


def loglog_slope(horizons: Sequence[float], gaps: Sequence[float]) -> float:
    """The least-squares slope of ``log gap`` against ``log T``: the exponent ``k`` of ``gap ∝ T^k`` (2: quadratic).

    Raises:
        ValueError: fewer than two horizons, lengths that differ, or a horizon or gap that is not > 0.
    """
    if len(horizons) != len(gaps) or len(horizons) < 2:
        raise ValueError(f"horizons and gaps must have the same length >= 2, got {len(horizons)} and {len(gaps)}")
    if not all(h > 0 for h in horizons) or not all(g > 0 for g in gaps):
        raise ValueError("horizons and gaps must be > 0 to take their logarithms")
    x = [math.log(h) for h in horizons]
    y = [math.log(g) for g in gaps]
    mx, my = sum(x) / len(x), sum(y) / len(y)
    return sum((a - mx) * (b - my) for a, b in zip(x, y)) / sum((a - mx) ** 2 for a in x)
