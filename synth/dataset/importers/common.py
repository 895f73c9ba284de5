"""What every importer shares: models, label rendering, BOP's visibility rule, the
depth-vs-model residual, ICP refinement, and writing through the one layout writer.

A format module (``bop``, ``ycbv``, ``capture``) only reads its files into
:class:`SourceFrame` objects (metres, OpenCV camera axes, uint16 millimetre depth, layout ids)
and a table of :class:`SourceModel`; :func:`import_frames` does the rest, for every format the
same way, and writes each frame as a :class:`~synth.dataset.FrameRecord` through
:class:`~synth.dataset.DTTDWriter` - the code path generated frames take.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from synth.dataset.layout import DTTDReader, DTTDWriter, FrameRecord, frame_file, is_test_scene, list_line
from synth.errors import SynthError
from synth.library_format import JPEG_QUALITY


@dataclass
class SourceModel:
    """One object model of the source dataset, under the id the layout will use."""

    id: int
    name: str
    mesh_path: Path | None            # OBJ/PLY/GLB; None when only points are given
    scale: float = 1.0                # file units -> metres (BOP's PLYs: 0.001)
    points_path: Path | None = None   # points.xyz (x y z per line, in the file's units x scale)
    _points: np.ndarray | None = field(default=None, repr=False)

    def points(self) -> np.ndarray:
        """Surface samples in metres, object frame (the points file, else 50,000 mesh samples)."""
        if self._points is None:
            if self.points_path is not None:
                try:
                    self._points = np.loadtxt(self.points_path, dtype=np.float64, usecols=(0, 1, 2)).reshape(-1, 3) \
                        * self.scale
                except (OSError, ValueError) as exc:
                    raise SynthError(f"{self.points_path}: cannot read points ({exc})") from None
            else:
                from synth.assets.mesh import model_points
                self._points = model_points(self.mesh_path, self.scale)
        return self._points


@dataclass
class SourceFrame:
    """One frame of a source, already in the layout's units and conventions."""

    scene: str
    color: np.ndarray                  # (H, W, 3) uint8 RGB
    depth_mm: np.ndarray               # (H, W) uint16, 0 = no depth
    K: np.ndarray                      # 3x3
    distortion: list[float]            # OpenCV order, [] = pinhole
    poses: dict[int, np.ndarray]       # layout id -> T_cam_obj (metres)
    source: dict                       # format, original file(s), original ids
    label: np.ndarray | None = None    # source label image in layout ids (when the source has one)
    masks: dict[int, np.ndarray] = field(default_factory=dict)   # source visible masks (bool), layout ids
    extra: dict = field(default_factory=dict)
    notes: dict[int, dict] = field(default_factory=dict)  # per object: what the reader changed (into quality)


@dataclass
class ImportOptions:
    visib_delta_mm: float = 15.0
    refine: str | None = None          # None or "icp"
    icp_max_translation_m: float = 0.02
    icp_max_rotation_deg: float = 5.0
    backend: str = "raster"
    test_fraction: float = 0.0
    camera_name: str = "imported"
    jpeg_quality: int = JPEG_QUALITY    # the layout's own (synth.library_format)
    warn: object = None                # callable(str): a line for the user (the CLI prints it on stderr)

#: above this max |R^T R - I| of a source rotation, its projection onto SO(3) is warned about
ROTATION_WARN = 1e-2
POINTS_ONLY = "points-only model: no surface to render labels from, nothing to compare"


# --- geometry --------------------------------------------------------------------------------

def rotation_deg(R: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1.0, 1.0))))


def pose_difference(T_a: np.ndarray, T_b: np.ndarray) -> tuple[float, float]:
    """(translation in metres, rotation in degrees) between two poses of the same object."""
    return float(np.linalg.norm(T_a[:3, 3] - T_b[:3, 3])), rotation_deg(T_a[:3, :3] @ T_b[:3, :3].T)


