"""The wafer study: the quick run end to end, byte-identical on a rerun, and the acceptance figures."""

import json
import math

import pandas as pd
import pytest

from mimo_cmp.cli import main
from mimo_cmp.registry import REGISTRY
from mimo_cmp.studies import STUDIES
from mimo_cmp.evaluation import wafer as study
from mimo_cmp.studies.wafer import cascade_controllers


@pytest.fixture(scope="module")
def quick_runs(tmp_path_factory):
    out = []
    for k in range(2):
        root = tmp_path_factory.mktemp(f"wafer_quick_{k}")
        assert main(["run", "wafer", "--quick", "--quiet", "--out", str(root), "--seed", "3"]) == 0
        out.append(root / "wafer")
    return out


def test_factories_cover_the_registry_and_are_lazy():
    from mimo_cmp.registry import design_head
    from mimo_cmp.plants.params import Plant
    from mimo_cmp.units import psi_to_kpa

    design = design_head(Plant.default())
    fac = study.controller_factories(list(REGISTRY), design)  # lazy: building the mapping designs nothing
    assert list(fac) == list(REGISTRY) and all(callable(f) for f in fac.values())
    assert fac["pi_paper_t2"]().name == "pi_paper_t2"
    with pytest.raises(KeyError, match="no_such_controller"):
        study.controller_factories(["no_such_controller"], design)
    # a recipe asking for more than the MPC's wall limit gets an MPC told that limit
    wide = study.controller_factories(["mpc_daqp"], design, dp_max_kpa=psi_to_kpa(0.8))["mpc_daqp"]()
    assert wide.settings.dp_max == pytest.approx(psi_to_kpa(0.8))
    assert study.controller_factories(["mpc_daqp"], design)["mpc_daqp"]().settings.dp_max == pytest.approx(
        psi_to_kpa(0.5))


def test_registered():
    assert STUDIES["wafer"] == "mimo_cmp.studies.wafer"
    assert cascade_controllers() == list(REGISTRY)  # every registered controller, read at run time
    assert cascade_controllers(quick=True) == list(study.QUICK_CONTROLLERS)
    with pytest.raises(KeyError, match="nope"):
        cascade_controllers(requested=["nope"])


@pytest.mark.slow
def test_quick_run_is_byte_identical_on_a_rerun(quick_runs):
    a, b = quick_runs
    csv_a = sorted(p.name for p in a.glob("*.csv"))
    assert csv_a == sorted(p.name for p in b.glob("*.csv"))
    assert {"surface_fig13.csv", "profile_control.csv", "profile_wiwnu.csv", "map_svd.csv", "profile_flagged.csv",
            "pad_life.csv", "cascade_learning.csv", "cascade_learning_wafers.csv",
            "pad_life_summary.csv", "cascade.csv", "cascade_ranking.csv", "cascade_wafers.csv"} <= set(csv_a)
    for name in csv_a:
        assert (a / name).read_bytes() == (b / name).read_bytes(), name
    for png in ("surface_fig13.png", "profile_control.png", "map_svd.png", "pad_life.png", "cascade.png",
                "cascade_learning.png"):
        assert (a / png).stat().st_size > 10_000
    manifest = json.loads((a / "manifest.json").read_text())
    assert manifest["seed"] == 3 and manifest["quick"] is True
    params = manifest["parameters"]
    assert params["seeds"]["pad_life"] == [3] and params["qp_settings"]["polishing"] is True
    assert params["process"]["delay"] >= 1


@pytest.mark.slow
def test_quick_run_figures(quick_runs):
    d = quick_runs[0]
    surf = pd.read_csv(d / "surface_fig13.csv").set_index("variant")
    assert surf.loc["neither", "wiwnu_pct"] < 1e-9  # the closed form: uniform
    assert 0 < surf.loc["full model", "wiwnu_pct"] < 1.5
    prof = pd.read_csv(d / "profile_control.csv")
    assert set(prof["shape"]) == {"centre_fast", "edge_fast", "W", "M"}
    for shape, g in prof.groupby("shape"):
        g = g.set_index("method")
        assert g.loc["qp", "wiwnu_after_pct"] < g.loc["uniform", "wiwnu_after_pct"], shape
        assert g.loc["ls", "wiwnu_after_pct"] == pytest.approx(g.loc["svd_k4", "wiwnu_after_pct"], rel=1e-9)
    flagged = pd.read_csv(d / "profile_flagged.csv")
    assert not flagged["reachable"].any() and set(flagged.loc[flagged["method"] == "qp", "status"]) == {
        "closest_achievable"}
    summ = pd.read_csv(d / "pad_life_summary.csv").set_index("controller")
    for name in ("dewma", "kalman"):
        assert abs(summ.loc[name, "mean_error_pct"]) <= 2.0 and summ.loc[name, "within_2pct_every_replicate"]
    for name in ("ewma", "dewma", "dewma_age", "kalman"):
        assert summ.loc[name, "beats_none_error_every_replicate"] and summ.loc[name, "beats_none_wiwnu_every_replicate"]
    casc = pd.read_csv(d / "cascade.csv")
    assert set(casc["controller"]) == {"ideal", *study.QUICK_CONTROLLERS}
    assert set(casc["polish"]) == {"long", "short"}
    assert all(math.isfinite(v) for v in casc["removal_error_pct"])
    ideal = casc[casc["controller"] == "ideal"]
    assert (ideal["removal_error_vs_ideal_pct"] == 0).all()
    learn = pd.read_csv(d / "cascade_learning.csv").set_index("outer_loop")
    # feedback absorbs the inner loop's systematic effect, feed-forward alone does not
    assert abs(learn.loc["kalman", "effect_second_half_pct"]) < 0.5 * abs(learn.loc["feedforward",
                                                                                 "effect_second_half_pct"])
    rank = pd.read_csv(d / "cascade_ranking.csv")
    assert set(rank["polish"]) == {"long", "short"} and rank["spearman_iae_vs_abs_error_change"].between(-1, 1).all()


@pytest.mark.parametrize("argv", [["--controllers", "nope"], ["--pad-wafers", "25"], ["--cascade-wafers", "0"]],
                         ids=["unknown-controller", "pad-life-within-the-transient", "no-cascade-wafers"])
def test_bad_options(tmp_path, capsys, argv):
    code = main(["run", "wafer", "--quick", "--quiet", "--out", str(tmp_path), *argv])
    assert code == 2
    assert "error" in capsys.readouterr().err
    assert not (tmp_path / "wafer" / "manifest.json").exists()
