"""Sim-vs-real report (``synth compare REAL SYNTH --out DIR``): the same statistics computed on
two datasets in the layout, written as ``report.json`` and one PNG of side-by-side plots.

Statistics (per dataset, over up to ``frames`` frames spread over the set):
- depth validity: the share of labelled object pixels with a depth value, by the object's
  distance (pose z, 0.1 m bins) and by object;
- the invalid band at object edges: the share of invalid depth at each distance (px, inside and
  outside) from the label boundary, and its *width*: the summed excess over the far level
  (px; 0 for clean depth, a few px for a ToF camera's flying-pixel filter);
- depth noise on planar regions: 7x7 background patches with full depth are fitted with a plane
  (least squares in pixel coordinates); patches whose fit residual is under 5 mm are planar, and
  their residual standard deviation is the noise (median, mm), also by distance;
- colour: per-channel mean and standard deviation, and the luminance histogram, of objects and of
  background;
- visibility: visible pixels per object instance, and BOP's visible fraction where the meta has it;
- poses: object distance and viewing angle (camera ray vs the object's z axis) histograms.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from synth.fileio import atomic_write_text, ensure_dir, save_figure
from synth.dataset.layout import DTTDReader
from synth.errors import SynthError

DIST_BINS = np.round(np.arange(0.2, 3.01, 0.1), 2)
EDGE_PX = 10
PATCH = 7


def _frames(r: DTTDReader, n: int) -> list[tuple[str, int]]:
    all_frames = [(sc, f) for sc in r.scenes() for f in r.frames(sc)]
    if not all_frames:
        raise SynthError(f"{r.root}: no complete frames to compare")
    pick = np.linspace(0, len(all_frames) - 1, min(n, len(all_frames))).round().astype(int)
    return [all_frames[i] for i in sorted(set(pick.tolist()))]


def _plane_noise(depth: np.ndarray, background: np.ndarray, rng: np.random.Generator, max_patches: int = 400):
    """(noise std mm, patch mean depth m) of planar background patches."""
    H, W = depth.shape
    ok = (depth > 0) & background
    full = cv2.erode(ok.astype(np.uint8), np.ones((PATCH, PATCH), np.uint8)) > 0
    h = PATCH // 2
    ys, xs = np.nonzero(full[h:H - h, h:W - h])
    if not len(ys):
        return np.zeros(0), np.zeros(0)
    sel = rng.choice(len(ys), min(max_patches, len(ys)), replace=False)
    yy, xx = np.mgrid[-h:h + 1, -h:h + 1]
    A = np.stack([xx.ravel(), yy.ravel(), np.ones(PATCH * PATCH)], -1).astype(np.float64)
    pinv = np.linalg.pinv(A)
    stds, zs = [], []
    for i in sel:
        y, x = ys[i] + h, xs[i] + h
        z = depth[y - h:y + h + 1, x - h:x + h + 1].astype(np.float64).ravel()
        res = z - A @ (pinv @ z)
        s = float(np.sqrt(np.mean(res ** 2)))
        if np.abs(res).max() < 5.0 * 3 and s < 5.0:
            stds.append(s)
            zs.append(z.mean() / 1000.0)
    return np.array(stds), np.array(zs)


def dataset_stats(root: Path, frames: int = 50) -> dict:
    r = DTTDReader(Path(root))
    rng = np.random.default_rng(0)
    picked = _frames(r, frames)
    valid_by_bin = np.zeros((len(DIST_BINS), 2))          # valid, total
    by_obj: dict[int, list[int]] = {}
    edge = np.zeros((2 * EDGE_PX + 1, 2))                   # invalid, total at signed distance -10..10
    noise, noise_z = [], []
    lum_obj, lum_bg = np.zeros(32), np.zeros(32)
    ch_obj, ch_bg = [], []
    visible_px, visible_frac, dist, view_angle = [], [], [], []
    for sc, f in picked:
        fr = r.read(sc, f)
        depth, label, color, meta = fr["depth"], fr["label"], fr["color"], fr["meta"]
        valid = depth > 0
        for oid in meta["objects"]:
            m = label == oid
            n = int(m.sum())
            if not n:
                continue
            T = np.asarray(meta["object_poses"][str(oid)], float)
            z = T[2, 3]
            b = int(np.clip(np.searchsorted(DIST_BINS, z) - 1, 0, len(DIST_BINS) - 1))
            nv = int(valid[m].sum())
            valid_by_bin[b] += (nv, n)
            by_obj.setdefault(int(oid), [0, 0])
            by_obj[int(oid)][0] += nv
            by_obj[int(oid)][1] += n
            visible_px.append(n)
            vis = meta.get("visibility", {}).get(str(oid), {})
            if "visible_fraction" in vis:
                visible_frac.append(vis["visible_fraction"])
            dist.append(float(np.linalg.norm(T[:3, 3])))
            ray = T[:3, 3] / np.linalg.norm(T[:3, 3])
            view_angle.append(float(np.degrees(np.arccos(np.clip(-ray @ T[:3, 2], -1, 1)))))
        # edge profile: signed distance to the label boundary (inside > 0)
        fg = (label > 0).astype(np.uint8)
        if fg.any() and (~fg.astype(bool)).any():
            d_in = cv2.distanceTransform(fg, cv2.DIST_L2, 3)
            d_out = cv2.distanceTransform(1 - fg, cv2.DIST_L2, 3)
            signed = np.where(fg > 0, np.ceil(d_in) - 1, -np.ceil(d_out)).astype(int)
            near = np.abs(signed) <= EDGE_PX
            idx = signed[near] + EDGE_PX
            edge[:, 0] += np.bincount(idx, weights=(~valid[near]).astype(float), minlength=2 * EDGE_PX + 1)
            edge[:, 1] += np.bincount(idx, minlength=2 * EDGE_PX + 1)
        s, zz = _plane_noise(depth, label == 0, rng)
        noise.extend(s.tolist())
        noise_z.extend(zz.tolist())
        lum = cv2.cvtColor(color, cv2.COLOR_RGB2GRAY)
        objm = label > 0
        lum_obj += np.bincount(lum[objm] // 8, minlength=32)[:32]
        lum_bg += np.bincount(lum[~objm] // 8, minlength=32)[:32]
        if objm.any():
            ch_obj.append(color[objm].reshape(-1, 3).astype(np.float64))
        ch_bg.append(color[~objm].reshape(-1, 3)[::7].astype(np.float64))
    edge_invalid = np.divide(edge[:, 0], edge[:, 1], out=np.zeros(len(edge)), where=edge[:, 1] > 0)
    far = np.r_[edge_invalid[:2], edge_invalid[-2:]]
    far_level = float(np.mean(far))
    band = float(np.clip(edge_invalid - far_level, 0, None).sum())
    noise = np.array(noise)
    noise_z = np.array(noise_z)
    noise_by_dist = {}
    for lo in np.arange(0.2, 3.0, 0.25):
        sel = (noise_z >= lo) & (noise_z < lo + 0.25)
        if sel.sum() >= 10:
            noise_by_dist[f"{lo:.2f}-{lo + 0.25:.2f}"] = float(np.median(noise[sel]))
    co = np.concatenate(ch_obj) if ch_obj else np.zeros((0, 3))
    cb = np.concatenate(ch_bg) if ch_bg else np.zeros((0, 3))

    def hist(v, bins):
        h, e = np.histogram(v, bins=bins)
        return {"edges": np.round(e, 4).tolist(), "counts": h.tolist()}

    return {
        "root": str(root), "frames": len(picked),
        "depth_validity": {
            "overall": float(valid_by_bin[:, 0].sum() / max(valid_by_bin[:, 1].sum(), 1)),
            "by_distance": {f"{DIST_BINS[i]:.1f}": float(valid_by_bin[i, 0] / valid_by_bin[i, 1])
                            for i in range(len(DIST_BINS)) if valid_by_bin[i, 1] > 0},
            "by_object": {f"{oid} {r.object_ids.get(oid, '?')}": float(v / max(n, 1)) for oid, (v, n) in sorted(by_obj.items())},
        },
        "edge_band": {"distance_px": list(range(-EDGE_PX, EDGE_PX + 1)), "invalid_share": edge_invalid.round(5).tolist(),
                      "far_level": far_level, "width_px": band},
        "plane_noise": {"patches": int(len(noise)), "median_mm": float(np.median(noise)) if len(noise) else None,
                        "p90_mm": float(np.percentile(noise, 90)) if len(noise) else None, "by_distance_m": noise_by_dist},
        "colour": {"objects_mean": co.mean(0).round(3).tolist() if len(co) else None,
                   "objects_std": co.std(0).round(3).tolist() if len(co) else None,
                   "background_mean": cb.mean(0).round(3).tolist() if len(cb) else None,
                   "background_std": cb.std(0).round(3).tolist() if len(cb) else None,
                   "luminance_hist_objects": (lum_obj / max(lum_obj.sum(), 1)).round(5).tolist(),
                   "luminance_hist_background": (lum_bg / max(lum_bg.sum(), 1)).round(5).tolist()},
        "visibility": {"instances": len(visible_px),
                       "visible_pixels_median": float(np.median(visible_px)) if visible_px else None,
                       "visible_pixels_p10_p90": np.percentile(visible_px, [10, 90]).tolist() if visible_px else None,
                       "visible_fraction_median": float(np.median(visible_frac)) if visible_frac else None,
                       "visible_pixels_hist": hist(np.log10(np.maximum(visible_px, 1)), np.linspace(0, 6, 25))},
        "poses": {"distance_m": hist(dist, np.arange(0.0, 3.01, 0.1)), "view_angle_deg": hist(view_angle, np.arange(0, 181, 10)),
                  "distance_median_m": float(np.median(dist)) if dist else None},
        "_raw": {"noise": noise, "visible_px": np.array(visible_px), "dist": np.array(dist)},
    }


def _summary(a: dict, b: dict) -> list[str]:
    def f(v, fmt="{:.3f}"):
        return "-" if v is None else fmt.format(v)
    return [
        f"depth valid on objects: real {f(a['depth_validity']['overall'])}, synthetic {f(b['depth_validity']['overall'])}",
        f"invalid band at edges: real {f(a['edge_band']['width_px'], '{:.2f}')} px, synthetic "
        f"{f(b['edge_band']['width_px'], '{:.2f}')} px",
        f"plane noise (median): real {f(a['plane_noise']['median_mm'], '{:.2f}')} mm, synthetic "
        f"{f(b['plane_noise']['median_mm'], '{:.2f}')} mm",
        f"object luminance mean: real {f(np.mean(a['colour']['objects_mean']) if a['colour']['objects_mean'] else None, '{:.1f}')}, "
        f"synthetic {f(np.mean(b['colour']['objects_mean']) if b['colour']['objects_mean'] else None, '{:.1f}')}",
        f"visible pixels per object (median): real {f(a['visibility']['visible_pixels_median'], '{:.0f}')}, synthetic "
        f"{f(b['visibility']['visible_pixels_median'], '{:.0f}')}",
        f"object distance (median): real {f(a['poses']['distance_median_m'], '{:.2f}')} m, synthetic "
        f"{f(b['poses']['distance_median_m'], '{:.2f}')} m",
    ]


def _plot(a: dict, b: dict, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(2, 3, figsize=(15, 8.5))
    for st, lab, c in ((a, "real", "tab:blue"), (b, "synthetic", "tab:orange")):
        bd = st["depth_validity"]["by_distance"]
        ax[0, 0].plot([float(k) for k in bd], list(bd.values()), "o-", label=lab, color=c)
        e = st["edge_band"]
        ax[0, 1].plot(e["distance_px"], e["invalid_share"], "o-", label=f"{lab} (width {e['width_px']:.2f} px)", color=c)
        n = st["_raw"]["noise"]
        if len(n):
            ax[0, 2].hist(n, bins=np.linspace(0, 5, 41), alpha=0.5, density=True, label=lab, color=c)
        x = np.arange(32) * 8 + 4
        ax[1, 0].plot(x, st["colour"]["luminance_hist_objects"], "-", label=f"{lab} objects", color=c)
        ax[1, 0].plot(x, st["colour"]["luminance_hist_background"], "--", label=f"{lab} background", color=c)
        v = st["_raw"]["visible_px"]
        if len(v):
            ax[1, 1].hist(np.log10(np.maximum(v, 1)), bins=np.linspace(0, 6, 25), alpha=0.5, density=True, label=lab, color=c)
        d = st["_raw"]["dist"]
        if len(d):
            ax[1, 2].hist(d, bins=np.arange(0, 3.01, 0.1), alpha=0.5, density=True, label=lab, color=c)
    titles = [("depth validity on objects vs distance", "object distance (m)", "valid share"),
              ("invalid depth at object edges", "px from label edge (inside > 0)", "invalid share"),
              ("depth noise on planar patches", "residual std (mm)", "density"),
              ("luminance", "grey level", "share"),
              ("visible pixels per object", "log10 pixels", "density"),
              ("object distance", "m", "density")]
    for axis, (t, xl, yl) in zip(ax.ravel(), titles):
        axis.set_title(t)
        axis.set_xlabel(xl)
        axis.set_ylabel(yl)
        axis.legend(fontsize=8)
    fig.tight_layout()
    save_figure(fig, path, dpi=80)


def compare(real: Path, synthetic: Path, out: Path, frames: int = 50) -> dict:
    if frames < 1:
        raise SynthError("--frames: must be >= 1")
    a = dataset_stats(real, frames)
    b = dataset_stats(synthetic, frames)
    out = Path(out)
    ensure_dir(out)
    report = {"real": {k: v for k, v in a.items() if k != "_raw"}, "synthetic": {k: v for k, v in b.items() if k != "_raw"},
              "summary": _summary(a, b)}
    _plot(a, b, out / "compare.png")
    atomic_write_text(out / "report.json", json.dumps(report, indent=1) + "\n")
    return report
