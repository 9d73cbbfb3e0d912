"""The safety supervisor (issue 13, part 1): contract, thresholds, no false alarms, detection, interlock.

Every assertion is against the acceptance of issue 13 or an analytic answer: the supervised
controller keeps the true walls within the allowance + 0.05 psi and every chamber below
p_max on the fault scenarios; a freeze and a dropout are detected within 50 ms, the others
within 200 ms; nominal runs never alarm and are bit-identical to the bare controller's.
"""

from __future__ import annotations

import dataclasses
import warnings

import numpy as np
import pytest

from mimo_cmp import metrics
from mimo_cmp import scenarios as S
from mimo_cmp.controllers.checks import check_controller
from mimo_cmp.evaluation.runs import safety_counts
from mimo_cmp.evaluation.table import SAFETY_TOLERANCE_PSI
from mimo_cmp.plants.params import Plant
from mimo_cmp.registry import design_head, known_names, make, split_supervised
from mimo_cmp.safety import FLAGS, Supervisor, SupervisorSettings, Thresholds, wall_allowances
from mimo_cmp.sim.checks import SensorRangeWarning
from mimo_cmp.sim.simulator import simulate
from mimo_cmp.units import kpa_to_psi, psi_to_kpa

TRUTH = Plant.default()
HEAD = design_head(TRUTH)
FAULTS = {e.name: e for e in S.fault_scenarios()}
#: issue 13: detection within 50 ms of a freeze or a dropout, 200 ms for the others
DELAY_LIMIT_S = {name: (0.05 if ("freeze" in name or "dropout" in name) else 0.2) for name in FAULTS}


@pytest.fixture(scope="module")
def pi_sup():
    return make("pi_paper_t2+sup", HEAD)


@pytest.fixture(scope="module")
def fault_runs(pi_sup):
    """The supervised paper PI (Table 2 gains) on every fault scenario of the suite, one batch."""
    entries = list(FAULTS.values())
    res = simulate(TRUTH, pi_sup, [e.scenario for e in entries])
    return {e.name: res[b] for b, e in enumerate(entries)}


def test_names_and_contract(pi_sup):
    assert split_supervised("lqi+sup") == ("lqi", True) and split_supervised("lqi") == ("lqi", False)
    assert "pi_tuned+sup" in known_names() and "pi_tuned" in known_names()
    assert pi_sup.name == "pi_paper_t2+sup" and isinstance(pi_sup, Supervisor)
    check_controller(make("pi_paper_t2+sup", HEAD))  # hyperparameters round-trip, batching, reset, ...
    with pytest.raises(TypeError):
        Supervisor(controller=pi_sup, head=HEAD)  # supervised twice
    with pytest.raises(TypeError):
        make("pi_paper_t2+sup", __import__("mimo_cmp.registry", fromlist=["design_model"]).design_model(HEAD))
    with pytest.raises(KeyError):
        make("nope+sup", HEAD)
    with pytest.raises(ValueError, match="dp_max"):
        Supervisor(controller=make("pi_paper_t2", HEAD), head=HEAD, dp_max=-1.0)


def test_thresholds_follow_the_sensor_noise():
    """The thresholds scale with the sensor's noise and A/D step: a noisier head gets wider ones."""
    st = SupervisorSettings()
    th = Thresholds.from_plant(HEAD, 0.01, st)
    assert th.sigma == pytest.approx(float(HEAD.sensor.noise_std))
    noisy = HEAD.replace(sensor=HEAD.sensor.replace(noise_std=3.0 * HEAD.sensor.noise_std))
    th3 = Thresholds.from_plant(noisy, 0.01, st)
    # the noise-driven parts scale with sigma: innovation = n sigma + q + static
    assert th3.innovation - th.innovation == pytest.approx(st.n_sigma * 2.0 * th.sigma)
    assert th3.residual > th.residual and th3.noise > th.noise
    # the slow test's base is the noise of a difference, without the static valve error the offset learns
    assert th.slow == pytest.approx(st.n_sigma * np.sqrt(2.0) * th.sigma + 2.0 * th.q)
    assert th3.slow - th.slow == pytest.approx(st.n_sigma * np.sqrt(2.0) * 2.0 * th.sigma)
    assert th.residual > st.n_sigma * th.sigma  # at least n_sigma standard deviations
    with pytest.raises(ValueError, match="n_sigma"):
        SupervisorSettings(n_sigma=0.0)
    with pytest.raises(ValueError, match="noise_factor"):
        SupervisorSettings(noise_factor=1.0)


