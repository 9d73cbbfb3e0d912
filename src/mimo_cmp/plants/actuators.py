"""Actuator (D/A converter, valve range, valve dead band) and sensor (noise, A/D) models.

Both act at the sample instants of the digital controller and are vectorised
over a batch of runs: arrays of shape ``(..., 4)``.
"""

from __future__ import annotations

import numpy as np

from mimo_cmp.plants.params import ActuatorParams, SensorParams


def _quantize(v, lo, hi, bits):
    if bits == 0:
        return v
    step = (hi - lo) / (2**bits - 1)
    return lo + np.round((v - lo) / step) * step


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
    return _quantize(np.minimum(np.maximum(u, act.u_min), act.u_max), act.u_min, act.u_max, act.dac_bits)


class ValveDeadband:
    """Minimum response of the proportional valves.

    The valve keeps its last effective command until the requested command
    differs from it by at least ``deadband`` V; then it jumps to the request.
    State shape ``(..., 4)``.
    """

    def __init__(self, act: ActuatorParams):
        self.deadband = act.deadband
        self.u_eff = None

    def reset(self, u0):
        """Start from the effective command ``u0``, V, shape ``(..., 4)``."""
        self.u_eff = np.array(u0, dtype=float, copy=True)

    def __call__(self, u):
        """Effective valve command for the D/A output ``u``, V."""
        if self.deadband == 0.0:
            self.u_eff = np.array(u, dtype=float, copy=True)
        else:
            move = np.abs(u - self.u_eff) >= self.deadband
            self.u_eff = np.where(move, u, self.u_eff)
        return self.u_eff


def measure(p, noise, sen: SensorParams):
    """Sensor reading of chamber pressures.

    Parameters
    ----------
    p : (..., 4) ndarray, kPa
        True chamber pressures.
    noise : (..., 4) ndarray, kPa
        White noise sample (drawn by the caller from a seeded generator).
    sen : SensorParams

    Returns
    -------
    (..., 4) ndarray, kPa
        Clipped to the measuring range and quantised by the A/D converter.
    """
    return _quantize(np.minimum(np.maximum(p + noise, sen.p_min), sen.p_max), sen.p_min, sen.p_max, sen.adc_bits)
