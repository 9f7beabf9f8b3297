"""Deep Q-learning over replayed transitions or slices: DQN, double DQN, n-step, Q(λ) and Retrace, joint or decoupled.

Lecture notes 001 and 004 ("Deep Q-learning"): store transitions in a replay memory, sample
mini-batches, and step ``w`` along the semi-gradient of ``½ (y − Q(s, a; w))²`` with the target ``y``
computed from a copy ``w⁻`` of the weights that is refreshed only now and then (Mnih et al. 2015).
This loss computes ``y`` for every step of a batch of sampled trajectories ``[*B, T]`` (``T = 1`` for
single transitions) with the kit's functional layer, from one of two families:

* ``correction=None`` -- the **n-step Q-learning** return (uncorrected, as in Rainbow and DecQN; n = 1 is
  DQN): ``y_t = r_t + γ r_{t+1} + … + γ^{n−1} r_{t+n−1} + γ^n V̄(s_{t+n})``
  (:func:`~components.functional.n_step_returns`);
* ``correction="retrace"`` (or ``"tree_backup"``, ``"q_lambda"``, ``"is"``) -- the **off-policy λ-return**
  of the greedy target policy (:func:`~components.functional.off_policy.off_policy_lambda_returns`,
  Munos et al. 2016): ``y_t = r_t + γ [V̄(s_{t+1}) + c_{t+1} (y_{t+1} − Q⁻(s_{t+1}, a_{t+1}))]`` with
  ``c = λ min(1, π/μ)`` for Retrace and ``c = λ 1[a greedy]`` for Watkins's Q(λ). ``μ`` is the
  stored ``action_log_prob`` of the ε-greedy behaviour policy.

In both, ``V̄(s) = Q⁻(s, argmax_a Q(s, a))``: the target network evaluates the action the online network
prefers (**double DQN**, van Hasselt et al. 2016), or ``max_a Q⁻(s, a)`` with ``double_dqn=False``.
Returns stop at every ``done`` inside a trajectory, bootstrap at truncation and at the trajectory's end,
never after termination (the functional layer's single rule).

**Joint or decoupled.** With a joint head (:class:`~components.modules.MLPQ`, ``action_value`` ``[*B, T, A]``,
``action`` ``[*B, T]``) these are the textbook targets. With a decoupled head
(:class:`~components.modules.DecoupledQ`, ``[*B, T, D, K]`` and ``[*B, T, D]``) ``Q(s, a) = mean_d Q_d(s,
a_d)``, so the greedy action is the per-dimension argmax and ``V̄(s) = mean_d Q⁻_d(s, argmax_k Q_d(s,
k))``: DecQN's target (Seyde et al. 2023, eq. 4), one scalar ``y`` shared by all dimensions. The
behaviour log-probability of a decoupled action is the sum over its dimensions (each explored
independently), and the greedy π takes it only if every dimension is greedy.

**Why not TorchRL's** :class:`~torchrl.objectives.DQNLoss`? It computes one-step targets only (its
value estimators have no n-step-over-slices, Q(λ) or Retrace return for action values), its
``_select_action_value`` knows no decoupled head, and it writes ``(Q − y)²`` as the priority where
prioritized replay (Schaul et al. 2016) uses ``|δ|``. The mechanics are TorchRL's: this is a
``LossModule`` whose parameters are converted with ``convert_to_functional(create_target_params=True)``,
so ``torchrl.objectives.SoftUpdate`` / ``HardUpdate`` refresh ``w⁻``; it reads the prioritized buffer's
``priority_weight`` as DQNLoss does, and a test checks that its joint one-step targets equal DQNLoss's.

Loss: ``mean_i w_i ℓ(y_i − Q(s_i, a_i))`` over updated steps (``update_mask``, optional), ``ℓ`` the
squared error ``½ δ²`` (``"l2"``) or Huber's (``"smooth_l1"``, DQN's error clipping), ``w_i`` the
importance weights of prioritized replay when present. ``td_error`` ``|δ|`` is written into the input
for the buffer's priorities.
"""

from __future__ import annotations

import dataclasses

import torch
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch.nn import functional as F
from torchrl.objectives import LossModule

from components.checks import check_unit_interval
from components.objectives._inputs import per_step_entry
from components.envs.model import check_discount
from components.functional import n_step_returns
from components.functional.importance import log_importance_ratios
from components.functional.off_policy import TRACE_KINDS, off_policy_lambda_returns, trace_coefficients
from components.modules.q_networks import joint_action_value

__all__ = ["DeepQLoss"]

_LOSS_FUNCTIONS = ("l2", "smooth_l1")


