"""Experts: one interface for whatever labels states with actions, a planner's table, a callable or a module.

An expert is a TensorDict module: called on a tensordict holding ``observation`` it writes ``action``, the
expert's action for every observation -- int64 indices for discrete actions (the kit's convention), or a
float vector ``[..., D]`` within the action bounds for continuous ones -- and, where it has them,
``action_probabilities`` ``[..., A]``. Every expert checks what it writes: an action outside
``[0, n_actions − 1]`` (or outside ``[low, high]``) is a ``ValueError`` naming the expert and the allowed range,
so a wrong expert fails where it labels, not later as a silent index error in training.

* :class:`TabularExpert` -- a policy table: ``[S]`` actions (e.g. ``value_iteration(model).policy``, the
  optimal policy from :mod:`components.planning`) or ``[S, A]`` probabilities (the expert then writes its
  most probable action, and its probabilities).
* :class:`CallableExpert` -- any callable ``observation -> action`` or any TensorDict module writing
  ``action`` (a trained actor, a greedy Q-network).
* :class:`CheckpointExpert` -- a trained run loaded from its folder, its network's weights only (none of its
  training state): the greedy policy ``argmax_a Q(s, a)`` of a ``dqn`` run, or the mean action of the Gaussian
  policy of a ``ppo``, ``a2c`` or ``trpo`` run (with the observation normaliser's saved statistics, frozen).
  :meth:`CheckpointExpert.make_env` builds the env it acts in (its task, action repeat and action set).
"""

from __future__ import annotations

import json
import pathlib
from collections.abc import Callable

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase, dispatch
from tensordict.utils import NestedKey
from torchrl.envs.utils import ExplorationType, set_exploration_type

from components.checks import check_bounds, check_count, check_float_tensor, check_probability_rows
from components.envs.discretize import FactorizedActionDiscretizer
from components.envs.normalize import RunningObservationNorm
from components.envs.tasks import make_env
from components.envs.wrappers import make_discrete_action_env
from components.modules.policies import gaussian_policy
from components.modules.q_networks import DecoupledQ, MLPQ

__all__ = ["Expert", "TabularExpert", "CallableExpert", "CheckpointExpert", "CHECKPOINT_RECIPES", "ACTION_TOLERANCE",
           "bounds_violation"]

CHECKPOINT_RECIPES = ("dqn", "ppo", "a2c", "trpo")
"""The recipes whose run folders :class:`CheckpointExpert` loads."""

ACTION_TOLERANCE = 1e-5
"""How far (in action units) a continuous action may lie outside its bounds: float rounding of a squash."""


def bounds_violation(actions: torch.Tensor, low: torch.Tensor, high: torch.Tensor) -> str | None:
    """None if every entry of ``actions`` ``[..., D]`` lies in ``[low, high]`` (up to :data:`ACTION_TOLERANCE`), else
    the error's wording: ``"<bounds> ..., got values from <min> to <max>"`` (for the expert and for the BC loss)."""
    wide = actions.double()
    low, high = low.double(), high.double()
    if not actions.numel() or not ((wide < low - ACTION_TOLERANCE).any() or (wide > high + ACTION_TOLERANCE).any()):
        return None
    bounds = f"[{', '.join(f'{v:g}' for v in low.tolist())}] to [{', '.join(f'{v:g}' for v in high.tolist())}]"
    return f"{bounds}, got values from {actions.min().item():g} to {actions.max().item():g}"


