"""Colour sensor effects: exposure and white-balance variation, motion blur, shot + read noise.

Applied to the rendered (sRGB, gamma 2 like the raster backend) colour image, in linear light.
The noise follows the lighting: a dimmer scene makes the camera's auto exposure raise its
analogue gain, so the same photo-electron noise is amplified (``gain = clip(light_ref /
scene_light, 1, max_gain)`` times a per-preset factor). JPEG compression itself is the writer's
job (``outputs.jpeg_quality``); ``jpeg_quality`` here adds an extra pre-compression pass.
"""

from __future__ import annotations

import functools
from typing import Annotated, Literal, Optional

import cv2
import numpy as np
from pydantic import Field

from synth.scene import FrameScene
from synth.camera import CameraModel, undistorted_grid
from synth.sensors.params import SensorParams

try:  # compiled single-pass colour noise (synth.sensors._fused)
    from synth.sensors import _fused
except ImportError:  # pragma: no cover - numba is a pinned dependency
    _fused = None

_UNIT_GAINS = np.ones(3, np.float32)     # the noise kernel's gains where the exposure was applied before a blur


class RGBParams(SensorParams):
    """Colour sensor effects (every sensor except ``ideal``)."""

    rgb_effects: bool = True
    """colour effects on (false: the rendered colour unchanged)"""
    full_well_e: float = Field(6000.0, gt=0, le=1e15)
    """photo-electrons at white at gain 1 (e-)"""
    read_noise_e: float = Field(3.0, ge=0, le=1e4)
    """read noise (e- rms)"""
    light_ref: float = Field(1.25, gt=0, le=1e3)
    """scene light giving gain 1 (sum of light intensity x colour + ambient; 1.25 = one light of intensity 1 plus
    ambient 0.25)"""
    max_gain: float = Field(8.0, ge=1, le=1e3)
    """auto-exposure gain cap: gain = clip(light_ref / scene light, 1, max_gain)"""
    preset_gain: Optional[dict[Literal["normal", "dim", "dark"], Annotated[float, Field(gt=0, le=1e3)]]] = Field(
        None)
    """extra gain per lighting preset (default normal 1, dim 1.5, dark 2.5)"""
    exposure_jitter: float = Field(0.05, ge=0, le=2)
    """std of log exposure per frame"""
    wb_jitter: float = Field(0.03, ge=0, le=2)
    """std of log red/blue white-balance gains per frame"""
    motion_blur_px: float = Field(0.0, ge=0, le=1000)
    """linear blur kernel length (px, 0 = off)"""
    motion_blur_angle_deg: Optional[float] = Field(None, ge=-360, le=360)
    """linear blur direction (deg; null: random per frame)"""
    motion_blur_shutter: float = Field(0.0, ge=0, le=1)
    """shutter open for this share of the frame interval along an orbit's camera path (0 = off)"""
    jpeg_quality: int = Field(0, ge=0, le=100)
    """extra JPEG round trip at this quality before the writer's own (0 = off)"""

    @property
    def enabled(self) -> bool:
        return self.rgb_effects


DEFAULT_PRESET_GAIN = {"normal": 1.0, "dim": 1.5, "dark": 2.5}


def scene_light(scene: FrameScene) -> float:
    lights = sum(float(L.intensity) * max(L.colour) for L in scene.lights)
    return lights + float(scene.environment.ambient)


def analogue_gain(scene: FrameScene, p: RGBParams) -> float:
    g = np.clip(p.light_ref / max(scene_light(scene), 1e-6), 1.0, p.max_gain)
    presets = DEFAULT_PRESET_GAIN | (p.preset_gain or {})
    return float(g * presets.get(scene.lighting_preset, 1.0))


def camera_motion_flow(cam: CameraModel, depth: np.ndarray, T_cam_next: np.ndarray, t: float) -> np.ndarray:
    """(H, W, 2) image displacement in pixels of every pixel's surface point when the camera moves
    by the fraction ``t`` of its motion over one frame interval (rotation scaled about its axis,
    translation linearly). Pixels without depth (sky, environment) are taken 1 km away."""
    x, y = undistorted_grid(cam)
    rvec, _ = cv2.Rodrigues(np.ascontiguousarray(T_cam_next[:3, :3], np.float64))
    R, _ = cv2.Rodrigues(rvec * t)
    c = (T_cam_next[:3, 3] * t).astype(np.float32)
    Rt = R.T.astype(np.float32)                     # X_t = R^T (X - c)
    Z = np.where(depth > 0, depth, np.float32(1e3)).astype(np.float32)
    X, Y = x * Z - c[0], y * Z - c[1]
    Zs = Z - c[2]
    xt = Rt[0, 0] * X + Rt[0, 1] * Y + Rt[0, 2] * Zs
    yt = Rt[1, 0] * X + Rt[1, 1] * Y + Rt[1, 2] * Zs
    zt = np.maximum(Rt[2, 0] * X + Rt[2, 1] * Y + Rt[2, 2] * Zs, np.float32(1e-3))
    xn, yn = xt / zt, yt / zt
    if not cam.is_pinhole:
        xn, yn = cam.distort_normalized(xn, yn)
    u, v = _pixel_grid(depth.shape)
    flow = np.empty(depth.shape + (2,), np.float32)      # pixel at t minus pixel now (its centre)
    flow[..., 0] = np.float32(cam.fx) * xn + np.float32(cam.cx) - u
    flow[..., 1] = np.float32(cam.fy) * yn + np.float32(cam.cy) - v
    return flow


