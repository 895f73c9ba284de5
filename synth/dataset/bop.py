"""BOP export of a dataset in the unified layout (``synth export bop``).

The format is BOP's (see ``shared/reference/bop-format.md``)::

    OUT/camera.json, models/obj_NNNNNN.ply (mm) + models_info.json
    OUT/SPLIT/SCENE/scene_camera.json, scene_gt.json, scene_gt_info.json, scene_gt_coco.json,
                    rgb/IMID.jpg, depth/IMID.png, mask/IMID_GTID.png, mask_visib/IMID_GTID.png
    OUT/README.md (how it was made), OUT/synth_export.json (BOP image -> layout frame, object names:
    ``synth import bop OUT`` reads it back into the same scenes and names)

Frames are taken in layout order (scenes sorted, frames ascending) and packed into BOP scene
folders of ``chunk`` images (BOP's ``train_pbr`` convention): global frame index ``g`` becomes
``scene_id = g // chunk``, ``im_id = g % chunk`` (:func:`bop_image_id`; ``synth eval`` numbers
a layout dataset the same way). BOP object ids are the layout's object ids; gt ids are the index
in the image's ``scene_gt`` list (objects sorted by id).

Masks: ``mask_visib`` is the label image's pixels of the object; ``mask`` (amodal) is the
renderer's amodal pass - the dataset's ``NNNNN_amodal_<id>.png`` where the spec wrote them, else
rendered from the dataset's models at the poses through the renderer interface (exact coverage,
no depth test), then distorted exactly as the pipeline distorts its passes.

Lens distortion: BOP assumes a pinhole camera. By default images are undistorted onto the
same K (colour bilinear; depth and masks nearest: output pixel = source pixel
``round(map_x), round(map_y)`` of ``cv2.initUndistortRectifyMap(K, D, None, K)``); output
pixels whose source lies outside the distorted image are invalid (colour black, depth 0, masks
0) and marked 0 in ``SCENE/valid_region.png``. With ``keep_distortion`` the images are copied
as they are and each ``scene_camera`` entry carries ``cam_dist_coeffs`` (OpenCV order).
"""

from __future__ import annotations

import json
import os
import shutil
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from synth.confinement import read_bytes
from synth.dataset.amodal import AmodalSource
from synth.dataset.coco import annotation, categories
from synth.dataset.layout import frame_file, layout_frames
from synth.dataset.tolerance import dataset_sensor
from synth.fileio import atomic_write_bytes, atomic_write_text, ensure_dir
from synth.errors import SynthError

BOP_JPEG_QUALITY = 95      # re-encoded (undistorted) colour: one more generation of loss, kept small
DEPTH_SCALE = 1.0          # the layout's depth is in millimetres: value x 1.0 = mm


# --- numbering ----------------------------------------------------------------------------------

def bop_image_id(index: int, chunk: int = 1000) -> tuple[int, int]:
    """(scene_id, im_id) of the ``index``-th frame in export order."""
    return index // chunk, index % chunk


# --- models -------------------------------------------------------------------------------------

def write_ply(path: Path, vertices_mm: np.ndarray, normals: np.ndarray, faces: np.ndarray,
              uv: np.ndarray | None = None, colours: np.ndarray | None = None,
              texture_file: str | None = None) -> None:
    """Binary little-endian PLY as BOP's models use it: x y z nx ny nz, then texture_u texture_v
    (with a ``TextureFile`` comment) or red green blue; faces as uchar-counted int lists.
    Written here (a few lines of numpy) because trimesh's PLY writer drops the texture name."""
    n = len(vertices_mm)
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4")]
    if uv is not None:
        fields += [("texture_u", "<f4"), ("texture_v", "<f4")]
    elif colours is not None:
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    v = np.empty(n, dtype=fields)
    v["x"], v["y"], v["z"] = vertices_mm.T
    v["nx"], v["ny"], v["nz"] = normals.T
    if uv is not None:
        v["texture_u"], v["texture_v"] = uv.T
    elif colours is not None:
        v["red"], v["green"], v["blue"] = colours.T
    f = np.empty(len(faces), dtype=[("n", "u1"), ("i", "<i4", (3,))])
    f["n"] = 3
    f["i"] = faces
    kind = {"<f4": "float", "u1": "uchar"}
    header = ["ply", "format binary_little_endian 1.0", "comment synth export bop (units: mm)"]
    if texture_file:
        header.append(f"comment TextureFile {texture_file}")
    header.append(f"element vertex {n}")
    header += [f"property {kind[t]} {name}" for name, t in fields]
    header += [f"element face {len(faces)}", "property list uchar int vertex_indices", "end_header"]
    atomic_write_bytes(path, ("\n".join(header) + "\n").encode() + v.tobytes() + f.tobytes())


