"""do-mpc as an external baseline: the same linear MPC, built and solved by do-mpc.

Same design model, estimator and targets as :class:`~mimo_cmp.controllers.mpc.MPC`
(this class only replaces the QP solve); do-mpc builds its own NLP
(collocation-free, discrete model) and solves it with IPOPT. Costs: do-mpc's
``lterm`` on ``(y_k, u_k)`` for k = 0..N-1 plus ``mterm`` on ``x_N`` equals
the formulation's sum over ``y_1..y_N`` up to a constant; ``rterm`` is the
rate penalty with ``u_{-1}`` = the last command. Limits: commands as bounds,
rate limit as hard nonlinear constraints on an extra state ``u_prev``,
pressure and wall limits as do-mpc soft constraints (its own slack and
linear penalty, evaluated at the stages do-mpc evaluates them on). So the
problem is the same up to do-mpc's slack handling; this is a timing
baseline, not an agreement test.
"""

from __future__ import annotations

import time

import numpy as np

from mimo_cmp.controllers.mpc import MPC, SolveResult
from mimo_cmp.controllers.mpc.formulation import N_SLACK


class DoMPCBaseline(MPC):
    """The linear MPC solved by do-mpc (IPOPT)."""

    def __init__(self, **kw):
        super().__init__(backend="osqp", **kw)
        self.name = "mpc_dompc"

    def design(self, model=None):
        super().design(model)
        self._dompc = None
        return self

    def _build(self):
        import casadi as ca
        import do_mpc

        f, s = self.form, self.settings
        nx, N = f.nx, f.N
        mod = do_mpc.model.Model("discrete")
        x = mod.set_variable("_x", "x", shape=(nx, 1))
        up = mod.set_variable("_x", "uprev", shape=(4, 1))
        u = mod.set_variable("_u", "u", shape=(4, 1))
        d = mod.set_variable("_tvp", "d", shape=(4, 1))
        ys = mod.set_variable("_tvp", "ys", shape=(4, 1))
        us = mod.set_variable("_tvp", "us", shape=(4, 1))
        xsN = mod.set_variable("_tvp", "xsN", shape=(nx, 1))
        mm = lambda M, v: ca.mtimes(ca.DM(M), v)  # noqa: E731 (NumPy @ CasADi warns)
        mod.set_rhs("x", mm(f.A, x) + mm(f.B, u) + mm(f.Bd, d))
        mod.set_rhs("uprev", u)
        mod.setup()
        y = mm(f.C, x) + mm(f.Cd, d)
        Q, R = ca.DM(np.diag(s.q_y)), ca.DM(np.diag(s.r_u))
        mpc = do_mpc.controller.MPC(mod)
        mpc.settings.n_horizon = N
        mpc.settings.n_robust = 0
        mpc.settings.t_step = self.dt
        mpc.settings.store_full_solution = False
        mpc.settings.nlpsol_opts = {"ipopt.print_level": 0, "print_time": 0, "ipopt.sb": "yes", "ipopt.tol": 1e-8}
        e = y - ys
        eu = u - us
        ex = x - xsN
        quad = lambda v, W: ca.mtimes([v.T, W, v])  # noqa: E731
        mpc.set_objective(lterm=quad(e, Q) + quad(eu, R), mterm=quad(e, Q) + quad(ex, ca.DM(f.P_terminal)))
        mpc.set_rterm(u=np.array(s.r_du))
        mpc.bounds["lower", "_u", "u"] = f.u_lo
        mpc.bounds["upper", "_u", "u"] = f.u_hi
        mpc.set_nl_cons("rate_hi", u - up, ub=s.du_max)
        mpc.set_nl_cons("rate_lo", up - u, ub=s.du_max)
        mpc.set_nl_cons("p_max", y, ub=s.p_max - f.y_op, soft_constraint=True, penalty_term_cons=s.slack_weight)
        D = f._Dadj
        mpc.set_nl_cons("dp_hi", mm(D, y), ub=s.dp_max - D @ f.y_op, soft_constraint=True,
                        penalty_term_cons=s.slack_weight)
        mpc.set_nl_cons("dp_lo", -mm(D, y), ub=s.dp_max + D @ f.y_op, soft_constraint=True,
                        penalty_term_cons=s.slack_weight)
        tvp = mpc.get_tvp_template()
        self._tvp = tvp
        mpc.set_tvp_fun(lambda t_now: self._tvp)
        mpc.setup()
        self._dompc = mpc

    def _solve(self, m, theta, x0, d, us):
        f = self.form
        if len(self._members) > 1:
            raise ValueError("the do-mpc baseline runs one simulation at a time (no batch)")
        if self._dompc is None:
            self._build()
            self._dompc.x0 = np.concatenate([x0, theta[f.theta_slices["u_prev"]]])
            self._dompc.u0 = theta[f.theta_slices["u_prev"]]
            self._dompc.set_initial_guess()
        sl = f.theta_slices
        Ys = theta[sl["Ys"]].reshape(f.N, 4)
        Us = theta[sl["Us"]].reshape(f.N, 4)
        xsN = theta[sl["xsN"]]
        for k in range(f.N + 1):
            self._tvp["_tvp", k, "d"] = d
            self._tvp["_tvp", k, "ys"] = Ys[min(max(k - 1, 0), f.N - 1)]
            self._tvp["_tvp", k, "us"] = Us[min(k, f.N - 1)]
            self._tvp["_tvp", k, "xsN"] = xsN
        u_prev = theta[sl["u_prev"]]
        mpc = self._dompc
        t0 = time.perf_counter()
        try:
            mpc.u0 = u_prev
            u0 = np.array(mpc.make_step(np.concatenate([x0, u_prev]))).ravel()
            stats = mpc.solver_stats
            ok = bool(stats.get("success", False))
        except Exception as exc:  # noqa: BLE001
            return SolveResult(None, "error", 0, time.perf_counter() - t0, str(exc))
        dt = time.perf_counter() - t0
        if not ok:
            return SolveResult(None, "error", int(stats.get("iter_count", 0)), dt, stats.get("return_status", ""))
        U = np.array([np.array(mpc.opt_x_num["_u", k, 0]).ravel() for k in range(f.N)])
        z = np.concatenate([U.ravel(), np.zeros(N_SLACK)])
        return SolveResult(z, "ok", int(stats.get("iter_count", 0)), dt, stats.get("return_status", ""))
