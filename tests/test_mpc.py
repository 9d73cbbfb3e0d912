"""Linear MPC (mimo_cmp.controllers.mpc): formulation, backends, offset-free tracking,
differential-pressure limit, failure handling, contract behaviour."""

import numpy as np
import pytest

from mimo_cmp import metrics
from mimo_cmp.controllers.mpc import (
    MPC,
    MPCFormulation,
    MPCSettings,
    SparseForm,
    make_backend,
)
from mimo_cmp.controllers.mpc.backends import QPBackend, SolveResult
from mimo_cmp.controllers.pi import IntegralSeparationPI
from mimo_cmp.plants.linear import paper_model
from mimo_cmp.sim.scenario import Scenario
from mimo_cmp.sim.simulator import simulate
from mimo_cmp.evaluation import mpc_speed as bench
from mimo_cmp.units import kpa_to_psi, psi_to_kpa

SSE_SPEC_PSI = 0.02
#: tolerance on the differential-pressure limit (what the soft constraint may leave), psi
DP_TOL_PSI = 0.02


@pytest.fixture(scope="module")
def lin_model(default_plant):
    return bench.design_model_linearised(default_plant)


# --- backends agree -------------------------------------------------------------------
# tight solver settings, the same the mpc_benchmark study uses for its agreement table
from mimo_cmp.evaluation.mpc_speed import AGREEMENT_SETTINGS as TIGHT  # noqa: E402


def _available(name):
    try:
        make_backend(name, TIGHT[name])
    except (ImportError, ValueError):
        return False
    return True


BACKENDS = [b for b in TIGHT if _available(b)]


agreement_cases = bench.agreement_cases


@pytest.mark.parametrize("model_name", ["paper", "linearised"])
def test_backends_agree_on_first_move(model_name, lin_model):
    model = paper_model() if model_name == "paper" else lin_model
    form = MPCFormulation(model, MPCSettings(horizon=20), dt=0.01, u_min=0.0, u_max=10.0)
    sparse = SparseForm(form)
    assert len(BACKENDS) >= 4, BACKENDS
    worst = 0.0
    active_seen = set()
    for name, theta in agreement_cases(form):
        g, lba, uba = form.vectors(theta)
        moves = {}
        for be_name in BACKENDS:
            be = make_backend(be_name, TIGHT[be_name])
            be.setup(form, g, lba, uba, None)
            res = be.solve(g, lba, uba)
            assert res.status == "ok", (name, be_name, res.status, res.native_status)
            moves[be_name] = res.z[:4] + form.u_op
        for be_name in ("osqp", "cvxpy:clarabel"):  # the sparse (simultaneous) form of the same QP
            if be_name in BACKENDS:
                gs, ls, us_ = sparse.vectors(theta)
                be = make_backend(be_name, TIGHT[be_name])
                be.setup(sparse, gs, ls, us_, None)
                res = be.solve(gs, ls, us_)
                assert res.status == "ok", (name, be_name, "sparse", res.status)
                moves[be_name + " sparse"] = res.z[:4] + form.u_op
        ref = moves["daqp"] if "daqp" in moves else moves[BACKENDS[0]]
        for be_name, u0 in moves.items():
            err = float(np.max(np.abs(u0 - ref)))
            worst = max(worst, err)
            assert err < 1e-3, (name, be_name, u0, ref)
        # which constraints are active in this case (reference solution)
        z = make_backend("daqp" if "daqp" in BACKENDS else BACKENDS[0], {})
        z.setup(form, g, lba, uba)
        zz = z.solve(g, lba, uba).z
        Az = form.Acon @ zz
        for row_name, sl in form.rows.items():
            if np.any(np.abs(Az[sl] - uba[sl]) < 1e-6) or np.any(np.abs(Az[sl] - lba[sl]) < 1e-6):
                active_seen.add(row_name)
        if np.any(np.abs(zz[:form.nU] - form.lbx[:form.nU]) < 1e-6) or np.any(
                np.abs(zz[:form.nU] - form.ubx[:form.nU]) < 1e-6):
            active_seen.add("u_bounds")
    # the set of states exercises every kind of constraint
    assert {"rate", "p_max", "u_bounds"} <= active_seen, active_seen
    assert ({"dp_hi", "dp_lo"} & active_seen), active_seen


# --- offset-free tracking on the nonlinear plant -------------------------------------
SET_PSI = (0.5, 1.0, 1.5, 2.0)


def test_offset_free_on_nonlinear_plant_with_paper_model(default_plant):
    """MPC designed on the paper's diagonal model: every all-zone set pressure 0.5-2 psi within 0.02 psi."""
    ctrl = MPC(backend="osqp").design(paper_model())
    scs = [Scenario.step_psi(before_psi=[0.0] * 4, after_psi=[sp] * 4, duration=3.0, seed=3, name=f"{sp}")
           for sp in SET_PSI]
    res = simulate(default_plant, ctrl, scs)
    sse = kpa_to_psi(metrics.steady_state_error(res, window=1.0))
    assert np.all(sse < SSE_SPEC_PSI), sse
    # and the model error is real: without the disturbance estimate there would be an offset
    assert not res.fallback.any()


