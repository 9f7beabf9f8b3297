"""The built-in tasks by name: ``make_env("cliff-walking")``, ``make_env("cheetah-run")``, ``make_env("CartPole-v1")``.

Every recipe's ``--task`` flag goes through :func:`make_env`, which routes by name:

* the finite-MDP tasks of the lectures and the book (:data:`TASKS`, :func:`list_tasks`) -> :class:`FiniteMDP`;
* ``mountain-car``, the book's Mountain Car (Example 10.1) in pure torch -> :class:`~components.envs.mountain_car.MountainCar`;
* the gymnasium classic-control ids ``CartPole-v1``, ``MountainCar-v0``, ``Acrobot-v1``
  (:func:`list_gym_tasks`) -> :class:`~components.envs.gym_classic.GymClassic`;
* every dm-control suite task as ``domain-task`` (``cartpole-swingup``, ``ball_in_cup-catch``, ...;
  :func:`list_dm_control_tasks`) -> :class:`~components.envs.dm_control.DMControl`.

:func:`task_kind` says which of the four a name is. gymnasium and dm_control are imported only when
one of their tasks is built (or a name is unknown and the error lists every task).
"""

from __future__ import annotations

import dataclasses
import difflib
from collections.abc import Callable, Sequence

import torch

from torchrl.envs import EnvBase

from components.envs.blackjack import Blackjack
from components.envs.dm_control import list_dm_control_tasks
from components.envs.drift_corridor import drift_corridor_model
from components.envs.finite_mdp import FiniteMDP
from components.envs.grid_world import GridWorld
from components.envs.gym_classic import GYM_CLASSIC_TASKS
from components.envs.model import FiniteModel

__all__ = ["TaskInfo", "TASKS", "make_env", "list_tasks", "list_gym_tasks", "list_dm_control_tasks", "task_kind",
           "random_walk_model", "short_corridor_model", "double_bandit_model", "GRID_4X3", "WINDY_GRID",
           "WINDY_WIND", "CLIFF_GRID"]

GRID_4X3 = ("...+", ".#.-", "S...")
"""The 4x3 world of the notes (AIMA Fig. 17.1): start bottom-left, +1 and -1 exits on the right."""

WINDY_GRID = (
    "..........",
    "..........",
    "..........",
    "S......G..",
    "..........",
    "..........",
    "..........",
)
WINDY_WIND = (0, 0, 0, 1, 1, 1, 2, 2, 1, 0)
"""Sutton & Barto Example 6.5: 7x10 grid, upward wind strength per column."""

CLIFF_GRID = (
    "............",
    "............",
    "............",
    "SCCCCCCCCCCG",
)
"""Sutton & Barto Example 6.6: 4x12 grid, the cliff along the bottom edge between start and goal."""


