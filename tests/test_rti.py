"""The real-time NMPC (one Gauss-Newton SQP iteration per sample): exactness, the contract, closed loop.

* On a linear model one real-time iteration is the linear MPC's QP: the same first move (to 1e-6 V)
  on the MPC agreement cases, and the same commands over a closed-loop run on the nonlinear head.
* Repeated to convergence at a fixed state, the iterations reach the converged NMPC's move (1e-3 V).
* With move blocking (the default), one iteration on a linear model is the linear MPC's QP over held plans.
* Designed on the design head, judged on the calibrated head with noise: large steps without fallback.
"""

import numpy as np
import pytest

from mimo_cmp import metrics
from mimo_cmp.controllers.checks import check_controller
from mimo_cmp.controllers.mpc import MPC, MPCFormulation, MPCSettings, make_backend
from mimo_cmp.controllers.mpc.nmpc import NMPC
from mimo_cmp.controllers.mpc.rti import RTINMPC, RTIStepInfo
from mimo_cmp.evaluation.mpc_speed import agreement_cases
from mimo_cmp.plants import head as _head
from mimo_cmp.registry import RTI_HORIZON, design_head, design_model, make
from mimo_cmp.sim.scenario import Scenario
from mimo_cmp.sim.simulator import simulate
from mimo_cmp.units import kpa_to_psi, psi_to_kpa

pytest.importorskip("casadi")
pytest.importorskip("daqp")

DP = psi_to_kpa(0.5)
N = RTI_HORIZON  # the registered horizon: its compiled sensitivities are shared by every test here


@pytest.fixture(scope="module")
def dh(default_plant):
    return design_head(default_plant)


@pytest.fixture(scope="module")
def lin(dh):
    return design_model(dh)


@pytest.fixture(scope="module")
def rti(dh):
    return RTINMPC(head=dh, horizon=N).design()


@pytest.mark.parametrize("disturbance", ["output", "input"])
def test_one_iteration_on_a_linear_model_is_the_linear_mpc(disturbance, lin, dh):
    """On the linearised design head, one real-time iteration from any trajectory gives the linear MPC's first move
    (no terminal cost, DAQP on the same QP) to 1e-6 V, on every agreement case: free, rate-, bound-, p_max- and
    wall-limited, slack > 0, with a disturbance (measured: below 1e-12 V)."""
    st = MPCSettings(horizon=N, dp_max=DP, terminal="none", disturbance=disturbance)
    form = MPCFormulation(lin, st, dt=0.01, u_min=0.0, u_max=10.0)
    c = RTINMPC(head=dh, horizon=N, dp_max=DP, disturbance=disturbance, move_blocking=None).design(lin)
    sl = form.theta_slices
    rng = np.random.default_rng(0)
    for case, theta in agreement_cases(form):
        be = make_backend("daqp", {})
        g, lba, uba = form.vectors(theta)
        be.setup(form, g, lba, uba, None)
        u_mpc = be.solve(g, lba, uba).z[:4] + form.u_op
        x0, d = theta[sl["x0"]], theta[sl["d"]]
        u_prev = theta[sl["u_prev"]] + form.u_op
        r = theta[sl["Ys"]][:4] + form.y_op  # the (admissible) target the case holds over the horizon
        guess = (np.tile(x0, (N + 1, 1)) + rng.normal(size=(N + 1, lin.n_states)),
                 np.clip(np.tile(u_prev, (N, 1)) + rng.normal(size=(N, 4)), 0.0, 10.0))
        U, _, _ = c.iterate(x0, d, u_prev, r, iterations=1, guess=guess)
        assert np.max(np.abs(U[0] - u_mpc)) < 1e-6, case


def test_on_a_linear_model_it_runs_the_linear_mpc_closed_loop(lin, dh, default_plant):
    """Designed on the same linear model, with the same filter (no disturbance hold, no adaptation), the real-time NMPC and the
    linear MPC (DAQP, no terminal cost) give the same commands over a closed-loop run on the nonlinear head with
    sensor noise (1e-6 V; measured 1e-11 V). The D/A converter and the valve dead band are off for this check: a
    difference of 1e-13 V on a quantisation step would otherwise become one step (2.4 mV) and the runs would
    part."""
    kf = {"kf_q_x": 1e-4, "kf_q_d": 1e-2, "kf_r": 0.0138**2, "disturbance": "output", "dp_max": DP}
    c = RTINMPC(head=dh, horizon=N, kf_q_p=kf["kf_q_x"], disturbance_hold=0.0, move_blocking=None, kf_adapt=None,
                vent_hold=False, **kf).design(lin)  # as the MPC's
    m = MPC(backend="daqp", horizon=N, terminal="none", **kf).design(lin)
    plant = default_plant.replace(actuator=default_plant.actuator.replace(dac_bits=0, deadband=0.0))
    sc = Scenario.step_psi(before_psi=[1.0] * 4, after_psi=[1.2, 1.4, 1.6, 1.4], duration=0.6, seed=4)
    ra, rb = simulate(plant, c, sc), simulate(plant, m, sc)
    assert set(ra.status) == {"ok"} and not ra.fallback.any()
    np.testing.assert_allclose(ra.u, rb.u, rtol=0, atol=1e-6)


