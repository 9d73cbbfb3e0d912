"""OSQP's C interface (osqp_capi) and the linear MPC's compiled OSQP step (kernels.osqp_stepper): the solves of
``osqp.OSQP`` bit for bit, and the same closed loop through the compiled step, the Python step on the C interface
and the Python step on ``osqp.OSQP``."""

import numpy as np
import pytest
import scipy.sparse as sp

from mimo_cmp.controllers.mpc import MPC, kernels, osqp_capi
from mimo_cmp.evaluation import mpc_speed as bench
from mimo_cmp.sim.simulator import simulate

pytestmark = pytest.mark.skipif(osqp_capi.unavailable() is not None, reason=f"{osqp_capi.unavailable()}")

@pytest.fixture(scope="module")
def lin_model(default_plant):
    return bench.design_model_linearised(default_plant)


SETTINGS = {"eps_abs": 1e-5, "eps_rel": 0.0, "rho": 0.01, "polishing": False, "verbose": False, "max_iter": 4000,
            "check_termination": 5, "adaptive_rho": True, "adaptive_rho_interval": 25, "warm_starting": True}


def _problem(seed, n=12, m=20):
    rng = np.random.default_rng(seed)
    G = rng.standard_normal((n, n))
    P = sp.triu(sp.csc_matrix(G @ G.T + 0.1 * np.eye(n)), format="csc")
    A = sp.csc_matrix(np.vstack([np.eye(n), rng.standard_normal((m - n, n)) * (rng.uniform(size=(m - n, n)) < 0.5)]))
    lo, hi = -rng.uniform(0.1, 1.0, m), rng.uniform(0.1, 1.0, m)
    lo[::5] = -1e30
    return P, A, lo, hi, rng


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_solver_is_osqp_bit_for_bit_over_warm_started_solves(seed):
    """30 re-solves with new q, l, u, warm starts from scaled previous solutions, a rho put back after adapting
    and the termination interval changed on the way: status, iterations, solution and multipliers the same bits
    as osqp.OSQP's."""
    import osqp

    P, A, lo, hi, rng = _problem(seed)
    n, m = P.shape[0], A.shape[0]
    q = rng.standard_normal(n)
    mine = osqp_capi.Solver(P, q, A, lo, hi, SETTINGS)
    ref = osqp.OSQP()
    ref.setup(P=P, q=q, A=A, l=lo, u=hi, **SETTINGS)
    theirs = ref._solver
    for k in range(30):
        q = rng.standard_normal(n)
        shift = rng.uniform(-0.2, 0.2, m)
        l, u = np.where(lo > -1e30, lo + shift, lo), hi + shift
        for s, st in ((mine, mine.settings), (theirs, ref.settings)):
            if k % 7 == 3:
                st.check_termination = 1 + k % 3
                s.update_settings(st)
            if k % 4 == 1:
                s.warm_start(s.solution.x * 0.9, s.solution.y * 0.9)
            s.update_data_vec(q=q, l=l, u=u)
            s.solve()
            if s.info.rho_updates:
                s.update_rho(SETTINGS["rho"])
        assert mine.info.status == theirs.info.status and mine.info.status_val == int(theirs.info.status_val)
        assert mine.info.iter == theirs.info.iter and mine.info.rho_updates == theirs.info.rho_updates
        np.testing.assert_array_equal(mine.solution.x, theirs.solution.x)
        np.testing.assert_array_equal(mine.solution.y, theirs.solution.y)
    assert mine.solution.x is not mine.solution.x  # fresh copies, as the pybind11 object gives them


def test_solver_refuses_bad_input():
    P, A, lo, hi, rng = _problem(3)
    n = P.shape[0]
    q = np.zeros(n)
    with pytest.raises(ValueError, match="unknown OSQP setting"):
        osqp_capi.Solver(P, q, A, lo, hi, {"rho_typo": 1.0})
    with pytest.raises(ValueError, match="shape"):
        osqp_capi.Solver(P, np.zeros(n + 1), A, lo, hi, SETTINGS)
    with pytest.raises(ValueError, match="columns"):
        osqp_capi.Solver(P, q, A[:, :-1], lo, hi, SETTINGS)
    s = osqp_capi.Solver(P, q, A, lo, hi, SETTINGS)
    with pytest.raises(ValueError, match="float64"):
        s.update_data_vec(q=np.zeros(n + 2))
    with pytest.raises(ValueError, match="float64"):
        s.warm_start(np.zeros(n, dtype=np.float32), None)
    with pytest.raises(RuntimeError, match="update_settings"):
        st = s.settings
        st.alpha = 5.0  # outside (0, 2): OSQP refuses it
        s.update_settings(st)


