"""`synth sensor-fit`: the visible-albedo -> 850 nm reflectivity curve (``ir_floor``, ``ir_ceiling``,
``ir_gamma``) from scenes whose capture holds colour frames beside depth and IR.

The curve maps a material's mean linear visible albedo ``a`` to its 850 nm reflectivity,
``r = ir_floor + (ir_ceiling - ir_floor) a^ir_gamma`` (:class:`synth.scene.IRCurve`; the depth
camera's IR pass applies it). Per pixel of the depth camera:

- IR reflectivity ``r`` from the IR image: ``S = IR / --ir-counts-per-unit`` and the model's own
  signal law inverted (``S = G r cos(incidence) / Z^2 cos(ray)^(2 + vignetting)``, the twin's
  reflectivity), with normals of the (lightly smoothed) median depth;
- visible albedo from the colour image registered to the depth camera with the device calibration:
  each depth pixel's point is moved into the colour camera (``R_colour_depth``, ``t``) and projected
  with the colour camera's model (its distortion included; intrinsics from the calibration's
  colour camera at the colour image's resolution); it is kept only where the colour camera sees
  that point (its depth -> colour transformed depth, :mod:`synth.sensors.transform`, agrees), so
  the parallax of the two cameras never pairs a foreground colour with a background IR. The colour
  is linearised with ``--colour-gamma`` (default 2.2, the usual approximation of the colour
  camera's sRGB encoding; synth's own renders encode with 2.0) and averaged over the channels.

**Illumination assumption.** The colour frames of a scene see it under one unknown light that is
uniform over the surfaces used (the same irradiance on every patch: no shadows, no strong
shading differences, no specular highlights; highlights and clipped pixels are dropped). The
linear colour is then ``W_k a`` with one unknown scale ``W_k`` per scene (light x exposure x gain).
``ir_floor`` and ``ir_gamma`` do not depend on it and are shared; each scene gets its own scale
``s_k = (ir_ceiling - f) W_k^-gamma`` (``r = f + s_k c^gamma``). ``ir_ceiling`` trades off against
the scale, so it is fitted only with the anchor ``--white-level W`` (the linear colour value that a
visible albedo of 1 reads under the capture's light, e.g. from a known white card; one light for
all colour scenes, one scale); without it it stays default and report.json names it.
The colour-to-IR scale also assumes ``--ir-counts-per-unit`` is right for the device.

Only pixels inside uniform regions (a 7x7 window of both the registered colour and the IR
reflectivity is flat) and away from depth edges, well above the validity threshold and below
saturation, seen at incidence below 60 deg, enter. They are binned by albedo (0.1 decades), and the
curve is a robust least-squares fit (``scipy.optimize.least_squares``, soft-L1 loss, residuals in
log reflectivity) to the bins' medians. A parameter is identifiable when its standard error
(from the fit's Jacobian and residual scatter) is small (``ir_floor`` < 0.02, ``ir_gamma`` and
``ir_ceiling`` < 10 %), not at a bound, and the bins span enough albedo levels; with too few
levels (fewer than the scales + 3) ``ir_gamma`` is kept at its default and the rest refitted.
Everything not identifiable keeps its default and is named with the reason (no colour frames, no
colour intrinsics, misregistered colour, too few albedo levels, standard error too large, no white
level).
"""

from __future__ import annotations

import re
from pathlib import Path

import cv2
import numpy as np

from synth.errors import SynthError
from synth.scene import DEFAULT_IR_CURVE, IRCurve

COLOUR_GAMMA = 2.2
CURVE = ("ir_floor", "ir_ceiling", "ir_gamma")
UNIFORM_RADIUS = 3           # half size of the flatness window (px)
BIN_DECADES = 0.1
MIN_BIN_PX = 20
SE_FLOOR = 0.02              # standard-error limits of identifiability
SE_REL = 0.10
NO_COLOUR = "no colour frames"
MIN_REGISTERED_CORRELATION = 0.5   # below it (log colour vs log IR reflectivity) a scene's colour is not used
MISREGISTERED_PX = 2         # a best colour/IR match this far (px) from the registration rejects the scene


