"""Gain-scheduled LQI and dynamic decouplers (mimo_cmp.controllers.scheduled): grid, interpolation, switching,
and the closed loop on the saturating head (issue 12, part 3)."""

import numpy as np
import pytest

from mimo_cmp import metrics
from mimo_cmp.controllers.decoupling import DynamicDecoupler
from mimo_cmp.controllers.lqi import LQI, closed_loop_radius
from mimo_cmp.controllers.scheduled import (
    SCHEDULE_GRID_PSI,
    HeadLinearizer,
    OperatingGrid,
    ScheduledDecoupler,
    ScheduledLQI,
)
from mimo_cmp.plants.linear import linearize
from mimo_cmp.registry import design_head, make
from mimo_cmp.scenarios import suite
from mimo_cmp.sim.scenario import Scenario
from mimo_cmp.sim.simulator import simulate
from mimo_cmp.units import kpa_to_psi, psi_to_kpa


@pytest.fixture(scope="module")
def dh(default_plant):
    return design_head(default_plant)


def test_grid_is_documented_and_covers_the_mpc_pressure_limit():
    assert SCHEDULE_GRID_PSI[0] == 0.0 and SCHEDULE_GRID_PSI[-1] == 5.0
    assert np.allclose(np.diff(SCHEDULE_GRID_PSI), 0.5)


def test_multilinear_interpolation_is_exact_for_multilinear_functions():
    g = OperatingGrid((0.0, 1.0, 2.5, 3.5))
    rng = np.random.default_rng(0)
    coef = rng.normal(size=6)

    def f(p):  # multilinear in the four pressures (kPa)
        return coef[0] + coef[1] * p[0] + coef[2] * p[1] * p[2] + coef[3] * p[0] * p[3] + coef[4] * np.prod(p) * 1e-3

    for _ in range(5):
        p = psi_to_kpa(rng.uniform(0.0, 3.5, 4))
        corners = g.corners(p)
        assert abs(sum(w for _, w in corners) - 1.0) < 1e-12
        approx = sum(w * f(g.point(i)) for i, w in corners)
        assert abs(approx - f(p)) < 1e-9 * max(1.0, abs(f(p)))
    # on a grid point: that point alone; outside: clamped
    on = g.corners(psi_to_kpa(np.array([1.0, 2.5, 0.0, 3.5])))
    assert on == [((1, 2, 0, 3), 1.0)]
    assert g.corners(psi_to_kpa(np.array([9.0, -1.0, 0.0, 0.0]))) == [((3, 0, 0, 0), 1.0)]


def test_head_linearizer_is_linearize(dh):
    lin = HeadLinearizer(dh.head)
    for p_psi in ((1.5,) * 4, (1.0, 3.5, 0.0, 0.0)):
        p = psi_to_kpa(np.array(p_psi))
        a, b = lin.model(p), linearize(dh.head, p)
        for k in ("A", "B", "C", "D", "x_op", "u_op", "y_op"):
            np.testing.assert_array_equal(getattr(a, k), getattr(b, k))


