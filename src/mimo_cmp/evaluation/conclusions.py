"""Which headline conclusions of the comparison hold on which head: predicates over the comparison's tables.

``docs/results.md`` draws its headline conclusions from one comparison run on the default head
(``mimo-cmp run comparison``). Where the paper is silent the default head is one guess among
several that meet every calibration target (``docs/variants.md``), so each conclusion is written
here as a *predicate* over the tables a comparison run writes (``comparison.csv``, ``ranking.csv``,
``winners.csv``, ``robustness_summary.csv``): :data:`CONCLUSIONS` is the list, :func:`evaluate`
checks every one on one run and :func:`compare_heads` on several (the default head and each
variant), with the numbers behind each verdict.

Robust to the comparison growing (controllers and supervised rows added later): every predicate
reads the rows it names and ignores the others, except where the statement itself is about all
controllers (who wins a scenario: an added controller that wins makes "X wins" false, and the
evidence says who won); a predicate about a controller or scenario that is not in the run returns
``holds = None`` with the reason, never an error. Ranks are recomputed from the primary metric of
each scenario (:func:`mimo_cmp.evaluation.ranking.rank_table`) among the rows present, so a partial
run gives consistent verdicts.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mimo_cmp import paper
from mimo_cmp.evaluation.ranking import rank_table, ranking_summary

__all__ = ["Verdict", "Conclusion", "Tables", "CONCLUSIONS", "evaluate", "compare_heads", "markdown"]

STEP_GROUPS = ("single", "uniform", "profile")
MPCS = ("mpc_osqp", "mpc_daqp", "mpc_cvxpy", "mpc_casadi", "nmpc")
#: the integral-separation PI loops that the 1 s valve stick winds up for good (results.md)
STUCK_AFTER_STICK = ("pi_paper_t3", "pi_tuned")
RECOVER_AFTER_STICK = ("pi_paper_t2", "lqi", "mpc_osqp", "nmpc")


@dataclass(frozen=True)
class Verdict:
    """Whether a conclusion holds on one run (``None``: cannot be decided there), and the numbers behind it."""

    holds: bool | None
    evidence: str


@dataclass(frozen=True)
class Conclusion:
    """A headline conclusion: a key, the statement in words, and its check on a run's :class:`Tables`."""

    key: str
    statement: str
    check: Callable


@dataclass
class Tables:
    """The tables of one comparison run (``comparison`` required; the others optional).

    Attributes
    ----------
    comparison : pandas.DataFrame
        ``comparison.csv`` (one row per controller and scenario); ranks are recomputed.
    robustness : pandas.DataFrame or None
        ``robustness_summary.csv`` (the Monte Carlo), if the run had one.
    name : str
        What the run is (the head), for messages.
    """

    comparison: object
    robustness: object = None
    name: str = ""

    def __post_init__(self):
        df = self.comparison.copy().reset_index(drop=True)
        self.comparison = rank_table(df)

    @classmethod
    def from_dir(cls, path, name=""):
        """The tables of a ``mimo-cmp run comparison --out DIR`` run (``DIR`` or ``DIR/comparison``)."""
        import pandas as pd

        p = Path(path)
        if not (p / "comparison.csv").is_file() and (p / "comparison" / "comparison.csv").is_file():
            p = p / "comparison"
        if not (p / "comparison.csv").is_file():
            raise FileNotFoundError(f"no comparison.csv in {path} (or {path}/comparison): run "
                                    "`mimo-cmp run comparison --out DIR` first")
        rob = p / "robustness_summary.csv"
        return cls(pd.read_csv(p / "comparison.csv"), pd.read_csv(rob) if rob.is_file() else None,
                   name or str(path))

    # --- helpers the predicates share -------------------------------------------------------
    def rows(self, *, controller=None, scenario=None, group=None):
        df = self.comparison
        if controller is not None:
            df = df[df["controller"].isin([controller] if isinstance(controller, str) else list(controller))]
        if scenario is not None:
            df = df[df["scenario"].isin([scenario] if isinstance(scenario, str) else list(scenario))]
        if group is not None:
            df = df[df["group"].isin([group] if isinstance(group, str) else list(group))]
        return df

    def steps(self):
        """Scenarios ranked on the response time (the step scenarios)."""
        df = self.comparison
        return list(dict.fromkeys(df.loc[df["primary_metric"] == "response_time_s", "scenario"]))

    def winners(self, scenario):
        sub = self.rows(scenario=scenario)
        return sorted(sub.loc[sub["rank"] == 1, "controller"])

    def value(self, controller, scenario, column):
        sub = self.rows(controller=controller, scenario=scenario)
        return float(sub[column].iloc[0]) if len(sub) else math.nan

    def has(self, *controllers):
        present = set(self.comparison["controller"])
        return [c for c in controllers if c not in present]


