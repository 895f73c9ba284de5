"""`synth sensor-fit`: fit a ToF sensor model's parameters to real frames of static scenes.

Captures: a folder of scenes (the folder itself when it holds depth images, else each
sub-folder). A scene folder holds depth-camera images ``*depth*.png`` (uint16 mm, 0 = invalid)
and IR images ``*ir*.png`` (uint16), paired in sorted order, optional colour images (8-bit,
a ``color`` / ``colour`` / ``rgb`` token; paired in sorted order when there are as many, else by
name), and the device calibration JSON (Azure Kinect SDK / pyk4a export; ``--calibration`` or a
``*.json`` with ``CalibrationInformation`` in the scene folder or above it). Several depth frames of
one scene give the temporal noise; a single frame gives spatial residuals about a smoothed surface.

The twin of each scene is built from the real data: Z = the per-pixel median of the real
depth (from a single frame: its robust local planes), holes filled with the farther depth around
them, isolated near returns dropped, normals from that surface (the rim's from the nearest defined
one), and the returned signal from the IR image (``S = IR / K``). ``K`` (IR counts per model unit)
belongs to the depth mode: from the capture itself (its 50 %-validity IR = the mode's default
threshold, which then stays) or ``--ir-counts-per-unit``; never another mode's. Statistics of the
real frames (:func:`scene_stats`, the same function for the simulated ones):

- validity vs signal: maximum likelihood of a probit with a lapse rate on the valid share of
  non-edge pixels (holes across depth steps left out) against log IR -> ``validity_threshold``
  and ``validity_spread``;
- saturation: the edge between the brightest valid and the dimmest invalid bright returns ->
  ``saturation``; without any, the highest valid IR is a lower bound and the default stays;
- noise, from valid pixels away from holes and depth edges: per-pixel temporal std (several
  frames) or the residual about robust local planes (one frame, :func:`surface_residual`), divided
  by the model's shape ``(q / q_ref)^noise_exponent`` -> ``sigma_1m_mm``; the autocorrelation at
  1..3 px fitted by ``exp(-l^2 / 4 c^2)`` -> ``noise_correlation_px``; both calibrated through the
  scene's twin (:func:`_bias_corrected`).

Every parameter gets a verdict with its evidence (report.json ``parameters``: fitted with pixels
and standard error / not identifiable / kept at default, with the reason); only fitted values go
to params.yaml. The closure check (:func:`closure`) runs the fitted model on each twin and
compares each fitted statistic with the real one; ``synth sensor-fit`` exits 3 when one misses by
more than 25 %.

Edge band (``edge_gap_m``, ``edge_distance_exponent``) and shadow (``emitter_baseline_m``):
``fit_edges.py`` (maximum likelihood of the mixed-pixel drops against gap and distance; unlit row
holes against the predicted shadow), read off the real frames directly (no filled twin value
enters them). Reflectivity curve (``ir_floor``, ``ir_ceiling``, ``ir_gamma``: visible albedo ->
850 nm, applied by the renderers' IR pass through the depth camera's view): ``fit_ir.py``, from the
scenes with colour frames - colour registered to the depth camera with the calibration, IR
reflectivity from IR, distance and vignetting, visible albedo from the linearised colour under
one unknown uniform light (``--colour-gamma``; ``ir_ceiling`` only with the anchor
``--white-level``), a robust least-squares fit on albedo bins. A parameter the frames cannot
identify is kept at its default and named with the reason in report.json ``not_identifiable``
(the curve without colour frames: "no colour frames"). Report extras: the edge profile, the
invalid-pixel causes (real vs fitted vs default) and the reflectivity curve (real points, fitted
and default curve). ``IR_COUNTS_PER_UNIT`` is the scale synth's own renders write their IR with
(tests); real captures get theirs from the capture or ``--ir-counts-per-unit``.
"""

from __future__ import annotations

import json
import re
import sys
from pathlib import Path

import cv2
import numpy as np
import yaml

from synth.errors import SynthError
from synth.calibrate import fit_ir
from synth.sensors.azure_kinect import point_normals
from synth.sensors import create_sensor
from synth.sensors.calibration import load_calibration
from synth.calibrate.fit_edges import (causes, edge_profile, geometry_fit, nearest_fill, scene_edges,
                                      shadow_observation, unshadow)
from synth.sensors.tof import simulate_tof

IR_COUNTS_PER_UNIT = 207.0
SMOOTH_PX = 6.0       # the single-frame noise: Gaussian window of the local planes (px)
HOLE_MARGIN_PX = 6.0  # ... and the least distance of a pixel read to an invalid pixel (px)
MIN_NOISE_PX = 200    # fewest pixels a noise estimate is reported from
FITTED = ("noise_exponent", "sigma_1m_mm", "noise_correlation_px", "validity_threshold", "validity_spread", "saturation")
GEOMETRY = ("edge_gap_m", "edge_distance_exponent", "emitter_baseline_m")


# --- reading ---------------------------------------------------------------------------------------
def _find_calibration(folder: Path, stop: Path) -> Path | None:
    for d in [folder, *folder.parents]:
        for f in sorted(d.glob("*.json")):
            try:
                if "CalibrationInformation" in f.read_text(encoding="utf-8-sig")[:20000]:
                    return f
            except OSError:
                continue
        if d == stop.parent or d == d.parent:
            break
    return None


