"""
Learning from an expert: behaviour cloning and DAgger
=====================================================

Every method so far learned from rewards. Lecture note 004 opens with a different teacher: an expert who
shows what to do. Imitation learning collects the expert's demonstrations, states and the actions taken in
them, :math:`s_0, a_0, s_1, a_1, \\ldots`, and learns a policy :math:`\\pi_\\theta(a \\mid s)` from them by
regression, with no reward at all. This tutorial builds the two methods of the lecture from
:mod:`components.imitation` on a finite task, where every learner's value can be computed exactly:
behaviour cloning, which is plain supervised learning and drifts, and DAgger (Ross, Gordon & Bagnell, 2011),
which changes the data so that it does not. It ends with the experiment that tells them apart: how the
loss against the expert grows with the length of the task, and then the same comparison on dm-control, with
small neural students of a trained DQN agent.
"""

# %%
# A road with a verge that drifts
# -------------------------------
#
# The drift corridor (:mod:`components.envs.drift_corridor`) is a car that drives :math:`T` steps along a
# road. Across the road it sits at an offset :math:`x`: 0 on the road, 1 or 2 on the verge, 3 in the ditch,
# where it stays. On the road ``straight`` keeps it there and either steering action throws it onto the
# verge; on the verge only ``steer back`` brings it one lane back, anything else lets the camber push it
# further out. Every step that ends on the road pays +1, so the expert, which never leaves the road, earns
# :math:`J = T`.
#
# The expert here is the optimal policy from value iteration (:func:`~components.planning.value_iteration`),
# wrapped as a :class:`~components.imitation.TabularExpert`: a TensorDict module that reads ``observation``
# and writes ``action``, like any policy. Its demonstrations are collected by running it
# (:func:`~components.imitation.collect_demonstrations`) into a
# :class:`~components.imitation.Demonstrations`, a TorchRL replay buffer of labelled states that counts the
# expert's labels. Ten independent runs are one batch: ten env copies, later ten learners.

import matplotlib.pyplot as plt
import torch

from components.envs import FiniteMDP
from components.envs.drift_corridor import DRIFT_CORRIDOR_ACTIONS, drift_corridor_model, drift_corridor_offsets
from components.imitation import TabularExpert, collect_demonstrations
from components.planning import value_iteration

T, DEPTH, RUNS = 16, 3, 10
model = drift_corridor_model(T, DEPTH)
offsets = drift_corridor_offsets(T, DEPTH)  # what a driver sees in each state: the offset, not the time
expert = TabularExpert(value_iteration(model).policy, model.n_actions, name="value-iteration expert")

env = FiniteMDP(model, [RUNS], seed=0, name="drift-corridor")
demonstrations = collect_demonstrations(env, expert, steps=4 * T)  # 4 expert episodes per run
seen = offsets[demonstrations.data["observation"]]
print(f"{demonstrations.labels} expert labels per run; offsets they show:", torch.bincount(seen.flatten(),
                                                                                          minlength=DEPTH + 1).tolist())

# %%
# The expert never leaves the road, so its demonstrations show only offset 0, labelled ``straight``. What
# happens on the verge is nowhere in the data.
#
# Behaviour cloning: supervised learning of the labels
# ----------------------------------------------------
#
# For discrete actions the regression of the lecture is maximum likelihood of the expert's labels
# :math:`a^*_i`, the cross-entropy
#
# .. math::
#
#    L(\theta) = -\frac{1}{N} \sum_{i=1}^{N} \ln \pi_\theta(a^*_i \mid s_i),
#
# :class:`~components.imitation.BehaviourCloningLoss`, fitted by full-batch Adam steps in
# :func:`~components.imitation.fit_behaviour_cloning`. The learner is a softmax table over the offset
# (:func:`~components.imitation.softmax_table_learner`), one table per run. A learner that has converged on
# its data makes no mistakes where it was trained; real ones do, so this one is given an explicit per-step
# error :math:`\varepsilon`: with probability :math:`\varepsilon` it takes a uniformly random action (Ross &
# Bagnell's learner that errs with probability :math:`\varepsilon` on the expert's states). Its return is
# then computed exactly, :math:`J = \sum_s d_0(s)\, v_\pi(s)` by one linear solve with the model
# (:func:`~components.imitation.exact_policy_value`): no episodes are sampled to score it.

