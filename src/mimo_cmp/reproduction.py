"""The paper's experiments reproduced on the simulated head: its Table 1, over noise seeds.

The paper's protocol: chamber 1 is stepped from 0 to each set pressure while
chamber 2 is held at 3.5 psi (pre-inflated, "decoupling step 1"); chambers 3
and 4 are held at 0. Every chamber runs the paper's integral-separation PI
with its Table 2 gains (chamber 1: Kp 8, Ki 5) -- the same gains for every
row, no per-row tuning. The plant is the calibrated nonlinear head with sensor
noise and errors, D/A and A/D quantisation and the valves' resolution and hysteresis.

Response time and steady-state error are defined in :mod:`mimo_cmp.metrics`
(settling into +-0.02 psi of the set value, the paper's accuracy spec; mean
error over the last second). The steady-state error is reported twice: of the
*reading* (what the loop regulates; an integral loop drives its mean to the set
value) and of the *true* pressure (what the chamber really holds, off by the
sensor's error; the quantity the paper's scattered 0.003-0.0198 psi are reproduced
on, ``docs/model.md`` explains why).

Each row is a separate experiment, as in the paper: row ``i`` of repetition ``j``
uses the noise seed ``N_ROWS * j + i`` (:func:`row_seeds`), so the rows draw
independent sensor errors. :func:`compute` is one repetition, :func:`compute_over_seeds`
the mean and spread of each row over several (at least :data:`N_SEEDS`), next to
the paper's figure, and :func:`sse_distribution` compares the steady-state errors of
all rows and repetitions with the paper's eight values as distributions.
Used by the ``table1`` study and by the calibration (:mod:`mimo_cmp.calibration`).
"""

from __future__ import annotations

import numpy as np

from mimo_cmp import metrics, paper
from mimo_cmp.controllers.pi import IntegralSeparationPI
from mimo_cmp.plants.params import Plant
from mimo_cmp.sim.scenario import Scenario
from mimo_cmp.sim.simulator import simulate
from mimo_cmp.units import kpa_to_psi

#: Tolerance of a single repetition: relative error of the response time (PLANT.md).
RESPONSE_TOLERANCE = 0.20
#: Tolerance of the mean over seeds: relative error of the mean response time of every row.
RESPONSE_MEAN_TOLERANCE = 0.10
#: Repetitions (noise seeds) of the over-seeds table and of the calibration.
N_SEEDS = 5
#: The simulated median steady-state error must lie within this factor of the paper's median ...
SSE_MEDIAN_FACTOR = 2.0
#: ... and its 10-90 % range must cover at least this share of the paper's range [min, max].
SSE_COVERAGE_MIN = 0.75
DURATION_S = 4.0
N_ROWS = len(paper.TABLE1)
SET_PSI = np.array([row[0] for row in paper.TABLE1])
PAPER_SSE_PSI = np.array([row[1] for row in paper.TABLE1])
PAPER_RESPONSE_S = np.array([row[2] for row in paper.TABLE1])


def row_seeds(seed: int = 0) -> list:
    """Noise seeds of the eight rows of repetition ``seed``: ``N_ROWS * seed + i``."""
    return [N_ROWS * int(seed) + i for i in range(N_ROWS)]


def scenarios(*, seed=0, duration=DURATION_S, dt=0.01):
    """The eight Table 1 step scenarios of repetition ``seed`` (one per set pressure), kPa inside."""
    pre = paper.PREINFLATE_PSI
    return [
        Scenario.step_psi(before_psi=[0.0, pre, 0.0, 0.0], after_psi=[sp, pre, 0.0, 0.0], duration=duration,
                          seed=s, dt=dt, name=f"table1 {sp} psi")
        for (sp, _, _), s in zip(paper.TABLE1, row_seeds(seed))
    ]


def _row_metrics(res):
    """Chamber-1 metrics of a batch of Table 1 runs: response time (s), SSE measured/true (psi), overshoot (%)."""
    return (metrics.response_time(res)[:, 0], kpa_to_psi(metrics.steady_state_error(res)[:, 0]),
            kpa_to_psi(metrics.steady_state_error(res, signal="true")[:, 0]), metrics.overshoot(res)[:, 0])


