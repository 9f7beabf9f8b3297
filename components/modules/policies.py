"""Parameterised policies for policy-gradient methods, as TorchRL :class:`~torchrl.modules.ProbabilisticActor` s.

Sutton & Barto (2nd ed.), chapter 13, learn the policy itself, ``π(a|s, θ)``, instead of action values.
Every factory here returns a ``ProbabilisticActor``: a *head* (a TensorDict module writing the
distribution's parameters) followed by the distribution. Called on a tensordict it writes

* ``action``: the action (int64 index ``[*batch]`` for the discrete policies, float ``[*batch, D]`` for
  the Gaussian one), sampled unless ``ExplorationType.DETERMINISTIC`` is set;
* ``action_log_prob``: ``log π(action|s, θ)`` ``[*batch]`` (TorchRL 0.15's key with ``return_log_prob=True``),
  differentiable with respect to θ: the ``∇ ln π(A_t|S_t, θ)`` of REINFORCE (§13.3, eq. 13.8);
* the parameters: ``logits`` ``[*batch, A]`` (discrete) or ``loc`` and ``scale`` ``[*batch, D]`` (Gaussian).

``actor.get_dist(td)`` gives the whole distribution (``.probs``, ``.entropy()``, ``.log_prob(a)`` of stored
actions); :func:`policy_probabilities` and :func:`policy_entropy` are the two reads the lectures need.
The head (whose parameters an optimizer trains, and which tests inspect) is :func:`policy_head` ``(actor)``;
``actor.parameters()`` holds the same parameters.

* :func:`softmax_table_policy` -- ``softmax_a h(s, a)`` with ``h`` a table ``[n_runs, S, A]`` (§13.1, eq. 13.2);
* :func:`softmax_linear_policy` -- ``softmax_a θ_aᵀ φ(s)``, dense features or tile indices (§13.1, eq. 13.3);
* :func:`action_feature_softmax_policy` -- ``softmax_a θᵀ x(s, a)``, the book's own form (§13.1, eq. 13.3);
* :func:`mlp_categorical_policy` -- ``softmax_a f_θ(s)_a``, an MLP (CartPole; §13.1);
* :func:`gaussian_policy` -- ``N(μ(s, θ), σ(s, θ)²)``, tanh-squashed when bounded (§13.7, eqs. 13.19-13.20).

The tabular and linear policies keep one parameter set per independent run (``batch_shape=[n_runs]``,
as :class:`~components.modules.QTable` and :class:`~components.modules.LinearQ`, which they reuse); the
MLP policies are one network, the runs being the environment's batch, or with ``runs=n_runs`` one network per
run (:class:`~components.modules.RunMLP`, observations ``[n_runs, *extra, features]``).

**Exploration type.** The actors sample by default (``default_interaction_type=RANDOM``), as the kit's
:class:`~components.modules.EpsilonGreedyActor` does; under ``set_exploration_type(ExplorationType.DETERMINISTIC)``
the softmax policies take the most probable action (``argmax`` of the preferences, ties to the lowest
index) and the Gaussian one its mean (``tanh`` of the mean, scaled to the bounds, when bounded). TorchRL's
own default is DETERMINISTIC; a policy-gradient learner that forgot to set RANDOM would never explore.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import (InteractionType, NormalParamExtractor, TensorDictModuleBase, TensorDictSequential,
                           dispatch)
from tensordict.utils import NestedKey
from torch import nn
from torchrl.data import Bounded, Categorical as CategoricalSpec, Unbounded
from torchrl.modules import ProbabilisticActor
from torchrl.modules.distributions import IndependentNormal, TanhNormal

from components.checks import check_bounds, check_choice, check_count, check_positive
from components.modules.linear import LinearQ, LinearHead
from components.modules.q_networks import MLPQ
from components.modules.run_mlp import RunMLP
from components.modules.tables import QTable

__all__ = [
    "categorical_actor",
    "softmax_table_policy",
    "softmax_linear_policy",
    "action_feature_softmax_policy",
    "mlp_categorical_policy",
    "gaussian_policy",
    "ActionFeatureLogits",
    "GaussianHead",
    "GAUSSIAN_STDS",
    "policy_head",
    "policy_probabilities",
    "policy_entropy",
]

GAUSSIAN_STDS = ("parameter", "state")
"""The values of :func:`gaussian_policy`'s ``std=``: a learned state-independent log-std, or ``σ(s)`` from the state."""


