"""The contract of ActionValueLoss, the same for every value head: a Q-table, a linear head over tile
features, an MLP and a decoupled (DecQN) network.

For each head: the keys and shapes of the output, the update direction (one SGD step lowers the error
on that sample), ``td_error`` written into the input, the update mask, sum against mean, and the target
of every bootstrap (SARSA, Expected SARSA, Q-learning, double Q-learning; one-step and n-step) and every
correction (importance sampling, tree backup, Retrace, Watkins's Q(λ)) against a plain-Python
computation on a tiny trajectory (2 runs x 6 steps with a termination and a truncation).
"""

from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictSequential

from components.modules import TileCoder
from components.modules import MLPQ, DecoupledQ, LinearQ, QTable, TargetPolicy, joint_action_value
from components.objectives import BOOTSTRAPS, CORRECTIONS, ActionValueLoss

R, T, S, A, OBS, D, K = 2, 6, 5, 3, 3, 2, 3
HEADS = ["table", "tiles", "mlp", "decoupled"]
GAMMA, LMBDA, EPSILON = 0.9, 0.8, 0.3


# ---------------------------------------------------------------------------------------------- heads
def make_head(name: str, seed: int = 0):
    """A value network writing ``action_value`` and a function drawing observations ``[R, T, ...]``."""
    g = torch.Generator().manual_seed(seed)
    if name == "table":
        head = QTable(S, A, batch_shape=[R], init=torch.randn(R, S, A, generator=g, dtype=torch.float64),
                      dtype=torch.float64)
        return head, lambda gen: torch.randint(S, (R, T), generator=gen)
    if name == "tiles":
        tiles = TileCoder(torch.zeros(2), torch.ones(2), num_tilings=4, tiles_per_dim=3)
        linear = LinearQ(tiles.n_features, A, batch_shape=[R],
                         init=torch.randn(R, tiles.n_features, A, generator=g) * 0.3)
        return TensorDictSequential(tiles, linear), lambda gen: torch.rand(R, T, 2, generator=gen)
    torch.manual_seed(seed)
    head = MLPQ(OBS, A, (16,)) if name == "mlp" else DecoupledQ(OBS, D, K, (16,))
    return head, lambda gen: torch.randn(R, T, OBS, generator=gen)


def is_decoupled(name: str) -> bool:
    return name == "decoupled"


def q_values(net, observation, params=None) -> torch.Tensor:
    """``Q(s, ·)`` ``[R, T, A]`` (or ``[R, T, D, K]``) of ``net``, with ``params`` swapped in if given."""
    inputs = TensorDict({"observation": observation}, batch_size=[R, T])
    with torch.no_grad():
        if params is None:
            return net(inputs)["action_value"].double()
        with params.to_module(net):
            return net(inputs)["action_value"].double()


def trajectory(name: str, net, draw, seed: int = 1) -> TensorDict:
    """A trajectory ``[R, T]``: a termination at t = 2, a truncation at t = 4 (run 0 only), states that follow
    each other inside an episode, every other action greedy for the online network, random μ."""
    g = torch.Generator().manual_seed(seed)
    observation, next_observation = draw(g), draw(g)
    done = torch.zeros(R, T, dtype=torch.bool)
    terminated = torch.zeros(R, T, dtype=torch.bool)
    done[:, 2] = terminated[:, 2] = True
    done[0, 4] = True
    for t in range(T - 1):  # s_{t+1} is the next state of step t unless an episode ended
        keep = ~done[:, t]
        observation[keep, t + 1] = next_observation[keep, t]
    shape = (R, T, D) if is_decoupled(name) else (R, T)
    n_choices = K if is_decoupled(name) else A
    action = torch.randint(n_choices, shape, generator=g)
    greedy = q_values(net, observation).argmax(-1)
    action[:, ::2] = greedy[:, ::2]
    next_action = torch.randint(n_choices, shape, generator=g)
    behaviour = (0.2 + 0.7 * torch.rand(shape, generator=g)).log()  # log μ, per dimension if decoupled
    return TensorDict({
        "observation": observation, "action": action, "action_log_prob": behaviour,
        "next": TensorDict({
            "observation": next_observation, "action": next_action,
            "reward": torch.randn(R, T, 1, generator=g),
            "done": done.unsqueeze(-1), "terminated": terminated.unsqueeze(-1),
        }, batch_size=[R, T]),
    }, batch_size=[R, T])


