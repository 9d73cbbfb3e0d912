"""DAQP (dual active-set, dense): the fastest solver for this small dense MPC QP.

``daqp.Model`` is set up once; each step updates ``f`` and the bounds and
warm-starts from the previous active set. Optional dependency (``pip install daqp``).

Where the time goes (N = 20, 15-state model, replay of the speed scenario,
medians): ``Model.update`` about 45 us (it refreshes DAQP's internal
least-distance form: ``d = b + M v`` over all 370 rows), ``Model.solve`` about
23 us, of which the C solver reports 15 us (one iteration: the warm-started
active set is usually optimal). Updating only the bounds still costs 31 us,
so the cost vector is updated too (no reformulation). Missing bounds are
written as ``±1e30`` in place (``np.minimum``/``np.maximum`` into the
preallocated arrays, no temporaries).
"""

from __future__ import annotations

import time

import numpy as np

from mimo_cmp.controllers.mpc.backends import QPBackend, SolveResult, _int, _real

#: DAQP exit flags (https://darnstrom.github.io/daqp/parameters)
_EXIT = {1: "ok", 2: "ok", -1: "infeasible", -2: "error", -3: "error", -4: "max_iter", -5: "error",
         -6: "error", -7: "error"}


class DAQPBackend(QPBackend):
    """The condensed QP solved by DAQP."""

    name = "daqp"
    DEFAULTS = {"primal_tol": 1e-6, "dual_tol": 1e-12, "iter_limit": 1000, "eps_prox": 0.0}
    #: DAQP's settings (https://darnstrom.github.io/daqp/parameters); ``eps_prox``: 0 off, > 0 proximal
    #: regularisation, < 0 automatic
    SCHEMA = {"primal_tol": _real(lo=0.0, lo_open=True), "dual_tol": _real(lo=0.0, lo_open=True),
              "zero_tol": _real(lo=0.0, lo_open=True), "pivot_tol": _real(lo=0.0, lo_open=True),
              "progress_tol": _real(lo=0.0), "cycle_tol": _int(lo=0), "iter_limit": _int(lo=1),
              "eps_prox": _real(), "eta_prox": _real(lo=0.0, lo_open=True), "time_limit": _real(lo=0.0)}

    def setup(self, form, g, lba, uba, z0=None):
        import daqp

        self._n = form.n
        self._bu = np.concatenate([form.ubx, uba])
        self._bl = np.concatenate([form.lbx, lba])
        # DAQP uses large finite numbers for missing bounds
        self._bu = np.where(np.isfinite(self._bu), self._bu, 1e30)
        self._bl = np.where(np.isfinite(self._bl), self._bl, -1e30)
        self._model = daqp.Model()
        flag, _ = self._model.setup(np.ascontiguousarray(form.H), np.ascontiguousarray(g),
                                    np.ascontiguousarray(form.Acon), self._bu.copy(), self._bl.copy())
        if flag < 0:
            raise RuntimeError(f"DAQP setup failed with exit flag {flag}")
        self._model.settings = dict(self.settings)
        self._H = self._A = None
        self._lam = None

    def set_matrices(self, H=None, A=None):
        """New ``H`` and ``A`` for the next solve (the re-linearised MPC).

        ``daqp.Model.update`` with new matrices costs about 10x a one-shot ``daqp.solve`` here
        (it re-allocates and refactorises through Python), so such a solve is one ``daqp.solve``
        call, warm-started from the previous active set (its multipliers of the previous solution,
        ``dual_start``).
        """
        self._H = np.ascontiguousarray(H) if H is not None else self._H
        self._A = np.ascontiguousarray(A) if A is not None else self._A

    def _solve(self, g, lba, uba):
        t0 = time.perf_counter()
        n = self._n
        np.minimum(uba, 1e30, out=self._bu[n:])
        np.maximum(lba, -1e30, out=self._bl[n:])
        if self._H is not None:
            return self._solve_oneshot(g, t0)
        self._model.update(f=g, bupper=self._bu, blower=self._bl)
        x, _, flag, info = self._model.solve()
        dt = time.perf_counter() - t0
        status = _EXIT.get(int(flag), "error")
        z = x if status == "ok" else None
        return SolveResult(z, status, int(info.get("iterations", 0)), dt, f"exitflag {flag}")

    def _solve_oneshot(self, g, t0):
        """``daqp.solve`` on the current matrices, warm-started from the previous active set."""
        import daqp

        kw = dict(self.settings)
        if self._lam is not None:
            kw["dual_start"] = self._lam
        x, _, flag, info = daqp.solve(self._H, np.ascontiguousarray(g), self._A, self._bu, self._bl, **kw)
        dt = time.perf_counter() - t0
        status = _EXIT.get(int(flag), "error")
        self._lam = np.array(info["lam"], dtype=float) if status == "ok" else None
        z = np.asarray(x) if status == "ok" else None
        return SolveResult(z, status, int(info.get("iterations", 0)), dt, f"exitflag {flag}")
