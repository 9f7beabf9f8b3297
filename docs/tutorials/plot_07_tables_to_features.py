"""
From tables to features
=======================

A table keeps one number per state and action, and it learns nothing about a state until it visits
it. Continuous tasks such as mountain car or a dm-control cart-pole have no finite list of states to
keep numbers for. The lectures' answer (note 001 "Approximate Q-learning", note 003 "Feature-based
representations", note 004 "Function approximation"; Sutton & Barto ch. 9-10) is to write the value as a
weighted sum of **features**,

.. math::

   Q(s, a) = \\sum_i w_{i,a}\\, \\phi_i(s), \\qquad
   w \\leftarrow w + \\alpha\\, \\delta\\, \\nabla_w Q(S, A) = w + \\alpha\\, \\delta\\, \\phi(S)\\ \\text{(in column } A\\text{)},

and to let states that share features share what is learned. This page takes one algorithm, SARSA, from
the 4x3 grid to mountain car to a dm-control cart-pole, changing only the features.
"""

# %%
# A table is a linear function of one-hot features
# ------------------------------------------------
#
# With :math:`\phi(s)` the one-hot vector of state :math:`s`, :math:`Q(s, a) = w_{s,a}`: the weights
# *are* the table, and the gradient step above is the tabular update (S&B §9.3). The kit's
# :class:`~components.modules.LinearQ` reads features instead of a state index and writes the same
# ``action_value``; the loss, the ε-greedy actor and the training loop do not change. Run SARSA both ways
# with the same seed:

import matplotlib.pyplot as plt
import torch
from tensordict.nn import TensorDictSequential

from components.modules import OneHotFeatures
from components.envs import make_env
from components.modules import EpsilonGreedyActor, LinearQ, QTable
from components.objectives import ActionValueLoss
from components.loops.online import run_online_control


def sarsa(value_network, runs=4, episodes=100):
    env = make_env("gridworld-4x3", batch_size=[runs], seed=0)
    actor = EpsilonGreedyActor(env.n_actions, 0.1, [runs], generator=torch.Generator().manual_seed(0))
    loss = ActionValueLoss(value_network, bootstrap="sarsa", gamma=1.0)
    optimizer = torch.optim.SGD(value_network.parameters(), lr=0.2)
    return run_online_control(env, value_network, actor, loss, optimizer, episodes=episodes)


grid = make_env("gridworld-4x3")
table = QTable(grid.n_states, grid.n_actions, batch_shape=[4])
head = LinearQ(grid.n_states, grid.n_actions, batch_shape=[4])
linear = TensorDictSequential(OneHotFeatures(grid.n_states), head)
sarsa(table)
sarsa(linear)
print("largest difference between the table and the linear weights:",
      (table.table - head.weight).abs().max().item())

# %%
# Identical, to the last bit: the tests check this for SARSA, Expected SARSA, Q-learning, SARSA(λ) and
# Watkins's Q(λ). Everything that follows is the same code with other features.
#
# Tile coding: features that generalise
# -------------------------------------
#
# Mountain car (S&B Example 10.1) has a continuous state, position and velocity. **Tile coding**
# (§9.5.4) lays several grids ("tilings") over the state space, each offset a little; a state activates
# one tile per tiling. With 8 tilings of 8 x 8 tiles, every state has 8 active features out of 648, and
# two states share as many of them as they are close:

from components.envs import MountainCar
from components.modules import TileCoder
from components.envs.discretize import observation_bounds

car = MountainCar(batch_size=[1])
coder = TileCoder(*observation_bounds(car), num_tilings=8, tiles_per_dim=8, output="indices")
from tensordict import TensorDict


def active_tiles(position, velocity):
    state = TensorDict(observation=torch.tensor([[position, velocity]]), batch_size=[1])
    return set(coder(state)["tile_indices"].flatten().tolist())


here = active_tiles(-0.5, 0.0)
for other in [(-0.5, 0.0), (-0.48, 0.001), (-0.4, 0.005), (0.2, 0.05)]:
    print(f"state {other}: {len(here & active_tiles(*other))} of 8 tiles shared with (-0.5, 0.0)")