# --- reading -------------------------------------------------------------------------------------
def is_colour(p: Path) -> bool:
    return re.search(r"(^|[_\-.])(colou?r|rgb)", p.stem.lower()) is not None


def _key(p: Path) -> str:
    return re.sub(r"(depth|ir|colou?r|rgb)(8|16)?", "", p.stem.lower())


def colour_for(depths: list[Path], colours: list[Path]) -> list[Path | None]:
    """The colour image of each depth image: in sorted order when there are as many, else by name
    (the name without its depth / ir / colour token: ``collect_depth16-0`` <-> ``collect_color-0``)."""
    if len(colours) == len(depths):
        return list(colours)
    keys = {_key(c): c for c in colours}
    return [keys.get(_key(d)) for d in depths]


def read_colour(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None or img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] not in (3, 4):
        raise SynthError(f"{path}: expected an 8-bit colour image (RGB PNG or JPEG)")
    return np.ascontiguousarray(img[..., 2::-1])          # BGR(A) -> RGB


# --- per-pixel reflectivity and albedo ----------------------------------------------------------------
def reflectivity_from_signal(sensor, Z: np.ndarray, n: np.ndarray, S: np.ndarray) -> np.ndarray:
    """The model's signal law inverted: 850 nm reflectivity of each pixel from its returned signal
    ``S`` (model units), depth ``Z`` (m) and camera-frame normals ``n`` (0 where Z is 0)."""
    g, tp = sensor.geometry, sensor.tof
    cosi = np.abs(np.sum(n * g.unit, -1))
    iz = np.where(Z > 0, 1.0 / np.maximum(Z, 1e-6), 0)
    sgeom = tp.gain * g.cos_ray ** 2 * g.cos_ray ** tp.vignetting
    refl = S / np.maximum(np.maximum(cosi, 0.05) * iz * iz * sgeom, 1e-9)
    return np.where(Z > 0, refl, 0).astype(np.float32)


def smooth_normals(sensor, Z: np.ndarray, sigma: float = 2.0) -> np.ndarray:
    """Normals of Z smoothed over its valid pixels (normalised Gaussian convolution): real depth noise
    is of the order of the pixel spacing at close range, which makes raw central differences noisy."""
    from synth.sensors.azure_kinect import point_normals
    have = (Z > 0).astype(np.float32)
    num = cv2.GaussianBlur(Z.astype(np.float32), (0, 0), sigma)
    den = cv2.GaussianBlur(have, (0, 0), sigma)
    Zs = np.where(Z > 0, num / np.maximum(den, 1e-6), 0).astype(np.float32)
    n = point_normals(sensor.geometry.rays * Zs[..., None])
    n[Z <= 0] = 0
    n[~np.isfinite(n)] = 0
    return n.astype(np.float32)


def register_colour(sensor, calibration: str, Z: np.ndarray, rgb_lin: np.ndarray):
    """The linear colour (H, W, 3) of each depth pixel (NaN where the colour camera does not see
    that point), and the colour camera used (None: the calibration has no colour intrinsics)."""
    from synth.sensors.calibration import load_calibration
    from synth.sensors.transform import DepthToColour
    h, w = rgb_lin.shape[:2]
    cam = load_calibration(calibration).colour_camera(w, h)
    H, W = Z.shape
    out = np.full((H, W, 3), np.nan, np.float32)
    if cam is None:
        return out, None
    g = sensor.geometry
    have = (Z > 0) & g.mask
    P = g.rays[have] * Z[have, None]
    Pc = P @ np.asarray(sensor.R, float).T + np.asarray(sensor.t, float)
    front = Pc[:, 2] > 1e-3
    uv = np.full((len(Pc), 2), -1e6)
    uv[front] = cam.project(Pc[front])
    ui, vi = np.rint(uv[:, 0]).astype(np.int64), np.rint(uv[:, 1]).astype(np.int64)
    inside = front & (ui >= 0) & (ui < w) & (vi >= 0) & (vi < h)
    zc = DepthToColour(g.rays, sensor.R, sensor.t, cam)(np.where(have, Z, 0).astype(np.float32))
    zseen = np.zeros(len(Pc))
    zseen[inside] = zc[vi[inside], ui[inside]]
    seen = inside & (zseen > 0) & (np.abs(zseen - Pc[:, 2]) < 0.005 + 0.01 * Pc[:, 2])
    mx = np.full((H, W), -1.0, np.float32)
    my = np.full((H, W), -1.0, np.float32)
    ys, xs = np.nonzero(have)
    mx[ys[seen], xs[seen]] = uv[seen, 0]
    my[ys[seen], xs[seen]] = uv[seen, 1]
    col = cv2.remap(rgb_lin.astype(np.float32), mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                    borderValue=(np.nan, np.nan, np.nan))
    ok = np.zeros((H, W), bool)
    ok[ys[seen], xs[seen]] = True
    out[ok] = col[ok]
    return out, cam


