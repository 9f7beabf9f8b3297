"""What the policy-gradient recipes (``reinforce`` and ``actor_critic``) write about their runs.

The runs of one batch are split into consecutive blocks of equal size, one per *setting* (a step size, or a
pair of actor and critic step sizes); :class:`Setting` names them. The report
(:func:`report_policy_gradient`) draws the return of every episode, mean ± standard error over a setting's
runs, against the optimum ``v*`` where it is known (the short corridor's ``−(6 + 4√2)``, a finite MDP's value
iteration), the learned action probabilities (the corridor: ``π(right)`` per episode against
``p* = 2 − √2``; a table: run 0's most probable action in every state, drawn on the grid; a network or a
tile-coded policy: ``π(·|s)`` at the states of every run's greedy episode, :class:`GreedyProbe`), one metrics row per
episode, the headline numbers (the mean return of the last episodes per setting, with its standard error; the
exact value ``J(θ)`` of the learned stochastic policies on finite MDPs; greedy returns) and the final
checkpoint. :class:`PolicyProgress` follows the training (``on_episode_end``): progress, the probability
history, and checkpoints every minute and when the run is stopped; :func:`train_episodic` is the training of
whole episodes both recipes run (REINFORCE; actor-critic with λ-returns on a network).

``--device`` (:class:`~components.io.config.DeviceConfig`): the learner -- the actor, the critic, the losses,
the optimizers' state -- is on the device (:meth:`PolicyAgents.to
<components.loops.policy_agents.PolicyAgents.to>`), the envs on the CPU. The episodes of :func:`train_episodic`,
the greedy evaluations, the probe and the video are played there by the acting copy of the actor
(``agents.acting``; the actor itself on the CPU); what moves when is said in
:mod:`components.loops.episodic` (whole episodes) and :mod:`components.loops.actor_critic` (online).
"""

from __future__ import annotations

import dataclasses
import math
from typing import ClassVar, Literal

import torch

from components.functional import standard_error
from components.io.config import DeviceConfig, check_counts
from components.io.plots import plot_curves
from components.loops.episodes import EpisodeStats
from components.loops.episodic import play_episodes, run_episodic_policy_gradient
from components.loops.evaluation import evaluate_policy
from components.loops.online import CHECKPOINT_EVERY_S
from components.loops.devices import ACTING_DEVICE
from components.loops.policy_agents import CPU_ONLY_KINDS, policy_kind
from components.modules.policies import policy_probabilities
from components.planning import SHORT_CORRIDOR_OPTIMAL_P, SHORT_CORRIDOR_OPTIMAL_VALUE, policy_objective
from components.text import format_table

__all__ = ["PolicyGradientConfig", "BOOK_P_RIGHT", "Setting", "PolicyProgress", "report_policy_gradient", "step_size_text", "FINAL_EPISODES",
           "ActorCriticSetting", "OnlinePolicyProgress", "GreedyProbe", "evaluate_learned_policy", "EpisodicTraining",
           "train_episodic"]

FINAL_EPISODES = 100
"""The headline return is the mean over each run's last this many episodes (all of them in shorter runs)."""


#: The short corridor's initial π(right) in the book's figures: θ = (−1.47, 1.47), the reference code's start.
BOOK_P_RIGHT = 1.0 / (1.0 + math.exp(2.94))


