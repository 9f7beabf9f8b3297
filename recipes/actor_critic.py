"""Actor-critic: one-step (S&B §13.5), or with eligibility traces (--lmbda, §13.6), online, batched over runs.

After every step S, A, R, S' of every run (Sutton & Barto's boxes, p. 332 and p. 333; I = γ^t)::

    δ ← R + γ v̂(S', w) − v̂(S, w)                  (v̂(S', w) = 0 if S' is terminal; a time limit bootstraps)
    one-step:  w ← w + α^w δ ∇v̂(S, w);              θ ← θ + α^θ I δ ∇ ln π(A|S, θ)
    --lmbda λ: z^w ← γλ z^w + ∇v̂(S, w);  w ← w + α^w δ z^w
               z^θ ← γλ z^θ + I ∇ ln π(A|S, θ);  θ ← θ + α^θ δ z^θ     (z ← 0 at every episode's start)

One-step is an SGD step on ActorCriticLoss (per-run step sizes as loss weights, SGD at lr = 1; Adam on a
network), the traces are ActorCriticTraces (one λ for both, the book's λ^θ = λ^w; λ = 0 is the one-step update).
A network trains with Adam, whose steps are not the traces' SGD steps: with --lmbda it learns from whole episodes
instead, with the λ-return G^λ_t as the critic's target and G^λ_t − v̂(S_t) (GAE(λ)) as the actor's advantage
(ActorCriticLoss(lmbda=λ), the forward view of the same traces; λ = 1 is REINFORCE with a baseline, tested).
The default task is the 4x3 grid world (a softmax table θ[s, a] and a V-table per run): the book has no
actor-critic figure to reproduce, and on a grid the critic sees the states the actor acts in, so the bootstrap
is what the method is about; its learned policies have an exact value J(θ) to compare with v* = 0.705. On the
short corridor (Example 13.1) the actor cannot tell the states apart and the critic is a V-table of the true
states (it has to be: a state-blind v̂ = w cannot bootstrap). Measured, exact J(θ) of the learned policies (mean ±
s.e. over runs; the uniform start has J = −1.587): the default (seed 0, 10 runs x 300 episodes) 0.645 ± 0.002 at
α^θ = 0.2 and 0.692 ± 0.002 at 1 (--lmbda 0.8: 0.627 ± 0.003, 0.674 ± 0.004); 1000 episodes at α^θ = 1 (seeds 1, 2, 3) 0.701, 0.700, 0.694, with --lmbda 0.8
0.697, 0.698, 0.698. Accumulating traces with γ = 1 grow in the states a wandering agent revisits: λ = 0.95 at
α^θ = 1, α^w = 0.2 diverges. The corridor (seed 0, 20 runs x 200 episodes): J = −11.69 ± 0.01 at 2^-9 and
−11.70 ± 0.02 at 2^-7 (π(right) 0.57, 0.59), v* = −11.66. CartPole (seed 0, 8 runs of one network each x 100
episodes): mean return 28.9 ± 6.5, greedy 27.2 ± 10.6, about what a uniformly random policy lasts (22-28 steps):
online one-step actor-critic with Adam learns little there in 100 episodes and is touchy (α^θ = 0.003
collapses). With --lmbda 0.95 (whole episodes, Adam at 0.001 and 0.003) the greedy return after 100 episodes is
290.9 ± 52.4 (29 s), after 200 episodes 349.0 ± 61.5 (92 s); benchmarks/policy_gradient_cartpole.py measures it
to a greedy 475 on 5 of 5 seeds within 100-225 episodes (docs/benchmarks.rst). On every task without a model
the recipe writes the learned action probabilities at the states of each run's greedy episode
(action_probabilities.png and .csv)::

    python -m recipes actor_critic                             # 4x3 grid, α^θ = 0.2 and 1, α^w = 0.2 (15 s)
    python -m recipes actor_critic --lmbda 0.8                 # with eligibility traces (§13.6) (15 s)
    python -m recipes actor_critic --task short-corridor       # Example 13.1 from π(right) = 0.05 (17 s)
    python -m recipes actor_critic --task CartPole-v1          # MLP actor and critic, Adam, one-step (45 s)
    python -m recipes actor_critic --task CartPole-v1 --lmbda 0.95   # λ-returns of whole episodes (29 s)
    python -m recipes actor_critic --task cartpole-balance --video   # tile-coded softmax, dm-control (35 s)
    python -m recipes actor_critic --task CartPole-v1 --device cuda  # learn (and act) on the GPU

``--device`` (default auto: a GPU if torch sees one): the actor, the critic, the loss, the optimizers and the
traces on the device. The online learner updates after every step, so it acts with its current weights on the
device: per step the sampled action comes back to the CPU env and the step's outcome (S', R, done) goes to the
device, where the update runs and S' is acted on (two transfers per step; components.loops.actor_critic). With --lmbda on a network (whole episodes) a CPU
copy acts, as in reinforce. The greedy evaluations and the video run a CPU copy of the trained actor. On the
CPU nothing moves: the same run as before the flag. Tile-coded policies (dm-control) learn on the CPU.
"""

