"""The controller comparison study (mimo_cmp.studies.comparison): coverage, notes, ranking, bound, reproducibility."""

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from mimo_cmp import scenarios as S
from mimo_cmp.cli import main
from mimo_cmp.evaluation import bounds as B
from mimo_cmp.evaluation import ranking as R
from mimo_cmp.evaluation import runs as RUNS
from mimo_cmp.evaluation import table as T
from mimo_cmp.plants.params import Plant
from mimo_cmp.registry import REGISTRY, design_head
from mimo_cmp.units import kpa_to_psi

CHEAP = ["pi_paper_t2", "lqi"]
METRICS = RUNS.COLUMNS[5:21]


@pytest.fixture(scope="module")
def quick():
    entries = S.suite(quick=True)
    table, timing, traces, _ = T.compare(CHEAP, entries, budget={"lqi": ("dist_leak_c1", "single_c1_1psi")},
                                         bounds={})
    return entries, table, timing, traces


def test_table_covers_every_controller_and_scenario_with_notes(quick):
    entries, table, timing, _ = quick
    assert list(table.columns) == RUNS.COLUMNS
    assert len(table) == len(CHEAP) * len(entries)
    assert set(zip(table.controller, table.scenario)) == {(c, e.name) for c in CHEAP for e in entries}
    for row in table.itertuples(index=False):
        missing = [c for c in METRICS if math.isnan(getattr(row, c))]
        if missing:  # a cell that cannot be computed is explained, never silently missing
            assert row.note, (row.controller, row.scenario, missing)
    # the budget: lqi ran only two scenarios, the others say why
    skipped = table[(table.controller == "lqi") & ~table.scenario.isin(["dist_leak_c1", "single_c1_1psi"])]
    assert len(skipped) == len(entries) - 2
    assert skipped["note"].str.contains("budget").all() and skipped["iae_psi_s"].isna().all()
    # wall-clock times are not in the main table
    assert not any("us" in c or "time_per" in c for c in table.columns)
    assert {"step_median_us", "step_p99_us"} <= set(timing.columns)


def test_metrics_are_physical(quick):
    entries, table, _, traces = quick
    ran = table[~table["iae_psi_s"].isna()]
    assert (ran["iae_psi_s"] > 0).all() and (ran["effort_v"] > 0).all()
    assert (ran["dp_excess_peak_psi"] >= 0).all() and (ran["p_excess_peak_psi"] >= 0).all()
    steps = ran[ran.scenario.isin([e.name for e in entries if e.is_step])]
    assert np.isfinite(steps["response_time_s"]).all() and (steps["response_time_s"] > 0).all()
    assert (steps["sse_psi"] < 0.02).all()  # the paper's accuracy spec, every controller with integral action
    ev = ran[ran.scenario.isin([e.name for e in entries if e.t_event is not None])]
    assert (ev["event_peak_dev_psi"] > 0).all() and ev["response_time_s"].isna().all()
    # a 0 kPa reading for 0.3 s drives a feedback loop to open the valve: the true pressure rises by > 0.5 psi
    drop = ran[ran.scenario == "fault_sensor_dropout_c3"]
    assert (drop["event_peak_dev_psi"] > 0.5).all()
    # traces: true pressures, (n, 4) kPa, starting where the loop holds the scenario's p0 (its sensor reads p0:
    # the true pressure is off by the run's sensor error, within the accuracy class)
    e = entries[0]
    sen = Plant.default().sensor
    assert traces[("pi_paper_t2", e.name)].shape == (e.scenario.n_steps, 4)
    assert np.allclose(traces[("pi_paper_t2", e.name)][0], e.scenario.p0, rtol=1.01 * sen.span_max,
                       atol=1.01 * sen.offset_max)


