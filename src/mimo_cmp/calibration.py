"""Calibration of the default head to the targets of PLANT.md and of issue 11.

What is fitted, and to what (everything else is a documented assumption,
:data:`~mimo_cmp.plants.params.HEAD_ASSUMPTIONS` and ``docs/model.md``):

* the flow resistances ``R_i``: so that the paper's protocol and the paper's
  identification method return ``T_i`` = 0.30, 0.26, 0.24, 0.16 s (inner loop,
  a multiplicative fixed-point iteration: ``T`` is nearly proportional to ``R``);
* the valve lag ``valve_tau`` (bounded to 0.033-0.1 s: the paper's "0.1 s
  response time" read as the 95 % ... 63 % time), the fill/vent limit, written as a
  factor ``c`` on the initial slope of a 20 kPa open-loop step
  (``fill_max_i = c * 20 kPa / T_i * V_i / p_atm``, bounded to ``0.6 <= c <= 2``; the
  Fig. 9 target checks that the 20 kPa step stays first order), and the valves' hysteresis (bounded to
  0-0.05 V, i.e. 0-0.5 % of the command range, the "0.5 % F.S. or less" of
  proportional regulator datasheets): so that the paper's PI reproduces the *mean* over
  :data:`~mimo_cmp.reproduction.N_SEEDS` repetitions of each response time of Table 1
  (outer loop: least squares on the log response times plus their worst row);
* the sensors' zero-error half-width ``offset_max`` (bounded to 0.25 kPa, the
  "+-0.25 % FS" class of a 100 kPa transducer): so that the steady-state errors of the
  *true* pressure over the 8 rows and the repetitions match the paper's eight values as a
  distribution (least Kolmogorov-Smirnov distance on a grid). The loop regulates the
  reading, so the error of the reading stays near 0 (``docs/model.md`` shows why no realistic
  valve or drift can change that without breaking Table 1's response times); what differs
  from the set value is the true pressure, by the sensor's error.

:func:`evaluate` computes every target row; the ``calibration`` study runs
:func:`fit` and then :func:`evaluate`, and writes the result as TOML.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mimo_cmp import paper
from mimo_cmp.controllers.pi import IntegralSeparationPI
from mimo_cmp.identification.protocol import (
    PROTOCOL,
    StepExperiment,
    identify,
    run_step_experiment,
)
from mimo_cmp.identification.step import least_squares
from mimo_cmp.plants.params import HEAD_ASSUMPTIONS, HeadParams, Plant
from mimo_cmp.sim.scenario import Scenario
from mimo_cmp.sim.simulator import simulate
from mimo_cmp.units import kpa_to_psi

T_TOL = 0.05
K_TOL = 0.03
FIG9_R2_MIN = 0.99
COUPLING_RATIO_MIN = 5.0
VALVE_TAU_BOUNDS = (0.033, 0.1)
#: ``c < 1`` clips the initial slope of the 20 kPa step of Fig. 9 a little; its first-order fit (R^2 >= 0.99,
#: a target) decides whether that is still a first-order step (measured: R^2 0.9956 at c = 0.6)
FILL_FACTOR_BOUNDS = (0.6, 2.0)
#: V: 0 to 0.5 % of the 10 V command range (proportional regulators: "hysteresis 0.5 % F.S. or less")
HYSTERESIS_BOUNDS = (0.0, 0.05)
#: kPa: the grid of the sensors' zero-error half-width (up to the +-0.25 % FS class of a 100 kPa sensor)
OFFSET_GRID = tuple(np.round(np.arange(0.06, 0.2501, 0.01), 4))


@dataclass(frozen=True)
class Row:
    """One calibration target: what the paper says, what the model does."""

    target: str
    paper: str
    simulated: str
    tolerance: str
    ok: bool
    value: float = float("nan")


def with_fill_factor(head: HeadParams, c: float) -> HeadParams:
    """Fill and vent limits at ``c`` times the initial slope of a 20 kPa step (see module doc)."""
    rate = c * paper.FIG9_STEP_KPA / np.asarray(paper.TIME_CONSTANTS_S)  # kPa/s
    q = rate * head.volume / head.p_atm
    return head.replace(fill_max=q, vent_max=q)


def fit_resistances(plant: Plant, *, seed=0, tol=0.002, max_iter=8):
    """Scale ``R_i`` until the protocol identifies the paper's ``T_i`` (relative ``tol``)."""
    target = np.asarray(paper.TIME_CONSTANTS_S)
    for _ in range(max_iter):
        _, T, _ = identify(plant, seed=seed)
        err = T / target
        if np.all(np.abs(err - 1.0) < tol):
            break
        plant = plant.replace(head=plant.head.replace(resistance=plant.head.resistance / err))
    return plant, T


