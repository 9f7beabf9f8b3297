"""
Learning about one policy while following another
=================================================

Every method so far learned about the policy it followed. *Off-policy* learning separates the two
(lecture note 000, "Off-Policy Learning"; note 004, "On-Policy and Off-Policy Learning"; Sutton & Barto
§5.5-5.7, §7.3, §12.9-12.10): a **behaviour policy** μ chooses the actions, and the values learned are
those of a **target policy** π. That is what lets an agent learn from a human's games or from the
experience of its own earlier policies, learn about the greedy policy while it explores, or about many
policies from one stream of experience.

The lecture gives two mechanisms. **Importance sampling** reweights what μ did by how likely π was to do
the same. **Bootstrapping from π's own values** (Q-learning, Expected SARSA) needs no weight for the
step it looks ahead. This page shows the price of the first -- variance -- and the ways to tame it:
weighted importance sampling for Monte-Carlo, and trace-cutting corrections (tree backup, Retrace,
Watkins's Q(λ)) for multi-step TD.
"""

# %%
# Importance sampling
# -------------------
#
# An expectation under π can be computed from samples of μ: for any quantity :math:`X` of an action,
#
# .. math::
#
#    \mathbb{E}_{A\sim\pi}[X(A)] = \sum_a \pi(a) X(a) = \sum_a \mu(a) \frac{\pi(a)}{\mu(a)} X(a)
#    = \mathbb{E}_{A\sim\mu}\left[\rho\, X(A)\right], \qquad \rho = \frac{\pi(A)}{\mu(A)} .
#
# This needs **coverage**: wherever π can act, μ must be able to act too (μ(a) > 0 where π(a) > 0),
# or that part of π's expectation is never sampled. The kit stores the behaviour probability with every
# transition -- the ε-greedy actor writes ``action_log_prob`` = log μ(A|S) -- and computes ratios in
# log space, where products over long episodes neither overflow nor underflow. A violation of
# coverage is reported, never divided by:

import math

import matplotlib.pyplot as plt
import torch

from components.functional import importance_ratios, log_importance_ratios

target_log_probs = torch.tensor([0.0, math.log(0.5), float("-inf")])   # π: sure, 50/50, never
behaviour_log_probs = torch.tensor([math.log(0.5)] * 3)                # μ: uniform over 2 actions
print("ρ =", importance_ratios(target_log_probs, behaviour_log_probs).tolist())
try:
    log_importance_ratios(torch.tensor([math.log(0.5)]), torch.tensor([float("-inf")]))
except ValueError as error:
    print("ValueError:", str(error)[:110], "...")

# %%
# Off-policy Monte-Carlo: ratios along the whole episode
# ------------------------------------------------------
#
# A Monte-Carlo return depends on every action until the episode ends, so its weight is the product of
# the ratios of all of them (lecture note 000, "Importance Sampling for Off-Policy Monte-Carlo"):
#
# .. math::
#
#    G_t^{\pi/\mu} = \frac{\pi(A_t|S_t)}{\mu(A_t|S_t)}\frac{\pi(A_{t+1}|S_{t+1})}{\mu(A_{t+1}|S_{t+1})}
#    \cdots \frac{\pi(A_{T-1}|S_{T-1})}{\mu(A_{T-1}|S_{T-1})}\, G_t .
#
# The book's Example 5.4 makes this concrete. In blackjack, the target policy sticks on 20 or 21 and
# hits otherwise; the behaviour policy hits or sticks at random. We want the value of one state --
# player sum 13 with a usable ace, dealer showing 2 -- so every episode starts there. Its exact value
# under π comes from policy evaluation on the model:

from tensordict.nn import TensorDictSequential

from components.data.episodes import collect_episodes
from components.envs import FiniteMDP, blackjack_state, make_env, stick_from_policy
from components.functional import discounted_returns, log_cumulative_ratios, log_probabilities_of_actions
from components.modules import EpsilonGreedyActor, QTable
from components.planning import policy_evaluation

start = blackjack_state(13, 2, True)
model = make_env("blackjack").model.starting_in(start)
target = stick_from_policy(20)                                   # π, one action per state
true_value = policy_evaluation(model, target).values[start].item()
print(f"v_π(13, usable ace, dealer 2) = {true_value:.5f}   (the book: -0.27726)")

