"""Piecewise-constant schedules (set pressures over time, open-loop commands): checks and lookup.

A schedule is a pair ``times`` ``(m,)`` s (from 0, strictly increasing) and ``values``
``(m, 4)``: the value from each switching time on, held until the next. Used by the
scenarios (:mod:`mimo_cmp.sim.scenario`) and by controllers that read a schedule (the
open-loop controller, the MPC's reference preview), so it sits below both.
"""

from __future__ import annotations

import numpy as np

from mimo_cmp import validation


def check_schedule(times, values, name):
    """Validate a piecewise-constant schedule: ``times`` (m,) from 0, increasing; ``values`` (m, 4) finite.

    Returns the two as float arrays. ``times`` must be 1-D and ``values`` ``(m, 4)`` (a single
    row may be a ``(4,)`` vector); another shape, booleans or strings are refused
    (:mod:`mimo_cmp.validation`), never flattened.
    """
    times = np.array(validation.array("times", times, (None,), unit="s"))
    if np.ndim(values) == 1 and times.size == 1:
        values = [values]  # one row may be given as a (4,) vector
    values = np.array(validation.array(name, values, (times.size, 4), finite=False))
    if times.size == 0 or times[0] != 0.0 or np.any(np.diff(times) <= 0):
        raise ValueError("times must start at 0 and increase strictly")
    if not (np.isfinite(values).all() and np.isfinite(times).all()):
        raise ValueError(f"{name} and times must be finite (no NaN)")
    return times, values


def schedule_value(times, values, t, dt):
    """Value of a piecewise-constant schedule at the instants ``t`` (held from each switching time on).

    A switching time counts from the sample it falls on (up to ``1e-9 dt`` of rounding).
    """
    idx = np.searchsorted(times, np.asarray(t, dtype=float) + 1e-9 * dt, side="right") - 1
    return values[np.clip(idx, 0, None)]
