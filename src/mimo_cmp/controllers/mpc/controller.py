"""The linear MPC controller: estimator, targets, QP backend, fallback, behind the contract.

One step, per batch member ``b``:

1. Kalman filter measurement update of the augmented state ``[x; d]``
   (model state and constant disturbance, see
   :mod:`~mimo_cmp.controllers.mpc.formulation`);
2. targets ``(ys_j, xs_j, us_j)`` for the previewed set pressures
   ``r_{k}..r_{k+N}`` (the recipe given by :meth:`MPC.set_preview`, else ``r``
   held over the horizon); an inadmissible set pressure is replaced by the
   closest admissible steady state and flagged (``status =
   "reference_infeasible"``) if that moves it by more than
   :data:`CLIP_TOL_KPA`;
3. the QP vectors, one warm-started solve;
4. the solution is checked (finite, inside the command limits and the rate
   limit); if the solve failed or the check fails, the **fallback**: the
   previous plan shifted by one sample while it lasts, then the safe command
   (hold the last command). ``info.fallback`` is set, ``info.status`` says
   why, and :attr:`MPC.counters` counts it;
5. Kalman time update with the command applied.
"""

from __future__ import annotations

from collections import Counter

import numpy as np
import scipy.linalg

from mimo_cmp.controllers.base import Capabilities, LoopedController, MemberStep
from mimo_cmp.controllers.mpc.backends import USABLE
from mimo_cmp.controllers.mpc.formulation import (
    N_SLACK,
    N_U,
    MPCFormulation,
    MPCSettings,
    SparseForm,
    default_design_model,
)
from mimo_cmp.schedule import check_schedule, schedule_value
from mimo_cmp.units import psi_to_kpa

#: A target moved by more than this (kPa, the 0.02 psi accuracy band) from the set pressure
#: flags ``status = "reference_infeasible"``; a smaller move is only a numerical clip.
CLIP_TOL_KPA = psi_to_kpa(0.02)

#: QP form each backend gets by default: OSQP factorises a sparse KKT system, and the
#: simultaneous form is about 2x faster for it (docs/mpc.md); the dense active-set and interior
#: point solvers get the small condensed QP.
DEFAULT_QP_FORM = {"osqp": "sparse"}

#: cost class of the registered backends (:data:`~mimo_cmp.controllers.base.COST_CLASSES`; per-step times
#: measured in ``docs/mpc.md``): DAQP's active set ~0.1 ms, OSQP and qpOASES 0.1-0.3 ms, cvxpy ~4 ms
BACKEND_COST = {"daqp": "fast", "osqp": "moderate", "casadi": "moderate", "cvxpy": "slow"}
#: the limits a driver may set per scenario (kPa): the chamber pressure and the wall differential limits
DRIVER_SETTINGS = frozenset({"p_max", "dp_max"})

#: a returned plan that violates a hard limit by more than this is rejected as garbage, V;
#: smaller violations (first-order solvers meet constraints only to their tolerance) are
#: removed by projecting the applied command onto the limits
_CHECK_TOL = 1e-2


def make_backend(name, settings=None):
    """A QP backend by name: ``osqp``, ``daqp``, ``cvxpy[:osqp|:clarabel]``, ``casadi[:plugin]``."""
    base, _, sub = name.partition(":")
    if base == "osqp" and not sub:
        from mimo_cmp.controllers.mpc.osqp_backend import OSQPBackend

        return OSQPBackend(settings)
    if base == "daqp" and not sub:
        from mimo_cmp.controllers.mpc.daqp_backend import DAQPBackend

        return DAQPBackend(settings)
    if base == "cvxpy":
        from mimo_cmp.controllers.mpc.cvxpy_backend import CvxpyBackend

        return CvxpyBackend(settings, solver=(sub or "osqp").upper())
    if base == "casadi":
        from mimo_cmp.controllers.mpc.casadi_backend import CasadiQPBackend

        return CasadiQPBackend(settings, plugin=sub or "qpoases")
    raise ValueError(f"unknown MPC backend {name!r}; choose osqp, daqp, cvxpy[:osqp|:clarabel], casadi[:plugin]")


