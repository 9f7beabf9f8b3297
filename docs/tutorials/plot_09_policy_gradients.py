"""
Policy gradients: REINFORCE, baselines and actor-critic
=======================================================

Every method so far learned values and acted (ε-)greedily on them. Policy-gradient methods (lecture
note 004, "Policy gradients"; Sutton & Barto chapter 13) learn the policy itself, a distribution
:math:`\\pi(a \\mid s, \\theta)` with parameters :math:`\\theta`, and climb the expected return
:math:`J(\\theta)` along its gradient. This tutorial builds the gradient three ways on a task small
enough to know it exactly: sampled whole episodes (REINFORCE), the same with a baseline, and one-step
TD errors of a critic (actor-critic). The exact gradient, computed by a linear solve with the model, shows
which of the three are right on average and how far each single estimate strays.
"""

# %%
# A task where the best policy is stochastic
# ------------------------------------------
#
# The short corridor (Example 13.1) has three states and a goal, reward −1 per step. "right" moves right
# and "left" moves left, except in the second state, where they are switched. The agent cannot tell the
# states apart: it sees one constant feature, so whatever it does, it does in every state. A greedy
# policy is then stuck: always-right bounces forever between the second state and the first, always-left
# never leaves the first state. A policy that goes right with probability :math:`p` escapes, and its value
# from the start has a closed form,
#
# .. math::
#
#    v(p) = \frac{2p - 4}{p (1 - p)}, \qquad p^* = 2 - \sqrt 2 \approx 0.586, \qquad v(p^*) \approx -11.66.
#
# The kit computes :math:`J(\theta) = \sum_s d_0(s)\, v_\pi(s)` of any policy on a finite MDP by one linear
# solve of the Bellman equations with the model (:func:`~components.planning.policy_objective`); here it
# agrees with the closed form:

import matplotlib.pyplot as plt
import torch

from components.envs import make_env
from components.planning import (SHORT_CORRIDOR_OPTIMAL_P, SHORT_CORRIDOR_OPTIMAL_VALUE, exact_policy_gradient,
                                  policy_objective, short_corridor_start_value)

model = make_env("short-corridor").model
p = torch.linspace(0.02, 0.98, 97, dtype=torch.float64)
probabilities = torch.stack([1 - p, p], -1)[:, None, :].expand(-1, model.n_states, -1)  # [policies, S, A]
solved = policy_objective(model, probabilities)
print("largest gap to the closed form:", f"{(solved - short_corridor_start_value(p)).abs().max():.1e}")

fig, ax = plt.subplots(figsize=(5.5, 3.2))
ax.plot(p, solved, label="J(θ) by a linear solve")
ax.axvline(SHORT_CORRIDOR_OPTIMAL_P, color="grey", ls=":")
ax.axhline(SHORT_CORRIDOR_OPTIMAL_VALUE, color="grey", ls=":", label=f"v* = {SHORT_CORRIDOR_OPTIMAL_VALUE:.2f}")
ax.set(xlabel="probability of right, p", ylabel="value of the start state", ylim=(-100, 0))
ax.legend()
fig.tight_layout()

# %%
# The policy and the theorem
# --------------------------
#
# The book parameterises the policy by a soft-max over action preferences :math:`h(s, a, \theta)`
# (eq. 13.2); with one constant feature there is one preference per action, and
# :math:`p = \mathrm{softmax}(\theta)_\text{right}`. :func:`~components.modules.softmax_linear_policy` over
# a single feature that is always 1 is exactly that policy, a TorchRL ``ProbabilisticActor`` that writes
# ``action`` and ``action_log_prob``. The policy-gradient theorem (eq. 13.5) writes the gradient of
# :math:`J` without the gradient of the state distribution,
#
# .. math::
#
#    \nabla J(\theta) \propto \sum_s \mu(s) \sum_a q_\pi(s, a)\, \nabla \pi(a \mid s, \theta)
#    = \mathbb{E}_\pi\big[\, G_t\, \nabla \ln \pi(A_t \mid S_t, \theta) \big],
#
# and since the linear solve is differentiable, ``torch.autograd`` gives the left-hand side exactly
# (:func:`~components.planning.exact_policy_gradient`). At :math:`p = 0.2` the gradient points towards more
# "right", and its two components are opposite (raising one preference is lowering the other):