@dataclasses.dataclass
class PolicyGradientConfig(DeviceConfig):
    """The fields and checks the policy-gradient recipes (``reinforce``, ``actor_critic``) share, ``--device``
    among them (the tile-coded policies of dm-control tasks learn on the CPU: ``auto`` is the CPU there).

    Each recipe subclasses it with its own fields (step sizes, ``--baseline``, ``--lmbda``) and its own
    ``TASK_SETTINGS``: per kind of task (:func:`~components.loops.policy_agents.policy_kind`), the values the
    fields left unset take. :meth:`task_kind` is that kind; ``__post_init__`` fills the shared fields and checks
    them, naming the flag.
    """

    TASK_SETTINGS: ClassVar[dict[str, dict]] = {}

    task: str = "short-corridor"
    """Task: a finite MDP (short-corridor, gridworld-4x3, ...: a softmax table, the corridor's book features), a
    gymnasium classic-control id (CartPole-v1: MLPs) or a dm-control task (cartpole-balance: tile coding)."""

    runs: int | None = None
    """Independent runs per step size, each with parameters of its own (one network per run on CartPole).
    Default: the task's (TASK_SETTINGS)."""

    episodes: int | None = None
    """Budget: episodes per run. Default: the task's (TASK_SETTINGS)."""

    gamma: float | None = None
    """Discount γ in [0, 1]. Default: the task's own on finite MDPs (1 on the corridor and the 4x3 grid), 0.99 elsewhere."""

    p_right: float | None = None
    """Short corridor: the initial π(right) in (0, 1). Default 1/(1 + e^2.94) ≈ 0.050, θ = (−1.47, 1.47)."""

    floor: float | None = None
    """Finite MDPs: the smallest probability ε a two-action softmax may give (PreferenceFloor: preferences raised,
    gradient straight through), as the reference code of the book's Figures 13.1-13.2. Default: 0.05 on the
    corridor (without it α^θ = 2^-9 throws runs to π(right) = 0 or 1, which never leave the corridor), 0 elsewhere."""

    discount_steps: bool = True
    """Weigh step t's actor term by I = γ^t (the book's boxes; the gradient of J = v_π(s_0)); --no-discount-steps
    drops it."""

    optimizer: Literal["sgd", "adam"] | None = None
    """sgd (the book's update; per-run step sizes in one batch) or adam (networks; one step size per batch).
    Default: sgd, adam on gymnasium tasks."""

    max_steps: int | None = None
    """Time limit per episode in agent steps. Default: 10 000 on the corridor, 1000 on other finite MDPs, the
    task's own elsewhere (CartPole-v1: 500; dm-control: 1000 control steps)."""

    hidden: tuple[int, ...] = (64, 64)
    """Networks: hidden-layer widths of the policy and the critic."""

    action_repeat: int | None = None
    """dm-control: control steps per agent step. Default 4."""

    action_bins: int = 3
    """dm-control: values per action dimension (the bounds included) of the discretized actions."""

    tilings: int = 8
    """dm-control: tile coding's number of tilings (over the pairs of observation dimensions)."""

    tiles: int = 8
    """dm-control: tiles per dimension."""

    eval_episodes: int = 1
    """Gymnasium and dm-control: greedy episodes per run after training, whose mean return the summary reports."""

    video: bool = False
    """dm-control tasks: after training, film one episode of run 0's greedy policy as greedy_policy.gif."""

    def task_kind(self) -> str:
        """:func:`~components.loops.policy_agents.policy_kind` of the task (``--task: ...`` for an unknown one)."""
        try:
            return policy_kind(self.task)
        except ValueError as error:
            raise ValueError(f"--task: {error}") from None

    def torch_device(self):
        """``--device`` as a ``torch.device`` (:meth:`DeviceConfig.torch_device`), except that ``auto`` is the CPU
        for a tile-coded policy (:data:`~components.loops.policy_agents.CPU_ONLY_KINDS`), and another device
        is an error there."""
        device = super().torch_device()
        if device == ACTING_DEVICE or self.task_kind() not in CPU_ONLY_KINDS:
            return device
        if self.device.strip().lower() == "auto":
            return ACTING_DEVICE
        raise ValueError(f"--device {self.device!r}: {self.task!r}'s tile-coded policy learns on the CPU only "
                         f"(available for it: cpu)")

    def task_settings(self) -> dict:
        """This recipe's ``TASK_SETTINGS`` for the task's kind."""
        return type(self).TASK_SETTINGS[self.task_kind()]

    def __post_init__(self):
        from components.checks import check_discount, check_interval

        super().__post_init__()
        kind, settings = self.task_kind(), self.task_settings()
        for name, default in (("runs", None), ("episodes", None), ("max_steps", None), ("optimizer", None),
                              ("action_repeat", 1), ("floor", 0.0)):
            if getattr(self, name) is None:
                setattr(self, name, settings.get(name, default))
        check_counts(("--runs", self.runs), ("--episodes", self.episodes), ("--max-steps", self.max_steps),
                     ("--action-repeat", self.action_repeat), ("--tilings", self.tilings), ("--tiles", self.tiles),
                     ("--eval-episodes", self.eval_episodes), *(("--hidden", h) for h in self.hidden))
        if self.gamma is not None:
            check_discount(self.gamma, "--gamma")
        if self.p_right is not None:
            if kind != "corridor":
                raise ValueError(f"--p-right sets the short corridor's initial policy; {self.task!r} starts uniform")
            check_interval(self.p_right, "--p-right", 0, 1, open_low=True, open_high=True)
        if self.floor:
            if kind not in ("corridor", "finite"):
                raise ValueError(f"--floor applies to the softmax policies of finite MDPs; {self.task!r} is not one")
            check_interval(self.floor, "--floor", 0, 0.5)
        if self.optimizer == "adam" and kind != "network":
            raise ValueError(f"--optimizer adam is for networks (one step size per network); {self.task!r} has per-run "
                             f"parameters whose step sizes are weights on the loss with SGD at lr = 1: use sgd")
        if self.video and kind != "tiles":
            raise ValueError(f"--video needs a dm-control task (they render headless); {self.task!r} does not render")
        if self.action_repeat != 1 and kind != "tiles":
            raise ValueError(f"--action-repeat applies to dm-control tasks; {self.task!r} is not one")

    @property
    def initial_p_right(self) -> float:
        """The corridor's initial π(right): ``--p-right``, else the book's :data:`BOOK_P_RIGHT`."""
        return BOOK_P_RIGHT if self.p_right is None else self.p_right