def _box_info(v_mm: np.ndarray) -> dict:
    from synth.dataset.objects import diameter
    lo, hi = v_mm.min(0), v_mm.max(0)
    r = lambda x: round(float(x), 6) + 0.0     # noqa: E731 - float32 models: 1e-6 mm is plenty
    return {"diameter": r(diameter(v_mm)), "min_x": r(lo[0]), "min_y": r(lo[1]), "min_z": r(lo[2]),
            "size_x": r(hi[0] - lo[0]), "size_y": r(hi[1] - lo[1]), "size_z": r(hi[2] - lo[2])}


def export_models(src: Path, out_models: Path, table: dict[int, str]) -> dict[str, dict]:
    """``models/obj_NNNNNN.ply`` (mm, normals, texture or vertex colours, the layout model's
    origin) and ``models_info.json`` for every object of the layout that has a model."""
    from synth.assets.mesh import load_mesh
    from synth.dataset.objects import model_file, model_info, symmetries
    ensure_dir(out_models)
    infos: dict[str, dict] = {}
    for oid, name in sorted(table.items()):
        path = model_file(src, name)
        if path is None:
            continue
        mesh = load_mesh(path)
        v_mm = mesh.vertices.astype(np.float64) * 1000.0
        stem = f"obj_{oid:06d}"
        if mesh.texture is not None:
            tex = f"{stem}.png"
            ok, buf = cv2.imencode(".png", cv2.cvtColor(mesh.texture, cv2.COLOR_RGB2BGR))
            atomic_write_bytes(out_models / tex, buf.tobytes())
            write_ply(out_models / f"{stem}.ply", v_mm, mesh.normals, mesh.faces, uv=mesh.uv, texture_file=tex)
        elif mesh.vertex_colours is not None:         # a vertex-coloured model keeps its colours
            write_ply(out_models / f"{stem}.ply", v_mm, mesh.normals, mesh.faces, colours=mesh.vertex_colours)
        else:
            col = np.tile(np.clip(np.round(np.asarray(mesh.colour) * 255), 0, 255).astype(np.uint8), (len(v_mm), 1))
            write_ply(out_models / f"{stem}.ply", v_mm, mesh.normals, mesh.faces, colours=col)
        info = _box_info(v_mm)
        sym = symmetries(model_info(src, name), mesh.vertices.astype(np.float64))
        if sym.continuous:
            info["symmetries_continuous"] = [{"axis": list(a), "offset": [float(o) * 1000 for o in off]}
                                             for a, off in sym.continuous]
        if sym.discrete:
            mats = []
            for m in sym.discrete:
                m = np.array(m, float)
                m[:3, 3] *= 1000.0
                mats.append([float(x) + 0.0 for x in np.round(m, 9).reshape(-1)])
            info["symmetries_discrete"] = mats
        infos[str(oid)] = info
    atomic_write_text(out_models / "models_info.json", json.dumps(infos, indent=1) + "\n")
    return infos


# --- undistortion -------------------------------------------------------------------------------