from components.imitation import exact_policy_value, fit_behaviour_cloning, softmax_table_learner
from components.modules import policy_probabilities
from tensordict import TensorDict

ERROR = 0.03


def learner():
    return softmax_table_learner(DEPTH + 1, model.n_actions, [RUNS], error=ERROR, observation_map=offsets)


bc = learner()
fit_behaviour_cloning(bc, demonstrations, steps=300, lr=0.1)
lane_states = torch.arange(DEPTH + 1).expand(RUNS, -1)  # the states at t = 0 show offsets 0..3
probabilities = policy_probabilities(bc, TensorDict(observation=lane_states, batch_size=lane_states.shape))[0]
for x, row in enumerate(probabilities.tolist()):
    print(f"offset {x}: " + ", ".join(f"{a} {p:.2f}" for a, p in zip(DRIFT_CORRIDOR_ACTIONS, row)))
bc_value = exact_policy_value(model, bc, [RUNS])
print(f"J(expert) = {T}, J(behaviour cloning) = {bc_value.mean():.3f}")

# %%
# On the road the clone drives straight with probability :math:`1 - 2\varepsilon/3`. On the verge it was
# never shown anything, so its table is still uniform there: two of its three actions push it further
# out. This is the lecture's drift: small mistakes accumulate and carry the learner away from the
# states it was trained on.
# The data come from the expert's state distribution, the test from the learner's own, and the two differ
# exactly where it matters. A mistake at step :math:`t` leaves the learner off the road, in untrained
# states, for up to the :math:`T - t` steps that remain, so over a horizon :math:`T` the expected loss can
# grow as
#
# .. math::
#
#    J(\pi^*) - J(\hat\pi) \le \varepsilon\, T^2 \qquad \text{(Ross \& Bagnell, 2010, Theorem 2.1)}.
#
# More demonstrations of the same kind do not help: the expert keeps showing the road.
#
# DAgger: label the states the learner visits
# -------------------------------------------
#
# The lecture's fix is to change the data set. DAgger (dataset aggregation; Ross, Gordon & Bagnell, 2011,
# Algorithm 3.1) runs the current learner, mixed with the expert with weight :math:`\beta_i`
# (:class:`~components.imitation.MixturePolicy`), asks the expert to label every state it visits, adds
# those pairs to the data set and refits on all of it:
#
# .. math::
#
#    \pi_i = \beta_i \pi^* + (1 - \beta_i)\hat\pi_i, \qquad
#    \mathcal D \leftarrow \mathcal D \cup \{(s, \pi^*(s)) : s \text{ visited by } \pi_i\}, \qquad
#    \hat\pi_{i+1} = \text{fit on } \mathcal D.
#
# With :math:`\beta_1 = 1` and then 0 (``beta="first"``, the paper's choice) the first round is behaviour
# cloning's data; from the second round on the learner drives, and where it errs onto the verge the expert
# says "steer back". :func:`~components.imitation.run_dagger` runs the rounds and records each one; the
# label budget is counted the same way as for behaviour cloning, one label per visited state.

from components.imitation import run_dagger

env = FiniteMDP(model, [RUNS], seed=0, name="drift-corridor")
records, aggregated = run_dagger(env, expert, learner(), rounds=4, steps_per_round=T, beta="first",
                                 fit_steps=300, lr=0.1, seed=0,
                                 evaluate=lambda actor: exact_policy_value(model, actor, [RUNS]))
for record in records:
    print(f"round {record.round}: β = {record.beta:.0f}, {record.labels} labels per run, "
          f"J = {record.value.mean():.3f}")
shown = torch.bincount(offsets[aggregated.data["observation"]].flatten(), minlength=DEPTH + 1)
print("offsets in DAgger's data set:", shown.tolist())