def table1_seeds(seed=0):
    """The repetitions of Table 1 that the fit and the targets use: ``seed, ..., seed + N_SEEDS - 1``."""
    from mimo_cmp.reproduction import N_SEEDS

    return list(range(int(seed), int(seed) + N_SEEDS))


def table1_response_times(plant: Plant, *, seed=0):
    """Simulated Table 1 response times, mean over the repetitions :func:`table1_seeds`, s, shape (8,)."""
    from mimo_cmp.reproduction import simulate_over_seeds, summarize_over_seeds

    return summarize_over_seeds(simulate_over_seeds(plant, seeds=table1_seeds(seed))[0])["sim_response_mean_s"].to_numpy()


def _objective_plant(base: Plant, valve_tau, c, hysteresis, seed, resistance=None):
    head = with_fill_factor(base.head.replace(valve_tau=np.full(4, valve_tau)), c)
    if resistance is not None:  # warm start: the resistances fitted for a nearby point
        head = head.replace(resistance=resistance)
    plant = base.replace(head=head, actuator=base.actuator.replace(hysteresis=hysteresis))
    plant, _ = fit_resistances(plant, seed=seed)
    return plant


def fit_sensor_offset(plant: Plant, *, seed=0, grid=OFFSET_GRID, progress=None):
    """``offset_max`` (kPa) on ``grid`` whose true-pressure Table 1 errors are closest to the paper's (KS distance).

    Returns the plant with the best value and a list of ``{offset_max, ks, median, ...}`` per grid point.
    """
    from mimo_cmp.reproduction import simulate_over_seeds, sse_distribution

    out = []
    for i, a in enumerate(grid):
        trial = plant.replace(sensor=plant.sensor.replace(offset_max=float(a)))
        d = sse_distribution(simulate_over_seeds(trial, seeds=table1_seeds(seed))[0]["sse_true_psi"])
        out.append({"offset_max_kpa": float(a), **{k: d[k] for k in ("ks", "median", "q10", "q90", "coverage",
                                                                       "median_factor", "ok")}})
        if progress is not None:
            progress(i + 1, len(grid), "sensor offset grid")
    # least KS distance among the points that meet the target; ties: the median closest to the paper's
    cand = [r for r in out if r["ok"]] or out
    best = min(cand, key=lambda r: (round(r["ks"], 6), abs(np.log(r["median"] / np.median(
        [row[1] for row in paper.TABLE1])))))
    return plant.replace(sensor=plant.sensor.replace(offset_max=best["offset_max_kpa"])), out


