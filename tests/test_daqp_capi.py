"""DAQP's C interface (daqp_capi) and the linear MPC's compiled step (kernels.linear_stepper): the solves of
daqp.Model, bit for bit, and the commands of the step in Python."""

import numpy as np
import pytest

daqp = pytest.importorskip("daqp")

from mimo_cmp.controllers.mpc import MPC, daqp_capi, kernels  # noqa: E402
from mimo_cmp.evaluation import mpc_speed as bench  # noqa: E402
from mimo_cmp.sim.simulator import simulate  # noqa: E402

pytestmark = pytest.mark.skipif(daqp_capi.unavailable() is not None,
                                reason=f"DAQP's C interface: {daqp_capi.unavailable()}")

SETTINGS = {"primal_tol": 1e-6, "dual_tol": 1e-12, "iter_limit": 1000, "eps_prox": 0.0}


@pytest.fixture(scope="module")
def lin_model(default_plant):
    return bench.design_model_linearised(default_plant)


def _ldp(seed, n=12, m=40):
    """A feasible least-distance problem whose minimiser is not 0 (the box around ``M w0``, ``w0`` away from 0)."""
    rng = np.random.default_rng(seed)
    M = rng.standard_normal((m, n))
    c = M @ rng.normal(0.0, 1.0, n)
    bu = c + rng.uniform(0.1, 1.0, m)
    bl = c - rng.uniform(0.1, 1.0, m)
    bl[::5] = -1e30
    return M, bu, bl


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_workspace_is_daqp_model_bit_for_bit_over_warm_started_solves(seed):
    """The same setup, then 30 solves with new bounds: the solution, exit flag and iterations of daqp.Model every
    time (the same C calls on the same data, so the same bits; the warm start carries the active set over)."""
    M, bu, bl = _ldp(seed)
    model = daqp.Model()
    model.setup(H=np.eye(M.shape[1]), f=None, A=M.copy(), bupper=bu.copy(), blower=bl.copy())
    model.settings = dict(SETTINGS)
    ws = daqp_capi.LDPWorkspace(M, bu, bl, SETTINGS)
    bu_c, bl_c = bu.copy(), bl.copy()
    ws.point(bu_c, bl_c)
    rng = np.random.default_rng(100 + seed)
    active = solved = 0
    for _ in range(30):
        shift = rng.normal(0.0, 0.05, bu.size)
        bu_c[:] = bu + shift
        bl_c[:] = np.where(bl > -1e29, bl + shift, -1e30)
        model.update(bupper=bu_c.copy(), blower=bl_c.copy())
        w_ref, _, flag_ref, info = model.solve()
        flag, iters = ws.solve()
        assert (flag, iters) == (flag_ref, info["iterations"])
        np.testing.assert_array_equal(ws.w, w_ref)
        active += int(np.count_nonzero(info["lam"]))
        solved += flag == 1
    assert solved == 30 and active > 30  # optimal every time, with active constraints: the warm start exercised


def test_workspace_reports_an_infeasible_problem_as_daqp_does():
    M, bu, bl = _ldp(3, n=4, m=10)
    bl[0], bu[0] = 1.0, 2.0
    M[1] = M[0]
    bl[1], bu[1] = -2.0, -1.0  # the same row bounded to [1, 2] and to [-2, -1]
    ws = daqp_capi.LDPWorkspace(M, bu, bl, SETTINGS)
    flag, _ = ws.solve()
    _, _, flag_ref, _ = daqp.solve(np.eye(4), np.zeros(4), M, bu.copy(), bl.copy(), **SETTINGS)
    assert flag == flag_ref == -1


def test_workspace_refuses_bad_input():
    M, bu, bl = _ldp(4)
    with pytest.raises(ValueError, match="bounds must have shape"):
        daqp_capi.LDPWorkspace(M, bu[:-1], bl, SETTINGS)
    with pytest.raises(ValueError, match="unknown DAQP setting 'primal_tolerance'"):
        daqp_capi.LDPWorkspace(M, bu, bl, {"primal_tolerance": 1e-6})
    ws = daqp_capi.LDPWorkspace(M, bu, bl, SETTINGS)
    with pytest.raises(ValueError, match="contiguous float64"):
        ws.point(bu.astype(np.float32), bl)
    with pytest.raises(ValueError, match="contiguous float64"):
        ws.point(np.repeat(bu, 2)[::2], bl)


def test_disabled_interface_falls_back_to_daqp_model(monkeypatch):
    monkeypatch.setenv("MIMO_CMP_DAQP_CAPI", "0")
    assert "MIMO_CMP_DAQP_CAPI=0" in daqp_capi.unavailable()
    from mimo_cmp.controllers.mpc.controller import make_backend

    be = make_backend("daqp", {})
    assert be.interface == "python" and "disabled" in be.describe()["interface_reason"]
    monkeypatch.delenv("MIMO_CMP_DAQP_CAPI")
    assert make_backend("daqp", {}).interface == "c_api"
    assert make_backend("daqp", {"ldp": False}).interface == "python"


