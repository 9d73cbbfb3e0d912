"""The notebook studies/explore_scenario.ipynb: stored without outputs, runs clean, and its numbers make sense."""

from pathlib import Path

import pytest
from notebook_runner import assert_stored_without_outputs, run_and_read

REPO = Path(__file__).resolve().parents[1]
NOTEBOOK = REPO / "studies" / "explore_scenario.ipynb"

pytestmark = pytest.mark.skipif(not NOTEBOOK.is_file(), reason="not run from a checkout (no studies/ folder)")


def test_notebook_is_stored_without_outputs():
    assert_stored_without_outputs(NOTEBOOK)


@pytest.mark.slow
def test_notebook_runs_and_its_metrics_hold():
    out = run_and_read(NOTEBOOK, "{'names': NAMES, 'default': metrics_table, 'stiff': metrics_2}", timeout=180)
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
