"""The parts of a policy-gradient agent for a task: env, policy (actor), optional critic, per-run step sizes.

Used by the ``reinforce`` recipe (episodic, §13.3-13.4) and the ``actor_critic`` recipe (online,
§13.5): :func:`build_policy_agents` returns the env and modules, whatever loop trains them. What a task gets
depends on its kind (:func:`policy_kind`):

* ``"corridor"`` -- the short corridor of Example 13.1, whose agent cannot tell its states apart. The book's
  parameterisation: the action features ``x(s, right) = [1, 0]`` and ``x(s, left) = [0, 1]`` in every state
  (:func:`corridor_action_features`), ``h(s, a, θ) = θᵀ x(s, a)`` (:func:`~components.modules.action_feature_softmax_policy`),
  so ``π(right) = softmax(θ)_0``; the critic ``v̂(s, w) = w`` is one number per run (a constant feature).
* ``"finite"`` -- the other finite MDPs: a softmax table ``θ[s, a]`` per run, the critic a ``VTable``.
* ``"network"`` -- gymnasium tasks (CartPole-v1): an MLP categorical policy and an MLP critic, one of each per
  run (:class:`~components.modules.RunMLP`, TorchRL's ``MultiAgentMLP``), so the runs are independent seeds.
* ``"tiles"`` -- dm-control tasks: a linear softmax over tile-coded observations and the discretized actions
  (:func:`~components.envs.wrappers.with_discrete_actions`), a tile-coded linear critic; one parameter set per run.
  A linear softmax rather than a Gaussian: its parameters are per run, so several step sizes share one batch
  (as on the tables), and it reads the same tile coding as ``sarsa_lambda``'s agents on these tasks.

**Several step sizes in one batch** (the kit's convention: tabular step sizes are weights on the loss, used
with SGD at lr = 1). The runs are split into ``settings`` consecutive blocks of ``runs`` runs; block ``k``
learns with ``α_k``. A loss summed over runs (``reduction="sum"``) reaches run ``i``'s parameters only through
run ``i``'s term, so weighting that term by ``α_i`` is multiplying the gradient of run ``i``'s parameters by
``α_i``: :func:`per_run_step_sizes` does it with a gradient hook, and ``SGD(lr=1)`` then makes each run's
update exactly its own, at its own step size. A critic step size of 0 with ``v̂ = 0`` at the start is no
baseline at all: REINFORCE with and without a baseline can share a batch.

**Devices** (``--device``, :mod:`components.loops.devices`). :func:`build_policy_agents` builds everything on
the CPU (the same initial weights for a seed on every device); :meth:`PolicyAgents.to` then moves the learner
(the actor, the critic and the probe states) to the device and makes :attr:`PolicyAgents.acting`, the policy
that acts in the CPU envs (the evaluations, the greedy probe, the video; the episodic loop's episodes): the
actor itself on the CPU, else a CPU copy without gradients (:func:`~components.loops.devices.acting_copy`),
which :meth:`PolicyAgents.sync_acting` refreshes from the learner. Build the losses, the optimizers and the
per-run step sizes after the move: they then live where the parameters are. Tile-coded policies (dm-control
tasks) learn on the CPU only (:data:`CPU_ONLY_KINDS`).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence

import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictSequential
from torchrl.modules import ProbabilisticActor

from components.envs import make_env, task_kind
from components.loops.devices import ACTING_DEVICE, acting_copy, copy_weights_
from components.envs.wrappers import observation_ranges, with_discrete_actions
from components.modules import (LinearV, PreferenceFloor, RunMLP, TileCoderGroups, VTable, action_feature_softmax_policy,
                                categorical_actor,
                                mlp_categorical_policy, policy_head, policy_probabilities, softmax_linear_policy,
                                softmax_table_policy, tile_groups)

__all__ = ["POLICY_KINDS", "PolicyAgents", "build_policy_agents", "corridor_action_features", "per_run_step_sizes",
           "policy_kind", "setting_of_runs", "logit_of", "step_size_optimizers", "CPU_ONLY_KINDS"]

POLICY_KINDS = ("corridor", "finite", "network", "tiles")
"""What :func:`policy_kind` returns: the short corridor, other finite MDPs, gymnasium tasks, dm-control tasks."""

CPU_ONLY_KINDS = ("tiles",)
"""The kinds whose modules cannot leave the CPU: the tile coder's bucket tables are plain tensors, not buffers
(:class:`~components.modules.TileCoderGroups`), so ``.to(device)`` would leave them behind."""

#: The book's action features of Example 13.1 (rows: the env's actions, 0 = left, 1 = right).
CORRIDOR_FEATURES = torch.tensor([[0.0, 1.0], [1.0, 0.0]])

#: The observation ranges of the tile coding on cartpole-balance (as sarsa_lambda's agents: the balancing region).
TILE_RANGES = {"cartpole-balance": ((-1.5, -1.0, -0.4, -2.0, -3.0), (1.5, 1.0, 0.4, 2.0, 3.0))}


def policy_kind(task: str) -> str:
    """One of :data:`POLICY_KINDS` for a task name (ValueError for an unknown task, as ``make_env``)."""
    kind = task_kind(task)
    if task == "short-corridor":
        return "corridor"
    return {"finite": "finite", "gym": "network", "dm_control": "tiles"}.get(kind) or _unsupported(task, kind)


def _unsupported(task: str, kind: str):
    raise ValueError(f"task {task!r} ({kind}) has no policy-gradient agent here; use a finite MDP, a gymnasium "
                     f"classic-control task or a dm-control task")


def logit_of(p: float) -> float:
    """``ln(p / (1 − p))``: the preference gap that gives a two-action softmax probability ``p``."""
    return math.log(p / (1.0 - p))


def corridor_action_features() -> TensorDictModule:
    """``observation -> action_features [*batch, 2, 2]``: ``x(s, left) = [0, 1]``, ``x(s, right) = [1, 0]`` in every
    state (Example 13.1: the agent cannot tell the states apart), and ``state_feature`` = 0, the constant
    feature of the critic ``v̂(s, w) = w``."""
    def features(observation):
        return (CORRIDOR_FEATURES.to(observation.device, torch.get_default_dtype()).expand(*observation.shape, 2, 2),
                torch.zeros_like(observation))
    return TensorDictModule(features, in_keys=["observation"], out_keys=["action_features", "state_feature"])


def setting_of_runs(settings: int, runs: int) -> torch.Tensor:
    """``[settings * runs]`` int64: the setting (block) of every run, ``0, 0, …, 1, 1, …``."""
    return torch.arange(settings).repeat_interleave(runs)


def per_run_step_sizes(module: torch.nn.Module, step_sizes: torch.Tensor) -> list:
    """Multiply the gradient of every per-run parameter of ``module`` (leading dim ``n_runs``) by its run's step
    size ``step_sizes [n_runs]``: run ``i``'s loss term weighted by ``α_i`` (see the module). Use with
    ``SGD(lr=1)``. The weights are put where each parameter is (register the hooks after moving the module).
    Returns the hook handles."""
    handles = []
    for parameter in module.parameters():
        if parameter.shape[:1] != step_sizes.shape:
            raise ValueError(f"per-run step sizes need parameters with a leading run dim of {len(step_sizes)}, got "
                             f"shape {list(parameter.shape)} (a network shared by all runs takes one step size)")
        weight = step_sizes.to(parameter.device, parameter.dtype).reshape(-1, *([1] * (parameter.ndim - 1)))
        handles.append(parameter.register_hook(lambda grad, weight=weight: grad * weight))
    return handles


@dataclasses.dataclass
class PolicyAgents:
    """A batch of policy-gradient agents on one task.

    Attributes:
        task: the task's name.
        kind: its :func:`policy_kind`.
        env: the batched env, ``batch_size = [n_runs]`` (actions discretized on dm-control).
        actor: the policy, a ``ProbabilisticActor`` reading ``observation`` and writing ``action`` and
            ``action_log_prob`` (features computed inside).
        critic: a module reading ``observation`` and writing ``state_value``, or None.
        n_runs: the env's batch (``settings * runs``).
        gamma: the discount.
        n_actions: the number of (discrete) actions.
        probe: inputs whose action probabilities the report shows (the corridor: its one feature row; a table:
            every state), or None where there is nothing to show (networks, tiles).
        actor_head: the module holding θ (the optimizer's and the checkpoint's).
        device: where the learner (actor, critic, probe) is; the env steps on the CPU (see the module).
        acting: the policy that acts in the CPU env: ``actor`` itself on the CPU, else its CPU copy (:meth:`to`).
    """

    task: str
    kind: str
    env: object
    actor: ProbabilisticActor
    critic: object | None
    n_runs: int
    gamma: float
    n_actions: int
    probe: object = None
    actor_head: torch.nn.Module | None = None
    device: torch.device = ACTING_DEVICE
    acting: torch.nn.Module | None = None

    def __post_init__(self):
        if self.actor_head is None:
            self.actor_head = policy_head(self.actor)
        if self.acting is None:
            self.acting = self.actor

    def to(self, device: torch.device | str) -> "PolicyAgents":
        """Move the learner -- the actor, the critic and the probe states -- to ``device`` (in place; returns
        self) and make :attr:`acting` its acting copy on the CPU (the actor itself when ``device`` is the CPU:
        nothing moves, nothing is copied). Call it before building the losses and optimizers.

        Raises:
            ValueError: a tile-coded policy (:data:`CPU_ONLY_KINDS`) on another device than the CPU.
        """
        device = torch.device(device)
        if device != ACTING_DEVICE and self.kind in CPU_ONLY_KINDS:
            raise ValueError(f"--device {device}: {self.task!r}'s tile-coded policy learns on the CPU only "
                             f"(use --device cpu)")
        self.actor = self.actor.to(device)
        if self.critic is not None:
            self.critic = self.critic.to(device)
        if self.probe is not None:
            self.probe = self.probe.to(device)
        self.device = device
        self.acting = acting_copy(self.actor, device)
        return self

    def sync_acting(self) -> None:
        """Copy the learner's actor into :attr:`acting` (one device-to-host copy per tensor; nothing on the CPU)."""
        copy_weights_(self.actor, self.acting)

    def probabilities(self) -> torch.Tensor | None:
        """``π(·|s)`` ``[n_runs, A]`` on the corridor, ``[n_runs, S, A]`` on a table; None otherwise. Read from
        the learner (its current weights, on its device), returned on the CPU (one copy; none on the CPU)."""
        if self.probe is None:
            return None
        with torch.no_grad():
            return policy_probabilities(self.actor, self.probe).to(ACTING_DEVICE)

    def state_dict(self) -> dict:
        """The learner's parameters, as CPU tensors (a checkpoint that loads with ``torch.load(weights_only=True)``
        on any machine)."""
        state = {"actor": _on_cpu(self.actor_head.state_dict())}
        if self.critic is not None:
            state["critic"] = _on_cpu(self.critic.state_dict())
        return state


