r"""Gain-scheduled linear designs: LQI and dynamic decouplers designed on a grid of operating points.

The fixed designs (:class:`~mimo_cmp.controllers.lqi.LQI`,
:class:`~mimo_cmp.controllers.decoupling.DynamicDecoupler`) are designed at one linearisation of
the head (1.5 psi in every zone), where the shared walls deflect steeply. Away from it the walls
saturate (``tanh``) and the coupling is much weaker than that model says. The scheduled designs
here are the same controllers, designed on the **design head** linearised on a grid of operating
points and interpolated at the current one.

Grid (:data:`SCHEDULE_GRID_PSI`)
    Every combination of per-zone chamber pressures ``0, 0.5, ..., 5`` psi (``11^4`` equilibria of
    the design head; 5 psi is the MPCs' pressure limit). A design is computed the first time the
    schedule needs it and kept (a grid point is a pure function of the head and its pressures, so
    this is the same controller as with the whole grid precomputed; :meth:`precompute` does that).

Scheduling variable: the **set point** ``r`` of each run
    The operating point a loop is driven to and held at; the scenarios' set points are piecewise
    constant, so the gains change only when the set point does, never with the measurement noise
    or inside a transient (scheduling on a fast variable that the loop itself moves can destabilise
    a loop whose frozen-point designs are all stable; a set point is the classical slow scheduling
    variable). On the paper's protocol (single-chamber steps with the neighbours at 3.5 psi), the
    gains are those of the end point from the first sample on, where the walls next to the stepped
    chamber sit on their supports during the whole move. Set points outside the grid are clamped to
    it; a zero set pressure is a grid value (the vented chamber).

Interpolation
    Multilinear over the 16 corners of the grid cell of ``r`` (corners of weight 0 skipped: a set
    point on the grid uses that grid point's design exactly). Interpolated are the design's
    matrices (LQI: the discrete model ``A``, ``B``, the gains ``Kx``, ``Kz``, the Kalman gain ``L``;
    decoupler: the precompensator's state-space matrices, whose states are copies of the head's
    states in every design, so the realisations are alike). An interpolated design whose loop is not
    stable on its interpolated model (LQI: spectral radius of the state feedback; decoupler: of the
    precompensator) is replaced by the design of the nearest grid point, and counted
    (:attr:`counters` ``["nearest"]``).

Switching (bumpless, integrators consistent)
    When a run's set point changes, the new design takes over the running states:

    * LQI: the design's operating point is the design head's equilibrium at ``r`` (``p = r``,
      ``u = r / K``); the state estimate is carried over in absolute terms (re-expressed about the new
      operating point) and the integrators are re-scaled so that their command ``Kz z`` is unchanged;
    * decouplers: the loop integrators (kPa of demand) are kept; the precompensator's states keep their
      distance from the steady state of the integrators' demand (each design has its own steady state:
      its walls deflect differently), so a switch at steady state changes no command (every design's
      steady-state gain is the same ``1/K``); the loop gains are the fixed design's (tuned once, behind
      the nominal decoupler: the decoupled loops have unit steady-state gain at every grid point).

    At the first step of a run the design for its set point is installed and then the bumpless
    ``reset(y0, u0)`` of the fixed design applies.

Each run keeps its own fixed-design controller (one per batch member, so that each run can have
its own set point), stepped by the fixed design's own ``step``: the control law, anti-windup,
integral separation and venting rules are exactly the fixed designs'.
"""

from __future__ import annotations

import itertools
from collections import Counter

import numpy as np

from mimo_cmp import validation
from mimo_cmp.controllers.base import Capabilities, LoopedController, MemberStep
from mimo_cmp.controllers.decoupling import (
    DYNAMIC_KINDS,
    STABILITY_MARGIN,
    DynamicDecoupler,
    Precompensator,
    discrete_design_model,
)
from mimo_cmp.controllers.lqi import LQI, closed_loop_radius
from mimo_cmp.controllers.pi import PAPER_TABLE2
from mimo_cmp.plants import head as _head
from mimo_cmp.plants.linear import INPUT_NAMES, OUTPUT_NAMES, LinearModel
from mimo_cmp.plants.params import N_ZONES, HeadParams, Plant
from mimo_cmp.units import psi_to_kpa