def _missing(t, *controllers):
    gone = t.has(*controllers)
    return Verdict(None, f"not in this comparison: {', '.join(gone)}") if gone else None


def _fmt(x, d=3):
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "nan"
    return "inf" if math.isinf(x) else f"{x:.{d}g}"


# ------------------------------------------------------------------------------------- predicates
def _nmpc_best_mean_rank(t):
    if (m := _missing(t, "nmpc")) is not None:
        return m
    summ = ranking_summary(t.comparison)
    full = summ[~summ["position"].isna()]
    top = full.iloc[0]
    nm = summ[summ["controller"] == "nmpc"].iloc[0]
    second = full[full["controller"] != "nmpc"].iloc[0]
    return Verdict(bool(top["controller"] == "nmpc"),
                   f"nmpc mean rank {_fmt(nm['mean_rank'])} ({int(nm['n_wins'])} wins); best other "
                   f"{second['controller']} {_fmt(second['mean_rank'])}")


def _nmpc_wins_steps(t):
    if (m := _missing(t, "nmpc")) is not None:
        return m
    steps = t.steps()
    won = [s for s in steps if "nmpc" in t.winners(s)]
    lost = [f"{s} ({', '.join(t.winners(s))})" for s in steps if s not in won]
    return Verdict(len(won) == len(steps), f"nmpc wins {len(won)}/{len(steps)} steps"
                   + (f"; not: {'; '.join(lost)}" if lost else ""))


def _nmpc_near_bound(t):
    if (m := _missing(t, "nmpc")) is not None:
        return m
    r = t.rows(controller="nmpc", scenario=t.steps())["ratio_to_t_opt"].to_numpy(dtype=float)
    r = r[~np.isnan(r)]
    if not r.size:
        return Verdict(None, "no time-optimal bounds in this run")
    return Verdict(bool(np.max(r) <= 2.0), f"nmpc at {_fmt(np.min(r))}-{_fmt(np.max(r))}x the time-optimal bound")


def _linear_mpc_fades(t):
    if (m := _missing(t, "mpc_osqp", "pi_paper_t2")) is not None:
        return m
    sc = "uniform_2psi"
    if not len(t.rows(scenario=sc)):
        return Verdict(None, f"no scenario {sc}")
    a, b = t.value("mpc_osqp", sc, "rank"), t.value("pi_paper_t2", sc, "rank")
    return Verdict(bool(a > b), f"at uniform 2 psi: mpc_osqp rank {_fmt(a)} "
                   f"({_fmt(t.value('mpc_osqp', sc, 'response_time_s'))} s), pi_paper_t2 rank {_fmt(b)} "
                   f"({_fmt(t.value('pi_paper_t2', sc, 'response_time_s'))} s)")


def _paper_pi_overshoots(t):
    if (m := _missing(t, "pi_paper_t2")) is not None:
        return m
    ov = t.rows(controller="pi_paper_t2", group="uniform")["overshoot_pct"].to_numpy(dtype=float)
    if not ov.size:
        return Verdict(None, "no all-zone (uniform) steps")
    return Verdict(bool(np.min(ov) >= 30.0), f"pi_paper_t2 overshoots {_fmt(np.min(ov))}-{_fmt(np.max(ov))} % "
                   "on the all-zone steps")


