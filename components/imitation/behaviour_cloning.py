"""Behaviour cloning: supervised learning of the expert's labels, by likelihood or by the squared error of the mean.

Lecture note 004: fit ``π_θ(a_t|s_t)`` to the expert's (state, action) pairs as a regression, over the ``N``
labelled states ``(s_i, a*_i)`` of a :class:`~components.imitation.demonstrations.Demonstrations`. Two objectives
(:data:`BC_OBJECTIVES`; for continuous actions the note's "MSE on the mean or negative log-likelihood"):

* ``"likelihood"``, maximum likelihood of the labels:

  ``L(θ) = −(1/N) Σ_{i=1..N} ln π_θ(a*_i | s_i)``.

  For discrete actions it is the cross-entropy of the learner's softmax policy. For continuous ones it is the
  log-density of the expert's action: ``ln N(a*; μ_θ(s), σ_θ(s)²)`` summed over the action dimensions for an
  unbounded Gaussian policy; for a tanh-squashed one (:func:`~components.modules.gaussian_policy` with bounds,
  ``a = c + r · tanh(u)``, ``u ~ N(μ_θ(s), σ_θ(s)²)``) the density of the squashed action, tanh Jacobian
  included: ``ln N(u*; μ, σ²) − Σ_d ln(r_d (1 − tanh² u*_d))`` with ``u* = atanh((a* − c)/r)``.
* ``"mean_squared_error"``, regression of the learner's deterministic action on the labels:

  ``L(θ) = (1/N) Σ_{i=1..N} ||ā_θ(s_i) − a*_i||²`` (summed over the action dimensions),

  ``ā_θ(s)`` the action the actor sends under ``ExplorationType.DETERMINISTIC`` (TorchRL's
  ``deterministic_sample``): ``μ_θ(s)`` for a Gaussian, ``c + r · tanh(μ_θ(s))`` for the kit's tanh-Gaussian.
  It trains the mean alone (σ gets no gradient); a categorical policy has no mean action and is refused.

A tabular softmax learner (:func:`~components.modules.softmax_table_policy`) trained by likelihood on every state
recovers the expert's deterministic policy: row ``s`` of the gradient is ``n_s (π_θ(·|s) − e_{a*(s)}) / N``,
which pushes the expert's action up in every labelled state and leaves unlabelled rows where they started.

**Labels at the bounds.** A deterministic continuous expert often sends actions at the bounds (a saturated
tanh, a clipped controller), where the tanh-Gaussian's density is 0 (``u* = ±∞``). For the likelihood the label
is clamped into the open box by a margin of :data:`TANH_LABEL_MARGIN` of the half-range, to
``[c − (1 − δ) r, c + (1 − δ) r]`` (δ = 10⁻⁶, ``u* = ±atanh(1 − δ) ≈ ±7.25``), so that the loss stays finite and
pulls ``μ`` far toward the bound. TorchRL's safe tanh keeps a margin of the dtype's resolution, the same 10⁻⁶ in
float32 but 10⁻¹⁵ in float64 (``u* ≈ ±17.6``, a log-density near −120 at ``μ = 0, σ = 1`` that would dominate
the loss); the clamp makes the loss the same in both. A label outside the bounds by more than an expert's
rounding tolerance has density 0 and is refused.

:class:`BehaviourCloningLoss` is that loss as a TorchRL ``LossModule`` (``loss_bc``, TorchRL's name).
TorchRL 0.15 has a ``BCLoss``, but for integer expert actions it takes what the actor wrote under ``action``
as the prediction: a categorical actor writes its *sampled* action there, overwriting the expert's label,
and the loss fails (``F.cross_entropy`` of an integer tensor); it also averages over every batch dimension,
independent runs included. This loss reads the actor's distribution (``actor.get_dist(td)``: its
``log_prob(a*)``, or its ``deterministic_sample``), averages over the samples (the last batch dimension) and
sums over the runs (the leading ones), so each run's gradient is its own, as the kit's tabular losses do.

:func:`fit_behaviour_cloning` trains a learner on a dataset by full-batch gradient steps (Adam or SGD) for a
step budget, or until the largest gradient entry falls below ``tol``.
"""

