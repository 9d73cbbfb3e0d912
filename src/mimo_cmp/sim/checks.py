"""Checks the simulator runs before a simulation: what would otherwise give a wrong number with status "ok".

:func:`check_run` is called by :func:`~mimo_cmp.sim.simulator.simulate` before its first sample. It
refuses (``ValueError``, naming the parameter, the value and the limit):

* **an integrator step too long for the head's fastest mode**: the RK4 step ``h = dt / n_substeps``
  must satisfy ``h |lambda| <= RK4_Z_MAX`` for every eigenvalue ``lambda`` of the head linearised at
  the run's operating points (its initial pressures and every set pressure). At ``h |lambda| = 2.785``
  RK4 becomes unstable on a real mode (a 10 s run at ``dt = 0.2 s`` returned 1e21 kPa); well before,
  it damps the fast wall/chamber modes far too little and the pressures ring below zero gauge (seen
  at ``dt = 0.05 s``). The message names ``dt``, ``n_substeps``, the fastest time constant and the
  smallest ``n_substeps`` that passes;
* **set pressures the head cannot reach**: above what the valve delivers at full command through the
  leak (``K u_max / (1 + R leak)``), or at or above the top of the sensor's measuring range (a loop
  cannot regulate a reading pinned at its rail). The message names the scenario, the zone, the set
  pressure in kPa and psi and the limit (a pressure in kPa typed into a psi helper is 6.9 times too
  large: the message says so when that reading makes sense).

and it warns (:class:`SensorRangeWarning`, also recorded in ``SimResult.meta["checks"]``) when the
sensor's range ends below what the valves can reach (``p_max = 15`` typed in psi instead of
103 kPa): the true pressure can then run far above a reading pinned at the rail. During the run the
simulator flags every reading at the rail (``SimResult.flags["sensor_saturated"]``, status
``"sensor_saturated"``): a reading at the rail is a saturated sensor.
"""

from __future__ import annotations

import math
import threading
import warnings

import numpy as np

from mimo_cmp.plants.head import NX, dynamics, prepare, steady_state
from mimo_cmp.units import kpa_to_psi, psi_to_kpa

__all__ = ["RK4_Z_MAX", "SensorRangeWarning", "check_run", "clear_rate_cache", "fastest_rate", "reach_kpa",
           "min_substeps"]

#: Largest ``h |lambda|`` accepted: RK4 is stable up to 2.785 on the negative real axis, and damps a
#: mode at ``h |lambda| = 2`` by 1/3 per step instead of the exact 1/7.4; beyond, the fast modes of the
#: walls and chambers are integrated into ringing (pressures below zero gauge at dt = 0.05 s).
RK4_Z_MAX = 2.0


class SensorRangeWarning(UserWarning):
    """The sensor's measuring range ends below what the valves can reach: readings may saturate."""


def _head_key(h):
    return tuple(np.concatenate([np.atleast_1d(np.asarray(getattr(h, f), dtype=float)).ravel()
                                 for f in h.__dataclass_fields__]).tolist())


def _head_keys(heads):
    """:func:`_head_key` of every head, field by field over the batch (the same keys, fewer calls)."""
    if len({type(h) for h in heads}) != 1:
        return [_head_key(h) for h in heads]
    try:
        cols = [np.array([getattr(h, f) for h in heads], dtype=float).reshape(len(heads), -1)
                for f in heads[0].__dataclass_fields__]
    except (ValueError, TypeError):  # fields of different sizes in different heads
        return [_head_key(h) for h in heads]
    return [tuple(row) for row in np.concatenate(cols, axis=1).tolist()]


_RATES: dict = {}
_RATES_LOCK = threading.Lock()
_RATES_MAX = 4096


def clear_rate_cache() -> None:
    """Forget the cached rates of :func:`fastest_rates` (the benchmark times every batch on new heads)."""
    with _RATES_LOCK:
        _RATES.clear()


def _rates(heads, pts):
    """Largest ``|lambda|`` of ``heads[i]`` linearised at the equilibrium of ``pts[i]`` (kPa), (m,)."""
    prm = prepare(list(heads))
    x0, u0 = steady_state(pts, prm)  # (m, 15), (m, 4)
    m = pts.shape[0]
    eps = 1e-6 * np.maximum(1.0, np.abs(x0))  # (m, 15)
    # central differences: every column at every point in one batched call
    dx = np.zeros((m, 2 * NX, NX))
    for j in range(NX):
        dx[:, 2 * j, j] = eps[:, j]
        dx[:, 2 * j + 1, j] = -eps[:, j]
    rep = {k: np.repeat(v, 2 * NX, axis=0) if isinstance(v, np.ndarray) else v for k, v in vars(prm).items()}
    f = dynamics((x0[:, None, :] + dx).reshape(-1, NX), np.repeat(u0, 2 * NX, axis=0),
                 type(prm)(**rep)).reshape(m, NX, 2, NX)  # [pair, column, +/-, row]
    jac = np.transpose((f[:, :, 0, :] - f[:, :, 1, :]) / (2.0 * eps[:, :, None]), (0, 2, 1))
    return np.max(np.abs(np.linalg.eigvals(jac)), axis=-1)


