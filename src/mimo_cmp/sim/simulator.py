"""Closed-loop simulation: a digital controller against the continuous nonlinear head.

At every sample ``t_k = k dt``:

1. the sensors read the true pressures (span error, zero offset and drift of the run, white
   noise, clipping, A/D; :mod:`mimo_cmp.plants.actuators`);
2. the controller computes ``u_k`` from the reading and the set pressures;
3. the D/A converter clips and quantises ``u_k``; the valves' resolution (dead band) and
   hysteresis decide what the valves act on;
4. the plant is integrated from ``t_k`` to ``t_k + dt`` with that command held
   (zero-order hold) by ``n_substeps`` classical Runge-Kutta steps (default
   :data:`~mimo_cmp.plants.head.SIM_SUBSTEPS` = 3, i.e. 3.3 ms at dt = 10 ms; the fastest plant
   mode is about 9 ms).

Steps 1, 3 and 4 are done by an *engine* (:mod:`mimo_cmp.sim.engine`): generated C code
compiled once per machine (the same equations as the NumPy code, no second copy), or NumPy
where no compiler is available or ``MIMO_CMP_NO_COMPILE=1``; ``SimResult.meta["engine"]`` says
which ran. Before the first sample :func:`mimo_cmp.sim.checks.check_run` refuses a run whose
integrator step is too long for the head or whose set pressures the valves or the sensor cannot
reach, and warns when the sensor's range ends below the valves' reach; a reading at the top of
the range is flagged (``SimResult.flags["sensor_saturated"]``, status ``"sensor_saturated"``).

A scenario's events (:mod:`mimo_cmp.sim.events`) act in steps 1 (sensor
freeze and dropout change the reading, bias and drift offset it, a noise burst scales its
noise), 3 (a stuck valve keeps its previous command) and 4 (supply drop, leak and pad load
change the equations, held over the sample; the pad volume moves linearly within it).

A batch of runs (different parameter sets and/or noise seeds) is simulated
in one call: states have shape ``(B, 15)`` and the controller is stepped once per sample for
the whole batch, never in a Python loop over runs; every run gives the same bits alone as in
any batch. The paper's PI can also run inside the compiled engine's loop (``fuse``; by default
for batches of :data:`FUSE_MIN` runs or more): step 2 is then done in C, each lane group of runs
going through all its samples without returning to Python, with the same bits as its Python step
and no per-sample compute time (``step_time`` is NaN). Accuracy of the default (measured against Radau at tol 1e-10, and tested in
``tests/test_physics.py``): the pressure error stays below about 1.1e-4 kPa while the flow
limits are inactive, and below about 2.5e-3 kPa (0.0004 psi, a sixth of the sensor noise of
0.014 kPa) when random commands slam the valves and the flow clip makes the right-hand side
non-smooth (RK4 drops to first order at the kink); against DOP853 at 1e-12 on the benchmark's
closed-loop step, 3.0e-3 kPa (``mimo-cmp run benchmark``). Use ``n_substeps=4`` or more for
studies of the integrator itself.
"""

from __future__ import annotations

import threading
import time as _time
from collections.abc import Sequence

import numpy as np

from mimo_cmp import validation
from mimo_cmp.plants.actuators import held_reading_inverse, saturate_command, sensor_errors
from mimo_cmp.plants.head import SIM_SUBSTEPS, SL_P, prepare, steady_state
from mimo_cmp.plants.params import Plant
from mimo_cmp.sim.checks import check_run, warm_rates
from mimo_cmp.sim.engine import EngineSetup, make_engine, rk4
from mimo_cmp.sim.events import EventSchedule
from mimo_cmp.sim.result import SimResult
from mimo_cmp.sim.scenario import Scenario

__all__ = ["simulate", "rk4", "noise_matrix", "noise_by_run", "initial_pressures", "ENGINES", "FUSE", "FUSE_MIN"]

#: what ``simulate(engine=...)`` accepts
ENGINES = ("auto", "compiled", "numpy")
#: what ``simulate(fuse=...)`` accepts
FUSE = ("auto", "on", "off")
#: ``fuse="auto"`` runs a controller inside the compiled engine's loop for batches of at least this many runs
FUSE_MIN = 64


