"""Robustness: closed-loop Monte Carlo over plant uncertainty, for many controllers at once.

For a list of registered controllers (names of
:data:`mimo_cmp.controllers.registry.REGISTRY`, read when called, so
controllers registered later are included):

1. each controller is **designed once**, on the nominal design model
   (default ``Plant.default()``, the centre of the uncertainty set; any
   :class:`~mimo_cmp.plants.params.Plant` may be given as ``design_plant``).
   The designs run as parallel tasks; a designed controller that pickles is
   sent to the simulation workers as bytes (every task unpickles its own
   fresh copy, so threads of an in-process Dask cluster never share state);
   one that does not pickle is rebuilt by name in each simulation task
   (``make(name, design_plant)``, deterministic, flagged ``shipped="by name"``
   in :func:`designs`);
2. ``n_plants`` true heads are drawn by :func:`mimo_cmp.sweep.perturbed_heads`
   (uniform multiplicative factors, per element, within
   :data:`mimo_cmp.sweep.DEFAULT_RANGES`: resistance and volume (the time
   constants), valve gain (the static gain), wall displacement (the
   coupling), creep gain and creep time constant, each +-15 %), each with
   its own sensor-noise seed (:func:`mimo_cmp.sweep.plant_noise_seeds`).
   Every controller sees the same plants and the same noise (common random
   numbers), so controllers are compared plant by plant;
3. the closed loops run in chunks of ``batch_size`` plants, one batched
   :func:`~mimo_cmp.sim.simulator.simulate` call per (controller, chunk)
   task, through :func:`mimo_cmp.sweep.run_sweep` on one core
   (``"serial"``), all local cores (``"joblib"``) or a Dask cluster
   (``"dask"``). The chunks do not depend on the backend, so the numbers are
   identical on every backend.

Controllers whose ``step`` loops over the batch in Python (MPC, NMPC) cost
per plant; :data:`PLANT_CAPS` runs the slowest of them on the first plants
only (the same plants as the others, a prefix of the sequence), and
:func:`summary` says so in its ``note`` column.

The specification is the paper's: response time below
:data:`~mimo_cmp.sweep.SPEC_RESPONSE_TIME_S` (1.5 s) and steady-state error
below :data:`~mimo_cmp.sweep.SPEC_SSE_PSI` (0.02 psi); metric definitions in
:mod:`mimo_cmp.metrics` and :func:`mimo_cmp.sweep.closed_loop_rows`.
See ``docs/robustness.md``.
"""

from __future__ import annotations

import pickle
import time
from collections.abc import Sequence

import numpy as np

from mimo_cmp.plants.params import Plant
from mimo_cmp.sim.scenario import Scenario
from mimo_cmp.sweep import (
    DEFAULT_RANGES,
    SPEC_RESPONSE_TIME_S,
    SPEC_SSE_PSI,
    closed_loop_rows,
    perturbed_heads,
    plant_noise_seeds,
    run_sweep,
)

__all__ = ["DEFAULT_RANGES", "SPEC_RESPONSE_TIME_S", "SPEC_SSE_PSI", "SCENARIO_FROM_PSI", "SCENARIO_TO_PSI",
           "SCENARIO_DURATION_S", "BATCH_SIZE", "PLANT_CAPS", "COLUMNS", "default_scenario", "sample_plants", "designs", "run",
           "summary", "plot"]

#: Default scenario: an alternating profile step from a uniform 1.5 psi ...
SCENARIO_FROM_PSI = (1.5, 1.5, 1.5, 1.5)
#: ... to (1.9, 1.5, 1.9, 1.5) psi: zones 1 and 3 step up together, so zone 2 is squeezed by both
#: neighbours and zone 4 by one (their set pressures do not move: the coupling shows as their
#: deviation, ``coupling_peak_psi``), and every shared wall ends at 0.4 psi differential pressure,
#: inside the MPC's default 0.5 psi wall limit, so the target is admissible for every controller
#: (the profile (2, 1, 2, 1) psi needs 1 psi and is flagged infeasible by the MPC).
SCENARIO_TO_PSI = (1.9, 1.5, 1.9, 1.5)
#: Length of the default scenario, s: the spec's 1.5 s response time plus the 1 s window of the
#: steady-state error, so the error is measured after the time a compliant zone must have settled.
SCENARIO_DURATION_S = 2.5
#: Plants per batched simulation (per task). Fixed, so the results do not depend on the backend.
BATCH_SIZE = 25
#: Controller name -> most plants it is run on (the first ones of the sequence). Set from the
#: measured cost of a per-plant Python loop in ``step`` (docs/robustness.md); pass
#: ``max_plants={}`` to :func:`run` to lift the caps.
PLANT_CAPS = {"mpc_osqp": 50, "mpc_casadi": 50, "mpc_cvxpy": 10, "nmpc": 3}
#: Columns of :func:`run`'s table, in order.
COLUMNS = ["controller", "plant", "noise_seed", "response_time_s", "sse_psi", "overshoot_pct", "coupling_peak_psi",
           "max_wall_dp_psi", "meets_spec"]


