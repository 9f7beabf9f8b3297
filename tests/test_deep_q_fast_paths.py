"""The fast paths of a DQN gradient step compute what TorchRL's slower ones do: FusedSoftUpdate against
SoftUpdate, the action-value loss's linked target network against TorchRL's ``to_module`` swap, and the
replay keys (``ActionValueLoss.in_keys``) against what the loss reads."""

import copy

import pytest
import torch
from tensordict import TensorDict
from torchrl.objectives import SoftUpdate

from components.modules import DecoupledQ, MLPQ
from components.objectives import ActionValueLoss, DeepQLoss, FusedSoftUpdate


def _perturb(loss, amount=0.1):
    with torch.no_grad():
        for i, parameter in enumerate(loss.parameters()):
            parameter.add_(amount * (i + 1) * torch.randn_like(parameter))


@pytest.mark.parametrize("tau", [0.005, 0.3, 1.0])
def test_fused_soft_update_gives_bitwise_the_weights_of_torchrls(tau):
    torch.manual_seed(0)
    network = MLPQ(4, 3, (16, 16))
    ours, theirs = DeepQLoss(network), DeepQLoss(copy.deepcopy(network))
    fused, reference = FusedSoftUpdate(ours, tau=tau), SoftUpdate(theirs, tau=tau)
    for _ in range(5):
        torch.manual_seed(1)
        _perturb(ours)
        torch.manual_seed(1)
        _perturb(theirs)
        fused.step()
        reference.step()
    ours_target = ours.target_value_network_params.flatten_keys()
    theirs_target = theirs.target_value_network_params.flatten_keys()
    assert set(ours_target.keys()) == set(theirs_target.keys())
    for key in ours_target.keys():
        assert torch.equal(ours_target[key], theirs_target[key]), key
    # and it did move the target: w⁻ differs from its initial copy
    assert not torch.equal(ours_target["advantage.weight"], DeepQLoss(MLPQ(4, 3, (16, 16))).target_value_network_params.flatten_keys()["advantage.weight"])


def test_fused_soft_update_follows_tensors_that_were_replaced():
    """``loss.to(dtype)`` replaces every tensor: the updater gathers the new ones instead of updating stale copies."""
    loss = DeepQLoss(MLPQ(4, 2, (8,)))
    updater = FusedSoftUpdate(loss, tau=0.5)
    updater.step()
    loss.to(torch.float64)
    _perturb(loss)
    updater.step()
    online = loss.value_network_params.flatten_keys()
    target = loss.target_value_network_params.flatten_keys()
    assert target["advantage.weight"].dtype == torch.float64
    updater.step()  # w⁻ moves half-way again: distance halves
    before = (online["advantage.weight"] - target["advantage.weight"]).abs().sum()
    updater.step()
    after = (online["advantage.weight"] - target["advantage.weight"]).abs().sum()
    torch.testing.assert_close(after, before / 2)


def _swapped_target_values(loss, observation):
    """Q(s, ·; w⁻) the TorchRL way: swap the target weights into the network for the call."""
    with loss.target_value_network_params.to_module(loss.value_network):
        inputs = TensorDict(observation=observation, batch_size=observation.shape[:-1])
        return loss.value_network(inputs)["action_value"]


@pytest.mark.parametrize("network", [MLPQ(4, 3, (16, 16)), DecoupledQ(4, 2, 3, (16,))], ids=["joint", "decoupled"])
def test_the_linked_target_network_computes_the_target_weights_values_after_updates_and_loads(network):
    torch.manual_seed(0)
    loss = DeepQLoss(network)
    updater = FusedSoftUpdate(loss, tau=0.2)
    observation = torch.randn(7, 4)

    def check():
        ours = loss._action_values(observation, [7], target=True)
        assert torch.equal(ours, _swapped_target_values(loss, observation))
        assert not torch.equal(ours, loss._action_values(observation, [7]))  # not the online values

    _perturb(loss)
    updater.step()
    check()
    saved = copy.deepcopy(loss.state_dict())
    _perturb(loss)
    updater.step()
    check()
    loss.load_state_dict(saved)  # a resume: the loaded w⁻ is what the target computes with
    check()
    assert torch.equal(loss._action_values(observation, [7], target=True),
                       _swapped_target_values(loss, observation))
    # the copy adds no parameters and nothing to the state dict
    assert sum(p.numel() for p in loss.parameters()) == sum(p.numel() for p in network.parameters())
    assert set(loss.state_dict()) == set(saved)


def test_a_loss_on_a_plain_tensordict_module_keeps_torchrls_path():
    """A value network without ``action_values`` (any TensorDict module) still gets the target weights."""
    from tensordict.nn import TensorDictModule

    torch.manual_seed(0)
    module = TensorDictModule(torch.nn.Linear(4, 3), in_keys=["observation"], out_keys=["action_value"])
    loss = DeepQLoss(module)
    updater = FusedSoftUpdate(loss, tau=0.5)
    _perturb(loss)
    updater.step()
    observation = torch.randn(5, 4)
    assert torch.equal(loss._action_values(observation, [5], target=True), _swapped_target_values(loss, observation))


def _transitions(n=6, n_actions=3):
    return TensorDict({
        "observation": torch.randn(n, 1, 4), "action": torch.randint(n_actions, (n, 1)),
        "action_log_prob": torch.full((n, 1), -1.0), "action_probs": torch.full((n, 1, n_actions), 1 / n_actions),
        "next": {"observation": torch.randn(n, 1, 4), "reward": torch.randn(n, 1, 1),
                 "done": torch.zeros(n, 1, 1, dtype=torch.bool), "terminated": torch.zeros(n, 1, 1, dtype=torch.bool),
                 "action": torch.randint(n_actions, (n, 1)), "action_probs": torch.full((n, 1, n_actions), 1 / n_actions)},
    }, batch_size=[n, 1])


