"""Calibration-target report for a depth sensor model: planes and edges through the real pipeline.

Targets are plain :mod:`synth.scene` frames (textureless planes/plates with a set 850 nm
reflectivity) rendered with the raster backend. Each target's clean views are rendered once
(the renderer is deterministic); what repeats is the sensor: time-of-flight noise and the
depth -> colour transformation, with a fresh generator per repetition. For speed the repeated
part runs on the depth pixels that map into the measured colour region (plus a margin wider
than every local filter), which gives the same numbers as a full frame; one full
``sensor.simulate`` per target is kept for the example images.
"""

from __future__ import annotations

import json
import time
import warnings
from pathlib import Path

import numpy as np

from synth.pipeline import render_depth_view
from synth.errors import SynthError
from synth.scene import Environment, FrameScene, Light, Material, Surface
from synth.sensors import CleanFrame, create_sensor
from synth.camera import AZURE_KINECT_720P, CameraModel, Distorter

DISTANCES = (0.5, 0.7, 1.0, 1.5, 2.0, 3.0, 3.5, 4.5)
REFLECTIVITIES = (0.15, 0.5, 0.95)
INCIDENCES = (30, 60, 75)
EDGES = ((1.0, 3.0), (1.0, 1.05))


def colour_camera(width: int = 1280) -> CameraModel:
    cam = CameraModel(**AZURE_KINECT_720P)
    return cam if width == cam.width else cam.resized(width, int(round(width * cam.height / cam.width)))


def _surface(name, T_colour_depth, centre_d, normal_d, size, reflectivity) -> tuple[Surface, tuple]:
    z = np.asarray(normal_d, float)
    z /= np.linalg.norm(z)
    y = np.array([0.0, 1.0, 0.0]) - z * z[1]
    y /= np.linalg.norm(y)
    x = np.cross(y, z)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, y, z], 1)
    T[:3, 3] = centre_d
    T_wc = T_colour_depth @ T
    s = Surface(name, T_wc, size, None, material=Material(roughness=1.0, specular=0.0,
                                                          reflectivity_ir=float(reflectivity)))
    return s, (T_wc[:3, 2].copy(), T_wc[:3, 3].copy())     # plane (normal, point) in the colour frame


def _scene(cam: CameraModel, surfaces) -> FrameScene:
    return FrameScene(0, 0, 0, cam, np.eye(4), (), tuple(surfaces),
                      (Light((0.0, 0.0, 1.0), (1.0, 1.0, 1.0), 1.0),), Environment(None, ambient=0.25))


def plane_target(cam, T_cd, distance, incidence_deg, reflectivity):
    a = np.radians(incidence_deg)
    s, plane = _surface("plane", T_cd, (0.0, 0.0, distance), (np.sin(a), 0.0, -np.cos(a)),
                        (8.0 * distance, 8.0 * distance), reflectivity)
    return _scene(cam, [s]), plane


def edge_target(cam, T_cd, fg, bg, reflectivity=0.5, width=0.4):
    plate, p_fg = _surface("plate", T_cd, (-width / 2, 0.0, fg), (0, 0, -1), (width, width), reflectivity)
    wall, p_bg = _surface("wall", T_cd, (0.0, 0.0, bg), (0, 0, -1), (8.0 * bg, 8.0 * bg), reflectivity)
    return _scene(cam, [plate, wall]), _scene(cam, [wall]), p_fg, p_bg


def clean_frame(scene: FrameScene, renderer) -> CleanFrame:
    cam = scene.camera
    dist = Distorter(cam)
    out = renderer.render(scene, cam.render_camera())
    return CleanFrame(dist.colour(out.rgb), dist.nearest(out.depth), dist.nearest(out.ids))


def plane_depth(cam: CameraModel, plane, us: np.ndarray, vs: np.ndarray) -> np.ndarray:
    """Exact colour-camera Z of a plane at (distorted) pixels."""
    n, p0 = plane
    x, y = cam.undistort_normalized((us - cam.cx) / cam.fx, (vs - cam.cy) / cam.fy)
    x, y = x.reshape(us.shape), y.reshape(us.shape)
    return (n @ p0) / (n[0] * x + n[1] * y + n[2])


