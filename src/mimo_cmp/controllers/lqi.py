r"""LQI: linear-quadratic regulator with integral action and a Kalman filter.

The classical optimal-control baseline, designed on a linear design model
``x+ = Phi x + Gamma du``, ``dy = C x`` (zero-order hold at ``dt``, deviation
variables about the model's operating point).

* Integrators of the zone errors, ``z+ = z + dt (y - r)`` (kPa s).
* Gain ``[Kx Kz]`` from the discrete algebraic Riccati equation of the
  augmented system ``(x, z)`` with cost
  ``sum dy' Qy dy + z' Qz z + du' R du``, ``Qy = q_y I``, ``Qz = q_i I``,
  ``R = r_u I``.
* Reference feed-forward: the steady state ``(x_s, u_s)`` that holds ``r``
  on the model, so that ``u = u_s - Kx (x_hat - x_s) - Kz z``; the
  integrators only remove the model's steady-state mismatch.
* Kalman filter (steady-state, filter form) for ``x_hat``, with process
  noise ``w_u`` (V, on the inputs, plus a small ``w_x`` on every state) and
  measurement noise ``v_y`` (kPa). It is driven by the **applied**
  (saturated) command, so the estimate stays right when the valves
  saturate.
* Anti-windup: conditional integration (zone ``i``'s integrator is frozen
  when an actuator is saturated and integrating would push it further,
  judged from ``Kz``), and a clamp of ``|Kz z|`` to the valve range.
* Zero set pressure: the zone's valve is vented (``u_min``), as in the
  paper's PI, and its integrator is frozen.
* Bumpless reset: ``x_hat = x_s(y0)`` and ``z`` such that ``u = u0``. Without a bumpless
  start (``reset()``, or a ``step`` right after ``design`` without any ``reset``) the
  estimate and the integrators start at zero (the design model's operating point).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg

from mimo_cmp import validation
from mimo_cmp.controllers.base import Controller, StepInfo
from mimo_cmp.controllers.decoupling import discrete_design_model

__all__ = ["LQI", "LQIStepInfo", "closed_loop_radius"]


@dataclass(frozen=True)
class LQIStepInfo(StepInfo):
    """:class:`StepInfo` plus which integrators moved."""

    integrating: np.ndarray | None = None


def closed_loop_radius(md, Kx, Kz, dt):
    """Spectral radius of the LQI state feedback ``u = -Kx x - Kz z`` on the discrete model ``md``.

    The augmented plant ``(x, z)``, ``z+ = z + dt C x`` (the integrators of the output error); below 1:
    the loop is stable on ``md`` (with the state known).
    """
    n, p = md.n_states, md.n_outputs
    Aa = np.block([[md.A, np.zeros((n, p))], [dt * md.C, np.eye(p)]])
    Ba = np.vstack([md.B, np.zeros((p, md.n_inputs))])
    return float(np.max(np.abs(np.linalg.eigvals(Aa - Ba @ np.hstack([Kx, Kz])))))


def _positive(name, v, allow_zero=False):
    return validation.real(name, v, lo=0.0, lo_open=not allow_zero)


class LQI(Controller):
    """LQR with integral action and a steady-state Kalman filter.

    Parameters
    ----------
    q_y : float, 1/kPa^2
        Weight of the output deviations.
    q_i : float, 1/(kPa s)^2
        Weight of the integrated errors.
    r_u : float, 1/V^2
        Weight of the command deviations.
    w_u : float, V
        Process noise std on the inputs (Kalman filter), per sample.
    w_x : float
        Process noise std on every state (robustness to model error).
    v_y : float, kPa
        Measurement noise std (Kalman filter).
    dt, u_min, u_max : see :class:`~mimo_cmp.controllers.base.Controller`.
    """

    name = "lqi"

    def __init__(self, *, q_y=1.0, q_i=30.0, r_u=0.3, w_u=0.2, w_x=0.01, v_y=0.0138, dt=0.01, u_min=0.0,
                 u_max=10.0):
        super().__init__(dt=dt, u_min=u_min, u_max=u_max)
        self.q_y = _positive("q_y", q_y, allow_zero=True)
        self.q_i = _positive("q_i", q_i)
        self.r_u = _positive("r_u", r_u)
        self.w_u = _positive("w_u", w_u)
        self.w_x = _positive("w_x", w_x, allow_zero=True)
        self.v_y = _positive("v_y", v_y)
        self.model = None
        self.reset()

    def design(self, model):
        """Gains and estimator for a linear design model (continuous, or discrete at ``dt``); returns ``self``."""
        md = discrete_design_model(model, self.dt)
        return self.install(md, *self.gains(md))

    def gains(self, md):
        """The LQR gains ``Kx`` (4, n), ``Kz`` (4, 4) and the Kalman gain ``L`` (n, 4) of a discrete model.

        Parameters
        ----------
        md : LinearModel
            Discrete at ``dt``, 4 inputs, 4 outputs.

        Raises
        ------
        ValueError
            If a Riccati equation has no stabilising solution, or the closed loop on ``md`` is unstable.
        """
        if md.n_inputs != 4 or md.n_outputs != 4:
            raise ValueError("LQI drives the 4x4 head: the design model must have 4 inputs and 4 outputs")
        Phi, Gam, C = md.A, md.B, md.C
        n, m = Gam.shape
        p = C.shape[0]
        Aa = np.block([[Phi, np.zeros((n, p))], [self.dt * C, np.eye(p)]])
        Ba = np.vstack([Gam, np.zeros((p, m))])
        Qa = scipy.linalg.block_diag(self.q_y * C.T @ C + 1e-9 * np.eye(n), self.q_i * np.eye(p))
        R = self.r_u * np.eye(m)
        try:
            S = scipy.linalg.solve_discrete_are(Aa, Ba, Qa, R)
        except (np.linalg.LinAlgError, ValueError) as exc:
            raise ValueError(f"LQI design failed (Riccati equation): {exc}") from None
        K = np.linalg.solve(R + Ba.T @ S @ Ba, Ba.T @ S @ Aa)
        rho = closed_loop_radius(md, K[:, :n], K[:, n:], self.dt)
        if not rho < 1:
            raise ValueError(f"LQI closed loop on the design model is unstable (spectral radius {rho})")
        # Kalman filter (filter form): x_{k|k} = x_{k|k-1} + L (y - C x_{k|k-1})
        Qw = self.w_u ** 2 * Gam @ Gam.T + self.w_x ** 2 * np.eye(n)
        Rv = self.v_y ** 2 * np.eye(p)
        Pp = scipy.linalg.solve_discrete_are(Phi.T, C.T, Qw, Rv)
        L = Pp @ C.T @ np.linalg.inv(C @ Pp @ C.T + Rv)
        return K[:, :n], K[:, n:], L

    def install(self, md, Kx, Kz, L):
        """Use the gains ``Kx``, ``Kz``, ``L`` with the discrete model ``md`` (its operating point, targets).

        What :meth:`design` does after :meth:`gains`; a gain-scheduled LQI
        (:class:`~mimo_cmp.controllers.scheduled.ScheduledLQI`) installs interpolated gains with it.
        Resets the controller (a step without ``reset`` starts from its first measurement). Returns ``self``.
        """
        Phi, Gam, C = md.A, md.B, md.C
        n, m = Gam.shape
        p = C.shape[0]
        self.Kx, self.Kz, self.L = np.asarray(Kx, dtype=float), np.asarray(Kz, dtype=float), np.asarray(L, dtype=float)
        # steady-state targets: [Phi - I, Gam; C, 0] [x; u] = [0; dy]
        M = np.block([[Phi - np.eye(n), Gam], [C, np.zeros((p, m))]])
        T = np.linalg.pinv(M)[:, n:]  # (n + m, p)
        self._Tx, self._Tu = T[:n], T[n:]
        self.model = md
        self._y_op, self._u_op = md.y_op, md.u_op
        self._Kz_inv = np.linalg.pinv(self.Kz)
        umax = max(abs(self.u_min), abs(self.u_max))
        self._zbound = np.abs(self._Kz_inv) @ np.full(m, 2 * umax)
        colmax = np.max(np.abs(self.Kz), axis=0, keepdims=True)
        self._Sz = np.where(np.abs(self.Kz) >= 0.01 * colmax, np.sign(-self.Kz), 0.0)  # du_j/dz_i sign
        self.reset()  # a step without reset() starts from its first measurement
        return self

    def reset(self, *, y0=None, u0=None):
        self._y0 = None if y0 is None else np.asarray(y0, dtype=float)
        self._u0 = None if u0 is None else np.clip(np.asarray(u0, dtype=float), self.u_min, self.u_max)
        self._xh = None
        self._z = None
        self._info = None

    def _start(self, shape):
        n = self.model.n_states
        B = shape[:-1]
        if self._y0 is not None and self._u0 is not None:
            dy = np.broadcast_to(self._y0, shape) - self._y_op
            xs = dy @ self._Tx.T
            us = dy @ self._Tu.T + self._u_op
            self._xh = np.array(xs, dtype=float, copy=True)
            self._z = np.array((us - np.broadcast_to(self._u0, shape)) @ self._Kz_inv.T, copy=True)
        else:
            self._xh = np.zeros(B + (n,))
            self._z = np.zeros(shape)

    def step(self, y, r):
        if self.model is None:
            raise RuntimeError("LQI: call design(model) before reset/step")
        y, r = self._check_io(y, r)
        if self._xh is None:
            self._start(y.shape)
        md = self.model
        dy = y - self._y_op
        # measurement update of the prediction x_{k|k-1}
        xf = self._xh + (dy - self._xh @ md.C.T) @ self.L.T
        dr = r - self._y_op
        xs = dr @ self._Tx.T
        us = dr @ self._Tu.T
        u_raw = self._u_op + us - (xf - xs) @ self.Kx.T - self._z @ self.Kz.T
        vent = r <= 0.0  # zero set pressure: the valve is vented, as in the paper's PI
        u = np.where(vent, self.u_min, np.minimum(np.maximum(u_raw, self.u_min), self.u_max))
        hi = (u_raw >= self.u_max) & ~vent
        lo = (u_raw <= self.u_min) | vent
        e = y - r  # z+ = z + dt e: the command moves by Sz_ji * e_i
        push = self._Sz * e[..., None, :]
        blocked = np.any((hi[..., :, None] & (push > 0)) | (lo[..., :, None] & (push < 0)), axis=-2) | vent
        self._z = np.where(blocked, self._z, np.clip(self._z + self.dt * e, -self._zbound, self._zbound))
        # time update with the applied command
        self._xh = xf @ md.A.T + (u - self._u_op) @ md.B.T
        self._info = LQIStepInfo(saturated=hi | (lo & ~vent), integrating=~blocked)
        return u
