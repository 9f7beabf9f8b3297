"""Tests for the recipe command line (recipes/__init__.py, recipes/__main__.py).

The dispatcher is tested on a throwaway recipe written into a temporary folder that is added
to the ``recipes`` package path, so no file is added to ``recipes/``.
"""

from __future__ import annotations

import importlib
import json
import subprocess
import sys

import pytest

import recipes
from recipes.__main__ import main

FAKE_RECIPE = '''
"""Fake sweeping recipe used by the CLI tests.

More text that `list` must not show.
"""

import dataclasses

from components.io import BaseConfig, RunDir, parse_config
from components.checks import check_finite


@dataclasses.dataclass
class Config(BaseConfig):
    """Config of the fake recipe."""

    task: str = "tiny"
    max_sweeps: int = 2
    """How many fake sweeps to run."""
    interrupt: bool = False
    """Pretend the user pressed Ctrl-C after the first sweep."""
    fail: str = ""
    """Fail after the first sweep: nonfinite (a NaN loss) or missing (a file that is not there)."""

    def __post_init__(self):
        if self.max_sweeps < 1:
            raise ValueError(f"--max-sweeps must be at least 1, got {self.max_sweeps}")


def main(argv=None):
    config = parse_config(Config, argv)
    with RunDir.create("fake_recipe", config) as run:
        for sweep in range(config.max_sweeps):
            run.log(sweep=sweep)
            if config.interrupt:
                raise KeyboardInterrupt
            if config.fail == "nonfinite":
                check_finite(sweep, loss=float("nan"))
            if config.fail == "missing":
                raise FileNotFoundError("--resume runs/nowhere: no such folder; give a run folder with a checkpoint")
        return run.write_summary(sweeps=config.max_sweeps)
'''


def _clear_fake_modules():
    for name in ["recipes.fake_recipe", "recipes._helper"]:
        sys.modules.pop(name, None)


@pytest.fixture
def fake_recipes(tmp_path, monkeypatch):
    """A folder with one recipe and one helper module, on the recipes package path."""
    package_dir = tmp_path / "extra_recipes"
    package_dir.mkdir()
    (package_dir / "fake_recipe.py").write_text(FAKE_RECIPE)
    (package_dir / "_helper.py").write_text('"""Not a recipe."""\n')
    monkeypatch.setattr(recipes, "__path__", [*recipes.__path__, str(package_dir)])
    monkeypatch.chdir(tmp_path)  # the default runs/ folder goes here
    importlib.invalidate_caches()
    _clear_fake_modules()
    yield tmp_path
    _clear_fake_modules()


def test_available_recipes_lists_modules_with_their_first_docstring_line(fake_recipes):
    available = recipes.available_recipes()
    assert available["fake_recipe"] == "Fake sweeping recipe used by the CLI tests."
    assert "_helper" not in available


def test_list_prints_names_and_descriptions(fake_recipes, capsys):
    assert main(["list"]) == 0
    out = capsys.readouterr().out
    line = next(line for line in out.splitlines() if "fake_recipe" in line)
    assert "Fake sweeping recipe used by the CLI tests." in line
    assert "More text" not in out
    assert "_helper" not in out


