"""Discretizers, feature maps and Mountain Car: against plain-Python references, TorchRL contracts."""

import itertools
import math
import random

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictSequential
from torchrl.data import Bounded, Categorical, Composite, MultiCategorical, Unbounded
from torchrl.envs import ActionDiscretizer, EnvBase, TransformedEnv
from torchrl.envs.utils import check_env_specs
from torchrl.modules import QValueActor

from components.envs.discretize import (
    FactorizedActionDiscretizer,
    JointActionDiscretizer,
    StateDiscretizer,
    cell_centres,
    discretize_state,
    estimate_ranges,
    joint_action_table,
    nearest_bin_indices,
    observation_bounds,
    state_bin_indices,
    uniform_action_bins,
)
from components.modules.features import OneHotFeatures, RBFFeatures, TileCoder
from components.functional.features import (
    ravel_index,
    rbf_features,
    tile_features,
    tile_indices,
    tile_offsets,
    unravel_index,
)
from components.envs.mountain_car import MountainCar
from components.modules import QTable

BATCHES = [(), (3,), (2, 2)]


class PointMass(EnvBase):
    """A d-dimensional point mass with force actions in [-1, 1]^d (or a scalar action for ``scalar=True``).

    Records the continuous action it last received, so tests can see what the base env got.
    """

    def __init__(self, batch_size=(), d=2, scalar=False, low=-1.0, high=1.0):
        super().__init__(batch_size=torch.Size(batch_size))
        b = self.batch_size
        self.d, self.scalar = (1 if scalar else d), scalar
        self.observation_spec = Composite(observation=Unbounded((*b, 2 * self.d)), shape=b)
        self.action_spec = Bounded(low, high, shape=b if scalar else (*b, d))
        self.reward_spec = Unbounded((*b, 1))
        done = Categorical(2, shape=(*b, 1), dtype=torch.bool)
        self.done_spec = Composite(done=done, terminated=done.clone(), truncated=done.clone(), shape=b)
        self.last_action = None
        self._s = torch.zeros(*b, 2 * self.d)

    def _reset(self, td):
        self._s = torch.zeros(*self.batch_size, 2 * self.d)
        false = torch.zeros(*self.batch_size, 1, dtype=torch.bool)
        return TensorDict(observation=self._s.clone(), done=false, terminated=false.clone(), truncated=false.clone(),
                          batch_size=self.batch_size)

    def _step(self, td):
        a = td["action"]
        assert a.dtype == torch.float32 and not a.isnan().any()
        self.last_action = a.clone()
        a = a.unsqueeze(-1) if self.scalar else a
        p, v = self._s[..., : self.d], self._s[..., self.d:]
        v = (v + 0.1 * a).clamp(-2, 2)
        p = (p + 0.1 * v).clamp(-2, 2)
        self._s = torch.cat([p, v], -1)
        false = torch.zeros(*self.batch_size, 1, dtype=torch.bool)
        return TensorDict(observation=self._s.clone(), reward=-(p**2).sum(-1, keepdim=True), done=false,
                          terminated=false.clone(), truncated=false.clone(), batch_size=self.batch_size)

    def _set_seed(self, seed):
        pass


# =========================================================================== action discretization
def test_uniform_bins_include_both_bounds():
    bins = uniform_action_bins([-1.0, -2.0, 0.0, 3.0], [1.0, 3.0, 1.0, 5.0], [3, 5, 2, 1])
    assert bins[0].tolist() == [-1.0, 0.0, 1.0]  # bang-off-bang
    assert bins[1].tolist() == [-2.0, -0.75, 0.5, 1.75, 3.0]
    assert bins[2].tolist() == [0.0, 1.0]  # bang-bang
    assert bins[3].tolist() == [4.0]  # one bin: the midpoint
    with pytest.raises(ValueError, match="low must be < high"):
        uniform_action_bins([1.0], [1.0], 3)
    with pytest.raises(ValueError, match="num_bins"):
        uniform_action_bins([-1.0, -1.0], [1.0, 1.0], [3])


def test_joint_table_is_every_combination_in_row_major_order():
    bins = uniform_action_bins([-1.0, 0.0, -3.0], [1.0, 2.0, 3.0], [3, 2, 4])
    table = joint_action_table(bins)
    expected = list(itertools.product(*[b.tolist() for b in bins]))  # last dimension varies fastest
    assert table.shape == (3 * 2 * 4, 3)
    assert table.tolist() == [list(row) for row in expected]
    assert len({tuple(r) for r in table.tolist()}) == 24
    # The corners of the box are joint actions: the bounds are reachable.
    for corner in itertools.product([-1.0, 1.0], [0.0, 2.0], [-3.0, 3.0]):
        assert list(corner) in table.tolist()
    # ravel / unravel agree with the table.
    j = torch.arange(24)
    per_dim = unravel_index(j, [3, 2, 4])
    assert torch.equal(ravel_index(per_dim, [3, 2, 4]), j)
    assert torch.equal(torch.stack([bins[i][per_dim[:, i]] for i in range(3)], -1), table)


