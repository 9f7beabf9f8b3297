"""Command line for the recipes: ``python -m recipes list`` or ``python -m recipes <name> [flags]``.

``main`` is also the ``rlkit`` console script.
"""

from __future__ import annotations

import sys

from recipes import UnknownRecipeError, available_recipes, run_recipe

USAGE = """\
usage: python -m recipes list                 list the recipes
       python -m recipes <name> [flags]       run a recipe
       python -m recipes <name> --help        show a recipe's flags

Every recipe takes --task, --seed, --out and --progress/--no-progress, and writes
config.json, metrics.csv, summary.json and its plots into its output folder
(default: runs/<recipe>/<task>-seed<seed>)."""


def recipes_table() -> str:
    """The recipes as an aligned two-column text: name, one-line description.

    (Aligned by hand rather than with components.runtime.format_table, because importing
    components.runtime imports torch, which would make `python -m recipes list` take seconds.)
    """
    recipes = available_recipes()
    if not recipes:
        return "No recipes found (no modules in the recipes package yet)."
    width = max(len(name) for name in recipes)
    return "\n".join(f"  {name.ljust(width)}  {description}" for name, description in recipes.items())


def _exit_code(exit: SystemExit) -> int:
    """The integer exit code of a SystemExit (None means 0; a message means 1, as Python does)."""
    if exit.code is None:
        return 0
    if isinstance(exit.code, int):
        return exit.code
    print(exit.code, file=sys.stderr)
    return 1


def main(argv: list[str] | None = None) -> int:
    """Run the recipe command line on ``argv`` (default ``sys.argv[1:]``); return the exit code.

    Exit codes: 0 success (also after ``--help``), 2 unknown recipe or bad flags,
    130 stopped with Ctrl-C (the run's summary.json then says ``"interrupted"``).
    """
    if argv is None:
        argv = sys.argv[1:]
    argv = list(argv)

    if not argv or argv[0] in ("-h", "--help", "help"):
        print(USAGE)
        print()
        print("recipes:")
        print(recipes_table())
        return 0

    if argv[0] == "list":
        print(recipes_table())
        return 0

    name, recipe_argv = argv[0], argv[1:]
    try:
        run_recipe(name, recipe_argv)
    except UnknownRecipeError as error:
        print(f"python -m recipes: error: {error}", file=sys.stderr)
        print("Run `python -m recipes list` to see them with descriptions.", file=sys.stderr)
        return 2
    except SystemExit as exit:  # from the recipe's flag parser: --help (0) or a bad flag (2)
        return _exit_code(exit)
    except KeyboardInterrupt:
        print("\ninterrupted (Ctrl-C); the run's summary.json says so", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
