"""Monte Carlo sweeps: deterministic perturbations, identical results on every backend (mimo_cmp.sweep)."""

import numpy as np
import pandas as pd
import pytest

from mimo_cmp.plants.params import Plant
from mimo_cmp.sim.scenario import Scenario
from mimo_cmp.sweep import DEFAULT_RANGES, monte_carlo, perturbed_heads, run_sweep


def _square(x):
    return x * x


def test_perturbed_heads_deterministic_and_in_range():
    head = Plant.default().head
    a = perturbed_heads(head, 20, seed=3)
    b = perturbed_heads(head, 20, seed=3)
    c = perturbed_heads(head, 20, seed=4)
    assert len(a) == 20
    assert all(x == y for x, y in zip(a, b))
    assert not all(x == y for x, y in zip(a, c))
    # head i does not depend on how many heads are drawn
    assert all(x == y for x, y in zip(perturbed_heads(head, 5, seed=3), a[:5]))
    for h in a:
        for name, (lo, hi) in DEFAULT_RANGES.items():
            f = np.asarray(getattr(h, name)) / np.asarray(getattr(head, name))
            assert np.all(f >= lo) and np.all(f <= hi), name
        for name in ("fill_max", "compliance", "wall_psat", "valve_tau"):  # not perturbed
            np.testing.assert_array_equal(getattr(h, name), getattr(head, name))
    factors = np.array([np.asarray(h.resistance) / head.resistance for h in a])
    assert factors.std() > 0.03  # really spread


def test_perturbed_heads_rejects_bad_ranges():
    head = Plant.default().head
    with pytest.raises(ValueError, match="unknown"):
        perturbed_heads(head, 2, seed=0, ranges={"nope": (0.9, 1.1)})
    with pytest.raises(ValueError):
        perturbed_heads(head, 2, seed=0, ranges={"volume": (1.1, 0.9)})


def test_run_sweep_order_and_chunks():
    items = list(range(7))
    assert run_sweep(_square, items) == [i * i for i in items]
    assert run_sweep(_square, items, chunk_size=3) == [i * i for i in items]
    with pytest.raises(ValueError):
        run_sweep(_square, items, backend="nope")
    with pytest.raises(ValueError, match="Client"):
        run_sweep(_square, items, backend="dask")


def test_monte_carlo_identical_on_serial_joblib_dask():
    pytest.importorskip("joblib")
    distributed = pytest.importorskip("dask.distributed")
    sc = Scenario.step_psi(before_psi=[0.0] * 4, after_psi=[1.0] * 4, duration=1.0)
    kw = dict(seed=11, batch_size=4)
    serial = monte_carlo("pi_paper_t2", sc, 8, backend="serial", **kw)
    assert isinstance(serial, pd.DataFrame) and len(serial) == 8
    assert list(serial["plant"]) == list(range(8))
    assert serial["response_time_s"].between(0.0, 1.0).all()
    # chunking does not change anything
    pd.testing.assert_frame_equal(serial, monte_carlo("pi_paper_t2", sc, 8, seed=11, batch_size=3))
    joblib_ = monte_carlo("pi_paper_t2", sc, 8, backend="joblib", n_jobs=2, **kw)
    pd.testing.assert_frame_equal(serial, joblib_, check_exact=True)
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=None) as cluster, distributed.Client(cluster) as client:
        dask_ = monte_carlo("pi_paper_t2", sc, 8, backend="dask", client=client, **kw)
        assert run_sweep(_square, range(5), backend="dask", client=client, chunk_size=2) == [0, 1, 4, 9, 16]
    pd.testing.assert_frame_equal(serial, dask_, check_exact=True)
    # plants differ, so the metrics do
    assert serial["response_time_s"].nunique() > 1
    # the spec column follows its definition
    expect = (serial["response_time_s"] < 1.5) & (serial["sse_psi"] < 0.02)
    assert (serial["meets_spec"] == expect).all()
