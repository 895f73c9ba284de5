"""Amplitude-modulated continuous-wave time-of-flight (850 nm) noise, in the depth camera frame.

Everything is driven by the returned signal of each pixel (in units of the depth engine's
validity threshold, so S = 1 is "just enough"):

    S = G_mode * reflectivity * cos(incidence) / distance^2 * cos(ray angle)^vignetting

``G_mode`` follows from the published operating range: a 15 % target at the far end of the range
is exactly at threshold (``G = range_max^2 / 0.15``). With shot noise dominating, the radial
noise is ``sigma = k * sqrt(S + B) / S`` (B: ambient IR plus read noise, same units) - roughly
proportional to distance and to 1 / sqrt(reflectivity * cos(incidence)). ``k`` is set by one
anchor: ``sigma_1m_mm`` at 1 m, 50 % reflectivity, head-on, in NFOV unbinned. The measured
amplitude carries its own noise; a pixel is invalid when it falls below 1 (too little signal)
or above ``saturation`` (IR saturated). See ``synth/sensors/README.md`` for every constant.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal, Optional

import cv2
import numpy as np
from pydantic import Field

from synth import camera as _camera
from synth.camera import CameraModel, normalised_rows, row_blocks
from synth.sensors.params import SensorParams

try:  # compiled single-pass kernels (synth.sensors._fused)
    from synth.sensors import _fused
except ImportError:  # pragma: no cover - numba is a pinned dependency
    _fused = None

REFERENCE_REFLECTIVITY = 0.15     # the published ranges hold for 15-95 % reflectivity


@dataclass
class DepthGeometry:
    """Per-pixel constants of one depth camera mode: rays, FoV mask, render setup."""

    camera: CameraModel
    rays: np.ndarray          # (H, W, 3) float32, (x, y, 1) undistorted
    ray_norm: np.ndarray      # (H, W) float32, |(x, y, 1)|: radial distance = Z * ray_norm
    unit: np.ndarray          # (H, W, 3) float32 unit rays (depth_geometry: a view of three contiguous planes)
    cos_ray: np.ndarray       # (H, W) float32, cos of the angle to the optical axis
    mask: np.ndarray          # (H, W) bool: illuminated and inside the lens model's validity
    render_camera: CameraModel
    map_x: np.ndarray         # nearest-neighbour remap from the pinhole render
    map_y: np.ndarray
    cache: dict = field(default_factory=dict, repr=False)   # derived per-pixel constants


def hexagon_mask(x: np.ndarray, y: np.ndarray, h_fov_deg: float, v_fov_deg: float,
                 top_fraction: float) -> np.ndarray:
    """NFOV's illuminated hexagon, in undistorted ray space (x = X/Z, y = Y/Z) centred on the
    optical axis (the principal point), as the WFOV circle is: pointed vertices at
    +-tan(h_fov / 2) on the horizontal axis, flat top and bottom edges at +-tan(v_fov / 2) of
    width ``top_fraction`` x the vertex-to-vertex width. With the published 75 x 65 deg it is
    wider than the 640x576 crop (73 deg across), so the image's left and right borders clip it."""
    xv = np.tan(np.radians(h_fov_deg) / 2)
    yt = np.tan(np.radians(v_fov_deg) / 2)
    xt = top_fraction * xv
    ax = np.abs(x)
    return (np.abs(y) <= yt) & (ax <= xv) & (np.abs(y) * (xv - xt) <= yt * (xv - ax) + 1e-12)


def depth_geometry(camera: CameraModel, mask_kind: str, *, half_angle_deg: float, top_fraction: float,
                   metric_radius: float, render_scale: float = 1.0, max_render: int = 1600,
                   hexagon_fov_deg: tuple[float, float] = (88.0, 80.0)) -> DepthGeometry:
    """Per-pixel constants of ``camera`` (row blocks of float64 work written into float32 planes:
    a fresh worker pays for every MB of new memory), kept in the table cache
    (:mod:`synth.sensors.table_cache`)."""
    from synth.sensors import table_cache
    args = (camera, mask_kind, half_angle_deg, top_fraction, metric_radius, render_scale, max_render,
            tuple(hexagon_fov_deg))
    t = table_cache.cached("depth_geometry", args, (__file__, _camera.__file__), lambda: _depth_geometry_tables(*args))
    rw, rh = (int(v) for v in t["render_size"])
    f, rcx, rcy = (float(v) for v in t["render_f_c"])
    pin = CameraModel(rw, rh, f, f, rcx, rcy, ())
    return DepthGeometry(camera, t["rays"], t["ray_norm"], t["unit_planes"].transpose(1, 2, 0), t["cos_ray"],
                         t["mask"], pin, t["map_x"], t["map_y"])


