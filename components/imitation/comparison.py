"""Behaviour cloning and DAgger at equal label budgets: on a finite MDP with exact values, or on any env against a trained expert.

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

:func:`compare_imitation_with_expert` runs the same comparison in the env of an expert without a model -- a
trained ``dqn`` or ``ppo`` run loaded as a :class:`~components.imitation.experts.CheckpointExpert` on a
dm-control task -- with small MLP students (one network per run, :class:`~components.modules.RunMLP`), each
learner's value its mean greedy return over evaluation episodes (:func:`~components.loops.evaluate_policy`,
the same evaluation seeds for every learner), and budgets counted in expert episodes. Both share
:func:`imitation_curves`: behaviour cloning at each budget, DAgger by round.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence

import torch

from components.checks import check_choice, check_count, check_positive, check_seed, check_unit_interval
from components.functional.sampling import spawn_seeds
from components.envs.finite_mdp import FiniteMDP
from components.envs.model import FiniteModel
from components.imitation.behaviour_cloning import fit_behaviour_cloning
from components.imitation.dagger import run_dagger
from components.imitation.demonstrations import collect_demonstrations
from components.imitation.experts import Expert, TabularExpert
from components.imitation.learners import exact_policy_value, softmax_table_learner
from components.loops.devices import acting_copy
from components.loops.evaluation import evaluate_policy
from components.modules.policies import gaussian_policy, mlp_categorical_policy
from components.planning.dp import value_iteration
from components.planning.policy_gradient import policy_objective

__all__ = ["METHODS", "ImitationComparison", "compare_imitation", "compare_imitation_with_expert", "imitation_curves",
           "expected_episode_length", "expert_episode_length"]

METHODS = ("bc", "dagger")
"""The imitation methods :func:`compare_imitation` runs: behaviour cloning and DAgger."""


@dataclasses.dataclass(frozen=True)
class ImitationComparison:
    """What :func:`compare_imitation` returns.

    Attributes:
        labels: expert labels per run after each DAgger round (``i × steps_per_round``), the budgets compared.
        expert_value: ``J(π*)`` of the expert (exact, or its mean greedy return).
        random_value: ``J`` of the uniformly random policy (exact, or its mean return).
        bc_labels: the budgets behaviour cloning was fitted at.
        bc_value: behaviour cloning's ``J`` per run, ``[n_runs]``, one per budget (None: not run).
        dagger_value: DAgger's ``J`` per run after each round (None: not run).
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
                      name: str = "finite-mdp", device: torch.device | str = "cpu") -> ImitationComparison:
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
        name: the env's name.
        device: where the learners' tables learn (the env, the expert and the model stay on the CPU).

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
    methods = _check_methods(methods)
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
                                     [n_runs], error=error, observation_map=observation_map).to(device)

    bc_value, dagger_value, betas = imitation_curves(
        lambda: FiniteMDP(model, [n_runs], seed=seed, name=name), expert, learner,
        lambda actor: exact_policy_value(model, actor, [n_runs]), rounds=rounds, steps_per_round=steps_per_round,
        bc_budgets=bc_budgets, methods=methods, fit_steps=fit_steps, lr=lr, beta=beta, decay=decay, seed=seed)
    return ImitationComparison(labels=labels, expert_value=expert_value, random_value=random_value,
                               bc_labels=list(bc_budgets), bc_value=bc_value, dagger_value=dagger_value, betas=betas)


def _check_methods(methods) -> list[str]:
    methods = [check_choice(m, "methods", METHODS) for m in methods]
    if not methods:
        raise ValueError(f"methods must name at least one of {', '.join(METHODS)}")
    return methods