def test_list_with_no_recipes(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(recipes, "__path__", [str(tmp_path)])  # an empty package
    assert recipes.available_recipes() == {}
    assert main(["list"]) == 0
    assert "No recipes found" in capsys.readouterr().out


@pytest.mark.parametrize("argv", [[], ["--help"], ["-h"]])
def test_no_arguments_or_help_prints_usage_and_the_list(fake_recipes, capsys, argv):
    assert main(argv) == 0
    out = capsys.readouterr().out
    assert "usage: python -m recipes" in out
    assert "fake_recipe" in out


def test_dispatch_runs_the_recipe_with_its_flags(fake_recipes):
    out_dir = fake_recipes / "my_run"
    assert main(["fake_recipe", "--max-sweeps", "3", "--no-progress", "--out", str(out_dir)]) == 0
    summary = json.loads((out_dir / "summary.json").read_text())
    assert summary["recipe"] == "fake_recipe"
    assert summary["task"] == "tiny"
    assert summary["sweeps"] == 3
    assert summary["status"] == "finished"


def test_run_recipe_returns_the_summary_and_accepts_hyphens(fake_recipes):
    summary = recipes.run_recipe("fake-recipe", ["--seed", "7", "--no-progress"])
    assert summary["seed"] == 7
    assert summary["sweeps"] == 2
    assert (fake_recipes / "runs" / "fake_recipe" / "tiny-seed7" / "summary.json").exists()


def test_unknown_recipe_exits_2_and_names_it(fake_recipes, capsys):
    assert main(["fake_recipee", "--seed", "1"]) == 2
    err = capsys.readouterr().err
    assert "'fake_recipee'" in err
    assert "Did you mean 'fake_recipe'?" in err
    assert "fake_recipe" in err.split("Available recipes:")[1]


def test_unknown_recipe_from_python_raises(fake_recipes):
    with pytest.raises(recipes.UnknownRecipeError, match="'nope'"):
        recipes.run_recipe("nope", [])


def test_recipe_help_shows_flags_and_docstrings(fake_recipes, capsys):
    assert main(["fake_recipe", "--help"]) == 0
    out = capsys.readouterr().out
    assert "python -m recipes fake_recipe" in out  # prog derived from the module name
    assert "--max-sweeps" in out
    assert "How many fake sweeps to run." in out
    assert "--seed" in out and "--task" in out and "--out" in out


def test_bad_recipe_flag_exits_2(fake_recipes, capsys):
    assert main(["fake_recipe", "--max-sweeps", "0"]) == 2
    assert "--max-sweeps must be at least 1" in capsys.readouterr().err
    assert main(["fake_recipe", "--no-such-flag"]) == 2


def test_ctrl_c_exits_130_and_the_summary_says_interrupted(fake_recipes):
    out_dir = fake_recipes / "stopped"
    assert main(["fake_recipe", "--interrupt", "--no-progress", "--out", str(out_dir)]) == 130
    assert json.loads((out_dir / "summary.json").read_text())["status"] == "interrupted"
    assert (out_dir / "metrics.csv").read_text().splitlines() == ["sweep", "0"]


def test_ctrl_c_before_the_folder_exists_mentions_no_summary(fake_recipes, capsys, monkeypatch):
    """Nothing was written yet: the message must not point at a summary.json that does not exist."""
    import recipes.__main__ as cli

    def stopped_early(name, argv):
        raise KeyboardInterrupt

    monkeypatch.setattr(cli, "run_recipe", stopped_early)
    assert main(["fake_recipe"]) == 130
    err = capsys.readouterr().err
    assert "summary.json" not in err and "no run folder was created yet" in err


def test_ctrl_c_after_the_folder_exists_says_where_the_files_are(fake_recipes, capsys):
    out_dir = fake_recipes / "stopped"
    assert main(["fake_recipe", "--interrupt", "--out", str(out_dir)]) == 130
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert "interrupted (Ctrl-C)" in err and str(out_dir) in err


def _error_lines(err: str) -> list[str]:
    """stderr without the "[recipe] writing to" line and warnings."""
    return [line for line in err.splitlines()
            if line.strip() and not line.startswith("[") and "Warning" not in line]


@pytest.mark.parametrize("flags, message", [
    (["--fail", "nonfinite"], "non-finite value in 'loss' at step 0"),
    (["--fail", "missing"], "--resume runs/nowhere: no such folder"),
    (["--out", ""], "--out must name a folder"),
    (["--out", "/proc/rlkit-test/x"], "cannot create --out /proc/rlkit-test/x"),
])
def test_runtime_errors_print_one_line_and_exit_1(fake_recipes, capsys, flags, message):
    assert main(["fake_recipe", "--no-progress", *flags]) == 1
    lines = _error_lines(capsys.readouterr().err)
    assert len(lines) == 1, lines
    assert lines[0].startswith("python -m recipes fake_recipe: error: ") and message in lines[0]
    assert "--debug shows the traceback" in lines[0]


def test_runtime_error_under_a_regular_file_and_the_run_folder_named(fake_recipes, capsys):
    (fake_recipes / "a-file").write_text("not a folder")
    assert main(["fake_recipe", "--out", str(fake_recipes / "a-file" / "run")]) == 1
    assert _error_lines(capsys.readouterr().err) == [
        f"python -m recipes fake_recipe: error: cannot create --out {fake_recipes / 'a-file' / 'run'} (File exists: "
        f"{fake_recipes / 'a-file'}); give --out a folder you can write to (--debug shows the traceback)"]
    out_dir = fake_recipes / "nan-run"
    assert main(["fake_recipe", "--fail", "nonfinite", "--out", str(out_dir)]) == 1
    line, = _error_lines(capsys.readouterr().err)
    assert f"(run folder {out_dir})" in line and "smaller step size" in line
    assert json.loads((out_dir / "summary.json").read_text())["status"] == "failed"


@pytest.mark.parametrize("how", ["flag", "env"])
def test_debug_shows_the_traceback(fake_recipes, capsys, monkeypatch, how):
    if how == "env":
        monkeypatch.setenv("RLKIT_DEBUG", "1")
    flags = ["--debug"] if how == "flag" else []
    assert main(["fake_recipe", *flags, "--fail", "missing", "--no-progress"]) == 1
    err = capsys.readouterr().err
    assert "Traceback (most recent call last)" in err and "FileNotFoundError" in err


# --- the real command, in a subprocess ---------------------------------------------------------


def run_cli(*args, cwd):
    return subprocess.run(
        [sys.executable, "-m", "recipes", *args], capture_output=True, text=True, cwd=cwd, timeout=60
    )


def test_python_m_recipes_list_works(tmp_path):
    """Works whatever recipes exist (none yet is fine): every listed line has a description."""
    result = run_cli("list", cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    lines = result.stdout.strip().splitlines()
    assert lines, "`list` printed nothing"
    if "No recipes found" not in result.stdout:
        for line, name in zip(lines, recipes.available_recipes()):
            assert line.split()[0] == name


def test_python_m_recipes_unknown_name(tmp_path):
    result = run_cli("definitely_not_a_recipe", cwd=tmp_path)
    assert result.returncode == 2
    assert "definitely_not_a_recipe" in result.stderr
    assert "Traceback" not in result.stderr


def test_python_m_recipes_runtime_error_is_one_line(tmp_path):
    """A real recipe with an --out that cannot be created: one line, exit 1, no traceback."""
    result = run_cli("value_iteration", "--out", "/proc/rlkit-test/x", "--no-progress", cwd=tmp_path)
    assert result.returncode == 1
    lines = _error_lines(result.stderr)
    assert len(lines) == 1 and "cannot create --out /proc/rlkit-test/x" in lines[0], result.stderr
    assert "Traceback" not in result.stderr
    debug = run_cli("value_iteration", "--out", "/proc/rlkit-test/x", "--debug", cwd=tmp_path)
    assert debug.returncode == 1 and "Traceback" in debug.stderr
