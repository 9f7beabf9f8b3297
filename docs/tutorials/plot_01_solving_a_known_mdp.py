"""
Solving a known MDP
===================

When the model of a Markov decision process is known -- every transition probability
``P(s'|s, a)`` and every reward ``R(s, a, s')`` -- we do not need to learn anything from experience:
we can *compute* the best behaviour. This is planning by dynamic programming (lecture notes 001 and
003, Sutton & Barto chapter 4). This page solves the 4x3 grid world of the notes twice, by value
iteration and by policy iteration, and shows each Bellman backup next to the line of code that does it.

Everything here runs when the documentation is built.
"""

# %%
# The 4x3 grid world
# ------------------
#
# The agent lives in a 4x3 grid with one wall. Two cells end the episode, with reward +1 and -1.
# Moves are noisy: the intended direction happens with probability 0.8, and with probability 0.1 each
# the agent slips to one of the two perpendicular directions. Bumping into the wall or the edge
# leaves it where it is. Every step costs a "living reward" of -0.04, and there is no discounting
# (γ = 1).
#
# :func:`~components.envs.make_env` builds the task as a TorchRL environment that carries its model.

import matplotlib.pyplot as plt
import torch

from components.envs import GridWorld, make_env

env = make_env("gridworld-4x3")
print(env)
print("P has shape [S, A, S'] =", tuple(env.P.shape), "and R too:", tuple(env.R.shape))

# %%
# ``P[s, a, s']`` is indexed state, action, next state. (Lecture note 004 writes the same tensor as
# ``T[i, j, k] = p(s' = i | s = j, a = k)``, next state first; ``env.P.permute(2, 0, 1)`` is that.)

# %%
# The model is just tensors. States are named by their (row, column), row 0 at the top. Here is
# where "up" can lead from the cell just left of the -1 exit:

left_of_exit = env.layout.state_of(1, 2)
up = env.model.action_names.index("up")
for next_state in torch.nonzero(env.P[left_of_exit, up]).flatten().tolist():
    print(f"  to {env.model.state_names[next_state]}: probability {env.P[left_of_exit, up, next_state]:.1f}, "
          f"reward {env.R[left_of_exit, up, next_state]:+.2f}")

# %%
# Up succeeds with probability 0.8 (to the top row); slipping left bumps into the wall and stays;
# slipping right ends the episode in the -1 cell. Entering a terminal cell pays the living reward
# plus the exit's reward, hence -1.04.
#
# The same world can be written as a text map -- this is how you build your own grid tasks
# (``#`` wall, ``S`` start, and any character you give a reward to is a terminal cell):

mine = GridWorld.from_text(["...+", ".#.-", "S..."], terminal_rewards={"+": 1.0, "-": -1.0},
                           living_reward=-0.04, noise=0.2)
assert torch.equal(mine.P, env.P) and torch.equal(mine.R, env.R)

# %%
# The Bellman backup
# ------------------
#
# The optimal value of a state is the expected return of acting optimally from it. It satisfies the
# Bellman optimality equation, "take the best first action, then keep being optimal":
#
# .. math::
#
#    V^*(s) = \max_a \sum_{s'} P(s' \mid s, a)\,\bigl[R(s, a, s') + \gamma V^*(s')\bigr].
#
# Value iteration turns the equation into an update: start from :math:`V_0 = 0` and apply the
# right-hand side to every state at once,
#
# .. math::
#
#    Q_{k+1}(s, a) = \sum_{s'} P(s' \mid s, a)\,\bigl[R(s, a, s') + \gamma V_k(s')\bigr], \qquad
#    V_{k+1}(s) = \max_a Q_{k+1}(s, a).
#
# The inner sum is a one-step lookahead, :func:`~components.planning.q_from_v`; with the model as
# tensors it is one matrix product, ``Q = r + γ P @ V``, for all states and actions at once. The max
# is :func:`~components.planning.bellman_optimality_backup`. Written out by hand, value iteration is
# four lines:

from components.planning import bellman_optimality_backup, q_from_v

V = torch.zeros(env.n_states)                      # V_0(s) = 0
snapshots = {}
for k in range(1, 101):
    V_next = bellman_optimality_backup(env.model, V)   # V_{k+1}(s) = max_a Σ_s' P [R + γ V_k(s')]
    change, V = (V_next - V).abs().max().item(), V_next
    if k in (1, 2, 3, 5, 10):
        snapshots[k] = V.clone()
    if change < 1e-8:                              # stop when no value moves any more
        break
print(f"converged after {k} sweeps")
print(env.format_values(V))

# %%
# These are the utilities printed in the lecture notes (and in Russell & Norvig's Figure 17.3):
# 0.812, 0.868, 0.918 along the top, 0.705 in the start cell. Watch how value spreads out from the
# exits, one step per sweep -- :math:`V_k` is the best expected return with :math:`k` steps left:

fig, axes = plt.subplots(1, len(snapshots), figsize=(3.1 * len(snapshots), 2.6))
for ax, (k, values) in zip(axes, snapshots.items()):
    env.render(values=values, ax=ax, title=f"$V_{{{k}}}$")
