"""The simulator's engines: the compiled one (generated C) agrees with the NumPy one it is generated from.

The compiled engine evaluates the same expressions in the same order as NumPy (only ``tanh``
comes from the C library), so open-loop pressures agree to round-off and closed loops agree to the
noise level (in practice bit for bit, unless a reading falls on the other side of an A/D step).
Speed is measured by the ``benchmark`` study, never asserted here.
"""

import os

import numpy as np
import pytest

from mimo_cmp.controllers.base import Controller, OpenLoop, StepInfo
from mimo_cmp.controllers.pi import IntegralSeparationPI
from mimo_cmp.evaluation.baselines import perturbed_plants
from mimo_cmp.sim import Scenario, simulate
from mimo_cmp.sim.engine import engine_mode
from mimo_cmp.units import psi_to_kpa
from mimo_cmp.sim.events import (
    Leak,
    NoiseBurst,
    PadLoad,
    SensorBias,
    SensorDrift,
    SensorDropout,
    SensorFreeze,
    SupplyDrop,
    SupplyLoss,
    ValveStick,
)

pytestmark = pytest.mark.skipif(engine_mode() != "compiled", reason="no C compiler: the NumPy engine runs alone")

FIELDS = ("y", "p", "u", "u_valve")


@pytest.fixture(scope="module")
def step():
    return Scenario.step_psi(before_psi=[0, 3.5, 0, 0], after_psi=[1.0, 3.5, 0.5, 0], duration=2.0, seed=7)


def _both(*args, **kw):
    return simulate(*args, engine="numpy", **kw), simulate(*args, engine="compiled", **kw)


def test_the_engines_are_recorded(default_plant, step):
    a, b = _both(default_plant, IntegralSeparationPI.paper_table2(), step)
    assert a.meta["engine"]["mode"] == "numpy" and b.meta["engine"]["mode"] == "compiled"
    assert b.meta["engine"]["library"].endswith(".so") and b.meta["engine"]["compiler"]


def test_open_loop_replay_agrees_to_round_off(default_plant):
    # random commands slam the valves (flow clip, dead band, hysteresis on both branches)
    rng = np.random.default_rng(3)
    t = np.arange(0, 3.0, 0.1)
    ctrl = OpenLoop(times=t, commands=rng.uniform(0, 4, (t.size, 4)))
    sc = Scenario(3.0, [0.0], [np.zeros(4)], seed=4)
    a, b = _both(default_plant, ctrl, sc, record_states=True)
    # the valves act on the same commands; the states differ by tanh's last bit at most
    np.testing.assert_array_equal(a.u_valve, b.u_valve)
    assert np.max(np.abs(a.x - b.x)) < 1e-10
    assert np.max(np.abs(a.p - b.p)) < 1e-10  # kPa


ALL_EVENTS = (Leak(chamber=1, t_start=0.4), PadLoad(t_start=0.5, volume=[1.0, 0.5, 0.3, 0.1], ramp=0.1),
              SupplyDrop(t_start=0.9, t_end=1.4, fraction=0.2), ValveStick(chamber=2, t_start=0.3, t_end=0.6),
              SensorFreeze(chamber=3, t_start=1.0, t_end=1.2), SensorDropout(chamber=4, t_start=1.5, t_end=1.6),
              SensorBias(chamber=4, t_start=0.2, bias=0.3), SensorDrift(chamber=1, t_start=0.2, rate=0.1),
              NoiseBurst(chamber=2, t_start=1.1, t_end=1.3, factor=4.0), SupplyLoss(t_start=1.7, t_end=1.8))


@pytest.mark.parametrize("delay", [0, 2], ids=["no-delay", "delay-2"])
def test_closed_loop_with_every_event_agrees(default_plant, step, delay):
    sc = Scenario(step.duration, step.times, step.setpoints, p0=step.p0, seed=7, events=ALL_EVENTS)
    a, b = _both(default_plant, IntegralSeparationPI.paper_table2(), sc, delay=delay)
    # to the noise level everywhere (0.0138 kPa), and bit for bit on the commands here
    for f in FIELDS:
        assert np.max(np.abs(getattr(a, f) - getattr(b, f))) < default_plant.sensor.noise_std, f
    np.testing.assert_array_equal(a.u_valve, b.u_valve)


