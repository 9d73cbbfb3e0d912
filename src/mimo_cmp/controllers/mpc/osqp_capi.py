r"""OSQP's C interface without its Python wrapper: one solver set up through ``osqp_setup``, re-solved in place.

The linear MPC's OSQP backend (:mod:`~mimo_cmp.controllers.mpc.osqp_backend`) calls OSQP four or five times a step
(a warm start, new vectors, the solve, its info and its solution). Through the ``osqp`` package's pybind11 objects
each call converts its arrays and builds Python objects: 20-30 µs of a 130 µs step on this machine. The package's
extension module exports OSQP's C API (``osqp_setup``, ``osqp_warm_start``, ``osqp_update_data_vec``,
``osqp_solve``, ``osqp_update_rho``, ``osqp_update_settings``, ``osqp_cleanup``), so this module calls them
directly (:mod:`ctypes`), and the linear MPC's compiled OSQP step
(:func:`~mimo_cmp.controllers.mpc.kernels.osqp_stepper`) calls them from C. The calls are the ones ``osqp.OSQP``
makes (``osqp_set_default_settings``, the settings, ``osqp_setup``, ``osqp_update_rho`` with the given ``rho``;
then per step the same three or four calls), on the same data, so the solutions are the same bits
(``tests/test_osqp_capi.py``).

What it relies on, and how that is checked before it is used:

* the public structs of OSQP's C API (``OSQPCscMatrix``, ``OSQPSettings``, ``OSQPInfo``, ``OSQPSolution``,
  ``OSQPSolver``, its ``osqp_api_types.h``, shipped in the package's ``codegen_src``) declared here for the OSQP
  versions in :data:`TESTED_VERSIONS` and the build's integer and float types (``OSQP_USE_LONG``,
  ``OSQP_USE_FLOAT`` of the extension: ``int`` and ``double`` only);
* the layout of ``OSQPSettings`` (packed or not, a build option): chosen by letting ``osqp_set_default_settings``
  fill a zeroed block and comparing every field with the extension's own ``OSQPSettings`` defaults;
* a self-test once per process: a small QP solved here and by ``osqp.OSQP`` (cold, then warm-started with new
  vectors) must give the same status, iterations and solution bits.

If any of this fails, or with ``MIMO_CMP_OSQP_CAPI=0``, :func:`unavailable` says why and the backend uses
``osqp.OSQP`` (the same numbers, slower): ``OSQPBackend.describe()["interface"]`` records which.
"""

from __future__ import annotations

import ctypes
import functools
import os
import weakref

import numpy as np

from mimo_cmp.controllers.mpc.cbind import bind_functions, version_refusal

__all__ = ["TESTED_VERSIONS", "Solver", "unavailable"]

#: OSQP versions whose C structs are declared here (prefixes of the package version)
TESTED_VERSIONS = ("1.1.",)
#: ``OSQP_SOLVED``, ``OSQP_SOLVED_INACCURATE`` (osqp_api_constants.h)
SOLVED, SOLVED_INACCURATE = 1, 2

_i, _d, _p = ctypes.c_int, ctypes.c_double, ctypes.c_void_p

_SETTINGS_FIELDS = [
    ("device", _i), ("linsys_solver", _i), ("allocate_solution", _i), ("verbose", _i), ("profiler_level", _i),
    ("warm_starting", _i), ("scaling", _i), ("polishing", _i), ("rho", _d), ("rho_is_vec", _i), ("sigma", _d),
    ("alpha", _d), ("cg_max_iter", _i), ("cg_tol_reduction", _i), ("cg_tol_fraction", _d), ("cg_precond", _i),
    ("adaptive_rho", _i), ("adaptive_rho_interval", _i), ("adaptive_rho_fraction", _d),
    ("adaptive_rho_tolerance", _d), ("max_iter", _i), ("eps_abs", _d), ("eps_rel", _d), ("eps_prim_inf", _d),
    ("eps_dual_inf", _d), ("scaled_termination", _i), ("check_termination", _i), ("check_dualgap", _i),
    ("time_limit", _d), ("delta", _d), ("polish_refine_iter", _i)]
_SETTING_TYPES = dict(_SETTINGS_FIELDS)


class _Settings(ctypes.Structure):
    """``OSQPSettings``, natural alignment."""

    _fields_ = _SETTINGS_FIELDS


