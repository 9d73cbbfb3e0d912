"""The catalogue of bad inputs (issue 13, part 4): every one is refused with an error that names it.

Each case is a call a user could make by mistake, the error type it must raise
(``TypeError``: the wrong kind of object, such as a boolean or a string where a number
is expected; ``ValueError``: a value out of range or of the wrong shape; ``KeyError``: an
unknown name) and patterns that must appear in the message: the offending parameter and
its value. Command-line cases must exit with code 2 and print exactly one line, no
traceback, before anything is written. Cases are grouped in classes, one per class of the
issue (the id starts with the class); the last tests check that the catalogue holds at
least 100 cases and every class. Sample time, set-point reachability, sensor range and
the MPC family have catalogues of their own (``test_bad_inputs_sim.py``,
``test_bad_inputs_mpc.py``).
"""

from __future__ import annotations

import functools
import json
import re
import sys
import types

import numpy as np
import pandas as pd
import pytest

from mimo_cmp import metrics
from mimo_cmp.analysis import (
    as_frequency_response,
    condition_number,
    interaction_report,
    min_condition_number,
    niederlinski_index,
    rga,
    rga_number,
    rga_over_frequency,
    singular_values,
)
from mimo_cmp.analysis.time_optimal import mass_bound, replay, time_optimal_response
from mimo_cmp.cli import main
from mimo_cmp.controllers.base import OpenLoop
from mimo_cmp.controllers.decoupling import DynamicDecoupler, StaticDecoupler
from mimo_cmp.controllers.pi import IntegralSeparationPI
from mimo_cmp.controllers.svd import SVDController
from mimo_cmp.identification.experiments import dac_operating_point
from mimo_cmp.identification.mimo import identify_mimo
from mimo_cmp.identification.protocol import PROTOCOL, identify, run_step_experiment
from mimo_cmp.identification.signals import excitation
from mimo_cmp.identification.step import least_squares, paper_method
from mimo_cmp.plants.linear import linearize, paper_model
from mimo_cmp.plants.params import ActuatorParams, HeadParams, Plant, SensorParams
from mimo_cmp.sim import Scenario, simulate
from mimo_cmp.sim.events import Leak, NoiseBurst, PadLoad, SensorDropout, SupplyDrop, ValveStick
from mimo_cmp.studies import STUDIES

ZERO = [0.0, 0.0, 0.0, 0.0]
ONE = [1.0, 1.0, 1.0, 1.0]


# --------------------------------------------------------------------------- shared objects, built once
@functools.lru_cache(maxsize=None)
def _plant():
    return Plant.default()


@functools.lru_cache(maxsize=None)
def _result():
    """One short closed-loop run (1 s, a 1 psi step of zone 1) for the metric cases."""
    sc = Scenario.step_psi(before_psi=[0, 3.5, 0, 0], after_psi=[1.0, 3.5, 0, 0], duration=1.0, seed=1)
    return simulate(_plant(), IntegralSeparationPI.paper_table2(), sc)


@functools.lru_cache(maxsize=None)
def _pc_response():
    """The head's 4x4 frequency response in python-control's (outputs, inputs, frequencies) layout."""
    ss = linearize(_plant().head, np.full(4, 10.0)).to_statespace()
    resp = ss.frequency_response(_omega())
    return np.asarray(resp.complex)


def _omega():
    return np.logspace(-1, 2, 50)


@functools.lru_cache(maxsize=None)
def _head_step():
    """Chamber 1 of the paper's protocol on the calibrated head: 1.5 V at 0.5 s (6 s, seed 0)."""
    res = run_step_experiment(_plant(), PROTOCOL[0], u0=1.5, t_step=0.5, duration=6.0)
    return res.t, res.y[:, 0]


_T = np.arange(0.0, 6.0, 0.01)


def _first_order(T=0.3, t_step=0.5, K=10.0, u0=1.5, y0=2.0):
    return y0 + K * u0 * (1.0 - np.exp(-np.maximum(_T - t_step, 0.0) / T))


def _sim(seeds):
    sc = Scenario(0.1, [0.0], [ZERO])
    return simulate(_plant(), IntegralSeparationPI(), sc, seeds=seeds)


def _step(**kw):
    return Scenario.step_psi(**{"before_psi": ZERO, "after_psi": ONE, "duration": 5.0, **kw})


def _scenario(**kw):
    return Scenario(**{"duration": 1.0, "times": [0.0], "setpoints": [ONE], **kw})


def _toml(tmp_path, text, name="head.toml"):
    path = tmp_path / name
    path.write_text(text)
    return str(path)


# --------------------------------------------------------------------------- the catalogue
CLASSES = {
    "bool": "booleans pass as numbers",
    "shape": "2-D (or other shapes) flattened",
    "after-end": "a step time (or event, or segment) after the end never happens",
    "seed": "seeds: strings, fractions, negatives, booleans",
    "toml": "an empty, partial or broken parameter file",
    "rga-layout": "rga given python-control's (outputs, inputs, frequencies) layout",
    "step-ident": "step identification with a wrong step time or on a descending step",
    "names": "a misspelled name (controllers, kinds, methods)",
    "range": "a value out of range (negative, zero, NaN) in the public API",
    "cli": "the command line: one line for a user's mistake, checks before a long study",
    "stale": "a rerun into the same --out with fewer outputs leaves stale files",
}

CASES = []


def case(cls, name, call, error, *patterns):
    """Add a case: ``call()`` must raise ``error`` with every regex of ``patterns`` in its message."""
    assert cls in CLASSES, cls
    CASES.append(pytest.param(call, error, patterns, id=f"{cls}/{name}"))


