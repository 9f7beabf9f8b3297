"""Tests for components.io and components.loops: run folder, config parsing, seeding, plots, checks, tables."""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import pathlib
import random
import sys
import time

import matplotlib.pyplot as plt
import numpy as np
import pytest
import torch
from matplotlib.collections import PolyCollection
from tensordict import TensorDict

from components.io import BaseConfig, RunDir, parse_config, plot_curves, to_jsonable
from components.checks import NonFiniteError, check_finite
from components.text import format_table
from components.loops import seed_everything

REQUIRED_SUMMARY_KEYS = {"recipe", "task", "seed", "env_steps", "episodes", "wall_time_s", "status"}


@dataclasses.dataclass
class SweepConfig(BaseConfig):
    """A config like a planning recipe's."""

    task: str = "gridworld"
    max_sweeps: int = 100
    """Stop after this many sweeps."""
    gamma: float = 0.9
    """Discount factor, in [0, 1]."""

    def __post_init__(self):
        if self.max_sweeps < 1:
            raise ValueError(f"--max-sweeps must be at least 1, got {self.max_sweeps}")
        if not 0.0 <= self.gamma <= 1.0:
            raise ValueError(f"--gamma must be in [0, 1], got {self.gamma}")


def read_json(path: pathlib.Path) -> dict:
    return json.loads(path.read_text())


def read_metrics(run_path: pathlib.Path) -> tuple[list[str], list[dict]]:
    with open(run_path / "metrics.csv", newline="") as file:
        reader = csv.DictReader(file)
        rows = list(reader)
        return list(reader.fieldnames), rows


# --- RunDir ------------------------------------------------------------------------------------


def test_rundir_writes_config_metrics_and_summary(tmp_path):
    config = SweepConfig(seed=3, out=tmp_path / "run", max_sweeps=7)
    with RunDir.create("fake", config) as run:
        assert run.path == tmp_path / "run"
        logged = [
            dict(sweep=0, delta=0.123456789012345, label="a"),
            dict(sweep=1, delta=torch.tensor(1e-7, dtype=torch.float64), label="b"),
            dict(sweep=2, delta=np.float32(0.5), label="c"),
        ]
        for row in logged:
            run.log(**row)
        summary = run.write_summary(env_steps=12, sweeps=3, values=torch.tensor([1.0, 2.0]))

    assert read_json(run.path / "config.json") == {
        "task": "gridworld", "seed": 3, "out": str(tmp_path / "run"), "progress": True, "logger": ["csv"],
        "preset": None, "max_sweeps": 7, "gamma": 0.9,
    }

    header, rows = read_metrics(run.path)
    assert header == ["sweep", "delta", "label"]
    assert [int(row["sweep"]) for row in rows] == [0, 1, 2]
    assert [float(row["delta"]) for row in rows] == [0.123456789012345, 1e-7, 0.5]
    assert [row["label"] for row in rows] == ["a", "b", "c"]

    on_disk = read_json(run.path / "summary.json")
    assert on_disk == summary
    assert REQUIRED_SUMMARY_KEYS <= on_disk.keys()
    assert on_disk["recipe"] == "fake"
    assert on_disk["task"] == "gridworld"
    assert on_disk["seed"] == 3
    assert on_disk["status"] == "finished"
    assert on_disk["env_steps"] == 12
    assert on_disk["episodes"] == 0  # not given -> 0
    assert on_disk["sweeps"] == 3
    assert on_disk["values"] == [1.0, 2.0]
    assert on_disk["wall_time_s"] >= 0


def test_summary_written_on_normal_exit_without_write_summary(tmp_path):
    with RunDir.create("fake", SweepConfig(out=tmp_path / "run")) as run:
        run.results["best"] = 1.5
    summary = read_json(run.path / "summary.json")
    assert summary["status"] == "finished"
    assert summary["best"] == 1.5


