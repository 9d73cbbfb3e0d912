"""First-order step identification: synthetic data with known answers, refusals, the paper's protocol."""

import numpy as np
import pytest

from mimo_cmp import paper
from mimo_cmp.identification.protocol import identify
from mimo_cmp.identification.step import least_squares, paper_method

K_TRUE = 10.0  # kPa/V
U0 = 1.5  # V
DT = 0.01
T_STEP = 0.5
Y0 = 2.0  # kPa: a baseline, so the methods must subtract it
t = np.arange(0.0, 6.0, DT)

METHODS = {"paper": paper_method, "lsq": least_squares}


def response(T, *, theta=0.0, std=0.0, seed=0, t_step=T_STEP):
    tau = np.maximum(t - t_step - theta, 0.0)
    y = Y0 + K_TRUE * U0 * (1.0 - np.exp(-tau / T))
    if std:
        y = y + std * np.random.default_rng(seed).standard_normal(t.size)
    return y


@pytest.mark.parametrize("method", list(METHODS), ids=list(METHODS))
@pytest.mark.parametrize("T", [0.16, 0.3], ids=["T0.16", "T0.30"])
def test_noiseless_recovers_T_and_K(method, T):
    fit = METHODS[method](t, response(T), U0, t_step=T_STEP)
    # 1 %: only the linear interpolation of crossings between samples (paper method) errs
    assert fit.T == pytest.approx(T, rel=0.01)
    assert fit.K == pytest.approx(K_TRUE, rel=0.01)
    assert fit.r2 > 0.999


@pytest.mark.parametrize("method", list(METHODS), ids=list(METHODS))
@pytest.mark.parametrize("T", [0.16, 0.3], ids=["T0.16", "T0.30"])
def test_step_at_first_sample(method, T):
    # no data before the step: the baseline is the first sample
    fit = METHODS[method](t, response(T, t_step=0.0), U0, t_step=0.0)
    assert fit.T == pytest.approx(T, rel=0.01)
    assert fit.K == pytest.approx(K_TRUE, rel=0.01)


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("std", [0.014, 0.1], ids=["noise-0.014kPa", "noise-0.1kPa"])
@pytest.mark.parametrize("method", list(METHODS), ids=list(METHODS))
@pytest.mark.parametrize("T", [0.16, 0.3], ids=["T0.16", "T0.30"])
def test_noisy_recovers_T_and_K(method, T, std, seed):
    # 0.014 kPa is the default sensor noise; 0.1 kPa is 7x worse
    fit = METHODS[method](t, response(T, std=std, seed=seed), U0, t_step=T_STEP)
    # 5 %: measured errors below 1.6 % (paper method, 0.1 kPa) over seeds 0-4
    assert fit.T == pytest.approx(T, rel=0.05)
    assert fit.K == pytest.approx(K_TRUE, rel=0.05)


@pytest.mark.parametrize("std", [0.0, 0.014, 0.1], ids=["noiseless", "noise-0.014kPa", "noise-0.1kPa"])
@pytest.mark.parametrize("T", [0.16, 0.3], ids=["T0.16", "T0.30"])
def test_dead_time_is_recovered(T, std):
    y = response(T, theta=0.05, std=std)
    fit = least_squares(t, y, U0, t_step=T_STEP, dead_time=True)
    # 0.01 s = one sample
    assert fit.theta == pytest.approx(0.05, abs=0.01)
    assert fit.T == pytest.approx(T, rel=0.05)
    assert "theta" in fit.details["ci"]


def test_dead_time_matters():
    # guards the test above: without a dead time in the model the fit is visibly worse
    y = response(0.16, theta=0.05)
    with_dt = least_squares(t, y, U0, t_step=T_STEP, dead_time=True)
    without = least_squares(t, y, U0, t_step=T_STEP)
    assert without.theta == 0.0
    assert with_dt.r2 > without.r2


@pytest.mark.parametrize("T", [0.16, 0.3], ids=["T0.16", "T0.30"])
def test_confidence_interval_contains_truth_single_seed(T):
    fit = least_squares(t, response(T, std=0.1, seed=1), U0, t_step=T_STEP)
    lo, hi = fit.details["ci"]["T"]
    assert lo < T < hi
    assert hi - lo < 0.05 * T  # and is informative, not arbitrarily wide


def _coverage(param, t_step, n=100, std=0.1, T=0.3):
    truth = {"K": K_TRUE, "T": T}[param]
    hit = 0
    for seed in range(n):
        fit = least_squares(t, response(T, std=std, seed=seed, t_step=t_step), U0, t_step=t_step, confidence=0.95)
        lo, hi = fit.details["ci"][param]
        hit += lo <= truth <= hi
    return hit / n


