"""The renderer-agnostic description of one concrete frame.

Sampling (``synth.sampling``) turns a validated spec plus a random generator into a
:class:`FrameScene`; every backend in ``synth.render`` renders exactly this and nothing else.
All poses are ``T_world_x`` (world Z up, metres); the camera pose is an OpenCV camera.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import Enum
from pathlib import Path
import numpy as np

from synth.camera import CameraModel


@dataclass(frozen=True)
class IRCurve:
    """The 850 nm reflectivity of a material without ``reflectivity_ir``: a compressed curve of its
    mean linear visible albedo ``a``, ``floor + (ceiling - floor) * a ** gamma``. Most printed inks
    and dyes are transparent or bright in the near infrared, so a visibly black print or dyed
    plastic still returns a good part of the signal (default: black 0.02 -> 0.30, mid grey
    0.21 -> 0.52, white 0.8 -> 0.83). Carbon-black materials that really are dark at 850 nm need an
    explicit value (``reflectivity_ir`` in the asset's model_info.json, in the spec's object groups
    or background), which overrides the curve. The curve is a sensor parameter (``ir_floor``,
    ``ir_ceiling``, ``ir_gamma`` of the ToF models); the sensor hands it to the renderers with its
    depth camera's :class:`View`, whose IR pass applies it."""

    floor: float = 0.2
    ceiling: float = 0.9
    gamma: float = 0.5

    def __call__(self, albedo):
        return self.floor + (self.ceiling - self.floor) * albedo ** self.gamma


DEFAULT_IR_CURVE = IRCurve()


@dataclass(frozen=True)
class Material:
    """Surface appearance shared by all backends (domain randomisation lands here)."""

    roughness: float = 0.6
    specular: float = 0.3
    hue_shift: float = 0.0        # turns of the colour wheel, applied to the texture
    value_scale: float = 1.0      # brightness multiplier of the texture
    reflectivity_ir: float | None = None  # 850 nm reflectivity override (sensor model)


@dataclass(frozen=True)
class ObjectInstance:
    """One object of the frame. ``instance_id`` is 1-based within the frame."""

    instance_id: int
    class_id: int                 # id in the dataset's classes.txt
    name: str
    mesh_path: Path
    T_world_obj: np.ndarray
    scale: float = 1.0            # uniform model scale; poses stay rigid (T_world_obj has no scale)
    material: Material = field(default_factory=Material)


@dataclass(frozen=True)
class Surface:
    """A textured rectangle of background geometry (table top, wall, floor).

    The rectangle spans ``±size/2`` along its local x and y axes, normal +z, placed by
    ``T_world_surface``. ``texture`` is an image path; ``tile_m`` metres per texture repeat.
    """

    name: str
    T_world_surface: np.ndarray
    size: tuple[float, float]
    texture: Path | None
    tile_m: float = 0.5
    material: Material = field(default_factory=Material)


@dataclass(frozen=True)
class Light:
    """A directional light; ``direction`` points from the light towards the scene (world)."""

    direction: tuple[float, float, float]
    colour: tuple[float, float, float]     # linear RGB, max channel 1
    intensity: float                       # irradiance multiplier (1 = a bright room)
    kelvin: float = 5500.0


@dataclass(frozen=True)
class Environment:
    """Distant surroundings: an equirectangular image (world Z up) and an ambient level."""

    image: Path | None
    rotation: float = 0.0        # radians about world Z
    strength: float = 1.0        # multiplier of the image seen directly
    ambient: float = 0.25        # ambient irradiance it contributes to surfaces


@dataclass(frozen=True)
class FrameScene:
    """Everything needed to render one frame, identically on every backend."""

    scene_index: int
    frame_index: int
    seed: int                       # the entropy this frame's generator was derived from
    camera: "CameraModel"
    T_world_cam: np.ndarray
    objects: tuple[ObjectInstance, ...]
    surfaces: tuple[Surface, ...]
    lights: tuple[Light, ...]
    environment: Environment
    lighting_preset: str = "normal"
    exposure: float = 1.0
    # the camera's motion over one frame interval, where frames form a continuous path (orbit):
    # the next frame's camera pose in this camera's frame; None for independent views
    T_cam_next: np.ndarray | None = None

    def T_cam_obj(self, obj: ObjectInstance) -> np.ndarray:
        from synth.geometry import invert
        return invert(self.T_world_cam) @ obj.T_world_obj


class Pass(Enum):
    """What a backend can be asked to render. ``DEPTH`` and ``IDS`` always come (every consumer
    needs them and they fall out of the same rasterisation); the others only on request - a view
    without ``RGB`` (a sensor's depth camera) gets no colour image (``RenderOutput.rgb is None``)
    and the backend skips shading. Backends check the passes they are given at render time."""

    RGB = "rgb"
    DEPTH = "depth"
    IDS = "ids"
    AMODAL = "amodal"        # per-instance full silhouettes
    NORMALS = "normals"      # camera-frame unit normals
    IR = "ir"                # 850 nm reflectivity


COLOUR = frozenset({Pass.RGB})


@dataclass(frozen=True, eq=False)
class View:
    """One extra view of a frame that a consumer (a sensor model) needs rendered: through the
    pinhole ``camera``, from ``T_world_cam`` (None: the frame's own camera pose), with ``passes``
    (a backend that cannot render one is an error) and ``optional`` passes (rendered where the
    backend can; the consumer copes without them). ``ir_curve``: the visible-albedo -> 850 nm
    curve the ``IR`` pass applies to materials without ``reflectivity_ir`` (the sensor's own).

    ``rays``: for a view without colour whose real camera has a lens no pinhole shares (a depth
    camera), the (H, W, 2) normalised undistorted coordinates of every pixel's ray (NaN: no ray
    needed). A backend that renders per-ray views (``Renderer.ray_views``) renders those exact rays
    and its output is in their pixel grid (``RenderOutput.rays`` is set); any other backend renders
    the covering pinhole ``camera`` and the consumer resamples."""

    camera: "CameraModel"
    T_world_cam: np.ndarray | None = None
    passes: frozenset[Pass] = COLOUR
    optional: frozenset[Pass] = frozenset()
    ir_curve: IRCurve = DEFAULT_IR_CURVE
    rays: np.ndarray | None = None
