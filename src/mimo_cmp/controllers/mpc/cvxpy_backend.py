"""The same condensed QP as a parameterised (DPP) cvxpy problem.

The parameters are the vectors that change every step (``g`` and the
finite bounds); ``H`` enters through a constant factor ``L L' = H``, so the problem is
DPP and cvxpy compiles it once. Solver tolerances are passed explicitly on
every solve: cvxpy otherwise changes OSQP's defaults (it sets
``eps_abs = eps_rel = 1e-5`` and turns polishing on).
"""

from __future__ import annotations

import time

import numpy as np

from mimo_cmp.controllers.mpc.backends import OSQP_SCHEMA, QPBackend, SolveResult, _int, _real

_SOLVER_DEFAULTS = {
    "OSQP": {"eps_abs": 1e-5, "eps_rel": 1e-5, "max_iter": 4000, "polishing": False, "warm_starting": True},
    "CLARABEL": {"tol_gap_abs": 1e-8, "tol_gap_rel": 1e-8, "tol_feas": 1e-8, "max_iter": 200},
}

#: what each solver's keyword arguments may be (cvxpy passes them to the solver)
_SOLVER_SCHEMA = {
    "OSQP": {k: OSQP_SCHEMA[k] for k in ("eps_abs", "eps_rel", "eps_prim_inf", "eps_dual_inf", "max_iter",
                                         "polishing", "warm_starting", "rho", "sigma", "alpha", "scaling",
                                         "check_termination", "adaptive_rho", "time_limit")},
    "CLARABEL": {"tol_gap_abs": _real(lo=0.0, lo_open=True), "tol_gap_rel": _real(lo=0.0, lo_open=True),
                 "tol_feas": _real(lo=0.0, lo_open=True), "max_iter": _int(lo=1),
                 "time_limit": _real(lo=0.0, lo_open=True, allow_inf=True)},
}


class CvxpyBackend(QPBackend):
    """The condensed QP solved through cvxpy.

    Parameters
    ----------
    solver : {"OSQP", "CLARABEL"}
    settings : dict, optional
        Solver keyword arguments, merged over the defaults.
    """

    name = "cvxpy"

    def __init__(self, settings=None, *, solver="OSQP"):
        if solver not in _SOLVER_DEFAULTS:
            raise ValueError(f"unsupported cvxpy solver {solver!r}; choose one of {sorted(_SOLVER_DEFAULTS)}")
        self.solver = solver
        self.DEFAULTS = dict(_SOLVER_DEFAULTS[solver])
        self.SCHEMA = _SOLVER_SCHEMA[solver]
        self.name = f"cvxpy:{solver.lower()}"
        super().__init__(settings)

    def setup(self, form, g, lba, uba, z0=None):
        import cvxpy as cp

        self._form, self._lba_last, self._uba_last = form, lba, uba
        n = form.n
        # H = L L' for the condensed form (R and the slack block make it definite); the sparse
        # form's H is only semidefinite: a symmetric square root then
        try:
            L = np.linalg.cholesky(form.H)
        except np.linalg.LinAlgError:
            w, V = np.linalg.eigh(form.H)
            keep = w > 1e-12 * max(w.max(), 1.0)
            L = V[:, keep] * np.sqrt(w[keep])
        self._z = z = cp.Variable(n)
        self._g = cp.Parameter(n)
        self._lu = np.flatnonzero(np.isfinite(uba))
        self._ll = np.flatnonzero(np.isfinite(lba))
        self._pu = cp.Parameter(self._lu.size)
        self._pl = cp.Parameter(self._ll.size)
        A = form.Acon
        cons = [A[self._lu] @ z <= self._pu, A[self._ll] @ z >= self._pl]
        bl_f = np.isfinite(form.lbx)
        bu_f = np.isfinite(form.ubx)
        cons += [z[np.flatnonzero(bl_f)] >= form.lbx[bl_f], z[np.flatnonzero(bu_f)] <= form.ubx[bu_f]]
        obj = cp.Minimize(0.5 * cp.sum_squares(L.T @ z) + self._g @ z)
        self._prob = cp.Problem(obj, cons)
        if not self._prob.is_dpp():
            raise RuntimeError("the MPC problem is not DPP")

    def set_matrices(self, H=None, A=None):
        """New ``H``, ``A``: the problem is built again (slow; for checks, not for a control loop)."""
        import types

        f = self._form
        self.setup(types.SimpleNamespace(n=f.n, H=f.H if H is None else np.asarray(H),
                                         Acon=f.Acon if A is None else np.asarray(A), lbx=f.lbx, ubx=f.ubx),
                   self._g.value, self._lba_last, self._uba_last)

    def _solve(self, g, lba, uba):
        import cvxpy as cp

        t0 = time.perf_counter()
        self._g.value = g
        self._pu.value = uba[self._lu]
        self._pl.value = lba[self._ll]
        try:
            self._prob.solve(solver=self.solver, warm_start=True, **self.settings)
        except cp.error.SolverError as exc:
            return SolveResult(None, "error", 0, time.perf_counter() - t0, str(exc))
        dt = time.perf_counter() - t0
        st = self._prob.status
        stats = self._prob.solver_stats
        iters = int(getattr(stats, "num_iters", 0) or 0)
        if st == cp.OPTIMAL:
            status = "ok"
        elif st == cp.OPTIMAL_INACCURATE:
            status = "inaccurate"
        elif st in (cp.INFEASIBLE, cp.INFEASIBLE_INACCURATE, cp.UNBOUNDED, cp.UNBOUNDED_INACCURATE):
            status = "infeasible"
        elif st == cp.USER_LIMIT:
            status = "max_iter"
        else:
            status = "error"
        z = self._z.value if status in ("ok", "inaccurate") else None
        return SolveResult(None if z is None else np.array(z), status, iters, dt, str(st))
