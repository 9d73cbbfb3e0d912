"""The wafer-level judgement: the tables of the ``wafer`` study (``docs/wafer.md``).

(a) the surface pressure with every chamber at 1 psi (the paper's Fig. 13 counterpart),
(b) single-wafer profile control on the incoming shapes (least squares, truncated SVD, QP),
(c) the pad life under run-to-run control, and (d) the cascade: every registered controller
as the inner pressure loop, scored at the wafer (removal error and WIWNU). The models are in
:mod:`mimo_cmp.wafer`; this module builds the registered controllers (designed on the design
head, judged on the truth) and the tables.
"""

from __future__ import annotations

import time
from dataclasses import replace

import numpy as np

from mimo_cmp import validation as val
from mimo_cmp.plants.params import Plant
from mimo_cmp.registry import REGISTRY, design_head
from mimo_cmp.units import kpa_to_psi, psi_to_kpa
from mimo_cmp.wafer import cascade as cc
from mimo_cmp.wafer import profile as pf
from mimo_cmp.wafer import r2r
from mimo_cmp.wafer.metrology import MetrologyGrid
from mimo_cmp.wafer.removal import PrestonModel
from mimo_cmp.wafer.surface import SurfaceModel

#: Wafers of the start-up transient left out of the pad-life figures.
TRANSIENT = 25
#: Controllers of the cascade with --quick (the full run uses the whole registry).
QUICK_CONTROLLERS = ("pi_paper_t2", "lqi", "mpc_daqp")
#: Inner controllers of the learning experiment (cheap ones of three kinds), and with --quick.
LEARNING_CONTROLLERS = ("pi_paper_t2", "lqi", "mpc_daqp")
QUICK_LEARNING_CONTROLLERS = ("pi_paper_t2",)
#: Wafers of the learning experiment (default, --quick).
LEARNING_WAFERS, QUICK_LEARNING_WAFERS = 12, 6
#: Acceptance bound on the mean removal error after the transient, % of target.
ERROR_BOUND_PCT = 2.0
#: Amplitude of the single-wafer incoming shapes, nm (on 1000 nm).
SHAPE_AMPLITUDE_NM = 20.0
#: Seed offsets of the parts (the study's --seed is added).
SEED_PAD, SEED_CASCADE = 0, 1000


# --- (a) the Fig. 13 counterpart -------------------------------------------------------------------------------

def surface_table(surface=None, p_psi=1.0):
    """Non-uniformity of the surface pressure at ``p_psi`` in every chamber, by model term.

    Returns
    -------
    table : pandas.DataFrame
        One row per variant (full model, without wall gaps, without the edge term, neither).
    profile : pandas.DataFrame
        The full model's radial profile on a 0.5 mm grid.
    """
    import pandas as pd

    surface = SurfaceModel() if surface is None else surface
    p = np.full(4, psi_to_kpa(p_psi))
    grid = MetrologyGrid.equal_area(wafer_radius_mm=surface.geometry.wafer_radius_mm,
                                    edge_exclusion_mm=surface.geometry.edge_exclusion_mm)
    polar = MetrologyGrid.polar49(wafer_radius_mm=surface.geometry.wafer_radius_mm,
                                  edge_exclusion_mm=surface.geometry.edge_exclusion_mm)
    fine = np.linspace(0.0, surface.geometry.measured_radius_mm, 2941)
    rows = []
    variants = {"full model": surface, "no wall gaps": replace(surface, wall_gap_mm=0.0),
                "no edge term": replace(surface, edge_gain=0.0),
                "neither": replace(surface, wall_gap_mm=0.0, edge_gain=0.0)}
    for name, s in variants.items():
        pf_ = s.pressure(p, fine)
        rows.append({"variant": name, "chambers_psi": p_psi,
                     "wiwnu_pct": float(grid.wiwnu(s.pressure(p, grid.radii_mm))),
                     "wiwnu_polar49_pct": float(polar.wiwnu(s.pressure(p, polar.radii_mm))),
                     "min_psi": kpa_to_psi(float(pf_.min())), "max_psi": kpa_to_psi(float(pf_.max())),
                     "range_pct": 100.0 * float(pf_.max() - pf_.min()) / float(p[0]),
                     "at_exclusion_psi": kpa_to_psi(float(s.pressure(p, [surface.geometry.measured_radius_mm])[0])),
                     "at_edge_psi": kpa_to_psi(float(s.pressure(p, [surface.geometry.wafer_radius_mm])[0]))})
    r = np.linspace(0.0, surface.geometry.wafer_radius_mm, 301)
    prof = pd.DataFrame({"r_mm": r, "zone": surface.geometry.zone_of(r) + 1,
                         "surface_psi": kpa_to_psi(surface.pressure(p, r))})
    return pd.DataFrame(rows), prof


