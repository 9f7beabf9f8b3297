"""Pictures of the values and the policy of tasks that are not grids (grids draw themselves)."""

from __future__ import annotations

import torch

__all__ = ["draw_state_values", "draw_blackjack", "most_likely_path", "path_caption"]


def most_likely_path(model, policy, max_steps: int = 100) -> torch.Tensor:
    """States of the deterministic ``policy``'s most likely path in ``model`` (a :class:`FiniteModel`).

    It starts in the most likely initial state and moves, each step, to the most likely next state
    under ``P[s, policy[s], :]``, until a terminal state, a state already on the path (a loop) or
    ``max_steps``. Unlike one sampled episode, it does not depend on a seed: under slip noise a sample
    may slip into a cell the policy steers away from, the most likely path shows where it steers.
    """
    policy = torch.as_tensor(policy, dtype=torch.long).reshape(-1)
    state = int(model.initial.argmax())
    path = [state]
    for _ in range(max_steps):
        if bool(model.terminal[state]):
            break
        state = int(model.P[state, policy[state]].argmax())
        if state in path:
            path.append(state)
            break
        path.append(state)
    return torch.tensor(path)


def path_caption(model, policy) -> str:
    """The words for a drawn :func:`most_likely_path`: "line: the policy's most likely path", and how
    likely the policy's moves are to go elsewhere when the model is stochastic (slip noise)."""
    policy = torch.as_tensor(policy, dtype=torch.long).reshape(-1)
    live = (~model.terminal.bool()).nonzero().squeeze(-1)
    intended = model.P[live, policy[live]].max(-1).values  # probability of each state's likeliest outcome
    slip = 1.0 - float(intended.min()) if live.numel() else 0.0
    text = "line: most likely path"
    return text + (f" (a move slips w.p. {slip:.2g})" if slip > 1e-9 else "")


def draw_state_values(env, values=None, policy=None, trajectory=None, ax=None, title=None):
    """Bar chart of the state values, labelled with the greedy action; terminal states are skipped.

    ``trajectory`` (a sequence of state indices) is drawn as the visit count of each state.
    """
    import matplotlib.pyplot as plt

    model = env.model
    live = (~model.terminal).nonzero().squeeze(-1).tolist()
    names = [model.state_names[s] if model.state_names else str(s) for s in live]
    if ax is None:
        fig, ax = plt.subplots(figsize=(max(4.0, 0.55 * len(live) + 1.5), 3.2))
    else:
        fig = ax.figure
    if values is not None:
        values = torch.as_tensor(values, dtype=torch.float64).reshape(-1)[live]
        bars = ax.bar(range(len(live)), values.tolist(), color="tab:green", alpha=0.8)
        ax.set_ylabel("value")
        if policy is not None and model.action_names:
            policy = torch.as_tensor(policy).reshape(-1)
            for bar, s in zip(bars, live):
                ax.annotate(model.action_names[int(policy[s])], (bar.get_x() + bar.get_width() / 2, bar.get_height()),
                            ha="center", va="bottom", fontsize=8)
    if trajectory is not None:
        visits = torch.bincount(torch.as_tensor(trajectory).reshape(-1), minlength=model.n_states)[live]
        ax.step(range(len(live)), visits.tolist(), where="mid", color="tab:blue", label="visits")
        ax.legend()
    ax.set_xticks(range(len(live)), names, rotation=45 if len(live) > 6 else 0, ha="right" if len(live) > 6 else "center")
    ax.axhline(0.0, color="0.3", linewidth=0.8)
    ax.set_title(title if title is not None else env.name)
    fig.tight_layout()
    return fig


def draw_blackjack(env, values=None, policy=None, trajectory=None, ax=None, title=None):
    """Sutton & Barto Figure 5.2 layout: policy (stick/hit) and value over player sum × dealer card,
    one row for a usable ace and one without."""
    import matplotlib.pyplot as plt

    from components.envs.blackjack import blackjack_state

    panels = [name for name, given in (("policy", policy), ("value", values)) if given is not None]
    if not panels:
        raise ValueError("draw_blackjack needs values, policy or both")
    fig, axes = plt.subplots(2, len(panels), figsize=(4.2 * len(panels), 6.4), squeeze=False)
    for row, usable in enumerate((True, False)):
        index = torch.tensor([[blackjack_state(p, d, usable) for d in range(1, 11)] for p in range(12, 22)])
        for col, panel in enumerate(panels):
            axis = axes[row, col]
            table = torch.as_tensor(policy if panel == "policy" else values).reshape(-1)[index].float()
            image = axis.imshow(table.numpy(), origin="lower", extent=(0.5, 10.5, 11.5, 21.5), aspect="auto",
                                cmap="coolwarm" if panel == "value" else "Greys",
                                vmin=-1 if panel == "value" else 0, vmax=1)
            axis.set_xticks(range(1, 11), ["A"] + [str(d) for d in range(2, 11)])
            axis.set_yticks(range(12, 22))
            axis.set_xlabel("dealer showing")
            axis.set_ylabel("player sum")
            label = "usable ace" if usable else "no usable ace"
            axis.set_title(f"{'policy (black = hit)' if panel == 'policy' else 'value'}, {label}", fontsize=10)
            if panel == "value":
                fig.colorbar(image, ax=axis, fraction=0.046)
    fig.suptitle(title if title is not None else env.name)
    fig.tight_layout()
    return fig