def compute(plant: Plant | None = None, *, seed=0, controller=None):
    """Simulate one repetition of Table 1 and compare with the paper.

    Parameters
    ----------
    plant : Plant, optional
        Default: ``Plant.default()`` (the calibrated head).
    seed : int
        Repetition; the rows use the noise seeds :func:`row_seeds` ``(seed)``.
    controller : Controller, optional
        Default: the paper's PI with Table 2 gains.

    Returns
    -------
    table : pandas.DataFrame
        Columns ``set_psi, paper_response_s, sim_response_s, paper_sse_psi,
        sim_sse_psi`` (the reading), ``sim_sse_true_psi``, then the residual
        ``response_rel_err``, the overshoot and the checks.
    result : SimResult
        The batch of eight runs.
    """
    import pandas as pd

    plant = Plant.default() if plant is None else plant
    controller = IntegralSeparationPI.paper_table2() if controller is None else controller
    res = simulate(plant, controller, scenarios(seed=seed))
    rt, sse, sse_true, os_ = _row_metrics(res)
    rel = rt / PAPER_RESPONSE_S - 1.0
    table = pd.DataFrame({
        "set_psi": SET_PSI,
        "paper_response_s": PAPER_RESPONSE_S,
        "sim_response_s": rt,
        "paper_sse_psi": PAPER_SSE_PSI,
        "sim_sse_psi": sse,
        "sim_sse_true_psi": sse_true,
        "response_rel_err": rel,
        "sim_overshoot_pct": os_,
        "response_ok": np.abs(rel) <= RESPONSE_TOLERANCE,
        "sse_ok": sse < paper.SSE_SPEC_PSI,
    })
    return table, res


def simulate_over_seeds(plant: Plant | None = None, *, seeds=None, controller=None):
    """All repetitions of Table 1 in one batched simulation.

    Parameters
    ----------
    plant : Plant, optional
    seeds : sequence of int, optional
        Repetitions (default ``range(N_SEEDS)``).
    controller : Controller, optional

    Returns
    -------
    long : pandas.DataFrame
        One row per (repetition, set pressure): ``seed, noise_seed, set_psi, response_s,
        sse_psi`` (reading), ``sse_true_psi``, ``overshoot_pct``.
    result : SimResult
        The batch (``len(seeds) * 8`` runs, repetition-major).
    """
    import pandas as pd

    plant = Plant.default() if plant is None else plant
    controller = IntegralSeparationPI.paper_table2() if controller is None else controller
    seeds = list(range(N_SEEDS)) if seeds is None else [int(s) for s in seeds]
    scs = [sc for s in seeds for sc in scenarios(seed=s)]
    res = simulate(plant, controller, scs)
    rt, sse, sse_true, os_ = _row_metrics(res)
    long = pd.DataFrame({
        "seed": np.repeat(seeds, N_ROWS), "noise_seed": [sc.seed for sc in scs],
        "set_psi": np.tile(SET_PSI, len(seeds)), "response_s": rt, "sse_psi": sse, "sse_true_psi": sse_true,
        "overshoot_pct": os_,
    })
    return long, res


