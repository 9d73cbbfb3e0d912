"""The controller contract, run on every registered controller.

Every controller is designed on the *design head* (the truth with parameter
errors, :func:`mimo_cmp.registry.design_head`) and judged on the
calibrated nonlinear head with noise, D/A, A/D and the valve dead band.

The executable contract, :func:`mimo_cmp.controllers.checks.check_controller`, runs on
every registered controller, with the clone round trip (``hyperparameters()`` rebuilds the
design); the closed-loop checks below run on the nonlinear head.

The MPC family (``mpc_*``, ``nmpc``) has soft limits on the chamber pressure
(``p_max`` = 5 psi) and on the wall differential pressure (``dp_max`` = 0.5
psi): the scenarios here respect the wall limit, and the saturating step
checks the pressure limit instead of tracking for them. A controller of the
``very_slow`` cost class (an NLP per step) runs shorter scenarios and fewer set
pressures (:func:`duration`), enough for the 1 s steady-state window.
"""

import numpy as np
import pytest

from mimo_cmp import metrics
from mimo_cmp.controllers.base import Capabilities, Controller, StepInfo, clone
from mimo_cmp.controllers.checks import CHECKS, ContractError, check_controller
from mimo_cmp.registry import REGISTRY, design_head, make
from mimo_cmp.sim.scenario import Scenario
from mimo_cmp.sim.simulator import simulate
from mimo_cmp.units import kpa_to_psi, psi_to_kpa

NAMES = list(REGISTRY)
SSE_SPEC_PSI = 0.02
#: a bumpless start profile inside the MPCs' 0.5 psi wall limit (largest neighbour difference 0.4 psi)
Y0_PSI = (1.0, 1.3, 1.6, 1.2)


def slow(c):
    """A controller that solves an NLP per step (declared cost class)."""
    return c.capabilities.cost == "very_slow"


def duration(c, full, short):
    """Scenario length, s: ``short`` for the very slow controllers."""
    return short if slow(c) else full


def pressure_limit_kpa(c):
    """The controller's chamber pressure limit, kPa (``None`` if it declares none)."""
    return c.hyperparameters()["p_max"] if "p_max" in c.capabilities.settings else None


@pytest.fixture(scope="session")
def design(default_plant):
    return design_head(default_plant)


@pytest.fixture(scope="session")
def built(design):
    cache = {}

    def get(name):
        if name not in cache:
            cache[name] = make(name, design)
        return cache[name]

    return get


@pytest.mark.parametrize("name", NAMES, ids=NAMES)
def test_shapes_finite_and_bumpless(name, built, default_plant):
    c = built(name)
    assert isinstance(c, Controller)
    assert c.name == name
    y0 = psi_to_kpa(np.array(Y0_PSI))
    u0 = y0 / 10.0
    c.reset(y0=y0, u0=u0)
    u = c.step(y0, y0)
    assert u.shape == (4,) and np.all(np.isfinite(u))
    np.testing.assert_allclose(u, u0, atol=1e-6)  # bumpless: holds the plant where it is
    c.reset(y0=np.tile(y0, (3, 1)), u0=np.tile(u0, (3, 1)))
    ub = c.step(np.tile(y0, (3, 1)), np.tile(y0 + 1.0, (3, 1)))
    assert ub.shape == (3, 4) and np.all(np.isfinite(ub))
    assert c.info is not None and c.info.saturated.shape == (3, 4)
    assert isinstance(c.hyperparameters(), dict)
    with pytest.raises(ValueError):
        c.step(np.zeros(3), np.zeros(3))
    with pytest.raises(ValueError):
        c.step(np.full(4, np.nan), np.zeros(4))


@pytest.mark.parametrize("name", NAMES, ids=NAMES)
def test_reset_reproduces_bit_for_bit(name, built, default_plant):
    c = built(name)
    sc = Scenario.step_psi(before_psi=[1.5] * 4, after_psi=[2.0, 1.0, 2.0, 1.0], duration=duration(c, 0.5, 0.2),
                           seed=3)
    a = simulate(default_plant, c, [sc, sc.with_seed(4)])
    b = simulate(default_plant, c, [sc, sc.with_seed(4)])
    assert np.array_equal(a.u, b.u)
    assert np.array_equal(a.y, b.y)


@pytest.mark.parametrize("name", NAMES, ids=NAMES)
def test_set_pressures_reached_on_nonlinear_plant(name, built, default_plant):
    """Acceptance: all-zone set pressures 0.5, 1, 1.5, 2 psi, noise on, error < 0.02 psi on every zone.

    The NMPC runs the two ends (0.5 and 2 psi) for 2.5 s.
    """
    c = built(name)
    sps = (0.5, 2.0) if slow(c) else (0.5, 1.0, 1.5, 2.0)
    scs = [Scenario.step_psi(before_psi=[0.0] * 4, after_psi=[s] * 4, duration=duration(c, 3.5, 2.5), seed=11)
           for s in sps]
    res = simulate(default_plant, c, scs)
    sse = kpa_to_psi(metrics.steady_state_error(res))
    assert np.all(sse < SSE_SPEC_PSI), sse
    assert np.all(np.isfinite(metrics.response_time(res)))
    assert np.all(res.u >= c.u_min) and np.all(res.u <= c.u_max)