# ---------------------------------------------------------------------------------------------- by hand
def value(row, a, decoupled):
    """Q(s, a) of one row: ``row[a]`` or DecQN's ``mean_d row[d][a_d]``."""
    if decoupled:
        return sum(row[d][a[d]] for d in range(len(row))) / len(row)
    return row[a]


def argmax(values):
    return max(range(len(values)), key=lambda i: (values[i], -i))  # the first of tied maxima, as torch


def greedy(row, decoupled):
    return [argmax(r) for r in row] if decoupled else argmax(row)


def epsilon_greedy(values, epsilon):
    best = argmax(values)
    return [epsilon / len(values) + (1 - epsilon) * (i == best) for i in range(len(values))]


def policy(row, decoupled, epsilon):
    """π(·|s) of the ε-greedy target policy, per dimension if decoupled (random values: no ties)."""
    return [epsilon_greedy(r, epsilon) for r in row] if decoupled else epsilon_greedy(row, epsilon)


def expectation(row, probs, decoupled):
    if decoupled:
        return sum(sum(p * q for p, q in zip(pd, qd)) for pd, qd in zip(probs, row)) / len(row)
    return sum(p * q for p, q in zip(probs, row))


def probability(probs, a, decoupled):
    return math.prod(probs[d][a[d]] for d in range(len(probs))) if decoupled else probs[a]


def hand_targets(td, online, online_next, evaluated, evaluated_next, *, bootstrap, decoupled, n_steps=1,
                 correction=None, epsilon=EPSILON):
    """The targets ``[R][T]`` by the lectures' formulas, with Q rows as nested lists.

    ``online`` / ``evaluated``: ``Q(s_t, ·)`` of the network that picks and of the one that evaluates
    (the same without double Q); ``*_next`` the same at ``s'_t``.
    """
    rewards = td["next", "reward"].squeeze(-1).tolist()
    done = td["next", "done"].squeeze(-1).tolist()
    terminated = td["next", "terminated"].squeeze(-1).tolist()
    actions, next_actions = td["action"].tolist(), td["next", "action"].tolist()
    mu = td["action_log_prob"].double()
    mu = (mu.sum(-1) if decoupled else mu).exp().tolist()
    online, online_next = online.tolist(), online_next.tolist()
    evaluated, evaluated_next = evaluated.tolist(), evaluated_next.tolist()

    def pi(row):  # the target policy at a state, from the picking network's row
        if bootstrap == "q_learning":
            choice = greedy(row, decoupled)
            return [[float(k == c) for k in range(len(row[0]))] for c in choice] if decoupled else \
                [float(k == choice) for k in range(len(row))]
        return policy(row, decoupled, epsilon)

    out = []
    for r in range(R):
        def b(t):  # b(s'_t), 0 after a termination
            if terminated[r][t]:
                return 0.0
            if bootstrap == "sarsa":
                return value(evaluated_next[r][t], next_actions[r][t], decoupled)
            return expectation(evaluated_next[r][t], pi(online_next[r][t]), decoupled)

        targets = [0.0] * T
        if correction is None:
            for t in range(T):
                g, k = 0.0, t
                while True:
                    g += GAMMA ** (k - t) * rewards[r][k]
                    if terminated[r][k]:
                        break
                    if done[r][k] or k == T - 1 or k == t + n_steps - 1:
                        g += GAMMA ** (k - t + 1) * b(k)
                        break
                    k += 1
                targets[t] = g
        else:
            for t in reversed(range(T)):
                if t == T - 1 or done[r][t]:
                    targets[t] = rewards[r][t] + GAMMA * b(t)
                    continue
                a_next = actions[r][t + 1]
                p = probability(pi(online[r][t + 1]), a_next, decoupled)
                rho = p / mu[r][t + 1]
                c = {"is": LMBDA * rho, "retrace": LMBDA * min(1.0, rho), "tree_backup": LMBDA * p,
                     "q_lambda": LMBDA * (p > 0)}[correction]
                following = targets[t + 1] - value(evaluated[r][t + 1], a_next, decoupled)
                targets[t] = rewards[r][t] + GAMMA * (b(t) + c * following)
        out.append(targets)
    return torch.tensor(out, dtype=torch.float64)


