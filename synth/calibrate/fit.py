"""`synth sensor-fit`: fit a ToF sensor model's parameters to real frames of static scenes.

Captures: a folder of scenes (the folder itself when it holds depth images, else each
sub-folder). A scene folder holds depth-camera images ``*depth*.png`` (uint16 mm, 0 = invalid)
and IR images ``*ir*.png`` (uint16), paired in sorted order, optional colour images (8-bit,
a ``color`` / ``colour`` / ``rgb`` token; paired in sorted order when there are as many, else by
name), and the device calibration JSON (Azure Kinect SDK / pyk4a export; ``--calibration`` or a
``*.json`` with ``CalibrationInformation`` in the scene folder or above it). Several depth frames of
one scene give the temporal noise; a single frame gives spatial residuals about a smoothed surface.

The twin of each scene is built from the real data: Z = the per-pixel median of the real
depth (holes filled from their neighbours), normals from that surface, and the returned signal
from the IR image (``S = IR / IR_COUNTS_PER_UNIT``). Statistics of the real frames:

- validity vs signal: the valid share of non-edge pixels against log IR, fitted by a probit
  -> ``validity_threshold`` (median, model units) and ``validity_spread`` (log-std);
- saturation: the lowest IR of the bright invalid pixels (above 20x the threshold) -> ``saturation``;
  without any, the highest valid IR is a lower bound and the default stays;
- noise: per-pixel std (temporal, quantisation removed) of pixels well above threshold, divided
  by the model's shape ``(q / q_ref)^noise_exponent`` -> ``sigma_1m_mm``; the spatial
  autocorrelation of the residuals at 1..3 px fitted by ``exp(-l^2 / 4 c^2)`` -> ``noise_correlation_px``.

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
and default curve). ``IR_COUNTS_PER_UNIT`` fixes the scale between IR counts and the model's
signal unit; it is set from the real WFOV frames of ``shared/data/azure_kinect`` (their 50 %
validity point, ~120 counts, equals the default threshold 0.58) and is a parameter
(``--ir-counts-per-unit``) for other devices or IR exports.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import cv2
import numpy as np
import yaml

from synth.errors import SynthError
from synth.calibrate import fit_ir
from synth.sensors.azure_kinect import point_normals
from synth.sensors import create_sensor
from synth.sensors.calibration import load_calibration
from synth.calibrate.fit_edges import causes, edge_profile, geometry_fit, nearest_fill, scene_edges, unshadow
from synth.sensors.tof import simulate_tof

IR_COUNTS_PER_UNIT = 207.0
FITTED = ("sigma_1m_mm", "noise_correlation_px", "validity_threshold", "validity_spread", "saturation")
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


def _probit(ir: np.ndarray, valid: np.ndarray) -> tuple[float, float, dict]:
    from scipy.special import ndtri
    li = np.log(np.maximum(ir, 1e-3))
    edges = np.quantile(li, np.linspace(0, 1, 41))
    x, y, n = [], [], []
    for a, b in zip(edges[:-1], edges[1:]):
        m = (li >= a) & (li < b)
        if m.sum() >= 30:
            x.append(float(li[m].mean()))
            y.append(float(valid[m].mean()))
            n.append(int(m.sum()))
    x, y = np.array(x), np.array(y)
    rising = np.arange(len(y)) <= int(np.argmax(y)) if len(y) else np.zeros(0, bool)   # below saturation
    use = (y > 0.03) & (y < 0.97) & rising
    curve = {"log_ir": x.round(4).tolist(), "valid": y.round(4).tolist()}
    if use.sum() < 2:
        return float("nan"), float("nan"), curve
    z = ndtri(y[use])
    slope, icpt = np.polyfit(x[use], z, 1)
    return float(np.exp(-icpt / slope)), float(1.0 / slope), curve


def _acf(res: np.ndarray, ok: np.ndarray, lag: int) -> float:
    a, b = res[..., :-lag], res[..., lag:]
    m = ok[..., :-lag] & ok[..., lag:]
    if m.sum() < 100:
        return float("nan")
    a, b = a[m], b[m]
    return float((a * b).mean() / np.sqrt((a * a).mean() * (b * b).mean()))


def scene_stats(depth: np.ndarray, ir: np.ndarray, sensor, counts: float) -> dict:
    """Statistics of a stack of depth frames (mm, 0 = invalid) and IR images of one static scene."""
    p = sensor.params
    med = np.median(np.where(depth > 0, depth, np.nan), axis=0) if len(depth) > 1 else depth[0].astype(float)
    med = np.nan_to_num(med, nan=0.0)
    ir_m = ir.mean(axis=0)
    mask = sensor.geometry.mask
    edge = _edge_zone(med)
    sel = mask & ~edge & (ir_m > 0)
    valid = (depth > 0).mean(axis=0) > 0.5
    frames_valid = depth > 0                        # per frame: each frame draws its own thresholds
    t_ir, spread, curve = _probit(ir[:, sel].ravel(), frames_valid[:, sel].ravel())
    out = {"frames": int(len(depth)), "valid_fraction": round(float(valid[mask].mean()), 5),
           "validity_curve": curve, "threshold_ir": round(t_ir, 3), "validity_threshold": round(t_ir / counts, 5),
           "validity_spread": round(spread, 5)}
    bright = (ir > 20 * t_ir) & sel if np.isfinite(t_ir) else np.zeros(ir.shape, bool)
    bad_b, ok_b = bright & ~frames_valid, bright & frames_valid
    if bad_b.sum() >= 20 and ok_b.sum() >= 20:
        lo_bad = float(np.percentile(ir[bad_b], 0.5))       # the edge between the brightest valid and
        hi_ok = float(np.percentile(ir[ok_b & (ir < lo_bad * 1.5)], 99.5)) if (ok_b & (ir < lo_bad * 1.5)).any() \
            else lo_bad                                      # the dimmest saturated returns
        out["saturation"] = round(0.5 * (lo_bad + hi_ok) / counts, 3)
    else:
        out["saturation_lower_bound"] = round(float(ir_m[sel & valid].max()) / counts, 3) if (sel & valid).any() else None
    # noise
    S = ir_m / counts
    strong = sel & (S > 4 * max(out["validity_threshold"], 1e-6)) & (depth > 0).all(axis=0)
    if out.get("saturation"):
        strong &= S < 0.8 * out["saturation"]
    if len(depth) > 1:
        res = depth.astype(np.float32) - depth.astype(np.float32).mean(axis=0)
        var = res.var(axis=0, ddof=1)
        var_n = np.maximum(var - 1.0 / 12.0, 1e-6)              # quantisation to mm
        std_px = np.sqrt(var_n)
        ok = np.broadcast_to(strong, res.shape)
        q_ratio = np.mean(var_n[strong]) / np.mean(var[strong]) if strong.any() else 1.0
    else:
        z = med.astype(np.float32)
        smooth = cv2.GaussianBlur(z, (0, 0), 6.0)
        res = (z - smooth)[None]
        std_px = np.abs(res[0]) * np.sqrt(np.pi / 2)
        ok = strong[None] & (np.abs(res) < 20)
        q_ratio = 1.0
    q = np.sqrt(S + p.ambient_ir) / np.maximum(S, 1e-6)
    shape = (q / p.k_ref) ** p.noise_exponent
    out["noise_std_mm"] = round(float(np.sqrt(np.mean(std_px[strong] ** 2))), 4) if strong.any() else None
    out["sigma_1m_mm"] = round(float(np.sqrt(np.mean((std_px[strong] / shape[strong]) ** 2))), 4) \
        if strong.sum() >= 50 else None
    rho = {lag: _acf(res, ok, lag) / q_ratio for lag in (1, 2, 3)}
    out["autocorrelation"] = {str(k): round(v, 4) for k, v in rho.items()}
    lags = np.array([k for k, v in rho.items() if 0.02 < v < 0.98])
    if len(lags):
        vals = np.array([rho[k] for k in lags])
        inv = np.sum(lags ** 2 * -np.log(vals)) / np.sum(lags ** 4)     # -ln rho = l^2 / (4 c^2)
        out["noise_correlation_px"] = round(float(np.sqrt(1.0 / (4 * inv))), 4)
    elif rho[1] <= 0.02:
        out["noise_correlation_px"] = 0.0
    out["noise_vs_distance"] = _binned(med[strong] / 1000.0, std_px[strong])
    return out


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
    background's depth and the signal of the lit surface beyond them, fit_edges.unshadow)."""
    g = sensor.geometry
    Z = nearest_fill(sensor, depth, every_frame=True)       # median real depth, holes filled (fit_edges.py)
    S = ir.mean(axis=0) / counts
    Z, S = unshadow(sensor, depth, ir, Z, S, sensor.tof.validity_threshold * counts, counts)
    n = point_normals(g.rays * Z[..., None])
    n[Z <= 0] = 0
    n[~np.isfinite(n)] = 0
    return Z, n.astype(np.float32), fit_ir.reflectivity_from_signal(sensor, Z, n, S)


