"""Performance metrics: pure functions of a :class:`~mimo_cmp.sim.SimResult`.

All metrics look at one *segment* of a run, from ``t0`` (default: the last
change of any set pressure, or 0) to ``t1`` (default: the end). They work on
one run (arrays ``(n, 4)``, result ``(4,)``) and on a batch (``(n, B, 4)``,
result ``(B, 4)``). Pressures are in kPa, unless a name ends in ``_psi``.

Definitions (written once, here):

response time
    Time from ``t0`` until the measured pressure enters the band
    ``|y - r| <= band`` around its final set value and stays in it until
    ``t1``. Default band 0.02 psi, the paper's accuracy specification: an
    absolute band, which is why the response time grows with the set
    pressure as in the paper's Table 1. ``inf`` when the zone never settles.
    Zones whose set pressure did not move get 0.
rise time
    Time from 10 % to 90 % of the set-pressure change (first crossings).
    ``nan`` for zones that were not stepped.
overshoot
    Largest excursion beyond the final set value in the direction of the
    step, in percent of the step. 0 when there is none; ``nan`` for zones not
    stepped.
steady-state error
    ``|mean(r - y)|`` over the last ``window`` seconds of the segment
    (measured pressures, so a constant sensor offset would show).
coupling peak
    Largest ``|y - r|`` of the zones whose set pressure did not change at
    ``t0`` (the zones not asked to move), over the segment; ``nan`` for the
    zones that were stepped.
IAE / ISE
    ``int |r - y| dt`` (kPa s) and ``int (r - y)^2 dt`` (kPa^2 s).
control effort
    Total variation of the command, ``sum |u_k - u_(k-1)|`` (V): valve travel.
detections and interventions
    A safety supervisor (:mod:`mimo_cmp.safety`) reports per-zone flags in ``SimResult.flags``:
    detections ``det_*`` (latched while the zone is at fault) and interventions ``act_*``.
    :func:`flag_samples` counts the samples on which a zone carries any of a set of flags,
    :func:`alarm_samples` the samples on which any zone carries a detection (a false alarm
    on a run without faults), :func:`detection_delay` the time from the start of a fault to
    the first detection. A result without flags (a bare controller) counts 0 and has no delay.
"""

from __future__ import annotations

import numpy as np

from mimo_cmp import validation
from mimo_cmp.units import psi_to_kpa

DEFAULT_BAND_PSI = 0.02


def _step_instants(res):
    r = res.r
    d = np.any(np.abs(np.diff(r, axis=0)) > 0, axis=tuple(range(1, r.ndim)))
    return res.t[1:][d]


def _check_result(res, name="res"):
    """``res`` must look like a :class:`~mimo_cmp.sim.SimResult` (metrics sit below ``sim``: duck typing)."""
    if not all(hasattr(res, a) for a in ("t", "y", "p", "r", "u", "dt")):
        raise validation.InputTypeError(f"{name} must be a SimResult (with t, y, p, r, u), got "
                                        f"{type(res).__name__}")
    return res


def _signal_name(signal):
    return validation.choice("signal", signal, ("measured", "true"))


