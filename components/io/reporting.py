"""What planning and tabular recipes show at the end: the solution as text, as a picture, as JSON."""

from __future__ import annotations

import torch

from components.envs.drawing import most_likely_path, path_caption

__all__ = ["greedy_trajectory", "report_solution", "plot_convergence", "OptimalPolicyCheck", "learned_states"]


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
                    print_text: bool = True, visited=None) -> dict:
    """Print and save a solved MDP: ``solution.txt``, ``solution.json``, ``policy.png`` (values,
    greedy arrows and, for grid tasks, the policy's most likely path) and ``convergence.png``.

    ``visited`` (``[S]`` bool, grid tasks) marks the states a learner saw; the others are drawn as unvisited.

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
    trajectory, picture_title, grid = None, title, {}
    if hasattr(env, "layout"):  # a grid: the most likely path, not one sampled episode that may slip (issue 23)
        trajectory = most_likely_path(env.model, policy)
        picture_title = f"{title}\n{path_caption(env.model, policy)}"
        grid = {"visited": visited}
    run.save_figure(env.render(values=values, policy=policy, trajectory=trajectory, title=picture_title, **grid),
                    "policy.png")
    if deltas:
        run.save_figure(plot_convergence(deltas, xlabel=xlabel, title=title), "convergence.png")
    return {"start_value": float((model.initial.to(values.dtype) * values).sum())}


class OptimalPolicyCheck:
    """How close the greedy policies of learned Q-tables are to the optimum of a finite MDP.

    Value iteration on the task's exact model gives ``Q*``; a state's optimal actions are those within
    ``1e-6`` of its best (ties: either is optimal). The **clear-cut** states are the decision
    (non-terminal) states whose two best optimal actions differ by at least ``near_tie`` in ``Q*``: where
    they differ by less, a learner needs a very large number of returns to tell them apart, so headline
    agreements leave those near-ties out (on blackjack 5 of 200 states at 0.02). Used by the tabular
    control recipes that compare with the optimum.

    Args:
        model: the task's :class:`~components.envs.FiniteModel`.
        gamma: discount; ``None`` uses the model's.
        near_tie: the ``Q*`` gap below which a state is a near-tie, >= 0.
        max_sweeps: sweep budget of value iteration and of the policy evaluations.

    Attributes:
        optimal: the :class:`~components.planning.PlanningResult` of value iteration.
        optimal_value: ``Σ_s d0(s) V*(s)``, the optimal value of the start distribution.
        decision_states, clear_states: state indices (int64).
    """

    def __init__(self, model, gamma: float | None = None, near_tie: float = 0.02, max_sweeps: int = 10_000):
        from components.planning import greedy_action_mask, value_iteration

        if near_tie < 0:
            raise ValueError(f"near_tie must be >= 0, got {near_tie}")
        self.model, self.gamma, self.max_sweeps = model, gamma, max_sweeps
        self.optimal = value_iteration(model, gamma=gamma, max_sweeps=max_sweeps)
        self.optimal_actions = greedy_action_mask(self.optimal.q_values, atol=1e-6)  # [S, A]
        decision = ~model.terminal
        n_actions = self.optimal.q_values.shape[-1]
        top2 = self.optimal.q_values.topk(min(2, n_actions), dim=-1).values
        clear = decision & ((top2[:, 0] - top2[:, -1]) >= near_tie) if n_actions > 1 else decision
        self.decision_states = decision.nonzero().squeeze(-1)
        self.clear_states = clear.nonzero().squeeze(-1)
        self.optimal_value = float(model.initial @ self.optimal.values)

    def agreement(self, q_values: torch.Tensor, states: torch.Tensor | None = None) -> torch.Tensor:
        """``[runs]``: the fraction of ``states`` (default: the clear-cut ones) where the greedy action of
        ``q_values`` ``[runs, S, A]`` (lowest index on ties) is optimal."""
        states = self.clear_states if states is None else states
        greedy = q_values[:, states].argmax(-1, keepdim=True)
        optimal = self.optimal_actions[states].expand(len(q_values), -1, -1)
        return optimal.gather(-1, greedy).squeeze(-1).double().mean(-1)

    def greedy_values(self, q_values: torch.Tensor) -> torch.Tensor:
        """``[runs]``: the exact value (policy evaluation on the model, start distribution) of each
        run's greedy policy."""
        from components.planning import policy_evaluation

        greedy = q_values.argmax(-1)
        values = policy_evaluation(self.model, greedy, gamma=self.gamma, max_sweeps=self.max_sweeps).values
        return values @ self.model.initial


def learned_states(q_values: torch.Tensor, init: float) -> torch.Tensor:
    """``[S]`` bool: the states whose Q-values ``[S, A]`` moved from their initial value ``init``.

    These are the states one run learned from, for the picture to draw the others as unvisited rather
    than as a bright ``init``. (A visited state's values move in the kit's grid tasks: every step costs.)
    """
    return (q_values.detach() != init).any(-1)
