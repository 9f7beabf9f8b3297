"""Stray output: what the kit prints besides its own results (issue 23, items 6 and 9)."""

from __future__ import annotations

import ast
import json
import logging
import pathlib
import re

import pytest
import torch
from tensordict import TensorDict

ROOT = pathlib.Path(__file__).resolve().parents[1]
TUTORIALS = sorted((ROOT / "docs" / "tutorials").glob("plot_*.py"))

# Calls that return None, so sphinx-gallery has nothing to echo when a cell ends with one.
SILENT_CALLS = {"print", "show", "tight_layout", "set_xscale", "set_yscale", "savefig", "close"}


def _cells(path: pathlib.Path) -> list[str]:
    return re.split(r"^# %%.*$", path.read_text(), flags=re.M)


@pytest.mark.parametrize("path", TUTORIALS, ids=lambda p: p.stem)
def test_tutorial_cells_do_not_end_with_an_echoed_expression(path):
    """sphinx-gallery prints the repr of a cell's last expression (``<Figure size ...>``, ``(-100.0, 0.0)``)."""
    for cell in _cells(path):
        body = ast.parse(cell).body
        if not body or not isinstance(body[-1], ast.Expr) or isinstance(body[-1].value, ast.Constant):
            continue
        last = body[-1].value
        name = None
        if isinstance(last, ast.Call):
            name = last.func.attr if isinstance(last.func, ast.Attribute) else getattr(last.func, "id", None)
        assert name in SILENT_CALLS, f"{path.name}: a cell ends with `{ast.unparse(last)[:80]}`, whose value is echoed"


def test_replay_buffer_does_not_log_storage_initialisation():
    """TorchRL's "Initialized LazyTensorStorage" INFO line is dropped; its other records still pass."""
    from components.data import make_replay_buffer

    records: list[logging.LogRecord] = []

    class Keep(logging.Handler):
        def emit(self, record):
            records.append(record)

    torchrl_logger = logging.getLogger("torchrl")
    handler, level = Keep(level=logging.DEBUG), torchrl_logger.level
    torchrl_logger.addHandler(handler)
    torchrl_logger.setLevel(logging.INFO)
    try:
        buffer = make_replay_buffer(16, 4)
        buffer.extend(TensorDict({"observation": torch.zeros(8, 3)}, batch_size=[8]))
        torchrl_logger.info("another message")
    finally:
        torchrl_logger.removeHandler(handler)
        torchrl_logger.setLevel(level)
    messages = [r.getMessage() for r in records]
    assert messages == ["another message"], messages


RECIPES = sorted(p.stem for p in (ROOT / "recipes").glob("*.py") if not p.stem.startswith("_"))


@pytest.mark.parametrize("name", RECIPES)
def test_recipe_docstring_starts_with_a_one_line_sentence(name):
    """``python -m recipes list`` shows the first line: it must be a whole sentence (ends with a full stop,
    and the next line is blank, so no sentence runs on below it)."""
    lines = ast.get_docstring(ast.parse((ROOT / "recipes" / f"{name}.py").read_text()), clean=False).splitlines()
    assert lines[0].rstrip().endswith("."), f"{name}: first docstring line is not a sentence: {lines[0]!r}"
    assert len(lines) == 1 or not lines[1].strip(), f"{name}: the summary runs on into a second line: {lines[1]!r}"


def test_mc_control_help_does_not_call_first_visit_both_default_and_false(capsys):
    from recipes import run_recipe

    with pytest.raises(SystemExit):
        run_recipe("mc_control", ["--help"])
    text = " ".join(capsys.readouterr().out.replace("│", " ").split())
    assert "--first-visit" in text and "(the default). (default: False)" not in text
    assert "used unless --every-visit is given" in text


@pytest.mark.parametrize("n, words", [(100, "over all 100 episodes"), (30, "over all 30 episodes"),
                                      (250, "over the last 100 episodes")])
def test_final_returns_names_the_episodes_it_averages(n, words):
    from components.loops.episodes import final_returns

    returns = torch.arange(2 * n, dtype=torch.float64).reshape(2, n)
    mean, text = final_returns(returns)
    assert text == words
    assert torch.equal(mean, returns[:, -min(100, n):].mean(1))


def test_lambda_flag_has_one_name():
    """``--lmbda`` everywhere (a list where a recipe sweeps λ); no ``--lmbdas`` left in code, tests or docs."""
    offenders = [str(p.relative_to(ROOT)) for pattern in ("recipes/*.py", "components/**/*.py", "tests/*.py",
                                                          "docs/**/*.rst", "docs/tutorials/*.py", "README.md")
                 for p in ROOT.glob(pattern) if p.name != "test_output.py" and "lmbdas" in p.read_text()]
    assert offenders == []