def categorical_actor(head: TensorDictModuleBase, n_actions: int, action_key: NestedKey = "action",
                      logits_key: NestedKey = "logits") -> ProbabilisticActor:
    """``head`` (writing ``logits_key``) followed by a categorical distribution over ``n_actions`` indices.

    The distribution is ``torch.distributions.Categorical`` (integer actions, the kit's convention for
    discrete actions: tables, :class:`~components.modules.EpsilonGreedyActor`), not TorchRL's one-hot one.
    """
    return ProbabilisticActor(
        head, in_keys={"logits": logits_key}, out_keys=[action_key], spec=CategoricalSpec(n_actions),
        distribution_class=torch.distributions.Categorical, return_log_prob=True,
        default_interaction_type=InteractionType.RANDOM,
    )


def policy_head(actor: ProbabilisticActor) -> TensorDictModuleBase:
    """The module of ``actor`` that holds θ and writes the distribution's parameters: ``actor.module[0]``,
    or the last module of it when a feature module comes first (``softmax_linear_policy(..., features=...)``).

    E.g. ``policy_head(softmax_table_policy(S, A, [n_runs])).table`` is the preference table ``[n_runs, S, A]``.
    """
    head = actor.module[0]
    return head[-1] if isinstance(head, TensorDictSequential) else head


# =========================================================================== softmax policies over preferences
def softmax_table_policy(n_states: int, n_actions: int, batch_shape: Sequence[int] | torch.Size = (),
                         init: float | torch.Tensor = 0.0, *, observation_key: NestedKey = "observation",
                         action_key: NestedKey = "action", logits_key: NestedKey = "logits",
                         dtype: torch.dtype | None = None) -> ProbabilisticActor:
    """Soft-max in tabular action preferences, one table per independent run (Sutton & Barto, 2nd ed., §13.1).

        ``π(a|s, θ) = exp(h(s, a, θ)) / Σ_b exp(h(s, b, θ))``   (eq. 13.2),   ``h(s, a, θ) = θ[s, a]``.

    The preferences are a :class:`~components.modules.QTable` writing ``logits`` instead of ``action_value``
    (a preference table is read exactly as a value table), so ``∇_θ ln π(a|s)`` reaches only row ``s``
    of the run that acted: ``1[b = a] − π(b|s)`` at ``θ[s, b]`` (eq. 13.9 with one-hot features).

    Reads ``observation`` (integer states ``[*batch_shape, *extra]``); writes ``logits``
    ``[*batch_shape, *extra, A]``, ``action`` and ``action_log_prob`` ``[*batch_shape, *extra]``.

    Args:
        n_states, n_actions: ``S`` and ``A``.
        batch_shape: independent runs, e.g. ``[n_runs]``.
        init: initial preference, a number or a tensor broadcastable to ``[*batch_shape, S, A]`` (equal
            preferences: the uniform policy).
        observation_key, action_key, logits_key: keys read and written.
        dtype: the table's dtype (as :class:`~components.modules.QTable`).

    Returns:
        the actor; ``policy_head(actor)`` is the ``QTable`` and ``policy_head(actor).table`` θ.

    Raises:
        ValueError: (when called) as :class:`~components.modules.QTable`: non-integer observations, or
            states outside ``[0, S − 1]`` (the message names ``observation_key``).
    """
    head = QTable(n_states, n_actions, batch_shape, init, observation_key=observation_key, out_key=logits_key,
                  dtype=dtype)
    return categorical_actor(head, head.n_actions, action_key, logits_key)


