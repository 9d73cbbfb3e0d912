"""OSQP called directly: set up once, then new vectors and a warm-started solve every step.

The QP's simple bounds are stacked on top of its general constraints (OSQP
has only ``l <= A z <= u``). Settings are explicit and recorded
(:attr:`OSQPBackend.settings`). The defaults were chosen on the closed loop
of the speed scenario (15-state linearised head, N = 20, sparse form, 400
steps) and on the agreement cases from a cold start (``docs/mpc.md`` has
the numbers and the commands):

* the **unconstrained candidate** (``lq_warm_start``, :class:`_WarmStartMaps`):
  the minimiser with the slacks at zero and every other limit inactive is
  one linear map of the QP vectors (about 15 us), and checking it against
  every bound and row costs about 8 us. On 96 % of the scenario's steps no
  limit is active, the candidate is the optimum, and OSQP, warm-started
  from it (primal and dual), confirms it by its own termination test after
  one iteration (the test is then made every iteration). The solution
  returned is always OSQP's;
* a **shifted warm start** otherwise (``shift_warm_start``): the previous
  solution moved one sample earlier
  (:meth:`~mimo_cmp.controllers.mpc.formulation.SparseForm.shift_indices`),
  the last stage repeated, and in the sparse form the predicted states
  re-simulated from the new initial state (the model rows then hold
  exactly: 12 instead of 16 median iterations on a replay);
* ``check_termination = 3`` on those solves: a termination test costs
  about as much as 2/3 of an ADMM iteration here (residuals and
  infeasibility tests are sparse products with the 670-row matrix); every
  3rd iteration lowers the p99 from about 1.4 to 1.1 ms;
* ``rho = 0.003``, the best of a sweep (0.001 .. 0.1); 0.001 needs fewer
  iterations on easy steps but up to 88 on hard ones. Adaptive rho only
  after 100 iterations, and a solve that adapted rho puts it back for the
  next one (no refactorisation in the usual solve);
* ``eps_abs = 5e-4``, ``eps_rel = 0``: the relative tolerance multiplies
  ``|q|``, which the exact-penalty weight (1e3 per kPa of slack) dominates,
  so any ``eps_rel`` mostly loosens the dual tolerance by ``1e3 eps_rel``:
  with 5e-6 a cold start left 1.5e-3 V on "p_max active"; with 0 the worst
  agreement case is 4e-4 V (``test_fast_osqp_defaults_agree_with_daqp``);
* ``check_dualgap = False``, polishing off.

The Python wrapper's ``update``/``solve`` add about 40 us per step
(dictionary of the info, an ``OSQP_INFTY`` lookup and clipping), so the
solver is called directly: through OSQP's C functions
(:mod:`~mimo_cmp.controllers.mpc.osqp_capi`, the same calls and bits, about
20 us less again per step) for a constant QP where they can be used, through
the extension's pybind11 solver object otherwise (:attr:`OSQPBackend.interface`
says which); infinite bounds are replaced by ``±OSQP_INFTY`` once, in place.

On a held reference the controller's step product also gives the unconstrained
candidate (the rows of :meth:`OSQPBackend.vector_layout` after ``u``: the
candidate's dense map composed with the product's, 680 x 32 numbers instead of
the map's 680 x 186 over the QP vectors), which compiled code checks and writes
as the warm start (:func:`~mimo_cmp.controllers.mpc.kernels.osqp_candidate`;
NumPy without a compiler); with the C interface the whole step is one compiled
call (:func:`~mimo_cmp.controllers.mpc.kernels.osqp_stepper`).
"""

from __future__ import annotations

import time
import warnings

import numpy as np
import scipy.linalg
import scipy.sparse as sp

from mimo_cmp.controllers.mpc import osqp_capi
from mimo_cmp.controllers.mpc.backends import OSQP_SCHEMA, QPBackend, SolveResult, _flag, _osqp_status

#: OSQP's infinity (``osqp.constant("OSQP_INFTY")``)
_INF = 1e30


