"""The README's "Compose an agent" snippet runs, learns, and is the code the docs' landing page shows."""

from __future__ import annotations

import importlib.util
import json
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
INDEX = ROOT / "docs" / "index.rst"
MARKER = "# Q-learning on cliff walking, composed from the kit's parts"  # the snippet's first line
TIMES = json.loads((ROOT / "docs" / "recipe_times.json").read_text())
_spec = importlib.util.spec_from_file_location("recipe_times", ROOT / "benchmarks" / "recipe_times.py")
recipe_times = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(recipe_times)


def compose_snippet(text: str) -> str:
    """The python code block under the README's "## Compose an agent" heading (up to the next heading)."""
    match = re.search(r"^## Compose an agent\n(.*?)(?=^## )", text, flags=re.S | re.M)
    assert match, 'README.md has no "## Compose an agent" section'
    block = re.search(r"^```python\n(.*?)^```$", match.group(1), flags=re.S | re.M)
    assert block, 'the "Compose an agent" section has no ```python block'
    return block.group(1)


def literalinclude_of_readme(index: str, readme: str) -> str:
    """What docs/index.rst's ``literalinclude`` of ../README.md shows, filtered as Sphinx does: from the
    first line holding ``start-at`` up to the first line after it holding ``end-before``."""
    match = re.search(r"^\.\. literalinclude:: \.\./README\.md\n((?:[ \t]+:.*\n)+)", index, flags=re.M)
    assert match, "docs/index.rst does not literalinclude ../README.md"
    options = dict(re.findall(r"^[ \t]+:([\w-]+):[ \t]*(.*)$", match.group(1), flags=re.M))
    lines = readme.splitlines(keepends=True)
    start = next(i for i, line in enumerate(lines) if options["start-at"] in line)
    lines = lines[start:]
    end = next(i for i, line in enumerate(lines) if options["end-before"] in line)
    return "".join(lines[:end])


def test_landing_page_shows_the_readme_snippet():
    readme = README.read_text(encoding="utf-8")
    index = INDEX.read_text(encoding="utf-8")
    assert "Compose an agent" in index
    assert compose_snippet(readme).startswith(MARKER)
    assert literalinclude_of_readme(index, readme) == compose_snippet(readme)


def test_readme_links_the_design_page_not_a_missing_file():
    readme = README.read_text(encoding="utf-8")
    assert "DESIGN.md" not in readme
    assert "docs/design.rst" in readme and (ROOT / "docs" / "design.rst").is_file()
    assert "   design\n" in INDEX.read_text(encoding="utf-8")  # in the toctree


@pytest.mark.slow
def test_compose_an_agent_snippet_learns_the_optimal_path(tmp_path, monkeypatch, capsys):
    """Runs the snippet as written; its greedy policies must reach the goal by the shortest path.

    The optimum is computed from the task's model by value iteration (-13 on cliff walking: 13 steps
    of -1); every other policy scores below it, and one that never reaches the goal scores far below.
    """
    from components.envs import make_env
    from components.planning import value_iteration

    monkeypatch.chdir(tmp_path)
    namespace: dict = {"__name__": "__readme__"}
    exec(compile(compose_snippet(README.read_text(encoding="utf-8")), "README.md:compose-an-agent", "exec"), namespace)
    printed = capsys.readouterr().out

    env = make_env("cliff-walking")
    optimum = (env.initial * value_iteration(env.model).values).sum().item()
    assert optimum == pytest.approx(-13.0)
    greedy = namespace["greedy"]
    assert greedy.shape == (4,)
    assert greedy.tolist() == pytest.approx([optimum] * 4)
    assert f"greedy policy's return, per run: {greedy.tolist()}" in printed
    # While exploring with ε = 0.1 the agents fall off now and then, but they finish far better than a
    # walk that has not learned; each exploring episode is at best the optimum.
    exploring = namespace["stats"].returns[:, -20:].mean().item()
    assert -100.0 < exploring <= optimum
    assert "mean return of the last 20 episodes, exploring:" in printed
    assert "greedy policy:" in printed and "→" in printed and "G" in printed  # run 0's policy as arrows
    assert list(tmp_path.iterdir()) == []  # the snippet writes no files


# --- the pages the README points to -------------------------------------------------------------------


