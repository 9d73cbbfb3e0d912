r"""The re-linearised (LTV) linear MPC: one QP per step on the design head linearised along its prediction.

The fixed linear MPC (:class:`~mimo_cmp.controllers.mpc.MPC`) is designed at one
linearisation of the head (1.5 psi in every zone), where the shared walls deflect
steeply. With the neighbours pre-inflated to 3.5 psi the walls sit on their supports
(``tanh`` saturated) and the coupling is much weaker than that model says, so the
fixed MPC "decouples" coupling that is not there and disturbs the neighbours. This
controller re-linearises every step, so the QP always sees the head where it is.

Every step, per batch member:

1. **Estimate** (as the NMPC: :mod:`~mimo_cmp.controllers.mpc.nmpc`): the design head's
   state ``x`` is propagated with the commands applied (an open-loop observer of the
   design head's equations), and a constant output disturbance ``d``, low-pass filtered
   (``d <- (1 - a) d + a (y - p_model)``), absorbs the model error (offset-free).
2. **Nominal prediction**: the previous plan shifted by one sample (``Ubar``; the last
   command held at the first step) is simulated from ``x`` by the design head's own
   equations, discretised by RK4 (:func:`prediction_functions`): ``Xbar``. This part is
   nonlinear and exact for the nominal plan.
3. **Linearisation** (``linearization``):

   ``"trajectory"`` (LTV)
       ``A_j = dF/dx``, ``B_j = dF/du`` at every stage ``(Xbar_j, Ubar_j)`` of the
       nominal prediction (the real-time iteration of an SQP method: one QP per sample);
   ``"current"``
       one Jacobian, at the current estimate and the last command, for every stage.

   Either way ``x_{j+1} = Xbar_{j+1} + A_j (x_j - Xbar_j) + B_j (u_j - Ubar_j)``: the
   prediction is exact for ``U = Ubar`` and first-order accurate around it.
4. **QP**: the cost, limits and slacks of :class:`~mimo_cmp.controllers.mpc.MPCSettings`,
   in absolute commands ``U`` (V). Its structure never changes, only its numbers:
   condensed for the dense solvers (:class:`LTVCondensed`: ``H``, ``A`` and the vectors
   are rebuilt from ``(A_j, B_j)``), sparse for OSQP (:class:`LTVSparse`: only the values
   of the model rows, the terminal block and the vectors change, in a fixed pattern, so
   OSQP refactorises but never re-analyses).
5. **Terminal cost**: the DARE of the design head linearised at the target steady state
   (the equilibrium that holds the admissible set pressures, ``p = K u``, ``K`` the static
   gain through the chamber leak), cached by the
   target pressures rounded to :data:`TERMINAL_GRID_KPA`.
6. Checks and fallback as the fixed MPC (shifted previous plan, then hold).

With a computation delay of ``delay`` samples (the command computed at ``k`` reaches the valves at
``k + delay``), the estimate is moved on by the command the valves actually got, and the nominal
prediction starts ``delay`` samples ahead, through the commands already sent (as the real-time
NMPC's ``delay``); ``delay = 0``, the default, is the step above.

The prediction functions are CasADi functions of :func:`mimo_cmp.plants.head.dynamics`
(the simulator's equations), compiled to C by :func:`mimo_cmp.codegen.compile_function`
(CasADi's VM without a compiler; :meth:`LTVMPC.design_info` records which).
"""

from __future__ import annotations

import time
from collections import Counter, deque

import numpy as np
import scipy.linalg

from mimo_cmp import validation
from mimo_cmp.controllers.base import Capabilities, LoopedController, MemberStep
from mimo_cmp.controllers.mpc.backends import USABLE
from mimo_cmp.controllers.mpc.controller import MPC
from mimo_cmp.controllers.mpc.formulation import (
    N_SLACK,
    N_U,
    N_WALL,
    MPCSettings,
    closest_admissible_pressures,
)
from mimo_cmp.plants import head as _head
from mimo_cmp.plants.params import HeadParams, Plant

__all__ = ["LTVMPC", "LTVCondensed", "LTVSparse", "prediction_functions", "LINEARIZATIONS", "TERMINAL_GRID_KPA"]

#: what ``linearization`` may be (see the module docstring)
LINEARIZATIONS = ("trajectory", "current")
#: grid of the target pressures the terminal cost is cached on, kPa
TERMINAL_GRID_KPA = 0.05
#: default smoothing width of the flow limit in the prediction, cm^3/s (as the NMPC's)
DEFAULT_SMOOTH_FLOW = 0.5
#: the settings of MPCSettings this controller uses (the Kalman-filter and disturbance-model ones it does not)
USED_SETTINGS = ("horizon", "q_y", "r_u", "r_du", "du_max", "p_max", "dp_max", "slack_weight", "slack_quad",
                 "terminal")
#: cost class per QP backend (measured, docs/mpc.md)
BACKEND_COST = {"daqp": "moderate", "osqp": "moderate", "casadi": "moderate", "cvxpy": "slow"}
#: QP form per backend
DEFAULT_QP_FORM = {"osqp": "sparse"}
_CHECK_TOL = 1e-2
_CLIP_TOL_KPA = 0.02 * 6.894757293168361


class _Caller:
    """Evaluate a CasADi function: compiled (``ctypes``, preallocated buffers) or on CasADi's VM."""

    def __init__(self, f, compile_=True):
        from mimo_cmp.codegen import compile_function

        self.compiled = compile_function(f, force_vm=not compile_)
        self._raw = self.compiled.raw() if self.compiled.mode == "compiled" else None
        self._f = self.compiled.function
        self.inputs = ([a for a in self._raw.inputs] if self._raw is not None
                       else [np.zeros(f.numel_in(k)) for k in range(f.n_in())])
        self.outputs = ([a for a in self._raw.outputs] if self._raw is not None
                        else [np.zeros(f.numel_out(k)) for k in range(f.n_out())])
        self._shapes = [f.size_in(k) for k in range(f.n_in())]

    def __call__(self):
        """Evaluate with :attr:`inputs` (flat, column-major); results in :attr:`outputs`."""
        if self._raw is not None:
            self._raw()
            return
        args = [a.reshape(s[::-1]).T for a, s in zip(self.inputs, self._shapes)]
        res = self._f(*args)
        res = res if isinstance(res, (list, tuple)) else [res]
        for out, r in zip(self.outputs, res):
            out[:] = np.asarray(r.full() if hasattr(r, "full") else r).ravel(order="F")


