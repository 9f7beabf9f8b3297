"""Imitation learning: behaviour cloning and DAgger, learning a policy from an expert's labelled states (lecture note 004).

Instead of a reward, the learner is shown what an expert does: the expert's trajectories
``s_0, a_0, s_1, a_1, …`` become a dataset of (state, action) pairs, and the policy ``π_θ(a|s)`` is fitted to it
as a regression (note 004). For discrete actions the regression is the cross-entropy
``−(1/N) Σ_i ln π_θ(a*_i|s_i)`` of the learner's softmax policy on the expert's labels ``a*_i``; for continuous
ones (note 004: "MSE on the mean or negative log-likelihood") the same negative log-likelihood of a Gaussian
policy's density at the expert's action, or the squared error ``(1/N) Σ_i ||ā_θ(s_i) − a*_i||²`` of its mean
action ``ā_θ``: **behaviour cloning**, plain supervised learning.

On its own it tends to fail, because of drift: the learner is trained on the states the *expert* visits; when it acts, every small mistake takes it into
states the expert never showed, where it has learned nothing and errs again. With a per-step error ε over a
horizon ``T``, the mistake at step ``t`` costs up to the ``T − t`` steps that remain, so the gap
``J(expert) − J(learner)`` can grow with ``ε T²`` (Ross & Bagnell, 2010). **DAgger**, dataset aggregation
(Ross, Gordon & Bagnell, 2011), changes the data instead: run the learner (mixed with the expert, with
weight ``β_i``), ask the expert to label the states the learner visits, add them to the dataset and retrain;
the learner is then trained where it goes, and its gap grows only with ``ε T``.

* :mod:`~components.imitation.experts` -- :class:`Expert` (reads ``observation``, writes ``action`` and maybe
  ``action_probabilities``, refuses actions outside the action space), :class:`TabularExpert` (a planner's
  policy table), :class:`CallableExpert` (any callable or TensorDict module), :class:`CheckpointExpert` (a
  trained run's policy from its checkpoint: a ``dqn`` run's greedy one, a ``ppo``/``a2c``/``trpo`` run's mean
  action; ``make_env`` builds the env it acts in).
* :mod:`~components.imitation.demonstrations` -- :class:`Demonstrations`, labelled states in a ``torchrl.data``
  buffer with their count (``labels``), saved and loaded as plain tensors; :func:`collect_demonstrations`.
* :mod:`~components.imitation.behaviour_cloning` -- :class:`BehaviourCloningLoss` (``loss_bc``, by likelihood or
  by the mean action's squared error, :data:`BC_OBJECTIVES`) and :func:`fit_behaviour_cloning` (full-batch Adam
  or SGD).
* :mod:`~components.imitation.dagger` -- :func:`run_dagger`, :class:`MixturePolicy`, :func:`beta_schedule`.
* :mod:`~components.imitation.learners` -- :func:`softmax_table_learner` (a softmax table over what the learner
  sees, with an explicit per-step error ε), :func:`exact_policy_value` (exact ``J`` on a finite model).
* :mod:`~components.imitation.comparison` -- :func:`compare_imitation`: behaviour cloning and DAgger on one finite
  MDP at equal label budgets, with the expert's and a random policy's exact values (the ``imitation`` recipe's curves);
  :func:`compare_imitation_with_expert`: the same against a trained expert in its env (e.g. a ``dqn`` run on
  dm-control), MLP students, mean greedy returns.
* :mod:`~components.imitation.covariate_shift` -- :func:`covariate_shift_experiment` on the drift corridor
  (:mod:`components.envs.drift_corridor`): the gap against the horizon for both methods at equal label budgets.
"""

from components.imitation.behaviour_cloning import (BC_OBJECTIVES, OPTIMIZERS, TANH_LABEL_MARGIN, BCFit,
                                                    BehaviourCloningLoss, fit_behaviour_cloning)
from components.imitation.comparison import (METHODS, ImitationComparison, compare_imitation,
                                             compare_imitation_with_expert, expected_episode_length,
                                             expert_episode_length, imitation_curves)
from components.imitation.covariate_shift import CovariateShiftResult, covariate_shift_experiment, loglog_slope
from components.imitation.dagger import BETA_SCHEDULES, DaggerRound, MixturePolicy, beta_schedule, run_dagger
from components.imitation.demonstrations import DEMONSTRATION_FORMAT, Demonstrations, collect_demonstrations
from components.imitation.experts import CallableExpert, CheckpointExpert, Expert, TabularExpert
from components.imitation.learners import (UniformActionMixture, exact_policy_value, learner_table,
                                           softmax_table_learner, state_probabilities)

__all__ = [
    "Expert",
    "TabularExpert",
    "CallableExpert",
    "CheckpointExpert",
    "Demonstrations",
    "collect_demonstrations",
    "DEMONSTRATION_FORMAT",
    "BehaviourCloningLoss",
    "fit_behaviour_cloning",
    "BCFit",
    "OPTIMIZERS",
    "BC_OBJECTIVES",
    "TANH_LABEL_MARGIN",
    "run_dagger",
    "DaggerRound",
    "MixturePolicy",
    "beta_schedule",
    "BETA_SCHEDULES",
    "softmax_table_learner",
    "UniformActionMixture",
    "learner_table",
    "state_probabilities",
    "exact_policy_value",
    "compare_imitation",
    "compare_imitation_with_expert",
    "imitation_curves",
    "ImitationComparison",
    "METHODS",
    "expected_episode_length",
    "expert_episode_length",
    "covariate_shift_experiment",
    "CovariateShiftResult",
    "loglog_slope",
]
