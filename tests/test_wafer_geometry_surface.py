"""Zone geometry fitted to the chamber volumes, and the surface-pressure model (closed-form checks)."""

import numpy as np
import pytest

from mimo_cmp.plants.params import Plant
from mimo_cmp.units import psi_to_kpa
from mimo_cmp.wafer.geometry import ZoneGeometry
from mimo_cmp.wafer.metrology import MetrologyGrid
from mimo_cmp.wafer.surface import SurfaceModel, plate_length_mm, plate_step


def test_default_geometry_areas_are_proportional_to_the_chamber_volumes():
    g = ZoneGeometry.default()
    v = Plant.default().head.volume
    np.testing.assert_allclose(g.areas_mm2 / g.areas_mm2.sum(), v / v.sum(), rtol=1e-12)
    assert g.areas_mm2.sum() == pytest.approx(np.pi * 150.0**2, rel=1e-12)
    # one depth for all chambers: V_i = depth * A_i
    np.testing.assert_allclose(1000.0 * v / g.areas_mm2, g.depth_mm, rtol=1e-12)
    np.testing.assert_allclose(g.boundaries_mm, 150.0 * np.sqrt(np.cumsum(v)[:-1] / v.sum()), rtol=1e-12)
    assert g.widths_mm[3] == pytest.approx(150.0 - 150.0 * np.sqrt(160 / 175), rel=1e-12)  # the narrow edge ring
    assert list(g.zone_of([0.0, 94.0, 95.0, 130.0, 149.9])) == [0, 0, 1, 2, 3]


@pytest.mark.parametrize("bounds, match", [
    ([100.0, 90.0, 140.0], "increase strictly"),
    ([0.0, 90.0, 140.0], "increase strictly"),
    ([90.0, 120.0, 148.0], "edge exclusion"),
    ([90.0, 120.0, 160.0], "edge exclusion"),
], ids=["not-increasing", "zero", "edge-zone-in-exclusion", "outside-the-wafer"])
def test_a_geometry_that_does_not_fit_the_head_is_refused(bounds, match):
    with pytest.raises(ValueError, match=match) as exc:
        ZoneGeometry(bounds)
    assert "boundaries_mm" in str(exc.value)


def test_volumes_at_a_depth_that_does_not_fit_are_refused():
    with pytest.raises(ValueError, match="does not fit the head") as exc:
        ZoneGeometry.from_volumes([70, 50, 40, 15], depth_mm=1.0)  # 175 cm^3 at 1 mm: 2.5x the wafer
    assert "depth_mm" in str(exc.value) and "2.476" in str(exc.value)
    ZoneGeometry.from_volumes([70, 50, 40, 15], depth_mm=2.4757)  # the depth that fits
    with pytest.raises(ValueError, match="volumes_cm3"):
        ZoneGeometry.from_volumes([70, -50, 40, 15])
    with pytest.raises(ValueError, match="volumes_cm3"):
        ZoneGeometry.from_volumes([70, 50, 40])


def test_plate_length_is_the_fourth_root_of_bending_over_foundation_stiffness():
    e, nu, t, k = 150e9, 0.22, 775e-6, 7e6 / 1.27e-3
    expected = (e * t**3 / (12 * (1 - nu**2)) / k) ** 0.25 * 1e3
    assert plate_length_mm() == pytest.approx(expected, rel=1e-12)
    assert 5.0 < plate_length_mm() < 6.5  # "a few millimetres"


def test_plate_step_closed_form():
    length = 5.0
    b = 1.0 / (np.sqrt(2.0) * length)
    assert plate_step(0.0, length) == pytest.approx(0.5, abs=1e-15)
    assert plate_step(np.inf, length) == 1.0 and plate_step(-np.inf, length) == 0.0
    x = np.linspace(-200, 200, 400001)
    s = plate_step(x, length)
    # its derivative is Hetenyi's line-load response, whose integral is 1
    k = (b / 2) * np.exp(-b * np.abs(x)) * (np.cos(b * x) + np.sin(b * np.abs(x)))
    np.testing.assert_allclose(np.gradient(s, x), k, atol=1e-8)
    assert np.trapezoid(k, x) == pytest.approx(1.0, abs=1e-9)
    # the plate's own overshoot: 1 + exp(-3 pi / 4) / (2 sqrt 2) at b x = 3 pi / 4
    assert s.max() == pytest.approx(1.0 + np.exp(-0.75 * np.pi) / (2 * np.sqrt(2)), abs=1e-9)
    assert x[np.argmax(s)] == pytest.approx(0.75 * np.pi / b, abs=1e-3)


