r"""Signals of an identification experiment: the excitation that goes in, the fit of what comes out.

Pure NumPy: nothing here knows the simulator, the plant model or a
controller, so the excitation design and the fit measure can be used on
any data.

Excitation
----------
:func:`excitation`: a random-phase multisine on zippered frequency grids
(each valve its own frequencies in 0.05-5 Hz, so the four inputs are
orthogonal over the record), or a seeded random multi-level signal
("multi-level PRBS": levels held for a whole number of clock periods,
independent per valve). :func:`~mimo_cmp.identification.mimo.identify_mimo`
estimates on a multisine of ``+-0.5 V`` peak around 1 psi (0.69 V: the
largest symmetric amplitude is 0.69 V) and validates on a PRBS. Why this way
round: the shared walls saturate (``tanh`` of the pressure difference over
4.5 kPa), so the best linear approximation of the head depends on the
amplitude *distribution*. A PRBS of the same peak spends most of its time at
large levels (RMS 0.35 V against 0.17 V) and identifies couplings 5-23 % too
small; the multisine's model matches the coupling peaks of small steps
within a few percent, keeps swings of +-5 kPa (several hundred times the
sensor noise), concentrates the power where the chamber and wall dynamics
are, and never reaches the fill/vent limits.

Fit measure
-----------
:func:`nrmse_fit` per channel, in percent. Applied to the **free-run
simulation** of a model (not its one-step prediction, which any model with
the measured past gets right at 10 ms) on a **fresh** data set, it is the
validation of :func:`~mimo_cmp.identification.mimo.identify_mimo`.
"""

from __future__ import annotations

import numpy as np

from mimo_cmp.plants.params import N_ZONES, VALVE_RATED_RANGE_V
from mimo_cmp.validation import array, choice, integer, positive, positive_int, real
from mimo_cmp.validation import seed as _seed

__all__ = ["AMPLITUDE_V", "excitation", "nrmse_fit"]

#: Default excitation amplitude, V (see the module docstring).
AMPLITUDE_V = 0.5
_KINDS = ("prbs", "multisine")


def excitation(kind="prbs", n_samples=6000, dt=0.01, amplitude=AMPLITUDE_V, seed=0, u_op=None, *,
               n_inputs=N_ZONES, clock=0.1, levels=5, f_min=0.05, f_max=5.0, u_range=None):
    """Excitation of all valves at once around an operating command.

    Parameters
    ----------
    kind : {"prbs", "multisine"}
        ``"prbs"``: a random multi-level signal, independent per valve: at
        every clock tick the valve switches, with probability 1/2, to another
        of ``levels`` equally spaced levels in ``[-amplitude, amplitude]``
        (for ``levels=2`` a random binary signal). ``"multisine"``: a sum of
        sines with random phases, frequencies ``k / (n_samples dt)`` in
        ``[f_min, f_max]``, valve ``j`` taking every ``n_inputs``-th
        frequency starting at the ``j``-th (zippered: the inputs are
        orthogonal over the record), scaled to peak ``amplitude``.
    n_samples : int
        Length of the signal (samples).
    dt : float, s
        Sample time.
    amplitude : float, V
        Largest deviation from ``u_op``.
    seed : int
        Seed of the levels/switches (PRBS) or of the phases (multisine).
    u_op : (n_inputs,) array_like, V, optional
        Operating command added to the signal (default 0: a deviation signal).
    n_inputs : int
        Number of valves.
    clock : float, s
        Clock period of the PRBS (a whole number of samples).
    levels : int
        Number of PRBS levels (>= 2).
    f_min, f_max : float, Hz
        Frequency band of the multisine (``f_max`` below Nyquist).
    u_range : (float, float), V, optional
        Range the signal must stay in (checked, not clipped). Default: the
        valves' rated 0..10 V when ``u_op`` is given, no check for a
        deviation signal (``u_op`` omitted).

    Returns
    -------
    (n_samples, n_inputs) ndarray, V
        ``u_op`` plus the excitation.

    Raises
    ------
    TypeError
        A number (or array) that is not one: a string, a boolean.
    ValueError
        Unknown kind, bad sizes, or a signal that leaves ``u_range``.
    """
    kind = choice("kind", kind, _KINDS)
    n_samples = positive_int("n_samples", n_samples)
    n_inputs = positive_int("n_inputs", n_inputs)
    dt = positive("dt", dt, unit="s")
    amplitude = positive("amplitude", amplitude, unit="V")
    op_given = u_op is not None
    u_op = np.zeros(n_inputs) if u_op is None else array("u_op", u_op, (n_inputs,), unit="V")
    rng = np.random.default_rng(_seed("seed", seed))
    if kind == "prbs":
        du = _prbs(rng, n_samples, n_inputs, dt, amplitude, clock, levels)
    else:
        du = _multisine(rng, n_samples, n_inputs, dt, amplitude, f_min, f_max)
    u = u_op + du
    if u_range is None and op_given:
        u_range = VALVE_RATED_RANGE_V
    lo, hi = u_range if u_range is not None else (-np.inf, np.inf)
    if np.any(u < lo) or np.any(u > hi):
        raise ValueError(f"the excitation leaves the valve range [{lo}, {hi}] V "
                         f"(u_op {u_op.tolist()} V +- {amplitude} V): lower the amplitude or move u_op")
    return u


