"""OSQP called directly: set up once, then new vectors and a warm-started solve every step.

The QP's simple bounds are stacked on top of its general constraints (OSQP
has only ``l <= A z <= u``). Settings are explicit and recorded
(:attr:`OSQPBackend.settings`). The defaults were chosen on a replay of the
speed scenario's 400 QPs (15-state linearised head, N = 20, sparse form)
and on the closed loop at an active pressure limit (``docs/mpc.md`` has the
numbers):

* ``rho = 0.003``, the best value of a sweep (0.001 .. 1). Adaptive rho is on
  but only after 100 iterations (``adaptive_rho_interval``), and a solve
  that adapted rho puts it back to 0.003 for the next one: the usual solve
  (15-25 iterations) never refactorises, and a hard one (an active limit
  with a degenerate target) still converges (with rho fixed it hit
  ``max_iter`` there). The old default (adaptive from 0.01 every 25
  iterations) drifted rho and needed 30 median / 80 worst iterations;
* ``eps_abs = 5e-4`` with ``eps_rel = 5e-6``: the relative tolerance
  multiplies ``|q|``, which the exact-penalty weight (1e3 per kPa of slack)
  dominates, so the old ``eps_rel = 1e-4`` allowed first-move errors of 7e-3 V
  against DAQP; now at most 5e-4 V on the replay (and below 1e-3 V on every
  agreement case from a cold start, ``test_fast_osqp_defaults_agree_with_daqp``),
  for one more iteration than ``1e-3 / 1e-5`` (which left 1.02e-3 V on a
  rate-limited case). 5e-4 kPa is 1/30 of the sensor's noise;
* ``check_dualgap = False`` (OSQP 1.x also tests the duality gap by
  default; the primal and dual residuals are the classical criterion and
  enough here): 4 fewer median iterations (15 instead of 19 at 1e-3);
* termination checked every iteration, polishing off;
* a **shifted warm start** of primal and dual: the previous solution moved
  one sample earlier (:meth:`~mimo_cmp.controllers.mpc.formulation.MPCFormulation.shift_indices`),
  the last stage repeated; used after a solved step only
  (``shift_warm_start``): 2 fewer median iterations, and a smaller error.

The Python wrapper's ``update``/``solve`` add about 40 us per step
(dictionary of the info, an ``OSQP_INFTY`` lookup and clipping), so the
compiled solver object is called directly; infinite bounds are replaced by
``±OSQP_INFTY`` once, in place.
"""

from __future__ import annotations

import time

import numpy as np
import scipy.sparse as sp

from mimo_cmp.controllers.mpc.backends import QPBackend, SolveResult, _osqp_status

#: OSQP's infinity (``osqp.constant("OSQP_INFTY")``)
_INF = 1e30


class OSQPBackend(QPBackend):
    """The MPC QP (condensed or sparse form) solved by OSQP (``osqp`` Python package, 1.x).

    Settings are OSQP's own plus ``shift_warm_start`` (bool): warm-start each
    solve from the previous solution shifted by one sample (needs a form with
    ``shift_indices``; otherwise the previous solution unshifted).
    """

    name = "osqp"
    DEFAULTS = {
        "eps_abs": 5e-4,
        "eps_rel": 5e-6,
        "eps_prim_inf": 1e-6,
        "eps_dual_inf": 1e-6,
        "max_iter": 4000,
        "polishing": False,
        "warm_starting": True,
        "check_termination": 1,
        "adaptive_rho": True,
        "adaptive_rho_interval": 100,
        "rho": 0.003,
        "sigma": 1e-6,
        "alpha": 1.6,
        "scaling": 10,
        "verbose": False,
        "time_limit": 1e10,
        "check_dualgap": False,
        "shift_warm_start": True,
    }

    def setup(self, form, g, lba, uba, z0=None):
        import osqp

        n = form.n
        # simple bounds become identity rows (only for variables that have one)
        bounded = np.flatnonzero(np.isfinite(form.lbx) | np.isfinite(form.ubx))
        self._nb = nb = bounded.size
        ident = sp.csc_matrix((np.ones(nb), (np.arange(nb), bounded)), shape=(nb, n))
        A = sp.vstack([ident, sp.csc_matrix(form.Acon)], format="csc")
        self._l = np.maximum(np.concatenate([form.lbx[bounded], lba]), -_INF)
        self._u = np.minimum(np.concatenate([form.ubx[bounded], uba]), _INF)
        solver = osqp.OSQP()
        settings = dict(self.settings)
        shift = settings.pop("shift_warm_start")
        solver.setup(P=sp.triu(sp.csc_matrix(form.H), format="csc"), q=g, A=A, l=self._l, u=self._u, **settings)
        self._solver = solver
        self._rho = float(settings["rho"])
        self._reset_rho = bool(settings["adaptive_rho"])
        self._ext = solver._solver  # the compiled solver: update_data_vec, warm_start, solve, info, solution
        self._shift = None
        if shift and hasattr(form, "shift_indices"):
            zi, ri = form.shift_indices()
            # rows of the bounds follow their variables: row k is variable bounded[k]
            pos = np.full(n, -1)
            pos[bounded] = np.arange(nb)
            bi = pos[zi[bounded]]
            if np.all(bi >= 0):
                self._shift = (zi, np.concatenate([bi, nb + ri]))
        self._can_shift = False
        if z0 is not None:  # a first guess (the controller passes the steady-state plan)
            # duals of that guess: only the slacks' bounds s >= 0 are active, with multiplier -g_s
            y0 = np.zeros(A.shape[0])
            slack_rows = np.flatnonzero(form.g0[bounded] > 0)
            y0[slack_rows] = -form.g0[bounded][slack_rows]
            self._ext.warm_start(np.asarray(z0, dtype=float), y0)

    def _solve(self, g, lba, uba):
        t0 = time.perf_counter()
        ext = self._ext
        nb = self._nb
        np.maximum(lba, -_INF, out=self._l[nb:])
        np.minimum(uba, _INF, out=self._u[nb:])
        if self._can_shift:
            zi, yi = self._shift
            sol = ext.solution
            ext.warm_start(sol.x[zi], sol.y[yi])
        ext.update_data_vec(q=g, l=self._l, u=self._u)
        ext.solve()
        info = ext.info
        if info.rho_updates and self._reset_rho:
            # a hard solve adapted rho: back to the nominal value for the next one
            ext.update_rho(self._rho)
        dt = time.perf_counter() - t0
        native = info.status
        status = _osqp_status(native)
        usable = status in ("ok", "inaccurate")
        self._can_shift = usable and self._shift is not None
        z = ext.solution.x if usable else None  # a fresh array on every access
        return SolveResult(z, status, int(info.iter), dt, native)