__all__ = ["SCHEDULE_GRID_PSI", "OperatingGrid", "HeadLinearizer", "ScheduledLQI", "ScheduledDecoupler"]

#: Per-zone chamber pressures of the schedule's grid, psi (every combination is a design point).
SCHEDULE_GRID_PSI = tuple(float(v) for v in np.round(np.arange(0.0, 5.0 + 1e-9, 0.5), 10))


class OperatingGrid:
    """A tensor grid of chamber pressures (the same values in every zone) and multilinear interpolation.

    Parameters
    ----------
    values_psi : sequence of float, psi
        Increasing, at least two, ``>= 0``.
    """

    def __init__(self, values_psi=SCHEDULE_GRID_PSI):
        v = validation.array("grid_psi", values_psi, (None,), lo=0.0, unit="psi")
        if v.size < 2 or np.any(np.diff(v) <= 0):
            raise ValueError(f"grid_psi must hold at least two increasing pressures (psi), got {v.tolist()}")
        self.values_psi = tuple(float(x) for x in v)
        self.values_kpa = psi_to_kpa(np.asarray(v))

    def point(self, index) -> np.ndarray:
        """Chamber pressures (4,) kPa of the grid point ``index`` (4 ints)."""
        return self.values_kpa[np.asarray(index)]

    def corners(self, p_kpa):
        """The grid points around ``p_kpa`` (4,) kPa with their multilinear weights (zero weights left out).

        Pressures outside the grid are clamped to it.

        Returns
        -------
        list of (tuple of 4 int, float)
            Grid indices and weights (summing to 1).
        """
        g = self.values_kpa
        p = np.clip(np.asarray(p_kpa, dtype=float), g[0], g[-1])
        lo = np.clip(np.searchsorted(g, p, side="right") - 1, 0, g.size - 2)
        t = (p - g[lo]) / (g[lo + 1] - g[lo])
        out = []
        for bits in itertools.product((0, 1), repeat=N_ZONES):
            b = np.array(bits)
            w = float(np.prod(np.where(b == 1, t, 1.0 - t)))
            if w > 1e-12:
                out.append((tuple(int(i) for i in lo + b), w))
        total = sum(w for _, w in out)
        return [(i, w / total) for i, w in out]

    def nearest(self, p_kpa):
        """Index (4 ints) of the grid point nearest to ``p_kpa`` in every zone."""
        g = self.values_kpa
        return tuple(int(np.argmin(np.abs(g - v))) for v in np.asarray(p_kpa, dtype=float))


class HeadLinearizer:
    """Linearisations of a head at its equilibria, with the Jacobian function built once.

    The numbers are those of :func:`mimo_cmp.plants.linear.linearize` (the same CasADi expressions
    of :func:`mimo_cmp.plants.head.casadi_dynamics` at the same equilibrium), without building a
    CasADi function per point.

    Parameters
    ----------
    head : HeadParams
    """

    def __init__(self, head: HeadParams):
        import casadi as ca

        self.head = head
        f = _head.casadi_dynamics(head)
        xs = ca.SX.sym("x", _head.NX)
        us = ca.SX.sym("u", N_ZONES)
        dx = f(xs, us)
        self._jac = ca.Function("head_jacobians", [xs, us], [ca.jacobian(dx, xs), ca.jacobian(dx, us)])
        C = np.zeros((N_ZONES, _head.NX))
        C[:, _head.SL_P] = np.eye(N_ZONES)
        self._C = C

    def model(self, p_kpa) -> LinearModel:
        """The continuous linearisation at the equilibrium holding ``p_kpa`` (4,) kPa (as ``linearize(head, p)``)."""
        x0, u0 = _head.steady_state(np.asarray(p_kpa, dtype=float), self.head)
        A, B = self._jac(x0, u0)
        return LinearModel(A=A.full(), B=B.full(), C=self._C, D=np.zeros((N_ZONES, N_ZONES)),
                           state_names=_head.STATE_NAMES, input_names=INPUT_NAMES, output_names=OUTPUT_NAMES,
                           x_op=x0, u_op=u0, y_op=x0[_head.SL_P])