class Undistorter:
    """Resamples a distorted frame onto the pinhole camera with the same K (see module doc)."""

    def __init__(self, K: np.ndarray, dist: list[float], W: int, H: int):
        mx, my = cv2.initUndistortRectifyMap(np.asarray(K, float), np.asarray(dist, float), None,
                                             np.asarray(K, float), (W, H), cv2.CV_32FC1)
        self.mx, self.my = mx, my
        ix, iy = np.rint(mx).astype(np.int64), np.rint(my).astype(np.int64)
        self.valid = (mx >= 0) & (mx <= W - 1) & (my >= 0) & (my <= H - 1)
        self._flat = np.where(self.valid, np.clip(iy, 0, H - 1) * W + np.clip(ix, 0, W - 1), 0)
        self._invalid = ~self.valid

    def nearest(self, img: np.ndarray) -> np.ndarray:
        out = np.take(img.reshape(-1, *img.shape[2:]), self._flat, axis=0)
        out[self._invalid] = 0
        return out

    def colour(self, img: np.ndarray) -> np.ndarray:
        out = cv2.remap(img, self.mx, self.my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        out[self._invalid] = 0
        return out


# --- the export ---------------------------------------------------------------------------------

@dataclass
class ExportSummary:
    """What :func:`export_bop` wrote (the CLI's summary line and the export's README read it)."""

    out: Path                   #: the BOP dataset folder
    images: int = 0             #: images over all scenes
    instances: int = 0          #: object instances (``scene_gt.json`` entries)
    scenes: int = 0             #: BOP scenes (one per source scene)
    objects: int = 0            #: models in ``models/`` (and ``models_info.json``)
    rendered_amodal: int = 0    #: frames whose amodal masks were rendered from the models (no amodal pass)
    undistorted: bool = True    #: images undistorted to the pinhole camera BOP assumes
    bytes: int = 0              #: bytes written
    seconds: float = 0.0        #: wall time
    stage_s: dict = field(default_factory=dict)     #: seconds per export stage, summed over workers


def _bbox(mask: np.ndarray) -> list[int]:
    x, y, w, h = cv2.boundingRect(mask.view(np.uint8))
    return [int(x), int(y), int(w), int(h)] if w > 0 else [-1, -1, -1, -1]


def _hull_points(pts: np.ndarray) -> np.ndarray:
    """The points' convex hull vertices: a pinhole projection's extremes are among them."""
    from scipy.spatial import ConvexHull
    try:
        return pts[ConvexHull(pts).vertices]
    except Exception:  # flat point sets
        return pts


def _bbox_points(uv: np.ndarray) -> list[int]:
    """BOP's bbox_obj: the box of the projected model (points.xyz's hull), not clipped to the image."""
    if not len(uv) or not np.all(np.isfinite(uv)):
        return [-1, -1, -1, -1]
    x0, y0 = np.floor(uv.min(0) + 0.5).astype(int)
    x1, y1 = np.floor(uv.max(0) + 0.5).astype(int)
    return [int(x0), int(y0), int(x1 - x0 + 1), int(y1 - y0 + 1)]


def _mask_png(mask: np.ndarray) -> bytes:
    from synth.dataset.layout import encode_png
    return encode_png(mask.astype(np.uint8) * 255, sparse=True)


def _dump(obj) -> str:
    return json.dumps(obj, indent=1) + "\n"


class _FrameExporter:
    """Writes one frame's BOP files (images, masks) and returns its JSON entries; one per worker."""

    def __init__(self, src: Path, tmp: Path, split: str, table: dict[int, str], backend: str,
                 keep_distortion: bool, jpeg_quality: int):
        from synth.dataset.layout import DTTDReader
        self.src, self.tmp, self.split, self.table = Path(src), Path(tmp), split, table
        self.keep, self.jpeg_quality = keep_distortion, jpeg_quality
        self.reader = DTTDReader(src)
        self.amodal = AmodalSource(src, table, backend)
        self.pts: dict[int, np.ndarray] = {}
        self.undist: dict = {}

    def undistorter(self, K, dist, W, H) -> Undistorter:
        key = (tuple(np.asarray(K, float).ravel()), tuple(dist), W, H)
        if key not in self.undist:
            self.undist[key] = Undistorter(K, dist, W, H)
        return self.undist[key]

    def frame(self, scene: str, f: int, sid: int, im: int) -> dict:
        from synth.dataset.checks import project_points
        from synth.dataset.layout import encode_png, frame_stem
        from synth.dataset.objects import points
        t0 = time.perf_counter()
        sdir = self.tmp / self.split / f"{sid:06d}"
        d = self.src / "data" / scene / "data"
        stem = frame_stem(f)
        meta = self.reader.meta(scene, f)
        self.reader.frame_meta(scene, f)        # typed once: a malformed meta is one line naming it
        label = cv2.imread(str(d / frame_file("label", f)), cv2.IMREAD_UNCHANGED)
        depth = cv2.imread(str(d / frame_file("depth", f)), cv2.IMREAD_UNCHANGED)
        if label is None or depth is None:
            raise SynthError(f"{d}/{stem}: missing or unreadable label or depth image")
        H, W = label.shape
        K = np.asarray(meta["intrinsic"], float)
        dist = [float(x) for x in meta.get("distortion") or []]
        distorted = any(dist)
        objs = sorted(int(i) for i in meta["objects"])
        for oid in objs:
            if oid not in self.table:
                raise SynthError(f"{d / frame_file('meta', f)}: objects: id {oid} is not in the object list")
        t1 = time.perf_counter()
        n_rendered = self.amodal.rendered
        amodal = self.amodal.masks(scene, f, meta, W, H)
        t2 = time.perf_counter()
        color_bytes = read_bytes(d / frame_file("color", f), f"{d}/{stem}: colour image", confine=False)
        und = None
        if distorted and not self.keep:
            und = self.undistorter(K, dist, W, H)
            color = cv2.imdecode(np.frombuffer(color_bytes, np.uint8), cv2.IMREAD_COLOR)
            ok, buf = cv2.imencode(".jpg", und.colour(color), [cv2.IMWRITE_JPEG_QUALITY, self.jpeg_quality])
            color_bytes = buf.tobytes()
            label, depth = und.nearest(label), und.nearest(depth)
            amodal = {i: und.nearest(m) for i, m in amodal.items()}
        t3 = time.perf_counter()
        atomic_write_bytes(sdir / "rgb" / f"{im:06d}.jpg", color_bytes)
        if und is None:
            atomic_write_bytes(sdir / "depth" / f"{im:06d}.png",
                               read_bytes(d / frame_file("depth", f), f"{d}/{stem}: depth image", confine=False))
        else:
            atomic_write_bytes(sdir / "depth" / f"{im:06d}.png", encode_png(depth))
        cam = {"cam_K": [float(x) for x in K.ravel()], "depth_scale": DEPTH_SCALE}
        if "camera_pose" in meta:
            T_wc = np.asarray(meta["camera_pose"], float)
            R_w2c = T_wc[:3, :3].T
            cam["cam_R_w2c"] = [float(x) for x in R_w2c.ravel()]
            cam["cam_t_w2c"] = [float(x) for x in (-R_w2c @ T_wc[:3, 3] * 1000.0)]
        if self.keep and distorted:
            cam["cam_dist_coeffs"] = dist
        t4 = time.perf_counter()
        gt_list, info_list, anns = [], [], []
        for gt_id, oid in enumerate(objs):
            T = np.asarray(meta["object_poses"][str(oid)], float)
            gt_list.append({"cam_R_m2c": [float(x) for x in T[:3, :3].ravel()],
                            "cam_t_m2c": [float(x) for x in T[:3, 3] * 1000.0], "obj_id": oid})
            vis = label == oid
            am = amodal[oid].astype(bool)
            if oid not in self.pts:
                self.pts[oid] = _hull_points(points(self.src, self.table[oid]))
            uv = project_points(self.pts[oid], T, K, dist if (self.keep and distorted) else [])
            n_all, n_vis = int(np.count_nonzero(am)), int(np.count_nonzero(vis))
            info_list.append({"bbox_obj": _bbox_points(uv), "bbox_visib": _bbox(vis),
                              "px_count_all": n_all, "px_count_valid": int(np.count_nonzero(am & (depth > 0))),
                              "px_count_visib": n_vis, "visib_fract": float(n_vis / n_all) if n_all else 0.0})
            atomic_write_bytes(sdir / "mask" / f"{im:06d}_{gt_id:06d}.png", _mask_png(am))
            atomic_write_bytes(sdir / "mask_visib" / f"{im:06d}_{gt_id:06d}.png", _mask_png(vis))
            anns.append(annotation(0, im, oid, vis))
        t5 = time.perf_counter()
        return {"sid": sid, "im": im, "cam": cam, "gt": gt_list, "info": info_list, "anns": anns,
                "image": {"id": im, "file_name": f"rgb/{im:06d}.jpg", "width": int(W), "height": int(H)},
                "source": f"{scene}/data/{stem}", "undistort": (K.tolist(), dist, W, H) if und is not None else None,
                "camera": {"cx": float(K[0, 2]), "cy": float(K[1, 2]), "depth_scale": DEPTH_SCALE,
                           "fx": float(K[0, 0]), "fy": float(K[1, 1]), "height": int(H), "width": int(W),
                           **({"dist_coeffs": dist} if self.keep and distorted else {})},
                "rendered": self.amodal.rendered - n_rendered,
                "stages": (t1 - t0, t2 - t1, t3 - t2, t4 - t3, t5 - t4)}

    def close(self) -> None:
        self.amodal.close()


_WORKER: dict = {}


def _init_worker(args: tuple) -> None:
    os.environ["LP_NUM_THREADS"] = "1"          # llvmpipe: one thread per worker process
    cv2.setNumThreads(1)
    _WORKER["x"] = _FrameExporter(*args)


def _work(task: tuple) -> dict:
    return _WORKER["x"].frame(*task)


def export_bop(src: str | Path, out: str | Path, *, split: str = "train_pbr", chunk: int = 1000,
               keep_distortion: bool = False, frames: int | None = None, backend: str = "raster",
               jpeg_quality: int = BOP_JPEG_QUALITY, workers: int = 1, progress: bool = False) -> ExportSummary:
    """Export the layout dataset ``src`` to a BOP dataset at ``out`` (a new folder).

    The export is built in a hidden sibling folder and renamed into place when complete, so an
    error or an interruption leaves no half-written ``out``. ``workers`` > 1 spreads the frames
    over that many processes (each with its own renderer for missing amodal masks).
    """
    from synth.dataset.layout import DTTDReader
    from synth.dataset.objects import object_table
    src, out = Path(src), Path(out)
    t_start = time.perf_counter()
    if chunk < 1:
        raise SynthError("--chunk: must be >= 1")
    if workers < 1:
        raise SynthError("--workers: must be >= 1")
    if not split or "/" in split or split.startswith("."):
        raise SynthError(f"--split: {split!r} is not a folder name")
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise SynthError(f"{out}: exists and is not an empty folder; choose another --out")
    reader = DTTDReader(src)
    table = object_table(src)
    todo = layout_frames(reader, frames)
    if not todo:
        raise SynthError(f"{src}: no complete frames to export")
    tmp = out.parent / f".{out.name}.partial{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    ensure_dir(tmp)
    summary = ExportSummary(out=out, undistorted=not keep_distortion)
    stages = {k: 0.0 for k in ("read", "amodal", "undistort", "write", "masks")}
    tasks = [(scene, f, *bop_image_id(g, chunk)) for g, (scene, f) in enumerate(todo)]
    args = (src, tmp, split, table, backend, keep_distortion, jpeg_quality)
    results: dict[int, dict[int, dict]] = {}
    try:
        infos = export_models(src, tmp / "models", table)
        summary.objects = len(infos)
        for sid in sorted({t[2] for t in tasks}):
            for sub in ("rgb", "depth", "mask", "mask_visib"):
                ensure_dir(tmp / split / f"{sid:06d}" / sub)
        bar = _bar(len(tasks), progress)
        workers = max(1, min(workers, len(tasks)))
        if workers == 1:
            x = _FrameExporter(*args)
            try:
                for t in tasks:
                    r = x.frame(*t)
                    results.setdefault(r["sid"], {})[r["im"]] = r
                    bar.update(1)
            finally:
                x.close()
        else:
            import multiprocessing as mp
            from concurrent.futures import ProcessPoolExecutor
            from concurrent.futures.process import BrokenProcessPool
            with ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn"), initializer=_init_worker,
                                     initargs=(args,)) as pool:
                try:
                    for r in pool.map(_work, tasks, chunksize=4):
                        results.setdefault(r["sid"], {})[r["im"]] = r
                        bar.update(1)
                except BrokenProcessPool:
                    raise SynthError("export bop: a worker process died (out of memory?); nothing was kept") \
                        from None
                except BaseException:
                    pool.shutdown(wait=True, cancel_futures=True)
                    raise
        bar.close()
        source_map: dict[str, dict[str, str]] = {}
        camera_json = None
        for sid in sorted(results):
            sdir = tmp / split / f"{sid:06d}"
            ims = [results[sid][im] for im in sorted(results[sid])]
            anns = []
            for r in ims:
                for a in r["anns"]:
                    anns.append(dict(a, id=len(anns) + 1))
                summary.instances += len(r["gt"])
                summary.rendered_amodal += r["rendered"]
                for k, v in zip(stages, r["stages"]):
                    stages[k] += v
                source_map.setdefault(f"{sid:06d}", {})[str(r["im"])] = r["source"]
                if camera_json is None:
                    camera_json = r["camera"]
            atomic_write_text(sdir / "scene_camera.json", _dump({str(r["im"]): r["cam"] for r in ims}))
            atomic_write_text(sdir / "scene_gt.json", _dump({str(r["im"]): r["gt"] for r in ims}))
            atomic_write_text(sdir / "scene_gt_info.json", _dump({str(r["im"]): r["info"] for r in ims}))
            atomic_write_text(sdir / "scene_gt_coco.json", json.dumps(
                {"info": {"description": f"BOP scene {sid:06d} (synth export bop)"},
                 "images": [r["image"] for r in ims], "annotations": anns, "categories": categories(table)}) + "\n")
            und = next((r["undistort"] for r in ims if r["undistort"] is not None), None)
            if und is not None:
                K, dist, W, H = und
                atomic_write_bytes(sdir / "valid_region.png", _mask_png(Undistorter(np.asarray(K), dist, W, H).valid))
            summary.scenes += 1
            summary.images += len(ims)
        atomic_write_text(tmp / "camera.json", _dump(camera_json))
        atomic_write_text(tmp / "synth_export.json", _dump({
            "source": str(src.resolve()), "split": split, "chunk": chunk, "undistorted": bool(not keep_distortion),
            "images": summary.images, "objects": {str(i): n for i, n in sorted(table.items())},
            "sensor": dataset_sensor(src)[0],
            "frames": source_map}))
        atomic_write_text(tmp / "README.md", _readme(src, split, chunk, keep_distortion, summary,
                                                     summary.rendered_amodal))
        if out.exists():
            out.rmdir()                 # empty (checked above)
        os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    summary.seconds = time.perf_counter() - t_start
    summary.bytes = sum(p.stat().st_size for p in out.rglob("*") if p.is_file())
    summary.stage_s = stages
    return summary