from tensordict.nn import TensorDictModule, TensorDictSequential

from components.modules import policy_head, softmax_linear_policy

P_RIGHT = 0.2
theta = torch.tensor([0.0, torch.logit(torch.tensor(P_RIGHT)).item()], dtype=torch.float64)  # [left, right]
J, exact = exact_policy_gradient(model, lambda t: torch.softmax(t, -1).expand(model.n_states, -1), theta)
print(f"J = {J:.3f} (closed form {short_corridor_start_value(P_RIGHT):.3f}); ∇J = {exact.tolist()}")

# %%
# REINFORCE
# ---------
#
# Replacing the expectation by one sampled episode gives REINFORCE (§13.3, lecture 004 "REINFORCE"): the
# return-to-go :math:`G_t` ("reward-to-go") times the gradient of the log-probability of the action taken.
# The kit writes it as a loss whose gradient is the box's update, so one SGD step is the book's step:
#
# .. list-table::
#    :header-rows: 1
#
#    * - REINFORCE (S&B §13.3, §13.4)
#      - the kit
#    * - generate an episode following :math:`\pi(\cdot \mid \cdot, \theta)`
#      - :func:`~components.loops.play_episodes` (one per run)
#    * - :math:`G \leftarrow \sum_{k=t+1}^{T} \gamma^{k-t-1} R_k`
#      - :func:`~components.functional.discounted_returns`
#    * - :math:`\delta \leftarrow G - \hat v(S_t, \mathbf w)` (with a baseline)
#      - ``PolicyGradientLoss(actor, critic)``: ``advantage``
#    * - :math:`\mathbf w \leftarrow \mathbf w + \alpha^w \delta \nabla \hat v(S_t, \mathbf w)`
#      - ``loss_value`` :math:`= \tfrac12 (G - \hat v)^2`, SGD with lr :math:`\alpha^w`
#    * - :math:`\theta \leftarrow \theta + \alpha^\theta \gamma^t \delta \nabla \ln \pi(A_t \mid S_t, \theta)`
#      - ``loss_actor`` :math:`= -\gamma^t \delta \ln \pi(A_t \mid S_t, \theta)`, SGD with lr :math:`\alpha^\theta`
#
# Because independent runs are a batch dimension and the loss sums over runs, a batch of runs that all
# share the same :math:`\theta` gives one REINFORCE estimate per run in one backward pass: the gradient of
# each run's own copy of :math:`\theta`.

from components.loops import play_episodes
from components.modules import VTable
from components.objectives import PolicyGradientLoss

RUNS = 4000
torch.manual_seed(0)
env = make_env("short-corridor", batch_size=[RUNS], seed=0)
constant = TensorDictModule(lambda observation: torch.ones(*observation.shape, 1), in_keys=["observation"],
                            out_keys=["features"])
actor = softmax_linear_policy(1, 2, batch_shape=[RUNS], init=theta.float().expand(RUNS, 1, 2).clone(),
                              features=constant)
trajectory, mask = play_episodes(env, actor, max_steps=2000)
print(f"{RUNS} episodes of {mask.sum(-1).float().mean():.1f} steps on average (the longest {mask.sum(-1).max()})")


def estimates(loss) -> torch.Tensor:
    """One gradient estimate per run: ∂/∂θ_right of −loss_actor (the ascent direction), ``[runs]``."""
    weight = policy_head(actor).weight
    weight.grad = None
    loss(trajectory.clone())["loss_actor"].backward()
    return -weight.grad[:, 0, 1].double()


reinforce = estimates(PolicyGradientLoss(actor, gamma=1.0))

# %%
# With a baseline
# ---------------
#
# Any baseline :math:`b(s)` that does not depend on the action leaves the expectation unchanged, since
# :math:`\sum_a b(s) \nabla \pi(a \mid s) = b(s) \nabla 1 = 0` (§13.4), but it can shrink the spread. The
# agent's critic sees what the actor sees, one constant feature, so its best value is a single number:
# here the exact :math:`v(p)`, held fixed, as a one-state :class:`~components.modules.VTable`.

