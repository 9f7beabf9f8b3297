"""Return of the dqn recipe on dm-control tasks at given env-step budgets, against a random policy and SAC.

Run: ``MUJOCO_GL=egl python benchmarks/dqn_dm_control.py --tasks cartpole-swingup --seeds 0 1 2 --frames 500000``
(``--checkpoints 100000 500000``: the budgets reported; ``--out``: where the runs go; every other flag after
``--`` goes to the recipe, e.g. ``-- --head joint --n-steps 1``). Prints a Markdown table.

For every task and seed it runs ``python -m recipes dqn --task T --seed S --frames F`` (in this process,
one after the other) with a greedy evaluation at every reported budget, and reads its summary: the
greedy return (``--eval-episodes`` episodes) at each budget, the wall time to get there, and the first
budget at which the greedy return reached ``--reach`` (800, the issue's mark on cartpole-swingup).
The baselines are measured in the same process: a uniformly random policy over the same discretized
actions with the same action repeat (10 episodes), and the published reference, SAC at 500k env steps
(from the issue: cartpole-swingup 835, cartpole-balance 984, ball_in_cup-catch 978, reacher-easy 918,
walker-walk 953), given as a ratio. Each budget's number is the mean of the last ``--window``
evaluations up to it (3: 20k env steps), since one evaluation of a few episodes is noisy.

Runs can be split over processes (e.g. one per core, ``OMP_NUM_THREADS=1``) that share ``--out``; then
``--report`` with all the tasks and seeds tabulates the finished runs without running anything.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import pathlib
import sys

os.environ.setdefault("MUJOCO_GL", "egl")

import torch  # noqa: E402  (torch before dm_control: see components/envs/dm_control.py)

from components.functional.statistics import standard_error  # noqa: E402
from recipes import dqn  # noqa: E402

SAC_500K = {"cartpole-swingup": 835, "cartpole-balance": 984, "ball_in_cup-catch": 978, "reacher-easy": 918,
            "walker-walk": 953}


def random_return(task: str, run_config: dict, episodes: int = 10, seed: int = 0) -> float:
    """Mean return of uniformly random actions over the bins a run acted in, ``episodes`` episodes.

    ``run_config``: the run's saved ``config.json`` (its action repeat, head and bins; the recipe's
    defaults for what it lacks)."""
    torch.manual_seed(seed)
    setting = {name: run_config.get(name, getattr(dqn.Config, name)) for name in ("action_repeat", "head", "action_bins")}
    env = dqn.make_training_env(task, setting["action_repeat"], setting["head"], setting["action_bins"], seed)
    returns = []
    for _ in range(episodes):
        rollout = env.rollout(100_000, break_when_any_done=True)
        returns.append(rollout["next", "reward"].sum().item())
    return sum(returns) / len(returns)


def greedy_at(summary: dict, budget: int, window: int) -> tuple[float, float]:
    """The mean greedy return of the last ``window`` evaluations at or before ``budget`` env steps, and the
    wall time (s) at the last of them. One evaluation of a few episodes is noisy (ball_in_cup-catch went
    955 -> 252 -> 972 over three evaluations 10k env steps apart), so the table reports a short window."""
    steps = [e[0] for e in summary["evaluations"]]
    at = max(i for i, s in enumerate(steps) if s <= budget)
    returns = [e[1] for e in summary["evaluations"][max(0, at - window + 1):at + 1]]
    return sum(returns) / len(returns), summary["evaluation_wall_s"][at]


def plot_learning_curves(curves: dict, path: pathlib.Path) -> None:
    """One panel per task: the greedy return against env steps (mean ± s.e. over seeds), with the random
    policy and SAC at 500k as horizontal lines. ``curves``: task -> (summaries, random return)."""
    import matplotlib.pyplot as plt

    from components.io.plots import plot_curves, use_agg_backend

    use_agg_backend()
    columns = min(3, len(curves))
    rows = -(-len(curves) // columns)
    fig, axes = plt.subplots(rows, columns, figsize=(4.6 * columns, 3.4 * rows), squeeze=False)
    for ax, (task, (summaries, baseline)) in zip(axes.flat, curves.items()):
        length = min(len(s["evaluations"]) for s in summaries)
        steps = [e[0] for e in summaries[0]["evaluations"][:length]]
        returns = torch.tensor([[e[1] for e in s["evaluations"][:length]] for s in summaries])
        seeds = f"{len(summaries)} seed{'s' if len(summaries) > 1 else ''}"
        plot_curves(torch.tensor(steps), {f"dqn ({seeds})": returns}, "env steps",
                    "greedy return", task, ax=ax)
        ax.axhline(baseline, color="0.5", linestyle=":", label="random policy")
        if task in SAC_500K:
            ax.axhline(SAC_500K[task], color="k", linestyle="--", linewidth=1, label="SAC at 500k")
        ax.set_ylim(0, 1000)
        ax.xaxis.set_major_formatter(lambda x, _: f"{x / 1000:.0f}k")
        ax.legend(loc="center right", fontsize="small")
    for ax in list(axes.flat)[len(curves):]:
        ax.axis("off")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    print(f"figure: {path}")


def load_summary(folder: pathlib.Path) -> dict | None:
    path = folder / "summary.json"
    return json.loads(path.read_text()) if path.exists() else None


# Flags that differ from run to run by design, left out when telling a run's settings.
PER_RUN_FLAGS = {"task", "seed", "out", "progress", "frames", "eval_every", "eval_episodes", "resume", "threads"}


def non_default_flags(folder: pathlib.Path) -> list[str]:
    """The recipe flags of the run in ``folder`` (its ``config.json``) that differ from ``dqn.Config``'s defaults."""
    path = folder / "config.json"
    if not path.exists():
        return ["(no config.json)"]
    saved = json.loads(path.read_text())
    task = saved["task"]

    def differing(given: dict) -> set:
        built = dqn.Config(task=task, **given)  # with the values the config derives from the others
        return {f.name for f in dataclasses.fields(dqn.Config) if f.name not in PER_RUN_FLAGS and f.name in saved
                and saved[f.name] != (list(v) if isinstance(v := getattr(built, f.name), tuple) else v)}

    candidates = differing({})
    # Keep the flags the run needs: a value derived from another flag (--slice-len from --n-steps) is left out.
    needed = []
    for name in sorted(candidates):
        rest = {other: saved[other] for other in candidates if other != name}
        try:
            if name in differing(rest):
                needed.append(name)
        except (ValueError, TypeError):
            needed.append(name)
    flags = []
    for name in [f.name for f in dataclasses.fields(dqn.Config) if f.name in needed]:
        value, flag = saved[name], "--" + name.replace("_", "-")
        flags.append(flag if value is True else f"--no-{flag[2:]}" if value is False else f"{flag} {value}")
    return flags