def prediction_functions(head: HeadParams, *, dt: float, horizon: int, n_substeps: int = 1,
                         smooth_flow=DEFAULT_SMOOTH_FLOW):
    """The CasADi functions of the prediction: one sample ``F``, its Jacobians, the nominal trajectory.

    Parameters
    ----------
    head : HeadParams
        The design head.
    dt : float, s
    horizon : int
        ``N``.
    n_substeps : int
        RK4 steps per sample.
    smooth_flow : float or None, cm^3/s
        Smoothing width of the flow limit (:func:`~mimo_cmp.controllers.mpc.nmpc.smooth_clip`); ``None``: the
        exact clip.

    Returns
    -------
    dict of casadi.Function
        ``"F"``: ``(x (15), u (4)) -> x+``; ``"FJ"``: ``(x, u) -> (x+, dF/dx (15x15), dF/du (15x4))``;
        ``"nominal"``: ``(x0 (15), U (4xN)) -> X (15 x N+1)``; ``"trajectory"``: ``(x0, U) -> (X, A (15 x 15N),
        B (15 x 4N))`` with the Jacobians at every stage ``(X_j, U_j)``, ``j < N``.
    """
    import casadi as ca

    from mimo_cmp.controllers.mpc.nmpc import SmoothFlowOps

    prm = _head.casadi_params(head)
    ops = _head.casadi_ops() if smooth_flow is None else SmoothFlowOps(smooth_flow)
    x = ca.SX.sym("x", _head.NX)
    u = ca.SX.sym("u", N_U)
    h = dt / n_substeps
    xn = x
    for _ in range(n_substeps):
        k1 = _head.dynamics(xn, u, prm, ops)
        k2 = _head.dynamics(xn + 0.5 * h * k1, u, prm, ops)
        k3 = _head.dynamics(xn + 0.5 * h * k2, u, prm, ops)
        k4 = _head.dynamics(xn + h * k3, u, prm, ops)
        xn = xn + (h / 6.0) * (k1 + 2.0 * (k2 + k3) + k4)
    F = ca.Function("ltv_F", [x, u], [xn])
    FJ = ca.Function("ltv_FJ", [x, u], [xn, ca.densify(ca.jacobian(xn, x)), ca.densify(ca.jacobian(xn, u))])
    X0 = ca.MX.sym("x0", _head.NX)
    U = ca.MX.sym("U", N_U, horizon)
    X = ca.horzcat(X0, F.mapaccum(horizon)(X0, U))
    nominal = ca.Function("ltv_nominal", [X0, U], [X])
    _, A, B = FJ.map(horizon)(X[:, :horizon], U)
    trajectory = ca.Function("ltv_trajectory", [X0, U], [X, A, B])
    return {"F": F, "FJ": FJ, "nominal": nominal, "trajectory": trajectory}


class _Prediction:
    """NumPy front end of the compiled prediction: one call per step.

    ``advance(x, u, w, U)``: ``x0 = x + w (F(x, u) - x)`` (``w = 1``: the estimate moved on by the
    command applied, ``w = 0``: ``x`` itself), then the nominal states ``X`` (N+1, 15) from ``x0``
    under the commands ``U`` (N, 4), and the Jacobians: at ``(x0, U_0)`` (``"current"``) or at every
    stage (``"trajectory"``).
    """

    def __init__(self, head, dt, N, n_substeps, smooth_flow, linearization, compile_=True):
        import casadi as ca

        fs = prediction_functions(head, dt=dt, horizon=N, n_substeps=n_substeps, smooth_flow=smooth_flow)
        self.N, self.nx = N, _head.NX
        self.linearization = linearization
        x = ca.MX.sym("x", _head.NX)
        u = ca.MX.sym("u", N_U)
        w = ca.MX.sym("w")
        U = ca.MX.sym("U", N_U, N)
        x0 = x + w * (fs["F"](x, u) - x)
        if linearization == "trajectory":
            X, A, B = fs["trajectory"](x0, U)
        else:
            X = fs["nominal"](x0, U)
            _, A, B = fs["FJ"](x0, U[:, 0])
        f = ca.Function(f"ltv_advance_{linearization}_N{N}", [x, u, w, U], [X, A, B])
        self._call = _Caller(f, compile_)
        self._FJ = _Caller(fs["FJ"], compile_)
        self.mode = self._call.compiled.mode
        self.describe = {"advance": self._call.compiled.describe(), "jacobian": self._FJ.compiled.describe()}
        nA = N if linearization == "trajectory" else 1
        c = self._call
        # views of the output buffers (column-major CasADi storage read as row-major: each block transposed)
        self._X = c.outputs[0].reshape(N + 1, self.nx)
        self._A = c.outputs[1].reshape(nA, self.nx, self.nx).transpose(0, 2, 1)
        self._B = c.outputs[2].reshape(nA, N_U, self.nx).transpose(0, 2, 1)

    def advance(self, x, u, w, U):
        """Nominal states ``X`` (N+1, nx) and stage Jacobians ``A`` (k, nx, nx), ``B`` (k, nx, 4) (copies;
        ``k`` = N along the trajectory, 1 at the current estimate)."""
        c = self._call
        c.inputs[0][:] = x
        c.inputs[1][:] = u
        c.inputs[2][0] = w
        c.inputs[3][:] = U.ravel()
        c()
        return self._X.copy(), self._A.copy(), self._B.copy()

    def point(self, x, u):
        """``F(x, u)`` (nx,), ``A`` (nx, nx), ``B`` (nx, 4) at one point (copies)."""
        c = self._FJ
        c.inputs[0][:] = x
        c.inputs[1][:] = u
        c()
        nx = self.nx
        return (c.outputs[0].copy(), c.outputs[1].reshape(nx, nx).T.copy(), c.outputs[2].reshape(N_U, nx).T.copy())


