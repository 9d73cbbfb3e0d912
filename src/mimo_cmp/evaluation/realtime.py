"""Compute time in the verdict: which controller can run on a real head at its sample time.

Every controller's per-step compute time is measured on runs of a batch of one, as a real head
runs it, of a freshly built and designed controller (what a head starts with: work a controller
defers to its first samples, such as a gain schedule designing its grid points when first needed, is
counted), on the scenarios of :data:`TIMING_SCENARIOS` in order: the suite's recipe (ramps, a profile
change and holds: the transients that cost a solver iterations, and the holds where warm starts
help), the wall-limited profile (the limits active through a transient) and a sensor dropout (a
reading that jumps to zero and back: the longest solves of the first-order solvers). A controller is
*real-time* at the sample time ``dt`` when the 99th percentile of its step time is under
:data:`BUDGET_FRACTION` of ``dt`` (half the 10 ms sample, leaving the other half for I/O:
reading the sensors, writing the D/A, the field bus) on every one of those runs (the worst one's p99
is the table's). The first step of each run (solver set-up) is not counted.

The times depend on the machine and on what else runs on it: they are reported in
``realtime.csv`` with the machine's load, never in the deterministic tables, and the
verdict says on which machine it was measured. Beside each controller's run the table times a
fixed reference workload (:func:`reference_us`: the dense linear algebra and the small NumPy
operations an MPC step is made of) on the same machine at the same moment, so that
``p99_over_reference`` compares runs made on different machines or under different loads (the
verdict itself stays in microseconds: the head's sample time is). :func:`verdict_by_speed` turns that into
the verdict on a slower or faster machine: the reference workload's time up to which each controller
stays real-time, and which controller the verdict names over which range of it. :func:`latency_rows` shows what one sample
of computation delay (:func:`~mimo_cmp.sim.simulator.simulate`'s ``delay``) does to chosen
controllers, and beside a controller that can be told the delay (the real-time NMPC's ``delay``), what it does
when told.
"""

from __future__ import annotations

import math
import os
import time

import numpy as np

from mimo_cmp.evaluation.ranking import PRIMARY
from mimo_cmp.evaluation.table import controller_rows, told, wall_limit_needed
from mimo_cmp.sim.simulator import simulate

__all__ = ["BUDGET_FRACTION", "TIMING_SCENARIOS", "TOLD_DELAY_SUFFIX", "step_times", "reference_us", "realtime_table",
           "best_realtime", "verdict_by_speed", "latency_rows", "timing_entries"]

#: a controller is real-time when its p99 step time is under this fraction of the sample time
BUDGET_FRACTION = 0.5
#: the suite's scenarios the compute-time verdict times every controller on, in this order (those the suite has;
#: :func:`timing_entries`): the recipe, the wall-limited profile, a sensor dropout. Before, only the recipe: on it the
#: OSQP linear MPC's p99 was 1.5 ms, on the other two 7.3 and 18.8 ms (its ADMM iterating through active limits and a
#: jumping reading); the gain-scheduled LQI, timed fresh, 37.6 ms on the recipe (its grid points designed when first
#: needed), 0.21 ms once they were (``docs/results.md``)
TIMING_SCENARIOS = ("recipe", "profile_wall_limit", "fault_sensor_dropout_c3")


def timing_entries(entries):
    """The entries the compute-time verdict times controllers on.

    Parameters
    ----------
    entries : sequence of SuiteScenario
        The comparison's suite (or part of it).

    Returns
    -------
    list of SuiteScenario
        Those named in :data:`TIMING_SCENARIOS`, in that order; if none of them is there, the first recipe
        entry, else the first entry.
    """
    by_name = {e.name: e for e in entries}
    chosen = [by_name[n] for n in TIMING_SCENARIOS if n in by_name]
    if not chosen:
        chosen = [next((e for e in entries if e.group == "recipe"), entries[0])]
    return chosen


def _run_times(name, ctrl, truth, design, scenario):
    """Step times (us) of one run of ``ctrl`` on ``scenario`` (told its wall limit), the first step left out."""
    variant, _ = told(name, ctrl, wall_limit_needed(ctrl, [scenario]), design)
    res = simulate(truth, variant, scenario, fuse="off")  # timed every sample, never inside the engine
    return res.step_time[1:] * 1e6