@pytest.mark.parametrize("batch_size", BATCHES)
def test_joint_discretizer_round_trips_and_sends_continuous_actions(batch_size):
    env = TransformedEnv(PointMass(batch_size, d=2), JointActionDiscretizer([3, 5]))
    check_env_specs(env)
    t = env.transform
    assert t.n_actions == 15 and t.num_bins == (3, 5) and t.action_dim == 2
    assert isinstance(env.action_spec, Categorical) and not isinstance(env.action_spec, MultiCategorical)
    assert env.action_spec.shape == torch.Size(batch_size) and env.action_spec.space.n == 15
    # index -> value -> index is the identity, on every index
    index = torch.arange(15)
    assert torch.equal(t.to_index(t.to_continuous(index)), index)
    assert t.table[0].tolist() == [-1.0, -1.0] and t.table[-1].tolist() == [1.0, 1.0]
    # the base env receives table[index], float32, in the base action shape
    env.reset()
    action = torch.randint(0, 15, batch_size)
    out = env.step(env.reset().set("action", action))
    assert torch.equal(env.base_env.last_action, t.table[action].float())
    assert out["action"].dtype == torch.long and torch.equal(out["action"], action)  # the agent keeps its index
    rollout = env.rollout(4)
    assert rollout["action"].dtype == torch.long and rollout["action"].shape == (*batch_size, 4)


def test_nearest_bin_matches_brute_force_on_random_actions():
    bins = uniform_action_bins([-1.0, -2.0], [1.0, 3.0], [3, 4])
    g = torch.Generator().manual_seed(0)
    actions = torch.rand(200, 2, generator=g) * torch.tensor([2.4, 5.4]) - torch.tensor([1.2, 2.2])
    got = nearest_bin_indices(actions, bins)
    for a, k in zip(actions.tolist(), got.tolist()):
        for i in range(2):
            distances = [abs(a[i] - b) for b in bins[i].tolist()]
            assert k[i] == distances.index(min(distances))
    t = JointActionDiscretizer([3, 4], low=[-1.0, -2.0], high=[1.0, 3.0])
    assert torch.equal(t.to_index(actions), ravel_index(got, [3, 4]))


@pytest.mark.parametrize("batch_size", BATCHES)
def test_factorized_discretizer_round_trips_one_index_per_dimension(batch_size):
    env = TransformedEnv(PointMass(batch_size, d=3), FactorizedActionDiscretizer(3))
    check_env_specs(env)
    t = env.transform
    assert type(env.action_spec) is Categorical and env.action_spec.shape == (*batch_size, 3)
    assert t.n_actions == 3 and t.table.tolist() == [[-1.0, 0.0, 1.0]] * 3
    every = torch.tensor(list(itertools.product(range(3), repeat=3)))  # [27, 3]
    assert torch.equal(t.to_index(t.to_continuous(every)), every)
    env.reset()
    action = torch.randint(0, 3, (*batch_size, 3))
    env.step(env.reset().set("action", action))
    assert torch.equal(env.base_env.last_action, (action - 1).float())  # bins {-1, 0, 1}


def test_factorized_with_different_bins_per_dimension_is_multicategorical():
    env = TransformedEnv(PointMass((4,), d=2), FactorizedActionDiscretizer([2, 5]))
    check_env_specs(env)
    t = env.transform
    assert isinstance(env.action_spec, MultiCategorical) and env.action_spec.shape == (4, 2)
    assert t.n_actions == 5 and t.num_bins == (2, 5)
    assert t.bins[0].tolist() == [-1.0, 1.0] and t.bins[1].tolist() == [-1.0, -0.5, 0.0, 0.5, 1.0]
    samples = torch.stack([env.action_spec.rand() for _ in range(50)])
    assert samples[..., 0].max() == 1 and samples[..., 1].max() == 4
    every = torch.tensor(list(itertools.product(range(2), range(5))))
    assert torch.equal(t.to_index(t.to_continuous(every)), every)
    with pytest.raises(IndexError, match="outside"):
        t.to_continuous(torch.tensor([[2, 0]]))  # dimension 0 has only 2 bins


