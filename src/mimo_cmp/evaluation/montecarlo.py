"""The Monte Carlo over plant uncertainty: many controllers, many perturbed heads, one driver.

For a list of registered controllers (names of :data:`mimo_cmp.registry.REGISTRY`, read
when called, so controllers registered later are included):

1. each controller is **designed once**, on a design model (default the design head
   :func:`~mimo_cmp.registry.design_head` of the nominal plant: designed on a model, judged
   on the perturbed truths; any :class:`~mimo_cmp.plants.params.Plant` may be given as
   ``design_plant``). The designs run as parallel tasks; a designed controller that pickles
   is sent to the simulation workers as bytes (every task unpickles its own fresh copy, so
   threads of an in-process Dask cluster never share state); one that does not pickle is
   rebuilt by name in each simulation task (``make(name, design_plant)``, deterministic,
   flagged ``shipped="by name"`` in :func:`designs`);
2. ``n_plants`` true heads are drawn by :func:`mimo_cmp.evaluation.perturb.perturbed_heads`
   (uniform multiplicative factors, per element, within
   :data:`~mimo_cmp.evaluation.perturb.DEFAULT_RANGES`: resistance and volume (the time
   constants), valve gain (the static gain), wall displacement (the coupling), creep gain
   and creep time constant, each +-15 %), each with its own sensor-noise seed
   (:func:`~mimo_cmp.evaluation.perturb.plant_noise_seeds`). Every controller sees the same
   plants and the same noise (common random numbers), so controllers are compared plant by
   plant;
3. the closed loops run in chunks of ``batch_size`` plants, one batched
   :func:`~mimo_cmp.sim.simulator.simulate` call per (controller, chunk) task, through
   :func:`mimo_cmp.evaluation.parallel.run_sweep` on one core (``"serial"``), all local
   cores (``"joblib"``) or a Dask cluster (``"dask"``); each run's row is
   :func:`mimo_cmp.evaluation.runs.spec_rows`. The chunks do not depend on the backend, so
   the numbers are identical on every backend.

Controllers whose ``step`` loops over the batch (``capabilities.batched`` false) cost per
plant; those of the costly classes run on the first plants only (:data:`PLANT_CAPS`, by
the cost class each controller declares: the same plants as the others, a prefix of the
sequence), and :func:`summary` says so in its ``note`` column.

The specification is the paper's: response time below :data:`SPEC_RESPONSE_TIME_S`
(1.5 s) and steady-state error below :data:`SPEC_SSE_PSI` (0.02 psi). See
``docs/robustness.md``.
"""

from __future__ import annotations

import pickle
import time
import warnings

import numpy as np

from mimo_cmp import validation
from mimo_cmp.evaluation.parallel import BACKENDS, run_sweep
from mimo_cmp.evaluation.perturb import DEFAULT_RANGES, plant_noise_seeds, sample_plants
from mimo_cmp.evaluation.runs import SPEC_RESPONSE_TIME_S, SPEC_SSE_PSI, spec_rows
from mimo_cmp.plants.params import Plant
from mimo_cmp.scenarios import REPEAT_SEED_STRIDE
from mimo_cmp.sim.checks import SensorRangeWarning, reach_kpa
from mimo_cmp.sim.scenario import Scenario
from mimo_cmp.sim.simulator import simulate

__all__ = ["DEFAULT_RANGES", "SPEC_RESPONSE_TIME_S", "SPEC_SSE_PSI", "SCENARIO_FROM_PSI", "SCENARIO_TO_PSI",
           "SCENARIO_DURATION_S", "BATCH_SIZE", "PLANT_CAPS", "COLUMNS", "default_scenario", "designs", "run",
           "summary"]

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
#: Cost class (:data:`~mimo_cmp.controllers.base.COST_CLASSES`) -> most plants a controller of that
#: class is run on (the first ones of the sequence); classes not listed run on every plant. Set from
#: the measured cost of a per-plant loop in ``step`` (docs/robustness.md); ``max_plants`` of
#: :func:`run` overrides it per controller name, ``max_plants={}`` lifts the caps.
PLANT_CAPS = {"moderate": 50, "slow": 10, "very_slow": 3}
#: Columns of :func:`run`'s table, in order.
COLUMNS = ["controller", "plant", "noise_seed", "response_time_s", "sse_psi", "overshoot_pct", "coupling_peak_psi",
           "max_wall_dp_psi", "meets_spec", "n_alarm_samples", "n_intervention_samples"]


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