def _paper_pi_mid_field(t):
    if (m := _missing(t, "pi_paper_t2")) is not None:
        return m
    sub = t.rows(controller="pi_paper_t2", scenario=t.steps())
    rk, ratio = sub["rank"].to_numpy(dtype=float), sub["ratio_to_t_opt"].to_numpy(dtype=float)
    return Verdict(bool(np.all(rk > 1)), f"pi_paper_t2 ranks {_fmt(np.nanmin(rk))}-{_fmt(np.nanmax(rk))} on the "
                   f"steps, {_fmt(np.nanmin(ratio))}-{_fmt(np.nanmax(ratio))}x the bound")


def _mpcs_keep_walls(t):
    present = [c for c in MPCS if c not in t.has(*MPCS)]
    if not present:
        return Verdict(None, "no MPC in this comparison")
    sub = t.rows(controller=present, group="profile")
    if not len(sub):
        return Verdict(None, "no profile steps")
    worst = sub.groupby("controller")["dp_excess_peak_psi"].max()
    bad = worst[worst > 0]
    return Verdict(bool(len(bad) == 0), "wall excess on the profile steps: "
                   + ", ".join(f"{c} {_fmt(v)} psi" for c, v in worst.items()))


def _paper_pi_exceeds_walls(t):
    if (m := _missing(t, "pi_paper_t2")) is not None:
        return m
    v = t.rows(controller="pi_paper_t2", group="profile")["dp_excess_peak_psi"].to_numpy(dtype=float)
    if not v.size:
        return Verdict(None, "no profile steps")
    return Verdict(bool(np.all(v > 0)), f"pi_paper_t2 wall excess {', '.join(_fmt(x) for x in v)} psi on the profiles")


def _nmpc_never_exceeds(t):
    if (m := _missing(t, "nmpc")) is not None:
        return m
    sub = t.rows(controller="nmpc")
    v = sub.loc[sub["group"] != "fault", "dp_excess_peak_psi"].to_numpy(dtype=float)
    return Verdict(bool(np.nanmax(v) == 0), f"nmpc largest wall excess outside faults {_fmt(np.nanmax(v))} psi")


def _lqi_rejects(t):
    if (m := _missing(t, "lqi")) is not None:
        return m
    scen = [s for s in ("dist_leak_c1", "dist_pad_load") if len(t.rows(scenario=s))]
    if not scen:
        return Verdict(None, "no leak or pad-load scenario")
    parts = []
    for s in scen:
        w = t.winners(s)
        parts.append(f"{s}: winner {', '.join(w)} (lqi {_fmt(t.value('lqi', s, 'event_iae_psi_s'))} psi s)")
    return Verdict(all("lqi" in t.winners(s) for s in scen), "; ".join(parts))


def _nmpc_poor_on_supply(t):
    if (m := _missing(t, "nmpc")) is not None:
        return m
    s = "dist_supply_drop"
    sub = t.rows(scenario=s)
    if not len(sub):
        return Verdict(None, f"no scenario {s}")
    rk, n = t.value("nmpc", s, "rank"), int((~sub["rank"].isna()).sum())
    best = float(sub["event_iae_psi_s"].min())
    return Verdict(bool(rk >= n - 1), f"nmpc rank {_fmt(rk)} of {n} on the supply drop "
                   f"({_fmt(t.value('nmpc', s, 'event_iae_psi_s') / best)}x the winner's event IAE)")


def _paper_pi_wins_supply_and_stick(t):
    if (m := _missing(t, "pi_paper_t2")) is not None:
        return m
    scen = [s for s in ("dist_supply_drop", "fault_valve_stick_c1") if len(t.rows(scenario=s))]
    if not scen:
        return Verdict(None, "no supply-drop or valve-stick scenario")
    return Verdict(all("pi_paper_t2" in t.winners(s) for s in scen),
                   "; ".join(f"{s}: winner {', '.join(t.winners(s))}" for s in scen))


def _paper_pi_robust(t):
    if t.robustness is None:
        return Verdict(None, "no Monte Carlo in this run")
    r = t.robustness[t.robustness["controller"] == "pi_paper_t2"]
    if not len(r):
        return Verdict(None, "pi_paper_t2 not in the Monte Carlo")
    share = float(r["share_meets_spec"].iloc[0])
    return Verdict(bool(share == 1.0), f"pi_paper_t2 meets the spec on {share:.0%} of "
                   f"{int(r['n_plants'].iloc[0])} perturbed plants")


