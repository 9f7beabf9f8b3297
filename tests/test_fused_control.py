"""The fused tabular TD-control engine: the lecture's boxes exactly, compiled = eager, the book's results."""

import numpy as np
import pytest
import torch

from components.envs import FiniteMDP, make_env
from components.functional import spawn_seeds
from components.modules import EpsilonGreedyActor, QTable, TargetPolicy
from components.objectives import ActionValueLoss
from components.loops.fused_control import FusedTabularControl
from components.loops.online import run_online_control

TARGETS = ("sarsa", "expected_sarsa", "q_learning")


def stochastic_mdp(max_steps=6):
    """5 states (state 4 terminal), 3 actions, random P, R[s, a, s'] and start distribution; a time limit."""
    g = torch.Generator().manual_seed(0)
    P = torch.rand(5, 3, 5, generator=g) ** 3
    P = P / P.sum(-1, keepdim=True)
    R = torch.randn(5, 3, 5, generator=g)
    terminal = torch.tensor([False, False, False, False, True])
    initial = torch.tensor([0.5, 0.3, 0.2, 0.0, 0.0])
    return FiniteMDP.from_tensors(P, R, terminal, initial, gamma=0.9, max_steps=max_steps)


class EngineUniforms:
    """The engine's stream of uniforms, replayed: one ``[runs]`` draw for the first start states (only when
    the start distribution is random), then ``[steps_per_call, channels, runs]`` per call."""

    def __init__(self, seed, channels, runs, steps_per_call, random_start):
        self.generator = torch.Generator().manual_seed(spawn_seeds(seed, 1)[0])
        self.shape, self.steps_per_call = (channels, runs), steps_per_call
        self.first = torch.rand(runs, generator=self.generator).numpy() if random_start else None
        self.block, self.k = None, steps_per_call

    def next_step(self):
        if self.k == self.steps_per_call:
            self.block = torch.rand(self.steps_per_call, *self.shape, generator=self.generator).numpy()
            self.k = 0
        self.k += 1
        return self.block[self.k - 1]


def draw(cdf, u):
    """Inverse CDF: the number of cumulative probabilities at or below u (scaled by the total), capped."""
    return min(int((cdf <= np.float32(u) * cdf[-1]).sum()), len(cdf) - 1)


def model_cdf(probabilities):
    """The cumulative distribution of a model's row, its last entry set to 1 against round-off (as the env's)."""
    cdf = np.cumsum(probabilities)
    cdf[-1] = 1
    return cdf


