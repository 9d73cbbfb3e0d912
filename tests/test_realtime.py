"""Compute time in the verdict (mimo_cmp.evaluation.realtime) and the simulator's computation delay."""

import math

import numpy as np
import pandas as pd
import pytest

from mimo_cmp import scenarios as S
from mimo_cmp.controllers.pi import IntegralSeparationPI
from mimo_cmp.evaluation.realtime import BUDGET_FRACTION, best_realtime, latency_rows, realtime_table, verdict_by_speed
from mimo_cmp.evaluation.table import compare
from mimo_cmp.plants.actuators import held_reading_inverse, sensor_errors
from mimo_cmp.plants.params import Plant
from mimo_cmp.registry import design_head, make
from mimo_cmp.sim import Scenario, simulate
from mimo_cmp.units import psi_to_kpa


def _summary(names, ranks):
    return pd.DataFrame({"position": np.arange(1, len(names) + 1, dtype=float), "controller": names,
                         "mean_rank": ranks, "n_wins": [3, 2, 1, 0][:len(names)]})


def _rt(p99):
    budget = BUDGET_FRACTION * 0.01 * 1e6
    return pd.DataFrame({"controller": list(p99), "step_p99_us": list(p99.values()), "budget_us": budget,
                         "real_time": [v < budget for v in p99.values()],
                         "margin": [budget / v for v in p99.values()]})


def test_best_realtime_skips_a_controller_over_budget():
    summ = _summary(["nmpc", "mpc_daqp", "pi_paper_t2"], [2.0, 3.0, 5.0])
    best = best_realtime(summ, _rt({"nmpc": 28000.0, "mpc_daqp": 250.0, "pi_paper_t2": 3.0}))
    assert best["controller"] == "mpc_daqp" and best["position"] == 2
    assert best["best_overall"] == "nmpc" and not best["best_overall_real_time"]
    assert best["margin"] == pytest.approx(5000.0 / 250.0)
    assert best["next_realtime"] == "pi_paper_t2"


def test_best_realtime_when_the_leader_is_real_time_and_when_none_is():
    summ = _summary(["a", "b"], [1.5, 2.5])
    best = best_realtime(summ, _rt({"a": 10.0, "b": 20.0}))
    assert best["controller"] == "a" and best["best_overall_real_time"]
    assert best_realtime(summ, _rt({"a": 6000.0, "b": 9000.0})) is None
    # a budget exactly reached is not under it
    assert best_realtime(summ, _rt({"a": 5000.0, "b": 9000.0})) is None


def _rt_on(ratios, reference):
    """A realtime table measured on a machine whose reference workload takes ``reference`` us."""
    rt = _rt({c: q * reference for c, q in ratios.items()})
    rt["reference_us"] = reference
    rt["p99_over_reference"] = list(ratios.values())
    return rt


def test_verdict_by_speed_lists_the_verdict_over_machine_speeds_and_agrees_with_best_realtime():
    summ = _summary(["a", "b", "c", "d"], [1.0, 2.0, 3.0, 4.0])
    ratios = {"a": 40.0, "b": 10.0, "c": 20.0, "d": 5.0}  # real-time below 125, 500, 250, 1000 us of reference
    ranges = verdict_by_speed(summ, _rt_on(ratios, 100.0))
    # fastest machines: a; then b (c is never the verdict: b, ranked above it, lasts longer); then d
    assert ranges["controller"].tolist() == ["a", "b", "d"]
    np.testing.assert_allclose(ranges["from_reference_us"], [0.0, 125.0, 500.0])
    np.testing.assert_allclose(ranges["to_reference_us"], [125.0, 500.0, 1000.0])
    assert ranges["position"].tolist() == [1, 2, 4]
    # the same verdict best_realtime gives when the table is measured on such a machine (the ratios held)
    for reference in (50.0, 124.0, 126.0, 300.0, 499.0, 501.0, 999.0):
        here = best_realtime(summ, _rt_on(ratios, reference))["controller"]
        row = ranges[(ranges.from_reference_us <= reference) & (reference < ranges.to_reference_us)]
        assert row["controller"].tolist() == [here], reference
    assert best_realtime(summ, _rt_on(ratios, 1001.0)) is None  # slower than every range: none is real-time
    # unranked controllers (no position) and rows without a ratio are not a verdict
    summ.loc[summ.controller == "a", "position"] = np.nan
    rt = _rt_on(ratios, 100.0)
    rt.loc[rt.controller == "b", "p99_over_reference"] = np.nan
    assert verdict_by_speed(summ, rt)["controller"].tolist() == ["c", "d"]