def test_batch_of_perturbed_plants_agrees_and_members_are_independent(default_plant, step):
    plants = perturbed_plants(default_plant, 4, 11)
    a, b = _both(plants, IntegralSeparationPI.paper_table2(), step, seeds=[1, 2, 3, 4])
    assert np.max(np.abs(a.p - b.p)) < 1e-9
    # a run gives the same bits alone as in the batch
    alone = simulate(plants[2], IntegralSeparationPI.paper_table2(), step, seeds=3)
    for f in FIELDS:
        np.testing.assert_array_equal(getattr(b[2], f), getattr(alone, f))


def test_record_states_in_the_compiled_engine(default_plant, step):
    res = simulate(default_plant, IntegralSeparationPI.paper_table2(), step, record_states=True, engine="compiled")
    assert res.x.shape == (step.n_steps, 15)
    np.testing.assert_array_equal(res.x[:, :4], res.p)


class _Nan(Controller):
    name = "nan_at_k"

    def __init__(self, k, dt=0.01):
        super().__init__(dt=dt)
        self.k = k

    def reset(self, *, y0=None, u0=None):
        self._n = 0
        self._info = None

    def step(self, y, r):
        self._n += 1
        self._info = StepInfo(saturated=np.zeros(np.shape(y), dtype=bool))
        return np.full(np.shape(y), np.nan if self._n > self.k else 0.5)


@pytest.mark.parametrize("engine", ["numpy", "compiled"])
def test_a_nan_command_stops_both_engines(default_plant, step, engine):
    with pytest.raises(ValueError, match="NaN or inf"):
        simulate(default_plant, _Nan(5), step, engine=engine)


def test_the_pi_fast_path_is_bit_identical_to_the_vectorised_step(default_plant):
    """One run takes the Python-float path of the paper's PI; a batch the NumPy one: the same bits."""

    class Vectorised(IntegralSeparationPI):
        def _step_one(self, y, r):
            return None

    for sc in (Scenario.step_psi(before_psi=[0] * 4, after_psi=[0.5, 1, 1.5, 2], duration=3.0, seed=0),
               Scenario.step_psi(before_psi=[1, 1, 1, 1], after_psi=[0, 2, 0, 1], duration=3.0, seed=5)):
        for table in ("paper_table2", "paper_table3"):
            fast = simulate(default_plant, getattr(IntegralSeparationPI, table)(), sc)
            slow = simulate(default_plant, getattr(Vectorised, table)(), sc)
            for f in FIELDS:
                np.testing.assert_array_equal(getattr(fast, f), getattr(slow, f))


def test_a_run_in_a_part_filled_lane_group_is_the_run_alone(default_plant, step):
    """Lanes of 8: in a batch of 11 the last group holds runs 8-10 and five copies of run 10."""
    from mimo_cmp.codegen import LANES

    plants = perturbed_plants(default_plant, LANES + 3, 5)
    seeds = list(range(20, 20 + LANES + 3))
    batch = simulate(plants, IntegralSeparationPI.paper_table2(), step, seeds=seeds, engine="compiled")
    for b in (0, LANES, LANES + 2):
        alone = simulate(plants[b], IntegralSeparationPI.paper_table2(), step, seeds=seeds[b], engine="compiled")
        for f in FIELDS:
            np.testing.assert_array_equal(getattr(batch[b], f), getattr(alone, f))


def test_the_numbers_do_not_depend_on_the_threads(default_plant, step, monkeypatch):
    from mimo_cmp.sim.engine import PAR_MIN, compiled_library

    if not compiled_library().openmp:
        pytest.skip("compiled without OpenMP")
    plants = perturbed_plants(default_plant, PAR_MIN + 5, 2)
    seeds = list(range(PAR_MIN + 5))
    out = {}
    for n in ("1", "2"):
        monkeypatch.setenv("MIMO_CMP_THREADS", n)
        out[n] = simulate(plants, IntegralSeparationPI.paper_table2(), step, seeds=seeds, engine="compiled")
        assert out[n].meta["engine"]["threads"] == int(n)
        assert out[n].meta["engine"]["threads_reason"] == "MIMO_CMP_THREADS"
    for f in FIELDS:
        np.testing.assert_array_equal(getattr(out["1"], f), getattr(out["2"], f))


def test_the_engine_threads_rule(monkeypatch):
    from mimo_cmp.sim.engine import PAR_MIN, engine_threads

    monkeypatch.delenv("MIMO_CMP_THREADS", raising=False)
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    assert engine_threads(PAR_MIN - 1) == (1, f"batch of {PAR_MIN - 1} runs (< {PAR_MIN})")
    assert engine_threads(1000, openmp=False) == (1, "compiled without OpenMP")
    n, why = engine_threads(1000)
    assert why.startswith("auto:") and 1 <= n <= (os.cpu_count() or 1)
    monkeypatch.setenv("OMP_NUM_THREADS", "3")
    assert engine_threads(1000) == (3, "OMP_NUM_THREADS")
    monkeypatch.setenv("MIMO_CMP_THREADS", "2")
    assert engine_threads(1000) == (2, "MIMO_CMP_THREADS")
    for bad in ("0", "two", "-1"):
        monkeypatch.setenv("MIMO_CMP_THREADS", bad)
        with pytest.raises(ValueError, match="MIMO_CMP_THREADS must be a positive integer"):
            engine_threads(1000)


