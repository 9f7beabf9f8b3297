"""Checkpoints of an off-policy training run that a resumed run continues exactly.

A run's state is more than its weights: the optimizer's moments, the target network, the exploration
schedule and the actor's generator, the replay buffer with its sampler, the collector's counters, the
global random generators, and the env. :func:`save_training` writes all of it into a run folder:
``checkpoint.pt`` (atomically: the old file is replaced only by a complete new one) and ``replay/``
(TorchRL's ``buffer.dumps``, swapped in the same way by :func:`~components.data.save_replay`);
:func:`load_training` puts it back into freshly built parts.

The env is the subtle part. A TorchRL collector resets its env when an episode ends, inside the step that
ended it, so a checkpoint taken at an episode end has already drawn the next episode's start. The kit's
dm-control env remembers its reset generator's state from *before* each reset
(:meth:`~components.envs.DMControl.reset_random_states`): restored, followed by ``collector.reset()``, it
draws the very same start. With that, a run stopped at an episode end and resumed is the uninterrupted
run, weight for weight (``tests/test_dqn_recipe.py``). Envs without it (gymnasium tasks, worker
processes) start a fresh episode on resume.
"""

from __future__ import annotations

import pathlib

import torch
from torchrl.collectors import Collector
from torchrl.envs import TransformedEnv

from components.data.replay import save_replay
from components.runtime.collection import sync_weights
from components.runtime.seeding import global_random_states, restore_global_random_states

__all__ = ["save_training", "load_training", "CHECKPOINT_FILE"]

CHECKPOINT_FILE = "checkpoint.pt"


def _base(env):
    return env.base_env if isinstance(env, TransformedEnv) else env


def _reset_states(collector):
    """What reproduces the last reset of a single collector's dm-control env, or ``None``."""
    base = _base(collector.env) if isinstance(collector, Collector) else None
    return base.reset_random_states() if hasattr(base, "reset_random_states") else None


def save_training(run, *, state: dict, loss, actor, optimizer, buffer, collector, reason: str) -> pathlib.Path:
    """Write the run's whole training state into ``run.path`` (``checkpoint.pt`` and ``replay/``).

    Args:
        run: the :class:`~components.runtime.RunDir`.
        state: the loop's own counters and histories (plain Python data).
        loss: the loss module (online and target parameters).
        actor: the exploring actor (its schedule and generator are in its ``state_dict``).
        optimizer, buffer, collector: as built by the recipe.
        reason: why (``"periodic"``, ``"finished"``, ``"interrupted"``), stored with it.
    """
    save_replay(buffer, run.path / "replay")
    return run.save_checkpoint({"state": state, "loss": loss.state_dict(), "actor": actor.state_dict(),
                                "optimizer": optimizer.state_dict(), "collector": collector.state_dict(),
                                "env_reset_states": _reset_states(collector), "random": global_random_states(),
                                "reason": reason}, CHECKPOINT_FILE)


def load_training(folder, *, loss, actor, optimizer, buffer, collector) -> dict:
    """Load the checkpoint in ``folder`` into the parts (built as for a new run); returns the saved ``state``.

    Raises:
        FileNotFoundError: ``folder`` has no checkpoint.
    """
    folder = pathlib.Path(folder)
    path = folder / CHECKPOINT_FILE
    if not path.exists():
        raise FileNotFoundError(f"--resume {folder}: no {CHECKPOINT_FILE} there (a run writes one at its "
                                f"checkpoints, at its end and on Ctrl-C)")
    checkpoint = torch.load(path, weights_only=False)
    loss.load_state_dict(checkpoint["loss"])
    actor.load_state_dict(checkpoint["actor"])
    optimizer.load_state_dict(checkpoint["optimizer"])
    buffer.loads(folder / "replay")
    collector.load_state_dict(checkpoint["collector"])
    if checkpoint["env_reset_states"] is not None:  # the next episode starts as it did after the checkpoint
        _base(collector.env).set_reset_random_states(checkpoint["env_reset_states"])
    collector.reset()
    sync_weights(collector)
    restore_global_random_states(checkpoint["random"])
    return checkpoint["state"]
