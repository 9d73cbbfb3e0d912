"""Disturbance and fault events: each one's effect checked against what physics says it must be."""

import math

import numpy as np
import pytest

from mimo_cmp.controllers.base import OpenLoop
from mimo_cmp.controllers.pi import IntegralSeparationPI
from mimo_cmp.plants.head import chamber_volume, prepare
from mimo_cmp.sim.events import (
    Leak,
    PadLoad,
    SensorDropout,
    SensorFreeze,
    SupplyDrop,
    ValveStick,
)
from mimo_cmp.sim.scenario import Scenario
from mimo_cmp.sim.simulator import simulate
from mimo_cmp.units import psi_to_kpa

P0 = psi_to_kpa(np.array([1.5, 1.5, 1.5, 1.5]))


def hold_scenario(events, duration=3.0):
    return Scenario(duration, [0.0], [P0], p0=P0, seed=3, events=events)


def open_loop(plant):
    u0 = P0 / np.asarray(plant.head.valve_gain)
    return OpenLoop(times=[0.0], commands=[u0])


def test_leak_lowers_open_loop_pressure_to_the_resistive_divider(default_plant):
    """Steady state with a leak g on top of the head's own leak g0: (K u - p)/R = (g + g0) p, so
    p = K u / (1 + (g + g0) R); other chambers unchanged."""
    g = 0.2
    res = simulate(default_plant, open_loop(default_plant), hold_scenario((Leak(chamber=2, t_start=0.5, conductance=g),),
                                                                          duration=8.0))
    R = np.asarray(default_plant.head.resistance)
    g0 = np.asarray(default_plant.head.leak)
    expected = P0[1] / (1.0 + (g + g0[1]) * R[1])
    p_end = res.p[-1]
    # the dead band and D/A quantisation move the held command by < 1 mV (0.01 kPa)
    assert p_end[1] == pytest.approx(expected, abs=0.02)
    assert p_end[1] < P0[1] - 0.5 * (P0[1] - expected)
    np.testing.assert_allclose(p_end[[0, 2, 3]], P0[[0, 2, 3]], atol=0.02)
    assert np.all(np.abs(res.p[res.t < 0.5] - P0) < 0.02)


def test_supply_drop_scales_the_regulator_gain(default_plant):
    """Open loop, steady state p = (1 - fraction) K u in every chamber (venting is unaffected)."""
    f = 0.25
    res = simulate(default_plant, open_loop(default_plant), hold_scenario((SupplyDrop(t_start=0.5, fraction=f),),
                                                                          duration=8.0))
    np.testing.assert_allclose(res.p[-1], (1 - f) * P0, atol=0.02)
    # and it recovers when the supply comes back
    res2 = simulate(default_plant, open_loop(default_plant),
                    hold_scenario((SupplyDrop(t_start=0.5, t_end=3.0, fraction=f),), duration=10.0))
    np.testing.assert_allclose(res2.p[-1], P0, atol=0.02)


def test_pad_load_conserves_gas_when_the_valves_cannot_flow(default_plant):
    """With no flow (huge resistance, no leak) d(PV)/dt = 0: P (V - v_pad) stays constant through the load step."""
    h = default_plant.head.replace(resistance=np.full(4, 1e12), leak=np.zeros(4))
    plant = default_plant.replace(head=h)
    ev = PadLoad(t_start=0.2, volume=[1.0, 0.5, 0.3, 0.1], ramp=0.1)
    sc = hold_scenario((ev,), duration=1.0)
    res = simulate(plant, open_loop(plant), sc, record_states=True)
    prm = prepare(h)
    v_pad = ev.displaced(res.t)
    V = chamber_volume(res.x, prm) - v_pad
    PV = (res.p + h.p_atm) * V
    np.testing.assert_allclose(PV, np.broadcast_to(PV[0], PV.shape), rtol=1e-6)
    # and the pressure went up by about P dv / (V + P c) (compliance, creep and walls take part of it)
    assert np.all(res.p[-1] > P0 + 0.5 * (P0 + h.p_atm) * np.array(ev.volume) / (np.asarray(h.volume) + 50))


