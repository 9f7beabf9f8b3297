"""Observation normalisation by the running mean and variance of every observation seen: :class:`RunningObservationNorm`.

``o ↦ clip((o − μ) / √(σ² + ε), −c, c)``, with ``μ`` and ``σ²`` the mean and variance over all observations
so far (each weighed equally), updated on every step and reset of the env it wraps, and frozen on demand
(an evaluation env plays with a frozen copy of the training statistics). This is CleanRL's
``NormalizeObservation`` (gymnasium's ``RunningMeanStd``: Chan, Golub & LeVeque's parallel update of the mean and
the sum of squared deviations, ``c = 10``) as a TorchRL transform over a batched env.

Why not TorchRL's ``VecNormV2``: with ``decay=1`` (equal weights, the running mean wanted here) it computes
the variance as ``E[o²] − E[o]²``, which float rounding makes slightly negative for an observation that has
been constant (cartpole's ``cos θ`` at the reset), and ``√`` of it is NaN (``clamp_min`` does not catch NaN):
the first observations it returns are NaN and the simulator refuses the actions (``mjWARN_BADCTRL``, measured
with torchrl 0.15). With a decay below 1 the statistics keep following the policy's state distribution; on
cartpole-swingup that was measured to break a PPO run late (see :mod:`components.io.on_policy`).
"""

from __future__ import annotations

import torch
from tensordict.utils import NestedKey
from torchrl.envs.transforms import ObservationTransform

from components.checks import check_positive

__all__ = ["RunningObservationNorm"]


class RunningObservationNorm(ObservationTransform):
    """Normalise ``in_key`` by the running mean and variance of all its values so far (see the module).

    Args:
        size: the observation's length ``D``.
        in_key: the observation key (normalised in place).
        clip: the normalised value is clipped to ``[−clip, clip]`` (CleanRL: 10).
        eps: added to the variance under the square root.

    State (buffers, in ``state_dict``): ``mean`` and ``var`` float64 ``[D]``, ``count`` the observations seen.
    :meth:`freeze` stops the updates (an evaluation env), :meth:`unfreeze` resumes them.

    Raises:
        ValueError: a non-positive ``clip`` or ``eps``; (when called) an observation whose last dimension is not ``D``.
    """

    def __init__(self, size: int, in_key: NestedKey = "observation", *, clip: float = 10.0, eps: float = 1e-8):
        super().__init__(in_keys=[in_key], out_keys=[in_key])
        self.clip = check_positive(clip, "clip")
        self.eps = check_positive(eps, "eps")
        self.register_buffer("mean", torch.zeros(int(size), dtype=torch.float64))
        self.register_buffer("var", torch.ones(int(size), dtype=torch.float64))
        self.register_buffer("count", torch.zeros((), dtype=torch.float64))
        self.frozen = False

    def freeze(self) -> "RunningObservationNorm":
        """Stop updating the statistics (they still normalise)."""
        self.frozen = True
        return self

    def unfreeze(self) -> "RunningObservationNorm":
        """Update the statistics again."""
        self.frozen = False
        return self

    @torch.no_grad()
    def update(self, observations: torch.Tensor) -> None:
        """Fold a batch ``[..., D]`` into the statistics (the parallel update: exact, no ``E[o²] − E[o]²``)."""
        batch = observations.reshape(-1, self.mean.numel()).double()
        n = batch.shape[0]
        if n == 0:
            return
        batch_mean, batch_var = batch.mean(0), batch.var(0, unbiased=False)
        total = self.count + n
        delta = batch_mean - self.mean
        m2 = self.var * self.count + batch_var * n + delta.pow(2) * self.count * n / total
        self.mean += delta * n / total
        self.var.copy_(m2 / total)
        self.count.copy_(total)

    def _apply_transform(self, observation: torch.Tensor) -> torch.Tensor:
        if observation.shape[-1] != self.mean.numel():
            raise ValueError(f"RunningObservationNorm expects {self.in_keys[0]!r} of last dimension {self.mean.numel()}, "
                             f"got {list(observation.shape)}")
        if not self.frozen:
            self.update(observation)
        normalised = (observation.double() - self.mean) / torch.sqrt(self.var + self.eps)
        return normalised.clamp(-self.clip, self.clip).to(observation.dtype)

    def _reset(self, tensordict, tensordict_reset):
        return self._call(tensordict_reset)
