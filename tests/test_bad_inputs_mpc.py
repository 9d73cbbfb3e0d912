"""Catalogue of bad inputs to the MPC family (issue 13): each one refused with a clear error.

Every case asserts the error type and that the message names the parameter (and, where it is
a value, the value), so a user can act on it. The settings of every QP backend are checked by
type and range when the controller is *built*, not at its first solve.
"""

import os

import numpy as np
import pytest

from mimo_cmp.controllers.lqi import LQI
from mimo_cmp.controllers.mpc import MPC, make_backend
from mimo_cmp.controllers.mpc.ltv import LTVMPC
from mimo_cmp.controllers.mpc.nmpc import NMPC
from mimo_cmp.controllers.scheduled import ScheduledDecoupler, ScheduledLQI
from mimo_cmp.plants.linear import paper_model
from mimo_cmp.units import psi_to_kpa

Y = psi_to_kpa(np.full(4, 1.0))


def _casadi_plugin(name):
    import casadi as ca

    return ca.has_conic(name)


# --- solver settings: (backend, settings, error type, words the message must contain) -----------
SETTINGS_CASES = [
    ("osqp", {"max_iter": 0}, ValueError, ["max_iter", ">= 1", "0"]),
    ("osqp", {"rho": "fast"}, TypeError, ["rho", "'fast'"]),
    ("osqp", {"eps_abs": float("nan")}, ValueError, ["eps_abs", "nan"]),
    ("osqp", {"eps_rel": -1e-3}, ValueError, ["eps_rel", "-0.001"]),
    ("osqp", {"alpha": 2.5}, ValueError, ["alpha", "2.5"]),
    ("osqp", {"polishing": 3}, TypeError, ["polishing", "3"]),
    ("osqp", {"verbose": "yes"}, TypeError, ["verbose", "'yes'"]),
    ("osqp", {"check_termination": 1.5}, TypeError, ["check_termination", "1.5"]),
    ("osqp", {"eps_abs": 0.0, "eps_rel": 0.0}, ValueError, ["eps_abs", "eps_rel"]),
    ("osqp", {"lq_warm_start": 1}, TypeError, ["lq_warm_start", "1"]),
    ("osqp", {"eps_absolute": 1e-3}, ValueError, ["eps_absolute"]),
    ("daqp", {"iter_limit": 1.5}, TypeError, ["iter_limit", "1.5"]),
    ("daqp", {"primal_tol": -1.0}, ValueError, ["primal_tol", "-1"]),
    ("daqp", {"ldp": "yes"}, TypeError, ["ldp", "'yes'"]),
    ("daqp", {"iterations": 10}, ValueError, ["iterations"]),
    ("cvxpy:clarabel", {"max_iter": -1}, ValueError, ["max_iter", "-1"]),
    ("cvxpy:osqp", {"eps_abs": float("inf")}, ValueError, ["eps_abs", "inf"]),
    ("casadi:qpoases", {"nWSR": 0}, ValueError, ["nWSR", "0"]),
    ("casadi:qpoases", {"printLevel": "loud"}, ValueError, ["printLevel", "'loud'"]),
    ("casadi:qpoases", {"sparse": "no"}, TypeError, ["sparse", "'no'"]),
    ("casadi:qpoases", {"not_an_option": 1}, ValueError, ["not_an_option"]),
    ("casadi:osqp", {"osqp": {"rho": "x"}}, TypeError, ["rho", "'x'"]),
    ("casadi:osqp", {"osqp": {"max_iter": 0}}, ValueError, ["max_iter", "0"]),
]


@pytest.mark.parametrize("backend, settings, err, words", SETTINGS_CASES,
                         ids=[f"{b}-{'-'.join(s)}" for b, s, _, _ in SETTINGS_CASES])
def test_bad_solver_settings_refused_when_the_controller_is_built(backend, settings, err, words):
    if backend.startswith("casadi:") and not _casadi_plugin(backend.partition(":")[2]):
        pytest.skip(f"CasADi plugin {backend} not installed")
    with pytest.raises(err) as exc:
        MPC(backend=backend, solver_settings=settings)  # the constructor, not the first solve
    msg = str(exc.value)
    for w in words:
        assert w in msg, (w, msg)
    with pytest.raises(err):  # the same for the re-linearised MPC, and for the backend itself
        LTVMPC(backend=backend, solver_settings=settings)
    with pytest.raises(err):
        make_backend(backend, settings)


def test_solver_settings_must_be_a_dict():
    with pytest.raises(TypeError, match="solver_settings"):
        make_backend("osqp", ["eps_abs", 1e-3])


def test_good_settings_are_kept_normalised():
    be = make_backend("osqp", {"max_iter": 20.0, "eps_abs": 1e-4})
    assert be.settings["max_iter"] == 20 and isinstance(be.settings["max_iter"], int)
    assert be.settings["eps_abs"] == 1e-4


# --- call order -------------------------------------------------------------------------------------
def test_mpc_step_or_reset_before_design_is_an_error():
    """The design model is never chosen silently (it used to be the paper's model)."""
    for call in (lambda c: c.step(Y, Y), lambda c: c.reset(y0=Y, u0=Y / 10)):
        with pytest.raises(RuntimeError) as exc:
            call(MPC(backend="daqp"))
        assert "design(model)" in str(exc.value)


