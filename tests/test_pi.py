"""The paper's integral-separation PI, exercised directly (no plant)."""

import numpy as np
import pytest

from mimo_cmp import paper
from mimo_cmp.controllers.pi import IntegralSeparationPI

# every check below is arithmetic on a few numbers: 1e-12 V covers rounding
TOL = 1e-12


def _ctrl(**kw):
    return IntegralSeparationPI.paper_table2(**kw)


@pytest.mark.parametrize("shape", [(4,), (3, 4)], ids=["single", "batch"])
@pytest.mark.parametrize("y_kpa", [15.0, 0.0], ids=["unclipped", "clipped"])
def test_no_integral_action_far_from_set_value(shape, y_kpa):
    c = _ctrl()
    c.reset()
    r = np.full(shape, 20.0)
    y = np.full(shape, y_kpa)
    e = r - y
    assert np.all(np.abs(e) > c.integral_band(r))  # the premise: outside the band
    expected = np.clip(c.kp * e / c.valve_gain, c.u_min, c.u_max)
    if y_kpa == 15.0:
        assert np.all(expected < c.u_max)  # really the unclipped case: Kp e / K = 4..7.5 V
    else:
        assert np.all(expected == c.u_max)
    for _ in range(20):
        u = c.step(y, r)
        assert u.shape == shape
        np.testing.assert_allclose(u, expected, rtol=0, atol=TOL)  # integrator frozen at 0
        assert not np.any(c.info.integrating)


def test_integrator_frozen_not_reset_outside_band():
    c = _ctrl()
    c.reset(u0=np.full(4, 2.0))  # integrator holds 20 kPa of demand
    r = np.full(4, 20.0)
    y = np.full(4, 17.0)  # e = 3 kPa: outside the band for every chamber except zone 1 (band 3.0 kPa)
    band = c.integral_band(r)
    outside = np.abs(r - y) > band
    assert outside[1:].all()
    u1 = c.step(y, r)
    u2 = c.step(y, r)
    np.testing.assert_allclose(u2[outside], u1[outside], rtol=0, atol=TOL)
    np.testing.assert_allclose(u1[outside], ((c.kp * 3.0 + 20.0) / c.valve_gain)[outside], rtol=0, atol=TOL)


@pytest.mark.parametrize("e_kpa", [0.5, -0.3], ids=["positive", "negative"])
@pytest.mark.parametrize("shape", [(4,), (3, 4)], ids=["single", "batch"])
def test_integrator_moves_by_kp_ki_e_dt(shape, e_kpa):
    c = _ctrl(dt=0.01)
    c.reset(u0=np.full(shape, 2.0))  # far from both limits
    r = np.full(shape, 20.0)
    y = r - e_kpa
    assert np.all(np.abs(r - y) <= c.integral_band(r))  # the premise: inside the band
    u = [c.step(y, r) for _ in range(6)]
    # first sample: bumpless start plus proportional part only
    np.testing.assert_allclose(u[0], np.broadcast_to(2.0 + c.kp * e_kpa / c.valve_gain, shape), rtol=0, atol=TOL)
    per_step = np.broadcast_to(c.kp * c.ki * e_kpa * c.dt / c.valve_gain, shape)
    for a, b in zip(u[:-1], u[1:]):
        np.testing.assert_allclose(b - a, per_step, rtol=0, atol=TOL)
    assert np.all(c.info.integrating)


def test_integral_band_follows_documented_rule():
    c = _ctrl(separation=1.35, separation_abs=0.05)
    # (a zone at r = 0 is vented, not regulated: see the test below, so the band is checked at r > 0)
    r = np.array([20.0, 20.0, 1.0, 0.1])
    expected = np.maximum(1.35 * np.abs(r) / (1.0 + c.kp), 0.05 * 6.894757293168361)
    np.testing.assert_allclose(c.integral_band(r), expected, rtol=1e-15)
    # just inside the band integrates, just outside does not
    c.reset(u0=np.full(4, 1.0))
    band = c.integral_band(r)
    c.step(r - 0.999 * band, r)
    assert np.all(c.info.integrating)
    c.step(r - 1.001 * band, r)
    assert not np.any(c.info.integrating)


