"""Tests of the interaction analysis (:mod:`mimo_cmp.analysis`).

Analytic identities (RGA row/column sums, scaling invariance, the 2x2
formulas), published textbook values, independent evaluations (numpy/scipy
SVD, python-control's ``frequency_response``) and the head itself. Every
tolerance is stated at its assertion, with the error measured when the test
was written.
"""

from __future__ import annotations

import dataclasses

import control
import matplotlib
import numpy as np
import pytest
import scipy.linalg

from mimo_cmp.analysis import (
    DEFAULT_COUPLING_THRESHOLD,
    RGA_COND_LIMIT,
    InteractionReport,
    MinConditionNumber,
    SVDResult,
    as_frequency_response,
    condition_number,
    interaction_report,
    min_condition_number,
    niederlinski_index,
    plot_rga,
    plot_singular_values,
    rga,
    rga_number,
    rga_over_frequency,
    singular_values,
)
from mimo_cmp.plants.linear import linearize, nonlinear_iosystem, paper_model
from mimo_cmp.plants.params import Plant
from mimo_cmp.units import psi_to_kpa

#: Skogestad & Postlethwaite, Multivariable Feedback Control (2005), eq. (3.93):
#: steady-state gain of the distillation column in LV configuration, (mole fraction
#: x 100) per (kmol/min).
DISTILLATION_LV = np.array([[87.8, -86.4], [108.2, -109.6]])
#: Wood & Berry (1973) binary column, steady-state gains of the published model.
WOOD_BERRY = np.array([[12.8, -18.9], [6.6, -19.4]])

OMEGA = np.logspace(-2, 3, 61)  # rad/s, 12 points per decade


def _rng(seed):
    return np.random.default_rng(seed)


def _random(rng, shape, kind):
    A = rng.normal(size=shape)
    return A + 1j * rng.normal(size=shape) if kind == "complex" else A


def _rga_2x2(G):
    """lambda_11 = 1 / (1 - g12 g21 / (g11 g22)) (Skogestad & Postlethwaite eq. 3.70)."""
    return 1.0 / (1.0 - G[0, 1] * G[1, 0] / (G[0, 0] * G[1, 1]))


@pytest.fixture(scope="module")
def head_model():
    """The default head linearised at 1 psi in every chamber (15 states, kPa/V)."""
    return linearize(Plant.default().head, psi_to_kpa([1.0, 1.0, 1.0, 1.0]))


@pytest.fixture(scope="module")
def head_report(head_model):
    return interaction_report(head_model, OMEGA)


# --- diagonal plants ---------------------------------------------------------------
@pytest.mark.parametrize(
    "G",
    [np.diag([10.0, -0.5, 3.0, 1e-3]), np.diag([1 + 2j, -3j, 0.5 - 0.1j])],
    ids=["real", "complex"],
)
def test_static_diagonal_plant_has_identity_rga(G):
    L = rga(G)
    np.testing.assert_allclose(L, np.eye(G.shape[0]), rtol=0, atol=1e-15)  # measured 0 (exact inverse)
    assert L.dtype == (complex if np.iscomplexobj(G) else float)
    assert rga_number(G) <= 1e-15
    if not np.iscomplexobj(G):
        assert niederlinski_index(G) == pytest.approx(1.0, abs=1e-15)


def test_dynamic_diagonal_plant_has_identity_rga_over_frequency():
    model = paper_model()
    L = rga_over_frequency(model, OMEGA)
    assert L.shape == (OMEGA.size, 4, 4) and np.iscomplexobj(L)
    np.testing.assert_allclose(L, np.broadcast_to(np.eye(4), L.shape), rtol=0, atol=1e-14)  # measured 0
    G = as_frequency_response(model, OMEGA)
    assert np.max(np.abs(G.imag)) > 1.0  # really complex (kPa/V), so the complex path is tested
    rn = rga_number(G)
    assert rn.shape == (OMEGA.size,) and np.max(rn) <= 1e-14
    rep = interaction_report(model, OMEGA)
    assert rep.niederlinski_steady == pytest.approx(1.0, abs=1e-14)
    assert rep.coupled_bands == () and rep.rga_number_peak <= 1e-14


# --- RGA identities ------------------------------------------------------------------
@pytest.mark.parametrize("kind", ["real", "complex"])
@pytest.mark.parametrize("n", [2, 3, 4, 6])
def test_rga_rows_and_columns_sum_to_one(n, kind):
    G = _random(_rng(10 * n + (kind == "complex")), (20, n, n), kind)  # a seeded stack of 20
    L = rga(G)
    assert L.shape == G.shape
    np.testing.assert_allclose(L.sum(axis=1), 1.0, rtol=0, atol=1e-10)  # measured < 1e-13
    np.testing.assert_allclose(L.sum(axis=2), 1.0, rtol=0, atol=1e-10)
    # the stack is computed element by element
    np.testing.assert_allclose(L[7], rga(G[7]), rtol=1e-14, atol=1e-14)


