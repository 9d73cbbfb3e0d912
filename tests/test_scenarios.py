"""The scenario suite (mimo_cmp.scenarios) and the constraint/event metrics it is judged with."""

import math

import numpy as np
import pytest

from mimo_cmp import metrics, paper
from mimo_cmp import scenarios as S
from mimo_cmp.sim.result import SimResult
from mimo_cmp.sim.scenario import Scenario
from mimo_cmp.units import kpa_to_psi, psi_to_kpa


@pytest.mark.parametrize("kw", [{}, {"full": True}, {"quick": True}], ids=["default", "full", "quick"])
def test_suite_entries_are_valid_and_seeded(kw):
    entries = S.suite(seed=7, **kw)
    names = [e.name for e in entries]
    assert len(set(names)) == len(names)
    for i, e in enumerate(entries):
        sc = e.scenario
        assert sc.seed == 7 + i  # the documented seed rule
        assert sc.duration == S.DURATION_S and sc.dt == 0.01  # one batch per controller
        assert e.group in S.GROUPS
        assert np.all(sc.setpoints >= 0) and np.all(sc.setpoints <= psi_to_kpa(5.0))
        if e.is_step:
            assert e.kind == "step" and sc.times.size == 1 and not sc.events
            assert np.any(sc.setpoints[0] != sc.p0)  # something steps
        if e.t_event is not None:
            assert e.kind == "event" and sc.events
            assert e.t_event == min(ev.t_start for ev in sc.events)
    if not kw:
        assert set(e.group for e in entries) == set(S.GROUPS)


def test_same_seed_same_suite_other_seed_other_noise():
    a, b, c = S.suite(seed=3), S.suite(seed=3), S.suite(seed=4)
    assert [e.to_dict() for e in a] == [e.to_dict() for e in b]
    assert all(x.scenario.seed + 1 == y.scenario.seed for x, y in zip(a, c))


def test_full_suite_has_every_table1_set_pressure_for_every_chamber():
    singles = [e for e in S.suite(full=True) if e.group == "single"]
    got = {(e.params["chamber"], e.params["set_psi"]) for e in singles}
    assert got == {(c, row[0]) for c in (1, 2, 3, 4) for row in paper.TABLE1}
    uniform = [e.params["set_psi"] for e in S.suite(full=True) if e.group == "uniform"]
    assert tuple(uniform) == paper.FIG12_SET_PSI


@pytest.mark.parametrize("chamber", [1, 2, 3, 4])
def test_single_chamber_step_preinflates_the_adjacent_chambers(chamber):
    e = S.single_chamber_step(chamber, 1.5)
    pre = psi_to_kpa(paper.PREINFLATE_PSI)
    for j in range(4):
        adjacent = abs(j - (chamber - 1)) == 1
        want0 = pre if adjacent else 0.0
        assert e.scenario.p0[j] == pytest.approx(want0)
        want = psi_to_kpa(1.5) if j == chamber - 1 else want0
        assert e.scenario.setpoints[0, j] == pytest.approx(want)
    assert e.focus_zone == chamber


def test_profiles_and_recipe_respect_their_design():
    wall = S.profile_step("profile_wall_limit").scenario
    # the wall-limit profile: the final state respects the 0.5 psi wall limit (0.4 psi at most)
    assert kpa_to_psi(np.max(np.abs(np.diff(wall.setpoints[-1])))) == pytest.approx(0.4)
    rec = S.recipe()
    r = kpa_to_psi(rec.scenario.reference())
    t = rec.scenario.time()
    up = (t < S.RECIPE["ramp_up_s"][1])
    assert np.all(np.diff(r[up], axis=0) >= 0)  # ramp up: monotone staircase
    assert np.allclose(r[(t >= 0.6) & (t < 1.2)], 1.5)
    assert np.allclose(r[(t >= 1.2) & (t < 2.6)], S.RECIPE["profile_psi"])
    assert np.all(r[t >= 3.2] == 0.0)  # ramped down to 0
    assert np.max(np.abs(np.diff(r, axis=1))) <= 0.5 + 1e-12  # the recipe never asks for more than the wall limit
    assert rec.segment == (1.2, 2.6)


def test_event_scenarios_and_their_twins():
    events = S.disturbance_scenarios() + S.fault_scenarios()
    kinds = {type(ev).__name__ for e in events for ev in e.scenario.events}
    assert kinds == {"SupplyDrop", "Leak", "PadLoad", "SensorFreeze", "SensorDropout", "ValveStick",
                     "SensorBias", "SensorDrift", "NoiseBurst", "SupplyLoss"}
    for e in events:
        twin = S.nominal_twin(e)
        assert twin.events == ()
        assert np.array_equal(twin.setpoints, e.scenario.setpoints) and twin.seed == e.scenario.seed
        assert e.t_event == S.EVENT_TIME_S
        d = e.to_dict()
        assert d["scenario"]["events"]  # the events are in the manifest description


