"""REINFORCE's gradient estimate is unbiased (S&B §13.3, eq. 13.8) and a baseline keeps it so while lowering its
variance (§13.4): the mean of many one-episode estimates, each run's own gradient of PolicyGradientLoss
(reduction="sum" over runs with per-run parameters), equals the exact ∇J of components.planning within a few
standard errors of the sample, on the short corridor and on a random finite MDP with γ < 1 (where the γ^t
factor matters: without it the mean misses ∇J by many standard errors)."""

from __future__ import annotations

import torch
from tensordict.nn import TensorDictSequential

from components.envs import FiniteMDP, make_env
from components.envs.model import FiniteModel
from components.loops import play_episodes
from components.loops.policy_agents import build_policy_agents, corridor_action_features
from components.modules import VTable, policy_head, softmax_table_policy
from components.objectives import PolicyGradientLoss
from components.planning import exact_policy_gradient, policy_state_values

Z = 4.0  # standard errors allowed


def per_run_estimates(loss, trajectory, parameter):
    """``[n_runs, ...]``: every run's REINFORCE estimate of ∇J (minus the gradient of its loss term)."""
    (grad,) = torch.autograd.grad(loss(trajectory.clone())["loss_actor"], parameter)
    return -grad


def z_scores(estimates, exact):
    mean = estimates.mean(0)
    se = estimates.std(0) / estimates.shape[0] ** 0.5
    return (mean - exact) / se, se


# ----------------------------------------------------------------------------- the short corridor
def corridor_gradient(p_right):
    """The exact ∇_θ J of the book's parameterisation (x(s, right) = [1, 0], x(s, left) = [0, 1]) at π(right) = p."""
    model = make_env("short-corridor").model
    theta = torch.tensor([torch.logit(torch.tensor(p_right)).item(), 0.0], dtype=torch.float64)

    def probabilities(theta):
        pi = torch.softmax(theta, -1)  # [p(right), p(left)]
        return torch.stack([pi[1], pi[0]]).expand(model.n_states, 2)  # the env's actions: 0 left, 1 right

    return theta, exact_policy_gradient(model, probabilities, theta)[1]


def test_reinforce_on_the_short_corridor_is_unbiased():
    torch.manual_seed(0)
    n, p = 6000, 0.3
    agents = build_policy_agents("short-corridor", n, seed=1, p_init=p)
    theta, exact = corridor_gradient(p)
    head = agents.actor_head
    torch.testing.assert_close(torch.softmax(head.theta.detach()[0].double(), -1)[0], torch.tensor(p, dtype=torch.float64))
    trajectory, _ = play_episodes(agents.env, agents.actor, max_steps=10_000)
    estimates = per_run_estimates(PolicyGradientLoss(agents.actor, gamma=1.0), trajectory, head.weight).squeeze(-1)
    z, se = z_scores(estimates.double(), exact)
    assert (se < exact.abs() / 5).all()  # the test can see a wrong gradient
    assert z.abs().max() < Z, (estimates.mean(0), exact, se)
    # The estimate is the gradient in θ's own direction: θ_right − θ_left rises (J increases with p below p*).
    assert exact[0] > 0 > exact[1]


def test_a_constant_baseline_on_the_corridor_keeps_the_mean_and_lowers_the_variance():
    torch.manual_seed(1)
    n, p = 6000, 0.3
    agents = build_policy_agents("short-corridor", n, seed=2, p_init=p, baseline=True)
    _, exact = corridor_gradient(p)
    head = agents.actor_head
    critic_table = agents.critic[-1].table
    with torch.no_grad():  # v̂ = v_π(start) everywhere: a constant, as the corridor's critic can only be
        critic_table.fill_((2 * p - 4) / (p * (1 - p)))
    trajectory, _ = play_episodes(agents.env, agents.actor, max_steps=10_000)
    plain = per_run_estimates(PolicyGradientLoss(agents.actor, gamma=1.0), trajectory, head.weight).squeeze(-1).double()
    based = per_run_estimates(PolicyGradientLoss(agents.actor, agents.critic, gamma=1.0), trajectory,
                              head.weight).squeeze(-1).double()
    z, _ = z_scores(based, exact)
    assert z.abs().max() < Z
    # Same episodes: the baseline's term Σ_t b ∇ ln π(A_t) has mean 0 (paired, so a small bias would show) ...
    z_difference, _ = z_scores(based - plain, torch.zeros(2, dtype=torch.float64))
    assert z_difference.abs().max() < Z
    # ... and the estimates vary much less (the returns' common part, ~v_π, is gone).
    assert based.var(0).sum() < 0.5 * plain.var(0).sum()