class _PackedSettings(ctypes.Structure):
    """``OSQPSettings`` built with ``OSQP_PACK_SETTINGS``."""

    _pack_ = 1
    _fields_ = _SETTINGS_FIELDS


class _Csc(ctypes.Structure):
    """``OSQPCscMatrix``."""

    _fields_ = [("m", _i), ("n", _i), ("p", _p), ("i", _p), ("x", _p), ("nzmax", _i), ("nz", _i), ("owned", _i)]


class Info(ctypes.Structure):
    """``OSQPInfo``: read in place after a solve (``status`` as text, ``status_val``, ``iter``, ``rho_updates``, ...)."""

    _fields_ = ([("_status", ctypes.c_char * 32), ("status_val", _i), ("status_polish", _i)]
                + [(k, _d) for k in ("obj_val", "dual_obj_val", "prim_res", "dual_res", "duality_gap")]
                + [("iter", _i), ("rho_updates", _i)]
                + [(k, _d) for k in ("rho_estimate", "setup_time", "solve_time", "update_time", "polish_time",
                                     "run_time", "primdual_int", "rel_kkt_error")])

    @property
    def status(self) -> str:
        """The status as OSQP writes it (``"solved"``, ``"maximum iterations reached"``, ...)."""
        return self._status.decode()


class _Solution(ctypes.Structure):
    _fields_ = [("x", _p), ("y", _p), ("prim_inf_cert", _p), ("dual_inf_cert", _p)]


class _SolverStruct(ctypes.Structure):
    _fields_ = [("settings", _p), ("solution", _p), ("info", _p), ("work", _p)]


_FUNCTIONS = {  # name: (restype, argtypes)
    "osqp_set_default_settings": (None, [_p]),
    "osqp_setup": (_i, [_p, _p, _p, _p, _p, _p, _i, _i, _p]),
    "osqp_solve": (_i, [_p]),
    "osqp_warm_start": (_i, [_p, _p, _p]),
    "osqp_update_data_vec": (_i, [_p, _p, _p, _p]),
    "osqp_update_rho": (_i, [_p, _d]),
    "osqp_update_settings": (_i, [_p, _p]),
    "osqp_cleanup": (_i, [_p]),
}


@functools.lru_cache(maxsize=1)
def _binding():
    """``(library, settings struct class, None)`` or ``(None, None, reason)``; the self-test included."""
    try:
        from osqp import ext_builtin as ext
    except ImportError:
        return None, None, "osqp (with its built-in extension) is not installed"
    why = version_refusal("osqp", TESTED_VERSIONS)
    if why:
        return None, None, why
    if getattr(ext, "OSQP_USE_LONG", 1) or getattr(ext, "OSQP_USE_FLOAT", 1):
        return None, None, "this osqp build uses long integers or single precision: not declared here"
    try:
        lib = bind_functions(ext.__file__, _FUNCTIONS)
    except (OSError, AttributeError) as exc:
        return None, None, f"osqp's C functions are not reachable: {exc}"
    ref = ext.OSQPSettings()
    ext.osqp_set_default_settings(ref)
    block = ctypes.create_string_buffer(1024)
    lib.osqp_set_default_settings(block)
    layout = None
    for cls in (_Settings, _PackedSettings):
        st = cls.from_buffer(block)
        if all(int(getattr(st, k)) == int(getattr(ref, k)) if t is _i else getattr(st, k) == getattr(ref, k)
               for k, t in _SETTINGS_FIELDS if hasattr(ref, k)):
            layout = cls
            break
    if layout is None:
        return None, None, "OSQPSettings: neither layout declared here matches the extension's defaults"
    why = _self_test(lib, layout)
    if why:
        return None, None, why
    return lib, layout, None