def backproject_pixels(u: np.ndarray, v: np.ndarray, z_m: np.ndarray, K, distortion) -> np.ndarray:
    """Camera-frame points of pixels (u, v) with depth z, as DTTD's loader computes them."""
    K = np.asarray(K, float)
    pts = np.stack([u, v], -1).astype(np.float64).reshape(-1, 1, 2)
    if len(distortion):
        pts = cv2.undistortPoints(pts, K, np.asarray(distortion, float), P=K)
    pts = pts.reshape(-1, 2)
    return np.stack([(pts[:, 0] - K[0, 2]) / K[0, 0] * z_m, (pts[:, 1] - K[1, 2]) / K[1, 1] * z_m, z_m], -1)


def camera_model(K: np.ndarray, distortion: list[float], width: int, height: int):
    from synth.camera import CameraModel
    dist = tuple(float(d) for d in distortion)
    if dist and len(dist) not in (4, 5, 8):
        raise SynthError(f"distortion: needs 0, 4, 5 or 8 OpenCV coefficients, got {len(dist)}")
    if dist and not any(dist):
        dist = ()
    if len(dist) in (4, 5):
        dist = dist + (0.0,) * (8 - len(dist))
    return CameraModel(int(width), int(height), float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]), dist)


# --- rendering the models at the annotated poses ---------------------------------------------

