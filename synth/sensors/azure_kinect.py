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

import cv2
import numpy as np

from synth.errors import SynthError
from synth.scene import FrameScene, Pass, View
from synth.sensors.base import CleanFrame, SensorOutput, depth_to_mm
from synth.sensors.calibration import DEPTH_MODE_INFO, default_calibration, load_calibration
from synth.sensors.camera import CameraModel
from synth.sensors.params import resolve
from synth.sensors.rgb import RGBParams, apply_rgb
from synth.sensors.tof import REFERENCE_REFLECTIVITY, DepthGeometry, ToFParams, depth_geometry, resample, simulate_tof

# Published per-mode figures (Microsoft hardware specification; shared/reference/azure-kinect.md).
MODES = {
    "nfov_unbinned": dict(min_range_m=0.50, range_max_m=3.86, exposure_ms=12.8, mask="hexagon", fov=(75, 65)),
    "nfov_binned": dict(min_range_m=0.50, range_max_m=5.46, exposure_ms=12.8, mask="hexagon", fov=(75, 65)),
    "wfov_binned": dict(min_range_m=0.25, range_max_m=2.88, exposure_ms=12.8, mask="circle", fov=(120, 120)),
    "wfov_unbinned": dict(min_range_m=0.25, range_max_m=2.21, exposure_ms=20.3, mask="circle", fov=(120, 120)),
}

RGB_DEFAULTS = {
    "rgb_effects": True, "full_well_e": 6000.0, "read_noise_e": 3.0, "light_ref": 1.25, "max_gain": 8.0,
    "exposure_jitter": 0.05, "wb_jitter": 0.03, "motion_blur_px": 0.0, "motion_blur_angle_deg": None,
    "motion_blur_shutter": 0.0,
    "jpeg_quality": 0, "preset_gain": None,
}
RGB_KINDS = {"motion_blur_angle_deg": float, "jpeg_quality": int, "preset_gain": "dict"}