@pytest.mark.parametrize("disturbance", ["input", "output"])
def test_iterations_to_convergence_give_the_converged_nmpc(disturbance, dh, default_plant):
    """At fixed states, real-time iterations repeated until the plan stops moving (1e-10 V) reach the converged
    NMPC's first move (IPOPT to 1e-10) within 1e-3 V (measured: 1e-8 V): near an operating point, on a profile
    change with a disturbance (walls saturating), and late in a closed-loop transient of a large step (samples 40 and 45 of 0 -> 2 psi) (started
    from the real-time trajectory of that sample, as the real-time loop is). Early in that transient, while the
    flows ride their limits, full Gauss-Newton steps fall into two-cycles and do not converge (docs/mpc.md)."""
    kw = {"head": dh, "horizon": N, "disturbance": disturbance}
    nmpc = NMPC(ipopt_options={"ipopt.tol": 1e-10, "ipopt.max_iter": 500}, **kw).design()
    c = RTINMPC(move_blocking=None, **kw).design()  # the NMPC's problem: a command per sample
    d_in = np.array([0.03, -0.02, 0.01, 0.0]) if disturbance == "input" else np.array([0.3, -0.2, 0.1, 0.0])
    x1, u1 = _head.steady_state(psi_to_kpa(np.full(4, 1.0)), dh.head)
    x15, u15 = _head.steady_state(psi_to_kpa(np.full(4, 1.5)), dh.head)
    cases = [("small step", x1, np.zeros(4), u1, psi_to_kpa(np.full(4, 1.0)) + 1.0, None),
             ("profile, disturbance", x15, d_in, u15, psi_to_kpa(np.array([2.0, 1.0, 2.0, 1.0])), None)]
    # samples of a closed-loop transient 0 -> 2 psi: the state, disturbance and trajectory the loop had there
    snaps = {}
    probe = RTINMPC(move_blocking=None, **kw).design()
    step_member = probe._step_member

    def spy(m, y, r):
        if probe._k in (40, 45):
            snaps[probe._k] = (m.ekf.x_prior.copy(), m.ekf.d_prior.copy(), m.u_prev.copy(), r.copy(),
                               m.Xb.copy(), m.Ub.copy())
        return step_member(m, y, r)

    probe._step_member = spy
    simulate(default_plant, probe, Scenario.step_psi(before_psi=[0.0] * 4, after_psi=[2.0] * 4, duration=0.46,
                                                    seed=2))
    for k, (x, d, up, r, Xb, Ub) in snaps.items():
        cases.append((f"transient sample {k}", x, d, up, r, (Xb, Ub)))
    for name, x, d, up, r, guess in cases:
        U_ref, status = nmpc.solve_at(x, d, up, r)
        assert status == "ok", name
        U, _, k = c.iterate(x, d, up, r, iterations=200, tol=1e-10, guess=guess)
        assert k < 200, f"{name}: not converged"
        assert np.max(np.abs(U[0] - U_ref[0])) < 1e-3, name


@pytest.mark.parametrize("disturbance", ["output", "input"])
def test_move_blocking_on_a_linear_model_is_the_linear_mpcs_qp_over_held_plans(disturbance, lin, dh):
    """With move blocking, one real-time iteration on the linearised design head solves the linear MPC's QP (no
    terminal cost) restricted to plans held over each block (``U = Tu Z``, the slacks free; solved here by DAQP on
    the explicit reduced QP): the same plan to 1e-6 V on every agreement case (measured: 3e-14 V), held over each
    block."""
    import daqp
    import scipy.linalg

    blocks = (1, 1, 1, 2, 3, 5, 7)
    st = MPCSettings(horizon=N, dp_max=DP, terminal="none", disturbance=disturbance)
    form = MPCFormulation(lin, st, dt=0.01, u_min=0.0, u_max=10.0)
    c = RTINMPC(head=dh, horizon=N, dp_max=DP, disturbance=disturbance, move_blocking=blocks).design(lin)
    nb = len(blocks)
    Tu = np.kron(np.eye(nb)[np.repeat(np.arange(nb), blocks)], np.eye(4))  # (4N, 4 nb)
    T = scipy.linalg.block_diag(Tu, np.eye(form.n - 4 * N))
    first = np.cumsum((0,) + blocks[:-1])  # each block's first sample: its bound rows stand for the block's
    keep = np.concatenate([(4 * first[:, None] + np.arange(4)).ravel(), np.arange(4 * N, form.n)])
    sl = form.theta_slices
    rng = np.random.default_rng(0)
    for case, theta in agreement_cases(form):
        g, lba, uba = form.vectors(theta)
        bu = np.concatenate([np.asarray(form.ubx)[keep], uba])
        bl = np.concatenate([np.asarray(form.lbx)[keep], lba])
        z, _, flag, _ = daqp.solve(T.T @ np.asarray(form.H) @ T, T.T @ g, np.asarray(form.Acon) @ T,
                                   np.where(np.isfinite(bu), bu, 1e30), np.where(np.isfinite(bl), bl, -1e30))
        assert flag in (1, 2), case
        U_ref = (Tu @ z[:4 * nb]).reshape(N, 4) + form.u_op
        x0, d = theta[sl["x0"]], theta[sl["d"]]
        u_prev = theta[sl["u_prev"]] + form.u_op
        r = theta[sl["Ys"]][:4] + form.y_op
        guess = (np.tile(x0, (N + 1, 1)) + rng.normal(size=(N + 1, lin.n_states)),
                 np.clip(np.tile(u_prev, (N, 1)) + rng.normal(size=(N, 4)), 0.0, 10.0))
        U, _, _ = c.iterate(x0, d, u_prev, r, iterations=1, guess=guess)
        assert np.max(np.abs(U - U_ref)) < 1e-6, case
        for b, n_b in zip(first, blocks):  # (iterate returns the step from its start: held to rounding)
            assert np.ptp(U[b:b + n_b], axis=0).max() < 1e-12, case


def test_move_blocking_default_and_bad_blocks(dh):
    """The default blocks grow from single samples (``"auto"``: three single samples, then 2, 3, 5, ... and the
    rest); ``None`` or all-ones blocks are a command per sample; blocks that do not sum to the horizon, or are not
    positive whole samples, are refused with a message that names them."""
    from mimo_cmp.controllers.mpc.rti import RTI_MOVE_BLOCKS, default_move_blocks

    assert default_move_blocks(20) == RTI_MOVE_BLOCKS == (1, 1, 1, 2, 3, 5, 7)
    assert default_move_blocks(10) == (1, 1, 1, 2, 5) and default_move_blocks(5) == (1, 1, 1, 2)
    assert default_move_blocks(4) is None and default_move_blocks(1) is None
    for n in range(1, 61):
        b = default_move_blocks(n)
        assert b is None or (sum(b) == n and all(x >= y for x, y in zip(b[1:], b[:-1])))
    assert RTINMPC(head=dh, horizon=N).blocks == RTI_MOVE_BLOCKS
    assert RTINMPC(head=dh, horizon=N, move_blocking=None).blocks is None
    assert RTINMPC(head=dh, horizon=3, move_blocking=(1, 1, 1)).blocks is None
    c = RTINMPC(head=dh, horizon=6, move_blocking=[2, 4])
    assert c.blocks == (2, 4) and type(c)(**c.hyperparameters()).blocks == (2, 4)
    with pytest.raises(ValueError, match="sum"):
        RTINMPC(head=dh, horizon=N, move_blocking=(1, 2, 3))
    with pytest.raises(ValueError, match=r"move_blocking\[1\]"):
        RTINMPC(head=dh, horizon=3, move_blocking=(3, 0))
    with pytest.raises(TypeError, match="move_blocking"):
        RTINMPC(head=dh, horizon=N, move_blocking=20)
    for bad in ("fast", "1,1,18"):
        with pytest.raises(ValueError, match="move_blocking"):
            RTINMPC(head=dh, horizon=N, move_blocking=bad)


