r"""DAQP's C interface without its Python wrapper: one least-distance problem set up once, re-solved in place.

The linear MPC's DAQP backend (:mod:`~mimo_cmp.controllers.mpc.daqp_backend`, least-distance mode) gives DAQP
only new bounds every step. Through ``daqp.Model`` that is two Python calls per step (``update`` with keyword
arrays, ``solve``, which builds an info dictionary and copies the solution and the 370 multipliers): about as
long as DAQP's own solve. The ``daqp`` wheel's extension module exports DAQP's C functions
(``setup_daqp_main``, ``daqp_update_ldp``, ``daqp_solve``, the allocation and free functions), so this module
calls them directly (:mod:`ctypes`), and the compiled step of the linear MPC
(:func:`~mimo_cmp.controllers.mpc.kernels.linear_stepper`) calls ``daqp_update_ldp`` and ``daqp_solve`` from C.
The sequence of calls is the one ``daqp.Model`` makes (``setup`` with DAQP's default settings, then the
settings, then per step ``update(bupper, blower)``: ``daqp_update_ldp(DAQP_UPDATE_d)``, and ``daqp_solve``),
on the same data, so the solutions are the same bits (``tests/test_daqp_capi.py``).

What it relies on, and how that is checked before it is used:

* the public structs of DAQP's C API, ``DAQPProblem``, ``DAQPSettings`` and ``DAQPResult`` (DAQP's
  ``types.h``/``api.h``, the same declarations as its own Cython binding ``daqp.pxd``), declared here for the
  DAQP versions in :data:`TESTED_VERSIONS` only;
* the workspace ``DAQPWorkspace`` kept opaque: a zeroed block much larger than the struct, filled only by
  DAQP's functions. The one field read here is the settings pointer, found by letting
  ``allocate_daqp_settings`` write it into a zeroed block (the only word that function writes);
* a self-test once per process: a small least-distance problem solved here and by ``daqp.solve`` must give
  the same exit flag, iterations and solution bits.

If any of this fails (another DAQP version, symbols missing, the self-test), or with ``MIMO_CMP_DAQP_CAPI=0``,
:func:`unavailable` says why and the backend uses ``daqp.Model`` (the same numbers, slower): the manifests
record which (``DAQPBackend.describe()["interface"]``).
"""

from __future__ import annotations

import ctypes
import functools
import os
import weakref

import numpy as np

from mimo_cmp.controllers.mpc.cbind import bind_functions, version_refusal

__all__ = ["TESTED_VERSIONS", "LDPWorkspace", "unavailable"]

#: DAQP versions whose C structs are declared here (prefixes of ``daqp.__version__``-like strings)
TESTED_VERSIONS = ("0.11.",)
#: ``DAQP_UPDATE_d`` (DAQP's constants.h): new bounds
UPDATE_D = 8
#: bytes of the opaque workspace (DAQP 0.11's ``DAQPWorkspace`` is about 340)
_WORK_BYTES = 4096

_c_int, _c_double, _ptr = ctypes.c_int, ctypes.c_double, ctypes.c_void_p


class _Problem(ctypes.Structure):
    """DAQP's ``DAQPProblem``."""

    _fields_ = [("n", _c_int), ("m", _c_int), ("ms", _c_int), ("H", _ptr), ("f", _ptr), ("A", _ptr),
                ("bupper", _ptr), ("blower", _ptr), ("sense", _ptr), ("break_points", _ptr), ("nh", _c_int),
                ("problem_type", _c_int)]


class _Settings(ctypes.Structure):
    """DAQP's ``DAQPSettings``."""

    _fields_ = ([(k, _c_double) for k in ("primal_tol", "dual_tol", "zero_tol", "pivot_tol", "progress_tol")]
                + [("cycle_tol", _c_int), ("iter_limit", _c_int)]
                + [(k, _c_double) for k in ("fval_bound", "eps_prox", "eta_prox", "rho_soft", "rel_subopt",
                                            "abs_subopt", "sing_tol", "refactor_tol", "time_limit", "w_soft")]
                + [("eq_reduction", _c_int), ("presolve", _c_int)])


