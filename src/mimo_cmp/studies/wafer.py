"""The wafer-level layer (issue 14): surface pressure, profile control, run to run, the cascade.

Four parts, all on the models of :mod:`mimo_cmp.wafer` (``docs/wafer.md``):

(a) Fig. 13 counterpart
    The wafer-surface pressure with all four chambers at 1 psi (the paper's Tekscan
    measurement): map, radial profile and its non-uniformity, with the contribution of the
    wall gaps and of the edge term separated.
(b) Single-wafer profile control
    Four incoming shapes (centre fast, edge fast, W, M) polished 1000 -> 500 nm by the 60 s
    bulk recipe: WIWNU before and after for a uniform recipe, least squares, the truncated SVD
    (full rank and without the weakest direction) and the constrained QP; the singular values
    and directions of the N x 4 map; three targets the zones cannot reach, flagged.
(c) Pad life
    ``--pad-wafers`` (300) wafers with pad wear and conditioning, incoming-film variation,
    metrology noise and a one-wafer metrology delay, for no control, EWMA, double EWMA, its
    age-based variant and the Kalman filter; ``--replicates`` seeded pad lives; figures
    after the first :data:`TRANSIENT` wafers.
(d) The cascade
    Every registered controller (read from the registry at run time) as the inner pressure
    loop of the Kalman filter + profile QP outer loop, on the nonlinear head, for the long
    bulk polish and for a short polish with a profile change inside the recipe
    (``--cascade-wafers`` wafers each, the same wafers for every controller), beside the
    ideal inner loop: wafer-level removal error and WIWNU, their paired differences to the
    ideal loop, the pressure-level IAE of the same transients, and the rank correlation
    between the pressure-level and the wafer-level rankings. Then the learning experiment:
    three cheap inner controllers over :data:`LEARNING_WAFERS` wafers of the short polish,
    with the Kalman filter and with feed-forward alone, to see whether run to run absorbs
    the inner loop's effect.

Determinism: every table is a function of ``--seed`` (seeded processes, common random
numbers, deterministic designs and solvers); wall times go to the manifest only.
"""

from __future__ import annotations

import time

import numpy as np

from mimo_cmp import validation as val
from mimo_cmp.evaluation.wafer import (
    ERROR_BOUND_PCT,
    LEARNING_CONTROLLERS,
    LEARNING_WAFERS,
    QUICK_CONTROLLERS,
    QUICK_LEARNING_CONTROLLERS,
    QUICK_LEARNING_WAFERS,
    SEED_CASCADE,
    SEED_PAD,
    TRANSIENT,
    cascade,
    cascade_learning,
    controller_factories,
    pad_life,
    profile_tables,
    surface_table,
)
from mimo_cmp.plants.params import Plant
from mimo_cmp.registry import REGISTRY, design_head
from mimo_cmp.units import psi_to_kpa
from mimo_cmp.wafer import cascade as cc
from mimo_cmp.wafer import plotting, r2r
from mimo_cmp.wafer import profile as pf
from mimo_cmp.wafer.metrology import MetrologyGrid
from mimo_cmp.wafer.removal import PrestonModel

DESCRIPTION = ("Wafer level: surface pressure at 1 psi (Fig. 13), profile control (LS, SVD, QP), run to run over a "
               "pad life (EWMA, double EWMA, Kalman), every controller in the cascade scored at the wafer")


def add_arguments(parser):
    from mimo_cmp.studies.options import int_at_least, positive_int

    parser.add_argument("--params", default=None, help="plant parameter TOML file (default: the calibrated default)")
    parser.add_argument("--pad-wafers", type=int_at_least(TRANSIENT + 1, f"larger-than-{TRANSIENT}"), default=300,
                        metavar="N",
                        help=f"wafers per pad life (default 300; more than the {TRANSIENT}-wafer transient)")
    parser.add_argument("--replicates", type=positive_int, default=None, metavar="N",
                        help="seeded pad lives (default 5, 1 with --quick)")
    parser.add_argument("--cascade-wafers", type=positive_int, default=2, metavar="N",
                        help="wafers per polish in the cascade of every controller (default 2)")
    parser.add_argument("--controllers", nargs="+", default=None, metavar="NAME", choices=list(REGISTRY),
                        help="inner controllers of the cascade (default: every registered controller; "
                             f"--quick: {', '.join(QUICK_CONTROLLERS)})")


