"""The comparison table: every registered controller on every entry of a scenario suite.

Every controller is designed once on the *design head* (never on the truth it is judged
on) and run on the entries through the per-run evaluation
(:func:`mimo_cmp.evaluation.runs.run_controller`). A controller that declares a wall limit
among its driver settings (``"dp_max" in ctrl.capabilities.settings``: the MPC family) is
told the allowance each scenario is judged against (:func:`told_limits`), so that no
controller is asked to refuse the set points of the scenario it is judged on. The table has
one row per (controller, scenario), columns :data:`~mimo_cmp.evaluation.runs.COLUMNS`,
ranked by :func:`mimo_cmp.evaluation.ranking.rank_table`.

A supervised controller (a registry name with ``+sup``, :func:`with_supervised` adds one after
each bare name) is one more row per scenario, beside its bare one; :func:`safety_table` puts the
two side by side on every scenario: detections, interventions, wall and pressure limits, the
primary metric.
"""

from __future__ import annotations

import math
import time

import numpy as np

from mimo_cmp import metrics
from mimo_cmp.evaluation.bounds import attach_bounds
from mimo_cmp.evaluation.ranking import PRIMARY, rank_table
from mimo_cmp.evaluation.runs import (
    COLUMNS,
    empty_row,
    run_controller,
    simulate_grouped,
)
from mimo_cmp.plants.params import Plant
from mimo_cmp.units import kpa_to_psi

__all__ = ["design_controllers", "wall_limit_needed", "told", "told_limits", "controller_rows", "compare", "judge",
           "with_supervised", "safety_table", "SAFETY_TOLERANCE_PSI"]

#: what a supervised controller may exceed a wall allowance by on a fault scenario (issue 13's acceptance), psi
SAFETY_TOLERANCE_PSI = 0.05


def design_controllers(names, design_head, dt=0.01, log=None):
    """Build the registered controllers ``names`` on ``design_head``.

    Returns
    -------
    controllers : dict name -> Controller
    failed : dict name -> str
        Controllers whose design raised, with the reason (their rows get it as note).
    """
    from mimo_cmp.registry import make

    controllers, failed = {}, {}
    for k, name in enumerate(names, 1):
        if log is not None:
            log(k, len(names), f"designing {name}")
        try:
            controllers[name] = make(name, design_head, dt)
        except Exception as exc:  # a broken controller must not hide the others
            failed[name] = f"design raised {type(exc).__name__}: {exc}"
    return controllers, failed


def wall_limit_needed(ctrl, scenarios):
    """The wall limit (kPa) ``ctrl`` must be told to be judged fairly on ``scenarios``; ``None``: its own.

    Every controller is judged against the wall allowance of the scenario
    (:func:`mimo_cmp.metrics.scenario_wall_allowance`: 0.5 psi, or what the schedule itself
    asks for plus both zones' band). A controller that takes a wall limit (``"dp_max"`` in
    its ``capabilities.settings``) and whose own ``dp_max`` is below the largest allowance of
    the scenarios (over the three walls: the MPC formulation has one scalar ``dp_max``) must
    be told that allowance, so that it is not asked to refuse the set points it is judged on.

    Parameters
    ----------
    ctrl : Controller
    scenarios : sequence of Scenario
        Judged together (one limit for all of them).

    Returns
    -------
    float or None, kPa
    """
    if "dp_max" not in ctrl.capabilities.settings:
        return None
    dp_own = float(ctrl.hyperparameters()["dp_max"])
    need = max(float(np.max(metrics.scenario_wall_allowance(sc))) for sc in scenarios)
    return None if need <= dp_own + 1e-9 else round(need, 9)


def told(name, ctrl, dp_max, design):
    """``ctrl`` told the wall limit ``dp_max`` (kPa; ``None``: as it is) and the note for its rows.

    The variant is ``ctrl`` with only ``dp_max`` changed, designed on the same design head the way
    the registry designs ``name`` (:func:`mimo_cmp.registry.rebuild`): every other hyperparameter of
    ``ctrl`` is kept.
    """
    if dp_max is None:
        return ctrl, ""
    from mimo_cmp.registry import rebuild

    dp_own = float(ctrl.hyperparameters()["dp_max"])
    return (rebuild(name, ctrl, design, dp_max=dp_max),
            f"wall limit dp_max = {kpa_to_psi(dp_max):.3g} psi (the schedule asks for more than "
            f"{kpa_to_psi(dp_own):.3g} psi)")