# --- (b) single-wafer profile control ----------------------------------------------------------------------------

def profile_tables(model=None, grid=None, *, final_nm=r2r.FINAL_NM, amplitude_nm=SHAPE_AMPLITUDE_NM):
    """Single-wafer profile control on the four shapes, the map's SVD and the flagged targets.

    Returns
    -------
    table : pandas.DataFrame
        One row per (shape, method).
    wiwnu_table : pandas.DataFrame
        WIWNU after the polish, one row per shape, one column per method.
    svd_table : pandas.DataFrame
        Singular values and pressure directions.
    flagged : pandas.DataFrame
        Targets the zones cannot reach and what the QP answers.
    posts : dict shape -> dict method -> (N,) post thickness (for the figure)
    msvd : MapSVD
    """
    import pandas as pd

    model = PrestonModel() if model is None else model
    grid = MetrologyGrid.equal_area() if grid is None else grid
    plan = cc.long_polish()
    A = model.rate_matrix(grid.radii_mm)
    limits = pf.PressureLimits()
    shapes = pf.incoming_shapes(grid.radii_mm, mean_nm=plan.incoming_nm, amplitude_nm=amplitude_nm,
                                wafer_radius_mm=grid.wafer_radius_mm)
    rows, posts = [], {}
    for name, inc in shapes.items():
        target, flags = pf.removal_target(inc, final_nm, grid.n)
        prob = plan.problem(A, np.zeros(grid.n), target, grid.weights, limits=limits, smoothness=pf.SMOOTHNESS,
                            flags=flags)
        sols = {"uniform": pf.evaluate(prob, pf.uniform_pressure(prob), "uniform"), "ls": pf.solve_ls(prob),
                "svd_k4": pf.solve_tsvd(prob, rank=4), "svd_k3": pf.solve_tsvd(prob, rank=3), "qp": pf.solve_qp(prob)}
        posts[name] = {"incoming": inc}
        for method, sol in sols.items():
            post = inc - sol.removal_nm
            posts[name][method] = post
            rows.append({"shape": name, "method": method, "wiwnu_incoming_pct": float(grid.wiwnu(inc)),
                         "wiwnu_after_pct": float(grid.wiwnu(post)),
                         "removal_error_pct": 100.0 * float(grid.weights @ sol.residual_nm)
                         / float(grid.weights @ target),
                         "rms_residual_nm": sol.rms_residual_nm, "objective_nm2": sol.objective,
                         **{f"p{i + 1}_psi": float(sol.pressures_psi[i]) for i in range(4)},
                         "status": sol.status, "reachable": sol.reachable, "flags": "; ".join(sol.flags)})
    msvd = pf.map_svd(A * plan.recipe(np.zeros(4)).dose_weights()[0], grid.weights)
    svd_table = pd.DataFrame({"direction": np.arange(1, 5), "sigma_nm_per_kpa": msvd.sigma,
                              "sigma_over_sigma1": msvd.sigma / msvd.sigma[0],
                              **{f"v_zone{i + 1}": msvd.V[i] for i in range(4)}})
    # targets the zones cannot reach
    flat = np.full(grid.n, plan.incoming_nm)
    cases = {
        "final thicker than incoming at the edge": (flat, np.where(grid.radii_mm > 140.0, 1010.0, final_nm)),
        "step of 40 nm at 60 mm (inside zone 1)": (flat + np.where(grid.radii_mm < 60.0, 40.0, 0.0), final_nm),
        "remove 1100 nm in 60 s (above 3 psi)": (flat + 600.0, final_nm),
    }
    frows = []
    for name, (inc, fin) in cases.items():
        target, flags = pf.removal_target(inc, fin, grid.n)
        prob = plan.problem(A, np.zeros(grid.n), target, grid.weights, limits=limits, smoothness=pf.SMOOTHNESS,
                            flags=flags)
        for method, sol in (("ls", pf.solve_ls(prob)), ("qp", pf.solve_qp(prob))):
            frows.append({"case": name, "method": method, "status": sol.status, "reachable": sol.reachable,
                          "rms_residual_nm": sol.rms_residual_nm,
                          **{f"p{i + 1}_psi": float(sol.pressures_psi[i]) for i in range(4)},
                          "flags": "; ".join(sol.flags)})
    table = pd.DataFrame(rows)
    wiwnu_table = table.pivot(index="shape", columns="method", values="wiwnu_after_pct")[list(sols)]
    wiwnu_table.insert(0, "incoming", table.groupby("shape")["wiwnu_incoming_pct"].first())
    wiwnu_table = wiwnu_table.loc[list(shapes)].reset_index()
    return table, wiwnu_table, svd_table, pd.DataFrame(frows), posts, msvd