def _design_task(task):
    """Worker: design one controller -> (name, pickled bytes or None, description dict)."""
    from mimo_cmp.registry import make

    name, design_plant, dt = task
    t0 = time.perf_counter()
    ctrl = make(name, design_plant, dt)
    t_design = time.perf_counter() - t0
    try:
        blob = pickle.dumps(ctrl, protocol=pickle.HIGHEST_PROTOCOL)
        shipped = "pickled"
    except Exception as exc:  # solver handles (e.g. C extension objects) need not pickle
        blob, shipped = None, f"by name ({type(exc).__name__})"
    return name, blob, {"class": type(ctrl).__name__, "design_time_s": t_design, "shipped": shipped,
                        "capabilities": ctrl.capabilities.to_dict(), "hyperparameters": ctrl.hyperparameters()}


def _sim_task(task):
    """Worker: one (controller, chunk of plants) batched run -> list of row dicts."""
    from mimo_cmp.registry import make

    name, blob, design_plant, scenario, heads, seeds, first_index, signal, nominal = task
    ctrl = pickle.loads(blob) if blob is not None else make(name, design_plant, scenario.dt)
    with warnings.catch_warnings():  # run() counts the perturbed valves that reach past the sensor's range, once
        warnings.simplefilter("ignore", SensorRangeWarning)
        res = simulate([nominal.replace(head=h) for h in heads], ctrl, scenario, seeds=list(seeds))
    rows = spec_rows(res, scenario, seeds, first_index=first_index, signal=signal)
    for r in rows:
        r["controller"] = name
    return rows


def _plant_counts(names, n_plants, max_plants, costs):
    """Plants per controller: the caps of ``max_plants`` (by name) or of :data:`PLANT_CAPS` (by cost class)."""
    out = {}
    for n in names:
        cap = PLANT_CAPS.get(costs[n]) if max_plants is None else max_plants.get(n)
        if cap is not None:
            cap = validation.positive_int(f"max_plants[{n!r}]", cap)
        out[n] = n_plants if cap is None else min(n_plants, cap)
    return out


def _check_run_args(controllers, n_plants, batch_size, seed, backend, client, signal, scenario):
    from mimo_cmp.registry import known_names

    names = validation.names("controllers", controllers, known_names(), what="controller")
    n_plants = validation.positive_int("n_plants", n_plants)
    batch_size = validation.positive_int("batch_size", batch_size)
    seed = validation.seed("seed", seed)
    validation.choice("backend", backend, BACKENDS)
    if backend == "dask" and client is None:
        raise ValueError("the dask backend needs a dask.distributed.Client (client=...)")
    validation.choice("signal", signal, ("measured", "true"))
    scenario = default_scenario() if scenario is None else scenario
    if not isinstance(scenario, Scenario):
        raise TypeError(f"scenario must be a Scenario, got {type(scenario).__name__}")
    return names, n_plants, batch_size, seed, scenario


def _run_tasks(tasks, counts, n_plants, sweep_kw):
    """Run the simulation tasks, the capped (slow) controllers first; rows back in task order."""
    # starting the slow ones first (smallest cap first) leaves no long task for the end; the results are
    # put back in order, so nothing else changes
    order = sorted(range(len(tasks)), key=lambda k: (counts[tasks[k][0]] >= n_plants, counts[tasks[k][0]], k))
    done = run_sweep(_sim_task, [tasks[k] for k in order], **sweep_kw)
    chunks = [None] * len(tasks)
    for k, rows in zip(order, done):
        chunks[k] = rows
    return [r for c in chunks for r in c]


