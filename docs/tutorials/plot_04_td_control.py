"""
TD control: SARSA, Q-learning and Expected SARSA
=================================================

Monte-Carlo control waits for the end of an episode before it learns. Temporal-difference control
learns after every step, from its own next estimate (lecture note 000, "On-policy temporal-difference
learning"; Sutton & Barto chapter 6). This page builds the three classic algorithms from the kit's
parts, runs SARSA on the windy gridworld and compares all three on cliff walking, as in the book.
"""

# %%
# One update rule, three targets
# ------------------------------
#
# Every TD control method moves the value of the pair it just tried towards a *target*:
#
# .. math::
#
#    Q(S, A) \leftarrow Q(S, A) + \alpha\,\bigl[\underbrace{R + \gamma\, b(S')}_{\text{target}} - Q(S, A)\bigr]
#
# and the three methods differ only in :math:`b(S')`, the value they bootstrap from:
#
# * **SARSA** (on-policy): :math:`b(S') = Q(S', A')`, the action the agent will actually take next;
# * **Q-learning** (off-policy): :math:`b(S') = \max_a Q(S', a)`, the greedy action;
# * **Expected SARSA**: :math:`b(S') = \sum_a \pi(a \mid S')\, Q(S', a)`, the average under the policy.
#
# The update is one gradient step on :math:`\tfrac12(\text{target} - Q(S,A))^2` with step size α (the
# target held fixed), so the kit writes it as a loss, :class:`~components.objectives.ActionValueLoss`,
# and lets ``torch.optim.SGD(lr=α)`` take the step. The same loss will later train linear and deep
# Q-functions. Here is one update, checked against the formula by hand:

import matplotlib.pyplot as plt
import torch
from tensordict import TensorDict

from components.modules import QTable
from components.objectives import ActionValueLoss

q_table = QTable(n_states=3, n_actions=2, init=torch.tensor([[0.0, 1.0], [2.0, 4.0], [0.0, 0.0]]))
transition = TensorDict({
    "observation": torch.tensor([0]), "action": torch.tensor([1]),
    "next": {"observation": torch.tensor([1]), "action": torch.tensor([0]), "reward": torch.tensor([[-1.0]]),
             "done": torch.tensor([[False]]), "terminated": torch.tensor([[False]])},
}, batch_size=[1])

for bootstrap in ("sarsa", "q_learning"):
    table = QTable(3, 2, init=q_table.values)
    loss = ActionValueLoss(table, bootstrap=bootstrap, gamma=1.0)
    optimizer = torch.optim.SGD(table.parameters(), lr=0.5)
    optimizer.zero_grad()
    loss(transition.clone())["loss_td"].backward()   # ½ (R + γ b(S') − Q(S, A))²
    optimizer.step()                                  # Q(S, A) ← Q(S, A) + α [target − Q(S, A)]
    value = "Q(1, A'=0) = 2" if bootstrap == "sarsa" else "max_a Q(1, a) = 4"
    print(f"{bootstrap:>10}: target = -1 + {value};  Q(0, 1) becomes {table.values[0, 1].item():g}")

