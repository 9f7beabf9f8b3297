"""Data containers for batched runs: online n-step windows, episode buffers, replay (on ``torchrl.data``)."""

from components.data.window import NStepWindow

__all__ = ["NStepWindow"]