def imitation_curves(make_env: Callable, expert, make_learner: Callable, evaluate: Callable, *, rounds: int,
                     steps_per_round: int, bc_budgets: Sequence[int], methods: Sequence[str] = METHODS,
                     fit_steps: int = 300, lr: float = 0.1, beta="first", decay: float = 0.5, seed: int = 0,
                     **fit) -> tuple[list | None, list | None, list[float] | None]:
    """Behaviour cloning at each of ``bc_budgets`` and DAgger after each of ``rounds`` rounds: ``(bc, dagger, betas)``.

    Behaviour cloning: one expert rollout of ``max(bc_budgets)`` steps per run in a fresh ``make_env()``, then
    for each budget ``b`` a fresh ``make_learner()`` fitted on the first ``b`` labels of every run's rollout
    (:func:`~components.imitation.behaviour_cloning.fit_behaviour_cloning`) and scored by ``evaluate(learner)``.
    DAgger: :func:`~components.imitation.dagger.run_dagger` in another fresh ``make_env()`` (the same seed, so
    its first round with β_1 = 1 visits what behaviour cloning's expert visited), ``evaluate`` after each round.

    Args:
        make_env: a fresh env, batch ``[n_runs]``.
        expert: the expert module (writes ``action``).
        make_learner: a fresh learner (a probabilistic actor, batched over the runs like the env).
        evaluate: ``learner -> value per run``.
        rounds, steps_per_round, bc_budgets: DAgger's rounds and labels per round; behaviour cloning's budgets.
        methods: which of :data:`METHODS` to run.
        fit_steps, lr, beta, decay, seed, ``**fit``: as :func:`~components.imitation.dagger.run_dagger` (``fit`` goes
            to every :func:`~components.imitation.behaviour_cloning.fit_behaviour_cloning`, e.g. ``optimizer``).

    Returns:
        ``bc`` one value per budget (or None if not run), ``dagger`` one per round (or None), DAgger's ``β_i``.
    """
    methods = _check_methods(methods)
    bc_value = dagger_value = betas = None
    if "bc" in methods:
        data = collect_demonstrations(make_env(), expert, max(bc_budgets)).data
        bc_value = []
        for budget in bc_budgets:
            bc = make_learner()
            fit_behaviour_cloning(bc, data[..., :budget], steps=fit_steps, lr=lr, **fit)
            with torch.no_grad():
                bc_value.append(evaluate(bc))
    if "dagger" in methods:
        records, _ = run_dagger(make_env(), expert, make_learner(), rounds=rounds, steps_per_round=steps_per_round,
                                beta=beta, decay=decay, fit_steps=fit_steps, lr=lr, seed=seed, evaluate=evaluate, **fit)
        dagger_value = [r.value for r in records]
        betas = [r.beta for r in records]
    return bc_value, dagger_value, betas