def random_walk_model(n_states: int = 5) -> FiniteModel:
    """The random walk of Sutton & Barto Example 6.2 (5 states) and §7.1 (19 states).

    States ``0`` and ``n+1`` are terminal; the walk starts in the centre and moves left or right with
    probability 1/2 (one action: the process has no choice, it is a Markov reward process). With 5
    states the right end pays +1 and the left 0, so the true values are 1/6, ..., 5/6; with any other
    number the left end pays -1 (the book's 19-state walk, true values -0.9, ..., 0.9).
    """
    if n_states < 1 or n_states % 2 == 0:
        raise ValueError(f"n_states must be a positive odd number (the walk starts in the centre), got {n_states}")
    S = n_states + 2
    P = torch.zeros(S, 1, S)
    R = torch.zeros(S, 1, S)
    for s in range(1, n_states + 1):
        P[s, 0, s - 1] = P[s, 0, s + 1] = 0.5
    R[n_states, 0, S - 1] = 1.0
    R[1, 0, 0] = 0.0 if n_states == 5 else -1.0
    terminal = torch.zeros(S, dtype=torch.bool)
    terminal[[0, S - 1]] = True
    initial = torch.zeros(S)
    initial[(S - 1) // 2] = 1.0
    letters = [chr(ord("A") + i) for i in range(n_states)] if n_states <= 26 else [str(i) for i in range(1, n_states + 1)]
    return FiniteModel.from_tensors(P, R, terminal, initial, gamma=1.0,
                                    state_names=["left end", *letters, "right end"], action_names=["step"])


def short_corridor_model() -> FiniteModel:
    """Short corridor with switched actions (Sutton & Barto Example 13.1).

    Three non-terminal states and a goal; reward -1 per step, γ = 1. In the first and third states
    "right" moves right and "left" moves left (left in the first state bumps into the wall); in the
    second state the actions are switched. In the book the agent cannot tell the states apart -- a
    policy-gradient recipe feeds it a constant feature; the environment still reports the true state.
    If "right" has probability ``p`` in every state, the start state is worth ``v(p) = (2p - 4) / (p (1 - p))``,
    best at ``p* = 2 - √2 ≈ 0.586`` with ``v(p*) = -(6 + 4√2) ≈ -11.657``
    (:func:`components.planning.short_corridor_start_value`).
    """
    S, LEFT, RIGHT = 4, 0, 1
    P = torch.zeros(S, 2, S)
    P[0, LEFT, 0] = P[0, RIGHT, 1] = 1.0
    P[1, LEFT, 2] = P[1, RIGHT, 0] = 1.0
    P[2, LEFT, 1] = P[2, RIGHT, 3] = 1.0
    terminal = torch.tensor([False, False, False, True])
    initial = torch.tensor([1.0, 0.0, 0.0, 0.0])
    return FiniteModel.from_tensors(P, -torch.ones(S, 2), terminal, initial, gamma=1.0,
                                    state_names=["S1", "S2 (switched)", "S3", "G"], action_names=["left", "right"])


def double_bandit_model() -> FiniteModel:
    """The double-bandit MDP of note 003 (Berkeley CS188).

    Two states, Win and Lose, that behave identically, and two actions: Blue pays $1 for sure; Red pays
    $2 with probability 0.75 and $0 with probability 0.25. The state records the last outcome (Red's
    win or Blue → Win, Red's loss → Lose). No discount, 100 time steps (the task's ``max_steps``):
    100-step value iteration gives both states the value 150 (always Red) against Blue's 100.
    """
    WIN, LOSE, BLUE, RED = 0, 1, 0, 1
    P = torch.zeros(2, 2, 2)
    R = torch.zeros(2, 2, 2)
    P[:, BLUE, WIN] = 1.0
    R[:, BLUE, WIN] = 1.0
    P[:, RED, WIN], P[:, RED, LOSE] = 0.75, 0.25
    R[:, RED, WIN] = 2.0
    return FiniteModel.from_tensors(P, R, None, torch.tensor([1.0, 0.0]), gamma=1.0,
                                    state_names=["Win", "Lose"], action_names=["blue", "red"])


@dataclasses.dataclass(frozen=True)
class TaskInfo:
    """A named task: how to build it and a sentence about it."""

    name: str
    description: str
    build: Callable[..., FiniteMDP]
    max_steps: int | None = None
    grid: bool = False


def _grid(rows, **kwargs):
    def build(**env_kwargs):
        return GridWorld.from_text(rows, **kwargs, **env_kwargs)

    return build


def _tensors(model_fn):
    def build(**env_kwargs):
        return FiniteMDP(model_fn(), **env_kwargs)

    return build


_ALL_TASKS = [
    TaskInfo("gridworld-4x3", "4x3 stochastic grid of the notes: 0.8 intended / 0.1 each side, living reward -0.04, "
             "+1/-1 terminals, gamma 1", _grid(GRID_4X3, terminal_rewards={"+": 1.0, "-": -1.0},
                                               living_reward=-0.04, noise=0.2, gamma=1.0), grid=True),
    TaskInfo("gridworld-4x3-exit", "4x3 grid, CS188 variant: exit action from the +1/-1 cells, noise 0.2, gamma 0.9, "
             "living reward 0", _grid(GRID_4X3, terminal_rewards={"+": 1.0, "-": -1.0}, living_reward=0.0,
                                      noise=0.2, exit_action=True, gamma=0.9), grid=True),
    TaskInfo("windy-gridworld", "Sutton & Barto Example 6.5: 7x10 grid with upward wind, 4 moves, -1 per step",
             _grid(WINDY_GRID, terminal_rewards={"G": 0.0}, living_reward=-1.0, wind=WINDY_WIND), grid=True),
    TaskInfo("windy-gridworld-king", "windy gridworld with king's moves (Exercise 6.9, 8 moves)",
             _grid(WINDY_GRID, terminal_rewards={"G": 0.0}, living_reward=-1.0, wind=WINDY_WIND, moves="king"),
             grid=True),
    TaskInfo("windy-gridworld-stochastic", "windy gridworld, king's moves, stochastic wind (Exercise 6.10)",
             _grid(WINDY_GRID, terminal_rewards={"G": 0.0}, living_reward=-1.0, wind=WINDY_WIND, moves="king",
                   stochastic_wind=True), grid=True),
    TaskInfo("cliff-walking", "Sutton & Barto Example 6.6: 4x12 grid, -1 per step, -100 and back to start off the cliff",
             _grid(CLIFF_GRID, terminal_rewards={"G": 0.0}, living_reward=-1.0, cliff_reward=-100.0), grid=True),
    TaskInfo("random-walk-5", "Sutton & Barto Example 6.2: 5-state random walk, +1 on the right, true values k/6",
             _tensors(lambda: random_walk_model(5))),
    TaskInfo("random-walk-19", "Sutton & Barto §7.1: 19-state random walk, -1 left / +1 right",
             _tensors(lambda: random_walk_model(19))),
    TaskInfo("short-corridor", "Sutton & Barto Example 13.1: short corridor with switched actions, -1 per step",
             _tensors(short_corridor_model)),
    TaskInfo("double-bandit", "note 003's double bandit: blue $1 or red $2 w.p. 0.75, 100 steps, no discount",
             _tensors(double_bandit_model), max_steps=100),
    TaskInfo("drift-corridor", "imitation learning's covariate shift: 16 steps along a road whose verge drifts out "
             "into a ditch, +1 per step on the road", _tensors(drift_corridor_model)),
    TaskInfo("blackjack", "Sutton & Barto Example 5.1, infinite deck, exact model (player sum, dealer card, usable ace)",
             Blackjack),
]
TASKS: dict[str, TaskInfo] = {task.name: task for task in _ALL_TASKS}


def list_tasks() -> dict[str, str]:
    """Task name -> one-line description, for every built-in finite-MDP task."""
    return {name: task.description for name, task in TASKS.items()}


def list_gym_tasks() -> dict[str, str]:
    """gymnasium id -> one-line description, for the classic-control tasks :func:`make_env` builds."""
    return dict(GYM_CLASSIC_TASKS)


def task_kind(task: str) -> str:
    """``"finite"``, ``"mountain_car"``, ``"gym"`` or ``"dm_control"``: which family a task name belongs to.

    Raises:
        ValueError: for an unknown name (as :func:`make_env`).
    """
    if task in TASKS:
        return "finite"
    if task == "mountain-car":
        return "mountain_car"
    if task in GYM_CLASSIC_TASKS:
        return "gym"
    if isinstance(task, str) and "-" in task and task in list_dm_control_tasks():
        return "dm_control"
    names = [*TASKS, "mountain-car", *GYM_CLASSIC_TASKS, *list_dm_control_tasks()]
    close = difflib.get_close_matches(str(task), names, n=3)
    hint = f" Did you mean {', '.join(repr(c) for c in close)}?" if close else ""
    raise ValueError(f"unknown task {task!r}.{hint} Available tasks: {', '.join(TASKS)}; mountain-car; "
                     f"gymnasium classic control: {', '.join(GYM_CLASSIC_TASKS)}; "
                     f"dm-control suite: {', '.join(list_dm_control_tasks())}")


def make_env(task: str, batch_size: Sequence[int] | int = (), *, seed: int | None = 0,
             max_steps: int | None = None, **kwargs) -> EnvBase:
    """Build a built-in task by name: a finite MDP, a gymnasium classic-control task or a dm-control task.

    Args:
        task: a name from :func:`list_tasks` (e.g. ``"gridworld-4x3"``), :func:`list_gym_tasks`
            (``"CartPole-v1"``) or :func:`list_dm_control_tasks` (``"cheetah-run"``).
        batch_size: independent copies, e.g. ``100`` or ``[100]`` for 100 runs.
        seed: seed of the environment's random generator(s).
        max_steps: time limit per episode (truncation); default: the task's own (among the finite
            MDPs only ``double-bandit`` has one, 100 steps; gymnasium's ``max_episode_steps``;
            dm-control's time limit, 1000 steps for most tasks).
        **kwargs: passed on to :class:`~components.envs.dm_control.DMControl` (``action_repeat``,
            ``task_kwargs``, ``environment_kwargs``, ``device``) or :class:`~components.envs.gym_classic.GymClassic`
            (``make_kwargs``, ``device``); finite MDPs take none.

    Raises:
        ValueError: for an unknown task name, listing the known ones and suggesting the closest.
    """
    kind = task_kind(task)
    if isinstance(batch_size, int):
        batch_size = (batch_size,)
    if kind == "dm_control":
        from components.envs.dm_control import DMControl

        return DMControl(task, tuple(batch_size), seed=seed, max_steps=max_steps, **kwargs)
    if kind == "mountain_car":
        if kwargs:
            raise TypeError(f"make_env('mountain-car') takes no extra arguments, got {', '.join(kwargs)}")
        from components.envs.mountain_car import MountainCar

        return MountainCar(tuple(batch_size), max_steps=max_steps, seed=0 if seed is None else seed)
    if kind == "gym":
        from components.envs.gym_classic import GymClassic

        return GymClassic(task, tuple(batch_size), seed=seed, max_steps=max_steps, **kwargs)
    if kwargs:
        raise TypeError(f"make_env({task!r}): finite-MDP tasks take no extra arguments, got {', '.join(kwargs)}")
    info = TASKS[task]
    return info.build(batch_size=tuple(batch_size), seed=seed,
                      max_steps=max_steps if max_steps is not None else info.max_steps, name=task)
