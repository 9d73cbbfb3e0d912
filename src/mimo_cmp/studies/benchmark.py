"""Benchmark: wall time of the simulator (compiled engine and NumPy fallback) against per-sample ODE solvers.

The closed loop is the same in every case: all four zones stepped from 0 to
(0.5, 1.0, 1.5, 2.0) psi, 10 s at dt = 10 ms, the paper's PI (Table 2), the
default plant with sensor noise and errors, D/A quantisation and the valves'
resolution and hysteresis. What changes is how the plant is integrated between two samples:

* ``simulate``: fixed-step RK4 (``n_substeps`` per sample) in the compiled engine
  (:mod:`mimo_cmp.sim.engine`: C generated from the same equations, one call per sample for
  the whole batch), one run and a batch of 1000 perturbed plants in one call;
* ``simulate, NumPy engine``: the same, evaluated with NumPy (the fallback where no compiler
  is available, ``MIMO_CMP_NO_COMPILE=1``);
* ``solve_ivp``: :func:`scipy.integrate.solve_ivp` (RK45, rtol 1e-6,
  atol 1e-8) over each ``[t_k, t_k + dt]``, one run at a time;
* ``python-control``: :func:`control.input_output_response` on a
  :class:`control.NonlinearIOSystem` of the head, per sample, same solver
  and tolerances.

The slow baselines may be run on a shorter horizon and scaled to 10 s, and
the 1000-run baselines are extrapolated from one run; the table says so in
its ``notes``. Timings are machine dependent (the load average and CPU times go into the
manifest): this is a benchmark, not a test, and nothing asserts on them. The acceptance
figures of issue 11 are ratios in the same run (python-control / one simulate run >= 50) and
the batch wall time (< 2 s); ``benchmark_acceptance`` lists them with the load.
"""

from __future__ import annotations

import contextlib
import inspect
import os

import numpy as np
import pandas as pd

from mimo_cmp.controllers.pi import IntegralSeparationPI
from mimo_cmp.evaluation.baselines import (
    DT_S,
    DURATION_S,
    PERTURBATION,
    REFERENCE_SOLVER,
    SOLVER,
    STEP_PSI,
    control_integrator,
    load_average,
    per_sample_loop,
    perturbed_plants,
    replay,
    scenario,
    solve_ivp_integrator,
)
from mimo_cmp.evaluation.realtime import reference_us
from mimo_cmp.plants.params import Plant
from mimo_cmp.sim.checks import clear_rate_cache
from mimo_cmp.sim.engine import THREADS_ENV
from mimo_cmp.sim.simulator import simulate
from mimo_cmp.studies.options import positive_float, positive_int
from mimo_cmp.validation import InputValueError


@contextlib.contextmanager
def _env(name, value):
    """``os.environ[name] = value`` inside the block, the previous state after it."""
    old = os.environ.get(name)
    os.environ[name] = value
    try:
        yield
    finally:
        if old is None:
            os.environ.pop(name, None)
        else:
            os.environ[name] = old


DESCRIPTION = "Wall time of simulate (single run, 1000-run batch) vs per-sample solve_ivp and python-control"


def add_arguments(parser) -> None:
    parser.add_argument("--batch", type=positive_int, default=None, metavar="N",
                        help="runs in the batched simulate call (default 1000, 50 with --quick)")
    parser.add_argument("--baseline-horizon", type=positive_float, default=None, metavar="S",
                        help="horizon of the slow per-sample baselines, s, scaled to 10 s "
                             "(default 10 s, 1 s with --quick)")
    parser.add_argument("--repeats", type=positive_int, default=3, metavar="K",
                        help="repeats of the short timings, best one kept (default 3)")
    parser.add_argument("--n-substeps", type=positive_int, default=None, metavar="M",
                        help="RK4 steps per sample in simulate (default: simulate's default)")


def check_arguments(args) -> None:
    """Before the run (the command line calls it): ``--baseline-horizon`` within ``[dt, 10 s]``."""
    h = args.baseline_horizon
    if h is not None and not (DT_S <= h <= DURATION_S):
        raise InputValueError(f"--baseline-horizon must be in [{DT_S}, {DURATION_S}] s, got {h}")