def test_the_report_puts_the_verdict_by_speed_in_words():
    from mimo_cmp.studies.reports import _by_speed

    summ = _summary(["a", "b"], [1.0, 2.0])
    rt = _rt_on({"a": 40.0, "b": 10.0}, 100.0)
    best = {**best_realtime(summ, rt), "by_speed": verdict_by_speed(summ, rt).to_dict("records")}
    text = " ".join(_by_speed(best, rt))
    assert "a (position 1) up to 125 us (1.2x this one's) (the verdict here)" in text
    assert "b (position 2) 125-500 us (5x this one's)" in text
    assert "this one: 100 us" in text
    assert _by_speed({**best, "by_speed": []}, rt) == []


def test_delay_shifts_the_applied_command_by_whole_samples(default_plant):
    sc = Scenario.step_psi(before_psi=[0.5] * 4, after_psi=[1.0] * 4, duration=0.3, seed=2)
    c = IntegralSeparationPI.paper_table2()
    a = simulate(default_plant.replace(sensor=default_plant.sensor.replace(noise_std=0.0)), c, sc)
    b = simulate(default_plant.replace(sensor=default_plant.sensor.replace(noise_std=0.0)), c, sc, delay=2)
    # the first two samples keep the bumpless start command (the one that holds 0.5 psi) ...
    np.testing.assert_array_equal(b.u_valve[1], b.u_valve[0])
    step = 10.0 / (2**12 - 1)
    # On the recalibrated head (issue 11) the command that holds 0.5 psi is not 0.5 psi / K
    # (0.3443 V, the old head's number): the loop holds the *reading* at 0.5 psi, so the true
    # pressure is the one whose reading, with this run's zero and span errors (seed 2: zero
    # -0.12..+0.06 kPa; noise_std = 0 does not remove them), is 0.5 psi, and the valve also feeds
    # the chamber's leak: u = (1 + R leak) p_true / K. Measured 0.3394-0.3590 V, equal to this
    # formula through the 12-bit D/A to 1e-12 V (the same tolerance as before).
    dh = default_plant.head
    zero, span, _ = sensor_errors([sc.seed], default_plant.sensor)
    p_true = held_reading_inverse(np.full(4, psi_to_kpa(0.5)), zero[0], span[0])
    u_hold = (1.0 + dh.resistance * dh.leak) * p_true / dh.valve_gain
    np.testing.assert_allclose(b.u_valve[0], np.round(u_hold / step) * step, atol=1e-12)
    assert not np.allclose(a.u_valve[1], b.u_valve[1])  # without the delay the step acts at once
    # ... then the command computed two samples earlier, through the 12-bit D/A
    np.testing.assert_allclose(b.u_valve[2], np.round(b.u[0] / step) * step, atol=1e-12)
    assert b.meta["delay_samples"] == 2 and a.meta["delay_samples"] == 0
    with pytest.raises((TypeError, ValueError), match="delay"):
        simulate(default_plant, c, sc, delay=-1)