n_runs, n_episodes = 100, 1000
env = FiniteMDP(model, batch_size=[n_runs, n_episodes], seed=0)  # 100 runs x 1000 games, all at once
S, A = env.n_states, env.n_actions
uniform = TensorDictSequential(QTable(S, A, [n_runs]),           # ε = 1: uniformly random, whatever Q says
                               EpsilonGreedyActor(A, 1.0, [n_runs], generator=torch.Generator().manual_seed(0)))
games = collect_episodes(env, uniform, max_steps=20)             # [runs, episodes, T], a mask of the valid steps

# %%
# Each game's weight is the product of its ratios, :math:`\rho_{0:T-1}`. π is deterministic, so a step's
# ratio is :math:`1/\mu = 2` if the random player happened to do what π does, and 0 otherwise: a game
# counts only if the behaviour played π's game all the way, and then it counts :math:`2^T` times.

valid = games["collector", "mask"]
done = games["next", "done"].squeeze(-1) | ~valid                # padding ends the episode too
pi = torch.nn.functional.one_hot(target, A).double()            # π(a|s) as a table
log_pi = log_probabilities_of_actions(pi[games["observation"]], games["action"])
log_ratios = torch.where(valid, log_importance_ratios(log_pi, games["action_log_prob"].double()), 0.0)
episode_log_ratio = log_cumulative_ratios(log_ratios, done)[..., 0]        # log ρ_{0:T-1} of each game
episode_return = discounted_returns(games["next", "reward"].squeeze(-1).double(), done, gamma=1.0)[..., 0]
weights = episode_log_ratio.exp()
print("weights of the first ten games of run 0:", [round(w, 3) for w in weights[0, :10].tolist()])
print(f"games with weight > 0: {(weights > 0).float().mean():.1%}; their weights:",
      sorted({int(w) for w in weights[weights > 0].unique().tolist()}))

# %%
# Ordinary and weighted importance sampling
# -----------------------------------------
#
# From :math:`n` games, **ordinary** importance sampling averages the weighted returns, **weighted**
# importance sampling divides by the sum of the weights instead (S&B eq. 5.5 and 5.6):
#
# .. math::
#
#    V_{\text{ordinary}} = \frac{\sum_{i=1}^n \rho_i G_i}{n}, \qquad
#    V_{\text{weighted}} = \frac{\sum_{i=1}^n \rho_i G_i}{\sum_{i=1}^n \rho_i} .
#
# The first is unbiased, but one lucky long game weighs :math:`2^T` and swings it far outside the range of
# returns [-1, 1]. The second is a weighted average of returns, so it always stays inside that range; it
# is biased (after one game it is that game's return, whatever μ), but the bias vanishes as games
# accumulate. ``running=True`` gives the estimate after each game, a learning curve per run:

from components.functional import ordinary_importance_sampling, weighted_importance_sampling

estimates = {
    "ordinary": ordinary_importance_sampling(episode_return, episode_log_ratio, running=True),
    "weighted": weighted_importance_sampling(episode_return, episode_log_ratio, running=True),
}
squared_errors = {name: (v - true_value) ** 2 for name, v in estimates.items()}
for name, estimate in estimates.items():
    print(f"{name:>8}: mean over runs after 1000 games {estimate[:, -1].mean():.4f}, "
          f"MSE after 10 games {squared_errors[name][:, 9].mean():.3f}, after 1000 {squared_errors[name][:, -1].mean():.4f}")

# %%
# The mean squared error over the 100 runs, on the book's logarithmic axis (compare Figure 5.3):

from components.io import plot_curves

games_seen = torch.arange(1, n_episodes + 1)
fig = plot_curves(games_seen, {f"{name} importance sampling": error for name, error in squared_errors.items()},
                  "games (log scale)", "mean squared error over 100 runs", "Example 5.4: V(13, usable ace, dealer 2)")
fig.axes[0].set_xscale("log")

