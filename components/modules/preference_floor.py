"""A floor under a softmax policy's probabilities, as the reference implementation of S&B Figures 13.1-13.2 has.

The short corridor's REINFORCE figures (Sutton & Barto, 2nd ed., Figures 13.1 and 13.2) are reproduced by
the widely used reference code of the book's figures (S. Zhang and S. Bondariev's chapter 13 scripts) with
a policy that never becomes deterministic: when the smaller of the two softmax probabilities drops below
ε = 0.05 it is set to ε ("never become deterministic, guarantees episode finish"), and the update uses the
softmax's ``∇ ln π = x(s, a) − Σ_b π(b) x(s, b)`` at the floored probabilities. Without the floor, the
book's α^θ = 2^-9 of Figure 13.2 throws runs to π(right) = 0 or 1 within a few episodes (each of the first
episodes' ~80 steps moves θ by ``α |G| ≈ 0.16``), where the corridor is never left (``v = −∞``).

:class:`PreferenceFloor` is that floor as a module between the preferences and the distribution: every
preference is raised to at least ``max_b h(s, b) − c`` with ``c = ln((1 − ε) / ε)``, so that with two
actions the smaller probability is at least ε, and the gradient passes through as if nothing was changed
(straight-through), which is the reference's update: the softmax's score function at the floored
probabilities. It is not the gradient of the floored policy (that is 0 on the floor, where the policy no
longer depends on θ), so REINFORCE with a floor is not the exact policy gradient there.
"""

from __future__ import annotations

import math

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase, dispatch
from tensordict.utils import NestedKey

from components.checks import check_interval

__all__ = ["PreferenceFloor"]


class PreferenceFloor(TensorDictModuleBase):
    """Raise ``logits`` to at least ``max − ln((1 − ε)/ε)`` (two actions: min π ≥ ε), straight-through gradient.

    Args:
        epsilon: the floor ε in (0, 0.5]; with two actions the smaller probability is at least ε.
        logits_key: the key read and overwritten.
    """

    def __init__(self, epsilon: float, *, logits_key: NestedKey = "logits"):
        super().__init__()
        self.epsilon = check_interval(epsilon, "epsilon", 0.0, 0.5, open_low=True)
        self.gap = math.log((1.0 - self.epsilon) / self.epsilon)
        self.in_keys = [logits_key]
        self.out_keys = [logits_key]
        self.logits_key = logits_key

    @dispatch(auto_batch_size=False)
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        logits = tensordict.get(self.logits_key)
        floored = torch.maximum(logits, logits.max(-1, keepdim=True).values - self.gap)
        tensordict.set(self.logits_key, logits + (floored - logits).detach())
        return tensordict
