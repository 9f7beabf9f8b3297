"""TD prediction: TD(0) vs Monte-Carlo, n-step TD and TD(λ) on the random walks (notes 001-004; S&B ch. 6, 7, 12).

The update rules, each a gradient step of ½ (target − V(S_t))² (components.objectives)::

    TD(0)                V(S_t) ← V(S_t) + α [R_{t+1} + γ V(S_{t+1}) − V(S_t)]    after every step   (§6.1)
    constant-α MC        V(S_t) ← V(S_t) + α [G_t − V(S_t)]                       after the episode  (§6.1)
    n-step TD            V(S_τ) ← V(S_τ) + α [G_{τ:τ+n} − V(S_τ)]                 online, τ = t−n+1  (§7.1)
    offline λ-return     V(S_t) ← V(S_t) + α [G^λ_t − V(S_t)]                     after the episode  (§12.1)
    true online TD(λ)    dutch traces, θ ← θ + α(δ + V − V_old) e − α(V − V_old) x  every step      (§12.5)

`--experiment` picks a figure of the book:

* td-vs-mc (default): Example 6.2, right panel: RMS error over the 5-state walk vs episodes, TD(0) with
  α ∈ {0.05, 0.1, 0.15} against constant-α MC with α ∈ {0.01, ..., 0.04}, 100 runs.
* nstep: Figure 7.2: the 19-state walk, RMS error averaged over the first 10 episodes vs α, one curve per n.
* lambda: Figures 12.3 and 12.8: the same for the offline λ-return algorithm and true online TD(λ), per λ.

Every method and step size learns from the same episodes of each run (runs differ), and the whole sweep --
all n or λ, all α, all runs -- is one batch: tables of batch shape [n or λ, α, runs] with the step sizes
folded into the loss (``step_size``) or the trace updater. The policy never changes, so each run's
episodes are sampled first and then replayed to the learners in order; online updates stay online::

    python -m recipes td_prediction
    python -m recipes td_prediction --experiment nstep
    python -m recipes td_prediction --experiment lambda --runs 20
"""

from __future__ import annotations

import dataclasses
from typing import Literal

import torch
from torchrl.collectors import Collector

from components.data.episodes import collect_episodes
from components.envs import TASKS
from components.functional import td_errors
from components.modules import VTable
from components.objectives.prediction import MCPredictionLoss, TDPredictionLoss, n_step_transitions
from components.objectives.traces import TrueOnlineTDLambda
from components.io import FiniteTaskConfig, RunDir, parse_config, plot_curves
from components.loops import seed_everything
from components.functional import rms_error, standard_error
from components.planning import random_policy_task
from components.loops.collection import NO_POLICY_TRANSFORMS
from components.loops.threads import single_thread

DEFAULTS = {"td-vs-mc": ("random-walk-5", 100, 100, 0.5), "nstep": ("random-walk-19", 10, 100, 0.0),
            "lambda": ("random-walk-19", 10, 50, 0.0)}  # task, episodes, runs, initial value