def _prbs(rng, n_samples, n_inputs, dt, amplitude, clock, levels):
    """Random multi-level signal (see :func:`excitation`), ``(n_samples, n_inputs)``, around 0."""
    hold = int(round(positive("clock", clock, unit="s") / dt))
    if hold < 1:
        raise ValueError(f"clock {clock} s is shorter than the sample time {dt} s")
    levels = integer("levels", levels, lo=2)
    grid = np.linspace(-amplitude, amplitude, levels)
    n_ticks = -(-n_samples // hold)
    idx = np.empty((n_ticks, n_inputs), dtype=int)
    idx[0] = rng.integers(0, levels, n_inputs)
    switch = rng.random((n_ticks, n_inputs)) < 0.5
    # another level than the current one, uniformly
    jump = rng.integers(1, levels, (n_ticks, n_inputs))
    for k in range(1, n_ticks):
        idx[k] = np.where(switch[k], (idx[k - 1] + jump[k]) % levels, idx[k - 1])
    return np.repeat(grid[idx], hold, axis=0)[:n_samples]


def _multisine(rng, n_samples, n_inputs, dt, amplitude, f_min, f_max):
    """Zippered random-phase multisine (see :func:`excitation`), ``(n_samples, n_inputs)``, around 0."""
    T = n_samples * dt
    f_min, f_max = real("f_min", f_min, unit="Hz"), real("f_max", f_max, unit="Hz")
    if not 0 < f_min < f_max < 0.5 / dt:
        raise ValueError(f"need 0 < f_min < f_max < Nyquist {0.5 / dt} Hz, got [{f_min}, {f_max}]")
    k_all = np.arange(max(1, int(np.ceil(f_min * T))), int(np.floor(f_max * T)) + 1)
    if k_all.size < n_inputs:
        raise ValueError(f"the record ({T} s) holds fewer than {n_inputs} frequencies in [{f_min}, {f_max}] Hz")
    t = np.arange(n_samples) * dt
    du = np.empty((n_samples, n_inputs))
    for j in range(n_inputs):
        kj = k_all[j::n_inputs]
        phase = rng.uniform(0.0, 2.0 * np.pi, kj.size)
        s = np.cos(2.0 * np.pi * np.outer(t, kj / T) + phase).sum(axis=1)
        du[:, j] = amplitude * s / np.max(np.abs(s))
    return du


def nrmse_fit(y_true, y_model):
    """Normalised fit per channel, percent: ``100 (1 - ||y - yhat|| / ||y - mean(y)||)``.

    100 is a perfect model, 0 is no better than the mean, negative is worse.

    Parameters
    ----------
    y_true, y_model : (n,) or (n, p) array_like
        Measured and modelled outputs (time-major).

    Returns
    -------
    float or (p,) ndarray, %
    """
    y = array("y_true", y_true)
    yh = array("y_model", y_model)
    if y.shape != yh.shape:
        raise ValueError(f"y_true and y_model must have the same shape, got {y.shape} and {yh.shape}")
    if y.ndim not in (1, 2) or y.shape[0] < 2:
        raise ValueError(f"y_true must be (n,) or (n, p) with n >= 2, got shape {y.shape}")
    den = np.linalg.norm(y - y.mean(axis=0), axis=0)
    if np.any(den == 0):
        raise ValueError("y_true is constant on a channel: the fit is undefined")
    out = 100.0 * (1.0 - np.linalg.norm(y - yh, axis=0) / den)
    return float(out) if y.ndim == 1 else out