def step_size_text(alpha: float) -> str:
    """``2^-12`` for a power of two, else ``%g``."""
    if alpha > 0:
        exponent = math.log2(alpha)
        if abs(exponent - round(exponent)) < 1e-9:
            return f"2^{int(round(exponent))}"
    return f"{alpha:g}"


@dataclasses.dataclass(frozen=True)
class Setting:
    """One block of runs: the actor's step size and the critic's (0: no baseline)."""

    alpha: float
    alpha_w: float = 0.0

    @property
    def name(self) -> str:
        """Metric-column name, e.g. ``reinforce_2^-13`` or ``baseline_2^-9_w_2^-6``."""
        if self.alpha_w:
            return f"baseline_{step_size_text(self.alpha)}_w_{step_size_text(self.alpha_w)}"
        return f"reinforce_{step_size_text(self.alpha)}"

    @property
    def label(self) -> str:
        """Legend text, e.g. ``REINFORCE α=2^-13`` or ``with baseline α^θ=2^-9, α^w=2^-6``."""
        if self.alpha_w:
            return f"with baseline α^θ={step_size_text(self.alpha)}, α^w={step_size_text(self.alpha_w)}"
        return f"REINFORCE α={step_size_text(self.alpha)}"


class PolicyProgress:
    """``on_episode_end(stats)`` of a policy-gradient loop: records progress in the run folder, the action
    probabilities after every episode (:meth:`history`, corridor and tables), and keeps a checkpoint of the
    agents (every ``every_s`` seconds and when the run is stopped early; :meth:`save` writes it).

    Args:
        run_dir: the run's :class:`~components.io.RunDir`.
        agents: the :class:`~components.loops.policy_agents.PolicyAgents` trained.
        env_steps_per_step: env steps one agent step counts (the action repeat).
        env_steps_before, episodes_before: progress of earlier parts of the same run (added).
    """

    def __init__(self, run_dir, agents, *, env_steps_per_step: int, env_steps_before: int = 0,
                 episodes_before: int = 0, every_s: float = CHECKPOINT_EVERY_S):
        self.run_dir, self.agents = run_dir, agents
        self.env_steps_per_step = int(env_steps_per_step)
        self.env_steps_before, self.episodes_before = int(env_steps_before), int(episodes_before)
        self.stats = None
        self._history: list[torch.Tensor] = []
        run_dir.keep(self.save, every_s=every_s)

    def __call__(self, stats) -> None:
        self.stats = stats
        if self.agents.kind == "corridor":  # π(right) of every run after this episode
            self._history.append(self.agents.probabilities()[:, 1].clone())
        self.run_dir.record_progress(**self.progress())

    def history(self) -> torch.Tensor | None:
        """``[n_runs, episodes]``: π(right) after every episode (the corridor), else None."""
        return torch.stack(self._history, -1) if self._history else None

    def progress(self) -> dict:
        """``env_steps`` (the steps of the runs' episodes: a run that has finished its episode waits unstepped)
        and ``episodes`` so far, earlier parts included."""
        steps = int(self.stats.lengths.sum()) if self.stats is not None else 0
        episodes = self.stats.total_episodes if self.stats is not None else 0
        return {"env_steps": self.env_steps_before + steps * self.env_steps_per_step,
                "episodes": self.episodes_before + episodes}

    def save(self) -> dict:
        state = self.agents.state_dict()
        if self.stats is not None:
            state["episode_stats"] = self.stats.state_dict()
        history = self.history()
        if history is not None:
            state["p_right"] = history
        self.run_dir.save_checkpoint(state)
        return self.progress()


