"""The controller contract shared by every controller in :mod:`mimo_cmp`.

Every controller is a discrete-time feedback law with sample time ``dt``:

* the constructor takes keyword-only hyperparameters and validates them
  (``ValueError`` on bad values); :meth:`Controller.hyperparameters` returns
  exactly those keyword arguments, so ``type(c)(**c.hyperparameters())``
  rebuilds the controller (:func:`clone`); what a design computed is described
  by :meth:`Controller.describe`, apart from the hyperparameters;
* ``design(model)`` computes everything derived from a design model and
  returns ``self``;
* ``reset(y0=None, u0=None)`` returns to the initial state; with ``y0`` and
  ``u0`` it starts bumplessly from a plant that is being held at pressures
  ``y0`` by the command ``u0``; reset-then-run reproduces a run bit for bit;
* ``step(y, r) -> u``: measured pressures and references (kPa) in, the
  command actually applied (V, already limited to the valve range) out.
  ``y`` and ``r`` have shape ``(4,)`` for one run or ``(B, 4)`` for a batch
  of independent runs; a controller keeps one internal state per run;
* ``info``: a :class:`StepInfo` record of the last step;
* ``capabilities``: a :class:`Capabilities` record that every driver reads
  (batched or looped, which settings a driver may pass per scenario, a cost
  class); no driver looks at module names or probes attributes.

:class:`LoopedController` is the base of the controllers that solve one
problem per batch member (the MPC family): it owns the member loop, the
batch-size check and the assembly of :class:`LoopedStepInfo`. The executable
form of the contract is :func:`mimo_cmp.controllers.checks.check_controller`.
"""

from __future__ import annotations

import abc
import inspect
import math
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from mimo_cmp.plants.params import VALVE_RATED_RANGE_V
from mimo_cmp.schedule import check_schedule, schedule_value

__all__ = ["COST_CLASSES", "Capabilities", "StepInfo", "LoopedStepInfo", "MemberStep", "Controller",
           "LoopedController", "OpenLoop", "clone"]

#: Cost classes, cheapest first: compute time of one step for one batch member (order of magnitude,
#: measured on a 2-core machine in ``docs/mpc.md``). Drivers use them to budget Monte Carlo runs
#: (:mod:`mimo_cmp.evaluation.montecarlo`) and tests to shorten scenarios.
COST_CLASSES = {
    "negligible": "explicit law, < 10 us per step for a whole batch",
    "fast": "one small QP per member, < 0.1 ms per member step",
    "moderate": "one QP per member, 0.1-1 ms per member step",
    "slow": "1-10 ms per member step",
    "very_slow": "> 10 ms per member step (an NLP per step)",
}


