"""Profile control on one wafer: zone pressures from an incoming thickness profile and a target.

The removal at the ``N`` metrology sites is linear in the four zone pressures of a recipe
step, ``removal = offset + G p`` (``G`` ``(N, 4)`` nm/kPa: the Preston rate map times the
step's effective time, :func:`recipe_gain`; ``offset`` the removal that does not depend on
``p``: other steps of the recipe, a run-to-run offset). ``G`` is tall, so the zones can only
approximate a target removal ``t = incoming - final``; three ways to choose ``p``:

least squares (:func:`solve_ls`)
    ``min sum_j w_j r_j^2`` with ``r = offset + G p - t`` and the site weights ``w`` (area
    weights of the grid), unconstrained.
truncated SVD (:func:`solve_tsvd`)
    the pseudo-inverse of ``W^(1/2) G = U S V^T`` kept to its ``k`` largest singular values,
    applied to the correction from a reference recipe ``p_ref`` (default: the uniform pressure
    that gives the mean target removal), as SVD control acts on deviations from a nominal
    operating point: ``p = p_ref + sum_{i<k} v_i (u_i^T W^(1/2) e) / s_i``, ``e = t - offset - G p_ref``
    (only the well-conditioned directions are corrected). At full rank it is the least squares
    answer, whatever ``p_ref``.
constrained QP (:func:`solve_qp`)
    ``min sum_j w_j r_j^2 + rho sum_i (p_i - p_(i+1))^2`` subject to the pressure bounds
    ``p_min <= p <= p_max`` and the wall limit ``|p_i - p_(i+1)| <= dp_max`` (the MPC's
    0.5 psi), solved by OSQP directly with explicit settings (:data:`QP_SETTINGS`, polished
    to the exact active set); when the unconstrained minimiser already satisfies every limit
    it is the solution and OSQP is not called. ``rho`` (nm^2/kPa^2) is a smoothness weight.

Every answer says whether the target was *reachable*: a target that asks for negative
removal somewhere, that leaves a weighted RMS residual above ``reach_tol_nm``, or whose best
fit presses against a bound or the wall limit gets a ``closest_achievable`` status and
flags that say why (the QP's answer is then the closest achievable one). Least squares
and SVD answers outside the limits are flagged ``violates_limits``, not clipped.

:func:`map_svd` gives the singular values and directions of the map: which profile shapes
four zones can correct at all.

Units: pressures kPa, thickness and removal nm, time s.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from mimo_cmp import validation as val
from mimo_cmp.metrics import DEFAULT_DP_MAX_PSI
from mimo_cmp.units import kpa_to_psi, psi_to_kpa
from mimo_cmp.wafer.geometry import N_ZONES

__all__ = ["PressureLimits", "ProfileProblem", "ProfileSolution", "MapSVD", "QP_SETTINGS", "recipe_gain",
           "removal_target", "solve_ls", "solve_tsvd", "solve_qp", "map_svd", "incoming_shapes",
           "wall_difference_matrix", "uniform_pressure", "evaluate"]

#: OSQP settings of the profile QP (explicit: defaults differ between OSQP versions and interfaces).
QP_SETTINGS = {"eps_abs": 1e-9, "eps_rel": 1e-9, "eps_prim_inf": 1e-9, "eps_dual_inf": 1e-9, "max_iter": 100000,
               "polishing": True, "polish_refine_iter": 10, "delta": 1e-9, "rho": 0.1, "adaptive_rho": True,
               "scaling": 10, "check_termination": 25, "verbose": False}
#: Default pressure range of a profile, psi (assumptions: 0.5 psi keeps every chamber inflated and well
#: above the valve dead band; 3 psi is the upper end of low-down-force copper/low-k polishing).
P_MIN_PSI = 0.5
P_MAX_PSI = 3.0
#: Wall limit, psi: the package's one wall limit (the MPC's dp_max and the comparison's allowance).
DP_MAX_PSI = DEFAULT_DP_MAX_PSI
#: Default smoothness weight, nm^2 / kPa^2 (a mild tie between neighbouring zones).
SMOOTHNESS = 1.0
#: Default reach tolerance: weighted RMS residual above which a target is out of reach, as a share of the
#: mean target removal (1 %: the order of the residual the zone transitions leave on a flat target) ...
REACH_TOL_REL = 0.01
#: ... but never below what metrology resolves (twice its 1 nm noise), nm.
REACH_TOL_MIN_NM = 2.0


def wall_difference_matrix() -> np.ndarray:
    """``(3, 4)`` matrix of the wall differences ``p_i - p_(i+1)``."""
    return np.eye(N_ZONES - 1, N_ZONES) - np.eye(N_ZONES - 1, N_ZONES, 1)


@dataclass(frozen=True, eq=False)
class PressureLimits:
    """Admissible zone pressures of a profile.

    Parameters
    ----------
    p_min_kpa, p_max_kpa : float or (4,) array_like, kPa
        Bounds per zone (defaults 0.5 and 3 psi).
    dp_max_kpa : float, kPa
        Largest difference across a shared wall (default 0.5 psi; ``inf`` for none).

    Raises
    ------
    ValueError
        If no pressure vector satisfies all the limits.
    """

    p_min_kpa: np.ndarray = field(default_factory=lambda: psi_to_kpa(P_MIN_PSI))
    p_max_kpa: np.ndarray = field(default_factory=lambda: psi_to_kpa(P_MAX_PSI))
    dp_max_kpa: float = field(default_factory=lambda: psi_to_kpa(DP_MAX_PSI))

    def __post_init__(self):
        lo = val.per_element("p_min_kpa", self.p_min_kpa, N_ZONES, lo=0.0, unit="kPa")
        hi = val.per_element("p_max_kpa", self.p_max_kpa, N_ZONES, unit="kPa")
        if np.any(hi <= lo):
            raise ValueError(f"p_max_kpa {hi.tolist()} must exceed p_min_kpa {lo.tolist()} in every zone")
        dp = val.positive("dp_max_kpa", self.dp_max_kpa, unit="kPa", allow_inf=True)
        # the walls make a chain: propagate the feasible interval of each zone from the centre out
        a, b = lo[0], hi[0]
        for i in range(1, N_ZONES):
            a, b = max(lo[i], a - dp), min(hi[i], b + dp)
            if a > b:
                raise ValueError(f"no pressures satisfy p_min_kpa {lo.tolist()}, p_max_kpa {hi.tolist()} and "
                                 f"dp_max_kpa {dp:g} together (zone {i + 1})")
        object.__setattr__(self, "p_min_kpa", lo)
        object.__setattr__(self, "p_max_kpa", hi)
        object.__setattr__(self, "dp_max_kpa", dp)

    def violations(self, p_kpa, tol=1e-9) -> list:
        """Messages for each limit ``p`` violates by more than ``tol`` kPa (empty: admissible)."""
        p = np.asarray(p_kpa, dtype=float)
        out = []
        psi, lo, hi = kpa_to_psi(p), kpa_to_psi(self.p_min_kpa), kpa_to_psi(self.p_max_kpa)
        for i in range(N_ZONES):
            if p[i] < self.p_min_kpa[i] - tol:
                out.append(f"zone {i + 1} below p_min ({psi[i]:.3f} < {lo[i]:.3f} psi)")
            if p[i] > self.p_max_kpa[i] + tol:
                out.append(f"zone {i + 1} above p_max ({psi[i]:.3f} > {hi[i]:.3f} psi)")
        d = wall_difference_matrix() @ p
        for i in range(N_ZONES - 1):
            if abs(d[i]) > self.dp_max_kpa + tol:
                out.append(f"wall ({i + 1},{i + 2}) above dp_max ({kpa_to_psi(abs(d[i])):.3f} > "
                           f"{kpa_to_psi(self.dp_max_kpa):.3f} psi)")
        return out

    def active(self, p_kpa, tol=1e-6) -> list:
        """Messages for each limit ``p`` presses against (within ``tol`` kPa)."""
        p = np.asarray(p_kpa, dtype=float)
        out = []
        for i in range(N_ZONES):
            if p[i] <= self.p_min_kpa[i] + tol:
                out.append(f"zone {i + 1} at p_min {kpa_to_psi(self.p_min_kpa[i]):.3g} psi")
            if p[i] >= self.p_max_kpa[i] - tol:
                out.append(f"zone {i + 1} at p_max {kpa_to_psi(self.p_max_kpa[i]):.3g} psi")
        d = wall_difference_matrix() @ p
        for i in range(N_ZONES - 1):
            if np.isfinite(self.dp_max_kpa) and abs(d[i]) >= self.dp_max_kpa - tol:
                out.append(f"wall ({i + 1},{i + 2}) at dp_max {kpa_to_psi(self.dp_max_kpa):.3g} psi")
        return out

    def clip(self, p_kpa) -> np.ndarray:
        """``p`` clipped to the bounds (the wall limit is not enforced), kPa."""
        return np.clip(np.asarray(p_kpa, dtype=float), self.p_min_kpa, self.p_max_kpa)

    def to_dict(self) -> dict:
        """Plain description (kPa)."""
        return {"p_min_kpa": self.p_min_kpa.tolist(), "p_max_kpa": self.p_max_kpa.tolist(),
                "dp_max_kpa": self.dp_max_kpa}


def recipe_gain(model, radii_mm, effective_time_s) -> np.ndarray:
    """Removal per kPa of each zone for a recipe step, ``(N, 4)`` nm/kPa.

    Parameters
    ----------
    model : PrestonModel
    radii_mm : (N,) array_like, mm
        Metrology sites.
    effective_time_s : float, s
        Dose per kPa of set pressure that the step delivers (its hold time plus the share of
        the ramps that belongs to it, :meth:`mimo_cmp.wafer.cascade.Recipe.dose_weights`).

    Returns
    -------
    (N, 4) ndarray, nm/kPa
    """
    t = val.positive("effective_time_s", effective_time_s, unit="s")
    return model.rate_matrix(radii_mm) * t


def removal_target(incoming_nm, final_nm, n_sites) -> tuple:
    """Target removal ``incoming - final`` with the checks of a thickness profile.

    Parameters
    ----------
    incoming_nm : (N,) array_like, nm
        Incoming film thickness at the sites; must be ``>= 0``.
    final_nm : float or (N,) array_like, nm
        Thickness wanted after the polish, ``>= 0``.
    n_sites : int
        ``N``, the number of metrology sites.

    Returns
    -------
    target : (N,) ndarray, nm
    flags : list of str
        Non-empty when the target asks for negative removal somewhere (material cannot be
        added: the answer will be the closest achievable).
    """
    n = val.positive_int("n_sites", n_sites)
    inc = val.array("incoming_nm", incoming_nm, unit="nm")
    if inc.shape != (n,):
        raise ValueError(f"incoming_nm must have {n} values (one per metrology site), got shape {inc.shape}")
    if np.any(inc < 0):
        raise ValueError(f"incoming_nm must be >= 0 nm (a thickness), got min {inc.min():g} nm")
    fin = val.per_element("final_nm", final_nm, n, lo=0.0, unit="nm")
    target = inc - fin
    flags = []
    neg = int(np.sum(target < 0))
    if neg:
        flags.append(f"target asks for negative removal at {neg} site(s) (final thicker than incoming by up to "
                     f"{-target.min():.3g} nm): not reachable")
    return target, flags


@dataclass(frozen=True, eq=False)
class ProfileProblem:
    """One wafer's profile problem: ``min sum_j w_j (offset + G p - target)_j^2 (+ smoothness)``.

    Parameters
    ----------
    gain : (N, 4) array_like, nm/kPa
        Removal per kPa of each zone (:func:`recipe_gain`).
    target : (N,) array_like, nm
        Removal wanted at each site (:func:`removal_target`).
    weights : (N,) array_like, optional
        Site weights (default equal; the grid's area weights in the studies), normalised.
    offset : (N,) array_like, nm, optional
        Removal that does not depend on ``p`` (default 0).
    limits : PressureLimits
    smoothness : float, nm^2 / kPa^2
        Weight ``rho`` of the wall differences in the QP (least squares and SVD ignore it).
    reach_tol_nm : float, nm, optional
        Weighted RMS residual above which the target is flagged out of the zones' reach
        (default: :data:`REACH_TOL_REL` of the weighted mean target removal, at least
        :data:`REACH_TOL_MIN_NM`).
    flags : sequence of str
        Flags of the target itself (from :func:`removal_target`).
    """

    gain: np.ndarray
    target: np.ndarray
    weights: np.ndarray | None = None
    offset: np.ndarray | None = None
    limits: PressureLimits = field(default_factory=PressureLimits)
    smoothness: float = SMOOTHNESS
    reach_tol_nm: float | None = None
    flags: tuple = ()

    def __post_init__(self):
        g = val.array("gain", self.gain, (None, N_ZONES), unit="nm/kPa")
        n = g.shape[0]
        if n < N_ZONES:
            raise ValueError(f"gain must have at least {N_ZONES} rows (sites), got {n}")
        t = val.array("target", self.target, unit="nm")
        if t.shape != (n,):
            raise ValueError(f"target must have {n} values (one per row of gain), got shape {t.shape}")
        w = np.full(n, 1.0 / n) if self.weights is None else val.array("weights", self.weights, (n,), lo=0.0)
        if not w.sum() > 0:
            raise ValueError("weights must not all be zero")
        w = w / w.sum()
        off = np.zeros(n) if self.offset is None else val.array("offset", self.offset, (n,), unit="nm")
        if not isinstance(self.limits, PressureLimits):
            raise TypeError(f"limits must be a PressureLimits, got {type(self.limits).__name__}")
        for k, v in (("gain", g), ("target", t), ("weights", w), ("offset", off)):
            v = np.array(v, dtype=float)
            v.setflags(write=False)
            object.__setattr__(self, k, v)
        object.__setattr__(self, "smoothness", val.nonnegative("smoothness", self.smoothness, unit="nm^2/kPa^2"))
        tol = self.reach_tol_nm
        if tol is None:
            tol = max(REACH_TOL_REL * abs(float(w @ (t - off))), REACH_TOL_MIN_NM)
        object.__setattr__(self, "reach_tol_nm", val.positive("reach_tol_nm", tol, unit="nm"))
        object.__setattr__(self, "flags", tuple(self.flags))

    @property
    def n(self) -> int:
        """Number of sites ``N``."""
        return int(self.gain.shape[0])

    def residual(self, p_kpa) -> np.ndarray:
        """``offset + G p - target``, ``(N,)`` nm."""
        return self.offset + self.gain @ np.asarray(p_kpa, dtype=float) - self.target

    def fit_error(self, p_kpa) -> float:
        """Weighted mean square residual ``sum_j w_j r_j^2``, nm^2."""
        r = self.residual(p_kpa)
        return float(self.weights @ r**2)

    def objective(self, p_kpa) -> float:
        """The QP's objective: :meth:`fit_error` plus ``rho`` times the squared wall differences, nm^2."""
        d = wall_difference_matrix() @ np.asarray(p_kpa, dtype=float)
        return self.fit_error(p_kpa) + self.smoothness * float(d @ d)

    def quadratic(self):
        """The objective as ``p^T H p / 2 + g^T p + c``: ``(H (4, 4), g (4,), c)``."""
        W = self.weights
        G = self.gain
        b = self.target - self.offset
        D = wall_difference_matrix()
        H = 2.0 * (G.T @ (W[:, None] * G) + self.smoothness * D.T @ D)
        g = -2.0 * G.T @ (W * b)
        c = float(W @ b**2)
        return H, g, c

    def weighted(self):
        """``W^(1/2) G`` and ``W^(1/2) (target - offset)``: the least squares system."""
        sw = np.sqrt(self.weights)
        return sw[:, None] * self.gain, sw * (self.target - self.offset)


@dataclass(frozen=True, eq=False)
class ProfileSolution:
    """Zone pressures for one wafer and how good they are.

    Attributes
    ----------
    method : str
        ``"ls"``, ``"svd"`` (with ``rank``) or ``"qp"``.
    pressures_kpa : (4,) ndarray, kPa
    removal_nm : (N,) ndarray, nm
        Predicted removal ``offset + G p``.
    residual_nm : (N,) ndarray, nm
        ``removal - target``.
    rms_residual_nm : float, nm
        Weighted RMS of the residual.
    objective : float, nm^2
        :meth:`ProfileProblem.objective` at ``p``.
    status : str
        ``"optimal"`` (the target is reachable and was reached), ``"closest_achievable"``
        (flagged: see ``flags``) or ``"violates_limits"`` (least squares or SVD outside the
        limits; flagged).
    reachable : bool
    flags : tuple of str
        Why the answer is not the target (empty when reachable).
    rank : int
        Directions used (4 except for a truncated SVD).
    solver : dict
        Solver status, iterations, time, KKT residuals (the QP).
    """

    method: str
    pressures_kpa: np.ndarray
    removal_nm: np.ndarray
    residual_nm: np.ndarray
    rms_residual_nm: float
    objective: float
    status: str
    reachable: bool
    flags: tuple = ()
    rank: int = N_ZONES
    solver: dict = field(default_factory=dict)

    @property
    def pressures_psi(self) -> np.ndarray:
        """The pressures in psi, ``(4,)``."""
        return kpa_to_psi(self.pressures_kpa)


def _finish(problem, method, p, *, rank=N_ZONES, solver=None, constrained):
    p = np.asarray(p, dtype=float)
    removal = problem.offset + problem.gain @ p
    res = removal - problem.target
    rms = float(np.sqrt(problem.weights @ res**2))
    flags = list(problem.flags)
    if rms > problem.reach_tol_nm:
        flags.append(f"residual {rms:.3g} nm RMS above reach_tol_nm = {problem.reach_tol_nm:g} nm: the shape is "
                     "outside the reach of the four zones")
    if constrained:
        flags += [f"limit active: {m}" for m in problem.limits.active(p)]
        bad = problem.limits.violations(p, tol=1e-6)
        status_bad = False
    else:
        bad = problem.limits.violations(p)
        flags += [f"violates limits: {m}" for m in bad]
        status_bad = bool(bad)
    if constrained and bad:  # cannot happen with a solved QP: say so loudly
        flags += [f"SOLVER ERROR, limits violated: {m}" for m in bad]
        status_bad = True
    reachable = not flags
    status = "violates_limits" if status_bad else ("optimal" if reachable else "closest_achievable")
    for a in (p, removal, res):
        a.setflags(write=False)
    return ProfileSolution(method=method, pressures_kpa=p, removal_nm=removal, residual_nm=res,
                           rms_residual_nm=rms, objective=problem.objective(p), status=status, reachable=reachable,
                           flags=tuple(flags), rank=rank, solver=solver or {})


def evaluate(problem, p_kpa, method="given") -> ProfileSolution:
    """Judge given zone pressures (a fixed recipe) on a problem, like a solver's answer.

    Parameters
    ----------
    problem : ProfileProblem
    p_kpa : (4,) array_like, kPa
    method : str
        Label of the answer.

    Returns
    -------
    ProfileSolution
        ``status`` ``"violates_limits"`` if ``p`` is outside the limits.
    """
    _check_problem(problem)
    p = val.array("p_kpa", p_kpa, (N_ZONES,), unit="kPa")
    return _finish(problem, str(method), np.array(p), constrained=False)


def _check_problem(problem):
    if not isinstance(problem, ProfileProblem):
        raise TypeError(f"problem must be a ProfileProblem, got {type(problem).__name__}")


def solve_ls(problem: ProfileProblem) -> ProfileSolution:
    """Weighted least squares, unconstrained (the module docstring).

    Parameters
    ----------
    problem : ProfileProblem

    Returns
    -------
    ProfileSolution
        ``status`` ``"violates_limits"`` when the answer is outside the limits.
    """
    _check_problem(problem)
    A, b = problem.weighted()
    p, *_ = np.linalg.lstsq(A, b, rcond=None)
    return _finish(problem, "ls", p, constrained=False)


def uniform_pressure(problem: ProfileProblem) -> np.ndarray:
    """The uniform zone pressure whose removal has the target's weighted mean, ``(4,)`` kPa."""
    _check_problem(problem)
    w = problem.weights
    need = float(w @ (problem.target - problem.offset))
    per_kpa = float(w @ problem.gain.sum(axis=1))
    if not per_kpa > 0:
        raise ValueError("the map removes nothing at uniform pressure: no uniform reference")
    return np.full(N_ZONES, need / per_kpa)


def solve_tsvd(problem: ProfileProblem, *, rank=None, rcond=0.05, p_ref=None) -> ProfileSolution:
    """Truncated-SVD pseudo-inverse about a reference recipe (the module docstring).

    Parameters
    ----------
    problem : ProfileProblem
    rank : int, optional
        Number of directions kept, 1..4. Default: those with ``s_i >= rcond s_1``.
    rcond : float
        Relative singular-value threshold when ``rank`` is not given, in ``(0, 1]``.
    p_ref : (4,) array_like, kPa, optional
        Reference recipe the correction starts from (default :func:`uniform_pressure`).

    Returns
    -------
    ProfileSolution
        With ``rank`` set; at ``rank = 4`` equal to :func:`solve_ls`.
    """
    _check_problem(problem)
    A, b = problem.weighted()
    ref = uniform_pressure(problem) if p_ref is None else val.array("p_ref", p_ref, (N_ZONES,), unit="kPa")
    U, s, Vt = np.linalg.svd(A, full_matrices=False)
    if rank is None:
        rc = val.real("rcond", rcond, lo=0.0, hi=1.0, lo_open=True)
        k = int(np.sum(s >= rc * s[0]))
    else:
        k = val.integer("rank", rank, lo=1, hi=N_ZONES)
    coef = (U[:, :k].T @ (b - A @ ref)) / s[:k]
    p = ref + Vt[:k].T @ coef
    return _finish(problem, "svd", p, rank=k, constrained=False,
                   solver={"singular_values": s.tolist(), "rank": k, "p_ref_kpa": ref.tolist()})


def _osqp_solve(H, g, limits, settings):
    import osqp
    import scipy.sparse as sp

    D = wall_difference_matrix()
    A = np.vstack([np.eye(N_ZONES), D])
    dp = limits.dp_max_kpa if np.isfinite(limits.dp_max_kpa) else 1e30
    lo = np.concatenate([limits.p_min_kpa, np.full(N_ZONES - 1, -dp)])
    hi = np.concatenate([limits.p_max_kpa, np.full(N_ZONES - 1, dp)])
    # scale the objective to order one: OSQP's tolerances are absolute
    scale = float(np.trace(H)) / N_ZONES
    solver = osqp.OSQP()
    solver.setup(P=sp.triu(sp.csc_matrix(H / scale), format="csc"), q=g / scale, A=sp.csc_matrix(A), l=lo, u=hi,
                 **settings)
    res = solver.solve(raise_error=False)
    return res, A, lo, hi, scale


def solve_qp(problem: ProfileProblem, *, settings=None) -> ProfileSolution:
    """Constrained QP: bounds, wall limit, smoothness; OSQP (the module docstring).

    Parameters
    ----------
    problem : ProfileProblem
    settings : dict, optional
        OSQP settings over :data:`QP_SETTINGS` (unknown keys are refused by OSQP).

    Returns
    -------
    ProfileSolution
        ``solver`` holds OSQP's status, iterations, polish status, time and the KKT
        residuals (stationarity and complementarity) computed from the answer.

    Raises
    ------
    RuntimeError
        If OSQP does not solve the problem (it is always feasible and convex, so this
        is a solver failure, never a property of the target).
    """
    _check_problem(problem)
    H, g, _ = problem.quadratic()
    s = {**QP_SETTINGS, **(settings or {})}
    t0 = time.perf_counter()
    p_free = np.linalg.solve(H, -g)
    if not problem.limits.violations(p_free, tol=0.0):
        # every limit inactive: the unconstrained minimiser is the QP's solution (KKT, zero multipliers)
        info = {"solver": "unconstrained minimiser (no limit active)", "status": "solved", "iterations": 0,
                "polish": 0, "solve_time_s": time.perf_counter() - t0,
                "kkt_stationarity": float(np.max(np.abs(H @ p_free + g))), "kkt_complementarity": 0.0}
        return _finish(problem, "qp", p_free, solver=info, constrained=True)
    res, A, lo, hi, scale = _osqp_solve(H, g, problem.limits, s)
    elapsed = time.perf_counter() - t0
    status = str(res.info.status)
    if res.x is None or not np.all(np.isfinite(res.x)) or status not in ("solved", "solved inaccurate"):
        raise RuntimeError(f"OSQP did not solve the profile QP: status {status!r}")
    p = np.asarray(res.x, dtype=float)
    y = np.asarray(res.y, dtype=float) * scale  # multipliers of the unscaled problem
    stat = H @ p + g + A.T @ y
    ax = A @ p
    compl = np.maximum(np.minimum(y, 0.0) * (ax - lo), 0.0) + np.maximum(np.maximum(y, 0.0) * (hi - ax), 0.0)
    info = {"solver": "osqp", "status": status, "iterations": int(res.info.iter),
            "polish": int(res.info.status_polish), "solve_time_s": elapsed,
            "kkt_stationarity": float(np.max(np.abs(stat))), "kkt_complementarity": float(np.max(np.abs(compl)))}
    return _finish(problem, "qp", p, solver=info, constrained=True)


@dataclass(frozen=True, eq=False)
class MapSVD:
    """Singular values and directions of the weighted map ``W^(1/2) G = U S V^T``.

    Attributes
    ----------
    sigma : (4,) ndarray, nm/kPa
        Singular values, descending.
    V : (4, 4) ndarray
        Pressure directions (columns, unit norm in kPa).
    shapes : (N, 4) ndarray, nm/kPa
        Removal profile of each pressure direction, ``G v_i`` (column ``i``): the profile
        shape that direction ``i`` corrects, with gain ``sigma_i``.
    condition_number : float
    """

    sigma: np.ndarray
    V: np.ndarray
    shapes: np.ndarray
    condition_number: float


def map_svd(gain, weights=None) -> MapSVD:
    """The SVD of the (weighted) ``N x 4`` map.

    Parameters
    ----------
    gain : (N, 4) array_like, nm/kPa
    weights : (N,) array_like, optional
        Site weights (normalised; default equal).

    Returns
    -------
    MapSVD
        Directions signed so that each shape's largest entry is positive.
    """
    g = val.array("gain", gain, (None, N_ZONES), unit="nm/kPa")
    w = np.full(g.shape[0], 1.0 / g.shape[0]) if weights is None else val.array("weights", weights, (g.shape[0],),
                                                                              lo=0.0)
    w = w / w.sum()
    _, s, Vt = np.linalg.svd(np.sqrt(w)[:, None] * g, full_matrices=False)
    V = Vt.T.copy()
    shapes = g @ V
    sign = np.sign(shapes[np.argmax(np.abs(shapes), axis=0), np.arange(N_ZONES)])
    V *= sign
    shapes *= sign
    return MapSVD(sigma=s, V=V, shapes=shapes, condition_number=float(s[0] / s[-1]) if s[-1] > 0 else np.inf)


def incoming_shapes(radii_mm, *, mean_nm=1000.0, amplitude_nm=20.0, wafer_radius_mm=150.0) -> dict:
    """Incoming thickness profiles of the single-wafer study, nm.

    Named after the removal signature that left them (the previous step polished that
    region fast, so it arrives thin), ``rho = r / R``:

    * ``centre_fast``: ``-a (1 - rho^2)``, thin at the centre;
    * ``edge_fast``: ``-a rho^8``, thin at the edge;
    * ``W``: ``a cos(2 pi rho)``, thick at centre and edge, thin at mid-radius (a W across the
      diameter);
    * ``M``: ``-a cos(2 pi rho)``, the opposite.

    Parameters
    ----------
    radii_mm : (N,) array_like, mm
    mean_nm : float, nm
        Base thickness.
    amplitude_nm : float, nm
        ``a``.
    wafer_radius_mm : float, mm

    Returns
    -------
    dict name -> (N,) ndarray, nm
    """
    r = val.array("radii_mm", radii_mm, (None,), lo=0.0, unit="mm")
    m = val.positive("mean_nm", mean_nm, unit="nm")
    a = val.nonnegative("amplitude_nm", amplitude_nm, unit="nm")
    rho = r / val.positive("wafer_radius_mm", wafer_radius_mm, unit="mm")
    return {
        "centre_fast": m - a * (1.0 - rho**2),
        "edge_fast": m - a * rho**8,
        "W": m + a * np.cos(2 * np.pi * rho),
        "M": m - a * np.cos(2 * np.pi * rho),
    }
