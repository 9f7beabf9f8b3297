"""REINFORCE: Monte-Carlo policy gradient, with or without a state-value baseline (S&B §13.3-13.4, Figures 13.1-13.2; note 004).

After every episode S_0, A_0, R_1, ..., S_T of every run (Sutton & Barto's boxes, p. 328 and p. 330)::

    for t = 0, ..., T − 1:
        G ← Σ_{k=t+1}^{T} γ^{k−t−1} R_k
        δ ← G − v̂(S_t, w)                          (no baseline: v̂ = 0)
        w ← w + α^w δ ∇v̂(S_t, w)
        θ ← θ + α^θ γ^t δ ∇ ln π(A_t|S_t, θ)

(one SGD step on PolicyGradientLoss, every step's term computed with the θ of the episode's start).
The default is the short corridor of Example 13.1 at the book's step sizes 2^-12, 2^-13, 2^-14 (Figure 13.1),
all in one batch of runs (each run's step size is a weight on its loss, SGD at lr = 1), with the book's
parameterisation x(s, right) = [1, 0], x(s, left) = [0, 1] in every state (the agent cannot tell them apart).

What reproduces the book's figures, as the widely used reference code of them (S. Zhang and S. Bondariev's
chapter 13 scripts) does: θ starts at (−1.47, 1.47), i.e. π(right) = 1/(1 + e^2.94) ≈ 0.0502 (the first
episodes return about −82, where the figures start), and the smaller probability is floored at 0.05
(--floor, components.modules.PreferenceFloor). The floor hardly matters for Figure 13.1 (without it, 30 runs x
1000 episodes gave −11.8, −12.1, −15.3 over the last 100 episodes); Figure 13.2 needs it: at α^θ = 2^-9 a few
unfloored first episodes (v̂ = 0, G ≈ −80 at every step) throw runs to π(right) = 0 or 1, which never leave the
corridor (4 of 30 runs within 8 episodes, cut at 10 000 steps). The reference also updates θ step by step
within an episode; here the episode's update is one step (they differ by O(α²)). Measured (100 runs x 1000
episodes, last 100 episodes): α = 2^-12: −11.89 ± 0.08, 2^-13: −12.33 ± 0.10, 2^-14: −15.00 ± 0.15; with the
baseline −11.83 ± 0.10 (mean over all 1000 episodes −12.77 against REINFORCE's −19.57); v* = −11.66::

    python -m recipes reinforce                      # Figure 13.1, 20 runs x 200 episodes (~46 s)
    python -m recipes reinforce --preset book        # Figure 13.1 at full size, 100 runs x 1000 episodes
    python -m recipes reinforce --baseline           # Figure 13.2: α^θ = 2^-9, α^w = 2^-6 against 2^-13
    python -m recipes reinforce --preset book-baseline
    python -m recipes reinforce --task gridworld-4x3 --baseline      # a softmax table and a V-table
    python -m recipes reinforce --task CartPole-v1                   # an MLP policy, Adam
    python -m recipes reinforce --task cartpole-balance --video      # tile-coded softmax, dm-control
    python -m recipes reinforce --task CartPole-v1 --device cuda     # learn on the GPU, act on the CPU

``--device`` (default auto: a GPU if torch sees one): the actor, the critic, the loss and the optimizers on the
device; a CPU copy of the actor plays each batch of episodes in the CPU envs, the trajectory moves to the device
once per batch for the update, and the copy then takes the new weights (components.loops.episodic). On the CPU
the actor acts itself: the same run as before the flag. Tile-coded policies (dm-control) learn on the CPU.
"""

from __future__ import annotations

import dataclasses
from typing import ClassVar

import torch

from components.io import Preset, RunDir, parse_config
from components.io.policy_gradient import (EpisodicTraining, GreedyProbe, PolicyGradientConfig, Setting,
                                           report_policy_gradient, step_size_text, train_episodic)
from components.loops import EpisodeStats, seed_everything
from components.loops.policy_agents import build_policy_agents, step_size_optimizers
from components.objectives import PolicyGradientLoss


#: What each kind of task takes for the fields the command line leaves unset. The corridor's are the book's;
#: the others were chosen by a few runs (the table: the 4x3 grid's returns lie in [−1, 1]; CartPole: Adam).
TASK_SETTINGS = {
    "corridor": dict(alpha=(2**-12, 2**-13, 2**-14), baseline_alpha=(2**-9,), alpha_w=2**-6, compare_alpha=(2**-13,),
                     runs=20, episodes=200, max_steps=10_000, optimizer="sgd", floor=0.05),
    "finite": dict(alpha=(0.1, 0.4), baseline_alpha=(0.4,), alpha_w=0.1, compare_alpha=(0.4,), runs=10,
                   episodes=500, max_steps=1000, optimizer="sgd"),
    "network": dict(alpha=(0.001,), baseline_alpha=(0.001,), alpha_w=0.003, compare_alpha=(), runs=5, episodes=100,
                    max_steps=None, optimizer="adam"),
    "tiles": dict(alpha=(0.05,), baseline_alpha=(0.05,), alpha_w=0.1, compare_alpha=(), runs=4, episodes=10,
                  max_steps=None, optimizer="sgd", action_repeat=4),
}