# booleans where numbers are expected ------------------------------------------------------------------------
case("bool", "scenario-duration", lambda: _scenario(duration=True), TypeError, "duration", "True")
case("bool", "scenario-dt", lambda: _scenario(dt=True), TypeError, r"\bdt\b", "True")
case("bool", "scenario-seed", lambda: _scenario(seed=True), TypeError, "seed", "True")
case("bool", "scenario-p0", lambda: _scenario(p0=[True] * 4), TypeError, "p0", "True")
case("bool", "scenario-setpoints", lambda: _scenario(setpoints=[[True] * 4]), TypeError, "setpoints", "True")
case("bool", "scenario-times", lambda: _scenario(times=[False]), TypeError, "times", "False")
case("bool", "step-t_step", lambda: _step(t_step=True), TypeError, "t_step", "True")
case("bool", "step-before", lambda: _step(before_psi=[False] * 4), TypeError, "before_psi", "False")
case("bool", "step-after", lambda: _step(after_psi=[True] * 4), TypeError, "after_psi", "True")
case("bool", "leak-chamber", lambda: Leak(t_start=0.5, chamber=True), TypeError, "chamber", "True")
case("bool", "leak-t_start", lambda: Leak(t_start=True), TypeError, "t_start", "True")
case("bool", "padload-volume", lambda: PadLoad(t_start=0.5, volume=True), TypeError, "volume", "True")
case("bool", "dropout-value", lambda: SensorDropout(t_start=0.5, value=True), TypeError, "value", "True")
case("bool", "supply-fraction", lambda: SupplyDrop(t_start=0.5, fraction=True), TypeError, "fraction", "True")
case("bool", "burst-factor", lambda: NoiseBurst(t_start=0.5, factor=True), TypeError, "factor", "True")
case("bool", "metric-band", lambda: metrics.response_time(_result(), band_psi=True), TypeError, "band_psi", "True")
case("bool", "metric-t0", lambda: metrics.response_time(_result(), t0=True), TypeError, "t0", "True")
case("bool", "metric-window", lambda: metrics.steady_state_error(_result(), window=True), TypeError,
     "window", "True")
case("bool", "metric-rise-lo", lambda: metrics.rise_time(_result(), lo=True), TypeError, r"\blo\b", "True")
case("bool", "metric-setpoint_aware", lambda: metrics.wall_dp_violation(_result(), setpoint_aware=1), TypeError,
     "setpoint_aware", "1")
case("bool", "metric-p_max", lambda: metrics.pressure_limit_violation(_result(), p_max_psi=True), TypeError,
     "p_max_psi", "True")
case("bool", "metric-t_event", lambda: metrics.event_response(_result(), _result(), t_event=True), TypeError,
     "t_event", "True")
case("bool", "pi-kp", lambda: IntegralSeparationPI(kp=True), TypeError, "kp", "True")
case("bool", "pi-ki-list", lambda: IntegralSeparationPI(ki=[True] * 4), TypeError, "ki", "True")
case("bool", "pi-separation", lambda: IntegralSeparationPI(separation=True), TypeError, "separation", "True")
case("bool", "pi-dt", lambda: IntegralSeparationPI(dt=True), TypeError, r"\bdt\b", "True")
case("bool", "pi-u_max", lambda: IntegralSeparationPI(u_max=True), TypeError, "u_max", "True")
case("bool", "pi-valve_gain", lambda: IntegralSeparationPI(valve_gain=True), TypeError, "valve_gain", "True")
case("bool", "pi-with_gains", lambda: IntegralSeparationPI().with_gains([True] * 4, ONE), TypeError, "kp", "True")
case("bool", "static-omega_c", lambda: StaticDecoupler(omega_c=True), TypeError, "omega_c", "True")
case("bool", "svd-omega", lambda: SVDController(omega=True), TypeError, "omega", "True")
case("bool", "svd-kp", lambda: SVDController(kp=[False] * 4), TypeError, "kp", "False")
case("bool", "openloop-commands", lambda: OpenLoop(times=[0.0], commands=[True] * 4), TypeError, "commands", "True")
case("bool", "rga-G", lambda: rga(np.eye(4, dtype=bool)), TypeError, r"\bG\b", "True")
case("bool", "rga-omega", lambda: rga_over_frequency(paper_model(), True), TypeError, "omega", "True")
case("bool", "report-threshold", lambda: interaction_report(paper_model(), _omega(), coupling_threshold=True),
     TypeError, "coupling_threshold", "True")
case("bool", "step-u0", lambda: paper_method(_T, _first_order(), True, t_step=0.5), TypeError, "u0", "True")
case("bool", "step-t_step-ident", lambda: paper_method(_T, _first_order(), 1.5, t_step=True), TypeError,
     "t_step", "True")
case("bool", "lsq-dead_time", lambda: least_squares(_T, _first_order(), 1.5, t_step=0.5, dead_time=1), TypeError,
     "dead_time", "1")
case("bool", "step-allow_negative_gain",
     lambda: paper_method(_T, _first_order(), 1.5, t_step=0.5, allow_negative_gain=1), TypeError,
     "allow_negative_gain", "1")
case("bool", "excitation-amplitude", lambda: excitation(amplitude=True), TypeError, "amplitude", "True")
case("bool", "mimo-check_coupling", lambda: identify_mimo(check_coupling=1), TypeError, "check_coupling", "1")
case("bool", "mimo-na", lambda: identify_mimo(na=True), TypeError, r"\bna\b", "True")
case("bool", "time-optimal-u_max", lambda: time_optimal_response(_plant().head, ZERO, ONE, u_max=True), TypeError,
     "u_max", "True")