@functools.lru_cache(maxsize=4)
def _pixel_grid(shape) -> tuple[np.ndarray, np.ndarray]:
    """Pixel-centre coordinates u, v (float32, read-only, cached per image size)."""
    u, v = np.meshgrid(np.arange(shape[1], dtype=np.float32), np.arange(shape[0], dtype=np.float32))
    u.flags.writeable = v.flags.writeable = False
    return u, v


def camera_motion_blur(img: np.ndarray, depth: np.ndarray, cam: CameraModel, T_cam_next: np.ndarray,
                       shutter: float) -> tuple[np.ndarray, dict]:
    """Blur along each pixel's own image path while the shutter is open (``shutter`` x the frame
    interval, centred on the frame's pose): the mean of the image sampled along the path, which
    follows the camera's rotation and translation with per-pixel parallax from ``depth``."""
    F = camera_motion_flow(cam, depth, T_cam_next, 0.5 * shutter)      # displacement at shutter close
    length = 2.0 * cv2.magnitude(F[..., 0], F[..., 1])
    sub = length[::4, ::4].ravel()                      # every 16th pixel sizes the sampling
    k = int(0.995 * (sub.size - 1))
    n = int(np.clip(np.ceil(np.partition(sub, k)[k]) + 1, 2, 48))    # samples ~1 px apart along the paths
    u, v = _pixel_grid(depth.shape)
    grid = cv2.merge([u, v])
    acc = np.zeros(img.shape, np.float32)
    for tau in np.linspace(-1.0, 1.0, n, dtype=np.float32):
        cv2.accumulate(cv2.remap(img, cv2.scaleAdd(F, float(-tau), grid), None, cv2.INTER_LINEAR,
                                 borderMode=cv2.BORDER_REPLICATE), acc)
    acc *= np.float32(1.0 / n)
    acc += 0.5
    info = {"shutter": shutter, "samples": n, "median_px": round(float(np.median(sub)), 3),
            "max_px": round(float(length.max()), 3)}
    return acc.astype(img.dtype), info


def rgb_tables(gains: np.ndarray, fw: np.float32, read2: np.float32) -> tuple[np.ndarray, np.ndarray]:
    """The colour pipeline's tables in numpy: (256, 3) uint8 exposure values y = rint(min(x gains[c],
    255)) (``gains``: float32 square roots of the linear-light gains) and the (256,) float32 noise
    std of each 8-bit value y: sigma_lin = sqrt(y'^2 fw + read2) / fw (y' = y / 255, ``fw`` the full
    well over the gain), then sigma_lin / (2 max(y', sqrt(sigma_lin) / 2, 1e-6)), at most 1, x 255.
    The same float32 operations in the same order as the compiled kernel
    (``synth.sensors._fused.rgb_noise``), so both paths give the same bytes."""
    f = np.float32
    x = np.arange(256, dtype=np.float32)
    lut = np.rint(np.minimum(x[:, None] * gains.astype(np.float32)[None, :], f(255.0))).astype(np.uint8)
    v = x * f(1.0 / 255.0)
    sl = np.sqrt(v * v * fw + read2) / fw
    den = np.maximum(np.maximum(v, f(0.5) * np.sqrt(sl)), f(1e-6))
    sig = np.minimum(sl / (f(2.0) * den), f(1.0)) * f(255.0)
    return np.ascontiguousarray(lut), sig.astype(np.float32)


