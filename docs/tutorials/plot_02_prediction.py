"""
Learning values from experience: Monte-Carlo and TD
===================================================

The first tutorial computed values from a known model. Here the model is hidden: the agent only sees
episodes, and must estimate :math:`v_\\pi(s)`, the expected return from each state under a fixed
policy, from what it experiences. This is *prediction* (or policy evaluation) without a model, the
first half of every model-free method (lecture notes 001 "direct evaluation" and "TD learning", 002
and 004 "MC and TD policy evaluation", Sutton & Barto chapters 5-7 and 12).

Two ideas compete. **Monte-Carlo** waits for the end of an episode and averages the returns that
actually followed each state. **Temporal-difference** learning updates after every step, towards the
reward plus the current estimate of the next state. Between them lie n-step returns and λ-returns.
Each rule below is shown as the lecture writes it, next to the code of the kit that does it.

Everything on this page runs when the documentation is built.
"""

# %%
# The random walk
# ---------------
#
# Sutton & Barto's Example 6.2: five states A-E in a row, start in the middle (C), step left or right
# with probability 1/2. Leaving on the right pays +1, on the left 0, so :math:`v(s)` is the probability
# of leaving on the right: 1/6, 2/6, ..., 5/6. There is no choice of action: the environment has one
# action, and the "policy" is the walk itself.
#
# Independent runs are a batch dimension: ``batch_size=[4]`` is four walks stepped together. One
# episode of each is a TorchRL rollout, time last.

import matplotlib.pyplot as plt
import torch
from torchrl.envs.utils import RandomPolicy

from components.envs import make_env
from components.planning import policy_evaluation

env = make_env("random-walk-5", batch_size=[4], seed=0)
true_values = policy_evaluation(env.model, torch.ones(7, 1)).values  # the exact v_π, from the model
print("true values of A..E:", [round(v, 3) for v in true_values[1:6].tolist()])

policy = RandomPolicy(env.action_spec)
episode = env.rollout(100, policy, break_when_any_done=False, break_when_all_done=True)
print(episode)

# %%
# With ``break_when_all_done`` the rollout stops when every run has finished, and the runs that
# finished early repeat their last step. Marking the valid steps in TorchRL's mask
# ``("collector", "mask")`` is all the losses need to skip the padding:

done = episode["next", "done"].squeeze(-1).long()
episode.set(("collector", "mask"), done.cumsum(-1) - done == 0)  # steps up to each run's first episode end
lengths = episode["collector", "mask"].sum(-1)
print("episode lengths:", lengths.tolist())
for run in range(4):
    states = episode["observation"][run, :lengths[run]].tolist() + [episode["next", "observation"][run, lengths[run] - 1].item()]
    print(f"run {run}:", " → ".join("ABCDE"[s - 1] if 1 <= s <= 5 else "end" for s in states),
          f"  reward {episode['next', 'reward'][run, lengths[run] - 1].item():g}")

# %%
# Monte-Carlo: the incremental mean
# ---------------------------------
#
# The return of a visit at time :math:`t` is what followed it, :math:`G_t = R_{t+1} + \gamma R_{t+2}
# + \dots + \gamma^{T-t-1} R_T`. Monte-Carlo prediction averages the returns seen from each state. The
# average need not be stored as a list: after the :math:`N`-th return,
#
# .. math::
#
#    \mu_N = \frac{1}{N}\sum_{j=1}^{N} G_j = \mu_{N-1} + \frac{1}{N}\,\bigl(G_N - \mu_{N-1}\bigr),
#
# which is the lectures' rule ``N(s) ← N(s) + 1;  V(s) ← V(s) + (1/N(s)) (G − V(s))``.
#
# The kit writes every such rule as *one gradient step* of a squared error. The gradient of
# :math:`\tfrac12 (G - V(s))^2` with respect to the table entry :math:`V(s)` is :math:`-(G - V(s))`,
# so an SGD step with step size :math:`w` is :math:`V(s) \leftarrow V(s) + w\,(G - V(s))`.
# :class:`~components.objectives.prediction.MCPredictionLoss` sums ``w · ½ (G − V(s))²`` over the
# visits (never averages: each run gets its own lecture update), with ``w = 1/N`` when
# ``sample_average=True``. The counts :math:`N` are a buffer of the loss.
#
# ==============================================  ==============================================
# lecture (first-visit MC, note 004)              kit
# ==============================================  ==============================================
# sample an episode with π                        ``env.rollout(...)``
# G ← return after the first visit of s           ``MCPredictionLoss(..., first_visit=True)``
# N(s) ← N(s) + 1                                 the loss's ``visit_counts`` buffer
# V(s) ← V(s) + (1/N(s)) (G − V(s))               ``loss(...).backward(); SGD(lr=1).step()``
# ==============================================  ==============================================

