r"""State estimation for the nonlinear MPC family: the prediction model and an extended Kalman filter.

Prediction model
----------------
:class:`PredictionModel` is the discrete-time model that the nonlinear MPC family predicts
with and that the estimator runs on, with a constant disturbance ``d`` (4 entries) for
offset-free tracking::

    x[k+1] = F(x[k], v[k]),      v = u + d  ("input")  or  v = u  ("output")
    y[k]   = C x[k] + Cd d + y_off,    Cd = 0  ("input")  or  Cd = I  ("output")
    d[k+1] = d[k]

* :meth:`PredictionModel.head`: ``F`` is the head's own right-hand side
  (:func:`mimo_cmp.plants.head.dynamics`, the simulator's equations) integrated over one
  sample by the simulator's RK4, with the smooth flow limit of the NMPC
  (:func:`mimo_cmp.controllers.mpc.nmpc.smooth_clip`); states as in
  :mod:`mimo_cmp.plants.head` (kPa, cm^3), ``C = [I 0]``, ``y_off = 0``.
* :meth:`PredictionModel.linear`: ``F(x, v) = A x + B (v - u_op)`` for a
  :class:`~mimo_cmp.plants.linear.LinearModel` (deviation states), ``C`` its output map and
  ``y_off = y_op``; used to check the nonlinear machinery against the linear MPC.

The disturbance models: ``"output"`` (a step on each measured pressure, kPa; the DMC
scheme) and ``"input"`` (an offset on each valve command, V). Which one the nonlinear MPC
family uses by default, and why, is in ``docs/mpc.md``.

The sensitivities ``F``, ``dF/dx``, ``dF/dv`` of ``N`` stages are one CasADi function
generated once and compiled with the system C compiler (:func:`mimo_cmp.codegen.compile_function`;
CasADi's virtual machine when there is none, :attr:`StageEvaluator.mode` says which). The
head's parameters are an *input* of the generated code, not constants in it, so one
compiled library serves every head (design heads, perturbed plants) with the same horizon,
sample time and disturbance model.

Extended Kalman filter
----------------------
:class:`ExtendedKalmanFilter` estimates the augmented state ``z = [x; d]`` from the
measured pressures, with process noise ``Q = diag(q_x I, q_d I)`` per sample and
measurement noise ``R = r I`` (with a :class:`DisturbanceAdaptation`, ``q_d`` per zone scheduled on the
innovations between a quiet level and ``q_d``). It is split the way a real-time loop needs it:

* :meth:`~ExtendedKalmanFilter.correct` (when a measurement arrives):
  ``z = z^- + L (y - C z^-)`` with the gain ``L`` computed beforehand -- one
  matrix-vector product; optionally with the disturbance's rows of ``L`` weighted (0: that
  entry held; the real-time NMPC's hold after a set-point change), the covariance then
  updated in Joseph form with the gain used;
* :meth:`~ExtendedKalmanFilter.predict` (after the command is applied): the covariance
  update ``P = (I - L H) P^-`` (the gain is the optimal one; the covariance is kept
  symmetric), the prediction
  ``z^- = [F(x, v); d]``, ``P^- = A_z P A_z' + Q`` with the Jacobian ``A_z`` at the
  estimate, and the next gain ``L = P^- H' (H P^- H' + R)^{-1}``: one call of a generated
  function (:class:`FilterStep`, compiled like the sensitivities, CasADi's VM without a compiler).

The measurement is linear in ``z``, so on a linear model the filter is the linear Kalman
filter, and its gain converges to the steady-state gain of the DARE
(``tests/test_estimation.py``). It starts (:meth:`~ExtendedKalmanFilter.start`) at the
steady state that explains the first measurement with the command holding it, with the
steady-state covariance of the linearisation there, so that a start is bumpless.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from types import SimpleNamespace

import numpy as np
import scipy.linalg

from mimo_cmp import validation
from mimo_cmp.codegen import compile_function
from mimo_cmp.plants import head as _head
from mimo_cmp.plants.linear import LinearModel
from mimo_cmp.plants.params import HeadParams, Plant

__all__ = ["DISTURBANCE_MODELS", "DisturbanceAdaptation", "ExtendedKalmanFilter", "FilterStep", "PredictionModel", "StageEvaluator", "head_parameter_vector"]

N_U = 4
#: Disturbance models of :class:`PredictionModel`: a step on each measured pressure (kPa) or an
#: offset on each valve command (V).
DISTURBANCE_MODELS = ("output", "input")

_ZONE_FIELDS = ("volume", "compliance", "resistance", "fill_max", "vent_max", "creep_gain", "valve_gain", "valve_tau",
                "leak")
_WALL_FIELDS = ("wall_max", "wall_psat")
_SCALAR_FIELDS = ("creep_tau", "wall_tau", "p_atm")
#: length of :func:`head_parameter_vector`: 9 zone fields x 4, 2 wall fields x 3, 3 scalars, the smoothing width
N_HEAD_PARAMS = 4 * len(_ZONE_FIELDS) + 3 * len(_WALL_FIELDS) + len(_SCALAR_FIELDS) + 1


def head_parameter_vector(head: HeadParams, smooth_flow) -> np.ndarray:
    """The head's parameters as the input vector of the generated sensitivities.

    Parameters
    ----------
    head : HeadParams
    smooth_flow : float or None, cm^3/s
        Smoothing width of the flow limit (``None``: the exact clip; the entry is then 0 and unused).

    Returns
    -------
    (N_HEAD_PARAMS,) ndarray
        Zone fields (4 each), wall fields (3 each), ``creep_tau``, ``wall_tau``, ``p_atm``, the width.
    """
    parts = [np.asarray(getattr(head, f), dtype=float).ravel() for f in _ZONE_FIELDS + _WALL_FIELDS]
    parts.append(np.array([float(getattr(head, f)) for f in _SCALAR_FIELDS]))
    parts.append(np.array([0.0 if smooth_flow is None else float(smooth_flow)]))
    return np.concatenate(parts)


def _symbolic_params(theta):
    """The namespace :func:`mimo_cmp.plants.head.dynamics` evaluates, from a symbolic parameter vector."""
    import casadi as ca

    ns, o = {}, 0
    for name in _ZONE_FIELDS:
        ns[name] = theta[o:o + 4]
        o += 4
    for name in _WALL_FIELDS:
        ns[name] = theta[o:o + 3]
        o += 3
    for name in _SCALAR_FIELDS:
        ns[name] = theta[o]
        o += 1
    ns["lag_tau"] = ca.vertcat(ns["valve_tau"], ca.repmat(ns["creep_tau"], 4, 1), ca.repmat(ns["wall_tau"], 3, 1))
    ns["neg_vent_max"] = -ns["vent_max"]
    # the reciprocals plants.head.dynamics multiplies by
    ns["inv_lag_tau"] = 1.0 / ns["lag_tau"]
    ns["inv_resistance"] = 1.0 / ns["resistance"]
    ns["inv_wall_psat"] = 1.0 / ns["wall_psat"]
    return SimpleNamespace(**ns), theta[o]


class _SmoothOps:
    """CasADi shim of :func:`~mimo_cmp.plants.head.dynamics` with the smooth flow clip of a (symbolic) width."""

    def __init__(self, width):
        self._base = _head.casadi_ops()
        self.width = width

    def __getattr__(self, name):
        return getattr(self._base, name)

    def clip(self, x, lo, hi):
        from mimo_cmp.controllers.mpc.nmpc import smooth_clip

        return smooth_clip(x, lo, hi, self.width, self._base.ca)


def _rk4(x, v, prm, ops, h, n_substeps):
    """The simulator's RK4 of the head over one sample (``n_substeps`` steps of ``h``)."""
    for _ in range(n_substeps):
        k1 = _head.dynamics(x, v, prm, ops)
        k2 = _head.dynamics(x + 0.5 * h * k1, v, prm, ops)
        k3 = _head.dynamics(x + 0.5 * h * k2, v, prm, ops)
        k4 = _head.dynamics(x + h * k3, v, prm, ops)
        x = x + (h / 6.0) * (k1 + 2.0 * (k2 + k3) + k4)
    return x


