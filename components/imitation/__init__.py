"""Imitation learning: behaviour cloning and DAgger on expert-labelled states (lecture note 004).

Work in progress; see the submodules.
"""

from components.imitation.behaviour_cloning import OPTIMIZERS, BCFit, BehaviourCloningLoss, fit_behaviour_cloning
from components.imitation.demonstrations import DEMONSTRATION_FORMAT, Demonstrations, collect_demonstrations
from components.imitation.experts import CallableExpert, Expert, TabularExpert

__all__ = ["Expert", "TabularExpert", "CallableExpert", "Demonstrations", "collect_demonstrations",
           "DEMONSTRATION_FORMAT", "BehaviourCloningLoss", "fit_behaviour_cloning", "BCFit", "OPTIMIZERS"]
