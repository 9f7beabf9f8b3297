"""Experts: one interface for whatever labels states with actions, a planner's table, a callable or a module.

An expert is a TensorDict module: called on a tensordict holding ``observation`` it writes ``action``, the
expert's action for every observation (int64 indices, the kit's discrete actions), and, where it has them,
``action_probabilities`` ``[..., A]``. Every expert checks what it writes: an action outside
``[0, n_actions − 1]`` is a ``ValueError`` naming the expert and the allowed range, so a wrong expert
fails where it labels, not later as a silent index error in training.

* :class:`TabularExpert` -- a policy table: ``[S]`` actions (e.g. ``value_iteration(model).policy``, the
  optimal policy from :mod:`components.planning`) or ``[S, A]`` probabilities (the expert then writes its
  most probable action, and its probabilities).
* :class:`CallableExpert` -- any callable ``observation -> action`` or any TensorDict module writing
  ``action`` (a trained actor, a greedy Q-network).
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase, dispatch
from tensordict.utils import NestedKey

from components.checks import check_count, check_float_tensor, check_probability_rows

__all__ = ["Expert", "TabularExpert", "CallableExpert"]


class Expert(TensorDictModuleBase):
    """The expert interface: reads ``observation_key``, writes ``action_key`` (checked in ``[0, n_actions − 1]``).

    Subclasses implement :meth:`act` (observations -> ``(actions, probabilities or None)``); ``forward`` checks
    the actions and writes them, and the probabilities under ``probabilities_key`` where the expert has them.

    Args:
        n_actions: ``A``, the size of the action space.
        name: the expert's name in error messages.
        observation_key, action_key, probabilities_key: keys read and written.
    """

    def __init__(self, n_actions: int, *, name: str, observation_key: NestedKey = "observation",
                 action_key: NestedKey = "action", probabilities_key: NestedKey = "action_probabilities"):
        super().__init__()
        self.n_actions = check_count(n_actions, "n_actions")
        self.name = str(name)
        self.observation_key = observation_key
        self.action_key = action_key
        self.probabilities_key = probabilities_key
        self.in_keys = [observation_key]
        self.out_keys = [action_key]

    def act(self, observation: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        """The expert's actions for ``observation`` ``[*batch]``, and its probabilities ``[*batch, A]`` or None."""
        raise NotImplementedError

    def check_actions(self, actions) -> torch.Tensor:
        """``actions`` as int64 after checking that they are integers in ``[0, n_actions − 1]`` (ValueError naming the expert)."""
        actions = torch.as_tensor(actions)
        if actions.is_floating_point() or actions.is_complex() or actions.dtype == torch.bool:
            raise ValueError(f"expert {self.name!r} must return integer actions in [0, {self.n_actions - 1}], got "
                             f"dtype {actions.dtype}")
        if actions.numel():
            low, high = (v.item() for v in torch.aminmax(actions))
            if low < 0 or high >= self.n_actions:
                raise ValueError(f"expert {self.name!r} returned actions outside the action space: they must lie in "
                                 f"[0, {self.n_actions - 1}], got values from {low} to {high}")
        return actions.long()

    @dispatch(auto_batch_size=False)
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        observation = tensordict.get(self.observation_key)
        actions, probabilities = self.act(observation)
        actions = self.check_actions(actions)
        if actions.shape != observation.shape[: actions.ndim] or actions.ndim < tensordict.batch_dims:
            raise ValueError(f"expert {self.name!r} must return one action per observation: shape "
                             f"{tuple(tensordict.batch_size)}, got {tuple(actions.shape)}")
        tensordict.set(self.action_key, actions)
        if probabilities is not None:
            tensordict.set(self.probabilities_key, probabilities)
        return tensordict