from __future__ import annotations

import dataclasses
from typing import ClassVar

import torch

from components.io import RunDir, parse_config
from components.io.policy_gradient import (ActorCriticSetting, EpisodicTraining, OnlinePolicyProgress,
                                           PolicyGradientConfig, evaluate_learned_policy, report_policy_gradient,
                                           train_episodic)
from components.loops import run_online_actor_critic, seed_everything
from components.loops.policy_agents import build_policy_agents, step_size_optimizers
from components.objectives import ActorCriticLoss, ActorCriticTraces


#: What each kind of task takes for the fields the command line leaves unset (chosen by a few runs each).
TASK_SETTINGS = {
    "corridor": dict(alpha=(2**-9, 2**-7), alpha_w=2**-4, runs=20, episodes=200, max_steps=10_000, optimizer="sgd",
                     floor=0.05),
    "finite": dict(alpha=(0.2, 1.0), alpha_w=0.2, runs=10, episodes=300, max_steps=1000, optimizer="sgd"),
    "network": dict(alpha=(0.0005,), alpha_w=0.01, runs=8, episodes=100, max_steps=None, optimizer="adam"),
    "tiles": dict(alpha=(0.01,), alpha_w=0.004, runs=4, episodes=10, max_steps=None, optimizer="sgd", action_repeat=4),
}

#: A network with --lmbda learns from whole episodes (the λ-return, by Adam): benchmarks/policy_gradient_cartpole.py's
#: step sizes, with which it reaches a greedy 475 on CartPole-v1 within 100-225 episodes on 5 of 5 seeds.
NETWORK_LAMBDA_SETTINGS = dict(alpha=(0.001,), alpha_w=0.003, episodes=100)