def default_scenario(*, duration=SCENARIO_DURATION_S, dt=0.01) -> Scenario:
    """The default robustness scenario: profile step 1.5 -> (1.9, 1.5, 1.9, 1.5) psi at t = 0.

    Parameters
    ----------
    duration : float, s
        Length of the run (default :data:`SCENARIO_DURATION_S`).
    dt : float, s
        Controller sample time.

    Returns
    -------
    Scenario
        Starts at equilibrium at 1.5 psi in every zone; the noise seed is set per plant by :func:`run`.
    """
    return Scenario.step_psi(before_psi=list(SCENARIO_FROM_PSI), after_psi=list(SCENARIO_TO_PSI), t_step=0.0,
                             duration=duration, dt=dt, name="profile_1.5_to_1.9_1.5_1.9_1.5")


def sample_plants(n_plants: int, *, seed: int = 0, ranges=None, nominal=None) -> list[Plant]:
    """The true plants of :func:`run`: perturbed nominal heads with the nominal actuator and sensor.

    Parameters
    ----------
    n_plants : int
        Number of plants (>= 0).
    seed : int
        Seed of :func:`mimo_cmp.sweep.perturbed_heads`.
    ranges : dict, optional
        Field -> (low factor, high factor); default :data:`DEFAULT_RANGES` (+-15 %).
    nominal : Plant, optional
        Centre of the uncertainty set (default ``Plant.default()``; e.g. a user's head from
        ``Plant.from_toml``).

    Returns
    -------
    list of Plant
        Plant ``i`` depends on ``seed``, ``i`` and ``nominal`` only.
    """
    nominal = Plant.default() if nominal is None else nominal
    if not isinstance(nominal, Plant):
        raise TypeError(f"nominal must be a Plant, got {type(nominal).__name__}")
    return [nominal.replace(head=h) for h in perturbed_heads(nominal.head, n_plants, seed=seed, ranges=ranges)]


def _check_names(controllers) -> list[str]:
    from mimo_cmp.controllers.registry import REGISTRY

    if isinstance(controllers, str):
        controllers = [controllers]
    try:
        names = list(controllers)
    except TypeError:
        raise TypeError(f"controllers must be a registry name or a sequence of names, got {controllers!r}") from None
    if not names:
        raise ValueError("controllers is empty: give at least one registered controller name")
    for n in names:
        if not isinstance(n, str):
            raise TypeError(f"controller names must be strings, got {n!r}")
        if n not in REGISTRY:
            raise KeyError(f"unknown controller {n!r}; registered: {', '.join(REGISTRY)}")
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise ValueError(f"controllers listed more than once: {dup}")
    return names


def _design_task(task):
    """Worker: design one controller -> (name, pickled bytes or None, description dict)."""
    from mimo_cmp.controllers.registry import make

    name, design_plant, dt = task
    t0 = time.perf_counter()
    ctrl = make(name, design_plant, dt)
    t_design = time.perf_counter() - t0
    try:
        blob = pickle.dumps(ctrl, protocol=pickle.HIGHEST_PROTOCOL)
        shipped = "pickled"
    except Exception as exc:  # solver handles (e.g. C extension objects) need not pickle
        blob, shipped = None, f"by name ({type(exc).__name__})"
    try:
        hyper = ctrl.hyperparameters()
    except Exception:  # noqa: BLE001 - a description only; never fatal
        hyper = {}
    return name, blob, {"class": type(ctrl).__name__, "design_time_s": t_design, "shipped": shipped,
                        "hyperparameters": hyper}


def _sim_task(task):
    """Worker: one (controller, chunk of plants) batched run -> list of row dicts."""
    from mimo_cmp.controllers.registry import make

    name, blob, design_plant, scenario, heads, seeds, first_index, signal, nominal = task
    ctrl = pickle.loads(blob) if blob is not None else make(name, design_plant, scenario.dt)
    rows = closed_loop_rows(ctrl, scenario, heads, seeds, first_index=first_index, signal=signal, base=nominal)
    for r in rows:
        r["controller"] = name
    return rows


