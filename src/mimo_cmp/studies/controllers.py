"""Multivariable controllers compared on the nonlinear head (issue 4).

Three parts, all judged on the calibrated nonlinear head with sensor noise,
D/A and A/D quantisation and the valve dead band (the *truth*), with every
controller designed on the *design head* (the truth with parameter errors,
:func:`mimo_cmp.registry.design_head`) or on its linearisation:

1. **Sequential tuning** (:func:`mimo_cmp.tuning.sequential_tuning`)
   on the design head: the gains found (naive, Table 2 stage, Table 3
   stage) beside the paper's Tables 2 and 3, and the all-chambers-together
   test (Fig. 12: all four zones 0 -> 0.5, 1, 1.5, 2 psi) on the truth with
   the Table 2 and the Table 3 gains.
2. **Profile step**: all zones at once from a uniform 1.5 psi to
   (2, 1, 2, 1) psi. For every registered controller (and a few design
   variants): the worst coupling peak (definition:
   :func:`mimo_cmp.tuning.coupling_peak_profile`), its ratio to
   the paper's PI (Table 2 gains), response time per zone, steady-state
   error; plus the acceptance check on the all-zone set pressures
   0.5-2 psi (steady-state error below 0.02 psi on every zone).
3. One figure of the profile-step responses, one panel per controller.
"""

from __future__ import annotations

from mimo_cmp import metrics
from mimo_cmp.evaluation.plots import plot_profiles
from mimo_cmp.evaluation.profile import profile_table
from mimo_cmp.plants.params import Plant
from mimo_cmp.registry import (
    DESIGN_HEAD_ERRORS,
    DESIGN_P_OP_PSI,
    MID_P_OP_PSI,
    REGISTRY,
    design_head,
    make,
    midpoint_decouplers,
)
from mimo_cmp.studies.options import plant_file
from mimo_cmp.tuning import PROFILE_FROM_PSI, PROFILE_PSI, SET_PSI, tuning_tables

DESCRIPTION = ("Multivariable controllers (sequential PI tuning, static/dynamic decouplers, SVD, LQI) on the "
               "nonlinear head: tuning tables and the profile-step coupling table")

#: controllers run with --quick (the full run uses the whole registry)
QUICK_NAMES = ("pi_paper_t2", "pi_paper_t3", "static_decoupler", "dynamic_ideal", "dynamic_ideal_mid", "svd", "lqi")


def _design_label(name):
    if name.startswith("pi_paper"):
        return "paper's gains (no model)"
    if name == "pi_tuned":
        return "sequential tuning on the design head"
    if name == "lqi":
        return f"design head linearised at {DESIGN_P_OP_PSI[0]} psi"
    op = MID_P_OP_PSI if name.endswith("_mid") else DESIGN_P_OP_PSI
    return f"design head linearised at {list(op)} psi; loops tuned on the design head"


def add_arguments(parser):
    parser.add_argument("--params", type=plant_file, default=None, help="truth parameter TOML file (default: the calibrated default)")


def run(ctx, args):
    truth = Plant.default() if getattr(args, "params", None) is None else Plant.from_toml(args.params)
    dh = design_head(truth)
    ctx.record(truth=truth.to_dict(), design_head_errors=DESIGN_HEAD_ERRORS, design_p_op_psi=DESIGN_P_OP_PSI,
               mid_p_op_psi=MID_P_OP_PSI, profile_from_psi=PROFILE_FROM_PSI, profile_psi=PROFILE_PSI,
               set_psi=SET_PSI, seed=ctx.seed)

    ctx.log("sequential tuning on the design head ...")
    st, gains, together, log = tuning_tables(truth, dh, seed=ctx.seed, quick=ctx.quick)
    ctx.record(sequential_tuning={"naive": st.naive, "table2": st.table2, "table3": st.table3})
    ctx.write_table("sequential_gains", gains,
                    title="Sequential tuning on the design head: gains found beside the paper's Tables 2 and 3")
    ctx.write_table("all_together", together,
                    title="All four chambers inflated together (Fig. 12) on the simulated head: response time (s), "
                          "overshoot, steady-state error per gain set")
    ctx.write_table("tuning_log", log, title="Sequential tuning: every search", echo=ctx.verbose and not ctx.quick)

    names = QUICK_NAMES if ctx.quick else tuple(REGISTRY)
    controllers = {}
    for k, name in enumerate(names, 1):
        ctx.progress(k, len(names), f"designing {name}")
        if ctx.quick and name == "pi_tuned":
            continue
        controllers[name] = make(name, dh)
    if not ctx.quick:
        controllers.update(midpoint_decouplers(dh))
    ctx.record(controllers={n: c.describe() for n, c in controllers.items()})
    table, results = profile_table(truth, dh, controllers, seed=ctx.seed,
                                   design_labels={n: _design_label(n) for n in controllers})
    ctx.write_table("profile_step", table,
                    title=f"Profile step {PROFILE_FROM_PSI} -> {list(PROFILE_PSI)} psi on the nonlinear head: "
                          "coupling peak (deviation from the zone's response when it steps alone), response time, "
                          "steady-state error; uniform 0.5-2 psi check")
    ctx.save_figure(plot_profiles(results, table), "profile_step")
    best = table.loc[table["worst_coupling_psi"].idxmin()]
    m2 = together.loc[(together["gains"] == "found Table 2") & (together["set_psi"] == "all"), "mean_response_s"]
    m3 = together.loc[(together["gains"] == "found Table 3") & (together["set_psi"] == "all"), "mean_response_s"]
    ctx.log(f"lowest worst coupling peak: {best['controller']} {best['worst_coupling_psi']:.4f} psi "
            f"({best.get('ratio_to_paper_pi', float('nan')):.2f} x the paper's PI); "
            f"all-together mean response, found Table 2 -> Table 3: {float(m2.iloc[0]):.3f} -> "
            f"{float(m3.iloc[0]):.3f} s; every controller within 0.02 psi on 0.5-2 psi: "
            f"{bool(table['uniform_ok'].all())}")
    ctx.record(metric_definitions=metrics.__doc__)
