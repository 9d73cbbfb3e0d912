"""The notebook studies/wafer.ipynb: stored without outputs, runs clean, and its numbers hold."""

import json
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
NOTEBOOK = REPO / "studies" / "wafer.ipynb"
MARK = "NOTEBOOK_RESULTS_JSON="

pytestmark = pytest.mark.skipif(not NOTEBOOK.is_file(), reason="not run from a checkout (no studies/ folder)")


def _nbformat():
    return pytest.importorskip("nbformat", reason="nbformat not installed (pip install '.[test]')")


def test_notebook_is_stored_without_outputs():
    nbformat = _nbformat()
    nb = nbformat.read(NOTEBOOK, as_version=4)
    nbformat.validate(nb)
    code = [c for c in nb.cells if c.cell_type == "code"]
    assert code, "the notebook has no code cells"
    for c in code:
        assert c.outputs == [] and c.execution_count is None, "clear the outputs before committing"


@pytest.mark.slow
def test_notebook_runs_and_its_numbers_hold():
    nbformat = _nbformat()
    nbclient = pytest.importorskip("nbclient", reason="nbclient not installed (pip install '.[test]')")
    pytest.importorskip("ipykernel", reason="ipykernel not installed (pip install '.[test]')")
    nb = nbformat.read(NOTEBOOK, as_version=4)
    nb.cells.append(nbformat.v4.new_code_cell(
        "import json as _json\n"
        f"print({MARK!r} + _json.dumps({{'fig13': fig13_wiwnu, 'profile': profile, 'pad': pad, "
        "'sigma': msvd.sigma.tolist()}))"
    ))
    client = nbclient.NotebookClient(nb, kernel_name="python3", timeout=300,
                                     resources={"metadata": {"path": str(NOTEBOOK.parent)}})
    client.execute()
    errors = [o for c in nb.cells if c.cell_type == "code" for o in c.outputs if o.output_type == "error"]
    assert not errors, errors
    text = "".join(o.get("text", "") for o in nb.cells[-1].outputs if o.output_type == "stream")
    out = json.loads(next(ln for ln in text.splitlines() if ln.startswith(MARK))[len(MARK):])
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