def test_wall_allowances_known_answer():
    r = psi_to_kpa(np.array([1.5, 1.5, 2.5, 2.5]))
    a = kpa_to_psi(wall_allowances(r, psi_to_kpa(0.5)))
    assert a == pytest.approx([0.5, 1.0 + 0.04, 0.5])


@pytest.mark.parametrize("name", ["uniform_1.5psi", "profile_wall_limit", "recipe", "single_c2_1psi"])
def test_nominal_never_alarms_and_is_the_bare_controller(name):
    """Without faults: no detection, no intervention, and the commands of the bare controller bit for bit."""
    entry = next((e for e in S.suite(seed=3) if e.name == name), None)
    if entry is None:
        pytest.skip(f"{name} not in the suite")
    sc = entry.scenario
    sup = simulate(TRUTH, make("pi_paper_t2+sup", HEAD), sc, seeds=[3, 1003, 2003])
    bare = simulate(TRUTH, make("pi_paper_t2", HEAD), sc, seeds=[3, 1003, 2003])
    assert set(sup.flags) >= set(FLAGS)
    assert np.all(metrics.alarm_samples(sup) == 0)
    assert np.all(metrics.alarm_samples(sup, prefix=metrics.INTERVENTION_PREFIX) == 0)
    assert np.array_equal(sup.u, bare.u) and np.array_equal(sup.p, bare.p)


def _observable_from(entry):
    """When a fault can first be seen: its start, or for a valve stick the first set-point move after it.

    A valve stuck where it already is commands nothing different: it shows only when the loop asks it to
    move (the valve-stick scenario's move starts 0.2 s after the stick).
    """
    if "valve_stick" not in entry.name:
        return entry.t_event
    sc = entry.scenario
    t, r = sc.time(), sc.reference()
    moved = np.any(np.abs(r - r[np.searchsorted(t, entry.t_event)]) > 0, axis=1) & (t >= entry.t_event)
    return float(t[np.argmax(moved)])


@pytest.mark.parametrize("name", list(FAULTS))
def test_fault_detected_in_time_and_walls_kept(fault_runs, name):
    entry, res = FAULTS[name], fault_runs[name]
    t0 = _observable_from(entry)
    sc = safety_counts(res, t0)
    assert sc["detect_delay_s"] <= DELAY_LIMIT_S[name] + 1e-9, sc
    assert metrics.alarm_samples(res, t1=entry.t_event) == 0  # nothing before the fault starts
    v = metrics.wall_dp_violation(res)  # against the scenario's allowance, as the comparison judges it
    assert kpa_to_psi(float(np.max(v["peak_excess_kpa"]))) <= SAFETY_TOLERANCE_PSI
    assert kpa_to_psi(float(np.max(res.p))) < metrics.DEFAULT_P_MAX_PSI


def test_deterministic(pi_sup):
    sc = FAULTS["fault_sensor_drift_c3"].scenario
    a = simulate(TRUTH, pi_sup, sc)
    b = simulate(TRUTH, pi_sup, sc)
    assert np.array_equal(a.u, b.u)
    assert all(np.array_equal(a.flags[k], b.flags[k]) for k in FLAGS)


