"""Agent-steps per second of batched tabular Q-learning vs a tight plain-Python loop, same process.

The kit runs every independent run as one batch (``make_env(task, batch_size=[runs])``, a
``QTable`` with ``batch_shape=[runs]``, ``TDControlLoss`` and ``run_online_control``). The baseline is
the lecture's Q-learning box written as plainly and tightly as Python allows: lists for Q, the
model's deterministic next-state table, ``random.random()``; it runs the same number of runs one after
the other. Both do the same work: every run learns until it has finished ``--episodes`` episodes.
The result is a ratio measured in one process run, so machine load affects both sides alike.

    python benchmarks/tabular_q_learning.py --runs 1000 --episodes 500     # the issue's setting
    python benchmarks/tabular_q_learning.py --runs 200 --episodes 100      # quick

A third column measures the ceiling: the same Q-learning step fused into ~15 bare tensor operations.
Prints a Markdown table row; the docs quote it.
"""

from __future__ import annotations

import argparse
import random
import time

import torch

from components.envs import make_env
from components.modules import EpsilonGreedyActor, QTable
from components.objectives import TDControlLoss
from components.runtime.online import run_online_control
from components.runtime.threads import single_thread


def kit_q_learning(task: str, runs: int, episodes: int, alpha: float, epsilon: float, seed: int):
    torch.manual_seed(seed)
    env = make_env(task, batch_size=[runs], seed=seed)
    q_table = QTable(env.n_states, env.n_actions, batch_shape=[runs])
    actor = EpsilonGreedyActor(env.n_actions, epsilon, batch_shape=[runs], generator=torch.Generator().manual_seed(seed))
    loss = TDControlLoss(q_table, target="q_learning", gamma=env.gamma)
    optimizer = torch.optim.SGD(q_table.parameters(), lr=alpha)
    start = time.perf_counter()
    stats = run_online_control(env, q_table, actor, loss, optimizer, episodes=episodes)
    seconds = time.perf_counter() - start
    agent_steps = int(stats.lengths.sum())  # steps of the budgeted episodes, as the baseline counts them
    return agent_steps, seconds, stats.returns[:, -min(100, episodes):].mean().item()


def fused_tensor_q_learning(task: str, runs: int, episodes: int, alpha: float, epsilon: float, seed: int):
    """The ceiling for any batched implementation on this CPU: the whole Q-learning step as ~15 bare
    tensor operations (no TensorDict, no modules, no bookkeeping beyond episode counts).

    Not a component: it exists to measure how far a fused tabular path could go.
    """
    env = make_env(task)
    cdf = env.P.cumsum(-1)
    cdf[..., -1] = 1.0
    R, terminal, start = env.R, env.terminal, int(env.initial.argmax())
    n_actions = env.n_actions
    g = torch.Generator().manual_seed(seed)
    q = torch.zeros(runs, env.n_states, n_actions)
    rows = torch.arange(runs)
    state = torch.full((runs,), start)
    finished = torch.zeros(runs, dtype=torch.long)
    agent_steps = 0
    begin = time.perf_counter()
    with single_thread():
        while bool((finished < episodes).any()):
            values = q[rows, state]
            greedy = values == values.amax(-1, keepdim=True)
            greedy_action = torch.where(greedy, torch.rand(runs, n_actions, generator=g), -1.0).argmax(-1)
            explore = torch.rand(runs, generator=g) < epsilon
            action = torch.where(explore, torch.randint(n_actions, (runs,), generator=g), greedy_action)
            next_state = torch.searchsorted(cdf[state, action], torch.rand(runs, 1, generator=g)).squeeze(-1)
            done = terminal[next_state]
            target = R[state, action, next_state] + torch.where(done, 0.0, env.gamma * q[rows, next_state].amax(-1))
            learning = finished < episodes
            q[rows, state, action] += torch.where(learning, alpha * (target - q[rows, state, action]), 0.0)
            agent_steps += int(learning.sum())
            finished += done.long()
            state = torch.where(done, start, next_state)
    return agent_steps, time.perf_counter() - begin


def plain_q_learning(task: str, runs: int, episodes: int, alpha: float, epsilon: float, seed: int):
    """The lecture's Q-learning box in plain Python, one run after another (deterministic tasks only)."""
    env = make_env(task)
    P, R = env.P, env.R
    if not torch.all((P == 0) | (P == 1)):
        raise ValueError(f"the plain baseline needs a deterministic task, {task!r} is stochastic")
    n_states, n_actions = env.n_states, env.n_actions
    next_state = P.argmax(-1).tolist()                                   # [S][A]
    reward = R.gather(-1, P.argmax(-1, keepdim=True)).squeeze(-1).tolist()  # [S][A]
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
    parser.add_argument("--runs", type=int, default=1000)
    parser.add_argument("--episodes", type=int, default=500)
    parser.add_argument("--alpha", type=float, default=0.5)
    parser.add_argument("--epsilon", type=float, default=0.1)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    kit_steps, kit_seconds, kit_return = kit_q_learning(args.task, args.runs, args.episodes, args.alpha,
                                                        args.epsilon, args.seed)
    plain_steps, plain_seconds, plain_return = plain_q_learning(args.task, args.runs, args.episodes, args.alpha,
                                                                args.epsilon, args.seed)
    fused_steps, fused_seconds = fused_tensor_q_learning(args.task, args.runs, args.episodes, args.alpha,
                                                         args.epsilon, args.seed)
    kit_rate, plain_rate = kit_steps / kit_seconds, plain_steps / plain_seconds
    fused_rate = fused_steps / fused_seconds
    print("| task | runs x episodes | kit agent-steps/s | plain-Python agent-steps/s | kit / plain | "
          "fused-tensor ceiling / plain | final return kit / plain |")
    print("|---|---|---|---|---|---|---|")
    print(f"| {args.task} | {args.runs} x {args.episodes} | {kit_rate:,.0f} | {plain_rate:,.0f} | "
          f"{kit_rate / plain_rate:.1f}x | {fused_rate / plain_rate:.1f}x | {kit_return:.1f} / {plain_return:.1f} |")


if __name__ == "__main__":
    main()
