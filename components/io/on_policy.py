"""The on-policy deep recipes (``ppo``, ``a2c``, ``trpo``): one template of flags, parts, loop, checkpoints and report.

The three methods share everything but the update (lecture 004, "actor-critic", "TRPO/PPO")::

    for each iteration:
        run π_old for T steps in each of N envs                 TorchRL Collector over one batched env
        Â ← GAE(γ, λ) with v̂ of π_old; target ← Â + v̂          GeneralizedAdvantages (once per batch)
        update the policy and the critic on the batch           the recipe's update:
                                                                  ppo:  epochs of clipped-surrogate mini-batches
                                                                  a2c:  one gradient step on the whole batch
                                                                  trpo: one natural-gradient step inside a KL ball,
                                                                        the critic by regression
        anneal the step size linearly towards 0 over --frames

What is shared, and written once here: :class:`OnPolicyConfig` (the flags of all three, CleanRL's defaults),
:func:`build_on_policy` (the batched training env with its observation normaliser, the tanh-Gaussian policy
and the critic as two tanh MLPs with orthogonal initialisation, Adam, the advantage estimator, the collector,
the evaluation env with a frozen copy of the normaliser) and :func:`run_on_policy` (the loop, greedy
evaluations, checkpoints and ``--resume``, Ctrl-C, the report). A recipe is its ``Config`` (its own flags
and defaults) and a ``make_update(config, parts)`` returning ``update(batch) -> (stats, gradient_steps)``.

**Truncation.** Every dm-control episode ends at its 1000-step time limit, which is not a terminal state: the
advantages bootstrap there from v̂ of the last observation (``--no-bootstrap-truncation`` treats the limit as
a termination, CleanRL's choice).

**Observation normalisation** is the kit's :class:`~components.envs.normalize.RunningObservationNorm`: one set
of statistics over all envs, the mean and variance of every observation so far, equally weighted, clipped to
±10, as CleanRL's ``NormalizeObservation`` (late in a run the statistics hardly move). Not TorchRL's
``VecNormV2``: with equal weights (``decay=1``) it returns NaN for an observation that has been constant (the
module of the transform says why), and a decaying average (``decay=0.99999``, about the last 10^5 steps) keeps
moving with the policy's state distribution: measured on cartpole-swingup, seed 0, PPO with it reached a greedy
691 at 666k env steps and then fell to 3 at 1M, its training returns from ~700 to ~210 within 40k steps, while
the angular velocity's normalising mean drifted to 5.0 (a spinning pole). The evaluation env plays with a
frozen copy of the training statistics; the checkpoint saves them.

**Checkpoints and resume** follow :mod:`components.io.checkpoint` (no replay: ``buffer=None``). A checkpoint is
written at the first batch ending with every env at an episode end after each ``--checkpoint-every`` env
steps, at the end and on Ctrl-C; resumed from one at episode ends with the same flags, the continued run is
the uninterrupted one, weight for weight (the step size anneals over ``--frames``: a run resumed with a
larger ``--frames`` continues on the stretched schedule).

**Devices** (``--device``, :mod:`components.loops.devices`). The learner -- the policy and the critic, Adam's
state, the advantage estimator (it runs the critic) and the losses -- is on ``config.torch_device()``; the
envs, their observation normalisers and the collector stay on the CPU, and the collector and the greedy
evaluations run an *acting copy* of the policy (:func:`~components.loops.devices.acting_copy`). Per
iteration, three things cross between the two: the collected batch goes to the device once, before the
advantages (:func:`train`); the update's logged statistics come back once (one host read in
:func:`~components.objectives.ppo.optimize_epochs`, a few more decisions in TRPO's line search); and after
the update the acting copy takes the learner's weights once (:func:`~components.loops.devices.copy_weights_`,
one copy per tensor). Nothing crosses per env step. On the CPU the acting copy is the learner's policy itself
and the batch does not move: a CPU run is the run it was before ``--device`` existed. Checkpoints hold the
learner's weights (loaded onto the CPU, then copied onto the learner's device); a resumed run may use another
``--device`` (it is a runtime flag) and refreshes the acting copy from what it loaded.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import pathlib
import time
from collections.abc import Callable
from typing import ClassVar

import torch
from torchrl.envs import TransformedEnv
from torchrl.envs.transforms import RewardScaling

from components.checks import check_discount, check_non_negative, check_positive, check_unit_interval
from components.envs import make_env, task_kind
from components.envs.normalize import RunningObservationNorm
from components.functional import spawn_seeds
from components.io.checkpoint import check_resume, copy_saved_metrics, load_training, save_training
from components.io.config import DeviceConfig, check_counts, parse_config
from components.io.plots import plot_greedy_and_training_returns
from components.io.rundir import RunDir, RunTerminated
from components.io.video import record_episode
from components.loops.collection import make_collector, sync_weights
from components.loops.devices import acting_copy, copy_weights_
from components.loops.evaluation import evaluate_policy
from components.loops.online import ProgressSignal
from components.loops.seeding import seed_everything
from components.loops.threads import torch_threads
from components.modules import MLPQ
from components.modules.policies import gaussian_policy
from components.objectives.ppo import GeneralizedAdvantages

__all__ = ["OnPolicyConfig", "OnPolicyParts", "build_on_policy", "run_on_policy", "orthogonal_init",
           "make_training_env", "BUDGET_FLAGS"]

BUDGET_FLAGS = ("frames", "eval_every", "eval_episodes", "checkpoint_every")
"""Config fields a resumed run may change (besides every recipe's runtime flags)."""


@dataclasses.dataclass
class OnPolicyConfig(DeviceConfig):
    """The flags the on-policy recipes share (each recipe adds its method's and may change the defaults), with
    ``--device`` (DeviceConfig: where the networks learn, ``auto`` by default)."""

    METHOD: ClassVar[str] = "on-policy actor-critic"
    """The method's name in titles and messages."""

    task: str = "cartpole-balance"
    """dm-control task (domain-task), e.g. cartpole-balance, cartpole-swingup, walker-walk."""

    frames: int = 20_000
    """Budget in env steps (control steps). The default is a first look (well under a minute); CleanRL's results
    are at 1M env steps."""

    num_envs: int = 8
    """Envs stepped side by side (one batched simulation)."""

    steps_per_env: int = 256
    """Steps of each env per iteration: a batch is --num-envs x --steps-per-env steps."""

    lr: float = 3e-4
    """Adam's step size."""

    anneal_lr: bool = True
    """Decay the step size linearly to 0 over --frames."""

    gamma: float = 0.99
    """Discount per agent step."""

    lmbda: float = 0.95
    """GAE's λ (1: n-step returns to the end of the batch)."""

    normalize_advantage: bool = True
    """Standardise the advantages (per mini-batch for PPO, per batch for TRPO)."""

    entropy_coeff: float = 0.0
    """Weight of the entropy bonus."""

    critic_coeff: float = 0.25
    """Weight of mean (v̂ − target)² in a joint loss (CleanRL's 0.5 · vf_coef 0.5)."""

    max_grad_norm: float = 0.5
    """Clip the gradient norm of each step to this."""

    hidden: tuple[int, ...] = (64, 64)
    """Hidden widths of the policy's and the critic's MLPs (tanh)."""

    std_init: float = 1.0
    """The Gaussian's initial σ (before the tanh), a learned state-independent parameter."""

    obs_norm: bool = True
    """Normalise observations by the running mean and variance over all envs and steps (RunningObservationNorm)."""

    reward_scale: float = 1.0
    """Multiply the rewards the learner sees by this (TorchRL's RewardScaling; returns are reported unscaled)."""

    bootstrap_truncation: bool = True
    """A time-limit step bootstraps from v̂ of its last observation; --no-bootstrap-truncation treats it as a
    termination (CleanRL's choice)."""

    action_repeat: int = 1
    """Control steps per agent step (CleanRL: 1)."""

    max_steps: int | None = None
    """Episode time limit in agent steps (default: the task's, 1000 control steps)."""

    eval_every: int = 10_000
    """Env steps between greedy (mean-action) evaluations."""

    eval_episodes: int = 2
    """Greedy episodes per evaluation (side by side)."""

    checkpoint_every: int = 100_000
    """Env steps between checkpoints (each at the next batch that ends at every env's episode end)."""

    threads: int = 1
    """torch threads of the learner."""

    resume: pathlib.Path | None = None
    """Continue the run in this folder from its checkpoint/ (the budget is --frames in total; flags that define the
    experiment must be the same)."""

    video: bool = False
    """Film one greedy episode at the end (greedy_policy.gif)."""

    def __post_init__(self):
        super().__post_init__()
        if task_kind(self.task) != "dm_control":
            raise ValueError(f"--task {self.task!r}: the on-policy deep recipes run on dm-control tasks (continuous "
                             f"actions), e.g. cartpole-balance; for CartPole-v1 use actor_critic or reinforce")
        check_counts(("--frames", self.frames), ("--num-envs", self.num_envs), ("--steps-per-env", self.steps_per_env),
                     ("--action-repeat", self.action_repeat), ("--max-steps", self.max_steps),
                     ("--eval-every", self.eval_every), ("--eval-episodes", self.eval_episodes),
                     ("--checkpoint-every", self.checkpoint_every), ("--threads", self.threads),
                     *(("--hidden", h) for h in self.hidden))
        check_positive(self.lr, "--lr")
        check_discount(self.gamma, "--gamma")
        check_unit_interval(self.lmbda, "--lmbda")
        check_non_negative(self.entropy_coeff, "--entropy-coeff")
        check_non_negative(self.critic_coeff, "--critic-coeff")
        check_positive(self.max_grad_norm, "--max-grad-norm")
        check_positive(self.std_init, "--std-init")
        check_positive(self.reward_scale, "--reward-scale")
        if self.resume is not None and not self.resume.is_dir():
            raise ValueError(f"--resume {str(self.resume)!r} is not a folder: give the folder of an earlier run")

    @property
    def batch_steps(self) -> int:
        """Agent steps per iteration."""
        return self.num_envs * self.steps_per_env


def make_training_env(task: str, num_envs: int, action_repeat: int, max_steps: int | None, obs_norm: bool,
                      seed: int, reward_scale: float = 1.0):
    """``num_envs`` copies of the task as one batched env, behind a fresh observation normaliser (--obs-norm)
    and a reward scaling (--reward-scale; the env's ``episode_reward`` stays the unscaled return)."""
    env = make_env(task, batch_size=[num_envs], seed=seed, max_steps=max_steps,
                   **({"action_repeat": action_repeat} if action_repeat != 1 else {}))
    if obs_norm:  # one set of statistics for all envs, every observation weighed equally
        env = TransformedEnv(env, RunningObservationNorm(env.observation_spec["observation"].shape[-1]))
    if reward_scale != 1.0:
        env = TransformedEnv(env, RewardScaling(loc=0.0, scale=reward_scale, in_keys=["reward"]))
    return env


def orthogonal_init(network: torch.nn.Module, last_gain: float) -> None:
    """Orthogonal weights, zero biases: gain √2 in the hidden layers, ``last_gain`` in the output layer (CleanRL's
    ``layer_init``: 0.01 for the policy's mean, 1 for the critic)."""
    layers = [m for m in network.modules() if isinstance(m, torch.nn.Linear)]
    for k, layer in enumerate(layers):
        torch.nn.init.orthogonal_(layer.weight, gain=last_gain if k == len(layers) - 1 else math.sqrt(2))
        torch.nn.init.zeros_(layer.bias)


@dataclasses.dataclass
class OnPolicyParts:
    """What :func:`run_on_policy` runs: the policy and the critic, Adam (over both, or the critic only), the
    advantage estimator, the collector, the evaluation envs, the training env's normaliser and the evaluation's
    frozen one (or None), the generator of the mini-batch shuffles, the learner's device and the acting copy of
    the policy.

    ``actor``, ``critic``, the optimizer's state and ``advantages`` (its critic) are on ``device``; the envs,
    the normalisers, the shuffle generator (so a run draws the same mini-batches on every device) and
    ``acting`` (what the collector and the evaluations run) on the CPU. ``acting`` is ``actor`` itself when
    ``device`` is the CPU, else a CPU copy that :meth:`sync_acting` refreshes."""

    actor: torch.nn.Module
    critic: torch.nn.Module
    optimizer: torch.optim.Optimizer
    advantages: GeneralizedAdvantages
    collector: object
    eval_env: object
    train_norm: RunningObservationNorm | None
    eval_norm: RunningObservationNorm | None
    shuffle: torch.Generator
    device: torch.device
    acting: torch.nn.Module

    def networks(self) -> torch.nn.ModuleDict:
        """The trained weights (the learner's, on ``device``) as one module (the checkpoint's ``loss`` entry)."""
        return torch.nn.ModuleDict({"actor": self.actor, "critic": self.critic})

    def sync_acting(self) -> None:
        """Copy the learner's policy into the acting copy (one device-to-host copy per tensor; nothing on the
        CPU, where they are one module). Under ``no_grad``: the copy writes into leaf parameters that require
        gradients, which autograd refuses otherwise."""
        with torch.no_grad():
            copy_weights_(self.actor, self.acting)


def build_on_policy(config: OnPolicyConfig, *, optimize_actor: bool = True) -> OnPolicyParts:
    """The parts of ``config``; ``optimize_actor=False`` gives Adam the critic's parameters only (TRPO steps the
    policy itself).

    The networks are initialised on the CPU (the same weights for a seed on every device), then moved to
    ``config.torch_device()``; Adam and the advantage estimator are built on the moved networks, and the
    collector on the acting copy (see :class:`OnPolicyParts`)."""
    device = config.torch_device()
    make_agent_env = functools.partial(make_training_env, config.task, config.num_envs, config.action_repeat,
                                       config.max_steps, config.obs_norm, reward_scale=config.reward_scale)
    env = make_agent_env(config.seed)
    observation_dim = env.observation_spec["observation"].shape[-1]
    space = env.action_spec.space
    low, high = space.low.reshape(-1, space.low.shape[-1])[0], space.high.reshape(-1, space.high.shape[-1])[0]
    actor = gaussian_policy(observation_dim, low.numel(), network="mlp", hidden=config.hidden, std="parameter",
                            std_init=config.std_init, low=low, high=high)
    orthogonal_init(actor.module[0].mean, last_gain=0.01)
    critic = MLPQ(observation_dim, 1, config.hidden, activation="tanh", action_value_key="state_value")
    orthogonal_init(critic, last_gain=1.0)
    actor, critic = actor.to(device), critic.to(device)
    acting = acting_copy(actor, device)
    trained = [*actor.parameters(), *critic.parameters()] if optimize_actor else list(critic.parameters())
    optimizer = torch.optim.Adam(trained, lr=config.lr, eps=1e-5)
    advantages = GeneralizedAdvantages(critic, gamma=config.gamma, lmbda=config.lmbda,
                                       bootstrap_truncation=config.bootstrap_truncation)
    collector = make_collector("single", lambda seed: env, acting, frames_per_batch=config.batch_steps,
                               seed=config.seed)
    eval_env = make_training_env(config.task, config.eval_episodes, config.action_repeat, config.max_steps,
                                 config.obs_norm, config.seed + 1)
    train_norm = _normaliser(env) if config.obs_norm else None
    eval_norm = _normaliser(eval_env) if config.obs_norm else None
    shuffle = torch.Generator().manual_seed(spawn_seeds(config.seed, 1, stream="minibatches")[0])
    return OnPolicyParts(actor, critic, optimizer, advantages, collector, eval_env, train_norm, eval_norm, shuffle,
                         device, acting)


def _normaliser(env) -> RunningObservationNorm:
    """The normaliser of a :func:`make_training_env` env (TorchRL composes a reward scaling after it into one
    ``Compose``)."""
    transforms = getattr(env.transform, "transforms", [env.transform])
    return next(t for t in transforms if isinstance(t, RunningObservationNorm))


def new_state() -> dict:
    """The training loop's state at the start of a run (what a checkpoint saves)."""
    return dict(agent_steps=0, iterations=0, updates=0, episodes=0, next_eval=0, next_checkpoint=None,
                history=[], evals=[], wall_s_before=0.0, metrics_rows=0, collect_s=0.0, update_s=0.0)


def resume(checkpoint, parts: OnPolicyParts, run: RunDir) -> dict:
    """Load ``checkpoint`` into the parts (the normaliser's statistics and the shuffle generator included) and
    copy the saved run's metrics rows; returns the loop's state.

    The weights load into the learner (onto its device, whatever device saved them), then the acting copy
    takes them.

    The normaliser is loaded first and frozen while the collector resets the env: the saved statistics already
    count that reset's observation (the step that ended the episode reset it), so the first observation is
    normalised exactly as in the uninterrupted run, and is not counted twice."""
    extra = checkpoint.payload["extra"]
    if parts.train_norm is not None:
        parts.train_norm.load_state_dict(extra["obs_norm"])
        parts.train_norm.freeze()
    state = load_training(checkpoint, loss=parts.networks(), actor=parts.actor, optimizer=parts.optimizer,
                          buffer=None, collector=parts.collector)
    parts.sync_acting()
    if parts.train_norm is not None:
        parts.train_norm.unfreeze()
    parts.shuffle.set_state(extra["shuffle"])
    state["wall_s_before"] = state["wall_s"]
    copy_saved_metrics(checkpoint, run, state["metrics_rows"])
    return state


Update = Callable[[object], tuple[dict, int]]
"""``update(batch) -> (stats, gradient_steps)``: one iteration's learning on a batch holding its advantages."""


def train(config: OnPolicyConfig, run: RunDir, parts: OnPolicyParts, update: Update, state: dict) -> dict:
    """Collect a batch, estimate the advantages, update, anneal, evaluate and save, until --frames.

    Per iteration: the episode ends and returns are read from the CPU batch; the batch moves to the learner's
    device once, before the advantages and the update; after the update the acting copy takes the new
    weights (:meth:`OnPolicyParts.sync_acting`). The evaluations run the acting copy."""
    total_agent_steps = math.ceil(config.frames / config.action_repeat)
    if state["next_checkpoint"] is None:
        state["next_checkpoint"] = config.checkpoint_every

    def log(**row):
        run.log(**row)
        state["metrics_rows"] += 1

    def save(reason: str):
        state["wall_s"] = state["wall_s_before"] + run.wall_time_s
        extra = {"shuffle": parts.shuffle.get_state()}
        if parts.train_norm is not None:
            extra["obs_norm"] = parts.train_norm.state_dict()
        save_training(run, state=state, loss=parts.networks(), actor=parts.actor, optimizer=parts.optimizer,
                      buffer=None, collector=parts.collector, reason=reason, extra=extra)

    def evaluate():
        env_steps = state["agent_steps"] * config.action_repeat
        if parts.eval_norm is not None:  # the training statistics, frozen while the evaluation plays
            parts.eval_norm.load_state_dict(parts.train_norm.state_dict())
            parts.eval_norm.freeze()
        parts.eval_env.set_seed(config.seed + 1 + len(state["evals"]))
        greedy = evaluate_policy(parts.eval_env, parts.acting, max_steps=100_000).mean().item()
        state["evals"].append((env_steps, greedy))
        log(env_steps=env_steps, eval_return=greedy)
        state["next_eval"] = env_steps + config.eval_every

    bar = run.progress(total=config.frames, desc="env steps", unit="step")
    bar.update(state["agent_steps"] * config.action_repeat)
    signal = ProgressSignal(bar)
    run.results.update(progress(config, state))
    try:
        if not state["evals"]:
            evaluate()
        started = time.perf_counter()
        for batch in parts.collector:  # [num_envs, steps_per_env], on the CPU
            collected = time.perf_counter()
            state["collect_s"] += collected - started
            state["agent_steps"] += batch.numel()
            env_steps = state["agent_steps"] * config.action_repeat
            done = batch["next", "done"].squeeze(-1)
            finished = batch["next", "episode_reward"].squeeze(-1)[done].tolist()
            for ret in finished:
                state["episodes"] += 1
                state["history"].append((env_steps, ret))
            if config.anneal_lr:  # CleanRL: lr · (1 − fraction of the budget done before this batch)
                fraction = (state["agent_steps"] - batch.numel()) / total_agent_steps
                for group in parts.optimizer.param_groups:
                    group["lr"] = config.lr * max(0.0, 1.0 - fraction)
            batch = batch.to(parts.device)  # the one transfer of the batch (on the CPU: no copy, the same tensors)
            parts.advantages(batch)
            stats, steps = update(batch)
            parts.sync_acting()
            sync_weights(parts.collector)
            state["update_s"] += time.perf_counter() - collected
            state["iterations"] += 1
            state["updates"] += steps
            log(env_steps=env_steps, iteration=state["iterations"],
                train_return=sum(finished) / len(finished) if finished else float("nan"),
                lr=parts.optimizer.param_groups[0]["lr"], **stats)
            run.results.update(progress(config, state))
            bar.update(batch.numel() * config.action_repeat)
            signal.show(lambda: {"return": state["history"][-1][1] if state["history"] else None})
            over = env_steps >= config.frames
            if env_steps >= state["next_eval"] or over:
                evaluate()
            if over:
                break
            if env_steps >= state["next_checkpoint"] and bool(done[:, -1].all()):
                save("periodic")
                state["next_checkpoint"] += config.checkpoint_every
            started = time.perf_counter()
        save("finished")
    except KeyboardInterrupt as stop:
        save("interrupted")
        how = "terminated (SIGTERM)" if isinstance(stop, RunTerminated) else "interrupted"
        print(f"\n{how}: checkpoint saved in {run.path}; continue with --resume {run.path}")
        raise
    bar.close()
    return state


def progress(config: OnPolicyConfig, state: dict) -> dict:
    """The counts of the training ``state`` that go into the summary, and where the time went: ``collect_s``
    (stepping the envs with the policy) and ``update_s`` (advantages and the update), whole run."""
    return dict(env_steps=state["agent_steps"] * config.action_repeat, agent_steps=state["agent_steps"],
                iterations=state["iterations"], updates=state["updates"], episodes=state["episodes"],
                collect_s=round(state.get("collect_s", 0.0), 2), update_s=round(state.get("update_s", 0.0), 2))


def report(config: OnPolicyConfig, run: RunDir, parts: OnPolicyParts, state: dict) -> dict:
    """The greedy evaluations and the training episodes' returns against env steps, the video, the summary numbers."""
    run.save_figure(plot_greedy_and_training_returns(state["evals"], state["history"], f"{config.METHOD}: {config.task}",
                                                     greedy_label="greedy (mean action)",
                                                     training_label="training episodes (sampled actions)"),
                    "returns.png")
    if config.video:
        print(f"video: {record_episode(parts.eval_env, parts.acting, run.path / 'greedy_policy.gif', max_steps=1000)}")
    final = state["evals"][-1][1]
    print(f"greedy return {final:.1f} after {state['agent_steps'] * config.action_repeat} env steps "
          f"({state['iterations']} iterations, {state['updates']} gradient steps; outputs in {run.path})")
    return dict(greedy_return=final, evaluations=[list(e) for e in state["evals"]],
                final_train_return=state["history"][-1][1] if state["history"] else float("nan"))


def run_on_policy(recipe: str, config_class: type[OnPolicyConfig], argv: list[str] | None,
                  make_update: Callable[[OnPolicyConfig, OnPolicyParts], Update], *,
                  optimize_actor: bool = True) -> dict:
    """A recipe's ``main``: parse ``argv``, check ``--resume``'s checkpoint before making a run folder, build the
    parts, resume or start, train until ``--frames``, report; returns the summary.

    Args:
        recipe: the recipe's name (the run folder's ``runs/<recipe>/``).
        config_class: the recipe's ``Config``.
        argv: the command-line arguments (default ``sys.argv[1:]``).
        make_update: ``make_update(config, parts)`` returns the iteration's ``update(batch)``.
        optimize_actor: Adam trains the actor too (``False``: TRPO).
    """
    config = parse_config(config_class, argv)
    seed_everything(config.seed)
    checkpoint, reached = check_resume(config, recipe, may_differ=BUDGET_FLAGS,
                                       env_steps_per_agent_step=config.action_repeat)
    if reached is not None:
        return reached
    with torch_threads(config.threads):
        with RunDir.create(recipe, config) as run:
            parts = build_on_policy(config, optimize_actor=optimize_actor)
            try:
                state = resume(checkpoint, parts, run) if checkpoint is not None else new_state()
                train(config, run, parts, make_update(config, parts), state)
            finally:
                parts.collector.shutdown()
            return run.write_summary(**progress(config, state), **report(config, run, parts, state))
