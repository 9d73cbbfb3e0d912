"""The per-run evaluation: run a controller on scenarios, and the metric row of each run.

Every study judges a controller through this module, so that each of them judges it the
same way:

* :func:`simulate_grouped` runs a controller on a list of scenarios on one truth, batching
  as its :class:`~mimo_cmp.controllers.base.Capabilities` allow: a batched controller runs
  every scenario of equal duration and ``dt`` in one :func:`~mimo_cmp.sim.simulator.simulate`
  call; a looped one (one solver per batch member) runs one scenario per call, so that its
  fallback counts and step times belong to one run;
* :func:`comparison_row` is the metric row of one run of a suite entry (the columns
  :data:`METRIC_COLUMNS` of the comparison, with notes wherever a value cannot be computed);
* :func:`spec_rows` are the rows of the paper's specification for a batch of runs of one
  scenario on many plants (the Monte Carlo, :mod:`mimo_cmp.evaluation.montecarlo`);
* :func:`run_controller` is both of the first two over the entries of a suite, with noise
  seeds and event-free twins.

Metric definitions: :mod:`mimo_cmp.metrics` and ``docs/scenarios.md``.
"""

from __future__ import annotations

import math
from collections import Counter

import numpy as np

from mimo_cmp import metrics, paper
from mimo_cmp import scenarios as suite_mod
from mimo_cmp.sim.simulator import simulate
from mimo_cmp.units import kpa_to_psi

__all__ = ["COLUMNS", "METRIC_COLUMNS", "SAFETY_COLUMNS", "SPEC_RESPONSE_TIME_S", "SPEC_SSE_PSI", "comparison_row",
           "spec_rows", "safety_counts",
           "stepped_zones", "simulate_grouped", "run_controller", "empty_row"]

#: The paper's specification: response time below 1.5 s ...
SPEC_RESPONSE_TIME_S = paper.RESPONSE_SPEC_S
#: ... and steady-state error below 0.02 psi.
SPEC_SSE_PSI = paper.SSE_SPEC_PSI
#: columns of the comparison table, in order
COLUMNS = ["controller", "scenario", "group", "primary_metric", "rank", "response_time_s", "response_time_true_s",
           "t_opt_s", "ratio_to_t_opt", "overshoot_pct", "coupling_peak_psi", "sse_psi", "iae_psi_s", "effort_v",
           "dp_excess_peak_psi", "dp_time_above_s", "p_excess_peak_psi", "p_time_above_s", "p_peak_psi",
           "event_peak_dev_psi", "event_recovery_s", "event_iae_psi_s", "sse_true_psi", "n_fallback", "n_not_ok",
           "n_detect", "n_intervene", "detect_delay_s", "n_seeds", "note"]
#: the metric columns of one run (psi, s, %, V)
METRIC_COLUMNS = COLUMNS[COLUMNS.index("response_time_s"):COLUMNS.index("n_fallback")]
#: the safety supervisor's columns (:mod:`mimo_cmp.safety`): samples with a detection on any zone (on a
#: scenario without faults, false alarms), samples with an intervention, and the time from the start of the
#: event to the first detection (s; ``inf``: missed; NaN: no event, or no supervisor)
SAFETY_COLUMNS = ["n_detect", "n_intervene", "detect_delay_s"]


def _nanmax(a):
    a = np.asarray(a, dtype=float)
    return float(np.nanmax(a)) if np.any(~np.isnan(a)) else math.nan


def empty_row(note, *, n_seeds=0) -> dict:
    """A row without metrics (not run, or failed), with its reason."""
    return {**{c: math.nan for c in METRIC_COLUMNS}, "n_fallback": -1, "n_not_ok": -1, "n_detect": -1,
            "n_intervene": -1, "detect_delay_s": math.nan, "n_seeds": n_seeds, "note": note}


def safety_counts(res, t_event=None) -> dict:
    """The :data:`SAFETY_COLUMNS` of one run: detection and intervention samples, detection delay.

    Parameters
    ----------
    res : SimResult
        One run.
    t_event : float, s, optional
        Start of the scenario's first event (the delay is taken from it; ``None``: NaN).

    Returns
    -------
    dict
        ``n_detect`` and ``n_intervene`` (int: samples on which any zone carries a ``det_*`` or an ``act_*``
        flag; 0 without a supervisor), ``detect_delay_s`` (s; ``inf`` if nothing was detected from
        ``t_event`` on; NaN without an event or without a supervisor).
    """
    n_det = int(metrics.alarm_samples(res))
    n_act = int(metrics.alarm_samples(res, prefix=metrics.INTERVENTION_PREFIX))
    supervised = any(k.startswith(metrics.DETECTION_PREFIX) for k in res.flags)
    delay = float(metrics.detection_delay(res, t_event)) if (supervised and t_event is not None) else math.nan
    return {"n_detect": n_det, "n_intervene": n_act, "detect_delay_s": delay}


