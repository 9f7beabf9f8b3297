"""Behaviour cloning against DAgger on dm-control: small MLP students of a trained agent, at equal label budgets.

The dm-control half of lecture note 004's argument (the finite half, with exact values, is the ``imitation``
recipe's default). The expert is a run of the kit's ``dqn`` recipe (by default trained here: cartpole-swingup,
100k env steps, its default DecQN settings, seed 0; or ``--expert <run folder>`` of any ``dqn``/``ppo``/``a2c``/
``trpo`` run), loaded as a :class:`~components.imitation.CheckpointExpert`. The comparison is the ``imitation``
recipe with ``--expert`` (components.imitation.compare_imitation_with_expert): ``--runs`` independent students
(one 64-64 softmax MLP and one env copy each), behaviour cloning fitted on the first 1, 2, … of the expert's
own episodes, DAgger with β_1 = 1 then 0 for ``--rounds`` rounds of one episode each, every learner scored by
its mean greedy return over ``--eval-episodes`` episodes from the same start states. The baselines measured in
the same run are the expert's and a uniformly random policy's returns on those start states. Prints a
Markdown table (mean ± standard error over the runs, per budget) and the wall time::

    python benchmarks/imitation_dm_control.py                                  # trains the expert (~7 min), then ~6 min
    python benchmarks/imitation_dm_control.py --expert runs/dqn/cartpole-swingup-seed0 --seed 1
    python benchmarks/imitation_dm_control.py --figure docs/images/imitation_cartpole_swingup.png
"""

from __future__ import annotations

import argparse
import json
import math
import pathlib
import shutil
import time

from recipes import run_recipe


def train_expert(folder: pathlib.Path, task: str, frames: int, seed: int, device: str = "auto") -> pathlib.Path:
    """A ``dqn`` run with the recipe's defaults on ``task`` for ``frames`` env steps, in ``folder`` (reused if finished)."""
    summary = folder / "summary.json"
    if summary.is_file() and json.loads(summary.read_text()).get("status") == "finished":
        return folder
    run_recipe("dqn", ["--task", task, "--frames", str(frames), "--eval-every", str(frames // 5), "--seed", str(seed),
                       "--device", device, "--no-progress", "--out", str(folder)])
    return folder


def mean_se(values: list[float]) -> str:
    """``mean ± standard error`` of per-run values."""
    n = len(values)
    mean = sum(values) / n
    se = math.sqrt(sum((v - mean) ** 2 for v in values) / (n - 1) / n) if n > 1 else 0.0
    return f"{mean:.0f} ± {se:.0f}"


def table(summary: dict, episode_steps: int) -> str:
    """The Markdown table of one comparison's summary."""
    lines = ["| expert episodes | labels per run | behaviour cloning | DAgger (after round) |", "|---|---|---|---|"]
    for i, labels in enumerate(summary["labels"]):
        bc = mean_se(summary["bc_value_per_run"][i]) if "bc_value_per_run" in summary else "-"
        dagger = mean_se(summary["dagger_value_per_run"][i]) if "dagger_value_per_run" in summary else "-"
        lines.append(f"| {labels // episode_steps} | {labels} | {bc} | {dagger} |")
    lines.append(f"\nexpert {summary['expert_value']:.0f}, uniformly random policy {summary['random_value']:.0f} "
                 f"(mean greedy return on the same start states)")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--expert", type=pathlib.Path, default=None,
                        help="a trained dqn/ppo/a2c/trpo run folder (default: train a dqn expert into --out)")
    parser.add_argument("--task", default="cartpole-swingup", help="the task of the expert trained here")
    parser.add_argument("--expert-frames", type=int, default=100_000, help="env steps of the expert trained here")
    parser.add_argument("--runs", type=int, default=10)
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--eval-episodes", type=int, default=5)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=pathlib.Path, default=pathlib.Path("runs/benchmarks/imitation_dm_control"))
    parser.add_argument("--device", default="auto", help="where the expert and the students learn (the docs': cpu)")
    parser.add_argument("--figure", type=pathlib.Path, default=None,
                        help="also copy the comparison's figure here (the docs': docs/images/imitation_cartpole_swingup.png)")
    args = parser.parse_args(argv)
    start = time.perf_counter()
    expert = args.expert or train_expert(args.out / f"dqn-{args.task}-seed{args.seed}", args.task,
                                         args.expert_frames, args.seed, args.device)
    expert_s = time.perf_counter() - start
    summary = run_recipe("imitation", ["--expert", str(expert), "--runs", str(args.runs), "--rounds", str(args.rounds),
                                       "--episodes-per-round", "1", "--eval-episodes", str(args.eval_episodes),
                                       "--seed", str(args.seed), "--device", args.device, "--no-covariate-shift",
                                       "--no-progress",
                                       "--out", str(args.out / f"imitation-seed{args.seed}")])
    if args.figure is not None:
        shutil.copyfile(args.out / f"imitation-seed{args.seed}" / "imitation_curves.png", args.figure)
    print(table(summary, summary["steps_per_round"]))
    print(f"\nwall time: expert {expert_s:.0f} s, comparison {summary['wall_time_s']:.0f} s")
    return summary


if __name__ == "__main__":
    main()
