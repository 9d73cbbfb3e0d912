"""The automated sequential tuning and the loop tuning."""

import numpy as np
import pytest

from mimo_cmp import paper
from mimo_cmp.controllers.decoupling import StaticDecoupler
from mimo_cmp.controllers.pi import IntegralSeparationPI
from mimo_cmp.registry import design_head, design_model, sequential_gains
from mimo_cmp.sim.scenario import Scenario
from mimo_cmp.sim.simulator import simulate
from mimo_cmp.tuning import (
    all_together_metrics,
    coupling_peak_profile,
    profile_scenarios,
    sequential_tuning,
    tune_loops,
    with_batch_gains,
)
from mimo_cmp.units import psi_to_kpa


@pytest.fixture(scope="module")
def tuning(default_plant):
    return sequential_gains(design_head(default_plant))  # cached: shared with the contract test


def test_batch_gains_equal_separate_runs(default_plant):
    sc = Scenario.step_psi(before_psi=[0.0] * 4, after_psi=[1.0] * 4, duration=1.0, seed=2)
    kp = np.array([[8.0, 12.0, 15.0, 11.0], [3.0, 4.0, 5.0, 6.0]])
    ki = np.array([[5.0, 6.0, 6.0, 6.0], [10.0, 9.0, 8.0, 7.0]])
    batch = simulate(default_plant, with_batch_gains(IntegralSeparationPI(), kp, ki), [sc, sc])
    for b in range(2):
        one = simulate(default_plant, IntegralSeparationPI(kp=kp[b], ki=ki[b]), sc)
        np.testing.assert_allclose(batch.u[:, b], one.u, rtol=0, atol=1e-12)


def test_with_batch_gains_rejects_bad_input():
    with pytest.raises(TypeError):
        with_batch_gains(object(), [[1.0] * 4], [[1.0] * 4])
    with pytest.raises(ValueError):
        with_batch_gains(IntegralSeparationPI(), [[-1.0] * 4], [[1.0] * 4])


def test_coupling_peak_definition():
    n = 50
    alone = np.zeros((n, 4))
    y = alone.copy()
    assert np.all(coupling_peak_profile(y, alone) == 0)
    y[10, 1] = psi_to_kpa(0.1)
    y[20, 3] = -psi_to_kpa(0.05)
    np.testing.assert_allclose(coupling_peak_profile(y, alone), [0.0, 0.1, 0.0, 0.05], atol=1e-12)
    scs = profile_scenarios()
    assert len(scs) == 5
    np.testing.assert_allclose(scs[0].setpoints[-1], psi_to_kpa([2.0, 1.0, 2.0, 1.0]))
    np.testing.assert_allclose(scs[2].setpoints[-1], psi_to_kpa([1.5, 1.0, 1.5, 1.5]))


def test_sequential_tuning_is_deterministic_on_a_small_grid(default_plant):
    kw = dict(grid_kp=(3.0, 8.0), grid_ki=(5.0, 10.0), horizon=2.0, refine_factors=(0.8, 1.0), refine_sweeps=1)
    a = sequential_tuning(default_plant, **kw)
    b = sequential_tuning(default_plant, **kw)
    assert a == b
    assert len(a.log) == 12
    with pytest.raises(TypeError):
        sequential_tuning(design_model(default_plant))


def test_pre_inflated_gains_differ_from_naive(tuning):
    """The paper's qualitative point: tuning with neighbours pre-inflated gives other gains."""
    assert (tuning.naive["kp"], tuning.naive["ki"]) != (tuning.table2["kp"], tuning.table2["ki"])


def test_table3_gains_meet_the_spec_all_together(tuning, default_plant):
    """The found Table 3 gains, all four chambers stepped together on the simulated head: every zone meets the
    paper's steady-state spec, and the tuning log is finite."""
    m3 = all_together_metrics(default_plant, IntegralSeparationPI(**tuning.table3))
    assert np.all(m3["sse_psi"] < paper.SSE_SPEC_PSI)
    j2 = [e["J_s"] for e in tuning.log if e["stage"] == "table2"]
    assert all(np.isfinite(j2))


#: noise seeds of the all-together comparison: a single seed decides the ordering by chance (seed 0 alone
#: gives 0.469 s for Table 3 against 0.476 s for Table 2; seeds 1-4 give the opposite)
ALL_TOGETHER_SEEDS = (0, 1, 2, 3, 4)


@pytest.mark.xfail(strict=True, reason=(
    "the paper's observation does not reproduce on the recalibrated head (issue 11): the automated third step "
    "(coordinate sweeps over four conditions) ends with a mean all-together response of 0.495 s against Table 2's "
    "0.467 s on the truth over noise seeds 0-4 (seed 0 alone: 0.469 against 0.476 s); on the previous head it was "
    "faster. Strict: a tuning that recovers the paper's ordering turns this into a failure to remove the mark"))
def test_table3_step_improves_all_together_response(tuning, default_plant):
    """Table 3 gains beat Table 2 gains with all four chambers inflated together, on the simulated head (the
    paper's claim for its Table 3), on the mean over :data:`ALL_TOGETHER_SEEDS`."""
    def mean_response(gains):
        return np.mean([all_together_metrics(default_plant, IntegralSeparationPI(**gains), seed=s)["response_time_s"]
                        for s in ALL_TOGETHER_SEEDS])

    assert mean_response(tuning.table3) < mean_response(tuning.table2)


def test_tune_loops_returns_grid_values(default_plant):
    c = StaticDecoupler().design(design_model(default_plant))
    kp, ki = tune_loops(default_plant, c, grid_kp=(2.0, 8.0), grid_ki=(5.0,), horizon=2.0)
    assert len(kp) == 4 and set(kp) <= {2.0, 8.0} and set(ki) == {5.0}
    kp1, _ = tune_loops(default_plant, c, grid_kp=(2.0, 8.0), grid_ki=(5.0,), horizon=2.0, per_loop=False)
    assert len(set(kp1)) == 1


def test_controllers_study_quick(tmp_path):
    import pandas as pd

    from mimo_cmp.cli import main

    assert main(["run", "controllers", "--quick", "--quiet", "--out", str(tmp_path)]) == 0
    out = tmp_path / "controllers"
    for f in ("sequential_gains.csv", "all_together.csv", "profile_step.csv", "profile_step.png", "manifest.json"):
        assert (out / f).exists(), f
    t = pd.read_csv(out / "profile_step.csv")
    assert t.loc[t["controller"] == "pi_paper_t2", "ratio_to_paper_pi"].iloc[0] == 1.0
    assert t["uniform_ok"].all()
    assert (t["worst_coupling_psi"] > 0).all()
