"""Identification of the head: the paper's protocol, its coupling experiments, a MIMO model, the interaction.

Four parts, each written to ``OUT/identification/``:

1. **Protocol** (``protocol.csv``): the paper's sequential protocol (section 4:
   neighbours pre-inflated to 3.5 psi, chambers 3+4 together) identifies
   ``K`` and ``T`` of every chamber by the paper's T/2, T, 2T method and by
   least squares (with 95 % intervals); the *naive* protocol (same steps,
   neighbours at 0) shows what the protocol is for.
2. **Coupling experiments** (Figs. 4-7 of the paper, ``coupling.csv``):
   closed loop, every chamber under the paper's integral-separation PI with
   its Table 2 gains (as in the calibration's coupling targets): a zone is
   stepped to 0.5 or 2 psi while its neighbours are held at 0 (or, Fig. 6,
   pre-inflated to 3.5 psi); Fig. 7 presses zones 3 and 4 together.
   Neighbour peaks are the true pressure's largest deviation from its set
   value (:func:`mimo_cmp.metrics.coupling_peak`), in psi.
3. **MIMO identification** (``mimo_fit.csv``, ``mimo_coupling.csv``):
   :func:`mimo_cmp.identification.mimo.identify_mimo`, all four valves excited
   at once around 1 psi; free-run validation fit on a fresh record; coupling
   peaks of 0.3 V steps, model vs noise-free nonlinear plant. The full run
   adds ``mimo_models.csv``: the alternatives the model choice was made
   against (plain ARX, noise-free ARX, diagonal structure, order 3, PRBS
   estimation).
4. **Interaction** (``interaction.csv``, ``rga_number.csv``, plots): RGA,
   RGA number, condition numbers and Niederlinski index of the head
   linearised at 1 psi and of the identified model (the latter only inside
   its excitation band), with :mod:`mimo_cmp.analysis`.
"""

from __future__ import annotations

import json
import time

import numpy as np

from mimo_cmp import metrics, paper
from mimo_cmp.controllers.pi import IntegralSeparationPI
from mimo_cmp.identification.mimo import identify_mimo
from mimo_cmp.identification.protocol import NAIVE, PROTOCOL, identify
from mimo_cmp.identification.signals import AMPLITUDE_V
from mimo_cmp.plants.linear import linearize
from mimo_cmp.plants.params import Plant
from mimo_cmp.sim.scenario import Scenario
from mimo_cmp.sim.simulator import simulate
from mimo_cmp.studies.options import plant_file, positive_float, positive_int
from mimo_cmp.units import kpa_to_psi, psi_to_kpa

DESCRIPTION = ("Identification: paper's protocol vs naive, coupling experiments (Figs. 4-7), MIMO ARX+OE model "
               "validated on fresh data, RGA/SVD interaction of linearised and identified models")

#: Tolerance on the protocol's identified time constants against the paper's.
T_TOLERANCE = 0.05
#: Acceptance of the MIMO model (also asserted by the tests).
FIT_MIN_PCT = 90.0
COUPLING_RATIO_TOL = 0.20
COUPLING_DURATION_S = 4.0
COUPLING_T_STEP_S = 0.2
OP_PSI = 1.0


# --- 1. protocol ---------------------------------------------------------------------------------------------

def protocol_table(plant: Plant, *, seed=0):
    """``K`` and ``T`` per chamber: protocol (paper method, least squares) and naive protocol, vs the paper.

    Returns
    -------
    pandas.DataFrame
        One row per chamber (K in kPa/V, T in s, relative errors against the paper's T).
    """
    import pandas as pd

    K, T, _ = identify(plant, PROTOCOL, method="paper", seed=seed)
    Kl, Tl, fits_l = identify(plant, PROTOCOL, method="lsq", seed=seed)
    Kn, Tn, _ = identify(plant, NAIVE, method="paper", seed=seed)
    Tp = np.asarray(paper.TIME_CONSTANTS_S)
    exp_of = {z: e for e in PROTOCOL for z in e.stepped}
    rows = []
    for i in range(4):
        ci = fits_l[i].details["ci"]["T"]
        e = exp_of[i + 1]
        rows.append({
            "chamber": i + 1,
            "experiment": e.name + (", pre-inflated " + "+".join(map(str, e.preinflated)) if e.preinflated else ""),
            "paper_T_s": Tp[i],
            "K_protocol_kpa_per_v": K[i],
            "T_protocol_s": T[i],
            "T_protocol_rel_err": T[i] / Tp[i] - 1.0,
            "T_lsq_s": Tl[i],
            "T_lsq_ci95_low_s": ci[0],
            "T_lsq_ci95_high_s": ci[1],
            "T_lsq_rel_err": Tl[i] / Tp[i] - 1.0,
            "K_lsq_kpa_per_v": Kl[i],
            "T_naive_s": Tn[i],
            "T_naive_rel_err": Tn[i] / Tp[i] - 1.0,
            "K_naive_kpa_per_v": Kn[i],
            "T_protocol_ok": bool(abs(T[i] / Tp[i] - 1.0) <= T_TOLERANCE),
        })
    return pd.DataFrame(rows)


