"""One loss for action values: SARSA, Expected SARSA, Q-learning and double Q, one-step, n-step or an off-policy λ-return.

Every action-value method of the lectures (notes 000, 001, 002, 004) updates
``Q(s_t, a_t) ← Q(s_t, a_t) + α [G_t − Q(s_t, a_t)]``, which is one gradient step of
``½ (G_t − Q(s_t, a_t))²`` with step size α and the target ``G_t`` held fixed (semi-gradient). So the same
loss trains a :class:`~components.modules.QTable`, a :class:`~components.modules.LinearQ` over features and
a network (:class:`~components.modules.MLPQ`, :class:`~components.modules.DecoupledQ`). The methods differ
in two plug-ins.

**The bootstrap** ``b(s')``, the value of the next state (Sutton & Barto, 2nd ed., §6.4-6.6):

==================  ===========================================  ==========================
``bootstrap``       ``b(s')``                                    policy learned about
==================  ===========================================  ==========================
``sarsa``           ``Q(s', a')``, ``a'`` the action taken next  the behaviour policy
``expected_sarsa``  ``Σ_a π(a|s') Q(s', a)``                     a target policy π (data)
``q_learning``      ``max_a Q(s', a)``                           the greedy policy
==================  ===========================================  ==========================

With ``double=True`` and a target network the online network picks and the target network evaluates:
``Q⁻(s', argmax_a Q(s', a))`` for Q-learning (double DQN, van Hasselt et al. 2016; double Q-learning,
S&B §6.7), ``Σ_a π_Q(a|s') Q⁻(s', a)`` with π computed from the online values for Expected SARSA.

**The return estimator** built on ``b``:

* one step (§6.4-6.6): ``G_t = r_t + γ (1 − terminated_t) b(s_{t+1})``
  (:func:`~components.functional.td_targets`);
* ``n_steps = n`` (§7.1-7.2): ``G_{t:t+n} = r_t + γ r_{t+1} + … + γ^{n−1} r_{t+n−1} + γ^n b(s_{t+n})``
  (:func:`~components.functional.n_step_returns`);
* ``correction=`` (§12.9-12.10; Munos et al. 2016): the off-policy λ-return
  ``G_t = r_t + γ (1 − terminated_t) [b(s_{t+1}) + c_{t+1} (G_{t+1} − Q(s_{t+1}, a_{t+1}))]``
  (:func:`~components.functional.off_policy.off_policy_lambda_returns`) with the trace coefficient of the
  correction (:func:`~components.functional.off_policy.trace_coefficients`): ``"is"`` ``λρ``,
  ``"tree_backup"`` ``λπ(a|s)``, ``"retrace"`` ``λ min(1, ρ)``, ``"q_lambda"`` ``λ 1[π(a|s) > 0]``
  (Watkins's Q(λ) with the greedy π), ``ρ = π(a|s) / μ(a|s)`` from the stored ``action_log_prob`` of the
  behaviour policy μ. The bootstrap is then ``expected_sarsa`` (π a :class:`~components.modules.TargetPolicy`
  or probabilities in the input) or ``q_learning`` (π the deterministic greedy policy: ``π(a|s) = 1`` for
  the action ``argmax`` picks, the first of tied maxima; ``TargetPolicy("greedy")`` shares ties instead).
  With λ = 0 every correction is the one-step target.

Every return stops at a ``done``, bootstraps at a truncation and at the trajectory's end, never after a
termination (the functional layer's one rule).

**Options.** A target network ``w⁻`` (``delay_value=True``: TorchRL's
``convert_to_functional(create_target_params=True)``, refreshed by ``torchrl.objectives.SoftUpdate`` /
``HardUpdate``; Mnih et al. 2015); the distance ``ℓ`` (``"l2"`` ``½ δ²`` or ``"smooth_l1"`` Huber);
the reduction (``"sum"`` over runs and steps: each independent run of a batched table gets exactly the
lecture's update; ``"mean"`` over the updated steps: mini-batches); an ``update_mask``; the importance
weights ``priority_weight`` of prioritized replay (Schaul et al. 2016), and ``|δ|`` written as the priority.

**Joint or decoupled heads.** A joint head writes ``action_value`` ``[*B, T, A]`` for ``action``
``[*B, T]``; a decoupled one (``decoupled = True``, DecQN, Seyde et al. 2023) ``[*B, T, D, K]`` for
``[*B, T, D]``, with ``Q(s, a) = mean_d Q_d(s, a_d)`` (:func:`~components.modules.q_networks.joint_action_value`),
a per-dimension greedy action and π, and ``μ(a|s) = Π_d μ_d(a_d|s)``.

TorchRL's ``DQNLoss`` computes only the one-step greedy target of a joint head; this loss keeps its
mechanics (``convert_to_functional``, target updaters, ``priority_weight``), and a test checks that its
joint one-step targets equal DQNLoss's.
"""