# %%
# DAgger's data set now holds verge states, labelled ``steer back``, because its learner went there. One
# mistake then costs about one step off the road instead of the rest of the episode, and the loss grows only
# linearly, as :math:`u\,\varepsilon\, T` with :math:`u` what one mistake costs (Ross, Gordon & Bagnell,
# 2011, §3). The learning curves below put both methods on the same axis, the expert labels per run, with
# the expert's and a uniformly random policy's exact values as references
# (:func:`~components.imitation.compare_imitation` does both methods at equal budgets: behaviour cloning
# fitted from scratch on the first labels of the expert's trajectories, DAgger after each round).

from components.imitation import compare_imitation

curves = compare_imitation(model, n_runs=RUNS, error=ERROR, rounds=4, steps_per_round=T, fit_steps=300, lr=0.1,
                           seed=0, observation_map=offsets, n_observations=DEPTH + 1, name="drift-corridor")
fig, ax = plt.subplots(figsize=(5.8, 3.4))
ax.plot(curves.labels, [float(v.mean()) for v in curves.bc_value], "o-", label="behaviour cloning")
ax.plot(curves.labels, [float(v.mean()) for v in curves.dagger_value], "o-", label="DAgger")
ax.axhline(curves.expert_value, color="k", ls="--", lw=1, label="expert")
ax.axhline(curves.random_value, color="0.5", ls=":", lw=1, label="uniformly random")
ax.set(xlabel="expert labels per run", ylabel="exact J (mean over runs)", title=f"drift corridor, T = {T}")
ax.legend()
fig.tight_layout()

# %%
# The covariate shift, measured
# -----------------------------
#
# The two bounds differ in their power of :math:`T`, so the experiment is to vary the horizon.
# :func:`~components.imitation.covariate_shift_experiment` does, for each :math:`T`, what the cells above
# did: the optimal expert, learners with the same :math:`\varepsilon`, the same number of expert labels
# for both methods (rounds × episodes per round × :math:`T`), and the exact gap
# :math:`J(\pi^*) - J(\hat\pi)` averaged over the runs. On log-log axes a power law is a straight line, and
# :func:`~components.imitation.loglog_slope` fits its exponent. The budget here is small (3 rounds of 5
# episodes, 5 runs) to keep this page quick; ``python -m recipes imitation`` runs the same experiment with
# 4 rounds of 10 episodes and 10 runs and writes the figure and the numbers.

from components.imitation import covariate_shift_experiment, loglog_slope

horizons = [5, 10, 20, 40]
shift = covariate_shift_experiment(horizons, error=ERROR, rounds=3, episodes_per_round=5, n_runs=5,
                                   fit_steps=200, lr=0.1, seed=0)
for row in shift.table():
    print(f"T = {row['horizon']:>2}: {row['labels']:>4} labels, gap BC {row['bc_gap']:.3f}, "
          f"DAgger {row['dagger_gap']:.3f}")
slopes = {name: loglog_slope(horizons, gaps) for name, gaps in (("BC", shift.bc_gap), ("DAgger", shift.dagger_gap))}

fig, ax = plt.subplots(figsize=(5.8, 4.0))
ax.plot(horizons, shift.bc_gap, "o-", label=f"behaviour cloning, slope {slopes['BC']:.2f}")
ax.plot(horizons, shift.dagger_gap, "o-", label=f"DAgger, slope {slopes['DAgger']:.2f}")
base = min(shift.bc_gap[0], shift.dagger_gap[0])
ax.plot(horizons, [base * t / horizons[0] for t in horizons], color="0.6", ls="--", lw=1, label="∝ T")
ax.plot(horizons, [base * (t / horizons[0]) ** 2 for t in horizons], color="0.6", ls=":", lw=1, label="∝ T²")
ax.set_xscale("log")
ax.set_yscale("log")
ax.set_xticks(horizons, [str(t) for t in horizons])
ax.set_xticks([], minor=True)
ax.set(xlabel="horizon T", ylabel="gap J(expert) − J(learner)", title=f"equal label budgets, ε = {ERROR}")
ax.legend()
fig.tight_layout()