def _dadj():
    D = np.zeros((N_WALL, N_U))
    for i in range(N_WALL):
        D[i, i], D[i, i + 1] = 1.0, -1.0
    return D


class LTVCondensed:
    """The LTV QP in condensed form: ``z = [U (4N, V, absolute), s (10)]``; structure fixed, numbers per step.

    Rows as the fixed MPC's condensed QP (:class:`~mimo_cmp.controllers.mpc.MPCFormulation`): rate (4N),
    chamber pressure (4N), wall upper (3N), wall lower (3N). :meth:`build` fills ``H``, ``Acon``, ``g``,
    ``lba``, ``uba`` (preallocated arrays, overwritten every step); ``lbx``, ``ubx`` never change.
    """

    time_varying = True

    def __init__(self, settings: MPCSettings, nx, *, u_min, u_max):
        s = settings
        self.settings = s
        self.N = N = s.horizon
        self.nx = nx
        self.nU = nU = N * N_U
        self.n = n = nU + N_SLACK
        self._q = np.tile(np.asarray(s.q_y), N)
        self._r = np.tile(np.asarray(s.r_u), N)
        Sd = np.asarray(s.r_du)
        Dm = np.eye(nU) - np.eye(nU, k=-N_U)
        self._Dm = Dm
        Sb = np.kron(np.eye(N), np.diag(Sd))
        self._H_const = np.zeros((n, n))
        self._H_const[:nU, :nU] = 2.0 * (np.diag(self._r) + Dm.T @ Sb @ Dm)
        self._H_const[nU:, nU:] = 2.0 * s.slack_quad * np.eye(N_SLACK)
        self._S_up = 2.0 * (Dm.T @ Sb)[:, :N_U]  # g term: -2 Dm' Sb E u_prev = -S_up u_prev
        self.H = self._H_const.copy()
        m_rate, m_p, m_dp = nU, N * N_U, N * N_WALL
        self.m = m = m_rate + m_p + 2 * m_dp
        r0, r1, r2 = m_rate, m_rate + m_p, m_rate + m_p + m_dp
        self.rows = {"rate": slice(0, r0), "p_max": slice(r0, r1), "dp_hi": slice(r1, r2), "dp_lo": slice(r2, m)}
        Ac = np.zeros((m, n))
        Ac[:r0, :nU] = Dm
        Ac[r0:r1, nU:nU + N_U] = -np.tile(np.eye(N_U), (N, 1))
        Ac[r1:r2, nU + N_U:nU + N_U + N_WALL] = -np.tile(np.eye(N_WALL), (N, 1))
        Ac[r2:m, nU + N_U + N_WALL:] = np.tile(np.eye(N_WALL), (N, 1))
        self.Acon = Ac
        self.lba = np.full(m, -np.inf)
        self.uba = np.full(m, np.inf)
        self.lba[:r0] = -s.du_max
        self.uba[:r0] = s.du_max
        self.g = np.zeros(n)
        self.g[nU:] = s.slack_weight
        self.g0 = self.g.copy()
        self.lbx = np.concatenate([np.full(nU, float(u_min)), np.zeros(N_SLACK)])
        self.ubx = np.concatenate([np.full(nU, float(u_max)), np.full(N_SLACK, np.inf)])
        self._G = np.zeros((N, nx, nU))  # state sensitivities dX_j / dU, j = 1..N
        self._Mk = np.zeros((N + 1, nx, N_U))  # A^k B, and a zero block (index N)
        jj, ii = np.meshgrid(np.arange(N), np.arange(N), indexing="ij")
        self._toeplitz = np.where(ii <= jj, jj - ii, N)  # block (j, i) of G is A^(j-i) B for i <= j
        self._r2 = 2.0 * self._r
        self._D = _dadj()
        # fixed pattern (for sparse solvers): the commands' block lower-triangular sensitivities, the slacks
        lower = np.kron(np.tril(np.ones((N, N))), np.ones((N_U, N_U))).astype(bool)
        ap = Ac != 0
        ap[r0:r1, :nU] |= lower
        ap[r1:r2, :nU] |= np.kron(np.tril(np.ones((N, N))), np.ones((N_WALL, N_U))).astype(bool)
        ap[r2:m, :nU] |= np.kron(np.tril(np.ones((N, N))), np.ones((N_WALL, N_U))).astype(bool)
        self.A_pattern = ap
        self.varying_rows = slice(r0, m)  # the output rows change (the sensitivities), the rate rows do not
        hp = np.zeros((n, n), bool)
        hp[:nU, :nU] = True
        hp[nU:, nU:] = np.eye(N_SLACK, dtype=bool)
        self.H_pattern = hp
        self.H_changed = True
        self.primal_guess = np.zeros(n)

    def build(self, X, A, B, Ubar, u_prev, d, ys, us, xsN, P, rebuild=True):
        """Fill the QP for one step (a held reference: the same targets at every stage).

        Parameters
        ----------
        X : (N+1, nx) ndarray
            Nominal states (``X[0]``: the estimate) under the nominal commands ``Ubar`` (N, 4), V.
        A, B : (k, nx, nx), (k, nx, 4) ndarray
            Stage matrices (``k = N``), or one pair for every stage (``k = 1``).
        u_prev : (4,) ndarray, V
        d : (4,) ndarray, kPa
            Output disturbance.
        ys : (4,) ndarray, kPa
            Output target (the admissible set pressures, measured pressures: model + ``d``).
        us : (4,) ndarray, V
            Command target.
        xsN : (nx,) ndarray
            Terminal state target.
        P : (nx, nx) ndarray
            Terminal weight.
        rebuild : bool
            ``False``: ``A``, ``B`` and ``P`` are those of the previous call; only the vectors are rebuilt
            (``H`` and ``Acon`` are kept).

        Returns
        -------
        g, lba, uba : ndarray
            The vectors (views of preallocated arrays); ``H``, ``Acon`` are attributes.
        """
        s = self.settings
        N, nx, nU = self.N, self.nx, self.nU
        G = self._G
        if rebuild:
            if A.shape[0] == 1:
                # one (A, B) for every stage: the sensitivities are the block-Toeplitz A^k B
                Mk = self._Mk
                Mk[0] = B[0]
                for k in range(1, N):
                    np.matmul(A[0], Mk[k - 1], out=Mk[k])
                G[:] = Mk[self._toeplitz].transpose(0, 2, 1, 3).reshape(N, nx, nU)
            else:
                G[0, :, :N_U] = B[0]
                for j in range(1, N):
                    k = j * N_U
                    np.matmul(A[j], G[j - 1, :, :k], out=G[j, :, :k])
                    G[j, :, k:k + N_U] = B[j]
            Gy = G[:, :N_U, :].reshape(nU, nU)  # pressures of stages 1..N (a copy)
            self._Gy = Gy
            self._qGy = self._q[:, None] * Gy
            self._PG = P @ G[-1]
            H = self.H
            np.add(self._H_const[:nU, :nU], 2.0 * (Gy.T @ self._qGy + G[-1].T @ self._PG), out=H[:nU, :nU])
            Ac = self.Acon
            rp, rh, rl = self.rows["p_max"], self.rows["dp_hi"], self.rows["dp_lo"]
            Ac[rp, :nU] = Gy
            G3 = Gy.reshape(N, N_U, nU)
            DG = (G3[:, :-1] - G3[:, 1:]).reshape(N * N_WALL, nU)
            Ac[rh, :nU] = DG
            Ac[rl, :nU] = DG
        Ub = Ubar.ravel()
        # free response: the states if U were 0, through the linearisation (exact at U = Ubar)
        Xf = X[1:] - G @ Ub  # (N, nx)
        Yf = Xf[:, :N_U] + d  # (N, 4)
        g = self.g
        e = (Yf - ys).ravel()
        np.subtract(2.0 * (self._qGy.T @ e + self._PG.T @ (Xf[-1] - xsN)), self._S_up @ u_prev, out=g[:nU])
        g[:nU] -= self._r2 * np.tile(us, N)
        lba, uba = self.lba, self.uba
        lba[:N_U] = u_prev - s.du_max
        uba[:N_U] = u_prev + s.du_max
        self.primal_guess[:nU] = Ub
        uba[self.rows["p_max"]] = s.p_max - Yf.ravel()
        DY = (Yf[:, :-1] - Yf[:, 1:]).ravel()
        uba[self.rows["dp_hi"]] = s.dp_max - DY
        lba[self.rows["dp_lo"]] = -s.dp_max - DY
        self.H_changed = rebuild
        return g, lba, uba

    def plan(self, z):
        """Commands ``(N, 4)`` V of a solution."""
        return z[:self.nU].reshape(self.N, N_U)

    def shift_indices(self):
        """Index arrays that shift a solution by one sample (for warm starts); see the fixed MPC's."""
        from mimo_cmp.controllers.mpc.formulation import _stage_shift

        N = self.N
        z = np.concatenate([_stage_shift(0, N, N_U), np.arange(self.nU, self.n)])
        rows = np.concatenate([_stage_shift(0, N, N_U), _stage_shift(self.nU, N, N_U),
                               _stage_shift(self.nU + N * N_U, N, N_WALL),
                               _stage_shift(self.nU + N * (N_U + N_WALL), N, N_WALL)])
        return z, rows