case("bool", "identify-u0", lambda: identify(_plant(), u0=True), TypeError, "u0", "True")
case("bool", "head-creep_tau", lambda: HeadParams(creep_tau=True), TypeError, "creep_tau", "True")
case("bool", "head-volume", lambda: HeadParams(volume=[True] * 4), TypeError, "volume", "True")
case("bool", "actuator-deadband", lambda: ActuatorParams(deadband=True), TypeError, "deadband", "True")
case("bool", "sensor-adc_bits", lambda: SensorParams(adc_bits=True), TypeError, "adc_bits", "True")

# another shape: refused, never flattened or reshaped --------------------------------------------------------
case("shape", "scenario-p0-2d", lambda: _scenario(p0=[[1, 1], [1, 1]]), ValueError, "p0", r"shape \(2, 2\)")
case("shape", "scenario-p0-3", lambda: _scenario(p0=[1, 1, 1]), ValueError, "p0", r"shape \(3,\)")
case("shape", "scenario-times-2d", lambda: _scenario(times=[[0.0, 0.5]], setpoints=[ONE, ONE]), ValueError,
     "times", r"shape \(1, 2\)")
case("shape", "scenario-setpoints-flat", lambda: _scenario(times=[0.0, 0.5], setpoints=ONE + ONE), ValueError,
     "setpoints", r"\(2, 4\)", r"shape \(8,\)")
case("shape", "scenario-setpoints-3d", lambda: _scenario(setpoints=[[ONE]]), ValueError, "setpoints",
     r"shape \(1, 1, 4\)")
case("shape", "step-before-2d", lambda: _step(before_psi=[[0, 0], [0, 0]]), ValueError, "before_psi",
     r"shape \(2, 2\)")
case("shape", "step-after-3", lambda: _step(after_psi=[1, 1, 1]), ValueError, "after_psi", r"shape \(3,\)")
case("shape", "step-after-scalar", lambda: _step(after_psi=1.0), ValueError, "after_psi", r"shape \(\)")
case("shape", "padload-volume-2d", lambda: PadLoad(t_start=0.5, volume=[[1, 1], [1, 1]]), ValueError, "volume",
     r"shape \(2, 2\)")
case("shape", "padload-volume-3", lambda: PadLoad(t_start=0.5, volume=[1, 2, 3]), ValueError, "volume",
     r"shape \(3,\)")
case("shape", "pi-kp-row", lambda: IntegralSeparationPI(kp=np.ones((1, 4))), ValueError, "kp", r"shape \(1, 4\)")
case("shape", "pi-kp-2x2", lambda: IntegralSeparationPI(kp=[[1, 2], [3, 4]]), ValueError, "kp", r"shape \(2, 2\)")
case("shape", "pi-with_gains-3d", lambda: IntegralSeparationPI().with_gains(np.ones((2, 2, 4)), np.ones((2, 2, 4))),
     ValueError, "kp", r"shape \(2, 2, 4\)")
case("shape", "pi-with_gains-mixed", lambda: IntegralSeparationPI().with_gains(np.ones((3, 4)), np.ones((2, 4))),
     ValueError, "ki", r"\(3, 4\) and \(2, 4\)")
case("shape", "time-optimal-p0-2d", lambda: time_optimal_response(_plant().head, [[0, 0], [0, 0]], ONE), ValueError,
     "p0_kpa", r"shape \(2, 2\)")
case("shape", "time-optimal-r-3", lambda: time_optimal_response(_plant().head, ZERO, [1, 1, 1]), ValueError,
     "r_kpa", r"shape \(3,\)")
case("shape", "mass-bound-p0-2d", lambda: mass_bound(_plant().head, np.zeros((2, 2)), ONE), ValueError, "p0_kpa",
     r"shape \(2, 2\)")
case("shape", "replay-u-1d", lambda: replay(_plant().head, ZERO, ONE), ValueError, r"\bu\b", r"shape \(4,\)")
case("shape", "step-t-2d", lambda: paper_method(_T.reshape(-1, 2), _first_order(), 1.5), ValueError, r"\bt\b",
     r"shape \(300, 2\)")
case("shape", "step-y-2d", lambda: paper_method(_T, np.stack([_first_order()] * 2, axis=1), 1.5), ValueError,
     r"\by\b", r"shape \(600, 2\)")
case("shape", "step-saturation-3", lambda: paper_method(_T, _first_order(), 1.5, t_step=0.5, saturation=(0, 1, 2)),
     ValueError, "saturation", r"shape \(3,\)")
case("shape", "excitation-u_op-2d", lambda: excitation(u_op=np.ones((2, 4))), ValueError, "u_op", r"shape \(2, 4\)")
case("shape", "head-volume-2d", lambda: HeadParams(volume=np.ones((2, 4))), ValueError, "volume",
     r"shape \(2, 4\)")
case("shape", "openloop-times-2d", lambda: OpenLoop(times=[[0.0, 0.3]], commands=[ONE, ONE]), ValueError, "times",
     r"shape \(1, 2\)")
case("shape", "openloop-commands-flat", lambda: OpenLoop(times=[0.0, 0.3], commands=ONE + ONE), ValueError,
     "commands", r"shape \(8,\)")