class _Member:
    """Per-run state: estimate, last command, last plan, solver instance."""

    __slots__ = ("xa", "u_prev", "plan", "plan_age", "backend")

    def __init__(self):
        self.xa = None
        self.u_prev = None
        self.plan = None
        self.plan_age = 0
        self.backend = None


class MPC(LoopedController):
    """Linear offset-free MPC with soft pressure and differential-pressure limits.

    Parameters
    ----------
    backend : str
        QP solver: ``"osqp"`` (default), ``"daqp"``, ``"cvxpy"`` (``"cvxpy:osqp"``,
        ``"cvxpy:clarabel"``), ``"casadi:qpoases"``, ``"casadi:osqp"``, ...
    solver_settings : dict, optional
        Backend settings over its defaults (recorded in :meth:`hyperparameters`).
    horizon, q_y, r_u, r_du, du_max, p_max, dp_max, slack_weight, slack_quad, terminal,
    disturbance, kf_q_x, kf_q_d, kf_r :
        See :class:`~mimo_cmp.controllers.mpc.formulation.MPCSettings`
        (``p_max``, ``dp_max`` in kPa, ``du_max`` in V per sample).
    qp_form : {"condensed", "sparse"}, optional
        Which (equivalent) QP the backend solves; default sparse for OSQP,
        condensed for the others.
    safe_command : {"hold"} or (4,) array_like, V
        Command applied when the solver failed and the previous plan is used
        up: ``"hold"`` keeps the last command.
    dt : float, s
    u_min, u_max : float, V
    """

    name = "mpc"

    def __init__(self, *, backend="osqp", solver_settings=None, qp_form=None, safe_command="hold", dt=0.01,
                 u_min=0.0, u_max=10.0, **settings):
        super().__init__(dt=dt, u_min=u_min, u_max=u_max)
        unknown = set(settings) - set(MPCSettings.__dataclass_fields__)
        if unknown:
            raise ValueError(f"unknown MPC hyperparameter(s) {sorted(unknown)}; "
                             f"known: {sorted(MPCSettings.__dataclass_fields__)}")
        self.settings = MPCSettings(**settings)
        self.backend_name = str(backend)
        if qp_form is None:
            qp_form = DEFAULT_QP_FORM.get(self.backend_name, "condensed")
        if qp_form not in ("condensed", "sparse"):
            raise ValueError(f"qp_form must be 'condensed' or 'sparse', got {qp_form!r}")
        self.qp_form = qp_form
        self.solver_settings = dict(solver_settings or {})
        make_backend(self.backend_name, self.solver_settings)  # validate name and settings now
        if isinstance(safe_command, str):
            if safe_command != "hold":
                raise ValueError(f"safe_command must be 'hold' or 4 voltages, got {safe_command!r}")
            self.safe_command = "hold"
        else:
            sc = np.asarray(safe_command, dtype=float)
            if sc.shape != (4,) or not np.all(np.isfinite(sc)) or np.any(sc < u_min) or np.any(sc > u_max):
                raise ValueError(f"safe_command must be 4 voltages in [{u_min}, {u_max}], got {safe_command!r}")
            self.safe_command = sc
        self.name = f"mpc_{self.backend_name.replace(':', '_')}"
        self.capabilities = Capabilities(batched=False, settings=DRIVER_SETTINGS,
                                         cost=BACKEND_COST.get(self.backend_name.partition(":")[0], "moderate"))
        self.form = None
        self._preview = None
        self.counters = Counter()

    # --- design ------------------------------------------------------------------
    def design(self, model=None):
        """Build the QP matrices and the Kalman filter for ``model``.

        Parameters
        ----------
        model : LinearModel, optional
            The design model (continuous or discrete at ``dt``, 4 inputs, 4 outputs). ``None``:
            the paper's diagonal model (:func:`~mimo_cmp.controllers.mpc.formulation.default_design_model`),
            asked for explicitly by calling ``design()``; ``reset``/``step`` before any ``design``
            raise ``RuntimeError`` instead of choosing it.
        """
        model = default_design_model() if model is None else model
        self.form = f = MPCFormulation(model, self.settings, dt=self.dt, u_min=self.u_min, u_max=self.u_max)
        self.qp = SparseForm(f) if self.qp_form == "sparse" else f
        s = self.settings
        nx = f.nx
        Aa = np.block([[f.A, f.Bd], [np.zeros((N_U, nx)), np.eye(N_U)]])
        Ca = np.hstack([f.C, f.Cd])
        W = scipy.linalg.block_diag(s.kf_q_x * np.eye(nx), s.kf_q_d * np.eye(N_U))
        V = s.kf_r * np.eye(N_U)
        # steady-state predicted covariance; filtered (current-estimate) gain
        Pp = scipy.linalg.solve_discrete_are(Aa.T, Ca.T, W + 1e-12 * np.eye(nx + N_U), V)
        self.kalman_gain = Pp @ Ca.T @ np.linalg.inv(Ca @ Pp @ Ca.T + V)
        self._Aa, self._Ca = Aa, Ca
        self._Ba = np.vstack([f.B, np.zeros((N_U, N_U))])
        # per-step matrices: measurement update xa+ = (I - K Ca) xa + K (y - y_op)
        self._IKC = np.eye(nx + N_U) - self.kalman_gain @ Ca
        # held reference (no preview), admissible target: the QP vectors are affine in
        # phi = [x0, d, u_prev, r_dev], 31 numbers, instead of theta (~200 numbers)
        self._held = self.qp.reduced(f.held_reference_map())
        self._Tu_r, self._Tu_d = f._T_r[nx:], f._T_d[nx:]
        self._r_key, self._r_ok, self._us_r, self._r_dev = None, False, None, None
        self._u_op_tiled = np.tile(f.u_op, f.N)  # for the plan check
        self._K_y_op = self.kalman_gain @ f.y_op  # constant parts of the estimator's updates
        self._Ba_u_op = self._Ba @ f.u_op
        self._du_buf = np.empty(f.nU)
        self._restart()
        return self

    def set_preview(self, recipe=None, setpoints=None):
        """Give the future set pressures (reference preview over the horizon).

        Parameters
        ----------
        recipe : Scenario or (m,) array_like of times (s), optional
            A scenario (anything with ``times`` and ``setpoints``: its schedule is used), or switching times with
            ``setpoints`` ``(m, 4)`` kPa. ``None`` removes the preview (``r``
            held over the horizon). Time 0 is the sample after ``reset``.
        """
        if recipe is None:
            self._preview = None
        elif hasattr(recipe, "times") and hasattr(recipe, "setpoints"):
            self._preview = check_schedule(recipe.times, recipe.setpoints, "setpoints")
        else:
            self._preview = check_schedule(recipe, setpoints, "setpoints")
        return self

    # --- contract ------------------------------------------------------------------
    @classmethod
    def hyperparameter_names(cls) -> tuple:
        """The constructor's keyword arguments, and the fields of :class:`MPCSettings` it takes as ``**settings``."""
        own = super().hyperparameter_names()
        return own + tuple(f for f in MPCSettings.__dataclass_fields__ if f not in own)

    def hyperparameters(self) -> dict:
        be = make_backend(self.backend_name, self.solver_settings)
        return {
            "backend": self.backend_name,
            "solver_settings": be.describe()["settings"],
            "qp_form": self.qp_form,
            "safe_command": self.safe_command if isinstance(self.safe_command, str) else self.safe_command.tolist(),
            "dt": self.dt, "u_min": self.u_min, "u_max": self.u_max,
            **self.settings.to_dict(),
        }

    def design_info(self) -> dict:
        return {"formulation": f"{self.qp_form} QP, 4N commands + 10 horizon-wide slacks (exact L-inf penalty)"}

    def _designed(self) -> bool:
        return self.form is not None

    def _design_on_demand(self):
        raise RuntimeError(f"{self.name}: call design(model) before reset() or step(): the design model "
                           "(the design head's linearisation, an identified model, or the paper's model with "
                           "design()) is never chosen silently")

    def reset(self, *, y0=None, u0=None):
        """Back to the initial state; bumpless at pressures ``y0`` (kPa) held by ``u0`` (V)."""
        super().reset(y0=y0, u0=u0)
        self.counters = Counter()

    def _init_member(self, b, y):
        f = self.form
        m = _Member()
        y0, u0 = self._member_start(b, y)
        du = u0 - f.u_op
        # model steady state under u0; the disturbance explains the rest of y0
        xs = np.linalg.solve(np.eye(f.nx) - f.A, f.B @ du)
        y_model = f.C @ xs
        if self.settings.disturbance == "output":
            d = (y0 - f.y_op) - y_model
        else:
            # input disturbance: find d with steady state matching y0
            ys, xs2, us, _ = f.targets((y0)[None, :], np.zeros(N_U))
            xs = xs2[0]
            d = us[0] - du
            xs = np.linalg.solve(np.eye(f.nx) - f.A, f.B @ (du + d))
        m.xa = np.concatenate([xs, d])
        m.u_prev = u0.copy()
        m.backend = make_backend(self.backend_name, self.solver_settings)
        return m

    def _references(self, r):
        """Set pressures r_k .. r_{k+N} (N+1, 4) for one member (kPa, absolute)."""
        N = self.form.N
        if self._preview is None:
            return np.broadcast_to(r, (N + 1, N_U))
        times, sps = self._preview
        t = (self._k + np.arange(N + 1)) * self.dt
        out = np.array(schedule_value(times, sps, t, self.dt))
        out[0] = r
        return out

    def _held_target_ok(self, r, d):
        """Whether the held reference ``r`` (no preview) has an admissible target under ``d``.

        The part that depends on ``r`` only (pressure and wall limits, ``us``
        per unit ``r``) is cached by the bytes of ``r``; what depends on ``d``
        is the command target ``us`` (4 numbers), checked against ``0..10 V``
        exactly as :meth:`MPCFormulation.admissible` does.
        """
        f = self.form
        key = r.tobytes()
        if key != self._r_key:
            self._r_key = key
            self._r_dev = r - f.y_op
            self._r_ok = bool(f.admissible(r[None, :], np.full((1, N_U), 0.5 * (self.u_min + self.u_max)))[0])
            self._us_r = self._Tu_r @ self._r_dev + f.u_op
        if not self._r_ok:
            return False
        us = self._us_r + self._Tu_d @ d
        return bool(us.min() >= self.u_min - 1e-9 and us.max() <= self.u_max + 1e-9)

    def _step_member(self, m, y, r):
        f = self.form
        nx = f.nx
        # 1. measurement update
        xa = self._IKC @ m.xa
        xa += self.kalman_gain @ y
        xa -= self._K_y_op
        x0, d = xa[:nx], xa[nx:]
        u_prev_dev = m.u_prev - f.u_op
        be = m.backend
        if self._preview is None and getattr(be, "_ready", False) and self._held_target_ok(r, d):
            # 2.-3. held, admissible reference: the vectors straight from phi
            clipped = False
            g, lba, uba = self._held.vectors(np.concatenate([xa, u_prev_dev, self._r_dev]))
            res = be.solve(g, lba, uba)
        else:
            # 2. targets over the preview
            refs = self._references(r)
            ys, xs, us, clipped = f.targets(refs, d)
            # a target moved by less than the accuracy band is not an infeasible reference (e.g. 0 psi in a
            # vented chamber, where the disturbance estimate asks for a command a hair below 0 V)
            clipped = clipped and float(np.max(np.abs(ys - (refs - f.y_op)))) > CLIP_TOL_KPA
            theta = f.theta(x0, d, u_prev_dev, ys[1:], us[:-1], xs[-1])
            # 3. solve
            res = self._solve(m, theta, x0, d, us)
        status = res.status
        z = res.z
        plan = None
        if status in USABLE and z is not None:
            plan = self._valid_plan(z, m.u_prev)
            if plan is None:
                status, z = "invalid_solution", None
        if plan is not None:
            du = self.settings.du_max
            u = np.minimum(np.maximum(plan[0], m.u_prev - du), m.u_prev + du)
            u = np.minimum(np.maximum(u, self.u_min), self.u_max)
            m.plan, m.plan_age = plan, 0
            slack = float(z[-N_SLACK:].max())
            fallback = False
            if status == "ok" and clipped:
                status = "reference_infeasible"
            elif status == "inaccurate":
                status = "inaccurate"
        else:
            fallback = True
            slack = np.nan
            u = self._fallback(m)
            self.counters["fallback"] += 1
        self.counters[status] += 1
        # 5. time update with the command applied
        xn = self._Aa @ xa
        xn += self._Ba @ u
        xn -= self._Ba_u_op
        m.xa = xn
        m.u_prev = u
        return MemberStep(u, status, fallback, res.iterations, res.solve_time, slack, clipped)

    def _solve(self, m, theta, x0, d, us):
        """One warm-started QP solve for member ``m`` (the backend is set up on the first call)."""
        qp = self.qp
        g, lba, uba = qp.vectors(theta)
        be = m.backend
        if not getattr(be, "_ready", False):
            be.setup(qp, g, lba, uba, self._first_guess(x0, d, us))
            be._ready = True
        return be.solve(g, lba, uba)

    def _first_guess(self, x0, d, us):
        """Primal guess for the first solve: the steady-state commands, their predicted states, no slack."""
        f = self.form
        U = np.clip(us[:-1] + f.u_op, self.u_min, self.u_max) - f.u_op
        parts = [U.ravel()]
        if self.qp_form == "sparse":
            X, x = [], x0
            for j in range(f.N):
                x = f.A @ x + f.B @ U[j] + f.Bd @ d
                X.append(x)
            parts.append(np.ravel(X))
        parts.append(np.zeros(N_SLACK))
        return np.concatenate(parts)

    def _valid_plan(self, z, u_prev):
        """The plan ``(N, 4)`` V of a solution ``z``, or ``None`` if it is not finite or breaks a hard limit.

        Limits checked to :data:`_CHECK_TOL`: ``u_min <= u <= u_max`` and
        ``|u_j - u_{j-1}| <= du_max`` (``u_{-1} = u_prev``).
        """
        f = self.form
        if not np.isfinite(z).all():
            return None
        nU = f.nU
        U = z[:nU] + self._u_op_tiled  # (4N,) absolute, flat
        if not (U.min() >= self.u_min - _CHECK_TOL and U.max() <= self.u_max + _CHECK_TOL):
            return None
        d = self._du_buf
        np.subtract(U[:N_U], u_prev, out=d[:N_U])
        np.subtract(U[N_U:], U[:-N_U], out=d[N_U:])
        if not np.abs(d).max() <= self.settings.du_max + _CHECK_TOL:
            return None
        return U.reshape(f.N, N_U)

    def _fallback(self, m):
        """Shifted previous plan while it lasts, then the safe command; always rate-limited."""
        if m.plan is not None and m.plan_age + 1 < m.plan.shape[0]:
            m.plan_age += 1
            u = m.plan[m.plan_age]
        else:
            m.plan = None
            u = m.u_prev if isinstance(self.safe_command, str) else self.safe_command
        du = self.settings.du_max
        u = np.clip(u, m.u_prev - du, m.u_prev + du)
        return np.clip(u, self.u_min, self.u_max)
