"""DAgger, dataset aggregation: run the learner, have the expert label the states it visits, aggregate, retrain.

Ross, Gordon & Bagnell (2011), "A Reduction of Imitation Learning and Structured Prediction to No-Regret
Online Learning", Algorithm 3.1 (lecture note 004, "Dataset Aggregation (DAgger) Algorithm")::

    D ← ∅;  π̂_1 ← the initial learner
    for i = 1 … N:
        π_i ← β_i π* + (1 − β_i) π̂_i                # the expert π* acts with probability β_i
        run π_i in the env for the round's steps     # every copy (run) visits steps_per_round states
        D_i ← {(s, π*(s)) : s visited by π_i}        # label every visited state with the expert's action
        D ← D ∪ D_i                                  # aggregate
        π̂_{i+1} ← fit on D                           # behaviour cloning on the whole dataset

Behaviour cloning learns only on the expert's own states; when the learner makes a mistake it reaches
states the expert never showed, where its errors compound -- a gap ``J(π*) − J(π̂)`` that can grow with
``ε T²`` over a horizon ``T`` at a per-step error ε (Ross & Bagnell, 2010, Theorem 2.1). DAgger's data come
from the learner's own state distribution, and its gap grows with ``u ε T``, ``u`` the most one mistake
costs in the remaining return (Ross, Gordon & Bagnell, 2011, §3). The label budget is counted as for behaviour cloning: one
expert label per visited state, ``rounds × steps_per_round`` per run. The fit is behaviour cloning's
(:func:`~components.imitation.behaviour_cloning.fit_behaviour_cloning`): with ``objective="likelihood"`` the
labels' negative log-likelihood ``−mean_i ln π̂(a*_i|s_i)``, with ``"mean_squared_error"`` (continuous actions)
``mean_i ||ā(s_i) − a*_i||²`` of the learner's mean action ``ā``.

β schedules (:func:`beta_schedule`): ``"first"`` (``β_1 = 1``, then 0: the first round is behaviour
cloning's data, the paper's choice in its experiments), ``"geometric"`` (``β_i = p^(i−1)``), a constant in
[0, 1] (1 in every round: the expert always drives, and DAgger's dataset is behaviour cloning's), or one β
per round. TorchRL has no DAgger; the mixture policy is :class:`MixturePolicy`.
"""

from __future__ import annotations

import copy
import dataclasses
import numbers
from collections.abc import Callable, Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase, dispatch

from components.checks import check_choice, check_count, check_positive, check_seed, check_unit_interval
from components.functional.sampling import spawn_seeds
from components.imitation.behaviour_cloning import BC_OBJECTIVES, OPTIMIZERS, BCFit, fit_behaviour_cloning
from components.imitation.demonstrations import Demonstrations, collect_demonstrations
from components.loops.devices import acting_copy, copy_weights_, module_device

__all__ = ["BETA_SCHEDULES", "beta_schedule", "MixturePolicy", "DaggerRound", "run_dagger"]

BETA_SCHEDULES = ("first", "geometric")
"""The named β schedules of :func:`beta_schedule`."""


def beta_schedule(beta, rounds: int, decay: float = 0.5) -> list[float]:
    """The expert's share ``β_i`` of the acting policy in each of ``rounds`` DAgger rounds.

    Args:
        beta: ``"first"`` (``β_1 = 1``, then 0), ``"geometric"`` (``β_i = decay^(i−1)``), a number in [0, 1]
            (the same every round), or a sequence of ``rounds`` numbers in [0, 1].
        rounds: ``N`` >= 1.
        decay: ``p`` in [0, 1] of the geometric schedule.

    Returns:
        ``[β_1, …, β_N]``.

    Raises:
        ValueError: an unknown name, a β outside [0, 1], a sequence of another length, ``decay`` outside [0, 1].
    """
    rounds = check_count(rounds, "rounds")
    if isinstance(beta, str):
        if beta not in BETA_SCHEDULES:
            raise ValueError(f"beta must be one of {', '.join(map(repr, BETA_SCHEDULES))}, a number in [0, 1] or "
                             f"one number per round, got {beta!r}")
        if beta == "first":
            return [1.0] + [0.0] * (rounds - 1)
        decay = check_unit_interval(decay, "decay")
        return [decay ** i for i in range(rounds)]
    if isinstance(beta, numbers.Real) or (isinstance(beta, torch.Tensor) and beta.ndim == 0):
        return [check_unit_interval(beta, "beta")] * rounds
    if isinstance(beta, Sequence) and not isinstance(beta, (bytes, bytearray)):
        if len(beta) != rounds:
            raise ValueError(f"beta as a sequence must have one number per round ({rounds}), got {len(beta)}")
        return [check_unit_interval(b, f"beta[{i}]") for i, b in enumerate(beta)]
    raise ValueError(f"beta must be one of {', '.join(map(repr, BETA_SCHEDULES))}, a number in [0, 1] or one "
                     f"number per round, got {beta!r}")