def _depth_geometry_tables(camera: CameraModel, mask_kind: str, half_angle_deg: float, top_fraction: float,
                           metric_radius: float, render_scale: float, max_render: int,
                           hexagon_fov_deg: tuple[float, float]) -> dict[str, np.ndarray]:
    W, H = camera.width, camera.height
    blocks = row_blocks(H, W)

    def block(s):
        return normalised_rows(W, H, camera.fx, camera.fy, camera.cx, camera.cy, s)

    inside_model = np.empty((H, W), bool)
    for s in blocks:
        inside_model[s] = np.hypot(*block(s)) <= metric_radius
    # The rational model is only fitted inside the metric radius: undistort there only.
    sel = [(xd[inside_model[s]], yd[inside_model[s]]) for s in blocks for xd, yd in [block(s)]]
    xd, yd = np.concatenate([a for a, _ in sel]), np.concatenate([b for _, b in sel])
    del sel
    x = np.zeros((H, W))
    y = np.zeros((H, W))
    with np.errstate(all="ignore"):
        xi, yi = camera.undistort_normalized(xd, yd)
    del xd, yd
    bad = ~(np.isfinite(xi) & np.isfinite(yi))
    xi[bad], yi[bad] = 0.0, 0.0
    x[inside_model], y[inside_model] = xi, yi
    inside_model[inside_model] = ~bad
    del xi, yi, bad
    mask = np.empty((H, W), bool)
    x0 = y0 = np.inf
    x1 = y1 = -np.inf
    for s in blocks:
        xs, ys = x[s], y[s]
        if mask_kind == "hexagon":
            m = hexagon_mask(xs, ys, hexagon_fov_deg[0], hexagon_fov_deg[1], top_fraction)
        else:
            rn = np.sqrt(xs * xs + ys * ys + 1.0)
            m = np.degrees(np.arccos(1.0 / rn)) <= half_angle_deg
        m &= inside_model[s]
        mask[s] = m
        if m.any():
            xm, ym = xs[m], ys[m]
            x0, x1, y0, y1 = min(x0, xm.min()), max(x1, xm.max()), min(y0, ym.min()), max(y1, ym.max())
    if not np.isfinite(x0):
        raise ValueError(f"depth camera {W}x{H}: no pixel inside both the illumination mask and the lens model")
    # A pinhole camera covering every masked pixel; nearest-neighbour maps into it.
    f = render_scale * min(camera.fx, camera.fy)
    f = min(f, (max_render - 4) / max(x1 - x0, y1 - y0))
    rw = int(np.ceil((x1 - x0) * f)) + 4
    rh = int(np.ceil((y1 - y0) * f)) + 4
    rcx, rcy = -x0 * f + 2, -y0 * f + 2
    f32 = np.float32
    mx, my = np.empty((H, W), f32), np.empty((H, W), f32)
    rays = np.empty((H, W, 3), f32)
    unit = np.empty((3, H, W), f32).transpose(1, 2, 0)   # planes: unit[..., i] is contiguous (no copies for the kernels)
    ray_norm, cos_ray = np.empty((H, W), f32), np.empty((H, W), f32)
    for s in blocks:
        xs, ys, ms = x[s], y[s], mask[s]
        mx[s] = np.where(ms, xs * f + rcx, -10)
        my[s] = np.where(ms, ys * f + rcy, -10)
        rn = np.sqrt(xs * xs + ys * ys + 1.0)
        r = rays[s]
        r[..., 0], r[..., 1], r[..., 2] = xs, ys, 1.0
        unit[s] = r / rn[..., None]
        ray_norm[s] = rn
        cos_ray[s] = 1.0 / rn
    return {"rays": rays, "ray_norm": ray_norm, "unit_planes": unit.transpose(2, 0, 1), "cos_ray": cos_ray,
            "mask": mask, "map_x": np.round(mx, out=mx), "map_y": np.round(my, out=my),
            "render_size": np.array([rw, rh], np.int64), "render_f_c": np.array([f, rcx, rcy], np.float64)}


def crop(geom: DepthGeometry, r0: int, r1: int, c0: int, c1: int) -> DepthGeometry:
    """The same camera restricted to rows r0:r1, columns c0:c1 (for fast region-of-interest work)."""
    cam = geom.camera
    sub = CameraModel(c1 - c0, r1 - r0, cam.fx, cam.fy, cam.cx - c0, cam.cy - r0, cam.distortion)
    s = (slice(r0, r1), slice(c0, c1))
    return DepthGeometry(sub, geom.rays[s], geom.ray_norm[s], geom.unit[s], geom.cos_ray[s], geom.mask[s],
                         geom.render_camera, geom.map_x[s], geom.map_y[s])


def resample(geom: DepthGeometry, img: np.ndarray) -> np.ndarray:
    """Pinhole render -> the depth camera's (distorted) image, nearest neighbour, 0 outside."""
    return cv2.remap(img, geom.map_x, geom.map_y, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0)


# sigma_1m_mm's anchor: the NFOV unbinned mode's published maximum range (all modes share k).
ANCHOR_RANGE_MAX_M = 3.86


