r"""Compiled kernels of the real-time NMPC's preparation: hand-written C that calls SciPy's BLAS, or NumPy.

The condensing recursion of the real-time NMPC with move blocking
(:meth:`~mimo_cmp.controllers.mpc.rti.RTINMPC._prepare`) is one small matrix product per stage: about 20
products of ``(k x 19) (19 x 19)``, each a few microseconds of arithmetic and as many again of Python's
call overhead. :func:`condenser` compiles it once per machine (:func:`mimo_cmp.codegen.compile_source`)
into a C loop that calls the same ``dgemm`` as ``scipy.linalg.blas`` (:func:`mimo_cmp.codegen.blas_pointer`),
so that the whole recursion is one call with the numbers of the NumPy loop, bit for bit
(``tests/test_rti.py``). Without a compiler (or with ``MIMO_CMP_NO_COMPILE=1``) :func:`condenser` returns
``None`` and the controller runs :func:`condense_numpy`, the same recursion one SciPy call per stage.

The recursion, with ``St[j]`` the transposed sensitivity of the state ``X_j`` to the QP's parameters
``[dx0; dd; 1; Z]`` (``(w, nx)``; ``Z`` the blocks' commands)::

    St[j + 1] = 0, then  St[j + 1][nx:cu] = E_j,  St[j + 1][cu + 4 b_j : cu + 4 b_j + 4] = B_j'
    St[j + 1][:k_j] += St[j][:k_j] A_j'                        (j = 0 .. N - 1)

with ``E_j`` the additive rows ``[dd; 1]`` of stage ``j``, ``b_j`` the block of sample ``j`` and ``k_j`` the rows
in use at that stage (up to those of ``Z_{b_j}``). ``A_j`` and ``B_j`` are read in place from the stage
Jacobians ``[A_j B_j]`` (``(N, nx, nx + 4)``, any row stride).
"""

from __future__ import annotations

import ctypes
import functools

import numpy as np

__all__ = ["CONDENSE_C", "condenser", "condense_numpy"]

#: The kernel's C (compiled with :data:`mimo_cmp.codegen.DEFAULT_FLAGS`: no contraction to fused multiply-adds,
#: though only copies are done here; the products are BLAS's).
CONDENSE_C = r"""
#include <string.h>

typedef void (*dgemm_t)(char *, char *, int *, int *, int *, double *, double *, int *, double *, int *,
                        double *, double *, int *);

/* St: (N + 1, w, nx) C order. jac: the stage Jacobians, A_j[r][c] = jac[j sj + r lda + c] (c < nx) and
   B_j[r][c] = jac[j sj + r lda + nx + c] (c < 4). E: (N, cu - nx, nx) C order. */
int mimo_rti_condense(int N, int nx, int w, int cu, const int *k, const int *blk, const double *jac, int sj,
                      int lda, const double *E, double *St, void *gemm_ptr)
{
    dgemm_t gemm = (dgemm_t) gemm_ptr;
    const size_t sw = (size_t) w * (size_t) nx;
    const int ne = cu - nx;
    memset(St + sw, 0, sizeof(double) * sw * (size_t) N);
    for (int j = 0; j < N; ++j) {
        double *nxt = St + (size_t) (j + 1) * sw;
        memcpy(nxt + (size_t) nx * (size_t) nx, E + (size_t) j * (size_t) ne * (size_t) nx,
               sizeof(double) * (size_t) ne * (size_t) nx);
        double *rows = nxt + (size_t) (cu + 4 * blk[j]) * (size_t) nx;
        const double *Bj = jac + (size_t) j * (size_t) sj + nx;
        for (int r = 0; r < 4; ++r)
            for (int c = 0; c < nx; ++c)
                rows[r * nx + c] = Bj[(size_t) c * (size_t) lda + r];
    }
    /* in Fortran order St[j + 1]' (nx x k_j) = A_j St[j]' + St[j + 1]': A_j is the transpose of the
       column-major (nx x nx, leading dimension lda) matrix at jac + j sj */
    char ta = 'T', tb = 'N';
    double one = 1.0;
    int n = nx, ld = lda;
    for (int j = 0; j < N; ++j) {
        int kj = k[j];
        gemm(&ta, &tb, &n, &kj, &n, &one, (double *) (jac + (size_t) j * (size_t) sj), &ld, St + (size_t) j * sw,
             &n, &one, St + (size_t) (j + 1) * sw, &n);
    }
    return 0;
}
"""


