"""Figures of the comparison and of the Monte Carlo (matplotlib, headless).

Plotting only: the numbers come from :mod:`mimo_cmp.evaluation.runs`,
:mod:`~mimo_cmp.evaluation.ranking` and :mod:`~mimo_cmp.evaluation.montecarlo`.
"""

from __future__ import annotations

import math

import numpy as np

from mimo_cmp.units import kpa_to_psi

__all__ = ["plot_responses", "plot_heatmap", "plot_robustness", "plot_profiles"]


def plot_responses(entries, traces, names, *, ncol=4):
    """Grid of the focus zone's true pressure (psi) per scenario, every controller, set pressure dashed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    nrow = int(math.ceil(len(entries) / ncol))
    fig, axes = plt.subplots(nrow, ncol, figsize=(4.2 * ncol, 2.7 * nrow), squeeze=False)
    cmap = plt.get_cmap("tab20")
    colors = {n: cmap(i % 20) for i, n in enumerate(names)}
    for ax, e in zip(axes.ravel(), entries):
        z = e.focus_zone - 1
        t = e.scenario.time()
        for n in names:
            p = traces.get((n, e.name))
            if p is not None:
                ax.plot(t, kpa_to_psi(p[:, z]), lw=0.9, color=colors[n], label=n)
        ax.plot(t, kpa_to_psi(e.scenario.reference()[:, z]), "k--", lw=0.8)
        if e.t_event is not None:
            ax.axvline(e.t_event, color="0.4", lw=0.6, ls=":")
        ax.set_title(f"{e.name} (zone {e.focus_zone})", fontsize="small")
        ax.grid(alpha=0.3)
        ax.tick_params(labelsize="x-small")
    for ax in axes.ravel()[len(entries):]:
        ax.axis("off")
    for ax in axes[:, 0]:
        ax.set_ylabel("pressure [psi]", fontsize="small")
    for ax in axes[-1]:
        ax.set_xlabel("t [s]", fontsize="small")
    h, lab = axes.ravel()[0].get_legend_handles_labels()
    fig.legend(h, lab, loc="lower center", ncol=min(len(names), 6), fontsize="small", bbox_to_anchor=(0.5, -0.02))
    fig.suptitle("True pressure of each scenario's focus zone (dashed: set pressure; dotted: event)")
    fig.tight_layout(rect=(0, 0.04, 1, 0.98))
    return fig


def plot_heatmap(table):
    """Controllers x scenarios: primary metric over the scenario's best (log colour); n/a grey, inf black."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import LogNorm

    ctrl = list(dict.fromkeys(table["controller"]))
    scen = list(dict.fromkeys(table["scenario"]))
    M = np.full((len(ctrl), len(scen)), np.nan)
    for r in table.itertuples(index=False):
        v = getattr(r, r.primary_metric)
        M[ctrl.index(r.controller), scen.index(r.scenario)] = v
    fin_m = np.where(np.isfinite(M), M, np.inf)
    best = np.min(fin_m, axis=0)
    best = np.where(np.isfinite(best), best, np.nan)
    with np.errstate(invalid="ignore", divide="ignore"):
        R = M / best[None, :]
    fin = np.isfinite(R)
    vmax = max(2.0, float(np.nanmax(R[fin]))) if fin.any() else 2.0
    fig, ax = plt.subplots(figsize=(0.55 * len(scen) + 3.0, 0.38 * len(ctrl) + 2.2))
    ax.set_facecolor("0.85")
    im = ax.imshow(np.ma.masked_invalid(R), cmap="viridis_r", norm=LogNorm(vmin=1.0, vmax=vmax), aspect="auto")
    for i in range(len(ctrl)):
        for j in range(len(scen)):
            if np.isinf(M[i, j]):
                ax.add_patch(plt.Rectangle((j - 0.5, i - 0.5), 1, 1, color="black"))
                ax.text(j, i, "inf", ha="center", va="center", color="white", fontsize=6)
            elif np.isnan(M[i, j]):
                ax.text(j, i, "n/a", ha="center", va="center", color="0.3", fontsize=6)
            else:
                ax.text(j, i, f"{R[i, j]:.2g}", ha="center", va="center", fontsize=6,
                        color="white" if R[i, j] > vmax ** 0.5 else "black")
    ax.set_xticks(range(len(scen)), scen, rotation=60, ha="right", fontsize="x-small")
    ax.set_yticks(range(len(ctrl)), ctrl, fontsize="x-small")
    fig.colorbar(im, ax=ax, label="primary metric / best of the scenario")
    ax.set_title("Primary metric (response time, or IAE for recipe and events) relative to the best controller",
                 fontsize="small")
    fig.tight_layout()
    return fig


