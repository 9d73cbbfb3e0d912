"""The same condensed QP through CasADi's QP interface (``casadi.conic``).

The plugin is chosen by name; ``casadi.has_conic`` tells which are
installed (with casadi 3.x wheels: osqp, qpoases, qrqp, proxqp, highs,
daqp, hpipm). Symbolic code stays here: the formulation is plain NumPy.
"""

from __future__ import annotations

import time

import numpy as np

from mimo_cmp.controllers.mpc.backends import QPBackend, SolveResult, _osqp_status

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


def available_plugins():
    """CasADi QP plugins installed here."""
    import casadi as ca

    return [p for p in _PLUGIN_DEFAULTS if ca.has_conic(p)]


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
    EXTRA_KEYS = ()

    def __init__(self, settings=None, *, plugin="qpoases"):
        import casadi as ca

        if plugin not in _PLUGIN_DEFAULTS:
            raise ValueError(f"unknown CasADi QP plugin {plugin!r}; supported: {sorted(_PLUGIN_DEFAULTS)}")
        if not ca.has_conic(plugin):
            raise ValueError(f"CasADi QP plugin {plugin!r} is not installed; available: {available_plugins()}")
        self.plugin = plugin
        self.DEFAULTS = dict(_PLUGIN_DEFAULTS[plugin])
        self.EXTRA_KEYS = tuple(settings or ())  # plugin options are checked by CasADi itself
        super().__init__(settings)
        self.name = f"casadi:{plugin}"

    def setup(self, form, g, lba, uba, z0=None):
        import casadi as ca

        H = ca.DM(form.H)
        A = ca.DM(form.Acon)
        self._solver = ca.conic("mpc_qp", self.plugin, {"h": H.sparsity(), "a": A.sparsity()}, dict(self.settings))
        self._H, self._A = H, A
        self._lbx, self._ubx = ca.DM(form.lbx), ca.DM(form.ubx)
        self._x0 = None
        self._lam_x0 = None
        self._lam_a0 = None

    def _solve(self, g, lba, uba):
        t0 = time.perf_counter()
        args = {"h": self._H, "a": self._A, "g": g, "lba": lba, "uba": uba, "lbx": self._lbx, "ubx": self._ubx}
        if self._x0 is not None:
            args.update(x0=self._x0, lam_x0=self._lam_x0, lam_a0=self._lam_a0)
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
