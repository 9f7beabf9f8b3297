"""One runnable recipe per algorithm: ``python -m recipes <name> [flags]``.

A recipe is a module in this package whose name does not start with ``_``. It has

* a module docstring whose first line describes it in one line (shown by ``python -m recipes list``),
* a ``Config`` dataclass, a subclass of :class:`components.io.BaseConfig`,
* ``main(argv: list[str] | None = None) -> dict`` that parses ``argv`` into a ``Config``, runs,
  and returns the summary (the contents of ``summary.json``).

and reads top to bottom as ``Config`` -> ``build`` (the parts: env, network, actor, loss, optimizer or
updater) -> ``train`` (run them for the budget) -> ``report`` (curves, figures, the summary numbers) ->
``main`` (parse the flags, open the run folder, call the three). A recipe never imports another: what
several share is a component (``components.io.TDControlConfig``, ``components.loops.build_tabular_control``,
``components.io.reporting.report_control``, ...); ``tests/test_layers.py`` checks it. Where recipes are one
algorithm with other defaults (``sarsa``, ``expected_sarsa``, ``nstep_sarsa``, ``q_learning``), the steps
are written once, in :mod:`components.io.td_control`, and each recipe is its ``Config`` and ``main``.

Modules whose names start with ``_`` are helpers, not recipes.

This file imports nothing heavy: listing the recipes reads their docstrings from the source
files without importing them (no torch import), so ``python -m recipes list`` is quick.
"""

from __future__ import annotations

import ast
import difflib
import importlib
import importlib.util
import pkgutil

__all__ = ["UnknownRecipeError", "available_recipes", "load_recipe", "run_recipe"]


class UnknownRecipeError(ValueError):
    """The requested recipe does not exist. The message lists the recipes that do."""

    def __init__(self, name: str, available: list[str]):
        self.name = name
        self.available = available
        message = f"unknown recipe {name!r}."
        close = difflib.get_close_matches(name, available, n=1)
        if close:
            message += f" Did you mean {close[0]!r}?"
        message += " Available recipes: " + (", ".join(available) if available else "(none yet)")
        super().__init__(message)


def _description(module_name: str) -> str:
    """First line of the module docstring of ``recipes.<module_name>``, read from its source."""
    spec = importlib.util.find_spec(f"{__name__}.{module_name}")
    docstring = None
    if spec is not None and spec.origin and spec.origin.endswith(".py"):
        with open(spec.origin, encoding="utf-8") as file:
            docstring = ast.get_docstring(ast.parse(file.read()))
    else:  # no source file to read: import the module instead
        docstring = importlib.import_module(f"{__name__}.{module_name}").__doc__
    if not docstring or not docstring.strip():
        return "(no description)"
    return docstring.strip().splitlines()[0].strip()


def available_recipes() -> dict[str, str]:
    """Return ``{recipe name: one-line description}``, sorted by name."""
    names = sorted(
        info.name for info in pkgutil.iter_modules(__path__) if not info.name.startswith("_")
    )
    return {name: _description(name) for name in names}


def load_recipe(name: str):
    """Import and return the recipe module ``recipes.<name>``.

    ``-`` in ``name`` is read as ``_``, so ``value-iteration`` finds ``value_iteration``.

    Raises:
        UnknownRecipeError: if there is no such recipe (with a "did you mean" suggestion).
    """
    module_name = name.replace("-", "_")
    available = list(available_recipes())
    if module_name not in available:
        raise UnknownRecipeError(name, available)
    return importlib.import_module(f"{__name__}.{module_name}")


def run_recipe(name: str, argv: list[str] | None = None) -> dict:
    """Run recipe ``name`` with command-line arguments ``argv`` and return its summary.

    Example: ``run_recipe("value_iteration", ["--seed", "1", "--no-progress"])``.
    ``argv=None`` makes the recipe read ``sys.argv[1:]``; pass ``[]`` for the defaults.
    """
    module = load_recipe(name)
    if not callable(getattr(module, "main", None)):
        raise TypeError(f"recipe module {module.__name__} has no main(argv) function")
    return module.main(argv)
