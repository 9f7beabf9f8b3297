"""
Monte-Carlo control: learning blackjack
=======================================

Dynamic programming needs the model. Here the agent gets none: it plays blackjack, watches what
happens and learns which hands to hit and which to stick on, from nothing but the returns of the
games it played. This is Monte-Carlo control (lecture note 000, "On-policy Monte-Carlo control";
Sutton & Barto, 2nd ed., §5.3-5.4), and the result can be checked exactly: the kit's blackjack
carries its model, so value iteration gives the optimal policy -- the book's Figure 5.2 -- to compare
with.

Everything here runs when the documentation is built.
"""

# %%
# Blackjack as an MDP
# -------------------
#
# A state is what the player sees: the sum of his cards (12-21; below 12 he always hits), the
# dealer's face-up card (ace to 10) and whether he holds a *usable ace* (an ace counted as 11 without
# busting). That is 200 decision states, plus three terminal ones, win, draw and lose, reached with
# reward +1, 0 and -1. Two actions: 0 = stick, 1 = hit. No discounting.
#
# The environment is batched: ``batch_size=[n_runs, n_games]`` plays ``n_runs * n_games`` games at
# once, one TorchRL step for all of them.

import matplotlib.pyplot as plt
import torch

from components.envs import blackjack_state, make_env

env = make_env("blackjack", batch_size=[2, 3], seed=0)
td = env.reset()
print(env)
print("first states of six games:", [env.model.state_names[s] for s in td["observation"].flatten().tolist()])

# %%
# Generalised policy iteration with Q
# -----------------------------------
#
# Policy iteration alternates *evaluation* (how good is the current policy?) and *improvement* (act
# greedily with respect to that evaluation). Without a model, two things change (note 000):
#
# * **Evaluate Q, not V.** Improving on :math:`V` needs a one-step lookahead through
#   :math:`P(s' \mid s, a)`, the model we do not have. Improving on the action values is model-free:
#   :math:`\pi'(s) = \arg\max_a Q(s, a)`.
# * **Evaluate by Monte-Carlo.** :math:`q_\pi(s, a)` is the expected return after taking :math:`a`
#   in :math:`s`, so the average of the returns actually observed after :math:`(s, a)` estimates it.
#   There is no need to evaluate to convergence: Monte-Carlo control updates :math:`Q` after every
#   episode and acts with the freshest :math:`Q` in the next one.
#
# A greedy agent would never try the action it currently believes worse, and so never find out it
# was wrong. The cure is **ε-greedy improvement**: with probability ε take a random action. Any
# ε-greedy policy with respect to :math:`q_\pi` is at least as good as :math:`\pi` itself (the ε-greedy
# policy improvement theorem of note 000). To end up with the *optimal* policy, exploration must
# fade, but never completely: **GLIE**, greedy in the limit with infinite exploration. Every pair is
# tried infinitely often, :math:`N_k(s, a) \to \infty`, and the policy becomes greedy,
# :math:`\varepsilon_k \to 0`. The lecture's choice is
#
# .. math::
#
#    \varepsilon_k = \frac{1}{k} \quad\text{in the } k\text{-th episode.}
#
# :class:`~components.modules.GlieSchedule` keeps one episode counter per run and
# :class:`~components.modules.EpsilonGreedyActor` reads ε from it:

from components.modules import EpsilonGreedyActor, GlieSchedule, QTable

schedule = GlieSchedule(batch_shape=[2])
print("ε in the first episode:  ", schedule.value().tolist())
schedule.episode_done(torch.tensor([True, False]))  # run 0 finished an episode, run 1 did not
print("after run 0 finished one:", schedule.value().tolist())  # run 0 is in its 2nd episode: ε = 1/2