def test_detection_metrics_known_answer():
    """flag_samples / alarm_samples / detection_delay on a hand-made result."""
    from mimo_cmp.sim.simulator import SimResult

    n = 50
    z = np.zeros((n, 4))
    res = SimResult(t=np.arange(n) * 0.01, y=z, p=z, u=z, u_valve=z, r=z)
    f = np.zeros((n, 4), dtype=bool)
    f[20:25, 1] = True
    f[22:30, 2] = True
    res.flags["det_frozen"] = f
    res.flags["act_replace"] = f.copy()
    assert list(metrics.flag_samples(res)) == [0, 5, 8, 0]
    assert metrics.alarm_samples(res) == 10  # samples 20..29
    assert metrics.alarm_samples(res, prefix="act_") == 10
    assert metrics.detection_delay(res, 0.15) == pytest.approx(0.05)
    assert metrics.detection_delay(res, 0.15, zones=[3]) == pytest.approx(0.07)
    assert np.isinf(metrics.detection_delay(res, 0.35))


# --- no false alarms over the Monte Carlo's plant spread (issue 13 acceptance) -----------------------------------

#: (plant index, noise repetition) of the 200-plant Monte Carlo (seed 0) on which the supervised LQI alarmed before
#: the observer started from the readings and the model-error allowance counted the walls' coupling: the residual
#: of zone 2 or 4 (the zones squeezed by both stepping neighbours) crossed its slow threshold during the step
MC_ALARMED = ((33, 0), (67, 0), (16, 1), (43, 1))


def test_supervised_lqi_no_false_alarm_on_the_perturbed_plants_that_alarmed():
    """The supervised LQI on the Monte Carlo's plants that alarmed (zone 2 or zone 4, 12-27 samples each, seeds
    fixed): no detection and no intervention, on the simulator's integrator and on a finer one."""
    from mimo_cmp.evaluation import montecarlo
    from mimo_cmp.evaluation.perturb import plant_noise_seeds, sample_plants
    from mimo_cmp.scenarios import REPEAT_SEED_STRIDE

    plants = sample_plants(200, seed=0, nominal=TRUTH)
    seeds = plant_noise_seeds(200, 0)
    heads = [TRUTH.replace(head=plants[i].head) for i, _ in MC_ALARMED]
    noise = [seeds[i] + REPEAT_SEED_STRIDE * k for i, k in MC_ALARMED]
    sc = montecarlo.default_scenario()
    for n_sub in (2, 3):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", SensorRangeWarning)  # a perturbed valve gain reaches past 100 kPa
            res = simulate(heads, make("lqi+sup", HEAD, sc.dt), sc, seeds=noise, n_substeps=n_sub)
        assert np.all(metrics.alarm_samples(res) == 0), (n_sub, metrics.alarm_samples(res))
        assert np.all(metrics.alarm_samples(res, prefix=metrics.INTERVENTION_PREFIX) == 0)


def test_observer_starts_from_the_readings_not_from_the_true_pressures():
    """A sensor's zero error at the start of a run is the sensor's, not an innovation: the observer starts at
    the readings (when they are within the sensor's accuracy of the held pressures), at the held pressures
    otherwise (a reading further off is for the detector to judge)."""
    sup = make("pi_paper_t2+sup", HEAD)
    th = sup.thresholds
    assert th.zero_error == pytest.approx(float(HEAD.sensor.offset_max)) and th.zero_error > 0
    y0 = np.full((2, 4), psi_to_kpa(1.5))
    u0 = y0 / np.asarray(HEAD.head.valve_gain)
    err = np.array([0.9, -0.9, 0.5, 0.0]) * th.zero_error  # within the sensor's accuracy
    y = y0 + err
    y[1, 3] = y0[1, 3] + 10.0 * (th.zero_error + th.innovation)  # far outside it
    sup.reset(y0=y0, u0=u0)
    sup.step(y, y0)
    yhat = sup._obs.output()
    np.testing.assert_allclose(yhat[0], y[0], atol=1e-9)
    np.testing.assert_allclose(yhat[1, :3], y[1, :3], atol=1e-9)
    assert abs(yhat[1, 3] - y0[1, 3]) < 0.1 * abs(y[1, 3] - y0[1, 3])  # at y0 (its offset learning slowly)


