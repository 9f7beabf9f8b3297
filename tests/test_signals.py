"""SIGTERM and Ctrl-C (SIGINT) in the middle of a real run: the run stops cleanly and keeps its work.

Each test starts ``python -m recipes <name>`` in a subprocess with a budget far too large to finish,
waits until the run has written something, sends the signal and checks the exit code (143 for SIGTERM,
130 for Ctrl-C), the summary's status and progress, and what was kept (checkpoint, metrics rows).

The child starts in a session of its own (a Ctrl-C in the terminal running pytest does not reach it)
and with the default SIGINT disposition: a process started in the background by a shell ignores SIGINT,
and Python then installs no KeyboardInterrupt handler, so an inherited "ignore" is reset first.
"""

from __future__ import annotations

import csv
import json
import pathlib
import signal
import subprocess
import sys
import time

import pytest

from test_dqn_recipe import TINY  # (pytest puts tests/ on sys.path)

EXIT_CODES = {signal.SIGTERM: 143, signal.SIGINT: 130}
STATUS = {signal.SIGTERM: "terminated", signal.SIGINT: "interrupted"}


def _default_sigint():
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def start_recipe(name: str, out: pathlib.Path, *flags: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "recipes", name, "--out", str(out), *flags],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True, preexec_fn=_default_sigint)


def metrics_rows(folder: pathlib.Path) -> list[dict]:
    path = folder / "metrics.csv"
    if not path.exists():
        return []
    with open(path, newline="") as file:
        return list(csv.DictReader(file))


def wait_for(condition, process: subprocess.Popen, timeout: float = 240.0) -> None:
    """Wait until ``condition()`` holds; fail if the process ends first or the time runs out."""
    deadline = time.monotonic() + timeout
    while not condition():
        if process.poll() is not None:
            pytest.fail(f"the run ended before the signal (exit {process.returncode}): {process.stderr.read()}")
        if time.monotonic() > deadline:
            process.kill()
            pytest.fail("the run wrote nothing in time")
        time.sleep(0.2)


def stop(process: subprocess.Popen, signum) -> tuple[int, str]:
    process.send_signal(signum)
    try:
        _, err = process.communicate(timeout=120)
    except subprocess.TimeoutExpired:
        process.send_signal(signal.SIGUSR1)  # where it is stuck: every thread's stack, on its stderr
        time.sleep(5)
        process.kill()
        _, err = process.communicate()
        pytest.fail(f"the run did not stop within 120 s of the signal; its stderr, stacks last:\n{err[-20000:]}")
    return process.returncode, err


def last_line(err: str) -> str:
    return [line for line in err.splitlines() if line.strip()][-1]


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
def test_a_tabular_run_stopped_by_a_signal_keeps_its_curve_table_and_progress(tmp_path, signum):
    out = tmp_path / "sarsa"
    process = start_recipe("sarsa", out, "--episodes", "1000000", "--runs", "2", "--no-progress")
    wait_for(lambda: len(metrics_rows(out)) >= 3, process)
    code, err = stop(process, signum)

    assert code == EXIT_CODES[signum], err
    assert str(out) in last_line(err) and STATUS[signum] in last_line(err)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == STATUS[signum]
    assert summary["env_steps"] > 0 and summary["episodes"] >= 6  # the progress made, not 0
    rows = metrics_rows(out)
    assert len(rows) >= 3 and [int(row["episode"]) for row in rows] == list(range(1, len(rows) + 1))
    import torch

    # the Q-tables as they were when the signal came

    state = torch.load(out / "checkpoint.pt", weights_only=True)
    assert state["q"]["table"].shape[0] == 2
    assert int(state["episode_stats"]["finished"].min()) >= len(rows)


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
def test_a_dqn_run_stopped_by_a_signal_saves_a_checkpoint_and_a_summary(tmp_path, signum):
    out = tmp_path / "dqn"
    process = start_recipe("dqn", out, *TINY, "--frames", "100000000")
    wait_for(lambda: any(row.get("episode") for row in metrics_rows(out)), process)  # training has begun
    code, err = stop(process, signum)

    assert code == EXIT_CODES[signum], err
    assert str(out) in last_line(err)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == STATUS[signum]
    assert summary["env_steps"] > 0 and summary["episodes"] >= 1  # the progress made, not 0
    from components.io.checkpoint import open_checkpoint

    checkpoint = open_checkpoint(out)  # complete and verified
    assert checkpoint.manifest["reason"] == "interrupted" and checkpoint.manifest["agent_steps"] > 0


def test_sigusr1_prints_where_a_run_is_and_the_run_goes_on(tmp_path):
    out = tmp_path / "sarsa"
    process = start_recipe("sarsa", out, "--episodes", "1000000", "--runs", "2", "--no-progress")
    wait_for(lambda: len(metrics_rows(out)) >= 3, process)
    process.send_signal(signal.SIGUSR1)
    rows_then = len(metrics_rows(out))
    wait_for(lambda: len(metrics_rows(out)) > rows_then + 2, process)  # still learning after the stack dump
    code, err = stop(process, signal.SIGTERM)
    assert code == 143, err
    assert "most recent call first" in err and "recipes/sarsa.py" in err.replace("\\", "/"), err