from components.modules import VTable
from components.objectives.prediction import MCPredictionLoss

V = VTable(7, batch_shape=[4], init=0.0)                       # one table V(s) per run
mc = MCPredictionLoss(V, first_visit=True, sample_average=True)
optimizer = torch.optim.SGD(V.parameters(), lr=1.0)            # the 1/N is inside the loss

for k in range(20):                                            # 20 episodes per run
    batch = env.rollout(100, policy, break_when_any_done=False, break_when_all_done=True)
    done = batch["next", "done"].squeeze(-1).long()
    batch.set(("collector", "mask"), done.cumsum(-1) - done == 0)
    optimizer.zero_grad()
    mc(batch)["loss_mc"].backward()                               # Σ (1/N) ½ (G − V(S_t))²
    optimizer.step()                                           # V(S_t) ← V(S_t) + (1/N) (G − V(S_t))

print("visits counted, run 0:", mc.visit_counts[0, 1:6].tolist())
print("V after 20 episodes, run 0:", [round(v, 3) for v in V.values[0, 1:6].tolist()])

# %%
# The estimate is exactly the average of the returns seen so far. On this walk every return is 1 or 0
# (γ = 1, the only reward is the exit), so :math:`V(s)` is the fraction of episodes through :math:`s`
# that left on the right. When one update holds several returns of the same state (every-visit MC,
# or several episodes at once), each gets weight :math:`1/N_\text{after}`, the count *including* this
# batch: :math:`V \leftarrow V + \sum_i (G_i - V)/N_\text{after}` is again the exact mean.
#
# Constant step size
# ------------------
#
# Replacing :math:`1/N` by a constant :math:`\alpha` gives constant-α MC, ``V(s) ← V(s) + α (G − V(s))``:
# recent returns weigh more, which is what a changing policy needs later. With the loss it is only a
# different step size: weight 1 and ``SGD(lr=α)``, or ``step_size=α`` in the loss and ``lr=1``. The
# second form allows one α *per run*, which is how a whole sweep over α becomes one batch below.
#
# TD(0): learn from every transition
# ----------------------------------
#
# TD(0) does not wait for :math:`G_t`. After each transition :math:`S_t \to S_{t+1}` it moves
# :math:`V(S_t)` towards the *TD target*, the reward plus the current estimate of the next state
# (note 001: "sample = R + γ V(s'), V(s) ← V(s) + α (sample − V(s))"):
#
# .. math::
#
#    V(S_t) \leftarrow V(S_t) + \alpha \bigl[\underbrace{R_{t+1} + \gamma V(S_{t+1})}_{\text{TD target}}
#    - V(S_t)\bigr].
#
# The target is an estimate that itself depends on :math:`V`; it is held fixed (detached) in the
# gradient -- a *semi-gradient* -- so the step is still the rule above. A terminal next state has value
# 0; a time limit would not zero it (the kit's targets bootstrap through truncation).
#
# ==============================================  ==============================================
# lecture (TD(0), note 004)                       kit
# ==============================================  ==============================================
# take a step: S, R, S'                           one transition ``batch[..., t:t+1]``
# target ← R + γ V(S')  (0 if S' terminal)        ``TDPredictionLoss(V)``, target detached
# V(S) ← V(S) + α (target − V(S))                 ``loss(...).backward(); SGD(lr=α).step()``
# ==============================================  ==============================================

from components.objectives.prediction import TDPredictionLoss

