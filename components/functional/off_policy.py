"""Off-policy targets: importance-corrected TD targets, off-policy n-step SARSA, general off-policy λ-returns.

Off-policy learning evaluates a *target* policy π from data of a *behaviour* policy μ (lecture note 000,
"Off-Policy Learning"; note 004, "On-Policy and Off-Policy Learning"). The lectures give two mechanisms:
importance sampling, which reweights what μ did by ``ρ = π(a|s) / μ(a|s)``
(:mod:`~components.functional.importance`), and Q-learning / Expected SARSA, which bootstrap from the
target policy's value ``Σ_a π(a|s') Q(s', a)`` so that no ratio is needed after one step. The
multi-step methods here combine the two:

* :func:`off_policy_td_targets` -- the lecture's one-step importance-sampled TD target ``ρ_t (r_t + γ V(s_{t+1}))``.
* :func:`off_policy_n_step_sarsa_returns` -- n-step SARSA return and its weight ``ρ_{t+1:t+n}`` (S&B §7.3).
* :func:`off_policy_lambda_returns` -- the general off-policy λ-return for action values with a per-step
  trace coefficient ``c`` (Munos et al. 2016; S&B §12.9-12.10), and :func:`trace_coefficients` for
  the four classic choices of ``c``:

  ===============  ==============================  ================================================
  correction       ``c_t``                         method
  ===============  ==============================  ================================================
  ``is``           ``λ ρ_t``                       per-decision importance sampling (S&B §12.9 eq. 12.26)
  ``tree_backup``  ``λ π(a_t|s_t)``                Tree-Backup(λ) (Precup et al. 2000; S&B §12.10)
  ``retrace``      ``λ min(1, ρ_t)``               Retrace(λ) (Munos et al. 2016)
  ``q_lambda``     ``λ 1[π(a_t|s_t) > 0]``         Watkins's Q(λ) when π is greedy (S&B §12.10)
  ===============  ==============================  ================================================

* :func:`off_policy_state_lambda_returns` -- the per-decision importance-sampled λ-return for state
  values, with control variates (S&B §12.9 eq. 12.22).

Index conventions
-----------------

Everything follows the package conventions (:mod:`components.functional`: ``[*B, T]``, time last, index
``t`` is the transition ``s_t --a_t--> s_{t+1}``, termination zeroes the bootstrap, truncation does not,
nothing crosses a ``done``). In addition:

* ``ratios[..., t] = ρ_t = π(a_t|s_t) / μ(a_t|s_t)``: the ratio of the action *taken at step t*, computed
  from the ``action_log_prob`` stored with transition ``t`` (:func:`~components.functional.importance.importance_ratios`).
* ``coefficients[..., t] = c_t``: the trace coefficient of the action taken at step ``t``. The return of
  step ``t`` uses ``c_{t+1} = coefficients[..., t+1]``: how much of the sampled continuation after
  ``a_{t+1}`` to keep. So ``coefficients`` is indexed like ``ratios`` and ``action_values``, not like
  ``next_values``; the coefficient of the first step of an episode is never used.
* ``action_values[..., t] = Q(s_t, a_t)``. Step ``t`` reads ``action_values[..., t+1] = Q(s_{t+1}, a_{t+1})``
  when ``t+1`` belongs to its episode.
* ``next_ratios[..., t]`` (n-step SARSA only) is the ratio of ``a_{t+1}``, the action whose value
  ``next_values[..., t] = Q(s_{t+1}, a_{t+1})`` is; within an episode it is ``ratios[..., t+1]``, at a
  truncation or at the trajectory's end it is the ratio of the action chosen in the last next state.

A ratio of 0 (``π(a|s) = 0``) is allowed and cuts what follows; ``μ(a|s) = 0`` where ``π(a|s) > 0`` can
never reach these functions as a ratio: :func:`~components.functional.importance.log_importance_ratios`
reports it.

Why not TorchRL: it has no importance-weighted TD target and no Retrace, Tree-Backup or Watkins Q(λ)
return for action values (its ``VTrace`` is IMPALA's, for state values).
"""

