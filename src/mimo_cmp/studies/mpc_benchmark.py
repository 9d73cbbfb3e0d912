"""MPC study: backend speed at N = 10, 20, 50, the real-time NMPC, and the differential-pressure scenario.

Speed. Every backend runs the same closed loop on the nonlinear plant with
noise: the linear MPC designed on the head linearised at the profile's end
point (15 states, valve lags included; 19 with the disturbance states),
through the differential-pressure scenario below followed by a set-pressure
change (:func:`speed_scenario`). Per step we record the wall time of the
solver call (``StepInfo.solve_time``: vector update + solve) and of the whole
controller step (estimator, targets, vectors, solve, checks). Median, p99
and max over the run, and the ratio of each median to OSQP's at the same N.
This is a benchmark, not a test: the numbers depend on the machine.

Real-time NMPC. :func:`~mimo_cmp.evaluation.mpc_speed.rti_table`: the real-time NMPC
(``nmpc_rti``), the converged NMPC (IPOPT) and the DAQP linear MPC at N = 20 on the same
scenarios in one run: wall and CPU time per step, the real-time NMPC's feedback phase (the
latency a real head sees) and preparation phase, and ratios. Then
:func:`~mimo_cmp.evaluation.mpc_speed.rti_qp_table`: the real-time NMPC's QPs replayed through
DAQP on its least-distance form (its choice), DAQP factorising itself, and OSQP on the
condensed QP, split into what can be done before the measurement and what cannot. And
:func:`~mimo_cmp.evaluation.mpc_speed.disturbance_model_table`: the real-time NMPC with the
input and with the output disturbance model on the comparison's disturbance scenarios, and
:func:`~mimo_cmp.evaluation.mpc_speed.estimator_tradeoff_table`: its filter's pressure process noise
and disturbance random walk swept, coupling on the single-chamber steps against the event IAE of the
disturbances; :func:`~mimo_cmp.evaluation.mpc_speed.estimator_adaptation_table`: the filter with and
without its adaptation over noise seeds 0-5 (``--adaptation-only`` runs that alone); and :func:`~mimo_cmp.evaluation.mpc_speed.move_blocking_table`: the real-time NMPC with its
default move blocking and with a command per sample on the comparison's steps and disturbances.

Differential pressure. From a vented head (0 psi) to the radial profile
(1.0, 1.4, 1.8, 1.8) psi: the final state respects the wall limit
``dp_max = 0.5 psi`` (largest final difference 0.4 psi), but under the
paper's PI the inner zones lag the outer ones and the transient difference
across wall (1,2) exceeds the limit. The MPC keeps it within the limit.
"""

from __future__ import annotations

from mimo_cmp.controllers.mpc import MPC
from mimo_cmp.evaluation.mpc_speed import (
    ADAPTATION_SEEDS,
    ADAPTATION_VARIANTS,
    BACKENDS,
    DP_MAX_KPA,
    ESTIMATOR_REFERENCES,
    HORIZONS,
    agreement_table,
    disturbance_model_table,
    dp_scenario,
    adaptation_summary,
    estimator_adaptation_table,
    estimator_tradeoff_table,
    dp_table,
    move_blocking_table,
    offset_free_table,
    osqp_cost_table,
    rti_qp_table,
    rti_table,
    speed_scenario,
    speed_table,
)
from mimo_cmp.plants.params import Plant
from mimo_cmp.studies.options import positive_int

DESCRIPTION = ("MPC: per-step solve time of each backend at N = 10, 20, 50; the real-time NMPC against the NMPC and "
               "the DAQP MPC; PI vs MPC on the wall-dp limit")


def add_arguments(parser):
    parser.add_argument("--horizons", type=positive_int, nargs="+", default=None, help="horizons N (default 10 20 50)")
    parser.add_argument("--backends", nargs="+", default=None,
                        help=f"backends (default {' '.join(BACKENDS)}); NAME/condensed or NAME/sparse forces the QP form, "
                             "NAME@KEY=VALUE,... overrides solver settings (e.g. osqp@lq_warm_start=false)")
    parser.add_argument("--speed-only", action="store_true", help="only the speed table")
    parser.add_argument("--rti-only", action="store_true",
                        help="only the real-time NMPC tables (against the NMPC and the DAQP MPC; its QP solvers)")
    parser.add_argument("--adaptation-only", action="store_true",
                        help="only the real-time NMPC's filter with and without its adaptation, over noise seeds 0-5")
    parser.add_argument("--rti-horizon", type=int, default=20, help="horizon of the real-time NMPC tables (default 20)")
    parser.add_argument("--osqp-costs", action="store_true",
                        help="also the OSQP cost breakdown (replay of the speed scenario's QPs, N = first horizon)")
    parser.add_argument("--design-model", choices=("linearised", "paper"), default="linearised",
                        help="design model of the speed table (default: the 15-state linearised head)")