from __future__ import annotations

import copy
import dataclasses

import torch
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch.nn import functional as F
from torchrl.objectives import LossModule

from components.checks import check_choice, check_count, check_discount, check_unit_interval
from components.functional import expected_values, n_step_returns, td_targets
from components.functional.importance import log_importance_ratios, log_probabilities_of_actions
from components.functional.off_policy import CORRECTIONS, off_policy_lambda_returns, trace_coefficients
from components.modules.q_networks import joint_action_value
from components.modules.target_policy import TargetPolicy
from components.objectives._inputs import per_step_entry

__all__ = ["ActionValueLoss", "BOOTSTRAPS", "CORRECTIONS", "LOSS_FUNCTIONS", "REDUCTIONS"]

BOOTSTRAPS = ("sarsa", "expected_sarsa", "q_learning")
"""The values of ``bootstrap=``: what the target takes as the value of the next state."""
LOSS_FUNCTIONS = ("l2", "smooth_l1")
"""The values of ``loss_function=``: ``½ δ²`` or Huber's ``½ δ²`` for ``|δ| < 1``, ``|δ| − ½`` beyond."""
REDUCTIONS = ("sum", "mean")
"""The values of ``reduction=``: the sum over runs and steps (exact tabular steps) or the mean over updated steps."""