@dataclasses.dataclass
class Config(PolicyGradientConfig):
    """REINFORCE (§13.3), or with --baseline REINFORCE with a learned state-value baseline (§13.4)."""

    TASK_SETTINGS: ClassVar[dict[str, dict]] = TASK_SETTINGS
    PRESETS: ClassVar[dict[str, Preset]] = {
        "book": Preset(("--task", "short-corridor", "--runs", "100", "--episodes", "1000"),
                       "S&B Figure 13.1: REINFORCE on the short corridor, α = 2^-12, 2^-13, 2^-14, 100 runs x 1000 episodes"),
        "book-baseline": Preset(("--task", "short-corridor", "--baseline", "--runs", "100", "--episodes", "1000"),
                                "S&B Figure 13.2: with a baseline (α^θ = 2^-9, α^w = 2^-6) against REINFORCE at 2^-13, "
                                "100 runs x 1000 episodes"),
    }

    task: str = "short-corridor"
    """Task: short-corridor (Example 13.1, the default), another finite MDP (gridworld-4x3, ...: a softmax table),
    a gymnasium classic-control id (CartPole-v1: an MLP) or a dm-control task (cartpole-balance: tile coding)."""

    baseline: bool = False
    """Learn a state-value baseline v̂(s, w) and subtract it from the return (§13.4). The corridor's v̂ is one
    number per run (the states look alike); a table's is a V-table; CartPole's an MLP."""

    alpha: tuple[float, ...] | None = None
    """Actor step sizes α^θ, one block of --runs runs each, all in one batch (with Adam: one after the other).
    Default: the book's 2^-12 2^-13 2^-14 on the corridor (2^-9 with --baseline); 0.1 0.4 on other finite MDPs;
    0.001 (Adam's learning rate) on CartPole; 0.05 on dm-control."""

    alpha_w: float | None = None
    """--baseline: the critic's step size α^w. Default: 2^-6 on the corridor (the book's), 0.1 on a table, 0.003 on CartPole."""

    compare_alpha: tuple[float, ...] | None = None
    """--baseline: also run REINFORCE without a baseline at these step sizes, in the same batch and figure.
    Default: 2^-13 on the corridor (Figure 13.2), 0.4 on other finite MDPs, none elsewhere."""

    runs: int | None = None
    """Independent runs per step size (--preset book: 100), each with parameters of its own (one network per run on
    CartPole). Default: 20 on the corridor, 10 on finite MDPs, 5 on CartPole, 4 on dm-control."""

    episodes: int | None = None
    """Budget: episodes per run (= updates). Default: 200 on the corridor (--preset book: 1000), 500 on finite MDPs,
    100 on CartPole, 10 on dm-control."""

    max_steps: int | None = None
    """Time limit per episode in agent steps (the episode is cut, nothing bootstrapped). Default: 10 000 on the
    corridor, 1000 on other finite MDPs, the task's own elsewhere (CartPole-v1: 500; dm-control: 1000 control steps)."""

    def __post_init__(self):
        from components.checks import check_positive

        super().__post_init__()  # the shared fields: filled from TASK_SETTINGS and checked
        settings = self.task_settings()
        if self.compare_alpha is not None and not self.baseline:
            raise ValueError("--compare-alpha adds REINFORCE runs next to the baseline's: it needs --baseline")
        if self.alpha is None:
            self.alpha = settings["baseline_alpha" if self.baseline else "alpha"]
        for name in ("alpha_w", "compare_alpha"):
            if getattr(self, name) is None:
                setattr(self, name, settings.get(name))
        if not self.baseline:
            self.compare_alpha = ()  # only the baseline's runs are compared with plain REINFORCE
        if not self.alpha:
            raise ValueError("--alpha needs at least one step size")
        for value in (*self.alpha, *(self.compare_alpha if self.baseline else ())):
            check_positive(value, "--alpha" if value in self.alpha else "--compare-alpha")
        check_positive(self.alpha_w, "--alpha-w")

    def settings(self) -> list[Setting]:
        """The blocks of runs: the baseline's step sizes (or plain REINFORCE's), then the comparison's."""
        if not self.baseline:
            return [Setting(a) for a in self.alpha]
        return [Setting(a, self.alpha_w) for a in self.alpha] + [Setting(a) for a in self.compare_alpha]