# --- differential-pressure limit ------------------------------------------------------
def _sensor_error_psi(plant, p_kpa):
    """Largest error of the plant's sensor at ``p_kpa`` (zero error plus span error, psi): an MPC holds its
    *reading* within a limit, so the true pressure may pass the limit by this much (issue 11's sensor)."""
    return float(kpa_to_psi(plant.sensor.offset_max + plant.sensor.span_max * p_kpa))


def test_dp_limit_pi_exceeds_mpc_keeps(default_plant, lin_model):
    sc = bench.dp_scenario()
    dp_max_psi = kpa_to_psi(bench.DP_MAX_KPA)
    # the final state respects the limit
    assert np.all(np.abs(np.diff(kpa_to_psi(sc.setpoints[-1]))) <= dp_max_psi)
    res_pi = simulate(default_plant, IntegralSeparationPI.paper_table2(), sc)
    res_mpc = simulate(default_plant, MPC(backend="osqp", dp_max=bench.DP_MAX_KPA).design(lin_model), sc)
    dp_pi = kpa_to_psi(np.max(np.abs(np.diff(res_pi.p, axis=-1))))
    dp_mpc = kpa_to_psi(np.max(np.abs(np.diff(res_mpc.p, axis=-1))))
    assert dp_pi > dp_max_psi + 0.1, dp_pi  # the PI's transient overstresses a wall
    # a wall sees two sensors' errors
    assert dp_mpc <= dp_max_psi + DP_TOL_PSI + 2 * _sensor_error_psi(default_plant, res_mpc.p.max()), dp_mpc
    sse = kpa_to_psi(metrics.steady_state_error(res_mpc))
    assert np.all(sse < SSE_SPEC_PSI), sse


# --- failure handling ---------------------------------------------------------------------
def test_infeasible_reference_is_flagged_and_safe(default_plant, lin_model):
    """A set pressure above the pressure limit: no exception, flagged, pressures held at the limit."""
    p_max = psi_to_kpa(3.0)
    ctrl = MPC(backend="osqp", p_max=p_max).design(lin_model)
    sc = Scenario.step_psi(before_psi=[2.5] * 4, after_psi=[3.5] * 4, duration=2.0)
    res = simulate(default_plant, ctrl, sc)
    assert set(res.status[5:]) == {"reference_infeasible"}
    assert np.all(np.isfinite(res.u))
    assert kpa_to_psi(res.p.max()) <= 3.0 + DP_TOL_PSI + _sensor_error_psi(default_plant, p_max)
    assert kpa_to_psi(res.p[-50:].mean()) > 3.0 - 0.05  # it goes to the limit, not somewhere else
    assert ctrl.info.reference_clipped.all()


class _Failing(QPBackend):
    """A backend that fails on chosen calls (to test the fallback chain)."""

    name = "failing"

    def __init__(self, inner, fail_from, status="max_iter"):
        super().__init__()
        self.inner, self.fail_from, self.status, self.calls = inner, fail_from, status, 0

    def setup(self, form, g, lba, uba, z0=None):
        self.inner.setup(form, g, lba, uba, z0)

    def _solve(self, g, lba, uba):
        self.calls += 1
        if self.calls >= self.fail_from:
            if self.status == "raise":
                raise RuntimeError("solver crashed")
            return SolveResult(None, self.status, 7, 0.0, "injected")
        return self.inner.solve(g, lba, uba)


@pytest.mark.parametrize("status", ["max_iter", "infeasible", "raise"])
def test_failed_solves_fall_back_shifted_plan_then_hold(status):
    ctrl = MPC(backend="osqp", horizon=10).design(paper_model())
    y0 = psi_to_kpa(np.full(4, 1.0))
    ctrl.reset(y0=y0, u0=y0 / 10)
    r = y0 + 3.0
    ctrl.step(y0, r)  # first step solves (and sets up the instance)
    m = ctrl._members[0]
    m.backend = _Failing(m.backend, fail_from=1, status=status)
    plan = m.plan.copy()
    us = []
    for k in range(15):
        u = ctrl.step(y0, r)
        us.append(u)
        assert ctrl.info.fallback
        assert ctrl.info.status == ("error" if status == "raise" else status)
        assert np.all(np.isfinite(u)) and np.all((u >= 0) & (u <= 10))
    us = np.array(us)
    np.testing.assert_allclose(us[:9], plan[1:10], atol=1e-12)  # shifted previous plan ...
    np.testing.assert_allclose(us[9:], np.broadcast_to(plan[9], (6, 4)), atol=1e-12)  # ... then hold
    assert ctrl.counters["fallback"] == 15


