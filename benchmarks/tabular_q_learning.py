"""Agent-steps per second of batched tabular Q-learning vs a tight plain-Python loop, same process.

The kit runs every independent run as one batch (``make_env(task, batch_size=[runs])``, a
``QTable`` with ``batch_shape=[runs]`` and ``sparse_grad=True``, ``TDControlLoss`` and
``run_online_control``). The baseline is
the lecture's Q-learning box written as plainly and tightly as Python allows: lists for Q, the
model's deterministic next-state table, ``random.random()``; it runs the same number of runs one after
the other. Both do the same work: every run learns until it has finished ``--episodes`` episodes.
The result is a ratio measured in one process run, so machine load affects both sides alike.

    python benchmarks/tabular_q_learning.py --runs 1000 10000 --episodes 500   # the docs' table
    python benchmarks/tabular_q_learning.py --runs 200 --episodes 100          # quick

``--runs`` takes several batch sizes, one table row each: per-step overhead dominates small batches,
memory traffic large ones.

Two more columns measure the ceiling: the same Q-learning step fused into ~25 bare tensor operations,
eagerly and through ``torch.compile``.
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


def deterministic_outcomes(env):
    """The env's ``(next_state, reward)`` tables ``[S, A]``; the plain and fused loops need a deterministic task."""
    outcomes = env.deterministic_outcomes
    if outcomes is None:
        raise ValueError(f"the plain and fused loops need a deterministic task, {env.name!r} is stochastic")
    return outcomes


def kit_q_learning(task: str, runs: int, episodes: int, alpha: float, epsilon: float, seed: int):
    torch.manual_seed(seed)
    env = make_env(task, batch_size=[runs], seed=seed)
    q_table = QTable(env.n_states, env.n_actions, batch_shape=[runs], sparse_grad=True)
    actor = EpsilonGreedyActor(env.n_actions, epsilon, batch_shape=[runs], generator=torch.Generator().manual_seed(seed))
    loss = TDControlLoss(q_table, target="q_learning", gamma=env.gamma)
    optimizer = torch.optim.SGD(q_table.parameters(), lr=alpha)
    start = time.perf_counter()
    stats = run_online_control(env, q_table, actor, loss, optimizer, episodes=episodes)
    seconds = time.perf_counter() - start
    agent_steps = int(stats.lengths.sum())  # steps of the budgeted episodes, as the baseline counts them
    return agent_steps, seconds, stats.returns[:, -min(100, episodes):].mean().item()


def fused_tensor_q_learning(task: str, runs: int, episodes: int, alpha: float, epsilon: float, seed: int,
                            compiled: bool = False, steps_per_call: int = 8):
    """The ceiling for a batched implementation on this CPU: the whole Q-learning step as ~25 bare tensor
    operations on a flat ``[runs * S * A]`` table (no TensorDict, no modules, no bookkeeping beyond episode
    counts), ``steps_per_call`` steps per call. The next state and reward are looked up in the env's
    ``deterministic_outcomes`` (deterministic tasks only, like the plain baseline); one uniform per run
    decides exploration and, rescaled, the random action, and ``A`` more break ties. With
    ``compiled=True`` the calls go through ``torch.compile`` (inductor fuses them into C++ loops;
    compiling takes about a minute, not counted; its random numbers come from inductor's own generator,
    seeded by ``torch.manual_seed``). More than 8 steps per call made gcc 12 fail on the generated
    kernel here.

    Not a component: it exists to measure how far a fused tabular path could go.
    """
    env = make_env(task)
    n_states, n_actions = env.n_states, env.n_actions
    next_state_of, reward_of = (table.reshape(-1) for table in deterministic_outcomes(env))  # [S * A] each
    terminal, start, gamma = env.terminal, int(env.initial.argmax()), env.gamma
    row_start = torch.arange(runs) * n_states
    actions = torch.arange(n_actions)

    def q_learning_steps(q, state, finished):
        learned = torch.zeros((), dtype=torch.long)
        for _ in range(steps_per_call):
            values = q[((row_start + state) * n_actions).unsqueeze(-1) + actions]      # [runs, A]
            noise = torch.rand(runs, n_actions + 1)
            greedy = values == values.amax(-1, keepdim=True)
            greedy_action = torch.where(greedy, noise[:, :n_actions], -1.0).argmax(-1)
            explore = noise[:, n_actions] < epsilon
            random_action = (noise[:, n_actions] / epsilon * n_actions).long().clamp_max(n_actions - 1)
            action = torch.where(explore, random_action, greedy_action)
            pair = state * n_actions + action
            next_state, reward = next_state_of[pair], reward_of[pair]
            done = terminal[next_state]
            next_values = q[((row_start + next_state) * n_actions).unsqueeze(-1) + actions]
            target = reward + torch.where(done, 0.0, gamma * next_values.amax(-1))
            entry = (row_start + state) * n_actions + action
            old = q[entry]
            learning = finished < episodes
            q[entry] = torch.where(learning, old + alpha * (target - old), old)
            learned = learned + learning.sum()
            finished = finished + (done & learning).long()
            state = torch.where(done, start, next_state)
        return state, finished, learned

    step = torch.compile(q_learning_steps, dynamic=False) if compiled else q_learning_steps
    with single_thread():
        torch.manual_seed(seed)
        q = torch.zeros(runs * n_states * n_actions)
        state, finished = torch.full((runs,), start), torch.zeros(runs, dtype=torch.long)
        if compiled:
            step(q.clone(), state, finished)  # compile outside the timing
        agent_steps, begin = 0, time.perf_counter()
        while bool((finished < episodes).any()):
            state, finished, learned = step(q, state, finished)
            agent_steps += int(learned)
        seconds = time.perf_counter() - begin
    return agent_steps, seconds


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
    args = parser.parse_args()
    if min(args.runs) < 1 or args.episodes < 1:
        parser.error(f"--runs and --episodes must be positive integers, got {args.runs} and {args.episodes}")

    print("| task | runs x episodes | kit agent-steps/s | plain-Python agent-steps/s | kit / plain | "
          "fused-tensor ceiling / plain | compiled fused / plain | final return kit / plain |")
    print("|---|---|---|---|---|---|---|---|", flush=True)
    for runs in args.runs:
        common = (args.task, runs, args.episodes, args.alpha, args.epsilon, args.seed)
        kit_steps, kit_seconds, kit_return = kit_q_learning(*common)
        plain_steps, plain_seconds, plain_return = plain_q_learning(*common)
        fused_steps, fused_seconds = fused_tensor_q_learning(*common)
        compiled_steps, compiled_seconds = fused_tensor_q_learning(*common, compiled=True)
        kit_rate, plain_rate = kit_steps / kit_seconds, plain_steps / plain_seconds
        fused_rate, compiled_rate = fused_steps / fused_seconds, compiled_steps / compiled_seconds
        print(f"| {args.task} | {runs} x {args.episodes} | {kit_rate:,.0f} | {plain_rate:,.0f} | "
              f"{kit_rate / plain_rate:.1f}x | {fused_rate / plain_rate:.1f}x | {compiled_rate / plain_rate:.1f}x | "
              f"{kit_return:.1f} / {plain_return:.1f} |", flush=True)


if __name__ == "__main__":
    main()
