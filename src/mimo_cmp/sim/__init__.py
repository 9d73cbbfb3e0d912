"""Closed-loop simulation: scenarios, the simulator, results."""

from mimo_cmp.sim.result import SimResult
from mimo_cmp.sim.scenario import Scenario
from mimo_cmp.sim.simulator import simulate

__all__ = ["Scenario", "SimResult", "simulate"]
