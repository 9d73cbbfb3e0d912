"""Tests of the linear design models (:mod:`mimo_cmp.plants.linear`).

Every tolerance is stated next to its assertion, with the error measured when
the test was written.
"""

from __future__ import annotations

import dataclasses

import control
import numpy as np
import pytest
import scipy.integrate
import scipy.optimize

from mimo_cmp import paper
from mimo_cmp.controllers.base import OpenLoop
from mimo_cmp.plants import head as H
from mimo_cmp.plants.linear import (
    INPUT_NAMES,
    OUTPUT_NAMES,
    LinearModel,
    linearize,
    nonlinear_iosystem,
    paper_model,
)
from mimo_cmp.plants.params import Plant
from mimo_cmp.sim import Scenario, simulate
from mimo_cmp.sim.simulator import rk4
from mimo_cmp.units import psi_to_kpa

#: Operating points (chamber pressures, psi) at which the head is linearised.
OPERATING_POINTS_PSI = {
    "all_zero": (0.0, 0.0, 0.0, 0.0),
    "all_1psi": (1.0, 1.0, 1.0, 1.0),
    "zone2_3.5psi": (0.0, 3.5, 0.0, 0.0),
    "nonuniform_2121": (2.0, 1.0, 2.0, 1.0),
}
OP_IDS = list(OPERATING_POINTS_PSI)


@pytest.fixture(scope="module")
def plant():
    return Plant.default()


@pytest.fixture(scope="module")
def ideal_plant(plant):
    """The default plant without sensor noise, quantisation or dead band."""
    return plant.replace(
        sensor=plant.sensor.replace(noise_std=0.0, adc_bits=0),
        actuator=plant.actuator.replace(deadband=0.0, dac_bits=0),
    )


@pytest.fixture(scope="module")
def head(plant):
    return plant.head


@pytest.fixture(scope="module")
def prm(head):
    return H.prepare(head)


@pytest.fixture(scope="module", params=OP_IDS)
def op(request, head):
    """(name, p_op kPa, linearised model) at each operating point."""
    p = psi_to_kpa(np.array(OPERATING_POINTS_PSI[request.param]))
    return request.param, p, linearize(head, p)


def _central_jacobians(x0, u0, prm, rel=1e-5):
    """Central finite differences of the NumPy ``dynamics`` at (x0, u0)."""
    nx, nu = x0.size, u0.size
    A = np.empty((nx, nx))
    B = np.empty((nx, nu))
    for j in range(nx):
        e = np.zeros(nx)
        e[j] = rel * max(1.0, abs(x0[j]))
        A[:, j] = (H.dynamics(x0 + e, u0, prm) - H.dynamics(x0 - e, u0, prm)) / (2 * e[j])
    for j in range(nu):
        e = np.zeros(nu)
        e[j] = rel * max(1.0, abs(u0[j]))
        B[:, j] = (H.dynamics(x0, u0 + e, prm) - H.dynamics(x0, u0 - e, prm)) / (2 * e[j])
    return A, B


# --- linearisation ------------------------------------------------------------
def test_linearization_matches_finite_differences(op, prm):
    name, p, model = op
    x0, u0 = model.x_op, model.u_op
    # the operating point is an equilibrium (steady_state is exact: |f| ~ 1e-14)
    assert np.max(np.abs(H.dynamics(x0, u0, prm))) < 1e-10
    A_fd, B_fd = _central_jacobians(x0, u0, prm)
    # rtol 1e-6 per entry, plus atol 1e-6 of the largest entry for the structural
    # zeros; measured: max |A - A_fd| / max |A| <= 5e-12, same for B.
    np.testing.assert_allclose(model.A, A_fd, rtol=1e-6, atol=1e-6 * np.abs(A_fd).max())
    np.testing.assert_allclose(model.B, B_fd, rtol=1e-6, atol=1e-6 * np.abs(B_fd).max())


