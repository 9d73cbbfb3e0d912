"""Exact checks of the decouplers and the SVD controller (analytic answers are known)."""

import numpy as np
import pytest

from mimo_cmp.controllers.decoupling import (
    DYNAMIC_KINDS,
    DynamicDecoupler,
    Precompensator,
    StaticDecoupler,
    discrete_design_model,
    dynamic_precompensator,
    series,
)
from mimo_cmp.controllers.svd import SVDController, svd_design
from mimo_cmp.plants.linear import LinearModel, linearize, paper_model
from mimo_cmp.units import psi_to_kpa

DT = 0.01
OMEGAS = np.array([0.0, 0.3, 3.0, 10.0, 30.0, 100.0])


def _offdiag_ratio(F):
    """Largest |off-diagonal| over largest |diagonal|, over frequencies."""
    eye = np.eye(F.shape[-1], dtype=bool)
    return np.abs(F[:, ~eye]).max() / np.abs(F[:, eye]).max()


@pytest.fixture(scope="module")
def static_plant():
    """A constant-gain, strongly coupled 4x4 plant (kPa/V) as a LinearModel with a dummy state."""
    G = np.array([[10.0, 3.0, 0.5, 0.1],
                  [2.5, 9.0, 3.5, 0.4],
                  [0.3, 3.0, 9.5, 4.0],
                  [0.1, 0.6, 3.0, 8.0]])
    return LinearModel(A=[[-1.0]], B=np.zeros((1, 4)), C=np.zeros((4, 1)), D=G), G


@pytest.fixture(scope="module")
def head_models(default_plant):
    h = default_plant.head
    return {
        "lin_1.5psi": linearize(h, psi_to_kpa([1.5] * 4)),
        "lin_profile_mid": linearize(h, psi_to_kpa([1.75, 1.25, 1.75, 1.25])),
        "lin_perturbed": linearize(h.replace(wall_max=h.wall_max * 1.3, volume=h.volume * 0.9),
                                   psi_to_kpa([1.0] * 4)),
    }


@pytest.mark.parametrize("omega_c", [None, 5.0], ids=["steady_state", "crossover"])
def test_static_decoupler_on_static_plant_is_diagonal(static_plant, omega_c):
    model, G = static_plant
    c = StaticDecoupler(omega_c=omega_c).design(model)
    L = c.loop_transfer(model, OMEGAS)
    assert _offdiag_ratio(L) < 1e-12
    np.testing.assert_allclose(np.diagonal(L, axis1=1, axis2=2).real, 1.0, atol=1e-12)  # unit loop gains


@pytest.mark.parametrize("omega", [None, 5.0], ids=["steady_state", "frequency"])
def test_svd_on_static_plant_is_diagonal(static_plant, omega):
    model, G = static_plant
    c = SVDController(omega=omega).design(model)
    L = c.loop_transfer(model, OMEGAS)
    assert _offdiag_ratio(L) < 1e-12
    np.testing.assert_allclose(np.abs(np.diagonal(L, axis1=1, axis2=2)), 1.0, atol=1e-12)
    s = np.linalg.svd(G, compute_uv=False)
    np.testing.assert_allclose(c.sigma, s, rtol=1e-12)


@pytest.mark.parametrize("shape", [(4, 3), (3, 5)], ids=["tall", "wide"])
def test_svd_design_non_square(shape):
    G = np.random.default_rng(0).normal(size=shape)
    W, P, s = svd_design(G)
    k = min(shape)
    assert W.shape == (k, shape[0]) and P.shape == (shape[1], k)
    np.testing.assert_allclose(W @ G @ P, np.eye(k), atol=1e-12)


@pytest.mark.parametrize("kind", DYNAMIC_KINDS)
@pytest.mark.parametrize("which", ["lin_1.5psi", "lin_profile_mid", "lin_perturbed"])
def test_dynamic_decoupler_on_own_model_is_diagonal(head_models, kind, which):
    model = head_models[which]
    c = DynamicDecoupler(kind=kind).design(model)
    F = c.loop_transfer(model, OMEGAS)
    assert _offdiag_ratio(F) < 1e-9
    np.testing.assert_allclose(np.diag(c.decoupled.dcgain()), 1.0, atol=1e-9)
    # without decoupling the same model is visibly coupled
    raw = discrete_design_model(model, DT).freqresp(OMEGAS)
    assert _offdiag_ratio(raw) > 1e-2


