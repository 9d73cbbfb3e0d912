"""Generated C code for CasADi functions: compiled with the system C compiler, or run on CasADi's VM.

:func:`compile_function` turns a ``casadi.Function`` into C (``casadi.CodeGenerator``),
compiles it into a shared library with the system C compiler (``$CC``, else ``gcc``,
else ``cc``) and loads it back (``casadi.external``). The library is cached on disk,
keyed by the generated source, the compiler, its flags and the CasADi version, so a
function is compiled once per machine. Where no compiler is found, or compiling or
loading fails, the original function is used (CasADi's virtual machine: the same numbers,
slower), and :class:`CompiledFunction` says which was used and why, for the manifest.

Environment:

``MIMO_CMP_NO_COMPILE=1``
    never compile (use the VM), e.g. to check the fallback;
``MIMO_CMP_CACHE_DIR``
    where compiled libraries are kept (default ``~/.cache/mimo_cmp/codegen``, else a
    temporary folder if that is not writable);
``CC``
    the C compiler.

:meth:`CompiledFunction.raw` gives a direct ``ctypes`` caller of the compiled library with
preallocated buffers, for a hot loop where the microseconds of CasADi's call overhead count.

:func:`compile_source` compiles hand-written C the same way (cached, atomic, never raising: ``mode`` says
whether it was compiled and why not), and :func:`blas_pointer` gives the address of SciPy's BLAS or
LAPACK routine of that name, for such C to call (the same library, so the same numbers, as
``scipy.linalg.blas``).

:class:`SingleThreadedBLAS` runs a block of small dense linear algebra (the real-time NMPC's
condensing and factorisation: matrices of about 100 x 100) with one BLAS thread: OpenBLAS splits
such products over threads whose synchronisation costs more than it saves, and on a loaded
machine far more (``docs/mpc.md``: measured).
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import shutil
import subprocess
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

__all__ = ["CompiledFunction", "CompiledSource", "RawCall", "SingleThreadedBLAS", "blas_pointer", "compile_function",
           "compile_source", "compiler", "cache_dir", "DEFAULT_FLAGS", "LANES", "LANE_PRELUDE_C", "lane_source"]

#: compiler flags: optimised, position independent, no fused multiply-add contraction (the compiled
#: function then rounds as the VM and NumPy do, operation for operation)
DEFAULT_FLAGS = ("-O2", "-fPIC", "-shared", "-ffp-contract=off")


def compiler() -> str | None:
    """Path of the C compiler that :func:`compile_function` uses (``None``: none found or disabled)."""
    if os.environ.get("MIMO_CMP_NO_COMPILE", "").strip() not in ("", "0"):
        return None
    for name in (os.environ.get("CC"), "gcc", "cc"):
        if name and shutil.which(name):
            return shutil.which(name)
    return None


def cache_dir() -> Path:
    """Folder of the compiled libraries (created if needed)."""
    env = os.environ.get("MIMO_CMP_CACHE_DIR")
    candidates = [Path(env)] if env else [Path.home() / ".cache" / "mimo_cmp" / "codegen"]
    candidates.append(Path(tempfile.gettempdir()) / "mimo_cmp_codegen")
    for d in candidates:
        try:
            d.mkdir(parents=True, exist_ok=True)
            probe = d / ".write_test"
            probe.write_text("")
            probe.unlink()
            return d
        except OSError:
            continue
    raise OSError(f"no writable cache folder for compiled code among {[str(c) for c in candidates]}")


@dataclass
class CompiledFunction:
    """A CasADi function, compiled or on the VM.

    Attributes
    ----------
    function : casadi.Function
        What to call: the compiled library's function, or the original one.
    mode : {"compiled", "vm"}
    library : Path or None
        The shared library (``None`` on the VM).
    reason : str
        Why the VM is used ('' when compiled).
    compile_time_s : float
        Wall time of generating and compiling (0 when the cached library was loaded).
    """

    function: object
    mode: str
    library: Path | None = None
    reason: str = ""
    compile_time_s: float = 0.0
    compiler: str | None = None
    _raw: dict = field(default_factory=dict, repr=False)

    def describe(self) -> dict:
        """For manifests: mode, compiler, library, reason."""
        return {"mode": self.mode, "compiler": self.compiler, "library": None if self.library is None else
                str(self.library), "reason": self.reason, "function": self.function.name()}

    def raw(self) -> "RawCall":
        """A direct ``ctypes`` caller of the compiled function (``RuntimeError`` on the VM)."""
        if self.mode != "compiled":
            raise RuntimeError(f"{self.function.name()} runs on CasADi's VM ({self.reason}): no library to call")
        name = self.function.name()
        if name not in self._raw:
            self._raw[name] = RawCall(self.library, self.function)
        return self._raw[name]


def _generate(f, name: str, folder: Path) -> Path:
    import casadi as ca

    cg = ca.CodeGenerator(f"{name}.c", {"with_header": False})
    cg.add(f)
    cwd = os.getcwd()
    try:
        os.chdir(folder)
        cg.generate()
    finally:
        os.chdir(cwd)
    return folder / f"{name}.c"


def _build(cc, flags, src, lib):
    """Compile the C file ``src`` into the shared library ``lib`` (``RuntimeError`` with the compiler's message)."""
    lib.parent.mkdir(parents=True, exist_ok=True)
    tmp_lib = lib.parent / f".{lib.stem}.{os.getpid()}.so"
    proc = subprocess.run([cc, *flags, str(src), "-o", str(tmp_lib), "-lm"], capture_output=True, text=True,
                          timeout=600)
    if proc.returncode != 0:
        raise RuntimeError(f"{Path(cc).name} failed: {proc.stderr.strip()[-400:]}")
    os.replace(tmp_lib, lib)  # atomic: parallel workers never load a half-written library


def compile_function(f, *, name: str | None = None, flags=DEFAULT_FLAGS, force_vm: bool = False) -> CompiledFunction:
    """Compile a CasADi function to a shared library (cached), or fall back to the VM.

    Parameters
    ----------
    f : casadi.Function
    name : str, optional
        Name of the generated C file and library (default ``f.name()``).
    flags : sequence of str
        Compiler flags (default :data:`DEFAULT_FLAGS`).
    force_vm : bool
        Do not compile (the VM), whatever the environment says.

    Returns
    -------
    CompiledFunction
        Never raises for a missing or failing compiler: the VM is used and the reason recorded.
    """
    import casadi as ca

    name = name or f.name()
    cc = None if force_vm else compiler()
    if cc is None:
        why = "compiling disabled" if force_vm or os.environ.get("MIMO_CMP_NO_COMPILE") else "no C compiler found"
        return CompiledFunction(f, "vm", reason=why)
    t0 = time.perf_counter()
    try:
        with tempfile.TemporaryDirectory() as tmp:
            src = _generate(f, name, Path(tmp))
            text = src.read_text()
            key = hashlib.sha256("\n".join([text, cc, " ".join(flags), ca.__version__]).encode()).hexdigest()[:20]
            folder = cache_dir() / key
            lib = folder / f"lib{name}.so"
            if not lib.is_file():
                _build(cc, flags, src, lib)
                compile_time = time.perf_counter() - t0
            else:
                compile_time = 0.0
        ext = ca.external(f.name(), str(lib))
        return CompiledFunction(ext, "compiled", library=lib, compile_time_s=compile_time, compiler=cc)
    except Exception as exc:  # noqa: BLE001 - any failure falls back to the VM, and says why
        return CompiledFunction(f, "vm", reason=f"compilation failed ({type(exc).__name__}: {exc})", compiler=cc)


@dataclass
class CompiledSource:
    """Hand-written C compiled into a shared library (:func:`compile_source`), or why not.

    Attributes
    ----------
    mode : {"compiled", "none"}
    cdll : ctypes.CDLL or None
        The loaded library (``None`` when not compiled).
    library : Path or None
    reason : str
        Why there is no library ('' when compiled).
    compiler : str or None
    """

    mode: str
    cdll: object = None
    library: Path | None = None
    reason: str = ""
    compiler: str | None = None

    def describe(self) -> dict:
        """For manifests: mode, compiler, library, reason."""
        return {"mode": self.mode, "compiler": self.compiler,
                "library": None if self.library is None else str(self.library), "reason": self.reason}


def compile_source(source: str, name: str, *, flags=DEFAULT_FLAGS) -> CompiledSource:
    """Compile C source into a cached shared library and load it; never raises.

    Parameters
    ----------
    source : str
        The C translation unit.
    name : str
        Library name (``lib{name}.so`` in a cache folder keyed by the source, the compiler and its flags).
    flags : sequence of str
        Compiler flags (default :data:`DEFAULT_FLAGS`).

    Returns
    -------
    CompiledSource
        ``mode == "none"`` (with the reason) when no compiler is found, compiling is disabled
        (``MIMO_CMP_NO_COMPILE=1``), or compiling or loading fails.
    """
    cc = compiler()
    if cc is None:
        why = "compiling disabled" if os.environ.get("MIMO_CMP_NO_COMPILE") else "no C compiler found"
        return CompiledSource("none", reason=why)
    try:
        key = hashlib.sha256("\n".join([source, cc, " ".join(flags)]).encode()).hexdigest()[:20]
        folder = cache_dir() / f"{name}_{key}"
        lib = folder / f"lib{name}.so"
        if not lib.is_file():
            with tempfile.TemporaryDirectory() as tmp:
                src = Path(tmp) / f"{name}.c"
                src.write_text(source)
                _build(cc, flags, src, lib)
        return CompiledSource("compiled", cdll=ctypes.CDLL(str(lib)), library=lib, compiler=cc)
    except Exception as exc:  # noqa: BLE001 - any failure means no library, and says why
        return CompiledSource("none", reason=f"compilation failed ({type(exc).__name__}: {exc})", compiler=cc)


def blas_pointer(name: str) -> int:
    """Address of SciPy's BLAS or LAPACK routine ``name`` (e.g. ``"dgemm"``), for compiled C to call.

    The routines of ``scipy.linalg.cython_blas`` / ``cython_lapack`` (Fortran calling convention: every
    argument by pointer, 32-bit integers), which call the same library as ``scipy.linalg.blas``.

    Raises
    ------
    KeyError
        No such routine.
    """
    from scipy.linalg import cython_blas, cython_lapack

    for mod in (cython_blas, cython_lapack):
        cap = mod.__pyx_capi__.get(name)
        if cap is not None:
            api = ctypes.pythonapi
            api.PyCapsule_GetName.restype, api.PyCapsule_GetName.argtypes = ctypes.c_char_p, [ctypes.py_object]
            api.PyCapsule_GetPointer.restype = ctypes.c_void_p
            api.PyCapsule_GetPointer.argtypes = [ctypes.py_object, ctypes.c_char_p]
            return int(api.PyCapsule_GetPointer(cap, api.PyCapsule_GetName(cap)))
    raise KeyError(f"no BLAS or LAPACK routine {name!r} in scipy.linalg.cython_blas / cython_lapack")


#: Batch members computed together by a lane function (:func:`lane_source`): one AVX-512 vector,
#: two AVX2 or four SSE2 vectors (the compiler splits the GCC vector type as the target needs).
LANES = 8

#: The vector type and its operations that :func:`lane_source`'s C uses (GCC/Clang vector
#: extensions). ``tanh`` and ``exp`` are glibc's vector functions (libmvec, the widest the target
#: has: at most 4 ulp from the correctly rounded value) when ``MV_MVEC`` is defined, else the C
#: library's scalar ones lane by lane (then every lane is bit for bit CasADi's scalar generated
#: code). ``min``/``max`` are CasADi's C89 ``x < y ? x : y``.
LANE_PRELUDE_C = r"""
#include <math.h>
#include <string.h>
#define MV_L @LANES@
typedef double mv_t __attribute__((vector_size(8 * MV_L)));
typedef long long mvl_t __attribute__((vector_size(8 * MV_L)));
static inline mv_t mv_load(const double *p) { mv_t v; memcpy(&v, p, sizeof v); return v; }
static inline void mv_store(double *p, mv_t v) { memcpy(p, &v, sizeof v); }
static inline mv_t mv_set(double a) { mv_t v; for (int l = 0; l < MV_L; ++l) v[l] = a; return v; }
static inline mv_t mv_min(mv_t x, mv_t y) { mvl_t m = (mvl_t)(x < y); return (mv_t)((m & (mvl_t)x) | (~m & (mvl_t)y)); }
static inline mv_t mv_max(mv_t x, mv_t y) { mvl_t m = (mvl_t)(x > y); return (mv_t)((m & (mvl_t)x) | (~m & (mvl_t)y)); }
/* a C library function lane by lane; a libmvec function of W lanes (type T) on each W lanes */
#define MV_SCALAR(fn) \
  static inline mv_t mv_##fn(mv_t x) { mv_t r; for (int l = 0; l < MV_L; ++l) r[l] = fn(x[l]); return r; }
#define MV_VECTOR(fn, vfn, W, T) \
  T vfn(T); \
  static inline mv_t mv_##fn(mv_t x) { \
    mv_t r; T a; \
    for (int l = 0; l < MV_L; l += W) { memcpy(&a, (double *)&x + l, 8 * W); a = vfn(a); memcpy((double *)&r + l, &a, 8 * W); } \
    return r; \
  }
MV_SCALAR(sqrt)
MV_SCALAR(log)
MV_SCALAR(fabs)
MV_SCALAR(floor)
MV_SCALAR(ceil)
/* a lane mask (all bits set or none) as 1.0 or 0.0; c ? x : 0 lane by lane */
static inline mv_t mv_bool(mvl_t m) { return (mv_t)(m & (mvl_t)mv_set(1.0)); }
static inline mv_t mv_ifz(mv_t c, mv_t x) { return (mv_t)((mvl_t)(c != 0) & (mvl_t)x); }
#if defined(MV_MVEC) && defined(__AVX512F__) && MV_L % 8 == 0
#include <immintrin.h>
#define MV_TANH_KIND "libmvec-avx512"
MV_VECTOR(tanh, _ZGVeN8v_tanh, 8, __m512d)
MV_VECTOR(exp, _ZGVeN8v_exp, 8, __m512d)
#elif defined(MV_MVEC) && defined(__AVX2__) && MV_L % 4 == 0
#include <immintrin.h>
#define MV_TANH_KIND "libmvec-avx2"
MV_VECTOR(tanh, _ZGVdN4v_tanh, 4, __m256d)
MV_VECTOR(exp, _ZGVdN4v_exp, 4, __m256d)
#elif defined(MV_MVEC) && defined(__SSE2__) && MV_L % 2 == 0
#include <emmintrin.h>
#define MV_TANH_KIND "libmvec-sse"
MV_VECTOR(tanh, _ZGVbN2v_tanh, 2, __m128d)
MV_VECTOR(exp, _ZGVbN2v_exp, 2, __m128d)
#else
#define MV_TANH_KIND "libm"
MV_SCALAR(tanh)
MV_SCALAR(exp)
#endif
const char *mv_tanh_kind(void) { return MV_TANH_KIND; }
"""


def lane_source(f, name: str) -> str:
    """C of a CasADi SX function evaluated on :data:`LANES` independent arguments at once.

    CasADi's own generated code evaluates one argument per call, a chain of scalar operations
    that one batch member cannot keep a core busy with. This function walks the same algorithm
    (``f.instruction_*``: the operations of the SX graph, in CasADi's order) and writes each
    scalar operation as one operation on a vector of :data:`LANES` values, one per batch member
    (GCC vector extensions, see :data:`LANE_PRELUDE_C`, which the result must follow). Every lane
    rounds exactly as the scalar code does (no fused multiply-add: compile with
    ``-ffp-contract=off``), except ``tanh`` and ``exp`` where libmvec's are used.

    Parameters
    ----------
    f : casadi.Function
        An SX function with dense inputs and outputs.
    name : str
        Name of the C function: ``static void name(const double *const *in, double *const *out)``,
        where ``in[i]`` holds input ``i`` member-minor: element ``j`` of lane ``l`` at
        ``in[i][j * LANES + l]`` (``out`` the same).

    Returns
    -------
    str
        C source (the function only).

    Raises
    ------
    ValueError
        For a sparse input or output, or a function that is not SX.
    NotImplementedError
        For an operation this writer does not know (the caller then uses the scalar code).
    """
    import casadi as ca

    if not f.is_a("SXFunction"):
        raise ValueError(f"{f.name()} is not an SX function")
    for k in range(f.n_in()):
        if not f.sparsity_in(k).is_dense():
            raise ValueError(f"input {k} of {f.name()} is sparse")
    for k in range(f.n_out()):
        if not f.sparsity_out(k).is_dense():
            raise ValueError(f"output {k} of {f.name()} is sparse")
    # the C semantics of CasADi's generated code: a comparison is 1.0 or 0.0, "c ? x : 0" takes x
    # for any c other than 0 (NaN included), "!x" is 1.0 for x == 0 only
    binary = {ca.OP_ADD: "{0} + {1}", ca.OP_SUB: "{0} - {1}", ca.OP_MUL: "{0} * {1}", ca.OP_DIV: "{0} / {1}",
              ca.OP_FMIN: "mv_min({0}, {1})", ca.OP_FMAX: "mv_max({0}, {1})",
              ca.OP_LT: "mv_bool({0} < {1})", ca.OP_LE: "mv_bool({0} <= {1})", ca.OP_EQ: "mv_bool({0} == {1})",
              ca.OP_NE: "mv_bool({0} != {1})", ca.OP_AND: "mv_bool(({0} != 0) & ({1} != 0))",
              ca.OP_OR: "mv_bool(({0} != 0) | ({1} != 0))", ca.OP_IF_ELSE_ZERO: "mv_ifz({0}, {1})"}
    unary = {ca.OP_NEG: "-{0}", ca.OP_TWICE: "mv_set(2.0) * {0}", ca.OP_SQ: "{0} * {0}", ca.OP_TANH: "mv_tanh({0})",
             ca.OP_SQRT: "mv_sqrt({0})", ca.OP_EXP: "mv_exp({0})", ca.OP_LOG: "mv_log({0})",
             ca.OP_FABS: "mv_fabs({0})", ca.OP_FLOOR: "mv_floor({0})", ca.OP_CEIL: "mv_ceil({0})",
             ca.OP_NOT: "mv_bool({0} == 0)", ca.OP_ASSIGN: "{0}"}
    op_names = {getattr(ca, a): a for a in dir(ca) if a.startswith("OP_")}
    nw = max(int(f.sz_w()), 1)
    lines = [f"static void {name}(const double *const *in, double *const *out) {{",
             "  mv_t " + ", ".join(f"w{i}" for i in range(nw)) + ";"]
    for k in range(f.n_instructions()):
        op, i, o = f.instruction_id(k), f.instruction_input(k), f.instruction_output(k)
        if op == ca.OP_INPUT:
            lines.append(f"  w{o[0]} = mv_load(in[{i[0]}] + {i[1]} * MV_L);")
        elif op == ca.OP_OUTPUT:
            lines.append(f"  mv_store(out[{o[0]}] + {o[1]} * MV_L, w{i[0]});")
        elif op == ca.OP_CONST:
            c = float(f.instruction_constant(k))
            lit = c.hex() if np.isfinite(c) else ("NAN" if np.isnan(c) else ("INFINITY" if c > 0 else "-INFINITY"))
            lines.append(f"  w{o[0]} = mv_set({lit});")
        elif op in binary:
            lines.append(f"  w{o[0]} = " + binary[op].format(f"w{i[0]}", f"w{i[1]}") + ";")
        elif op in unary:
            lines.append(f"  w{o[0]} = " + unary[op].format(f"w{i[0]}") + ";")
        else:
            raise NotImplementedError(f"{f.name()}: operation {op_names.get(op, op)} has no lane form")
    lines.append("}")
    return "\n".join(lines) + "\n"


class RawCall:
    """Call a compiled CasADi function through ``ctypes``, with preallocated input and output buffers.

    Parameters
    ----------
    library : Path
        The shared library made by :func:`compile_function`.
    f : casadi.Function
        The function (for its name and the sizes of its inputs and outputs).

    Attributes
    ----------
    inputs, outputs : list of (n,) float ndarrays
        Dense buffers, one per input and output (column-major, as CasADi stores matrices): write
        the inputs in place, call, read the outputs.
    """

    def __init__(self, library, f):
        lib = ctypes.CDLL(str(library))
        name = f.name()
        self._fn = getattr(lib, name)
        work = getattr(lib, f"{name}_work")
        cint = ctypes.c_longlong
        sz = [cint(0) for _ in range(4)]
        if work(*(ctypes.byref(s) for s in sz)) != 0:
            raise RuntimeError(f"{name}_work failed")
        n_arg, n_res, n_iw, n_w = (int(s.value) for s in sz)
        for k in range(f.n_in()):
            if not f.sparsity_in(k).is_dense():
                raise ValueError(f"input {k} of {name} is sparse: RawCall needs dense inputs")
        self.inputs = [np.zeros(f.numel_in(k)) for k in range(f.n_in())]
        self.outputs = [np.zeros(f.numel_out(k)) for k in range(f.n_out())]
        dptr = ctypes.POINTER(ctypes.c_double)
        self._arg = (dptr * max(n_arg, 1))(*[a.ctypes.data_as(dptr) for a in self.inputs])
        self._res = (dptr * max(n_res, 1))(*[r.ctypes.data_as(dptr) for r in self.outputs])
        self._iw = (cint * max(n_iw, 1))()
        self._w = (ctypes.c_double * max(n_w, 1))()
        self._fn.argtypes = [ctypes.POINTER(dptr), ctypes.POINTER(dptr), ctypes.POINTER(cint),
                             ctypes.POINTER(ctypes.c_double), ctypes.c_int]
        self._fn.restype = ctypes.c_int
        self._lib = lib  # keep the library loaded

    def addresses(self):
        """``(function, arg, res, iw, w)``: the compiled function's address and those of its argument arrays, as
        integers, for compiled code that calls it with these buffers (valid while this object lives)."""
        return (ctypes.cast(self._fn, ctypes.c_void_p).value, ctypes.addressof(self._arg), ctypes.addressof(self._res),
                ctypes.addressof(self._iw), ctypes.addressof(self._w))

    def __call__(self) -> None:
        """Evaluate with the current :attr:`inputs`; results in :attr:`outputs`."""
        if self._fn(self._arg, self._res, self._iw, self._w, 0) != 0:
            raise RuntimeError("the compiled function returned an error")


def _openblas_thread_setters():
    """``openblas_set_num_threads_local`` of every OpenBLAS library loaded in this process (NumPy's and SciPy's).

    Found through ``/proc/self/maps`` (Linux); elsewhere, or with a BLAS that has no such function
    (OpenBLAS before 0.3.27, MKL, Accelerate), none: :class:`SingleThreadedBLAS` then does nothing.
    """
    import scipy.linalg.blas  # noqa: F401 - load SciPy's BLAS (NumPy's is loaded with NumPy)

    paths = []
    try:
        with open("/proc/self/maps") as fh:
            for line in fh:
                parts = line.split()
                if len(parts) >= 6 and "openblas" in Path(parts[-1]).name.lower() and parts[-1] not in paths:
                    paths.append(parts[-1])
    except OSError:
        return []
    setters = []
    for path in paths:
        try:
            fn = ctypes.CDLL(path).openblas_set_num_threads_local
        except (OSError, AttributeError):
            continue
        fn.argtypes, fn.restype = [ctypes.c_int], ctypes.c_int
        setters.append(fn)
    return setters


class SingleThreadedBLAS:
    """Context manager: the calling thread's BLAS calls use one thread inside the block, as before after it.

    OpenBLAS's thread-local setting (``openblas_set_num_threads_local``, returning the previous count)
    of every OpenBLAS library loaded (NumPy's and SciPy's), so other threads are not affected and
    the numbers are those of the threaded BLAS's single-thread path (the same kernels). Where that
    function is not found the block runs unchanged (:attr:`active` is False). Entering and leaving
    costs a microsecond or two.

    Attributes
    ----------
    active : bool
        Whether a thread setting was found.
    """

    _setters = None

    def __init__(self):
        if SingleThreadedBLAS._setters is None:
            SingleThreadedBLAS._setters = _openblas_thread_setters()
        self._fns = SingleThreadedBLAS._setters
        self.active = bool(self._fns)
        self._prev = []

    def __reduce__(self):  # picklable (a controller sent to a worker): the worker finds its own libraries
        return (SingleThreadedBLAS, ())

    def __enter__(self):
        self._prev = [fn(1) for fn in self._fns]
        return self

    def __exit__(self, *exc):
        for fn, n in zip(self._fns, self._prev):
            fn(n)
        return False