@dataclasses.dataclass
class Config(PolicyGradientConfig):
    """One-step actor-critic (§13.5), or with --lmbda actor-critic with eligibility traces (§13.6)."""

    TASK_SETTINGS: ClassVar[dict[str, dict]] = TASK_SETTINGS

    task: str = "gridworld-4x3"
    """Task: a finite MDP (gridworld-4x3, the default; short-corridor, ...: a softmax table and a V-table), a
    gymnasium classic-control id (CartPole-v1: MLPs) or a dm-control task (cartpole-balance: tile coding)."""

    lmbda: float | None = None
    """Eligibility traces' λ in [0, 1] for both the actor and the critic (§13.6; 0: the one-step update, by the
    traces). Default: none, the one-step actor-critic (an SGD step of ActorCriticLoss). On a network (Adam): the
    λ-return of whole episodes as the target instead (the traces' forward view), Adam at 0.001 and 0.003 unless
    --alpha/--alpha-w say otherwise."""

    alpha: tuple[float, ...] | None = None
    """Actor step sizes α^θ, one block of --runs runs each, all in one batch. Default: 0.2 1 on finite MDPs,
    2^-9 2^-7 on the corridor, 0.0005 (Adam's learning rate; one value; 0.001 with --lmbda) on CartPole, 0.01 on dm-control (128 active
    tiles: α^θ x 128 ≈ 1.3 per step)."""

    alpha_w: float | None = None
    """The critic's step size α^w. Default: 0.2 on finite MDPs, 2^-4 on the corridor, 0.01 on CartPole (0.003 with --lmbda), 0.004 on
    dm-control (≈ 0.5 / 128 active tiles; 0.1 diverges within 100 steps)."""

    runs: int | None = None
    """Independent runs per step size, each with parameters of its own (one network per run on CartPole). Default:
    10 on finite MDPs, 20 on the corridor, 8 on CartPole, 4 on dm-control."""

    episodes: int | None = None
    """Budget: episodes per run. Default: 300 on finite MDPs, 200 on the corridor, 100 on CartPole, 10 on dm-control."""

    max_steps: int | None = None
    """Time limit per episode in agent steps (a cut episode bootstraps from v̂). Default: 1000 on finite MDPs,
    10 000 on the corridor, the task's own elsewhere (CartPole-v1: 500; dm-control: 1000 control steps)."""

    def __post_init__(self):
        from components.checks import check_interval, check_positive

        super().__post_init__()  # the shared fields: filled from TASK_SETTINGS and checked
        kind, settings = self.task_kind(), self.task_settings()
        for name in ("alpha", "alpha_w"):
            if getattr(self, name) is None:
                setattr(self, name, settings.get(name))
        if not self.alpha:
            raise ValueError("--alpha needs at least one step size")
        for value in self.alpha:
            check_positive(value, "--alpha")
        check_positive(self.alpha_w, "--alpha-w")
        if self.lmbda is not None:
            check_interval(self.lmbda, "--lmbda", 0, 1)
        if kind == "network" and len(self.alpha) != 1:
            raise ValueError(f"--alpha: {self.task!r}'s networks train with Adam, which takes one step size per batch: "
                             f"give one")

    def task_settings(self) -> dict:
        """TASK_SETTINGS of the task's kind; a network with --lmbda takes NETWORK_LAMBDA_SETTINGS' step sizes."""
        settings = super().task_settings()
        if self.lmbda is not None and self.task_kind() == "network":
            settings = {**settings, **NETWORK_LAMBDA_SETTINGS}
        return settings

    @property
    def episodic(self) -> bool:
        """Learn from whole episodes with the λ-return as the target (a network with --lmbda: the forward view,
        trained by Adam), instead of online after every step."""
        return self.lmbda is not None and self.task_kind() == "network"

    def settings(self) -> list[ActorCriticSetting]:
        """The blocks of runs, one per actor step size."""
        return [ActorCriticSetting(a, self.alpha_w, self.lmbda) for a in self.alpha]


def build(config: Config, settings: list[ActorCriticSetting]):
    """The agents of ``settings`` (one batch: runs x settings, a critic for each) and their learner: ActorCriticLoss
    with its optimizers (one-step), or ActorCriticTraces (--lmbda) with per-run step sizes and no optimizer. The
    agents are built on the CPU and moved to ``--device`` first; the loss, the optimizers and the traces (and
    their step sizes) are then built where the parameters are."""
    agents = build_policy_agents(config.task, config.runs * len(settings), seed=config.seed, baseline=True,
                                 state_critic=True, gamma=config.gamma, max_steps=config.max_steps,
                                 p_init=config.initial_p_right, floor=config.floor,
                                 hidden=config.hidden, action_bins=config.action_bins,
                                 action_repeat=config.action_repeat, tilings=config.tilings,
                                 tiles=config.tiles).to(config.torch_device())  # before the loss and optimizers
    alphas, alphas_w = [s.alpha for s in settings], [s.alpha_w for s in settings]
    if config.lmbda is None or config.episodic:
        loss = ActorCriticLoss(agents.actor, agents.critic, gamma=agents.gamma, discount_steps=config.discount_steps,
                               reduction="sum", lmbda=config.lmbda if config.episodic else None)  # each run's own update
        return agents, loss, step_size_optimizers(agents, alphas, alphas_w, config.runs, config.optimizer)

    def per_run(values):  # on the device, as the traces' parameters and δ
        return torch.tensor(values, dtype=torch.get_default_dtype(), device=agents.device).repeat_interleave(config.runs)

    traces = ActorCriticTraces(agents.actor, agents.critic, gamma=agents.gamma, lmbda_actor=config.lmbda,
                               lmbda_critic=config.lmbda, alpha_actor=per_run(alphas), alpha_critic=per_run(alphas_w),
                               discount_steps=config.discount_steps)
    return agents, traces, None


