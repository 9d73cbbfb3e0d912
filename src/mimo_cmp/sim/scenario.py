"""Scenarios: what the head is asked to do in one closed-loop run."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from mimo_cmp import validation
from mimo_cmp.schedule import check_schedule, schedule_value
from mimo_cmp.units import psi_to_kpa


@dataclass(frozen=True, eq=False)
class Scenario:
    """A closed-loop experiment: setpoint schedule, initial pressures, noise seed.

    Parameters
    ----------
    duration : float, s
        Length of the run (from t = 0), a whole number of samples ``dt``.
    times : (m,) array_like, s
        Instants at which the set pressures change; first entry 0, increasing, none
        after the last sample instant (a change there would never happen).
    setpoints : (m, 4) array_like, kPa
        Set pressure of each zone from each instant on (held until the next);
        gauge, >= 0. A single row may be given as a ``(4,)`` vector.
    p0 : (4,) array_like, kPa
        Chamber pressures at t = 0; the plant starts at equilibrium there and
        the controller starts bumplessly (see ``Controller.reset``).
    seed : int
        Seed of the sensor noise (the only random element of a run).
    dt : float, s
        Controller sample time.
    name : str
        Identifier used in tables.
    events : sequence of Event, optional
        Disturbances and faults during the run (:mod:`mimo_cmp.sim.events`); each starts
        at or before the last sample.

    Raises
    ------
    ValueError
        Wrong shapes (never flattened), NaN, negative pressures, times that do not start
        at 0 or do not increase, a change or an event after the last sample, a duration
        that is not a whole number of samples.
    TypeError
        Booleans or strings where numbers are expected, a name that is not a string,
        events that are not :class:`~mimo_cmp.sim.events.Event` objects.
    """

    duration: float
    times: np.ndarray
    setpoints: np.ndarray
    p0: np.ndarray = field(default_factory=lambda: np.zeros(4))
    seed: int = 0
    dt: float = 0.01
    name: str = "scenario"
    events: tuple = ()

    def __post_init__(self):
        from mimo_cmp.sim.events import check_events

        dur = validation.positive("duration", self.duration, unit="s")
        dt = validation.real("dt", self.dt, lo=0.0, lo_open=True, hi=dur, unit="s")
        n = dur / dt
        if abs(n - round(n)) > 1e-6:
            raise validation.InputValueError(
                f"duration = {dur:g} s is not a whole number of samples of dt = {dt:g} s ({n:.6g} samples): "
                f"the run would stop at {int(n) * dt:g} s; give a multiple of dt")
        last = (round(n) - 1) * dt  # the last sample instant: a change after it never happens
        eps = 1e-9 * dt
        times = validation.array("times", self.times, (None,), unit="s")
        if times.size == 0 or times[0] != 0.0:
            raise validation.InputValueError(f"times must start at 0 s, got {_short(times)}")
        if np.any(np.diff(times) <= 0):
            raise validation.InputValueError(f"times must increase strictly, got {_short(times)}")
        if times[-1] > last + eps:
            raise validation.InputValueError(
                f"times: a set-point change at t = {times[-1]:g} s never happens: the last sample of the "
                f"scenario is at {last:g} s (duration {dur:g} s, dt {dt:g} s)")
        sp = self.setpoints
        if times.size == 1 and np.ndim(sp) == 1:
            sp = [sp]  # one row may be given as a (4,) vector
        sp = validation.array("setpoints", sp, (times.size, 4), unit="kPa")
        times, sp = check_schedule(times, sp, "setpoints")
        if np.any(sp < 0):
            raise validation.InputValueError(
                f"setpoints must be >= 0 kPa (gauge): the valves cannot draw vacuum, got {_short(sp)}")
        p0 = validation.array("p0", self.p0, (4,), lo=0.0, unit="kPa")
        seed = validation.seed("seed", self.seed)
        name = validation.text("name", self.name)
        events = check_events(self.events)
        for e in events:
            if e.t_start > last + eps:
                raise validation.InputValueError(
                    f"events: {e!r} starts at t_start = {e.t_start:g} s, after the end of the scenario (its last "
                    f"sample is at {last:g} s, duration {dur:g} s): it would never happen")
        for key, v in (("duration", dur), ("dt", dt), ("times", times), ("setpoints", sp), ("p0", p0),
                       ("seed", int(seed)), ("name", name), ("events", events)):
            if isinstance(v, np.ndarray):
                v.setflags(write=False)
            object.__setattr__(self, key, v)

    @property
    def n_steps(self) -> int:
        """Number of controller samples."""
        return int(round(self.duration / self.dt))

    def time(self) -> np.ndarray:
        """Sample instants ``k * dt``, s, shape ``(n_steps,)``."""
        return np.arange(self.n_steps) * self.dt

    def reference(self, t=None) -> np.ndarray:
        """Set pressures at the instants ``t`` (default: the samples), kPa, ``(n, 4)``."""
        return schedule_value(self.times, self.setpoints, self.time() if t is None else t, self.dt)

    def with_seed(self, seed: int) -> "Scenario":
        """Same scenario, other noise seed."""
        return Scenario(self.duration, self.times, self.setpoints, self.p0, seed, self.dt, self.name, self.events)

    def to_dict(self) -> dict:
        """Plain description for manifests (kPa, s)."""
        return {
            "name": self.name,
            "duration_s": self.duration,
            "dt_s": self.dt,
            "times_s": self.times.tolist(),
            "setpoints_kpa": self.setpoints.tolist(),
            "p0_kpa": self.p0.tolist(),
            "seed": self.seed,
            "events": [e.to_dict() for e in self.events],
        }

    @classmethod
    def step_psi(cls, *, before_psi, after_psi, t_step=0.0, duration=5.0, seed=0, dt=0.01, name="step", events=()):
        """A single step of the set pressures, given in psi.

        Parameters
        ----------
        before_psi, after_psi : (4,) array_like, psi
            Set pressures (and, for ``before``, the initial pressures), gauge, >= 0.
        t_step : float, s
            When the step happens (0: the plant starts at ``before`` and the
            step is applied at the first sample); before the end of the scenario.
        duration, dt : float, s
            Length of the run and sample time (see :class:`Scenario`).
        seed : int
        name : str
        events : sequence of Event, optional

        Returns
        -------
        Scenario

        Raises
        ------
        ValueError
            A pressure of another shape than ``(4,)``, negative or NaN; ``t_step`` negative
            or at or after ``duration`` (the step would never happen).
        TypeError
            A boolean or a string where a number is expected.
        """
        before = validation.array("before_psi", before_psi, (4,), lo=0.0, unit="psi")
        after = validation.array("after_psi", after_psi, (4,), lo=0.0, unit="psi")
        duration = validation.positive("duration", duration, unit="s")
        t_step = validation.nonnegative("t_step", t_step, unit="s")
        if t_step >= duration:
            raise validation.InputValueError(
                f"t_step = {t_step:g} s is at or after the end of the scenario (duration {duration:g} s): "
                "the step would never happen")
        before, after = psi_to_kpa(before), psi_to_kpa(after)
        if t_step == 0:
            return cls(duration, [0.0], [after], p0=before, seed=seed, dt=dt, name=name, events=events)
        return cls(duration, [0.0, t_step], [before, after], p0=before, seed=seed, dt=dt, name=name, events=events)


def _short(a) -> str:
    """An array for a message, shortened."""
    text = repr(np.asarray(a).tolist())
    return text if len(text) <= 80 else text[:77] + "..."
