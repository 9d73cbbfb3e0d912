"""The nonlinear MPC: smooth flow limit in the prediction, convergence on large steps, fallback.

Designed on the design head (parameter errors), judged on the calibrated head with noise.
"""

import numpy as np
import pytest

from mimo_cmp import metrics
from mimo_cmp.plants import head as _head
from mimo_cmp.registry import MPC_SETTINGS, design_head
from mimo_cmp.sim.scenario import Scenario
from mimo_cmp.sim.simulator import simulate
from mimo_cmp.units import kpa_to_psi, psi_to_kpa

ca = pytest.importorskip("casadi")
from mimo_cmp.controllers.mpc.nmpc import (  # noqa: E402
    DEFAULT_SMOOTH_FLOW,
    NMPC,
    SmoothFlowOps,
    smooth_clip,
)

SSE_SPEC_PSI = 0.02


@pytest.fixture(scope="module")
def nmpc(default_plant):
    return NMPC(head=design_head(default_plant), **MPC_SETTINGS).design()


@pytest.mark.parametrize("width", [0.05, DEFAULT_SMOOTH_FLOW, 2.0])
def test_smooth_clip_error_is_bounded_by_the_width(width, default_plant):
    """|smooth_clip - clip| <= width ln 2 < width everywhere; the bound is reached at the corners."""
    h = default_plant.head
    lo, hi = -h.vent_max[:, None], h.fill_max[:, None]  # cm^3/s, per zone
    x = np.linspace(-3, 3, 20001)[None, :] * hi  # through both limits and far beyond
    x = np.concatenate([x, lo, hi], axis=1)  # exactly at the corners too
    err = np.abs(smooth_clip(x, lo, hi, width) - np.clip(x, lo, hi))
    assert np.max(err) <= width * np.log(2) + 1e-12
    assert np.max(err) > 0.99 * width * np.log(2)  # tight: the documented bound is not loose
    # between the limits the error decays exponentially with the distance to them
    # (log(1 + e^-z) <= e^-z), so at zero flow it is negligible and equilibria are not biased
    inside = (x > lo) & (x < hi)
    dist = np.where(inside, np.minimum(hi - x, x - lo), 0.0)
    decay = 2 * width * np.exp(-dist / width)
    assert np.all(err[inside] <= decay[inside] + 1e-12)
    zero_flow = np.abs(smooth_clip(np.zeros((4, 1)), lo, hi, width))
    assert np.all(zero_flow <= 2 * width * np.exp(-hi / width) + 1e-15)


def test_casadi_shim_is_the_numpy_formula_and_keeps_equilibria(default_plant):
    """The CasADi shim evaluates the same smooth clip; the smoothed head keeps the exact equilibria."""
    ops = SmoothFlowOps(0.5)
    x = np.linspace(-60, 60, 241)
    got = np.array(ops.clip(ca.DM(x), -20.0, 30.0)).ravel()
    np.testing.assert_allclose(got, smooth_clip(x, -20.0, 30.0, 0.5), rtol=0, atol=1e-12)
    h = default_plant.head
    f = ca.Function("f", *(lambda xs, us: ([xs, us], [_head.dynamics(xs, us, _head.casadi_params(h), ops)]))(
        ca.SX.sym("x", _head.NX), ca.SX.sym("u", 4)))
    xs, us = _head.steady_state(psi_to_kpa(np.array([1.0, 1.3, 1.6, 1.2])), h)
    dx = np.array(f(xs, us)).ravel()
    assert np.max(np.abs(dx)) < 1e-9  # kPa/s, cm^3/s: the steady state is one of the smoothed model too
    with pytest.raises(ValueError, match="width"):
        SmoothFlowOps(0.0)


def test_bumpless_start(nmpc):
    """Started at a held profile (inside the 0.5 psi wall limit), the NMPC keeps the holding command."""
    y0 = psi_to_kpa(np.array([1.0, 1.3, 1.6, 1.2]))
    u0 = y0 / 10.0
    nmpc.reset(y0=y0, u0=u0)
    for _ in range(3):
        np.testing.assert_allclose(nmpc.step(y0, y0), u0, atol=1e-6)
        assert nmpc.info.status == "ok" and not nmpc.info.fallback


