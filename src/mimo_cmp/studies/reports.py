"""Markdown reports of the studies (``results.md``): tables from the evaluation, put in words.

Presentation only: no simulation and no metric is computed here.
"""

from __future__ import annotations

from mimo_cmp.evaluation.ranking import pivot

__all__ = ["comparison_markdown"]


def _realtime_section(realtime, best, latency) -> list:
    """'Which controller should run on a real head at 10 ms', from the measured step times."""
    from mimo_cmp.reporting import markdown_table

    parts = ["## Which controller should run on a real head at 10 ms", ""]
    budget = float(realtime["budget_us"].iloc[0])
    if best is None:
        parts += [f"No controller's p99 step time is under the {budget:.0f} us budget on this machine.", ""]
    else:
        nxt = ("" if best["next_realtime"] is None else
               f"; the next real-time one is {best['next_realtime']} (mean rank {best['next_realtime_mean_rank']:.2f})")
        if best["best_overall_real_time"]:
            lead = f"It is also the best-ranked controller overall (mean rank {best['mean_rank']:.2f})"
        else:
            lead = (f"The best-ranked controller overall, {best['best_overall']} (mean rank "
                    f"{best['best_overall_mean_rank']:.2f}), is not real-time here: p99 "
                    f"{best['best_overall_p99_us']:.0f} us against the {budget:.0f} us budget")
        parts += [f"**{best['controller']}**: the best-ranked controller whose p99 step time is under half the "
                  f"sample time ({best['step_p99_us']:.0f} us against {budget:.0f} us, a margin of "
                  f"{best['margin']:.1f}x), position {best['position']} of the ranking (mean rank "
                  f"{best['mean_rank']:.2f}, {best['n_wins']} wins). {lead}{nxt}.", ""]
        parts += _by_speed(best, realtime)
    load = realtime["load_1min"].iloc[0]
    speed = ""
    if "reference_us" in realtime:
        speed = (f"; the reference workload, timed before each run, took {realtime['reference_us'].median():.0f} us "
                 f"(median; {realtime['reference_us'].min():.0f}-{realtime['reference_us'].max():.0f}): "
                 "`p99_over_reference` compares runs on other machines or loads, "
                 "`mimo_cmp.evaluation.realtime.reference_us`")
    runs = ""
    if "worst_scenario" in realtime:
        runs = (" of each controller built fresh, on up to "
                f"{int(realtime['n_scenarios'].max())} runs (`mimo_cmp.evaluation.realtime.TIMING_SCENARIOS`; the p99 "
                "is that of its worst run, `worst_scenario`; a controller over twice the budget is not run further)")
    parts += [f"Step times{runs} (machine dependent; 1-minute load average {load} while measured{speed}):", "",
              markdown_table(realtime, floatfmt="{:.4g}")]
    if latency is not None:
        parts += ["### One sample of computation delay", "",
                  "The same scenarios with the command applied one sample (10 ms) after it was computed "
                  "(`simulate(..., delay=1)`): ratio of the primary metric with the delay to without it. A row "
                  "ending in \"told the delay\" is the controller compensating it (its `delay` hyperparameter: the "
                  "real-time NMPC then predicts through the commands on their way), against its own delay-free "
                  "row.", "",
                  markdown_table(pivot(latency, "ratio"), floatfmt="{:.3g}")]
    return parts


def _by_speed(best, realtime) -> list:
    """The verdict on other machines (:func:`~mimo_cmp.evaluation.realtime.verdict_by_speed`), in words."""
    ranges = best.get("by_speed")
    if not ranges or "reference_us" not in realtime:
        return []
    here = float(realtime["reference_us"].median())
    spans = []
    for r in ranges:
        lo, hi = r["from_reference_us"], r["to_reference_us"]
        span = f"up to {hi:.0f} us" if lo == 0 else f"{lo:.0f}-{hi:.0f} us"
        mark = " (the verdict here)" if r["controller"] == best["controller"] else ""
        spans.append(f"{r['controller']} (position {r['position']}) {span} ({hi / here:.2g}x this one's){mark}")
    return ["On other machines, by the time they take for the reference workload (this one: "
            f"{here:.0f} us), if every step time scales with it "
            "(`real_time_up_to_reference_us` below; an assumption, `mimo_cmp.evaluation.realtime.verdict_by_speed`), "
            "the verdict would be: " + "; ".join(spans) + "; on a slower machine no ranked controller is real-time.",
            ""]


def comparison_markdown(ctx, table, summary, win, bounds_df=None, robust=None, *, realtime=None, best=None,
                        latency=None) -> str:
    """The Markdown report of a run (copied to ``docs/results.md`` from the default run)."""
    from mimo_cmp import __version__
    from mimo_cmp.reporting import git_commit, markdown_table

    steps = table.loc[~table["ratio_to_t_opt"].isna(), "scenario"].unique().tolist()
    parts = [
        "# Controller comparison: results",
        "",
        f"Generated by `{' '.join(ctx.argv)}` (mimo_cmp {__version__}, commit {git_commit()}, seed {ctx.seed}, "
        f"{'quick' if ctx.quick else 'default'} mode). Scenario and metric definitions: "
        "[scenarios.md](scenarios.md). Full table: `comparison.csv` (one row per controller and scenario, with "
        "notes); compute times: `timing.csv` (not reproducible, not below).",
        "",
        "## Ranking",
        "",
        "Mean rank over the scenarios each controller ran, on the primary metric (response time on steps, IAE on "
        "the recipe, IAE of the event's effect on disturbances and faults); lower is better.",
        "",
        markdown_table(summary),
        "## Per-scenario winners",
        "",
        markdown_table(win),
        "## Primary metric (controllers x scenarios)",
        "",
        "Response time (s) on step scenarios, IAE (psi s) on the recipe, event IAE (psi s) on disturbances and "
        "faults; `nan`: not run (see the notes of `comparison.csv`), `inf`: never settled.",
        "",
    ]
    prim = table.copy()
    prim["primary"] = [getattr(r, r.primary_metric) for r in prim.itertuples()]
    parts += [markdown_table(pivot(prim, "primary"), floatfmt="{:.3g}")]
    if steps:
        parts += ["## Response time over the time-optimal bound", "",
                  "`response_time_true_s / t_opt_s` on the step scenarios (>= 1 by construction of the bound).", "",
                  markdown_table(pivot(table, "ratio_to_t_opt", steps), floatfmt="{:.3g}")]
    if bounds_df is not None:
        parts += ["## Time-optimal bounds", "", markdown_table(bounds_df)]
    parts += ["## Wall differential pressure: peak excess over the allowance (psi)", "",
              markdown_table(pivot(table, "dp_excess_peak_psi"), floatfmt="{:.3g}"),
              "## Disturbances and faults: peak deviation from the event-free run (psi)", "",
              markdown_table(pivot(table, "event_peak_dev_psi",
                                   table.loc[~table["event_peak_dev_psi"].isna(), "scenario"].unique()),
                             floatfmt="{:.3g}")]
    if realtime is not None:
        parts += _realtime_section(realtime, best, latency)
    if robust is not None:
        parts += ["## Robustness (Monte Carlo, mimo_cmp.evaluation.montecarlo)", "", markdown_table(robust)]
    parts += ["Figures: `responses.png`, `heatmap.png`, `robustness.png`.", ""]
    return "\n".join(parts)