def test_linearization_metadata(op, head):
    name, p, model = op
    assert model.A.shape == (15, 15) and model.B.shape == (15, 4)
    assert model.C.shape == (4, 15) and model.D.shape == (4, 4)
    assert model.dt == 0.0 and not model.is_discrete
    assert model.state_names == tuple(H.STATE_NAMES)
    assert model.input_names == INPUT_NAMES and model.output_names == OUTPUT_NAMES
    x0, u0 = H.steady_state(p, head)
    np.testing.assert_array_equal(model.x_op, x0)
    np.testing.assert_array_equal(model.u_op, u0)
    np.testing.assert_array_equal(model.y_op, p)
    # the output is the chamber pressure: C picks x[0:4]
    np.testing.assert_array_equal(model.C @ model.x_op, p)
    # every mode decays (the head is open-loop stable at every operating point)
    assert np.all(model.poles().real < 0)


def test_explicit_operating_point_equals_p_op(head):
    p = psi_to_kpa(np.array([2.0, 1.0, 2.0, 1.0]))
    x0, u0 = H.steady_state(p, head)
    a = linearize(head, p)
    b = linearize(head, x_op=x0, u_op=u0)
    c = linearize(Plant.default(), p)  # a Plant is accepted, its head is used
    for m in (b, c):
        np.testing.assert_array_equal(m.A, a.A)  # same equations, same point: bit for bit
        np.testing.assert_array_equal(m.B, a.B)
        np.testing.assert_array_equal(m.y_op, a.y_op)


def test_non_equilibrium_point_warns(head):
    x0, u0 = H.steady_state(np.full(4, 5.0), head)
    with pytest.warns(RuntimeWarning, match="not an equilibrium"):
        linearize(head, x_op=x0, u_op=u0 + 0.1)


def test_pre_inflated_neighbour_decouples(head):
    """Zone 2 at 3.5 psi saturates walls (1,2) and (2,3): their linear stiffness collapses."""
    a0 = linearize(head, np.zeros(4)).A
    a1 = linearize(head, psi_to_kpa(np.array([0.0, 3.5, 0.0, 0.0]))).A
    dw_dp0, dw_dp1 = a0[H.SL_WALL, H.SL_P], a1[H.SL_WALL, H.SL_P]
    # walls (1,2), (2,3): below 1 % of the unpressurised value (measured 0.13 %: tanh'(4));
    # wall (3,4) sees no pressure difference and is unchanged (1e-12 relative)
    assert np.all(np.abs(dw_dp1[:2]) <= 0.01 * np.abs(dw_dp0[:2]) + 1e-15)
    np.testing.assert_allclose(dw_dp1[2], dw_dp0[2], rtol=1e-12)


def test_dc_gain_is_valve_gain_and_matches_nonlinear_steady_state(op, head, prm):
    name, p, model = op
    G = model.dcgain()
    # physics: at any equilibrium p = p_valve = K u, so G = diag(K) exactly; the
    # coupling through walls and creep is only transient. 1e-6 kPa/V; measured 1e-14.
    np.testing.assert_allclose(G, np.diag(head.valve_gain), rtol=0, atol=1e-6)

    # independent check: the steady-state map of the nonlinear model, by solving
    # f(x, u) = 0 numerically for u_op +- du (no use of steady_state), central difference
    du = 1e-3

    def equilibrium_p(u):
        sol = scipy.optimize.root(lambda x: H.dynamics(x, u, prm), model.x_op, tol=1e-13)
        assert sol.success, sol.message
        return sol.x[H.SL_P]

    G_fd = np.empty((4, 4))
    for j in range(4):
        e = np.zeros(4)
        e[j] = du
        G_fd[:, j] = (equilibrium_p(model.u_op + e) - equilibrium_p(model.u_op - e)) / (2 * du)
    # 1e-6 kPa/V; measured ~1e-9 (root-finder tolerance / du)
    np.testing.assert_allclose(G, G_fd, rtol=0, atol=1e-6)


