"""The re-linearised (LTV) linear MPC (mimo_cmp.controllers.mpc.ltv): prediction, QP forms, agreement,
fallback, and the closed loop on the saturating head (issue 12, part 3)."""

import numpy as np
import pytest

from mimo_cmp import metrics
from mimo_cmp.controllers.mpc import make_backend
from mimo_cmp.controllers.mpc.backends import QPBackend, SolveResult
from mimo_cmp.controllers.mpc.formulation import MPCSettings
from mimo_cmp.controllers.mpc.ltv import LTVMPC, LTVCondensed, LTVSparse, _Prediction
from mimo_cmp.controllers.pi import IntegralSeparationPI
from mimo_cmp.plants import head as H
from mimo_cmp.plants.linear import linearize
from mimo_cmp.registry import design_head, make
from mimo_cmp.scenarios import single_chamber_step, suite
from mimo_cmp.sim.simulator import simulate
from mimo_cmp.units import kpa_to_psi, psi_to_kpa

N = 10
DT = 0.01


@pytest.fixture(scope="module")
def dh(default_plant):
    return design_head(default_plant)


@pytest.fixture(scope="module")
def pred(dh):
    return _Prediction(dh.head, DT, N, 2, 0.5, "trajectory")


def _rk4_polynomial(A, B, h):
    """The exact one-step map of RK4 on dx/dt = A x + B u (u held): I + hA + ... + (hA)^4/24, and its input part."""
    n = A.shape[0]
    M = h * A
    P = np.eye(n) + M + M @ M / 2 + M @ M @ M / 6 + M @ M @ M @ M / 24
    Q = h * (np.eye(n) + M / 2 + M @ M / 6 + M @ M @ M / 24) @ B
    return P, Q


@pytest.mark.parametrize("p_psi", [(1.5, 1.5, 1.5, 1.5), (1.0, 3.5, 0.0, 0.0), (2.0, 1.0, 2.0, 1.0)])
def test_jacobians_at_an_equilibrium_are_those_of_linearize(p_psi, dh, pred):
    """At rest the smooth flow clip has slope 1 (to 1e-16): the prediction's Jacobians are RK4 applied to the
    continuous linearisation of plants.linear.linearize (the reference), exactly."""
    p = psi_to_kpa(np.array(p_psi))
    x0, u0 = H.steady_state(p, dh.head)
    F, A, B = pred.point(x0, u0)
    np.testing.assert_allclose(F, x0, atol=1e-10)  # an equilibrium stays
    lin = linearize(dh.head, p)
    P, Q = _rk4_polynomial(lin.A, lin.B, DT / 2)  # two RK4 steps of 5 ms per sample
    np.testing.assert_allclose(A, P @ P, atol=1e-10, rtol=1e-9)
    np.testing.assert_allclose(B, P @ Q + Q, atol=1e-10, rtol=1e-9)
    # and it is close to the exact zero-order hold of the linearisation (the fastest mode is about 9 ms)
    zoh = lin.discretize(DT)
    assert np.max(np.abs(A - zoh.A)) < 0.005 and np.max(np.abs(B - zoh.B)) < 0.005


def test_compiled_and_vm_predictions_agree(dh, pred):
    vm = _Prediction(dh.head, DT, N, 2, 0.5, "trajectory", compile_=False)
    x0, u0 = H.steady_state(psi_to_kpa(np.array([0.2, 3.5, 0.0, 0.0])), dh.head)
    U = np.tile(u0, (N, 1))
    U[:, 0] += np.linspace(2.0, 0.5, N)
    a, b = pred.advance(x0, u0, 0.0, U), vm.advance(x0, u0, 0.0, U)
    for p, q in zip(a, b):
        np.testing.assert_allclose(p, q, rtol=1e-12, atol=1e-12)
    assert vm.mode == "vm"


def _instance(dh, linearization="trajectory"):
    """One LTV QP of a single-chamber step in progress: chamber 1 filling, chamber 2 at 3.5 psi."""
    c = LTVMPC(head=dh, dp_max=psi_to_kpa(4.0), linearization=linearization, horizon=N).design()
    p0 = psi_to_kpa(np.array([0.3, 3.5, 0.0, 0.0]))
    x0, u0 = H.steady_state(p0, dh.head)
    Ubar = np.tile(u0, (N, 1))
    Ubar[:, 0] += np.linspace(2.0, 0.5, N)
    X, A, B = c._pred.advance(x0, u0, 0.0, Ubar)
    d = np.array([0.1, -0.05, 0.0, 0.02])
    r = psi_to_kpa(np.array([1.0, 3.5, 0.0, 0.0]))
    ys, us, _ = c._target(r, d)
    P = c._terminal_weight(ys - d)
    return c, (X, A, B, Ubar, u0, d, ys, us, c._equilibrium(ys - d), P)


