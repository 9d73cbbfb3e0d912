"""Actuators and sensors at the sample instants: D/A converter, valve resolution and hysteresis, sensor errors.

Both act at the sample instants of the digital controller and are vectorised over a
batch of runs (arrays of shape ``(..., 4)``). Like :func:`mimo_cmp.plants.head.dynamics`,
the models are written once against a small backend shim (:data:`NUMPY_OPS` here,
:func:`casadi_ops` for the simulator's compiled engine, which generates C code from the very
same functions), so the NumPy and the compiled simulator evaluate the same expressions.

The chain, per sample (``docs/model.md`` gives every magnitude and its source):

* **D/A converter** (:func:`saturate_command`): the controller's command clipped to
  ``[u_min, u_max]`` and quantised to ``dac_bits``;
* **valve resolution** (``deadband``): the valve keeps its last effective command until the
  request differs from it by at least ``deadband`` V, then jumps to the request;
* **valve hysteresis** (``hysteresis``): the valve's output follows the effective command on
  the rising branch and lags it by up to ``hysteresis`` V on the falling branch (a play
  operator, ``u_h = clip(u_h, u, u + hysteresis)``); at ``u_min`` the valve vents, whatever
  its history;
* **sensor** (:func:`sensor_reading`): the true pressure with the run's span error, zero
  error and drift (:func:`sensor_errors`), the white noise, clipped to the measuring
  range and quantised by the A/D converter. The channels are tared vented (at atmosphere),
  so the zero error vanishes there and reaches its full size within about a kPa of
  pressure (:data:`TARE_KPA`): a vented chamber reads 0 plus noise.

Quantisers round half up (``floor(x + 0.5)``, identical in NumPy and C).
"""

from __future__ import annotations

import numpy as np

from mimo_cmp.plants.params import ActuatorParams, SensorParams

#: Stream id of the sensor-error draws (a generator of their own, seeded with ``[stream, seed]``), so
#: that drawing them does not shift the white noise of the same seed.
SENSOR_ERROR_STREAM = 0x5E450
#: Pressure scale over which a tared sensor's zero error builds up, kPa: the error is
#: ``zero (1 - exp(-p / TARE_KPA))`` (0 at atmosphere, 97 % of it at 0.5 psi). An assumption: the
#: channels are tared vented, and the error band of the datasheet applies to pressurised readings.
TARE_KPA = 1.0


class _NumpyOps:
    where = staticmethod(np.where)
    fmin = staticmethod(np.minimum)
    fmax = staticmethod(np.maximum)
    floor = staticmethod(np.floor)
    fabs = staticmethod(np.abs)
    exp = staticmethod(np.exp)


class _CasadiOps:
    def __init__(self):
        import casadi as ca

        self.ca = ca

    def where(self, c, a, b):
        return self.ca.if_else(c, a, b)

    def fmin(self, a, b):
        return self.ca.fmin(a, b)

    def fmax(self, a, b):
        return self.ca.fmax(a, b)

    def floor(self, a):
        return self.ca.floor(a)

    def fabs(self, a):
        return self.ca.fabs(a)

    def exp(self, a):
        return self.ca.exp(a)


NUMPY_OPS = _NumpyOps()


def casadi_ops():
    """The CasADi shim of these models (for generated code)."""
    return _CasadiOps()


def quantizer_step(lo, hi, bits) -> float:
    """Step of a ``bits``-bit converter over ``[lo, hi]`` (0: no quantisation)."""
    return 0.0 if bits == 0 else (hi - lo) / (2**bits - 1)


def quantize(v, lo, step, ops=NUMPY_OPS):
    """``lo + floor((v - lo) / step + 0.5) step``: the nearest converter level (``step`` > 0)."""
    return lo + ops.floor((v - lo) / step + 0.5) * step


def _converter(v, lo, hi, step, ops):
    c = ops.fmin(ops.fmax(v, lo), hi)
    if isinstance(step, (int, float, np.floating)):
        return c if step == 0 else quantize(c, lo, step, ops)
    # a symbolic step (generated code: one library for every converter): 0 means no quantisation
    on = step > 0
    return ops.where(on, quantize(c, lo, ops.where(on, step, 1.0), ops), c)


def da_output(u, u_min, u_max, step, ops=NUMPY_OPS):
    """D/A converter: ``u`` clipped to ``[u_min, u_max]``, quantised with ``step`` (V; 0: none)."""
    return _converter(u, u_min, u_max, step, ops)


def saturate_command(u, act: ActuatorParams):
    """Clip a command to the valve range and quantise it as the D/A converter does.

    Parameters
    ----------
    u : (..., 4) array_like, V
    act : ActuatorParams

    Returns
    -------
    (..., 4) ndarray, V
        The command the D/A converter puts out.

    Raises
    ------
    ValueError
        If ``u`` contains NaN or infinity (a controller bug must not reach the valves).
    """
    u = np.asarray(u, dtype=float)
    if not np.isfinite(u).all():
        raise ValueError("valve command contains NaN or inf")
    return da_output(u, act.u_min, act.u_max, quantizer_step(act.u_min, act.u_max, act.dac_bits))


def valve_update(u, u_eff, u_h, *, u_min, deadband, hysteresis, ops=NUMPY_OPS):
    """One sample of the valve's resolution and hysteresis.

    Parameters
    ----------
    u : (..., 4) array, V
        D/A output.
    u_eff : (..., 4) array, V
        Effective command after the resolution (dead band), before this sample.
    u_h : (..., 4) array, V
        Command the valve's output corresponds to (after the hysteresis), before this sample.
    u_min, deadband, hysteresis : float, V

    Returns
    -------
    u_eff, u_h : (..., 4) arrays, V
        The new states; ``u_h`` is what the valve acts on (``p_valve -> K u_h``).
    """
    u_eff = ops.where(ops.fabs(u - u_eff) >= deadband, u, u_eff)
    u_h = ops.fmin(ops.fmax(u_h, u_eff), u_eff + hysteresis)
    u_h = ops.where(u_eff <= u_min, u_eff, u_h)
    return u_eff, u_h