# --- discretisation -------------------------------------------------------------
def test_zoh_step_matches_continuous_forced_response(op):
    name, p, model = op
    dt = 0.01
    dmodel = model.discretize(dt)
    assert dmodel.dt == dt and dmodel.is_discrete
    n = 200
    du = np.array([0.3, -0.2, 0.5, 0.1])  # V, a step applied at t = 0
    x = np.zeros(model.n_states)
    y_d = np.empty((n, 4))
    for k in range(n):
        y_d[k] = dmodel.C @ x + dmodel.D @ du
        x = dmodel.A @ x + dmodel.B @ du
    # continuous reference on a 10x finer grid (exact for a constant input)
    t_fine = np.arange(10 * (n - 1) + 1) * (dt / 10)
    resp = control.forced_response(model.to_statespace(), t_fine, np.tile(du[:, None], (1, t_fine.size)))
    y_c = resp.outputs.T[::10]
    assert np.abs(y_d).max() > 1.0  # the comparison is not trivial (kPa)
    np.testing.assert_allclose(y_d, y_c, rtol=0, atol=1e-8)  # kPa; measured ~1e-13


def test_zoh_random_piecewise_constant_matches_ode_solution(head):
    model = linearize(head, psi_to_kpa(np.array([2.0, 1.0, 2.0, 1.0])))
    dt = 0.01
    dmodel = model.discretize(dt)
    rng = np.random.default_rng(1)
    n = 60
    U = rng.uniform(-0.2, 0.2, size=(n, 4))  # V, held over each sample
    x_d = np.zeros(model.n_states)
    x_c = np.zeros(model.n_states)
    err = 0.0
    for k in range(n):
        # independent reference: a high-order adaptive ODE solver over each hold interval
        sol = scipy.integrate.solve_ivp(
            lambda t, x, u=U[k]: model.A @ x + model.B @ u, (0.0, dt), x_c,
            method="DOP853", rtol=1e-12, atol=1e-13,
        )
        x_c = sol.y[:, -1]
        x_d = dmodel.A @ x_d + dmodel.B @ U[k]
        err = max(err, np.abs(model.C @ x_c - dmodel.C @ x_d).max())
    assert np.abs(dmodel.C @ x_d).max() > 0.1  # non-trivial outputs, kPa
    assert err < 1e-8  # kPa; measured ~1e-12


def test_paper_model_discretisation_is_exact():
    T = np.array(paper.TIME_CONSTANTS_S)
    dt = 0.01
    d = paper_model().discretize(dt)
    a = np.exp(-dt / T)
    np.testing.assert_allclose(d.A, np.diag(a), rtol=1e-13, atol=1e-15)  # analytic ZOH pole
    np.testing.assert_allclose(d.B, np.diag(paper.K_KPA_PER_V * (1 - a)), rtol=1e-12, atol=1e-15)
    # ZOH keeps the DC gain: G(z=1) = diag(K); 1e-10 kPa/V
    np.testing.assert_allclose(d.dcgain(), 10.0 * np.eye(4), rtol=0, atol=1e-10)


# --- paper model ----------------------------------------------------------------
def test_paper_model_step_response():
    T = np.array(paper.TIME_CONSTANTS_S)
    model = paper_model()
    assert model.A.shape == (4, 4)
    np.testing.assert_allclose(model.dcgain(), np.diag(np.full(4, 10.0)), rtol=0, atol=1e-12)
    u0 = paper.IDENT_STEP_V
    # own step response on a 10 ms grid: every T_i is a grid point
    resp = model.step_response(1.0, dt=0.01)
    for i, Ti in enumerate(T):
        k = int(round(Ti / 0.01))
        assert abs(resp.t[k] - Ti) < 1e-12
        expected = (1 - np.exp(-1)) * paper.K_KPA_PER_V * u0
        assert abs(u0 * resp.y[k, i, i] - expected) < 1e-9  # kPa; measured ~1e-14
        off = np.delete(resp.y[:, :, i], i, axis=1)
        assert np.all(off == 0.0)  # diagonal: no coupling at all
    # python-control agrees, evaluated exactly at t = T_i
    sys = model.to_statespace()
    for i, Ti in enumerate(T):
        r = control.forced_response(sys, [0.0, Ti], np.outer(np.eye(4)[i] * u0, [1.0, 1.0]))
        assert abs(r.outputs[i, -1] - (1 - np.exp(-1)) * 10.0 * u0) < 1e-9  # kPa