# ----------------------------------------------------------------------------- the learned action probabilities
@dataclasses.dataclass
class GreedyProbe:
    """The learned action probabilities ``π(·|s)`` at the states of one greedy episode of every run.

    A finite MDP's policy is a table to print; a network's or a tile-coded policy's is not. The states its own
    greedy episode visits are where its probabilities matter (the states it will see), so they are the probe
    set: every run plays one episode with its most probable action (:func:`play_episodes` with ``greedy=True``),
    and ``π(·|S_t)`` of its stochastic policy is read at every step. A run that learned prefers one action
    clearly in most of those states; one that did not stays near uniform.

    Attributes:
        observations: ``[n_runs, T, D]`` the states of the greedy episodes (``T`` the longest).
        probabilities: ``[n_runs, T, A]`` ``π(·|S_t)`` at them.
        mask: ``[n_runs, T]`` True at each run's steps (False after its episode ended).
    """

    observations: torch.Tensor
    probabilities: torch.Tensor
    mask: torch.Tensor

    @classmethod
    def record(cls, agents, max_steps: int) -> "GreedyProbe":
        """One greedy episode of every run of ``agents`` (at most ``max_steps`` agent steps) and ``π(·|S_t)`` at its
        states, both by the acting copy (``agents.acting``, on the CPU: keep it in sync with the learner)."""
        trajectory, mask = play_episodes(agents.env, agents.acting, max_steps, greedy=True)
        with torch.no_grad():
            probabilities = policy_probabilities(agents.acting, trajectory)
        observations = trajectory.get("observation")
        observations = observations.reshape(*mask.shape, -1).float()
        return cls(observations, probabilities.float(), mask)

    @classmethod
    def cat(cls, probes: list["GreedyProbe"]) -> "GreedyProbe":
        """The probes of consecutive blocks of runs as one (episodes padded to the longest, masked)."""
        steps = max(p.mask.shape[1] for p in probes)

        def pad(x: torch.Tensor, value) -> torch.Tensor:
            extra = steps - x.shape[1]
            if not extra:
                return x
            return torch.cat([x, x.new_full((x.shape[0], extra, *x.shape[2:]), value)], 1)

        return cls(torch.cat([pad(p.observations, 0.0) for p in probes]),
                   torch.cat([pad(p.probabilities, 0.0) for p in probes]),
                   torch.cat([pad(p.mask, False) for p in probes]))

    def _per_run_mean(self, values: torch.Tensor) -> torch.Tensor:
        mask = self.mask.to(values.dtype)
        return (values * mask).sum(-1) / mask.sum(-1).clamp(min=1)

    def greedy_probability(self) -> torch.Tensor:
        """``[n_runs]`` the mean over each run's probe states of ``max_a π(a|s)``: 1 for a deterministic policy, ``1/A`` for a uniform one."""
        return self._per_run_mean(self.probabilities.max(-1).values)

    def entropy(self) -> torch.Tensor:
        """``[n_runs]`` the mean over each run's probe states of ``H(π(·|s)) = −Σ_a π log π`` (nats; ``ln A`` uniform)."""
        return self._per_run_mean(-torch.special.xlogy(self.probabilities, self.probabilities).sum(-1))

    def csv_text(self, run_labels: list[str], action_labels: list[str]) -> str:
        """One row per run and step of its greedy episode: the run's setting, the step, the observation and ``π(·|s)``."""
        import csv
        import io

        buffer = io.StringIO()
        writer = csv.writer(buffer)
        writer.writerow(["run", "setting", "step", *(f"observation_{d}" for d in range(self.observations.shape[-1])),
                         *(f"p_{a}" for a in action_labels)])
        for run, label in enumerate(run_labels):
            for step in self.mask[run].nonzero().flatten().tolist():
                writer.writerow([run, label, step, *(f"{x:.5g}" for x in self.observations[run, step].tolist()),
                                 *(f"{p:.5f}" for p in self.probabilities[run, step].tolist())])
        return buffer.getvalue()


def evaluate_learned_policy(agents, *, episodes: int, max_steps: int) -> tuple[torch.Tensor, GreedyProbe]:
    """``(greedy returns [n_runs], probe)``: the mean return of ``episodes`` greedy episodes of every run
    (:func:`~components.loops.evaluate_policy`) and the :class:`GreedyProbe` of its learned probabilities, played
    by the acting copy (``agents.acting``) in the CPU env."""
    returns = evaluate_policy(agents.env, agents.acting, episodes=episodes, max_steps=max_steps).mean(1)
    return returns, GreedyProbe.record(agents, max_steps)


