"""Run-to-run control: the EWMA closed forms, double EWMA, the Kalman filter, the pad-life acceptance."""

import math

import numpy as np
import pytest

from mimo_cmp.wafer import r2r
from mimo_cmp.wafer.cascade import long_polish

B = 2.0  # model gain of the scalar loop
T = 10.0


def _ewma_error(lam, xi, n, delay=0, alpha=None):
    alpha = np.ones(n) if alpha is None else alpha
    return r2r.simulate_scalar(r2r.EWMA([[B]], lam=lam), alpha, xi * B, T, delay=delay) - T


@pytest.mark.parametrize("lam, xi", [(1.0, 1.98), (0.5, 3.96), (0.5, 0.04), (0.2, 0.1)],
                         ids=["lam-xi-1.98", "lam0.5-xi-1.98", "lam-xi-0.02", "lam-xi-0.02b"])
def test_ewma_is_stable_just_inside_0_lam_xi_2(lam, xi):
    e = _ewma_error(lam, xi, 4000)
    rho = r2r.ewma_spectral_radius(lam, xi)
    assert rho == pytest.approx(abs(1 - lam * xi), abs=1e-12) and rho < 1
    assert abs(e[0]) > 1 and abs(e[-1]) < 1e-6 * abs(e[0])  # the initial error decays


@pytest.mark.parametrize("lam, xi", [(1.0, 2.02), (0.5, 4.04), (0.5, -0.04), (1.0, -0.02)],
                         ids=["lam-xi-2.02", "lam0.5-xi-2.02", "lam-xi--0.02", "lam1-xi--0.02"])
def test_ewma_is_unstable_just_outside(lam, xi):
    e = _ewma_error(lam, xi, 4000)
    rho = r2r.ewma_spectral_radius(lam, xi)
    assert rho == pytest.approx(abs(1 - lam * xi), abs=1e-12) and rho > 1
    assert abs(e[-1]) > 1e6 * abs(e[0])  # grows without bound


@pytest.mark.parametrize("lam, xi", [(0.3, 0.8), (0.3, 3.0), (0.9, 1.2), (0.6, 2.5), (0.5, 3.5), (1.0, 1.9)])
def test_delayed_ewma_stability_follows_its_characteristic_polynomial(lam, xi):
    rho = r2r.ewma_spectral_radius(lam, xi, delay=1)
    e = _ewma_error(lam, xi, 3000, delay=1)
    if rho < 0.999:
        assert abs(e[-1]) < 1e-6
    else:
        assert rho > 1.001 and abs(e[-1]) > 1e3
    # with a delay the stability region shrinks: lam xi < 2 is not enough, |lam (xi - 1)| < 1 is needed too
    assert r2r.ewma_spectral_radius(0.5, 3.5, delay=0) < 1 < r2r.ewma_spectral_radius(0.5, 3.5, delay=1)


@pytest.mark.parametrize("lam, xi, delay", [(0.3, 1.0, 0), (0.3, 0.8, 0), (0.5, 1.25, 0), (0.3, 0.8, 1),
                                            (0.5, 1.3, 2), (1.0, 1.0, 1)])
def test_ewma_offset_under_a_linear_drift_matches_its_closed_form(lam, xi, delay):
    n, drift = 3000, 0.01
    alpha = 1.0 + drift * np.arange(n)
    e = _ewma_error(lam, xi, n, delay, alpha)
    expected = r2r.ewma_drift_offset(lam, xi, drift, delay)
    assert expected == pytest.approx(drift * (delay + 1 / lam) / xi, rel=1e-15)
    np.testing.assert_allclose(e[-500:], expected, rtol=1e-9)


@pytest.mark.parametrize("xi, delay", [(1.0, 0), (0.8, 1), (1.25, 2)])
def test_double_ewma_leaves_no_offset_under_a_linear_drift(xi, delay):
    n, drift = 3000, 0.01
    alpha = 1.0 + drift * np.arange(n)
    ctrl = r2r.DoubleEWMA([[B]], w1=0.4, w2=0.15)
    e = r2r.simulate_scalar(ctrl, alpha, xi * B, T, delay=delay) - T
    assert np.max(np.abs(e[-500:])) < 1e-9
    # with noise: zero within the noise, where the EWMA's offset stands out
    sigma, tail = 0.05, 1000
    means_d, means_e = [], []
    for seed in range(12):
        noise = sigma * np.random.default_rng(seed).standard_normal(n)
        means_d.append(np.mean(r2r.simulate_scalar(ctrl, alpha, xi * B, T, delay=delay, noise=noise)[-tail:] - T))
        means_e.append(np.mean(r2r.simulate_scalar(r2r.EWMA([[B]], lam=0.3), alpha, xi * B, T, delay=delay,
                                                   noise=noise)[-tail:] - T))
    se = np.std(means_d, ddof=1) / np.sqrt(len(means_d))
    assert abs(np.mean(means_d)) < 4 * se + 1e-12
    offset = r2r.ewma_drift_offset(0.3, xi, drift, delay)
    assert np.mean(means_e) == pytest.approx(offset, rel=0.05)
    assert abs(np.mean(means_e)) > 10 * se


@pytest.mark.parametrize("bad", [0.0, -0.1, 1.5, math.nan, math.inf], ids=["0", "neg", "1.5", "nan", "inf"])
def test_a_weight_outside_0_1_is_refused(bad):
    with pytest.raises(ValueError, match="lam"):
        r2r.EWMA([[B]], lam=bad)
    with pytest.raises(ValueError, match="w1"):
        r2r.DoubleEWMA([[B]], w1=bad)
    with pytest.raises(ValueError, match="w2"):
        r2r.DoubleEWMA([[B]], w2=bad)
    with pytest.raises(ValueError, match="lam"):
        r2r.AgeBasedDoubleEWMA([[B]], lam=bad)
    with pytest.raises(ValueError, match="lam"):
        r2r.ewma_spectral_radius(bad, 1.0)
    with pytest.raises(TypeError, match="lam"):
        r2r.EWMA([[B]], lam="0.3")
    with pytest.raises(TypeError, match="lam"):
        r2r.EWMA([[B]], lam=True)
    r2r.EWMA([[B]], lam=1.0)  # the closed end is allowed


