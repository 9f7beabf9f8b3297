"""Backward-view eligibility traces as an updater: one trace per parameter, batched over runs.

The backward view of TD(λ) (Sutton & Barto, 2nd ed., §12.2; lecture note 000 "Backward view Sarsa(λ)")
is not the gradient of a loss: after every step it moves *all* parameters along their traces,

    ``e ← γλ e + ∇v(S_t)``,    ``θ ← θ + α δ_t e``,

where ``δ_t`` is the TD error of the step and ``∇v(S_t)`` the gradient of the current estimate (of
``v(S_t)`` for TD(λ), of ``q(S_t, A_t)`` for SARSA(λ) and Watkins's Q(λ)). :class:`EligibilityTraceUpdater`
keeps ``e`` as one tensor per parameter with the same shape, and gets ``∇v`` from autograd: it
differentiates ``Σ_runs v(s_run)``, which for a table batched over runs is the one-hot of each run's
state and for a linear head each run's features. The trace recursions are those of
:mod:`components.functional.traces`:

* ``"accumulating"`` -- :func:`~components.functional.accumulating_trace`, TD(λ) / SARSA(λ) (§12.2, §12.7);
* ``"replacing"`` -- :func:`~components.functional.replacing_trace`, binary features (§12.5, eq. 12.12);
* ``"dutch"`` -- :func:`~components.functional.dutch_trace`, ``e ← γλ e + (1 − α γλ eᵀx) x`` (§12.5 eq. 12.11).

:class:`TrueOnlineTDLambda` is true online TD(λ) (§12.5, van Seijen & Sutton 2014; van Seijen et al.
2016): dutch traces plus the ``V_old`` correction, ``θ ← θ + α (δ + V − V_old) e − α (V − V_old) x``.
For linear (and tabular) values it reproduces the online λ-return algorithm exactly.

**Runs.** Every parameter has ``batch_dims`` leading run dims (``[n_runs, S]`` for
``VTable(S, batch_shape=[n_runs])``: ``batch_dims=1``; ``[n_alphas, n_runs, S]``: ``batch_dims=2``). The
TD error ``δ`` has the run shape, and so do the per-run masks of :meth:`~EligibilityTraceUpdater.reset`
and :meth:`~EligibilityTraceUpdater.cut`. Run ``i``'s estimate must depend only on run ``i``'s slice of
the parameters (true for tables and linear heads batched over runs); a network shared by all runs
needs ``batch_dims=0`` and a single run.

**Hyperparameters.** ``gamma``, ``lmbda`` and ``alpha`` are numbers or tensors broadcastable to the run
shape (one λ or α per run, for sweeps). A per-run ``γλ`` is applied to ``e`` before the functional
trace (called with ``γ = λ = 1``); a per-run α of a dutch trace is applied in this module's own line,
``e ← γλe + x − α (γλe)ᵀx x``, because :func:`~components.functional.dutch_trace` takes one α.

Use, for online TD(λ) with batched runs (``V`` a ``VTable(S, batch_shape=[n_runs])``)::

    updater = EligibilityTraceUpdater(V, gamma=1.0, lmbda=0.9, alpha=0.1)
    for t in range(T):
        value = V(step_td)["state_value"].squeeze(-1)                 # V(S_t), with grad, [n_runs]
        with torch.no_grad():
            next_value = V(step_td["next"].clone(False))["state_value"].squeeze(-1)
        delta = td_errors(r, value.detach(), next_value, terminated, gamma)   # [n_runs]
        updater.step(value, delta)                                    # e ← γλe + ∇V;  θ ← θ + αδe
        updater.reset(done)                                           # new episodes start with e = 0

TorchRL has no eligibility traces (its ``TDLambdaEstimator`` is the forward view), hence this module.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping

import torch
from torch import nn

from components.functional import accumulating_trace, dutch_trace, replacing_trace, reset_traces

__all__ = ["EligibilityTraceUpdater", "TrueOnlineTDLambda", "control_trace_step", "TRACES"]

TRACES = ("accumulating", "replacing", "dutch")
"""The values of ``trace=``: the eligibility-trace recursions of Sutton & Barto, 2nd ed., §12.2, §12.5-12.6."""


class EligibilityTraceUpdater:
    """Eligibility traces for a set of parameters, one trace per parameter, batched over runs.

    Args:
        params: the parameters to update: an ``nn.Module`` (its ``named_parameters()``), a dict
            ``name -> tensor``, or an iterable of tensors (named ``param0``, ``param1``, ...). Updated in place.
        gamma: discount γ in [0, 1], a number or a tensor broadcastable to the run shape.
        lmbda: trace decay λ in [0, 1], same.
        trace: ``"accumulating"``, ``"replacing"`` or ``"dutch"``.
        alpha: step size α >= 0, a number or a tensor broadcastable to the run shape.
        batch_dims: number of leading run dims of every parameter.
        clear_other_actions: replacing traces only: on a visit to ``(s, a)`` also zero the traces of the
            other actions of ``s`` (Singh & Sutton 1996; the parameter's last dim is the action).
        check_finite: raise if a parameter becomes NaN or infinite (turn off for step-size sweeps that are
            expected to diverge).

    Attributes:
        traces: dict ``name -> e``, each of its parameter's shape.
        run_shape: the leading ``batch_dims`` dims shared by all parameters.

    Raises:
        ValueError: a bad ``trace``, γ or λ outside [0, 1], α < 0, a parameter without the run dims or with
            different run dims than the others (the message names it), hyperparameter tensors that do not
            broadcast to the run shape.
    """

    def __init__(
        self,
        params,
        gamma,
        lmbda,
        trace: str = "accumulating",
        alpha=0.1,
        batch_dims: int = 1,
        *,
        clear_other_actions: bool = False,
        check_finite: bool = True,
    ):
        if trace not in TRACES:
            raise ValueError(f"trace must be one of {', '.join(map(repr, TRACES))}, got {trace!r}")
        if clear_other_actions and trace != "replacing":
            raise ValueError("clear_other_actions applies to replacing traces only (trace='replacing')")
        if isinstance(batch_dims, bool) or not isinstance(batch_dims, int) or batch_dims < 0:
            raise ValueError(f"batch_dims must be an integer >= 0, got {batch_dims!r}")
        self.trace = trace
        self.batch_dims = batch_dims
        self.clear_other_actions = bool(clear_other_actions)
        self.check_finite = bool(check_finite)
        self.params = _named_params(params)
        self.run_shape = self._check_run_shape()
        self.gamma = self._hyper(gamma, "gamma", unit=True)
        self.lmbda = self._hyper(lmbda, "lmbda", unit=True)
        self.alpha = self._hyper(alpha, "alpha", unit=False)
        self.traces = {name: torch.zeros_like(p, memory_format=torch.contiguous_format).detach()
                       for name, p in self.params.items()}

    # ------------------------------------------------------------------ per-episode bookkeeping
    def reset(self, episode_start_mask=None) -> None:
        """``e ← 0`` for the runs whose episode starts (bool ``[*run_shape]``), or for all runs if None."""
        if episode_start_mask is None:
            for trace in self.traces.values():
                trace.zero_()
            return
        mask = self._run_mask(episode_start_mask, "episode_start_mask")
        for name, trace in self.traces.items():
            self.traces[name] = reset_traces(trace, mask)

    def cut(self, mask) -> None:
        """``e ← 0`` for the runs in ``mask`` without ending their episodes (Watkins's Q(λ) after an
        exploratory action, Sutton & Barto §12.10). Same as :meth:`reset` with a mask."""
        self.reset(self._run_mask(mask, "mask"))

    # ------------------------------------------------------------------ the update
    def gradients(self, estimate: torch.Tensor) -> dict[str, torch.Tensor]:
        """``∇v`` per run and parameter: autograd of ``Σ_runs estimate`` (0 for parameters it does not use).

        Dense tensors even for a table with ``sparse_grad=True``: the traces they enter are dense."""
        estimate = self._check_estimate(estimate)
        names = list(self.params)
        grads = torch.autograd.grad(estimate.sum(), [self.params[n] for n in names], allow_unused=True)
        return {n: torch.zeros_like(self.params[n]) if g is None else (g.to_dense() if g.is_sparse else g).detach()
                for n, g in zip(names, grads)}

    def accumulate(self, estimate: torch.Tensor) -> dict[str, torch.Tensor]:
        """Decay the traces and add ``∇estimate``: ``e ← γλ e + ∇v`` (or the replacing / dutch rule).

        ``estimate`` is ``v(S_t)`` (or ``q(S_t, A_t)``) of every run, shape ``[*run_shape]`` or
        ``[*run_shape, 1]``, computed with grad. Returns the gradients ``x = ∇v``.
        """
        features = self.gradients(estimate)
        self._update_traces(features)
        return features

    def apply(self, td_error) -> None:
        """``θ ← θ + α δ e`` with the TD error ``δ`` of every run, shape ``[*run_shape]``."""
        delta = self._run_tensor(td_error, "td_error")
        scale = self.alpha * delta if isinstance(self.alpha, float) else self.alpha.to(delta.dtype) * delta
        with torch.no_grad():
            for name, p in self.params.items():
                p.add_(broadcast_to_param(scale, p, self.batch_dims) * self.traces[name])
        self._check_params()

    def step(self, estimate: torch.Tensor, td_error) -> None:
        """One step of the backward view: :meth:`accumulate` then :meth:`apply`."""
        self.accumulate(estimate)
        self.apply(td_error)

    # ------------------------------------------------------------------ state
    def state_dict(self) -> dict:
        return {"traces": {name: t.clone() for name, t in self.traces.items()}}

    def load_state_dict(self, state: dict) -> None:
        for name, trace in state["traces"].items():
            if name not in self.traces or trace.shape != self.traces[name].shape:
                raise ValueError(f"trace {name!r} of shape {tuple(trace.shape)} does not fit the parameters")
            self.traces[name] = trace.clone()

    # ------------------------------------------------------------------ internals
    def _update_traces(self, features: dict[str, torch.Tensor]) -> None:
        decay = self.gamma * self.lmbda
        per_run_decay = isinstance(decay, torch.Tensor)
        # A per-run γλ is applied here; the functional traces then run with γ = λ = 1.
        gamma, lmbda = (1.0, 1.0) if per_run_decay else (self.gamma, self.lmbda)
        decayed = {n: (broadcast_to_param(decay, t, self.batch_dims) * t if per_run_decay else t) for n, t in self.traces.items()}
        if self.trace == "accumulating":
            self.traces = {n: accumulating_trace(decayed[n], features[n], gamma, lmbda) for n in decayed}
        elif self.trace == "replacing":
            # A row read twice in one estimate (two tilings hashed onto one feature) has gradient 2 but is
            # just active: its trace is replaced by 1 as well.
            features = {n: torch.where(x > 1, torch.ones((), dtype=x.dtype), x) for n, x in features.items()}
            self.traces = {n: replacing_trace(decayed[n], features[n], gamma, lmbda,
                                              clear_other_actions=self.clear_other_actions) for n in decayed}
        else:
            self.traces = self._dutch(decayed, features, gamma, lmbda)

    def _dutch(self, decayed, features, gamma, lmbda):
        """Dutch traces over all parameters at once: ``eᵀx`` sums over every parameter of a run."""
        names = list(decayed)
        if len(names) == 1:  # no copy: one parameter is its own flat vector
            flat_e = decayed[names[0]].reshape(*self.run_shape, -1)
            flat_x = features[names[0]].reshape(*self.run_shape, -1).to(flat_e.dtype)
        else:
            flat_e = torch.cat([decayed[n].reshape(*self.run_shape, -1) for n in names], -1)
            flat_x = torch.cat([features[n].reshape(*self.run_shape, -1).to(flat_e.dtype) for n in names], -1)
        if isinstance(self.alpha, float):
            flat = dutch_trace(flat_e, flat_x, gamma, lmbda, self.alpha, feature_dims=1)
        else:
            # The same recursion with one α per run: e ← γλe + x − α ((γλe)ᵀx) x (γλ already in flat_e
            # when per run; else apply it here).
            decay = 1.0 if (gamma, lmbda) == (1.0, 1.0) else gamma * lmbda
            flat_e = decay * flat_e
            overlap = (flat_e * flat_x).sum(-1, keepdim=True)
            alpha = self.alpha.to(flat_e.dtype).reshape(*self.alpha.shape, 1)
            flat = flat_e + flat_x - alpha * overlap * flat_x
        out, start = {}, 0
        for n in names:
            size = decayed[n][(0,) * self.batch_dims].numel() if self.batch_dims else decayed[n].numel()
            out[n] = flat[..., start:start + size].reshape(decayed[n].shape)
            start += size
        return out

    def _check_run_shape(self) -> torch.Size:
        if not self.params:
            raise ValueError("params is empty: pass the value network or its parameters")
        run_shape = None
        for name, p in self.params.items():
            if p.ndim < self.batch_dims:
                raise ValueError(
                    f"parameter {name!r} of shape {tuple(p.shape)} has fewer dims than the {self.batch_dims} run "
                    f"dim(s) (batch_dims={self.batch_dims}); a parameter shared by all runs cannot have per-run traces"
                )
            shape = p.shape[: self.batch_dims]
            if run_shape is None:
                run_shape, first = shape, name
            elif shape != run_shape:
                raise ValueError(
                    f"parameter {name!r} has run dims {tuple(shape)} but {first!r} has {tuple(run_shape)}; every "
                    f"parameter needs the same {self.batch_dims} leading run dim(s)"
                )
        return torch.Size(run_shape)

    def _hyper(self, value, name: str, unit: bool):
        if isinstance(value, torch.Tensor) and value.ndim > 0:
            value = value.detach()
            if not value.is_floating_point():
                value = value.to(torch.get_default_dtype())
            bad = ~torch.isfinite(value) | (value < 0) | ((value > 1) if unit else torch.zeros_like(value, dtype=torch.bool))
            if bad.any():
                raise ValueError(f"{name} must lie in {'[0, 1]' if unit else '[0, inf)'}, got values {value[bad][:5].tolist()}")
            if value.ndim > self.batch_dims:
                raise ValueError(f"{name} of shape {tuple(value.shape)} has more dims than the run shape {tuple(self.run_shape)}")
            try:
                if torch.broadcast_shapes(value.shape, self.run_shape) != self.run_shape:
                    raise RuntimeError
            except RuntimeError:
                raise ValueError(f"{name} of shape {tuple(value.shape)} does not broadcast to the run shape {tuple(self.run_shape)}") from None
            return value.reshape((1,) * (self.batch_dims - value.ndim) + tuple(value.shape))
        try:
            number = float(value)
        except (TypeError, ValueError, RuntimeError):
            raise ValueError(f"{name} must be a number or a tensor broadcastable to the run shape, got {value!r}") from None
        if not (number >= 0 and (number <= 1 if unit else number < float("inf"))):
            raise ValueError(f"{name} must lie in {'[0, 1]' if unit else '[0, inf)'}, got {number}")
        return number

    def _run_tensor(self, value, name: str) -> torch.Tensor:
        value = torch.as_tensor(value)
        if value.shape == self.run_shape + (1,):
            value = value.squeeze(-1)
        if value.shape != self.run_shape:
            raise ValueError(f"{name} must have the run shape {tuple(self.run_shape)}, got {tuple(value.shape)}")
        if not torch.isfinite(value).all() and self.check_finite:
            raise ValueError(f"{name} holds NaN or infinite values")
        return value

    def _run_mask(self, mask, name: str) -> torch.Tensor:
        mask = torch.as_tensor(mask)
        if mask.shape == self.run_shape + (1,):
            mask = mask.squeeze(-1)
        if mask.shape != self.run_shape:
            raise ValueError(f"{name} must have the run shape {tuple(self.run_shape)}, got {tuple(mask.shape)}")
        return mask.bool()

    def _check_estimate(self, estimate: torch.Tensor) -> torch.Tensor:
        if not isinstance(estimate, torch.Tensor) or not estimate.requires_grad:
            raise ValueError(
                "estimate must be the current v(S_t) (or q(S_t, A_t)) of every run computed with grad from the "
                "parameters, e.g. V(td)['state_value'] outside torch.no_grad()"
            )
        if estimate.shape == self.run_shape + (1,):
            estimate = estimate.squeeze(-1)
        if estimate.shape != self.run_shape:
            raise ValueError(f"estimate must have the run shape {tuple(self.run_shape)} (or with a trailing 1), "
                             f"got {tuple(estimate.shape)}")
        return estimate

    def _check_params(self) -> None:
        if not self.check_finite:
            return
        for name, p in self.params.items():
            if not torch.isfinite(p).all():
                raise FloatingPointError(
                    f"parameter {name!r} became NaN or infinite after a trace update (step size too large?)"
                )

    def __repr__(self) -> str:
        return (f"{type(self).__name__}(trace={self.trace!r}, params={list(self.params)}, run_shape={list(self.run_shape)}, "
                f"gamma={self.gamma}, lmbda={self.lmbda}, alpha={self.alpha})")


class TrueOnlineTDLambda(EligibilityTraceUpdater):
    """True online TD(λ): dutch traces and the ``V_old`` correction (Sutton & Barto, 2nd ed., §12.5).

    Per step, with ``x = ∇v(S_t)``, ``V = v(S_t)``, ``V' = v(S_{t+1})`` (0 if terminal) and
    ``δ = R + γV' − V``::

        e ← γλ e + (1 − α γλ eᵀx) x
        θ ← θ + α (δ + V − V_old) e − α (V − V_old) x
        V_old ← V'

    For linear values (tables included) the weights after every step equal those of the online
    λ-return algorithm (van Seijen & Sutton 2014; van Seijen et al. 2016, JMLR), which redoes all updates
    of the episode with the λ-returns truncated at the current time. :meth:`reset` also sets
    ``V_old ← 0`` for the runs whose episode starts.

    The arguments are those of :class:`EligibilityTraceUpdater`, with ``trace`` fixed to ``"dutch"``.
    """

    def __init__(self, params, gamma, lmbda, alpha=0.1, batch_dims: int = 1, *, check_finite: bool = True):
        super().__init__(params, gamma, lmbda, trace="dutch", alpha=alpha, batch_dims=batch_dims,
                         check_finite=check_finite)
        first = next(iter(self.params.values()))
        self.value_old = torch.zeros(self.run_shape, dtype=first.dtype, device=first.device)

    def reset(self, episode_start_mask=None) -> None:
        super().reset(episode_start_mask)
        if episode_start_mask is None:
            self.value_old.zero_()
        else:
            mask = self._run_mask(episode_start_mask, "episode_start_mask")
            self.value_old = torch.where(mask, torch.zeros_like(self.value_old), self.value_old)

    def step(self, estimate: torch.Tensor, td_error, next_estimate=None) -> None:
        """One true online TD(λ) step; ``next_estimate`` is ``V' = v(S_{t+1})`` from before the step
        (0 where ``S_{t+1}`` is terminal), shape ``[*run_shape]``."""
        if next_estimate is None:
            raise ValueError("true online TD(λ) needs next_estimate, V' = v(S_{t+1}) (0 where terminal), for V_old")
        value = self._check_estimate(estimate).detach()
        next_value = self._run_tensor(next_estimate.detach() if isinstance(next_estimate, torch.Tensor)
                                      else next_estimate, "next_estimate")
        delta = self._run_tensor(td_error, "td_error")
        features = self.accumulate(estimate)
        correction = value - self.value_old.to(value.dtype)
        alpha = self.alpha if isinstance(self.alpha, float) else self.alpha.to(value.dtype)
        with torch.no_grad():
            for name, p in self.params.items():
                trace_scale = broadcast_to_param(alpha * (delta + correction), p, self.batch_dims)
                feature_scale = broadcast_to_param(alpha * correction, p, self.batch_dims)
                p.add_(trace_scale * self.traces[name] - feature_scale * features[name])
        self.value_old = next_value.to(self.value_old.dtype).clone()
        self._check_params()

    def state_dict(self) -> dict:
        return {**super().state_dict(), "value_old": self.value_old.clone()}

    def load_state_dict(self, state: dict) -> None:
        super().load_state_dict(state)
        self.value_old = state["value_old"].clone()


# ---------------------------------------------------------------------------------------------------
# Internals
# ---------------------------------------------------------------------------------------------------


def _named_params(params) -> dict[str, torch.Tensor]:
    if isinstance(params, nn.Module):
        named = dict(params.named_parameters())
    elif isinstance(params, Mapping):
        named = dict(params)
    elif isinstance(params, torch.Tensor):
        named = {"param0": params}
    elif isinstance(params, Iterable):
        named = {f"param{i}": p for i, p in enumerate(params)}
    else:
        raise TypeError(f"params must be an nn.Module, a dict of tensors or an iterable of tensors, got {type(params).__name__}")
    for name, p in named.items():
        if not isinstance(p, torch.Tensor) or not p.is_floating_point():
            raise ValueError(f"parameter {name!r} must be a floating tensor, got {type(p).__name__}"
                             + (f" of dtype {p.dtype}" if isinstance(p, torch.Tensor) else ""))
        if not p.requires_grad:
            raise ValueError(f"parameter {name!r} does not require grad: autograd cannot give ∇v for it")
    return named


def broadcast_to_param(value, param: torch.Tensor, batch_dims: int):
    """A run-shaped tensor (or a number) reshaped to broadcast over ``param``'s trailing dims."""
    if not isinstance(value, torch.Tensor) or value.ndim == 0:
        return value
    return value.reshape(value.shape + (1,) * (param.ndim - value.ndim)).to(param.dtype)


def control_trace_step(traces: EligibilityTraceUpdater, value_network, batch, loss_output, *,
                       watkins: bool = False) -> None:
    """One backward-view step of SARSA(λ) or Watkins's Q(λ) in :func:`~components.loops.online.run_online_control`.

    Pass it as ``after_update=lambda batch, output: control_trace_step(traces, q, batch, output)``, with
    the loss's gradient step left out (``optimizer=None``). For the last transition of every run
    (Sutton & Barto, 2nd ed., §12.7 and §12.10; lecture note 000, "Backward view Sarsa(λ)")::

        e ← γλ e + ∇Q(S, A)          (or the replacing / dutch trace of ``traces``)
        Q ← Q + α δ e                δ from the loss's ``td_error``
        e ← 0 where the episode ended, or where the run did not learn this step
        Watkins's Q(λ): e ← 0 where A' (chosen before the update) is not greedy in Q(S', ·)

    ``value_network`` is whatever the loss trains (a Q-table, a feature module followed by a linear head,
    a network): the trace is kept per parameter, so the same step serves all of them. A
    :class:`~components.objectives.SparseTraceUpdater` gets the rows the network read (its ``rows_key``)
    instead of a gradient, and touches only the entries with a trace.

    Args:
        traces: the runs' :class:`EligibilityTraceUpdater` over ``value_network``'s parameters.
        value_network: reads ``observation``, writes ``action_value``.
        batch: the loss input ``[n_runs, n]`` (its last step is the transition just taken), with
            ``update_mask`` and, for Watkins, ``("next", "action")`` and ``("next", "action_value")``.
        loss_output: the loss's output, with ``td_error`` ``[n_runs, n]``.
        watkins: cut the traces after an exploratory action A' (ties count as greedy).
    """
    step = batch[:, -1]
    learning = step["update_mask"]
    delta = loss_output["td_error"][:, -1]
    if hasattr(traces, "step_rows"):  # a SparseTraceUpdater: it needs the rows read, not a gradient
        with torch.no_grad():
            rows = value_network(step.select("observation").clone()).get(traces.rows_key)
        traces.step_rows(rows.reshape(rows.shape[0], -1), step["action"], delta, learning)
    else:
        q_values = value_network(step.select("observation").clone())["action_value"]
        q_taken = q_values.gather(-1, step["action"].unsqueeze(-1)).squeeze(-1)
        traces.step(q_taken * learning, delta)
    traces.reset(step["next", "done"].reshape(-1) | ~learning)
    if watkins:
        next_q = step["next", "action_value"]
        chosen = next_q.gather(-1, step["next", "action"].unsqueeze(-1)).squeeze(-1)
        traces.cut(chosen < next_q.amax(-1))
