"""Safety supervision: sensor and actuator validation, an observer, reactions and a hard interlock.

:class:`Supervisor` wraps any controller of :mod:`mimo_cmp.controllers` behind the same
contract, so every driver, metric and study treats a supervised controller as any other
(``mimo_cmp.registry.make(name + "+sup", design_head)`` builds the supervised variant of a
registered controller). What it detects and how it reacts is in ``docs/safety.md``.
"""

from mimo_cmp.safety.detection import DETECTIONS, SENSOR_DETECTIONS, FaultDetector
from mimo_cmp.safety.interlock import Interlock, wall_allowances
from mimo_cmp.safety.observer import HeadObserver
from mimo_cmp.safety.settings import SupervisorSettings, Thresholds, frozen_window
from mimo_cmp.safety.supervisor import FLAGS, INTERLOCK_MODES, INTERVENTIONS, Supervisor, SupervisorStepInfo

__all__ = ["Supervisor", "SupervisorStepInfo", "SupervisorSettings", "Thresholds", "HeadObserver", "FaultDetector",
           "Interlock", "wall_allowances", "frozen_window", "FLAGS", "DETECTIONS", "SENSOR_DETECTIONS",
           "INTERVENTIONS", "INTERLOCK_MODES"]