class MixturePolicy(TensorDictModuleBase):
    """``π = β π* + (1 − β) π̂``: in each copy and at each step the expert acts with probability β, else the learner.

    Writes ``action`` (and ``expert_acted``, bool ``[*batch]``). With β = 1 the learner is not called, with
    β = 0 the expert is not: no random number is drawn for the choice then.

    Args:
        expert: the expert module (writes ``action``).
        learner: the learner's actor (writes ``action``, sampled from its distribution).
        beta: β in [0, 1].
        generator: the generator of the choice (default torch's global one).
    """

    def __init__(self, expert: TensorDictModuleBase, learner: TensorDictModuleBase, beta: float, *,
                 generator: torch.Generator | None = None):
        super().__init__()
        self.expert = expert
        self.learner = learner
        self.beta = check_unit_interval(beta, "beta")
        self.generator = generator
        self.in_keys = list(dict.fromkeys([*expert.in_keys, *learner.in_keys]))
        self.out_keys = ["action", "expert_acted"]

    @dispatch(auto_batch_size=False)
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        shape = tensordict.batch_size
        if self.beta == 1.0:
            action = self.expert(tensordict.select(*self.expert.in_keys).clone()).get("action")
            expert_acted = torch.ones(shape, dtype=torch.bool)
        elif self.beta == 0.0:
            action = self.learner(tensordict.select(*self.learner.in_keys).clone()).get("action")
            expert_acted = torch.zeros(shape, dtype=torch.bool)
        else:
            expert_acted = torch.rand(shape, generator=self.generator) < self.beta
            expert_action = self.expert(tensordict.select(*self.expert.in_keys).clone()).get("action")
            learner_action = self.learner(tensordict.select(*self.learner.in_keys).clone()).get("action")
            action = torch.where(expert_acted, expert_action, learner_action)
        tensordict.set("action", action)
        tensordict.set("expert_acted", expert_acted)
        return tensordict


@dataclasses.dataclass(frozen=True)
class DaggerRound:
    """One DAgger round's record.

    Attributes:
        round: ``i``, from 1.
        beta: ``β_i``.
        labels: expert labels so far, per run (``i × steps_per_round``): the budget behaviour cloning is compared at.
        new_labels: labels this round added, per run.
        dataset_size: labelled states in the dataset, per run (equal to ``labels``: every visited state is kept).
        fit: the retraining's :class:`~components.imitation.behaviour_cloning.BCFit`.
        learner_state: a copy of the learner's ``state_dict`` after this round's retraining (``π̂_{i+1}``).
        value: ``evaluate(learner)`` after the retraining (e.g. the exact ``J`` per run), or None.
    """

    round: int
    beta: float
    labels: int
    new_labels: int
    dataset_size: int
    fit: BCFit
    learner_state: dict
    value: torch.Tensor | None = None


