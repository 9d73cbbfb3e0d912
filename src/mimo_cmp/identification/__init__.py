"""Identification: first-order step fits, the paper's sequential protocol, MIMO (coupled) models."""

from mimo_cmp.identification.mimo import (
    ArxModel,
    CouplingPeak,
    MimoIdentReport,
    coupling_peaks,
    excitation,
    fit_arx,
    identify_mimo,
    nrmse_fit,
    refine_output_error,
    step_comparison,
)
from mimo_cmp.identification.protocol import NAIVE, PROTOCOL, StepExperiment, identify, run_step_experiment
from mimo_cmp.identification.step import StepFit, least_squares, paper_method

__all__ = ["NAIVE", "PROTOCOL", "ArxModel", "CouplingPeak", "MimoIdentReport", "StepExperiment", "StepFit",
           "coupling_peaks", "excitation", "fit_arx", "identify", "identify_mimo", "least_squares", "nrmse_fit",
           "paper_method", "refine_output_error", "run_step_experiment", "step_comparison"]