def fit(base: Plant | None = None, *, seed=0, grid=(3, 3, 3), refine=30, progress=None):
    """Fit ``R``, ``valve_tau``, the fill factor, the hysteresis and the sensor offset (see the module docstring).

    Parameters
    ----------
    base : Plant, optional
        Starting point; default: the documented assumptions
        :data:`~mimo_cmp.plants.params.HEAD_ASSUMPTIONS` with the shipped actuator and sensor.
    seed : int
        Noise seed of the identification experiments and first repetition of Table 1
        (common random numbers: every evaluation sees the same noise).
    grid : (int, int, int)
        Coarse grid over (valve_tau, c, hysteresis) before the local refinement.
    refine : int
        Nelder-Mead function evaluations after the grid (0: none).
    progress : callable, optional
        ``progress(k, n, what)``.

    Returns
    -------
    plant : Plant
        Calibrated plant.
    info : dict
        Fitted values, objective, evaluations.
    """
    from scipy import optimize

    base = Plant(head=HeadParams(**HEAD_ASSUMPTIONS)) if base is None else base
    paper_rt = np.array([row[2] for row in paper.TABLE1])
    bounds = [VALVE_TAU_BOUNDS, FILL_FACTOR_BOUNDS, HYSTERESIS_BOUNDS]
    evals = []

    def clipped(v):
        return [float(np.clip(x, *b)) for x, b in zip(v, bounds)]

    warm = {}

    def cost(v):
        vt, c, hy = clipped(v)
        # the fixed point for R starts from the last fit (T moves little with vt, c and hy): 1-2 iterations
        plant = _objective_plant(base, vt, c, hy, seed, warm.get("R"))
        warm["R"] = plant.head.resistance
        rt = table1_response_times(plant, seed=seed)
        lr = np.log(np.where(np.isfinite(rt), rt, 10.0) / paper_rt)
        # least squares on the log response times, plus the worst row (the target is every row within 10 %)
        j = float(np.mean(lr ** 2) + np.max(lr ** 2))
        evals.append({"valve_tau": vt, "fill_factor": c, "hysteresis_v": hy, "cost": j,
                      "max_rel_err": float(np.max(np.abs(rt / paper_rt - 1)))})
        if progress is not None:
            progress(len(evals), n_total, "calibration evaluations")
        return j

    axes = [np.linspace(*b, n) for b, n in zip(bounds, grid)]
    n_total = int(np.prod(grid)) + refine
    best = min((cost(p), *p) for p in
               ((vt, c, hy) for vt in axes[0] for c in axes[1] for hy in axes[2]))
    x = np.array(best[1:])
    if refine:
        step = np.array([(b[1] - b[0]) / max(n - 1, 1) / 2 for b, n in zip(bounds, grid)])
        simplex = np.array([x] + [x + np.eye(3)[i] * step[i] for i in range(3)])
        r = optimize.minimize(cost, x, method="Nelder-Mead", bounds=bounds,
                              options={"maxfev": refine, "initial_simplex": simplex, "xatol": 1e-4, "fatol": 1e-6})
        x = r.x if r.fun <= best[0] else x
    vt, c, hy = clipped(x)
    plant = _objective_plant(base, vt, c, hy, seed, warm.get("R"))
    plant, offsets = fit_sensor_offset(plant, seed=seed, progress=progress)
    best_eval = min(evals, key=lambda e: e["cost"])
    return plant, {"valve_tau_s": vt, "fill_factor": c, "hysteresis_v": hy,
                   "offset_max_kpa": float(plant.sensor.offset_max), "evaluations": evals, "offset_grid": offsets,
                   "best": best_eval, "seed": seed, "table1_seeds": table1_seeds(seed)}


# --- the targets --------------------------------------------------------------------------

def _closed_loop_step(plant, set_after_psi, set_before_psi=(0, 0, 0, 0), *, seed=0, duration=4.0):
    sc = Scenario.step_psi(before_psi=set_before_psi, after_psi=set_after_psi, duration=duration, seed=seed)
    return simulate(plant, IntegralSeparationPI.paper_table2(), sc)