def condense_numpy(St, A, B, E, k, blk, cu, St_B):
    """The recursion (module docstring) in NumPy: one ``scipy.linalg.blas.dgemm`` per stage.

    Parameters
    ----------
    St : (N + 1, w, nx) ndarray
        Written in place from ``St[1]`` on (``St[0]`` is the start's, given).
    A : (N, nx, nx) ndarray
    B : (N, nx, 4) ndarray
    E : (N, cu - nx, nx) ndarray
    k : sequence of int
        Rows in use at each stage.
    blk : (N,) int ndarray
        The block of each sample.
    cu : int
        First row of the commands.
    St_B : (4 N nx,) int ndarray
        Flat indices of the rows of ``B_j'`` in ``St`` (in the order of ``B.transpose(0, 2, 1)``).
    """
    from scipy.linalg import blas

    nx = St.shape[2]
    St[1:] = 0.0
    St[1:, nx:cu] = E
    St.reshape(-1)[St_B] = B.transpose(0, 2, 1).reshape(-1)
    gemm = blas.dgemm
    for j, kj in enumerate(k):
        gemm(1.0, A[j].T, St[j, :kj].T, beta=1.0, c=St[j + 1, :kj].T, trans_a=1, overwrite_c=1)


class _Condenser:
    """The compiled recursion, callable as ``(St, A, B, E) -> None`` for one controller's layout."""

    def __init__(self, fn, source, N, nx, w, cu, k, blk):
        self._fn, self.source = fn, source
        self._dims = (N, nx, w, cu)
        self._k = np.ascontiguousarray(k, dtype=np.intc)
        self._blk = np.ascontiguousarray(blk, dtype=np.intc)
        self._k_p = self._k.ctypes.data_as(ctypes.POINTER(ctypes.c_int))
        self._blk_p = self._blk.ctypes.data_as(ctypes.POINTER(ctypes.c_int))
        from mimo_cmp.codegen import blas_pointer

        self._gemm = ctypes.c_void_p(blas_pointer("dgemm"))

    def usable(self, St, A, B, E):
        """Whether the arrays have the layout the C reads (else the caller runs :func:`condense_numpy`)."""
        N, nx, w, cu = self._dims
        return (St.dtype == A.dtype == E.dtype == np.float64 and St.flags.c_contiguous and E.flags.c_contiguous
                and St.shape == (N + 1, w, nx) and E.shape == (N, cu - nx, nx) and A.shape == (N, nx, nx)
                and B.shape == (N, nx, 4) and A.strides[2] == 8 and A.strides == B.strides
                and B.ctypes.data == A.ctypes.data + 8 * nx and A.strides[0] % 8 == 0 and A.strides[1] % 8 == 0)

    def __call__(self, St, A, E):
        N, nx, w, cu = self._dims
        self._fn(N, nx, w, cu, self._k_p, self._blk_p, A.ctypes.data, A.strides[0] // 8, A.strides[1] // 8,
                 E.ctypes.data, St.ctypes.data, self._gemm)


@functools.lru_cache(maxsize=1)
def _library():
    from mimo_cmp.codegen import compile_source

    lib = compile_source(CONDENSE_C, "mimo_rti_kernels")
    if lib.mode == "compiled":
        fn = lib.cdll.mimo_rti_condense
        i = ctypes.c_int
        fn.argtypes = [i, i, i, i, ctypes.POINTER(i), ctypes.POINTER(i), ctypes.c_void_p, i, i, ctypes.c_void_p,
                       ctypes.c_void_p, ctypes.c_void_p]
        fn.restype = i
        return lib, fn
    return lib, None


def condenser(N, nx, w, cu, k, blk):
    """The compiled condensing recursion for this layout, or ``None`` (no compiler, or no SciPy BLAS pointer).

    Parameters
    ----------
    N, nx, w, cu : int
        Stages, states, rows of ``St`` (``[dx0; dd; 1; Z]``) and the first command row.
    k : sequence of int
        Rows in use at each stage.
    blk : sequence of int
        The block of each sample.

    Returns
    -------
    callable or None
        ``c(St, A, E)`` (check ``c.usable(St, A, B, E)`` first); ``c.source`` describes the library.
    """
    import os

    if os.environ.get("MIMO_CMP_NO_COMPILE", "").strip() not in ("", "0"):
        return None
    lib, fn = _library()
    if fn is None:
        return None
    try:
        return _Condenser(fn, lib, N, nx, w, cu, k, blk)
    except (KeyError, AttributeError, ImportError):
        return None


def describe(c) -> dict:
    """For manifests: how the condensing recursion runs (``c`` from :func:`condenser`, or ``None``)."""
    if c is None:
        return {"mode": "numpy", "reason": "no compiled kernel (no C compiler, compiling disabled, or it failed)"}
    return {"mode": "compiled", **c.source.describe(), "blas": "scipy.linalg.cython_blas.dgemm"}