# --- python-control interplay ------------------------------------------------
@pytest.mark.parametrize("discrete", [False, True], ids=["continuous", "discrete"])
def test_statespace_dcgain_and_names(op, discrete):
    name, p, model = op
    m = model.discretize(0.01) if discrete else model
    sys = m.to_statespace()
    assert isinstance(sys, control.StateSpace)
    assert sys.dt == m.dt
    assert sys.state_labels == list(H.STATE_NAMES)
    assert sys.input_labels == list(INPUT_NAMES) and sys.output_labels == list(OUTPUT_NAMES)
    np.testing.assert_allclose(sys.dcgain(), m.dcgain(), rtol=0, atol=1e-9)  # kPa/V; measured 1e-14


@pytest.mark.parametrize("discrete", [False, True], ids=["continuous", "discrete"])
def test_freqresp(op, discrete):
    name, p, model = op
    m = model.discretize(0.01) if discrete else model
    G0 = m.freqresp(1e-9)
    assert G0.shape == (1, 4, 4)
    # omega -> 0 gives the DC gain; the O(omega) error is ~1e-8 kPa/V
    np.testing.assert_allclose(G0[0], m.dcgain(), rtol=0, atol=1e-6)
    omega = np.logspace(-2, np.log10(300.0), 40)  # rad/s, below Nyquist (314 rad/s)
    G = m.freqresp(omega)
    assert G.shape == (omega.size, 4, 4)
    fr = control.frequency_response(m.to_statespace(), omega)
    G_ctrl = np.moveaxis(np.asarray(fr.complex), -1, 0)  # (p, m, n_omega) -> (n_omega, p, m)
    np.testing.assert_allclose(G, G_ctrl, rtol=1e-9, atol=1e-12)
    sv = np.linalg.svd(G, compute_uv=False)
    sv_ctrl = np.linalg.svd(G_ctrl, compute_uv=False)
    np.testing.assert_allclose(sv, sv_ctrl, rtol=1e-9)  # measured ~1e-14
    # low-pass head: at 300 rad/s the largest gain is below 1 % of the DC gain (measured
    # 0.23 % continuous). (Not monotone: sigma_max peaks ~4e-5 above 10 kPa/V near 0.05 rad/s.)
    assert sv[-1, 0] < 0.01 * np.linalg.svd(m.dcgain(), compute_uv=False)[0]


def test_transfer_matrix_evaluates_like_freqresp(op):
    name, p, model = op
    tf = model.transfer_matrix()
    assert isinstance(tf, control.TransferFunction)
    assert (tf.noutputs, tf.ninputs) == (4, 4)
    omega = np.array([0.0, 0.3, 3.0, 30.0])
    G_tf = np.moveaxis(tf(1j * omega), -1, 0)
    # polynomial form of a 15-state model: relative 1e-6 of the largest gain; measured 1e-14
    np.testing.assert_allclose(G_tf, model.freqresp(omega), rtol=0, atol=1e-6 * 10.0)


# --- against the nonlinear head ---------------------------------------------------
@pytest.mark.parametrize("zone", range(4), ids=[f"step_u{j + 1}" for j in range(4)])
def test_small_step_matches_nonlinear_simulation(op, ideal_plant, zone):
    name, p, model = op
    dt, duration = 0.01, 2.0
    du = np.zeros(4)
    du[zone] = 0.05  # V
    sc = Scenario(duration, [0.0], [p], p0=p, dt=dt)
    res = simulate(ideal_plant, OpenLoop(times=[0.0], commands=[model.u_op + du], dt=dt), sc)
    dmodel = model.discretize(dt)
    x = np.zeros(15)
    y_lin = np.empty((sc.n_steps, 4))
    for k in range(sc.n_steps):
        y_lin[k] = dmodel.C @ x
        x = dmodel.A @ x + dmodel.B @ du
    y_nl = res.p - p
    peak = np.abs(y_lin[:, zone]).max()
    assert peak > 0.4  # kPa: 0.05 V * 10 kPa/V, mostly reached in 2 s
    err = np.abs(y_lin - y_nl).max(axis=0)
    # 1 % of the stepped chamber's peak; measured <= 0.3 % (largest at 2,1,2,1 psi,
    # where the walls' tanh is curved most)
    assert err.max() < 0.01 * peak, (name, err, peak)
    # the coupling is captured too: each neighbour's transient within 10 % of its peak
    # (measured <= 5.5 %), wherever the neighbour moves at all (walls not saturated)
    for i in (zone - 1, zone + 1):
        if 0 <= i < 4:
            peak_i = np.abs(y_lin[:, i]).max()
            if peak_i > 5e-3:
                assert err[i] < 0.1 * peak_i, (name, i, err[i], peak_i)