def test_move_blocking_keeps_the_closed_loop(dh, default_plant):
    """On the nonlinear head with noise, the default blocks (28 commands in the QP instead of 80) and a command per
    sample give the same response times on a large step and a profile step (within one sample; measured: equal),
    every QP solved, and the applied plan held over each block."""
    scs = [Scenario.step_psi(before_psi=[0.0] * 4, after_psi=[2.0] * 4, duration=0.8, seed=1),
           Scenario.step_psi(before_psi=[1.5] * 4, after_psi=[2.0, 1.0, 2.0, 1.0], duration=0.8, seed=2)]
    blocked = RTINMPC(head=dh, horizon=N, dp_max=DP).design()
    free = RTINMPC(head=dh, horizon=N, dp_max=DP, move_blocking=None).design()
    for sc in scs:
        a, b = simulate(default_plant, blocked, sc), simulate(default_plant, free, sc)
        assert set(a.status) == {"ok"} and not a.fallback.any()
        np.testing.assert_allclose(metrics.response_time(a), metrics.response_time(b), atol=0.011)
    plan = blocked._members[0].plan
    for b, n_b in zip(np.cumsum((0,) + blocked.blocks[:-1]), blocked.blocks):
        assert np.array_equal(plan[b:b + n_b], np.repeat(plan[b:b + 1], n_b, axis=0))


def test_contract_and_bumpless_start(rti):
    """The executable contract; started at a held profile the first commands are the holding ones (1e-9 V)."""
    check_controller(RTINMPC(head=rti.head, horizon=5))
    y0 = psi_to_kpa(np.array([1.0, 1.3, 1.6, 1.2]))
    u0 = y0 / 10.0
    rti.reset(y0=y0, u0=u0)
    for _ in range(3):
        np.testing.assert_allclose(rti.step(y0, y0), u0, atol=1e-9)
        assert rti.info.status == "ok" and not rti.info.fallback


def test_info_reports_the_two_phases(rti):
    """``info`` is an RTIStepInfo: the feedback (measurement to command) and preparation times, per member and in
    total, positive and adding up to the step's solver time."""
    y0 = psi_to_kpa(np.full((2, 4), 1.0))
    rti.reset(y0=y0, u0=y0 / 10.0)
    rti.step(y0, y0 + 1.0)
    info = rti.info
    assert isinstance(info, RTIStepInfo)
    assert info.feedback_times.shape == (2,) and np.all(info.feedback_times > 0)
    assert np.all(info.preparation_times > 0)
    assert info.feedback_time == pytest.approx(info.feedback_times.sum())
    assert info.feedback_time + info.preparation_time == pytest.approx(info.solve_time, rel=1e-6)
    assert rti.design_info()["sensitivities"]["mode"] in ("compiled", "vm")


def test_large_step_on_the_nonlinear_head(rti, default_plant):
    """0 -> 2 psi in every zone from a vented head, designed on the design head and judged on the calibrated head
    with noise: every QP solved (no fallback), every zone settles within 0.5 s (measured 0.31-0.34 s), steady-state
    error below 0.02 psi, rate and command limits respected."""
    sc = Scenario.step_psi(before_psi=[0.0] * 4, after_psi=[2.0] * 4, duration=1.5, seed=1)
    res = simulate(default_plant, rti, sc)
    assert set(res.status) == {"ok"} and not res.fallback.any()
    assert np.all(metrics.response_time(res) < 0.5), metrics.response_time(res)
    assert np.all(kpa_to_psi(metrics.steady_state_error(res, window=0.5)) < 0.02)
    assert np.all(np.abs(np.diff(res.u, axis=0)) <= rti.settings.du_max + 1e-9)
    assert np.all(res.u >= rti.u_min) and np.all(res.u <= rti.u_max)


def test_vented_chamber_stays_vented(rti, default_plant):
    """Chambers held at 0 psi beside chambers at 3.5 psi, although the noise reads below 0 kPa about half of the
    time. By default their disturbance estimates are held while they are vented (``vent_hold``: at the vent the
    readings say nothing about a valve's offset) and their true pressure stays at 0 (below 1e-5 psi; measured
    1.3e-7). Without the hold the estimate is still kept physical and the pressure stays within 0.005 psi
    (measured 0.0033; the plain filter with ``kf_q_p`` 1e-3, the default before, 0.0013); without the hold and
    without the projection the filter follows the noise below 0 and the controller lifts the chambers by twice
    as much or more (measured 0.0071; that plain filter 0.0135)."""
    from mimo_cmp.controllers.mpc.estimation import ExtendedKalmanFilter
    from mimo_cmp.controllers.mpc.nmpc import filter_noise

    class Unprojected(RTINMPC):
        def _new_filter(self):
            q_x, q_d = filter_noise(self.model, self.settings, self.kf_q_p)
            return ExtendedKalmanFilter(self.model, q_x=q_x, q_d=q_d, r=self.settings.kf_r, project=False,
                                        adapt=self.kf_adapt)

    sc = Scenario.step_psi(before_psi=[3.5, 0.0, 3.5, 0.0], after_psi=[3.5, 0.0, 3.5, 0.0], duration=1.0, seed=5)
    ctrls = [RTINMPC(head=rti.head, horizon=N, dp_max=psi_to_kpa(3.6)).design(),
             RTINMPC(head=rti.head, horizon=N, dp_max=psi_to_kpa(3.6), vent_hold=False).design(),
             Unprojected(head=rti.head, horizon=N, dp_max=psi_to_kpa(3.6), vent_hold=False).design()]
    runs = [simulate(default_plant, c, sc) for c in ctrls]
    peaks = [np.max(np.abs(kpa_to_psi(res.p[:, [1, 3]]))) for res in runs]
    assert np.mean(runs[0].y[:, [1, 3]] < 0) > 0.3
    assert peaks[0] < 1e-5 and peaks[1] < 0.005 and peaks[2] > 2 * peaks[1], peaks
    ekf = ctrls[0]._members[0].ekf
    np.testing.assert_array_equal(ekf.d[[1, 3]], 0.0)  # held at the start's estimate (0 V at the vent)
    assert ctrls[0].design_info()["disturbance_hold"]["vented_zones"] is True
    assert ctrls[1].hyperparameters()["vent_hold"] is False