from __future__ import annotations

import torch

from components.checks import (check_count, check_flags, check_float_tensor, check_lambda, check_same_shape,
                               check_unit_interval)
from components.functional.returns import n_step_returns, shift_left
from components.functional.td import bootstrap_values, td_targets

__all__ = [
    "CORRECTIONS",
    "off_policy_td_targets",
    "off_policy_n_step_sarsa_returns",
    "trace_coefficients",
    "off_policy_lambda_returns",
    "off_policy_state_lambda_returns",
]

CORRECTIONS = ("is", "tree_backup", "retrace", "q_lambda")
"""The off-policy corrections: the trace coefficient ``c`` of :func:`trace_coefficients`."""


# ---------------------------------------------------------------------------------------------------
# One step
# ---------------------------------------------------------------------------------------------------


def off_policy_td_targets(rewards, next_values, terminated, ratios, gamma: float) -> torch.Tensor:
    """Importance-sampled one-step TD target for state values: ``ρ_t (r_t + γ (1 - terminated_t) V(s_{t+1}))``.

    Lecture note 000, "Importance Sampling for Off-Policy TD": weight the TD target ``R + γ V(S')`` by a
    single importance ratio,

        ``V(S_t) ← V(S_t) + α (ρ_t (R_{t+1} + γ V(S_{t+1})) − V(S_t))``,   ``ρ_t = π(A_t|S_t) / μ(A_t|S_t)``,

    so this function returns the lecture's target and the update is the usual ``½ (target − V(s_t))²``
    step. Sutton & Barto (2nd ed., §7.3 eq. 7.9 with n = 1) weight the *error* instead,
    ``V ← V + α ρ_t (R + γ V(S') − V)``: the same expected update under μ (both equal
    ``E_π[R + γ V(S')] − V(S)``), a different sample. Get the book's version as
    :func:`off_policy_state_lambda_returns` with ``lmbda = 0`` (``ρ_t (r_t + γ V') + (1 − ρ_t) V(s_t)``).

    Where ``ρ_t = 0`` (π never takes ``a_t``) the target is 0, as in the lecture's formula.

    Args:
        rewards: ``r_t``, shape ``[*B, T]``.
        next_values: ``V(s_{t+1})``, shape ``[*B, T]``; ignored where terminated (may be NaN there).
        terminated: True where ``s_{t+1}`` is terminal, shape ``[*B, T]``.
        ratios: ``ρ_t``, the ratio of the action taken at step ``t``, shape ``[*B, T]``, finite and >= 0.
        gamma: discount γ in [0, 1].

    Returns:
        the targets, shape ``[*B, T]``.
    """
    targets = td_targets(rewards, next_values, terminated, gamma)
    ratios = _check_ratios(ratios, "ratios", targets.shape)
    dtype = torch.promote_types(targets.dtype, ratios.dtype)
    return ratios.to(dtype) * targets.to(dtype)


# ---------------------------------------------------------------------------------------------------
# n steps
# ---------------------------------------------------------------------------------------------------