from __future__ import annotations

import dataclasses

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.modules.distributions import TanhNormal
from torchrl.objectives import LossModule

from components.checks import check_choice, check_count, check_non_negative, check_positive
from components.imitation.demonstrations import Demonstrations
from components.imitation.experts import bounds_violation
from components.loops.devices import module_device

__all__ = ["BehaviourCloningLoss", "fit_behaviour_cloning", "BCFit", "OPTIMIZERS", "BC_OBJECTIVES",
           "TANH_LABEL_MARGIN"]

OPTIMIZERS = ("adam", "sgd")
"""The optimizers :func:`fit_behaviour_cloning` takes."""

BC_OBJECTIVES = ("likelihood", "mean_squared_error")
"""The objectives of :class:`BehaviourCloningLoss`: ``−mean_i ln π_θ(a*_i|s_i)`` or ``mean_i ||ā_θ(s_i) − a*_i||²``."""

TANH_LABEL_MARGIN = 1e-6
"""``δ``: the likelihood of a tanh-Gaussian scores a label clamped to ``[c − (1 − δ) r, c + (1 − δ) r]``
(the bounds ``c ± r`` themselves have density 0)."""

_DISCRETE = (torch.distributions.Categorical, torch.distributions.OneHotCategorical)
"""Distributions without a mean action (TorchRL's categoricals subclass the first)."""


def _no_mean_action(distribution: str) -> ValueError:
    return ValueError(f"objective='mean_squared_error' needs an actor with a mean action (a Gaussian policy); the "
                      f"actor's distribution is {distribution}, which has none: use objective='likelihood' (the "
                      f"cross-entropy of the labels)")


def _distribution_class(actor):
    """The distribution class a TorchRL probabilistic actor builds, or None if it does not say."""
    return next((m.distribution_class for m in actor.modules() if isinstance(getattr(m, "distribution_class", None),
                                                                             type)), None)