def softmax_linear_policy(n_features: int, n_actions: int, batch_shape: Sequence[int] | torch.Size = (),
                          init: float | torch.Tensor = 0.0, *, sparse: bool = False,
                          features: TensorDictModuleBase | None = None, feature_key: NestedKey = "features",
                          action_key: NestedKey = "action", logits_key: NestedKey = "logits",
                          dtype: torch.dtype | None = None) -> ProbabilisticActor:
    """Soft-max over linear preferences with one weight vector per action, one ``W`` per run (§13.1).

        ``h(s, a, θ) = θ_aᵀ φ(s)``,   ``π(a|s, θ) = softmax_a h(s, a, θ)``,   θ = ``W`` ``[*batch_shape, F, A]``.

    This is the book's ``θᵀ x(s, a)`` (eq. 13.3) with the stacked features ``x(s, a) = φ(s) ⊗ e_a``,
    computed as :class:`~components.modules.LinearQ` writing ``logits``: dense ``φ(s)`` ``[*batch_shape,
    *extra, F]``, or with ``sparse=True`` the indices of the active binary features (tile coding's
    ``[*batch_shape, *extra, k]``). With a single constant feature (``F = 1``, ``φ(s) = 1``) the policy
    ignores the state, as the short corridor's agent of Example 13.1.

    Args:
        n_features, n_actions: ``F`` (for tile coding: the number of tiles) and ``A``.
        batch_shape: independent runs.
        init: initial weight, a number or a tensor broadcastable to ``[*batch_shape, F, A]``.
        sparse: read active-feature indices instead of dense features.
        features: an optional feature module put before the head (e.g. a
            :class:`~components.modules.TileCoder` reading ``observation``); it must write ``feature_key``.
        feature_key, action_key, logits_key: keys read and written.
        dtype: the weights' dtype.

    Returns:
        the actor; ``policy_head(actor)`` is the ``LinearQ``, ``policy_head(actor).weight`` θ.

    Raises:
        ValueError: (when called) as :class:`~components.modules.LinearQ`: wrong leading (run) dims, a feature
            width other than ``F``, integer dense features; for ``sparse=True`` indices outside ``[0, F − 1]``.
    """
    head = LinearQ(n_features, n_actions, batch_shape, init, sparse=sparse, feature_key=feature_key,
                   out_key=logits_key, dtype=dtype)
    module = head if features is None else TensorDictSequential(features, head)
    return categorical_actor(module, head.n_actions, action_key, logits_key)


class ActionFeatureLogits(LinearHead):
    """Linear preferences over action-dependent features, ``h(s, a, θ) = θᵀ x(s, a)`` (§13.1, eq. 13.3).

    Reads ``action_features`` ``[*batch_shape, *extra, A, F]`` -- one feature vector ``x(s, a)`` per action
    -- and writes ``logits`` ``[*batch_shape, *extra, A]``; θ is ``weight`` ``[*batch_shape, F, 1]``, one
    vector per independent run. It is :class:`~components.modules.LinearV` applied to every action's
    feature vector (the action axis is one more batch axis), so ``sparse=True`` reads the active-feature
    indices ``[*batch_shape, *extra, A, k]`` of each action. ``theta`` is the ``[*batch_shape, F]`` view.

    Args:
        n_features: ``F``.
        n_actions: ``A``, checked against the features' action axis (``None``: any).
        batch_shape, init, sparse, dtype: as :class:`~components.modules.LinearV`.
        feature_key, out_key: keys read and written.

    Raises:
        ValueError: (when called) features without an action axis, or with ``A`` other than ``n_actions``, and
            everything :class:`~components.modules.LinearV` refuses (the messages name ``feature_key``).
    """

    def __init__(self, n_features: int, n_actions: int | None = None, batch_shape: Sequence[int] | torch.Size = (),
                 init: float | torch.Tensor = 0.0, *, sparse: bool = False,
                 feature_key: NestedKey = "action_features", out_key: NestedKey = "logits",
                 dtype: torch.dtype | None = None):
        self.n_actions = None if n_actions is None else check_count(n_actions, "n_actions")
        if isinstance(init, torch.Tensor) and init.ndim >= 1:
            init = init.unsqueeze(-1)  # θ [*batch_shape, F] -> the head's [*batch_shape, F, 1]
        super().__init__(n_features, None, batch_shape, init, sparse, feature_key, out_key, dtype)

    @property
    def theta(self) -> torch.Tensor:
        """θ ``[*batch_shape, F]`` (a view of ``weight``: gradients and in-place changes reach it)."""
        return self.weight.squeeze(-1)

    @dispatch(auto_batch_size=False)
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        features = tensordict.get(self.feature_key)
        n = len(self.batch_shape)
        if features.ndim < n + 2:
            raise ValueError(f"{self.feature_key!r} must have shape [*batch_shape, ..., n_actions, features] (one "
                             f"feature vector x(s, a) per action), got {list(features.shape)}")
        if self.n_actions is not None and features.shape[-2] != self.n_actions:
            raise ValueError(f"{self.feature_key!r} must have {self.n_actions} actions in its second-to-last dim "
                             f"([..., n_actions, features]), got shape {list(features.shape)}")
        tensordict.set(self.out_key, self.linear_values(features).squeeze(-1))
        return tensordict


