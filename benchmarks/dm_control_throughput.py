"""Env steps per second: the kit's dm-control / gymnasium envs vs raw loops vs TorchRL's wrappers.

Run: ``MUJOCO_GL=egl python benchmarks/dm_control_throughput.py`` (``--steps``, ``--repeats``,
``--tasks``, ``--gym-tasks``; ``--quick`` for a short smoke run). Prints a Markdown table.

Every method runs in the same process, interleaved: each repeat runs every method once on every
task, and the table reports the best repeat of each (the least disturbed by other processes) with
its ratio to the raw loop of the same task. Methods, all with uniformly random actions and one
environment (``batch_size=()``) unless said otherwise:

* ``raw dm_control``: ``timestep = env.step(action)`` with numpy actions drawn beforehand, ``env.reset()``
  at the last step -- the floor, nothing stored;
* ``kit rollout``: ``DMControl(task).rollout(steps, break_when_any_done=False)`` (the fast path:
  actions drawn in one call, outputs written into preallocated arrays, auto-reset at the time limit);
* ``kit step loop``: ``env.fast_rand_action(td); td, td_ = env.step_and_maybe_reset(td)`` per step -- the
  per-step API that TorchRL's generic rollout (with a policy) and collectors use; ``batch of 8``: the
  same with ``batch_size=[8]`` (one call steps 8 copies; steps/s counts env steps);
* ``kit step loop, action repeat 4``: the same with ``DMControl(task, action_repeat=4)``, the setting of
  the linear agents' preset: one call runs 4 control steps with one action (4 env steps);
* ``kit Collector``: ``torchrl.collectors.Collector(env, None, frames_per_batch=steps)`` one batch
  (its ``RandomPolicy`` and per-step bookkeeping included);
* ``TorchRL DMControlEnv rollout``: ``torchrl.envs.DMControlEnv(domain, task).rollout(steps, break_when_any_done=False)``;
* gymnasium: ``raw gymnasium`` (``env.step(a)`` with actions drawn beforehand), ``kit rollout``,
  ``kit step loop``, ``TorchRL GymEnv rollout``.
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
import torch  # noqa: E402  (torch/tensordict before dm_control: see components/envs/dm_control.py)
from torchrl.collectors import Collector  # noqa: E402
from torchrl.envs import DMControlEnv, GymEnv  # noqa: E402

from components.envs.dm_control import DMControl  # noqa: E402
from components.envs.gym_classic import GymClassic  # noqa: E402


def raw_dm_control(task: str, steps: int, seed: int = 0):
    from dm_control import suite

    domain, name = task.split("-", 1)
    env = suite.load(domain, name, task_kwargs={"random": seed})
    spec = env.action_spec()
    actions = np.random.default_rng(seed).uniform(spec.minimum, spec.maximum, (steps, *spec.shape))

    def run():
        env.reset()
        for t in range(steps):
            timestep = env.step(actions[t])
            if timestep.last():
                env.reset()

    return run


def raw_gymnasium(task: str, steps: int, seed: int = 0):
    import gymnasium as gym

    env = gym.make(task)
    actions = np.random.default_rng(seed).integers(0, env.action_space.n, steps)

    def run():
        env.reset(seed=seed)
        for t in range(steps):
            _, _, terminated, truncated, _ = env.step(actions[t])
            if terminated or truncated:
                env.reset()

    return run


def kit_rollout(env, steps: int):
    def run():
        env.rollout(steps, break_when_any_done=False)

    return run


def kit_step_loop(env, steps: int):
    """``steps`` env steps of the per-step API (``steps / n`` calls for a batch of ``n`` copies, ``steps / k``
    with ``action_repeat=k``: each call then runs k control steps, which count as k env steps)."""
    calls = steps // (max(env.batch_size.numel(), 1) * getattr(env, "action_repeat", 1))

    def run():
        td = env.reset()
        for _ in range(calls):
            env.fast_rand_action(td)
            _, td = env.step_and_maybe_reset(td)

    return run


def collector(env, steps: int):
    coll = Collector(env, None, frames_per_batch=steps, total_frames=-1)
    iterator = iter(coll)
    next(iterator)  # warm-up batch (buffers are allocated here)

    def run():
        next(iterator)

    return run


def torchrl_rollout(env, steps: int):
    def run():
        env.rollout(steps, break_when_any_done=False)

    return run


def measure(methods: dict, steps: int, repeats: int) -> dict[str, float]:
    """Best steps/s of each method over ``repeats`` interleaved repeats."""
    for run in methods.values():  # warm-up
        run()
    best = {name: 0.0 for name in methods}
    for _ in range(repeats):
        for name, run in methods.items():
            start = time.perf_counter()
            run()
            best[name] = max(best[name], steps / (time.perf_counter() - start))
    return best


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=3000, help="env steps per measurement")
    parser.add_argument("--repeats", type=int, default=5, help="interleaved repeats (best one reported)")
    parser.add_argument("--tasks", nargs="*", default=["cartpole-swingup", "cheetah-run", "walker-walk"])
    parser.add_argument("--gym-tasks", nargs="*", default=["CartPole-v1", "MountainCar-v0", "Acrobot-v1"])
    parser.add_argument("--no-collector", action="store_true", help="skip the Collector rows")
    parser.add_argument("--quick", action="store_true", help="300 steps, 1 repeat (a smoke run)")
    args = parser.parse_args(argv)
    if args.quick:
        args.steps, args.repeats = 300, 1
    torch.set_num_threads(1)
    torch.manual_seed(0)
    steps = args.steps
    rows = []
    for task in args.tasks:
        domain, name = task.split("-", 1)
        methods = {
            "raw dm_control": raw_dm_control(task, steps),
            "kit rollout": kit_rollout(DMControl(task), steps),
            "kit step loop": kit_step_loop(DMControl(task), steps),
            "kit step loop, batch of 8": kit_step_loop(DMControl(task, [8]), steps),
            "kit step loop, action repeat 4": kit_step_loop(DMControl(task, action_repeat=4), steps),
        }
        if not args.no_collector:
            methods["kit Collector"] = collector(DMControl(task), steps)
        methods["TorchRL DMControlEnv rollout"] = torchrl_rollout(DMControlEnv(domain, name), steps)
        best = measure(methods, steps, args.repeats)
        rows += [(task, method, value, value / best["raw dm_control"]) for method, value in best.items()]
    for task in args.gym_tasks:
        methods = {
            "raw gymnasium": raw_gymnasium(task, steps),
            "kit rollout": kit_rollout(GymClassic(task), steps),
            "kit step loop": kit_step_loop(GymClassic(task), steps),
            "TorchRL GymEnv rollout": torchrl_rollout(GymEnv(task), steps),
        }
        best = measure(methods, steps, args.repeats)
        rows += [(task, method, value, value / best["raw gymnasium"]) for method, value in best.items()]
    print(f"{steps} random-action steps per measurement, best of {args.repeats} interleaved repeats, "
          f"torch threads 1\n")
    print("| task | method | steps/s | ratio to raw |")
    print("| --- | --- | ---: | ---: |")
    for task, method, value, ratio in rows:
        print(f"| {task} | {method} | {value:,.0f} | {ratio:.2f}x |")


if __name__ == "__main__":
    main()