class BehaviourCloningLoss(LossModule):
    """Behaviour cloning's loss ``loss_bc = Σ_runs L_run(θ)``: the labels' negative log-likelihood, or the squared
    error of the mean action.

    ``objective="likelihood"``: ``L = −mean_i ln π_θ(a*_i|s_i)`` (the cross-entropy for discrete actions, the
    log-density of the expert's action for continuous ones; a tanh-Gaussian scores the label clamped into the
    open box by :data:`TANH_LABEL_MARGIN` of the half-range, so a label at a bound gives a finite loss).
    ``objective="mean_squared_error"``: ``L = mean_i Σ_d (ā_θ(s_i)_d − a*_{i,d})²``, ``ā_θ`` the actor's
    deterministic action (``c + r · tanh(μ_θ(s))`` for the kit's tanh-Gaussian). The mean is over the samples
    (the last batch dimension), the sum over the runs (the leading ones).

    Input: a TensorDict ``[*R, N]`` (runs leading, samples last; ``[N]`` for one learner) holding what the
    actor reads (e.g. ``observation``) and the expert's label under ``action`` (``[*R, N]`` integers for a
    discrete actor, ``[*R, N, D]`` floats for a continuous one).

    Args:
        actor: a probabilistic actor with ``get_dist`` (a :func:`~components.modules.softmax_table_policy` with
            ``batch_shape=[n_runs]``, an :func:`~components.modules.mlp_categorical_policy`, a
            :func:`~components.modules.gaussian_policy`, ...).
        objective: ``"likelihood"`` (default) or ``"mean_squared_error"`` (:data:`BC_OBJECTIVES`).

    Output: ``loss_bc``, a scalar.

    Raises:
        ValueError: (at construction) an actor without ``get_dist``, an unknown ``objective``,
            ``"mean_squared_error"`` for a categorical actor; (when called) an empty batch, labels of another
            shape than the actor's actions or not finite, a label of probability 0 under the learner
            (``−ln π = ∞``; for a tanh-Gaussian: outside its bounds), naming ``action``.
    """

    @dataclasses.dataclass
    class _AcceptedKeys:
        """Keys the loss reads (settable with :meth:`set_keys`).

        Attributes:
            action: the expert's label, scored by the actor's distribution.
        """

        action: NestedKey = "action"

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys
    out_keys = ["loss_bc"]

    def __init__(self, actor, objective: str = "likelihood"):
        super().__init__()
        if not hasattr(actor, "get_dist"):
            raise ValueError(f"actor must be a TorchRL probabilistic actor with get_dist (e.g. softmax_table_policy), "
                             f"got {type(actor).__name__}")
        self.objective = check_choice(objective, "objective", BC_OBJECTIVES)
        distribution_class = _distribution_class(actor)
        if objective == "mean_squared_error" and distribution_class is not None and \
                issubclass(distribution_class, _DISCRETE):
            raise _no_mean_action(distribution_class.__name__)
        self.actor_network = actor

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if tensordict.batch_size.numel() == 0:
            raise ValueError("BehaviourCloningLoss: the batch is empty; there is no expert label to learn from")
        key = self.tensor_keys.action
        labels = tensordict.get(key)
        dist = self.actor_network.get_dist(tensordict.copy())
        expected = (*dist.batch_shape, *dist.event_shape)
        if tuple(labels.shape) != expected:
            raise ValueError(f"BehaviourCloningLoss: the expert labels under {key!r} must have the shape of the "
                             f"actor's actions {list(expected)}, got {list(labels.shape)}")
        if labels.is_floating_point() and not torch.isfinite(labels).all():
            raise ValueError(f"BehaviourCloningLoss: an expert label under {key!r} is NaN or infinite")
        if self.objective == "likelihood":
            log_prob = dist.log_prob(_inside_tanh_bounds(dist, labels, key))
            if not torch.isfinite(log_prob).all():
                raise ValueError(f"BehaviourCloningLoss: an expert label under {key!r} has probability (or density) 0 "
                                 f"under the learner (ln π = -inf)")
            per_sample = -log_prob
        else:
            if isinstance(dist, _DISCRETE):
                raise _no_mean_action(type(dist).__name__)
            mean_action = dist.deterministic_sample if hasattr(dist, "deterministic_sample") else dist.mean
            per_sample = (mean_action - labels).pow(2).sum(-1)
        per_run = per_sample.reshape(*per_sample.shape[: tensordict.batch_dims - 1], -1).mean(-1)
        return TensorDict({"loss_bc": per_run.sum()}, batch_size=[])


def _inside_tanh_bounds(dist, labels: torch.Tensor, key) -> torch.Tensor:
    """For a tanh-Gaussian, ``labels`` clamped to ``[c − (1 − δ) r, c + (1 − δ) r]`` (δ = :data:`TANH_LABEL_MARGIN`)
    after checking that none lies outside ``[low, high]`` by more than float rounding; other labels as they are."""
    if not isinstance(dist, TanhNormal):
        return labels
    labels = labels if labels.is_floating_point() else labels.to(dist.low.dtype)
    low, high = dist.low.to(labels.dtype), dist.high.to(labels.dtype)
    violation = bounds_violation(labels, low, high)
    if violation:
        raise ValueError(f"BehaviourCloningLoss: an expert label under {key!r} lies outside the actor's bounds "
                         f"(density 0 under its tanh-Gaussian): {violation}")
    centre, half_range = (high + low) / 2, (high - low) / 2
    inner = (1 - TANH_LABEL_MARGIN) * half_range
    return torch.minimum(torch.maximum(labels, centre - inner), centre + inner)


@dataclasses.dataclass(frozen=True)
class BCFit:
    """What :func:`fit_behaviour_cloning` returns.

    Attributes:
        loss: the last ``loss_bc`` (summed over runs).
        steps: gradient steps taken.
        converged: whether the largest gradient entry fell below ``tol`` before the budget ran out.
    """

    loss: float
    steps: int
    converged: bool