# %%
# SARSA moves Q(0, 1) = 1 halfway (α = 0.5) to its target -1 + 2 = 1 and leaves it at 1; Q-learning
# moves it halfway to -1 + 4 = 3, to 2.
#
# The agent-environment loop
# --------------------------
#
# Lecture 000's SARSA box reads, line by line, against the kit's loop
# (:func:`~components.loops.run_online_control`):
#
# ==================================================  ================================================
# SARSA (lecture 000)                                 the kit
# ==================================================  ================================================
# Initialise Q(s, a) arbitrarily, Q(terminal, ·) = 0  ``QTable(S, A, batch_shape=[runs], init=0)``
# Choose A from S using ε-greedy in Q                 ``TensorDictSequential(q_table, EpsilonGreedyActor)``
# Take action A, observe R, S'                        ``td = env.step(td)``
# Choose A' from S' using ε-greedy in Q               ``policy(td["next"])``
# Q(S, A) ← Q(S, A) + α [R + γ Q(S', A') − Q(S, A)]   ``loss(batch)["loss_td"].backward(); optimizer.step()``
# S ← S'; A ← A'; until S is terminal                 the next root is ``td["next"]``; finished runs reset
# ==================================================  ================================================
#
# All runs are one batch: ``make_env(task, batch_size=[runs])`` steps every run's environment in one
# tensor operation and ``QTable(..., batch_shape=[runs])`` keeps one table per run; the loss sums over
# runs, so each run gets exactly its own update. Ties between greedy actions are broken at random.
#
# SARSA on the windy gridworld
# ----------------------------
#
# In the windy gridworld (Example 6.5) an upward wind pushes the agent off course; every step costs -1.
# The book's Figure 6.3 plots the number of completed episodes against time steps for ε = 0.1,
# α = 0.5: the slope steepens as the agent finds its way, and about 170 episodes are done after 8000
# steps.

from components.io.plots import episodes_vs_steps
from components.loops.online import run_online_control
from components.loops.tabular_control import build_tabular_control

runs = 10
env, q_table, actor, loss, optimizer = build_tabular_control("windy-gridworld", runs, bootstrap="sarsa", alpha=0.5,
                                                             epsilon=0.1)
stats = run_online_control(env, q_table, actor, loss, optimizer, episodes=170)
time_steps = stats.lengths.cumsum(1).double()
print(f"episodes completed in the first 8000 steps: {(time_steps <= 8000).sum(1).double().mean():.1f} "
      f"(mean of {runs} runs; the book's single run: about 170)")
episodes_vs_steps(time_steps, "SARSA", "windy gridworld")
plt.show()

# %%
# Our runs complete about 160 episodes in 8000 steps on average. The count varies from run to run
# with a standard deviation of about 10 episodes (measured over 100 runs), so the book's single run is
# well within the spread (``tests/test_td_control.py`` checks exactly this). The greedy policy of one
# run, with its path from S to G, shows how it leans against the wind:

from components.io.reporting import greedy_trajectory
from components.envs import make_env

single = make_env("windy-gridworld")
values, policy = q_table.values[0].max(-1)
single.render(values=values, policy=policy, trajectory=greedy_trajectory(single, policy),
              title="SARSA (one run): greedy policy after 170 episodes")
plt.show()

# %%
# Cliff walking: on-policy versus off-policy
# ------------------------------------------
#
# In cliff walking (Example 6.6) stepping off the cliff costs -100 and sends the agent back to the
# start. Q-learning learns the values of the *greedy* policy, the shortest path along the cliff edge,
# but the agent still explores with ε = 0.1, and on that path an exploratory step is a fall. SARSA
# learns the values of the ε-greedy policy it follows, so it prefers the safer path away from the
# edge and earns more per episode while exploring. Expected SARSA removes the randomness of A' from
# the target and does better than both.

from components.functional import moving_average
from components.io import plot_curves

curves = {}
for bootstrap in ("sarsa", "q_learning", "expected_sarsa"):
    env, q_table, actor, loss, optimizer = build_tabular_control("cliff-walking", runs=5, seed=1, bootstrap=bootstrap,
                                                                 alpha=0.5, epsilon=0.1)
    stats = run_online_control(env, q_table, actor, loss, optimizer, episodes=200)
    curves[bootstrap] = stats.returns
    print(f"{bootstrap:>15}: mean return over the last 100 episodes {stats.returns[:, -100:].mean():.1f}")
fig = plot_curves(None, {b: moving_average(c) for b, c in curves.items()}, "episode",
                  "sum of rewards during episode", "cliff walking, ε = 0.1, α = 0.5 (5 runs, smoothed)")
fig.axes[0].set_ylim(-100, 0)
plt.show()

