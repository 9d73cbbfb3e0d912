"""The identification study: its quick run writes every table and figure, and the numbers hold."""

import importlib.util
import json

import numpy as np
import pandas as pd
import pytest

from mimo_cmp import cli, paper

HAS_ANALYSIS = importlib.util.find_spec("mimo_cmp.analysis") is not None


@pytest.fixture(scope="module")
def study_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("results")
    assert cli.main(["run", "identification", "--quick", "--quiet", "--out", str(out)]) == 0
    return out / "identification"


def test_writes_the_expected_files(study_dir):
    expected = ["protocol", "coupling", "mimo_fit", "mimo_coupling"] + (["interaction", "rga_number"]
                                                                          if HAS_ANALYSIS else [])
    for stem in expected:
        assert (study_dir / f"{stem}.csv").is_file(), stem
        assert (study_dir / f"{stem}.md").is_file(), stem
    figures = ["fig4_zone1_step", "fig5_zone3_step", "fig6_preinflated", "fig7_zones34_together",
               "mimo_validation", "mimo_steps"] + (["rga", "singular_values"] if HAS_ANALYSIS else [])
    for stem in figures:
        assert (study_dir / f"{stem}.png").stat().st_size > 10_000, stem
    manifest = json.loads((study_dir / "manifest.json").read_text())
    assert manifest["quick"] is True
    assert manifest["parameters"]["mimo_settings"]["validation_seed"] != manifest["parameters"]["mimo_settings"]["seed"]
    assert (study_dir / "mimo_model.json").is_file()


def test_protocol_identifies_the_paper_time_constants(study_dir):
    df = pd.read_csv(study_dir / "protocol.csv")
    assert list(df["chamber"]) == [1, 2, 3, 4]
    np.testing.assert_allclose(df["paper_T_s"], paper.TIME_CONSTANTS_S)
    # the protocol with the paper's method: within 5 % (measured < 0.4 %)
    assert np.all(np.abs(df["T_protocol_s"] / df["paper_T_s"] - 1) <= 0.05)
    assert np.all(np.abs(df["K_protocol_kpa_per_v"] / paper.K_KPA_PER_V - 1) <= 0.03)
    # least squares: interval reported and ordered
    assert np.all(df["T_lsq_ci95_low_s"] < df["T_lsq_s"]) and np.all(df["T_lsq_s"] < df["T_lsq_ci95_high_s"])
    # the naive protocol's error is reported; without pre-inflated neighbours the coupling slows the
    # response of the inner chambers (measured +19 % and +15 % for chambers 2 and 3)
    err = df["T_naive_rel_err"].to_numpy()
    assert np.all(np.isfinite(err))
    np.testing.assert_allclose(err, df["T_naive_s"] / df["paper_T_s"] - 1)
    assert np.max(np.abs(err)) > 0.05


def test_coupling_table_reproduces_the_papers_observations(study_dir):
    df = pd.read_csv(study_dir / "coupling.csv")
    peak = {(r.case, r.zone): r.peak_dev_psi for r in df.itertuples()}
    # Fig. 4: the neighbour's peak grows with the step and it returns to its set value
    assert peak[("z1 2 psi", 2)] > peak[("z1 0.5 psi", 2)]
    # "returns to its set value": within the paper's steady-state spec (on the recalibrated head the valve's
    # resolution and hysteresis make the PI hunt by a few mpsi, as Table 1's errors of 0.003-0.02 psi do;
    # measured up to 0.006 psi); a loop that did not return would sit a coupling peak away (0.05-0.3 psi)
    assert df.loc[df["case"].str.startswith("z1"), "end_dev_psi"].max() < paper.SSE_SPEC_PSI
    # Fig. 5: zone 3 couples more than zone 1
    assert min(peak[("z3 2 psi", 2)], peak[("z3 2 psi", 4)]) > peak[("z1 2 psi", 2)]
    # Fig. 6: a pre-inflated neighbour sees a much smaller peak
    assert peak[("z1 2 psi", 2)] > 5 * peak[("z1 2 psi, z2 pre-inflated", 2)]
    assert set(df["figure"]) == {"Fig. 4", "Fig. 5", "Fig. 6", "Fig. 7"}


def test_mimo_tables_meet_the_acceptance(study_dir):
    fit = pd.read_csv(study_dir / "mimo_fit.csv")
    assert np.all(fit["fit_validation_pct"] >= 90.0)
    cp = pd.read_csv(study_dir / "mimo_coupling.csv")
    assert len(cp) == 6
    assert np.all(np.abs(cp["ratio"] - 1) <= 0.20)


@pytest.mark.skipif(not HAS_ANALYSIS, reason="mimo_cmp.analysis is not available")
def test_interaction_table_shows_static_decoupling(study_dir):
    df = pd.read_csv(study_dir / "interaction.csv")
    lin = df[df["model"].str.startswith("linearised")].iloc[0]
    # at steady state each valve sets its own chamber: RGA(0) = I, Niederlinski index 1
    for i in range(1, 5):
        assert lin[f"rga_ss_{i}{i}"] == pytest.approx(1.0, abs=1e-9)
    assert lin["niederlinski_ss"] == pytest.approx(1.0, abs=1e-9)
    assert lin["rga_number_ss"] < 1e-9
    # ... but not over frequency: the peak lies at the chamber bandwidths and above
    assert lin["rga_number_peak"] > 0.3
    assert 3.0 < lin["omega_rga_peak_rad_s"] < 100.0
    ident = df[df["model"].str.startswith("identified")].iloc[0]
    assert ident["rga_number_ss"] < 0.01
