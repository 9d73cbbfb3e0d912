"""Shared fixtures: the calibrated default plant and a noise-free, ideal-actuator variant."""

import matplotlib

matplotlib.use("Agg")  # headless: plots are only checked, never shown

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
