"""Profile control on one wafer: least squares, truncated SVD, the constrained QP and its flags."""

import itertools

import numpy as np
import pytest

from mimo_cmp.units import psi_to_kpa
from mimo_cmp.wafer import profile as pf
from mimo_cmp.wafer.cascade import long_polish
from mimo_cmp.wafer.metrology import MetrologyGrid
from mimo_cmp.wafer.removal import PrestonModel

GRID = MetrologyGrid.equal_area()
A = PrestonModel().rate_matrix(GRID.radii_mm)
T_EFF = float(long_polish().recipe(np.zeros(4)).dose_weights()[0])
G = A * T_EFF


def _problem(incoming, final=500.0, **kw):
    target, flags = pf.removal_target(incoming, final, GRID.n)
    return pf.ProfileProblem(G, target, GRID.weights, flags=flags, **kw)


def _random_targets(n, seed=0):
    """Incoming profiles from gentle to wild: some need the bounds, some the wall limit."""
    rng = np.random.default_rng(seed)
    rho = GRID.radii_mm / 150.0
    basis = np.stack([np.ones_like(rho), rho**2, rho**4, rho**8, np.cos(2 * np.pi * rho)])
    out = []
    for k in range(n):
        scale = [5.0, 30.0, 120.0][k % 3]
        out.append(1000.0 + rng.normal(0, scale, basis.shape[0]) @ basis + 300.0 * (k % 5 == 4))
    return out


def _active_set_solve(problem):
    """Independent exact solve: enumerate the active sets of the 14 inequalities (KKT check)."""
    H, g, _ = problem.quadratic()
    lim = problem.limits
    D = pf.wall_difference_matrix()
    C = np.vstack([np.eye(4), -np.eye(4), D, -D])  # C p <= d
    d = np.concatenate([lim.p_max_kpa, -lim.p_min_kpa, np.full(3, lim.dp_max_kpa), np.full(3, lim.dp_max_kpa)])
    best = None
    for k in range(5):
        for act in itertools.combinations(range(C.shape[0]), k):
            Ca = C[list(act)]
            K = np.block([[H, Ca.T], [Ca, np.zeros((k, k))]])
            try:
                sol = np.linalg.solve(K, np.concatenate([-g, d[list(act)]]))
            except np.linalg.LinAlgError:
                continue
            p, lam = sol[:4], sol[4:]
            if np.all(C @ p <= d + 1e-9) and np.all(lam >= -1e-9):
                f = problem.objective(p)
                if best is None or f < best[1] - 1e-12:
                    best = (p, f)
    return best[0]


def _cvxpy_solve(problem):
    cp = pytest.importorskip("cvxpy")
    lim = problem.limits
    p = cp.Variable(4)
    H, g, c = problem.quadratic()
    L = np.linalg.cholesky(0.5 * (H + H.T) / 2 + 1e-14 * np.eye(4))  # H / 2 = L L^T
    obj = cp.Minimize(cp.sum_squares(L.T @ p) + g @ p)
    cons = [p >= lim.p_min_kpa, p <= lim.p_max_kpa, cp.abs(pf.wall_difference_matrix() @ p) <= lim.dp_max_kpa]
    cp.Problem(obj, cons).solve(solver="CLARABEL", tol_gap_abs=1e-12, tol_gap_rel=1e-12, tol_feas=1e-12,
                                tol_ktratio=1e-10, max_iter=200)
    return np.asarray(p.value)


def test_truncated_svd_at_full_rank_equals_least_squares():
    for inc in _random_targets(12):
        prob = _problem(inc)
        ls = pf.solve_ls(prob)
        for ref in (None, psi_to_kpa(np.array([0.7, 2.0, 1.1, 2.9]))):
            full = pf.solve_tsvd(prob, rank=4, p_ref=ref)
            np.testing.assert_allclose(full.pressures_kpa, ls.pressures_kpa, rtol=1e-10, atol=1e-10)
        assert pf.solve_tsvd(prob, rcond=1e-6).rank == 4
        # fewer directions can only fit worse
        assert pf.solve_tsvd(prob, rank=3).rms_residual_nm >= ls.rms_residual_nm - 1e-12


@pytest.mark.parametrize("k", range(15))
def test_qp_agrees_with_two_independent_solves(k):
    prob = _problem(_random_targets(15, seed=1)[k])
    qp = pf.solve_qp(prob)
    exact = _active_set_solve(prob)
    np.testing.assert_allclose(qp.pressures_kpa, exact, atol=1e-6, rtol=0)
    np.testing.assert_allclose(qp.pressures_kpa, _cvxpy_solve(prob), atol=1e-6, rtol=0)
    assert not prob.limits.violations(qp.pressures_kpa, tol=1e-7)
    assert qp.solver["kkt_stationarity"] < 1e-5 * max(1.0, np.abs(prob.quadratic()[1]).max())


def test_the_random_cases_exercise_the_constraints():
    active = [bool(pf.solve_qp(_problem(inc)).flags) for inc in _random_targets(15, seed=1)]
    assert 3 <= sum(active) <= 12  # some with active limits, some without