@dataclasses.dataclass
class EpisodicTraining:
    """What :func:`train_episodic` returns: the episode statistics, the π(right) history (the corridor; else
    None), the greedy returns and :class:`GreedyProbe` (tasks without a model; else None) and the progress
    (``env_steps``, ``episodes``, earlier blocks included)."""

    stats: EpisodeStats
    history: torch.Tensor | None
    greedy: torch.Tensor | None
    probe: GreedyProbe | None
    progress: dict


def train_episodic(run, agents, loss, optimizers, *, episodes: int, max_steps: int, env_steps_per_step: int = 1,
                   eval_episodes: int = 1, desc: str = "episodes per run", env_steps_before: int = 0,
                   episodes_before: int = 0) -> EpisodicTraining:
    """Train a batch of policy-gradient agents on whole episodes, as the recipes do: a progress bar,
    :func:`~components.loops.run_episodic_policy_gradient` with a :class:`PolicyProgress` (checkpoints, the
    probability history), the final checkpoint, then the greedy evaluation where the task has no model. The
    acting copy (``agents.acting``) plays the episodes; the trajectories go to ``agents.device`` for the update.

    Args:
        run: the :class:`~components.io.RunDir`.
        agents: the :class:`~components.loops.policy_agents.PolicyAgents`.
        loss, optimizers: the loss module over whole episodes (``PolicyGradientLoss``, ``ActorCriticLoss(lmbda=)``)
            and its optimizers.
        episodes: episodes per run.
        max_steps: the longest episode (training and evaluation).
        env_steps_per_step: env steps per agent step (dm-control's action repeat).
        eval_episodes: greedy episodes per run after training.
        desc: the progress bar's label.
        env_steps_before, episodes_before: the progress of earlier blocks of runs trained in the same run folder.
    """
    bar = run.progress(total=episodes, desc=desc, unit="ep")
    tracker = PolicyProgress(run, agents, env_steps_per_step=env_steps_per_step, env_steps_before=env_steps_before,
                             episodes_before=episodes_before)
    stats = run_episodic_policy_gradient(agents.env, agents.actor, loss, optimizers, episodes=episodes,
                                         max_steps=max_steps, progress=bar, on_episode_end=tracker,
                                         acting_actor=agents.acting, device=agents.device)
    bar.close()
    tracker.save()
    greedy = probe = None
    if agents.kind in ("network", "tiles"):
        greedy, probe = evaluate_learned_policy(agents, episodes=eval_episodes, max_steps=max_steps)
    return EpisodicTraining(stats, tracker.history(), greedy, probe, tracker.progress())


def optimum(agents) -> tuple[float | None, float | None]:
    """``(v*, p*)``: the optimal value of the start where it is known, and the corridor's best π(right)."""
    if agents.kind == "corridor":
        return SHORT_CORRIDOR_OPTIMAL_VALUE, SHORT_CORRIDOR_OPTIMAL_P
    if agents.kind == "finite":
        from components.io.reporting import OptimalPolicyCheck

        return OptimalPolicyCheck(agents.env.model, gamma=agents.gamma).optimal_value, None
    return None, None


def _blocks(values: torch.Tensor, settings: list[Setting]) -> dict[Setting, torch.Tensor]:
    runs = values.shape[0] // len(settings)
    return {s: values[k * runs:(k + 1) * runs] for k, s in enumerate(settings)}


def exact_values(agents) -> torch.Tensor | None:
    """``J(θ)`` ``[n_runs]`` of every run's stochastic policy on the task's model (finite MDPs), else None."""
    probabilities = agents.probabilities()
    if probabilities is None:
        return None
    model = agents.env.model
    if agents.kind == "corridor":  # one row for every state
        probabilities = probabilities.unsqueeze(-2).expand(-1, model.n_states, -1)
    try:
        return policy_objective(model, probabilities.double(), agents.gamma)
    except ValueError:  # an improper policy with γ = 1 (never reaches the goal from some state)
        return None


#: The action names of the gymnasium tasks the recipes run (gymnasium's documentation); others are numbered.
GYM_ACTION_NAMES = {"CartPole-v1": ("push left", "push right"), "Acrobot-v1": ("torque −1", "torque 0", "torque +1"),
                    "MountainCar-v0": ("push left", "no push", "push right")}