def test_ranking_is_consistent_with_the_table(quick):
    _, table, _, _ = quick
    for scen, sub in table.groupby("scenario"):
        col = sub["primary_metric"].iloc[0]
        ran = sub[~sub[col].isna()]
        assert (sub[sub[col].isna()]["rank"].isna()).all()
        best = ran[col].min()
        assert set(ran.loc[ran["rank"] == 1, "controller"]) == set(ran.loc[ran[col] == best, "controller"])
        for a in ran.itertuples():
            for b in ran.itertuples():
                if getattr(a, col) < getattr(b, col):
                    assert a.rank < b.rank
    summ = R.ranking_summary(table)
    for r in summ.itertuples():
        sub = table[(table.controller == r.controller) & ~table["rank"].isna()]
        assert r.n_ranked == len(sub) and r.n_wins == int((sub["rank"] == 1).sum())
        assert r.mean_rank == pytest.approx(sub["rank"].mean())
    full = summ[summ["n_ranked"] == table["scenario"].nunique()]
    assert list(full["mean_rank"]) == sorted(full["mean_rank"])
    assert list(full["position"]) == list(range(1, len(full) + 1))
    # a controller ranked on fewer scenarios comes after the others, without a position
    lqi = summ[summ.controller == "lqi"].iloc[0]
    assert lqi["note"].startswith("ranked on 2 of") and math.isnan(lqi["position"])
    assert summ.index[summ.controller == "lqi"][0] > full.index.max()
    w = R.winners(table)
    for r in w.itertuples():
        sub = table[(table.scenario == r.scenario) & (table["rank"] == 1)]
        assert r.winner == ", ".join(sorted(sub.controller))


def test_inf_response_ranks_last_and_nan_is_not_ranked():
    df = pd.DataFrame({"scenario": ["s"] * 4, "primary_metric": ["response_time_s"] * 4,
                       "response_time_s": [0.5, math.inf, 0.5, math.nan], "controller": list("abcd")})
    R.rank_table(df)
    assert df["rank"].tolist()[:3] == [1, 3, 1] and math.isnan(df["rank"].iloc[3])


def test_a_controller_that_raises_gets_a_note(monkeypatch):
    def broken_design(plant, dt=0.01):
        raise RuntimeError("cannot design")

    class Exploding(type(REGISTRY["pi_paper_t2"](None))):
        def step(self, y, r):
            raise FloatingPointError("boom")

    monkeypatch.setitem(REGISTRY, "broken_design", broken_design)
    monkeypatch.setitem(REGISTRY, "broken_step", lambda plant, dt=0.01: Exploding())
    entries = S.suite(quick=True)[:2]
    table, _, _, _ = T.compare(["broken_design", "broken_step", "pi_paper_t2"], entries)
    assert table.loc[table.controller == "broken_design", "note"].str.contains("design raised RuntimeError").all()
    assert table.loc[table.controller == "broken_step", "note"].str.contains("simulation raised").all()
    assert table.loc[table.controller != "pi_paper_t2", "iae_psi_s"].isna().all()
    assert table.loc[table.controller == "pi_paper_t2", "iae_psi_s"].notna().all()  # the others still run


#: the time-optimal bounds of the default suite's step scenarios, shipped with the package (keyed by head, p0, r,
#: settings and package version). Regenerate: mimo-cmp run comparison --recompute-bounds, then copy
#: results/comparison/time_optimal_cache.json there (without the wall_s entries).
BOUNDS_REFERENCE = Path(B.__file__).parent.parent / "data" / B.SHIPPED_BOUNDS


def _reference_bounds(entries, tmp_path):
    cache = tmp_path / "cache.json"
    bounds = B.time_optimal_bounds(entries, Plant.default().head, cache_path=cache, n_jobs=1)
    stale = [k for k, v in bounds.items() if v["source"] != "shipped"]
    assert not stale, f"src/mimo_cmp/data/{B.SHIPPED_BOUNDS} is stale for {stale} (see BOUNDS_REFERENCE)"
    ref = json.loads(BOUNDS_REFERENCE.read_text())
    used = {k for k, v in ref.items() if v["scenario"] in bounds}
    assert set(json.loads(cache.read_text())) == used  # the study's cache records the bounds it used
    return bounds