def test_age_based_double_ewma_predicts_across_a_conditioning():
    """A sawtooth offset in pad age: the age-based variant is exact once it has seen a cycle."""
    n, cycle = 300, 50
    age = np.arange(n) % cycle
    alpha = 1.0 - 0.02 * age  # falls with age, recovers at every conditioning
    ctrl = r2r.AgeBasedDoubleEWMA([[B]], lam=0.1)
    errs = r2r.simulate_scalar(ctrl, alpha, B, T, delay=1, age=age) - T
    assert np.max(np.abs(errs[120:])) < 1e-4  # including the wafers right after each conditioning
    plain = r2r.DoubleEWMA([[B]], w1=0.4, w2=0.15)
    e_plain = r2r.simulate_scalar(plain, alpha, B, T, delay=1) - T
    assert np.max(np.abs(e_plain[120:])) > 0.5  # the plain one is surprised by every conditioning


def test_kalman_learns_constant_zone_gains():
    proc = r2r.WaferProcess(pad=r2r.PadWear(wear_per_wafer=0.0, glaze_floor=1.0, rate_noise=0.0))
    A = proc.rate_map
    true = np.array([0.9, 1.05, 1.0, 0.93])
    kf = r2r.KalmanGains(A, q_level=1e-4, q_slope=0.0, p0_slope=0.0, rate_noise=0.0, r_site_nm=1.5)
    rng = np.random.default_rng(0)
    for k in range(40):
        dose = rng.uniform(500, 700, 4)
        y = A @ (true * dose) + 1.5 * rng.standard_normal(A.shape[0])
        kf.update(k, 0, dose, y)
    np.testing.assert_allclose(kf.gains(40, 0), true, atol=5e-3)
    np.testing.assert_allclose(kf.P, kf.P.T, atol=1e-15)
    assert np.all(np.linalg.eigvalsh(kf.P) > -1e-12)
    with pytest.raises(ValueError, match="wafer order"):
        kf.update(10, 0, dose, y)


def test_pad_wear_and_conditioning():
    pad = r2r.PadWear()
    tr = pad.trajectory(160, np.linspace(0, 0.98, 5))
    assert list(np.flatnonzero(tr["conditioned"])) == [50, 100, 150]
    assert tr["age"][49] == 49 and tr["age"][50] == 0 and tr["age"][0] == 0
    g = tr["glaze"]
    assert g[0] == 1.0 and np.all(np.diff(g[:50]) < 0) and g[50] == pytest.approx(1.0)  # full recovery
    m = tr["multiplier"]
    assert m[140, -1] < m[140, 0]  # the edge wears faster
    assert m[51, 2] > m[49, 2]  # conditioning recovers the rate
    with pytest.raises(ValueError, match="wears the pad out"):
        r2r.PadWear(wear_per_wafer=0.01).trajectory(200, [0.5])


def test_a_realisation_is_seeded_and_the_metrology_delay_is_respected():
    proc = r2r.WaferProcess(delay=2)
    a, b, c = proc.realise(30, 5), proc.realise(30, 5), proc.realise(30, 6)
    np.testing.assert_array_equal(a.incoming_measured, b.incoming_measured)
    np.testing.assert_array_equal(a.rate_noise, b.rate_noise)
    assert not np.array_equal(a.incoming, c.incoming)

    class Spy(r2r.EWMA):
        def reset(self):
            super().reset()
            self.log = []

        def model(self, wafer, age):
            self.log.append(("plan", wafer))
            return super().model(wafer, age)

        def update(self, wafer, age, dose, removal):
            self.log.append(("meas", wafer))
            super().update(wafer, age, dose, removal)

    spy = Spy(proc.rate_map)
    r2r.run_pad_life(proc, a, spy, effective_time_s=60.5)
    seen = set()
    for kind, k in spy.log:
        if kind == "meas":
            seen.add(k)
        else:
            assert all(j <= k - 1 - proc.delay for j in seen), (k, sorted(seen))
    assert max(seen) == 30 - 1 - proc.delay - 1


@pytest.fixture(scope="module")
def pad_lives():
    proc = r2r.WaferProcess()
    t_eff = float(long_polish().recipe(np.zeros(4)).dose_weights()[0])
    out = []
    for seed in (11, 12, 13):
        real = proc.realise(300, seed)
        out.append({n: r2r.run_pad_life(proc, real, c, effective_time_s=t_eff).summary(25)
                    for n, c in r2r.default_controllers(proc.rate_map, proc).items()})
    return out


def test_pad_life_acceptance(pad_lives):
    for s in pad_lives:
        for name in ("dewma", "kalman"):
            assert abs(s[name]["mean_error_pct"]) <= 2.0, (name, s[name])
            assert s[name]["mean_abs_error_pct"] <= 2.0, (name, s[name])
        for name in ("ewma", "dewma", "dewma_age", "kalman"):
            assert s[name]["mean_abs_error_pct"] < s["none"]["mean_abs_error_pct"], name
            assert s[name]["mean_wiwnu_pct"] < s["none"]["mean_wiwnu_pct"], name
        assert abs(s["none"]["mean_error_pct"]) > 5.0  # the drift is real: no control loses it
        assert s["none"]["n_wafers"] == 275