def plain_td_control(env, runs, target, alpha, epsilon, episodes, seed, steps_per_call):
    """The lecture's SARSA / Expected SARSA / Q-learning boxes in plain Python and float32, one run at a time
    within each step, drawing every random choice from the engine's uniforms by inverse CDF."""
    f32 = np.float32
    S, A = env.n_states, env.n_actions
    P, R = env.P.numpy().astype(f32), env.R.numpy().astype(f32)
    terminal, start_cdf = env.terminal.numpy(), model_cdf(env.initial.numpy().astype(f32))
    fixed_start = int(env.initial.argmax()) if bool((env.initial == 1).any()) else None
    deterministic = env.deterministic_outcomes is not None
    names = ["behaviour"] + ["next_action"] * (target == "sarsa") + ["transition"] * (not deterministic)
    names += ["start"] * (fixed_start is None)
    channel = {name: i for i, name in enumerate(names)}
    uniforms = EngineUniforms(seed, len(names), runs, steps_per_call, random_start=fixed_start is None)

    def start(u):
        return fixed_start if fixed_start is not None else draw(start_cdf, u)

    def policy(row):
        greedy = row == row.max()
        return f32(epsilon / A) + f32(1 - epsilon) * greedy.astype(f32) / f32(greedy.sum())

    def choose(row, u):
        return draw(np.cumsum(policy(row)), u)

    q = np.zeros((runs, S, A), dtype=f32)
    state = [start(None if uniforms.first is None else uniforms.first[i]) for i in range(runs)]
    action, fresh, clock = [0] * runs, [True] * runs, [0] * runs
    episode_return, finished = [f32(0)] * runs, [0] * runs
    returns, lengths = np.full((runs, episodes), np.nan), np.zeros((runs, episodes), dtype=int)
    steps = 0
    while any(f < episodes for f in finished):
        u_all = uniforms.next_step()
        steps += 1
        for i in range(runs):
            u, s = u_all[:, i], state[i]
            learning = finished[i] < episodes
            behaviour = choose(q[i, s], u[channel["behaviour"]])
            a = behaviour if target != "sarsa" or fresh[i] else action[i]
            if deterministic:
                s2 = int(np.argmax(P[s, a]))
            else:
                s2 = draw(model_cdf(P[s, a]), u[channel["transition"]])
            r = R[s, a, s2]
            clock[i] += 1
            done = bool(terminal[s2]) or (env.max_steps is not None and clock[i] >= env.max_steps)
            if target == "sarsa":  # A' from S' before the update
                a2 = choose(q[i, s2], u[channel["next_action"]])
                bootstrap = q[i, s2, a2]
            elif target == "expected_sarsa":
                bootstrap = (policy(q[i, s2]) * q[i, s2]).sum(dtype=f32)
            else:
                bootstrap = q[i, s2].max()
            td_target = r + f32(env.gamma) * (f32(0) if terminal[s2] else bootstrap)
            if learning:
                q[i, s, a] = q[i, s, a] + f32(alpha) * (td_target - q[i, s, a])
            episode_return[i] = episode_return[i] + r
            if done and learning:
                returns[i, finished[i]], lengths[i, finished[i]] = episode_return[i], clock[i]
            finished[i] += done
            state[i] = (start(u[channel["start"]] if fixed_start is None else None)) if done else s2
            if target == "sarsa":
                action[i] = a2
            fresh[i], clock[i] = done, 0 if done else clock[i]
            episode_return[i] = f32(0) if done else episode_return[i]
    return q, returns, lengths, steps


@pytest.mark.parametrize("target", TARGETS)
@pytest.mark.parametrize("task", ["cliff-walking", "stochastic"])
def test_the_engine_makes_exactly_the_lectures_updates(target, task):
    """Every action, transition, start, update and recorded episode of the eager engine equals the
    plain-Python boxes fed with the same uniforms (cliff walking: deterministic; the other: random
    transitions, rewards and starts, and a time limit that truncates without cutting the bootstrap)."""
    env = make_env("cliff-walking") if task == "cliff-walking" else stochastic_mdp()
    runs, episodes, alpha, epsilon, seed, steps_per_call = 5, 12 if task == "cliff-walking" else 40, 0.5, 0.2, 7, 3
    engine = FusedTabularControl(env, runs=runs, bootstrap=target, alpha=alpha, epsilon=epsilon, seed=seed,
                                 compile=False, steps_per_call=steps_per_call)
    stats = engine.run(episodes)
    q, returns, lengths, steps = plain_td_control(env, runs, target, alpha, epsilon, episodes, seed, steps_per_call)
    assert (q != 0).any()
    np.testing.assert_array_equal(stats.lengths.numpy(), lengths)
    np.testing.assert_allclose(stats.returns.numpy(), returns, rtol=1e-6)
    np.testing.assert_allclose(engine.q_values.numpy(), q, rtol=1e-5, atol=1e-6)
    assert stats.finished.min().item() == episodes and stats.steps == steps
    if task == "stochastic":  # the time limit cut some episodes: their length is the limit
        assert (stats.lengths == 6).any() and (stats.lengths < 6).any()


@pytest.mark.parametrize("target", TARGETS)
def test_compiled_and_eager_engines_agree_exactly(target):
    """The compiled step (one C++ loop nest) makes the same choices and the same updates as the eager one."""
    results = []
    for compiled in (False, True):
        engine = FusedTabularControl(stochastic_mdp(), runs=16, bootstrap=target, alpha=0.3, epsilon=0.1, seed=2,
                                     compile=compiled, steps_per_call=2)
        stats = engine.run(25)
        results.append((engine.q_values.clone(), stats))
    (q_eager, eager), (q_compiled, compiled) = results
    assert torch.equal(eager.lengths, compiled.lengths) and eager.steps == compiled.steps
    torch.testing.assert_close(q_compiled, q_eager, rtol=1e-6, atol=1e-6)
    torch.testing.assert_close(compiled.returns, eager.returns, equal_nan=True)