def _adaptation(ctx, args, plant):
    """The real-time NMPC's filter with and without its adaptation over the noise seeds (about 3 minutes)."""
    from mimo_cmp.controllers.mpc.rti import RTINMPC

    N = getattr(args, "rti_horizon", 20)
    df = estimator_adaptation_table(plant, horizon=N, seeds=ADAPTATION_SEEDS, variants=ADAPTATION_VARIANTS)
    ctx.record(rti_adaptation={"seeds": list(ADAPTATION_SEEDS), "variants": ADAPTATION_VARIANTS,
                               "design_head": "mimo_cmp.registry.design_head(plant)",
                               "registered": {k: v for k, v in RTINMPC(horizon=N).hyperparameters().items()
                                              if k != "head"},
                               "references": list(ESTIMATOR_REFERENCES)})
    ctx.write_table("rti_adaptation", df,
                    title=f"The real-time NMPC (N = {N}) with and without its filter's adaptation, the paper's PI and "
                          "LQI, over noise seeds: coupling peak (psi) on the single-chamber steps, event IAE (psi s) "
                          "on the disturbances, ratios to the PI's and to the better reference's")
    ctx.write_table("rti_adaptation_summary", adaptation_summary(df),
                    title="Over every seed: coupling over the PI's (median, max, steps above it) and the largest event "
                          "IAE over the better reference's, per variant")


def _rti(ctx, args, plant, duration):
    """The real-time NMPC's tables: against the NMPC and the DAQP MPC, and its QP solvers replayed."""
    N = getattr(args, "rti_horizon", 20)
    df, settings = rti_table(plant, horizon=N, duration=duration, seed=ctx.seed,
                             log=ctx.log if ctx.verbose else (lambda *_: None))
    ctx.record(rti={"horizon": N, "settings": settings, "speed_scenario": speed_scenario(duration, ctx.seed).to_dict()})
    ctx.write_table("rti_speed", df, title=f"Real-time NMPC, converged NMPC and DAQP MPC at N = {N}: time per step (us), "
                    "its two phases, ratios in one run (rti_step_ratio: this row's median / the real-time NMPC's)")
    ctx.write_table("rti_qp", rti_qp_table(plant, horizon=N, duration=duration, seed=ctx.seed),
                    title=f"The real-time NMPC's QPs (N = {N}) replayed: before the measurement (prepare) and after it "
                          "(feedback), us; first move against the controller's, V")
    if not ctx.quick:
        ctx.write_table("rti_disturbance_models", disturbance_model_table(plant, horizon=N, seed=ctx.seed),
                        title="Disturbance models of the nonlinear MPC family (real-time NMPC, designed on the design "
                              "head): event IAE on the comparison's disturbance scenarios, psi s")
        ctx.write_table("rti_estimator", estimator_tradeoff_table(plant, horizon=N, seed=ctx.seed),
                        title="The real-time NMPC's filter (pressure process noise kf_q_p and disturbance random walk "
                              "kf_q_d, kPa^2 per sample): coupling "
                              "peak on the single-chamber steps (psi) against event IAE on the disturbances (psi s), "
                              "beside the paper's PI and LQI")
        _adaptation(ctx, args, plant)
        ctx.write_table("rti_blocking", move_blocking_table(plant, horizon=N, seed=ctx.seed),
                        title="The real-time NMPC with its default move blocking and with a command per sample on the "
                              "comparison's steps and disturbances: response time (s), coupling peak (psi), event IAE "
                              "(psi s), wall excess (psi), step time (us, this run)")


def run(ctx, args):
    plant = Plant.default()
    duration = 1.0 if ctx.quick else 4.0
    if getattr(args, "adaptation_only", False):
        ctx.record(plant=plant.to_dict())
        _adaptation(ctx, args, plant)
        return
    if getattr(args, "rti_only", False):
        ctx.record(plant=plant.to_dict())
        _rti(ctx, args, plant, duration)
        return
    horizons = tuple(args.horizons or ((20,) if ctx.quick else HORIZONS))
    backends = tuple(args.backends or (("osqp", "daqp") if ctx.quick else BACKENDS))
    df, settings = speed_table(plant, horizons=horizons, backends=backends, duration=duration, seed=ctx.seed,
                               design_model=getattr(args, "design_model", "linearised"),
                               log=ctx.log if ctx.verbose else (lambda *_: None))
    ctx.record(design_model=getattr(args, "design_model", "linearised"), plant=plant.to_dict(), horizons=list(horizons), backends=list(backends), solver_settings=settings,
               speed_scenario=speed_scenario(duration, ctx.seed).to_dict(), dp_scenario=dp_scenario().to_dict(),
               mpc_hyperparameters=MPC(horizon=20, dp_max=DP_MAX_KPA).hyperparameters())
    ctx.write_table("mpc_speed", df, title=f"MPC per-step solve time (us), design model: "
                    f"{getattr(args, 'design_model', 'linearised')}")
    if getattr(args, "osqp_costs", False):
        ctx.write_table("mpc_osqp_costs", osqp_cost_table(plant, horizon=horizons[0], duration=duration, seed=ctx.seed),
                        title=f"OSQP: solve time and iterations on the speed scenario's QPs, N = {horizons[0]} "
                              "(replay, sparse form)")
    if getattr(args, "speed_only", False):
        return
    _rti(ctx, args, plant, duration)
    ctx.write_table("mpc_agreement", agreement_table(plant), floatfmt="{:.2e}",
                    title="Backends agree: max |first move - DAQP's| (V), N = 20, tight tolerances")
    if not ctx.quick:
        ctx.write_table("mpc_dp", dp_table(plant, seed=ctx.seed),
                        title="Largest wall differential pressure (true pressures), profile 0 -> (1.0, 1.4, 1.8, 1.8) psi")
        ctx.write_table("mpc_offset_free", offset_free_table(plant, seed=ctx.seed),
                        title="MPC on the paper's diagonal model, nonlinear plant with noise: steady-state error")
