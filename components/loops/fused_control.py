"""One-step tabular TD control on a finite MDP, many runs at once, as one compiled step.

The same algorithm as :func:`~components.loops.online.run_online_control` with a
:class:`~components.modules.QTable`, an :class:`~components.modules.EpsilonGreedyActor` (constant ε) and
a one-step :class:`~components.objectives.ActionValueLoss` (Sutton & Barto, 2nd ed., §6.4-6.6)::

    Q(S, A) ← Q(S, A) + α [R + γ B − Q(S, A)]
    B = Q(S', A')                    SARSA (A' ~ ε-greedy(Q(S', ·)), chosen before the update)
        Σ_a π(a|S') Q(S', a)         Expected SARSA (π the ε-greedy policy of Q)
        max_a Q(S', a)               Q-learning
    B = 0 if S' is terminal (not if the episode was only truncated by a time limit)

Why it exists: the composed loop pays for TensorDicts, modules, autograd and the optimizer at every
step (``docs/benchmarks.rst``). Here the whole step works on bare tensors and calls the functional
layer's kernels, the same functions the composed path calls: the finite-MDP step
(:func:`~components.functional.finite_mdp_step` and :func:`~components.functional.finite_mdp_start`, on the
env's :attr:`~components.envs.FiniteMDP.dynamics`), the ε-greedy probabilities
(:func:`~components.functional.epsilon_greedy_probabilities_unchecked`), the inverse-CDF draw
(:func:`~components.functional.sample_from_cdf`), the bootstrap rule
(:func:`~components.functional.bootstrap_values`) and the episode bookkeeping
(:func:`~components.functional.update_episode_statistics`). What is its own: the table is one flat
``[runs * S * A]`` tensor, read and written by index; the random numbers of ``steps_per_call`` steps are
drawn before the call; and ``torch.compile`` fuses those steps into one C++ loop nest.

What it does not do (use the composed loop): n-step targets, traces, ε schedules, function
approximation, stochastic rewards beyond ``R[s, a, s']``.

**Its uniforms.** One ``[steps_per_call, channels, runs]`` block per call, channel ``c`` of step ``k`` the
uniform of one random choice of each run (:attr:`FusedTabularControl.channels` names them, in order:
``behaviour`` -- the ε-greedy action at ``S``; ``next_action`` -- SARSA's ``A'`` at ``S'``; ``transition``
-- ``S'`` of a stochastic model; ``start`` -- the next episode's start of a random start distribution),
and, when the start distribution is random, one ``[runs]`` draw for the first start states. By default
they come from the engine's own ``torch.Generator``, so a run is reproducible and compiled and eager give
the same result. ``uniforms=`` replaces that source (any function of the shape), which is how
``tests/test_fused_control.py`` feeds the engine the random numbers the composed loop drew and checks
that both make the same episodes, returns and tables.
"""

from __future__ import annotations

import torch

from components.checks import check_count, check_unit_interval
from components.envs.finite_mdp import FiniteMDP
from components.functional.dynamics import finite_mdp_start, finite_mdp_step
from components.functional.episodes import update_episode_statistics
from components.functional.policies import epsilon_greedy_probabilities_unchecked
from components.functional.sampling import sample_from_cdf, spawn_seeds
from components.functional.td import bootstrap_values
from components.objectives.action_value import BOOTSTRAPS
from components.loops.episodes import EpisodeStats
from components.loops.online import EpisodeBar
from components.loops.threads import single_thread

__all__ = ["FusedTabularControl"]


