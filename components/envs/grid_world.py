"""Grid worlds from a text map: the 4x3 world of the notes, windy gridworld, cliff walking, and yours.

A map is a list of equal-length strings, row 0 at the top::

    ...+        '.' free cell          '#' wall (moves into it fail: the agent stays)
    .#.-        'S' start cell         'C' cliff (entering it pays ``cliff_reward`` and returns to start)
    S...        any character listed in ``terminal_rewards`` ends the episode on arrival with that
                reward added to the step's living reward ('+', '-', 'G', ...)

Dynamics (notes 001/003): an action moves the agent one cell in its direction with probability
``1 - noise`` and to each perpendicular direction with probability ``noise / 2`` ("80% North, 10% West,
10% East" is ``noise=0.2``); moving into a wall or off the grid leaves it where it is. Wind (Sutton &
Barto, Example 6.5) then pushes it ``wind[column]`` cells up, the column being the one it moved from;
with ``stochastic_wind`` (Exercise 6.10) the push is one more or one less than that with probability 1/3
each, in windy columns. Every step pays ``living_reward``.

With ``exit_action=True`` (the Berkeley CS188 variant of the notes) terminal cells do not end the
episode on arrival: from such a cell every action is "exit", which pays the cell's reward and moves to
one extra absorbing state, so that reward is discounted by one more γ.

Building a model loops over cells in Python once; stepping the resulting :class:`GridWorld` is the
vectorised :class:`~components.envs.FiniteMDP`.
"""

from __future__ import annotations

import dataclasses
import numbers
from collections.abc import Mapping, Sequence

import torch

from components.checks import check_finite_number
from components.envs.finite_mdp import FiniteMDP
from components.envs.model import FiniteModel

__all__ = ["GridLayout", "GridWorld", "build_grid_model", "MOVES"]

# (row change, column change); row 0 is the top of the map, so "up" is -1.
MOVES: dict[str, tuple[tuple[str, tuple[int, int]], ...]] = {
    "4": (("up", (-1, 0)), ("right", (0, 1)), ("down", (1, 0)), ("left", (0, -1))),
    "king": (
        ("up", (-1, 0)), ("right", (0, 1)), ("down", (1, 0)), ("left", (0, -1)),
        ("up-right", (-1, 1)), ("down-right", (1, 1)), ("down-left", (1, -1)), ("up-left", (-1, -1)),
    ),
}
MOVES["king+stay"] = MOVES["king"] + (("stay", (0, 0)),)

_ARROWS = {
    "up": "↑", "right": "→", "down": "↓", "left": "←", "up-right": "↗", "down-right": "↘",
    "down-left": "↙", "up-left": "↖", "stay": "·",
}


