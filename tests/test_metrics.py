"""Metrics on hand-built results with analytic answers."""

import numpy as np
import pytest

from mimo_cmp import metrics
from mimo_cmp.sim.result import SimResult
from mimo_cmp.units import psi_to_kpa

DT = 0.01
N = 500  # 5 s
T = np.arange(N) * DT
TAU = np.array([0.16, 0.24, 0.26, 0.30])  # s
R = np.array([5.0, 10.0, 15.0, 20.0])  # kPa


def make(y, r, p=None, u=None):
    """SimResult from signals; ``p`` defaults to ``y``, ``u`` to zeros."""
    y = np.asarray(y, dtype=float)
    r = np.broadcast_to(np.asarray(r, dtype=float), y.shape).copy()
    p = y.copy() if p is None else np.asarray(p, dtype=float)
    u = np.zeros_like(y) if u is None else np.asarray(u, dtype=float)
    return SimResult(t=T[: y.shape[0]].copy(), y=y, p=p, u=u, u_valve=u.copy(), r=r, meta={"dt": DT})


def first_order(r=R, tau=TAU, t=T, y0=0.0):
    return y0 + (r - y0) * (1.0 - np.exp(-t[:, None] / tau))


@pytest.fixture
def step_result():
    """First-order responses y = r (1 - exp(-t/T)) to a step at t = 0 from p0 = 0."""
    return make(first_order(), R)


@pytest.mark.parametrize("band_psi", [0.02, 0.05, 0.2], ids=["paper-0.02psi", "0.05psi", "0.2psi"])
def test_response_time_first_order(step_result, band_psi):
    b = psi_to_kpa(band_psi)
    expected = TAU * np.log(R / b)
    got = metrics.response_time(step_result, band_psi=band_psi)
    # sampling: the first sample inside the band is at most one sample after the crossing
    assert np.all(got >= expected - 1e-12) and np.all(got <= expected + DT), (got, expected)


def test_response_time_grows_with_set_pressure():
    # absolute band: same T, larger step -> longer response (paper Table 1's trend)
    res = make(first_order(r=np.array([3.0, 6.0, 12.0, 24.0]), tau=np.full(4, 0.3)), [3.0, 6.0, 12.0, 24.0])
    assert np.all(np.diff(metrics.response_time(res)) > 0)


def test_rise_time_first_order(step_result):
    got = metrics.rise_time(step_result)
    # two first crossings, each late by less than one sample
    np.testing.assert_allclose(got, TAU * np.log(9.0), rtol=0, atol=DT)


def test_response_time_measured_from_last_step():
    # step 0 -> 10 kPa at t = 0, then 10 -> 4 kPa at t = 2 s; default segment starts at 2 s
    t_step = 2.0
    k = int(round(t_step / DT))
    r = np.where(T[:, None] < t_step - 1e-9, 10.0, 4.0) * np.ones(4)
    y = first_order(r=np.full(4, 10.0), tau=TAU)
    y[k:] = first_order(r=np.full(4, 4.0), tau=TAU, t=T[k:] - t_step, y0=y[k - 1])
    res = make(y, r)
    b = psi_to_kpa(0.02)
    expected = TAU * np.log(np.abs(y[k - 1] - 4.0) / b)
    got = metrics.response_time(res)
    assert np.all(got >= expected - 1e-12) and np.all(got <= expected + DT), (got, expected)
    # rise time of the downward step, from 10 % to 90 % of the change
    np.testing.assert_allclose(metrics.rise_time(res), TAU * np.log(9.0), atol=DT)


def test_overshoot_known_peak():
    y = first_order()
    # zones 1, 2: at r from t = 1 s on, plus a triangular bump peaking exactly at a sample,
    # 25 % and 10 % of the step beyond r
    bump = np.interp(T, [1.0, 1.2, 1.4], [0.0, 1.0, 0.0])
    late = T >= 1.0
    for z, h in ((0, 0.25), (1, 0.10)):
        y[late, z] = R[z] * (1.0 + h * bump[late])
    res = make(y, R)
    got = metrics.overshoot(res)
    # zone 1 and 2: peak known exactly; zones 3, 4: monotone, no overshoot
    np.testing.assert_allclose(got, [25.0, 10.0, 0.0, 0.0], rtol=0, atol=1e-9)


def test_overshoot_of_downward_step_counts_undershoot():
    # 10 -> 2 kPa; the response dips to 1.2 kPa: 0.8 kPa beyond, 10 % of the 8 kPa step
    y = 2.0 + 8.0 * np.exp(-T / 0.05)  # settled (1e-13) long before the dip
    y = y - 0.8 * np.interp(T, [1.0, 1.5, 2.0], [0.0, 1.0, 0.0])
    y = np.tile(y[:, None], (1, 4))
    r = np.full((N, 4), 2.0)
    res = make(y, r, p=np.vstack([np.full((1, 4), 10.0), y[1:]]))
    np.testing.assert_allclose(metrics.overshoot(res), 10.0, atol=1e-9)