@dataclasses.dataclass
class Config(FiniteTaskConfig):
    """TD(0) vs MC, n-step TD, offline λ-return and true online TD(λ) on a built-in finite MDP."""

    experiment: Literal["td-vs-mc", "nstep", "lambda"] = "td-vs-mc"
    """Which figure: td-vs-mc (Example 6.2), nstep (Figure 7.2), lambda (Figures 12.3 and 12.8)."""

    task: str = ""
    """Finite-MDP task whose episodes terminate. Default: random-walk-5 for td-vs-mc, random-walk-19 otherwise."""

    episodes: int | None = None
    """Budget: episodes per run. Default: 100 for td-vs-mc, 10 (the book's) for nstep and lambda."""

    runs: int | None = None
    """Independent runs, one batch. Default: 100 (the book's), 50 for lambda (the book: 100)."""

    init: float | None = None
    """Initial value of every state. Default: 0.5 for td-vs-mc (the book's), 0 otherwise."""

    td_alphas: tuple[float, ...] = (0.05, 0.1, 0.15)
    """td-vs-mc: step sizes of TD(0)."""

    mc_alphas: tuple[float, ...] = (0.01, 0.02, 0.03, 0.04)
    """td-vs-mc: step sizes of constant-α MC."""

    first_visit: bool = False
    """td-vs-mc: first-visit MC instead of every-visit MC."""

    alphas: tuple[float, ...] = (0.0, 0.02, 0.05, 0.1, 0.15, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0)
    """nstep and lambda: the step sizes swept."""

    ns: tuple[int, ...] = (1, 2, 4, 8, 16, 32, 64, 128, 256, 512)
    """nstep: the values of n."""

    lambdas: tuple[float, ...] = (0.0, 0.4, 0.8, 0.9, 0.95, 0.975, 0.99, 1.0)
    """lambda: the values of λ."""

    def __post_init__(self):
        from components.checks import check_finite_number
        from components.io.config import check_tables_fit

        task, episodes, runs, init = DEFAULTS[self.experiment]
        self.task = self.task or task
        self.episodes = episodes if self.episodes is None else self.episodes
        self.runs = runs if self.runs is None else self.runs
        self.init = init if self.init is None else self.init
        super().__post_init__()
        if self.episodes < 1 or self.runs < 1:
            raise ValueError(f"--episodes and --runs must be at least 1, got {self.episodes} and {self.runs}")
        for flag, values in (("--td-alphas", self.td_alphas), ("--mc-alphas", self.mc_alphas), ("--alphas", self.alphas)):
            if not values or any(not 0 <= a <= 1 for a in values):
                raise ValueError(f"{flag} must be step sizes in [0, 1], got {values}")
        if not self.ns or any(n < 1 for n in self.ns) or not self.lambdas or any(not 0 <= lam <= 1 for lam in self.lambdas):
            raise ValueError(f"--ns must be integers >= 1 and --lambdas in [0, 1], got {self.ns} and {self.lambdas}")
        if TASKS[self.task].max_steps is not None:
            raise ValueError(f"--task {self.task} ends its episodes by a time limit: the true values need terminating episodes")
        check_finite_number(self.init, "--init")
        check_tables_fit("--runs", self.runs, self.task, "S")


def build(config: Config):
    """The random walk, its random policy, the discount and the policy's exact values (float32, as the tables)."""
    env, gamma, policy, true_values = random_policy_task(config.task, config.runs, seed=config.seed, gamma=config.gamma)
    return env, gamma, policy, true_values.float()


def train(config: Config, run: RunDir, env, gamma, policy, true_values) -> dict:
    """Run ``config.experiment`` (td-vs-mc, nstep or lambda): the RMS errors of every method, step size and
    n or λ, per run (td-vs-mc logs one metrics row per episode as it goes)."""
    errors_of = lambda table: rms_error(table.detach(), true_values, ~env.model.terminal)  # noqa: E731  RMS per run
    experiment = {"td-vs-mc": td_vs_mc, "nstep": nstep, "lambda": lambdas}[config.experiment]
    return experiment(config, run, env, policy, gamma, env.n_states, errors_of)


def report(config: Config, run: RunDir, trained: dict) -> dict:
    """The experiment's figure, its table of errors and the summary numbers (report_td_vs_mc or report_sweep)."""
    if config.experiment == "td-vs-mc":
        return report_td_vs_mc(run, config, **trained)
    return report_sweep(run, config, **trained)


def main(argv: list[str] | None = None) -> dict:
    """Run the recipe with command-line arguments argv (default: sys.argv[1:]); returns the summary."""
    config = parse_config(Config, argv)
    seed_everything(config.seed)
    env, gamma, policy, true_values = build(config)
    with single_thread(), RunDir.create("td_prediction", config) as run:  # small tensors: one thread is faster
        trained = train(config, run, env, gamma, policy, true_values)
        return run.write_summary(runs=config.runs, gamma=gamma, experiment=config.experiment,
                                 **report(config, run, trained))