case("shape", "dac-operating-point-2d", lambda: dac_operating_point(_plant(), np.ones((2, 4))), ValueError,
     "p_op_kpa", r"shape \(2, 4\)")
case("shape", "rga-1d", lambda: rga([1.0, 2.0, 3.0]), ValueError, r"\bG\b", r"shape \(3,\)")
case("shape", "rga-4d", lambda: rga(np.ones((2, 2, 2, 2))), ValueError, r"\bG\b", r"shape \(2, 2, 2, 2\)")
case("shape", "omega-2d", lambda: rga_over_frequency(paper_model(), [[1.0, 2.0], [3.0, 4.0]]), ValueError, "omega",
     r"shape \(2, 2\)")
case("shape", "pairing-3x3", lambda: rga_number(np.eye(4) * 10 + 1, pairing=np.eye(3)), ValueError, "pairing",
     r"shape \(3, 3\)")

# a time after the end of the run never happens -----------------------------------------------------------------
case("after-end", "step-at-end", lambda: _step(t_step=5.0), ValueError, r"t_step = 5 s", "after the end")
case("after-end", "step-after-end", lambda: _step(t_step=6.0), ValueError, r"t_step = 6 s", "never happen")
case("after-end", "step-between-last-sample-and-end", lambda: _step(t_step=4.995), ValueError,
     r"t = 4\.995 s never happens", r"last sample .* 4\.99 s")
case("after-end", "step-negative", lambda: _step(t_step=-1.0), ValueError, "t_step", "-1")
case("after-end", "scenario-times-after-end", lambda: _scenario(times=[0.0, 2.0], setpoints=[ONE, ZERO]),
     ValueError, r"times: .* t = 2 s never happens")
case("after-end", "scenario-times-not-from-0", lambda: _scenario(times=[0.2]), ValueError, "times",
     r"start at 0 s, got \[0\.2\]")
case("after-end", "scenario-times-decreasing", lambda: _scenario(times=[0.0, 0.5, 0.3], setpoints=[ONE] * 3),
     ValueError, "times", r"increase strictly, got \[0\.0, 0\.5, 0\.3\]")
case("after-end", "event-after-end", lambda: _scenario(events=[Leak(t_start=2.0)]), ValueError,
     r"t_start = 2 s", "after the end")
case("after-end", "event-in-last-sample", lambda: _scenario(events=[ValveStick(t_start=0.995)]), ValueError,
     r"t_start = 0\.995 s", "never happen")
case("after-end", "event-t_end-before-start", lambda: Leak(t_start=1.0, t_end=0.5), ValueError, "t_end",
     r"0\.5 s", "t_start")
case("after-end", "duration-not-whole-samples", lambda: _scenario(dt=0.3), ValueError, r"duration = 1 s",
     r"dt = 0\.3 s")
case("after-end", "metric-t0-after-end", lambda: metrics.response_time(_result(), t0=5.0), ValueError,
     r"t0 = 5 s", r"outside the run \[0, 1\)")
case("after-end", "metric-t1-after-end", lambda: metrics.response_time(_result(), t1=50.0), ValueError,
     r"t1 = 50 s", "after the end of the run")
case("after-end", "metric-t1-before-t0", lambda: metrics.iae(_result(), t0=0.5, t1=0.2), ValueError,
     r"t1 = 0\.2 s", r"t0 = 0\.5 s")
case("after-end", "metric-t0-negative", lambda: metrics.overshoot(_result(), t0=-1.0), ValueError, r"t0 = -1 s")
case("after-end", "metric-window-too-long", lambda: metrics.steady_state_error(_result(), window=10.0), ValueError,
     r"window = 10 s", "longer than the segment")
case("after-end", "identification-t_step-after-end",
     lambda: run_step_experiment(_plant(), PROTOCOL[0], t_step=9.0, duration=8.0), ValueError,
     r"t_step = 9 s", "duration 8 s")
case("after-end", "identification-t_step-outside-data", lambda: paper_method(_T, _first_order(), 1.5, t_step=10.0),
     ValueError, "t_step 10", "outside the data")

# seeds -----------------------------------------------------------------------------------------------------------
case("seed", "simulate-string", lambda: _sim("12"), TypeError, "seeds", "'12'")
case("seed", "simulate-fraction", lambda: _sim(1.5), TypeError, "seeds", r"1\.5")
case("seed", "simulate-negative", lambda: _sim(-1), ValueError, "seeds", "-1")
case("seed", "simulate-bool", lambda: _sim(True), TypeError, "seeds", "True")
case("seed", "simulate-list-with-string", lambda: _sim([1, "2"]), TypeError, r"seeds\[1\]", "'2'")
case("seed", "simulate-list-with-bool", lambda: _sim([False]), TypeError, r"seeds\[0\]", "False")
case("seed", "simulate-too-large", lambda: _sim(2**64), ValueError, "seeds", str(2**64))
case("seed", "scenario-string", lambda: _scenario(seed="1"), TypeError, "seed", "'1'")
case("seed", "scenario-with_seed-fraction", lambda: _scenario().with_seed(1.5), TypeError, "seed", r"1\.5")
case("seed", "excitation-string", lambda: excitation(seed="12"), TypeError, "seed", "'12'")
case("seed", "excitation-bool", lambda: excitation(seed=True), TypeError, "seed", "True")
case("seed", "mimo-negative", lambda: identify_mimo(seed=-1), ValueError, "seed", "-1")
case("seed", "mimo-validation-fraction", lambda: identify_mimo(validation_seed=1.5), TypeError, "validation_seed",
     r"1\.5")