def test_steady_state_error_of_constant_offset():
    offset = np.array([0.3, -0.2, 0.0, 0.05])
    # a zero-mean ripple with an integer number of periods in the 1 s window: it must average out
    ripple = 0.5 * np.sin(2 * np.pi * T / 0.2)[:, None]
    y = R + offset + ripple
    res = make(y, R)
    np.testing.assert_allclose(metrics.steady_state_error(res, window=1.0), np.abs(offset), rtol=0, atol=1e-12)


def test_coupling_peak_of_unstepped_zones():
    y = np.tile(R, (N, 1)).astype(float)
    r = np.tile(R, (N, 1)).astype(float)
    p0 = R.copy()
    p0[0] = 0.0  # only zone 1 is stepped (from 0 to 5 kPa at t = 0)
    y[:, 0] = first_order()[:, 0]
    gauss = np.exp(-(((T - 0.5) / 0.05) ** 2))  # peak 1 exactly at the sample t = 0.5 s
    y[:, 1] += 0.7 * gauss
    y[:, 2] -= 0.4 * gauss  # a dip counts by its size
    p = y.copy()
    p[0] = p0
    res = make(y, r, p=p)
    got = metrics.coupling_peak(res)
    assert np.isnan(got[0])
    np.testing.assert_allclose(got[1:], [0.7, 0.4, 0.0], rtol=0, atol=1e-12)


def test_iae_and_ise_of_constant_error():
    err = np.array([0.5, -0.25, 0.0, 2.0])
    res = make(np.tile(R - err, (N, 1)), R, p=np.tile(R - err, (N, 1)))
    duration = N * DT
    np.testing.assert_allclose(metrics.iae(res), np.abs(err) * duration, rtol=1e-12)
    np.testing.assert_allclose(metrics.ise(res), err**2 * duration, rtol=1e-12)


def test_control_effort_of_staircase(step_result):
    u = np.zeros((N, 4))
    u[100:] += 1.0
    u[200:] += 1.0
    u[300:] -= 0.5  # travel 1 + 1 + 0.5 = 2.5 V
    u[:, 1] *= 2.0
    u[:, 2] = 3.0  # constant: no travel
    res = make(step_result.y, R, u=u)
    np.testing.assert_allclose(metrics.control_effort(res), [2.5, 5.0, 0.0, 2.5], rtol=1e-12)


def test_zone_that_never_settles_is_inf(step_result):
    y = step_result.y.copy()
    y[:, 2] = 0.5 * R[2]  # stuck half way
    y[-1, 3] = R[3] + 1.0  # leaves the band at the last sample
    res = make(y, R)
    got = metrics.response_time(res)
    assert np.isinf(got[2]) and np.isinf(got[3])
    assert np.all(np.isfinite(got[:2]))


def test_unstepped_zone_gets_zero_response_time_and_nan_rise():
    y = np.tile(R, (N, 1)).astype(float)
    res = make(y, R)  # p0 == r: nothing was stepped
    np.testing.assert_array_equal(metrics.response_time(res), 0.0)
    assert np.all(np.isnan(metrics.rise_time(res)))
    assert np.all(np.isnan(metrics.overshoot(res)))


def test_batch_equals_per_run():
    runs = [
        first_order(tau=TAU),
        first_order(tau=TAU[::-1]),
        first_order(tau=TAU) + 0.05 * np.sin(T / 0.07)[:, None],
    ]
    runs[2][:, 1] = 0.3 * R[1]  # one run with a zone that never settles
    singles = [make(y, R) for y in runs]
    batch = make(np.stack(runs, axis=1), R)
    assert batch.y.shape == (N, 3, 4)
    u = np.stack([np.cumsum(np.full((N, 4), 0.01 * (b + 1)), axis=0) for b in range(3)], axis=1)
    batch = make(batch.y, R, u=u)
    singles = [make(y, R, u=u[:, b]) for b, y in enumerate(runs)]
    for name, fn in [
        ("response_time", metrics.response_time),
        ("rise_time", metrics.rise_time),
        ("overshoot", metrics.overshoot),
        ("steady_state_error", metrics.steady_state_error),
        ("coupling_peak", metrics.coupling_peak),
        ("iae", metrics.iae),
        ("ise", metrics.ise),
        ("control_effort", metrics.control_effort),
    ]:
        got = fn(batch)
        assert got.shape == (3, 4), name
        for b, s in enumerate(singles):
            # the same reductions over the same numbers: equal (nan == nan, inf == inf)
            np.testing.assert_allclose(got[b], fn(s), rtol=1e-14, atol=0, err_msg=name)
    # the batch really differs between runs (otherwise the check above is weak)
    rt = metrics.response_time(batch)
    assert not np.allclose(rt[0], rt[1]) and np.isinf(rt[2, 1])


def test_segment_too_short_raises(step_result):
    with pytest.raises(ValueError, match="fewer than 2 samples"):
        metrics.iae(step_result, t0=T[-1], t1=T[-1] + DT)
