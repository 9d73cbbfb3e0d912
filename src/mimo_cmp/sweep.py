"""Sweeps in parallel: Monte Carlo over plant uncertainty, on one core, joblib or Dask.

Three pieces:

* :func:`perturbed_heads`: ``n`` heads drawn around a nominal one, each
  uncertain field scaled by an independent uniform factor per element
  (:data:`DEFAULT_RANGES`), from ``numpy.random.default_rng(seed)``:
  deterministic, and the same head ``i`` whatever ``n`` is beyond ``i``;
* :func:`run_sweep`: map a picklable top-level function over items, results in
  input order, with ``backend="serial"``, ``"joblib"`` (``joblib.Parallel``,
  loky processes) or ``"dask"`` (a given ``dask.distributed.Client``,
  ``client.map`` / ``client.gather``). Same function, same items: same results;
* :func:`monte_carlo`: the closed loop of a registered controller on many
  perturbed heads. Plants are split into chunks; each chunk is ONE batched
  :func:`~mimo_cmp.sim.simulator.simulate` call in a worker. Only the
  controller's registry *name*, the scenario, the heads and the seeds cross
  process boundaries; the worker rebuilds the controller with
  ``make(name, Plant.default(), dt)`` (designed on the nominal design model,
  deterministic), so nothing unpicklable is sent and every chunk uses the
  same controller.

Results do not depend on the backend, the number of workers or the chunking:
a run's noise comes from its own seed (``noise_matrix``), and the simulator
gives a run the same bits alone as in any batch.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

from mimo_cmp import metrics
from mimo_cmp.plants.params import HeadParams, Plant
from mimo_cmp.sim.scenario import Scenario
from mimo_cmp.units import kpa_to_psi

__all__ = ["DEFAULT_RANGES", "SPEC_RESPONSE_TIME_S", "SPEC_SSE_PSI", "perturbed_heads", "run_sweep",
           "plant_noise_seeds", "closed_loop_rows", "monte_carlo"]

#: Uncertain fields of :class:`HeadParams` -> (low factor, high factor) of a uniform multiplicative
#: perturbation, drawn independently per element (per zone or per wall). Time constants move through
#: ``resistance`` and ``volume`` (T is about R V / p_atm); ``valve_gain`` the static gain; ``wall_max``
#: the coupling; ``creep_gain`` and ``creep_tau`` the slow creep. All +-15 % (assumption).
DEFAULT_RANGES = {
    "resistance": (0.85, 1.15),
    "volume": (0.85, 1.15),
    "valve_gain": (0.85, 1.15),
    "wall_max": (0.85, 1.15),
    "creep_gain": (0.85, 1.15),
    "creep_tau": (0.85, 1.15),
}
#: The paper's specification: response time below 1.5 s ...
SPEC_RESPONSE_TIME_S = 1.5
#: ... and steady-state error below 0.02 psi.
SPEC_SSE_PSI = 0.02


def perturbed_heads(head: HeadParams, n: int, *, seed: int, ranges=None) -> list[HeadParams]:
    """``n`` heads around ``head``, each uncertain field scaled by uniform factors.

    Parameters
    ----------
    head : HeadParams
        Nominal head.
    n : int
        Number of heads.
    seed : int
        Seed of ``numpy.random.default_rng``.
    ranges : dict, optional
        Field name -> ``(low_factor, high_factor)``; default :data:`DEFAULT_RANGES`.
        Fields are drawn in sorted name order, one factor per element.

    Returns
    -------
    list of HeadParams
        Head ``i`` depends on ``seed`` and ``i`` only (one child generator per head).
    """
    ranges = DEFAULT_RANGES if ranges is None else dict(ranges)
    if not isinstance(n, (int, np.integer)) or n < 0:
        raise ValueError(f"n must be a non-negative integer, got {n!r}")
    known = {f for f in head.to_dict()}
    for name, rng_ in ranges.items():
        if name not in known:
            raise ValueError(f"unknown HeadParams field {name!r}; known: {sorted(known)}")
        lo, hi = rng_
        if not (0 < lo <= hi and np.isfinite(hi)):
            raise ValueError(f"range of {name} must satisfy 0 < low <= high, got {rng_}")
    children = np.random.SeedSequence(int(seed)).spawn(int(n))
    out = []
    for child in children:
        rng = np.random.default_rng(child)
        changes = {}
        for name in sorted(ranges):
            lo, hi = ranges[name]
            nominal = np.asarray(getattr(head, name), dtype=float)
            factor = rng.uniform(lo, hi, size=nominal.shape)
            v = nominal * factor
            changes[name] = float(v) if nominal.ndim == 0 else v
        out.append(head.replace(**changes))
    return out


def _apply_chunk(fn, chunk):
    return [fn(item) for item in chunk]


def run_sweep(fn: Callable, items: Sequence, *, backend="serial", n_jobs=-1, client=None,
              chunk_size=None) -> list:
    """Map ``fn`` over ``items``; results in input order.

    Parameters
    ----------
    fn : callable
        A picklable top-level function of one item.
    items : sequence
    backend : {"serial", "joblib", "dask"}
        ``"joblib"``: ``joblib.Parallel(n_jobs, backend="loky")``. ``"dask"``: ``client.map``
        then ``client.gather`` on the given ``dask.distributed.Client``.
    n_jobs : int
        Workers of the joblib backend (joblib's meaning: -1 = all cores).
    client : dask.distributed.Client
        Required by the Dask backend.
    chunk_size : int, optional
        Group items into tasks of this many (fewer, larger tasks); the results are
        flattened back, in order.

    Returns
    -------
    list
    """
    items = list(items)
    if chunk_size is not None:
        if not isinstance(chunk_size, (int, np.integer)) or chunk_size < 1:
            raise ValueError(f"chunk_size must be a positive integer, got {chunk_size!r}")
        chunks = [items[i:i + chunk_size] for i in range(0, len(items), chunk_size)]
        res = run_sweep(_ChunkRunner(fn), chunks, backend=backend, n_jobs=n_jobs, client=client)
        return [r for part in res for r in part]
    if backend == "serial":
        return [fn(it) for it in items]
    if backend == "joblib":
        from joblib import Parallel, delayed

        return list(Parallel(n_jobs=n_jobs, backend="loky")(delayed(fn)(it) for it in items))
    if backend == "dask":
        if client is None:
            raise ValueError("the dask backend needs a dask.distributed.Client (client=...)")
        if not items:
            return []
        futures = client.map(fn, items, pure=False)
        return list(client.gather(futures))
    raise ValueError(f"backend must be 'serial', 'joblib' or 'dask', got {backend!r}")


class _ChunkRunner:
    """Picklable ``chunk -> [fn(item) for item in chunk]``."""

    def __init__(self, fn):
        self.fn = fn

    def __call__(self, chunk):
        return _apply_chunk(self.fn, chunk)


def _stepped(scenario: Scenario):
    """Zones whose set pressure changes at the scenario's last switching instant (4,) bool."""
    r = scenario.reference()
    t = scenario.time()
    steps = scenario.times[scenario.times > 0]
    t0 = float(steps[-1]) if steps.size else 0.0
    i0 = int(np.searchsorted(t, t0 - 1e-9))
    start = r[i0 - 1] if i0 > 0 else scenario.p0
    return np.abs(r[-1] - start) > 0


def plant_noise_seeds(n: int, seed: int) -> list[int]:
    """Noise seed of each of ``n`` Monte Carlo plants: ``default_rng([seed, 1])``, a stream apart from the heads'.

    Parameters
    ----------
    n : int
        Number of plants.
    seed : int
        Base seed (the one of :func:`perturbed_heads`).

    Returns
    -------
    list of int
        ``n`` seeds in ``[0, 2**31 - 1)``; seed ``i`` does not depend on ``n`` beyond ``i``.
    """
    return np.random.default_rng([int(seed), 1]).integers(0, 2**31 - 1, size=int(n)).tolist()


def closed_loop_rows(controller, scenario: Scenario, heads, seeds, *, first_index=0, signal="measured",
                     base=None) -> list:
    """One batched closed-loop run of ``controller`` on ``heads``: one metric dict per plant.

    Parameters
    ----------
    controller : Controller
        A designed controller (reset by the simulator; ``len(heads)`` runs in one batch).
    scenario : Scenario
    heads : sequence of HeadParams
        The true heads (default actuator and sensor).
    seeds : sequence of int
        Noise seed of each run.
    first_index : int
        Plant index of ``heads[0]`` (the ``plant`` entries count on from it).
    signal : {"measured", "true"}
        Pressures the metrics use.
    base : Plant, optional
        Actuator and sensor of every true plant (default ``Plant.default()``).

    Returns
    -------
    list of dict
        Per plant: ``plant``, ``noise_seed``, ``response_time_s`` (max over the stepped zones, s;
        ``inf`` if a zone never settles), ``sse_psi`` (max over zones, psi), ``overshoot_pct``
        (max over the stepped zones, %), ``coupling_peak_psi`` (largest ``|y - r|`` of the zones
        not stepped, psi; ``nan`` if every zone is stepped), ``max_wall_dp_psi`` (largest
        ``|p_i - p_(i+1)|`` of the true pressures over the run and the three walls, psi), ``meets_spec``.
    """
    from mimo_cmp.sim.simulator import simulate

    nominal = Plant.default() if base is None else base
    plants = [nominal.replace(head=h) for h in heads]
    res = simulate(plants, controller, scenario, seeds=list(seeds))
    rt = metrics.response_time(res, signal=signal)  # (B, 4)
    sse = kpa_to_psi(metrics.steady_state_error(res, signal=signal))
    ov = metrics.overshoot(res, signal=signal)
    dp = kpa_to_psi(np.max(np.abs(np.diff(res.p, axis=-1)), axis=(0, 2)))  # (B,)
    stepped = _stepped(scenario)
    cp = kpa_to_psi(metrics.coupling_peak(res, signal=signal)) if not stepped.all() else None
    rows = []
    for b in range(len(heads)):
        t_resp = float(np.max(rt[b, stepped])) if stepped.any() else 0.0
        e = float(np.max(sse[b]))
        o = float(np.nanmax(ov[b, stepped])) if stepped.any() else float("nan")
        rows.append({
            "plant": first_index + b, "noise_seed": int(seeds[b]), "response_time_s": t_resp,
            "sse_psi": e, "overshoot_pct": o,
            "coupling_peak_psi": float(np.max(cp[b, ~stepped])) if cp is not None else float("nan"),
            "max_wall_dp_psi": float(dp[b]),
            "meets_spec": bool(t_resp < SPEC_RESPONSE_TIME_S and e < SPEC_SSE_PSI),
        })
    return rows


def _mc_chunk(task):
    """Worker: one batched simulation of a chunk of plants -> list of per-plant metric dicts."""
    from mimo_cmp.controllers.registry import make

    name, scenario, heads, seeds, first_index, signal = task
    ctrl = make(name, Plant.default(), scenario.dt)
    return closed_loop_rows(ctrl, scenario, heads, seeds, first_index=first_index, signal=signal)


def monte_carlo(controller_factory_name: str, scenario: Scenario, n_plants: int, *, seed: int,
                backend="serial", batch_size=50, n_jobs=-1, client=None, ranges=None, head=None,
                signal="measured"):
    """Closed-loop Monte Carlo of a registered controller over perturbed heads.

    Parameters
    ----------
    controller_factory_name : str
        A name of :data:`mimo_cmp.controllers.registry.REGISTRY`. The controller is designed on the
        nominal design model ``Plant.default()`` (rebuilt in each worker; deterministic).
    scenario : Scenario
    n_plants : int
    seed : int
        Seeds the heads (:func:`perturbed_heads`) and, through a separate stream, the noise seed of
        each plant.
    backend, n_jobs, client
        As :func:`run_sweep`.
    batch_size : int
        Plants per chunk; one chunk = one batched ``simulate`` call in one worker.
    ranges : dict, optional
        Perturbation ranges (default :data:`DEFAULT_RANGES`).
    head : HeadParams, optional
        Nominal head (default ``Plant.default().head``); the actuator and sensor are the default ones.
    signal : {"measured", "true"}
        Which pressures the metrics use (default the sensor readings, as in :mod:`mimo_cmp.metrics`).

    Returns
    -------
    pandas.DataFrame
        One row per plant: ``plant``, ``noise_seed``, ``response_time_s`` (max over the stepped
        zones, s), ``sse_psi`` (steady-state error over the last second, max over zones, psi),
        ``overshoot_pct`` (max over the stepped zones), ``meets_spec`` (response time < 1.5 s
        and steady-state error < 0.02 psi, the paper's specification).
    """
    import pandas as pd

    from mimo_cmp.controllers.registry import REGISTRY

    if controller_factory_name not in REGISTRY:
        raise KeyError(f"unknown controller {controller_factory_name!r}; registered: {', '.join(REGISTRY)}")
    if not isinstance(batch_size, (int, np.integer)) or batch_size < 1:
        raise ValueError(f"batch_size must be a positive integer, got {batch_size!r}")
    nominal = Plant.default().head if head is None else head
    heads = perturbed_heads(nominal, n_plants, seed=seed, ranges=ranges)
    noise_seeds = plant_noise_seeds(n_plants, seed)
    tasks = [
        (controller_factory_name, scenario, heads[i:i + batch_size], noise_seeds[i:i + batch_size], i, signal)
        for i in range(0, n_plants, batch_size)
    ]
    chunks = run_sweep(_mc_chunk, tasks, backend=backend, n_jobs=n_jobs, client=client)
    rows = [row for chunk in chunks for row in chunk]
    return pd.DataFrame(rows, columns=["plant", "noise_seed", "response_time_s", "sse_psi", "overshoot_pct",
                                       "meets_spec"])
