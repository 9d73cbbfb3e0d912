r"""The physical limit: the time-optimal step response of the nonlinear head.

:func:`time_optimal_response` computes, for a step from the equilibrium at
``p0`` to the set pressures ``r``, the smallest number of controller samples
``N`` after which *some* valve command sequence keeps every chamber pressure
inside the band ``|p - r| <= band`` (default 0.02 psi, the paper's accuracy
specification and the band of :func:`mimo_cmp.metrics.response_time`).
``t_star = N dt`` is then the response time of the best conceivable 10 ms
digital controller on this plant.

Formulation (an optimal-control problem on the *exact* nonlinear model)
----------------------------------------------------------------------
* **Plant**: :func:`mimo_cmp.plants.head.dynamics` through its CasADi backend,
  the same equations the simulator integrates, except that the non-smooth flow
  limits ``clip((p_valve - p)/R, -vent_max, fill_max)`` are replaced, in the
  OCP only, by a softplus-smoothed clip of width ``smooth_flow`` = 0.1 cm^3/s
  (0.2-0.5 % of the limits). With the exact ``fmin``/``fmax``, IPOPT stalls
  (hits its iteration limit) near the feasibility boundary, where the optimal
  commands ride the fill limit. The bound is therefore **verified**: the
  optimal command sequence is replayed on the exact model with the
  simulator's :func:`~mimo_cmp.sim.simulator.rk4` (same parameters, the same
  :data:`~mimo_cmp.plants.head.SIM_SUBSTEPS` sub-steps), and an ``N`` counts as feasible only if the replay keeps the full
  band (``verified_on_exact_model``). To leave room for the smoothing error
  (about 3e-4 kPa) the OCP asks for the band narrowed by ``band_margin_kpa``
  = 1e-3 kPa.
* **Commands**: piecewise constant on the controller grid ``dt`` (10 ms
  zero-order hold, no faster switching), ``0 <= u <= 10 V`` (the valves'
  rated range). No sensor noise, no dead band, no D/A quantisation: those
  only make a real controller slower.
* **Integration**: multiple shooting, one node per sample, RK4 with the
  simulator's sub-steps per sample (:data:`~mimo_cmp.plants.head.SIM_SUBSTEPS`).
* **Time**: bisection on ``N`` (feasibility is assumed monotone in ``N``),
  between the rigorous :func:`mass_bound` (below it no ``N`` is tried) and
  the first feasible ``N`` of a doubling search (from 10 samples up to ``n_max``). For a given ``N`` an *elastic* feasibility
  problem is solved: minimise the total band violation
  ``sum_k sum_i s_ki`` subject to ``|p_k,i - r_i| <= band + s_ki``,
  ``s >= 0``, for every sample ``k = N .. N + n_hold`` (the hold horizon),
  plus a small penalty on command moves. ``N`` is feasible when the
  violation is below ``feas_tol_kpa`` *and* the replay on the exact
  simulator keeps the band. The elastic form is always feasible, so IPOPT
  converges instead of wandering in its restoration phase on infeasible
  ``N``.
* **Staying**: at the end of the hold horizon the valve outlet pressures
  must be within ``terminal_tol_kpa`` of ``r`` (the flows have nearly died
  out: "equilibrium-ish"), so the pressures can stay in the band after the
  horizon; set ``terminal_tol_kpa=None`` to drop it.

What the numbers guarantee
--------------------------
``t_star_overall`` (= ``N* dt``) is the time at which *all* zones are in their
bands for good. Every controller of sample time ``dt`` whose response time
(max over zones, measured on the true pressures, at the samples) is shorter
would contradict the optimum; so ``t_star_overall`` is the lower bound to
compare controllers' max-over-zone response times with, as a ratio
``t_controller / t_star_overall >= 1``. Two honest caveats:

1. IPOPT is a local solver. ``N* - 1`` being infeasible is IPOPT's finding from
   several starting points (``n_starts``), not a certificate. A rigorous but
   weak certificate is :func:`mass_bound` (gas must flow in at no more than
   the fill limit); the result reports it too.
2. The band is checked at the sample instants, as the metric does.

``t_star`` per zone is the time each zone enters its band for good *under the
optimal policy for the overall time* (the same command sequence). It is not
the minimum time of that zone alone (a policy that favours one zone can bring
it in sooner) and so it is *not* a lower bound per zone; it is a useful
reference for per-zone ratios only.
"""

