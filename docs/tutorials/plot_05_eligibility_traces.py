"""
SARSA(λ): eligibility traces for control
========================================

One-step SARSA passes a reward back by one state per visit: in the windy gridworld the -1s of a long
first episode teach the agent only about the pair right before each step. SARSA(λ) (lecture note
000, "Backward view Sarsa(λ)"; Sutton & Barto §12.7) lets every step update *all* recently visited
pairs at once, each in proportion to its *eligibility trace*.
"""

# %%
# Forward view and backward view
# ------------------------------
#
# The forward view averages all n-step returns with weights :math:`(1-\lambda)\lambda^{n-1}`,
#
# .. math::
#
#    q_t^\lambda = (1-\lambda)\sum_{n=1}^\infty \lambda^{n-1} q_t^{(n)},
#
# which needs the future. The backward view gets the same effect online. Each pair keeps a trace
# that is bumped when the pair is visited and decays by γλ every step; each TD error is then applied
# to every pair in proportion to its trace:
#
# ======================================================  =====================================================
# backward-view SARSA(λ) (lecture 000)                    the kit
# ======================================================  =====================================================
# :math:`\delta = R + \gamma Q(S', A') - Q(S, A)`          ``ActionValueLoss(q_table, bootstrap="sarsa")``'s ``td_error``
# :math:`E(S, A) \leftarrow E(S, A) + 1`                  ``EligibilityTraceUpdater.accumulate``: ``e ← γλe + ∇Q(S, A)``
# :math:`Q \leftarrow Q + \alpha \delta E` for all pairs  ``EligibilityTraceUpdater.apply(δ)``: ``θ ← θ + αδe``
# :math:`E \leftarrow \gamma\lambda E`                    (the decay happens at the next ``accumulate``)
# ======================================================  =====================================================
#
# For a table, ``∇Q(S, A)`` is the one-hot of the visited pair, so ``e`` is the book's table of
# traces; for a linear head it is the feature vector, which is why the same updater serves
# function approximation later. The traces are one tensor per parameter, with the independent runs as
# a leading batch dimension. A small example on a corridor of four states makes the difference visible:

import torch

from components.modules import QTable
from components.objectives import EligibilityTraceUpdater

q_table = QTable(n_states=4, n_actions=1)
traces = EligibilityTraceUpdater(q_table, gamma=1.0, lmbda=0.8, alpha=0.5, batch_dims=0)
for state in range(3):  # walk 0 -> 1 -> 2 -> goal; reward 0, 0, then 1
    q_sa = q_table(observation=torch.tensor(state))[0]  # Q(S, A) with its gradient
    delta = (1.0 if state == 2 else 0.0) - q_sa.item()  # δ of this step (next values are still 0)
    traces.step(q_sa, torch.tensor(delta))
print("after one episode, Q =", [round(v, 3) for v in q_table.values[:, 0].tolist()])

# %%
# One-step SARSA would have changed only Q(2) = 0.5. With λ = 0.8 the single reward also reached
# the earlier states, by 0.5 · 0.8 = 0.4 and 0.5 · 0.64 = 0.32.
#
# SARSA(λ) versus SARSA on the windy gridworld
# --------------------------------------------
#
# The recipe ``sarsa_lambda`` plugs the updater into the same online loop as SARSA. Compare how
# fast ten runs finish their first 30 episodes with λ = 0.9 and with λ = 0 (which is exactly
# one-step SARSA):

import contextlib
import csv
import io
import tempfile

from components.io import plot_curves
from recipes import run_recipe

out = tempfile.mkdtemp()
curves = {}
for lmbda in (0.0, 0.9):
    with contextlib.redirect_stdout(io.StringIO()):  # the recipe prints its greedy policy; not needed here
        summary = run_recipe("sarsa_lambda", ["--task", "windy-gridworld", "--lmbda", str(lmbda), "--alpha", "0.1",
                                              "--episodes", "30", "--runs", "10", "--no-progress",
                                              "--out", f"{out}/lambda{lmbda}"])
    print(f"λ = {lmbda}: the 30 episodes took {summary['time_steps_mean']:.0f} ± {summary['time_steps_se']:.0f} "
          f"time steps per run")
    with open(f"{out}/lambda{lmbda}/metrics.csv") as f:
        curves[f"λ = {lmbda}"] = torch.tensor([float(row["mean_length"]) for row in csv.DictReader(f)])
fig = plot_curves(None, curves, "episode", "steps per episode (mean of 10 runs)", "windy gridworld, α = 0.1, ε = 0.1")
fig.axes[0].set_yscale("log")

# %%
# The first episode is as long for both -- nothing is known yet -- but with traces its many -1s are
# spread over the whole path, so the second episode is already much shorter.
#
# Watkins's Q(λ)
# --------------
#
# Q-learning learns about the greedy policy while following an ε-greedy one. Its λ-version (Watkins's
# Q(λ), §12.10) may only credit the past while the agent acted greedily: when an exploratory action is
# taken, the trace is cut (``EligibilityTraceUpdater.cut``). ``python -m recipes sarsa_lambda --bootstrap
# q_learning`` runs it; with ε = 0 no trace is ever cut and it coincides with SARSA(λ)
# (``tests/test_sarsa_lambda.py`` checks both identities: λ = 0 gives SARSA, greedy Watkins gives
# SARSA(λ)).
