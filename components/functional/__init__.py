"""The lectures' math as plain tensor functions: returns, TD targets, traces, importance sampling, off-policy targets.

No TensorDict and no ``nn.Module`` here: every function takes and returns ``torch`` tensors, and each is
tested against a slow, obvious Python loop (``tests/test_functional.py``). The modules and losses of
:mod:`components.modules` and :mod:`components.objectives` read TensorDict keys and call these.

* :mod:`~components.functional.td` -- one-step TD errors and the TD(0), SARSA, Expected SARSA and
  Q-learning targets; :func:`expected_values` and the bootstrap rule :func:`bootstrap_values`.
* :mod:`~components.functional.policies` -- ε-greedy, greedy and softmax probabilities over action values.
* :mod:`~components.functional.dynamics` -- one step of a finite MDP for a batch of copies (the
  environment's and the fused engine's), and the start-state draw.
* :mod:`~components.functional.episodes` -- running episode returns and lengths of batched runs.
* :mod:`~components.functional.returns` -- Monte-Carlo, n-step and λ-returns.
* :mod:`~components.functional.policy_gradient` -- the weights of policy-gradient losses: generalized
  advantage estimates, the episodic ``γ^t`` factor, advantage normalisation (the reward-to-go is
  :func:`discounted_returns`).
* :mod:`~components.functional.traces` -- accumulating, replacing and dutch eligibility traces.
* :mod:`~components.functional.importance` -- importance ratios ``ρ = π/μ`` in log space.
* :mod:`~components.functional.importance_sampling` -- Monte-Carlo importance sampling: episode ratios,
  ordinary and weighted estimates, per-decision returns.
* :mod:`~components.functional.off_policy` -- importance-corrected TD targets, off-policy n-step SARSA,
  and the general off-policy λ-return with trace coefficients (importance sampling, tree backup,
  Retrace, Watkins's Q(λ)).
* :mod:`~components.functional.features` -- row-major index arithmetic, tile coding and radial basis
  functions (the math of :mod:`components.modules.features`).
* :mod:`~components.functional.statistics` -- the standard error over independent runs, the RMS error
  of value estimates, the moving average of learning curves.
* :mod:`~components.functional.sampling` -- seeded inverse-CDF draws from categorical distributions
  (the finite MDPs' and the ε-greedy actor's sampler), and the derived seeds that keep components'
  random streams apart.

Conventions
-----------

**Time is the last dim.** A trajectory is a tensor of shape ``[*B, T]``: any batch ``*B`` (independent
runs, parallel envs), then time, as TorchRL rollouts give it once the trailing dim of size 1 of
``("next", "reward")`` and ``("next", "done")`` is squeezed. All per-step inputs of a call have exactly
that shape; action values and probabilities are ``[*B, T, A]``.

**Index t is one transition** ``s_t --a_t--> s_{t+1}``. ``rewards[..., t]`` is the reward of that
transition, ``r_t`` here and ``R_{t+1}`` in Sutton & Barto. ``next_values[..., t]`` is the bootstrap value
of ``s_{t+1}``: ``V(s_{t+1})`` for TD, ``Q(s_{t+1}, a_{t+1})`` for SARSA, ``Σ_a π(a|s_{t+1}) Q(s_{t+1}, a)``
for Expected SARSA, ``max_a Q(s_{t+1}, a)`` for Q-learning. So the book's ``V(S_{t+n})`` is
``next_values[..., t+n-1]``.

**Flags.** ``terminated[..., t]`` is True if ``s_{t+1}`` is terminal: its value is 0, and
``next_values[..., t]`` is ignored there (it may be NaN). ``done[..., t]`` is True if the episode ended
after step ``t`` for any reason, terminated or truncated by a time limit; a terminated step counts as
done even if ``done`` says otherwise. Flags are bool tensors (0/1 numbers are accepted).

**Termination zeroes the bootstrap, truncation does not.** A truncated step (``done & ~terminated``)
bootstraps from ``next_values[..., t]``. So does the last step of the trajectory when it is not done:
the trajectory was cut, the episode goes on.

**Episodes are concatenated.** Steps after a ``done`` belong to the next episode. Returns never flow
across a ``done``: no reward or value of the next episode enters a return of the previous one.

**Numbers.** ``gamma`` and ``lmbda`` are Python floats in [0, 1] (``lmbda`` of :func:`lambda_returns`
and :func:`generalized_advantage_estimates` may also be a ``[*B, T]`` tensor); ``n`` is an integer >= 1. Any floating dtype works and is kept: a
target has the wider dtype of its value inputs, a trace keeps the dtype of ``trace`` (integer inputs
become the default dtype). Bad input raises ``ValueError`` naming the argument and what is allowed.

**Kernels and checked functions.** The functions users call check and convert their arguments and raise
a ``ValueError`` naming the bad one (the checks are :mod:`components.checks`); the math itself is an
unchecked *kernel* with no data-dependent Python branch, no ``.item()`` and no raise, which
``torch.compile`` can trace: :func:`bootstrap_values`, the ``*_unchecked`` policies, :func:`finite_mdp_step`,
:func:`finite_mdp_start`, :func:`update_episode_statistics` and
:func:`generalized_advantage_estimates_unchecked`. The composed path and the compiled engine
(:class:`~components.loops.fused_control.FusedTabularControl`) call the same kernels.

**Loops.** Nothing loops over batch elements. λ-returns and Monte-Carlo returns loop backwards over
``T``; n-step returns loop over ``n``; one-step targets and traces are single tensor expressions.

Why not TorchRL's ``torchrl.objectives.value.functional``: it computes the same TD(0), TD(1) and TD(λ)
numbers (the tests check this) but multiplies terminal bootstraps by ``1 − terminated`` (a NaN stored for
a terminal state poisons the episode) and has no n-step return, no control targets and no traces
(:doc:`/design`, "Where the kit does not use TorchRL's part").
"""