def test_real_iteration_limit_is_reported(default_plant):
    """OSQP with a tiny iteration limit: status max_iter, fallback, counted in the SimResult."""
    ctrl = MPC(backend="osqp", solver_settings={"max_iter": 2, "check_termination": 1}).design(paper_model())
    sc = Scenario.step_psi(before_psi=[1.0] * 4, after_psi=[1.5] * 4, duration=0.3)
    res = simulate(default_plant, ctrl, sc)
    assert "max_iter" in set(res.status)
    assert res.fallback.sum() == ctrl.counters["fallback"] > 0
    assert np.all(np.isfinite(res.u))
    assert np.all(np.abs(np.diff(res.u, axis=0)) <= ctrl.settings.du_max + 1e-9)


# --- contract behaviour -----------------------------------------------------------------------
def test_contract_bumpless_batch_reset_reproduces(default_plant):
    ctrl = MPC(backend="osqp").design(paper_model())
    # inside the wall limit (0.5 psi): a held profile that violates it is not held, it is corrected
    y0 = psi_to_kpa(np.array([1.0, 1.3, 1.6, 1.2]))
    u0 = y0 / 10.0
    ctrl.reset(y0=y0, u0=u0)
    u = ctrl.step(y0, y0)
    assert u.shape == (4,)
    np.testing.assert_allclose(u, u0, atol=1e-4)  # holds the plant where it is
    ctrl.reset(y0=np.tile(y0, (3, 1)), u0=np.tile(u0, (3, 1)))
    ub = ctrl.step(np.tile(y0, (3, 1)), np.tile(y0 + 1.0, (3, 1)))
    assert ub.shape == (3, 4) and np.all(np.isfinite(ub))
    assert ctrl.info.saturated.shape == (3, 4) and len(ctrl.info.statuses) == 3
    with pytest.raises(ValueError):
        ctrl.step(np.zeros(3), np.zeros(3))
    with pytest.raises(ValueError):
        ctrl.step(np.full((3, 4), np.nan), np.zeros((3, 4)))
    sc = Scenario.step_psi(before_psi=[0.5] * 4, after_psi=[1.0, 1.2, 1.2, 1.0], duration=0.5)
    a = simulate(default_plant, ctrl, sc)
    b = simulate(default_plant, ctrl, sc)
    np.testing.assert_array_equal(a.u, b.u)


def test_preview_moves_before_the_step():
    """With the recipe known, the MPC starts moving before the set pressure changes."""
    sc = Scenario(2.0, [0.0, 0.5], psi_to_kpa(np.array([[1.0] * 4, [1.5] * 4])), p0=psi_to_kpa(np.full(4, 1.0)))
    y0 = sc.p0
    u_prev, u_no = [], []
    for preview in (True, False):
        c = MPC(backend="osqp").design(paper_model())
        if preview:
            c.set_preview(sc)
        c.reset(y0=y0, u0=y0 / 10)
        us = [c.step(y0, sc.reference()[k]) for k in range(50)]
        (u_prev if preview else u_no).extend(us)
    assert np.max(np.abs(np.array(u_prev[40:]) - y0 / 10)) > 1e-2  # anticipates
    assert np.max(np.abs(np.array(u_no) - y0 / 10)) < 1e-3  # does not


def test_bad_hyperparameters():
    with pytest.raises(ValueError):
        MPC(horizon=0)
    with pytest.raises(ValueError):
        MPC(dp_max=-1.0)
    with pytest.raises(ValueError):
        MPC(backend="nope")
    with pytest.raises(ValueError):
        MPC(solver_settings={"eps_absolute": 1e-3})
    with pytest.raises(ValueError):
        MPC(not_a_setting=1)


# --- nonlinear MPC ----------------------------------------------------------------------------------
def test_nmpc_bumpless_and_tracks_a_step(default_plant):
    """NMPC (CasADi + IPOPT on the head equations): holds bumplessly, then moves towards a new set pressure."""
    pytest.importorskip("casadi")
    from mimo_cmp.controllers.mpc.nmpc import NMPC

    ctrl = NMPC(head=default_plant, horizon=8)
    y0 = psi_to_kpa(np.full(4, 1.0))
    ctrl.reset(y0=y0, u0=y0 / 10)
    np.testing.assert_allclose(ctrl.step(y0, y0), y0 / 10, atol=1e-4)
    sc = Scenario.step_psi(before_psi=[1.0] * 4, after_psi=[1.2, 1.3, 1.3, 1.2], duration=0.25)
    res = simulate(default_plant, ctrl, sc)
    assert set(res.status) == {"ok"} and not res.fallback.any()
    assert np.all(np.abs(np.diff(res.u, axis=0)) <= ctrl.settings.du_max + 1e-9)
    moved = kpa_to_psi(res.p[-1] - res.p[0])
    assert np.all(moved > 0.1), moved


