"""Sensor models: what turns clean renders into what a real camera delivers.

A sensor states the extra views it needs of a frame (:meth:`Sensor.views`: camera model, pose,
passes - e.g. a depth camera with its own pose and intrinsics); the pipeline renders them
through the backend interface (:func:`synth.render.base.render_views`) and hands the sensor
the results together with the frame's clean images *in the final colour camera* (already
distorted: ``rgb`` uint8, ``depth`` float32 metres Z, ``ids`` uint16). A sensor never sees a
renderer: where a backend shares its GL context (an optional capability,
``Renderer.gl_context()``), the pipeline passes that context along for the sensor to draw in.
It returns the delivered colour image and uint16 millimetre depth aligned to the colour image
(0 = no depth). Randomness arrives as explicit generators (one for depth, one for colour),
derived from the frame's seed.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from synth.errors import SynthError
from synth.scene import FrameScene, View
from synth.sensors.params import SensorParams, validate_params


@dataclass
class CleanFrame:
    rgb: np.ndarray       # (H, W, 3) uint8
    depth: np.ndarray | None   # (H, W) float32 metres, 0 = nothing; None for a sensor whose
                               # ``uses_clean_depth`` is False (the pipeline then skips its resampling)
    ids: np.ndarray       # (H, W) uint16 instance ids


@dataclass
class SensorOutput:
    rgb: np.ndarray       # (H, W, 3) uint8
    depth_mm: np.ndarray  # (H, W) uint16
    extra: dict[str, Any] = field(default_factory=dict)   # goes into meta.json under "sensor"


class Sensor(Protocol):
    name: str
    Params: type[SensorParams]      # the parameter model (part of the spec schema)
    # optional: ``uses_clean_depth`` (bool, default True) - False when ``simulate`` never reads
    # ``clean.depth`` with these parameters, so the pipeline need not produce it

    def views(self, scene: FrameScene) -> dict[str, View]:
        """The extra views of ``scene`` this sensor needs rendered, by name (often none)."""

    def simulate(self, scene: FrameScene, clean: CleanFrame, rendered: dict, rng_depth: np.random.Generator,
                 rng_rgb: np.random.Generator, *, gl_context=None) -> SensorOutput:
        """``rendered``: name -> :class:`~synth.render.base.RenderOutput` of each view asked for;
        ``gl_context``: the backend's shared moderngl context, or None."""


def depth_to_mm(depth_m: np.ndarray) -> np.ndarray:
    """Metres -> uint16 millimetres, rounded; 0 stays 0, beyond 65.535 m becomes 0."""
    if depth_m.ndim == 2 and depth_m.dtype == np.float32:
        try:
            from synth.sensors import _fused        # one compiled pass, same float32 arithmetic
        except ImportError:  # pragma: no cover - numba is a pinned dependency
            pass
        else:
            return _fused.depth_mm(depth_m, np.empty(depth_m.shape, np.uint16))
    mm = np.rint(depth_m * 1000.0)
    mm[(mm > 65535) | ~np.isfinite(mm)] = 0
    return mm.astype(np.uint16)


class IdealParams(SensorParams):
    """The ideal sensor takes no parameters."""


class IdealSensor:
    """Clean depth (rounded to millimetres) and the rendered colour unchanged."""

    name = "ideal"
    Params = IdealParams

    def __init__(self, params: IdealParams | dict | None = None, **overrides):
        self.params = validate_params(self.Params, params if params is not None else overrides)

    def views(self, scene) -> dict[str, View]:
        return {}

    def simulate(self, scene, clean, rendered, rng_depth, rng_rgb, *, gl_context=None) -> SensorOutput:
        return SensorOutput(clean.rgb, depth_to_mm(clean.depth))
