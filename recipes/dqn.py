"""Deep Q-learning (DQN, double DQN, n-step, Retrace; joint or DecQN-decoupled heads) with replay on dm-control.

Lecture notes 001 and 004 ("Deep Q-learning"), with the refinements that make it work on continuous
control from states (DecQN, Seyde et al. 2023: per-dimension heads over bang-off-bang bins, double Q,
3-step returns, prioritized replay)::

    initialise replay memory D, network Q(·; w), target weights w⁻ ← w
    for each step:
        a ← ε-greedy(Q(s, ·; w))                          EpsilonGreedyActor (per action dimension if decoupled)
        store (s, a, r, s') in D                          make_replay_buffer(...).extend(batch)
        sample slices of D, starting at i w.p. ∝ p_i^α    sample_slices / buffer.sample (prioritized)
        y ← r + … + γ^n Q(s_{t+n}, argmax_a Q(s_{t+n}, a; w); w⁻)     DeepQLoss (double DQN, n-step or Retrace)
        w ← w − η ∇_w ℓ(y − Q(s, a; w))                   Adam on the Huber loss
        w⁻ ← (1 − τ) w⁻ + τ w                             FusedSoftUpdate (TorchRL's SoftUpdate, one fused lerp)
        p_i ← |y − Q(s, a; w)| for the sampled steps      buffer.update_tensordict_priority

Steps are collected by TorchRL's ``Collector`` in batches of ``--frames-per-batch`` agent steps; every
``--eval-every`` env steps the greedy policy plays ``--eval-episodes`` episodes. A checkpoint (networks,
optimizer, ε schedule, replay buffer, random generators; ``checkpoint/`` in the run folder, loaded as
data only: components/io/checkpoint.py) is written at the first episode end after every
``--checkpoint-every`` env steps, at the end, and on Ctrl-C. ``--resume <folder>`` continues a run from
its checkpoint into a new folder that holds the whole run (metrics.csv starts with the saved run's rows
up to the checkpoint); when that checkpoint was written at an episode end the continued run is the same
as an uninterrupted one. Resume refuses flags that define another experiment (all but the budget and
runtime flags: ``--frames``, ``--eval-every``, ``--eval-episodes``, ``--checkpoint-every``, ``--out``,
``--progress``, ``--threads``, ``--video``, ``--ray-address``, ``--device``), and a ``--frames`` already reached
says so and exits without training. ``--device`` (default auto: a GPU if torch sees one) places the network, its
target copy and Adam; the envs step on the CPU with a CPU copy of the network, refreshed after each batch's
gradient steps, and each sampled mini-batch moves to the device once (docs/install.rst, "Training on a GPU").
Gradient steps start once ``--learning-starts`` agent steps and at least one
batch (``--batch-size`` steps) are stored. A NaN or infinity in the loss or the TD errors stops the run with the
step and the key (the last good checkpoint stays). Env steps are simulator control steps (an action
repeated k times counts k)::

    python -m recipes dqn                                           # cartpole-balance, a first look (2.5k env steps)
    python -m recipes dqn --preset balance                          # 100k env steps: it balances
    python -m recipes dqn --preset benchmark                        # cartpole-swingup, 500k env steps
    python -m recipes dqn --head joint --n-steps 1 --no-double      # the lecture's DQN
    python -m recipes dqn --correction retrace --slice-len 8
    python -m recipes dqn --no-prioritized                          # uniform replay
    python -m recipes dqn --device cuda                             # learn on the GPU, act on the CPU
    python -m recipes dqn --resume runs/dqn/cartpole-balance-seed0 --frames 100000
"""

from __future__ import annotations

import contextlib
import dataclasses
from typing import ClassVar
import functools
import pathlib
import time

import torch
from tensordict.nn import TensorDictSequential
from torch.profiler import record_function
from torchrl.envs import TransformedEnv

