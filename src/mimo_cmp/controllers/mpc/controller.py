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

import math
from collections import Counter

import numpy as np
import scipy.linalg

from mimo_cmp.controllers.base import _ONE_FALSE, Capabilities, LoopedController, LoopedStepInfo, MemberStep
from mimo_cmp.controllers.mpc.backends import USABLE, QPBackend, SolveResult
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

# the reductions of the step, without NumPy's Python-level wrappers of ``ndarray.min`` etc. (a few
# microseconds each on a 30-microsecond step)
_MIN, _MAX, _SUM = np.minimum.reduce, np.maximum.reduce, np.add.reduce

#: the one-run path's type checks (:meth:`MPC.step`): a NumPy float array, nothing else
_NDARRAY, _F8 = np.ndarray, np.dtype(float)
#: :attr:`MPC.info`'s mark of a step done by the compiled step alone (its record is read from the call's outputs)
_COMPILED = object()


def _read_only(a):
    a = np.asarray(a)
    a.setflags(write=False)
    return a


#: read-only records shared by the compiled step's records of the usual step (no valve at a rail, no slack): never
#: written, so safe to share, as the one-member flags of the base class's records
_NO_SAT = {True: _read_only(np.zeros(N_U, dtype=bool)), False: _read_only(np.zeros((1, N_U), dtype=bool))}
_ZERO_SLACK = _read_only(np.zeros(1))

#: a returned plan that violates a hard limit by more than this is rejected as garbage, V;
#: smaller violations (first-order solvers meet constraints only to their tolerance) are
#: removed by projecting the applied command onto the limits
_CHECK_TOL = 1e-2