from __future__ import annotations

import time as _time
from dataclasses import dataclass, field

import numpy as np

from mimo_cmp import validation
from mimo_cmp.plants.head import (
    NX,
    SIM_SUBSTEPS,
    SL_P,
    SL_VALVE,
    casadi_ops,
    casadi_params,
    chamber_volume,
    dynamics,
    prepare,
    steady_state,
)
from mimo_cmp.plants.params import N_ZONES, VALVE_RATED_RANGE_V, HeadParams
from mimo_cmp.units import psi_to_kpa

__all__ = ["TimeOptimalResult", "time_optimal_response", "mass_bound", "replay"]


@dataclass
class TimeOptimalResult:
    """Result of :func:`time_optimal_response`.

    Attributes
    ----------
    t_star_overall : float, s
        Minimum time after which all zones stay in their band (the lower bound
        for a controller's max-over-zones response time), ``nan`` on failure.
    t_star : (4,) ndarray, s
        Per zone: when that zone enters its band for good under the optimal
        policy for the overall time (not a per-zone bound, see module docstring).
    u : (N, 4) ndarray, V
        Optimal commands over the ``N = N* + n_hold`` samples.
    p : (N + 1, 4) ndarray, kPa
        Chamber pressures at the samples ``0 .. N`` (OCP solution).
    p_exact : (N + 1, 4) ndarray, kPa
        The same, replaying ``u`` on the simulator's RK4.
    status : str
        ``"optimal"`` (bisection converged, replay verified, and every IPOPT solve at
        ``N* - 1`` converged, so its infeasibility is IPOPT's converged finding, or ``N* - 1``
        lies below the mass bound); ``"unconfirmed"`` (``N*`` verified, but IPOPT did not
        converge on ``N* - 1``: the number may be above the true minimum, do not use it as a
        bound without a look); ``"n_max_infeasible"`` (no feasible N up to ``n_max``); or
        ``"solver_failed"``. On the last two, ``t_star_overall`` is ``nan``.
    verified_on_exact_model : bool
        The replay on the exact model keeps the band from ``N*`` on.
    n_star : int
        Number of samples ``N*`` (``-1`` on failure).
    mass_bound_s : float
        Rigorous lower bound of :func:`mass_bound` (max over zones).
    solver_stats : dict
        Per tried N: violation, IPOPT status, wall time; totals.
    """

    t_star_overall: float
    t_star: np.ndarray
    u: np.ndarray
    p: np.ndarray
    p_exact: np.ndarray
    status: str
    verified_on_exact_model: bool
    n_star: int
    mass_bound_s: float
    dt: float
    band_kpa: float
    solver_stats: dict = field(default_factory=dict)


def _check_head(head):
    if not isinstance(head, HeadParams):
        raise validation.InputTypeError(f"head must be a HeadParams (e.g. Plant.default().head), got "
                                        f"{type(head).__name__}")
    return head


def _check_pressures(p0, r):
    """``p0_kpa`` and ``r_kpa``: (4,) finite gauge pressures (never flattened)."""
    out = []
    for name, v in (("p0_kpa", p0), ("r_kpa", r)):
        v = validation.array(name, v, (N_ZONES,), unit="kPa")
        if np.any(v < 0):
            raise validation.InputValueError(f"{name} = {v.tolist()} kPa: gauge pressures below 0 cannot be held "
                                             "(the valves cannot draw vacuum)")
        out.append(v)
    return out


