"""The dqn recipe against Stable-Baselines3's DQN at equal settings, and one version of the kit against another.

Stable-Baselines3 is not a dependency of the kit: install it into the benchmark's environment with
``pip install -e ".[bench]"`` (the ``bench`` extra). Two measurements, each printed as a Markdown table:

* ``--what update``: milliseconds per gradient step, inside the update (sample a mini-batch, loss,
  backward, clip, Adam, target update). Every variant runs in a worker process of its own that fills a
  replay memory with ``--fill`` steps of its untrained agent and then, on the driver's word, times one
  block of ``--updates`` gradient steps; the driver asks the variants in turn, one block at a time, for
  ``--repeats`` rounds, so that they share the machine's load. The table gives the medians and the
  median, over rounds, of each variant's time divided by the first variant's (measured in the same round).
* ``--what collect``: milliseconds per env step of acting and stepping alone (no gradient steps), ε held
  at 0.04 so that the network picks the actions, in blocks of 256 steps timed in turn as above.
* ``--what profile``: where a gradient step of this checkout goes, by the profiler labels of
  ``dqn.update``'s phases (sampling, loss, backward and clipping, Adam, target update, priorities).
* ``--what run``: whole training runs of ``--frames`` env steps, ``--seeds`` seeds, one run at a time, the
  variants alternating: env steps per second of training (acting, stepping and updating; the kit's two
  evaluations, before and after, are left out, and SB3 evaluates after training), gradient steps per second
  inside the updates, and the greedy return over 10 episodes at the end.

The variants: ``sb3`` (SB3's ``DQN``) and ``kit`` (``python -m recipes dqn``); ``kit@<folder>`` is the
kit of another checkout (e.g. a ``git worktree`` of an earlier commit: the "before" of a speed change),
run with that folder first on ``PYTHONPATH``. ``--settings equal`` is the rl-baselines3-zoo configuration
of DQN on CartPole-v1 (batch 64, a 256-256 MLP, lr 2.3e-3, γ 0.99, one-step targets without double Q,
uniform replay of 100k, 128 gradient steps per 256 env steps, ε from 1 to 0.04 over 16% of 50k steps,
gradient norm 10, Huber loss), which the kit's flags reproduce; the one difference is the target network:
SB3 copies the weights every 10 env steps, the kit moves them by τ = 0.005 after every gradient step.
``--settings defaults`` is the dqn recipe's own configuration on ``--task`` (kit variants only).

Run (each line one measurement; ``--what run`` takes about 15 minutes per variant at 50k steps and 3 seeds)::

    python benchmarks/dqn_vs_sb3.py --what update --variants kit sb3
    python benchmarks/dqn_vs_sb3.py --what profile --settings defaults --task cartpole-swingup
    python benchmarks/dqn_vs_sb3.py --what run --variants kit sb3 --seeds 0 1 2
    git worktree add /tmp/kit-before <commit> && \\
        python benchmarks/dqn_vs_sb3.py --what update --settings defaults --task cartpole-swingup \\
        --variants kit@/tmp/kit-before kit

Timings are for comparison within one run only: the ratios are the result, not the milliseconds.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import statistics
import subprocess
import sys
import tempfile
import time

ROOT = pathlib.Path(__file__).resolve().parents[1]
FRAMES = 50_000
"""The zoo's budget for DQN on CartPole-v1."""

# The rl-baselines3-zoo hyperparameters of DQN on CartPole-v1 (hyperparams/dqn.yml), as SB3 arguments ...
SB3_EQUAL = dict(learning_rate=2.3e-3, batch_size=64, buffer_size=100_000, learning_starts=1000, gamma=0.99,
                 target_update_interval=10, train_freq=256, gradient_steps=128, exploration_fraction=0.16,
                 exploration_final_eps=0.04, max_grad_norm=10, policy_kwargs=dict(net_arch=[256, 256]))
