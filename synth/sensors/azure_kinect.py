"""Azure Kinect (four depth modes) and iPhone LiDAR sensor models.

Azure Kinect, per frame:
1. the depth camera's own view (pose = colour pose x depth->colour extrinsics, its own
   intrinsics and distortion from the factory calibration, its illumination mask), declared by
   :meth:`AzureKinect.views` and rendered by the pipeline without colour: Z, camera frame
   normals and 850 nm reflectivity (optional passes ``Pass.NORMALS``, ``Pass.IR``);
2. time-of-flight noise and invalidation in the depth camera (:mod:`synth.sensors.tof`);
3. the SDK's depth -> colour transformation (:mod:`synth.sensors.transform`) into the spec's
   colour camera (its distortion included), then uint16 millimetres.
Colour: :mod:`synth.sensors.rgb`. Every constant is a parameter (``sensor.params``); the
defaults and their sources are listed in ``synth/sensors/README.md``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated, Literal, Optional

import cv2
import numpy as np
from pydantic import Field, field_validator

from synth.confinement import SpecPath
from synth.errors import SynthError
from synth.scene import DEFAULT_IR_CURVE, FrameScene, IRCurve, Pass, View
from synth.sensors.base import CleanFrame, SensorOutput, depth_to_mm
from synth.sensors.calibration import DEPTH_MODE_INFO, default_calibration, load_calibration
from synth.camera import CameraModel
from synth.sensors.params import SensorParams, lax, validate_params, with_defaults
from synth.sensors.rgb import RGBParams, apply_rgb
try:  # compiled single-pass depth view (synth.sensors._fused)
    from synth.sensors import _fused
except ImportError:  # pragma: no cover - numba is a pinned dependency
    _fused = None
from synth.sensors.tof import ANCHOR_RANGE_MAX_M, DepthGeometry, ToFParams, depth_geometry, resample, simulate_tof

# Published per-mode figures (Microsoft hardware specification; shared/reference/azure-kinect.md).
MODES = {
    "nfov_unbinned": dict(min_range_m=0.50, range_max_m=3.86, exposure_ms=12.8, mask="hexagon", fov=(75, 65)),
    "nfov_binned": dict(min_range_m=0.50, range_max_m=5.46, exposure_ms=12.8, mask="hexagon", fov=(75, 65)),
    "wfov_binned": dict(min_range_m=0.25, range_max_m=2.88, exposure_ms=12.8, mask="circle", fov=(120, 120)),
    "wfov_unbinned": dict(min_range_m=0.25, range_max_m=2.21, exposure_ms=20.3, mask="circle", fov=(120, 120)),
}

Finite = Annotated[float, Field(ge=-1e6, le=1e6)]


class DepthCameraOverride(SensorParams):
    """Override of the depth camera's intrinsics for this mode (the resolution is the mode's)."""

    fx: Optional[float] = Field(None, gt=0, le=1e5)
    """focal length x (px)"""
    fy: Optional[float] = Field(None, gt=0, le=1e5)
    """focal length y (px)"""
    cx: Optional[float] = Field(None, ge=-1e4, le=1e4)
    """principal point x (px)"""
    cy: Optional[float] = Field(None, ge=-1e4, le=1e4)
    """principal point y (px)"""
    distortion: Optional[list[Annotated[float, Field(ge=-1e3, le=1e3)]]] = lax(default=None)
    """0, 4, 5 or 8 OpenCV coefficients"""

    @field_validator("distortion")
    @classmethod
    def _dist(cls, v):
        if v is not None and len(v) not in (0, 4, 5, 8):
            raise ValueError(f"expected 0, 4, 5 or 8 OpenCV coefficients, got {len(v)}")
        return v


class AzureKinectParams(ToFParams, RGBParams):
    """Azure Kinect DK: the ToF depth camera (calibration, illumination, noise) plus colour effects."""

    calibration_file: Optional[Annotated[str, SpecPath()]] = Field(None, min_length=1)
    """factory calibration JSON (Azure Kinect SDK / pyk4a export; null: the bundled device_a)"""
    depth_camera: Optional[DepthCameraOverride] = None
    """override of the depth camera's intrinsics (fx, fy, cx, cy px; distortion)"""
    R_colour_depth: Optional[list[Annotated[list[Finite], Field(min_length=3, max_length=3)]]] = lax(
        default=None, min_length=3, max_length=3)
    """depth -> colour rotation (3x3; null: calibration)"""
    t_colour_depth: Optional[list[Finite]] = lax(default=None, min_length=3, max_length=3)
    """depth -> colour translation (m, 3; null: calibration)"""
    hexagon_h_fov_deg: float = Field(88.0, gt=0, lt=170)
    """NFOV: angle between the illumination hexagon's pointed left/right vertices, about the optical axis (deg)"""
    hexagon_v_fov_deg: float = Field(80.0, gt=0, lt=170)
    """NFOV: angle between the hexagon's flat top and bottom edges, about the optical axis (deg)"""
    hexagon_top_fraction: float = Field(0.5, ge=0, le=1)
    """NFOV: width of the hexagon's flat top/bottom edges relative to its vertex-to-vertex width (0.5: regular)"""
    fov_half_angle_deg: float = Field(60.0, gt=0, le=90)
    """WFOV: half angle of the circular mask (deg)"""
    render_scale: float = Field(1.0, gt=0, le=4)
    """focal of the depth camera's pinhole render relative to the depth camera's (capped to 1600 px; backends that
    render the exact per-pixel rays, raster, do not use it)"""
    ir_floor: float = Field(DEFAULT_IR_CURVE.floor, ge=0, le=1)
    """850 nm reflectivity of a visibly black material: the curve ir_floor + (ir_ceiling - ir_floor) albedo^ir_gamma of
    the mean linear visible albedo, applied by the depth camera's IR pass to materials without reflectivity_ir (model
    info, spec object groups and background override it) (reflectivity, 0-1)"""
    ir_ceiling: float = Field(DEFAULT_IR_CURVE.ceiling, ge=0, le=1)
    """850 nm reflectivity of visible albedo 1 on the same curve (reflectivity, 0-1)"""
    ir_gamma: float = Field(DEFAULT_IR_CURVE.gamma, gt=0, le=10)
    """exponent of the visible albedo -> 850 nm reflectivity curve (< 1: compressed, dark prints and dyes stay
    bright at 850 nm; 1: linear)"""

    @property
    def ir_curve(self) -> IRCurve:
        """The visible-albedo -> 850 nm curve of these parameters (what the depth camera's view carries)."""
        return IRCurve(self.ir_floor, self.ir_ceiling, self.ir_gamma)

    @field_validator("R_colour_depth", mode="before")
    @classmethod
    def _rows(cls, v):
        """A flat list of 9 numbers is accepted as the 3x3 matrix in row order."""
        if isinstance(v, (list, tuple)) and len(v) == 9 and not any(isinstance(x, (list, tuple)) for x in v):
            return [list(v[0:3]), list(v[3:6]), list(v[6:9])]
        return v

    @field_validator("R_colour_depth")
    @classmethod
    def _rotation(cls, v):
        if v is not None:
            R = np.array(v, float)
            if abs(np.linalg.det(R) - 1) > 1e-3 or np.abs(R @ R.T - np.eye(3)).max() > 1e-3:
                raise ValueError("not a rotation matrix")
        return v


