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
    """The default head with ideal sensors and actuators: no noise, no dead band, no quantisation."""
    return default_plant.replace(
        sensor=default_plant.sensor.replace(noise_std=0.0, adc_bits=0),
        actuator=default_plant.actuator.replace(deadband=0.0, dac_bits=0),
    )
