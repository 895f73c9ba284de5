"""Checks that a dataset in the unified layout is geometrically right, the way a DTTD loader
sees it: project each object's ``points.xyz`` with the written pose, intrinsic and distortion
(it must cover the object's label pixels), and back-project depth at label pixels with
``cv2.undistortPoints`` (it must land on the model surface).

Coverage splats each projected point with the radius its spacing implies at its depth:
``ceil(r6 x fx / z)`` pixels, ``r6`` the median distance of a model point to its 6th nearest
neighbour (a random sampling of density rho leaves a point of the surface farther than r6 from
every sample with probability exp(-5.67), 0.3 %; a regular grid of step s has r6 >= s), at least
1 px. Dense samples (the layout's 50,000) splat 1-2 px; YCB-Video's 2,621 vertices a few.

The depth tolerance comes from the dataset's sensor (:mod:`synth.dataset.tolerance`)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial import cKDTree

from synth.dataset.layout import DTTDReader, frame_file
from synth.dataset.tolerance import Tolerance, tolerance_for


def project_points(pts_obj: np.ndarray, T_cam_obj, K, distortion) -> np.ndarray:
    T = np.asarray(T_cam_obj, float)
    rvec, _ = cv2.Rodrigues(T[:3, :3])
    uv, _ = cv2.projectPoints(pts_obj.astype(np.float64), rvec, T[:3, 3], np.asarray(K, float),
                              np.asarray(distortion, float) if len(distortion) else None)
    return uv.reshape(-1, 2)


SPACING_NEIGHBOUR = 6


def point_spacing(pts: np.ndarray) -> float:
    """Median distance (m) of a model point to its 6th nearest neighbour (see the module doc)."""
    pts = np.asarray(pts, float)
    if len(pts) <= SPACING_NEIGHBOUR:
        return float(np.ptp(pts, axis=0).max()) if len(pts) else 0.0
    d, _ = cKDTree(pts).query(pts, k=SPACING_NEIGHBOUR + 1)
    return float(np.median(d[:, SPACING_NEIGHBOUR]))


def splat_radii(pts_obj: np.ndarray, T_cam_obj, fx: float, spacing_m: float) -> np.ndarray:
    """Per point, the splat radius (px, >= 1) its spacing implies at its depth."""
    T = np.asarray(T_cam_obj, float)
    z = pts_obj @ T[2, :3] + T[2, 3]
    return np.maximum(1, np.ceil(spacing_m * fx / np.maximum(z, 1e-6))).astype(np.int64)


def coverage(label: np.ndarray, obj_id: int, uv: np.ndarray, radius: int | np.ndarray = 1) -> float:
    """Share of the object's label pixels within ``radius`` px of a projected model point
    (``radius``: one for all points, or one per point)."""
    H, W = label.shape
    px = np.rint(uv).astype(int)
    ok = (px[:, 0] >= 0) & (px[:, 0] < W) & (px[:, 1] >= 0) & (px[:, 1] < H)
    radii = np.broadcast_to(np.asarray(radius, np.int64), (len(px),))
    hit = np.zeros((H, W), np.uint8)
    for r in np.unique(radii[ok]):
        layer = np.zeros((H, W), np.uint8)
        sel = ok & (radii == r)
        layer[px[sel, 1], px[sel, 0]] = 1
        if r:
            layer = cv2.dilate(layer, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * int(r) + 1, 2 * int(r) + 1)))
        hit |= layer
    m = label == obj_id
    return float(hit[m].mean()) if m.any() else 1.0


def backproject(depth: np.ndarray, mask: np.ndarray, K, distortion, cam_scale: float) -> np.ndarray:
    """Camera-frame points of the masked pixels, exactly as DTTD's loader computes them."""
    v, u = np.nonzero(mask & (depth > 0))
    pts = np.stack([u, v], -1).astype(np.float64).reshape(-1, 1, 2)
    K = np.asarray(K, float)
    if len(distortion):
        pts = cv2.undistortPoints(pts, K, np.asarray(distortion, float), P=K)
    pts = pts.reshape(-1, 2)
    z = depth[v, u].astype(np.float64) * cam_scale
    return np.stack([(pts[:, 0] - K[0, 2]) / K[0, 0] * z, (pts[:, 1] - K[1, 2]) / K[1, 1] * z, z], -1)


