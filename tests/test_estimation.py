"""The prediction model and the extended Kalman filter of the nonlinear MPC family.

On a linear model the EKF is the linear Kalman filter: its gain converges to the steady-state gain
of the DARE (the linear MPC's filter) and its estimates are then the steady-state filter's. On the
head it starts bumplessly at an equilibrium, keeps vented chambers physical, and its compiled
sensitivities are CasADi's own Jacobians, compiled or on the VM.
"""

import numpy as np
import pytest
import scipy.linalg

from mimo_cmp.controllers.mpc import MPC
from mimo_cmp.controllers.mpc.estimation import DisturbanceAdaptation, ExtendedKalmanFilter, PredictionModel
from mimo_cmp.plants import head as _head
from mimo_cmp.registry import design_head, design_model
from mimo_cmp.units import psi_to_kpa

ca = pytest.importorskip("casadi")

KF = {"kf_q_x": 1e-4, "kf_q_d": 1e-2, "kf_r": 0.0138**2}  # the linear MPC's defaults


@pytest.fixture(scope="module")
def dh(default_plant):
    return design_head(default_plant)


@pytest.fixture(scope="module")
def lin(dh):
    return design_model(dh)  # the design head linearised at 1.5 psi (15 states)


def _ekf(model):
    return ExtendedKalmanFilter(model, q_x=KF["kf_q_x"], q_d=KF["kf_q_d"], r=KF["kf_r"])


@pytest.mark.parametrize("disturbance", ["output", "input"])
def test_ekf_on_a_linear_model_is_the_steady_state_kalman_filter(disturbance, lin):
    """From a covariance far from steady (10 I), the EKF's gain converges to the steady-state Kalman gain of the
    DARE (to 1e-9), and its estimates are then those of the steady-state filter, to round-off (1e-9). The linear
    MPC's own filter is that filter (its DARE carries a 1e-12 regularisation: agreement to 1e-6)."""
    mpc = MPC(backend="daqp", disturbance=disturbance, **KF).design(lin)
    Aa, Ca, Ba = mpc._Aa, mpc._Ca, mpc._Ba  # the linear MPC's augmented model [x; d]
    nz = Aa.shape[0]
    W = np.diag(np.r_[np.full(nz - 4, KF["kf_q_x"]), np.full(4, KF["kf_q_d"])])
    V = KF["kf_r"] * np.eye(4)
    P = scipy.linalg.solve_discrete_are(Aa.T, Ca.T, W, V)
    K = P @ Ca.T @ np.linalg.inv(Ca @ P @ Ca.T + V)
    np.testing.assert_allclose(mpc.kalman_gain, K, rtol=0, atol=1e-6)
    pm = PredictionModel.linear(lin, dt=0.01, disturbance=disturbance)
    ekf = _ekf(pm)
    y0, u0 = psi_to_kpa(np.full(4, 1.5)), np.full(4, 1.03)
    ekf.start(y0, u0)
    np.testing.assert_allclose(ekf.gain, K, rtol=0, atol=1e-9)  # a start at the steady covariance
    ekf._set_gain(10.0 * np.eye(pm.nx + 4))  # now far from it
    assert np.max(np.abs(ekf.gain - K)) > 1e-2
    rng = np.random.default_rng(3)
    for _ in range(4000):  # the covariance recursion of a linear model does not depend on the data
        ekf.correct(y0 + 0.05 * rng.standard_normal(4))
        ekf.predict(u0 + 0.05 * rng.standard_normal(4))
    np.testing.assert_allclose(ekf.gain, K, rtol=0, atol=1e-9)
    # the steady-state filter, written out: z+ = z- + K (y - H z- - y_op), z- = Az z + Bz (u - u_op)
    z = np.concatenate([ekf.x_prior, ekf.d_prior])
    for _ in range(200):
        y, u = y0 + 0.05 * rng.standard_normal(4), u0 + 0.05 * rng.standard_normal(4)
        zc = z + K @ (y - Ca @ z - pm.y_off)
        x, d = ekf.correct(y)
        np.testing.assert_allclose(np.concatenate([x, d]), zc, rtol=0, atol=1e-9)
        z = Aa @ zc + Ba @ (u - mpc.form.u_op)
        ekf.predict(u)
        np.testing.assert_allclose(np.concatenate([ekf.x_prior, ekf.d_prior]), z, rtol=0, atol=1e-9)