class StageEvaluator:
    """``F`` and its Jacobians at ``n`` stages in one call of a generated function.

    ``evaluate(X, V)`` with ``X`` (n, nx) and ``V`` (n, 4) returns ``Xn`` (n, nx) (``F`` at
    each stage), ``A`` (n, nx, nx) (``dF/dx``) and ``B`` (n, nx, 4) (``dF/dv``). The
    function is compiled with the system C compiler and called through ``ctypes`` with
    preallocated buffers (:meth:`mimo_cmp.codegen.CompiledFunction.raw`), or run on CasADi's
    VM when nothing compiles.

    Attributes
    ----------
    n, nx : int
    mode : {"compiled", "vm"}
    compiled : mimo_cmp.codegen.CompiledFunction
    """

    def __init__(self, function, n, nx, params=None):
        self.n, self.nx = int(n), int(nx)
        self.source = function
        self.compiled = compile_function(function)
        self.mode = self.compiled.mode
        self._f = self.compiled.function
        self._params = None if params is None else np.asarray(params, dtype=float)
        self._raw = self.compiled.raw() if self.mode == "compiled" else None
        if self._raw is not None and self._params is not None:
            self._raw.inputs[2][:] = self._params  # the head's parameters, written once

    def describe(self) -> dict:
        """For manifests: how the sensitivities are evaluated (compiled or VM, and why)."""
        return {**self.compiled.describe(), "stages": self.n}

    @property
    def buffers(self):
        """``(Xn, J)``: the compiled caller's output buffers, ``Xn`` (n * nx,) and ``J = [A B]`` (n * nx * (nx + 4),),
        C order by stage, row and column (``None`` on the VM). Written by :meth:`run`."""
        return None if self._raw is None else (self._raw.outputs[0], self._raw.outputs[1])

    def run(self, X, V):
        """The compiled function at the stages ``X`` (n, nx), ``V`` (n, 4), its results left in :attr:`buffers`
        (no copies; compiled mode only: ``RuntimeError`` on the VM)."""
        r = self._raw
        if r is None:
            raise RuntimeError("StageEvaluator.run needs the compiled function (the VM has no buffers)")
        r.inputs[0][:] = X.reshape(-1)
        r.inputs[1][:] = V.reshape(-1)
        r()

    def evaluate(self, X, V):
        """``(Xn, A, B)`` at the stages ``X`` (n, nx), ``V`` (n, 4); fresh arrays."""
        n, nx = self.n, self.nx
        if self._raw is not None:
            r = self._raw
            r.inputs[0][:] = X.reshape(-1)  # (nx, n) column-major = (n, nx) row-major
            r.inputs[1][:] = V.reshape(-1)
            r()
            xn = r.outputs[0].reshape(n, nx).copy()
            jt = r.outputs[1].reshape(n, nx, nx + N_U).copy()
        else:
            args = [X.T, V.T] + ([] if self._params is None else [self._params])
            out = self._f(*args)
            xn = np.array(out[0]).T.copy()
            jt = np.array(out[1]).reshape(nx + N_U, nx * n, order="F").T.reshape(n, nx, nx + N_U).copy()
        return xn, jt[:, :, :nx], jt[:, :, nx:]


