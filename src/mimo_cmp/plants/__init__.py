"""The polishing head: parameters, nonlinear equations, actuators and sensors, linear models."""

from mimo_cmp.plants.params import ActuatorParams, HeadParams, Plant, SensorParams

__all__ = ["ActuatorParams", "HeadParams", "Plant", "SensorParams"]