def test_default_filter_is_quiet_at_rest_and_the_plain_one_is_not(dh, default_plant):
    """At rest (every chamber held at 1.5 psi for 2 s) the default filter's adaptation keeps the disturbance
    variance at its quiet level, and the sensor's noise moves the commands less than half as much as with the
    plain filter (``kf_adapt=None``; measured command std over the last 1.5 s 0.011-0.016 V against
    0.035-0.045 V); the true pressures wander less (0.0006-0.0011 psi std against 0.0011-0.0015)."""
    sc = Scenario.step_psi(before_psi=[1.5] * 4, after_psi=[1.5] * 4, duration=2.0, seed=2)
    adaptive = make("nmpc_rti", dh)
    plain = make("nmpc_rti", dh, kf_adapt=None)
    assert adaptive.kf_adapt is not None and plain.kf_adapt is None
    assert adaptive.design_info()["estimator_adaptation"] == adaptive.kf_adapt.to_dict()
    runs = {k: simulate(default_plant, c, sc) for k, c in (("adaptive", adaptive), ("plain", plain))}
    u_std = {k: r.u[50:].std(axis=0) for k, r in runs.items()}
    p_std = {k: kpa_to_psi(r.p[50:]).std(axis=0) for k, r in runs.items()}
    assert np.all(u_std["adaptive"] < 0.5 * u_std["plain"]), u_std
    assert np.all(p_std["adaptive"] < p_std["plain"]), p_std
    ekf = adaptive._members[0].ekf
    assert np.all(ekf.score >= 0) and np.all(np.isfinite(ekf.score))
    with pytest.raises(TypeError, match="kf_adapt"):
        RTINMPC(head=dh, kf_adapt={"quiet_ratio": 0.1})


def test_adaptation_table_over_seeds_reads_its_own_rows(default_plant):
    """``estimator_adaptation_table`` (``mimo-cmp run mpc_benchmark --adaptation-only``): per seed, the variants'
    coupling over the paper's PI's and event IAE over the better reference's are the rows' own ratios; the summary
    counts the steps above the PI's; on seed 0 the default filter's worst coupling ratio is below the plain
    filter's (measured 1.00 against 1.19) and its event IAEs within 1.5x the better reference's (measured 0.73,
    1.28, 1.29). Bad seeds or no variants are refused."""
    from mimo_cmp.evaluation.mpc_speed import adaptation_summary, estimator_adaptation_table

    df = estimator_adaptation_table(default_plant, seeds=(0,))
    rti = df[df.controller == "nmpc_rti"]
    assert set(rti.variant) == {"adaptive", "plain"} and set(df[df.controller != "nmpc_rti"].variant) == {""}
    pi = df[df.controller == "pi_paper_t2"].set_index("scenario")
    refs = df[df.controller.isin(["pi_paper_t2", "lqi"])].groupby("scenario").event_iae_psi_s.min()
    for r in rti.itertuples():
        if r.group == "single":
            assert r.coupling_over_pi == pytest.approx(r.coupling_peak_psi / pi.loc[r.scenario, "coupling_peak_psi"])
        else:
            assert r.iae_over_best_reference == pytest.approx(r.event_iae_psi_s / refs[r.scenario])
    summ = adaptation_summary(df).set_index("variant")
    worst = rti[rti.group == "single"].groupby("variant").coupling_over_pi.max()
    assert summ.loc["adaptive", "coupling_over_pi_max"] == worst["adaptive"] < worst["plain"]
    assert summ.loc["plain", "steps_above_pi"] == int((rti[(rti.variant == "plain") & (rti.group == "single")]
                                                       .coupling_over_pi > 1).sum())
    assert rti[(rti.variant == "adaptive") & (rti.group == "disturbance")].iae_over_best_reference.max() <= 1.5
    with pytest.raises(ValueError, match="seed"):
        estimator_adaptation_table(default_plant, seeds=())
    with pytest.raises(ValueError, match="variants"):
        estimator_adaptation_table(default_plant, seeds=(0,), variants={})


def test_solver_failure_falls_back_to_hold(dh):
    """A QP that DAQP does not finish (iteration limit 1 on a constrained cold start) is reported (max_iter), flagged
    as a fallback, and the last command is held."""
    c = RTINMPC(head=dh, horizon=N, solver_settings={"iter_limit": 1}).design()
    c.reset(y0=np.zeros(4), u0=np.zeros(4))
    u = c.step(np.zeros(4), psi_to_kpa(np.array([1.0, 1.8, 1.0, 1.0])))
    assert c.info.status == "max_iter" and c.info.fallback and c.info.fallbacks.tolist() == [True]
    np.testing.assert_array_equal(u, np.zeros(4))


def test_vm_fallback_gives_the_same_commands(dh, default_plant, monkeypatch):
    """Without a compiler (MIMO_CMP_NO_COMPILE=1) the sensitivities and the estimator's prediction run on CasADi's VM
    and the preparation's kernels in NumPy, say so, and the commands are the compiled ones: bit for bit without move
    blocking (the generated code rounds as the VM does), to rounding with it (the compiled preparation's products
    are summed in another order: 1e-14 in the QP's data). The D/A converter and the valve dead band are off for
    this check: a difference of 1e-14 V on a quantisation step would otherwise become one step (2.4 mV)."""
    plant = default_plant.replace(actuator=default_plant.actuator.replace(dac_bits=0, deadband=0.0))
    sc = Scenario.step_psi(before_psi=[1.0] * 4, after_psi=[1.2, 1.3, 1.3, 1.2], duration=0.2, seed=1)
    free = simulate(plant, RTINMPC(head=dh, horizon=N, move_blocking=None).design(), sc)
    compiled = RTINMPC(head=dh, horizon=N).design()
    a_info = compiled.design_info()
    a = simulate(plant, compiled, sc)
    monkeypatch.setenv("MIMO_CMP_NO_COMPILE", "1")
    c = RTINMPC(head=dh, horizon=N).design()
    info = c.design_info()
    assert info["sensitivities"]["mode"] == "vm" and info["estimator_prediction"]["mode"] == "vm"
    assert a_info["estimator_prediction"]["mode"] == "compiled"
    b = simulate(plant, c, sc)
    np.testing.assert_allclose(a.u, b.u, rtol=0, atol=1e-9)
    assert np.array_equal(simulate(plant, RTINMPC(head=dh, horizon=N, move_blocking=None).design(), sc).u, free.u)