class FilterStep:
    """:meth:`ExtendedKalmanFilter.predict` as one generated function: covariance update, time update, next gain.

    ``f(x, v, d, P_prior, L, w, joseph, q, R[, theta]) -> (x_next, P_prior_next, L_next)``: with ``L_w`` the gain
    ``L`` with its disturbance rows scaled by ``w``, the covariance of the estimate is
    ``P = P^- - L (H P^-)`` (``joseph = 0``, the optimal gain) or the Joseph form
    ``(I - L_w H) P^- (I - L_w H)' + L_w R L_w'`` (``joseph = 1``); then the prediction
    ``x_next = F(x, v)``, ``P^-_next = A_z P A_z' + Q`` (symmetrised) with the Jacobian ``A_z`` at the
    estimate, and the next gain ``L_next = P^-_next H' (H P^-_next H' + R)^{-1}``; ``Q = diag(q)``. The
    operations (and their order) of the NumPy filter it replaced, in one call; compiled with the system C
    compiler, or on CasADi's VM when nothing compiles. The noise covariances are inputs, so one library
    serves every tuning.

    Parameters
    ----------
    model : PredictionModel

    Attributes
    ----------
    mode : {"compiled", "vm"}
    compiled : mimo_cmp.codegen.CompiledFunction
    """

    def __init__(self, model):
        import casadi as ca

        nx = model.nx
        nz = nx + N_U
        self.nx, self.nz = nx, nz
        inp = model.disturbance == "input"
        stage = model._stage_function()
        H = ca.DM(np.hstack([model.C, model.Cd]))
        x, v, d = ca.MX.sym("x", nx), ca.MX.sym("v", N_U), ca.MX.sym("d", N_U)
        Pm, L = ca.MX.sym("P_prior", nz, nz), ca.MX.sym("L", nz, N_U)
        wt, jos = ca.MX.sym("w", N_U), ca.MX.sym("joseph")
        q, Rd = ca.MX.sym("q", nz), ca.MX.sym("R", N_U, N_U)
        Qd = ca.diag(q)
        ins = [x, v, d, Pm, L, wt, jos, q, Rd]
        names = ["x", "v", "d", "P_prior", "L", "w", "joseph", "q", "R"]
        args = [x, v]
        if model._params is not None:
            theta = ca.MX.sym("theta", model._params.size)
            ins.append(theta)
            names.append("theta")
            args.append(theta)
        P_opt = Pm - ca.mtimes(L, ca.mtimes(H, Pm))
        Lw = ca.vertcat(L[:nx, :], L[nx:, :] * ca.repmat(wt, 1, N_U))
        IL = ca.DM.eye(nz) - ca.mtimes(Lw, H)
        P_jos = ca.mtimes(ca.mtimes(IL, Pm), IL.T) + ca.mtimes(ca.mtimes(Lw, Rd), Lw.T)
        P = ca.if_else(jos, P_jos, P_opt)
        xn, A, B = stage(*args)
        Az = ca.blockcat([[A, B if inp else ca.MX(nx, N_U)], [ca.MX(N_U, nx), ca.MX.eye(N_U)]])
        Pn = ca.mtimes(ca.mtimes(Az, P), Az.T) + Qd
        Pn = 0.5 * (Pn + Pn.T)
        PH = ca.mtimes(Pn, H.T)
        # the gain through a 4 x 4 solve (an SX function: QR, generated inline)
        Ss, Bs = ca.SX.sym("S", N_U, N_U), ca.SX.sym("B", N_U, nz)
        gain_solve = ca.Function("kf_gain_solve", [Ss, Bs], [ca.solve(Ss, Bs)])
        Ln = gain_solve(ca.mtimes(H, PH) + Rd, PH.T).T
        tag = "_".join(str(q) for q in (model._key or ("lin", id(model)))).replace(".", "p").replace("-", "m")
        f = ca.Function(f"mimo_ekf_{tag}", ins, [xn, ca.densify(Pn), ca.densify(Ln)], names,
                        ["x_next", "P_prior_next", "L_next"])
        self.source = f
        self.compiled = compile_function(f)
        self.mode = self.compiled.mode
        self._params = None if model._params is None else np.asarray(model._params, dtype=float)

    def describe(self) -> dict:
        """For manifests: how the filter's prediction is evaluated (compiled or VM, and why)."""
        return self.compiled.describe()

    def caller(self, Q, R):
        """``call(x, v, d, P_prior, L, w, joseph[, q]) -> (x_next, P_prior_next, L_next)`` for the process noise
        ``Q`` (diagonal, nz x nz) and measurement noise ``R`` (4 x 4), with its own buffers (fresh arrays are
        returned: the filter keeps them). ``q`` (nz,), when given, replaces ``diag(Q)`` from this call on (an
        adaptive filter's process noise)."""
        nz = self.nz
        q, R = np.ascontiguousarray(np.diag(Q), dtype=float), np.asarray(R, dtype=float)
        if self.mode == "compiled":
            from mimo_cmp.codegen import RawCall

            raw = RawCall(self.compiled.library, self.compiled.function)
            raw.inputs[7][:] = q
            raw.inputs[8][:] = R.T.reshape(-1)
            if self._params is not None:
                raw.inputs[9][:] = self._params
            i = raw.inputs
            o = raw.outputs

            def call(x, v, d, P, L, w, joseph, q=None):
                if q is not None:
                    i[7][:] = q
                i[0][:] = x
                i[1][:] = v
                i[2][:] = d
                i[3][:] = P.T.reshape(-1)  # column-major
                i[4][:] = L.T.reshape(-1)  # column-major
                i[5][:] = w
                i[6][0] = joseph
                raw()
                return o[0].copy(), o[1].reshape(nz, nz).copy(), o[2].reshape(N_U, nz).T.copy()

            return call
        fn = self.compiled.function
        extra = [] if self._params is None else [self._params]

        q_vm = [q]

        def call_vm(x, v, d, P, L, w, joseph, q=None):
            if q is not None:
                q_vm[0] = np.array(q, dtype=float)
            xn, Pn, Ln = fn(x, v, d, P, L, w, float(joseph), q_vm[0], R, *extra)
            return np.asarray(xn).ravel(), np.asarray(Pn), np.asarray(Ln)

        return call_vm


