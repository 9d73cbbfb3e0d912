"""Hand-written C compiled at run time (:func:`mimo_cmp.codegen.compile_source`) and SciPy's BLAS from C."""

import ctypes

import numpy as np
import pytest

from mimo_cmp import codegen


def test_compiled_c_calls_scipys_dgemm_and_gives_its_numbers(tmp_path, monkeypatch):
    """A C function given the address of SciPy's dgemm (:func:`~mimo_cmp.codegen.blas_pointer`) computes
    ``A @ B`` with the bits of ``scipy.linalg.blas.dgemm``; the library is cached (the second build loads it)."""
    if codegen.compiler() is None:
        pytest.skip("no C compiler")
    monkeypatch.setenv("MIMO_CMP_CACHE_DIR", str(tmp_path))
    src = r"""
typedef void (*dgemm_t)(char *, char *, int *, int *, int *, double *, double *, int *, double *, int *,
                        double *, double *, int *);
void mm(int m, int n, int k, double *a, double *b, double *c, void *g) {
    char t = 'N'; double one = 1.0, zero = 0.0;
    ((dgemm_t) g)(&t, &t, &m, &n, &k, &one, a, &m, b, &k, &zero, c, &m);
}
"""
    lib = codegen.compile_source(src, "mimo_test_mm")
    assert lib.mode == "compiled" and lib.library.is_file() and lib.reason == ""
    again = codegen.compile_source(src, "mimo_test_mm")
    assert again.library == lib.library
    fn = lib.cdll.mm
    fn.argtypes = [ctypes.c_int] * 3 + [ctypes.c_void_p] * 4
    rng = np.random.default_rng(0)
    a, b = np.asfortranarray(rng.normal(size=(7, 5))), np.asfortranarray(rng.normal(size=(5, 3)))
    c = np.zeros((7, 3), order="F")
    fn(7, 3, 5, a.ctypes.data, b.ctypes.data, c.ctypes.data, codegen.blas_pointer("dgemm"))
    from scipy.linalg import blas

    assert np.array_equal(c, blas.dgemm(1.0, a, b))
    np.testing.assert_allclose(c, a @ b, rtol=1e-14, atol=1e-14)


def test_no_compiler_or_bad_source_is_no_library_with_its_reason(tmp_path, monkeypatch):
    monkeypatch.setenv("MIMO_CMP_CACHE_DIR", str(tmp_path))
    if codegen.compiler() is not None:
        bad = codegen.compile_source("int f( {", "mimo_test_bad")
        assert bad.mode == "none" and "failed" in bad.reason and bad.cdll is None
    monkeypatch.setenv("MIMO_CMP_NO_COMPILE", "1")
    off = codegen.compile_source("int f(void) { return 1; }", "mimo_test_off")
    assert off.mode == "none" and off.reason == "compiling disabled"
    assert off.describe()["mode"] == "none"


def test_blas_pointer_finds_blas_and_lapack_and_refuses_unknown_names():
    assert codegen.blas_pointer("dgemm") != 0 and codegen.blas_pointer("dpotrf") != 0
    with pytest.raises(KeyError, match="no BLAS or LAPACK routine"):
        codegen.blas_pointer("not_a_routine")