class LTVSparse:
    """The LTV QP in sparse (simultaneous) form: ``z = [U (4N), X (nx N: x_1..x_N), s (10)]``.

    The model equations ``x_{j+1} - A_j x_j - B_j u_j = c_j`` are equality rows, then the rows of
    :class:`LTVCondensed` (rate, chamber pressure, wall upper, wall lower) on the predicted pressures.
    The sparsity pattern is fixed (:attr:`A_pattern`, :attr:`H_pattern`: the dense blocks of ``A_j``,
    ``B_j`` and of the terminal weight, whatever their values): a backend updates only values.
    Its optimum is :class:`LTVCondensed`'s (same problem), so the first moves agree.
    """

    time_varying = True

    def __init__(self, settings: MPCSettings, nx, *, u_min, u_max):
        s = settings
        self.settings = s
        self.N = N = s.horizon
        self.nx = nx
        self.nU = nU = N * N_U
        self.nX = nX = N * nx
        self.n = n = nU + nX + N_SLACK
        iX, iS = nU, nU + nX
        self._iX, self._iS = iX, iS
        Dm = np.eye(nU) - np.eye(nU, k=-N_U)
        Sb = np.kron(np.eye(N), np.diag(s.r_du))
        self._r = np.tile(np.asarray(s.r_u), N)
        H = np.zeros((n, n))
        H[:nU, :nU] = 2.0 * (np.diag(self._r) + Dm.T @ Sb @ Dm)
        q = np.zeros(nX)
        q.reshape(N, nx)[:, :N_U] = np.asarray(s.q_y)
        self._qx = q
        H[iX:iS, iX:iS] = 2.0 * np.diag(q)
        H[iS:, iS:] = 2.0 * s.slack_quad * np.eye(N_SLACK)
        self.H = H
        self._H_fixed = H.copy()
        self._S_up = 2.0 * (Dm.T @ Sb)[:, :N_U]
        hp = H != 0
        hp[iS - nx:iS, iS - nx:iS] = True  # terminal weight block
        self.H_pattern = hp
        m_eq, m_rate, m_p, m_dp = nX, nU, N * N_U, N * N_WALL
        self.m = m = m_eq + m_rate + m_p + 2 * m_dp
        r0 = m_eq
        r1, r2 = r0 + m_rate, r0 + m_rate + m_p
        r3 = r2 + m_dp
        self.rows = {"model": slice(0, r0), "rate": slice(r0, r1), "p_max": slice(r1, r2), "dp_hi": slice(r2, r3),
                     "dp_lo": slice(r3, m)}
        Ac = np.zeros((m, n))
        pat = np.zeros((m, n), bool)
        for j in range(N):
            rj = slice(j * nx, (j + 1) * nx)
            Ac[rj, iX + j * nx:iX + (j + 1) * nx] = np.eye(nx)
            pat[rj, iX + j * nx:iX + (j + 1) * nx] = np.eye(nx, dtype=bool)
            pat[rj, j * N_U:(j + 1) * N_U] = True  # -B_j
            if j > 0:
                pat[rj, iX + (j - 1) * nx:iX + j * nx] = True  # -A_j
        Ac[r0:r1, :nU] = Dm
        D = _dadj()
        for j in range(N):
            cols = slice(iX + j * nx, iX + j * nx + N_U)  # the pressures of x_{j+1}
            Ac[r1 + j * N_U:r1 + (j + 1) * N_U, cols] = np.eye(N_U)
            Ac[r2 + j * N_WALL:r2 + (j + 1) * N_WALL, cols] = D
            Ac[r3 + j * N_WALL:r3 + (j + 1) * N_WALL, cols] = D
        Ac[r1:r2, iS:iS + N_U] = -np.tile(np.eye(N_U), (N, 1))
        Ac[r2:r3, iS + N_U:iS + N_U + N_WALL] = -np.tile(np.eye(N_WALL), (N, 1))
        Ac[r3:m, iS + N_U + N_WALL:] = np.tile(np.eye(N_WALL), (N, 1))
        self.Acon = Ac
        self.A_pattern = pat | (Ac != 0)
        self.varying_rows = self.rows["model"]  # only the model rows change (A_j, B_j)
        self.lba = np.full(m, -np.inf)
        self.uba = np.full(m, np.inf)
        self.lba[r0:r1] = -s.du_max
        self.uba[r0:r1] = s.du_max
        self.g = np.zeros(n)
        self.g[iS:] = s.slack_weight
        self.g0 = self.g.copy()
        self.lbx = np.concatenate([np.full(nU, float(u_min)), np.full(nX, -np.inf), np.zeros(N_SLACK)])
        self.ubx = np.concatenate([np.full(nU, float(u_max)), np.full(nX, np.inf), np.full(N_SLACK, np.inf)])
        self.primal_guess = np.zeros(n)
        self._P = np.zeros((nx, nx))
        self._r2 = 2.0 * self._r
        self._qy = np.asarray(s.q_y)
        self.H_changed = True

    def build(self, X, A, B, Ubar, u_prev, d, ys, us, xsN, P, rebuild=True):
        """Fill the QP for one step (arguments as :meth:`LTVCondensed.build`)."""
        s = self.settings
        N, nx, nU, iX, iS = self.N, self.nx, self.nU, self._iX, self._iS
        k = A.shape[0]
        Aj = (lambda j: A[j]) if k > 1 else (lambda j: A[0])
        Bj = (lambda j: B[j]) if k > 1 else (lambda j: B[0])
        Ac = self.Acon
        if rebuild:
            for j in range(N):
                rj = slice(j * nx, (j + 1) * nx)
                Ac[rj, j * N_U:(j + 1) * N_U] = -Bj(j)
                if j > 0:
                    Ac[rj, iX + (j - 1) * nx:iX + j * nx] = -Aj(j)
            H = self.H
            H[iS - nx:iS, iS - nx:iS] = self._H_fixed[iS - nx:iS, iS - nx:iS] + 2.0 * P
            self._P = P
        # model rows: x_{j+1} - A_j x_j - B_j u_j = c_j,  c_j = X_{j+1} - A_j X_j - B_j Ubar_j (x_0: the estimate)
        if k > 1:
            c = X[1:] - np.einsum("jab,jb->ja", A, X[:-1]) - np.einsum("jab,jb->ja", B, Ubar)
        else:
            c = X[1:] - X[:-1] @ A[0].T - Ubar @ B[0].T
        c[0] += Aj(0) @ X[0]
        self.lba[:self.nX] = c.ravel()
        self.uba[:self.nX] = c.ravel()
        g = self.g
        g[:nU] = -self._r2 * np.tile(us, N) - self._S_up @ u_prev
        gx = g[iX:iS].reshape(N, nx)
        gx[:] = 0.0
        gx[:, :N_U] = 2.0 * self._qy * (d - ys)
        gx[-1] -= 2.0 * self._P @ xsN
        r = self.rows
        self.uba[r["p_max"]] = np.tile(s.p_max - d, N)
        Dd = d[:-1] - d[1:]
        self.uba[r["dp_hi"]] = np.tile(s.dp_max - Dd, N)
        self.lba[r["dp_lo"]] = np.tile(-s.dp_max - Dd, N)
        rt = r["rate"].start
        self.lba[rt:rt + N_U] = u_prev - s.du_max
        self.uba[rt:rt + N_U] = u_prev + s.du_max
        z0 = self.primal_guess
        z0[:nU] = Ubar.ravel()
        z0[iX:iS] = X[1:].ravel()
        z0[iS:] = 0.0
        self.H_changed = rebuild
        return self.g, self.lba, self.uba

    def plan(self, z):
        """Commands ``(N, 4)`` V of a solution."""
        return z[:self.nU].reshape(self.N, N_U)

    def shift_indices(self):
        """Index arrays that shift a solution by one sample (states and model rows too)."""
        from mimo_cmp.controllers.mpc.formulation import _stage_shift

        N, nx, nU = self.N, self.nx, self.nU
        z = np.concatenate([_stage_shift(0, N, N_U), _stage_shift(nU, N, nx), np.arange(nU + self.nX, self.n)])
        o, rows = 0, []
        for w in (nx, N_U, N_U, N_WALL, N_WALL):
            rows.append(_stage_shift(o, N, w))
            o += N * w
        return z, np.concatenate(rows)