# %%
# The update rule as a loss
# -------------------------
#
# GLIE Monte-Carlo control, as the lecture writes it, and the code that does each line:
#
# .. list-table::
#    :header-rows: 1
#    :widths: 55 45
#
#    * - lecture note 000
#      - kit
#    * - sample the k-th episode :math:`S_1, A_1, R_2, \dots, S_T \sim \pi`
#      - ``policy(td)`` and ``env.step_and_maybe_reset(td)``; the
#        :class:`~components.data.episodes.EpisodeBuffer` collects the episode
#    * - for each :math:`(S_t, A_t)` of the episode, its return :math:`G_t`
#      - :func:`~components.functional.discounted_returns`, inside the loss
#    * - :math:`N(S_t, A_t) \leftarrow N(S_t, A_t) + 1`
#      - the loss's ``counts``
#    * - :math:`Q(S_t, A_t) \leftarrow Q(S_t, A_t) + \frac{1}{N(S_t, A_t)}\bigl(G_t - Q(S_t, A_t)\bigr)`
#      - ``loss.backward()``, then ``torch.optim.SGD(lr=1).step()``
#    * - :math:`\varepsilon \leftarrow 1/k`, :math:`\pi \leftarrow \varepsilon`-greedy(:math:`Q`)
#      - :class:`~components.modules.GlieSchedule` in the
#        :class:`~components.modules.EpsilonGreedyActor`
#
# The update is the incremental mean: after it, :math:`Q(s, a)` is the average of all returns seen
# after :math:`(s, a)`. The kit writes every update rule as a gradient step:
# :class:`~components.objectives.mc_control.MCControlLoss` is
#
# .. math::
#
#    L = \sum_t w_t \, \tfrac12 \bigl(G_t - Q(S_t, A_t)\bigr)^2, \qquad
#    \frac{\partial L}{\partial Q(S_t, A_t)} = -\,w_t \bigl(G_t - Q(S_t, A_t)\bigr),
#
# so a step of SGD with learning rate 1 adds :math:`w_t (G_t - Q)`: the lecture's update when
# :math:`w_t = 1/N(S_t, A_t)`, the count *after* this visit. (When one update holds several visits of
# a pair, each gets :math:`1/N` with :math:`N` counting all of them, which is again exactly the mean;
# the class docstring derives it.) Here is a hand-made episode -- hit on 13 against a dealer's 2, draw
# a 7, hit again on 20 -- fed to the loss three times, with three different outcomes:

from tensordict import TensorDict

from components.objectives.mc_control import MCControlLoss

q = QTable(env.n_states, env.n_actions, batch_shape=[1])
loss_module = MCControlLoss(q, gamma=1.0)  # first-visit, 1/N step sizes
optimizer = torch.optim.SGD(q.parameters(), lr=1.0)
s13, s20 = blackjack_state(13, 2, False), blackjack_state(20, 2, False)


def one_episode(final_reward):
    return TensorDict({
        "observation": torch.tensor([[s13, s20]]), "action": torch.tensor([[1, 1]]),
        "next": {"reward": torch.tensor([[[0.0], [final_reward]]]), "done": torch.tensor([[[False], [True]]]),
                 "terminated": torch.tensor([[[False], [True]]])},
    }, batch_size=[1, 2])


for final_reward in (-1.0, +1.0, -1.0):
    episode = one_episode(final_reward)
    optimizer.zero_grad()
    loss_module(episode)["loss_mc"].backward()
    optimizer.step()
    weights = ", ".join(f"{w:.3f}" for w in episode["mc_weight"][0].tolist())
    print(f"returns G_t = {episode['value_target'][0].tolist()}, weights 1/N = [{weights}], "
          f"Q(13 vs 2, hit) = {q.table[0, s13, 1].item():+.3f}, N = {loss_module.counts[0, s13, 1].item()}")

# %%
# After returns -1, +1, -1 the estimate is their mean, -1/3, and ``counts`` is 3.
#
# The learning loop
# -----------------
#
# Now the whole algorithm. ``n_runs`` independent agents learn side by side (a batch dimension: each
# has its own table, counts and ε), and each plays ``n_games`` games at the same time, so that one
# batched step of the environment advances thousands of games. Whenever some games end, the buffer
# hands over those episodes -- one row per game, padded, with a mask -- and every agent makes one
# update from all of its games that just ended. With ``n_games = 1`` this is the lecture's loop
# exactly; with more, ε counts all of an agent's episodes, and the weights :math:`1/N` still make
# :math:`Q` the exact average of every return seen. (``python -m recipes mc_control`` is the same
# loop with a command line, learning curves and an output folder.)

from tensordict.nn import TensorDictSequential

from components.data.episodes import EpisodeBuffer
from components.modules import ConstantSchedule, StateVisitSchedule
from components.planning import greedy_action_mask, value_iteration

optimal = value_iteration(env.model)                      # the answer, for checking only
optimal_action = greedy_action_mask(optimal.q_values)[:200]
gap = (optimal.q_values[:200, 0] - optimal.q_values[:200, 1]).abs()
clear = gap >= 0.02                                        # 195 states; 5 are near-ties


def agreement(q_values):
    """Per run: the fraction of the clear-cut states where the greedy action is the optimal one."""
    greedy = q_values[:, :200].argmax(-1)
    return optimal_action.expand(len(greedy), -1, -1).gather(-1, greedy.unsqueeze(-1)).squeeze(-1)[:, clear].float().mean(-1)


