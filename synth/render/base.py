"""The backend interface every renderer implements.

A backend renders one :class:`~synth.scene.FrameScene` through a *pinhole* camera (the
pipeline asks for ``scene.camera.render_camera()`` and applies lens distortion afterwards, the
same way for every backend) and returns a :class:`RenderOutput`. Backends hold their GPU/GL or
Blender state for the life of the worker process; only poses, lights and materials change from
frame to frame. What to render is a set of :class:`~synth.scene.Pass` es, checked at render time;
extra views a sensor needs (its own depth camera) are :class:`~synth.scene.View` s that the
pipeline renders through :func:`render_views`. A backend may share its GL context
(:meth:`Renderer.gl_context`). Adding a backend means adding a module and a line to
:data:`BACKENDS` - spec, sampling and writer code stay untouched.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from synth.errors import SynthError
from synth.scene import COLOUR, DEFAULT_IR_CURVE, FrameScene, IRCurve, Pass, View
from synth.camera import CameraModel

__all__ = ["COLOUR", "Pass", "View", "RenderOutput", "Renderer", "BACKENDS", "check_passes", "create_renderer",
           "render_views"]


@dataclass
class RenderOutput:
    rgb: np.ndarray | None           # (H, W, 3) uint8, sRGB; None when Pass.RGB was not asked for
    depth: np.ndarray                # (H, W) float32, camera Z in metres, 0 = nothing
    ids: np.ndarray                  # (H, W) uint16, ObjectInstance.instance_id, 0 = background
    amodal: dict[int, np.ndarray] = field(default_factory=dict)   # instance id -> (H, W) uint8 0/1
    normals: np.ndarray | None = None  # (H, W, 3) float32 camera-frame unit normals (0 where empty)
    ir: np.ndarray | None = None       # (H, W) float32 reflectivity at 850 nm (0 where empty)
    timings: dict[str, float] = field(default_factory=dict)
    rays: np.ndarray | None = None     # a per-ray view's rays (View.rays): the images are in their grid


class Renderer(Protocol):
    name: str
    passes: frozenset[Pass]          # the passes this backend can render

    def render(self, scene: FrameScene, camera: CameraModel, *, T_world_cam: np.ndarray | None = None,
               passes: frozenset[Pass] = COLOUR, ir_curve: IRCurve = DEFAULT_IR_CURVE) -> RenderOutput:
        """Render ``scene`` through the pinhole ``camera`` (default pose: ``scene.T_world_cam``).
        Depth and ids always; the other :class:`~synth.scene.Pass` es as asked (checked with
        :func:`check_passes`); no colour image unless ``Pass.RGB`` is asked for. ``ir_curve``: the
        visible-albedo -> 850 nm curve of the ``IR`` pass (a backend with an ``IR`` pass takes it)."""

    # Optional capability ``ray_views = True``: ``render(..., rays=...)`` renders a view without
    # colour at the given per-pixel rays (View.rays) instead of through the pinhole ``camera``.

    def gl_context(self):
        """Optional capability: the moderngl context this backend renders with, current in this
        thread, for a consumer that draws in it too (the sensor's depth -> colour transform);
        None when the backend has none to share (the consumer then makes its own)."""

    def close(self) -> None:
        ...


def check_passes(passes, supported: frozenset[Pass], backend: str) -> frozenset[Pass]:
    """The passes a backend was asked for, checked: every one a :class:`Pass` it can render."""
    passes = frozenset(passes)
    wrong = sorted(repr(p) for p in passes if not isinstance(p, Pass))
    if wrong:
        raise TypeError(f"{backend}: passes must be synth.scene.Pass members, got {', '.join(wrong)}")
    missing = sorted(p.value for p in passes - supported - {Pass.DEPTH, Pass.IDS})
    if missing:
        raise SynthError(f"backend {backend!r} cannot render pass(es) {', '.join(missing)}")
    return passes


def render_views(renderer: Renderer, scene: FrameScene, views: dict[str, View]) -> dict[str, RenderOutput]:
    """Render the extra views a consumer asked for (:meth:`Sensor.views`) through ``renderer``:
    each view's passes, plus those of its optional passes the backend can render; a view's
    ``ir_curve`` goes to the backend with its ``IR`` pass (only then: it means nothing without one);
    a view's ``rays`` to a backend that renders per-ray views (``ray_views``)."""
    out = {}
    for name, v in views.items():
        passes = v.passes | (v.optional & renderer.passes)
        kw = {"ir_curve": v.ir_curve} if Pass.IR in passes else {}
        if v.rays is not None and getattr(renderer, "ray_views", False):
            kw["rays"] = v.rays
        out[name] = renderer.render(scene, v.camera, T_world_cam=v.T_world_cam, passes=passes, **kw)
    return out


BACKENDS = {
    "raster": "synth.render.raster:RasterRenderer",
    "pyrender": "synth.render.pyrender_backend:PyrenderRenderer",
    "blender": "synth.render.blender:BlenderRenderer",
}


def create_renderer(name: str, **options) -> Renderer:
    if name not in BACKENDS:
        raise SynthError(f"backend: unknown renderer {name!r} (choose from {', '.join(BACKENDS)})")
    module, cls = BACKENDS[name].split(":")
    try:
        mod = importlib.import_module(module)
    except ModuleNotFoundError as exc:
        raise SynthError(f"backend: {name!r} is not available in this installation ({exc})") from None
    return getattr(mod, cls)(**options)


def opengl_projection(cam: CameraModel, znear: float, zfar: float) -> np.ndarray:
    """Clip matrix for OpenCV camera coordinates, with image row v on framebuffer row v.

    Pixel (u, v) of the image - centre at integer coordinates - lands on window coordinate
    (u + 0.5, v + 0.5), so a buffer read from row 0 up is the image from the top down.
    """
    W, H = cam.width, cam.height
    return np.array([
        [2 * cam.fx / W, 0, 2 * (cam.cx + 0.5) / W - 1, 0],
        [0, 2 * cam.fy / H, 2 * (cam.cy + 0.5) / H - 1, 0],
        [0, 0, (zfar + znear) / (zfar - znear), -2 * zfar * znear / (zfar - znear)],
        [0, 0, 1, 0],
    ])


def hue_matrix(turns: float) -> np.ndarray:
    """Rotation of RGB about the grey axis by ``turns`` of the colour wheel."""
    a = 2 * np.pi * turns
    c, s = np.cos(a), np.sin(a)
    k = 1 / 3
    sq = np.sqrt(k)
    return np.array([
        [c + (1 - c) * k, k * (1 - c) - sq * s, k * (1 - c) + sq * s],
        [k * (1 - c) + sq * s, c + k * (1 - c), k * (1 - c) - sq * s],
        [k * (1 - c) - sq * s, k * (1 - c) + sq * s, c + k * (1 - c)],
    ])


def object_bbox_pixels(corners_cam: np.ndarray, cam: CameraModel, pad: int = 2) -> tuple[int, int, int, int] | None:
    """Pixel rectangle (x, y, w, h) covering projected box corners; None if entirely off-screen."""
    if np.any(corners_cam[:, 2] <= 1e-3):
        return (0, 0, cam.width, cam.height)
    uv = corners_cam[:, :2] / corners_cam[:, 2:3] * [cam.fx, cam.fy] + [cam.cx, cam.cy]
    x0, y0 = np.floor(uv.min(0)).astype(int) - pad
    x1, y1 = np.ceil(uv.max(0)).astype(int) + pad
    x0, y0 = max(x0, 0), max(y0, 0)
    x1, y1 = min(x1, cam.width), min(y1, cam.height)
    if x1 <= x0 or y1 <= y0:
        return None
    return (int(x0), int(y0), int(x1 - x0), int(y1 - y0))


def environment_background(camera: CameraModel, T_world_cam: np.ndarray, ldr: np.ndarray, rotation: float,
                           strength: float = 1.0) -> np.ndarray:
    """What the distant environment (equirect ``ldr``, world Z up) looks like through ``camera``:
    the same lookup as the raster backend's environment pass, in numpy (for backends without
    an environment map of their own)."""
    import cv2
    u, v = np.meshgrid(np.arange(camera.width, dtype=np.float32), np.arange(camera.height, dtype=np.float32))
    d = np.stack([(u - camera.cx) / camera.fx, (v - camera.cy) / camera.fy, np.ones_like(u)], -1)
    d = d @ T_world_cam[:3, :3].T.astype(np.float32)
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    lon = np.arctan2(d[..., 1], d[..., 0]) - rotation
    lat = np.arcsin(np.clip(d[..., 2], -1, 1))
    H, W = ldr.shape[:2]
    mx = (np.mod(0.5 - lon / (2 * np.pi), 1.0) * W - 0.5).astype(np.float32)
    my = ((0.5 - lat / np.pi) * H - 0.5).astype(np.float32)
    img = cv2.remap(ldr, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
    return np.clip(img.astype(np.float32) * strength, 0, 255).astype(np.uint8)