def test_later_rows_may_add_columns(tmp_path):
    with RunDir.create("fake", SweepConfig(out=tmp_path / "run")) as run:
        run.log(step=0, loss=1.0)
        run.log(step=1, loss=0.5, accuracy=0.25)
        run.log(step=2)
    header, rows = read_metrics(run.path)
    assert header == ["step", "loss", "accuracy"]
    assert rows == [
        {"step": "0", "loss": "1.0", "accuracy": ""},
        {"step": "1", "loss": "0.5", "accuracy": "0.25"},
        {"step": "2", "loss": "", "accuracy": ""},
    ]


def test_metrics_rows_are_on_disk_before_the_run_ends(tmp_path):
    with RunDir.create("fake", SweepConfig(out=tmp_path / "run")) as run:
        run.log(step=0, loss=1.0)
        _, rows = read_metrics(run.path)  # read while the file is still open
        assert rows == [{"step": "0", "loss": "1.0"}]


def test_log_rejects_a_tensor_with_many_entries(tmp_path):
    with RunDir.create("fake", SweepConfig(out=tmp_path / "run")) as run:
        with pytest.raises(ValueError, match="'q'.*shape \\(3,\\)"):
            run.log(q=torch.zeros(3))


def test_default_folder_is_never_overwritten(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    config = SweepConfig(seed=5)
    with RunDir.create("fake", config) as first:
        first.write_summary(result="first")
    with RunDir.create("fake", config) as second:
        second.write_summary(result="second")
    with RunDir.create("fake", config) as third:
        pass

    assert first.path == pathlib.Path("runs/fake/gridworld-seed5")
    assert second.path == pathlib.Path("runs/fake/gridworld-seed5-1")
    assert third.path == pathlib.Path("runs/fake/gridworld-seed5-2")
    assert read_json(first.path / "summary.json")["result"] == "first"
    assert read_json(second.path / "summary.json")["result"] == "second"


def test_explicit_out_is_never_overwritten_but_an_empty_folder_is_used(tmp_path):
    empty = tmp_path / "empty"
    empty.mkdir()
    with RunDir.create("fake", SweepConfig(out=empty)) as run:
        pass
    assert run.path == empty

    with RunDir.create("fake", SweepConfig(out=empty)) as again:
        pass
    assert again.path == tmp_path / "empty-1"


def _claim_in_process(out, barrier, queue):
    """One racing process: wait for the others, then create a RunDir for ``out``; report its folder."""
    barrier.wait()
    with RunDir.create("race", SweepConfig(out=out, progress=False)) as run:
        queue.put(str(run.path))


@pytest.mark.parametrize("existing", [False, True], ids=["new-folder", "existing-empty-out"])
def test_runs_started_together_never_share_a_folder(tmp_path, existing):
    """Six processes claim the same --out at the same moment, five times: six distinct folders each time.
    (The old claim took an existing empty folder as free, so a process could take one just made by another.)"""
    import multiprocessing

    context = multiprocessing.get_context("fork")
    n = 6
    for trial in range(5):
        out = tmp_path / f"trial{trial}"
        if existing:
            out.mkdir()
        barrier, queue = context.Barrier(n), context.Queue()
        processes = [context.Process(target=_claim_in_process, args=(out, barrier, queue)) for _ in range(n)]
        for process in processes:
            process.start()
        folders = [queue.get(timeout=60) for _ in range(n)]
        for process in processes:
            process.join(timeout=60)
            assert process.exitcode == 0
        assert len(set(folders)) == n, sorted(folders)
        for folder in folders:
            assert read_json(pathlib.Path(folder) / "summary.json")["status"] == "finished"


def test_an_existing_empty_default_folder_is_not_reused(tmp_path, monkeypatch):
    """Only an explicit --out may be an existing empty folder; a derived one that exists belongs to someone."""
    monkeypatch.chdir(tmp_path)
    pathlib.Path("runs/fake/gridworld-seed0").mkdir(parents=True)
    with RunDir.create("fake", SweepConfig()) as run:
        pass
    assert run.path == pathlib.Path("runs/fake/gridworld-seed0-1")


def test_config_and_summary_have_the_mode_of_ordinary_files(tmp_path):
    """mkstemp creates 0600 files; the atomic writer must give what open() gives (0o666 minus the umask)."""
    import os
    import stat

    old_umask = os.umask(0o022)
    try:
        with RunDir.create("fake", SweepConfig(out=tmp_path / "run")) as run:
            run.log(step=0)
            run.save_text("notes.txt", "hello")
            run.write_summary()
        for name in ("config.json", "summary.json", "notes.txt", "metrics.csv"):
            assert stat.S_IMODE((run.path / name).stat().st_mode) == 0o644, name
        os.umask(0o077)
        with RunDir.create("fake", SweepConfig(out=tmp_path / "private")) as private:
            pass
        assert stat.S_IMODE((private.path / "summary.json").stat().st_mode) == 0o600
    finally:
        os.umask(old_umask)


def test_json_files_never_hold_nan_or_infinity(tmp_path):
    """Bare NaN is not JSON: non-finite floats are written as null, in results, tensors and NumPy values."""
    with RunDir.create("fake", SweepConfig(out=tmp_path / "run")) as run:
        run.write_summary(final_return=float("nan"), best=float("inf"), worst=-float("inf"),
                          curve=torch.tensor([1.0, float("nan")]), value=np.float32("inf"), nested={"x": [float("nan")]})
    text = (run.path / "summary.json").read_text()
    assert "NaN" not in text and "Infinity" not in text
    summary = json.loads(text, parse_constant=lambda name: pytest.fail(f"{name} in summary.json"))
    assert summary["final_return"] is None and summary["best"] is None and summary["worst"] is None
    assert summary["curve"] == [1.0, None] and summary["value"] is None and summary["nested"] == {"x": [None]}
    assert to_jsonable({"a": float("nan")}) == {"a": None}
    assert type(to_jsonable(np.float64(1.5))) is float


@pytest.mark.parametrize("out, message", [
    ("", "--out must name a folder"),
    ("/proc/rlkit-test/run", "cannot create --out /proc/rlkit-test/run"),
    ("FILE/run", "cannot create --out"),
])
def test_an_unusable_out_raises_one_clear_error_naming_it(tmp_path, out, message):
    from components.io.rundir import RunFolderError

    (tmp_path / "FILE").write_text("a regular file")
    out = pathlib.Path(str(out).replace("FILE", str(tmp_path / "FILE"))) if out else pathlib.Path(out)
    with pytest.raises(RunFolderError, match=message):
        RunDir.create("fake", SweepConfig(out=out))


def test_sigterm_stops_the_run_like_ctrl_c_and_the_summary_says_terminated(tmp_path):
    """SIGTERM raises RunTerminated (a KeyboardInterrupt, so Ctrl-C's save paths run); the old handler comes back."""
    import os
    import signal

    import threading

    from components.io.rundir import RunTerminated

    if threading.current_thread() is not threading.main_thread():
        pytest.skip("signal handlers can only be installed in the main thread")  # (the signal would kill pytest)
    before = signal.getsignal(signal.SIGTERM)
    saved = []
    with pytest.raises(RunTerminated):
        with RunDir.create("fake", SweepConfig(out=tmp_path / "run")) as run:
            try:
                run.record_progress(env_steps=120, episodes=3)
                os.kill(os.getpid(), signal.SIGTERM)
                time.sleep(5)  # the signal arrives before this ends
            except KeyboardInterrupt:
                saved.append("checkpoint")
                os.kill(os.getpid(), signal.SIGTERM)  # a second SIGTERM while saving is ignored
                time.sleep(0.1)
                saved.append("done")
                raise
    assert saved == ["checkpoint", "done"]
    summary = read_json(run.path / "summary.json")
    assert summary["status"] == "terminated"
    assert (summary["env_steps"], summary["episodes"]) == (120, 3)
    assert signal.getsignal(signal.SIGTERM) is before


def test_keep_saves_partial_work_at_intervals_and_on_an_early_stop(tmp_path, monkeypatch):
    """The kept function runs when its interval has passed (from record_progress) and once on a stop."""
    calls = []
    with pytest.raises(KeyboardInterrupt):
        with RunDir.create("fake", SweepConfig(out=tmp_path / "run")) as run:
            clock = [0.0]
            monkeypatch.setattr(run.timer, "elapsed", lambda: clock[0])
            run.keep(lambda: calls.append(clock[0]) or {"saved_at": clock[0]}, every_s=10)
            run.keep(lambda: calls.append("only on stop"))
            for t in (1.0, 5.0, 11.0, 15.0, 22.0):
                clock[0] = t
                run.record_progress(episodes=int(t))
            raise KeyboardInterrupt
    assert calls == [11.0, 22.0, 22.0, "only on stop"]
    summary = read_json(run.path / "summary.json")
    assert summary["saved_at"] == 22.0 and summary["episodes"] == 22 and summary["status"] == "interrupted"
    with pytest.raises(ValueError, match="every_s"):
        run.keep(lambda: None, every_s=0)


def test_a_nan_stop_keeps_the_last_good_checkpoint(tmp_path):
    """After a NonFiniteError the kept functions are not called: they would save tables holding the NaN."""
    calls = []
    with pytest.raises(NonFiniteError):
        with RunDir.create("fake", SweepConfig(out=tmp_path / "run")) as run:
            run.keep(lambda: calls.append("saved"))
            check_finite(3, loss=float("nan"))
    assert calls == []
    assert read_json(run.path / "summary.json")["status"] == "failed"


def test_a_failing_partial_save_does_not_hide_the_runs_own_error(tmp_path, capsys):
    with pytest.raises(RuntimeError, match="boom"):
        with RunDir.create("fake", SweepConfig(out=tmp_path / "run")) as run:
            run.keep(lambda: 1 / 0)
            raise RuntimeError("boom")
    assert "could not save the partial results: ZeroDivisionError" in capsys.readouterr().err
    assert read_json(run.path / "summary.json")["status"] == "failed"


def test_keyboard_interrupt_leaves_an_interrupted_summary_and_the_rows_so_far(tmp_path):
    with pytest.raises(KeyboardInterrupt):
        with RunDir.create("fake", SweepConfig(out=tmp_path / "run")) as run:
            run.log(step=0, ret=1.0)
            run.log(step=1, ret=2.0)
            run.results["episodes"] = 2
            run.results["best_return"] = 2.0
            raise KeyboardInterrupt

    summary = read_json(run.path / "summary.json")
    assert summary["status"] == "interrupted"
    assert summary["episodes"] == 2
    assert summary["best_return"] == 2.0
    assert REQUIRED_SUMMARY_KEYS <= summary.keys()
    _, rows = read_metrics(run.path)
    assert [float(row["ret"]) for row in rows] == [1.0, 2.0]


def test_an_exception_leaves_a_failed_summary_with_the_error(tmp_path):
    with pytest.raises(RuntimeError, match="boom"):
        with RunDir.create("fake", SweepConfig(out=tmp_path / "run")) as run:
            run.write_summary(early=1)  # a failure after write_summary still counts as failed
            raise RuntimeError("boom")
    summary = read_json(run.path / "summary.json")
    assert summary["status"] == "failed"
    assert summary["error"] == "RuntimeError: boom"
    assert summary["early"] == 1


def test_save_json_text_and_figure(tmp_path):
    with RunDir.create("fake", SweepConfig(out=tmp_path / "run")) as run:
        json_path = run.save_json(
            "values.json",
            {"v": torch.arange(3.0), "n": np.int64(4), "a": np.ones((2, 2)), "p": pathlib.Path("x"), 1: 0.5},
        )
        text_path = run.save_text("policy.txt", "> > v\n")
        fig, ax = plt.subplots()
        ax.plot([0, 1], [1, 0])
        figure_path = run.save_figure(fig, "curve")

    assert read_json(json_path) == {"v": [0.0, 1.0, 2.0], "n": 4, "a": [[1.0, 1.0], [1.0, 1.0]], "p": "x", "1": 0.5}
    assert text_path.read_text() == "> > v\n"
    assert figure_path == run.path / "curve.png"
    assert figure_path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not plt.fignum_exists(fig.number)  # closed
    assert not list(run.path.glob("*.tmp")) and not list(run.path.glob(".*"))  # no temp files left


def test_to_jsonable_rejects_unknown_types():
    with pytest.raises(TypeError, match="object"):
        to_jsonable({"x": object()})


def test_checkpoint_round_trip(tmp_path):
    with RunDir.create("fake", SweepConfig(out=tmp_path / "run")) as run:
        path = run.save_checkpoint({"q": torch.arange(4.0)})
    assert torch.equal(torch.load(path)["q"], torch.arange(4.0))


class _Terminal(io.StringIO):
    def isatty(self):
        return True


def test_progress_bar_respects_config(tmp_path, monkeypatch):
    monkeypatch.setattr(sys, "stderr", _Terminal())
    with RunDir.create("fake", SweepConfig(out=tmp_path / "quiet", progress=False)) as run:
        bar = run.progress(total=3, desc="sweeps")
        bar.update()
        assert bar.disable
    with RunDir.create("fake", SweepConfig(out=tmp_path / "loud", progress=True)) as run:
        bar = run.progress(total=3, desc="sweeps")
        bar.update(2)
        assert not bar.disable
        assert bar.n == 2
    assert "sweeps" in sys.stderr.getvalue()


def test_progress_bar_hidden_when_stderr_is_not_a_terminal(tmp_path, monkeypatch):
    monkeypatch.setattr(sys, "stderr", io.StringIO())  # a pipe or a CI log
    with RunDir.create("fake", SweepConfig(out=tmp_path / "piped", progress=True)) as run:
        assert run.progress(total=3, desc="sweeps").disable


# --- parse_config --------------------------------------------------------------------------------


def test_parse_config_defaults():
    config = parse_config(SweepConfig, [])
    assert config == SweepConfig()
    assert config.out is None and config.progress is True


def test_parse_config_maps_flags():
    config = parse_config(
        SweepConfig,
        ["--task", "cliff", "--seed", "4", "--out", "some/dir", "--max-sweeps", "9", "--no-progress"],
    )
    assert config.task == "cliff"
    assert config.seed == 4
    assert config.out == pathlib.Path("some/dir")
    assert config.max_sweeps == 9
    assert config.progress is False
    assert parse_config(SweepConfig, ["--max_sweeps", "3"]).max_sweeps == 3  # underscores work too


@pytest.mark.parametrize(
    "argv, flag",
    [(["--max-sweeps", "0"], "--max-sweeps"), (["--gamma", "1.5"], "--gamma"), (["--seed", "abc"], "--seed")],
)
def test_parse_config_rejects_bad_values_with_exit_code_2(argv, flag, capsys):
    with pytest.raises(SystemExit) as exit_info:
        parse_config(SweepConfig, argv)
    assert exit_info.value.code == 2
    captured = capsys.readouterr()
    assert flag in captured.err
    assert "Traceback" not in captured.err


def test_parse_config_help_shows_field_docstrings(capsys):
    with pytest.raises(SystemExit) as exit_info:
        parse_config(SweepConfig, ["--help"], prog="fake-recipe")
    assert exit_info.value.code == 0
    text = capsys.readouterr().out
    for expected in ["fake-recipe", "--max-sweeps", "Stop after this many sweeps.", "--seed", "Random seed", "--out"]:
        assert expected in text


# --- seeding -----------------------------------------------------------------------------------


def test_seed_everything_makes_random_numbers_reproducible():
    def draw(seed):
        generator = seed_everything(seed)
        return (
            torch.rand(5),
            torch.rand(5, generator=generator),
            np.random.rand(3),
            random.random(),
        )

    first, again, other = draw(11), draw(11), draw(12)
    assert torch.equal(first[0], again[0]) and torch.equal(first[1], again[1])
    assert np.array_equal(first[2], again[2]) and first[3] == again[3]
    assert not torch.equal(first[0], other[0])
    assert not torch.equal(first[1], other[1])


def test_seed_everything_rejects_non_ints():
    with pytest.raises(TypeError, match="seed must be an int"):
        seed_everything(1.5)


# --- plots -------------------------------------------------------------------------------------


def bands(fig) -> list:
    return [c for c in fig.axes[0].collections if isinstance(c, PolyCollection)]


def test_plot_curves_draws_mean_and_standard_error_band_for_several_runs():
    runs = torch.tensor([[0.0, 1.0, 2.0], [2.0, 3.0, 4.0]])  # mean [1, 2, 3], s.e. 1 everywhere
    fig = plot_curves(torch.arange(3), {"Q-learning": runs, "single": [0.0, 0.5, 1.0]}, "episode", "return", "t")
    ax = fig.axes[0]
    assert [line.get_label() for line in ax.get_lines()] == ["Q-learning", "single"]
    assert np.allclose(ax.get_lines()[0].get_ydata(), [1.0, 2.0, 3.0])
    (band,) = bands(fig)  # only the multi-run curve gets a band
    ys = band.get_paths()[0].vertices[:, 1]
    assert np.isclose(ys.min(), 0.0) and np.isclose(ys.max(), 4.0)  # mean ± 1 s.e.
    assert ax.get_xlabel() == "episode" and ax.get_ylabel() == "return" and ax.get_title() == "t"
    plt.close(fig)


def test_plot_curves_single_run_has_no_band_and_checks_shapes():
    fig = plot_curves(None, {"a": np.arange(4.0)})
    assert bands(fig) == []
    plt.close(fig)
    with pytest.raises(ValueError, match="'a' has 4 points"):
        plot_curves([0, 1, 2], {"a": np.arange(4.0)})
    with pytest.raises(ValueError, match="shape"):
        plot_curves(None, {"a": np.zeros((2, 2, 2))})
    plt.close("all")


# --- check_finite ------------------------------------------------------------------------------


def test_check_finite_passes_finite_values():
    check_finite(0, loss=torch.tensor(1.0), q=np.zeros(3), count=torch.arange(3), lr=0.1)


def test_check_finite_names_the_step_and_the_key():
    with pytest.raises(NonFiniteError, match="'target'.*step 42") as error_info:
        check_finite(42, loss=torch.tensor(0.5), target=torch.tensor([1.0, float("nan"), float("inf")]))
    assert error_info.value.step == 42
    assert error_info.value.key == "target"
    assert "2 of 3" in str(error_info.value)
    assert isinstance(error_info.value, ValueError)


def test_check_finite_names_nested_tensordict_keys():
    batch = TensorDict({"next": {"reward": torch.tensor([0.0, float("inf")])}}, batch_size=[2])
    with pytest.raises(NonFiniteError, match="step 3") as error_info:
        check_finite(3, batch=batch)
    assert "reward" in error_info.value.key and "batch" in error_info.value.key


def test_check_finite_on_python_floats():
    with pytest.raises(NonFiniteError, match="'lr' at step 1"):
        check_finite(1, lr=float("nan"))


# --- format_table ------------------------------------------------------------------------------


def test_format_table_aligns_columns():
    text = format_table([["a", 1.0], ["bcd", 2]], header=["name", "value"])
    assert text.splitlines() == ["name  value", "----  -----", "a     1.0", "bcd   2"]
    assert format_table([["x"], ["long", "y"]]).splitlines() == ["x", "long  y"]
    assert format_table([]) == ""


# --- EpisodeStats --------------------------------------------------------------------------------


def test_episode_stats_records_each_runs_episodes_in_order():
    from components.loops.episodes import EpisodeStats

    stats = EpisodeStats(n_runs=2, max_episodes=2)
    rewards = [[1.0, -1.0], [2.0, -1.0], [3.0, -1.0], [4.0, -1.0], [5.0, -1.0]]
    dones = [[False, True], [True, False], [False, True], [True, True], [False, False]]
    for reward, done in zip(rewards, dones):
        stats.update(torch.tensor(reward), torch.tensor(done))
    # Run 0: episodes of 1+2 and 3+4; run 1: three episodes (the third is not recorded: max 2).
    assert stats.returns.tolist() == [[3.0, 7.0], [-1.0, -2.0]]
    assert stats.lengths.tolist() == [[2, 2], [1, 2]]
    assert stats.finished.tolist() == [2, 3]
    assert stats.all_finished and stats.steps == 5
    assert stats.completed_returns().shape == (2, 2)


def test_episode_curve_log_written_as_it_goes_equals_the_curve_written_at_the_end():
    """Rows appear as soon as every run has finished an episode index; the rows are those of one call at the end."""
    from components.loops.episodes import EpisodeCurveLog, EpisodeStats

    generator = torch.Generator().manual_seed(0)
    stats = EpisodeStats(3, 8)
    as_they_go, rows_after_each_step = [], []
    curve = EpisodeCurveLog(lambda **row: as_they_go.append(row))
    for _ in range(60):
        stats.update(torch.rand(3, generator=generator), torch.rand(3, generator=generator) < 0.3)
        curve.update(stats)
        rows_after_each_step.append(len(as_they_go))
        assert len(as_they_go) == int(stats.finished.min().clamp_max(8))
    at_the_end = []
    EpisodeCurveLog(lambda **row: at_the_end.append(row)).update(stats)
    assert [row["episode"] for row in as_they_go] == list(range(1, 9))
    assert rows_after_each_step[0] < 8  # written along the way, not all at once at the end
    for mine, theirs in zip(as_they_go, at_the_end, strict=True):
        assert mine.keys() == theirs.keys()
        assert all(mine[key] == pytest.approx(theirs[key], rel=1e-12) for key in mine)
    steps = stats.lengths.cumsum(1).double().mean(0)
    assert [row["mean_time_steps"] for row in as_they_go] == pytest.approx(steps.tolist())


def test_standard_error_matches_the_plot_band_definition():
    from components.functional import standard_error

    x = torch.tensor([1.0, 2.0, 3.0, 5.0])
    assert standard_error(x) == pytest.approx(float(np.std(x.numpy(), ddof=1) / 2))
    assert standard_error(torch.tensor([4.0])) == 0.0
    per_column = standard_error(torch.tensor([[1.0, 0.0], [3.0, 0.0]]))
    assert per_column.tolist() == pytest.approx([1.0, 0.0])


# ----------------------------------------------------------------------------------------------- OptimalPolicyCheck
def test_optimal_policy_check_on_blackjack():
    import torch

    from components.envs import make_env
    from components.io.reporting import OptimalPolicyCheck

    model = make_env("blackjack").model
    check = OptimalPolicyCheck(model, near_tie=0.02)
    assert len(check.decision_states) == 200 and len(check.clear_states) == 195
    q_star = check.optimal.q_values.unsqueeze(0)
    flipped = q_star.flip(-1)  # every clear-cut state gets the wrong action
    q_values = torch.cat([q_star, flipped])
    assert check.agreement(q_values).tolist() == [1.0, 0.0]
    assert check.agreement(q_values, check.decision_states)[0].item() == 1.0
    values = check.greedy_values(q_values)
    assert values[0].item() == pytest.approx(check.optimal_value, abs=1e-6)
    assert values[1].item() < check.optimal_value - 0.2
    assert len(OptimalPolicyCheck(model, near_tie=0.0).clear_states) == 200
    with pytest.raises(ValueError, match="near_tie"):
        OptimalPolicyCheck(model, near_tie=-1.0)


def test_check_counts_names_the_first_flag_below_its_minimum():
    from components.io import check_counts

    check_counts(("--runs", 1), ("--max-steps", None))  # None: an optional flag left unset
    with pytest.raises(ValueError, match="--episodes must be at least 1, got 0"):
        check_counts(("--runs", 3), ("--episodes", 0), ("--tiles", -1))
    with pytest.raises(ValueError, match="--bins must be at least 2, got 1"):
        check_counts(("--bins", 1), minimum=2)