@pytest.mark.parametrize("kind", DYNAMIC_KINDS)
def test_dynamic_decoupler_time_domain(head_models, kind):
    """Step the precompensator's own update (as the controller runs it) into the discrete model."""
    model = head_models["lin_1.5psi"]
    md = discrete_design_model(model, DT)
    c = DynamicDecoupler(kind=kind).design(model)
    pre = c.pre
    n = 200
    for j in range(4):
        X = np.zeros(pre.n_states)
        x = np.zeros(md.n_states)
        v = np.zeros(4)
        v[j] = 1.0
        y = np.empty((n, 4))
        for k in range(n):
            y[k] = md.C @ x
            u = pre.Cx @ X + pre.Dv @ v
            X = pre.A @ X + pre.Bv @ v + pre.Bu @ u
            x = md.A @ x + md.B @ u
        others = [i for i in range(4) if i != j]
        assert np.abs(y[:, others]).max() < 1e-9 * np.abs(y[:, j]).max()
        assert y[-1, j] == pytest.approx(1.0, abs=0.05)  # unit-gain loop, nearly settled after 2 s


def test_decouplers_of_a_diagonal_model_are_diagonal():
    model = paper_model()
    for kind in DYNAMIC_KINDS:
        c = DynamicDecoupler(kind=kind).design(model)
        M = c.pre.dcgain()
        np.testing.assert_allclose(M, np.eye(4) / 10.0, atol=1e-12)
    c = StaticDecoupler().design(model)
    np.testing.assert_allclose(c.pre.Dv, np.eye(4) / 10.0, atol=1e-12)


def test_head_static_decoupler_is_diagonal(head_models, default_plant):
    """The head's steady-state gain is diag(K / (1 + R leak)), just under 10 kPa/V (each valve feeds its
    chamber's leak): the static decoupler is its inverse, diagonal."""
    h = default_plant.head
    c = StaticDecoupler().design(head_models["lin_1.5psi"])
    np.testing.assert_allclose(c.pre.Dv, np.diag((1.0 + h.resistance * h.leak) / h.valve_gain), atol=1e-9)
    cw = StaticDecoupler(omega_c=5.0).design(head_models["lin_1.5psi"])
    off = cw.pre.Dv[~np.eye(4, dtype=bool)]
    assert np.abs(off).max() > 1e-3  # the crossover variant does act on the coupling


def _nmp_model():
    """A diagonal plant whose first element (1 - s) / ((s + 1)(0.5 s + 1)) has a zero at s = +1."""
    import control

    elems = [control.tf([-1.0, 1.0], [0.5, 1.5, 1.0])] + [control.tf([1.0], [0.2, 1.0])] * 3
    ss = [control.ss(e) for e in elems]
    A = np.zeros((0, 0))
    B = np.zeros((0, 4))
    C = np.zeros((4, 0))
    for i, s in enumerate(ss):
        n0, ni = A.shape[0], s.A.shape[0]
        A = np.block([[A, np.zeros((n0, ni))], [np.zeros((ni, n0)), s.A]])
        Bi = np.zeros((ni, 4))
        Bi[:, i] = s.B[:, 0]
        B = np.vstack([B, Bi])
        Ci = np.zeros((4, ni))
        Ci[i] = s.C[0]
        C = np.hstack([C, Ci])
    return LinearModel(A=A, B=B, C=C, D=np.zeros((4, 4)))


@pytest.mark.parametrize("kind", DYNAMIC_KINDS)
def test_unrealisable_decoupler_says_why(kind):
    with pytest.raises(ValueError, match="not realisable"):
        dynamic_precompensator(_nmp_model(), DT, kind)


def test_series_of_static_precompensator():
    model = paper_model()
    md = discrete_design_model(model, DT)
    S = series(md, Precompensator.static(np.eye(4) * 0.1))
    np.testing.assert_allclose(S.dcgain(), np.eye(4), atol=1e-12)


def test_anti_windup_integrators_do_not_wind_up(head_models):
    """Held at a saturating error, the loops do not integrate; back at the set value the command leaves the limit."""
    c = DynamicDecoupler(kind="inverted", kp=8.0, ki=5.0, separation=10.0, separation_abs=100.0)
    c.design(head_models["lin_1.5psi"])
    c.reset(y0=np.zeros(4), u0=np.zeros(4))
    r = np.full(4, 90.0)
    for _ in range(300):
        u = c.step(np.zeros(4), r)
        assert np.all(u <= c.u_max)
    assert np.all(c.info.saturated)
    assert not np.any(c.info.integrating)  # the band is wide open: only anti-windup stops integration
    u = c.step(r, r)  # at the set value: the demand is the frozen integrator only
    assert np.all(u < c.u_max)