def _summary(st) -> dict:
    return {"step_median_us": float(np.median(st)), "step_p99_us": float(np.percentile(st, 99)),
            "step_max_us": float(np.max(st)), "n_steps": int(st.size)}


def step_times(name, ctrl, truth, design, scenario) -> dict:
    """Per-step compute time of one run of ``ctrl`` on ``scenario`` (told its wall limit), us.

    Returns
    -------
    dict
        ``step_median_us``, ``step_p99_us``, ``step_max_us`` (the first step, with the solver's set-up,
        left out), ``n_steps``.
    """
    return _summary(_run_times(name, ctrl, truth, design, scenario))


def reference_us(repeats: int = 100) -> float:
    """Median wall time, us, of a fixed reference workload on this machine now (the speed index).

    The workload is the kind of work an MPC step does: a Cholesky factorisation of an 80 x 80
    symmetric positive definite matrix, two triangular solves and a matrix-vector product
    (LAPACK/BLAS on one thread, :class:`~mimo_cmp.codegen.SingleThreadedBLAS`), and twenty NumPy
    operations on vectors of 80. The matrices are the same on every call (seed 0).

    Parameters
    ----------
    repeats : int
        Timed repetitions (after one untimed); the median is returned.

    Returns
    -------
    float, us
    """
    import scipy.linalg as sla

    from mimo_cmp import codegen
    from mimo_cmp.validation import positive_int

    repeats = positive_int("repeats", repeats)
    rng = np.random.default_rng(0)
    a = rng.standard_normal((80, 80))
    spd = a @ a.T + 80.0 * np.eye(80)
    b = rng.standard_normal(80)
    times = np.empty(repeats)
    with codegen.SingleThreadedBLAS():
        for k in range(-1, repeats):
            t0 = time.perf_counter()
            chol = sla.cho_factor(spd, lower=False, check_finite=False)
            x = sla.cho_solve(chol, b, check_finite=False)
            v = spd @ x
            for _ in range(10):
                v = np.minimum(np.maximum(v, -1.0), 1.0)
            if k >= 0:
                times[k] = time.perf_counter() - t0
    return float(np.median(times) * 1e6)


def _load():
    try:
        return round(os.getloadavg()[0], 2)
    except (AttributeError, OSError):  # pragma: no cover - not on every platform
        return math.nan


def _fresh(name, ctrl, design):
    """``(controller, True)``: a new controller like ``ctrl``, designed as the registry designs ``name``, not yet
    run; ``(ctrl, False)`` for a name the registry cannot rebuild (the table's ``fresh`` column says so)."""
    from mimo_cmp.registry import rebuild

    try:
        return rebuild(name, ctrl, design), True
    except (KeyError, TypeError, ValueError):
        return ctrl, False


