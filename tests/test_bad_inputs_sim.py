"""Bad input to the simulator: every case is refused (or flagged) before it can give a wrong number.

A catalogue (issue 13, the simulator's part): each case names what a user typed, asserts the error
type, and that the message names the offending parameter (and, where there is one, the limit).
The checks live in :mod:`mimo_cmp.sim.checks`; :func:`~mimo_cmp.sim.simulator.simulate` runs them
before its first sample.
"""

import warnings

import numpy as np
import pytest

from mimo_cmp.controllers.base import OpenLoop
from mimo_cmp.controllers.pi import IntegralSeparationPI
from mimo_cmp.sim import Scenario, simulate
from mimo_cmp.sim.checks import RK4_Z_MAX, SensorRangeWarning, fastest_rate, min_substeps, reach_kpa
from mimo_cmp.units import psi_to_kpa


def _step(dt=0.01, after_psi=(1.0, 3.5, 0.5, 0.0), before_psi=(0.0, 3.5, 0.0, 0.0), duration=1.0):
    return Scenario.step_psi(before_psi=list(before_psi), after_psi=list(after_psi), duration=duration, dt=dt, seed=1)


# ----------------------------------------------------------------------------- the integrator step
@pytest.mark.parametrize("dt, n_substeps", [(0.2, 2), (0.05, 2), (0.04, 2), (0.02, 1)],
                         ids=["dt0.2", "dt0.05", "dt0.04", "dt0.02-one-substep"])
def test_integrator_step_too_long_is_refused(default_plant, dt, n_substeps):
    # dt = 0.2 s used to return 1e21 kPa with status "ok"; dt = 0.05 s rang below zero gauge
    with pytest.raises(ValueError, match="integrator step too long") as exc:
        simulate(default_plant, IntegralSeparationPI.paper_table2(dt=dt), _step(dt), n_substeps=n_substeps)
    msg = str(exc.value)
    assert f"dt = {dt:g} s" in msg and f"n_substeps = {n_substeps}" in msg
    # the message gives the fix, and the fix passes the same check
    n_ok = min_substeps(fastest_rate(default_plant.head, [[0, 0, 0, 0]]), dt)
    assert f"n_substeps >= " in msg
    assert n_ok > n_substeps


def test_the_suggested_substeps_run_and_agree_with_a_fine_reference(default_plant, quiet_plant):
    # dt = 0.05 s with the suggested sub-steps: accurate (the dip of zone 4 below 0 gauge is physical: the
    # wall retracts when zone 3 vents its overshoot; it is the same with 4x finer steps). On the ideal
    # actuator and sensor: with a dead band the two closed loops would part at a threshold
    dt = 0.05
    sc = _step(dt, duration=3.0)
    ctrl = IntegralSeparationPI.paper_table2(dt=dt)
    with pytest.raises(ValueError, match="n_substeps >= 3"):
        simulate(default_plant, ctrl, sc, n_substeps=2)
    loop = simulate(quiet_plant, ctrl, sc, n_substeps=3)
    assert loop.meta["checks"]["rk4_z"] <= RK4_Z_MAX
    # the integrator judged on the same commands (the closed loops would part where the PI's integral
    # separation switches on a threshold): the loop's commands replayed open loop, 3 and 12 sub-steps
    replay = OpenLoop(times=loop.t, commands=loop.u, dt=dt)
    a = simulate(quiet_plant, replay, sc, n_substeps=3)
    b = simulate(quiet_plant, replay, sc, n_substeps=12)
    # no ringing: the lowest pressure (a physical dip) agrees to 1e-3 kPa; elsewhere 0.05 kPa (0.007 psi) is
    # RK4's first-order error at the flow clip's kink with 17 ms steps (measured 0.042 kPa, in the first samples)
    assert a.p.min() == pytest.approx(b.p.min(), abs=1e-3)
    np.testing.assert_allclose(a.p, b.p, atol=0.05)  # kPa


def test_the_default_step_passes_with_margin(default_plant):
    res = simulate(default_plant, IntegralSeparationPI.paper_table2(), _step())
    # 10 ms and 2 sub-steps: h |lambda| about 0.6, far inside RK4's accurate range
    assert res.meta["checks"]["rk4_z"] < 0.4 * RK4_Z_MAX


# ----------------------------------------------------------------------------- unreachable set points
def test_set_point_above_the_valves_reach_is_refused(default_plant):
    reach = reach_kpa(default_plant.head, default_plant.actuator)
    sc = Scenario(1.0, [0.0], [[120.0, 0.0, 0.0, 0.0]])
    with pytest.raises(ValueError, match="zone 1 set pressure 120 kPa") as exc:
        simulate(default_plant, IntegralSeparationPI.paper_table2(), sc)
    assert f"{reach[0]:.4g} kPa" in str(exc.value) and "valve_gain" in str(exc.value)