def test_equal_zones_without_edge_or_transition_terms_give_a_uniform_surface_pressure():
    s = SurfaceModel(wall_gap_mm=0.0, edge_gain=0.0)
    r = np.linspace(0.0, 150.0, 3001)
    p = psi_to_kpa(1.0)
    np.testing.assert_allclose(s.pressure(np.full(4, p), r), p, rtol=1e-12)
    np.testing.assert_allclose(s.influence(r).sum(axis=1), 1.0, rtol=0, atol=1e-12)


def test_the_edge_term_stays_at_the_edge_and_the_gaps_at_the_transitions():
    p = np.full(4, psi_to_kpa(1.0))
    r = np.linspace(0.0, 150.0, 3001)
    edge_only = SurfaceModel(wall_gap_mm=0.0)
    inner = r < 150.0 - 10 * edge_only.edge_decay_mm
    np.testing.assert_allclose(edge_only.pressure(p, r)[inner], p[0], rtol=1e-5)
    assert edge_only.pressure(p, [150.0])[0] / p[0] - 1 == pytest.approx(
        edge_only.edge_gain * (1 - edge_only.ring_relief * edge_only.ring_ratio), rel=1e-12)
    # a ring pressed harder than the relief makes the edge slow
    assert SurfaceModel(ring_ratio=2.0).pressure(p, [150.0])[0] < p[0]
    gaps_only = SurfaceModel(edge_gain=0.0)
    dev = np.abs(gaps_only.pressure(p, r) / p[0] - 1)
    near = np.min(np.abs(r[:, None] - gaps_only.geometry.boundaries_mm[None, :]), axis=1)
    assert dev[near > 8 * gaps_only.transition_mm].max() < 1e-3 < dev[near < 1.0].max()


def test_fig13_case_is_nearly_uniform_except_at_transitions_and_edge():
    s = SurfaceModel()
    p = np.full(4, psi_to_kpa(1.0))
    grid = MetrologyGrid.equal_area()
    assert grid.wiwnu(s.pressure(p, grid.radii_mm)) < 1.5  # "more uniform"
    r = np.linspace(0, 147.0, 2941)
    dev = np.abs(s.pressure(p, r) / p[0] - 1)
    assert dev[r < 50].max() < 1e-3  # deep inside zone 1
    assert r[np.argmax(dev)] > 85.0  # the largest deviation is at a transition or the edge


def test_surface_map_is_linear_and_checks_its_inputs():
    s = SurfaceModel()
    r = np.linspace(0, 150, 11)
    a, b = np.array([10.0, 9.0, 8.0, 7.0]), np.array([1.0, -2.0, 3.0, 0.5])
    np.testing.assert_allclose(s.pressure(a + 2 * b, r), s.pressure(a, r) + 2 * s.pressure(b, r), rtol=1e-12)
    np.testing.assert_allclose(s.pressure(np.stack([a, b]), r), np.stack([s.pressure(a, r), s.pressure(b, r)]))
    with pytest.raises(ValueError, match="p_kpa"):
        s.pressure([1.0, 2.0, 3.0], r)
    with pytest.raises(ValueError, match="r_mm"):
        s.pressure(a, [0.0, 151.0])
    with pytest.raises(ValueError, match="wall_gap_mm"):
        SurfaceModel(wall_gap_mm=4.0)  # half the 6.6 mm edge zone
    x, y, m = s.pressure_map(a, n=21)
    assert m.shape == (21, 21) and np.isnan(m[0, 0]) and np.isfinite(m[10, 10])