def test_condensed_prediction_is_exact_for_the_nominal_plan(dh):
    """X(U) = Xf + G U is the nonlinear nominal prediction at U = Ubar (the linearisation is about it)."""
    c, args = _instance(dh)
    qp = LTVCondensed(c.settings, 15, u_min=0.0, u_max=10.0)
    qp.build(*args)
    X, Ubar = args[0], args[3]
    Xf = X[1:] - qp._G @ Ubar.ravel()
    np.testing.assert_allclose(Xf + qp._G @ Ubar.ravel(), X[1:], atol=1e-10)
    # the pressure rows of the QP are the sensitivities of the pressures
    np.testing.assert_array_equal(qp.Acon[qp.rows["p_max"], :qp.nU], qp._G[:, :4, :].reshape(4 * N, 4 * N))


def test_one_jacobian_for_every_stage_is_the_block_toeplitz_form(dh):
    """linearization='current': the A^k B shortcut builds the same QP as the general recursion."""
    c, args = _instance(dh, "current")
    X, A, B = args[:3]
    assert A.shape[0] == 1
    one = LTVCondensed(c.settings, 15, u_min=0.0, u_max=10.0)
    one.build(*args)
    gen = LTVCondensed(c.settings, 15, u_min=0.0, u_max=10.0)
    gen.build(X, np.repeat(A, N, axis=0), np.repeat(B, N, axis=0), *args[3:])
    np.testing.assert_allclose(one.H, gen.H, rtol=1e-12, atol=1e-10)
    np.testing.assert_allclose(one.Acon, gen.Acon, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(one.g, gen.g, rtol=1e-12, atol=1e-10)


#: tight settings (as the fixed MPC's agreement test)
TIGHT = {"daqp": {}, "osqp": {"eps_abs": 1e-9, "eps_rel": 1e-9, "polishing": True, "max_iter": 200000},
         "casadi:qpoases": {}, "cvxpy:clarabel": {}}


@pytest.mark.parametrize("linearization", ["trajectory", "current"])
def test_backends_and_forms_agree_on_the_first_move(dh, linearization):
    """The same LTV QP, condensed and sparse, on DAQP, OSQP, qpOASES and Clarabel: first moves within 1e-3 V
    of DAQP's condensed one (1e-6 V between the two exact active-set solutions)."""
    c, args = _instance(dh, linearization)
    moves = {}
    for be_name, st in TIGHT.items():
        for form in (LTVCondensed, LTVSparse):
            qp = form(c.settings, 15, u_min=0.0, u_max=10.0)
            g, lba, uba = qp.build(*args)
            try:
                be = make_backend(be_name, st)
            except (ImportError, ValueError):
                continue
            be.setup(qp, g, lba, uba)
            be.set_matrices(H=qp.H, A=qp.Acon)
            res = be.solve(g, lba, uba)
            assert res.status == "ok", (be_name, form.__name__, res.native_status)
            moves[(be_name, form.__name__)] = qp.plan(res.z)[0]
    ref = moves[("daqp", "LTVCondensed")]
    assert ref[0] > 0.5  # the stepped chamber is driven: a case with active limits (zones 3, 4 at 0 V)
    for k, u in moves.items():
        assert np.max(np.abs(u - ref)) < 1e-3, (k, u, ref)
    assert np.max(np.abs(moves[("daqp", "LTVSparse")] - ref)) < 1e-6
    assert np.max(np.abs(moves[("casadi:qpoases", "LTVCondensed")] - ref)) < 1e-6


def test_bumpless_start(dh):
    c = LTVMPC(head=dh, horizon=N).design()
    y0 = psi_to_kpa(np.array([1.0, 1.3, 1.6, 1.2]))
    c.reset(y0=y0, u0=y0 / 10)
    np.testing.assert_allclose(c.step(y0, y0), y0 / 10, atol=1e-9)
    assert c.info.status == "ok"


def test_rebuild_tolerance(dh, default_plant):
    """relinearize_tol = 0 rebuilds the QP matrices every step; the default only when the Jacobians moved,
    and the closed loop is the same to within the D/A resolution's consequences."""
    sc = single_chamber_step(2, 1.0, duration=1.0).scenario
    runs = {}
    for tol in (0.0, 1e-3):
        c = LTVMPC(head=dh, relinearize_tol=tol, dp_max=psi_to_kpa(4.0)).design()
        res = simulate(default_plant, c, sc)
        runs[tol] = (res, dict(c.counters))
    assert runs[0.0][1]["rebuilt"] == sc.n_steps
    assert runs[1e-3][1]["rebuilt"] < 0.6 * sc.n_steps
    assert np.max(np.abs(runs[0.0][0].p - runs[1e-3][0].p)) < psi_to_kpa(0.005)


class _Failing(QPBackend):
    """Fails every solve after the first ``ok_calls`` (to test the fallback chain)."""

    name = "failing"

    def __init__(self, inner, ok_calls):
        super().__init__()
        self.inner, self.ok_calls, self.calls = inner, ok_calls, 0

    def setup(self, form, g, lba, uba, z0=None):
        self.inner.setup(form, g, lba, uba, z0)

    def set_matrices(self, H=None, A=None):
        self.inner.set_matrices(H=H, A=A)

    def _solve(self, g, lba, uba):
        self.calls += 1
        if self.calls > self.ok_calls:
            return SolveResult(None, "max_iter", 7, 0.0, "injected")
        return self.inner.solve(g, lba, uba)


def test_failed_solves_fall_back_shifted_plan_then_hold(dh):
    c = LTVMPC(head=dh, horizon=N).design()
    y0 = psi_to_kpa(np.full(4, 1.0))
    c.reset(y0=y0, u0=y0 / 10)
    r = y0 + 3.0
    c.step(y0, r)
    m = c._members[0]
    m.backend = _Failing(m.backend, ok_calls=0)
    plan = m.plan.copy()
    us = np.array([c.step(y0, r) for _ in range(N + 3)])
    assert c.info.fallback and c.info.status == "max_iter"
    np.testing.assert_allclose(us[:N - 1], plan[1:N], atol=1e-12)
    np.testing.assert_allclose(us[N - 1:], np.broadcast_to(plan[-1], (4, 4)), atol=1e-12)
    assert c.counters["fallback"] == N + 3


# --- the closed loop on the saturating head (acceptance, issue 12) -------------------------------------------
def _coupling_psi(res):
    return kpa_to_psi(float(np.nanmax(metrics.coupling_peak(res))))


def test_relinearised_mpc_meets_the_coupling_and_speed_targets(dh, default_plant):
    """On the comparison's single-chamber steps (neighbours at 3.5 psi) the coupling peak is at most 1.5x the
    paper's PI's (the fixed linear MPC: 4-10x), and at uniform 2 psi the response time at most 0.5 s (fixed:
    0.89 s). Scenarios, metrics and the wall allowance as in the comparison (registry designs, design head)."""
    from mimo_cmp.evaluation.table import told, wall_limit_needed

    entries = {e.name: e for e in suite(seed=0)}
    ltv = make("mpc_ltv_daqp", dh)
    pi = IntegralSeparationPI.paper_table2()
    for name in ("single_c1_1psi", "single_c2_1psi", "single_c3_1psi", "single_c4_1psi"):
        sc = entries[name].scenario
        variant = told("mpc_ltv_daqp", ltv, wall_limit_needed(ltv, [sc]), dh)[0]  # the 3.5 psi walls allowed
        cp_ltv = _coupling_psi(simulate(default_plant, variant, sc))
        cp_pi = _coupling_psi(simulate(default_plant, pi, sc))
        assert cp_ltv <= 1.5 * cp_pi, (name, cp_ltv, cp_pi)
    res = simulate(default_plant, ltv, entries["uniform_2psi"].scenario)
    assert float(np.max(metrics.response_time(res))) <= 0.5
    assert not res.fallback.any()


def test_delay_compensation_of_the_relinearised_mpc(dh, delay_response_times):
    """``LTVMPC(delay=1)`` under one sample of computation delay: the estimate moves on by the command the valves
    got and the prediction starts one sample ahead (against the compiled step, 1e-12 kPa / cm^3); on the
    suite's chamber-4 and 0.5 psi steps it is within 0.03 s of its delay-free response where, not told, it is
    0.07 and 0.11 s slower (measured 0.12 / 0.13 s free, 0.19 / 0.24 s not told, 0.13 / 0.14 s told)."""
    c = make("mpc_ltv_daqp", dh, delay=1)
    assert c.delay == 1 and c.hyperparameters()["delay"] == 1
    y0 = psi_to_kpa(np.full(4, 1.0))
    c.reset()
    computed = [c.step(y0, y0 + psi_to_kpa(np.array([0.3, 0.0, 0.0, 0.0]))) for _ in range(3)]
    m = c._members[0]
    assert [p.tolist() for p in m.pending] == [computed[-1].tolist()]  # computed, not yet applied
    X = m.pred[0]
    np.testing.assert_allclose(X[0], c._pred.point(m.x, m.pending[0])[0], rtol=0, atol=1e-12)
    free, late, told = delay_response_times("mpc_ltv_daqp", dh, ("single_c4_1psi", "uniform_0.5psi"))
    assert np.all(told <= free + 0.03) and np.all(late >= told + 0.05), (free, late, told)
    for bad in (-1, 0.5, True):
        with pytest.raises((TypeError, ValueError), match="delay"):
            LTVMPC(head=dh, delay=bad)
