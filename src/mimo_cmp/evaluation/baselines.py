"""The simulator benchmark's baselines: the same closed loop with per-sample ODE solvers.

The closed loop of :func:`~mimo_cmp.sim.simulator.simulate` (same sensor noise, sensor and
actuator models, bumpless start, controller), one run, with the plant advanced over each
sample by :func:`scipy.integrate.solve_ivp` (:func:`solve_ivp_integrator`) or by
python-control's ``input_output_response`` (:func:`control_integrator`), and an open-loop
replay of recorded valve commands (:func:`replay`) that isolates the integrator. Used by
the ``benchmark`` study; timings are machine dependent, reported, never asserted.
"""

from __future__ import annotations

import os
import time

import numpy as np

from mimo_cmp.evaluation.perturb import perturbed_heads
from mimo_cmp.plants.actuators import Valve, measure, saturate_command, sensor_errors, sensor_offset
from mimo_cmp.plants.head import SL_P, dynamics, prepare, steady_state
from mimo_cmp.plants.params import Plant
from mimo_cmp.sim.scenario import Scenario
from mimo_cmp.sim.simulator import initial_pressures, noise_matrix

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


def scenario(duration=DURATION_S, seed=0) -> Scenario:
    """The benchmark's step: all zones 0 -> (0.5, 1, 1.5, 2) psi."""
    return Scenario.step_psi(before_psi=[0.0] * 4, after_psi=list(STEP_PSI), duration=duration,
                             dt=DT_S, seed=seed, name="bench_step")


def perturbed_plants(plant: Plant, n: int, seed: int) -> list[Plant]:
    """``n`` copies of ``plant`` with every field of :data:`PERTURBATION` scaled per entry (the one perturber)."""
    ranges = {name: (1.0 - rel, 1.0 + rel) for name, rel in PERTURBATION.items()}
    return [plant.replace(head=h) for h in perturbed_heads(plant.head, n, seed=seed, ranges=ranges)]


def load_average():
    try:
        return os.getloadavg()[0]
    except (AttributeError, OSError):  # pragma: no cover - not on every platform
        return None


def best_of(fn, repeats):
    best, out = np.inf, None
    for _ in range(max(1, repeats)):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best, out


def per_sample_loop(plant: Plant, controller, sc: Scenario, seed: int, integrate):
    """The closed loop of :func:`simulate`, one run, plant advanced by ``integrate(x, u, t0, t1)``.

    Same sensor noise and sensor errors (drawn from ``seed``), sensor and actuator models
    (D/A, valve resolution and hysteresis), bumpless start and controller as :func:`simulate`
    (without events).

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
    offset0, span, drift = (a[0] for a in sensor_errors([seed], sen))
    x, u0 = steady_state(initial_pressures(sc.p0, offset0, span), plant.head)
    u0_da = saturate_command(u0, act)
    controller.reset(y0=x[SL_P].copy(), u0=u0_da.copy())
    valve = Valve(act)
    valve.reset(u0_da)
    p_rec = np.empty((n, 4))
    uv_rec = np.empty((n, 4))
    t = sc.time()
    for k in range(n):
        p_rec[k] = x[SL_P]
        y = measure(x[SL_P], noise[k], sen, zero=offset0, offset=sensor_offset(drift, t[k]), span=span)
        u = controller.step(y, ref[k])
        uv_rec[k] = valve(saturate_command(u, act))
        x = integrate(x, uv_rec[k].copy(), k * sc.dt, (k + 1) * sc.dt)
    return p_rec, uv_rec


def replay(plant: Plant, sc: Scenario, u_valve, integrate):
    """Open loop: the plant driven by a recorded valve command sequence ``(n, 4)``; pressures ``(n, 4)``."""
    offset0, span, _ = (a[0] for a in sensor_errors([sc.seed], plant.sensor))
    x, _ = steady_state(initial_pressures(sc.p0, offset0, span), plant.head)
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
