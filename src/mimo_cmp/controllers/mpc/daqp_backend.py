r"""DAQP (dual active-set, dense): the fastest solver for this small dense MPC QP.

DAQP solves every QP as a least-distance problem (LDP): with ``H = R'R``,
``w = R z + R^-T g``, the QP ``min 0.5 z'Hz + g'z, bl <= Abar z <= bu`` (``Abar = [I; A]``,
the simple bounds first) is ``min 0.5 |w|^2, bl' <= M w <= bu'`` with ``M = Abar R^-1`` and
``b' = b + Abar H^-1 g``. ``daqp.Model.update`` with a new ``g`` and new bounds recomputes
``b'`` through ``M`` every time (a pass over all 370 x 90 entries at N = 20: about 18 of DAQP's
27 us per step, the rest is its solve).

**LDP mode** (``ldp=True``, the default, for a QP whose ``H`` and ``A`` never change: the fixed
linear MPC's): ``R``, ``M`` and ``H^-1`` are computed once here, DAQP is set up on the LDP
itself (``H = I``, no linear term), and each step gives it only the bounds ``b'``, which are
affine in the QP vectors (the controller computes them in the same matrix-vector product as
the vectors, :meth:`DAQPBackend.vector_layout`). DAQP then only copies the bounds; it solves
the same problem (the same active-set iterations on the same LDP), and the solution is
``z = R^-1 w - H^-1 g``. ``ldp=False``: DAQP is given the QP (``H``, ``g``, ``A``) as before.

In LDP mode DAQP's C functions are called directly (:mod:`~mimo_cmp.controllers.mpc.daqp_capi`: the calls
``daqp.Model`` makes, without its Python wrapper; the same bits), and the linear MPC's step on a held reference
is one compiled call (:func:`~mimo_cmp.controllers.mpc.kernels.linear_stepper`: the product, DAQP, ``z`` and the
tail). Where the C interface is unavailable, ``daqp.Model`` (:attr:`DAQPBackend.interface` says which).

A QP whose matrices change every step (the re-linearised MPC, :meth:`DAQPBackend.set_matrices`)
is solved by one ``daqp.solve`` call per step, warm-started from the previous active set.
Missing bounds are written as ``±1e30``.
"""

from __future__ import annotations

import time

import numpy as np
import scipy.linalg

from mimo_cmp.controllers.mpc import daqp_capi
from mimo_cmp.controllers.mpc.backends import QPBackend, SolveResult, _flag, _int, _real

#: DAQP's stand-in for an infinite bound
_BIG = 1e30
#: DAQP exit flags (https://darnstrom.github.io/daqp/parameters)
_EXIT = {1: "ok", 2: "ok", -1: "infeasible", -2: "error", -3: "error", -4: "max_iter", -5: "error",
         -6: "error", -7: "error"}