def off_policy_n_step_sarsa_returns(
    rewards, next_values, next_ratios, terminated, done, gamma: float, n: int, *, expected: bool = False
) -> tuple[torch.Tensor, torch.Tensor]:
    """Off-policy n-step SARSA: the n-step return ``G_{t:t+n}`` and its importance weight ``ρ_{t+1:t+n}``.

    Sutton & Barto, 2nd ed., §7.3 eq. 7.11:

        ``Q(S_t, A_t) ← Q(S_t, A_t) + α ρ_{t+1:t+n} [G_{t:t+n} − Q(S_t, A_t)]``,
        ``ρ_{t+1:t+n} = Π_{k=t+1}^{min(t+n, T_end−1)} π(A_k|S_k) / μ(A_k|S_k)``,

    with ``G_{t:t+n}`` the n-step SARSA return (eq. 7.4) ``r_t + … + γ^{n−1} r_{t+n−1} + γ^n Q(s_{t+n}, a_{t+n})``.
    The first action ``a_t`` needs no ratio (``Q(s_t, a_t)`` is conditioned on it); every later action
    up to and including the one bootstrapped from does. The weight multiplies the *update*, not the
    target, so the function returns the two separately: the caller minimises ``½ w_t (G_t − Q(s_t, a_t))²``
    (one SGD step of it at step size α is eq. 7.11).

    The return is :func:`~components.functional.n_step_returns` (cut at the episode's end; bootstrap at a
    truncation and at the trajectory's end; none at termination). The weight takes the ratios of the
    actions ``a_{t+1}, …`` of the same episode up to the last step ``ℓ = min(t+n−1, end of episode)`` of
    the sum, plus the ratio of the bootstrap action ``a_{ℓ+1}`` unless ``s_{ℓ+1}`` is terminal (no action
    there: the book's upper limit ``T − 1``). No ratio of the next episode enters it.

    With ``expected=True`` it is the off-policy n-step *Expected* SARSA of §7.3 (last paragraph): pass
    ``next_values = Σ_a π(a|s_{t+1}) Q(s_{t+1}, a)``; the bootstrap is an expectation under π, so its
    action needs no ratio and the weight is ``ρ_{t+1:t+n−1}``. With ``n = 1`` that weight is 1: Expected
    SARSA is off-policy without importance sampling.

    Args:
        rewards: ``r_t``, shape ``[*B, T]``.
        next_values: ``Q(s_{t+1}, a_{t+1})`` (or the expected value with ``expected=True``), shape
            ``[*B, T]``; ignored where terminated.
        next_ratios: ``ρ_{t+1} = π(a_{t+1}|s_{t+1}) / μ(a_{t+1}|s_{t+1})``, the ratio of the action whose
            value ``next_values[..., t]`` holds, shape ``[*B, T]``, finite and >= 0; ignored (may be NaN)
            where terminated. Within an episode ``next_ratios[..., t] = ratios[..., t+1]``.
        terminated: True where ``s_{t+1}`` is terminal, shape ``[*B, T]``.
        done: True where the episode ended after step ``t`` (terminated or truncated), shape ``[*B, T]``.
        gamma: discount γ in [0, 1].
        n: number of rewards before bootstrapping, an integer >= 1.
        expected: bootstrap from an expected value (no ratio for the bootstrap action).

    Returns:
        ``(returns, weights)``, both ``[*B, T]``: ``G_{t:t+n}`` and ``ρ_{t+1:t+n}`` (``ρ_{t+1:t+n−1}`` with
        ``expected=True``). ``weights`` is 1 where no ratio enters (e.g. the last step before termination).
    """
    returns = n_step_returns(rewards, next_values, terminated, done, gamma, n)
    n = check_count(n, "n")
    terminated = check_flags(terminated, "terminated")
    done = check_flags(done, "done")
    next_ratios = _check_ratios(next_ratios, "next_ratios", returns.shape, ignored=terminated)
    weights = torch.ones(returns.shape, dtype=torch.promote_types(returns.dtype, next_ratios.dtype))
    n_steps = returns.shape[-1]
    if n_steps == 0:
        return returns, weights
    ratios = torch.where(terminated, torch.ones((), dtype=weights.dtype), next_ratios.to(weights.dtype))
    stops = done | terminated
    stops[..., -1] = True  # a sum runs to the end of its episode or of the trajectory, whichever comes first
    still_inside = torch.ones_like(stops)  # step t+k belongs to t's episode and lies inside the trajectory
    for k in range(min(n, n_steps)):
        stops_k = shift_left(stops, k, fill=True)
        terminated_k = shift_left(terminated, k, fill=False)
        ratio_k = shift_left(ratios, k, fill=1.0)  # ρ of a_{t+k+1}
        last_k = still_inside & (stops_k | (k == n - 1))
        # a_{t+k+1} is followed (not the last step) or bootstrapped from (last step, s_{t+k+1} not terminal).
        uses_ratio = (still_inside & ~last_k) | (last_k & ~terminated_k & (not expected))
        weights = weights * torch.where(uses_ratio, ratio_k, 1.0)
        still_inside = still_inside & ~stops_k
    return returns, weights