def action_labels(agents) -> list[str]:
    """The names of ``agents``' discrete actions: gymnasium's, a discretized dm-control action's value
    (``u=-1``, ``u=(0, 1)``), else ``action k``."""
    from torchrl.envs import TransformedEnv

    from components.envs.discretize import JointActionDiscretizer

    if agents.task in GYM_ACTION_NAMES and len(GYM_ACTION_NAMES[agents.task]) == agents.n_actions:
        return list(GYM_ACTION_NAMES[agents.task])
    if isinstance(agents.env, TransformedEnv):
        transforms = getattr(agents.env.transform, "transforms", [agents.env.transform])
        for transform in transforms:
            if isinstance(transform, JointActionDiscretizer):
                rows = transform.table.tolist()
                return [f"u={row[0]:g}" if len(row) == 1 else "u=(" + ", ".join(f"{v:g}" for v in row) + ")"
                        for row in rows]
    return [f"action {a}" for a in range(agents.n_actions)]


def plot_greedy_probe(probe: GreedyProbe, settings: list[Setting], actions: list[str], title: str,
                      first_steps: int = 100):
    """Left: ``π(·|S_t)`` along the first ``first_steps`` steps of the greedy episode of the first run of the first
    setting, stacked; right: the histogram of ``max_a π(a|s)`` over every run's probe states, one per setting (how
    sure the policies are)."""
    import matplotlib.pyplot as plt
    import numpy as np

    fig, (left, right) = plt.subplots(1, 2, figsize=(11, 4))
    steps = min(int(probe.mask[0].sum()), first_steps)
    left.stackplot(np.arange(steps), probe.probabilities[0, :steps].T.numpy(), labels=actions, alpha=0.8, step="post")
    left.set(xlabel=f"step t of the greedy episode (its first {steps} of {int(probe.mask[0].sum())})",
             ylabel="π(a | S_t)", ylim=(0, 1), xlim=(0, max(steps - 1, 1)), title=f"run 0 of {settings[0].label}")
    left.legend(loc="upper right", fontsize="small")
    runs = probe.mask.shape[0] // len(settings)
    bins = np.linspace(1.0 / len(actions), 1.0, 21)
    for k, setting in enumerate(settings):
        block = slice(k * runs, (k + 1) * runs)
        sure = probe.probabilities[block].max(-1).values[probe.mask[block]]
        right.hist(sure.numpy(), bins=bins, histtype="step", linewidth=1.5, density=True, label=setting.label)
    right.set(xlabel="max_a π(a | s) at the greedy episodes' states", ylabel="density",
              title=f"all {probe.mask.shape[0]} runs")
    right.legend(loc="upper left", fontsize="small")
    fig.suptitle(f"{title}: learned action probabilities")
    fig.tight_layout()
    return fig


