"""Reproduction of the paper's Table 1, side by side with the paper's numbers, over noise seeds.

The paper's protocol: chamber 1 is stepped from 0 to each set pressure while
chamber 2 is held at 3.5 psi (pre-inflated, "decoupling step 1"); chambers 3
and 4 are held at 0. Every chamber runs the paper's integral-separation PI
with its Table 2 gains (chamber 1: Kp 8, Ki 5) -- the same gains for every
row, no per-row tuning. The plant is the calibrated nonlinear head with sensor
noise and errors, D/A and A/D quantisation and the valves' resolution and hysteresis.

Each row is repeated on ``--n-seeds`` repetitions (default 5; repetition ``j`` of
``--seed S`` is ``S + j``, its rows use the noise seeds ``8 (S + j) + i``). The
main table gives, per row, the paper's figure next to the simulated mean, standard
deviation, minimum and maximum; ``table1_runs.csv`` every run; ``table1_sse`` the
steady-state errors of all runs against the paper's eight values as distributions
(true pressure and reading). Response time and steady-state error are defined in
:mod:`mimo_cmp.metrics`; the experiment itself is :mod:`mimo_cmp.reproduction`; this
module writes its tables and figure.
"""

from __future__ import annotations

import numpy as np

from mimo_cmp import metrics, paper
from mimo_cmp.controllers.pi import IntegralSeparationPI
from mimo_cmp.plants.params import Plant
from mimo_cmp.reproduction import (
    N_SEEDS,
    RESPONSE_MEAN_TOLERANCE,
    SSE_COVERAGE_MIN,
    SSE_MEDIAN_FACTOR,
    compare_gain_readings,
    compute_over_seeds,
    hysteresis_sweep,
    scenarios,
    sse_distribution,
)
from mimo_cmp.studies.options import plant_file, positive_int
from mimo_cmp.units import kpa_to_psi

DESCRIPTION = ("Paper's Table 1 over noise seeds: chamber 1 stepped 0.5-2 psi, chamber 2 pre-inflated, paper PI, "
               "nonlinear plant; mean and spread next to the paper, steady-state errors as distributions")


def plot(res, summary, n_rows=8):
    """Chamber 1 responses of the eight rows of the first repetition (psi), with the +-0.02 psi bands."""
    import matplotlib.pyplot as plt

    fig, (ax, axu) = plt.subplots(2, 1, sharex=True, figsize=(7.5, 6))
    for b, sp in enumerate(summary["set_psi"][:n_rows]):
        (line,) = ax.plot(res.t, kpa_to_psi(res.y[:, b, 0]), lw=1.0, label=f"{sp:g} psi")
        ax.plot(res.t, kpa_to_psi(res.p[:, b, 0]), lw=0.6, ls=":", color=line.get_color())
        ax.axhspan(sp - paper.SSE_SPEC_PSI, sp + paper.SSE_SPEC_PSI, color=line.get_color(), alpha=0.12)
        t_resp = summary["sim_response_mean_s"].iloc[b]
        if np.isfinite(t_resp):
            ax.plot([t_resp], [sp], "o", color=line.get_color(), ms=4)
        ax.plot([summary["paper_response_s"].iloc[b]], [sp], "x", color=line.get_color(), ms=6)
        axu.plot(res.t, res.u[:, b, 0], lw=0.8, color=line.get_color())
    ax.set_ylim(-0.1, 2.4)
    ax.set_ylabel("chamber 1 pressure [psi]")
    ax.set_title("Table 1 (chamber 2 held at 3.5 psi): reading (solid), true (dotted); o mean simulated, "
                 "x paper response time", fontsize="small")
    ax.legend(fontsize="x-small", ncol=3, loc="lower right")
    axu.set_ylabel("valve 1 command [V]")
    axu.set_xlabel("t [s]")
    axu.set_xlim(0, 2.0)
    return fig


def add_arguments(parser):
    parser.add_argument("--params", type=plant_file, default=None, help="plant parameter TOML file (default: the calibrated default)")
    parser.add_argument("--n-seeds", type=positive_int, default=N_SEEDS,
                        help=f"repetitions of every row (default {N_SEEDS})")


def run(ctx, args):
    import pandas as pd

    plant = Plant.default() if getattr(args, "params", None) is None else Plant.from_toml(args.params)
    controller = IntegralSeparationPI.paper_table2()
    seeds = list(range(ctx.seed, ctx.seed + getattr(args, "n_seeds", N_SEEDS)))
    summary, long, res = compute_over_seeds(plant, seeds=seeds, controller=controller)
    dist = {"true pressure": sse_distribution(long["sse_true_psi"]), "reading": sse_distribution(long["sse_psi"])}
    ctx.record(plant=plant.to_dict(), controller=controller.describe(), repetitions=seeds,
               scenarios=[sc.to_dict() for s in seeds for sc in scenarios(seed=s)], n_substeps=res.meta["n_substeps"],
               engine=res.meta["engine"], response_mean_tolerance=RESPONSE_MEAN_TOLERANCE,
               sse_median_factor=SSE_MEDIAN_FACTOR, sse_coverage_min=SSE_COVERAGE_MIN, sse_distribution=dist,
               metric_definitions=metrics.__doc__)
    ctx.write_table("table1", summary, title=f"Table 1: paper vs simulation over {len(seeds)} seeds (chamber 1, "
                    "chamber 2 pre-inflated; response time of the reading, steady-state error of the true pressure "
                    "and of the reading)")
    runs_csv = ctx.out_dir / "table1_runs.csv"
    long.to_csv(runs_csv, index=False, float_format="%.10g")
    ctx.files.append(runs_csv.name)
    sse_table = pd.DataFrame([{"signal": k, **{c: v[c] for c in ("n", "median", "q10", "q90", "min", "max",
                                                                   "paper_median", "paper_min", "paper_max",
                                                                   "median_factor", "coverage", "ks",
                                                                   "share_above_spec", "ok")}}
                              for k, v in dist.items()])
    ctx.write_table("table1_sse", sse_table, title="Steady-state errors of every run against the paper's eight "
                    f"(median within x{SSE_MEDIAN_FACTOR:g} and 10-90 % covering >= {SSE_COVERAGE_MIN:.0%} of "
                    "the paper's range: ok)")
    n_ok = int(summary["response_ok"].sum())
    d = dist["true pressure"]
    ctx.log(f"mean response time within {RESPONSE_MEAN_TOLERANCE:.0%} of the paper: {n_ok}/{len(summary)} rows; "
            f"max |relative error| {np.max(np.abs(summary['response_rel_err'])):.1%}; steady-state error of the true "
            f"pressure: median {d['median']:.4f} psi (paper {d['paper_median']:.4f}), 10-90 % "
            f"{d['q10']:.4f}-{d['q90']:.4f}; of the reading: median {dist['reading']['median']:.5f} psi")
    ctx.save_figure(plot(res, summary), "table1_responses")
    sweep = hysteresis_sweep(plant, seeds=seeds)
    ctx.write_table("table1_hysteresis", sweep, title="Why the reading's steady-state error stays small: Table 1 "
                    f"over {len(seeds)} seeds with other valve hysteresis widths (V; 0.05 V = 0.5 % of the range)",
                    echo=ctx.verbose)
    readings = compare_gain_readings(plant, seeds=seeds)
    ctx.write_table("gain_readings", readings, title="Why the gains are read as dimensionless (ideal form): "
                    f"Table 1 mean response times over {len(seeds)} seeds under three readings of the paper's gain "
                    "units", echo=ctx.verbose)