def test_dompc_baseline_matches_daqp():
    """do-mpc (external baseline, optional) solving the same linear MPC gives the same moves."""
    pytest.importorskip("do_mpc")
    from mimo_cmp.controllers.mpc.dompc_baseline import DoMPCBaseline

    y0 = psi_to_kpa(np.full(4, 1.0))
    r = y0 + np.array([2.0, 1.0, 0.5, 0.0])
    moves = []
    for c in (DoMPCBaseline(horizon=10).design(paper_model()), MPC(backend="daqp", horizon=10).design(paper_model())):
        c.reset(y0=y0, u0=y0 / 10)
        moves.append(np.array([c.step(y0, r) for _ in range(3)]))
        assert c.info.status == "ok"
    np.testing.assert_allclose(moves[0], moves[1], atol=1e-3)


# --- fast paths (issue 5): same problem, fewer operations per step ----------------------------------
@pytest.mark.parametrize("form_name", ["condensed", "sparse"])
def test_held_reference_map_gives_the_same_qp_vectors(form_name, lin_model):
    """For a held, admissible reference the 31-number parameter phi gives the vectors theta gives."""
    form = MPCFormulation(lin_model, MPCSettings(horizon=12), dt=0.01, u_min=0.0, u_max=10.0)
    qp = SparseForm(form) if form_name == "sparse" else form
    red = qp.reduced(form.held_reference_map())
    rng = np.random.default_rng(0)
    for _ in range(3):
        x0, d = rng.normal(size=form.nx), rng.normal(scale=0.5, size=4)
        u_prev = rng.uniform(0.5, 2.0, 4)
        r = psi_to_kpa(rng.uniform(0.8, 1.2, 4))
        ys, xs, us, clipped = form.targets(np.broadcast_to(r, (form.N + 1, 4)), d)
        assert not clipped
        theta = form.theta(x0, d, u_prev - form.u_op, ys[1:], us[:-1], xs[-1])
        phi = np.concatenate([x0, d, u_prev - form.u_op, r - form.y_op])
        np.testing.assert_allclose(form.held_reference_map() @ phi, theta, rtol=0, atol=1e-9)
        for a, b in zip(red.vectors(phi), qp.vectors(theta)):
            np.testing.assert_array_equal(np.isfinite(a), np.isfinite(b))  # infinite bounds stay infinite
            fin = np.isfinite(b)
            np.testing.assert_allclose(a[fin], b[fin], rtol=1e-12, atol=1e-9)


def test_fast_and_general_step_give_the_same_commands(default_plant, lin_model):
    """The controller's held-reference path and the targets/theta path apply the same commands."""
    sc = Scenario.step_psi(before_psi=[1.0] * 4, after_psi=[1.2, 1.3, 1.3, 1.2], duration=0.3, seed=1)
    fast = MPC(backend="daqp").design(lin_model)
    slow = MPC(backend="daqp").design(lin_model)
    slow._held_target_ok = lambda r, d: False  # force the general path every step
    a, b = simulate(default_plant, fast, sc), simulate(default_plant, slow, sc)
    assert set(a.status) == {"ok"}
    np.testing.assert_allclose(a.u, b.u, rtol=0, atol=1e-9)


@pytest.mark.parametrize("backend,shape", [("daqp", (4,)), ("daqp", (1, 4)), ("osqp", (4,))])
def test_one_run_path_is_the_general_path_bit_for_bit(backend, shape, default_plant, lin_model):
    """MPC.step's one-run path (a held reference, from the second step on; with DAQP the compiled step alone and the
    step's record assembled when read) against the general loop on the same readings (given as lists, which only
    the general path takes): the same commands, records (but the solve's wall time) and counters, bit for bit, over
    a transient with active limits. A NaN reading on the short path is refused as the general path refuses it, and
    changes nothing; reset() and a preview take the general path again."""
    from mimo_cmp.controllers.mpc import controller as mc

    sc = bench.speed_scenario(1.0, seed=0)

    def make():
        return MPC(backend=backend, dp_max=bench.DP_MAX_KPA).design(lin_model)

    run = simulate(default_plant, make(), sc)
    ys, rs = run.y.reshape((-1, *shape)), run.r.reshape((-1, *shape))
    fast, general = make(), make()
    fields = ("saturated", "status", "fallback", "iterations", "flags", "statuses", "fallbacks", "slack",
              "reference_clipped")
    short = 0
    for k in range(len(ys)):
        if k == 50:  # a NaN on the short path: refused, nothing changed
            bad = ys[k].copy()
            bad.flat[1] = np.nan
            with pytest.raises(ValueError, match="NaN or inf"):
                fast.step(bad, rs[k].copy())
        uf = fast.step(ys[k].copy(), rs[k].copy())
        short += fast._info_src is not None  # (set by the short path, until the record is read)
        ug = general.step(ys[k].tolist(), rs[k].tolist())
        assert uf.shape == ug.shape == shape
        np.testing.assert_array_equal(uf, ug)
        fi, gi = fast.info, general.info
        for name in fields:
            a, b = getattr(fi, name), getattr(gi, name)
            if isinstance(b, np.ndarray):
                assert a.shape == b.shape and a.dtype == b.dtype, name
                np.testing.assert_array_equal(a, b, err_msg=name)
            else:
                assert a == b, name
    assert fast.counters == general.counters and sum(fast.counters.values()) == len(ys)
    assert short == len(ys) - 1  # every step but the first took the short path
    if backend == "daqp":
        assert fast._members[0].kern is not None and fast.counters == {"ok": len(ys)}
    fast.reset()
    assert fast._solo is None and fast._info_src is None and fast.info is None
    fast.step(ys[0].copy(), rs[0].copy())
    assert fast._solo is not None
    fast.set_preview(sc)
    assert fast._solo is None
    fast.step(ys[1].copy(), rs[1].copy())
    assert fast._solo is None and fast._info_src is None  # a preview: the general path
    assert mc.MPC.info.fget(fast) is fast._info


