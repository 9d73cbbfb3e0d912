"""Benchmark: wall time of the batched simulator against per-sample ODE solvers.

The closed loop is the same in every case: all four zones stepped from 0 to
(0.5, 1.0, 1.5, 2.0) psi, 10 s at dt = 10 ms, the paper's PI (Table 2), the
default plant with sensor noise, D/A quantisation and the valve dead band.
What changes is how the plant is integrated between two samples:

* ``simulate``: fixed-step RK4 (``n_substeps`` per sample), vectorised over
  a batch of runs (one call for 1000 perturbed plants);
* ``solve_ivp``: :func:`scipy.integrate.solve_ivp` (RK45, rtol 1e-6,
  atol 1e-8) over each ``[t_k, t_k + dt]``, one run at a time;
* ``python-control``: :func:`control.input_output_response` on a
  :class:`control.NonlinearIOSystem` of the head, per sample, same solver
  and tolerances.

The slow baselines may be run on a shorter horizon and scaled to 10 s, and
the 1000-run baselines are extrapolated from one run; the table says so in
its ``notes``. Timings are machine dependent: this is a benchmark, not a
test, and nothing asserts on them.
"""

from __future__ import annotations

import os
import time

import numpy as np
import pandas as pd

from mimo_cmp.controllers.pi import IntegralSeparationPI
from mimo_cmp.plants.actuators import ValveDeadband, measure, saturate_command
from mimo_cmp.plants.head import SL_P, dynamics, prepare, steady_state
from mimo_cmp.plants.params import Plant
from mimo_cmp.sim.scenario import Scenario
from mimo_cmp.sim.simulator import noise_matrix, simulate

DESCRIPTION = "Wall time of simulate (single run, 1000-run batch) vs per-sample solve_ivp and python-control"

STEP_PSI = (0.5, 1.0, 1.5, 2.0)
DURATION_S = 10.0
DT_S = 0.01
#: relative half-width of the uniform perturbation of each HeadParams field
PERTURBATION = {
    "volume": 0.10,
    "resistance": 0.10,
    "compliance": 0.10,
    "creep_gain": 0.10,
    "wall_max": 0.10,
    "valve_tau": 0.10,
}
SOLVER = {"method": "RK45", "rtol": 1e-6, "atol": 1e-8}
#: tight reference for the accuracy check (open-loop replay only)
REFERENCE_SOLVER = {"method": "DOP853", "rtol": 1e-12, "atol": 1e-12}


def add_arguments(parser) -> None:
    parser.add_argument("--batch", type=int, default=None, metavar="N",
                        help="runs in the batched simulate call (default 1000, 50 with --quick)")
    parser.add_argument("--baseline-horizon", type=float, default=None, metavar="S",
                        help="horizon of the slow per-sample baselines, s, scaled to 10 s "
                             "(default 10 s, 1 s with --quick)")
    parser.add_argument("--repeats", type=int, default=3, metavar="K",
                        help="repeats of the short timings, best one kept (default 3)")
    parser.add_argument("--n-substeps", type=int, default=None, metavar="M",
                        help="RK4 steps per sample in simulate (default: simulate's default)")


def scenario(duration=DURATION_S, seed=0) -> Scenario:
    """The benchmark's step: all zones 0 -> (0.5, 1, 1.5, 2) psi."""
    return Scenario.step_psi(before_psi=[0.0] * 4, after_psi=list(STEP_PSI), duration=duration,
                             dt=DT_S, seed=seed, name="bench_step")


def perturbed_plants(plant: Plant, n: int, rng) -> list[Plant]:
    """``n`` copies of ``plant`` with every field of :data:`PERTURBATION` scaled per entry."""
    out = []
    for _ in range(n):
        changes = {}
        for name, rel in PERTURBATION.items():
            v = np.asarray(getattr(plant.head, name))
            changes[name] = v * rng.uniform(1.0 - rel, 1.0 + rel, size=v.shape)
        out.append(plant.replace(head=plant.head.replace(**changes)))
    return out


def _loadavg():
    try:
        return os.getloadavg()[0]
    except (AttributeError, OSError):  # pragma: no cover - not on every platform
        return None


def _best_of(fn, repeats):
    best, out = np.inf, None
    for _ in range(max(1, repeats)):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best, out