@pytest.mark.parametrize("disturbance", ["output", "input"])
def test_head_filter_starts_at_the_held_equilibrium(disturbance, dh):
    """Started at pressures held by a command, the filter predicts exactly those pressures (zero innovation),
    and a correction with that reading and a prediction with that command leave it there."""
    pm = PredictionModel.head(dh, smooth_flow=0.5, disturbance=disturbance)
    ekf = _ekf(pm)
    y0 = psi_to_kpa(np.array([1.0, 1.3, 1.6, 1.2]))
    u0 = y0 / 10.0 + np.array([0.01, -0.02, 0.0, 0.03])  # not quite the model's command: a disturbance
    ekf.start(y0, u0)
    np.testing.assert_allclose(ekf.innovation(y0), 0.0, atol=1e-9)
    _, d = ekf.correct(y0)
    ekf.predict(u0)
    np.testing.assert_allclose(pm.output(ekf.x_prior, ekf.d_prior), y0, atol=1e-8)
    if disturbance == "input":  # the valve offset explains the difference: K (u0 + d) / (1 + R leak) = y0
        np.testing.assert_allclose(_head.held_pressure(u0 + d, dh.head), y0, atol=1e-9)


def test_vented_chamber_estimate_stays_physical(dh):
    """A reading below 0 kPa (noise on a vented chamber) cannot pull the estimated pressure, the valve outlet or
    (input model) the effective valve command below what the head can reach."""
    pm = PredictionModel.head(dh, smooth_flow=0.5, disturbance="input")
    ekf = _ekf(pm)
    y0, u0 = np.array([0.0, 10.0, 10.0, 0.0]), np.array([0.0, 1.0, 1.0, 0.0])
    ekf.start(y0, u0)
    x, d = ekf.correct(y0 + np.array([-0.05, 0.0, 0.0, -0.05]))
    assert np.all(x[[0, 3, 4, 7]] >= 0.0)
    assert np.all(u0 + d >= 0.0)
    free = ExtendedKalmanFilter(pm, q_x=KF["kf_q_x"], q_d=KF["kf_q_d"], r=KF["kf_r"], project=False)
    free.start(y0, u0)
    xf, df = free.correct(y0 + np.array([-0.05, 0.0, 0.0, -0.05]))
    assert xf[0] < 0.0 and (u0 + df)[0] < 0.0  # what the projection removes


def test_disturbance_variance_is_given_in_pressure_units(dh):
    """The input model's valve offset (V) gets the pressure variance divided by the static gain squared
    (the valve gain through the leak, K / (1 + R leak))."""
    K = _head.held_pressure(np.ones(4), dh.head)
    assert np.allclose(PredictionModel.head(dh, disturbance="input").disturbance_variance(1.0), 1.0 / K**2)
    assert np.allclose(PredictionModel.head(dh, disturbance="output").disturbance_variance(1.0), 1.0)


@pytest.mark.parametrize("disturbance", ["output", "input"])
def test_compiled_sensitivities_are_casadi_jacobians(disturbance, dh, monkeypatch):
    """The generated stage function (head parameters as an input) gives F and its Jacobians as CasADi's own
    symbolic Jacobian of the NLP's prediction step, compiled and on the VM alike."""
    pm = PredictionModel.head(dh, smooth_flow=0.5, disturbance=disturbance)
    F = pm.casadi_step()
    x, u, d = ca.SX.sym("x", 15), ca.SX.sym("u", 4), ca.SX.sym("d", 4)
    jac = ca.Function("ref_jacobian", [x, u, d], [F(x, u, d), ca.jacobian(F(x, u, d), x), ca.jacobian(F(x, u, d), u)])
    rng = np.random.default_rng(0)
    xs, us = _head.steady_state(psi_to_kpa(np.array([1.0, 1.5, 0.5, 2.0])), dh.head)
    X = np.tile(xs, (3, 1)) + rng.normal(scale=[2.0] * 8 + [0.5] * 7, size=(3, 15))
    U = np.tile(us, (3, 1)) + rng.normal(scale=0.5, size=(3, 4))
    D = np.array([0.02, -0.01, 0.0, 0.03]) if disturbance == "input" else np.zeros(4)
    ev = pm.evaluator(1)  # the estimator's (the controllers' N-stage ones are the same function, mapped)
    monkeypatch.setenv("MIMO_CMP_NO_COMPILE", "1")
    vm = PredictionModel.head(dh, smooth_flow=0.5, disturbance=disturbance).evaluator(1)
    assert vm.mode == "vm"
    V = U + D if disturbance == "input" else U
    for e in (ev, vm):
        for j in range(3):
            xn, A, B = e.evaluate(X[j:j + 1], V[j:j + 1])
            f, a, b = (np.array(v) for v in jac(X[j], U[j], D))
            np.testing.assert_allclose(xn[0], f.ravel(), rtol=0, atol=1e-12)
            np.testing.assert_allclose(A[0], a, rtol=0, atol=1e-12)
            np.testing.assert_allclose(B[0], b, rtol=0, atol=1e-12)