def realtime_table(controllers, truth, design, scenarios, *, dt=None, fresh=True, log=None):
    """Step times of every controller and whether it is real-time at ``dt``.

    Parameters
    ----------
    controllers : dict name -> Controller
    truth, design : Plant
    scenarios : Scenario or sequence of Scenario
        The timing scenarios (:func:`timing_entries`), run in this order by each controller; a controller whose p99
        on one of them is over twice the budget is not run on the rest (it is not real-time either way).
    dt : float, s, optional
        Sample time of the budget (default the first scenario's).
    fresh : bool
        Time a new controller built like each given one and designed the same way, as a head starts it (default),
        or the given objects as they are (warmed by earlier runs).
    log : callable, optional

    Returns
    -------
    pandas.DataFrame
        ``controller``, ``cost_class``, ``step_median_us`` (over every timed step), ``step_p99_us`` (the largest p99
        of its runs), ``step_max_us``, ``n_steps`` (timed steps in all), ``worst_scenario`` (the run of that p99),
        ``n_scenarios`` (runs timed), ``fresh`` (whether a new controller was timed), ``budget_us`` (:data:`BUDGET_FRACTION` x dt), ``real_time`` (p99 under the
        budget on every run), ``margin`` (budget / p99), ``load_1min`` (the machine's load average while it was
        measured), ``reference_us`` (:func:`reference_us` timed just before the controller's first run),
        ``p99_over_reference`` (the p99 in units of it) and ``real_time_up_to_reference_us`` (``budget_us /
        p99_over_reference``: the slowest machine, by its reference time, on which the controller would still be
        real-time if its step time scales with the reference workload; :func:`verdict_by_speed`).
    """
    import pandas as pd

    scenarios = [scenarios] if hasattr(scenarios, "dt") else list(scenarios)
    if not scenarios:
        raise ValueError("realtime_table needs at least one timing scenario")
    dt = scenarios[0].dt if dt is None else float(dt)
    budget = BUDGET_FRACTION * dt * 1e6
    rows = []
    for name, c in controllers.items():
        run, is_fresh = _fresh(name, c, design) if fresh else (c, False)
        ref = reference_us()
        times, worst = [], (-1.0, "")
        for sc in scenarios:
            st = _run_times(name, run, truth, design, sc)
            times.append(st)
            p99 = float(np.percentile(st, 99))
            if p99 > worst[0]:
                worst = (p99, sc.name)
            if p99 > 2 * budget:
                break
        t = {**_summary(np.concatenate(times)), "step_p99_us": worst[0]}
        rows.append({"controller": name, "cost_class": c.capabilities.cost, **t, "worst_scenario": worst[1],
                     "n_scenarios": len(times), "fresh": is_fresh, "budget_us": budget,
                     "real_time": bool(t["step_p99_us"] < budget), "margin": budget / t["step_p99_us"],
                     "load_1min": _load(), "reference_us": ref, "p99_over_reference": t["step_p99_us"] / ref,
                     "real_time_up_to_reference_us": budget * ref / t["step_p99_us"]})
        if log is not None:
            log(f"  {name}: step median {t['step_median_us']:.0f} us, p99 {t['step_p99_us']:.0f} us "
                f"({worst[1]}, the worst of {len(times)} run(s))")
    return pd.DataFrame(rows)


def _ranked(summary, realtime):
    """``realtime`` indexed by controller, and the rows of ``summary`` it timed that have a position, in rank order."""
    rt = realtime.set_index("controller")
    return rt, summary[summary["controller"].isin(rt.index) & summary["position"].notna()]


def best_realtime(summary, realtime):
    """The best-ranked real-time controller and its margins.

    Parameters
    ----------
    summary : DataFrame
        :func:`~mimo_cmp.evaluation.ranking.ranking_summary` of the comparison.
    realtime : DataFrame
        :func:`realtime_table`.

    Returns
    -------
    dict or None
        ``controller``, its ``position`` and ``mean_rank`` overall, ``step_p99_us``, ``budget_us``,
        ``margin``; ``best_overall`` (position 1) and, if that one is not real-time, its ``mean_rank``
        and p99; ``None`` if no controller is real-time.
    """
    rt, ranked = _ranked(summary, realtime)
    ok = ranked[[bool(rt.loc[c, "real_time"]) for c in ranked["controller"]]]
    if ok.empty:
        return None
    best = ok.iloc[0]
    top = ranked.iloc[0]
    out = {"controller": best["controller"], "position": int(best["position"]), "mean_rank": float(best["mean_rank"]),
           "n_wins": int(best["n_wins"]), "step_p99_us": float(rt.loc[best["controller"], "step_p99_us"]),
           "budget_us": float(rt.loc[best["controller"], "budget_us"]),
           "margin": float(rt.loc[best["controller"], "margin"]), "best_overall": top["controller"],
           "best_overall_mean_rank": float(top["mean_rank"]),
           "best_overall_p99_us": float(rt.loc[top["controller"], "step_p99_us"]),
           "best_overall_real_time": bool(rt.loc[top["controller"], "real_time"])}
    nxt = ok.iloc[1] if len(ok) > 1 else None
    out["next_realtime"] = None if nxt is None else nxt["controller"]
    out["next_realtime_mean_rank"] = math.nan if nxt is None else float(nxt["mean_rank"])
    return out