# parameter files -------------------------------------------------------------------------------------------------
case("toml", "empty", lambda p: Plant.from_toml(_toml(p, "")), ValueError, r"head\.toml", "no parameter in the file")
case("toml", "only-meta", lambda p: Plant.from_toml(_toml(p, "[meta]\nnote = 'x'\n")), ValueError,
     "no parameter in the file")
case("toml", "empty-sections", lambda p: Plant.from_toml(_toml(p, "[head]\n[sensor]\n")), ValueError,
     "no parameter in the file")
case("toml", "misspelled-section", lambda p: Plant.from_toml(_toml(p, "[haed]\nvolume = 1\n")), ValueError,
     "unknown section", "'haed'")
case("toml", "misspelled-key", lambda p: Plant.from_toml(_toml(p, "[head]\nvolum = 1\n")), ValueError,
     "unknown parameter", "'volum'")
case("toml", "wrong-shape", lambda p: Plant.from_toml(_toml(p, "[head]\nvolume = [1, 2]\n")), ValueError,
     "volume", r"shape \(2,\)")
case("toml", "boolean", lambda p: Plant.from_toml(_toml(p, "[head]\nvolume = true\n")), ValueError, "volume",
     "True")
case("toml", "negative", lambda p: Plant.from_toml(_toml(p, "[head]\ncreep_tau = -1.0\n")), ValueError,
     "creep_tau", "-1")
case("toml", "not-toml", lambda p: Plant.from_toml(_toml(p, "[head\n")), ValueError, r"head\.toml",
     "not valid TOML")
case("toml", "missing-file", lambda p: Plant.from_toml(p / "no_such.toml"), FileNotFoundError, r"no_such\.toml")

# python-control's layout given to the analysis -------------------------------------------------------------------
PC_LAYOUT = (r"has shape \(4, 4, 50\)", r"python-control's layout", r"layout='control'")
case("rga-layout", "rga", lambda: rga(_pc_response()), ValueError, r"\bG\b", *PC_LAYOUT)
case("rga-layout", "rga_number", lambda: rga_number(_pc_response()), ValueError, r"\bG\b", *PC_LAYOUT)
case("rga-layout", "condition_number", lambda: condition_number(_pc_response()), ValueError, *PC_LAYOUT)
case("rga-layout", "min_condition_number", lambda: min_condition_number(_pc_response()), ValueError, *PC_LAYOUT)
case("rga-layout", "rga_over_frequency", lambda: rga_over_frequency(_pc_response(), _omega()), ValueError,
     r"\bsys\b", *PC_LAYOUT)
case("rga-layout", "singular_values", lambda: singular_values(_pc_response(), _omega()), ValueError, *PC_LAYOUT)
case("rga-layout", "interaction_report", lambda: interaction_report(_pc_response(), _omega()), ValueError,
     *PC_LAYOUT)
case("rga-layout", "as_frequency_response", lambda: as_frequency_response(_pc_response()), ValueError, *PC_LAYOUT)
case("rga-layout", "non-square-with-omega", lambda: as_frequency_response(_pc_response()[:, :2], _omega()),
     ValueError, r"has shape \(4, 2, 50\)", r"layout='control'")
case("rga-layout", "unknown-layout", lambda: rga(np.eye(2), layout="pc"), ValueError, "layout", "'pc'")
case("rga-layout", "a-system-is-not-a-gain", lambda: rga(paper_model().to_statespace()), TypeError, r"\bG\b",
     "StateSpace", "rga_over_frequency")

# step identification: wrong step time, descending step ---------------------------------------------------------
case("step-ident", "head-step-time-early", lambda: paper_method(*_head_step(), 1.5, t_step=0.3), ValueError,
     r"t_step = 0\.3 s", r"disagree by 1\.9\dx", r"\(0\.7\d+, 0\.48\d*, 0\.37\d* s\)")
case("step-ident", "head-step-time-0.5s-early", lambda: paper_method(*_head_step(), 1.5, t_step=0.0), ValueError,
     r"t_step = 0 s", r"disagree by 2\.5\dx")
case("step-ident", "head-step-time-early-lsq", lambda: least_squares(*_head_step(), 1.5, t_step=0.3), ValueError,
     r"t_step = 0\.3 s", "disagree")
case("step-ident", "head-step-time-late", lambda: paper_method(*_head_step(), 1.5, t_step=0.6), ValueError,
     r"t_step = 0\.6 s", "already moves before it")
case("step-ident", "synthetic-step-time-late-lsq", lambda: least_squares(_T, _first_order(), 1.5, t_step=0.6),
     ValueError, r"t_step = 0\.6 s", "already moves before it")
case("step-ident", "descending-positive-u0",
     lambda: paper_method(_T, 4.0 + 15.0 - _first_order(), 1.5, t_step=0.5), ValueError, r"u0 = \+1\.5 V",
     r"negative gain K = -10")
case("step-ident", "descending-positive-u0-lsq",
     lambda: least_squares(_T, 4.0 + 15.0 - _first_order(), 1.5, t_step=0.5), ValueError, r"u0 = \+1\.5 V",
     "negative gain")
case("step-ident", "u0-zero", lambda: paper_method(_T, _first_order(), 0.0, t_step=0.5), ValueError, "u0", "0")
case("step-ident", "max_spread-1", lambda: paper_method(_T, _first_order(), 1.5, t_step=0.5, max_spread=1.0),
     ValueError, "max_spread", "1")
case("step-ident", "tail-zero", lambda: paper_method(_T, _first_order(), 1.5, t_step=0.5, tail=0.0), ValueError,
     "tail", "0")