def _check_targets(head, p0, r, u_max):
    p0, r = _check_pressures(p0, r)
    for name, v in (("p0_kpa", p0), ("r_kpa", r)):
        top = np.asarray(head.valve_gain) * u_max
        if np.any(v > top):
            bad = np.flatnonzero(v > top) + 1
            raise validation.InputValueError(
                f"{name} = {v.tolist()} kPa: zone(s) {bad.tolist()} above what {u_max} V allows "
                f"(valve_gain * u_max = {top.tolist()} kPa): infeasible target")
    return p0, r


def mass_bound(head: HeadParams, p0_kpa, r_kpa, *, band_kpa=psi_to_kpa(0.02)):
    """A rigorous (weak) lower bound on the time to reach the band, per zone, s.

    Isothermal gas in chamber ``i``: ``d(P V)/dt = p_atm q`` with
    ``-vent_max <= q <= fill_max``. Rising from ``p0`` to at least ``r - band``
    needs ``P(T) V(T) - P0 V(0) <= p_atm fill_max T``, and

    ``V(T) >= volume + compliance (r - band) - (wall_max of both adjacent walls)``

    (creep volumes ``>= 0`` as long as the pressures are; a wall displaces
    at most ``wall_max``). It assumes the pressures stay ``>= 0`` gauge (so the
    creep volumes do). Only rising zones get a bound; falling and unstepped
    zones get 0.

    Parameters
    ----------
    head : HeadParams
    p0_kpa, r_kpa : (4,) array_like, kPa
        Initial and set pressures, gauge, >= 0.
    band_kpa : float, kPa
        Half-width of the band, >= 0.

    Returns
    -------
    (4,) ndarray, s
    """
    _check_head(head)
    p0, r = _check_pressures(p0_kpa, r_kpa)
    band_kpa = validation.nonnegative("band_kpa", band_kpa, unit="kPa")
    x0, _ = steady_state(p0, head)
    prm = prepare(head)
    v0 = chamber_volume(x0, prm)
    wall = np.zeros(N_ZONES)
    wall[:-1] += head.wall_max
    wall[1:] += head.wall_max
    pa = head.p_atm
    out = np.zeros(N_ZONES)
    for i in range(N_ZONES):
        n0 = (p0[i] + pa) * v0[i]
        if r[i] - band_kpa > p0[i]:
            p_t = r[i] - band_kpa
            v_t = head.volume[i] + head.compliance[i] * p_t - wall[i]
            out[i] = max(0.0, ((p_t + pa) * v_t - n0) / (pa * head.fill_max[i]))
    return out


def replay(head: HeadParams, p0_kpa, u, *, dt=0.01, n_substeps=SIM_SUBSTEPS):
    """Chamber pressures at the samples when the commands ``u`` (n, 4) V are held from ``p0``.

    Uses the simulator's :func:`~mimo_cmp.sim.simulator.rk4` (the exact model).
    Returns ``(n + 1, 4)`` kPa.
    """
    from mimo_cmp.sim.simulator import rk4

    _check_head(head)
    p0_kpa, _ = _check_pressures(p0_kpa, p0_kpa)
    u = validation.array("u", u, (None, N_ZONES), unit="V")
    dt = validation.positive("dt", dt, unit="s")
    n_substeps = validation.positive_int("n_substeps", n_substeps)

    prm = prepare([head])
    x, _ = steady_state(np.asarray(p0_kpa, dtype=float)[None, :], prm)
    out = [x[0, SL_P].copy()]
    for k in range(u.shape[0]):
        x = rk4(x, u[k][None, :], prm, dt / n_substeps, n_substeps)
        out.append(x[0, SL_P].copy())
    return np.array(out)