def points_surface_distance(model_pts: np.ndarray, query: np.ndarray, k: int = 8, tree=None) -> np.ndarray:
    """Distance (m) of ``query`` points to the surface a point model samples: to the plane fitted
    to each query's ``k`` nearest model points (PCA), no further than the nearest point. Unlike
    the distance to the nearest sample, it is not biased upwards by the samples' spacing (on a
    sparse model such as YCB-Video's 2,621-point ``points.xyz`` that bias is millimetres)."""
    query = np.asarray(query, float)
    if not len(query):
        return np.zeros(0)
    tree = tree if tree is not None else cKDTree(model_pts)
    k = min(k, len(model_pts))
    d, idx = tree.query(query, k=k)
    d, idx = d.reshape(len(query), k), idx.reshape(len(query), k)
    if k < 3:
        return d[:, 0]
    nb = np.asarray(model_pts, float)[idx]                       # (M, k, 3)
    c = nb.mean(1)
    X = nb - c[:, None, :]
    cov = np.einsum("mki,mkj->mij", X, X)
    _, vec = np.linalg.eigh(cov)
    n = vec[:, :, 0]                                             # the smallest eigenvalue's vector
    plane = np.abs(np.einsum("mi,mi->m", query - c, n))
    return np.minimum(plane, d[:, 0])


def surface_errors(points_cam: np.ndarray, model, T_cam_obj) -> np.ndarray:
    """Distance (m) of back-projected points to the model: its exact surface when ``model`` is a
    trimesh, else the local plane of its surface samples (:func:`points_surface_distance`)."""
    T = np.asarray(T_cam_obj, float)
    p_obj = (points_cam - T[:3, 3]) @ T[:3, :3]
    if hasattr(model, "nearest"):
        _, d, _ = model.nearest.on_surface(p_obj)
        return np.asarray(d)
    return points_surface_distance(model, p_obj)


def load_model_mesh(root: Path, name: str):
    import trimesh
    d = Path(root) / "objects" / name
    for suf in (".obj", ".glb", ".ply"):
        if (d / f"{name}{suf}").is_file():
            return trimesh.load(d / f"{name}{suf}", force="mesh", process=False)
    return None


def check_frame(reader: DTTDReader, scene: str, frame: int, models: dict | None = None,
                exact_surface: bool = True, spacing: dict | None = None) -> dict:
    """Per-object coverage (points splatted by their spacing), back-projection error (median,
    mm), labelled pixels, median depth (m) and splat radius range (px) for one frame.
    ``spacing``: a cache name -> point spacing (m), filled as needed."""
    fr = reader.read(scene, frame)
    meta, label, depth = reader.frame_meta(scene, frame), fr["label"], fr["depth"]
    cam_scale = fr["scene_meta"]["cam_scale"]
    spacing = {} if spacing is None else spacing
    out = {}
    for oid in meta.objects:
        name = reader.name_of(oid)
        pts = models[name] if models and name in models else reader.points(name)
        if name not in spacing:
            spacing[name] = point_spacing(pts)
        T = meta.object_poses[oid]
        uv = project_points(pts, T, meta.intrinsic, meta.distortion)
        radii = splat_radii(pts, T, float(np.asarray(meta.intrinsic)[0][0]), spacing[name])
        mask = label == oid
        X = backproject(depth, mask, meta.intrinsic, meta.distortion, cam_scale)
        mesh = load_model_mesh(reader.root, name) if exact_surface else None
        err = surface_errors(X, mesh if mesh is not None else pts, T) if len(X) else np.array([np.nan])
        z = float(np.median(X[:, 2])) if len(X) else float(np.asarray(T)[2][3])
        out[oid] = {"coverage": coverage(label, oid, uv, radii), "median_mm": float(np.median(err) * 1000),
                    "pixels": int(mask.sum()), "depth_m": z, "splat_px": (int(radii.min()), int(radii.max())),
                    "spacing_mm": spacing[name] * 1000}
    return out