state_zero = TensorDictModule(lambda observation: torch.zeros_like(observation), in_keys=["observation"],
                              out_keys=["feature"])
critic = TensorDictSequential(state_zero, VTable(1, batch_shape=[RUNS], init=short_corridor_start_value(P_RIGHT),
                                                 observation_key="feature"))
with_baseline = estimates(PolicyGradientLoss(actor, critic, gamma=1.0))

# %%
# Actor-critic: one step instead of the whole return
# --------------------------------------------------
#
# Actor-critic methods (§13.5; lecture 004 "Actor-critic") replace the return by the one-step TD target
# of a critic, :math:`\delta_t = R_{t+1} + \gamma \hat v(S_{t+1}) - \hat v(S_t)`, and weigh
# :math:`\nabla \ln \pi(A_t \mid S_t)` by it (:class:`~components.objectives.ActorCriticLoss`). With the
# exact :math:`v_\pi` as the critic, :math:`\mathbb E[\delta_t \mid S_t, A_t] = q_\pi(S_t, A_t) - v_\pi(S_t)`,
# the advantage, so the estimate is still unbiased; a learned critic trades some bias for less spread.
# Here the critic may see the true state (only the actor is blind), so it holds the exact
# :math:`v_\pi(s)` of all four states (:func:`~components.planning.policy_state_values`):

from components.objectives import ActorCriticLoss
from components.planning import policy_state_values

v_pi = policy_state_values(model, torch.softmax(theta, -1).expand(model.n_states, -1)).float()
print("v_π =", [round(v, 2) for v in v_pi.tolist()])
exact_critic = VTable(model.n_states, batch_shape=[RUNS], init=v_pi.expand(RUNS, -1).clone())
actor_critic = estimates(ActorCriticLoss(actor, exact_critic, gamma=1.0))

# %%
# How far the estimates stray
# ---------------------------
#
# Each estimate is one episode's. Their mean must be the exact gradient within its standard error
# (``tests/test_policy_gradient_estimators.py`` asserts it on this task and on a random MDP), and the
# spread around it is what a step size has to live with: the larger the spread, the smaller the step
# size that still makes progress on average.

import math

fig, ax = plt.subplots(figsize=(6, 3.4))
for name, sample in (("REINFORCE", reinforce), ("with a baseline", with_baseline),
                     ("actor-critic", actor_critic)):
    mean, sd = sample.mean().item(), sample.std().item()
    print(f"{name:>16}: mean {mean:7.3f} ± {sd / math.sqrt(RUNS):.3f} (s.e.), standard deviation {sd:6.2f}")
    ax.hist(sample.clamp(-60, 60), bins=120, range=(-60, 60), histtype="step", density=True,
            label=f"{name}: sd {sd:.1f}")
print(f"{'exact ∇J':>16}: {exact[1].item():7.3f}")
ax.axvline(exact[1].item(), color="black", lw=1, label=f"exact ∂J/∂θ_right = {exact[1].item():.2f}")
ax.set(xlabel="one episode's estimate of ∂J/∂θ_right (clipped to ±60)", ylabel="density", yscale="log")
ax.legend(fontsize=8)
fig.tight_layout()

# %%
# The book's figures
# ------------------
#
# ``python -m recipes reinforce`` learns on the short corridor with the book's step sizes, all in one batch
# of runs: each run's step size is a weight on its loss, and SGD at learning rate 1 then makes every run's
# update its own (the kit's convention for tabular step sizes). Two details of the book's figures matter,
# as their widely used reference code shows: the policy starts at :math:`\theta = (-1.47, 1.47)`, so
# :math:`\pi(\text{right}) \approx 0.05` and the first episodes return about −82; and the smaller of the
# two probabilities is floored at 0.05 (:class:`~components.modules.PreferenceFloor`). Figure 13.1 hardly
# needs the floor; Figure 13.2's large actor step size :math:`\alpha^\theta = 2^{-9}` does: without it, a
# few early episodes of about −80 at every step throw some runs to a deterministic policy that never
# leaves the corridor. At full size (``--preset book``, 100 runs of 1000 episodes) the last 100 episodes
# return −11.89 ± 0.08, −12.33 ± 0.10 and −15.00 ± 0.15 for :math:`\alpha = 2^{-12}, 2^{-13}, 2^{-14}`
# against :math:`v^* = -11.66`. A smaller run of Figure 13.2 (``--preset book-baseline`` is the full one):

