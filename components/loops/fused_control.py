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
step, a few milliseconds however small the batch (``docs/benchmarks.rst``). Here the whole step works on
bare tensors: the table is one flat ``[runs * S * A]`` tensor, read and written by index, the model's
transitions are looked up (deterministic tasks) or drawn by inverse CDF from ``P``, and
``torch.compile`` fuses ``steps_per_call`` steps into one C++ loop nest. The pieces are the kit's own:
the ε-greedy distribution (``epsilon_greedy_probabilities``' formula), the inverse-CDF draw
(:func:`~components.functional.sample_from_cdf`) and the bootstrap rule of the TD targets (the one place
where termination zeroes the bootstrap, ``components.functional.td``).

What it does not do (use the composed loop): n-step targets, traces, ε schedules, function
approximation, stochastic rewards beyond ``R[s, a, s']``. Its random numbers come from its own
``torch.Generator`` (one draw of ``[steps_per_call, channels, runs]`` uniforms per call), so a run is
reproducible, and compiled and eager give the same result; the stream differs from the composed loop's,
so the two agree in distribution, not episode by episode.
"""

from __future__ import annotations

import torch

from components.checks import check_count, check_unit_interval
from components.envs.finite_mdp import FiniteMDP
from components.functional.sampling import sample_from_cdf, spawn_seeds
from components.functional.td import _bootstrap_values
from components.modules.epsilon_greedy import _epsilon_greedy_formula
from components.objectives.action_value import BOOTSTRAPS
from components.loops.episodes import EpisodeStats
from components.loops.threads import single_thread

__all__ = ["FusedTabularControl"]


class FusedTabularControl:
    """Batched one-step SARSA, Expected SARSA or Q-learning on a :class:`~components.envs.FiniteMDP`.

    Args:
        env: the task, a :class:`~components.envs.FiniteMDP` (its batch size is ignored: ``runs`` counts
            the copies); its ``P``, ``R``, terminal states, start distribution, ``gamma`` and ``max_steps``
            define the problem.
        runs: independent runs, stepped as one batch.
        target: ``"sarsa"``, ``"expected_sarsa"`` or ``"q_learning"``.
        alpha: step size α in (0, 1].
        epsilon: exploration rate ε in [0, 1] of the ε-greedy behaviour policy (constant).
        gamma: discount; default the env's.
        init: initial value of every ``Q(s, a)``.
        seed: seed of the engine's generator (through :func:`~components.functional.spawn_seeds`, so it
            never draws in step with an env or actor seeded with the same number).
        compile: fuse the step with ``torch.compile`` (about a minute to compile, once per shape); False
            runs the same code eagerly.
        steps_per_call: steps per (compiled) call; more unrolls a bigger kernel.

    Attributes:
        q_values: the tables, ``[runs, S, A]`` (a view of the flat table the step updates).

    Example:
        >>> from components.envs import make_env
        >>> engine = FusedTabularControl(make_env("cliff-walking"), runs=100, target="q_learning",
        ...                              alpha=0.5, epsilon=0.1, compile=False)
        >>> stats = engine.run(episodes=20)
        >>> stats.returns.shape, engine.q_values.shape
        (torch.Size([100, 20]), torch.Size([100, 48, 4]))
    """

    def __init__(self, env: FiniteMDP, *, runs: int, target: str = "q_learning", alpha: float = 0.5,
                 epsilon: float = 0.1, gamma: float | None = None, init: float = 0.0, seed: int = 0,
                 compile: bool = True, steps_per_call: int = 16):
        if not isinstance(env, FiniteMDP):
            raise TypeError(f"env must be a FiniteMDP (a tabular task), got {type(env).__name__}; "
                            "use run_online_control for other environments")
        if target not in BOOTSTRAPS:
            raise ValueError(f"target must be one of {', '.join(BOOTSTRAPS)}, got {target!r}")
        alpha = check_unit_interval(alpha, "alpha")
        if alpha == 0.0:
            raise ValueError("alpha must lie in (0, 1], got 0.0")
        self.target, self.alpha, self.epsilon = target, alpha, check_unit_interval(epsilon, "epsilon")
        self.gamma = env.gamma if gamma is None else check_unit_interval(gamma, "gamma")
        self.runs = check_count(runs, "runs")
        self.steps_per_call = check_count(steps_per_call, "steps_per_call")
        self.n_states, self.n_actions = env.n_states, env.n_actions
        self.max_steps = env.max_steps

        outcomes = env.deterministic_outcomes
        self._deterministic = outcomes is not None
        if self._deterministic:  # [S * A] next state and reward of each pair
            self._next_state_of, self._reward_of = (t.reshape(-1).contiguous() for t in outcomes)
        else:  # [S * A, S] cumulative transition rows; R[s, a, s'] flat
            self._transition_cdf = env.P.reshape(-1, env.n_states).cumsum(-1).contiguous()
            self._reward_of = env.R.reshape(-1).to(torch.get_default_dtype()).contiguous()
        self._terminal = env.terminal.contiguous()
        self._fixed_start = env.fixed_start
        self._start_cdf = env.initial.to(torch.get_default_dtype()).cumsum(-1).contiguous()
        # Uniform channels: one uniform per run, step and random choice the step makes.
        choices = ["behaviour"] + ["next_action"] * (target == "sarsa") + ["transition"] * (not self._deterministic)
        choices += ["start"] * (self._fixed_start is None)
        self._channel = {name: i for i, name in enumerate(choices)}

        self._stream_seed, self._init = spawn_seeds(seed, 1)[0], float(init)
        self._generator = torch.Generator().manual_seed(self._stream_seed)
        self._table = torch.full((self.runs * self.n_states * self.n_actions,), self._init)
        self.q_values = self._table.view(self.runs, self.n_states, self.n_actions)
        self._row_start = torch.arange(self.runs) * self.n_states
        self._compile = bool(compile)
        if self._compile:
            _require_cpp_compiler()
        self._step_fn = None

    def reset(self) -> None:
        """Back to the initial tables and the seed's first uniform, keeping the compiled step (a benchmark
        compiles with one run, then times the next from the same start)."""
        self._table.fill_(self._init)
        self._generator.manual_seed(self._stream_seed)

    # -- the fused step -------------------------------------------------------------------------------

    def _rows(self, table, states):
        """``Q(s, ·)`` of each run's state: ``[runs, A]`` read from the flat table."""
        first = (self._row_start + states) * self.n_actions
        return table[first.unsqueeze(-1) + torch.arange(self.n_actions)], first

    def _draw_action(self, values, uniform):
        probabilities = _epsilon_greedy_formula(values, self.epsilon)
        return sample_from_cdf(_running_sum(probabilities), uniform=uniform)

    def _draw_start(self, uniforms):
        if self._fixed_start is not None:
            return torch.full((self.runs,), self._fixed_start)
        return sample_from_cdf(self._start_cdf, (self.runs,), uniform=uniforms[self._channel["start"]])

    def _steps(self, table, uniforms, state, action, fresh, clock, episode_return, finished, returns, lengths,
               episodes: int):
        """``steps_per_call`` steps of every run; ``uniforms`` ``[steps_per_call, channels, runs]``.

        ``table``, ``returns`` and ``lengths`` are updated in place; the per-run state is returned.
        ``fresh`` marks runs whose action must be drawn at ``state`` (always, except for SARSA, whose
        ``A'`` was drawn at the previous step); ``clock`` counts the steps of the current episode.
        """
        run_index = torch.arange(self.runs)
        active_steps = torch.zeros((), dtype=torch.long)
        for k in range(self.steps_per_call):
            u = uniforms[k]
            learning = finished < episodes
            values, first = self._rows(table, state)
            behaviour = self._draw_action(values, u[self._channel["behaviour"]])
            action = behaviour if self.target != "sarsa" else torch.where(fresh, behaviour, action)

            pair = state * self.n_actions + action
            if self._deterministic:
                next_state, reward = self._next_state_of[pair], self._reward_of[pair]
            else:
                next_state = sample_from_cdf(self._transition_cdf[pair], uniform=u[self._channel["transition"]])
                reward = self._reward_of[pair * self.n_states + next_state]
            terminated = self._terminal[next_state]
            clock = clock + 1
            done = terminated if self.max_steps is None else terminated | (clock >= self.max_steps)  # or truncated

            next_values, _ = self._rows(table, next_state)
            if self.target == "sarsa":  # A' from S' before the update, as the book's box
                next_action = self._draw_action(next_values, u[self._channel["next_action"]])
                bootstrap = next_values.gather(-1, next_action.unsqueeze(-1)).squeeze(-1)
            elif self.target == "expected_sarsa":
                bootstrap = (_epsilon_greedy_formula(next_values, self.epsilon) * next_values).sum(-1)
            else:
                bootstrap = next_values.amax(-1)
            target = reward + self.gamma * _bootstrap_values(bootstrap, terminated)

            entry = first + action
            old = table[entry]
            table[entry] = torch.where(learning, old + self.alpha * (target - old), old)

            # Bookkeeping of EpisodeStats.update: record the episode if it is within the budget. Every run
            # writes, the others into the spare last column (no read, and that column stays in cache).
            episode_return = episode_return + reward
            column = torch.where(done & learning, finished, episodes)
            returns[run_index, column] = episode_return
            lengths[run_index, column] = clock
            active_steps = active_steps + learning.any().long()
            finished = finished + done.long()

            start = self._draw_start(u)
            state = torch.where(done, start, next_state)
            if self.target == "sarsa":
                action = next_action
            fresh = done
            clock = torch.where(done, 0, clock)
            episode_return = torch.where(done, 0.0, episode_return)
        return state, action, fresh, clock, episode_return, finished, active_steps

    # -- the loop -------------------------------------------------------------------------------------

    def run(self, episodes: int, *, progress=None, max_steps: int | None = None) -> EpisodeStats:
        """Learn until every run has finished ``episodes`` episodes (or about ``max_steps`` batched steps:
        the cap is checked every ``steps_per_call`` steps).

        Returns the :class:`~components.loops.episodes.EpisodeStats` of the runs (returns, lengths,
        finished, steps), as :func:`~components.loops.online.run_online_control` does. ``progress``: an
        optional tqdm-like bar, advanced by the episodes of the slowest run. Each call of ``run`` starts
        fresh episodes from the current tables.
        """
        episodes = check_count(episodes, "episodes")
        if max_steps is not None:
            max_steps = check_count(max_steps, "max_steps")
        stats = EpisodeStats(self.runs, episodes)
        returns = torch.full((self.runs, episodes + 1), float("nan"))  # the last column: scratch for _steps
        lengths = torch.zeros(self.runs, episodes + 1, dtype=torch.long)
        state = self._draw_start(torch.rand(len(self._channel), self.runs, generator=self._generator))
        action = torch.zeros(self.runs, dtype=torch.long)
        fresh = torch.ones(self.runs, dtype=torch.bool)
        clock = torch.zeros(self.runs, dtype=torch.long)
        episode_return = torch.zeros(self.runs)
        finished = torch.zeros(self.runs, dtype=torch.long)
        steps, shown = 0, 0
        step = self._compiled_step()
        with single_thread():
            while bool((finished < episodes).any()) and (max_steps is None or steps < max_steps):
                uniforms = torch.rand(self.steps_per_call, len(self._channel), self.runs, generator=self._generator)
                state, action, fresh, clock, episode_return, finished, active_steps = step(
                    self._table, uniforms, state, action, fresh, clock, episode_return, finished, returns, lengths,
                    episodes)
                steps += int(active_steps)
                if progress is not None:
                    slowest = int(finished.min().clamp_max(episodes))
                    if slowest > shown:
                        progress.update(slowest - shown)
                        shown = slowest
        stats.returns = returns[:, :episodes].double()
        stats.lengths = lengths[:, :episodes].contiguous()
        stats.finished = finished
        stats.steps = steps
        return stats

    def _compiled_step(self):
        if self._step_fn is None:
            # Scalar C++ loops: inductor's SIMD versions of the table's gathers and scatters ran 3.7x slower
            # here (1000 runs, cliff walking), the step being all indexed loads.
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
            "or pass compile=False (the same results, eager, about 5x slower)") from error


def _running_sum(probabilities: torch.Tensor) -> torch.Tensor:
    """``probabilities.cumsum(-1)`` as one addition per action: inductor fuses additions into the step's
    loop, while ``cumsum`` is an ATen call that splits the kernel (one split per step: 2.4 ms instead of
    about 1 ms for 8 steps of 1000 runs here). The sums are added in the same order, so they are equal."""
    total = probabilities[..., 0]
    columns = [total]
    for action in range(1, probabilities.shape[-1]):
        total = total + probabilities[..., action]
        columns.append(total)
    return torch.stack(columns, -1)