@dataclass(frozen=True)
class Capabilities:
    """What a controller tells the drivers about itself.

    Attributes
    ----------
    batched : bool
        ``step`` vectorises over a batch of runs (``True``), or it solves one problem per batch
        member in a loop (``False``: a driver runs such a controller one scenario at a time, so that
        its statuses and step times belong to one run).
    settings : frozenset of str
        Hyperparameters that a driver may set per scenario to tell the controller the limits the
        scenario is judged against (``"dp_max"``: the wall differential-pressure limit, kPa;
        ``"p_max"``: the chamber pressure limit, kPa). A controller without such limits has none.
    cost : str
        One of :data:`COST_CLASSES`.
    feedback : bool
        The controller acts on the reading (``True``), so a run that starts at ``p0`` starts where
        the loop holds the *reading* at ``p0``; ``False`` for an open-loop schedule, which holds
        the chambers by its command alone (the true pressure is ``p0``).
    """

    batched: bool = True
    settings: frozenset = field(default_factory=frozenset)
    cost: str = "negligible"
    feedback: bool = True

    def __post_init__(self):
        if not isinstance(self.batched, bool):
            raise TypeError(f"batched must be True or False, got {self.batched!r}")
        object.__setattr__(self, "settings", frozenset(self.settings))
        if not all(isinstance(s, str) for s in self.settings):
            raise TypeError(f"settings must be names (str), got {sorted(map(repr, self.settings))}")
        if self.cost not in COST_CLASSES:
            raise ValueError(f"cost must be one of {', '.join(COST_CLASSES)}, got {self.cost!r}")
        if not isinstance(self.feedback, bool):
            raise TypeError(f"feedback must be True or False, got {self.feedback!r}")

    def to_dict(self) -> dict:
        return {"batched": self.batched, "settings": sorted(self.settings), "cost": self.cost,
                "feedback": self.feedback}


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
    flags : dict of str -> (..., 4) bool ndarray, optional
        Per-zone events of the step that a wrapper reports (a safety supervisor's detections and
        interventions, by name); the simulator records each one into ``SimResult.flags``.
    """

    saturated: np.ndarray
    status: str = "ok"
    fallback: bool = False
    iterations: int = 0
    solve_time: float = 0.0
    flags: dict | None = None


def _plain(v):
    """A hyperparameter value as the constructor takes it back (arrays as lists)."""
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, np.generic):
        return v.item()
    return v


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
    #: what the drivers may assume (see :class:`Capabilities`); subclasses override
    capabilities = Capabilities()

    def __init__(self, *, dt: float = 0.01, u_min: float = 0.0, u_max: float = 10.0):
        from mimo_cmp import validation

        dt = validation.positive("dt", dt, unit="s")
        u_min = validation.real("u_min", u_min, unit="V")
        u_max = validation.real("u_max", u_max, unit="V")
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

    def engine_kernel(self, ref):
        """This controller's step in a form the compiled engine runs inside its own loop, or ``None``.

        A controller that returns a kernel (the paper's PI:
        :meth:`~mimo_cmp.controllers.pi.IntegralSeparationPI.engine_kernel`) is stepped by
        :func:`~mimo_cmp.sim.simulator.simulate` in C for large batches, with the same numbers as
        :meth:`step`; the kernel's ``finish()`` leaves the controller's state as :meth:`step` would.
        The default is ``None``: :meth:`step` is called every sample.

        Parameters
        ----------
        ref : (n, B, 4) ndarray, kPa
            Set pressures of every sample and run.
        """
        return None

    @classmethod
    def hyperparameter_names(cls) -> tuple:
        """Names of the constructor's keyword arguments, following ``**kw`` up the class hierarchy."""
        names = []
        for klass in cls.__mro__:
            init = klass.__dict__.get("__init__")
            if init is None:
                continue
            params = inspect.signature(init).parameters.values()
            names += [p.name for p in params if p.kind is p.KEYWORD_ONLY and p.name not in names]
            if not any(p.kind is p.VAR_KEYWORD for p in params):
                break
        return tuple(names)

    def hyperparameters(self) -> dict:
        """Exactly the constructor's keyword arguments, so that ``type(self)(**hp)`` rebuilds it.

        The default reads the attribute of the same name for each of
        :meth:`hyperparameter_names`; a subclass that stores a hyperparameter
        elsewhere overrides this. What a design computed goes to :meth:`describe`.
        """
        return {n: _plain(getattr(self, n)) for n in self.hyperparameter_names()}

    def design_info(self) -> dict:
        """Descriptive extras of the design (matrices, singular values, the control law in words)."""
        return {}

    def describe(self) -> dict:
        """Everything a manifest records: class, name, hyperparameters, capabilities, design extras."""
        return {"class": type(self).__name__, "name": self.name, "hyperparameters": self.hyperparameters(),
                "capabilities": self.capabilities.to_dict(), "design": self.design_info()}

    @staticmethod
    def _check_shapes(y, r):
        """``(y, r)`` as float arrays of shape ``(4,)`` or ``(B, 4)``, ``r`` broadcast to ``y``; ``ValueError``
        otherwise (values are not checked: see :meth:`_check_io`)."""
        y = np.asarray(y, dtype=float)
        r = np.asarray(r, dtype=float)
        if y.shape[-1:] != (4,) or y.ndim > 2:
            raise ValueError(f"y must have shape (4,) or (B, 4), got {y.shape}")
        if r.shape != y.shape:
            r = np.broadcast_to(r, y.shape) if r.shape == (4,) else r
            if r.shape != y.shape:
                raise ValueError(f"r must have the shape of y {y.shape}, got {r.shape}")
        return y, r

    @staticmethod
    def _check_io(y, r):
        y, r = Controller._check_shapes(y, r)
        # one product for the usual case: a NaN or inf anywhere in y or r makes y . r non-finite (inf * 0
        # is NaN); the exact checks only then (they also pass an overflow of huge finite values)
        if not math.isfinite(y @ r if y.ndim == 1 else float(np.vdot(y, r))):
            if not np.isfinite(y).all():
                raise ValueError("measurement y contains NaN or inf")
            if not np.isfinite(r).all():
                raise ValueError("reference r contains NaN or inf")
        return y, r


def clone(controller: Controller, **changes) -> Controller:
    """A new, undesigned controller with the same hyperparameters (some ``changes`` applied).

    Parameters
    ----------
    controller : Controller
    **changes
        Hyperparameters to change (names of :meth:`Controller.hyperparameter_names`).

    Returns
    -------
    Controller
        ``type(controller)(**{**controller.hyperparameters(), **changes})`` with the same
        ``name``; call ``design(model)`` on it as on the original.
    """
    hp = controller.hyperparameters()
    unknown = set(changes) - set(hp)
    if unknown:
        raise TypeError(f"{type(controller).__name__} has no hyperparameter(s) {sorted(unknown)}; "
                        f"it has: {', '.join(hp)}")
    out = type(controller)(**{**hp, **changes})
    out.name = controller.name
    return out