def _replay(ctrl, ys, rs):
    ctrl.reset(y0=np.zeros(4), u0=np.zeros(4))
    out = np.array([ctrl.step(y, r) for y, r in zip(ys, rs)])
    return out, dict(ctrl.counters)


@pytest.mark.parametrize("settings", [{}, {"iter_limit": 2}])
def test_compiled_step_and_c_interface_give_the_commands_of_daqp_model(monkeypatch, settings, default_plant,
                                                                        lin_model):
    """On the measurements of a closed-loop run (replayed): the compiled step (product, DAQP through its C
    functions, tail in one call), the step in Python on the C interface, and the step on daqp.Model give the
    same commands and statuses. With ``iter_limit=2`` DAQP gives up on the transient's harder steps (its exit
    flag -4): the compiled step's failure path, and the fallback, are the Python step's."""
    sc = bench.speed_scenario(1.5, seed=0)

    def make():
        return MPC(backend="daqp", dp_max=bench.DP_MAX_KPA, solver_settings=settings).design(lin_model)

    run = simulate(default_plant, make(), sc)
    compiled = make()
    u_comp, n_comp = _replay(compiled, run.y, run.r)
    np.testing.assert_array_equal(u_comp, run.u)  # the replay is the run
    m = compiled._members[0]
    assert m.kern is not None and m.backend.interface == "c_api"  # the compiled step ran
    monkeypatch.setattr(kernels, "linear_stepper", lambda: None)
    python_c = make()
    u_pyc, n_pyc = _replay(python_c, run.y, run.r)
    assert python_c._members[0].kern is None
    monkeypatch.setenv("MIMO_CMP_DAQP_CAPI", "0")
    model = make()
    u_model, n_model = _replay(model, run.y, run.r)
    assert model._members[0].backend.interface == "python"
    # the C interface and daqp.Model: the same C calls, bit for bit
    np.testing.assert_array_equal(u_pyc, u_model)
    # the compiled step's products are SciPy's dgemv where the Python step's are NumPy's (both OpenBLAS: the same
    # bits on this machine; to round-off anywhere)
    assert np.max(np.abs(u_comp - u_model)) < 1e-12
    assert n_comp == n_pyc == n_model
    if settings:
        assert n_comp.get("max_iter", 0) > 0 and n_comp.get("fallback", 0) > 0
    else:
        assert n_comp == {"ok": sc.n_steps}


def test_compiled_step_refuses_arrays_of_another_layout(default_plant, lin_model):
    c = MPC(backend="daqp", dp_max=bench.DP_MAX_KPA).design(lin_model)
    simulate(default_plant, c, bench.speed_scenario(0.05, seed=0))
    m = c._members[0]
    stepper = kernels.linear_stepper()
    assert stepper is not None
    ws, Rinv = m.backend.c_workspace, m.backend._Rinv
    iy, ir = c._v_slices[0].start, c._v_slices[2].start
    with pytest.raises(ValueError, match="sizes"):
        stepper.bind(c._W, m.v, m.buf, c._i_margin, c._i_vec + 1, Rinv, ws, m.raw, iy, ir)  # DAQP reads other rows
    with pytest.raises(ValueError, match="sizes"):
        stepper.bind(c._W, m.v, m.buf, c._i_margin, c._i_vec, Rinv, ws, m.raw, iy, m.v.size - 3)  # r off the end
    with pytest.raises(ValueError, match="layout"):
        stepper.bind(np.asfortranarray(c._W), m.v, m.buf, c._i_margin, c._i_vec, Rinv, ws, m.raw, iy, ir)
    call = stepper.bind(c._W, m.v, m.buf, c._i_margin, c._i_vec, Rinv, ws, m.raw, iy, ir)
    # a NaN in the reading: code 4, nothing computed (the product's output untouched)
    before = m.buf.copy()
    m.v[iy + 2] = np.nan
    assert call() == 4
    np.testing.assert_array_equal(m.buf, before)


def test_interface_says_what_the_setup_chose(lin_model):
    """A constant QP gets the C interface; the re-linearised MPC's QP (its matrices change) keeps daqp.solve."""
    from mimo_cmp.controllers.mpc.controller import make_backend
    from mimo_cmp.controllers.mpc.formulation import MPCFormulation, MPCSettings

    form = MPCFormulation(lin_model, MPCSettings(horizon=8), dt=0.01, u_min=0.0, u_max=10.0)
    be = make_backend("daqp", {})
    theta = np.zeros(form.G.shape[1]) if getattr(form, "G", None) is not None else None
    g, lba, uba = form.vectors(theta)
    be.setup(form, g, lba, uba)
    assert be.interface == "c_api" and be.describe()["interface_reason"] is None
    form.time_varying = True  # as the re-linearised MPC's form says
    be2 = make_backend("daqp", {})
    be2.setup(form, g, lba, uba)
    assert be2.interface == "python" and "matrices change" in be2.describe()["interface_reason"]