def test_install_page_installs_cpu_only_torch_with_the_kits_pin():
    """docs/install.rst's CPU-only command asks for the torch release pyproject.toml pins."""
    import tomllib

    dependencies = tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))["project"]["dependencies"]
    torch_pin = next(d for d in dependencies if re.match(r"torch\b(?!rl)", d))
    install = (ROOT / "docs" / "install.rst").read_text(encoding="utf-8")
    assert f'pip install "{torch_pin}" --index-url https://download.pytorch.org/whl/cpu' in install
    assert "triton" in install and "FusedTabularControl" in install


def test_benchmarks_page_states_results_not_their_history():
    text = (ROOT / "docs" / "benchmarks.rst").read_text(encoding="utf-8")
    assert not re.search(r"previous (version|table|page)|used to|no longer", text, flags=re.I)
    assert "python benchmarks/tabular_q_learning.py" in text  # the command
    assert "2 cores" in text  # the machine


@pytest.mark.parametrize("package, words", [
    ("data", ["replay"]),
    ("modules", ["tables", "linear heads", "Q-networks", "ε-greedy"]),
    ("objectives", ["traces", "off-policy", "deep Q-learning"]),
    ("loops", ["online TD control", "fused", "evaluation", "collection"]),
    ("io", ["configuration", "run folder", "loggers", "checkpoints"]),
    ("envs", ["finite MDPs", "dm-control", "gymnasium"]),
])
def test_package_summary_names_what_the_package_holds(package, words):
    """The first line of each package's docstring is its summary in the API index (docs/api.rst)."""
    import importlib

    summary = importlib.import_module(f"components.{package}").__doc__.strip().splitlines()[0]
    for word in words:
        assert word in summary, f"components.{package}: {word!r} not in {summary!r}"


def readme_recipe_commands() -> list[tuple[str, list[str], str]]:
    """Every ``python -m recipes <name> [flags]  # comment`` line of the README: (name, flags, comment)."""
    commands = []
    for line in README.read_text(encoding="utf-8").splitlines():
        match = re.match(r"^\.venv/bin/python -m recipes (\w+)(.*?)(?:#(.*))?$", line)
        if match and match.group(1) != "list":
            commands.append((match.group(1), match.group(2).split(), (match.group(3) or "").strip()))
    return commands


def test_every_readme_command_parses_and_every_preset_says_how_long_it_takes():
    from components.io import parse_config
    from recipes import load_recipe

    commands = readme_recipe_commands()
    assert len(commands) >= 15
    for name, flags, comment in commands:
        if "--help" in flags:
            continue
        parse_config(load_recipe(name).Config, flags)  # a stale flag or preset exits with code 2 here
        if "--preset" in flags:
            stated = re.search(r"~(\d+(\.\d+)? (s|min|h))$", comment)
            assert stated, f"README: `{name} {' '.join(flags)}` gives no time"
            key = f"{name} --preset {flags[flags.index('--preset') + 1]}"
            assert stated.group(1) == recipe_times._human(TIMES[key]["seconds"]), (
                f"README: `{key}` says ~{stated.group(1)}; docs/recipe_times.json measured {TIMES[key]['seconds']} s")


def test_ci_runs_the_readmes_quickstart_commands_and_the_landing_page_shows_them():
    """The README's two Quickstart commands are what .ci/run runs (its test command word for word) and what
    docs/index.rst shows: a change of the test command (e.g. pytest-xdist's ``-n auto``) reaches all three."""
    readme = README.read_text(encoding="utf-8")
    block = re.search(r"^## Quickstart\n.*?^```bash\n(.*?)^```$", readme, flags=re.S | re.M)
    assert block, "README.md's Quickstart has no ```bash block"
    install, test = block.group(1).strip().splitlines()
    ci = (ROOT / ".ci" / "run").read_text(encoding="utf-8")
    ci_commands = [line.strip() for line in ci.splitlines() if line.strip() and not line.lstrip().startswith("#")]
    assert test in ci_commands, f"CI does not run the README's test command {test!r}"
    assert any(line.startswith(install.split(" && .venv/bin/python -m recipes")[0].replace("-e \".[test,docs]\"", "-q -e \".[test,docs]\""))
               for line in ci_commands), "CI does not install the kit as the README does"
    index = INDEX.read_text(encoding="utf-8")
    assert f"   {install}\n   {test}\n" in index