# --- 2. coupling experiments (Figs. 4-7) --------------------------------------------------------------------

#: name -> (figure, set pressures before (psi), after (psi), zones shown)
COUPLING_CASES = {
    "z1 0.5 psi": ("Fig. 4", (0, 0, 0, 0), (0.5, 0, 0, 0), (1, 2)),
    "z1 2 psi": ("Fig. 4", (0, 0, 0, 0), (2.0, 0, 0, 0), (1, 2)),
    "z3 0.5 psi": ("Fig. 5", (0, 0, 0, 0), (0, 0, 0.5, 0), (2, 3, 4)),
    "z3 2 psi": ("Fig. 5", (0, 0, 0, 0), (0, 0, 2.0, 0), (2, 3, 4)),
    "z1 2 psi, z2 pre-inflated": ("Fig. 6", (0, paper.PREINFLATE_PSI, 0, 0), (2.0, paper.PREINFLATE_PSI, 0, 0), (1, 2)),
    "z3 2 psi, z2 z4 pre-inflated": ("Fig. 6", (0, paper.PREINFLATE_PSI, 0, paper.PREINFLATE_PSI),
                                     (0, paper.PREINFLATE_PSI, 2.0, paper.PREINFLATE_PSI), (2, 3, 4)),
    "z3+z4 0.5 psi": ("Fig. 7", (0, 0, 0, 0), (0, 0, 0.5, 0.5), (2, 3, 4)),
    "z3+z4 2 psi": ("Fig. 7", (0, 0, 0, 0), (0, 0, 2.0, 2.0), (2, 3, 4)),
}


def coupling_experiments(plant: Plant, *, seed=0, duration=COUPLING_DURATION_S, t_step=COUPLING_T_STEP_S):
    """Run the coupling experiments (one batch, closed loop, paper PI Table 2).

    Returns
    -------
    res : SimResult
        Batch in the order of :data:`COUPLING_CASES`.
    table : pandas.DataFrame
        One row per case and non-stepped zone: its peak deviation from its set
        pressure (true pressure), when, and its deviation at the end (psi, s).
    """
    import pandas as pd

    names = list(COUPLING_CASES)
    scs = [Scenario.step_psi(before_psi=b, after_psi=a, t_step=t_step, duration=duration, seed=seed, name=n)
           for n, (_, b, a, _) in COUPLING_CASES.items()]
    res = simulate(plant, IntegralSeparationPI.paper_table2(), scs)
    peak = kpa_to_psi(metrics.coupling_peak(res, signal="true"))  # (B, 4), NaN for stepped zones
    i0 = int(np.searchsorted(res.t, t_step - 1e-9))
    dev = kpa_to_psi(res.p - res.r)
    n_end = int(round(0.5 / res.dt))
    rows = []
    for b, n in enumerate(names):
        fig, before, after, _ = COUPLING_CASES[n]
        stepped = [z + 1 for z in range(4) if after[z] != before[z]]
        for z in range(4):
            if not np.isfinite(peak[b, z]):
                continue
            k = i0 + int(np.argmax(np.abs(dev[i0:, b, z])))
            rows.append({
                "figure": fig, "case": n, "stepped": "+".join(map(str, stepped)),
                "step_psi": max(after[s - 1] - before[s - 1] for s in stepped), "zone": z + 1,
                "zone_set_psi": after[z],
                "adjacent": bool(min(abs(z + 1 - s) for s in stepped) == 1),
                "peak_dev_psi": peak[b, z], "t_peak_s": res.t[k] - t_step,
                "end_dev_psi": float(abs(np.mean(dev[-n_end:, b, z]))),
            })
    table = pd.DataFrame(rows)
    return res, table