def test_registered_and_bad_arguments(dh):
    c = make("nmpc_rti", dh)
    assert isinstance(c, RTINMPC) and c.settings.horizon == RTI_HORIZON and c.settings.disturbance == "input"
    assert make("nmpc_rti", dh, dp_max=psi_to_kpa(1.0)).settings.dp_max == pytest.approx(psi_to_kpa(1.0))
    for bad in ({"horizon": 0}, {"q_weight": 1.0}, {"smooth_flow": 0.0}, {"n_substeps": 0}, {"kf_q_p": -1.0},
                {"solver_settings": {"tolerance": 1e-3}}, {"disturbance": "state"}):
        with pytest.raises(ValueError):
            RTINMPC(head=dh, **bad)
    with pytest.raises(TypeError, match="head"):
        RTINMPC(head="a head")
    with pytest.raises(TypeError, match="LinearModel"):
        RTINMPC(head=dh, horizon=3).design("a model")
    with pytest.raises(ValueError, match="x0"):
        RTINMPC(head=dh, horizon=N).iterate(np.zeros(3), np.zeros(4), np.zeros(4), np.zeros(4))


def test_input_disturbance_model_rejects_supply_drop_and_leak_better(dh, default_plant):
    """Why the NMPC family's default is the input (valve offset) disturbance: on a 30 % supply drop and a leak in
    chamber 1 (the comparison's events, shortened), the effect of the event (IAE of the true pressures against the
    event-free twin) is at least 2 times smaller than with the output disturbance (measured 5.1 and 3.1 times with
    the default adaptive filter; 7.4 and 5.8 with the plain one)."""
    from mimo_cmp.sim.events import Leak, SupplyDrop

    level = psi_to_kpa(np.full(4, 1.5))
    iae = {}
    for name, ev in (("supply", SupplyDrop(t_start=0.2, fraction=0.3)), ("leak", Leak(chamber=1, t_start=0.2,
                                                                                        conductance=0.3))):
        sc = Scenario(1.2, [0.0], [level], p0=level, seed=3, events=(ev,))
        twin = Scenario(1.2, [0.0], [level], p0=level, seed=3)
        for dist in ("input", "output"):
            c = RTINMPC(head=dh, horizon=N, disturbance=dist).design()
            ev_res = metrics.event_response(simulate(default_plant, c, sc), simulate(default_plant, c, twin),
                                            t_event=0.2)
            iae[name, dist] = float(np.sum(ev_res["iae_dev_kpa_s"]))
    for name in ("supply", "leak"):
        assert iae[name, "input"] * 2 < iae[name, "output"], iae


def test_failed_preparation_falls_back(dh):
    """Weights that leave commands without any cost (no tracking of zones 2-4, no command or rate penalty) give a
    condensed Hessian that is not positive definite: the preparation fails, the step reports ``"error"``, falls
    back to the last command, and the loop goes on."""
    c = RTINMPC(head=dh, horizon=N, q_y=(1.0, 0.0, 0.0, 0.0), r_u=0.0, r_du=0.0).design()
    y0 = psi_to_kpa(np.full(4, 1.0))
    c.reset(y0=y0, u0=y0 / 10.0)
    for _ in range(2):
        u = c.step(y0, y0 + 1.0)
        assert c.info.status == "error" and c.info.fallback
        np.testing.assert_array_equal(u, y0 / 10.0)


def test_disturbance_hold_is_offset_free_and_leaves_events_alone(dh, default_plant):
    """The disturbance hold after a set-point change (``disturbance_hold``, ``disturbance_release``): a step in
    chamber 2 with a leak in chamber 2 from the start (a disturbance the hold must not keep out): every zone still
    settles to its set pressure (steady error below 0.005 psi; the sensor's noise std is 0.002 psi) once the hold is
    released; and at a constant set point (a supply drop) the hold never acts: the commands are bit-identical to
    those without it."""
    from mimo_cmp.sim.events import Leak, SupplyDrop

    hold = {"disturbance_hold": 0.2, "disturbance_release": 0.1}
    p0, r = psi_to_kpa(np.array([1.5, 0.5, 1.5, 1.5])), psi_to_kpa(np.full(4, 1.5))
    sc = Scenario(1.5, [0.0], [r], p0=p0, seed=2, events=(Leak(chamber=2, t_start=0.0, conductance=0.3),))
    c = make("nmpc_rti", dh, **hold)
    assert c.disturbance_hold == 0.2 and c.disturbance_release == 0.1
    res = simulate(default_plant, c, sc)
    assert set(res.status) == {"ok"}
    assert np.all(kpa_to_psi(np.abs(metrics.steady_state_error(res, window=0.4))) < 0.005)
    sd = Scenario(0.8, [0.0], [r], p0=r, seed=3, events=(SupplyDrop(t_start=0.2, fraction=0.3),))
    a = simulate(default_plant, make("nmpc_rti", dh, disturbance_hold=0.0), sd)
    b = simulate(default_plant, make("nmpc_rti", dh, **hold), sd)
    np.testing.assert_array_equal(a.u, b.u)
    with pytest.raises(ValueError, match="disturbance_hold"):
        RTINMPC(head=dh, disturbance_hold=-0.1)
    with pytest.raises(ValueError, match="disturbance_release"):
        RTINMPC(head=dh, disturbance_release=float("nan"))
    with pytest.raises(ValueError, match="hold_min_step"):
        RTINMPC(head=dh, hold_min_step=0.0)


