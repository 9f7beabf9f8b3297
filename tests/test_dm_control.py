"""dm-control and gymnasium classic-control envs: specs, observation layout, seeding, batching, partial
resets, truncation, TorchRL compatibility (rollout, transforms, Collector), the fast paths against
TorchRL's own rollout, rendering, and make_env's routing and errors."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
import pytest  # noqa: E402
import torch  # noqa: E402
from dm_env import StepType, TimeStep  # noqa: E402
from tensordict import TensorDict  # noqa: E402
from tensordict.nn import TensorDictModule  # noqa: E402
from torchrl.collectors import Collector  # noqa: E402
from torchrl.envs import Compose, EnvBase, RewardScaling, StepCounter, TransformedEnv  # noqa: E402
from torchrl.envs.utils import check_env_specs  # noqa: E402

from components.envs import make_env  # noqa: E402
from components.envs.dm_control import DMControl, list_dm_control_tasks  # noqa: E402
from components.envs.gym_classic import GYM_CLASSIC_TASKS, GymClassic  # noqa: E402
from components.envs.tasks import list_gym_tasks, task_kind  # noqa: E402

DM_TASKS = ["cartpole-swingup", "walker-walk", "reacher-easy", "ball_in_cup-catch", "pendulum-swingup",
            "finger-spin"]
GYM_TASKS = sorted(GYM_CLASSIC_TASKS)


def reference(cls):
    """The same env with TorchRL's own step / step_and_maybe_reset / rollout / rand_action (no fast paths)."""

    class Reference(cls):
        step = EnvBase.step
        step_and_maybe_reset = EnvBase.step_and_maybe_reset
        rollout = EnvBase.rollout
        rand_action = EnvBase.rand_action

    return Reference


def assert_same(a, b):
    assert set(a.keys(True, True)) == set(b.keys(True, True))
    for key in a.keys(True, True):
        x, y = a.get(key), b.get(key)
        assert x.dtype == y.dtype and x.shape == y.shape, key
        assert torch.equal(x, y), key
    assert a.names == b.names


@pytest.fixture(scope="module")
def cartpole():
    return DMControl("cartpole-swingup", seed=0)


@pytest.fixture(scope="module")
def walker3():
    return DMControl("walker-walk", [3], seed=0)


# --------------------------------------------------------------------------- specs and layout
@pytest.mark.parametrize("task", DM_TASKS)
def test_check_env_specs_dm_control(task):
    env = make_env(task)
    check_env_specs(env)
    rollout = env.rollout(4)
    assert rollout["observation"].dtype == torch.float32
    assert rollout["observation"].shape == (4, sum(np.prod(s, dtype=int) for _, s in env.observation_layout.values()))
    assert rollout["next", "reward"].shape == (4, 1) and rollout["next", "reward"].dtype == torch.float32
    assert rollout["action"].shape == (4, *env.action_spec.shape)


@pytest.mark.parametrize("task", GYM_TASKS)
@pytest.mark.parametrize("batch_size", [(), (2,)])
def test_check_env_specs_gym(task, batch_size):
    env = make_env(task, batch_size)
    assert isinstance(env, GymClassic)
    check_env_specs(env)
    rollout = env.rollout(4, break_when_any_done=False)
    assert rollout["observation"].dtype == torch.float32
    assert rollout["action"].dtype == torch.long and rollout["action"].shape == (*batch_size, 4)
    assert rollout.shape == (*batch_size, 4)
    assert env.action_spec.space.n == env.gym_envs[0].action_space.n


def test_batched_specs_and_2d_batch(walker3):
    check_env_specs(walker3)
    env = DMControl("cartpole-balance", [2, 2])
    check_env_specs(env)
    assert env.rollout(3)["observation"].shape == (2, 2, 3, 5)