def test_lqi_on_a_grid_point_is_the_fixed_lqi_designed_there(dh):
    """A set point on the grid gets exactly the fixed LQI's gains at that point, with the equilibrium as op."""
    c = ScheduledLQI(head=dh).design()
    r = psi_to_kpa(np.array([1.0, 3.5, 0.0, 0.0]))
    d = c.design_at(r)
    fixed = LQI().design(linearize(dh.head, r))
    for k in ("Kx", "Kz", "L"):
        np.testing.assert_allclose(getattr(d, k), getattr(fixed, k), rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(d.model.A, fixed.model.A, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(d.model.y_op, r)
    assert c.counters["grid_points_designed"] == 1


def test_decoupler_on_a_grid_point_is_the_fixed_decoupler_designed_there(dh):
    c = ScheduledDecoupler(head=dh, kind="ideal").design()
    r = psi_to_kpa(np.array([2.0, 1.0, 2.0, 1.0]))
    pre = c.design_at(r)
    fixed = DynamicDecoupler(kind="ideal").design(linearize(dh.head, r)).pre
    for k in ("A", "Bv", "Bu", "Cx", "Dv"):
        np.testing.assert_allclose(getattr(pre, k), getattr(fixed, k), rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("r_psi", [(0.25, 3.25, 0.25, 0.25), (1.25, 1.75, 0.75, 1.25), (2.25, 0.25, 2.25, 0.75)])
def test_interpolated_designs_are_stable_on_the_head_linearised_there(r_psi, dh):
    """In the middle of a grid cell (the worst place for an interpolation) the interpolated LQI gains stabilise
    the design head linearised at that point, and the interpolated decoupler is stable."""
    r = psi_to_kpa(np.array(r_psi))
    lqi = ScheduledLQI(head=dh).design()
    d = lqi.design_at(r)
    md = linearize(dh.head, r).discretize(0.01)
    assert closed_loop_radius(md, d.Kx, d.Kz, 0.01) < 1.0
    assert lqi.counters["nearest"] == 0  # the interpolation was used, not the nearest-point fallback
    dec = ScheduledDecoupler(head=dh).design()
    assert dec.design_at(r).spectral_radius() < 1.0


def test_lazy_grid_is_the_precomputed_grid(dh):
    """Designing grid points when first needed gives the controller of the whole grid precomputed."""
    grid = (0.0, 3.5)  # 16 points: small enough to precompute here
    lazy, full = ScheduledLQI(head=dh, grid_psi=grid).design(), ScheduledLQI(head=dh, grid_psi=grid).design()
    full.precompute()
    assert len(full._points) == 16 and len(lazy._points) == 0
    sc = Scenario.step_psi(before_psi=[1.0] * 4, after_psi=[1.5, 2.0, 1.5, 1.0], duration=0.3, seed=2)
    a, b = simulate(dh, lazy, sc), simulate(dh, full, sc)
    np.testing.assert_array_equal(a.u, b.u)
    assert len(lazy._points) == 16  # every corner of the two cells the run used, designed when needed


def test_lqi_switch_keeps_the_estimate_and_the_integral_command(dh):
    """Bumpless switching: at a set-point change the absolute state estimate and the integrators' command
    Kz z are carried over (the design and its operating point change)."""
    c = ScheduledLQI(head=dh).design()
    y0 = psi_to_kpa(np.full(4, 1.0))
    c.reset(y0=y0, u0=y0 / 10)
    r1, r2 = y0 + 0.3, psi_to_kpa(np.array([1.5, 1.0, 1.0, 1.0]))
    for _ in range(20):
        c.step(y0 + 0.1, r1)
    m = c._members[0]["ctrl"]
    x_abs, kz = m._xh + m.model.x_op, m.Kz @ m._z
    c._switch(m, c.design_at(r2), first=False)
    np.testing.assert_allclose(m._xh + m.model.x_op, x_abs, atol=1e-12)
    np.testing.assert_allclose(m.Kz @ m._z, kz, atol=1e-10)
    assert not np.allclose(m.model.y_op, psi_to_kpa(np.array([1.3] * 4)))


def test_decoupler_switch_at_steady_state_changes_no_command(dh):
    """The integrators' demand held: the new design's steady state replaces the old one, u stays M v."""
    c = ScheduledDecoupler(head=dh).design()
    y = psi_to_kpa(np.full(4, 1.0))
    c.reset(y0=y, u0=y / 10)
    for _ in range(30):
        u_before = c.step(y, y)
    m = c._members[0]["ctrl"]
    c._switch(m, c.design_at(psi_to_kpa(np.array([1.0, 3.5, 0.0, 0.0]))), first=False)
    u_after = m._X @ m.pre.Cx.T + m._integ @ m.pre.Dv.T  # the command with no error (e = 0)
    np.testing.assert_allclose(u_after, u_before, atol=1e-9)


# --- closed loop: the scheduled designs against their fixed ones (issue 12) -------------------------------
def _coupling_psi(res):
    return kpa_to_psi(float(np.nanmax(metrics.coupling_peak(res))))


@pytest.mark.parametrize("fixed, scheduled", [("lqi", "lqi_scheduled"), ("dynamic_ideal", "dynamic_ideal_scheduled")])
def test_scheduling_cuts_the_coupling_on_the_single_chamber_steps(fixed, scheduled, dh, default_plant):
    """The paper's protocol (neighbours at 3.5 psi): the fixed design, made at 1.5 psi where the walls are
    steep, disturbs the neighbours 4-16x the paper PI's; scheduled on the set point, at most half of it
    on chambers 2 and 4 (measured: 0.0085 vs 0.080 psi (LQI), 0.0078 vs 0.126 psi (decoupler) on chamber 2)."""
    entries = {e.name: e for e in suite(seed=0)}
    cf, cs = make(fixed, dh), make(scheduled, dh)
    for name in ("single_c2_1psi", "single_c4_1psi"):
        sc = entries[name].scenario
        a, b = _coupling_psi(simulate(default_plant, cf, sc)), _coupling_psi(simulate(default_plant, cs, sc))
        assert b < 0.5 * a, (name, a, b)