def test_a_step_holds_every_zones_disturbance_by_default(dh, default_plant):
    """``hold_scope``: a step of chamber 2 alone holds the disturbance estimate of every zone (``"all"``, the
    default) or of chamber 2 only (``"stepped"``), for ``disturbance_hold`` s, then releases it over
    ``disturbance_release`` s; and on the suite's chamber-3 step (the neighbours pre-inflated, the design head's
    walls 20 % off) holding every zone keeps the neighbours' coupling peak at least 25 % lower with the plain
    filter (``kf_adapt=None``, ``kf_q_p`` 1e-3, the default before; measured: 0.0091 against 0.0164 psi; the
    paper's PI 0.0097). With the default adaptive filter, whose quiet level follows the neighbours' transient
    slowly anyway, both are below the PI's on this step (measured 0.0089 and 0.0085 psi; over noise seeds 0-5 the
    largest coupling ratio to the PI's is 1.05 with every zone held and 1.17 with the stepped zone only)."""
    from mimo_cmp import scenarios as S
    from mimo_cmp.evaluation.table import controller_rows

    y0 = psi_to_kpa(np.array([1.0, 1.0, 1.0, 1.0]))
    r = psi_to_kpa(np.array([1.0, 2.0, 1.0, 1.0]))
    for scope, held in (("all", [0.0, 0.0, 0.0, 0.0]), ("stepped", [1.0, 0.0, 1.0, 1.0])):
        c = make("nmpc_rti", dh, hold_scope=scope)
        assert c.hold_scope == scope and c.hyperparameters()["hold_scope"] == scope
        c.reset()
        c.step(y0, y0)  # the first sample, its set pressures those it starts at: nothing held
        ekf = c._members[0].ekf
        assert ekf._d_weight is None
        c.step(y0, r)
        np.testing.assert_array_equal(ekf._d_weight, held)
        weights = []
        for _ in range(int(round((c.disturbance_hold + c.disturbance_release) / c.dt)) + 2):
            c.step(y0, r)
            weights.append(np.ones(4) if ekf._d_weight is None else ekf._d_weight.copy())
        assert np.all(np.diff(np.array(weights), axis=0) >= 0.0)  # released, never held again
        np.testing.assert_array_equal(weights[-1], np.ones(4))
    entries = [e for e in S.suite(seed=0) if e.name == "single_c3_1psi"]
    from mimo_cmp.evaluation.mpc_speed import ADAPTATION_VARIANTS as filters
    rows = {(scope, f): controller_rows("nmpc_rti", make("nmpc_rti", dh, hold_scope=scope, **kw), entries, dh,
                                        default_plant)[0]["single_c3_1psi"]
            for scope in ("all", "stepped") for f, kw in filters.items()}
    peaks = {k: r["coupling_peak_psi"] for k, r in rows.items()}
    assert peaks[("all", "plain")] < 0.75 * peaks[("stepped", "plain")], peaks
    pi = controller_rows("pi_paper_t2", make("pi_paper_t2", dh), entries, dh, default_plant)[0]["single_c3_1psi"]
    assert max(peaks[("all", "adaptive")], peaks[("stepped", "adaptive")]) < pi["coupling_peak_psi"], (peaks, pi)
    with pytest.raises(ValueError, match="hold_scope"):
        RTINMPC(head=dh, hold_scope="neighbours")


def test_delay_compensation_predicts_through_the_pending_commands(dh):
    """``delay``: the estimator is told the command that reaches the valves (the one computed ``delay`` samples
    earlier), the problem starts from the estimator's prediction carried ``delay`` samples ahead through the
    pending commands, and ``Psi`` is that state's Jacobian (against central differences, 1e-5 relative)."""
    c = make("nmpc_rti", dh, delay=2)
    assert c.delay == 2 and c.hyperparameters()["delay"] == 2
    y0 = psi_to_kpa(np.array([1.0, 1.0, 1.0, 1.0]))
    r = psi_to_kpa(np.array([1.5, 1.0, 1.2, 1.0]))
    c.reset()
    computed = [c.step(y0, r) for _ in range(4)]
    m = c._members[0]
    # the valves got the command of two samples before; the two since are still on their way
    np.testing.assert_array_equal(m.ekf._u_last, computed[1])
    assert [p.tolist() for p in m.pending] == [computed[2].tolist(), computed[3].tolist()]
    ev = c.model.evaluator(1)
    x, d = m.ekf.x_prior, m.ekf.d_prior
    for u in m.pending:
        x = ev.evaluate(x[None, :], c.model.command(u, d)[None, :])[0][0]
    ahead, Psi = c._ahead(m)
    np.testing.assert_array_equal(ahead, x)
    np.testing.assert_array_equal(m.Xb[0], ahead)  # the trajectory the preparation linearised along
    nz = c._nx + 4
    fd = np.empty((nz, nz))
    z0 = np.concatenate([m.ekf.x_prior, m.ekf.d_prior])
    for i in range(nz):
        h = 1e-6 * max(1.0, abs(z0[i]))
        zs = []
        for sign in (1.0, -1.0):
            z = z0.copy()
            z[i] += sign * h
            m.ekf.x_prior, m.ekf.d_prior = z[:c._nx], z[c._nx:]  # the prediction [x; d], moved in entry i
            zs.append(np.concatenate([c._ahead(m)[0], m.ekf.d_prior]))
        fd[:, i] = (zs[0] - zs[1]) / (2 * h)
    np.testing.assert_allclose(Psi, fd, rtol=1e-5, atol=1e-7 * np.abs(fd).max())
    for bad in (-1, 1.5, True, "1"):
        with pytest.raises((TypeError, ValueError), match="delay"):
            RTINMPC(head=dh, delay=bad)