def test_qp_never_has_a_higher_objective_than_clipped_least_squares():
    box_only = pf.PressureLimits(dp_max_kpa=np.inf)
    n_compared = 0
    for inc in _random_targets(30, seed=2):
        for limits in (box_only, pf.PressureLimits()):
            prob = _problem(inc, limits=limits)
            qp = pf.solve_qp(prob)
            clipped = limits.clip(pf.solve_ls(prob).pressures_kpa)
            if not limits.violations(clipped):  # the clipped answer is admissible: the QP must do as well
                assert qp.objective <= prob.objective(clipped) + 1e-9 * max(1.0, qp.objective)
                n_compared += 1
            # and always as well as the admissible point closest to least squares (its projection)
            proj = pf.solve_qp(pf.ProfileProblem(np.eye(4), pf.solve_ls(prob).pressures_kpa, limits=limits,
                                                 smoothness=0.0)).pressures_kpa
            assert not limits.violations(proj, tol=1e-7)
            assert qp.objective <= prob.objective(proj) + 1e-9 * max(1.0, qp.objective)
    assert n_compared >= 30  # every box-only case and some full ones


def test_reachable_targets_are_reached_and_unreachable_ones_flagged():
    flat = np.full(GRID.n, 1000.0)
    ok = pf.solve_qp(_problem(flat))
    assert ok.status == "optimal" and ok.reachable and not ok.flags
    # a target thicker than the incoming film: negative removal asked
    neg = pf.solve_qp(_problem(flat, final=np.where(GRID.radii_mm > 140, 1010.0, 500.0)))
    assert neg.status == "closest_achievable" and not neg.reachable
    assert any("negative removal" in f for f in neg.flags)
    # a step inside zone 1: outside the reach of four zones
    step = pf.solve_qp(_problem(flat + np.where(GRID.radii_mm < 60, 40.0, 0.0)))
    assert step.status == "closest_achievable" and any("outside the reach" in f for f in step.flags)
    # more removal than 3 psi gives: the bound is active, the answer is clipped there and flagged
    hard = pf.solve_qp(_problem(flat + 600.0))
    assert hard.status == "closest_achievable" and any("p_max" in f for f in hard.flags)
    assert np.all(hard.pressures_kpa <= psi_to_kpa(3.0) + 1e-7)
    ls = pf.solve_ls(_problem(flat + 600.0))
    assert ls.status == "violates_limits" and any("above p_max" in f for f in ls.flags)


def test_bad_input_names_the_parameter():
    with pytest.raises(ValueError, match="incoming_nm must have 49 values"):
        pf.removal_target(np.full(48, 1000.0), 500.0, GRID.n)
    with pytest.raises(ValueError, match="incoming_nm must be >= 0"):
        pf.removal_target(np.r_[-1.0, np.full(48, 1000.0)], 500.0, GRID.n)
    with pytest.raises(ValueError, match="final_nm"):
        pf.removal_target(np.full(49, 1000.0), -5.0, GRID.n)
    with pytest.raises(ValueError, match="target must have 49"):
        pf.ProfileProblem(G, np.ones(10))
    with pytest.raises(ValueError, match="gain"):
        pf.ProfileProblem(np.ones((49, 3)), np.ones(49))
    with pytest.raises(ValueError, match="no pressures satisfy"):
        pf.PressureLimits(p_min_kpa=[1.0, 1.0, 10.0, 1.0], p_max_kpa=[2.0, 2.0, 12.0, 2.0], dp_max_kpa=3.0)
    with pytest.raises(ValueError, match="p_max_kpa"):
        pf.PressureLimits(p_min_kpa=5.0, p_max_kpa=4.0)
    with pytest.raises(ValueError, match="rank"):
        pf.solve_tsvd(_problem(np.full(49, 1000.0)), rank=5)
    with pytest.raises(TypeError, match="smoothness"):
        pf.ProfileProblem(G, np.ones(49), smoothness="1")


def test_map_svd_directions():
    m = pf.map_svd(G, GRID.weights)
    assert np.all(np.diff(m.sigma) < 0) and m.condition_number == pytest.approx(m.sigma[0] / m.sigma[-1])
    np.testing.assert_allclose(m.V.T @ m.V, np.eye(4), atol=1e-12)
    np.testing.assert_allclose(m.shapes, G @ m.V, rtol=1e-12)
    sw = np.sqrt(GRID.weights)[:, None]
    np.testing.assert_allclose(np.linalg.norm(sw * m.shapes, axis=0), m.sigma, rtol=1e-12)
    # the weakest direction is the narrow edge zone
    assert np.argmax(np.abs(m.V[:, -1])) == 3


def test_a_given_recipe_is_judged_like_an_answer():
    prob = _problem(np.full(GRID.n, 1000.0) + 600.0)
    ls = pf.solve_ls(prob)
    given = pf.evaluate(prob, ls.pressures_kpa, "mine")
    assert given.method == "mine" and given.status == "violates_limits" == ls.status
    assert given.objective == pytest.approx(ls.objective, rel=1e-14) and given.flags == ls.flags
    uni = pf.evaluate(prob, pf.uniform_pressure(prob))
    assert GRID.weights @ uni.residual_nm == pytest.approx(0.0, abs=1e-9)  # the right mean removal
    with pytest.raises(ValueError, match="p_kpa"):
        pf.evaluate(prob, [1.0, 2.0])