# ---------------------------------------------------------------------------------------------------
# λ-returns
# ---------------------------------------------------------------------------------------------------


def trace_coefficients(correction: str, lmbda, *, target_probs=None, ratios=None, log_ratios=None) -> torch.Tensor:
    """Per-step trace coefficients ``c_t`` of the classic off-policy λ-returns (Munos et al. 2016, Table 1).

    =================  ===========================  ================================================
    ``correction``     ``c_t``                      needs
    =================  ===========================  ================================================
    ``"is"``           ``λ ρ_t``                    ``ratios`` or ``log_ratios``
    ``"tree_backup"``  ``λ π(a_t|s_t)``             ``target_probs``
    ``"retrace"``      ``λ min(1, ρ_t)``            ``ratios`` or ``log_ratios``
    ``"q_lambda"``     ``λ 1[π(a_t|s_t) > 0]``      ``target_probs``
    =================  ===========================  ================================================

    * ``"is"``: per-decision importance sampling with control variates (Sutton & Barto, 2nd ed., §12.9
      eq. 12.26). Unbiased, but the product of ratios along a trace can grow without bound.
    * ``"tree_backup"``: Tree-Backup(λ) (Precup, Sutton & Singh 2000; S&B §12.10). Needs no μ at all;
      cuts traces even on-policy (``c < λ`` whenever π is stochastic).
    * ``"retrace"``: Retrace(λ) (Munos, Stepleton, Harutyunyan & Bellemare 2016, "Safe and efficient
      off-policy reinforcement learning"). ``c_t <= λ`` always, ``= λ`` on-policy.
    * ``"q_lambda"``: keep the trace while π would also take ``a_t``, cut it (``c = 0``) at the first
      action π never takes. With the greedy target policy (``π(a|s) > 0`` iff ``a`` is greedy, ties
      included) this is Watkins's Q(λ) (Watkins 1989; S&B §12.10), and tree backup with a greedy π
      without ties is the same. With a π that gives every action positive probability it never cuts
      (``c = λ``: Harutyunyan et al. 2016's Q^π(λ), safe only when π and μ are close).

    ``c_t`` belongs to the action taken at step ``t`` (it is indexed like ``ratios``); the λ-return of
    step ``t`` uses ``c_{t+1}`` (see :func:`off_policy_lambda_returns`).

    Args:
        correction: one of :data:`CORRECTIONS`: ``"is"``, ``"tree_backup"``, ``"retrace"``, ``"q_lambda"``.
        lmbda: λ in [0, 1], a number or a tensor of the shape of the per-step input (one λ per step).
        target_probs: ``π(a_t|s_t)`` of the actions taken, in [0, 1], shape ``[*B, T]``.
        ratios: ``ρ_t``, finite and >= 0, shape ``[*B, T]``.
        log_ratios: ``log ρ_t`` (``−inf`` where π = 0), shape ``[*B, T]``; preferred for ``"retrace"``:
            ``min(1, ρ)`` is computed as ``exp(min(0, log ρ))``, which cannot overflow. Give ``ratios`` or
            ``log_ratios``, not both.

    Returns:
        ``c``, the shape of the input used, >= 0.

    Raises:
        ValueError: unknown ``correction``; the input the correction needs is missing; ``ratios`` and ``log_ratios``
            both given; λ outside [0, 1]; probabilities outside [0, 1]; negative, NaN or infinite ratios.
    """
    if correction not in CORRECTIONS:
        raise ValueError(f"correction must be one of {', '.join(map(repr, CORRECTIONS))}, got {correction!r}")
    if correction in ("is", "retrace"):
        if (ratios is None) == (log_ratios is None):
            raise ValueError(
                f"correction={correction!r} needs the importance ratios: give exactly one of ratios= or log_ratios= "
                f"(got {'both' if ratios is not None else 'neither'})"
            )
        if log_ratios is not None:
            log_ratios = check_float_tensor(log_ratios, "log_ratios")
            if log_ratios.isnan().any() or (log_ratios == float("inf")).any():
                raise ValueError("log_ratios must be finite or −inf (π = 0), got NaN or +inf")
            base = log_ratios.clamp(max=0.0).exp() if correction == "retrace" else log_ratios.exp()
            if not torch.isfinite(base).all():
                raise ValueError("log_ratios too large: exp(log ρ) overflows; use correction='retrace' or clip the ratios")
        else:
            ratios = _check_ratios(ratios, "ratios", None)
            base = ratios.clamp(max=1.0) if correction == "retrace" else ratios
    else:
        if target_probs is None:
            raise ValueError(f"correction={correction!r} needs target_probs= (π(a_t|s_t) of the actions taken)")
        target_probs = check_float_tensor(target_probs, "target_probs")
        if not ((target_probs >= 0) & (target_probs <= 1 + 1e-6)).all():  # also rejects NaN
            raise ValueError(
                f"target_probs must be probabilities in [0, 1], got values from "
                f"{target_probs.nan_to_num(nan=float('inf')).min().item():.6g} to {target_probs.max().item():.6g}"
            )
        base = target_probs.clamp(max=1.0) if correction == "tree_backup" else (target_probs > 0).to(target_probs.dtype)
    lmbda = _check_step_lambda(lmbda, base)
    return lmbda * base