@pytest.mark.parametrize("kind", ["real", "complex"])
def test_rga_is_invariant_to_diagonal_scaling(kind):
    rng = _rng(3)
    G = _random(rng, (4, 4), kind)
    # positive and negative scalings spanning 4 decades
    d1 = rng.choice([-1.0, 1.0], 4) * 10.0 ** rng.uniform(-2, 2, 4)
    d2 = rng.choice([-1.0, 1.0], 4) * 10.0 ** rng.uniform(-2, 2, 4)
    assert np.any(d1 < 0) and np.any(d2 < 0)
    L_scaled = rga(d1[:, None] * G * d2[None, :])
    np.testing.assert_allclose(L_scaled, rga(G), rtol=1e-9, atol=1e-12)  # measured 1e-15


def test_rga_permutes_with_rows_and_columns():
    rng = _rng(4)
    G = rng.normal(size=(4, 4))
    rows, cols = rng.permutation(4), rng.permutation(4)
    assert not np.array_equal(rows, np.arange(4))
    # Lambda(G[rows][:, cols]) = Lambda(G)[rows][:, cols]
    np.testing.assert_allclose(rga(G[rows][:, cols]), rga(G)[rows][:, cols], rtol=1e-12, atol=1e-13)
    Pr, Pc = np.eye(4)[rows], np.eye(4)[:, cols]
    np.testing.assert_allclose(rga(Pr @ G @ Pc), Pr @ rga(G) @ Pc, rtol=1e-12, atol=1e-13)


@pytest.mark.parametrize("kind", ["real", "complex"])
def test_rga_2x2_formula(kind):
    G = _random(_rng(5), (50, 2, 2), kind)
    L = rga(G)
    lam = np.array([_rga_2x2(g) for g in G])
    np.testing.assert_allclose(L[:, 0, 0], lam, rtol=1e-9)  # measured 1e-15
    np.testing.assert_allclose(L[:, 1, 1], lam, rtol=1e-9)
    np.testing.assert_allclose(L[:, 0, 1], 1 - lam, rtol=1e-9, atol=1e-12)


# --- published examples -------------------------------------------------------------
def test_distillation_column_lv_published_values():
    L = rga(DISTILLATION_LV)
    # S&P eq. (3.94): lambda_11 = 35.1 (we get 35.0688)
    assert L[0, 0] == pytest.approx(35.1, abs=0.1)
    np.testing.assert_allclose(L, [[35.0688, -34.0688], [-34.0688, 35.0688]], atol=1e-4)
    # S&P section 3.3.4: gamma(G) = 197.2 / 1.39 = 141.7 (we get 141.732)
    assert condition_number(DISTILLATION_LV) == pytest.approx(141.7, abs=0.5)
    # S&P: gamma*(G) = 138.268 and ||Lambda||_sum = 138.275. (The value 70.76 sometimes quoted
    # is not the minimised condition number of this matrix: it is exactly the 2x2 closed form
    # ||Lambda||_i1 + sqrt(||Lambda||_i1^2 - 1) with ||Lambda||_i1 = 69.14, i.e. 138.27.)
    res = min_condition_number(DISTILLATION_LV)
    assert res.gamma == pytest.approx(138.268, abs=0.005)  # measured 138.26799
    assert np.sum(np.abs(L)) == pytest.approx(138.275, abs=0.005)
    # the RGA number with the diagonal pairing: 4 * (35.0688 - 1)
    assert rga_number(DISTILLATION_LV) == pytest.approx(4 * 34.0688, abs=1e-3)


def test_wood_berry_published_rga():
    L = rga(WOOD_BERRY)
    assert L[0, 0] == pytest.approx(2.01, abs=0.01)  # published 2.01; we get 2.0094
    # hand: det = 12.8 (-19.4) - (-18.9)(6.6) = -248.32 + 124.74 = -123.58;
    # N = -123.58 / (12.8 (-19.4)) = -123.58 / -248.32 = 0.49766 = 1 / lambda_11
    assert niederlinski_index(WOOD_BERRY) == pytest.approx(123.58 / 248.32, rel=1e-12)
    assert niederlinski_index(WOOD_BERRY) == pytest.approx(1 / L[0, 0], rel=1e-12)


