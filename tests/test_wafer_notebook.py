"""The notebook studies/wafer.ipynb: stored without outputs, runs clean, and its numbers hold."""

from pathlib import Path

import pytest
from notebook_runner import assert_stored_without_outputs, run_and_read

REPO = Path(__file__).resolve().parents[1]
NOTEBOOK = REPO / "studies" / "wafer.ipynb"

pytestmark = pytest.mark.skipif(not NOTEBOOK.is_file(), reason="not run from a checkout (no studies/ folder)")


def test_notebook_is_stored_without_outputs():
    assert_stored_without_outputs(NOTEBOOK)


@pytest.mark.slow
def test_notebook_runs_and_its_numbers_hold():
    out = run_and_read(NOTEBOOK, "{'fig13': fig13_wiwnu, 'profile': profile, 'pad': pad, 'sigma': msvd.sigma.tolist()}",
                       timeout=300)
    # (a) nearly uniform at 1 psi
    assert 0.0 < out["fig13"] < 1.5
    # (b) every shape: the QP at least as flat as least squares (to the smoothness term), better than uniform
    assert set(out["profile"]) == {"centre_fast", "edge_fast", "W", "M"}
    for name, w in out["profile"].items():
        assert w["qp"] < w["uniform"] and w["ls"] < w["uniform"], name
        assert w["svd_k4"] == pytest.approx(w["ls"], rel=1e-9), name
        assert w["qp"] == pytest.approx(w["ls"], rel=0.01), name
    assert len(out["sigma"]) == 4 and out["sigma"] == sorted(out["sigma"], reverse=True)
    # (c) the acceptance figures of the pad life
    pad = out["pad"]
    for name in ("dewma", "kalman"):
        assert abs(pad[name]["mean_error_pct"]) <= 2.0 and pad[name]["mean_abs_error_pct"] <= 2.0, name
    for name in ("ewma", "dewma", "dewma_age", "kalman"):
        assert pad[name]["mean_abs_error_pct"] < pad["none"]["mean_abs_error_pct"], name
        assert pad[name]["mean_wiwnu_pct"] < pad["none"]["mean_wiwnu_pct"], name