# %%
# Ordinary importance sampling starts high -- a single game of weight 4 or 8 puts the estimate at ±4
# or ±8 -- and falls like :math:`1/n` (its variance is :math:`\mathrm{Var}_\mu(\rho G)/n`). Weighted
# importance sampling starts low and stays low. Here are the estimates of all 100 runs after 10 games:

fig, ax = plt.subplots(figsize=(6.4, 3.4))
bins = torch.linspace(-4, 4, 41)
for name, estimate in estimates.items():
    ax.hist(estimate[:, 9].clamp(-4, 4).numpy(), bins=bins.numpy(), alpha=0.6, label=f"{name}")
ax.axvline(true_value, color="black", linestyle="--", label="v_π")
ax.set_xlabel("estimate after 10 games (clipped to ±4)")
ax.set_ylabel("runs")
ax.legend()
fig.tight_layout()

# %%
# In the recipe these estimates are learned incrementally, one game at a time, by
# :class:`~components.objectives.OffPolicyMCLoss`: the book's cumulative weights
# :math:`C(s) \leftarrow C(s) + W`, :math:`V(s) \leftarrow V(s) + \frac{W}{C(s)}(G - V(s))` (§5.6), as a loss whose
# weights :math:`W/C` make one SGD step with learning rate 1 exactly that update. The same loss does
# **off-policy Monte-Carlo control** (§5.7): π greedy with respect to Q, μ random, each game learned
# from backwards until the first action π would not have taken. ``python -m recipes off_policy_mc``
# runs both; with ``--preset book`` its control part finds the optimal blackjack policy in about 98%
# of the clear-cut states from 500 000 random games per agent.
#
# Off-policy TD: one ratio per step
# ---------------------------------
#
# TD bootstraps after one step, so only that step needs correcting (lecture note 000, "Importance
# Sampling for Off-Policy TD"):
#
# .. math::
#
#    V(S_t) \leftarrow V(S_t) + \alpha\left(\frac{\pi(A_t|S_t)}{\mu(A_t|S_t)}\big(R_{t+1} + \gamma V(S_{t+1})\big) - V(S_t)\right),
#
# :func:`~components.functional.off_policy_td_targets` computes that target. For action values even
# that ratio disappears: :math:`Q(S_t, A_t)` is already conditioned on the action μ took, and the next
# state's value under π is :math:`\sum_a \pi(a|S_{t+1}) Q(S_{t+1}, a)` -- Expected SARSA, and
# Q-learning when π is greedy. Ratios come back when the target looks further than one step, because
# every later action is μ's. All multi-step corrections fit one recursion (Munos et al. 2016, "Safe and
# efficient off-policy reinforcement learning"; S&B §12.9-12.10),
#
# .. math::
#
#    G_t = R_{t+1} + \gamma\Big[\sum_a \pi(a|S_{t+1}) Q(S_{t+1}, a)
#          + c_{t+1}\big(G_{t+1} - Q(S_{t+1}, A_{t+1})\big)\Big],
#
# and differ only in the trace coefficient :math:`c`, how much of the sampled future after
# :math:`A_{t+1}` to keep:
#
# ===============  ====================================  =====================================================
# correction       :math:`c_t`                           what it does
# ===============  ====================================  =====================================================
# ``is``           :math:`\lambda\rho_t`                 unbiased; products of ratios > 1 make it explode
# ``tree_backup``  :math:`\lambda\pi(A_t|S_t)`           never above λ, but cuts the trace even where μ = π
# ``retrace``      :math:`\lambda\min(1, \rho_t)`        never above λ, keeps the whole trace where μ = π
# ``q_lambda``     :math:`\lambda 1[A_t = \pi(S_t)]`     Watkins's Q(λ): cut at the first non-greedy action
# ===============  ====================================  =====================================================
#
# With λ = 0 every one of them is one-step Expected SARSA; with a deterministic π the last three are the
# same thing. For one step where μ is uniform over 4 actions and π takes the greedy action with
# probability 0.925:

from components.functional import trace_coefficients

pi_taken = torch.tensor([0.925, 0.025])                  # π(a|s) of a greedy and a non-greedy action
rho = pi_taken / 0.25
for correction in ("is", "tree_backup", "retrace"):
    c = trace_coefficients(correction, 0.9, target_probs=pi_taken, ratios=rho)
    print(f"{correction:>12}: c(greedy) = {c[0]:.3f}, c(other) = {c[1]:.4f}")

