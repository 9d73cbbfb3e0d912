"""The Monte Carlo (mimo_cmp.evaluation.montecarlo) and its study: backends agree, summary, caps, bad input."""

import json

import numpy as np
import pandas as pd
import pytest

from mimo_cmp.cli import main
from mimo_cmp.evaluation import montecarlo as rb
from mimo_cmp.evaluation.perturb import DEFAULT_RANGES, sample_plants
from mimo_cmp.evaluation.plots import plot_robustness
from mimo_cmp.evaluation.runs import SPEC_RESPONSE_TIME_S, SPEC_SSE_PSI
from mimo_cmp.plants.params import Plant

#: cheap to design (no tuning) and vectorised over the batch
NAMES = ["pi_paper_t2", "lqi"]
N = 6
#: 6 plants in chunks of 4: one full and one partial chunk per controller
KW = dict(seed=5, batch_size=4)


@pytest.fixture(scope="module")
def serial():
    return rb.run(NAMES, n_plants=N, backend="serial", **KW)


def test_table_layout_and_spec_definition(serial):
    assert list(serial.columns) == rb.COLUMNS
    assert len(serial) == len(NAMES) * N
    for name in NAMES:
        g = serial[serial["controller"] == name]
        assert list(g["plant"]) == list(range(N))
    # every controller sees the same plants with the same noise (common random numbers)
    seeds = [list(serial.loc[serial["controller"] == n, "noise_seed"]) for n in NAMES]
    assert seeds[0] == seeds[1] and len(set(seeds[0])) == N
    expect = (serial["response_time_s"] < SPEC_RESPONSE_TIME_S) & (serial["sse_psi"] < SPEC_SSE_PSI)
    assert (serial["meets_spec"] == expect).all()
    assert serial["response_time_s"].nunique() > 1  # the plants really differ


def test_physical_properties_of_the_profile_step(serial):
    # zones 2 and 4 are held at 1.5 psi while 1 and 3 step to 1.9: they are disturbed, but not by
    # more than the 0.4 psi their neighbours move; the walls end at 0.4 psi, so the largest wall
    # differential pressure is at least that minus two settling bands (0.02 psi each)
    assert rb.SCENARIO_TO_PSI[1] == rb.SCENARIO_FROM_PSI[1] and rb.SCENARIO_TO_PSI[3] == rb.SCENARIO_FROM_PSI[3]
    cp = serial["coupling_peak_psi"]
    assert cp.notna().all() and (cp > 0).all() and (cp < 0.4).all()
    assert (serial["max_wall_dp_psi"] >= 0.4 - 2 * 0.02).all()
    # both controllers have integral action and meet the spec with a wide margin on +-15 % plants
    assert serial["meets_spec"].all()
    assert (serial["sse_psi"] < SPEC_SSE_PSI / 5).all()


def test_serial_joblib_and_dask_give_identical_numbers(serial):
    pytest.importorskip("joblib")
    distributed = pytest.importorskip("dask.distributed")
    joblib_ = rb.run(NAMES, n_plants=N, backend="joblib", n_jobs=2, **KW)
    pd.testing.assert_frame_equal(serial, joblib_, check_exact=True)
    # threads of one process: each task unpickles its own controller, so no state is shared
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=False,
                                  dashboard_address=None) as cluster, distributed.Client(cluster) as client:
        dask_ = rb.run(NAMES, n_plants=N, backend="dask", client=client, **KW)
    pd.testing.assert_frame_equal(serial, dask_, check_exact=True)


def test_deterministic_and_independent_of_chunking(serial):
    again = rb.run(NAMES, n_plants=N, backend="serial", **KW)
    pd.testing.assert_frame_equal(serial, again, check_exact=True)
    other_chunks = rb.run(NAMES, n_plants=N, backend="serial", seed=KW["seed"], batch_size=N)
    pd.testing.assert_frame_equal(serial, other_chunks, check_exact=True)
    other_seed = rb.run(NAMES, n_plants=N, backend="serial", seed=KW["seed"] + 1, batch_size=4)
    assert not np.array_equal(serial["response_time_s"].to_numpy(), other_seed["response_time_s"].to_numpy())
    # plant i does not depend on how many plants are drawn
    fewer = rb.run(["lqi"], n_plants=3, backend="serial", **KW)
    mine = serial[serial["controller"] == "lqi"].head(3).reset_index(drop=True)
    pd.testing.assert_frame_equal(fewer, mine, check_exact=True)