class _Result(ctypes.Structure):
    """DAQP's ``DAQPResult``."""

    _fields_ = [("x", _ptr), ("lam", _ptr), ("fval", _c_double), ("soft_slack", _c_double), ("exitflag", _c_int),
                ("iter", _c_int), ("nodes", _c_int), ("solve_time", _c_double), ("setup_time", _c_double)]


_FUNCTIONS = {  # name: (restype, argtypes)
    "allocate_daqp_settings": (None, [_ptr]),
    "setup_daqp_main": (_c_int, [_ptr, _ptr, _ptr, _c_int]),
    "daqp_update_ldp": (_c_int, [_c_int, _ptr, _ptr]),
    "daqp_solve": (None, [_ptr, _ptr]),
    "free_daqp_workspace": (None, [_ptr]),
    "free_daqp_ldp": (None, [_ptr]),
}


@functools.lru_cache(maxsize=1)
def _binding():
    """``(library, settings offset, None)`` or ``(None, None, reason)``; the self-test included."""
    try:
        import daqp
    except ImportError:
        return None, None, "daqp is not installed"
    why = version_refusal("daqp", TESTED_VERSIONS)
    if why:
        return None, None, why
    try:
        lib = bind_functions(daqp.__file__, _FUNCTIONS)
    except (OSError, AttributeError) as exc:
        return None, None, f"daqp's C functions are not reachable: {exc}"
    block = ctypes.create_string_buffer(_WORK_BYTES)
    lib.allocate_daqp_settings(block)
    words = np.frombuffer(block.raw, dtype=np.uint64)
    written = np.flatnonzero(words)
    if written.size != 1:
        return None, None, "allocate_daqp_settings did not write exactly one pointer: unknown workspace layout"
    offset = int(written[0]) * 8
    libc = ctypes.CDLL(None)
    libc.free.argtypes, libc.free.restype = [_ptr], None
    libc.free(int(words[written[0]]))  # the settings that allocate_daqp_settings made for the probe
    why = _self_test(lib, offset)
    if why:
        return None, None, why
    return lib, offset, None


def _self_test(lib, offset):
    """A small least-distance problem through this binding and through ``daqp.solve``: the same bits, or why not."""
    import daqp

    rng = np.random.default_rng(7)
    n, m = 6, 14
    M = rng.standard_normal((m, n))
    bu = rng.uniform(-1.0, 0.5, m)
    bl = bu - rng.uniform(0.5, 2.0, m)
    bl[::4] = -1e30
    settings = {"primal_tol": 1e-6, "dual_tol": 1e-12, "iter_limit": 1000, "eps_prox": 0.0}
    try:
        ws = LDPWorkspace(M, bu, bl, settings, _lib=(lib, offset))
        flag, it = ws.solve()
        w = ws.w.copy()
        ref, _, rflag, info = daqp.solve(np.eye(n), np.zeros(n), M, bu.copy(), bl.copy(), **settings)
    except Exception as exc:  # noqa: BLE001 - any failure disables the binding, with the reason
        return f"self-test failed: {type(exc).__name__}: {exc}"
    if flag != rflag or it != info["iterations"] or not np.array_equal(w, np.asarray(ref)):
        return "self-test failed: DAQP through its C functions and through daqp.solve disagree"
    return None


def unavailable():
    """Why the C interface cannot be used here (a sentence), or ``None`` if it can."""
    if os.environ.get("MIMO_CMP_DAQP_CAPI", "").strip() == "0":
        return "disabled (MIMO_CMP_DAQP_CAPI=0)"
    return _binding()[2]


