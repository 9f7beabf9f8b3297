"""How long each recipe's default command and each of its presets take on this machine.

Run::

    MUJOCO_GL=egl python benchmarks/recipe_times.py                      # every default, presets under --max-s
    MUJOCO_GL=egl python benchmarks/recipe_times.py --recipes sarsa dqn  # some recipes only
    MUJOCO_GL=egl python benchmarks/recipe_times.py --max-s 3600         # the long presets as well

Each command runs as ``python -m recipes <name> [--preset <p>] --no-progress --out <tmp>`` in a fresh
process (imports included: this is what a user waits for), one at a time, with ``OMP_NUM_THREADS=1``
unless ``--threads`` says otherwise. The first command of the run, ``value_iteration``'s default, is
the baseline measured in the same run: every time is also given as a multiple of it, so that a slow
day on a shared machine shows as a large baseline rather than as slow recipes.

It writes ``docs/recipe_times.json`` (per command: the config it ran with, the seconds, the date) and
``docs/recipe_times.rst`` (the table that ``docs/cli.rst`` includes). A preset whose last measurement
took longer than ``--max-s`` is not run again; its old entry is kept as long as the preset's config is
unchanged. ``tests/test_recipe_times.py`` checks that every entry's config is the one the recipe would run
now and that every default took under a minute, so a default made bigger, or a preset changed, without
measuring it again fails the tests.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import pathlib
import subprocess
import sys
import tempfile
import time

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from components.io import presets_of  # noqa: E402
from recipes import available_recipes, load_recipe  # noqa: E402

JSON_PATH = ROOT / "docs" / "recipe_times.json"
RST_PATH = ROOT / "docs" / "recipe_times.rst"
BASELINE = ("value_iteration", None)
DEFAULT_LIMIT_S = 60.0
"""The promise of docs/cli.rst: every recipe's default command finishes within this on the reference machine."""

PER_RUN_KEYS = ("out", "progress", "logger", "device")
"""Config fields that say where a run writes, how it shows progress and on which device it computes (the
times are this CPU machine's: ``auto`` is the CPU here), not what it computes."""


def entry_key(recipe: str, preset: str | None) -> str:
    return recipe if preset is None else f"{recipe} --preset {preset}"


def config_record(config) -> dict:
    """The config (an instance, or ``config.json``'s dict) as ``config.json`` holds it, without the per-run
    fields (:data:`PER_RUN_KEYS`)."""
    from components.io.rundir import to_jsonable

    return {key: value for key, value in to_jsonable(config).items() if key not in PER_RUN_KEYS}


def expected_config(recipe: str, preset: str | None) -> dict:
    """The config ``python -m recipes <recipe> [--preset <preset>]`` would run with now."""
    from components.io import parse_config

    module = load_recipe(recipe)
    argv = [] if preset is None else ["--preset", preset]
    return config_record(parse_config(module.Config, argv))


def commands(recipes: list[str]) -> list[tuple[str, str | None]]:
    """``(recipe, preset)`` pairs: each recipe's default (preset None), then its presets."""
    pairs = []
    for recipe in recipes:
        pairs.append((recipe, None))
        pairs += [(recipe, name) for name in presets_of(load_recipe(recipe).Config)]
    return pairs


def time_command(recipe: str, preset: str | None, timeout_s: float, threads: int) -> dict:
    """Run one command in a fresh process; its wall time, exit code and the config its run folder recorded."""
    with tempfile.TemporaryDirectory() as tmp:
        out = pathlib.Path(tmp) / "run"
        argv = [sys.executable, "-m", "recipes", recipe, *([] if preset is None else ["--preset", preset]),
                "--no-progress", "--out", str(out)]
        env = dict(os.environ, OMP_NUM_THREADS=str(threads), MKL_NUM_THREADS=str(threads))
        start = time.perf_counter()
        try:
            done = subprocess.run(argv, cwd=ROOT, env=env, capture_output=True, text=True, timeout=timeout_s)
            code, tail = done.returncode, done.stderr[-2000:]
        except subprocess.TimeoutExpired:
            code, tail = None, f"timed out after {timeout_s:.0f} s"
        seconds = time.perf_counter() - start
        config = json.loads((out / "config.json").read_text()) if (out / "config.json").exists() else {}
    return dict(seconds=round(seconds, 1), exit_code=code, error=tail if code != 0 else None,
                config=config_record(config))