# --- (c) the pad life -----------------------------------------------------------------------------------------------

def pad_life(*, n_wafers=300, replicates=5, seed=0, process=None, log=None):
    """Every run-to-run controller over ``replicates`` seeded pad lives.

    Returns
    -------
    per_wafer : pandas.DataFrame
        Replicate 0, one row per (controller, wafer).
    summary : pandas.DataFrame
        One row per controller: figures after :data:`TRANSIENT` wafers, mean and worst over the
        replicates, and the acceptance checks.
    first : dict name -> PadLifeResult
        Replicate 0 (for the figure).
    realisation : ProcessRealisation
        Replicate 0's process.
    """
    import pandas as pd

    process = r2r.WaferProcess() if process is None else process
    t_eff = float(cc.long_polish().recipe(np.zeros(4)).dose_weights()[0])
    per_rep = []
    first, real0 = None, None
    for rep in range(replicates):
        real = process.realise(n_wafers, seed + rep)
        ctrls = r2r.default_controllers(process.rate_map, process)
        res = {name: r2r.run_pad_life(process, real, c, effective_time_s=t_eff) for name, c in ctrls.items()}
        per_rep.append({name: rr.summary(TRANSIENT) for name, rr in res.items()})
        if rep == 0:
            first, real0 = res, real
        if log is not None:
            log(rep + 1, replicates, "pad lives")
    rows = []
    uses_log = {n: c.uses_maintenance_log for n, c in r2r.default_controllers(process.rate_map, process).items()}
    for name in first:
        s = [pr[name] for pr in per_rep]
        none = [pr["none"] for pr in per_rep]
        row = {"controller": name, "maintenance_log": uses_log[name]}
        for key in ("mean_error_pct", "mean_abs_error_pct", "rms_error_pct", "max_abs_error_pct", "mean_wiwnu_pct",
                    "max_wiwnu_pct"):
            v = np.array([x[key] for x in s])
            row[key] = float(np.mean(v))
            row[f"worst_{key}"] = float(v[np.argmax(np.abs(v))])
        row["n_flagged"] = int(sum(x["n_flagged"] for x in s))
        row["within_2pct_every_replicate"] = bool(all(abs(x["mean_error_pct"]) <= ERROR_BOUND_PCT and
                                                      x["mean_abs_error_pct"] <= ERROR_BOUND_PCT for x in s))
        row["beats_none_error_every_replicate"] = bool(all(x["mean_abs_error_pct"] < y["mean_abs_error_pct"]
                                                           for x, y in zip(s, none))) if name != "none" else False
        row["beats_none_wiwnu_every_replicate"] = bool(all(x["mean_wiwnu_pct"] < y["mean_wiwnu_pct"]
                                                           for x, y in zip(s, none))) if name != "none" else False
        rows.append(row)
    summary = pd.DataFrame(rows)
    summary.insert(1, "n_replicates", replicates)
    summary.insert(2, "wafers_after_transient", n_wafers - TRANSIENT)
    prow = []
    for name, rr in first.items():
        for k in range(n_wafers):
            prow.append({"controller": name, "wafer": k, "pad_age": int(real0.age[k]),
                         "conditioned": bool(real0.conditioned[k]), "removal_error_pct": float(rr.removal_error_pct[k]),
                         "wiwnu_pct": float(rr.wiwnu_pct[k]),
                         **{f"p{i + 1}_psi": float(kpa_to_psi(rr.pressures_kpa[k, i])) for i in range(4)},
                         "flagged": bool(rr.flagged[k])})
    return pd.DataFrame(prow), summary, first, real0


