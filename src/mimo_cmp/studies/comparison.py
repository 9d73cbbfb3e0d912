"""The controller comparison (issue 6): every registered controller on every scenario of the suite.

What is compared
----------------
Every controller of :data:`mimo_cmp.registry.REGISTRY` (read when the
study runs, so controllers registered later are included) is designed once on the
*design head* :func:`~mimo_cmp.registry.design_head` of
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
by its inputs; the default suite's bounds on the default head ship with the package,
:data:`mimo_cmp.evaluation.bounds.SHIPPED_BOUNDS`) and each controller's response time
(true pressures, max over zones) is reported as a ratio to it.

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
The main job is kept short (under 10 minutes on two cores: 9.6 min measured). In the
default mode a controller listed in :data:`DEFAULT_BUDGET_GROUPS` runs only the scenario groups
given there, the other cells carrying the note ``not run in the default mode (budget) ...``:
the converged NMPC (the accuracy reference, ~33 ms per step) and the two duplicate QP backends
(cvxpy, and OSQP for the re-linearised MPC: the same QP as DAQP, first moves within 1e-3 V) run
the four single-chamber steps; the supervised variants of the looped controllers (one run per
scenario; the supervisor adds about 2.5 ms per sample and run) run the fault scenarios.
``--full`` runs every controller on every scenario and adds every Table 1 set pressure, 3 noise seeds and 1000 Monte Carlo plants.

This module holds the study's arguments and orchestration; the numbers come from
:mod:`mimo_cmp.evaluation` (per-run evaluation, table, ranking, bounds, Monte Carlo,
plots) and the Markdown from :mod:`mimo_cmp.studies.reports`.
"""

from __future__ import annotations

import time

from mimo_cmp import metrics
from mimo_cmp import scenarios as suite_mod
from mimo_cmp.evaluation import montecarlo
from mimo_cmp.evaluation.bounds import (
    BOUND_SETTINGS,
    attach_bounds,
    time_optimal_bounds,
)
from mimo_cmp.evaluation.plots import plot_heatmap, plot_responses, plot_robustness
from mimo_cmp.evaluation.ranking import PRIMARY, ranking_summary, winners
from mimo_cmp.evaluation.realtime import (BUDGET_FRACTION, best_realtime, latency_rows, realtime_table, timing_entries,
                                         verdict_by_speed)
from mimo_cmp.evaluation.table import compare, safety_table, with_supervised
from mimo_cmp.plants.params import Plant
from mimo_cmp.studies.options import n_jobs, plant_file, positive_int, registered_controllers
from mimo_cmp.studies.reports import comparison_markdown
from mimo_cmp.validation import InputValueError

DESCRIPTION = ("Controller comparison: every registered controller on the scenario suite (steps, profiles, recipe, "
               "disturbances, faults), time-optimal bound, ranking, Monte Carlo robustness")

_STEP_GROUPS = ("single", "uniform", "profile")
#: controller (registry name) -> the scenario groups it runs in the default mode (``--full``: all), for
#: controllers too slow to run them all in a short main job (per step on this 2-core machine:
#: the converged NMPC ~33 ms, cvxpy ~17 ms, the re-linearised MPC on OSQP ~6 ms; the supervisor ~2.5 ms per
#: sample and run of a looped controller). ``compare(budget=...)`` takes scenario names.
DEFAULT_BUDGET_GROUPS: dict = {
    "nmpc": ("single",),
    "mpc_cvxpy": ("single",),
    "mpc_ltv_osqp": ("single",),
    "nmpc+sup": (), "mpc_cvxpy+sup": (), "mpc_ltv_osqp+sup": (),
    **{n + "+sup": ("fault",) for n in ("mpc_osqp", "mpc_daqp", "mpc_casadi", "nmpc_rti", "mpc_ltv_daqp",
                                        "lqi_scheduled", "dynamic_ideal_scheduled")},
}