def _on_cpu(state: dict) -> dict:
    return {name: value.to(ACTING_DEVICE) if isinstance(value, torch.Tensor) else value for name, value in state.items()}


def build_policy_agents(task: str, n_runs: int, *, seed: int = 0, baseline: bool = False, gamma: float | None = None,
                        max_steps: int | None = None, p_init: float | None = None, floor: float = 0.0, hidden: Sequence[int] = (64, 64),
                        action_bins: int = 3, action_repeat: int = 1, tilings: int = 8, tiles: int = 8,
                        groups: str = "pairs", state_critic: bool = False) -> PolicyAgents:
    """The env and modules of ``n_runs`` policy-gradient agents on ``task`` (see the module for what each kind gets).

    Args:
        task: a task name (``make_env``'s).
        n_runs: independent runs (the env's batch).
        seed: the env's seed (the network's initial weights come from torch's global generator: seed it first).
        baseline: also build a critic ``v̂(s, w)`` (zero at the start on the tables and linear heads).
        gamma: the discount; default: the task's own (finite MDPs), else 0.99.
        max_steps: the env's time limit (default: the task's own).
        p_init: the corridor only: the initial probability of "right" (default 0.5); elsewhere the policy starts
            uniform (tables, linear heads) or at a network's random initialisation.
        floor: finite MDPs: a :class:`~components.modules.PreferenceFloor` ε under the softmax (two actions: every
            probability at least ε, the reference code of S&B Figures 13.1-13.2); 0: none.
        hidden: the networks' hidden layers.
        action_bins, action_repeat, tilings, tiles, groups: dm-control: values per action dimension, control steps
            per agent step, and the tile coding (as ``sarsa_lambda``'s).
    """
    kind = policy_kind(task)
    critic = None
    if kind in ("corridor", "finite"):
        env = make_env(task, batch_size=[n_runs], seed=seed, max_steps=max_steps)
        gamma = env.gamma if gamma is None else gamma
        n_actions = env.n_actions
        if kind == "corridor":
            init = torch.zeros(n_runs, 2)
            init[:, 0] = logit_of(0.5 if p_init is None else p_init)  # θ_right − θ_left = logit p, split evenly
            init = init - init.mean(-1, keepdim=True)
            features = corridor_action_features()
            head = policy_head(action_feature_softmax_policy(2, 2, [n_runs], init=init))
            modules = [features, head]
            if baseline and state_critic:
                critic = VTable(env.n_states, [n_runs])
            elif baseline:
                critic = TensorDictSequential(features, VTable(1, [n_runs], observation_key="state_feature"))
            probe = TensorDict({"observation": torch.zeros(n_runs, dtype=torch.long)}, batch_size=[n_runs])
        else:
            head = policy_head(softmax_table_policy(env.n_states, n_actions, [n_runs]))
            modules = [head]
            critic = VTable(env.n_states, [n_runs]) if baseline else None
            states = torch.arange(env.n_states).expand(n_runs, env.n_states)
            probe = TensorDict({"observation": states}, batch_size=[n_runs, env.n_states])
        if floor:
            modules.append(PreferenceFloor(floor))
        actor = categorical_actor(TensorDictSequential(*modules), n_actions)
        return PolicyAgents(task, kind, env, actor, critic, n_runs, gamma, n_actions, probe, head)

    repeat = {"action_repeat": action_repeat} if action_repeat != 1 else {}
    env = make_env(task, batch_size=[n_runs], seed=seed, max_steps=max_steps, **repeat)
    env, n_actions = with_discrete_actions(env, action_bins)
    gamma = 0.99 if gamma is None else gamma
    dims = env.observation_spec["observation"].shape[-1]
    if floor:
        raise ValueError(f"floor is for the softmax policies of finite MDPs; {task!r} is not one")
    if kind == "network":  # one network per run (RunMLP): the runs are independent seeds, as on the tables
        actor = mlp_categorical_policy(dims, n_actions, hidden, runs=n_runs)
        critic = RunMLP(dims, 1, n_runs, hidden, out_key="state_value", squeeze=True) if baseline else None
        return PolicyAgents(task, kind, env, actor, critic, n_runs, gamma, n_actions)
    if task in TILE_RANGES:
        low, high = (torch.tensor(r, dtype=torch.float64) for r in TILE_RANGES[task])
    else:
        low, high = observation_ranges(env)
    coder = TileCoderGroups(low, high, tile_groups(len(low), groups, tilings, tiles, 65_536))
    actor = softmax_linear_policy(coder.n_features, n_actions, [n_runs], sparse=True, features=coder,
                                  feature_key=coder.out_keys[0])
    if baseline:
        critic = TensorDictSequential(coder, LinearV(coder.n_features, [n_runs], sparse=True,
                                                     feature_key=coder.out_keys[0]))
    return PolicyAgents(task, kind, env, actor, critic, n_runs, gamma, n_actions)