def _settle_index(p, r, band):
    """Per zone, the first sample index from which ``|p - r| <= band`` until the end."""
    outside = np.abs(p - r) > band
    n = p.shape[0]
    idx = np.zeros(N_ZONES, dtype=int)
    for i in range(N_ZONES):
        out = np.flatnonzero(outside[:, i])
        idx[i] = 0 if out.size == 0 else out[-1] + 1
        if idx[i] >= n:
            idx[i] = -1
    return idx


class _SmoothOps:
    """CasADi shim whose flow clip is smoothed (softplus of width ``eps``, cm^3/s) for the OCP only."""

    def __init__(self, eps):
        self._base = casadi_ops()
        self.eps = float(eps)

    def __getattr__(self, name):
        return getattr(self._base, name)

    def clip(self, x, lo, hi):
        ca, e = self._base.ca, self.eps

        def softplus(z):
            # eps log(1 + exp(z / eps)), written to stay finite for large |z|
            return ca.fmax(z, 0) + e * ca.log1p(ca.exp(-ca.fabs(z) / e))

        y = lo + softplus(x - lo)
        return hi - softplus(hi - y)


class _Problem:
    """The multiple-shooting elastic feasibility NLP for a given number of samples."""

    def __init__(self, head, p0, r, band, dt, n_substeps, u_max, n_hold, terminal_tol, du_weight, ipopt_options,
                 max_iter=150, smooth=None):
        import casadi as ca

        self.ca = ca
        self.head, self.p0, self.r, self.band = head, p0, r, band
        self.dt, self.n_substeps, self.u_max, self.n_hold = dt, n_substeps, u_max, n_hold
        self.terminal_tol, self.du_weight = terminal_tol, du_weight
        x = ca.SX.sym("x", NX)
        u = ca.SX.sym("u", N_ZONES)
        prm, ops = casadi_params(head), (casadi_ops() if smooth is None else _SmoothOps(smooth))
        h = dt / n_substeps
        xk = x
        for _ in range(n_substeps):  # same RK4 as mimo_cmp.sim.simulator.rk4
            k1 = dynamics(xk, u, prm, ops)
            k2 = dynamics(xk + 0.5 * h * k1, u, prm, ops)
            k3 = dynamics(xk + 0.5 * h * k2, u, prm, ops)
            k4 = dynamics(xk + h * k3, u, prm, ops)
            xk = xk + (h / 6.0) * (k1 + 2.0 * (k2 + k3) + k4)
        self.F = ca.Function("F", [x, u], [xk])
        self.x0, self.u0 = steady_state(p0, head)
        self.x_end, self.u_end = steady_state(r, head)
        opts = {"ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes", "ipopt.max_iter": max_iter,
                "ipopt.tol": 1e-8}
        opts.update(ipopt_options or {})
        self.opts = opts

    def guesses(self, n_total):
        """Starting points: hold at the target command, and a bang then hold."""
        out = [np.tile(self.u_end, (n_total, 1))]
        bang = np.tile(self.u_end, (n_total, 1))
        up = self.r > self.p0
        down = self.r < self.p0
        k_bang = max(1, n_total // 6)
        bang[:k_bang, up] = self.u_max
        bang[:k_bang, down] = 0.0
        out.append(bang)
        return out

    def rollout(self, u):
        xs = [self.x0]
        for k in range(u.shape[0]):
            xs.append(np.asarray(self.F(xs[-1], u[k])).reshape(-1))
        return np.array(xs)

    def solve(self, n, u_guess):
        ca = self.ca
        n_total = n + self.n_hold
        opti = ca.Opti()
        X = opti.variable(NX, n_total + 1)
        U = opti.variable(N_ZONES, n_total)
        S = opti.variable(N_ZONES, self.n_hold + 1)
        opti.subject_to(X[:, 0] == self.x0)
        for k in range(n_total):
            opti.subject_to(X[:, k + 1] == self.F(X[:, k], U[:, k]))
        opti.subject_to(opti.bounded(0.0, ca.vec(U), self.u_max))
        opti.subject_to(ca.vec(S) >= 0)
        r = ca.DM(self.r)
        for j, k in enumerate(range(n, n_total + 1)):
            e = X[SL_P, k] - r
            opti.subject_to(e <= self.band + S[:, j])
            opti.subject_to(-e <= self.band + S[:, j])
        if self.terminal_tol is not None:
            opti.subject_to(opti.bounded(-self.terminal_tol, X[SL_VALVE, n_total] - r, self.terminal_tol))
        du = ca.diff(ca.horzcat(ca.DM(self.u0), U), 1, 1)
        opti.minimize(ca.sum1(ca.sum2(S)) + self.du_weight * ca.sumsqr(du))
        xg = self.rollout(u_guess)
        opti.set_initial(X, xg.T)
        opti.set_initial(U, u_guess.T)
        opti.set_initial(S, np.maximum(np.abs(xg[n:, SL_P] - self.r) - self.band, 0.0).T)
        opti.solver("ipopt", self.opts)
        t0 = _time.perf_counter()
        try:
            sol = opti.solve()
            ok = True
            getv = sol.value
        except RuntimeError:
            ok = False
            getv = opti.debug.value
        stats = opti.stats()
        u = np.atleast_2d(np.asarray(getv(U))).T.reshape(n_total, N_ZONES)
        xs = np.asarray(getv(X)).T.reshape(n_total + 1, NX)
        viol = float(np.sum(np.asarray(getv(S))))
        return {"ok": ok, "u": np.clip(u, 0.0, self.u_max), "x": xs, "violation_kpa": viol,
                "return_status": stats.get("return_status", "?"), "iter": int(stats.get("iter_count", -1)),
                "wall_s": _time.perf_counter() - t0}


def time_optimal_response(head: HeadParams, p0_kpa, r_kpa, *, band_psi=0.02, dt=0.01, n_max=150,
                          n_min=None, n_hold=50, n_substeps=SIM_SUBSTEPS, u_max=VALVE_RATED_RANGE_V[1],
                          terminal_tol_kpa=psi_to_kpa(0.02), feas_tol_kpa=1e-6, du_weight=1e-6,
                          n_starts=2, max_iter=150, smooth_flow=0.1, band_margin_kpa=1e-3,
                          ipopt_options=None) -> TimeOptimalResult:
    """Minimum time in which any valve command sequence brings the head into the band and keeps it there.

    Parameters
    ----------
    head : HeadParams
        The plant's physics (the truth, e.g. ``Plant.default().head``).
    p0_kpa : (4,) array_like, kPa
        Initial equilibrium pressures (the head rests there, ``u = p0 / K``).
    r_kpa : (4,) array_like, kPa
        Set pressures, applied at the first sample (t = 0).
    band_psi : float, psi
        Half-width of the band (default 0.02 psi, as :func:`mimo_cmp.metrics.response_time`).
    dt : float, s
        Command grid = controller sample time (zero-order hold).
    n_max : int
        Largest number of samples tried; beyond it the status is ``"n_max_infeasible"``.
    n_min : int, optional
        Smallest number of samples tried (default: from :func:`mass_bound`).
    n_hold : int
        Samples after ``N`` over which the band must hold (default 50: 0.5 s).
    n_substeps : int
        RK4 sub-steps per sample (default the simulator's, :data:`~mimo_cmp.plants.head.SIM_SUBSTEPS`).
    u_max : float, V
        Upper command limit (rated 10 V; the lower is 0 V).
    terminal_tol_kpa : float or None, kPa
        At the end of the hold horizon, ``|p_valve - r| <= terminal_tol_kpa`` (flows
        nearly zero, so the pressures can stay). ``None`` drops the condition.
    feas_tol_kpa : float, kPa
        Total band violation under which an ``N`` counts as feasible.
    du_weight : float
        Weight of the command-move penalty (regularisation; V^-2 per kPa).
    n_starts : int
        Starting points tried before an ``N`` is declared infeasible (1 or 2), besides
        the warm start from the last feasible solution. Further starts are only tried
        when the violation is small (below 0.05 kPa), i.e. when ``N`` is close to the limit.
    smooth_flow : float or None, cm^3/s
        Width of the softplus smoothing of the flow clip *in the OCP only* (default
        0.1 cm^3/s, 0.2-0.5 % of the flow limits; IPOPT stalls at the kinks of the exact
        ``fmin``/``fmax`` near the feasibility boundary). ``None`` uses the exact clip.
        Either way an ``N`` is accepted only when the commands, replayed on the exact
        model, keep the full band.
    band_margin_kpa : float, kPa
        The OCP asks for the band narrowed by this margin (default 1e-3 kPa, 1.5e-4 psi),
        so that the smoothing error (about 3e-4 kPa) does not fail the exact replay.
    max_iter : int
        IPOPT iteration cap per solve (near the feasibility boundary IPOPT may stall; a
        feasible point is still accepted when the replay verifies it).
    ipopt_options : dict, optional
        Extra CasADi/IPOPT options.

    Returns
    -------
    TimeOptimalResult
        ``t_star_overall`` is the lower bound on any ``dt``-sampled controller's
        response time (max over zones, true pressures, band checked at samples),
        up to IPOPT's locality (see the module docstring); ``t_star`` per zone is
        *not* a per-zone bound.

    Raises
    ------
    ValueError
        Targets outside what the valves can hold (``r < 0`` or ``r > valve_gain * u_max``),
        or bad arguments.
    """
    _check_head(head)
    band_psi = validation.positive("band_psi", band_psi, unit="psi")
    dt = validation.positive("dt", dt, unit="s")
    n_hold = validation.positive_int("n_hold", n_hold)
    n_max = validation.positive_int("n_max", n_max)
    n_min = None if n_min is None else validation.integer("n_min", n_min, lo=0, hi=n_max)
    n_substeps = validation.positive_int("n_substeps", n_substeps)
    n_starts = validation.integer("n_starts", n_starts, lo=1, hi=2)
    max_iter = validation.positive_int("max_iter", max_iter)
    u_max = validation.real("u_max", u_max, lo=0.0, lo_open=True, hi=VALVE_RATED_RANGE_V[1], unit="V")
    if terminal_tol_kpa is not None:
        terminal_tol_kpa = validation.positive("terminal_tol_kpa", terminal_tol_kpa, unit="kPa")
    feas_tol_kpa = validation.positive("feas_tol_kpa", feas_tol_kpa, unit="kPa")
    du_weight = validation.nonnegative("du_weight", du_weight)
    if smooth_flow is not None:
        smooth_flow = validation.positive("smooth_flow", smooth_flow, unit="cm^3/s")
    if ipopt_options is not None and not isinstance(ipopt_options, dict):
        raise validation.InputTypeError(f"ipopt_options must be a dict or None, got {type(ipopt_options).__name__}")
    p0, r = _check_targets(head, p0_kpa, r_kpa, u_max)
    band = psi_to_kpa(band_psi)
    mb = mass_bound(head, p0, r, band_kpa=band)
    mb_all = float(np.max(mb))
    band_margin_kpa = validation.real("band_margin_kpa", band_margin_kpa, lo=0.0, hi=band, hi_open=True,
                                      unit="kPa (below the band)")
    prob = _Problem(head, p0, r, band - band_margin_kpa, dt, n_substeps, u_max, n_hold, terminal_tol_kpa,
                    du_weight, ipopt_options, max_iter, smooth_flow)
    tries = {}
    ambiguous_kpa = 0.05
    t_start = _time.perf_counter()

    def feasible(n, warm=None):
        """Try N; return the accepted solution or None."""
        n_total = n + n_hold
        guesses = ([warm] if warm is not None else []) + prob.guesses(n_total)
        rec = []
        for g in guesses[:max(1, n_starts) + (warm is not None)]:
            sol = prob.solve(n, g)
            p_ex = replay(head, p0, sol["u"], dt=dt, n_substeps=n_substeps)
            ex_ok = bool(np.all(np.abs(p_ex[n:] - r) <= band + 1e-9))
            rec.append({k: sol[k] for k in ("ok", "violation_kpa", "return_status", "iter", "wall_s")}
                       | {"exact_in_band": ex_ok})
            # feasibility is decided by the replay on the exact model (an IPOPT status short of
            # "Solve_Succeeded" near the boundary of feasibility, e.g. max_iter, does not matter)
            if sol["violation_kpa"] <= feas_tol_kpa and ex_ok:
                tries[n] = rec
                sol["p_exact"] = p_ex
                return sol
            if sol["violation_kpa"] > ambiguous_kpa:
                break  # clearly infeasible: other starting points will not close a gap this large
        tries[n] = rec
        return None

    def shift(sol, n_new):
        """Warm start for another N from a solution (pad or cut in front of the hold)."""
        if sol is None:
            return None
        u = sol["u"]
        need = n_new + n_hold
        if u.shape[0] >= need:
            return u[:need]
        return np.vstack([u, np.tile(u[-1], (need - u.shape[0], 1))])

    # lo: known (mass bound) or assumed (n_min) infeasible; -1 lets N = 0 be tried (no step)
    lo = max(-1, int(np.floor(mb_all / dt)) - 1) if n_min is None else int(n_min) - 1
    # exponential search upwards for a feasible N, then bisection between lo and hi
    hi = min(int(n_max), max(lo + 1, 2 * lo + 2, 10))
    best = feasible(hi)
    while best is None and hi < n_max:
        lo, hi = hi, min(int(n_max), 2 * hi)
        best = feasible(hi, None)
    failed = [n for n, rec in tries.items() if not any(t["ok"] for t in rec)]
    if best is None:
        status = "solver_failed" if failed else "n_max_infeasible"
        nanz = np.full(N_ZONES, np.nan)
        return TimeOptimalResult(np.nan, nanz, np.empty((0, N_ZONES)), np.empty((0, N_ZONES)),
                                 np.empty((0, N_ZONES)), status, False, -1, mb_all, dt, band,
                                 {"tries": tries, "wall_s": _time.perf_counter() - t_start})
    n_best = hi
    while hi - lo > 1:
        mid = (lo + hi) // 2
        sol = feasible(mid, shift(best, mid))
        if sol is not None:
            hi, best, n_best = mid, sol, mid
        else:
            lo = mid
    u = best["u"]
    p_ocp = best["x"][:, SL_P]
    p_ex = best["p_exact"]
    idx = _settle_index(p_ex, r, band)
    t_zone = np.where(idx >= 0, idx * dt, np.inf)
    verified = bool(np.all(np.abs(p_ex[n_best:] - r) <= band + 1e-9))
    any_fail = any(not any(t["ok"] for t in rec) for rec in tries.values())
    below = tries.get(n_best - 1)
    if not verified:
        status = "solver_failed"
    elif below is not None and not all(t["ok"] for t in below):
        status = "unconfirmed"  # N* - 1 was rejected, but IPOPT did not converge there
    else:
        status = "optimal"
    stats = {"tries": {int(k): v for k, v in sorted(tries.items())}, "wall_s": _time.perf_counter() - t_start,
             "n_solves": sum(len(v) for v in tries.values()), "any_solver_failure": any_fail,
             "max_replay_error_kpa": float(np.max(np.abs(p_ex - p_ocp))),
             "mass_bound_per_zone_s": mb.tolist()}
    return TimeOptimalResult(
        t_star_overall=n_best * dt if verified else np.nan, t_star=t_zone, u=u, p=p_ocp, p_exact=p_ex,
        status=status, verified_on_exact_model=verified, n_star=n_best,
        mass_bound_s=mb_all, dt=dt, band_kpa=band, solver_stats=stats,
    )