class Expert(TensorDictModuleBase):
    """The expert interface: reads ``observation_key``, writes ``action_key`` (checked in the action space).

    Subclasses implement :meth:`act` (observations -> ``(actions, probabilities or None)``); ``forward`` checks
    the actions and writes them, and the probabilities under ``probabilities_key`` where the expert has them.

    Args:
        n_actions: ``A``, the size of a discrete action space (actions: integers in ``[0, A − 1]``); None for
            continuous actions, which then need ``low`` and ``high``.
        name: the expert's name in error messages.
        low, high: continuous actions' bounds ``[D]`` (actions: floats ``[..., D]`` within them).
        observation_key, action_key, probabilities_key: keys read and written.

    Attributes:
        continuous: whether the actions are continuous vectors (else integer indices).
        action_dim: ``D`` for continuous actions (None for discrete ones).
    """

    def __init__(self, n_actions: int | None, *, name: str, low=None, high=None,
                 observation_key: NestedKey = "observation", action_key: NestedKey = "action",
                 probabilities_key: NestedKey = "action_probabilities"):
        super().__init__()
        self.continuous = n_actions is None
        if self.continuous:
            if low is None or high is None:
                raise ValueError("an expert with continuous actions (n_actions=None) needs both bounds low and high")
            low, high = check_bounds(torch.as_tensor(low, dtype=torch.float64).reshape(-1),
                                     torch.as_tensor(high, dtype=torch.float64).reshape(-1), "low/high")
            self.register_buffer("low", low)
            self.register_buffer("high", high)
            self.n_actions, self.action_dim = None, low.numel()
        else:
            if low is not None or high is not None:
                raise ValueError("low/high are the bounds of continuous actions: give n_actions=None with them")
            self.n_actions, self.action_dim = check_count(n_actions, "n_actions"), None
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
        """``actions`` as int64 after checking that they are integers in ``[0, n_actions − 1]`` (ValueError naming
        the expert); continuous ones as floats ``[..., D]`` after checking that they are finite and within
        ``[low, high]`` (up to float rounding)."""
        actions = torch.as_tensor(actions)
        if self.continuous:
            return self._check_continuous(actions)
        if actions.is_floating_point() or actions.is_complex() or actions.dtype == torch.bool:
            raise ValueError(f"expert {self.name!r} must return integer actions in [0, {self.n_actions - 1}], got "
                             f"dtype {actions.dtype}")
        if actions.numel():
            low, high = (v.item() for v in torch.aminmax(actions))
            if low < 0 or high >= self.n_actions:
                raise ValueError(f"expert {self.name!r} returned actions outside the action space: they must lie in "
                                 f"[0, {self.n_actions - 1}], got values from {low} to {high}")
        return actions.long()

    def _check_continuous(self, actions: torch.Tensor) -> torch.Tensor:
        if not actions.is_floating_point() or actions.ndim == 0 or actions.shape[-1] != self.action_dim:
            raise ValueError(f"expert {self.name!r} must return float actions [..., {self.action_dim}] within the bounds "
                             f"low={self.low.tolist()}, high={self.high.tolist()}, got dtype {actions.dtype} and shape "
                             f"{tuple(actions.shape)}")
        if not torch.isfinite(actions).all():
            raise ValueError(f"expert {self.name!r} returned a NaN or infinite action")
        violation = bounds_violation(actions, self.low, self.high)
        if violation:
            raise ValueError(f"expert {self.name!r} returned actions outside the action space: they must lie in "
                             f"{violation}")
        return actions

    @dispatch(auto_batch_size=False)
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        observation = tensordict.get(self.observation_key)
        actions, probabilities = self.act(observation)
        actions = self.check_actions(actions)
        per_observation = actions.shape[:-1] if self.continuous else actions.shape
        if per_observation != observation.shape[: len(per_observation)] or len(per_observation) < tensordict.batch_dims:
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
        n_actions: ``A``; every action it returns is checked in ``[0, A − 1]``. None for continuous actions,
            with ``low`` and ``high`` (checked within them).
        name: the expert's name in error messages (default: the callable's name).
        observation_key, action_key, probabilities_key: as :class:`Expert`.
    """

    def __init__(self, expert: Callable | TensorDictModuleBase, n_actions: int | None, *, name: str | None = None,
                 low=None, high=None, observation_key: NestedKey = "observation", action_key: NestedKey = "action",
                 probabilities_key: NestedKey = "action_probabilities"):
        if not callable(expert):
            raise ValueError(f"expert must be a callable observation -> action or a TensorDict module, got "
                             f"{type(expert).__name__}")
        name = name if name is not None else getattr(expert, "__name__", type(expert).__name__)
        super().__init__(n_actions, name=name, low=low, high=high, observation_key=observation_key,
                         action_key=action_key, probabilities_key=probabilities_key)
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
    """A trained run of a deep recipe, loaded from its run folder as an expert: its policy's weights, nothing else.

    The recipe's ``checkpoint/state.pt`` is read with ``torch.load(weights_only=True)`` (tensors only, nothing
    unpickled), and the network is rebuilt from the run's ``config.json`` and the shapes of the saved weights.
    The optimizer, replay, target network and exploration are not loaded. Two kinds of run:

    * ``dqn`` (Mnih et al., 2015; :class:`~components.objectives.DeepQLoss`): the greedy policy
      ``a*(s) = argmax_a Q(s, a; w)`` (ε = 0, what the recipe's greedy evaluations run) of its online network
      (``loss``'s ``value_network_params``), an :class:`~components.modules.MLPQ` (one index per joint action,
      ``[*B]``) or a :class:`~components.modules.DecoupledQ` (``--head decoupled`` on continuous actions: one bin
      per action dimension, ``[*B, D]``). ``joint_actions=True`` writes a decoupled expert's bins as the joint
      index ``j = Σ_i b_i · n^(D−1−i)`` of :func:`~components.envs.with_discrete_actions` (the last dimension
      fastest), so that a learner with one categorical over the joint actions can imitate it.
    * ``ppo``, ``a2c``, ``trpo`` (:mod:`components.io.on_policy`): the mean action ``c + r · tanh(μ_θ(ŝ))`` of the
      tanh-Gaussian policy (what those recipes' greedy evaluations send), a continuous ``[*B, D]`` within the
      task's bounds, where ``ŝ`` is the observation normalised by the run's saved running statistics, frozen
      (``--obs-norm``; the raw observation otherwise). The expert reads raw observations.

    :meth:`make_env` builds the env the expert acts in: its task and action repeat, and for ``dqn`` its action set.

    Args:
        run_folder: the run's folder (holding ``summary.json``, ``config.json``, ``checkpoint/``).
        joint_actions: a decoupled ``dqn`` expert writes joint indices (see above); no effect on other runs.
        name: the expert's name in error messages (default ``"<recipe> expert (<folder>)"``).
        observation_key, action_key: as :class:`Expert`.

    Attributes:
        recipe: the run's recipe, one of :data:`CHECKPOINT_RECIPES`.
        network: the loaded policy: the Q-network (``observation`` -> ``action_value``) or the Gaussian actor, in
            eval mode.
        normaliser: the frozen :class:`~components.envs.RunningObservationNorm` of an on-policy run (or None).
        config: the run's ``config.json``.

    Raises:
        FileNotFoundError: no such folder, or no ``checkpoint/state.pt`` in it.
        ValueError: the folder is a run of another recipe (``summary.json`` names it), or its state holds no
            policy weights.
    """

    def __init__(self, run_folder, *, joint_actions: bool = False, name: str | None = None,
                 observation_key: NestedKey = "observation", action_key: NestedKey = "action"):
        folder = pathlib.Path(run_folder)
        if not folder.is_dir():
            raise FileNotFoundError(f"run_folder {folder}: no such folder (give the folder of a run of "
                                    f"{', '.join(CHECKPOINT_RECIPES)})")
        try:
            recipe = json.loads((folder / "summary.json").read_text()).get("recipe")
        except (OSError, ValueError, AttributeError):
            recipe = None
        if recipe not in CHECKPOINT_RECIPES:
            found = f"a run of the {recipe!r} recipe" if recipe else "not a recipe run (no readable summary.json)"
            raise ValueError(f"run_folder {folder} is {found}: CheckpointExpert loads the policy of a run of "
                             f"{', '.join(map(repr, CHECKPOINT_RECIPES))}")
        state_file = folder / "checkpoint" / "state.pt"
        if not state_file.is_file():
            raise FileNotFoundError(f"run_folder {folder}: no checkpoint/state.pt (a {recipe} run writes one at its "
                                    f"checkpoints and at its end)")
        self.recipe = recipe
        self.config = json.loads((folder / "config.json").read_text())
        self.joint_actions = bool(joint_actions)
        payload = torch.load(state_file, weights_only=True, map_location="cpu")  # saved on any device
        name = name or f"{recipe} expert ({folder})"
        keys = dict(observation_key=observation_key, action_key=action_key)
        self.normaliser = None
        if recipe == "dqn":
            network, n_actions = self._load_q_network(payload, state_file, observation_key)
            super().__init__(n_actions, name=name, **keys)
        else:
            network, normaliser, low, high = self._load_gaussian_actor(payload, state_file, observation_key)
            super().__init__(None, name=name, low=low, high=high, **keys)
            self.normaliser = normaliser
        network.eval()
        self.network = network

    # ------------------------------------------------------------------ building what the run trained
    def _load_q_network(self, payload, state_file, observation_key):
        prefix = "value_network_params."
        weights = {key[len(prefix):]: value for key, value in payload.get("loss", {}).items()
                   if key.startswith(prefix)}
        if "trunk.0.weight" not in weights or "advantage.weight" not in weights:
            raise ValueError(f"{state_file} holds no Q-network weights under loss.{prefix}*")
        observation_dim = weights["trunk.0.weight"].shape[1]
        outputs = weights["advantage.weight"].shape[0]
        hidden, dueling = tuple(self.config["hidden"]), bool(self.config.get("dueling", False))
        self.decoupled = self._decoupled_env()
        if self.decoupled:  # as the recipe decides: a decoupled head on continuous actions only
            bins = int(self.config["action_bins"])
            self.action_dims, self.bins = outputs // bins, bins
            network = DecoupledQ(observation_dim, self.action_dims, bins, hidden, dueling=dueling,
                                 observation_key=observation_key)
            n_actions = bins ** self.action_dims if self.joint_actions else bins
        else:
            network = MLPQ(observation_dim, outputs, hidden, dueling=dueling, observation_key=observation_key)
            n_actions = outputs
        network.load_state_dict(weights)
        return network, n_actions

    def _decoupled_env(self) -> bool:
        if self.config.get("head") != "decoupled":
            return False
        env = make_discrete_action_env(self.config["task"], seed=0, action_repeat=int(self.config["action_repeat"]),
                                       action_bins=int(self.config["action_bins"]), factorized=True)
        return isinstance(getattr(env, "transform", None), FactorizedActionDiscretizer)

    def _load_gaussian_actor(self, payload, state_file, observation_key):
        prefix = "actor."
        weights = {key[len(prefix):]: value for key, value in payload.get("loss", {}).items()
                   if key.startswith(prefix)}
        first = "module.0.mean.trunk.0.weight"
        if first not in weights or "module.0.log_std" not in weights:
            raise ValueError(f"{state_file} holds no Gaussian policy weights under loss.{prefix}*")
        env = self._raw_env(())
        space = env.action_spec.space
        low, high = space.low.reshape(-1), space.high.reshape(-1)
        observation_dim = weights[first].shape[1]
        actor = gaussian_policy(observation_dim, low.numel(), network="mlp", hidden=tuple(self.config["hidden"]),
                                std="parameter", low=low, high=high, in_key=observation_key)
        actor.load_state_dict(weights)
        normaliser = None
        if self.config.get("obs_norm", False):
            normaliser = RunningObservationNorm(observation_dim, observation_key)
            normaliser.load_state_dict(payload["extra"]["obs_norm"])
            normaliser.freeze()
        return actor, normaliser, low, high

    def _raw_env(self, batch_size, seed: int = 0):
        repeat = int(self.config.get("action_repeat", 1))
        return make_env(self.config["task"], batch_size, seed=seed, max_steps=self.config.get("max_steps"),
                        **({"action_repeat": repeat} if repeat != 1 else {}))

    def make_env(self, batch_size=(), *, seed: int = 0):
        """The env this expert acts in, ``batch_size`` copies: the run's task and action repeat; for ``dqn`` the
        recipe's action set (per-dimension bins, or joint indices with ``joint_actions``); for the on-policy
        recipes the task's own continuous actions and raw observations (the expert normalises them itself)."""
        if self.recipe != "dqn":
            return self._raw_env(batch_size, seed)
        return make_discrete_action_env(self.config["task"], batch_size, seed=seed,
                                        action_repeat=int(self.config["action_repeat"]),
                                        action_bins=int(self.config["action_bins"]),
                                        factorized=self.decoupled and not self.joint_actions)

    # ------------------------------------------------------------------ acting
    def act(self, observation):
        with torch.no_grad():
            if self.recipe != "dqn":
                return self._mean_action(observation), None
            actions = self.network.action_values(observation).argmax(-1)
            if self.decoupled and self.joint_actions:  # [*B, D] bins -> one joint index, last dimension fastest
                radix = self.bins ** torch.arange(self.action_dims - 1, -1, -1, device=actions.device)
                actions = (actions * radix).sum(-1)
            return actions, None

    def _mean_action(self, observation: torch.Tensor) -> torch.Tensor:
        if self.normaliser is not None:
            observation = self.normaliser._apply_transform(observation)  # frozen: the saved statistics
        td = TensorDict({self.observation_key: observation}, batch_size=observation.shape[:-1])
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            return self.network(td).get("action")

    @dispatch(auto_batch_size=False)
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if self.recipe != "dqn" or not self.decoupled or self.joint_actions:
            return super().forward(tensordict)
        actions, _ = self.act(tensordict.get(self.observation_key))  # [*B, D] bins of a decoupled head
        tensordict.set(self.action_key, self.check_actions(actions))
        return tensordict