class ToFParams(SensorParams):
    """Time-of-flight noise and invalidation in the depth camera (``simulate_tof``)."""

    sigma_1m_mm: float = Field(1.0, gt=0, le=1000)
    """radial temporal std at 1 m, 50 % reflectivity, head-on, on axis, NFOV unbinned, in the depth image (mm); the
    noise anchor"""
    noise_exponent: float = Field(0.5, gt=0, le=4)
    """sigma = sigma_1m_mm (q / q_ref)^noise_exponent, q = sqrt(S + B) / S (1: pure shot noise; the depth engine's
    filtering makes it grow more slowly)"""
    noise_correlation_px: float = Field(1.0, ge=0, le=20)
    """Gaussian correlation length of the depth noise (kernel sigma, px; 0: white); the per-pixel std is kept"""
    ambient_ir: float = Field(0.2, ge=0, le=1e4)
    """ambient IR + read noise B (units of the threshold signal)"""
    amplitude_noise: float = Field(0.08, ge=0, le=10)
    """amplitude noise sigma_S = amplitude_noise sqrt(S + B): a soft range limit"""
    saturation: float = Field(550.0, gt=0, le=1e9)
    """signal above this saturates and reads 0 (units of the signal of reference_reflectivity at range_max_m)"""
    validity_threshold: float = Field(0.58, gt=0, le=1e6)
    """median of the per-pixel validity threshold on the measured signal (same units); below it a pixel reads 0"""
    validity_spread: float = Field(0.33, ge=0, le=5)
    """log-std of the per-pixel validity threshold: the valid share rises from 5 % to 95 % over exp(3.29 x spread)
    in signal"""
    vignetting: float = Field(2.0, ge=0, le=20)
    """exponent of the cos(ray angle) illumination falloff"""
    reference_reflectivity: float = Field(REFERENCE_REFLECTIVITY, gt=0, le=1)
    """reflectivity that is exactly at threshold at range_max_m"""
    min_range_m: float = Field(0.0, ge=0, le=100)
    """optional hard cut: radial distances below this read 0 (m; 0: off - saturation limits the near range)"""
    range_max_m: float = Field(3.86, gt=0, le=100)
    """published range end; sets the signal gain G = range_max_m^2 / reference_reflectivity (m)"""
    max_range_m: Optional[float] = Field(None, gt=0, le=1000)
    """optional hard cut beyond which depth reads 0 (m; null: only the signal limits the range)"""
    bias_mm: float = Field(1.0, ge=-1000, le=1000)
    """constant depth offset (mm)"""
    wiggle_mm: float = Field(0.3, ge=0, le=1000)
    """AMCW periodic (wiggling) error amplitude (mm)"""
    wiggle_period_m: float = Field(0.1875, gt=0, le=100)
    """period of the wiggling error in distance (m)"""
    edge_rel_threshold: float = Field(0.02, gt=0, le=10)
    """discontinuity test: |second difference of 1/Z| above this share of 1/Z"""
    edge_gap_m: float = Field(0.2, gt=0, le=100)
    """gap that invalidates a mixed pixel with probability 1 - 1/e, at 1 m (m)"""
    edge_distance_exponent: float = Field(0.5, ge=-10, le=10)
    """edge gap scale ~ (1 m / d)^exponent"""
    edge_gap_power: float = Field(4.0, gt=0, le=100)
    """steepness of the edge-drop probability in the gap"""
    mixed_depth: Literal["dominant", "phase_mix"] = "dominant"
    """what a kept mixed edge pixel reads: its dominant surface, or the raw phase mix"""
    multipath_window: int = Field(7, ge=1, le=255)
    """box filter of the concavity measure (px)"""
    multipath_bias_mm: float = Field(10.0, ge=-1000, le=1000)
    """depth bias in a 90 deg concave corner (mm, scaled by its strength)"""
    multipath_invalid: float = Field(0.6, ge=0, le=1)
    """concavity strength above which a pixel is invalid"""
    multipath_scale_ratio: int = Field(3, ge=1, le=20)
    """the concavity must also hold over this many times the window (strong inter-reflection needs two large faces;
    1: off)"""
    emitter_baseline_m: float = Field(0.01, ge=-0.2, le=0.2)
    """IR emitter's offset from the depth camera (m); sets the illuminator shadow beside foreground edges. Unset, the
    Azure Kinect takes this magnitude on the side away from the colour camera (azure_kinect.emitter_side: -x for
    both shared calibrations); set, it is the signed x offset"""
    shadow: bool = True
    """illuminator shadow on"""
    temporal_noise: bool = True
    """temporal depth noise on"""
    edge_filter: bool = True
    """mixed-pixel invalidation on"""
    multipath: bool = True
    """multipath bias and invalidation on"""

    @property
    def gain(self) -> float:
        """G_mode: signal at 1 m, reflectivity 1, head-on, on axis (threshold units)."""
        return self.range_max_m ** 2 / self.reference_reflectivity

    @property
    def k_ref(self) -> float:
        """q_ref = sqrt(S_ref + B) / S_ref at the sigma_1m_mm anchor (NFOV unbinned, 1 m, 50 %)."""
        s_ref = ANCHOR_RANGE_MAX_M ** 2 / REFERENCE_REFLECTIVITY * 0.5
        return float(np.sqrt(s_ref + self.ambient_ir)) / s_ref

    @property
    def k_mm(self) -> float:
        """k of sigma = k q_ref (q / q_ref)^noise_exponent (q = sqrt(S + B) / S), from the sigma_1m_mm anchor."""
        return self.sigma_1m_mm / self.k_ref

    @property
    def ambient(self) -> float:
        return self.ambient_ir


@dataclass
class ToFResult:
    depth_m: np.ndarray          # (H, W) float32 Z in the depth camera, quantised to mm, 0 = invalid
    reasons: dict[str, int]      # pixel counts per invalidation reason
    amplitude: np.ndarray | None = None   # (H, W) float32 measured signal (threshold units): the IR image


_POOL_SIZE = 1 << 23
_POOL_SCALE = 4096      # the pool holds normals x 4096 as int16: +-8 sigma, steps of 0.00024 sigma
_POOL_SEED = 0x5EED
_POOL_BLOCK = 1 << 20
_POOL_RECIPE = 1        # version of _pool_values in the cache key: change it with the recipe
_POOL: np.ndarray | None = None


ENVELOPE_RANDOM_MM = 17.0   # published random error (temporal std) inside the operating range