MIXED_DEPTH = ("dominant", "phase_mix")
DEPTH_VIEW = "depth_camera"      # the name of the depth camera's view in views() / simulate()


@dataclass
class DepthView:
    """The depth camera's clean view of one frame (depth camera frame)."""

    Z: np.ndarray           # (H, W) float32 metres, 0 = nothing / outside the mask
    normals: np.ndarray     # (H, W, 3) float32
    ir: np.ndarray          # (H, W) float32 reflectivity at 850 nm


class AzureKinect:
    """Azure Kinect DK: 720p-class colour camera (the spec's camera) plus the ToF depth camera."""

    mode = "nfov_unbinned"
    name = "azure_kinect_nfov_unbinned"

    Params = AzureKinectParams

    def __init__(self, params: AzureKinectParams | dict | None = None, **overrides):
        p = self.params = validate_params(self.Params, params if params is not None else overrides)
        cal = load_calibration(p.calibration_file) if p.calibration_file else default_calibration()
        self.depth_camera: CameraModel = cal.depth_camera(self.mode)
        if p.depth_camera:
            self.depth_camera = _override_camera(self.depth_camera, p.depth_camera)
        self.metric_radius = cal.metric_radius
        self.R = np.array(p.R_colour_depth, float).reshape(3, 3) if p.R_colour_depth else cal.R_colour_depth
        self.t = np.array(p.t_colour_depth, float) if p.t_colour_depth else cal.t_colour_depth
        self.T_colour_depth = np.eye(4)
        self.T_colour_depth[:3, :3], self.T_colour_depth[:3, 3] = self.R, self.t
        if "emitter_baseline_m" not in p.model_fields_set:
            p = self.params = p.model_copy(update={"emitter_baseline_m": emitter_side(self.R, self.t) *
                                                   abs(p.emitter_baseline_m)})
        self.gain = p.gain
        self.tof: ToFParams = p
        self.rgb: RGBParams = p
        self._geom: DepthGeometry | None = None
        self._transforms: dict = {}

    @property
    def uses_clean_depth(self) -> bool:
        """The clean colour-camera depth is read by the depth -> colour transform (its gather path
        looks up, per colour pixel, where the colour camera's surface lies in the depth image) and
        by the colour motion blur; the delivered depth is still the depth camera's, transformed."""
        return True

    # --- geometry ----------------------------------------------------------------------------
    @property
    def geometry(self) -> DepthGeometry:
        if self._geom is None:
            p = self.params
            self._geom = depth_geometry(self.depth_camera, MODES[self.mode]["mask"],
                                        half_angle_deg=p.fov_half_angle_deg, top_fraction=p.hexagon_top_fraction,
                                        metric_radius=self.metric_radius, render_scale=p.render_scale,
                                        hexagon_fov_deg=(p.hexagon_h_fov_deg, p.hexagon_v_fov_deg))
        return self._geom

    def transform_for(self, colour: CameraModel, gl_context=None):
        """The depth -> colour transform into ``colour``, drawing in ``gl_context`` (a backend's
        shared moderngl context) or, without one, in a private context."""
        from synth.sensors.transform import DepthToColour
        key = (colour, id(gl_context))
        if key not in self._transforms:
            self._transforms[key] = DepthToColour(self.geometry.rays, self.R, self.t, colour, ctx=gl_context,
                                                  depth_camera=self.depth_camera)
        return self._transforms[key]

    # --- the three steps ---------------------------------------------------------------------
    def views(self, scene: FrameScene) -> dict[str, View]:
        """The depth camera's view: no colour; normals and IR where the backend renders them (the IR
        pass through this sensor's visible-albedo -> 850 nm curve, ``ir_floor``/``ir_ceiling``/``ir_gamma``);
        the exact rays of its pixels inside the mask for a backend that renders per-ray views, else
        the covering pinhole (:meth:`depth_view` resamples it)."""
        return {DEPTH_VIEW: View(self.geometry.render_camera, scene.T_world_cam @ self.T_colour_depth,
                                 passes=frozenset(), optional=frozenset({Pass.NORMALS, Pass.IR}),
                                 ir_curve=self.params.ir_curve, rays=self._view_rays())}

    def _view_rays(self) -> np.ndarray:
        """(H, W, 2) float32 ray coordinates of the depth camera's pixels, NaN outside its mask."""
        g = self.geometry
        r = g.cache.get("view_rays")
        if r is None:
            r = np.where(g.mask[..., None], g.rays[..., :2], np.float32(np.nan)).astype(np.float32)
            r.flags.writeable = False
            r = g.cache["view_rays"] = r
        return r

    def depth_view(self, out) -> DepthView:
        """The depth camera's clean view from the render of :meth:`views` (a ``RenderOutput``)."""
        g = self.geometry
        if out.rays is not None:             # rendered at the depth camera's own rays: nothing to resample
            return self._depth_view_rays(out)
        if _fused is not None:
            return self._depth_view_fused(out)
        Zr = resample(g, out.depth)
        normals = out.normals if out.normals is not None else normals_from_depth(out.depth, g.render_camera)
        N = resample(g, np.ascontiguousarray(normals, np.float32))
        ir = resample(g, np.ascontiguousarray(out.ir, np.float32)) if out.ir is not None else \
            np.where(Zr > 0, 0.5, 0).astype(np.float32)
        # Nearest resampling takes the depth of the render pixel nearest to each ray; move it onto the
        # exact ray through the local tangent plane (exact on planes, removes the resampling jitter).
        rc = g.render_camera
        xr = (g.map_x - rc.cx) / rc.fx
        yr = (g.map_y - rc.cy) / rc.fy
        num = N[..., 0] * xr + N[..., 1] * yr + N[..., 2]
        den = N[..., 0] * g.rays[..., 0] + N[..., 1] * g.rays[..., 1] + N[..., 2]
        ok = (Zr > 0) & (np.abs(den) > 0.05)
        corr = np.where(ok, num / np.where(ok, den, 1.0), 1.0)
        Z = np.where(ok & (np.abs(corr - 1) < 0.05), Zr * corr, Zr).astype(np.float32)
        Z[~g.mask] = 0
        return DepthView(Z, N, ir)

    def _depth_view_rays(self, out) -> DepthView:
        """A per-ray render (View.rays): Z, normals and IR are already the depth camera's own."""
        g = self.geometry
        Z = np.asarray(out.depth, np.float32)
        if Z.shape != g.mask.shape:
            raise ValueError(f"per-ray depth view of shape {Z.shape}, expected {g.mask.shape}")
        if out.rays is not g.cache.get("view_rays"):      # rays of another mask: apply this one
            Z = np.where(g.mask, Z, np.float32(0.0))
        normals = out.normals if out.normals is not None else normals_from_rays(Z, g.rays)
        ir = np.asarray(out.ir, np.float32) if out.ir is not None else np.where(Z > 0, 0.5, 0).astype(np.float32)
        return DepthView(Z, np.asarray(normals, np.float32), ir)

    def _depth_view_fused(self, out) -> DepthView:
        """:meth:`depth_view` in one compiled pass (same operations; no per-step temporaries)."""
        g = self.geometry
        c = g.cache.get("depth_view")
        if c is None:
            rc = g.render_camera
            ir_, ic_ = np.rint(g.map_y).astype(np.int32), np.rint(g.map_x).astype(np.int32)
            inside = (ir_ >= 0) & (ir_ < rc.height) & (ic_ >= 0) & (ic_ < rc.width)
            ir_[~inside], ic_[~inside] = -1, -1
            c = g.cache["depth_view"] = (ir_, ic_, (g.map_x - rc.cx) / rc.fx, (g.map_y - rc.cy) / rc.fy,
                                         np.ascontiguousarray(g.mask))
        idx_r, idx_c, xr, yr, mask = c
        depth = np.asarray(out.depth, np.float32)
        normals = np.asarray(out.normals if out.normals is not None else
                             normals_from_depth(out.depth, g.render_camera), np.float32)
        have_ir = out.ir is not None
        ir_in = np.asarray(out.ir, np.float32) if have_ir else depth
        H, W = idx_r.shape
        Z = np.empty((H, W), np.float32)
        N = np.empty((H, W, 3), np.float32)
        ir = np.empty((H, W), np.float32)
        _fused.depth_view(depth, normals, ir_in, have_ir, idx_r, idx_c, xr, yr, g.rays, mask, Z, N, ir)
        return DepthView(Z, N, ir)

    def noisy_depth(self, view: DepthView, rng_depth: np.random.Generator):
        return simulate_tof(self.geometry, view.Z, view.normals, view.ir, self.tof, rng_depth)

    def to_colour(self, depth_m: np.ndarray, colour: CameraModel, gl_context=None,
                  clean_depth: np.ndarray | None = None, *, mm: bool = False) -> np.ndarray:
        """``clean_depth``: the frame's clean colour-camera depth (``CleanFrame.depth``): with it the
        transform gathers smooth blocks instead of rasterising them (same result, faster); without
        it every block is rasterised. ``mm``: uint16 millimetres instead of metres (``depth_to_mm``)."""
        return self.transform_for(colour, gl_context)(depth_m, clean_depth, mm=mm)

    def process(self, scene: FrameScene, clean: CleanFrame, view: DepthView, rng_depth, rng_rgb,
                rgb: bool = True, gl_context=None) -> SensorOutput:
        tof = self.noisy_depth(view, rng_depth)
        depth_mm = self.to_colour(tof.depth_m, scene.camera, gl_context, clean.depth, mm=True)
        out_rgb, rgb_extra = apply_rgb(scene, clean.rgb, self.rgb, rng_rgb, clean.depth) if rgb else (clean.rgb, {})
        extra = {"model": self.name, "depth_mode": self.mode, "exposure_ms": MODES[self.mode]["exposure_ms"],
                 "depth_camera": self.depth_camera.to_json(),
                 "T_colour_depth": np.round(self.T_colour_depth, 9).tolist(),
                 "depth_invalid_px": tof.reasons, "rgb": rgb_extra}
        return SensorOutput(out_rgb, depth_mm, extra)

    def simulate(self, scene: FrameScene, clean: CleanFrame, rendered: dict, rng_depth: np.random.Generator,
                 rng_rgb: np.random.Generator, *, gl_context=None) -> SensorOutput:
        view = self.depth_view(rendered[DEPTH_VIEW])
        return self.process(scene, clean, view, rng_depth, rng_rgb, gl_context=gl_context)