def model_frames(sensor, Z, N, refl, frames: int, seed: int, counts: float):
    """The model applied to a twin: depth (mm) and IR stacks like a capture."""
    D, I = [], []
    for i in range(frames):
        t = simulate_tof(sensor.geometry, Z, N, refl, sensor.tof, np.random.default_rng([seed, i]))
        D.append(np.rint(t.depth_m * 1000).astype(np.uint16))
        I.append(np.clip(np.where(Z > 0, t.amplitude, 0) * counts, 0, 65535).astype(np.float32))
    return np.stack(D), np.stack(I)


# --- the command -------------------------------------------------------------------------------------
def fit(captures, sensor_name: str, out_dir, *, calibration: str | None = None, counts: float = IR_COUNTS_PER_UNIT,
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
    real = [scene_stats(sc["depth"], sc["ir"], base, counts) for sc in scenes]
    fitted = {}
    for key in FITTED:
        vals = [r.get(key) for r in real if r.get(key) is not None and np.isfinite(r.get(key))]
        w = [r["frames"] for r in real if r.get(key) is not None and np.isfinite(r.get(key))]
        if vals:
            fitted[key] = float(np.average(vals, weights=w))
    # temporal noise needs several frames: from single frames the spatial residual also holds the
    # surface's own detail, so a temporal estimate wins when there is one
    temporal = [r for r in real if r["frames"] > 1 and r.get("sigma_1m_mm")]
    if temporal:
        for key in ("sigma_1m_mm", "noise_correlation_px"):
            vals = [r[key] for r in temporal if r.get(key) is not None]
            if vals:
                fitted[key] = float(np.median(vals))
    params = {k: round(v, 5) for k, v in fitted.items()}
    params["calibration_file"] = str(Path(scenes[0]["calibration"]).resolve())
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
    report = {"sensor": sensor_name, "captures": str(captures), "ir_counts_per_unit": counts,
              "fitted": params, "not_fitted": sorted(set(FITTED + GEOMETRY + fit_ir.CURVE) - set(fitted)),
              "not_identifiable": _why_not(geo, fitted) | curve["not_identifiable"], "edge_and_shadow": _json(geo),
              "reflectivity_curve": curve, "scenes": []}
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
            D, I = model_frames(s, Z, N, refl, max(len(sc["depth"]), 2), seed, counts)
            entry[label] = scene_stats(D, I, s, counts)
            entry[label]["edge_profile"] = edge_profile(em, D, mask)
            entry[label]["causes"] = causes(s, D, I, Zr, thr_ir, sat_ir)
            sims[sc["name"], label] = D
        report["scenes"].append(entry)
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
        description="Fit noise scale and correlation, validity threshold and spread, saturation, the edge band "
                    "(edge_gap_m, edge_distance_exponent), the emitter baseline and, from scenes with colour frames, "
                    "the visible-albedo -> 850 nm curve (ir_floor, ir_ceiling, ir_gamma) to real depth + IR frames; "
                    "write "
                    "DIR/params.yaml (sensor: {name, params_file}), report.json (with the parameters the frames "
                    "cannot identify and why) and PNGs.")
    p.add_argument("captures", help="folder of scenes: *depth*.png (uint16 mm), *ir*.png, optional *color*.png, "
                                    "calibration JSON")
    p.add_argument("--sensor", required=True, help="sensor model (the depth mode of the captures)")
    p.add_argument("--out", required=True, metavar="DIR")
    p.add_argument("--calibration", default=None, help="device calibration JSON (default: found beside the frames)")
    p.add_argument("--ir-counts-per-unit", type=float, default=IR_COUNTS_PER_UNIT,
                   help=f"IR counts per model signal unit (default {IR_COUNTS_PER_UNIT:g}, from the real WFOV frames)")
    p.add_argument("--colour-gamma", type=float, default=fit_ir.COLOUR_GAMMA,
                   help=f"decoding exponent of the colour images (default {fit_ir.COLOUR_GAMMA:g}, sRGB-like; synth's "
                        f"own renders: 2)")
    p.add_argument("--white-level", type=float, default=None,
                   help="linear colour value (0-1, after --colour-gamma) that a visible albedo of 1 reads under the "
                        "capture's light (a known white); without it ir_ceiling is not identifiable")
    p.add_argument("--no-plots", action="store_true")
    p.set_defaults(func=_run)


def _run(args) -> int:
    if not args.ir_counts_per_unit > 0:
        raise SynthError("--ir-counts-per-unit: must be > 0")
    if not 0.1 <= args.colour_gamma <= 10:
        raise SynthError("--colour-gamma: must be between 0.1 and 10")
    if args.white_level is not None and not 0 < args.white_level <= 100:
        raise SynthError("--white-level: must be > 0 (a linear colour value)")
    rep = fit(args.captures, args.sensor, args.out, calibration=args.calibration, counts=args.ir_counts_per_unit,
              plots=not args.no_plots, colour_gamma=args.colour_gamma, white_level=args.white_level)
    print(f"wrote {args.out}/params.yaml ({', '.join(f'{k} {v}' for k, v in rep['fitted'].items() if k != 'calibration_file')})")
    return 0
