"""Figures of the wafer layer (matplotlib is imported inside each function, never at import time)."""

from __future__ import annotations

import numpy as np

from mimo_cmp.units import kpa_to_psi

__all__ = ["plot_surface", "plot_profile_control", "plot_svd_directions", "plot_pad_life", "plot_cascade",
           "plot_learning"]


def plot_surface(surface, p_kpa, *, n=241, title=None):
    """The Fig. 13 counterpart: surface pressure map and radial profile at zone pressures ``p``.

    Parameters
    ----------
    surface : SurfaceModel
    p_kpa : (4,) array_like, kPa
    n : int
        Grid points per side of the map.
    title : str, optional

    Returns
    -------
    matplotlib Figure
    """
    import matplotlib.pyplot as plt

    geo = surface.geometry
    x, y, pm = surface.pressure_map(p_kpa, n=n)
    r = np.linspace(0.0, geo.wafer_radius_mm, 1501)
    pr = surface.pressure(p_kpa, r)
    fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(11, 4.4), gridspec_kw={"width_ratios": [1, 1.35]})
    im = ax0.imshow(kpa_to_psi(pm), extent=[x[0], x[-1], y[0], y[-1]], origin="lower", cmap="viridis")
    for b in geo.boundaries_mm:
        ax0.add_patch(plt.Circle((0, 0), b, fill=False, lw=0.6, ls="--", color="w"))
    ax0.add_patch(plt.Circle((0, 0), geo.measured_radius_mm, fill=False, lw=0.6, ls=":", color="k"))
    ax0.set_xlabel("x [mm]")
    ax0.set_ylabel("y [mm]")
    ax0.set_aspect("equal")
    fig.colorbar(im, ax=ax0, label="surface pressure [psi]", shrink=0.85)
    ax1.plot(r, kpa_to_psi(pr), lw=1.2, label="surface pressure")
    p = np.asarray(p_kpa, dtype=float)
    edges = geo.edges_mm
    for i in range(4):
        ax1.hlines(kpa_to_psi(p[i]), edges[i], edges[i + 1], colors="k", lw=0.8, ls="--",
                   label="chamber pressures" if i == 0 else None)
    for b in geo.boundaries_mm:
        ax1.axvline(b, color="0.6", lw=0.6)
    ax1.axvspan(geo.measured_radius_mm, geo.wafer_radius_mm, color="0.85", label="edge exclusion")
    ax1.set_xlabel("radius [mm]")
    ax1.set_ylabel("pressure [psi]")
    ax1.legend(fontsize="small", loc="upper left")
    if title:
        fig.suptitle(title, fontsize="medium")
    fig.tight_layout()
    return fig


def plot_profile_control(radii_mm, cases, *, final_nm=None):
    """Post-polish thickness of each incoming shape under each profile method.

    Parameters
    ----------
    radii_mm : (N,) array_like, mm
    cases : dict shape -> dict method -> (N,) post thickness, nm
        Include ``"incoming"`` (the incoming profile) and ``"uniform"`` (no profile control).
    final_nm : float, optional
        Target thickness (drawn).

    Returns
    -------
    matplotlib Figure
    """
    import matplotlib.pyplot as plt

    names = list(cases)
    fig, axes = plt.subplots(2, len(names), figsize=(3.2 * len(names), 5.6), sharex=True, squeeze=False)
    for j, name in enumerate(names):
        c = cases[name]
        axes[0, j].plot(radii_mm, c["incoming"], "k-", lw=1.2)
        axes[0, j].set_title(name, fontsize="medium")
        for m, v in c.items():
            if m == "incoming":
                continue
            axes[1, j].plot(radii_mm, v, lw=1.0, ls="--" if m == "uniform" else "-", label=m)
        if final_nm is not None:
            axes[1, j].axhline(final_nm, color="0.6", lw=0.6)
        axes[1, j].set_xlabel("radius [mm]")
    axes[0, 0].set_ylabel("incoming [nm]")
    axes[1, 0].set_ylabel("after polish [nm]")
    axes[1, 0].legend(fontsize="x-small")
    fig.tight_layout()
    return fig