@dataclasses.dataclass(frozen=True)
class GridLayout:
    """Where each state of a grid MDP sits, for drawing and printing.

    Attributes:
        rows: the text map.
        cells: ``cells[s] = (row, col)`` of state ``s``; the absorbing exit state (if any) is ``None``.
        action_names: names of the moves, in action-index order.
        terminal_rewards: reward of each terminal/exit cell, by ``(row, col)``.
        exit_action: whether terminal cells are left by an exit action (CS188 style).
    """

    rows: tuple[str, ...]
    cells: tuple[tuple[int, int] | None, ...]
    action_names: tuple[str, ...]
    terminal_rewards: Mapping[tuple[int, int], float]
    exit_action: bool = False

    @property
    def height(self) -> int:
        return len(self.rows)

    @property
    def width(self) -> int:
        return len(self.rows[0])

    def state_of(self, row: int, col: int) -> int:
        """The state index of the cell at ``(row, col)``."""
        try:
            return self.cells.index((row, col))
        except ValueError:
            raise ValueError(f"cell ({row}, {col}) is not a state (a wall, cliff or outside the map)") from None

    def kind(self, row: int, col: int) -> str:
        return self.rows[row][col]

    def _terminal_label(self, row: int, col: int) -> str:
        """A terminal cell's reward ("+1", "-1"), or its map character when it pays nothing ("G")."""
        reward = self.terminal_rewards[(row, col)]
        return f"{reward:+g}" if reward != 0 else self.rows[row][col]

    # ------------------------------------------------------------------ text output
    def format_values(self, values, decimals: int = 3) -> str:
        """The values as a text grid (walls '#', cliff 'C'), rows as in the map."""
        values = torch.as_tensor(values).reshape(-1)
        width = decimals + 4
        lines = []
        for r, line in enumerate(self.rows):
            out = []
            for c, ch in enumerate(line):
                if (r, c) in self.cells:
                    state = self.cells.index((r, c))
                    if (r, c) in self.terminal_rewards and not self.exit_action:
                        text = f"[{self._terminal_label(r, c)}]"
                    else:
                        text = f"{values[state].item():.{decimals}f}"
                else:
                    text = "#" if ch == "#" else ch
                out.append(text.rjust(width))
            lines.append(" ".join(out))
        return "\n".join(lines)

    def format_policy(self, policy) -> str:
        """The greedy policy as arrows on a text grid; terminal cells show their reward."""
        policy = torch.as_tensor(policy).reshape(-1)
        lines = []
        for r, line in enumerate(self.rows):
            out = []
            for c, ch in enumerate(line):
                if (r, c) in self.terminal_rewards:
                    out.append("exit" if self.exit_action else self._terminal_label(r, c))
                elif (r, c) in self.cells:
                    out.append(_ARROWS[self.action_names[policy[self.cells.index((r, c))].item()]])
                else:
                    out.append(ch)
            lines.append(" ".join(s.center(4) for s in out).rstrip())
        return "\n".join(lines)

    # ------------------------------------------------------------------ picture
    def draw(self, values=None, policy=None, trajectory=None, ax=None, title: str | None = None,
             decimals: int = 2, visited=None):
        """Draw the grid with optional state values (colour and number), policy arrows and a trajectory.

        The start, terminal and cliff cells carry a small label ("start", "terminal", "cliff").

        Args:
            values: ``[S]`` state values.
            policy: ``[S]`` action indices (arrows are drawn on non-terminal cells).
            trajectory: a sequence of state indices (e.g. ``rollout["observation"]``); drawn as a line
                through the cell centres.
            ax: a matplotlib Axes to draw into; a new figure is made if None.
            visited: optional ``[S]`` bool, the states a learner has seen; the others are drawn as
                unvisited (grey, hatched, "—", no arrow) instead of by their untouched initial value.
        Returns:
            The matplotlib Figure.
        """
        import matplotlib.pyplot as plt
        from matplotlib import colors

        own_figure = ax is None
        if ax is None:
            fig, ax = plt.subplots(figsize=(0.9 * self.width + 1.2, 0.9 * self.height + 0.6))
        else:
            fig = ax.figure
        value_of, unvisited = {}, set()
        if visited is not None:
            visited = torch.as_tensor(visited).reshape(-1).bool()
            unvisited = {cell for state, cell in enumerate(self.cells)
                         if cell is not None and cell not in self.terminal_rewards and not visited[state]}
        if values is not None:
            values = torch.as_tensor(values, dtype=torch.float64).reshape(-1)
            for state, cell in enumerate(self.cells):
                if cell is not None and cell not in unvisited and not (cell in self.terminal_rewards and not self.exit_action):
                    value_of[cell] = values[state].item()
        shown = list(value_of.values()) + list(self.terminal_rewards.values())
        bound = max((abs(v) for v in shown), default=1.0) or 1.0
        norm = colors.TwoSlopeNorm(vmin=-bound, vcenter=0.0, vmax=bound)
        cmap = plt.get_cmap("RdYlGn")
        for r, line in enumerate(self.rows):
            for c, ch in enumerate(line):
                y = self.height - 1 - r  # row 0 at the top of the picture
                if ch == "#":
                    face = "0.35"
                elif ch == "C":
                    face = "0.15"
                elif (r, c) in self.terminal_rewards:
                    face = cmap(norm(self.terminal_rewards[(r, c)]))
                elif (r, c) in value_of:
                    face = cmap(norm(value_of[(r, c)]))
                else:
                    face = "0.88" if (r, c) in unvisited else "white"
                ax.add_patch(plt.Rectangle((c, y), 1, 1, facecolor=face, edgecolor="0.2", linewidth=1,
                                           hatch="//" if (r, c) in unvisited else None))
                tag = {"S": "start", "C": "cliff"}.get(ch) or ("terminal" if (r, c) in self.terminal_rewards else None)
                if tag:
                    ax.text(c + 0.05, y + 0.95, tag, ha="left", va="top", fontsize=6,
                            color="white" if ch == "C" else "black")
                label = None
                if (r, c) in self.terminal_rewards:
                    label = self._terminal_label(r, c)
                    if self.exit_action and (r, c) in value_of:
                        label = f"{value_of[(r, c)]:.{decimals}f}\nexit"
                elif (r, c) in value_of:
                    label = f"{value_of[(r, c)]:.{decimals}f}"
                elif (r, c) in unvisited:
                    label = "—"
                if label:
                    ax.text(c + 0.5, y + 0.3 if policy is not None else y + 0.5, label, ha="center",
                            va="center", fontsize=9 if "\n" not in label else 8, color="black")
        if policy is not None:
            policy = torch.as_tensor(policy).reshape(-1)
            for state, cell in enumerate(self.cells):
                if cell is None or cell in self.terminal_rewards or cell in unvisited:
                    continue
                r, c = cell
                name = self.action_names[int(policy[state])]
                dr, dc = dict(MOVES["king+stay"])[name]
                y = self.height - 1 - r
                if (dr, dc) == (0, 0):
                    ax.plot(c + 0.5, y + 0.65, "k.", markersize=6)
                else:
                    ax.annotate("", xy=(c + 0.5 + 0.28 * dc, y + 0.65 - 0.28 * dr),
                                xytext=(c + 0.5 - 0.12 * dc, y + 0.65 + 0.12 * dr),
                                arrowprops=dict(arrowstyle="->", lw=1.6, color="black"))
        if trajectory is not None:
            states = [int(s) for s in torch.as_tensor(trajectory).reshape(-1).tolist()]
            points = [self.cells[s] for s in states if self.cells[s] is not None]
            xs = [c + 0.5 for _, c in points]
            ys = [self.height - 1 - r + 0.5 for r, _ in points]
            ax.plot(xs, ys, "-o", color="tab:blue", alpha=0.7, linewidth=2, markersize=3)
        ax.set_xlim(0, self.width)
        ax.set_ylim(0, self.height)
        ax.set_aspect("equal")
        ax.set_xticks([])
        ax.set_yticks([])
        if title:
            ax.set_title(title, fontsize=10 if "\n" in title else None)
        if own_figure:  # room for a two-line title
            fig.tight_layout()
        return fig