def make_loss(name, net, *, bootstrap="q_learning", double=False, correction=None, **options):
    if bootstrap == "expected_sarsa":
        family = "greedy" if correction == "q_lambda" else "epsilon_greedy"
        options["target_policy"] = TargetPolicy(family, **({"epsilon": EPSILON} if family != "greedy" else {}))
    return ActionValueLoss(net, bootstrap=bootstrap, gamma=GAMMA, lmbda=LMBDA, correction=correction,
                           double=double, delay_value=double, **options)


def perturb_target(loss):
    """Make w⁻ differ from w, so that a test can tell which network a value came from."""
    g = torch.Generator().manual_seed(99)
    with torch.no_grad():
        for p in loss.target_value_network_params.values(True, True):
            p.add_(0.3 * torch.randn(p.shape, generator=g, dtype=p.dtype))


def picking_and_evaluating_values(loss, net, td):
    """``Q(s_t, ·)``, ``Q(s'_t, ·)`` of the online network and of the one that evaluates: a perturbed target
    copy ``w⁻`` if the loss keeps one (so the test can tell them apart), else the online one."""
    online, online_next = q_values(net, td["observation"]), q_values(net, td["next", "observation"])
    if not loss.delay_value:
        return online, online_next, online, online_next
    perturb_target(loss)
    evaluated = q_values(net, td["observation"], loss.target_value_network_params)
    evaluated_next = q_values(net, td["next", "observation"], loss.target_value_network_params)
    assert not torch.allclose(evaluated_next, online_next)
    return online, online_next, evaluated, evaluated_next


# ---------------------------------------------------------------------------------------------- the contract
@pytest.mark.parametrize("name", HEADS)
def test_keys_shapes_and_the_priority_written_into_the_input(name):
    net, draw = make_head(name)
    td = trajectory(name, net, draw)
    out = make_loss(name, net, bootstrap="sarsa")(td)
    assert set(out.keys()) == {"loss_td", "td_error"}
    assert out["loss_td"].shape == () and out["td_error"].shape == (R, T)
    assert out["loss_td"].requires_grad and not out["td_error"].requires_grad
    torch.testing.assert_close(td["td_error"], out["td_error"].abs())
    torch.testing.assert_close(out["loss_td"], 0.5 * out["td_error"].pow(2).sum().to(out["loss_td"].dtype))


@pytest.mark.parametrize("name", HEADS)
@pytest.mark.parametrize("bootstrap", BOOTSTRAPS)
def test_one_sgd_step_lowers_the_error_on_that_sample(name, bootstrap):
    net, draw = make_head(name)
    td = trajectory(name, net, draw)
    loss = make_loss(name, net, bootstrap=bootstrap)
    targets = loss.targets(td.clone())
    before = loss(td.clone())["td_error"].pow(2).sum()
    optimizer = torch.optim.SGD(net.parameters(), lr=0.02)
    optimizer.zero_grad()
    loss(td.clone())["loss_td"].backward()
    optimizer.step()
    taken = joint_action_value(q_values(net, td["observation"]), td["action"], decoupled=is_decoupled(name))
    after = (targets.double() - taken).pow(2).sum()  # the same sample, the same (fixed) targets
    assert after < before.double()


@pytest.mark.parametrize("name", HEADS)
def test_the_update_mask_selects_the_steps_and_mean_divides_by_their_number(name):
    net, draw = make_head(name)
    td = trajectory(name, net, draw)
    mask = torch.tensor([[True, False, True, True, False, True], [False, True, True, False, True, False]])
    td["update_mask"] = mask
    loss_sum = make_loss(name, net)
    out = loss_sum(td.clone())
    assert (out["td_error"][~mask] == 0).all() and (out["td_error"][mask] != 0).all()
    torch.testing.assert_close(out["loss_td"], 0.5 * out["td_error"].pow(2).sum().to(out["loss_td"].dtype))
    mean = make_loss(name, net, reduction="mean")(td.clone())
    torch.testing.assert_close(mean["loss_td"], out["loss_td"] / mask.sum())
    unmasked = td.clone()
    del unmasked["update_mask"]
    torch.testing.assert_close(make_loss(name, net, reduction="mean")(unmasked)["loss_td"],
                               make_loss(name, net)(unmasked.clone())["loss_td"] / (R * T))
    # one-step targets: a masked step's reward changes nothing that is updated, an updated step's does
    changed = td.clone()
    changed["next", "reward"][0, 1] += 5.0
    torch.testing.assert_close(loss_sum(changed)["loss_td"], out["loss_td"])
    changed["next", "reward"][0, 0] += 5.0
    assert not torch.allclose(loss_sum(changed)["loss_td"], out["loss_td"])


