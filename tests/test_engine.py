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
