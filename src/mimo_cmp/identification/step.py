"""First-order step-response identification: the paper's method and least squares.

Both fit ``G(s) = K / (T s + 1)`` (optionally with dead time) to the response
``y(t)`` of one chamber to a step of ``u0`` volts applied at ``t_step``.

Checks of the data against the method's own assumptions (each refusal is a
``ValueError`` that names the parameter and the value):

* the response must not move before ``t_step`` (the data before the step must be at
  rest): a ``t_step`` later than the real step puts part of the response into the
  baseline;
* the gain must have the sign of the plant: ``u0`` is the *change* of the command
  (after minus before), so a descending step has ``u0 < 0``; a negative ``K`` (the
  response falls while ``u0 > 0``) is refused unless ``allow_negative_gain=True``;
* the paper's three readings of ``T`` (at ``T/2``, ``T`` and ``2T``) must agree. For a
  first-order response they are equal; a dead time ``theta`` (or a step time given too
  early by ``theta``) turns them into ``T + 2 theta``, ``T + theta``, ``T + theta/2``. Their
  ratio ``max/min`` (``details["T_spread"]``) above ``max_spread`` (default
  :data:`MAX_READING_SPREAD` = 1.75) is refused, with the apparent delay
  ``theta = (T_1/2 - T_2) / 1.5`` (``details["apparent_delay_s"]``) in the message; a
  clearly negative ``theta`` means the response leads ``t_step`` and is refused too.

On the calibrated head the paper's protocol gives spreads of 1.19-1.66 (the valve lag
in front of the chamber and the creep behind it are not first order; the edge chamber,
whose T is shortest, has the largest: the start of its step is also flow-limited by the
recalibrated fill limit, 1.54 with the old one); a 1.5 V step identified with ``t_step`` 0.2 s
early reads 1.95, 0.5 s early 2.5; a 0 -> 8 V step, flow-limited, 1.77 (measured with
``Plant.default()``, seed 0; ``tests/test_identification.py`` checks these limits).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from mimo_cmp import validation
from mimo_cmp.validation import InputValueError, array, real

#: Largest accepted ratio between the paper's T/2, T and 2T readings of T (see the module docstring).
MAX_READING_SPREAD = 1.75

#: Fractions of the final value reached at t = T/2, T and 2T by a first-order response.
PAPER_FRACTIONS = (1.0 - np.exp(-0.5), 1.0 - np.exp(-1.0), 1.0 - np.exp(-2.0))
PAPER_MULTIPLES = (0.5, 1.0, 2.0)


@dataclass(frozen=True)
class StepFit:
    """A first-order model fitted to a step response.

    Attributes
    ----------
    K : float, kPa/V
        Static gain.
    T : float, s
        Time constant.
    theta : float, s
        Dead time (0 unless fitted).
    r2 : float
        Coefficient of determination of the model on the data (1 is perfect).
    nrmse_fit : float, %
        ``100 (1 - ||y - y_model|| / ||y - mean(y)||)`` (100 is perfect).
    method : str
    details : dict
        Method-specific extras (the three T readings, confidence intervals).
    """

    K: float
    T: float
    theta: float = 0.0
    r2: float = float("nan")
    nrmse_fit: float = float("nan")
    method: str = ""
    details: dict = field(default_factory=dict)

    def predict(self, t, u0, *, t_step=0.0, y0=0.0):
        """Model response, kPa, at times ``t`` (s) to a step of ``u0`` V."""
        t = np.asarray(t, dtype=float)
        tau = np.maximum(t - t_step - self.theta, 0.0)
        return y0 + self.K * u0 * (1.0 - np.exp(-tau / self.T))


def _check(t, y, u0, t_step, min_points=20):
    t = array("t", t, (None,), unit="s")
    y = array("y", y, (None,), unit="kPa")
    if t.shape != y.shape:
        raise InputValueError(f"t and y must have the same length, got {t.size} and {y.size}")
    if t.size < min_points:
        raise InputValueError(f"too few samples for a fit ({t.size} < {min_points})")
    if np.any(np.diff(t) <= 0):
        raise InputValueError("t must increase strictly")
    u0 = real("u0", u0, unit="V")
    if u0 == 0:
        raise InputValueError(f"the step amplitude u0 must be non-zero, got {u0}")
    t_step = real("t_step", t_step, unit="s")
    if not t[0] <= t_step < t[-1]:
        raise InputValueError(f"t_step {t_step} s lies outside the data [{t[0]}, {t[-1]}] s")
    return t, y, u0


def _check_options(tail, saturation, max_spread, allow_negative_gain):
    tail = real("tail", tail, lo=0.0, hi=0.5, lo_open=True)
    if saturation is not None:
        sat = array("saturation", saturation, (2,), unit="kPa")
        if not sat[0] < sat[1]:
            raise InputValueError(f"saturation must be a sensor range (lo, hi) with lo < hi, got {sat.tolist()} kPa")
        saturation = (float(sat[0]), float(sat[1]))
    if max_spread is not None:
        max_spread = real("max_spread", max_spread, lo=1.0, lo_open=True, allow_inf=True)
    allow_negative_gain = validation.boolean("allow_negative_gain", allow_negative_gain)
    return tail, saturation, max_spread, allow_negative_gain


def _baseline_and_final(t, y, t_step, tail):
    pre = y[t < t_step]
    y0 = float(np.mean(pre)) if pre.size else float(y[0])
    n_tail = max(3, int(round(tail * np.sum(t >= t_step))))
    final = float(np.mean(y[-n_tail:]))
    return y0, final, n_tail


def _quality(y, y_model):
    res = y - y_model
    ss = np.sum((y - np.mean(y)) ** 2)
    r2 = 1.0 - np.sum(res**2) / ss
    fit = 100.0 * (1.0 - np.sqrt(np.sum(res**2)) / np.sqrt(ss))
    return float(r2), float(fit)


def _noise_level(y):
    """White-noise standard deviation from first differences (insensitive to slow trends)."""
    d = np.diff(y)
    return float(np.median(np.abs(d - np.median(d))) * 1.4826 / np.sqrt(2.0)) if d.size else 0.0


def _validate_response(t, y, t_step, y0, final, n_tail, saturation):
    """Refuse data without a visible, settled, unsaturated step; returns the noise level (kPa)."""
    post = y[t >= t_step]
    tail = y[-n_tail:]
    noise = _noise_level(tail)
    step = final - y0
    if abs(step) <= max(5.0 * noise, 1e-9):
        raise InputValueError(f"no step visible in the data: change {step:.4g} vs noise {noise:.3g}")
    # the response must have settled: the tail may not still be moving (a linear trend over
    # the tail of more than 2 % of the step, beyond what the noise explains, is refused)
    tt = t[-n_tail:]
    slope = np.polyfit(tt - tt[0], tail, 1)[0]
    drift = abs(slope) * (tt[-1] - tt[0])
    drift_noise = noise * np.sqrt(12.0 / n_tail) * 2.0  # ~2 sigma of the fitted trend over the tail
    if drift > 0.02 * abs(step) + drift_noise:
        raise InputValueError(
            f"the response has not settled by the end of the data (drift {drift:.3g} over the last "
            f"{tt[-1] - tt[0]:.3g} s, step {step:.3g}): record longer"
        )
    if saturation is not None:
        lo, hi = saturation
        at_lim = np.mean((post <= lo) | (post >= hi))
        if at_lim > 0.05:
            raise InputValueError("the response is saturated at the sensor range: a fit would be wrong")
    _check_before_step(t, y, t_step, step, noise)
    return noise


def _check_before_step(t, y, t_step, step, noise):
    """The data before ``t_step`` must be at rest: a response that already moves means ``t_step`` is late."""
    pre = y[t < t_step]
    if pre.size < 4:
        return
    ref = float(np.median(pre[: max(2, pre.size // 2)]))
    dev = float(pre[-1] - ref)
    if abs(dev) > max(6.0 * noise, 0.02 * abs(step)):
        raise InputValueError(
            f"t_step = {t_step:g} s: the response already moves before it ({dev:+.3g} kPa, "
            f"{100.0 * dev / step:+.0f} % of the step, by t = {t[t < t_step][-1]:g} s); give the instant "
            "the command changed (the data before it must be at rest)")


def _check_gain(K, u0, step, allow_negative_gain):
    if K < 0 and not allow_negative_gain:
        raise InputValueError(
            f"u0 = {u0:+g} V gives a negative gain K = {K:.4g} kPa/V: the response moves by {step:+.4g} kPa. "
            f"u0 is the change of the command (after minus before), so a descending step has u0 < 0 "
            f"(here u0 = {-u0:+g} V?); pass allow_negative_gain=True if the gain really is negative")


def _check_readings(readings, t_step, dt_data, max_spread):
    """Spread and apparent delay of the three T readings; refuse inconsistent ones (module docstring)."""
    r_half, r_one, r_two = readings
    spread = max(readings) / min(readings)
    delay = (r_half - r_two) / 1.5
    T = float(np.mean(readings))
    shown = ", ".join(f"{r:.3g}" for r in readings)
    if delay < -max(2.0 * dt_data, 0.1 * T):
        raise InputValueError(
            f"t_step = {t_step:g} s: the T/2, T, 2T readings ({shown} s) grow, as if the response started "
            f"{-delay:.3g} s before t_step: the step time is too late (the response starts at about "
            f"{t_step + delay:.3g} s)")
    if max_spread is not None and spread > max_spread:
        raise InputValueError(
            f"the paper's T/2, T, 2T readings of T ({shown} s) disagree by {spread:.2f}x (max_spread = "
            f"{max_spread:g}): the response is not first order from t_step = {t_step:g} s. It behaves as if "
            f"delayed by {delay:.3g} s: if t_step is early, the step starts at about {t_step + delay:.3g} s; "
            "else the response is not first order (a flow-limited large step, a dead time): use a smaller "
            "step, least_squares(..., dead_time=True), or max_spread=None to accept it")
    return spread, delay


def paper_method(t, y, u0, *, t_step=0.0, tail=0.1, saturation=None, max_spread=MAX_READING_SPREAD,
                 allow_negative_gain=False):
    """The paper's identification (its Eqs. (3)-(6)).

    ``K = (p(inf) - p(0)) / u0``; ``T`` is read where the response reaches
    ``1 - e^-1/2``, ``1 - e^-1`` and ``1 - e^-2`` of its change (that is at
    ``T/2``, ``T``, ``2T``), and the three readings are averaged. Crossing
    instants are interpolated linearly between samples.

    Parameters
    ----------
    t : (n,) array_like, s
    y : (n,) array_like, kPa
        Response of the chamber pressure.
    u0 : float, V
        Step of the command: its change, after minus before (negative for a
        descending step), non-zero.
    t_step : float, s
        Instant of the step.
    tail : float
        Fraction of the post-step data averaged as ``p(inf)``, in (0, 0.5].
    saturation : (float, float), optional
        Sensor range (kPa); data stuck at it are refused.
    max_spread : float or None
        Largest accepted ratio between the three readings (default
        :data:`MAX_READING_SPREAD`); ``None`` accepts any (the spread is still
        in ``details``).
    allow_negative_gain : bool
        Accept ``K < 0`` (default: refused, see the module docstring).

    Returns
    -------
    StepFit
        ``details``: ``T_readings`` (s), ``T_spread`` (max/min), ``apparent_delay_s``,
        ``y0`` and ``final`` (kPa).

    Raises
    ------
    ValueError
        No step, too short, not settled, saturated, or NaN data; the response moves
        before ``t_step``; a negative gain; readings that disagree (module docstring).
    TypeError
        A boolean or a string where a number is expected.
    """
    t, y, u0 = _check(t, y, u0, t_step)
    tail, saturation, max_spread, allow_negative_gain = _check_options(tail, saturation, max_spread,
                                                                       allow_negative_gain)
    y0, final, n_tail = _baseline_and_final(t, y, t_step, tail)
    _validate_response(t, y, t_step, y0, final, n_tail, saturation)
    _check_gain((final - y0) / u0, u0, final - y0, allow_negative_gain)
    tt = t[t >= t_step] - t_step
    frac = (y[t >= t_step] - y0) / (final - y0)
    readings = []
    for f, m in zip(PAPER_FRACTIONS, PAPER_MULTIPLES):
        above = np.nonzero(frac >= f)[0]
        if above.size == 0 or above[0] == 0:
            raise InputValueError(f"the response never crosses {f:.3f} of its change (or starts above it at "
                                  f"t_step = {t_step:g} s: is the step time late?)")
        i = above[0]
        t_cross = tt[i - 1] + (f - frac[i - 1]) * (tt[i] - tt[i - 1]) / (frac[i] - frac[i - 1])
        readings.append(t_cross / m)
    spread, delay = _check_readings(readings, t_step, float(np.median(np.diff(t))), max_spread)
    T = float(np.mean(readings))
    K = (final - y0) / u0
    fit = StepFit(K=K, T=T, method="paper T/2,T,2T")
    r2, nf = _quality(y, fit.predict(t, u0, t_step=t_step, y0=y0))
    return StepFit(K=K, T=T, r2=r2, nrmse_fit=nf, method="paper T/2,T,2T",
                   details={"T_readings": readings, "T_spread": spread, "apparent_delay_s": delay, "y0": y0,
                            "final": final})


def least_squares(t, y, u0, *, t_step=0.0, dead_time=False, tail=0.1, saturation=None, confidence=0.95,
                  max_spread=MAX_READING_SPREAD, allow_negative_gain=False):
    """Least-squares first-order (optionally plus dead time) fit with confidence intervals.

    Fits ``y = y0 + K u0 (1 - exp(-(t - t_step - theta) / T))`` (zero before
    the step) to all data, with the baseline ``y0`` fitted jointly.
    Confidence intervals come from the Gauss-Newton covariance (Student t
    quantile) and include the baseline's uncertainty.

    Parameters
    ----------
    t, y, u0, t_step, tail, saturation, allow_negative_gain
        As in :func:`paper_method` (the same checks of the data).
    dead_time : bool
        Also fit a dead time ``theta >= 0``.
    confidence : float
        Level of the intervals in ``details["ci"]``, in (0, 1).
    max_spread : float or None
        As in :func:`paper_method`, whose fit is the starting point; not applied
        with ``dead_time=True`` (the dead time accounts for a delay, or for a step
        time given early).

    Returns
    -------
    StepFit

    Raises
    ------
    ValueError, TypeError
        As :func:`paper_method`; a fit that does not converge or is not identifiable.
    """
    from scipy import optimize, stats

    t, y, u0 = _check(t, y, u0, t_step)
    dead_time = validation.boolean("dead_time", dead_time)
    confidence = real("confidence", confidence, lo=0.0, hi=1.0, lo_open=True, hi_open=True)
    tail, saturation, max_spread, allow_negative_gain = _check_options(tail, saturation, max_spread,
                                                                       allow_negative_gain)
    y0, final, n_tail = _baseline_and_final(t, y, t_step, tail)
    _validate_response(t, y, t_step, y0, final, n_tail, saturation)
    start = paper_method(t, y, u0, t_step=t_step, tail=tail, max_spread=None if dead_time else max_spread,
                         allow_negative_gain=allow_negative_gain)

    def model(tt_, y0_, K, T, theta=0.0):
        return y0_ + K * u0 * (1.0 - np.exp(-np.maximum(tt_ - theta, 0.0) / T))

    # the baseline y0 is fitted jointly (on all data, before and after the step), so that its
    # uncertainty is part of the covariance and of the intervals
    tt = t - t_step
    p0 = [y0, start.K, start.T] + ([0.01 * start.T] if dead_time else [])
    lower = [-np.inf, -np.inf, 1e-6] + ([0.0] if dead_time else [])
    upper = [np.inf, np.inf, np.inf] + ([tt[-1]] if dead_time else [])
    try:
        popt, pcov = optimize.curve_fit(model, tt, y, p0=p0, bounds=(lower, upper), maxfev=5000)
    except (RuntimeError, optimize.OptimizeWarning) as exc:  # pragma: no cover - depends on data
        raise InputValueError(f"least-squares fit did not converge: {exc}") from exc
    if not np.all(np.isfinite(pcov)):
        raise InputValueError("least-squares fit is not identifiable from these data (singular covariance)")
    dof = max(1, y.size - len(popt))
    q = stats.t.ppf(0.5 + confidence / 2.0, dof)
    se = np.sqrt(np.clip(np.diag(pcov), 0, None))
    names = ["y0", "K", "T", "theta"][: len(popt)]
    ci = {n: (float(v - q * s), float(v + q * s)) for n, v, s in zip(names, popt, se)}
    y0 = float(popt[0])
    K, T = float(popt[1]), float(popt[2])
    theta = float(popt[3]) if dead_time else 0.0
    fit = StepFit(K=K, T=T, theta=theta)
    r2, nf = _quality(y, fit.predict(t, u0, t_step=t_step, y0=y0))
    return StepFit(K=K, T=T, theta=theta, r2=r2, nrmse_fit=nf,
                   method="least squares" + (" + dead time" if dead_time else ""),
                   details={"ci": ci, "confidence": confidence, "y0": y0})
