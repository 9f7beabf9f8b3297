"""The built-in finite-MDP tasks of the lectures and the book, by name: ``make_env("cliff-walking")``.

Every recipe's ``--task`` flag goes through :func:`make_env`; :func:`list_tasks` says what exists.
"""

from __future__ import annotations

import dataclasses
import difflib
from collections.abc import Callable, Sequence

import torch

from components.envs.blackjack import Blackjack
from components.envs.finite_mdp import FiniteMDP
from components.envs.grid_world import GridWorld
from components.envs.model import FiniteModel

__all__ = ["TaskInfo", "TASKS", "make_env", "list_tasks", "random_walk_model", "short_corridor_model",
           "double_bandit_model", "GRID_4X3", "WINDY_GRID", "WINDY_WIND", "CLIFF_GRID"]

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
    TaskInfo("blackjack", "Sutton & Barto Example 5.1, infinite deck, exact model (player sum, dealer card, usable ace)",
             Blackjack),
]
TASKS: dict[str, TaskInfo] = {task.name: task for task in _ALL_TASKS}


def list_tasks() -> dict[str, str]:
    """Task name -> one-line description, for every built-in finite-MDP task."""
    return {name: task.description for name, task in TASKS.items()}


def make_env(task: str, batch_size: Sequence[int] | int = (), *, seed: int | None = 0,
             max_steps: int | None = None) -> FiniteMDP:
    """Build a built-in task by name.

    Args:
        task: a name from :func:`list_tasks`, e.g. ``"gridworld-4x3"``.
        batch_size: independent copies, e.g. ``100`` or ``[100]`` for 100 runs.
        seed: seed of the environment's random generator.
        max_steps: time limit per episode (truncation); default: the task's own (only
            ``double-bandit`` has one, 100 steps).

    Raises:
        ValueError: for an unknown task name, listing the known ones.
    """
    if task not in TASKS:
        close = difflib.get_close_matches(str(task), TASKS, n=3)
        hint = f" Did you mean {', '.join(repr(c) for c in close)}?" if close else ""
        raise ValueError(f"unknown task {task!r}.{hint} Available tasks: {', '.join(TASKS)}")
    info = TASKS[task]
    if isinstance(batch_size, int):
        batch_size = (batch_size,)
    return info.build(batch_size=tuple(batch_size), seed=seed,
                      max_steps=max_steps if max_steps is not None else info.max_steps, name=task)
