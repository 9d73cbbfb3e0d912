"""Identification experiments on the nonlinear head: excitations, operating point, step comparisons.

Everything that runs the simulator for the MIMO identification lives here;
the fitting itself (:mod:`mimo_cmp.identification.arx`) and the signal
design (:mod:`mimo_cmp.identification.signals`) do not import it.

* :func:`run_excitation`: a command sequence applied open loop to the
  nonlinear plant (with its sensor noise);
* :func:`flow_limit_fraction`: how often the fill or vent flow of a chamber
  is at its limit during such a run;
* :func:`dac_operating_point`: the operating command on the D/A grid and the
  pressures it holds;
* :func:`step_comparison` and :func:`coupling_peaks`: a model's step
  responses against those of the noise-free nonlinear plant, and the
  neighbour peaks (:class:`CouplingPeak`) of every adjacent pair.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mimo_cmp.controllers.base import OpenLoop
from mimo_cmp.identification.arx import ArxModel
from mimo_cmp.plants.head import SIM_SUBSTEPS, flow, prepare
from mimo_cmp.plants.params import N_ZONES, Plant
from mimo_cmp.sim.scenario import Scenario
from mimo_cmp.sim.simulator import simulate
from mimo_cmp.validation import array, positive, real
from mimo_cmp.validation import seed as _seed

__all__ = [
    "COUPLING_STEP_V",
    "CouplingPeak",
    "coupling_peaks",
    "dac_operating_point",
    "flow_limit_fraction",
    "run_excitation",
    "step_comparison",
]

#: Default step of the coupling-peak check, V.
COUPLING_STEP_V = 0.3


def run_excitation(plant, u, *, dt=0.01, p0=None, seed=0, n_substeps=SIM_SUBSTEPS, record_states=False):
    """Apply a command sequence open loop to the nonlinear plant (sensor noise of ``plant``).

    Parameters
    ----------
    plant : Plant
    u : (n, 4) array_like, V
        Command per sample (held by the D/A converter).
    dt : float, s
    p0 : (4,) array_like, kPa, optional
        Initial equilibrium pressures (default ``K u[0]``: at rest under the first command).
    seed : int
        Sensor-noise seed.
    n_substeps : int
        RK4 steps per sample (see :func:`~mimo_cmp.sim.simulator.simulate`).
    record_states : bool
        Keep the plant state (for :func:`flow_limit_fraction`).

    Returns
    -------
    SimResult
    """
    u = array("u", u, (None, N_ZONES), unit="V")
    n = u.shape[0]
    dt = positive("dt", dt, unit="s")
    seed = _seed("seed", seed)
    p0 = plant.head.valve_gain * u[0] if p0 is None else array("p0", p0, (N_ZONES,), unit="kPa")
    t = np.arange(n) * dt
    keep = np.ones(n, dtype=bool)
    keep[1:] = np.any(u[1:] != u[:-1], axis=1)  # switching instants only
    ctrl = OpenLoop(times=t[keep], commands=u[keep], dt=dt, u_min=plant.actuator.u_min, u_max=plant.actuator.u_max)
    sc = Scenario(n * dt, [0.0], [np.maximum(p0, 0.0)], p0=np.maximum(p0, 0.0), seed=int(seed), dt=dt,
                  name="open-loop excitation")
    return simulate(plant, ctrl, sc, n_substeps=n_substeps, record_states=record_states)


def flow_limit_fraction(plant: Plant, res) -> np.ndarray:
    """Fraction of the samples at which each chamber's fill or vent flow is at its limit.

    Parameters
    ----------
    plant : Plant
        The plant ``res`` was simulated with (its fill and vent limits).
    res : SimResult
        A run that holds the states (``record_states=True``, as
        :func:`run_excitation` can keep them).

    Returns
    -------
    (4,) ndarray
        Fraction of the samples, 0 to 1, per chamber.
    """
    if res.x is None:
        raise ValueError("the result holds no states: simulate with record_states=True")
    h = plant.head
    q = flow(res.x, prepare(h))
    at = (q >= h.fill_max * (1 - 1e-9)) | (q <= -h.vent_max * (1 - 1e-9))
    return at.reshape(-1, N_ZONES).mean(axis=0)


def dac_operating_point(plant: Plant, p_op_kpa):
    """Valve command on the D/A grid nearest to ``p_op / K`` and the pressures it holds.

    Holding a command that the D/A converter can put out exactly means the
    plant really rests at the operating point (no slow drift by a
    quantisation step at the start of every record).

    Parameters
    ----------
    plant : Plant
        Its valve gain ``K`` (kPa/V) and D/A converter (range, bits; no
        rounding if ``dac_bits`` is 0).
    p_op_kpa : (4,) array_like, kPa
        Wanted operating pressures.

    Returns
    -------
    u_op : (4,) ndarray, V
    p_op : (4,) ndarray, kPa
    """
    act = plant.actuator
    u = array("p_op_kpa", p_op_kpa, (N_ZONES,), unit="kPa") / plant.head.valve_gain
    if act.dac_bits:
        q = (act.u_max - act.u_min) / (2**act.dac_bits - 1)
        u = act.u_min + np.round((u - act.u_min) / q) * q
    return u, u * plant.head.valve_gain


@dataclass(frozen=True)
class CouplingPeak:
    """Peak deviation of neighbour ``zone`` when ``stepped`` is stepped: model vs nonlinear plant.

    Attributes
    ----------
    stepped, zone : int
        The stepped zone and its neighbour, 1-based.
    model_kpa, plant_kpa : float, kPa
        Peak ``|dp|`` of the neighbour in the model's and in the plant's response.
    ratio : float
        ``model_kpa / plant_kpa`` (NaN if the plant's peak is 0).
    t_peak_model_s, t_peak_plant_s : float, s
        Time of the peaks after the step.
    """

    stepped: int
    zone: int
    model_kpa: float
    plant_kpa: float
    ratio: float
    t_peak_model_s: float
    t_peak_plant_s: float


def step_comparison(model, plant: Plant, *, step=COUPLING_STEP_V, p_op=None, duration=3.0, zones=(1, 2, 3, 4)):
    """Step responses of a model and of the noise-free nonlinear plant, each zone stepped alone.

    Each zone ``j`` in ``zones`` is stepped by ``step`` V from the operating
    point, open loop. The plant's response is its true pressure with the
    sensor noise switched off, minus the run without a step (so only the
    step's effect remains, not the slow settling of a D/A-rounded operating
    point). The model's is its exact discrete step response.

    Parameters
    ----------
    model : ArxModel or LinearModel (discrete)
    plant : Plant
    step : float, V
    p_op : (4,) array_like, kPa, optional
        Operating pressures (default: the model's ``y_op``); the plant holds
        them with the D/A-grid command of :func:`dac_operating_point`.
    duration : float, s
    zones : iterable of int, 1-based

    Returns
    -------
    dict
        ``t`` (n,) s from the step; ``model`` and ``plant`` (n, 4, 4) kPa,
        ``[k, i, j]``: deviation of chamber ``i + 1`` after the step of zone
        ``j + 1`` (NaN for zones not stepped); ``step`` V; ``u_op`` V.
    """
    lin = model.to_linear_model() if isinstance(model, ArxModel) else model
    if not lin.is_discrete:
        raise ValueError("step_comparison needs a discrete model (its sample time sets the plant's)")
    dt = lin.dt
    p_op = lin.y_op if p_op is None else array("p_op", p_op, (N_ZONES,), unit="kPa")
    step = real("step", step, unit="V")
    duration = positive("duration", duration, unit="s")
    u_op, p_hold = dac_operating_point(plant, p_op)
    quiet = plant.replace(sensor=plant.sensor.replace(noise_std=0.0))
    n = int(round(duration / dt)) + 1
    sr = lin.step_response((n - 1) * dt)
    ym = np.full((n, 4, 4), np.nan)
    yp = np.full((n, 4, 4), np.nan)
    base = run_excitation(quiet, np.repeat(u_op[None], n + 1, axis=0), dt=dt, p0=p_hold).p
    for j in zones:
        u = np.repeat(u_op[None], n + 1, axis=0)
        u[1:, j - 1] += step  # the first sample is the rest state, the step acts from the second on
        yp[:, :, j - 1] = (run_excitation(quiet, u, dt=dt, p0=p_hold).p - base)[1:]
        ym[:, :, j - 1] = step * sr.y[:, :, j - 1]
    return {"t": np.arange(n) * dt, "model": ym, "plant": yp, "step": float(step), "u_op": u_op}


def coupling_peaks(model, plant: Plant, *, step=COUPLING_STEP_V, p_op=None, duration=3.0, pairs=None,
                   comparison=None):
    """Off-diagonal step responses of a model against the noise-free nonlinear plant.

    For each zone ``j`` stepped by ``step`` V from the operating point (open
    loop), the peak ``|dp_i|`` of each adjacent neighbour ``i`` (``|i - j| = 1``)
    over ``duration`` s, from the model's step response and from the
    nonlinear plant (see :func:`step_comparison`).

    Parameters
    ----------
    model : ArxModel or LinearModel (discrete)
    plant : Plant
        The truth (its sensor noise is switched off here).
    step : float, V
    p_op : (4,) array_like, kPa, optional
        Operating pressures (default: the model's ``y_op``).
    duration : float, s
    pairs : iterable of (stepped, zone), 1-based, optional
        Default: all adjacent pairs.
    comparison : dict, optional
        A :func:`step_comparison` result to reuse (then ``step``,
        ``p_op`` and ``duration`` are ignored).

    Returns
    -------
    list of CouplingPeak
    """
    pairs = [(j, i) for j in range(1, 5) for i in (j - 1, j + 1) if 1 <= i <= 4] if pairs is None else list(pairs)
    if comparison is None:
        comparison = step_comparison(model, plant, step=step, p_op=p_op, duration=duration,
                                     zones=sorted({j for j, _ in pairs}))
    dt = float(comparison["t"][1] - comparison["t"][0])
    out = []
    for j, i in pairs:
        ym = comparison["model"][:, i - 1, j - 1]
        yp = comparison["plant"][:, i - 1, j - 1]
        km, kp = int(np.argmax(np.abs(ym))), int(np.argmax(np.abs(yp)))
        pm, pp = float(abs(ym[km])), float(abs(yp[kp]))
        out.append(CouplingPeak(j, i, pm, pp, pm / pp if pp > 0 else float("nan"), km * dt, kp * dt))
    return out