def step_size_optimizers(agents: PolicyAgents, alphas: Sequence[float], alphas_w: Sequence[float] | None, runs: int,
                         optimizer: str = "sgd") -> list:
    """The optimizers of a batch of ``len(alphas) * runs`` agents, block ``k`` of ``runs`` runs at step sizes
    ``alphas[k]`` (actor) and ``alphas_w[k]`` (critic; None: no critic step).

    ``"sgd"`` (every agent has parameters of its own, one set per run): SGD at lr = 1 with the step sizes as per-run gradient
    weights (:func:`per_run_step_sizes`), so every block learns at its own step size in one batch. ``"adam"``
    rescales every gradient, which undoes such weights: one block only, Adam at lr = α on the actor and α^w on
    the critic (each weight's update is its own, so per-run networks stay independent).
    """
    if optimizer not in ("sgd", "adam"):
        raise ValueError(f"optimizer must be sgd or adam, got {optimizer!r}")
    if optimizer == "sgd":
        actor_alphas = torch.tensor(list(alphas), dtype=torch.float64).repeat_interleave(runs)
        per_run_step_sizes(agents.actor_head, actor_alphas)
        optimizers = [torch.optim.SGD(agents.actor_head.parameters(), lr=1.0)]
        if agents.critic is not None and alphas_w is not None:
            critic_alphas = torch.tensor(list(alphas_w), dtype=torch.float64).repeat_interleave(runs)
            per_run_step_sizes(agents.critic, critic_alphas)
            optimizers.append(torch.optim.SGD(agents.critic.parameters(), lr=1.0))
        return optimizers
    if len(alphas) != 1:
        raise ValueError(f"{optimizer} takes one step size per batch of runs, got {len(alphas)}")
    make = {"adam": torch.optim.Adam, "sgd": torch.optim.SGD}[optimizer]
    optimizers = [make(agents.actor.parameters(), lr=alphas[0])]
    if agents.critic is not None and alphas_w is not None:
        optimizers.append(make(agents.critic.parameters(), lr=alphas_w[0]))
    return optimizers