class PredictionModel:
    """Discrete-time prediction model with a constant disturbance (see the module docstring).

    Build it with :meth:`head` or :meth:`linear`.

    Attributes
    ----------
    nx : int
        Model states (15 for the head).
    disturbance : {"output", "input"}
    C : (4, nx) ndarray
        Output map of the states (kPa).
    Cd : (4, 4) ndarray
        Output map of the disturbance (``I`` for ``"output"``, 0 for ``"input"``).
    y_off : (4,) ndarray, kPa
    dt : float, s
    kind : {"head", "linear"}
    disturbance_gain : (4,) ndarray
        Steady pressure per unit disturbance, kPa per unit of ``d`` (1 for ``"output"``; the
        valve gain, kPa/V, for ``"input"``): the controllers give the disturbance's random-walk
        variance in kPa^2 and divide it by the square of this.
    """

    def __init__(self, *, kind, nx, dt, disturbance, C, y_off, builder, params, steady, describe, gain=None,
                 x_lower=None):
        self.kind = kind
        self.nx = int(nx)
        self.dt = float(dt)
        self.disturbance = validation.choice("disturbance", disturbance, DISTURBANCE_MODELS)
        self.C = np.asarray(C, dtype=float)
        self.Cd = np.eye(N_U) if self.disturbance == "output" else np.zeros((N_U, N_U))
        self.y_off = np.asarray(y_off, dtype=float)
        self._builder = builder   # (x, v, theta or None) -> x_next (CasADi)
        self._params = params     # numeric parameter vector of the generated code (None: constants)
        self._steady = steady     # (steady_maps, start) callables
        self._describe = describe
        self._evaluators = {}
        self.disturbance_gain = np.ones(N_U) if self.disturbance == "output" else np.abs(np.asarray(gain, float))
        self.x_lower = None if x_lower is None else np.asarray(x_lower, dtype=float)

    def project(self, x, d, u):
        """The estimate ``(x, d)`` made physical, in place: states above :attr:`x_lower`; for the input
        model, an effective valve command ``u + d`` of at least 0 V (a valve cannot deliver a negative
        pressure). Returns whether anything moved.

        A vented chamber is the case this is for: measurement noise below 0 kPa would otherwise pull
        the estimated pressure (and, for the input model, the valve offset) below what the head can
        reach, and the controller would open the valve to lift it (``docs/mpc.md``).
        """
        moved = False
        if self.x_lower is not None:
            low = x < self.x_lower
            if low.any():
                x[low] = self.x_lower[low]
                moved = True
        if self.disturbance == "input" and u is not None:
            low = u + d < 0.0
            if low.any():
                d[low] = -u[low]
                moved = True
        return moved

    def disturbance_variance(self, q_kpa2):
        """The disturbance's random-walk variance in its own unit for ``q_kpa2`` (kPa^2 per sample)."""
        return np.asarray(q_kpa2, dtype=float) / self.disturbance_gain**2

    # --- constructors ----------------------------------------------------------------
    @classmethod
    def head(cls, head, *, dt=0.01, n_substeps=1, smooth_flow=None, disturbance="output") -> PredictionModel:
        """The head's equations over one sample (RK4), smooth flow limit of width ``smooth_flow``.

        Parameters
        ----------
        head : HeadParams or Plant
            The design head.
        dt : float, s
        n_substeps : int
            RK4 steps per sample.
        smooth_flow : float or None, cm^3/s
            Width of the smooth flow clip (:func:`~mimo_cmp.controllers.mpc.nmpc.smooth_clip`);
            ``None``: the exact clip.
        disturbance : {"output", "input"}
        """
        head = head.head if isinstance(head, Plant) else head
        if not isinstance(head, HeadParams):
            raise TypeError(f"head must be a HeadParams or a Plant, got {type(head).__name__}")
        dt = validation.positive("dt", dt, unit="s")
        n_substeps = validation.positive_int("n_substeps", n_substeps)
        if smooth_flow is not None:
            smooth_flow = validation.positive("smooth_flow", smooth_flow, unit="cm^3/s")
        h = dt / n_substeps
        K = _head.held_pressure(np.ones(N_U), head)  # static gain through the leak, K / (1 + R leak)
        numeric = _head.casadi_params(head)

        def builder(x, v, theta=None):
            if theta is None:  # constants (the NLP of the converged NMPC)
                prm = numeric
                ops = _head.casadi_ops() if smooth_flow is None else _SmoothOps(float(smooth_flow))
            else:
                prm, width = _symbolic_params(theta)
                ops = _head.casadi_ops() if smooth_flow is None else _SmoothOps(width)
            return _rk4(x, v, prm, ops, h, n_substeps)

        def steady_maps():
            # the head holds p at equilibrium with p_valve = p (1 + R leak) = K_valve v: v = r / K
            Mr = np.diag(1.0 / K)
            Md = -np.diag(1.0 / K) if disturbance == "output" else -np.eye(N_U)
            return Mr, np.zeros(N_U), Md

        def start(y0, u0):
            if disturbance == "output":
                x, _ = _head.steady_state(K * u0, head)
                return x, y0 - x[:4]
            x, _ = _head.steady_state(y0, head)
            return x, y0 / K - u0

        C = np.hstack([np.eye(N_U), np.zeros((N_U, _head.NX - N_U))])
        info = {"kind": "head", "integrator": f"RK4, {n_substeps} step(s) per sample", "smooth_flow": smooth_flow,
                "disturbance": disturbance, "dt": dt}
        model = cls(kind="head", nx=_head.NX, dt=dt, disturbance=disturbance, C=C, y_off=np.zeros(N_U),
                    builder=builder, params=head_parameter_vector(head, smooth_flow), steady=(steady_maps, start),
                    describe=info, gain=K,
                    # gauge pressures of the chambers and the valve outlets: never below the atmosphere
                    x_lower=np.concatenate([np.zeros(8), np.full(_head.NX - 8, -np.inf)]))
        model._key = ("head", n_substeps, smooth_flow is None, dt, disturbance)
        return model

    @classmethod
    def linear(cls, model: LinearModel, *, dt=0.01, disturbance="output") -> PredictionModel:
        """``x+ = A x + B (v - u_op)``, ``y = C x + y_op + Cd d`` for a linear design model.

        Parameters
        ----------
        model : LinearModel
            Continuous (discretised here, zero-order hold) or discrete with ``dt``; ``D = 0``.
        dt : float, s
        disturbance : {"output", "input"}
        """
        if not isinstance(model, LinearModel):
            raise TypeError(f"model must be a LinearModel, got {type(model).__name__}")
        dt = validation.positive("dt", dt, unit="s")
        if model.n_inputs != N_U or model.n_outputs != N_U:
            raise ValueError(f"the model must have 4 inputs and 4 outputs, got {model.n_inputs}, {model.n_outputs}")
        if model.is_discrete:
            if abs(model.dt - dt) > 1e-12 * dt:
                raise ValueError(f"discrete model has dt {model.dt} s, controller dt {dt} s")
            dm = model
        else:
            dm = model.discretize(dt)
        if np.any(dm.D != 0):
            raise ValueError("the model must be strictly proper (D = 0)")
        A, B, C = np.array(dm.A), np.array(dm.B), np.array(dm.C)
        u_op, y_op = np.array(dm.u_op), np.array(dm.y_op)
        nx = A.shape[0]

        def builder(x, v, theta=None):
            import casadi as ca

            return ca.mtimes(ca.DM(A), x) + ca.mtimes(ca.DM(B), v - ca.DM(u_op))

        # steady state: [I - A, -B; C, 0] [xs; vs - u_op] = [0; r - y_op - Cd d]
        Mss = np.block([[np.eye(nx) - A, -B], [C, np.zeros((N_U, N_U))]])
        if np.linalg.cond(Mss) > 1e12:
            raise ValueError("the model has a transmission zero at z = 1: no steady-state command")
        T = np.linalg.inv(Mss)[:, nx:]  # [xs; dv] per unit (r - y_op - Cd d)
        Tx, Tu = T[:nx], T[nx:]

        def steady_maps():
            Cd = np.eye(N_U) if disturbance == "output" else np.zeros((N_U, N_U))
            Mr = Tu
            m0 = u_op - Tu @ y_op
            Md = -Tu @ Cd - (np.eye(N_U) if disturbance == "input" else 0.0)
            return Mr, m0, Md

        def start(y0, u0):
            if disturbance == "output":
                xs = np.linalg.solve(np.eye(nx) - A, B @ (u0 - u_op))
                return xs, y0 - y_op - C @ xs
            xs = Tx @ (y0 - y_op)
            vs = Tu @ (y0 - y_op) + u_op
            return xs, vs - u0

        info = {"kind": "linear", "states": nx, "disturbance": disturbance, "dt": dt}
        dc_gain = np.diag(C @ np.linalg.solve(np.eye(nx) - A, B))  # steady kPa per V, each zone
        out = cls(kind="linear", nx=nx, dt=dt, disturbance=disturbance, C=C, y_off=y_op, builder=builder, params=None,
                  steady=(steady_maps, start), describe=info, gain=dc_gain)
        out._key = None
        return out

    # --- what the controllers and the filter use ---------------------------------------
    def describe(self) -> dict:
        """For manifests: the kind of model, integrator, smoothing, disturbance model."""
        return dict(self._describe)

    def casadi_step(self):
        """``F(x, u, d) -> x_next`` as a CasADi ``Function`` (SX, numeric parameters), for an NLP."""
        import casadi as ca

        x = ca.SX.sym("x", self.nx)
        u = ca.SX.sym("u", N_U)
        d = ca.SX.sym("d", N_U)
        v = u + d if self.disturbance == "input" else u
        return ca.Function("F", [x, u, d], [self._builder(x, v)], ["x", "u", "d"], ["x_next"])

    def command(self, u, d):
        """The command ``v`` the model's valves see: ``u + d`` (input disturbance) or ``u``."""
        return u + d if self.disturbance == "input" else u

    def _stage_function(self):
        """``(x, v[, theta]) -> (F, dF/dx, dF/dv)`` of one stage, dense (a CasADi SX function)."""
        import casadi as ca

        x = ca.SX.sym("x", self.nx)
        v = ca.SX.sym("v", N_U)
        if self._params is not None:
            theta = ca.SX.sym("theta", self._params.size)
            xn, ins = self._builder(x, v, theta), [x, v, theta]
        else:
            xn, ins = self._builder(x, v), [x, v]
        return ca.Function("stage_lin", ins, [xn, ca.densify(ca.jacobian(xn, x)), ca.densify(ca.jacobian(xn, v))])

    def filter_step(self) -> FilterStep:
        """The extended Kalman filter's covariance update and time update as one generated function
        (:class:`FilterStep`, built once)."""
        if "filter" not in self._evaluators:
            self._evaluators["filter"] = FilterStep(self)
        return self._evaluators["filter"]

    def evaluator(self, n) -> StageEvaluator:
        """The compiled sensitivities of ``n`` stages (built once per model and ``n``)."""
        n = validation.positive_int("n", n)
        if n not in self._evaluators:
            import casadi as ca

            x = ca.SX.sym("x", self.nx)
            v = ca.SX.sym("v", N_U)
            if self._params is not None:
                theta = ca.SX.sym("theta", self._params.size)
                xn = self._builder(x, v, theta)
                ins, names = [x, v, theta], ["x", "v", "theta"]
            else:
                xn = self._builder(x, v)
                ins, names = [x, v], ["x", "v"]
            jt = ca.densify(ca.jacobian(xn, ca.vertcat(x, v)).T)  # (nx + 4, nx): transposed, see StageEvaluator
            one = ca.Function("stage", ins, [xn, jt])
            # the parameters are the same at every stage (not mapped)
            f = one if n == 1 else one.map("stages", "serial", n, [2] if len(ins) == 3 else [], [])
            sym = [ca.MX.sym(nm, f.size1_in(i), f.size2_in(i)) for i, nm in enumerate(names)]
            tag = "_".join(str(k) for k in (self._key or ("lin", id(self)))).replace(".", "p").replace("-", "m")
            name = f"mimo_rti_{tag}_n{n}"
            g = ca.Function(name, sym, f.call(sym), names, ["x_next", "jac_t"])
            self._evaluators[n] = StageEvaluator(g, n, self.nx, self._params)
        return self._evaluators[n]

    def steady_maps(self):
        """``(Mr, m0, Md)``: the model's steady command for set pressures ``r`` under ``d`` is ``Mr r + m0 + Md d``."""
        return self._steady[0]()

    def start(self, y0, u0):
        """``(x0, d0)``: the steady state held by ``u0`` (V) and the disturbance that explains ``y0`` (kPa)."""
        y0 = validation.array("y0", y0, (N_U,), unit="kPa")
        u0 = validation.array("u0", u0, (N_U,), unit="V")
        x, d = self._steady[1](y0, u0)
        return np.array(x, dtype=float), np.array(d, dtype=float)

    def output(self, x, d):
        """Predicted pressures ``C x + Cd d + y_off``, kPa."""
        return self.C @ x + self.Cd @ d + self.y_off