@pytest.mark.parametrize(
    "param, t_step",
    [
        pytest.param("T", T_STEP, id="T-baseline-0.5s"),
        pytest.param("K", T_STEP, id="K-baseline-0.5s"),
        pytest.param("T", 0.0, id="T-no-baseline"),
        pytest.param("K", 0.0, id="K-no-baseline"),
    ],
)
def test_confidence_interval_coverage(param, t_step):
    # a 95 % interval must contain the truth in ~95 of 100 noisy runs; at least 88 (3 binomial
    # standard deviations below 95) to keep the fixed-seed check far from a chance failure
    assert _coverage(param, t_step) >= 0.88




@pytest.mark.parametrize("method", list(METHODS), ids=list(METHODS))
@pytest.mark.parametrize(
    "make, kwargs, match",
    [
        (lambda: (t, np.where(t > 3.0, np.nan, response(0.3))), {}, "NaN"),
        (lambda: (t, np.full(t.size, Y0)), {}, "no step"),
        (lambda: (t, Y0 + 0.014 * np.random.default_rng(0).standard_normal(t.size)), {}, "no step"),
        (lambda: (t[:10], response(0.3)[:10]), {"t_step": 0.0}, "too few samples"),
        (lambda: (t, Y0 + 3.0 * np.maximum(t - T_STEP, 0.0)), {}, "not settled"),
        (lambda: (t, response(3.0)), {}, "not settled"),
        (lambda: (t, response(0.3)), {"t_step": 10.0}, "outside the data"),
        (lambda: (t, response(0.3)), {"t_step": -1.0}, "outside the data"),
        (lambda: (t, response(0.3)), {"u0": 0.0}, "u0"),
    ],
    ids=["nan", "flat", "flat-noisy", "10-samples", "ramp", "too-slow", "t_step-after", "t_step-before", "u0-zero"],
)
def test_refuses_bad_data(method, make, kwargs, match):
    tt, yy = make()
    kw = {"t_step": T_STEP, "u0": U0, **kwargs}
    u0 = kw.pop("u0")
    with pytest.raises(ValueError, match=match):
        METHODS[method](tt, yy, u0, **kw)


def test_refuses_saturated_response():
    y = np.minimum(response(0.3), 10.0)  # clipped at the top of a 0..10 kPa sensor
    with pytest.raises(ValueError, match="saturated"):
        paper_method(t, y, U0, t_step=T_STEP, saturation=(0.0, 10.0))


# --------------------------------------------------------------------------- calibration acceptance
@pytest.fixture(scope="module", params=["paper", "lsq"])
def identified(request, default_plant):
    K, T, fits = identify(default_plant, method=request.param)
    return request.param, K, T, fits


@pytest.mark.slow
def test_protocol_identifies_paper_time_constants(identified):
    method, K, T, fits = identified
    # PLANT.md calibration target: with the paper's own method, T1..T4 within 5 % of the paper's
    # (0.30, 0.26, 0.24, 0.16) s. The least-squares fit weighs the whole curve, and the true head is
    # not first order (valve lag in front, creep behind): on the edge chamber it reads about 7 % low,
    # so it gets 10 % here -- the spread between the two methods is a model-structure residual.
    rtol = 0.05 if method == "paper" else 0.10
    np.testing.assert_allclose(T, paper.TIME_CONSTANTS_S, rtol=rtol, err_msg=f"T {T} ({method})")


@pytest.mark.slow
def test_protocol_identifies_paper_gain(identified):
    method, K, T, fits = identified
    # PLANT.md calibration target: K within 3 % of 10 kPa/V for every chamber
    np.testing.assert_allclose(K, paper.K_KPA_PER_V, rtol=0.03, err_msg=f"K {K} ({method})")
    # Fig. 9: the first-order model fits the simulated step closely
    assert all(f.r2 > 0.99 for f in fits), [f.r2 for f in fits]


# --------------------------------------------------------------------------- the method's own consistency
@pytest.mark.parametrize("theta", [0.1, 0.3], ids=["early-0.1s", "early-0.3s"])
def test_readings_of_an_early_step_time_follow_T_plus_theta_over_m(theta):
    # synthetic first-order data, t_step given theta early: the readings are (theta + m T) / m = T + theta / m
    T = 0.3
    fit = paper_method(t, response(T), U0, t_step=T_STEP - theta, max_spread=None)
    np.testing.assert_allclose(fit.details["T_readings"], [T + 2 * theta, T + theta, T + theta / 2], rtol=0.01)
    assert fit.details["apparent_delay_s"] == pytest.approx(theta, rel=0.02)
    assert fit.details["T_spread"] == pytest.approx((T + 2 * theta) / (T + theta / 2), rel=0.01)


