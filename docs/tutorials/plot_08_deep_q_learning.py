"""
Deep Q-learning on dm-control
=============================

Tile coding gave cartpole-balance a linear Q that balances the pole (tutorial 7), but it took 500k env
steps, hand-set ranges and tilings over pairs of dimensions. The lectures' last step (note 001 "Deep
Q-learning", note 004 "Q-learning with function approximation") lets a neural network find its own
features, and adds two things without which that is unstable (Mnih et al. 2015):

* **experience replay**: keep the transitions in a memory :math:`\\mathcal D` and learn from random
  mini-batches of it, not from the last transition only, so consecutive, correlated steps do not
  dominate the gradient, and every transition is used many times;
* **a target network** :math:`w^-`: the target :math:`y = r + \\gamma \\max_{a'} Q(s', a'; w^-)` comes
  from a copy of the weights that moves slowly, so the network does not chase its own changes.

.. math::

   w \\leftarrow w - \\eta\\, \\nabla_w \\tfrac{1}{|B|} \\sum_{(s, a, r, s') \\in B}
   \\ell\\big(y - Q(s, a; w)\\big), \\qquad w^- \\leftarrow (1 - \\tau)\\, w^- + \\tau\\, w .

This page builds that agent from the kit's parts, one at a time, and trains it on cartpole-balance.
The recipe ``python -m recipes dqn`` is the same agent with checkpoints, evaluation and logging around it.
"""

# %%
# Actions: bang-off-bang bins, one head per dimension
# ---------------------------------------------------
#
# Q-learning needs a finite set of actions to take a max over. dm-control's actions are continuous,
# in :math:`[-1, 1]^D`. DecQN (Seyde et al. 2023) keeps three values per dimension, the two bounds
# and zero ("bang-off-bang"), and gives every dimension a head of its own, with the joint value the mean,
#
# .. math::
#
#    Q(s, a) = \frac{1}{D} \sum_{d=1}^{D} Q_d(s, a_d), \qquad
#    \max_a Q(s, a) = \frac{1}{D} \sum_d \max_{k} Q_d(s, k),
#
# so a max costs :math:`3D` outputs instead of :math:`3^D` (walker has :math:`D = 6`: 18 outputs, not 729).
# :class:`~components.envs.discretize.FactorizedActionDiscretizer` maps the agent's bin indices to the
# continuous action; :class:`~components.modules.DecoupledQ` is the network.

import matplotlib.pyplot as plt
import torch
from tensordict.nn import TensorDictSequential
from torchrl.collectors import Collector
from torchrl.envs import TransformedEnv
from torchrl.objectives import SoftUpdate

from components.data import complete_returns_mask, make_replay_buffer, sample_slices
from components.envs import make_env
from components.envs.discretize import FactorizedActionDiscretizer
from components.functional import spawn_seeds
from components.modules import DecoupledQ, EpsilonGreedyActor, LinearSchedule
from components.objectives import DeepQLoss
from components.loops.evaluation import evaluate_policy

torch.manual_seed(0)
torch.set_num_threads(1)  # small matrices: one thread is faster here than two (the dqn recipe's --threads)
env = TransformedEnv(make_env("cartpole-balance", seed=0, action_repeat=2), FactorizedActionDiscretizer(3))
network = DecoupledQ(observation_dim=5, action_dims=1, bins=3, hidden=(256, 256))
print(env.action_spec)
print(network)

# %%
# The behaviour policy is ε-greedy on every dimension's head, with ε falling from 1 to 0.05 over the
# first 10k env steps (5k agent steps: each action is repeated twice). The actor writes
# ``action_log_prob``, the behaviour log-probability that Retrace would need later. The actor draws
# from a generator of its own, seeded from a named stream of seed 0: seeding it with 0 itself would
# make it repeat the very numbers that ``torch.manual_seed(0)`` gave the network's initial weights, and
# the replay memory's draws below (see :func:`~components.functional.spawn_seeds`).

actor = EpsilonGreedyActor(3, LinearSchedule(1.0, 0.05, steps=5_000),
                           generator=torch.Generator().manual_seed(spawn_seeds(0, 1, stream="actor")[0]))
policy = TensorDictSequential(network, actor)

# %%
# Replay memory and the loss
# --------------------------
#
# The memory samples **slices** of 5 consecutive steps of one episode, so the loss can use 3-step
# returns (DecQN's choice) computed with the *current* target network,
#
# .. math::
#
#    y_t = r_t + \gamma r_{t+1} + \gamma^2 r_{t+2}
#          + \gamma^3 Q\big(s_{t+3}, \arg\max_{a} Q(s_{t+3}, a; w); w^-\big),
#
# where the online network picks the action and the target network values it: **double DQN** (van
# Hasselt et al. 2016), which removes most of the max operator's overestimation. Of the 5 steps of a
# slice, the first 3 have their whole 3-step return inside it (:func:`~components.data.complete_returns_mask`);
# only they are updated.
#
# The memory is **prioritized** (Schaul et al. 2016, as DecQN): a slice starts at step :math:`i` with
# probability :math:`P(i) = p_i^\alpha / \sum_j p_j^\alpha`, where :math:`p_i = |\delta_i|` is the size
# of that step's last TD error, so the transitions the network predicts worst are replayed most. New
# steps get the largest priority so far, so each is replayed at least once soon. Sampling by priority
# changes the distribution the loss averages over; the sample carries importance weights
# :math:`w_i = (N P(i))^{-\beta} / \max_j w_j` (``priority_weight``) that the loss multiplies in,
# the same correction as the off-policy importance sampling of tutorial 6, here only partly applied
# (:math:`\beta = 0.4`). After each gradient step the buffer stores the new :math:`|\delta|`.