def _flat(img: np.ndarray, ok: np.ndarray, rel: float, absolute: float) -> np.ndarray:
    """Pixels whose (2r+1)^2 window lies inside ``ok`` and varies by at most rel x max + absolute."""
    k = np.ones((2 * UNIFORM_RADIUS + 1,) * 2, np.uint8)
    v = np.where(ok, img, 0).astype(np.float32)
    hi = cv2.dilate(v, k)
    lo = cv2.erode(np.where(ok, img, 1e9).astype(np.float32), k)
    inner = cv2.erode(ok.astype(np.uint8), k).astype(bool)
    return inner & (hi - lo <= rel * hi + absolute)


def curve_points(sensor, calibration: str, depth: np.ndarray, ir: np.ndarray, colours: list[np.ndarray],
                 counts: float, thr: float, sat: float | None, edge: np.ndarray, colour_gamma: float) -> dict:
    """Per-pixel (linear colour, IR reflectivity) of one scene's usable pixels, with the counts of
    what was dropped and a registration check (the shift that best lines the colour up with the IR)."""
    from synth.calibrate.fit_edges import _median_depth
    g = sensor.geometry
    med = _median_depth(depth, every_frame=True)
    Z = np.where(np.isfinite(med), med, 0).astype(np.float32) / 1000.0
    Z[~g.mask] = 0
    S = ir.mean(axis=0) / counts
    n = smooth_normals(sensor, Z)
    refl = reflectivity_from_signal(sensor, Z, n, S)
    lin = np.mean([(c.astype(np.float32) / 255.0) ** colour_gamma for c in colours], axis=0)
    clipped = np.max([c.max(axis=-1) for c in colours], axis=0) >= 250
    lin[clipped] = np.nan                                   # clipped or specular: no albedo
    col, cam = register_colour(sensor, calibration, Z, lin)
    info = {"colour_frames": len(colours), "colour_size": [int(colours[0].shape[1]), int(colours[0].shape[0])]}
    if cam is None:
        info["note"] = "the calibration has no colour camera intrinsics"
        return info | {"albedo": np.zeros(0), "reflectivity": np.zeros(0)}
    grey = np.full(Z.shape, np.nan)
    have = np.isfinite(col).all(axis=-1)
    grey[have] = col[have].mean(axis=-1)
    seen = np.isfinite(grey) & (Z > 0)
    cosi = np.abs(np.sum(n * g.unit, -1))
    good = seen & ~edge & (S > 4 * thr) & (cosi > 0.5)
    if sat:
        good &= S < 0.8 * sat
    # flat in the registered colour (in its encoded values: noise is about even there) and in the IR
    enc = np.where(seen, np.maximum(grey, 0), 0) ** (1.0 / colour_gamma)
    flat = _flat(enc, seen, 0.08, 3.0 / 255.0) & _flat(refl, (Z > 0) & (S > 2 * thr), 0.15, 0.0)
    use = good & flat & (grey > 0)
    reg = _registration(np.log(np.maximum(grey, 1e-6)), np.log(np.maximum(refl, 1e-6)), good & (grey > 0))
    info.update(seen_px=int(seen.sum()), usable_px=int((good & (grey > 0)).sum()), flat_px=int(use.sum()),
                registration=reg)
    if reg["correlation"] is not None and max(map(abs, reg["best_shift_px"])) >= MISREGISTERED_PX and \
            reg["best_correlation"] > reg["correlation"] + 0.05:
        info["note"] = (f"colour and IR misregistered: they match best shifted by {reg['best_shift_px']} px "
                        f"(correlation {reg['best_correlation']:.2f} against {reg['correlation']:.2f} as registered), "
                        f"so the calibration does not line up these frames' cameras; the scene's colour is not used")
        use[:] = False
    elif reg["correlation"] is not None and reg["correlation"] < MIN_REGISTERED_CORRELATION:
        info["note"] = (f"colour and IR correlate only {reg['correlation']:.2f} as registered (< "
                        f"{MIN_REGISTERED_CORRELATION}): the colour does not follow the IR reflectivity here "
                        f"(misregistered cameras, uneven light, or materials unlike at 850 nm); the scene's colour "
                        f"is not used")
        use[:] = False
    return info | {"albedo": grey[use].astype(np.float64), "reflectivity": refl[use].astype(np.float64)}