def verdict_by_speed(summary, realtime):
    """Which controller the real-time verdict names on machines of other speeds.

    A machine's speed is the time it takes for the reference workload (:func:`reference_us`). If a
    controller's p99 step time scales with it (its ``p99_over_reference`` the same on every machine), the
    controller is real-time on a machine whose reference time is under ``real_time_up_to_reference_us =
    budget_us / p99_over_reference``, and the verdict there (:func:`best_realtime`) is the best-ranked
    controller whose limit is above that machine's reference time. Going from fast machines to slow ones,
    the verdict moves down the ranking at each limit passed; this lists the ranges. The scaling is an
    assumption (a controller dominated by Python overhead or by a solver's memory traffic need not scale
    like the dense linear algebra of the workload), so the ranges are a reading of the measured ratios,
    not measurements on those machines.

    Parameters
    ----------
    summary : DataFrame
        :func:`~mimo_cmp.evaluation.ranking.ranking_summary` of the comparison (ranked controllers have a
        ``position``).
    realtime : DataFrame
        :func:`realtime_table` (with ``budget_us`` and ``p99_over_reference``).

    Returns
    -------
    pandas.DataFrame
        One row per range, fastest machines first: ``controller`` (the verdict), its ``position`` and
        ``mean_rank``, ``from_reference_us`` and ``to_reference_us`` (the verdict for machines whose reference
        time is in ``[from, to)``, us; ``to`` of the last row: the slowest machine on which any ranked
        controller is real-time). Empty if no ranked controller has a finite ratio.
    """
    import pandas as pd

    rt, ranked = _ranked(summary, realtime)
    rows, lo = [], 0.0
    for r in ranked.itertuples():
        ratio = float(rt.loc[r.controller, "p99_over_reference"])
        if not (math.isfinite(ratio) and ratio > 0):
            continue
        cap = float(rt.loc[r.controller, "budget_us"]) / ratio
        if cap > lo:  # real-time on machines slower than every better-ranked one allows: the verdict there
            rows.append({"controller": r.controller, "position": int(r.position), "mean_rank": float(r.mean_rank),
                         "from_reference_us": lo, "to_reference_us": cap})
            lo = cap
    return pd.DataFrame(rows, columns=["controller", "position", "mean_rank", "from_reference_us",
                                       "to_reference_us"])


#: suffix of the rows of :func:`latency_rows` whose controller was told the delay (its ``delay`` hyperparameter)
TOLD_DELAY_SUFFIX = ", told the delay"


def latency_rows(names, controllers, entries, truth, design, table, *, delay=1, compensate=True):
    """Each controller's primary metric with ``delay`` samples of computation delay against none.

    Parameters
    ----------
    names : sequence of str
        The controllers (e.g. the best three real-time ones).
    controllers : dict name -> Controller
    entries : list of SuiteScenario
    truth, design : Plant
    table : DataFrame
        The comparison table (the delay-free rows).
    delay : int
        Samples of delay.
    compensate : bool
        For a controller that can compensate a known delay (a ``delay`` hyperparameter: the real-time
        NMPC), also rows of it told the delay (:func:`mimo_cmp.registry.rebuild` with ``delay=``), named
        with :data:`TOLD_DELAY_SUFFIX`.

    Returns
    -------
    pandas.DataFrame
        Per (controller, scenario): the primary metric without and with the delay and their ratio, the
        coupling peak and the wall excess with the delay.
    """
    import pandas as pd

    from mimo_cmp.registry import rebuild

    base = table.set_index(["controller", "scenario"])
    rows = []
    runs = [(name, name, controllers[name]) for name in names]
    if compensate:
        runs += [(name + TOLD_DELAY_SUFFIX, name, rebuild(name, controllers[name], design, delay=delay))
                 for name in names if "delay" in controllers[name].hyperparameters()]
    for label, name, ctrl in runs:
        delayed, _, _ = controller_rows(name, ctrl, entries, design, truth, delay=delay)
        for e in entries:
            col = PRIMARY[e.kind]
            v0 = float(base.loc[(name, e.name), col])
            v1 = float(delayed[e.name][col])
            rows.append({"controller": label, "scenario": e.name, "primary_metric": col, "no_delay": v0,
                         f"delay_{delay}": v1, "ratio": v1 / v0 if v0 > 0 else math.nan,
                         f"coupling_peak_psi_delay_{delay}": delayed[e.name]["coupling_peak_psi"],
                         f"dp_excess_peak_psi_delay_{delay}": delayed[e.name]["dp_excess_peak_psi"],
                         "note": delayed[e.name]["note"]})
    return pd.DataFrame(rows)
