"""Q-networks for deep Q-learning: an MLP over a discrete action set, and a decoupled per-dimension head.

Lecture notes 001 and 004 ("Deep Q-learning", "Q-learning with function approximation") replace the
table or the linear head by a network ``Q(s, a; w)``, trained by the same semi-gradient step on
``½ (target − Q(s, a; w))²`` (Mnih et al. 2015). Two heads over a shared MLP trunk:

* :class:`MLPQ` -- one output per action of a discrete set, ``action_value`` ``[*B, A]``. On a
  dm-control task ``A`` is the number of *joint* bin combinations (``bins ** dims``,
  :class:`~components.envs.discretize.JointActionDiscretizer`), which grows exponentially with the
  action dimension: fine for cartpole (1 dimension), hopeless for a humanoid.
* :class:`DecoupledQ` -- one output per action *dimension* and bin, ``action_value`` ``[*B, D, K]``,
  with the joint value the mean over dimensions (DecQN, Seyde et al. 2023, eq. 3; the value
  decomposition of Sunehag et al. 2018 across "agents" that are action dimensions):

      ``Q(s, a) = (1/D) Σ_d Q_d(s, a_d)``.

  The greedy joint action is then the per-dimension argmax, and ``max_a Q(s, a) = (1/D) Σ_d max_k
  Q_d(s, k)``, so acting and bootstrapping cost ``D·K`` outputs instead of ``K^D``. The actions are
  per-dimension indices ``[*B, D]`` (:class:`~components.envs.discretize.FactorizedActionDiscretizer`).

Both can be **dueling** (Wang et al. 2016, eq. 9): a state-value stream ``V(s)`` and an advantage
stream, ``Q(s, a) = V(s) + A(s, a) − mean_a' A(s, a')`` (per dimension for the decoupled head, with
one shared ``V``). The mean, not the max, keeps the advantages identifiable and the optimisation
stable, as the paper recommends.

Both are TensorDict modules reading ``observation`` and writing ``action_value``, so they compose with
the kit's :class:`~components.modules.EpsilonGreedyActor` (which treats the dimension axis ``D`` of
the decoupled head as an extra batch axis: ε-greedy independently per dimension, as DecQN explores)
and with TorchRL's :class:`~torchrl.modules.QValueModule` (``action_space="categorical"``: an
argmax over the last axis). The trunk is TorchRL's :class:`torchrl.modules.MLP`; what TorchRL lacks is
the decoupled head (its ``DuelingMlpDQNet`` is joint only), hence this module.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase, dispatch
from tensordict.utils import NestedKey
from torch import nn
from torchrl.modules import MLP

from components.checks import check_count

__all__ = ["MLPQ", "DecoupledQ", "joint_action_value"]

_ACTIVATIONS = {"relu": nn.ReLU, "elu": nn.ELU, "tanh": nn.Tanh, "silu": nn.SiLU}


def joint_action_value(action_values: torch.Tensor, action: torch.Tensor, *, decoupled: bool) -> torch.Tensor:
    """``Q(s, a)`` of the chosen action from a head's output.

    * ``decoupled=False``: ``action_values`` ``[*B, A]``, ``action`` int ``[*B]`` -> ``action_values[..., a]``;
    * ``decoupled=True``: ``action_values`` ``[*B, D, K]``, ``action`` int ``[*B, D]`` ->
      ``(1/D) Σ_d action_values[..., d, a_d]`` (DecQN's mean over dimensions, Seyde et al. 2023 eq. 3).

    (The layout is a flag, not guessed from ranks: a joint head over a batch ``[*B, D]`` has the same ranks.)

    Raises:
        ValueError: ``action`` does not have the shape ``action_values.shape[:-1]``.
    """
    if action_values.shape[:-1] != action.shape or (decoupled and action.ndim < 1):
        layout = "[*B, D, K] with action [*B, D]" if decoupled else "[*B, A] with action [*B]"
        raise ValueError(f"action_values of shape {list(action_values.shape)} do not fit the action of shape "
                         f"{list(action.shape)}: a {'decoupled' if decoupled else 'joint'} head needs "
                         f"action_values {layout}")
    chosen = action_values.gather(-1, action.long().unsqueeze(-1)).squeeze(-1)
    return chosen.mean(-1) if decoupled else chosen


class _QHead(TensorDictModuleBase):
    """MLP trunk + (dueling) linear output, reading ``observation`` and writing ``action_value``."""

    decoupled = False  # read by ActionValueLoss: how Q(s, a) is formed from the output

    def __init__(self, observation_dim: int, out_shape: tuple[int, ...], hidden: Sequence[int], activation: str,
                 dueling: bool, observation_key: NestedKey, action_value_key: NestedKey):
        super().__init__()
        observation_dim = check_count(observation_dim, "observation_dim")
        hidden = tuple(hidden)
        if not hidden:
            raise ValueError("hidden must be a non-empty sequence of layer widths, got an empty one")
        hidden = tuple(check_count(width, f"hidden layer width (in hidden={list(hidden)})") for width in hidden)
        if activation not in _ACTIVATIONS:
            raise ValueError(f"activation must be one of {', '.join(map(repr, _ACTIVATIONS))}, got {activation!r}")
        self.observation_dim, self.out_shape, self.dueling = observation_dim, out_shape, bool(dueling)
        self.observation_key, self.action_value_key = observation_key, action_value_key
        self.in_keys, self.out_keys = [observation_key], [action_value_key]
        act = _ACTIVATIONS[activation]
        # The trunk ends with an activation: the output layers below read its features.
        self.trunk = MLP(in_features=observation_dim, out_features=hidden[-1], num_cells=list(hidden[:-1]),
                         activation_class=act, activate_last_layer=True)
        n_out = 1
        for size in out_shape:
            n_out *= size
        self.advantage = nn.Linear(hidden[-1], n_out)
        self.value = nn.Linear(hidden[-1], 1) if self.dueling else None

    def action_values(self, observation: torch.Tensor) -> torch.Tensor:
        """The head's output ``[*B, *out_shape]`` for observations ``[*B, observation_dim]``."""
        if observation.shape[-1:] != (self.observation_dim,):
            raise ValueError(f"{type(self).__name__} expects observations [..., {self.observation_dim}] in "
                             f"{self.observation_key!r}, got {list(observation.shape)}")
        features = self.trunk(observation.to(self.advantage.weight.dtype))
        out = self.advantage(features).unflatten(-1, self.out_shape)
        if self.dueling:  # Q = V + A − mean A (per dimension for the decoupled head)
            value = self.value(features).reshape(*features.shape[:-1], *([1] * len(self.out_shape)))
            out = value + out - out.mean(-1, keepdim=True)
        return out

    @dispatch(auto_batch_size=False)
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict.set(self.action_value_key, self.action_values(tensordict.get(self.observation_key)))
        return tensordict


class MLPQ(_QHead):
    """``Q(s, ·)`` over ``n_actions`` discrete actions: an MLP from ``observation`` to ``action_value`` ``[*B, A]``.

    Args:
        observation_dim: length of the flat observation.
        n_actions: number of discrete actions ``A`` (for a discretized dm-control task, the joint set's size).
        hidden: widths of the hidden layers (default two of 256, DQN-sized for state observations).
        activation: ``"relu"`` (default), ``"elu"``, ``"tanh"`` or ``"silu"``.
        dueling: ``Q = V + A − mean A`` (Wang et al. 2016).
        observation_key, action_value_key: keys read and written.

    Example:
        >>> q = MLPQ(5, 3)
        >>> q(TensorDict(observation=torch.zeros(4, 5), batch_size=[4]))["action_value"].shape
        torch.Size([4, 3])
    """

    def __init__(self, observation_dim: int, n_actions: int, hidden: Sequence[int] = (256, 256), *,
                 activation: str = "relu", dueling: bool = False, observation_key: NestedKey = "observation",
                 action_value_key: NestedKey = "action_value"):
        self.n_actions = check_count(n_actions, "n_actions")
        super().__init__(observation_dim, (self.n_actions,), hidden, activation, dueling, observation_key,
                         action_value_key)


class DecoupledQ(_QHead):
    """Per-dimension values ``Q_d(s, k)``: ``action_value`` ``[*B, D, K]``, ``Q(s, a) = mean_d Q_d(s, a_d)`` (DecQN).

    Args:
        observation_dim: length of the flat observation.
        action_dims: number of action dimensions ``D``.
        bins: bins per dimension ``K`` (3 for bang-off-bang ``{−1, 0, +1}``).
        hidden, activation, dueling, observation_key, action_value_key: as :class:`MLPQ`.

    Use :func:`joint_action_value` for ``Q(s, a)`` of an action ``[*B, D]``.
    """

    decoupled = True

    def __init__(self, observation_dim: int, action_dims: int, bins: int = 3, hidden: Sequence[int] = (256, 256), *,
                 activation: str = "relu", dueling: bool = False, observation_key: NestedKey = "observation",
                 action_value_key: NestedKey = "action_value"):
        self.action_dims = check_count(action_dims, "action_dims")
        self.bins = check_count(bins, "bins")
        super().__init__(observation_dim, (self.action_dims, self.bins), hidden, activation, dueling,
                         observation_key, action_value_key)
