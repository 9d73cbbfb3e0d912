"""Shared fixtures: the calibrated default plant, a noise-free, ideal-actuator variant, and the response times
of a controller with and without a computation delay."""

import matplotlib

matplotlib.use("Agg")  # headless: plots are only checked, never shown

import numpy as np  # noqa: E402
import pytest  # noqa: E402

from mimo_cmp.plants.params import Plant  # noqa: E402


@pytest.fixture(scope="session")
def default_plant() -> Plant:
    """The calibrated plant shipped with the package (noise, dead band and D/A on)."""
    return Plant.default()


@pytest.fixture(scope="session")
def quiet_plant(default_plant) -> Plant:
    """The default head with ideal sensors and actuators: no noise, no sensor error, no dead band, no
    hysteresis, no quantisation (the head's own physics, its leak included, unchanged)."""
    return default_plant.replace(
        sensor=default_plant.sensor.replace(noise_std=0.0, adc_bits=0, offset_max=0.0, span_max=0.0, drift_max=0.0),
        actuator=default_plant.actuator.replace(deadband=0.0, dac_bits=0, hysteresis=0.0),
    )


@pytest.fixture(scope="session")
def delay_response_times(default_plant):
    """``times(name, design, scenario_names) -> (free, late, told)``: response times (s) of the registered
    controller ``name`` on those suite entries (seed 0, told their wall limits) without delay, with one sample
    of computation delay, and with one sample told to it (``delay=1``)."""
    from mimo_cmp import scenarios as S
    from mimo_cmp.evaluation.table import controller_rows
    from mimo_cmp.registry import make

    def times(name, design, scenario_names):
        entries = [e for e in S.suite(seed=0) if e.name in scenario_names]

        def run(ctrl, delay):
            rows = controller_rows(name, ctrl, entries, design, default_plant, delay=delay)[0]
            return np.array([rows[e.name]["response_time_s"] for e in entries])

        return run(make(name, design), 0), run(make(name, design), 1), run(make(name, design, delay=1), 1)

    return times