def test_an_early_step_time_is_refused_when_the_readings_disagree():
    T = 0.3
    # 0.3 s early: spread (0.3 + 0.6) / (0.3 + 0.15) = 2.0 > 1.75
    with pytest.raises(ValueError, match=r"T/2, T, 2T readings .* disagree by 2\.00x.*t_step = 0\.2 s"):
        paper_method(t, response(T), U0, t_step=T_STEP - 0.3)
    # the remedy named in the message: a dead time takes the early step time up
    fit = least_squares(t, response(T), U0, t_step=T_STEP - 0.3, dead_time=True)
    assert fit.theta == pytest.approx(0.3, abs=0.01) and fit.T == pytest.approx(T, rel=0.01)


@pytest.mark.parametrize("method", list(METHODS), ids=list(METHODS))
def test_a_late_step_time_is_refused(method):
    with pytest.raises(ValueError, match=r"t_step = 0\.55 s: the response already moves before it"):
        METHODS[method](t, response(0.3), U0, t_step=T_STEP + 0.05)


@pytest.mark.parametrize("method", list(METHODS), ids=list(METHODS))
def test_a_descending_step_needs_a_negative_u0(method):
    y = 2.0 * Y0 + K_TRUE * U0 - response(0.3)  # the same chamber, vented by U0 volts
    with pytest.raises(ValueError, match=r"u0 = \+1\.5 V gives a negative gain K = -10 kPa/V.*u0 < 0"):
        METHODS[method](t, y, U0, t_step=T_STEP)
    fit = METHODS[method](t, y, -U0, t_step=T_STEP)
    assert fit.K == pytest.approx(K_TRUE, rel=0.01) and fit.T == pytest.approx(0.3, rel=0.01)
    neg = METHODS[method](t, y, U0, t_step=T_STEP, allow_negative_gain=True)
    assert neg.K == pytest.approx(-K_TRUE, rel=0.01)


@pytest.fixture(scope="module")
def chamber1_step(default_plant):
    from mimo_cmp.identification.protocol import PROTOCOL, run_step_experiment

    res = run_step_experiment(default_plant, PROTOCOL[0], u0=U0, t_step=T_STEP, duration=6.0)
    return res.t, res.y[:, 0]


def test_head_step_time_checks(chamber1_step):
    tt, y = chamber1_step
    ok = paper_method(tt, y, U0, t_step=T_STEP)
    # measured 1.22 (Plant.default(), seed 0): the valve lag is not first order, but well inside the limit
    assert 1.1 < ok.details["T_spread"] < 1.4
    assert ok.T == pytest.approx(paper.TIME_CONSTANTS_S[0], rel=0.05)
    with pytest.raises(ValueError, match=r"disagree by 1\.9\dx"):  # 0.2 s early: 1.95, T would read 0.53 s
        paper_method(tt, y, U0, t_step=T_STEP - 0.2)
    with pytest.raises(ValueError, match="already moves before it"):  # 50 ms late: 0.7 kPa (5 %) before it
        paper_method(tt, y, U0, t_step=T_STEP + 0.05)


@pytest.mark.slow
def test_protocol_spreads_stay_below_the_limit(identified):
    # the protocol on the calibrated head never trips the check (MAX_READING_SPREAD = 1.75).
    # Measured 1.19, 1.23, 1.20, 1.66 (paper method) on the recalibrated head (issue 11), 1.22-1.54
    # on the old one. Zone 4's rise is the recalibrated fill/vent flow limits (fill factor 0.67:
    # 12.4 instead of 18.5 cm^3/s): the start of its 1.5 V step is flow-limited, a ramp that reads as
    # a longer apparent delay (0.053 s instead of 0.041 s) and lifts the T/2 reading; with the old
    # limits it reads 1.54 again, and the sensor errors, noise, leak and hysteresis change it by
    # < 0.01. T4 still reads 0.160 s (the paper's 0.16 s within 5 %, the test above). Bound 1.7:
    # the measured 1.66 plus 0.04, still 0.05 below the refusal limit.
    method, K, T, fits = identified
    if method == "paper":
        spreads = [f.details["T_spread"] for f in fits]
        assert max(spreads) < 1.7, spreads