class ModelRenderer:
    """Renders the annotated objects of a frame through the renderer interface (any backend):
    ids z-buffered among the annotated objects, model depth, with the frame's own intrinsics and
    lens distortion (pinhole render with margin, then the same remap generated frames get)."""

    def __init__(self, models: dict[int, SourceModel], backend: str = "raster"):
        from synth.render import create_renderer
        self.models = models
        self._backend = backend
        self._renderer = None
        self._create = create_renderer
        self._distorters: dict = {}

    def render(self, cam, poses: dict[int, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        """(class-id image uint16, model depth in metres float32, 0 = no model) for ``poses``."""
        from synth.scene import Environment, FrameScene, ObjectInstance
        from synth.camera import Distorter
        if self._renderer is None:
            self._renderer = self._create(self._backend, settings=None, znear=0.02, zfar=20.0)
        d = self._distorters.get(cam)
        if d is None:
            d = self._distorters[cam] = Distorter(cam)
        ids = [i for i in sorted(poses) if i in self.models and self.models[i].mesh_path is not None]
        objs = tuple(ObjectInstance(k + 1, i, self.models[i].name, self.models[i].mesh_path,
                                    np.asarray(poses[i], float), scale=self.models[i].scale)
                     for k, i in enumerate(ids))
        scene = FrameScene(0, 0, 0, cam, np.eye(4), objs, (), (), Environment(None))
        out = self._renderer.render(scene, d.source, passes=frozenset())      # depth and ids, no colour
        lut = np.zeros(len(ids) + 1, np.uint16)
        lut[1:] = ids
        inst = d.nearest(out.ids)
        return np.take(lut, inst), d.nearest(out.depth.astype(np.float32))

    def close(self):
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None


def visible_labels(ids: np.ndarray, model_depth_m: np.ndarray, depth_mm: np.ndarray, delta_mm: float) -> np.ndarray:
    """BOP's visibility rule: a rendered pixel is labelled unless the measured surface lies more
    than ``delta_mm`` in front of the model there (an occluder); no measured depth = visible."""
    d = depth_mm.astype(np.float32)
    occluded = (d > 0) & (model_depth_m * 1000.0 - d > delta_mm)
    return np.where((ids > 0) & ~occluded, ids, 0).astype(np.uint16)


def residuals_mm(label: np.ndarray, model_depth_m: np.ndarray, depth_mm: np.ndarray, oid: int) -> np.ndarray:
    """|measured - model| depth (mm) over the object's labelled pixels with valid depth and model."""
    m = (label == oid) & (depth_mm > 0) & (model_depth_m > 0)
    return np.abs(depth_mm[m].astype(np.float64) - model_depth_m[m].astype(np.float64) * 1000.0)


def iou(a: np.ndarray, b: np.ndarray) -> float:
    union = np.count_nonzero(a | b)
    return float(np.count_nonzero(a & b) / union) if union else 1.0


# --- ICP ---------------------------------------------------------------------------------------

def icp_refine(render_one, T_init: np.ndarray, depth_mm: np.ndarray, K, distortion,
               stages=(0.02, 0.01, 0.006, 0.004, 0.003)) -> np.ndarray | None:
    """Point-to-plane ICP (Open3D, Tukey kernel) of the model's visible surface to the measured
    depth, coarse to fine. Each stage renders the frame with the object at its current pose
    (``render_one(T) -> (the object's model depth where it is visible, the other objects' mask)``,
    z-buffered among the annotated objects, BOP's visibility rule against the measured depth):
    the source is that visible surface (rendered depth back-projected into the object frame),
    the target the measured points inside its visible mask grown by the stage's distance in
    pixels, less the pixels of the other annotated objects. None if either side has too few points."""
    import open3d as o3d
    reg = o3d.pipelines.registration
    K = np.asarray(K, float)
    T = np.asarray(T_init, float).copy()
    rng = np.random.default_rng(0)
    crit = reg.ICPConvergenceCriteria(relative_fitness=1e-9, relative_rmse=1e-9, max_iteration=40)
    for dist in stages:
        zr, others = render_one(T)
        mask = zr > 0
        v, u = np.nonzero(mask)
        if len(u) < 30:
            return None
        src_cam = backproject_pixels(u, v, zr[v, u].astype(np.float64), K, distortion)
        src_pts = (src_cam - T[:3, 3]) @ T[:3, :3]          # object frame
        grow = int(np.ceil(dist * K[0, 0] / max(float(np.median(zr[mask])), 0.1)))
        grown = cv2.dilate(mask.astype(np.uint8), np.ones((2 * grow + 1, 2 * grow + 1), np.uint8)) > 0
        tv, tu = np.nonzero(grown & ~others & (depth_mm > 0))
        if len(tu) < 30:
            return None
        tgt_pts = backproject_pixels(tu, tv, depth_mm[tv, tu].astype(np.float64) / 1000.0, K, distortion)
        if len(src_pts) > 5000:
            src_pts = src_pts[rng.choice(len(src_pts), 5000, replace=False)]
        if len(tgt_pts) > 20000:
            tgt_pts = tgt_pts[rng.choice(len(tgt_pts), 20000, replace=False)]
        src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(src_pts))
        tgt = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(tgt_pts))
        tgt.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=0.01, max_nn=30))
        tgt.orient_normals_towards_camera_location(np.zeros(3))
        est = reg.TransformationEstimationPointToPlane(reg.TukeyLoss(k=dist))
        T = np.asarray(reg.registration_icp(src, tgt, dist, T, est, crit).transformation)
        if dist == stages[-1]:
            # two visible faces leave a slide along their common edge free under point-to-plane;
            # point-to-point on the same pixel grid pins the visible extent (the silhouette)
            T = np.asarray(reg.registration_icp(src, tgt, 2 * dist, T, reg.TransformationEstimationPointToPoint(),
                                                reg.ICPConvergenceCriteria(1e-10, 1e-10, 200)).transformation)
    return T