# %%
# The book reads about -25 per episode for SARSA and about -50 for Q-learning. With more runs
# (``python -m recipes q_learning --episodes 500 --runs 20``) we measure -26.0 ± 0.8 for SARSA,
# -48.1 ± 1.5 for Q-learning and -21.1 ± 0.5 for Expected SARSA (mean ± standard error over runs of the
# last 100 episodes). Q-learning's *greedy* policy is nevertheless the better one: with exploration
# turned off it walks the edge in 13 steps.
#
# n-step SARSA
# ------------
#
# Between one-step SARSA and Monte-Carlo lie n-step methods: the target sums n rewards before it
# bootstraps, :math:`q_t^{(n)} = R_{t+1} + \gamma R_{t+2} + \dots + \gamma^{n-1} R_{t+n} + \gamma^n Q(S_{t+n},
# A_{t+n})`. The pair ``(S_t, A_t)`` is updated n steps after it was visited, when those rewards are
# known; the kit keeps the last n transitions of every run in an :class:`~components.data.NStepWindow`
# and the same loss computes the n-step return (``ActionValueLoss(..., n_steps=n)``).
#
# Thousands of runs: the fused engine
# -----------------------------------
#
# The loop above pays for its TensorDicts, modules, autograd and optimizer at every step, a few
# milliseconds whatever the batch: ideal for reading and for swapping parts, slow for an experiment with
# thousands of seeds. :class:`~components.loops.fused_control.FusedTabularControl` runs the same one-step
# SARSA, Expected SARSA or Q-learning on a finite MDP with the whole step on bare tensors (a flat table
# read and written by index, the model's transitions looked up) and, by default, fuses 16 steps into one
# C++ loop nest with ``torch.compile``. It calls the same kernels of :mod:`components.functional` as the
# loop above (the finite-MDP step, the ε-greedy probabilities, the inverse-CDF draw, the bootstrap rule,
# the episode bookkeeping), and ``tests/test_fused_control.py`` checks that, fed the random numbers the
# loop above drew, it makes the same episodes and tables. Compiling takes about a minute; after that it runs about
# ten times faster than the plain-Python lecture loop (:doc:`/benchmarks`). Here it runs eagerly
# (``compile=False``, the same code without the compilation), 1000 runs of Q-learning on cliff walking:

from components.loops.fused_control import FusedTabularControl

engine = FusedTabularControl(make_env("cliff-walking"), runs=1000, bootstrap="q_learning", alpha=0.5, epsilon=0.1,
                             compile=False)
stats = engine.run(episodes=200)
last = stats.returns[:, -100:].mean(1)
print(f"Q-learning, 1000 runs: {last.mean():.1f} ± {last.std() / len(last) ** 0.5:.1f} over the last 100 "
      f"episodes (per-run spread {last.std():.1f})")
plot_curves(None, {"Q-learning": stats.returns}, "episode", "sum of rewards during episode",
            "cliff walking, 1000 runs of the fused engine (mean ± s.e.)").axes[0].set_ylim(-100, 0)
plt.show()

# %%
# With a thousand runs the standard error of the mean curve is a fraction of a reward, and the curve
# settles at the book's -50. The recipes take ``--engine fused``
# (``python -m recipes q_learning --engine fused --runs 10000 --episodes 500``).
#
# Running the recipes
# -------------------
#
# ::
#
#     python -m recipes sarsa --task windy-gridworld --episodes 170 --runs 10
#     python -m recipes q_learning --task cliff-walking --episodes 500 --runs 20   # all three, one figure
#     python -m recipes expected_sarsa --task cliff-walking
#     python -m recipes nstep_sarsa --task windy-gridworld --n-steps 4
#
# Each writes ``metrics.csv`` (mean return, its standard error and mean length per episode),
# ``returns.png``, ``episodes_vs_steps.png`` (or ``comparison.png``), the greedy policy of run 0 as
# ``policy.png`` and ``summary.json``.