def _case_axes(ax_top, ax_bot, res, b, shown, stepped, t_step, title):
    t = res.t - t_step
    for z in shown:
        y = kpa_to_psi(res.p[:, b, z - 1])
        if z in stepped:
            ax_top.plot(t, y, label=f"chamber {z}")
            ax_top.plot(t, kpa_to_psi(res.r[:, b, z - 1]), "k:", lw=0.8)
        else:
            ax_bot.plot(t, y - kpa_to_psi(res.r[:, b, z - 1]), label=f"chamber {z}")
    ax_top.set_title(title, fontsize="medium")
    ax_top.set_ylabel("stepped chamber(s) [psi]")
    ax_bot.set_ylabel("neighbour - its set [psi]")
    ax_bot.axhline(0, color="0.6", lw=0.6)
    ax_bot.set_xlabel("t after the step [s]")
    for ax in (ax_top, ax_bot):
        ax.grid(alpha=0.3)
        ax.legend(fontsize="small", loc="best")


def plot_coupling_figure(res, cases, *, suptitle, t_step=COUPLING_T_STEP_S, xlim=2.0):
    """Two columns of cases: stepped chamber(s) on top, neighbours' deviation below (psi)."""
    import matplotlib.pyplot as plt

    names = list(COUPLING_CASES)
    fig, axes = plt.subplots(2, len(cases), figsize=(5.2 * len(cases), 5.6), sharex=True,
                             gridspec_kw={"height_ratios": [1.2, 1]})
    axes = np.asarray(axes).reshape(2, -1)
    lim = 0.0
    for c, name in enumerate(cases):
        _, before, after, shown = COUPLING_CASES[name]
        stepped = [z + 1 for z in range(4) if after[z] != before[z]]
        b = names.index(name)
        _case_axes(axes[0, c], axes[1, c], res, b, shown, stepped, t_step, name)
        for z in shown:
            if z not in stepped:
                i0 = int(np.searchsorted(res.t, t_step))
                lim = max(lim, float(np.max(np.abs(kpa_to_psi(res.p[i0:, b, z - 1] - res.r[i0:, b, z - 1])))))
    for c in range(len(cases)):
        axes[1, c].set_ylim(-1.15 * lim, 1.15 * lim)  # same neighbour scale in every column: comparable peaks
        axes[0, c].set_xlim(-t_step, xlim)
    fig.suptitle(suptitle + " (closed loop, paper PI Table 2, true pressure)", fontsize="medium")
    fig.tight_layout()
    return fig


# --- 3. MIMO identification ----------------------------------------------------------------------------------

def plot_validation(report, *, window=10.0):
    """Measured vs free-run model on the validation record (first ``window`` s of excitation), psi."""
    import matplotlib.pyplot as plt

    v = report.validation
    n_pre = int(round(report.settings["pre_s"] / report.settings["dt_s"]))
    k1 = n_pre + int(round(window / report.settings["dt_s"]))
    t = v["t"][:k1] - v["t"][n_pre]
    fig, axes = plt.subplots(4, 1, figsize=(8.5, 8.0), sharex=True)
    for i, ax in enumerate(axes):
        ax.plot(t, kpa_to_psi(v["y"][:k1, i]), color="0.55", lw=1.0, label="measured (nonlinear plant, noise)")
        ax.plot(t, kpa_to_psi(v["y_model"][:k1, i]), color="C3", lw=1.0, ls="--", label="model, free run")
        ax.set_ylabel(f"p{i + 1} [psi]")
        ax.text(0.01, 0.85, f"fit {report.fit_validation[i]:.1f} %", transform=ax.transAxes, fontsize="small")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize="small", loc="upper right", ncol=2)
    axes[-1].set_xlabel("t [s] (validation record: " + report.settings["validation_kind"]
                        + f", seed {report.settings['validation_seed']}, not used for fitting)")
    fig.suptitle("MIMO model: free-run validation on fresh data", fontsize="medium")
    fig.tight_layout()
    return fig