def fit_behaviour_cloning(learner, demonstrations: Demonstrations | TensorDictBase, *, steps: int = 300,
                          optimizer: str = "adam", lr: float = 0.1, tol: float = 0.0,
                          objective: str = "likelihood") -> BCFit:
    """Fit ``learner`` to the expert's labels by full-batch gradient steps on :class:`BehaviourCloningLoss`.

    ``θ ← θ − lr · step(∇_θ L(θ))`` with Adam or plain SGD, on the whole dataset at every step, for ``steps``
    steps or until ``max |∇_θ L| < tol`` (over all runs: a batch stops together, as the planners do; with
    ``tol = 0`` every run takes the same number of steps, so a run trained alone ends where it ends in the
    batch). Adam works per parameter entry, and the loss sums over runs, so runs stay independent. The learner
    keeps the parameters it had (it is trained further, not reset): DAgger retrains the same learner. The data
    move once to the device of the learner's parameters (a GPU learner fits there; the demonstrations stay on
    the CPU).

    Args:
        learner: a probabilistic actor (see :class:`BehaviourCloningLoss`); its parameters are trained in place.
        demonstrations: a :class:`~components.imitation.demonstrations.Demonstrations` or its ``data`` ``[*R, N]``.
        steps: the gradient-step budget, >= 1.
        optimizer: ``"adam"`` or ``"sgd"`` (:data:`OPTIMIZERS`).
        lr: the step size, > 0.
        tol: stop when the largest gradient entry is below it (0: use the whole budget).
        objective: ``"likelihood"`` (``−mean_i ln π_θ(a*_i|s_i)``) or ``"mean_squared_error"``
            (``mean_i ||ā_θ(s_i) − a*_i||²``, continuous actions), :data:`BC_OBJECTIVES`.

    Returns:
        a :class:`BCFit`.

    Raises:
        ValueError: an empty dataset (naming ``demonstrations``), bad ``steps``, ``optimizer``, ``lr``, ``tol`` or
            ``objective`` (and what :class:`BehaviourCloningLoss` refuses).
    """
    steps = check_count(steps, "steps")
    optimizer = check_choice(optimizer, "optimizer", OPTIMIZERS)
    lr = check_positive(lr, "lr")
    tol = check_non_negative(tol, "tol")
    objective = check_choice(objective, "objective", BC_OBJECTIVES)
    if isinstance(demonstrations, Demonstrations):
        demonstrations.require_labels("demonstrations")
        data = demonstrations.data
    elif isinstance(demonstrations, TensorDictBase):
        if demonstrations.batch_dims == 0:
            raise ValueError("demonstrations as a TensorDict must have batch shape [*runs, N], samples last; got a "
                             "TensorDict without batch dimensions")
        if demonstrations.batch_size.numel() == 0:
            raise ValueError("demonstrations is empty: there is no expert label to learn from; collect "
                             "demonstrations first (collect_demonstrations, or a DAgger round)")
        data = demonstrations
    else:
        raise ValueError(f"demonstrations must be a Demonstrations or a TensorDict [*runs, N], got "
                         f"{type(demonstrations).__name__}")
    loss_module = BehaviourCloningLoss(learner, objective)
    parameters = [p for p in learner.parameters() if p.requires_grad]
    if data.device != module_device(learner):  # the labels go where the learner learns, once
        data = data.to(module_device(learner))
    optim = (torch.optim.Adam(parameters, lr=lr) if optimizer == "adam" else torch.optim.SGD(parameters, lr=lr))
    loss, converged, taken = float("nan"), False, 0
    with torch.enable_grad():
        for taken in range(1, steps + 1):
            optim.zero_grad()
            value = loss_module(data)["loss_bc"]
            value.backward()
            loss = value.item()
            if tol > 0 and max(p.grad.abs().max().item() for p in parameters if p.grad is not None) < tol:
                converged = True
                break
            optim.step()
    return BCFit(loss=loss, steps=taken, converged=converged)
