"""Proximal policy optimisation (PPO, clipped surrogate) with a Gaussian policy on dm-control, batched envs.

Lecture 004 ("TRPO/PPO"); Schulman et al. (2017), "Proximal policy optimization algorithms", Algorithm 1,
with the details of CleanRL's ``ppo_continuous_action`` (its defaults are this recipe's)::

    for each iteration:
        run π_old for T steps in each of N envs                          TorchRL Collector over a batched env
        Â ← GAE(γ, λ) with v̂ of π_old;  target ← Â + v̂                 GeneralizedAdvantages (once per batch)
        for K epochs, for shuffled mini-batches of M steps:              optimize_epochs
            r ← π_θ(a|s) / π_old(a|s)
            minimise −min(r Â, clip(r, 1 − ε, 1 + ε) Â)                   ClipPPOLoss (TorchRL): loss_objective
                     + c_v (v̂(s) − target)²  (v̂ clipped to ε of the old)                       loss_critic
                     − c_e H(π_θ(·|s))                                                          loss_entropy
            with Adam, the gradient norm clipped to 0.5
        anneal the learning rate linearly towards 0 over --frames

The policy is ``a = tanh(u)``, ``u ~ N(μ_θ(s), σ²)`` with a state-independent σ (the kit's ``gaussian_policy``:
TorchRL's TanhNormal, so the stored log-probability is that of the action sent), μ and v̂ two 64-64 tanh
MLPs with orthogonal initialisation. Observations are normalised by TorchRL's ``VecNormV2`` (statistics over
all envs, saved in the checkpoint, frozen copies at evaluation). What differs from CleanRL, and why: a time
limit bootstraps from v̂ of the last observation (every dm-control episode ends at its 1000-step limit,
which is not a terminal state; ``--no-bootstrap-truncation`` is CleanRL's choice), N = 8 envs of 256 steps
instead of one of 2048 (the same 2048 steps per batch, stepped as one batched simulation), and no reward
normalisation.

Every ``--eval-every`` env steps the mean action plays ``--eval-episodes`` episodes on envs of their own. A
checkpoint (networks, Adam, the normaliser, the collector, the random generators; ``checkpoint/``, loaded as
data) is written at the first batch that ends with every env at an episode end after each
``--checkpoint-every`` env steps, at the end and on Ctrl-C; ``--resume <folder>`` continues the run into a
new folder (from a checkpoint at episode ends, the continued run equals the uninterrupted one). A NaN in a
loss stops the run naming the loss and the step::

    python -m recipes ppo                                  # cartpole-balance, a first look (20k env steps)
    python -m recipes ppo --task cartpole-swingup --frames 1000000
    python -m recipes ppo --no-bootstrap-truncation       # CleanRL's treatment of the time limit
    python -m recipes ppo --resume runs/ppo/cartpole-balance-seed0 --frames 100000
"""

from __future__ import annotations

import dataclasses
import functools
import math
import pathlib

import torch
from torchrl.envs import TransformedEnv
from torchrl.envs.transforms import VecNormV2

from components.envs import make_env, task_kind
from components.functional import spawn_seeds
from components.io import BaseConfig, RunDir, RunTerminated, check_counts, parse_config, plot_curves
from components.io.checkpoint import (
    check_same_experiment,
    copy_saved_metrics,
    load_training,
    open_checkpoint,
    save_training,
)
from components.io.video import record_episode
from components.loops import seed_everything
from components.loops.collection import make_collector, sync_weights
from components.loops.evaluation import evaluate_policy
from components.loops.online import ProgressSignal
from components.modules import MLPQ
from components.modules.policies import gaussian_policy
from components.objectives.ppo import GeneralizedAdvantages, optimize_epochs, ppo_loss