def _compiled_post(na, n, nbuf, i_lo, i_hi, nU):
    """The tail of the fast step as one compiled function, or ``None`` (no compiler: the NumPy tail).

    ``post(z (n), buf (nbuf), T (na x na+5), prm (8)) -> (v (na + 13), aux (11))`` with ``prm = [u_op,
    u_min, u_max, du_max, 0]``: the first command ``u = clip(z[:4] + u_op, max(lo, u_min), min(hi, u_max))``
    (``lo``, ``hi``: the rate-limited box in the product), the next member vector ``v = [T [xa+; u; 1],
    0, u, 0, 1]``, and ``aux = [u, max(slack), sum(z), saturated, violation]`` (violation: the plan's
    largest excess over the command range and the rate limit, what :meth:`MPC._valid_plan` checks). It does what the NumPy tail of
    :meth:`MPC._step_member` does, in one call instead of about a dozen (each a microsecond or two).
    Compiled by :func:`mimo_cmp.codegen.compile_function` (cached on disk per size); CasADi's VM
    would be slower than NumPy, so without a compiler the NumPy tail is used.
    """
    import casadi as ca

    from mimo_cmp.codegen import compile_function

    z = ca.SX.sym("z", n)
    buf = ca.SX.sym("buf", nbuf)
    T = ca.SX.sym("T", na, na + 5)
    prm = ca.SX.sym("prm", N_U + 4)  # u_op, u_min, u_max, du_max, (unused)
    u_min, u_max, du_max = prm[N_U], prm[N_U + 1], prm[N_U + 2]
    lo = ca.fmax(buf[i_lo:i_lo + N_U], u_min)
    hi = ca.fmin(buf[i_hi:i_hi + N_U], u_max)
    u = ca.fmin(ca.fmax(z[:N_U] + prm[:N_U], lo), hi)
    xn = ca.mtimes(T, ca.vertcat(buf[:na], u, 1))
    v = ca.vertcat(xn, ca.DM.zeros(N_U), u, ca.DM.zeros(N_U), 1)
    sat = ca.vertcat(*[ca.logic_or(u[i] <= u_min + 1e-9, u[i] >= u_max - 1e-9) for i in range(N_U)])
    # the plan's largest violation of the hard limits (what _valid_plan checks): range and rate
    U = ca.reshape(z[:nU], N_U, nU // N_U) + ca.repmat(prm[:N_U], 1, nU // N_U)  # column j: u_j
    u_prev = (buf[i_lo:i_lo + N_U] + buf[i_hi:i_hi + N_U]) / 2  # the box is u_prev -+ du_max
    dU = ca.horzcat(U[:, 0] - u_prev, U[:, 1:] - U[:, :-1])
    viol = ca.mmax(ca.vertcat(ca.vec(u_min - U), ca.vec(U - u_max), ca.vec(ca.fabs(dU) - du_max)))
    aux = ca.vertcat(u, ca.mmax(z[n - N_SLACK:]), ca.sum1(z), sat, viol)
    f = ca.Function(f"mpc_post_{na}_{n}_{nbuf}_{i_lo}_{i_hi}", [z, buf, T, prm], [v, aux])
    cf = compile_function(f)
    return cf if cf.mode == "compiled" else None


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
    """Per-run state: estimate, last command, last plan, solver instance, the step's buffers.

    ``v`` is the member vector of :meth:`MPC._build_step_maps` (the predicted estimate ``xa`` and the
    last command ``u_prev`` live in it), ``buf`` the output of its product.
    """

    __slots__ = ("v", "buf", "xa", "u_prev", "_z", "_plan", "_op", "plan_age", "backend", "attached", "raw", "kern",
                 "consts")

    def __init__(self, u_op_tiled=None, N=0):
        self.v = self.buf = self.xa = self.u_prev = None
        self._z = self._plan = None
        self._op = (u_op_tiled, N)
        self.plan_age = 0
        self.backend = None
        self.attached = None  # the backend that reads its vectors from ``buf`` (None: none yet)
        self.raw = None  # the compiled tail of the step (mimo_cmp.codegen.RawCall), if any
        self.kern = None  # the compiled step (kernels.linear_stepper or osqp_stepper: a solver's C interface), if any
        self.consts = False  # whether the product's constant rows hold their values (MPC._write_consts)

    @property
    def plan(self):
        """The last valid plan ``(N, 4)`` V (absolute), made from the solution only when asked for (a fallback)."""
        if self._plan is None and self._z is not None:
            u_op_tiled, N = self._op
            self._plan = (self._z[:u_op_tiled.size] + u_op_tiled).reshape(N, N_U)
        return self._plan

    @plan.setter
    def plan(self, value):
        self._plan = None if value is None else np.asarray(value)
        self._z = None

    def keep(self, z):
        """Keep the solution ``z`` as the plan (materialised by :attr:`plan` if a fallback needs it)."""
        self._z, self._plan = z, None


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
        self._solo = None  # the one-run path's member (MPC.step), None: the general path
        self._info_src = None  # what MPC.info builds the last step's record from, None: it is built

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
        self._build_step_maps()
        self._restart()
        return self

    def _build_step_maps(self):
        """The per-step arithmetic as two matrix-vector products (the fast path of a held reference).

        Member vector ``v = [xa (na), y (4), u_prev (4), r (4), 1]`` (``xa``: the predicted augmented
        estimate, absolute ``y``, ``u_prev``, ``r``). One product ``buf = W v`` gives, in this order:
        the measurement-updated estimate ``xa+`` (na), a slot for the applied command (4, filled after
        the solve), the constant 1, the margins of the steady-state command target
        ``us - u_min`` and ``u_max - us`` (8: the held target's admissibility, one ``min``), and the QP
        vectors ``g``, ``lba``, ``uba`` of the held reference in the layout the backend reads them from
        (:meth:`~mimo_cmp.controllers.mpc.backends.QPBackend.vector_layout`). After the solve, the
        time update is ``xa_next = T buf[:na + 5]``. The numbers are those of the separate steps
        (the Kalman update, :meth:`_held_target_ok`, :meth:`AffineVectors.vectors` of the held map),
        composed once here: the same arithmetic to rounding.
        """
        f = self.form
        na = f.nx + N_U
        nv = na + 3 * N_U + 1
        iy, iu, ir, i1 = slice(na, na + 4), slice(na + 4, na + 8), slice(na + 8, na + 12), na + 12
        # xa+ = IKC xa + K y - K y_op
        Wx = np.zeros((na, nv))
        Wx[:, :na] = self._IKC
        Wx[:, iy] = self.kalman_gain
        Wx[:, i1] = -self._K_y_op
        # phi = [xa+, u_prev - u_op, r - y_op] as a map of v
        P = np.zeros((na + 2 * N_U, nv))
        P[:na] = Wx
        P[na:na + 4, iu] = np.eye(N_U)
        P[na:na + 4, i1] = -f.u_op
        P[na + 4:, ir] = np.eye(N_U)
        P[na + 4:, i1] = -f.y_op
        # the held target's margins (all >= 0: admissible, as MPCFormulation.admissible):
        # us - u_min, u_max - us with us = Tu_r (r - y_op) + Tu_d d+ + u_op; p_max - r; dp_max -+ D r
        s = self.settings
        Wus = self._Tu_r @ P[na + 4:] + self._Tu_d @ Wx[f.nx:]
        Wus[:, i1] += f.u_op
        Wr_ = np.zeros((N_U, nv))
        Wr_[:, ir] = np.eye(N_U)
        D = f._Dadj
        Wm = np.vstack([Wus, -Wus, -Wr_, -D @ Wr_, D @ Wr_])
        Wm[:N_U, i1] -= self.u_min
        Wm[N_U:2 * N_U, i1] += self.u_max
        Wm[2 * N_U:3 * N_U, i1] += s.p_max
        Wm[3 * N_U:, i1] += s.dp_max
        # the rate-limited box of the command: u_prev - du_max, u_prev + du_max (8 rows, clipped to the valve
        # range after the product)
        Wb8 = np.zeros((2 * N_U, nv))
        Wb8[:N_U, iu] = np.eye(N_U)
        Wb8[N_U:, iu] = np.eye(N_U)
        Wb8[:N_U, i1] = -s.du_max
        Wb8[N_U:, i1] = s.du_max
        Wup = np.zeros((N_U, nv))  # u_prev itself (to restore it if the compiled tail fails)
        Wup[:, iu] = np.eye(N_U)
        rows = [Wx, np.zeros((N_U, nv)), np.eye(1, nv, i1), Wm, Wb8, Wup]
        self._layout = layout = make_backend(self.backend_name, self.solver_settings).vector_layout(self.qp)
        if layout is not None:
            held = self._held
            Mv = held._M @ P  # [g; lba; uba] = Mv v + cv  (cv: +-inf where a bound is missing)
            cv = np.where(np.isfinite(held._c), held._c, 0.0)
            L, c = layout  # the backend's buffer = L [g; lba; uba] + c
            Wb = L @ Mv
            Wb[:, i1] += L @ cv + c
            rows.append(Wb)
        self._W = np.ascontiguousarray(np.vstack(rows))
        # a product with many constant rows (OSQP's vectors: its simple bounds, the missing bounds, the constant parts
        # of q, l and u; over half of its 2464 rows at N = 20) is made on the other rows only: the constant ones hold
        # their values (W's last column: the product gives them exactly) from one step to the next
        self._W_var = None
        const = ~np.any(self._W[:, :i1] != 0, axis=1)
        const[na:na + N_U] = False  # (the slot of the applied command: written in the step)
        if const.mean() > 0.25 and self.backend_name != "daqp":  # (DAQP's compiled step makes the whole product)
            self._W_var = np.ascontiguousarray(self._W[~const])
            self._W_var_rows, self._W_const_rows = np.flatnonzero(~const), np.flatnonzero(const)
            self._W_const = self._W[const, i1].copy()
        self._nv, self._na = nv, na
        self._v_slices = (iy, iu, ir, i1)
        nm = Wm.shape[0]
        self._i_margin = slice(na + 5, na + 5 + nm)
        o = na + 5 + nm
        self._i_box = slice(o, o + 2 * N_U)
        self._i_lo, self._i_hi = slice(o, o + N_U), slice(o + N_U, o + 2 * N_U)
        self._i_uprev = slice(o + 2 * N_U, o + 3 * N_U)
        self._i_vec = o + 3 * N_U
        # time update: xa_next = Aa xa+ + Ba u - Ba u_op  on  [xa+, u, 1]
        T = np.zeros((na, na + 5))
        T[:, :na] = self._Aa
        T[:, na:na + 4] = self._Ba
        T[:, na + 4] = -self._Ba_u_op
        self._T = np.ascontiguousarray(T)
        self._exact = bool(make_backend(self.backend_name, self.solver_settings).EXACT)
        self._post = _compiled_post(na, self.qp.n, self._W.shape[0], self._i_lo.start, self._i_hi.start, f.nU)
        self._post_prm = np.concatenate([f.u_op, [self.u_min, self.u_max, self.settings.du_max, 0.0]])
        # the compiled step (DAQP or OSQP on its C interface; bound per member on its first attached step): the
        # library loaded now, at design, not in a sample
        self._stepper = None
        if self._post is not None and layout is not None and self.backend_name in ("daqp", "osqp"):
            from mimo_cmp.controllers.mpc import kernels

            self._stepper = kernels.linear_stepper() if self.backend_name == "daqp" else kernels.osqp_stepper()
        self._T_cm = np.ascontiguousarray(T.ravel(order="F"))

    def set_preview(self, recipe=None, setpoints=None):
        """Give the future set pressures (reference preview over the horizon).

        Parameters
        ----------
        recipe : Scenario or (m,) array_like of times (s), optional
            A scenario (anything with ``times`` and ``setpoints``: its schedule is used), or switching times with
            ``setpoints`` ``(m, 4)`` kPa. ``None`` removes the preview (``r``
            held over the horizon). Time 0 is the sample after ``reset``.
        """
        self._solo = None  # (the one-run path is for a held reference only)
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
        """The formulation, how the solver is called (``solver_interface``: DAQP's ``"c_api"`` or ``"python"``, the
        backend's :meth:`describe`) and how a held-reference step runs (``step``: one compiled call, the compiled
        tail after the solve, or NumPy throughout; ``None`` before :meth:`design`)."""
        be = make_backend(self.backend_name, self.solver_settings).describe()
        step = None
        if self._designed():
            step = "numpy"
            if self._post is not None:
                step = "compiled tail"
                if be.get("interface") == "c_api" and self._stepper is not None:
                    solver = "DAQP" if self.backend_name == "daqp" else "OSQP"
                    step = f"compiled step (the product, {solver}'s C functions and the tail in one call)"
        return {"formulation": f"{self.qp_form} QP, 4N commands + 10 horizon-wide slacks (exact L-inf penalty)",
                "solver_interface": be.get("interface", "python"), "step": step}

    def _designed(self) -> bool:
        return self.form is not None

    def _design_on_demand(self):
        raise RuntimeError(f"{self.name}: call design(model) before reset() or step(): the design model "
                           "(the design head's linearisation, an identified model, or the paper's model with "
                           "design()) is never chosen silently")

    def reset(self, *, y0=None, u0=None):
        """Back to the initial state; bumpless at pressures ``y0`` (kPa) held by ``u0`` (V)."""
        self._solo = self._info_src = None
        super().reset(y0=y0, u0=u0)
        self.counters = Counter()

    def _restart(self):
        self._solo = self._info_src = None
        super()._restart()

    # --- the one-run step ----------------------------------------------------------
    def step(self, y, r):
        """One sample: ``y``, ``r`` (kPa, ``(4,)`` or ``(B, 4)``) -> ``u`` (V, the shape of ``y``).

        The contract's step (:meth:`~mimo_cmp.controllers.base.LoopedController.step`). One run on a held reference
        (no preview: the drivers' case) takes a short path from its second step on: the same checks (float arrays
        of the first step's shape, finite), the same member step, without the general loop's batch handling; and
        the step's record (:attr:`info`) is assembled when it is read, after the command is out, not before it.
        With a compiled step (DAQP's or OSQP's: :func:`~mimo_cmp.controllers.mpc.kernels.linear_stepper`,
        :func:`~mimo_cmp.controllers.mpc.kernels.osqp_stepper`) the whole sample is then one C call and a handful of
        Python statements. Commands, records and counters are the general path's,
        bit for bit (tests/test_mpc.py); anything else (another shape or type, a NaN, a failed solve) goes the
        general way, which says what is wrong.
        """
        m = self._solo
        if not (m is not None and type(y) is _NDARRAY and type(r) is _NDARRAY and y.shape == self._solo_shape
                and r.shape == y.shape and y.dtype is _F8 and r.dtype is _F8):
            return self._general_step(y, r)
        v = m.v
        v[self._solo_iy] = y  # ((1, 4) into the (4,) slot: the one row)
        v[self._solo_ir] = r
        kern = m.kern if m.attached is m.backend else None  # (the compiled step calls the backend it was bound to)
        rc = None
        if kern is not None:
            if not m.consts:
                self._write_consts(m)
            rc = kern()
            if rc == 0 and self._accept_compiled(m):
                self._k += 1
                self._info_src = _COMPILED
                return self._solo_u.copy()
            if rc == 4:  # a NaN or an infinity: the general path's checks say which
                return self._general_step(y, r)
        elif not math.isfinite(self._solo_vy @ self._solo_vr):  # (as _check_io: then its exact checks)
            return self._general_step(y, r)
        o = self._step_member(m, self._solo_vy, self._solo_vr, rc)
        self._k += 1
        self._info_src = o
        return o.u.copy() if self._solo_single else o.u[None, :].copy()

    def _general_step(self, y, r):
        """The contract's general step (:meth:`LoopedController.step`), then the one-run path set up if it can be."""
        self._info_src = None
        u = super().step(y, r)
        if self._solo is None:
            self._arm(y)
        return u

    def _accept_compiled(self, m):
        """Whether the compiled step's plan for member ``m`` is valid (its sum finite; an inexact solver's inside
        the limits), and if so kept as the plan and counted ``"ok"``."""
        aux = m.raw.outputs[1]
        if not (math.isfinite(aux[5]) and (self._exact or aux[10] <= _CHECK_TOL)):
            return False
        m.keep(m.raw.inputs[0].copy())
        m.plan_age = 0
        self.counters["ok"] += 1
        return True

    def _arm(self, y):
        """Set the one-run path up after a general step on ``y`` (one member, no preview, this class's member step)."""
        shape = np.shape(y)
        if (len(self._members) != 1 or self._preview is not None or shape not in ((N_U,), (1, N_U))
                or type(self)._step_member is not MPC._step_member):
            return
        m = self._members[0]
        iy, _, ir, _ = self._v_slices
        self._solo_iy, self._solo_ir = iy, ir
        self._solo_vy, self._solo_vr = m.v[iy], m.v[ir]
        self._solo_shape, self._solo_single = shape, len(shape) == 1
        if m.raw is not None:
            aux = m.raw.outputs[1]
            self._solo_aux = aux
            self._solo_u = aux[:N_U] if self._solo_single else aux[:N_U].reshape(1, N_U)
        self._solo = m

    @property
    def info(self):
        """Record of the last step (:class:`~mimo_cmp.controllers.base.LoopedStepInfo`; ``None`` before the first)."""
        src = self._info_src
        if src is not None:
            self._info_src = None
            self._info = self._compiled_info() if src is _COMPILED else self._one_run_info(src, self._solo_single)
        return self._info

    def _compiled_info(self):
        """The record of a step done by the compiled step alone, read from its outputs as :meth:`_step_member` reads
        them (the same fields and values as the general path's record; the usual all-clear saturation flags and
        zero slack as shared read-only arrays)."""
        a = self._solo_aux.tolist()  # [u (4), slack, sum z, saturated (4), violation]
        o = self._solo.kern.out.tolist()  # [seconds, iterations, exit flag, ...]
        single = self._solo_single
        if a[6] > 0.5 or a[7] > 0.5 or a[8] > 0.5 or a[9] > 0.5:
            sat = np.array(a[6:6 + N_U]) > 0.5
            sat = sat if single else sat[None, :]
        else:
            sat = _NO_SAT[single]
        info = object.__new__(LoopedStepInfo)  # (as LoopedController._one_run_info)
        info.__dict__.update(saturated=sat, status="ok", fallback=False, iterations=int(o[1]), solve_time=o[0],
                             flags=None, statuses=("ok",), fallbacks=_ONE_FALSE,
                             slack=_ZERO_SLACK if a[4] == 0.0 else np.array([a[4]]), reference_clipped=_ONE_FALSE)
        return info

    def _init_member(self, b, y):
        f = self.form
        m = _Member(self._u_op_tiled, f.N)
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
        na = self._na
        iy, iu, ir, i1 = self._v_slices
        if self._post is not None:
            # the compiled tail of the step: its buffers are the member's (z in, product in, v out)
            from mimo_cmp.codegen import RawCall

            m.raw = RawCall(self._post.library, self._post.function)
            m.raw.inputs[2][:] = self._T_cm
            m.raw.inputs[3][:] = self._post_prm
            m.v, m.buf = m.raw.outputs[0], m.raw.inputs[1]
        else:
            m.v, m.buf = np.zeros(self._nv), np.empty(self._W.shape[0])
        m.v[:] = 0.0
        m.v[i1] = 1.0
        m.xa = m.v[:na]  # views: the step writes the estimate and the last command in place
        m.u_prev = m.v[iu]
        m.xa[:] = np.concatenate([xs, d])
        m.u_prev[:] = u0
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

    def _step_member(self, m, y, r, rc=None):
        """One step of member ``m`` (``rc``: the code of the compiled step if :meth:`step`'s one-run path has already
        called it on this ``y``, ``r``; ``None``: not called yet)."""
        f = self.form
        na = self._na
        iy, iu, ir, _ = self._v_slices
        v, buf = m.v, m.buf
        v[iy] = y
        v[ir] = r
        be = m.backend
        kern = m.kern
        if rc is None:
            if kern is not None and self._preview is None and m.attached is be:  # (bound to this backend)
                if not m.consts:
                    self._write_consts(m)
                rc = kern()
            else:
                rc = -1
        if rc == 4:  # (the contract's checks come first: only a caller that skipped them gets here)
            raise ValueError("measurement y or reference r contains NaN or inf")
        if rc < 0:
            # 1. measurement update, the held target's margins and the held QP vectors: one product
            if self._W_var is None:
                np.dot(self._W, v, out=buf)
            else:  # only the rows that depend on v (the others are constants, written when they may have changed)
                if not m.consts:
                    self._write_consts(m)
                buf[self._W_var_rows] = np.dot(self._W_var, v)
        xa = buf[:na]
        if rc == 0 or rc == 2 or rc == 3:
            # 1.-3. (and 4.-5. if rc == 0) in one compiled call: the product, the margins, DAQP through its C
            # functions, z and the tail; the same arithmetic as the lines below
            raw = m.raw
            if rc == 0:
                if self._accept_compiled(m):  # (else: as below)
                    aux, out = raw.outputs[1], kern.out
                    return MemberStep(aux[:N_U], "ok", False, int(out[1]), float(out[0]), float(aux[4]), False,
                                      aux[6:6 + N_U] > 0.5)
            elif rc == 3:
                raise RuntimeError("the compiled function returned an error")
            clipped = False
            out = kern.out
            written = rc == 0 or (rc == 2 and out.size > 3 and out[3] > 0)  # (OSQP: an inaccurate solution is usable)
            res = be.result_of(int(out[2]), int(out[1]), float(out[0]), raw.inputs[0].copy() if written else None)
        elif m.attached is be and self._preview is None and self._held_fast_ok(r, buf):
            # 2.-3. held, admissible reference: the vectors are already where the backend reads them
            clipped = False
            try:  # solve_attached() without its extra call level (a solver crash becomes "error" all the same)
                res = be._solve_attached()
            except Exception as exc:  # noqa: BLE001 - a solver crash must not stop the control loop
                res = SolveResult(None, "error", 0, 0.0, f"{type(exc).__name__}: {exc}")
        else:
            m.consts = False  # (a backend's general solve may write its vectors where the product's rows are)
            x0, d = xa[:f.nx], xa[f.nx:]
            u_prev_dev = m.u_prev - f.u_op
            if self._preview is None and getattr(be, "_ready", False) and self._held_target_ok(r, d):
                clipped = False
                g, lba, uba = self._held.vectors(np.concatenate([xa, u_prev_dev, r - f.y_op]))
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
            if (m.attached is not be and self._layout is not None and getattr(be, "_ready", False)
                    and type(be).attach is not QPBackend.attach):
                be.attach(buf[self._i_vec:])  # from the next step on, the backend reads the product's rows
                m.attached = be
                m.kern = self._bind_step(m)
        status = res.status
        z = res.z
        raw = m.raw
        if raw is not None and status in USABLE and z is not None and z.shape[0] == self.qp.n:
            # 4.-5. the compiled tail: clipped command, time update, slack and checks in one call
            if rc != 0:  # (done by the compiled step)
                raw.inputs[0][:] = z
                raw()
            aux = raw.outputs[1]
            # the sum of z finite (a NaN or inf anywhere is garbage); an inexact solver's plan inside the limits
            if math.isfinite(aux[5]) and (self._exact or aux[10] <= _CHECK_TOL):
                m.keep(z)
                m.plan_age = 0
                if status == "ok" and clipped:
                    status = "reference_infeasible"
                self.counters[status] += 1
                return MemberStep(aux[:N_U], status, False, res.iterations, res.solve_time, float(aux[4]), clipped,
                                  aux[6:6 + N_U] > 0.5)
            m.xa[:] = buf[:na]  # the call wrote garbage over the estimate and the last command:
            m.u_prev[:] = buf[self._i_uprev]  # back to this step's (kept in the product)
            status, z = "invalid_solution", None
        u0 = None
        if status in USABLE and z is not None:
            u0 = self._valid_first_move(z, m.u_prev)
            if u0 is None:
                status, z = "invalid_solution", None
        slot = buf[na:na + N_U]  # the applied command goes here (the time update reads it)
        if u0 is not None:
            # the command inside the rate limit around u_prev (rows of the product) and the valve range
            box = buf[self._i_box]
            np.minimum(np.maximum(box, self.u_min, out=box), self.u_max, out=box)
            np.minimum(np.maximum(u0, buf[self._i_lo], out=slot), buf[self._i_hi], out=slot)
            m.keep(z)
            m.plan_age = 0
            slack = float(_MAX(z[-N_SLACK:]))
            fallback = False
            if status == "ok" and clipped:
                status = "reference_infeasible"
        else:
            fallback = True
            slack = np.nan
            slot[:] = self._fallback(m)
            self.counters["fallback"] += 1
        self.counters[status] += 1
        # 5. time update with the command applied
        np.dot(self._T, buf[:na + 5], out=m.xa)
        m.u_prev[:] = slot
        return MemberStep(slot, status, fallback, res.iterations, res.solve_time, slack, clipped)

    def _bind_step(self, m):
        """The compiled step for member ``m``, or ``None``: DAQP on its C interface
        (:func:`~mimo_cmp.controllers.mpc.kernels.linear_stepper`), OSQP on its C interface with the compiled
        candidate check (:func:`~mimo_cmp.controllers.mpc.kernels.osqp_stepper`); ``None`` for another backend or
        interface, without a compiled tail, or without a compiler."""
        if m.raw is None or self._stepper is None:
            return None
        iy, _, ir, _ = self._v_slices
        be = m.backend
        if self.backend_name == "osqp":
            if getattr(be, "interface", None) != "c_api" or getattr(be, "_cand_call", None) is None:
                return None
            Wv, rows = (self._W, np.arange(self._W.shape[0])) if self._W_var is None else (self._W_var,
                                                                                          self._W_var_rows)
            return self._stepper.bind(Wv, rows, m.v, m.buf, self._i_margin, iy.start, ir.start, be, m.raw)
        ws = getattr(be, "c_workspace", None)
        if ws is None:
            return None
        return self._stepper.bind(self._W, m.v, m.buf, self._i_margin, self._i_vec, be._Rinv, ws, m.raw,
                                  iy.start, ir.start)

    def _write_consts(self, m):
        """Write the product's constant rows into member ``m``'s buffer (nothing to write for a whole product)."""
        if self._W_var is not None:
            m.buf[self._W_const_rows] = self._W_const
        m.consts = True

    def _held_fast_ok(self, r, buf):
        """:meth:`_held_target_ok` from the margins the step's product computed (one ``min``)."""
        return _MIN(buf[self._i_margin]) >= -1e-9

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

    def _valid_first_move(self, z, u_prev):
        """The first command (4,) V of a valid solution ``z``, or ``None`` (see :meth:`_valid_plan`).

        For an :attr:`~mimo_cmp.controllers.mpc.backends.QPBackend.EXACT` backend only finiteness
        is checked (one reduction), and the plan is made only if a fallback needs it.
        """
        if self._exact:
            if not math.isfinite(_SUM(z)):
                return None
            return z[:N_U] + self.form.u_op
        plan = self._valid_plan(z, u_prev)
        return None if plan is None else plan[0]

    def _valid_plan(self, z, u_prev):
        """The plan ``(N, 4)`` V of a solution ``z``, or ``None`` if it is not finite or breaks a hard limit.

        Limits checked to :data:`_CHECK_TOL`: ``u_min <= u <= u_max`` and
        ``|u_j - u_{j-1}| <= du_max`` (``u_{-1} = u_prev``); for a backend declared
        :attr:`~mimo_cmp.controllers.mpc.backends.QPBackend.EXACT` (an active-set method, whose
        solution meets the limits to its own 1e-6) only finiteness.
        """
        f = self.form
        if not math.isfinite(_SUM(z)):  # a NaN or inf anywhere (or an overflow: also garbage)
            return None
        nU = f.nU
        U = z[:nU] + self._u_op_tiled  # (4N,) absolute, flat
        if self._exact:
            # an active-set solver's solution meets every limit to its own tolerance (1e-6, far inside the
            # check's): nothing more to check than that it is finite
            return U.reshape(f.N, N_U)
        if not (U.min() >= self.u_min - _CHECK_TOL and U.max() <= self.u_max + _CHECK_TOL):
            return None
        d = self._du_buf
        np.subtract(U[:N_U], u_prev, out=d[:N_U])
        np.subtract(U[N_U:], U[:-N_U], out=d[N_U:])
        if not np.abs(d).max() <= self.settings.du_max + _CHECK_TOL:
            return None
        return U.reshape(f.N, N_U)

    def _fallback(self, m):
        """Shifted previous plan while it lasts, then the safe command; always rate-limited.

        Shared by the re-linearised MPC (:class:`~mimo_cmp.controllers.mpc.ltv.LTVMPC`): ``m`` needs
        ``plan``, ``plan_age`` and ``u_prev``; ``self`` ``safe_command``, ``settings.du_max``, ``u_min``,
        ``u_max``.
        """
        if m.plan is not None and m.plan_age + 1 < m.plan.shape[0]:
            m.plan_age += 1
            u = m.plan[m.plan_age]
        else:
            m.plan = None
            u = m.u_prev if isinstance(self.safe_command, str) else self.safe_command
        du = self.settings.du_max
        u = np.clip(u, m.u_prev - du, m.u_prev + du)
        return np.clip(u, self.u_min, self.u_max)
