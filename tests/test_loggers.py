"""--logger: TensorBoard / W&B receive the metrics.csv scalars, the config and the videos (issue 17, tracking)."""

import csv
import json
import math
import os
import sys

import pytest

from components.io import BaseConfig, RunDir, check_loggers, parse_config
from components.io.loggers import logger_for, row_step
from recipes import run_recipe

try:
    from tensorboard.backend.event_processing import event_accumulator
    from tensorboard.plugins.hparams import plugin_data_pb2
except ImportError:  # the tracking extra is not installed (CI installs it)
    event_accumulator = plugin_data_pb2 = None

needs_tensorboard = pytest.mark.skipif(event_accumulator is None, reason='needs pip install -e ".[tracking]"')


def event_files(folder):
    """Every TensorBoard event file under ``folder`` (the scalars' and the hparams' sub-run)."""
    return sorted(path for path in folder.rglob("events.out.tfevents.*"))


def read_scalars(folder) -> dict[str, list[tuple[int, float]]]:
    """``{tag: [(step, value), ...]}`` of every scalar under ``folder``."""
    scalars = {}
    for path in event_files(folder):
        events = event_accumulator.EventAccumulator(str(path), size_guidance={event_accumulator.SCALARS: 0})
        events.Reload()
        for tag in events.Tags()["scalars"]:
            scalars.setdefault(tag, []).extend((e.step, e.value) for e in events.Scalars(tag))
    return scalars


def read_hparams(folder) -> dict:
    """The hyperparameters written by ``log_hparams`` under ``folder``, as Python values."""
    for path in event_files(folder):
        events = event_accumulator.EventAccumulator(str(path))
        events.Reload()
        try:
            content = events.PluginTagToContent("hparams")
        except KeyError:  # no hparams in this file
            continue
        for raw in content.values():
            data = plugin_data_pb2.HParamsPluginData.FromString(raw)
            if data.HasField("session_start_info"):
                return {key: value.WhichOneof("kind") and getattr(value, value.WhichOneof("kind"))
                        for key, value in data.session_start_info.hparams.items()}
    return {}


def read_metrics(folder):
    with open(folder / "metrics.csv", newline="") as file:
        return list(csv.DictReader(file))


@needs_tensorboard
def test_value_iteration_with_tensorboard_logs_the_metrics_csv_columns_and_the_config(tmp_path):
    summary = run_recipe("value_iteration", ["--task", "gridworld-4x3", "--out", str(tmp_path), "--no-progress",
                                             "--logger", "tensorboard"])
    assert summary["status"] == "finished"
    rows = read_metrics(tmp_path)
    columns = list(rows[0])
    assert columns[0] == "sweep" and len(columns) >= 2
    scalars = read_scalars(tmp_path / "tensorboard")
    assert set(scalars) == set(columns)  # every column of metrics.csv, nothing else
    for column in columns:
        # one point per row, at the row's sweep, with the value metrics.csv holds (float32 in the event file)
        assert [step for step, _ in scalars[column]] == [int(row["sweep"]) for row in rows]
        assert [value for _, value in scalars[column]] == pytest.approx([float(row[column]) for row in rows], rel=1e-6)
    hparams = read_hparams(tmp_path / "tensorboard")
    config = json.loads((tmp_path / "config.json").read_text())
    assert hparams["task"] == "gridworld-4x3" and hparams["tol"] == pytest.approx(config["tol"])
    assert hparams["seed"] == 0 and json.loads(hparams["logger"]) == ["tensorboard"]
    assert hparams["gamma"] == "null"  # None, as config.json writes it


@needs_tensorboard
def test_default_logger_writes_only_metrics_csv_and_tensorboard_leaves_it_as_it_is(tmp_path):
    for name, extra in (("csv", []), ("tb", ["--logger", "tensorboard"])):
        run_recipe("value_iteration", ["--task", "gridworld-4x3", "--out", str(tmp_path / name), "--no-progress", *extra])
    assert not (tmp_path / "csv" / "tensorboard").exists() and not (tmp_path / "csv" / "wandb").exists()
    assert json.loads((tmp_path / "csv" / "config.json").read_text())["logger"] == ["csv"]
    assert (tmp_path / "csv" / "metrics.csv").read_bytes() == (tmp_path / "tb" / "metrics.csv").read_bytes()