def test_reference_bound_matches_a_fresh_solve(tmp_path):
    """The shipped file is what time_optimal_response gives now (the cheapest step: a few s of IPOPT)."""
    e = S.profile_step("profile_1.5_to_2121")
    ref = _reference_bounds([e], tmp_path)[e.name]
    fresh = B.time_optimal_bounds([e], Plant.default().head, n_jobs=1, use_shipped=False)[e.name]
    assert fresh["status"] == "optimal" and fresh["verified"] and not fresh["cached"] and fresh["source"] == "solved"
    assert fresh["t_opt_s"] == pytest.approx(ref["t_opt_s"], abs=1e-9)
    assert fresh["n_star"] == ref["n_star"]
    assert fresh["mass_bound_s"] == pytest.approx(ref["mass_bound_s"], rel=1e-9)


def test_shipped_bounds_are_used_only_for_their_own_inputs(monkeypatch):
    """Another head, the same step: solved, never the shipped number (the key carries the head)."""
    calls = []
    monkeypatch.setattr(B, "_bound_task", lambda head, p0, r: calls.append(head) or {
        "t_opt_s": 0.5, "status": "optimal", "verified": True, "n_star": 50, "mass_bound_s": 0.1, "wall_s": 0.0})
    e = S.profile_step("profile_1.5_to_2121")
    head = Plant.default().head
    assert B.time_optimal_bounds([e], head, n_jobs=1)[e.name]["source"] == "shipped" and not calls
    other = head.replace(volume=1.01 * np.asarray(head.volume))
    got = B.time_optimal_bounds([e], other, n_jobs=1)[e.name]
    assert got["source"] == "solved" and got["t_opt_s"] == 0.5 and len(calls) == 1
    got = B.time_optimal_bounds([e], head, n_jobs=1, recompute=True)[e.name]
    assert got["source"] == "solved" and len(calls) == 2


def test_time_optimal_bound_is_below_every_controller_on_every_step_scenario(tmp_path):
    """Acceptance: a bound that a controller beats is a wrong bound.

    Every registered controller on every step scenario of the default suite, true pressures,
    against the bounds of the reference file. The controllers whose steps cost milliseconds (cost
    class slow or very slow: the converged NMPC, cvxpy) run the first 1.2 s of each step only: a
    response time is the time after the last sample outside the band, so on a shorter run it can only
    be shorter (or infinite, still outside at 1.2 s, which is after every bound): beating the bound
    there is the only way to beat it on the whole run. That is 3.3x less of their time (it was 3 of
    this test's 3.3 minutes).
    """
    steps = [e for e in S.suite() if e.is_step]
    assert len(steps) == 10
    bounds = _reference_bounds(steps, tmp_path)
    for b in bounds.values():
        assert b["status"] == "optimal" and b["verified"] and 0 < b["t_opt_s"] < 1.0
        assert b["t_opt_s"] >= b["mass_bound_s"] - 1e-12  # above the rigorous (weak) mass bound
    short = 1.2
    assert max(b["t_opt_s"] for b in bounds.values()) < short
    controllers, failed = T.design_controllers(list(REGISTRY), design_head(Plant.default()))
    assert not failed
    slow = [n for n, c in controllers.items() if c.capabilities.cost in ("slow", "very_slow")]
    assert "nmpc" in slow and "mpc_cvxpy" in slow and "nmpc_rti" not in slow
    cut = [dataclasses.replace(e, scenario=dataclasses.replace(e.scenario, duration=short),
                               segment=(e.segment[0], min(e.segment[1], short))) for e in steps]
    fast_table = T.compare([n for n in REGISTRY if n not in slow], steps, bounds=bounds)[0]
    slow_table = T.compare(slow, cut, bounds=bounds)[0]
    table = pd.concat([fast_table, slow_table], ignore_index=True)
    ran = table[table["n_seeds"] > 0]
    assert len(ran) == len(REGISTRY) * len(steps)  # every controller on every step scenario
    assert ran["ratio_to_t_opt"].notna().all()
    slower = ran["response_time_true_s"] > ran["t_opt_s"]
    assert slower.all(), ran.loc[~slower, ["controller", "scenario", "response_time_true_s", "t_opt_s"]]
    assert (ran["ratio_to_t_opt"] > 1.0).all()


