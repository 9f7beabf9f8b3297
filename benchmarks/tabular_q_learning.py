"""Agent-steps per second of batched tabular Q-learning vs a tight plain-Python loop, same process.

The kit runs every independent run as one batch (``make_env(task, batch_size=[runs])``, a
``QTable`` with ``batch_shape=[runs]`` and ``sparse_grad=True``, ``ActionValueLoss`` and
``run_online_control``). The baseline is
the lecture's Q-learning box written as plainly and tightly as Python allows: lists for Q, the
model's deterministic next-state table, ``random.random()``; it runs the same number of runs one after
the other. Both do the same work: every run learns until it has finished ``--episodes`` episodes.
The result is a ratio measured in one process run, so machine load affects both sides alike.

    python benchmarks/tabular_q_learning.py --runs 1000 10000 --episodes 500 --repeats 3   # the docs' table
    python benchmarks/tabular_q_learning.py --runs 200 --episodes 100          # quick

``--runs`` takes several batch sizes, one table row each: per-step overhead dominates small batches,
memory traffic large ones.

Two more columns time the kit's fused engine, ``FusedTabularControl`` (the whole step on bare tensors, a
flat table, looked-up transitions), eagerly and through ``torch.compile``. Prints a Markdown table row
each; the docs quote them.
"""

from __future__ import annotations

import argparse
import random
import statistics
import time

import torch

from components.envs import make_env
from components.modules import EpsilonGreedyActor, QTable
from components.objectives import ActionValueLoss
from components.loops.online import run_online_control
from components.loops.fused_control import FusedTabularControl


def deterministic_outcomes(env):
    """The env's ``(next_state, reward)`` tables ``[S, A]``; the plain loop needs a deterministic task."""
    outcomes = env.deterministic_outcomes
    if outcomes is None:
        raise ValueError(f"the plain loop needs a deterministic task, {env.name!r} is stochastic")
    return outcomes


def kit_q_learning(task: str, runs: int, episodes: int, alpha: float, epsilon: float, seed: int):
    torch.manual_seed(seed)
    env = make_env(task, batch_size=[runs], seed=seed)
    q_table = QTable(env.n_states, env.n_actions, batch_shape=[runs], sparse_grad=True)
    actor = EpsilonGreedyActor(env.n_actions, epsilon, batch_shape=[runs], generator=torch.Generator().manual_seed(seed))
    loss = ActionValueLoss(q_table, bootstrap="q_learning", gamma=env.gamma)
    optimizer = torch.optim.SGD(q_table.parameters(), lr=alpha)
    start = time.perf_counter()
    stats = run_online_control(env, q_table, actor, loss, optimizer, episodes=episodes)
    seconds = time.perf_counter() - start
    agent_steps = int(stats.lengths.sum())  # steps of the budgeted episodes, as the baseline counts them
    return agent_steps, seconds, stats.returns[:, -min(100, episodes):].mean().item()


def engine_q_learning(task: str, runs: int, episodes: int, alpha: float, epsilon: float, seed: int,
                      compiled: bool):
    """The kit's fused engine (:class:`~components.loops.fused_control.FusedTabularControl`): the same
    Q-learning on a flat table, ``steps_per_call`` steps per call, eagerly or through ``torch.compile``.
    Compiled, a first run of the same size compiles the step (about a minute, not counted); the timed run
    starts again from the initial tables and the seed's first uniform."""
    engine = FusedTabularControl(make_env(task), runs=runs, bootstrap="q_learning", alpha=alpha, epsilon=epsilon,
                                 seed=seed, compile=compiled)
    if compiled:
        engine.run(episodes)
        engine.reset()
    start = time.perf_counter()
    stats = engine.run(episodes)
    seconds = time.perf_counter() - start
    return int(stats.lengths.sum()), seconds, stats.returns[:, -min(100, episodes):].mean().item()


def plain_q_learning(task: str, runs: int, episodes: int, alpha: float, epsilon: float, seed: int):
    """The lecture's Q-learning box in plain Python, one run after another (deterministic tasks only)."""
    env = make_env(task)
    n_states, n_actions = env.n_states, env.n_actions
    next_state, reward = (table.tolist() for table in deterministic_outcomes(env))  # [S][A] each
    terminal = env.terminal.tolist()
    start_state = int(env.initial.argmax())
    gamma = env.gamma
    rng = random.Random(seed)
    actions = range(n_actions)
    total_steps, last_returns = 0, []
    start = time.perf_counter()
    for _ in range(runs):
        q = [[0.0] * n_actions for _ in range(n_states)]
        for episode in range(episodes):
            s, episode_return = start_state, 0.0
            while not terminal[s]:
                row = q[s]
                if rng.random() < epsilon:
                    a = rng.randrange(n_actions)
                else:
                    best = max(row)
                    a = rng.choice([b for b in actions if row[b] == best])
                s2, r = next_state[s][a], reward[s][a]
                target = r if terminal[s2] else r + gamma * max(q[s2])
                row[a] += alpha * (target - row[a])
                s = s2
                episode_return += r
                total_steps += 1
            if episode >= episodes - 100:
                last_returns.append(episode_return)
    seconds = time.perf_counter() - start
    return total_steps, seconds, sum(last_returns) / len(last_returns)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="cliff-walking")
    parser.add_argument("--runs", type=int, nargs="+", default=[1000, 10000],
                        help="numbers of independent runs (one batch each, one table row each)")
    parser.add_argument("--episodes", type=int, default=500)
    parser.add_argument("--alpha", type=float, default=0.5)
    parser.add_argument("--epsilon", type=float, default=0.1)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--repeats", type=int, default=1,
                        help="measure everything this many times; the table shows each ratio's median repeat")
    args = parser.parse_args()
    if min(args.runs) < 1 or args.episodes < 1 or args.repeats < 1:
        parser.error(f"--runs, --episodes and --repeats must be positive integers, got {args.runs}, "
                     f"{args.episodes} and {args.repeats}")

    print("| task | runs x episodes | plain-Python agent-steps/s | composed kit / plain | fused engine, eager / plain | "
          "fused engine, compiled / plain | final return plain / composed / eager / compiled |")
    print("|---|---|---|---|---|---|---|", flush=True)
    for runs in args.runs:
        common = (args.task, runs, args.episodes, args.alpha, args.epsilon, args.seed)
        ratios, finals, plain_rates = [], None, []
        for _ in range(args.repeats):  # each repeat measures all four back to back: its ratios share its load
            measured = {"plain": plain_q_learning(*common), "kit": kit_q_learning(*common),
                        "eager": engine_q_learning(*common, compiled=False),
                        "compiled": engine_q_learning(*common, compiled=True)}
            rate = {name: steps / seconds for name, (steps, seconds, _) in measured.items()}
            ratios.append([rate[name] / rate["plain"] for name in ("kit", "eager", "compiled")])
            plain_rates.append(rate["plain"])
            finals = " / ".join(f"{measured[name][2]:.1f}" for name in ("plain", "kit", "eager", "compiled"))
        median = torch.tensor(ratios).median(0).values.tolist()  # the median repeat of each column
        shown = " | ".join(f"{ratio:.1f}x" for ratio in median)
        print(f"| {args.task} | {runs} x {args.episodes} | {statistics.median(plain_rates):,.0f} | {shown} | {finals} |",
              flush=True)

if __name__ == "__main__":
    main()
