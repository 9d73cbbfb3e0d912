"""Multivariable controllers compared on the nonlinear head (issue 4).

Three parts, all judged on the calibrated nonlinear head with sensor noise,
D/A and A/D quantisation and the valve dead band (the *truth*), with every
controller designed on the *design head* (the truth with parameter errors,
:func:`mimo_cmp.controllers.registry.design_head`) or on its linearisation:

1. **Sequential tuning** (:func:`mimo_cmp.controllers.tuning.sequential_tuning`)
   on the design head: the gains found (naive, Table 2 stage, Table 3
   stage) beside the paper's Tables 2 and 3, and the all-chambers-together
   test (Fig. 12: all four zones 0 -> 0.5, 1, 1.5, 2 psi) on the truth with
   the Table 2 and the Table 3 gains.
2. **Profile step**: all zones at once from a uniform 1.5 psi to
   (2, 1, 2, 1) psi. For every registered controller (and a few design
   variants): the worst coupling peak (definition:
   :func:`mimo_cmp.controllers.tuning.coupling_peak_profile`), its ratio to
   the paper's PI (Table 2 gains), response time per zone, steady-state
   error; plus the acceptance check on the all-zone set pressures
   0.5-2 psi (steady-state error below 0.02 psi on every zone).
3. One figure of the profile-step responses, one panel per controller.
"""

from __future__ import annotations

import numpy as np

from mimo_cmp import metrics, paper
from mimo_cmp.controllers.decoupling import DynamicDecoupler
from mimo_cmp.controllers.pi import IntegralSeparationPI
from mimo_cmp.controllers.registry import (
    DESIGN_HEAD_ERRORS,
    DESIGN_P_OP_PSI,
    MID_P_OP_PSI,
    REGISTRY,
    design_head,
    design_model,
    make,
    sequential_gains,
)
from mimo_cmp.controllers.tuning import (
    PROFILE_FROM_PSI,
    PROFILE_PSI,
    SET_PSI,
    all_together_metrics,
    evaluate_profile,
    sequential_tuning,
    tune_loops,
)
from mimo_cmp.plants.params import Plant

DESCRIPTION = ("Multivariable controllers (sequential PI tuning, static/dynamic decouplers, SVD, LQI) on the "
               "nonlinear head: tuning tables and the profile-step coupling table")

#: controllers run with --quick (the full run uses the whole registry)
QUICK_NAMES = ("pi_paper_t2", "pi_paper_t3", "static_decoupler", "dynamic_ideal", "dynamic_ideal_mid", "svd", "lqi")
REFERENCE = "pi_paper_t2"


def _design_label(name):
    if name.startswith("pi_paper"):
        return "paper's gains (no model)"
    if name == "pi_tuned":
        return "sequential tuning on the design head"
    if name == "lqi":
        return f"design head linearised at {DESIGN_P_OP_PSI[0]} psi"
    op = MID_P_OP_PSI if name.endswith("_mid") else DESIGN_P_OP_PSI
    return f"design head linearised at {list(op)} psi; loops tuned on the design head"


def variants(dh):
    """Extra decouplers for the table: the simplified and inverted kinds designed at the profile midpoint."""
    out = {}
    model = design_model(dh, MID_P_OP_PSI)
    for kind in ("simplified", "inverted"):
        proto = DynamicDecoupler(kind=kind).design(model)
        kp, ki = tune_loops(dh, proto)
        c = DynamicDecoupler(kind=kind, kp=kp, ki=ki).design(model)
        c.name = f"dynamic_{kind}_mid"
        out[c.name] = c
    return out