case("step-ident", "confidence-above-1",
     lambda: least_squares(_T, _first_order(), 1.5, t_step=0.5, confidence=1.5), ValueError, "confidence", r"1\.5")
case("step-ident", "saturation-reversed",
     lambda: paper_method(_T, _first_order(), 1.5, t_step=0.5, saturation=(5.0, 1.0)), ValueError, "saturation",
     r"\[5\.0, 1\.0\]")
case("step-ident", "identify-u0-zero", lambda: identify(_plant(), u0=0.0), ValueError, "u0", "0")
case("step-ident", "identify-plant-string", lambda: identify("plant"), TypeError, "plant", "str")
case("step-ident", "identify-experiments", lambda: identify(_plant(), experiments=[1]), TypeError, "experiments",
     r"\[1\]")

# misspelled names --------------------------------------------------------------------------------------------------
case("names", "dynamic-kind", lambda: DynamicDecoupler(kind="idael"), ValueError, "kind", "'idael'",
     "did you mean 'ideal'")
case("names", "dynamic-kind-number", lambda: DynamicDecoupler(kind=1), ValueError, "kind", "1")
case("names", "metric-signal", lambda: metrics.response_time(_result(), signal="meas"), ValueError, "signal",
     "'meas'", "did you mean 'measured'")
case("names", "identify-method", lambda: identify(_plant(), method="lsqq"), ValueError, "method", "'lsqq'",
     "did you mean 'lsq'")
case("names", "excitation-kind", lambda: excitation(kind="multi-sine"), ValueError, "kind", "'multi-sine'")
case("names", "mimo-structure", lambda: identify_mimo(structure="ful"), ValueError, "structure", "'ful'")
case("names", "events-string", lambda: _scenario(events="leak"), TypeError, "events", "str")
case("names", "events-class", lambda: _scenario(events=[Leak]), TypeError, "events", "a class")
case("names", "scenario-name-number", lambda: _scenario(name=3), TypeError, "name", "3")

# values out of range -------------------------------------------------------------------------------------------
case("range", "scenario-negative-setpoint", lambda: _scenario(setpoints=[[-1.0, 0, 0, 0]]), ValueError,
     "setpoints", r"-1\.0")
case("range", "scenario-negative-p0", lambda: _scenario(p0=[0, -2.0, 0, 0]), ValueError, "p0", r"-2\.0")
case("range", "scenario-nan-setpoint", lambda: _scenario(setpoints=[[np.nan, 0, 0, 0]]), ValueError, "setpoints",
     "nan")
case("range", "step-negative-psi", lambda: _step(after_psi=[-1.0, 0, 0, 0]), ValueError, "after_psi", r"-1\.0")
case("range", "leak-chamber-5", lambda: Leak(t_start=0.5, chamber=5), ValueError, "chamber", "5")
case("range", "supply-fraction-1", lambda: SupplyDrop(t_start=0.5, fraction=1.0), ValueError, "fraction", "1")
case("range", "metric-band-negative", lambda: metrics.response_time(_result(), band_psi=-0.02), ValueError,
     "band_psi", r"-0\.02")
case("range", "metric-window-negative", lambda: metrics.steady_state_error(_result(), window=-1.0), ValueError,
     "window", "-1")
case("range", "metric-rise-lo-above-hi", lambda: metrics.rise_time(_result(), lo=0.9, hi=0.1), ValueError,
     r"lo = 0\.9", r"hi = 0\.1")
case("range", "metric-wall-band", lambda: metrics.wall_allowance(_result(), band_psi=-1.0), ValueError, "band_psi",
     "-1")
case("range", "metric-dp_max-bare", lambda: metrics.wall_dp_violation(_result(), dp_max_psi=-1.0,
                                                                       setpoint_aware=False), ValueError,
     "dp_max_psi", "-1")
case("range", "metric-t0-nan", lambda: metrics.iae(_result(), t0=float("nan")), ValueError, "t0", "nan")
case("range", "metric-t0-string", lambda: metrics.iae(_result(), t0="0.5"), TypeError, "t0", "'0.5'")
case("range", "metric-not-a-result", lambda: metrics.iae(np.zeros((10, 4))), TypeError, "res", "ndarray")
case("range", "pi-kp-zero", lambda: IntegralSeparationPI(kp=0.0), ValueError, "kp", r"0\.0")
case("range", "pi-kp-negative", lambda: IntegralSeparationPI(kp=-1.0), ValueError, "kp", r"-1\.0")
case("range", "pi-separation-1", lambda: IntegralSeparationPI(separation=1.0), ValueError, "separation", "1")
case("range", "pi-limits-reversed", lambda: IntegralSeparationPI(u_min=5.0, u_max=2.0), ValueError, "u_min",
     r"\[5\.0, 2\.0\]")
case("range", "pi-ki-nan", lambda: IntegralSeparationPI(ki=np.nan), ValueError, "ki", "nan")
case("range", "static-omega_c-above-nyquist", lambda: StaticDecoupler(omega_c=1e6), ValueError, "omega_c", "1e"
     r"\+06")
case("range", "svd-omega-string", lambda: SVDController(omega="1"), TypeError, "omega", "'1'")
case("range", "omega-negative", lambda: rga_over_frequency(paper_model(), [-1.0, 1.0]), ValueError, "omega",
     r"-1\.0")