# ... and as the dqn recipe's flags (the ε schedule in env steps: 16% of the 50k-step budget)
KIT_EQUAL = ["--task", "CartPole-v1", "--head", "joint", "--hidden", "256", "256", "--batch-size", "64",
             "--lr", "2.3e-3", "--gamma", "0.99", "--n-steps", "1", "--no-double", "--no-prioritized",
             "--buffer-size", "100000", "--learning-starts", "1000", "--frames-per-batch", "256",
             "--updates-per-step", "0.5", "--epsilon-end", "0.04", "--epsilon-decay-steps", str(int(0.16 * FRAMES)),
             "--max-grad-norm", "10", "--loss-function", "smooth_l1"]


DEVICE = "cpu"
"""--device: where both learners learn (SB3's ``device=``, the kit's ``--device``); set by :func:`main`."""


def sb3_model(seed: int = 0, **overrides):
    """SB3's DQN on CartPole-v1 with the zoo's settings (``overrides`` replace some), one torch thread, on DEVICE."""
    import torch
    from stable_baselines3 import DQN

    torch.set_num_threads(1)
    return DQN("MlpPolicy", "CartPole-v1", seed=seed, device=DEVICE, **{**SB3_EQUAL, **overrides})


def kit_flags(settings: str, task: str) -> list[str]:
    """The kit's recipe flags of ``settings``; ``--device`` only off the CPU (an older checkout has no such flag)."""
    flags = list(KIT_EQUAL) if settings == "equal" else ["--task", task]
    return flags + (["--device", DEVICE] if DEVICE != "cpu" else [])


# ----------------------------------------------------------------------------------------------- workers
def filled_kit_agent(settings: str, task: str, fill: int):
    """The recipe's agent with ``fill`` steps of its untrained policy in its replay memory:
    ``(dqn module, config, loss, optimizer, target updater, buffer)``."""
    import torch

    from components.loops.collection import flat_batch, make_collector
    from recipes import dqn

    torch.set_num_threads(1)  # the recipe's --threads default
    config = dqn.parse_config(dqn.Config, kit_flags(settings, task) + ["--no-progress"])
    make_agent_env, _, _, policy, loss = dqn.build_agent(config, config.seed)
    buffer = dqn.build_replay(config)
    collector = make_collector("single", make_agent_env, policy, frames_per_batch=min(fill, 5000), seed=0)
    keys = dqn.replay_keys(config, loss) if hasattr(dqn, "replay_keys") else None  # (older checkouts store all)
    for batch in collector:
        batch = flat_batch(batch)
        buffer.extend(batch.select(*keys) if keys else batch)
        if len(buffer) >= fill:
            break
    collector.shutdown()
    make_optimizer = getattr(dqn, "make_optimizer", lambda loss, lr: torch.optim.Adam(loss.parameters(), lr=lr))
    updater_class = getattr(dqn, "FusedSoftUpdate", None) or getattr(dqn, "SoftUpdate")
    return dqn, config, loss, make_optimizer(loss, config.lr), updater_class(loss, tau=config.tau), buffer


def kit_update_worker(settings: str, task: str, fill: int) -> None:
    """Fill the recipe's replay memory, then time ``update`` blocks on the driver's word (stdin: a count)."""
    agent = filled_kit_agent(settings, task, fill)
    _serve(lambda n: _time_kit_updates(*agent, n, 0))


def profile_kit(args) -> None:
    """Where a gradient step of this checkout goes: the profiler labels of ``dqn.update``'s phases, summed."""
    from torch.profiler import ProfilerActivity, profile

    dqn, config, loss, optimizer, target_updater, buffer = agent = filled_kit_agent(args.settings, args.task, args.fill)
    _time_kit_updates(*agent, 20, 0)  # warm-up
    plain = statistics.median(_time_kit_updates(*agent, args.updates, 0) for _ in range(3))
    with profile(activities=[ProfilerActivity.CPU]) as profiler:
        profiled = _time_kit_updates(*agent, args.updates, 0)
    totals = {event.key: event.cpu_time_total / 1000 / args.updates for event in profiler.key_averages()
              if event.key in dqn.UPDATE_PHASES}
    print(f"\n{args.settings} settings ({'CartPole-v1' if args.settings == 'equal' else args.task}), "
          f"{args.fill} stored steps: {plain:.2f} ms per gradient step ({profiled:.2f} under the profiler)\n")
    print("| phase | ms per gradient step (profiled) | share |")
    print("| --- | ---: | ---: |")
    for phase in dqn.UPDATE_PHASES:
        if phase in totals:
            print(f"| {phase} | {totals[phase]:.2f} | {totals[phase] / profiled:.0%} |")
    rest = profiled - sum(totals.values())
    print(f"| the rest (Python between the phases, .item()) | {rest:.2f} | {rest / profiled:.0%} |")


