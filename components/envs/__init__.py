"""Environments: finite MDPs that carry their model, the lectures' tasks, mountain car, gymnasium, dm-control, discretizers.

* :class:`FiniteModel` -- the tensors ``P[s, a, s']``, ``R[s, a, s']``, terminal mask, start distribution, γ.
* :class:`FiniteMDP` -- a batched TorchRL environment sampling from a model.
* :class:`GridWorld` -- a FiniteMDP built from a text map, which prints and draws itself.
* :func:`make_env` / :func:`list_tasks` -- the built-in tasks by name.
* :class:`DMControl` / :class:`GymClassic` -- dm-control suite tasks (``cartpole-swingup``, ...) and
  gymnasium's classic control (``MountainCar-v0``, ...) as fast TorchRL envs, built by :func:`make_env`.
* :class:`MountainCar` -- the book's mountain car (Example 10.1), batched pure torch.
* :mod:`~components.envs.discretize` -- action discretizers (joint, factorized, with the bounds among the
  bins) and a state discretizer as TorchRL transforms.
* :mod:`~components.envs.wrappers` -- a task as a value-based agent needs it: :func:`with_discrete_actions`,
  :func:`make_discrete_action_env` (the ``dqn`` recipe's action sets), :func:`make_tabular_env` (integer states and actions), :func:`observation_ranges`.
"""

# Before anything that imports tensordict: refuse the import order that segfaults (dm_control with EGL first).
from components._import_guard import check_import_order

check_import_order("components.envs")

from components.envs.blackjack import Blackjack, blackjack_decode, blackjack_model, blackjack_state, stick_from_policy
from components.envs.discretize import (
    FactorizedActionDiscretizer,
    JointActionDiscretizer,
    StateDiscretizer,
    estimate_ranges,
    observation_bounds,
)
from components.envs.finite_mdp import FiniteMDP
from components.envs.grid_world import GridLayout, GridWorld, build_grid_model
from components.envs.model import FiniteModel
from components.envs.mountain_car import MountainCar
from components.envs.dm_control import DMControl
from components.envs.gym_classic import GYM_CLASSIC_TASKS, GymClassic
from components.envs.wrappers import (CONTINUOUS_GAMMA, make_discrete_action_env, make_tabular_env, n_actions_of,
                                     observation_ranges, with_discrete_actions)
from components.envs.tasks import (
    TASKS,
    double_bandit_model,
    list_dm_control_tasks,
    list_gym_tasks,
    list_tasks,
    make_env,
    task_kind,
    random_walk_model,
    short_corridor_model,
)

__all__ = [
    "DMControl",
    "GymClassic",
    "GYM_CLASSIC_TASKS",
    "list_gym_tasks",
    "list_dm_control_tasks",
    "task_kind",
    "MountainCar",
    "JointActionDiscretizer",
    "FactorizedActionDiscretizer",
    "StateDiscretizer",
    "estimate_ranges",
    "observation_bounds",
    "CONTINUOUS_GAMMA",
    "make_tabular_env",
    "n_actions_of",
    "observation_ranges",
    "with_discrete_actions",
    "make_discrete_action_env",
    "FiniteModel",
    "FiniteMDP",
    "GridWorld",
    "GridLayout",
    "build_grid_model",
    "make_env",
    "list_tasks",
    "TASKS",
    "Blackjack",
    "blackjack_model",
    "blackjack_state",
    "blackjack_decode",
    "stick_from_policy",
    "random_walk_model",
    "short_corridor_model",
    "double_bandit_model",
]
