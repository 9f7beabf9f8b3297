"""Data containers for batched runs: online n-step windows, episode buffers, replay (on ``torchrl.data``)."""

__all__: list[str] = []