def tuning_tables(truth, dh, *, seed=0, quick=False):
    """Sequential-tuning gains beside the paper's, and the all-together metrics of each gain set."""
    import pandas as pd

    if quick:
        st = sequential_tuning(dh, seed=seed, grid_kp=(2.0, 3.0, 5.0, 8.0, 12.0), grid_ki=(5.0, 8.0, 12.0),
                               refine_factors=(0.8, 1.0, 1.25), refine_sweeps=1)
    elif seed == 0:
        st = sequential_gains(dh)
    else:
        st = sequential_tuning(dh, seed=seed)
    rows = []
    for i in range(4):
        rows.append({
            "chamber": i + 1,
            "naive_kp": st.naive["kp"][i], "naive_ki": st.naive["ki"][i],
            "found_t2_kp": st.table2["kp"][i], "found_t2_ki": st.table2["ki"][i],
            "paper_t2_kp": paper.TABLE2["kp"][i], "paper_t2_ki": paper.TABLE2["ki"][i],
            "found_t3_kp": st.table3["kp"][i], "found_t3_ki": st.table3["ki"][i],
            "paper_t3_kp": paper.TABLE3["kp"][i], "paper_t3_ki": paper.TABLE3["ki"][i],
        })
    gains = pd.DataFrame(rows)
    sets = {"found naive": st.naive, "found Table 2": st.table2, "found Table 3": st.table3,
            "paper Table 2": paper.TABLE2, "paper Table 3": paper.TABLE3}
    rows = []
    for label, g in sets.items():
        m = all_together_metrics(truth, IntegralSeparationPI(**g), seed=seed)
        for k, s in enumerate(SET_PSI):
            rows.append({"gains": label, "set_psi": s,
                         **{f"response_z{i + 1}_s": m["response_time_s"][k, i] for i in range(4)},
                         "mean_response_s": float(np.mean(m["response_time_s"][k])),
                         "max_overshoot_pct": float(np.max(m["overshoot_pct"][k])),
                         "max_sse_psi": float(np.max(m["sse_psi"][k]))})
        rows.append({"gains": label, "set_psi": "all",
                     **{f"response_z{i + 1}_s": float(np.mean(m["response_time_s"][:, i])) for i in range(4)},
                     "mean_response_s": float(np.mean(m["response_time_s"])),
                     "max_overshoot_pct": float(np.max(m["overshoot_pct"])),
                     "max_sse_psi": float(np.max(m["sse_psi"]))})
    together = pd.DataFrame(rows)
    log = pd.DataFrame(st.log)
    return st, gains, together, log


def profile_table(truth, controllers, *, seed=0):
    """Profile-step metrics of every controller, and their all-zone set-pressure check."""
    import pandas as pd

    rows, results = [], {}
    ref_cp = None
    for name, c in controllers.items():
        p = evaluate_profile(truth, c, seed=seed)
        u = all_together_metrics(truth, c, seed=seed)
        cp = p["coupling_peak_psi"]
        if name == REFERENCE:
            ref_cp = float(np.max(cp))
        results[name] = p["result"]
        rows.append({
            "controller": name,
            "design": _design_label(name),
            "worst_coupling_psi": float(np.max(cp)),
            **{f"coupling_z{i + 1}_psi": float(cp[i]) for i in range(4)},
            **{f"response_z{i + 1}_s": float(p["response_time_s"][i]) for i in range(4)},
            "profile_max_sse_psi": float(np.max(p["sse_psi"])),
            "uniform_max_response_s": float(np.max(u["response_time_s"])),
            "uniform_max_sse_psi": float(np.max(u["sse_psi"])),
            "uniform_ok": bool(np.all(u["sse_psi"] < paper.SSE_SPEC_PSI)),
        })
    df = pd.DataFrame(rows)
    if ref_cp is not None:
        df.insert(3, "ratio_to_paper_pi", df["worst_coupling_psi"] / ref_cp)
    return df, results


def plot_profiles(results, table):
    """Profile-step responses (measured, psi), one panel per controller."""
    import matplotlib.pyplot as plt

    from mimo_cmp.units import kpa_to_psi

    names = list(results)
    ncol = 3
    nrow = int(np.ceil(len(names) / ncol))
    fig, axes = plt.subplots(nrow, ncol, sharex=True, sharey=True, figsize=(4.0 * ncol, 2.6 * nrow))
    axes = np.atleast_1d(axes).ravel()
    for ax, name in zip(axes, names):
        res = results[name]
        for i in range(4):
            ax.plot(res.t, kpa_to_psi(res.y[:, 0, i]), lw=0.9, label=f"zone {i + 1}")
            ax.plot(res.t, kpa_to_psi(res.r[:, 0, i]), lw=0.6, ls="--", color="0.5")
        cp = table.loc[table["controller"] == name, "worst_coupling_psi"].iloc[0]
        ax.set_title(f"{name}: worst coupling {cp:.3f} psi", fontsize="small")
        ax.set_ylim(0.85, 2.25)
        ax.grid(alpha=0.3)
    for ax in axes[len(names):]:
        ax.axis("off")
    axes[0].legend(fontsize="x-small", ncol=2)
    for ax in axes[-ncol:]:
        ax.set_xlabel("t [s]")
    fig.suptitle(f"profile step {PROFILE_FROM_PSI} -> {list(PROFILE_PSI)} psi, nonlinear head with noise")
    fig.tight_layout()
    return fig


def add_arguments(parser):
    parser.add_argument("--params", default=None, help="truth parameter TOML file (default: the calibrated default)")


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
        controllers.update(variants(dh))
    ctx.record(controllers={n: {"class": type(c).__name__, **c.hyperparameters()} for n, c in controllers.items()})
    table, results = profile_table(truth, controllers, seed=ctx.seed)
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
