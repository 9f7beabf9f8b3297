"""Policies over action values as probabilities: ε-greedy, greedy and softmax (Boltzmann).

With ``A`` actions, action values ``Q(s, ·)`` and ``G(s) = argmax_a Q(s, a)`` the set of greedy actions
(all actions tied at the maximum):

==============  ==========================================================  ======================
policy          ``π(a|s)``                                                  Sutton & Barto 2nd ed.
==============  ==========================================================  ======================
ε-greedy        ``ε / A + (1 − ε) · 1[a ∈ G(s)] / |G(s)|``                  §2.2, §5.4
greedy          ``1[a ∈ G(s)] / |G(s)|`` (ε-greedy with ε = 0)              §6.5-6.6
softmax         ``exp(Q(s, a) / τ) / Σ_b exp(Q(s, b) / τ)``                 §2.8 (eq. 2.11), §13.1
==============  ==========================================================  ======================

ε-greedy is "with probability 1 − ε choose the greedy action, with probability ε an action at random"
(lecture note 000, "ε-Greedy Exploration"). The random action is drawn from *all* ``A`` actions, so a
greedy action gets ``ε/A + (1 − ε)/|G(s)|``. Tied greedy actions share the greedy mass: breaking ties by
the lowest index would bias an agent whose table starts at 0 towards action 0. Ties are exact.

Each policy comes twice: the checked function (``epsilon_greedy_probabilities``, ...), which converts and
checks its arguments and raises a ``ValueError`` naming the bad one, and the unchecked kernel it calls
(``..._unchecked``): plain tensor arithmetic with no data-dependent branch, which ``torch.compile``
traces (:class:`~components.loops.fused_control.FusedTabularControl` calls the kernels). Shapes:
``q_values`` ``[*B, A]``, probabilities ``[*B, A]``, each row summing to 1.
"""

from __future__ import annotations

import torch

from components.checks import check_float_tensor, check_positive, check_tensor_in_range

__all__ = [
    "epsilon_greedy_probabilities",
    "epsilon_greedy_probabilities_unchecked",
    "greedy_probabilities",
    "greedy_probabilities_unchecked",
    "softmax_probabilities",
    "softmax_probabilities_unchecked",
    "align_with_leading_dims",
]


# ---------------------------------------------------------------------------------------------------
# Kernels: no checks, no data-dependent branches
# ---------------------------------------------------------------------------------------------------


def epsilon_greedy_probabilities_unchecked(q_values: torch.Tensor, epsilon) -> torch.Tensor:
    """``π(a|s) = ε/A + (1 − ε) · 1[a ∈ G(s)] / |G(s)|`` without checks (Sutton & Barto, 2nd ed., §2.2, §5.4).

    Args:
        q_values: floating ``[*B, A]``.
        epsilon: a number, or a tensor that broadcasts against ``[*B, A]`` as it is (e.g. ``[*B, 1]``).

    Returns:
        ``[*B, A]`` in ``q_values``' dtype.
    """
    n_actions = q_values.shape[-1]
    is_greedy = q_values == q_values.amax(-1, keepdim=True)
    n_greedy = is_greedy.sum(-1, keepdim=True)
    return epsilon / n_actions + (1.0 - epsilon) * is_greedy / n_greedy


def greedy_probabilities_unchecked(q_values: torch.Tensor) -> torch.Tensor:
    """``π(a|s) = 1[a ∈ G(s)] / |G(s)|`` without checks; ``q_values`` floating ``[*B, A]``, result the same
    shape and dtype."""
    is_greedy = (q_values == q_values.amax(-1, keepdim=True)).to(q_values.dtype)
    return is_greedy / is_greedy.sum(-1, keepdim=True)


def softmax_probabilities_unchecked(q_values: torch.Tensor, temperature) -> torch.Tensor:
    """``π(a|s) = exp(Q(s, a)/τ) / Σ_b exp(Q(s, b)/τ)`` without checks (Sutton & Barto, 2nd ed., eq. 2.11).

    Args:
        q_values: floating ``[*B, A]``.
        temperature: τ > 0, a number or a tensor that broadcasts against ``[*B, A]`` as it is.

    Returns:
        ``[*B, A]`` (``torch.softmax`` of ``Q / τ``, which subtracts the row's maximum first).
    """
    return torch.softmax(q_values / temperature, dim=-1)


# ---------------------------------------------------------------------------------------------------
# Checked functions
# ---------------------------------------------------------------------------------------------------