def coupling_experiments(plant: Plant, *, seed=0):
    """Neighbour peaks (psi, true pressure) of the paper's Figs. 4-6 experiments, closed loop with the paper's PI.

    Returns a dict with, for each experiment, the peak deviation of each neighbour from its
    pressure before the step, and its deviation at the end (true pressures: the coupling the wall
    causes, not the sensor's constant error).
    """
    pre = paper.PREINFLATE_PSI
    cases = {
        "z1 0.5 psi, neighbours at 0": ((0.5, 0, 0, 0), (0, 0, 0, 0), (2,)),
        "z1 2 psi, neighbours at 0": ((2.0, 0, 0, 0), (0, 0, 0, 0), (2,)),
        "z3 0.5 psi, neighbours at 0": ((0, 0, 0.5, 0), (0, 0, 0, 0), (2, 4)),
        "z3 2 psi, neighbours at 0": ((0, 0, 2.0, 0), (0, 0, 0, 0), (2, 4)),
        "z1 2 psi, z2 pre-inflated": ((2.0, pre, 0, 0), (0, pre, 0, 0), (2,)),
        "z3 2 psi, z2 z4 pre-inflated": ((0, pre, 2.0, pre), (0, pre, 0, pre), (2, 4)),
    }
    out = {}
    for name, (after, before, neigh) in cases.items():
        res = _closed_loop_step(plant, after, before, seed=seed)
        dev = kpa_to_psi(res.p - res.p[0])  # true pressure: the peaks, not the sensor's noise and error
        out[name] = {z: (float(np.max(np.abs(dev[:, z - 1]))), float(np.abs(np.mean(dev[-50:, z - 1]))))
                     for z in neigh}
    return out


def open_loop_settling(plant: Plant, *, seed=0, band=0.02):
    """2 % settling time of chamber 1's open-loop step (protocol, 1.5 V), s (true pressure)."""
    res = run_step_experiment(plant, PROTOCOL[0], duration=10.0, seed=seed)
    y = res.p[:, 0]
    y0, fin = y[0], y[-1]
    outside = np.nonzero(np.abs(y - fin) > band * abs(fin - y0))[0]
    return float(res.t[outside[-1] + 1] - 0.5) if outside.size else 0.0