def test_kpa_typed_into_the_psi_helper_is_refused_with_a_hint(default_plant):
    # 20 "psi" meant as 20 kPa: 137.9 kPa, beyond every valve
    sc = Scenario.step_psi(before_psi=[0, 0, 0, 0], after_psi=[0, 0, 20.0, 0], duration=1.0)
    with pytest.raises(ValueError, match="zone 3 set pressure") as exc:
        simulate(default_plant, IntegralSeparationPI.paper_table2(), sc)
    assert "psi helper" in str(exc.value) and "137.9 kPa" in str(exc.value)


def test_initial_pressure_above_reach_is_refused(default_plant):
    sc = Scenario(1.0, [0.0], [[10.0, 0.0, 0.0, 0.0]], p0=[10.0, 0.0, 0.0, 101.0])
    with pytest.raises(ValueError, match="zone 4 initial pressure p0 101 kPa"):
        simulate(default_plant, IntegralSeparationPI.paper_table2(), sc)


def test_set_point_at_the_sensor_rail_is_refused(default_plant):
    plant = default_plant.replace(sensor=default_plant.sensor.replace(p_max=15.0))  # 15 "kPa" meant as 15 psi
    sc = Scenario(1.0, [0.0], [[16.0, 0.0, 0.0, 0.0]])
    with pytest.raises(ValueError, match="p_max = 15 kPa") as exc, warnings.catch_warnings():
        warnings.simplefilter("ignore", SensorRangeWarning)
        simulate(plant, IntegralSeparationPI.paper_table2(), sc)
    assert "zone 1" in str(exc.value) and "15 psi = 103.4 kPa" in str(exc.value)


# ----------------------------------------------------------------------------- a sensor range in psi
def test_sensor_range_in_psi_is_flagged_and_the_saturated_readings_marked(default_plant):
    """p_max = 15 (psi typed for kPa): the true pressure runs above a reading pinned at 15 kPa."""
    plant = default_plant.replace(sensor=default_plant.sensor.replace(p_max=15.0))
    sc = Scenario(1.5, [0.0], [[0.0, 0.0, 0.0, 14.0]], seed=2)  # the small edge chamber overshoots most
    with pytest.warns(SensorRangeWarning, match="p_max = 15 kPa"):
        res = simulate(plant, IntegralSeparationPI.paper_table2(), sc)
    assert any("sensor range p_max" in w for w in res.meta["checks"]["warnings"])
    # the overshoot takes the true pressure above the rail, where the reading is pinned
    assert res.p[:, 3].max() > 15.0 + 1.0 and res.y[:, 3].max() == 15.0
    sat = res.flags["sensor_saturated"]
    np.testing.assert_array_equal(sat[:, 3], res.y[:, 3] >= 15.0)
    assert sat[:, 3].any() and not sat[:, :3].any()
    assert set(res.status[sat[:, 3]]) == {"sensor_saturated"}
    assert any("sensor saturated" in w for w in res.meta["checks"]["warnings"])


def test_a_plain_run_has_no_saturation_flag(default_plant):
    res = simulate(default_plant, IntegralSeparationPI.paper_table2(), _step())
    assert "sensor_saturated" not in res.flags and set(res.status) == {"ok"}
    assert res.meta["checks"]["warnings"] == []


# ----------------------------------------------------------------------------- the other arguments
@pytest.mark.parametrize("kwargs, match, err", [
    ({"n_substeps": 0}, "n_substeps", ValueError),
    ({"n_substeps": 2.5}, "n_substeps", TypeError),
    ({"delay": -1}, "delay", ValueError),
    ({"engine": "gpu"}, "engine", ValueError),
    ({"seeds": -3}, "seeds", ValueError),
    ({"seeds": [0, "1"]}, r"seeds\[1\]", TypeError),
], ids=["zero-substeps", "float-substeps", "negative-delay", "unknown-engine", "negative-seed", "string-seed"])
def test_bad_arguments_name_the_parameter(default_plant, kwargs, match, err):
    with pytest.raises(err, match=match):
        simulate(default_plant, IntegralSeparationPI.paper_table2(), _step(), **kwargs)


def test_compiled_engine_asked_for_without_a_compiler_says_why(default_plant, monkeypatch):
    from mimo_cmp.sim import engine

    monkeypatch.setenv(engine.NO_COMPILE_ENV, "1")
    with pytest.raises(RuntimeError, match="MIMO_CMP_NO_COMPILE"):
        simulate(default_plant, IntegralSeparationPI.paper_table2(), _step(), engine="compiled")
    # and "auto" falls back to NumPy, saying so
    res = simulate(default_plant, IntegralSeparationPI.paper_table2(), _step())
    assert res.meta["engine"]["mode"] == "numpy" and "MIMO_CMP_NO_COMPILE" in res.meta["engine"]["reason"]


def test_psi_helper_values_are_what_they_say():
    # guards the psi-helper case above: 20 psi is 137.9 kPa
    assert psi_to_kpa(20.0) == pytest.approx(137.895, abs=1e-3)