@pytest.mark.parametrize("options", [
    dict(bootstrap="q_learning"),
    dict(bootstrap="q_learning", n_steps=3),
    dict(bootstrap="sarsa"),
    dict(bootstrap="expected_sarsa"),
    dict(bootstrap="q_learning", correction="retrace"),
    dict(bootstrap="expected_sarsa", correction="tree_backup"),
], ids=["q_learning", "n_step", "sarsa", "expected_sarsa", "retrace", "tree_backup"])
def test_in_keys_are_exactly_what_the_loss_reads(options):
    """The loss runs on a batch holding its ``in_keys`` only, and fails without any one of them: what a replay
    memory may drop and what it must keep."""
    loss = ActionValueLoss(MLPQ(4, 3, (8,)), gamma=0.9, **options)
    batch = _transitions().select(*loss.in_keys)
    loss(batch.clone())  # enough
    for key in loss.in_keys:
        with pytest.raises((KeyError, RuntimeError)):
            loss(batch.exclude(key))


def _slices(n_slices=6, length=5, n_actions=3, decoupled_dims=None, seed=0):
    """Replayed slices ``[S, L]``: consecutive steps (next observation = the following observation), the
    first two slices ending their episode at the last step (one terminated, one truncated)."""
    generator = torch.Generator().manual_seed(seed)
    states = torch.randn(n_slices, length + 1, 4, generator=generator)
    action_shape = (n_slices, length) + ((decoupled_dims,) if decoupled_dims else ())
    done = torch.zeros(n_slices, length, 1, dtype=torch.bool)
    terminated = torch.zeros_like(done)
    done[:2, -1] = True
    terminated[0, -1] = True
    return TensorDict({
        "observation": states[:, :-1], "action": torch.randint(n_actions, action_shape, generator=generator),
        "priority_weight": torch.rand(n_slices, length, generator=generator) + 0.5,
        "next": {"observation": states[:, 1:], "reward": torch.randn(n_slices, length, 1, generator=generator),
                 "done": done, "terminated": terminated,
                 "action_probs": torch.softmax(torch.randn(n_slices, length, n_actions, generator=generator), -1)},
    }, batch_size=[n_slices, length])


@pytest.mark.parametrize("head", ["joint", "decoupled"])
@pytest.mark.parametrize("options", [
    dict(n_steps=3, double=True, loss_function="smooth_l1"),
    dict(n_steps=3, double=False, loss_function="l2"),
    dict(n_steps=2, double=True, loss_function="l2", reduction="sum"),
    dict(n_steps=1, double=True, loss_function="smooth_l1"),
], ids=["3-step double huber", "3-step l2", "2-step sum", "1-step"])
def test_running_the_networks_on_the_updated_steps_only_gives_the_full_passes_numbers(head, options):
    """The dqn recipe's slices: with the update mask of complete n-step returns, the loss that runs the
    networks on the updated steps and the bootstrap states only has the loss, the gradient and the TD
    errors of the loss that runs them on every step and masks afterwards."""
    from components.data import complete_returns_mask

    torch.manual_seed(0)
    network = MLPQ(4, 3, (16, 16)) if head == "joint" else DecoupledQ(4, 2, 3, (16, 16))
    # (two losses over copies of one network: a deepcopy of a loss would unlink its network from its parameters)
    fast, full = DeepQLoss(network, gamma=0.9, **options), DeepQLoss(copy.deepcopy(network), gamma=0.9, **options)
    full.gather_updated_steps = False
    for loss in (fast, full):  # the same online weights, apart from the target weights
        torch.manual_seed(1)
        _perturb(loss)
    batch = _slices(decoupled_dims=2 if head == "decoupled" else None)
    # (for one-step targets every step is complete: mask as for 3-step returns, so that some are left out)
    batch["update_mask"] = complete_returns_mask(batch["next", "done"], max(options["n_steps"], 3))
    assert not batch["update_mask"].all() and batch["update_mask"].any()
    out_fast, out_full = fast(batch.clone()), full(batch.clone())
    torch.testing.assert_close(out_fast["loss_td"], out_full["loss_td"], rtol=1e-6, atol=1e-7)
    torch.testing.assert_close(out_fast["td_error"], out_full["td_error"], rtol=1e-6, atol=1e-6)
    assert (out_fast["td_error"][~batch["update_mask"]] == 0).all()
    out_fast["loss_td"].backward()
    out_full["loss_td"].backward()
    for (name, a), b in zip(fast.named_parameters(), full.parameters()):
        torch.testing.assert_close(a.grad, b.grad, rtol=1e-5, atol=1e-7, msg=name)


def test_expected_sarsa_with_given_probabilities_on_updated_steps_only_matches_the_full_passes():
    from components.data import complete_returns_mask

    torch.manual_seed(0)
    network = MLPQ(4, 3, (8,))
    fast, full = (ActionValueLoss(net, bootstrap="expected_sarsa", gamma=0.9, n_steps=2, delay_value=True,
                                  reduction="mean") for net in (network, copy.deepcopy(network)))
    full.gather_updated_steps = False
    batch = _slices()
    batch["update_mask"] = complete_returns_mask(batch["next", "done"], 2)
    torch.testing.assert_close(fast(batch.clone())["td_error"], full(batch.clone())["td_error"], rtol=1e-6, atol=1e-6)