def test_the_engine_records_its_lanes_and_functions(default_plant, step):
    from mimo_cmp.codegen import LANES

    e = simulate(default_plant, IntegralSeparationPI.paper_table2(), step, engine="compiled").meta["engine"]
    assert e["lanes"] == LANES and e["threads"] == 1
    assert e["tanh"] in ("libm", "libmvec-sse", "libmvec-avx2", "libmvec-avx512")


# --- the paper's PI inside the engine's loop (simulate(fuse=...)) ---------------------------------

PHYSICAL_EVENTS = tuple(e for e in ALL_EVENTS if not isinstance(e, SensorFreeze | SensorDropout))


def _bits(a):
    return np.ascontiguousarray(a).view(np.uint64)


@pytest.mark.parametrize("delay", [0, 2], ids=["no-delay", "delay-2"])
def test_the_pi_inside_the_engine_gives_the_bits_of_its_python_step(default_plant, step, delay):
    """Every field, the integrators and the last step's flags, bit for bit (signed zeros included).

    11 runs (a part-filled lane group), per-run gains, a zone that vents (set point 0 after 0.8 s),
    every physical event, with and without a computation delay.
    """
    from mimo_cmp.codegen import LANES

    B = LANES + 3
    set_psi = np.array([[1.0, 3.5, 0.5, 0.0], [1.0, 0.0, 2.0, 1.5]])
    sc = Scenario(2.0, [0.0, 0.8], psi_to_kpa(set_psi), p0=step.p0, seed=7, events=PHYSICAL_EVENTS)
    plants = perturbed_plants(default_plant, B, 3)
    rng = np.random.default_rng(1)
    kp = IntegralSeparationPI.paper_table2().kp * rng.uniform(0.7, 1.3, (B, 4))
    ki = IntegralSeparationPI.paper_table2().ki * rng.uniform(0.7, 1.3, (B, 4))
    out = {}
    for fuse in ("off", "on"):
        ctrl = IntegralSeparationPI.paper_table2().with_gains(kp, ki)
        res = simulate(plants, ctrl, sc, seeds=list(range(B)), delay=delay, fuse=fuse, record_states=True)
        out[fuse] = res, ctrl._integ.copy(), ctrl.info
    (a, ia, fa), (b, ib, fb) = out["off"], out["on"]
    assert a.meta["engine"]["controller_in_engine"] is False and b.meta["engine"]["controller_in_engine"] is True
    for f in (*FIELDS, "x"):
        np.testing.assert_array_equal(_bits(getattr(a, f)), _bits(getattr(b, f)), err_msg=f)
    np.testing.assert_array_equal(_bits(ia), _bits(ib))
    np.testing.assert_array_equal(fa.saturated, fb.saturated)
    np.testing.assert_array_equal(fa.integrating, fb.integrating)
    assert fb.integrating.any() and not fb.integrating.all()  # the flags say something here
    assert np.isnan(b.step_time).all() and np.isfinite(a.step_time).all()
    from mimo_cmp.metrics import compute_time

    assert compute_time(a)["median"] > 0
    with pytest.raises(ValueError, match="fuse='off'"):
        compute_time(b)
    assert list(a.status) == list(b.status)