# ------------------------------------------------------------------------------ Example 6.2: TD(0) vs MC
def td_vs_mc(config, run, env, policy, gamma, S, errors_of) -> dict:
    td_alphas, mc_alphas = torch.tensor(config.td_alphas), torch.tensor(config.mc_alphas)
    V_td = VTable(S, batch_shape=[len(td_alphas), config.runs], init=config.init)  # [α, runs, S]
    V_mc = VTable(S, batch_shape=[len(mc_alphas), config.runs], init=config.init)
    td_loss = TDPredictionLoss(V_td, gamma=gamma, step_size=td_alphas[:, None])  # one α per table row
    mc_loss = MCPredictionLoss(V_mc, gamma=gamma, first_visit=config.first_visit, step_size=mc_alphas[:, None])
    td_opt, mc_opt = torch.optim.SGD(V_td.parameters(), lr=1.0), torch.optim.SGD(V_mc.parameters(), lr=1.0)
    td_err = torch.zeros(len(td_alphas), config.runs, config.episodes + 1)
    mc_err = torch.zeros(len(mc_alphas), config.runs, config.episodes + 1)
    td_err[..., 0], mc_err[..., 0] = errors_of(V_td.table), errors_of(V_mc.table)
    env_steps, bar = 0, run.progress(total=config.episodes, desc="episodes")
    for episode in range(1, config.episodes + 1):
        batch = collect_episodes(env, policy, max_steps=100_000)  # [runs, T], one episode per run
        env_steps += int(batch["collector", "mask"].sum())
        td_batch = batch.expand(len(td_alphas), *batch.shape)
        for t in range(batch.shape[-1]):  # TD(0): one update per transition, online
            td_opt.zero_grad()
            td_loss(td_batch[..., t:t + 1])["loss_td"].backward()
            td_opt.step()
        mc_opt.zero_grad()  # MC: one update once the episode is over
        mc_loss(batch.expand(len(mc_alphas), *batch.shape))["loss_mc"].backward()
        mc_opt.step()
        td_err[..., episode], mc_err[..., episode] = errors_of(V_td.table), errors_of(V_mc.table)
        run.log(episode=episode, **{f"td_{a:g}": e.mean().item() for a, e in zip(config.td_alphas, td_err[..., episode])},
                **{f"mc_{a:g}": e.mean().item() for a, e in zip(config.mc_alphas, mc_err[..., episode])})
        run.record_progress(env_steps=env_steps, episodes=episode * config.runs)
        bar.update()
    bar.close()
    return dict(td_err=td_err, mc_err=mc_err, env_steps=env_steps)


def report_td_vs_mc(run, config, td_err, mc_err, env_steps: int) -> dict:
    """Example 6.2's figure (RMS error per episode for every α of TD(0) and MC), each run's final errors
    (final_errors.json) and the summary numbers."""
    methods = {"td": (config.td_alphas, td_err), "mc": (config.mc_alphas, mc_err)}
    curves = {f"{'TD(0)' if m == 'td' else 'MC'} α={a:g}": e for m, (al, err) in methods.items() for a, e in zip(al, err)}
    fig = plot_curves(torch.arange(config.episodes + 1), curves, "walks / episodes", "RMS error, averaged over states",
                      f"TD(0) vs constant-α MC: {config.task} (Example 6.2)")
    for line in fig.axes[0].get_lines():
        line.set_linestyle("--" if line.get_label().startswith("MC") else "-")
    fig.axes[0].legend(fontsize="small")
    run.save_figure(fig, "rms_error.png")
    per_run = {m: {f"{a:g}": e[:, -1] for a, e in zip(al, err)} for m, (al, err) in methods.items()}
    run.save_json("final_errors.json", per_run)  # each run's error after the last episode, for paired comparisons
    final = {m: {a: e.mean().item() for a, e in finals.items()} for m, finals in per_run.items()}
    final_se = {m: {a: standard_error(e) for a, e in finals.items()} for m, finals in per_run.items()}
    for m in final:
        print(f"{m.upper()} after {config.episodes} episodes: "
              + ", ".join(f"α={a}: {final[m][a]:.4f} ± {final_se[m][a]:.4f}" for a in final[m]))
    return {"env_steps": env_steps, "episodes": config.episodes * config.runs,
            "final_rms_error": final, "final_rms_error_se": final_se}


# ------------------------------------------------------------------------------ Figures 7.2, 12.3, 12.8: sweeps
def collect_trajectory(env, policy, config):
    """Each run's episodes back to back, ``[runs, T]``, until every run has finished ``config.episodes``;
    returns it with the episode index of each step (steps after a run's last counted episode: >= episodes)."""
    collector = Collector(env, policy, frames_per_batch=config.runs * 200, total_frames=-1, **NO_POLICY_TRANSFORMS)
    pieces = []
    for piece in collector:
        pieces.append(piece.exclude("collector"))
        if torch.cat([p["next", "done"] for p in pieces], 1).sum(1).min() >= config.episodes:
            break
    collector.shutdown()
    trajectory = torch.cat(pieces, 1)
    done = trajectory["next", "done"].squeeze(-1).long()
    episode = done.cumsum(-1) - done
    last = int((episode < config.episodes).sum(-1).max())  # nothing after every run's last counted episode
    return trajectory[:, :last], episode[:, :last]