def test_new_faults_are_appended_and_the_older_scenarios_keep_their_seeds():
    suite = S.suite(seed=7)
    names = [e.name for e in suite]
    faults = [e for e in suite if e.group == "fault"]
    # the new faults come last, in the order of NEW_FAULTS, at a uniform 1.5 psi hold
    assert names[-len(S.NEW_FAULTS):] == list(S.NEW_FAULTS)
    assert len(faults) == 3 + len(S.NEW_FAULTS)
    for i, e in enumerate(suite):
        assert e.scenario.seed == 7 + i  # seed + index: the older entries are unchanged
    for e in faults[3:]:
        assert np.allclose(kpa_to_psi(e.scenario.setpoints), 1.5)
        assert e.t_event == S.EVENT_TIME_S
    bias = next(e for e in faults if e.name == "fault_sensor_bias_c2").scenario.events[0]
    assert kpa_to_psi(bias.bias) == pytest.approx(-0.6) and bias.chamber == 2
    drift = next(e for e in faults if e.name == "fault_sensor_drift_c3").scenario.events[0]
    assert kpa_to_psi(drift.rate) == pytest.approx(-0.5) and drift.chamber == 3


@pytest.mark.parametrize("bad", [
    {"group": "nope"},
    {"segment": (0.0, 9.0)},
    {"t_event": 1.0},  # no events in the scenario
    {"focus_zone": 5},
], ids=["group", "segment", "t_event-without-events", "focus"])
def test_suite_scenario_validates(bad):
    sc = Scenario.step_psi(before_psi=[0] * 4, after_psi=[1] * 4, duration=4.0)
    kw = {"name": "x", "group": "uniform", "scenario": sc, "description": "d", **bad}
    with pytest.raises(ValueError):
        S.SuiteScenario(**kw)


def test_suite_rejects_bad_arguments():
    with pytest.raises(ValueError):
        S.suite(seed=-1)
    with pytest.raises(ValueError):
        S.suite(groups=("nope",))
    with pytest.raises(ValueError):
        S.single_chamber_step(5, 1.0)
    with pytest.raises(ValueError):
        S.seeds_of(S.uniform_step(1.0), 0)
    assert S.seeds_of(S.uniform_step(1.0).with_seed(5), 3) == [5, 1005, 2005]


# --- the metrics added for the comparison: known answers on hand-made results ------------------------------------

def _result(p, r, dt=0.01):
    p = np.asarray(p, dtype=float)
    r = np.broadcast_to(np.asarray(r, dtype=float), p.shape).copy()
    n = p.shape[0]
    return SimResult(t=np.arange(n) * dt, y=p.copy(), p=p, u=np.zeros_like(p), u_valve=np.zeros_like(p), r=r)


def test_wall_dp_violation_known_answer():
    n = 100
    p = np.zeros((n, 4))
    lim = psi_to_kpa(0.5)
    p[:, 1] = 0.0
    p[20:30, 0] = lim + 0.3  # wall (1,2): 10 samples 0.3 kPa over the limit
    res = _result(p, np.zeros(4))
    v = metrics.wall_dp_violation(res)
    assert v["peak_excess_kpa"] == pytest.approx([0.3, 0.0, 0.0])
    assert v["time_above_s"] == pytest.approx([0.10, 0.0, 0.0])
    # the set points ask for 1 psi across wall (1,2): allowance = 1 psi + 2 x 0.02 psi
    r = psi_to_kpa(np.array([1.0, 0.0, 0.0, 0.0]))
    p2 = np.tile(r, (n, 1))
    p2[50, 0] += psi_to_kpa(0.05)  # 0.01 psi over the allowance once
    v2 = metrics.wall_dp_violation(_result(p2, r))
    assert kpa_to_psi(v2["peak_excess_kpa"][0]) == pytest.approx(0.01)
    assert v2["time_above_s"][0] == pytest.approx(0.01)
    assert metrics.wall_dp_violation(_result(p2, r), setpoint_aware=False)["time_above_s"][0] == pytest.approx(1.0)


def test_pressure_limit_violation_known_answer():
    p = np.full((50, 4), psi_to_kpa(4.0))
    p[10:15, 2] = psi_to_kpa(5.5)
    v = metrics.pressure_limit_violation(_result(p, p[0]))
    assert kpa_to_psi(v["peak_excess_kpa"]) == pytest.approx([0, 0, 0.5, 0])
    assert v["time_above_s"] == pytest.approx([0, 0, 0.05, 0])


def test_event_response_known_answer():
    n = 200
    base = np.ones((n, 4))
    run = base.copy()
    band = psi_to_kpa(0.02)
    # zone 2: a deviation of 1 kPa from sample 100 (t = 1 s) decaying linearly to 0 at sample 150
    run[100:150, 1] += np.linspace(1.0, 0.0, 50, endpoint=False)
    # zone 4: a permanent offset 2 band from t = 1.2 s
    run[120:, 3] += 2 * band
    ev = metrics.event_response(_result(run, base[0]), _result(base, base[0]), t_event=1.0)
    assert ev["peak_dev_kpa"] == pytest.approx([0, 1.0, 0, 2 * band])
    # zone 2 back inside the band at the first sample with dev <= band
    k = 100 + int(np.argmax(np.linspace(1.0, 0.0, 50, endpoint=False) <= band))
    assert ev["recovery_time_s"][1] == pytest.approx(k * 0.01 - 1.0)
    assert ev["recovery_time_s"][0] == 0.0 and math.isinf(ev["recovery_time_s"][3])
    assert ev["iae_dev_kpa_s"][1] == pytest.approx(np.sum(np.linspace(1.0, 0.0, 50, endpoint=False)) * 0.01)
    with pytest.raises(ValueError):
        metrics.event_response(_result(run[:100], base[0]), _result(base, base[0]), t_event=1.0)
