"""Stand-ins the tests share (not a test module)."""

from __future__ import annotations


class RecordingBar:
    """A tqdm-like progress bar that records what a loop tells it: ``n`` (the updates) and the last postfix."""

    def __init__(self):
        self.n, self.postfix = 0, None

    def update(self, n):
        self.n += n

    def set_postfix(self, values, refresh=True):
        self.postfix = values


def force_acting_copy(monkeypatch, *modules) -> list:
    """The GPU layout on the CPU: ``acting_copy`` as imported by each of ``modules`` always returns a deep copy
    (as it does for a learner on another device), so the learner and its acting copy are two modules. Returns the
    ``(learner, copy)`` pairs made, in order."""
    import copy

    made = []

    def always_copy(module, device):
        acting = copy.deepcopy(module)
        made.append((module, acting))
        return acting

    for module in modules:
        monkeypatch.setattr(module, "acting_copy", always_copy)
    return made
