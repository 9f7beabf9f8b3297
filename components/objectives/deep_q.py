"""Deep Q-learning over replayed transitions or slices: DQN, double DQN, n-step, Q(λ) and Retrace, joint or decoupled.

Lecture notes 001 and 004 ("Deep Q-learning"): store transitions in a replay memory, sample
mini-batches, and step ``w`` along the semi-gradient of ``½ (y − Q(s, a; w))²`` with the target ``y``
computed from a copy ``w⁻`` of the weights that is refreshed only now and then (Mnih et al. 2015).
:class:`DeepQLoss` is :class:`~components.objectives.ActionValueLoss` with the settings of that lecture:
the Q-learning bootstrap, a target copy ``w⁻`` (refreshed by TorchRL's ``SoftUpdate`` / ``HardUpdate``),
double Q and the mean over a mini-batch ``[*B, T]`` (``T = 1`` for transitions). Its target ``y`` is one of

* ``correction=None`` -- the **n-step Q-learning** return (uncorrected, as in Rainbow and DecQN; n = 1 is
  DQN): ``y_t = r_t + γ r_{t+1} + … + γ^{n−1} r_{t+n−1} + γ^n V̄(s_{t+n})``;
* ``correction="retrace"`` (or ``"tree_backup"``, ``"q_lambda"``, ``"is"``) -- the **off-policy λ-return**
  of the greedy target policy (Munos et al. 2016): ``y_t = r_t + γ [V̄(s_{t+1}) + c_{t+1} (y_{t+1} −
  Q⁻(s_{t+1}, a_{t+1}))]`` with ``c = λ min(1, π/μ)`` for Retrace and ``c = λ 1[a greedy]`` for Watkins's
  Q(λ); ``μ`` is the stored ``action_log_prob`` of the ε-greedy behaviour policy,

with ``V̄(s) = Q⁻(s, argmax_a Q(s, a))``: the target network evaluates the action the online network
prefers (**double DQN**, van Hasselt et al. 2016), or ``max_a Q⁻(s, a)`` with ``double=False``. With a
decoupled head (:class:`~components.modules.DecoupledQ`) ``Q(s, a) = mean_d Q_d(s, a_d)`` and ``V̄`` is
DecQN's target (Seyde et al. 2023, eq. 4). Loss: ``mean_i w_i ℓ(y_i − Q(s_i, a_i))`` over updated steps,
``ℓ`` ``½ δ²`` or Huber's (``"smooth_l1"``, DQN's error clipping), ``w_i`` the importance weights of
prioritized replay (``priority_weight``) when present; ``|δ|`` is written as the buffer's priority.
"""

from __future__ import annotations

from components.objectives.action_value import ActionValueLoss

__all__ = ["DeepQLoss"]


class DeepQLoss(ActionValueLoss):
    """:class:`~components.objectives.ActionValueLoss` with deep Q-learning's defaults: ``bootstrap="q_learning"``,
    a target network (``delay_value=True``), ``double=True``, ``reduction="mean"``, γ = 0.99, λ = 0.95.

    Args:
        value_network: a TensorDict module writing ``action_value`` (:class:`~components.modules.MLPQ`,
            :class:`~components.modules.DecoupledQ`, or any module with a ``decoupled`` attribute).
        gamma, n_steps, correction, lmbda, double, delay_value, loss_function, reduction: as for
            :class:`~components.objectives.ActionValueLoss`, with the defaults above.

    Output: ``loss_td`` and ``td_error``, as every action-value loss.
    """

    def __init__(self, value_network, *, gamma: float = 0.99, n_steps: int = 1, correction: str | None = None,
                 lmbda: float = 0.95, double: bool = True, delay_value: bool = True, loss_function: str = "l2",
                 reduction: str = "mean"):
        super().__init__(value_network, bootstrap="q_learning", gamma=gamma, n_steps=n_steps, correction=correction,
                         lmbda=lmbda, double=double, delay_value=delay_value, loss_function=loss_function,
                         reduction=reduction)