@dataclasses.dataclass
class Config(BaseConfig):
    """PPO with a tanh-Gaussian policy and GAE on a dm-control task, CleanRL's defaults."""

    task: str = "cartpole-balance"
    """dm-control task (domain-task), e.g. cartpole-balance, cartpole-swingup, walker-walk."""

    frames: int = 20_000
    """Budget in env steps (control steps). The default is a first look (about a minute); CleanRL's results are at
    1M env steps."""

    num_envs: int = 8
    """Envs stepped side by side (one batched simulation)."""

    steps_per_env: int = 256
    """Steps of each env per iteration: a batch is --num-envs x --steps-per-env steps (2048)."""

    epochs: int = 10
    """Passes over each batch."""

    minibatch_size: int = 64
    """Steps per gradient step (CleanRL: 2048 / 32 mini-batches)."""

    lr: float = 3e-4
    """Adam's step size (actor and critic)."""

    anneal_lr: bool = True
    """Decay the step size linearly to 0 over --frames."""

    gamma: float = 0.99
    """Discount per agent step."""

    lmbda: float = 0.95
    """GAE's λ."""

    clip_epsilon: float = 0.2
    """ε of the clipped ratio."""

    clip_value: float | None = 0.2
    """Clip v̂ to within this of the value at collection (CleanRL's clip_vloss); none: unclipped."""

    entropy_coeff: float = 0.0
    """Weight of the entropy bonus."""

    critic_coeff: float = 0.25
    """Weight of mean (v̂ − target)² (CleanRL's 0.5 · vf_coef 0.5)."""

    max_grad_norm: float = 0.5
    """Clip the gradient norm of each step to this."""

    hidden: tuple[int, ...] = (64, 64)
    """Hidden widths of the policy's and the critic's MLPs (tanh)."""

    std_init: float = 1.0
    """The Gaussian's initial σ (before the tanh), a learned state-independent parameter."""

    obs_norm: bool = True
    """Normalise observations by running statistics (TorchRL's VecNormV2 over all envs)."""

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
        from components.checks import check_discount, check_non_negative, check_positive, check_unit_interval

        super().__post_init__()
        if task_kind(self.task) != "dm_control":
            raise ValueError(f"--task {self.task!r}: ppo runs on dm-control tasks (continuous actions), e.g. "
                             f"cartpole-balance; for CartPole-v1 use actor_critic or reinforce")
        check_counts(("--frames", self.frames), ("--num-envs", self.num_envs), ("--steps-per-env", self.steps_per_env),
                     ("--epochs", self.epochs), ("--minibatch-size", self.minibatch_size),
                     ("--action-repeat", self.action_repeat), ("--max-steps", self.max_steps),
                     ("--eval-every", self.eval_every), ("--eval-episodes", self.eval_episodes),
                     ("--checkpoint-every", self.checkpoint_every), ("--threads", self.threads),
                     *(("--hidden", h) for h in self.hidden))
        check_positive(self.lr, "--lr")
        check_discount(self.gamma, "--gamma")
        check_unit_interval(self.lmbda, "--lmbda")
        if not 0 < self.clip_epsilon < 1:
            raise ValueError(f"--clip-epsilon must be in (0, 1), got {self.clip_epsilon}")
        if self.clip_value is not None:
            check_positive(self.clip_value, "--clip-value")
        check_non_negative(self.entropy_coeff, "--entropy-coeff")
        check_non_negative(self.critic_coeff, "--critic-coeff")
        check_positive(self.max_grad_norm, "--max-grad-norm")
        check_positive(self.std_init, "--std-init")
        if self.minibatch_size > self.batch_steps:
            raise ValueError(f"--minibatch-size {self.minibatch_size} is larger than a batch (--num-envs x "
                             f"--steps-per-env = {self.batch_steps})")
        if self.resume is not None and not self.resume.is_dir():
            raise ValueError(f"--resume {str(self.resume)!r} is not a folder: give the folder of an earlier run")

    @property
    def batch_steps(self) -> int:
        """Agent steps per iteration."""
        return self.num_envs * self.steps_per_env