def fastest_rate(head, points_kpa) -> float:
    """Largest ``|lambda|`` (1/s) of the head linearised at the equilibria of ``points_kpa``.

    Parameters
    ----------
    head : HeadParams
    points_kpa : (m, 4) array_like, kPa
        Chamber pressures of the operating points.

    Returns
    -------
    float, 1/s
        The rate of the fastest mode (cached per head and point).
    """
    return float(np.max(fastest_rates([head], [points_kpa])))


def fastest_rates(heads, points) -> np.ndarray:
    """:func:`fastest_rate` of every head of a batch at its own points, in one batched evaluation.

    Parameters
    ----------
    heads : sequence of HeadParams (length B)
    points : sequence (length B) of (m_b, 4) array_like, kPa

    Returns
    -------
    (B,) ndarray, 1/s
    """
    keys, distinct = [], {}
    for hk, pts in zip(_head_keys(heads), points):
        pts = np.atleast_2d(np.asarray(pts, dtype=float))
        pk = (pts.shape, pts.tobytes())  # a batch shares a few point sets: each is made unique once
        if pk not in distinct:
            distinct[pk] = [(p, p.tobytes()) for p in np.unique(np.round(pts, 6), axis=0)]
        keys.append([(hk, pb, p) for p, pb in distinct[pk]])
    # the cache is shared by threads (a batch's check runs beside the noise; the comparison's Monte
    # Carlo beside the controllers): what is read of it is copied under the lock, and computed outside
    known = {}
    with _RATES_LOCK:
        for row in keys:
            for hk, pb, _ in row:
                if (hk, pb) in _RATES:
                    known[(hk, pb)] = _RATES[(hk, pb)]
    todo = {}
    for h, row in zip(heads, keys):
        for hk, pb, p in row:
            if (hk, pb) not in known and (hk, pb) not in todo:
                todo[(hk, pb)] = (h, p)
    if todo:
        items = list(todo.items())
        vals = _rates([hp[0] for _, hp in items], np.array([hp[1] for _, hp in items]))
        new = {k: float(v) for (k, _), v in zip(items, vals)}
        known.update(new)
        with _RATES_LOCK:
            if len(_RATES) + len(new) > _RATES_MAX:
                _RATES.clear()
            _RATES.update(new)
    return np.array([max(known[(hk, pb)] for hk, pb, _ in row) for row in keys])


def _run_points(scenarios):
    """Each scenario's operating points for the integrator check: its initial and set pressures, kPa."""
    points = {}  # a batch often repeats one scenario object
    return [points[id(sc)] if id(sc) in points else points.setdefault(id(sc), np.vstack([sc.p0[None, :], sc.setpoints]))
            for sc in scenarios]


def warm_rates(plants, scenarios) -> None:
    """Fill the cache of :func:`fastest_rates` for a run's heads and points; never raises.

    :func:`~mimo_cmp.sim.simulator.simulate` calls it in a thread for a large batch while the noise
    is drawn; :func:`check_run` then finds the rates cached (and raises, if anything is wrong,
    where it is called).
    """
    from mimo_cmp.codegen import SingleThreadedBLAS

    try:
        # one BLAS thread (15 x 15 eigenproblems gain nothing from more, and BLAS threads left spinning
        # would take the core the engine's threads are about to use)
        with SingleThreadedBLAS():
            fastest_rates([pl.head for pl in plants], _run_points(scenarios))
    except Exception:  # noqa: BLE001 - the check proper runs afterwards and reports
        pass


def min_substeps(rate, dt) -> int:
    """Smallest number of RK4 steps per sample with ``(dt / n) rate <= RK4_Z_MAX``."""
    return max(1, math.ceil(dt * rate / RK4_Z_MAX - 1e-12))


def reach_kpa(head, act) -> np.ndarray:
    """Highest pressure each valve holds at full command through the chamber's leak, kPa, (4,)."""
    return head.valve_gain * act.u_max / (1.0 + head.resistance * head.leak)