def build_grid_model(
    rows: Sequence[str],
    *,
    terminal_rewards: Mapping[str, float] | None = None,
    living_reward: float = 0.0,
    noise: float = 0.0,
    moves: str = "4",
    wind: Sequence[int] | None = None,
    stochastic_wind: bool = False,
    cliff_reward: float = -100.0,
    exit_action: bool = False,
    gamma: float = 1.0,
) -> tuple[FiniteModel, GridLayout]:
    """Build the tensors ``P``, ``R`` of a grid world from its text map (see the module docstring).

    Returns:
        ``(model, layout)``: the checked :class:`FiniteModel` and the :class:`GridLayout` for drawing.

    Raises:
        ValueError: for ``rows`` given as one string, ragged rows, unknown characters, a
            ``terminal_rewards`` key that is not one character or is one of ``.#SC``, non-finite
            rewards, no free cell, ``noise`` outside [0, 1], an unknown ``moves`` set, or a ``wind``
            list whose length is not the map width or whose strengths are not integers.
    """
    if isinstance(rows, str):  # tuple("S..G") would be a map one column wide
        raise ValueError(f"rows must be a sequence of strings, one per row of the map (e.g. text.splitlines()), "
                         f"got one string {rows!r}")
    rows = tuple(rows)
    if not all(isinstance(row, str) for row in rows):
        raise ValueError(f"rows must be a sequence of strings, one per row of the map, got {rows!r}")
    terminal_rewards = dict(terminal_rewards or {})
    if not rows or any(len(r) != len(rows[0]) for r in rows) or not rows[0]:
        raise ValueError(f"rows must be non-empty strings of equal length, got lengths {[len(r) for r in rows]}")
    for key, reward in terminal_rewards.items():
        if not isinstance(key, str) or len(key) != 1 or key in ".#SC":
            raise ValueError(f"terminal_rewards keys must be single map characters other than '.', '#', 'S' and "
                             f"'C' (which mean free, wall, start and cliff), got {key!r}")
        check_finite_number(reward, f"terminal_rewards[{key!r}]")
    check_finite_number(living_reward, "living_reward")
    check_finite_number(cliff_reward, "cliff_reward")
    allowed = set(".#SC") | set(terminal_rewards)
    unknown = {ch for r in rows for ch in r} - allowed
    if unknown:
        raise ValueError(
            f"unknown map characters {sorted(unknown)}; allowed: '.', '#', 'S', 'C' and the keys of "
            f"terminal_rewards {sorted(terminal_rewards)}"
        )
    if not 0.0 <= noise <= 1.0:
        raise ValueError(f"noise must lie in [0, 1], got {noise}")
    if moves not in MOVES:
        raise ValueError(f"moves must be one of {sorted(MOVES)}, got {moves!r}")
    height, width = len(rows), len(rows[0])
    wind = tuple(wind) if wind is not None else (0,) * width
    if len(wind) != width:
        raise ValueError(f"wind must give one strength per column ({width}), got {len(wind)}")
    if any(isinstance(w, bool) or not isinstance(w, numbers.Integral) for w in wind):
        raise ValueError(f"wind must hold integer strengths (cells pushed up per step), got {list(wind)}")
    wind = tuple(int(w) for w in wind)

    cells = [(r, c) for r in range(height) for c in range(width) if rows[r][c] not in "#C"]
    if not cells:
        raise ValueError("the map has no free cell")
    starts = [cell for cell in cells if rows[cell[0]][cell[1]] == "S"]
    terminal_cells = {cell: float(terminal_rewards[rows[cell[0]][cell[1]]])
                      for cell in cells if rows[cell[0]][cell[1]] in terminal_rewards}
    has_cliff = any("C" in r for r in rows)
    if has_cliff and len(starts) != 1:
        raise ValueError("a map with cliff cells 'C' needs exactly one start cell 'S' to return to")
    state_cells: list[tuple[int, int] | None] = list(cells) + ([None] if exit_action else [])
    n_states = len(state_cells)
    index = {cell: s for s, cell in enumerate(cells)}
    move_list = MOVES[moves]
    n_actions = len(move_list)

    def blocked(r: int, c: int) -> bool:
        return not (0 <= r < height and 0 <= c < width) or rows[r][c] == "#"

    def move(cell, delta):
        r, c = cell[0] + delta[0], cell[1] + delta[1]
        return cell if blocked(r, c) else (r, c)

    def outcomes(cell, delta):
        """(probability, displacement) of the move and its slips."""
        if noise == 0 or delta == (0, 0):
            return [(1.0, delta)]
        left, right = (-delta[1], delta[0]), (delta[1], -delta[0])
        return [(1.0 - noise, delta), (noise / 2, left), (noise / 2, right)]

    def travel(cell, delta, strength):
        """Move, then let the wind push; returns (cell, fell_off_the_cliff)."""
        landed = move(cell, delta)
        for _ in range(abs(strength)):
            if rows[landed[0]][landed[1]] == "C":
                break
            landed = move(landed, (-1 if strength > 0 else 1, 0))
        return landed, rows[landed[0]][landed[1]] == "C"

    def pushes(col):
        strength = wind[col]
        if stochastic_wind and strength != 0:
            return [(1 / 3, strength - 1), (1 / 3, strength), (1 / 3, strength + 1)]
        return [(1.0, strength)]

    P = torch.zeros(n_states, n_actions, n_states, dtype=torch.float64)
    reward_mass = torch.zeros_like(P)  # Σ p·r per (s, a, s'); R = reward_mass / P
    terminal = torch.zeros(n_states, dtype=torch.bool)
    for cell, s in index.items():
        if cell in terminal_cells:
            if exit_action:  # every action exits, paying the cell's reward
                P[s, :, n_states - 1] = 1.0
                reward_mass[s, :, n_states - 1] = terminal_cells[cell]
            else:
                terminal[s] = True
            continue
        for a, (_, delta) in enumerate(move_list):
            for p_move, actual in outcomes(cell, delta):
                for p_wind, strength in pushes(cell[1]):
                    p = p_move * p_wind
                    if p == 0:
                        continue
                    landed, fell = travel(cell, actual, strength)
                    if fell:
                        landed, reward = starts[0], cliff_reward
                    else:
                        reward = living_reward
                        if landed in terminal_cells and not exit_action:
                            reward += terminal_cells[landed]
                    target = index[landed]
                    P[s, a, target] += p
                    reward_mass[s, a, target] += p * reward
    if exit_action:
        terminal[n_states - 1] = True
    R = torch.where(P > 0, reward_mass / P.clamp_min(1e-300), torch.zeros_like(P))

    initial = torch.zeros(n_states, dtype=torch.float64)
    if starts:
        for cell in starts:
            initial[index[cell]] = 1.0
    else:
        initial[:] = (~terminal).double()
        if exit_action:
            for cell in terminal_cells:
                initial[index[cell]] = 0.0
    if initial.sum() > 0:  # several start cells (or none: every free cell) share the start
        initial = initial / initial.sum()
    state_names = [f"({r},{c})" if cell is not None else "exited"
                   for cell in state_cells for r, c in [cell or (0, 0)]]
    action_names = [name for name, _ in move_list]
    model = FiniteModel.from_tensors(
        P.to(torch.get_default_dtype()), R.to(torch.get_default_dtype()), terminal, initial, gamma,
        state_names=state_names, action_names=action_names,
    )
    layout = GridLayout(
        rows=rows, cells=tuple(state_cells), action_names=tuple(action_names),
        terminal_rewards=terminal_cells, exit_action=exit_action,
    )
    return model, layout


