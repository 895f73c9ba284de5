"""Sensor models (camera and depth): :mod:`synth.sensors.base` has the interface; this package
owns the registry, one table of the models by name."""

from synth.errors import SynthError
from synth.sensors.azure_kinect import (AzureKinectNFOVBinned, AzureKinectNFOVUnbinned, AzureKinectWFOVBinned,
                                        AzureKinectWFOVUnbinned, IPhoneLiDAR)
from synth.sensors.base import CleanFrame, IdealSensor, Sensor, SensorOutput
from synth.sensors.params import SensorParams

SENSORS: dict[str, type] = {cls.name: cls for cls in (
    IdealSensor, AzureKinectNFOVUnbinned, AzureKinectNFOVBinned, AzureKinectWFOVBinned, AzureKinectWFOVUnbinned,
    IPhoneLiDAR)}


def create_sensor(name: str, params: SensorParams | dict | None = None, **overrides) -> Sensor:
    """A sensor by registry name, from its parameter model (``spec.sensor.params``), a mapping, or
    keyword overrides; bad parameters raise one ``sensor.params.<field>: ...`` line."""
    if name not in SENSORS:
        raise SynthError(f"sensor: unknown sensor {name!r} (choose from {', '.join(SENSORS)})")
    return SENSORS[name](params if params is not None else overrides)


__all__ = ["SENSORS", "CleanFrame", "Sensor", "SensorOutput", "create_sensor"]
