"""Preston removal: kinematics (closed forms), the rate map, and the dose of a simulated run."""

import numpy as np
import pytest

from mimo_cmp.sim import SimResult
from mimo_cmp.wafer.removal import Kinematics, PrestonModel, mean_relative_speed, pressure_dose, relative_speed


@pytest.mark.parametrize("w", [1.0, 9.7389, 20.0], ids=["slow", "93rpm", "fast"])
def test_equal_head_and_platen_speeds_give_a_uniform_relative_speed(w):
    r = np.linspace(0.0, 150.0, 301)[:, None]
    th = np.linspace(0.0, 2 * np.pi, 73)[None, :]
    v = relative_speed(r, th, head_rad_s=w, platen_rad_s=w, offset_mm=180.0)
    np.testing.assert_allclose(v, w * 180.0, rtol=1e-12, atol=0)
    np.testing.assert_allclose(mean_relative_speed(r[:, 0], head_rad_s=w, platen_rad_s=w, offset_mm=180.0),
                               w * 180.0, rtol=1e-12)


def test_the_rotation_average_matches_quadrature():
    k = Kinematics()
    r = np.linspace(0.0, 150.0, 16)
    th = np.linspace(0.0, 2 * np.pi, 20001)[:-1]
    numeric = k.speed(r[:, None], th[None, :]).mean(axis=1)  # periodic: the rectangle rule is spectral
    np.testing.assert_allclose(k.mean_speed(r), numeric, rtol=1e-12)
    assert k.mean_speed([0.0])[0] == pytest.approx(k.platen_rad_s * k.offset_mm, rel=1e-14)
    # head slower than the platen: the edge moves faster over the pad than the centre
    assert np.all(np.diff(k.mean_speed(r)) > 0)
    # a point at the head's own centre when the head is stopped: the wafer crosses the platen centre
    v = mean_relative_speed([180.0], head_rad_s=0.0, platen_rad_s=1.0, offset_mm=180.0)[0]
    assert v == pytest.approx(4 * 180.0 / np.pi, rel=1e-12)  # (2/pi) 2a E(1), E(1) = 1


def test_preston_removal_is_rate_times_dose():
    m = PrestonModel()
    r = np.linspace(0, 147, 9)
    dose = np.array([620.0, 600.0, 610.0, 590.0])
    rate = m.rate_matrix(r)
    np.testing.assert_allclose(m.removal(dose, r), rate @ dose)
    np.testing.assert_allclose(rate, m.preston * m.kinematics.mean_speed(r)[:, None] * m.surface.matrix(r), rtol=1e-14)
    double = PrestonModel(preston=2 * m.preston)
    np.testing.assert_allclose(double.removal(dose, r), 2 * m.removal(dose, r), rtol=1e-14)
    # about 500 nm/min at 1.5 psi in the middle of the wafer (the documented assumption)
    assert m.removal(np.full(4, 10.342 * 60.0), [30.0])[0] == pytest.approx(500.0, rel=0.01)
    with pytest.raises(ValueError, match="dose_kpa_s"):
        m.removal([1.0, 2.0], r)
    with pytest.raises(ValueError, match="preston"):
        PrestonModel(preston=-1.0)


def _result(p, dt=0.01):
    n = p.shape[0]
    z = np.zeros_like(p)
    return SimResult(t=np.arange(n) * dt, y=p, p=p, u=z, u_valve=z, r=p)


def test_pressure_dose_is_the_rectangle_sum_of_the_true_pressures():
    rng = np.random.default_rng(0)
    p = rng.uniform(0, 15, (500, 4))
    res = _result(p)
    np.testing.assert_allclose(pressure_dose(res), 0.01 * p.sum(axis=0), rtol=1e-14)
    np.testing.assert_allclose(pressure_dose(res, t0=1.0, t1=2.0), 0.01 * p[100:200].sum(axis=0), rtol=1e-14)
    batch = _result(rng.uniform(0, 15, (300, 3, 4)))
    assert pressure_dose(batch).shape == (3, 4)
    const = _result(np.full((1000, 4), 10.0))
    np.testing.assert_allclose(pressure_dose(const), 100.0, rtol=1e-12)  # 10 kPa for 10 s
    with pytest.raises(ValueError, match="t1"):
        pressure_dose(res, t0=2.0, t1=1.0)
    with pytest.raises(ValueError, match="signal"):
        pressure_dose(res, signal="psi")
