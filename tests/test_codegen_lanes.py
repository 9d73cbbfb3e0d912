"""The lane writer (:func:`mimo_cmp.codegen.lane_source`): C that evaluates a CasADi SX function on
``LANES`` arguments at once gives, lane by lane, what CasADi gives for each argument alone.

Without libmvec every lane is the scalar code's number bit for bit; with it, ``tanh`` and ``exp``
are glibc's vector functions, at most a few ulp away (asserted: 1e-15 relative).
"""

import ctypes
import subprocess

import casadi as ca
import numpy as np
import pytest

from mimo_cmp import codegen

needs_cc = pytest.mark.skipif(codegen.compiler() is None, reason="no C compiler")

L = codegen.LANES


def _every_op():
    a, b = ca.SX.sym("a", 3), ca.SX.sym("b", 2)
    x, y, z = a[0], a[1], a[2]
    out = ca.vertcat(
        x + y, x - y, x * y, x / (ca.fabs(y) + 1), ca.fmin(x, y), ca.fmax(x, z), x < y, x <= y, x == y, x != z,
        ca.logic_and(x < 0, y > 0), ca.logic_or(x < 0, y > 0), ca.if_else(x > y, z, 0), -x, 2 * x, x ** 2,
        ca.tanh(x * b[0]), ca.sqrt(ca.fabs(z)), ca.exp(-ca.fabs(y) * b[1]), ca.log(ca.fabs(x) + 1), ca.floor(z * 3),
        ca.ceil(z * 3), ca.logic_not(x > 0), 0.1 * x + 1.5)
    return ca.Function("every_op", [a, b], [out])


def _build(tmp_path, f, mvec):
    src = codegen.LANE_PRELUDE_C.replace("@LANES@", str(L)) + codegen.lane_source(f, "lanes") + r"""
void call(const double *a, const double *b, double *o) { const double *in[2] = {a, b}; double *out[1] = {o};
  lanes(in, out); }
"""
    c = tmp_path / f"lanes_{int(mvec)}.c"
    c.write_text(src)
    lib = tmp_path / f"liblanes_{int(mvec)}.so"
    cmd = [codegen.compiler(), "-std=gnu99", "-O2", "-fPIC", "-shared", "-ffp-contract=off", str(c), "-o", str(lib)]
    if mvec:
        cmd[1:1] = ["-march=native", "-DMV_MVEC"]
        cmd += ["-lmvec"]
    proc = subprocess.run(cmd + ["-lm"], capture_output=True, text=True)
    if proc.returncode != 0:
        if mvec:
            pytest.skip(f"no libmvec here: {proc.stderr[-200:]}")
        raise AssertionError(proc.stderr)
    dll = ctypes.CDLL(str(lib))
    dp = ctypes.POINTER(ctypes.c_double)
    dll.call.argtypes = [dp, dp, dp]
    dll.mv_tanh_kind.restype = ctypes.c_char_p

    def run(a, b):  # a (L, 3), b (L, 2) -> (L, n_out)
        aa, bb = np.ascontiguousarray(a.T), np.ascontiguousarray(b.T)
        o = np.zeros((f.numel_out(0), L))
        dll.call(aa.ctypes.data_as(dp), bb.ctypes.data_as(dp), o.ctypes.data_as(dp))
        return o.T

    return run, dll.mv_tanh_kind().decode()


def _inputs(seed):
    rng = np.random.default_rng(seed)
    a = rng.uniform(-3, 3, (L, 3))
    a[0] = [0.0, 0.0, -0.0]          # ties: x == y, fmin/fmax of equal values, floor/ceil of 0
    a[1] = [1.5, -2.0, 1.0 / 3.0]    # exact halves and thirds
    b = rng.uniform(0.1, 2, (L, 2))
    return a, b


@needs_cc
@pytest.mark.parametrize("mvec", [False, True], ids=["libm", "libmvec"])
def test_every_lane_is_the_casadi_function_of_its_argument(tmp_path, mvec):
    f = _every_op()
    run, kind = _build(tmp_path, f, mvec)
    assert kind == "libm" if not mvec else kind.startswith("libmvec")
    for seed in range(3):
        a, b = _inputs(seed)
        got = run(a, b)
        want = np.array([np.asarray(f(a[lane], b[lane])).ravel() for lane in range(L)])
        if not mvec:
            np.testing.assert_array_equal(got, want)
        else:
            # only tanh (row 16) and exp (row 18) may differ: by a few ulp
            exact = [i for i in range(want.shape[1]) if i not in (16, 18)]
            np.testing.assert_array_equal(got[:, exact], want[:, exact])
            np.testing.assert_allclose(got[:, [16, 18]], want[:, [16, 18]], rtol=1e-15, atol=0)


def test_an_operation_without_a_lane_form_is_refused():
    x = ca.SX.sym("x")
    with pytest.raises(NotImplementedError, match="OP_SIN"):
        codegen.lane_source(ca.Function("s", [x], [ca.sin(x)]), "s_lanes")


def test_sparse_and_mx_functions_are_refused():
    x = ca.SX.sym("x", ca.Sparsity.diag(2))
    with pytest.raises(ValueError, match="sparse"):
        codegen.lane_source(ca.Function("d", [x], [x * 2]), "d_lanes")
    m = ca.MX.sym("m")
    with pytest.raises(ValueError, match="not an SX function"):
        codegen.lane_source(ca.Function("m", [m], [m * 2]), "m_lanes")


def test_constants_are_written_exactly():
    x = ca.SX.sym("x")
    c = 0.1 + 0.2  # not a short decimal
    src = codegen.lane_source(ca.Function("k", [x], [x * c]), "k_lanes")
    assert c.hex() in src
