"""rl-lecture-kit components: reusable TorchRL/TensorDict parts for the lecture algorithms.

Sub-packages, in the order imports go (docs/design.rst, "How the kit is built", explains the layout):
:mod:`components.functional` -> :mod:`components.modules` -> :mod:`components.objectives` ->
:mod:`components.loops` -> :mod:`components.io`, with :mod:`components.envs`, :mod:`components.planning`
and :mod:`components.data` beside them; argument checks live in :mod:`components.checks`, the text-table
formatter in :mod:`components.text`.
"""
