r"""MIMO identification of the head: a 4x4 discrete model with the cross-couplings.

The paper identifies each chamber alone, as ``K / (T s + 1)``, and fights the
coupling with its experimental protocol (neighbours pre-inflated). Here all
four valves are excited at once around an operating point and one coupled
model is fitted to the data, so that the couplings *are* the result.

:func:`identify_mimo` runs the whole identification and returns the model
with a :class:`MimoIdentReport`. The pieces live in one module per idea:

* :mod:`mimo_cmp.identification.signals`: the excitation (why a multisine
  for estimation and a PRBS for validation) and the fit measure
  :func:`~mimo_cmp.identification.signals.nrmse_fit`;
* :mod:`mimo_cmp.identification.arx`: the model structure (why full matrix
  polynomials, why order 2, why the ARX estimate is refined by output
  error), :class:`~mimo_cmp.identification.arx.ArxModel`, its fit and its
  refinement; pure NumPy/SciPy, no simulator;
* :mod:`mimo_cmp.identification.experiments`: the runs on the nonlinear
  head (open-loop excitation, D/A operating point, flow limits, coupling
  peaks against the noise-free plant).

Validation
----------
:func:`~mimo_cmp.identification.signals.nrmse_fit` per channel, on the
**free-run simulation** (not the one-step prediction, which any model with
the measured past gets right at 10 ms) of a **fresh** data set: another seed
and another excitation kind, never used for fitting.
:func:`~mimo_cmp.identification.experiments.coupling_peaks` compares the
off-diagonal step responses of the model with those of the noise-free
nonlinear plant.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from mimo_cmp.identification.arx import ArxModel, fit_arx, refine_output_error
from mimo_cmp.identification.experiments import (
    COUPLING_STEP_V,
    coupling_peaks,
    dac_operating_point,
    flow_limit_fraction,
    run_excitation,
    step_comparison,
)
from mimo_cmp.identification.signals import AMPLITUDE_V, excitation, nrmse_fit
from mimo_cmp.plants.params import N_ZONES, Plant
from mimo_cmp.units import psi_to_kpa
from mimo_cmp import validation
from mimo_cmp.validation import choice, per_element

__all__ = ["OP_PSI", "MimoIdentReport", "identify_mimo"]

#: Default operating point of the identification: every chamber at 1 psi.
OP_PSI = 1.0


@dataclass(frozen=True, eq=False)
class MimoIdentReport:
    """What :func:`identify_mimo` did and how good the model is.

    Attributes
    ----------
    fit_validation : (4,) ndarray, %
        :func:`nrmse_fit` of the free-run simulation on the validation set.
    fit_estimation : (4,) ndarray, %
        The same on the estimation set.
    fit_validation_arx : (4,) ndarray, %
        Validation fit of the plain least-squares ARX start (before the
        output-error refinement): shows the equation-error bias.
    coupling : list of CouplingPeak
        Model vs nonlinear plant for every adjacent pair (empty if not checked).
    u_op, y_op : (4,) ndarray
        Operating point (V; kPa, the mean of the pre-excitation samples).
    estimation, validation : dict
        ``t`` (s), ``u`` (V), ``y`` (kPa, measured), ``y_model`` (kPa, free run)
        of each data set (pre-excitation samples included).
    arx : ArxModel
        The least-squares start.
    settings : dict
        Everything needed to repeat the run (kinds, seeds, amplitude, orders, lengths).
    timings : dict
        Wall time of the steps, s.
    flow_limit : dict
        ``{"estimation": (4,), "validation": (4,)}``: fraction of the samples
        with the fill or vent flow at its limit (:func:`flow_limit_fraction`).
    steps : dict or None
        The :func:`step_comparison` behind ``coupling`` (None if not checked).
    """

    fit_validation: np.ndarray
    fit_estimation: np.ndarray
    fit_validation_arx: np.ndarray
    coupling: list
    u_op: np.ndarray
    y_op: np.ndarray
    estimation: dict
    validation: dict
    arx: ArxModel
    settings: dict
    timings: dict
    flow_limit: dict = field(default_factory=dict)
    steps: dict | None = None

    def coupling_table(self):
        """The coupling comparison as a ``pandas.DataFrame`` (kPa, s)."""
        import pandas as pd

        return pd.DataFrame([{"stepped": c.stepped, "zone": c.zone, "model_peak_kpa": c.model_kpa,
                              "plant_peak_kpa": c.plant_kpa, "ratio": c.ratio, "model_t_peak_s": c.t_peak_model_s,
                              "plant_t_peak_s": c.t_peak_plant_s} for c in self.coupling])

    def fit_table(self):
        """Fits per channel as a ``pandas.DataFrame`` (%)."""
        import pandas as pd

        return pd.DataFrame({"chamber": np.arange(1, 5), "fit_validation_pct": self.fit_validation,
                             "fit_estimation_pct": self.fit_estimation,
                             "fit_validation_arx_only_pct": self.fit_validation_arx})


def identify_mimo(plant: Plant | None = None, *, seed=0, kind="multisine", validation_kind="prbs",
                  validation_seed=None, amplitude=AMPLITUDE_V, op_psi=OP_PSI, na=2, nb=2, nk=1,
                  structure="full", ridge=0.0, refine="oe", duration=60.0, validation_duration=30.0, dt=0.01,
                  pre=1.0, clock=0.1, check_coupling=True, coupling_step=COUPLING_STEP_V, max_nfev=50):
    """Identify a coupled 4x4 model of the head from one open-loop experiment; validate it on another.

    1. Hold every valve at ``u_op`` (``op_psi`` psi / K, on the D/A grid) for
       ``pre`` s, then excite all four at once with :func:`excitation`
       (``kind``, ``seed``, ``amplitude``) for ``duration`` s, on the
       nonlinear plant with its sensor noise (:func:`run_excitation`).
    2. Deviation variables: ``du = u - u_op``; ``dy = y - y_op`` with
       ``y_op`` the mean measured pressure over the ``pre`` samples.
    3. :func:`fit_arx`, then (``refine="oe"``) :func:`refine_output_error`.
    4. Validation on a fresh record (``validation_kind``, ``validation_seed``
       default ``seed + 1000``, other noise seed): free-run fit per channel.
    5. ``check_coupling``: :func:`coupling_peaks` against the noise-free plant.

    Parameters
    ----------
    plant : Plant, optional
        Default ``Plant.default()``.
    seed : int
        Seed of the estimation excitation and of its sensor noise.
    kind, validation_kind : {"prbs", "multisine"}
    validation_seed : int, optional
    amplitude : float, V
    op_psi : float or (4,) array_like, psi
        Operating pressures.
    na, nb, nk, structure, ridge
        See :func:`fit_arx`.
    refine : {"oe", None}
        Output-error refinement or plain ARX.
    duration, validation_duration, pre, dt, clock : float, s
    check_coupling : bool
    coupling_step : float, V
    max_nfev : int
        Budget of the output-error refinement.

    Returns
    -------
    model : ArxModel
        Deviation model with ``u_op`` (V) and ``y_op`` (kPa); ``to_linear_model()``
        gives the discrete ``LinearModel``.
    report : MimoIdentReport

    Raises
    ------
    TypeError, ValueError
        A bad argument (checked before the experiments run, so a mistake costs no
        simulation): see :mod:`mimo_cmp.validation`.
    """
    plant = Plant.default() if plant is None else plant
    if not isinstance(plant, Plant):
        raise validation.InputTypeError(f"plant must be a Plant, got {type(plant).__name__}")
    refine = choice("refine", refine, ("oe", None))
    seed = validation.seed("seed", seed)
    validation_seed = seed + 1000 if validation_seed is None else validation.seed("validation_seed", validation_seed)
    kind = choice("kind", kind, ("prbs", "multisine"))
    validation_kind = choice("validation_kind", validation_kind, ("prbs", "multisine"))
    amplitude = validation.positive("amplitude", amplitude, unit="V")
    na, nb = validation.positive_int("na", na), validation.positive_int("nb", nb)
    nk = validation.nonnegative_int("nk", nk)
    structure = choice("structure", structure, ("full", "diagonal"))
    ridge = validation.nonnegative("ridge", ridge)
    duration = validation.positive("duration", duration, unit="s")
    validation_duration = validation.positive("validation_duration", validation_duration, unit="s")
    dt = validation.positive("dt", dt, unit="s")
    pre = validation.positive("pre", pre, unit="s")
    clock = validation.positive("clock", clock, unit="s")
    check_coupling = validation.boolean("check_coupling", check_coupling)
    coupling_step = validation.real("coupling_step", coupling_step, unit="V")
    max_nfev = validation.positive_int("max_nfev", max_nfev)
    op_psi = per_element("op_psi", op_psi, N_ZONES, unit="psi")
    u_op, p_op = dac_operating_point(plant, psi_to_kpa(op_psi))
    n_pre = int(round(pre / dt))
    if n_pre < 10:
        raise validation.InputValueError(f"pre must hold at least 10 samples to estimate y_op, got {pre} s")
    timings = {}

    t0 = time.perf_counter()
    rec = {"u_op": u_op, "p_op": p_op, "n_pre": n_pre, "dt": dt, "amplitude": amplitude, "clock": clock}
    est = _record(plant, kind, seed, duration, **rec)
    val = _record(plant, validation_kind, validation_seed, validation_duration, **rec)
    timings["experiments_s"] = time.perf_counter() - t0
    y_op = est.y[:n_pre].mean(axis=0)
    arx, model = _fit(est, dt, u_op, y_op, timings, na=na, nb=nb, nk=nk, structure=structure, ridge=ridge,
                      refine=refine, max_nfev=max_nfev)

    # validation: the model's own operating-point estimate is used on the fresh record too
    y_est = model.simulate(est.u)
    y_val = model.simulate(val.u)
    fit_est = nrmse_fit(est.y[n_pre:], y_est[n_pre:])
    fit_val = nrmse_fit(val.y[n_pre:], y_val[n_pre:])
    fit_val_arx = nrmse_fit(val.y[n_pre:], arx.simulate(val.u)[n_pre:])
    coupling, steps = [], None
    if check_coupling:
        t0 = time.perf_counter()
        steps = step_comparison(model, plant, step=coupling_step, p_op=p_op)
        coupling = coupling_peaks(model, plant, comparison=steps)
        timings["coupling_s"] = time.perf_counter() - t0
    settings = {
        "kind": kind, "seed": seed, "validation_kind": validation_kind, "validation_seed": validation_seed,
        "amplitude_v": amplitude, "op_psi": op_psi.tolist(),
        "u_op_v": u_op.tolist(), "y_op_kpa": y_op.tolist(), "na": na, "nb": nb, "nk": nk, "structure": structure,
        "ridge": ridge, "refine": refine, "duration_s": duration, "validation_duration_s": validation_duration,
        "pre_s": pre, "dt_s": dt, "clock_s": clock, "coupling_step_v": coupling_step, "max_nfev": max_nfev,
        "noise_std_kpa": plant.sensor.noise_std, "n_substeps": est.meta["n_substeps"],
    }
    limits = {"estimation": flow_limit_fraction(plant, est), "validation": flow_limit_fraction(plant, val)}
    report = MimoIdentReport(
        fit_validation=fit_val, fit_estimation=fit_est, fit_validation_arx=fit_val_arx, coupling=coupling,
        u_op=u_op, y_op=y_op,
        estimation={"t": est.t, "u": est.u, "y": est.y, "y_model": y_est},
        validation={"t": val.t, "u": val.u, "y": val.y, "y_model": y_val},
        arx=arx, settings=settings, timings=timings, flow_limit=limits, steps=steps,
    )
    return model, report


def _record(plant, kind, seed, duration, *, u_op, p_op, n_pre, dt, amplitude, clock):
    """One record of :func:`identify_mimo`: ``n_pre`` samples at rest at ``u_op``, then the excitation.

    Parameters
    ----------
    plant : Plant
    kind : {"prbs", "multisine"}
    seed : int
        Seed of the excitation and of the sensor noise.
    duration : float, s
        Length of the excitation (after the ``n_pre`` samples at rest).
    u_op : (4,) ndarray, V
    p_op : (4,) ndarray, kPa
        Operating command (on the D/A grid) and the pressures it holds.
    n_pre : int
    dt : float, s
    amplitude : float, V
    clock : float, s

    Returns
    -------
    SimResult
        With the plant states (for :func:`~mimo_cmp.identification.experiments.flow_limit_fraction`).
    """
    u = excitation(kind, int(round(duration / dt)), dt, amplitude, seed, u_op, clock=clock,
                   u_range=(plant.actuator.u_min, plant.actuator.u_max))
    # the plant rests at the operating point for n_pre samples, then the excitation starts
    u = np.vstack([np.repeat(u_op[None], n_pre, axis=0), u])
    return run_excitation(plant, u, dt=dt, p0=p_op, seed=seed, record_states=True)


def _fit(est, dt, u_op, y_op, timings, *, na, nb, nk, structure, ridge, refine, max_nfev):
    """ARX fit on the estimation record, then (``refine="oe"``) the output-error refinement.

    Adds ``arx_s`` (and ``oe_s``) to ``timings``, s.

    Returns
    -------
    arx : ArxModel
        The least-squares start.
    model : ArxModel
        The refined model (``arx`` itself if ``refine`` is None).
    """
    t0 = time.perf_counter()
    arx = fit_arx(est.u, est.y, dt, na, nb, nk, u_op=u_op, y_op=y_op, structure=structure, ridge=ridge)
    timings["arx_s"] = time.perf_counter() - t0
    if refine != "oe":
        return arx, arx
    t0 = time.perf_counter()
    model = refine_output_error(arx, est.u, est.y, max_nfev=max_nfev)
    timings["oe_s"] = time.perf_counter() - t0
    return arx, model