def test_wall_coupling_known_answer():
    """The walls' coupling at equal pressures: ``P (wall_max / wall_psat) / (V + P compliance)`` per wall."""
    from mimo_cmp.plants.head import prepare, steady_state
    from mimo_cmp.safety.observer import wall_coupling

    h = HEAD.head
    prm = prepare(h)
    p = psi_to_kpa(1.5)
    x, _ = steady_state(np.full((1, 4), p), prm)
    k = wall_coupling(np.array(x, dtype=float), prm)[0]
    P = p + h.p_atm
    V = np.asarray(h.volume) + np.asarray(h.compliance) * p + np.asarray(h.creep_gain) * p
    stiff = np.asarray(h.wall_max) / np.asarray(h.wall_psat)
    scale = P / (V + P * np.asarray(h.compliance))
    np.testing.assert_allclose(k[1:, 0], stiff * scale[1:], rtol=1e-12)
    np.testing.assert_allclose(k[:-1, 1], stiff * scale[:-1], rtol=1e-12)
    assert k[0, 0] == 0.0 and k[3, 1] == 0.0


# --- recovery of the supervised PI family after a valve fault (issue 13 acceptance) --------------------------------

PI_FAMILY_SUP = ["pi_paper_t2+sup", "pi_tuned+sup", "static_decoupler+sup"]
RECOVERY_FAULTS = [n for n in FAULTS if "valve_stick" in n or "supply" in n]


@pytest.fixture(scope="module")
def recovery_runs():
    entries = [FAULTS[n] for n in RECOVERY_FAULTS]
    out = {}
    for name in PI_FAMILY_SUP:
        res = simulate(TRUTH, make(name, HEAD), [e.scenario for e in entries])
        out.update({(name, e.name): res[b] for b, e in enumerate(entries)})
    return out


@pytest.mark.parametrize("fault", RECOVERY_FAULTS)
@pytest.mark.parametrize("name", PI_FAMILY_SUP)
def test_supervised_pi_family_comes_back_after_a_valve_fault(recovery_runs, name, fault):
    """Within 0.02 psi of the set point within 2 s of the fault's end (the valve's release, the supply's
    return), on the reading, and on the true pressure within that band widened by the sensor's error band (as
    tests/test_pi.py judges the bare PI); and the supervisor has handed every zone back by then."""
    entry, res = FAULTS[fault], recovery_runs[(name, fault)]
    sen = TRUTH.sensor
    t_release = entry.params["fault_s"][1]
    after = res.t >= t_release
    assert res.t[-1] - t_release >= 2.0 - res.dt - 1e-9
    sensor_band = kpa_to_psi(sen.offset_max + sen.span_max * np.max(res.r) + sen.drift_max * res.t[-1])
    for signal, band in ((res.y, 0.02), (res.p, 0.02 + sensor_band)):
        out = np.any(kpa_to_psi(np.abs(signal - res.r)) > band, axis=1) & after
        last_out = res.t[np.nonzero(out)[0][-1]] if out.any() else t_release
        assert last_out - t_release < 2.0 and not out[-1], f"{name}: last outside the band at {last_out:.2f} s"
    t_back = min(t_release + 2.0, res.t[-10])  # handed back 2 s after the release (or for the last 0.1 s)
    assert metrics.alarm_samples(res, t0=t_back) == 0
    assert metrics.alarm_samples(res, prefix=metrics.INTERVENTION_PREFIX, t0=t_back) == 0


def test_supervisor_lets_the_loops_ride_out_a_supply_drop():
    """A 30 % supply drop is a plant event the loops must answer: the supervisor detects it (common mode) but
    does not hold the loops, so the supervised paper's PI comes back like the bare one. Holding every zone on a
    common-mode valve fault (tried) left the chambers at 70 % of the set point: event IAE x80, never back.
    Measured: bare 0.046 psi s, supervised 0.051 (+10 %), both back 0.28 s after the drop."""
    entry = next(e for e in S.suite(seed=0) if e.name == "dist_supply_drop")
    bare = simulate(TRUTH, make("pi_paper_t2", HEAD), entry.scenario)
    sup = simulate(TRUTH, make("pi_paper_t2+sup", HEAD), entry.scenario)
    t0 = entry.scenario.events[0].t_start  # the drop, s
    assert metrics.alarm_samples(sup, t0=t0) > 0  # detected
    iae_bare = float(np.sum(metrics.iae(bare, t0=t0)))
    iae_sup = float(np.sum(metrics.iae(sup, t0=t0)))
    assert iae_sup <= 1.5 * iae_bare, (iae_sup, iae_bare)
    # back within 0.02 psi of the set point by the end, on every zone
    assert np.all(kpa_to_psi(np.abs(sup.y[-10:] - sup.r[-10:])) < 0.02)