def envelope_problems(p: ToFParams) -> list[tuple[str, str]]:
    """The sensor's own calibration targets under ``p``, head-on on the axis, against the published
    envelope (``shared/reference/azure-kinect.md``): a 95 % plane at 1 m must not saturate, a 15 %
    plane at the range end ``range_max_m`` must be at least half valid and its noise within 17 mm.
    Returns (field, reason) for each target that loses the envelope."""
    from scipy.special import ndtr
    out = []
    s_white = p.gain * 0.95
    if s_white >= p.saturation:
        out.append(("saturation", f"a 95 % plane at 1 m returns {s_white:.1f} >= saturation {p.saturation:g}: "
                                  f"no valid depth on it"))
    s_far = p.gain * REFERENCE_REFLECTIVITY / p.range_max_m ** 2
    valid = float(ndtr(np.log(s_far / p.validity_threshold) / p.validity_spread)) if p.validity_spread > 0 \
        else float(s_far >= p.validity_threshold)
    if valid < 0.5:
        out.append(("validity_threshold", f"a 15 % plane at the range end {p.range_max_m:g} m is {valid:.0%} valid "
                                          f"(signal {s_far:.2f}, threshold {p.validity_threshold:g})"))
    q = np.sqrt(s_far + p.ambient_ir) / s_far
    sigma = p.sigma_1m_mm * (q / p.k_ref) ** p.noise_exponent
    if sigma > ENVELOPE_RANDOM_MM:
        out.append(("sigma_1m_mm", f"noise {sigma:.1f} mm on a 15 % plane at the range end {p.range_max_m:g} m "
                                   f"(published <= {ENVELOPE_RANDOM_MM:g} mm)"))
    return out


def _normal_pool() -> np.ndarray:
    """A fixed pool of standard normals (seeded constant): per frame the generator picks a random
    offset and sign, which is several times cheaper than drawing fresh normals per pixel and gives
    independent values per pixel and per repetition. Stored as int16 in units of 1/4096 (16 MB,
    half the float32 pool's memory and reads; the kernels that stream it - colour noise, 2.8 M
    values a frame - run ~30 % faster), made in blocks (no full-size float temporary).

    The pool is kept in the table cache (:mod:`synth.sensors.table_cache`, keyed by the bit
    generator, seed, size, scale, recipe version and numpy's version) and mapped copy-on-write: a
    fresh worker then reads the page cache, shared by every worker of the machine, instead of
    drawing 8 M normals into new memory (BENCHMARKS.md, sensor speed part 8). Same bytes either
    way (with the table cache off, it is made in memory)."""
    global _POOL
    if _POOL is None:
        from synth.sensors import table_cache
        key = ("pcg64", _POOL_SEED, _POOL_SIZE, _POOL_SCALE, _POOL_RECIPE)
        _POOL = table_cache.cached("normal_pool", key, (), lambda: {"pool": _make_pool()})["pool"]
    return _POOL


def _make_pool() -> np.ndarray:
    g = np.random.default_rng(_POOL_SEED)
    pool = np.empty(_POOL_SIZE, np.int16)
    for b in range(0, _POOL_SIZE, _POOL_BLOCK):
        pool[b:b + _POOL_BLOCK] = _pool_values(g, min(_POOL_BLOCK, _POOL_SIZE - b))
    return pool


def _pool_values(g: np.random.Generator, n: int) -> np.ndarray:
    """The next ``n`` pool values of ``g`` (float32 normals x 4096, rounded, clipped; int16-valued)."""
    x = g.standard_normal(n, dtype=np.float32)
    x *= np.float32(_POOL_SCALE)
    np.rint(x, out=x)
    np.clip(x, -32767, 32767, out=x)
    return x


def pool_draw(rng: np.random.Generator, n: int) -> tuple[np.ndarray, int, np.float32] | None:
    """The pool, offset and scaled sign of ``n`` normals, for compiled kernels that read the pool
    directly: normal k is ``float32(pool[off + k]) * sign`` (exact: the sign is +-1/4096, a power of
    two, what :func:`normals_from` multiplies out); None when ``n`` is too large for the pool."""
    pool = _normal_pool()
    if n > pool.size // 2:
        return None
    off = int(rng.integers(0, pool.size - n))
    sign = np.float32((1.0 if rng.random() < 0.5 else -1.0) / _POOL_SCALE)
    return pool, off, sign


def normals_from(rng: np.random.Generator, shape) -> np.ndarray:
    n = int(np.prod(shape))
    d = pool_draw(rng, n)
    if d is None:
        return rng.standard_normal(shape, dtype=np.float32)
    pool, off, sign = d
    x = pool[off:off + n].astype(np.float32)
    x *= sign
    return x.reshape(shape)


