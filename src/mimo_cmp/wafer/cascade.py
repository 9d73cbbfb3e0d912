"""The cascade: outer run-to-run and profile loop, inner pressure controller, the nonlinear head.

For every wafer the outer loop (a :class:`~mimo_cmp.wafer.r2r.R2RController` and the profile
QP) turns the measured incoming profile into a :class:`Recipe` (zone pressures of each step);
the inner pressure controller, given to :func:`run_cascade` by its caller as a factory, holds
those set pressures on the nonlinear head (:func:`mimo_cmp.sim.simulate`); the zone doses the
chambers actually delivered (:func:`~mimo_cmp.wafer.removal.pressure_dose`) polish the wafer
(:class:`~mimo_cmp.wafer.r2r.ProcessRealisation`), and the measured removal reaches the
outer loop after the metrology delay. Every inner controller polishes the same wafers (same
incoming films, pad, rate and metrology noise, same sensor-noise seeds: common random
numbers) under the same recipe structure and the same outer loop.

Steady-state shortcut
    A recipe holds each step for seconds to a minute; the pressure loop settles within about
    a second. Only the transients are simulated (:meth:`Recipe.windows`): the ramp up and
    every change of the zone profile between steps, each for ``window_s`` (1.2 s) from
    equilibrium at the previous set pressures, and the ramp down with the tail (the end of
    the polish). The rest of each hold contributes its held pressure times its remaining time.
    The loops hold the sensors' *reading* at the set pressure: the true pressure held is the one
    whose reading (the run's zero, span and drift errors, drawn from its seed; every window of a
    recipe uses the recipe's seed) is the set pressure
    (:func:`~mimo_cmp.plants.actuators.held_reading_inverse`), and that is what the rest of each
    hold contributes. The check: a window whose last ``settle_s`` (0.2 s) of true pressure is not
    within ``settle_tol_kpa`` (0.02 kPa) of that held pressure is simulated again, twice as long, up
    to ``max_window_s`` (6 s) or the end of its hold; one still unsettled then is counted,
    and its tail mean is held for the rest of the step instead of the set pressure.
    Windows of equal length, of every wafer in a group, are simulated in one batch.
    :func:`polish_doses` with ``shortcut=False`` simulates the whole recipe instead (a test
    compares the two).

Groups
    With a metrology delay ``d`` the recipes of ``d + 1`` consecutive wafers depend only on
    measurements of earlier wafers, so they are planned together and simulated in one batch.

The ideal inner loop (chamber pressures equal to the set pressures at every instant) is
:func:`run_cascade` with ``factory=None``: its dose is the recipe's planned dose.

Controllers come from the caller as factories (``() -> Controller``): this layer never
builds or inspects one (the study builds them from the registry,
:func:`mimo_cmp.studies.wafer.controller_factories`).

Units: kPa, s, nm.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from mimo_cmp import validation as val
from mimo_cmp.plants.actuators import held_reading_inverse, sensor_errors
from mimo_cmp.units import kpa_to_psi, psi_to_kpa
from mimo_cmp.wafer.geometry import N_ZONES
from mimo_cmp.wafer.profile import PressureLimits, ProfileProblem, removal_target, solve_qp, SMOOTHNESS
from mimo_cmp.wafer.removal import pressure_dose

__all__ = ["Recipe", "RecipePlan", "PolishRecord", "CascadeResult", "polish_doses", "run_cascade", "run_cascades",
           "long_polish", "short_polish", "SETTLE_WINDOW_S",
           "SETTLE_TOL_KPA", "MAX_WINDOW_S"]

#: Length of the ramp-up and profile-change windows, s (most registered controllers have settled to
#: SETTLE_TOL_KPA by then; the others get longer windows, docs/wafer.md).
SETTLE_WINDOW_S = 1.2
#: A window has settled when its last 0.2 s of true pressure is within this of the set pressure, kPa
#: (1.5x the sensor noise of one sample; what is left unaccounted is below 0.01 kPa s).
SETTLE_TOL_KPA = 0.02
#: Longest window an unsettled transient is simulated for, s.
MAX_WINDOW_S = 6.0


@dataclass(frozen=True, eq=False)
class Recipe:
    """A polish recipe: a staircase ramp up, hold steps, a staircase ramp down, a tail.

    Parameters
    ----------
    pressures_kpa : (m, 4) array_like, kPa
        Zone set pressures of each hold step.
    hold_s : (m,) array_like, s
        Duration of each hold step.
    ramp_up_s, ramp_down_s : float, s
        Ramp durations; each ramp is ``ramp_steps`` equal set-point steps (as the comparison's
        recipe scenario).
    ramp_steps : int
    tail_s : float, s
        Time after the ramp down until the wafer leaves the pad (the chambers vent slowly,
        so it still polishes).

    Notes
    -----
    Timeline: ramp up ``[0, t_r)`` with levels ``P_1 (j + 1) / n``; step ``i`` at ``P_i``; ramp
    down from ``t_d = t_r + sum(hold)`` with levels ``P_m (n - 1 - j) / n``; end at
    ``t_d + t_rd + tail``.
    """

    pressures_kpa: np.ndarray
    hold_s: np.ndarray
    ramp_up_s: float = 0.5
    ramp_down_s: float = 0.5
    ramp_steps: int = 10
    tail_s: float = 0.5

    def __post_init__(self):
        p = val.array("pressures_kpa", self.pressures_kpa, lo=0.0, unit="kPa")
        if p.ndim == 1:
            p = p.reshape(1, -1)
        if p.ndim != 2 or p.shape[1] != N_ZONES or p.shape[0] < 1:
            raise ValueError(f"pressures_kpa must have shape (m, 4), got {p.shape}")
        h = val.array("hold_s", np.atleast_1d(self.hold_s), (p.shape[0],), lo=0.0, lo_open=True, unit="s")
        p.setflags(write=False)
        object.__setattr__(self, "pressures_kpa", p)
        object.__setattr__(self, "hold_s", h)
        object.__setattr__(self, "ramp_up_s", val.positive("ramp_up_s", self.ramp_up_s, unit="s"))
        object.__setattr__(self, "ramp_down_s", val.positive("ramp_down_s", self.ramp_down_s, unit="s"))
        object.__setattr__(self, "ramp_steps", val.positive_int("ramp_steps", self.ramp_steps))
        object.__setattr__(self, "tail_s", val.nonnegative("tail_s", self.tail_s, unit="s"))

    @property
    def n_steps(self) -> int:
        """Number of hold steps ``m``."""
        return int(self.pressures_kpa.shape[0])

    @property
    def ramp_down_start_s(self) -> float:
        """``t_d``, s."""
        return self.ramp_up_s + float(self.hold_s.sum())

    @property
    def duration_s(self) -> float:
        """Total duration, s."""
        return self.ramp_down_start_s + self.ramp_down_s + self.tail_s

    def step_starts_s(self) -> np.ndarray:
        """Start of each hold step, ``(m,)`` s."""
        return self.ramp_up_s + np.concatenate([[0.0], np.cumsum(self.hold_s)[:-1]])

    def dose_weights(self) -> np.ndarray:
        """Effective time of each step: planned dose ``= dose_weights() @ pressures``, ``(m,)`` s.

        The ramp up adds ``t_r (n + 1) / (2 n)`` to the first step, the ramp down
        ``t_rd (n - 1) / (2 n)`` to the last (the staircase's exact integral).
        """
        n = self.ramp_steps
        w = self.hold_s.astype(float).copy()
        w[0] += self.ramp_up_s * (n + 1) / (2 * n)
        w[-1] += self.ramp_down_s * (n - 1) / (2 * n)
        return w

    def planned_dose(self) -> np.ndarray:
        """Dose of the set pressures, ``(4,)`` kPa s (the ideal inner loop's)."""
        return self.dose_weights() @ self.pressures_kpa

    def _ramp(self, start_s, duration, frm, to, up):
        n = self.ramp_steps
        j = np.arange(n)
        t = start_s + j * duration / n
        frac = (j + 1) / n if up else (n - 1 - j) / n
        base = to if up else frm
        return t, frac[:, None] * base[None, :]

    def schedule(self):
        """Set-point schedule of the whole recipe: ``times (k,)`` s and ``setpoints (k, 4)`` kPa."""
        P = self.pressures_kpa
        t_up, s_up = self._ramp(0.0, self.ramp_up_s, np.zeros(N_ZONES), P[0], True)
        times = [t_up]
        sets = [s_up]
        starts = self.step_starts_s()
        for i in range(1, self.n_steps):
            times.append([starts[i]])
            sets.append(P[i][None, :])
        t_dn, s_dn = self._ramp(self.ramp_down_start_s, self.ramp_down_s, P[-1], None, False)
        times.append(t_dn)
        sets.append(s_dn)
        return np.concatenate(times), np.concatenate(sets)

    def windows(self, window_s=None):
        """The transients of the shortcut, each from equilibrium at its initial pressures.

        Parameters
        ----------
        window_s : float, s, optional
            Length of the ramp-up window and of every profile-change window (default
            :data:`SETTLE_WINDOW_S`); the ramp-down window is the ramp down plus the tail (the
            end of the polish).

        Returns
        -------
        list of dict
            ``kind`` ("ramp_up", "change i->j", "ramp_down"), ``step`` (the hold step that
            follows, or ``None``), ``p0`` (4,) kPa, ``times`` and ``setpoints`` (schedule
            relative to the window start), ``t0`` (start on the recipe's clock, s),
            ``duration`` (s), ``final`` (4,) kPa: the set pressures at the end of the window.

        Raises
        ------
        ValueError
            If a hold is shorter than the window that must fit in it.
        """
        W = SETTLE_WINDOW_S if window_s is None else val.positive("window_s", window_s, unit="s")
        P = self.pressures_kpa
        if self.ramp_up_s >= W:
            raise ValueError(f"ramp_up_s = {self.ramp_up_s:g} s must be shorter than window_s = {W:g} s")
        need = np.full(self.n_steps, W)
        need[0] = W - self.ramp_up_s
        short = np.flatnonzero(self.hold_s < need - 1e-12)
        if short.size:
            i = int(short[0])
            raise ValueError(f"hold_s[{i}] = {self.hold_s[i]:g} s is shorter than its transient window "
                             f"({need[i]:g} s): simulate the whole recipe (shortcut=False)")
        out = []
        t_up, s_up = self._ramp(0.0, self.ramp_up_s, np.zeros(N_ZONES), P[0], True)
        out.append({"kind": "ramp_up", "step": 0, "p0": np.zeros(N_ZONES), "times": t_up, "setpoints": s_up,
                    "t0": 0.0, "duration": W, "final": P[0]})
        starts = self.step_starts_s()
        for i in range(1, self.n_steps):
            out.append({"kind": f"change {i}->{i + 1}", "step": i, "p0": P[i - 1], "times": np.array([0.0]),
                        "setpoints": P[i][None, :], "t0": float(starts[i]), "duration": W, "final": P[i]})
        t_dn, s_dn = self._ramp(0.0, self.ramp_down_s, P[-1], None, False)
        out.append({"kind": "ramp_down", "step": None, "p0": P[-1], "times": t_dn, "setpoints": s_dn,
                    "t0": self.ramp_down_start_s, "duration": self.ramp_down_s + self.tail_s,
                    "final": np.zeros(N_ZONES)})
        return out

    def to_dict(self) -> dict:
        """Plain description (kPa, psi, s)."""
        return {"pressures_kpa": self.pressures_kpa.tolist(), "pressures_psi": kpa_to_psi(self.pressures_kpa).tolist(),
                "hold_s": self.hold_s.tolist(), "ramp_up_s": self.ramp_up_s, "ramp_down_s": self.ramp_down_s,
                "ramp_steps": self.ramp_steps, "tail_s": self.tail_s}


@dataclass(frozen=True)
class RecipePlan:
    """A recipe family: which step the profile loop chooses, which steps are fixed.

    Parameters
    ----------
    name : str
    hold_s : (m,) tuple, s
        Hold durations.
    fixed_psi : tuple of (4,) tuples or None, psi
        Per step: fixed zone pressures, or ``None`` for the step the profile QP chooses
        (exactly one).
    incoming_nm : float, nm
        Mean incoming film of the wafers this recipe polishes.
    ramp_up_s, ramp_down_s, tail_s : float, s
    ramp_steps : int
    """

    name: str
    hold_s: tuple
    fixed_psi: tuple
    incoming_nm: float
    ramp_up_s: float = 0.5
    ramp_down_s: float = 0.5
    tail_s: float = 0.5
    ramp_steps: int = 10

    def __post_init__(self):
        if len(self.hold_s) != len(self.fixed_psi) or sum(f is None for f in self.fixed_psi) != 1:
            raise ValueError("fixed_psi needs one entry per hold step, exactly one of them None (the profile step)")

    def recipe(self, profile_kpa) -> Recipe:
        """The recipe with the profile step at ``profile_kpa`` (4,) kPa."""
        rows = [np.asarray(profile_kpa, dtype=float) if f is None else psi_to_kpa(np.asarray(f, dtype=float))
                for f in self.fixed_psi]
        return Recipe(np.stack(rows), np.asarray(self.hold_s, dtype=float), ramp_up_s=self.ramp_up_s,
                      ramp_down_s=self.ramp_down_s, ramp_steps=self.ramp_steps, tail_s=self.tail_s)

    @property
    def profile_step(self) -> int:
        """Index of the step the profile QP chooses."""
        return [f is None for f in self.fixed_psi].index(True)

    def problem(self, model_map, offset, target, weights, *, limits, smoothness, flags=()) -> ProfileProblem:
        """The profile QP of this family: fixed steps and ramps are part of the offset.

        Parameters
        ----------
        model_map : (N, 4) ndarray, nm/(kPa s)
            The outer loop's rate model.
        offset : (N,) ndarray, nm
            The outer loop's offset.
        target : (N,) ndarray, nm
            Removal wanted.
        weights : (N,) ndarray
        limits : PressureLimits
        smoothness : float
        flags : sequence of str

        Returns
        -------
        ProfileProblem
        """
        probe = self.recipe(np.zeros(N_ZONES))
        w = probe.dose_weights()
        k = self.profile_step
        fixed_dose = probe.planned_dose()  # the fixed steps alone (the profile step is zero)
        return ProfileProblem(model_map * w[k], target, weights, offset=offset + model_map @ fixed_dose,
                              limits=limits, smoothness=smoothness, flags=flags)

    def to_dict(self) -> dict:
        """Plain description."""
        return {"name": self.name, "hold_s": list(self.hold_s), "fixed_psi": [None if f is None else list(f)
                                                                             for f in self.fixed_psi],
                "incoming_nm": self.incoming_nm, "ramp_up_s": self.ramp_up_s, "ramp_down_s": self.ramp_down_s,
                "tail_s": self.tail_s, "ramp_steps": self.ramp_steps}


def long_polish() -> RecipePlan:
    """Bulk polish: one 60 s profile step (1000 nm incoming, about 500 nm removed)."""
    return RecipePlan("long", hold_s=(60.0,), fixed_psi=(None,), incoming_nm=1000.0)


def short_polish() -> RecipePlan:
    """Touch-up: a 6 s profile step, then 6 s of uniform 1 psi landing (600 nm incoming, about 100 nm removed).

    The profile changes inside the recipe (profile step -> uniform landing step), a transient
    that the pressure loop has to follow.
    """
    return RecipePlan("short", hold_s=(6.0, 6.0), fixed_psi=(None, (1.0, 1.0, 1.0, 1.0)), incoming_nm=600.0)


@dataclass(frozen=True, eq=False)
class PolishRecord:
    """What the inner loop delivered on a batch of recipes.

    Attributes
    ----------
    dose_kpa_s : (W, 4) ndarray, kPa s
        Realised zone doses.
    planned_kpa_s : (W, 4) ndarray, kPa s
        Doses of the set pressures.
    iae_psi_s : (W,) ndarray, psi s
        IAE of the true pressures against the set pressures over the simulated windows,
        summed over zones and windows.
    unsettled : (W,) int ndarray
        Windows still unsettled at their longest (their tail mean is held).
    extended : (W,) int ndarray
        Times a window was simulated again, longer, because it had not settled.
    wall_peak_psi : (W,) ndarray, psi
        Largest true pressure difference across a wall during the windows.
    """

    dose_kpa_s: np.ndarray
    planned_kpa_s: np.ndarray
    iae_psi_s: np.ndarray
    unsettled: np.ndarray
    extended: np.ndarray
    wall_peak_psi: np.ndarray


def polish_doses(controller, truth, recipes, seeds, *, dt=0.01, window_s=None, settle_s=0.2,
                 settle_tol_kpa=SETTLE_TOL_KPA, max_window_s=MAX_WINDOW_S, shortcut=True) -> PolishRecord:
    """Realised zone doses of ``recipes`` run by ``controller`` on ``truth`` (batched simulations).

    Parameters
    ----------
    controller : Controller
        A designed controller (the contract of :mod:`mimo_cmp.controllers.base`).
    truth : Plant
        The head it is judged on.
    recipes : sequence of Recipe
    seeds : sequence of int
        One noise seed per recipe: the full run and every window of recipe ``i`` use ``seeds[i]``
        (one run of the sensors: the same zero, span and drift errors, drawn from the seed).
    dt : float, s
    window_s : float, s, optional
        Ramp-up and profile-change window (default :data:`SETTLE_WINDOW_S`).
    settle_s : float, s
        Tail of a window whose mean true pressure is compared with the set pressure.
    settle_tol_kpa : float, kPa
        A window has settled when that tail mean is within this of the set pressure in every zone.
    max_window_s : float, s
        An unsettled window is simulated again, twice as long each time, up to this length
        (and never beyond the hold it opens).
    shortcut : bool
        Simulate the transient windows only and hold the set pressure for the rest of each
        step (module docstring), or simulate the whole recipes.

    Returns
    -------
    PolishRecord
        A window still unsettled at its longest is counted in ``unsettled`` and its tail mean,
        not the set pressure, is held for the rest of the step.
    """
    from mimo_cmp.sim import Scenario, simulate

    recipes = list(recipes)
    seeds = [val.seed("seeds", s) for s in seeds]
    if len(seeds) != len(recipes) or not recipes:
        raise ValueError(f"give one seed per recipe: {len(recipes)} recipes, {len(seeds)} seeds")
    tol = val.positive("settle_tol_kpa", settle_tol_kpa, unit="kPa")
    w_max = val.positive("max_window_s", max_window_s, unit="s")
    n = len(recipes)
    dose = np.zeros((n, N_ZONES))
    iae = np.zeros(n)
    unsettled = np.zeros(n, dtype=int)
    extended = np.zeros(n, dtype=int)
    wall = np.zeros(n)
    n_tail = max(1, int(round(settle_s / dt)))

    # One recipe is one run of the head's sensors: every window of recipe i uses the seed of the
    # full run (seeds[i]), so it reads with the same zero, span and drift errors (drawn from the
    # seed).  A feedback loop holds the *reading* at the set pressure, so the true pressure it holds
    # is the one whose reading is the set pressure, minus the drift since the tare:
    # held_reading_inverse(set - drift t, zero, span), not the set pressure itself.
    sen = truth.sensor
    if sen.offset_max or sen.span_max or sen.drift_max:
        zero, span, drift = sensor_errors(seeds, sen)
    else:
        zero = span = drift = np.zeros((n, N_ZONES))

    def held_true(i, final, t):
        """True pressure (kPa) the loop holds when its reading is at ``final`` at time ``t`` (s) of run ``i``."""
        return held_reading_inverse(np.asarray(final, dtype=float) - drift[i] * t, zero[i], span[i])

    def scenario(i, j, w, duration):
        return Scenario(duration, w["times"], w["setpoints"], p0=w["p0"], seed=seeds[i], dt=dt,
                        name=f"recipe {i} {w['kind']}")

    def run(jobs):
        """Simulate ``jobs`` [(i, j, w, Scenario)] in one batch per length; per job (dose, p, r)."""
        out = {}
        by_length = {}
        for job in jobs:
            by_length.setdefault(job[3].n_steps, []).append(job)
        for length in sorted(by_length):
            group = by_length[length]
            res = simulate(truth, controller, [g[3] for g in group], seeds=[g[3].seed for g in group])
            doses = pressure_dose(res)  # (B, 4): the true pressures' rectangle sum
            for b, g in enumerate(group):
                out[(g[0], g[1])] = (doses[b], res.p[:, b], res.r[:, b])
        return out

    if not shortcut:
        jobs = []
        for i, rc in enumerate(recipes):
            t, sp = rc.schedule()
            jobs.append((i, 0, None, Scenario(rc.duration_s, t, sp, seed=seeds[i], dt=dt, name=f"recipe {i}")))
        for (i, _), (dz, p, r) in run(jobs).items():
            dose[i] = dz
            iae[i] = kpa_to_psi(dt * float(np.abs(p - r).sum()))
            wall[i] = kpa_to_psi(float(np.max(np.abs(np.diff(p, axis=-1)))))
    else:
        windows = {(i, j): w for i, rc in enumerate(recipes) for j, w in enumerate(rc.windows(window_s))}
        lengths = {key: w["duration"] for key, w in windows.items()}
        todo = list(windows)
        done = {}
        while todo:
            runs = run([(i, j, windows[(i, j)], scenario(i, j, windows[(i, j)], lengths[(i, j)])) for i, j in todo])
            again = []
            for key, (dz, p, r) in runs.items():
                w = windows[key]
                done[key] = (dz, p, r)
                if w["step"] is None:
                    continue
                tail = p[-n_tail:].mean(axis=0)
                aim = held_true(key[0], w["final"], lengths[key] - 0.5 * n_tail * dt)  # the window's own clock
                rc = recipes[key[0]]
                room = rc.step_starts_s()[w["step"]] + rc.hold_s[w["step"]] - w["t0"]  # window + the rest of its hold
                longer = min(2.0 * lengths[key], w_max, room)
                if np.any(np.abs(tail - aim) > tol) and longer > lengths[key] + 0.5 * dt:
                    lengths[key] = longer
                    extended[key[0]] += 1
                    again.append(key)
            todo = again
        for (i, j), (dz, p, r) in done.items():
            w = windows[(i, j)]
            rc = recipes[i]
            dose[i] += dz
            iae[i] += kpa_to_psi(dt * float(np.abs(p - r).sum()))
            wall[i] = max(wall[i], kpa_to_psi(float(np.max(np.abs(np.diff(p, axis=-1))))))
            if w["step"] is None:
                continue
            tail = p[-n_tail:].mean(axis=0)
            aim = held_true(i, w["final"], lengths[(i, j)] - 0.5 * n_tail * dt)
            start = w["t0"] + lengths[(i, j)]
            rest = max(rc.step_starts_s()[w["step"]] + rc.hold_s[w["step"]] - start, 0.0)
            # the rest of the step on the recipe's clock: the drift moves the held true pressure
            # linearly (held_reading_inverse is linear to 1e-3 over it), so its mean is at mid-rest
            held = held_true(i, w["final"], start + 0.5 * rest)
            if np.any(np.abs(tail - aim) > tol):
                unsettled[i] += 1
                held = tail
            dose[i] += held * rest
    planned = np.stack([rc.planned_dose() for rc in recipes])
    return PolishRecord(dose_kpa_s=dose, planned_kpa_s=planned, iae_psi_s=iae, unsettled=unsettled,
                        extended=extended, wall_peak_psi=wall)


@dataclass(frozen=True, eq=False)
class CascadeResult:
    """One inner controller through the cascade (per wafer).

    Attributes
    ----------
    name : str
    removal_error_pct : (W,) ndarray, %
        ``100 (mean removal - mean target) / mean target`` (true removal).
    wiwnu_pct : (W,) ndarray, %
        WIWNU of the post-polish thickness.
    dose_error_pct : (W, 4) ndarray, %
        Realised over planned dose, minus 1, per zone.
    iae_psi_s : (W,) ndarray, psi s
    unsettled : (W,) int ndarray
    extended : (W,) int ndarray
    wall_peak_psi : (W,) ndarray, psi
    pressures_kpa : (W, m, 4) ndarray, kPa
        The recipes' set pressures.
    flagged : (W,) bool ndarray
        The profile QP gave a closest-achievable answer.
    wall_time_s : float, s
        Simulation wall time (not reproducible; never in a table).
    """

    name: str
    removal_error_pct: np.ndarray
    wiwnu_pct: np.ndarray
    dose_error_pct: np.ndarray
    iae_psi_s: np.ndarray
    unsettled: np.ndarray
    extended: np.ndarray
    wall_peak_psi: np.ndarray
    pressures_kpa: np.ndarray
    flagged: np.ndarray
    wall_time_s: float = 0.0


def run_cascade(factory, r2r, process, realisation, plan: RecipePlan, **kw) -> CascadeResult:
    """Polish the wafers of ``realisation`` through the cascade with one inner controller and one outer loop.

    :func:`run_cascades` with a single outer loop; the same parameters.

    Returns
    -------
    CascadeResult
    """
    return run_cascades(factory, {"r2r": r2r}, process, realisation, plan, **kw)["r2r"]


def run_cascades(factory, r2rs, process, realisation, plan: RecipePlan, *, truth=None, seed=0, dt=0.01,
                 limits=None, smoothness=SMOOTHNESS, name=None, shortcut=True, window_s=None) -> dict:
    """Polish the wafers of ``realisation`` through the cascade, one inner controller, several outer loops.

    The outer loops run in lockstep on the same wafers (and the same sensor-noise seeds): in
    every group of ``delay + 1`` wafers the recipes of all of them are simulated in one batch.

    Parameters
    ----------
    factory : callable or None
        ``factory() -> Controller``: the inner pressure controller (designed by the caller;
        ``None``: the ideal inner loop, pressures equal to the set pressures).
    r2rs : dict name -> R2RController
        The outer loops (each reset here).
    process : WaferProcess
        Metrology grid and model of the outer loop.
    realisation : ProcessRealisation
        The wafers (the same for every inner controller).
    plan : RecipePlan
    truth : Plant, optional
        The head (default ``Plant.default()``).
    seed : int
        Base noise seed: wafer ``k`` uses ``seed + 100 k`` (all its windows too).
    dt : float, s
    limits : PressureLimits, optional
    smoothness : float
    name : str, optional
        Label of the results (default: the controller's name, or ``"ideal"``).
    shortcut : bool
        See :func:`polish_doses`.
    window_s : float, s, optional
        See :func:`polish_doses`.

    Returns
    -------
    dict name -> CascadeResult
    """
    from collections import deque

    from mimo_cmp.plants.params import Plant

    truth = Plant.default() if truth is None else truth
    limits = PressureLimits() if limits is None else limits
    seed = val.seed("seed", seed)
    if not r2rs:
        raise ValueError("give at least one outer loop in r2rs")
    controller = None if factory is None else factory()
    grid = process.grid
    real = realisation
    n, N = real.incoming.shape
    d = real.delay
    loops = list(r2rs)
    st = {}
    for key in loops:
        r2rs[key].reset()
        st[key] = {"pending": deque(), "removal": np.empty((n, N)), "dose_err": np.empty((n, N_ZONES)),
                   "iae": np.zeros(n), "unsettled": np.zeros(n, dtype=int), "extended": np.zeros(n, dtype=int),
                   "wall": np.zeros(n), "flagged": np.zeros(n, dtype=bool), "pressures": []}
    elapsed = 0.0
    for g0 in range(0, n, d + 1):
        group = list(range(g0, min(n, g0 + d + 1)))
        recipes, owners = [], []
        for key in loops:
            s_ = st[key]
            while s_["pending"] and s_["pending"][0][0] <= group[0] - 1 - d:
                r2rs[key].update(*s_["pending"].popleft())
            for k in group:
                M, off = r2rs[key].model(k, real.age[k])
                target, flags = removal_target(real.incoming_measured[k], real.final_nm, N)
                sol = solve_qp(plan.problem(M, off, target, grid.weights, limits=limits, smoothness=smoothness,
                                            flags=flags))
                s_["flagged"][k] = not sol.reachable
                recipes.append(plan.recipe(sol.pressures_kpa))
                owners.append((key, k))
        planned = np.stack([rc.planned_dose() for rc in recipes])
        if controller is None:
            realised = planned
        else:
            t0 = time.perf_counter()
            rec = polish_doses(controller, truth, recipes, [seed + 100 * k for _, k in owners], dt=dt,
                               shortcut=shortcut, window_s=window_s)
            elapsed += time.perf_counter() - t0
            realised = rec.dose_kpa_s
        for j, (key, k) in enumerate(owners):
            s_ = st[key]
            s_["pressures"].append(recipes[j].pressures_kpa)
            if controller is not None:
                s_["iae"][k] = rec.iae_psi_s[j]
                s_["unsettled"][k] = rec.unsettled[j]
                s_["extended"][k] = rec.extended[j]
                s_["wall"][k] = rec.wall_peak_psi[j]
            s_["removal"][k] = real.removal(k, realised[j])
            s_["dose_err"][k] = 100.0 * (realised[j] / planned[j] - 1.0)
            s_["pending"].append((k, int(real.age[k]), planned[j], real.measured_removal(k, s_["removal"][k])))
    target = real.incoming - real.final_nm
    label = name if name is not None else ("ideal" if controller is None else getattr(controller, "name", "controller"))
    out = {}
    for key in loops:
        s_ = st[key]
        post = real.incoming - s_["removal"]
        err = 100.0 * (s_["removal"] @ grid.weights - target @ grid.weights) / (target @ grid.weights)
        out[key] = CascadeResult(name=label, removal_error_pct=err, wiwnu_pct=grid.wiwnu(post),
                                 dose_error_pct=s_["dose_err"], iae_psi_s=s_["iae"], unsettled=s_["unsettled"],
                                 extended=s_["extended"], wall_peak_psi=s_["wall"],
                                 pressures_kpa=np.stack(s_["pressures"]), flagged=s_["flagged"],
                                 wall_time_s=elapsed / len(loops))
    return out