def plot_steps(steps):
    """4x4 grid of step responses (0.3 V), model vs noise-free nonlinear plant, kPa."""
    import matplotlib.pyplot as plt

    t = steps["t"]
    fig, axes = plt.subplots(4, 4, figsize=(11, 8.5), sharex=True)
    for i in range(4):
        for j in range(4):
            ax = axes[i, j]
            ax.plot(t, steps["plant"][:, i, j], color="0.4", lw=1.2, label="nonlinear plant")
            ax.plot(t, steps["model"][:, i, j], color="C3", lw=1.0, ls="--", label="identified model")
            ax.grid(alpha=0.3)
            ax.tick_params(labelsize="x-small")
            if i == 0:
                ax.set_title(f"step of u{j + 1} (+{steps['step']:g} V)", fontsize="small")
            if j == 0:
                ax.set_ylabel(f"dp{i + 1} [kPa]", fontsize="small")
            if i == 3:
                ax.set_xlabel("t [s]", fontsize="small")
    axes[0, 0].legend(fontsize="x-small")
    fig.suptitle("Step responses at 1 psi: diagonal (own chamber) and couplings (off-diagonal)", fontsize="medium")
    fig.tight_layout()
    return fig


def model_alternatives(plant, *, seed, base_kw):
    """The alternatives the model choice was made against (validation fit, coupling ratios)."""
    import pandas as pd

    quiet = plant.replace(sensor=plant.sensor.replace(noise_std=0.0))
    variants = [
        ("ARX(2,2) least squares, no refinement", plant, {"refine": None}),
        ("ARX(2,2) least squares, noise-free plant", quiet, {"refine": None}),
        ("ARX(2,2) + output error (chosen)", plant, {}),
        ("diagonal A (own past only) + output error", plant, {"structure": "diagonal"}),
        ("ARX(3,3) + output error", plant, {"na": 3, "nb": 3}),
        ("ARX(2,2) + output error, PRBS estimation", plant, {"kind": "prbs", "validation_kind": "multisine"}),
    ]
    rows = []
    for name, pl, kw in variants:
        t0 = time.perf_counter()
        m, rep = identify_mimo(pl, seed=seed, **{**base_kw, **kw})
        ratios = np.array([c.ratio for c in rep.coupling])
        rows.append({"model": name, **{f"fit_val_{i + 1}_pct": rep.fit_validation[i] for i in range(4)},
                     "fit_val_min_pct": float(np.min(rep.fit_validation)),
                     "coupling_ratio_min": float(ratios.min()), "coupling_ratio_max": float(ratios.max()),
                     "dcgain_diag_mean_kpa_per_v": float(np.mean(np.diag(m.dcgain()))),
                     "n_states": m.to_linear_model().n_states, "time_s": time.perf_counter() - t0})
    return pd.DataFrame(rows)


# --- 4. interaction ------------------------------------------------------------------------------------------

def interaction_tables(systems, grids):
    """Interaction report per system; tables ``interaction`` and ``rga_number`` (selected frequencies)."""
    import pandas as pd

    from mimo_cmp import analysis

    reports, svds, rows = {}, {}, []
    for name, sys in systems.items():
        w = grids[name]
        rep = analysis.interaction_report(sys, w)
        svd = analysis.singular_values(sys, w)
        reports[name], svds[name] = rep, svd
        kc = int(np.argmax(rep.condition_number))
        bands = "; ".join(f"{a:.3g}-{b:.3g}" for a, b in rep.coupled_bands) or "none"
        rows.append({
            "model": name,
            **{f"rga_ss_{i + 1}{i + 1}": float(rep.rga_steady[i, i]) for i in range(4)},
            "rga_number_ss": rep.rga_number_steady,
            "rga_number_peak": rep.rga_number_peak,
            "omega_rga_peak_rad_s": rep.omega_rga_peak,
            "f_rga_peak_hz": rep.omega_rga_peak / (2 * np.pi),
            "max_abs_rga_diag_peak": float(np.max(np.abs(np.diagonal(rep.rga, axis1=1, axis2=2)))),
            "cond_ss": rep.condition_steady,
            "min_cond_ss": rep.min_condition_steady,
            "cond_peak": float(rep.condition_number[kc]),
            "omega_cond_peak_rad_s": float(rep.omega[kc]),
            "min_cond_peak": float(np.max(rep.min_condition_number)),
            "niederlinski_ss": rep.niederlinski_steady,
            f"rga_number_above_{rep.coupling_threshold:g}_rad_s": bands,
            "omega_max_rad_s": float(w[-1]),
        })
    sel = np.array([0.1, 0.3, 1.0, 3.0, 10.0, 20.0, 30.0, 100.0])
    rn_rows = []
    for wk in sel:
        row = {"omega_rad_s": wk, "f_hz": wk / (2 * np.pi)}
        for name, rep in reports.items():
            row[name] = float(np.interp(np.log(wk), np.log(rep.omega), rep.rga_number)) if wk <= rep.omega[-1] \
                else float("nan")
        rn_rows.append(row)
    return reports, svds, pd.DataFrame(rows), pd.DataFrame(rn_rows)