def illuminator_shadow(geom: DepthGeometry, iz: np.ndarray, baseline_m: float) -> np.ndarray:
    """Pixels the IR emitter cannot light: the emitter sits ``baseline_m`` along the depth camera's
    x axis, so it sees each surface point at ``x_e = X/Z - b/Z`` (undistorted ray space; rows
    are its epipolar lines). Scanning a row away from the emitter, a point is occluded when a
    point beyond it (towards the emitter) projects past it. A foreground edge thereby shadows a
    band of the background on its side away from the emitter, ``f * b * (1/z_fg - 1/z_bg)`` px wide."""
    if baseline_m == 0:
        return np.zeros(iz.shape, bool)
    x = geom.rays[..., 0]
    q = x - np.float32(baseline_m) * iz                    # emitter-side ray coordinate (iz = 0: nothing there)
    tol = np.float32(0.3 / geom.camera.fx)           # px: robust to mm-level depth noise (sensor-fit's twins)
    if baseline_m > 0:                  # emitter at +x: occluders lie to the right (larger u)
        rq = q[:, ::-1]
        m = np.minimum.accumulate(rq, axis=1)[:, ::-1]
        beyond = np.empty_like(q)
        beyond[:, :-1] = m[:, 1:]
        beyond[:, -1] = np.inf
        return beyond < q - tol
    m = np.maximum.accumulate(q, axis=1)
    before = np.empty_like(q)
    before[:, 1:] = m[:, :-1]
    before[:, 0] = -np.inf
    return before > q + tol


def _gauss_kernel(sigma_px: float):
    k = int(np.ceil(3 * sigma_px)) * 2 + 1
    g = cv2.getGaussianKernel(k, sigma_px).astype(np.float32)
    return k, g, np.float32(1.0 / float(np.sum(g * g)))     # 2-D kernel energy = (sum g^2)^2 -> unit variance


def correlated(noise: np.ndarray, sigma_px: float) -> np.ndarray:
    """Unit-variance Gaussian field with a Gaussian autocorrelation: white noise filtered by a
    Gaussian of ``sigma_px`` (correlation rho(l) = exp(-l^2 / (4 sigma^2))), rescaled to std 1."""
    if sigma_px <= 0:
        return noise
    k, g, norm = _gauss_kernel(sigma_px)
    out = cv2.sepFilter2D(noise, -1, g, g, borderType=cv2.BORDER_REFLECT)
    out *= norm
    return out


_K2H = np.array([[1.0, -2.0, 1.0]], np.float32)
_K2V = _K2H.T.copy()
_KDX = np.array([[-0.5, 0.0, 0.5]], np.float32)
_KDY = _KDX.T.copy()


def simulate_tof(geom: DepthGeometry, Z: np.ndarray, normals: np.ndarray, refl: np.ndarray, p: ToFParams,
                 rng: np.random.Generator) -> ToFResult:
    """Clean depth-camera Z (m), normals, 850 nm reflectivity -> noisy quantised Z (m).

    The per-pixel passes run as compiled kernels (:mod:`synth.sensors._fused`) where numba is
    present and the noise exponent is the default 0.5 (or 1); :func:`simulate_tof_numpy` is the
    same model in numpy (the reference; the tests check that both give the same bytes)."""
    if _fused is not None and p.noise_exponent in (0.5, 1.0) and Z.ndim == 2 and Z.size * 3 <= _POOL_SIZE // 2:
        return _simulate_tof_fused(geom, Z, normals, refl, p, rng)
    return simulate_tof_numpy(geom, Z, normals, refl, p, rng)


def _mix_edge_pixels(e, Z, d, S, p: ToFParams, rng):
    """The sparse step at the flagged edge pixels ``e`` (flat indices, non-empty): each pixel's
    footprint mixes its own surface with its most different 8-neighbour's; ``S`` is updated in
    place. Returns the invalidated flat indices and the depth (a copy for phase_mix, else ``d``)."""
    H, W = Z.shape
    n_edge = len(e)
    r, c = np.divmod(e, W)
    zf = Z.ravel()
    z0 = zf[e]
    best = np.zeros(n_edge, np.float32)     # signed gap to the most different 8-neighbour
    for dr, dc in ((0, 1), (0, -1), (1, 0), (-1, 0), (1, 1), (-1, -1), (1, -1), (-1, 1)):
        rr = np.clip(r + dr, 0, H - 1)
        cc = np.clip(c + dc, 0, W - 1)
        zn = zf[rr * W + cc]
        gap = np.where(zn > 0, zn - z0, np.inf)      # nothing behind: infinitely far, no return
        take = np.abs(gap) > np.abs(best)
        best = np.where(take, gap, best)
    other_empty = ~np.isfinite(best)
    de = d.ravel()[e]
    Se = S.ravel()[e]
    ratio = np.where(other_empty, 1.0, (z0 + np.where(other_empty, 0, best)) / z0)
    d_other = de * ratio
    A_o = np.where(other_empty, 0.0, Se / (ratio * ratio))
    f = rng.uniform(0.5, 1.0, n_edge).astype(np.float32)      # footprint share of the pixel's own surface
    d_out = d
    if p.mixed_depth == "phase_mix":        # raw AMCW phasor mix: a flying pixel between the surfaces
        w = (1 - f) * A_o / (f * Se + (1 - f) * A_o + 1e-12)
        d_out = d.copy()
        d_out.ravel()[e] = de + w * (d_other - de)
    S.ravel()[e] = f * Se + (1 - f) * A_o
    gapm = np.where(other_empty, 0.0, np.abs(best))
    return _edge_drops(e, gapm, de, p, rng), d_out


def _edge_drops(e, gapm, de, p: ToFParams, rng):
    """The edge pixels ``e`` whose mix is invalidated: with probability 1 - exp(-(gap / g(d))^power),
    g(d) = edge_gap_m (1 m / d)^edge_distance_exponent, for each one's gap to the other surface and
    its own distance (one uniform draw per pixel)."""
    dc_ = p.edge_gap_m * (1.0 / np.maximum(de, 1e-3)) ** p.edge_distance_exponent
    p_inv = 1.0 - np.exp(-(gapm / dc_) ** p.edge_gap_power)
    return e[rng.random(len(e)) < p_inv]