@dataclass(frozen=True)
class DisturbanceAdaptation:
    """Innovation-scheduled disturbance noise of :class:`ExtendedKalmanFilter`: quiet at rest, fast on an event.

    A random-walk disturbance that is fast enough to reject a supply drop or a leak within a few
    samples also passes the sensor's noise to the commands at rest. With an adaptation, each zone's
    random-walk variance follows whether that zone's innovations have a mean: a disturbance the
    estimate does not yet explain biases them, the sensor's noise does not. Before each prediction
    the last innovation ``e`` (kPa) joins an exponential average ``m += (e - m) / n_avg``, scored in
    units of that average's variance under white noise of the filter's measurement variance ``r``,
    ``s = m^2 (2 n_avg - 1) / r`` (about chi-square with one degree of freedom at rest). The score
    sets a weight ``w = clip((s - score_low) / (score_high - score_low), 0, 1)`` which falls by at
    most ``1 / n_release`` per sample (an event's correction is finished at the event level, not
    dropped when its innovations first look white), and the zone's variance is
    ``q_d quiet_ratio^(1 - w)``: ``quiet_ratio q_d`` at rest, the filter's ``q_d`` on an event. The covariance
    and the gain follow the variance used (the filter's own equations). The defaults are the real-time
    NMPC's (``docs/mpc.md``, "Quiet at rest, fast on an event": how they were chosen).

    Parameters
    ----------
    quiet_ratio : float in (0, 1]
        Random-walk variance at rest, as a fraction of the filter's ``q_d`` (1: the plain filter).
    n_avg : float, samples
        Averaging of the innovations (>= 1; 1: the last sample's alone).
    score_low, score_high : float
        Score at which the variance starts to rise, and at which it reaches the event level
        (``0 < score_low < score_high``).
    n_release : float, samples
        The weight's fastest fall from 1 to 0 (>= 1; 1: it follows the score).
    """

    quiet_ratio: float = 0.02
    n_avg: float = 4.0
    score_low: float = 2.0
    score_high: float = 9.0
    n_release: float = 25.0

    def __post_init__(self):
        validation.real("quiet_ratio", self.quiet_ratio, lo=0.0, lo_open=True, hi=1.0)
        validation.real("n_avg", self.n_avg, lo=1.0, unit="samples")
        validation.real("n_release", self.n_release, lo=1.0, unit="samples")
        validation.positive("score_low", self.score_low)
        if not (validation.positive("score_high", self.score_high) > self.score_low):
            raise validation.InputValueError(f"score_high must exceed score_low, got score_low={self.score_low!r}, "
                                             f"score_high={self.score_high!r}")

    @staticmethod
    def check(name, value):
        """``value`` if it is a :class:`DisturbanceAdaptation` or None, else ``TypeError`` naming ``name``."""
        if value is not None and not isinstance(value, DisturbanceAdaptation):
            raise TypeError(f"{name} must be a DisturbanceAdaptation or None, got {type(value).__name__}")
        return value

    def to_dict(self) -> dict:
        """The fields (for manifests)."""
        return dataclasses.asdict(self)

    def weight(self, score):
        """Position between the quiet (0) and the event (1) level for a ``score`` (4,), on the log scale."""
        return np.clip((np.asarray(score, dtype=float) - self.score_low) / (self.score_high - self.score_low),
                       0.0, 1.0)