def rgb_params(p: dict) -> RGBParams:
    if p["jpeg_quality"] and not 1 <= p["jpeg_quality"] <= 100:
        raise SynthError(f"sensor.params.jpeg_quality: must be 0 (off) or 1..100, got {p['jpeg_quality']}")
    if not 0.0 <= p["motion_blur_shutter"] <= 1.0:
        raise SynthError(f"sensor.params.motion_blur_shutter: must be in [0, 1] (a fraction of the frame "
                         f"interval), got {p['motion_blur_shutter']}")
    if p["motion_blur_px"] < 0:
        raise SynthError(f"sensor.params.motion_blur_px: must be >= 0, got {p['motion_blur_px']}")
    return RGBParams(enabled=p["rgb_effects"], full_well_e=p["full_well_e"], read_noise_e=p["read_noise_e"],
                     light_ref=p["light_ref"], max_gain=p["max_gain"], preset_gain=p["preset_gain"],
                     exposure_jitter=p["exposure_jitter"], wb_jitter=p["wb_jitter"],
                     motion_blur_px=p["motion_blur_px"], motion_blur_angle_deg=p["motion_blur_angle_deg"],
                     motion_blur_shutter=p["motion_blur_shutter"],
                     jpeg_quality=p["jpeg_quality"])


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

    def __init__(self, **params):
        m = MODES[self.mode]
        unbinned = self.mode.endswith("unbinned")
        defaults = {
            "calibration_file": None, "depth_camera": None, "R_colour_depth": None, "t_colour_depth": None,
            "sigma_1m_mm": 1.5, "ambient_ir": 0.2, "amplitude_noise": 0.08, "saturation": 1500.0,
            "vignetting": 2.0, "reference_reflectivity": REFERENCE_REFLECTIVITY,
            "min_range_m": m["min_range_m"], "range_max_m": m["range_max_m"], "max_range_m": None,
            "bias_mm": 1.0, "wiggle_mm": 1.5, "wiggle_period_m": 0.1875,
            "edge_rel_threshold": 0.02, "edge_gap_m": 0.15, "edge_distance_exponent": 1.0, "edge_gap_power": 4.0,
            "mixed_depth": "dominant",
            "multipath_window": 7 if unbinned else 4, "multipath_bias_mm": 10.0, "multipath_invalid": 0.6,
            "hexagon_top_fraction": 0.5, "fov_half_angle_deg": 60.0,
            "temporal_noise": True, "edge_filter": True, "multipath": True, "render_scale": 1.0,
        } | RGB_DEFAULTS
        kinds = {"calibration_file": str, "depth_camera": "dict", "R_colour_depth": "mat3", "t_colour_depth": "vec3", "max_range_m": float,
                 "multipath_window": int} | RGB_KINDS
        p = resolve(defaults, kinds, params,
                    positive=("sigma_1m_mm", "saturation", "range_max_m", "reference_reflectivity", "wiggle_period_m",
                              "edge_rel_threshold", "edge_gap_m", "render_scale", "fov_half_angle_deg"),
                    unit=("hexagon_top_fraction", "multipath_invalid"))
        if p["mixed_depth"] not in MIXED_DEPTH:
            raise SynthError(f"sensor.params.mixed_depth: expected one of {', '.join(MIXED_DEPTH)}, "
                             f"got {p['mixed_depth']!r}")
        self.params = p
        cal = load_calibration(p["calibration_file"]) if p["calibration_file"] else default_calibration()
        self.depth_camera: CameraModel = cal.depth_camera(self.mode)
        if p["depth_camera"]:
            self.depth_camera = _override_camera(self.depth_camera, p["depth_camera"])
        self.metric_radius = cal.metric_radius
        self.R = np.array(p["R_colour_depth"], float).reshape(3, 3) if p["R_colour_depth"] else cal.R_colour_depth
        self.t = np.array(p["t_colour_depth"], float) if p["t_colour_depth"] else cal.t_colour_depth
        if abs(np.linalg.det(self.R) - 1) > 1e-3 or np.abs(self.R @ self.R.T - np.eye(3)).max() > 1e-3:
            raise SynthError("sensor.params.R_colour_depth: not a rotation matrix")
        self.T_colour_depth = np.eye(4)
        self.T_colour_depth[:3, :3], self.T_colour_depth[:3, 3] = self.R, self.t
        self.gain = p["range_max_m"] ** 2 / p["reference_reflectivity"]
        # k from the anchor: sigma_1m_mm at 1 m, 50 % reflectivity, head-on, on axis, NFOV unbinned.
        s_ref = MODES["nfov_unbinned"]["range_max_m"] ** 2 / REFERENCE_REFLECTIVITY * 0.5
        k = p["sigma_1m_mm"] * s_ref / np.sqrt(s_ref + p["ambient_ir"])
        self.tof = ToFParams(
            gain=self.gain, k_mm=k, ambient=p["ambient_ir"], amplitude_noise=p["amplitude_noise"],
            saturation=p["saturation"], vignetting=p["vignetting"], min_range_m=p["min_range_m"],
            max_range_m=p["max_range_m"], bias_mm=p["bias_mm"], wiggle_mm=p["wiggle_mm"],
            wiggle_period_m=p["wiggle_period_m"], edge_rel_threshold=p["edge_rel_threshold"],
            edge_gap_m=p["edge_gap_m"], edge_distance_exponent=p["edge_distance_exponent"],
            edge_gap_power=p["edge_gap_power"],
            multipath_window=p["multipath_window"], multipath_bias_mm=p["multipath_bias_mm"],
            multipath_invalid=p["multipath_invalid"], temporal_noise=p["temporal_noise"],
            edge_filter=p["edge_filter"], multipath=p["multipath"], mixed_depth=p["mixed_depth"])
        self.rgb = rgb_params(p)
        self._geom: DepthGeometry | None = None
        self._transforms: dict = {}

    # --- geometry ----------------------------------------------------------------------------
    @property
    def geometry(self) -> DepthGeometry:
        if self._geom is None:
            p = self.params
            self._geom = depth_geometry(self.depth_camera, MODES[self.mode]["mask"],
                                        half_angle_deg=p["fov_half_angle_deg"], top_fraction=p["hexagon_top_fraction"],
                                        metric_radius=self.metric_radius, render_scale=p["render_scale"])
        return self._geom

    def transform_for(self, colour: CameraModel, gl_context=None):
        """The depth -> colour transform into ``colour``, drawing in ``gl_context`` (a backend's
        shared moderngl context) or, without one, in a private context."""
        from synth.sensors.transform import DepthToColour
        key = (colour, id(gl_context))
        if key not in self._transforms:
            self._transforms[key] = DepthToColour(self.geometry.rays, self.R, self.t, colour, ctx=gl_context)
        return self._transforms[key]

    # --- the three steps ---------------------------------------------------------------------
    def views(self, scene: FrameScene) -> dict[str, View]:
        """The depth camera's view: no colour; normals and IR where the backend renders them."""
        return {DEPTH_VIEW: View(self.geometry.render_camera, scene.T_world_cam @ self.T_colour_depth,
                                 passes=frozenset(), optional=frozenset({Pass.NORMALS, Pass.IR}))}

    def render_view(self, scene: FrameScene, renderer) -> DepthView:
        """:meth:`views` rendered through ``renderer`` (the backend interface) and read."""
        from synth.render.base import render_views
        return self.depth_view(render_views(renderer, scene, self.views(scene))[DEPTH_VIEW])

    def depth_view(self, out) -> DepthView:
        """The depth camera's clean view from the render of :meth:`views` (a ``RenderOutput``)."""
        g = self.geometry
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

    def noisy_depth(self, view: DepthView, rng_depth: np.random.Generator):
        return simulate_tof(self.geometry, view.Z, view.normals, view.ir, self.tof, rng_depth)

    def to_colour(self, depth_m: np.ndarray, colour: CameraModel, gl_context=None) -> np.ndarray:
        return self.transform_for(colour, gl_context)(depth_m)

    def process(self, scene: FrameScene, clean: CleanFrame, view: DepthView, rng_depth, rng_rgb,
                rgb: bool = True, gl_context=None) -> SensorOutput:
        tof = self.noisy_depth(view, rng_depth)
        zc = self.to_colour(tof.depth_m, scene.camera, gl_context)
        depth_mm = depth_to_mm(zc)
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
    P = np.dstack([(u - cam.cx) / cam.fx * depth, (v - cam.cy) / cam.fy * depth, depth]).astype(np.float32)
    du = np.zeros_like(P)
    dv = np.zeros_like(P)
    du[:, 1:-1] = P[:, 2:] - P[:, :-2]
    dv[1:-1] = P[2:] - P[:-2]
    n = np.cross(dv, du)
    n /= np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-12)
    flip = np.sum(n * P, -1) > 0                      # face the camera
    n[flip] *= -1
    n[depth <= 0] = 0
    return n.astype(np.float32)