class RecordingActor(EpsilonGreedyActor):
    """The kit's ε-greedy actor that also keeps every uniform it draws, with its role in the composed loop:
    ``"next"`` for SARSA's ``A'`` at ``S'`` (the actor reads the step's ``("next", ...)`` data, which has a
    reward), ``"start"`` for an action at the state the next step starts from (after a reset, or after the
    update for Q-learning and Expected SARSA). The uniforms are replayed from a copy of the generator's state,
    so the actor itself draws exactly as it does in the recipes."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.draws = []

    def forward(self, tensordict):
        replay = torch.Generator().set_state(self.generator.get_state())
        out = super().forward(tensordict)
        role = "next" if "reward" in tensordict.keys() else "start"
        self.draws.append((role, torch.rand(self.batch_shape[0], 1, generator=replay).reshape(-1)))
        return out


def engine_uniform_source(draws, target, steps_per_call):
    """The composed loop's uniforms as the engine's ``uniforms`` source: per step, channel ``behaviour`` is
    the action drawn at the step's state (for SARSA the last ``"start"`` draw, used only by the runs that
    restarted) and channel ``next_action`` SARSA's ``A'``. Steps after the composed loop's last are 0.5."""
    steps, behaviour = [], None
    for role, u in draws:
        if role == "next":
            steps.append(torch.stack([behaviour, u]))
        elif target == "sarsa":
            behaviour = u
        else:
            steps.append(u.unsqueeze(0))
    steps = iter(steps)

    def uniforms(shape):
        assert shape[0] == steps_per_call  # a deterministic task with a fixed start: no first draw
        return torch.stack([next(steps, torch.full(shape[1:], 0.5)) for _ in range(steps_per_call)])
    return uniforms


@pytest.mark.parametrize("target", TARGETS)
def test_the_composed_loop_and_the_engine_fed_the_same_uniforms_make_the_same_episodes(target):
    """run_online_control (QTable, EpsilonGreedyActor, ActionValueLoss, SGD, the batched FiniteMDP) and the
    engine on cliff walking, the engine fed the uniforms the composed loop's actor drew: the same episodes
    (lengths), the same returns, the same step count and the same tables."""
    runs, episodes, alpha, epsilon, steps_per_call = 6, 15, 0.5, 0.1, 4
    env = make_env("cliff-walking", batch_size=[runs])
    q_table = QTable(env.n_states, env.n_actions, batch_shape=[runs], sparse_grad=True)
    actor = RecordingActor(env.n_actions, epsilon, batch_shape=[runs], generator=torch.Generator().manual_seed(3))
    target_policy = TargetPolicy("epsilon_greedy", epsilon=epsilon) if target == "expected_sarsa" else None
    loss = ActionValueLoss(q_table, bootstrap=target, gamma=env.gamma, target_policy=target_policy)
    optimizer = torch.optim.SGD(q_table.parameters(), lr=alpha)
    composed = run_online_control(env, q_table, actor, loss, optimizer, episodes=episodes)

    engine = FusedTabularControl(make_env("cliff-walking"), runs=runs, bootstrap=target, alpha=alpha, epsilon=epsilon,
                                 compile=False, steps_per_call=steps_per_call,
                                 uniforms=engine_uniform_source(actor.draws, target, steps_per_call))
    fused = engine.run(episodes)
    assert (composed.lengths > 13).any() and composed.finished.min() == episodes  # exploring, and done
    assert torch.equal(fused.lengths, composed.lengths)
    assert torch.equal(fused.returns, composed.returns)
    assert fused.steps == composed.steps and torch.equal(fused.finished, composed.finished)
    torch.testing.assert_close(engine.q_values, q_table.values, rtol=1e-6, atol=1e-6)