def monte_carlo_control(episodes, n_runs=4, n_games=1000, exploration="1/k", seed=0):
    """exploration: "1/k" (GLIE per episode), "per-state" (GLIE per state) or "exploring-starts"."""
    exploring_starts = exploration == "exploring-starts"
    generator = torch.Generator().manual_seed(seed)
    env = make_env("blackjack", batch_size=[n_runs, n_games], seed=seed)
    q = QTable(env.n_states, env.n_actions, batch_shape=[n_runs])
    schedule = {"1/k": GlieSchedule(batch_shape=[n_runs]),
                "per-state": StateVisitSchedule(env.n_states, n0=100, batch_shape=[n_runs]),
                "exploring-starts": ConstantSchedule(0.0, [n_runs])}[exploration]
    actor = EpsilonGreedyActor(env.n_actions, schedule, [n_runs], generator=generator)
    policy = TensorDictSequential(q, actor)
    loss_module = MCControlLoss(q, gamma=env.gamma)
    optimizer = torch.optim.SGD(q.parameters(), lr=1.0)
    buffer = EpisodeBuffer([n_runs, n_games], max_len=16)
    finished, curve = torch.zeros(n_runs, dtype=torch.long), []
    td, starting = env.reset(), torch.ones(n_runs, n_games, dtype=torch.bool)
    while finished.min() < episodes:
        if exploring_starts:                               # MC-ES: a random state and first action
            random_state = torch.randint(200, (n_runs, n_games), generator=generator)
            env.set_state(torch.where(starting, random_state, env.state))
            td["observation"] = env.state
        with torch.no_grad():
            policy(td)                                     # A_t ~ ε-greedy(Q)(S_t)
        actor.count_visits(td["observation"])              # N(S_t), for the per-state schedule only
        if exploring_starts:
            random_action = torch.randint(2, (n_runs, n_games), generator=generator)
            td["action"] = torch.where(starting, random_action, td["action"])
        td, next_td = env.step_and_maybe_reset(td)         # R_{t+1}, S_{t+1}; new games where done
        done = td["next", "done"].squeeze(-1)
        ended = buffer.add(td)                             # the episodes that just ended, or None
        if ended is not None:
            optimizer.zero_grad()
            loss_module(ended)["loss_mc"].backward()          # N(S_t,A_t) += 1; gradient -(1/N)(G_t - Q)
            optimizer.step()                               # Q(S_t,A_t) += (1/N)(G_t - Q(S_t,A_t))
            finished += done.sum(-1)
            actor.episode_done(done.sum(-1))               # k: episodes so far; ε = 1/k
            curve.append((finished.float().mean().item(), agreement(q.table.detach())))
        starting, td = done, next_td
    return q.values, curve


# %%
# GLIE with ε = 1/k
# -----------------
#
# Four agents, 300 000 games each:

glie_q, glie_curve = monte_carlo_control(300_000)
print("greedy action optimal in", ", ".join(f"{x:.1%}" for x in agreement(glie_q).tolist()), "of the clear-cut states")

# %%
# The agents have learned a lot -- stick on 17 and more, hit on 12-16 against a strong dealer card --
# but not the book's policy. Here is the first agent's greedy policy (black = hit) and
# :math:`\max_a Q(s, a)`, in the layout of the book's Figure 5.2:

env.render(values=glie_q[0].max(-1).values, policy=glie_q[0].argmax(-1),
           title="GLIE Monte-Carlo control, ε = 1/k, 300 000 episodes")
plt.show()

# %%
# The values look right, the policy is ragged, especially with a usable ace. The reason is in
# :math:`\varepsilon_k = 1/k`: it shrinks so fast that an agent explores in only about
# :math:`\sum_{k \le K} 1/k \approx \ln K` of its first :math:`K` episodes (here the first 1000 games,
# all played with :math:`k = 1`, are random, and after them ε is below 1/1000). So the agent decides
# early which action looks better in each state, from a handful of returns that are +1 or -1; from
# then on it rarely tries the other action again, and the estimate of that action stays where those
# first few games left it. States with a usable ace are rare (about one game in ten has one), so
# their first estimates are the noisiest, and their mistakes are the ones that stay. GLIE still converges -- exploration never stops, so every early
# mistake is corrected *eventually* -- but "eventually" is far beyond a million episodes here:
# ``python -m recipes mc_control --preset book --schedule episodes`` (10 agents) measures 80% agreement after
# 500 000 episodes per agent and the same after 10⁶, and its greedy policies lose 0.03 per game
# against the optimum.
#
# GLIE per state
# --------------
#
# The trouble is that ε = 1/k ends exploration for *every* state at the same time, whether a state has
# been seen a million times or twice. GLIE only asks that ε go to 0 in every state while every action
# is still tried infinitely often, and it can decay per state instead:
#
# .. math::
#
#    \varepsilon(s) = \frac{N_0}{N_0 + N(s)},
#
# with :math:`N(s)` the agent's visits of :math:`s` so far (the schedule of the course's Easy21
# assignment, :math:`N_0 = 100`). A common state soon becomes greedy, a rare one keeps exploring.
# :class:`~components.modules.StateVisitSchedule` counts the visits (``actor.count_visits(states)``
# in the loop above) and the actor asks it for the ε of each state it acts in:

sv_q, sv_curve = monte_carlo_control(1_000_000, exploration="per-state")
print("greedy action optimal in", ", ".join(f"{x:.1%}" for x in agreement(sv_q).tolist()), "of the clear-cut states")
env.render(values=sv_q[0].max(-1).values, policy=sv_q[0].argmax(-1),
           title="GLIE Monte-Carlo control, ε(s) = 100/(100 + N(s)), 10⁶ episodes")
plt.show()

# %%
# Much closer to the book. What it still gets wrong is where the two actions are worth nearly the
# same: the non-greedy action of a state gets only about :math:`\tfrac12 N_0 \ln(N(s)/N_0)` of its
# visits -- a few hundred returns of ±1, a standard error of about 0.05 -- so gaps between the two
# actions smaller than that are still a coin toss. ``python -m recipes mc_control --preset book`` (this
# schedule, 10 agents, 2·10⁶ episodes each) agrees with the optimum in about 97% of the states whose gap is at
# least 0.02, and in 99.7% of those whose gap is at least 0.1.
#
# Exploring starts
# ----------------
#
# The book computed Figure 5.2 differently, with **Monte-Carlo ES** (§5.3): every episode starts in
# a uniformly random state with a uniformly random first action, and the agent is greedy after
# that. Every pair is then tried in a fixed fraction of all episodes, however rare it is in real
# games and whatever the agent currently believes. (This needs the power to put the game in any
# state, ``env.set_state`` -- easy for a simulator, impossible at a real casino table.)

es_q, es_curve = monte_carlo_control(1_000_000, n_runs=2, n_games=2000, exploration="exploring-starts")
print("greedy action optimal in", ", ".join(f"{x:.1%}" for x in agreement(es_q).tolist()), "of the clear-cut states")
env.render(values=es_q[0].max(-1).values, policy=es_q[0].argmax(-1),
           title="Monte-Carlo ES, 1 000 000 episodes")
plt.show()

# %%
# And the exact answer, by value iteration on the model the agent never saw:

env.render(values=optimal.values, policy=optimal.policy, title="optimal policy and v* (value iteration)")
plt.show()

# %%
# The agent of Monte-Carlo ES found the book's policy: with a usable ace, stick on 19 to 21, and on 18
# unless the dealer shows a 9, a 10 or an ace; without one, hit up to 16 against a 7 or more, and
# stick from 13 against a 2 or 3 and from 12 against a 4, 5 or 6. Its values have the book's shape too: one plateau for
# the no-usable-ace hands below 17 that are bad whatever you do, a ridge at 20-21 and a drop where
# the dealer shows an ace. The few states where it may still disagree are near-ties, where both
# actions are worth almost the same and a million episodes cannot tell them apart.

fig, ax = plt.subplots(figsize=(6.4, 3.8))
for label, curve in (("GLIE, ε = 1/k", glie_curve), ("GLIE, ε(s) = N0/(N0 + N(s))", sv_curve),
                     ("exploring starts", es_curve)):
    episodes = torch.tensor([c[0] for c in curve])
    agree = torch.stack([c[1] for c in curve])  # [updates, runs]
    ax.plot(episodes, agree.mean(-1), label=label)
ax.set_xscale("log")
ax.set_xlabel("episodes per agent")
ax.set_ylabel("greedy action optimal\n(fraction of clear-cut states)")
ax.legend()
ax.grid(alpha=0.3)
fig.tight_layout()

# %%
# Running it as a recipe
# ----------------------
#
# ::
#
#     python -m recipes mc_control                                   # GLIE per state, 10 agents x 500 000 games
#     python -m recipes mc_control --preset book                     # ... x 2 000 000 games: the figures above
#     python -m recipes mc_control --preset book --schedule episodes # GLIE, ε = 1/k
#     python -m recipes mc_control --preset exploring-starts         # Monte-Carlo ES (Figure 5.2)
#     python -m recipes mc_control --preset book --schedule episodes --epsilon-scale 10000   # ε_k = min(1, 10⁴/k)
#     python -m recipes mc_control --task gridworld-4x3 --every-visit --envs-per-run 1 --episodes 2000
#
# How long each takes on a 2-core CPU is in the table of :doc:`../cli` ("Presets and how long
# commands take"). Each run writes ``config.json``, ``metrics.csv`` (the agreement with the optimal policy and the mean
# return, per window of episodes), ``summary.json`` (headline: the agreement on states that are not
# near-ties, and the exact value of the learned greedy policy), the pictures and a checkpoint.