def _time_kit_updates(dqn, config, loss, optimizer, target_updater, buffer, n, step) -> float:
    # the learner's device (a checkout from before --device has neither the flag nor the argument)
    device = (config.torch_device(),) if hasattr(config, "torch_device") else ()
    start = time.perf_counter()
    for i in range(n):
        dqn.update(config, loss, optimizer, target_updater, buffer, step + i, *device)
    return (time.perf_counter() - start) * 1000 / n


def sb3_update_worker(fill: int) -> None:
    """SB3's DQN with the zoo's settings, its buffer filled by ``fill`` env steps of its untrained policy."""
    model = sb3_model(learning_starts=0, gradient_steps=0)
    model.learn(fill)

    def block(n: int) -> float:
        start = time.perf_counter()
        model.train(gradient_steps=n, batch_size=SB3_EQUAL["batch_size"])
        return (time.perf_counter() - start) * 1000 / n

    _serve(block)


def _serve(block) -> None:
    """Answer the driver: one line in (a number of gradient steps), one line out (ms per step); EOF ends."""
    print("ready", flush=True)
    for line in sys.stdin:
        print(f"{block(int(line)):.6f}", flush=True)


def sb3_run(seed: int, frames: int) -> dict:
    """One SB3 training run; the time inside ``train`` (the gradient steps) is measured apart."""
    from stable_baselines3.common.evaluation import evaluate_policy

    model = sb3_model(seed)
    inside = {"s": 0.0, "steps": 0}
    train = model.train

    def timed_train(gradient_steps: int, batch_size: int = 64) -> None:
        start = time.perf_counter()
        train(gradient_steps=gradient_steps, batch_size=batch_size)
        inside["s"] += time.perf_counter() - start
        inside["steps"] += gradient_steps

    model.train = timed_train
    start = time.perf_counter()
    model.learn(frames)
    wall = time.perf_counter() - start
    returns, _ = evaluate_policy(model, model.get_env(), n_eval_episodes=10, deterministic=True,
                                 return_episode_rewards=True)
    return dict(env_steps=frames, train_s=wall, update_s=inside["s"], updates=inside["steps"],
                greedy_return=statistics.mean(returns))


def kit_run(tree: pathlib.Path, seed: int, frames: int, settings: str, task: str) -> dict:
    """One ``python -m recipes dqn`` run of the checkout ``tree``; its summary's timings."""
    with tempfile.TemporaryDirectory() as out:
        flags = kit_flags(settings, task) + ["--frames", str(frames), "--eval-every", str(frames), "--eval-episodes",
                                             "10", "--seed", str(seed), "--out", out, "--no-progress"]
        subprocess.run([sys.executable, "-m", "recipes", "dqn", *flags], check=True, env=_env(tree),
                       stdout=subprocess.DEVNULL)
        summary = json.loads(next(pathlib.Path(out).rglob("summary.json")).read_text())
    return dict(env_steps=summary["env_steps"], train_s=summary["collect_s"] + summary["update_s"],
                update_s=summary["update_s"], updates=summary["updates"], greedy_return=summary["greedy_return"])


