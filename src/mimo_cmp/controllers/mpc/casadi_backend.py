"""The same condensed QP through CasADi's QP interface (``casadi.conic``).

The plugin is chosen by name; ``casadi.has_conic`` tells which are
installed (with casadi 3.x wheels: osqp, qpoases, qrqp, proxqp, highs,
daqp, hpipm). Symbolic code stays here: the formulation is plain NumPy.
"""

from __future__ import annotations

import contextlib
import os
import sys
import tempfile
import time

import numpy as np

from mimo_cmp.controllers.mpc.backends import (
    OSQP_SCHEMA,
    QPBackend,
    SolveResult,
    _choice,
    _dict,
    _flag,
    _int,
    _osqp_status,
    _real,
    check_settings,
)

_PLUGIN_DEFAULTS = {
    # qpOASES: the MPC "mpc" preset, warm start through the previous working set
    "qpoases": {"printLevel": "none", "sparse": False, "enableRegularisation": False, "nWSR": 2000,
                "error_on_fail": False, "terminationTolerance": 1e-9},
    "osqp": {"osqp": {"eps_abs": 1e-4, "eps_rel": 1e-4, "max_iter": 4000, "polishing": False,
                      "verbose": False, "check_termination": 5},
             "warm_start_primal": True, "warm_start_dual": True, "error_on_fail": False},
    "daqp": {"error_on_fail": False},
    "qrqp": {"print_iter": False, "print_header": False, "error_on_fail": False, "max_iter": 1000},
    "hpipm": {"error_on_fail": False},
    "proxqp": {"error_on_fail": False},
    "highs": {"error_on_fail": False},
}


#: the licence banner qpOASES prints on standard output whenever a solver is created (whatever its
#: ``printLevel``); :func:`_without_banner` removes exactly these lines and passes anything else on
QPOASES_BANNER = (
    "qpOASES -- An Implementation of the Online Active Set Strategy.",
    "Copyright (C) 2007-2015 by Hans Joachim Ferreau, Andreas Potschka,",
    "Christian Kirches et al. All rights reserved.",
    "qpOASES is distributed under the terms of the",
    "GNU Lesser General Public License 2.1 in the hope that it will be",
    "useful, but WITHOUT ANY WARRANTY; without even the implied warranty",
    "of MERCHANTABILITY or FITNESS FOR A PARTICULAR PURPOSE.",
    "See the GNU Lesser General Public License for more details.",
)


@contextlib.contextmanager
def _without_banner(banner=QPOASES_BANNER):
    """Capture standard output (Python's and file descriptor 1) around a solver's creation; drop the banner.

    Only the creation and the first call (where qpOASES builds its solver object) are wrapped: solver errors raise exceptions (untouched), standard error is
    not redirected, and every captured line that is not a line of ``banner`` (nor blank) is written
    back to standard output. Where file descriptor 1 cannot be duplicated (no real stdout), only
    Python's ``sys.stdout`` is captured.
    """
    import ctypes
    import io

    # CasADi's Python interface sends its own output (qpOASES prints through it) to ``sys.stdout``;
    # anything printed by C directly goes to file descriptor 1: both are captured
    py_out, captured = sys.stdout, io.StringIO()
    try:
        py_out.flush()
        saved = os.dup(1)
    except (OSError, ValueError, AttributeError):
        saved = None
    libc = ctypes.CDLL(None)
    with tempfile.TemporaryFile(mode="w+b") as tmp:
        if saved is not None:
            os.dup2(tmp.fileno(), 1)
        sys.stdout = captured
        try:
            yield
        finally:
            sys.stdout = py_out
            if saved is not None:
                libc.fflush(None)  # the C library buffers printf when stdout is not a terminal
                os.dup2(saved, 1)
                os.close(saved)
                tmp.seek(0)
                text = tmp.read().decode(errors="replace")
            else:
                text = ""
    text = captured.getvalue() + "\n" + text
    keep = [ln for ln in text.splitlines() if ln.strip() and ln.strip() not in banner]
    if keep:
        py_out.write("\n".join(keep) + "\n")
        py_out.flush()


def available_plugins():
    """CasADi QP plugins installed here."""
    import casadi as ca

    return [p for p in _PLUGIN_DEFAULTS if ca.has_conic(p)]


#: options every ``casadi.conic`` takes besides its plugin's own (Function options), and their checkers
_GENERIC_OPTIONS = {"error_on_fail": _flag, "verbose": _flag, "print_time": _flag, "print_problem": _flag,
                    "record_time": _flag}