from components.functional.features import (
    cartesian_grid,
    rbf_features,
    ravel_index,
    tile_coordinates,
    tile_coordinates_to_indices,
    tile_features,
    tile_indices,
    tile_offsets,
    unravel_index,
)
from components.functional.dynamics import FiniteDynamics, finite_dynamics, finite_mdp_start, finite_mdp_step
from components.functional.episodes import update_episode_statistics
from components.functional.importance import importance_ratios, log_importance_ratios, log_probabilities_of_actions
from components.functional.importance_sampling import (
    cumulative_ratios,
    importance_weighted_returns,
    log_cumulative_ratios,
    ordinary_importance_sampling,
    per_decision_returns,
    weighted_importance_sampling,
)
from components.functional.off_policy import (
    CORRECTIONS,
    off_policy_lambda_returns,
    off_policy_n_step_sarsa_returns,
    off_policy_state_lambda_returns,
    off_policy_td_targets,
    trace_coefficients,
)
from components.functional.policy_gradient import (
    episode_discounts,
    generalized_advantage_estimates,
    generalized_advantage_estimates_unchecked,
    normalize_advantages,
)
from components.functional.returns import discounted_returns, lambda_returns, n_step_returns
from components.functional.sampling import sample_categorical, sample_from_cdf, spawn_seeds
from components.functional.statistics import moving_average, rms_error, standard_error
from components.functional.policies import (
    align_with_leading_dims,
    epsilon_greedy_probabilities,
    epsilon_greedy_probabilities_unchecked,
    greedy_probabilities,
    greedy_probabilities_unchecked,
    softmax_probabilities,
    softmax_probabilities_unchecked,
)
from components.functional.td import (
    bootstrap_values,
    expected_sarsa_targets,
    expected_values,
    q_learning_targets,
    sarsa_targets,
    td_errors,
    td_targets,
)
from components.functional.traces import accumulating_trace, dutch_trace, replacing_trace, reset_traces

__all__ = [
    # features
    "cartesian_grid",
    "rbf_features",
    "ravel_index",
    "tile_coordinates",
    "tile_coordinates_to_indices",
    "tile_features",
    "tile_indices",
    "tile_offsets",
    "unravel_index",
    # statistics
    "moving_average",
    "rms_error",
    "standard_error",
    # td
    "td_targets",
    "td_errors",
    "sarsa_targets",
    "expected_sarsa_targets",
    "q_learning_targets",
    "expected_values",
    "bootstrap_values",
    # policies (checked, and the kernels they call)
    "epsilon_greedy_probabilities",
    "greedy_probabilities",
    "softmax_probabilities",
    "epsilon_greedy_probabilities_unchecked",
    "greedy_probabilities_unchecked",
    "softmax_probabilities_unchecked",
    "align_with_leading_dims",
    # sampling
    "sample_from_cdf",
    "sample_categorical",
    "spawn_seeds",
    # finite-MDP dynamics and episode bookkeeping (kernels)
    "FiniteDynamics",
    "finite_dynamics",
    "finite_mdp_start",
    "finite_mdp_step",
    "update_episode_statistics",
    # returns
    "discounted_returns",
    "n_step_returns",
    "lambda_returns",
    # policy-gradient weights
    "generalized_advantage_estimates",
    "generalized_advantage_estimates_unchecked",
    "episode_discounts",
    "normalize_advantages",
    # traces
    "accumulating_trace",
    "replacing_trace",
    "dutch_trace",
    "reset_traces",
    # importance ratios and off-policy targets
    "log_importance_ratios",
    "importance_ratios",
    "log_probabilities_of_actions",
    "log_cumulative_ratios",
    "cumulative_ratios",
    "importance_weighted_returns",
    "per_decision_returns",
    "ordinary_importance_sampling",
    "weighted_importance_sampling",
    "CORRECTIONS",
    "off_policy_td_targets",
    "off_policy_n_step_sarsa_returns",
    "trace_coefficients",
    "off_policy_lambda_returns",
    "off_policy_state_lambda_returns",
]