def _edges(Z, d, iz, S, present, p: ToFParams, rng):
    """Mixed pixels at depth discontinuities (1/Z is affine on planes: its 2nd difference flags
    edges): the edge mask, its count, the invalidated flat indices and (phase_mix) the new d."""
    H, W = Z.shape
    edge = np.empty((H, W), bool)           # the second differences (filter2D's bits) inside the kernel
    n_edge = _fused.tof_edge_mask(iz, np.float32(p.edge_rel_threshold), present, edge)
    e = np.flatnonzero(edge) if n_edge else np.zeros(0, np.intp)
    edge_invalid, d_out = _mix_edge_pixels_fused(e, Z, d, S, p, rng) if n_edge else (None, d)
    return edge, n_edge, edge_invalid, d_out


def _mix_edge_pixels_fused(e, Z, d, S, p: ToFParams, rng):
    """:func:`_mix_edge_pixels` with its per-pixel neighbour search and mix in one compiled pass
    (``_fused.tof_mix_edges``); the generator's draws (the footprint shares, then the drop
    uniforms) and the drop probability's exp / pow stay in numpy, in the same order: same bytes."""
    n_edge = len(e)
    f = rng.uniform(0.5, 1.0, n_edge).astype(np.float32)      # footprint share of the pixel's own surface
    phase_mix = p.mixed_depth == "phase_mix"
    d_out = d.copy() if phase_mix else d
    gapm = np.empty(n_edge, np.float32)
    de = np.empty(n_edge, np.float32)
    _fused.tof_mix_edges(e, Z, d, S, f, phase_mix, d_out, gapm, de)
    return _edge_drops(e, gapm, de, p, rng), d_out


def _concavity(nx, ny, present, edge, n_edge, p: ToFParams, fused: bool = False):
    """Multipath in concave corners: converging normals (negative divergence), box-filtered over
    the window and, for strong inter-reflection, over ``multipath_scale_ratio`` x the window:
    the two box filters and their scales; the measurement kernel takes the min and clips. ``fused``: the
    divergence and its mask from the compiled kernel (the same bits as the cv2 calls, which are the reference)."""
    have_edge = bool(edge is not None and n_edge)
    if fused and _fused is not None:        # the same bits (mask and divergence) in one compiled pass
        div = np.empty(nx.shape, np.float32)
        _fused.tof_divergence(nx, ny, present, edge if have_edge else present, have_edge, div)
    else:
        ok = cv2.erode(present.view(np.uint8), np.ones((3, 3), np.uint8))
        if have_edge:
            ok &= ~cv2.dilate(edge.view(np.uint8), np.ones((3, 3), np.uint8)) & 1
        div = cv2.filter2D(nx, -1, _KDX, borderType=cv2.BORDER_REPLICATE)
        div += cv2.filter2D(ny, -1, _KDY, borderType=cv2.BORDER_REPLICATE)
        div *= ok
    k = int(p.multipath_window)
    conc = cv2.boxFilter(div, -1, (k, k), normalize=True, borderType=cv2.BORDER_REPLICATE)
    big, K = conc, k
    if p.multipath_scale_ratio > 1:
        K = int(p.multipath_scale_ratio) * k
        big = cv2.boxFilter(div, -1, (K, K), normalize=True, borderType=cv2.BORDER_REPLICATE)
    return conc, np.float32(-k / np.sqrt(2.0)), big, np.float32(-K / np.sqrt(2.0)), p.multipath_scale_ratio > 1


def _threshold_table(geom: DepthGeometry, spread: float, sign: np.float32) -> np.ndarray:
    """exp(float32(v) x (float32(spread) x sign)) for every int16 pool value v (index v + 32768):
    the per-pixel log-normal threshold factor as numpy computes it (the same float32 product and
    np.exp on the same values: same bits), 65536 exps once per spread and sign instead of one per
    pixel and frame (cached in ``geom.cache``)."""
    key = ("thr_table", spread, float(sign))
    t = geom.cache.get(key)
    if t is None:
        t = np.arange(-32768, 32768, dtype=np.int16).astype(np.float32)
        t *= np.float32(spread) * sign
        np.exp(t, out=t)
        geom.cache[key] = t
    return t


def _contiguous(geom: DepthGeometry, name: str) -> np.ndarray:
    """``geom.<name>`` as a C-contiguous array (cached: a cropped geometry's planes are views)."""
    key = name + "_c"
    a = geom.cache.get(key)
    if a is None:
        a = geom.cache[key] = np.ascontiguousarray(getattr(geom, name))
    return a