def run(ctx, args) -> None:
    import os
    import time

    quick = ctx.quick
    n_batch = args.batch if args.batch is not None else (50 if quick else 1000)
    if n_batch < 1:
        raise ValueError(f"--batch must be >= 1, got {n_batch}")
    if args.baseline_horizon is not None:
        h_ivp = h_ctl = float(args.baseline_horizon)
    else:
        h_ivp = h_ctl = 1.0 if quick else DURATION_S
    for h in (h_ivp, h_ctl):
        if not (DT_S <= h <= DURATION_S):
            raise ValueError(f"--baseline-horizon must be in [{DT_S}, {DURATION_S}] s, got {h}")
    if args.repeats < 1:
        raise ValueError(f"--repeats must be >= 1, got {args.repeats}")
    repeats = args.repeats if not quick else min(args.repeats, 2)
    n_sub = args.n_substeps or inspect.signature(simulate).parameters["n_substeps"].default

    plant = Plant.default()
    controller = IntegralSeparationPI.paper_table2()
    sc = scenario(seed=ctx.seed)
    plants = perturbed_plants(plant, n_batch, ctx.seed)
    seeds = [ctx.seed + i for i in range(n_batch)]
    load_start = load_average()
    ref_start = reference_us()  # the machine's speed now (a fixed workload: evaluation.realtime.reference_us)

    def timed(fn, k):
        best, best_cpu, out = np.inf, np.inf, None
        for _ in range(max(1, k)):
            t0, c0 = time.perf_counter(), time.process_time()
            out = fn()
            best = min(best, time.perf_counter() - t0)
            best_cpu = min(best_cpu, time.process_time() - c0)
        return best, best_cpu, out

    # (a) one run, compiled engine (the default where a compiler exists)
    ctx.log(f"(a) simulate, one {DURATION_S:g} s run, best of {repeats}")
    t_single, c_single, res = timed(lambda: simulate(plant, controller, sc, seeds=ctx.seed, n_substeps=n_sub), repeats)
    engine = res.meta["engine"]
    ctx.log(f"    engine: {engine['mode']}" + (f" ({engine.get('reason')})" if engine.get("reason") else ""))
    # (a'') one run with the PI inside the compiled engine's loop (simulate(fuse="on")): the same numbers
    t_fused = c_fused = None
    if engine["mode"] == "compiled":
        ctx.log(f"(a'') simulate, one {DURATION_S:g} s run, the PI inside the engine, best of {repeats}")
        t_fused, c_fused, res_f = timed(lambda: simulate(plant, controller, sc, seeds=ctx.seed, n_substeps=n_sub,
                                                         fuse="on"), repeats)
        if not (res_f.meta["engine"]["controller_in_engine"] and np.array_equal(res_f.p, res.p)
                and np.array_equal(res_f.u, res.u)):
            raise AssertionError("the PI inside the engine gave other numbers than its Python step: broken")
    # (a') one run, NumPy engine
    ctx.log(f"(a') simulate, NumPy engine, one {DURATION_S:g} s run, best of {repeats}")
    t_np, c_np, res_np = timed(lambda: simulate(plant, controller, sc, seeds=ctx.seed, n_substeps=n_sub,
                                                engine="numpy"), repeats)
    # (b) a batch in one call
    ctx.log(f"(b) simulate, batch of {n_batch} perturbed plants in one call")
    # every batch below is timed as a first call on its heads: the integrator check's cached rates are
    # cleared before each, so that each pays for linearising 1000 new heads
    clear_rate_cache()
    t_batch, c_batch, res_b = timed(lambda: simulate(plants, controller, sc, seeds=seeds, n_substeps=n_sub), 1)
    # (the batch is timed once: it is long enough not to need repeats)
    if not np.all(np.isfinite(res_b.p)):
        raise FloatingPointError("non-finite pressures in the batch")
    threads_b = res_b.meta["engine"].get("threads", 1)
    fused_b = bool(res_b.meta["engine"].get("controller_in_engine"))
    # (b'') the same batch with the PI called from Python every sample, when (b) ran it inside the engine
    t_batch_py = c_batch_py = None
    if fused_b:
        ctx.log("(b'') the same batch, the PI called from Python every sample (fuse='off')")
        clear_rate_cache()
        t_batch_py, c_batch_py, res_bp = timed(lambda: simulate(plants, controller, sc, seeds=seeds,
                                                                n_substeps=n_sub, fuse="off"), 1)
        if not np.array_equal(res_bp.p, res_b.p):
            raise AssertionError("the PI inside the engine gave other numbers than its Python step: broken")
    # (b') the same batch on one thread, when (b) had more: what the threads gave (the same numbers)
    t_batch1 = c_batch1 = None
    if threads_b > 1:
        ctx.log(f"(b') the same batch on one thread ((b) used {threads_b}: {res_b.meta['engine']['threads_reason']})")
        clear_rate_cache()
        with _env(THREADS_ENV, "1"):
            t_batch1, c_batch1, res_b1 = timed(lambda: simulate(plants, controller, sc, seeds=seeds,
                                                                n_substeps=n_sub), 1)
        if not np.array_equal(res_b1.p, res_b.p):
            raise AssertionError("the batch gave other numbers on one thread: the engine is broken")

    # (c) solve_ivp per sample
    ctx.log(f"(c) solve_ivp per sample, {h_ivp:g} s")
    sc_ivp = scenario(duration=h_ivp, seed=ctx.seed)
    t_ivp_h, _, (p_ivp, uv_ivp) = timed(
        lambda: per_sample_loop(plant, controller, sc_ivp, ctx.seed, solve_ivp_integrator(plant.head)), repeats)
    t_ivp = t_ivp_h * DURATION_S / h_ivp
    # (d) python-control per sample
    ctx.log(f"(d) python-control input_output_response per sample, {h_ctl:g} s")
    sc_ctl = scenario(duration=h_ctl, seed=ctx.seed)
    t_ctl_h, _, (p_ctl, _) = timed(
        lambda: per_sample_loop(plant, controller, sc_ctl, ctx.seed, control_integrator(plant.head)), 1)
    t_ctl = t_ctl_h * DURATION_S / h_ctl
    # (a) again: the host's speed moves within minutes, so the one run is timed on both sides of the slow
    # baselines and the best of all its repeats kept (the ratio then compares like with like)
    ctx.log(f"(a) simulate, one {DURATION_S:g} s run, best of {repeats} more")
    t_single2, c_single2, _ = timed(lambda: simulate(plant, controller, sc, seeds=ctx.seed, n_substeps=n_sub), repeats)
    t_single, c_single = min(t_single, t_single2), min(c_single, c_single2)
    if t_fused is not None:
        t_fused2, c_fused2, _ = timed(lambda: simulate(plant, controller, sc, seeds=ctx.seed, n_substeps=n_sub,
                                                       fuse="on"), repeats)
        t_fused, c_fused = min(t_fused, t_fused2), min(c_fused, c_fused2)
    load_end = load_average()
    ref_end = reference_us()

    # accuracy: same noise seed, same closed loop, different integrators
    n_ivp, n_ctl = p_ivp.shape[0], p_ctl.shape[0]
    dp_sim_ivp = float(np.max(np.abs(res.p[:n_ivp] - p_ivp)))
    dp_ivp_ctl = float(np.max(np.abs(p_ivp[: min(n_ivp, n_ctl)] - p_ctl[: min(n_ivp, n_ctl)])))
    dp_sim_ctl = float(np.max(np.abs(res.p[:n_ctl] - p_ctl)))
    dp_engines = float(np.max(np.abs(res.p - res_np.p)))
    # where the two closed loops part: a reading that falls on the other side of an
    # A/D step, or a command change on the other side of the valve dead band
    differ = np.any(res.u_valve[:n_ivp] != uv_ivp, axis=1)
    first_split = float(np.argmax(differ) * DT_S) if differ.any() else float("nan")
    # pure integration error: simulate's valve commands replayed open loop through solve_ivp
    ctx.log(f"    replaying simulate's valve commands open loop through solve_ivp, {h_ivp:g} s")
    p_replay = replay(plant, sc_ivp, res.u_valve[:n_ivp], solve_ivp_integrator(plant.head))
    dp_replay = float(np.max(np.abs(res.p[:n_ivp] - p_replay)))
    ctx.log(f"    ... and through DOP853 rtol = atol = 1e-12 (reference), {h_ivp:g} s")
    p_ref = replay(plant, sc_ivp, res.u_valve[:n_ivp], solve_ivp_integrator(plant.head, REFERENCE_SOLVER))
    dp_sim_ref = float(np.max(np.abs(res.p[:n_ivp] - p_ref)))
    dp_ivp_ref = float(np.max(np.abs(p_replay - p_ref)))

    def scaled(h):
        if h >= DURATION_S:
            return ""
        return (f"; measured over the first {h:g} s and scaled x{DURATION_S / h:g} to {DURATION_S:g} s "
                "(the step transient is in that part: overestimates)")

    rows = [
        ("simulate, one run", t_single, 1.0, 1, c_single,
         f"{engine['mode']} engine, RK4 x{n_sub}/sample, the PI called from Python every sample; best of "
         f"{2 * repeats} (half before, half after the baselines); {1e6 * t_single / sc.n_steps:.3g} us "
         "per sample incl. the controller"),
        *([] if t_fused is None else [
            ("simulate, one run, the PI inside the engine", t_fused, t_fused / t_single, 1, c_fused,
             f"fuse='on': the same numbers bit for bit (checked); best of {2 * repeats}; "
             f"{1e6 * t_fused / sc.n_steps:.3g} us per sample")]),
        ("simulate, NumPy engine, one run", t_np, t_np / t_single, 1, c_np,
         f"the fallback (MIMO_CMP_NO_COMPILE=1); best of {repeats}"),
        (f"simulate, batch of {n_batch} (one call)", t_batch, 1.0, n_batch, c_batch,
         f"{res_b.meta['engine']['mode']} engine, {threads_b} thread(s) ({res_b.meta['engine'].get('threads_reason', '')}); "
         + ("the PI inside the engine (fuse='auto'); " if fused_b else "")
         + f"perturbed plants, distinct noise seeds; one repeat; {1e3 * t_batch / n_batch:.3g} ms per run"),
        *([] if t_batch_py is None else [
            (f"simulate, batch of {n_batch}, the PI called from Python", t_batch_py, t_batch_py / t_batch, n_batch,
             c_batch_py, f"fuse='off', {threads_b} thread(s); the same numbers bit for bit; one repeat")]),
        *([] if t_batch1 is None else [
            (f"simulate, batch of {n_batch}, one thread", t_batch1, t_batch1 / t_batch, n_batch, c_batch1,
             "MIMO_CMP_THREADS=1; the same numbers bit for bit; one repeat")]),
        ("solve_ivp per sample, one run", t_ivp, t_ivp / t_single, 1, float("nan"),
         f"RK45 rtol 1e-6 atol 1e-8 over each [t_k, t_k+dt]; best of {repeats}" + scaled(h_ivp)),
        ("python-control per sample, one run", t_ctl, t_ctl / t_single, 1, float("nan"),
         "input_output_response on NonlinearIOSystem, RK45 rtol 1e-6 atol 1e-8; one repeat" + scaled(h_ctl)),
        (f"solve_ivp per sample, {n_batch} runs", t_ivp * n_batch, t_ivp * n_batch / t_batch, n_batch, float("nan"),
         f"extrapolated: one-run time x {n_batch}"),
        (f"python-control per sample, {n_batch} runs", t_ctl * n_batch, t_ctl * n_batch / t_batch, n_batch,
         float("nan"), f"extrapolated: one-run time x {n_batch}"),
    ]
    table = pd.DataFrame(rows, columns=["case", "wall_time_s", "ratio_to_simulate", "runs", "cpu_time_s", "notes"])
    ctx.write_table("benchmark", table,
                    title=f"Wall time of a {DURATION_S:g} s closed-loop run (ratio = baseline / simulate, "
                          "same number of runs)")
    acc = pd.DataFrame([
        ("simulate vs solve_ivp, same valve commands (open-loop replay)", dp_replay, h_ivp),
        ("simulate vs reference DOP853 1e-12, same valve commands", dp_sim_ref, h_ivp),
        ("solve_ivp RK45 1e-6 vs reference DOP853 1e-12, same valve commands", dp_ivp_ref, h_ivp),
        ("simulate compiled vs NumPy engine, closed loop", dp_engines, DURATION_S),
        ("simulate vs solve_ivp, closed loop", dp_sim_ivp, h_ivp),
        ("simulate vs python-control, closed loop", dp_sim_ctl, h_ctl),
        ("solve_ivp vs python-control, closed loop", dp_ivp_ctl, min(h_ivp, h_ctl)),
    ], columns=["comparison", "max_abs_dp_kpa", "horizon_s"])
    if differ.any():
        adc_step = (plant.sensor.p_max - plant.sensor.p_min) / (2 ** plant.sensor.adc_bits - 1)
        ctx.log(f"closed loops of simulate and solve_ivp first apply different valve commands at t = {first_split:.2f} s "
                f"({int(differ.sum())} of {n_ivp} samples differ): a reading on the other side of an A/D step "
                f"({adc_step:.2g} kPa) or of the valve dead band turns a small integration difference into a "
                "different command; the open-loop replay isolates the integrator\n")
    ctx.write_table("benchmark_accuracy", acc, floatfmt="{:.3g}",
                    title="Max |p difference| of the true pressures, same noise seed (kPa)")
    ratio_ctl = t_ctl / t_single
    accept = pd.DataFrame([
        ("one 10 s run: python-control / simulate, same run", ratio_ctl, ">= 50", bool(ratio_ctl >= 50)),
        (f"batch of {n_batch} runs, wall time, s", t_batch, "< 2 s" if n_batch == 1000 else "(1000 runs: < 2 s)",
         bool(t_batch < 2.0) if n_batch == 1000 else None),
        *([] if t_fused is None else [
            ("one 10 s run, the PI inside the engine: python-control / simulate(fuse='on')", t_ctl / t_fused,
             "(reported)", None)]),
        (f"batch of {n_batch} runs, CPU time of this process, s", c_batch, "(reported)", None),
        *([] if t_batch_py is None else [
            (f"batch of {n_batch} runs, the PI called from Python (fuse='off'), wall time, s", t_batch_py,
             "(reported)", None)]),
        (f"batch of {n_batch} runs, engine threads", threads_b, res_b.meta["engine"].get("threads_reason", ""), None),
        *([] if t_batch1 is None else [
            (f"batch of {n_batch} runs on one thread, wall time, s", t_batch1, "(reported)", None)]),
        ("open-loop error against DOP853 1e-12, kPa", dp_sim_ref, "<= 0.005", bool(dp_sim_ref <= 0.005)),
        ("reference workload (the machine's speed) at start / end, us", ref_start, f"end {ref_end:.0f} us "
         "(evaluation.realtime.reference_us; about 145 us on this machine at its quickest)", None),
        ("load average (1 min) at start / end, on this many processors",
         float("nan") if load_start is None else load_start,
         f"end {load_end if load_end is None else round(load_end, 2)}, {os.cpu_count()} processors", None),
    ], columns=["figure", "value", "target", "met"])
    ctx.write_table("benchmark_acceptance", accept, floatfmt="{:.4g}",
                    title="Issue 11 acceptance figures (ratios in the same run; wall times depend on the load)")

    ctx.record(
        scenario=sc.to_dict(),
        step_psi=list(STEP_PSI),
        controller=controller.describe(),
        plant=plant.to_dict(),
        n_substeps=n_sub,
        engine=engine,
        engine_batch=res_b.meta["engine"],
        batch_runs=n_batch,
        perturbation={"distribution": "uniform factor 1 +- rel, independent per array entry",
                      "sampler": f"mimo_cmp.evaluation.perturb.perturbed_heads(seed={ctx.seed})",
                      "rel_half_width": PERTURBATION},
        noise_seed_single=ctx.seed,
        noise_seeds_batch=f"{seeds[0]}..{seeds[-1]}",
        baseline_solver=SOLVER,
        baseline_horizon_s={"solve_ivp": h_ivp, "python_control": h_ctl},
        repeats_best_of=repeats,
        single_run_repeats="best of 2 x repeats: half before, half after the baselines",
        batch_pi_in_engine=fused_b,
        wall_time_s={"simulate_single": t_single, "simulate_single_numpy": t_np, "simulate_batch": t_batch,
                     "simulate_batch_one_thread": t_batch1, "simulate_single_pi_in_engine": t_fused,
                     "simulate_batch_pi_from_python": t_batch_py,
                     "solve_ivp_single_measured": t_ivp_h, "python_control_single_measured": t_ctl_h},
        cpu_time_s={"simulate_single": c_single, "simulate_single_numpy": c_np, "simulate_batch": c_batch},
        ratio_python_control_to_simulate=ratio_ctl,
        valve_commands_differ={"first_t_s": first_split, "samples": int(differ.sum()), "of": n_ivp},
        load_average_1min={"start": load_start, "end": load_end}, cpu_count=os.cpu_count(),
        reference_workload_us={"start": ref_start, "end": ref_end},
        reference_solver=REFERENCE_SOLVER,
        max_abs_dp_kpa={"simulate_vs_solve_ivp_open_loop_replay": dp_replay,
                        "simulate_vs_reference_open_loop_replay": dp_sim_ref,
                        "solve_ivp_vs_reference_open_loop_replay": dp_ivp_ref, "simulate_vs_solve_ivp": dp_sim_ivp,
                        "simulate_vs_python_control": dp_sim_ctl, "solve_ivp_vs_python_control": dp_ivp_ctl,
                        "compiled_vs_numpy_engine": dp_engines},
    )
