"""The controller contract shared by every controller in :mod:`mimo_cmp`.

Every controller is a discrete-time feedback law with sample time ``dt``:

* the constructor takes keyword-only hyperparameters and validates them
  (``ValueError`` on bad values);
* ``design(model)`` computes everything derived from a design model and
  returns ``self``;
* ``reset(y0=None, u0=None)`` returns to the initial state; with ``y0`` and
  ``u0`` it starts bumplessly from a plant that is being held at pressures
  ``y0`` by the command ``u0``; reset-then-run reproduces a run bit for bit;
* ``step(y, r) -> u``: measured pressures and references (kPa) in, the
  command actually applied (V, already limited to the valve range) out.
  ``y`` and ``r`` have shape ``(4,)`` for one run or ``(B, 4)`` for a batch
  of independent runs; a controller keeps one internal state per run;
* ``info``: a :class:`StepInfo` record of the last step.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass

import numpy as np

from mimo_cmp.plants.params import VALVE_RATED_RANGE_V


@dataclass(frozen=True)
class StepInfo:
    """What a controller reports about its last step.

    Attributes
    ----------
    saturated : (..., 4) bool ndarray
        Command clipped at a valve limit.
    status : str
        ``"ok"``, or a solver status such as ``"max_iter"``, ``"infeasible"``.
    fallback : bool
        A fallback command was applied instead of the nominal one.
    iterations : int
        Solver iterations (0 for explicit control laws).
    solve_time : float, s
        Wall time of the step's computation.
    """

    saturated: np.ndarray
    status: str = "ok"
    fallback: bool = False
    iterations: int = 0
    solve_time: float = 0.0


class Controller(abc.ABC):
    """Base class of the controller contract (see the module docstring).

    Parameters
    ----------
    dt : float, s
        Sample time.
    u_min, u_max : float, V
        Command limits (inside the valves' rated 0..10 V).
    """

    #: short registry name, set by subclasses
    name = "controller"

    def __init__(self, *, dt: float = 0.01, u_min: float = 0.0, u_max: float = 10.0):
        dt = float(dt)
        if not np.isfinite(dt) or dt <= 0:
            raise ValueError(f"dt must be a positive number of seconds, got {dt}")
        lo, hi = VALVE_RATED_RANGE_V
        if not (lo <= u_min < u_max <= hi):
            raise ValueError(f"command limits must satisfy {lo} <= u_min < u_max <= {hi} V, got [{u_min}, {u_max}]")
        self.dt = dt
        self.u_min = float(u_min)
        self.u_max = float(u_max)
        self._info = None

    def design(self, model=None):
        """Compute what depends on a design model; returns ``self``."""
        return self

    @abc.abstractmethod
    def reset(self, *, y0=None, u0=None) -> None:
        """Back to the initial state (optionally bumpless at ``y0`` kPa, ``u0`` V)."""

    @abc.abstractmethod
    def step(self, y, r):
        """One sample: ``y``, ``r`` in kPa, shape ``(4,)`` or ``(B, 4)``; returns ``u`` in V."""

    @property
    def info(self) -> StepInfo | None:
        """Record of the last step (``None`` before the first step)."""
        return self._info

    def hyperparameters(self) -> dict:
        """The constructor's hyperparameters, for manifests."""
        return {"dt": self.dt, "u_min": self.u_min, "u_max": self.u_max}

    @staticmethod
    def _check_io(y, r):
        y = np.asarray(y, dtype=float)
        r = np.asarray(r, dtype=float)
        if y.shape[-1:] != (4,) or y.ndim > 2:
            raise ValueError(f"y must have shape (4,) or (B, 4), got {y.shape}")
        if r.shape != y.shape:
            r = np.broadcast_to(r, y.shape) if r.shape == (4,) else r
            if r.shape != y.shape:
                raise ValueError(f"r must have the shape of y {y.shape}, got {r.shape}")
        if not np.isfinite(y).all():
            raise ValueError("measurement y contains NaN or inf")
        if not np.isfinite(r).all():
            raise ValueError("reference r contains NaN or inf")
        return y, r


class OpenLoop(Controller):
    """Open-loop command schedule (for step tests and identification).

    Parameters
    ----------
    times : (m,) array_like, s
        Switching instants, increasing, the first one 0.
    commands : (m, 4) array_like, V
        Command held from each switching instant on.
    dt : float, s
    """

    name = "open_loop"

    def __init__(self, *, times, commands, dt=0.01, u_min=0.0, u_max=10.0):
        from mimo_cmp.sim.scenario import check_schedule

        super().__init__(dt=dt, u_min=u_min, u_max=u_max)
        times, commands = check_schedule(times, commands, "commands")
        self.times = times
        self.commands = commands
        self._k = 0

    def reset(self, *, y0=None, u0=None):
        self._k = 0
        self._info = None

    def step(self, y, r):
        y, r = self._check_io(y, r)
        from mimo_cmp.sim.scenario import schedule_value

        u = np.clip(np.broadcast_to(schedule_value(self.times, self.commands, self._k * self.dt, self.dt), y.shape),
                    self.u_min, self.u_max)
        self._k += 1
        sat = (u <= self.u_min) | (u >= self.u_max)
        self._info = StepInfo(saturated=sat)
        return u