# --- condition numbers --------------------------------------------------------------
def test_condition_number_of_known_matrices():
    assert condition_number(np.diag([10.0, 0.1])) == pytest.approx(100.0, rel=1e-14)
    Q, _ = np.linalg.qr(_rng(6).normal(size=(5, 5)))
    assert condition_number(Q) == pytest.approx(1.0, abs=1e-13)  # measured 4e-16
    U, _ = np.linalg.qr(_random(_rng(7), (3, 3), "complex"))
    assert condition_number(U) == pytest.approx(1.0, abs=1e-13)
    assert condition_number(np.array([[1.0, 2.0], [2.0, 4.0]])) == np.inf
    assert condition_number(np.zeros((2, 2))) == np.inf
    # a tall matrix: sigma_1 / sigma_2 of [[3, 0], [0, 1], [0, 0]]
    assert condition_number(np.array([[3.0, 0.0], [0.0, 1.0], [0.0, 0.0]])) == pytest.approx(3.0, rel=1e-14)
    stack = np.stack([np.diag([10.0, 0.1]), np.eye(2), np.diag([2.0, 0.0])])
    np.testing.assert_allclose(condition_number(stack), [100.0, 1.0, np.inf], rtol=1e-14)


@pytest.mark.parametrize("kind", ["real", "complex"])
def test_min_condition_number_2x2_closed_form(kind):
    # gamma* = ||Lambda||_i1 + sqrt(||Lambda||_i1^2 - 1) for 2x2 (S&P eq. A.79; Grosdidier et al. 1985)
    G = _random(_rng(8), (30, 2, 2), kind)
    res = min_condition_number(G)
    n1 = np.abs(rga(G)).sum(axis=1).max(axis=1)  # largest column sum of |Lambda|
    # the closed form loses half the digits as n1 -> 1 (sqrt of a rounding error, ~2e-8): there,
    # i.e. for a real RGA with entries in [0, 1], gamma* = 1 exactly
    one = n1 - 1 < 1e-12
    assert (0 < one.sum() < one.size) if kind == "real" else (one.sum() == 0)
    np.testing.assert_allclose(res.gamma[~one], (n1 + np.sqrt(n1**2 - 1))[~one], rtol=1e-8)  # measured 1e-15
    np.testing.assert_allclose(res.gamma[one], 1.0, rtol=0, atol=1e-12)  # measured 6e-15
    assert res.d_out.shape == (30, 2) and res.d_in.shape == (30, 2)
    assert np.all(res.gamma <= condition_number(G) * (1 + 1e-12))


def test_min_condition_number_against_brute_force_2x2():
    G = np.array([[1.0, 5.0], [0.2, 3.0]])
    res = min_condition_number(G)
    # after removing the two gauge freedoms, D_out = diag(1, e^x), D_in = diag(1, e^y)
    x = np.linspace(-5.0, 5.0, 401)  # step 0.025 in log-scale
    X, Y = np.meshgrid(x, x, indexing="ij")
    M = np.empty(X.shape + (2, 2))
    M[..., 0, 0], M[..., 0, 1] = G[0, 0], G[0, 1] * np.exp(Y)
    M[..., 1, 0], M[..., 1, 1] = G[1, 0] * np.exp(X), G[1, 1] * np.exp(X + Y)
    brute = np.min(np.linalg.cond(M))
    assert res.gamma <= brute * (1 + 1e-12)  # the optimiser beats the grid ...
    assert brute <= res.gamma * (1 + 1e-3)  # ... which comes within its resolution (measured 5e-5)


def test_min_condition_number_scalings_and_invariance():
    rng = _rng(9)
    G = rng.normal(size=(4, 4))
    res = min_condition_number(G)
    assert isinstance(res, MinConditionNumber)
    gamma, d_out, d_in = res  # unpackable
    assert np.all(d_out > 0) and np.all(d_in > 0)
    assert np.prod(d_out) == pytest.approx(1.0, rel=1e-12) and np.prod(d_in) == pytest.approx(1.0, rel=1e-12)
    # the scalings achieve gamma
    assert condition_number(d_out[:, None] * G * d_in) == pytest.approx(gamma, rel=1e-12)
    assert gamma < condition_number(G)
    # invariant to a prior diagonal scaling (also with negative signs): global optimum (convex)
    s1 = rng.choice([-1, 1], 4) * 10.0 ** rng.uniform(-2, 2, 4)
    s2 = rng.choice([-1, 1], 4) * 10.0 ** rng.uniform(-2, 2, 4)
    assert min_condition_number(s1[:, None] * G * s2).gamma == pytest.approx(gamma, rel=1e-6)  # measured 3e-14
    # the minimum lies above the RGA lower bound ||Lambda||_m - 1/gamma* ... (S&P eq. A.78), with
    # ||Lambda||_m = 2 max(||Lambda||_i1, ||Lambda||_i_inf), and below ||Lambda||_sum + 1 (a loose check)
    L = np.abs(rga(G))
    norm_m = 2 * max(L.sum(axis=0).max(), L.sum(axis=1).max())
    assert norm_m - 1 / gamma <= gamma * (1 + 1e-9)