@dataclass(frozen=True)
class LoopedStepInfo(StepInfo):
    """:class:`StepInfo` of a :class:`LoopedController`, plus per-batch-member details.

    ``status`` and ``fallback`` summarise the batch (the first member that is
    not ``"ok"``; any fallback). ``iterations`` is the largest over the
    batch, ``solve_time`` the total of the solver calls.

    Attributes
    ----------
    statuses : tuple of str
        Status of each batch member.
    fallbacks : (B,) bool ndarray
    slack : (B,) ndarray, kPa
        Largest slack of each member's solution (0: output limits met by the plan; NaN: no plan).
    reference_clipped : (B,) bool ndarray
        The member's set pressure (or its preview) was not admissible.
    """

    statuses: tuple = ()
    fallbacks: np.ndarray | None = None
    slack: np.ndarray | None = None
    reference_clipped: np.ndarray | None = None


class MemberStep(NamedTuple):
    """What :meth:`LoopedController._step_member` returns for one batch member.

    A named tuple (built once per member and step: cheaper than a frozen dataclass).

    Attributes
    ----------
    u : (4,) ndarray, V
        Command applied.
    status : str
    fallback : bool
    iterations : int
    solve_time : float, s
    slack : float, kPa
    clipped : bool
        The set pressure was replaced by the closest admissible one.
    saturated : (4,) bool ndarray, optional
        Command at a valve limit (``None``: the loop works it out from ``u``).
    """

    u: np.ndarray
    status: str
    fallback: bool
    iterations: int
    solve_time: float
    slack: float
    clipped: bool
    saturated: np.ndarray | None = None


#: read-only one-member flags shared by the records of one-run steps (never written: safe to share)
_ONE_FALSE = np.zeros(1, dtype=bool)
_ONE_FALSE.setflags(write=False)
_ONE_TRUE = np.ones(1, dtype=bool)
_ONE_TRUE.setflags(write=False)


def _looped_info(sat, status, fallback, iterations, solve_time, statuses, fallbacks, slacks, clipped, single):
    """A :class:`LoopedStepInfo`, built without the frozen dataclass's per-field ``__setattr__`` (once per step).

    The same record as ``LoopedStepInfo(...)`` with these fields (``flags`` ``None``); the loop makes one
    per sample, and the frozen ``__init__`` costs a few microseconds of a 30-microsecond step.
    """
    info = object.__new__(LoopedStepInfo)
    info.__dict__.update(saturated=sat[0] if single else sat, status=status, fallback=fallback,
                         iterations=iterations, solve_time=solve_time, flags=None, statuses=statuses,
                         fallbacks=fallbacks, slack=slacks, reference_clipped=clipped)
    return info


