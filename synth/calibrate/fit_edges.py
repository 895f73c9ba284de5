"""`synth sensor-fit`: the edge band (``edge_gap_m``, ``edge_distance_exponent``) and the
illuminator shadow (``emitter_baseline_m``) from real frames, plus the edge profile and the
invalid-pixel causes of the sim-vs-real report.

Edge band. The model drops a mixed pixel at a depth discontinuity with probability
``1 - exp(-(gap / (edge_gap_m * (1 m / d)^edge_distance_exponent))^edge_gap_power)`` (gap: to the
most different 8-neighbour, d: the pixel's radial distance). On the twin's depth (median of the
frames, holes filled from the nearest valid pixel) the edge pixels are found as the model finds
them (second difference of 1/Z); pixels whose IR is well above the validity threshold and below
saturation (so neither low signal nor shadow nor saturation can have dropped them) give, frame by
frame, invalid / valid against (gap, d): a maximum-likelihood fit of the two parameters
(``edge_gap_power`` kept). The exponent needs edges over a range of distances (the 5-95 % range of
d at least 1.5x); otherwise only ``edge_gap_m`` is fitted, the exponent is reported as not
identifiable and kept.

Shadow. Along each row (the emitter's epipolar lines) an invalid hole whose IR is far below the
IR of the surface beyond it is unlit. The hole is filled with the farther of the depths at its
two ends (the shadow falls on the background), and the emitter baseline is the one whose
predicted shadow (``tof.illuminator_shadow`` on that depth) holds as many pixels as the unlit
ones; its sign is the side whose prediction overlaps them more. Without unlit pixels next to
depth steps the baseline is not identifiable from the frames and is kept.

Both are read off the frames directly. A correction by simulating the fitted model on the twin
does not work here: the twin takes its reflectivity from the IR image, so it already holds the
real shadow, and its filled holes move the edges. The edge likelihood therefore uses only pixels
whose own depth and neighbours' depths were measured (the truncation to "valid in at least one
frame" is part of the likelihood).
"""

from __future__ import annotations

import cv2
import numpy as np

from synth.sensors.tof import illuminator_shadow

_K2H = np.array([[1.0, -2.0, 1.0]], np.float32)
_NB = ((0, 1), (0, -1), (1, 0), (-1, 0), (1, 1), (-1, -1), (1, -1), (-1, 1))


MIN_SHADOW_IOU = 0.3   # least overlap of a fitted baseline's shadow with the unlit pixels
UNLIT_RATIO = 0.5      # a hole beside a step is unlit when its IR is below this share of the lit surface's
# (a real shadow band keeps some IR from ambient and stray light: ~0.25 of the surface beyond it, so a
# cut at 0.25 would miss about half of it)