#: found on the head calibrated for issue 11 (its slower supply): the worst-case static decoupler's zone-3
#: loop settled at 5.85 psi for 9 psi, its integrator frozen outside the integral-separation band (the trap
#: docs/results.md describes after the valve stick). Fixed by issue 13's integral hold range
#: (PrecompensatedPI keeps a frozen integrator within integral_hold_range, so the loop comes back into the
#: band): measured on the default plant, seed 5, every zone holds 9.000-9.003 psi (error <= 0.0031 psi <
#: 0.02 psi), overshoot 7.6-11.2 % (< 25 %), the 10 V limit reached. The strict xfail XPASSed, so it is
#: dropped; the set is kept empty for a controller that is found trapped again.
_SEPARATION_TRAP = set()


@pytest.mark.parametrize("name", [pytest.param(n, marks=pytest.mark.xfail(
    strict=True, reason="integral-separation trap on the 9 psi step (see _SEPARATION_TRAP)")) if n in _SEPARATION_TRAP
    else n for n in NAMES], ids=NAMES)
def test_limits_and_anti_windup_on_a_saturating_step(name, built, default_plant):
    """A 0 -> 9 psi step drives every controller into the 10 V limit; no windup afterwards.

    Controllers with a chamber pressure limit (the MPCs, 5 psi) must instead settle at that
    limit: the step asks for more than they may give. (They need not reach 10 V: the NMPC
    knows that the flow saturates near 6 V and asks for no more.) 6 s: at the supply limit of the
    head calibrated for issue 11 the 62 kPa step takes about 1.5 s of fill alone (4 s before).
    """
    c = built(name)
    sc = Scenario.step_psi(before_psi=[0.0] * 4, after_psi=[9.0] * 4, duration=duration(c, 6.0, 2.5), seed=5)
    res = simulate(default_plant, c, sc)
    assert np.all(res.u >= c.u_min) and np.all(res.u <= c.u_max)
    p_max = pressure_limit_kpa(c)
    if p_max is None:
        assert np.any(res.u >= c.u_max - 1e-9), "the test step does not saturate this controller"
        assert np.all(kpa_to_psi(metrics.steady_state_error(res)) < SSE_SPEC_PSI)
        assert np.all(metrics.overshoot(res) < 25.0), metrics.overshoot(res)
    else:
        held = np.mean(res.y[-100:], axis=0)  # last 1 s
        assert np.all(kpa_to_psi(np.abs(held - p_max)) < SSE_SPEC_PSI), kpa_to_psi(held)


@pytest.mark.parametrize("name", NAMES, ids=NAMES)
def test_bad_hyperparameters_raise(name, built):
    cls = type(built(name))
    for bad in ({"dt": -0.01}, {"u_min": 5.0, "u_max": 1.0}, {"u_max": 12.0}):
        with pytest.raises(ValueError):
            cls(**bad)


@pytest.mark.parametrize(
    "cls_name, bad",
    [
        ("IntegralSeparationPI", {"kp": -1.0}),
        ("IntegralSeparationPI", {"separation": 1.0}),
        ("StaticDecoupler", {"omega_c": -1.0}),
        ("StaticDecoupler", {"omega_c": 1e4}),
        ("StaticDecoupler", {"ki": [1.0, 2.0]}),
        ("DynamicDecoupler", {"kind": "perfect"}),
        ("DynamicDecoupler", {"kp": 0.0}),
        ("SVDController", {"omega": 0.0}),
        ("LQI", {"q_i": 0.0}),
        ("LQI", {"r_u": -1.0}),
        ("LQI", {"v_y": float("nan")}),
    ],
)
def test_specific_bad_hyperparameters(cls_name, bad):
    import mimo_cmp.controllers as ctl

    with pytest.raises(ValueError):
        getattr(ctl, cls_name)(**bad)


def test_step_before_design_is_a_clear_error():
    from mimo_cmp.controllers import LQI, DynamicDecoupler

    for c in (DynamicDecoupler(), LQI()):
        c.reset()
        with pytest.raises(RuntimeError, match="design"):
            c.step(np.zeros(4), np.zeros(4))


def test_unknown_name_lists_registered():
    with pytest.raises(KeyError, match="registered"):
        make("pid_magic", None)


@pytest.mark.parametrize("name", NAMES, ids=NAMES)
def test_factories_accept_a_linear_model(name, default_plant):
    """Given a bare LinearModel, model-based controllers are designed on it (paper gains for the loops)."""
    from mimo_cmp.plants.linear import paper_model

    from mimo_cmp.registry import NEEDS_HEAD

    if name in NEEDS_HEAD:  # they need a head to simulate, predict with or linearise
        with pytest.raises(TypeError, match="head"):
            make(name, paper_model())
        return
    for model in (paper_model(), linearize_default(default_plant)):
        c = make(name, model)
        c.reset(y0=np.full(4, 10.0), u0=np.full(4, 1.0))
        u = c.step(np.full(4, 10.0), np.full(4, 10.0))
        np.testing.assert_allclose(u, 1.0, atol=1e-6)