fig.tight_layout()

# %%
# Policy extraction
# -----------------
#
# Values alone do not say how to act. With the model we can do a one-step lookahead and take the
# best action, :math:`\pi(s) = \arg\max_a Q(s, a)` with :math:`Q` from ``q_from_v``. (Given
# Q-values instead, no model is needed at all: :func:`~components.planning.greedy_policy_from_q`.)

from components.planning import greedy_policy_from_q, greedy_policy_from_v

policy = greedy_policy_from_v(env.model, V)
assert torch.equal(policy, greedy_policy_from_q(q_from_v(env.model, V)))
print(env.format_policy(policy))

# %%
# The library's :func:`~components.planning.value_iteration` does exactly the loop above (in
# float64, so it needs a couple more sweeps to reach the same 1e-8 tolerance; and for a whole batch of
# MDPs at once, if you give it one) and returns the values, the Q-values, the greedy
# policy and how many sweeps it took. Here is the solution as a picture: the arrows are the greedy
# policy, and the line is its *most likely* path (each step to the likeliest next cell). One sampled
# episode would be a poor picture of the policy: with 20% slip noise some episodes slip into the -1
# cell however well the policy steers.

from components.envs.drawing import most_likely_path, path_caption
from components.planning import value_iteration

solution = value_iteration(env.model)
print(f"{solution.sweeps} sweeps, converged: {solution.converged}")
env.render(values=solution.values, policy=solution.policy, trajectory=most_likely_path(env.model, solution.policy),
           title=f"value iteration on the 4x3 grid\n{path_caption(env.model, solution.policy)}")
plt.show()

# %%
# Notice the bottom-right cell: its best move is *left*, the long way round, rather than up past
# the -1 exit. With a living reward of only -0.04 per step, a few extra steps are cheaper than the
# 10% risk of slipping into -1.
#
# Policy iteration
# ----------------
#
# Policy iteration alternates two steps until the policy stops changing:
#
# 1. **evaluate** the current policy, :math:`V^\pi(s) = \sum_{s'} P(s' \mid s, \pi(s))\,[R + \gamma
#    V^\pi(s')]` -- the same backup without the max, repeated until it converges
#    (:func:`~components.planning.policy_evaluation`);
# 2. **improve** it greedily, :math:`\pi'(s) = \arg\max_a Q^\pi(s, a)`.
#
# Each improvement is guaranteed not to make any state worse, and there are finitely many
# policies, so it ends -- usually after very few iterations.

from components.planning import policy_evaluation, policy_iteration

by_policy_iteration = policy_iteration(env.model)
print(f"policy iteration: {by_policy_iteration.sweeps} evaluate-improve iterations")
assert torch.equal(by_policy_iteration.policy, solution.policy)
assert torch.allclose(by_policy_iteration.values, solution.values, atol=1e-6)

# The same optimal values, whichever way we get there: evaluating the optimal policy gives V*.
print("max |V^pi* - V*| =", (policy_evaluation(env.model, solution.policy).values - solution.values).abs().max().item())

# %%
# How the living reward shapes the policy
# ---------------------------------------
#
# The optimal policy depends on the rewards. Making every step more expensive makes the agent take
# risks to leave sooner; with a large enough penalty it even jumps into the -1 exit
# (Russell & Norvig's Figure 17.2). One line changes the task:

fig, axes = plt.subplots(1, 3, figsize=(10, 2.8))
for ax, living_reward in zip(axes, (-0.01, -0.4, -2.0)):
    task = GridWorld.from_text(["...+", ".#.-", "S..."], terminal_rewards={"+": 1.0, "-": -1.0},
                               living_reward=living_reward, noise=0.2)
    result = value_iteration(task.model)
    task.render(values=result.values, policy=result.policy, ax=ax, title=f"living reward {living_reward}")
fig.tight_layout()

# %%
# Discounting and exit actions
# ----------------------------
#
# The Berkeley version of this grid, also in the notes, pays the +1 or -1 only when the agent takes
# an *exit* action from those cells, discounts with γ = 0.9 and has no living reward. Discounting
# makes the agent prefer to reach the +1 sooner: the values shrink by a factor 0.9 per step of
# distance, and the printed values (0.64, 0.74, 0.85 along the top) come out again.

exit_env = make_env("gridworld-4x3-exit")
exit_solution = value_iteration(exit_env.model)
print(exit_env.describe(exit_solution.values, exit_solution.policy, decimals=2))

# %%
# Running it as a recipe
# ----------------------
#
# The recipes wrap all of this with a command line and an output folder::
#
#     python -m recipes value_iteration --task gridworld-4x3
#     python -m recipes policy_iteration --task cliff-walking
#     python -m recipes value_iteration --task blackjack
#
# Each prints the values and the policy and writes ``config.json``, ``metrics.csv`` (the value
# change per sweep), ``summary.json``, ``solution.json`` and the pictures ``policy.png`` and
# ``convergence.png``. When the model is *not* known, ``python -m recipes model_based`` first
# estimates it from experience -- counting transitions, as in note 003 -- and then plans on the
# estimate exactly as above.