def test_disabled_interface_falls_back_to_osqp(monkeypatch, lin_model):
    monkeypatch.setenv("MIMO_CMP_OSQP_CAPI", "0")
    assert "MIMO_CMP_OSQP_CAPI=0" in osqp_capi.unavailable()
    c = MPC(backend="osqp", dp_max=bench.DP_MAX_KPA).design(lin_model)
    assert c.design_info()["solver_interface"] == "python"
    assert c.design_info()["step"] == "compiled tail"


def _replay(ctrl, ys, rs):
    out = np.array([ctrl.step(y, r) for y, r in zip(ys, rs)])
    return out, dict(ctrl.counters)


@pytest.mark.parametrize("settings", [{}, {"max_iter": 8}])
def test_compiled_step_and_c_interface_give_the_commands_of_osqp(monkeypatch, settings, default_plant, lin_model):
    """On the measurements of a closed-loop transient (replayed): the compiled step (the product, the candidate, OSQP
    through its C functions and the tail in one call), the Python step on the C interface and the Python step on
    osqp.OSQP give the same commands and statuses, bit for bit. With ``max_iter=8`` OSQP gives up on the transient's
    harder steps: the compiled step's failure path, and the fallback, are the Python step's."""
    sc = bench.speed_scenario(1.5, seed=0)

    def make():
        return MPC(backend="osqp", dp_max=bench.DP_MAX_KPA, solver_settings=settings).design(lin_model)

    run = simulate(default_plant, make(), sc)
    compiled = make()
    u_comp, n_comp = _replay(compiled, run.y, run.r)
    # (not the run's commands exactly: the run starts bumpless, the replay from its first reading; 3e-5 V apart
    # from step 75 on, as before the C interface)
    assert np.max(np.abs(u_comp - run.u)) < 1e-3
    m = compiled._members[0]
    assert m.kern is not None and m.backend.interface == "c_api"
    assert "OSQP's C functions" in compiled.design_info()["step"]
    monkeypatch.setattr(kernels, "osqp_stepper", lambda: None)
    python_c = make()
    u_pyc, n_pyc = _replay(python_c, run.y, run.r)
    assert python_c._members[0].kern is None and python_c._members[0].backend.interface == "c_api"
    monkeypatch.setenv("MIMO_CMP_OSQP_CAPI", "0")
    wrapped = make()
    u_wrap, n_wrap = _replay(wrapped, run.y, run.r)
    assert wrapped._members[0].backend.interface == "python"
    np.testing.assert_array_equal(u_pyc, u_wrap)  # the same C calls
    np.testing.assert_array_equal(u_comp, u_wrap)  # (the products: SciPy's and NumPy's dgemv, the same kernel here)
    assert n_comp == n_pyc == n_wrap
    if settings:
        assert n_comp.get("max_iter", 0) > 0 and n_comp.get("fallback", 0) > 0
    else:
        assert n_comp.get("fallback", 0) == 0 and m.backend.last_warm_start == "lq"


def test_compiled_step_refuses_a_backend_off_the_c_interface(monkeypatch, default_plant, lin_model):
    c = MPC(backend="osqp", dp_max=bench.DP_MAX_KPA).design(lin_model)
    simulate(default_plant, c, bench.speed_scenario(0.05, seed=0))
    m = c._members[0]
    stepper = kernels.osqp_stepper()
    assert stepper is not None
    iy, ir = c._v_slices[0].start, c._v_slices[2].start
    with pytest.raises(ValueError, match="sizes"):
        stepper.bind(c._W_var, c._W_var_rows, m.v, m.buf, c._i_margin, iy, m.v.size - 2, m.backend, m.raw)
    call = stepper.bind(c._W_var, c._W_var_rows, m.v, m.buf, c._i_margin, iy, ir, m.backend, m.raw)
    m.v[ir + 1] = np.inf
    assert call() == 4
    monkeypatch.setattr(m.backend, "_cand_call", None)
    with pytest.raises(ValueError, match="C interface"):
        stepper.bind(c._W_var, c._W_var_rows, m.v, m.buf, c._i_margin, iy, ir, m.backend, m.raw)