def _registration(a: np.ndarray, b: np.ndarray, ok: np.ndarray, r: int = 8) -> dict:
    """Correlation of log colour and log IR reflectivity at the registration and shifted by up to
    r px (a 2-px grid, then the best one's neighbours): a best shift away from (0, 0) says the
    calibration does not line the two cameras up."""
    H, W = a.shape

    def corr(dx, dy):
        sa = a[r + dy:H - r + dy, r + dx:W - r + dx]
        m = ok[r + dy:H - r + dy, r + dx:W - r + dx] & ok[r:H - r, r:W - r]
        if m.sum() < 200:
            return -2.0
        return float(np.corrcoef(sa[m], b[r:H - r, r:W - r][m])[0, 1])

    seen = {(dx, dy): corr(dx, dy) for dy in range(-r, r + 1, 2) for dx in range(-r, r + 1, 2)}
    bx, by = max(seen, key=seen.get)
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            if abs(bx + dx) <= r and abs(by + dy) <= r and (bx + dx, by + dy) not in seen:
                seen[bx + dx, by + dy] = corr(bx + dx, by + dy)
    (bx, by), best = max(seen.items(), key=lambda kv: kv[1])
    at0 = seen[0, 0]
    return {"correlation": None if at0 < -1 else round(at0, 4), "best_correlation": round(best, 4),
            "best_shift_px": [bx, by]}


# --- the curve -------------------------------------------------------------------------------------
def bins(a: np.ndarray, r: np.ndarray) -> dict:
    """Median colour and reflectivity per 0.1-decade bin of colour (bins with >= 20 pixels)."""
    la = np.log10(a)
    edges = np.arange(np.floor(la.min() / BIN_DECADES) * BIN_DECADES, la.max() + BIN_DECADES, BIN_DECADES)
    idx = np.digitize(la, edges)
    out = {"albedo": [], "reflectivity": [], "pixels": []}
    for k in np.unique(idx):
        m = idx == k
        if m.sum() >= MIN_BIN_PX:
            out["albedo"].append(float(np.median(a[m])))
            out["reflectivity"].append(float(np.median(r[m])))
            out["pixels"].append(int(m.sum()))
    return out