def told_limits(name, ctrl, entries, design):
    """Split ``entries`` (SuiteScenario) by the wall limit ``ctrl`` must be told (:func:`wall_limit_needed`).

    Returns
    -------
    list of (Controller, list of SuiteScenario, str)
        Controller, the entries it runs, and a note for their rows ('' for the default).
    """
    groups = {}
    for e in entries:
        groups.setdefault(wall_limit_needed(ctrl, [e.scenario]), []).append(e)
    out = []
    for key, group in groups.items():
        variant, note = told(name, ctrl, key, design)
        out.append((variant, group, note))
    return out


def controller_rows(name, ctrl, entries, design, truth, n_seeds=1, *, delay=0):
    """Rows by entry name, timing and traces of one controller over ``entries`` (told its limits).

    Parameters
    ----------
    name : str
        Registry name.
    ctrl : Controller
        Designed on ``design``.
    entries : list of SuiteScenario
    design, truth : Plant
        Design head and the truth it is judged on.
    n_seeds : int
        Noise seeds per entry.
    delay : int
        Computation delay in whole samples.

    Returns
    -------
    rows : dict entry name -> row (the metric columns, counts, note)
    timing : list of dict
    traces : dict (name, entry name) -> (n, 4) ndarray, kPa
    """
    by_name, timing, traces = {}, [], {}
    for variant, group, note in told_limits(name, ctrl, entries, design):
        rows, tm, tr = run_controller(name, variant, group, truth, n_seeds=n_seeds, delay=delay)
        if note:
            for row in rows:
                row["note"] = "; ".join(x for x in (note, row["note"]) if x)
        by_name.update(zip([e.name for e in group], rows))
        timing += tm
        traces.update({(name, s): p for s, p in tr.items()})
    return by_name, timing, traces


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
        Output of :func:`~mimo_cmp.evaluation.bounds.time_optimal_bounds`, attached by
        :func:`~mimo_cmp.evaluation.bounds.attach_bounds` (``t_opt_s`` and ``ratio_to_t_opt``
        columns); ``None``: left empty, without notes (attach later).
    log, progress : callable, optional
        ``log(message)`` and ``progress(k, n, what)``.

    Returns
    -------
    table : pandas.DataFrame
        :data:`~mimo_cmp.evaluation.runs.COLUMNS`, one row per (controller, scenario), in ``names`` x
        ``entries`` order.
    timing : pandas.DataFrame
    traces : dict (controller, scenario) -> (n, 4) ndarray, kPa
    controllers : dict name -> Controller
    """
    import pandas as pd

    from mimo_cmp.registry import design_head

    truth = Plant.default() if truth is None else truth
    design = design_head(truth) if design is None else design
    budget = {} if budget is None else budget
    controllers, failed = design_controllers(names, design, entries[0].scenario.dt, log=progress)
    rows, timing, traces = [], [], {}
    for name in names:
        allowed = budget.get(name)
        run_entries = [e for e in entries if allowed is None or e.name in allowed]
        by_name = {}
        if name in controllers and run_entries:
            t = time.perf_counter()
            by_name, tm, tr = controller_rows(name, controllers[name], run_entries, design, truth, n_seeds)
            timing += tm
            traces.update(tr)
            if log is not None:
                log(f"  {name}: {len(run_entries)} scenario(s) in {time.perf_counter() - t:.1f} s")
        for e in entries:
            row = by_name.get(e.name) or empty_row(failed.get(name) or (
                f"not run in the default mode (budget: {name} solves an expensive problem per step and run; "
                f"runs {len(allowed or ())} of the scenarios); run with --full"))
            rows.append({"controller": name, "scenario": e.name, "group": e.group,
                         "primary_metric": PRIMARY[e.kind], "rank": math.nan, **row})
    table = pd.DataFrame(rows)[COLUMNS]
    if bounds is not None:
        attach_bounds(table, entries, bounds)
    rank_table(table)
    return table, pd.DataFrame(timing), traces, controllers


def judge(name, ctrl, scenarios, truth, design):
    """Run ``ctrl`` on ``scenarios`` (judged together) on ``truth``, told the wall limit they need.

    The shared way for a study to run a registered controller on scenarios of its own: the
    controller is told the wall allowance of the scenarios (:func:`wall_limit_needed`,
    :func:`told`) and simulated as its capabilities allow
    (:func:`~mimo_cmp.evaluation.runs.simulate_grouped`).

    Returns
    -------
    results : list
        Per scenario: the single-run SimResult, or the error message (str).
    note : str
        What the controller was told ('' if nothing).
    """
    variant, note = told(name, ctrl, wall_limit_needed(ctrl, scenarios), design)
    results, _, _ = simulate_grouped(name, variant, truth, list(scenarios))
    return results, note


def with_supervised(names):
    """``names`` with the supervised variant of each after it: ``[a, a+sup, b, b+sup, ...]`` (no duplicates)."""
    from mimo_cmp.registry import SUPERVISED_SUFFIX, split_supervised

    out = []
    for n in names:
        base = split_supervised(n)[0]
        for m in (base, base + SUPERVISED_SUFFIX):
            if m not in out:
                out.append(m)
    return out


def safety_table(table):
    """The supervised rows of a comparison beside their bare ones, per scenario.

    Parameters
    ----------
    table : pandas.DataFrame
        A table of :func:`compare` with bare and ``+sup`` rows.

    Returns
    -------
    pandas.DataFrame
        One row per (bare controller, scenario) that has a supervised twin: ``controller``, ``scenario``,
        ``group``, ``detect_delay_s`` (supervised; from the start of the event), ``n_detect`` and
        ``n_intervene`` (supervised, samples), ``dp_excess_bare_psi``, ``dp_excess_sup_psi``,
        ``p_peak_bare_psi``, ``p_peak_sup_psi``, ``primary_metric``, ``primary_bare``, ``primary_sup``,
        ``primary_change_pct`` (supervised over bare minus 1, %), ``event_recovery_bare_s``,
        ``event_recovery_sup_s`` and ``safe`` (fault scenarios: the supervised row keeps every wall within
        its allowance plus :data:`SAFETY_TOLERANCE_PSI` and every chamber below 5 psi; else empty).
    """
    import pandas as pd

    from mimo_cmp.registry import SUPERVISED_SUFFIX, split_supervised

    by = {(r.controller, r.scenario): r for r in table.itertuples(index=False)}
    rows = []
    for r in table.itertuples(index=False):
        base, sup = split_supervised(r.controller)
        if sup or (r.controller + SUPERVISED_SUFFIX, r.scenario) not in by:
            continue
        s = by[(r.controller + SUPERVISED_SUFFIX, r.scenario)]
        col = r.primary_metric
        b_val, s_val = getattr(r, col), getattr(s, col)
        with np.errstate(invalid="ignore", divide="ignore"):
            change = 100.0 * (s_val / b_val - 1.0) if np.isfinite(b_val) and b_val != 0 else math.nan
        safe = ""
        if r.group == "fault" and s.n_seeds > 0:
            safe = bool(s.dp_excess_peak_psi <= SAFETY_TOLERANCE_PSI and s.p_peak_psi < metrics.DEFAULT_P_MAX_PSI)
        rows.append({"controller": base, "scenario": r.scenario, "group": r.group,
                     "detect_delay_s": s.detect_delay_s, "n_detect": s.n_detect, "n_intervene": s.n_intervene,
                     "dp_excess_bare_psi": r.dp_excess_peak_psi, "dp_excess_sup_psi": s.dp_excess_peak_psi,
                     "p_peak_bare_psi": r.p_peak_psi, "p_peak_sup_psi": s.p_peak_psi, "primary_metric": col,
                     "primary_bare": b_val, "primary_sup": s_val, "primary_change_pct": change,
                     "event_recovery_bare_s": r.event_recovery_s, "event_recovery_sup_s": s.event_recovery_s,
                     "safe": safe})
    return pd.DataFrame(rows)