def _head_of(head):
    if head is None:
        head = Plant.default().head
    head = head.head if isinstance(head, Plant) else head
    if not isinstance(head, HeadParams):
        raise TypeError(f"head must be a HeadParams or a Plant, got {type(head).__name__}")
    return head


class _Scheduled(LoopedController):
    """Shared machinery: grid, lazily designed grid points, interpolated designs per set point, members.

    Subclasses implement :meth:`_point_design` (the design of one grid point), :meth:`_blend` (the
    interpolated design for a set point, or ``None`` if it is not stable), :meth:`_new_member` and
    :meth:`_switch` (install a design into a member's controller).
    """

    capabilities = Capabilities(batched=False, cost="fast")

    def __init__(self, *, head=None, grid_psi=SCHEDULE_GRID_PSI, dt=0.01, u_min=0.0, u_max=10.0):
        super().__init__(dt=dt, u_min=u_min, u_max=u_max)
        self.head = _head_of(head)
        self.grid = OperatingGrid(grid_psi)
        self.grid_psi = self.grid.values_psi
        self._lin = None
        self.counters = Counter()

    def _designed(self) -> bool:
        return self._lin is not None

    def design(self, model=None):
        """Prepare the schedule on the design head (grid points are designed when first needed).

        ``model`` must be ``None``: the models are the head's linearisations on the grid.
        """
        if model is not None:
            raise TypeError(f"{type(self).__name__} is designed on its head's linearisations over a grid "
                            f"(give the design head as head=...), not on one model; got {type(model).__name__}")
        self._lin = HeadLinearizer(self.head)
        self._points = {}  # grid index -> design of that point
        self._at = {}  # set point (bytes) -> design for it
        self._restart()
        return self

    def precompute(self):
        """Design every grid point now (the schedule is the same; this only moves the cost). Returns ``self``."""
        if not self._designed():
            self.design()
        n = len(self.grid.values_psi)
        for idx in itertools.product(range(n), repeat=N_ZONES):
            self._point(idx)
        return self

    def reset(self, *, y0=None, u0=None):
        super().reset(y0=y0, u0=u0)
        self.counters = Counter()

    def _point(self, idx):
        d = self._points.get(idx)
        if d is None:
            d = self._points[idx] = self._point_design(self._lin.model(self.grid.point(idx)))
            self.counters["grid_points_designed"] += 1
        return d

    def design_at(self, r):
        """The (interpolated) design for set point ``r`` (4,) kPa, cached per set point."""
        r = np.asarray(r, dtype=float)
        key = r.tobytes()
        d = self._at.get(key)
        if d is None:
            corners = self.grid.corners(r)
            parts = [(self._point(i), w) for i, w in corners]
            d = self._blend(parts, r) if len(parts) > 1 else self._blend(parts, r, exact=True)
            if d is None:  # the interpolated loop is not stable on its interpolated model
                self.counters["nearest"] += 1
                d = self._blend([(self._point(self.grid.nearest(r)), 1.0)], r, exact=True)
            self._at[key] = d
        return d

    def _init_member(self, b, y):
        y0, u0 = self._member_start(b, y)
        return {"ctrl": self._new_member(), "key": None, "y0": y0, "u0": u0}

    def _step_member(self, m, y, r):
        key = r.tobytes()
        if key != m["key"]:
            first = m["key"] is None
            self._switch(m["ctrl"], self.design_at(r), first)
            if first:
                m["ctrl"].reset(y0=m["y0"], u0=m["u0"])
            else:
                self.counters["switches"] += 1
            m["key"] = key
        u = m["ctrl"].step(y, r)
        return MemberStep(u, "ok", False, 0, 0.0, 0.0, False)

    @staticmethod
    def _weighted(parts, field):
        out = None
        for d, w in parts:
            v = w * np.asarray(d[field] if isinstance(d, dict) else getattr(d, field))
            out = v if out is None else out + v
        return out

    def design_info(self) -> dict:
        return {"schedule": "set point r per run, multilinear interpolation over the grid cell of r",
                "grid_psi": list(self.grid_psi),
                "grid_points": f"{len(self.grid_psi)}^4, each designed when first needed"}


