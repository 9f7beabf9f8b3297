"""Losses and updaters: prediction, MC control, one action-value loss (TD to deep Q-learning), traces, off-policy MC, REINFORCE (policy gradient), actor-critic.

TorchRL ``LossModule`` subclasses that read TensorDict keys and call :mod:`components.functional` for the math.

Every loss is the squared error ``½ (target − estimate)²`` of one lecture's update rule, so one SGD
step with step size α is that rule, for tables, linear features and networks alike. Backward-view
eligibility traces are not a loss but an updater (:class:`EligibilityTraceUpdater`).

* :mod:`~components.objectives.prediction` -- MC prediction (first/every visit, 1/N or constant α),
  TD(0), n-step TD and offline λ-return prediction.
* :mod:`~components.objectives.mc_control` -- GLIE Monte-Carlo control (and MC with exploring starts).
* :mod:`~components.objectives.action_value` -- the one action-value loss: SARSA, Expected SARSA,
  Q-learning and double Q, one-step, n-step or an off-policy λ-return (importance sampling, tree backup,
  Retrace, Watkins's Q(λ)), with an optional target network, for tables, linear heads and networks.
* :mod:`~components.objectives.deep_q` -- :class:`DeepQLoss`, the action-value loss with deep
  Q-learning's defaults (target network, double DQN, mean over a mini-batch), joint or decoupled (DecQN).
* :mod:`~components.objectives.traces` -- backward-view traces (accumulating, replacing, dutch) and
  true online TD(λ), for TD(λ), SARSA(λ) and Watkins's Q(λ).
* :mod:`~components.objectives.sparse_traces` -- the same accumulating and replacing traces kept only
  where they are non-zero, for linear heads over tile coding (and large Q-tables).
* :mod:`~components.objectives.off_policy_mc` -- off-policy Monte-Carlo prediction and control by ordinary
  or weighted importance sampling, in the book's incremental form (cumulative weights).
* :mod:`~components.objectives.policy_gradient` -- REINFORCE, the Monte-Carlo policy gradient, with or without a
  learned state-value baseline (:class:`PolicyGradientLoss`).
* :mod:`~components.objectives.actor_critic` -- one-step actor-critic (:class:`ActorCriticLoss`) and
  actor-critic with eligibility traces (:class:`ActorCriticTraces`, two trace updaters).
* :mod:`~components.objectives.ppo` -- PPO and A2C on rollouts: GAE written into the rollout (truncation
  bootstraps), TorchRL's ``ClipPPOLoss`` and ``A2CLoss`` with CleanRL's defaults, and the epochs of mini-batches.
* :mod:`~components.objectives.trust_region` -- TRPO's policy update (:class:`TrustRegionUpdate`): the natural
  gradient by conjugate gradient on Fisher-vector products, scaled to a KL radius, with a line search.
* :mod:`~components.objectives.target_updates` -- :class:`FusedSoftUpdate`, TorchRL's Polyak target update
  ``w⁻ ← (1 − τ) w⁻ + τ w`` in one fused call per gradient step.
"""

from components.objectives.mc_control import MCControlLoss, first_visit_mask, sample_average_weights
from components.objectives.prediction import MCPredictionLoss, TDPredictionLoss, n_step_transitions
from components.objectives.action_value import BOOTSTRAPS, CORRECTIONS, ActionValueLoss
from components.objectives.deep_q import DeepQLoss
from components.objectives.off_policy_mc import IS_WEIGHTINGS, OffPolicyMCLoss
from components.objectives.traces import TRACES, EligibilityTraceUpdater, TrueOnlineTDLambda, control_trace_step
from components.objectives.sparse_traces import SparseTraceUpdater
from components.objectives.policy_gradient import PolicyGradientLoss, baseline_advantages, episode_step_index
from components.objectives.actor_critic import ActorCriticLoss, ActorCriticTraces
from components.objectives.ppo import EpochStats, GeneralizedAdvantages, a2c_loss, optimize_epochs, ppo_loss
from components.objectives.target_updates import FusedSoftUpdate
from components.objectives.trust_region import TrustRegionStep, TrustRegionUpdate, conjugate_gradient, fisher_vector_product, policy_kl

__all__ = [
    "MCPredictionLoss",
    "TDPredictionLoss",
    "n_step_transitions",
    "MCControlLoss",
    "first_visit_mask",
    "sample_average_weights",
    "ActionValueLoss",
    "BOOTSTRAPS",
    "CORRECTIONS",
    "DeepQLoss",
    "FusedSoftUpdate",
    "EligibilityTraceUpdater",
    "TrueOnlineTDLambda",
    "control_trace_step",
    "TRACES",
    "SparseTraceUpdater",
    "OffPolicyMCLoss",
    "IS_WEIGHTINGS",
    "PolicyGradientLoss",
    "baseline_advantages",
    "episode_step_index",
    "ActorCriticLoss",
    "GeneralizedAdvantages",
    "ppo_loss",
    "a2c_loss",
    "optimize_epochs",
    "EpochStats",
    "TrustRegionUpdate",
    "TrustRegionStep",
    "conjugate_gradient",
    "fisher_vector_product",
    "policy_kl",
    "ActorCriticTraces",
]