# --- (d) the cascade -------------------------------------------------------------------------------------------------

def controller_factories(names, design, dt=0.01, *, dp_max_kpa=None) -> dict:
    """Inner controllers of the cascade: name -> factory (``() -> Controller``), from the registry.

    Parameters
    ----------
    names : sequence of str
        Registry names (:data:`mimo_cmp.registry.REGISTRY`).
    design : Plant
        Design head (:func:`mimo_cmp.registry.design_head` of the truth).
    dt : float, s
    dp_max_kpa : float, kPa, optional
        Largest wall difference the recipes ask for. Controllers that take a wall limit (the
        MPC family) get it when it exceeds their own, as the comparison tells them the
        allowance they are judged on; the profile QP keeps recipes inside the MPCs' default
        0.5 psi, so by default nothing is overridden.

    Returns
    -------
    dict
        Lazy: a controller is designed when its factory is called. Supervised variants are one
        line each here once the safety supervisor exists (it wraps any controller behind the
        same contract), e.g. ``f[f"supervised({n})"] = lambda n=n: supervised(f[n]())``.
    """
    from mimo_cmp.registry import make, supports_overrides

    names = val.names("names", names, REGISTRY, what="controller")

    def factory(name):
        def build():
            ctrl = make(name, design, dt)
            if dp_max_kpa is not None and supports_overrides(name):
                own = getattr(getattr(ctrl, "settings", None), "dp_max", None)
                if own is not None and dp_max_kpa > own + 1e-9:
                    return make(name, design, dt, dp_max=float(dp_max_kpa))
            return ctrl

        build.__name__ = f"make_{name}"
        return build

    return {n: factory(n) for n in names}


def cascade_process(plan):
    """The process of a recipe family: the pad-life process with the film scaled to its incoming thickness."""
    s = plan.incoming_nm / r2r.IncomingFilm().mean_nm
    base = r2r.IncomingFilm()
    film = r2r.IncomingFilm(mean_nm=plan.incoming_nm, wafer_std=base.wafer_std, bowl_nm=base.bowl_nm * s,
                            bowl_std_nm=base.bowl_std_nm * s, edge_std_nm=base.edge_std_nm * s)
    return r2r.WaferProcess(film=film)