def test_observation_is_the_dm_control_dict_concatenated_in_order():
    from dm_control import suite

    env = DMControl("walker-walk", seed=5)
    assert list(env.observation_layout) == ["orientations", "height", "velocity"]
    assert env.observation_layout["height"] == (slice(14, 15), ())
    raw = suite.load("walker", "walk", task_kwargs={"random": 0})
    raw.task._random = np.random.RandomState(int(np.random.SeedSequence(5).generate_state(1)[0]))
    first = raw.reset().observation
    td = env.reset()
    expected = np.concatenate([np.asarray(v, np.float64).ravel() for v in first.values()]).astype(np.float32)
    assert np.array_equal(td["observation"].numpy(), expected)
    action = np.linspace(-1, 1, 6)
    timestep = raw.step(action)
    out = env.step(td.set("action", torch.as_tensor(action, dtype=torch.float32)))["next"]
    expected = np.concatenate([np.asarray(v).ravel() for v in timestep.observation.values()]).astype(np.float32)
    assert np.allclose(out["observation"].numpy(), expected, atol=1e-6)
    assert out["reward"].item() == pytest.approx(timestep.reward, abs=1e-6)


def test_action_spec_comes_from_dm_env(cartpole):
    spec = cartpole.dm_envs[0].action_spec()
    assert cartpole.action_spec.shape == spec.shape
    assert np.array_equal(cartpole.action_spec.space.low.numpy(), np.broadcast_to(spec.minimum, spec.shape))
    assert np.array_equal(cartpole.action_spec.space.high.numpy(), np.broadcast_to(spec.maximum, spec.shape))


# --------------------------------------------------------------------------- seeding and batching
def test_same_seed_same_trajectory_and_copies_differ():
    def run(seed, batch=()):
        env = DMControl("cartpole-swingup", batch, seed=seed)
        torch.manual_seed(0)
        return env.rollout(20)

    a, b, c = run(3), run(3), run(4)
    assert_same(a, b)
    assert not torch.equal(a["observation"], c["observation"])
    batch = run(3, [3])
    assert torch.equal(batch["observation"][0, 0], a["observation"][0])  # copy 0 starts like the unbatched env
    assert not torch.equal(batch["observation"][0, 0], batch["observation"][1, 0])  # copies draw their own starts


def test_gym_seeding():
    def run(seed):
        torch.manual_seed(0)
        return make_env("Acrobot-v1", 2, seed=seed).rollout(30, break_when_any_done=False)

    a, b, c = run(5), run(5), run(6)
    assert_same(a, b)
    assert not torch.equal(a["observation"][:, 0], c["observation"][:, 0])
    assert not torch.equal(a["observation"][0, 0], a["observation"][1, 0])


def test_set_seed_takes_effect_at_next_reset(cartpole):
    cartpole.set_seed(11)
    first = cartpole.reset()["observation"]
    cartpole.reset()
    cartpole.set_seed(11)
    assert torch.equal(cartpole.reset()["observation"], first)


def test_partial_reset_only_touches_masked_copies(walker3):
    td = walker3.reset()
    for _ in range(4):
        walker3.fast_rand_action(td)
        td = walker3.step_mdp(walker3.step(td))
    before = td["observation"].clone()
    assert (td["step_count"] == 4).all()
    td["_reset"] = torch.tensor([[False], [True], [False]])
    out = walker3.reset(td)
    assert torch.equal(out["observation"][[0, 2]], before[[0, 2]])
    assert not torch.equal(out["observation"][1], before[1])
    assert out["step_count"].squeeze(-1).tolist() == [4, 0, 4]
    assert out["episode_reward"][1].item() == 0.0
    walker3.fast_rand_action(out)
    nxt = walker3.step(out)["next"]
    assert nxt["step_count"].squeeze(-1).tolist() == [5, 1, 5]


def test_partial_steps_keep_unstepped_copies():
    env = GymClassic("CartPole-v1", [3], seed=0)
    td = env.reset()
    env.fast_rand_action(td)
    td["_step"] = torch.tensor([True, False, True])
    before = td["observation"].clone()
    nxt = env.step(td)["next"]
    assert torch.equal(nxt["observation"][1], before[1]) and nxt["reward"][1].item() == 0.0
    assert nxt["step_count"].squeeze(-1).tolist() == [1, 0, 1]
    rollout = env.rollout(600, break_when_all_done=True)  # uses "_step" for copies already done
    assert rollout["next", "done"][:, -1].all()


