"""TRPO's pieces (components.objectives.trust_region): conjugate gradient on a known system, the Fisher-vector
product against the closed-form Fisher matrix of a linear Gaussian policy, the exact KLs, and the update:
every accepted step inside the KL radius with a better surrogate, a rejected line search leaving the policy
as it was."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torch.nn.utils import parameters_to_vector
from torchrl.envs.utils import ExplorationType, set_exploration_type

from components.modules.policies import gaussian_policy, mlp_categorical_policy
from components.objectives.trust_region import (
    TrustRegionUpdate,
    conjugate_gradient,
    fisher_vector_product,
    policy_kl,
)


def spd_matrix(n: int, seed: int) -> torch.Tensor:
    generator = torch.Generator().manual_seed(seed)
    m = torch.randn(n, n, generator=generator, dtype=torch.float64)
    return m @ m.T + 0.5 * torch.eye(n, dtype=torch.float64)


def test_conjugate_gradient_solves_a_symmetric_positive_definite_system_in_n_iterations():
    a = spd_matrix(12, 0)
    b = torch.randn(12, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    x = conjugate_gradient(lambda v: a @ v, b, iterations=12, residual_tol=0.0)
    torch.testing.assert_close(x, torch.linalg.solve(a, b), rtol=1e-6, atol=1e-8)
    # fewer iterations: an approximation whose residual is smaller than b's (what TRPO's 10 iterations give)
    rough = conjugate_gradient(lambda v: a @ v, b, iterations=3)
    assert 0 < (a @ rough - b).norm() < b.norm()


def test_conjugate_gradient_refuses_bad_arguments():
    with pytest.raises(ValueError, match="iterations"):
        conjugate_gradient(lambda v: v, torch.ones(3), iterations=0)
    with pytest.raises(ValueError, match="b must be a 1-d floating tensor"):
        conjugate_gradient(lambda v: v, torch.ones(3, 2))
    with pytest.raises(ValueError, match="residual_tol"):
        conjugate_gradient(lambda v: v, torch.ones(3), residual_tol=-1.0)


def linear_gaussian_batch(n: int = 64, features: int = 3, action_dim: int = 2, seed: int = 0):
    torch.manual_seed(seed)
    actor = gaussian_policy(features, action_dim, network="linear", std="parameter", std_init=0.7,
                            init=torch.randn(features, action_dim) * 0.3, dtype=torch.float64)
    batch = TensorDict({"features": torch.randn(n, features, dtype=torch.float64)}, [n])
    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
        actor(batch)
    batch.set("advantage", torch.randn(n, dtype=torch.float64))
    return actor, batch


def test_fisher_vector_product_equals_the_closed_form_fisher_of_a_linear_gaussian():
    """μ(s) = Wᵀx(s), σ = exp(log_std) state-independent: the Fisher matrix of the batch-averaged policy is
    block-diagonal, mean_s x xᵀ / σ_d² for column d of W and 2 for every log σ_d (Normal's Fisher in log σ)."""
    actor, batch = linear_gaussian_batch()
    update = TrustRegionUpdate(actor)
    with torch.no_grad():
        old = update._head_outputs(batch).detach()
    names = [name for name, _ in actor.named_parameters()]
    assert names == ["module.0.log_std", "module.0.mean.weight"]
    log_std, weight = (dict(actor.named_parameters())[n] for n in names)
    v = torch.randn(parameters_to_vector(update.parameters).numel(), dtype=torch.float64,
                    generator=torch.Generator().manual_seed(3))
    damping = 0.1
    product = fisher_vector_product(lambda: update.mean_kl(batch, old), update.parameters, v, damping=damping)

    v_log_std, v_weight = v[:2], v[2:].reshape(weight.shape)
    x = batch.get("features")
    sigma2 = torch.exp(2 * log_std.detach())
    expected_weight = (x.T @ x / len(x)) @ v_weight / sigma2  # [F, D]: column d scaled by 1/σ_d²
    expected = torch.cat([2 * v_log_std, expected_weight.reshape(-1)]) + damping * v
    torch.testing.assert_close(product, expected, rtol=1e-9, atol=1e-12)


def test_policy_kl_is_the_closed_form_of_both_policy_kinds():
    logits_old, logits_new = torch.randn(5, 4), torch.randn(5, 4)
    expected = torch.distributions.kl_divergence(torch.distributions.Categorical(logits=logits_old),
                                                 torch.distributions.Categorical(logits=logits_new))
    got = policy_kl(TensorDict({"logits": logits_old}, [5]), TensorDict({"logits": logits_new}, [5]))
    torch.testing.assert_close(got, expected)
    loc_old, loc_new, scale_old, scale_new = torch.randn(5, 2), torch.randn(5, 2), torch.rand(5, 2) + 0.1, torch.rand(5, 2) + 0.1
    normal = torch.distributions.kl_divergence(torch.distributions.Normal(loc_old, scale_old),
                                               torch.distributions.Normal(loc_new, scale_new)).sum(-1)
    got = policy_kl(TensorDict({"loc": loc_old, "scale": scale_old}, [5]),
                    TensorDict({"loc": loc_new, "scale": scale_new}, [5]))
    torch.testing.assert_close(got, normal)
    with pytest.raises(KeyError, match="logits' or 'loc' and 'scale'"):
        policy_kl(TensorDict({"x": loc_old}, [5]), TensorDict({"x": loc_new}, [5]))


def categorical_batch(seed: int, n: int = 128):
    torch.manual_seed(seed)
    actor = mlp_categorical_policy(4, 3, hidden=(16, 16))
    batch = TensorDict({"observation": torch.randn(n, 4)}, [n])
    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
        actor(batch)
    batch.set("advantage", torch.randn(n))
    return actor, batch


@pytest.mark.parametrize("make", [linear_gaussian_batch, categorical_batch])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_an_accepted_step_stays_inside_the_kl_radius_and_improves_the_surrogate(make, seed):
    actor, batch = make(seed=seed)
    update = TrustRegionUpdate(actor, max_kl=0.01)
    before = parameters_to_vector(update.parameters).detach().clone()
    with torch.no_grad():
        old = update._head_outputs(batch).detach()
        old_surrogate = float(update.surrogate(batch))
    assert old_surrogate == pytest.approx(float(batch.get("advantage").mean()), abs=1e-6)  # ratio 1 at θ_old
    result = update.step(batch)
    assert result.accepted and 0 <= result.backtracks <= update.max_backtracks
    after = parameters_to_vector(update.parameters).detach()
    assert not torch.equal(before, after)
    with torch.no_grad():
        kl = float(update.mean_kl(batch, old))
        gain = float(update.surrogate(batch)) - old_surrogate
    assert kl <= 0.01 * (1 + 1e-6) and kl == pytest.approx(result.kl, rel=1e-5)
    assert gain > 0 and gain == pytest.approx(result.improvement, rel=1e-4)
    # the full natural-gradient step is scaled to the edge of the trust region: ½ ΔθᵀFΔθ = δ, so the exact KL
    # of the accepted step is of the order of δ (not a tiny step)
    assert kl > 0.01 * update.backtrack_ratio ** (2 * result.backtracks) / 4


def test_a_rejected_line_search_leaves_the_policy_unchanged(monkeypatch):
    actor, batch = categorical_batch(seed=0)
    update = TrustRegionUpdate(actor, max_kl=0.01, max_backtracks=3)
    before = {k: v.detach().clone() for k, v in actor.state_dict().items()}
    real = update.mean_kl

    def every_candidate_too_far(batch_, old):
        kl = real(batch_, old)
        return kl if torch.is_grad_enabled() else kl + 1.0  # the Fisher products see the true KL

    monkeypatch.setattr(update, "mean_kl", every_candidate_too_far)
    result = update.step(batch)
    assert not result.accepted and result.backtracks == 4 and result.kl == 0.0
    for key, value in actor.state_dict().items():
        assert torch.equal(value, before[key]), key


def test_zero_advantages_take_no_step():
    actor, batch = categorical_batch(seed=0)
    batch.set("advantage", torch.zeros(batch.numel()))
    before = parameters_to_vector(actor.parameters()).detach().clone()
    result = TrustRegionUpdate(actor).step(batch)
    assert not result.accepted and torch.equal(parameters_to_vector(actor.parameters()).detach(), before)


def test_a_bounded_gaussian_policy_takes_a_step_too():
    """A tanh-squashed Gaussian's log-probability includes the Jacobian; its KL is the Gaussian's (see the module)."""
    torch.manual_seed(0)
    actor = gaussian_policy(4, 1, network="mlp", hidden=(16, 16), low=-1.0, high=1.0)
    batch = TensorDict({"observation": torch.randn(64, 4)}, [64])
    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
        actor(batch)
    assert (batch.get("action").abs() < 1).all()
    batch.set("advantage", batch.get("action").squeeze(-1))  # reward pushing right
    update = TrustRegionUpdate(actor, max_kl=0.02)
    with torch.no_grad():
        loc_before = update._head_outputs(batch).get("loc").mean()
    result = update.step(batch)
    assert result.accepted and result.kl <= 0.02 * (1 + 1e-6)
    with torch.no_grad():
        loc_after = update._head_outputs(batch).get("loc").mean()
    assert loc_after > loc_before + 0.01  # the mean moved towards the rewarded side


def test_bad_arguments_are_named():
    actor, _ = categorical_batch(seed=0, n=4)
    for kwargs, name in [({"max_kl": 0}, "max_kl"), ({"damping": -1}, "damping"), ({"backtrack_ratio": 1.0},
                         "backtrack_ratio"), ({"cg_iterations": 0}, "cg_iterations"), ({"max_backtracks": -1},
                                                                                         "max_backtracks")]:
        with pytest.raises(ValueError, match=name):
            TrustRegionUpdate(actor, **kwargs)


def test_fit_critic_regresses_the_value_targets():
    torch.manual_seed(0)
    from components.modules import MLPQ

    critic = MLPQ(2, 1, (16,), observation_key="observation", action_value_key="state_value")
    x = torch.randn(256, 2)
    batch = TensorDict({"observation": x, "value_target": (x[:, :1] - 2 * x[:, 1:])}, [256])
    optimizer = torch.optim.Adam(critic.parameters(), lr=0.01)
    first = TrustRegionUpdate.fit_critic(critic, batch, optimizer, epochs=1)
    last = TrustRegionUpdate.fit_critic(critic, batch, optimizer, epochs=30, generator=torch.Generator().manual_seed(0))
    assert last < first / 5
    with pytest.raises(ValueError, match="empty"):
        TrustRegionUpdate.fit_critic(critic, TensorDict({"observation": torch.zeros(0, 2),
                                                         "value_target": torch.zeros(0, 1)}, [0]), optimizer)
