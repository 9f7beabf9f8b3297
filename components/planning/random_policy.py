"""A prediction experiment's task: the batched env, a uniformly random policy and that policy's exact values.

The prediction recipes (Monte-Carlo and TD prediction, S&B Examples 6.2, 7.1, 12.x) learn the values of the
random policy on a random walk and measure the error against the exact values from
:func:`~components.planning.policy_evaluation` on the task's model.
"""

from __future__ import annotations

import torch

from components.envs import make_env

from .dp import policy_evaluation

__all__ = ["random_policy_task"]


def random_policy_task(task: str, runs: int, *, seed: int = 0, gamma: float | None = None):
    """The env of ``runs`` batched copies of ``task``, its discount (``gamma``, or the model's when None), a
    uniformly random behaviour policy (TorchRL's ``RandomPolicy``) and that policy's exact values ``[S]``.
    Returns ``(env, gamma, policy, true_values)``."""
    from torchrl.envs.utils import RandomPolicy

    env = make_env(task, batch_size=[runs], seed=seed)
    model, S, A = env.model, env.n_states, env.n_actions
    gamma = model.gamma if gamma is None else gamma
    policy = RandomPolicy(env.action_spec)  # uniform over the actions (the only one on the random walks)
    true_values = policy_evaluation(model, torch.full((S, A), 1.0 / A, dtype=torch.float64), gamma=gamma).values
    return env, gamma, policy, true_values
