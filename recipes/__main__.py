"""Command line for the recipes: ``python -m recipes list`` or ``python -m recipes <name> [flags]``.

``main`` is also the ``rlkit`` console script.
"""

from __future__ import annotations

import faulthandler
import os
import signal
import sys
import traceback

from recipes import UnknownRecipeError, available_recipes, run_recipe

USAGE = """\
usage: python -m recipes list                 list the recipes
       python -m recipes <name> [flags]       run a recipe
       python -m recipes <name> --help        show a recipe's flags

Every recipe takes --task, --seed, --out and --progress/--no-progress, and writes
config.json, metrics.csv, summary.json and its plots into its output folder
(default: runs/<recipe>/<task>-seed<seed>).

An error during a run prints one line (what, where, what to do) and exits with 1;
--debug (anywhere after the recipe's name) or RLKIT_DEBUG=1 shows the traceback.
Ctrl-C exits with 130, SIGTERM with 143; both keep the work done so far.
A run that seems stuck: `kill -USR1 <pid>` prints where every thread is (stderr) and the run goes on."""

DEBUG_FLAG = "--debug"
DEBUG_ENV = "RLKIT_DEBUG"

EXIT_ERROR, EXIT_INTERRUPTED, EXIT_TERMINATED = 1, 130, 143
"""Exit codes: an error in the run; Ctrl-C (128 + SIGINT); SIGTERM (128 + SIGTERM), as shells report them."""


def recipes_table() -> str:
    """The recipes as an aligned two-column text: name, one-line description.

    (Aligned by hand rather than with components.text.format_table, because importing
    components.io imports torch, which would make `python -m recipes list` take seconds.)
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


def show_stacks_on_sigusr1() -> None:
    """Make ``kill -USR1 <pid>`` print every thread's Python stack to stderr; the run goes on.

    For a run that seems stuck (a deadlock, a blocking call): the stack says where it waits, without
    stopping it. (Python's own :mod:`faulthandler`; not on platforms without SIGUSR1, nor when stderr is
    not a file, as under a test's output capture.)
    """
    if not hasattr(signal, "SIGUSR1"):
        return
    try:
        faulthandler.register(signal.SIGUSR1, file=sys.stderr, all_threads=True)
    except (AttributeError, ValueError, OSError):  # io.UnsupportedOperation is an OSError and a ValueError
        pass


def _runs_created() -> list:
    """The run folders created in this process so far (none if the run-folder module is not loaded yet,
    which keeps ``list`` free of the torch import)."""
    rundir = sys.modules.get("components.io.rundir")
    return list(rundir.RUNS_CREATED) if rundir is not None else []


def _error_line(name: str, error: Exception, run_path, debug: bool = False) -> str:
    """One line for a run-time error: ``python -m recipes <name>: error: <what> (<where>); <what to do>``.

    A ``ValueError`` (bad input, :class:`~components.checks.NonFiniteError`, a bad ``--out``) is shown
    by its message, any other error with its type name first.
    """
    checks = sys.modules.get("components.checks")  # loaded if the recipe got as far as training
    non_finite = checks is not None and isinstance(error, checks.NonFiniteError)
    what = str(error) or type(error).__name__
    if not isinstance(error, ValueError):
        what = f"{type(error).__name__}: {what}"
    where = f" (run folder {run_path})" if run_path is not None else ""
    todo = "; try a smaller step size or check the inputs" if non_finite else ""
    hint = "" if debug else f" ({DEBUG_FLAG} shows the traceback)"
    line = f"python -m recipes {name}: error: {what}{where}{todo}{hint}"
    return " ".join(line.split())  # one line, whatever the message held


def main(argv: list[str] | None = None) -> int:
    """Run the recipe command line on ``argv`` (default ``sys.argv[1:]``); return the exit code.

    Exit codes: 0 success (also after ``--help``), 1 an error during the run (one line on stderr;
    ``--debug`` or ``RLKIT_DEBUG=1`` prints its traceback first), 2 unknown recipe or bad flags,
    130 stopped with Ctrl-C, 143 stopped with SIGTERM (the run's summary.json then says
    ``"interrupted"`` / ``"terminated"``).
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

    name, recipe_argv = argv[0], [arg for arg in argv[1:] if arg != DEBUG_FLAG]
    show_stacks_on_sigusr1()
    debug = DEBUG_FLAG in argv[1:] or os.environ.get(DEBUG_ENV, "") not in ("", "0")
    runs_before = len(_runs_created())
    try:
        run_recipe(name, recipe_argv)
    except UnknownRecipeError as error:
        print(f"python -m recipes: error: {error}", file=sys.stderr)
        print("Run `python -m recipes list` to see them with descriptions.", file=sys.stderr)
        return 2
    except SystemExit as exit:  # from the recipe's flag parser: --help (0) or a bad flag (2)
        return _exit_code(exit)
    except KeyboardInterrupt as stop:
        rundir = sys.modules.get("components.io.rundir")  # (not imported yet: stopped while loading)
        terminated = rundir is not None and isinstance(stop, rundir.RunTerminated)
        new_runs = _runs_created()[runs_before:]
        what = "terminated (SIGTERM)" if terminated else "interrupted (Ctrl-C)"
        if new_runs:
            where = f"; the work so far and summary.json (status {'terminated' if terminated else 'interrupted'}) are in {new_runs[-1]}"
        else:
            where = "; no run folder was created yet"
        print(f"\npython -m recipes {name}: {what}{where}", file=sys.stderr)
        return EXIT_TERMINATED if terminated else EXIT_INTERRUPTED
    except Exception as error:  # noqa: BLE001 -- the command line turns any run-time error into one line
        if debug:
            traceback.print_exc()
        new_runs = _runs_created()[runs_before:]
        print(_error_line(name, error, new_runs[-1] if new_runs else None, debug), file=sys.stderr)
        return EXIT_ERROR
    return 0


if __name__ == "__main__":
    sys.exit(main())
