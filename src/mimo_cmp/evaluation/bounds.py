"""The physical limit of every step scenario: the time-optimal response the valves allow, cached.

For every step scenario (a single set-point step from equilibrium at t = 0) the
time-optimal response, :func:`mimo_cmp.analysis.time_optimal.time_optimal_response` on
the truth's head, is computed once (cached in a JSON file keyed by its inputs, the bound
settings and the package version) and each controller's response time (true pressures,
max over zones) is reported as a ratio to it (:func:`attach_bounds`).

The bounds of the default suite on the default head ship with the package
(:data:`SHIPPED_BOUNDS`, the same keys): a bound whose key is there is taken from it instead
of being solved again (about 3 minutes of IPOPT on two cores, a quarter of the main job). A key
is a hash of everything the solve depends on, so a shipped bound is used only for the inputs
it was computed from; any other head (``--params``), set point, setting or package version is
solved. ``tests/test_comparison.py`` solves one shipped bound afresh and checks that every
shipped key is still the one the default suite asks for.
"""

from __future__ import annotations

import hashlib
import json
import math
import time
from importlib import resources

import numpy as np

from mimo_cmp import metrics
from mimo_cmp.plants.head import SIM_SUBSTEPS

__all__ = ["BOUND_SETTINGS", "SHIPPED_BOUNDS", "shipped_bounds", "time_optimal_bounds", "attach_bounds"]

#: settings of the time-optimal bound (the function's defaults, recorded in the manifest and in the cache key: a
#: bound computed with other RK4 sub-steps is not reused)
BOUND_SETTINGS = {"band_psi": metrics.DEFAULT_BAND_PSI, "n_max": 150, "n_substeps": SIM_SUBSTEPS}


#: the package's reference file of bounds (default suite, default head), in the cache's format
SHIPPED_BOUNDS = "time_optimal_bounds.json"


def shipped_bounds() -> dict:
    """The bounds shipped with the package: ``{key: entry}`` as in the cache file (``{}`` if unreadable)."""
    try:
        text = resources.files("mimo_cmp.data").joinpath(SHIPPED_BOUNDS).read_text()
        return json.loads(text)
    except (OSError, ValueError):  # a broken install solves the bounds instead
        return {}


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


def time_optimal_bounds(entries, head, *, cache_path=None, n_jobs=2, recompute=False, use_shipped=True, log=None):
    """Time-optimal bound of every step entry, by name (cached per scenario in ``cache_path``).

    Parameters
    ----------
    entries : sequence of SuiteScenario
        Only the step entries (``is_step``) get a bound.
    head : HeadParams
        The truth's head.
    cache_path : pathlib.Path, optional
        JSON cache, read and updated (keys: :func:`_bound_key`).
    n_jobs : int
        Worker processes for the solves.
    recompute : bool
        Solve every bound again (ignore the cache and the shipped bounds).
    use_shipped : bool
        Take a bound whose key is in the package's reference file (:func:`shipped_bounds`).
    log : callable, optional

    Returns
    -------
    dict name -> dict
        ``t_opt_s`` (s, nan on failure), ``status``, ``verified``, ``n_star``, ``mass_bound_s``, ``cached``
        (not solved in this call) and ``source`` (``"solved"``, ``"cache"`` or ``"shipped"``).
    """
    steps = [e for e in entries if e.is_step]
    cache = {}
    if cache_path is not None and cache_path.is_file() and not recompute:
        try:
            cache = json.loads(cache_path.read_text())
        except (OSError, ValueError):
            cache = {}
    keys = {e.name: _bound_key(head, e.scenario.p0, e.scenario.setpoints[0]) for e in steps}
    source = {e.name: "cache" for e in steps if keys[e.name] in cache}
    if use_shipped and not recompute:
        shipped = shipped_bounds()
        for e in steps:
            if e.name not in source and keys[e.name] in shipped:
                cache[keys[e.name]] = {**shipped[keys[e.name]], "scenario": e.name}
                source[e.name] = "shipped"
        n_shipped = sum(v == "shipped" for v in source.values())
        if n_shipped and log is not None:
            log(f"  time-optimal bound of {n_shipped} step scenario(s) from the package's reference file "
                f"(same head, set points, settings and version; --recompute-bounds solves them)")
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
    if cache_path is not None and (todo or "shipped" in source.values()):
        cache_path.write_text(json.dumps(cache, indent=1, sort_keys=True, default=str) + "\n")
    for e in todo:
        source[e.name] = "solved"
    return {e.name: {**cache[keys[e.name]], "cached": e not in todo, "source": source[e.name]} for e in steps}


def attach_bounds(table, entries, bounds):
    """Fill ``t_opt_s`` and ``ratio_to_t_opt`` (in place) from :func:`time_optimal_bounds`; notes say why not.

    The ratio is the controller's response time on its readings (``response_time_s``, max over
    zones: what the paper and the controller judge) over the bound; it is given only for a bound
    with status ``"optimal"`` verified on the exact model. The true pressures' response time
    (``response_time_true_s``) is not used: a calibrated sensor reads up to its zero error
    (0.19 kPa, about 0.028 psi) off the true pressure, so a loop that holds its reading exactly
    can leave the true pressure outside the 0.02 psi band for good (``inf``).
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
                ratio = row["response_time_s"] / b["t_opt_s"]
                table.at[i, "ratio_to_t_opt"] = ratio
                if ratio < 1.0:  # cannot happen with a right bound: flag it loudly, never hide it
                    add = "WARNING: faster than the time-optimal bound: the bound is wrong, check it"
            else:
                add = f"time-optimal bound {b['status']}: no ratio"
        if add is not None and add not in note:
            table.at[i, "note"] = "; ".join(filter(None, [note, add]))
    return table