class OSQPBackend(QPBackend):
    """The MPC QP (condensed or sparse form) solved by OSQP (``osqp`` Python package, 1.x).

    Settings are OSQP's own plus two warm-start switches of this backend (bool):

    ``shift_warm_start``
        warm-start each solve from the previous solution shifted by one
        sample (needs a form with ``shift_indices``; otherwise the previous
        solution unshifted); on a form with model equations the shifted
        states are re-simulated from the new initial state;
    ``lq_warm_start``
        first try the *unconstrained candidate*: the minimiser with every
        slack at zero and every other inequality and bound inactive (one
        linear map of the QP vectors, :class:`_WarmStartMaps`). If it
        satisfies every constraint it is the QP's optimum; OSQP is then
        warm-started from it (primal and dual) and confirms it by its own
        termination test, usually after one iteration. Otherwise the shifted
        warm start is used.

    Attributes
    ----------
    last_warm_start : {"lq", "shift", "previous"} or None
        What the last solve started from: the candidate, the shifted previous
        solution, or OSQP's own previous iterate (the setup guess on the
        first solve); ``None`` before the first solve.
    """

    name = "osqp"
    DEFAULTS = {
        "eps_abs": 5e-4,
        "eps_rel": 0.0,
        "eps_prim_inf": 1e-6,
        "eps_dual_inf": 1e-6,
        "max_iter": 4000,
        "polishing": False,
        "warm_starting": True,
        "check_termination": 3,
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
        "lq_warm_start": True,
    }
    SCHEMA = {**OSQP_SCHEMA, "shift_warm_start": _flag, "lq_warm_start": _flag}

    @property
    def interface(self):
        """How OSQP is called: ``"c_api"`` (OSQP's C functions directly, :mod:`~mimo_cmp.controllers.mpc.osqp_capi`;
        the same solves as through ``osqp.OSQP``) or ``"python"`` (``osqp.OSQP``: a QP whose matrices change, or the C
        interface unavailable here). Before :meth:`setup`, what a constant QP would get; after, what the setup chose."""
        if "_ext" in self.__dict__:
            return "c_api" if isinstance(self._ext, osqp_capi.Solver) else "python"
        return "c_api" if osqp_capi.unavailable() is None else "python"

    def describe(self) -> dict:
        why = osqp_capi.unavailable()
        if why is None and self.interface == "python":
            why = "a QP whose matrices change: osqp.OSQP"
        return {**super().describe(), "interface": self.interface, "interface_reason": why}

    #: what :attr:`last_warm_start` says, by the code in ``_flags[1]`` (written by compiled code too)
    _HOW = (None, "lq", "shift", "previous", "nominal")

    @property
    def last_warm_start(self):
        flags = self.__dict__.get("_flags")
        return None if flags is None else self._HOW[flags[1]]

    @last_warm_start.setter
    def last_warm_start(self, how):
        self._flags[1] = self._HOW.index(how)

    @property
    def _can_shift(self):
        """Whether the next solve may start from the last solution shifted (it was usable and there is a shift)."""
        return bool(self._flags[0])

    @_can_shift.setter
    def _can_shift(self, value):
        self._flags[0] = bool(value)

    def result_of(self, flag, iterations, seconds, z):
        """The :class:`SolveResult` of a solve made by compiled code (``flag``: OSQP's status value; the status read
        from OSQP's info as :meth:`_solve_core` reads it), its ``iterations``, the time, and ``z`` (used if usable)."""
        native = self._ext.info.status
        status = _osqp_status(native)
        return SolveResult(z if status in ("ok", "inaccurate") else None, status, iterations, seconds, native)

    def _check_combination(self):
        st = self.settings
        if st["eps_abs"] == 0 and st["eps_rel"] == 0:
            raise ValueError(f"{self.name}: solver_settings eps_abs and eps_rel are both 0: OSQP could never "
                             "terminate on its tolerances; give one of them > 0")

    def setup(self, form, g, lba, uba, z0=None):
        import osqp

        n = form.n
        # simple bounds become identity rows (only for variables that have one)
        bounded = np.flatnonzero(np.isfinite(form.lbx) | np.isfinite(form.ubx))
        self._nb = nb = bounded.size
        self._tv = tv = bool(getattr(form, "time_varying", False))
        if tv:
            # the re-linearised MPC: a fixed pattern (explicit zeros kept), values updated every step
            self._A_full = np.zeros((nb + form.m, n))
            self._A_full[np.arange(nb), bounded] = 1.0
            self._A_full[nb:] = form.Acon
            pat = np.zeros_like(self._A_full, dtype=bool)
            pat[np.arange(nb), bounded] = True
            pat[nb:] = form.A_pattern
            A, self._A_idx = _pattern_csc(self._A_full, pat)
            P, self._P_idx = _pattern_csc(form.H, np.triu(form.H_pattern))
            self._pending = None
            pos_ = np.full(n, -1)
            pos_[bounded] = np.arange(nb)
            self._tv_slack = np.flatnonzero((form.lbx == 0) & ~np.isfinite(form.ubx) & (np.asarray(form.g0) > 0))
            self._tv_slack_rows = pos_[self._tv_slack]
        else:
            ident = sp.csc_matrix((np.ones(nb), (np.arange(nb), bounded)), shape=(nb, n))
            A = sp.vstack([ident, sp.csc_matrix(form.Acon)], format="csc")
            P = sp.triu(sp.csc_matrix(form.H), format="csc")
        self._flags = np.zeros(2, dtype=np.intc)  # [can shift, last warm start] (see the properties)
        self._l = np.maximum(np.concatenate([form.lbx[bounded], lba]), -_INF)
        self._u = np.minimum(np.concatenate([form.ubx[bounded], uba]), _INF)
        settings = dict(self.settings)
        shift = settings.pop("shift_warm_start")
        lq = settings.pop("lq_warm_start")
        if not tv and osqp_capi.unavailable() is None:
            # OSQP's C functions called directly: the calls osqp.OSQP makes, without its pybind11 objects
            self._solver = self._ext = osqp_capi.Solver(P, g, A, self._l, self._u, settings)
        else:
            solver = osqp.OSQP()
            solver.setup(P=P, q=g, A=A, l=self._l, u=self._u, **settings)
            self._solver = solver
            self._ext = solver._solver  # the compiled solver: update_data_vec, warm_start, solve, info, solution
        self._form = form
        self._q0 = np.asarray(g)
        self._rho = float(settings["rho"])
        self._reset_rho = bool(settings["adaptive_rho"])
        # termination checked every iteration after the candidate (it is confirmed after one), every
        # ``check_termination`` iterations otherwise
        self._ct = int(settings["check_termination"])
        self._ct_now = self._ct
        pos = np.full(n, -1)  # OSQP row of each variable's bound (-1: none)
        pos[bounded] = np.arange(nb)
        # the candidate and the re-simulation are maps of constant matrices: not for a time-varying QP
        maps = _WarmStartMaps.of(form) if (lq or shift) and not tv else None
        self._maps = maps if maps is not None and maps.ok else None
        self._lq = bool(lq) and self._maps is not None
        if self._lq:
            mp = self._maps
            # OSQP rows of the candidate's multipliers: the equality rows, and the slacks' bounds
            self._y_eq_rows = nb + mp.eq_rows
            self._y_slack_rows = pos[mp.slack]
            self._y_slack_g = mp.slack
            self._y = np.zeros(A.shape[0])
            self._x = np.zeros(n)
        self._shift = None
        if shift and hasattr(form, "shift_indices"):
            zi, ri = form.shift_indices()
            # rows of the bounds follow their variables: row k is variable bounded[k]
            bi = pos[zi[bounded]]
            if np.all(bi >= 0):
                self._shift = (zi, np.concatenate([bi, nb + ri]))
        self._resim = shift and self._maps is not None and self._maps.resim is not None
        self._can_shift = False
        self.last_warm_start = None  # "lq", "shift" or "previous" after a solve
        if z0 is not None:  # a first guess (the controller passes the steady-state plan)
            # duals of that guess: only the slacks' bounds s >= 0 are active, with multiplier -g_s
            y0 = np.zeros(A.shape[0])
            slack_rows = np.flatnonzero(form.g0[bounded] > 0)
            y0[slack_rows] = -form.g0[bounded][slack_rows]
            self._ext.warm_start(np.asarray(z0, dtype=float), y0)

    def set_matrices(self, H=None, A=None):
        """New values of ``H`` and ``A`` (a time-varying form: same pattern), for the next solve.

        ``H`` is passed on only when the form says it changed (``form.H_changed``: the re-linearised MPC's
        terminal weight changes only with its target); OSQP then refactorises its KKT matrix.
        """
        if not self._tv:
            raise NotImplementedError("osqp: matrices of a constant QP form cannot change (set it up again)")
        Px = None
        if H is not None and getattr(self._form, "H_changed", True):
            Px = H[self._P_idx]
        Ax = None
        if A is not None:
            rows = getattr(self._form, "varying_rows", slice(None))  # the rows whose values can change
            self._A_full[self._nb:][rows] = A[rows]
            Ax = self._A_full[self._A_idx]
        self._pending = (Px, Ax)

    def vector_layout(self, form):
        """``[q (n) | l (nb + m) | u (nb + m)]``: the simple bounds as the first ``nb`` rows (constant), ``±1e30``
        for a missing bound (:meth:`~mimo_cmp.controllers.mpc.backends.QPBackend.vector_layout`)."""
        if getattr(form, "time_varying", False):
            return None
        n, m = form.n, form.m
        bounded = np.flatnonzero(np.isfinite(form.lbx) | np.isfinite(form.ubx))
        nb = bounded.size
        mp = _WarmStartMaps.of(form) if self.settings["lq_warm_start"] else None
        nc = mp.nF + mp.eq_rows.size if mp is not None and mp.ok else 0
        L = np.zeros((n + 2 * (nb + m) + nc, n + 2 * m))
        c = np.zeros(L.shape[0])
        L[np.arange(n), np.arange(n)] = 1.0
        c[n:n + nb] = np.maximum(form.lbx[bounded], -_INF)
        c[n + nb + m:n + 2 * nb + m] = np.minimum(form.ubx[bounded], _INF)
        for o, col, name, sign in ((n + nb, n, "lba0", -1), (n + 2 * nb + m, n + m, "uba0", +1)):
            fin = np.isfinite(np.asarray(getattr(form, name)))
            L[o + np.flatnonzero(fin), col + np.flatnonzero(fin)] = 1.0
            c[o + np.flatnonzero(~fin)] = sign * _INF
        if nc:  # the unconstrained candidate [z_F; lam] = K [-g_live; lba_live] (:meth:`_WarmStartMaps.candidate`)
            o = n + 2 * (nb + m)
            L[o:, mp.g_live] = -mp._K[:, :mp._ng]
            L[o:, n + mp.b_live] = mp._K[:, mp._ng:]
        return L, c

    def attach(self, buffer):
        n, nb, m = self._q0.size, self._nb, self._l.size - self._nb
        self._q_v = buffer[:n]
        self._l = buffer[n:n + nb + m]
        self._u = buffer[n + nb + m:n + 2 * (nb + m)]
        self._cand_v = self._cand_call = None
        o = n + 2 * (nb + m)
        if self._lq and buffer.size >= o + self._maps.nF + self._maps.eq_rows.size:
            # the candidate is computed by the controller's product too (vector_layout's last rows): the
            # dense map over the QP vectors (1 MB at N = 20) is not read in a step
            mp = self._maps
            self._cand_v = cand = buffer[o:o + mp.nF + mp.eq_rows.size]
            from mimo_cmp.controllers.mpc import kernels

            ck = kernels.osqp_candidate()
            if ck is not None:
                self._cand_call = ck.bind(cand, self._q_v, self._l[nb:], self._u[nb:], mp._fb, mp._fb_lo, mp._fb_hi,
                                          mp._Ain, mp.ineq_rows, mp.free, self._y_eq_rows, self._y_slack_rows,
                                          self._y_slack_g, self._x, self._y)

    def _solve_attached(self):
        t0 = time.perf_counter()
        nb = self._nb
        return self._solve_core(self._q_v, self._l[nb:], self._u[nb:], t0, self._cand_v)

    def _solve(self, g, lba, uba):
        t0 = time.perf_counter()
        nb = self._nb
        np.maximum(lba, -_INF, out=self._l[nb:])
        np.minimum(uba, _INF, out=self._u[nb:])
        return self._solve_core(g, lba, uba, t0)

    def _solve_core(self, g, lba, uba, t0, cand=None):
        """One solve on the vectors ``g``, ``lba``, ``uba`` (``cand``: the candidate ``[z_F; lam]`` already computed,
        or ``None``: computed here from the vectors)."""
        ext = self._ext
        how = "previous"
        if self._tv:
            if self._pending is not None:
                Px, Ax = self._pending
                ext.update_data_mat(P_x=Px, P_i=None, A_x=Ax, A_i=None)
                self._pending = None
            # the nominal plan and its states (they satisfy the model rows exactly), the duals shifted; before
            # a first solution, the duals of a plan that meets every limit: only the slacks' bounds s >= 0
            # active, with multiplier -g_s (the exact penalty) - then a plan that is already optimal (a held
            # equilibrium) is a fixed point of the ADMM iteration and comes back exactly
            sol = ext.solution
            if self._can_shift and self._shift is not None:
                y = sol.y[self._shift[1]]
            else:
                y = np.zeros(self._l.size)
                y[self._tv_slack_rows] = -g[self._tv_slack]
            ext.warm_start(np.array(self._form.primal_guess, dtype=float), y)
            how = "nominal"
        elif self._lq and self._candidate(g, lba, uba, cand):
            ext.warm_start(self._x, self._y)
            how = "lq"
        elif self._can_shift:
            zi, yi = self._shift
            sol = ext.solution
            x = sol.x[zi]
            if self._resim:
                self._maps.resimulate(x, lba)
            ext.warm_start(x, sol.y[yi])
            how = "shift"
        self.last_warm_start = how
        self._set_check(1 if how == "lq" else self._ct)
        ext.update_data_vec(q=g, l=self._l, u=self._u)
        ext.solve()
        info = ext.info
        if info.rho_updates and self._reset_rho:
            # a hard solve adapted rho: back to the nominal value for the next one
            ext.update_rho(self._rho)
        native = info.status
        status = _osqp_status(native)
        usable = status in ("ok", "inaccurate")
        self._can_shift = usable and self._shift is not None
        z = ext.solution.x if usable else None  # a fresh array on every access
        dt = time.perf_counter() - t0
        return SolveResult(z, status, int(info.iter), dt, native)

    def _set_check(self, ct):
        """Termination test every ``ct`` iterations (OSQP's settings updated only when it changes)."""
        if isinstance(self._ext, osqp_capi.Solver):  # (the setting itself: compiled code may change it too)
            st = self._ext.settings
            if ct != st.check_termination and self._ct > 0:
                st.check_termination = ct
                self._ext.update_settings(st)
            return
        if ct != self._ct_now and self._ct > 0:
            st = self._solver.settings
            st.check_termination = ct
            self._ext.update_settings(st)
            self._ct_now = ct

    def _candidate(self, g, lba, uba, cand=None):
        """Put the unconstrained candidate into ``self._x``, ``self._y``; whether it is feasible (``cand``: the
        candidate already computed, ``[z_F; lam]``; checked and written by compiled code where there is some)."""
        mp = self._maps
        if cand is None:
            xf, lam = mp.candidate(g, lba)
        elif self._cand_call is not None:
            return self._cand_call() == 1
        else:
            xf, lam = cand[:mp.nF], cand[mp.nF:]
        if not mp.feasible(xf, lba, uba):
            return False
        self._x[mp.free] = xf
        y = self._y
        y[self._y_eq_rows] = lam
        y[self._y_slack_rows] = -g[self._y_slack_g]
        return True