class DeepQLoss(LossModule):
    """``mean w · ℓ(y − Q(s, a))`` with ``y`` the (double) n-step, Q(λ) or Retrace target from a target network.

    Input: a TensorDict ``[*B, T]`` (time last; ``T = 1`` for transitions: ``batch.unsqueeze(-1)``) with
    ``observation``, ``action`` (int ``[*B, T]``, or ``[*B, T, D]`` for a decoupled head),
    ``("next", "observation" | "reward" | "done" | "terminated")``; ``action_log_prob`` for ``"retrace"``
    and ``"is"``; optionally ``update_mask`` ``[*B, T]`` and ``priority_weight`` ``[*B, T]`` (written by
    TorchRL's prioritized samplers).

    Args:
        value_network: a TensorDict module writing ``action_value`` (:class:`~components.modules.MLPQ`,
            :class:`~components.modules.DecoupledQ`, or any module with a ``decoupled`` attribute; without
            one it is taken as joint).
        gamma: discount γ in [0, 1].
        n_steps: n of the uncorrected n-step return (``correction=None``); 1 is DQN.
        correction: ``None`` (n-step returns) or one of ``"retrace"``, ``"q_lambda"``, ``"tree_backup"``,
            ``"is"`` (off-policy λ-return with that trace; then ``n_steps`` must be 1).
        lmbda: λ of the corrected return, in [0, 1].
        double_dqn: the online network picks the bootstrap action, the target network evaluates it.
        delay_value: keep a target copy ``w⁻`` (refresh it with TorchRL's ``SoftUpdate`` / ``HardUpdate``);
            ``False`` bootstraps from the online weights.
        loss_function: ``"l2"`` (``½ δ²``) or ``"smooth_l1"`` (Huber with threshold 1).
    """

    @dataclasses.dataclass
    class _AcceptedKeys:
        """Keys the loss reads and writes (settable with :meth:`set_keys`).

        Attributes:
            observation, action_value, action, action_log_prob: as TorchRL names them.
            reward, done, terminated: under ``"next"``.
            update_mask: which steps to update (optional).
            priority_weight: importance weights of prioritized replay (optional; TorchRL's key).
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
        priority_weight: NestedKey = "priority_weight"
        priority: NestedKey = "td_error"

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys
    # convert_to_functional() expects these names declared on the class, as TorchRL's losses do
    value_network: TensorDictModuleBase
    value_network_params: TensorDictParams
    target_value_network_params: TensorDictParams

    def __init__(self, value_network, *, gamma: float = 0.99, n_steps: int = 1, correction: str | None = None,
                 lmbda: float = 0.95, double_dqn: bool = True, delay_value: bool = True,
                 loss_function: str = "l2"):
        super().__init__()
        if correction is not None and correction not in TRACE_KINDS:
            raise ValueError(f"correction must be None (n-step returns) or one of "
                             f"{', '.join(map(repr, TRACE_KINDS))}, got {correction!r}")
        if isinstance(n_steps, bool) or not isinstance(n_steps, int) or n_steps < 1:
            raise ValueError(f"n_steps must be a positive integer, got {n_steps!r}")
        if correction is not None and n_steps != 1:
            raise ValueError(f"n_steps={n_steps} and correction={correction!r} exclude each other: a corrected "
                             f"λ-return already looks ahead to the end of the sampled trajectory; set n_steps=1")
        if loss_function not in _LOSS_FUNCTIONS:
            raise ValueError(f"loss_function must be one of {', '.join(map(repr, _LOSS_FUNCTIONS))}, "
                             f"got {loss_function!r}")
        self.gamma = check_discount(gamma)
        self.n_steps, self.correction = n_steps, correction
        self.lmbda = check_unit_interval(lmbda, "lmbda")
        self.double_dqn, self.delay_value = bool(double_dqn), bool(delay_value)
        self.loss_function = loss_function
        self.decoupled = bool(getattr(value_network, "decoupled", False))
        self.convert_to_functional(value_network, "value_network", create_target_params=self.delay_value)

    # ------------------------------------------------------------------ network calls
    def _q(self, observation: torch.Tensor, batch_size, params) -> torch.Tensor:
        inputs = TensorDict({self.tensor_keys.observation: observation}, batch_size=batch_size)
        with params.to_module(self.value_network):
            return self.value_network(inputs).get(self.tensor_keys.action_value)

    def _target_params(self):
        return self.target_value_network_params if self.delay_value else self.value_network_params.data

    def _greedy(self, q_values: torch.Tensor) -> torch.Tensor:
        """Greedy action: the argmax over the last axis (per dimension for a decoupled head)."""
        return q_values.argmax(-1)

    def _per_step(self, tensordict: TensorDictBase, key: NestedKey) -> torch.Tensor:
        return per_step_entry(tensordict, key, "DeepQLoss")

    def _action(self, tensordict: TensorDictBase) -> torch.Tensor:
        action = tensordict.get(self.tensor_keys.action, None)
        if action is None:
            raise KeyError(f"DeepQLoss needs {self.tensor_keys.action!r} in the input")
        if not self.decoupled and action.shape != tensordict.batch_size:
            action = self._per_step(tensordict, self.tensor_keys.action)
        return action.long()

    # ------------------------------------------------------------------ targets
    def targets(self, tensordict: TensorDictBase) -> torch.Tensor:
        """The targets ``y`` ``[*B, T]`` (no gradient)."""
        keys = self.tensor_keys
        batch_size = tensordict.batch_size
        with torch.no_grad():
            next_observation = tensordict.get(("next", keys.observation))
            next_q_target = self._q(next_observation, batch_size, self._target_params())
            if self.double_dqn:
                next_q_online = self._q(next_observation, batch_size, self.value_network_params.data)
            else:
                next_q_online = next_q_target
            next_value = joint_action_value(next_q_target, self._greedy(next_q_online), decoupled=self.decoupled)
            rewards = self._per_step(tensordict, keys.reward).to(next_value.dtype)
            terminated = self._per_step(tensordict, keys.terminated).bool()
            done = self._per_step(tensordict, keys.done).bool()
            if self.correction is None:
                return n_step_returns(rewards, next_value, terminated, done, self.gamma, self.n_steps)
            return self._corrected_returns(tensordict, rewards, next_value, terminated, done)

    def _corrected_returns(self, tensordict, rewards, next_value, terminated, done) -> torch.Tensor:
        keys = self.tensor_keys
        batch_size = tensordict.batch_size
        observation = tensordict.get(keys.observation)
        action = self._action(tensordict)
        q_target = self._q(observation, batch_size, self._target_params())
        q_online = self._q(observation, batch_size, self.value_network_params.data) if self.double_dqn else q_target
        taken_target = joint_action_value(q_target, action, decoupled=self.decoupled)  # Q⁻(s_t, a_t)
        greedy = self._greedy(q_online) == action  # the greedy π takes a_t (every dimension of it)
        if self.decoupled:
            greedy = greedy.all(-1)
        if self.correction in ("is", "retrace"):
            behaviour = tensordict.get(keys.action_log_prob, None)
            if behaviour is None:
                raise KeyError(f"correction={self.correction!r} needs the behaviour log-probability "
                               f"{keys.action_log_prob!r} in the input (written by EpsilonGreedyActor)")
            if self.decoupled and behaviour.shape == action.shape:
                behaviour = behaviour.sum(-1)  # dimensions explored independently: μ(a|s) = Π_d μ_d(a_d|s)
            behaviour = behaviour.reshape(batch_size).to(rewards.dtype)
            target_log = torch.where(greedy, 0.0, float("-inf")).to(rewards.dtype)
            coefficients = trace_coefficients(self.correction, self.lmbda,
                                              log_ratios=log_importance_ratios(target_log, behaviour))
        else:
            coefficients = trace_coefficients(self.correction, self.lmbda, target_probs=greedy.to(rewards.dtype))
        return off_policy_lambda_returns(rewards, taken_target, next_value, coefficients, terminated, done,
                                         self.gamma)

    # ------------------------------------------------------------------ loss
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        keys = self.tensor_keys
        if tensordict.batch_dims < 1:
            raise ValueError("DeepQLoss needs a time dimension last: pass batch.unsqueeze(-1) for transitions")
        action = self._action(tensordict)
        q_values = self._q(tensordict.get(keys.observation), tensordict.batch_size, self.value_network_params)
        chosen = joint_action_value(q_values, action, decoupled=self.decoupled)
        target = self.targets(tensordict).to(chosen.dtype)
        error = target - chosen
        if self.loss_function == "l2":
            per_step = 0.5 * error.pow(2)
        else:
            per_step = F.smooth_l1_loss(chosen, target, reduction="none")
        weight = torch.ones_like(per_step)
        mask = tensordict.get(keys.update_mask, None)
        if mask is not None:
            mask = self._per_step(tensordict, keys.update_mask).bool()
            weight = weight * mask
        if keys.priority_weight in tensordict.keys(True):
            weight = weight * self._per_step(tensordict, keys.priority_weight).to(weight.dtype)
        n_updated = mask.sum().clamp_min(1) if mask is not None else max(per_step.numel(), 1)
        loss = (weight * per_step).sum() / n_updated
        td_error = error.detach()
        if mask is not None:
            td_error = torch.where(mask, td_error, torch.zeros_like(td_error))
        tensordict.set(keys.priority, td_error.abs())
        return TensorDict({"loss": loss, "td_error": td_error}, batch_size=[])