def test_bad_arguments_are_clear_errors(dh, lin):
    pm = PredictionModel.head(dh)
    with pytest.raises(ValueError, match="q_d"):
        ExtendedKalmanFilter(pm, q_x=1e-4, q_d=0.0, r=1e-4)
    with pytest.raises(ValueError, match="q_x"):
        ExtendedKalmanFilter(pm, q_x=np.ones(3), q_d=1e-2, r=1e-4)
    with pytest.raises(ValueError, match="r"):
        ExtendedKalmanFilter(pm, q_x=1e-4, q_d=1e-2, r=-1.0)
    with pytest.raises(TypeError, match="PredictionModel"):
        ExtendedKalmanFilter(lin, q_x=1e-4, q_d=1e-2, r=1e-4)
    with pytest.raises(ValueError, match="disturbance"):
        PredictionModel.head(dh, disturbance="state")
    with pytest.raises(ValueError, match="smooth_flow"):
        PredictionModel.head(dh, smooth_flow=-1.0)
    with pytest.raises(TypeError, match="head"):
        PredictionModel.head("a head")
    with pytest.raises(ValueError, match="dt"):
        PredictionModel.linear(lin.discretize(0.02), dt=0.01)
    with pytest.raises(ValueError, match="y0"):
        pm.start(np.full(3, 1.0), np.zeros(4))


@pytest.mark.parametrize("disturbance", ["output", "input"])
def test_held_disturbance_entries_keep_their_estimate_and_variance(disturbance, lin):
    """A correction with the disturbance's weight 0 on zones 1 and 4 leaves those entries at their prediction, moves
    the states and the other entries exactly as the full correction does, and the covariance follows the gain
    used (Joseph form): the held entries' variance is not reduced by the measurement, so their next prior variance
    is the last one plus ``q_d`` (analytic on a linear model, whose ``A_z`` has an identity disturbance block).
    With every weight 1 the Joseph form is the optimal gain's ``(I - L H) P^-`` (to 1e-12)."""
    pm = PredictionModel.linear(lin, dt=0.01, disturbance=disturbance)
    y0, u0 = psi_to_kpa(np.full(4, 1.5)), np.full(4, 1.03)
    y = y0 + np.array([0.05, -0.03, 0.02, 0.04])
    full, held = _ekf(pm), _ekf(pm)
    for f in (full, held):
        f.start(y0, u0)
        f._set_gain(f.P_prior + 0.1 * np.eye(pm.nx + 4))  # away from steady, so that the gain matters
    nx = pm.nx
    P0 = held.P_prior.copy()
    xf, df = full.correct(y)
    xh, dh_ = held.correct(y, disturbance_weight=[0.0, 1.0, 1.0, 0.0])
    np.testing.assert_array_equal(dh_[[0, 3]], held.d_prior[[0, 3]])
    np.testing.assert_allclose(dh_[[1, 2]], df[[1, 2]], rtol=0, atol=1e-15)
    np.testing.assert_allclose(xh, xf, rtol=0, atol=1e-15)
    held.predict(u0)
    idx = nx + np.array([0, 3])
    np.testing.assert_allclose(held.P_prior[idx, idx], P0[idx, idx] + KF["kf_q_d"], rtol=1e-12)
    # Joseph form with the optimal gain: (I - L H) P (I - L H)' + L R L' = (I - L H) P
    f = _ekf(pm)
    f.start(y0, u0)
    L, H, P = f.gain, f.H, f.P_prior
    IL = np.eye(nx + 4) - L @ H
    np.testing.assert_allclose(IL @ P @ IL.T + L @ f.R @ L.T, IL @ P, rtol=0, atol=1e-12)
    with pytest.raises(ValueError, match="disturbance_weight"):
        f.correct(y, disturbance_weight=1.5)