def action_feature_softmax_policy(n_features: int, n_actions: int, batch_shape: Sequence[int] | torch.Size = (),
                                  init: float | torch.Tensor = 0.0, *, sparse: bool = False,
                                  feature_key: NestedKey = "action_features", action_key: NestedKey = "action",
                                  logits_key: NestedKey = "logits",
                                  dtype: torch.dtype | None = None) -> ProbabilisticActor:
    """Soft-max in the book's linear action preferences ``h(s, a, θ) = θᵀ x(s, a)`` (§13.1, eqs. 13.2-13.3).

    ``∇_θ ln π(a|s, θ) = x(s, a) − Σ_b π(b|s, θ) x(s, b)`` (eq. 13.9 / exercise 13.3). The short corridor
    (Example 13.1) uses ``x(s, right) = [1, 0]``, ``x(s, left) = [0, 1]`` in every state, so that
    ``π(right) = softmax(θ)_0``.

    Reads ``action_features`` ``[*batch_shape, *extra, A, F]`` (see :class:`ActionFeatureLogits`), writes
    ``logits``, ``action`` and ``action_log_prob``.

    Returns:
        the actor; ``policy_head(actor)`` is the :class:`ActionFeatureLogits`, ``policy_head(actor).theta`` θ.
    """
    head = ActionFeatureLogits(n_features, n_actions, batch_shape, init, sparse=sparse, feature_key=feature_key,
                               out_key=logits_key, dtype=dtype)
    return categorical_actor(head, head.n_actions, action_key, logits_key)


def mlp_categorical_policy(observation_dim: int, n_actions: int, hidden: Sequence[int] = (64, 64), *,
                           activation: str = "tanh", observation_key: NestedKey = "observation",
                           action_key: NestedKey = "action", logits_key: NestedKey = "logits",
                           runs: int | None = None) -> ProbabilisticActor:
    """Soft-max over the outputs of an MLP, ``π(a|s, θ) = softmax_a f_θ(s)_a`` (§13.1, "the action
    preferences can be parameterized arbitrarily ... e.g. by a deep artificial neural network").

    One network (not batched over runs: the runs are the environment's batch), e.g. for CartPole-v1's
    4-dimensional observations. The network is the kit's :class:`~components.modules.MLPQ` (TorchRL's
    :class:`~torchrl.modules.MLP` trunk and a linear output) writing ``logits``.

    Args:
        observation_dim: length of the flat observation.
        n_actions: ``A``.
        hidden: hidden-layer widths.
        activation: ``"tanh"`` (default), ``"relu"``, ``"elu"`` or ``"silu"``.
        observation_key, action_key, logits_key: keys read and written.
        runs: None (one network for the whole batch), or ``n_runs`` independent networks, one per run
            (:class:`~components.modules.RunMLP`: observations ``[n_runs, *extra, observation_dim]``), as the
            tables and linear policies keep one θ per run.

    Returns:
        the actor; ``policy_head(actor)`` is the ``MLPQ`` (or the ``RunMLP``).

    Raises:
        ValueError: (when called) an observation whose last dim is not ``observation_dim`` (naming the key).
    """
    if runs is not None:
        head = RunMLP(observation_dim, n_actions, runs, hidden, activation=activation, in_key=observation_key,
                      out_key=logits_key)
        return categorical_actor(head, head.out_features, action_key, logits_key)
    head = MLPQ(observation_dim, n_actions, hidden, activation=activation, observation_key=observation_key,
                action_value_key=logits_key)
    return categorical_actor(head, head.n_actions, action_key, logits_key)