def _override_camera(cam: CameraModel, over: dict) -> CameraModel:
    d = dict(width=cam.width, height=cam.height, fx=cam.fx, fy=cam.fy, cx=cam.cx, cy=cam.cy,
             distortion=cam.distortion)
    for k, v in over.items():
        where = f"sensor.params.depth_camera.{k}"
        if k in ("fx", "fy", "cx", "cy"):
            if isinstance(v, bool) or not isinstance(v, (int, float)) or (k in ("fx", "fy") and v <= 0):
                raise SynthError(f"{where}: expected a positive number, got {v!r}" if k in ("fx", "fy")
                                 else f"{where}: expected a number, got {v!r}")
            d[k] = float(v)
        elif k == "distortion":
            if not (isinstance(v, (list, tuple)) and len(v) in (0, 4, 5, 8)
                    and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v)):
                raise SynthError(f"{where}: expected 0, 4, 5 or 8 OpenCV coefficients, got {v!r}")
            d[k] = tuple(float(x) for x in v)
        else:
            raise SynthError(f"{where}: unknown key (choose from fx, fy, cx, cy, distortion; the resolution "
                             f"is the mode's)")
    return CameraModel(**d)


class AzureKinectNFOVUnbinned(AzureKinect):
    mode, name = "nfov_unbinned", "azure_kinect_nfov_unbinned"