@pytest.mark.parametrize("cls", [JointActionDiscretizer, FactorizedActionDiscretizer])
def test_scalar_action_and_explicit_bins(cls):
    env = TransformedEnv(PointMass((3,), scalar=True, low=-2.0, high=2.0), cls(5))
    check_env_specs(env)
    assert env.transform.bins[0].tolist() == [-2.0, -1.0, 0.0, 1.0, 2.0]
    env.reset()
    index = torch.tensor([0, 2, 4])
    env.step(env.reset().set("action", index if cls is JointActionDiscretizer else index[:, None]))
    assert env.base_env.last_action.tolist() == [-2.0, 0.0, 2.0] and env.base_env.last_action.shape == (3,)
    # explicit bin values; the bounds are checked against the env's spec
    env = TransformedEnv(PointMass((3,), d=2), cls(bin_values=[[-1.0, 1.0], [-1.0, 0.0, 1.0]] if cls is JointActionDiscretizer
                                                  else [[-1.0, 0.0, 1.0], [-1.0, 0.5, 1.0]]))
    check_env_specs(env)
    with pytest.raises(ValueError, match="leave the action bounds"):
        TransformedEnv(PointMass((3,), d=2), cls(bin_values=[[-1.0, 1.0], [-1.0, 1.5]])).action_spec
    with pytest.raises(ValueError, match="strictly increasing"):
        cls(bin_values=[[1.0, -1.0]])


def test_out_of_range_index_is_refused():
    env = TransformedEnv(PointMass((2,)), JointActionDiscretizer(3))
    env.reset()
    with pytest.raises(IndexError, match="outside"):
        env.step(env.reset().set("action", torch.tensor([0, 9])))
    with pytest.raises(RuntimeError, match="no bins yet"):
        JointActionDiscretizer(3).n_actions


def test_qvalue_actor_accepts_both_discrete_action_spaces():
    env = TransformedEnv(PointMass((5,), d=2), JointActionDiscretizer(3))
    net = TensorDictModule(torch.nn.Linear(4, 9), ["observation"], ["action_value"])
    rollout = env.rollout(3, QValueActor(net, spec=env.action_spec_unbatched))
    assert rollout["action"].shape == (5, 3) and (rollout["action"] < 9).all()
    env = TransformedEnv(PointMass((5,), d=2), FactorizedActionDiscretizer(3))
    heads = TensorDictModule(torch.nn.Sequential(torch.nn.Linear(4, 6), torch.nn.Unflatten(-1, (2, 3))),
                             ["observation"], ["action_value"])  # a decoupled head per dimension
    rollout = env.rollout(3, QValueActor(heads, spec=env.action_spec_unbatched, strict_shape=False))
    assert rollout["action"].shape == (5, 3, 2)
    assert torch.equal(rollout["action"], rollout["action_value"].argmax(-1))
    assert rollout["chosen_action_value"].shape == (5, 3, 2, 1)


def test_torchrl_action_discretizer_limits_that_the_docstring_states():
    """If this fails, TorchRL changed: update the "What TorchRL has" section of discretize.py."""
    intervals = {}
    for strategy in ("MEDIAN", "LOW", "HIGH"):
        t = ActionDiscretizer(3, sampling=ActionDiscretizer.SamplingStrategy[strategy])
        env = TransformedEnv(PointMass(d=1), t)
        assert isinstance(env.action_spec, MultiCategorical) and env.action_spec.shape == (1,)
        intervals[strategy] = t.intervals.reshape(-1).tolist()
    assert intervals["MEDIAN"] == pytest.approx([-2 / 3, 0.0, 2 / 3])
    assert intervals["LOW"] == pytest.approx([-1.0, -1 / 3, 1 / 3])
    assert intervals["HIGH"] == pytest.approx([-1 / 3, 1 / 3, 1.0])
    net = TensorDictModule(torch.nn.Linear(2, 3), ["observation"], ["action_value"])
    with pytest.raises(ValueError, match="multi_categorical"):
        QValueActor(net, spec=env.action_spec_unbatched)


# =========================================================================== state discretization
def test_state_bins_clip_at_the_edges_and_hit_cell_interiors():
    low, high, n = [-1.0, 0.0], [1.0, 10.0], [4, 5]
    x = torch.tensor([[-5.0, -1.0], [-1.0, 0.0], [1.0, 10.0], [7.0, 99.0], [-0.25, 4.0], [0.999, 9.999]])
    assert state_bin_indices(x, low, high, n).tolist() == [[0, 0], [0, 0], [3, 4], [3, 4], [1, 2], [3, 4]]
    centres = cell_centres(low, high, n)
    assert torch.equal(discretize_state(centres, low, high, n), torch.arange(20))  # row-major, all states
    assert centres[:2].tolist() == [[-0.75, 1.0], [-0.75, 3.0]]  # last dimension fastest
    with pytest.raises(ValueError, match="NaN"):
        discretize_state(torch.tensor([[float("nan"), 0.0]]), low, high, n)


