"""The on-policy recipes (ppo, trpo, a2c) on dm-control at a budget of env steps, against CleanRL's PPO.

Run::

    MUJOCO_GL=egl OMP_NUM_THREADS=1 python benchmarks/on_policy_dm_control.py --methods ppo \
        --tasks cartpole-swingup --seeds 0 1 2 --frames 1000000
    python benchmarks/on_policy_dm_control.py --methods ppo --tasks cartpole-swingup --seeds 0 --report

For every method, task and seed it runs ``python -m recipes <method> --task T --seed S --frames F`` in this
process (one after the other; split the runs over processes that share ``--out``, one per core, and tabulate
them with ``--report``), with a greedy (mean-action) evaluation of ``--eval-episodes`` episodes every
``--eval-every`` env steps, the networks learning on ``--device`` (default ``auto``: a GPU if torch sees one;
the envs step on the CPU either way). It prints a Markdown table per method: per task the final greedy return (the mean
of the last ``--window`` evaluations), the mean return of the last 10 training episodes (sampled actions: what
CleanRL's curves show), each seed's numbers, the wall time per 1M env steps and the share of it spent
collecting (stepping the envs with the policy) and updating; and CleanRL's ``ppo_continuous_action`` at 1M
env steps, 3 seeds (the CleanRL docs, rl-algorithms/ppo.md): the issue's published anchor.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import pathlib
import sys

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

CLEANRL_PPO_1M = {"cartpole-swingup": 641, "cartpole-balance": 855, "ball_in_cup-catch": 901, "reacher-easy": 626,
                  "walker-walk": 393, "cheetah-run": 433, "finger-spin": 590, "pendulum-swingup": 243}
"""CleanRL's ppo_continuous_action on dm-control at 1M env steps, mean of 3 seeds (its docs)."""


def run_folder(out: pathlib.Path, method: str, task: str, seed: int) -> pathlib.Path:
    return out / method / f"{task}-seed{seed}"


def run(method: str, task: str, seed: int, args, extra: list[str]) -> None:
    from recipes import run_recipe

    folder = run_folder(args.out, method, task, seed)
    if (folder / "summary.json").exists() and json.loads((folder / "summary.json").read_text()).get("status") == "finished":
        print(f"{folder}: finished earlier, kept")
        return
    run_recipe(method, ["--task", task, "--seed", str(seed), "--frames", str(args.frames), "--eval-every",
                        str(args.eval_every), "--eval-episodes", str(args.eval_episodes), "--device", args.device,
                        "--no-progress", "--out", str(folder), *extra])


def read(folder: pathlib.Path, window: int) -> dict | None:
    path = folder / "summary.json"
    if not path.exists():
        return None
    summary = json.loads(path.read_text())
    evaluations = summary.get("evaluations") or []
    greedy = [e[1] for e in evaluations[-window:]]
    with open(folder / "metrics.csv") as file:
        train = [float(r["train_return"]) for r in csv.DictReader(file) if r.get("train_return") not in (None, "", "nan")]
    per_million = 1e6 / max(summary["env_steps"], 1)
    return dict(greedy=sum(greedy) / len(greedy), train=sum(train[-10:]) / len(train[-10:]) if train else math.nan,
                wall_per_1m=summary["wall_time_s"] * per_million, collect=summary.get("collect_s", math.nan),
                update=summary.get("update_s", math.nan), env_steps=summary["env_steps"])


def report(args) -> None:
    for method in args.methods:
        print(f"\n{method} at {args.frames:,} env steps ({len(args.seeds)} seeds; greedy: mean of the last "
              f"{args.window} evaluations of {args.eval_episodes} episodes)\n")
        print("| task | greedy return (per seed) | training return, last 10 episodes | CleanRL PPO 1M | "
              "wall time per 1M env steps | collecting / updating |")
        print("|---|---|---|---|---|---|")
        for task in args.tasks:
            results = [r for r in (read(run_folder(args.out, method, task, s), args.window) for s in args.seeds) if r]
            if not results:
                continue
            mean = sum(r["greedy"] for r in results) / len(results)
            train = sum(r["train"] for r in results) / len(results)  # NaN (shown "nan") if no episode finished
            wall = sum(r["wall_per_1m"] for r in results) / len(results)
            share = sum(r["collect"] for r in results) / max(sum(r["collect"] + r["update"] for r in results), 1e-9)
            seeds = ", ".join(f"{r['greedy']:.0f}" for r in results)
            print(f"| {task} | {mean:.0f} ({seeds}) | {train:.0f} | {CLEANRL_PPO_1M.get(task, '–')} | "
                  f"{wall / 60:.0f} min | {share:.0%} / {1 - share:.0%} |")


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--methods", nargs="+", default=["ppo"], choices=["ppo", "trpo", "a2c"])
    parser.add_argument("--tasks", nargs="+", default=["cartpole-swingup"])
    parser.add_argument("--seeds", nargs="+", type=int, default=[0])
    parser.add_argument("--frames", type=int, default=1_000_000)
    parser.add_argument("--eval-every", type=int, default=50_000)
    parser.add_argument("--eval-episodes", type=int, default=10)
    parser.add_argument("--window", type=int, default=3)
    parser.add_argument("--device", default="auto",
                        help="where the networks learn: auto, cpu, cuda, cuda:N or mps (the recipes' --device)")
    parser.add_argument("--out", type=pathlib.Path, default=pathlib.Path("runs/benchmarks/on_policy"))
    parser.add_argument("--report", action="store_true", help="tabulate the finished runs only")
    args, extra = parser.parse_known_args(argv)
    extra = [e for e in extra if e != "--"]
    if not args.report:
        for method in args.methods:
            for task in args.tasks:
                for seed in args.seeds:
                    run(method, task, seed, args, extra)
    report(args)


if __name__ == "__main__":
    main()
