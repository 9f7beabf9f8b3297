"""What ``docs/recipe_times.rst`` promises stays true: every default and preset is measured, with the
settings it has now, and every default finishes within a minute.

The times themselves are measured by ``benchmarks/recipe_times.py`` (never here: no test times
anything). What is tested is that the measurements still describe the code: every recipe's default and
every preset has an entry, the entry's config is the one the command would run now (a default made
bigger, or a preset changed, without measuring it again fails here), and every default's measured time
is within the minute that docs/cli.rst promises.
"""

from __future__ import annotations

import importlib.util
import json
import pathlib

import pytest

from recipes import available_recipes

ROOT = pathlib.Path(__file__).resolve().parents[1]
spec = importlib.util.spec_from_file_location("recipe_times", ROOT / "benchmarks" / "recipe_times.py")
recipe_times = importlib.util.module_from_spec(spec)
spec.loader.exec_module(recipe_times)

ENTRIES = json.loads((ROOT / "docs" / "recipe_times.json").read_text())
COMMANDS = recipe_times.commands(list(available_recipes()))


@pytest.mark.parametrize("recipe, preset", COMMANDS, ids=[recipe_times.entry_key(*c) for c in COMMANDS])
def test_every_default_and_preset_is_measured_with_the_config_it_runs_now(recipe, preset):
    key = recipe_times.entry_key(recipe, preset)
    assert key in ENTRIES, f"{key} has no measured time: run benchmarks/recipe_times.py --recipes {recipe}"
    entry = ENTRIES[key]
    now = recipe_times.expected_config(recipe, preset)
    assert entry["config"] == now, (f"{key} now runs with other settings than were timed: run "
                                    f"benchmarks/recipe_times.py --recipes {recipe}")
    if preset is None:
        assert entry["seconds"] < recipe_times.DEFAULT_LIMIT_S, (
            f"`python -m recipes {recipe}` took {entry['seconds']} s: defaults must finish within a minute; "
            "move the full-size settings into a preset")


def test_the_docs_table_is_the_one_the_benchmark_writes():
    assert (ROOT / "docs" / "recipe_times.rst").read_text() == recipe_times.render_rst(ENTRIES)
    assert ".. include:: recipe_times.rst" in (ROOT / "docs" / "cli.rst").read_text()