def refine_poses(renderer: "ModelRenderer", cam, poses: dict[int, np.ndarray], depth_mm, K, distortion,
                 opts: ImportOptions) -> tuple[dict[int, np.ndarray], dict[int, dict]]:
    """ICP for every object of a frame, in two passes (the second starts from the first's poses,
    so each object's neighbours are already refined when its target is cut from theirs). A
    correction beyond the bound (from the annotated pose) is not applied and is reported."""
    start = dict(poses)
    cur = dict(poses)
    icp: dict[int, dict] = {}
    for stages in ((0.02, 0.01, 0.006, 0.004, 0.003), (0.006, 0.004, 0.003)):
        for oid in sorted(cur):
            if icp.get(oid, {}).get("reason"):
                continue

            def visible_depth(T, oid=oid):
                ids_, zr_ = renderer.render(cam, {**cur, oid: T})
                lab_ = visible_labels(ids_, zr_, depth_mm, opts.visib_delta_mm)
                return np.where(lab_ == oid, zr_, 0.0), (lab_ > 0) & (lab_ != oid)
            T1 = icp_refine(visible_depth, cur[oid], depth_mm, K, distortion, stages)
            if T1 is None:
                icp[oid] = {"applied": False, "reason": "too few depth points"}
                cur[oid] = start[oid]
                continue
            cur[oid] = T1
    out = dict(start)
    for oid in sorted(cur):
        if icp.get(oid, {}).get("reason"):
            continue
        dt, dr = pose_difference(cur[oid], start[oid])
        applied = dt <= opts.icp_max_translation_m and dr <= opts.icp_max_rotation_deg
        icp[oid] = {"translation_mm": round(dt * 1000, 3), "rotation_deg": round(dr, 4), "applied": applied}
        if applied:
            out[oid] = cur[oid]
    return out, icp


# --- the run -------------------------------------------------------------------------------------

@dataclass
class FrameQuality:
    scene: str
    frame: int
    objects: dict = field(default_factory=dict)    # id -> figures


def _frame_figures(label, model_depth, depth_mm, oid) -> dict:
    r = residuals_mm(label, model_depth, depth_mm, oid)
    out = {"labelled_pixels": int(np.count_nonzero(label == oid)), "valid_pixels": int(len(r))}
    if len(r):
        out["residual_median_mm"] = round(float(np.median(r)), 3)
        out["residual_p90_mm"] = round(float(np.percentile(r, 90)), 3)
    return out


def _points_figures(label, depth_mm, oid, model: SourceModel, T, K, distortion) -> dict:
    from synth.dataset.checks import points_surface_distance
    v, u = np.nonzero((label == oid) & (depth_mm > 0))
    out = {"labelled_pixels": int(np.count_nonzero(label == oid)), "valid_pixels": int(len(u))}
    if len(u):
        X = backproject_pixels(u, v, depth_mm[v, u] / 1000.0, K, distortion)
        d = points_surface_distance(model.points(), (X - T[:3, 3]) @ T[:3, :3])
        out["residual_median_mm"] = round(float(np.median(d) * 1000), 3)
        out["residual_p90_mm"] = round(float(np.percentile(d, 90) * 1000), 3)
    return out


