"""RunningObservationNorm: the exact running mean and variance of everything seen (against torch on the
concatenation), no NaN for a constant observation (where TorchRL's VecNormV2 with decay=1 gives NaN), frozen
statistics, clipping, and its state in a state_dict."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from components.envs.normalize import RunningObservationNorm


def test_the_statistics_are_those_of_every_observation_seen():
    norm = RunningObservationNorm(3)
    generator = torch.Generator().manual_seed(0)
    batches = [torch.randn(n, 3, generator=generator) * 4 + 2 for n in (1, 7, 32, 5)]
    for batch in batches:
        norm.update(batch)
    everything = torch.cat(batches).double()
    assert norm.count.item() == len(everything)
    torch.testing.assert_close(norm.mean, everything.mean(0))
    torch.testing.assert_close(norm.var, everything.var(0, unbiased=False))


def test_a_constant_observation_normalises_to_zero_not_nan():
    norm = RunningObservationNorm(2)
    td = TensorDict({"observation": torch.tensor([[1.0, 0.3], [1.0, -0.3]])}, [2])
    out = norm._call(td.clone())
    assert not out["observation"].isnan().any()
    assert torch.equal(out["observation"][:, 0], torch.zeros(2))  # cos θ = 1 at the reset: 0, not NaN


def test_frozen_statistics_do_not_move_and_the_output_is_clipped():
    norm = RunningObservationNorm(1, clip=3.0)
    norm.update(torch.tensor([[0.0], [1.0], [2.0]]))
    state = {k: v.clone() for k, v in norm.state_dict().items()}
    norm.freeze()
    out = norm._call(TensorDict({"observation": torch.tensor([[100.0], [1.0]])}, [2]))
    assert all(torch.equal(state[k], v) for k, v in norm.state_dict().items())
    torch.testing.assert_close(out["observation"], torch.tensor([[3.0], [0.0]]))
    norm.unfreeze()
    norm._call(TensorDict({"observation": torch.tensor([[5.0]])}, [1]))
    assert norm.count.item() == 4


def test_the_state_round_trips_and_bad_input_is_named():
    a, b = RunningObservationNorm(2), RunningObservationNorm(2)
    a.update(torch.randn(10, 2))
    b.load_state_dict(a.state_dict())
    assert all(torch.equal(a.state_dict()[k], v) for k, v in b.state_dict().items())
    with pytest.raises(ValueError, match="last dimension 2"):
        a._call(TensorDict({"observation": torch.zeros(3, 5)}, [3]))
    with pytest.raises(ValueError, match="clip"):
        RunningObservationNorm(2, clip=0)
