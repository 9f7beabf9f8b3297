"""TD control: SARSA, Expected SARSA and Q-learning, one-step or n-step, as one TorchRL loss.

The three algorithms of lecture notes 000 and 002 differ only in the value they bootstrap from at the
next state ``s'`` (Sutton & Barto §6.4-6.6, §7.2):

==================  ===========================================  ==========================
target              bootstrap value of ``s'``                    policy learned about
==================  ===========================================  ==========================
``sarsa``           ``Q(s', a')``, ``a'`` the action taken next  the behaviour policy
``expected_sarsa``  ``Σ_a π(a|s') Q(s', a)``                     any target policy π
``q_learning``      ``max_a Q(s', a)``                           the greedy policy
==================  ===========================================  ==========================

and the update of all three is the lecture's ``Q(s, a) ← Q(s, a) + α [target − Q(s, a)]``, which is one
gradient step of ``½ (target − Q(s, a))²`` with step size α (the target is held fixed: semi-gradient).
So the same loss trains a :class:`~components.modules.QTable`, a linear head or a network; with a
table batched over independent runs the loss *sums* over runs, so each run gets exactly its own update.

TorchRL's ``DQNLoss`` covers only the Q-learning target over replayed transitions with a target
network; it has no SARSA or Expected SARSA target and no per-step n-step return from the current
estimate, which is why this loss exists.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.objectives import LossModule

from components.functional import expected_values, n_step_returns, td_targets
from components.envs.model import check_discount

__all__ = ["TDControlLoss", "TD_CONTROL_TARGETS"]

TD_CONTROL_TARGETS = ("sarsa", "expected_sarsa", "q_learning")


class TDControlLoss(LossModule):
    """``½ Σ (G − Q(s_t, a_t))²`` with ``G`` the SARSA, Expected SARSA or Q-learning (n-step) target.

    Input: a TensorDict of transitions with a time dimension last, ``[*B, T]`` (``T = 1`` for one
    online step; the last ``n`` steps of an :class:`~components.data.NStepWindow` for n-step methods),
    with TorchRL's keys: ``observation``, ``action``, ``("next", "observation")``,
    ``("next", "reward")``, ``("next", "done")``, ``("next", "terminated")``; for SARSA also
    ``("next", "action")`` (the action chosen in ``s'``); optionally an ``update_mask`` ``[*B, T]``
    selecting the steps to update (the others only provide rewards for n-step returns).

    With ``n_steps = n`` the target is the n-step return (§7.1-7.2, lecture 000 "n-step Sarsa")
    ``G_{t:t+n} = r_t + γ r_{t+1} + … + γ^{n−1} r_{t+n−1} + γ^n b(s_{t+n})`` with ``b`` the bootstrap above,
    cut at the end of an episode (no bootstrap after termination, bootstrap at truncation).

    Args:
        value_network: a TensorDict module reading ``observation`` and writing ``action_value``
            ``[..., A]`` (e.g. :class:`~components.modules.QTable`).
        target: ``"sarsa"``, ``"expected_sarsa"`` or ``"q_learning"``.
        gamma: discount factor in [0, 1].
        n_steps: n of the n-step return (1 = one-step TD).
        target_policy: for Expected SARSA, a function from action values ``[..., A]`` to target-policy
            probabilities ``[..., A]`` (e.g. ``lambda q: epsilon_greedy_probabilities(q, actor.epsilon)``).
            Used when the input has no ``("next", "action_probs")``.
        reduction: ``"sum"`` (default: each run's update is the lecture's) or ``"mean"``.

    Output: a TensorDict with ``loss_td`` (to backpropagate) and ``td_error`` ``[*B, T]``
    (``G − Q(s_t, a_t)``, detached, 0 where not updated). ``td_error`` is also written into the input
    (TorchRL's priority key), for prioritized replay and for trace updaters.
    """

    @dataclasses.dataclass
    class _AcceptedKeys:
        """Keys the loss reads (all settable with :meth:`set_keys`).

        Attributes:
            observation: the state, read by the value network.
            action_value: where the value network writes ``Q(s, ·)``.
            action: the action taken.
            next_action: the action chosen in ``s'`` (SARSA only).
            next_action_probs: target-policy probabilities at ``s'`` (Expected SARSA, optional).
            reward, done, terminated: under ``"next"``, as TorchRL writes them.
            update_mask: which steps to update (optional).
            priority: where ``|td_error|`` is written.
        """

        observation: NestedKey = "observation"
        action_value: NestedKey = "action_value"
        action: NestedKey = "action"
        next_action: NestedKey = ("next", "action")
        next_action_probs: NestedKey = ("next", "action_probs")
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
        *,
        target: str = "q_learning",
        gamma: float = 1.0,
        n_steps: int = 1,
        target_policy: Callable[[torch.Tensor], torch.Tensor] | None = None,
        reduction: str = "sum",
    ):
        super().__init__()
        if target not in TD_CONTROL_TARGETS:
            raise ValueError(f"target must be one of {TD_CONTROL_TARGETS}, got {target!r}")
        if int(n_steps) != n_steps or n_steps < 1:
            raise ValueError(f"n_steps must be a positive integer, got {n_steps!r}")
        if reduction not in ("sum", "mean"):
            raise ValueError(f"reduction must be 'sum' or 'mean', got {reduction!r}")
        self.value_network = value_network
        self.target = target
        self.gamma = check_discount(gamma)
        self.n_steps = int(n_steps)
        self.target_policy = target_policy
        self.reduction = reduction

    @property
    def needs_next_action(self) -> bool:
        """SARSA bootstraps from the action actually chosen next, so it must be chosen before the update."""
        return self.target == "sarsa"

    def _action_values(self, observation: torch.Tensor, batch_size) -> torch.Tensor:
        keys = self.tensor_keys
        inputs = TensorDict({keys.observation: observation}, batch_size=batch_size)
        return self.value_network(inputs).get(keys.action_value)

    def bootstrap_values(self, tensordict: TensorDictBase) -> torch.Tensor:
        """``b(s_{t+1})`` of every step ``[*B, T]``: ``Q(s', a')``, ``Σ π Q(s', ·)`` or ``max Q(s', ·)``."""
        keys = self.tensor_keys
        with torch.no_grad():
            next_q = self._action_values(tensordict.get(("next", keys.observation)), tensordict.batch_size)
            if self.target == "sarsa":
                next_action = tensordict.get(keys.next_action, None)
                if next_action is None:
                    raise KeyError(f"SARSA needs the next action under {keys.next_action!r}")
                return next_q.gather(-1, next_action.long().unsqueeze(-1)).squeeze(-1)
            if self.target == "q_learning":
                return next_q.amax(-1)
            probabilities = tensordict.get(keys.next_action_probs, None)
            if probabilities is None:
                if self.target_policy is None:
                    raise KeyError(
                        f"Expected SARSA needs target-policy probabilities: give target_policy= or write "
                        f"{keys.next_action_probs!r}"
                    )
                probabilities = self.target_policy(next_q)
            return expected_values(next_q, probabilities)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        keys = self.tensor_keys
        if tensordict.batch_dims < 1:
            raise ValueError("TDControlLoss needs a time dimension last: pass tensordict.unsqueeze(-1) for one step")
        q_values = self._action_values(tensordict.get(keys.observation), tensordict.batch_size)
        action = tensordict.get(keys.action).long()
        q_taken = q_values.gather(-1, action.unsqueeze(-1)).squeeze(-1)

        rewards = tensordict.get(keys.reward).reshape(tensordict.batch_size).to(q_taken.dtype)
        terminated = tensordict.get(keys.terminated).reshape(tensordict.batch_size)
        done = tensordict.get(keys.done).reshape(tensordict.batch_size)
        bootstrap = self.bootstrap_values(tensordict).to(q_taken.dtype)
        if self.n_steps == 1:
            target = td_targets(rewards, bootstrap, terminated, self.gamma)
        else:
            target = n_step_returns(rewards, bootstrap, terminated, done, self.gamma, self.n_steps)

        error = target.detach() - q_taken
        mask = tensordict.get(keys.update_mask, None)
        squared = 0.5 * error.pow(2)
        if mask is not None:
            mask = mask.reshape(tensordict.batch_size).bool()
            squared = torch.where(mask, squared, torch.zeros_like(squared))
            error = torch.where(mask, error, torch.zeros_like(error))
        if self.reduction == "sum":
            loss = squared.sum()
        else:
            loss = squared.sum() / (mask.sum().clamp_min(1) if mask is not None else squared.numel())
        td_error = error.detach()
        tensordict.set(keys.priority, td_error.abs())
        return TensorDict({"loss_td": loss, "td_error": td_error}, batch_size=[])
