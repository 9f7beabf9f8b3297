"""The house reads in one direction: which room may import which (docs/design.rst).

The main line is functional -> modules -> objectives -> loops -> io -> recipes: a room imports only the
rooms before it. envs, planning and data stand beside it and never import loops or io; objectives never
import envs (a loss works on data, whatever env made it); components/checks.py, text.py and
_import_guard.py are shared by every room and import none. Recipes only assemble: no recipe imports
another (what two recipes share is a component). The imports are read from the source (ast), not run.
"""

from __future__ import annotations

import ast
import pathlib

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]

MAIN_LINE = ("functional", "modules", "objectives", "loops", "io")
BESIDE = ("envs", "planning", "data")
SHARED = ("checks", "text", "_import_guard")

#: (room, room it must not import, why)
FORBIDDEN = [
    *((room, later, "the main line runs functional -> modules -> objectives -> loops -> io")
      for i, room in enumerate(MAIN_LINE) for later in MAIN_LINE[i + 1:]),
    *((room, top, "envs, planning and data stand beside the main line, below loops and io")
      for room in BESIDE for top in ("loops", "io")),
    ("objectives", "envs", "a loss works on data, whatever env made it"),
    ("modules", "envs", "a module works on tensors, whatever env made them"),
    ("functional", "envs", "the functional layer is pure tensor math"),
    *((shared, room, "the shared modules serve every room") for shared in SHARED for room in MAIN_LINE + BESIDE),
    # imitation (experts, demonstrations, BC, DAgger) assembles envs, planning, modules and data, and writes no run folder
    *((room, "imitation", "imitation learning is built from the rooms below it, none of which needs it")
      for room in ("functional", "modules", "objectives", "envs", "planning", "data", *SHARED)),
    ("imitation", "io", "imitation learning returns its records; io saves them"),
]


def room_of(module: str) -> str | None:
    """``components.loops.online`` -> ``loops``; ``recipes.sarsa`` -> ``recipes``; anything else -> None."""
    parts = module.split(".")
    if parts[0] == "recipes":
        return "recipes"
    if parts[0] != "components" or len(parts) == 1:
        return None
    return parts[1]


def imported_modules(path: pathlib.Path, root: pathlib.Path = ROOT):
    """``(line, absolute module name)`` of every import in the file (relative imports resolved)."""
    parts = list(path.relative_to(root).with_suffix("").parts)
    package = parts[:-1]  # the package the file lives in (for __init__.py: its own)
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield node.lineno, alias.name
        elif isinstance(node, ast.ImportFrom):
            base = package[: len(package) - node.level + 1] if node.level else []
            module = ".".join(base + ([node.module] if node.module else []))
            yield node.lineno, module
            for alias in node.names:  # `from components import loops`, `from recipes import sarsa`
                yield node.lineno, f"{module}.{alias.name}"


def component_violations(root: pathlib.Path = ROOT) -> list[str]:
    rules = {(room, other): why for room, other, why in FORBIDDEN}
    violations = []
    for path in sorted((root / "components").rglob("*.py")):
        relative = path.relative_to(root)
        room = relative.parts[1].removesuffix(".py")
        for line, module in imported_modules(path, root):
            other = room_of(module)
            if other == "recipes":
                violations.append(f"{relative}:{line} imports {module}: components never import recipes")
            elif other and other != room and (room, other) in rules:
                violations.append(f"{relative}:{line} imports {module}: {room} must not import {other} "
                                  f"({rules[room, other]})")
    return violations


def recipe_violations(root: pathlib.Path = ROOT) -> list[str]:
    files = sorted(path for path in (root / "recipes").glob("*.py") if not path.name.startswith("_"))
    recipes = {path.stem for path in files}
    violations = []
    for path in files:
        seen = set()
        for line, module in imported_modules(path, root):
            parts = module.split(".")
            if parts[0] == "recipes" and len(parts) > 1 and parts[1] in recipes and parts[1] != path.stem \
                    and line not in seen:
                seen.add(line)
                violations.append(f"recipes/{path.name}:{line} imports recipes.{parts[1]}: what two recipes share "
                                  "belongs in components (io/reporting.py, io/config.py, loops/...)")
    return violations


def test_every_component_imports_only_the_rooms_below_it():
    violations = component_violations()
    assert not violations, "\n".join(violations)


def test_no_recipe_imports_another_recipe():
    violations = recipe_violations()
    assert not violations, "\n".join(violations)


@pytest.mark.parametrize("source, found", [
    ("from recipes.sarsa import Config\n", True),
    ("from recipes import sarsa\n", True),
    ("import recipes.sarsa as s\n", True),
    ("from recipes import run_recipe\n", False),
    ("from components.io import RunDir\n", False),
])
def test_the_recipe_check_sees_every_import_form(tmp_path, source, found):
    (tmp_path / "recipes").mkdir()
    (tmp_path / "recipes" / "x.py").write_text(source)
    (tmp_path / "recipes" / "sarsa.py").write_text("")
    assert bool(recipe_violations(tmp_path)) == found


@pytest.mark.parametrize("room, source, found", [
    ("objectives", "from components.envs import make_env\n", True),
    ("loops", "from components.io.rundir import RunDir\n", True),
    ("loops", "from ..io import RunDir\n", True),
    ("functional", "from components import modules\n", True),
    ("envs", "from components.loops import seed_everything\n", True),
    ("io", "from components.loops import seed_everything\n", False),
    ("objectives", "from components.functional import td_errors\n", False),
    ("planning", "from components.imitation import dagger\n", True),
    ("imitation", "from components.planning import value_iteration\n", False),
])
def test_the_room_check_sees_a_wrong_import(tmp_path, room, source, found):
    (tmp_path / "components" / room).mkdir(parents=True)
    (tmp_path / "components" / room / "x.py").write_text(source)
    assert bool(component_violations(tmp_path)) == found