def run_dagger(env, expert: TensorDictModuleBase, learner, *, rounds: int, steps_per_round: int, beta="first",
               decay: float = 0.5, fit_steps: int = 300, optimizer: str = "adam", lr: float = 0.1, seed: int = 0,
               evaluate: Callable | None = None, demonstrations: Demonstrations | None = None,
               from_scratch: bool = False, objective: str = "likelihood") -> tuple[list[DaggerRound], Demonstrations]:
    """Run DAgger (Ross, Gordon & Bagnell, 2011, Algorithm 3.1) for ``rounds`` rounds; returns the records and the dataset.

    Each round runs :class:`MixturePolicy` ``β_i π* + (1 − β_i) π̂_i`` in ``env`` for ``steps_per_round`` steps
    per copy (:func:`~components.imitation.demonstrations.collect_demonstrations`, episodes restarting as they
    end), labels every visited state with ``expert``, adds them to the dataset and refits ``learner`` on all of
    it (:func:`~components.imitation.behaviour_cloning.fit_behaviour_cloning`, continuing from its current
    parameters, or with ``from_scratch`` from the parameters it started with, as the paper's "train π̂_{i+1}
    on D"). A learner on a GPU fits there and plays in the CPU env as a CPU copy of itself
    (:func:`~components.loops.acting_copy`), refreshed after every fit.

    Args:
        env: the env, batch ``[n_runs]`` for independent runs (the learner batched the same way).
        expert: an :class:`~components.imitation.experts.Expert`.
        learner: a probabilistic actor; trained in place.
        rounds: ``N`` >= 1.
        steps_per_round: states visited (and labels added) per run in each round, >= 1.
        beta, decay: the β schedule (:func:`beta_schedule`).
        fit_steps, optimizer, lr, objective: the retraining
            (:func:`~components.imitation.behaviour_cloning.fit_behaviour_cloning`; ``objective`` ``"likelihood"``,
            ``−mean_i ln π̂(a*_i|s_i)``, or for continuous actions ``"mean_squared_error"``,
            ``mean_i ||ā(s_i) − a*_i||²`` of the learner's mean action).
        seed: seeds the learner's action sampling and the mixture's choices (a named stream of it, inside a
            forked torch RNG: the global generator is left as it was); the env draws from its own generator.
        evaluate: optional ``learner -> value`` called after every round (e.g. ``lambda a: exact_policy_value(model, a, [n_runs])``).
        from_scratch: refit every round from the learner's initial parameters (then, with β = 1 in every round,
            the last learner is behaviour cloning's on the same data).
        demonstrations: an initial dataset to aggregate into (default: an empty one of capacity
            ``rounds × steps_per_round``).

    Returns:
        ``(records, demonstrations)``: one :class:`DaggerRound` per round, and the aggregated dataset.

    Raises:
        ValueError: bad ``rounds``, ``steps_per_round``, ``beta``, ``decay``, ``seed``, ``fit_steps``, ``optimizer``,
            ``lr``, ``objective`` (naming the parameter), ``demonstrations`` without room for the rounds' labels, and an expert
            that labels outside the action space.
    """
    rounds = check_count(rounds, "rounds")
    steps_per_round = check_count(steps_per_round, "steps_per_round")
    betas = beta_schedule(beta, rounds, decay)
    seed = check_seed(seed)
    check_count(fit_steps, "fit_steps")
    check_choice(optimizer, "optimizer", OPTIMIZERS)
    check_positive(lr, "lr")
    check_choice(objective, "objective", BC_OBJECTIVES)
    initial_state = copy.deepcopy(learner.state_dict()) if from_scratch else None
    if demonstrations is None:
        demonstrations = Demonstrations(rounds * steps_per_round, env.batch_size)
    elif demonstrations.capacity < len(demonstrations) + rounds * steps_per_round:
        raise ValueError(f"demonstrations has room for {demonstrations.capacity - len(demonstrations)} more labelled "
                         f"states, but {rounds} rounds of {steps_per_round} steps add {rounds * steps_per_round}: "
                         f"give it a capacity of at least {len(demonstrations) + rounds * steps_per_round}")
    records = []
    acting = acting_copy(learner, module_device(learner))  # acts in the CPU env
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(spawn_seeds(seed, 1, stream="dagger")[0])
        for i, beta_i in enumerate(betas, start=1):
            before = demonstrations.labels
            policy = MixturePolicy(expert, acting, beta_i)
            collect_demonstrations(env, expert, steps_per_round, policy=policy, into=demonstrations)
            if initial_state is not None:
                learner.load_state_dict(initial_state)
            fit = fit_behaviour_cloning(learner, demonstrations, steps=fit_steps, optimizer=optimizer, lr=lr,
                                        objective=objective)
            copy_weights_(learner, acting)  # the next round runs π̂_{i+1}
            value = None
            if evaluate is not None:
                with torch.no_grad():
                    value = evaluate(learner)
            records.append(DaggerRound(round=i, beta=beta_i, labels=demonstrations.labels,
                                       new_labels=demonstrations.labels - before, dataset_size=len(demonstrations),
                                       fit=fit, learner_state=copy.deepcopy(learner.state_dict()), value=value))
    return records, demonstrations
