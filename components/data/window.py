"""The last n transitions of every run, for online n-step updates (Sutton & Barto §7.1-7.2).

n-step TD and n-step SARSA update the estimate of ``S_τ`` at time ``τ + n``, once the rewards
``R_{τ+1} … R_{τ+n}`` are known; when an episode ends, the last ``n − 1`` states are updated with
returns cut at the end. :class:`NStepWindow` keeps those transitions for a batch of independent runs
as one TensorDict ``[n_runs, n]`` (oldest first) and says which of them are due for an update.

TorchRL's n-step machinery (``MultiStepTransform``) builds n-step transitions for *replay*, writing
discounted reward sums into the data; it cannot bootstrap from the *current* ``Q(S_{τ+n}, A_{τ+n})`` at
update time as the online algorithm does, so the kit keeps the raw window and lets the loss compute the
return (:func:`components.functional.n_step_returns`).
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase

__all__ = ["NStepWindow"]


class NStepWindow:
    """A sliding window of the last ``n`` transitions of ``n_runs`` runs.

    Usage, once per batched env step::

        window.push(transition)          # transition: TensorDict [n_runs] with ("next", "done")
        batch = window.data              # [n_runs, n], oldest first
        due = window.due()
        batch["update_mask"] = due
        loss = loss_module(batch)        # updates the due entries
        window.discard(due)

    An entry is *due* when it is the oldest of a full window (its n-step return is complete), or when
    its run's newest transition ended the episode (every remaining entry is due, with returns cut at
    the end). With ``n = 1`` every new transition is due at once: plain one-step TD.
    """

    def __init__(self, n: int, n_runs: int):
        if int(n) != n or n < 1:
            raise ValueError(f"n must be a positive integer, got {n!r}")
        self.n = int(n)
        self.n_runs = int(n_runs)
        self.data: TensorDictBase | None = None
        self.valid = torch.zeros(self.n_runs, self.n, dtype=torch.bool)

    def push(self, transition: TensorDictBase) -> None:
        """Append one transition per run (a TensorDict of batch size ``[n_runs]``), dropping the oldest."""
        if transition.batch_size != torch.Size([self.n_runs]):
            raise ValueError(f"transition must have batch size [{self.n_runs}], got {list(transition.batch_size)}")
        step = transition.unsqueeze(-1)
        if self.n == 1:  # nothing to keep: the window is the new transition
            self.data = step
            self.valid = torch.ones(self.n_runs, 1, dtype=torch.bool)
            return
        if self.data is None:
            self.data = step.expand(self.n_runs, self.n).clone()
        else:
            self.data = torch.cat([self.data[:, 1:], step], dim=1)
        self.valid = torch.cat([self.valid[:, 1:], torch.ones(self.n_runs, 1, dtype=torch.bool)], dim=1)

    def due(self) -> torch.Tensor:
        """``[n_runs, n]`` mask of the entries whose update is due now."""
        if self.n == 1:
            return self.valid.clone()
        if self.data is None:
            return self.valid.clone()
        episode_ended = self.data["next", "done"][:, -1].reshape(self.n_runs)
        oldest_complete = torch.zeros_like(self.valid)
        oldest_complete[:, 0] = self.valid.all(dim=1)
        return self.valid & (oldest_complete | episode_ended[:, None])

    def discard(self, due: torch.Tensor) -> None:
        """Forget the entries just updated, ``due`` as returned by :meth:`due` (all of a run's entries
        once its episode ended)."""
        self.valid = self.valid & ~due
