"""The notebook studies/explore_scenario.ipynb: stored without outputs, runs clean, and its numbers make sense."""

import json
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
NOTEBOOK = REPO / "studies" / "explore_scenario.ipynb"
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
def test_notebook_runs_and_its_metrics_hold():
    nbformat = _nbformat()
    nbclient = pytest.importorskip("nbclient", reason="nbclient not installed (pip install '.[test]')")
    pytest.importorskip("ipykernel", reason="ipykernel not installed (pip install '.[test]')")
    nb = nbformat.read(NOTEBOOK, as_version=4)
    # an extra cell reads the notebook's variables back out
    nb.cells.append(nbformat.v4.new_code_cell(
        "import json as _json\n"
        f"print({MARK!r} + _json.dumps({{'names': NAMES, 'default': metrics_table, 'stiff': metrics_2}}))"
    ))
    client = nbclient.NotebookClient(nb, kernel_name="python3", timeout=180,
                                     resources={"metadata": {"path": str(NOTEBOOK.parent)}})
    client.execute()
    errors = [o for c in nb.cells if c.cell_type == "code" for o in c.outputs if o.output_type == "error"]
    assert not errors, errors
    text = "".join(o.get("text", "") for o in nb.cells[-1].outputs if o.output_type == "stream")
    line = next(ln for ln in text.splitlines() if ln.startswith(MARK))
    out = json.loads(line[len(MARK):])
    names, default, stiff = out["names"], out["default"], out["stiff"]
    assert {"pi_paper_t2", "static_decoupler", "lqi"} <= set(names) == set(default) == set(stiff)
    # the paper's spec on the chosen step, for the paper's PI (Table 2 gains) and the others
    for name in names:
        assert default[name]["sse_psi"] < 0.02, name
        assert 0 < default[name]["response_time_s"] < 1.5, name
    # zones 1 and 3 end 0.4 psi above their neighbours: the walls see at least that (minus two bands)
    assert all(default[n]["max_wall_dp_psi"] >= 0.4 - 2 * 0.02 for n in names)
    # walls that displace more volume couple more: every controller's held zones are disturbed more
    for name in names:
        assert stiff[name]["coupling_peak_psi"] > default[name]["coupling_peak_psi"], name