def report_policy_gradient(run, agents, stats, settings: list[Setting], *, title: str, history=None,
                           greedy_returns: torch.Tensor | None = None, probe: GreedyProbe | None = None,
                           video_policy=None, video_steps: int = 1000) -> dict:
    """The figures, metrics rows, printed table, checkpoint and headline numbers of a policy-gradient run.

    Args:
        run: the :class:`~components.io.RunDir`.
        agents: the trained :class:`~components.loops.policy_agents.PolicyAgents` (all settings' runs in one
            batch; for a network trained setting by setting, the last one's: only its env is used, for video).
        stats: the :class:`~components.loops.EpisodeStats` of all runs, blocks of runs in ``settings`` order.
        settings: the settings, one per block.
        title: the figures' title.
        history: ``[n_runs, episodes]`` π(right) after every episode (the corridor), or None.
        greedy_returns: ``[n_runs]`` the greedy policy's returns (tasks without a model), or None. The corridor
            has none to give: each of its deterministic policies never reaches the goal (Example 13.1's point),
            so its headline is the exact value ``J(θ)`` of the stochastic policy learned.
        probe: the :class:`GreedyProbe` of all runs (tasks without a model), or None: drawn as
            ``action_probabilities.png`` (:func:`plot_greedy_probe`), written as ``action_probabilities.csv``, and
            summarised per setting as the mean ``max_a π(a|s)`` and entropy at the probe states.
        video_policy: film one episode of this policy on ``agents.env`` (dm-control; ``--video``), or None.

    Returns:
        the summary numbers (a dict for :meth:`RunDir.write_summary`), without ``env_steps``.
    """
    returns = stats.completed_returns().float()
    episodes = returns.shape[1]
    x = torch.arange(1, episodes + 1)
    by_setting = _blocks(returns, settings)
    v_star, p_star = optimum(agents)

    fig = plot_curves(x, {s.label: r for s, r in by_setting.items()}, "episode",
                      f"return of the episode (mean ± s.e. over {len(next(iter(by_setting.values())))} runs)", title)
    if v_star is not None:
        fig.axes[0].axhline(v_star, color="black", linestyle="--", linewidth=1, label=f"v* = {v_star:.3g}")
        fig.axes[0].legend(loc="lower right")
    run.save_figure(fig, "returns.png")

    p_by_setting = _blocks(history, settings) if history is not None else {}
    if p_by_setting:
        fig = plot_curves(x, {s.label: p for s, p in p_by_setting.items()}, "episode", "π(right) after the episode",
                          title)
        fig.axes[0].axhline(p_star, color="black", linestyle="--", linewidth=1, label=f"p* = 2 − √2 ≈ {p_star:.3f}")
        fig.axes[0].set_ylim(0, 1)
        fig.axes[0].legend(loc="lower right")
        run.save_figure(fig, "action_probabilities.png")
    elif agents.kind == "finite":
        probabilities = agents.probabilities()
        from components.envs import make_env

        single = make_env(agents.task)
        try:
            from components.planning import policy_state_values

            values = policy_state_values(single.model, probabilities[0].double(), agents.gamma)
        except ValueError:
            values = None
        fig = single.render(values=values, policy=probabilities[0].argmax(-1),
                            title=f"run 0 of {settings[0].label}: most probable action, v_π")
        run.save_figure(fig, "action_probabilities.png")
        run.save_text("action_probabilities.txt", format_table(
            [[single.model.state_names[s] if single.model.state_names else s,
              *[f"{p:.3f}" for p in probabilities[0, s].tolist()]] for s in range(probabilities.shape[1])],
            ["state", *(single.model.action_names or [str(a) for a in range(probabilities.shape[-1])])]))
    elif probe is not None:
        actions = action_labels(agents)
        run.save_figure(plot_greedy_probe(probe, settings, actions, title), "action_probabilities.png")
        runs = probe.mask.shape[0] // len(settings)
        run.save_text("action_probabilities.csv",
                      probe.csv_text([s.name for s in settings for _ in range(runs)], actions))

    for k in range(episodes):
        row = {"episode": k + 1}
        for s, r in by_setting.items():
            row[f"return_{s.name}"] = r[:, k].mean().item()
            row[f"return_{s.name}_se"] = standard_error(r[:, k])
        for s, p in p_by_setting.items():
            row[f"p_right_{s.name}"] = p[:, k].mean().item()
        run.log(**row)

    values = exact_values(agents)
    values_by_setting = _blocks(values, settings) if values is not None else {}
    greedy_by_setting = _blocks(greedy_returns, settings) if greedy_returns is not None else {}
    sure_by_setting = _blocks(probe.greedy_probability(), settings) if probe is not None else {}
    entropy_by_setting = _blocks(probe.entropy(), settings) if probe is not None else {}
    window = min(FINAL_EPISODES, episodes)
    results, rows = {}, []
    for s, r in by_setting.items():
        final, area = r[:, -window:].mean(1), r.mean(1)
        results[f"final_mean_return_{s.name}"], results[f"final_mean_return_{s.name}_se"] = final.mean().item(), standard_error(final)
        results[f"mean_return_{s.name}"], results[f"mean_return_{s.name}_se"] = area.mean().item(), standard_error(area)
        row = [s.label, f"{final.mean():.2f} ± {standard_error(final):.2f}", f"{area.mean():.2f} ± {standard_error(area):.2f}"]
        if s in p_by_setting:
            p = p_by_setting[s][:, -1]
            results[f"final_p_right_{s.name}"], results[f"final_p_right_{s.name}_se"] = p.mean().item(), standard_error(p)
            results[f"min_p_right_{s.name}"] = p_by_setting[s].min().item()
            row.append(f"{p.mean():.3f} ± {standard_error(p):.3f}")
        if s in values_by_setting:
            v = values_by_setting[s]
            results[f"policy_value_{s.name}"], results[f"policy_value_{s.name}_se"] = v.mean().item(), standard_error(v)
            row.append(f"{v.mean():.3f} ± {standard_error(v):.3f}")
        if s in greedy_by_setting:
            g = greedy_by_setting[s].double()
            results[f"greedy_return_{s.name}"], results[f"greedy_return_{s.name}_se"] = g.mean().item(), standard_error(g)
            row.append(f"{g.mean():.1f} ± {standard_error(g):.1f}")
        if s in sure_by_setting:
            sure, entropy = sure_by_setting[s].double(), entropy_by_setting[s].double()
            results[f"greedy_action_probability_{s.name}"] = sure.mean().item()
            results[f"greedy_action_probability_{s.name}_se"] = standard_error(sure)
            results[f"policy_entropy_{s.name}"], results[f"policy_entropy_{s.name}_se"] = entropy.mean().item(), standard_error(entropy)
            row.append(f"{sure.mean():.3f} ± {standard_error(sure):.3f}")
        rows.append(row)
    headers = ["setting", f"return, last {window} episodes", f"return, all {episodes} episodes"]
    headers += ["final π(right)"] * bool(p_by_setting) + ["J(θ) exact"] * bool(values_by_setting)
    headers += ["greedy return"] * bool(greedy_by_setting) + ["max_a π(a|s), greedy states"] * bool(sure_by_setting)
    print(f"\n{title}: mean ± s.e. over runs")
    print(format_table(rows, headers))
    if v_star is not None:
        results["optimal_value"] = v_star
        print(f"optimum v* = {v_star:.4f}" + (f" at p* = {p_star:.4f}" if p_star is not None else ""))
    if p_star is not None:
        results["optimal_p_right"] = p_star
    if video_policy is not None:
        from components.io.video import record_episode

        print(f"video: {record_episode(agents.env, video_policy, run.path / 'greedy_policy.gif', max_steps=video_steps)}")
    print(f"(outputs in {run.path})")
    results["settings"] = [dataclasses.asdict(s) | {"name": s.name} for s in settings]
    return results


