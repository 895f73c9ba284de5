"""Sensor models (camera and depth): :mod:`synth.sensors.base` has the interface and registry."""

from synth.sensors.base import SENSORS, CleanFrame, Sensor, SensorOutput, create_sensor

__all__ = ["SENSORS", "CleanFrame", "Sensor", "SensorOutput", "create_sensor"]