def normals_from_depth(depth: np.ndarray, cam: CameraModel) -> np.ndarray:
    """Camera-frame unit normals (towards the camera) of a pinhole Z image, for backends without
    a normals pass: cross product of the back-projected neighbours' differences."""
    H, W = depth.shape
    u, v = np.meshgrid(np.arange(W, dtype=np.float32), np.arange(H, dtype=np.float32))
    return normals_from_rays(depth, np.dstack([(u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy, np.ones_like(u)]))


def normals_from_rays(Z: np.ndarray, rays: np.ndarray) -> np.ndarray:
    """Camera-frame unit normals of a depth image whose pixels have the given rays (x, y, 1)."""
    n = point_normals((rays * Z[..., None]).astype(np.float32))
    n[Z <= 0] = 0
    return n.astype(np.float32)


def emitter_side(R: np.ndarray, t: np.ndarray) -> float:
    """Sign of the IR emitter's x in the depth camera frame, from the device geometry: the emitter
    sits on the far side of the depth camera from the colour camera (the side that real frames'
    shadow bands show: colour camera, depth camera and emitter in a row), so its sign is opposite
    to the colour camera's centre ``-R^T t``, which the calibration gives per device. Both shared calibrations put the colour camera at +32 mm x, so the emitter is at
    -x and a near object's shadow band lies on its +u side (the real NFOV frame of issue 27: 16 px
    on +u, 4 px on -u)."""
    cx = float(-(np.asarray(R, float).T @ np.asarray(t, float))[0])
    return -1.0 if cx >= 0 else 1.0


def point_normals(P: np.ndarray) -> np.ndarray:
    """Unit normals facing the camera of an organised point image ``P`` (H, W, 3, camera frame):
    cross product of the neighbours' central differences (0 on the border rows and columns)."""
    du = np.zeros_like(P)
    dv = np.zeros_like(P)
    du[:, 1:-1] = P[:, 2:] - P[:, :-2]
    dv[1:-1] = P[2:] - P[:-2]
    n = np.cross(dv, du)
    n /= np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-12)
    n[np.sum(n * P, -1) > 0] *= -1                    # face the camera
    return n


