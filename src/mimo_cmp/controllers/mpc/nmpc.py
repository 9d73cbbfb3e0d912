"""Nonlinear MPC on the head's own equations (CasADi, multiple shooting, IPOPT).

The prediction model is :func:`mimo_cmp.plants.head.dynamics` evaluated by
CasADi (:func:`~mimo_cmp.plants.head.casadi_dynamics`): the same source as
the simulator's physics, integrated over each sample by the simulator's
scheme (RK4, ``n_substeps`` per sample). Multiple shooting: the states at
every sample are decision variables and continuity is an equality
constraint. Costs and limits are those of the linear MPC
(:class:`~mimo_cmp.controllers.mpc.formulation.MPCSettings`): tracking,
command and rate penalties, hard command and rate limits, soft chamber
pressure and wall differential-pressure limits with horizon-wide slacks and
an exact (linear) penalty.

Offset-free tracking: the model state is propagated with the commands
applied (an open-loop observer of the design head) and a constant output
disturbance ``d = y - p_model``, low-pass filtered, is added to the
predicted pressures (the DMC scheme). Failures fall back as in the linear
MPC (shifted previous plan, then hold).

This controller is slow (an NLP per step, tens of ms): it is a reference for
what the nonlinear model adds, not a real-time candidate at 10 ms.
"""

from __future__ import annotations

import time

import numpy as np

from mimo_cmp.controllers.base import Controller
from mimo_cmp.controllers.mpc.controller import MPCStepInfo
from mimo_cmp.controllers.mpc.formulation import MPCSettings
from mimo_cmp.plants import head as _head
from mimo_cmp.plants.params import HeadParams, Plant

N_U = 4