def _pattern_csc(dense, pattern):
    """``dense`` as a CSC matrix with exactly the entries of ``pattern`` (zeros kept), and their index.

    Returns
    -------
    M : scipy.sparse.csc_matrix
    idx : (rows, cols) tuple of int arrays
        ``dense[idx]`` are the values of ``M.data``, in its order (by column, then row).
    """
    cols, rows = np.nonzero(pattern.T)  # column-major: by column, then row
    indptr = np.concatenate([[0], np.cumsum(np.bincount(cols, minlength=dense.shape[1]))])
    M = sp.csc_matrix((dense[rows, cols].astype(float), rows.astype(np.int64), indptr), shape=dense.shape)
    return M, (rows, cols)


class _WarmStartMaps:
    """Linear maps of the QP vectors that give OSQP's warm starts (computed once per form).

    The variables split into the horizon-wide slacks ``S`` (lower bound 0, no
    upper bound, positive constant linear cost: the exact penalty) and the
    rest ``F``; the rows into equalities ``E`` (``lba = uba`` for every
    parameter: the model equations of the sparse form; none in the
    condensed form) and inequalities ``I``.

    *Candidate*: with ``s = 0`` and every row of ``I`` and every bound of
    ``F`` inactive the KKT conditions are linear::

        [H_FF  A_EF'] [z_F]   [-g_F ]
        [A_EF    0  ] [lam] = [ b_E ]

    so ``[z_F; lam]`` is one dense matrix (the inverse, restricted to the
    entries of ``g_F`` and ``b_E`` that can be nonzero) times the vector. If
    ``z`` satisfies the bounds of ``F`` and the rows ``I``, it is the optimum
    (the slacks' multipliers ``g_S > 0`` have the right sign), with
    multipliers ``lam`` on ``E``, ``-g_S`` on ``s >= 0`` and 0 elsewhere.

    *Re-simulation* (forms with model equations: ``rows["model"]`` and
    states ``X = z[nU : nU + nX]``): the states of a shifted plan are
    recomputed from the equalities, ``X = A_EX^-1 (b_E - A_EU U)``, so the
    warm start satisfies the model exactly from the new initial state.
    """

    def __init__(self, form):
        n = form.n
        self.ok = False
        self.resim = None
        g0 = np.asarray(form.g0)
        G = getattr(form, "G", None)
        g_dep = np.any(G != 0, axis=1) if G is not None else np.ones(n, bool)
        slack = (form.lbx == 0) & ~np.isfinite(form.ubx) & (g0 > 0) & ~g_dep
        self.slack = np.flatnonzero(slack)
        self.free = np.flatnonzero(~slack)
        Ac = np.asarray(form.Acon)
        rows = getattr(form, "rows", {})
        eq = rows.get("model")
        self.eq_rows = np.arange(eq.start, eq.stop) if eq is not None else np.zeros(0, int)
        is_eq = np.zeros(form.m, bool)
        is_eq[self.eq_rows] = True
        self.ineq_rows = np.flatnonzero(~is_eq)
        F, E = self.free, self.eq_rows
        if E.size and np.any(Ac[np.ix_(E, self.slack)] != 0):
            return  # equalities that involve the slacks: no candidate
        nF, nE = F.size, E.size
        K = np.zeros((nF + nE, nF + nE))
        K[:nF, :nF] = form.H[np.ix_(F, F)]
        K[nF:, :nF] = Ac[np.ix_(E, F)]
        K[:nF, nF:] = Ac[np.ix_(E, F)].T
        # entries of g_F and b_E that can be nonzero (the others are structurally 0 for every parameter)
        self.g_live = F[g_dep[F] | (g0[F] != 0)]
        Lm, lba0 = getattr(form, "Lm", None), getattr(form, "lba0", None)
        if E.size and Lm is not None:
            self.b_live = E[np.any(Lm[E] != 0, axis=1) | (lba0[E] != 0)]
        else:
            self.b_live = E
        cols = np.concatenate([np.searchsorted(F, self.g_live), nF + np.searchsorted(E, self.b_live)])
        # the columns of K^-1 that multiply those entries (one LU, no full inverse)
        rhs = np.zeros((nF + nE, cols.size))
        rhs[cols, np.arange(cols.size)] = 1.0
        try:
            with warnings.catch_warnings():  # a singular K is handled below, not warned about
                warnings.simplefilter("ignore", scipy.linalg.LinAlgWarning)
                lu = scipy.linalg.lu_factor(K, check_finite=False)
        except (np.linalg.LinAlgError, ValueError):
            return
        d = np.abs(np.diag(lu[0]))
        if not np.all(np.isfinite(d)) or d.min() <= 1e-13 * d.max():
            return  # singular (e.g. a weight of zero leaves a free direction): no candidate
        Kc = scipy.linalg.lu_solve(lu, rhs, check_finite=False)
        if not np.all(np.isfinite(Kc)) or np.abs(K @ Kc - rhs).max() > 1e-8 * max(1.0, np.abs(Kc).max()):
            return
        self._K = np.ascontiguousarray(Kc)
        self._sign = np.concatenate([-np.ones(self.g_live.size), np.ones(self.b_live.size)])
        self._v = np.empty(cols.size)
        self._ng = self.g_live.size
        self.nF = nF
        # feasibility: bounds of F, and the inequality rows (on F only: s = 0)
        fb = np.isfinite(form.lbx[F]) | np.isfinite(form.ubx[F])
        self._fb = np.flatnonzero(fb)
        self._fb_lo, self._fb_hi = form.lbx[F][fb], form.ubx[F][fb]
        self._Ain = sp.csr_matrix(Ac[np.ix_(self.ineq_rows, F)])
        nr = self._fb.size + self.ineq_rows.size
        self._r, self._lo, self._hi = np.empty(nr), np.empty(nr), np.empty(nr)
        self._lo[:self._fb.size], self._hi[:self._fb.size] = self._fb_lo, self._fb_hi
        self.ok = True
        if E.size and hasattr(form, "nU"):
            nU, nX = form.nU, E.size
            X = np.arange(nU, nU + nX)
            AX, AU = Ac[np.ix_(E, X)], Ac[np.ix_(E, np.arange(nU))]
            if np.all(np.isin(X, F)) and np.linalg.cond(AX) < 1e12:
                AXi = np.linalg.inv(AX)
                # X = AXi b_E(live) - AXi AU U
                self.resim = (slice(nU, nU + nX), nU, self.b_live,
                              np.ascontiguousarray(np.hstack([AXi[:, np.searchsorted(E, self.b_live)], -AXi @ AU])))
                self._rv = np.empty(self.b_live.size + nU)

    @classmethod
    def of(cls, form):
        """The maps of ``form``, computed on first use and cached on the form (shared by batch members)."""
        maps = form.__dict__.get("_osqp_warm_start_maps")
        if maps is None:
            maps = cls(form)
            form.__dict__["_osqp_warm_start_maps"] = maps
        return maps

    def candidate(self, g, lba):
        """``z_F`` (nF,) and the equality multipliers (nE,) of the unconstrained candidate."""
        v = self._v
        ng = self._ng
        g.take(self.g_live, out=v[:ng])
        np.negative(v[:ng], out=v[:ng])
        lba.take(self.b_live, out=v[ng:])
        out = self._K @ v
        return out[:self.nF], out[self.nF:]

    def feasible(self, xf, lba, uba):
        """Whether ``z`` (``z_F = xf``, ``s = 0``) satisfies every bound and inequality row."""
        r, lo, hi = self._r, self._lo, self._hi
        nfb = self._fb.size
        xf.take(self._fb, out=r[:nfb])
        r[nfb:] = self._Ain @ xf
        ri = self.ineq_rows
        lba.take(ri, out=lo[nfb:])
        uba.take(ri, out=hi[nfb:])
        # feasible: lo <= r <= hi everywhere (a NaN anywhere makes a comparison false: infeasible)
        return bool(np.greater_equal(r, lo).all() and np.less_equal(r, hi).all())

    def resimulate(self, x, lba):
        """Replace the states of ``x`` (n,) in place by the model's response to its commands from ``lba``."""
        sX, nU, b_live, M = self.resim
        v = self._rv
        nb = b_live.size
        lba.take(b_live, out=v[:nb])
        v[nb:] = x[:nU]
        x[sX] = M @ v