#: ranges of the plugin options this package sets by default (their type is checked for every option)
_RANGES = {
    "qpoases": {"nWSR": _int(lo=1), "terminationTolerance": _real(lo=0.0, lo_open=True),
                "printLevel": _choice("none", "low", "medium", "high", "tabular", "debug_iter")},
    "qrqp": {"max_iter": _int(lo=1)},
}
_TYPE_CHECKS = {"OT_BOOL": _flag, "OT_INT": _int(), "OT_DOUBLE": _real(allow_inf=True), "OT_DICT": _dict}


def _string(name, v):
    if not isinstance(v, str):
        raise TypeError(f"{name} must be a string, got {v!r}")
    return v


def _plugin_schema(plugin):
    """Name -> checker of every option of the CasADi conic ``plugin`` (its type from CasADi, known ranges)."""
    import casadi as ca

    schema = dict(_GENERIC_OPTIONS)
    for name in ca.conic_options(plugin):
        schema[name] = _TYPE_CHECKS.get(ca.conic_option_type(plugin, name), _string if
                                        ca.conic_option_type(plugin, name) == "OT_STRING" else (lambda n, v: v))
    schema.update(_RANGES.get(plugin, {}))
    if plugin == "osqp":  # the OSQP options themselves, as for the OSQP backend
        schema["osqp"] = lambda name, v: check_settings(name, _dict(name, v), OSQP_SCHEMA, prefix=name)
    return schema


class CasadiQPBackend(QPBackend):
    """The condensed QP solved by ``casadi.conic(plugin)``.

    Parameters
    ----------
    plugin : str
        CasADi conic plugin (default ``"qpoases"``).
    settings : dict, optional
        Plugin options, merged over the defaults above.
    """

    name = "casadi"

    def __init__(self, settings=None, *, plugin="qpoases"):
        import casadi as ca

        if plugin not in _PLUGIN_DEFAULTS:
            raise ValueError(f"unknown CasADi QP plugin {plugin!r}; supported: {sorted(_PLUGIN_DEFAULTS)}")
        if not ca.has_conic(plugin):
            raise ValueError(f"CasADi QP plugin {plugin!r} is not installed; available: {available_plugins()}")
        self.plugin = plugin
        self.DEFAULTS = dict(_PLUGIN_DEFAULTS[plugin])
        self.SCHEMA = _plugin_schema(plugin)
        self.name = f"casadi:{plugin}"
        super().__init__(settings)

    def setup(self, form, g, lba, uba, z0=None):
        import casadi as ca

        H = ca.DM(form.H)
        A = ca.DM(form.Acon)
        with _without_banner():
            self._solver = ca.conic("mpc_qp", self.plugin, {"h": H.sparsity(), "a": A.sparsity()},
                                    dict(self.settings))
        self._H, self._A = H, A
        self._lbx, self._ubx = ca.DM(form.lbx), ca.DM(form.ubx)
        self._x0 = None
        self._lam_x0 = None
        self._lam_a0 = None
        self._first = True

    def set_matrices(self, H=None, A=None):
        """New ``H``, ``A`` values for the next solve (``casadi.conic`` takes them with every call)."""
        import casadi as ca

        if H is not None:
            self._H = ca.DM(np.asarray(H))
        if A is not None:
            self._A = ca.DM(np.asarray(A))

    def _solve(self, g, lba, uba):
        t0 = time.perf_counter()
        args = {"h": self._H, "a": self._A, "g": g, "lba": lba, "uba": uba, "lbx": self._lbx, "ubx": self._ubx}
        if self._x0 is not None:
            args.update(x0=self._x0, lam_x0=self._lam_x0, lam_a0=self._lam_a0)
        if self._first:  # qpOASES creates its solver object (and prints its banner) at the first call
            with _without_banner():
                sol = self._solver(**args)
            self._first = False
        else:
            sol = self._solver(**args)
        dt = time.perf_counter() - t0
        stats = self._solver.stats()
        ok = bool(stats.get("success", False))
        native = str(stats.get("return_status", ""))
        iters = int(stats.get("iter_count", stats.get("iter", 0)) or 0)
        if ok:
            status = "ok"
        elif self.plugin == "osqp":
            status = _osqp_status(native)
        else:
            low = native.lower()
            status = ("max_iter" if ("iter" in low or "nwsr" in low or "maximum" in low)
                      else "infeasible" if "infeas" in low else "error")
        z = np.array(sol["x"]).ravel()
        if status == "ok":
            self._x0, self._lam_x0, self._lam_a0 = sol["x"], sol["lam_x"], sol["lam_a"]
            return SolveResult(z, status, iters, dt, native)
        return SolveResult(None, status, iters, dt, native)