def plot_rga_figure(reports, *, omega_band=None):
    import matplotlib.pyplot as plt

    from mimo_cmp import analysis

    fig, axes = plt.subplots(1, len(reports), figsize=(6.0 * len(reports), 4.2), sharey=True)
    axes = np.atleast_1d(axes)
    xmax = max(float(r.omega[-1]) for r in reports.values())
    for ax, (name, rep) in zip(axes, reports.items()):
        analysis.plot_rga(rep, ax=ax)
        ax.set_title(name, fontsize="medium")
        ax.set_xlim(float(rep.omega[0]), xmax)
        if omega_band is not None:
            ax.axvline(omega_band, color="C7", lw=0.8)
            ax.text(omega_band * 1.1, 0.75, "excitation\nband limit", fontsize="x-small", color="C7")
        for T in paper.TIME_CONSTANTS_S:
            ax.axvline(1.0 / T, color="C2", lw=0.5, ls="-.")
        ax.legend(fontsize="x-small", loc="upper left")
    axes[0].text(0.99, 0.02, "dash-dot: 1/T of the chambers", transform=axes[0].transAxes, ha="right",
                 fontsize="x-small", color="C2")
    fig.suptitle("RGA over frequency at 1 psi: RGA(0) = I, the coupling is dynamic", fontsize="medium")
    fig.tight_layout()
    return fig