def _simulate_tof_fused(geom: DepthGeometry, Z: np.ndarray, normals: np.ndarray, refl: np.ndarray, p: ToFParams,
                        rng: np.random.Generator) -> ToFResult:
    """:func:`simulate_tof_numpy` with its per-pixel passes in compiled kernels (signal, shadow
    scan, edge mask, the edge step's neighbour search, divergence with its mask, measurement with
    the threshold table); the box and noise filters (cv2) and the generator's draws are shared."""
    H, W = Z.shape
    Z = np.ascontiguousarray(Z, np.float32)
    ux, uy, uz, sgeom = _constants(geom, p)
    mask = _contiguous(geom, "mask")            # the kernels read C-contiguous arrays as 1-D views
    ray_norm = _contiguous(geom, "ray_norm")
    cos_ray = _contiguous(geom, "cos_ray")
    present = np.empty((H, W), bool)
    d = np.empty((H, W), np.float32)
    iz = np.empty((H, W), np.float32)
    S = np.empty((H, W), np.float32)
    nx = np.empty((H, W), np.float32)
    ny = np.empty((H, W), np.float32)
    _fused.tof_signal(Z, np.ascontiguousarray(normals, np.float32), np.ascontiguousarray(refl, np.float32), mask, ray_norm,
                      ux, uy, uz, sgeom, present, d, iz, S, nx, ny)
    shadow = None
    n_shadow = 0
    if p.shadow and p.emitter_baseline_m != 0:
        shadow = np.empty((H, W), bool)
        x = geom.cache.get("ray_x")
        if x is None or x.shape != Z.shape:
            x = geom.cache["ray_x"] = np.ascontiguousarray(geom.rays[..., 0])
        n_shadow = _fused.tof_shadow(x, iz, p.emitter_baseline_m, np.float32(0.3 / geom.camera.fx), present, S,
                                     shadow)
    elif p.shadow:
        shadow = np.zeros((H, W), bool)
    edge, n_edge, edge_invalid, d_out = (_edges(Z, d, iz, S, present, p, rng) if p.edge_filter
                                         else (None, 0, None, d))
    have_wiggle = bool(p.wiggle_mm)
    if have_wiggle:
        sinw = np.multiply(d, np.float32(2 * np.pi / p.wiggle_period_m), out=np.empty((H, W), np.float32))
        np.sin(sinw, out=sinw)
    else:
        sinw = d
    have_mp = bool(p.multipath and p.multipath_window > 1)
    conc, conc_k, big, big_k, have_big = (_concavity(nx, ny, present, edge, n_edge, p, fused=True) if have_mp
                                          else (d, np.float32(1), d, np.float32(1), False))
    n = H * W
    pool, off, sign = pool_draw(rng, 3 * n)
    have_corr = bool(p.temporal_noise and p.noise_correlation_px > 0)
    if have_corr:
        k, g, norm = _gauss_kernel(p.noise_correlation_px)
        # on the pool's integers (exact in float32): the sign's 1/4096 is applied with it in tof_measure.
        # From 7 taps cv2 filters the int16 values with the float32 values' bits (no converted copy);
        # its 3- and 5-tap float32 kernels round differently, so they get the float32 copy.
        src = pool[off:off + n].reshape(H, W)
        cn = cv2.sepFilter2D(src if k > 5 else src.astype(np.float32), cv2.CV_32F, g, g,
                             borderType=cv2.BORDER_REFLECT)
    else:
        cn, norm = d, np.float32(1.0)
    have_thr = p.validity_spread > 0     # the per-pixel threshold, log-normal about its median
    thr = _threshold_table(geom, p.validity_spread if have_thr else 0.0, sign)
    out = np.empty((H, W), np.float32)
    amp = np.empty((H, W), np.float32)
    counts = np.zeros(5, np.int64)
    f32 = np.float32
    _fused.tof_measure(S, d, np.ascontiguousarray(d_out, np.float32), cos_ray, present,
                       shadow if shadow is not None else present, shadow is not None, f32(p.bias_mm),
                       f32(p.wiggle_mm), sinw, have_wiggle, f32(p.multipath_bias_mm), conc, conc_k, big, big_k, have_big, have_mp,
                       f32(p.multipath_invalid), cn, f32(norm), have_corr, pool, off, sign, n, f32(p.ambient),
                       f32(p.amplitude_noise), bool(p.temporal_noise), p.noise_exponent == 0.5, f32(p.k_ref),
                       f32(p.k_mm), thr, have_thr, f32(p.validity_threshold), f32(p.saturation),
                       f32(p.min_range_m - 1e-4), f32(p.max_range_m or 0.0), bool(p.max_range_m), out, amp, counts)
    if edge_invalid is not None:
        out.ravel()[edge_invalid] = 0
    reasons = {"outside_mask_or_empty": int(n - counts[0]), "low_signal": int(counts[1]),
               "saturated": int(counts[2]), "shadow": int(n_shadow), "range": int(counts[3]),
               "mixed_pixel": int(len(edge_invalid)) if edge_invalid is not None else 0, "edge_pixels": int(n_edge),
               "multipath": int(counts[4])}
    return ToFResult(out, reasons, amp)


