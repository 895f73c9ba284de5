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

SETUP_CHUNK = 1 << 15   # elements per block of the per-pixel set-up computations (float64 temporaries of 256 KiB)


def flat_blocks(n: int, size: int | None = None):
    """Slices covering range(n) in blocks of ``size`` (default :data:`SETUP_CHUNK`) elements."""
    size = size or SETUP_CHUNK
    return [slice(i, min(n, i + size)) for i in range(0, n, size)]


def row_blocks(height: int, width: int):
    """Row slices of an image in blocks of about :data:`SETUP_CHUNK` pixels (at least one row)."""
    return flat_blocks(height, max(1, SETUP_CHUNK // max(width, 1)))


def normalised_rows(width: int, height: int, fx: float, fy: float, cx: float, cy: float,
                    rows: slice = slice(None)) -> tuple[np.ndarray, np.ndarray]:
    """Normalised pinhole coordinates ((u - cx) / fx, (v - cy) / fy) of the pixel centres of the
    image rows ``rows`` (all by default): two float64 (rows, width) arrays."""
    r = range(height)[rows]
    x = np.empty((len(r), width))
    y = np.empty_like(x)
    x[:] = (np.arange(width, dtype=np.float64) - cx) / fx
    y[:] = ((np.arange(r.start, r.stop, dtype=np.float64) - cy) / fy)[:, None]
    return x, y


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
        """Apply the distortion model to normalised pinhole coordinates. Large arrays (same shape)
        are done in blocks of :data:`SETUP_CHUNK` elements: the formula is element-wise, so the
        bytes are those of one pass, without its ~25 full-size temporaries (fresh memory is what a
        new worker's set-up pays for)."""
        x, y = np.asarray(x), np.asarray(y)
        if x.shape != y.shape or x.size <= SETUP_CHUNK:
            return self._distort(x, y)
        xf, yf = x.reshape(-1), y.reshape(-1)
        xd = yd = None
        for s in flat_blocks(xf.size):
            a, b = self._distort(xf[s], yf[s])
            if xd is None:
                xd, yd = np.empty(xf.size, a.dtype), np.empty(xf.size, b.dtype)
            xd[s], yd[s] = a, b
        return xd.reshape(x.shape), yd.reshape(x.shape)

    def _distort(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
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
        """Exact inverse of :meth:`distort_normalized` by Newton iteration (numerical Jacobian), flat
        float64. OpenCV's iterative undistortion gives the start (per point), then all points take
        the same number of Newton steps (until the largest error is below 1e-13); both run in
        blocks of :data:`SETUP_CHUNK` points, so only the inputs and the results are full size."""
        xd, yd = np.ravel(xd).astype(np.float64, copy=False), np.ravel(yd).astype(np.float64, copy=False)
        n = xd.size
        x, y = np.empty(n), np.empty(n)
        dist = np.asarray(self._dist8())
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-12)
        for s in flat_blocks(n):
            pts = np.stack([xd[s], yd[s]], -1).reshape(-1, 1, 2)
            und = cv2.undistortPointsIter(pts, np.eye(3), dist, None, None, crit)
            x[s], y[s] = und[:, 0, 0], und[:, 0, 1]
        h = 1e-7
        for _ in range(iters):
            ex_max = ey_max = -np.inf         # np.maximum: a NaN anywhere stays NaN, as in one pass
            for s in flat_blocks(n):
                fx_, fy_ = self._distort(x[s], y[s])
                ex_max = np.maximum(ex_max, np.abs(fx_ - xd[s]).max())
                ey_max = np.maximum(ey_max, np.abs(fy_ - yd[s]).max())
            if max(ex_max, ey_max) < 1e-13:
                break
            for s in flat_blocks(n):
                xs, ys = x[s], y[s]
                fx_, fy_ = self._distort(xs, ys)
                ex, ey = fx_ - xd[s], fy_ - yd[s]
                ax, ay = self._distort(xs + h, ys)
                bx, by = self._distort(xs, ys + h)
                j11, j21 = (ax - fx_) / h, (ay - fy_) / h
                j12, j22 = (bx - fx_) / h, (by - fy_) / h
                det = j11 * j22 - j12 * j21
                nx = xs - (j22 * ex - j12 * ey) / det
                ny = ys - (-j21 * ex + j11 * ey) / det
                x[s], y[s] = nx, ny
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
        return render_setup(self)[0]

    def to_json(self) -> dict:
        return {"width": self.width, "height": self.height, "fx": self.fx, "fy": self.fy,
                "cx": self.cx, "cy": self.cy, "distortion": list(self.distortion)}


def _source_coords(cam: CameraModel) -> tuple[np.ndarray, np.ndarray]:
    """For every output pixel, its normalised undistorted coordinates (flat, float64)."""
    return cam.undistort_normalized(*normalised_rows(cam.width, cam.height, cam.fx, cam.fy, cam.cx, cam.cy))


_SETUP_CACHE: dict[CameraModel, tuple[CameraModel, np.ndarray, np.ndarray]] = {}


def render_setup(cam: CameraModel, margin: int = 2):
    hit = _SETUP_CACHE.get(cam)
    if hit is None:
        x, y = _source_coords(cam)
        blocks = flat_blocks(x.size)
        umin = vmin = np.inf
        umax = vmax = -np.inf
        for s in blocks:
            us, vs = cam.fx * x[s] + cam.cx, cam.fy * y[s] + cam.cy
            umin, umax = min(umin, us.min()), max(umax, us.max())
            vmin, vmax = min(vmin, vs.min()), max(vmax, vs.max())
        u0, v0 = int(np.floor(umin)) - margin, int(np.floor(vmin)) - margin
        w = int(np.ceil(umax)) + margin - u0 + 1
        h = int(np.ceil(vmax)) + margin - v0 + 1
        pin = CameraModel(w, h, cam.fx, cam.fy, cam.cx - u0, cam.cy - v0, ())
        mx, my = np.empty(x.size, np.float32), np.empty(x.size, np.float32)
        for s in blocks:
            mx[s] = cam.fx * x[s] + cam.cx - u0
            my[s] = cam.fy * y[s] + cam.cy - v0
        hit = (pin, mx.reshape(cam.height, cam.width), my.reshape(cam.height, cam.width))
        _SETUP_CACHE[cam] = hit
    return hit


def undistorted_grid(cam: CameraModel) -> tuple[np.ndarray, np.ndarray]:
    """Normalised undistorted coordinates (x, y) of every pixel centre of ``cam`` (float32, cached
    with the camera's render set-up)."""
    if cam.is_pinhole:
        u, v = np.meshgrid(np.arange(cam.width, dtype=np.float32), np.arange(cam.height, dtype=np.float32))
        return (u - np.float32(cam.cx)) / np.float32(cam.fx), (v - np.float32(cam.cy)) / np.float32(cam.fy)
    pin, mx, my = render_setup(cam)
    return (mx - np.float32(pin.cx)) / np.float32(pin.fx), (my - np.float32(pin.cy)) / np.float32(pin.fy)


class Distorter:
    """Resamples pinhole renders of ``camera.render_camera()`` into ``camera``'s distorted image."""

    def __init__(self, camera: CameraModel):
        self.camera = camera
        if camera.is_pinhole:
            self.source = camera
            return
        self.source, mx, my = render_setup(camera)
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
