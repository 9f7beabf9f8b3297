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
