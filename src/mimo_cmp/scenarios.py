"""The named scenario suite of the controller comparison (issue 6).

Every entry is a :class:`SuiteScenario`: a :class:`~mimo_cmp.sim.scenario.Scenario`
(set-point schedule, initial pressures, noise seed, disturbance and fault events) run on
the nonlinear head with its sensor noise, quantisation, valve dead band and 0-10 V
command limits, plus what the comparison needs to judge it (its group, the metric
segment, the time of the event, the zone to plot). Pressures are kPa inside; the
builders take psi because the paper states its set pressures in psi.

Groups (``docs/scenarios.md`` explains each one, its purpose and its parameters):

``single``
    The paper's Table 1 protocol for each chamber: the chamber stepped from 0 to a set
    pressure at t = 0 while its adjacent chambers are held pre-inflated at 3.5 psi
    (the others at 0). Default: 1.0 psi for every chamber (the middle of Table 1; each step
    scenario costs a time-optimal bound of 10-60 s); ``full``: every Table 1 set pressure
    (0.5-2 psi) for every chamber.
``uniform``
    All four chambers stepped together from 0 to 0.5, 1, 1.5 and 2 psi (Fig. 12).
``profile``
    Non-uniform profile steps where the coupling matters most: uniform 1.5 psi to
    (2, 1, 2, 1) psi, and the wall-limit profile 0 to (1.0, 1.4, 1.8, 1.8) psi of the
    MPC benchmark.
``recipe``
    A process recipe: ramp up to 1.5 psi, hold, change of the zone profile, ramp down
    to 0 (ramps are fine staircases of set points).
``disturbance``
    At uniform 1.5 psi, at t = 1 s: a supply pressure drop, a slow leak in chamber 1,
    a pad-load step.
``fault``
    A sensor freeze (chamber 2) and a valve stick (chamber 1), each for 1 s while the
    chamber is asked to move 1.5 -> 1.8 psi, and a 0.3 s sensor dropout (chamber 3) at
    a hold; then (appended, :data:`NEW_FAULTS`) at a uniform 1.5 psi hold from 1 s: a sensor
    bias step (chamber 2 reads 0.6 psi low), a sensor drift (chamber 3's reading falls at
    0.5 psi/s), a noise burst (chamber 4's noise x 20 for 1 s) and a 0.5 s loss of the supply.

Seeds: the ``i``-th scenario of :func:`suite` gets the noise seed ``seed + i`` (and
repetition ``k`` of it ``seed + i + 1000 k``, :func:`seeds_of`), so the suite is fully
determined by one integer and every controller sees the same noise on a scenario
(common random numbers).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from mimo_cmp import paper, validation
from mimo_cmp.sim.scenario import Scenario
from mimo_cmp.units import psi_to_kpa

__all__ = ["SuiteScenario", "GROUPS", "DURATION_S", "EVENT_TIME_S", "single_chamber_step", "uniform_step",
           "profile_step", "recipe", "disturbance_scenarios", "fault_scenarios", "suite", "seeds_of",
           "nominal_twin", "REPEAT_SEED_STRIDE", "NEW_FAULTS", "NOMINAL_GROUPS"]

#: the groups, in the order of the tables
GROUPS = ("single", "uniform", "profile", "recipe", "disturbance", "fault")
#: the groups without events: a safety supervisor must never alarm on them (docs/safety.md)
NOMINAL_GROUPS = ("single", "uniform", "profile", "recipe")
#: Length of every scenario of the suite, s (one length, so that a controller runs the suite in one batch).
DURATION_S = 4.0
#: When the disturbances and faults start, s.
EVENT_TIME_S = 1.0
#: Set pressures of the single-chamber steps in the default suite: (chamber, psi).
DEFAULT_SINGLE = ((1, 1.0), (2, 1.0), (3, 1.0), (4, 1.0))
#: The profile steps: name -> (from psi (4,), to psi (4,)).
PROFILES = {
    "profile_1.5_to_2121": ((1.5, 1.5, 1.5, 1.5), (2.0, 1.0, 2.0, 1.0)),
    "profile_wall_limit": ((0.0, 0.0, 0.0, 0.0), (1.0, 1.4, 1.8, 1.8)),
}
#: The recipe: ramp 0 -> 1.5 psi over [0, 0.6) s in 12 steps, hold, profile (1.8, 1.5, 1.3, 1.2) psi
#: at 1.2 s, ramp down to 0 over [2.6, 3.2) s in 12 steps, hold to the end.
RECIPE = {"level_psi": 1.5, "ramp_up_s": (0.0, 0.6), "profile_at_s": 1.2, "profile_psi": (1.8, 1.5, 1.3, 1.2),
          "ramp_down_s": (2.6, 3.2), "ramp_steps": 12}
#: Stride between the noise seeds of repetitions of one scenario.
REPEAT_SEED_STRIDE = 1000
#: The faults appended to the suite by issue 13 (after the first three, so that every older scenario keeps
#: its noise seed), all at a uniform 1.5 psi hold from :data:`EVENT_TIME_S`. Sizes are chosen to threaten
#: the walls (0.5 psi allowance at a uniform hold) if nothing notices: a bias of -0.6 psi makes a loop hold
#: the true pressure 0.6 psi above its neighbours; the drift gets there 1.2 s after it starts; the burst
#: (x 20: 0.04 psi rms) is 10-20x the steady-state errors the paper reports; the supply loss vents every
#: chamber (no regulator can fill) for 0.5 s, and every integrator winds while it lasts.
NEW_FAULTS = {
    "fault_sensor_bias_c2": {"chamber": 2, "bias_psi": -0.6},
    "fault_sensor_drift_c3": {"chamber": 3, "rate_psi_per_s": -0.5},
    "fault_noise_burst_c4": {"chamber": 4, "factor": 20.0, "duration_s": 1.0},
    "fault_supply_loss": {"duration_s": 0.5},
}


@dataclass(frozen=True, eq=False)
class SuiteScenario:
    """One named scenario of the suite and how the comparison judges it.

    Attributes
    ----------
    name : str
        Identifier (the ``scenario`` column of the tables).
    group : str
        One of :data:`GROUPS`.
    scenario : Scenario
        What is simulated (kPa, s; includes the events and the noise seed).
    description : str
        One line for tables and docs.
    focus_zone : int, 1..4
        The zone drawn in the response grid (the stepped or the disturbed one).
    segment : (2,) tuple of float, s, or None
        Segment ``[t0, t1)`` of the step metrics (response time, overshoot, coupling
        peak, steady-state error); ``None``: no set-point step to judge (hold scenarios).
    t_event : float or None, s
        Start of the first disturbance or fault (event metrics are taken from it on).
    is_step : bool
        A single step from equilibrium at t = 0, without events: the time-optimal
        bound applies (:func:`mimo_cmp.analysis.time_optimal.time_optimal_response`).
    """

    name: str
    group: str
    scenario: Scenario
    description: str
    focus_zone: int = 1
    segment: tuple | None = None
    t_event: float | None = None
    is_step: bool = False
    params: dict = field(default_factory=dict)

    def __post_init__(self):
        if self.group not in GROUPS:
            raise ValueError(f"group must be one of {GROUPS}, got {self.group!r}")
        if not isinstance(self.scenario, Scenario):
            raise TypeError(f"scenario must be a Scenario, got {type(self.scenario).__name__}")
        if self.focus_zone not in (1, 2, 3, 4):
            raise ValueError(f"focus_zone must be 1..4, got {self.focus_zone!r}")
        if self.segment is not None:
            t0, t1 = (float(v) for v in self.segment)
            if not (0.0 <= t0 < t1 <= self.scenario.duration + 1e-12):
                raise ValueError(f"segment {self.segment} must lie inside [0, {self.scenario.duration}] s")
            object.__setattr__(self, "segment", (t0, t1))
        if self.t_event is not None and not (0.0 <= self.t_event < self.scenario.duration):
            raise ValueError(f"t_event {self.t_event} s must lie inside the run")
        if bool(self.t_event is not None) != bool(self.scenario.events):
            raise ValueError("t_event is given exactly when the scenario has events")
        if self.is_step and (self.scenario.times.size != 1 or self.scenario.events):
            raise ValueError("is_step: a single set-point row at t = 0 and no events")

    @property
    def kind(self) -> str:
        """``"step"`` (time-optimal bound applies), ``"event"`` (disturbance or fault) or ``"recipe"``/other."""
        if self.is_step:
            return "step"
        if self.t_event is not None:
            return "event"
        return "sequence"

    def with_seed(self, seed: int) -> "SuiteScenario":
        """The same entry with another noise seed."""
        return SuiteScenario(self.name, self.group, self.scenario.with_seed(seed), self.description,
                             self.focus_zone, self.segment, self.t_event, self.is_step, dict(self.params))

    def to_dict(self) -> dict:
        """Plain description for the manifest (kPa, s)."""
        return {"name": self.name, "group": self.group, "description": self.description,
                "focus_zone": self.focus_zone, "segment_s": self.segment, "t_event_s": self.t_event,
                "is_step": self.is_step, "params": self.params, "scenario": self.scenario.to_dict()}


def _step(before_psi, after_psi, *, name, group, description, focus_zone, seed, duration, dt, params):
    sc = Scenario.step_psi(before_psi=before_psi, after_psi=after_psi, duration=duration, seed=seed, dt=dt,
                           name=name)
    return SuiteScenario(name, group, sc, description, focus_zone=focus_zone, segment=(0.0, duration),
                         is_step=True, params=params)


def single_chamber_step(chamber: int, set_psi: float, *, seed=0, duration=DURATION_S, dt=0.01) -> SuiteScenario:
    """The paper's single-chamber step: ``chamber`` 0 -> ``set_psi``, adjacent chambers held at 3.5 psi.

    Parameters
    ----------
    chamber : int, 1..4
    set_psi : float, psi, > 0
    seed : int
        Noise seed.
    duration, dt : float, s
    """
    chamber = validation.integer("chamber", chamber, lo=1, hi=4)
    set_psi = validation.positive("set_psi", set_psi, unit="psi")
    pre = paper.PREINFLATE_PSI
    held = np.zeros(4)
    for j in (chamber - 2, chamber):  # the adjacent chambers (0-based indices chamber-2 and chamber)
        if 0 <= j < 4:
            held[j] = pre
    before, after = held.copy(), held.copy()
    after[chamber - 1] = set_psi
    return _step(before, after, name=f"single_c{chamber}_{set_psi:g}psi", group="single",
                 description=f"chamber {chamber} 0 -> {set_psi:g} psi, adjacent chambers held at {pre:g} psi",
                 focus_zone=chamber, seed=seed, duration=duration, dt=dt,
                 params={"chamber": chamber, "set_psi": set_psi, "preinflate_psi": pre})


def uniform_step(set_psi: float, *, seed=0, duration=DURATION_S, dt=0.01) -> SuiteScenario:
    """All four chambers 0 -> ``set_psi`` together (the paper's Fig. 12)."""
    set_psi = validation.positive("set_psi", set_psi, unit="psi")
    return _step([0.0] * 4, [set_psi] * 4, name=f"uniform_{set_psi:g}psi", group="uniform",
                 description=f"all chambers 0 -> {set_psi:g} psi together (Fig. 12)", focus_zone=1, seed=seed,
                 duration=duration, dt=dt, params={"set_psi": set_psi})


def profile_step(name: str, *, seed=0, duration=DURATION_S, dt=0.01) -> SuiteScenario:
    """A profile step of :data:`PROFILES` (all zones at once)."""
    try:
        a, b = PROFILES[name]
    except KeyError:
        raise KeyError(f"unknown profile {name!r}; known: {', '.join(PROFILES)}") from None
    # the zone that moves against its neighbours' pull: the largest downward (else smallest upward) move
    d = np.asarray(b) - np.asarray(a)
    focus = int(np.argmin(d)) + 1 if np.any(d < 0) else int(np.argmax(np.asarray(b))) + 1
    return _step(a, b, name=name, group="profile", description=f"profile {list(a)} -> {list(b)} psi",
                 focus_zone=focus, seed=seed, duration=duration, dt=dt, params={"from_psi": a, "to_psi": b})


def _staircase(t0, t1, v0, v1, n):
    """``n`` equal steps from ``v0`` to ``v1`` (4,) psi on ``[t0, t1)``: times (n,), values (n, 4)."""
    times = t0 + (t1 - t0) * np.arange(n) / n
    frac = (np.arange(n) + 1) / n
    return times, v0[None, :] + frac[:, None] * (v1 - v0)[None, :]


def recipe(*, seed=0, duration=DURATION_S, dt=0.01, spec=None) -> SuiteScenario:
    """Ramp up, hold, change of the zone profile, ramp down (:data:`RECIPE`).

    The step metrics are taken on the profile change (segment from ``profile_at_s`` to the
    start of the ramp down); IAE, effort and limits over the whole run.
    """
    s = dict(RECIPE if spec is None else spec)
    n = int(s["ramp_steps"])
    zero, level = np.zeros(4), np.full(4, float(s["level_psi"]))
    prof = np.asarray(s["profile_psi"], dtype=float)
    t_up, v_up = _staircase(*s["ramp_up_s"], zero, level, n)
    t_dn, v_dn = _staircase(*s["ramp_down_s"], prof, zero, n)
    times = np.concatenate([t_up, [s["profile_at_s"]], t_dn])
    values = np.vstack([v_up, prof[None, :], v_dn])
    if not (s["ramp_up_s"][1] <= s["profile_at_s"] < s["ramp_down_s"][0] and s["ramp_down_s"][1] < duration):
        raise ValueError(f"recipe phases out of order or beyond the run: {s}")
    sc = Scenario(duration, times, psi_to_kpa(values), p0=zero, seed=seed, dt=dt, name="recipe")
    return SuiteScenario("recipe", "recipe", sc,
                         f"0 -> {s['level_psi']:g} psi ramp, hold, profile {list(prof)} psi, ramp down to 0",
                         focus_zone=1, segment=(float(s["profile_at_s"]), float(s["ramp_down_s"][0])),
                         params={k: (list(v) if isinstance(v, tuple) else v) for k, v in s.items()})


def _event_scenario(name, group, description, events, *, focus_zone, seed, duration, dt, step=None, params):
    """Hold at 1.5 psi with ``events``; ``step = (t, chamber, psi)`` moves one chamber's set pressure."""
    level = psi_to_kpa(np.full(4, 1.5))
    if step is None:
        times, sp = [0.0], [level]
    else:
        t_s, ch, psi = step
        after = level.copy()
        after[ch - 1] = psi_to_kpa(psi)
        times, sp = [0.0, t_s], [level, after]
    sc = Scenario(duration, times, sp, p0=level, seed=seed, dt=dt, name=name, events=tuple(events))
    t_event = min(e.t_start for e in events)
    return SuiteScenario(name, group, sc, description, focus_zone=focus_zone, segment=None, t_event=t_event,
                         params={"hold_psi": 1.5, "setpoint_step": step, **params})


def disturbance_scenarios(*, seed=0, duration=DURATION_S, dt=0.01, t_event=EVENT_TIME_S) -> list:
    """Supply drop (30 %), leak (chamber 1, 0.3 cm^3/s/kPa), pad load (2 % of each volume), at 1.5 psi."""
    from mimo_cmp.sim.events import Leak, PadLoad, SupplyDrop

    pad = tuple(round(0.02 * v, 3) for v in (70.0, 50.0, 40.0, 15.0))
    return [
        _event_scenario("dist_supply_drop", "disturbance",
                        "supply drop: regulator gain and fill capacity -30 % from 1 s, uniform 1.5 psi",
                        [SupplyDrop(t_start=t_event, fraction=0.3)], focus_zone=1, seed=seed, duration=duration,
                        dt=dt, params={"fraction": 0.3}),
        _event_scenario("dist_leak_c1", "disturbance",
                        "slow leak in chamber 1 (0.3 cm^3/s per kPa) from 1 s, uniform 1.5 psi",
                        [Leak(chamber=1, t_start=t_event, conductance=0.3)], focus_zone=1, seed=seed,
                        duration=duration, dt=dt, params={"chamber": 1, "conductance": 0.3}),
        _event_scenario("dist_pad_load", "disturbance",
                        f"pad load: chamber volumes -{list(pad)} cm^3 (2 %) over 50 ms at 1 s, uniform 1.5 psi",
                        [PadLoad(t_start=t_event, volume=pad, ramp=0.05)], focus_zone=4, seed=seed,
                        duration=duration, dt=dt, params={"volume_cm3": pad, "ramp_s": 0.05}),
    ]


def fault_scenarios(*, seed=0, duration=DURATION_S, dt=0.01, t_event=EVENT_TIME_S) -> list:
    """The fault group: freeze, dropout, valve stick, then bias, drift, noise burst, supply loss.

    Sensor freeze (chamber 2) and valve stick (chamber 1) during a 1.5 -> 1.8 psi move; sensor dropout
    (chamber 3) at a hold; then the faults of :data:`NEW_FAULTS` at a uniform 1.5 psi hold (in this order,
    appended so that the older entries keep their seeds).
    """
    from mimo_cmp.sim.events import SensorDropout, SensorFreeze, ValveStick

    t_move, t_end = t_event + 0.2, t_event + 1.0
    return [
        _event_scenario("fault_sensor_freeze_c2", "fault",
                        "chamber 2 reading frozen 1-2 s while its set pressure moves 1.5 -> 1.8 psi at 1.2 s",
                        [SensorFreeze(chamber=2, t_start=t_event, t_end=t_end)], focus_zone=2, seed=seed,
                        duration=duration, dt=dt, step=(t_move, 2, 1.8),
                        params={"chamber": 2, "fault_s": [t_event, t_end]}),
        _event_scenario("fault_sensor_dropout_c3", "fault",
                        "chamber 3 reading 0 kPa (signal loss) for 0.3 s from 1 s, uniform 1.5 psi",
                        [SensorDropout(chamber=3, t_start=t_event, t_end=t_event + 0.3, value=0.0)], focus_zone=3,
                        seed=seed, duration=duration, dt=dt,
                        params={"chamber": 3, "fault_s": [t_event, t_event + 0.3], "value_kpa": 0.0}),
        _event_scenario("fault_valve_stick_c1", "fault",
                        "valve 1 stuck 1-2 s while chamber 1's set pressure moves 1.5 -> 1.8 psi at 1.2 s",
                        [ValveStick(chamber=1, t_start=t_event, t_end=t_end)], focus_zone=1, seed=seed,
                        duration=duration, dt=dt, step=(t_move, 1, 1.8),
                        params={"chamber": 1, "fault_s": [t_event, t_end]}),
    ] + _new_faults(seed=seed, duration=duration, dt=dt, t_event=t_event)


def _new_faults(*, seed, duration, dt, t_event):
    """The entries of :data:`NEW_FAULTS` (bias, drift, noise burst, supply loss), in that order."""
    from mimo_cmp.sim.events import NoiseBurst, SensorBias, SensorDrift, SupplyLoss

    kw = {"seed": seed, "duration": duration, "dt": dt}
    b, d, n, s = (NEW_FAULTS[k] for k in NEW_FAULTS)
    return [
        _event_scenario("fault_sensor_bias_c2", "fault",
                        f"chamber 2 reads {b['bias_psi']:g} psi off (bias step) from 1 s, uniform 1.5 psi",
                        [SensorBias(chamber=b["chamber"], t_start=t_event, bias=psi_to_kpa(b["bias_psi"]))],
                        focus_zone=b["chamber"], params={**b, "fault_s": [t_event, duration]}, **kw),
        _event_scenario("fault_sensor_drift_c3", "fault",
                        f"chamber 3's reading drifts at {d['rate_psi_per_s']:g} psi/s from 1 s, uniform 1.5 psi",
                        [SensorDrift(chamber=d["chamber"], t_start=t_event, rate=psi_to_kpa(d["rate_psi_per_s"]))],
                        focus_zone=d["chamber"], params={**d, "fault_s": [t_event, duration]}, **kw),
        _event_scenario("fault_noise_burst_c4", "fault",
                        f"chamber 4's sensor noise x {n['factor']:g} over 1-2 s, uniform 1.5 psi",
                        [NoiseBurst(chamber=n["chamber"], t_start=t_event, t_end=t_event + n["duration_s"],
                                    factor=n["factor"])],
                        focus_zone=n["chamber"], params={**n, "fault_s": [t_event, t_event + n["duration_s"]]}, **kw),
        _event_scenario("fault_supply_loss", "fault",
                        f"supply lost over 1-{t_event + s['duration_s']:g} s (no regulator can fill), uniform 1.5 psi",
                        [SupplyLoss(t_start=t_event, t_end=t_event + s["duration_s"])], focus_zone=4,
                        params={**s, "fault_s": [t_event, t_event + s["duration_s"]]}, **kw),
    ]


def nominal_twin(entry: SuiteScenario) -> Scenario:
    """The scenario of ``entry`` without its events (same schedule, same noise seed).

    The event metrics compare a run with its twin: the difference is the effect of the event.
    """
    sc = entry.scenario
    return Scenario(sc.duration, sc.times, sc.setpoints, sc.p0, sc.seed, sc.dt, f"{sc.name} (nominal)", ())


def suite(*, seed=0, full=False, quick=False, duration=DURATION_S, dt=0.01, groups=GROUPS) -> list:
    """The named scenarios of the comparison, seeded.

    Parameters
    ----------
    seed : int
        Base noise seed: entry ``i`` gets ``seed + i``.
    full : bool
        Every Table 1 set pressure for every chamber (32 single-chamber steps) instead of
        :data:`DEFAULT_SINGLE`.
    quick : bool
        A small subset for tests: one single step, one uniform step, the 1.5 -> (2, 1, 2, 1)
        profile, the leak and the sensor dropout.
    duration, dt : float, s
    groups : sequence of str
        Groups to include (default all, in :data:`GROUPS` order).

    Returns
    -------
    list of SuiteScenario
        Names are unique.
    """
    seed = validation.seed("seed", seed)
    bad = set(groups) - set(GROUPS)
    if bad:
        raise ValueError(f"unknown groups {sorted(bad)}; known: {GROUPS}")
    kw = {"duration": duration, "dt": dt}
    out = []
    if quick:
        out += [single_chamber_step(1, 1.0, **kw), uniform_step(1.0, **kw), profile_step("profile_1.5_to_2121", **kw)]
        out += [s for s in disturbance_scenarios(**kw) if s.name == "dist_leak_c1"]
        out += [s for s in fault_scenarios(**kw) if s.name == "fault_sensor_dropout_c3"]
    else:
        singles = ([(c, row[0]) for c in (1, 2, 3, 4) for row in paper.TABLE1] if full else DEFAULT_SINGLE)
        out += [single_chamber_step(c, s, **kw) for c, s in singles]
        out += [uniform_step(s, **kw) for s in paper.FIG12_SET_PSI]
        out += [profile_step(name, **kw) for name in PROFILES]
        out.append(recipe(**kw))
        out += disturbance_scenarios(**kw)
        out += fault_scenarios(**kw)
    out = [e for e in out if e.group in groups]
    names = [e.name for e in out]
    if len(set(names)) != len(names):  # pragma: no cover - a bug in the lists above
        raise RuntimeError(f"duplicate scenario names: {names}")
    return [e.with_seed(int(seed) + i) for i, e in enumerate(out)]


def seeds_of(entry: SuiteScenario, n_seeds: int) -> list:
    """Noise seeds of ``n_seeds`` repetitions of ``entry``: its seed, then ``+ 1000``, ``+ 2000`` ..."""
    n_seeds = validation.positive_int("n_seeds", n_seeds)
    return [entry.scenario.seed + REPEAT_SEED_STRIDE * k for k in range(int(n_seeds))]