class Valve:
    """The valves' resolution and hysteresis, with their state (NumPy; the simulator's reference path).

    The valve keeps its last effective command until the D/A output differs from it by at
    least ``deadband`` V, then jumps to it; its output then follows that command on the rising
    branch and lags it by up to ``hysteresis`` V on the falling branch (:func:`valve_update`).
    State shape ``(..., 4)``.
    """

    def __init__(self, act: ActuatorParams):
        self.u_min = act.u_min
        self.deadband = act.deadband
        self.hysteresis = act.hysteresis
        self.u_eff = None
        self.u_h = None

    def reset(self, u0):
        """Start at rest on the rising branch at the effective command ``u0``, V, shape ``(..., 4)``."""
        self.u_eff = np.array(u0, dtype=float, copy=True)
        self.u_h = self.u_eff.copy()

    def __call__(self, u):
        """What the valves act on for the D/A output ``u``, V."""
        self.u_eff, self.u_h = valve_update(u, self.u_eff, self.u_h, u_min=self.u_min, deadband=self.deadband,
                                            hysteresis=self.hysteresis)
        return self.u_h


def sensor_errors(seeds, sen: SensorParams, n_zones: int = 4):
    """The sensors' zero offset, span error and drift rate of each run, drawn from its seed.

    Each run draws from ``numpy.random.default_rng([SENSOR_ERROR_STREAM, seed])`` only (a
    stream apart from the white noise of the same seed): the same seed gives the same sensor
    alone and in any batch, and the white noise of a seed is the same with and without errors.

    Parameters
    ----------
    seeds : sequence of int (length B)
    sen : SensorParams

    Returns
    -------
    offset : (B, 4) ndarray, kPa
        The zero error, uniform in ``[-offset_max, offset_max]`` (tared away at atmosphere:
        :func:`sensor_reading`).
    span : (B, 4) ndarray
        Relative span error, uniform in ``[-span_max, span_max]``.
    drift : (B, 4) ndarray, kPa/s
        Drift rate, uniform in ``[-drift_max, drift_max]``.
    """
    draws = np.empty((3, len(seeds), n_zones))
    for b, s in enumerate(seeds):
        draws[:, b, :] = np.random.default_rng([SENSOR_ERROR_STREAM, int(s)]).uniform(-1.0, 1.0, (3, n_zones))
    return draws[0] * sen.offset_max, draws[1] * sen.span_max, draws[2] * sen.drift_max


def sensor_offset(drift, t, extra=None):
    """Additive offset of the reading at time ``t`` (s): the drift since the tare ``drift t`` (kPa), plus an
    event's ``extra`` offset (bias, drift faults)."""
    off = drift * t
    return off if extra is None else off + extra


def zero_error(p, zero, ops=NUMPY_OPS):
    """The tared sensor's zero error at pressure ``p`` (kPa): ``zero (1 - exp(-max(p, 0) / TARE_KPA))``."""
    return zero * (1.0 - ops.exp(-ops.fmax(p, 0.0) * (1.0 / TARE_KPA)))


def sensor_reading(p, noise, *, zero, offset, span, p_min, p_max, step, ops=NUMPY_OPS):
    """The reading ``Q(clip((1 + span) p + zero_error(p) + offset + noise))``, kPa (:func:`measure`)."""
    return _converter(p + span * p + zero_error(p, zero, ops) + offset + noise, p_min, p_max, step, ops)


def held_reading_inverse(y, zero, span, n_iter=6):
    """The true pressure whose noise-free reading is ``y`` (kPa), for the run's ``zero`` and ``span`` errors.

    Solves ``(1 + span) p + zero_error(p) = y`` by fixed-point iteration (the error's slope is at most
    ``|zero| / TARE_KPA``, a few tenths, so 6 iterations reach 1e-5 kPa); ``y <= 0`` gives ``y``.
    """
    y = np.asarray(y, dtype=float)
    p = y.copy()
    for _ in range(n_iter):
        p = (y - zero_error(p, zero)) / (1.0 + span)
    return np.where(y > 0, np.maximum(p, 0.0), y)


def measure(p, noise, sen: SensorParams, *, zero=0.0, offset=0.0, span=0.0):
    """Sensor reading of chamber pressures.

    Parameters
    ----------
    p : (..., 4) ndarray, kPa
        True chamber pressures.
    noise : (..., 4) ndarray, kPa
        White noise sample (drawn by the caller from a seeded generator).
    sen : SensorParams
    zero : (..., 4) array_like, kPa
        The sensor's zero error (:func:`zero_error`); default 0.
    offset : (..., 4) array_like, kPa
        Additive offset at this instant (drift, faults: :func:`sensor_offset`); default 0.
    span : (..., 4) array_like
        The sensor's relative span error; default 0.

    Returns
    -------
    (..., 4) ndarray, kPa
        Clipped to the measuring range and quantised by the A/D converter. A reading at
        ``p_max`` is a saturated sensor: the pressure may be anywhere above it.
    """
    return sensor_reading(p, noise, zero=zero, offset=offset, span=span, p_min=sen.p_min, p_max=sen.p_max,
                          step=quantizer_step(sen.p_min, sen.p_max, sen.adc_bits))