def import_frames(frames, models: dict[int, SourceModel], out: Path, opts: ImportOptions, fingerprint: dict,
                  progress=None) -> list[FrameQuality]:
    """Write every frame of ``frames`` (an iterable of :class:`SourceFrame`) into ``out``."""
    out = Path(out)
    writer = DTTDWriter(out, opts.jpeg_quality)
    content = hashlib.sha256(json.dumps(fingerprint, sort_keys=True, default=str).encode()).hexdigest()[:16]
    if writer.claim({"content": content, "import": fingerprint}):
        writer.remove_stale_temporaries()
    renderer = ModelRenderer(models, opts.backend)
    quality: list[FrameQuality] = []
    counters: dict[str, int] = {}
    scene_objects: dict[str, set] = {}
    first_cam = None
    try:
        for sf in frames:
            n = counters.get(sf.scene, 0)
            counters[sf.scene] = n + 1
            H, W = sf.depth_mm.shape
            if sf.color.shape[:2] != (H, W):
                raise SynthError(f"{sf.source.get('file', sf.scene)}: colour {sf.color.shape[1]}x{sf.color.shape[0]} "
                                 f"and depth {W}x{H} differ (the layout needs depth aligned to colour)")
            cam = camera_model(sf.K, sf.distortion, W, H)
            first_cam = first_cam or (sf.K, sf.distortion)
            if writer.is_complete(sf.scene, n):         # a rerun resumes: complete frames are kept
                done = DTTDReader(out).meta(sf.scene, n) if (out / "classes.txt").is_file() else \
                    json.loads((writer.frame_dir(sf.scene) / frame_file("meta", n)).read_text())
                q = FrameQuality(sf.scene, n, {int(k): v for k, v in done.get("quality", {}).items()})
                scene_objects.setdefault(sf.scene, set()).update(int(i) for i in done["objects"])
                quality.append(q)
                if progress:
                    progress(q)
                continue
            poses = {i: np.asarray(T, float) for i, T in sf.poses.items() if i in models}
            unknown = sorted(set(sf.poses) - set(models))
            if unknown:
                raise SynthError(f"{sf.source.get('file', sf.scene)}: object ids {unknown} have no model "
                                 f"(known: {sorted(models)})")
            ids, zr = renderer.render(cam, poses)
            label = visible_labels(ids, zr, sf.depth_mm, opts.visib_delta_mm)
            q = FrameQuality(sf.scene, n)
            icp = {}
            if opts.refine == "icp":
                poses, icp = refine_poses(renderer, cam, poses, sf.depth_mm, sf.K, sf.distortion, opts)
                if any(v.get("applied") for v in icp.values()):
                    ids, zr = renderer.render(cam, poses)
                    label = visible_labels(ids, zr, sf.depth_mm, opts.visib_delta_mm)
            rendered = label
            if sf.label is not None:
                label = np.where(np.isin(sf.label, list(poses)), sf.label, 0).astype(np.uint16)
            for oid in sorted(poses):
                if models[oid].mesh_path is None:       # points only: to the local plane of the points
                    fig = _points_figures(label, sf.depth_mm, oid, models[oid], poses[oid], sf.K, sf.distortion)
                else:
                    fig = _frame_figures(label, zr, sf.depth_mm, oid)
                key = "label_iou" if sf.label is not None else "mask_iou" if oid in sf.masks else None
                if key and models[oid].mesh_path is None:
                    fig[key], fig[key + "_reason"] = None, POINTS_ONLY
                elif key:
                    src_mask = sf.label == oid if sf.label is not None else sf.masks[oid]
                    fig[key] = round(iou(src_mask, rendered == oid), 5)
                for k, v in sf.notes.get(oid, {}).items():
                    fig[k] = {a: b for a, b in v.items() if a != "where"}
                    if k == "rotation" and v["orthonormality_error"] > ROTATION_WARN and opts.warn:
                        opts.warn(f"{v.get('where', sf.source.get('file', sf.scene))}: rotation not orthonormal "
                                  f"(det {v['det']:.4f}, max |R^T R - I| {v['orthonormality_error']:.3g}); "
                                  f"projected onto SO(3)")
                if oid in icp:
                    fig["icp"] = icp[oid]
                m = label == oid
                if m[0].any() or m[-1].any() or m[:, 0].any() or m[:, -1].any():
                    fig["at_border"] = True     # cut by the image border: depth does not see its full extent
                q.objects[oid] = fig
            extra = {"object_names": {str(i): models[i].name for i in sorted(poses)}, "source": sf.source,
                     "quality": {str(k): v for k, v in q.objects.items()}}
            extra.update(sf.extra)
            rec = FrameRecord(sf.scene, n, sf.color, sf.depth_mm, label, poses, sf.K, list(sf.distortion), extra)
            writer.write_frame(rec)
            scene_objects.setdefault(sf.scene, set()).update(rec.objects())
            quality.append(q)
            if progress:
                progress(q)
    finally:
        renderer.close()
    if not quality:
        raise SynthError("import: the source holds no frames (check SOURCE and --frames)")
    from synth.dataset.layout import write_object_table
    write_object_table(writer, {m.id: m.name for m in models.values()})
    for m in sorted(models.values(), key=lambda m: m.id):
        mesh = m.mesh_path
        if mesh is None:              # points only: the layout still gets points.xyz
            d = out / "objects" / m.name
            d.mkdir(parents=True, exist_ok=True)
            from synth.fileio import atomic_write_text
            if not (d / "points.xyz").exists():
                atomic_write_text(d / "points.xyz", "".join(f"{x:.6f} {y:.6f} {z:.6f}\n" for x, y, z in m.points()))
            continue
        writer.write_object(m.name, mesh, m.points_path if m.scale == 1.0 else None, _model_info(m), scale=m.scale)
    K0, d0 = first_cam
    writer.write_camera(opts.camera_name, np.asarray(K0, float), list(d0))
    train, test = [], []
    for k, sc in enumerate(sorted(counters)):
        writer.write_scene_meta(sc, opts.camera_name, counters[sc], sorted(scene_objects.get(sc, ())))
        (test if is_test_scene(k, opts.test_fraction) else train).extend(list_line(sc, i) for i in range(counters[sc]))
    writer.write_lists(train, test)
    return quality