# ----------------------------------------------------------------------------------------------- driver
def _env(tree: pathlib.Path) -> dict:
    env = dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"), OMP_NUM_THREADS="1")
    env["PYTHONPATH"] = os.pathsep.join([str(tree), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    return env


def parse_variant(name: str) -> tuple[str, pathlib.Path | None]:
    if name == "sb3":
        return "sb3", None
    if name == "kit":
        return "kit", ROOT
    if name.startswith("kit@"):
        tree = pathlib.Path(name[4:]).resolve()
        if not (tree / "recipes" / "dqn.py").is_file():
            raise SystemExit(f"--variants {name}: {tree} is not a checkout of the kit (no recipes/dqn.py)")
        return "kit", tree
    raise SystemExit(f"--variants: each is sb3, kit or kit@<folder of a checkout>, got {name!r}")


def measure_blocks(args) -> None:
    """``--what update`` or ``collect``: blocks timed in the variants' worker processes, in turn."""
    collect = args.what == "collect"
    unit = "env step" if collect else "gradient step"
    block = args.updates if not collect else 256
    workers = {}
    for name in args.variants:
        kind, tree = parse_variant(name)
        command = [sys.executable, __file__, "--worker", f"{kind}-collect" if collect else kind, "--settings",
                   args.settings, "--task", args.task, "--fill", str(args.fill), "--device", args.device]
        workers[name] = subprocess.Popen(command, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
                                         env=_env(tree or ROOT), cwd=str(tree or ROOT))
    times = {name: [] for name in workers}
    try:
        for name, worker in workers.items():  # every fill finished before the first timed block
            if worker.stdout.readline().strip() != "ready":
                raise SystemExit(f"the worker of {name} failed before it was ready")
            _ask(worker, block if collect else 20)  # warm-up: allocator, first priorities, the collector built
        for repeat in range(args.repeats):
            order = list(workers) if repeat % 2 == 0 else list(workers)[::-1]
            for name in order:
                times[name].append(_ask(workers[name], block))
    finally:
        for worker in workers.values():
            worker.stdin.close()
            worker.wait()
    first = args.variants[0]
    what = f"{args.fill} stored steps, " if not collect else "acting and stepping only (ε = 0.04), "
    print(f"\n{args.settings} settings ({'CartPole-v1' if args.settings == 'equal' else args.task}), "
          f"{what}{args.repeats} rounds of {block} {unit}s\n")
    print(f"| variant | ms per {unit} (median) | time / {first}'s (median of rounds) | {unit}s/s |")
    print("| --- | ---: | ---: | ---: |")
    for name, values in times.items():
        ratio = statistics.median(a / b for a, b in zip(values, times[first]))
        median = statistics.median(values)
        print(f"| {name} | {median:.3f} | {ratio:.2f}x | {1000 / median:.0f} |")


def kit_collect_worker(settings: str, task: str) -> None:
    """The recipe's collector with its policy at a constant ε = 0.04: blocks of env steps on the driver's word."""
    import torch

    from components.loops.collection import make_collector
    from recipes import dqn

    torch.set_num_threads(1)
    config = dqn.parse_config(dqn.Config, kit_flags(settings, task) + ["--no-progress", "--epsilon-start", "0.04"])
    make_agent_env, _, _, policy, _ = dqn.build_agent(config, config.seed)
    collectors = {}

    def block(n: int) -> float:
        if n not in collectors:  # one collector per block size (the warm-up's and the timed blocks')
            collectors[n] = iter(make_collector("single", make_agent_env, policy, frames_per_batch=n, seed=0))
        start = time.perf_counter()
        next(collectors[n])
        return (time.perf_counter() - start) * 1000 / n

    _serve(block)


def sb3_collect_worker() -> None:
    """SB3's DQN collecting without gradient steps, ε = 0.04 from the start (its network picks the actions)."""
    model = sb3_model(learning_starts=0, gradient_steps=0, exploration_initial_eps=0.04)
    model.learn(100)

    def block(n: int) -> float:
        start = time.perf_counter()
        model.learn(n, reset_num_timesteps=False)
        return (time.perf_counter() - start) * 1000 / n

    _serve(block)


def _ask(worker, n: int) -> float:
    worker.stdin.write(f"{n}\n")
    worker.stdin.flush()
    return float(worker.stdout.readline())


def measure_runs(args) -> None:
    results = {name: [] for name in args.variants}
    for seed in args.seeds:
        order = args.variants if seed % 2 == 0 else args.variants[::-1]
        for name in order:
            kind, tree = parse_variant(name)
            if kind == "sb3":
                command = [sys.executable, __file__, "--worker", "sb3-run", "--seed", str(seed), "--frames",
                           str(args.frames), "--device", args.device]
                out = subprocess.run(command, check=True, capture_output=True, text=True, env=_env(ROOT))
                result = json.loads(out.stdout.strip().splitlines()[-1])
            else:
                result = kit_run(tree, seed, args.frames, args.settings, args.task)
            results[name].append(result)
            print(f"# {name} seed {seed}: {json.dumps(result)}", flush=True)
    first = args.variants[0]
    print(f"\n{args.frames} env steps, seeds {', '.join(map(str, args.seeds))}\n")
    print(f"| variant | greedy return (per seed) | env steps/s | / {first}'s | gradient steps/s | / {first}'s |")
    print("| --- | --- | ---: | ---: | ---: | ---: |")

    def rates(name):
        return ([r["env_steps"] / r["train_s"] for r in results[name]],
                [r["updates"] / r["update_s"] for r in results[name]])

    base_env, base_grad = rates(first)
    for name in args.variants:
        env_rate, grad_rate = rates(name)
        returns = ", ".join(f"{r['greedy_return']:.0f}" for r in results[name])
        print(f"| {name} | {returns} | {statistics.median(env_rate):.0f} | "
              f"{statistics.median(a / b for a, b in zip(env_rate, base_env)):.2f}x | "
              f"{statistics.median(grad_rate):.0f} | {statistics.median(a / b for a, b in zip(grad_rate, base_grad)):.2f}x |")


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--what", choices=("update", "collect", "run", "profile"), default="update")
    parser.add_argument("--variants", nargs="+", default=["kit", "sb3"],
                        help="sb3, kit, or kit@<folder of another checkout>; ratios are against the first")
    parser.add_argument("--settings", choices=("equal", "defaults"), default="equal")
    parser.add_argument("--task", default="cartpole-swingup", help="--settings defaults: the task")
    parser.add_argument("--fill", type=int, default=20_000, help="--what update: steps stored before timing")
    parser.add_argument("--updates", type=int, default=256, help="--what update: gradient steps per timed block")
    parser.add_argument("--repeats", type=int, default=9, help="--what update: rounds")
    parser.add_argument("--frames", type=int, default=FRAMES, help="--what run: env steps per run")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2], help="--what run: seeds")
    parser.add_argument("--device", default="cpu", help="where both learners learn: cpu, cuda, cuda:N (the docs' "
                        "numbers: cpu)")
    parser.add_argument("--worker", help=argparse.SUPPRESS)
    parser.add_argument("--seed", type=int, default=0, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    global DEVICE
    DEVICE = args.device
    if args.worker == "kit":
        return kit_update_worker(args.settings, args.task, args.fill)
    if args.worker == "sb3":
        return sb3_update_worker(args.fill)
    if args.worker == "kit-collect":
        return kit_collect_worker(args.settings, args.task)
    if args.worker == "sb3-collect":
        return sb3_collect_worker()
    if args.worker == "sb3-run":
        return print(json.dumps(sb3_run(args.seed, args.frames)))
    for name in ("fill", "updates", "repeats", "frames"):
        if getattr(args, name) < 1:
            parser.error(f"--{name} must be a positive integer, got {getattr(args, name)}")
    if args.what == "profile":
        return profile_kit(args)  # (this checkout only)
    if args.settings == "defaults" and any(parse_variant(v)[0] == "sb3" for v in args.variants):
        parser.error("--settings defaults is the kit's own configuration: compare kit variants only")
    for name in args.variants:
        parse_variant(name)
    measure_runs(args) if args.what == "run" else measure_blocks(args)


if __name__ == "__main__":
    main()