def _response_time_panel(ax, rts, infs, ypos, box, spec_s):
    """Box plots of the response times, the spec line, and the plants that never settle as red crosses."""
    ax.boxplot(rts, positions=ypos, **box)
    ax.axvline(spec_s, color="C3", ls="--", lw=1, label=f"spec {spec_s} s")
    finite = np.concatenate([r[np.isfinite(r)] for r in rts] + [np.array([spec_s])])
    xmax = 1.08 * float(finite.max())
    for y, n_inf in zip(ypos, infs):
        if n_inf:
            ax.plot([xmax], [y], "x", color="C3", ms=7)
            ax.annotate(f"{n_inf} unsettled", (xmax, y), xytext=(-4, 5), textcoords="offset points",
                        ha="right", fontsize="x-small", color="C3")
    ax.set_xlim(0, xmax * 1.03)
    ax.set_xlabel("response time [s] (max over stepped zones)")
    ax.legend(fontsize="x-small", loc="lower right")


def plot_robustness(df, path, *, title=None):
    """Write a PNG: response-time and steady-state-error distributions per controller, and the share meeting spec.

    Parameters
    ----------
    df : pandas.DataFrame
        A table of :func:`mimo_cmp.evaluation.montecarlo.run`.
    path : str or Path
        Output PNG file (its folder must exist).
    title : str, optional
        Figure title (default: the number of plants).

    Returns
    -------
    Path
        ``path``. Drawn with the Agg canvas directly (no pyplot state, no display needed). Box plots
        (whiskers 5-95 %) with the spec lines; plants that never settle are drawn as red crosses at
        the right edge of the response-time panel.
    """
    from pathlib import Path

    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from mimo_cmp.evaluation.montecarlo import (
        SPEC_RESPONSE_TIME_S,
        SPEC_SSE_PSI,
        summary,
    )

    summ = summary(df)
    names = list(summ["controller"])
    k = len(names)
    fig = Figure(figsize=(13.0, 1.2 + 0.38 * k))
    FigureCanvasAgg(fig)
    ax_rt, ax_e, ax_s = fig.subplots(1, 3, sharey=True, gridspec_kw={"width_ratios": [3, 3, 1.6]})
    ypos = np.arange(k)[::-1]
    rts, es, infs = [], [], []
    for name in names:
        g = df[df["controller"] == name]
        rt = g["response_time_s"].to_numpy(dtype=float)
        rts.append(rt[np.isfinite(rt)] if np.isfinite(rt).any() else np.array([np.nan]))
        infs.append(int(np.sum(~np.isfinite(rt))))
        es.append(np.maximum(g["sse_psi"].to_numpy(dtype=float), 1e-6))
    import matplotlib

    # ``vert`` is deprecated from Matplotlib 3.10 on, where ``orientation`` replaces it
    mpl = tuple(int(x) for x in matplotlib.__version__.split(".")[:2] if x.isdigit())
    horiz = {"orientation": "horizontal"} if mpl >= (3, 10) else {"vert": False}
    box = dict(whis=(5, 95), widths=0.6, showfliers=True, flierprops={"markersize": 2}, **horiz)
    _response_time_panel(ax_rt, rts, infs, ypos, box, SPEC_RESPONSE_TIME_S)
    ax_e.boxplot(es, positions=ypos, **box)
    ax_e.set_xscale("log")
    ax_e.axvline(SPEC_SSE_PSI, color="C3", ls="--", lw=1, label=f"spec {SPEC_SSE_PSI} psi")
    ax_e.set_xlabel("steady-state error [psi] (max over zones, last 1 s)")
    ax_e.legend(fontsize="x-small", loc="lower right")
    share = summ["share_meets_spec"].to_numpy()
    ax_s.barh(ypos, share, color=["C2" if s >= 0.999 else "C1" if s >= 0.9 else "C3" for s in share])
    for y, s, n in zip(ypos, share, summ["n_plants"]):
        ax_s.text(0.02, y, f"{s:.0%} of {n}", va="center", fontsize="x-small")
    ax_s.set_xlim(0, 1)
    ax_s.set_xlabel("share meeting spec")
    ax_rt.set_yticks(ypos)
    ax_rt.set_yticklabels(names, fontsize="small")
    for ax in (ax_rt, ax_e, ax_s):
        ax.grid(alpha=0.3, axis="x")
    n_req = int(df.attrs.get("n_plants", summ["n_plants"].max()))
    fig.suptitle(title or f"Monte Carlo over plant uncertainty: {n_req} perturbed heads per controller "
                          f"(spec: response < {SPEC_RESPONSE_TIME_S} s and sse < {SPEC_SSE_PSI} psi)",
                 fontsize="medium")
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=120)
    return path


def plot_profiles(results, table):
    """Profile-step responses (measured, psi), one panel per controller (``results``: name -> single-run SimResult)."""
    import matplotlib.pyplot as plt

    from mimo_cmp.tuning import PROFILE_FROM_PSI, PROFILE_PSI

    names = list(results)
    ncol = 3
    nrow = int(np.ceil(len(names) / ncol))
    fig, axes = plt.subplots(nrow, ncol, sharex=True, sharey=True, figsize=(4.0 * ncol, 2.6 * nrow))
    axes = np.atleast_1d(axes).ravel()
    for ax, name in zip(axes, names):
        res = results[name]
        for i in range(4):
            ax.plot(res.t, kpa_to_psi(res.y[:, i]), lw=0.9, label=f"zone {i + 1}")
            ax.plot(res.t, kpa_to_psi(res.r[:, i]), lw=0.6, ls="--", color="0.5")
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
