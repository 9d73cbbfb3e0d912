"""The controller comparison (issue 6): every registered controller on every scenario of the suite.

What is compared
----------------
Every controller of :data:`mimo_cmp.controllers.registry.REGISTRY` (read when the
study runs, so controllers registered later are included) is designed once on the
*design head* :func:`~mimo_cmp.controllers.registry.design_head` of
``Plant.default()`` and judged on ``Plant.default()`` (the truth: nonlinear head,
sensor noise, quantisation, valve dead band, 0-10 V limits) on the named scenarios
of :mod:`mimo_cmp.scenarios`. Metrics are defined in ``docs/scenarios.md`` (and in
:mod:`mimo_cmp.metrics`); one row per (controller, scenario) in ``comparison.csv``,
with a ``note`` wherever a value cannot be computed.

The physical limit
------------------
For every step scenario (a single set-point step from equilibrium at t = 0) the
time-optimal response the valves allow,
:func:`mimo_cmp.analysis.time_optimal.time_optimal_response` on the truth's head,
is computed once (cached in ``time_optimal_cache.json`` next to the results, keyed
by its inputs) and each controller's response time (true pressures, max over zones)
is reported as a ratio to it.

Ranking
-------
Per scenario the controllers are ranked on one *primary metric* (lower is better):
the response time on step scenarios (``response_time_s``), the IAE over the run on
the recipe (``iae_psi_s``), the IAE of the event's effect on disturbance and fault
scenarios (``event_iae_psi_s``). Ties share the lower rank; ``inf`` (never settled)
ranks after every finite value; a controller that did not run a scenario is not
ranked on it. The ranking table gives, per controller, the number of scenarios won,
the mean rank over the scenarios it ran, and how many it ran.

Determinism
-----------
The main table is a function of the seed only (noise seeds from
:func:`mimo_cmp.scenarios.suite`, deterministic designs and solvers). Wall-clock
compute times are not reproducible and go to ``timing.csv`` only.

Budget
------
Every controller runs every scenario in the default mode. A controller listed in
:data:`DEFAULT_BUDGET` (none by default) would run only the scenarios given there, the
other cells carrying the note ``not run in the default mode (budget) ...``. ``--full``
adds every Table 1 set pressure, 3 noise seeds and 1000 Monte Carlo plants.
"""

from __future__ import annotations

import hashlib
import json
from collections import Counter
import math
import time

import numpy as np

from mimo_cmp import metrics, scenarios as suite_mod
from mimo_cmp.plants.params import Plant
from mimo_cmp.sim.simulator import simulate
from mimo_cmp.units import kpa_to_psi

DESCRIPTION = ("Controller comparison: every registered controller on the scenario suite (steps, profiles, recipe, "
               "disturbances, faults), time-optimal bound, ranking, Monte Carlo robustness")

#: controller (registry name) -> the scenarios it runs in the default mode, for controllers too slow to
#: run them all. Empty: every controller runs every scenario (measured on this 2-core machine, the two
#: slowest, the NMPC at ~11 ms and cvxpy at ~4 ms per step, take about 100 s and 40 s of the ~3.5 min
#: run). ``compare(budget=...)`` keeps the mechanism for users with slower controllers.
DEFAULT_BUDGET: dict = {}
#: controllers of the Monte Carlo in the default mode (the cheap, vectorised ones plus one MPC)
ROBUST_DEFAULT = ("pi_paper_t2", "pi_tuned", "static_decoupler", "dynamic_ideal", "svd", "lqi", "mpc_daqp")
#: primary ranking metric per scenario kind
PRIMARY = {"step": "response_time_s", "sequence": "iae_psi_s", "event": "event_iae_psi_s"}
#: settings of the time-optimal bound (the function's defaults, recorded in the manifest)
BOUND_SETTINGS = {"band_psi": metrics.DEFAULT_BAND_PSI, "n_max": 150}
#: columns of the main table, in order
COLUMNS = ["controller", "scenario", "group", "primary_metric", "rank", "response_time_s", "response_time_true_s",
           "t_opt_s", "ratio_to_t_opt", "overshoot_pct", "coupling_peak_psi", "sse_psi", "iae_psi_s", "effort_v",
           "dp_excess_peak_psi", "dp_time_above_s", "p_excess_peak_psi", "p_time_above_s", "event_peak_dev_psi",
           "event_recovery_s", "event_iae_psi_s", "n_fallback", "n_not_ok", "n_seeds", "note"]
_METRIC_COLUMNS = COLUMNS[5:21]


def _is_looped(ctrl) -> bool:
    """A controller that loops over the batch members (MPC family): simulated one scenario at a time."""
    return type(ctrl).__module__.startswith("mimo_cmp.controllers.mpc")


def design_controllers(names, design_head, dt=0.01, log=None):
    """Build the registered controllers ``names`` on ``design_head``.

    Returns
    -------
    controllers : dict name -> Controller
    failed : dict name -> str
        Controllers whose design raised, with the reason (their rows get it as note).
    """
    from mimo_cmp.controllers.registry import make

    controllers, failed = {}, {}
    for k, name in enumerate(names, 1):
        if log is not None:
            log(k, len(names), f"designing {name}")
        try:
            controllers[name] = make(name, design_head, dt)
        except Exception as exc:  # a broken controller must not hide the others
            failed[name] = f"design raised {type(exc).__name__}: {exc}"
    return controllers, failed