def default_budget(names, entries, *, supervised_all=False):
    """The default mode's budget of ``names`` on ``entries``: name -> scenario names (:data:`DEFAULT_BUDGET_GROUPS`).

    ``supervised_all``: no budget for the supervised (``+sup``) rows, which then run on every scenario
    (the check that every supervised controller is silent on every nominal scenario and safe on every
    fault, in one command; the bare rows keep their budget).
    """
    return {n: [e.name for e in entries if e.group in groups]
            for n, groups in DEFAULT_BUDGET_GROUPS.items()
            if n in names and not (supervised_all and n.endswith("+sup"))}


#: controllers of the Monte Carlo in the default mode (the cheap, vectorised ones plus one MPC)
ROBUST_DEFAULT = ("pi_paper_t2", "pi_tuned", "static_decoupler", "dynamic_ideal", "svd", "lqi", "mpc_daqp")


def add_arguments(parser):
    parser.add_argument("--full", action="store_true",
                        help="every Table 1 set pressure, every controller on every scenario, 3 noise seeds, "
                             "1000 Monte Carlo plants")
    parser.add_argument("--params", type=plant_file, default=None, metavar="TOML",
                        help="the true head (parameter TOML file, Plant.from_toml); default the calibrated "
                             "default head. Controllers are designed on its design_head, the Monte Carlo is "
                             "centred on it")
    parser.add_argument("--controllers", nargs="+", default=None, metavar="NAME",
                        help="registry names to compare (default: the whole registry)")
    parser.add_argument("--n-seeds", type=positive_int, default=None,
                        help="noise seeds per scenario (default 1, --full 3)")
    parser.add_argument("--n-plants", type=positive_int, default=None,
                        help="Monte Carlo plants (default 200, --full 1000, --quick 8)")
    parser.add_argument("--robust-controllers", nargs="+", default=None, metavar="NAME",
                        help=f"controllers of the Monte Carlo (default {' '.join(ROBUST_DEFAULT)})")
    parser.add_argument("--no-supervised", action="store_true",
                        help="skip the supervised rows (every controller also runs wrapped in the safety supervisor)")
    parser.add_argument("--supervised-all", action="store_true",
                        help="run every supervised row on every scenario (the default budget leaves the looped "
                             "controllers' +sup rows to the faults); the bare rows keep their budget")
    parser.add_argument("--no-robustness", action="store_true", help="skip the Monte Carlo")
    parser.add_argument("--no-bounds", action="store_true", help="skip the time-optimal bounds")
    parser.add_argument("--recompute-bounds", action="store_true",
                        help="solve every bound again (ignore time_optimal_cache.json and the shipped bounds)")
    parser.add_argument("--n-jobs", type=n_jobs, default=-1, help="joblib workers (bounds, Monte Carlo); default all")
    parser.add_argument("--no-realtime", action="store_true",
                        help="skip the compute-time verdict (step times on one run) and the latency table")
    parser.add_argument("--latency-controllers", type=positive_int, default=3, metavar="K",
                        help="the K best real-time controllers get the one-sample-latency table (default 3)")


def check_arguments(args):
    """Before the run (the command line calls it): every controller name is registered.

    ``--controllers`` and ``--robust-controllers`` must name registered controllers (a
    misspelled name would otherwise drop it, or the whole Monte Carlo, silently);
    ``--robust-controllers`` with ``--no-robustness`` contradicts itself. ``--params`` is
    checked by its argparse type (the file must load).
    """
    registered_controllers("--controllers", getattr(args, "controllers", None))
    registered_controllers("--robust-controllers", getattr(args, "robust_controllers", None))
    if getattr(args, "no_robustness", False) and getattr(args, "robust_controllers", None):
        raise InputValueError("--robust-controllers and --no-robustness contradict each other: give one of them")
    if getattr(args, "no_supervised", False) and getattr(args, "supervised_all", False):
        raise InputValueError("--supervised-all and --no-supervised contradict each other: give one of them")