def test_realtime_table_and_latency_rows_on_cheap_controllers():
    truth = Plant.default()
    dh = design_head(truth)
    entries = [S.single_chamber_step(1, 1.0, duration=1.5), S.uniform_step(1.0, duration=1.5)]
    names = ["pi_paper_t2", "lqi"]
    table, _, _, controllers = compare(names, entries, truth=truth, design=dh)
    rt = realtime_table(controllers, truth, dh, entries[0].scenario)
    assert list(rt["controller"]) == names
    assert (rt["step_p99_us"] >= rt["step_median_us"]).all() and (rt["n_steps"] == 149).all()
    assert (rt["real_time"] == (rt["step_p99_us"] < rt["budget_us"])).all()
    # the machine's speed beside each run: a positive time, and the p99 in its units
    assert (rt["reference_us"] > 0).all() and np.isfinite(rt["reference_us"]).all()
    np.testing.assert_allclose(rt["p99_over_reference"], rt["step_p99_us"] / rt["reference_us"], rtol=1e-12)
    # the slowest machine (by its reference time) on which each stays real-time: real-time here iff it is above ours
    np.testing.assert_allclose(rt["real_time_up_to_reference_us"], rt["budget_us"] / rt["p99_over_reference"],
                               rtol=1e-12)
    assert (rt["real_time"] == (rt["reference_us"] < rt["real_time_up_to_reference_us"])).all()
    lat = latency_rows(names, controllers, entries, truth, dh, table, delay=1)
    assert len(lat) == 4 and set(lat["scenario"]) == {e.name for e in entries}
    # the delay-free column is the comparison's own number
    ref = table.set_index(["controller", "scenario"])["response_time_s"]
    for r in lat.itertuples():
        assert r.no_delay == ref[(r.controller, r.scenario)]
        assert r.ratio > 0
        if (r.controller, r.scenario) == ("pi_paper_t2", "uniform_1psi"):
            # On the recalibrated head (issue 11: zone 4's valve lag 0.061 s instead of 0.073 s, its
            # fill/vent flow limits 12.4 instead of 18.5 cm^3/s) one sample of delay leaves the paper's
            # Kp = 11 loop of the small (15 cm^3) zone 4 in a sustained oscillation, measured between
            # 0.92 and 1.05 psi up to 4 s, the same with an ideal valve, no leak and an ideal sensor (so
            # it is the loop's phase margin, not the new valve or sensor errors): it never settles in
            # +-0.02 psi, and the row says so (inf) instead of a number. On the old head it settled.
            assert math.isinf(r.delay_1) and math.isinf(r.ratio) and "zone(s) [4] never settled" in r.note
        else:  # measured 1.02-1.35 (pi_paper_t2 single_c1_1psi 0.69 -> 0.93 s; lqi 1.02, 1.03)
            assert math.isfinite(r.ratio)
    # one sample of delay is a real change of the closed loop
    assert not np.allclose(lat["no_delay"], lat["delay_1"])
    assert make("pi_paper_t2", dh).capabilities.cost == "negligible"


def test_latency_rows_add_the_real_time_nmpc_told_the_delay():
    """A controller with a ``delay`` hyperparameter gets a second set of rows, told the delay; on the suite's
    0.5 psi all-zone step one sample of delay costs the real-time NMPC 0.05 s (0.13 -> 0.18 s measured; with the
    plain filter, ``kf_adapt=None``, it crawls: 3.81 s), told the delay 0.01 s (0.14 s)."""
    from mimo_cmp.evaluation.realtime import TOLD_DELAY_SUFFIX

    truth = Plant.default()
    dh = design_head(truth)
    entries = [e for e in S.suite(seed=0) if e.name in ("uniform_0.5psi", "single_c4_1psi")]
    table, _, _, controllers = compare(["nmpc_rti"], entries, truth=truth, design=dh)
    lat = latency_rows(["nmpc_rti"], controllers, entries, truth, dh, table, delay=1).set_index(["controller", "scenario"])
    assert sorted(set(lat.index.get_level_values(0))) == ["nmpc_rti", "nmpc_rti" + TOLD_DELAY_SUFFIX]
    ref = table.set_index(["controller", "scenario"])["response_time_s"]
    plain, told = lat.loc[("nmpc_rti", "uniform_0.5psi")], lat.loc[("nmpc_rti" + TOLD_DELAY_SUFFIX, "uniform_0.5psi")]
    assert plain.no_delay == told.no_delay == ref[("nmpc_rti", "uniform_0.5psi")]
    assert plain.delay_1 > told.delay_1 + 0.02 and told.delay_1 <= plain.no_delay + 0.02, (plain.delay_1, told.delay_1)
    # told the wall limit too, and kept its delay (registry.rebuild)
    assert "wall limit dp_max" in lat.loc[("nmpc_rti" + TOLD_DELAY_SUFFIX, "single_c4_1psi")].note
    only = latency_rows(["nmpc_rti"], controllers, entries, truth, dh, table, delay=1, compensate=False)
    assert set(only["controller"]) == {"nmpc_rti"} and len(only) == len(entries)