# %%
# :class:`~components.objectives.ActionValueLoss` with ``bootstrap="expected_sarsa"`` and ``correction=`` computes these targets for a whole trajectory and
# trains any head that writes ``action_value`` -- a Q-table here, a linear head or a network elsewhere.
# The ``off_policy_td`` recipe learns :math:`Q^\pi` on the 4x3 grid world from uniformly random
# behaviour, for π = 0.1-greedy with respect to :math:`Q^*`. Every correction learns from the *same*
# behaviour data, and the error is measured against the exact :math:`Q^\pi` from policy evaluation. Its
# building blocks run here directly, on a smaller budget:

from components.modules import TargetPolicy
from components.planning import q_value_iteration
from recipes import off_policy_td

config = off_policy_td.Config(runs=10, frames=10_000, progress=False)
grid = make_env(config.task, batch_size=[config.runs], seed=0)
q_star = q_value_iteration(grid.model).q_values
greedy = torch.nn.functional.one_hot(q_star.argmax(-1), grid.n_actions).double()
target_table = 0.1 / grid.n_actions + 0.9 * greedy                     # π = 0.1-greedy(Q*)
q_pi = policy_evaluation(grid.model, target_table).q_values             # the answer
data = off_policy_td.behaviour_data(config, grid, q_star.float(), torch.Generator().manual_seed(0))
points = torch.arange(400, config.frames + 1, 400)
target_policy = TargetPolicy("table", table=target_table)
curves = {}
for correction in ("one-step", "is", "tree_backup", "retrace"):
    curves[correction], _, _ = off_policy_td.train_correction(config, correction, data, target_policy, q_pi,
                                                              ~grid.model.terminal, grid.gamma, points)
fig = plot_curves(points, {c: v.float() for c, v in curves.items()}, "behaviour steps per run",
                  "RMS error of Q against Q^π", "off-policy TD(λ = 0.9) on the 4x3 grid, μ uniform")
fig.axes[0].set_yscale("log")
for correction, curve in curves.items():
    print(f"{correction:>12}: RMS error after 2000 steps {curve[:, 4].mean():.3f}, after 10 000 {curve[:, -1].mean():.3f} "
          f"(spread over runs {curve[:, -1].std():.3f})")

# %%
# The three trace methods learn faster than one-step Expected SARSA: a reward reaches earlier pairs in
# one update instead of one step per visit. Importance sampling starts fastest of all, since it keeps
# the most of every trace, but its ratios of up to 3.7 per step compound along the trace: its error
# jumps whenever a long greedy stretch of behaviour multiplies up, and it varies about three times as
# much from run to run. Tree backup and Retrace never let a coefficient exceed λ, so their errors fall
# steadily. Retrace keeps slightly
# more of the trace than tree backup (its coefficient for the greedy action is λ, not 0.925λ) and is a
# little faster. With the full budget (``python -m recipes off_policy_td --preset book``, 20 runs x 20 000 steps) the
# errors after 4 800 steps are 0.46 (one-step), 0.37 (tree backup) and 0.35 (Retrace), and at the end
# 0.05 for all three while importance sampling is still at 0.2-0.35.
#
# Running the recipes
# -------------------
#
# ::
#
#     python -m recipes off_policy_mc                                 # Example 5.4 and off-policy MC control, small
#     python -m recipes off_policy_mc --preset book                   # ... at the book's size (100 runs)
#     python -m recipes off_policy_td                                 # the comparison above, 5 000 steps
#     python -m recipes off_policy_td --preset book                   # ... the full budget, 20 000 steps
#     python -m recipes off_policy_td --target-epsilon 0 --corrections one-step tree_backup retrace q_lambda
#     python -m recipes off_policy_td --behaviour-epsilon 0.3 --lmbda 0.5
#
# Each writes ``config.json``, ``metrics.csv``, ``summary.json`` (the errors of every correction, the
# number of runs that diverged), the plots and a checkpoint with the behaviour data.
