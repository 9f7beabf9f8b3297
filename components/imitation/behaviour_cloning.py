"""Behaviour cloning: supervised learning of the expert's labels, cross-entropy of the learner's softmax policy.

Lecture note 004: fit ``π_θ(a_t|s_t)`` to the expert's (state, action) pairs as a regression. For discrete
actions the regression
is maximum likelihood of the expert's labels, the cross-entropy

``L(θ) = −(1/N) Σ_{i=1..N} ln π_θ(a*_i | s_i)``

over the ``N`` labelled states ``(s_i, a*_i)`` of a :class:`~components.imitation.demonstrations.Demonstrations`.
A tabular softmax learner (:func:`~components.modules.softmax_table_policy`) trained on every state
recovers the expert's deterministic policy: row ``s`` of the gradient is ``n_s (π_θ(·|s) − e_{a*(s)}) / N``,
which pushes the expert's action up in every labelled state and leaves unlabelled rows where they started.

:class:`BehaviourCloningLoss` is that loss as a TorchRL ``LossModule`` (``loss_bc``, TorchRL's name).
TorchRL 0.15 has a ``BCLoss``, but for integer expert actions it takes what the actor wrote under ``action``
as the prediction: a categorical actor writes its *sampled* action there, overwriting the expert's label,
and the loss fails (``F.cross_entropy`` of an integer tensor); it also averages over every batch dimension,
independent runs included. This loss scores the expert's label with the actor's distribution
(``actor.get_dist(td).log_prob(a*)``), averages over the samples (the last batch dimension) and sums over
the runs (the leading ones), so each run's gradient is its own, as the kit's tabular losses do.

:func:`fit_behaviour_cloning` trains a learner on a dataset by full-batch gradient steps (Adam or SGD) for a
step budget, or until the largest gradient entry falls below ``tol``.
"""

from __future__ import annotations

import dataclasses

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.objectives import LossModule

from components.checks import check_choice, check_count, check_non_negative, check_positive
from components.imitation.demonstrations import Demonstrations

__all__ = ["BehaviourCloningLoss", "fit_behaviour_cloning", "BCFit", "OPTIMIZERS"]

OPTIMIZERS = ("adam", "sgd")
"""The optimizers :func:`fit_behaviour_cloning` takes."""


class BehaviourCloningLoss(LossModule):
    """Cross-entropy of the learner's policy on the expert's labels: ``loss_bc = Σ_runs −mean_i ln π_θ(a*_i|s_i)``.

    Input: a TensorDict ``[*R, N]`` (runs leading, samples last; ``[N]`` for one learner) holding what the
    actor reads (e.g. ``observation``) and the expert's label under ``action``.

    Args:
        actor: a probabilistic actor with ``get_dist`` (a :func:`~components.modules.softmax_table_policy` with
            ``batch_shape=[n_runs]``, an :func:`~components.modules.mlp_categorical_policy`, ...).

    Output: ``loss_bc``, a scalar.

    Raises:
        ValueError: (at construction) an actor without ``get_dist``; (when called) an empty batch, a label of
            probability 0 under the learner (``−ln π = ∞``), naming ``action``.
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

    def __init__(self, actor):
        super().__init__()
        if not hasattr(actor, "get_dist"):
            raise ValueError(f"actor must be a TorchRL probabilistic actor with get_dist (e.g. softmax_table_policy), "
                             f"got {type(actor).__name__}")
        self.actor_network = actor

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if tensordict.batch_size.numel() == 0:
            raise ValueError("BehaviourCloningLoss: the batch is empty; there is no expert label to learn from")
        labels = tensordict.get(self.tensor_keys.action)
        log_prob = self.actor_network.get_dist(tensordict.copy()).log_prob(labels)
        if not torch.isfinite(log_prob).all():
            raise ValueError(f"BehaviourCloningLoss: an expert label under {self.tensor_keys.action!r} has probability "
                             f"0 under the learner (ln π = -inf)")
        per_run = -log_prob.reshape(*log_prob.shape[: tensordict.batch_dims - 1], -1).mean(-1)
        return TensorDict({"loss_bc": per_run.sum()}, batch_size=[])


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
                          optimizer: str = "adam", lr: float = 0.1, tol: float = 0.0) -> BCFit:
    """Fit ``learner`` to the expert's labels by full-batch gradient steps on :class:`BehaviourCloningLoss`.

    ``θ ← θ − lr · step(∇_θ L(θ))`` with Adam or plain SGD, on the whole dataset at every step, for ``steps``
    steps or until ``max |∇_θ L| < tol`` (over all runs: a batch stops together, as the planners do; with
    ``tol = 0`` every run takes the same number of steps, so a run trained alone ends where it ends in the
    batch). Adam works per parameter entry, and the loss sums over runs, so runs stay independent. The learner
    keeps the parameters it had (it is trained further, not reset): DAgger retrains the same learner.

    Args:
        learner: a probabilistic actor (see :class:`BehaviourCloningLoss`); its parameters are trained in place.
        demonstrations: a :class:`~components.imitation.demonstrations.Demonstrations` or its ``data`` ``[*R, N]``.
        steps: the gradient-step budget, >= 1.
        optimizer: ``"adam"`` or ``"sgd"`` (:data:`OPTIMIZERS`).
        lr: the step size, > 0.
        tol: stop when the largest gradient entry is below it (0: use the whole budget).

    Returns:
        a :class:`BCFit`.

    Raises:
        ValueError: an empty dataset (naming ``demonstrations``), bad ``steps``, ``optimizer``, ``lr`` or ``tol``.
    """
    steps = check_count(steps, "steps")
    optimizer = check_choice(optimizer, "optimizer", OPTIMIZERS)
    lr = check_positive(lr, "lr")
    tol = check_non_negative(tol, "tol")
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
    loss_module = BehaviourCloningLoss(learner)
    parameters = [p for p in learner.parameters() if p.requires_grad]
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