def summarize_over_seeds(long):
    """Per row: the paper's figures next to the mean, standard deviation, min and max over the repetitions.

    Parameters
    ----------
    long : pandas.DataFrame
        From :func:`simulate_over_seeds`.

    Returns
    -------
    pandas.DataFrame
        ``set_psi, paper_response_s, sim_response_mean_s, sim_response_std_s, sim_response_min_s,
        sim_response_max_s, response_rel_err`` (of the mean), ``response_ok`` (within
        :data:`RESPONSE_MEAN_TOLERANCE`), ``paper_sse_psi``, ``sim_sse_true_mean_psi``,
        ``sim_sse_true_min_psi``, ``sim_sse_true_max_psi``, ``sim_sse_mean_psi`` (reading),
        ``sim_sse_max_psi``, ``sim_overshoot_mean_pct``, ``n_seeds``.
    """
    import pandas as pd

    g = long.groupby("set_psi", sort=True)
    rt = g["response_s"]
    mean_rt = rt.mean().to_numpy()
    rel = mean_rt / PAPER_RESPONSE_S - 1.0
    return pd.DataFrame({
        "set_psi": SET_PSI,
        "paper_response_s": PAPER_RESPONSE_S,
        "sim_response_mean_s": mean_rt,
        "sim_response_std_s": rt.std(ddof=1).to_numpy(),
        "sim_response_min_s": rt.min().to_numpy(),
        "sim_response_max_s": rt.max().to_numpy(),
        "response_rel_err": rel,
        "response_ok": np.abs(rel) <= RESPONSE_MEAN_TOLERANCE,
        "paper_sse_psi": PAPER_SSE_PSI,
        "sim_sse_true_mean_psi": g["sse_true_psi"].mean().to_numpy(),
        "sim_sse_true_min_psi": g["sse_true_psi"].min().to_numpy(),
        "sim_sse_true_max_psi": g["sse_true_psi"].max().to_numpy(),
        "sim_sse_mean_psi": g["sse_psi"].mean().to_numpy(),
        "sim_sse_max_psi": g["sse_psi"].max().to_numpy(),
        "sim_overshoot_mean_pct": g["overshoot_pct"].mean().to_numpy(),
        "n_seeds": g.size().to_numpy(),
    })


def compute_over_seeds(plant: Plant | None = None, *, seeds=None, controller=None):
    """Table 1 over repetitions: ``(summary, long, result)``, see :func:`summarize_over_seeds`."""
    long, res = simulate_over_seeds(plant, seeds=seeds, controller=controller)
    return summarize_over_seeds(long), long, res


def _coverage(lo, hi, a, b):
    """Share of ``[a, b]`` covered by ``[lo, hi]``."""
    return max(0.0, min(hi, b) - max(lo, a)) / (b - a)


def _ks(sample, ref):
    """Two-sample Kolmogorov-Smirnov distance (largest gap between the empirical distribution functions)."""
    x = np.sort(np.concatenate([sample, ref]))
    f1 = np.searchsorted(np.sort(sample), x, side="right") / len(sample)
    f2 = np.searchsorted(np.sort(ref), x, side="right") / len(ref)
    return float(np.max(np.abs(f1 - f2)))


def sse_distribution(values_psi) -> dict:
    """The simulated steady-state errors of all rows and repetitions against the paper's eight, as distributions.

    Parameters
    ----------
    values_psi : (m,) array_like, psi
        E.g. ``long["sse_true_psi"]`` of :func:`simulate_over_seeds` (8 rows x repetitions).

    Returns
    -------
    dict
        ``median, q10, q90, min, max`` (psi) of the sample; ``paper_median, paper_min, paper_max``;
        ``median_factor`` (the larger of sim/paper and paper/sim medians), ``coverage`` (share of
        the paper's [min, max] inside the sample's [q10, q90]), ``ks`` (Kolmogorov-Smirnov distance
        to the paper's eight values), ``share_above_spec`` (share of the sample >= 0.02 psi), ``n``,
        and ``ok``: ``median_factor <= SSE_MEDIAN_FACTOR`` and ``coverage >= SSE_COVERAGE_MIN``.
    """
    v = np.asarray(values_psi, dtype=float)
    med = float(np.median(v))
    pm = float(np.median(PAPER_SSE_PSI))
    q10, q90 = (float(q) for q in np.percentile(v, [10, 90]))
    pmin, pmax = float(PAPER_SSE_PSI.min()), float(PAPER_SSE_PSI.max())
    factor = max(med / pm, pm / med) if med > 0 else float("inf")
    cov = _coverage(q10, q90, pmin, pmax)
    return {"median": med, "q10": q10, "q90": q90, "min": float(v.min()), "max": float(v.max()), "n": int(v.size),
            "paper_median": pm, "paper_min": pmin, "paper_max": pmax, "median_factor": factor, "coverage": cov,
            "ks": _ks(v, PAPER_SSE_PSI), "share_above_spec": float(np.mean(v >= paper.SSE_SPEC_PSI)),
            "ok": bool(factor <= SSE_MEDIAN_FACTOR and cov >= SSE_COVERAGE_MIN)}


#: valve hysteresis values of :func:`hysteresis_sweep`, V (0.5 % of the range is 0.05 V)
HYSTERESIS_SWEEP_V = (0.0, 0.0025, 0.01, 0.025, 0.05, 0.1, 0.2)