@pytest.mark.parametrize("form_name", ["condensed", "sparse"])
def test_shift_indices_move_the_plan_one_sample(form_name, lin_model):
    """Shifted solution: commands one stage earlier (last repeated), slacks kept; the shifted
    states of the sparse form obey the model from the new initial state x_1."""
    form = MPCFormulation(lin_model, MPCSettings(horizon=6), dt=0.01, u_min=0.0, u_max=10.0)
    qp = SparseForm(form) if form_name == "sparse" else form
    zi, ri = qp.shift_indices()
    assert zi.shape == (qp.n,) and ri.shape == (qp.m,)
    N, nU = form.N, form.nU
    rng = np.random.default_rng(1)
    U = rng.normal(size=(N, 4))
    x0 = rng.normal(size=form.nx)
    X, x = [], x0
    for j in range(N):
        x = form.A @ x + form.B @ U[j]
        X.append(x)
    s = rng.uniform(size=10)
    z = np.concatenate([U.ravel(), np.ravel(X), s]) if form_name == "sparse" else np.concatenate([U.ravel(), s])
    zs = z[zi]
    np.testing.assert_array_equal(zs[:nU].reshape(N, 4), np.vstack([U[1:], U[-1:]]))
    np.testing.assert_array_equal(zs[-10:], s)
    for name, sl in qp.rows.items():  # each row block moves one stage earlier within itself
        w = (sl.stop - sl.start) // N
        np.testing.assert_array_equal(ri[sl][:-w], np.arange(sl.start + w, sl.stop))
    if form_name == "sparse":
        theta = form.theta(X[0], np.zeros(4), U[0], np.zeros((N, 4)), np.zeros((N, 4)), np.zeros(form.nx))
        _, lba, _ = qp.vectors(theta)
        model_rows = qp.rows["model"]
        res = (qp.Acon @ zs - lba)[model_rows][:(N - 1) * form.nx]
        np.testing.assert_allclose(res, 0.0, atol=1e-12)


@pytest.mark.parametrize("model_name", ["paper", "linearised"])
def test_fast_osqp_defaults_agree_with_daqp(model_name, lin_model):
    """OSQP's default (real-time) settings, on its default (sparse) form, from a cold start, still
    give DAQP's first move to 1e-3 V on every case. (On the condensed form the paper model's
    "vent" case does not converge in 4000 iterations with any setting tried; docs/mpc.md.)"""
    pytest.importorskip("daqp")
    model = paper_model() if model_name == "paper" else lin_model
    form = MPCFormulation(model, MPCSettings(horizon=20), dt=0.01, u_min=0.0, u_max=10.0)
    sparse = SparseForm(form)
    for name, theta in agreement_cases(form):
        g, lba, uba = form.vectors(theta)
        ref = make_backend("daqp", {})
        ref.setup(form, g, lba, uba)
        u_ref = ref.solve(g, lba, uba).z[:4]
        for qp in (sparse,):
            gs, ls, us_ = qp.vectors(theta)
            be = make_backend("osqp", {})
            be.setup(qp, gs, ls, us_)
            res = be.solve(gs, ls, us_)
            assert res.status == "ok", (name, res.native_status)
            assert np.max(np.abs(res.z[:4] - u_ref)) < 1e-3, (name, res.z[:4], u_ref)


# --- OSQP warm starts (issue 5): the unconstrained candidate and the re-simulated shift ------------------
def _case(form, name):
    return dict(agreement_cases(form))[name]