def simulate_tof_numpy(geom: DepthGeometry, Z: np.ndarray, normals: np.ndarray, refl: np.ndarray, p: ToFParams,
                       rng: np.random.Generator) -> ToFResult:
    """The time-of-flight model in numpy (the reference formulation of :func:`simulate_tof`)."""
    H, W = Z.shape
    Z = np.ascontiguousarray(Z, np.float32)
    present = (Z > 0) & geom.mask
    ux, uy, uz, sgeom = _constants(geom, p)
    d = Z * geom.ray_norm                                   # radial distance
    nx, ny, nz = cv2.split(np.ascontiguousarray(normals, np.float32))
    cosi = nx * ux
    cosi += ny * uy
    cosi += nz * uz
    np.abs(cosi, out=cosi)
    iz = 1.0 / np.maximum(Z, np.float32(1e-6))
    iz *= present                                            # 1/Z, 0 where nothing
    S = refl * cosi                                          # reflectivity x cos(incidence) / d^2 x G x vignetting
    S *= iz
    S *= iz
    S *= sgeom
    shadow = illuminator_shadow(geom, iz, p.emitter_baseline_m) & present if p.shadow else None
    if shadow is not None:
        S[shadow] = 0.0                                     # no illumination: ambient only

    # --- mixed pixels at depth discontinuities (1/Z is affine on planes: its 2nd difference flags edges)
    edge_invalid = None
    d_out = d
    n_edge = 0
    edge = None
    if p.edge_filter:
        h2 = np.abs(cv2.filter2D(iz, -1, _K2H, borderType=cv2.BORDER_REPLICATE))
        v2 = np.abs(cv2.filter2D(iz, -1, _K2V, borderType=cv2.BORDER_REPLICATE))
        edge = (np.maximum(h2, v2) > np.float32(p.edge_rel_threshold) * iz) & present
        e = np.flatnonzero(edge)
        n_edge = len(e)
        if n_edge:
            edge_invalid, d_out = _mix_edge_pixels(e, Z, d, S, p, rng)

    # --- systematic error: offset + AMCW "wiggling" + multipath in concave corners
    bias = np.float32(p.bias_mm)
    if p.wiggle_mm:
        bias = bias + np.float32(p.wiggle_mm) * np.sin(np.float32(2 * np.pi / p.wiggle_period_m) * d)
    mp_invalid = None
    if p.multipath and p.multipath_window > 1:
        # concave corners (_concavity); strong inter-reflection needs two large faces: the same
        # concavity must hold over 3x the window. A small bump (concave rim around a convex top)
        # cancels out at the larger scale.
        conc, conc_k, big, big_k, have_big = _concavity(nx, ny, present, edge, n_edge, p)
        conc *= conc_k
        if have_big:
            big *= big_k
            np.minimum(conc, big, out=conc)
        np.clip(conc, 0.0, 1.0, out=conc)
        bias = bias + np.float32(p.multipath_bias_mm) * conc
        mp_invalid = conc > p.multipath_invalid

    # --- temporal noise and the measured amplitude
    noise = normals_from(rng, (3, H, W))
    SB = np.sqrt(S + np.float32(p.ambient))
    Sm = S + (np.float32(p.amplitude_noise) * SB) * noise[1]
    if p.temporal_noise:
        rel = SB / np.maximum(S, 1e-6)
        if p.noise_exponent == 0.5:         # the default: a square root is several times cheaper than pow
            rel = np.sqrt(rel * np.float32(p.k_ref), out=rel)
        elif p.noise_exponent != 1.0:
            rel = np.float32(p.k_ref) * (rel * np.float32(1.0 / p.k_ref)) ** np.float32(p.noise_exponent)
        sigma_mm = np.float32(p.k_mm) * rel
        err = bias + sigma_mm * correlated(np.ascontiguousarray(noise[0]), p.noise_correlation_px)
    else:
        err = bias + np.zeros_like(d)
    Zn = (d_out + err * np.float32(1e-3)) * geom.cos_ray

    # soft validity: a per-pixel threshold, log-normal about its median
    if p.validity_spread > 0:
        thr = np.exp(np.float32(p.validity_spread) * noise[2])
        thr *= np.float32(p.validity_threshold)
    else:
        thr = np.float32(p.validity_threshold)
    low = Sm < thr
    sat = Sm > p.saturation
    bad = ~present | low | sat
    rng_bad = d < p.min_range_m - 1e-4
    if p.max_range_m:
        rng_bad |= d > p.max_range_m
    bad |= rng_bad
    if mp_invalid is not None:
        bad |= mp_invalid
    out = np.rint(Zn * np.float32(1000.0))
    np.clip(out, 0, 65535, out=out)
    out *= np.float32(1e-3)
    out[bad] = 0
    if edge_invalid is not None:
        out.ravel()[edge_invalid] = 0
    reasons = {"outside_mask_or_empty": int(H * W - np.count_nonzero(present)),
               "low_signal": int(np.count_nonzero(low & present & ~shadow)) if shadow is not None else
               int(np.count_nonzero(low & present)), "saturated": int(np.count_nonzero(sat & present)),
               "shadow": int(np.count_nonzero(shadow)) if shadow is not None else 0,
               "range": int(np.count_nonzero(rng_bad & present)),
               "mixed_pixel": int(len(edge_invalid)) if edge_invalid is not None else 0, "edge_pixels": int(n_edge),
               "multipath": int(np.count_nonzero(mp_invalid & present)) if mp_invalid is not None else 0}
    return ToFResult(out, reasons, Sm)


def _constants(geom: DepthGeometry, p: ToFParams):
    """Per-pixel constants: contiguous unit-ray components and gain x cos^2(ray) x vignetting
    (1 / d^2 = cos^2(ray) / Z^2)."""
    key = ("tof", p.gain, p.vignetting)
    c = geom.cache.get(key)
    if c is None:
        ux, uy, uz = (np.ascontiguousarray(geom.unit[..., i]) for i in range(3))
        sgeom = (np.float32(p.gain) * geom.cos_ray * geom.cos_ray * vignette(geom, p.vignetting)).astype(np.float32)
        c = geom.cache[key] = (ux, uy, uz, sgeom)
    return c


def vignette(geom: DepthGeometry, power: float) -> np.ndarray:
    key = ("vignette", power)
    v = geom.cache.get(key)
    if v is None:
        v = (geom.cos_ray ** power).astype(np.float32) if power else np.ones_like(geom.cos_ray)
        geom.cache[key] = v
    return v