def run(controllers, scenario=None, n_plants=200, *, seed=0, backend="joblib", n_jobs=-1, client=None,
        batch_size=BATCH_SIZE, max_plants=None, ranges=None, design_plant=None, signal="measured", nominal=None,
        noise_repeats=1):
    """Monte Carlo of registered controllers over perturbed heads.

    Parameters
    ----------
    controllers : str or sequence of str
        Names of :data:`mimo_cmp.registry.REGISTRY` (read at call time).
        ``KeyError`` for an unknown name, ``ValueError`` for an empty list or duplicates.
    scenario : Scenario, optional
        Default :func:`default_scenario` (profile step 1.5 -> (1.9, 1.5, 1.9, 1.5) psi, 2.5 s). Its own
        noise seed is replaced by each plant's seed.
    n_plants : int
        Plants per controller (>= 1), before the caps.
    seed : int
        Seeds the heads and, through a separate stream, the per-plant noise seeds.
    backend : {"serial", "joblib", "dask"}
        As :func:`mimo_cmp.evaluation.parallel.run_sweep` (``"dask"`` needs ``client``).
    n_jobs : int
        joblib workers (-1: all cores).
    client : dask.distributed.Client, optional
        For ``backend="dask"``.
    batch_size : int
        Plants per batched simulation (task).
    max_plants : dict, optional
        Controller name -> most plants; default: by cost class, :data:`PLANT_CAPS`; ``{}`` for no caps.
    ranges : dict, optional
        Perturbation ranges (default :data:`DEFAULT_RANGES`).
    design_plant : Plant, optional
        The design model of every controller (default ``design_head(nominal)``, the registry's rule:
        designed on a model of the head, never on the truth).
    signal : {"measured", "true"}
        Pressures the metrics use (default the sensor readings).
    nominal : Plant, optional
        Centre of the uncertainty set (:func:`~mimo_cmp.evaluation.perturb.sample_plants`; default
        ``Plant.default()``).
    noise_repeats : int
        Noise seeds per plant (default 1): repetition ``k`` runs every plant again with its noise seed
        plus ``k * REPEAT_SEED_STRIDE`` (:data:`mimo_cmp.scenarios.REPEAT_SEED_STRIDE`), so the same plants
        are seen under ``noise_repeats`` independent noise sequences (e.g. a supervisor's false alarms).

    Returns
    -------
    pandas.DataFrame
        One row per (controller, plant), columns :data:`COLUMNS` (see
        :func:`mimo_cmp.evaluation.runs.spec_rows`). ``df.attrs`` holds ``n_plants`` (requested),
        ``plant_counts``, ``seed``, ``scenario``, ``designs`` (per controller: class, design time, how it
        was shipped, capabilities), ``sensor_range`` (how many perturbed heads' valves reach past the
        sensor's range: warned once, :class:`~mimo_cmp.sim.checks.SensorRangeWarning`) and ``wall_time_s``.
    """
    import pandas as pd

    from mimo_cmp.registry import design_head

    t_start = time.perf_counter()
    names, n_plants, batch_size, seed, scenario = _check_run_args(controllers, n_plants, batch_size, seed,
                                                                  backend, client, signal, scenario)
    nominal = Plant.default() if nominal is None else nominal
    design_plant = design_head(nominal) if design_plant is None else design_plant
    if not isinstance(design_plant, Plant):
        raise TypeError(f"design_plant must be a Plant, got {type(design_plant).__name__}")
    sweep_kw = dict(backend=backend, n_jobs=n_jobs, client=client)
    designed = run_sweep(_design_task, [(n, design_plant, scenario.dt) for n in names], **sweep_kw)
    blobs = {n: b for n, b, _ in designed}
    info = {n: d for n, _, d in designed}
    counts = _plant_counts(names, n_plants, max_plants, {n: info[n]["capabilities"]["cost"] for n in names})

    heads = [p.head for p in sample_plants(n_plants, seed=seed, ranges=ranges, nominal=nominal)]
    sensor_range = _sensor_range(heads, nominal)
    seeds = plant_noise_seeds(n_plants, seed)
    noise_repeats = validation.positive_int("noise_repeats", noise_repeats)
    rep_seeds = [[s + REPEAT_SEED_STRIDE * k for s in seeds] for k in range(noise_repeats)]
    tasks = [(n, blobs[n], design_plant, scenario, heads[i:min(i + batch_size, counts[n])],
              rs[i:min(i + batch_size, counts[n])], i, signal, nominal)
             for n in names for rs in rep_seeds for i in range(0, counts[n], batch_size)]
    rows = _run_tasks(tasks, counts, n_plants, sweep_kw)
    df = pd.DataFrame(rows, columns=COLUMNS)
    df.attrs.update(n_plants=n_plants, plant_counts=counts, seed=seed, scenario=scenario.to_dict(),
                    designs=info, backend=backend, batch_size=batch_size, signal=signal, noise_repeats=noise_repeats,
                    sensor_range=sensor_range, wall_time_s=time.perf_counter() - t_start)
    return df