def segment(res, t0=None, t1=None):
    """Index range ``(i0, i1)`` of the segment ``[t0, t1)``.

    ``t0`` defaults to the last set-pressure change (0 if none), ``t1`` to the end.

    Parameters
    ----------
    res : SimResult
    t0 : float, s, optional
        Start, inside the run: ``t[0] <= t0 < end`` (``end = t[-1] + dt``).
    t1 : float, s, optional
        End, ``t0 < t1 <= end``: a segment that runs past the end of the run is refused
        (a response time would claim a settling that was never observed).

    Returns
    -------
    (int, int)

    Raises
    ------
    TypeError
        ``t0`` or ``t1`` is not a number (a string, a boolean).
    ValueError
        ``t0`` or ``t1`` outside the run, NaN, ``t1 <= t0``, or fewer than 2 samples.
    """
    _check_result(res)
    start, end = float(res.t[0]), float(res.t[-1]) + res.dt
    tol = 1e-9 * res.dt
    if t0 is None:
        steps = _step_instants(res)
        t0 = float(steps[-1]) if steps.size else start
    else:
        t0 = validation.real("t0", t0, unit="s")
        if not start - tol <= t0 < end:
            raise validation.InputValueError(f"t0 = {t0:g} s lies outside the run [{start:g}, {end:g}) s")
    if t1 is None:
        t1 = end
    else:
        t1 = validation.real("t1", t1, unit="s")
        if t1 > end + tol:
            raise validation.InputValueError(f"t1 = {t1:g} s is after the end of the run ({end:g} s)")
        if t1 <= t0:
            raise validation.InputValueError(f"t1 = {t1:g} s must be later than t0 = {t0:g} s")
    i0 = int(np.searchsorted(res.t, t0 - 1e-9))
    i1 = int(np.searchsorted(res.t, t1 - 1e-9))
    if i1 - i0 < 2:
        raise ValueError(f"segment [{t0}, {t1}) s holds fewer than 2 samples")
    return i0, i1


def _signal(res, which):
    return res.y if _signal_name(which) == "measured" else res.p


def _before(res, i0):
    """Set pressures before sample ``i0``: the sample before, or at t = 0 the run's initial pressures
    (``res.p0``, the scenario's; the true ``p[0]`` if unknown: under sensor errors the true start differs)."""
    if i0 > 0:
        return res.r[i0 - 1]
    p0 = getattr(res, "p0", None)
    return res.p[0] if p0 is None else p0


def _step_sizes(res, i0):
    """Set-pressure change at sample ``i0`` (against the sample before)."""
    return res.r[i0] - _before(res, i0)


def response_time(res, *, band_psi=DEFAULT_BAND_PSI, t0=None, t1=None, signal="measured"):
    """Settling time into an absolute band around the final set value, s.

    Parameters
    ----------
    res : SimResult
    band_psi : float, psi
        Half-width of the band (default 0.02 psi).
    t0, t1 : float, s, optional
        Segment (see :func:`segment`).
    signal : {"measured", "true"}

    Returns
    -------
    (4,) or (B, 4) ndarray, s
        ``inf`` where the zone does not settle by ``t1``.
    """
    band_psi = validation.positive("band_psi", band_psi, unit="psi")
    i0, i1 = segment(res, t0, t1)
    y = _signal(res, signal)[i0:i1]
    r_end = res.r[i1 - 1]
    outside = np.abs(y - r_end) > psi_to_kpa(band_psi)
    n = y.shape[0]
    # index of the last sample outside the band (-1 if none)
    rev = outside[::-1]
    any_out = rev.any(axis=0)
    last_out = np.where(any_out, n - 1 - np.argmax(rev, axis=0), -1)
    t_seg = res.t[i0:i1] - res.t[i0]
    tt = np.where(last_out + 1 < n, t_seg[np.minimum(last_out + 1, n - 1)], np.inf)
    stepped = np.abs(_step_sizes(res, i0)) > 0
    return np.where(stepped, tt, np.where(any_out, tt, 0.0))


def rise_time(res, *, t0=None, t1=None, signal="measured", lo=0.1, hi=0.9):
    """10-90 % rise time of the stepped zones, s (``nan`` for the others).

    Parameters
    ----------
    res : SimResult
    t0, t1 : float, s, optional
        Segment (see :func:`segment`).
    signal : {"measured", "true"}
    lo, hi : float
        Fractions of the step, ``0 < lo < hi < 1`` (default 0.1 and 0.9).

    Returns
    -------
    (4,) or (B, 4) ndarray, s
    """
    lo = validation.real("lo", lo, lo=0.0, hi=1.0, lo_open=True, hi_open=True)
    hi = validation.real("hi", hi, lo=0.0, hi=1.0, lo_open=True, hi_open=True)
    if not lo < hi:
        raise validation.InputValueError(f"lo = {lo:g} must be below hi = {hi:g}")
    i0, i1 = segment(res, t0, t1)
    y = _signal(res, signal)[i0:i1]
    start = _before(res, i0)
    dr = res.r[i1 - 1] - start
    with np.errstate(invalid="ignore", divide="ignore"):
        frac = (y - start) / dr
    t_seg = res.t[i0:i1] - res.t[i0]

    def first(mask):
        hit = mask.any(axis=0)
        return np.where(hit, t_seg[np.argmax(mask, axis=0)], np.inf)

    with np.errstate(invalid="ignore"):
        out = first(frac >= hi) - first(frac >= lo)
    return np.where(np.abs(dr) > 0, out, np.nan)