def dataset_info(root: Path) -> dict:
    r = DTTDReader(root)
    scenes = r.scenes()
    frames = 0
    present: dict[int, int] = {}
    res, camera, dist = (0, 0), None, []
    for sc in scenes:
        fs = r.frames(sc)
        frames += len(fs)
        camera = r.scene_meta(sc).get("camera")
        for f in fs:
            meta = r.frame_meta(sc, f)
            for i in meta.objects:
                present[i] = present.get(i, 0) + 1
            dist = meta.distortion
        if fs and res == (0, 0):
            img = cv2.imread(str(root / "data" / sc / "data" / frame_file("label", fs[0])), cv2.IMREAD_UNCHANGED)
            res = (int(img.shape[1]), int(img.shape[0]))
    size = sum(p.stat().st_size for p in Path(root).rglob("*") if p.is_file())
    return {"scenes": len(scenes), "frames": frames, "train": len(r.list_file("train")),
            "test": len(r.list_file("test")), "bytes": size, "resolution": res, "camera": camera,
            "distortion": dist,
            "objects": [{"id": i, "name": n, "frames": present.get(i, 0)} for i, n in sorted(r.object_ids.items())]}


@dataclass
class DatasetCheck:
    """The aggregate behind ``synth check``: per-object coverage and back-projection error over a
    spread of frames, the tolerance each object was held to, the splat radii used, and the
    objects that fail (``passed`` is False then)."""

    root: Path
    frames_checked: int
    coverage: list[float]          # per checked object
    median_mm: list[float]         # per checked object
    failures: list[str]            # "<scene>/<frame> object <id>: coverage ..., median ... mm"
    # physically placed scenes (placement mode physics): per checked scene, the deepest
    # interpenetration of two models and the deepest sinking of a model into its support (mm)
    interpenetration_mm: list[float] = field(default_factory=list)
    sinking_mm: list[float] = field(default_factory=list)
    tolerance: Tolerance | None = None
    tolerance_mm: list[float] = field(default_factory=list)    # per checked object
    splat: dict = field(default_factory=dict)                  # name -> (spacing mm, min px, max px)

    @property
    def passed(self) -> bool:
        return not self.failures


def _solid(root: Path, name: str):
    m = load_model_mesh(root, name)
    if m is None:
        return None
    import trimesh
    m = trimesh.Trimesh(m.vertices, m.faces, process=True)
    return m if m.is_watertight and m.volume > 0 else m.convex_hull


def check_contacts(reader: DTTDReader, scene: str, models: dict | None = None, points_step: int = 5) -> dict | None:
    """Interpenetration of the models at the written poses in a physically placed scene: the
    deepest pair (mm) and the deepest sinking into the support (mm), over every object some frame
    of the scene writes a pose for (its frames share the resting poses). None for scenes placed
    otherwise (no ``placement`` meta of mode physics, or no camera pose to put them in the world)."""
    from synth.assets.collision import penetration_depth
    from synth.sampling.physics import sinking, support_from_json
    models = {} if models is None else models
    poses: dict[int, np.ndarray] = {}
    placement = None
    for f in reader.frames(scene):
        m = reader.frame_meta(scene, f)
        pl = m.extra.get("placement")
        if not isinstance(pl, dict) or pl.get("mode") != "physics" or m.truth is None or m.truth.camera_pose is None:
            return None
        placement = pl
        for oid, T in m.object_poses.items():
            poses.setdefault(int(oid), np.asarray(m.truth.camera_pose, float) @ np.asarray(T, float))
    if placement is None:
        return None
    support = support_from_json(placement)
    names = {oid: reader.name_of(oid) for oid in poses}
    for n in names.values():
        if n not in models:
            models[n] = (_solid(reader.root, n), reader.points(n)[::points_step])
    worst, pair, sink = 0.0, None, 0.0
    ids = sorted(poses)
    for i, a in enumerate(ids):
        ma, pa = models[names[a]]
        pw = pa @ poses[a][:3, :3].T + poses[a][:3, 3]
        sink = max(sink, sinking(pw, support))
        for b in ids[i + 1:]:
            mb, pb = models[names[b]]
            d = penetration_depth(ma, poses[a], pa, mb, poses[b], pb)
            if d > worst:
                worst, pair = d, (a, b)
    return {"interpenetration_mm": worst * 1000, "pair": pair, "sinking_mm": sink * 1000, "objects": len(ids)}


