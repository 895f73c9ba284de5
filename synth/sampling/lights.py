"""Lighting: DTTD's ``normal``, ``dim`` and ``dark`` conditions, plus explicit ranges."""

from __future__ import annotations

import numpy as np

from synth.geometry import kelvin_to_rgb
from synth.sampling.rng import integer, uniform
from synth.scene import Light
from synth.spec.schema import Lighting

# count, intensity (per light), ambient, exposure - per preset
PRESETS = {
    "normal": dict(count=(1, 3), intensity=(0.6, 1.0), ambient=(0.25, 0.4), exposure=1.0),
    "dim": dict(count=(1, 2), intensity=(0.15, 0.3), ambient=(0.08, 0.14), exposure=1.0),
    "dark": dict(count=(1, 1), intensity=(0.03, 0.08), ambient=(0.02, 0.05), exposure=1.0),
}


def sample_lights(spec: Lighting, rng: np.random.Generator) -> tuple[str, tuple[Light, ...], float]:
    """(preset name, lights, ambient level) for one scene."""
    presets = spec.preset if isinstance(spec.preset, list) else [spec.preset]
    name = presets[int(rng.integers(len(presets)))]
    base = PRESETS[name]
    n = integer(rng, spec.count or base["count"])
    lights = []
    for _ in range(n):
        el = np.radians(uniform(rng, spec.elevation_deg))
        az = np.radians(uniform(rng, spec.azimuth_deg))
        direction = -np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
        k = uniform(rng, spec.kelvin)
        lights.append(Light(tuple(direction.tolist()), tuple(kelvin_to_rgb(k).tolist()),
                            uniform(rng, spec.intensity or base["intensity"]) / np.sqrt(n), k))
    return name, tuple(lights), uniform(rng, spec.ambient or base["ambient"])