@pytest.mark.parametrize("name", ["pi_paper_t2", "lqi"])
def test_keep_small_slow_lets_a_leak_keep_its_loop(name):
    """A leak opens in chamber 1: one sensor cannot tell it from a drift until the discrepancy stops growing, so the
    slow residual flags it. By default the reading is replaced from that first detection, and the loop is blind to
    the leak until absorb_s attributes it to the plant (event IAE 15x the bare loop's for the paper's PI, 30x for
    LQI in the main job). With keep_small_slow the reading stays in the loop while the discrepancy is within
    absorb_psi: the supervised loop answers the leak like the bare one, and the leak is still flagged."""
    entry = next(e for e in S.suite(seed=0) if e.name == "dist_leak_c1")
    t0 = entry.scenario.events[0].t_start
    runs = {"bare": make(name, HEAD), "default": make(name + "+sup", HEAD),
            "soft": Supervisor(controller=make(name, HEAD), head=HEAD, settings=SupervisorSettings(keep_small_slow=True))}
    res = {k: simulate(TRUTH, c, entry.scenario) for k, c in runs.items()}
    iae = {k: float(np.sum(metrics.iae(r, t0=t0))) for k, r in res.items()}
    assert metrics.alarm_samples(res["soft"], t0=t0) > 0  # still detected (and the interlock armed)
    assert iae["soft"] <= 1.5 * iae["bare"], iae
    assert iae["default"] > 3.0 * iae["bare"], iae  # what the option buys
    assert not res["soft"].flags["act_replace"].any() and res["default"].flags["act_replace"].any()


def test_supervised_mpc_keeps_the_walls_through_a_supply_loss():
    """The linear MPC acts through the 0.5 s supply loss (a common-mode fault is not held), its disturbance
    estimate learns the loss, and its recovery overshoots: the interlock, armed hold_off_s = 1 s past the fault,
    keeps every wall within its allowance + 0.05 psi (0.5 s of hold-off let it pass by 0.105 psi)."""
    from mimo_cmp.evaluation.table import compare, safety_table

    table, _, _, _ = compare(["mpc_daqp", "mpc_daqp+sup"], [FAULTS["fault_supply_loss"]])
    row = safety_table(table).iloc[0]
    assert row["dp_excess_bare_psi"] > SAFETY_TOLERANCE_PSI  # the bare MPC does pass its allowance (0.19 psi)
    assert row["dp_excess_sup_psi"] <= SAFETY_TOLERANCE_PSI and bool(row["safe"]), row.to_dict()


@pytest.mark.parametrize("name", ["pi_paper_t2+sup", "lqi+sup"])
def test_drift_detected_within_200_ms_on_several_noise_seeds(name):
    """The slowest finders of the 0.5 psi/s drift (the paper's PI and LQI, whose loops follow the drifting
    reading most gently) find it within 200 ms on the comparison's own noise seed for the scenario and on
    four others. With the static valve error in the slow test's base it took 0.22 s on the suite's seed."""
    entry = next(e for e in S.suite(seed=0) if e.name == "fault_sensor_drift_c3")
    scenarios = [entry.scenario] + [dataclasses.replace(entry.scenario, seed=s) for s in (0, 1, 7, 12345)]
    res = simulate(TRUTH, make(name, HEAD), scenarios)
    delays = [safety_counts(res[b], entry.t_event)["detect_delay_s"] for b in range(len(scenarios))]
    assert max(delays) <= DELAY_LIMIT_S[entry.name] + 1e-9, delays