# --------------------------------------------------------------------------- done flags
def test_truncation_at_max_steps_and_bookkeeping():
    env = DMControl("cartpole-balance", [2], max_steps=5)
    rollout = env.rollout(12, break_when_any_done=False)
    truncated = rollout["next", "truncated"].squeeze(-1)
    assert truncated[:, [4, 9]].all() and truncated.sum() == 4
    assert not rollout["next", "terminated"].any()
    assert torch.equal(rollout["next", "done"], rollout["next", "truncated"])
    assert rollout["next", "step_count"][0, :, 0].tolist() == [1, 2, 3, 4, 5, 1, 2, 3, 4, 5, 1, 2]
    assert rollout["step_count"][0, :, 0].tolist() == [0, 1, 2, 3, 4, 0, 1, 2, 3, 4, 0, 1]
    returns = rollout["next", "reward"][0, :5].sum()
    assert rollout["next", "episode_reward"][0, 4].item() == pytest.approx(returns.item(), rel=1e-5)
    assert rollout["episode_reward"][0, 5].item() == 0.0
    first = env.rollout(20)  # break_when_any_done (the default) stops at the first truncation
    assert first.shape == (2, 5) and first["next", "truncated"][:, -1].all()


def test_suite_time_limit_truncates_after_1000_steps(cartpole):
    assert cartpole.episode_steps == 1000
    rollout = cartpole.rollout(1001)
    assert rollout.shape == (1000,)
    assert rollout["next", "truncated"][-1].item() and not rollout["next", "truncated"][:-1].any()
    assert not rollout["next", "terminated"].any()
    assert rollout["next", "step_count"][-1].item() == 1000


def test_discount_zero_is_termination():
    env = DMControl("lqr-lqr_2_1")
    assert env.episode_steps is None
    td = env.reset()
    inner = env.dm_envs[0]
    observation = inner.task.get_observation(inner.physics)
    inner.step = lambda action: TimeStep(StepType.LAST, 0.5, 0.0, observation)
    nxt = env.step(env.fast_rand_action(td))["next"]
    assert nxt["terminated"].item() and nxt["done"].item() and not nxt["truncated"].item()
    inner.step = lambda action: TimeStep(StepType.LAST, 0.5, 1.0, observation)
    nxt = env.step(env.reset().update(env.fast_rand_action()))["next"]
    assert nxt["truncated"].item() and not nxt["terminated"].item()


def test_stepping_before_reset_is_an_error():
    env = DMControl("pendulum-swingup")
    with pytest.raises(RuntimeError, match="reset it first"):
        env.step(env.fast_rand_action())


def test_gym_termination_and_max_steps():
    env = make_env("CartPole-v1", [4], seed=1)
    rollout = env.rollout(200, break_when_any_done=False)
    terminated = rollout["next", "terminated"]
    assert terminated.any() and not rollout["next", "truncated"].any()  # random play drops the pole
    assert (rollout["next", "episode_reward"][terminated] == rollout["next", "step_count"][terminated]).all()
    env = make_env("MountainCar-v0", max_steps=7)
    rollout = env.rollout(20)
    assert rollout.shape == (7,) and rollout["next", "truncated"][-1].item()
    assert rollout["next", "reward"].eq(-1).all()


# --------------------------------------------------------------------------- fast paths = TorchRL's paths
@pytest.mark.parametrize("cls,task,kwargs", [(DMControl, "cartpole-swingup", {"max_steps": 7}),
                                             (GymClassic, "CartPole-v1", {})])