def test_min_condition_number_of_special_matrices():
    assert min_condition_number(np.diag([100.0, 1.0, 1e-3])).gamma == pytest.approx(1.0, abs=1e-9)
    P = np.eye(3)[[2, 0, 1]]
    assert min_condition_number(P @ np.diag([5.0, -0.1, 2.0])).gamma == pytest.approx(1.0, abs=1e-9)
    sing = min_condition_number(np.array([[1.0, 2.0], [2.0, 4.0]]))
    assert sing.gamma == np.inf and np.all(sing.d_out == 1.0)


# --- singular values ----------------------------------------------------------------
@pytest.mark.parametrize("which", ["paper", "head"])
def test_singular_values_match_independent_svd(which, head_model):
    ss = (paper_model() if which == "paper" else head_model).to_statespace()
    res = singular_values(ss, OMEGA)
    assert isinstance(res, SVDResult)
    assert res.sigma.shape == (OMEGA.size, 4) and res.U.shape == (OMEGA.size, 4, 4) and res.V.shape == (OMEGA.size, 4, 4)
    np.testing.assert_array_equal(res.omega, OMEGA)
    # python-control evaluated independently: (p, m, n) -> (n, p, m)
    G = np.moveaxis(np.asarray(ss.frequency_response(OMEGA).complex), -1, 0)
    sigma_ref = np.array([scipy.linalg.svdvals(g) for g in G])
    np.testing.assert_allclose(res.sigma, sigma_ref, rtol=1e-9)  # measured 1e-15
    assert np.all(np.diff(res.sigma, axis=1) <= 0)  # descending
    eye = np.broadcast_to(np.eye(4), G.shape)
    UH = np.conj(np.swapaxes(res.U, -1, -2))
    VH = np.conj(np.swapaxes(res.V, -1, -2))
    np.testing.assert_allclose(UH @ res.U, eye, rtol=0, atol=1e-12)  # unitary; measured 1e-15
    np.testing.assert_allclose(VH @ res.V, eye, rtol=0, atol=1e-12)
    scale = np.max(np.abs(G))
    np.testing.assert_allclose(res.reconstruct(), G, rtol=0, atol=1e-12 * scale)
    np.testing.assert_allclose((res.U * res.sigma[:, None, :]) @ VH, G, rtol=0, atol=1e-12 * scale)
    # G v_i = sigma_i u_i
    np.testing.assert_allclose(G @ res.V, res.U * res.sigma[:, None, :], rtol=0, atol=1e-12 * scale)
    np.testing.assert_allclose(res.condition_number, condition_number(G), rtol=1e-12)
    np.testing.assert_array_equal(res.max_gain, res.sigma[:, 0])
    np.testing.assert_array_equal(res.min_gain, res.sigma[:, -1])
    # the LinearModel path gives the same result
    model = paper_model() if which == "paper" else head_model
    np.testing.assert_allclose(singular_values(model, OMEGA).sigma, res.sigma, rtol=1e-9)


def test_svd_result_is_frozen_and_read_only():
    res = singular_values(paper_model(), OMEGA[:3])
    with pytest.raises(dataclasses.FrozenInstanceError):
        res.sigma = None
    with pytest.raises(ValueError):
        res.sigma[0, 0] = 1.0
    static = singular_values(np.diag([3.0, 1.0]), None)
    np.testing.assert_array_equal(static.omega, [0.0])
    np.testing.assert_allclose(static.sigma, [[3.0, 1.0]])