def test_nonlinear_iosystem_matches_rk4(head, prm):
    sys = nonlinear_iosystem(head)
    assert isinstance(sys, control.NonlinearIOSystem)
    assert (sys.nstates, sys.ninputs, sys.noutputs) == (15, 4, 4)
    assert sys.state_labels == list(H.STATE_NAMES)
    assert sys.input_labels == list(INPUT_NAMES) and sys.output_labels == list(OUTPUT_NAMES)
    p0 = psi_to_kpa(np.array([0.5, 1.0, 0.0, 2.0]))
    x0, u0 = H.steady_state(p0, head)
    # a large step: the flow of zone 3 hits its fill limit (nonlinear path exercised);
    # 3x the valve-chamber pressure drop at full flow, capped by the valve range
    du3 = min(3.0 * head.resistance[2] * head.fill_max[2] / head.valve_gain[2], 9.5 - u0[2])
    u = u0 + np.array([0.5, -0.2, du3, 0.4])
    dt, n = 0.01, 150
    t = np.arange(n) * dt
    resp = control.input_output_response(
        sys, t, np.tile(u[:, None], (1, n)), x0, solve_ivp_kwargs={"rtol": 1e-9, "atol": 1e-9},
    )
    x = x0[None, :]
    p_rk4 = np.empty((n, 4))
    q_max = 0.0
    for k in range(n):
        p_rk4[k] = x[0, H.SL_P]
        q_max = max(q_max, H.flow(x, prm)[0, 2])
        x = rk4(x, u[None, :], prm, dt / 4, 4)
    assert q_max == pytest.approx(head.fill_max[2]), "the step should saturate zone 3's fill flow"
    # 1e-3 kPa; measured 1.2e-4 kPa, all of it RK4's error at 2.5 ms steps across the kink
    # of the clipped flow (9e-8 kPa for a step that does not clip; 1.1e-5 with 16 sub-steps)
    np.testing.assert_allclose(resp.outputs.T, p_rk4, rtol=0, atol=1e-3)


def test_nonlinear_iosystem_accepts_plant(plant):
    sys = nonlinear_iosystem(plant)
    x0, u0 = H.steady_state(np.full(4, 7.0), plant.head)
    np.testing.assert_array_equal(sys.dynamics(0.0, x0, u0), H.dynamics(x0, u0, H.prepare(plant.head)))


# --- LinearModel container ---------------------------------------------------------
def test_linear_model_defaults_and_frozen():
    m = LinearModel(A=[[-1.0]], B=[[2.0]], C=[[1.0]], D=[[0.0]])
    assert m.state_names == ("x1",) and m.input_names == ("u1",) and m.output_names == ("y1",)
    np.testing.assert_array_equal(m.x_op, [0.0])
    assert m.dcgain()[0, 0] == pytest.approx(2.0, rel=1e-15)
    with pytest.raises(dataclasses.FrozenInstanceError):
        m.dt = 0.1
    with pytest.raises(ValueError):
        m.A[0, 0] = 3.0  # arrays are read-only


def test_step_response_of_discrete_model_uses_its_own_dt():
    d = paper_model().discretize(0.02)
    r = d.step_response(0.1)
    np.testing.assert_allclose(r.t, [0.0, 0.02, 0.04, 0.06, 0.08, 0.1], rtol=0, atol=1e-15)
    with pytest.raises(ValueError, match="differs from the discrete model's sample time"):
        d.step_response(0.1, dt=0.01)


