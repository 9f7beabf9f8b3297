"""Presets (``--preset <name>``): a named list of flags put before the command line's.

(That every default and preset is measured, and every default within a minute: tests/test_recipe_times.py.)
"""

from __future__ import annotations

import dataclasses

import pytest

from components.io import BaseConfig, Preset, parse_config, preset_argv, presets_of
from recipes import available_recipes, load_recipe


@dataclasses.dataclass
class Demo(BaseConfig):
    """A config with two presets."""

    PRESETS = {"book": Preset(("--episodes", "500", "--runs", "100"), "the book's figure"),
               "quick": Preset(("--episodes", "5"), "a smoke test")}
    episodes: int = 10
    runs: int = 2


def test_a_preset_sets_its_flags_and_the_command_line_overrides_them():
    assert preset_argv(Demo, ["--seed", "3"]) == ["--seed", "3"]  # no preset: unchanged
    config = parse_config(Demo, ["--preset", "book"])
    assert (config.episodes, config.runs, config.preset) == (500, 100, "book")
    config = parse_config(Demo, ["--runs", "7", "--preset=book"])  # before or after: the command line wins
    assert (config.episodes, config.runs) == (500, 7)
    config = parse_config(Demo, ["--preset", "book", "--preset", "quick"])  # the last one counts
    assert (config.episodes, config.runs, config.preset) == (5, 2, "quick")


def test_an_unknown_preset_is_refused_naming_the_presets(capsys):
    with pytest.raises(SystemExit) as stop:
        parse_config(Demo, ["--preset", "paper"])
    assert stop.value.code == 2
    err = capsys.readouterr().err
    assert "--preset must be one of book, quick, got 'paper'" in err
    with pytest.raises(ValueError, match="--preset must be one of book, quick"):
        Demo(preset="paper")  # a library user gets the same check


def test_a_recipe_without_presets_says_so(capsys):
    with pytest.raises(SystemExit):
        parse_config(load_recipe("value_iteration").Config, ["--preset", "book"])
    assert "this recipe has no presets" in capsys.readouterr().err


def test_help_lists_the_presets_with_their_commands(capsys):
    with pytest.raises(SystemExit):
        parse_config(Demo, ["--help"], prog="python -m recipes demo")
    out = capsys.readouterr().out
    assert "book: the book's figure" in out and "python -m recipes demo --episodes 500 --runs 100" in out


@pytest.mark.parametrize("recipe", list(available_recipes()))
def test_every_recipe_preset_parses_changes_something_and_says_what_it_shows(recipe):
    config_cls = load_recipe(recipe).Config
    default = dataclasses.asdict(parse_config(config_cls, []))
    for name, preset in presets_of(config_cls).items():
        assert preset.about and not preset.about.endswith("."), f"{recipe} --preset {name}: one line, no full stop"
        config = dataclasses.asdict(parse_config(config_cls, ["--preset", name]))
        changed = {key for key, value in config.items() if default[key] != value}
        assert changed - {"preset"}, f"{recipe} --preset {name} changes nothing"


def test_presets_are_not_inherited(capsys):
    @dataclasses.dataclass
    class Variant(Demo):
        """A config built on Demo's, with other figures."""

    assert presets_of(Variant) == {} and presets_of(Demo).keys() == {"book", "quick"}
    with pytest.raises(SystemExit):
        parse_config(Variant, ["--preset", "book"])
    assert "this recipe has no presets" in capsys.readouterr().err
    from components.io import TDControlConfig

    # the TD-control family: one config class, each recipe's presets its own
    sarsa, nstep = load_recipe("sarsa").Config, load_recipe("nstep_sarsa").Config
    assert issubclass(sarsa, TDControlConfig) and issubclass(nstep, TDControlConfig)
    assert "book" in presets_of(sarsa) and presets_of(TDControlConfig) == {} and presets_of(nstep) == {}


def test_a_resume_compares_the_values_a_preset_set_not_its_name():
    from components.io.checkpoint import experiment_differences
    from components.io.rundir import to_jsonable

    dqn = load_recipe("dqn")
    saved = to_jsonable(parse_config(dqn.Config, ["--preset", "benchmark"]))
    same_values = parse_config(dqn.Config, dqn.Config.PRESETS["benchmark"].flags)  # the flags typed out
    assert experiment_differences(saved, same_values, ()) == []
    other_task = parse_config(dqn.Config, ["--preset", "benchmark", "--task", "cartpole-balance"])
    assert [name for name, *_ in experiment_differences(saved, other_task, ())] == ["task"]
