"""The explicit step: settings, the shared model, the stages' order and the balances."""

from .settings import METHODS, InstabilityError, Settings
from .simulation import Simulation
from .timers import StageTimers

__all__ = ["METHODS", "InstabilityError", "Settings", "Simulation", "StageTimers"]
