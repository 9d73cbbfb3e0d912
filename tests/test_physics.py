"""Physics of the nonlinear head: conservation, equilibria, backends, integrator, coupling.

The coupling checks are the acceptance of the calibrated default plant against
the paper (Figs. 4-6, PLANT.md calibration targets). They use open-loop valve
commands, as in the paper's coupling experiments: the neighbours' valves are
"set to zero in advance" (Figs. 4-5) or hold the pre-inflation pressure
(Fig. 6), and the stepped chamber's valve gets the command of its set pressure.
Peaks are read on the true chamber pressure ``p``: the sensor noise (a few
thousandths of a psi) would otherwise be as large as the pre-inflated peaks.
"""

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from mimo_cmp.controllers.base import OpenLoop
from mimo_cmp.controllers.pi import IntegralSeparationPI
from mimo_cmp.plants.head import (
    NX,
    SIM_SUBSTEPS,
    SL_P,
    casadi_dynamics,
    chamber_volume,
    dynamics,
    prepare,
    steady_state,
)
from mimo_cmp.sim import Scenario, simulate
from mimo_cmp.sim.simulator import rk4
from mimo_cmp.units import kpa_to_psi, psi_to_kpa


# --------------------------------------------------------------------------- mass balance
def test_closed_chambers_conserve_gas(default_plant):
    """With the valves cut off (and no leak), every chamber keeps its amount of gas ``P V`` while walls and creep move."""
    head = default_plant.head.replace(fill_max=1e-12, vent_max=1e-12, leak=np.zeros(4))
    prm = prepare(head)
    p0 = np.array([10.0, 25.0, 5.0, 30.0])  # kPa; large differences: the walls travel far
    x = np.concatenate([p0, np.zeros(4), np.zeros(4), np.zeros(3)])[None]  # walls and creep unsettled
    u = np.zeros((1, 4))

    def gas(x):
        return (x[:, SL_P] + head.p_atm) * chamber_volume(x, prm)

    m0 = gas(x)
    worst = 0.0
    for _ in range(200):  # 2 s in 10 ms chunks of 1 ms RK4 steps
        x = rk4(x, u, prm, 1e-3, 10)
        worst = max(worst, float(np.max(np.abs(gas(x) / m0 - 1.0))))
    # the state really moved (otherwise conservation is trivial)
    assert np.max(np.abs(x[0, SL_P] - p0)) > 1.0
    assert np.max(np.abs(x[0, 12:15])) > 0.1
    # 1e-8 relative: the RK4 truncation error with 1 ms steps is ~1e-10 here
    # (6.8e-9 with 2.5 ms steps), the 1e-12 cm^3/s leak ~1e-14
    assert worst < 1e-8, worst


# --------------------------------------------------------------------------- equilibria
PRESSURES = {
    "zero": [0.0, 0.0, 0.0, 0.0],
    "staircase": [5.0, 10.0, 15.0, 20.0],
    "alternating": [30.0, 0.0, 30.0, 0.0],
    "preinflated": [0.0, 24.13, 0.0, 24.13],
    "high": [60.0, 55.0, 70.0, 40.0],
}


@pytest.mark.parametrize("p", list(PRESSURES.values()), ids=list(PRESSURES))
def test_steady_state_is_an_equilibrium(default_plant, p):
    prm = prepare(default_plant.head)
    x, u = steady_state(p, prm)
    assert x.shape == (NX,) and u.shape == (4,)
    np.testing.assert_array_equal(x[SL_P], p)
    # 1e-10 (kPa/s, cm^3/s): the equilibrium is exact up to rounding
    np.testing.assert_allclose(dynamics(x, u, prm), 0.0, atol=1e-10)