class DAQPBackend(QPBackend):
    """The condensed QP solved by DAQP (``daqp`` Python package).

    Settings are DAQP's own, plus ``ldp`` (bool, default ``True``): set DAQP up on the
    least-distance form once and give it only its bounds every step (module docstring).
    """

    name = "daqp"
    DEFAULTS = {"primal_tol": 1e-6, "dual_tol": 1e-12, "iter_limit": 1000, "eps_prox": 0.0, "ldp": True}
    #: DAQP's settings (https://darnstrom.github.io/daqp/parameters); ``eps_prox``: 0 off, > 0 proximal
    #: regularisation, < 0 automatic; ``ldp``: this backend's switch
    SCHEMA = {"primal_tol": _real(lo=0.0, lo_open=True), "dual_tol": _real(lo=0.0, lo_open=True),
              "zero_tol": _real(lo=0.0, lo_open=True), "pivot_tol": _real(lo=0.0, lo_open=True),
              "progress_tol": _real(lo=0.0), "cycle_tol": _int(lo=0), "iter_limit": _int(lo=1),
              "eps_prox": _real(), "eta_prox": _real(lo=0.0, lo_open=True), "time_limit": _real(lo=0.0),
              "ldp": _flag}
    EXACT = True

    @property
    def interface(self):
        """How DAQP is called: ``"c_api"`` (least-distance mode on a constant QP, DAQP's C functions directly:
        :mod:`~mimo_cmp.controllers.mpc.daqp_capi`; the same solves as through ``daqp.Model``) or ``"python"``
        (``daqp.Model`` and ``daqp.solve``: QP mode, a QP whose matrices change, or the C interface unavailable
        here). Before :meth:`setup`, what a constant QP would get; after, what the setup chose."""
        if "_cws" in self.__dict__:
            return "c_api" if self._cws is not None else "python"
        return "c_api" if self._capi_wanted() else "python"

    def _capi_wanted(self):
        return bool(self.settings["ldp"]) and daqp_capi.unavailable() is None

    def describe(self) -> dict:
        why = daqp_capi.unavailable() if self.settings["ldp"] else "QP mode"
        if why is None and self.interface == "python":  # set up on a QP the least-distance form does not take
            why = "a QP whose matrices change, or whose H is not positive definite: daqp.solve / daqp.Model"
        return {**super().describe(), "interface": self.interface, "interface_reason": why}

    # --- the least-distance form -------------------------------------------------------
    @staticmethod
    def _ldp_of(form):
        """``(Rinv, Hinv, Abar)`` of a constant form with a positive definite ``H``, or ``None``."""
        if getattr(form, "time_varying", False):
            return None
        H = np.asarray(form.H, dtype=float)
        try:
            L = np.linalg.cholesky(H)  # H = L L' = R'R with R = L'
        except np.linalg.LinAlgError:
            return None
        Rinv = scipy.linalg.solve_triangular(L.T, np.eye(H.shape[0]), lower=False)
        Hinv = Rinv @ Rinv.T
        Abar = np.vstack([np.eye(form.n), np.asarray(form.Acon, dtype=float)])
        return Rinv, Hinv, Abar

    def vector_layout(self, form):
        """Where the per-step numbers go: ``[bu' (n + m) | bl' (n + m) | H^-1 g (n)]`` (LDP mode), or
        ``[g (n) | bu (n + m) | bl (n + m)]`` (QP mode): a matrix ``L`` on ``[g; lba; uba]`` and constants.

        Returns
        -------
        (L, c) : (k, n + 2m) ndarray, (k,) ndarray
            ``buffer = L [g; lba; uba] + c`` (rows of a missing bound: ``L`` zero, ``c = ±1e30``).
        """
        n, m = form.n, form.m
        lb = np.concatenate([form.lbx, _finite_pattern(form, "lba0", m, -1)])
        ub = np.concatenate([form.ubx, _finite_pattern(form, "uba0", m, +1)])
        nv = n + 2 * m
        ldp = self._ldp_of(form) if self.settings["ldp"] else None
        rows, consts = [], []
        if ldp is None:
            Lg = np.zeros((n, nv))
            Lg[:, :n] = np.eye(n)
            rows.append(Lg)
            consts.append(np.zeros(n))
        for side, b, col0 in ((+1, ub, n + m), (-1, lb, n)):
            Lb = np.zeros((n + m, nv))
            c = np.zeros(n + m)
            fin = np.isfinite(b)
            c[:n] = np.where(fin[:n], b[:n], side * _BIG)  # simple bounds: constant
            c[n:] = np.where(fin[n:], 0.0, side * _BIG)
            Lb[n + np.flatnonzero(fin[n:]), col0 + np.flatnonzero(fin[n:])] = 1.0
            if ldp is not None:
                _, Hinv, Abar = ldp
                Lb[fin, :n] += (Abar @ Hinv)[fin]  # b' = b + Abar H^-1 g
            rows.append(Lb)
            consts.append(c)
        if ldp is not None:
            Lh = np.zeros((n, nv))
            Lh[:, :n] = ldp[1]
            rows.append(Lh)
            consts.append(np.zeros(n))
        return np.vstack(rows), np.concatenate(consts)

    def setup(self, form, g, lba, uba, z0=None):
        import daqp

        self._n = n = form.n
        self._m = form.m
        self._ldp = self._ldp_of(form) if self.settings["ldp"] else None
        settings = {k: v for k, v in self.settings.items() if k != "ldp"}
        self._solver_settings = settings
        self._bu = np.where(np.isfinite(np.concatenate([form.ubx, uba])), np.concatenate([form.ubx, uba]), _BIG)
        self._bl = np.where(np.isfinite(np.concatenate([form.lbx, lba])), np.concatenate([form.lbx, lba]), -_BIG)
        self._fin_u, self._fin_l = self._bu < _BIG, self._bl > -_BIG
        want_capi = self._capi_wanted()
        self._model = self._cws = self._attached_bounds = None
        if self._ldp is not None:
            Rinv, Hinv, Abar = self._ldp
            self._Rinv = np.ascontiguousarray(Rinv)
            self._AH = np.ascontiguousarray(Abar @ Hinv)
            bu, bl, self._hg = self._ldp_bounds(g)
            M = np.ascontiguousarray(Abar @ Rinv)
            if want_capi:
                # DAQP's C functions called directly: the calls daqp.Model makes, without its wrapper
                self._cws = daqp_capi.LDPWorkspace(M, bu, bl, settings)
                self._H = self._A = None
                self._lam = None
                return
            self._model = daqp.Model()
            flag, _ = self._model.setup(H=np.eye(n), f=None, A=M, bupper=bu.copy(), blower=bl.copy())
        else:
            self._model = daqp.Model()
            flag, _ = self._model.setup(np.ascontiguousarray(form.H), np.ascontiguousarray(g),
                                        np.ascontiguousarray(form.Acon), self._bu.copy(), self._bl.copy())
        if flag < 0:
            raise RuntimeError(f"DAQP setup failed with exit flag {flag}")
        self._model.settings = dict(settings)
        self._H = self._A = None
        self._lam = None

    def _ldp_bounds(self, g):
        """``bu'``, ``bl'`` (n + m) and ``H^-1 g`` for the current ``self._bu``, ``self._bl`` and ``g``."""
        shift = self._AH @ g
        bu = np.where(self._fin_u, self._bu + shift, _BIG)
        bl = np.where(self._fin_l, self._bl + shift, -_BIG)
        return bu, bl, self._AH[:self._n] @ g

    @property
    def c_workspace(self):
        """DAQP's least-distance workspace on its C interface (:class:`~mimo_cmp.controllers.mpc.daqp_capi.
        LDPWorkspace`) once set up and attached to a buffer, else ``None``."""
        return self._cws if getattr(self, "_attached_bounds", None) is not None else None

    @staticmethod
    def result_of(flag, iterations, seconds, z):
        """The :class:`SolveResult` of a solve made by compiled code: DAQP's exit ``flag``, its ``iterations``, the
        time, and ``z`` (used only if the flag is a success)."""
        status = _EXIT.get(flag, "error")
        return SolveResult(z if status == "ok" else None, status, iterations, seconds,
                           "" if flag == 1 else f"exitflag {flag}")

    # --- solves ------------------------------------------------------------------------
    def attach(self, buffer):
        n, nb = self._n, self._n + self._m
        if self._ldp is not None:
            self._bu_v, self._bl_v, self._hg_v = buffer[:nb], buffer[nb:2 * nb], buffer[2 * nb:2 * nb + n]
            if self._cws is not None:
                self._attached_bounds = (self._bu_v, self._bl_v)
                self._cws.point(self._bu_v, self._bl_v)
        else:
            self._f_v, self._bu_v, self._bl_v = buffer[:n], buffer[n:n + nb], buffer[n + nb:n + 2 * nb]

    def _solve_attached(self):
        t0 = time.perf_counter()
        if self._cws is not None:
            flag, iters = self._cws.solve()
            z = self._Rinv @ self._cws.w
            z -= self._hg_v
        elif self._ldp is not None:
            self._model.update(bupper=self._bu_v, blower=self._bl_v)
            w, _, flag, info = self._model.solve()
            iters = info["iterations"]
            z = self._Rinv @ w
            z -= self._hg_v
        else:
            self._model.update(f=self._f_v, bupper=self._bu_v, blower=self._bl_v)
            z, _, flag, info = self._model.solve()
            iters = info["iterations"]
        dt = time.perf_counter() - t0
        status = _EXIT.get(int(flag), "error")
        return SolveResult(z if status == "ok" else None, status, int(iters), dt,
                           "" if flag == 1 else f"exitflag {flag}")

    def _solve(self, g, lba, uba):
        t0 = time.perf_counter()
        n = self._n
        if self._H is not None:
            np.minimum(uba, _BIG, out=self._bu[n:])
            np.maximum(lba, -_BIG, out=self._bl[n:])
            return self._solve_oneshot(g, t0)
        np.minimum(uba, _BIG, out=self._bu[n:])
        np.maximum(lba, -_BIG, out=self._bl[n:])
        if self._cws is not None:
            bu, bl, hg = self._ldp_bounds(g)
            self._cws.point(bu, bl)
            flag, iters = self._cws.solve()
            x = self._Rinv @ self._cws.w - hg
            if self._attached_bounds is not None:  # back to the attached buffer for the next in-place solve
                self._cws.point(*self._attached_bounds)
        elif self._ldp is not None:
            bu, bl, hg = self._ldp_bounds(g)
            self._model.update(bupper=bu, blower=bl)
            w, _, flag, info = self._model.solve()
            iters = info.get("iterations", 0)
            x = self._Rinv @ w - hg
        else:
            self._model.update(f=g, bupper=self._bu, blower=self._bl)
            x, _, flag, info = self._model.solve()
            iters = info.get("iterations", 0)
        dt = time.perf_counter() - t0
        status = _EXIT.get(int(flag), "error")
        z = x if status == "ok" else None
        return SolveResult(z, status, int(iters), dt, f"exitflag {flag}")

    # --- a QP whose matrices change (the re-linearised MPC) -------------------------------
    def set_matrices(self, H=None, A=None):
        """New ``H`` and ``A`` for the next solve (the re-linearised MPC).

        ``daqp.Model.update`` with new matrices costs about 10x a one-shot ``daqp.solve`` here
        (it re-allocates and refactorises through Python), so such a solve is one ``daqp.solve``
        call, warm-started from the previous active set (the multipliers of the previous
        solution, ``dual_start``).
        """
        self._H = np.ascontiguousarray(H) if H is not None else self._H
        self._A = np.ascontiguousarray(A) if A is not None else self._A

    def _solve_oneshot(self, g, t0):
        """``daqp.solve`` on the current matrices, warm-started from the previous active set."""
        import daqp

        kw = dict(self._solver_settings)
        if self._lam is not None:
            kw["dual_start"] = self._lam
        x, _, flag, info = daqp.solve(self._H, np.ascontiguousarray(g), self._A, self._bu, self._bl, **kw)
        dt = time.perf_counter() - t0
        status = _EXIT.get(int(flag), "error")
        self._lam = np.array(info["lam"], dtype=float) if status == "ok" else None
        z = np.asarray(x) if status == "ok" else None
        return SolveResult(z, status, int(info.get("iterations", 0)), dt, f"exitflag {flag}")


def _finite_pattern(form, name, m, sign):
    """Which general rows of ``form`` have a finite bound (its constant part ``lba0``/``uba0``), as
    0 (finite) or ``sign * inf`` (missing), ``(m,)``; all finite if the form does not say."""
    b0 = getattr(form, name, None)
    if b0 is None:
        return np.zeros(m)
    return np.where(np.isfinite(np.asarray(b0)), 0.0, sign * np.inf)