def record_episode_ends(errors, errors_of, table, trajectory, episode, t):
    """Store the RMS error of the runs whose counted episode ended at step t: ``errors[..., run, k]``."""
    ended = trajectory["next", "done"][:, t].squeeze(-1) & (episode[:, t] < errors.shape[-1])
    if ended.any():
        runs = ended.nonzero().squeeze(-1)
        errors[..., runs, episode[runs, t]] = errors_of(table[..., runs, :])


def nstep(config, run, env, policy, gamma, S, errors_of) -> dict:
    trajectory, episode = collect_trajectory(env, policy, config)
    run.record_progress(env_steps=int((episode < config.episodes).sum()), episodes=config.episodes * config.runs)
    ns, alphas = list(config.ns), torch.tensor(config.alphas)
    # Online n-step TD = TD(0)-like updates on the n-step transitions S_τ → S_{τ+n}, in the order of τ.
    steps = n_step_transitions(trajectory, ns, gamma)  # [n, runs, T]
    steps.set(("collector", "mask"), (episode < config.episodes).expand(steps.shape))
    steps = steps.unsqueeze(1).expand(len(ns), len(alphas), *trajectory.shape)  # [n, α, runs, T]
    V = VTable(S, batch_shape=steps.shape[:-1], init=config.init)
    loss = TDPredictionLoss(V, gamma=gamma, step_size=alphas[:, None])
    optimizer = torch.optim.SGD(V.parameters(), lr=1.0)
    errors = torch.full((*steps.shape[:-1], config.episodes), float("nan"))
    bar = run.progress(total=trajectory.shape[-1], desc="steps")
    for tau in range(trajectory.shape[-1]):
        optimizer.zero_grad()
        loss(steps[..., tau:tau + 1])["loss_td"].backward()
        optimizer.step()
        record_episode_ends(errors, errors_of, V.table, trajectory, episode, tau)
        bar.update()
    bar.close()
    return dict(errors={"n-step TD": errors}, name="n", values=ns, episode=episode, picture="nstep.png",
                title="n-step TD (Figure 7.2)")


