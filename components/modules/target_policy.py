"""A target policy as data: ``π(·|s)`` from action values or from a table, for off-policy targets.

Off-policy learning evaluates a *target* policy π while a *behaviour* policy μ acts (lecture note 000,
"Off-Policy Learning"; note 004, "On-Policy and Off-Policy Learning"). The behaviour policy is an actor
(:class:`~components.modules.EpsilonGreedyActor`) and leaves ``log μ(a_t|s_t)`` in the data; the target
policy is never sampled from, only *evaluated*: its distribution ``π(·|s)`` gives the expected value
``Σ_a π(a|s') Q(s', a)`` of Expected SARSA and Tree-Backup, and ``log π(a_t|s_t)`` gives the importance
ratios ``ρ_t = π(a_t|s_t) / μ(a_t|s_t)``. :class:`TargetPolicy` is that distribution, of four families:

==================  ======================================================  ==================
``family``          ``π(a|s)``                                              reads
==================  ======================================================  ==================
``greedy``          ``1[a ∈ argmax Q(s, ·)] / |argmax|`` (ties share)       ``action_value``
``epsilon_greedy``  ``ε/A + (1 − ε) 1[a ∈ argmax] / |argmax|``              ``action_value``
``softmax``         ``exp(Q(s, a)/τ) / Σ_b exp(Q(s, b)/τ)``                 ``action_value``
``table``           ``table[s, a]`` (a fixed policy, e.g. one to evaluate)  ``observation``
==================  ======================================================  ==================

(Sutton & Barto, 2nd ed.: greedy and ε-greedy §2.2, §5.4, §6.5-6.6; softmax / Boltzmann §2.8, §13.1.)
The greedy and ε-greedy families reuse :func:`~components.functional.greedy_probabilities` and
:func:`~components.functional.epsilon_greedy_probabilities`, so the target policy of Q-learning is exactly
the one the kit's Expected SARSA with a greedy policy uses.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase, dispatch
from tensordict.utils import NestedKey

from components.checks import check_positive, check_probability_rows, check_tensor_in_range
from components.functional.importance import log_probabilities_of_actions
from components.functional.policies import epsilon_greedy_probabilities, greedy_probabilities

__all__ = ["TargetPolicy", "TARGET_POLICY_FAMILIES"]

TARGET_POLICY_FAMILIES = ("greedy", "epsilon_greedy", "softmax", "table")
"""The values of ``family=``: how ``π(·|s)`` is computed (from action values, or a table of probabilities)."""


class TargetPolicy(TensorDictModuleBase):
    """The distribution ``π(·|s)`` of a target policy, from action values or a probability table.

    As a TensorDict module it reads ``action_value`` ``[..., A]`` (or ``observation`` for ``family="table"``)
    and writes ``out_key`` (default ``"target_action_probs"``) ``[..., A]``. Outside TensorDicts use
    :meth:`probabilities` and :meth:`log_prob`. Nothing here is sampled and nothing is differentiated
    (outputs of ``"softmax"`` would carry a gradient of ``Q``; the losses compute targets under ``no_grad``).

    Args:
        family: ``"greedy"``, ``"epsilon_greedy"``, ``"softmax"`` or ``"table"``.
        epsilon: ε in [0, 1] for ``"epsilon_greedy"`` only: a number, or a tensor lined up with the leading
            (run) dims of the action values, as :func:`~components.functional.epsilon_greedy_probabilities`
            takes it. An attribute: assign a new value to follow a schedule.
        temperature: τ > 0 for ``"softmax"`` only (small τ → greedy, large τ → uniform).
        table: for ``"table"`` only: ``π[s, a]`` of shape ``[S, A]``, or ``[*runs, S, A]`` for one policy
            per independent run (observations then start with the run dims, as for
            :class:`~components.modules.QTable`). Every row non-negative, finite, summing to 1 (within 1e-5).
        action_value_key: key of ``Q(s, ·)`` read by the value-based families.
        observation_key: key of the integer state read by ``"table"``.
        out_key: key of the probabilities written by :meth:`forward`.

    Raises:
        ValueError: unknown family; a parameter missing for its family or given to a family that does not use it;
            ε outside [0, 1]; τ <= 0; a bad table (the message names the first bad row).
    """

    def __init__(
        self,
        family: str,
        *,
        epsilon: float | torch.Tensor | None = None,
        temperature: float | None = None,
        table: torch.Tensor | None = None,
        action_value_key: NestedKey = "action_value",
        observation_key: NestedKey = "observation",
        out_key: NestedKey = "target_action_probs",
    ):
        super().__init__()
        if family not in TARGET_POLICY_FAMILIES:
            raise ValueError(f"family must be one of {', '.join(map(repr, TARGET_POLICY_FAMILIES))}, got {family!r}")
        for name, value, owner in (("epsilon", epsilon, "epsilon_greedy"), ("temperature", temperature, "softmax"),
                                   ("table", table, "table")):
            if family == owner and value is None:
                raise ValueError(f"family={family!r} needs {name}=")
            if family != owner and value is not None:
                raise ValueError(f"{name} applies to family={owner!r} only, got it with family={family!r}")
        self.family = family
        self.action_value_key = action_value_key
        self.observation_key = observation_key
        self.out_key = out_key
        self.in_keys = [observation_key if family == "table" else action_value_key]
        self.out_keys = [out_key]
        self.epsilon = epsilon  # checked by the property setter
        self.temperature = None if temperature is None else check_positive(temperature, "temperature")
        if self.temperature is not None and self.temperature == float("inf"):
            raise ValueError("temperature must be finite (τ = inf is the uniform policy: use a table)")
        if table is not None:
            table = _check_table(table)
        self.register_buffer("table", table)

    # ------------------------------------------------------------------ parameters
    @property
    def epsilon(self):
        return self._epsilon

    @epsilon.setter
    def epsilon(self, value) -> None:
        if value is not None:
            if self.family != "epsilon_greedy":
                raise ValueError(f"epsilon applies to family='epsilon_greedy' only, this policy is {self.family!r}")
            checked = check_tensor_in_range(value, "epsilon", 0.0, 1.0)
            value = float(checked) if checked.ndim == 0 else checked
        self._epsilon = value

    @property
    def n_actions(self) -> int | None:
        """``A`` for a table policy; ``None`` for the value-based families (they take ``A`` from ``Q``)."""
        return None if self.table is None else self.table.shape[-1]

    @property
    def is_deterministic(self) -> bool:
        """True if π puts all its mass on the greedy set (``"greedy"``, ``"epsilon_greedy"`` with ε = 0) or
        on one action per state (a 0/1 ``"table"``): then ``π(a|s) > 0`` means "π takes a", the indicator
        Watkins's Q(λ) cuts its traces with."""
        if self.family == "greedy":
            return True
        if self.family == "epsilon_greedy":
            return bool((torch.as_tensor(self.epsilon) == 0).all())
        if self.family == "table":
            return bool(((self.table == 0) | (self.table == 1)).all())
        return False

    # ------------------------------------------------------------------ the distribution
    def probabilities(self, q_values: torch.Tensor | None = None, observation: torch.Tensor | None = None) -> torch.Tensor:
        """``π(·|s)`` ``[..., A]``: from ``q_values`` ``Q(s, ·)`` ``[..., A]``, or for ``"table"`` from the integer
        ``observation`` ``[..., ]`` (``[*runs, ...]`` for a per-run table).
        :class:`~components.objectives.ActionValueLoss` calls it for ``bootstrap="expected_sarsa"``.
        """
        if self.family == "table":
            if observation is None:
                raise ValueError("a 'table' target policy reads the state: pass observation= (integer indices)")
            probabilities = self._lookup(observation)
            if q_values is not None and torch.as_tensor(q_values).shape[-1:] != probabilities.shape[-1:]:
                raise ValueError(f"q_values have {torch.as_tensor(q_values).shape[-1]} actions but the table has "
                                 f"{probabilities.shape[-1]}")
            return probabilities
        if q_values is None:
            raise ValueError(f"a {self.family!r} target policy is computed from action values: pass q_values= [..., A]")
        q_values = torch.as_tensor(q_values)
        if q_values.ndim == 0:
            raise ValueError("q_values must have a trailing action dimension, shape [..., A]; got a scalar")
        if not q_values.is_floating_point():
            q_values = q_values.to(torch.get_default_dtype())
        if self.family == "greedy":
            return greedy_probabilities(q_values)
        if self.family == "epsilon_greedy":
            return epsilon_greedy_probabilities(q_values, self.epsilon)
        return torch.softmax(q_values / self.temperature, dim=-1)

    def log_prob(self, actions: torch.Tensor, q_values: torch.Tensor | None = None,
                 observation: torch.Tensor | None = None) -> torch.Tensor:
        """``log π(a|s)`` of the stored ``actions`` ``[...]`` (``−inf`` where π(a|s) = 0), via
        :func:`~components.functional.importance.log_probabilities_of_actions`."""
        return log_probabilities_of_actions(self.probabilities(q_values, observation), actions)

    @dispatch(auto_batch_size=False)
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if self.family == "table":
            probabilities = self.probabilities(observation=tensordict.get(self.observation_key))
        else:
            probabilities = self.probabilities(tensordict.get(self.action_value_key))
        tensordict.set(self.out_key, probabilities)
        return tensordict

    # ------------------------------------------------------------------ internals
    def _lookup(self, observation) -> torch.Tensor:
        observation = torch.as_tensor(observation, device=self.table.device)
        if observation.is_floating_point() or observation.is_complex() or observation.dtype == torch.bool:
            raise ValueError(f"observation must hold integer state indices for a table policy, got dtype "
                             f"{observation.dtype}")
        run_shape = self.table.shape[:-2]
        n_states, n_actions = self.table.shape[-2:]
        if observation.shape[: len(run_shape)] != run_shape:
            raise ValueError(f"observation must have shape [*runs, ...] = [{', '.join(map(str, run_shape))}, ...] "
                             f"for a per-run table of shape {list(self.table.shape)}, got {list(observation.shape)}")
        if observation.numel() and (observation.min() < 0 or observation.max() >= n_states):
            raise ValueError(f"observation holds state indices outside [0, {n_states - 1}]: got values from "
                             f"{observation.min().item()} to {observation.max().item()}")
        extra_shape = observation.shape[len(run_shape):]
        flat = observation.long().reshape(*run_shape, -1)
        rows = self.table.gather(-2, flat.unsqueeze(-1).expand(*flat.shape, n_actions))
        return rows.reshape(*run_shape, *extra_shape, n_actions)

    def __repr__(self) -> str:
        detail = {"epsilon_greedy": f", epsilon={self.epsilon}", "softmax": f", temperature={self.temperature}",
                  "table": f", table_shape={list(self.table.shape) if self.table is not None else None}"}.get(self.family, "")
        return f"{type(self).__name__}(family={self.family!r}{detail}, in_keys={self.in_keys}, out_keys={self.out_keys})"


def _check_table(table) -> torch.Tensor:
    table = torch.as_tensor(table)
    if table.dtype == torch.bool or table.is_complex():
        raise ValueError(f"table must be a real tensor of probabilities, got dtype {table.dtype}")
    if not table.is_floating_point():
        table = table.to(torch.get_default_dtype())
    if table.ndim < 2 or table.shape[-1] == 0 or table.shape[-2] == 0:
        raise ValueError(f"table must have shape [S, A] or [*runs, S, A] with S, A >= 1, got {list(table.shape)}")
    check_probability_rows(table, "table")
    return table.clone()
