"""Learners for imitation on finite MDPs: a softmax table over what the learner sees, with a per-step error ε, evaluated exactly.

Ross & Bagnell's analysis of behaviour cloning (2010, §2; Ross, Gordon & Bagnell, 2011, §2) is about a
learner that, in the states it was trained on, disagrees with the expert with probability ε at every step.
A tabular learner trained to convergence never does (it recovers the expert's table exactly), so the
learner here can be given that error explicitly: :class:`UniformActionMixture` turns its logits into those of

``π_ε(a|s) = (1 − ε) softmax_a h(s, a) + ε / A``

-- with probability ε it takes a uniformly random action ("a trembling hand"), so even where it has learned
the expert's action it takes another with probability ``ε (A − 1) / A``. The mixture is part of the actor,
so behaviour cloning fits it, DAgger runs it and the exact evaluation scores it, all the same policy.

:func:`softmax_table_learner` builds the learner: an optional lookup from the state to what the learner
sees (e.g. :func:`~components.envs.drift_corridor.drift_corridor_offsets`, the road without the time), the
kit's :class:`~components.modules.QTable` of preferences (one table per run, ``[n_runs, n_obs, A]``) and the
mixture, as one :func:`~components.modules.categorical_actor`. :func:`exact_policy_value` is the learner's
``J = Σ_s d_0(s) v_π(s)`` on the finite model (:func:`~components.planning.policy_objective`, one linear
solve): curves of it carry no sampling noise.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictModuleBase, TensorDictSequential, dispatch
from tensordict.utils import NestedKey

from components.checks import check_count, check_unit_interval
from components.envs.model import FiniteModel
from components.loops.devices import module_device
from components.modules.policies import categorical_actor, policy_probabilities
from components.modules.tables import QTable
from components.planning.policy_gradient import policy_objective

__all__ = ["UniformActionMixture", "softmax_table_learner", "learner_table", "exact_policy_value",
           "state_probabilities"]


class UniformActionMixture(TensorDictModuleBase):
    """Replace ``logits`` by ``log((1 − ε) softmax(logits) + ε / A)``: a uniformly random action with probability ε.

    Args:
        error: ε in [0, 1] (0: the logits' own softmax, up to a log-softmax shift).
        logits_key: the key read and overwritten.
    """

    def __init__(self, error: float, *, logits_key: NestedKey = "logits"):
        super().__init__()
        self.error = check_unit_interval(error, "error")
        self.logits_key = logits_key
        self.in_keys = [logits_key]
        self.out_keys = [logits_key]

    @dispatch(auto_batch_size=False)
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        logits = tensordict.get(self.logits_key)
        log_softmax = torch.log_softmax(logits, -1)
        if self.error == 1.0:
            log_softmax = torch.full_like(log_softmax, -math.log(logits.shape[-1]))
        elif self.error > 0.0:
            uniform = torch.full_like(log_softmax, math.log(self.error / logits.shape[-1]))
            log_softmax = torch.logaddexp(log_softmax + math.log1p(-self.error), uniform)
        tensordict.set(self.logits_key, log_softmax)
        return tensordict


def softmax_table_learner(n_observations: int, n_actions: int, batch_shape: Sequence[int] | torch.Size = (), *,
                          error: float = 0.0, observation_map: torch.Tensor | None = None,
                          observation_key: NestedKey = "observation") -> TensorDictModuleBase:
    """A softmax table learner ``π_ε(a|o) = (1 − ε) softmax_a θ[o, a] + ε / A``, ``o = observation_map[s]`` or ``s``.

    Args:
        n_observations: rows of the table (the states, or what ``observation_map`` maps them to).
        n_actions: ``A``.
        batch_shape: independent runs, ``[n_runs]``: one table each.
        error: the per-step error ε in [0, 1] of :class:`UniformActionMixture` (0: the plain softmax table,
            as :func:`~components.modules.softmax_table_policy`).
        observation_map: optional int64 ``[S]``: what the learner sees in state ``s`` (read from
            ``observation_key``, written under ``"learner_observation"``).
        observation_key: the key holding the state.

    Returns:
        a ``ProbabilisticActor`` writing ``logits``, ``action`` and ``action_log_prob``;
        :func:`learner_table` gives its θ ``[*batch_shape, n_observations, A]`` (initially 0: uniform).
    """
    n_observations = check_count(n_observations, "n_observations")
    n_actions = check_count(n_actions, "n_actions")
    modules = []
    table_key = observation_key
    if observation_map is not None:
        observation_map = torch.as_tensor(observation_map, dtype=torch.long)
        if observation_map.ndim != 1 or observation_map.numel() == 0 or not (
                0 <= int(observation_map.min()) and int(observation_map.max()) < n_observations):
            raise ValueError(f"observation_map must be an int64 table [S] of observations in [0, {n_observations - 1}]")
        modules.append(TensorDictModule(_Lookup(observation_map), in_keys=[observation_key],
                                        out_keys=["learner_observation"]))
        table_key = "learner_observation"
    modules.append(QTable(n_observations, n_actions, batch_shape, observation_key=table_key, out_key="logits"))
    modules.append(UniformActionMixture(error))
    return categorical_actor(TensorDictSequential(*modules), n_actions)


class _Lookup(torch.nn.Module):
    def __init__(self, table: torch.Tensor):
        super().__init__()
        self.register_buffer("table", table)

    def forward(self, state: torch.Tensor) -> torch.Tensor:
        return self.table[state]


def learner_table(actor) -> torch.Tensor:
    """The preference table θ of a learner built from a :class:`~components.modules.QTable` (the first one in it)."""
    for module in actor.modules():
        if isinstance(module, QTable):
            return module.table
    raise ValueError(f"actor has no QTable: {type(actor).__name__} is not a table learner")


def state_probabilities(actor, n_states: int, run_shape: Sequence[int] | torch.Size = ()) -> torch.Tensor:
    """``π(·|s)`` of ``actor`` in every state ``s = 0..S−1``, ``[*run_shape, S, A]`` (states under ``observation``)."""
    n_states = check_count(n_states, "n_states")
    states = torch.arange(n_states, device=module_device(actor)).expand(*run_shape, n_states)  # where the actor computes
    return policy_probabilities(actor, TensorDict({"observation": states}, batch_size=states.shape))


def exact_policy_value(model: FiniteModel, actor, run_shape: Sequence[int] | torch.Size = ()) -> torch.Tensor:
    """The learner's exact ``J = Σ_s d_0(s) v_π(s)`` on ``model``, ``[*run_shape]`` (no sampling: one linear solve).

    :func:`state_probabilities` of the actor, then :func:`~components.planning.policy_objective` (Sutton &
    Barto, 2nd ed., §4.1, eq. 4.4 solved at once; §13.2, eq. 13.4).
    """
    with torch.no_grad():
        probabilities = state_probabilities(actor, model.n_states, run_shape).to(model.P.device)
        return policy_objective(model, probabilities)