def plot_svd_directions(radii_mm, msvd):
    """Singular values of the N x 4 map and the removal profile of each direction.

    Parameters
    ----------
    radii_mm : (N,) array_like, mm
    msvd : MapSVD

    Returns
    -------
    matplotlib Figure
    """
    import matplotlib.pyplot as plt

    fig, (ax0, ax1, ax2) = plt.subplots(1, 3, figsize=(13, 3.8), gridspec_kw={"width_ratios": [0.7, 1.5, 1]})
    k = np.arange(1, msvd.sigma.size + 1)
    ax0.bar(k, msvd.sigma, color="C0")
    ax0.set_xticks(k)
    ax0.set_xlabel("direction")
    ax0.set_ylabel("singular value [nm/kPa]")
    ax0.set_title(f"condition number {msvd.condition_number:.2f}", fontsize="medium")
    for i in range(msvd.sigma.size):
        s = msvd.shapes[:, i]
        ax1.plot(radii_mm, s / np.max(np.abs(s)), lw=1.2, label=f"{i + 1}: sigma {msvd.sigma[i]:.3g}")
    ax1.axhline(0, color="0.7", lw=0.5)
    ax1.set_xlabel("radius [mm]")
    ax1.set_ylabel("removal shape (normalised)")
    ax1.legend(fontsize="x-small")
    ax1.set_title("profile each direction corrects", fontsize="medium")
    im = ax2.imshow(msvd.V, cmap="RdBu_r", vmin=-1, vmax=1)
    ax2.set_xticks(range(4), [str(i) for i in k])
    ax2.set_yticks(range(4), [f"zone {i + 1}" for i in range(4)])
    ax2.set_xlabel("direction")
    ax2.set_title("pressure directions V", fontsize="medium")
    fig.colorbar(im, ax=ax2, shrink=0.8)
    fig.tight_layout()
    return fig


def plot_pad_life(results, *, conditioned=None, transient=None):
    """Removal error and WIWNU per wafer over a pad life, one line per controller.

    Parameters
    ----------
    results : dict name -> PadLifeResult
    conditioned : (n,) bool array_like, optional
        Conditioning before each wafer (drawn as vertical lines).
    transient : int, optional
        Wafers counted as the start-up transient (shaded).

    Returns
    -------
    matplotlib Figure
    """
    import matplotlib.pyplot as plt

    fig, (ax0, ax1) = plt.subplots(2, 1, figsize=(10, 6.5), sharex=True)
    for name, res in results.items():
        k = np.arange(res.removal_error_pct.size)
        ax0.plot(k, res.removal_error_pct, lw=0.9, label=name)
        ax1.plot(k, res.wiwnu_pct, lw=0.9, label=name)
    for ax in (ax0, ax1):
        if conditioned is not None:
            for c in np.flatnonzero(np.asarray(conditioned)):
                ax.axvline(c, color="0.8", lw=0.6, zorder=0)
        if transient:
            ax.axvspan(0, transient, color="0.93", zorder=0)
    ax0.axhspan(-2, 2, color="C2", alpha=0.08)
    ax0.axhline(0, color="k", lw=0.5)
    ax0.set_ylabel("removal error [% of target]")
    ax1.set_ylabel("WIWNU after polish [%]")
    ax1.set_xlabel("wafer")
    ax0.legend(fontsize="small", ncol=5)
    fig.tight_layout()
    return fig


def plot_cascade(table):
    """Wafer-level figures against the pressure-level IAE, one point per inner controller.

    Parameters
    ----------
    table : pandas.DataFrame
        The cascade table (columns ``polish``, ``controller``, ``iae_psi_s``,
        ``removal_error_vs_ideal_pct``, ``wiwnu_vs_ideal_pct``).

    Returns
    -------
    matplotlib Figure
    """
    import matplotlib.pyplot as plt

    polishes = list(dict.fromkeys(table["polish"]))
    fig, axes = plt.subplots(2, len(polishes), figsize=(6 * len(polishes), 7), squeeze=False)
    for j, pol in enumerate(polishes):
        t = table[(table["polish"] == pol) & (table["controller"] != "ideal")]
        for i, col in enumerate(("removal_error_vs_ideal_pct", "wiwnu_vs_ideal_pct")):
            ax = axes[i, j]
            ax.scatter(t["iae_psi_s"], t[col], s=14)
            for _, row in t.iterrows():
                ax.annotate(row["controller"], (row["iae_psi_s"], row[col]), fontsize=6, xytext=(2, 2),
                            textcoords="offset points")
            ax.axhline(0, color="0.7", lw=0.5)
            ax.set_xlabel("pressure IAE over the transients [psi s]")
            ax.set_ylabel(col.replace("_", " "))
            ax.set_title(f"{pol} polish", fontsize="medium")
    fig.tight_layout()
    return fig


def plot_learning(per_wafer):
    """The inner loop's effect on the removal per wafer, with and without run-to-run feedback.

    Parameters
    ----------
    per_wafer : pandas.DataFrame
        Columns ``controller``, ``outer_loop``, ``wafer``, ``effect_pct``.

    Returns
    -------
    matplotlib Figure
    """
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 4))
    styles = {"kalman": "-", "feedforward": "--"}
    for j, (name, g) in enumerate(per_wafer.groupby("controller", sort=False)):
        for loop, h in g.groupby("outer_loop", sort=False):
            ax.plot(h["wafer"], h["effect_pct"], styles.get(loop, ":"), color=f"C{j}", marker="o", ms=3,
                    label=f"{name}, {loop}")
    ax.axhline(0, color="k", lw=0.5)
    ax.set_xlabel("wafer")
    ax.set_ylabel("removal error minus the ideal loop's [%]")
    ax.legend(fontsize="small")
    fig.tight_layout()
    return fig