def test_runs_are_independent_and_the_seed_reproduces_them():
    env = make_env("cliff-walking")
    a = FusedTabularControl(env, runs=6, seed=4, compile=False)
    b = FusedTabularControl(env, runs=6, seed=4, compile=False)
    c = FusedTabularControl(env, runs=6, seed=5, compile=False)
    sa, sb, sc = a.run(10), b.run(10), c.run(10)
    assert torch.equal(a.q_values, b.q_values) and torch.equal(sa.lengths, sb.lengths)
    assert not torch.equal(sa.lengths, sc.lengths)
    assert not torch.equal(sa.lengths[0], sa.lengths[1])  # each run draws its own uniforms
    assert (sa.returns <= -13).all()  # no episode beats the shortest path


@pytest.mark.parametrize("kwargs, match", [
    (dict(bootstrap="watkins"), "bootstrap must be one of sarsa, expected_sarsa, q_learning"),
    (dict(alpha=0.0), r"alpha must lie in \(0, 1\]"),
    (dict(alpha="fast"), r"alpha must be a number in \[0, 1\]"),
    (dict(epsilon=1.5), r"epsilon must lie in \[0, 1\]"),
    (dict(gamma=2.0), r"gamma must lie in \[0, 1\]"),
    (dict(runs=0), "runs"),
    (dict(steps_per_call=0), "steps_per_call"),
])
def test_bad_settings_are_named(kwargs, match):
    settings = dict(runs=2, compile=False) | kwargs
    with pytest.raises(ValueError, match=match):
        FusedTabularControl(make_env("cliff-walking"), **settings)


def test_a_non_tabular_env_is_refused_with_a_pointer_to_the_composed_loop():
    with pytest.raises(TypeError, match="env must be a FiniteMDP.*run_online_control"):
        FusedTabularControl(object(), runs=2)
    with pytest.raises(ValueError, match="episodes"):
        FusedTabularControl(make_env("cliff-walking"), runs=2, compile=False).run(0)


def test_without_a_cpp_compiler_compile_true_says_what_to_do():
    import torch._inductor.config as inductor_config

    compilers = inductor_config.cpp.cxx
    # inductor's own patch(), not pytest's monkeypatch: undoing a monkeypatch deletes the config entry,
    # and every later torch.compile in the session then fails.
    with inductor_config.patch({"cpp.cxx": ("no-such-c++-compiler-here",)}):
        with pytest.raises(RuntimeError, match="needs a C\\+\\+ compiler.*compile=False"):
            FusedTabularControl(make_env("cliff-walking"), runs=2)
        FusedTabularControl(make_env("cliff-walking"), runs=2, compile=False)  # eager needs none
    assert inductor_config.cpp.cxx == compilers  # restored for the tests that compile after this one


@pytest.mark.slow
def test_cliff_walking_with_the_compiled_engine_reproduces_example_6_6():
    """Sutton & Barto Example 6.6 (ε = 0.1, α = 0.5), as tests/test_td_control.py checks the composed loop:
    over the last 100 of 300 episodes SARSA near -25 and Q-learning near -50, each within 2σ of the
    per-run spread (σ ≈ 3.5 and 7 measured there), Expected SARSA above both by more than 2 standard errors
    of the difference. 100 runs: the engine's point is many runs at once."""
    results = {}
    for target in TARGETS:
        engine = FusedTabularControl(make_env("cliff-walking"), runs=100, bootstrap=target, alpha=0.5, epsilon=0.1, seed=11)
        last = engine.run(300).returns[:, -100:].mean(1)
        results[target] = (last.mean().item(), last.std().item(), last.std().item() / len(last) ** 0.5)
    (sarsa, sarsa_sigma, sarsa_se), (expected, _, expected_se), (q, q_sigma, q_se) = (results[t] for t in TARGETS)
    assert abs(sarsa - (-25)) <= 2 * sarsa_sigma, results
    assert abs(q - (-50)) <= 2 * q_sigma, results
    assert expected - sarsa > 2 * (sarsa_se ** 2 + expected_se ** 2) ** 0.5, results
    assert expected - q > 2 * (q_se ** 2 + expected_se ** 2) ** 0.5, results