# ----------------------------------------------------------------------------- a random finite MDP, γ < 1
def random_mdp(S=5, A=3, seed=0):
    generator = torch.Generator().manual_seed(seed)  # (P comes from torch's global generator, seeded by the caller)
    P = torch.distributions.Dirichlet(torch.ones(S)).sample((S, A))  # [S, A, S]
    R = torch.randn(S, A, S, generator=generator)
    terminal = torch.zeros(S, dtype=torch.bool)
    terminal[-1] = True
    P[..., -1] += 0.3  # every step ends the episode with probability ≥ 0.3 / 1.3: short episodes
    P = P / P.sum(-1, keepdim=True)
    initial = torch.tensor([0.4, 0.3, 0.2, 0.1, 0.0])
    return FiniteModel.from_tensors(P, R, terminal, initial, gamma=0.9)


def random_mdp_episodes(n, seed, baseline_values=None):
    torch.manual_seed(seed)
    model = random_mdp(seed=seed)
    theta = torch.randn(model.n_states, model.n_actions)
    actor = softmax_table_policy(model.n_states, model.n_actions, [n], init=theta.expand(n, -1, -1).clone())
    env = FiniteMDP(model, batch_size=[n], seed=seed)
    trajectory, _ = play_episodes(env, actor, max_steps=500)
    _, exact = exact_policy_gradient(model, lambda t: torch.softmax(t, -1), theta.double())
    return model, theta, actor, trajectory, exact


def test_reinforce_on_a_random_mdp_is_unbiased_with_the_gamma_t_factor():
    n = 20_000
    model, theta, actor, trajectory, exact = random_mdp_episodes(n, seed=3)
    table = policy_head(actor).table
    booked = per_run_estimates(PolicyGradientLoss(actor, gamma=0.9, discount_steps=True), trajectory, table).double()
    z, se = z_scores(booked, exact)
    live = ~model.terminal  # the terminal state's preferences get no gradient (never acted in)
    assert z[live].abs().max() < Z, z
    assert booked[:, model.terminal].abs().max() == 0
    # Without γ^t the estimator is biased for J = Σ d0 v_π (TorchRL's and most codes' choice): the test sees it.
    undiscounted = per_run_estimates(PolicyGradientLoss(actor, gamma=0.9, discount_steps=False), trajectory,
                                     table).double()
    z_wrong, _ = z_scores(undiscounted, exact)
    assert z_wrong[live].abs().max() > 2 * Z


def test_a_state_value_baseline_on_a_random_mdp_keeps_the_mean_and_lowers_the_variance():
    n = 20_000
    model, theta, actor, trajectory, exact = random_mdp_episodes(n, seed=4)
    table = policy_head(actor).table
    v = policy_state_values(model, torch.softmax(theta.double(), -1))  # the exact v_π: the best state baseline
    critic = VTable(model.n_states, [n], init=v.float().expand(n, -1).clone())
    plain = per_run_estimates(PolicyGradientLoss(actor, gamma=0.9), trajectory, table).double()
    based = per_run_estimates(PolicyGradientLoss(actor, critic, gamma=0.9), trajectory, table).double()
    live = ~model.terminal
    z, _ = z_scores(based, exact)
    assert z[live].abs().max() < Z
    z_difference, _ = z_scores((based - plain)[:, live], torch.zeros_like(exact[live]))
    assert z_difference.abs().max() < Z
    assert based.var(0).sum() < plain.var(0).sum()


def test_corridor_features_are_the_books():
    features = corridor_action_features()
    from tensordict import TensorDict

    td = features(TensorDict({"observation": torch.tensor([0, 1, 2])}, batch_size=[3]))
    assert td["action_features"][1].tolist() == [[0.0, 1.0], [1.0, 0.0]]  # x(s, left), x(s, right)
    assert td["state_feature"].tolist() == [0, 0, 0]
    assert isinstance(build_policy_agents("short-corridor", 2, baseline=True).critic, TensorDictSequential)


def test_the_preference_floor_bounds_the_probabilities_and_passes_the_softmax_gradient_through():
    """PreferenceFloor(ε): with two actions min π ≥ ε (the reference code's floor), preferences inside the floor
    unchanged, and ∇ ln π(a) = x(a) − π_floored (the softmax's score function at the floored probabilities)."""
    from tensordict import TensorDict

    from components.modules import PreferenceFloor

    floor = PreferenceFloor(0.05)
    logits = torch.tensor([[0.0, 5.0], [0.3, -0.2], [-4.0, 4.0]], requires_grad=True)
    out = floor(TensorDict({"logits": logits}, batch_size=[3]))["logits"]
    probabilities = torch.softmax(out, -1)
    torch.testing.assert_close(probabilities[0], torch.tensor([0.05, 0.95]))
    torch.testing.assert_close(out[1], logits[1])  # inside the floor: untouched
    torch.testing.assert_close(probabilities[2], torch.tensor([0.05, 0.95]))
    action = torch.tensor([0, 1, 0])
    log_pi = torch.log_softmax(out, -1).gather(-1, action.unsqueeze(-1)).sum()
    (grad,) = torch.autograd.grad(log_pi, logits)
    expected = torch.nn.functional.one_hot(action, 2).float() - probabilities.detach()
    torch.testing.assert_close(grad, expected)