def test_pad_load_is_rejected_by_the_pi(default_plant):
    ctrl = IntegralSeparationPI.paper_table2()
    res = simulate(default_plant, ctrl, hold_scenario((PadLoad(t_start=0.5, volume=1.0),), duration=4.0))
    # true pressures against where the loop held them before the load (its reading at P0: the true pressure
    # is off P0 by the sensor's error)
    dev = np.abs(res.p - res.p[0])
    assert dev[(res.t > 0.5) & (res.t < 1.0)].max() > psi_to_kpa(0.05)  # a visible bump ...
    assert dev[res.t > 3.0].max() < psi_to_kpa(0.02)  # ... that the loop removes
    assert np.abs(res.y[res.t > 3.0] - P0).mean(axis=0).max() < psi_to_kpa(0.005)  # and the reading is back at P0


def test_sensor_faults_change_only_the_reading(default_plant):
    events = (SensorFreeze(chamber=1, t_start=0.5), SensorDropout(chamber=3, t_start=0.7, t_end=0.9, value=0.0))
    res = simulate(default_plant, open_loop(default_plant), hold_scenario(events, duration=1.2))
    k0 = np.searchsorted(res.t, 0.5 - 1e-9)
    assert np.all(res.y[k0:, 0] == res.y[k0 - 1, 0])
    assert np.unique(res.y[:k0, 0]).size > 1  # noisy before
    on = (res.t > 0.7 - 1e-9) & (res.t < 0.9 - 1e-9)
    assert np.all(res.y[on, 2] == 0.0)
    assert np.all(res.y[~on, 2] > 5.0)
    # open loop: the truth does not care what the sensor says
    np.testing.assert_allclose(res.p, np.broadcast_to(P0, res.p.shape), atol=0.02)


def test_valve_stick_holds_the_previous_command(default_plant):
    sc = Scenario(2.0, [0.0, 0.5], [P0, P0 * 1.2], p0=P0, seed=1, events=(ValveStick(chamber=4, t_start=0.3),))
    res = simulate(default_plant, IntegralSeparationPI.paper_table2(), sc)
    k0 = np.searchsorted(res.t, 0.3 - 1e-9)
    assert np.all(res.u_valve[k0:, 3] == res.u_valve[k0 - 1, 3])
    assert np.ptp(res.u[k0:, 3]) > 0.1  # the controller keeps asking ...
    assert res.p[-1, 3] < P0[3] * 1.1  # ... the stuck zone stays near its old pressure
    assert res.p[-1, 0] == pytest.approx(P0[0] * 1.2, abs=psi_to_kpa(0.03))


def test_events_in_a_batch_leave_other_runs_bit_identical(default_plant):
    ctrl = IntegralSeparationPI.paper_table2()
    plain = hold_scenario(())
    leaky = hold_scenario((Leak(chamber=1, t_start=0.3, conductance=0.3), PadLoad(t_start=1.0, volume=0.5)))
    alone = simulate(default_plant, ctrl, plain)
    batch = simulate(default_plant, ctrl, [plain, leaky])
    assert np.array_equal(batch.p[:, 0], alone.p)
    assert not np.array_equal(batch.p[:, 1], alone.p)
    leaky_alone = simulate(default_plant, ctrl, leaky)
    assert np.array_equal(batch.p[:, 1], leaky_alone.p)


def test_scenario_keeps_events_and_validates():
    ev = (Leak(chamber=2, t_start=0.5, conductance=0.1),)
    sc = hold_scenario(ev)
    assert sc.with_seed(9).events == ev
    d = sc.to_dict()["events"][0]
    assert d == {"kind": "Leak", "t_start": 0.5, "t_end": "inf", "chamber": 2, "conductance": 0.1}
    with pytest.raises(ValueError, match="chamber"):
        Leak(chamber=0, t_start=0.1)
    with pytest.raises(ValueError, match="fraction"):
        SupplyDrop(t_start=0.1, fraction=1.5)
    with pytest.raises(ValueError, match="t_end"):
        SensorFreeze(chamber=1, t_start=1.0, t_end=0.5)
    with pytest.raises(ValueError, match="t_start"):
        ValveStick(chamber=1, t_start=math.nan)
    with pytest.raises(ValueError, match="ramp"):
        PadLoad(t_start=0.1, ramp=0.0)
    with pytest.raises(ValueError, match="after the end"):
        hold_scenario((Leak(chamber=1, t_start=5.0),))
    with pytest.raises(TypeError, match="events"):
        hold_scenario(("leak",))