def evaluate(plant: Plant, *, seed=0):
    """Every calibration target of PLANT.md as a :class:`Row` (paper, simulated, tolerance, ok)."""
    from mimo_cmp.reproduction import (
        N_ROWS,
        RESPONSE_MEAN_TOLERANCE,
        SSE_COVERAGE_MIN,
        SSE_MEDIAN_FACTOR,
        compute_over_seeds,
        sse_distribution,
    )

    rows = []
    K, T, fits = identify(plant, seed=seed)
    for i in range(4):
        rows.append(Row(f"K{i + 1} (protocol), kPa/V", f"{paper.K_KPA_PER_V:g}", f"{K[i]:.3f}", f"+-{K_TOL:.0%}",
                        bool(abs(K[i] / paper.K_KPA_PER_V - 1) <= K_TOL), K[i]))
    for i in range(4):
        Tp = paper.TIME_CONSTANTS_S[i]
        rows.append(Row(f"T{i + 1} (protocol, paper method), s", f"{Tp:g}", f"{T[i]:.4f}", f"+-{T_TOL:.0%}",
                        bool(abs(T[i] / Tp - 1) <= T_TOL), T[i]))
    # Fig. 9: 20 kPa step of chamber 1, first-order fit against the simulated curve
    res9 = run_step_experiment(plant, StepExperiment("chamber 1", (1,), (2,)), u0=paper.FIG9_STEP_KPA / paper.K_KPA_PER_V,
                               seed=seed)
    f9 = least_squares(res9.t, res9.y[:, 0], paper.FIG9_STEP_KPA / paper.K_KPA_PER_V, t_step=0.5)
    rms9 = float(np.sqrt(np.mean((res9.y[:, 0] - f9.predict(res9.t, 2.0, t_step=0.5, y0=f9.details["y0"])) ** 2)))
    rows.append(Row("Fig. 9: first-order fit of a 20 kPa step (R^2)", "fits closely",
                    f"R^2 {f9.r2:.4f}, RMS {rms9:.3f} kPa, T {f9.T:.3f} s", f"R^2 >= {FIG9_R2_MIN}",
                    bool(f9.r2 >= FIG9_R2_MIN), f9.r2))
    ts = open_loop_settling(plant, seed=seed)
    rows.append(Row("open-loop 2 % settling, chamber 1, s", f"> {paper.OPEN_LOOP_SETTLING_MIN_S:g}", f"{ts:.2f}",
                    "> 2 s", bool(ts > paper.OPEN_LOOP_SETTLING_MIN_S), ts))
    cp = coupling_experiments(plant, seed=seed)
    a, b = cp["z1 0.5 psi, neighbours at 0"][2], cp["z1 2 psi, neighbours at 0"][2]
    rows.append(Row("Fig. 4: zone-2 peak grows with zone-1 step, returns", "grows, returns to 0",
                    f"{a[0]:.4f} -> {b[0]:.4f} psi, end {b[1]:.4f} psi", "peak(2) > peak(0.5), end < 0.005 psi",
                    bool(b[0] > a[0] and b[1] < 0.005 and a[1] < 0.005), b[0]))
    z3 = cp["z3 2 psi, neighbours at 0"]
    rows.append(Row("Fig. 5: zone-3 step couples more than zone-1 step (2 psi)", "larger",
                    f"z2 {z3[2][0]:.4f}, z4 {z3[4][0]:.4f} vs {b[0]:.4f} psi", "both larger",
                    bool(z3[2][0] > b[0] and z3[4][0] > b[0]), min(z3[2][0], z3[4][0]) / b[0]))
    pre1 = cp["z1 2 psi, z2 pre-inflated"][2][0]
    pre3 = cp["z3 2 psi, z2 z4 pre-inflated"]
    ratios = [b[0] / pre1, z3[2][0] / pre3[2][0], z3[4][0] / pre3[4][0]]
    rows.append(Row("Fig. 6: pre-inflated neighbour peak reduction", f">= {COUPLING_RATIO_MIN:g}x (assumption)",
                    "x".join(f"{r:.1f}" for r in ratios) + " (z1->z2, z3->z2, z3->z4)", f">= {COUPLING_RATIO_MIN:g}x",
                    bool(min(ratios) >= COUPLING_RATIO_MIN), min(ratios)))
    summ, long, _ = compute_over_seeds(plant, seeds=table1_seeds(seed))
    n_rep = len(table1_seeds(seed))
    for _, r in summ.iterrows():
        rows.append(Row(f"Table 1 response time at {r.set_psi:g} psi, mean over {n_rep} seeds (min-max), s",
                        f"{r.paper_response_s:g}",
                        f"{r.sim_response_mean_s:.3f} ({r.response_rel_err:+.1%}; {r.sim_response_min_s:.2f}-"
                        f"{r.sim_response_max_s:.2f})", f"+-{RESPONSE_MEAN_TOLERANCE:.0%}", bool(r.response_ok),
                        r.sim_response_mean_s))
    d = sse_distribution(long["sse_true_psi"])
    rows.append(Row(f"Table 1 steady-state error, true pressure, {N_ROWS} rows x {n_rep} seeds: median (10-90 %), psi",
                    f"{d['paper_median']:.4f} ({d['paper_min']:.4f}-{d['paper_max']:.4f})",
                    f"{d['median']:.4f} ({d['q10']:.4f}-{d['q90']:.4f}); x{d['median_factor']:.2f}, covers "
                    f"{d['coverage']:.0%}, KS {d['ks']:.2f}, {d['share_above_spec']:.0%} >= 0.02",
                    f"median within x{SSE_MEDIAN_FACTOR:g}, 10-90 % covers >= {SSE_COVERAGE_MIN:.0%} of the paper's "
                    "range", d["ok"], d["median"]))
    m = sse_distribution(long["sse_psi"])
    rows.append(Row(f"Table 1 steady-state error of the reading, {N_ROWS} rows x {n_rep} seeds: max, psi",
                    f"< {paper.SSE_SPEC_PSI:g}", f"{m['max']:.4f} (median {m['median']:.5f}: the loop regulates "
                    "the reading)", f"< {paper.SSE_SPEC_PSI:g} on every run", bool(m["max"] < paper.SSE_SPEC_PSI),
                    m["max"]))
    return rows


def rows_to_frame(rows):
    """Target rows as a DataFrame with columns ``target, paper, simulated, tolerance, ok``."""
    import pandas as pd

    return pd.DataFrame([{"target": r.target, "paper": r.paper, "simulated": r.simulated,
                          "tolerance": r.tolerance, "ok": r.ok} for r in rows])