def _readme(src: Path, split: str, chunk: int, keep: bool, s: ExportSummary, rendered: int) -> str:
    dist = ("Images are **distorted** as captured/rendered (`--keep-distortion`): BOP assumes a pinhole "
            "camera, so each `scene_camera.json` entry (and `camera.json`) carries the lens coefficients "
            "in the extra key `cam_dist_coeffs` (`dist_coeffs`), OpenCV order (k1, k2, p1, p2, k3, k4, k5, k6)."
            if keep else
            "Images are **undistorted** onto a pinhole camera with the same K (BOP assumes pinhole): colour "
            "bilinear, depth and masks nearest (output pixel = source pixel `round(map_x), round(map_y)` of "
            "`cv2.initUndistortRectifyMap(K, D, None, K)`). Pixels whose source lies outside the distorted "
            "image are invalid: colour black, depth 0, masks 0; `SCENE/valid_region.png` marks the valid "
            "pixels (255). Frames that were pinhole already are copied unchanged.")
    return f"""# BOP export of `{src.name}`

Written by `synth export bop` from a dataset in the unified (DTTD) layout.

- {s.images} images in `{split}/` scene folders of at most {chunk} images (layout frames in order:
  scenes sorted, frames ascending; `synth_export.json` maps each BOP image to its layout frame).
- Object ids are the layout's ids; `models/obj_NNNNNN.ply` in millimetres, origin as the layout's
  models; gt ids index each image's `scene_gt` list (objects sorted by id).
- Depth: uint16, x depth_scale (1.0) = millimetres, 0 = no depth.
- `mask_visib`: the label image's pixels of the object. `mask` (amodal): the renderer's amodal pass
  (the dataset's own where it has one; {rendered} frames rendered from the models at the poses).
  `visib_fract` = visible / amodal pixel count.
- {dist}
"""


class _NoBar:
    def update(self, n):
        pass

    def close(self):
        pass


def _bar(total: int, enabled: bool):
    if not enabled:
        return _NoBar()
    from tqdm import tqdm
    return tqdm(total=total, unit="frame", file=sys.stderr, dynamic_ncols=True)