def _self_test(lib, layout):
    """A small QP through this binding and through ``osqp.OSQP`` (a cold solve, then a warm-started one with new
    vectors): the same bits, or why not."""
    import osqp
    import scipy.sparse as sp

    rng = np.random.default_rng(11)
    n, m = 6, 9
    G = rng.standard_normal((n, n))
    P = sp.triu(sp.csc_matrix(G @ G.T + np.eye(n)), format="csc")
    A = sp.csc_matrix(np.vstack([np.eye(n), rng.standard_normal((m - n, n))]))
    q, q2 = rng.standard_normal(n), rng.standard_normal(n)
    l, u = -rng.uniform(0.1, 1.0, m), rng.uniform(0.1, 1.0, m)
    l[2] = -1e30
    settings = {"eps_abs": 1e-5, "eps_rel": 0.0, "rho": 0.05, "polishing": False, "verbose": False,
                "check_termination": 5, "adaptive_rho": True, "adaptive_rho_interval": 25}
    try:
        mine = Solver(P, q, A, l, u, settings, _lib=(lib, layout))
        ref = osqp.OSQP()
        ref.setup(P=P, q=q, A=A, l=l, u=u, **settings)
        out = []
        for s in (mine, ref._solver):
            s.solve()
            first = (s.info.status_val, s.info.iter, s.solution.x.copy(), s.solution.y.copy())
            s.warm_start(first[2] * 0.5, first[3] * 0.5)
            s.update_data_vec(q=q2, l=l, u=u)
            s.solve()
            out.append((first, (s.info.status_val, s.info.iter, s.solution.x.copy(), s.solution.y.copy())))
    except Exception as exc:  # noqa: BLE001 - any failure disables the binding, with the reason
        return f"self-test failed: {type(exc).__name__}: {exc}"
    for a, b in zip(*out):
        if a[0] != int(b[0]) or a[1] != b[1] or not (np.array_equal(a[2], b[2]) and np.array_equal(a[3], b[3])):
            return "self-test failed: OSQP through its C functions and through osqp.OSQP disagree"
    return None


def unavailable():
    """Why the C interface cannot be used here (a sentence), or ``None`` if it can."""
    if os.environ.get("MIMO_CMP_OSQP_CAPI", "").strip() == "0":
        return "disabled (MIMO_CMP_OSQP_CAPI=0)"
    return _binding()[2]


class _SolutionView:
    """``solution.x``, ``solution.y``: fresh copies, as the pybind11 object gives them."""

    __slots__ = ("_x", "_y")

    def __init__(self, x, y):
        self._x, self._y = x, y

    @property
    def x(self):
        return self._x.copy()

    @property
    def y(self):
        return self._y.copy()


