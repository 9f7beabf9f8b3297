"""Losses and updaters: TorchRL ``LossModule`` subclasses that read TensorDict keys and call
:mod:`components.functional` for the math.

Every loss is the squared error ``½ (target − estimate)²`` of one lecture's update rule, so one SGD
step with step size α is that rule, for tables, linear features and networks alike.
"""

__all__: list[str] = []