def _median_depth(depth: np.ndarray, every_frame: bool = False) -> np.ndarray:
    """Per-pixel median of the valid depths (mm; NaN where none is valid, or, with every_frame,
    where any frame is invalid)."""
    import warnings
    if len(depth) == 1:
        return np.where(depth[0] > 0, depth[0], np.nan).astype(float)
    with np.errstate(all="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        med = (np.median if every_frame else np.nanmedian)(np.where(depth > 0, depth, np.nan), axis=0)
    return med


def nearest_fill(sensor, depth: np.ndarray, every_frame: bool = False) -> np.ndarray:
    """Z (m) of the scene: the median valid depth, holes filled from the nearest valid pixel
    (the twin: ``every_frame``, a pixel invalid in any frame counts as a hole)."""
    g = sensor.geometry
    med = _median_depth(depth, every_frame)
    have = np.isfinite(med)
    Z = np.where(have, med, 0).astype(np.float32) / 1000.0
    if (~have & g.mask).any() and have.any():
        _, lab = cv2.distanceTransformWithLabels((~have).astype(np.uint8), cv2.DIST_L2, 5,
                                                 labelType=cv2.DIST_LABEL_PIXEL)
        idx = np.zeros(lab.max() + 1, np.int64)
        ys, xs = np.nonzero(have)
        idx[lab[ys, xs]] = ys * Z.shape[1] + xs
        Z = Z.ravel()[idx[lab]].reshape(Z.shape)
    return np.where(g.mask, Z, 0).astype(np.float32)


def edge_pixels(sensor, Z: np.ndarray, rel_threshold: float):
    """The model's edge pixels of Z: flat index, signed gap to the most different present
    8-neighbour (m), radial distance (m)."""
    g = sensor.geometry
    H, W = Z.shape
    present = (Z > 0) & g.mask
    iz = np.where(present, 1.0 / np.maximum(Z, 1e-6), 0).astype(np.float32)
    h2 = np.abs(cv2.filter2D(iz, -1, _K2H, borderType=cv2.BORDER_REPLICATE))
    v2 = np.abs(cv2.filter2D(iz, -1, _K2H.T.copy(), borderType=cv2.BORDER_REPLICATE))
    edge = (np.maximum(h2, v2) > np.float32(rel_threshold) * iz) & present
    e = np.flatnonzero(edge)
    r, c = np.divmod(e, W)
    zf = Z.ravel()
    best = np.zeros(len(e), np.float32)
    for dr, dc in _NB:
        zn = zf[np.clip(r + dr, 0, H - 1) * W + np.clip(c + dc, 0, W - 1)]
        gap = np.where(zn > 0, zn - zf[e], np.inf)
        best = np.where(np.abs(gap) > np.abs(best), gap, best)
    d = zf[e] * g.ray_norm.ravel()[e]
    return e, best, d


def edge_samples(sensor, depth, ir, Z, thr_ir: float, spread: float, sat_ir: float | None):
    """Per edge pixel whose drop can only be the mixed-pixel one: (gap m, distance m, frames
    invalid). Only pixels valid in at least one frame, with every 8-neighbour valid in at least one
    frame, are taken (their Z and gap are the real ones, no filled value): the likelihood is
    truncated accordingly (fit_edge)."""
    p = sensor.tof
    g = sensor.geometry
    seen = (depth > 0).any(axis=0)
    k3 = np.ones((3, 3), np.uint8)
    inner = cv2.erode(g.mask.astype(np.uint8), np.ones((7, 7), np.uint8)).astype(bool)
    ok_px = cv2.erode(seen.astype(np.uint8), k3).astype(bool) & inner
    ir_lo = ir.min(axis=0)
    ok_px &= ir_lo > thr_ir * np.exp(3.0 * max(spread, 0.05))      # low-signal drops < 0.2 %, no shadow
    if sat_ir:
        ok_px &= ir.max(axis=0) < 0.5 * sat_ir
    e, gap, d = edge_pixels(sensor, Z, p.edge_rel_threshold)
    keep = np.isfinite(gap) & (np.abs(gap) > 0.005) & ok_px.ravel()[e]
    e, gap, d = e[keep], np.abs(gap[keep]), d[keep]
    k = (depth.reshape(len(depth), -1)[:, e] == 0).sum(axis=0)
    return gap, d, k, len(depth)


def fit_edge(G, D, K, F, power: float, default_gap: float, default_exp: float) -> dict:
    """Maximum likelihood of edge_gap_m (and edge_distance_exponent where the distances allow):
    k of F frames dropped, binomial in p = 1 - exp(-(gap / (g0 d^-a))^power), truncated to k < F."""
    from scipy.optimize import minimize
    F = np.asarray(F, float)
    n = int(F.sum())
    share = float(K.sum() / max(n, 1))
    out = {"edge_pixels": int(len(K)), "edge_invalid_share": round(share, 4)}
    if len(K) < 50 or not 0.02 < share < 0.98:
        out["edge_note"] = (f"only {len(K)} measured edge pixels with enough signal" if len(K) < 50 else
                            f"{share:.1%} of {len(K)} measured edge pixels dropped (the drop rate does not vary)") + \
            ": edge_gap_m / edge_distance_exponent not identifiable"
        return out
    lg, ld = np.log(np.maximum(G, 1e-4)), np.log(np.maximum(D, 1e-3))
    spread = float(np.exp(np.percentile(ld, 95) - np.percentile(ld, 5)))
    out["edge_distance_range"] = round(spread, 3)
    fit_exp = spread >= 1.5

    def nll(th):
        a = th[1] if fit_exp else default_exp
        x = np.exp(power * (lg + a * ld - th[0]))            # (gap / (g0 d^-a))^power = -log(1 - p)
        pinv = np.clip(-np.expm1(-x), 1e-12, 1 - 1e-12)
        ll = K * np.log(pinv) - (F - K) * x - np.log1p(-pinv ** F)
        return -float(np.sum(ll))

    x0 = [np.log(default_gap), default_exp]
    res = minimize(nll, x0 if fit_exp else x0[:1], method="Nelder-Mead",
                   options={"xatol": 1e-4, "fatol": 1e-4, "maxiter": 600})
    out["edge_gap_m"] = float(np.exp(res.x[0]))
    if fit_exp:
        out["edge_distance_exponent"] = float(res.x[1])
    else:
        out["edge_note"] = f"edges span only {spread:.2f}x in distance: edge_distance_exponent not identifiable"
    return out


def _row_fill(valid: np.ndarray, vals: list[np.ndarray]):
    """For every pixel: the values at the nearest valid pixel to its left and to its right in its row."""
    H, W = valid.shape
    cols = np.arange(W)[None].repeat(H, 0)
    li = np.maximum.accumulate(np.where(valid, cols, -1), axis=1)
    ri = np.minimum.accumulate(np.where(valid, cols, W)[:, ::-1], axis=1)[:, ::-1]
    rows = np.arange(H)[:, None].repeat(W, 1)
    L = [np.where(li >= 0, v[rows, np.maximum(li, 0)], np.nan) for v in vals]
    R = [np.where(ri < W, v[rows, np.minimum(ri, W - 1)], np.nan) for v in vals]
    return L, R


def shadow_observation(sensor, depth, ir, thr_ir: float):
    """Background-filled Z (m), the unlit pixels and the pixels where unlit could be seen."""
    g = sensor.geometry
    med = _median_depth(depth)
    valid = np.isfinite(med) & ((depth > 0).mean(axis=0) > 0.5) & g.mask
    irm = ir.mean(axis=0)
    z = np.where(valid, med, 0.0) / 1000.0
    (zl, il), (zr, ir_) = _row_fill(valid, [z, irm])
    far_left = np.nan_to_num(zl, nan=-1) >= np.nan_to_num(zr, nan=-1)
    zb = np.where(far_left, zl, zr)
    ib = np.where(far_left, il, ir_)
    hole = ~valid & g.mask & np.isfinite(zb)
    Zb = np.where(valid, z, np.where(hole, np.nan_to_num(zb), 0)).astype(np.float32)
    with np.errstate(invalid="ignore"):
        step = np.abs(zl - zr) > 0.02                   # a depth step across the hole, surfaces on both sides
    eligible = hole & step & (np.nan_to_num(ib) > 4 * thr_ir)
    unlit = eligible & (irm < UNLIT_RATIO * np.nan_to_num(ib))
    return Zb, unlit, eligible, np.nan_to_num(ib)


def unshadow(sensor, depth, ir, Z, S, thr_ir: float, counts: float):
    """The twin without the real shadow: unlit pixels get the background's depth and the signal
    of the lit surface beyond them (the model casts its own shadow on the twin)."""
    Zb, unlit, _, ib = shadow_observation(sensor, depth, ir, thr_ir)
    return np.where(unlit, Zb, Z).astype(np.float32), np.where(unlit, ib / counts, S)


def fit_shadow(sensor, depth, ir, thr_ir: float, b_max: float = 0.1) -> dict:
    g = sensor.geometry
    Zb, unlit, eligible, _ = shadow_observation(sensor, depth, ir, thr_ir)
    iz = np.where(Zb > 0, 1.0 / np.maximum(Zb, 1e-6), 0).astype(np.float32)
    n_obs = int(unlit.sum())
    out = {"unlit_pixels": n_obs}

    def pred(b):
        return illuminator_shadow(g, iz, b) & eligible

    cand = {s: int(pred(s * b_max).sum()) for s in (1, -1)}
    if n_obs < 20 or max(cand.values()) < 20:
        out["shadow_note"] = ("no unlit pixels beside depth steps" if n_obs < 20 else
                              "no depth steps that a baseline could shadow") + ": emitter_baseline_m not identifiable"
        return out
    best = None
    for s in (1, -1):
        lo, hi = 0.0, b_max
        if cand[s] < n_obs:
            b = b_max
        else:
            for _ in range(30):
                mid = 0.5 * (lo + hi)
                lo, hi = (mid, hi) if pred(s * mid).sum() < n_obs else (lo, mid)
            b = 0.5 * (lo + hi)
        m = pred(s * b)
        iou = (m & unlit).sum() / max((m | unlit).sum(), 1)
        if best is None or iou > best[1]:
            best = (s * b, float(iou))
    out["emitter_baseline_m"] = float(best[0])
    out["shadow_iou"] = round(best[1], 4)
    return out


def edge_profile(edge_mask: np.ndarray, depth: np.ndarray, mask: np.ndarray, max_px: int = 12) -> dict:
    """Invalid share against the distance (px) to the nearest depth edge of the scene."""
    dist = cv2.distanceTransform((~edge_mask).astype(np.uint8), cv2.DIST_L2, 5)
    inv = (depth == 0).mean(axis=0)
    x, y = [], []
    for k in range(max_px + 1):
        m = mask & (np.rint(dist) == k)
        if m.sum() >= 10:
            x.append(k)
            y.append(round(float(inv[m].mean()), 4))
    return {"distance_px": x, "invalid": y}


def scene_edges(sensor, Z: np.ndarray, gap_m: float = 0.03) -> np.ndarray:
    """Pixels of Z next to a step of more than gap_m (the edge of the edge profile)."""
    k = np.ones((3, 3), np.uint8)
    zz = np.where(Z > 0, Z, 0).astype(np.float32)
    big = cv2.dilate(zz, k)
    small = cv2.erode(np.where(Z > 0, Z, 1e6).astype(np.float32), k)
    return ((big - small) > gap_m) & (Z > 0) & (small < 1e6)


def causes(sensor, depth, ir, Z, thr_ir: float, sat_ir: float | None) -> dict:
    """Invalid pixels (share of the illuminated image, mean over frames) by their likely cause,
    read off the frames the same way for real and model frames: unlit (shadow), near a depth edge,
    low IR, bright (saturated), other."""
    g = sensor.geometry
    mask = g.mask
    _, unlit, _, _ = shadow_observation(sensor, depth, ir, thr_ir)
    near = cv2.dilate(scene_edges(sensor, Z).astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
    out = {k: 0.0 for k in ("shadow", "edge", "low_ir", "saturated", "other")}
    n = mask.sum() * len(depth)
    for dep, im in zip(depth, ir):
        inv = (dep == 0) & mask
        left = inv.copy()
        for key, sel in (("shadow", unlit), ("edge", near), ("low_ir", im < 1.5 * thr_ir),
                         ("saturated", im > 0.5 * sat_ir if sat_ir else im > 1e9)):
            hit = left & sel
            out[key] += hit.sum()
            left &= ~hit
        out["other"] += left.sum()
    return {k: round(float(v / n), 5) for k, v in out.items()}


def geometry_fit(sensor, stacks, thr_ir: float, spread: float, sat_ir: float | None) -> dict:
    """Edge-band and shadow estimates pooled over scenes: stacks = [(depth, ir), ...]."""
    p = sensor.tof
    Gs, Ds, Ks, Fs, sh = [], [], [], [], []
    for depth, ir in stacks:
        Z = nearest_fill(sensor, depth)
        G, D, K, F = edge_samples(sensor, depth, ir, Z, thr_ir, spread, sat_ir)
        Gs.append(G), Ds.append(D), Ks.append(K), Fs.append(np.full(len(K), F))
        sh.append(fit_shadow(sensor, depth, ir, thr_ir))
    out = fit_edge(np.concatenate(Gs), np.concatenate(Ds), np.concatenate(Ks), np.concatenate(Fs),
                   p.edge_gap_power, p.edge_gap_m, p.edge_distance_exponent)
    for s in sh:       # a baseline whose shadow does not lie on the unlit pixels is no evidence
        if "emitter_baseline_m" in s and s["shadow_iou"] < MIN_SHADOW_IOU:
            s["rejected_baseline_m"] = s.pop("emitter_baseline_m")
            s["shadow_note"] = (f"the best baseline's shadow overlaps the {s['unlit_pixels']} unlit pixels by "
                                f"{s['shadow_iou']:.2f} (< {MIN_SHADOW_IOU}): emitter_baseline_m not identifiable")
    b = [(s["emitter_baseline_m"], s["unlit_pixels"]) for s in sh if "emitter_baseline_m" in s]
    if b:
        out["emitter_baseline_m"] = float(np.average([v for v, _ in b], weights=[w for _, w in b]))
    out["shadow"] = sh
    return out