def _read16(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None or img.dtype != np.uint16 or img.ndim != 2:
        raise SynthError(f"{path}: expected a single-channel 16-bit PNG")
    return img


def _is_ir(p: Path) -> bool:
    return re.search(r"(^|[_\-.])ir", p.stem.lower()) is not None


def _frames(folder: Path) -> tuple[list[Path], list[Path]]:
    """Depth images (``*depth*.png`` that are not IR) and IR images (an ``ir`` token in the name)."""
    pngs = sorted(folder.glob("*.png"))
    irs = [p for p in pngs if _is_ir(p)]
    return [p for p in pngs if "depth" in p.name.lower() and not _is_ir(p)], irs


def _colours(folder: Path, depths: list[Path]) -> list[Path | None]:
    """The optional colour image of each depth image (a ``color`` / ``colour`` / ``rgb`` token, PNG or JPEG)."""
    cols = sorted(p for p in folder.iterdir() if p.suffix.lower() in (".png", ".jpg", ".jpeg")
                  and fit_ir.is_colour(p) and not _is_ir(p) and "depth" not in p.name.lower())
    return fit_ir.colour_for(depths, cols) if cols else [None] * len(depths)


def read_captures(root: str | Path, calibration: str | None = None) -> list[dict]:
    root = Path(root)
    if not root.is_dir():
        raise SynthError(f"{root}: captures folder not found")
    folders = [root] if _frames(root)[0] else sorted(d for d in root.iterdir() if d.is_dir())
    scenes = []
    for f in folders:
        depths, irs = _frames(f)
        if not depths:
            continue
        if len(irs) != len(depths):
            raise SynthError(f"{f}: {len(depths)} depth images but {len(irs)} IR images (*ir*.png)")
        cal = Path(calibration) if calibration else _find_calibration(f, root)
        if cal is None:
            raise SynthError(f"{f}: no calibration JSON (pass --calibration FILE)")
        D = [_read16(p) for p in depths]
        I = [_read16(p) for p in irs]
        C = [fit_ir.read_colour(p) if p is not None else None for p in _colours(f, depths)]
        if len({d.shape for d in D + I}) != 1:
            raise SynthError(f"{f}: depth and IR images differ in size")
        # frames of one scene only when they agree (averaged captures of different poses are scenes of their own)
        groups: list[list[int]] = []
        for i, d in enumerate(D):
            for g in groups:
                ref = D[g[0]]
                both = (d > 0) & (ref > 0)
                if both.mean() > 0.1 and np.median(np.abs(d[both].astype(float) - ref[both])) < 5:
                    g.append(i)
                    break
            else:
                groups.append([i])
        for g in groups:
            colour = [C[i] for i in g if C[i] is not None]
            if len({c.shape for c in colour}) > 1:
                raise SynthError(f"{f}: the colour images of {depths[g[0]].name}'s scene differ in size")
            scenes.append({"name": f"{f.name}:{depths[g[0]].stem}", "depth": np.stack([D[i] for i in g]),
                           "ir": np.stack([I[i] for i in g]).astype(np.float32), "calibration": str(cal),
                           "colour": colour})
    if not scenes:
        raise SynthError(f"{root}: no depth images (*depth*.png) found")
    return scenes


# --- statistics ------------------------------------------------------------------------------------
def _edge_zone(depth_med: np.ndarray, gap_mm: float = 50.0, r: int = 4) -> np.ndarray:
    """Pixels within r px of a depth discontinuity or of missing depth of a discontinuity."""
    d = depth_med.astype(np.float32)
    big = np.where(d > 0, d, 0).astype(np.float32)
    small = np.where(d > 0, d, 1e6).astype(np.float32)
    k = np.ones((2 * r + 1, 2 * r + 1), np.uint8)
    mx, mn = cv2.dilate(big, k), cv2.erode(small, k)
    return (mx - np.where(mn < 1e6, mn, mx)) > gap_mm


def _probit(ir: np.ndarray, valid: np.ndarray) -> tuple[float, float, dict, dict]:
    """Valid share against log IR: 50 % IR (counts), log-spread, the curve and the evidence.

    Maximum likelihood (binomial, scipy BFGS) of ``P(valid) = (1 - lapse) Phi((log IR - log t) / s)``
    on bins of 0.05 in log IR below saturation (the bins past the peak whose share falls under half
    the peak's are cut off); ``lapse`` takes up the invalid pixels that signal does not explain
    (edges, multipath, filters), so they do not widen the spread. Standard errors from the inverse
    Hessian. Not identifiable unless at least 3 bins of 20+ pixels lie in the rise (5-95 % of the
    plateau)."""
    from scipy.optimize import minimize
    from scipy.special import log_ndtr, ndtr
    keep = ir > 0
    li = np.log(ir[keep].astype(np.float64))
    v = valid[keep]
    ev = {"pixels": 0, "bins": 0}
    if len(li) < 100:
        ev["note"] = f"only {len(li)} pixels with IR"
        return float("nan"), float("nan"), {"log_ir": [], "valid": []}, ev
    lo, hi = np.quantile(li, [0.001, 0.999])
    edges = np.arange(lo, hi + 0.05, 0.05)
    idx = np.clip(np.searchsorted(edges, li, side="right") - 1, 0, max(len(edges) - 2, 0))
    n = np.bincount(idx, minlength=len(edges) - 1).astype(float)
    k = np.bincount(idx, weights=v.astype(float), minlength=len(edges) - 1)
    x = np.bincount(idx, weights=li, minlength=len(edges) - 1) / np.maximum(n, 1)
    ok = n >= 20
    x, n, k = x[ok], n[ok], k[ok]
    y = k / np.maximum(n, 1)
    curve = {"log_ir": x.round(4).tolist(), "valid": y.round(4).tolist()}
    if len(y) < 3:
        ev["note"] = "too few IR levels"
        return float("nan"), float("nan"), curve, ev
    top = float(np.max(y))
    peak = int(np.argmax(y))
    after = np.nonzero(y[peak:] < 0.5 * top)[0]
    end = peak + int(after[0]) if len(after) else len(y)          # saturation beyond
    x, n, k, yy = x[:end], n[:end], k[:end], y[:end]
    rise = (yy > 0.05 * top) & (yy < 0.95 * top)
    ev = {"pixels": int(n[rise].sum()), "bins": int(rise.sum())}
    if rise.sum() < 3 or top < 0.3:
        ev["note"] = (f"the valid share rises through 5-95 % of its plateau in {int(rise.sum())} IR bins of 0.05 "
                      f"(3 needed): the signal does not span the validity threshold")
        return float("nan"), float("nan"), curve, ev
    half = x[int(np.argmin(np.abs(yy - 0.5 * top)))]

    def nll(th):
        mu, ls, lg = th
        z = (x - mu) / np.exp(ls)
        lam = 1.0 / (1.0 + np.exp(-lg))
        lp = np.log1p(-lam) + log_ndtr(z)
        l1p = np.log(np.clip(1.0 - (1.0 - lam) * ndtr(z), 1e-300, None))
        return -float(np.sum(k * lp + (n - k) * l1p))

    th0 = [half, np.log(0.3), np.log(max(1.0 - top, 1e-4) / max(top, 1e-4))]
    res = minimize(nll, th0, method="BFGS")
    mu, ls, lg = res.x
    t, spread = float(np.exp(mu)), float(np.exp(ls))
    cov = np.asarray(res.hess_inv) if res.success or np.isfinite(res.fun) else np.full((3, 3), np.nan)
    ev["std_error"] = round(float(t * np.sqrt(max(cov[0, 0], 0.0))), 6) if np.isfinite(cov).all() else None
    ev["std_error_spread"] = round(float(spread * np.sqrt(max(cov[1, 1], 0.0))), 6) if np.isfinite(cov).all() else None
    ev["lapse"] = round(float(1.0 / (1.0 + np.exp(-lg))), 5)
    return t, spread, curve, ev


def _acf(res: np.ndarray, ok: np.ndarray, lag: int) -> float:
    a, b = res[..., :-lag], res[..., lag:]
    m = ok[..., :-lag] & ok[..., lag:]
    if m.sum() < 100:
        return float("nan")
    a, b = a[m], b[m]
    return float((a * b).mean() / np.sqrt((a * a).mean() * (b * b).mean()))


def local_plane_residual(z: np.ndarray, w: np.ndarray, sigma_px: float = SMOOTH_PX,
                         iterations: int = 2, clip: float = 4.0) -> tuple[np.ndarray, np.ndarray]:
    """Residual of each pixel about a robust local plane of its valid neighbours (mm).

    Masked, normalised filtering of order 1: per pixel, the weighted least-squares plane
    ``z = a + b dx + c dy`` over a Gaussian window (``sigma_px``) of the pixels with weight
    ``w`` (0 = invalid: holes and their zeros never enter), solved from the filtered moments
    (scipy.ndimage.gaussian_filter, zero outside the image). A plane reproduces a slanted
    surface exactly, also where the window is cut by a hole or the border. Then ``iterations``
    reweighted passes drop the pixels more than ``clip`` robust sigmas (1.4826 MAD) from their
    plane (the far surface across a depth step, flying pixels) from the fit. Returns the
    residual (NaN where no plane is defined) and the final inlier weight."""
    from scipy.ndimage import gaussian_filter
    H, W = z.shape
    y, x = np.mgrid[0:H, 0:W].astype(np.float64)
    x, y = (x - W / 2) / sigma_px, (y - H / 2) / sigma_px
    z = z.astype(np.float64)
    wk = w.astype(np.float64)
    res = np.full(z.shape, np.nan)
    for it in range(iterations + 1):
        f = lambda a: gaussian_filter(a, sigma_px, mode="constant", truncate=3.0)
        m = {k: f(wk * v) for k, v in (("1", 1.0), ("x", x), ("y", y), ("xx", x * x), ("xy", x * y),
                                       ("yy", y * y), ("z", z), ("xz", x * z), ("yz", y * z))}
        # moments about each pixel (dx = x' - x): S_pq = sum w dx^p dy^q
        s00 = m["1"]
        s10, s01 = m["x"] - x * s00, m["y"] - y * s00
        s20 = m["xx"] - 2 * x * m["x"] + x * x * s00
        s02 = m["yy"] - 2 * y * m["y"] + y * y * s00
        s11 = m["xy"] - x * m["y"] - y * m["x"] + x * y * s00
        t0, t1, t2 = m["z"], m["xz"] - x * m["z"], m["yz"] - y * m["z"]
        A = np.stack([np.stack([s00, s10, s01], -1), np.stack([s10, s20, s11], -1),
                      np.stack([s01, s11, s02], -1)], -2)
        ok = s00 > 0.05 * s00.max() if s00.max() > 0 else np.zeros(z.shape, bool)
        det = np.linalg.det(A)
        ok &= np.abs(det) > 1e-9 * np.maximum(s00, 1e-12) ** 3
        a = np.full(z.shape, np.nan)
        sol = np.linalg.solve(A[ok], np.stack([t0, t1, t2], -1)[ok][..., None])[..., 0]
        a[ok] = sol[:, 0]
        res = np.where(w > 0, z - a, np.nan)
        if it == iterations:
            break
        r = res[(wk > 0) & np.isfinite(res)]
        if len(r) < 10:
            break
        scale = 1.4826 * np.median(np.abs(r - np.median(r)))
        wk = np.where((w > 0) & np.isfinite(res) & (np.abs(res) <= clip * max(scale, 0.5)), 1.0, 0.0)
    return res, wk > 0


def surface_residual(z: np.ndarray, valid: np.ndarray, sigma_px: float = SMOOTH_PX,
                     jump_mm: float = 20.0, jump_rel: float = 0.02, min_px: int = 200):
    """:func:`local_plane_residual` per smooth surface: the valid pixels are cut at depth jumps
    (4-neighbours differing by more than ``max(jump_mm, jump_rel z)``; both sides dropped) into
    connected surfaces (cv2.connectedComponents), and each surface of at least ``min_px`` pixels
    gets its own planes, so no window mixes two surfaces across a step or a hole."""
    z = z.astype(np.float64)
    thr = np.maximum(jump_mm, jump_rel * z)
    jump = np.zeros(z.shape, bool)
    for ax in (0, 1):
        d = np.abs(np.diff(z, axis=ax))
        both = (np.take(valid, range(1, z.shape[ax]), axis=ax) & np.take(valid, range(0, z.shape[ax] - 1), axis=ax))
        j = both & (d > np.take(thr, range(1, z.shape[ax]), axis=ax))
        if ax == 0:
            jump[1:] |= j
            jump[:-1] |= j
        else:
            jump[:, 1:] |= j
            jump[:, :-1] |= j
    keep = valid & ~jump
    n, lab, st, _ = cv2.connectedComponentsWithStats(keep.astype(np.uint8), connectivity=4)
    res = np.full(z.shape, np.nan)
    inl = np.zeros(z.shape, bool)
    for k in range(1, n):
        x0, y0, w, h, area = st[k]
        if area < min_px:
            continue
        sl = (slice(y0, y0 + h), slice(x0, x0 + w))
        m = lab[sl] == k
        r, i = local_plane_residual(z[sl], m, sigma_px)
        res[sl][m] = r[m]
        inl[sl] |= i & m
    return res, inl


def hole_distance(valid: np.ndarray) -> np.ndarray:
    """Distance (px) of each pixel to the nearest invalid pixel (cv2.distanceTransform)."""
    return cv2.distanceTransform(valid.astype(np.uint8), cv2.DIST_L2, 5)


def _validity(depth: np.ndarray, ir: np.ndarray, sensor) -> tuple[float, float, dict, np.ndarray, dict]:
    """The validity curve of a scene's frames: 50 % IR (counts), log-spread, the curve, the pixels it
    was read on (illuminated, away from depth edges, IR > 0) and its evidence."""
    med = np.median(np.where(depth > 0, depth, np.nan), axis=0) if len(depth) > 1 else depth[0].astype(float)
    med = np.nan_to_num(med, nan=0.0)
    sel = sensor.geometry.mask & ~_edge_zone(med) & (ir.mean(axis=0) > 0)
    _, _, step_hole, _ = shadow_observation(sensor, depth, ir, 0.0)
    sel &= ~step_hole           # holes across a depth step: shadow or edge, not signal alone
    t_ir, spread, curve, ev = _probit(ir[:, sel].ravel(), (depth > 0)[:, sel].ravel())
    return t_ir, spread, curve, sel, ev


def scene_stats(depth: np.ndarray, ir: np.ndarray, sensor, counts: float) -> dict:
    """Statistics of a stack of depth frames (mm, 0 = invalid) and IR images of one static scene.

    Noise is read on valid pixels only, away from holes and depth edges: with several frames the
    per-pixel temporal std (pixels valid in every frame); with one frame the residual about a
    robust local plane of the valid neighbours (:func:`local_plane_residual`), its scale from the
    median absolute residual. Real and simulated frames go through this same function. Each
    statistic's evidence (pixels, standard error) is under ``evidence``."""
    p = sensor.params
    med = np.median(np.where(depth > 0, depth, np.nan), axis=0) if len(depth) > 1 else depth[0].astype(float)
    med = np.nan_to_num(med, nan=0.0)
    ir_m = ir.mean(axis=0)
    mask = sensor.geometry.mask
    edge = _edge_zone(med)
    valid = (depth > 0).mean(axis=0) > 0.5
    frames_valid = depth > 0                        # per frame: each frame draws its own thresholds
    t_ir, spread, curve, sel, ev_v = _validity(depth, ir, sensor)
    out = {"frames": int(len(depth)), "valid_fraction": round(float(valid[mask].mean()), 5),
           "validity_curve": curve, "threshold_ir": round(t_ir, 3), "validity_threshold": round(t_ir / counts, 5),
           "validity_spread": round(spread, 5)}
    evidence = {"validity_threshold": {k: v for k, v in ev_v.items() if k != "std_error_spread"}}
    evidence["validity_spread"] = {"pixels": ev_v["pixels"], "bins": ev_v["bins"],
                                   "std_error": ev_v.get("std_error_spread"), "note": ev_v.get("note")}
    bright = (ir > 20 * t_ir) & sel if np.isfinite(t_ir) else np.zeros(ir.shape, bool)
    bad_b, ok_b = bright & ~frames_valid, bright & frames_valid
    if bad_b.sum() >= 20 and ok_b.sum() >= 20:
        lo_bad = float(np.percentile(ir[bad_b], 0.5))       # the edge between the brightest valid and
        near = ok_b & (ir < lo_bad * 1.5)
        hi_ok = float(np.percentile(ir[near], 99.5)) if near.any() else lo_bad   # the dimmest saturated returns
        out["saturation"] = round(0.5 * (lo_bad + hi_ok) / counts, 3)
        evidence["saturation"] = {"pixels": int(bad_b.sum()), "std_error": round(abs(lo_bad - hi_ok) / 2 / counts, 4)}
    else:
        out["saturation_lower_bound"] = round(float(ir_m[sel & valid].max()) / counts, 3) if (sel & valid).any() else None
        evidence["saturation"] = {"pixels": int(bad_b.sum()), "std_error": None,
                                  "note": f"{int(bad_b.sum())} bright invalid pixels (20 needed)"}
    # noise: valid pixels only, away from holes and depth edges
    S = ir_m / counts
    all_valid = (depth > 0).all(axis=0)
    thr = out["validity_threshold"] if np.isfinite(out["validity_threshold"]) else sensor.tof.validity_threshold
    strong = sel & (S > 4 * max(thr, 1e-6)) & all_valid
    strong &= hole_distance(all_valid & mask) > HOLE_MARGIN_PX
    if out.get("saturation"):
        strong &= S < 0.8 * out["saturation"]
    q = np.sqrt(S + p.ambient_ir) / np.maximum(S, 1e-6)
    shape = (q / p.k_ref) ** p.noise_exponent
    if len(depth) > 1:
        res = depth.astype(np.float32) - depth.astype(np.float32).mean(axis=0)
        var = res.var(axis=0, ddof=1)
        var_n = np.maximum(var - 1.0 / 12.0, 1e-6)              # quantisation to mm
        std_px = np.sqrt(var_n)
        ok = np.broadcast_to(strong, res.shape)
        q_ratio = np.mean(var_n[strong]) / np.mean(var[strong]) if strong.any() else 1.0
        n = int(strong.sum())
        if n:
            out["noise_std_mm"] = round(float(np.sqrt(np.mean(std_px[strong] ** 2))), 4)
        if n >= MIN_NOISE_PX:
            out["sigma_1m_mm"] = round(float(np.sqrt(np.mean((std_px[strong] / shape[strong]) ** 2))), 4)
        dof = n * (len(depth) - 1)
        se_rel = 1.0 / np.sqrt(2 * max(dof, 1))
        out["noise_method"] = "temporal"
    else:
        r, inl = surface_residual(med, (med > 0) & mask & ~edge)
        strong &= inl & np.isfinite(r)
        res = np.nan_to_num(r)[None].astype(np.float32)
        ok = strong[None]
        n = int(strong.sum())
        q_ratio = 1.0
        std_px = np.abs(np.nan_to_num(r))
        if n:
            s_mm = 1.4826 * float(np.median(np.abs(r[strong])))
            out["noise_std_mm"] = round(float(np.sqrt(max(s_mm ** 2 - 1.0 / 12.0, 1e-6))), 4)
        if n >= MIN_NOISE_PX:
            rs = r[strong] / shape[strong]
            s1 = 1.4826 * float(np.median(np.abs(rs)))
            quant = float(np.mean(1.0 / 12.0 / shape[strong] ** 2))
            out["sigma_1m_mm"] = round(float(np.sqrt(max(s1 ** 2 - quant, 1e-6))), 4)
        se_rel = 1.166 / np.sqrt(2 * max(n, 1))           # the MAD's efficiency (37 %)
        out["noise_method"] = "spatial (robust local planes)"
    _noise_exponent(out, evidence, np.log(q[strong]), (var_n[strong] if len(depth) > 1 else None),
                    (None if len(depth) > 1 else np.abs(r[strong])))
    rho = {lag: _acf(res, ok, lag) / q_ratio for lag in (1, 2, 3)}
    out["autocorrelation"] = {str(k): round(v, 4) for k, v in rho.items()}
    lags = np.array([k for k, v in rho.items() if 0.02 < v < 0.98])
    if len(lags):
        vals = np.array([rho[k] for k in lags])
        inv = np.sum(lags ** 2 * -np.log(vals)) / np.sum(lags ** 4)     # -ln rho = l^2 / (4 c^2)
        out["noise_correlation_px"] = round(float(np.sqrt(1.0 / (4 * inv))), 4)
    elif rho[1] <= 0.02:
        out["noise_correlation_px"] = 0.0
    # correlated noise: neighbouring pixels are not independent draws (area of the correlation)
    c = out.get("noise_correlation_px") or 0.0
    n_eff = n / max(1.0, 4 * np.pi * c * c)
    se = 1.166 / np.sqrt(2 * max(n_eff, 1)) if out["noise_method"] != "temporal" else se_rel * np.sqrt(n / max(n_eff, 1))
    evidence["sigma_1m_mm"] = {"pixels": n, "independent_pixels": int(n_eff), "method": out["noise_method"],
                               "std_error": round(float(se * out["sigma_1m_mm"]), 4) if out.get("sigma_1m_mm") else None}
    evidence["noise_correlation_px"] = {"pixels": n, "lags_used": [int(k) for k in lags],
                                        "std_error": round(float(c / np.sqrt(max(n_eff, 1)) * 3), 4) if c else None}
    out["evidence"] = evidence
    out["noise_vs_distance"] = _binned(med[strong] / 1000.0, std_px[strong])
    return out


def _noise_exponent(out: dict, evidence: dict, lq: np.ndarray, var: np.ndarray | None, absr: np.ndarray | None,
                    bins: int = 12, min_std_mm: float = 0.6) -> None:
    """Noise against signal: the slope of log std over log q (q = sqrt(S + B) / S) -> the model's
    ``noise_exponent`` (sigma ~ q^exponent). Per quantile bin of log q (>= 50 pixels) the std is the
    RMS of the temporal stds or 1.4826 x the median absolute residual (one frame), quantisation
    removed; bins under ``min_std_mm`` (quantisation-dominated) are left out; weighted least squares
    (np.polyfit, weights sqrt(n)). Identifiable when 4 bins span at least 2x in q."""
    n_px = int(len(lq))
    ev = {"pixels": n_px, "std_error": None}
    evidence["noise_exponent"] = ev
    if n_px < 4 * 50:
        ev["note"] = f"{n_px} noise pixels (200 needed)"
        return
    edges = np.quantile(lq, np.linspace(0, 1, bins + 1))
    x, y, w = [], [], []
    for a, b in zip(edges[:-1], edges[1:]):
        m = (lq >= a) & (lq <= b)
        if m.sum() < 50:
            continue
        s2 = float(np.mean(var[m])) if var is not None else (1.4826 * float(np.median(absr[m]))) ** 2 - 1.0 / 12.0
        if s2 <= min_std_mm ** 2:
            continue
        x.append(float(np.mean(lq[m])))
        y.append(0.5 * np.log(s2))
        w.append(np.sqrt(m.sum()))
    span = float(np.exp(max(x) - min(x))) if x else 1.0
    ev["q_span"] = round(span, 3)
    if not x:
        ev["note"] = (f"the noise is under {min_std_mm:g} mm in every signal bin (quantisation dominates): "
                      f"noise_exponent not identifiable")
        return
    if len(x) < 4 or span < 2.0:
        ev["note"] = (f"the signal spans {span:.2f}x in q over {len(x)} usable bins (4 bins over 2x needed): "
                      f"noise_exponent not identifiable")
        return
    (e, _), cov = np.polyfit(x, y, 1, w=w, cov=True)
    out["noise_exponent"] = round(float(e), 5)
    ev["std_error"] = round(float(np.sqrt(max(cov[0, 0], 0.0))), 5)
    ev["bins"] = len(x)


def _binned(d, s, n=8):
    if len(d) < 20:
        return {"distance_m": [], "std_mm": []}
    e = np.quantile(d, np.linspace(0, 1, n + 1))
    x, y = [], []
    for a, b in zip(e[:-1], e[1:]):
        m = (d >= a) & (d <= b)
        if m.sum() >= 10:
            x.append(round(float(d[m].mean()), 4))
            y.append(round(float(np.sqrt(np.mean(s[m] ** 2))), 4))
    return {"distance_m": x, "std_mm": y}


# --- the twin ----------------------------------------------------------------------------------------
def twin(sensor, depth: np.ndarray, ir: np.ndarray, counts: float):
    """Clean Z (m), normals and reflectivity of the scene from the real frames (unlit pixels: the
    background's depth and the signal of the lit surface beyond them, fit_edges.unshadow). From a
    single frame the surface is its robust local planes (:func:`surface_residual`), not the noisy
    depth itself, so the model's noise is not added to the real noise."""
    g = sensor.geometry
    Z = nearest_fill(sensor, depth, every_frame=True)       # median real depth, holes filled (fit_edges.py)
    if len(depth) == 1:
        d = depth[0].astype(np.float64)
        r, _ = surface_residual(d, (d > 0) & g.mask & ~_edge_zone(d))
        Z = np.where(np.isfinite(r), (d - np.nan_to_num(r)) / 1000.0, Z).astype(np.float32)
    Z = _far_fill(sensor, _despeckle(sensor, Z), (depth > 0).all(axis=0))
    S = ir.mean(axis=0) / counts
    Z, S = unshadow(sensor, depth, ir, Z, S, sensor.tof.validity_threshold * counts, counts)
    n = _nearest_good(point_normals(g.rays * Z[..., None]), Z > 0)
    n[Z <= 0] = 0
    n[~np.isfinite(n)] = 0
    return Z, n.astype(np.float32), fit_ir.reflectivity_from_signal(sensor, Z, n, S)


def _far_fill(sensor, Z: np.ndarray, have: np.ndarray) -> np.ndarray:
    """Holes (no valid depth in some frame) filled with the farthest depth of the valid pixels
    around them (repeated 3x3 grey dilation, cv2.dilate, grows the valid rims inwards), so a
    filled hole is never nearer than the valid surface beside it: it casts no emitter shadow and
    makes no edge on the real returns (a nearest-pixel fill of a large hole would: streaks of
    shadow and edge drops across valid surfaces)."""
    mask = sensor.geometry.mask
    have = have & (Z > 0) & mask
    if have.all() or not have.any():
        return Z
    Zf = np.where(have, Z, 0).astype(np.float32)
    todo = mask & ~have
    k = np.ones((3, 3), np.uint8)
    for _ in range(max(Z.shape)):
        grown = cv2.dilate(Zf, k)
        new = todo & (Zf == 0) & (grown > 0)
        if not new.any():
            break
        Zf[new] = grown[new]
    return np.where(have, Z, np.where(Zf > 0, Zf, Z)).astype(np.float32)


def _despeckle(sensor, Z: np.ndarray, size: int = 5, ratio: float = 0.85) -> np.ndarray:
    """Isolated near returns (real flying or stray pixels far in front of their 5x5 median, scipy's
    median filter) are dropped and filled from their neighbours: in the twin they would be
    occluders, each casting an emitter shadow and an edge band that the real frame does not have."""
    from scipy.ndimage import median_filter
    med = median_filter(Z, size=size, mode="nearest")
    speck = (Z > 0) & (Z < ratio * med)
    if not speck.any():
        return Z
    have = (Z > 0) & ~speck
    _, lab = cv2.distanceTransformWithLabels((~have).astype(np.uint8), cv2.DIST_L2, 5, labelType=cv2.DIST_LABEL_PIXEL)
    idx = np.zeros(lab.max() + 1, np.int64)
    ys, xs = np.nonzero(have)
    idx[lab[ys, xs]] = ys * Z.shape[1] + xs
    filled = Z.ravel()[idx[lab]].reshape(Z.shape)
    return np.where(speck, filled, Z).astype(np.float32)


def _nearest_good(n: np.ndarray, have: np.ndarray) -> np.ndarray:
    """Normals where central differences are defined (the pixel and its 4 neighbours have depth,
    not on the image border); the others (border rows and columns, the illumination mask's rim,
    beside holes) take the nearest defined normal, so the twin's rim returns its real signal."""
    good = have.copy()
    good[0, :] = good[-1, :] = good[:, 0] = good[:, -1] = False
    good[1:-1, 1:-1] &= have[:-2, 1:-1] & have[2:, 1:-1] & have[1:-1, :-2] & have[1:-1, 2:]
    good &= np.isfinite(n).all(-1)
    if not good.any() or good.all():
        return n
    _, lab = cv2.distanceTransformWithLabels((~good).astype(np.uint8), cv2.DIST_L2, 5, labelType=cv2.DIST_LABEL_PIXEL)
    idx = np.zeros(lab.max() + 1, np.int64)
    ys, xs = np.nonzero(good)
    idx[lab[ys, xs]] = ys * n.shape[1] + xs
    return n.reshape(-1, 3)[idx[lab]].reshape(n.shape)


def model_frames(sensor, Z, N, refl, frames: int, seed: int, counts: float):
    """The model applied to a twin: depth (mm) and IR stacks like a capture."""
    D, I = [], []
    for i in range(frames):
        t = simulate_tof(sensor.geometry, Z, N, refl, sensor.tof, np.random.default_rng([seed, i]))
        D.append(np.rint(t.depth_m * 1000).astype(np.uint16))
        I.append(np.clip(np.where(Z > 0, t.amplitude, 0) * counts, 0, 65535).astype(np.float32))
    return np.stack(D), np.stack(I)


# --- verdicts and closure ------------------------------------------------------------------------------
CLOSURE_TOLERANCE = 0.25
# the statistic each fitted parameter is checked by in the closure (valid_fraction always)
CLOSES = {"noise_exponent": "noise_exponent", "sigma_1m_mm": "noise_std_mm",
          "noise_correlation_px": "noise_correlation_px",
          "validity_threshold": "threshold_ir", "validity_spread": "validity_spread", "saturation": "saturation"}


def ir_scale(scenes, sensor, counts: float | None) -> dict:
    """IR counts per model signal unit for this capture's depth mode. Given (``--ir-counts-per-unit``),
    it is used as is; else it comes from the capture itself: the frames' 50 %-validity IR equals the
    mode's default threshold (which then is not fitted). Never borrowed from another mode."""
    if counts is not None:
        return {"value": float(counts), "source": "--ir-counts-per-unit", "threshold_fitted": True}
    t = []
    for sc in scenes:
        t_ir, _, _, _, ev = _validity(sc["depth"], sc["ir"], sensor)
        if np.isfinite(t_ir):
            t.append((t_ir, ev["pixels"]))
    if not t:
        raise SynthError("sensor-fit: no scene's frames cross the validity threshold (no IR level at which about "
                         "half the pixels are valid), so the IR scale of this depth mode is unknown: pass "
                         "--ir-counts-per-unit")
    t_ir = float(np.average([v for v, _ in t], weights=[w for _, w in t]))
    v = t_ir / sensor.tof.validity_threshold
    return {"value": round(v, 4), "threshold_fitted": False,
            "source": f"this capture's 50 %-validity IR ({t_ir:.1f} counts) = the {sensor.name} default "
                      f"validity_threshold {sensor.tof.validity_threshold:g}"}


def verdicts(real: list[dict], fitted: dict, base, geo: dict, curve: dict, scale: dict) -> dict:
    """Per parameter: verdict (fitted / not identifiable / kept at default), value, default and the
    evidence (pixels, standard error, scenes) or the reason."""
    out = {}
    bp = base.params
    for key in FITTED:
        ev = [r["evidence"].get(key, {}) for r in real]
        px = int(sum(e.get("pixels") or 0 for e in ev))
        ses = [e.get("std_error") for e in ev if e.get("std_error") is not None]
        se = float(np.sqrt(1.0 / np.sum([1.0 / max(x, 1e-12) ** 2 for x in ses]))) if ses else None
        entry = {"default": getattr(bp, key), "pixels": px, "std_error": None if se is None else round(se, 5),
                 "scenes": sum(1 for r in real if r.get(key) is not None and np.isfinite(r.get(key)))}
        if key in fitted:
            entry |= {"verdict": "fitted", "value": round(fitted[key], 5)}
        else:
            notes = [e.get("note") for e in ev if e.get("note")]
            if key == "validity_threshold" and not scale["threshold_fitted"]:
                entry |= {"verdict": "kept at default",
                          "reason": "it sets the IR scale of this depth mode (ir_counts_per_unit from the capture's "
                                    "50 %-validity IR); pass --ir-counts-per-unit to fit it"}
            elif key == "saturation":
                lb = [r.get("saturation_lower_bound") for r in real if r.get("saturation_lower_bound")]
                entry |= {"verdict": "kept at default",
                          "reason": "no saturated pixels" + (f" (brightest valid return {max(lb):g}: a lower bound)"
                                                             if lb else "")}
            else:
                entry |= {"verdict": "not identifiable", "reason": notes[0] if notes else "no scene gives it"}
        out[key] = entry
    for key in GEOMETRY:
        entry = {"default": getattr(bp, key)}
        if key in fitted:
            entry |= {"verdict": "fitted", "value": round(fitted[key], 6)}
            if key == "emitter_baseline_m":
                sh = [x for x in geo.get("shadow", []) if "emitter_baseline_m" in x]
                entry |= {"pixels": int(sum(x["unlit_pixels"] for x in sh)),
                          "shadow_iou": [x["shadow_iou"] for x in sh],
                          "std_error": round(float(np.std([x["emitter_baseline_m"] for x in sh])), 6)
                          if len(sh) > 1 else None}
            else:
                entry |= {"pixels": geo.get("edge_pixels"), "std_error": None}
        else:
            entry |= {"verdict": "not identifiable", "reason": _why_not(geo, fitted)[key]}
        out[key] = entry
    for key in fit_ir.CURVE:
        entry = {"default": getattr(bp, key), "pixels": curve.get("pixels")}
        if key in curve["fitted"]:
            entry |= {"verdict": "fitted", "value": curve["fitted"][key]}
        else:
            entry |= {"verdict": "not identifiable", "reason": curve["not_identifiable"].get(key, "")}
        out[key] = entry
    return out


def closure(report: dict, fitted: dict, tol: float = CLOSURE_TOLERANCE) -> dict:
    """Real / fitted / default of the statistic each fitted parameter sets (CLOSES), per scene, and
    valid_fraction for information (it also holds edges, shadows and multipath, which no single
    fitted value sets); a fitted statistic closes when the fitted model's value lies within
    ``tol`` of the real one. ``passed``: every fitted statistic closes."""
    keys = [CLOSES[k] for k in FITTED if k in fitted] + ["valid_fraction"]
    rows, worst = [], None
    for sc in report["scenes"]:
        for k in keys:
            real, fit_, dflt = (sc[lab].get(k) for lab in ("real", "fitted", "default"))
            if real is None or fit_ is None or not np.isfinite(real) or not np.isfinite(fit_):
                continue
            err = abs(fit_ - real) / max(abs(real), 1e-9)
            gates = k != "valid_fraction"
            row = {"scene": sc["name"], "statistic": k, "real": real, "fitted": fit_, "default": dflt,
                   "relative_error": round(float(err), 4), "closes": bool(err <= tol), "gates": gates}
            rows.append(row)
            if gates and (worst is None or err > worst["relative_error"]):
                worst = row
    return {"tolerance": tol, "statistics": rows, "worst": worst,
            "passed": all(r["closes"] for r in rows if r["gates"])}


def _bias_corrected(scenes, real, params: dict, sensor_name: str, counts: float, seed: int) -> dict:
    """Noise statistics calibrated through each scene's twin: the estimators are biased in known
    ways (single frames: the local planes keep part of the correlated noise; lags 1-3 fit a
    correlation length of several px poorly), so the model with the estimated values is run on
    the twin with the capture's number of frames, estimated the same way, and the real estimate
    scaled by set / estimated (two rounds). Returns the corrected sigma_1m_mm /
    noise_correlation_px per scene index."""
    use = [i for i, r in enumerate(real) if r.get("sigma_1m_mm")]
    cur = {i: {k: real[i][k] for k in ("sigma_1m_mm", "noise_correlation_px") if real[i].get(k)} for i in use}
    for _ in range(2):
        for i in use:
            model = _make(sensor_name, dict(params) | cur[i])
            sc = scenes[i]
            Z, N, refl = twin(model, sc["depth"], sc["ir"], counts)
            D, I = model_frames(model, Z, N, refl, len(sc["depth"]), seed, counts)
            st = scene_stats(D, I, model, counts)
            cur[i] |= {k: real[i][k] * getattr(model.params, k) / st[k] for k in cur[i] if st.get(k)}
    return cur


# --- the command -------------------------------------------------------------------------------------
def fit(captures, sensor_name: str, out_dir, *, calibration: str | None = None, counts: float | None = None,
        plots: bool = True, seed: int = 0, colour_gamma: float = fit_ir.COLOUR_GAMMA,
        white_level: float | None = None) -> dict:
    scenes = read_captures(captures, calibration)
    out = Path(out_dir)
    base = create_sensor(sensor_name, calibration_file=scenes[0]["calibration"])
    if not hasattr(base, "tof"):
        raise SynthError(f"sensor-fit: {sensor_name!r} has no time-of-flight model to fit")
    shape = (base.depth_camera.height, base.depth_camera.width)
    for sc in scenes:
        if sc["depth"].shape[1:] != shape:
            raise SynthError(f"sensor-fit: {sc['name']}: images are {sc['depth'].shape[2]}x{sc['depth'].shape[1]}, "
                             f"{sensor_name} is {shape[1]}x{shape[0]} (choose the sensor of that depth mode)")
    scale = ir_scale(scenes, base, counts)
    counts = scale["value"]
    real = [scene_stats(sc["depth"], sc["ir"], base, counts) for sc in scenes]
    ex = [(r["noise_exponent"], r["frames"]) for r in real if r.get("noise_exponent") is not None]
    if ex:          # the signal dependence first: sigma_1m_mm is read through it
        e = float(np.average([v for v, _ in ex], weights=[f for _, f in ex]))
        shaped = create_sensor(sensor_name, calibration_file=scenes[0]["calibration"], noise_exponent=round(e, 5))
        real = [scene_stats(sc["depth"], sc["ir"], shaped, counts) for sc in scenes]   # (same exponent estimate)
    fitted = {}
    keys = FITTED if scale["threshold_fitted"] else tuple(k for k in FITTED if k != "validity_threshold")
    for key in keys:
        vals = [r.get(key) for r in real if r.get(key) is not None and np.isfinite(r.get(key))]
        w = [r["frames"] for r in real if r.get(key) is not None and np.isfinite(r.get(key))]
        if vals:
            fitted[key] = float(np.average(vals, weights=w))
    params = {k: round(v, 5) for k, v in fitted.items()}
    params["calibration_file"] = str(Path(scenes[0]["calibration"]).resolve())
    # noise: temporal estimates where a scene has several frames, else single frames' spatial ones,
    # each calibrated through its twin
    temporal = [i for i, r in enumerate(real) if r["frames"] > 1 and r.get("sigma_1m_mm")]
    corrected = _bias_corrected(scenes, real, params, sensor_name, counts, seed)
    pick = temporal or list(corrected)
    for key in ("sigma_1m_mm", "noise_correlation_px"):
        vals = [corrected[i][key] for i in pick if i in corrected and corrected[i].get(key) is not None]
        if vals:
            fitted[key] = float(np.median(vals))
            params[key] = round(fitted[key], 5)
    model = _make(sensor_name, params)
    # edge band and shadow (fit_edges.py), read off the real frames directly
    tp = model.tof
    thr_ir, spread = tp.validity_threshold * counts, tp.validity_spread
    sat_ir = tp.saturation * counts if "saturation" in fitted else None
    geo = geometry_fit(model, [(sc["depth"], sc["ir"]) for sc in scenes], thr_ir, spread, sat_ir)
    for k in GEOMETRY:
        if k in geo:
            fitted[k] = geo[k]
            params[k] = round(geo[k], 6)
    model = _make(sensor_name, params)
    # the visible-albedo -> 850 nm curve, from the scenes with colour frames (fit_ir.py)
    curve, curve_pts = _fit_curve(model, scenes, counts, sat_ir is not None, colour_gamma, white_level)
    for k, v in curve["fitted"].items():
        fitted[k] = v
        params[k] = v
    model = _make(sensor_name, params)
    # sim vs real: the same statistics of the fitted and the default model applied to each twin
    ver = verdicts(real, fitted, base, geo, curve, scale)
    report = {"sensor": sensor_name, "captures": str(captures), "ir_counts_per_unit": counts, "ir_scale": scale,
              "fitted": params, "parameters": ver,
              "not_fitted": sorted(set(FITTED + GEOMETRY + fit_ir.CURVE) - set(fitted)),
              "not_identifiable": {k: v["reason"] for k, v in ver.items() if v["verdict"] == "not identifiable"},
              "kept_at_default": {k: v["reason"] for k, v in ver.items() if v["verdict"] == "kept at default"},
              "edge_and_shadow": _json(geo), "reflectivity_curve": curve, "scenes": []}
    sims = {}
    for sc, r in zip(scenes, real):
        entry = {"name": sc["name"], "real": r}
        Zr = nearest_fill(base, sc["depth"])
        em = scene_edges(base, Zr)
        mask = base.geometry.mask
        r["edge_profile"] = edge_profile(em, sc["depth"], mask)
        r["causes"] = causes(base, sc["depth"], sc["ir"], Zr, thr_ir, sat_ir)
        for label, s in (("fitted", model), ("default", base)):
            Z, N, refl = twin(s, sc["depth"], sc["ir"], counts)
            # the same number of frames as the capture: the same estimator on real and simulated frames
            D, I = model_frames(s, Z, N, refl, len(sc["depth"]), seed, counts)
            entry[label] = scene_stats(D, I, s, counts)
            entry[label]["edge_profile"] = edge_profile(em, D, mask)
            entry[label]["causes"] = causes(s, D, I, Zr, thr_ir, sat_ir)
            sims[sc["name"], label] = D
        report["scenes"].append(entry)
    report["closure"] = closure(report, fitted)
    out.mkdir(parents=True, exist_ok=True)
    tmp = out / "params.yaml.tmp"
    tmp.write_text(yaml.safe_dump({"name": sensor_name, "params": params}, sort_keys=False))
    tmp.replace(out / "params.yaml")
    tmp = out / "report.json.tmp"
    tmp.write_text(json.dumps(_finite(report), indent=1, allow_nan=False, default=_nan))
    tmp.replace(out / "report.json")
    if plots:
        _plots(out, scenes, report, sims)
        if curve_pts:
            fit_ir.plot(out, curve, curve_pts, base.params.ir_curve)
    return report


def _fit_curve(model, scenes, counts: float, sat_known: bool, colour_gamma: float, white_level: float | None):
    """The curve's fit over every scene with colour frames: per-scene pixel counts and registration
    check, the pooled fit (fit_ir.fit_curve), and the points for the figure."""
    with_colour = [sc for sc in scenes if sc["colour"]]
    if not with_colour:
        return fit_ir.no_colour(), []
    tp = model.tof
    per_scene, pts = [], []
    for sc in with_colour:
        Zr = nearest_fill(model, sc["depth"])
        info = fit_ir.curve_points(model, sc["calibration"], sc["depth"], sc["ir"], sc["colour"], counts,
                                   tp.validity_threshold, tp.saturation if sat_known else None,
                                   _edge_zone(np.rint(Zr * 1000)), colour_gamma)
        pts.append((info.pop("albedo"), info.pop("reflectivity")))
        per_scene.append({"name": sc["name"]} | info)
    notes = [f"{e['name']}: {e['note']}" for e in per_scene if e.get("note")]
    res = fit_ir.fit_curve(pts, white_level, model.params.ir_curve, notes)
    res.update(colour_gamma=colour_gamma, scenes=per_scene, pixels=int(sum(len(p[0]) for p in pts)),
               scenes_without_colour=[sc["name"] for sc in scenes if not sc["colour"]])
    return res, pts


def _nan(x):
    return None


def _finite(x):
    """NaN / inf (a statistic without data) -> null in report.json."""
    if isinstance(x, dict):
        return {k: _finite(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_finite(v) for v in x]
    if isinstance(x, (float, np.floating)):
        return float(x) if np.isfinite(x) else None
    if isinstance(x, np.integer):
        return int(x)
    return x


def _make(sensor_name, params):
    try:
        return create_sensor(sensor_name, **params)
    except SynthError as exc:
        raise SynthError(f"sensor-fit: the fitted parameters are not valid ({exc})") from None


def _json(geo: dict) -> dict:
    return {k: (round(v, 6) if isinstance(v, float) else v) for k, v in geo.items()}


def _why_not(geo: dict, fitted: dict) -> dict:
    why = {}
    for k in ("edge_gap_m", "edge_distance_exponent"):
        if k not in fitted:
            why[k] = geo.get("edge_note", "no edge pixels")
    if "emitter_baseline_m" not in fitted:
        notes = [s.get("shadow_note") for s in geo.get("shadow", []) if s.get("shadow_note")]
        why["emitter_baseline_m"] = notes[0] if notes else "no scene shows a shadow"
    return why


def _plots(out: Path, scenes, report, sims) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    for k, (sc, entry) in enumerate(zip(scenes, report["scenes"])):
        real = sc["depth"][0]
        fit_, dflt = sims[sc["name"], "fitted"][0], sims[sc["name"], "default"][0]
        vmax = np.percentile(real[real > 0], 99) if (real > 0).any() else 1
        fig, ax = plt.subplots(2, 3, figsize=(12, 7))
        for j, (img, t) in enumerate(((real, "real"), (fit_, "fitted model"), (dflt, "default model"))):
            ax[0, j].imshow(np.where(img > 0, img, np.nan), cmap="turbo", vmin=0, vmax=vmax)
            ax[0, j].set_title(f"depth, {t}")
            ax[1, j].imshow(img == 0, cmap="gray")
            ax[1, j].set_title(f"invalid pixels, {t} ({(img == 0).mean():.1%})")
        for a in ax.ravel():
            a.axis("off")
        fig.tight_layout()
        fig.savefig(out / f"scene{k}_depth_and_masks.png", dpi=80)
        plt.close(fig)
    fig, ax = plt.subplots(1, 2, figsize=(11, 4))
    for entry in report["scenes"]:
        for label, st in (("real", "-"), ("fitted", "--"), ("default", ":")):
            c = entry[label]["validity_curve"]
            ax[0].plot(np.exp(c["log_ir"]), c["valid"], st, label=f"{entry['name']} {label}")
            nv = entry[label]["noise_vs_distance"]
            ax[1].plot(nv["distance_m"], nv["std_mm"], st + "o", label=f"{entry['name']} {label}")
    ax[0].set_xscale("log")
    ax[0].set_xlabel("IR (counts)")
    ax[0].set_ylabel("valid share")
    ax[0].set_title("validity vs returned signal")
    ax[1].set_xlabel("distance (m)")
    ax[1].set_ylabel("noise std (mm)")
    ax[1].set_title("noise vs distance")
    ax[0].legend(fontsize=6)
    ax[1].legend(fontsize=6)
    fig.tight_layout()
    fig.savefig(out / "validity_and_noise.png", dpi=90)
    plt.close(fig)
    # edge profiles: invalid share against the distance to a depth edge
    fig, ax = plt.subplots(figsize=(6, 4))
    for entry in report["scenes"]:
        for label, st in (("real", "-o"), ("fitted", "--s"), ("default", ":^")):
            ep = entry[label]["edge_profile"]
            ax.plot(ep["distance_px"], ep["invalid"], st, label=f"{entry['name']} {label}")
    fit_ir.finish_figure(fig, ax, out / "edge_profile.png", "distance to the nearest depth edge (px)", "invalid share",
                         "edge profile (real / fitted / default)")
    # invalid-pixel causes, read off the frames the same way for all three
    keys = ("shadow", "edge", "low_ir", "saturated", "other")
    n = len(report["scenes"])
    fig, ax = plt.subplots(1, n, figsize=(5 * n, 4), squeeze=False)
    for a, entry in zip(ax[0], report["scenes"]):
        x = np.arange(len(keys))
        for j, label in enumerate(("real", "fitted", "default")):
            c = entry[label]["causes"]
            a.bar(x + (j - 1) * 0.27, [100 * c[k] for k in keys], 0.27, label=label)
        a.set_xticks(x, keys)
        a.set_ylabel("% of illuminated pixels")
        a.set_title(f"invalid-pixel causes: {entry['name']}", fontsize=8)
        a.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "invalid_causes.png", dpi=90)
    plt.close(fig)


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "sensor-fit", help="fit a ToF sensor model's parameters to real frames of static scenes",
        description="Fit the noise scale, its signal dependence (noise_exponent) and correlation, validity threshold and spread, saturation, the edge band "
                    "(edge_gap_m, edge_distance_exponent), the emitter baseline and, from scenes with colour frames, "
                    "the visible-albedo -> 850 nm curve (ir_floor, ir_ceiling, ir_gamma) to real depth + IR frames; "
                    "write "
                    "DIR/params.yaml ({name, params}: use it in a spec as sensor: {name, params_file: DIR/params.yaml}), "
                    "report.json (every parameter's verdict - fitted / not identifiable / kept at default - with its evidence, "
                    "and the closure check: real / fitted / default of each statistic; exit 3 when a fitted statistic "
                    "misses its real value by more than 25 %) and PNGs.")
    p.add_argument("captures", help="folder of scenes: *depth*.png (uint16 mm), *ir*.png, optional *color*.png, "
                                    "calibration JSON")
    p.add_argument("--sensor", required=True, help="sensor model (the depth mode of the captures)")
    p.add_argument("--out", required=True, metavar="DIR")
    p.add_argument("--calibration", default=None, help="device calibration JSON (default: found beside the frames)")
    p.add_argument("--ir-counts-per-unit", type=float, default=None,
                   help="IR counts per model signal unit of this depth mode (default: from the capture itself, its "
                        "50 %%-validity IR = the mode's default validity_threshold, which is then not fitted; "
                        f"synth's own renders: {IR_COUNTS_PER_UNIT:g})")
    p.add_argument("--colour-gamma", type=float, default=fit_ir.COLOUR_GAMMA,
                   help=f"decoding exponent of the colour images (default {fit_ir.COLOUR_GAMMA:g}, sRGB-like; synth's "
                        f"own renders: 2)")
    p.add_argument("--white-level", type=float, default=None,
                   help="linear colour value (0-1, after --colour-gamma) that a visible albedo of 1 reads under the "
                        "capture's light (a known white); without it ir_ceiling is not identifiable")
    p.add_argument("--no-plots", action="store_true")
    p.set_defaults(func=_run)


def _run(args) -> int:
    if args.ir_counts_per_unit is not None and not args.ir_counts_per_unit > 0:
        raise SynthError("--ir-counts-per-unit: must be > 0")
    if not 0.1 <= args.colour_gamma <= 10:
        raise SynthError("--colour-gamma: must be between 0.1 and 10")
    if args.white_level is not None and not 0 < args.white_level <= 100:
        raise SynthError("--white-level: must be > 0 (a linear colour value)")
    rep = fit(args.captures, args.sensor, args.out, calibration=args.calibration, counts=args.ir_counts_per_unit,
              plots=not args.no_plots, colour_gamma=args.colour_gamma, white_level=args.white_level)
    print(f"wrote {args.out}/params.yaml ({', '.join(f'{k} {v}' for k, v in rep['fitted'].items() if k != 'calibration_file')})")
    c = rep["closure"]
    if not c["passed"]:
        w = c["worst"]
        print(f"sensor-fit: closure fails: {w['scene']}: {w['statistic']} real {w['real']:g}, fitted model "
              f"{w['fitted']:g} ({w['relative_error']:.0%} off, tolerance {c['tolerance']:.0%}; see report.json "
              f"closure)", file=sys.stderr)
        return 3
    return 0