from components.data import complete_returns_mask, make_replay_buffer, sample_batch
from components.data.replay import TRAJECTORY_KEY
from components.envs import task_kind
from components.envs.discretize import FactorizedActionDiscretizer
from components.functional import spawn_seeds
from components.modules import DecoupledQ, EpsilonGreedyActor, LinearSchedule, MLPQ
from components.objectives import CORRECTIONS, DeepQLoss
from components.objectives.target_updates import FusedSoftUpdate
from components.io import DeviceConfig, Preset, RunDir, RunTerminated, check_counts, parse_config
from components.io.plots import plot_greedy_and_training_returns
from components.checks import check_finite
from components.loops import acting_copy, copy_weights_, seed_everything
from components.envs.wrappers import make_discrete_action_env, n_actions_of
from components.loops.collection import COLLECTORS, flat_batch, make_collector, sync_weights
from components.loops.evaluation import evaluate_policy
from components.loops.online import ProgressSignal
from components.loops.threads import torch_threads
from components.io.checkpoint import check_resume, copy_saved_metrics, load_training, save_training
from components.io.video import record_episode


@dataclasses.dataclass
class Config(DeviceConfig):
    """Deep Q-learning with experience replay and a target network, on a dm-control or gymnasium task."""

    task: str = "cartpole-balance"
    """dm-control task (domain-task) or gymnasium classic-control id."""

    PRESETS: ClassVar[dict[str, Preset]] = {
        "balance": Preset(("--task", "cartpole-balance", "--frames", "100000", "--eval-every", "10000",
                           "--eval-episodes", "10"),
                          "learns to balance: greedy return about 976 at 100k env steps"),
        "benchmark": Preset(("--task", "cartpole-swingup", "--frames", "500000", "--eval-every", "10000",
                             "--eval-episodes", "10"),
                            "the docs' DQN result on cartpole-swingup, 500k env steps (849 in docs/deep_q.rst)"),
    }

    frames: int = 2500
    """Budget in env steps (control steps: with --action-repeat k one agent step is k env steps). The
    default is a first look (the loop, the evaluations and the outputs in under a minute); learning takes
    --preset balance (100k env steps) or --preset benchmark (500k)."""

    head: str = "decoupled"
    """decoupled (one head per action dimension, Q = mean of the heads: DecQN) or joint (one output per
    combination of bins)."""

    action_bins: int = 3
    """Bins per action dimension, the bounds included (3: bang-off-bang {−1, 0, +1})."""

    action_repeat: int | None = None
    """Control steps per agent step (the action is repeated, the rewards summed). Default: 2 on dm-control
    tasks (DecQN's choice from states), 1 on gymnasium tasks (which take no other value)."""

    hidden: tuple[int, ...] = (256, 256)
    """Widths of the MLP's hidden layers."""

    dueling: bool = False
    """Dueling streams Q = V + A − mean A (Wang et al. 2016)."""

    double: bool = True
    """Double DQN: the online network picks the bootstrap action, the target network evaluates it."""

    n_steps: int = 3
    """n of the n-step return (1: one-step DQN). Ignored with --correction."""

    correction: str | None = None
    """Off-policy λ-return instead of n-step: retrace, q_lambda, tree_backup or is (over --slice-len steps)."""

    lmbda: float = 0.95
    """λ of --correction."""

    slice_len: int | None = None
    """Length of the sampled slices. Default: 2n − 1 for n-step (n steps get a complete n-step return),
    8 with --correction, none (single transitions) for n = 1."""

    gamma: float = 0.99
    """Discount per agent step."""

    buffer_size: int = 1_000_000
    """Replay capacity in agent steps."""

    storage: str = "memory"
    """Replay storage: memory or memmap (files in the run folder)."""

    replay_on_device: bool = False
    """Keep the replay memory on --device (memory storage; it must fit there) instead of the CPU, whose sampled
    batch moves to the device once per gradient step."""

    prioritized: bool = True
    """Proportional prioritized replay (Schaul et al. 2016), as DecQN; --no-prioritized samples uniformly.
    On the five benchmark tasks it met the target on four where uniform replay met it on three
    (docs/deep_q.rst)."""

    priority_alpha: float = 0.6
    """Prioritized replay: how much priorities count (0 = uniform)."""

    priority_beta: float = 0.4
    """Prioritized replay: importance-weight correction (1 = full)."""

    batch_size: int = 256
    """Agent steps per gradient step (slices × slice length)."""

    lr: float = 3e-4
    """Adam step size."""

    tau: float = 0.005
    """Target network: w⁻ ← (1 − τ) w⁻ + τ w after every gradient step."""

    loss_function: str = "smooth_l1"
    """smooth_l1 (Huber: DQN's error clipping) or l2."""

    max_grad_norm: float = 10.0
    """Clip the gradient norm to this (inf: no clipping)."""

    epsilon_start: float = 1.0
    """ε at the start (linear decay to --epsilon-end)."""

    epsilon_end: float = 0.05
    """ε after --epsilon-decay-steps."""

    epsilon_decay_steps: int = 10_000
    """Env steps over which ε decays linearly (a number of steps, not a fraction of --frames, so that a
    run resumed with a larger budget keeps its schedule)."""

    learning_starts: int = 1000
    """Agent steps collected before the first gradient step."""

    updates_per_step: float = 1.0
    """Gradient steps per agent step (replay ratio)."""

    frames_per_batch: int = 50
    """Agent steps per collector batch."""

    eval_every: int = 10_000
    """Env steps between greedy evaluations."""

    eval_episodes: int = 2
    """Greedy episodes per evaluation (played side by side)."""

    checkpoint_every: int = 50_000
    """Env steps between checkpoints (each at the next episode end)."""

    collector: str = "single"
    """single (steps in this process: exactly reproducible and resumable), multi (--workers processes on
    this machine) or ray (--workers Ray actors, local or on the cluster at --ray-address)."""

    workers: int = 2
    """Worker processes or Ray actors of --collector multi / ray (worker i's env has seed + i)."""

    ray_address: str | None = None
    """--collector ray: address of a running Ray cluster (default: start a local Ray instance)."""

    threads: int = 1
    """torch threads of the learner (1 is faster on a 2-core machine: docs/benchmarks.rst, "Threads")."""

    resume: pathlib.Path | None = None
    """Continue the run in this folder from its checkpoint/ (the budget is --frames in total; flags that define the experiment must be the same)."""

    video: bool = False
    """dm-control: film one greedy episode at the end (greedy_policy.gif)."""

    def __post_init__(self):
        from components.checks import check_count, check_positive, check_unit_interval

        super().__post_init__()
        kind = task_kind(self.task)
        if kind not in ("dm_control", "gym"):
            raise ValueError(f"--task {self.task!r}: dqn runs on dm-control and gymnasium tasks; on finite MDPs "
                             f"use q_learning (a table is the network's tabular special case)")
        if self.action_repeat is None:
            self.action_repeat = 2 if kind == "dm_control" else 1
        check_counts(("--frames", self.frames), ("--action-bins", self.action_bins), ("--action-repeat", self.action_repeat),
                     ("--n-steps", self.n_steps), ("--buffer-size", self.buffer_size), ("--batch-size", self.batch_size),
                     ("--frames-per-batch", self.frames_per_batch), ("--eval-every", self.eval_every),
                     ("--eval-episodes", self.eval_episodes), ("--checkpoint-every", self.checkpoint_every),
                     ("--epsilon-decay-steps", self.epsilon_decay_steps),
                     ("--slice-len", self.slice_len))
        check_counts(("--learning-starts", self.learning_starts), minimum=0)
        if self.head not in ("decoupled", "joint"):
            raise ValueError(f"--head must be decoupled or joint, got {self.head!r}")
        if self.correction is not None and self.correction not in CORRECTIONS:
            raise ValueError(f"--correction must be one of {', '.join(CORRECTIONS)} (or unset for n-step "
                             f"returns), got {self.correction!r}")
        if self.loss_function not in ("smooth_l1", "l2"):
            raise ValueError(f"--loss-function must be smooth_l1 or l2, got {self.loss_function!r}")
        if self.collector not in COLLECTORS:
            raise ValueError(f"--collector must be one of {', '.join(COLLECTORS)}, got {self.collector!r}")
        check_counts(("--workers", self.workers), ("--threads", self.threads))
        if self.storage not in ("memory", "memmap"):
            raise ValueError(f"--storage must be memory or memmap, got {self.storage!r}")
        if self.replay_on_device and self.storage == "memmap":
            raise ValueError("--replay-on-device needs --storage memory (memory-mapped files stay on the CPU)")
        if self.action_repeat != 1 and kind != "dm_control":
            raise ValueError(f"--action-repeat applies to dm-control tasks; {self.task!r} is not one")
        for name in ("gamma", "lmbda", "epsilon_start", "epsilon_end", "tau", "priority_alpha", "priority_beta"):
            check_unit_interval(getattr(self, name), f"--{name.replace('_', '-')}")  # (the replay's own range)
        check_positive(self.lr, "--lr")
        check_positive(self.updates_per_step, "--updates-per-step")
        check_positive(self.max_grad_norm, "--max-grad-norm", allow_inf=True)  # inf: no clipping
        for width in self.hidden:
            check_count(width, "--hidden (each width)")
        if self.slice_len is None:
            self.slice_len = 8 if self.correction else (2 * self.n_steps - 1 if self.n_steps > 1 else None)
        if self.slice_len is not None and self.batch_size % self.slice_len:
            self.batch_size -= self.batch_size % self.slice_len  # whole slices
        check_counts(("--batch-size (whole slices of --slice-len)", self.batch_size))
        if self.buffer_size < self.batch_size:
            raise ValueError(f"--buffer-size must be at least --batch-size ({self.batch_size}), got {self.buffer_size}")
        if self.video and kind != "dm_control":
            raise ValueError(f"--video needs a dm-control task; {self.task!r} does not render")
        if self.resume is not None and not self.resume.is_dir():
            raise ValueError(f"--resume {str(self.resume)!r} is not a folder: give the folder of an earlier run "
                             "(it holds checkpoint/)")