case("range", "omega-string", lambda: singular_values(paper_model(), "1"), TypeError, "omega", "'1'")
case("range", "omega-complex", lambda: as_frequency_response(paper_model(), [1j]), TypeError, "omega", "1j")
case("range", "niederlinski-not-square", lambda: niederlinski_index(np.ones((3, 2))), ValueError, "square",
     r"shape \(3, 2\)")
case("range", "pairing-not-a-permutation", lambda: rga_number(np.eye(2) * 2 + 0.1, pairing=np.ones((2, 2))),
     ValueError, "pairing", r"row sums \[2\.0, 2\.0\]")
case("range", "time-optimal-head", lambda: time_optimal_response(_plant(), ZERO, ONE), TypeError, "head", "Plant")
case("range", "time-optimal-n_starts", lambda: time_optimal_response(_plant().head, ZERO, ONE, n_starts=3),
     ValueError, "n_starts", "3")
case("range", "time-optimal-max_iter", lambda: time_optimal_response(_plant().head, ZERO, ONE, max_iter=0),
     ValueError, "max_iter", "0")
case("range", "time-optimal-band-margin", lambda: time_optimal_response(_plant().head, ZERO, ONE,
                                                                       band_margin_kpa=1.0), ValueError,
     "band_margin_kpa", "1")
case("range", "time-optimal-ipopt-options", lambda: time_optimal_response(_plant().head, ZERO, ONE,
                                                                         ipopt_options=["x"]), TypeError,
     "ipopt_options", "list")
case("range", "time-optimal-unreachable", lambda: time_optimal_response(_plant().head, ZERO, [10, 10, 101, 10]),
     ValueError, "r_kpa", "101", "infeasible")
case("range", "excitation-f_min", lambda: excitation(kind="multisine", f_min=True), TypeError, "f_min", "True")
case("range", "identify-mimo-duration", lambda: identify_mimo(duration=0.0), ValueError, "duration", "0")


@pytest.mark.parametrize("call, error, patterns", CASES)
def test_bad_input_is_refused_with_its_name_and_value(call, error, patterns, tmp_path):
    import inspect

    args = (tmp_path,) if inspect.signature(call).parameters else ()
    with pytest.raises(error) as info:
        call(*args)
    exc = info.value
    message = exc.args[0] if isinstance(exc, KeyError) and exc.args else str(exc)
    message = str(message)
    for pattern in patterns:
        assert re.search(pattern, message), f"{pattern!r} not in the message: {message}"


# --------------------------------------------------------------------------- the command line
@pytest.fixture
def fake_study(monkeypatch):
    """A study registered as ``fake``: ``--tables a b ...`` writes one table per name."""
    mod = types.ModuleType("mimo_cmp_bad_inputs_fake_study")
    mod.DESCRIPTION = "fake study of the bad-input catalogue"

    def add_arguments(parser):
        parser.add_argument("--tables", nargs="+", default=["main"])

    def run(ctx, args):
        for stem in args.tables:
            ctx.write_table(stem, pd.DataFrame({"x": [1.0]}), echo=False)

    mod.add_arguments, mod.run = add_arguments, run
    monkeypatch.setitem(sys.modules, mod.__name__, mod)
    monkeypatch.setitem(STUDIES, "fake", mod.__name__)
    return mod


CLI_CASES = []


def cli_case(name, argv, *patterns, files=None):
    """``mimo-cmp run ARGV --out TMP`` must exit 2 with one line holding ``patterns``; ``files``: set up first."""
    CLI_CASES.append(pytest.param(argv, patterns, files, id=f"cli/{name}"))


def _write_files(tmp_path, files):
    for name, text in (files or {}).items():
        (tmp_path / name).write_text(text)


cli_case("comparison-misspelled-robust-controller", ["comparison", "--robust-controllers", "lqii"],
         "--robust-controllers", "'lqii'", "did you mean 'lqi'")
cli_case("comparison-unknown-controller", ["comparison", "--controllers", "pi_paper_t2", "pid"], "--controllers",
         "'pid'")
cli_case("comparison-duplicate-controller", ["comparison", "--controllers", "lqi", "lqi"], "--controllers",
         "more than once", "lqi")
cli_case("comparison-contradiction", ["comparison", "--no-robustness", "--robust-controllers", "lqi"],
         "--robust-controllers", "--no-robustness")
cli_case("comparison-supervised-contradiction", ["comparison", "--no-supervised", "--supervised-all"],
         "--supervised-all", "--no-supervised")
cli_case("comparison-missing-params", ["comparison", "--params", "no_such_head.toml"], "--params",
         "no_such_head.toml")
cli_case("comparison-empty-params", ["comparison", "--params", "{tmp}/empty.toml"], "--params", "empty.toml",
         "no parameter in the file", files={"empty.toml": ""})
cli_case("comparison-bad-params-key", ["comparison", "--params", "{tmp}/typo.toml"], "--params", "'volum'",
         files={"typo.toml": "[head]\nvolum = 1\n"})
cli_case("comparison-params-folder", ["comparison", "--params", "{tmp}"], "--params", "folder")
cli_case("comparison-n-plants-zero", ["comparison", "--n-plants", "0"], "--n-plants", "positive integer", "0")
cli_case("comparison-n-seeds-negative", ["comparison", "--n-seeds", "-1"], "--n-seeds", "-1")
cli_case("comparison-n-jobs-zero", ["comparison", "--n-jobs", "0"], "--n-jobs", "got 0")
cli_case("comparison-unknown-option", ["comparison", "--robust-controler", "lqi"], "unrecognized arguments",
         "--robust-controler")