BUDGET_FLAGS = ("frames", "eval_every", "eval_episodes", "checkpoint_every")
"""Config fields a resumed run may change (besides every recipe's runtime flags)."""


def make_training_env(task: str, num_envs: int, action_repeat: int, max_steps: int | None, obs_norm: bool,
                      seed: int):
    """``num_envs`` copies of the task as one batched env, behind a fresh observation normaliser (--obs-norm)."""
    env = make_env(task, batch_size=[num_envs], seed=seed, max_steps=max_steps,
                   **({"action_repeat": action_repeat} if action_repeat != 1 else {}))
    if obs_norm:  # one set of statistics for all envs (reduce_batch_dims), ≈ a running mean over 10^5 steps
        env = TransformedEnv(env, VecNormV2(in_keys=["observation"], decay=0.99999, reduce_batch_dims=True))
    return env


def orthogonal_init(network: torch.nn.Module, last_gain: float) -> None:
    """Orthogonal weights, zero biases: gain √2 in the hidden layers, ``last_gain`` in the output layer (CleanRL's
    ``layer_init``: 0.01 for the policy's mean, 1 for the critic)."""
    layers = [m for m in network.modules() if isinstance(m, torch.nn.Linear)]
    for k, layer in enumerate(layers):
        torch.nn.init.orthogonal_(layer.weight, gain=last_gain if k == len(layers) - 1 else math.sqrt(2))
        torch.nn.init.zeros_(layer.bias)


@dataclasses.dataclass
class Parts:
    """What :func:`train` runs: the policy and the critic, the loss, Adam, the advantage estimator, the collector,
    the evaluation envs, the training env's normaliser and the evaluation's frozen one (or None), and the
    generator of the mini-batch shuffles."""

    actor: torch.nn.Module
    critic: torch.nn.Module
    loss: torch.nn.Module
    optimizer: torch.optim.Optimizer
    advantages: GeneralizedAdvantages
    collector: object
    eval_env: object
    train_norm: VecNormV2 | None
    eval_norm: VecNormV2 | None
    shuffle: torch.Generator


def build(config: Config) -> Parts:
    """The parts of ``config``."""
    make_agent_env = functools.partial(make_training_env, config.task, config.num_envs, config.action_repeat,
                                       config.max_steps, config.obs_norm)
    env = make_agent_env(config.seed)
    observation_dim = env.observation_spec["observation"].shape[-1]
    space = env.action_spec.space
    low, high = space.low.reshape(-1, space.low.shape[-1])[0], space.high.reshape(-1, space.high.shape[-1])[0]
    actor = gaussian_policy(observation_dim, low.numel(), network="mlp", hidden=config.hidden, std="parameter",
                            std_init=config.std_init, low=low, high=high)
    orthogonal_init(actor.module[0].mean, last_gain=0.01)
    critic = MLPQ(observation_dim, 1, config.hidden, activation="tanh", action_value_key="state_value")
    orthogonal_init(critic, last_gain=1.0)
    loss = ppo_loss(actor, critic, clip_epsilon=config.clip_epsilon, entropy_coeff=config.entropy_coeff,
                    critic_coeff=config.critic_coeff, clip_value=config.clip_value)
    optimizer = torch.optim.Adam([*actor.parameters(), *critic.parameters()], lr=config.lr, eps=1e-5)
    advantages = GeneralizedAdvantages(critic, gamma=config.gamma, lmbda=config.lmbda,
                                       bootstrap_truncation=config.bootstrap_truncation)
    collector = make_collector("single", lambda seed: env, actor, frames_per_batch=config.batch_steps,
                               seed=config.seed)
    eval_env = make_training_env(config.task, config.eval_episodes, config.action_repeat, config.max_steps,
                                 config.obs_norm, config.seed + 1)
    train_norm = env.transform if config.obs_norm else None
    eval_norm = eval_env.transform if config.obs_norm else None
    shuffle = torch.Generator().manual_seed(spawn_seeds(config.seed, 1, stream="minibatches")[0])
    return Parts(actor, critic, loss, optimizer, advantages, collector, eval_env, train_norm, eval_norm, shuffle)