def train(config: Config, run: RunDir, settings: list[ActorCriticSetting]) -> tuple[object, EpisodicTraining]:
    """Train every setting's runs for ``config.episodes`` episodes (one batch; a network: its one setting), online
    after every step, or from whole episodes (:attr:`Config.episodic`). Returns the agents and an
    :class:`~components.io.policy_gradient.EpisodicTraining`: the episode statistics, the π(right) history (the
    corridor), the greedy returns and learned probabilities (tasks without a model) and the progress (the env
    steps and episodes of the runs' budgets)."""
    agents, learner, optimizers = build(config, settings)
    max_steps = config.max_steps or 100_000
    if config.episodic:
        return agents, train_episodic(run, agents, learner, optimizers, episodes=config.episodes, max_steps=max_steps,
                                      eval_episodes=config.eval_episodes)
    bar = run.progress(total=config.episodes, desc="episodes per run", unit="ep")
    tracker = OnlinePolicyProgress(run, agents, episodes=config.episodes, env_steps_per_step=config.action_repeat)
    stats = run_online_actor_critic(agents.env, agents.actor, learner, optimizers, episodes=config.episodes,
                                    progress=bar, on_episode_end=tracker, device=agents.device)
    bar.close()
    agents.sync_acting()  # the learner acted on its device; the evaluations and the video run the CPU copy
    tracker(stats)
    tracker.save()
    greedy = probe = None
    if agents.kind in ("network", "tiles"):
        greedy, probe = evaluate_learned_policy(agents, episodes=config.eval_episodes, max_steps=max_steps)
    return agents, EpisodicTraining(stats, tracker.history(), greedy, probe, tracker.progress())


def report(config: Config, run: RunDir, settings, agents, training: EpisodicTraining) -> dict:
    """Curves, probabilities, metrics and summary numbers (components.io.policy_gradient)."""
    if config.lmbda is None:
        method = "one-step actor-critic"
    elif config.episodic:
        method = f"actor-critic with λ-returns, λ = {config.lmbda:g} (whole episodes)"
    else:
        method = f"actor-critic with traces, λ = {config.lmbda:g}"
    return report_policy_gradient(run, agents, training.stats, settings, title=f"{method}: {config.task}",
                                  history=training.history, greedy_returns=training.greedy, probe=training.probe,
                                  video_policy=agents.acting if config.video else None,
                                  video_steps=config.max_steps or 1000)


def main(argv: list[str] | None = None) -> dict:
    """Run the recipe with command-line arguments ``argv`` (default: ``sys.argv[1:]``); returns the summary."""
    config = parse_config(Config, argv)
    seed_everything(config.seed)
    settings = config.settings()
    with RunDir.create("actor_critic", config) as run:
        agents, training = train(config, run, settings)
        results = report(config, run, settings, agents, training)
        return run.write_summary(**training.progress, runs_per_setting=config.runs,
                                 episodes_per_run=config.episodes, lmbda=config.lmbda, gamma=agents.gamma,
                                 runs_independent=True,  # every run has parameters of its own (tables, per-run networks)
                                 **results)


if __name__ == "__main__":
    main()