def _check_int(name, v, lo):
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < lo:
        raise ValueError(f"{name} must be an integer >= {lo}, got {v!r}")
    return int(v)


def _plant_counts(names, n_plants, max_plants):
    caps = PLANT_CAPS if max_plants is None else dict(max_plants)
    out = {}
    for n in names:
        cap = caps.get(n)
        if cap is not None:
            cap = _check_int(f"max_plants[{n!r}]", cap, 1)
        out[n] = n_plants if cap is None else min(n_plants, cap)
    return out


def run(controllers, scenario=None, n_plants=200, *, seed=0, backend="joblib", n_jobs=-1, client=None,
        batch_size=BATCH_SIZE, max_plants=None, ranges=None, design_plant=None, signal="measured", nominal=None):
    """Monte Carlo of registered controllers over perturbed heads.

    Parameters
    ----------
    controllers : str or sequence of str
        Names of :data:`mimo_cmp.controllers.registry.REGISTRY` (read at call time).
        ``KeyError`` for an unknown name, ``ValueError`` for an empty list or duplicates.
    scenario : Scenario, optional
        Default :func:`default_scenario` (profile step 1.5 -> (1.9, 1.5, 1.9, 1.5) psi, 2.5 s). Its own
        noise seed is replaced by each plant's seed.
    n_plants : int
        Plants per controller (>= 1), before the caps of ``max_plants``.
    seed : int
        Seeds the heads and, through a separate stream, the per-plant noise seeds.
    backend : {"serial", "joblib", "dask"}
        As :func:`mimo_cmp.sweep.run_sweep` (``"dask"`` needs ``client``).
    n_jobs : int
        joblib workers (-1: all cores).
    client : dask.distributed.Client, optional
        For ``backend="dask"``.
    batch_size : int
        Plants per batched simulation (task).
    max_plants : dict, optional
        Controller name -> most plants; default :data:`PLANT_CAPS`; ``{}`` for no caps.
    ranges : dict, optional
        Perturbation ranges (default :data:`DEFAULT_RANGES`).
    design_plant : Plant, optional
        The design model of every controller (default ``Plant.default()``, the nominal head).
    signal : {"measured", "true"}
        Pressures the metrics use (default the sensor readings).
    nominal : Plant, optional
        Centre of the uncertainty set (:func:`sample_plants`; default ``Plant.default()``).

    Returns
    -------
    pandas.DataFrame
        One row per (controller, plant), columns :data:`COLUMNS`: ``controller``, ``plant``
        (index in the seeded sequence), ``noise_seed``, ``response_time_s`` (s, max over the
        stepped zones, ``inf`` if one never settles), ``sse_psi`` (psi, max over zones, last 1 s),
        ``overshoot_pct`` (%, max over stepped zones), ``coupling_peak_psi`` (psi, largest ``|y - r|``
        of the zones not stepped, ``nan`` if all are), ``max_wall_dp_psi`` (psi, largest true
        ``|p_i - p_(i+1)|``), ``meets_spec`` (response time < 1.5 s and sse < 0.02 psi).
        ``df.attrs`` holds ``n_plants`` (requested), ``plant_counts``, ``seed``, ``scenario``,
        ``designs`` (per controller: class, design time, how it was shipped) and ``wall_time_s``.
    """
    import pandas as pd

    t_start = time.perf_counter()
    names = _check_names(controllers)
    n_plants = _check_int("n_plants", n_plants, 1)
    batch_size = _check_int("batch_size", batch_size, 1)
    seed = _check_int("seed", seed, 0)
    if backend not in ("serial", "joblib", "dask"):
        raise ValueError(f"backend must be 'serial', 'joblib' or 'dask', got {backend!r}")
    if backend == "dask" and client is None:
        raise ValueError("the dask backend needs a dask.distributed.Client (client=...)")
    if signal not in ("measured", "true"):
        raise ValueError(f"signal must be 'measured' or 'true', got {signal!r}")
    scenario = default_scenario() if scenario is None else scenario
    if not isinstance(scenario, Scenario):
        raise TypeError(f"scenario must be a Scenario, got {type(scenario).__name__}")
    design_plant = Plant.default() if design_plant is None else design_plant
    if not isinstance(design_plant, Plant):
        raise TypeError(f"design_plant must be a Plant, got {type(design_plant).__name__}")
    counts = _plant_counts(names, n_plants, max_plants)

    sweep_kw = dict(backend=backend, n_jobs=n_jobs, client=client)
    designed = run_sweep(_design_task, [(n, design_plant, scenario.dt) for n in names], **sweep_kw)
    blobs = {n: b for n, b, _ in designed}
    info = {n: d for n, _, d in designed}

    nominal = Plant.default() if nominal is None else nominal
    heads = [p.head for p in sample_plants(n_plants, seed=seed, ranges=ranges, nominal=nominal)]
    seeds = plant_noise_seeds(n_plants, seed)
    tasks = [(n, blobs[n], design_plant, scenario, heads[i:min(i + batch_size, counts[n])],
              seeds[i:min(i + batch_size, counts[n])], i, signal, nominal)
             for n in names for i in range(0, counts[n], batch_size)]
    # the capped controllers are the slow ones: start their tasks first (smallest cap first) so that
    # no long task is left for the end; the results are put back in order, so nothing else changes
    order = sorted(range(len(tasks)), key=lambda k: (counts[tasks[k][0]] >= n_plants, counts[tasks[k][0]], k))
    done = run_sweep(_sim_task, [tasks[k] for k in order], **sweep_kw)
    chunks = [None] * len(tasks)
    for k, rows in zip(order, done):
        chunks[k] = rows
    df = pd.DataFrame([r for c in chunks for r in c], columns=COLUMNS)
    df.attrs.update(n_plants=n_plants, plant_counts=counts, seed=seed, scenario=scenario.to_dict(),
                    designs=info, backend=backend, batch_size=batch_size, signal=signal,
                    wall_time_s=time.perf_counter() - t_start)
    return df