def render_rst(entries: dict) -> str:
    """The table of docs/recipe_times.rst: command, time, multiple of the baseline, what it shows."""
    rows = [("command", "time", "x baseline", "what it shows")]
    for key, entry in entries.items():
        recipe, _, preset = key.partition(" --preset ")
        about = "the default" if not preset else presets_of(load_recipe(recipe).Config)[preset].about
        if entry.get("source"):
            about += f" (time measured by {entry['source']})"
        ratio = f"{entry['seconds'] / entry['baseline_s']:.1f}" if entry.get("baseline_s") else "-"
        rows.append((f"``python -m recipes {key}``", _human(entry["seconds"]), ratio, about))
    baselines = [entry["baseline_s"] for entry in entries.values() if entry.get("baseline_s")]
    dates = sorted({entry["measured"] for entry in entries.values() if entry.get("baseline_s")})
    lines = [".. Written by benchmarks/recipe_times.py; do not edit by hand.", ""]
    if baselines:
        lines += [f"Measured {', '.join(dates)}, one thread per command; the baseline "
                  f"(``python -m recipes {entry_key(*BASELINE)}``) took {min(baselines):.1f}-{max(baselines):.1f} s "
                  "in these runs.", ""]
    lines += [".. list-table::", "   :header-rows: 1", "   :widths: 40 10 10 40", ""]
    for row in rows:
        lines.append(f"   * - {row[0]}")
        lines += [f"     - {cell}" for cell in row[1:]]
    return "\n".join(lines) + "\n"


def _human(seconds: float) -> str:
    if seconds < 120:
        return f"{seconds:.0f} s"
    if seconds < 2 * 3600:
        return f"{seconds / 60:.0f} min"
    return f"{seconds / 3600:.1f} h"


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--recipes", nargs="*", default=None, help="recipes to time (default: all)")
    parser.add_argument("--max-s", type=float, default=600.0,
                        help="do not re-run a preset whose last measurement took longer (default 600 s)")
    parser.add_argument("--threads", type=int, default=1, help="OMP/MKL threads per command (default 1)")
    parser.add_argument("--defaults-only", action="store_true", help="time the default commands, no preset")
    parser.add_argument("--external", nargs=3, metavar=("COMMAND", "SECONDS", "SOURCE"), default=None,
                        help='record a time measured elsewhere, e.g. "dqn --preset benchmark" 4679 '
                             '"benchmarks/dqn_dm_control.py (docs/deep_q.rst)"; runs nothing')
    args = parser.parse_args(argv)

    recipes = args.recipes or list(available_recipes())
    previous = json.loads(JSON_PATH.read_text()) if JSON_PATH.exists() else {}
    today = datetime.date.today().isoformat()
    measured = {}
    if args.external:
        key, seconds, source = args.external
        recipe, _, preset = key.partition(" --preset ")
        measured[key] = dict(seconds=float(seconds), baseline_s=None, measured=today, threads=None,
                             source=source, config=expected_config(recipe, preset or None))
        recipes = []
    else:
        baseline = time_command(*BASELINE, timeout_s=600, threads=args.threads)
        print(f"baseline {entry_key(*BASELINE)}: {baseline['seconds']} s", flush=True)
    for recipe, preset in commands(recipes):
        if args.defaults_only and preset is not None:
            continue
        key = entry_key(recipe, preset)
        old = previous.get(key)
        if (preset is not None and old is not None and old["seconds"] > args.max_s
                and old["config"] == expected_config(recipe, preset)):
            print(f"{key}: kept ({old['seconds']} s, measured {old['measured']})", flush=True)
            continue
        limit = DEFAULT_LIMIT_S * 10 if preset is None else max(args.max_s * 3, 600)
        result = time_command(recipe, preset, timeout_s=limit, threads=args.threads)
        if result["exit_code"] != 0:
            print(f"{key}: FAILED ({result['error']})", flush=True)
            continue
        measured[key] = dict(seconds=result["seconds"], baseline_s=baseline["seconds"], measured=today,
                             threads=args.threads, config=result["config"])
        print(f"{key}: {result['seconds']} s ({result['seconds'] / baseline['seconds']:.1f}x baseline)", flush=True)
    entries = json.loads(JSON_PATH.read_text()) if JSON_PATH.exists() else {}  # (another run may have written)
    entries.update(measured)
    order = {entry_key(*pair): i for i, pair in enumerate(commands(list(available_recipes())))}
    entries = dict(sorted(((k, v) for k, v in entries.items() if k in order), key=lambda item: order[item[0]]))
    JSON_PATH.write_text(json.dumps(entries, indent=2) + "\n")
    RST_PATH.write_text(render_rst(entries))
    print(f"wrote {JSON_PATH.relative_to(ROOT)} and {RST_PATH.relative_to(ROOT)}")


if __name__ == "__main__":
    main()