def _override_camera(cam: CameraModel, over: DepthCameraOverride) -> CameraModel:
    d = dict(width=cam.width, height=cam.height, fx=cam.fx, fy=cam.fy, cx=cam.cx, cy=cam.cy,
             distortion=cam.distortion)
    for k, v in over.model_dump(exclude_none=True).items():
        d[k] = tuple(v) if k == "distortion" else float(v)
    return CameraModel(**d)


def _mode_params(mode: str) -> type[AzureKinectParams]:
    m = MODES[mode]
    return with_defaults(AzureKinectParams, "AzureKinect" + "".join(w.upper() if w == "nfov" or w == "wfov" else
                                                                     w.capitalize() for w in mode.split("_")) + "Params",
                         doc=f"Azure Kinect DK, depth mode {mode}.",
                         range_max_m=m["range_max_m"],      # min_range_m stays off: saturation limits the near end
                         multipath_window=7 if mode.endswith("unbinned") else 4)


def _mode_sensor(mode: str, cls_name: str) -> type[AzureKinect]:
    """The sensor class of one depth mode (registered as ``azure_kinect_<mode>``)."""
    return type(cls_name, (AzureKinect,), {"mode": mode, "name": f"azure_kinect_{mode}", "Params": _mode_params(mode),
                                           "__module__": __name__, "__qualname__": cls_name,
                                           "__doc__": f"Azure Kinect DK in depth mode {mode}."})