# %%
# Learning on the nearby states moves the value of this one too -- generalisation -- while states far
# apart stay independent. The linear head reads the 8 active indices (``sparse=True``) and adds up their
# weights: :math:`Q(s, a) = \sum_{j=1}^{8} w_{\text{tile}_j(s), a}`, and only those 8 rows get a gradient.
#
# SARSA(λ) on mountain car
# ------------------------
#
# The book's set-up: ε = 0 (the −1 rewards make :math:`Q = 0` optimistic, so greedy actions explore),
# step size 0.5/8 (α is per tiling), replacing traces. ``recipes/sarsa_lambda.py`` (``--features tiles``) builds it from
# the pieces above (:func:`~components.modules.linear_q_network`) and the same
# :class:`~components.objectives.EligibilityTraceUpdater` as the tabular SARSA(λ):

from recipes import sarsa_lambda

config = sarsa_lambda.Config(task="mountain-car", episodes=20, runs=5, progress=False)
curves, networks = {}, {}
for lmbda in (0.0, 0.9):
    agent = sarsa_lambda.build(config, lmbda)
    stats = sarsa_lambda.train(config, agent)
    curves[f"λ = {lmbda:g}"] = stats.lengths[:, :config.episodes].double()
    networks[lmbda] = agent.network  # the value network: tile coder, then the linear head
    print(f"λ = {lmbda:g}: steps per episode {curves[f'λ = {lmbda:g}'].mean(0)[[0, 4, 9, 19]].round().tolist()} "
          "(episodes 1, 5, 10, 20)")

from components.io import plot_curves

fig = plot_curves(torch.arange(1, config.episodes + 1), curves, "episode", "steps per episode",
                  "linear SARSA(λ), 8 tilings of 8 x 8, α = 0.5/8")
fig.axes[0].set_yscale("log")

# %%
# The first episode is long -- the car has to discover that rocking back and forth is the way out --
# and traces shorten the learning: the −1s of a long episode reach every recently active tile at once.
# (``python -m recipes sarsa_lambda --task mountain-car --episodes 50`` measures 284 steps per episode over the first
# 50 episodes for λ = 0 and 211 for λ = 0.9, 10 runs; the book's Figure 12.10 shows the same ordering.)
#
# What has been learned is best seen as the book draws it (Figure 10.1): the cost-to-go
# :math:`-\max_a Q(s, a)` over the state space, here of run 0 after 20 episodes with λ = 0.9:

positions = torch.linspace(-1.2, 0.5, 60)
velocities = torch.linspace(-0.07, 0.07, 60)
grid_states = torch.cartesian_prod(positions, velocities).float()                  # [3600, 2]
states = TensorDict(observation=grid_states.expand(config.runs, -1, -1), batch_size=[config.runs])
with torch.no_grad():
    cost_to_go = -networks[0.9](states)["action_value"].amax(-1)[0].reshape(60, 60)
fig, ax = plt.subplots(figsize=(5.6, 4.2))
image = ax.pcolormesh(positions.numpy(), velocities.numpy(), cost_to_go.T.numpy(), shading="auto", cmap="viridis")
fig.colorbar(image, label="−max_a Q(s, a): steps to go")
ax.set_xlabel("position")
ax.set_ylabel("velocity")
ax.set_title("mountain car: learned cost-to-go (run 0, 20 episodes)")
fig.tight_layout()

# %%
# The cost is highest at the bottom of the valley at rest (position near −0.5, velocity 0), the states
# that need the most swings, and falls off along the orbits the car has learned to ride out. The corners
# it has never reached still show the optimistic initial 0: tile coding generalises only as far as the
# tiles reach. The book's panels after 12 and 104 episodes look the same way; the spiral of its later
# panels needs hundreds of episodes.
#
# A dm-control cart-pole, by table or by features
# -----------------------------------------------
#
# dm-control tasks have continuous *actions* too. For a value-based agent the kit discretizes them with
# the bounds among the bins (3 bins: push left fully, not at all, right fully) and, for a table, the
# observation into uniform cells (:func:`~components.envs.make_tabular_env`); every
# tabular TD-control recipe takes ``--task cartpole-balance`` this way. One episode of the balance task
# lasts 1000 steps and pays up to 1 per step while the pole is up:

from components.envs.wrappers import make_tabular_env

cartpole = make_tabular_env("cartpole-balance", [2], seed=0, state_bins=6)
print(f"cartpole as a table: {cartpole.n_states} states, {cartpole.n_actions} actions, γ = {cartpole.gamma}")
cartpole_q = QTable(cartpole.n_states, cartpole.n_actions, batch_shape=[2])
actor = EpsilonGreedyActor(cartpole.n_actions, 0.1, [2], generator=torch.Generator().manual_seed(0))
loss = ActionValueLoss(cartpole_q, bootstrap="q_learning", gamma=cartpole.gamma)
stats = run_online_control(cartpole, cartpole_q, actor, loss, torch.optim.SGD(cartpole_q.parameters(), lr=0.5),
                           episodes=2)
print("returns of the first two episodes (2 runs):", stats.returns.round().tolist())

frame = cartpole.base_env.render(height=240, width=320, index=0)
fig, ax = plt.subplots(figsize=(4, 3))
ax.imshow(frame)
ax.set_axis_off()
ax.set_title("cartpole-balance, rendered headless (EGL)")
fig.tight_layout()

# %%
# Learning to balance takes many more episodes than a docs page can afford, and a straight copy of the
# mountain-car agent barely beats a random policy on it (about 280 against 265 after 30 episodes). Four
# things make the difference, each a lecture idea:
#
# 1. **Make one decision matter.** At 100 decisions per second one push barely changes the future, so
#    :math:`Q(s, \text{left})` and :math:`Q(s, \text{right})` differ by far less than the error of their
#    estimates (the gap shrinks with the time step; Baird's advantage updating and Tallec et al. 2019
#    make the same point). Repeating each action for 4 control steps (``action_repeat=4``, dm-control's
#    usual practice) makes the gaps four times larger and the episodes 250 decisions long.
# 2. **Explore by optimism.** With rewards in [0, 1] an initial :math:`Q = 0` is *pessimistic*: the first
#    action tried in a region looks best forever after. Starting at the largest possible return,
#    :math:`4 / (1 - γ) = 400`, makes every untried action look better than a tried one -- the mountain
#    car's trick (its −1 rewards make 0 optimistic) carried over.
# 3. **Generalise along the right directions.** Which way to push is close to a *linear* function of the
#    state (a balancing controller pushes by the sign of :math:`k_1 x + k_2 θ + k_3 \dot x + k_4 \dot θ`).
#    A sum of tilings over *single* dimensions represents exactly such additive functions, and tilings
#    over pairs add the interactions, each learning from every visit along the other dimensions
#    (:class:`~components.modules.TileCoderGroups`, S&B §9.5.4). One tiling of all five dimensions splits
#    the experience over 472 392 tiles instead.
# 4. **Put the resolution where the task is.** Balancing keeps the pole within a few degrees of upright;
#    ranges measured on random episodes (where the pole falls and swings) spend most tiles on states a
#    balancing policy never visits. The cart-pole preset tiles the pole's sine over ±0.4 and clips the
#    rest into the edge tiles, which then stand for "fallen".
#
# The recipe's preset for dm-control tasks does 1-3, and for ``cartpole-balance`` also 4; the traces are
# kept only where they are non-zero (:class:`~components.objectives.SparseTraceUpdater`), because with
# 128 active tiles per step the dense trace tensor would be most of the cost:

balance = sarsa_lambda.Config(task="cartpole-balance", progress=False)
print({field: getattr(balance, field) for field in ("action_repeat", "init", "gamma", "epsilon", "tile_groups",
                                                   "observation_low", "observation_high", "episodes")})

# %%
# The recipes run it (the results, with the commands, are on the :doc:`../continuous` page):
#
# ::
#
#     python -m recipes sarsa_lambda --task cartpole-balance  # tile coding, 5 episodes: a first look
#     python -m recipes sarsa_lambda --preset benchmark        # 500 episodes: the result above 900
#     python -m recipes sarsa_lambda --task cartpole-swingup --episodes 300 --video
#     python -m recipes q_learning --task cartpole-balance --no-compare --episodes 150 --action-repeat 4 --init 400 --gamma 0.99
#
# ``--video`` writes a GIF of the greedy policy.