class ScheduledLQI(_Scheduled):
    """LQI (:class:`~mimo_cmp.controllers.lqi.LQI`) scheduled on the set point over a grid of linearisations.

    Parameters
    ----------
    head : HeadParams or Plant, optional
        The design head (default ``Plant.default().head``).
    grid_psi : sequence of float, psi
        Per-zone pressures of the grid (default :data:`SCHEDULE_GRID_PSI`).
    q_y, q_i, r_u, w_u, w_x, v_y :
        As :class:`~mimo_cmp.controllers.lqi.LQI` (the same weights at every grid point).
    dt, u_min, u_max : see :class:`~mimo_cmp.controllers.base.Controller`.
    """

    name = "lqi_scheduled"

    def __init__(self, *, head=None, grid_psi=SCHEDULE_GRID_PSI, q_y=1.0, q_i=30.0, r_u=0.3, w_u=0.2, w_x=0.01,
                 v_y=0.0138, dt=0.01, u_min=0.0, u_max=10.0):
        super().__init__(head=head, grid_psi=grid_psi, dt=dt, u_min=u_min, u_max=u_max)
        self._proto = LQI(q_y=q_y, q_i=q_i, r_u=r_u, w_u=w_u, w_x=w_x, v_y=v_y, dt=dt, u_min=u_min, u_max=u_max)
        for k in ("q_y", "q_i", "r_u", "w_u", "w_x", "v_y"):
            setattr(self, k, getattr(self._proto, k))

    def _lqi_hyperparameters(self):
        return {k: getattr(self, k) for k in ("q_y", "q_i", "r_u", "w_u", "w_x", "v_y", "dt", "u_min", "u_max")}

    def _point_design(self, model):
        md = discrete_design_model(model, self.dt)
        Kx, Kz, L = self._proto.gains(md)
        return {"A": md.A, "B": md.B, "Kx": Kx, "Kz": Kz, "L": L}

    def _blend(self, parts, r, exact=False):
        A, B = self._weighted(parts, "A"), self._weighted(parts, "B")
        Kx, Kz, L = (self._weighted(parts, k) for k in ("Kx", "Kz", "L"))
        # operating point: the design head's equilibrium at the set point (clamped to the grid)
        g = self.grid.values_kpa
        p = np.clip(r, g[0], g[-1])
        x_op, u_op = _head.steady_state(p, self.head)
        md = LinearModel(A=A, B=B, C=self._lin._C, D=np.zeros((N_ZONES, N_ZONES)), dt=self.dt,
                         state_names=_head.STATE_NAMES, input_names=INPUT_NAMES, output_names=OUTPUT_NAMES,
                         x_op=x_op, u_op=u_op, y_op=p)
        if not exact and not closed_loop_radius(md, Kx, Kz, self.dt) < 1.0:
            return None
        return LQI(**self._lqi_hyperparameters()).install(md, Kx, Kz, L)

    def _new_member(self):
        return LQI(**self._lqi_hyperparameters())

    #: what a design installs into an LQI (the rest is its running state)
    _DESIGN = ("Kx", "Kz", "L", "_Tx", "_Tu", "model", "_y_op", "_u_op", "_Kz_inv", "_zbound", "_Sz")

    def _switch(self, c, d, first):
        old_model, old_Kz = c.model, c.Kz if c.model is not None else None
        for k in self._DESIGN:
            setattr(c, k, getattr(d, k))
        if first or c._xh is None:
            return
        # the estimate in absolute terms, about the new operating point; the integrators' command kept
        c._xh = c._xh + (old_model.x_op - d.model.x_op)
        c._z = (old_Kz @ c._z.T).T @ d._Kz_inv.T if c._z.ndim > 1 else d._Kz_inv @ (old_Kz @ c._z)

    def hyperparameters(self) -> dict:
        return {"head": self.head, "grid_psi": list(self.grid_psi), **self._lqi_hyperparameters()}


