"""What every QP backend of the MPC provides, and the one set of statuses they map to.

A backend is set up once on the constant part of the condensed QP (``H``,
``A``, ``lbx``, ``ubx`` from :class:`~mimo_cmp.controllers.mpc.formulation.MPCFormulation`)
and then solves it many times for new vectors ``g``, ``lba``, ``uba``,
warm-started from its previous solution.

Statuses (every backend maps its native ones onto these):

``"ok"``          solved to the requested tolerances;
``"inaccurate"``  the solver stopped with a lower accuracy (solution used if it passes the checks);
``"max_iter"``    iteration limit reached (the iterate is not used);
``"time_limit"``  time limit reached (not used);
``"infeasible"``  primal (or dual) infeasibility detected (not used);
``"error"``       anything else, including an exception in the solver (not used).
"""

from __future__ import annotations

import abc
import time
from dataclasses import dataclass

import numpy as np

STATUSES = ("ok", "inaccurate", "max_iter", "time_limit", "infeasible", "error")
USABLE = ("ok", "inaccurate")


@dataclass(frozen=True)
class SolveResult:
    """Outcome of one QP solve: ``z`` (or ``None``), status, iterations, wall time (s)."""

    z: np.ndarray | None
    status: str
    iterations: int
    solve_time: float
    native_status: str = ""


class QPBackend(abc.ABC):
    """One solver instance for one batch member (holds the warm start).

    Parameters
    ----------
    settings : dict, optional
        Solver settings; unknown keys are rejected by the solver where it
        can, and by :meth:`check_settings` otherwise.
    """

    #: registry name
    name = "backend"
    #: settings used unless overridden (recorded in manifests)
    DEFAULTS: dict = {}

    def __init__(self, settings=None):
        settings = {} if settings is None else dict(settings)
        unknown = set(settings) - set(self.DEFAULTS) - set(self.EXTRA_KEYS)
        if unknown:
            raise ValueError(f"{self.name}: unknown solver setting(s) {sorted(unknown)}; known: {sorted(self.DEFAULTS)}")
        self.settings = {**self.DEFAULTS, **settings}

    #: keys accepted in addition to DEFAULTS
    EXTRA_KEYS: tuple = ()

    @abc.abstractmethod
    def setup(self, form, g, lba, uba, z0=None) -> None:
        """Build the solver for ``form`` with first vectors ``g``, ``lba``, ``uba`` (and a first guess ``z0``)."""

    @abc.abstractmethod
    def _solve(self, g, lba, uba) -> SolveResult:
        """Update the vectors, solve warm-started."""

    def solve(self, g, lba, uba) -> SolveResult:
        """Solve; never raises (an exception becomes status ``"error"``)."""
        t0 = time.perf_counter()
        try:
            res = self._solve(g, lba, uba)
        except Exception as exc:  # a solver crash must not stop the control loop
            return SolveResult(None, "error", 0, time.perf_counter() - t0, native_status=f"{type(exc).__name__}: {exc}")
        return res

    def describe(self) -> dict:
        """Name and settings actually used (for manifests)."""
        return {"backend": self.name, "settings": dict(self.settings)}


def _osqp_status(s: str) -> str:
    s = s.lower()
    if s == "solved":
        return "ok"
    if "inaccurate" in s and "infeasible" not in s:
        return "inaccurate"
    if "maximum iterations" in s:
        return "max_iter"
    if "time limit" in s:
        return "time_limit"
    if "infeasible" in s:
        return "infeasible"
    return "error"