def test_discretize_state_matches_python_on_random_points():
    low, high, n = [-1.2, -0.07, 3.0], [0.5, 0.07, 4.0], [7, 3, 5]
    g = torch.Generator().manual_seed(1)
    x = torch.rand(2, 50, 3, generator=g, dtype=torch.float64) * 2.4 - 0.7  # wider than the ranges: clipping
    x[..., 2] += 3.0
    got = discretize_state(x, low, high, n)
    assert got.shape == (2, 50) and got.dtype == torch.long
    for point, s in zip(x.reshape(-1, 3).tolist(), got.reshape(-1).tolist()):
        k = [min(max(math.floor((point[i] - low[i]) / (high[i] - low[i]) * n[i]), 0), n[i] - 1) for i in range(3)]
        assert s == (k[0] * n[1] + k[1]) * n[2] + k[2]


@pytest.mark.parametrize("batch_size", BATCHES)
def test_state_discretizer_on_mountain_car_feeds_a_qtable(batch_size):
    env = TransformedEnv(MountainCar(batch_size, seed=3, max_steps=20), StateDiscretizer([6, 4]))
    check_env_specs(env)
    t = env.transform
    assert t.n_states == 24 and t.low.tolist() == pytest.approx([-1.2, -0.07]) and t.high.tolist() == pytest.approx([0.5, 0.07])
    spec = env.observation_spec["observation"]
    assert isinstance(spec, Categorical) and spec.space.n == 24 and spec.shape == torch.Size(batch_size)
    td = env.reset()
    expected = discretize_state(env.base_env.state, t.low, t.high, t.num_bins)
    assert td["observation"].dtype == torch.long and torch.equal(td["observation"], expected)
    rollout = env.rollout(5, QValueActor(QTable(24, 3, init=0.0), spec=env.action_spec_unbatched))
    assert rollout["action_value"].shape == (*batch_size, 5, 3)
    assert rollout["next", "observation"].dtype == torch.long
    assert ((rollout["next", "observation"] >= 0) & (rollout["next", "observation"] < 24)).all()


def test_state_discretizer_with_given_ranges_writes_another_key():
    env = TransformedEnv(PointMass((4,)), StateDiscretizer(3, low=[-1.0] * 4, high=[1.0] * 4, out_key="state"))
    check_env_specs(env)
    rollout = env.rollout(3, env.rand_action)
    assert rollout["observation"].dtype == torch.float32 and rollout["state"].dtype == torch.long
    assert torch.equal(rollout["next", "state"], discretize_state(rollout["next", "observation"], [-1.0] * 4, [1.0] * 4, 3))
    assert env.transform.n_states == 81
    with pytest.raises(TypeError, match="no bounds"):
        TransformedEnv(PointMass((4,)), StateDiscretizer(3)).observation_spec


def test_estimate_ranges_cover_the_rollout_and_leave_the_global_rng_alone():
    rng_state = torch.get_rng_state()
    low, high = estimate_ranges(MountainCar([8], seed=5), 300, seed=1)
    assert torch.equal(torch.get_rng_state(), rng_state)
    with torch.random.fork_rng():
        torch.manual_seed(1)
        data = MountainCar([8], seed=5).rollout(300, break_when_any_done=False)
    obs = torch.cat([data["observation"].reshape(-1, 2), data["next", "observation"].reshape(-1, 2)]).double()
    assert (obs >= low).all() and (obs <= high).all()
    assert torch.equal(obs.min(0).values, low) and torch.equal(obs.max(0).values, high)  # tight: min and max
    assert (low[0] < -0.6) and (high[1] > 0.0) and (low[1] < 0.0)  # the car moved
    q_low, q_high = estimate_ranges(MountainCar([8], seed=5), 300, seed=1, quantiles=(0.1, 0.9), margin=0.5)
    inner = torch.quantile(obs, torch.tensor([0.1, 0.9], dtype=torch.float64), dim=0)
    assert torch.allclose(q_low, inner[0] - 0.5 * (inner[1] - inner[0]))
    assert torch.allclose(q_high, inner[1] + 0.5 * (inner[1] - inner[0]))
    with pytest.raises(ValueError, match="quantiles"):
        estimate_ranges(MountainCar(), 10, quantiles=(0.9, 0.1))