def apply_rgb(scene: FrameScene, rgb: np.ndarray, p: RGBParams, rng: np.random.Generator,
              depth: np.ndarray | None = None) -> tuple[np.ndarray, dict]:
    """Exposure/white balance (per channel, in linear light), optional motion blur (along the
    camera's path where the frame has one and ``depth`` is given, else a linear kernel), then shot +
    read noise from each 8-bit value's standard deviation: one compiled pass where there is no blur
    (the arithmetic of :func:`rgb_tables`, vectorised), else the tables through ``cv2.LUT``."""
    if not p.enabled:
        return rgb, {}
    from synth.sensors.tof import normals_from, pool_draw
    gain = analogue_gain(scene, p)
    expo = float(np.exp(rng.normal(0.0, p.exposure_jitter))) if p.exposure_jitter else 1.0
    wb = np.exp(rng.normal(0.0, p.wb_jitter, 3)) if p.wb_jitter else np.ones(3)
    wb[1] = 1.0
    extra = {"analogue_gain": round(gain, 4), "exposure": round(expo, 4),
             "white_balance": [round(float(x), 4) for x in wb]}
    # The exposure and white balance act on linear light (gamma 2): y = sqrt(lin x gain) in 8 bits =
    # rint(min(x sqrt(gain), 255)); the noise of each value y is tabulated from the same float32
    # arithmetic as the compiled kernel (rgb_tables: the same bytes either way).
    gains = np.sqrt(expo * wb).astype(np.float32)
    fw = np.float32(p.full_well_e / gain)
    read2 = np.float32(p.read_noise_e ** 2)
    fused = _fused is not None and rgb.ndim == 3 and rgb.shape[2] == 3 and rgb.dtype == np.uint8
    blur = (p.motion_blur_shutter > 0 and scene.T_cam_next is not None and depth is not None) or \
        bool(p.motion_blur_px and p.motion_blur_px > 0)
    # Without blur the exposure is applied inside the fused noise kernel (one pass); else first, by table.
    expose_first = blur or not fused
    lut, sig_lut = rgb_tables(gains, fw, read2) if expose_first else (None, None)
    img = cv2.LUT(np.ascontiguousarray(rgb), lut.reshape(256, 1, 3)) if expose_first else np.ascontiguousarray(rgb)
    if p.motion_blur_shutter > 0 and scene.T_cam_next is not None and depth is not None:
        img, extra["motion_blur"] = camera_motion_blur(img, depth, scene.camera, scene.T_cam_next,
                                                       p.motion_blur_shutter)
    elif p.motion_blur_px and p.motion_blur_px > 0:
        ang = p.motion_blur_angle_deg if p.motion_blur_angle_deg is not None else float(rng.uniform(0, 180))
        n = int(np.ceil(p.motion_blur_px)) | 1
        k = np.zeros((n, n), np.float32)
        c = n // 2
        t = np.linspace(-p.motion_blur_px / 2, p.motion_blur_px / 2, 4 * n)
        a = np.radians(ang)
        xs = np.clip(np.rint(c + t * np.cos(a)).astype(int), 0, n - 1)
        ys = np.clip(np.rint(c + t * np.sin(a)).astype(int), 0, n - 1)
        np.add.at(k, (ys, xs), 1.0)
        k /= k.sum()
        img = cv2.filter2D(img, -1, k, borderType=cv2.BORDER_REFLECT)
        extra["motion_blur"] = {"length_px": p.motion_blur_px, "angle_deg": round(ang, 2)}
    # shot + read noise: electrons e = lin * full_well / gain; sigma_e = sqrt(e + read^2); in 8-bit sRGB
    # the standard deviation at value y is sigma_lin * d(sRGB)/d(lin) = sigma_lin / (2 sqrt(lin)).
    draw = pool_draw(rng, img.size) if fused else None
    if draw is not None:
        # one compiled pass: exposure, noise, rounding offset, clip, uint8 (the numpy steps below, fused)
        pool, off, sign = draw
        out = _fused.rgb_noise(np.ascontiguousarray(img), _UNIT_GAINS if blur else gains, fw, read2, pool, off,
                               sign, np.empty(img.shape, np.uint8))
    else:
        if lut is None:
            lut, sig_lut = rgb_tables(gains, fw, read2)
        if fused:                                # pool too small for the image: fresh normals
            img = img if blur else cv2.LUT(img, lut.reshape(256, 1, 3))
        sd = cv2.LUT(img, sig_lut.reshape(256, 1))
        noise = rng.standard_normal(img.shape, dtype=np.float32) if fused else normals_from(rng, img.shape)
        out = img + sd * noise
        out += np.float32(0.5)
        np.clip(out, 0, 255, out=out)
        out = out.astype(np.uint8)
    if p.jpeg_quality:
        ok, buf = cv2.imencode(".jpg", out[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, int(p.jpeg_quality)])
        out = np.ascontiguousarray(cv2.imdecode(buf, cv2.IMREAD_COLOR)[..., ::-1])
    return out, extra