@pytest.mark.parametrize("batch_size", [(), (3,)])
@pytest.mark.parametrize("break_when_any_done", [True, False])
def test_fast_rollout_equals_torchrl_rollout(cls, task, kwargs, batch_size, break_when_any_done):
    fast, slow = cls(task, batch_size, seed=3, **kwargs), reference(cls)(task, batch_size, seed=3, **kwargs)
    for seed, steps in ((1, 40), (2, 12)):  # twice: the env's state after a rollout agrees as well
        torch.manual_seed(seed)
        a = fast.rollout(steps, break_when_any_done=break_when_any_done)
        torch.manual_seed(seed)
        b = slow.rollout(steps, break_when_any_done=break_when_any_done)
        assert_same(a, b)
    actions = a["action"].movedim(-1 - (cls is DMControl), 0)  # given actions take the fast path too
    assert_same(fast.rollout(100, actions=actions, break_when_any_done=False),
                slow.rollout(100, actions=list(actions), break_when_any_done=False))


@pytest.mark.parametrize("cls,task", [(DMControl, "walker-walk"), (GymClassic, "Acrobot-v1")])
def test_step_and_maybe_reset_equals_torchrl(cls, task):
    fast, slow = cls(task, [2], seed=1, max_steps=6), reference(cls)(task, [2], seed=1, max_steps=6)
    td_a, td_b = fast.reset(), slow.reset()
    outs_a, outs_b = [], []
    for t in range(15):
        for env, td in ((fast, td_a), (slow, td_b)):
            torch.manual_seed(t)
            env.fast_rand_action(td)
            td.set("extra", torch.full((2,), float(t)))
            td.set(("collector", "traj_ids"), torch.arange(2))
        out_a, td_a = fast.step_and_maybe_reset(td_a)
        out_b, td_b = slow.step_and_maybe_reset(td_b)
        outs_a.append(out_a.clone())
        outs_b.append(out_b.clone())
        assert_same(td_a, td_b)
    assert_same(torch.stack(outs_a, -1), torch.stack(outs_b, -1))


# --------------------------------------------------------------------------- TorchRL compatibility
def test_transforms_and_policy_rollout(walker3):
    env = TransformedEnv(walker3, Compose(StepCounter(max_steps=4, step_count_key="transform_steps"),
                                          RewardScaling(loc=0.0, scale=2.0)))
    check_env_specs(env)
    policy = TensorDictModule(torch.nn.Sequential(torch.nn.Linear(24, 6), torch.nn.Tanh()),
                              in_keys=["observation"], out_keys=["action"])
    with torch.no_grad():
        rollout = env.rollout(10, policy, break_when_any_done=False)
    assert rollout.shape == (3, 10)
    assert rollout["next", "truncated"][:, 3].all()  # the transform's limit
    assert torch.allclose(rollout["next", "reward"], 2 * (rollout["next", "episode_reward"]
                                                           - rollout["episode_reward"]), atol=1e-5)