def _robustness_run(names, n_plants, seed, n_jobs, design_plant, nominal):
    """The Monte Carlo itself (:func:`mimo_cmp.evaluation.montecarlo.run`): ``(table, summary, wall s)``, or
    ``(message, None, wall s)`` if it failed.

    Pure (no output): it runs in a background thread while the controllers run, and
    :func:`_robustness_report` writes what it found once the comparison's own tables are out.
    """
    t = time.perf_counter()
    try:
        df = montecarlo.run(list(names), None, n_plants, seed=seed, backend="joblib", n_jobs=n_jobs,
                            design_plant=design_plant, nominal=nominal)
        summ = montecarlo.summary(df)  # a table the summary rejects is a failed Monte Carlo
    except Exception as exc:  # the comparison stands without the Monte Carlo; the manifest says why
        return f"robustness failed: {type(exc).__name__}: {exc}", None, time.perf_counter() - t
    return df, summ, time.perf_counter() - t


def _robustness_report(ctx, names, n_plants, outcome):
    """The Monte Carlo's tables, figure and manifest record from :func:`_robustness_run`'s outcome."""
    df, summ, wall = outcome
    if summ is None:
        ctx.log(df)
        ctx.record(robustness={"failed": df})
        return None
    attrs = {k: v for k, v in df.attrs.items() if k != "wall_time_s"}
    ctx.record(robustness={"controllers": list(names), "n_plants": n_plants, "seed": ctx.seed, "backend": "joblib",
                           "design_plant": "design_head(truth)",
                           "nominal": "the truth (--params or Plant.default())", "attrs": attrs,
                           "wall_s_not_reproducible": round(wall, 1)})
    csv = ctx.out_dir / "robustness_runs.csv"
    df.to_csv(csv, index=False, float_format="%.10g")
    ctx.files.append(csv.name)
    ctx.write_table("robustness_summary", summ, title=f"Monte Carlo over {n_plants} perturbed plants "
                    "(mimo_cmp.evaluation.montecarlo)")
    try:
        plot_robustness(df, ctx.out_dir / "robustness.png")
        ctx.files.append("robustness.png")
    except Exception as exc:  # the tables stand without the figure
        ctx.log(f"robustness plot failed: {type(exc).__name__}: {exc}")
    return summ


def _settings(ctx, args):
    """Truth, design head, controller names, seeds, suite, budget from the arguments (checked first)."""
    from mimo_cmp.registry import REGISTRY, design_head, known_names

    full = bool(getattr(args, "full", False))
    quick = ctx.quick and not full
    params = getattr(args, "params", None)
    truth = Plant.default() if params is None else Plant.from_toml(params)
    check_arguments(args)
    names = list(getattr(args, "controllers", None) or REGISTRY)
    names = names if getattr(args, "no_supervised", False) else with_supervised(names)  # bare and supervised rows
    entries = suite_mod.suite(seed=ctx.seed, full=full, quick=quick)
    return dict(full=full, quick=quick, params=params, truth=truth, dh=design_head(truth), names=names,
                n_seeds=getattr(args, "n_seeds", None) or (3 if full else 1), entries=entries,
                budget={} if full else default_budget(names, entries,
                                                      supervised_all=getattr(args, "supervised_all", False)),
                n_jobs=getattr(args, "n_jobs", -1))


def _start_bounds(ctx, args, st):
    """The bounds (CasADi/IPOPT, the slowest part) in a background thread with worker processes."""
    if getattr(args, "no_bounds", False):
        return None, None
    from concurrent.futures import ThreadPoolExecutor

    n_jobs = st["n_jobs"]
    pool = ThreadPoolExecutor(max_workers=1)
    future = pool.submit(time_optimal_bounds, st["entries"], st["truth"].head,
                         cache_path=ctx.out_dir / "time_optimal_cache.json",
                         n_jobs=2 if n_jobs in (-1, None) else max(1, n_jobs),
                         recompute=getattr(args, "recompute_bounds", False), log=ctx.log)
    return pool, future