@needs_tensorboard
def test_step_is_env_steps_then_episode_then_sweep_else_the_row_index(tmp_path):
    config = BaseConfig(logger=("tensorboard",), out=tmp_path, progress=False)
    with RunDir.create("test", config) as run:
        run.log(env_steps=100, episode=3, ret=1.5)  # env_steps wins
        run.log(episode=4, ret=2.5)                 # then episode
        run.log(method="td", rms=0.25)              # no step column: the row's index (2); strings are skipped
        run.log(env_steps=float("nan"), sweep=7, ok=True, ret=float("nan"))  # a NaN step is passed over; booleans skipped
        assert logger_for(tmp_path / "some.gif") is run.logger
    assert logger_for(tmp_path / "some.gif") is None  # closed with the run
    scalars = read_scalars(tmp_path / "tensorboard")
    assert set(scalars) == {"env_steps", "episode", "ret", "rms", "sweep"}
    assert [step for step, _ in scalars["ret"]] == [100, 4, 7]
    assert scalars["rms"] == [(2, 0.25)]
    assert math.isnan(scalars["ret"][2][1])
    assert row_step({"episodes": 9.0}, 5) == 9 and row_step({"x": 1}, 5) == 5


@needs_tensorboard
def test_logger_is_closed_and_flushed_when_the_run_crashes(tmp_path):
    config = BaseConfig(logger=("tensorboard",), out=tmp_path, progress=False)
    with pytest.raises(KeyboardInterrupt):
        with RunDir.create("test", config) as run:
            run.log(episode=1, ret=3.0)
            raise KeyboardInterrupt
    assert run.logger.loggers == {}  # closed
    assert read_scalars(tmp_path / "tensorboard")["ret"] == [(1, 3.0)]
    assert json.loads((tmp_path / "summary.json").read_text())["status"] == "interrupted"


def test_unknown_logger_is_refused_naming_the_flag_and_the_choices(tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_info:
        run_recipe("value_iteration", ["--out", str(tmp_path / "x"), "--logger", "tb"])
    err = capsys.readouterr().err
    assert exit_info.value.code == 2 and "--logger" in err and "tensorboard" in err and "wandb" in err
    with pytest.raises(ValueError, match=r"--logger 'tb' is not a logger; choose from csv, tensorboard, wandb"):
        check_loggers(["tb"])  # the library path (RunDir.create) says the same
    with pytest.raises(ValueError, match="--logger 'mlflow'"):
        RunDir.create("test", BaseConfig(logger=("mlflow",), out=tmp_path / "y"))
    assert not (tmp_path / "x").exists() and not (tmp_path / "y").exists()


def test_missing_package_is_one_line_naming_the_extra(tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "tensorboard", None)  # `import tensorboard` now raises ImportError
    with pytest.raises(SystemExit) as exit_info:
        parse_config(BaseConfig, ["--logger", "tensorboard"], prog="recipe")
    err = capsys.readouterr().err
    assert exit_info.value.code == 2
    line = err.strip().splitlines()[0]
    assert line == ("recipe: error: --logger tensorboard needs the package 'tensorboard', which is not installed; "
                    'install the tracking extra: pip install -e ".[tracking]"')
    with pytest.raises(ValueError, match=r'pip install -e "\.\[tracking\]"'):
        RunDir.create("test", BaseConfig(logger=("tensorboard",), out=tmp_path / "x"))
    assert not (tmp_path / "x").exists()  # refused before any folder is made
    parse_config(BaseConfig, ["--logger", "csv"])  # csv needs nothing


@needs_tensorboard
def test_video_goes_to_tensorboard(tmp_path):
    from PIL import Image

    run_recipe("sarsa_lambda", ["--task", "cartpole-swingup", "--episodes", "1", "--runs", "2", "--max-steps", "40",
                                       "--lmbda", "0.5", "--epsilon", "0.1", "--video", "--no-progress",
                                       "--out", str(tmp_path), "--logger", "tensorboard"])
    gif = (tmp_path / "greedy_policy.gif").read_bytes()
    (path,) = [p for p in event_files(tmp_path / "tensorboard") if p.parent.name == "tensorboard"]
    events = event_accumulator.EventAccumulator(str(path), size_guidance={event_accumulator.IMAGES: 0})
    events.Reload()
    assert events.Tags()["images"] == ["greedy_policy"]
    (image,) = events.Images("greedy_policy")
    assert image.encoded_image_string == gif and (image.width, image.height) == Image.open(tmp_path / "greedy_policy.gif").size
    assert image.step == max(int(row["episode"]) for row in read_metrics(tmp_path))


def test_wandb_offline_writes_into_the_run_folder(tmp_path, monkeypatch):
    pytest.importorskip("wandb")
    monkeypatch.setenv("WANDB_MODE", "unset")  # so that the test's end restores the variable as it was
    monkeypatch.delenv("WANDB_MODE")
    monkeypatch.setenv("WANDB_SILENT", "true")
    run_recipe("value_iteration", ["--task", "gridworld-4x3", "--out", str(tmp_path), "--no-progress",
                                   "--logger", "wandb"])
    assert os.environ["WANDB_MODE"] == "offline"
    (run_folder,) = (tmp_path / "wandb").glob("offline-run-*")
    assert list(run_folder.glob("*.wandb"))  # the run's log, to `wandb sync` later