def off_policy_lambda_returns(
    rewards, action_values, next_expected_values, coefficients, terminated, done, gamma: float
) -> torch.Tensor:
    """General off-policy λ-return for action values, with per-step trace coefficients ``c``.

    The recursion, backwards in time within each episode (Munos et al. 2016, the return of the operator
    ``ℛ``; Sutton & Barto, 2nd ed., eq. 12.26 with ``c = λρ`` and §12.10 with ``c = λπ``):

        ``G_t = r_t + γ (1 − terminated_t) [ V̄(s_{t+1}) + c_{t+1} (G_{t+1} − Q(s_{t+1}, a_{t+1})) ]``,

    ``V̄(s) = Σ_a π(a|s) Q(s, a)``. At the last step of an episode (``done_t``) or of the trajectory there is
    no sampled continuation: ``G_t = r_t + γ (1 − terminated_t) V̄(s_{t+1})`` (truncation and the
    trajectory's end bootstrap from ``V̄`` only; termination zeroes it). Unrolled, it is the current
    estimate plus discounted, trace-weighted expected-TD errors (Munos et al. eq. for ``ℛQ``; S&B eq. 12.27):

        ``G_t = Q(s_t, a_t) + Σ_{k=t}^{e} γ^{k−t} (Π_{i=t+1}^{k} c_i) δ_k``,
        ``δ_k = r_k + γ (1 − terminated_k) V̄(s_{k+1}) − Q(s_k, a_k)``,

    ``e`` the last step of ``t``'s episode in the trajectory. The choice of ``c`` gives the algorithm
    (:func:`trace_coefficients`). Identities: ``c = 0`` (λ = 0) is the Expected SARSA target
    :func:`~components.functional.expected_sarsa_targets`; on-policy ``c = λ`` with ``V̄`` replaced by the
    sampled ``Q(s_{t+1}, a_{t+1})`` is SARSA(λ)'s :func:`~components.functional.lambda_returns`; greedy
    π with ``c = λ 1[a greedy]`` is Watkins's Q(λ) return, the λ-return of max-bootstraps cut at the first
    non-greedy action.

    Args:
        rewards: ``r_t``, shape ``[*B, T]``.
        action_values: ``Q(s_t, a_t)`` of the actions taken, shape ``[*B, T]`` (detach it for a
            semi-gradient target). ``action_values[..., t+1]`` enters ``G_t`` only when step ``t+1``
            belongs to ``t``'s episode.
        next_expected_values: ``V̄(s_{t+1}) = Σ_a π(a|s_{t+1}) Q(s_{t+1}, a)``, shape ``[*B, T]``; ignored
            where terminated (may be NaN there).
        coefficients: ``c_t``, the trace coefficient of the action taken at step ``t``, shape ``[*B, T]``,
            finite and >= 0. ``G_t`` uses ``coefficients[..., t+1]``; entries at the first step of an episode
            are never used.
        terminated: True where ``s_{t+1}`` is terminal, shape ``[*B, T]``.
        done: True where the episode ended after step ``t`` (terminated or truncated), shape ``[*B, T]``.
        gamma: discount γ in [0, 1].

    Returns:
        ``G``, shape ``[*B, T]``, in the widest floating dtype of the value inputs.
    """
    gamma = check_unit_interval(gamma, "gamma")
    rewards = check_float_tensor(rewards, "rewards")
    action_values = check_float_tensor(action_values, "action_values")
    next_expected_values = check_float_tensor(next_expected_values, "next_expected_values")
    terminated = check_flags(terminated, "terminated")
    done = check_flags(done, "done")
    coefficients = _check_ratios(coefficients, "coefficients", None)
    check_same_shape(rewards.shape, action_values=action_values, next_expected_values=next_expected_values,
                      coefficients=coefficients, terminated=terminated, done=done)
    dtype = rewards.dtype
    for tensor in (action_values, next_expected_values, coefficients):
        dtype = torch.promote_types(dtype, tensor.dtype)
    rewards, action_values, coefficients = rewards.to(dtype), action_values.to(dtype), coefficients.to(dtype)
    bootstrap = bootstrap_values(next_expected_values.to(dtype), terminated)
    episode_ends = done | terminated
    n_steps = rewards.shape[-1]
    if n_steps == 0:
        return rewards.clone()
    zero = torch.zeros((), dtype=dtype, device=rewards.device)
    returns = [None] * n_steps
    following = rewards[..., -1] + gamma * bootstrap[..., -1]  # the trajectory's last step bootstraps
    returns[-1] = following
    for t in reversed(range(n_steps - 1)):
        correction = coefficients[..., t + 1] * (following - action_values[..., t + 1])
        correction = torch.where(episode_ends[..., t], zero, correction)  # nothing of the next episode
        following = rewards[..., t] + gamma * (bootstrap[..., t] + correction)
        returns[t] = following
    return torch.stack(returns, dim=-1)