# =========================================================================== Gaussian policy (continuous actions)
class GaussianHead(TensorDictModuleBase):
    """The parameters ``μ(s, θ)`` and ``σ(s, θ)`` of a Gaussian policy (Sutton & Barto, 2nd ed., §13.7).

    Writes ``loc`` and ``scale`` ``[*batch, D]``. ``mean`` is the module writing ``loc`` (a
    :class:`~components.modules.LinearQ` over features, batched over runs, an
    :class:`~components.modules.MLPQ`, or a :class:`~components.modules.RunMLP`, one network per run, with
    ``batch_shape=[n_runs]``); the standard deviation is

    * ``std="parameter"``: ``σ = exp(log_std)``, a learned state-independent ``log_std`` ``[*batch_shape, D]``;
    * ``std="state"`` with a linear mean: ``σ(s) = std_init · exp(θ_σᵀ x(s))`` (eq. 13.20; the constant
      ``std_init`` is the book's bias feature, with ``θ_σ`` starting at 0 so that ``σ`` starts at
      ``std_init`` in every state), ``log_std_head`` a ``LinearQ`` over the mean's features;
    * ``std="state"`` with an MLP mean: the MLP has ``2 D`` outputs split by TorchRL's
      :class:`~tensordict.nn.NormalParamExtractor` into ``μ`` and ``σ = exp(·)`` (eq. 13.20 over the
      network's last hidden layer), the ``σ`` outputs starting at ``std_init``.

    Use :func:`gaussian_policy` to build it. The kit's own module because TorchRL's Gaussian actors take
    ``loc`` and ``scale`` from one network, while the linear policy here keeps ``θ_μ``, ``θ_σ`` (or the
    log-std) per independent run.
    """

    def __init__(self, mean: TensorDictModuleBase, action_dim: int, batch_shape: torch.Size, std: str,
                 std_init: float, *, log_std_head: LinearQ | None = None, split: bool = False,
                 loc_key: NestedKey = "loc", scale_key: NestedKey = "scale"):
        super().__init__()
        self.mean, self.action_dim, self.batch_shape, self.std = mean, action_dim, torch.Size(batch_shape), std
        self.std_init = std_init
        self.loc_key, self.scale_key = loc_key, scale_key
        self.in_keys = list(mean.in_keys)
        self.out_keys = [loc_key, scale_key]
        self.log_std_head = log_std_head
        self.split = NormalParamExtractor(scale_mapping="exp") if split else None
        self.log_std = None
        if std == "parameter":
            dtype = next(mean.parameters()).dtype
            self.log_std = nn.Parameter(torch.full((*self.batch_shape, action_dim), math.log(std_init), dtype=dtype))

    @dispatch(auto_batch_size=False)
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        out = self.mean(tensordict).get(self.loc_key)
        if self.split is not None:
            loc, scale = self.split(out)
        elif self.log_std_head is not None:
            loc = out
            log_scale = self.log_std_head.linear_values(tensordict.get(self.log_std_head.feature_key))
            scale = self.std_init * log_scale.exp()
        else:
            loc = out
            extra = loc.ndim - len(self.batch_shape) - 1  # the log-std of run i serves all its steps
            log_std = self.log_std.reshape(*self.batch_shape, *([1] * extra), self.action_dim)
            scale = log_std.exp().expand_as(loc)
        tensordict.set(self.loc_key, loc)
        tensordict.set(self.scale_key, scale)
        return tensordict