def test_bound_cache_is_keyed_by_the_inputs(tmp_path, monkeypatch):
    calls = []

    def fake_task(head, p0, r):  # stands in for the minutes of IPOPT: a number that depends on the inputs
        calls.append(np.asarray(r).copy())
        return {"t_opt_s": float(np.max(r)) / 100, "status": "optimal", "verified": True, "n_star": 1,
                "mass_bound_s": 0.0, "wall_s": 0.0}

    monkeypatch.setattr(B, "_bound_task", fake_task)
    entries = [S.profile_step("profile_1.5_to_2121"), S.uniform_step(1.0)]
    path = tmp_path / "cache.json"
    head = Plant.default().head
    first = B.time_optimal_bounds(entries, head, cache_path=path, n_jobs=1, use_shipped=False)
    assert len(calls) == 2 and not any(v["cached"] for v in first.values())
    again = B.time_optimal_bounds(entries + [S.uniform_step(2.0)], head, cache_path=path, n_jobs=1,
                                  use_shipped=False)
    assert len(calls) == 3  # only the new scenario was computed
    for e in entries:
        assert again[e.name]["cached"] and again[e.name]["t_opt_s"] == first[e.name]["t_opt_s"]
    other = B.time_optimal_bounds(entries, head.replace(volume=np.asarray(head.volume) * 1.1), cache_path=path,
                                  n_jobs=1, use_shipped=False)
    assert len(calls) == 5 and not any(v["cached"] for v in other.values())  # another head: recomputed
    B.time_optimal_bounds(entries, head, cache_path=path, n_jobs=1, recompute=True, use_shipped=False)
    assert len(calls) == 7


def test_two_runs_give_identical_main_tables(tmp_path):
    argv = ["run", "comparison", "--quick", "--quiet", "--no-bounds", "--no-robustness", "--controllers", *CHEAP]
    for k in (1, 2):
        assert main([*argv, "--out", str(tmp_path / str(k))]) == 0
    a, b = (tmp_path / k / "comparison" for k in ("1", "2"))
    for name in ("comparison.csv", "ranking.csv", "winners.csv"):
        assert (a / name).read_bytes() == (b / name).read_bytes(), name
    for name in ("responses.png", "heatmap.png", "timing.csv", "manifest.json"):
        assert (a / name).is_file()


def test_constrained_controllers_are_told_the_wall_allowance_they_are_judged_against():
    from mimo_cmp import metrics
    from mimo_cmp.registry import design_head, make
    from mimo_cmp.sim.simulator import simulate

    truth = Plant.default()
    single, wall = S.single_chamber_step(1, 1.0), S.profile_step("profile_wall_limit")
    # the schedule's allowance is the run's allowance
    res = simulate(truth, make("pi_paper_t2", truth), single.scenario)
    np.testing.assert_allclose(metrics.scenario_wall_allowance(single.scenario), metrics.wall_allowance(res))
    # (0, 3.5, 0, 0) -> (1, 3.5, 0, 0) psi: walls (1,2), (2,3) allow 3.5 + 2 x 0.02 psi, (3,4) the 0.5 psi limit
    np.testing.assert_allclose(kpa_to_psi(metrics.scenario_wall_allowance(single.scenario)), [3.54, 3.54, 0.5])
    dh = design_head(truth)
    mpc = make("mpc_daqp", dh)
    groups = T.told_limits("mpc_daqp", mpc, [single, wall], dh)
    assert len(groups) == 2
    by_entry = {g[1][0].name: g for g in groups}
    ctrl, _, note = by_entry[single.name]
    assert ctrl is not mpc and kpa_to_psi(ctrl.settings.dp_max) == pytest.approx(3.54) and "3.54 psi" in note
    ctrl, _, note = by_entry[wall.name]
    assert ctrl is mpc and note == ""  # (1.0, 1.4, 1.8, 1.8) psi respects 0.5 psi: the default limit
    pi = make("pi_paper_t2", dh)
    assert T.told_limits("pi_paper_t2", pi, [single, wall], dh) == [(pi, [single, wall], "")]