def _record(ctx, st, bounds, controllers):
    from mimo_cmp.registry import DESIGN_HEAD_ERRORS

    ctx.record(params_file=None if st["params"] is None else str(st["params"]), truth=st["truth"].to_dict(),
               design_head_errors=DESIGN_HEAD_ERRORS, full=st["full"], n_seeds=st["n_seeds"],
               scenarios=[e.to_dict() for e in st["entries"]],
               budget={k: list(v) for k, v in st["budget"].items()},
               primary_metric=PRIMARY, bound_settings=BOUND_SETTINGS,
               time_optimal_bounds={k: {kk: vv for kk, vv in v.items() if kk not in ("wall_s", "cached")}
                                    for k, v in bounds.items()},
               controllers={n: c.describe() for n, c in controllers.items()},
               metric_definitions=metrics.__doc__, dp_max_psi=metrics.DEFAULT_DP_MAX_PSI,
               p_max_psi=metrics.DEFAULT_P_MAX_PSI)


def _write_tables(ctx, table, timing, bounds):
    """The main table, the bounds, the winners, the ranking and the timing; returns (summary, winners, bounds)."""
    import pandas as pd

    for r in table[table["note"].str.contains("WARNING", na=False)].itertuples():
        ctx.log(f"WARNING: {r.controller} on {r.scenario}: {r.note}")
    ctx.write_table("comparison", table, title="Every controller on every scenario (psi, s, %, V; notes explain "
                    "missing values)", echo=False)
    bt = None
    if bounds:
        bt = pd.DataFrame([{"scenario": k, **{kk: v.get(kk) for kk in ("t_opt_s", "status", "verified", "n_star",
                                                                         "mass_bound_s", "source")}}
                           for k, v in bounds.items()])
        ctx.write_table("time_optimal_bounds", bt, title="Time-optimal response the valves allow (truth's head)",
                        echo=False)
    win = winners(table)
    ctx.write_table("winners", win, title="Per-scenario winner on the primary metric", echo=ctx.verbose)
    summary = ranking_summary(table)
    ctx.write_table("ranking", summary, title="Ranking: mean rank over scenarios on the primary metric "
                    "(response time on steps, IAE on recipe and events); lower is better")
    safety = safety_table(table)
    if len(safety):
        ctx.write_table("safety", safety, title="Supervised beside bare, per scenario (docs/safety.md)", echo=False)
    tcsv = ctx.out_dir / "timing.csv"
    timing.to_csv(tcsv, index=False, float_format="%.6g")
    ctx.files.append(tcsv.name)
    return summary, win, bt


def _start_monte_carlo(ctx, args, st):
    """The Monte Carlo in a background thread (its workers are processes), while the controllers run.

    Returns ``(pool, future, names, n_plants)``, or Nones when there is none to run. Its numbers do not
    depend on what runs beside it (seeded per plant); it is waited for before the compute-time verdict,
    which times the controllers on a machine without it.
    """
    from concurrent.futures import ThreadPoolExecutor

    from mimo_cmp.registry import REGISTRY

    if getattr(args, "no_robustness", False):
        return None, None, None, None
    n_plants = getattr(args, "n_plants", None) or (1000 if st["full"] else 8 if st["quick"] else 200)
    given = registered_controllers("--robust-controllers", getattr(args, "robust_controllers", None))
    robust = given or [n for n in ROBUST_DEFAULT if n in REGISTRY]
    if st["quick"] and not getattr(args, "robust_controllers", None):
        robust = [n for n in robust if n in st["names"]][:2]
    if not robust:
        return None, None, None, None
    ctx.log(f"  Monte Carlo over {n_plants} perturbed plants of {', '.join(robust)} (in the background) ...")
    pool = ThreadPoolExecutor(max_workers=1)
    future = pool.submit(_robustness_run, robust, n_plants, ctx.seed, st["n_jobs"], st["dh"], st["truth"])
    return pool, future, robust, n_plants


