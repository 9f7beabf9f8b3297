"""Videos of a policy: one episode of a dm-control task rendered headless and written as a GIF.

``--video`` in a recipe calls :func:`record_episode` after training: the greedy policy of run 0 plays one
episode and every frame comes from :meth:`components.envs.DMControl.render` (MuJoCo with
``MUJOCO_GL=egl``, no screen needed). The GIF is written with Pillow (a dependency of matplotlib), so no
video codec or download is needed; it is written to a temporary file first and then renamed, so an
interrupted run never leaves a half-written video. A GIF written into a run folder whose run has a
tracker (``--logger tensorboard`` / ``wandb``, :mod:`components.io.loggers`) is sent to it too.
"""

from __future__ import annotations

import os
import pathlib

import torch
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type

from .loggers import logger_for

__all__ = ["record_episode", "renderable"]


def _base(env):
    return env.base_env if isinstance(env, TransformedEnv) else env


def renderable(env) -> bool:
    """True if the env (or the env under its transforms) can draw frames (the dm-control tasks)."""
    from components.envs import DMControl

    return isinstance(_base(env), DMControl)


def record_episode(env, policy, path, *, max_steps: int = 1000, every: int = 2, size=(240, 320),
                   fps: int = 25, logger=None) -> pathlib.Path:
    """Play one episode of copy 0 of ``env`` with ``policy`` (deterministically) and save it as a GIF.

    Args:
        env: a batched env whose base is a :class:`~components.envs.DMControl` (transforms, e.g. an
            action discretizer, are fine); all copies step, copy 0 is filmed.
        policy: a TensorDict module writing ``action`` (run under ``ExplorationType.DETERMINISTIC``, so
            an ε-greedy actor acts greedily).
        path: the ``.gif`` file to write.
        max_steps: at most this many steps (the episode may end earlier).
        every: keep every ``every``-th frame (2: 1000 steps give a 40 s clip at 25 fps).
        size: ``(height, width)`` of the frames.
        fps: frames per second of the GIF.
        logger: a :class:`~components.io.loggers.RunLogger` to send the video to (under the file's
            stem, e.g. ``greedy_policy``). Default: the open run logger whose run folder holds ``path``
            (a run's own ``run.logger``), if any.

    Returns:
        the path written.

    Raises:
        ValueError: the env cannot render (only dm-control tasks draw themselves here).
    """
    from PIL import Image

    if not renderable(env):
        raise ValueError(f"cannot film {type(_base(env)).__name__}: videos need a dm-control task (e.g. cartpole-swingup)")
    if every < 1 or max_steps < 1 or fps < 1:
        raise ValueError(f"every, max_steps and fps must be >= 1, got {every}, {max_steps}, {fps}")
    path = pathlib.Path(path)
    base = _base(env)
    height, width = size
    frames = []
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        td = env.reset()
        for step in range(max_steps):
            if step % every == 0:
                frames.append(Image.fromarray(base.render(height=height, width=width, index=0)))
            td = env.step(policy(td))
            if bool(td["next", "done"].reshape(-1)[0]):
                break
            td = td["next"]
    path.parent.mkdir(parents=True, exist_ok=True)
    partial = path.with_name(path.name + ".partial")
    frames[0].save(partial, format="GIF", save_all=True, append_images=frames[1:], duration=int(1000 / fps), loop=0)
    os.replace(partial, path)
    logger = logger if logger is not None else logger_for(path)
    if logger is not None:
        logger.log_gif(path.stem, path, height=frames[0].height, width=frames[0].width)
    return path