def test_a_told_controller_keeps_its_own_hyperparameters_and_equals_the_registrys_variant():
    """``told`` changes ``dp_max`` only: a non-default hyperparameter survives, and for a registry-built
    controller the variant steps bit for bit as ``make(name, design, dp_max=...)``."""
    from mimo_cmp.controllers.mpc.rti import RTINMPC
    from mimo_cmp.registry import design_head, make, rebuild
    from mimo_cmp.sim.simulator import simulate

    truth = Plant.default()
    dh = design_head(truth)
    single = S.single_chamber_step(1, 1.0)
    need = T.wall_limit_needed(make("mpc_daqp", dh), [single.scenario])
    assert need is not None
    short = dataclasses.replace(single.scenario, duration=0.3)
    for name in ("mpc_daqp", "pi_paper_t2+sup", "mpc_daqp+sup"):
        ctrl = make(name, dh)
        variant, note = T.told(name, ctrl, need, dh)
        assert variant is not ctrl and "wall limit" in note
        assert variant.hyperparameters()["dp_max"] == need and ctrl.hyperparameters()["dp_max"] != need
        reference = make(name, dh, dp_max=need)
        assert type(variant) is type(reference) and variant.name == reference.name == name
        a, b = simulate(truth, variant, short), simulate(truth, reference, short)
        assert np.array_equal(a.u, b.u), name
    # the wrapped MPC is told the limit too; the wrapped PI has none
    assert T.told("mpc_daqp+sup", make("mpc_daqp+sup", dh), need, dh)[0].controller.settings.dp_max == need
    # a hand-built real-time NMPC keeps its filter and horizon (the registry's variant would not)
    rti = RTINMPC(head=dh, horizon=12, kf_q_p=0.1).design()
    variant, _ = T.told("nmpc_rti", rti, need, dh)
    assert {**rti.hyperparameters(), "dp_max": need} == variant.hyperparameters()
    assert variant.settings.horizon == 12 and variant.kf_q_p == 0.1 and variant.model is not None
    # what make refuses, rebuild refuses
    with pytest.raises(TypeError, match="no hyperparameter overrides"):
        rebuild("pi_paper_t2", make("pi_paper_t2", dh), dh, dp_max=need)
    with pytest.raises(TypeError, match="supervised"):
        rebuild("pi_paper_t2+sup", make("pi_paper_t2", dh), dh, dp_max=need)
    with pytest.raises(KeyError, match="unknown controller"):
        rebuild("no_such_controller", rti, dh)


def test_only_the_mpc_family_takes_overrides():
    from mimo_cmp.registry import design_head, make

    dh = design_head(Plant.default())
    assert make("mpc_osqp", dh, dp_max=10.0).settings.dp_max == 10.0
    with pytest.raises(TypeError, match="no hyperparameter overrides"):
        make("pi_paper_t2", dh, dp_max=10.0)