@pytest.mark.parametrize("side", ["upper", "lower"])
def test_anti_windup_at_saturation(side):
    c = _ctrl(dt=0.01)
    r = np.full(4, 50.0)
    if side == "upper":
        i0 = 9.0  # V: integrator at 90 kPa of demand, below the clamp at 100
        e_push, e_back = 2.0, -0.5
    else:
        i0 = 0.5  # V: 5 kPa of demand, above the clamp at 0
        e_push, e_back = -2.0, 0.2
    c.reset(u0=np.full(4, i0))
    limit = c.u_max if side == "upper" else c.u_min
    for _ in range(50):
        u = c.step(r - e_push, r)
        np.testing.assert_array_equal(u, limit)  # saturated ...
        assert np.all(np.abs(e_push) <= c.integral_band(r))  # ... inside the band
        assert not np.any(c.info.integrating)  # ... and not integrating
    # error changes sign: the command leaves the limit at once, from the frozen integrator
    u = c.step(r - e_back, r)
    expected = (c.kp * e_back + i0 * c.valve_gain) / c.valve_gain
    assert np.all((expected > c.u_min) & (expected < c.u_max))
    np.testing.assert_allclose(u, expected, rtol=0, atol=TOL)


@pytest.mark.parametrize("shape", [(4,), (3, 4)], ids=["single", "batch"])
def test_bumpless_start(shape):
    rng = np.random.default_rng(3)
    u0 = rng.uniform(0.5, 9.5, size=shape)
    c = _ctrl()
    c.reset(y0=10.0 * u0, u0=u0)
    y = 10.0 * u0
    for _ in range(5):
        u = c.step(y, y)  # y == r: zero error
        np.testing.assert_allclose(u, u0, rtol=0, atol=TOL)


def test_reset_clears_integrator():
    c = _ctrl()
    r = np.full(4, 20.0)
    y = r - 0.5
    c.reset()
    first = [c.step(y, r) for _ in range(10)]
    c.reset()
    second = [c.step(y, r) for _ in range(10)]
    np.testing.assert_array_equal(np.array(first), np.array(second))  # reset-then-run reproduces
    assert not np.allclose(first[0], first[-1])  # the integrator did move in between


@pytest.mark.parametrize(
    "factory, table",
    [(IntegralSeparationPI.paper_table2, paper.TABLE2), (IntegralSeparationPI.paper_table3, paper.TABLE3)],
    ids=["table2", "table3"],
)
def test_presets_equal_paper_tables(factory, table):
    c = factory()
    np.testing.assert_array_equal(c.kp, table["kp"])
    np.testing.assert_array_equal(c.ki, table["ki"])
    # the tables as printed in the paper
    expected = {"TABLE2": ((8, 12, 15, 11), (5, 6, 6, 6)), "TABLE3": ((5, 11, 12, 11), (5, 6, 6, 6))}
    kp, ki = expected["TABLE2" if table is paper.TABLE2 else "TABLE3"]
    np.testing.assert_array_equal(c.kp, kp)
    np.testing.assert_array_equal(c.ki, ki)
    # overrides keep the gains
    c2 = factory(dt=0.005)
    assert c2.dt == 0.005
    np.testing.assert_array_equal(c2.kp, kp)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"kp": -1.0}, "kp"),
        ({"kp": 0.0}, "kp"),
        ({"kp": [8.0, 12.0, 15.0]}, "kp"),
        ({"ki": [5.0] * 5}, "ki"),
        ({"ki": -5.0}, "ki"),
        ({"separation": 1.0}, "separation"),
        ({"separation": 0.5}, "separation"),
        ({"separation_abs": -0.1}, "separation_abs"),
        ({"valve_gain": 0.0}, "valve_gain"),
        ({"dt": 0.0}, "dt"),
        ({"dt": -0.01}, "dt"),
        ({"u_max": 10.5}, "command limits"),
        ({"u_min": -1.0}, "command limits"),
    ],
    ids=["kp-negative", "kp-zero", "kp-length", "ki-length", "ki-negative", "separation-1", "separation-0.5",
         "separation_abs-negative", "valve_gain-0", "dt-0", "dt-negative", "u_max-10.5", "u_min-negative"],
)
def test_bad_hyperparameters_raise(kwargs, match):
    with pytest.raises(ValueError, match=match):
        IntegralSeparationPI(**kwargs)