def test_when_the_controller_runs_inside_the_engine(default_plant, step):
    from mimo_cmp.controllers.decoupling import PrecompensatedPI
    from mimo_cmp.sim.simulator import FUSE_MIN

    pi = IntegralSeparationPI.paper_table2()
    fused = lambda res: res.meta["engine"]["controller_in_engine"]  # noqa: E731
    small = perturbed_plants(default_plant, 3, 0)
    assert not fused(simulate(small, pi, step, seeds=[0, 1, 2]))                   # auto: fewer than FUSE_MIN runs
    assert fused(simulate(small, pi, step, seeds=[0, 1, 2], fuse="on"))
    assert not fused(simulate(small, pi, step, seeds=[0, 1, 2], fuse="on", engine="numpy"))
    frozen = Scenario(step.duration, step.times, step.setpoints, p0=step.p0, seed=7,
                      events=(SensorFreeze(chamber=3, t_start=1.0, t_end=1.2),))
    assert not fused(simulate(small, pi, frozen, seeds=[0, 1, 2], fuse="on"))      # edited in Python
    big = perturbed_plants(default_plant, FUSE_MIN, 0)
    short = Scenario(0.2, step.times[:1], step.setpoints[:1], p0=step.p0, seed=7)
    assert fused(simulate(big, pi, short, seeds=list(range(FUSE_MIN))))
    assert not fused(simulate(big, pi, short, seeds=list(range(FUSE_MIN)), fuse="off"))
    # a subclass with its own step is called from Python
    assert PrecompensatedPI.engine_kernel is IntegralSeparationPI.engine_kernel
    assert PrecompensatedPI().engine_kernel(np.zeros((5, 2, 4))) is None
    # gains of another batch size: the ordinary step raises its own error
    assert pi.with_gains(np.ones((3, 4)), np.ones((3, 4))).engine_kernel(np.zeros((5, 2, 4))) is None
    with pytest.raises(ValueError, match="fuse"):
        simulate(default_plant, pi, step, fuse="yes")


@pytest.mark.parametrize("B", [3, 27], ids=["one-group", "noise-in-parts"])
def test_a_nan_inside_the_engine_loop_stops_it_where_it_arises(default_plant, step, B):
    """A NaN set point reaches the valves as a NaN command (NumPy's maximum keeps it, so does the C): refused.

    With 27 runs (4 lane groups) the noise is drawn in parts while the engine runs in a thread: the
    failure of a group in that thread is raised after the last part.
    """
    class NanFrom(IntegralSeparationPI):
        def engine_kernel(self, ref):
            k = super().engine_kernel(ref)
            k.ref[40:, B - 2, 2] = np.nan
            return k

    plants = perturbed_plants(default_plant, B, 0)
    with pytest.raises(ValueError, match="NaN or inf"):
        simulate(plants, NanFrom.paper_table2(), step, seeds=list(range(B)), fuse="on")


def test_the_noise_drawn_in_parts_is_the_noise_drawn_at_once():
    from mimo_cmp.sim.simulator import _draw_noise, _noise_chunks, noise_by_run

    for B in (1, 7, 8, 9, 27, 1000):
        chunks = _noise_chunks(B)
        assert chunks[0][0] == 0 and chunks[-1][1] == B and all(a[1] == b[0] for a, b in zip(chunks, chunks[1:]))
        assert all(lo % 8 == 0 for lo, _ in chunks) and len(chunks) <= 4
    seeds = list(range(5, 32))
    out = np.empty((27, 50, 4))
    for lo, hi in reversed(_noise_chunks(27)):
        _draw_noise(out, seeds, lo, hi, 0.3)
    np.testing.assert_array_equal(out, noise_by_run(seeds, 50, 0.3))


def test_progress_is_reported_as_the_python_loop_reports_it(default_plant, step):
    calls = {}
    for fuse in ("off", "on"):
        seen = []
        simulate(perturbed_plants(default_plant, 2, 0), IntegralSeparationPI.paper_table2(), step, seeds=[0, 1],
                 fuse=fuse, progress=lambda k, n, seen=seen: seen.append((k, n)))
        calls[fuse] = seen
    assert calls["on"] == calls["off"] == [(k, step.n_steps) for k in range(0, step.n_steps, 100)]


def test_saturated_readings_are_flagged_inside_the_engine_as_in_the_python_loop(default_plant):
    """p_max = 15 kPa (psi typed for kPa): the overshoot pins readings at the rail; the same flags and statuses."""
    import warnings

    from mimo_cmp.sim.checks import SensorRangeWarning

    plant = default_plant.replace(sensor=default_plant.sensor.replace(p_max=15.0))
    sc = Scenario(1.5, [0.0], [[0.0, 0.0, 0.0, 14.0]], seed=2)
    out = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", SensorRangeWarning)
        for fuse in ("off", "on"):
            out[fuse] = simulate([plant] * 3, IntegralSeparationPI.paper_table2(), sc, seeds=[2, 3, 4], fuse=fuse)
    a, b = out["off"], out["on"]
    assert b.meta["engine"]["controller_in_engine"]
    assert a.flags["sensor_saturated"].any()
    np.testing.assert_array_equal(a.flags["sensor_saturated"], b.flags["sensor_saturated"])
    assert list(a.status) == list(b.status) and "sensor_saturated" in set(b.status)
    assert a.meta["checks"]["warnings"] == b.meta["checks"]["warnings"]
