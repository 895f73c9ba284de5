"""The depth tolerance ``synth check`` applies to a dataset: from the sensor that made it.

A rendered frame through the ideal sensor lands on the model surface to well under a millimetre;
a real sensor does not. ``synth check`` passes an object when the median distance of its
back-projected depth to the model surface is within

    tolerance(z) = base_mm + 0.6745 x sigma(z)

where ``base_mm`` (``--max-mm``, 3 mm) is what annotation and model may disagree by, ``z`` the
object's median depth and ``sigma(z)`` the sensor's random depth error at that distance (1 sigma;
0.6745 sigma is the median of its absolute value). The sensor comes from the dataset's run record
(``synth_run.json``): a generated set records its sensor model (``spec_json.sensor``), an import
the source and the sensor named by ``synth import --sensor`` or known for the source dataset
(:data:`BOP_DATASET_SENSORS`, YCB-Video). A dataset whose sensor is unknown is checked at
``base_mm`` alone, and the check says so.

Noise models (sigma in mm, z in m):

| sensor | sigma(z) | from |
|---|---|---|
| ``ideal`` (render) | 0 | no noise model |
| ``azure_kinect_*`` (model) | ``sigma_1m_mm`` x z | the model's own anchor (``sensor.params.sigma_1m_mm``, 1 mm), linear in z (conservative above 1 m) |
| ``iphone_lidar`` (model) | ``sigma_mm + sigma_per_m_mm`` x z | the model's own parameters |
| ``kinect_v1``, ``asus_xtion``, ``primesense_carmine`` (structured light) | 1.6 x z^2 | Khoshelham & Elberink, Sensors 2012: random error grows with the square of the distance, 4 cm at 5 m |
| ``kinect_v2`` (time of flight) | 1.5 x z | Sarbolandi et al., CVIU 2015: about 1.5 mm at 1 m |
| ``azure_kinect`` (time of flight) | 1.0 x z | Microsoft's depth camera specification (random error) |
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

#: the median of |N(0, sigma)| in units of sigma
HALF_NORMAL_MEDIAN = 0.6745


@dataclass(frozen=True)
class DepthNoise:
    """sigma(z) = a_mm + b_mm x z^exponent (1 sigma random depth error, mm; z in metres)."""

    sensor: str
    a_mm: float
    b_mm: float
    exponent: float
    basis: str

    def sigma_mm(self, z_m: float) -> float:
        return self.a_mm + self.b_mm * max(float(z_m), 0.0) ** self.exponent


REAL_SENSORS: dict[str, DepthNoise] = {
    "kinect_v1": DepthNoise("kinect_v1", 0.0, 1.6, 2.0, "structured light, 4 cm at 5 m (Khoshelham & Elberink 2012)"),
    "asus_xtion": DepthNoise("asus_xtion", 0.0, 1.6, 2.0, "PrimeSense structured light, as kinect_v1"),
    "primesense_carmine": DepthNoise("primesense_carmine", 0.0, 1.6, 2.0, "PrimeSense structured light, as kinect_v1"),
    "kinect_v2": DepthNoise("kinect_v2", 0.0, 1.5, 1.0, "time of flight, ~1.5 mm at 1 m (Sarbolandi et al. 2015)"),
    "azure_kinect": DepthNoise("azure_kinect", 0.0, 1.0, 1.0, "time of flight, ~1 mm at 1 m (device specification)"),
}

#: the sensor of the public BOP datasets, by the dataset folder's name
BOP_DATASET_SENSORS = {"lm": "kinect_v1", "lmo": "kinect_v1", "ycbv": "asus_xtion", "tless": "primesense_carmine",
                       "icbin": "primesense_carmine", "tudl": "kinect_v2"}
#: YCB-Video was captured with an Asus Xtion Pro Live
YCBV_SENSOR = "asus_xtion"


def model_noise(name: str, params: dict | None) -> DepthNoise | None:
    """The noise of a synth sensor model (a generated set), from its parameters."""
    params = params or {}
    if name == "ideal":
        return DepthNoise("ideal", 0.0, 0.0, 1.0, "render, no noise model")
    if name.startswith("azure_kinect"):
        s = float(params.get("sigma_1m_mm", 1.0)) if params.get("temporal_noise", True) else 0.0
        return DepthNoise(name, 0.0, s, 1.0, f"the model's sigma_1m_mm ({s:g} mm), linear in z")
    if name == "iphone_lidar":
        on = params.get("temporal_noise", True)
        a, b = (float(params.get("sigma_mm", 2.0)), float(params.get("sigma_per_m_mm", 6.0))) if on else (0.0, 0.0)
        return DepthNoise(name, a, b, 1.0, f"the model's sigma_mm + sigma_per_m_mm z ({a:g} + {b:g} z mm)")
    return None


@dataclass(frozen=True)
class Tolerance:
    base_mm: float
    noise: DepthNoise | None
    origin: str                  # what said which sensor: "generated (sensor model)", "imported bop (lmo)", ...

    def at(self, z_m: float) -> float:
        return self.base_mm + (HALF_NORMAL_MEDIAN * self.noise.sigma_mm(z_m) if self.noise else 0.0)

    def describe(self) -> str:
        if self.noise is None:
            return f"{self.base_mm:.2f} mm (sensor unknown: {self.origin}; give synth import --sensor)"
        if self.noise.b_mm == 0 and self.noise.a_mm == 0:
            return f"{self.base_mm:.2f} mm (sensor {self.noise.sensor}, {self.origin}: {self.noise.basis})"
        return (f"{self.base_mm:.2f} mm + 0.6745 sigma(z) (sensor {self.noise.sensor}, {self.origin}: "
                f"{self.noise.basis})")


def dataset_sensor(root: Path) -> tuple[str | None, dict | None, str]:
    """(sensor name, model parameters, origin) from the dataset's run record."""
    run = Path(root) / "synth_run.json"
    try:
        rec = json.loads(run.read_text())
    except (OSError, ValueError):
        return None, None, f"no readable {run.name}"
    if not isinstance(rec, dict):
        return None, None, f"{run.name} is not a record"
    if isinstance(rec.get("import"), dict):
        imp = rec["import"]
        return imp.get("sensor"), None, f"imported {imp.get('format', '?')}, sensor from {imp.get('sensor_from', '?')}"
    sensor = (rec.get("spec_json") or {}).get("sensor") if isinstance(rec.get("spec_json"), dict) else None
    if isinstance(sensor, dict) and isinstance(sensor.get("name"), str):
        return sensor["name"], sensor.get("params") or {}, "generated, its sensor model"
    return None, None, f"{run.name} names no sensor"


