"""Azure Kinect factory calibration: parsing, per-mode depth intrinsics, depth -> colour extrinsics.

The factory calibration (``CalibrationInformation.Cameras`` as the sensor SDK exports it) stores
each camera's intrinsics normalised by its sensor size, in the SDK's parameter order
``cx, cy, fx, fy, k1..k6, codx, cody, p2, p1`` (tangential terms swapped relative to OpenCV).
Per-mode intrinsics follow the SDK's ``transformation_get_mode_specific_camera_calibration``:
scale by the binned calibration resolution, subtract the crop offset, shift by -0.5 px to
integer pixel centres.

The defaults below are parsed from a real device's factory calibration
(``shared/data/azure_kinect/device_a_calibration.json``, from the pyk4a project's test assets,
MIT); ``tests/test_sensor_geometry.py`` re-parses that file and checks they agree.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from synth.confinement import read_text
from synth.errors import SynthError
from synth.camera import CameraModel

# Depth modes: (binned calibration resolution, crop offset, output resolution) - the sensor SDK's
# mode table (k4a transformation: NFOV is the 640x576 crop at (192, 180) of the 1024x1024 sensor).
MAX_CALIBRATION_BYTES = 1 << 20    # an SDK calibration JSON is a few KB

DEPTH_MODE_INFO = {
    "nfov_unbinned": ((1024, 1024), (192, 180), (640, 576)),
    "nfov_binned": ((512, 512), (96, 90), (320, 288)),
    "wfov_binned": ((512, 512), (0, 0), (512, 512)),
    "wfov_unbinned": ((1024, 1024), (0, 0), (1024, 1024)),
}

# device_a (serial 001514394512): depth camera CALIBRATION_CameraLocationD0, SDK order
# cx, cy, fx, fy, k1, k2, k3, k4, k5, k6, codx, cody, p2, p1 (normalised by 1024).
DEVICE_A_DEPTH_PARAMS = (
    0.51296979188919067, 0.51692354679107666, 0.4927808940410614, 0.49290284514427185,
    0.54793977737426758, -0.020971370860934258, -0.0026522316038608551, 0.88967907428741455,
    0.086130209267139435, -0.013910384848713875, 0.0, 0.0, -7.2104157879948616e-05,
    2.0557534298859537e-05,
)
DEVICE_A_METRIC_RADIUS = 1.7399997711181641
# device_a: colour camera CALIBRATION_CameraLocationPV0 Rt = depth -> colour (X_c = R X_d + t).
DEVICE_A_R_COLOUR_DEPTH = (
    0.99999922513961792, 0.0011817576596513391, -0.00044814043212682009,
    -0.0011387512786313891, 0.99628061056137085, 0.0861603245139122,
    0.0005482942215166986, -0.086159750819206238, 0.9962812066078186,
)
DEVICE_A_T_COLOUR_DEPTH = (-0.032083429396152496, -0.0022053730208426714, 0.0038836926687508821)


@dataclass(frozen=True)
class KinectCalibration:
    depth_params: tuple[float, ...]      # SDK order, normalised (14 values)
    metric_radius: float                 # validity radius of the depth lens model (normalised)
    R_colour_depth: np.ndarray           # 3x3
    t_colour_depth: np.ndarray           # 3, metres
    colour_params: tuple[float, ...] | None = None   # colour camera, SDK order, normalised (None: not loaded)

    def depth_camera(self, mode: str) -> CameraModel:
        return depth_camera_for_mode(self.depth_params, mode)

    def colour_camera(self, width: int, height: int) -> CameraModel | None:
        """The colour camera at one of its output resolutions (None without colour intrinsics): the
        SDK's colour modes scale the 4:3 sensor calibration to ``width`` and crop the 16:9 modes'
        rows symmetrically (720p: fy = fy_n * 960, cy = cy_n * 960 - 120 - 0.5)."""
        if self.colour_params is None:
            return None
        cx, cy, fx, fy = self.colour_params[:4]
        bh = width * 3 / 4                      # the binned 4:3 calibration height
        oy = (bh - height) / 2
        return CameraModel(width, height, fx * width, fy * bh, cx * width - 0.5, cy * bh - oy - 0.5,
                           opencv_distortion(self.colour_params))

    @property
    def T_colour_depth(self) -> np.ndarray:
        T = np.eye(4)
        T[:3, :3] = self.R_colour_depth
        T[:3, 3] = self.t_colour_depth
        return T


def default_calibration() -> KinectCalibration:
    return KinectCalibration(DEVICE_A_DEPTH_PARAMS, DEVICE_A_METRIC_RADIUS,
                             np.array(DEVICE_A_R_COLOUR_DEPTH, float).reshape(3, 3),
                             np.array(DEVICE_A_T_COLOUR_DEPTH, float))


def opencv_distortion(p) -> tuple[float, ...]:
    """SDK order (.. k1..k6 at 4..9, p2 at 12, p1 at 13) -> OpenCV (k1, k2, p1, p2, k3, k4, k5, k6)."""
    k1, k2, k3, k4, k5, k6 = p[4:10]
    p2, p1 = p[12], p[13]
    return (k1, k2, p1, p2, k3, k4, k5, k6)


def depth_camera_for_mode(params, mode: str) -> CameraModel:
    if mode not in DEPTH_MODE_INFO:
        raise SynthError(f"sensor.params.mode: unknown depth mode {mode!r} (choose from {', '.join(DEPTH_MODE_INFO)})")
    (bw, bh), (ox, oy), (w, h) = DEPTH_MODE_INFO[mode]
    cx, cy, fx, fy = params[:4]
    return CameraModel(w, h, fx * bw, fy * bh, cx * bw - ox - 0.5, cy * bh - oy - 0.5, opencv_distortion(params))


def load_calibration(path: str | Path) -> KinectCalibration:
    """Parse an SDK calibration JSON (``CalibrationInformation``; a UTF-8 BOM is accepted)."""
    text = read_text(path, "sensor.params.calibration_file", MAX_CALIBRATION_BYTES)
    try:
        data = json.loads(text)
        cams = {c["Location"]: c for c in data["CalibrationInformation"]["Cameras"]}
        d, c = cams["CALIBRATION_CameraLocationD0"], cams["CALIBRATION_CameraLocationPV0"]
        dp = tuple(float(v) for v in d["Intrinsics"]["ModelParameters"][:14])
        cp = tuple(float(v) for v in c["Intrinsics"]["ModelParameters"][:14])
        R = np.array(c["Rt"]["Rotation"], float).reshape(3, 3)
        t = np.array(c["Rt"]["Translation"], float)
        Rd = np.array(d["Rt"]["Rotation"], float).reshape(3, 3)
        td = np.array(d["Rt"]["Translation"], float)
        radius = float(d.get("MetricRadius") or 0.0) or DEVICE_A_METRIC_RADIUS
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as exc:
        why = f"missing key {exc}" if isinstance(exc, KeyError) else f"{type(exc).__name__}: {exc}"
        raise SynthError(f"sensor.params.calibration_file: {path}: not an Azure Kinect calibration ({why})") from None
    if not all(np.isfinite(np.asarray(v, float)).all() for v in (dp, cp, R, t, Rd, td, radius)):
        raise SynthError(f"sensor.params.calibration_file: {path}: non-finite numbers (NaN or infinity)")
    # Rt of each camera maps the depth camera (reference) into it; with a non-identity depth Rt,
    # compose: colour <- reference <- depth.
    T_ref_d = np.eye(4)
    T_ref_d[:3, :3], T_ref_d[:3, 3] = Rd, td
    T_c_ref = np.eye(4)
    T_c_ref[:3, :3], T_c_ref[:3, 3] = R, t
    T = T_c_ref @ np.linalg.inv(T_ref_d)
    return KinectCalibration(dp, radius, T[:3, :3], T[:3, 3], cp if len(cp) == 14 else None)


def rotation_angle_deg(R: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))))