class ActionValueLoss(LossModule):
    """``Σ_t w_t ℓ(G_t − Q(s_t, a_t))`` (or its mean), ``G`` the target of the chosen bootstrap and return.

    Input: a TensorDict ``[*B, T]`` with time last (``T = 1`` for one online step or for replayed
    transitions: ``td.unsqueeze(-1)``; the last ``n`` steps of an :class:`~components.data.NStepWindow` for
    n-step returns; trajectories or replayed slices for λ-returns) with TorchRL's keys ``observation``,
    ``action`` (int ``[*B, T]``, or ``[*B, T, D]`` for a decoupled head), ``("next", "observation")``,
    ``("next", "reward")``, ``("next", "done")``, ``("next", "terminated")`` (a trailing dim of 1 is
    dropped); for ``"sarsa"`` ``("next", "action")``; for ``"expected_sarsa"`` without a ``target_policy``
    the probabilities ``("next", "action_probs")`` ``[*B, T, A]`` (and ``action_probs`` at ``s_t`` with a
    correction); for ``"is"`` and ``"retrace"`` ``action_log_prob`` (``log μ(a_t|s_t)``); optionally
    ``update_mask`` and ``priority_weight`` ``[*B, T]``.

    Args:
        value_network: a TensorDict module reading ``observation`` and writing ``action_value``; a
            ``decoupled`` attribute that is True marks a decoupled head.
        bootstrap: ``"sarsa"``, ``"expected_sarsa"`` or ``"q_learning"`` (:data:`BOOTSTRAPS`).
        gamma: discount γ in [0, 1].
        n_steps: n of the n-step return (1: one-step TD).
        correction: ``None`` (one-step or n-step return) or one of :data:`CORRECTIONS` (off-policy
            λ-return; then ``n_steps`` must be 1 and the bootstrap ``"expected_sarsa"`` or ``"q_learning"``).
        lmbda: λ of the corrected λ-return, in [0, 1].
        target_policy: the :class:`~components.modules.TargetPolicy` π of ``"expected_sarsa"`` (used where
            the input has no probabilities); ``"q_lambda"`` needs a deterministic one.
        double: the online network picks (greedy action, π), the target network evaluates; changes
            nothing without ``delay_value``. Not with ``"sarsa"`` (its next action is given).
        delay_value: keep a target copy ``w⁻`` of the weights for the targets (refresh it with TorchRL's
            ``SoftUpdate`` / ``HardUpdate``); ``False`` bootstraps from the online weights.
        loss_function: ``"l2"`` or ``"smooth_l1"`` (:data:`LOSS_FUNCTIONS`).
        reduction: ``"sum"`` or ``"mean"`` (:data:`REDUCTIONS`).

    Output: a TensorDict with ``loss_td`` (scalar, to backpropagate) and ``td_error`` ``[*B, T]``
    (``G_t − Q(s_t, a_t)``, detached, 0 where not updated); ``|td_error|`` is also written into the input
    under the priority key (``"td_error"``), for prioritized replay and for trace updaters.

    Raises:
        ValueError: an unknown bootstrap, correction, distance or reduction; γ or λ outside [0, 1];
            ``n_steps`` not a positive integer; options that exclude each other (named in the message).
    """

    @dataclasses.dataclass
    class _AcceptedKeys:
        """Keys the loss reads and writes (all settable with :meth:`set_keys`).

        Attributes:
            observation: the state, read by the value network (and a table target policy); also under ``"next"``.
            action_value: where the value network writes ``Q(s, ·)``.
            action: the action taken.
            next_action: the action chosen in ``s'`` (``"sarsa"``).
            action_probs, next_action_probs: target-policy probabilities at ``s`` and ``s'`` (``"expected_sarsa"``
                without a ``target_policy``).
            action_log_prob: ``log μ(a_t|s_t)`` of the behaviour policy (``"is"``, ``"retrace"``).
            reward, done, terminated: under ``"next"``, as TorchRL writes them.
            update_mask: which steps to update (optional).
            priority_weight: importance weights of prioritized replay (optional; TorchRL's key).
            priority: where ``|td_error|`` is written.
        """

        observation: NestedKey = "observation"
        action_value: NestedKey = "action_value"
        action: NestedKey = "action"
        next_action: NestedKey = ("next", "action")
        action_probs: NestedKey = "action_probs"
        next_action_probs: NestedKey = ("next", "action_probs")
        action_log_prob: NestedKey = "action_log_prob"
        reward: NestedKey = ("next", "reward")
        done: NestedKey = ("next", "done")
        terminated: NestedKey = ("next", "terminated")
        update_mask: NestedKey = "update_mask"
        priority_weight: NestedKey = "priority_weight"
        priority: NestedKey = "td_error"

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys
    out_keys = ["loss_td", "td_error"]
    # convert_to_functional() expects these names declared on the class, as TorchRL's losses do
    value_network: TensorDictModuleBase
    value_network_params: TensorDictParams
    target_value_network_params: TensorDictParams

    def __init__(
        self,
        value_network,
        *,
        bootstrap: str = "q_learning",
        gamma: float = 1.0,
        n_steps: int = 1,
        correction: str | None = None,
        lmbda: float = 1.0,
        target_policy: TargetPolicy | None = None,
        double: bool = False,
        delay_value: bool = False,
        loss_function: str = "l2",
        reduction: str = "sum",
    ):
        super().__init__()
        self.bootstrap = check_choice(bootstrap, "bootstrap", BOOTSTRAPS)
        if correction is not None and correction not in CORRECTIONS:
            raise ValueError(f"correction must be one of {', '.join(map(repr, CORRECTIONS))}, or None (one-step "
                             f"or n-step returns), got {correction!r}")
        self.correction = correction
        self.gamma = check_discount(gamma)
        self.n_steps = check_count(n_steps, "n_steps")
        self.lmbda = check_unit_interval(lmbda, "lmbda")
        self.loss_function = check_choice(loss_function, "loss_function", LOSS_FUNCTIONS)
        self.reduction = check_choice(reduction, "reduction", REDUCTIONS)
        if correction is not None and self.n_steps != 1:
            raise ValueError(f"n_steps={n_steps} and correction={correction!r} exclude each other: a corrected "
                             f"λ-return already looks ahead to the end of the sampled trajectory; set n_steps=1")
        if correction is not None and bootstrap == "sarsa":
            raise ValueError(f"correction={correction!r} corrects towards a target policy: use bootstrap="
                             f"'expected_sarsa' (π a TargetPolicy) or 'q_learning' (π greedy), got bootstrap='sarsa'")
        if target_policy is not None and not isinstance(target_policy, TargetPolicy):
            raise ValueError(f"target_policy must be a components.modules.TargetPolicy (e.g. TargetPolicy('greedy')), "
                             f"got {type(target_policy).__name__}")
        if target_policy is not None and bootstrap != "expected_sarsa":
            raise ValueError(f"target_policy applies to bootstrap='expected_sarsa' only, got bootstrap={bootstrap!r}")
        if correction == "q_lambda" and target_policy is not None and not target_policy.is_deterministic:
            raise ValueError(
                f"correction='q_lambda' is Watkins's Q(λ): it cuts the trace at the first action the target policy "
                f"does not take, so it needs a deterministic target policy (family 'greedy', 'epsilon_greedy' "
                f"with ε = 0, or a 0/1 table), got family {target_policy.family!r}; for a stochastic π use "
                f"'retrace' or 'tree_backup'")
        if double and bootstrap == "sarsa":
            raise ValueError("double=True applies to bootstrap='q_learning' or 'expected_sarsa': SARSA's next "
                             "action is given, there is nothing for the online network to pick")
        self.target_policy = target_policy
        self.double, self.delay_value = bool(double), bool(delay_value)
        self.decoupled = bool(getattr(value_network, "decoupled", False))
        if self.delay_value:
            self.convert_to_functional(value_network, "value_network", create_target_params=True)
        else:
            self.value_network = value_network

    @property
    def needs_next_action(self) -> bool:
        """SARSA bootstraps from the action actually chosen next, so it must be chosen before the update."""
        return self.bootstrap == "sarsa"

    @property
    def needs_behaviour_log_prob(self) -> bool:
        """Importance sampling and Retrace use ``ρ = π/μ``; Tree-Backup and Q(λ) need no μ at all."""
        return self.correction in ("is", "retrace")

    @property
    def in_keys(self) -> list[NestedKey]:
        """The keys this loss reads from stored steps (TorchRL's ``in_keys`` of a loss): what a replay memory
        must keep. ``update_mask`` and ``priority_weight`` are not among them: they are written at sampling
        time. A recipe stores ``batch.select(*loss.in_keys)`` and leaves out what the collector writes for
        its own use (the policy's ``action_value``, ``step_count``, ``episode_reward``...), which makes
        every sample cheaper to index."""
        keys = self.tensor_keys
        read = [keys.observation, keys.action, ("next", keys.observation), keys.reward, keys.terminated]
        if self.correction is not None or self.n_steps > 1:
            read.append(keys.done)  # where a multi-step return stops (a one-step target needs terminated only)
        if self.bootstrap == "sarsa":
            read.append(keys.next_action)
        if self.bootstrap == "expected_sarsa" and self.target_policy is None:
            read += [keys.next_action_probs] + ([keys.action_probs] if self.correction is not None else [])
        if self.needs_behaviour_log_prob:
            read.append(keys.action_log_prob)
        return read

    # ------------------------------------------------------------------ inputs and network calls
    def _per_step(self, tensordict: TensorDictBase, key: NestedKey) -> torch.Tensor:
        return per_step_entry(tensordict, key, type(self).__name__)

    def _required(self, tensordict: TensorDictBase, key: NestedKey) -> torch.Tensor:
        value = tensordict.get(key, None)
        if value is None:
            raise KeyError(f"{type(self).__name__} needs {key!r} in the input")
        return value

    def _actions(self, tensordict: TensorDictBase, key: NestedKey) -> torch.Tensor:
        """Int ``[*B, T]`` (joint) or ``[*B, T, D]`` (decoupled)."""
        if self.decoupled:
            action = tensordict.get(key, None)
            if action is None:
                raise KeyError(f"{type(self).__name__} needs {key!r} in the input")
            return action.long()
        return self._per_step(tensordict, key).long()

    def _action_values(self, observation: torch.Tensor, batch_size, target: bool = False) -> torch.Tensor:
        """``Q(s, ·)`` of the online weights, or of the target copy with ``target=True`` (if there is one).

        A network with a tensor method ``action_values(observation)`` (:class:`~components.modules.MLPQ`,
        :class:`~components.modules.DecoupledQ`) is called with the tensor, and the target weights are read
        by a copy of it that holds them (:meth:`_target_network`); any other TensorDict module is called on
        a TensorDict, with the target weights swapped in by TorchRL's ``to_module`` for the call. Same
        numbers; the first way skips two TensorDict round trips and the swap, a fifth of a DQN gradient
        step (docs/benchmarks.rst, "The DQN gradient step")."""
        network = self.value_network
        if self._maps_rows_alone:
            if target and self.delay_value:
                network = self._target_network()
            return network.action_values(observation)
        inputs = TensorDict({self.tensor_keys.observation: observation}, batch_size=batch_size)
        if target and self.delay_value:
            with self.target_value_network_params.to_module(self.value_network):
                return self.value_network(inputs).get(self.tensor_keys.action_value)
        return self.value_network(inputs).get(self.tensor_keys.action_value)

    def _target_network(self):
        """A copy of the value network whose tensors *are* the target parameters ``w⁻`` (not copies of them):
        the target updaters and an in-place ``load_state_dict`` change ``w⁻`` in place, so the copy always
        computes ``Q(·; w⁻)``. Made on first use; :meth:`_apply` (``.to(device)``, ``.to(dtype)``) and
        ``load_state_dict`` replace or may replace the tensors, so they drop it and the next call makes it
        again. Not a registered submodule: it adds nothing to ``parameters()`` or the state dict."""
        linked = self.__dict__.get("_linked_target_network")
        if linked is None:
            linked = copy.deepcopy(self.value_network)
            self.target_value_network_params.to_module(linked)
            self.__dict__["_linked_target_network"] = linked
        return linked

    def _apply(self, fn, *args, **kwargs):
        self.__dict__.pop("_linked_target_network", None)
        return super()._apply(fn, *args, **kwargs)

    def load_state_dict(self, *args, **kwargs):
        self.__dict__.pop("_linked_target_network", None)
        return super().load_state_dict(*args, **kwargs)

    def _policy_probabilities(self, probabilities, q_values, observation, key) -> torch.Tensor:
        """``π(·|s)`` of Expected SARSA's target policy: ``probabilities`` (the input's entry under ``key``) if
        given, else from ``target_policy``."""
        if probabilities is None:
            if self.target_policy is None:
                raise KeyError(f"Expected SARSA needs target-policy probabilities: give target_policy= or write "
                               f"{key!r} into the input")
            probabilities = self.target_policy.probabilities(q_values, observation)
        return probabilities.to(q_values.dtype)

    def _value(self, q_values: torch.Tensor) -> torch.Tensor:
        """A decoupled head's per-dimension values ``[..., D]`` averaged into ``Q`` (DecQN); joint ones as they are."""
        return q_values.mean(-1) if self.decoupled else q_values

    # ------------------------------------------------------------------ targets
    def bootstrap_values(self, tensordict: TensorDictBase, where: torch.Tensor | None = None) -> torch.Tensor:
        """``b(s_{t+1})`` of every step ``[*B, T]`` (no gradient): ``Q(s', a')``, ``Σ π Q(s', ·)`` or ``max Q(s', ·)``.

        ``where``: bool ``[*B, T]``, the steps whose ``b`` is needed; only their next states go through the
        networks and the other entries are 0 (an n-step return reads ``b`` at a few steps of a slice only)."""
        with torch.no_grad():
            next_observation = self._required(tensordict, ("next", self.tensor_keys.observation))
            event_dims = next_observation.ndim - tensordict.batch_dims  # 1 for features, 0 for state ids
            if where is None:
                return self._bootstrap(tensordict, next_observation, event_dims, lambda value: value)
            values = self._bootstrap(tensordict, next_observation[where], event_dims, lambda value: value[where])
            return torch.zeros(where.shape, dtype=values.dtype, device=values.device).masked_scatter_(where, values)

    def _bootstrap(self, tensordict, next_observation, event_dims: int, select) -> torch.Tensor:
        """``b`` for the next states given; ``select`` picks the matching entries of other per-step inputs."""
        shape = next_observation.shape[: next_observation.ndim - event_dims]
        next_q = self._action_values(next_observation, shape, target=True)
        picking = self._action_values(next_observation, shape) if self._picks_online else next_q
        if self.bootstrap == "sarsa":
            return joint_action_value(next_q, select(self._next_action(tensordict)), decoupled=self.decoupled)
        if self.bootstrap == "q_learning":
            if picking is next_q:
                return self._value(next_q.amax(-1))
            return joint_action_value(next_q, picking.argmax(-1), decoupled=self.decoupled)
        key = self.tensor_keys.next_action_probs
        given = tensordict.get(key, None)
        probabilities = self._policy_probabilities(None if given is None else select(given), picking,
                                                   next_observation, key)
        return self._value(expected_values(next_q, probabilities))

    @property
    def _picks_online(self) -> bool:
        """Double Q: a separate online network picks; otherwise the evaluating network picks for itself."""
        return self.double and self.delay_value

    def _next_action(self, tensordict: TensorDictBase) -> torch.Tensor:
        if tensordict.get(self.tensor_keys.next_action, None) is None:
            raise KeyError(f"SARSA needs the next action under {self.tensor_keys.next_action!r}")
        return self._actions(tensordict, self.tensor_keys.next_action)

    def targets(self, tensordict: TensorDictBase, q_values: torch.Tensor | None = None,
                bootstrap_where: torch.Tensor | None = None) -> torch.Tensor:
        """The targets ``G_t`` ``[*B, T]`` (no gradient). ``q_values``: the online ``Q(s_t, ·)`` if already computed;
        ``bootstrap_where``: the steps whose bootstrap value the returns read (:meth:`bootstrap_values`)."""
        keys = self.tensor_keys
        with torch.no_grad():
            next_values = self.bootstrap_values(tensordict, bootstrap_where)
            rewards = self._per_step(tensordict, keys.reward).to(next_values.dtype)
            terminated = self._per_step(tensordict, keys.terminated).bool()
            if self.correction is None and self.n_steps == 1:
                return td_targets(rewards, next_values, terminated, self.gamma)
            done = self._per_step(tensordict, keys.done).bool()
            if self.correction is None:
                return n_step_returns(rewards, next_values, terminated, done, self.gamma, self.n_steps)
            return self._lambda_returns(tensordict, q_values, rewards, next_values, terminated, done)

    def _lambda_returns(self, tensordict, q_values, rewards, next_values, terminated, done) -> torch.Tensor:
        keys = self.tensor_keys
        batch_size = tensordict.batch_size
        observation = self._required(tensordict, keys.observation)
        action = self._actions(tensordict, keys.action)
        online = q_values.detach() if q_values is not None else self._action_values(observation, batch_size)
        evaluated = self._action_values(observation, batch_size, target=True) if self.delay_value else online
        picking = online if self._picks_online else evaluated
        taken = joint_action_value(evaluated, action, decoupled=self.decoupled)  # Q(s_t, a_t), of w⁻ if kept
        target_log_probs = self._target_log_probs(tensordict, picking, observation, action)  # log π(a_t|s_t)
        if self.needs_behaviour_log_prob:
            behaviour = self._behaviour_log_probs(tensordict, action)
            coefficients = trace_coefficients(self.correction, self.lmbda,
                                              log_ratios=log_importance_ratios(target_log_probs, behaviour))
        else:
            coefficients = trace_coefficients(self.correction, self.lmbda, target_probs=target_log_probs.exp())
        return off_policy_lambda_returns(rewards, taken, next_values, coefficients.to(rewards.dtype), terminated,
                                         done, self.gamma)

    def _target_log_probs(self, tensordict, q_values, observation, action) -> torch.Tensor:
        """``log π(a_t|s_t)`` ``[*B, T]``: greedy π (0 or −inf) for Q-learning, the target policy's for Expected SARSA."""
        if self.bootstrap == "q_learning":
            greedy = q_values.argmax(-1) == action  # the greedy π takes a_t (every dimension of it)
            if self.decoupled:
                greedy = greedy.all(-1)
            return torch.where(greedy, 0.0, float("-inf")).to(q_values.dtype)
        key = self.tensor_keys.action_probs
        probabilities = self._policy_probabilities(tensordict.get(key, None), q_values, observation, key)
        log_probs = log_probabilities_of_actions(probabilities, action)
        return log_probs.sum(-1) if self.decoupled else log_probs

    def _behaviour_log_probs(self, tensordict, action) -> torch.Tensor:
        """``log μ(a_t|s_t)`` ``[*B, T]``; a decoupled action's is the sum over its independently explored dimensions."""
        key = self.tensor_keys.action_log_prob
        behaviour = tensordict.get(key, None)
        if behaviour is None:
            raise KeyError(f"correction={self.correction!r} needs the behaviour log-probability {key!r} in the "
                           f"input (written by EpsilonGreedyActor)")
        if self.decoupled and behaviour.shape == action.shape:
            behaviour = behaviour.sum(-1)  # μ(a|s) = Π_d μ_d(a_d|s)
        return behaviour.reshape(tensordict.batch_size)

    # ------------------------------------------------------------------ loss
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        keys = self.tensor_keys
        if tensordict.batch_dims < 1:
            raise ValueError(f"{type(self).__name__} needs a time dimension last: pass tensordict.unsqueeze(-1) "
                             f"for one step or for transitions")
        mask = None
        if tensordict.get(keys.update_mask, None) is not None:
            mask = self._per_step(tensordict, keys.update_mask).bool()
        if mask is not None and self.correction is None and self.gather_updated_steps and self._maps_rows_alone:
            return self._forward_updated_steps(tensordict, mask)
        action = self._actions(tensordict, keys.action)
        q_values = self._action_values(self._required(tensordict, keys.observation), tensordict.batch_size)
        chosen = joint_action_value(q_values, action, decoupled=self.decoupled)
        target = self.targets(tensordict, q_values).to(chosen.dtype)
        error = target - chosen
        per_step = self._distance(chosen, target, error)
        if mask is not None:
            per_step = torch.where(mask, per_step, torch.zeros_like(per_step))
            error = torch.where(mask, error, torch.zeros_like(error))
        if tensordict.get(keys.priority_weight, None) is not None:
            per_step = per_step * self._per_step(tensordict, keys.priority_weight).to(per_step.dtype)
        if self.reduction == "sum":
            loss = per_step.sum()
        else:
            loss = per_step.sum() / (mask.sum().clamp_min(1) if mask is not None else max(per_step.numel(), 1))
        return self._output(tensordict, loss, error.detach())

    gather_updated_steps: bool = True
    """With an ``update_mask``, no correction and a network that maps rows on their own, run the networks on
    the updated steps and the bootstrap states their returns read only (:meth:`_forward_updated_steps`);
    ``False`` runs them on every step and masks afterwards. Same loss and TD errors (up to float rounding);
    a test compares the two."""

    @property
    def _maps_rows_alone(self) -> bool:
        """The network has the tensor method ``action_values(observation)`` (:class:`~components.modules.MLPQ`,
        :class:`~components.modules.DecoupledQ`): it maps each observation on its own, so it can be called
        on a tensor, and on a gathered subset of rows. A batched table or linear head reads run ``i``'s
        observations with run ``i``'s weights and is called on the TensorDict, in the runs' layout."""
        return callable(getattr(self.value_network, "action_values", None))

    def _forward_updated_steps(self, tensordict: TensorDictBase, mask: torch.Tensor) -> TensorDictBase:
        """The loss on the steps of ``update_mask`` only. A slice of ``2n − 1`` steps sampled for n-step returns
        updates its first ``n`` steps (all of them where it ends an episode), and their returns bootstrap from
        the states ``n − 1`` and more steps in, or where an episode stops: so the online network's forward and
        backward passes run on those ``n`` steps, and the bootstrap passes on the states the returns read,
        instead of every step of the slice (3 of 5 for the dqn recipe's n = 3). A one-step or n-step return
        does not read ``Q(s_t, ·)`` of other steps, which is why a correction (λ-returns) takes the full path."""
        keys = self.tensor_keys
        observation = self._required(tensordict, keys.observation)[mask]
        chosen = joint_action_value(self._action_values(observation, observation.shape[:1]),
                                    self._actions(tensordict, keys.action)[mask], decoupled=self.decoupled)
        target = self.targets(tensordict, bootstrap_where=self._bootstrap_steps(tensordict, mask))[mask]
        target = target.to(chosen.dtype)
        error = target - chosen
        per_step = self._distance(chosen, target, error)
        if tensordict.get(keys.priority_weight, None) is not None:
            per_step = per_step * self._per_step(tensordict, keys.priority_weight)[mask].to(per_step.dtype)
        loss = per_step.sum() if self.reduction == "sum" else per_step.sum() / max(per_step.numel(), 1)
        every_step = torch.zeros(mask.shape, dtype=error.dtype, device=error.device)
        return self._output(tensordict, loss, every_step.masked_scatter_(mask, error.detach()))

    def _bootstrap_steps(self, tensordict: TensorDictBase, mask: torch.Tensor) -> torch.Tensor:
        """Steps whose ``b(s_{t+1})`` a return of an updated step may read: the updated steps themselves for
        one-step targets; for n-step returns every step ``n − 1`` or more into the slice, every step where an
        episode ends, and the slice's last step (where :func:`~components.functional.n_step_returns` bootstraps)."""
        if self.n_steps == 1:
            return mask
        length = mask.shape[-1]
        index = torch.arange(length, device=mask.device)
        reachable = (index >= self.n_steps - 1) | (index == length - 1)
        return reachable | self._per_step(tensordict, self.tensor_keys.done).bool()

    def _distance(self, chosen: torch.Tensor, target: torch.Tensor, error: torch.Tensor) -> torch.Tensor:
        if self.loss_function == "l2":
            return 0.5 * error.pow(2)
        return F.smooth_l1_loss(chosen, target, reduction="none")

    def _output(self, tensordict: TensorDictBase, loss: torch.Tensor, td_error: torch.Tensor) -> TensorDictBase:
        tensordict.set(self.tensor_keys.priority, td_error.abs())
        return TensorDict({"loss_td": loss, "td_error": td_error}, batch_size=[])
