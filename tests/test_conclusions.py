"""The headline-conclusion predicates: known answers on small synthetic comparison tables."""

import math

import numpy as np
import pandas as pd
import pytest

from mimo_cmp.evaluation import conclusions as C
from mimo_cmp.evaluation.runs import COLUMNS

STEPS = {"single_c1_1psi": "single", "uniform_2psi": "uniform", "profile_wall_limit": "profile"}
EVENTS = {"dist_supply_drop": "disturbance", "dist_leak_c1": "disturbance", "dist_pad_load": "disturbance",
          "fault_valve_stick_c1": "fault"}
CTRLS = ["pi_paper_t2", "pi_paper_t3", "pi_tuned", "lqi", "mpc_osqp", "nmpc"]


def _table(overrides=None):
    """A comparison table where every default headline holds; ``overrides[(ctrl, scen, col)] = value``."""
    rows = []
    for c in CTRLS:
        for s, g in {**STEPS, **EVENTS}.items():
            step = s in STEPS
            r = {k: math.nan for k in COLUMNS}
            r.update(controller=c, scenario=s, group=g, primary_metric="response_time_s" if step else "event_iae_psi_s",
                     n_fallback=0, n_not_ok=0, n_seeds=1, note="", dp_excess_peak_psi=0.0, sse_psi=0.001,
                     sse_true_psi=0.01)
            if step:
                r.update(response_time_s={"nmpc": 0.2, "mpc_osqp": 0.5, "lqi": 0.8}.get(c, 0.7), t_opt_s=0.15,
                         overshoot_pct=40.0 if c == "pi_paper_t2" else 10.0,
                         coupling_peak_psi=0.005 if c == "pi_paper_t2" else 0.01)
                r["ratio_to_t_opt"] = r["response_time_s"] / r["t_opt_s"]
                if s == "uniform_2psi" and c == "mpc_osqp":
                    r["response_time_s"] = 0.9  # behind the paper's PI there
                if g == "profile" and c in ("pi_paper_t2", "pi_tuned"):
                    r["dp_excess_peak_psi"] = 0.2
            else:
                best = {"dist_supply_drop": "pi_paper_t2", "fault_valve_stick_c1": "pi_paper_t2"}.get(s, "lqi")
                worst = s == "dist_supply_drop" and c == "nmpc"
                r["event_iae_psi_s"] = 0.05 if c == best else (0.5 if worst else (0.08 if c == "nmpc" else 0.1))
                r["event_recovery_s"] = math.inf if c in ("pi_paper_t3", "pi_tuned") else 1.5
            rows.append(r)
    df = pd.DataFrame(rows)[COLUMNS]
    for (c, s, col), v in (overrides or {}).items():
        df.loc[(df.controller == c) & (df.scenario == s), col] = v
    return df


ROBUST = pd.DataFrame({"controller": ["pi_paper_t2"], "n_plants": [200], "share_meets_spec": [1.0]})


def _verdicts(df, robustness=ROBUST):
    out = C.evaluate(C.Tables(df, robustness))
    return dict(zip(out["key"], out["holds"])), dict(zip(out["key"], out["evidence"]))


def test_every_headline_holds_on_the_table_built_for_it():
    holds, ev = _verdicts(_table())
    assert all(v is True for k, v in holds.items() if k != "sse_spec_true"), {k: ev[k] for k, v in holds.items()
                                                                            if v is not True}
    assert holds["sse_spec_true"] is True
    assert "nmpc wins 3/3 steps" in ev["nmpc_wins_every_step"]


