"""Camera motion: ``fixed``, ``random_views`` (look-at views on a shell) and ``orbit``
(a smooth half-circle revolution per scene, like DTTD's cart captures)."""

from __future__ import annotations

import numpy as np

from synth.geometry import look_at
from synth.sampling.rng import uniform
from synth.spec.schema import CameraMotion


def random_view(m: CameraMotion, target: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    d = uniform(rng, m.distance)
    el = np.radians(uniform(rng, m.elevation_deg))
    az = rng.uniform(0, 2 * np.pi)
    eye = target + d * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    aim = target + rng.normal(0, m.look_jitter, 3) if m.look_jitter else target
    return look_at(eye, aim, roll=np.radians(uniform(rng, m.roll_deg)))


def orbit_view(m: CameraMotion, target: np.ndarray, frame: int, n_frames: int,
               scene_rng: np.random.Generator) -> np.ndarray:
    """Frame ``frame`` of an orbit whose radius, height and start come from the scene's generator."""
    d = uniform(scene_rng, m.distance)
    h = min(uniform(scene_rng, m.height), 0.95 * d)
    a0 = scene_rng.uniform(0, 2 * np.pi)
    r = np.sqrt(d * d - h * h)
    a = a0 + np.radians(m.sweep_deg) * (frame / max(n_frames - 1, 1))
    eye = target + np.array([r * np.cos(a), r * np.sin(a), h])
    return look_at(eye, target)