def per_sample_loop(plant: Plant, controller, sc: Scenario, seed: int, integrate):
    """The closed loop of :func:`simulate`, one run, plant advanced by ``integrate(x, u, t0, t1)``.

    Same sensor noise (generator of ``seed``), sensor and actuator models,
    bumpless start and controller as :func:`simulate`.

    Returns
    -------
    p : (n, 4) ndarray
        True chamber pressures at the samples, kPa.
    u_valve : (n, 4) ndarray
        Commands the valves acted on, V.
    """
    act, sen = plant.actuator, plant.sensor
    n = sc.n_steps
    ref = sc.reference()
    noise = noise_matrix([seed], n, sen.noise_std)[:, 0, :]
    x, u0 = steady_state(sc.p0, plant.head)
    u0_da = saturate_command(u0, act)
    controller.reset(y0=x[SL_P].copy(), u0=u0_da.copy())
    valve = ValveDeadband(act)
    valve.reset(u0_da)
    p_rec = np.empty((n, 4))
    uv_rec = np.empty((n, 4))
    for k in range(n):
        p_rec[k] = x[SL_P]
        y = measure(x[SL_P], noise[k], sen)
        u = controller.step(y, ref[k])
        uv_rec[k] = valve(saturate_command(u, act))
        x = integrate(x, uv_rec[k].copy(), k * sc.dt, (k + 1) * sc.dt)
    return p_rec, uv_rec


def replay(plant: Plant, sc: Scenario, u_valve, integrate):
    """Open loop: the plant driven by a recorded valve command sequence ``(n, 4)``; pressures ``(n, 4)``."""
    x, _ = steady_state(sc.p0, plant.head)
    p_rec = np.empty((len(u_valve), 4))
    for k, u in enumerate(u_valve):
        p_rec[k] = x[SL_P]
        x = integrate(x, np.array(u, dtype=float), k * sc.dt, (k + 1) * sc.dt)
    return p_rec


def solve_ivp_integrator(head, solver=SOLVER):
    """``integrate(x, u, t0, t1)`` with :func:`scipy.integrate.solve_ivp` (default :data:`SOLVER`)."""
    from scipy.integrate import solve_ivp

    prm = prepare(head)

    def integrate(x, u, t0, t1):
        sol = solve_ivp(lambda t, xx: dynamics(xx, u, prm), (t0, t1), x, **solver)
        if not sol.success:
            raise RuntimeError(f"solve_ivp failed at t = {t0:.3f} s: {sol.message}")
        return sol.y[:, -1]

    return integrate


def control_integrator(head):
    """``integrate(x, u, t0, t1)`` with python-control's ``input_output_response``."""
    import control

    prm = prepare(head)  # prepared once (as the other cases), not in every call
    sys = control.NonlinearIOSystem(
        lambda t, x, u, params: dynamics(x, u, prm),
        lambda t, x, u, params: x[0:4],
        inputs=4, outputs=4, states=15, name="head",
    )
    opts = {k: v for k, v in SOLVER.items() if k != "method"}

    def integrate(x, u, t0, t1):
        resp = control.input_output_response(
            sys, [t0, t1], np.column_stack([u, u]), x, solve_ivp_method=SOLVER["method"],
            solve_ivp_kwargs=opts, return_states=True,
        )
        return np.asarray(resp.states)[:, -1]

    return integrate


