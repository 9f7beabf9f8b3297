"""One MLP per independent run, as one module: :class:`RunMLP`.

The kit's tables and linear heads keep one parameter set per independent run (``batch_shape=[n_runs]``), so a
figure over many runs is one batched run (DESIGN.md, "Independent runs are a batch dimension"). A network
needs the same to compare seeds side by side: ``n_runs`` MLPs with weights of their own, evaluated together.
TorchRL has that network, :class:`torchrl.modules.MultiAgentMLP` with ``share_params=False`` and
``centralized=False`` (one MLP per agent, stacked parameters, applied with ``vmap``); here the runs play the
agents. What this module adds is the kit's layout: the runs are the *leading* dimension
(``[n_runs, *extra, features]``, as the environment's batch and the tables have them), where
``MultiAgentMLP`` expects its agents next to last.

Because every run's output depends only on its own weights and its own input, a loss summed over runs gives
each run exactly the gradient it would get alone, and element-wise optimizers (SGD, Adam: each weight's
update reads only its own gradient history) keep the runs independent too: one batched training is
``n_runs`` separate trainings (``tests/test_policies.py``).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase, dispatch
from tensordict.utils import NestedKey
from torch import nn
from torchrl.modules import MultiAgentMLP

from components.checks import check_count

__all__ = ["RunMLP", "ACTIVATIONS"]

ACTIVATIONS = {"relu": nn.ReLU, "elu": nn.ELU, "tanh": nn.Tanh, "silu": nn.SiLU}
"""The hidden layers' activations by name."""


class RunMLP(TensorDictModuleBase):
    """``n_runs`` independent MLPs ``f_i: R^in -> R^out``, run ``i`` reading ``in_key[i]`` and writing ``out_key[i]``.

    Args:
        in_features: the input's last dimension (e.g. CartPole's 4 observations).
        out_features: outputs per run (e.g. ``A`` logits); with ``squeeze=True`` and ``out_features=1`` the last
            dimension is dropped (a state value ``[n_runs, *extra]``).
        n_runs: independent networks.
        hidden: hidden-layer widths, the same for every run (TorchRL's ``MultiAgentMLP`` takes one width per
            layer: ``depth = len(hidden)`` and all widths equal).
        activation: ``"tanh"`` (default), ``"relu"``, ``"elu"`` or ``"silu"``.
        in_key, out_key: keys read (``[n_runs, *extra, in_features]``) and written.
        squeeze: drop a last output dimension of 1.

    Raises:
        ValueError: unequal hidden widths; (when called) an input whose leading dimension is not ``n_runs``
            or whose last is not ``in_features`` (naming the key).
    """

    def __init__(self, in_features: int, out_features: int, n_runs: int, hidden: Sequence[int] = (64, 64), *,
                 activation: str = "tanh", in_key: NestedKey = "observation", out_key: NestedKey = "logits",
                 squeeze: bool = False):
        super().__init__()
        self.in_features = check_count(in_features, "in_features")
        self.out_features = check_count(out_features, "out_features")
        self.n_runs = check_count(n_runs, "n_runs")
        hidden = tuple(hidden)
        if len(set(hidden)) > 1:
            raise ValueError(f"hidden must have one width for every layer (TorchRL's MultiAgentMLP), got {list(hidden)}")
        if activation not in ACTIVATIONS:
            raise ValueError(f"activation must be one of {', '.join(ACTIVATIONS)}, got {activation!r}")
        self.networks = MultiAgentMLP(n_agent_inputs=self.in_features, n_agent_outputs=self.out_features,
                                      n_agents=self.n_runs, centralized=False, share_params=False,
                                      depth=len(hidden), num_cells=hidden[0] if hidden else 0,
                                      activation_class=ACTIVATIONS[activation])
        self.squeeze = bool(squeeze) and self.out_features == 1
        self.in_key, self.out_key = in_key, out_key
        self.in_keys, self.out_keys = [in_key], [out_key]

    def values(self, inputs: torch.Tensor) -> torch.Tensor:
        """``f_i(inputs[i])`` for every run: ``[n_runs, *extra, out_features]`` (or without the last dim if squeezed)."""
        if inputs.ndim < 2 or inputs.shape[0] != self.n_runs or inputs.shape[-1] != self.in_features:
            raise ValueError(f"RunMLP expects {self.in_key!r} of shape [n_runs={self.n_runs}, ..., {self.in_features}], "
                             f"got {list(inputs.shape)}")
        x = inputs.to(torch.get_default_dtype()) if not inputs.is_floating_point() else inputs
        out = self.networks(x.movedim(0, -2)).movedim(-2, 0)  # MultiAgentMLP's agents sit next to last
        return out.squeeze(-1) if self.squeeze else out

    @dispatch(auto_batch_size=False)
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict.set(self.out_key, self.values(tensordict.get(self.in_key)))
        return tensordict