def off_policy_state_lambda_returns(
    rewards, values, next_values, ratios, terminated, done, gamma: float, lmbda
) -> torch.Tensor:
    """Per-decision importance-sampled λ-return for state values, with control variates.

    Sutton & Barto, 2nd ed., §12.9 eq. 12.22 (the bootstrapping generalisation of eq. 7.13):

        ``G^λs_t = ρ_t (r_t + γ (1 − terminated_t) [(1 − λ_{t+1}) V(s_{t+1}) + λ_{t+1} G^λs_{t+1}]) + (1 − ρ_t) V(s_t)``,

    ``ρ_t = π(a_t|s_t) / μ(a_t|s_t)``. At the last step of an episode or of the trajectory ``G^λs_{t+1}`` is
    replaced by ``V(s_{t+1})`` (0 if terminal). Where ``ρ_t = 0`` the return is ``V(s_t)``: no update.
    The control variate ``(1 − ρ_t) V(s_t)`` keeps the expectation and removes the variance a zero ratio
    would add. With a fixed ``V`` (``next_values[..., t] = values[..., t+1]`` inside an episode) it is the
    sum of TD errors ``V(s_t) + Σ_k δ_k Π_{i=t}^{k} ρ_i Π_{i=t+1}^{k} γλ`` (eq. 12.24, exact then).

    ``ρ = 1`` gives :func:`~components.functional.lambda_returns`; ``λ = 0`` gives
    ``V(s_t) + ρ_t (r_t + γ V(s_{t+1}) − V(s_t))``, the book's error-weighted one-step update (compare the
    lecture's target-weighted :func:`off_policy_td_targets`).

    Args:
        rewards: ``r_t``, shape ``[*B, T]``.
        values: ``V(s_t)``, shape ``[*B, T]``.
        next_values: ``V(s_{t+1})``, shape ``[*B, T]``; ignored where terminated.
        ratios: ``ρ_t`` of the action taken at step ``t``, shape ``[*B, T]``, finite and >= 0.
        terminated: True where ``s_{t+1}`` is terminal, shape ``[*B, T]``.
        done: True where the episode ended after step ``t``, shape ``[*B, T]``.
        gamma: discount γ in [0, 1].
        lmbda: λ in [0, 1], a number or a ``[*B, T]`` tensor; ``lmbda[..., t]`` is ``λ_{t+1}``, as in
            :func:`~components.functional.lambda_returns`.

    Returns:
        ``G^λs``, shape ``[*B, T]``.
    """
    gamma = check_unit_interval(gamma, "gamma")
    rewards = check_float_tensor(rewards, "rewards")
    values = check_float_tensor(values, "values")
    next_values = check_float_tensor(next_values, "next_values")
    terminated = check_flags(terminated, "terminated")
    done = check_flags(done, "done")
    ratios = _check_ratios(ratios, "ratios", None)
    check_same_shape(rewards.shape, values=values, next_values=next_values, ratios=ratios,
                      terminated=terminated, done=done)
    dtype = rewards.dtype
    for tensor in (values, next_values, ratios):
        dtype = torch.promote_types(dtype, tensor.dtype)
    rewards, values, ratios = rewards.to(dtype), values.to(dtype), ratios.to(dtype)
    lmbda = check_lambda(lmbda, rewards)
    bootstrap = bootstrap_values(next_values.to(dtype), terminated)
    episode_ends = done | terminated
    n_steps = rewards.shape[-1]
    if n_steps == 0:
        return rewards.clone()
    returns = [None] * n_steps
    following = bootstrap[..., -1]
    for t in reversed(range(n_steps)):
        lmbda_t = lmbda[..., t] if isinstance(lmbda, torch.Tensor) else lmbda
        continuation = torch.where(episode_ends[..., t], bootstrap[..., t], following)
        on_policy = rewards[..., t] + gamma * ((1 - lmbda_t) * bootstrap[..., t] + lmbda_t * continuation)
        following = ratios[..., t] * on_policy + (1 - ratios[..., t]) * values[..., t]
        returns[t] = following
    return torch.stack(returns, dim=-1)