class FakeBar:
    """Records what a progress bar is told."""

    def __init__(self):
        self.n, self.postfixes = 0, []

    def update(self, n=1):
        self.n += n

    def set_postfix(self, values=None, refresh=True, **kwargs):
        self.postfixes.append(dict(values or {}, **kwargs))

    def close(self):
        pass


def test_progress_signal_shows_values_at_most_once_per_interval():
    from components.loops.online import ProgressSignal

    now = [0.0]
    bar, calls = FakeBar(), []
    signal = ProgressSignal(bar, every_s=1.0, clock=lambda: now[0])

    def values():
        calls.append(now[0])
        return {"return": torch.tensor(-17.25), "loss": None, "ε": float("nan"), "episodes": 3}

    assert signal.show(values)                      # the first call shows at once
    now[0] = 0.5
    assert not signal.show(values)                  # too soon: the values are not even computed
    now[0] = 1.2
    assert signal.show(values)
    assert calls == [0.0, 1.2]
    assert bar.postfixes == [{"return": "-17.25", "episodes": 3}] * 2  # None and NaN left out
    assert ProgressSignal(None).show(values) is False


def test_online_control_bar_postfix_receives_the_latest_return(monkeypatch):
    from components.loops import online
    from components.loops.online import last_episode_return, run_online_control
    from components.loops.tabular_control import build_tabular_control

    monkeypatch.setattr(online, "POSTFIX_EVERY_S", 0.0)
    env, q_table, actor, loss, optimizer = build_tabular_control("cliff-walking", runs=3)
    bar = FakeBar()
    stats = run_online_control(env, q_table, actor, loss, optimizer, episodes=4, progress=bar)
    assert bar.n == 4 and len(bar.postfixes) >= 4
    assert bar.postfixes[-1] == {"return": f"{last_episode_return(stats):.4g}"}
    # the mean over runs of each run's last finished (and recorded) episode
    expected = stats.returns[torch.arange(3), stats.finished.clamp_max(4) - 1].mean().item()
    assert last_episode_return(stats) == pytest.approx(expected)
    assert all(float(p["return"]) <= 0 for p in bar.postfixes)  # cliff walking: rewards -1 and -100


def test_last_episode_return_before_any_episode_is_nan():
    from components.loops.episodes import EpisodeStats
    from components.loops.online import last_episode_return

    stats = EpisodeStats(2, 3)
    assert last_episode_return(stats) != last_episode_return(stats)  # NaN
    stats.update(torch.tensor([-1.0, -2.0]), torch.tensor([False, True]))
    assert last_episode_return(stats) == -2.0


@pytest.fixture
def fake_bars(monkeypatch):
    """Every RunDir.progress() bar is a FakeBar, and the postfix is updated on every call."""
    from components.io import RunDir
    from components.loops import online

    bars = []

    def progress(self, total=None, desc="", unit="it"):
        bars.append(FakeBar())
        return bars[-1]

    monkeypatch.setattr(online, "POSTFIX_EVERY_S", 0.0)
    monkeypatch.setattr(RunDir, "progress", progress)
    return bars


def test_dqn_bar_shows_train_return_loss_and_epsilon(tmp_path, fake_bars):
    from recipes import dqn

    dqn.main(["--task", "cartpole-balance", "--action-repeat", "4", "--hidden", "16", "--batch-size", "32",
              "--buffer-size", "5000", "--learning-starts", "100", "--updates-per-step", "0.25", "--eval-every", "1000",
              "--eval-episodes", "1", "--frames", "1000", "--out", str(tmp_path / "run")])
    last = fake_bars[0].postfixes[-1]
    assert set(last) == {"return", "loss", "ε"}  # after the first episode and the first updates
    assert 0 <= float(last["return"]) <= 1000 and float(last["loss"]) >= 0 and 0.05 <= float(last["ε"]) < 1


def test_mc_control_bar_shows_the_return(tmp_path, fake_bars):
    from recipes import run_recipe

    run_recipe("mc_control", ["--episodes", "200", "--runs", "2", "--out", str(tmp_path / "run")])
    returns = [float(p["return"]) for p in fake_bars[0].postfixes]
    assert returns and all(-1 <= r <= 1.5 for r in returns)  # blackjack: each game's return is -1, 0, 1 or 1.5


# ------------------------------------------------------------------ grid pictures (item 2)
def _texts(fig):
    return [t.get_text() for t in fig.axes[0].texts]