@pytest.mark.parametrize("compiled", [True, False])
def test_osqp_candidate_from_the_product_is_the_maps_candidate(compiled, monkeypatch, default_plant, lin_model):
    """On a held reference the OSQP backend reads the unconstrained candidate from the step's product (the dense
    map over the QP vectors composed into it) and checks it by compiled code (or NumPy without a compiler). On a
    closed-loop transient with active limits, step by step: the product's candidate is the map's to 1e-9
    (relative, rounding), the check's verdict is _WarmStartMaps.feasible's on it, and a feasible candidate's warm
    start is written exactly as _candidate writes the map's; the product's constant rows hold their values."""
    from mimo_cmp.controllers.mpc import kernels, osqp_backend as ob

    if not compiled:
        monkeypatch.setattr(kernels, "osqp_candidate", lambda: None)
    # the step in Python around the check (the compiled OSQP step checks inside its one call: tests/test_osqp_capi.py)
    monkeypatch.setattr(kernels, "osqp_stepper", lambda: None)
    ctrl = MPC(backend="osqp", dp_max=bench.DP_MAX_KPA).design(lin_model)
    seen = {True: 0, False: 0}
    orig = ob.OSQPBackend._candidate

    def check(be, g, lba, uba, cand=None):
        if cand is None:
            return orig(be, g, lba, uba)
        mp = be._maps
        xf, lam = mp.candidate(g, lba)
        scale = max(1.0, float(np.abs(np.concatenate([xf, lam])).max()))
        np.testing.assert_allclose(cand, np.concatenate([xf, lam]), rtol=0, atol=1e-9 * scale)
        want = mp.feasible(cand[:mp.nF], lba, uba)
        x0, y0 = be._x.copy(), be._y.copy()
        got = orig(be, g, lba, uba, cand)
        assert got == want
        if got:
            x_ref, y_ref = be._x.copy(), be._y.copy()
            x_ref[mp.free], y_ref[be._y_eq_rows] = cand[:mp.nF], cand[mp.nF:]
            y_ref[be._y_slack_rows] = -g[be._y_slack_g]
            np.testing.assert_array_equal(be._x, x_ref)
            np.testing.assert_array_equal(be._y, y_ref)
        else:  # nothing written
            np.testing.assert_array_equal(be._x, x0)
            np.testing.assert_array_equal(be._y, y0)
        seen[got] += 1
        return got

    monkeypatch.setattr(ob.OSQPBackend, "_candidate", check)
    simulate(default_plant, ctrl, bench.speed_scenario(1.0, seed=0))
    be = ctrl._members[0].backend
    assert (be._cand_call is not None) == compiled
    assert seen[True] > 50 and seen[False] > 3, seen  # both verdicts met on the transient
    m = ctrl._members[0]
    assert ctrl._W_var is not None and m.consts
    rows = ctrl._W_const_rows
    assert rows.size + ctrl._W_var.shape[0] == ctrl._W.shape[0] and rows.size > ctrl._W.shape[0] / 2
    np.testing.assert_array_equal(m.buf[rows], ctrl._W[rows, -1])  # the constant rows hold their values


@pytest.mark.parametrize("form_name", ["condensed", "sparse"])
def test_osqp_candidate_is_the_optimum_when_feasible_and_confirmed_in_one_iteration(form_name, lin_model):
    """No constraint active ("hold", "small step"): the candidate is DAQP's optimum, OSQP takes it and stops
    after one iteration, even with a termination test every 5 iterations otherwise. A case with active
    limits ("rate limited", "p_max active") is rejected and solved from the ordinary warm start."""
    pytest.importorskip("daqp")
    from mimo_cmp.controllers.mpc.osqp_backend import _WarmStartMaps

    form = MPCFormulation(lin_model, MPCSettings(horizon=20), dt=0.01, u_min=0.0, u_max=10.0)
    qp = SparseForm(form) if form_name == "sparse" else form
    maps = _WarmStartMaps.of(qp)
    assert maps.ok and _WarmStartMaps.of(qp) is maps  # cached on the form
    for name, free in (("hold", True), ("small step", True), ("rate limited", False),
                       ("p_max active (infeasible ref)", False)):
        theta = _case(form, name)
        g, lba, uba = form.vectors(theta)
        ref = make_backend("daqp", {})
        ref.setup(form, g, lba, uba)
        u_ref = ref.solve(g, lba, uba).z[:4]
        gq, lq, uq = qp.vectors(theta)
        xf, lam = maps.candidate(gq, lq)
        assert maps.feasible(xf, lq, uq) == free, name
        if free:
            np.testing.assert_allclose(xf[:4], u_ref, atol=1e-8)
        be = make_backend("osqp", {"check_termination": 5})
        be.setup(qp, gq, lq, uq)
        res = be.solve(gq, lq, uq)
        assert res.status == "ok", (name, res.native_status)
        assert be.last_warm_start == ("lq" if free else "previous"), name
        if free:
            assert res.iterations == 1, name
        assert np.max(np.abs(res.z[:4] - u_ref)) < 1e-3, name
    # a NaN in the vectors is never feasible
    g, lba, uba = qp.vectors(_case(form, "hold"))
    xf, _ = maps.candidate(g, lba)
    xf[0] = np.nan
    assert not maps.feasible(xf, lba, uba)