def make_training_env(task: str, action_repeat: int, head: str, action_bins: int, seed: int):
    """The env the agent acts in: the task with its action repeat, behind the action discretizer of ``head``
    (per dimension for decoupled, all combinations for joint; discrete tasks keep their own actions).
    A module-level function, so that worker processes can build it (``--collector multi`` / ``ray``)."""
    return make_discrete_action_env(task, seed=seed, action_repeat=action_repeat, action_bins=action_bins,
                                    factorized=head == "decoupled")


def build_agent(config: Config, seed: int):
    """The env factory, the Q-network, the ε-greedy policy and the loss (what a custom agent would assemble):
    ``(make_agent_env, env, network, policy, loss)``, ``env`` one copy (for the specs), ``policy`` the network's
    acting copy followed by the actor. ``network`` and ``loss`` (with its target network) live on ``--device``;
    the policy acts in the CPU envs with a CPU copy of the network (the network itself on the CPU:
    :func:`~components.loops.acting_copy`), refreshed after each batch's gradient steps."""
    make_agent_env = functools.partial(make_training_env, config.task, config.action_repeat, config.head,
                                       config.action_bins)
    env = make_agent_env(seed)  # for the specs
    observation_dim = env.observation_spec["observation"].shape[-1]
    if isinstance(env, TransformedEnv) and isinstance(env.transform, FactorizedActionDiscretizer):
        n_actions = config.action_bins
        network = DecoupledQ(observation_dim, env.action_spec.shape[-1], n_actions, config.hidden,
                             dueling=config.dueling)
    else:
        n_actions = n_actions_of(env)
        network = MLPQ(observation_dim, n_actions, config.hidden, dueling=config.dueling)
    device = config.torch_device()
    network = network.to(device)  # before the loss copies it into its online and target parameters
    decay = max(1, config.epsilon_decay_steps // config.action_repeat)  # the schedule counts agent steps
    # One process: a seeded generator of the actor's own (saved in checkpoints), on a named stream so that
    # it never runs in step with the replay sampler's or torch's global one. Workers hold copies of the
    # actor; they draw from their own torch generators, which the collector seeds apart.
    generator = (torch.Generator().manual_seed(spawn_seeds(seed, 1, stream="actor")[0])
                 if config.collector == "single" else None)
    actor = EpsilonGreedyActor(n_actions, LinearSchedule(config.epsilon_start, config.epsilon_end, decay),
                               generator=generator)
    loss = DeepQLoss(network, gamma=config.gamma, n_steps=1 if config.correction else config.n_steps,
                     correction=config.correction, lmbda=config.lmbda, double=config.double,
                     loss_function=config.loss_function)
    return make_agent_env, env, network, TensorDictSequential(acting_copy(network, device), actor), loss


def build_replay(config: Config, scratch_dir: pathlib.Path | None = None, cache_boundaries: bool = True):
    """The replay memory of ``config`` (uniform or prioritized; transitions or slices), its sampler on a
    generator of its own (the ``"replay"`` stream of the seed). ``cache_boundaries``: see
    :func:`~components.data.make_replay_buffer` (``False`` only to measure what the cache saves)."""
    return make_replay_buffer(config.buffer_size, config.batch_size, slice_len=config.slice_len,
                              prioritized=config.prioritized, alpha=config.priority_alpha, beta=config.priority_beta,
                              storage=config.storage, scratch_dir=scratch_dir, cache_boundaries=cache_boundaries,
                              device=config.torch_device() if config.replay_on_device else "cpu",
                              generator=torch.Generator().manual_seed(spawn_seeds(config.seed, 1, stream="replay")[0]))


def make_optimizer(loss: DeepQLoss, lr: float) -> torch.optim.Adam:
    """Adam over the loss's trainable weights, in PyTorch's default (single-tensor) implementation on the CPU.

    PyTorch's fused kernel (``fused=True``) ran the Adam step 3.5x faster for the 256-256 MLP, and its
    weights differ from these only by float rounding at first (3e-8 after 50 steps), but at the zoo settings
    on CartPole-v1 (benchmarks/dqn_vs_sb3.py's flags, 50k env steps) it reached a greedy 500 on 2 of 8 seeds
    where this one did on 6 of 6 (docs/benchmarks.rst, "The DQN gradient step"). Until the cause is known the
    recipe keeps the implementation its results were measured with."""
    return torch.optim.Adam(loss.parameters(), lr=lr)


def replay_keys(config: Config, loss: DeepQLoss) -> list:
    """What the replay memory stores of each collected step: the keys the loss reads
    (:attr:`~components.objectives.ActionValueLoss.in_keys`) and, for slices, the collector's trajectory
    ids that tell episodes apart. The rest of what the collector writes (the policy's ``action_value``,
    ``step_count``, ``episode_reward``, the root ``done`` flags...) is left out: each sample indexes half
    as many tensors."""
    return [*loss.in_keys, *([TRAJECTORY_KEY] if config.slice_len is not None else [])]


BUDGET_FLAGS = ("frames", "eval_every", "eval_episodes", "checkpoint_every", "ray_address")
"""Config fields a resumed run may change (besides the runtime flags of every recipe): how long it runs, how
often it evaluates and saves, where Ray runs. Every other field defines the experiment and must match."""


@dataclasses.dataclass
class Parts:
    """What :func:`train` runs: the policy (the network's acting copy on the CPU, then the ε-greedy actor), the
    loss with its target network, Adam and the soft target update, the replay memory, the collector that plays
    the policy in the training envs, the envs of the greedy evaluations (``--eval-episodes`` copies side by
    side), and the learner's network on ``device`` (the policy's own network when that is the CPU)."""

    policy: TensorDictSequential
    actor: EpsilonGreedyActor
    loss: DeepQLoss
    optimizer: torch.optim.Optimizer
    target_updater: FusedSoftUpdate
    buffer: object
    collector: object
    eval_env: object
    network: torch.nn.Module
    device: torch.device

    def refresh_acting_copy(self) -> None:
        """Copy the learner's weights into the policy's CPU copy (nothing on the CPU), then to the workers."""
        copy_weights_(self.network, self.policy[0])
        sync_weights(self.collector)


def build(config: Config, run: RunDir) -> Parts:
    """The parts of ``config`` (the agent of :func:`build_agent`, the evaluation envs, the optimizer, the target
    update, the replay memory of :func:`build_replay`, with --storage memmap in the run folder, and the
    collector, which starts its workers). The caller shuts the collector down."""
    make_agent_env, env, network, policy, loss = build_agent(config, config.seed)
    eval_env = make_discrete_action_env(config.task, [config.eval_episodes], seed=config.seed + 1,
                                        action_repeat=config.action_repeat, action_bins=config.action_bins,
                                        factorized=config.head == "decoupled")
    optimizer = make_optimizer(loss, config.lr)
    target_updater = FusedSoftUpdate(loss, tau=config.tau)
    buffer = build_replay(config, scratch_dir=run.path / "replay_storage")
    collector = make_collector(config.collector, make_agent_env, policy, frames_per_batch=config.frames_per_batch,
                               seed=config.seed, workers=config.workers, ray_address=config.ray_address)
    return Parts(policy, policy[1], loss, optimizer, target_updater, buffer, collector, eval_env, network,
                 config.torch_device())


def new_state(config: Config) -> dict:
    """The training loop's state at the start of a run (what a checkpoint saves and :func:`resume` loads).
    ``losses``: those of the gradient steps since the last logged episode (their mean goes into its row);
    ``metrics_rows``: rows written to metrics.csv (a resumed run copies that many from the saved run)."""
    return dict(agent_steps=0, updates=0, episodes=0, next_eval=0, next_checkpoint=config.checkpoint_every,
                history=[], evals=[], eval_wall_s=[], wall_s_before=0.0, losses=[], metrics_rows=0,
                collect_s=0.0, update_s=0.0)


def resume(checkpoint, parts: Parts, run: RunDir) -> dict:
    """Load ``checkpoint`` (from :func:`~components.io.checkpoint.open_checkpoint`) into the run's parts and
    copy the saved run's metrics.csv rows up to it into the new folder; returns the loop's state."""
    state = load_training(checkpoint, loss=parts.loss, actor=parts.actor, optimizer=parts.optimizer,
                          buffer=parts.buffer, collector=parts.collector)
    parts.refresh_acting_copy()
    state["wall_s_before"] = state["wall_s"]
    copy_saved_metrics(checkpoint, run, state["metrics_rows"])
    return state


def train(config: Config, run: RunDir, parts: Parts, state: dict) -> dict:
    """Collect, replay, update and evaluate from ``state`` until ``--frames`` env steps, updating ``state`` (and
    returning it). A checkpoint is saved at the first episode end after every ``--checkpoint-every`` env steps,
    at the end, and on Ctrl-C or SIGTERM (then the interruption is raised on)."""
    actor, buffer, collector, eval_env = parts.actor, parts.buffer, parts.collector, parts.eval_env
    run.results.update(progress(config, state))

    def log(**row):
        run.log(**row)
        state["metrics_rows"] += 1

    def wall_s() -> float:  # over the whole run, resumed parts included
        return state["wall_s_before"] + run.wall_time_s

    def save(reason: str):
        state["wall_s"] = wall_s()
        save_training(run, state=state, loss=parts.loss, actor=actor, optimizer=parts.optimizer, buffer=buffer,
                      collector=collector, reason=reason)

    def evaluate():
        env_steps = state["agent_steps"] * config.action_repeat
        eval_env.set_seed(config.seed + 1 + len(state["evals"]))  # the same episodes after a resume
        greedy = evaluate_policy(eval_env, parts.policy, max_steps=100_000).mean().item()
        state["evals"].append((env_steps, greedy))
        state["eval_wall_s"].append(round(wall_s(), 1))
        log(env_steps=env_steps, eval_return=greedy)
        state["next_eval"] = env_steps + config.eval_every

    bar = run.progress(total=config.frames, desc="env steps", unit="step")
    bar.update(state["agent_steps"] * config.action_repeat)
    signal = ProgressSignal(bar)  # postfix: the last training episode's return, the last loss, ε
    losses, last_loss = state["losses"], None
    stored_keys = replay_keys(config, parts.loss)
    for timer in ("collect_s", "update_s"):  # (a checkpoint of an earlier version has no timers)
        state.setdefault(timer, 0.0)
    try:
        if not state["evals"]:
            evaluate()  # the untrained policy
        waiting_since = time.perf_counter()
        for batch in collector:
            state["collect_s"] += time.perf_counter() - waiting_since
            batch = flat_batch(batch)  # [workers, T] -> [workers·T], each worker's steps consecutive
            buffer.extend(batch.select(*stored_keys))
            state["agent_steps"] += batch.numel()
            env_steps = state["agent_steps"] * config.action_repeat
            actor.step(batch.numel())
            done = batch["next", "done"].reshape(-1)
            for ret in batch["next", "episode_reward"].reshape(-1)[done].tolist():
                state["episodes"] += 1
                state["history"].append((env_steps, ret))
                log(env_steps=env_steps, episode=state["episodes"], train_return=ret,
                    epsilon=actor.epsilon.item(), loss=mean_loss(losses))
                losses.clear()
            run.results.update(progress(config, state))
            if state["agent_steps"] >= config.learning_starts and len(buffer) >= config.batch_size:
                due = int(state["agent_steps"] * config.updates_per_step) - state["updates"]
                updating_since = time.perf_counter()
                for _ in range(due):
                    last_loss = update(config, parts.loss, parts.optimizer, parts.target_updater, buffer,
                                       state["updates"], parts.device)
                    losses.append(last_loss)
                    state["updates"] += 1
                    run.results["updates"] = state["updates"]
                if due > 0:
                    parts.refresh_acting_copy()  # the CPU copy and the workers act with the new weights
                state["update_s"] += time.perf_counter() - updating_since
            bar.update(batch.numel() * config.action_repeat)
            signal.show(lambda: {"return": state["history"][-1][1] if state["history"] else None,
                                 "loss": last_loss, "ε": actor.epsilon})
            finished = env_steps >= config.frames
            if env_steps >= state["next_eval"] or finished:
                evaluate()
            if finished:
                break  # (before the collector steps on: a resumed run continues from exactly here)
            if env_steps >= state["next_checkpoint"] and done[-1]:
                save("periodic")
                state["next_checkpoint"] += config.checkpoint_every
            waiting_since = time.perf_counter()
        save("finished")
    except KeyboardInterrupt as stop:  # Ctrl-C, or SIGTERM (RunTerminated)
        save("interrupted")
        how = "terminated (SIGTERM)" if isinstance(stop, RunTerminated) else "interrupted"
        print(f"\n{how}: checkpoint saved in {run.path}; continue with --resume {run.path}")
        raise
    bar.close()
    return state


def update(config: Config, loss: DeepQLoss, optimizer, target_updater, buffer, step: int,
           device: torch.device | None = None) -> torch.Tensor:
    """One gradient step on a sampled mini-batch; returns the loss (a detached scalar tensor on the learner's
    device: read it when it is logged, so that a GPU step does not wait for the host). Its phases carry profiler
    labels (``dqn.sample``, ``dqn.loss``...: :data:`UPDATE_PHASES`), which ``benchmarks/dqn_vs_sb3.py --what
    profile`` adds up into the breakdown of docs/benchmarks.rst.

    Between devices: the sample moves to ``device`` once (unless the replay is kept there), the priorities of
    prioritized replay back to the replay's device once; the only other host synchronisation is the NaN check
    (:func:`~components.checks.check_finite`, one read for the loss and the TD errors together)."""
    with _phase("dqn.sample"):
        sample = sample_batch(buffer)               # [B] transitions or [B / L, L] slices
        if device is not None and sample.device != device:
            sample = sample.to(device, non_blocking=True)
        if config.slice_len is None:
            sample = sample.unsqueeze(-1)           # [B, 1]: transitions as one-step trajectories
        elif config.correction is None and config.n_steps > 1:
            sample["update_mask"] = complete_returns_mask(sample["next", "done"], config.n_steps)
    with _phase("dqn.loss"):
        out = loss(sample)
        check_finite(step, loss=out["loss_td"], td_error=out["td_error"])
    with _phase("dqn.backward"):
        optimizer.zero_grad()
        out["loss_td"].backward()
        torch.nn.utils.clip_grad_norm_(loss.parameters(), config.max_grad_norm)
    with _phase("dqn.adam"):
        optimizer.step()
    with _phase("dqn.target_update"):
        target_updater.step()
    if config.prioritized:  # (the two keys TorchRL reads: reshaping the whole sample costs more than the update)
        with _phase("dqn.priorities"):
            priorities = sample.select("index", loss.tensor_keys.priority).reshape(-1)
            buffer.update_tensordict_priority(priorities.to(buffer.storage.device))
    return out["loss_td"].detach()


def mean_loss(losses: list) -> float:
    """The mean of the gradient steps' losses (tensors or numbers) as a float, NaN for none: one host read."""
    if not losses:
        return float("nan")
    return torch.stack([torch.as_tensor(value) for value in losses]).double().mean().item()


UPDATE_PHASES = ("dqn.sample", "dqn.loss", "dqn.backward", "dqn.adam", "dqn.target_update", "dqn.priorities")
"""The profiler labels of :func:`update`'s phases: sampling (and the update mask), the loss's forward passes
(and the finiteness check), zero_grad + backward + gradient clipping, Adam, the soft target update, and the
priority update of prioritized replay."""


def _phase(name: str):
    """A ``torch.profiler`` label while a profiler runs, else nothing (a label costs about 11 µs, half a
    percent of a gradient step each)."""
    return record_function(name) if torch.autograd.profiler._is_profiler_enabled else contextlib.nullcontext()


def progress(config: Config, state: dict) -> dict:
    """The counts of the training ``state`` that go into the summary (and into ``run.results`` as the run goes,
    so that an interrupted or failed run's summary has them), and where the time went, over the whole run:
    ``collect_s`` waiting for the collector's batches (acting and stepping the envs), ``update_s`` in the
    gradient steps (sampling, loss, backward, Adam, target and priority updates)."""
    return dict(env_steps=state["agent_steps"] * config.action_repeat, agent_steps=state["agent_steps"],
                action_repeat=config.action_repeat, episodes=state["episodes"], updates=state["updates"],
                collect_s=round(state.get("collect_s", 0.0), 2), update_s=round(state.get("update_s", 0.0), 2))


def head_used(parts: Parts) -> str:
    """``"decoupled"`` if the Q-network has one head per action dimension, else ``"joint"``: --head decoupled
    on a task with discrete actions (CartPole-v1) trains a joint head, as there is nothing to decouple."""
    return "decoupled" if any(isinstance(m, DecoupledQ) for m in parts.policy.modules()) else "joint"


def report(config: Config, run: RunDir, parts: Parts, state: dict) -> dict:
    """The greedy evaluations and the training episodes' returns against env steps, the video (--video), and
    the summary numbers of the training ``state`` (returned, not yet written)."""
    head = head_used(parts)
    if state["evals"]:
        run.save_figure(plot_greedy_and_training_returns(state["evals"], state["history"], f"{head} DQN: {config.task}",
                                                         training_label="training episodes (with ε)"), "returns.png")
    if config.video:
        print(f"video: {record_episode(parts.eval_env, parts.policy, run.path / 'greedy_policy.gif', max_steps=1000)}")
    final = state["evals"][-1][1] if state["evals"] else float("nan")
    print(f"greedy return {final:.1f} after {state['agent_steps'] * config.action_repeat} env steps "
          f"({state['updates']} updates; outputs in {run.path})")
    return dict(greedy_return=final, head=head, evaluations=[list(e) for e in state["evals"]],
                evaluation_wall_s=state["eval_wall_s"],
                final_train_return=state["history"][-1][1] if state["history"] else float("nan"))


def main(argv: list[str] | None = None) -> dict:
    """Run the recipe with command-line arguments ``argv`` (default: ``sys.argv[1:]``); returns the summary.

    ``--resume``'s checkpoint is checked before a new run folder is made (and a budget already reached ends
    the run here); in the folder, :func:`build` makes the parts, :func:`resume` loads the checkpoint into them
    (else :func:`new_state`), :func:`train` runs them until ``--frames``, the collector is shut down, and
    :func:`report` draws the curves and returns the summary numbers."""
    config = parse_config(Config, argv)
    seed_everything(config.seed)
    checkpoint, reached = check_resume(config, "dqn", may_differ=BUDGET_FLAGS,
                                       env_steps_per_agent_step=config.action_repeat)
    if reached is not None:
        return reached
    with torch_threads(config.threads):
        with RunDir.create("dqn", config) as run:
            parts = build(config, run)
            try:
                state = resume(checkpoint, parts, run) if checkpoint is not None else new_state(config)
                train(config, run, parts, state)
            finally:
                parts.collector.shutdown()
            return run.write_summary(**progress(config, state), **report(config, run, parts, state))


if __name__ == "__main__":
    main()