class _ScoreFunctionNormal(IndependentNormal):
    """TorchRL's ``IndependentNormal`` whose actor draws with ``sample()``, not ``rsample()`` (see :func:`gaussian_policy`)."""

    has_rsample = False


class _ScoreFunctionTanhNormal(TanhNormal):
    """TorchRL's ``TanhNormal`` whose actor draws with ``sample_and_log_prob()``, not ``rsample_and_log_prob()``."""

    has_rsample = False


def gaussian_policy(in_features: int, action_dim: int = 1, batch_shape: Sequence[int] | torch.Size = (), *,
                    network: str = "linear", std: str = "parameter", std_init: float = 1.0,
                    low=None, high=None, init: float | torch.Tensor = 0.0, sparse: bool = False,
                    hidden: Sequence[int] = (64, 64), activation: str = "tanh", in_key: NestedKey | None = None,
                    action_key: NestedKey = "action", dtype: torch.dtype | None = None,
                    reparameterize: bool = False, runs: int | None = None) -> ProbabilisticActor:
    """A Gaussian policy for continuous actions (Sutton & Barto, 2nd ed., §13.7):

        ``π(a|s, θ) = 1 / (σ(s, θ) √(2π)) · exp(−(a − μ(s, θ))² / (2 σ(s, θ)²))``   (eq. 13.19, per action dim),

    with ``μ(s, θ) = θ_μᵀ x(s)`` (``network="linear"``, one θ per run, dense or tile-index features) or an
    MLP of the observation (``network="mlp"``: one network, or with ``runs=n`` one network ``μ_i`` per run,
    ``μ(s_i, θ_i) = f_{θ_i}(s_i)`` for run ``i``'s observations), and ``σ`` as :class:`GaussianHead` says.

    **Bounds.** Without ``low``/``high`` the action is the Gaussian sample (TorchRL's
    :class:`~torchrl.modules.distributions.IndependentNormal`). With bounds it is squashed,
    ``a = c + r · tanh(u)`` with ``u ~ N(μ, σ²)`` (TorchRL's :class:`~torchrl.modules.distributions.TanhNormal`),
    so ``action_log_prob`` is the density of the action actually sent, tanh Jacobian included. Clipping
    ``u`` instead would send ``clip(u)`` but store the log-density of ``u``, which is not that of the
    action sent (the bounds carry a point mass), so the policy gradient would be that of another policy.
    With bounds ``loc`` is the mean of ``u`` (before the squash), and the deterministic action is
    ``c + r · tanh(loc)``.

    **Gradients.** By default the action is drawn without reparameterisation (the distribution classes are
    TorchRL's with ``has_rsample = False``, the kit's one change): the stored action is a constant and
    ``action_log_prob`` carries the score-function gradient ``∇_θ ln π(a|s, θ)`` of REINFORCE and
    actor-critic (§13.3, §13.5). A reparameterised draw ``a = μ + σ ε`` would cancel it
    (``∂/∂μ ln N(μ + σε; μ, σ²) = 0``). ``reparameterize=True`` keeps TorchRL's ``rsample`` (pathwise
    gradients through the action, as SAC needs).

    Args:
        in_features: ``network="linear"``: the number of features ``F`` (read from ``in_key``, default
            ``"features"``); ``network="mlp"``: the observation's length (read from ``"observation"``).
        action_dim: ``D``, the action's length (Pendulum, MountainCarContinuous: 1).
        batch_shape: independent runs, for ``network="linear"`` only (an MLP's runs are ``runs``).
        network: ``"linear"`` or ``"mlp"``.
        std: ``"parameter"`` (learned log-std) or ``"state"`` (``σ(s)``, eq. 13.20).
        std_init: σ at the start, > 0.
        low, high: the action bounds (numbers or ``[D]``), both or neither, e.g. the env's
            ``action_spec.space.low/high``.
        init: initial mean weight (linear), a number or a tensor broadcastable to ``[*batch_shape, F, D]``.
        sparse: the linear mean reads active-feature indices (tile coding).
        hidden, activation: the MLP's (as :func:`mlp_categorical_policy`).
        in_key, action_key: keys read and written.
        dtype: the linear weights' dtype.
        reparameterize: draw with ``rsample`` (pathwise gradients) instead of ``sample`` (see above).
        runs: ``network="mlp"`` only: None (one network for the whole batch), or ``n_runs`` independent
            policies, as :func:`mlp_categorical_policy` has them: the mean is a
            :class:`~components.modules.RunMLP` (observations ``[n_runs, *extra, in_features]``, run ``i``'s
            through its own weights) and the log-std a learned ``[n_runs, D]``, one row per run
            (``std="parameter"`` only).

    Returns:
        the actor; ``policy_head(actor)`` is the :class:`GaussianHead` (``.mean`` the mean's module,
        ``.log_std`` or ``.log_std_head`` the std's parameters). Writes ``loc``, ``scale``, ``action``
        ``[*batch, D]`` and ``action_log_prob`` ``[*batch]``.

    Raises:
        ValueError: a non-positive ``std_init``; an unknown ``network`` or ``std``; a ``batch_shape`` for an MLP;
            ``runs`` for a linear mean, or with ``std="state"``; only one of ``low``/``high``, bounds not of
            length 1 or ``D``, ``low >= high``.
    """
    if not isinstance(reparameterize, bool):
        raise TypeError(f"reparameterize must be True or False, got {reparameterize!r}")
    check_choice(network, "network", ("linear", "mlp"))
    check_choice(std, "std", GAUSSIAN_STDS)
    std_init = check_positive(std_init, "std_init")
    action_dim = check_count(action_dim, "action_dim")
    batch_shape = torch.Size(batch_shape)
    if runs is not None:
        runs = check_count(runs, "runs")
        if network != "mlp":
            raise ValueError(f"runs is for network='mlp' (one network per run); a linear mean keeps one θ per run "
                             f"with batch_shape=[n_runs], got runs={runs} with network={network!r}")
        if std != "parameter":
            raise ValueError(f"runs needs std='parameter' (a learned log-std per run); std='state' with one network "
                             f"per run is not built, got std={std!r}")
    if network == "linear":
        in_key = "features" if in_key is None else in_key
        mean = LinearQ(in_features, action_dim, batch_shape, init, sparse=sparse, feature_key=in_key,
                       out_key="loc", dtype=dtype)
        log_std_head = None
        if std == "state":
            log_std_head = LinearQ(in_features, action_dim, batch_shape, 0.0, sparse=sparse, feature_key=in_key,
                                   out_key="log_scale", dtype=dtype)
        head = GaussianHead(mean, action_dim, batch_shape, std, std_init, log_std_head=log_std_head)
    else:
        if len(batch_shape):
            raise ValueError(f"batch_shape must be () for network='mlp' (one network, the runs being the env's "
                             f"batch; runs=n_runs gives one network per run), got {list(batch_shape)}")
        in_key = "observation" if in_key is None else in_key
        if runs is not None:
            mean = RunMLP(in_features, action_dim, runs, hidden, activation=activation, in_key=in_key, out_key="loc")
            head = GaussianHead(mean, action_dim, torch.Size([runs]), std, std_init)
        else:
            outputs = 2 * action_dim if std == "state" else action_dim
            mean = MLPQ(in_features, outputs, hidden, activation=activation, observation_key=in_key,
                        action_value_key="loc")
            if std == "state":  # the σ outputs start at std_init: zero weights, bias log(std_init)
                with torch.no_grad():
                    mean.advantage.weight[action_dim:].zero_()
                    mean.advantage.bias[action_dim:].fill_(math.log(std_init))
            head = GaussianHead(mean, action_dim, batch_shape, std, std_init, split=std == "state")

    if (low is None) != (high is None):
        raise ValueError(f"low and high must be given together (action bounds) or not at all, got low={low!r}, "
                         f"high={high!r}")
    if low is None:
        spec = Unbounded(shape=(action_dim,))
        distribution_class, distribution_kwargs = (IndependentNormal if reparameterize else _ScoreFunctionNormal), {}
    else:
        bounds = []
        for name, bound in (("low", low), ("high", high)):
            bound = torch.as_tensor(bound, dtype=torch.float64).reshape(-1)
            if bound.numel() not in (1, action_dim):
                raise ValueError(f"{name} must be a number or have one entry per action dimension ({action_dim}), "
                                 f"got {bound.numel()} entries")
            bounds.append(bound.expand(action_dim))
        low, high = check_bounds(*bounds, "low/high")
        dtype = next(head.parameters()).dtype
        low, high = low.to(dtype), high.to(dtype)
        spec = Bounded(low, high, shape=(action_dim,), dtype=dtype)
        distribution_class = TanhNormal if reparameterize else _ScoreFunctionTanhNormal
        distribution_kwargs = {"low": low, "high": high}
    return ProbabilisticActor(
        head, in_keys=["loc", "scale"], out_keys=[action_key], spec=spec, distribution_class=distribution_class,
        distribution_kwargs=distribution_kwargs, return_log_prob=True,
        default_interaction_type=InteractionType.RANDOM,
    )