cli_case("comparison-out-is-a-file", ["comparison", "--out", "{tmp}/blocker"], "--out", "blocker",
         "cannot write", files={"blocker": "a file"})
cli_case("robustness-unknown-controller", ["robustness", "--controllers", "lqi,foo"], "--controllers", "'foo'")
cli_case("robustness-scheduler-without-dask", ["robustness", "--scheduler", "tcp://host:8786"], "--scheduler",
         "tcp://host:8786", "--backend dask")
cli_case("robustness-unknown-backend", ["robustness", "--backend", "spark"], "--backend", "'spark'")
cli_case("benchmark-horizon-too-long", ["benchmark", "--baseline-horizon", "50"], "--baseline-horizon", "50")
cli_case("benchmark-batch-zero", ["benchmark", "--batch", "0"], "--batch", "0")
cli_case("benchmark-repeats-text", ["benchmark", "--repeats", "x"], "--repeats", "'x'")
cli_case("table1-params-not-toml", ["table1", "--params", "{tmp}/head.txt"], "--params", "not valid TOML",
         files={"head.txt": "volume: 1\n"})
cli_case("identification-amplitude-negative", ["identification", "--amplitude", "-1"], "--amplitude", "'-1'")
cli_case("identification-na-zero", ["identification", "--na", "0"], "--na", "0")
cli_case("mpc-benchmark-horizon-zero", ["mpc_benchmark", "--horizons", "10", "0"], "--horizons", "0")
cli_case("calibration-missing-params", ["calibration", "--params", "nope.toml"], "--params", "nope.toml")
cli_case("seed-negative", ["fake", "--seed", "-1"], "--seed", "-1")
cli_case("seed-fraction", ["fake", "--seed", "1.5"], "--seed", r"'1\.5'")
cli_case("unknown-study", ["comparsion"], "unknown study 'comparsion'")


@pytest.mark.parametrize("argv, patterns, files", CLI_CASES)
def test_cli_mistake_is_one_line_before_anything_runs(argv, patterns, files, fake_study, tmp_path, capsys):
    _write_files(tmp_path, files)
    argv = [a.replace("{tmp}", str(tmp_path)) for a in argv]
    out = tmp_path / "results"
    if "--out" not in argv:
        argv += ["--out", str(out)]
    try:
        code = main(["run", *argv])
    except SystemExit as exc:  # pragma: no cover - main returns its codes
        code = exc.code
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert code == 2, err
    assert len(lines) == 1 and "Traceback" not in err, err
    assert "error" in lines[0]
    for pattern in patterns:
        assert re.search(pattern, lines[0]), f"{pattern!r} not in: {lines[0]}"
    assert not out.exists()  # refused before the study wrote (or created) anything


# --------------------------------------------------------------------------- a rerun into the same --out
def test_rerun_with_fewer_outputs_leaves_no_stale_file(fake_study, tmp_path):
    out = tmp_path / "results"
    assert main(["run", "fake", "--quiet", "--out", str(out), "--tables", "main", "robustness_summary"]) == 0
    assert (out / "fake" / "robustness_summary.csv").is_file()
    assert main(["run", "fake", "--quiet", "--out", str(out), "--tables", "main"]) == 0
    manifest = json.loads((out / "fake" / "manifest.json").read_text())
    on_disk = sorted(p.name for p in (out / "fake").iterdir())
    # every file in the folder is listed by the manifest of the run that wrote it
    assert on_disk == sorted(manifest["files"] + ["manifest.json"])
    assert manifest["removed_stale_files"] == ["robustness_summary.csv", "robustness_summary.md"]


#: classes tested by a test of their own rather than by error cases (not an error: the fix removes the files)
OWN_TESTS = {"stale": test_rerun_with_fewer_outputs_leaves_no_stale_file}


# --------------------------------------------------------------------------- the catalogue itself
def test_partial_parameter_file_means_the_calibrated_head(tmp_path):
    # the other half of the TOML class: a partial file changes only what it names
    plant = Plant.from_toml(_toml(tmp_path, "[head]\ncreep_tau = 2.0\n"))
    default = Plant.default()
    assert plant.head.creep_tau == 2.0
    assert plant.head.replace(creep_tau=default.head.creep_tau) == default.head
    assert plant.actuator == default.actuator and plant.sensor == default.sensor


def test_the_catalogue_holds_at_least_100_cases_and_every_class():
    ids = [p.id for p in CASES] + [p.id for p in CLI_CASES]
    assert len(ids) == len(set(ids)), "ids must be unique"
    assert len(ids) >= 100, len(ids)
    counts = {cls: sum(i.startswith(f"{cls}/") for i in ids) for cls in CLASSES}
    missing = [cls for cls, n in counts.items() if n == 0 and cls not in OWN_TESTS]
    assert not missing, counts


def test_the_estimator_tradeoff_table_refuses_a_negative_process_noise(default_plant):
    from mimo_cmp.evaluation.mpc_speed import estimator_tradeoff_table

    for bad in ([-1.0], [float("nan")], []):
        with pytest.raises(ValueError, match="kf_q_p must be finite and >= 0"):
            estimator_tradeoff_table(default_plant, kf_q_p=bad)
    # the disturbance's random walk: one per kf_q_p, finite and positive (checked before any run)
    for bad in ([1.0], [1.0, 0.0], [1.0, float("inf")]):
        with pytest.raises(ValueError, match="kf_q_d must be finite, > 0 and one per kf_q_p"):
            estimator_tradeoff_table(default_plant, kf_q_p=[1e-3, 0.1], kf_q_d=bad)