def test_delay_compensation_keeps_the_fast_chamber_settling_under_one_sample_of_delay(dh, default_plant,
                                                                                      delay_response_times):
    """One sample of computation delay (``simulate(..., delay=1)``) on the suite's chamber-4 step and 2 psi
    all-zone step: told the delay (``delay=1``) the real-time NMPC settles within 0.06 s of its delay-free
    response (measured 0.17 against 0.11 s and 0.42 against 0.42 s), and so it does uncompensated with its
    default filter (0.17 and 0.42 s: at rest the adaptive filter does not chase what the delay does to its
    predictions); with the plain filter (``kf_adapt=None``) uncompensated it crawls on chamber 4 (3.99 s with move
    blocking, never settling inside 0.02 psi without)."""
    from mimo_cmp import scenarios as S
    from mimo_cmp.evaluation.table import controller_rows

    free, late, told = delay_response_times("nmpc_rti", dh, ("single_c4_1psi", "uniform_2psi"))
    assert np.all(np.isfinite(free)) and np.all(told <= free + 0.06 + 1e-9), (free, told)
    assert np.all(late <= free + 0.06 + 1e-9), (free, late)
    entries = [e for e in S.suite(seed=0) if e.name == "single_c4_1psi"]
    plain_late = controller_rows("nmpc_rti", make("nmpc_rti", dh, kf_adapt=None), entries, dh, default_plant,
                                 delay=1)[0]["single_c4_1psi"]["response_time_s"]
    assert not np.isfinite(plain_late) or plain_late > told[0] + 0.5, plain_late


def test_step_runs_its_linear_algebra_on_one_blas_thread(rti):
    """Inside a step the OpenBLAS libraries run one thread for this thread (the condensing and factorisation are
    ~100 x 100: threads cost more than they save, docs/mpc.md); after it the previous setting is back."""
    from mimo_cmp.codegen import SingleThreadedBLAS

    blas = SingleThreadedBLAS()
    if not blas.active:
        pytest.skip("no OpenBLAS thread setting in this process")

    def count():  # the calling thread's setting: set to 1, read the previous, put it back
        n = [fn(1) for fn in blas._fns]
        for fn, k in zip(blas._fns, n):
            fn(k)
        return n

    outside = count()
    for fn in blas._fns:
        fn(2)
    seen = []
    step_member = rti._step_member

    def spy(m, y, r):
        seen.append(count())
        return step_member(m, y, r)

    rti._step_member = spy
    try:
        rti.reset(y0=np.full(4, 7.0), u0=np.full(4, 1.0))
        rti.step(np.full(4, 7.0), np.full(4, 8.0))
    finally:
        del rti._step_member
        after = count()
        for fn, k in zip(blas._fns, outside):
            fn(k)
    assert seen == [[1] * len(blas._fns)]
    assert after == [2] * len(blas._fns)


def test_compiled_preparation_is_the_numpy_one(dh, monkeypatch):
    """The move-blocked condensing recursion compiled (C calling SciPy's dgemm, the stages' additive rows computed in
    it) and in NumPy agree to rounding, on random Jacobians read in place from a strided ``[A B]`` block; the rest of the preparation compiled gives the
    NumPy path's least-distance problem to 1e-12; with ``MIMO_CMP_NO_COMPILE=1`` there are no kernels, the controller
    says so and runs NumPy, and its commands are the compiled run's to 1e-12 V."""
    from mimo_cmp.controllers.mpc import kernels

    c = RTINMPC(head=dh, horizon=N).design()
    kern = c._condense
    if kern is None:
        pytest.skip("no C compiler here: the NumPy recursion is the only one")
    rng = np.random.default_rng(3)
    nx, w, cu = c._nx, c._w, c._nx + 5
    jac = rng.normal(size=(N, nx, nx + 4))  # as the stage evaluator's buffer holds [A_j B_j]
    A, B = jac[:, :, :nx], jac[:, :, nx:]
    Fx, Xb, Ub = rng.normal(size=(N, nx)), rng.normal(size=(N + 1, nx)), rng.normal(size=(N, 4))
    E = np.zeros((N, 5, nx))  # the additive rows as the NumPy path makes them (input disturbance model)
    E[:, :4] = B.transpose(0, 2, 1)
    E[:, 4] = Fx - Xb[1:] - np.matmul(B, Ub[:, :, None])[:, :, 0]
    St_c, St_n = (np.zeros((N + 1, w, nx)) for _ in range(2))
    for St in (St_c, St_n):
        St[0, :nx] = np.eye(nx)
        St[1:] = rng.normal(size=St[1:].shape)  # last sample's numbers: overwritten
    with pytest.raises(ValueError, match="layout"):
        kern.bind(St_c, Xb, Ub[:-1], Fx, jac, True)
    kern.bind(St_c, Xb, Ub, Fx.ravel(), jac.ravel(), True)()
    kernels.condense_numpy(St_n, A, B, E, c._blk_rows, c._blk_of_sample, cu, c._St_Bb)
    np.testing.assert_allclose(St_c, St_n, rtol=1e-12, atol=1e-12)  # (random stages grow: relative)
    gap = St_c[1:, cu - 1]  # (the gaps' row: summed in another order than NumPy's matmul)
    np.testing.assert_allclose(gap[0], E[0, 4], rtol=0, atol=1e-13)
    # the rows beyond each stage's block are zero, and B_j' is in its block's rows
    for j, k in enumerate(c._blk_rows):
        assert not St_c[j + 1, k:].any()
    j = 5
    b = c._blk_of_sample[j]
    np.testing.assert_allclose(St_c[j + 1, cu + 4 * b:cu + 4 * b + 4],
                               St_c[j, cu + 4 * b:cu + 4 * b + 4] @ A[j].T + B[j].T, rtol=0, atol=1e-12)
    assert c.design_info()["condensing"]["mode"] == "compiled"
    # the rest of the preparation compiled (condensed QP -> least-distance form) against its NumPy, at a state of a
    # closed-loop run: M, the bounds' affine maps and the factor to rounding (measured: 3e-14, the factor bit for bit)
    sc = Scenario.step_psi(before_psi=[1.0] * 4, after_psi=[1.6, 1.2, 1.5, 1.1], duration=0.2, seed=3)
    from mimo_cmp.plants.params import Plant

    assert c._prepk is not None
    simulate(Plant.default(), c, sc)
    m = c._members[0]
    preps, compiled = [], c._prepk
    Xb0, Ub0 = m.Xb.copy(), m.Ub.copy()
    for prepk in (compiled, None):  # None: no preparer, so no binding: the NumPy path
        c._prepk, m.kern = prepk, None
        m.Xb[:], m.Ub[:] = Xb0, Ub0
        c._prepare(m)
        assert (m.kern is not None) == (prepk is not None)
        preps.append({k: np.array(v) for k, v in m.prep.items() if k != "split"})
    c._prepk = compiled
    # iterations at a fixed state (iterate rebinds the kernels to its own trajectory each time) agree too
    x1 = m.ekf.x_prior.copy()
    its = []
    for prepk in (compiled, None):
        c._prepk = prepk
        its.append(c.iterate(x1, m.ekf.d_prior, m.u_prev, psi_to_kpa(np.array([1.5, 1.2, 1.4, 1.1])), iterations=3)[0])
    c._prepk = compiled
    np.testing.assert_allclose(its[0], its[1], rtol=0, atol=1e-9)
    for k in ("M", "c0", "Cp", "RUi", "RUi4"):
        a, b = preps[0][k], preps[1][k]
        assert a.shape == b.shape and np.array_equal(np.isfinite(a), np.isfinite(b)), k
        fin = np.isfinite(b)
        np.testing.assert_allclose(a[fin], b[fin], rtol=0, atol=1e-12, err_msg=k)
    sc = Scenario.step_psi(before_psi=[1.0] * 4, after_psi=[1.6, 1.2, 1.5, 1.1], duration=0.2, seed=3)
    plant = Plant.default()
    plant = plant.replace(actuator=plant.actuator.replace(dac_bits=0, deadband=0.0))  # (see the VM fallback test)
    a = simulate(plant, c, sc)
    monkeypatch.setenv("MIMO_CMP_NO_COMPILE", "1")
    d = RTINMPC(head=dh, horizon=N).design()
    assert d._condense is None and d._prepk is None and d.design_info()["condensing"]["mode"] == "numpy"
    np.testing.assert_allclose(simulate(plant, d, sc).u, a.u, rtol=0, atol=1e-9)