class FusedTabularControl:
    """Batched one-step SARSA, Expected SARSA or Q-learning on a :class:`~components.envs.FiniteMDP`.

    Args:
        env: the task, a :class:`~components.envs.FiniteMDP` (its batch size is ignored: ``runs`` counts
            the copies); its ``P``, ``R``, terminal states, start distribution, ``gamma`` and ``max_steps``
            define the problem.
        runs: independent runs, stepped as one batch.
        bootstrap: the value of ``S'`` the target uses: ``"sarsa"``, ``"expected_sarsa"`` or ``"q_learning"``.
        alpha: step size α in (0, 1].
        epsilon: exploration rate ε in [0, 1] of the ε-greedy behaviour policy (constant).
        gamma: discount; default the env's.
        init: initial value of every ``Q(s, a)``.
        seed: seed of the engine's generator (through :func:`~components.functional.spawn_seeds`, so it
            never draws in step with an env or actor seeded with the same number).
        compile: fuse the step with ``torch.compile`` (compiled once per shape, which takes a while: :doc:`/benchmarks`); False
            runs the same code eagerly.
        steps_per_call: steps per (compiled) call; more unrolls a bigger kernel.
        uniforms: optional source of the random numbers, ``uniforms(shape)`` returning a float tensor of
            ``shape`` with values in [0, 1) (see the module docstring for the shapes and the channels);
            default: draws from the engine's generator.

    Attributes:
        q_values: the tables, ``[runs, S, A]`` (a view of the flat table the step updates).
        channels: the names of the uniform channels, in order.

    Example:
        >>> from components.envs import make_env
        >>> engine = FusedTabularControl(make_env("cliff-walking"), runs=100, bootstrap="q_learning",
        ...                              alpha=0.5, epsilon=0.1, compile=False)
        >>> stats = engine.run(episodes=20)
        >>> stats.returns.shape, engine.q_values.shape
        (torch.Size([100, 20]), torch.Size([100, 48, 4]))
    """

    def __init__(self, env: FiniteMDP, *, runs: int, bootstrap: str = "q_learning", alpha: float = 0.5,
                 epsilon: float = 0.1, gamma: float | None = None, init: float = 0.0, seed: int = 0,
                 compile: bool = True, steps_per_call: int = 16, uniforms=None):
        if not isinstance(env, FiniteMDP):
            raise TypeError(f"env must be a FiniteMDP (a tabular task), got {type(env).__name__}; "
                            "use run_online_control for other environments")
        if bootstrap not in BOOTSTRAPS:
            raise ValueError(f"bootstrap must be one of {', '.join(BOOTSTRAPS)}, got {bootstrap!r}")
        alpha = check_unit_interval(alpha, "alpha")
        if alpha == 0.0:
            raise ValueError("alpha must lie in (0, 1], got 0.0")
        if uniforms is not None and not callable(uniforms):
            raise TypeError(f"uniforms must be a function of the shape or None, got {type(uniforms).__name__}")
        self.bootstrap, self.alpha, self.epsilon = bootstrap, alpha, check_unit_interval(epsilon, "epsilon")
        self.gamma = env.gamma if gamma is None else check_unit_interval(gamma, "gamma")
        self.runs = check_count(runs, "runs")
        self.steps_per_call = check_count(steps_per_call, "steps_per_call")
        self.n_states, self.n_actions = env.n_states, env.n_actions
        self.dynamics = env.dynamics  # the env's own step: finite_mdp_step reads these tables

        # Uniform channels: one uniform per run, step and random choice the step makes.
        random_start = self.dynamics.fixed_start is None
        channels = ["behaviour"] + ["next_action"] * (bootstrap == "sarsa")
        channels += ["transition"] * (self.dynamics.next_states is None) + ["start"] * random_start
        self.channels = tuple(channels)
        self._channel = {name: i for i, name in enumerate(channels)}

        self._stream_seed, self._init = spawn_seeds(seed, 1)[0], float(init)
        self._generator = torch.Generator().manual_seed(self._stream_seed)
        self._uniforms = uniforms if uniforms is not None else self._draw_uniforms
        self._table = torch.full((self.runs * self.n_states * self.n_actions,), self._init)
        self.q_values = self._table.view(self.runs, self.n_states, self.n_actions)
        self._row_start = torch.arange(self.runs) * self.n_states
        self._compile = bool(compile)
        if self._compile:
            _require_cpp_compiler()
        self._step_fn = None

    def reset(self) -> None:
        """Back to the initial tables and the seed's first uniform, keeping the compiled step (a benchmark
        compiles with one run, then times the next from the same start). A ``uniforms`` source given to the
        constructor is the caller's to restart."""
        self._table.fill_(self._init)
        self._generator.manual_seed(self._stream_seed)

    def _draw_uniforms(self, shape) -> torch.Tensor:
        return torch.rand(shape, generator=self._generator)

    # -- the fused step -------------------------------------------------------------------------------

    def _rows(self, table, states):
        """``Q(s, ·)`` of each run's state: ``[runs, A]`` read from the flat table."""
        first = (self._row_start + states) * self.n_actions
        return table[first.unsqueeze(-1) + torch.arange(self.n_actions)], first

    def _draw_action(self, values, uniform):
        probabilities = epsilon_greedy_probabilities_unchecked(values, self.epsilon)
        return sample_from_cdf(_running_sum(probabilities), uniform=uniform)

    def _steps(self, table, uniforms, state, action, fresh, clock, episode_return, finished, returns, lengths):
        """``steps_per_call`` steps of every run; ``uniforms`` ``[steps_per_call, channels, runs]``.

        ``table``, ``returns`` and ``lengths`` are updated in place; the per-run state is returned.
        ``fresh`` marks runs whose action must be drawn at ``state`` (always, except for SARSA, whose
        ``A'`` was drawn at the previous step); ``clock`` counts the steps of the current episode.
        """
        episodes = returns.shape[-1] - 1  # the tables' last column is the kernel's scratch
        active_steps = torch.zeros((), dtype=torch.long)
        for k in range(self.steps_per_call):
            u = uniforms[k]
            learning = finished < episodes
            values, first = self._rows(table, state)
            behaviour = self._draw_action(values, u[self._channel["behaviour"]])
            action = behaviour if self.bootstrap != "sarsa" else torch.where(fresh, behaviour, action)

            transition = u[self._channel["transition"]] if "transition" in self._channel else None
            next_state, reward, terminated, truncated, _ = finite_mdp_step(self.dynamics, state, action, clock,
                                                                           uniform=transition)
            done = terminated | truncated

            next_values, _ = self._rows(table, next_state)
            if self.bootstrap == "sarsa":  # A' from S' before the update, as the book's box
                next_action = self._draw_action(next_values, u[self._channel["next_action"]])
                bootstrap = next_values.gather(-1, next_action.unsqueeze(-1)).squeeze(-1)
            elif self.bootstrap == "expected_sarsa":
                bootstrap = (epsilon_greedy_probabilities_unchecked(next_values, self.epsilon) * next_values).sum(-1)
            else:
                bootstrap = next_values.amax(-1)
            target = reward + self.gamma * bootstrap_values(bootstrap, terminated)

            entry = first + action
            old = table[entry]
            table[entry] = torch.where(learning, old + self.alpha * (target - old), old)

            # The episode bookkeeping of EpisodeStats.update (the episodes within the budget are recorded).
            episode_return, clock, finished_after = update_episode_statistics(
                returns, lengths, finished, episode_return, clock, reward, done)
            active_steps = active_steps + learning.any().long()
            finished = finished_after

            start = finite_mdp_start(self.dynamics, (self.runs,),
                                     uniform=u[self._channel["start"]] if "start" in self._channel else None)
            state = torch.where(done, start, next_state)
            if self.bootstrap == "sarsa":
                action = next_action
            fresh = done
        return state, action, fresh, clock, episode_return, finished, active_steps

    # -- the loop -------------------------------------------------------------------------------------

    def run(self, episodes: int, *, progress=None, max_steps: int | None = None) -> EpisodeStats:
        """Learn until every run has finished ``episodes`` episodes (or about ``max_steps`` batched steps:
        the cap is checked every ``steps_per_call`` steps).

        Returns the :class:`~components.loops.episodes.EpisodeStats` of the runs (returns, lengths,
        finished, steps), as :func:`~components.loops.online.run_online_control` does. ``progress``: an
        optional tqdm-like bar, advanced by the episodes of the slowest run
        (:class:`~components.loops.online.EpisodeBar`). Each call of ``run`` starts fresh episodes from
        the current tables.
        """
        episodes = check_count(episodes, "episodes")
        if max_steps is not None:
            max_steps = check_count(max_steps, "max_steps")
        stats = EpisodeStats(self.runs, episodes)
        returns = torch.full((self.runs, episodes + 1), float("nan"))  # the last column: scratch of the kernel
        lengths = torch.zeros(self.runs, episodes + 1, dtype=torch.long)
        first = self._uniforms((self.runs,)) if "start" in self._channel else None
        state = finite_mdp_start(self.dynamics, (self.runs,), uniform=first)
        action = torch.zeros(self.runs, dtype=torch.long)
        fresh = torch.ones(self.runs, dtype=torch.bool)
        clock = torch.zeros(self.runs, dtype=torch.long)
        episode_return = torch.zeros(self.runs)
        finished = torch.zeros(self.runs, dtype=torch.long)
        steps = 0
        bar = EpisodeBar(progress, episodes)
        step = self._compiled_step()
        with single_thread():
            while bool((finished < episodes).any()) and (max_steps is None or steps < max_steps):
                uniforms = self._uniforms((self.steps_per_call, len(self.channels), self.runs))
                state, action, fresh, clock, episode_return, finished, active_steps = step(
                    self._table, uniforms, state, action, fresh, clock, episode_return, finished, returns, lengths)
                steps += int(active_steps)
                bar.update(finished)
        stats.returns = returns[:, :episodes].double()
        stats.lengths = lengths[:, :episodes]
        stats.finished = finished
        stats.steps = steps
        return stats

    def _compiled_step(self):
        if self._step_fn is None:
            # Scalar C++ loops: inductor's SIMD versions of the table's gathers and scatters ran slower
            # here, the step being all indexed loads (docs/benchmarks.rst).
            self._step_fn = (torch.compile(self._steps, dynamic=False, fullgraph=True, options={"cpp.simdlen": 1})
                             if self._compile else self._steps)
        return self._step_fn