def designs(df) -> dict:
    """Per-controller design record of a :func:`run` table (class, design time s, how it was shipped)."""
    return dict(df.attrs.get("designs", {}))


def _q(x, q):
    # nearest-rank quantile: an observed value, well defined when some entries are inf
    return float(np.quantile(x, q, method="inverted_cdf")) if len(x) else float("nan")


def summary(df):
    """One row per controller: share meeting the spec and the spread of the metrics.

    Parameters
    ----------
    df : pandas.DataFrame
        A table of :func:`run` (columns :data:`COLUMNS`; ``coupling_peak_psi`` and ``max_wall_dp_psi``
        optional).

    Returns
    -------
    pandas.DataFrame
        In the order the controllers first appear: ``controller``, ``n_plants``, ``share_meets_spec``
        (mean of ``meets_spec``), ``response_time_s_median``, ``_p90``, ``_max`` (s), ``sse_psi_median``,
        ``_p90``, ``_max`` (psi), ``coupling_peak_psi_max`` and ``max_wall_dp_psi`` (largest over the
        plants, psi), ``n_unsettled``
        (plants with an infinite response time) and ``note`` (empty, or why fewer plants were run
        than requested: ``df.attrs["n_plants"]``, else the largest count in ``df``).
        Median and p90 are nearest-rank quantiles (observed values, no interpolation).
    """
    import pandas as pd

    need = {"controller", "response_time_s", "sse_psi", "meets_spec"}
    missing = need - set(df.columns)
    if missing:
        raise ValueError(f"not a robustness table: missing columns {sorted(missing)}")
    if len(df) == 0:
        raise ValueError("the table is empty")
    groups = list(dict.fromkeys(df["controller"]))
    sizes = df.groupby("controller", sort=False).size()
    requested = int(df.attrs.get("n_plants", sizes.max()))
    rows = []
    for name in groups:
        g = df[df["controller"] == name]
        rt = g["response_time_s"].to_numpy(dtype=float)
        e = g["sse_psi"].to_numpy(dtype=float)
        n = len(g)
        note = ""
        if n < requested:
            note = (f"run on the first {n} of {requested} plants (capped: its step loops over the plants "
                    "in Python, see PLANT_CAPS)")
        row = {
            "controller": name, "n_plants": n, "share_meets_spec": float(g["meets_spec"].astype(bool).mean()),
            "response_time_s_median": _q(rt, 0.5), "response_time_s_p90": _q(rt, 0.9),
            "response_time_s_max": float(np.max(rt)),
            "sse_psi_median": _q(e, 0.5), "sse_psi_p90": _q(e, 0.9), "sse_psi_max": float(np.max(e)),
        }
        if "coupling_peak_psi" in g:
            cp = g["coupling_peak_psi"].to_numpy(dtype=float)
            row["coupling_peak_psi_max"] = float(np.max(cp)) if np.isfinite(cp).any() else float("nan")
        if "max_wall_dp_psi" in g:
            row["max_wall_dp_psi"] = float(g["max_wall_dp_psi"].max())
        row["n_unsettled"] = int(np.sum(~np.isfinite(rt)))
        row["note"] = note
        rows.append(row)
    return pd.DataFrame(rows)