class LoopedController(Controller):
    """Base of the controllers that solve one problem per batch member (MPC, NMPC, ...).

    It owns the member loop: ``reset`` stores the bumpless start, the first
    ``step`` builds one member state per run (:meth:`_init_member`), every
    ``step`` calls :meth:`_step_member` for each member, checks that the
    batch size did not change, and assembles :class:`LoopedStepInfo`.
    Subclasses implement :meth:`_designed`, :meth:`_init_member` and
    :meth:`_step_member`.

    Call order. ``reset`` or ``step`` before ``design`` calls :meth:`_design_on_demand`: by
    default ``design()`` (for controllers whose design needs no argument, e.g. the NMPC on its
    head); a controller whose design needs a model overrides it to raise ``RuntimeError``
    (the linear MPC: its design model is never chosen silently). A ``step`` without a
    ``reset`` since the controller was built or (re)designed starts cleanly from that first
    measurement, exactly as ``reset()`` without a bumpless start would: no stale state from
    an earlier run, no ``AttributeError``.
    """

    capabilities = Capabilities(batched=False, cost="moderate")

    def __init__(self, **kw):
        super().__init__(**kw)
        self._members = []
        self._k = 0
        self._y0 = None
        self._u0 = None
        self._started = False

    @abc.abstractmethod
    def _designed(self) -> bool:
        """Whether :meth:`design` has run."""

    def _design_on_demand(self) -> None:
        """Called by ``reset``/``step`` before any ``design``: designs with no argument (override to refuse)."""
        self.design()

    def _restart(self) -> None:
        """Forget the run (a subclass's ``design`` calls it): the next ``step`` starts from its measurement."""
        self._members = []
        self._started = False

    @abc.abstractmethod
    def _init_member(self, b, y):
        """State of batch member ``b`` at its first step (``y``: the whole first measurement (B, 4))."""

    @abc.abstractmethod
    def _step_member(self, m, y, r) -> MemberStep:
        """One step of member state ``m``: ``y``, ``r`` (4,) kPa."""

    def _start(self, y0, u0):
        """Bumpless start values, kept for :meth:`_init_member` (``None``: not given)."""
        self._y0 = None if y0 is None else np.array(y0, dtype=float)
        self._u0 = None if u0 is None else np.clip(np.array(u0, dtype=float), self.u_min, self.u_max)

    def _member_start(self, b, y):
        """``(y0, u0)`` of member ``b``: the bumpless start, else the first reading and ``u_min``."""
        u0 = self._u0 if self._u0 is not None else np.full(4, self.u_min)
        u0 = u0[b] if u0.ndim == 2 else u0
        y0 = self._y0 if self._y0 is not None else y
        y0 = y0[b] if y0.ndim == 2 else y0
        return y0, u0

    def _one_run_info(self, o, single):
        """The :class:`LoopedStepInfo` of a one-run step whose member record is ``o`` (:class:`MemberStep`; ``single``:
        the step was given ``(4,)`` arrays, else ``(1, 4)``), built without the frozen dataclass's per-field
        ``__setattr__`` (as :func:`_looped_info`)."""
        u = o.u
        sat = o.saturated if o.saturated is not None else (u <= self.u_min + 1e-9) | (u >= self.u_max - 1e-9)
        info = object.__new__(LoopedStepInfo)
        info.__dict__.update(saturated=sat if single else sat[None, :], status=o.status,
                             fallback=bool(o.fallback), iterations=o.iterations, solve_time=o.solve_time,
                             flags=None, statuses=(o.status,), fallbacks=_ONE_TRUE if o.fallback else _ONE_FALSE,
                             slack=np.array([o.slack], dtype=float),
                             reference_clipped=_ONE_TRUE if o.clipped else _ONE_FALSE)
        return info

    def reset(self, *, y0=None, u0=None):
        """Back to the initial state; bumpless at pressures ``y0`` (kPa) held by ``u0`` (V)."""
        if not self._designed():
            self._design_on_demand()
        self._start(y0, u0)
        self._k = 0
        self._members = []
        self._info = None
        self._started = True

    def step(self, y, r):
        y, r = self._check_io(y, r)
        if not self._started or not self._designed():
            # no reset() since the controller was built or designed: start from this measurement
            self.reset()
            self._started = True  # (also for a subclass whose reset() does not call this one's)
        single = y.ndim == 1
        B = 1 if single else y.shape[0]
        if not self._members:
            self._members = [self._init_member(b, y[None, :] if single else y) for b in range(B)]
        elif len(self._members) != B:
            raise ValueError(f"batch size changed from {len(self._members)} to {B} without reset()")
        if B == 1:  # one run (the drivers' case): no batch arrays to fill
            o = self._step_member(self._members[0], y if single else y[0], r if single else r[0])
            self._k += 1
            u = o.u
            self._info = self._one_run_info(o, single)
            return u.copy() if single else u[None, :].copy()
        Y, R = y, r
        U = np.empty((B, 4))
        statuses, fallbacks = [], np.zeros(B, bool)
        slacks, clipped = np.zeros(B), np.zeros(B, bool)
        iters, t_solve = 0, 0.0
        for b in range(B):
            o = self._step_member(self._members[b], Y[b], R[b])
            U[b] = o.u
            statuses.append(o.status)
            fallbacks[b], slacks[b], clipped[b] = o.fallback, o.slack, o.clipped
            iters = max(iters, o.iterations)
            t_solve += o.solve_time
        self._k += 1
        bad = [s for s in statuses if s != "ok"]
        sat = (U <= self.u_min + 1e-9) | (U >= self.u_max - 1e-9)
        self._info = _looped_info(sat, bad[0] if bad else "ok", bool(fallbacks.any()), iters, t_solve,
                                  tuple(statuses), fallbacks, slacks, clipped, single)
        return U[0] if single else U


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
    capabilities = Capabilities(feedback=False)

    def __init__(self, *, times, commands, dt=0.01, u_min=0.0, u_max=10.0):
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
        u = np.clip(np.broadcast_to(schedule_value(self.times, self.commands, self._k * self.dt, self.dt), y.shape),
                    self.u_min, self.u_max)
        self._k += 1
        sat = (u <= self.u_min) | (u >= self.u_max)
        self._info = StepInfo(saturated=sat)
        return u