class TabularExpert(Expert):
    """An expert that looks its action up in a policy table indexed by the (integer) state.

    ``policy`` ``[S]`` (deterministic: ``π(s)``; e.g. ``value_iteration(model).policy``) or ``[S, A]``
    (probabilities ``π(a|s)``: the expert acts by its most probable action, ties to the lowest index, and also
    writes ``action_probabilities``).

    Args:
        policy: the table, int ``[S]`` or float ``[S, A]`` with rows summing to 1.
        n_actions: ``A``; needed for an ``[S]`` table (default: its largest action + 1), checked against an ``[S, A]`` one.
        name: the expert's name in error messages.
        observation_key, action_key, probabilities_key: as :class:`Expert`.

    Raises:
        ValueError: a table of another rank, probability rows that do not sum to 1, actions outside
            ``[0, n_actions − 1]``; (when called) observations outside ``[0, S − 1]``.
    """

    def __init__(self, policy, n_actions: int | None = None, *, name: str = "tabular expert",
                 observation_key: NestedKey = "observation", action_key: NestedKey = "action",
                 probabilities_key: NestedKey = "action_probabilities"):
        policy = torch.as_tensor(policy)
        if policy.ndim == 2:
            probabilities = check_float_tensor(policy, "policy")
            check_probability_rows(probabilities, "policy")
            if n_actions is not None and check_count(n_actions, "n_actions") != policy.shape[-1]:
                raise ValueError(f"policy has {policy.shape[-1]} actions per row but n_actions is {n_actions}")
            n_actions = policy.shape[-1]
            actions = probabilities.argmax(-1)
        elif policy.ndim == 1:
            probabilities = None
            actions = policy
            if n_actions is None:
                n_actions = int(policy.max()) + 1 if policy.numel() else 1
        else:
            raise ValueError(f"policy must be a table of actions [S] or of probabilities [S, A], got shape "
                             f"{tuple(policy.shape)}")
        super().__init__(n_actions, name=name, observation_key=observation_key, action_key=action_key,
                         probabilities_key=probabilities_key)
        self.register_buffer("actions", self.check_actions(actions))
        self.register_buffer("probabilities", probabilities)

    @property
    def n_states(self) -> int:
        """``S``, the number of states the table covers."""
        return self.actions.shape[0]

    def act(self, observation):
        observation = torch.as_tensor(observation)
        if observation.is_floating_point() or observation.dtype == torch.bool:
            raise ValueError(f"expert {self.name!r} reads integer states in [0, {self.n_states - 1}] under "
                             f"{self.observation_key!r}, got dtype {observation.dtype}")
        if observation.numel() and not (0 <= int(observation.min()) and int(observation.max()) < self.n_states):
            raise ValueError(f"expert {self.name!r} reads states in [0, {self.n_states - 1}] under "
                             f"{self.observation_key!r}, got values from {int(observation.min())} to "
                             f"{int(observation.max())}")
        actions = self.actions[observation]
        return actions, None if self.probabilities is None else self.probabilities[observation]


class CallableExpert(Expert):
    """An expert from any callable ``observation -> action``, or from a TensorDict module that writes ``action``.

    A TensorDict module (e.g. a trained actor under ``set_exploration_type(DETERMINISTIC)``, or a greedy
    Q-network) is called on a copy of the tensordict; its ``action_key`` is the expert's action and its
    ``probabilities_key``, if it writes one, the expert's probabilities. A plain callable gets the
    observation tensor and returns the actions (a tensor of the observations' batch shape).

    Args:
        expert: the callable or module.
        n_actions: ``A``; every action it returns is checked in ``[0, A − 1]``.
        name: the expert's name in error messages (default: the callable's name).
        observation_key, action_key, probabilities_key: as :class:`Expert`.
    """

    def __init__(self, expert: Callable | TensorDictModuleBase, n_actions: int, *, name: str | None = None,
                 observation_key: NestedKey = "observation", action_key: NestedKey = "action",
                 probabilities_key: NestedKey = "action_probabilities"):
        if not callable(expert):
            raise ValueError(f"expert must be a callable observation -> action or a TensorDict module, got "
                             f"{type(expert).__name__}")
        name = name if name is not None else getattr(expert, "__name__", type(expert).__name__)
        super().__init__(n_actions, name=name, observation_key=observation_key, action_key=action_key,
                         probabilities_key=probabilities_key)
        self.is_module = isinstance(expert, TensorDictModuleBase)
        self.expert = expert

    @dispatch(auto_batch_size=False)
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if not self.is_module:
            return super().forward(tensordict)
        with torch.no_grad():
            out = self.expert(tensordict.copy())
        tensordict.set(self.action_key, self.check_actions(out.get(self.action_key)))
        probabilities = out.get(self.probabilities_key, None)
        if probabilities is not None:
            tensordict.set(self.probabilities_key, probabilities)
        return tensordict

    def act(self, observation):
        with torch.no_grad():
            return self.expert(observation), None