@pytest.mark.parametrize(
    "y, r, match",
    [
        ([1.0, np.nan, 1.0, 1.0], [1.0] * 4, "measurement"),
        ([1.0, np.inf, 1.0, 1.0], [1.0] * 4, "measurement"),
        ([1.0] * 4, [np.nan, 1.0, 1.0, 1.0], "reference"),
        ([1.0] * 3, [1.0] * 3, "shape"),
    ],
    ids=["nan-y", "inf-y", "nan-r", "wrong-shape"],
)
def test_bad_step_input_raises(y, r, match):
    c = _ctrl()
    c.reset()
    with pytest.raises(ValueError, match=match):
        c.step(np.array(y), np.array(r))


def test_batch_equals_separate_controllers():
    rng = np.random.default_rng(7)
    n, B = 60, 3
    r = np.repeat(rng.uniform(3.0, 30.0, size=(1, B, 4)), n, axis=0)
    # errors sweep from far outside the band to inside it (both branches of the switch)
    decay = np.exp(-np.arange(n) / 10.0)[:, None, None]
    y = r * (1.0 - decay) + 0.02 * rng.standard_normal((n, B, 4))
    u0 = rng.uniform(0.0, 3.0, size=(B, 4))
    batch = _ctrl()
    batch.reset(u0=u0)
    singles = [_ctrl() for _ in range(B)]
    for b, s in enumerate(singles):
        s.reset(u0=u0[b])
    integrating_seen = np.zeros(2, dtype=bool)
    for k in range(n):
        ub = batch.step(y[k], r[k])
        assert ub.shape == (B, 4)
        for b, s in enumerate(singles):
            # elementwise arithmetic on the same numbers: bit-identical
            np.testing.assert_array_equal(ub[b], s.step(y[k, b], r[k, b]))
        integrating_seen |= [batch.info.integrating.any(), (~batch.info.integrating).any()]
    assert integrating_seen.all()


def test_zero_set_pressure_vents_and_resets_the_integrator():
    # the paper's "valve set to zero in advance": r = 0 gives u_min whatever the (noisy) reading, and the
    # integrator restarts from 0 when the zone is asked to move again
    pi = IntegralSeparationPI.paper_table2()
    pi.reset(u0=np.array([1.0, 1.0, 1.0, 1.0]))
    r = np.array([0.0, 10.0, 0.0, 10.0])
    for y0 in (-0.02, 0.02, -0.01):
        u = pi.step(np.array([y0, 10.0, y0, 10.0]), r)
        np.testing.assert_array_equal(u[[0, 2]], 0.0)
        # the zones with a set pressure keep holding their bumpless command (y == r: no change)
        np.testing.assert_allclose(u[[1, 3]], 1.0, rtol=0, atol=1e-12)
    # zone 1 asked to 10 kPa again, reading 10 kPa: no integral memory of the vented phase -> u = 0
    u = pi.step(np.full(4, 10.0), np.full(4, 10.0))
    assert u[0] == 0.0 and u[1] == pytest.approx(1.0)


def test_with_gains_batch_equals_separate_controllers():
    # per-run gains (B, 4): each run behaves exactly like a controller built with its own gains
    base = IntegralSeparationPI.paper_table2()
    kp = np.array([[8.0, 12.0, 15.0, 11.0], [5.0, 11.0, 12.0, 11.0]])
    ki = np.array([[5.0, 6.0, 6.0, 6.0], [5.0, 6.0, 6.0, 6.0]])
    batch = base.with_gains(kp, ki)
    singles = [IntegralSeparationPI(kp=kp[b], ki=ki[b]) for b in range(2)]
    rng = np.random.default_rng(3)
    r = np.full((2, 4), 10.0)
    for _ in range(20):
        y = r - rng.uniform(-1.0, 1.0, (2, 4))
        u = batch.step(y, r)
        for b in range(2):
            np.testing.assert_array_equal(u[b], singles[b].step(y[b], r[b]))
    assert base.kp.shape == (4,)  # the original is untouched
    with pytest.raises(ValueError, match="shape"):
        base.with_gains(kp, ki[:, :3])