# --- variants: other heads that meet every target -------------------------------------------------
def variant(base: Plant | None = None, *, head=None, actuator=None, sensor=None, refit_resistance=True, seed=0):
    """A variant head: ``base`` (default: the shipped head) with some parameters changed, ``R`` refitted.

    Where the paper is silent (the valves of chambers 2-4, the walls' stiffness, ...) the shipped head
    is one guess among several. A variant changes such parameters and refits the flow resistances so
    that the protocol still identifies the paper's ``T_i`` (:func:`fit_resistances`); whether it meets
    every other target is for :func:`evaluate` to say (``mimo-cmp run calibration --evaluate-only
    --params FILE``).

    Parameters
    ----------
    base : Plant, optional
    head, actuator, sensor : dict, optional
        Fields to change in each section.
    refit_resistance : bool
    seed : int

    Returns
    -------
    Plant
    """
    base = Plant.default() if base is None else base
    plant = base.replace(head=base.head.replace(**(head or {})), actuator=base.actuator.replace(**(actuator or {})),
                         sensor=base.sensor.replace(**(sensor or {})))
    if refit_resistance:
        plant, _ = fit_resistances(plant, seed=seed)
    return plant


def changed_sections(plant: Plant, base: Plant | None = None) -> dict:
    """The parameters of ``plant`` that differ from ``base`` (default: the shipped head), as TOML sections.

    Written with :func:`mimo_cmp.plants.params.dumps_toml`, this is a partial parameter file: the
    shipped head with these keys changed (``Plant.from_toml`` fills in the rest).
    """
    base = Plant.default() if base is None else base
    out = {}
    for sec in ("head", "actuator", "sensor"):
        mine, ref = getattr(plant, sec).to_dict(), getattr(base, sec).to_dict()
        diff = {k: v for k, v in mine.items() if not np.array_equal(np.asarray(v), np.asarray(ref[k]))}
        if diff:
            out[sec] = diff
    return out


#: The documented variant heads (``docs/variants.md``): name -> (changes, what it is). Each is written
#: by :func:`write_variants` as a partial file next to the shipped default, with the resistances
#: refitted; chamber 1's valve lag (Table 1) is taken from the head the variant starts from.
VARIANT_CHANGES = {
    "damped_outer": (lambda base: {"head": {"valve_tau": [float(base.head.valve_tau[0]), 0.033, 0.033, 0.033]}},
                     "chambers 2-4 better damped under the paper's gains: their valves at the fast end of the "
                     "paper's 0.1 s response time (valve_tau 0.033 s, the 95 % reading); chamber 1 (Table 1) "
                     "unchanged; resistances refitted to the paper's T"),
    "stiff_walls": (lambda base: {"head": {"wall_max": (np.asarray(base.head.wall_max) * 0.5).tolist()}},
                    "stiffer shared walls: each wall displaces half the volume (wall_max halved, same saturation "
                    "pressure); resistances refitted to the paper's T"),
}


def write_variants(folder, base: Plant | None = None, *, seed=0) -> dict:
    """Write every variant of :data:`VARIANT_CHANGES` as ``variant_NAME.toml`` in ``folder``; returns name -> path.

    Run after a recalibration (``mimo-cmp run calibration --install --write-variants``): a variant
    file is partial, relative to the shipped default, and its resistances are refitted against it.
    """
    from pathlib import Path

    from mimo_cmp.plants.params import VARIANTS, dumps_toml

    base = Plant.default() if base is None else base
    out = {}
    for name, (changes, what) in VARIANT_CHANGES.items():
        ch = changes(base)
        plant = variant(base, **ch, seed=seed)
        meta = {"variant": name, "what": what, "generated_by": "mimo-cmp run calibration --write-variants",
                "changed": ", ".join(f"{sec}.{k}" for sec, d in ch.items() for k in d) + " (and head.resistance, "
                "refitted)", "seed": seed}
        path = Path(folder) / VARIANTS[name]
        path.write_text(dumps_toml(changed_sections(plant, base), meta=meta))
        out[name] = path
    return out
