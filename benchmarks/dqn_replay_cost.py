"""What prioritized replay costs the dqn recipe: time per gradient step, prioritized against uniform.

Run: ``MUJOCO_GL=egl python benchmarks/dqn_replay_cost.py --tasks cartpole-swingup walker-walk --fill 250000``
(``--updates``: gradient steps per timed block; ``--repeats``: blocks per replay kind). Prints a Markdown table.

For each task it builds the recipe's agent twice (``dqn.build``, ``dqn.build_replay``, the recipe's
defaults), once with ``--no-prioritized`` and once with prioritized replay, and fills both memories
with the same ``--fill`` agent steps: one batch of real steps (random actions, the collector's
trajectory ids) copied over and over under new trajectory ids. Then it times the recipe's own
``dqn.update`` (sample, loss, backward, Adam, target update and, for prioritized replay, the priority
update) in blocks of ``--updates`` steps, alternating the two kinds so that both see the same load on
this shared machine. The table gives each kind's median milliseconds per gradient step and the median
over repeats of the ratio prioritized / uniform. Timings are for comparison within one run only.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import torch  # noqa: E402  (torch before dm_control: see components/envs/dm_control.py)
from torchrl.objectives import SoftUpdate  # noqa: E402

from components.data.replay import TRAJECTORY_KEY  # noqa: E402
from components.runtime.collection import flat_batch, make_collector  # noqa: E402
from recipes import dqn  # noqa: E402


def one_batch_of_steps(config: dqn.Config, steps: int):
    """``steps`` agent steps of the untrained agent (ε = 1 at the start: random actions) on ``config.task``."""
    make_agent_env, _, _, policy, _ = dqn.build(config, config.seed)
    collector = make_collector("single", make_agent_env, policy, frames_per_batch=steps, seed=config.seed)
    try:
        return flat_batch(next(iter(collector)))
    finally:
        collector.shutdown()


def filled_agent(config: dqn.Config, batch, fill: int):
    """The recipe's loss, optimizer, target updater and replay, the replay holding ``fill`` agent steps."""
    _, _, _, _, loss = dqn.build(config, config.seed)
    buffer = dqn.build_replay(config)
    trajectories = batch[TRAJECTORY_KEY]
    offset = int(trajectories.max()) + 1
    for copy in range(max(1, fill // batch.numel())):
        shifted = batch.clone()
        shifted[TRAJECTORY_KEY] = trajectories + copy * offset  # every copy its own episodes
        buffer.extend(shifted)
    return loss, torch.optim.Adam(loss.parameters(), lr=config.lr), SoftUpdate(loss, tau=config.tau), buffer


def time_updates(config: dqn.Config, agent, updates: int) -> float:
    """Milliseconds per ``dqn.update`` over ``updates`` gradient steps."""
    loss, optimizer, target_updater, buffer = agent
    start = time.perf_counter()
    for step in range(updates):
        dqn.update(config, loss, optimizer, target_updater, buffer, step)
    return (time.perf_counter() - start) * 1000 / updates


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--tasks", nargs="+", default=["cartpole-swingup", "walker-walk"])
    parser.add_argument("--fill", type=int, default=250_000, help="agent steps in each replay memory")
    parser.add_argument("--updates", type=int, default=200, help="gradient steps per timed block")
    parser.add_argument("--repeats", type=int, default=5, help="timed blocks per replay kind")
    args = parser.parse_args(argv)
    for name in ("fill", "updates", "repeats"):
        if getattr(args, name) < 1:
            parser.error(f"--{name} must be a positive integer, got {getattr(args, name)}")
    torch.set_num_threads(1)  # the recipe's default --threads
    print("| task | replay steps | uniform (ms / update) | prioritized (ms / update) | prioritized / uniform |")
    print("| --- | ---: | ---: | ---: | ---: |")
    for task in args.tasks:
        configs = {kind: dqn.parse_config(dqn.Config, ["--task", task, "--no-progress",
                                                       "--prioritized" if kind == "prioritized" else "--no-prioritized"])
                   for kind in ("uniform", "prioritized")}
        batch = one_batch_of_steps(configs["uniform"], 2000)
        agents = {kind: filled_agent(config, batch, args.fill) for kind, config in configs.items()}
        for kind in agents:  # warm-up: allocator, first priorities written
            time_updates(configs[kind], agents[kind], 20)
        times = {kind: [] for kind in agents}
        for repeat in range(args.repeats):
            order = ("uniform", "prioritized") if repeat % 2 == 0 else ("prioritized", "uniform")
            for kind in order:
                times[kind].append(time_updates(configs[kind], agents[kind], args.updates))
        ratio = statistics.median(p / u for p, u in zip(times["prioritized"], times["uniform"]))
        print(f"| {task} | {len(agents['uniform'][3]):,} | {statistics.median(times['uniform']):.1f} | "
              f"{statistics.median(times['prioritized']):.1f} | {ratio:.2f}x |", flush=True)


if __name__ == "__main__":
    main()