def test_steady_state_batch_matches_single(default_plant):
    prm = prepare(default_plant.head)
    P = np.array(list(PRESSURES.values()))
    xb, ub = steady_state(P, prm)
    assert xb.shape == (len(P), NX)
    for i, p in enumerate(P):
        x, u = steady_state(p, prm)
        np.testing.assert_array_equal(xb[i], x)
        np.testing.assert_array_equal(ub[i], u)
    np.testing.assert_allclose(dynamics(xb, ub, prm), 0.0, atol=1e-10)


def test_steady_state_is_not_an_equilibrium_for_other_command(default_plant):
    # guards the test above: dynamics() does react to an off-equilibrium command
    prm = prepare(default_plant.head)
    x, u = steady_state(PRESSURES["staircase"], prm)
    assert np.max(np.abs(dynamics(x, u + 0.1, prm))) > 1.0


def test_open_loop_settles_at_static_gain(quiet_plant):
    u = np.array([1.5, 0.8, 2.2, 0.5])  # V
    head = quiet_plant.head
    ctrl = OpenLoop(times=[0.0], commands=[u])
    sc = Scenario(20.0, [0.0], [head.valve_gain * u], p0=np.zeros(4))
    res = simulate(quiet_plant, ctrl, sc)
    # the valve feeds the leak through R: (K u - p) / R = leak p, so p = K u / (1 + R leak)
    expected = head.valve_gain * u / (1.0 + head.resistance * head.leak)
    assert np.all(expected < head.valve_gain * u)  # the leak is on (the check below would pass without it)
    # 1e-3 kPa after 20 s: more than 10 creep time constants, the slowest mode
    np.testing.assert_allclose(res.p[-1], expected, atol=1e-3)
    np.testing.assert_allclose(res.y[-1], expected, atol=1e-3)  # ideal sensor: y == p


def test_sealed_chamber_loses_gas_through_its_leak_only(default_plant):
    """Valves cut off: d(P V)/dt = -p_atm leak p exactly (mass balance of the leak), while walls and creep move."""
    head = default_plant.head.replace(fill_max=1e-12, vent_max=1e-12)
    prm = prepare(head)
    x = np.concatenate([[20.0, 25.0, 10.0, 30.0], np.zeros(4), np.zeros(4), np.zeros(3)])[None]
    u = np.zeros((1, 4))
    h, gas, loss = 1e-3, [], []
    for _ in range(2000):  # 2 s
        gas.append((x[0, SL_P] + head.p_atm) * chamber_volume(x, prm)[0])
        loss.append(head.p_atm * head.leak * x[0, SL_P])
        x = rk4(x, u, prm, h, 1)
    gas, loss = np.array(gas), np.array(loss)
    # the change of P V over 2 s is the integrated leak flow (trapezoid rule, 1 ms steps: 1e-6 relative)
    lost = np.sum(0.5 * (loss[1:] + loss[:-1]), axis=0) * h
    np.testing.assert_allclose(gas[0] - gas[-1], lost, rtol=1e-5)
    assert np.all(lost > 1e-3 * (gas[0] - head.p_atm * head.volume))  # it acted (the check above is not 0 = 0)
    # and the shipped head's leak is the documented assumption: leak = V0 / (p_atm tau)
    from mimo_cmp.plants.params import LEAK_DECAY_TAU_S

    np.testing.assert_allclose(head.leak, head.volume / (head.p_atm * LEAK_DECAY_TAU_S), rtol=1e-12)


# --------------------------------------------------------------------------- NumPy vs CasADi
@pytest.mark.parametrize("symbolic", ["SX", "MX"])
def test_casadi_evaluates_the_same_equations(default_plant, symbolic):
    f = casadi_dynamics(default_plant.head, symbolic=symbolic)
    prm = prepare(default_plant.head)
    rng = np.random.default_rng(12345)
    for _ in range(50):
        x = np.concatenate([
            rng.uniform(0, 60, 4),      # p, kPa
            rng.uniform(0, 80, 4),      # p_valve, kPa (the flow clip is hit in both directions)
            rng.uniform(-1, 3, 4),      # creep, cm^3
            rng.uniform(-0.4, 0.4, 3),  # walls, cm^3
        ])
        u = rng.uniform(0, 10, 4)
        dx_ca = np.asarray(f(x, u)).ravel()
        # 1e-12: the same expressions, only the order of floating-point operations may differ
        # (measured 1e-13 absolute on derivatives of order 1e3)
        np.testing.assert_allclose(dx_ca, dynamics(x, u, prm), rtol=1e-12, atol=1e-12)