AzureKinectNFOVUnbinned = _mode_sensor("nfov_unbinned", "AzureKinectNFOVUnbinned")
AzureKinectNFOVBinned = _mode_sensor("nfov_binned", "AzureKinectNFOVBinned")
AzureKinectWFOVBinned = _mode_sensor("wfov_binned", "AzureKinectWFOVBinned")
AzureKinectWFOVUnbinned = _mode_sensor("wfov_unbinned", "AzureKinectWFOVUnbinned")


class IPhoneLiDARParams(RGBParams):
    """iPhone/iPad LiDAR (ARKit sceneDepth, as DTTD v2 recorded it) plus colour effects."""

    # the depth map and how it reaches the colour image
    depth_width: int = Field(256, ge=8, le=4096)
    """depth map width (px)"""
    depth_height: int = Field(192, ge=8, le=4096)
    """depth map height (px)"""
    upsample: Literal["nearest", "linear"] = "nearest"
    """upsampling to the colour image"""
    # noise: sigma(d) = sigma_mm + sigma_per_m_mm * d
    temporal_noise: bool = True
    """depth noise on"""
    sigma_mm: float = Field(2.0, ge=0, le=1000)
    """depth noise std at 0 m (mm)"""
    sigma_per_m_mm: float = Field(6.0, ge=0, le=1000)
    """depth noise std growth per metre (mm/m)"""
    bias_mm: float = Field(0.0, ge=-1000, le=1000)
    """constant depth offset (mm)"""
    # what ARKit reports as low confidence and the app records as 0
    min_range_m: float = Field(0.2, ge=0, le=100)
    """depth below this reads 0 (m)"""
    max_range_m: float = Field(5.0, gt=0, le=100)
    """depth beyond this reads 0 (m)"""
    edge_gap_m: float = Field(0.1, gt=0, le=100)
    """depth range in a 3x3 block above this: low confidence, 0 (m)"""