def linearize_default(plant):
    from mimo_cmp.plants.linear import linearize

    return linearize(plant.head, psi_to_kpa([1.0] * 4))


@pytest.mark.parametrize("name", NAMES, ids=NAMES)
def test_zero_set_pressure_vents(name, built, default_plant):
    """A zone set to 0 is vented and held at 0; the others still track.

    The PI-type controllers vent by rule (u = u_min exactly, as the paper's PI does). The MPCs have
    no rule: they reach 0 by optimisation, so their vented zones get at most 0.05 V (0.5 kPa of
    valve pressure) and must hold 0 within the 0.02 psi spec. The profile keeps the walls inside
    the MPCs' 0.5 psi limit.
    """
    c = built(name)
    sc = Scenario.step_psi(before_psi=[0.0, 0.1, 0.1, 0.0], after_psi=[0.0, 0.45, 0.45, 0.0],
                           duration=duration(c, 3.0, 2.0), seed=1)
    res = simulate(default_plant, c, sc)
    sse = kpa_to_psi(metrics.steady_state_error(res))
    assert np.all(sse < SSE_SPEC_PSI), sse
    if pressure_limit_kpa(c) is None:
        assert np.all(res.u[:, [0, 3]] == c.u_min)
    else:
        assert np.all(res.u[:, [0, 3]] <= c.u_min + 0.05), np.max(res.u[:, [0, 3]])


@pytest.mark.parametrize("name", NAMES, ids=NAMES)
def test_check_controller_passes(name, built):
    results = check_controller(built(name))
    assert [r.check for r in results] == list(CHECKS) and all(r.passed for r in results)


@pytest.mark.parametrize("name", NAMES, ids=NAMES)
def test_clone_round_trip_rebuilds_the_design(name, built, design, default_plant):
    """``type(c)(**c.hyperparameters())`` designed on the same model steps exactly as the original."""
    from mimo_cmp.registry import design_model_for

    c = built(name)
    twin = clone(c)
    assert twin is not c and twin.hyperparameters().keys() == c.hyperparameters().keys()
    twin.design(design_model_for(name, design))
    sc = Scenario.step_psi(before_psi=list(Y0_PSI), after_psi=[1.2, 1.4, 1.5, 1.2], duration=duration(c, 0.3, 0.1),
                           seed=2)
    a = simulate(default_plant, c, sc)
    b = simulate(default_plant, twin, sc)
    assert np.array_equal(a.u, b.u)


class _Leaky(Controller):
    """A deliberately broken toy controller: its integrator survives reset, its info is missing,
    and ``hyperparameters`` describes rather than returns the constructor's arguments."""

    def __init__(self, *, gain=0.1, dt=0.01, u_min=0.0, u_max=10.0):
        super().__init__(dt=dt, u_min=u_min, u_max=u_max)
        self.gain = gain
        self._i = 0.0

    def hyperparameters(self):
        return {"gain_v_per_kpa": self.gain, "dt": self.dt, "u_min": self.u_min, "u_max": self.u_max}

    def reset(self, *, y0=None, u0=None):
        self._u0 = 0.0 if u0 is None else np.asarray(u0, dtype=float)

    def step(self, y, r):
        y, r = self._check_io(y, r)
        self._i = self._i + self.gain * (r - y)
        return np.clip(self._u0 + self._i, self.u_min, self.u_max)


def test_check_controller_names_what_a_broken_controller_breaks():
    with pytest.raises(ContractError) as err:
        check_controller(_Leaky())
    failed = {f.check for f in err.value.failures}
    assert {"hyperparameters", "info", "reset_reproduces"} <= failed
    text = str(err.value)
    assert "gain_v_per_kpa" in text and "state survives reset" in text and "not a StepInfo" in text
    # the passing ones are reported as passing
    results = {r.check: r for r in check_controller(_Leaky(), raise_on_failure=False)}
    assert results["step_shapes"].passed and results["rejects_bad_input"].passed
    with pytest.raises(KeyError, match="unknown check"):
        check_controller(_Leaky(), checks=["no_such_check"])
    with pytest.raises(ContractError, match="is_controller"):
        check_controller(object())


def test_capabilities_are_declared_not_inferred(built):
    assert all(isinstance(built(n).capabilities, Capabilities) for n in NAMES)
    assert built("pi_paper_t2").capabilities == Capabilities()  # batched, no driver settings, negligible
    mpc = built("mpc_daqp").capabilities
    assert not mpc.batched and {"dp_max", "p_max"} <= mpc.settings and mpc.cost == "fast"
    assert built("nmpc").capabilities.cost == "very_slow"
    with pytest.raises(ValueError, match="cost"):
        Capabilities(cost="instant")
    assert isinstance(StepInfo(saturated=np.zeros(4, bool)).status, str)