class AzureKinectNFOVBinned(AzureKinect):
    mode, name = "nfov_binned", "azure_kinect_nfov_binned"


class AzureKinectWFOVBinned(AzureKinect):
    mode, name = "wfov_binned", "azure_kinect_wfov_binned"


class AzureKinectWFOVUnbinned(AzureKinect):
    mode, name = "wfov_unbinned", "azure_kinect_wfov_unbinned"


class IPhoneLiDAR:
    """iPhone/iPad LiDAR as DTTD v2 recorded it: a 256x192 depth map (ARKit sceneDepth, aligned with
    the colour camera) upsampled to the colour image. The low-resolution map is taken from the clean
    colour-aligned depth (area-correct nearest sampling), gets distance-proportional noise, range and
    confidence (edge) invalidation, and is upsampled back (nearest by default, as DTTD v2 did)."""

    name = "iphone_lidar"

    def __init__(self, **params):
        defaults = {"depth_width": 256, "depth_height": 192, "sigma_mm": 2.0, "sigma_per_m_mm": 6.0,
                    "bias_mm": 0.0, "min_range_m": 0.2, "max_range_m": 5.0, "edge_gap_m": 0.1,
                    "upsample": "nearest", "temporal_noise": True} | RGB_DEFAULTS
        kinds = {"depth_width": int, "depth_height": int, "upsample": str} | RGB_KINDS
        p = resolve(defaults, kinds, params, positive=("depth_width", "depth_height", "max_range_m", "edge_gap_m"))
        if p["upsample"] not in ("nearest", "linear"):
            raise SynthError(f"sensor.params.upsample: choose nearest or linear, got {p['upsample']!r}")
        self.params = p
        self.rgb = rgb_params(p)

    def views(self, scene) -> dict[str, View]:
        return {}            # works on the colour-aligned clean depth

    def simulate(self, scene, clean, rendered, rng_depth, rng_rgb, *, gl_context=None) -> SensorOutput:
        p = self.params
        H, W = clean.depth.shape
        w, h = p["depth_width"], p["depth_height"]
        z = cv2.resize(clean.depth.astype(np.float32), (w, h), interpolation=cv2.INTER_NEAREST)
        valid = (z >= p["min_range_m"]) & (z <= p["max_range_m"])
        zmax = cv2.dilate(z, np.ones((3, 3), np.uint8))
        zmin = cv2.erode(np.where(z > 0, z, 1e3).astype(np.float32), np.ones((3, 3), np.uint8))
        valid &= (zmax - zmin) < p["edge_gap_m"]          # ARKit low confidence at depth edges
        if p["temporal_noise"]:
            sigma = (p["sigma_mm"] + p["sigma_per_m_mm"] * z) * 1e-3
            z = z + sigma * rng_depth.standard_normal(z.shape, dtype=np.float32) + p["bias_mm"] * 1e-3
        z = np.where(valid, z, 0).astype(np.float32)
        interp = cv2.INTER_NEAREST if p["upsample"] == "nearest" else cv2.INTER_LINEAR
        up = cv2.resize(z, (W, H), interpolation=interp)
        if interp == cv2.INTER_LINEAR:
            up[cv2.resize((z == 0).astype(np.uint8), (W, H), interpolation=cv2.INTER_LINEAR) > 0] = 0
        rgb, extra = apply_rgb(scene, clean.rgb, self.rgb, rng_rgb, clean.depth)
        return SensorOutput(rgb, depth_to_mm(up), {"model": self.name, "depth_resolution": [w, h], "rgb": extra})


def register(registry: dict) -> None:
    for cls in (AzureKinectNFOVUnbinned, AzureKinectNFOVBinned, AzureKinectWFOVBinned, AzureKinectWFOVUnbinned,
                IPhoneLiDAR):
        registry[cls.name] = cls


assert set(MODES) == set(DEPTH_MODE_INFO)