def fit_curve(groups: list[tuple[np.ndarray, np.ndarray]], white: float | None,
              default: IRCurve = DEFAULT_IR_CURVE, notes: list[str] = ()) -> dict:
    """Robust least squares of ``r = f + s_k c^gamma`` to the binned (colour, reflectivity) medians
    of each scene k (c: linear colour / white level, the albedo when the white level is known).
    Without a white level every scene has a scale ``s_k`` of its own (its own light and exposure,
    e.g. auto exposure) and ``f``, ``gamma`` are shared; with it one light, one ``s`` and
    ``ir_ceiling = f + s``. Returns the identifiable parameters under ``fitted``, the others under
    ``not_identifiable`` with the reason."""
    from scipy.optimize import least_squares
    scale = white if white else 1.0
    empty = {"albedo": [], "reflectivity": [], "pixels": []}
    gb = [bins(a / scale, r) if len(a) else empty for a, r in groups]
    out = {"bins": [{k: [round(v, 6) for v in vals] for k, vals in b.items()} for b in gb], "fitted": {},
           "not_identifiable": {}, "white_level": white}
    tail = "".join(f"; {n}" for n in notes)
    if not any(len(a) for a, _ in groups):
        out["not_identifiable"] = {k: "no usable colour pixels" + tail for k in CURVE}
        return out
    # without a common light a scene with a single level only gives its own scale
    used = [k for k, b in enumerate(gb) if len(b["albedo"]) >= (1 if white else 2)]
    x = np.concatenate([gb[k]["albedo"] for k in used]) if used else np.zeros(0)
    y = np.concatenate([gb[k]["reflectivity"] for k in used]) if used else np.zeros(0)
    grp = np.concatenate([np.full(len(gb[k]["albedo"]), j) for j, k in enumerate(used)]).astype(int) if used else \
        np.zeros(0, int)
    K = 1 if white else len(used)
    if white:
        grp[:] = 0
    spans = [float(np.log10(max(gb[k]["albedo"]) / min(gb[k]["albedo"]))) for k in used] if used else [0.0]
    span = max(spans) if white is None else (float(np.log10(x.max() / x.min())) if len(x) else 0.0)
    out["albedo_span_decades"] = round(span, 3)
    n = len(x)
    if n < K + 1 or span < 0.3:
        why = f"{n} albedo level(s) of >= {MIN_BIN_PX} usable pixels spanning {span:.2f} decades" + \
              ("" if white else " within a scene") + " (needs 2+ levels over 0.3 decades)" + tail
        out["not_identifiable"] = {k: why for k in CURVE}
        return out
    fit_gamma = n >= K + 3
    g0 = default.gamma

    def model(th):
        gm = th[1] if fit_gamma else g0
        return th[0] + th[1 + fit_gamma:][grp] * x ** gm

    s0 = [max(float(y[grp == j].max() - y.min() * 0.5), 1e-3) for j in range(K)]
    th0 = [max(min(float(y.min()) * 0.5, 0.9), 0.0)] + ([g0] if fit_gamma else []) + s0
    lo = [0.0] + ([0.02] if fit_gamma else []) + [1e-6] * K
    hi = [1.0] + ([10.0] if fit_gamma else []) + [100.0] * K
    res = least_squares(lambda th: np.log(np.maximum(model(th), 1e-9)) - np.log(y), th0, bounds=(lo, hi),
                        loss="soft_l1", f_scale=0.05, x_scale="jac")
    th = res.x
    s2 = float(np.sum(res.fun ** 2) / max(n - len(th), 1))
    try:
        cov = np.linalg.inv(res.jac.T @ res.jac) * max(s2, 1e-12)
    except np.linalg.LinAlgError:
        cov = np.full((len(th), len(th)), np.inf)
    se = np.sqrt(np.maximum(np.diag(cov), 0))
    f = float(th[0])
    gm = float(th[1]) if fit_gamma else g0
    si = 1 + fit_gamma                                  # index of the first scale
    scales = [float(v) for v in th[si:]]
    out.update(scenes_fitted=[int(k) for k in used], curve_scale=[round(v, 6) for v in scales],
               rms_log_residual=round(float(np.sqrt(np.mean(res.fun ** 2))), 5),
               standard_error={"ir_floor": round(float(se[0]), 6),
                               "curve_scale": [round(float(v), 6) for v in se[si:]]})
    levels = f"{n} albedo levels in {K} scene(s)"
    if se[0] < SE_FLOOR and f < 0.999:
        out["fitted"]["ir_floor"] = round(f, 5)
    else:
        out["not_identifiable"]["ir_floor"] = f"standard error {se[0]:.3f} (fitted {f:.3f}) over {levels}"
    if fit_gamma:
        out["standard_error"]["ir_gamma"] = round(float(se[1]), 6)
        if se[1] < SE_REL * gm and 0.021 < gm < 9.99:
            out["fitted"]["ir_gamma"] = round(gm, 5)
        else:
            out["not_identifiable"]["ir_gamma"] = f"standard error {se[1]:.3f} (fitted {gm:.3f}) over {levels}"
    else:
        out["not_identifiable"]["ir_gamma"] = f"only {levels} (the exponent needs 3 more levels than scales): " \
                                              f"kept at {g0}, floor and scale fitted with it"
    if white:
        c = f + scales[0]
        se_c = float(np.sqrt(max(cov[0, 0] + cov[si, si] + 2 * cov[0, si], 0)))
        out["standard_error"]["ir_ceiling"] = round(se_c, 6)
        if c > 1.0:
            out["not_identifiable"]["ir_ceiling"] = f"fitted {c:.3f} > 1: --ir-counts-per-unit or --white-level does " \
                                                    f"not suit these frames"
        elif se_c < SE_REL * c:
            out["fitted"]["ir_ceiling"] = round(c, 5)
        else:
            out["not_identifiable"]["ir_ceiling"] = f"standard error {se_c:.3f} (fitted {c:.3f})"
    else:
        out["not_identifiable"]["ir_ceiling"] = "the colour images' scale (light x exposure x gain) is unknown and " \
            "ir_ceiling trades off against it: pass --white-level (the linear colour of albedo 1 under the capture's " \
            "light) to fit it"
    # sim vs real: the residual of the real bins against the fitted and the default curve (the default
    # with the colour / white level as the albedo)
    out["rms_log_residual_default"] = round(float(np.sqrt(np.mean((np.log(default(x)) - np.log(y)) ** 2))), 5)
    out["curve"] = {"floor": f, "gamma": gm, "scale": scales}
    return out