# %%
# Behaviour cloning's gap grows nearly with :math:`T^2`, DAgger's nearly with :math:`T`. Neither slope is
# exactly the bound's: at small :math:`T` the step of the mistake itself, a linear term, is a large part of
# behaviour cloning's gap, and once :math:`\varepsilon T` approaches 1 its gap bends towards :math:`T`, since
# a learner cannot lose more than the whole return.
#
# The same story on dm-control
# ----------------------------
#
# Without a model there are no exact values, and the expert is no planner: it is a trained agent. A run of
# the ``dqn`` recipe (``python -m recipes dqn --task cartpole-swingup --frames 100000``, about 7 minutes here,
# greedy return 808) is loaded from its folder as a :class:`~components.imitation.CheckpointExpert`: the
# Q-network's weights only, acting greedily, :math:`a^*(s) = \arg\max_a Q(s, a; w)`. Its decoupled head
# picks one of three bins per action dimension; ``joint_actions=True`` writes them as one index over every
# combination, so that a student can be a single softmax. ``expert.make_env`` builds the env the expert acts
# in (the task, its action repeat of 2, its action set). A run of ``ppo``, ``a2c`` or ``trpo`` loads the same
# way; its expert's action is the policy's mean action, a float vector, and its students are tanh-Gaussian,
# fitted by the same loss (the log-density of the expert's action) or by the squared error of their mean
# action (``objective="mean_squared_error"``).
#
# :func:`~components.imitation.compare_imitation_with_expert` then runs what the cells above ran, with a
# 64-64 MLP per run instead of a table (:func:`~components.modules.mlp_categorical_policy` with
# ``runs=10``: ten independent networks in one batch). A budget is counted in expert episodes of 500 agent
# steps; behaviour cloning is fitted on the first 1, 2, ... 5 of the expert's own episodes, DAgger plays one
# episode per round (the first driven by the expert, the next ones by the learner, every state labelled by
# the expert). Each student is scored by its mean greedy return over 5 episodes that start from the same
# states for every student. It takes about 7 minutes, so this page shows the code and the result instead of
# running them (``benchmarks/imitation_dm_control.py`` does, or ``python -m recipes imitation --expert
# <folder> --rounds 5 --episodes-per-round 1 --no-covariate-shift``):
#
# .. code-block:: python
#
#    from components.imitation import CheckpointExpert, compare_imitation_with_expert
#
#    expert = CheckpointExpert("runs/dqn/cartpole-swingup-seed0", joint_actions=True)
#    result = compare_imitation_with_expert(expert, n_runs=10, rounds=5, episodes_per_round=1)
#
# .. image:: /images/imitation_cartpole_swingup.png
#    :alt: greedy return of behaviour cloning and DAgger against the expert's labels on cartpole-swingup
#
# Measured (docs/benchmarks.rst has both seeds of the comparison): the expert scores 821 on the evaluation
# states and a random policy 77. From one expert episode the students reach 471 (seed 0) and 612 (seed 1), the
# same for both methods: DAgger's first round is behaviour cloning's data. After five episodes behaviour
# cloning's students reach 739 and 769, DAgger's 812 and 785. But after two, DAgger is behind (528 and 447,
# against 580 and 617): its second round is played by a student that often loses the pole, and the expert's
# labels of those states (recoveries, from far off its path) make a dataset that a small network fits less well
# on the path itself, for a round or two. The drift is real but milder than on the corridor: with the full state
# observed, an MLP that learned the expert's path acts sensibly in states near it, so behaviour cloning's
# mistakes do not all lead where it knows nothing.
#
# With a PPO expert (greedy 865) and tanh-Gaussian students the lecture's picture is plain: from DAgger's third
# round on every student drives as the expert does (865), while behaviour cloning's stay between 735 and 813
# after three to five episodes, on both seeds of the comparison.
#
# What the lecture adds, and this page does not show: DAgger needs an expert that can be asked about any
# state, which is easy for a planner and hard for a human driver ("humans are probably not very good at
# collecting correction data in this manner"); the other ways to address drift it lists (noise injected
# during demonstration, deliberate mistakes, side cameras) are all ways of putting off-path states into the
# data set, which is what DAgger does systematically.