def _stick_recovery(t):
    s = "fault_valve_stick_c1"
    if not len(t.rows(scenario=s)):
        return Verdict(None, f"no scenario {s}")
    stuck = [c for c in STUCK_AFTER_STICK if c not in t.has(*STUCK_AFTER_STICK)]
    back = [c for c in RECOVER_AFTER_STICK if c not in t.has(*RECOVER_AFTER_STICK)]
    rec = {c: t.value(c, s, "event_recovery_s") for c in stuck + back}
    ok = all(math.isinf(rec[c]) for c in stuck) and all(math.isfinite(rec[c]) for c in back)
    return Verdict(bool(ok), "recovery after the stick: " + ", ".join(f"{c} {_fmt(v)} s" for c, v in rec.items()))


def _paper_pi_lowest_coupling(t):
    if (m := _missing(t, "pi_paper_t2")) is not None:
        return m
    sub = t.rows(group="single")
    if not len(sub):
        return Verdict(None, "no single-chamber steps")
    parts, ok = [], True
    for s, g in sub.groupby("scenario", sort=True):
        best = g.loc[g["coupling_peak_psi"].idxmin()]
        mine = t.value("pi_paper_t2", s, "coupling_peak_psi")
        ok &= bool(mine <= float(best["coupling_peak_psi"]) + 1e-12)
        parts.append(f"{s}: pi_paper_t2 {_fmt(mine)} psi, lowest {best['controller']} "
                     f"{_fmt(float(best['coupling_peak_psi']))}")
    return Verdict(ok, "; ".join(parts))


def _spec(column, what):
    def check(t):
        if column not in t.comparison.columns:
            return Verdict(None, f"this comparison has no {column} column")
        sub = t.rows(scenario=t.steps())
        worst = sub.groupby("controller", sort=False)[column].max()
        miss = worst[~(worst < paper.SSE_SPEC_PSI)]
        meet = worst[worst < paper.SSE_SPEC_PSI]
        return Verdict(bool(len(miss) == 0),
                       f"{len(meet)}/{len(worst)} controllers below {paper.SSE_SPEC_PSI:g} psi ({what}) on every step"
                       + (f"; worst: {', '.join(f'{c} {_fmt(v)}' for c, v in miss.sort_values().items())}"
                          if len(miss) else f" (largest {_fmt(float(worst.max()))} psi)"))

    return check


CONCLUSIONS = (
    Conclusion("nmpc_best_mean_rank", "The nonlinear MPC has the best mean rank.", _nmpc_best_mean_rank),
    Conclusion("nmpc_wins_every_step", "The NMPC wins every step scenario (response time).", _nmpc_wins_steps),
    Conclusion("nmpc_within_2x_bound", "The NMPC comes within 2x of the time-optimal bound on every step.",
               _nmpc_near_bound),
    Conclusion("linear_mpc_fades_at_2psi", "The linear MPC's lead fades at the pressure it was not linearised at: "
               "at uniform 2 psi it ranks behind the paper's PI.", _linear_mpc_fades),
    Conclusion("paper_pi_mid_field", "The paper's PI (Table 2) wins no step and stays several times slower "
               "than the bound.", _paper_pi_mid_field),
    Conclusion("paper_pi_overshoots", "The paper's PI overshoots by 30 % or more on every all-zone step.",
               _paper_pi_overshoots),
    Conclusion("mpcs_keep_walls", "Every MPC keeps the walls within their allowance on the profile steps.",
               _mpcs_keep_walls),
    Conclusion("paper_pi_exceeds_walls", "The paper's PI exceeds the wall allowance on the profile steps.",
               _paper_pi_exceeds_walls),
    Conclusion("nmpc_never_exceeds_walls", "The NMPC never exceeds a wall allowance outside the faults.",
               _nmpc_never_exceeds),
    Conclusion("lqi_best_rejector", "LQI is the best disturbance rejector (wins the leak and the pad load).",
               _lqi_rejects),
    Conclusion("nmpc_poor_on_supply_drop", "The NMPC is among the worst on the supply drop.", _nmpc_poor_on_supply),
    Conclusion("paper_pi_wins_supply_and_stick", "The paper's PI wins the supply drop and the sticking valve.",
               _paper_pi_wins_supply_and_stick),
    Conclusion("paper_pi_robust", "The paper's PI meets the paper's spec on every Monte Carlo plant.",
               _paper_pi_robust),
    Conclusion("stick_winds_up_separation_pis", "After the valve stick the Table 3 PI and the tuned PI never "
               "recover; the Table 2 PI, LQI and the MPCs do.", _stick_recovery),
    Conclusion("paper_pi_lowest_coupling", "The paper's PI keeps the lowest coupling on the single-chamber steps.",
               _paper_pi_lowest_coupling),
    Conclusion("sse_spec_reading", "Every controller meets the paper's 0.02 psi steady-state spec on its reading.",
               _spec("sse_psi", "reading")),
    Conclusion("sse_spec_true", "Every controller meets the 0.02 psi spec on the true pressure.",
               _spec("sse_true_psi", "true pressure")),
)