def _numpy_predict(f, u):
    """The filter's prediction written out in NumPy (what :meth:`ExtendedKalmanFilter.predict` computed before it
    became one generated call): covariance update (optimal gain, or Joseph form with the gain used), time update,
    next gain."""
    nx = f.model.nx
    if f._d_weight is None:
        P = f.P_prior - f.gain @ (f.H @ f.P_prior)
    else:
        L = f.gain.copy()
        L[nx:] *= f._d_weight[:, None]
        IL = np.eye(nx + 4) - L @ f.H
        P = IL @ f.P_prior @ IL.T + L @ f.R @ L.T
    z_next, Az = f.transition(f.x, np.asarray(u, float), f.d)
    Pn = Az @ P @ Az.T + f.Q
    Pn = 0.5 * (Pn + Pn.T)
    PH = Pn @ f.H.T
    return z_next[:nx], z_next[nx:], Pn, np.linalg.solve(f.H @ PH + f.R, PH.T).T


@pytest.mark.parametrize("disturbance", ["output", "input"])
@pytest.mark.parametrize("vm", [False, True])
def test_generated_prediction_is_the_numpy_filter(disturbance, vm, dh, monkeypatch):
    """The filter's prediction as one generated function (compiled, and on CasADi's VM with MIMO_CMP_NO_COMPILE=1)
    gives the NumPy filter's prior, covariance and next gain to rounding (1e-12 relative), after a plain correction
    and after one with disturbance weights below 1 (Joseph form), away from the steady covariance."""
    if vm:
        monkeypatch.setenv("MIMO_CMP_NO_COMPILE", "1")
    pm = PredictionModel.head(dh, smooth_flow=0.5, disturbance=disturbance)
    assert pm.filter_step().mode == ("vm" if vm else "compiled")
    y0 = psi_to_kpa(np.array([1.0, 1.5, 0.5, 2.0]))
    _, u0 = _head.steady_state(y0, dh.head)
    f = _ekf(pm)
    f.start(y0, u0)
    f._set_gain(f.P_prior + 0.1 * np.eye(pm.nx + 4))
    for weight in (1.0, [0.0, 0.5, 1.0, 0.25]):
        f.correct(y0 + np.array([0.05, -0.03, 0.02, 0.04]), disturbance_weight=weight)
        u = u0 + np.array([0.2, -0.1, 0.0, 0.3])
        ref = _numpy_predict(f, u)
        got = f.predict(u)[0], f.d_prior, f.P_prior, f.gain
        for a, b in zip(got, ref):
            np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12 * np.abs(b).max())


def _event_weight(f, quiet, event):
    """Where each zone's disturbance variance of the coming prediction sits between ``quiet`` (0) and ``event`` (1)."""
    return np.log(f.q_d_now / quiet) / np.log(event / quiet)


