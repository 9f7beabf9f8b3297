"""What planning and tabular recipes show at the end: the solution as text, as a picture, as JSON."""

from __future__ import annotations

import torch

__all__ = ["greedy_trajectory", "report_solution", "plot_convergence"]


def greedy_trajectory(env, policy, max_steps: int = 100) -> torch.Tensor:
    """States visited by one episode of the deterministic ``policy`` (``[S]`` action table).

    Uses TorchRL's ``env.rollout`` with the table wrapped as a TensorDict module; the env must be
    unbatched. Returns the start state followed by every next state.
    """
    from tensordict.nn import TensorDictModule

    policy = torch.as_tensor(policy, dtype=torch.long).reshape(-1)
    actor = TensorDictModule(lambda observation: policy[observation], in_keys=["observation"], out_keys=["action"])
    rollout = env.rollout(max_steps, policy=actor)
    return torch.cat([rollout["observation"][:1], rollout["next", "observation"]])


def plot_convergence(deltas, xlabel: str = "sweep", title: str = ""):
    """Semi-log plot of ``max |V_{k+1} - V_k|`` per sweep."""
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.2))
    steps = range(1, len(deltas) + 1)
    ax.semilogy(steps, [max(d, 1e-300) for d in deltas], marker="." if len(deltas) < 50 else None)
    ax.set_xlabel(xlabel)
    ax.set_ylabel("max |ΔV|")
    ax.set_title(title)
    ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    return fig


def report_solution(run, env, values, policy, *, deltas=None, title: str = "", xlabel: str = "sweep",
                    print_text: bool = True) -> dict:
    """Print and save a solved MDP: ``solution.txt``, ``solution.json``, ``policy.png`` (values,
    greedy arrows and one greedy episode for grid tasks) and ``convergence.png``.

    Returns ``{"start_value": Σ_s d0(s) V(s)}``, the value of the task's start distribution.
    """
    values = torch.as_tensor(values)
    policy = torch.as_tensor(policy)
    text = env.describe(values, policy)
    if print_text:
        print(text)
    run.save_text("solution.txt", text + "\n")
    model = env.model
    run.save_json("solution.json", {
        "state_names": list(model.state_names) if model.state_names else list(range(model.n_states)),
        "action_names": list(model.action_names) if model.action_names else list(range(model.n_actions)),
        "values": values, "policy": policy,
    })
    trajectory = greedy_trajectory(env, policy) if hasattr(env, "layout") else None
    run.save_figure(env.render(values=values, policy=policy, trajectory=trajectory, title=title), "policy.png")
    if deltas:
        run.save_figure(plot_convergence(deltas, xlabel=xlabel, title=title), "convergence.png")
    return {"start_value": float((model.initial.to(values.dtype) * values).sum())}
