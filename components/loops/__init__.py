"""The loops that run an agent: online TD control, the fused tabular engine, evaluation, collection, episodic policy gradients, online actor-critic.

Every loop takes its parts (env, value network, actor, loss, optimizer) as arguments and returns what it
measured; none writes files: progress and metrics go to the objects the caller passes in (a run folder of
:mod:`components.io`, a progress bar, or nothing).

* :mod:`.online` -- :func:`run_online_control`: SARSA, Expected SARSA, Q-learning (n-step) and SARSA(λ)
  step by step on batched envs, with :class:`OnlineProgress` feeding a run folder.
* :mod:`.fused_control` -- :class:`FusedTabularControl`: one-step tabular TD control on a finite MDP,
  many runs at once, as one compiled step.
* :mod:`.tabular_control` -- :func:`build_tabular_control` (env, Q-table, ε-greedy actor, loss, optimizer
  from plain settings) and :func:`train_tabular_control` (either engine).
* :mod:`.evaluation` -- :func:`evaluate_policy`: greedy returns of complete episodes.
* :mod:`.collection` -- TorchRL collectors (single, multi-process, Ray) for the deep recipes.
* :mod:`.devices` -- :func:`resolve_device` (``--device``), :func:`acting_copy` and :func:`copy_weights_`: the
  learner on its device, a CPU copy of the policy acting in the envs.
* :mod:`.episodic` -- :func:`run_episodic_policy_gradient`: REINFORCE, one whole episode per run and one
  update per batch of episodes (:func:`play_episodes`).
* :mod:`.actor_critic` -- :func:`run_online_actor_critic`: one-step actor-critic (a loss and optimizers) or
  actor-critic with eligibility traces (an updater), step by step on batched envs.
* :mod:`.policy_agents` -- :func:`~.policy_agents.build_policy_agents`: env, policy and critic of a
  policy-gradient agent for a task (the short corridor's book features, softmax tables, MLPs, tile coding),
  and :func:`~.policy_agents.per_run_step_sizes` (several step sizes in one batch of runs).
* :mod:`.episodes` -- :class:`EpisodeStats` (returns and lengths of finished episodes per run).
* :mod:`.seeding` -- :func:`seed_everything`; :mod:`.threads` -- :func:`single_thread`, :func:`torch_threads`.
"""

# Before anything that imports tensordict: refuse the import order that segfaults (dm_control with EGL first).
from components._import_guard import check_import_order

check_import_order("components.loops")

from .episodes import FINAL_WINDOW, EpisodeCurveLog, EpisodeStats, final_returns
from .evaluation import GreedyMilestones, evaluate_policy
from .episodic import play_episodes, run_episodic_policy_gradient
from .actor_critic import run_online_actor_critic
from .fused_control import FusedTabularControl
from .online import OnlineProgress, ProgressSignal, last_episode_return, reset_finished, run_online_control
from .tabular_control import TabularControl, build_fused_control, build_tabular_control, train_tabular_control
from .seeding import global_random_states, restore_global_random_states, seed_everything
from .threads import single_thread, torch_threads
from .devices import ACTING_DEVICE, DEVICE_CHOICES, acting_copy, available_devices, copy_weights_, resolve_device

__all__ = [
    "EpisodeCurveLog",
    "EpisodeStats",
    "FINAL_WINDOW",
    "final_returns",
    "evaluate_policy",
    "GreedyMilestones",
    "play_episodes",
    "run_episodic_policy_gradient",
    "run_online_actor_critic",
    "FusedTabularControl",
    "OnlineProgress",
    "ProgressSignal",
    "last_episode_return",
    "reset_finished",
    "run_online_control",
    "global_random_states",
    "restore_global_random_states",
    "seed_everything",
    "single_thread",
    "torch_threads",
    "TabularControl",
    "build_fused_control",
    "build_tabular_control",
    "train_tabular_control",
    "ACTING_DEVICE",
    "DEVICE_CHOICES",
    "acting_copy",
    "available_devices",
    "copy_weights_",
    "resolve_device",
]