def _as_list(v, kind):
    if isinstance(v, kind):
        return [v], False
    if isinstance(v, Sequence) and not isinstance(v, str):
        v = list(v)
        if not v:
            raise ValueError("an empty batch cannot be simulated")
        return v, True
    raise TypeError(f"expected a {kind.__name__} or a sequence of them, got {type(v).__name__}")


def initial_pressures(p0, offset0, span):
    """True chamber pressures at t = 0 for the scenarios' ``p0`` (kPa), given the runs' sensor errors.

    Under a feedback controller (``controller.capabilities.feedback``, the default) a chamber with
    ``p0 > 0`` has been held at ``p0`` *as its sensor reads it* (the bumpless start of a loop that
    regulates the reading), so it truly holds the pressure whose reading is ``p0``
    (:func:`~mimo_cmp.plants.actuators.held_reading_inverse`); a chamber at ``p0 = 0`` is vented (its
    valve at 0 V) and at 0. Without sensor errors this is ``p0``. (An open-loop schedule holds the
    chambers by its command: there the true pressure is ``p0``.)
    """
    return held_reading_inverse(p0, offset0, span)


def _describe_all(scenarios):
    done = {}
    return [done[id(sc)] if id(sc) in done else done.setdefault(id(sc), sc.to_dict()) for sc in scenarios]


#: batches of at least this many runs linearise their heads for the integrator check in a thread
#: (:func:`~mimo_cmp.sim.checks.warm_rates`) while the noise is drawn
WARM_RATES_MIN = 64


#: a batch whose controller runs inside the engine draws its noise in this many parts, each while the
#: engine runs the part before (the first part before the engine starts)
NOISE_CHUNKS = 4