buffer = make_replay_buffer(capacity=100_000, batch_size=255, slice_len=5, prioritized=True, alpha=0.6, beta=0.4,
                            generator=torch.Generator().manual_seed(spawn_seeds(0, 1, stream="replay")[0]))
loss = DeepQLoss(network, gamma=0.99, n_steps=3, double=True, loss_function="smooth_l1")
target_updater = SoftUpdate(loss, tau=0.005)   # TorchRL's Polyak update of w⁻
optimizer = torch.optim.Adam(loss.parameters(), lr=3e-4)

# %%
# The loop
# --------
#
# TorchRL's :class:`~torchrl.collectors.Collector` steps the env with the policy in batches of 50 agent
# steps; each batch goes into the memory, and then the learner takes as many gradient steps as agent
# steps were collected (a replay ratio of 1). The greedy policy (no exploration) is evaluated every
# 4 000 env steps on a separate env, two episodes side by side.

eval_env = TransformedEnv(make_env("cartpole-balance", batch_size=[2], seed=1, action_repeat=2),
                          FactorizedActionDiscretizer(3))
# (the last argument silences TorchRL 0.15's warning that 0.16 will add an InitTracker to the env, which a
# feed-forward policy does not need)
collector = Collector(env, policy, frames_per_batch=50, total_frames=10_000,  # agent steps: 20k env steps
                      auto_register_policy_transforms=False)
agent_steps, evaluations, episode_returns = 0, [], []
for batch in collector:
    buffer.extend(batch)
    agent_steps += batch.numel()
    actor.step(batch.numel())
    finished = batch["next", "done"].reshape(-1)
    episode_returns += [(agent_steps * 2, r) for r in batch["next", "episode_reward"].reshape(-1)[finished].tolist()]
    if agent_steps >= 500:                      # learning starts once the memory holds 500 steps
        for _ in range(batch.numel()):
            sample = sample_slices(buffer)      # [51 slices, 5 steps]
            sample["update_mask"] = complete_returns_mask(sample["next", "done"], 3)
            out = loss(sample)
            optimizer.zero_grad()
            out["loss_td"].backward()
            torch.nn.utils.clip_grad_norm_(loss.parameters(), 10.0)
            optimizer.step()
            target_updater.step()
            buffer.update_tensordict_priority(sample.reshape(-1))  # the loss wrote td_error: new p_i
    if (agent_steps * 2) % 4_000 == 0:
        evaluations.append((agent_steps * 2, evaluate_policy(eval_env, policy).mean().item()))
collector.shutdown()
print("greedy return at", ", ".join(f"{steps} env steps: {ret:.0f}" for steps, ret in evaluations))

# %%
# Against a random policy over the same bins (the pole starts upright, so even random pushes earn
# something until it falls):

random_return = eval_env.rollout(500, break_when_any_done=False)["next", "reward"].sum(-2).mean().item()  # one episode each
print(f"random policy: {random_return:.0f}")

# %%
# The greedy return against env steps, with the training episodes' returns (which include ε's random
# actions):

fig, ax = plt.subplots(figsize=(6, 3.5))
ax.plot(*zip(*evaluations), "o-", label="greedy policy")
ax.plot(*zip(*episode_returns), ".", alpha=0.6, label="training episodes (ε-greedy)")
ax.axhline(random_return, color="grey", ls=":", label="random policy")
ax.set_xlabel("env steps")
ax.set_ylabel("return")
ax.set_title("DecQN-style deep Q-learning, cartpole-balance")
ax.legend()
plt.show()

# %%
# What the greedy policy does
# ---------------------------
#
# One frame of a greedy episode, 200 agent steps in (``python -m recipes dqn --video`` films a whole one):

from torchrl.envs.utils import ExplorationType, set_exploration_type  # noqa: E402

with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
    view = TransformedEnv(make_env("cartpole-balance", seed=3, action_repeat=2), FactorizedActionDiscretizer(3))
    view.rollout(200, policy)
    frame = view.base_env.render(height=240, width=320)
fig, ax = plt.subplots(figsize=(4, 3))
ax.imshow(frame)
ax.set_axis_off()
plt.show()

# %%
# How far this goes
# -----------------
#
# This page trains for 20k env steps so that the docs build quickly. The recipe's longer runs,
# with the same parts (``benchmarks/dqn_dm_control.py``, results on the :doc:`../deep_q` page, three
# seeds each): on cartpole-balance the greedy return first reaches 800 after 20k to 30k env steps and is
# 976 ± 2 at 100k, where SAC's published result is 984 at 500k and the linear agent of tutorial 7
# needed 500k steps to reach 919; cartpole-swingup reaches 800 after 60k to 100k env steps and 849 ± 6
# at 500k (SAC: 835); at 500k the agent is within 5% of SAC or above on four of the five benchmark
# tasks (walker-walk: 0.90). The same loss also takes Watkins's Q(λ) and Retrace targets over longer
# slices (``DeepQLoss(correction="retrace", lmbda=0.95)``, the off-policy corrections of tutorial 6 with
# a target network), and a joint head (:class:`~components.modules.MLPQ`) gives the lecture's DQN.