def compare_imitation_with_expert(expert: Expert, *, n_runs: int = 10, rounds: int = 5, episodes_per_round: int = 1,
                                  bc_episodes: Sequence[int] | None = None, episode_steps: int | None = None,
                                  hidden: Sequence[int] = (64, 64), make_learner: Callable | None = None,
                                  fit_steps: int = 500, lr: float = 1e-3, beta="first", decay: float = 0.5,
                                  eval_episodes: int = 5, seed: int = 0, methods: Sequence[str] = METHODS,
                                  device: torch.device | str = "cpu", **fit) -> ImitationComparison:
    """Behaviour cloning and DAgger against a trained expert in its own env, at equal budgets of expert episodes.

    The experiment of lecture note 004 without a model: ``n_runs`` independent students learn from
    ``expert`` (e.g. a :class:`~components.imitation.experts.CheckpointExpert` of a ``dqn`` run on
    ``cartpole-swingup``) in ``expert.make_env([n_runs], seed=seed)``, one env copy each (each copy starts
    its episodes from its own states). A round, and a budget step, is ``episodes_per_round`` episodes of
    ``episode_steps`` agent steps (default: the task's time limit, every dm-control episode's length), so
    after round ``i`` DAgger has used ``i × episodes_per_round × episode_steps`` expert labels per run;
    behaviour cloning gets the same budgets from the expert's own episodes (:func:`imitation_curves`).

    Students (default): an MLP per run, a softmax over a discrete expert's actions
    (:func:`~components.modules.mlp_categorical_policy` with ``runs=n_runs``) or a tanh-Gaussian within a
    continuous expert's bounds (:func:`~components.modules.gaussian_policy`, ``network="mlp"``, ``runs=n_runs``),
    fitted by full-batch Adam on the negative log-likelihood of the expert's labels (``objective=
    "mean_squared_error"`` in ``fit``: the squared error of a Gaussian's mean action). Every student of a
    run starts from the same weights (``make_learner`` is called on one seeded stream of ``seed``), so
    behaviour cloning's and DAgger's students differ only by their data: DAgger's first round, with β_1 = 1,
    is behaviour cloning's first episode, and gives the same student. Every learner,
    the expert and a uniformly random policy are scored by their mean return over ``eval_episodes`` greedy
    episodes per run in a separate env (``seed + 1``), reseeded before each evaluation: every policy meets the
    same start states, so the differences between learners are not those of their starts.

    Args:
        expert: an :class:`~components.imitation.experts.Expert` with ``make_env(batch_size, seed=)``.
        n_runs: independent students (one env copy and one network each).
        rounds, episodes_per_round: DAgger's rounds and the episodes of labels each adds per run.
        bc_episodes: behaviour cloning's budgets in episodes (default every round's: 1, 2, … × episodes_per_round).
        episode_steps: agent steps per episode (default the env's ``episode_steps``, its time limit).
        hidden: the default students' hidden widths.
        make_learner: ``() -> actor`` batched over ``n_runs`` (default: see above).
        fit_steps, lr: each fit's Adam steps and step size.
        beta, decay: DAgger's β schedule.
        eval_episodes: greedy episodes per run of each evaluation.
        seed: the envs' seeds (training ``seed``, evaluation ``seed + 1``) and DAgger's sampling stream.
        methods: which of :data:`METHODS` to run.
        ``**fit``: passed to every fit (:func:`~components.imitation.behaviour_cloning.fit_behaviour_cloning`).

    Returns:
        an :class:`ImitationComparison`: ``labels`` and ``bc_labels`` per run, values the mean greedy returns.

    Raises:
        ValueError: naming the parameter, for a count, seed, method or budget out of range, an expert without
            ``make_env``, or an env without a time limit and no ``episode_steps``.
    """
    n_runs = check_count(n_runs, "n_runs")
    rounds = check_count(rounds, "rounds")
    episodes_per_round = check_count(episodes_per_round, "episodes_per_round")
    eval_episodes = check_count(eval_episodes, "eval_episodes")
    check_count(fit_steps, "fit_steps")
    check_positive(lr, "lr")
    seed = check_seed(seed)
    methods = _check_methods(methods)
    if not callable(getattr(expert, "make_env", None)):
        raise ValueError(f"expert must build the env it acts in (make_env(batch_size, seed=)), as CheckpointExpert "
                         f"does; got {type(expert).__name__}")
    eval_env = expert.make_env([n_runs], seed=seed + 1)
    if episode_steps is None:
        episode_steps = getattr(getattr(eval_env, "base_env", eval_env), "episode_steps", None)
        if episode_steps is None:
            raise ValueError(f"episode_steps: the env of {expert.name!r} has no time limit to count episodes by; "
                             f"give episode_steps")
    episode_steps = check_count(episode_steps, "episode_steps")
    steps_per_round = episodes_per_round * episode_steps
    labels = [i * steps_per_round for i in range(1, rounds + 1)]
    bc_episodes = ([i * episodes_per_round for i in range(1, rounds + 1)] if bc_episodes is None
                   else [check_count(b, "bc_episodes") for b in bc_episodes])
    if max(bc_episodes) > rounds * episodes_per_round:
        raise ValueError(f"bc_episodes must be at most rounds × episodes_per_round = {rounds * episodes_per_round}, "
                         f"got {list(bc_episodes)}")
    if make_learner is None:
        observation_dim = eval_env.observation_spec["observation"].shape[-1]

        def make_learner():
            if getattr(expert, "continuous", False):
                return gaussian_policy(observation_dim, expert.action_dim, network="mlp", hidden=hidden, runs=n_runs,
                                       low=expert.low, high=expert.high)
            return mlp_categorical_policy(observation_dim, expert.n_actions, hidden, runs=n_runs)
    init_seed, random_seed = spawn_seeds(seed, 2, stream="imitation students")

    device = torch.device(device)

    def fresh_learner():  # every student of run i starts from the same weights: BC's and DAgger's differ by their data
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(init_seed)
            return make_learner().to(device)

    def evaluate(policy):
        eval_env.set_seed(seed + 1)
        acting = policy if policy is expert or not isinstance(policy, torch.nn.Module) else acting_copy(policy, device)
        return evaluate_policy(eval_env, acting, episodes=eval_episodes).mean(-1)

    def random_policy(td):
        return eval_env.rand_action(td)

    expert_value = float(evaluate(expert).mean())
    with torch.random.fork_rng(devices=[]):  # the random policy's actions: torch's generator, seeded here
        torch.manual_seed(random_seed)
        random_value = float(evaluate(random_policy).mean())
    bc_value, dagger_value, betas = imitation_curves(
        lambda: expert.make_env([n_runs], seed=seed), expert, fresh_learner, evaluate, rounds=rounds,
        steps_per_round=steps_per_round, bc_budgets=[b * episode_steps for b in bc_episodes], methods=methods,
        fit_steps=fit_steps, lr=lr, beta=beta, decay=decay, seed=seed, **fit)
    return ImitationComparison(labels=labels, expert_value=expert_value, random_value=random_value,
                               bc_labels=[b * episode_steps for b in bc_episodes], bc_value=bc_value,
                               dagger_value=dagger_value, betas=betas)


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
