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
from mimo_cmp.controllers.mpc.estimation import ExtendedKalmanFilter, PredictionModel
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