def test_a_users_own_head_is_the_truth_with_params(tmp_path):
    import json

    base = Plant.default()
    own = base.replace(head=base.head.replace(volume=np.asarray(base.head.volume) * 1.5))
    toml = tmp_path / "my_head.toml"
    own.to_toml(toml)
    argv = ["run", "comparison", "--quick", "--quiet", "--no-bounds", "--no-robustness", "--no-supervised",
            "--controllers", "pi_paper_t2"]
    assert main([*argv, "--out", str(tmp_path / "default")]) == 0
    assert main([*argv, "--params", str(toml), "--out", str(tmp_path / "own")]) == 0
    a = pd.read_csv(tmp_path / "default" / "comparison" / "comparison.csv")
    b = pd.read_csv(tmp_path / "own" / "comparison" / "comparison.csv")
    # 50 % more gas to move: the steps are slower on the user's head on average (a PI with fixed gains may
    # settle one zone sooner on the slower head, where it overshoots less: measured ratios 1.09, 0.97, 1.02
    # on the quick suite's three steps), and the run is on the user's head, not the default one
    steps = a["response_time_s"].notna()
    slower = b.loc[steps, "response_time_s"].to_numpy() / a.loc[steps, "response_time_s"].to_numpy()
    assert np.mean(slower) > 1.0 and np.sum(slower > 1.0) > len(slower) / 2, slower
    assert not np.array_equal(a["iae_psi_s"].to_numpy(), b["iae_psi_s"].to_numpy())
    man = json.loads((tmp_path / "own" / "comparison" / "manifest.json").read_text())
    blob = json.dumps(man)
    assert str(toml) in blob


@pytest.mark.parametrize("flag", ["--n-plants", "--n-seeds"])
def test_study_rejects_counts_below_one(flag, tmp_path, capsys):
    try:
        code = main(["run", "comparison", flag, "0", "--out", str(tmp_path)])
    except SystemExit as exc:
        code = exc.code
    assert code != 0 and "positive integer" in capsys.readouterr().err
    assert not (tmp_path / "comparison").exists()


def test_supervised_all_lifts_the_budget_of_the_supervised_rows_only():
    """--supervised-all: every +sup row on every scenario, the bare rows keep their budget."""
    from mimo_cmp.studies.comparison import DEFAULT_BUDGET_GROUPS, default_budget

    entries = S.suite()
    names = T.with_supervised(["nmpc", "mpc_daqp", "pi_paper_t2"])
    budget = default_budget(names, entries)
    assert set(budget) == {"nmpc", "nmpc+sup", "mpc_daqp+sup"}  # the PIs run everything anyway
    assert budget["nmpc+sup"] == [] and all(S_ in [e.name for e in entries if e.group == "fault"]
                                            for S_ in budget["mpc_daqp+sup"])
    lifted = default_budget(names, entries, supervised_all=True)
    assert lifted == {"nmpc": budget["nmpc"]}
    assert [e.name for e in entries if e.group in DEFAULT_BUDGET_GROUPS["nmpc"]] == lifted["nmpc"]


def test_a_failed_background_monte_carlo_is_run_again_in_the_foreground(tmp_path, monkeypatch):
    """The Monte Carlo runs beside the controllers; if its worker pool dies there, it runs again alone (its numbers
    are seeded per plant): the tables are there, the manifest says what happened."""
    from mimo_cmp.studies import comparison as C

    real, calls = C._robustness_run, []

    def flaky(*a):
        calls.append(a)
        return ("robustness failed: TerminatedWorkerError: simulated", None, 0.0) if len(calls) == 1 else real(*a)

    monkeypatch.setattr(C, "_robustness_run", flaky)
    argv = ["run", "comparison", "--quick", "--quiet", "--no-bounds", "--no-realtime", "--no-supervised",
            "--controllers", "pi_paper_t2", "--robust-controllers", "pi_paper_t2", "--n-plants", "3",
            "--out", str(tmp_path)]
    assert main(argv) == 0
    out = tmp_path / "comparison"
    assert len(calls) == 2
    runs = pd.read_csv(out / "robustness_runs.csv")
    assert len(runs) == 3 and (runs["controller"] == "pi_paper_t2").all()
    params = json.loads((out / "manifest.json").read_text())["parameters"]
    assert "simulated" in params["robustness_background_failure"]
    assert params["robustness"]["n_plants"] == 3
