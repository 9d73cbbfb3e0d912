"""Identification: first-order step fits and the paper's sequential protocol."""

from mimo_cmp.identification.protocol import NAIVE, PROTOCOL, StepExperiment, identify, run_step_experiment
from mimo_cmp.identification.step import StepFit, least_squares, paper_method

__all__ = ["NAIVE", "PROTOCOL", "StepExperiment", "StepFit", "identify", "least_squares", "paper_method",
           "run_step_experiment"]