def run(ctx, args) -> None:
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
    import inspect

    n_sub = args.n_substeps or inspect.signature(simulate).parameters["n_substeps"].default

    plant = Plant.default()
    controller = IntegralSeparationPI.paper_table2()
    sc = scenario(seed=ctx.seed)
    rng = np.random.default_rng(ctx.seed)
    plants = perturbed_plants(plant, n_batch, rng)
    seeds = [ctx.seed + i for i in range(n_batch)]

    # (a) one run
    ctx.log(f"(a) simulate, one {DURATION_S:g} s run, best of {repeats}")
    t_single, res = _best_of(lambda: simulate(plant, controller, sc, seeds=ctx.seed, n_substeps=n_sub), repeats)
    # (b) a batch in one call
    ctx.log(f"(b) simulate, batch of {n_batch} perturbed plants in one call")
    t_batch, res_b = _best_of(lambda: simulate(plants, controller, sc, seeds=seeds, n_substeps=n_sub), 1)
    # (the batch is timed once: it is long enough not to need repeats)
    if not np.all(np.isfinite(res_b.p)):
        raise FloatingPointError("non-finite pressures in the batch")

    # (c) solve_ivp per sample
    ctx.log(f"(c) solve_ivp per sample, {h_ivp:g} s")
    sc_ivp = scenario(duration=h_ivp, seed=ctx.seed)
    t_ivp_h, (p_ivp, uv_ivp) = _best_of(
        lambda: per_sample_loop(plant, controller, sc_ivp, ctx.seed, solve_ivp_integrator(plant.head)), repeats)
    t_ivp = t_ivp_h * DURATION_S / h_ivp
    # (d) python-control per sample
    ctx.log(f"(d) python-control input_output_response per sample, {h_ctl:g} s")
    sc_ctl = scenario(duration=h_ctl, seed=ctx.seed)
    t_ctl_h, (p_ctl, _) = _best_of(
        lambda: per_sample_loop(plant, controller, sc_ctl, ctx.seed, control_integrator(plant.head)), 1)
    t_ctl = t_ctl_h * DURATION_S / h_ctl

    # accuracy: same noise seed, same closed loop, different integrators
    n_ivp, n_ctl = p_ivp.shape[0], p_ctl.shape[0]
    dp_sim_ivp = float(np.max(np.abs(res.p[:n_ivp] - p_ivp)))
    dp_ivp_ctl = float(np.max(np.abs(p_ivp[: min(n_ivp, n_ctl)] - p_ctl[: min(n_ivp, n_ctl)])))
    dp_sim_ctl = float(np.max(np.abs(res.p[:n_ctl] - p_ctl)))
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
        ("simulate, one run", t_single, 1.0, 1, f"RK4 x{n_sub}/sample; best of {repeats}"),
        (f"simulate, batch of {n_batch} (one call)", t_batch, 1.0, n_batch,
         f"perturbed plants, distinct noise seeds; one repeat; {1e3 * t_batch / n_batch:.3g} ms per run"),
        ("solve_ivp per sample, one run", t_ivp, t_ivp / t_single, 1,
         f"RK45 rtol 1e-6 atol 1e-8 over each [t_k, t_k+dt]; best of {repeats}" + scaled(h_ivp)),
        ("python-control per sample, one run", t_ctl, t_ctl / t_single, 1,
         "input_output_response on NonlinearIOSystem, RK45 rtol 1e-6 atol 1e-8; one repeat" + scaled(h_ctl)),
        (f"solve_ivp per sample, {n_batch} runs", t_ivp * n_batch, t_ivp * n_batch / t_batch, n_batch,
         f"extrapolated: one-run time x {n_batch}"),
        (f"python-control per sample, {n_batch} runs", t_ctl * n_batch, t_ctl * n_batch / t_batch, n_batch,
         f"extrapolated: one-run time x {n_batch}"),
    ]
    table = pd.DataFrame(rows, columns=["case", "wall_time_s", "ratio_to_simulate", "runs", "notes"])
    ctx.write_table("benchmark", table,
                    title=f"Wall time of a {DURATION_S:g} s closed-loop run (ratio = baseline / simulate, "
                          "same number of runs)")
    acc = pd.DataFrame([
        ("simulate vs solve_ivp, same valve commands (open-loop replay)", dp_replay, h_ivp),
        ("simulate vs reference DOP853 1e-12, same valve commands", dp_sim_ref, h_ivp),
        ("solve_ivp RK45 1e-6 vs reference DOP853 1e-12, same valve commands", dp_ivp_ref, h_ivp),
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

    ctx.record(
        scenario=sc.to_dict(),
        step_psi=list(STEP_PSI),
        controller={"name": controller.name, **controller.hyperparameters()},
        plant=plant.to_dict(),
        n_substeps=n_sub,
        batch_runs=n_batch,
        perturbation={"distribution": "uniform factor 1 +- rel, independent per array entry",
                      "rng": f"numpy.random.default_rng({ctx.seed})", "rel_half_width": PERTURBATION},
        noise_seed_single=ctx.seed,
        noise_seeds_batch=f"{seeds[0]}..{seeds[-1]}",
        baseline_solver=SOLVER,
        baseline_horizon_s={"solve_ivp": h_ivp, "python_control": h_ctl},
        repeats_best_of=repeats,
        wall_time_s={"simulate_single": t_single, "simulate_batch": t_batch,
                     "solve_ivp_single_measured": t_ivp_h, "python_control_single_measured": t_ctl_h},
        valve_commands_differ={"first_t_s": first_split, "samples": int(differ.sum()), "of": n_ivp},
        load_average_1min=_loadavg(),
        reference_solver=REFERENCE_SOLVER,
        max_abs_dp_kpa={"simulate_vs_solve_ivp_open_loop_replay": dp_replay,
                        "simulate_vs_reference_open_loop_replay": dp_sim_ref,
                        "solve_ivp_vs_reference_open_loop_replay": dp_ivp_ref, "simulate_vs_solve_ivp": dp_sim_ivp, "simulate_vs_python_control": dp_sim_ctl,
                        "solve_ivp_vs_python_control": dp_ivp_ctl},
    )