def test_sampled_plants_stay_inside_the_stated_ranges():
    nominal = Plant.default()
    plants = sample_plants(50, seed=2)
    assert len(plants) == 50
    spread = []
    for p in plants:
        assert p.actuator == nominal.actuator and p.sensor == nominal.sensor
        for name, (lo, hi) in DEFAULT_RANGES.items():
            f = np.asarray(getattr(p.head, name), dtype=float) / np.asarray(getattr(nominal.head, name), dtype=float)
            assert np.all(f >= lo) and np.all(f <= hi), name
        spread.append(np.asarray(p.head.volume) / nominal.head.volume)
        for name in ("compliance", "fill_max", "vent_max", "wall_psat", "valve_tau", "wall_tau"):
            np.testing.assert_array_equal(getattr(p.head, name), getattr(nominal.head, name))
    spread = np.array(spread)
    # uniform on [0.85, 1.15]: the sample fills most of the range
    assert spread.min() < 0.87 and spread.max() > 1.13


def test_sampled_plants_centre_on_a_given_nominal_plant():
    base = Plant.default()
    own = base.replace(head=base.head.replace(volume=np.asarray(base.head.volume) * 1.3))
    plants = sample_plants(20, seed=2, nominal=own)
    default = sample_plants(20, seed=2)
    for p, q in zip(plants, default):  # the same draws, around the other centre
        np.testing.assert_allclose(np.asarray(p.head.volume) / np.asarray(q.head.volume), 1.3)
    with pytest.raises(TypeError, match="nominal must be a Plant"):
        sample_plants(2, nominal=own.head)


def test_summary_share_is_the_mean_of_meets_spec(serial):
    s = rb.summary(serial)
    assert list(s["controller"]) == NAMES
    for name in NAMES:
        g = serial[serial["controller"] == name]
        row = s[s["controller"] == name].iloc[0]
        assert row["share_meets_spec"] == pytest.approx(g["meets_spec"].mean(), abs=0)
        assert row["n_plants"] == N
        assert row["response_time_s_max"] == g["response_time_s"].max()
        assert row["sse_psi_median"] <= row["sse_psi_p90"] <= row["sse_psi_max"]
        assert row["note"] == ""


def test_summary_known_answers_with_an_unsettled_plant():
    df = pd.DataFrame({
        "controller": ["a"] * 4 + ["b"] * 2,
        "response_time_s": [0.5, 1.0, 2.0, np.inf, 0.3, 0.4],
        "sse_psi": [0.001, 0.03, 0.002, 0.004, 0.01, 0.02],
    })
    df["meets_spec"] = (df["response_time_s"] < 1.5) & (df["sse_psi"] < 0.02)
    s = rb.summary(df).set_index("controller")
    assert s.loc["a", "share_meets_spec"] == 0.25 and s.loc["b", "share_meets_spec"] == 0.5
    # nearest-rank quantiles: observed values, well defined with inf
    assert s.loc["a", "response_time_s_median"] == 1.0
    assert s.loc["a", "response_time_s_p90"] == np.inf and s.loc["a", "n_unsettled"] == 1
    assert s.loc["a", "sse_psi_max"] == 0.03
    assert s.loc["b", "n_unsettled"] == 0
    # b was run on fewer plants than a: said so
    assert "2 of 4" in s.loc["b", "note"] and s.loc["a", "note"] == ""
    with pytest.raises(ValueError, match="missing"):
        rb.summary(df.drop(columns="sse_psi"))
    with pytest.raises(ValueError, match="empty"):
        rb.summary(df.iloc[:0])


def test_plant_caps_run_a_prefix_and_are_noted(serial):
    capped = rb.run(NAMES, n_plants=N, backend="serial", max_plants={"lqi": 2}, **KW)
    assert capped.attrs["plant_counts"] == {"pi_paper_t2": N, "lqi": 2}
    lqi = capped[capped["controller"] == "lqi"].reset_index(drop=True)
    ref = serial[serial["controller"] == "lqi"].head(2).reset_index(drop=True)
    pd.testing.assert_frame_equal(lqi, ref, check_exact=True)
    s = rb.summary(capped).set_index("controller")
    assert s.loc["lqi", "n_plants"] == 2 and "first 2 of 6" in s.loc["lqi", "note"]
    assert s.loc["pi_paper_t2", "note"] == ""
    with pytest.raises(ValueError, match="max_plants"):
        rb.run(["lqi"], n_plants=2, backend="serial", max_plants={"lqi": 0})


def test_default_caps_follow_the_declared_cost_class():
    """No list of slow controllers: the cap comes from the cost class each controller declares."""
    costs = {"pi_paper_t2": "negligible", "mpc_daqp": "fast", "mpc_osqp": "moderate", "mpc_cvxpy": "slow",
             "nmpc": "very_slow"}
    counts = rb._plant_counts(list(costs), 200, None, costs)
    assert counts == {"pi_paper_t2": 200, "mpc_daqp": 200, "mpc_osqp": rb.PLANT_CAPS["moderate"],
                      "mpc_cvxpy": rb.PLANT_CAPS["slow"], "nmpc": rb.PLANT_CAPS["very_slow"]}
    assert rb._plant_counts(list(costs), 200, {}, costs) == dict.fromkeys(costs, 200)