def new_state() -> dict:
    """The training loop's state at the start of a run (what a checkpoint saves)."""
    return dict(agent_steps=0, iterations=0, updates=0, episodes=0, next_eval=0, next_checkpoint=None,
                history=[], evals=[], wall_s_before=0.0, metrics_rows=0)


def networks(parts: Parts) -> torch.nn.ModuleDict:
    """The trained weights as one module (what the checkpoint's ``loss`` entry holds)."""
    return torch.nn.ModuleDict({"actor": parts.actor, "critic": parts.critic})


def resume(checkpoint, parts: Parts, run: RunDir) -> dict:
    """Load ``checkpoint`` into the parts (the normaliser's statistics and the shuffle generator included) and
    copy the saved run's metrics rows; returns the loop's state.

    The normaliser is loaded first and frozen while the collector resets the env: the saved statistics already
    count that reset's observation (the step that ended the episode reset it), so the first observation is
    normalised exactly as in the uninterrupted run, and is not counted twice."""
    extra = checkpoint.payload["extra"]
    if parts.train_norm is not None:
        parts.train_norm.load_state_dict(extra["obs_norm"])
        parts.train_norm.freeze()
    state = load_training(checkpoint, loss=networks(parts), actor=parts.actor, optimizer=parts.optimizer,
                          buffer=None, collector=parts.collector)
    if parts.train_norm is not None:
        parts.train_norm.unfreeze()
    parts.shuffle.set_state(extra["shuffle"])
    state["wall_s_before"] = state["wall_s"]
    copy_saved_metrics(checkpoint, run, state["metrics_rows"])
    return state


def train(config: Config, run: RunDir, parts: Parts, state: dict) -> dict:
    """Collect a batch, estimate the advantages, run the epochs, anneal, evaluate and save, until --frames."""
    total_agent_steps = math.ceil(config.frames / config.action_repeat)
    if state["next_checkpoint"] is None:
        state["next_checkpoint"] = config.checkpoint_every

    def log(**row):
        run.log(**row)
        state["metrics_rows"] += 1

    def wall_s() -> float:
        return state["wall_s_before"] + run.wall_time_s

    def save(reason: str):
        state["wall_s"] = wall_s()
        extra = {"shuffle": parts.shuffle.get_state()}
        if parts.train_norm is not None:
            extra["obs_norm"] = parts.train_norm.state_dict()
        save_training(run, state=state, loss=networks(parts), actor=parts.actor, optimizer=parts.optimizer,
                      buffer=None, collector=parts.collector, reason=reason, extra=extra)

    def evaluate():
        env_steps = state["agent_steps"] * config.action_repeat
        if parts.eval_norm is not None:  # the training statistics, frozen while the evaluation plays
            parts.eval_norm.load_state_dict(parts.train_norm.state_dict())
            parts.eval_norm.freeze()
        parts.eval_env.set_seed(config.seed + 1 + len(state["evals"]))
        greedy = evaluate_policy(parts.eval_env, parts.actor, max_steps=100_000).mean().item()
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
        for batch in parts.collector:  # [num_envs, steps_per_env]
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
            parts.advantages(batch)
            stats = optimize_epochs(batch, parts.loss, parts.optimizer, epochs=config.epochs,
                                    minibatch_size=config.minibatch_size, max_grad_norm=config.max_grad_norm,
                                    generator=parts.shuffle)
            sync_weights(parts.collector)
            state["iterations"] += 1
            state["updates"] += stats.gradient_steps
            log(env_steps=env_steps, iteration=state["iterations"],
                train_return=sum(finished) / len(finished) if finished else float("nan"),
                lr=parts.optimizer.param_groups[0]["lr"],
                **{key: stats.means[key] for key in ("loss_objective", "loss_critic", "kl_approx", "clip_fraction")
                   if key in stats.means})
            run.results.update(progress(config, state))
            bar.update(batch.numel() * config.action_repeat)
            signal.show(lambda: {"return": state["history"][-1][1] if state["history"] else None,
                                 "kl": stats.means.get("kl_approx")})
            over = env_steps >= config.frames
            if env_steps >= state["next_eval"] or over:
                evaluate()
            if over:
                break
            if env_steps >= state["next_checkpoint"] and bool(done[:, -1].all()):
                save("periodic")
                state["next_checkpoint"] += config.checkpoint_every
        save("finished")
    except KeyboardInterrupt as stop:
        save("interrupted")
        how = "terminated (SIGTERM)" if isinstance(stop, RunTerminated) else "interrupted"
        print(f"\n{how}: checkpoint saved in {run.path}; continue with --resume {run.path}")
        raise
    bar.close()
    return state