V = VTable(7, batch_shape=[4], init=0.5)
td0 = TDPredictionLoss(V, gamma=1.0)
optimizer = torch.optim.SGD(V.parameters(), lr=0.1)            # α = 0.1
batch = env.rollout(100, policy, break_when_any_done=False, break_when_all_done=True)
done = batch["next", "done"].squeeze(-1).long()
batch.set(("collector", "mask"), done.cumsum(-1) - done == 0)
for t in range(batch.shape[-1]):                               # online: one update per step
    optimizer.zero_grad()
    td0(batch[:, t:t + 1])["loss_td"].backward()                  # ½ (R + γ V(S') − V(S))²
    optimizer.step()                                           # V(S) ← V(S) + α (target − V(S))
print("after one episode, run 0:", [round(v, 3) for v in V.values[0, 1:6].tolist()])

# %%
# Starting from 0.5 everywhere, one episode changes only the last state before the exit: every other
# TD error is :math:`0 + 0.5 - 0.5 = 0`. Information travels back one state per visit; Monte-Carlo
# would have moved every visited state towards the final outcome at once.
#
# n-step returns and the λ-return
# -------------------------------
#
# Between the two extremes (note 004, "n-step TD" and "TD(λ)"): take :math:`n` real rewards, then
# bootstrap,
#
# .. math::
#
#    G_{t:t+n} = R_{t+1} + \gamma R_{t+2} + \dots + \gamma^{n-1} R_{t+n} + \gamma^n V(S_{t+n}),
#
# (:math:`n = 1` is TD(0), :math:`n \ge` the episode's length is Monte-Carlo), or average all of them
# with weights :math:`(1-\lambda)\lambda^{n-1}`, the λ-return
#
# .. math::
#
#    G^\lambda_t = (1-\lambda)\sum_{n=1}^{T-t-1} \lambda^{n-1} G_{t:t+n} + \lambda^{T-t-1} G_t .
#
# ``TDPredictionLoss(V, n=n)`` and ``TDPredictionLoss(V, lmbda=λ)`` use these targets, computed by
# :func:`~components.functional.n_step_returns` and :func:`~components.functional.lambda_returns`
# from the current values. Their ``targets`` method shows them; for λ = 1 the λ-return is the
# Monte-Carlo return, for λ = 0 the TD target:

batch = env.rollout(100, policy, break_when_any_done=False, break_when_all_done=True)
done = batch["next", "done"].squeeze(-1)
right = batch["next", "reward"].squeeze(-1).sum(-1) > 0                 # a run that leaves on the right
run, length = int(right.nonzero()[0]), int(done.long().argmax(-1)[right.nonzero()[0]]) + 1
episode = batch[run:run + 1, :length]                                   # its one episode, [1, T]
V = VTable(7, batch_shape=[1], init=0.5)
print(f"{'states':10}", ["ABCDE"[s - 1] for s in episode["observation"][0].tolist()], "→ right end, reward 1")
for name, loss in [("TD(0)", TDPredictionLoss(V)), ("3-step", TDPredictionLoss(V, n=3)),
                   ("λ = 0.5", TDPredictionLoss(V, lmbda=0.5)), ("λ = 1", TDPredictionLoss(V, lmbda=1.0))]:
    print(f"{name:10}", [round(g, 3) for g in loss.targets(episode.clone())[0].tolist()])

# %%
# Used on a whole episode at its end, these losses are the *offline* algorithms. The *online* n-step
# TD of the book updates :math:`V(S_\tau)` at time :math:`\tau + n - 1` with the values of that moment;
# :func:`~components.objectives.n_step_transitions` turns a trajectory into its n-step
# transitions :math:`S_\tau \to S_{\tau+n}` (rewards summed, discount :math:`\gamma^n`), which the
# one-step loss then consumes in order. And the *backward view* of TD(λ), with eligibility traces
# :math:`e \leftarrow \gamma\lambda e + \nabla V(S_t)`, :math:`\theta \leftarrow \theta + \alpha \delta_t e`,
# is an updater rather than a loss:
# :class:`~components.objectives.traces.EligibilityTraceUpdater`, and
# :class:`~components.objectives.traces.TrueOnlineTDLambda` for true online TD(λ) (§12.5). The tests
# check that each of these equals the book's algorithm written as a plain loop.
#
# TD vs Monte-Carlo on the random walk
# ------------------------------------
#
# Now the book's comparison (Example 6.2, right panel): 100 independent runs, 100 episodes each,
# values starting at 0.5, TD(0) with α ∈ {0.05, 0.1, 0.15} against constant-α every-visit MC with
# α ∈ {0.01, 0.02, 0.03, 0.04}; the error is the root mean squared difference from the true values,
# averaged over the five states. The recipe ``td_prediction`` does it, all seven learners and 100 runs
# in one batch (tables of batch shape ``[α, runs]``, one step size per row folded into the loss);
# every learner of a run sees the same episodes, so differences between methods are not luck of the
# draw. Running it takes a few seconds:

import json
import tempfile
from pathlib import Path

from recipes import run_recipe

out = Path(tempfile.mkdtemp()) / "td_vs_mc"
summary = run_recipe("td_prediction", ["--experiment", "td-vs-mc", "--out", str(out), "--no-progress"])

fig, ax = plt.subplots(figsize=(7.5, 4.8))
ax.imshow(plt.imread(out / "rms_error.png"))
ax.axis("off")
fig.tight_layout()

# %%
# The recipe printed the errors after the last episode (mean over the 100 runs ± standard error). Its
# ``final_errors.json`` keeps every run's final error, so the difference between two methods can be
# taken run by run -- both saw the same episodes:

per_run = json.loads((out / "final_errors.json").read_text())
difference = torch.tensor(per_run["td"]["0.05"]) - torch.tensor(per_run["mc"]["0.02"])
print(f"TD(0.05) − MC(0.02), paired over runs: {difference.mean():.3f} ± {difference.std() / 10:.3f}")

# %%
# How this compares with the book
# -------------------------------
#
# The picture is the book's: every TD curve ends below every MC curve. The larger step sizes learn
# faster at first and then settle on a higher floor, because each update moves the estimate a large
# fraction of the way to one noisy target. With α = 0.15 the TD error even falls below its long-run
# level and climbs back, which the book's Exercise 6.5 asks about. One answer is the start at 0.5:
# exactly right for C and nearly right for its neighbours, so while the information from the two
# ends is still travelling inwards the middle states keep good values, and only later does the noise
# that a large α lets in reach them. MC's targets are the final outcomes, 0 or 1, far noisier than a
# one-step look-ahead, so even its best step size here (α = 0.02) ends more than twice as far from
# the truth after 100 episodes.
#
# Two details differ from the book's experiment and are worth knowing when comparing numbers. Our MC
# sums the updates of one episode, all computed from the values before the episode, while a loop over
# the visits would update after each one; for these step sizes the difference is of order
# :math:`\alpha^2`. And the standard-error bands are drawn on the curves: the book shows means only.
#
# Sweeps over n and λ
# -------------------
#
# The same recipe draws the book's Figure 7.2 (online n-step TD on the 19-state walk, error averaged
# over the first 10 episodes, against α) and Figures 12.3 and 12.8 (offline λ-return and true online
# TD(λ)). Every n (or λ), every α and every run is one element of a single batch, so a sweep is one
# pass over the episodes. A small version of Figure 7.2, 20 runs:

out = Path(tempfile.mkdtemp()) / "nstep"
summary = run_recipe("td_prediction", ["--experiment", "nstep", "--runs", "20", "--ns", "1", "2", "4", "8", "16", "64",
                                       "--out", str(out), "--no-progress"])
fig, ax = plt.subplots(figsize=(7.5, 5.4))
ax.imshow(plt.imread(out / "nstep.png"))
ax.axis("off")
fig.tight_layout()
print({n: f"best α = {b['alpha']:g}, error {b['rms_error']:.3f}" for n, b in summary["best"]["n-step TD"].items()})

# %%
# As in the book, intermediate n do best (n = 4 or so, at α ≈ 0.4 here), one-step TD needs a large α
# and large n behave like Monte-Carlo: good only for tiny step sizes. The full figures::
#
#     python -m recipes td_prediction --experiment nstep      # Figure 7.2, 100 runs
#     python -m recipes td_prediction --experiment lambda     # Figures 12.3 and 12.8
#     python -m recipes mc_prediction --no-first-visit --alpha 0.02
#
# ``mc_prediction`` runs first- or every-visit MC, with 1/N or a constant α, on any task whose episodes
# end (the uniformly random policy where there is a choice), and writes the RMS-error curve and the
# estimated values against the true ones (the book's Example 6.2, left panel).