def tolerance_for(root: Path, base_mm: float, sensor: str | None = None) -> Tolerance:
    """The tolerance of ``root`` (``sensor`` overrides the recorded sensor)."""
    if sensor is not None:
        name, params, origin = sensor, None, "--sensor"
    else:
        name, params, origin = dataset_sensor(root)
    if name is None:
        return Tolerance(base_mm, None, origin)
    noise = REAL_SENSORS.get(name) or model_noise(name, params)
    if noise is None:
        from synth.errors import SynthError
        raise SynthError(f"sensor: unknown sensor {name!r} ({origin}; known: "
                         f"{', '.join(sorted(REAL_SENSORS))}, ideal, azure_kinect_*, iphone_lidar)")
    return Tolerance(base_mm, noise, origin)


def import_sensor(fmt: str, given: str | None, fingerprint: dict) -> tuple[str | None, str]:
    """(sensor, where it came from) of an import: ``--sensor``, else the known sensor of the source."""
    if given is not None:
        if given not in REAL_SENSORS and model_noise(given, None) is None:
            from synth.errors import SynthError
            raise SynthError(f"--sensor: unknown sensor {given!r} (choose from {', '.join(sorted(REAL_SENSORS))})")
        return given, "--sensor"
    if fmt == "ycbv":
        return YCBV_SENSOR, "YCB-Video's capture sensor"
    if fmt == "bop":
        if fingerprint.get("sensor"):               # an export of a generated set: its sensor model
            return fingerprint["sensor"], "the exported dataset's record"
        ds = str(fingerprint.get("dataset", "")).lower()
        if ds in BOP_DATASET_SENSORS:
            return BOP_DATASET_SENSORS[ds], f"BOP dataset {ds}"
    if fmt == "capture" and fingerprint.get("sensor"):
        return fingerprint["sensor"], "capture.yaml camera.sensor"
    return None, "unknown"