def _model_info(m: SourceModel):
    """The model's ModelInfo in the file's units (the writer scales it to metres)."""
    from synth.assets.mesh import compute_model_info, load_mesh
    return compute_model_info(load_mesh(m.mesh_path))


# --- the closing table ----------------------------------------------------------------------------

def summarise(quality: list[FrameQuality], names: dict[int, str], factor: float = 3.0, floor_mm: float = 5.0):
    """Per-object table rows and the frames whose residual is far above the rest.

    An object in a frame is flagged when its residual median exceeds ``factor`` x the median of
    every (frame, object) residual median of the import plus ``floor_mm`` (so clean sets flag
    nothing, and one bad annotation stands out however few frames there are)."""
    rows, flagged = [], []
    by_obj: dict[int, list[tuple[FrameQuality, dict]]] = {}
    for q in quality:
        for oid, fig in q.objects.items():
            by_obj.setdefault(oid, []).append((q, fig))
    all_med = [f["residual_median_mm"] for q in quality for f in q.objects.values() if "residual_median_mm" in f]
    limit = factor * float(np.median(all_med)) + floor_mm if all_med else None
    for oid in sorted(by_obj):
        items = by_obj[oid]
        med = [f["residual_median_mm"] for _, f in items if "residual_median_mm" in f]
        p90 = [f["residual_p90_mm"] for _, f in items if "residual_p90_mm" in f]
        ious = [v for _, f in items for v in (f.get("mask_iou", f.get("label_iou")),) if v is not None]
        icps = [f["icp"] for _, f in items if "icp" in f]
        row = {"id": oid, "name": names.get(oid, str(oid)), "frames": len(items),
               "visible_frames": sum(1 for _, f in items if f["labelled_pixels"] > 0),
               "residual_median_mm": float(np.median(med)) if med else None,
               "residual_p90_mm": float(np.median(p90)) if p90 else None,
               "iou_mean": float(np.mean(ious)) if ious else None,
               "icp_translation_mm": float(np.median([c["translation_mm"] for c in icps if "translation_mm" in c]))
               if any("translation_mm" in c for c in icps) else None,
               "icp_rejected": sum(1 for c in icps if not c.get("applied"))}
        rows.append(row)
        for q, f in items:
            if limit is not None and f.get("residual_median_mm", 0.0) > limit:
                flagged.append((q.scene, q.frame, oid, f["residual_median_mm"], limit))
    return rows, sorted(flagged)


def format_table(rows, flagged) -> str:
    def num(v, fmt="{:.2f}"):
        return "-" if v is None else fmt.format(v)
    lines = [f"{'id':>4} {'name':24s} {'frames':>6} {'visible':>7} {'resid med':>9} {'resid p90':>9} "
             f"{'IoU':>6} {'ICP mm':>7} {'ICP rej':>7}"]
    for r in rows:
        lines.append(f"{r['id']:>4} {r['name'][:24]:24s} {r['frames']:>6} {r['visible_frames']:>7} "
                     f"{num(r['residual_median_mm']):>9} {num(r['residual_p90_mm']):>9} {num(r['iou_mean'], '{:.3f}'):>6} "
                     f"{num(r['icp_translation_mm']):>7} {r['icp_rejected']:>7}")
    for sc, f, oid, res, lim in flagged:
        lines.append(f"  FLAG {sc}/{f:05d} object {oid}: residual median {res:.1f} mm (far above the rest: > {lim:.1f} mm)")
    return "\n".join(lines)