def lambdas(config, run, env, policy, gamma, S, errors_of) -> dict:
    trajectory, episode = collect_trajectory(env, policy, config)
    run.record_progress(env_steps=int((episode < config.episodes).sum()), episodes=config.episodes * config.runs)
    lams, alphas = torch.tensor(config.lambdas), torch.tensor(config.alphas)
    shape = (len(lams), len(alphas), config.runs)  # [λ, α, runs]
    data = trajectory.expand(*shape[:2], *trajectory.shape)

    # Offline λ-return algorithm (§12.1, eq. 12.4): nothing changes during an episode; at its end the targets
    # G^λ_t are computed from the values of that moment, then applied one step after another, t = 0, 1, ...
    V = VTable(S, batch_shape=shape, init=config.init)
    targets = TDPredictionLoss(V, gamma=gamma, lmbda=lams[:, None, None])
    update = TDPredictionLoss(V, step_size=alphas[:, None], precomputed_targets=True)
    optimizer = torch.optim.SGD(V.parameters(), lr=1.0)
    offline = torch.full((*shape, config.episodes), float("nan"))
    bar = run.progress(total=config.episodes, desc="offline λ-return: episodes")
    for k in range(config.episodes):
        inside = (episode == k).any(0).nonzero().squeeze(-1)  # the steps where some run plays episode k
        first, last = int(inside[0]), int(inside[-1]) + 1
        window = data[..., first:last].clone(False)
        window.set(("collector", "mask"), (episode[:, first:last] == k).expand(window.shape))
        targets.targets(window)  # writes window["value_target"] = G^λ_t
        for t in range(window.shape[-1]):
            optimizer.zero_grad()
            update(window[..., t:t + 1])["loss_td"].backward()
            optimizer.step()  # V(S_t) ← V(S_t) + α [G^λ_t − V(S_t)]
        offline[..., k] = errors_of(V.table)
        bar.update()
    bar.close()

    # True online TD(λ) (§12.5): dutch traces, one λ and one α per table row, updated every step.
    V = VTable(S, batch_shape=shape, init=config.init)
    updater = TrueOnlineTDLambda(V, gamma=gamma, lmbda=lams[:, None, None], alpha=alphas[:, None], batch_dims=3,
                                 check_finite=False)  # large α and λ diverge, as in the book's figure
    online = torch.full((*shape, config.episodes), float("nan"))
    bar = run.progress(total=trajectory.shape[-1], desc="steps")
    for t in range(trajectory.shape[-1]):
        step = data[..., t]
        value = V(step.select("observation"))["state_value"].squeeze(-1)                 # V = v(S_t), with grad
        terminated = step["next", "terminated"].squeeze(-1)
        with torch.no_grad():
            next_value = V(step["next"].select("observation"))["state_value"].squeeze(-1)
        next_value = torch.where(terminated, 0.0, next_value)                                # V' (0 if terminal)
        delta = td_errors(step["next", "reward"].squeeze(-1), value.detach(), next_value, terminated, gamma)
        updater.step(value, delta, next_value)
        updater.reset(step["next", "done"].squeeze(-1))  # the next step starts a new episode: e = 0, V_old = 0
        record_episode_ends(online, errors_of, V.table, trajectory, episode, t)
        bar.update()
    bar.close()
    return dict(errors={"offline λ-return": offline, "true online TD(λ)": online}, name="λ",
                values=list(config.lambdas), episode=episode, picture="lambda.png", title="Figures 12.3 and 12.8")


def report_sweep(run, config, errors: dict, name: str, values: list, episode, picture: str, title: str):
    """Average each run's RMS error over its first episodes, plot it against α per n (or λ), log and summarise."""
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(errors), figsize=(6.4 * len(errors), 4.4), squeeze=False)
    summary, best = {}, {}
    for ax, (method, err) in zip(axes[0], errors.items()):
        per_run = torch.nan_to_num(err.mean(-1), nan=float("inf"))  # [n or λ, α, runs]; diverged runs: inf
        summary[method], best[method] = {}, {}
        for value, curve in zip(values, per_run):
            finite = torch.isfinite(curve).all(-1)
            mean = curve.mean(-1)
            se = torch.tensor([standard_error(c) if f else float("inf") for c, f in zip(curve, finite)])
            ax.plot(config.alphas, mean.clamp_max(1e6), marker=".", label=f"{name}={value:g}")
            ax.fill_between(config.alphas, (mean - se).clamp_max(1e6), (mean + se).clamp_max(1e6), alpha=0.2)
            for alpha, m, s in zip(config.alphas, mean.tolist(), se.tolist()):
                run.log(method=method, **{"lambda" if name == "λ" else name: value}, alpha=alpha, rms_error=m,
                        rms_error_se=s)
            summary[method][f"{value:g}"] = mean.tolist()
            i = int(mean.argmin())
            best[method][f"{value:g}"] = {"alpha": config.alphas[i], "rms_error": mean[i].item(), "rms_error_se": se[i].item()}
        low = min(b["rms_error"] for b in best[method].values())
        ax.set_ylim(0.9 * low if low < 0.55 else None, 0.55 if low < 0.5 else None)  # the book's axis stops at 0.55
        ax.set(xlabel="α", ylabel=f"RMS error, averaged over states and the first {config.episodes} episodes",
               title=f"{method}: {config.task}")
        ax.grid(alpha=0.3)
        ax.legend(fontsize="x-small", ncol=2)
        print(f"{method}: best α per {name}: " + ", ".join(f"{k}: α={b['alpha']:g} ({b['rms_error']:.3f})"
                                                        for k, b in best[method].items()))
    fig.suptitle(f"{title}; mean ± 1 standard error over {config.runs} runs", fontsize="medium")
    run.save_figure(fig, picture)
    counted = episode < config.episodes
    return {"env_steps": int(counted.sum()), "episodes": config.episodes * config.runs,
            "alphas": list(config.alphas), "rms_error": summary, "best": best}


if __name__ == "__main__":
    main()