def plot_sv_figure(svds, reports, *, omega_band=None):
    import matplotlib.pyplot as plt

    from mimo_cmp import analysis

    n = len(svds)
    fig, axes = plt.subplots(1, n + 1, figsize=(5.0 * (n + 1), 4.2))
    xlim = (min(float(s.omega[0]) for s in svds.values()), max(float(s.omega[-1]) for s in svds.values()))
    ylim = (0.5 * min(float(s.sigma.min()) for s in svds.values()),
            2.0 * max(float(s.sigma.max()) for s in svds.values()))
    for ax, (name, svd) in zip(axes, svds.items()):
        analysis.plot_singular_values(svd, ax=ax)
        ax.set_title(f"singular values: {name}", fontsize="small")
        ax.set_ylabel("singular value [kPa/V]")
        ax.set_xlim(*xlim)
        ax.set_ylim(*ylim)
        ax.legend(fontsize="x-small", loc="lower left")
    ax = axes[-1]
    for k, (name, rep) in enumerate(reports.items()):
        ax.semilogx(rep.omega, rep.condition_number, color=f"C{k}", label=f"condition number: {name}")
        ax.semilogx(rep.omega, rep.min_condition_number, color=f"C{k}", ls="--",
                    label=f"min over scalings: {name}")
    ax.set_xlabel(r"$\omega$ (rad/s)")
    ax.set_ylabel("condition number (-)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize="x-small")
    ax.set_title("condition number over frequency", fontsize="small")
    ax.set_xlim(*xlim)
    if omega_band is not None:
        for a in axes:
            a.axvline(omega_band, color="C7", lw=0.8)
        axes[-1].text(omega_band * 1.1, 1.02, "excitation\nband limit", fontsize="x-small", color="C7")
    fig.tight_layout()
    return fig


# --- the study ------------------------------------------------------------------------------------------------

def add_arguments(parser):
    parser.add_argument("--params", type=plant_file, default=None, help="plant parameter TOML file (default: the calibrated default)")
    parser.add_argument("--amplitude", type=positive_float, default=AMPLITUDE_V,
                        help=f"peak excitation amplitude around 1 psi, V (default {AMPLITUDE_V})")
    parser.add_argument("--kind", choices=("multisine", "prbs"), default="multisine",
                        help="estimation excitation (validation uses the other kind; default multisine)")
    parser.add_argument("--na", type=positive_int, default=2, help="ARX order of A(q) (default 2)")
    parser.add_argument("--nb", type=positive_int, default=2, help="number of B(q) coefficients (default 2)")


def run(ctx, args):
    t_start = time.perf_counter()
    plant = Plant.default() if getattr(args, "params", None) is None else Plant.from_toml(args.params)
    seed = ctx.seed
    timings = {}

    # 1. protocol vs naive
    t0 = time.perf_counter()
    prot = protocol_table(plant, seed=seed)
    timings["protocol_s"] = time.perf_counter() - t0
    ctx.write_table("protocol", prot, title="Protocol (neighbours pre-inflated) vs naive (neighbours at 0), "
                    "first-order fits")
    ctx.log(f"protocol T within {T_TOLERANCE:.0%} of the paper: {int(prot['T_protocol_ok'].sum())}/4; naive T "
            f"errors {', '.join(f'{e:+.1%}' for e in prot['T_naive_rel_err'])}")

    # 2. coupling experiments
    t0 = time.perf_counter()
    res_c, coup = coupling_experiments(plant, seed=seed)
    timings["coupling_experiments_s"] = time.perf_counter() - t0
    ctx.write_table("coupling", coup, title="Coupling experiments (paper Figs. 4-7), neighbour peaks, psi")
    for stem, cases, title in (
        ("fig4_zone1_step", ["z1 0.5 psi", "z1 2 psi"], "Fig. 4: zone 1 stepped, chambers 1 and 2"),
        ("fig5_zone3_step", ["z3 0.5 psi", "z3 2 psi"], "Fig. 5: zone 3 stepped, chambers 2, 3, 4"),
        ("fig6_preinflated", ["z1 2 psi", "z1 2 psi, z2 pre-inflated"],
         "Fig. 6: zone 1 stepped 2 psi, zone 2 at 0 vs pre-inflated 3.5 psi"),
        ("fig7_zones34_together", ["z3+z4 0.5 psi", "z3+z4 2 psi"], "Fig. 7: zones 3 and 4 pressed together"),
    ):
        ctx.save_figure(plot_coupling_figure(res_c, cases, suptitle=title), stem)

    # 3. MIMO identification
    base_kw = {"amplitude": args.amplitude, "kind": args.kind,
               "validation_kind": "prbs" if args.kind == "multisine" else "multisine",
               "na": args.na, "nb": args.nb, "op_psi": OP_PSI}
    if ctx.quick:
        base_kw.update(duration=30.0, validation_duration=15.0)
    t0 = time.perf_counter()
    model, rep = identify_mimo(plant, seed=seed, **base_kw)
    timings["mimo_s"] = time.perf_counter() - t0
    fits = rep.fit_table()
    fits["fit_ok"] = fits["fit_validation_pct"] >= FIT_MIN_PCT
    fits["flow_limit_fraction_est"] = rep.flow_limit["estimation"]
    fits["flow_limit_fraction_val"] = rep.flow_limit["validation"]
    ctx.write_table("mimo_fit", fits, title="MIMO model: free-run fit per chamber (validation = fresh record)")
    ct = rep.coupling_table()
    for c in ("model_peak_kpa", "plant_peak_kpa"):
        ct[c.replace("_kpa", "_psi")] = kpa_to_psi(ct[c].to_numpy())
    ct["ok"] = np.abs(ct["ratio"] - 1.0) <= COUPLING_RATIO_TOL
    ctx.write_table("mimo_coupling", ct, title=f"Coupling peaks of +{rep.settings['coupling_step_v']:g} V steps at "
                    "1 psi: identified model vs nonlinear plant (adjacent pairs)")
    ctx.log(f"validation fit >= {FIT_MIN_PCT:g} %: {int(fits['fit_ok'].sum())}/4; coupling ratio within "
            f"{COUPLING_RATIO_TOL:.0%}: {int(ct['ok'].sum())}/{len(ct)} (ratios "
            f"{ct['ratio'].min():.3f}-{ct['ratio'].max():.3f}); plain ARX fit "
            f"{', '.join(f'{f:.1f}' for f in rep.fit_validation_arx)} %")
    ctx.save_figure(plot_validation(rep), "mimo_validation")
    ctx.save_figure(plot_steps(rep.steps), "mimo_steps")
    lin_id = model.to_linear_model(input_names=[f"u{i}" for i in range(1, 5)],
                                   output_names=[f"p{i}" for i in range(1, 5)])
    coeffs = {"A": model.A.tolist(), "B": model.B.tolist(), "nk": model.nk, "dt_s": model.dt,
              "u_op_v": model.u_op.tolist(), "y_op_kpa": model.y_op.tolist(), "method": model.method,
              "structure": model.structure, "dcgain_kpa_per_v": model.dcgain().tolist(),
              "poles": [[float(z.real), float(z.imag)] for z in model.poles()]}
    ctx.write_text("mimo_model.json", json.dumps(coeffs, indent=1) + "\n")
    if not ctx.quick:
        t0 = time.perf_counter()
        ctx.log("model alternatives (full run only) ...")
        alt = model_alternatives(plant, seed=seed, base_kw=base_kw)
        timings["alternatives_s"] = time.perf_counter() - t0
        ctx.write_table("mimo_models", alt, title="Model structure alternatives (same data, same validation)")

    # 4. interaction
    t0 = time.perf_counter()
    try:
        import mimo_cmp.analysis  # noqa: F401
    except ImportError as exc:
        ctx.log(f"SKIPPED the interaction analysis: mimo_cmp.analysis is not available ({exc})")
        ctx.record(interaction_skipped=str(exc))
    else:
        lin = linearize(plant.head, psi_to_kpa(np.full(4, OP_PSI)))
        n_w = 60 if ctx.quick else 200
        w_band = 2 * np.pi * 5.0  # the excitation's upper frequency: the identified model holds below it
        systems = {"linearised at 1 psi": lin, "identified (ARX+OE)": lin_id}
        grids = {"linearised at 1 psi": np.logspace(-2, np.log10(300.0), n_w),
                 "identified (ARX+OE)": np.logspace(-2, np.log10(w_band), n_w)}
        reports, svds, itab, rntab = interaction_tables(systems, grids)
        ctx.write_table("interaction", itab, title="Interaction measures (steady state and over frequency)")
        ctx.write_table("rga_number", rntab, title="RGA number sum|Lambda - I| at selected frequencies")
        ctx.save_figure(plot_rga_figure(reports, omega_band=w_band), "rga")
        ctx.save_figure(plot_sv_figure(svds, reports, omega_band=w_band), "singular_values")
        r0 = reports["linearised at 1 psi"]
        ctx.log(f"linearised: RGA(0) diag {np.round(np.diag(r0.rga_steady), 4).tolist()}, RGA number peak "
                f"{r0.rga_number_peak:.3f} at {r0.omega_rga_peak:.3g} rad/s ({r0.omega_rga_peak / 2 / np.pi:.2f} Hz)")
    timings["interaction_s"] = time.perf_counter() - t0
    timings["total_s"] = time.perf_counter() - t_start

    ctx.record(plant=plant.to_dict(), seed=seed,
               controller_coupling=IntegralSeparationPI.paper_table2().hyperparameters(),
               coupling_cases={k: {"figure": v[0], "before_psi": v[1], "after_psi": v[2]} for k, v in
                               COUPLING_CASES.items()},
               mimo_settings=rep.settings, mimo_timings=rep.timings, mimo_model=coeffs,
               acceptance={"fit_min_pct": FIT_MIN_PCT, "coupling_ratio_tol": COUPLING_RATIO_TOL,
                           "T_tolerance": T_TOLERANCE},
               timings=timings)
    ctx.log(f"identification study: {timings['total_s']:.1f} s")