class _Member:
    """Per-run state: estimate, disturbance, last command, last plan, QP, solver instance."""

    __slots__ = ("x", "d", "u_prev", "plan", "plan_age", "backend", "qp", "pred", "AB", "P", "ready", "pending")

    def __init__(self):
        self.x = self.d = self.u_prev = self.plan = self.pred = self.AB = self.P = None
        self.pending = None  # commands computed but not yet applied (delay)
        self.plan_age = 0
        self.backend = self.qp = None
        self.ready = False


class LTVMPC(LoopedController):
    """Linear MPC re-linearised every step on the design head (at its estimate, or along its prediction).

    See the module docstring for the step. The QP, its costs and limits are those of the fixed
    linear MPC (:class:`~mimo_cmp.controllers.mpc.MPC`, :class:`~mimo_cmp.controllers.mpc.MPCSettings`),
    on the design head's equations re-linearised every step instead of one fixed linear model.

    Parameters
    ----------
    head : HeadParams or Plant, optional
        The design head (default ``Plant.default().head``): the model the prediction and its
        Jacobians come from (never the truth the controller is judged on).
    backend : str
        QP solver: ``"daqp"`` (default), ``"osqp"``, ``"casadi:qpoases"``, ... (any backend of
        :func:`~mimo_cmp.controllers.mpc.controller.make_backend` that can take new matrices).
    solver_settings : dict, optional
        Backend settings over its defaults, checked when the controller is built.
    qp_form : {"condensed", "sparse"}, optional
        Default sparse for OSQP, condensed for the others (the same problem).
    linearization : {"current", "trajectory"}
        ``"current"`` (default): one Jacobian, at the current estimate and the first nominal command,
        for every stage; ``"trajectory"``: the Jacobians at every stage of the nominal prediction (LTV).
        Either way the nominal prediction itself is the design head's nonlinear response.
    relinearize_tol : float >= 0
        The QP matrices are rebuilt when an entry of ``A - I`` or ``B`` has moved by more than this
        fraction of the largest one since the matrices were last built (or the terminal weight changed); otherwise
        only the vectors are (the nominal prediction is still recomputed every step). ``0``: rebuild
        every step.
    disturbance_filter : float in (0, 1]
        Weight of the newest sample in the output-disturbance filter ``d``. Default 0.4 (0.2 on the head
        before issue 11): the recalibrated head's slower supply (fill limit 0.67x) makes the fill-limited rise
        longer, the design head's errors (volume, resistance, walls) build a larger prediction error in it,
        and a filter of 0.2 let ``d`` lag it at arrival (zone 1 held 0.14-0.16 kPa below the set pressure,
        just outside the 0.02 psi band, for 0.1 s: 0.58 s at uniform 2 psi). 0.4: 0.47-0.48 s (seeds 0-4)
        with the coupling peaks of the single-chamber steps at most 1.39x the PI's (0.35: 0.51 s; 0.45 and
        0.5: zone 1's coupling 1.79x the PI's).
    n_substeps : int
        RK4 steps per sample in the prediction (default 2: the simulator's integrator, 2 x 5 ms; one
        step of 10 ms is off by up to 0.04 in an entry of the discrete ``A`` against the exact
        zero-order hold, two by 0.003).
    smooth_flow : float or None, cm^3/s
        Smoothing width of the flow limit in the prediction (``None``: exact clip).
    compile : bool
        Compile the prediction to C (:func:`mimo_cmp.codegen.compile_function`; CasADi's VM without a
        compiler or with ``MIMO_CMP_NO_COMPILE=1``; the same numbers).
    safe_command : {"hold"} or (4,) array_like, V
        Command when the solver failed and the previous plan is used up.
    delay : int, samples
        Computation delay to compensate: the command computed at sample ``k`` reaches the valves at
        ``k + delay`` (the simulator's ``simulate(..., delay=...)``). The estimate is then moved on by the
        command the valves actually got, and the prediction starts ``delay`` samples ahead, through the
        commands already sent. Default 0: applied at once (as before, bit for bit).
    horizon, q_y, r_u, r_du, du_max, p_max, dp_max, slack_weight, slack_quad, terminal :
        As :class:`~mimo_cmp.controllers.mpc.MPCSettings` (kPa, V per sample).
    dt : float, s
    u_min, u_max : float, V
    """

    name = "mpc_ltv"

    def __init__(self, *, head=None, backend="daqp", solver_settings=None, qp_form=None, linearization="current",
                 relinearize_tol=1e-3, disturbance_filter=0.4, n_substeps=2, smooth_flow=DEFAULT_SMOOTH_FLOW,
                 compile=True, safe_command="hold", delay=0, dt=0.01, u_min=0.0, u_max=10.0, **settings):
        super().__init__(dt=dt, u_min=u_min, u_max=u_max)
        from mimo_cmp.controllers.mpc.controller import make_backend

        self.delay = validation.nonnegative_int("delay", delay)

        unknown = set(settings) - set(USED_SETTINGS)
        if unknown:
            raise ValueError(f"unknown or unused LTV MPC hyperparameter(s) {sorted(unknown)}; known: "
                             f"{sorted(USED_SETTINGS)} (the estimator is the design head's own model with a "
                             "filtered output disturbance: no Kalman-filter settings)")
        self.settings = MPCSettings(**settings)
        if head is None:
            head = Plant.default().head
        self.head = head.head if isinstance(head, Plant) else head
        if not isinstance(self.head, HeadParams):
            raise TypeError(f"head must be a HeadParams or a Plant, got {type(head).__name__}")
        self.backend_name = str(backend)
        self.solver_settings = dict(solver_settings or {})
        make_backend(self.backend_name, self.solver_settings)  # name and settings checked now
        if qp_form is None:
            qp_form = DEFAULT_QP_FORM.get(self.backend_name, "condensed")
        self.qp_form = validation.choice("qp_form", qp_form, ("condensed", "sparse"))
        self.linearization = validation.choice("linearization", linearization, LINEARIZATIONS)
        self.relinearize_tol = validation.nonnegative("relinearize_tol", relinearize_tol)
        self.disturbance_filter = validation.real("disturbance_filter", disturbance_filter, lo=0.0, lo_open=True,
                                                  hi=1.0)
        self.n_substeps = validation.integer("n_substeps", n_substeps, lo=1, hi=20)
        if smooth_flow is not None:
            smooth_flow = validation.positive("smooth_flow", smooth_flow, unit="cm^3/s")
        self.smooth_flow = smooth_flow
        self.compile = validation.boolean("compile", compile)
        if isinstance(safe_command, str):
            if safe_command != "hold":
                raise ValueError(f"safe_command must be 'hold' or 4 voltages, got {safe_command!r}")
            self.safe_command = "hold"
        else:
            self.safe_command = validation.array("safe_command", safe_command, (N_U,), lo=u_min, hi=u_max, unit="V")
        self.name = f"mpc_ltv_{self.backend_name.replace(':', '_')}"
        self.capabilities = Capabilities(batched=False, settings=frozenset({"p_max", "dp_max"}),
                                         cost=BACKEND_COST.get(self.backend_name.partition(":")[0], "moderate"))
        self._pred = None
        self.counters = Counter()

    # --- contract ---------------------------------------------------------------------
    @classmethod
    def hyperparameter_names(cls) -> tuple:
        """The constructor's keyword arguments, and the settings of :data:`USED_SETTINGS` it takes as ``**settings``."""
        own = super().hyperparameter_names()
        return own + tuple(f for f in USED_SETTINGS if f not in own)

    def hyperparameters(self) -> dict:
        from mimo_cmp.controllers.mpc.controller import make_backend

        s = self.settings.to_dict()
        return {"head": self.head, "backend": self.backend_name,
                "solver_settings": make_backend(self.backend_name, self.solver_settings).describe()["settings"],
                "qp_form": self.qp_form, "linearization": self.linearization,
                "relinearize_tol": self.relinearize_tol, "disturbance_filter": self.disturbance_filter,
                "n_substeps": self.n_substeps, "smooth_flow": self.smooth_flow, "compile": self.compile,
                "safe_command": self.safe_command if isinstance(self.safe_command, str) else
                self.safe_command.tolist(), "delay": self.delay, "dt": self.dt, "u_min": self.u_min,
                "u_max": self.u_max,
                **{k: s[k] for k in USED_SETTINGS}}

    def design_info(self) -> dict:
        info = {"formulation": f"{self.qp_form} QP re-linearised every step ({self.linearization}), absolute "
                               "commands, 4N commands + 10 horizon-wide slacks (exact L-inf penalty)",
                "prediction": "design head (plants.head.dynamics), RK4, " +
                              ("smooth flow clip" if self.smooth_flow else "exact flow clip"),
                "estimator": "design head propagated with the applied commands, filtered output disturbance",
                "terminal": "DARE at the target equilibrium" if self.settings.terminal == "dare" else "none"}
        if self._pred is not None:
            info["prediction_code"] = self._pred.describe
        return info

    def _designed(self) -> bool:
        return self._pred is not None

    def design(self, model=None):
        """Build the prediction (compiled once per head, horizon and options); ``model`` must be ``None``.

        The model is the design head given as ``head`` (its equations, linearised every step), so
        ``design()`` takes no design model; ``reset``/``step`` before ``design`` design it.
        """
        if model is not None:
            raise TypeError("the LTV MPC linearises its design head (give it as head=...), not a fixed design model; "
                            f"got {type(model).__name__}")
        s = self.settings
        self._pred = _Prediction(self.head, self.dt, s.horizon, self.n_substeps, self.smooth_flow,
                                 self.linearization, compile_=self.compile)
        hp = self.head
        # the static gain of a chamber: the valve feeds the chamber's leak, K / (1 + R leak) (issue 11)
        self._K = np.asarray(_head.held_pressure(np.ones(N_U), hp), dtype=float)
        self._creep = np.asarray(hp.creep_gain, dtype=float)
        self._wall_max = np.asarray(hp.wall_max, dtype=float)
        self._wall_psat = np.asarray(hp.wall_psat, dtype=float)
        self._terminal = {}
        self._restart()
        return self

    def reset(self, *, y0=None, u0=None):
        """Back to the initial state; bumpless at pressures ``y0`` (kPa) held by ``u0`` (V)."""
        super().reset(y0=y0, u0=u0)
        self.counters = Counter()

    def _init_member(self, b, y):
        from mimo_cmp.controllers.mpc.controller import make_backend

        y0, u0 = self._member_start(b, y)
        m = _Member()
        m.x = self._equilibrium(u0 * self._K)  # the model holding the start command
        m.d = y0 - m.x[:N_U]  # the disturbance explains the rest of y0
        m.u_prev = u0.copy()
        m.backend = make_backend(self.backend_name, self.solver_settings)
        form = LTVSparse if self.qp_form == "sparse" else LTVCondensed
        m.qp = form(self.settings, _head.NX, u_min=self.u_min, u_max=self.u_max)
        if self.delay:  # what the valves get over the first samples: the start command (as the simulator does)
            m.pending = deque(np.array(u0, dtype=float) for _ in range(self.delay))
            m.pred = self._ahead(m, np.tile(u0, (self.settings.horizon, 1)))
        else:
            m.pred = self._pred.advance(m.x, u0, 0.0, np.tile(u0, (self.settings.horizon, 1)))
        return m

    def _ahead(self, m, U):
        """The prediction (``advance``'s ``X, A, B``) from the estimate ``m.x`` carried through the pending commands
        (:attr:`delay` samples ahead), under the nominal commands ``U``."""
        x = m.x
        pending = list(m.pending)
        for u in pending[:-1]:
            x = self._pred.point(x, u)[0]
        return self._pred.advance(x, pending[-1], 1.0, U)

    # --- pieces ----------------------------------------------------------------------
    def _equilibrium(self, p):
        """State of the design head at rest at chamber pressures ``p`` (kPa): :func:`~mimo_cmp.plants.head.steady_state`.

        The valve pressure feeds the chamber's leak, ``p_valve = p (1 + R leak)``.
        """
        return _head.steady_state(p, self.head)[0]

    def _target(self, r, d):
        """Admissible output target ``ys`` (4,) kPa, command target ``us`` (4,) V, clipped or not.

        The design head holds ``p`` with ``u = p / K``, ``K`` the static gain through the leak,
        ``K_valve / (1 + R leak)``; with the output disturbance the
        measured pressures are ``p + d``. A set pressure that breaks ``p_max``, ``dp_max`` or needs a
        command outside the valve range is replaced by the closest admissible one
        (:func:`~mimo_cmp.controllers.mpc.formulation.closest_admissible_pressures`, the command limits
        as extra rows); a command target a hair outside the range (a vented zone whose disturbance
        estimate is a little above 0: less than the 0.02 psi accuracy band) is clipped instead.
        """
        s = self.settings
        K = self._K
        us = (r - d) / K
        limits_ok = r.max() <= s.p_max + 1e-9 and np.abs(r[:-1] - r[1:]).max() <= s.dp_max + 1e-9
        if limits_ok:
            if us.min() >= self.u_min - 1e-9 and us.max() <= self.u_max + 1e-9:
                return r, us, False
            if (K * np.maximum(self.u_min - us, us - self.u_max)).max() <= _CLIP_TOL_KPA:
                return r, np.minimum(np.maximum(us, self.u_min), self.u_max), False
        ys = closest_admissible_pressures(r, s.p_max, s.dp_max, rows=np.diag(1.0 / K),
                                          rows_lo=self.u_min + d / K, rows_hi=self.u_max + d / K)
        return ys, (ys - d) / K, True

    def _terminal_weight(self, p_model):
        """DARE weight at the equilibrium holding ``p_model`` (kPa), cached on a :data:`TERMINAL_GRID_KPA` grid.

        Returns the cached array itself (the same object for the same grid point).
        """
        s = self.settings
        nx = _head.NX
        key = tuple(np.round(p_model / TERMINAL_GRID_KPA).astype(int).tolist())
        P = self._terminal.get(key)
        if P is None:
            if s.terminal == "none":
                P = np.zeros((nx, nx))
            else:
                p = np.array(key, dtype=float) * TERMINAL_GRID_KPA
                _, A, B = self._pred.point(self._equilibrium(p), p / self._K)
                C = np.zeros((N_U, nx))
                C[:, :N_U] = np.eye(N_U)
                Q = C.T @ np.diag(s.q_y) @ C + 1e-9 * np.eye(nx)
                R = np.diag(s.r_u) + np.diag(s.r_du) + 1e-9 * np.eye(N_U)
                P = scipy.linalg.solve_discrete_are(A, B, Q, R)
                P = 0.5 * (P + P.T)
            self._terminal[key] = P
        return P

    def _needs_rebuild(self, m, A, B, P):
        """Whether the QP matrices must be rebuilt (Jacobians moved by more than the tolerance, or new ``P``)."""
        if m.AB is None or P is not m.P:
            return True
        A0, B0 = m.AB
        tol = self.relinearize_tol
        if tol == 0.0:
            return True
        dA = np.abs(A - A0).max() > tol * np.abs(A0 - np.eye(A0.shape[-1])).max()
        return bool(dA or np.abs(B - B0).max() > tol * np.abs(B0).max())

    def _nominal(self, m, u):
        """The commands the next step starts from: the rest of the current plan (last command held), or ``u``."""
        N = self.settings.horizon
        if m.plan is not None and m.plan_age + 1 < N:
            k = m.plan_age + 1
            return np.concatenate([m.plan[k:], np.repeat(m.plan[-1:], k, axis=0)])
        return np.tile(u, (N, 1))

    def _step_member(self, m, y, r):
        s = self.settings
        X, A, B = m.pred  # the prediction from the estimate x (computed at the end of the previous step)
        Ubar = self._nominal(m, m.u_prev)
        a = self.disturbance_filter
        # the model's pressures now: the prediction's first state, or with a delay the estimate itself
        m.d = (1.0 - a) * m.d + a * (y - (m.x if self.delay else X[0])[:N_U])
        ys, us, clipped = self._target(r, m.d)
        clipped = clipped and float(np.max(np.abs(ys - r))) > _CLIP_TOL_KPA
        p_s = ys - m.d  # model pressures of the target
        P = self._terminal_weight(p_s)
        rebuild = self._needs_rebuild(m, A, B, P)
        if rebuild:
            m.AB, m.P = (A, B), P
            self.counters["rebuilt"] += 1
        A, B = m.AB
        qp = m.qp
        g, lba, uba = qp.build(X, A, B, Ubar, m.u_prev, m.d, ys, us, self._equilibrium(p_s), P, rebuild=rebuild)
        be = m.backend
        if not m.ready:
            be.setup(qp, g, lba, uba, None)
            m.ready = True
            rebuild = True
        if rebuild:
            be.set_matrices(H=qp.H, A=qp.Acon)
        res = be.solve(g, lba, uba)
        status, z = res.status, res.z
        plan = None
        if status in USABLE and z is not None:
            plan = self._valid_plan(z, m.u_prev, qp)
            if plan is None:
                status = "invalid_solution"
        if plan is not None:
            du = s.du_max
            u = np.minimum(np.maximum(plan[0], m.u_prev - du), m.u_prev + du)
            u = np.minimum(np.maximum(u, self.u_min), self.u_max)
            m.plan, m.plan_age = plan, 0
            slack = float(z[-N_SLACK:].max())
            fallback = False
            if status == "ok" and clipped:
                status = "reference_infeasible"
        else:
            fallback, slack = True, np.nan
            u = self._fallback(m)
            self.counters["fallback"] += 1
        self.counters[status] += 1
        m.u_prev = u
        if self.delay:  # the valves get the oldest pending command this sample; u joins the queue
            m.pending.append(u)
            m.x = self._pred.point(m.x, m.pending.popleft())[0]
            m.pred = self._ahead(m, self._nominal(m, u))
        else:
            # the estimate moved on by the command applied, and the next step's prediction, in one call
            m.pred = self._pred.advance(X[0], u, 1.0, self._nominal(m, u))
        return MemberStep(u, status, fallback, res.iterations, res.solve_time, slack, clipped)

    def _valid_plan(self, z, u_prev, qp):
        """The plan ``(N, 4)`` V of a solution, or ``None`` if it is not finite or breaks a hard limit (to 1e-2 V)."""
        U = qp.plan(z)
        if not np.isfinite(U).all() or not np.isfinite(z[-N_SLACK:]).all():
            return None
        if U.min() < self.u_min - _CHECK_TOL or U.max() > self.u_max + _CHECK_TOL:
            return None
        if max(np.abs(U[0] - u_prev).max(), np.abs(U[1:] - U[:-1]).max(initial=0.0)) > self.settings.du_max + _CHECK_TOL:
            return None
        return U.copy()

    _fallback = MPC._fallback  # the fixed MPC's: shifted plan, then the safe command, rate-limited