def build(config: Config, settings: list[Setting]):
    """The agents of ``settings`` (one batch: runs x settings), the loss, and the optimizers: SGD at lr = 1 with the
    step sizes as per-run weights (gradient hooks), or Adam at lr = α for a network (one setting). The agents are
    built on the CPU, then moved to ``--device`` (``agents.acting`` acts on the CPU); the loss and the optimizers
    are built on the moved modules."""
    per_setting = len(settings)
    agents = build_policy_agents(config.task, config.runs * per_setting, seed=config.seed,
                                 baseline=config.baseline, gamma=config.gamma, max_steps=config.max_steps,
                                 p_init=config.initial_p_right, floor=config.floor,
                                 hidden=config.hidden, action_bins=config.action_bins,
                                 action_repeat=config.action_repeat, tilings=config.tilings,
                                 tiles=config.tiles).to(config.torch_device())  # before the loss and optimizers
    loss = PolicyGradientLoss(agents.actor, agents.critic, gamma=agents.gamma, discount_steps=config.discount_steps,
                              reduction="sum")  # each run's own update
    alphas_w = [s.alpha_w for s in settings] if agents.critic is not None else None
    optimizers = step_size_optimizers(agents, [s.alpha for s in settings], alphas_w, config.runs, config.optimizer)
    return agents, loss, optimizers


def train(config: Config, run: RunDir, settings: list[Setting]):
    """Train every setting's runs for ``config.episodes`` episodes (one batch; a network: one batch per setting).
    Returns the last agents and one :class:`~components.io.policy_gradient.EpisodicTraining` of all runs (blocks
    in ``settings`` order): the episode statistics, the π(right) history (the corridor), the greedy returns and
    learned probabilities (tasks without a model) and the env steps."""
    batches = [settings] if config.optimizer != "adam" else [[s] for s in settings]
    parts, agents = [], None
    for batch in batches:
        agents, loss, optimizers = build(config, batch)
        before = parts[-1].progress if parts else {"env_steps": 0, "episodes": 0}
        parts.append(train_episodic(run, agents, loss, optimizers, episodes=config.episodes,
                                    max_steps=config.max_steps or 100_000, env_steps_per_step=config.action_repeat,
                                    eval_episodes=config.eval_episodes,
                                    desc="episodes per run" if len(batches) == 1 else f"α = {step_size_text(batch[0].alpha)}",
                                    env_steps_before=before["env_steps"], episodes_before=before["episodes"]))
    if len(parts) == 1:
        return agents, parts[0]
    stats = EpisodeStats(sum(p.stats.n_runs for p in parts), config.episodes)
    stats.returns = torch.cat([p.stats.returns for p in parts])
    stats.lengths = torch.cat([p.stats.lengths for p in parts])
    stats.finished = torch.cat([p.stats.finished for p in parts])
    stats.steps = sum(p.stats.steps for p in parts)
    history = torch.cat([p.history for p in parts]) if parts[0].history is not None else None
    greedy = torch.cat([p.greedy for p in parts]) if parts[0].greedy is not None else None
    probe = GreedyProbe.cat([p.probe for p in parts]) if parts[0].probe is not None else None
    return agents, EpisodicTraining(stats, history, greedy, probe, parts[-1].progress)


def report(config: Config, run: RunDir, settings: list[Setting], agents, training: EpisodicTraining) -> dict:
    """Curves, probabilities, metrics and summary numbers (components.io.policy_gradient)."""
    method = "REINFORCE with baseline" if config.baseline else "REINFORCE"
    return report_policy_gradient(run, agents, training.stats, settings, title=f"{method}: {config.task}",
                                  history=training.history, greedy_returns=training.greedy, probe=training.probe,
                                  video_policy=agents.acting if config.video else None,
                                  video_steps=config.max_steps or 1000)


def main(argv: list[str] | None = None) -> dict:
    """Run the recipe with command-line arguments ``argv`` (default: ``sys.argv[1:]``); returns the summary."""
    config = parse_config(Config, argv)
    seed_everything(config.seed)
    settings = config.settings()
    with RunDir.create("reinforce", config) as run:
        agents, training = train(config, run, settings)
        results = report(config, run, settings, agents, training)
        return run.write_summary(env_steps=training.progress["env_steps"], episodes=training.stats.total_episodes,
                                 runs_per_setting=config.runs,
                                 episodes_per_run=config.episodes, baseline=config.baseline, gamma=agents.gamma,
                                 runs_independent=True,  # every run has parameters of its own (tables, per-run networks)
                                 **results)


if __name__ == "__main__":
    main()