def _step_metrics(entry, res, v, notes):
    t0, t1 = entry.segment
    seg = {"t0": t0, "t1": t1}
    rt = metrics.response_time(res, **seg)
    v["response_time_s"] = float(np.max(rt))
    v["response_time_true_s"] = float(np.max(metrics.response_time(res, signal="true", **seg)))
    if not np.isfinite(v["response_time_s"]):
        notes.append(f"zone(s) {(np.flatnonzero(~np.isfinite(rt)) + 1).tolist()} never settled in "
                     f"+-{metrics.DEFAULT_BAND_PSI} psi before {t1:g} s: response time inf")
    v["overshoot_pct"] = _nanmax(metrics.overshoot(res, **seg))
    cp = metrics.coupling_peak(res, **seg)
    v["coupling_peak_psi"] = kpa_to_psi(_nanmax(cp))
    if np.all(np.isnan(cp)):
        notes.append("every zone stepped: no coupling peak")
    v["sse_psi"] = kpa_to_psi(float(np.max(metrics.steady_state_error(res, **seg))))
    # the true pressure's error: what the chamber holds, off the reading by the sensor's error
    v["sse_true_psi"] = kpa_to_psi(float(np.max(metrics.steady_state_error(res, signal="true", **seg))))


def _event_metrics(entry, res, nominal, v, notes):
    v["sse_psi"] = kpa_to_psi(float(np.max(metrics.steady_state_error(res, t0=0.0, signal="true"))))
    v["sse_true_psi"] = v["sse_psi"]
    ev = metrics.event_response(res, nominal, t_event=entry.t_event)
    v["event_peak_dev_psi"] = kpa_to_psi(float(np.max(ev["peak_dev_kpa"])))
    v["event_recovery_s"] = float(np.max(ev["recovery_time_s"]))
    v["event_iae_psi_s"] = kpa_to_psi(float(np.sum(ev["iae_dev_kpa_s"])))
    if not np.isfinite(v["event_recovery_s"]):
        notes.append("not back within 0.02 psi of the event-free run by the end: recovery inf")


def _limit_metrics(res, v):
    v["iae_psi_s"] = kpa_to_psi(float(np.sum(metrics.iae(res, t0=0.0, signal="true"))))
    v["effort_v"] = float(np.sum(metrics.control_effort(res, t0=0.0)))
    dp = metrics.wall_dp_violation(res)
    v["dp_excess_peak_psi"] = kpa_to_psi(float(np.max(dp["peak_excess_kpa"])))
    v["dp_time_above_s"] = float(np.max(dp["time_above_s"]))
    pl = metrics.pressure_limit_violation(res)
    v["p_excess_peak_psi"] = kpa_to_psi(float(np.max(pl["peak_excess_kpa"])))
    v["p_time_above_s"] = float(np.max(pl["time_above_s"]))
    v["p_peak_psi"] = kpa_to_psi(float(np.max(res.p)))


def comparison_row(entry, res, nominal=None) -> tuple[dict, list]:
    """Metrics of one run of ``entry`` (single-run SimResult) and the notes explaining missing values.

    Parameters
    ----------
    entry : SuiteScenario
    res : SimResult
        One run.
    nominal : SimResult, optional
        The event-free twin (event scenarios).

    Returns
    -------
    values : dict
        The columns :data:`METRIC_COLUMNS` (psi, s, %, V): step metrics on the entry's segment (max
        over zones), event metrics against the twin, IAE, effort and limit excesses over the run.
    notes : list of str
    """
    v = {c: math.nan for c in METRIC_COLUMNS}
    notes = []
    if entry.segment is not None:
        _step_metrics(entry, res, v, notes)
    else:
        notes.append("no set-point step to judge (hold with an event): response time, overshoot and coupling "
                     "peak not applicable")
    if entry.t_event is not None:
        _event_metrics(entry, res, nominal, v, notes)
    _limit_metrics(res, v)
    return v, notes


def worst_over_seeds(values: list[dict]) -> dict:
    """Worst over noise seeds: max of every metric (all are lower-is-better magnitudes; NaN loses)."""
    return {c: max((d[c] for d in values), key=lambda x: (-math.inf if math.isnan(x) else x)) for c in values[0]}


def stepped_zones(scenario) -> np.ndarray:
    """Zones whose set pressure changes at the scenario's last switching instant, (4,) bool."""
    r = scenario.reference()
    t = scenario.time()
    steps = scenario.times[scenario.times > 0]
    t0 = float(steps[-1]) if steps.size else 0.0
    i0 = int(np.searchsorted(t, t0 - 1e-9))
    start = r[i0 - 1] if i0 > 0 else scenario.p0
    return np.abs(r[-1] - start) > 0