def test_grid_picture_labels_start_terminal_and_cliff_cells():
    import matplotlib.pyplot as plt

    from components.envs import make_env

    grid = make_env("gridworld-4x3")
    texts = _texts(grid.render(values=torch.zeros(grid.model.n_states)))
    assert texts.count("start") == 1 and texts.count("terminal") == 2 and "cliff" not in texts
    cliff = make_env("cliff-walking")
    texts = _texts(cliff.render())
    assert texts.count("cliff") == 10 and texts.count("start") == 1 and texts.count("terminal") == 1
    plt.close("all")


def test_unvisited_cells_are_drawn_without_a_number_or_an_arrow():
    import matplotlib.pyplot as plt

    from components.envs import make_env

    env = make_env("cliff-walking")
    S = env.model.n_states
    values = torch.linspace(-13.0, -1.0, S)
    visited = torch.ones(S, dtype=torch.bool)
    live = [s for s, cell in enumerate(env.layout.cells) if cell is not None and cell not in env.layout.terminal_rewards]
    hidden = live[:5]
    visited[hidden] = False
    fig_all = env.render(values=values, policy=torch.zeros(S, dtype=torch.long))
    fig = env.render(values=values, policy=torch.zeros(S, dtype=torch.long), visited=visited)
    texts = _texts(fig)
    assert texts.count("—") == 5
    for s in hidden:
        assert f"{values[s].item():.2f}" not in texts
    arrows = lambda f: sum(1 for a in f.axes[0].texts if a.get_text() == "")  # annotations with an arrow
    assert arrows(fig_all) - arrows(fig) == 5
    nothing_seen = _texts(env.render(values=values, visited=torch.zeros(S, dtype=torch.bool)))
    assert nothing_seen.count("—") == len(live) and "G" in nothing_seen  # the goal stays the goal
    plt.close("all")


def test_most_likely_path_of_the_4x3_solution_reaches_plus_one_and_the_caption_names_the_slip():
    from components.envs import make_env
    from components.envs.drawing import most_likely_path, path_caption
    from components.planning import value_iteration

    env = make_env("gridworld-4x3")
    solution = value_iteration(env.model)
    path = most_likely_path(env.model, solution.policy).tolist()
    cells = [env.layout.cells[s] for s in path]
    rewards = env.layout.terminal_rewards
    assert path[0] == int(env.model.initial.argmax()) and rewards[cells[-1]] == 1.0
    assert all(cell not in rewards for cell in cells[:-1])  # nowhere near the -1 cell on its way
    assert path_caption(env.model, solution.policy) == "line: most likely path (a move slips w.p. 0.2)"
    cliff = make_env("cliff-walking")
    assert path_caption(cliff.model, value_iteration(cliff.model).policy) == "line: most likely path"


def test_value_iteration_picture_says_its_line_is_the_most_likely_path(tmp_path, monkeypatch):
    from components.io import RunDir
    from recipes import run_recipe

    titles = []
    save = RunDir.save_figure

    def keep_title(self, fig, name):
        titles.append((name, fig.axes[0].get_title()))
        return save(self, fig, name)

    monkeypatch.setattr(RunDir, "save_figure", keep_title)
    run_recipe("value_iteration", ["--out", str(tmp_path / "run")])
    title = dict(titles)["policy.png"]
    assert "most likely path" in title and "slips" in title


def picture_count(texts):
    return texts.count("—")


def test_learned_states_are_those_whose_values_moved():
    from components.io.reporting import learned_states

    q = torch.tensor([[0.0, 0.0], [0.0, -1.0], [0.5, 0.5]])
    assert learned_states(q, 0.0).tolist() == [False, True, True]
    assert learned_states(q, 0.5).tolist() == [True, True, False]


def test_sarsa_policy_picture_draws_the_states_it_never_learned_from_as_unvisited(tmp_path, monkeypatch):
    from components.io import RunDir
    from recipes import run_recipe

    texts = {}
    save = RunDir.save_figure

    def keep_texts(self, fig, name):
        texts[name] = _texts(fig)
        return save(self, fig, name)

    monkeypatch.setattr(RunDir, "save_figure", keep_texts)
    run_recipe("sarsa", ["--task", "cliff-walking", "--episodes", "1", "--runs", "1", "--out", str(tmp_path / "run")])
    summary = json.loads((tmp_path / "run" / "solution.json").read_text())
    unseen = [s for s, v in enumerate(summary["values"]) if v == 0.0]  # Q starts at 0; every step costs -1
    live = 4 * 12 - 11  # cliff walking: 48 cells, 10 cliff cells and the goal
    assert 0 < picture_count(texts["policy.png"]) <= len(unseen) < live