def hysteresis_sweep(plant: Plant | None = None, *, values=HYSTERESIS_SWEEP_V, seeds=None):
    """Table 1 over repetitions for several valve hysteresis widths: why the reading's error stays small.

    An integrating loop drives the mean of its reading to the set value: over the last second,
    ``mean(r - y) = (I_end - I_start) / (Kp Ki 1 s)``, so an error of the paper's 0.0157 psi needs
    the integrator to move by 4.3 kPa (0.43 V) in that second. A valve hysteresis makes it move (the
    loop hunts across the band), but the hunting also leaves the 0.02 psi band that the response
    time is measured in. This sweep shows both at once.

    Returns
    -------
    pandas.DataFrame
        Per hysteresis (V): ``max_abs_response_rel_err`` (of the mean over repetitions),
        ``n_rows_within_10pct``, ``n_unsettled`` (runs that never settle), ``sse_reading_median_psi``,
        ``sse_reading_max_psi``, ``sse_true_median_psi``.
    """
    import pandas as pd

    plant = Plant.default() if plant is None else plant
    rows = []
    for h in values:
        trial = plant.replace(actuator=plant.actuator.replace(hysteresis=float(h)))
        long, _ = simulate_over_seeds(trial, seeds=seeds)
        summ = summarize_over_seeds(long)
        rel = summ["response_rel_err"].to_numpy()
        rows.append({"hysteresis_v": float(h), "max_abs_response_rel_err": float(np.max(np.abs(rel))),
                     "n_rows_within_10pct": int(np.sum(np.abs(rel) <= RESPONSE_MEAN_TOLERANCE)),
                     "n_unsettled": int(np.sum(~np.isfinite(long["response_s"]))),
                     "sse_reading_median_psi": float(np.median(long["sse_psi"])),
                     "sse_reading_max_psi": float(np.max(long["sse_psi"])),
                     "sse_true_median_psi": float(np.median(long["sse_true_psi"]))})
    return pd.DataFrame(rows)


def gain_readings():
    """The paper's chamber gains (Kp 8, Ki 5 and Table 2) under three readings of their units.

    The paper does not say in which units its gains act. Each reading is an
    exact re-parametrisation of :class:`IntegralSeparationPI` (dimensionless
    ideal form): with ``s = K_valve / (1 psi in kPa) = 1.4504`` (volts per psi
    seen by the plant, times V per psi),

    * ``dimensionless, ideal`` (chosen): ``u = Kp (e + Ki int e) / K_valve``;
    * ``V/psi, ideal``: ``u = Kp (e_psi + Ki int e_psi)``, i.e. ``Kp' = s Kp``;
    * ``V/psi, parallel``: ``u = Kp e_psi + Ki int e_psi``, i.e. ``Kp' = s Kp``, ``Ki' = Ki / Kp``.
    """
    from mimo_cmp.units import KPA_PER_PSI

    s = paper.K_KPA_PER_V / KPA_PER_PSI
    kp = np.asarray(paper.TABLE2["kp"])
    ki = np.asarray(paper.TABLE2["ki"])
    return {
        "dimensionless, ideal (chosen)": IntegralSeparationPI(kp=kp, ki=ki),
        "V/psi, ideal": IntegralSeparationPI(kp=s * kp, ki=ki),
        "V/psi, parallel": IntegralSeparationPI(kp=s * kp, ki=ki / kp),
    }


def compare_gain_readings(plant, *, seeds=None):
    """Mean response time and overshoot over repetitions of Table 1 under each reading of :func:`gain_readings`."""
    import pandas as pd

    cols = {"set_psi": SET_PSI, "paper_response_s": PAPER_RESPONSE_S}
    for name, ctrl in gain_readings().items():
        summ = summarize_over_seeds(simulate_over_seeds(plant, seeds=seeds, controller=ctrl)[0])
        cols[f"{name}: response_s"] = summ["sim_response_mean_s"].to_numpy()
        cols[f"{name}: overshoot_pct"] = summ["sim_overshoot_mean_pct"].to_numpy()
    return pd.DataFrame(cols)