class _Repeater:
    """The sensor's noise + transform restricted to the depth pixels that land in a colour box."""

    def __init__(self, sensor, view, cam, renderer, box):
        from synth.sensors.tof import crop
        from synth.sensors.transform import DepthToColour
        v0, v1, u0, u1 = box
        verts, valid = sensor.transform_for(cam, renderer.gl_context()).vertices(view.Z)
        g = sensor.geometry
        uv = verts.reshape(g.camera.height, g.camera.width, 3)
        m = 4
        hit = valid & (uv[..., 0] >= u0 - m) & (uv[..., 0] < u1 + m) & (uv[..., 1] >= v0 - m) & (uv[..., 1] < v1 + m)
        rows, cols = np.nonzero(hit)
        if len(rows) == 0:
            rows, cols = np.array([0, 1]), np.array([0, 1])
        pad = max(int(sensor.tof.multipath_window) + 3,
                  int(sensor.tof.multipath_window) * int(sensor.tof.multipath_scale_ratio) // 2 + 4)
        H, W = g.camera.height, g.camera.width
        self.r0, self.r1 = max(rows.min() - pad, 0), min(rows.max() + pad + 1, H)
        self.c0, self.c1 = max(cols.min() - pad, 0), min(cols.max() + pad + 1, W)
        s = self.window = (slice(self.r0, self.r1), slice(self.c0, self.c1))
        self.pad = pad
        self.geom = crop(g, self.r0, self.r1, self.c0, self.c1)
        self.Z, self.N, self.ir = view.Z[s], view.normals[s], view.ir[s]
        self.sensor = sensor
        self.tr = DepthToColour(self.geom.rays, sensor.R, sensor.t, cam, ctx=renderer.gl_context())
        self.box = box

    def __call__(self, rng) -> tuple[np.ndarray, np.ndarray]:
        """One repetition: (colour-box depth, depth-camera window depth), mm, NaN = invalid."""
        from synth.sensors.tof import simulate_tof
        tof = simulate_tof(self.geom, self.Z, self.N, self.ir, self.sensor.tof, rng)
        zc = self.tr(tof.depth_m)
        v0, v1, u0, u1 = self.box
        mm = np.rint(zc[v0:v1, u0:u1] * 1000.0)
        native = np.rint(tof.depth_m * 1000.0)
        return np.where(mm > 0, mm, np.nan), np.where(native > 0, native, np.nan)

    def close(self):
        self.tr.release()


def _stats(stack: np.ndarray, truth_mm: np.ndarray) -> dict:
    valid = np.isfinite(stack)
    n = valid.sum(0)
    vf = float(valid.mean())
    out = {"valid_fraction": round(vf, 5), "std_mm": None, "bias_mm": None}
    enough = n >= max(2, stack.shape[0] // 2)
    if enough.sum() >= 10:
        with np.errstate(all="ignore"), warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            std = np.nanstd(stack, axis=0, ddof=1)
            mean = np.nanmean(stack, axis=0)
        out["std_mm"] = round(float(np.mean(std[enough])), 4)
        out["bias_mm"] = round(float(np.mean((mean - truth_mm)[enough])), 4)
    return out


def _edge_stats(stack: np.ndarray, fg: np.ndarray, z_fg: np.ndarray, z_bg: np.ndarray, inside: np.ndarray) -> dict:
    """Silhouette-band statistics of repeated depth images (mm, NaN = invalid).

    The band is the foreground's 1-px inner silhouette (4-neighbourhood) within ``inside``.
    A valid band pixel is flying when it lies more than 3 sigma from both surfaces *as measured*:
    exact depth plus that surface's mean bias, sigma its mean temporal std (each over its pixels
    at least 4 px from the silhouette; sigma at least 1 mm, the quantisation step).
    """
    ring = fg & ~(np.roll(fg, 1, 1) & np.roll(fg, -1, 1) & np.roll(fg, 1, 0) & np.roll(fg, -1, 0)) & inside
    with np.errstate(all="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)   # all-invalid pixels: NaN, on purpose
        std = np.nanstd(stack, axis=0, ddof=1)
        err = np.nanmean(stack, axis=0)
    surf = {}
    for name, m, z in (("fg", fg & ~cv2_dilate(~fg, 4) & inside, z_fg), ("bg", ~fg & ~cv2_dilate(fg, 4) & inside, z_bg)):
        ok = m & np.isfinite(std)
        surf[name] = (max(float(np.mean(std[ok])), 1.0), float(np.mean((err - z)[ok]))) if ok.any() else (1.0, 0.0)
    (s_fg, b_fg), (s_bg, b_bg) = surf["fg"], surf["bg"]
    band = stack[:, ring]
    bv = np.isfinite(band)
    far = (np.abs(band - (z_fg[ring] + b_fg)) > 3 * s_fg) & (np.abs(band - (z_bg[ring] + b_bg)) > 3 * s_bg) & bv
    return {"band_invalid_fraction": round(float(1 - bv.mean()), 5) if bv.size else None,
            "flying_fraction": round(float(far.sum() / max(bv.sum(), 1)), 5),
            "band_pixels": int(ring.sum()), "sigma_fg_mm": round(s_fg, 3), "sigma_bg_mm": round(s_bg, 3),
            "bias_fg_mm": round(b_fg, 3), "bias_bg_mm": round(b_bg, 3)}


def _box(cam, centre_uv, half):
    u, v = int(round(centre_uv[0])), int(round(centre_uv[1]))
    return (max(v - half, 0), min(v + half, cam.height), max(u - half, 0), min(u + half, cam.width))


def run_report(sensor_name: str, out_dir: str | Path | None = None, *, width: int = 1280, reps: int = 50,
               params: dict | None = None, plots: bool = True, seed: int = 0, renderer=None,
               distances=DISTANCES, reflectivities=REFLECTIVITIES, incidences=INCIDENCES, edges=EDGES) -> dict:
    from synth.render import create_renderer
    sensor = create_sensor(sensor_name, **(params or {}))
    if not hasattr(sensor, "depth_view"):
        raise SynthError(f"sensor-report: {sensor_name!r} has no depth camera of its own to characterise")
    if reps < 2:
        raise SynthError("sensor-report: --reps must be at least 2")
    own = renderer is None
    renderer = renderer or create_renderer("raster")
    cam = colour_camera(width)
    T_cd = sensor.T_colour_depth
    half = max(6, width // 40)
    t0 = time.perf_counter()
    report = {"sensor": sensor_name, "colour_camera": cam.to_json(), "repetitions": reps, "planes": [], "edges": []}
    examples = {}
    targets = [(d, r, 0) for d in distances for r in reflectivities] + [(1.0, 0.5, a) for a in incidences]
    for k, (d, r, a) in enumerate(targets):
        scene, plane = plane_target(cam, T_cd, d, a, r)
        view = render_depth_view(sensor, scene, renderer)
        centre = cam.project((T_cd @ np.array([0.0, 0.0, d, 1.0]))[None, :3])[0]
        box = _box(cam, centre, half)
        rep = _Repeater(sensor, view, cam, renderer, box)
        stack = np.stack([rep(np.random.default_rng([seed, k, i]))[0] for i in range(reps)])
        rep.close()
        vv, uu = np.mgrid[box[0]:box[1], box[2]:box[3]].astype(np.float64)
        truth = plane_depth(cam, plane, uu, vv) * 1000.0
        report["planes"].append({"distance_m": d, "reflectivity": r, "incidence_deg": a} | _stats(stack, truth))
        if plots and a == 0 and r == 0.5 and d in (1.0, 3.0, 4.5) or (plots and a == 75):
            clean = clean_frame(scene, renderer)
            examples[f"plane_{d}m_r{r}_inc{a}"] = sensor.process(scene, clean, view, np.random.default_rng([seed, k]),
                                                                 np.random.default_rng([seed, k, 1]), rgb=False,
                                                                 gl_context=renderer.gl_context()).depth_mm
    for k, (fg, bg) in enumerate(edges):
        scene, scene_bg, p_fg, p_bg = edge_target(cam, T_cd, fg, bg)
        view = render_depth_view(sensor, scene, renderer)
        view_bg = render_depth_view(sensor, scene_bg, renderer)
        clean = clean_frame(scene, renderer)
        clean_bg = clean_frame(scene_bg, renderer)
        centre = cam.project((T_cd @ np.array([0.0, 0.0, fg, 1.0]))[None, :3])[0]
        box = _box(cam, centre, 2 * half)
        rep = _Repeater(sensor, view, cam, renderer, box)
        runs = [rep(np.random.default_rng([seed, 1000 + k, i])) for i in range(reps)]
        rep.close()
        colour_stack = np.stack([c for c, _ in runs])
        depth_stack = np.stack([d for _, d in runs])
        # depth camera's own image: the sensor's output before the SDK transform (edges are planes
        # at constant depth-camera Z, so the clean views hold the exact truth)
        zf, zb = view.Z[rep.window] * 1000.0, view_bg.Z[rep.window] * 1000.0
        fm_d = (zf > 0) & (zf < zb - 1.0)
        inside = np.zeros_like(fm_d)
        inside[rep.pad:-rep.pad, rep.pad:-rep.pad] = True
        native = _edge_stats(depth_stack, fm_d, zf, zb, inside)
        # colour image: the delivered, colour-aligned depth (SDK triangles across kept edges)
        v0, v1, u0, u1 = box
        fm = ((clean.depth > 0) & (clean.depth < clean_bg.depth - 1e-3))[v0:v1, u0:u1]
        vv, uu = np.mgrid[v0:v1, u0:u1].astype(np.float64)
        inside = np.ones_like(fm)
        inside[[0, -1], :] = inside[:, [0, -1]] = False
        colour = _edge_stats(colour_stack, fm, plane_depth(cam, p_fg, uu, vv) * 1000.0,
                             plane_depth(cam, p_bg, uu, vv) * 1000.0, inside)
        row = (v1 - v0) // 2
        valid = np.isfinite(colour_stack[:, row])
        with np.errstate(all="ignore"), warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)   # all-invalid pixels: NaN, on purpose
            row_mean = np.nanmean(np.where(valid, colour_stack[:, row], np.nan), 0)
        report["edges"].append({
            "foreground_m": fg, "background_m": bg, **colour, "depth_camera_image": native,
            "profile": {"u": list(range(u0, u1)),
                        "valid_fraction": np.round(valid.mean(0), 4).tolist(),
                        "mean_mm": [None if not np.isfinite(x) else round(float(x), 2) for x in row_mean]
                        if valid.any() else [],
                        "foreground": [bool(x) for x in fm[row]]},
        })
        if plots:
            examples[f"edge_{fg}m_{bg}m"] = sensor.process(scene, clean, view, np.random.default_rng([seed, 7]),
                                                           np.random.default_rng([seed, 8]), rgb=False,
                                                           gl_context=renderer.gl_context()).depth_mm
    report["seconds"] = round(time.perf_counter() - t0, 2)
    if own:
        renderer.close()
    if out_dir is not None:
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        (out / "report.json").write_text(json.dumps(report, indent=1))
        if plots:
            write_plots(report, examples, out)
    return report


def cv2_dilate(mask: np.ndarray, r: int) -> np.ndarray:
    import cv2
    return cv2.dilate(mask.astype(np.uint8), np.ones((2 * r + 1, 2 * r + 1), np.uint8)).astype(bool)


def write_plots(report: dict, examples: dict, out: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    planes = [p for p in report["planes"] if p["incidence_deg"] == 0]
    refls = sorted({p["reflectivity"] for p in planes})
    d_env = np.linspace(0.5, 3.5, 20)
    fig, ax = plt.subplots(1, 2, figsize=(11, 4))
    for r in refls:
        pts = [(p["distance_m"], p["std_mm"], p["bias_mm"]) for p in planes if p["reflectivity"] == r and p["std_mm"] is not None]
        if pts:
            d, s, b = zip(*pts)
            ax[0].plot(d, s, "o-", label=f"reflectivity {r}")
            ax[1].plot(d, b, "o-", label=f"reflectivity {r}")
    ax[0].axhline(17, color="k", ls="--", label="spec: random error <= 17 mm")
    ax[0].set(xlabel="distance (m)", ylabel="temporal std (mm)", title="Random error")
    ax[1].plot(d_env, 11 + 1000 * 0.001 * d_env, "k--", label="spec: < 11 mm + 0.1 % of distance")
    ax[1].plot(d_env, -(11 + 1000 * 0.001 * d_env), "k--")
    ax[1].set(xlabel="distance (m)", ylabel="bias (mm)", title="Systematic error")
    for a in ax:
        a.axvspan(0.5, 3.5, color="0.93", zorder=-1)
        a.legend(fontsize=7)
    fig.suptitle(report["sensor"])
    fig.tight_layout()
    fig.savefig(out / "noise_vs_distance.png", dpi=110)
    plt.close(fig)

    fig, ax = plt.subplots(1, 2, figsize=(11, 4))
    for d in sorted({p["distance_m"] for p in planes}):
        pts = [(p["reflectivity"], 1 - p["valid_fraction"]) for p in planes if p["distance_m"] == d]
        r, inv = zip(*pts)
        ax[0].plot(r, inv, "o-", label=f"{d} m")
    ax[0].set(xlabel="reflectivity at 850 nm", ylabel="invalid fraction", title="Invalid vs reflectivity (head-on)")
    ax[0].legend(fontsize=7, ncol=2)
    inc = sorted([p for p in report["planes"] if p["distance_m"] == 1.0 and p["reflectivity"] == 0.5],
                 key=lambda p: p["incidence_deg"])
    ax[1].plot([p["incidence_deg"] for p in inc], [1 - p["valid_fraction"] for p in inc], "o-", label="invalid fraction")
    ax2 = ax[1].twinx()
    ax2.plot([p["incidence_deg"] for p in inc], [p["std_mm"] or np.nan for p in inc], "s--", color="C1", label="std (mm)")
    ax[1].set(xlabel="incidence (deg)", ylabel="invalid fraction", title="1 m, reflectivity 0.5")
    ax2.set_ylabel("std (mm)")
    fig.tight_layout()
    fig.savefig(out / "invalid_vs_reflectivity_incidence.png", dpi=110)
    plt.close(fig)

    fig, ax = plt.subplots(len(report["edges"]), 1, figsize=(8, 3.2 * len(report["edges"])), squeeze=False)
    for a, e in zip(ax[:, 0], report["edges"]):
        pr = e["profile"]
        if pr["mean_mm"]:
            a.plot(pr["u"], [np.nan if m is None else m for m in pr["mean_mm"]], ".-", label="mean depth (mm)")
        a.set(xlabel="colour column u", ylabel="depth (mm)",
              title=f"edge {e['foreground_m']} m before {e['background_m']} m: band invalid "
                    f"{e['band_invalid_fraction']:.2f}, flying {e['flying_fraction']:.3f} (depth camera's image: "
                    f"{e['depth_camera_image']['band_invalid_fraction']:.2f}, "
                    f"{e['depth_camera_image']['flying_fraction']:.3f})")
        b = a.twinx()
        b.plot(pr["u"], pr["valid_fraction"], color="C2", label="valid fraction")
        b.fill_between(pr["u"], 0, [0.1 if f else 0 for f in pr["foreground"]], color="C3", alpha=0.3, label="foreground (truth)")
        b.set_ylim(0, 1.05)
        b.set_ylabel("valid fraction")
    fig.tight_layout()
    fig.savefig(out / "edge_profiles.png", dpi=110)
    plt.close(fig)

    if examples:
        n = len(examples)
        cols = 3
        rows = (n + cols - 1) // cols
        fig, ax = plt.subplots(rows, cols, figsize=(4.2 * cols, 2.7 * rows), squeeze=False)
        for a in ax.ravel():
            a.axis("off")
        for a, (name, img) in zip(ax.ravel(), examples.items()):
            v = img[img > 0]
            lo, hi = (np.percentile(v, 1), np.percentile(v, 99)) if len(v) else (0, 1)
            a.imshow(np.where(img > 0, img, np.nan), cmap="turbo", vmin=lo, vmax=max(hi, lo + 1))
            a.set_title(f"{name} (white: no depth)", fontsize=8)
        fig.tight_layout()
        fig.savefig(out / "example_depth.png", dpi=100)
        plt.close(fig)