def _require_cpp_compiler() -> None:
    """Fail at construction, with what to do, when inductor's CPU backend has no C++ compiler to call
    (otherwise the first ``run`` fails deep inside ``torch.compile`` with a long traceback)."""
    try:  # inductor's own search (config.cpp.cxx), so the check agrees with what compiling will use
        from torch._inductor import cpp_builder, exc
    except ImportError:  # a torch without inductor's internals where we expect them: let compile decide
        return
    try:
        cpp_builder.get_cpp_compiler()
    except exc.InvalidCxxCompiler as error:
        raise RuntimeError(
            "compile=True needs a C++ compiler for torch.compile's CPU backend (g++, or the compiler named "
            "in torch._inductor.config.cpp.cxx) and none was found; install one (e.g. `apt install g++`) "
            "or pass compile=False (the same results, eager, slower)") from error


def _running_sum(probabilities: torch.Tensor) -> torch.Tensor:
    """``probabilities.cumsum(-1)`` as one addition per action: inductor fuses additions into the step's
    loop, while ``cumsum`` is an ATen call that splits the kernel once per step. The sums are added in the
    same order, so they are equal."""
    total = probabilities[..., 0]
    columns = [total]
    for action in range(1, probabilities.shape[-1]):
        total = total + probabilities[..., action]
        columns.append(total)
    return torch.stack(columns, -1)