def evaluate(tables: Tables, conclusions=CONCLUSIONS):
    """Every conclusion on one run.

    Returns
    -------
    pandas.DataFrame
        ``key, statement, holds`` (True, False or None), ``evidence``.
    """
    import pandas as pd

    rows = []
    for c in conclusions:
        try:
            v = c.check(tables)
        except Exception as exc:  # a predicate that cannot read this run says so, it does not stop the others
            v = Verdict(None, f"could not be evaluated: {type(exc).__name__}: {exc}")
        rows.append({"key": c.key, "statement": c.statement, "holds": _as_verdict(v.holds), "evidence": v.evidence})
    out = pd.DataFrame(rows)
    out["holds"] = pd.Series([r["holds"] for r in rows], dtype=object)  # True, False or None, as Python objects
    return out


def compare_heads(runs: dict, conclusions=CONCLUSIONS):
    """Every conclusion on several runs (e.g. the default head and each variant).

    Parameters
    ----------
    runs : dict of name -> Tables or path of a comparison run

    Returns
    -------
    pandas.DataFrame
        ``key, statement``, then per run ``<name>: holds`` and ``<name>: evidence``, and
        ``holds_on_every_head`` (True only if it holds on every run).
    """
    import pandas as pd

    out = pd.DataFrame({"key": [c.key for c in conclusions], "statement": [c.statement for c in conclusions]})
    for name, t in runs.items():
        t = t if isinstance(t, Tables) else Tables.from_dir(t, name=name)
        df = evaluate(t, conclusions).set_index("key")
        out[f"{name}: holds"] = pd.Series([_as_verdict(df.loc[k, "holds"]) for k in out["key"]], dtype=object)
        out[f"{name}: evidence"] = [df.loc[k, "evidence"] for k in out["key"]]
    hold_cols = [f"{n}: holds" for n in runs]
    out["holds_on_every_head"] = out[hold_cols].apply(lambda r: all(_as_verdict(v) is True for v in r), axis=1)
    return out


def _as_verdict(v):
    """True, False or None from whatever a merged table holds (NaN where a run lacked the conclusion)."""
    if isinstance(v, (bool, np.bool_)):
        return bool(v)
    return None


def _mark(v):
    return {True: "holds", False: "**does not hold**", None: "n/a"}[_as_verdict(v)]


def markdown(table, names) -> str:
    """The :func:`compare_heads` table as Markdown: one section per conclusion, one line per head."""
    lines = ["| conclusion | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]
    for r in table.itertuples(index=False):
        d = r._asdict()
        cells = [_mark(table.loc[table["key"] == d["key"], f"{n}: holds"].iloc[0]) for n in names]
        lines.append(f"| {d['statement']} | " + " | ".join(cells) + " |")
    lines.append("")
    for _, r in table.iterrows():
        lines.append(f"**{r['statement']}** (`{r['key']}`)")
        lines.append("")
        for n in names:
            lines.append(f"* {n}: {_mark(r[f'{n}: holds'])}: {r[f'{n}: evidence']}")
        lines.append("")
    return "\n".join(lines)