# --- as_frequency_response ------------------------------------------------------------
def test_as_frequency_response_agrees_across_system_kinds():
    model = paper_model()
    G = as_frequency_response(model, OMEGA)
    assert G.shape == (OMEGA.size, 4, 4) and G.dtype == complex
    np.testing.assert_allclose(as_frequency_response(model.to_statespace(), OMEGA), G, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(as_frequency_response(model.transfer_matrix(), OMEGA), G, rtol=1e-10, atol=1e-12)
    # discrete: G(exp(j omega dt)), below Nyquist (pi / 0.01 = 314 rad/s)
    w = OMEGA[OMEGA < 300]
    md = model.discretize(0.01)
    np.testing.assert_allclose(as_frequency_response(md.to_statespace(), w), md.freqresp(w), rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(as_frequency_response(md, w), md.freqresp(w), rtol=0, atol=0)
    # SISO keeps its (n, 1, 1) shape; exact value 1 / (j omega + 1)
    Gs = as_frequency_response(control.tf([1.0], [1.0, 1.0]), [0.0, 1.0])
    np.testing.assert_allclose(Gs[:, 0, 0], [1.0, 1 / (1j + 1)], rtol=1e-14)
    # FRD: at its own frequencies
    frd = control.frd(model.to_statespace(), OMEGA[:5])
    np.testing.assert_allclose(as_frequency_response(frd), G[:5], rtol=1e-12)
    # arrays: static gain once (omega ignored), evaluated responses passed through
    K = np.array([[1.0, 2.0], [3.0, 4.0]])
    assert as_frequency_response(K).shape == (1, 2, 2)
    assert as_frequency_response(K, OMEGA).shape == (1, 2, 2)
    np.testing.assert_array_equal(as_frequency_response(G, OMEGA), G)


def test_as_frequency_response_rejects_bad_input(head_model):
    with pytest.raises(ValueError, match="omega .* required"):
        as_frequency_response(paper_model())
    with pytest.raises(ValueError, match=">= 0"):
        as_frequency_response(paper_model(), [-1.0, 1.0])
    with pytest.raises(ValueError, match="NaN"):
        as_frequency_response(paper_model(), [np.nan])
    with pytest.raises(TypeError, match="omega must be real"):  # complex frequencies: the wrong kind of number
        as_frequency_response(paper_model(), [1j])
    with pytest.raises(ValueError, match="shape"):
        as_frequency_response(np.ones(3))
    with pytest.raises(ValueError, match="NaN"):
        as_frequency_response(np.array([[1.0, np.nan], [0.0, 1.0]]))
    with pytest.raises(ValueError, match="frequencies"):
        as_frequency_response(np.ones((3, 2, 2)), [1.0, 2.0])
    with pytest.raises(ValueError, match="pole"):  # an integrator evaluated at omega = 0
        as_frequency_response(control.tf([1.0], [1.0, 0.0]), [0.0, 1.0])
    with pytest.raises(TypeError, match="linearise"):
        as_frequency_response(nonlinear_iosystem(Plant.default()), OMEGA)
    with pytest.raises(TypeError):
        as_frequency_response("G", OMEGA)


# --- Niederlinski ---------------------------------------------------------------------
def test_niederlinski_hand_values():
    # [[2, 1], [1, 3]]: det = 6 - 1 = 5, prod(diag) = 6 -> N = 5/6
    assert niederlinski_index([[2.0, 1.0], [1.0, 3.0]]) == pytest.approx(5 / 6, rel=1e-14)
    # [[1, 2], [3, 4]]: det = 4 - 6 = -2, prod(diag) = 4 -> N = -0.5 (diagonal pairing unstable under I control)
    assert niederlinski_index([[1.0, 2.0], [3.0, 4.0]]) == pytest.approx(-0.5, rel=1e-14)
    # 3x3, [[1, .5, 0], [0, 2, 1], [.5, 0, 4]]: det = 1 (8 - 0) - .5 (0 - .5) + 0 = 8.25, prod = 8
    G3 = [[1.0, 0.5, 0.0], [0.0, 2.0, 1.0], [0.5, 0.0, 4.0]]
    assert niederlinski_index(G3) == pytest.approx(8.25 / 8, rel=1e-14)
    # 2x2: N = 1 / lambda_11, any signs
    G = _rng(11).normal(size=(2, 2))
    assert niederlinski_index(G) == pytest.approx(1 / rga(G)[0, 0], rel=1e-12)
    assert niederlinski_index(np.array([[1.0, 1.0], [1.0, 1.0]])) == 0.0  # singular: det = 0


def test_niederlinski_rejects_bad_input():
    with pytest.raises(ValueError, match="square"):
        niederlinski_index(np.ones((3, 2)))
    with pytest.raises(ValueError, match="square"):
        niederlinski_index(np.ones((2, 2, 2)))
    with pytest.raises(ValueError, match="zero diagonal.*undefined"):
        niederlinski_index([[0.0, 1.0], [1.0, 2.0]])
    with pytest.raises(ValueError, match="NaN"):
        niederlinski_index([[1.0, np.nan], [0.0, 1.0]])
    with pytest.raises(ValueError, match="complex"):
        niederlinski_index([[1.0, 1j], [0.0, 1.0]])


# --- RGA errors, pairings, non-square ---------------------------------------------------
def test_rga_rejects_bad_input():
    with pytest.raises(ValueError, match="singular.*condition number"):
        rga([[1.0, 2.0], [2.0, 4.0]])
    with pytest.raises(ValueError, match="singular"):  # cond 1e13 > RGA_COND_LIMIT (4.5e11)
        rga(np.diag([1.0, 1e-13]))
    assert RGA_COND_LIMIT == pytest.approx(1 / (1e4 * np.finfo(float).eps))
    with pytest.raises(ValueError, match="at index 1"):
        rga(np.stack([np.eye(2), np.zeros((2, 2))]))
    with pytest.raises(ValueError, match="at omega = 0 rad/s"):  # G(0) of an integrating plant... singular
        rga_over_frequency(np.stack([np.zeros((2, 2)), np.eye(2)]), [0.0, 1.0])
    with pytest.raises(ValueError, match="NaN"):
        rga([[1.0, np.nan], [0.0, 1.0]])
    with pytest.raises(ValueError, match="inf"):
        rga([[1.0, np.inf], [0.0, 1.0]])
    for bad in (np.ones(3), np.ones((2, 2, 2, 2))):
        with pytest.raises(ValueError, match="matrix or an"):
            rga(bad)
    with pytest.raises(ValueError, match="rank|singular"):
        rga(np.array([[1.0, 2.0], [2.0, 4.0], [3.0, 6.0]]))  # 3x2 of rank 1


def test_rga_number_with_a_pairing():
    P = np.eye(3)[[1, 2, 0]]  # output i paired with input (i + 1) mod 3
    G = P @ np.diag([2.0, -1.0, 0.5])  # each output driven by one input only
    assert rga_number(G) == pytest.approx(6.0, abs=1e-14)  # |0 - 1| * 3 on the diagonal + 3 off it
    assert rga_number(G, pairing=P) == pytest.approx(0.0, abs=1e-14)
    assert niederlinski_index(G @ P.T) == pytest.approx(1.0, abs=1e-14)
    rep = interaction_report(G, None, pairing=P)
    assert rep.rga_number_steady == pytest.approx(0.0, abs=1e-14)
    assert rep.niederlinski_steady == pytest.approx(1.0, abs=1e-14)
    for bad in (np.ones((3, 3)), np.eye(2), 0.5 * np.eye(3), [[1, 1, 0], [0, 0, 1], [0, 0, 0]]):
        with pytest.raises(ValueError, match="pairing"):
            rga_number(G, pairing=bad)
    with pytest.raises(ValueError, match="square"):
        rga_number(np.ones((3, 2)))


def test_non_square_rga():
    rng = _rng(12)
    tall = rng.normal(size=(3, 2))
    L = rga(tall)
    np.testing.assert_allclose(L, tall * np.linalg.pinv(tall).T, rtol=1e-14)
    # full column rank: pinv(G) G = I, so every column sums to 1 ...
    np.testing.assert_allclose(L.sum(axis=0), 1.0, rtol=0, atol=1e-12)  # measured 1e-16
    # ... while the row sums are the diagonal of the projector G pinv(G): in [0, 1], total m = 2
    rows = L.sum(axis=1)
    np.testing.assert_allclose(rows, np.diag(tall @ np.linalg.pinv(tall)), rtol=0, atol=1e-12)
    assert np.all(rows >= -1e-12) and np.all(rows <= 1 + 1e-12)
    assert rows.sum() == pytest.approx(2.0, abs=1e-12)
    assert np.max(np.abs(rows - 1)) > 0.01  # the rows do not sum to 1
    # tall full column rank: invariant to input scaling (pinv(G D) = D^-1 pinv(G)), not to output scaling
    d = np.array([3.0, -0.2])
    np.testing.assert_allclose(rga(tall * d), L, rtol=1e-12, atol=1e-14)
    assert np.max(np.abs(rga(np.array([[5.0], [1.0], [-2.0]]) * tall) - L)) > 0.01
    # wide full row rank: every row sums to 1
    wide = rng.normal(size=(2, 3)) + 1j * rng.normal(size=(2, 3))
    np.testing.assert_allclose(rga(wide).sum(axis=1), 1.0, rtol=0, atol=1e-12)


# --- the head ----------------------------------------------------------------------------
def test_head_steady_state_rga_is_identity_but_not_over_frequency(head_model, head_report):
    rep = head_report
    assert isinstance(rep, InteractionReport)
    assert rep.steady_state_source == "DC gain"
    # the DC gain is diag(valve_gain) = 10 I kPa/V: every valve sets its own chamber at steady state
    np.testing.assert_allclose(rep.steady_state_gain, 10.0 * np.eye(4), rtol=0, atol=1e-9)  # measured 1e-14
    np.testing.assert_allclose(rep.rga_steady, np.eye(4), rtol=0, atol=1e-6)  # measured 1e-30
    np.testing.assert_allclose(rga(head_model.dcgain()), np.eye(4), rtol=0, atol=1e-6)
    assert rep.rga_number_steady < 1e-6
    assert rep.niederlinski_steady == pytest.approx(1.0, abs=1e-6)
    assert rep.condition_steady == pytest.approx(1.0, abs=1e-6)
    assert rep.min_condition_steady == pytest.approx(1.0, abs=1e-6)
    # ... but the walls and the creep couple the chambers transiently
    band = (OMEGA >= 1.0) & (OMEGA <= 100.0)
    peak = np.max(rep.rga_number[band])
    assert peak > 0.1  # brief asked > 0.01; measured 0.57 at ~20 rad/s
    assert 10.0 <= rep.omega_rga_peak <= 40.0  # measured 21.5 rad/s on this grid (21.0 on a fine one)
    assert rep.rga_number[0] < 1e-4  # 0.01 rad/s: measured 3.3e-6
    assert len(rep.coupled_bands) == 1
    lo, hi = rep.coupled_bands[0]
    assert 1.0 < lo < 5.0 and 100.0 < hi < 300.0  # measured 2.15 .. 178 rad/s on this grid
    assert rep.coupling_threshold == DEFAULT_COUPLING_THRESHOLD == 0.1
    # RGA number and the RGA agree, and the report matches the stand-alone functions
    np.testing.assert_allclose(rep.rga, rga_over_frequency(head_model, OMEGA), rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(rep.rga_number, rga_number(as_frequency_response(head_model, OMEGA)), rtol=1e-12)


def test_head_condition_numbers(head_report, head_model):
    rep = head_report
    c, g = rep.condition_number, rep.min_condition_number
    assert c.shape == g.shape == (OMEGA.size,)
    assert np.all(g <= c * (1 + 1e-9)) and np.all(g >= 1 - 1e-12)
    # measured on this grid: cond from 1.0001 (0.01 rad/s) to 3.26 (31.6 rad/s); gamma* peaks 2.06 at 21.5 rad/s
    assert c[0] == pytest.approx(1.0, abs=1e-3)
    assert 3.0 < np.max(c) < 3.5 and 10.0 < OMEGA[np.argmax(c)] < 60.0
    assert 1.9 < np.max(g) < 2.2 and 10.0 < OMEGA[np.argmax(g)] < 40.0
    # the report's warm-started optimisation along frequency equals cold starts, frequency by frequency
    G = as_frequency_response(head_model, OMEGA[::10])
    cold = np.array([min_condition_number(Gk).gamma for Gk in G])
    np.testing.assert_allclose(g[::10], cold, rtol=1e-6)  # measured 1e-15


# --- the report: fallbacks and errors ---------------------------------------------------------
def test_report_falls_back_to_lowest_frequency_without_dc_gain():
    # an integrator coupled to a lag: G(s) = [[1/s, 1/(s+1)], [0.5/(s+1), 2/(s+1)]], no finite DC gain
    s = control.tf("s")
    sys = control.combine_tf([[1 / s, 1 / (s + 1)], [0.5 / (s + 1), 2 / (s + 1)]])
    w = np.logspace(-4, 2, 13)
    rep = interaction_report(sys, w)
    assert "lowest frequency" in rep.steady_state_source
    np.testing.assert_allclose(rep.steady_state_gain, as_frequency_response(sys, w[:1])[0], rtol=1e-14)
    # as omega -> 0 the integrator dominates: Lambda -> I; at 1e-4 rad/s lambda_11 = 1 - O(omega)
    np.testing.assert_allclose(rep.rga_steady, np.eye(2), rtol=0, atol=1e-6)  # measured 1.9e-9
    assert rep.rga_steady.dtype == float
    assert np.isnan(rep.niederlinski_steady)  # no real steady-state gain: undefined
    # the same limit from the 2x2 formula on G(j 1e-4)
    assert rep.rga_steady[0, 0] == pytest.approx(_rga_2x2(rep.steady_state_gain).real, rel=1e-12)


def test_report_rejects_bad_input(head_model):
    with pytest.raises(ValueError, match="square"):
        interaction_report(np.ones((3, 2)), None)
    with pytest.raises(ValueError, match="increasing"):
        interaction_report(head_model, [1.0, 0.5])
    with pytest.raises(ValueError, match="coupling_threshold"):
        interaction_report(head_model, [1.0], coupling_threshold=0.0)
    with pytest.raises(ValueError, match="omega"):
        interaction_report(np.ones((3, 2, 2)), None)


# --- plots ----------------------------------------------------------------------------------
def test_plots_return_axes(head_report, head_model):
    import matplotlib.pyplot as plt

    assert matplotlib.get_backend().lower() == "agg"
    ax = plot_rga(head_report)
    # 4 paired elements + RGA number + threshold
    assert len(ax.get_lines()) == 6 and ax.get_xscale() == "log"
    np.testing.assert_allclose(ax.get_lines()[4].get_ydata(), head_report.rga_number)
    fig, ax2 = plt.subplots()
    assert plot_rga(head_model, OMEGA, ax=ax2) is ax2 and len(ax2.get_lines()) == 5
    svd = singular_values(head_model, OMEGA)
    ax3 = plot_singular_values(svd)
    assert len(ax3.get_lines()) == 4 and ax3.get_yscale() == "log"
    np.testing.assert_allclose(ax3.get_lines()[0].get_ydata(), svd.max_gain)
    with pytest.raises(ValueError, match="omega > 0"):
        plot_singular_values(singular_values(np.eye(2), None))
    with pytest.raises(ValueError, match="report"):
        plot_rga(head_report, OMEGA)
    with pytest.raises(TypeError):
        plot_singular_values(np.ones((3, 2)))
    plt.close("all")


# --------------------------------------------------------------------------- python-control's layout
def _two_by_two_frd(omega):
    """A 2x2 first-order system with coupling; its RGA at each frequency in closed form."""
    G = control.tf([[[2.0], [0.5]], [[1.0], [3.0]]], [[[1.0, 1.0], [0.5, 1.0]], [[2.0, 1.0], [1.0, 1.0]]])
    resp = G.frequency_response(omega)
    g = np.moveaxis(np.asarray(resp.complex), -1, 0)  # (n, 2, 2)
    lam11 = 1.0 / (1.0 - g[:, 0, 1] * g[:, 1, 0] / (g[:, 0, 0] * g[:, 1, 1]))  # Skogestad & Postlethwaite (3.56)
    return G, resp, lam11


def test_python_control_layout_is_refused_with_the_expected_one_named():
    omega = np.logspace(-1, 1, 7)
    _, resp, _ = _two_by_two_frd(omega)
    pc = np.asarray(resp.complex)  # (outputs, inputs, frequencies) = (2, 2, 7)
    assert pc.shape == (2, 2, 7)
    for f in (rga, rga_number, condition_number, min_condition_number):
        with pytest.raises(ValueError, match=r"python-control's layout \(outputs, inputs, frequencies\).*"
                                             r"\(n_omega, p, m\).*layout='control'"):
            f(pc)
    for f in (as_frequency_response, rga_over_frequency, singular_values, interaction_report):
        with pytest.raises(ValueError, match=r"sys has shape \(2, 2, 7\).*layout='control'"):
            f(pc, omega)
    with pytest.raises(ValueError, match="python-control's layout"):
        as_frequency_response(pc)  # also without frequencies


def test_python_control_layout_accepted_when_stated_or_as_the_frd():
    omega = np.logspace(-1, 1, 7)
    _, resp, lam11 = _two_by_two_frd(omega)
    pc = np.asarray(resp.complex)
    expected = np.moveaxis(pc, -1, 0)
    for L in (rga(pc, layout="control"), rga(resp), rga(expected), rga_over_frequency(pc, omega, layout="control")):
        assert L.shape == (7, 2, 2)
        # closed form of the 2x2 RGA, to rounding
        np.testing.assert_allclose(L[:, 0, 0], lam11, rtol=1e-12)
        np.testing.assert_allclose(L[:, 0, 1], 1.0 - lam11, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(condition_number(resp), condition_number(expected), rtol=1e-13)
    np.testing.assert_allclose(singular_values(pc, omega, layout="control").sigma,
                               singular_values(expected, omega).sigma, rtol=1e-13)


def test_a_true_frequency_first_stack_of_that_shape_is_read_when_confirmed():
    # 2 frequencies of a 2x3 system has the shape python-control gives a 2x2 system at 3 frequencies
    G = np.stack([np.array([[1.0, 0.0, 0.5], [0.0, 1.0, 0.5]]), np.array([[2.0, 0.1, 0.0], [0.0, 1.0, 1.0]])])
    with pytest.raises(ValueError, match="layout='frequency_first'"):
        rga(G)
    L = rga(G, layout="frequency_first")
    assert L.shape == (2, 2, 3)
    np.testing.assert_allclose(L.sum(axis=2), 1.0, atol=1e-12)  # wide full-row-rank G: every row sums to 1
    with pytest.raises(ValueError, match="layout must be one of"):
        rga(G, layout="pc")


def test_systems_and_booleans_are_not_gains():
    with pytest.raises(TypeError, match=r"StateSpace, not a gain.*rga_over_frequency"):
        rga(paper_model().to_statespace())
    with pytest.raises(TypeError, match="G must be a numeric array"):
        rga(np.eye(2, dtype=bool))
    G = np.array([[2.0, 0.5], [0.1, 1.0]])
    assert rga_number(G, pairing=np.eye(2, dtype=bool)) == rga_number(G, pairing=np.eye(2))  # a 0/1 mask
