"""Metrology grids, noise and WIWNU."""

import numpy as np
import pytest

from mimo_cmp.wafer.metrology import MetrologyGrid, wiwnu


def test_equal_area_grid_averages_over_area():
    g = MetrologyGrid.equal_area()
    assert g.n == 49 and g.radii_mm[0] == 0.0 and g.radii_mm[-1] == pytest.approx(147.0)
    assert g.weights.sum() == pytest.approx(1.0, abs=1e-15)
    # the trapezoid rule in r^2 is exact for any profile linear in r^2: area mean of r^2 is R_m^2 / 2
    assert g.mean(g.radii_mm**2) == pytest.approx(147.0**2 / 2, rel=1e-12)
    assert np.sum(g.radii_mm > 143.43) == 3  # three sites in the edge zone


def test_polar49_sees_four_radii():
    g = MetrologyGrid.polar49()
    assert g.n == 49 and sorted(set(np.round(g.radii_mm, 9))) == [0.0, 49.0, 98.0, 147.0]
    np.testing.assert_allclose(g.weights, 1 / 49)


def test_wiwnu_definition():
    assert wiwnu([5.0, 5.0, 5.0]) == 0.0
    v = np.array([90.0, 110.0])
    assert wiwnu(v) == pytest.approx(10.0, rel=1e-14)  # population std 10 over mean 100
    assert wiwnu(v, [3.0, 1.0]) == pytest.approx(100 * np.sqrt(0.75 * 25 + 0.25 * 225) / 95, rel=1e-14)
    np.testing.assert_allclose(wiwnu(np.stack([v, v + 100])), [10.0, 5.0], rtol=1e-14)
    with pytest.raises(ValueError, match="positive mean"):
        wiwnu([-1.0, 0.5])


def test_profiles_are_checked_and_the_noise_is_seeded():
    g = MetrologyGrid.equal_area(noise_nm=2.0)
    with pytest.raises(ValueError, match="49 values"):
        g.wiwnu(np.ones(48))
    with pytest.raises(ValueError, match="thickness_nm"):
        g.check_profile("thickness_nm", -np.ones(49), nonnegative=True)
    t = np.full((2000, 49), 1000.0)
    a = g.measure(t, np.random.default_rng(3))
    b = g.measure(t, np.random.default_rng(3))
    np.testing.assert_array_equal(a, b)
    assert np.std(a - t) == pytest.approx(2.0, rel=0.02)
    with pytest.raises(ValueError, match="radii_mm"):
        MetrologyGrid([0.0, 149.0], None)  # inside the edge exclusion