def plot(df, path, *, title=None):
    """Write a PNG: response-time and steady-state-error distributions per controller, and the share meeting spec.

    Parameters
    ----------
    df : pandas.DataFrame
        A table of :func:`run`.
    path : str or Path
        Output PNG file (its folder must exist).
    title : str, optional
        Figure title (default: the number of plants).

    Returns
    -------
    Path
        ``path``. Drawn with the Agg canvas directly (no pyplot state, no display needed). Box plots
        (whiskers 5-95 %) with the spec lines; plants that never settle are drawn as red crosses at
        the right edge of the response-time panel.
    """
    from pathlib import Path

    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    summ = summary(df)
    names = list(summ["controller"])
    k = len(names)
    fig = Figure(figsize=(13.0, 1.2 + 0.38 * k))
    FigureCanvasAgg(fig)
    ax_rt, ax_e, ax_s = fig.subplots(1, 3, sharey=True, gridspec_kw={"width_ratios": [3, 3, 1.6]})
    ypos = np.arange(k)[::-1]
    rts, es, infs = [], [], []
    for name in names:
        g = df[df["controller"] == name]
        rt = g["response_time_s"].to_numpy(dtype=float)
        rts.append(rt[np.isfinite(rt)] if np.isfinite(rt).any() else np.array([np.nan]))
        infs.append(int(np.sum(~np.isfinite(rt))))
        es.append(np.maximum(g["sse_psi"].to_numpy(dtype=float), 1e-6))
    import matplotlib

    # ``vert`` is deprecated from Matplotlib 3.10 on, where ``orientation`` replaces it
    mpl = tuple(int(x) for x in matplotlib.__version__.split(".")[:2] if x.isdigit())
    horiz = {"orientation": "horizontal"} if mpl >= (3, 10) else {"vert": False}
    box = dict(whis=(5, 95), widths=0.6, showfliers=True, flierprops={"markersize": 2}, **horiz)
    ax_rt.boxplot(rts, positions=ypos, **box)
    ax_rt.axvline(SPEC_RESPONSE_TIME_S, color="C3", ls="--", lw=1, label=f"spec {SPEC_RESPONSE_TIME_S} s")
    finite = np.concatenate([r[np.isfinite(r)] for r in rts] + [np.array([SPEC_RESPONSE_TIME_S])])
    xmax = 1.08 * float(finite.max())
    for y, n_inf in zip(ypos, infs):
        if n_inf:
            ax_rt.plot([xmax], [y], "x", color="C3", ms=7)
            ax_rt.annotate(f"{n_inf} unsettled", (xmax, y), xytext=(-4, 5), textcoords="offset points",
                           ha="right", fontsize="x-small", color="C3")
    ax_rt.set_xlim(0, xmax * 1.03)
    ax_rt.set_xlabel("response time [s] (max over stepped zones)")
    ax_rt.legend(fontsize="x-small", loc="lower right")
    ax_e.boxplot(es, positions=ypos, **box)
    ax_e.set_xscale("log")
    ax_e.axvline(SPEC_SSE_PSI, color="C3", ls="--", lw=1, label=f"spec {SPEC_SSE_PSI} psi")
    ax_e.set_xlabel("steady-state error [psi] (max over zones, last 1 s)")
    ax_e.legend(fontsize="x-small", loc="lower right")
    share = summ["share_meets_spec"].to_numpy()
    ax_s.barh(ypos, share, color=["C2" if s >= 0.999 else "C1" if s >= 0.9 else "C3" for s in share])
    for y, s, n in zip(ypos, share, summ["n_plants"]):
        ax_s.text(0.02, y, f"{s:.0%} of {n}", va="center", fontsize="x-small")
    ax_s.set_xlim(0, 1)
    ax_s.set_xlabel("share meeting spec")
    ax_rt.set_yticks(ypos)
    ax_rt.set_yticklabels(names, fontsize="small")
    for ax in (ax_rt, ax_e, ax_s):
        ax.grid(alpha=0.3, axis="x")
    n_req = int(df.attrs.get("n_plants", summ["n_plants"].max()))
    fig.suptitle(title or f"Monte Carlo over plant uncertainty: {n_req} perturbed heads per controller "
                          f"(spec: response < {SPEC_RESPONSE_TIME_S} s and sse < {SPEC_SSE_PSI} psi)",
                 fontsize="medium")
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=120)
    return path