# =========================================================================== tile coding
def reference_tiles(point, low, high, n, tiles, size=None):
    """Slow tile coding of one point: plain Python floats and ints, one tiling at a time."""
    d = len(point)
    q = []
    for i in range(d):
        scaled = min(max((point[i] - low[i]) / (high[i] - low[i]), 0.0), 1.0)
        q.append(math.floor(scaled * tiles[i] * n))
    per_tiling = [k + 1 for k in tiles]
    out = []
    for t in range(n):
        coords = [(q[i] + (t * (2 * i + 1)) % n) // n for i in range(d)]
        if size is None:
            index = 0
            for i in range(d):
                index = index * per_tiling[i] + coords[i]
            out.append(t * math.prod(per_tiling) + index)
        else:
            h = t
            for c in coords:
                h = (h * 1_000_003 + c) % 2_147_483_647
            out.append(h % size)
    return out


@pytest.mark.parametrize("d,n,tiles,size", [(1, 4, [10], None), (2, 8, [8, 8], None), (3, 16, [4, 5, 3], None),
                                            (2, 8, [8, 8], 4096), (3, 8, [6, 6, 6], 97)])
def test_tile_indices_match_slow_python_reference(d, n, tiles, size):
    rnd = random.Random(d * 100 + n)
    low = [rnd.uniform(-2, 0) for _ in range(d)]
    high = [lo + rnd.uniform(0.1, 3) for lo in low]
    points = torch.tensor([[rnd.uniform(lo - 0.3 * (hi - lo), hi + 0.3 * (hi - lo)) for lo, hi in zip(low, high)]
                           for _ in range(300)], dtype=torch.float32)
    got = tile_indices(points, low, high, n, tiles, size)
    assert got.shape == (300, n) and got.dtype == torch.long
    for point, row in zip(points.tolist(), got.tolist()):
        assert row == reference_tiles(point, low, high, n, tiles, size)


def test_offsets_are_the_books_asymmetric_displacements():
    offsets = tile_offsets(8, 3)
    assert offsets[1].tolist() == [1, 3, 5] and offsets[2].tolist() == [2, 6, 2] and offsets[0].tolist() == [0, 0, 0]
    for i in range(3):  # with a power-of-2 number of tilings every dimension visits every offset once
        assert sorted(offsets[:, i].tolist()) == list(range(8))


def test_each_point_lies_inside_its_active_tile():
    low, high, n, tiles = torch.tensor([-1.2, -0.07]), torch.tensor([0.5, 0.07]), 8, [8, 8]
    g = torch.Generator().manual_seed(2)
    x = low + torch.rand(500, 2, generator=g) * (high - low)
    idx = tile_indices(x, low, high, n, tiles)
    per_tiling = 81
    tiling, within = idx // per_tiling, idx % per_tiling
    assert torch.equal(tiling, torch.arange(n).expand(500, n))  # one tile in each tiling's own block
    coords = unravel_index(within, [9, 9])  # [500, n, 2]
    u = ((x.double() - low.double()) / (high - low).double() * 8)[:, None, :]  # position in tile widths
    offset = tile_offsets(n, 2).double() / n
    left = coords - offset  # tiling t's tile c covers [c - offset, c + 1 - offset) tile widths
    assert ((u >= left - 1e-9) & (u < left + 1 + 1e-9)).all()


def test_nearby_states_share_all_but_one_tile_and_far_states_share_none():
    low, high, n, tiles = [0.0, 0.0], [1.0, 2.0], 8, [4, 4]
    unit = torch.tensor([1.0, 2.0]) / (4 * n)  # one fundamental unit w / n per dimension
    g = torch.Generator().manual_seed(3)
    q = torch.randint(0, 4 * n - 1, (400, 2), generator=g)
    x = (q + 0.5) * unit  # the middle of a unit cell, away from every boundary
    base = tile_indices(x, low, high, n, tiles)
    for dim in range(2):
        step = torch.zeros(2)
        step[dim] = unit[dim]
        shared = (tile_indices(x + step, low, high, n, tiles) == base).sum(-1)
        assert (shared == n - 1).all()  # moving by w/n crosses exactly one tiling's boundary
    # Farther than one tile width apart in some dimension: no tile in common.
    tile_width = torch.tensor([0.25, 0.5])
    y = x.clone()
    far = y[:, 0] < 0.6
    y[far, 0] += 1.05 * tile_width[0]
    y[~far, 1] = (y[~far, 1] + 1.05 * tile_width[1]) % 2.0
    moved = (y - x).abs().max(-1).values > 0
    shared_far = (tile_indices(y, low, high, n, tiles) == base).sum(-1)
    assert (shared_far[moved & ((y - x).abs() >= 1.05 * tile_width - 1e-6).any(-1)] == 0).all()
    assert moved.sum() > 300


def test_hashing_stays_in_range_and_keeps_shared_tiles_shared():
    low, high = [-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]
    g = torch.Generator().manual_seed(4)
    x = torch.rand(2000, 3, generator=g) * 3 - 1.5
    y = x + 0.01 * torch.randn(2000, 3, generator=g)
    for size in (1, 7, 512, 1 << 20):
        hx, hy = tile_indices(x, low, high, 8, 10, size), tile_indices(y, low, high, 8, 10, size)
        assert hx.min() >= 0 and hx.max() < size
        dx, dy = tile_indices(x, low, high, 8, 10), tile_indices(y, low, high, 8, 10)
        assert (hx == hy)[dx == dy].all()  # the hash is a function of the tile
    # A large table keeps distinct tiles mostly distinct.
    dense = tile_indices(x, low, high, 8, 10)
    hashed = tile_indices(x, low, high, 8, 10, 1 << 20)
    assert hashed.unique().numel() >= 0.95 * dense.unique().numel()


def test_tile_coder_module_writes_features_and_indices_over_any_batch():
    env = MountainCar()
    coder = TileCoder(*observation_bounds(env), num_tilings=8, tiles_per_dim=8, output="both")
    assert coder.n_features == 8 * 9 * 9
    x = torch.stack([torch.empty(2, 3).uniform_(-1.2, 0.5), torch.empty(2, 3).uniform_(-0.07, 0.07)], -1)
    td = coder(TensorDict(observation=x, batch_size=[2, 3]))
    assert td["tile_indices"].shape == (2, 3, 8) and td["features"].shape == (2, 3, 648)
    assert td["features"].dtype == torch.float32
    assert (td["features"].sum(-1) == 8).all() and ((td["features"] == 0) | (td["features"] == 1)).all()
    assert torch.equal(td["features"].nonzero()[:, -1].reshape(2, 3, 8), td["tile_indices"])  # sorted by tiling
    w = torch.randn(648)
    assert torch.allclose(td["features"] @ w, w[td["tile_indices"]].sum(-1), atol=1e-5)
    # features for a linear head; hashed features have `size` entries and sum to num_tilings even on collisions
    hashed = TileCoder([-1.2, -0.07], [0.5, 0.07], 8, 8, size=16)
    feats = hashed(TensorDict(observation=x, batch_size=[2, 3]))["features"]
    assert feats.shape == (2, 3, 16) and (feats.sum(-1) == 8).all()
    assert torch.equal(tile_features(torch.tensor([[1, 1, 3]]), 4), torch.tensor([[0.0, 2.0, 0.0, 1.0]]))


# =========================================================================== RBF and one-hot
def test_rbf_features_match_the_formula():
    g = torch.Generator().manual_seed(5)
    x, centres, sigma = torch.randn(4, 6, 3, generator=g), torch.randn(10, 3, generator=g), [0.5, 1.0, 2.0]
    got = rbf_features(x, centres, sigma)
    assert got.shape == (4, 6, 10)
    for p, row in zip(x.reshape(-1, 3).tolist(), got.reshape(-1, 10).tolist()):
        for c, value in zip(centres.tolist(), row):
            expected = math.exp(-sum((p[i] - c[i]) ** 2 / (2 * sigma[i] ** 2) for i in range(3)))
            assert value == pytest.approx(expected, rel=1e-5, abs=1e-7)
    iso = rbf_features(x, centres, 0.7)  # the book's isotropic case
    assert torch.allclose(iso, torch.exp(-torch.cdist(x, centres) ** 2 / (2 * 0.7**2)), atol=1e-6)


def test_rbf_module_grid_and_default_width():
    rbf = RBFFeatures([-1.2, -0.07], [0.5, 0.07], num_centres=[5, 3])
    assert rbf.n_features == 15 and rbf.centres.shape == (15, 2)
    assert rbf.centres[0].tolist() == pytest.approx([-1.2, -0.07]) and rbf.centres[-1].tolist() == pytest.approx([0.5, 0.07])
    assert rbf.centres[1].tolist() == pytest.approx([-1.2, 0.0])  # row-major: last dimension fastest
    assert rbf.sigma.tolist() == pytest.approx([1.7 / 4, 0.07])  # the spacing of the centres
    obs = rbf.centres[[0, 4]].reshape(2, 2)
    features = rbf(TensorDict(observation=obs, batch_size=[2]))["features"]
    assert features.shape == (2, 15) and features.dtype == torch.float32
    assert features[0, 0] == pytest.approx(1.0) and features[0, 1] == pytest.approx(math.exp(-0.5))
    assert features[1, 4] == pytest.approx(1.0) and features[1, 1] == pytest.approx(math.exp(-0.5))


def test_linear_head_over_one_hot_features_is_a_table():
    n_states, n_actions = 7, 3
    onehot = OneHotFeatures(n_states)
    linear = TensorDictModule(torch.nn.Linear(n_states, n_actions, bias=False), ["features"], ["action_value"])
    head = TensorDictSequential(onehot, linear)
    state = torch.randint(0, n_states, (4, 5))
    td = head(TensorDict(observation=state, batch_size=[4, 5]))
    assert td["features"].shape == (4, 5, 7) and td["features"].dtype == torch.float32
    table = linear.module.weight.T  # [S, A]
    assert torch.allclose(td["action_value"], table[state])
    with pytest.raises(ValueError, match="integer"):
        onehot(TensorDict(observation=torch.zeros(2), batch_size=[2]))
    with pytest.raises(IndexError, match="outside"):
        onehot(TensorDict(observation=torch.tensor([0, 7]), batch_size=[2]))


# =========================================================================== mountain car
def book_step(x, v, throttle):
    """Sutton & Barto's equations, one car, plain Python floats."""
    v = min(max(v + 0.001 * throttle - 0.0025 * math.cos(3 * x), -0.07), 0.07)
    x = min(max(x + v, -1.2), 0.5)
    if x == -1.2:
        v = 0.0
    return x, v, x >= 0.5


def test_mountain_car_dynamics_match_the_books_equations():
    n = 3000
    env = MountainCar([n], seed=0)
    env.reset()
    g = torch.Generator().manual_seed(6)
    x = -1.2 + 1.7 * torch.rand(n, generator=g, dtype=torch.float64) * 0.9999
    v = (torch.rand(n, generator=g, dtype=torch.float64) * 2 - 1) * 0.07
    x[:300] = -1.2 + 0.03 * torch.rand(300, generator=g, dtype=torch.float64)  # near the left wall
    v[:300] = -0.07 * torch.rand(300, generator=g, dtype=torch.float64)
    x[300:600] = 0.5 - 0.03 * torch.rand(300, generator=g, dtype=torch.float64) - 1e-9  # near the goal
    v[300:600] = 0.07 * torch.rand(300, generator=g, dtype=torch.float64)
    action = torch.randint(0, 3, (n,), generator=g)
    env.set_state(x, v)
    out = env.step(TensorDict(action=action, batch_size=[n]))["next"]
    expected = [book_step(xi, vi, ai - 1) for xi, vi, ai in zip(x.tolist(), v.tolist(), action.tolist())]
    ex = torch.tensor([e[0] for e in expected], dtype=torch.float64)
    ev = torch.tensor([e[1] for e in expected], dtype=torch.float64)
    et = torch.tensor([e[2] for e in expected])
    assert torch.allclose(env.state[:, 0], ex, rtol=0, atol=1e-12)
    assert torch.allclose(env.state[:, 1], ev, rtol=0, atol=1e-12)
    assert torch.equal(out["terminated"].squeeze(-1), et) and torch.equal(out["done"].squeeze(-1), et)
    assert not out["truncated"].any() and (out["reward"] == -1).all() and out["reward"].dtype == torch.float32
    assert out["observation"].dtype == torch.float32
    assert torch.allclose(out["observation"].double(), env.state, atol=1e-7)
    # The sample exercised both walls and all three throttles.
    assert et.sum() > 20 and (ex == -1.2).sum() > 20 and ((ex == -1.2) & (ev == 0)).sum() == (ex == -1.2).sum()
    assert set(action.tolist()) == {0, 1, 2}


def test_mountain_car_terminates_at_the_goal_and_stops_at_the_left_wall():
    env = MountainCar([4])
    env.reset()
    env.set_state(torch.tensor([0.49, 0.45, -1.19, -1.0]), torch.tensor([0.07, 0.01, -0.07, -0.02]))  # float32
    out = env.step(TensorDict(action=torch.tensor([2, 2, 0, 1]), batch_size=[4]))["next"]
    assert out["terminated"].squeeze(-1).tolist() == [True, False, False, False]
    assert env.state[0, 0] == 0.5 and env.state[2].tolist() == [-1.2, 0.0]
    assert env.state[3, 1] < 0 and env.state[3, 0] > -1.2  # not at the wall: velocity kept
    with pytest.raises(ValueError, match="position"):
        env.set_state(0.5, 0.0)
    with pytest.raises(ValueError, match="velocity"):
        env.set_state(0.0, 0.08)
    with pytest.raises(ValueError, match="action"):
        env.step(TensorDict(action=torch.tensor([3, 0, 0, 0]), batch_size=[4]))


@pytest.mark.parametrize("batch_size", BATCHES)
@pytest.mark.parametrize("max_steps", [None, 5])
def test_mountain_car_specs(batch_size, max_steps):
    env = MountainCar(batch_size, max_steps=max_steps)
    check_env_specs(env)
    rollout = env.rollout(7, break_when_any_done=False)
    assert rollout["observation"].shape == (*batch_size, 7, 2) and rollout["observation"].dtype == torch.float32
    truncated = rollout["next", "truncated"].squeeze(-1)
    if max_steps is None:
        assert not truncated.any()
    else:  # truncated at step 5, then an automatic reset and a fresh episode
        assert truncated[..., 4].all() and not truncated[..., :4].any() and not truncated[..., 5:].any()
        assert (rollout["observation"][..., 5, 1] == 0).all()


def test_mountain_car_seeding_starts_and_partial_resets():
    a = MountainCar([500], seed=7).reset()["observation"]
    b = MountainCar([500], seed=7).reset()["observation"]
    c = MountainCar([500], seed=8).reset()["observation"]
    assert torch.equal(a, b) and not torch.equal(a, c)
    assert ((a[:, 0] >= -0.6) & (a[:, 0] < -0.4)).all() and (a[:, 1] == 0).all()
    assert a[:, 0].std() > 0.04  # uniform on a width-0.2 interval: std 0.058
    env = MountainCar([4], seed=0)
    env.reset()
    env.set_state(torch.tensor([0.1, 0.2, 0.3, 0.4], dtype=torch.float64), 0.01)
    mask = torch.tensor([[True], [False], [True], [False]])
    out = env.reset(TensorDict(_reset=mask, observation=env.state.float(), batch_size=[4]))
    assert env.state[[1, 3]].tolist() == [[0.2, 0.01], [0.4, 0.01]]
    assert (env.state[[0, 2], 0] < -0.4).all() and (env.state[[0, 2], 1] == 0).all()
    assert torch.allclose(out["observation"].double(), env.state, atol=1e-7)


# --------------------------------------------------------------------------- tilings over subsets of dims
def test_tile_coder_groups_concatenate_the_groups_tiles_with_offsets():
    from components.modules import TileCoderGroups

    low, high = torch.tensor([-1.0, 0.0, -2.0]), torch.tensor([1.0, 1.0, 2.0])
    # Same-shape groups are coded together (the two singles); the output keeps the groups' order.
    groups = [((0, 1, 2), 4, 5, 64), ((1,), 8, 10), ((0, 2), 4, 6), ((2,), 8, 10)]
    coder = TileCoderGroups(low, high, groups)
    x = torch.rand(7, 3) * (high - low) + low
    expected, offset = [], 0
    for dims, tilings, tiles, *size in groups:
        single = TileCoder(low[list(dims)], high[list(dims)], tilings, tiles, size=size[0] if size else None,
                           output="indices")
        expected.append(single.indices(x[:, list(dims)]) + offset)
        offset += single.n_features
    assert torch.equal(coder.indices(x), torch.cat(expected, -1))
    assert coder.n_features == offset and coder.num_tilings == 4 + 8 + 4 + 8
    out = coder(TensorDict(observation=x, batch_size=[7]))["tile_indices"]
    assert out.shape == (7, 24) and out.min() >= 0 and out.max() < coder.n_features
    # A one-dimensional group generalises along every other dimension: only dim 1 matters to it.
    y = x.clone()
    y[:, [0, 2]] = -y[:, [0, 2]]
    assert torch.equal(coder.indices(y)[:, 4:12], coder.indices(x)[:, 4:12])


def test_tile_coder_groups_errors_name_the_group():
    from components.modules import TileCoderGroups

    low, high = torch.zeros(2), torch.ones(2)
    with pytest.raises(ValueError, match="at least one"):
        TileCoderGroups(low, high, [])
    with pytest.raises(ValueError, match=r"groups\[1\] dims"):
        TileCoderGroups(low, high, [((0,), 4, 4), ((2,), 4, 4)])
    with pytest.raises(ValueError, match=r"groups\[0\] must be"):
        TileCoderGroups(low, high, [((0,), 4)])