def test_large_step_converges_and_settles(nmpc, default_plant):
    """0 -> 2 psi in every zone from a vented head: IPOPT converges at every step (no fallback), and every
    zone settles into the 0.02 psi band within 0.6 s (measured 0.27-0.35 s) with a steady-state error
    below 0.02 psi. With the exact, non-smooth clip IPOPT hit max_iter on every step of this move."""
    sc = Scenario.step_psi(before_psi=[0.0] * 4, after_psi=[2.0] * 4, duration=1.5, seed=1)
    res = simulate(default_plant, nmpc, sc)
    assert set(res.status) == {"ok"} and not res.fallback.any()
    assert np.all(kpa_to_psi(metrics.steady_state_error(res, window=0.5)) < SSE_SPEC_PSI)
    assert np.all(metrics.response_time(res) < 0.6), metrics.response_time(res)
    assert np.all(np.abs(np.diff(res.u, axis=0)) <= nmpc.settings.du_max + 1e-9)
    assert np.all(res.u >= nmpc.u_min) and np.all(res.u <= nmpc.u_max)


def test_iteration_limit_is_reported_and_falls_back_to_hold(default_plant):
    """With an iteration budget too small for a cold solve of a large step, the step reports max_iter,
    flags the fallback and holds the last command (no previous plan yet)."""
    c = NMPC(head=design_head(default_plant), horizon=5, ipopt_options={"ipopt.max_iter": 1}).design()
    y0 = np.zeros(4)
    c.reset(y0=y0, u0=np.zeros(4))
    u = c.step(y0, psi_to_kpa(np.full(4, 2.0)))
    assert c.info.status == "max_iter" and c.info.fallback
    assert c.info.statuses == ("max_iter",) and c.info.fallbacks.tolist() == [True]
    np.testing.assert_array_equal(u, np.zeros(4))


def test_bad_arguments_are_clear_errors(default_plant):
    for bad in ({"smooth_flow": 0.0}, {"smooth_flow": float("nan")}, {"n_substeps": 0},
                {"disturbance_filter": 0.0}, {"horizon": 0}, {"q_weight": 1.0}):
        with pytest.raises(ValueError):
            NMPC(head=default_plant, **bad)
    with pytest.raises(TypeError, match="head"):
        NMPC(head="not a head")
    from mimo_cmp.plants.linear import paper_model

    with pytest.raises(TypeError, match="head"):
        NMPC(head=default_plant, horizon=3).design(paper_model())


def test_estimator_options(default_plant):
    """The NMPC family's default estimator is the EKF with an input (valve offset) disturbance; the open-loop DMC
    scheme of before is kept as ``estimator="dmc"`` and estimates an output disturbance only."""
    from mimo_cmp.controllers.mpc.nmpc import DEFAULT_NMPC_DISTURBANCE, NMPC_KF_Q_D

    c = NMPC(head=default_plant, horizon=3)
    assert c.estimator == "ekf" and c.settings.disturbance == DEFAULT_NMPC_DISTURBANCE == "input"
    assert c.settings.kf_q_d == NMPC_KF_Q_D
    assert NMPC(head=default_plant, horizon=3, estimator="dmc").settings.disturbance == "output"
    with pytest.raises(ValueError, match="output"):
        NMPC(head=default_plant, horizon=3, estimator="dmc", disturbance="input")
    with pytest.raises(ValueError, match="estimator"):
        NMPC(head=default_plant, horizon=3, estimator="kalman")
    with pytest.raises(ValueError, match="kf_q_p"):
        NMPC(head=default_plant, horizon=3, kf_q_p=-1.0)


@pytest.mark.parametrize("estimator", ["ekf", "dmc"])
def test_bumpless_with_either_estimator(estimator, default_plant):
    """Started at a held profile, either estimator keeps the holding command (1e-6 V)."""
    c = NMPC(head=design_head(default_plant), horizon=5, estimator=estimator).design()
    y0 = psi_to_kpa(np.array([1.0, 1.3, 1.6, 1.2]))
    c.reset(y0=y0, u0=y0 / 10.0)
    for _ in range(2):
        np.testing.assert_allclose(c.step(y0, y0), y0 / 10.0, atol=1e-6)


def test_solve_at_is_the_closed_loop_solution(default_plant):
    """``solve_at`` (the accuracy reference of the real-time NMPC) solves the NLP of a sample: at the held
    equilibrium its plan holds the command."""
    c = NMPC(head=design_head(default_plant), horizon=5).design()
    y0 = psi_to_kpa(np.array([1.0, 1.3, 1.6, 1.2]))
    x, u = _head.steady_state(y0, c.head)
    U, status = c.solve_at(x, np.zeros(4), u, y0)
    assert status == "ok" and U.shape == (5, 4)
    np.testing.assert_allclose(U, np.tile(u, (5, 1)), atol=1e-6)
    with pytest.raises(ValueError, match="x0"):
        c.solve_at(np.zeros(3), np.zeros(4), u, y0)