def _noise_chunks(B):
    """``[(lo, hi), ...]``: runs ``lo .. hi - 1`` of each part, whole lane groups (:data:`~mimo_cmp.codegen.LANES`)."""
    from mimo_cmp.codegen import LANES

    G = -(-B // LANES)
    edges = sorted({round(i * G / NOISE_CHUNKS) for i in range(NOISE_CHUNKS + 1)})
    return [(LANES * g0, min(B, LANES * g1)) for g0, g1 in zip(edges[:-1], edges[1:])]


def _draw_noise(out, seeds, lo, hi, std):
    """Runs ``lo .. hi - 1`` of :func:`noise_by_run` into ``out`` (B, n, 4): the same numbers."""
    n = out.shape[1]
    for b in range(lo, hi):
        np.random.default_rng(int(seeds[b])).standard_normal((n, 4), out=out[b])
    out[lo:hi] *= std


def _run_fused(eng, kernel, n, progress, draw, chunks):
    """The whole closed loop in the compiled engine, with ``progress`` called as the Python loop calls it.

    ``chunks`` are the parts of the batch whose noise ``draw(lo, hi)`` has still to draw after the first
    (whole lane groups): each part is drawn here while the engine runs the part before, in a thread (the
    engine's C releases the GIL), so the noise costs little more than its first part.
    """
    from mimo_cmp.codegen import LANES

    if len(chunks) == 1:
        if progress is None:
            eng.run_kernel(kernel, 0, n)
        else:
            k0 = 0
            for k in range(0, n, 100):
                eng.run_kernel(kernel, k0, k + 1)
                k0 = k + 1
                progress(k, n)
            eng.run_kernel(kernel, k0, n)
    else:
        errors = []

        def run(groups):
            try:
                eng.run_kernel(kernel, 0, n, groups)
            except BaseException as exc:  # noqa: BLE001 - raised in the caller's thread below
                errors.append(exc)

        for i, (lo, hi) in enumerate(chunks):
            worker = threading.Thread(target=run, args=((lo // LANES, -(-hi // LANES)),), name="mimo_cmp-engine",
                                      daemon=True)
            worker.start()
            try:
                if i + 1 < len(chunks):
                    draw(*chunks[i + 1])
            finally:
                worker.join()
            if errors:
                raise errors[0]
        eng.raise_kernel_failure()
    kernel.finish()


def noise_by_run(seeds, n_steps, std):
    """Sensor noise of a batch, run-major: ``(B, n_steps, 4)`` kPa, one generator per seed.

    Run ``b`` draws from ``numpy.random.default_rng(seeds[b])`` only, so a run gets the same
    noise alone as inside any batch. (Each run's draws are written where they are drawn; the
    engines read this layout.)
    """
    out = np.empty((len(seeds), n_steps, 4))
    _draw_noise(out, seeds, 0, len(seeds), std)
    return out


def noise_matrix(seeds, n_steps, std):
    """Sensor noise of a batch, ``(n_steps, B, 4)`` kPa: :func:`noise_by_run`, time-major."""
    return np.ascontiguousarray(noise_by_run(seeds, n_steps, std).transpose(1, 0, 2))


def simulate(plant, controller, scenario, *, seeds=None, n_substeps: int = SIM_SUBSTEPS, delay: int = 0,
             record_states: bool = False, progress=None, engine: str = "auto", fuse: str = "auto") -> SimResult:
    """Simulate the closed loop on the nonlinear head.

    Parameters
    ----------
    plant : Plant or sequence of Plant
        The truth. A sequence (length B) simulates a batch; all members must
        share actuator and sensor parameters (they differ in the head).
    controller : Controller
        Stepped with arrays ``(B, 4)``; it is ``reset`` at the start.
    scenario : Scenario or sequence of Scenario
        Setpoint schedule, initial pressures and default noise seed. A
        sequence (same duration and dt) makes a batch.
    seeds : int or sequence of int, optional
        Noise seeds per run (default: each scenario's ``seed``). A sequence
        makes a batch. Batches of plants, scenarios and seeds must have equal
        lengths, or length 1 (then they are shared by every run). A run's seed also
        draws its sensor errors (:func:`~mimo_cmp.plants.actuators.sensor_errors`).
    n_substeps : int
        RK4 steps per sample (default :data:`~mimo_cmp.plants.head.SIM_SUBSTEPS`, 3: 3.3 ms at dt = 10 ms).
    delay : int
        Computation delay, whole samples: the command computed at sample ``k`` reaches the
        D/A converter at sample ``k + delay`` (the valves hold the bumpless start command
        until then). Default 0: the command is applied in the sample it is computed in.
    record_states : bool
        Keep the full state trajectory in ``SimResult.x``.
    progress : callable, optional
        Called as ``progress(k, n)`` every 100 samples.
    engine : {"auto", "compiled", "numpy"}
        ``"auto"`` (default): the compiled engine where a C compiler is available, else NumPy
        (:mod:`mimo_cmp.sim.engine`); ``"compiled"`` raises if it is not available;
        ``"numpy"`` is the reference path.
    fuse : {"auto", "on", "off"}
        Whether a controller that has an engine kernel (:meth:`Controller.engine_kernel
        <mimo_cmp.controllers.base.Controller.engine_kernel>`: the paper's PI) is run inside the
        compiled engine's C loop instead of being called from Python every sample: the same numbers
        to the bit, without the per-sample Python (a batch of 1000 runs about twice as fast), but
        with no per-sample compute time (``step_time`` is NaN). ``"auto"`` (default): for batches of
        :data:`FUSE_MIN` runs or more; ``"on"``: whenever possible; ``"off"``: never. Never fused: the
        NumPy engine, sensor freeze or dropout events (edited in Python), controllers without a kernel.
        ``meta["engine"]["controller_in_engine"]`` says whether it was.

    Returns
    -------
    SimResult
        Arrays ``(n, 4)`` for one run, ``(n, B, 4)`` for a batch. ``meta`` records the
        engine, the checks and the sensor errors of every run.

    Raises
    ------
    ValueError
        Inconsistent batches, a controller returning the wrong shape or NaN, an integrator step
        too long for the head, set pressures the valves or the sensor cannot reach
        (:func:`~mimo_cmp.sim.checks.check_run`).
    FloatingPointError
        The state became non-finite.
    """
    plants, batched_p = _as_list(plant, Plant)
    scenarios, batched_c = _as_list(scenario, Scenario)
    if seeds is None:
        seed_list, batched_s = [sc.seed for sc in scenarios], False
    elif isinstance(seeds, (str, bytes)) or not isinstance(seeds, Sequence | np.ndarray):
        seed_list, batched_s = [validation.seed("seeds", seeds)], False
    else:
        seed_list, batched_s = [validation.seed(f"seeds[{i}]", s) for i, s in enumerate(seeds)], True
        if not seed_list:
            raise ValueError("an empty batch cannot be simulated")
    lengths = {len(plants), len(scenarios), len(seed_list)} - {1}
    if len(lengths) > 1:
        raise ValueError(
            f"{len(plants)} plants, {len(scenarios)} scenarios and {len(seed_list)} seeds: "
            "batch lengths must match or be 1"
        )
    B = lengths.pop() if lengths else 1
    plants = plants * B if len(plants) == 1 else plants
    scenarios = scenarios * B if len(scenarios) == 1 else scenarios
    seed_list = seed_list * B if len(seed_list) == 1 else seed_list
    scenario = scenarios[0]
    if any(abs(sc.duration - scenario.duration) > 1e-12 or sc.dt != scenario.dt for sc in scenarios):
        raise ValueError("all scenarios of a batch must have the same duration and dt")
    act, sen = plants[0].actuator, plants[0].sensor
    if any((p.actuator is not act and p.actuator != act) or (p.sensor is not sen and p.sensor != sen)
           for p in plants[1:]):
        raise ValueError("all plants of a batch must share actuator and sensor parameters")
    n_substeps = validation.positive_int("n_substeps", n_substeps)
    delay = validation.nonnegative_int("delay", delay)
    engine = validation.choice("engine", engine, ENGINES)
    fuse = validation.choice("fuse", fuse, FUSE)
    if abs(controller.dt - scenario.dt) > 1e-12:
        raise ValueError(f"controller dt {controller.dt} s differs from scenario dt {scenario.dt} s")
    # a large batch's heads are linearised for the integrator check on the other core while the noise is
    # drawn (LAPACK and NumPy release the GIL); the check itself runs here, on the cached rates
    warm = None
    if B >= WARM_RATES_MIN:
        warm = threading.Thread(target=warm_rates, args=(plants, scenarios), name="mimo_cmp-check", daemon=True)
        warm.start()
    heads = [p.head for p in plants]
    n = scenario.n_steps
    t = scenario.time()
    if all(sc is scenario for sc in scenarios):  # one scenario object for the whole batch: one schedule
        ref = np.ascontiguousarray(np.broadcast_to(scenario.reference(t)[:, None, :], (n, B, 4)))
    else:
        refs = {}  # a batch often repeats one scenario object: its schedule is evaluated once
        ref = np.stack([refs[id(sc)] if id(sc) in refs else refs.setdefault(id(sc), sc.reference(t))
                        for sc in scenarios], axis=1)  # (n, B, 4)
    # a batch that may run its controller inside the engine draws the noise of its first lane groups now and
    # the rest while the engine runs the groups before (_run_fused); if it does not, the rest is drawn before
    # the first sample (the same numbers either way); any other run draws it all now
    want_fuse = fuse == "on" or (fuse == "auto" and B >= FUSE_MIN)
    pipeline = progress is None and engine != "numpy" and want_fuse and hasattr(controller, "engine_kernel")
    noise = np.empty((B, n, 4))
    chunks = _noise_chunks(B) if pipeline else [(0, B)]
    _draw_noise(noise, seed_list, *chunks[0], sen.noise_std)
    if sen.offset_max or sen.span_max or sen.drift_max:
        offset0, span, drift = sensor_errors(seed_list, sen)
    else:
        offset0 = span = drift = np.zeros((B, 4))
    if warm is not None:
        warm.join()
    checks = check_run(plants, scenarios, n_substeps=n_substeps)
    p0 = np.stack([sc.p0 for sc in scenarios])
    feedback = getattr(getattr(controller, "capabilities", None), "feedback", True)
    prm = prepare(heads)
    x, u0 = steady_state(initial_pressures(p0, offset0, span) if feedback else p0, prm)
    ev = EventSchedule.build([sc.events for sc in scenarios], t, scenario.dt)
    u0_da = saturate_command(u0, act)
    eng = make_engine(EngineSetup(heads=heads, act=act, sen=sen, x0=x, u0=u0_da, noise=noise, offset0=offset0,
                                  span=span, drift=drift, t=t, dt=scenario.dt, n_substeps=n_substeps, delay=delay,
                                  ev=ev, record_states=record_states, prm=prm), engine)
    buf = eng.buf
    y_rec, u_rec = buf.y, buf.u
    step_time = np.empty(n)
    status = np.empty(n, dtype=object)
    fallback = np.zeros(n, dtype=bool)
    flags = {}
    p_max = sen.p_max
    edits = ev.freeze is not None or ev.dropout is not None

    controller.reset(y0=x[:, SL_P].copy(), u0=u0_da.copy())
    kernel = None
    if want_fuse and not edits and hasattr(eng, "run_kernel"):
        kernel = controller.engine_kernel(ref)
    if kernel is None:
        for lo, hi in chunks[1:]:  # the noise not drawn yet
            _draw_noise(noise, seed_list, lo, hi, sen.noise_std)
        at_rail = eng.read(0)
    else:
        _run_fused(eng, kernel, n, progress, lambda lo, hi: _draw_noise(noise, seed_list, lo, hi, sen.noise_std),
                   chunks)
        step_time[:] = np.nan
        status[:] = "ok"
        rail = y_rec[:n] >= p_max
        if rail.any():  # as the loop below records them, reading by reading
            flags["sensor_saturated"] = rail
            status[rail.any(axis=(1, 2))] = "sensor_saturated"
    perf = _time.perf_counter
    step = controller.step
    for k in range(0 if kernel is None else n, n):
        y = y_rec[k]
        if edits:
            if ev.freeze is not None:
                # a frozen sensor repeats what it read on the sample before (the value at t_start stays)
                y[...] = np.where(ev.freeze[k], y_rec[k - 1] if k > 0 else y, y)
            if ev.dropout is not None:
                y[...] = np.where(ev.dropout[k], ev.dropout_value[k], y)
            at_rail = int(np.count_nonzero(y >= p_max))
        t0 = perf()
        u = step(y, ref[k])
        step_time[k] = perf() - t0
        u = np.asarray(u, dtype=float)
        if u.shape != (B, 4):
            raise ValueError(f"{type(controller).__name__}.step returned shape {u.shape}, expected {(B, 4)}")
        u_rec[k] = u
        info = controller.info
        if info is not None:
            status[k] = info.status
            fallback[k] = bool(info.fallback)
            if info.flags:
                for name, v in info.flags.items():
                    if name not in flags:
                        flags[name] = np.zeros((n, B, 4), dtype=bool)
                    flags[name][k] = v
        else:
            status[k] = "ok"
        if at_rail:
            # a reading at the top of the measuring range is a saturated sensor: the pressure may be anywhere above
            if "sensor_saturated" not in flags:
                flags["sensor_saturated"] = np.zeros((n, B, 4), dtype=bool)
            flags["sensor_saturated"][k] = y >= p_max
            if status[k] == "ok":
                status[k] = "sensor_saturated"
        at_rail = eng.advance(k)
        if progress is not None and k % 100 == 0:
            progress(k, n)

    single = not (batched_p or batched_s or batched_c)
    sq = (lambda a: a[:, 0]) if single else (lambda a: a)
    meta = {
        "scenario": scenarios[0].to_dict() if single else _describe_all(scenarios),
        "controller": controller.describe(),
        "seeds": seed_list if not single else seed_list[0],
        "n_substeps": int(n_substeps),
        "delay_samples": int(delay),
        "dt": scenario.dt,
        "engine": {**eng.describe(), "controller_in_engine": kernel is not None},
        "checks": checks,
        "sensor_errors": {"offset_kpa": sq(offset0[None])[0].tolist() if single else offset0.tolist(),
                          "span": sq(span[None])[0].tolist() if single else span.tolist(),
                          "drift_kpa_per_s": sq(drift[None])[0].tolist() if single else drift.tolist()},
    }
    if "sensor_saturated" in flags:
        meta["checks"] = {**checks, "warnings": checks["warnings"] + [
            f"sensor saturated: {int(flags['sensor_saturated'].sum())} readings at the top of the range "
            f"(p_max = {p_max:g} kPa); the true pressure may be anywhere above"]}
    return SimResult(
        t=t, y=sq(y_rec[:n]), p=sq(buf.p[:n]), u=sq(u_rec), u_valve=sq(buf.uv), r=sq(ref),
        x=None if buf.x is None else sq(buf.x), step_time=step_time, status=status, fallback=fallback,
        flags={name: sq(v) for name, v in flags.items()}, meta=meta, p0=p0[0].copy() if single else p0.copy(),
    )
