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
* :class:`CheckpointExpert` -- the greedy policy ``argmax_a Q(s, a)`` of a run of the ``dqn`` recipe, loaded
  from its run folder (the Q-network's weights only, none of its training state).
"""

from __future__ import annotations

import json
import pathlib
from collections.abc import Callable

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase, dispatch
from tensordict.utils import NestedKey

from components.checks import check_count, check_float_tensor, check_probability_rows
from components.modules.q_networks import DecoupledQ, MLPQ

__all__ = ["Expert", "TabularExpert", "CallableExpert", "CheckpointExpert"]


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


class CheckpointExpert(Expert):
    """The greedy policy of a trained ``dqn`` run, ``a*(s) = argmax_a Q(s, a; w)``, loaded from its run folder.

    The ``dqn`` recipe (Mnih et al., 2015; the kit's :class:`~components.objectives.DeepQLoss`) writes
    ``checkpoint/state.pt``, read here with ``torch.load(weights_only=True)`` (tensors only, nothing unpickled):
    its online network's weights (``loss``'s ``value_network_params``) go into the network the recipe builds,
    an :class:`~components.modules.MLPQ` (``--head joint``: one index per joint action, ``[*B]``) or a
    :class:`~components.modules.DecoupledQ` (``--head decoupled``: one bin per action dimension, ``[*B, D]``),
    with the run's ``config.json`` widths and dueling choice and the shapes of the saved weights. The optimizer,
    replay, target network and exploration schedule are not loaded: the expert is greedy (ε = 0), what the
    recipe's greedy evaluations run. Observations are what the trained agent saw (its training env's).

    Args:
        run_folder: the ``dqn`` run's folder (holding ``summary.json``, ``config.json``, ``checkpoint/``).
        name: the expert's name in error messages (default ``"dqn expert (<folder>)"``).
        observation_key, action_key: as :class:`Expert`.

    Attributes:
        network: the loaded Q-network (``observation`` -> ``action_value``), in eval mode.
        config: the run's ``config.json``.

    Raises:
        FileNotFoundError: no such folder, or no ``checkpoint/state.pt`` in it.
        ValueError: the folder is a run of another recipe (``summary.json`` names it), or its state holds no
            Q-network weights.
    """

    RECIPE = "dqn"

    def __init__(self, run_folder, *, name: str | None = None, observation_key: NestedKey = "observation",
                 action_key: NestedKey = "action"):
        folder = pathlib.Path(run_folder)
        if not folder.is_dir():
            raise FileNotFoundError(f"run_folder {folder}: no such folder (give the folder of a dqn run)")
        try:
            recipe = json.loads((folder / "summary.json").read_text()).get("recipe")
        except (OSError, ValueError, AttributeError):
            recipe = None
        if recipe != self.RECIPE:
            found = f"a run of the {recipe!r} recipe" if recipe else "not a recipe run (no readable summary.json)"
            raise ValueError(f"run_folder {folder} is {found}: CheckpointExpert loads the Q-network of a "
                             f"{self.RECIPE!r} run")
        state_file = folder / "checkpoint" / "state.pt"
        if not state_file.is_file():
            raise FileNotFoundError(f"run_folder {folder}: no checkpoint/state.pt (a dqn run writes one at its "
                                    f"checkpoints and at its end)")
        config = json.loads((folder / "config.json").read_text())
        payload = torch.load(state_file, weights_only=True)
        prefix = "value_network_params."
        weights = {key[len(prefix):]: value for key, value in payload.get("loss", {}).items()
                   if key.startswith(prefix)}
        if "trunk.0.weight" not in weights or "advantage.weight" not in weights:
            raise ValueError(f"{state_file} holds no Q-network weights under loss.{prefix}*")
        observation_dim = weights["trunk.0.weight"].shape[1]
        outputs = weights["advantage.weight"].shape[0]
        hidden, dueling = tuple(config["hidden"]), bool(config.get("dueling", False))
        if config.get("head") == "decoupled":
            bins = int(config["action_bins"])
            network = DecoupledQ(observation_dim, outputs // bins, bins, hidden, dueling=dueling,
                                 observation_key=observation_key)
            n_actions = bins
        else:
            network = MLPQ(observation_dim, outputs, hidden, dueling=dueling, observation_key=observation_key)
            n_actions = outputs
        network.load_state_dict(weights)
        network.eval()
        super().__init__(n_actions, name=name or f"dqn expert ({folder})", observation_key=observation_key,
                         action_key=action_key)
        self.network = network
        self.config = config

    def act(self, observation):
        with torch.no_grad():
            return self.network.action_values(observation).argmax(-1), None

    @dispatch(auto_batch_size=False)
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        actions, _ = self.act(tensordict.get(self.observation_key))  # [*B] (joint) or [*B, D] (decoupled)
        tensordict.set(self.action_key, self.check_actions(actions))
        return tensordict