class GridWorld(FiniteMDP):
    """A :class:`FiniteMDP` built from a text map; it prints and draws itself.

    Build one with :meth:`from_text`; ``env.layout`` says where each state sits, ``env.render(values,
    policy, trajectory)`` returns a matplotlib Figure, ``env.format_values`` / ``env.format_policy``
    give text tables.
    """

    def __init__(self, model: FiniteModel, layout: GridLayout, **env_kwargs):
        super().__init__(model, **env_kwargs)
        self.layout = layout

    @classmethod
    def from_text(cls, rows: Sequence[str], *, terminal_rewards=None, living_reward=0.0, noise=0.0,
                  moves="4", wind=None, stochastic_wind=False, cliff_reward=-100.0, exit_action=False,
                  gamma=1.0, **env_kwargs) -> "GridWorld":
        """Build a grid world from a text map; keyword arguments as :func:`build_grid_model`, plus
        the :class:`FiniteMDP` ones (``batch_size``, ``max_steps``, ``seed``, ``name``)."""
        model, layout = build_grid_model(
            rows, terminal_rewards=terminal_rewards, living_reward=living_reward, noise=noise,
            moves=moves, wind=wind, stochastic_wind=stochastic_wind, cliff_reward=cliff_reward,
            exit_action=exit_action, gamma=gamma,
        )
        return cls(model, layout, **env_kwargs)

    def render(self, values=None, policy=None, trajectory=None, ax=None, title=None, visited=None):
        return self.layout.draw(values=values, policy=policy, trajectory=trajectory, ax=ax,
                                title=title if title is not None else self.name, visited=visited)

    def format_values(self, values, decimals: int = 3) -> str:
        return self.layout.format_values(values, decimals)

    def describe(self, values=None, policy=None, decimals: int = 3) -> str:
        """The values and the greedy policy as text grids, laid out like the map."""
        parts = []
        if values is not None:
            parts.append("values:\n" + self.format_values(values, decimals))
        if policy is not None:
            parts.append("greedy policy:\n" + self.format_policy(policy))
        return "\n\n".join(parts)

    def format_policy(self, policy) -> str:
        return self.layout.format_policy(policy)