# =========================================================================== reading a policy
def _as_tensordict(actor: ProbabilisticActor, inputs) -> TensorDictBase:
    if isinstance(inputs, TensorDictBase):
        return inputs.copy()  # a shallow copy: the parameters written do not land in the caller's data
    key = actor.module[0].in_keys[0]
    return TensorDict({key: torch.as_tensor(inputs)}, batch_size=[])


def policy_probabilities(actor: ProbabilisticActor, inputs=None) -> torch.Tensor:
    """``π(·|s)`` of a discrete policy: ``actor.get_dist(inputs).probs`` ``[*batch, A]``.

    ``inputs`` is a tensordict holding what the head reads, or a tensor of it (put under the head's first
    in-key, e.g. ``observation`` or ``action_features``). Without ``inputs`` a tabular policy gives every
    state: ``[*batch_shape, S, A]``, as the exact policy gradient takes it. Differentiable with respect to θ.
    A constant-feature policy has one row for all states: pass its features (e.g. ``torch.ones(n_runs, 1)``).

    Raises:
        ValueError: no ``inputs`` for a policy that is not a table.
    """
    if inputs is None:
        head = policy_head(actor)
        if not isinstance(head, QTable):
            raise ValueError(f"inputs are required for a policy whose head is not a table (got "
                             f"{type(head).__name__}): pass the features of the states")
        states = torch.arange(head.n_states, device=head.table.device)
        inputs = states.expand(*head.batch_shape, head.n_states)
    return actor.get_dist(_as_tensordict(actor, inputs)).probs


def policy_entropy(actor: ProbabilisticActor, inputs, *, num_samples: int = 64) -> torch.Tensor:
    """The entropy ``H(π(·|s)) = −E_π[ln π(A|s)]`` of the policy in the states of ``inputs``, ``[*batch]``.

    Exact where the distribution has a closed form (softmax: ``−Σ_a π log π``; Gaussian:
    ``Σ_d ½ ln(2πe σ_d²)``). A tanh-squashed Gaussian has none: its entropy is then estimated as the mean
    of ``−log π(a|s)`` over ``num_samples`` reparameterised draws (unbiased, with a pathwise gradient;
    TorchRL's PPO loss makes the same fallback, with ``samples_mc_entropy`` draws). ``inputs`` as for
    :func:`policy_probabilities`.
    """
    dist = actor.get_dist(_as_tensordict(actor, inputs))
    try:
        return dist.entropy()
    except NotImplementedError:
        num_samples = check_count(num_samples, "num_samples")
        _, log_prob = dist.rsample_and_log_prob((num_samples,))
        return -log_prob.mean(0)