# --- the latch-up (issue 13, part 3): a frozen integrator never keeps the loop outside its band -----------------

def test_wound_integrator_is_kept_in_the_hold_range_outside_the_band():
    """Outside the band the integrator is frozen, but never beyond ``r -+ (1 + Kp) eps / separation``."""
    c = _ctrl()
    c.reset(u0=np.full(4, 10.0))  # wound to the top: 10 V of demand (a valve stick)
    r = np.full(4, 10.0)
    y = np.full(4, 5.0)  # far below the set value: outside the band, no integral action
    assert np.all(np.abs(r - y) > c.integral_band(r))
    c.step(y, r)
    lo, hi = c.integral_hold_range(r)
    np.testing.assert_allclose(c._integ, hi, rtol=0, atol=TOL)  # clipped from 10 V x K to the top of the range
    # analytic: on the design model (y = demand at steady state, unit loop gain) P plus the frozen integrator
    # settle at y = (Kp r + I) / (1 + Kp): with I at either end of the range that is eps/separation from r,
    # inside the band (separation > 1), so the loop comes back into the band and the integrator takes over
    for integ in (lo, hi):
        y_ss = (c.kp * r + integ) / (1.0 + c.kp)
        np.testing.assert_allclose(np.abs(y_ss - r), c.integral_band(r) / c.separation, rtol=1e-12)
        assert np.all(np.abs(y_ss - r) < c.integral_band(r))


def test_integrator_inside_the_hold_range_is_untouched_outside_the_band():
    c = _ctrl()
    c.reset(u0=np.full(4, 1.0))  # 1 V x K of demand, inside the hold range of r = 10 kPa
    r = np.full(4, 10.0)
    c.step(np.full(4, 5.0), r)
    before = c._integ.copy()
    lo, hi = c.integral_hold_range(r)
    assert np.all((before > lo) & (before < hi))
    for _ in range(5):
        c.step(np.full(4, 5.0), r)
    np.testing.assert_array_equal(c._integ, before)  # frozen, as the paper says


PI_BASED = ["pi_paper_t2", "pi_paper_t3", "pi_tuned", "static_decoupler", "static_decoupler_wc", "dynamic_ideal",
            "dynamic_simplified", "dynamic_inverted", "dynamic_ideal_mid", "svd"]


@pytest.fixture(scope="module")
def stick_runs():
    from mimo_cmp import scenarios as S
    from mimo_cmp.plants.params import Plant
    from mimo_cmp.registry import design_head, make
    from mimo_cmp.sim.simulator import simulate

    truth = Plant.default()
    entry = next(e for e in S.fault_scenarios() if e.name == "fault_valve_stick_c1")
    return entry, {n: simulate(truth, make(n, design_head(truth)), entry.scenario) for n in PI_BASED}


@pytest.mark.parametrize("name", PI_BASED)
def test_every_pi_based_controller_comes_back_after_the_valve_stick(stick_runs, name):
    """Issue 13: after the 1 s valve stick, within 0.02 psi of the set point within 2 s of the release, on the
    reading the controller holds; the true pressure within the same band widened by the sensor's error band
    (zero error, span and drift of the calibrated head's accuracy class, issue 11)."""
    from mimo_cmp.plants.params import Plant
    from mimo_cmp.units import kpa_to_psi

    entry, runs = stick_runs
    res = runs[name]
    sen = Plant.default().sensor
    t_release = entry.params["fault_s"][1]
    after = res.t >= t_release
    sensor_band = kpa_to_psi(sen.offset_max + sen.span_max * np.max(res.r) + sen.drift_max * res.t[-1])
    assert res.t[-1] - t_release >= 2.0 - res.dt - 1e-9  # the run covers the 2 s (last sample 2 s - dt after)
    for signal, band in ((res.y, 0.02), (res.p, 0.02 + sensor_band)):
        out = np.any(kpa_to_psi(np.abs(signal - res.r)) > band, axis=1) & after
        last_out = res.t[np.nonzero(out)[0][-1]] if out.any() else t_release
        assert last_out - t_release < 2.0 and not out[-1], f"{name}: last outside the band at {last_out:.2f} s"