# --------------------------------------------------------------------------- integrator
def _rk4_vs_radau(head, seed=0, n_cmd=100, dt=0.01, u_max=10.0):
    """Max |p_rk4 - p_radau|, kPa, over n_cmd random commands each held for one sample."""
    prm = prepare(head)
    U = np.random.default_rng(seed).uniform(0.0, u_max, size=(n_cmd, 4))
    x0, _ = steady_state(np.zeros(4), prm)
    x, xr = x0[None].copy(), x0.copy()
    worst = 0.0
    for u in U:
        # restart the reference at every switch: the input is piecewise constant
        sol = solve_ivp(lambda t, z: dynamics(z, u, prm), (0.0, dt), xr, method="Radau", rtol=1e-10, atol=1e-10)
        assert sol.success
        xr = sol.y[:, -1]
        x = rk4(x, u[None], prm, dt / SIM_SUBSTEPS, SIM_SUBSTEPS)  # the simulator's default sub-steps
        worst = max(worst, float(np.max(np.abs(x[0, SL_P] - xr[SL_P]))))
    return worst


@pytest.mark.slow
def test_rk4_matches_adaptive_reference(default_plant):
    err = _rk4_vs_radau(default_plant.head)
    # measured 2.4e-3 kPa at 3 sub-steps (seed 0, commands 0..10 V; 8.6e-3 at 2, 3.6e-3 at 4: not
    # monotone, the error depends on where the kink falls in a step): the flow limit clips the
    # right-hand side, which is not smooth there, so RK4 loses its 4th order; bound ~2x measured
    assert err < 5e-3, err


@pytest.mark.slow
def test_rk4_error_comes_from_the_flow_limit(default_plant):
    # same commands without the flow limit: smooth right-hand side, 4th-order accurate
    head = default_plant.head.replace(fill_max=1e6, vent_max=1e6)
    err = _rk4_vs_radau(head)
    # measured 1.07e-4 kPa at 3 sub-steps on the head calibrated for issue 11 (6.2e-4 at 2, 3.1e-5 at 4:
    # fourth order, (4/3)^4 = 3.2); bound ~2x measured
    assert err < 2.2e-4, err


# --------------------------------------------------------------------------- coupling (paper Figs. 4-6)
PRE_PSI = 3.5  # paper: neighbours pre-inflated to 3.5 psi
PEAK_VISIBLE_PSI = 0.02  # a neighbour jump the paper's sensors clearly show
RETURN_PSI = 0.005  # "returns to its setpoint" by the end of the run


@pytest.fixture(scope="module")
def step_runs(default_plant):
    """Open-loop step tests on the default plant, cached: ``run(zone, amp_psi, preinflated)``."""
    cache = {}
    gain = default_plant.head.valve_gain

    def run(zone, amp_psi, preinflated=(), duration=4.0, controller="open_loop"):
        key = (zone, amp_psi, tuple(preinflated), duration, controller)
        if key not in cache:
            before = np.zeros(4)
            before[[z - 1 for z in preinflated]] = PRE_PSI
            after = before.copy()
            after[zone - 1] = amp_psi
            sc = Scenario.step_psi(before_psi=before, after_psi=after, duration=duration)
            if controller == "open_loop":
                ctrl = OpenLoop(times=[0.0], commands=[psi_to_kpa(after) / gain], dt=sc.dt)
            else:
                ctrl = IntegralSeparationPI.paper_table2(dt=sc.dt)
            res = simulate(default_plant, ctrl, sc)
            dev = kpa_to_psi(res.p - res.r)  # deviation from each zone's own set pressure, psi
            cache[key] = {"peak": np.max(np.abs(dev), axis=0), "end": np.abs(dev[-1]), "dev": dev}
        return cache[key]

    return run