class LDPWorkspace:
    """DAQP set up on the least-distance problem ``min 0.5 |w|^2, bl <= M w <= bu`` (DAQP's ``H = I``, no ``f``).

    Parameters
    ----------
    M : (m, n) array_like
        The constraint rows (copied).
    bu, bl : (m,) array_like
        The bounds for the setup (copied; ``±1e30``: no bound).
    settings : dict
        DAQP settings (names of ``DAQPSettings``), written after the setup as ``daqp.Model`` does.

    Attributes
    ----------
    w : (n,) ndarray
        The solution of the last :meth:`solve`.
    lam : (m,) ndarray
        Its multipliers.

    Raises
    ------
    RuntimeError
        The C interface is unavailable (:func:`unavailable`) or DAQP's setup failed.
    """

    def __init__(self, M, bu, bl, settings, *, _lib=None):
        lib, offset = _lib if _lib is not None else _binding()[:2]
        if lib is None:
            raise RuntimeError(f"DAQP's C interface is unavailable: {unavailable()}")
        self._lib = lib
        M = np.ascontiguousarray(M, dtype=float)
        m, n = M.shape
        self._H = np.eye(n)
        self._M = M
        self._sense = np.zeros(m, dtype=np.intc)
        self._bu = np.array(bu, dtype=float)
        self._bl = np.array(bl, dtype=float)
        if self._bu.shape != (m,) or self._bl.shape != (m,):
            raise ValueError(f"bounds must have shape ({m},), got {self._bu.shape} and {self._bl.shape}")
        self.w = np.zeros(n)
        self.lam = np.zeros(m)
        self.qp = _Problem(n, m, 0, self._H.ctypes.data, None, M.ctypes.data, self._bu.ctypes.data,
                           self._bl.ctypes.data, self._sense.ctypes.data, None, 0, 0)
        self.res = _Result(self.w.ctypes.data, self.lam.ctypes.data)
        self.work = ctypes.create_string_buffer(_WORK_BYTES)
        self._bounds = (self._bu, self._bl)
        lib.allocate_daqp_settings(self.work)
        flag = lib.setup_daqp_main(ctypes.byref(self.qp), self.work, None, 0)
        if flag < 0:
            raise RuntimeError(f"DAQP setup failed with exit flag {flag}")
        self._finalizer = weakref.finalize(self, _free, lib, self.work)
        st = _Settings.from_address(_ptr.from_buffer(self.work, offset).value)
        names = {f[0] for f in _Settings._fields_}
        for k, v in settings.items():
            if k not in names:
                raise ValueError(f"unknown DAQP setting {k!r}")
            setattr(st, k, v)

    def point(self, bu, bl):
        """Read the bounds of the following solves from ``bu``, ``bl`` ((m,) float64, contiguous; kept alive)."""
        m = self.qp.m
        for a in (bu, bl):
            if a.dtype != np.float64 or a.shape != (m,) or not a.flags.c_contiguous:
                raise ValueError(f"bounds must be contiguous float64 arrays of shape ({m},)")
        self._bounds = (bu, bl)
        self.qp.bupper, self.qp.blower = bu.ctypes.data, bl.ctypes.data

    def solve(self):
        """New bounds from the arrays of :meth:`point`, and a solve warm-started from the last active set.

        Returns
        -------
        exitflag, iterations : int
            DAQP's exit flag (1 optimal, 2 soft optimal, < 0 failure) and its iterations; the solution in
            :attr:`w`.
        """
        flag = self._lib.daqp_update_ldp(UPDATE_D, self.work, ctypes.byref(self.qp))
        if flag < 0:
            return int(flag), 0
        self._lib.daqp_solve(ctypes.byref(self.res), self.work)
        return int(self.res.exitflag), int(self.res.iter)

    def addresses(self):
        """``(work, qp, res, daqp_update_ldp, daqp_solve)`` as integers, for compiled code (valid while this lives)."""
        fn = ctypes.cast
        return (ctypes.addressof(self.work), ctypes.addressof(self.qp), ctypes.addressof(self.res),
                fn(self._lib.daqp_update_ldp, _ptr).value, fn(self._lib.daqp_solve, _ptr).value)


def _free(lib, work):
    lib.free_daqp_workspace(work)
    lib.free_daqp_ldp(work)