def cascade(names, *, truth=None, n_wafers=3, seed=0, log=None, factories=None):
    """Every inner controller through the cascade on the long and the short polish.

    Parameters
    ----------
    names : sequence of str
        Inner controllers (keys of ``factories``; default factories: the registry).
    truth : Plant, optional
    n_wafers : int
        Wafers per recipe family (the same wafers for every controller).
    seed : int
    log : callable, optional
        ``log(message)``.
    factories : dict name -> factory, optional
        Default :func:`controller_factories` on ``design_head(truth)``.

    Returns
    -------
    table : pandas.DataFrame
        One row per (polish, controller), the ideal inner loop first.
    ranking : pandas.DataFrame
        Per polish: rank correlations between the pressure-level IAE and the wafer-level
        figures, and what the spread means against the process's own variation.
    per_wafer : pandas.DataFrame
    wall_times : dict
        Seconds per (polish, controller) (not reproducible: for the manifest).
    """
    import pandas as pd
    from scipy.stats import kendalltau, spearmanr

    truth = Plant.default() if truth is None else truth
    if factories is None:
        factories = controller_factories(names, design_head(truth))
    rows, wrows, rank_rows, times = [], [], [], {}
    for j, plan in enumerate((cc.long_polish(), cc.short_polish())):
        process = cascade_process(plan)
        real = process.realise(n_wafers, seed + SEED_CASCADE + j)
        kf = lambda: r2r.KalmanGains(process.rate_map, r_site_nm=np.sqrt(2.0) * process.grid.noise_nm,  # noqa: E731
                                     rate_noise=process.pad.rate_noise)
        sim_seed = seed + 10_000 * (j + 1)
        results = {"ideal": cc.run_cascade(None, kf(), process, real, plan, truth=truth, seed=sim_seed, name="ideal")}
        for name in names:
            t0 = time.perf_counter()
            results[name] = cc.run_cascade(factories[name], kf(), process, real, plan, truth=truth, seed=sim_seed,
                                           name=name)
            times[f"{plan.name}/{name}"] = round(time.perf_counter() - t0, 2)
            if log is not None:
                log(f"  {plan.name} polish, {name}: {times[f'{plan.name}/{name}']:.1f} s")
        ideal = results["ideal"]
        for name, res in results.items():
            d_err = res.removal_error_pct - ideal.removal_error_pct
            d_wiw = res.wiwnu_pct - ideal.wiwnu_pct
            rows.append({"polish": plan.name, "controller": name, "n_wafers": n_wafers,
                         "removal_error_pct": float(np.mean(res.removal_error_pct)),
                         "abs_removal_error_pct": float(np.mean(np.abs(res.removal_error_pct))),
                         "wiwnu_pct": float(np.mean(res.wiwnu_pct)),
                         "removal_error_vs_ideal_pct": float(np.mean(d_err)),
                         "max_abs_removal_error_vs_ideal_pct": float(np.max(np.abs(d_err))),
                         "wiwnu_vs_ideal_pct": float(np.mean(d_wiw)),
                         "dose_error_mean_pct": float(np.mean(res.dose_error_pct)),
                         "dose_error_max_abs_pct": float(np.max(np.abs(res.dose_error_pct))),
                         "dose_error_spread_pct": float(np.mean(np.ptp(res.dose_error_pct, axis=1))),
                         "iae_psi_s": float(np.mean(res.iae_psi_s)) if name != "ideal" else 0.0,
                         "wall_peak_psi": float(np.max(res.wall_peak_psi)) if name != "ideal" else float("nan"),
                         "extended_windows": int(np.sum(res.extended)), "unsettled_windows": int(np.sum(res.unsettled)),
                         "flagged_recipes": int(np.sum(res.flagged))})
            for k in range(n_wafers):
                wrows.append({"polish": plan.name, "controller": name, "wafer": k,
                              "removal_error_pct": float(res.removal_error_pct[k]),
                              "wiwnu_pct": float(res.wiwnu_pct[k]),
                              "removal_error_vs_ideal_pct": float(d_err[k]), "wiwnu_vs_ideal_pct": float(d_wiw[k]),
                              **{f"dose_error_zone{i + 1}_pct": float(res.dose_error_pct[k, i]) for i in range(4)},
                              "iae_psi_s": float(res.iae_psi_s[k]),
                              **{f"s{s_ + 1}_p{i + 1}_psi": float(kpa_to_psi(res.pressures_kpa[k, s_, i]))
                                 for s_ in range(res.pressures_kpa.shape[1]) for i in range(4)}})
        sub = pd.DataFrame([r for r in rows if r["polish"] == plan.name and r["controller"] != "ideal"])
        if len(sub) >= 3:
            iae = sub["iae_psi_s"].to_numpy()
            e = np.abs(sub["removal_error_vs_ideal_pct"].to_numpy())
            w = sub["wiwnu_vs_ideal_pct"].to_numpy()
            rho_e = float(spearmanr(iae, e).statistic)
            rho_w = float(spearmanr(iae, w).statistic)
            tau_e = float(kendalltau(iae, e).statistic)
            process_sd = float(np.std(ideal.removal_error_pct)) if n_wafers > 1 else float("nan")
            best_p = sub.loc[sub["iae_psi_s"].idxmin(), "controller"]
            best_w = sub.loc[sub["removal_error_vs_ideal_pct"].abs().idxmin(), "controller"]
            worst_w = sub.loc[sub["removal_error_vs_ideal_pct"].abs().idxmax(), "controller"]
            rank_rows.append({"polish": plan.name, "n_controllers": len(sub),
                              "spearman_iae_vs_abs_error_change": rho_e, "kendall_iae_vs_abs_error_change": tau_e,
                              "spearman_iae_vs_wiwnu_change": rho_w,
                              "best_at_pressure": best_p, "closest_to_ideal_at_wafer": best_w,
                              "farthest_from_ideal_at_wafer": worst_w,
                              "spread_removal_error_pct": float(np.ptp(sub["removal_error_pct"])),
                              "max_abs_effect_removal_pct": float(sub["removal_error_vs_ideal_pct"].abs().max()),
                              "max_abs_effect_wiwnu_pct": float(sub["wiwnu_vs_ideal_pct"].abs().max()),
                              "spread_wiwnu_pct": float(np.ptp(sub["wiwnu_pct"])),
                              "ideal_wafer_to_wafer_sd_pct": process_sd,
                              "ranking_survives": bool(rho_e >= 0.5)})
    return pd.DataFrame(rows), pd.DataFrame(rank_rows), pd.DataFrame(wrows), times