class NMPC(Controller):
    """Nonlinear MPC with the head equations (CasADi + IPOPT).

    Parameters
    ----------
    head : HeadParams or Plant, optional
        The design head (default: ``Plant.default().head``).
    horizon, q_y, r_u, r_du, du_max, p_max, dp_max, slack_weight, slack_quad :
        As for :class:`~mimo_cmp.controllers.mpc.MPC`.
    disturbance_filter : float in (0, 1]
        Weight of the newest sample in the output-disturbance filter.
    n_substeps : int
        RK4 steps per sample in the prediction.
    ipopt_options : dict, optional
        Options over the defaults (``tol 1e-6``, ``max_iter 100``; primal warm start from the
        previous solution, IPOPT's own barrier start: its warm-start mode stalled here).
    """

    name = "nmpc_casadi"

    def __init__(self, *, head=None, horizon=10, disturbance_filter=0.2, n_substeps=2, ipopt_options=None,
                 dt=0.01, u_min=0.0, u_max=10.0, **settings):
        super().__init__(dt=dt, u_min=u_min, u_max=u_max)
        self.settings = MPCSettings(horizon=horizon, **settings)
        if head is None:
            head = Plant.default().head
        self.head = head.head if isinstance(head, Plant) else head
        if not isinstance(self.head, HeadParams):
            raise TypeError("head must be a HeadParams or a Plant")
        if not 0 < disturbance_filter <= 1:
            raise ValueError(f"disturbance_filter must be in (0, 1], got {disturbance_filter}")
        if not isinstance(n_substeps, int) or n_substeps < 1:
            raise ValueError(f"n_substeps must be a positive integer, got {n_substeps!r}")
        self.disturbance_filter = float(disturbance_filter)
        self.n_substeps = n_substeps
        self.ipopt_options = {"ipopt.tol": 1e-6, "ipopt.max_iter": 100, "ipopt.print_level": 0, "print_time": False,
                              "ipopt.warm_start_init_point": "no",
                              **(ipopt_options or {})}
        self._solver = None
        self._members = []

    def hyperparameters(self):
        return {**super().hyperparameters(), **self.settings.to_dict(), "disturbance_filter": self.disturbance_filter,
                "n_substeps": self.n_substeps, "solver": "ipopt", "ipopt_options": dict(self.ipopt_options),
                "prediction": "head.dynamics via CasADi, RK4, multiple shooting"}

    def design(self, model=None):
        """Build the NLP (``model`` is ignored: the prediction model is the head)."""
        import casadi as ca

        s = self.settings
        N, nx = s.horizon, _head.NX
        f = _head.casadi_dynamics(self.head)
        xk = ca.SX.sym("x", nx)
        uk = ca.SX.sym("u", N_U)
        h = self.dt / self.n_substeps
        x = xk
        for _ in range(self.n_substeps):
            k1 = f(x, uk)
            k2 = f(x + h / 2 * k1, uk)
            k3 = f(x + h / 2 * k2, uk)
            k4 = f(x + h * k3, uk)
            x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        self._F = ca.Function("F", [xk, uk], [x])

        X = ca.SX.sym("X", nx, N + 1)
        U = ca.SX.sym("U", N_U, N)
        S = ca.SX.sym("S", 10)
        x0 = ca.SX.sym("x0", nx)
        d = ca.SX.sym("d", N_U)
        uprev = ca.SX.sym("uprev", N_U)
        R = ca.SX.sym("R", N_U, N)  # set pressures at samples 1..N
        Fm = self._F.map(N)
        Xn = Fm(X[:, :N], U)
        g = [ca.vec(X[:, 0] - x0), ca.vec(X[:, 1:] - Xn)]
        Q, Ru, Rdu = (ca.DM(np.diag(v)) for v in (s.q_y, s.r_u, s.r_du))
        J = 0
        du_rows, p_rows, dp_rows = [], [], []
        for j in range(N):
            p = X[0:4, j + 1] + d
            e = p - R[:, j]
            J += ca.mtimes([e.T, Q, e])
            us = R[:, j] / ca.DM(self.head.valve_gain) - d / ca.DM(self.head.valve_gain)
            J += ca.mtimes([(U[:, j] - us).T, Ru, U[:, j] - us])
            dU = U[:, j] - (uprev if j == 0 else U[:, j - 1])
            J += ca.mtimes([dU.T, Rdu, dU])
            du_rows.append(dU)
            p_rows.append(p - S[0:4])
            dpp = p[0:3] - p[1:4]
            dp_rows.append(ca.vertcat(dpp - S[4:7], dpp + S[7:10]))
        J += s.slack_weight * ca.sum1(S) + s.slack_quad * ca.sumsqr(S)
        g += du_rows + p_rows + dp_rows
        z = ca.vertcat(ca.vec(X), ca.vec(U), S)
        par = ca.vertcat(x0, d, uprev, ca.vec(R))
        self._nlp_dims = (nx, N)
        self._solver = ca.nlpsol("nmpc", "ipopt", {"x": z, "f": J, "g": ca.vertcat(*g), "p": par},
                                 dict(self.ipopt_options))
        n_eq = nx * (N + 1)
        inf = np.inf
        self._lbg = np.concatenate([np.zeros(n_eq), np.full(N_U * N, -s.du_max), np.full(N_U * N, -inf),
                                    np.tile(np.concatenate([np.full(3, -inf), np.full(3, -s.dp_max)]), N)])
        self._ubg = np.concatenate([np.zeros(n_eq), np.full(N_U * N, s.du_max), np.full(N_U * N, s.p_max),
                                    np.tile(np.concatenate([np.full(3, s.dp_max), np.full(3, inf)]), N)])
        nz = z.shape[0]
        self._lbz = np.full(nz, -inf)
        self._ubz = np.full(nz, inf)
        o = nx * (N + 1)
        self._lbz[o:o + N_U * N] = self.u_min
        self._ubz[o:o + N_U * N] = self.u_max
        self._lbz[o + N_U * N:] = 0.0
        self._members = []
        return self

    def reset(self, *, y0=None, u0=None):
        if self._solver is None:
            self.design()
        self._y0 = None if y0 is None else np.array(y0, dtype=float)
        self._u0 = None if u0 is None else np.clip(np.array(u0, dtype=float), self.u_min, self.u_max)
        self._members = []
        self._info = None

    def _init_member(self, b, y):
        u0 = self._u0 if self._u0 is not None else np.full(N_U, self.u_min)
        u0 = u0[b] if u0.ndim == 2 else u0
        p0 = np.asarray(u0) * self.head.valve_gain
        x, _ = _head.steady_state(p0, self.head)
        y0 = self._y0 if self._y0 is not None else y
        y0 = y0[b] if y0.ndim == 2 else y0
        return {"x": x, "d": y0 - x[:4], "u_prev": u0.copy(), "plan": None, "age": 0, "w": None}

    def step(self, y, r):
        y, r = self._check_io(y, r)
        if self._solver is None:
            self.design()
            self.reset()
        single = y.ndim == 1
        Y, Rr = (y[None], r[None]) if single else (y, r)
        if not self._members:
            self._members = [self._init_member(b, Y) for b in range(Y.shape[0])]
        out = np.empty_like(Y)
        statuses, fb, t_tot, iters = [], np.zeros(len(Y), bool), 0.0, 0
        for b, m in enumerate(self._members):
            out[b], st, fb[b], it, ts = self._step_member(m, Y[b], Rr[b])
            statuses.append(st)
            t_tot += ts
            iters = max(iters, it)
        bad = [s for s in statuses if s != "ok"]
        sat = (out <= self.u_min + 1e-9) | (out >= self.u_max - 1e-9)
        self._info = MPCStepInfo(saturated=sat[0] if single else sat, status=bad[0] if bad else "ok",
                                 fallback=bool(fb.any()), iterations=iters, solve_time=t_tot,
                                 statuses=tuple(statuses), fallbacks=fb)
        return out[0] if single else out

    def _step_member(self, m, y, r):
        s = self.settings
        nx, N = self._nlp_dims
        a = self.disturbance_filter
        m["d"] = (1 - a) * m["d"] + a * (y - m["x"][:4])
        par = np.concatenate([m["x"], m["d"], m["u_prev"], np.tile(r, N)])
        if m["w"] is None:
            xs = np.tile(m["x"], N + 1)
            m["w"] = np.concatenate([xs, np.tile(m["u_prev"], N), np.zeros(10)])
        t0 = time.perf_counter()
        try:
            sol = self._solver(x0=m["w"], p=par, lbx=self._lbz, ubx=self._ubz, lbg=self._lbg, ubg=self._ubg)
            stats = self._solver.stats()
            native = stats.get("return_status", "")
            iters = int(stats.get("iter_count", 0))
            status = ("ok" if stats.get("success", False) else
                      "max_iter" if "Maximum_Iterations" in native else
                      "infeasible" if "Infeasible" in native else "error")
        except Exception:  # noqa: BLE001 - a solver crash must not stop the loop
            sol, status, iters = None, "error", 0
        ts = time.perf_counter() - t0
        fallback = status != "ok"
        if not fallback:
            w = np.array(sol["x"]).ravel()
            U = w[nx * (N + 1):nx * (N + 1) + N_U * N].reshape(N, N_U)
            if not np.all(np.isfinite(U)):
                fallback, status = True, "invalid_solution"
        if not fallback:
            m["w"] = w
            m["plan"], m["age"] = U, 0
            u = U[0]
        else:
            if m["plan"] is not None and m["age"] + 1 < N:
                m["age"] += 1
                u = m["plan"][m["age"]]
            else:
                m["plan"] = None
                u = m["u_prev"]
        u = np.clip(np.clip(u, m["u_prev"] - s.du_max, m["u_prev"] + s.du_max), self.u_min, self.u_max)
        m["x"] = np.array(self._F(m["x"], u)).ravel()
        m["u_prev"] = u
        return u, status, fallback, iters, ts