def spec_rows(res, scenario, seeds, *, first_index=0, signal="measured") -> list:
    """The paper's specification for a batch of runs of ``scenario`` (one per plant): one dict per run.

    Parameters
    ----------
    res : SimResult
        A batch of ``B`` runs of ``scenario``.
    scenario : Scenario
    seeds : sequence of int
        Noise seed of each run.
    first_index : int
        Plant index of the first run (the ``plant`` entries count on from it).
    signal : {"measured", "true"}
        Pressures the metrics use.

    Returns
    -------
    list of dict
        Per run: ``plant``, ``noise_seed``, ``response_time_s`` (max over the stepped zones, s;
        ``inf`` if a zone never settles), ``sse_psi`` (max over zones, psi), ``overshoot_pct``
        (max over the stepped zones, %), ``coupling_peak_psi`` (largest ``|y - r|`` of the zones
        not stepped, psi; ``nan`` if every zone is stepped), ``max_wall_dp_psi`` (largest
        ``|p_i - p_(i+1)|`` of the true pressures over the run and the three walls, psi),
        ``meets_spec`` (response time < :data:`SPEC_RESPONSE_TIME_S` and sse < :data:`SPEC_SSE_PSI`),
        ``n_alarm_samples`` and ``n_intervention_samples`` (samples on which any zone carries a detection /
        an intervention flag of a safety supervisor; 0 without one: on these fault-free runs every alarm
        is a false alarm).
    """
    rt = metrics.response_time(res, signal=signal)  # (B, 4)
    sse = kpa_to_psi(metrics.steady_state_error(res, signal=signal))
    ov = metrics.overshoot(res, signal=signal)
    dp = kpa_to_psi(np.max(np.abs(np.diff(res.p, axis=-1)), axis=(0, 2)))  # (B,)
    stepped = stepped_zones(scenario)
    cp = kpa_to_psi(metrics.coupling_peak(res, signal=signal)) if not stepped.all() else None
    alarms = np.atleast_1d(metrics.alarm_samples(res))
    acts = np.atleast_1d(metrics.alarm_samples(res, prefix=metrics.INTERVENTION_PREFIX))
    rows = []
    for b in range(len(seeds)):
        t_resp = float(np.max(rt[b, stepped])) if stepped.any() else 0.0
        e = float(np.max(sse[b]))
        o = float(np.nanmax(ov[b, stepped])) if stepped.any() else float("nan")
        rows.append({
            "plant": first_index + b, "noise_seed": int(seeds[b]), "response_time_s": t_resp,
            "sse_psi": e, "overshoot_pct": o,
            "coupling_peak_psi": float(np.max(cp[b, ~stepped])) if cp is not None else float("nan"),
            "max_wall_dp_psi": float(dp[b]),
            "meets_spec": bool(t_resp < SPEC_RESPONSE_TIME_S and e < SPEC_SSE_PSI),
            "n_alarm_samples": int(alarms[b] if alarms.size > 1 else alarms[0]),
            "n_intervention_samples": int(acts[b] if acts.size > 1 else acts[0]),
        })
    return rows


def _timing_row(name, scenarios, res):
    B = len(scenarios)
    st = res.step_time / B * 1e6
    return {"controller": name, "scenarios": ";".join(sorted({s.name for s in scenarios})), "batch_size": B,
            "n_steps": int(st.size), "step_median_us": float(np.median(st)),
            "step_p99_us": float(np.percentile(st, 99)), "step_max_us": float(np.max(st)),
            "per": "run-sample (batch step time / batch size)"}