# ---------------------------------------------------------------------------------------------------
# Internals
# ---------------------------------------------------------------------------------------------------


def _check_ratios(x, name: str, expected_shape, ignored=None) -> torch.Tensor:
    """``x`` as a floating tensor of finite values >= 0 (NaN allowed where ``ignored``)."""
    x = check_float_tensor(x, name)
    if expected_shape is not None:
        check_same_shape(expected_shape, **{name: x})
    valid = torch.isfinite(x) & (x >= 0)
    if ignored is not None:
        valid = valid | ignored
    if not valid.all():
        index = (~valid).nonzero()[0].tolist()
        raise ValueError(
            f"{name} must be finite and >= 0, got {x[tuple(index)].item()} at index [{', '.join(map(str, index))}]"
        )
    return x


def _check_step_lambda(lmbda, like: torch.Tensor):
    """λ as a float in [0, 1], or a tensor of ``like``'s shape with every entry in [0, 1]."""
    if isinstance(lmbda, torch.Tensor) and lmbda.ndim > 0:
        lmbda = check_float_tensor(lmbda, "lmbda")
        if lmbda.shape != like.shape:
            raise ValueError(f"lmbda as a tensor must have the shape of the per-step input, {tuple(like.shape)}, "
                             f"got {tuple(lmbda.shape)}")
        if not ((lmbda >= 0) & (lmbda <= 1)).all():
            raise ValueError(f"lmbda must lie in [0, 1] at every step, got values from {lmbda.min().item()} to "
                             f"{lmbda.max().item()}")
        return lmbda.to(like.dtype)
    return check_unit_interval(lmbda, "lmbda")