# ----------------------------------------------------------------------------- online (actor-critic) runs
@dataclasses.dataclass(frozen=True)
class ActorCriticSetting(Setting):
    """One block of actor-critic runs: α^θ, α^w and the traces' λ (None: the one-step update of §13.5)."""

    lmbda: float | None = None

    @property
    def name(self) -> str:
        """Metric-column name, e.g. ``ac_2^-4_w_2^-3`` or ``ac_lambda_0.9_2^-4_w_2^-3``."""
        method = "ac" if self.lmbda is None else f"ac_lambda_{self.lmbda:g}"
        return f"{method}_{step_size_text(self.alpha)}_w_{step_size_text(self.alpha_w)}"

    @property
    def label(self) -> str:
        """Legend text, e.g. ``one-step α^θ=0.1, α^w=0.2`` or ``λ=0.9 α^θ=0.1, α^w=0.2``."""
        method = "one-step" if self.lmbda is None else f"λ={self.lmbda:g}"
        return f"{method} α^θ={step_size_text(self.alpha)}, α^w={step_size_text(self.alpha_w)}"


class OnlinePolicyProgress(PolicyProgress):
    """:class:`PolicyProgress` for an online loop (``run_online_actor_critic``), whose runs end their episodes
    at different steps: π(right) (the corridor) is recorded for each run when that run ends an episode, so
    :meth:`history` is ``[n_runs, episodes]`` as the episodic loop's (NaN where a run has not got there), and
    :meth:`progress` counts each run's episodes up to its budget."""

    def __init__(self, run_dir, agents, *, episodes: int, **kwargs):
        super().__init__(run_dir, agents, **kwargs)
        self._p = torch.full((agents.n_runs, int(episodes)), float("nan")) if agents.kind == "corridor" else None
        self._seen = torch.zeros(agents.n_runs, dtype=torch.long)

    def __call__(self, stats) -> None:
        self.stats = stats
        if self._p is not None:
            finished = stats.finished.clamp(max=self._p.shape[1])
            ended = (finished > self._seen).nonzero().flatten()
            if len(ended):
                self._p[ended, finished[ended] - 1] = self.agents.probabilities()[ended, 1].to(self._p.dtype)
            self._seen = finished
        self.run_dir.record_progress(**self.progress())

    def history(self) -> torch.Tensor | None:
        return self._p

    def progress(self) -> dict:
        """As :meth:`PolicyProgress.progress`, without the episodes a run plays past its budget while it waits for
        the others (they are not learned from, nor recorded)."""
        progress = super().progress()
        if self.stats is not None:
            progress["episodes"] = self.episodes_before + int(self.stats.finished.clamp(max=self.stats.max_episodes).sum())
        return progress

