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
from typing import NamedTuple

import numpy as np

from mimo_cmp import validation

STATUSES = ("ok", "inaccurate", "max_iter", "time_limit", "infeasible", "error")
USABLE = ("ok", "inaccurate")


class SolveResult(NamedTuple):
    """Outcome of one QP solve: ``z`` (or ``None``), status, iterations, wall time (s), the solver's own status.

    A named tuple (one per solve: cheaper to build than a frozen dataclass).
    """

    z: np.ndarray | None
    status: str
    iterations: int
    solve_time: float
    native_status: str = ""


# --- settings: checked by type and range when a backend (and so the controller) is built ---------------
def _flag(name, v):
    return validation.boolean(name, v)


def _int(lo=None, hi=None):
    return lambda name, v: validation.integer(name, v, lo=lo, hi=hi)


def _real(lo=None, hi=None, lo_open=False, hi_open=False, allow_inf=False):
    return lambda name, v: validation.real(name, v, lo=lo, hi=hi, lo_open=lo_open, hi_open=hi_open,
                                           allow_inf=allow_inf)


def _flag_or_int(lo, hi):
    def check(name, v):
        if isinstance(v, (bool, np.bool_)):
            return bool(v)
        return validation.integer(name, v, lo=lo, hi=hi)

    return check


def _choice(*options):
    return lambda name, v: validation.choice(name, v, options)


def _dict(name, v):
    if not isinstance(v, dict):
        raise TypeError(f"{name} must be a dict of options, got {v!r}")
    return dict(v)


#: OSQP's settings (osqp 1.x) and what each one may be
OSQP_SCHEMA = {
    "eps_abs": _real(lo=0.0), "eps_rel": _real(lo=0.0), "eps_prim_inf": _real(lo=0.0, lo_open=True),
    "eps_dual_inf": _real(lo=0.0, lo_open=True), "max_iter": _int(lo=1), "polishing": _flag,
    "polish_refine_iter": _int(lo=0), "warm_starting": _flag, "check_termination": _int(lo=0),
    "adaptive_rho": _flag_or_int(0, 3), "adaptive_rho_interval": _int(lo=0),
    "adaptive_rho_tolerance": _real(lo=1.0), "adaptive_rho_fraction": _real(lo=0.0, lo_open=True),
    "rho": _real(lo=0.0, lo_open=True), "sigma": _real(lo=0.0, lo_open=True),
    "alpha": _real(lo=0.0, hi=2.0, lo_open=True, hi_open=True), "delta": _real(lo=0.0, lo_open=True),
    "scaling": _int(lo=0), "scaled_termination": _flag, "verbose": _flag, "time_limit": _real(lo=0.0),
    "check_dualgap": _flag,
}


def check_settings(owner, settings, schema, *, prefix=None):
    """``settings`` (dict) checked against ``schema`` (name -> checker): a new dict of normalised values.

    Unknown names raise ``ValueError`` listing the known ones; a value of the wrong type raises
    ``TypeError``, one out of range ``ValueError``; both messages name the setting as
    ``solver_settings['NAME']`` of ``owner`` (or ``prefix['NAME']``, for nested options) and the value.
    """
    if not isinstance(settings, dict):
        raise TypeError(f"{owner}: solver_settings must be a dict, got {settings!r}")
    unknown = set(settings) - set(schema)
    if unknown:
        raise ValueError(f"{owner}: unknown solver setting(s) {sorted(map(str, unknown))}; known: {sorted(schema)}")
    prefix = f"{owner} solver_settings" if prefix is None else prefix
    return {k: schema[k](f"{prefix}[{k!r}]", v) for k, v in settings.items()}


class QPBackend(abc.ABC):
    """One solver instance for one batch member (holds the warm start).

    Parameters
    ----------
    settings : dict, optional
        Solver settings over :attr:`DEFAULTS`, each checked by type and range against
        :attr:`SCHEMA` when the backend is built (:func:`check_settings`): a controller with a
        bad setting is refused when it is constructed, not at its first solve.
    """

    #: registry name
    name = "backend"
    #: settings used unless overridden (recorded in manifests)
    DEFAULTS: dict = {}

    #: setting name -> checker ``(qualified_name, value) -> value`` (type and range); names outside it are refused
    SCHEMA: dict = {}

    def __init__(self, settings=None):
        settings = {} if settings is None else settings
        self.settings = {**self.DEFAULTS, **check_settings(self.name, settings, self.SCHEMA)}
        self._check_combination()

    def _check_combination(self):
        """Checks that involve several settings (after the per-setting ones); default none."""

    @abc.abstractmethod
    def setup(self, form, g, lba, uba, z0=None) -> None:
        """Build the solver for ``form`` with first vectors ``g``, ``lba``, ``uba`` (and a first guess ``z0``)."""

    @abc.abstractmethod
    def _solve(self, g, lba, uba) -> SolveResult:
        """Update the vectors, solve warm-started."""

    #: ``True`` for an active-set method whose successful solution satisfies every constraint to its own
    #: tolerance (far below the controller's plan check, which then only checks that it is finite)
    EXACT = False

    def vector_layout(self, form):
        """Where this backend keeps ``g``, ``lba``, ``uba`` of ``form``, for a controller that fills them in place.

        Returns
        -------
        (L, c) or None
            ``L`` (k, n + 2m) and ``c`` (k,): the backend reads its per-step numbers from one buffer
            ``L [g; lba; uba] + c`` after :meth:`attach` (a row of a missing bound has ``L`` zero and
            the backend's stand-in for infinity in ``c``; the simple bounds are constants). The
            controller computes the buffer in the same matrix-vector product as its estimator.
            ``None``: not supported (the controller passes the vectors to :meth:`solve`).
        """
        return None

    def attach(self, buffer) -> None:
        """Read the vectors from ``buffer`` (laid out as :meth:`vector_layout` says) in :meth:`solve_attached`."""
        raise NotImplementedError(f"{self.name} has no in-place vectors")

    def solve_attached(self) -> SolveResult:
        """Solve with the vectors in the attached buffer; never raises (an exception becomes ``"error"``)."""
        t0 = time.perf_counter()
        try:
            return self._solve_attached()
        except Exception as exc:  # a solver crash must not stop the control loop
            return SolveResult(None, "error", 0, time.perf_counter() - t0, native_status=f"{type(exc).__name__}: {exc}")

    def _solve_attached(self) -> SolveResult:
        raise NotImplementedError(f"{self.name} has no in-place vectors")

    def set_matrices(self, H=None, A=None) -> None:
        """New values of ``H`` (n, n) and ``A`` (m, n) for the next :meth:`solve` (same shapes and pattern).

        For the re-linearised MPC, whose QP keeps its structure and changes its numbers every
        step. Backends that cannot change their matrices raise ``NotImplementedError``.
        """
        raise NotImplementedError(f"{self.name} cannot update its QP matrices")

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