@pytest.mark.parametrize("disturbance", ["output", "input"])
def test_adaptation_is_quiet_on_the_sensor_noise_and_fast_on_a_bias(disturbance, lin):
    """``DisturbanceAdaptation``: on readings that are the model's output plus white noise of the filter's own
    variance, each zone's disturbance variance sits at the quiet level on most samples (above it on at most 25 %,
    at the event level on at most 0.5 %; measured 11-15 % and 0.05 %); a 10-sigma bias on zone 2 takes that zone
    to the event level at the first biased sample and leaves the others below half-way (measured 0.24); once the
    estimate has absorbed the bias the level falls by at most ``1 / n_release`` per sample, back to quiet."""
    pm = PredictionModel.linear(lin, dt=0.01, disturbance=disturbance)
    a = DisturbanceAdaptation(quiet_ratio=0.01)
    f = ExtendedKalmanFilter(pm, q_x=KF["kf_q_x"], q_d=KF["kf_q_d"], r=KF["kf_r"], adapt=a)
    y0, u0 = psi_to_kpa(np.full(4, 1.5)), np.full(4, 1.03)
    f.start(y0, u0)
    quiet, event = np.full(4, KF["kf_q_d"] * a.quiet_ratio), np.full(4, KF["kf_q_d"])
    np.testing.assert_allclose(f.q_d_now, quiet, rtol=1e-12)  # starts at rest
    rng = np.random.default_rng(7)
    sd = np.sqrt(KF["kf_r"])
    W = []
    for k in range(2400):
        f.correct(y0 + sd * rng.standard_normal(4) + (np.array([0.0, 10 * sd, 0.0, 0.0]) if k >= 2000 else 0.0))
        f.predict(u0)
        W.append(_event_weight(f, quiet, event))
    W = np.array(W)
    rest = W[:2000]
    assert np.all(rest >= -1e-9) and np.all(rest <= 1 + 1e-6)
    assert np.all((rest > 1e-9).mean(axis=0) <= 0.25) and np.all((rest > 1 - 1e-9).mean(axis=0) <= 0.005)
    np.testing.assert_allclose(W[2000, 1], 1.0, atol=1e-6)
    assert np.all(W[2000:2010, [0, 2, 3]] < 0.5)
    assert np.min(np.diff(W, axis=0)) >= -1.0 / a.n_release - 1e-9
    assert np.median(W[2200:, 1]) < 1e-9  # the bias absorbed: zone 2 at rest again


def test_adaptation_at_the_event_level_is_the_plain_filter(lin):
    """With ``quiet_ratio = 1`` the adapted filter's estimates and gains are the plain filter's (to
    1e-12: the variance passes through a logarithm and back)."""
    pm = PredictionModel.linear(lin, dt=0.01, disturbance="input")
    y0, u0 = psi_to_kpa(np.full(4, 1.5)), np.full(4, 1.03)
    plain = _ekf(pm)
    adapted = ExtendedKalmanFilter(pm, q_x=KF["kf_q_x"], q_d=KF["kf_q_d"], r=KF["kf_r"],
                                   adapt=DisturbanceAdaptation(quiet_ratio=1.0))
    rng = np.random.default_rng(11)
    for f in (plain, adapted):
        f.start(y0, u0)
    for _ in range(300):
        y, u = y0 + 0.05 * rng.standard_normal(4), u0 + 0.05 * rng.standard_normal(4)
        for f in (plain, adapted):
            f.correct(y)
            f.predict(u)
        np.testing.assert_allclose(adapted.gain, plain.gain, rtol=0, atol=1e-12)
        np.testing.assert_allclose(adapted.x_prior, plain.x_prior, rtol=0, atol=1e-12)
        np.testing.assert_allclose(adapted.d_prior, plain.d_prior, rtol=0, atol=1e-12)


def test_adaptation_settings_are_checked(lin):
    """Bad settings are refused with the setting's name (a quiet level above the event level too), and a filter
    refuses an adaptation of another type."""
    for kw, match in (({"quiet_ratio": 0.0}, "quiet_ratio"), ({"quiet_ratio": float("nan")}, "quiet_ratio"),
                      ({"quiet_ratio": 1.5}, "quiet_ratio"),
                      ({"n_avg": 0.5}, "n_avg"), ({"n_release": float("inf")}, "n_release"),
                      ({"score_low": -1.0}, "score_low"), ({"score_low": 9.0, "score_high": 9.0}, "score_high")):
        with pytest.raises(ValueError, match=match):
            DisturbanceAdaptation(**kw)
    with pytest.raises(TypeError, match="n_avg"):
        DisturbanceAdaptation(n_avg="4")
    pm = PredictionModel.linear(lin, dt=0.01, disturbance="output")
    with pytest.raises(TypeError, match="DisturbanceAdaptation"):
        ExtendedKalmanFilter(pm, q_x=1e-4, q_d=1e-2, r=1e-4, adapt={"q_quiet": 1e-3})
    assert DisturbanceAdaptation().to_dict() == {"quiet_ratio": 0.02, "n_avg": 4.0, "score_low": 2.0, "score_high": 9.0,
                                                 "n_release": 25.0}