@pytest.mark.parametrize(
    ("kwargs", "exc", "match"),
    [
        (dict(controllers=["no_such_controller"]), KeyError, "unknown controller"),
        (dict(controllers=[]), ValueError, "empty"),
        (dict(controllers=["lqi", "lqi"]), ValueError, "more than once"),
        (dict(n_plants=0), ValueError, "n_plants"),
        (dict(n_plants=2.5), TypeError, "n_plants"),
        (dict(n_plants=True), TypeError, "n_plants"),
        (dict(backend="nope"), ValueError, "backend"),
        (dict(backend="dask"), ValueError, "Client"),
        (dict(batch_size=0), ValueError, "batch_size"),
        (dict(seed=-1), ValueError, "seed"),
        (dict(scenario="step"), TypeError, "Scenario"),
        (dict(signal="psi"), ValueError, "signal"),
    ],
    ids=["unknown", "empty", "duplicate", "zero-plants", "float-plants", "bool-plants", "backend", "dask-no-client",
         "batch", "seed", "scenario", "signal"],
)
def test_bad_input_is_rejected(kwargs, exc, match):
    args = dict(controllers=["lqi"], n_plants=2, backend="serial")
    args.update(kwargs)
    with pytest.raises(exc, match=match):
        rb.run(args.pop("controllers"), **args)


def test_plot_writes_a_png_that_grows_with_the_controllers(serial, tmp_path):
    import matplotlib.image

    one = plot_robustness(serial[serial["controller"] == "lqi"], tmp_path / "one.png")
    two = plot_robustness(serial, tmp_path / "two.png")
    assert one.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    h1, w1 = matplotlib.image.imread(one).shape[:2]
    h2, w2 = matplotlib.image.imread(two).shape[:2]
    assert h2 > h1 and w1 > 500 and w2 > 500


def test_study_quick_writes_consistent_outputs(tmp_path):
    assert main(["run", "robustness", "--quick", "--quiet", "--backend", "serial", "--out", str(tmp_path)]) == 0
    out = tmp_path / "robustness"
    plants = pd.read_csv(out / "robustness_plants.csv")
    summ = pd.read_csv(out / "robustness_summary.csv")
    assert (out / "robustness_summary.md").is_file() and (out / "robustness.png").is_file()
    assert set(plants["controller"]) == set(summ["controller"])
    for _, row in summ.iterrows():
        g = plants[plants["controller"] == row["controller"]]
        assert row["share_meets_spec"] == pytest.approx(g["meets_spec"].mean(), abs=1e-12)
        assert row["n_plants"] == len(g)
    manifest = json.loads((out / "manifest.json").read_text())
    params = manifest["parameters"]
    assert params["n_plants"] == len(plants) // len(summ)
    assert params["ranges"]["volume"] == list(DEFAULT_RANGES["volume"])
    assert {"robustness_plants.csv", "robustness_summary.csv", "robustness.png"} <= set(manifest["files"])
    # the same run through the API gives the same numbers
    api = rb.run(list(summ["controller"]), n_plants=params["n_plants"], seed=0, backend="serial")
    np.testing.assert_allclose(plants["sse_psi"], api["sse_psi"], rtol=1e-9)


def test_study_rejects_a_bad_plant_count(tmp_path, capsys):
    try:
        code = main(["run", "robustness", "--n-plants", "0", "--out", str(tmp_path)])
    except SystemExit as exc:
        code = exc.code
    assert code != 0 and "positive integer" in capsys.readouterr().err


def test_valves_past_the_sensor_range_warn_once_with_the_count():
    """Perturbed valve gains that reach past the sensor's range: one warning naming the count, not one per chunk;
    the count is what reach_kpa says of the sampled heads."""
    import warnings

    from mimo_cmp.sim.checks import SensorRangeWarning, reach_kpa

    nominal = Plant.default()
    heads = [p.head for p in sample_plants(16, seed=4, nominal=nominal)]
    expected = sum(float(np.max(reach_kpa(h, nominal.actuator))) > nominal.sensor.p_max for h in heads)
    # the default head holds 99.94-99.98 kPa at full command against a 100 kPa range: most perturbed heads pass it
    assert 0 < expected < 16
    with warnings.catch_warnings(record=True) as got:
        warnings.simplefilter("always")
        df = rb.run(["pi_paper_t2"], n_plants=16, seed=4, batch_size=4, backend="serial")
    ranged = [w for w in got if issubclass(w.category, SensorRangeWarning)]
    assert len(ranged) == 1 and f"{expected} of 16 perturbed heads" in str(ranged[0].message)
    assert df.attrs["sensor_range"]["n_heads_reaching_past_range"] == expected
