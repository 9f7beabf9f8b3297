"""Behaviour cloning and DAgger on one finite MDP at equal label budgets, every learner's value exact.

The comparison of lecture note 004 on a known model: the expert is the optimal policy (value iteration,
Sutton & Barto §4.4), the learners softmax tables with a per-step error ε
(:func:`~components.imitation.learners.softmax_table_learner`), one per independent run. DAgger (Ross,
Gordon & Bagnell, 2011, Algorithm 3.1) runs ``rounds`` rounds of ``steps_per_round`` visited states each, so
after round ``i`` it has used ``i × steps_per_round`` expert labels per run; behaviour cloning gets the same
budgets from the expert's own trajectories, each budget fitted from scratch on the first labels of one
collection. Every value is ``J = Σ_s d_0(s) v_π(s)`` from one linear solve
(:func:`~components.imitation.learners.exact_policy_value`): the curves carry no sampling noise, the only
randomness is which states are visited (the env's generator and DAgger's sampling, both from ``seed``).

:func:`compare_imitation` returns an :class:`ImitationComparison`; the expert's and a uniformly random
policy's exact values come with it, as the two reference lines of a learning curve.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence

import torch

from components.checks import check_choice, check_count, check_seed, check_unit_interval
from components.envs.finite_mdp import FiniteMDP
from components.envs.model import FiniteModel
from components.imitation.behaviour_cloning import fit_behaviour_cloning
from components.imitation.dagger import run_dagger
from components.imitation.demonstrations import collect_demonstrations
from components.imitation.experts import TabularExpert
from components.imitation.learners import exact_policy_value, softmax_table_learner
from components.planning.dp import value_iteration
from components.planning.policy_gradient import policy_objective

__all__ = ["METHODS", "ImitationComparison", "compare_imitation", "expected_episode_length", "expert_episode_length"]

METHODS = ("bc", "dagger")
"""The imitation methods :func:`compare_imitation` runs: behaviour cloning and DAgger."""


@dataclasses.dataclass(frozen=True)
class ImitationComparison:
    """What :func:`compare_imitation` returns.

    Attributes:
        labels: expert labels per run after each DAgger round (``i × steps_per_round``), the budgets compared.
        expert_value: ``J(π*)`` of the value-iteration expert.
        random_value: ``J`` of the uniformly random policy.
        bc_labels: the budgets behaviour cloning was fitted at.
        bc_value: behaviour cloning's exact ``J`` per run, ``[n_runs]``, one per budget (None: not run).
        dagger_value: DAgger's exact ``J`` per run after each round (None: not run).
        betas: DAgger's ``β_i`` per round.
    """

    labels: list[int]
    expert_value: float
    random_value: float
    bc_labels: list[int]
    bc_value: list[torch.Tensor] | None
    dagger_value: list[torch.Tensor] | None
    betas: list[float] | None


def compare_imitation(model: FiniteModel, *, n_runs: int = 10, error: float = 0.03, rounds: int = 4,
                      steps_per_round: int, fit_steps: int = 300, lr: float = 0.1, beta="first", decay: float = 0.5,
                      seed: int = 0, observation_map: torch.Tensor | None = None, n_observations: int | None = None,
                      methods: Sequence[str] = METHODS, bc_budgets: Sequence[int] | None = None,
                      name: str = "finite-mdp") -> ImitationComparison:
    """Behaviour cloning and DAgger against the optimal expert of ``model``, exact values at equal label budgets.

    Args:
        model: a finite MDP with a model (episodic, or γ < 1: every policy's value must be finite).
        n_runs: independent runs (a batch: one env copy and one table per run).
        error: the learners' per-step error ε in [0, 1].
        rounds, steps_per_round: DAgger's rounds and the states (labels) each adds per run.
        fit_steps, lr: each fit's Adam steps and step size.
        beta, decay: DAgger's β schedule (:func:`~components.imitation.dagger.beta_schedule`).
        seed: the env's seed and DAgger's sampling stream.
        observation_map, n_observations: what the learner sees in each state and how many such observations
            there are (default: the state itself, ``model.n_states``).
        methods: which of :data:`METHODS` to run.
        bc_budgets: the label budgets behaviour cloning is fitted at (default: every round's, ``labels``);
            each at most ``rounds × steps_per_round``.

    Returns:
        an :class:`ImitationComparison`.

    Raises:
        ValueError: naming the parameter, for a count, ε, seed, method or budget out of range.
    """
    n_runs = check_count(n_runs, "n_runs")
    error = check_unit_interval(error, "error")
    rounds = check_count(rounds, "rounds")
    steps_per_round = check_count(steps_per_round, "steps_per_round")
    seed = check_seed(seed)
    methods = [check_choice(m, "methods", METHODS) for m in methods]
    if not methods:
        raise ValueError(f"methods must name at least one of {', '.join(METHODS)}")
    labels = [i * steps_per_round for i in range(1, rounds + 1)]
    bc_budgets = labels if bc_budgets is None else [check_count(b, "bc_budgets") for b in bc_budgets]
    if any(b > labels[-1] for b in bc_budgets):
        raise ValueError(f"bc_budgets must be at most rounds × steps_per_round = {labels[-1]}, got {bc_budgets}")
    plan = value_iteration(model)
    expert = TabularExpert(plan.policy, model.n_actions, name="value-iteration expert")
    dtype = model.P.dtype
    expert_value = float(policy_objective(model, torch.nn.functional.one_hot(plan.policy, model.n_actions).to(dtype)))
    uniform = torch.full((model.n_states, model.n_actions), 1.0 / model.n_actions, dtype=dtype)
    random_value = float(policy_objective(model, uniform))

    def learner():
        return softmax_table_learner(model.n_states if n_observations is None else n_observations, model.n_actions,
                                     [n_runs], error=error, observation_map=observation_map)

    def evaluate(actor):
        return exact_policy_value(model, actor, [n_runs])

    bc_value = dagger_value = betas = None
    if "bc" in methods:
        env = FiniteMDP(model, [n_runs], seed=seed, name=name)
        data = collect_demonstrations(env, expert, max(bc_budgets)).data
        bc_value = []
        for budget in bc_budgets:
            bc = learner()
            fit_behaviour_cloning(bc, data[..., :budget], steps=fit_steps, lr=lr)
            bc_value.append(evaluate(bc))
    if "dagger" in methods:
        env = FiniteMDP(model, [n_runs], seed=seed, name=name)
        records, _ = run_dagger(env, expert, learner(), rounds=rounds, steps_per_round=steps_per_round, beta=beta,
                                decay=decay, fit_steps=fit_steps, lr=lr, seed=seed, evaluate=evaluate)
        dagger_value = [r.value for r in records]
        betas = [r.beta for r in records]
    return ImitationComparison(labels=labels, expert_value=expert_value, random_value=random_value,
                               bc_labels=list(bc_budgets), bc_value=bc_value, dagger_value=dagger_value, betas=betas)


def expert_episode_length(model: FiniteModel) -> int:
    """The optimal (value-iteration) expert's expected episode length on ``model``, rounded up: an episode's worth of labels.

    :func:`expected_episode_length` of the expert's policy; the drift corridor of horizon ``T`` gives ``T``.
    """
    policy = value_iteration(model).policy
    one_hot = torch.nn.functional.one_hot(policy, model.n_actions).to(model.P.dtype)
    return math.ceil(float(expected_episode_length(model, one_hot)) - 1e-9)


def expected_episode_length(model: FiniteModel, probabilities: torch.Tensor) -> torch.Tensor:
    """The expected number of steps from the start to termination under ``π``: ``Σ_s d_0(s) n_π(s)``.

    ``n_π = 1 + P_π n_π`` on the non-terminal states (0 on terminal ones): the undiscounted value of a reward
    of 1 per step (:func:`~components.planning.policy_objective` on the model with ``R = 1`` and ``γ = 1``).

    Raises:
        ValueError: (from the solve, naming ``probabilities``) a policy that from some state never terminates.
    """
    steps = dataclasses.replace(model, R=torch.ones_like(model.R))
    return policy_objective(steps, probabilities, gamma=1.0)