def _realtime(ctx, args, st, controllers, table, summary):
    """The compute-time verdict (``realtime.csv``) and the one-sample-latency table (``latency.csv``)."""
    if getattr(args, "no_realtime", False):
        return None, None, None
    entries = st["entries"]
    timing = timing_entries(entries)
    names = ", ".join(e.name for e in timing)
    ctx.log(f"  step times on runs of {names} (compute-time verdict) ...")
    # the bare controllers, and the supervisor's cost on the paper's PI (the supervisor adds about the same
    # per sample to any controller; every supervised run's own step times are in timing.csv)
    timed = {n: c for n, c in controllers.items() if not n.endswith("+sup") or n == "pi_paper_t2+sup"}
    rt = realtime_table(timed, st["truth"], st["dh"], [e.scenario for e in timing], log=ctx.log)
    ctx.write_table("realtime", rt, title=f"Per-step compute time of each controller, built fresh, on runs of {names}, "
                    f"us (machine dependent); real-time: p99 under {BUDGET_FRACTION:g} x dt on every run",
                    echo=ctx.verbose)
    best = best_realtime(summary, rt)
    best = None if best is None else {**best, "by_speed": verdict_by_speed(summary, rt).to_dict("records")}
    ctx.record(realtime={"scenarios": [e.name for e in timing], "budget_fraction_of_dt": BUDGET_FRACTION,
                         "best": best, "not_reproducible": "wall-clock times of this machine"})
    lat = None
    ranked_rt = [c for c in summary["controller"] if c in set(rt.loc[rt["real_time"], "controller"])]
    chosen = ranked_rt[:getattr(args, "latency_controllers", 3)]
    if chosen:
        ctx.log(f"  one sample of latency: {', '.join(chosen)} ...")
        steps = [e for e in entries if e.group in _STEP_GROUPS]  # what a sample of latency costs: the steps
        lat = latency_rows(chosen, controllers, steps, st["truth"], st["dh"], table, delay=1)
        ctx.write_table("latency", lat, title="One sample (10 ms) of computation delay: primary metric with and "
                        "without it, the best real-time controllers", echo=False)
    return rt, best, lat


def run(ctx, args):
    st = _settings(ctx, args)
    pool, future = _start_bounds(ctx, args, st)
    mc_pool, mc_future, mc_names, mc_plants = _start_monte_carlo(ctx, args, st)
    table, timing, traces, controllers = compare(st["names"], st["entries"], truth=st["truth"], design=st["dh"],
                                                 n_seeds=st["n_seeds"], budget=st["budget"], log=ctx.log,
                                                 progress=ctx.progress)
    bounds = {}
    if future is not None:
        ctx.log("  waiting for the time-optimal bounds ...")
        bounds = future.result()
        pool.shutdown()
        ctx.files.append("time_optimal_cache.json")
    attach_bounds(table, st["entries"], bounds)
    _record(ctx, st, bounds, controllers)
    summary, win, bt = _write_tables(ctx, table, timing, bounds)
    bare = [n for n in st["names"] if not n.endswith("+sup")]
    ctx.save_figure(plot_responses(st["entries"], traces, bare), "responses")
    if len(bare) < len(st["names"]):  # the supervised controllers on the fault scenarios
        ctx.save_figure(plot_responses([e for e in st["entries"] if e.group == "fault"], traces,
                                       [n for n in st["names"] if n.endswith("+sup")]), "responses_supervised")
    ctx.save_figure(plot_heatmap(table), "heatmap")
    mc_outcome = None
    if mc_future is not None:
        ctx.log("  waiting for the Monte Carlo ...")
        mc_outcome = mc_future.result()
        mc_pool.shutdown()
        if mc_outcome[1] is None:  # its numbers do not depend on where it runs: run it again, alone
            ctx.log(f"  {mc_outcome[0]} (in the background); running it again in the foreground ...")
            ctx.record(robustness_background_failure=mc_outcome[0])
            mc_outcome = _robustness_run(mc_names, mc_plants, ctx.seed, st["n_jobs"], st["dh"], st["truth"])
    rt, best, lat = _realtime(ctx, args, st, controllers, table, summary)
    robust_summary = None if mc_outcome is None else _robustness_report(ctx, mc_names, mc_plants, mc_outcome)
    ctx.write_text("results.md", comparison_markdown(ctx, table, summary, win, bt, robust_summary,
                                                     realtime=rt, best=best, latency=lat))