@pytest.mark.parametrize("controller", ["open_loop", "pi_table2"])
def test_zone3_step_neighbours_jump_and_return(step_runs, controller):
    # a 2 psi step of zone 3 from all zero; with the PI the neighbours' set pressure is 0
    r = step_runs(3, 2.0, controller=controller)
    for z in (2, 4):
        assert r["peak"][z - 1] > PEAK_VISIBLE_PSI, (z, r["peak"])
        # the squeezed neighbour's pressure rises, it is not sucked down
        assert r["dev"][:, z - 1].max() == pytest.approx(r["peak"][z - 1])
        assert r["end"][z - 1] < RETURN_PSI, (z, r["end"])


@pytest.mark.parametrize(
    "zone, neighbours",
    [(3, (2, 4)), (1, (2,))],
    ids=["zone3-neighbours-2-4", "zone1-neighbour-2"],
)
def test_preinflation_reduces_neighbour_peak_5x(step_runs, zone, neighbours):
    naive = step_runs(zone, 2.0)
    pre = step_runs(zone, 2.0, preinflated=neighbours)
    for z in neighbours:
        # paper Fig. 6: "the coupling effect is reduced greatly"; factor 5 is PLANT.md's target
        assert naive["peak"][z - 1] >= 5.0 * pre["peak"][z - 1], (z, naive["peak"], pre["peak"])
        assert pre["end"][z - 1] < RETURN_PSI


def test_zone1_neighbour_peak_grows_with_step(step_runs):
    small, large = step_runs(1, 0.5), step_runs(1, 2.0)
    # paper Fig. 4: "with the zone 1 pressure increasing, the peak pressure of chamber 2 also increases"
    assert large["peak"][1] > small["peak"][1], (small["peak"][1], large["peak"][1])
    for r in (small, large):
        assert r["end"][1] < RETURN_PSI


@pytest.mark.parametrize("amp_psi", [0.5, 2.0], ids=["0.5psi", "2psi"])
def test_zone3_coupling_stronger_than_zone1(step_runs, amp_psi):
    z3, z1 = step_runs(3, amp_psi), step_runs(1, amp_psi)
    # paper Fig. 5: walls (2,3), (3,4) couple more strongly than (1,2)
    assert min(z3["peak"][1], z3["peak"][3]) > z1["peak"][1], (z3["peak"], z1["peak"])


@pytest.mark.slow
def test_closed_loop_step_matches_dop853_within_the_benchmark_target(default_plant):
    """Issue 11's accuracy target on the benchmark's own case: the paper's PI stepping all zones from rest,
    its valve commands replayed open loop through DOP853 at rtol = atol = 1e-12; the largest pressure
    difference lies in the first samples (the supply-flow limit switching inside an RK4 step), so the
    first second decides it. Measured 3.0e-3 kPa at the default 3 sub-steps (1.3e-2 at 2)."""
    from mimo_cmp.evaluation.baselines import REFERENCE_SOLVER, replay, scenario, solve_ivp_integrator

    sc = scenario(duration=1.0, seed=0)
    res = simulate(default_plant, IntegralSeparationPI.paper_table2(), sc, seeds=0)
    assert res.meta["n_substeps"] == SIM_SUBSTEPS
    p_ref = replay(default_plant, sc, res.u_valve, solve_ivp_integrator(default_plant.head, REFERENCE_SOLVER))
    err = float(np.max(np.abs(res.p - p_ref)))
    assert err <= 0.005, err  # the benchmark's target (issue 11), kPa