def progress(config: Config, state: dict) -> dict:
    """The counts of the training ``state`` that go into the summary."""
    return dict(env_steps=state["agent_steps"] * config.action_repeat, agent_steps=state["agent_steps"],
                iterations=state["iterations"], updates=state["updates"], episodes=state["episodes"])


def report(config: Config, run: RunDir, parts: Parts, state: dict) -> dict:
    """The greedy evaluations and the training episodes' returns against env steps, the video, the summary numbers."""
    x = torch.tensor([e[0] for e in state["evals"]])
    fig = plot_curves(x, {"greedy (mean action)": torch.tensor([[e[1] for e in state["evals"]]])}, "env steps",
                      "return", f"PPO: {config.task}")
    if state["history"]:
        steps, returns = torch.tensor(state["history"]).T
        fig.axes[0].plot(steps, returns, ".", alpha=0.4, label="training episodes (sampled actions)")
        fig.axes[0].legend()
    run.save_figure(fig, "returns.png")
    if config.video:
        print(f"video: {record_episode(parts.eval_env, parts.actor, run.path / 'greedy_policy.gif', max_steps=1000)}")
    final = state["evals"][-1][1]
    print(f"greedy return {final:.1f} after {state['agent_steps'] * config.action_repeat} env steps "
          f"({state['iterations']} iterations, {state['updates']} gradient steps; outputs in {run.path})")
    return dict(greedy_return=final, evaluations=[list(e) for e in state["evals"]],
                final_train_return=state["history"][-1][1] if state["history"] else float("nan"))


def main(argv: list[str] | None = None) -> dict:
    """Run the recipe with command-line arguments ``argv`` (default: ``sys.argv[1:]``); returns the summary."""
    config = parse_config(Config, argv)
    seed_everything(config.seed)
    previous_threads = torch.get_num_threads()
    torch.set_num_threads(config.threads)
    try:
        checkpoint = None
        if config.resume is not None:  # checked before a new run folder is made
            checkpoint = open_checkpoint(config.resume)
            check_same_experiment(config.resume, config, may_differ=BUDGET_FLAGS)
            done = checkpoint.manifest["agent_steps"] * config.action_repeat
            if done >= config.frames:
                print(f"--frames {config.frames}: already reached, {config.resume} holds {done} env steps; nothing to "
                      f"do (give a larger --frames to continue)")
                return {"recipe": "ppo", "status": "budget_reached", "env_steps": done, "resume": str(config.resume)}
        with RunDir.create("ppo", config) as run:
            parts = build(config)
            try:
                state = resume(checkpoint, parts, run) if checkpoint is not None else new_state()
                train(config, run, parts, state)
            finally:
                parts.collector.shutdown()
            return run.write_summary(**progress(config, state), **report(config, run, parts, state))
    finally:
        torch.set_num_threads(previous_threads)


if __name__ == "__main__":
    main()
