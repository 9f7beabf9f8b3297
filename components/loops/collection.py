"""Collectors for off-policy training: one process, several worker processes, or Ray workers on many machines.

Three of TorchRL's collectors behind one call, so a recipe offers ``--collector single|multi|ray``:

* ``"single"`` -- :class:`torchrl.collectors.Collector`: the env is stepped in the training process, and
  the policy it runs *is* the trained module (no weight copies). The only choice that keeps a run exactly
  reproducible and resumable.
* ``"multi"`` -- :class:`torchrl.collectors.MultiSyncCollector`: ``workers`` processes on this machine,
  each with its own env (seeded ``seed + i``) and a copy of the policy; a batch holds
  ``frames_per_batch`` steps from all of them. Worth it when stepping the env costs more than the
  learner's update (dm-control's heavier tasks); on 2 cores it competes with the learner.
* ``"ray"`` -- :class:`torchrl.collectors.distributed.RayCollector`: the same over Ray actors, which can
  live on other machines of a Ray cluster (``ray_address``); without one Ray starts a local instance.
  Ray is an optional extra (``pip install -e ".[ray]"``).

With copies of the policy in other processes, call :func:`sync_weights` after training steps so the
workers act with the current weights (TorchRL's ``update_policy_weights_``, which sends parameters and
buffers, e.g. the ε schedule's step count). Batches come as ``[workers, T]`` from the multi-process
collectors; :func:`flat_batch` gives every collector's batch as ``[N]`` in storage order (each worker's
steps consecutive), which is what a replay buffer's slice sampler needs.
"""

from __future__ import annotations

import functools
from collections.abc import Callable

import torch
from tensordict import TensorDictBase
from torchrl.collectors import Collector, MultiSyncCollector
from torchrl.weight_update import SharedMemWeightSyncScheme

from components.checks import check_count

__all__ = ["COLLECTORS", "make_collector", "sync_weights", "flat_batch"]

COLLECTORS = ("single", "multi", "ray")

# The kit's policies are feed-forward and read no ``is_init`` key. TorchRL 0.15 nevertheless warns, for any
# nn.Module policy whose env lacks an InitTracker, that 0.16 will append one; opt out instead.
NO_POLICY_TRANSFORMS = {"auto_register_policy_transforms": False}


def make_collector(kind: str, make_env: Callable[[int], object], policy, *, frames_per_batch: int, seed: int,
                   workers: int = 2, ray_address: str | None = None):
    """A TorchRL collector of ``kind`` that yields batches of ``frames_per_batch`` steps forever.

    Args:
        kind: ``"single"``, ``"multi"`` or ``"ray"``.
        make_env: ``make_env(seed)`` returns a fresh env; for ``"multi"`` and ``"ray"`` it must pickle (a
            module-level function or a ``functools.partial`` of one).
        policy: the TensorDict policy.
        frames_per_batch: steps per batch, over all workers.
        seed: env seed of the single env, or of worker 0 (worker ``i`` gets ``seed + i``).
        workers: processes (``"multi"``) or Ray actors (``"ray"``).
        ray_address: a running Ray cluster to join (``"ray"`` only); ``None`` starts a local instance.

    Raises:
        ValueError: an unknown ``kind`` or ``workers < 1``.
        ImportError: ``"ray"`` without Ray installed, saying how to install it.
    """
    if kind not in COLLECTORS:
        raise ValueError(f"collector must be one of {', '.join(COLLECTORS)}, got {kind!r}")
    check_count(workers, "workers")
    if kind == "single":
        return Collector(make_env(seed), policy, frames_per_batch=frames_per_batch, total_frames=-1,
                         **NO_POLICY_TRANSFORMS)
    env_fns = [functools.partial(make_env, seed + i) for i in range(workers)]
    if kind == "multi":
        # atomic: workers keep a private copy of the weights and take new ones only at sync_weights, so a
        # policy call never reads a half-updated network (TorchRL 0.16's default)
        collector = MultiSyncCollector(env_fns, policy, frames_per_batch=frames_per_batch, total_frames=-1,
                                       cat_results="stack", **NO_POLICY_TRANSFORMS,
                                       weight_sync_schemes={"policy": SharedMemWeightSyncScheme(atomic=True)})
        collector.set_seed(seed)
        return collector
    try:
        import ray  # noqa: F401
        from torchrl.collectors.distributed import RayCollector
    except ImportError as error:
        raise ImportError('collector "ray" needs Ray: pip install -e ".[ray]" (or pip install ray)') from error
    _lengthen_ray_rendezvous_timeout()
    init = {"address": ray_address} if ray_address else {"num_cpus": workers + 1, "include_dashboard": False}
    # RayCollector stops once total_frames are collected and reads -1 as "none": give it an endless budget
    collector = RayCollector(env_fns, policy, frames_per_batch=frames_per_batch, total_frames=2**62, sync=True,
                             ray_init_config=init, remote_configs={"num_cpus": 1},
                             collector_kwargs=dict(NO_POLICY_TRANSFORMS))
    collector.update_policy_weights_(policy)  # start the weight synchronisation before the first batch
    return collector


def _lengthen_ray_rendezvous_timeout(seconds: float = 600.0) -> None:
    """TorchRL 0.15's Ray weight sync waits a fixed 60 s (``torchrl.weight_update._ray._DIST_TIMEOUT``) for
    every worker to join its TCP store. Starting a worker (a Ray actor importing torch, TorchRL and
    dm_control, then building its env and collector) took longer than that on the 2-core machine while two
    other jobs ran, and the collector then fails with ``DistStoreError: wait timeout``. Allow longer."""
    from datetime import timedelta

    try:
        from torchrl.weight_update import _ray
    except ImportError:
        return
    if isinstance(getattr(_ray, "_DIST_TIMEOUT", None), timedelta):
        _ray._DIST_TIMEOUT = max(_ray._DIST_TIMEOUT, timedelta(seconds=seconds))


def sync_weights(collector) -> None:
    """Send the trained weights to the workers' policy copies (a no-op for the single collector, whose
    policy is the trained module itself)."""
    if not isinstance(collector, Collector):
        collector.update_policy_weights_()


def flat_batch(batch: TensorDictBase, trajectory_key=("collector", "traj_ids")) -> TensorDictBase:
    """A collector batch as ``[N]`` transitions, each worker's steps consecutive (``[workers, T]`` -> ``[workers·T]``).

    The trajectory ids are made unique across workers (``id · workers + worker``): Ray's workers number their
    trajectories each from 0, and a slice sampler would otherwise join the end of one worker's steps to the
    start of the next worker's. (MultiSyncCollector's ids are unique already; the map keeps them so.)
    """
    if batch.batch_dims < 2:
        return batch
    if trajectory_key in batch.keys(True):
        workers = batch.shape[0]
        ids = batch.get(trajectory_key)
        worker = torch.arange(workers, device=ids.device).reshape(workers, *([1] * (ids.ndim - 1)))
        batch.set(trajectory_key, ids * workers + worker)
    return batch.reshape(-1)
