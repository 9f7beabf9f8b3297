"""Off-policy TD(λ) for action values: importance sampling, Tree-Backup, Retrace or Watkins's Q(λ), as one loss.

The data comes from a behaviour policy μ (which stored ``log μ(a_t|s_t)`` as ``action_log_prob``); the
values learned are those of a target policy π (a :class:`~components.modules.TargetPolicy`). Every
step's target is the general off-policy λ-return (Munos et al. 2016; Sutton & Barto, 2nd ed., §12.9-12.10;
:func:`~components.functional.off_policy.off_policy_lambda_returns`)

    ``G_t = r_t + γ (1 − terminated_t) [ Σ_a π(a|s_{t+1}) Q(s_{t+1}, a) + c_{t+1} (G_{t+1} − Q(s_{t+1}, a_{t+1})) ]``

with the trace coefficient ``c`` of the chosen correction (:func:`~components.functional.off_policy.trace_coefficients`):
``"is"`` ``λρ``, ``"tree_backup"`` ``λπ(a|s)``, ``"retrace"`` ``λ min(1, ρ)``, ``"q_lambda"`` ``λ 1[a greedy]``.
The update is the lectures' ``Q(s_t, a_t) ← Q(s_t, a_t) + α (G_t − Q(s_t, a_t))`` for every step at once
(the offline λ-return algorithm of S&B §12.1 for action values): one gradient step of
``Σ_t ½ (G_t − Q(s_t, a_t))²`` with the targets held fixed (semi-gradient). With λ = 0 every correction
is the one-step Expected SARSA target (lecture note 000 "Q-Learning" with π greedy), i.e.
:class:`~components.objectives.TDControlLoss` with ``target="expected_sarsa"``.

TorchRL's ``DQNLoss`` is one-step Q-learning only and none of its value estimators (TD(0), TD(1),
TD(λ), GAE, V-trace) computes an off-policy λ-return for action values, hence this loss.
"""

from __future__ import annotations

import dataclasses

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.objectives import LossModule

from components.checks import check_unit_interval
from components.objectives._inputs import per_step_entry
from components.envs.model import check_discount
from components.functional import expected_values
from components.functional.importance import log_importance_ratios, log_probabilities_of_actions
from components.functional.off_policy import TRACE_KINDS, off_policy_lambda_returns, trace_coefficients
from components.modules.target_policy import TargetPolicy

__all__ = ["OffPolicyTDLoss", "OFF_POLICY_CORRECTIONS"]

OFF_POLICY_CORRECTIONS = TRACE_KINDS  # ("is", "tree_backup", "retrace", "q_lambda")


