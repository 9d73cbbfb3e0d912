"""OSQP called directly: set up once, then ``update(q, l, u)`` and a warm-started ``solve``.

The condensed QP's simple bounds are stacked on top of its general
constraints (OSQP has only ``l <= A z <= u``). Settings are explicit and
recorded (:attr:`OSQPBackend.settings`); polishing is off and the
termination is checked every 5 iterations, because the warm-started MPC
problem usually converges in 10-50 iterations and the default check every 25
would waste most of them. ``rho`` starts at 0.01 (adaptive from there): on
a replay of the speed scenario's 400 QPs (15-state model, N = 20) it needed
30 instead of 35 median iterations and cut the p99 from 7.9 to 4.8 ms
against the default 0.1. The controller gives it the sparse form of the QP
by default (``docs/mpc.md``: about 2x faster than the condensed one for OSQP).
"""

from __future__ import annotations

import time

import numpy as np
import scipy.sparse as sp

from mimo_cmp.controllers.mpc.backends import QPBackend, SolveResult, _osqp_status


class OSQPBackend(QPBackend):
    """The condensed QP solved by OSQP (``osqp`` Python package, 1.x)."""

    name = "osqp"
    DEFAULTS = {
        "eps_abs": 1e-4,
        "eps_rel": 1e-4,
        "eps_prim_inf": 1e-6,
        "eps_dual_inf": 1e-6,
        "max_iter": 4000,
        "polishing": False,
        "warm_starting": True,
        "check_termination": 5,
        "adaptive_rho": True,
        "adaptive_rho_interval": 25,
        "rho": 0.01,
        "sigma": 1e-6,
        "alpha": 1.6,
        "scaling": 10,
        "verbose": False,
        "time_limit": 1e10,
    }

    def setup(self, form, g, lba, uba, z0=None):
        import osqp

        n = form.n
        # simple bounds become identity rows (only for variables that have one)
        bounded = np.flatnonzero(np.isfinite(form.lbx) | np.isfinite(form.ubx))
        self._nb = nb = bounded.size
        ident = sp.csc_matrix((np.ones(nb), (np.arange(nb), bounded)), shape=(nb, n))
        A = sp.vstack([ident, sp.csc_matrix(form.Acon)], format="csc")
        self._l = np.concatenate([form.lbx[bounded], lba])
        self._u = np.concatenate([form.ubx[bounded], uba])
        self._solver = osqp.OSQP()
        settings = dict(self.settings)
        self._solver.setup(P=sp.triu(sp.csc_matrix(form.H), format="csc"), q=g, A=A,
                           l=self._l, u=self._u, **settings)
        if z0 is not None:  # a first guess (the controller passes the steady-state plan)
            # duals of that guess: only the slacks' bounds s >= 0 are active, with multiplier -g_s
            y0 = np.zeros(A.shape[0])
            slack_rows = np.flatnonzero(form.g0[bounded] > 0)
            y0[slack_rows] = -form.g0[bounded][slack_rows]
            self._solver.warm_start(x=z0, y=y0)

    def _solve(self, g, lba, uba):
        t0 = time.perf_counter()
        nb = self._nb
        self._l[nb:] = lba
        self._u[nb:] = uba
        self._solver.update(q=g, l=self._l, u=self._u)
        res = self._solver.solve(raise_error=False)
        dt = time.perf_counter() - t0
        status = _osqp_status(res.info.status)
        z = res.x if status in ("ok", "inaccurate") else None
        return SolveResult(None if z is None else np.array(z), status, int(res.info.iter), dt, res.info.status)
