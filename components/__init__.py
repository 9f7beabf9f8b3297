"""rl-lecture-kit components: reusable TorchRL/TensorDict parts for the lecture algorithms.

Sub-packages (see DESIGN.md):

* :mod:`components.envs` -- finite MDPs that carry their model, built-in lecture tasks, grid drawing.
* :mod:`components.planning` -- dynamic programming on a known or estimated model.
* :mod:`components.runtime` -- what every recipe shares: CLI, output folder, metrics, progress bars.
"""