def cascade_controllers(quick=False, requested=None) -> list:
    """Inner controllers of the cascade: ``requested``, else every registered one (read now), else the quick few."""
    if requested is not None:
        return val.names("--controllers", requested, REGISTRY, what="controller")
    return list(QUICK_CONTROLLERS) if quick else list(REGISTRY)


def run(ctx, args):
    truth = Plant.default() if getattr(args, "params", None) is None else Plant.from_toml(args.params)
    quick = ctx.quick
    names = cascade_controllers(quick, args.controllers)
    replicates = args.replicates or (1 if quick else 5)
    n_casc = args.cascade_wafers
    pad_wafers = args.pad_wafers
    model = PrestonModel()
    grid = MetrologyGrid.equal_area()
    process = r2r.WaferProcess(model=model, grid=grid)
    timing = {}

    # (a)
    t0 = time.perf_counter()
    surf, prof = surface_table(model.surface)
    ctx.write_table("surface_fig13", surf, title="(a) Surface pressure with every chamber at 1 psi (Fig. 13 "
                    "counterpart): non-uniformity inside the 3 mm edge exclusion")
    ctx.write_table("surface_profile", prof, echo=False)
    ctx.save_figure(plotting.plot_surface(model.surface, np.full(4, psi_to_kpa(1.0)),
                                          title="Wafer surface pressure, all chambers at 1 psi"), "surface_fig13")
    timing["surface_s"] = time.perf_counter() - t0

    # (b)
    t0 = time.perf_counter()
    table_b, wiwnu_b, svd_b, flagged_b, posts, msvd = profile_tables(model, grid)
    ctx.write_table("profile_control", table_b, title="(b) Single-wafer profile control, 1000 -> 500 nm in the 60 s "
                    "bulk recipe: WIWNU of the post-polish thickness", echo=False)
    ctx.write_table("profile_wiwnu", wiwnu_b, title="(b) WIWNU [%] of the incoming film and of the 500 nm film "
                    "after the polish, by method")
    ctx.write_table("map_svd", svd_b, title="(b) Singular values and pressure directions of the 49 x 4 map "
                    "(60 s recipe, area-weighted)")
    ctx.write_table("profile_flagged", flagged_b, title="(b) Targets the zones cannot reach: flagged, closest "
                    "achievable answers", echo=False)
    ctx.save_figure(plotting.plot_profile_control(grid.radii_mm, posts, final_nm=r2r.FINAL_NM), "profile_control")
    ctx.save_figure(plotting.plot_svd_directions(grid.radii_mm, msvd), "map_svd")
    timing["profile_s"] = time.perf_counter() - t0

    # (c)
    t0 = time.perf_counter()
    per_wafer, summary, first, real0 = pad_life(n_wafers=pad_wafers, replicates=replicates, seed=ctx.seed + SEED_PAD,
                                                process=process, log=ctx.progress)
    ctx.write_table("pad_life", per_wafer, echo=False)
    ctx.write_table("pad_life_summary", summary, title=f"(c) Pad life of {pad_wafers} wafers, {replicates} seeded "
                    f"replicate(s), figures after the first {TRANSIENT} wafers")
    ctx.save_figure(plotting.plot_pad_life(first, conditioned=real0.conditioned, transient=TRANSIENT), "pad_life")
    timing["pad_life_s"] = time.perf_counter() - t0

    # (d)
    t0 = time.perf_counter()
    design = design_head(truth)
    factories = controller_factories(names, design)
    t_design = {}
    for k, name in enumerate(names, 1):  # design every controller first (tuning is cached for the session)
        ctx.progress(k, len(names), f"designing {name}")
        t1 = time.perf_counter()
        ctrl = factories[name]()
        t_design[name] = round(time.perf_counter() - t1, 2)
        factories[name] = (lambda c: (lambda: c))(ctrl)
    timing["design_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    table_d, rank_d, wafers_d, times_d = cascade(names, truth=truth, n_wafers=n_casc, seed=ctx.seed, log=ctx.log,
                                                 factories=factories)
    timing["cascade_s"] = time.perf_counter() - t0
    ctx.write_table("cascade", table_d, title=f"(d) The cascade: every inner controller, {n_casc} wafers per polish, "
                    "wafer-level figures and their paired differences to the ideal inner loop")
    ctx.write_table("cascade_ranking", rank_d, title="(d) Does the pressure-level ranking survive at the wafer?")
    ctx.write_table("cascade_wafers", wafers_d, echo=False)
    if len(table_d["controller"].unique()) > 1:
        ctx.save_figure(plotting.plot_cascade(table_d), "cascade")
    t0 = time.perf_counter()
    learn_names = [n for n in (QUICK_LEARNING_CONTROLLERS if quick else LEARNING_CONTROLLERS) if n in factories] or \
        names[:1]
    n_learn = QUICK_LEARNING_WAFERS if quick else LEARNING_WAFERS
    table_l, wafers_l = cascade_learning(learn_names, truth=truth, n_wafers=n_learn, seed=ctx.seed, factories=factories)
    timing["learning_s"] = time.perf_counter() - t0
    ctx.write_table("cascade_learning", table_l, title=f"(d) Short polish, {n_learn} wafers: the inner loop's effect "
                    "on the removal (against the ideal loop), with and without run-to-run feedback")
    ctx.write_table("cascade_learning_wafers", wafers_l, echo=False)
    ctx.save_figure(plotting.plot_learning(wafers_l), "cascade_learning")

    ctx.record(plant=truth.to_dict(), model=model.to_dict(), grid=grid.to_dict(), process=process.to_dict(),
               limits=pf.PressureLimits().to_dict(), smoothness=pf.SMOOTHNESS, qp_settings=pf.QP_SETTINGS,
               recipes={"long": cc.long_polish().to_dict(), "short": cc.short_polish().to_dict()},
               settle_window_s=cc.SETTLE_WINDOW_S, settle_tol_kpa=cc.SETTLE_TOL_KPA,
               max_window_s=cc.MAX_WINDOW_S, transient_wafers=TRANSIENT, pad_wafers=pad_wafers,
               replicates=replicates, cascade_wafers=n_casc, controllers=names,
               learning={"controllers": learn_names, "wafers": n_learn},
               r2r_controllers={n: c.hyperparameters() for n, c in r2r.default_controllers(process.rate_map,
                                                                                            process).items()},
               seeds={"pad_life": [ctx.seed + SEED_PAD + r for r in range(replicates)],
                      "cascade_process": [ctx.seed + SEED_CASCADE, ctx.seed + SEED_CASCADE + 1],
                      "cascade_noise_base": [ctx.seed + 10_000, ctx.seed + 20_000],
                      "learning_process": ctx.seed + SEED_CASCADE + 7, "learning_noise_base": ctx.seed + 30_000},
               wall_times_s={**{k: round(v, 2) for k, v in timing.items()}, "design": t_design, "cascade": times_d})
    checks = summary.set_index("controller")
    for name in ("dewma", "kalman"):
        if name in checks.index:
            ok = bool(checks.loc[name, "within_2pct_every_replicate"])
            ctx.log(f"{name}: mean removal error {checks.loc[name, 'mean_error_pct']:+.3f} %, mean |error| "
                    f"{checks.loc[name, 'mean_abs_error_pct']:.3f} % after {TRANSIENT} wafers "
                    f"(within {ERROR_BOUND_PCT:g} % on every replicate: {ok})")
    ctx.log("wall times: " + ", ".join(f"{k} {v:.1f} s" for k, v in timing.items()))