def check_dataset(root: Path, frames: int = 20, min_coverage: float = 0.99, max_mm: float = 3.0,
                  min_pixels: int = 50, max_penetration_mm: float = 2.0, sensor: str | None = None) -> DatasetCheck:
    """Check up to ``frames`` complete frames spread over the set; objects with fewer than
    ``min_pixels`` labelled pixels are skipped. An object fails below ``min_coverage`` or when
    its median back-projection error exceeds ``max_mm`` plus its sensor's noise at its depth
    (:func:`synth.dataset.tolerance.tolerance_for`; ``sensor`` overrides the dataset's record).
    Raises SynthError when there is nothing to check."""
    from synth.errors import SynthError
    r = DTTDReader(Path(root))
    tol = tolerance_for(Path(root), max_mm, sensor)
    all_frames = [(sc, f) for sc in r.scenes() for f in r.frames(sc)]
    if not all_frames:
        raise SynthError(f"{root}: no complete frames to check")
    pick = sorted(set(np.linspace(0, len(all_frames) - 1, min(frames, len(all_frames))).round().astype(int).tolist()))
    cov, err, tols, bad = [], [], [], []
    spacing: dict = {}
    splat: dict = {}
    for i in pick:
        sc, f = all_frames[i]
        for oid, res in check_frame(r, sc, f, spacing=spacing).items():
            if res["pixels"] < min_pixels:
                continue
            name = r.name_of(oid)
            lo, hi = res["splat_px"]
            old = splat.get(name, (res["spacing_mm"], lo, hi))
            splat[name] = (res["spacing_mm"], min(old[1], lo), max(old[2], hi))
            limit = tol.at(res["depth_m"])
            cov.append(res["coverage"])
            err.append(res["median_mm"])
            tols.append(limit)
            if res["coverage"] < min_coverage or not res["median_mm"] <= limit:
                bad.append(f"{sc}/{f:05d} object {oid}: coverage {res['coverage']:.3f}, "
                           f"median back-projection error {res['median_mm']:.2f} mm (tolerance {limit:.2f} mm "
                           f"at {res['depth_m']:.2f} m)")
    if not cov:
        raise SynthError(f"{root}: no object with >= {min_pixels} labelled pixels in the checked frames")
    pen, sink, models = [], [], {}
    for sc in sorted({all_frames[i][0] for i in pick}):
        res = check_contacts(r, sc, models)
        if res is None:
            continue
        pen.append(res["interpenetration_mm"])
        sink.append(res["sinking_mm"])
        if res["interpenetration_mm"] > max_penetration_mm:
            a, b = res["pair"]
            bad.append(f"{sc}: objects {a} and {b} interpenetrate by {res['interpenetration_mm']:.2f} mm "
                       f"(at most {max_penetration_mm:g})")
        if res["sinking_mm"] > max_penetration_mm:
            bad.append(f"{sc}: an object sinks {res['sinking_mm']:.2f} mm into its support "
                       f"(at most {max_penetration_mm:g})")
    return DatasetCheck(Path(root), len(pick), cov, err, bad, pen, sink, tol, tols, splat)