@pytest.mark.parametrize("override, key, phrase", [
    ({("lqi", "single_c1_1psi", "response_time_s"): 0.1}, "nmpc_wins_every_step", "single_c1_1psi (lqi)"),
    ({("mpc_osqp", "profile_wall_limit", "dp_excess_peak_psi"): 0.01}, "mpcs_keep_walls", "mpc_osqp 0.01 psi"),
    ({("pi_paper_t2", "uniform_2psi", "overshoot_pct"): 12.0}, "paper_pi_overshoots", "12-12 %"),
    ({("nmpc", "dist_leak_c1", "event_iae_psi_s"): 0.01}, "lqi_best_rejector", "dist_leak_c1: winner nmpc"),
    ({("pi_tuned", "fault_valve_stick_c1", "event_recovery_s"): 2.0}, "stick_winds_up_separation_pis",
     "pi_tuned 2 s"),
    ({("lqi", "single_c1_1psi", "coupling_peak_psi"): 0.001}, "paper_pi_lowest_coupling", "lowest lqi 0.001"),
    ({("svd", "uniform_2psi", "sse_true_psi"): 0.03}, "sse_spec_true", None),
    ({("nmpc", "uniform_2psi", "sse_true_psi"): 0.03}, "sse_spec_true", "worst: nmpc 0.03"),
], ids=["other-wins-a-step", "mpc-wall-excess", "small-overshoot", "lqi-beaten", "tuned-recovers",
        "lower-coupling", "unknown-row-ignored", "true-sse-above-spec"])
def test_a_changed_number_flips_exactly_its_conclusion(override, key, phrase):
    holds, ev = _verdicts(_table(override))
    if phrase is None:  # an override of a row that does not exist changes nothing
        assert holds[key] is True
        return
    assert holds[key] is False, ev[key]
    assert phrase in ev[key], ev[key]
    assert sum(v is False for v in holds.values()) == 1, {k: ev[k] for k, v in holds.items() if v is False}


def test_extra_rows_do_not_break_the_predicates():
    """A supervised row added later: predicates about named controllers are unchanged; 'wins' ones say who won."""
    df = _table()
    extra = df[df.controller == "pi_paper_t2"].copy()
    extra["controller"] = "supervised_pi_paper_t2"
    extra["event_iae_psi_s"] = extra["event_iae_psi_s"] * 2.0  # never wins
    holds, _ = _verdicts(pd.concat([df, extra], ignore_index=True))
    assert all(v is True for v in holds.values())
    # an added controller that wins a step makes "the NMPC wins every step" false, and says so
    faster = extra.copy()
    faster["controller"] = "rti_nmpc"
    faster.loc[faster.scenario == "uniform_2psi", "response_time_s"] = 0.1
    holds, ev = _verdicts(pd.concat([df, faster], ignore_index=True))
    assert holds["nmpc_wins_every_step"] is False and "uniform_2psi (rti_nmpc)" in ev["nmpc_wins_every_step"]


def test_missing_controllers_and_tables_give_none_not_errors():
    df = _table()
    holds, ev = _verdicts(df[df.controller != "nmpc"], robustness=None)
    assert holds["nmpc_wins_every_step"] is None and "nmpc" in ev["nmpc_wins_every_step"]
    assert holds["paper_pi_robust"] is None and "Monte Carlo" in ev["paper_pi_robust"]
    holds, ev = _verdicts(df.drop(columns="sse_true_psi"))
    assert holds["sse_spec_true"] is None and "sse_true_psi" in ev["sse_spec_true"]


def test_compare_heads_marks_what_holds_everywhere(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    for d, df in ((a, _table()), (b, _table({("lqi", "dist_pad_load", "event_iae_psi_s"): 1.0}))):
        d.mkdir()
        df.to_csv(d / "comparison.csv", index=False)
        ROBUST.to_csv(d / "robustness_summary.csv", index=False)
    out = C.compare_heads({"default": a, "variant": b})
    assert list(out["key"]) == [c.key for c in C.CONCLUSIONS]  # in the order of CONCLUSIONS
    row = out.set_index("key").loc["lqi_best_rejector"]
    assert row["default: holds"] is True and row["variant: holds"] is False and not row["holds_on_every_head"]
    assert out.set_index("key").loc["nmpc_best_mean_rank", "holds_on_every_head"]
    md = C.markdown(out, ["default", "variant"])
    assert "| LQI is the best disturbance rejector" in md and "**does not hold**" in md
    with pytest.raises(FileNotFoundError, match="comparison.csv"):
        C.Tables.from_dir(tmp_path / "nowhere")


def test_ranks_are_recomputed_from_the_primary_metric():
    df = _table()
    df["rank"] = 99.0  # stale ranks in the file are not trusted
    t = C.Tables(df)
    assert t.winners("uniform_2psi") == ["nmpc"]
    assert np.nanmax(t.comparison["rank"]) < 99