import contextlib
import csv
import io
import tempfile

from recipes import run_recipe

out = tempfile.mkdtemp()
with contextlib.redirect_stdout(io.StringIO()):
    summary = run_recipe("reinforce", ["--baseline", "--runs", "10", "--episodes", "200", "--no-progress",
                                       "--out", f"{out}/baseline"])
with open(f"{out}/baseline/metrics.csv") as f:
    rows = list(csv.DictReader(f))
curves = [key for key in rows[0] if key.startswith("return_") and not key.endswith("_se")]
fig, ax = plt.subplots(figsize=(5.5, 3.2))
for key in curves:
    episodes = [int(row["episode"]) for row in rows]
    mean = torch.tensor([float(row[key]) for row in rows])
    se = torch.tensor([float(row[key + "_se"]) for row in rows])
    ax.plot(episodes, mean, label=key.removeprefix("return_").replace("_", " "))
    ax.fill_between(episodes, mean - 2 * se, mean + 2 * se, alpha=0.2)
ax.axhline(SHORT_CORRIDOR_OPTIMAL_VALUE, color="grey", ls=":", label="v*")
ax.set(xlabel="episode", ylabel="total reward of the episode", ylim=(-100, 0),
       title="REINFORCE with and without a baseline (10 runs)")
ax.legend(fontsize=8)
fig.tight_layout()
for key, value in summary.items():
    if key.startswith("mean_return_") and not key.endswith("_se"):
        print(f"{key.removeprefix('mean_return_'):>24}: mean return over the 200 episodes {value:.2f}")

# %%
# With the baseline the actor's step size is 16 times REINFORCE's, and the runs come close to
# :math:`v^*` within the first hundred episodes (at full size the mean over all 1000 episodes is −12.77
# against REINFORCE's −19.57): the smaller spread of the estimates, measured above, is what allows the
# larger step.

# %%
# Actor-critic with eligibility traces
# ------------------------------------
#
# The one-step update credits only the last action with each TD error. With eligibility traces (§13.6)
# the actor and the critic each keep a trace of their recent gradients and every TD error moves along it:
#
# .. list-table::
#    :header-rows: 1
#
#    * - actor-critic with eligibility traces (S&B §13.6)
#      - the kit (:class:`~components.objectives.ActorCriticTraces`)
#    * - :math:`\delta \leftarrow R + \gamma \hat v(S', \mathbf w) - \hat v(S, \mathbf w)`
#      - ``ActorCriticLoss``'s ``advantage`` (the same δ)
#    * - :math:`\mathbf z^w \leftarrow \gamma \lambda^w \mathbf z^w + \nabla \hat v(S, \mathbf w)`
#      - an ``EligibilityTraceUpdater`` over the critic
#    * - :math:`\mathbf z^\theta \leftarrow \gamma \lambda^\theta \mathbf z^\theta + I \nabla \ln \pi(A \mid S, \theta)`
#      - an ``EligibilityTraceUpdater`` over the actor, its estimate :math:`I \ln \pi(A \mid S, \theta)`
#    * - :math:`\mathbf w \leftarrow \mathbf w + \alpha^w \delta \mathbf z^w`, :math:`\theta \leftarrow \theta + \alpha^\theta \delta \mathbf z^\theta`
#      - their ``apply(δ)``
#    * - :math:`I \leftarrow \gamma I`
#      - ``step_count`` of the online loop: :math:`I = \gamma^t`
#
# These are the same trace updaters that SARSA(λ) uses, one per parameter set, and with
# :math:`\lambda^w = \lambda^\theta = 0` they give the one-step numbers (tested). On the 4x3 grid world of
# lecture 001 (slippery moves, exits worth +1 and −1, −0.04 per step) a tabular softmax actor and a
# tabular critic learn online (:func:`~components.loops.run_online_actor_critic`). Because the model is
# known, the curve below is not a noisy sample of returns but the exact value :math:`J(\theta)` of each
# run's current policy, computed by a linear solve whenever the slowest run finishes an episode:

from components.loops import run_online_actor_critic
from components.modules import softmax_table_policy
from components.objectives import ActorCriticTraces
from components.planning import value_iteration

grid = make_env("gridworld-4x3").model
optimum = (grid.initial * value_iteration(grid).values).sum().item()
GRID_RUNS, GRID_EPISODES, ALPHA = 50, 150, 0.2
exact_curves = {}
for lmbda in (0.0, 0.9):
    torch.manual_seed(1)
    grid_env = make_env("gridworld-4x3", batch_size=[GRID_RUNS], seed=1)
    grid_actor = softmax_table_policy(grid.n_states, grid.n_actions, [GRID_RUNS])
    grid_critic = VTable(grid.n_states, batch_shape=[GRID_RUNS])
    updater = ActorCriticTraces(grid_actor, grid_critic, gamma=grid.gamma, lmbda_actor=lmbda, lmbda_critic=lmbda,
                                alpha_actor=ALPHA, alpha_critic=ALPHA)
    values_by_episode = {}

    def record(stats, actor=grid_actor, values=values_by_episode):
        """J(θ) of every run's policy, the first time the slowest run has finished k episodes."""
        k = int(stats.finished.min())
        if k not in values:
            values[k] = policy_objective(grid, torch.softmax(policy_head(actor).table.detach().double(), -1))

    run_online_actor_critic(grid_env, grid_actor, updater, episodes=GRID_EPISODES, on_episode_end=record)
    episodes = sorted(values_by_episode)
    exact_curves[f"λ = {lmbda:g}"] = (episodes, torch.stack([values_by_episode[k] for k in episodes], -1))

fig, ax = plt.subplots(figsize=(5.5, 3.2))
for label, (episodes, values) in exact_curves.items():
    mean, se = values.mean(0), values.std(0) / math.sqrt(GRID_RUNS)
    ax.plot(episodes, mean, label=label)
    ax.fill_between(episodes, mean - 2 * se, mean + 2 * se, alpha=0.25)
    print(f"{label}: J after {episodes[15]} episodes {mean[15]:.3f}, after {episodes[-1]} {mean[-1]:.3f} "
          f"(optimum {optimum:.3f})")
ax.axhline(optimum, color="grey", ls=":", label=f"optimal value {optimum:.3f}")
ax.set(xlabel="episodes (of the slowest run)", ylabel="exact J(θ) of the current policy",
       title=f"actor-critic on the 4x3 grid, α^θ = α^w = {ALPHA}")
ax.legend(fontsize=8)
fig.tight_layout()

# %%
# With the same step sizes the traces learn faster at first: each TD error reaches the recent actions
# too. Later the one-step learner ends higher. A trace makes each update larger (its weight sums to up to
# :math:`1/(1 - \gamma\lambda)` gradients), so λ and the step sizes have to be chosen together, as they
# did for SARSA(λ). The recipe ``python -m recipes actor_critic --lmbda 0.9`` runs the same learner on
# other tasks.
#
# A network trained with Adam cannot take the traces' SGD steps. It uses their forward view instead: after
# each whole episode, the λ-return :math:`G^\lambda_t` is the critic's target and
# :math:`G^\lambda_t - \hat v(S_t)` (the generalized advantage estimate) weighs the actor's
# :math:`\nabla \ln \pi`. That is ``ActorCriticLoss(actor, critic, gamma=..., lmbda=λ)`` with
# :func:`~components.loops.run_episodic_policy_gradient`; λ = 1 is REINFORCE with a baseline again.
# ``python -m recipes actor_critic --task CartPole-v1 --lmbda 0.95`` trains it on CartPole and draws the
# learned action probabilities at the states of each run's greedy episode (a network has no table to print).
