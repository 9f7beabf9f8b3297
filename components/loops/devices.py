"""Devices: where a deep recipe learns (``--device``), and the CPU copy of its policy that acts in the envs.

The kit's envs (dm-control, gymnasium, the finite MDPs) step on the CPU. A learner on a GPU would pay a
host-device round trip at every env step if it also acted, so a deep recipe splits its policy in two:

* the **learner** (networks, target networks, optimizer state, the loss) on the requested device;
* an **acting copy** of the policy's network on the CPU (:func:`acting_copy`), which the collector and the
  greedy evaluations run; :func:`copy_weights_` refreshes it from the learner once per collected batch (after
  that batch's gradient steps), one device-to-host copy per tensor, not one per env step.

The collected batch then moves to the device once (in the replay memory's sample, or the on-policy batch),
and nothing moves back per step except what is logged. On the CPU the acting copy *is* the learner's network
(no copy, no sync), so a CPU run is the same run as before ``--device`` existed.

:func:`resolve_device` turns ``--device`` into a ``torch.device``: ``auto`` picks CUDA when
``torch.cuda.is_available()``, else Apple's MPS when available, else the CPU (Stable-Baselines3's
``device="auto"``); ``cpu``, ``cuda``, ``cuda:N`` and ``mps`` are checked against what this machine has, and
an unavailable one is a one-line error naming what is available.
"""

from __future__ import annotations

import copy

import torch
from tensordict import TensorDict

__all__ = ["DEVICE_CHOICES", "available_devices", "resolve_device", "acting_copy", "copy_weights_", "module_device",
           "ACTING_DEVICE"]

DEVICE_CHOICES = ("auto", "cpu", "cuda", "cuda:N", "mps")
"""What ``--device`` takes (``cuda:N``: the N-th GPU)."""

ACTING_DEVICE = torch.device("cpu")
"""Where the envs step and the acting copy of a policy runs."""


def available_devices() -> list[str]:
    """The devices this machine has: ``cpu``, then ``cuda:0`` … ``cuda:{n-1}``, then ``mps`` if available."""
    devices = ["cpu"]
    if torch.cuda.is_available():
        devices += [f"cuda:{i}" for i in range(torch.cuda.device_count())]
    mps = getattr(torch.backends, "mps", None)
    if mps is not None and mps.is_available():
        devices.append("mps")
    return devices


def resolve_device(device: str | torch.device = "auto", name: str = "--device") -> torch.device:
    """``device`` as a ``torch.device`` this machine has: ``auto`` (CUDA, else MPS, else CPU), ``cpu``, ``cuda``
    (GPU 0), ``cuda:N`` or ``mps``.

    Raises:
        ValueError: an unknown device string or one this machine does not have, naming ``name``, the choices
            and the available devices.
    """
    if isinstance(device, torch.device):
        device = str(device)
    if not isinstance(device, str):
        raise ValueError(f"{name} must be one of {', '.join(DEVICE_CHOICES)}, got {device!r}")
    spec = device.strip().lower()
    available = available_devices()
    if spec == "auto":
        return torch.device("cuda:0" if "cuda:0" in available else "mps" if "mps" in available else "cpu")
    try:
        parsed = torch.device(spec)
    except (RuntimeError, ValueError):
        parsed = None
    if parsed is None or parsed.type not in ("cpu", "cuda", "mps"):
        raise ValueError(f"{name} must be one of {', '.join(DEVICE_CHOICES)}, got {device!r} (available here: "
                         f"{', '.join(available)})")
    if parsed.type == "cpu":
        return torch.device("cpu")
    if parsed.type == "cuda":
        index = 0 if parsed.index is None else parsed.index
        if f"cuda:{index}" not in available:
            reason = ("this machine has no CUDA GPU (or torch was built without CUDA)" if not torch.cuda.is_available()
                      else f"this machine has {torch.cuda.device_count()} CUDA GPU(s)")
            raise ValueError(f"{name} {device!r} is not available: {reason}; available here: {', '.join(available)}")
        return torch.device("cuda", index)
    if "mps" not in available:
        raise ValueError(f"{name} {device!r} is not available on this machine; available here: {', '.join(available)}")
    return torch.device("mps")


def module_device(module: torch.nn.Module) -> torch.device:
    """Where ``module`` computes: the device of its first parameter (the CPU for a module without parameters)."""
    parameter = next(module.parameters(), None)
    return ACTING_DEVICE if parameter is None else parameter.device


def acting_copy(module: torch.nn.Module, device: torch.device) -> torch.nn.Module:
    """The module that acts in the CPU envs for a learner on ``device``: ``module`` itself when ``device`` is the
    CPU, else a deep copy on the CPU that needs no gradients (refresh it with :func:`copy_weights_`)."""
    if torch.device(device) == ACTING_DEVICE:
        return module
    return copy.deepcopy(module).to(ACTING_DEVICE).requires_grad_(False)


def copy_weights_(learner: torch.nn.Module, acting: torch.nn.Module) -> None:
    """Copy the learner's parameters and buffers into its acting copy, in place (nothing to do if they are one
    module). One ``copy_`` per tensor: a device-to-host transfer per tensor, once per call."""
    if learner is acting:
        return
    with torch.no_grad():
        TensorDict.from_module(acting).update_(TensorDict.from_module(learner))