def test_the_reference_workload_is_a_positive_time_and_checks_its_input():
    from mimo_cmp.evaluation.realtime import reference_us

    t = [reference_us(repeats=5) for _ in range(2)]
    assert all(0 < v < 1e6 for v in t)
    with pytest.raises((TypeError, ValueError), match="repeats"):
        reference_us(repeats=0)


def test_timing_entries_are_the_named_scenarios_in_order_or_the_recipe():
    from mimo_cmp.evaluation.realtime import TIMING_SCENARIOS, timing_entries

    suite = S.suite(seed=0)
    assert [e.name for e in timing_entries(suite)] == list(TIMING_SCENARIOS)
    others = [e for e in suite if e.name not in TIMING_SCENARIOS]
    assert [e.group for e in timing_entries(others)] == ["recipe"] or not any(e.group == "recipe" for e in others)
    steps = [e for e in suite if e.group == "single"]
    assert timing_entries(steps) == [steps[0]]


def test_realtime_table_times_fresh_controllers_on_every_scenario_and_skips_hopeless_ones():
    """Each controller is rebuilt and run on every timing scenario (the given, already run, objects untouched); the
    p99 is its worst run's; one over twice the budget on a run is not run on the next."""
    truth = Plant.default()
    dh = design_head(truth)
    entries = [S.single_chamber_step(1, 1.0, duration=1.5), S.uniform_step(1.0, duration=1.0)]
    names = ["pi_paper_t2", "lqi"]
    _, _, _, controllers = compare(names, entries, truth=truth, design=dh)
    calls = {n: 0 for n in controllers}
    for n, c in controllers.items():  # count the steps of the given objects (a rebuilt one has its class's step)
        def counted(y, r, _n=n, _step=c.step):
            calls[_n] += 1
            return _step(y, r)
        c.step = counted
    scs = [e.scenario for e in entries]
    rt = realtime_table(controllers, truth, dh, scs, dt=10.0)  # a 5 s budget: every one real-time
    assert calls == {n: 0 for n in controllers}  # fresh controllers ran, not these
    assert (rt["n_scenarios"] == 2).all() and (rt["n_steps"] == 149 + 99).all()
    assert set(rt["worst_scenario"]) <= {e.name for e in entries} and rt["real_time"].all() and rt["fresh"].all()
    rt = realtime_table(controllers, truth, dh, scs, dt=1e-9)  # a budget no step meets: one run each
    assert (rt["n_scenarios"] == 1).all() and (rt["n_steps"] == 149).all() and not rt["real_time"].any()
    assert (rt["worst_scenario"] == entries[0].name).all()
    warm = realtime_table(controllers, truth, dh, scs[:1], fresh=False)
    assert calls == {n: 150 for n in controllers}  # fresh=False: the given objects ran
    assert (warm["n_scenarios"] == 1).all() and not warm["fresh"].any()
    with pytest.raises(ValueError, match="at least one timing scenario"):
        realtime_table(controllers, truth, dh, [])