def test_works_with_collector():
    env = make_env("cartpole-swingup", [2], max_steps=30, seed=2)
    collector = Collector(env, None, frames_per_batch=100, total_frames=200)
    batches = list(collector)
    collector.shutdown()
    assert len(batches) == 2 and batches[0].shape == (2, 50)
    data = torch.cat(batches, -1)
    assert data["next", "truncated"].sum() == 2 * (100 // 30)
    assert data["next", "step_count"].max() == 30
    ends = data["next", "truncated"].squeeze(-1)
    assert (data["next", "step_count"][ends] == 30).all()
    gym_collector = Collector(make_env("CartPole-v1", [2]), None, frames_per_batch=40, total_frames=40)
    assert next(iter(gym_collector))["action"].dtype == torch.long
    gym_collector.shutdown()


def test_render_returns_an_rgb_frame(cartpole):
    cartpole.reset()
    frame = cartpole.render(height=48, width=64, camera_id=0)
    assert frame.shape == (48, 64, 3) and frame.dtype == np.uint8
    assert frame.std() > 0  # something was drawn


# --------------------------------------------------------------------------- make_env
def test_make_env_routes_by_name():
    assert isinstance(make_env("reacher-easy", 2, seed=3), DMControl)
    assert make_env("reacher-easy", 2).batch_size == (2,)
    assert isinstance(make_env("Acrobot-v1"), GymClassic)
    assert task_kind("cliff-walking") == "finite" and task_kind("CartPole-v1") == "gym"
    assert task_kind("ball_in_cup-catch") == "dm_control"
    from dm_control import suite

    names = list_dm_control_tasks()
    assert len(names) == len(suite.ALL_TASKS) and "humanoid_CMU-run" in names and "cheetah-run" in names
    assert set(list_gym_tasks()) == {"CartPole-v1", "MountainCar-v0", "Acrobot-v1"}
    env = make_env("cartpole-swingup", environment_kwargs={"n_sub_steps": 2})
    assert env.control_timestep == pytest.approx(0.02)


def test_make_env_errors_name_the_problem():
    with pytest.raises(ValueError, match="unknown task 'cheetah-runn'. Did you mean 'cheetah-run'"):
        make_env("cheetah-runn")
    with pytest.raises(ValueError, match="unknown task 'CartPole-v2'. Did you mean 'CartPole-v1'"):
        make_env("CartPole-v2")
    with pytest.raises(ValueError, match="unknown task 'gridworld-4x4'.*gridworld-4x3.*walker-walk"):
        make_env("gridworld-4x4")
    with pytest.raises(TypeError, match="finite-MDP tasks take no extra arguments"):
        make_env("cliff-walking", task_kwargs={})
    with pytest.raises(ValueError, match="max_steps"):
        make_env("cheetah-run", max_steps=0)
    with pytest.raises(ValueError, match="unknown dm-control task"):
        DMControl("cheetah-walk")


def test_every_suite_task_builds_and_passes_check_env_specs():  # ~5 s for the 51 tasks
    for name in list_dm_control_tasks():
        env = make_env(name, max_steps=3)
        check_env_specs(env)
        assert env.rollout(3).shape == (3,)


# --------------------------------------------------------------------------- action repeat
def test_action_repeat_sums_the_rewards_of_repeated_control_steps():
    from dm_control import suite

    env = DMControl("cartpole-swingup", seed=3, action_repeat=3)
    raw = suite.load("cartpole", "swingup", task_kwargs={"random": 0})
    raw.task._random = np.random.RandomState(int(np.random.SeedSequence(3).generate_state(1)[0]))
    raw.reset()
    td = env.reset()
    for action in (0.7, -0.2):
        rewards = [raw.step([action]).reward for _ in range(3)]
        timestep_obs = raw.physics  # after three control steps
        td = env.step(td.set("action", torch.tensor([action])))
        out = td["next"]
        assert out["reward"].item() == pytest.approx(sum(rewards), abs=1e-5)
        expected = np.concatenate([np.asarray(v).ravel() for v in raw.task.get_observation(timestep_obs).values()])
        assert np.allclose(out["observation"].numpy(), expected, atol=1e-6)
        td = td["next"].clone().set("action", td["action"])
    assert out["step_count"].item() == 2  # agent steps


@pytest.mark.parametrize("repeat, agent_steps", [(4, 250), (3, 334)])
def test_action_repeat_episode_length_and_truncation(repeat, agent_steps):
    env = DMControl("cartpole-balance", [2], action_repeat=repeat)
    assert env.episode_steps == agent_steps
    rollout = env.rollout(2000)  # stops at the first done
    assert rollout.shape == (2, agent_steps)
    assert rollout["next", "truncated"][:, -1].all() and not rollout["next", "truncated"][:, :-1].any()
    # The last agent step of 3-repeats holds the one control step left (1000 = 333·3 + 1).
    check_env_specs(env)


def test_action_repeat_errors_name_the_parameter():
    with pytest.raises(ValueError, match="action_repeat"):
        DMControl("cartpole-balance", action_repeat=0)
    with pytest.raises(ValueError, match="action_repeat"):
        DMControl("cartpole-balance", action_repeat=2.5)