def _psi_hint(v_kpa, limit_kpa):
    v_psi = kpa_to_psi(v_kpa)
    if v_psi <= limit_kpa:
        return (f"; {v_psi:.4g} psi is {v_kpa:.4g} kPa: if {v_psi:.4g} was meant in kPa, it was given to a psi "
                f"helper (Scenario.step_psi converts psi to kPa)")
    return ""


def check_run(plants, scenarios, *, n_substeps: int) -> dict:
    """Refuse a run that would give wrong numbers; return what to record (see the module docstring).

    Parameters
    ----------
    plants : list of Plant (length B, sharing actuator and sensor)
    scenarios : list of Scenario (length B, sharing dt and duration)
    n_substeps : int

    Returns
    -------
    dict
        ``fastest_rate_per_s``, ``rk4_z`` (``h`` times it), ``warnings`` (list of str).

    Raises
    ------
    ValueError
        An integrator step too long for the head, or a set pressure (or initial pressure) the head
        cannot reach or the sensor cannot read.
    """
    act, sen = plants[0].actuator, plants[0].sensor
    dt = scenarios[0].dt
    out = {"warnings": []}
    # set pressures (and initial pressures) against what the valves and the sensor allow
    top = 0.0
    highest = {}  # a batch often repeats one scenario object
    for pl, sc in zip(plants, scenarios):
        reach = reach_kpa(pl.head, act)
        top = max(top, float(np.max(reach)))
        if id(sc) not in highest:
            highest[id(sc)] = (np.max(sc.setpoints, axis=0), np.asarray(sc.p0, dtype=float))
        hi_sp, p0 = highest[id(sc)]
        if (hi_sp <= reach + 1e-9).all() and (p0 <= reach + 1e-9).all() and max(hi_sp.max(), p0.max()) < sen.p_max:
            continue  # the usual case; the loop below finds what fails, with its message
        for what, vals in (("set pressure", hi_sp), ("initial pressure p0", p0)):
            for z in range(4):
                v = float(vals[z])
                if v > reach[z] + 1e-9:
                    raise ValueError(
                        f"scenario {sc.name!r}: zone {z + 1} {what} {v:.4g} kPa ({kpa_to_psi(v):.4g} psi) is above "
                        f"what valve {z + 1} can hold, {reach[z]:.4g} kPa (valve_gain {pl.head.valve_gain[z]:g} kPa/V "
                        f"x u_max {act.u_max:g} V through the leak){_psi_hint(v, reach[z])}")
                if v >= sen.p_max:
                    raise ValueError(
                        f"scenario {sc.name!r}: zone {z + 1} {what} {v:.4g} kPa ({kpa_to_psi(v):.4g} psi) is at or "
                        f"above the top of the sensor's range, p_max = {sen.p_max:g} kPa: a reading pinned at the "
                        f"rail cannot be regulated (was p_max given in psi? {sen.p_max:g} psi = "
                        f"{psi_to_kpa(sen.p_max):.4g} kPa){_psi_hint(v, sen.p_max)}")
    if sen.p_max < top - 1e-9:
        msg = (f"sensor range p_max = {sen.p_max:g} kPa ends below what the valves can reach ({top:.4g} kPa): "
               f"the true pressure can run above a reading pinned at {sen.p_max:g} kPa (a saturated sensor; "
               f"readings at the rail are flagged 'sensor_saturated'). Was the range given in psi? "
               f"{sen.p_max:g} psi = {psi_to_kpa(sen.p_max):.4g} kPa")
        out["warnings"].append(msg)
        warnings.warn(msg, SensorRangeWarning, stacklevel=3)
    # the integrator step against the fastest mode, at the run's operating points
    h = dt / n_substeps
    rates = fastest_rates([pl.head for pl in plants], _run_points(scenarios))
    worst_b = int(np.argmax(rates))
    worst = float(rates[worst_b])
    z = h * worst
    out["fastest_rate_per_s"] = worst
    out["rk4_z"] = z
    if z > RK4_Z_MAX:
        n_ok = min_substeps(worst, dt)
        raise ValueError(
            f"integrator step too long for the head: dt = {dt:g} s with n_substeps = {n_substeps} gives RK4 steps "
            f"of h = {h:.4g} s, but the fastest mode of the head (run {worst_b}, time constant {1e3 / worst:.3g} ms) "
            f"needs h <= {RK4_Z_MAX:g} / {worst:.4g} 1/s = {RK4_Z_MAX / worst:.4g} s (h |lambda| = {z:.3g} > "
            f"{RK4_Z_MAX:g}: RK4 would ring or diverge); use n_substeps >= {n_ok} at dt = {dt:g} s, or a shorter dt")
    return out