def test_osqp_resimulated_shift_satisfies_the_model(lin_model):
    """The shifted warm start's states are the model's response to the shifted commands from the new x0."""
    from mimo_cmp.controllers.mpc.osqp_backend import _WarmStartMaps

    form = MPCFormulation(lin_model, MPCSettings(horizon=8), dt=0.01, u_min=0.0, u_max=10.0)
    qp = SparseForm(form)
    maps = _WarmStartMaps.of(qp)
    assert maps.resim is not None
    rng = np.random.default_rng(2)
    x = rng.normal(size=qp.n)
    theta = form.theta(rng.normal(size=form.nx), rng.normal(size=4), rng.normal(size=4), np.zeros((8, 4)),
                       np.zeros((8, 4)), np.zeros(form.nx))
    _, lba, _ = qp.vectors(theta)
    u_before, s_before = x[:qp.nU].copy(), x[-10:].copy()
    maps.resimulate(x, lba)
    rows = qp.rows["model"]
    np.testing.assert_allclose((qp.Acon @ x)[rows], lba[rows], atol=1e-10)
    np.testing.assert_array_equal(x[:qp.nU], u_before)
    np.testing.assert_array_equal(x[-10:], s_before)


def test_osqp_warm_start_options_give_the_same_closed_loop(default_plant, lin_model):
    """With or without the candidate, OSQP applies the same commands (to its tolerance) and never falls back."""
    sc = Scenario.step_psi(before_psi=[0.0] * 4, after_psi=[1.0, 1.4, 1.8, 1.8], duration=0.4, seed=2)
    runs = {}
    for lq in (True, False):
        c = MPC(backend="osqp", solver_settings={"lq_warm_start": lq}, dp_max=bench.DP_MAX_KPA).design(lin_model)
        runs[lq] = simulate(default_plant, c, sc)
        assert not runs[lq].fallback.any()
        assert c.hyperparameters()["solver_settings"]["lq_warm_start"] is lq
    assert np.max(np.abs(runs[True].u - runs[False].u)) < 5e-3


def test_backend_spec_parsing():
    assert bench.parse_backend_spec("osqp") == ("osqp", None, {})
    assert bench.parse_backend_spec("osqp/condensed@lq_warm_start=false,rho=0.01,max_iter=50") == (
        "osqp", "condensed", {"lq_warm_start": False, "rho": 0.01, "max_iter": 50})
    with pytest.raises(ValueError):
        bench.parse_backend_spec("osqp@rho")


def test_osqp_without_a_candidate_when_the_equality_qp_is_singular():
    """Weights that leave a free direction (only zone 1 weighted, no command weights): no candidate,
    OSQP still solves from its ordinary warm start."""
    from mimo_cmp.controllers.mpc.osqp_backend import _WarmStartMaps

    form = MPCFormulation(paper_model(), MPCSettings(horizon=5, q_y=(1, 0, 0, 0), r_u=0.0, r_du=0.0), dt=0.01,
                          u_min=0.0, u_max=10.0)
    for qp in (form, SparseForm(form)):
        assert not _WarmStartMaps.of(qp).ok
        theta = _case(form, "small step")
        g, lba, uba = qp.vectors(theta)
        be = make_backend("osqp", {})
        be.setup(qp, g, lba, uba)
        res = be.solve(g, lba, uba)
        assert res.status in ("ok", "inaccurate") and be.last_warm_start == "previous"


def test_target_projection_is_the_closest_admissible_steady_state(lin_model):
    """The projection (DAQP active set) against cvxpy + Clarabel on the same 4-variable QP, random cases."""
    import cvxpy as cp

    form = MPCFormulation(lin_model, MPCSettings(horizon=10), dt=0.01, u_min=0.0, u_max=10.0)
    nx, s = form.nx, form.settings
    Tu_r, Tu_d = form._T_r[nx:], form._T_d[nx:]
    rng = np.random.default_rng(3)
    n_clipped = 0
    for _ in range(40):
        r = psi_to_kpa(rng.uniform(0.0, 7.0, 4)) * (rng.uniform(size=4) > 0.2)
        d = rng.normal(scale=2.0, size=4)
        y = form._project(r, d)
        v = cp.Variable(4)
        us = Tu_r @ (v - form.y_op) + Tu_d @ d + form.u_op
        prob = cp.Problem(cp.Minimize(cp.sum_squares(v - r)),
                          [v <= s.p_max, cp.abs(form._Dadj @ v) <= s.dp_max, us >= form.u_min, us <= form.u_max])
        prob.solve(solver=cp.CLARABEL, tol_gap_abs=1e-10, tol_gap_rel=1e-10, tol_feas=1e-10)
        assert prob.status == "optimal"
        np.testing.assert_allclose(y, v.value, atol=1e-5)
        n_clipped += not np.allclose(y, r)
    assert n_clipped > 30  # the cases exercise the limits


# --- less overhead around the QP (issue 12, part 5): the same numbers, fewer operations -----------------
def _replay(ctrl, ys, rs):
    ctrl.reset(y0=np.zeros(4), u0=np.zeros(4))
    return np.array([ctrl.step(y, r) for y, r in zip(ys, rs)])


