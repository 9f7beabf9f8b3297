"""Losses and updaters: TorchRL ``LossModule`` subclasses that read TensorDict keys and call
:mod:`components.functional` for the math.

Every loss is the squared error ``½ (target − estimate)²`` of one lecture's update rule, so one SGD
step with step size α is that rule, for tables, linear features and networks alike.
"""

from components.objectives.td_control import TD_CONTROL_TARGETS, TDControlLoss

__all__ = ["TDControlLoss", "TD_CONTROL_TARGETS"]
