"""TensorDict modules: Q/V tables, features and linear heads, Q-networks, the ε-greedy actor and its schedules, target policies.

* :class:`QTable` / :class:`VTable` -- lookup tables ``Q(s, a)`` / ``V(s)`` as ``nn.Parameter`` s, one per
  independent run (``batch_shape=[n_runs]``), writing TorchRL's ``action_value`` / ``state_value``.
* :class:`EpsilonGreedyActor` -- reads ``action_value``, writes ``action`` and ``action_log_prob`` (the
  behaviour policy's log-probability), with random tie-breaking and a per-run ε; the distribution itself
  is :func:`components.functional.epsilon_greedy_probabilities`.
* Schedules for ε: :class:`ConstantSchedule`, :class:`LinearSchedule`, :class:`ExponentialSchedule`,
  :class:`GlieSchedule` (ε_k = 1/k), :class:`StateVisitSchedule` (GLIE per state, ε = N0/(N0 + N(s))),
  all subclasses of :class:`EpsilonSchedule`.
* :class:`LinearQ` / :class:`LinearV` -- linear heads over dense features or active-feature indices (tile
  coding), batched over runs; with one-hot features they are the tables.
* Features: :class:`TileCoder`, :class:`TileCoderGroups` (tile coding), :class:`RBFFeatures`,
  :class:`OneHotFeatures`, and :func:`linear_q_network` (``observation → features → LinearQ``).
* :class:`MLPQ` / :class:`DecoupledQ` -- Q-networks for deep Q-learning: an MLP over a discrete action set
  and DecQN's per-dimension head (``Q(s, a) = mean_d Q_d(s, a_d)``), both optionally dueling;
  :class:`RunMLP` -- one MLP per independent run (TorchRL's ``MultiAgentMLP``, the runs leading).
* Policies for policy gradients (:mod:`components.modules.policies`), TorchRL ``ProbabilisticActor`` s writing
  ``action`` and ``action_log_prob``: :func:`softmax_table_policy`, :func:`softmax_linear_policy`,
  :func:`action_feature_softmax_policy`, :func:`mlp_categorical_policy`, :func:`gaussian_policy`; their
  heads (:func:`policy_head`), :func:`policy_probabilities` and :func:`policy_entropy`; :class:`PreferenceFloor`
  (a floor under a softmax's probabilities, as the reference code of S&B Figures 13.1-13.2).
* :class:`TargetPolicy` -- a target policy as data: ``π(·|s)`` (greedy, ε-greedy, softmax or a given table) and
  ``log π(a|s)`` of stored actions, for off-policy corrections.
"""

from components.modules.epsilon_greedy import EpsilonGreedyActor
from components.modules.schedules import (
    ConstantSchedule,
    EpsilonSchedule,
    ExponentialSchedule,
    GlieSchedule,
    LinearSchedule,
    StateVisitSchedule,
)
from components.modules.linear import LinearQ, LinearV
from components.modules.features import (FEATURE_KINDS, TILE_GROUPS, OneHotFeatures, RBFFeatures, TileCoder, TileCoderGroups,
                                         linear_q_network, tile_groups)
from components.modules.q_networks import DecoupledQ, MLPQ, joint_action_value
from components.modules.run_mlp import RunMLP
from components.modules.tables import QTable, VTable
from components.modules.policies import (GAUSSIAN_STDS, ActionFeatureLogits, GaussianHead, action_feature_softmax_policy,
                                         categorical_actor,
                                         gaussian_policy, mlp_categorical_policy, policy_entropy, policy_head,
                                         policy_probabilities, softmax_linear_policy, softmax_table_policy)
from components.modules.preference_floor import PreferenceFloor
from components.modules.target_policy import TARGET_POLICY_FAMILIES, TargetPolicy

__all__ = [
    "QTable",
    "VTable",
    "LinearQ",
    "LinearV",
    "TileCoder",
    "TileCoderGroups",
    "RBFFeatures",
    "OneHotFeatures",
    "FEATURE_KINDS",
    "TILE_GROUPS",
    "tile_groups",
    "linear_q_network",
    "MLPQ",
    "DecoupledQ",
    "joint_action_value",
    "RunMLP",
    "EpsilonGreedyActor",
    "EpsilonSchedule",
    "ConstantSchedule",
    "LinearSchedule",
    "ExponentialSchedule",
    "GlieSchedule",
    "StateVisitSchedule",
    "TargetPolicy",
    "TARGET_POLICY_FAMILIES",
    "categorical_actor",
    "softmax_table_policy",
    "softmax_linear_policy",
    "action_feature_softmax_policy",
    "mlp_categorical_policy",
    "gaussian_policy",
    "ActionFeatureLogits",
    "GaussianHead",
    "GAUSSIAN_STDS",
    "policy_head",
    "policy_probabilities",
    "policy_entropy",
    "PreferenceFloor",
]