# --- bad inputs ------------------------------------------------------------------
def test_bad_operating_points(head):
    with pytest.raises(ValueError, match="p_op contains NaN"):
        linearize(head, [1.0, np.nan, 0.0, 0.0])
    with pytest.raises(ValueError, match=r"p_op must have shape \(4,\)"):
        linearize(head, [1.0, 2.0, 3.0])
    with pytest.raises(ValueError, match=r"p_op must have shape \(4,\)"):
        linearize(head, np.zeros((2, 4)))  # a batch is not an operating point
    with pytest.raises(ValueError, match="outside the valves' rated range"):
        linearize(head, [-5.0, 0.0, 0.0, 0.0])  # negative gauge pressure: u < 0 V
    x0, u0 = H.steady_state(np.zeros(4), head)
    with pytest.raises(ValueError, match="x_op contains NaN"):
        linearize(head, x_op=np.where(np.arange(15) == 3, np.nan, x0), u_op=u0)
    with pytest.raises(ValueError, match=r"x_op must have shape \(15,\)"):
        linearize(head, x_op=x0[:4], u_op=u0)
    with pytest.raises(ValueError, match="give the operating point as p_op"):
        linearize(head)
    with pytest.raises(ValueError, match="give the operating point as p_op"):
        linearize(head, x_op=x0)
    with pytest.raises(ValueError, match="not both"):
        linearize(head, np.zeros(4), x_op=x0, u_op=u0)
    with pytest.raises(TypeError, match="HeadParams or a Plant"):
        linearize("head", np.zeros(4))


def test_bad_paper_model_parameters():
    with pytest.raises(ValueError, match=r"T \(time constants.*> 0 s.*-0.26"):
        paper_model(T=(0.3, -0.26, 0.24, 0.16))
    with pytest.raises(ValueError, match=r"T \(time constants.*finite.*nan"):
        paper_model(T=(0.3, np.nan, 0.24, 0.16))
    with pytest.raises(ValueError, match=r"T \(time constants.*shape \(4,\)"):
        paper_model(T=(0.3, 0.26))
    with pytest.raises(ValueError, match=r"K \(gains\).*> 0 kPa/V"):
        paper_model(K=0.0)


def test_bad_discretisation():
    m = paper_model()
    for dt in (0.0, -0.01, np.inf, np.nan):
        with pytest.raises(ValueError, match="dt must be"):
            m.discretize(dt)
    with pytest.raises(ValueError, match="already discrete"):
        m.discretize(0.01).discretize(0.01)
    with pytest.raises(ValueError, match="unknown discretisation method"):
        m.discretize(0.01, method="euler-ish")


def test_bad_linear_model_construction():
    ok = dict(A=np.eye(2) * -1, B=np.ones((2, 1)), C=np.ones((1, 2)), D=np.zeros((1, 1)))
    with pytest.raises(ValueError, match="A must be square"):
        LinearModel(**{**ok, "A": np.ones((2, 3))})
    with pytest.raises(ValueError, match="B must have 2 rows"):
        LinearModel(**{**ok, "B": np.ones((3, 1))})
    with pytest.raises(ValueError, match="C must have 2 columns"):
        LinearModel(**{**ok, "C": np.ones((1, 3))})
    with pytest.raises(ValueError, match=r"D must have shape \(1, 1\)"):
        LinearModel(**{**ok, "D": np.zeros((2, 1))})
    with pytest.raises(ValueError, match="A contains NaN or inf"):
        LinearModel(**{**ok, "A": [[np.nan, 0.0], [0.0, -1.0]]})
    with pytest.raises(ValueError, match="dt must be 0"):
        LinearModel(**ok, dt=-1.0)
    with pytest.raises(ValueError, match="state_names must be 2"):
        LinearModel(**ok, state_names=("a",))
    with pytest.raises(ValueError, match=r"u_op must have shape \(1,\)"):
        LinearModel(**ok, u_op=[1.0, 2.0])
    with pytest.raises(ValueError, match="pole at s = 0"):
        LinearModel(**{**ok, "A": np.zeros((2, 2))}).dcgain()
    with pytest.raises(ValueError, match="omega contains NaN"):
        LinearModel(**ok).freqresp([1.0, np.nan])
