"""Learning on dm-control with the value-based recipes: return against env steps, greedy return, wall time.

Runs, in one process, the linear agent (tile-coded SARSA(λ), ``recipes/sarsa_lambda.py`` with its
task settings) and the tabular agent (Q-learning on a discretized state, ``recipes/q_learning.py``) on the
chosen tasks, with a uniformly random policy measured in the same run as the baseline. Prints a Markdown
table -- training return of the first and last ten episodes, the greedy policy's return after training
(one episode per run, no exploration), env steps (control steps of the simulator) and wall time -- and
saves the learning curves (mean training return per episode against env steps) as a PNG::

    MUJOCO_GL=egl python benchmarks/dm_control_learning.py                       # cartpole-balance
    MUJOCO_GL=egl python benchmarks/dm_control_learning.py --tasks cartpole-balance cartpole-swingup \\
        --episodes 150 --runs 4 --figure docs/_static/dm_control_learning.png

Returns are comparable across machines; wall times only within one run (the machine is shared).
"""

from __future__ import annotations

import argparse
import csv
import pathlib
import tempfile
import time

import torch

from components.envs import make_env
from components.io.plots import plot_curves
from recipes import run_recipe

REPEAT = 4  # the linear preset's action repeat on dm-control; the tabular agent gets the same


def random_returns(task: str, runs: int, seed: int) -> float:
    """Mean return of one episode of uniformly random actions (held for REPEAT control steps), ``runs`` copies."""
    env = make_env(task, batch_size=[runs], seed=seed, action_repeat=REPEAT)
    torch.manual_seed(seed)
    trajectory = env.rollout(100_000, break_when_any_done=True)
    return trajectory["next", "reward"].sum(-2).mean().item()


def learn(recipe: str, flags: list[str]) -> tuple[dict, torch.Tensor, float]:
    """Run a recipe in a scratch folder; returns its summary, the mean training return per episode, wall time."""
    with tempfile.TemporaryDirectory() as folder:
        start = time.perf_counter()
        summary = run_recipe(recipe, flags + ["--out", f"{folder}/run", "--no-progress"])
        seconds = time.perf_counter() - start
        with open(pathlib.Path(folder) / "run" / "metrics.csv") as file:
            rows = list(csv.DictReader(file))
    key = next(k for k in rows[0] if k.startswith("return_") or k == "mean_return")
    returns = torch.tensor([float(row[key]) for row in rows if row[key] not in ("", "nan")])
    return summary, returns, seconds


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", nargs="+", default=["cartpole-balance"])
    parser.add_argument("--episodes", type=int, default=150)
    parser.add_argument("--runs", type=int, default=4)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--figure", type=pathlib.Path, default=pathlib.Path("dm_control_learning.png"),
                        help="where to save the learning curves")
    args = parser.parse_args()
    common = ["--episodes", str(args.episodes), "--runs", str(args.runs), "--seed", str(args.seed)]
    agents = {
        "linear SARSA(λ = 0.9), preset": ("sarsa_lambda", common),
        "tabular Q-learning, 6 bins/dim": ("q_learning", common + [
            "--no-compare", "--state-bins", "6", "--epsilon", "0.05", "--alpha", "0.2", "--gamma", "0.99",
            "--action-repeat", str(REPEAT), "--init", str(REPEAT / (1 - 0.99))]),
    }
    print("| task | agent | training return, first 10 episodes | training return, last 10 episodes | "
          "greedy return | env steps | wall time (s) |")
    print("|---|---|---|---|---|---|---|")
    curves = {}
    for task in args.tasks:
        print(f"| {task} | random policy | {random_returns(task, args.runs, args.seed):.0f} | | | | |", flush=True)
        for name, (recipe, flags) in agents.items():
            summary, returns, seconds = learn(recipe, ["--task", task] + flags)
            greedy = next(v for k, v in summary.items() if k.startswith("greedy_return") and not k.endswith("_se"))
            greedy_se = next(v for k, v in summary.items() if k.startswith("greedy_return") and k.endswith("_se"))
            print(f"| {task} | {name} | {returns[:10].mean():.0f} | {returns[-10:].mean():.0f} | "
                  f"{greedy:.0f} ± {greedy_se:.0f} | {summary['env_steps']:,} | {seconds:.0f} |", flush=True)
            curves[f"{task}: {name}"] = returns
    figure = plot_curves(torch.arange(1, args.episodes + 1), curves, "episode (1000 env steps each)",
                         "training return (mean over runs)", f"dm-control, {args.runs} runs per agent")
    args.figure.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(args.figure, dpi=100, bbox_inches="tight")
    print(f"\nlearning curves: {args.figure}")


if __name__ == "__main__":
    main()
