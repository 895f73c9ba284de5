"""The colour camera: intrinsics, the OpenCV rational distortion model, and the remap that
turns a pinhole render (with margin) into a truly distorted image.

A synthetic frame that claims distortion coefficients must really be distorted with them -
colour, depth and labels - or every DTTD loader (which undistorts pixel coordinates before
back-projecting) recovers wrong geometry. Renderers therefore always render a *pinhole* image
of :meth:`CameraModel.render_camera`, and :class:`Distorter` resamples it: bilinear for
colour, nearest for depth, labels and masks (never blending ids or depths).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

# DTTD's Azure Kinect colour camera at 1280x720 (see shared/reference/dttd-layout.md).
AZURE_KINECT_720P = dict(
    width=1280, height=720,
    fx=614.81543, fy=614.67017, cx=638.14130, cy=368.83707,
    distortion=(0.41698283, -2.29386592, 0.00098376, -0.00045066,
                1.23773777, 0.29760546, -2.12851882, 1.17534304),
)

CAMERA_PRESETS = {"azure_kinect_720p": AZURE_KINECT_720P}


@dataclass(frozen=True)
class CameraModel:
    """A calibrated camera; pixel centres at integer coordinates (OpenCV)."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    distortion: tuple[float, ...] = field(default=())  # OpenCV order; () or 8 = rational model

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def is_pinhole(self) -> bool:
        return not any(self.distortion)

    def resized(self, width: int, height: int) -> "CameraModel":
        """The same camera at another resolution (pixel-centre correct scaling)."""
        sx, sy = width / self.width, height / self.height
        return CameraModel(width, height, self.fx * sx, self.fy * sy,
                           (self.cx + 0.5) * sx - 0.5, (self.cy + 0.5) * sy - 0.5, self.distortion)

    def distort_normalized(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Apply the distortion model to normalised pinhole coordinates."""
        d = np.zeros(8)
        d[: len(self.distortion)] = self.distortion
        k1, k2, p1, p2, k3, k4, k5, k6 = d
        r2 = x * x + y * y
        r4 = r2 * r2
        r6 = r4 * r2
        radial = (1 + k1 * r2 + k2 * r4 + k3 * r6) / (1 + k4 * r2 + k5 * r4 + k6 * r6)
        xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
        yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
        return xd, yd

    def undistort_normalized(self, xd: np.ndarray, yd: np.ndarray, iters: int = 20) -> tuple[np.ndarray, np.ndarray]:
        """Exact inverse of :meth:`distort_normalized` by Newton iteration (numerical Jacobian)."""
        pts = np.stack([xd, yd], -1).reshape(-1, 1, 2).astype(np.float64)
        und = cv2.undistortPointsIter(pts, np.eye(3), np.asarray(self._dist8()), None, None,
                                      (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-12))
        x, y = und[:, 0, 0].copy(), und[:, 0, 1].copy()
        xd, yd = np.ravel(xd).astype(np.float64), np.ravel(yd).astype(np.float64)
        h = 1e-7
        for _ in range(iters):
            fx_, fy_ = self.distort_normalized(x, y)
            ex, ey = fx_ - xd, fy_ - yd
            if max(np.abs(ex).max(), np.abs(ey).max()) < 1e-13:
                break
            ax, ay = self.distort_normalized(x + h, y)
            bx, by = self.distort_normalized(x, y + h)
            j11, j21 = (ax - fx_) / h, (ay - fy_) / h
            j12, j22 = (bx - fx_) / h, (by - fy_) / h
            det = j11 * j22 - j12 * j21
            x = x - (j22 * ex - j12 * ey) / det
            y = y - (-j21 * ex + j11 * ey) / det
        return x, y

    def _dist8(self) -> list[float]:
        d = list(self.distortion) + [0.0] * (8 - len(self.distortion))
        return d[:8]

    def project(self, pts_cam: np.ndarray) -> np.ndarray:
        """Pixel coordinates (N, 2) of camera-frame points, with distortion."""
        z = pts_cam[:, 2]
        x, y = pts_cam[:, 0] / z, pts_cam[:, 1] / z
        if not self.is_pinhole:
            x, y = self.distort_normalized(x, y)
        return np.stack([self.fx * x + self.cx, self.fy * y + self.cy], -1)

    def render_camera(self) -> "CameraModel":
        """The pinhole camera a renderer must render so that :class:`Distorter` covers every pixel."""
        if self.is_pinhole:
            return self
        return _render_setup(self)[0]

    def to_json(self) -> dict:
        return {"width": self.width, "height": self.height, "fx": self.fx, "fy": self.fy,
                "cx": self.cx, "cy": self.cy, "distortion": list(self.distortion)}


def _source_coords(cam: CameraModel) -> tuple[np.ndarray, np.ndarray]:
    """For every output pixel, its normalised undistorted coordinates."""
    u, v = np.meshgrid(np.arange(cam.width, dtype=np.float64), np.arange(cam.height, dtype=np.float64))
    x, y = cam.undistort_normalized((u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy)
    return x.reshape(u.shape), y.reshape(u.shape)


_SETUP_CACHE: dict[CameraModel, tuple[CameraModel, np.ndarray, np.ndarray]] = {}


def _render_setup(cam: CameraModel, margin: int = 2):
    hit = _SETUP_CACHE.get(cam)
    if hit is None:
        x, y = _source_coords(cam)
        us, vs = cam.fx * x + cam.cx, cam.fy * y + cam.cy
        u0, v0 = int(np.floor(us.min())) - margin, int(np.floor(vs.min())) - margin
        w = int(np.ceil(us.max())) + margin - u0 + 1
        h = int(np.ceil(vs.max())) + margin - v0 + 1
        pin = CameraModel(w, h, cam.fx, cam.fy, cam.cx - u0, cam.cy - v0, ())
        hit = (pin, (us - u0).astype(np.float32), (vs - v0).astype(np.float32))
        _SETUP_CACHE[cam] = hit
    return hit


def undistorted_grid(cam: CameraModel) -> tuple[np.ndarray, np.ndarray]:
    """Normalised undistorted coordinates (x, y) of every pixel centre of ``cam`` (float32, cached
    with the camera's render set-up)."""
    if cam.is_pinhole:
        u, v = np.meshgrid(np.arange(cam.width, dtype=np.float32), np.arange(cam.height, dtype=np.float32))
        return (u - np.float32(cam.cx)) / np.float32(cam.fx), (v - np.float32(cam.cy)) / np.float32(cam.fy)
    pin, mx, my = _render_setup(cam)
    return (mx - np.float32(pin.cx)) / np.float32(pin.fx), (my - np.float32(pin.cy)) / np.float32(pin.fy)


class Distorter:
    """Resamples pinhole renders of ``camera.render_camera()`` into ``camera``'s distorted image."""

    def __init__(self, camera: CameraModel):
        self.camera = camera
        if camera.is_pinhole:
            self.source = camera
            return
        self.source, mx, my = _render_setup(camera)
        # Fixed-point maps: bilinear for colour, rounded to the nearest source pixel for the rest.
        self._lin = cv2.convertMaps(mx, my, cv2.CV_16SC2)
        self._near = cv2.convertMaps(mx, my, cv2.CV_16SC2, nninterpolation=True)

    def colour(self, img: np.ndarray) -> np.ndarray:
        if self.camera.is_pinhole:
            return img
        return cv2.remap(img, self._lin[0], self._lin[1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)

    def nearest(self, img: np.ndarray) -> np.ndarray:
        """Depth, ids, masks: every output pixel takes exactly one source pixel's value."""
        if self.camera.is_pinhole:
            return img
        if img.dtype not in (np.uint8, np.uint16, np.float32):
            raise TypeError(f"nearest remap needs uint8, uint16 or float32, not {img.dtype}")
        return cv2.remap(img, self._near[0], None, cv2.INTER_NEAREST)