@pytest.mark.parametrize("backend", ["daqp", "osqp"])
def test_fused_step_gives_the_commands_of_the_separate_steps(backend, default_plant, lin_model):
    """The fast step (one product for the estimator, targets and the backend's vectors; DAQP on its
    least-distance form; the compiled tail) replays a closed-loop run of the plain step (the Kalman update,
    the held map's vectors, the QP form DAQP gets as a QP, the NumPy tail) to round-off."""
    sc = bench.speed_scenario(1.5, seed=0)
    res = simulate(default_plant, MPC(backend=backend, dp_max=bench.DP_MAX_KPA).design(lin_model), sc)
    fast = MPC(backend=backend, dp_max=bench.DP_MAX_KPA).design(lin_model)
    plain = MPC(backend=backend, dp_max=bench.DP_MAX_KPA,
                solver_settings={"ldp": False} if backend == "daqp" else None).design(lin_model)
    plain._layout, plain._post = None, None  # no in-place vectors: the vectors of the held map, the NumPy tail
    u_fast, u_plain = _replay(fast, res.y, res.r), _replay(plain, res.y, res.r)
    np.testing.assert_array_equal(u_fast, res.u)  # the replay is the run (determinism)
    # OSQP: the fast step's candidate warm start is read from the product (the same map composed into it: equal to
    # rounding), and ADMM iterates from warm starts a rounding apart end further apart (measured 2.0e-9 V)
    assert np.max(np.abs(u_fast - u_plain)) < (1e-8 if backend == "osqp" else 1e-9)
    assert fast._members[0].attached is fast._members[0].backend  # the fast path was the one taken
    # every step solved and applied, none fell back: 149 "ok" and 1 "inaccurate" (a usable OSQP status, its
    # solution within the relaxed tolerance, checked and applied like an "ok" one) on the recalibrated head
    # (issue 11): OSQP reports "solved inaccurate" on one step, t = 0.28 s, at zone 4's overshoot peak (16.5 kPa read
    # for the 12.4 kPa set); the fast and the plain step agree there too (the 1e-9 check above)
    assert fast.counters["fallback"] == 0
    assert fast.counters["ok"] + fast.counters["inaccurate"] == sc.n_steps
    assert fast.counters["inaccurate"] <= (1 if backend == "osqp" else 0)


def test_daqp_least_distance_form_is_the_qp(lin_model):
    """DAQP on the precomputed least-distance form and on the QP: the same solutions on every agreement case."""
    form = MPCFormulation(lin_model, MPCSettings(horizon=20), dt=0.01, u_min=0.0, u_max=10.0)
    for name, theta in agreement_cases(form):
        g, lba, uba = form.vectors(theta)
        zs = []
        for ldp in (True, False):
            be = make_backend("daqp", {"ldp": ldp})
            be.setup(form, g, lba, uba)
            res = be.solve(g, lba, uba)
            assert res.status == "ok", (name, ldp, res.native_status)
            zs.append(res.z)
        assert np.max(np.abs(zs[0] - zs[1])) < 1e-8, name


def test_numpy_tail_without_a_compiler(monkeypatch, default_plant, lin_model):
    """MIMO_CMP_NO_COMPILE=1: the tail of the step stays in NumPy (CasADi's VM would be slower), same commands."""
    monkeypatch.setenv("MIMO_CMP_NO_COMPILE", "1")
    c = MPC(backend="daqp", dp_max=bench.DP_MAX_KPA).design(lin_model)
    assert c._post is None
    monkeypatch.delenv("MIMO_CMP_NO_COMPILE")
    ref = MPC(backend="daqp", dp_max=bench.DP_MAX_KPA).design(lin_model)
    sc = bench.speed_scenario(0.5, seed=1)
    b = simulate(default_plant, ref, sc)
    # compared on the same measurements (the reference run replayed): two closed-loop runs are not a test of
    # the tails on the recalibrated head (issue 11), whose valve resolution (5 mV dead band: the valve jumps
    # to the request once it differs by 5 mV) and 16-bit sensor turn a round-off difference into a full step:
    # measured, the commands differ by 1.8e-15 V at step 17, a reading by one ADC step (0.0016 kPa) at step 18,
    # the runs by 1.1e-3 V after that; replayed, the tails agree to 5.3e-15 V
    np.testing.assert_array_equal(_replay(ref, b.y, b.r), b.u)  # the replay is the run
    assert np.max(np.abs(_replay(c, b.y, b.r) - b.u)) < 1e-9


def test_speed_table_times_the_step_around_the_solve(default_plant):
    """The speed table's step (the controller's ``step`` call) contains its solve, every row has the machine's
    speed index of its run."""
    df, settings = bench.speed_table(default_plant, horizons=(8,), backends=("daqp", "osqp"), duration=0.3,
                                     log=lambda *_: None)
    assert list(df.backend) == ["daqp", "osqp"]
    assert (df.step_median_us >= df.solve_median_us).all() and (df.step_over_solve >= 1.0).all()
    assert (df.reference_us > 0).all() and np.isfinite(df.reference_us).all()
    assert (df.n_not_ok == 0).all() and (df.n_steps == 30).all()
    # reading the record after the step is timed apart (the one-run path assembles it then): positive, finite
    assert (df.record_median_us > 0).all() and np.isfinite(df.record_median_us).all()