class OffPolicyTDLoss(LossModule):
    """``½ Σ_t (G_t − Q(s_t, a_t))²`` with ``G`` the off-policy λ-return of the chosen ``correction``.

    Input: a trajectory TensorDict ``[*B, T]`` (time last; ``*B`` independent runs or parallel envs) with
    TorchRL's keys ``observation``, ``action`` (integer indices), ``action_log_prob`` (``log μ(a_t|s_t)``
    of the behaviour policy; read only by ``"is"`` and ``"retrace"``), ``("next", "observation")``,
    ``("next", "reward")``, ``("next", "done")``, ``("next", "terminated")``; optionally ``update_mask``
    ``[*B, T]`` selecting the steps to update (the others still provide rewards and traces). Episodes may
    be concatenated along time: returns stop at every ``done``, bootstrap from ``V̄`` at truncations and at
    the trajectory's end, not at terminations.

    Computed: ``Q(s_t, ·)`` and ``Q(s_{t+1}, ·)`` with ``value_network`` (any TensorDict module writing
    ``action_value``: a :class:`~components.modules.QTable`, a linear head, an MLP); ``π(·|s_t)``,
    ``π(·|s_{t+1})`` with ``target_policy`` from those values (detached) or from the states for a table
    policy; ``ρ_t = π(a_t|s_t) / μ(a_t|s_t)`` in log space
    (:func:`~components.functional.importance.log_importance_ratios`: ``μ = 0`` where ``π > 0`` raises
    ``ValueError`` naming the index, it is never divided by); ``c_t``; and the λ-returns, all under
    ``no_grad``. Only ``Q(s_t, a_t)`` carries a gradient.

    Args:
        value_network: a TensorDict module reading ``observation`` and writing ``action_value`` ``[..., A]``.
        target_policy: the :class:`~components.modules.TargetPolicy` π whose values are learned (for
            Q-learning-style control, ``TargetPolicy("greedy")``).
        correction: ``"is"``, ``"tree_backup"``, ``"retrace"`` (default) or ``"q_lambda"``. ``"q_lambda"``
            (Watkins's Q(λ): cut the trace at the first action π does not take) needs a deterministic
            target policy (``"greedy"``, ``ε = 0``, or a 0/1 table); otherwise it would never cut.
        gamma: discount γ in [0, 1].
        lmbda: λ in [0, 1] (0: one-step Expected SARSA; Munos et al. use λ = 1 for Retrace).
        reduction: ``"sum"`` (default: each run's update is the lecture's) or ``"mean"`` (over updated steps).

    Output: a TensorDict with ``loss_td`` (scalar, to backpropagate) and ``td_error`` ``[*B, T]``
    (``G_t − Q(s_t, a_t)``, detached, 0 where not updated). ``|td_error|`` is also written into the input
    under TorchRL's priority key ``"td_error"``, for prioritized replay.
    """

    @dataclasses.dataclass
    class _AcceptedKeys:
        """Keys the loss reads (all settable with :meth:`set_keys`).

        Attributes:
            observation: the state, read by the value network (and by a table target policy); also read
                under ``"next"``.
            action_value: where the value network writes ``Q(s, ·)``.
            action: the action taken (integer index).
            action_log_prob: ``log μ(a_t|s_t)`` of the behaviour policy (``"is"`` and ``"retrace"``).
            reward, done, terminated: under ``"next"``, as TorchRL writes them.
            update_mask: which steps to update (optional).
            priority: where ``|td_error|`` is written.
        """

        observation: NestedKey = "observation"
        action_value: NestedKey = "action_value"
        action: NestedKey = "action"
        action_log_prob: NestedKey = "action_log_prob"
        reward: NestedKey = ("next", "reward")
        done: NestedKey = ("next", "done")
        terminated: NestedKey = ("next", "terminated")
        update_mask: NestedKey = "update_mask"
        priority: NestedKey = "td_error"

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys

    def __init__(
        self,
        value_network,
        target_policy: TargetPolicy,
        *,
        correction: str = "retrace",
        gamma: float = 1.0,
        lmbda: float = 1.0,
        reduction: str = "sum",
    ):
        super().__init__()
        if correction not in OFF_POLICY_CORRECTIONS:
            raise ValueError(f"correction must be one of {', '.join(map(repr, OFF_POLICY_CORRECTIONS))}, "
                             f"got {correction!r}")
        if not isinstance(target_policy, TargetPolicy):
            raise ValueError(f"target_policy must be a components.modules.TargetPolicy (e.g. TargetPolicy('greedy')), "
                             f"got {type(target_policy).__name__}")
        if correction == "q_lambda" and not target_policy.is_deterministic:
            raise ValueError(
                f"correction='q_lambda' is Watkins's Q(λ): it cuts the trace at the first action the target policy "
                f"does not take, so it needs a deterministic target policy (kind 'greedy', 'epsilon_greedy' with "
                f"ε = 0, or a 0/1 table), got kind {target_policy.kind!r}; for a stochastic π use 'retrace' or "
                f"'tree_backup'"
            )
        if reduction not in ("sum", "mean"):
            raise ValueError(f"reduction must be 'sum' or 'mean', got {reduction!r}")
        self.value_network = value_network
        self.target_policy = target_policy
        self.correction = correction
        self.gamma = check_discount(gamma)
        self.lmbda = check_unit_interval(lmbda, "lmbda")
        self.reduction = reduction

    @property
    def needs_behaviour_log_prob(self) -> bool:
        """Importance sampling and Retrace use ``ρ = π/μ``; Tree-Backup and Q(λ) need no μ at all."""
        return self.correction in ("is", "retrace")

    def _action_values(self, observation: torch.Tensor, batch_size) -> torch.Tensor:
        keys = self.tensor_keys
        inputs = TensorDict({keys.observation: observation}, batch_size=batch_size)
        return self.value_network(inputs).get(keys.action_value)

    def _per_step(self, tensordict: TensorDictBase, key: NestedKey) -> torch.Tensor:
        return per_step_entry(tensordict, key, "OffPolicyTDLoss")

    def returns(self, tensordict: TensorDictBase) -> torch.Tensor:
        """The targets ``G_t`` ``[*B, T]`` (no gradient), for inspection and tests."""
        with torch.no_grad():
            q_values = self._action_values(tensordict.get(self.tensor_keys.observation), tensordict.batch_size)
            return self._returns(tensordict, q_values)

    def _returns(self, tensordict: TensorDictBase, q_values: torch.Tensor) -> torch.Tensor:
        keys = self.tensor_keys
        batch_size = tensordict.batch_size
        observation = tensordict.get(keys.observation)
        next_observation = tensordict.get(("next", keys.observation))
        action = self._per_step(tensordict, keys.action).long()
        q_values = q_values.detach()
        next_q_values = self._action_values(next_observation, batch_size).detach()

        target_probs = self.target_policy.probabilities(q_values, observation)            # π(·|s_t)
        next_target_probs = self.target_policy.probabilities(next_q_values, next_observation)  # π(·|s_{t+1})
        target_log_probs = log_probabilities_of_actions(target_probs, action)             # log π(a_t|s_t)
        if self.needs_behaviour_log_prob:
            behaviour_log_probs = self._per_step(tensordict, keys.action_log_prob)
            log_ratios = log_importance_ratios(target_log_probs, behaviour_log_probs)  # raises on μ = 0 < π
            coefficients = trace_coefficients(self.correction, self.lmbda, log_ratios=log_ratios)
        else:
            coefficients = trace_coefficients(self.correction, self.lmbda, target_probs=target_log_probs.exp())

        rewards = self._per_step(tensordict, keys.reward).to(q_values.dtype)
        terminated = self._per_step(tensordict, keys.terminated)
        done = self._per_step(tensordict, keys.done)
        q_taken = q_values.gather(-1, action.unsqueeze(-1)).squeeze(-1)
        next_expected = expected_values(next_q_values, next_target_probs.to(next_q_values.dtype))
        return off_policy_lambda_returns(rewards, q_taken, next_expected, coefficients.to(q_values.dtype),
                                         terminated, done, self.gamma)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        keys = self.tensor_keys
        if tensordict.batch_dims < 1:
            raise ValueError("OffPolicyTDLoss needs a time dimension last: pass tensordict.unsqueeze(-1) for one step")
        q_values = self._action_values(tensordict.get(keys.observation), tensordict.batch_size)
        action = self._per_step(tensordict, keys.action).long()
        q_taken = q_values.gather(-1, action.unsqueeze(-1)).squeeze(-1)
        with torch.no_grad():
            target = self._returns(tensordict, q_values)

        error = target - q_taken
        squared = 0.5 * error.pow(2)
        mask = tensordict.get(keys.update_mask, None)
        if mask is not None:
            mask = mask.reshape(tensordict.batch_size).bool()
            squared = torch.where(mask, squared, torch.zeros_like(squared))
            error = torch.where(mask, error, torch.zeros_like(error))
        if self.reduction == "sum":
            loss = squared.sum()
        else:
            loss = squared.sum() / (mask.sum().clamp_min(1) if mask is not None else max(squared.numel(), 1))
        td_error = error.detach()
        tensordict.set(keys.priority, td_error.abs())
        return TensorDict({"loss_td": loss, "td_error": td_error}, batch_size=[])