class ScheduledDecoupler(_Scheduled):
    """A dynamic decoupler (:class:`~mimo_cmp.controllers.decoupling.DynamicDecoupler`) scheduled on the set point.

    The decoupler is designed at every grid point (normalised to unit loop gain, as the fixed one) and
    interpolated; the loop gains are fixed (give the fixed design's tuned gains: the registry does).

    Parameters
    ----------
    head : HeadParams or Plant, optional
        The design head (default ``Plant.default().head``).
    grid_psi : sequence of float, psi
    kind : {"ideal", "simplified", "inverted"}
    kp, ki, separation, separation_abs, valve_gain :
        As :class:`~mimo_cmp.controllers.decoupling.PrecompensatedPI`.
    dt, u_min, u_max : see :class:`~mimo_cmp.controllers.base.Controller`.
    """

    name = "dynamic_scheduled"

    def __init__(self, *, head=None, grid_psi=SCHEDULE_GRID_PSI, kind="ideal", kp=PAPER_TABLE2["kp"],
                 ki=PAPER_TABLE2["ki"], separation=1.35, separation_abs=0.05, valve_gain=10.0, dt=0.01, u_min=0.0,
                 u_max=10.0):
        super().__init__(head=head, grid_psi=grid_psi, dt=dt, u_min=u_min, u_max=u_max)
        if kind not in DYNAMIC_KINDS:
            raise ValueError(f"kind must be one of {DYNAMIC_KINDS}, got {kind!r}")
        self.kind = kind
        self._proto = DynamicDecoupler(kind=kind, kp=kp, ki=ki, separation=separation, separation_abs=separation_abs,
                                       valve_gain=valve_gain, dt=dt, u_min=u_min, u_max=u_max)
        self.kp, self.ki = self._proto.kp, self._proto.ki
        self.separation, self.separation_abs = self._proto.separation, self._proto.separation_abs
        self.valve_gain = self._proto.valve_gain
        self.name = f"dynamic_{kind}_scheduled"

    def _dd_hyperparameters(self):
        return {"kind": self.kind, "kp": self.kp.tolist(), "ki": self.ki.tolist(), "separation": self.separation,
                "separation_abs": self.separation_abs, "valve_gain": self.valve_gain, "dt": self.dt,
                "u_min": self.u_min, "u_max": self.u_max}

    def _point_design(self, model):
        return DynamicDecoupler(**self._dd_hyperparameters()).design(model).pre

    def _blend(self, parts, r, exact=False):
        pre = Precompensator(**{k: self._weighted(parts, k) for k in ("A", "Bv", "Bu", "Cx", "Dv")}, kind=self.kind)
        if not exact and not pre.spectral_radius() < STABILITY_MARGIN:
            return None
        return pre

    def _new_member(self):
        return DynamicDecoupler(**self._dd_hyperparameters())

    def _switch(self, c, pre, first):
        old = c.pre
        c._set_structure(np.eye(N_ZONES), pre)
        if first or c._X is None or old is None:
            return
        # the integrators (kPa of demand) carry over; the decoupler states keep their distance from the
        # steady state of the demand the integrators hold (the designs' steady states differ: their walls
        # deflect differently), so at steady state the switch changes nothing (u = M v, M the same 1/K)
        v = c._integ
        c._X = c._X + pre.steady_state(v) - old.steady_state(v)

    def hyperparameters(self) -> dict:
        return {"head": self.head, "grid_psi": list(self.grid_psi), **self._dd_hyperparameters()}