class IPhoneLiDAR:
    """iPhone/iPad LiDAR as DTTD v2 recorded it: a 256x192 depth map (ARKit sceneDepth, aligned with
    the colour camera) upsampled to the colour image. The low-resolution map is taken from the clean
    colour-aligned depth (area-correct nearest sampling), gets distance-proportional noise, range and
    confidence (edge) invalidation, and is upsampled back (nearest by default, as DTTD v2 did)."""

    name = "iphone_lidar"
    Params = IPhoneLiDARParams

    def __init__(self, params: IPhoneLiDARParams | dict | None = None, **overrides):
        self.params = self.rgb = validate_params(self.Params, params if params is not None else overrides)

    def views(self, scene) -> dict[str, View]:
        return {}            # works on the colour-aligned clean depth

    def simulate(self, scene, clean, rendered, rng_depth, rng_rgb, *, gl_context=None) -> SensorOutput:
        p = self.params
        H, W = clean.depth.shape
        w, h = p.depth_width, p.depth_height
        z = cv2.resize(clean.depth.astype(np.float32), (w, h), interpolation=cv2.INTER_NEAREST)
        valid = (z >= p.min_range_m) & (z <= p.max_range_m)
        zmax = cv2.dilate(z, np.ones((3, 3), np.uint8))
        zmin = cv2.erode(np.where(z > 0, z, 1e3).astype(np.float32), np.ones((3, 3), np.uint8))
        valid &= (zmax - zmin) < p.edge_gap_m          # ARKit low confidence at depth edges
        if p.temporal_noise:
            sigma = (p.sigma_mm + p.sigma_per_m_mm * z) * 1e-3
            z = z + sigma * rng_depth.standard_normal(z.shape, dtype=np.float32) + p.bias_mm * 1e-3
        z = np.where(valid, z, 0).astype(np.float32)
        interp = cv2.INTER_NEAREST if p.upsample == "nearest" else cv2.INTER_LINEAR
        up = cv2.resize(z, (W, H), interpolation=interp)
        if interp == cv2.INTER_LINEAR:
            up[cv2.resize((z == 0).astype(np.uint8), (W, H), interpolation=cv2.INTER_LINEAR) > 0] = 0
        rgb, extra = apply_rgb(scene, clean.rgb, self.rgb, rng_rgb, clean.depth)
        return SensorOutput(rgb, depth_to_mm(up), {"model": self.name, "depth_resolution": [w, h], "rgb": extra})


assert set(MODES) == set(DEPTH_MODE_INFO)
assert MODES["nfov_unbinned"]["range_max_m"] == ANCHOR_RANGE_MAX_M
