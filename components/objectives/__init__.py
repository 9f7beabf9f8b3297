"""Losses and updaters: prediction, MC and TD control, eligibility traces, off-policy MC and TD(λ), deep Q-learning.

TorchRL ``LossModule`` subclasses that read TensorDict keys and call :mod:`components.functional` for the math.

Every loss is the squared error ``½ (target − estimate)²`` of one lecture's update rule, so one SGD
step with step size α is that rule, for tables, linear features and networks alike. Backward-view
eligibility traces are not a loss but an updater (:class:`EligibilityTraceUpdater`).

* :mod:`~components.objectives.prediction` -- MC prediction (first/every visit, 1/N or constant α),
  TD(0), n-step TD and offline λ-return prediction.
* :mod:`~components.objectives.mc_control` -- GLIE Monte-Carlo control (and MC with exploring starts).
* :mod:`~components.objectives.td_control` -- SARSA, Expected SARSA and Q-learning, one-step or n-step.
* :mod:`~components.objectives.traces` -- backward-view traces (accumulating, replacing, dutch) and
  true online TD(λ), for TD(λ), SARSA(λ) and Watkins's Q(λ).
* :mod:`~components.objectives.sparse_traces` -- the same accumulating and replacing traces kept only
  where they are non-zero, for linear heads over tile coding (and large Q-tables).
* :mod:`~components.objectives.off_policy_mc` -- off-policy Monte-Carlo prediction and control by ordinary
  or weighted importance sampling, in the book's incremental form (cumulative weights).
* :mod:`~components.objectives.off_policy_td` -- off-policy TD(λ) for action values with the correction
  chosen among importance sampling, tree backup, Retrace and Watkins's Q(λ).
* :mod:`~components.objectives.deep_q` -- deep Q-learning with a target network: (double) DQN, n-step,
  Q(λ) and Retrace targets over replayed slices, for joint and decoupled (DecQN) heads.
"""

from components.objectives.mc_control import MCControlLoss, first_visit_mask, sample_average_weights
from components.objectives.prediction import MCPredictionLoss, TDPredictionLoss, n_step_transitions
from components.objectives.td_control import TD_CONTROL_TARGETS, TDControlLoss
from components.objectives.off_policy_mc import IS_WEIGHTINGS, OffPolicyMCLoss
from components.objectives.off_policy_td import OFF_POLICY_CORRECTIONS, OffPolicyTDLoss
from components.objectives.deep_q import DeepQLoss
from components.objectives.traces import EligibilityTraceUpdater, TrueOnlineTDLambda, control_trace_step
from components.objectives.sparse_traces import SparseTraceUpdater

__all__ = [
    "MCPredictionLoss",
    "TDPredictionLoss",
    "n_step_transitions",
    "MCControlLoss",
    "first_visit_mask",
    "sample_average_weights",
    "TDControlLoss",
    "TD_CONTROL_TARGETS",
    "EligibilityTraceUpdater",
    "TrueOnlineTDLambda",
    "control_trace_step",
    "SparseTraceUpdater",
    "OffPolicyMCLoss",
    "IS_WEIGHTINGS",
    "OffPolicyTDLoss",
    "OFF_POLICY_CORRECTIONS",
    "DeepQLoss",
]
