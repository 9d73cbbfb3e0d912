"""Reproduction of the paper's Table 1, side by side with the paper's numbers.

The paper's protocol: chamber 1 is stepped from 0 to each set pressure while
chamber 2 is held at 3.5 psi (pre-inflated, "decoupling step 1"); chambers 3
and 4 are held at 0. Every chamber runs the paper's integral-separation PI
with its Table 2 gains (chamber 1: Kp 8, Ki 5) -- the same gains for every
row, no per-row tuning. The plant is the calibrated nonlinear head with sensor
noise, D/A and A/D quantisation and the valve dead band.

Response time and steady-state error are defined in :mod:`mimo_cmp.metrics`
(settling into +-0.02 psi of the set value, the paper's accuracy spec; mean
error over the last second). The experiment itself is :mod:`mimo_cmp.reproduction`;
this module writes its tables and figure.
"""

from __future__ import annotations

import numpy as np

from mimo_cmp import metrics, paper
from mimo_cmp.controllers.pi import IntegralSeparationPI
from mimo_cmp.plants.params import Plant
from mimo_cmp.reproduction import (
    RESPONSE_TOLERANCE,
    compare_gain_readings,
    compute,
    scenarios,
)
from mimo_cmp.studies.options import plant_file
from mimo_cmp.units import kpa_to_psi

DESCRIPTION = "Paper's Table 1: chamber 1 stepped 0.5-2 psi, chamber 2 pre-inflated, paper PI, nonlinear plant"


def plot(res, table):
    """Chamber 1 responses of the eight rows (psi), with the +-0.02 psi bands."""
    import matplotlib.pyplot as plt

    fig, (ax, axu) = plt.subplots(2, 1, sharex=True, figsize=(7.5, 6))
    for b, sp in enumerate(table["set_psi"]):
        (line,) = ax.plot(res.t, kpa_to_psi(res.y[:, b, 0]), lw=1.0, label=f"{sp:g} psi")
        ax.axhspan(sp - paper.SSE_SPEC_PSI, sp + paper.SSE_SPEC_PSI, color=line.get_color(), alpha=0.12)
        t_resp = table["sim_response_s"].iloc[b]
        if np.isfinite(t_resp):
            ax.plot([t_resp], [sp], "o", color=line.get_color(), ms=4)
        ax.plot([table["paper_response_s"].iloc[b]], [sp], "x", color=line.get_color(), ms=6)
        axu.plot(res.t, res.u[:, b, 0], lw=0.8, color=line.get_color())
    ax.set_ylim(-0.1, 2.4)
    ax.set_ylabel("chamber 1 pressure [psi]")
    ax.set_title("Table 1 reproduction (chamber 2 held at 3.5 psi): o simulated, x paper response time",
                 fontsize="medium")
    ax.legend(fontsize="x-small", ncol=3, loc="lower right")
    axu.set_ylabel("valve 1 command [V]")
    axu.set_xlabel("t [s]")
    axu.set_xlim(0, 2.0)
    return fig


def add_arguments(parser):
    parser.add_argument("--params", type=plant_file, default=None, help="plant parameter TOML file (default: the calibrated default)")


def run(ctx, args):
    plant = Plant.default() if getattr(args, "params", None) is None else Plant.from_toml(args.params)
    controller = IntegralSeparationPI.paper_table2()
    table, res = compute(plant, seed=ctx.seed, controller=controller)
    ctx.record(plant=plant.to_dict(), controller=controller.describe(),
               scenarios=[sc.to_dict() for sc in scenarios(seed=ctx.seed)], n_substeps=res.meta["n_substeps"],
               response_tolerance=RESPONSE_TOLERANCE, metric_definitions=metrics.__doc__)
    ctx.write_table("table1", table, title="Table 1: paper vs simulation (chamber 1, chamber 2 pre-inflated)")
    n_ok = int(table["response_ok"].sum())
    ctx.log(f"response time within {RESPONSE_TOLERANCE:.0%} of the paper: {n_ok}/{len(table)} rows; "
            f"max |relative error| {np.max(np.abs(table['response_rel_err'])):.1%}; "
            f"steady-state error < {paper.SSE_SPEC_PSI} psi: {int(table['sse_ok'].sum())}/{len(table)} rows")
    ctx.save_figure(plot(res, table), "table1_responses")
    readings = compare_gain_readings(plant, seed=ctx.seed)
    ctx.write_table("gain_readings", readings, title="Why the gains are read as dimensionless (ideal form): "
                    "Table 1 response times under three readings of the paper's gain units", echo=ctx.verbose)