class Solver:
    """OSQP set up on ``min 0.5 z'Pz + q'z, l <= A z <= u`` through its C functions.

    The methods are those of the pybind11 solver object the ``osqp`` package wraps (``warm_start``,
    ``update_data_vec``, ``solve``, ``update_rho``, ``update_settings``, ``info``, ``solution``, ``settings``), so
    :class:`~mimo_cmp.controllers.mpc.osqp_backend.OSQPBackend` calls either in the same way.

    Parameters
    ----------
    P : scipy.sparse matrix (n, n)
        The Hessian's upper triangle (CSC; copied by OSQP).
    q : (n,) array_like
    A : scipy.sparse matrix (m, n)
        The constraint rows (CSC).
    l, u : (m,) array_like
        Bounds (``±1e30``: none; OSQP clips to its infinity).
    settings : dict
        OSQP settings (names of ``OSQPSettings``), over OSQP's defaults as ``osqp.OSQP.setup`` writes them; a
        given ``rho`` is also passed to ``osqp_update_rho`` after the setup, as ``osqp.OSQP.setup`` does.

    Raises
    ------
    RuntimeError
        The C interface is unavailable (:func:`unavailable`) or OSQP's setup failed.
    ValueError
        An unknown setting, or arrays of the wrong size.
    """

    def __init__(self, P, q, A, l, u, settings, *, _lib=None):
        import scipy.sparse as sp

        lib, layout = _lib if _lib is not None else _binding()[:2]
        if lib is None:
            raise RuntimeError(f"OSQP's C interface is unavailable: {unavailable()}")
        self._lib = lib
        P, A = sp.csc_matrix(P), sp.csc_matrix(A)
        n, m = P.shape[0], A.shape[0]
        if P.shape != (n, n) or A.shape[1] != n:
            raise ValueError(f"P must be square and A have {n} columns, got {P.shape} and {A.shape}")
        if sp.tril(P, -1).nnz:
            P = sp.triu(P, format="csc")
        mats = []
        for M in (P, A):
            M = M.copy()
            if not M.has_sorted_indices:
                M.sort_indices()
            ip, ix = M.indptr.astype(np.intc), M.indices.astype(np.intc)
            x = np.ascontiguousarray(M.data, dtype=float)
            csc = _Csc(M.shape[0], M.shape[1], ip.ctypes.data, ix.ctypes.data, x.ctypes.data, M.nnz, -1, 0)
            mats.append((csc, ip, ix, x))
        vecs = [np.ascontiguousarray(v, dtype=float) for v in (q, l, u)]
        if vecs[0].shape != (n,) or vecs[1].shape != (m,) or vecs[2].shape != (m,):
            raise ValueError(f"q must have shape ({n},), l and u ({m},)")
        vecs[1] = np.maximum(vecs[1], -1e30)
        vecs[2] = np.minimum(vecs[2], 1e30)
        st = layout()
        lib.osqp_set_default_settings(ctypes.byref(st))
        for k, v in settings.items():
            if k not in _SETTING_TYPES:
                raise ValueError(f"unknown OSQP setting {k!r}")
            setattr(st, k, int(v) if _SETTING_TYPES[k] is _i else float(v))
        handle = _p()
        flag = lib.osqp_setup(ctypes.byref(handle), ctypes.byref(mats[0][0]), vecs[0].ctypes.data,
                              ctypes.byref(mats[1][0]), vecs[1].ctypes.data, vecs[2].ctypes.data, m, n,
                              ctypes.byref(st))
        if flag != 0 or not handle.value:
            raise RuntimeError(f"OSQP setup failed with error {flag}")
        self.handle = int(handle.value)
        self._finalizer = weakref.finalize(self, lib.osqp_cleanup, self.handle)
        self.n, self.m = n, m
        s = _SolverStruct.from_address(self.handle)
        self.settings = layout.from_address(s.settings)
        self.info = Info.from_address(s.info)
        sol = _Solution.from_address(s.solution)
        self._x = np.ctypeslib.as_array(ctypes.cast(sol.x, ctypes.POINTER(_d)), shape=(n,))
        self._y = np.ctypeslib.as_array(ctypes.cast(sol.y, ctypes.POINTER(_d)), shape=(m,))
        self.solution = _SolutionView(self._x, self._y)
        if "rho" in settings:
            self.update_rho(settings["rho"])

    def _check(self, flag, what):
        if flag != 0:
            raise RuntimeError(f"osqp_{what} failed with error {flag}")

    @staticmethod
    def _vec(a, size):
        if a is None:
            return None
        if a.dtype != np.float64 or a.shape != (size,) or not a.flags.c_contiguous:
            raise ValueError(f"expected a contiguous float64 array of shape ({size},), got {a.dtype} {a.shape}")
        return a.ctypes.data

    def warm_start(self, x=None, y=None):
        """Primal ``x`` (n,) and dual ``y`` (m,) start of the next solve (``None``: kept)."""
        self._check(self._lib.osqp_warm_start(self.handle, self._vec(x, self.n), self._vec(y, self.m)), "warm_start")

    def update_data_vec(self, q=None, l=None, u=None):
        """New ``q`` (n,), ``l``, ``u`` (m,) (``None``: kept)."""
        self._check(self._lib.osqp_update_data_vec(self.handle, self._vec(q, self.n), self._vec(l, self.m),
                                                   self._vec(u, self.m)), "update_data_vec")

    def solve(self):
        """Solve; the outcome in :attr:`info`, the solution in :attr:`solution`."""
        self._check(self._lib.osqp_solve(self.handle), "solve")

    def update_rho(self, rho):
        self._check(self._lib.osqp_update_rho(self.handle, float(rho)), "update_rho")

    def update_settings(self, settings):
        """Copy ``settings`` (this solver's :attr:`settings`, changed in place) into the solver, as OSQP checks them."""
        self._check(self._lib.osqp_update_settings(self.handle, ctypes.byref(settings)), "update_settings")

    def addresses(self):
        """``(solver, osqp_warm_start, osqp_update_data_vec, osqp_solve, osqp_update_rho)`` as integers, for compiled
        code (valid while this object lives)."""
        fn = ctypes.cast
        lib = self._lib
        return (self.handle, fn(lib.osqp_warm_start, _p).value, fn(lib.osqp_update_data_vec, _p).value,
                fn(lib.osqp_solve, _p).value, fn(lib.osqp_update_rho, _p).value)