def test_lqi_step_before_design_is_an_error():
    with pytest.raises(RuntimeError, match=r"design\(model\)"):
        LQI().step(Y, Y)


def _first_steps(c, n=3):
    return np.array([c.step(Y, Y + 1.0) for _ in range(n)])


@pytest.mark.parametrize("make", [
    lambda: MPC(backend="daqp", horizon=5).design(paper_model()),
    lambda: LQI().design(paper_model()),
    lambda: LTVMPC(horizon=5).design(),
    lambda: NMPC(horizon=3).design(),
], ids=["mpc", "lqi", "mpc_ltv", "nmpc"])
def test_step_after_design_without_reset_starts_cleanly_from_the_first_measurement(make):
    """No AttributeError: a step right after design() is the same as reset() then that step."""
    a = _first_steps(make())
    c = make()
    c.reset()
    b = _first_steps(c)
    np.testing.assert_array_equal(a, b)
    assert np.all(np.isfinite(a))


def test_redesign_restarts_the_run():
    """A second design() forgets the run: the next step starts from its measurement again."""
    c = MPC(backend="daqp", horizon=5).design(paper_model())
    c.reset(y0=Y, u0=Y / 10)
    c.step(Y, Y + 2.0)
    c.design(paper_model())
    fresh = MPC(backend="daqp", horizon=5).design(paper_model())
    np.testing.assert_array_equal(c.step(Y, Y + 1.0), fresh.step(Y, Y + 1.0))


# --- the re-linearised MPC and the scheduled designs -------------------------------------------------
@pytest.mark.parametrize("kw, err, words", [
    ({"linearization": "exact"}, ValueError, ["linearization", "'exact'"]),
    ({"relinearize_tol": -1.0}, ValueError, ["relinearize_tol", "-1"]),
    ({"disturbance_filter": 0.0}, ValueError, ["disturbance_filter", "0"]),
    ({"n_substeps": 0}, ValueError, ["n_substeps", "0"]),
    ({"smooth_flow": -0.5}, ValueError, ["smooth_flow", "-0.5"]),
    ({"compile": "yes"}, TypeError, ["compile", "'yes'"]),
    ({"qp_form": "dense"}, ValueError, ["qp_form", "'dense'"]),
    ({"kf_q_x": 1e-3}, ValueError, ["kf_q_x"]),
    ({"horizon": 0}, ValueError, ["horizon", "0"]),
    ({"dp_max": -1.0}, ValueError, ["dp_max", "-1"]),
    ({"safe_command": [1.0, 2.0]}, ValueError, ["safe_command"]),
    ({"head": "default"}, TypeError, ["head", "str"]),
], ids=lambda v: next(iter(v)) if isinstance(v, dict) else None)
def test_ltv_mpc_bad_hyperparameters(kw, err, words):
    with pytest.raises(err) as exc:
        LTVMPC(**kw)
    for w in words:
        assert w in str(exc.value), (w, str(exc.value))


def test_ltv_mpc_design_takes_no_model():
    with pytest.raises(TypeError, match="head"):
        LTVMPC(horizon=5).design(paper_model())


@pytest.mark.parametrize("cls, kw, err, words", [
    (ScheduledLQI, {"grid_psi": [1.0, 0.5]}, ValueError, ["grid_psi", "increasing"]),
    (ScheduledLQI, {"grid_psi": [-1.0, 1.0]}, ValueError, ["grid_psi", "-1"]),
    (ScheduledLQI, {"grid_psi": [1.0]}, ValueError, ["grid_psi"]),
    (ScheduledLQI, {"q_i": 0.0}, ValueError, ["q_i", "0"]),
    (ScheduledDecoupler, {"kind": "perfect"}, ValueError, ["kind", "'perfect'"]),
    (ScheduledDecoupler, {"kp": -1.0}, ValueError, ["kp", "-1"]),
    (ScheduledDecoupler, {"head": 3}, TypeError, ["head", "int"]),
])
def test_scheduled_bad_hyperparameters(cls, kw, err, words):
    with pytest.raises(err) as exc:
        cls(**kw)
    for w in words:
        assert w in str(exc.value), (w, str(exc.value))


def test_scheduled_design_takes_no_model():
    with pytest.raises(TypeError, match="head"):
        ScheduledLQI().design(paper_model())


# --- solver banners ------------------------------------------------------------------------------------
def test_qpoases_banner_is_silenced_and_real_output_is_not(capfd):
    """Creating a qpOASES solver prints its licence banner on the C-level stdout: it is dropped, and nothing
    else is (a line written to file descriptor 1 inside the filter comes through)."""
    if not _casadi_plugin("qpoases"):
        pytest.skip("qpOASES not installed")
    from mimo_cmp.controllers.mpc.casadi_backend import _without_banner

    c = MPC(backend="casadi:qpoases", horizon=5).design(paper_model())
    c.reset(y0=Y, u0=Y / 10)
    c.step(Y, Y + 1.0)
    with _without_banner():
        os.write(1, b"a real message from C\n")
    out, err = capfd.readouterr()
    assert "qpOASES" not in out and "Lesser General Public License" not in out, out
    assert "a real message from C" in out
    assert "qpOASES" not in err