def overshoot(res, *, t0=None, t1=None, signal="measured"):
    """Overshoot beyond the final set value, percent of the step (``nan`` if not stepped)."""
    i0, i1 = segment(res, t0, t1)
    y = _signal(res, signal)[i0:i1]
    start = _before(res, i0)
    r_end = res.r[i1 - 1]
    dr = r_end - start
    sgn = np.sign(dr)
    beyond = np.max(sgn * (y - r_end), axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        pct = 100.0 * np.maximum(beyond, 0.0) / np.abs(dr)
    return np.where(np.abs(dr) > 0, pct, np.nan)


def steady_state_error(res, *, window=1.0, t0=None, t1=None, signal="measured"):
    """``|mean(r - y)|`` over the last ``window`` s of the segment, kPa.

    Parameters
    ----------
    res : SimResult
    window : float, s
        Length of the averaging window, > 0 (at least 2 samples are used).
    t0, t1 : float, s, optional
        Segment (see :func:`segment`).
    signal : {"measured", "true"}

    Returns
    -------
    (4,) or (B, 4) ndarray, kPa
    """
    window = validation.positive("window", window, unit="s")
    i0, i1 = segment(res, t0, t1)
    m = max(2, int(round(window / res.dt)))
    if m > i1 - i0:
        raise validation.InputValueError(f"window = {window:g} s is longer than the segment "
                                         f"({(i1 - i0) * res.dt:g} s)")
    y = _signal(res, signal)[i1 - m:i1]
    return np.abs(np.mean(res.r[i1 - m:i1] - y, axis=0))


def coupling_peak(res, *, t0=None, t1=None, signal="measured"):
    """Largest ``|y - r|`` of the zones not asked to move at ``t0``, kPa (``nan`` for stepped zones)."""
    i0, i1 = segment(res, t0, t1)
    y = _signal(res, signal)[i0:i1]
    dev = np.max(np.abs(y - res.r[i0:i1]), axis=0)
    return np.where(np.abs(_step_sizes(res, i0)) > 0, np.nan, dev)


def iae(res, *, t0=None, t1=None, signal="measured"):
    """Integral of absolute error, kPa s."""
    i0, i1 = segment(res, t0, t1)
    return np.sum(np.abs(res.r[i0:i1] - _signal(res, signal)[i0:i1]), axis=0) * res.dt


def ise(res, *, t0=None, t1=None, signal="measured"):
    """Integral of squared error, kPa^2 s."""
    i0, i1 = segment(res, t0, t1)
    return np.sum((res.r[i0:i1] - _signal(res, signal)[i0:i1]) ** 2, axis=0) * res.dt


def control_effort(res, *, t0=None, t1=None):
    """Total variation of the command over the segment, V."""
    i0, i1 = segment(res, t0, t1)
    return np.sum(np.abs(np.diff(res.u[i0:i1], axis=0)), axis=0)


def compute_time(res):
    """Median and maximum controller step time, s (for the whole batch per step)."""
    _check_result(res)
    if res.step_time is None:
        raise ValueError("the result holds no step times")
    if np.isnan(res.step_time).all():
        raise ValueError("the controller ran inside the compiled engine (simulate(fuse=...)), which times no "
                         "step: simulate with fuse='off' to measure its compute time")
    return {"median": float(np.median(res.step_time)), "max": float(np.max(res.step_time)),
            "p99": float(np.percentile(res.step_time, 99))}


def summary(res, **kw) -> dict:
    """All step metrics of one segment, as a dict of arrays (kPa, s, %, V)."""
    return {
        "response_time_s": response_time(res, **kw),
        "rise_time_s": rise_time(res, **kw),
        "overshoot_pct": overshoot(res, **kw),
        "sse_kpa": steady_state_error(res, **kw),
        "coupling_peak_kpa": coupling_peak(res, **kw),
        "iae_kpa_s": iae(res, **kw),
        "effort_v": control_effort(res, **{k: v for k, v in kw.items() if k in ("t0", "t1")}),
    }


# --- constraint and disturbance metrics (controller comparison, docs/scenarios.md) -------------------------------

#: Limit on the pressure difference across a shared wall, psi (as the MPC's ``dp_max``).
DEFAULT_DP_MAX_PSI = 0.5
#: Upper pressure limit, psi (the diaphragm sensor's 0-5 psi range; the MPC's ``p_max``).
DEFAULT_P_MAX_PSI = 5.0


def _span(res, t0, t1):
    """Index range of ``[t0, t1)`` with ``t0`` defaulting to the start (not the last step)."""
    return segment(_check_result(res), float(res.t[0]) if t0 is None else t0, t1)


def wall_allowance(res, *, dp_max_psi=DEFAULT_DP_MAX_PSI, band_psi=DEFAULT_BAND_PSI):
    """Per-wall differential-pressure allowance of a run, kPa: ``max(dp_max, asked + 2 band)``.

    A schedule may itself ask for a larger difference across a wall than the limit (the
    paper's single-chamber steps hold the neighbour at 3.5 psi against a vented chamber);
    such a wall is then judged against the largest difference ``asked`` that the set points
    (or the initial pressures) ask for, plus both zones' accuracy band (``2 band``: two zones
    each within their band may differ by that much more), so that only transient excess
    beyond the schedule counts.

    Parameters
    ----------
    res : SimResult
    dp_max_psi : float, psi
        The wall limit (default 0.5 psi).
    band_psi : float, psi
        Accuracy band of one zone (default 0.02 psi).

    Returns
    -------
    (3,) or (B, 3) ndarray, kPa
        Walls (1,2), (2,3), (3,4).
    """
    _check_result(res)
    r_dp = np.max(np.abs(np.diff(res.r, axis=-1)), axis=0)
    p0_dp = np.abs(np.diff(_before(res, 0), axis=-1))
    return _allowance(np.maximum(r_dp, p0_dp), dp_max_psi, band_psi)


def _allowance(asked, dp_max_psi, band_psi):
    dp_max_psi = validation.positive("dp_max_psi", dp_max_psi, unit="psi")
    band_psi = validation.positive("band_psi", band_psi, unit="psi")
    return np.where(asked > psi_to_kpa(dp_max_psi), asked + 2.0 * psi_to_kpa(band_psi), psi_to_kpa(dp_max_psi))


def scenario_wall_allowance(scenario, *, dp_max_psi=DEFAULT_DP_MAX_PSI, band_psi=DEFAULT_BAND_PSI):
    """:func:`wall_allowance` from a scenario's schedule, before it is run, kPa.

    The largest difference across each wall that the set points or the initial pressures
    ask for; the same numbers :func:`wall_allowance` gives for a run of the scenario (whose
    first true pressures are ``scenario.p0``). The comparison study gives it to the
    controllers that take a wall limit (the MPC family), so that they are told the limit
    they are judged against.

    Parameters
    ----------
    scenario : Scenario
    dp_max_psi, band_psi : float, psi
        As for :func:`wall_allowance`.

    Returns
    -------
    (3,) ndarray, kPa
        Walls (1,2), (2,3), (3,4).
    """
    if not all(hasattr(scenario, a) for a in ("setpoints", "p0")):
        raise validation.InputTypeError(f"scenario must be a Scenario, got {type(scenario).__name__}")
    r_dp = np.max(np.abs(np.diff(np.asarray(scenario.setpoints, dtype=float), axis=-1)), axis=0)
    p0_dp = np.abs(np.diff(np.asarray(scenario.p0, dtype=float)))
    return _allowance(np.maximum(r_dp, p0_dp), dp_max_psi, band_psi)


def wall_dp_violation(res, *, dp_max_psi=DEFAULT_DP_MAX_PSI, setpoint_aware=True, t0=None, t1=None, signal="true"):
    """Excess of the wall differential pressures ``|p_i - p_(i+1)|`` over the wall limit.

    Parameters
    ----------
    res : SimResult
    dp_max_psi : float, psi
        Wall limit (default 0.5 psi).
    setpoint_aware : bool
        Judge each wall against :func:`wall_allowance` (default) instead of the bare limit.
    t0, t1 : float, s, optional
        Segment (default: the whole run).
    signal : {"true", "measured"}
        Default the true pressures (what the walls feel).

    Returns
    -------
    dict
        ``peak_excess_kpa`` (3,) or (B, 3): largest ``|dp| - allowance``, floored at 0;
        ``time_above_s`` (3,) or (B, 3): samples with ``|dp| > allowance`` times ``dt``.
    """
    dp_max_psi = validation.positive("dp_max_psi", dp_max_psi, unit="psi")
    setpoint_aware = validation.boolean("setpoint_aware", setpoint_aware)
    i0, i1 = _span(res, t0, t1)
    dp = np.abs(np.diff(_signal(res, signal)[i0:i1], axis=-1))
    lim = wall_allowance(res, dp_max_psi=dp_max_psi) if setpoint_aware else np.full(dp.shape[1:],
                                                                                     psi_to_kpa(dp_max_psi))
    excess = dp - lim
    return {"peak_excess_kpa": np.maximum(np.max(excess, axis=0), 0.0),
            "time_above_s": np.sum(excess > 0, axis=0) * res.dt}


def pressure_limit_violation(res, *, p_max_psi=DEFAULT_P_MAX_PSI, t0=None, t1=None, signal="true"):
    """Excess of the chamber pressures over ``p_max`` (default 5 psi).

    Returns
    -------
    dict
        ``peak_excess_kpa`` (4,) or (B, 4): largest ``p - p_max``, floored at 0;
        ``time_above_s`` (4,) or (B, 4): samples above ``p_max`` times ``dt``.
    """
    p_max_psi = validation.positive("p_max_psi", p_max_psi, unit="psi")
    i0, i1 = _span(res, t0, t1)
    excess = _signal(res, signal)[i0:i1] - psi_to_kpa(p_max_psi)
    return {"peak_excess_kpa": np.maximum(np.max(excess, axis=0), 0.0),
            "time_above_s": np.sum(excess > 0, axis=0) * res.dt}


def event_response(res, nominal, *, t_event, band_psi=DEFAULT_BAND_PSI, signal="true"):
    """Effect of a disturbance or fault: the run against its event-free twin, from ``t_event`` on.

    The twin (``nominal``) is the same controller on the same schedule with the same noise
    seed but without the events, so ``dev = y - y_nominal`` is the effect of the event alone
    (set-point moves during the event cancel out).

    Parameters
    ----------
    res, nominal : SimResult
        Same time grid and batch shape.
    t_event : float, s
        Start of the event.
    band_psi : float, psi
        Recovery band (default 0.02 psi, the accuracy specification).
    signal : {"true", "measured"}
        Default the true pressures (a faulty sensor's reading says nothing).

    Returns
    -------
    dict
        ``peak_dev_kpa`` (4,) or (B, 4): ``max |dev|`` after ``t_event``;
        ``recovery_time_s`` (4,) or (B, 4): time from ``t_event`` until ``|dev| <= band`` for
        good (0 if it never leaves the band, ``inf`` if it is outside at the end);
        ``iae_dev_kpa_s`` (4,) or (B, 4): ``int |dev| dt`` after ``t_event``.
    """
    _check_result(res)
    _check_result(nominal, "nominal")
    if res.y.shape != nominal.y.shape or not np.array_equal(res.t, nominal.t):
        raise validation.InputValueError(
            f"the run and its nominal twin must share time grid and batch shape, got y of shape {res.y.shape} "
            f"and {nominal.y.shape}")
    band_psi = validation.positive("band_psi", band_psi, unit="psi")
    t_event = validation.real("t_event", t_event, unit="s")
    i0, i1 = segment(res, t_event, None)
    dev = np.abs(_signal(res, signal)[i0:i1] - _signal(nominal, signal)[i0:i1])
    outside = dev > psi_to_kpa(band_psi)
    n = dev.shape[0]
    rev = outside[::-1]
    last_out = np.where(rev.any(axis=0), n - 1 - np.argmax(rev, axis=0), -1)
    t_seg = res.t[i0:i1] - res.t[i0]
    rec = np.where(last_out < 0, 0.0,
                   np.where(last_out + 1 < n, t_seg[np.minimum(last_out + 1, n - 1)], np.inf))
    return {"peak_dev_kpa": np.max(dev, axis=0), "recovery_time_s": rec, "iae_dev_kpa_s": np.sum(dev, axis=0) * res.dt}


# --- detections and interventions of a safety supervisor (docs/safety.md) ------------------------------------------

#: prefixes of the supervisor's flags: detections, interventions
DETECTION_PREFIX, INTERVENTION_PREFIX = "det_", "act_"


def _flag_names(res, names, prefix):
    if names is None:
        return sorted(n for n in res.flags if n.startswith(prefix))
    unknown = [n for n in names if n not in res.flags]
    if unknown and res.flags:
        raise KeyError(f"flags {unknown} are not in the result; it has {sorted(res.flags)}")
    return [n for n in names if n in res.flags]


def _any_flag(res, names, prefix):
    """(n, [B,] 4) bool: any of the flags ``names`` (default: every flag starting with ``prefix``)."""
    names = _flag_names(res, names, prefix)
    out = np.zeros(res.y.shape, dtype=bool)
    for n in names:
        out |= np.asarray(res.flags[n], dtype=bool)
    return out


def flag_samples(res, names=None, *, prefix=DETECTION_PREFIX, t0=None, t1=None):
    """Samples on which each zone carries any of the flags ``names``.

    Parameters
    ----------
    res : SimResult
    names : sequence of str, optional
        Flag names (default: every flag of the result starting with ``prefix``).
    prefix : str
        ``"det_"`` (detections, default) or ``"act_"`` (interventions).
    t0, t1 : float, s, optional
        Segment (default the whole run).

    Returns
    -------
    (4,) or (B, 4) int ndarray
        0 for a result without such flags.
    """
    i0, i1 = _span(res, t0, t1)
    return np.sum(_any_flag(res, names, prefix)[i0:i1], axis=0)


def alarm_samples(res, names=None, *, prefix=DETECTION_PREFIX, t0=None, t1=None):
    """Samples on which *any* zone carries any of the flags ``names`` (int, or (B,) for a batch).

    On a run without faults every such sample is a false alarm.
    """
    i0, i1 = _span(res, t0, t1)
    return np.sum(np.any(_any_flag(res, names, prefix)[i0:i1], axis=-1), axis=0)


def detection_delay(res, t_start, names=None, *, zones=None):
    """Time from ``t_start`` to the first detection, s.

    Parameters
    ----------
    res : SimResult
    t_start : float, s
        Start of the fault.
    names : sequence of str, optional
        Detection flags (default every ``det_*`` flag of the result).
    zones : sequence of int, optional
        Zones (1-based) whose detections count (default all).

    Returns
    -------
    float or (B,) ndarray, s
        Sample time of the first detection at or after ``t_start``, minus ``t_start``; ``inf`` when
        there is none (and for a result without flags).
    """
    i0, _ = _span(res, t_start, None)
    hit = _any_flag(res, names, DETECTION_PREFIX)[i0:]
    if zones is not None:
        hit = hit[..., [validation.integer("zone", z, lo=1, hi=4) - 1 for z in zones]]
    hit = np.any(hit, axis=-1)
    first = np.argmax(hit, axis=0)
    t = res.t[i0:] - t_start
    return np.where(np.any(hit, axis=0), t[first], np.inf)