def _sensor_range(heads, nominal):
    """Perturbed heads whose valves reach past the sensor's range: one warning for the whole run, and its record.

    The simulator warns per batch (:class:`~mimo_cmp.sim.checks.SensorRangeWarning`) when a valve at full
    command can hold more than the sensor reads; for a Monte Carlo's perturbed valve gains that is a count,
    not one message per chunk and worker. A reading at the rail is still flagged per sample
    (``sensor_saturated``) in every run.
    """
    p_max = float(nominal.sensor.p_max)
    reach = np.array([float(np.max(reach_kpa(h, nominal.actuator))) for h in heads])
    n_over = int(np.sum(reach > p_max + 1e-9))
    rec = {"p_max_kpa": p_max, "n_heads_reaching_past_range": n_over, "n_heads": len(heads),
           "highest_reach_kpa": float(np.max(reach)) if len(reach) else float("nan")}
    if n_over:
        warnings.warn(f"{n_over} of {len(heads)} perturbed heads have valves that can hold more than the sensor's "
                      f"range p_max = {p_max:g} kPa (up to {rec['highest_reach_kpa']:.4g} kPa at full command); "
                      f"readings at the rail are flagged 'sensor_saturated' in their runs",
                      SensorRangeWarning, stacklevel=3)
    return rec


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
        (runs with an infinite response time), ``n_runs_alarmed`` (runs on which a safety supervisor
        detected anything: false alarms; with ``n_alarm_samples``) and ``note`` (empty, or why fewer plants were run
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
    count = (lambda g: g["plant"].nunique()) if "plant" in df else len  # noqa: E731 (repeats share plants)
    sizes = df.groupby("controller", sort=False).apply(count, include_groups=False) if "plant" in df else \
        df.groupby("controller", sort=False).size()
    requested = int(df.attrs.get("n_plants", sizes.max()))
    rows = []
    for name in groups:
        g = df[df["controller"] == name]
        rt = g["response_time_s"].to_numpy(dtype=float)
        e = g["sse_psi"].to_numpy(dtype=float)
        n = int(count(g))
        note = ""
        if n < requested:
            note = (f"run on the first {n} of {requested} plants (capped by its cost class: its step loops over "
                    "the plants, see PLANT_CAPS)")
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
        if "n_alarm_samples" in g:
            row["n_runs_alarmed"] = int(np.sum(g["n_alarm_samples"].to_numpy() > 0))
        row["note"] = note
        rows.append(row)
    return pd.DataFrame(rows)