def simulate_grouped(name, ctrl, truth, scenarios, *, delay=0):
    """Simulate ``ctrl`` on every scenario on ``truth``, batched as its capabilities allow.

    Parameters
    ----------
    name : str
        Controller name (for the timing rows).
    ctrl : Controller
    truth : Plant
    scenarios : list of Scenario
    delay : int
        Computation delay in whole samples (:func:`~mimo_cmp.sim.simulator.simulate`).

    Returns
    -------
    results : list
        Per scenario: the single-run SimResult, or the error message (str) if its simulation raised.
    counts : list of (int, Counter, bool)
        Per scenario: fallbacks, statuses that are not ``"ok"`` (for the whole simulate call of a batched
        controller, which shares its ``info``), and whether the counts are shared by a batch.
    timing : list of dict
        Per simulate call: median, p99 and max step time per run-sample, us.
    """
    groups = {}
    for j, sc in enumerate(scenarios):
        key = (sc.duration, sc.dt) if ctrl.capabilities.batched else (j,)
        groups.setdefault(key, []).append(j)
    results, counts, timing = [None] * len(scenarios), [None] * len(scenarios), []
    for idx in groups.values():
        scs = [scenarios[j] for j in idx]
        try:
            # fuse='off': the controller called every sample, so that its step times go to timing.csv
            res = simulate(truth, ctrl, scs if len(scs) > 1 else scs[0], delay=delay, fuse="off")
        except Exception as exc:  # one failed run must not hide the others; its rows say why
            for j in idx:
                results[j] = f"simulation raised {type(exc).__name__}: {exc}"
            continue
        timing.append(_timing_row(name, scs, res))
        n_fb = int(np.sum(res.fallback))
        bad = Counter(str(s) for s in res.status if s != "ok")
        for b, j in enumerate(idx):
            results[j] = res if len(scs) == 1 else res[b]
            counts[j] = (n_fb, bad, len(scs) > 1)
    return results, counts, timing


def _expand(entries, n_seeds):
    """Runs of the entries: ``(entry index, seed index, is_twin, Scenario)``, twins after their run."""
    runs = []
    for i, e in enumerate(entries):
        for k, s in enumerate(suite_mod.seeds_of(e, n_seeds)):
            runs.append((i, k, False, e.scenario.with_seed(s)))
            if e.t_event is not None:
                runs.append((i, k, True, suite_mod.nominal_twin(e).with_seed(s)))
    return runs


def _entry_row(entry, i, runs, results, counts, n_seeds):
    """The row of entry ``i`` (worst over its seeds) and the true pressures of its first seed."""
    where = {(r[0], r[1], r[2]): j for j, r in enumerate(runs)}
    failed = [results[j] for j, r in enumerate(runs) if r[0] == i and isinstance(results[j], str)]
    if failed:
        return empty_row(failed[0], n_seeds=n_seeds), None
    vals, notes, fb, bad, shared, trace = [], [], 0, Counter(), False, None
    safety = {"n_detect": 0, "n_intervene": 0, "detect_delay_s": math.nan}
    for k in range(n_seeds):
        j = where[(i, k, False)]
        twin = where.get((i, k, True))
        v, nts = comparison_row(entry, results[j], None if twin is None else results[twin])
        vals.append(v)
        sc = safety_counts(results[j], entry.t_event)
        safety["n_detect"] += sc["n_detect"]
        safety["n_intervene"] += sc["n_intervene"]
        if not math.isnan(sc["detect_delay_s"]):  # the worst over the seeds
            safety["detect_delay_s"] = max(sc["detect_delay_s"], -math.inf if math.isnan(safety["detect_delay_s"])
                                           else safety["detect_delay_s"])
        notes += [n for n in nts if n not in notes]
        fb += counts[j][0]
        bad += counts[j][1]
        shared |= counts[j][2]
        if k == 0:
            trace = results[j].p
    if bad:
        notes.append("controller status not ok: " + ", ".join(f"{k} x{v}" for k, v in sorted(bad.items())))
    if shared and (fb or bad):
        notes.append("fallback and status counts are for the whole batch (vectorised controller)")
    row = {**worst_over_seeds(vals), "n_fallback": fb, "n_not_ok": int(sum(bad.values())), **safety,
           "n_seeds": n_seeds, "note": "; ".join(notes)}
    return row, trace


def run_controller(name, ctrl, entries, truth, *, n_seeds=1, delay=0):
    """Simulate ``ctrl`` on ``entries`` (with their event-free twins) and compute the metric rows.

    Parameters
    ----------
    name : str
    ctrl : Controller
        Designed.
    entries : list of SuiteScenario
    truth : Plant
    n_seeds : int
        Noise seeds per entry (:func:`mimo_cmp.scenarios.seeds_of`); the row is the worst over them.
    delay : int
        Computation delay in whole samples (0: the command acts in the sample it is computed in).

    Returns
    -------
    rows : list of dict
        One per entry (the metric columns, ``n_fallback``, ``n_not_ok``, ``n_seeds``, ``note``).
    timing : list of dict
        Per simulate call (:func:`simulate_grouped`).
    traces : dict entry name -> (n, 4) ndarray, kPa
        True pressures of the first seed (for the plots).
    """
    runs = _expand(entries, n_seeds)
    results, counts, timing = simulate_grouped(name, ctrl, truth, [r[3] for r in runs], delay=delay)
    rows, traces = [], {}
    for i, e in enumerate(entries):
        row, trace = _entry_row(e, i, runs, results, counts, n_seeds)
        rows.append(row)
        if trace is not None:
            traces[e.name] = trace
    return rows, timing, traces