class ExtendedKalmanFilter:
    """Extended Kalman filter on ``z = [x; d]`` of a :class:`PredictionModel` (see the module docstring).

    Parameters
    ----------
    model : PredictionModel
    q_x : float or (nx,) array_like
        Process noise variance of each model state per sample (kPa^2, cm^6).
    q_d : float or (4,) array_like
        Random-walk variance of the disturbance per sample (kPa^2 or V^2).
    r : float, kPa^2
        Measurement noise variance of each pressure.
    project : bool
        After each correction, make the estimate physical (:meth:`PredictionModel.project`, with
        the last command applied); the covariance is left as the filter computed it. Without
        limits in the model (a linear model) there is nothing to project.
    adapt : DisturbanceAdaptation, optional
        Schedule each zone's disturbance variance between ``adapt.quiet_ratio q_d`` and ``q_d`` on its
        innovations (None: ``q_d`` always, the plain filter).

    Attributes
    ----------
    x_prior, d_prior : ndarray
        Prediction for the coming measurement (set by :meth:`start` and :meth:`predict`).
    x, d : ndarray
        Estimate after the last :meth:`correct`.
    gain : (nx + 4, 4) ndarray
        Gain ``L`` of the coming measurement update.
    P_prior : (nx + 4, nx + 4) ndarray
    score : (4,) ndarray or None
        The adaptation's score of each zone's averaged innovation (None without ``adapt``).
    q_d_now : (4,) ndarray
        The disturbance variance of the coming prediction (the disturbance's unit squared per sample).
    """

    def __init__(self, model: PredictionModel, *, q_x, q_d, r, project=True, adapt=None):
        if not isinstance(model, PredictionModel):
            raise TypeError(f"model must be a PredictionModel, got {type(model).__name__}")
        self.model = model
        nx = model.nx
        qx = validation.per_element("q_x", q_x, nx, lo=0.0)
        qd = validation.per_element("q_d", q_d, N_U, lo=0.0, lo_open=True)
        self.r = validation.positive("r", r, unit="kPa^2")
        self.adapt = DisturbanceAdaptation.check("adapt", adapt)
        if adapt is not None:
            quiet = qd * adapt.quiet_ratio
            self._log_qd = np.log(quiet), -np.log(adapt.quiet_ratio)  # log of the quiet level; up to the event's
            qd = quiet  # at rest to start
        self.score = self._e_avg = self._w = None  # the adaptation's state (start() sets it)
        self.Q = np.diag(np.concatenate([qx, qd]))
        self._q = np.diag(self.Q).copy()
        self.q_d_now = self._q[nx:]
        self.R = self.r * np.eye(N_U)
        self.H = np.hstack([model.C, model.Cd])
        self._nz = nx + N_U
        self._eval = model.evaluator(1)
        self._I = np.eye(self._nz)
        self.project = validation.boolean("project", project)
        self.x_prior = self.d_prior = self.x = self.d = None
        self.P_prior = self.gain = None
        self._u_last = None
        self._d_weight = None  # the disturbance rows' weights of the last correction (None: all 1)
        self._ones = np.ones(N_U)
        self._step = model.filter_step().caller(self.Q, self.R)  # predict(): one generated call

    def transition(self, x, u, d):
        """The augmented model's step and its Jacobian at ``(x, u, d)``: ``(z_next, A_z)``.

        Parameters
        ----------
        x : (nx,) ndarray
            Model state (kPa, cm^3).
        u : (4,) ndarray, V
            Command applied over the sample.
        d : (4,) ndarray
            Disturbance (kPa, output model; V, input model), held.

        Returns
        -------
        z_next : (nx + 4,) ndarray
            ``[F(x, v); d]``.
        A_z : (nx + 4, nx + 4) ndarray
            Its Jacobian in ``[x; d]``.
        """
        nx = self.model.nx
        xn, A, B = self._eval.evaluate(x[None, :], self.model.command(u, d)[None, :])
        Az = np.zeros((self._nz, self._nz))
        Az[:nx, :nx] = A[0]
        if self.model.disturbance == "input":
            Az[:nx, nx:] = B[0]
        Az[nx:, nx:] = np.eye(N_U)
        return np.concatenate([xn[0], d]), Az

    def _set_gain(self, P_prior):
        self.P_prior = 0.5 * (P_prior + P_prior.T)
        PH = self.P_prior @ self.H.T
        self.gain = np.linalg.solve(self.H @ PH + self.R, PH.T).T

    def start(self, y0, u0):
        """Start at the steady state explaining ``y0`` (kPa) held by ``u0`` (V), steady-state covariance.

        The covariance is the stabilising solution of the DARE of the linearisation there (the
        filter's own fixed point at that equilibrium), so the first gain is the steady one.
        """
        x0, d0 = self.model.start(y0, u0)
        _, Az = self.transition(x0, np.asarray(u0, dtype=float), d0)
        try:
            Q = self.Q if np.min(np.diag(self.Q)) > 0 else self.Q + 1e-12 * self._I  # the DARE needs Q > 0 here
            P = scipy.linalg.solve_discrete_are(Az.T, self.H.T, Q, self.R)
            if not np.all(np.isfinite(P)):
                raise ValueError("non-finite DARE solution")
        except (ValueError, np.linalg.LinAlgError, scipy.linalg.LinAlgError):
            P = self.Q * 10.0 + 1e-6 * self._I  # a safe start: the covariance converges in a few samples
        self.x_prior, self.d_prior = x0, d0
        self.x, self.d = x0.copy(), d0.copy()
        self._set_gain(P)
        self._innovation = np.zeros(N_U)
        self._u_last = np.array(u0, dtype=float)
        if self.adapt is not None:
            self.score, self._e_avg, self._w = np.zeros(N_U), np.zeros(N_U), np.zeros(N_U)
            self._q[:] = np.diag(self.Q)

    def innovation(self, y):
        """``y - C x^- - Cd d^- - y_off`` (4,), kPa: the new information in a measurement."""
        return y - self.model.output(self.x_prior, self.d_prior)

    def correct(self, y, innovation=None, disturbance_weight=1.0):
        """Measurement update with ``y`` (4,) kPa; returns ``(x, d)``.

        Parameters
        ----------
        y : (4,) ndarray, kPa
        innovation : (4,) ndarray, kPa, optional
            When the caller already computed it (:meth:`innovation`).
        disturbance_weight : float or (4,) array_like in [0, 1]
            Fraction of the Kalman correction applied to each disturbance entry (1: the filter; 0:
            that entry held, the states corrected with their own gain rows). With a weight below 1 the gain is not the optimal one, and :meth:`predict` updates the
            covariance in Joseph form with the gain actually used, so ``P`` stays the error
            covariance of the estimate.
        """
        e = self.innovation(y) if innovation is None else innovation
        dz = self.gain @ e
        nx = self.model.nx
        if (isinstance(disturbance_weight, float) and disturbance_weight == 1.0) or np.all(
                np.asarray(disturbance_weight) == 1.0):
            self._d_weight = None
        else:
            self._d_weight = validation.per_element("disturbance_weight", disturbance_weight, N_U, lo=0.0, hi=1.0)
            dz[nx:] *= self._d_weight
        self.x = self.x_prior + dz[:nx]
        self.d = self.d_prior + dz[nx:]
        if self.project:
            self.model.project(self.x, self.d, self._u_last)
        self._innovation = e
        return self.x, self.d

    def predict(self, u):
        """Covariance update of the last correction, then the time update with the command ``u`` (4,) V.

        One call of the generated :class:`FilterStep`: ``P = (I - L H) P^-`` (the optimal gain) or, after a
        correction with disturbance weights below 1, the Joseph form with the gain used; then
        ``z^- = [F(x, v); d]``, ``P^- = A_z P A_z' + Q`` and the next gain.
        """
        u = np.asarray(u, dtype=float)
        self._u_last = u
        held = self._d_weight is not None
        if self.adapt is not None:  # the disturbance variance of this prediction, from the last innovation
            a = self.adapt
            self._e_avg += (self._innovation - self._e_avg) / a.n_avg
            self.score = self._e_avg * self._e_avg * ((2.0 * a.n_avg - 1.0) / self.r)
            self._w = np.maximum(a.weight(self.score), self._w - 1.0 / a.n_release)
            lq0, dlq = self._log_qd
            self._q[self.model.nx:] = np.exp(lq0 + self._w * dlq)
        xn, self.P_prior, self.gain = self._step(self.x, self.model.command(u, self.d), self.d, self.P_prior,
                                                 self.gain, self._d_weight if held else self._ones, held,
                                                 None if self.adapt is None else self._q)
        self.x_prior, self.d_prior = xn, self.d.copy()
        return self.x_prior, self.d_prior