def cascade_learning(names, *, truth=None, n_wafers=LEARNING_WAFERS, seed=0, factories=None):
    """Does the run-to-run loop absorb what the inner loop does to the wafer? (short polish).

    Every inner controller ``names`` (and the ideal loop) polishes ``n_wafers`` wafers of the
    short polish under two outer loops in lockstep: the Kalman filter (feedback) and feed-forward
    alone (no feedback). The paired difference to the ideal inner loop under the same outer loop
    is the inner loop's effect at the wafer.

    Returns
    -------
    table : pandas.DataFrame
        Per (controller, outer loop): that effect before the first measurement arrives (the
        first ``delay + 1`` wafers) and over the second half of the wafers, and the mean
        ``|removal error|`` there.
    per_wafer : pandas.DataFrame
    """
    import pandas as pd

    truth = Plant.default() if truth is None else truth
    if factories is None:
        factories = controller_factories(names, design_head(truth))
    plan = cc.short_polish()
    process = cascade_process(plan)
    real = process.realise(n_wafers, seed + SEED_CASCADE + 7)

    def loops():
        return {"kalman": r2r.KalmanGains(process.rate_map, r_site_nm=np.sqrt(2.0) * process.grid.noise_nm,
                                          rate_noise=process.pad.rate_noise),
                "feedforward": r2r.FeedForward(process.rate_map)}

    sim_seed = seed + 30_000
    ideal = cc.run_cascades(None, loops(), process, real, plan, truth=truth, seed=sim_seed)
    first = real.delay + 1
    half = n_wafers // 2
    rows, wrows = [], []
    for name in names:
        res = cc.run_cascades(factories[name], loops(), process, real, plan, truth=truth, seed=sim_seed, name=name)
        for loop, r in res.items():
            d = r.removal_error_pct - ideal[loop].removal_error_pct
            rows.append({"controller": name, "outer_loop": loop, "n_wafers": n_wafers,
                         "effect_first_wafers_pct": float(np.mean(d[:first])),
                         "effect_second_half_pct": float(np.mean(d[half:])),
                         "abs_error_second_half_pct": float(np.mean(np.abs(r.removal_error_pct[half:]))),
                         "ideal_abs_error_second_half_pct":
                             float(np.mean(np.abs(ideal[loop].removal_error_pct[half:]))),
                         "wiwnu_second_half_pct": float(np.mean(r.wiwnu_pct[half:]))})
            for k in range(n_wafers):
                wrows.append({"controller": name, "outer_loop": loop, "wafer": k,
                              "removal_error_pct": float(r.removal_error_pct[k]),
                              "ideal_removal_error_pct": float(ideal[loop].removal_error_pct[k]),
                              "effect_pct": float(d[k])})
    return pd.DataFrame(rows), pd.DataFrame(wrows)


# --- the study -----------------------------------------------------------------------------------------------

