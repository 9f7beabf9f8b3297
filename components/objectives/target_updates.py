"""The soft (Polyak) target update ``w⁻ ← (1 − τ) w⁻ + τ w`` as one fused call per gradient step.

Lecture note 004 ("Deep Q-learning"): the targets are computed with a copy ``w⁻`` of the weights that
follows the trained weights ``w`` slowly. DQN copies ``w`` into ``w⁻`` every C steps (TorchRL's
``HardUpdate``); DDPG, SAC and DecQN move ``w⁻`` a small step τ towards ``w`` after every gradient step
(Lillicrap et al. 2016, eq. in Algorithm 1: ``θ' ← τ θ + (1 − τ) θ'``), which is
``w⁻.lerp_(w, τ)`` per tensor.

:class:`FusedSoftUpdate` is TorchRL's ``SoftUpdate`` (same constructor, same ``init_``, same checkpoint
state) with a faster ``step``. TorchRL's walks its TensorDicts of source and target parameters at every
call and lerps them one at a time: for the dqn recipe's 256-256 MLP that cost about 0.4 ms per gradient
step on the 2-core machine, about a sixth of the whole step at batch 64 (docs/benchmarks.rst, "The DQN
gradient step"). This one collects the two lists of tensors once and applies
``torch._foreach_lerp_(targets, sources, τ)``: the same ``lerp`` per element, so the target weights are
bitwise the ones TorchRL's would give (``tests/test_deep_q_fast_paths.py``).
"""

from __future__ import annotations

import torch
from torchrl.objectives import SoftUpdate

__all__ = ["FusedSoftUpdate"]


class FusedSoftUpdate(SoftUpdate):
    """``w⁻ ← (1 − τ) w⁻ + τ w`` for every target tensor of a TorchRL loss, in one ``torch._foreach_lerp_``.

    Args:
        loss_module: a TorchRL ``LossModule`` with target parameters (``delay_value=True``), e.g.
            :class:`~components.objectives.DeepQLoss`.
        tau: the Polyak step τ in (0, 1] (or ``eps = 1 − τ``, as TorchRL's ``SoftUpdate``).

    The tensors are gathered at the first :meth:`step` and again whenever one of them has been replaced
    (``loss.to(device)``, ``load_state_dict`` with ``assign=True``), so the update always reaches the
    loss's current tensors; an in-place ``load_state_dict`` keeps them.
    """

    def __init__(self, loss_module, *, eps: float | None = None, tau: float | None = None):
        super().__init__(loss_module, eps=eps, tau=tau)
        self._pairs: tuple[list[torch.Tensor], list[torch.Tensor]] | None = None
        self._identity: tuple[int, ...] = ()

    def _current_pairs(self) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
        """(targets, sources) as plain tensors, in the order of TorchRL's own step."""
        sources, targets = [], []
        for key, source in self._sources.items(True, True):
            target = self._targets.get(_target_key(key))
            if target.requires_grad:
                raise RuntimeError("the target parameter is part of a graph.")
            sources.append(source.data)
            targets.append(target.data)
        return targets, sources

    def _leaf_identity(self) -> tuple[int, ...]:
        """The storage addresses of the first source and target: they change when the tensors are replaced."""
        key, source = next(iter(self._sources.items(True, True)))
        return source.data_ptr(), self._targets.get(_target_key(key)).data_ptr()

    def step(self) -> None:
        if not self.initialized:
            raise RuntimeError(f"{type(self).__name__} must be initialized (init_()) before calling step()")
        identity = self._leaf_identity()
        if self._pairs is None or identity != self._identity:
            self._pairs, self._identity = self._current_pairs(), identity
        targets, sources = self._pairs
        torch._foreach_lerp_(targets, sources, 1 - self.eps)


def _target_key(key) -> tuple:
    """The key of a source parameter's target in TorchRL's updater: ``("target_" + first, *rest)``."""
    key = key if isinstance(key, tuple) else (key,)
    return ("target_" + key[0], *key[1:])
