"""What prioritized replay costs the dqn recipe: time per gradient step, prioritized against uniform.

Run: ``MUJOCO_GL=egl python benchmarks/dqn_replay_cost.py --tasks cartpole-swingup walker-walk --fill 250000``
(``--updates``: gradient steps per timed block; ``--repeats``: blocks per variant). Prints a Markdown table.

For each task it builds the recipe's agent (``dqn.build_agent``, ``dqn.build_replay``, the recipe's defaults)
four times: uniform or prioritized replay, with the episode-boundary cache of
:func:`~components.data.make_replay_buffer` on (the recipe) or off (TorchRL's default). All four
memories are filled with the same ``--fill`` agent steps: one batch of real steps (random actions, the
collector's trajectory ids) copied over and over under new trajectory ids. Then it times the recipe's
own ``dqn.update`` (sample, loss, backward, Adam, target update and, for prioritized replay, the
priority update) in blocks of ``--updates`` steps, writing ``--frames-per-batch`` new steps before
every ``--frames-per-batch`` updates, as the recipe does (a write clears the cache). The variants take
turns block by block, so that they see the same load on this shared machine. The table gives each
variant's median milliseconds per gradient step and medians over repeats of the ratios of blocks timed
side by side. Timings are for comparison within one run only.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import torch  # noqa: E402  (torch before dm_control: see components/envs/dm_control.py)

from components.data.replay import TRAJECTORY_KEY  # noqa: E402
from components.loops.collection import flat_batch, make_collector  # noqa: E402
from recipes import dqn  # noqa: E402


def one_batch_of_steps(config: dqn.Config, steps: int):
    """``steps`` agent steps of the untrained agent (ε = 1 at the start: random actions) on ``config.task``."""
    make_agent_env, _, _, policy, _ = dqn.build_agent(config, config.seed)
    collector = make_collector("single", make_agent_env, policy, frames_per_batch=steps, seed=config.seed)
    try:
        return flat_batch(next(iter(collector)))
    finally:
        collector.shutdown()


def filled_agent(config: dqn.Config, batch, fill: int, cache_boundaries: bool):
    """The recipe's loss, optimizer, target updater and replay, the replay holding ``fill`` agent steps."""
    _, _, _, _, loss = dqn.build_agent(config, config.seed)
    buffer = dqn.build_replay(config, cache_boundaries=cache_boundaries)
    agent = dict(loss=loss, optimizer=dqn.make_optimizer(loss, config.lr),
                 target_updater=dqn.FusedSoftUpdate(loss, tau=config.tau), buffer=buffer,
                 batch=batch.select(*dqn.replay_keys(config, loss)), copies=0,
                 ids_per_copy=int(batch[TRAJECTORY_KEY].max()) + 1)
    for _ in range(max(1, fill // batch.numel())):
        write(agent, batch.numel())
    return agent


def write(agent: dict, steps: int) -> None:
    """Extend the agent's memory with the first ``steps`` steps of its batch, under new trajectory ids."""
    batch = agent["batch"][:steps].clone()
    batch[TRAJECTORY_KEY] += agent["copies"] * agent["ids_per_copy"]
    agent["copies"] += 1
    agent["buffer"].extend(batch)


def time_updates(config: dqn.Config, agent: dict, updates: int) -> float:
    """Milliseconds per ``dqn.update`` over ``updates`` gradient steps, with the recipe's writes in between."""
    per_write = max(1, round(config.frames_per_batch * config.updates_per_step))
    start = time.perf_counter()
    for step in range(updates):
        if step % per_write == 0:
            write(agent, config.frames_per_batch)
        dqn.update(config, agent["loss"], agent["optimizer"], agent["target_updater"], agent["buffer"], step,
                   config.torch_device())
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
    variants = [(kind, cache) for kind in ("uniform", "prioritized") for cache in (True, False)]
    print("| task | replay steps | uniform (ms / update) | prioritized (ms / update) | prioritized / uniform "
          "| prioritized, no cache (ms / update) | no cache / cache, prioritized | no cache / cache, uniform |")
    print("| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
    for task in args.tasks:
        configs = {kind: dqn.parse_config(dqn.Config, ["--task", task, "--no-progress", flag])
                   for kind, flag in (("uniform", "--no-prioritized"), ("prioritized", "--prioritized"))}
        batch = one_batch_of_steps(configs["uniform"], 2000)
        agents = {(kind, cache): filled_agent(configs[kind], batch, args.fill, cache) for kind, cache in variants}
        for (kind, cache), agent in agents.items():  # warm-up: allocator, first priorities written
            time_updates(configs[kind], agent, 20)
        times = {variant: [] for variant in variants}
        for repeat in range(args.repeats):
            for variant in (variants if repeat % 2 == 0 else variants[::-1]):
                times[variant].append(time_updates(configs[variant[0]], agents[variant], args.updates))

        def ms(variant):
            return statistics.median(times[variant])

        def ratio(numerator, denominator):
            return statistics.median(a / b for a, b in zip(times[numerator], times[denominator]))

        stored = len(agents[("uniform", True)]["buffer"])
        print(f"| {task} | {stored:,} | {ms(('uniform', True)):.1f} | {ms(('prioritized', True)):.1f} | "
              f"{ratio(('prioritized', True), ('uniform', True)):.2f}x | {ms(('prioritized', False)):.1f} | "
              f"{ratio(('prioritized', False), ('prioritized', True)):.2f}x | "
              f"{ratio(('uniform', False), ('uniform', True)):.2f}x |", flush=True)


if __name__ == "__main__":
    main()