# --- metrics of one run -------------------------------------------------------------------------------------------

def _nanmax(a):
    a = np.asarray(a, dtype=float)
    return float(np.nanmax(a)) if np.any(~np.isnan(a)) else math.nan


def run_metrics(entry, res, nominal=None) -> tuple[dict, list]:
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
        The metric columns of :data:`COLUMNS` (psi, s, %, V).
    notes : list of str
    """
    v = {c: math.nan for c in _METRIC_COLUMNS}
    notes = []
    is_event = entry.t_event is not None
    if entry.segment is not None:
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
    else:
        notes.append("no set-point step to judge (hold with an event): response time, overshoot and coupling "
                     "peak not applicable")
    if is_event:
        v["sse_psi"] = kpa_to_psi(float(np.max(metrics.steady_state_error(res, t0=0.0, signal="true"))))
        ev = metrics.event_response(res, nominal, t_event=entry.t_event)
        v["event_peak_dev_psi"] = kpa_to_psi(float(np.max(ev["peak_dev_kpa"])))
        v["event_recovery_s"] = float(np.max(ev["recovery_time_s"]))
        v["event_iae_psi_s"] = kpa_to_psi(float(np.sum(ev["iae_dev_kpa_s"])))
        if not np.isfinite(v["event_recovery_s"]):
            notes.append("not back within 0.02 psi of the event-free run by the end: recovery inf")
    v["iae_psi_s"] = kpa_to_psi(float(np.sum(metrics.iae(res, t0=0.0, signal="true"))))
    v["effort_v"] = float(np.sum(metrics.control_effort(res, t0=0.0)))
    dp = metrics.wall_dp_violation(res)
    v["dp_excess_peak_psi"] = kpa_to_psi(float(np.max(dp["peak_excess_kpa"])))
    v["dp_time_above_s"] = float(np.max(dp["time_above_s"]))
    pl = metrics.pressure_limit_violation(res)
    v["p_excess_peak_psi"] = kpa_to_psi(float(np.max(pl["peak_excess_kpa"])))
    v["p_time_above_s"] = float(np.max(pl["time_above_s"]))
    return v, notes


def _worst(values: list[dict]) -> dict:
    """Worst over noise seeds: max of every metric (all are lower-is-better magnitudes)."""
    return {c: max((d[c] for d in values), key=lambda x: (-math.inf if math.isnan(x) else x)) for c in values[0]}


# --- running one controller on the suite --------------------------------------------------------------------------

def run_controller(name, ctrl, entries, truth, *, n_seeds=1):
    """Simulate ``ctrl`` on ``entries`` (with their event-free twins) and compute the metrics.

    Vectorised controllers run all scenarios of equal duration and dt in one batched
    :func:`~mimo_cmp.sim.simulator.simulate` call; controllers that loop over the batch
    (:func:`_is_looped`) run one scenario at a time, so that their fallback counts and step
    times belong to one scenario.

    Returns
    -------
    rows : list of dict
        One per entry (the metric columns, ``n_fallback``, ``n_not_ok``, ``note``).
    timing : list of dict
        Per simulate call: median and p99 step time per run-sample, us.
    traces : dict entry name -> (n, 4) ndarray, kPa
        True pressures of the first seed (for the plots).
    """
    runs = []  # (entry index, seed index, is_twin, Scenario)
    for i, e in enumerate(entries):
        for k, s in enumerate(suite_mod.seeds_of(e, n_seeds)):
            runs.append((i, k, False, e.scenario.with_seed(s)))
            if e.t_event is not None:
                runs.append((i, k, True, suite_mod.nominal_twin(e).with_seed(s)))
    looped = _is_looped(ctrl)
    groups = {}
    for j, r in enumerate(runs):
        key = (j,) if looped else (r[3].duration, r[3].dt)
        groups.setdefault(key, []).append(j)
    results = [None] * len(runs)
    per_run_fb = [None] * len(runs)
    timing, errors = [], {}
    for key, idx in groups.items():
        scs = [runs[j][3] for j in idx]
        try:
            res = simulate(truth, ctrl, scs if len(scs) > 1 else scs[0])
        except Exception as exc:
            for j in idx:
                errors[runs[j][0]] = f"simulation raised {type(exc).__name__}: {exc}"
            continue
        B = len(scs)
        st = res.step_time / B * 1e6
        timing.append({"controller": name, "scenarios": ";".join(sorted({s.name for s in scs})), "batch_size": B,
                       "n_steps": int(st.size), "step_median_us": float(np.median(st)),
                       "step_p99_us": float(np.percentile(st, 99)), "step_max_us": float(np.max(st)),
                       "per": "run-sample (batch step time / batch size)"})
        n_fb = int(np.sum(res.fallback))
        bad = Counter(str(s) for s in res.status if s != "ok")
        for b, j in enumerate(idx):
            results[j] = res if B == 1 else res[b]
            per_run_fb[j] = (n_fb, bad, B > 1)
    rows, traces = [], {}
    for i, e in enumerate(entries):
        if i in errors:
            rows.append({**{c: math.nan for c in _METRIC_COLUMNS}, "n_fallback": -1, "n_not_ok": -1,
                         "n_seeds": n_seeds, "note": errors[i]})
            continue
        vals, notes, fb, bad, shared = [], [], 0, Counter(), False
        for k in range(n_seeds):
            j = next(jj for jj, r in enumerate(runs) if r[0] == i and r[1] == k and not r[2])
            twin = next((results[jj] for jj, r in enumerate(runs) if r[0] == i and r[1] == k and r[2]), None)
            v, nts = run_metrics(e, results[j], twin)
            vals.append(v)
            notes += [n for n in nts if n not in notes]
            fb += per_run_fb[j][0]
            bad += per_run_fb[j][1]
            shared |= per_run_fb[j][2]
            if k == 0:
                traces[e.name] = results[j].p
        if bad:
            notes.append("controller status not ok: " + ", ".join(f"{k} x{v}" for k, v in sorted(bad.items())))
        if shared and (fb or bad):
            notes.append("fallback and status counts are for the whole batch (vectorised controller)")
        rows.append({**_worst(vals), "n_fallback": fb, "n_not_ok": int(sum(bad.values())), "n_seeds": n_seeds,
                     "note": "; ".join(notes)})
    return rows, timing, traces


# --- the time-optimal bound ---------------------------------------------------------------------------------------

def _bound_key(head, p0, r):
    from mimo_cmp import __version__

    blob = json.dumps({"head": head.to_dict() if hasattr(head, "to_dict") else repr(head),
                       "p0": np.round(np.asarray(p0, float), 12).tolist(),
                       "r": np.round(np.asarray(r, float), 12).tolist(), "settings": BOUND_SETTINGS,
                       "version": __version__}, sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:24]


def _bound_task(head, p0, r):
    from mimo_cmp.analysis.time_optimal import time_optimal_response

    t = time.perf_counter()
    try:
        res = time_optimal_response(head, p0, r, **BOUND_SETTINGS)
    except Exception as exc:  # one failed bound must not stop the study; its rows say why
        return {"t_opt_s": math.nan, "status": f"error {type(exc).__name__}: {exc}", "verified": False,
                "n_star": -1, "mass_bound_s": math.nan, "wall_s": time.perf_counter() - t}
    return {"t_opt_s": float(res.t_star_overall), "status": res.status,
            "verified": bool(res.verified_on_exact_model), "n_star": int(res.n_star),
            "mass_bound_s": float(res.mass_bound_s), "wall_s": time.perf_counter() - t}


def time_optimal_bounds(entries, head, *, cache_path=None, n_jobs=2, recompute=False, log=None):
    """Time-optimal bound of every step entry, by name (cached per scenario in ``cache_path``).

    Returns
    -------
    dict name -> dict
        ``t_opt_s`` (s, nan on failure), ``status``, ``verified``, ``n_star``, ``mass_bound_s``, ``cached``.
    """
    steps = [e for e in entries if e.is_step]
    cache = {}
    if cache_path is not None and cache_path.is_file() and not recompute:
        try:
            cache = json.loads(cache_path.read_text())
        except (OSError, ValueError):
            cache = {}
    keys = {e.name: _bound_key(head, e.scenario.p0, e.scenario.setpoints[0]) for e in steps}
    todo = [e for e in steps if keys[e.name] not in cache]
    if todo:
        if log is not None:
            log(f"  time-optimal bound of {len(todo)} step scenario(s) (CasADi/IPOPT, {n_jobs} job(s)) ...")
        args = [(head, e.scenario.p0, e.scenario.setpoints[0]) for e in todo]
        if n_jobs == 1 or len(todo) == 1:
            out = [_bound_task(*a) for a in args]
        else:
            from joblib import Parallel, delayed

            out = Parallel(n_jobs=n_jobs)(delayed(_bound_task)(*a) for a in args)
        for e, o in zip(todo, out):
            cache[keys[e.name]] = {**o, "scenario": e.name}
        if cache_path is not None:
            cache_path.write_text(json.dumps(cache, indent=1, sort_keys=True, default=str) + "\n")
    return {e.name: {**cache[keys[e.name]], "cached": e not in todo} for e in steps}


# --- the table and the ranking ------------------------------------------------------------------------------------

def rank_table(df):
    """Fill ``primary_metric`` and ``rank`` in place (see the module docstring) and return ``df``."""
    ranks = np.full(len(df), np.nan)
    for scen, sub in df.groupby("scenario", sort=False):
        col = sub["primary_metric"].iloc[0]
        vals = sub[col].to_numpy(dtype=float)
        ok = ~np.isnan(vals)
        if not ok.any():
            continue
        order = np.where(ok, vals, np.nan)
        # rank with ties sharing the lower rank; inf after finite values
        r = np.array([1 + np.sum(order[ok] < x) if not math.isnan(x) else np.nan for x in order])
        ranks[sub.index.to_numpy()] = r
    df["rank"] = ranks
    return df


def ranking_summary(df):
    """Per controller: scenarios run and won, mean rank, worst wall excess, fallbacks.

    Controllers ranked on every scenario come first, sorted by mean rank (then name), with
    positions 1, 2, ...; a controller ranked on fewer scenarios (budget, failures) follows
    without a position (``NaN``): its mean rank is over a different set of scenarios and
    not comparable. ``max_dp_excess_psi`` is over the scenarios without faults,
    ``max_dp_excess_fault_psi`` over the fault scenarios (a frozen or dropped sensor
    misleads every controller).
    """
    import pandas as pd

    n_scen = df["scenario"].nunique()
    rows = []
    for name, sub in df.groupby("controller", sort=False):
        ranked = sub[~sub["rank"].isna()]
        steps = sub[~sub["ratio_to_t_opt"].isna()]
        note = "" if len(ranked) == n_scen else (f"ranked on {len(ranked)} of {n_scen} scenarios (see notes): "
                                                  "mean rank not comparable, no position")
        rows.append({
            "controller": name, "n_ranked": len(ranked), "n_wins": int((ranked["rank"] == 1).sum()),
            "mean_rank": float(ranked["rank"].mean()) if len(ranked) else math.nan,
            "median_ratio_to_t_opt": float(steps["ratio_to_t_opt"].median()) if len(steps) else math.nan,
            "max_dp_excess_psi": float(sub.loc[sub["group"] != "fault", "dp_excess_peak_psi"].max()),
            "max_dp_excess_fault_psi": float(sub.loc[sub["group"] == "fault", "dp_excess_peak_psi"].max()),
            "total_fallbacks": int(sub.loc[sub["n_fallback"] > 0, "n_fallback"].sum()),
            "note": note,
        })
    out = pd.DataFrame(rows)
    out["_partial"] = out["n_ranked"] < n_scen
    out = out.sort_values(["_partial", "mean_rank", "controller"], na_position="last",
                          kind="mergesort").reset_index(drop=True)
    n_full = int((~out["_partial"]).sum())
    out.insert(0, "position", np.concatenate([np.arange(1, n_full + 1), np.full(len(out) - n_full, np.nan)]))
    return out.drop(columns="_partial")


def winners(df):
    """Per scenario: the primary metric, the winner(s) (rank 1, comma-separated) and the winning value."""
    import pandas as pd

    rows = []
    for scen, sub in df.groupby("scenario", sort=False):
        col = sub["primary_metric"].iloc[0]
        best = sub[sub["rank"] == 1]
        rows.append({"scenario": scen, "group": sub["group"].iloc[0], "primary_metric": col,
                     "winner": ", ".join(sorted(best["controller"])) if len(best) else "",
                     "value": float(best[col].iloc[0]) if len(best) else math.nan,
                     "n_ranked": int((~sub["rank"].isna()).sum())})
    return pd.DataFrame(rows)


def wall_limit_variants(name, ctrl, entries, design):
    """Split ``entries`` by the wall limit the controller ``name`` must be told.

    Every controller is judged against the wall allowance of the scenario
    (:func:`mimo_cmp.metrics.scenario_wall_allowance`: 0.5 psi, or what the schedule
    itself asks for plus both zones' band). The controllers that take a wall limit
    (the MPC family, :func:`~mimo_cmp.controllers.registry.supports_overrides`) are told
    that limit: where a schedule asks for more than their ``dp_max``, a variant with
    ``dp_max`` = the largest allowance over the three walls is designed (one number for
    all walls: the formulation has a scalar ``dp_max``), so that no controller is asked
    to refuse the set points of the scenario it is judged on.

    Returns
    -------
    list of (Controller, list of SuiteScenario, str)
        Controller, the entries it runs, and a note for their rows ('' for the default).
    """
    from mimo_cmp.controllers.registry import make, supports_overrides

    dp_own = getattr(getattr(ctrl, "settings", None), "dp_max", None)
    if not supports_overrides(name) or dp_own is None:
        return [(ctrl, list(entries), "")]
    groups = {}
    for e in entries:
        need = float(np.max(metrics.scenario_wall_allowance(e.scenario)))
        key = None if need <= dp_own + 1e-9 else round(need, 9)
        groups.setdefault(key, []).append(e)
    out = []
    for key, group in groups.items():
        if key is None:
            out.append((ctrl, group, ""))
        else:
            out.append((make(name, design, ctrl.dt, dp_max=key), group,
                        f"wall limit dp_max = {kpa_to_psi(key):.3g} psi (the schedule asks for more than "
                        f"{kpa_to_psi(dp_own):.3g} psi)"))
    return out


def compare(names, entries, *, truth=None, design=None, n_seeds=1, budget=None, bounds=None, log=None,
            progress=None):
    """The comparison table: every controller ``names`` on every entry.

    Parameters
    ----------
    names : sequence of str
        Registry names.
    entries : list of SuiteScenario
    truth : Plant, optional
        Judged on (default ``Plant.default()``).
    design : Plant, optional
        Design head (default ``design_head(truth)``).
    n_seeds : int
        Noise seeds per scenario (worst over seeds reported).
    budget : dict name -> sequence of scenario names, optional
        Controllers restricted to these scenarios (the others get a note).
    bounds : dict, optional
        Output of :func:`time_optimal_bounds`, attached by :func:`attach_bounds` (``t_opt_s``
        and ``ratio_to_t_opt`` columns); ``None``: left empty, without notes (attach later).

    Returns
    -------
    table : pandas.DataFrame
        :data:`COLUMNS`, one row per (controller, scenario), in ``names`` x ``entries`` order.
    timing : pandas.DataFrame
    traces : dict (controller, scenario) -> (n, 4) ndarray, kPa
    controllers : dict name -> Controller
    """
    import pandas as pd

    from mimo_cmp.controllers.registry import design_head

    truth = Plant.default() if truth is None else truth
    design = design_head(truth) if design is None else design
    budget = {} if budget is None else budget
    controllers, failed = design_controllers(names, design, entries[0].scenario.dt, log=progress)
    rows, timing, traces = [], [], {}
    for k, name in enumerate(names, 1):
        allowed = budget.get(name)
        run_entries = [e for e in entries if allowed is None or e.name in allowed]
        by_name = {}
        if name in controllers and run_entries:
            t = time.perf_counter()
            for ctrl, group, note in wall_limit_variants(name, controllers[name], run_entries, design):
                r, tm, tr = run_controller(name, ctrl, group, truth, n_seeds=n_seeds)
                if note:
                    for row in r:
                        row["note"] = "; ".join(x for x in (note, row["note"]) if x)
                by_name.update(zip([e.name for e in group], r))
                timing += tm
                traces.update({(name, s): p for s, p in tr.items()})
            if log is not None:
                log(f"  {name}: {len(run_entries)} scenario(s) in {time.perf_counter() - t:.1f} s")
        for e in entries:
            if e.name in by_name:
                row = by_name[e.name]
            else:
                reason = failed.get(name) or (
                    f"not run in the default mode (budget: {name} solves an expensive problem per step and run; "
                    f"runs {len(allowed or ())} of the scenarios); run with --full")
                row = {**{c: math.nan for c in _METRIC_COLUMNS}, "n_fallback": -1, "n_not_ok": -1,
                       "n_seeds": 0, "note": reason}
            rows.append({"controller": name, "scenario": e.name, "group": e.group,
                         "primary_metric": PRIMARY[e.kind], "rank": math.nan, **row})
    table = pd.DataFrame(rows)[COLUMNS]
    if bounds is not None:
        attach_bounds(table, entries, bounds)
    rank_table(table)
    return table, pd.DataFrame(timing), traces, controllers


def attach_bounds(table, entries, bounds):
    """Fill ``t_opt_s`` and ``ratio_to_t_opt`` (in place) from :func:`time_optimal_bounds`; notes say why not.

    The ratio is the controller's response time on the true pressures (max over zones)
    over the bound; it is given only for a bound with status ``"optimal"`` verified on the
    exact model.
    """
    kinds = {e.name: e for e in entries}
    for i, row in table.iterrows():
        e = kinds[row["scenario"]]
        if math.isnan(row["iae_psi_s"]):  # did not run: its note says why
            continue
        note = row["note"] if isinstance(row["note"], str) else ""
        add = None
        if not e.is_step:
            add = "no time-optimal bound (not a single step from equilibrium)"
        elif e.name not in bounds:
            add = "time-optimal bound not computed (--no-bounds)"
        else:
            b = bounds[e.name]
            table.at[i, "t_opt_s"] = b["t_opt_s"]
            if b["status"] == "optimal" and b["verified"] and np.isfinite(b["t_opt_s"]):
                ratio = row["response_time_true_s"] / b["t_opt_s"]
                table.at[i, "ratio_to_t_opt"] = ratio
                if ratio < 1.0:  # cannot happen with a right bound: flag it loudly, never hide it
                    add = "WARNING: faster than the time-optimal bound: the bound is wrong, check it"
            else:
                add = f"time-optimal bound {b['status']}: no ratio"
        if add is not None and add not in note:
            table.at[i, "note"] = "; ".join(filter(None, [note, add]))
    return table


# --- plots --------------------------------------------------------------------------------------------------------

def plot_responses(entries, traces, names, *, ncol=4):
    """Grid of the focus zone's true pressure (psi) per scenario, every controller, set pressure dashed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    nrow = int(math.ceil(len(entries) / ncol))
    fig, axes = plt.subplots(nrow, ncol, figsize=(4.2 * ncol, 2.7 * nrow), squeeze=False)
    cmap = plt.get_cmap("tab20")
    colors = {n: cmap(i % 20) for i, n in enumerate(names)}
    for ax, e in zip(axes.ravel(), entries):
        z = e.focus_zone - 1
        t = e.scenario.time()
        for n in names:
            p = traces.get((n, e.name))
            if p is not None:
                ax.plot(t, kpa_to_psi(p[:, z]), lw=0.9, color=colors[n], label=n)
        ax.plot(t, kpa_to_psi(e.scenario.reference()[:, z]), "k--", lw=0.8)
        if e.t_event is not None:
            ax.axvline(e.t_event, color="0.4", lw=0.6, ls=":")
        ax.set_title(f"{e.name} (zone {e.focus_zone})", fontsize="small")
        ax.grid(alpha=0.3)
        ax.tick_params(labelsize="x-small")
    for ax in axes.ravel()[len(entries):]:
        ax.axis("off")
    for ax in axes[:, 0]:
        ax.set_ylabel("pressure [psi]", fontsize="small")
    for ax in axes[-1]:
        ax.set_xlabel("t [s]", fontsize="small")
    h, lab = axes.ravel()[0].get_legend_handles_labels()
    fig.legend(h, lab, loc="lower center", ncol=min(len(names), 6), fontsize="small", bbox_to_anchor=(0.5, -0.02))
    fig.suptitle("True pressure of each scenario's focus zone (dashed: set pressure; dotted: event)")
    fig.tight_layout(rect=(0, 0.04, 1, 0.98))
    return fig


def plot_heatmap(table):
    """Controllers x scenarios: primary metric over the scenario's best (log colour); n/a grey, inf black."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import LogNorm

    ctrl = list(dict.fromkeys(table["controller"]))
    scen = list(dict.fromkeys(table["scenario"]))
    M = np.full((len(ctrl), len(scen)), np.nan)
    for r in table.itertuples(index=False):
        v = getattr(r, r.primary_metric)
        M[ctrl.index(r.controller), scen.index(r.scenario)] = v
    fin_m = np.where(np.isfinite(M), M, np.inf)
    best = np.min(fin_m, axis=0)
    best = np.where(np.isfinite(best), best, np.nan)
    with np.errstate(invalid="ignore", divide="ignore"):
        R = M / best[None, :]
    fin = np.isfinite(R)
    vmax = max(2.0, float(np.nanmax(R[fin]))) if fin.any() else 2.0
    fig, ax = plt.subplots(figsize=(0.55 * len(scen) + 3.0, 0.38 * len(ctrl) + 2.2))
    ax.set_facecolor("0.85")
    im = ax.imshow(np.ma.masked_invalid(R), cmap="viridis_r", norm=LogNorm(vmin=1.0, vmax=vmax), aspect="auto")
    for i in range(len(ctrl)):
        for j in range(len(scen)):
            if np.isinf(M[i, j]):
                ax.add_patch(plt.Rectangle((j - 0.5, i - 0.5), 1, 1, color="black"))
                ax.text(j, i, "inf", ha="center", va="center", color="white", fontsize=6)
            elif np.isnan(M[i, j]):
                ax.text(j, i, "n/a", ha="center", va="center", color="0.3", fontsize=6)
            else:
                ax.text(j, i, f"{R[i, j]:.2g}", ha="center", va="center", fontsize=6,
                        color="white" if R[i, j] > vmax ** 0.5 else "black")
    ax.set_xticks(range(len(scen)), scen, rotation=60, ha="right", fontsize="x-small")
    ax.set_yticks(range(len(ctrl)), ctrl, fontsize="x-small")
    fig.colorbar(im, ax=ax, label="primary metric / best of the scenario")
    ax.set_title("Primary metric (response time, or IAE for recipe and events) relative to the best controller",
                 fontsize="small")
    fig.tight_layout()
    return fig


# --- the report ---------------------------------------------------------------------------------------------------

def pivot(table, column, scenarios=None):
    """``column`` as a controllers x scenarios table (rows in table order; missing: nan)."""
    sub = table if scenarios is None else table[table["scenario"].isin(scenarios)]
    out = sub.pivot(index="controller", columns="scenario", values=column)
    out = out.reindex(index=list(dict.fromkeys(sub["controller"])), columns=list(dict.fromkeys(sub["scenario"])))
    return out.reset_index()


def report_markdown(ctx, table, summary, win, bounds_df=None, robust=None) -> str:
    """The Markdown report of a run (copied to ``docs/results.md`` from the default run)."""
    from mimo_cmp.reporting import git_commit, markdown_table
    from mimo_cmp import __version__

    steps = table.loc[~table["ratio_to_t_opt"].isna(), "scenario"].unique().tolist()
    parts = [
        "# Controller comparison: results",
        "",
        f"Generated by `{' '.join(ctx.argv)}` (mimo_cmp {__version__}, commit {git_commit()}, seed {ctx.seed}, "
        f"{'quick' if ctx.quick else 'default'} mode). Scenario and metric definitions: "
        "[scenarios.md](scenarios.md). Full table: `comparison.csv` (one row per controller and scenario, with "
        "notes); compute times: `timing.csv` (not reproducible, not below).",
        "",
        "## Ranking",
        "",
        "Mean rank over the scenarios each controller ran, on the primary metric (response time on steps, IAE on "
        "the recipe, IAE of the event's effect on disturbances and faults); lower is better.",
        "",
        markdown_table(summary),
        "## Per-scenario winners",
        "",
        markdown_table(win),
        "## Primary metric (controllers x scenarios)",
        "",
        "Response time (s) on step scenarios, IAE (psi s) on the recipe, event IAE (psi s) on disturbances and "
        "faults; `nan`: not run (see the notes of `comparison.csv`), `inf`: never settled.",
        "",
    ]
    prim = table.copy()
    prim["primary"] = [getattr(r, r.primary_metric) for r in prim.itertuples()]
    parts += [markdown_table(pivot(prim, "primary"), floatfmt="{:.3g}")]
    if steps:
        parts += ["## Response time over the time-optimal bound", "",
                  "`response_time_true_s / t_opt_s` on the step scenarios (>= 1 by construction of the bound).", "",
                  markdown_table(pivot(table, "ratio_to_t_opt", steps), floatfmt="{:.3g}")]
    if bounds_df is not None:
        parts += ["## Time-optimal bounds", "", markdown_table(bounds_df)]
    parts += ["## Wall differential pressure: peak excess over the allowance (psi)", "",
              markdown_table(pivot(table, "dp_excess_peak_psi"), floatfmt="{:.3g}"),
              "## Disturbances and faults: peak deviation from the event-free run (psi)", "",
              markdown_table(pivot(table, "event_peak_dev_psi",
                                   table.loc[~table["event_peak_dev_psi"].isna(), "scenario"].unique()),
                             floatfmt="{:.3g}")]
    if robust is not None:
        parts += ["## Robustness (Monte Carlo, mimo_cmp.robustness)", "", markdown_table(robust)]
    parts += ["Figures: `responses.png`, `heatmap.png`, `robustness.png`.", ""]
    return "\n".join(parts)


# --- the study ----------------------------------------------------------------------------------------------------

def add_arguments(parser):
    parser.add_argument("--full", action="store_true",
                        help="every Table 1 set pressure, every controller on every scenario, 3 noise seeds, "
                             "1000 Monte Carlo plants")
    parser.add_argument("--params", default=None, metavar="TOML",
                        help="the true head (parameter TOML file, Plant.from_toml); default the calibrated "
                             "default head. Controllers are designed on its design_head, the Monte Carlo is "
                             "centred on it")
    parser.add_argument("--controllers", nargs="+", default=None, metavar="NAME",
                        help="registry names to compare (default: the whole registry)")
    from mimo_cmp.cli import positive_int

    parser.add_argument("--n-seeds", type=positive_int, default=None,
                        help="noise seeds per scenario (default 1, --full 3)")
    parser.add_argument("--n-plants", type=positive_int, default=None,
                        help="Monte Carlo plants (default 200, --full 1000, --quick 8)")
    parser.add_argument("--robust-controllers", nargs="+", default=None, metavar="NAME",
                        help=f"controllers of the Monte Carlo (default {' '.join(ROBUST_DEFAULT)})")
    parser.add_argument("--no-robustness", action="store_true", help="skip the Monte Carlo")
    parser.add_argument("--no-bounds", action="store_true", help="skip the time-optimal bounds")
    parser.add_argument("--recompute-bounds", action="store_true", help="ignore time_optimal_cache.json")
    parser.add_argument("--n-jobs", type=int, default=-1, help="joblib workers (bounds, Monte Carlo); default all")


def _robustness(ctx, names, n_plants, n_jobs, design_plant, nominal=None):
    """The Monte Carlo of :mod:`mimo_cmp.robustness` (guarded: the module is written by another task)."""
    try:
        from mimo_cmp import robustness
    except ImportError as exc:
        msg = f"robustness skipped: mimo_cmp.robustness is not available ({exc})"
        ctx.log(msg)
        ctx.record(robustness={"skipped": msg})
        return None
    t = time.perf_counter()
    try:
        df = robustness.run(list(names), None, n_plants, seed=ctx.seed, backend="joblib", n_jobs=n_jobs,
                            design_plant=design_plant, nominal=nominal)
        summ = robustness.summary(df)
    except Exception as exc:
        msg = f"robustness failed: {type(exc).__name__}: {exc}"
        ctx.log(msg)
        ctx.record(robustness={"failed": msg})
        return None
    attrs = {k: v for k, v in df.attrs.items() if k != "wall_time_s"}
    ctx.record(robustness={"controllers": list(names), "n_plants": n_plants, "seed": ctx.seed, "backend": "joblib",
                           "design_plant": "design_head(truth)",
                           "nominal": "the truth (--params or Plant.default())", "attrs": attrs,
                           "wall_s_not_reproducible": round(time.perf_counter() - t, 1)})
    csv = ctx.out_dir / "robustness_runs.csv"
    df.to_csv(csv, index=False, float_format="%.10g")
    ctx.files.append(csv.name)
    ctx.write_table("robustness_summary", summ, title=f"Monte Carlo over {n_plants} perturbed plants "
                    "(mimo_cmp.robustness)")
    try:
        robustness.plot(df, ctx.out_dir / "robustness.png")
        ctx.files.append("robustness.png")
    except Exception as exc:  # the tables stand without the figure
        ctx.log(f"robustness plot failed: {type(exc).__name__}: {exc}")
    return summ


def run(ctx, args):
    from mimo_cmp.controllers.registry import DESIGN_HEAD_ERRORS, REGISTRY, design_head

    full = bool(getattr(args, "full", False))
    quick = ctx.quick and not full
    params = getattr(args, "params", None)
    truth = Plant.default() if params is None else Plant.from_toml(params)
    dh = design_head(truth)
    names = list(getattr(args, "controllers", None) or REGISTRY)
    unknown = [n for n in names if n not in REGISTRY]
    if unknown:
        raise SystemExit(f"comparison: unknown controller(s) {unknown}; registered: {', '.join(REGISTRY)}")
    n_seeds = getattr(args, "n_seeds", None) or (3 if full else 1)
    entries = suite_mod.suite(seed=ctx.seed, full=full, quick=quick)
    budget = {} if full else {n: s for n, s in DEFAULT_BUDGET.items() if n in names}
    n_jobs = getattr(args, "n_jobs", -1)

    # the bounds (CasADi/IPOPT, the slowest part) run in worker processes while the controllers are designed
    # and simulated here; they are attached to the table afterwards
    bounds, future, pool = {}, None, None
    if not getattr(args, "no_bounds", False):
        from concurrent.futures import ThreadPoolExecutor

        pool = ThreadPoolExecutor(max_workers=1)
        future = pool.submit(time_optimal_bounds, entries, truth.head,
                             cache_path=ctx.out_dir / "time_optimal_cache.json",
                             n_jobs=2 if n_jobs in (-1, None) else max(1, n_jobs),
                             recompute=getattr(args, "recompute_bounds", False), log=ctx.log)
    table, timing, traces, controllers = compare(names, entries, truth=truth, design=dh, n_seeds=n_seeds,
                                                 budget=budget, log=ctx.log, progress=ctx.progress)
    if future is not None:
        ctx.log("  waiting for the time-optimal bounds ...")
        bounds = future.result()
        pool.shutdown()
        ctx.files.append("time_optimal_cache.json")
    attach_bounds(table, entries, bounds)
    ctx.record(params_file=None if params is None else str(params), truth=truth.to_dict(), design_head_errors=DESIGN_HEAD_ERRORS, full=full, n_seeds=n_seeds,
               scenarios=[e.to_dict() for e in entries], budget={k: list(v) for k, v in budget.items()},
               primary_metric=PRIMARY, bound_settings=BOUND_SETTINGS,
               time_optimal_bounds={k: {kk: vv for kk, vv in v.items() if kk not in ("wall_s", "cached")}
                                    for k, v in bounds.items()},
               controllers={n: {"class": type(c).__name__, **c.hyperparameters()} for n, c in controllers.items()},
               metric_definitions=metrics.__doc__, dp_max_psi=metrics.DEFAULT_DP_MAX_PSI,
               p_max_psi=metrics.DEFAULT_P_MAX_PSI)
    for r in table[table["note"].str.contains("WARNING", na=False)].itertuples():
        ctx.log(f"WARNING: {r.controller} on {r.scenario}: {r.note}")
    ctx.write_table("comparison", table, title="Every controller on every scenario (psi, s, %, V; notes explain "
                    "missing values)", echo=False)
    bt = None
    if bounds:
        import pandas as pd

        bt = pd.DataFrame([{"scenario": k, **{kk: v[kk] for kk in ("t_opt_s", "status", "verified", "n_star",
                                                                     "mass_bound_s")}} for k, v in bounds.items()])
        ctx.write_table("time_optimal_bounds", bt, title="Time-optimal response the valves allow (truth's head)",
                        echo=False)
    win = winners(table)
    ctx.write_table("winners", win, title="Per-scenario winner on the primary metric", echo=ctx.verbose)
    summary = ranking_summary(table)
    ctx.write_table("ranking", summary, title="Ranking: mean rank over scenarios on the primary metric "
                    "(response time on steps, IAE on recipe and events); lower is better")
    tcsv = ctx.out_dir / "timing.csv"
    timing.to_csv(tcsv, index=False, float_format="%.6g")
    ctx.files.append(tcsv.name)
    ctx.save_figure(plot_responses(entries, traces, names), "responses")
    ctx.save_figure(plot_heatmap(table), "heatmap")

    robust_summary = None
    if not getattr(args, "no_robustness", False):
        n_plants = getattr(args, "n_plants", None) or (1000 if full else 8 if quick else 200)
        robust = [n for n in (getattr(args, "robust_controllers", None) or ROBUST_DEFAULT) if n in REGISTRY]
        if quick and not getattr(args, "robust_controllers", None):
            robust = [n for n in robust if n in names][:2]
        if robust:
            robust_summary = _robustness(ctx, robust, n_plants, n_jobs, dh, nominal=truth)
    ctx.write_text("results.md", report_markdown(ctx, table, summary, win, bt, robust_summary))
