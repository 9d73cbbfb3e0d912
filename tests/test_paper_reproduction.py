"""The paper's results on the shipped, calibrated head: the acceptance of the foundation.

These are regression checks against the *paper's* numbers with the paper's tolerances
(PLANT.md and issue 11), never against simulated reference values: a recalibration that still
meets the paper passes, one that drifts away fails. Table 1 is judged over 5 noise seeds
(repetitions 0-4, the calibration's), each row against the paper's figure.
"""

import numpy as np
import pytest

from mimo_cmp import calibration, paper
from mimo_cmp import reproduction as table1
from mimo_cmp.plants import Plant
from mimo_cmp.units import kpa_to_psi


@pytest.fixture(scope="module")
def over_seeds():
    return table1.compute_over_seeds(Plant.default(), seeds=range(table1.N_SEEDS))


def test_table1_columns():
    t, _ = table1.compute(Plant.default(), seed=0)
    assert list(t.columns[:6]) == ["set_psi", "paper_response_s", "sim_response_s", "paper_sse_psi", "sim_sse_psi",
                                   "sim_sse_true_psi"]
    np.testing.assert_array_equal(t["set_psi"], [row[0] for row in paper.TABLE1])


def test_rows_are_separate_experiments():
    # each row of each repetition has a noise seed of its own (independent sensor errors, as separate runs)
    seeds = [sc.seed for s in range(table1.N_SEEDS) for sc in table1.scenarios(seed=s)]
    assert len(set(seeds)) == len(seeds) == table1.N_SEEDS * table1.N_ROWS


def test_table1_mean_response_times_within_10_percent(over_seeds):
    summ, long, _ = over_seeds
    assert (summ["n_seeds"] == table1.N_SEEDS).all()
    rel = summ["sim_response_mean_s"] / summ["paper_response_s"] - 1.0
    assert np.all(np.abs(rel) <= table1.RESPONSE_MEAN_TOLERANCE), summ[
        ["set_psi", "paper_response_s", "sim_response_mean_s", "sim_response_std_s"]].to_string()
    # and every single run within the 20 % of PLANT.md's single-run target or settled anyway
    assert np.isfinite(long["response_s"]).all()


def test_table1_steady_state_errors_match_the_papers_distribution(over_seeds):
    """Issue 11: over 8 rows x 5 seeds, the median within x2 of the paper's 0.0157 psi, spread covering its range."""
    _, long, _ = over_seeds
    d = table1.sse_distribution(long["sse_true_psi"])
    assert d["n"] == 40
    assert d["paper_median"] == pytest.approx(0.01575)
    assert d["median_factor"] <= table1.SSE_MEDIAN_FACTOR, d
    assert d["coverage"] >= table1.SSE_COVERAGE_MIN, d
    # the spread is a spread: not one value repeated
    assert d["q90"] > 3 * d["q10"]


def test_the_reading_is_regulated_its_error_stays_far_below_the_spec(over_seeds):
    _, long, _ = over_seeds
    assert (long["sse_psi"] < paper.SSE_SPEC_PSI).all()
    # the reading's error is the integrator's business: at most a tenth of the true pressure's
    assert np.median(long["sse_psi"]) < 0.1 * np.median(long["sse_true_psi"])


def test_the_measured_error_is_the_integrators_change_over_the_window(over_seeds):
    """Why the reading's steady-state error is small: mean(r - y) over the window W is
    (I_end - I_start) / (Kp Ki W) for an integrating PI, with I = K u - Kp e (the integrator's demand, kPa)."""
    _, _, res = over_seeds
    kp, ki, K, dt = paper.TABLE2["kp"][0], paper.TABLE2["ki"][0], paper.K_KPA_PER_V, 0.01
    n = res.t.size
    w = slice(n - 100, n)  # the metric's last second
    e = res.r[:, :, 0] - res.y[:, :, 0]
    integ = K * res.u[:, :, 0] - kp * e  # the integrator state of every sample (no saturation at steady state)
    # forward Euler: I_(k+1) = I_k + Kp Ki e_k dt while integrating, so the window's errors sum to the change of I
    change = integ[n - 1] + kp * ki * e[n - 1] * dt - integ[n - 100]
    np.testing.assert_allclose(np.mean(e[w], axis=0), change / (kp * ki * 1.0), atol=1e-6)  # kPa (D/A: 2.4 mV)


def test_table1_response_time_grows_with_set_pressure(over_seeds):
    # the paper's trend (0.54 s at 0.5 psi to 0.91 s at 2 psi): a fit of the mean simulated times against
    # the set pressure must have a clearly positive slope (> 0.05 s/psi)
    summ, _, _ = over_seeds
    slope = np.polyfit(summ["set_psi"], summ["sim_response_mean_s"], 1)[0]
    assert slope > 0.05


def test_table1_holds_the_preinflated_neighbour(over_seeds):
    # chamber 2 is held at 3.5 psi by its own PI throughout: within 0.05 psi at the end of every run
    _, _, res = over_seeds
    assert np.all(np.abs(kpa_to_psi(res.y[-100:, :, 1]).mean(axis=0) - paper.PREINFLATE_PSI) < 0.05)


@pytest.mark.slow
def test_every_calibration_target_ok():
    rows = calibration.evaluate(Plant.default(), seed=0)
    failed = [(r.target, r.simulated, r.tolerance) for r in rows if not r.ok]
    assert not failed, failed
    # every target is a row: 4 K, 4 T, Fig. 9, settling, Figs. 4, 5, 6, 8 mean response times, the true-pressure
    # steady-state distribution, the reading's steady-state error
    assert len(rows) == 4 + 4 + 1 + 1 + 3 + 8 + 1 + 1


def test_gain_readings_support_the_chosen_units():
    # the chosen reading reproduces Table 1; the parallel V/psi reading is far too slow (> 1.5 s, the
    # paper's own spec, on most rows) and the ideal V/psi reading overshoots much more than the chosen one
    df = table1.compare_gain_readings(Plant.default(), seeds=range(2))
    chosen = df["dimensionless, ideal (chosen): response_s"] / df["paper_response_s"] - 1
    assert np.all(np.abs(chosen) <= 0.2)
    assert np.mean(df["V/psi, parallel: response_s"] > paper.RESPONSE_SPEC_S) >= 0.5
    assert (df["V/psi, ideal: overshoot_pct"].mean() > 1.5 * df["dimensionless, ideal (chosen): overshoot_pct"].mean())