def test_move_blocking_table_sets_the_blocks_beside_a_command_per_sample(default_plant):
    """``move_blocking_table`` (``mimo-cmp run mpc_benchmark --rti-only``, table ``rti_blocking``): on the suite's
    chamber-4 step and leak, the default blocks (28 QP commands) respond no later than a command per sample (80) and
    within one sample of it or faster (measured 0.11 against 0.15 s with the default filter; equal with the plain
    one), the coupling and the event IAE within 10 % (measured: 1.00 and 1.05), no wall excess; a fault or unknown
    scenario is refused."""
    from mimo_cmp.evaluation.mpc_speed import move_blocking_table

    df = move_blocking_table(default_plant, scenarios=["single_c4_1psi", "dist_leak_c1"])
    assert dict(zip(df.move_blocking, df.qp_commands)) == {"1-1-1-2-3-5-7": 28, "none": 80}
    b = df[df.move_blocking != "none"].set_index("scenario")
    assert b.loc["single_c4_1psi", "response_minus_unblocked_s"] <= 0.011
    assert 0.9 <= b.loc["single_c4_1psi", "coupling_over_unblocked"] <= 1.1
    assert 0.9 <= b.loc["dist_leak_c1", "iae_over_unblocked"] <= 1.1
    assert (df.dp_excess_peak_psi == 0).all() and (df.step_median_us > 0).all()
    with pytest.raises(ValueError, match="fault_supply_loss"):
        move_blocking_table(default_plant, scenarios=["fault_supply_loss"])


def test_compiled_tail_is_the_numpy_tail_and_refuses_a_plan_that_breaks_a_limit(dh, default_plant):
    """After the QP, the compiled tail (plan, limits, full step, shift, active set: ``kernels.finisher``) gives the
    NumPy tail's numbers at states of a closed-loop run (to 1e-12; measured 7e-15) and the same shifted active set;
    a plan outside the command range, or not finite, is refused (code 1) and leaves the trajectory as it was."""
    c = RTINMPC(head=dh, horizon=N, dp_max=DP).design()
    fin = c._finish
    if fin is None:
        pytest.skip("no C compiler here: the NumPy tail is the only one")
    caps = []
    bind = c._bind

    def spying_bind(m):  # the member's bound tail, its inputs copied before each call
        k = bind(m)
        finish = k.finish

        def spy():
            caps.append([np.array(a) for a in (k.wsol, k.vU, k.RUi, k.xi, m.St, m.Xb, m.Ub, k.lam, k.up_fin)])
            return finish()

        k.finish = spy
        return k

    c._bind = spying_bind
    res = simulate(default_plant, c, Scenario.step_psi(before_psi=[0.5] * 4, after_psi=[1.5, 0.9, 1.6, 1.2],
                                                       duration=0.3, seed=4))
    assert len(caps) == res.u.shape[0] and not res.fallback.any()  # every sample through the compiled tail
    U, sense = np.zeros((N, 4)), np.zeros(c._m, dtype=np.intc)
    for wsol, vU, RUi, xi, St, Xb, Ub, lam, u_prev in caps[::5]:
        Xb1, Ub1 = Xb.copy(), Ub.copy()
        assert fin.bind(wsol, vU, RUi, xi, St, Xb1, Ub1, lam, u_prev, U, sense)() == 0
        slack = fin.slack
        z = RUi @ (wsol[:c._nU] - vU)
        U_ref = z.reshape(-1, 4)[c._blk_of_sample]
        X = Xb + np.concatenate([xi, [1.0], z]) @ St
        np.testing.assert_allclose(U, U_ref, rtol=0, atol=1e-12)
        np.testing.assert_allclose(Xb1, np.vstack([X[1:], X[-1:]]), rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(Ub1, np.vstack([U_ref[1:], U_ref[-1:]]), rtol=0, atol=1e-12)
        ref = (np.where(lam != 0.0, 1, 0) | np.where(lam < 0.0, 2, 0))[c._shift_rows]
        assert np.array_equal(sense, ref)
        assert slack == pytest.approx(max(((wsol[c._nU:] - c._vS) / c._sigma).max(), 0.0), abs=1e-12)
    wsol, vU, RUi, xi, St, Xb, Ub, lam, u_prev = caps[-1]
    for bad in (np.full_like(vU, 1e3), np.full_like(vU, np.nan)):
        Xb1 = Xb.copy()
        assert fin.bind(wsol, vU + bad, RUi, xi, St, Xb1, Ub.copy(), lam, u_prev, U, sense)() == 1
        assert np.array_equal(Xb1, Xb)