@pytest.mark.parametrize("name", HEADS)
def test_priority_weights_multiply_each_step_and_huber_is_the_smooth_l1(name):
    net, draw = make_head(name)
    td = trajectory(name, net, draw)
    plain = make_loss(name, net, reduction="mean")(td.clone())
    weighted = td.clone()
    weights = torch.arange(R * T, dtype=torch.float32).reshape(R, T) / 10
    weighted["priority_weight"] = weights
    per_step = 0.5 * plain["td_error"].pow(2)
    torch.testing.assert_close(make_loss(name, net, reduction="mean")(weighted)["loss_td"],
                               (per_step * weights.to(per_step.dtype)).mean().to(plain["loss_td"].dtype))
    delta = plain["td_error"]
    huber = torch.where(delta.abs() < 1, 0.5 * delta ** 2, delta.abs() - 0.5).mean()
    torch.testing.assert_close(make_loss(name, net, reduction="mean", loss_function="smooth_l1")(td.clone())["loss_td"],
                               huber.to(plain["loss_td"].dtype))


@pytest.mark.parametrize("name", HEADS)
@pytest.mark.parametrize("bootstrap, double", [("sarsa", False), ("expected_sarsa", False), ("q_learning", False),
                                               ("q_learning", True), ("expected_sarsa", True)])
@pytest.mark.parametrize("n_steps", [1, 3])
def test_each_bootstrap_gives_the_target_by_hand(name, bootstrap, double, n_steps):
    net, draw = make_head(name)
    td = trajectory(name, net, draw)
    loss = make_loss(name, net, bootstrap=bootstrap, double=double, n_steps=n_steps)
    expected = hand_targets(td, *picking_and_evaluating_values(loss, net, td), bootstrap=bootstrap,
                            decoupled=is_decoupled(name), n_steps=n_steps)
    torch.testing.assert_close(loss.targets(td.clone()).double(), expected, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("name", HEADS)
@pytest.mark.parametrize("correction", CORRECTIONS)
@pytest.mark.parametrize("bootstrap, double", [("expected_sarsa", False), ("q_learning", False), ("q_learning", True)])
def test_each_correction_gives_the_lambda_return_by_hand(name, correction, bootstrap, double):
    net, draw = make_head(name)
    td = trajectory(name, net, draw)
    loss = make_loss(name, net, bootstrap=bootstrap, double=double, correction=correction)
    epsilon = 0.0 if correction == "q_lambda" else EPSILON  # Watkins's Q(λ): the greedy target policy
    expected = hand_targets(td, *picking_and_evaluating_values(loss, net, td), bootstrap=bootstrap,
                            decoupled=is_decoupled(name), correction=correction, epsilon=epsilon)
    torch.testing.assert_close(loss.targets(td.clone()).double(), expected, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("name", HEADS)
def test_options_that_exclude_each_other_are_refused_by_name(name):
    net, _ = make_head(name)
    for kwargs, message in [
        (dict(bootstrap="watkins"), "bootstrap must be one of"),
        (dict(correction="vtrace"), "correction must be one of"),
        (dict(correction="retrace", bootstrap="sarsa"), "bootstrap='expected_sarsa'"),
        (dict(correction="retrace", n_steps=3), "exclude each other"),
        (dict(double=True, bootstrap="sarsa"), "double=True"),
        (dict(target_policy=TargetPolicy("greedy")), "target_policy applies to bootstrap='expected_sarsa'"),
        (dict(bootstrap="expected_sarsa", target_policy=lambda q: q.softmax(-1)), "must be a components.modules.TargetPolicy"),
        (dict(loss_function="l1"), "loss_function must be one of"),
        (dict(reduction="max"), "reduction must be one of"),
    ]:
        with pytest.raises(ValueError, match=message):
            ActionValueLoss(net, **kwargs)