def main(argv=None) -> None:
    argv = list(sys.argv[1:] if argv is None else argv)
    extra = argv[argv.index("--") + 1:] if "--" in argv else []
    argv = argv[:argv.index("--")] if "--" in argv else argv
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--tasks", nargs="*", default=list(SAC_500K))
    parser.add_argument("--seeds", nargs="*", type=int, default=[0, 1, 2])
    parser.add_argument("--frames", type=int, default=500_000, help="env steps per run")
    parser.add_argument("--checkpoints", nargs="*", type=int, default=[100_000, 500_000],
                        help="env-step budgets to report (each a multiple of the evaluation interval)")
    parser.add_argument("--window", type=int, default=3,
                        help="report the mean of this many evaluations ending at each budget")
    parser.add_argument("--reach", type=float, default=800.0, help="report the env steps to reach this greedy return")
    parser.add_argument("--eval-every", type=int, default=10_000)
    parser.add_argument("--out", type=pathlib.Path, default=pathlib.Path("runs/benchmark_dqn"))
    parser.add_argument("--figure", type=pathlib.Path, default=None,
                        help="also save the learning curves (one panel per task) to this image file")
    parser.add_argument("--device", default=None, help="the recipe's --device (default its own: auto)")
    parser.add_argument("--report", action="store_true",
                        help="run nothing: tabulate the finished runs already in --out (<task>-seed<seed>/)")
    args = parser.parse_args(argv)
    if args.device is not None:
        extra = [*extra, "--device", args.device]
    if args.window < 1:
        parser.error(f"--window must be a positive integer, got {args.window}")
    checkpoints = [c for c in args.checkpoints if c <= args.frames]
    rows, curves, settings = [], {}, set()
    for task in args.tasks:
        summaries = []
        for seed in args.seeds:
            out = args.out / f"{task}-seed{seed}"
            if args.report:
                summary = load_summary(out)
                if summary is None or summary.get("status") != "finished":
                    print(f"{task} seed {seed}: no finished run in {out}, left out", flush=True)
                    continue
                settings.add(" ".join(non_default_flags(out)) or "recipe defaults")
            else:
                summary = dqn.main(["--task", task, "--seed", str(seed), "--frames", str(args.frames),
                                    "--eval-every", str(args.eval_every), "--out", str(out), "--no-progress",
                                    *extra])
            summary["seed"] = seed
            summaries.append(summary)
        if not summaries:
            continue
        first_config = args.out / f"{task}-seed{summaries[0]['seed']}" / "config.json"
        baseline = random_return(task, json.loads(first_config.read_text()) if first_config.exists() else {})
        curves[task] = (summaries, baseline)
        for budget in checkpoints:
            runs = [s for s in summaries if s["env_steps"] >= budget]
            if not runs:
                continue
            values, walls = zip(*(greedy_at(s, budget, args.window) for s in runs))
            mean = sum(values) / len(values)
            reference = SAC_500K.get(task)
            rows.append((task, budget, mean, standard_error(torch.tensor(values)) if len(values) > 1 else float("nan"),
                         [round(v) for v in values], [s["seed"] for s in runs], baseline, reference,
                         mean / reference if reference else float("nan"), sum(walls) / len(walls)))
        reached = []
        for summary in summaries:
            hits = [e[0] for e in summary["evaluations"] if e[1] >= args.reach]
            reached.append(hits[0] if hits else math.inf)
        print(f"{task}: env steps to a greedy return >= {args.reach:g}, per seed {[s['seed'] for s in summaries]}: "
              f"{reached}", flush=True)
    if not args.report:
        settings = {" ".join(extra) or "recipe defaults"}
    if len(settings) > 1:
        print(f"\nwarning: the runs in {args.out} were not all run with the same flags: {sorted(settings)}")
    print(f"\ndqn ({'; '.join(sorted(settings))}); greedy return, the mean of the last {args.window} "
          f"evaluations at each budget, mean ± s.e. over seeds\n")
    print("| task | env steps | dqn | per seed | seeds | random policy | SAC (500k) | dqn / SAC | wall time (s) |")
    print("| --- | ---: | ---: | --- | --- | ---: | ---: | ---: | ---: |")
    for task, budget, mean, se, values, seeds, baseline, reference, ratio, wall in rows:
        spread = f" ± {se:.0f}" if len(values) > 1 else ""
        print(f"| {task} | {budget:,} | {mean:.0f}{spread} | {values} | {seeds} | {baseline:.0f} | "
              f"{reference or '—'} | {ratio:.2f} | {wall:.0f} |")
    if args.figure is not None and curves:
        plot_learning_curves(curves, args.figure)
    final = [row for row in rows if row[1] == max(checkpoints) and row[7]]
    if final:
        within = [row[0] for row in final if row[8] >= 0.95]
        print(f"\nat {max(checkpoints):,} env steps, within 5% of SAC or above on {len(within)} of {len(final)} "
              f"tasks: {', '.join(within) or 'none'}")


if __name__ == "__main__":
    main()