def epsilon_greedy_probabilities(q_values, epsilon) -> torch.Tensor:
    """The ε-greedy distribution over actions: ``π(a|s) = ε/A + (1 − ε) · 1[a ∈ G(s)] / |G(s)|``.

    ``G(s)`` is the set of actions whose value equals the row's maximum exactly, so tied greedy actions share
    the greedy probability ``1 − ε`` equally (Sutton & Barto, 2nd ed., §2.2, §5.4). With ``ε = 0`` this is
    the greedy policy with uniform tie-breaking, with ``ε = 1`` the uniform policy. Used to act
    (:class:`~components.modules.EpsilonGreedyActor`), for Expected SARSA targets ``Σ_a π(a|s') Q(s', a)``
    and for importance ratios ``π(a|s) / μ(a|s)``.

    Args:
        q_values: action values ``[*B, A]`` (floating; an integer tensor is converted to the default dtype).
        epsilon: in [0, 1]; a number, or a tensor whose dimensions line up with the *leading* dimensions of
            ``q_values`` -- the kit's convention that runs come first: ε of shape ``[n_runs]`` applies to
            ``q_values`` of shape ``[n_runs, A]`` and to a trajectory ``[n_runs, T, A]`` alike. (This differs
            from torch's right-aligned broadcasting, under which ``[n_runs]`` would meet ``T``.)

    Returns:
        probabilities ``[*B, A]`` in ``q_values``' dtype, each row summing to 1. Not differentiable in
        ``q_values`` (the greedy set is piecewise constant). A row containing NaN gives NaN probabilities.

    Raises:
        ValueError: ``epsilon`` outside [0, 1], or its shape does not fit the leading dims of ``q_values``.
    """
    q_values = _checked_action_values(q_values)
    epsilon = check_tensor_in_range(epsilon, "epsilon", 0.0, 1.0).to(q_values.device, q_values.dtype)
    epsilon = align_with_leading_dims(epsilon, q_values.shape[:-1], "epsilon").unsqueeze(-1)
    return epsilon_greedy_probabilities_unchecked(q_values, epsilon)


def greedy_probabilities(q_values) -> torch.Tensor:
    """The greedy policy of ``Q`` as probabilities, uniform over tied maxima.

    ``π(a|s) = 1 / |argmax|`` if ``Q(s, a) = max_a' Q(s, a')``, else 0. Ties are exact (a fresh table of
    zeros is uniform). ``Σ_a π(a|s) Q(s, a) = max_a Q(s, a)``, so Expected SARSA with this policy is
    Q-learning (Sutton & Barto, 2nd ed., §6.6).

    Args:
        q_values: ``Q(s, ·)``, shape ``[..., A]``.

    Returns:
        probabilities of the same shape and dtype.
    """
    return greedy_probabilities_unchecked(check_float_tensor(q_values, "q_values"))


def softmax_probabilities(q_values, temperature) -> torch.Tensor:
    """The softmax (Boltzmann) policy of ``Q``: ``π(a|s) = exp(Q(s, a)/τ) / Σ_b exp(Q(s, b)/τ)``.

    Sutton & Barto, 2nd ed., §2.8 (eq. 2.11, with preferences ``H = Q``) and §13.1 (soft-max in action
    preferences). A large τ approaches the uniform policy, τ → 0 the greedy one.

    Args:
        q_values: action values ``[*B, A]``.
        temperature: τ > 0; a number or a tensor lined up with the leading dims of ``q_values`` (as ε in
            :func:`epsilon_greedy_probabilities`).

    Returns:
        probabilities ``[*B, A]`` in ``q_values``' dtype.

    Raises:
        ValueError: ``temperature`` not > 0 (or not finite), or its shape does not fit ``q_values``.
    """
    q_values = _checked_action_values(q_values)
    if isinstance(temperature, (int, float)) and not isinstance(temperature, bool):
        temperature = torch.tensor(check_positive(temperature, "temperature"))
    temperature = check_tensor_in_range(temperature, "temperature", 0.0, float("inf"), open_low=True)
    temperature = temperature.to(q_values.device, q_values.dtype)
    temperature = align_with_leading_dims(temperature, q_values.shape[:-1], "temperature").unsqueeze(-1)
    return softmax_probabilities_unchecked(q_values, temperature)


def align_with_leading_dims(value: torch.Tensor, batch_shape: torch.Size, name: str) -> torch.Tensor:
    """A per-run setting ``value`` (ε, τ, ...) expanded to ``batch_shape``, its dims lined up with the
    *leading* ones (runs first): ``[n_runs]`` against ``[n_runs, T]`` becomes ``[n_runs, T]`` with one value
    per run. Raises a ``ValueError`` naming ``name`` when the shapes do not fit."""
    if value.ndim <= len(batch_shape):
        lined_up = value.reshape(value.shape + (1,) * (len(batch_shape) - value.ndim))
        try:
            return lined_up.expand(batch_shape)
        except RuntimeError:
            pass
    raise ValueError(
        f"{name} of shape {list(value.shape)} must line up with the leading dims of the batch "
        f"{list(batch_shape)} (e.g. one value per run)"
    )


def _checked_action_values(q_values) -> torch.Tensor:
    q_values = torch.as_tensor(q_values)
    if q_values.ndim == 0:
        raise ValueError("q_values must have a trailing action dimension, shape [*B, A]; got a scalar")
    return check_float_tensor(q_values, "q_values")