def no_colour() -> dict:
    return {"bins": [], "fitted": {}, "not_identifiable": {k: NO_COLOUR for k in CURVE}}


def plot(out: Path, res: dict, pts: list[tuple[np.ndarray, np.ndarray]], default: IRCurve = DEFAULT_IR_CURVE) -> None:
    """reflectivity_curve.png: IR reflectivity vs visible albedo - real pixels (a sample), the binned
    medians, the fitted curve and the default curve. Without a white level each scene's colour is
    put on the first fitted scene's scale (``c (s_k / s_0)^(1 / gamma)``)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(6.5, 4.5))
    white = res.get("white_level")
    c = res.get("curve")
    used = res.get("scenes_fitted", [])

    def to_common(k):
        if white:
            return 1.0 / white
        if c is None or k not in used:
            return 1.0
        return (c["scale"][used.index(k)] / c["scale"][0]) ** (1.0 / c["gamma"])

    rng = np.random.default_rng(0)
    xs_all = []
    for k, (a, r) in enumerate(pts):
        if len(a):
            m = to_common(k)
            j = rng.choice(len(a), min(len(a), 4000), replace=False)
            ax.scatter(a[j] * m, r[j], s=2, alpha=0.25, color="0.5", label="real pixels" if k == 0 else None)
        b = res["bins"][k] if k < len(res["bins"]) else {"albedo": []}
        if b["albedo"]:
            xb = np.array(b["albedo"]) * (to_common(k) * (white or 1.0))
            xs_all += list(xb)
            ax.plot(xb, b["reflectivity"], "ko", ms=5, label="real, binned medians" if not ax.lines else None)
    lo, hi = (min(xs_all) / 1.5, max(xs_all) * 1.5) if xs_all else (1e-3, 1.0)
    xs = np.geomspace(lo, min(hi, 1.0) if white else hi, 200)
    if c is not None:
        ax.plot(xs, c["floor"] + c["scale"][0] * xs ** c["gamma"], "r-", label="fitted curve")
    ax.plot(xs, default(np.minimum(xs, 1.0)), "b--", label=f"default curve ({default.floor:g} + "
                                                           f"{default.ceiling - default.floor:g} a^{default.gamma:g})")
    ax.set_xscale("log")
    finish_figure(fig, ax, out / "reflectivity_curve.png", "visible albedo (linear colour / white level)"
                  if white else "linear colour value (albedo x the first scene's unknown light scale)",
                  "850 nm reflectivity (from IR, distance, vignetting)", "IR reflectivity vs visible albedo", 7)


def finish_figure(fig, ax, path: Path, xlabel: str, ylabel: str, title: str, legend_size: int = 6) -> None:
    """Label one report figure's axes, add its legend and write it (90 dpi)."""
    import matplotlib.pyplot as plt
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.legend(fontsize=legend_size)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
