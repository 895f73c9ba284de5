"""BOP scene folders -> the layout.

Conventions followed (BOP format documentation, ``shared/reference/bop-format.md``):
- ``scene_camera.json``: per image id, ``cam_K`` (9 numbers, row-major) and ``depth_scale``
  (raw depth x depth_scale = millimetres); intrinsics are taken per image.
- ``scene_gt.json``: per image id, a list of ``{obj_id, cam_R_m2c (9, row-major), cam_t_m2c (mm)}``;
  the GT id is the index in that list. Poses become T_cam_obj in metres.
- ``rgb/IMID.png|jpg`` (or ``gray/``), ``depth/IMID.png`` (uint16), optional ``mask_visib/IMID_GTID.png``.
- ``models/obj_OBJID.ply`` in millimetres, ``models/models_info.json``.
- SOURCE is a scene folder, a split folder, or a dataset root (``--split``, default the only one).
- Object ids are BOP's (1-based) and stay the layout's ids; images are pinhole (distortion ``[]``)
  unless an entry carries ``cam_dist_coeffs`` (``synth export bop --keep-distortion`` writes it).
- ``cam_R_m2c`` is projected onto SO(3) (public annotations are rounded: det(R) off 1 by a few
  1e-3); the deviation goes into the frame's ``quality``, and above 1e-2 into a warning.
- A dataset written by ``synth export bop`` (``synth_export.json`` beside the split) comes back
  with its object names and the layout scenes and frames it was exported from.
The layout keeps one pose per object id per frame: a second instance of the same object in one
image is not imported and is listed in the frame's ``source.dropped_instances``.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from synth.confinement import read_text
from synth.dataset.importers.common import SourceFrame, SourceModel
from synth.errors import SynthError


def _json(path: Path) -> dict:
    """A BOP JSON file, which is always an object (keyed by image or object id)."""
    if not path.exists():
        raise SynthError(f"{path}: file not found")
    try:
        data = json.loads(read_text(path, str(path), confine=False))
    except json.JSONDecodeError as exc:
        raise SynthError(f"{path}: not valid JSON ({exc.msg}, line {exc.lineno})") from None
    except RecursionError:
        raise SynthError(f"{path}: nested too deeply") from None
    if not isinstance(data, dict):
        raise SynthError(f"{path}: expected a JSON object keyed by id, got {type(data).__name__}")
    return data


def _scenes_in(folder: Path) -> list[Path]:
    return sorted(p for p in folder.iterdir() if p.is_dir() and (p / "scene_gt.json").is_file())


def resolve_source(source: Path, split: str | None = None) -> Path:
    """The scene folder or split folder to read: ``source`` itself when it is one, else (a BOP
    dataset root) its split ``split``, by default the only split present."""
    source = Path(source)
    if not source.is_dir():
        raise SynthError(f"{source}: BOP source folder not found")
    if split is not None:
        if (source / "scene_gt.json").is_file() or (_scenes_in(source) and source.name == split):
            return source
        cand = source / split
        if not (cand.is_dir() and _scenes_in(cand)):
            have = [p.name for p in sorted(source.iterdir()) if p.is_dir() and _scenes_in(p)]
            raise SynthError(f"{cand}: --split: no BOP scene folders there"
                             + (f" (splits present: {', '.join(have)})" if have else ""))
        return cand
    if (source / "scene_gt.json").is_file() or _scenes_in(source):
        return source
    splits = [p for p in sorted(source.iterdir()) if p.is_dir() and _scenes_in(p)]
    if len(splits) == 1:
        return splits[0]
    if len(splits) > 1:
        raise SynthError(f"{source}: a BOP dataset with splits {', '.join(p.name for p in splits)}; "
                         f"choose one with --split")
    raise SynthError(f"{source}: no BOP scene folders (NNNNNN/scene_gt.json), here or in a split folder "
                     f"(train_pbr/, test/, ...)")


def scene_folders(source: Path) -> list[Path]:
    source = Path(source)
    if (source / "scene_gt.json").is_file():
        return [source]
    if not source.is_dir():
        raise SynthError(f"{source}: BOP source folder not found")
    scenes = _scenes_in(source)
    if not scenes:
        raise SynthError(f"{source}: no BOP scene folders (NNNNNN/scene_gt.json)")
    return scenes


EXPORT_FILE = "synth_export.json"


def export_record(split_dir: Path) -> dict | None:
    """What ``synth export bop`` recorded beside the split (``synth_export.json``): the layout
    frame of each BOP image and the object names; None for a BOP dataset from elsewhere."""
    for c in (split_dir.parent / EXPORT_FILE, split_dir.parent.parent / EXPORT_FILE):
        if c.is_file():
            rec = _json(c)
            frames = rec.get("frames")
            if not isinstance(frames, dict) or not all(isinstance(v, dict) for v in frames.values()):
                raise SynthError(f"{c}: frames: expected a mapping of BOP scene -> image id -> layout frame")
            if rec.get("split") not in (None, split_dir.name):
                return None                 # the record of another split
            return rec
    return None


def find_models(source: Path, models: Path | None) -> Path:
    if models is not None:
        cands = [Path(models)]
    else:
        s = Path(source).resolve()
        cands = [s / "models", s.parent / "models", s.parent.parent / "models"]
    for c in cands:
        if (c / "models_info.json").is_file():
            return c
    raise SynthError(f"{cands[0]}: no BOP models folder with models_info.json (give --models DIR)")


def _image(folder: Path, im_id: int, kinds=("rgb", "gray")) -> Path:
    for kind in kinds:
        for suf in (".png", ".jpg", ".jpeg", ".tif"):
            p = folder / kind / f"{im_id:06d}{suf}"
            if p.is_file():
                return p
    raise SynthError(f"{folder / kinds[0] / f'{im_id:06d}.png'}: image not found (image id {im_id})")


def read_color(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise SynthError(f"{path}: cannot read image")
    if img.dtype == np.uint16:
        img = (img >> 8).astype(np.uint8)
    if img.ndim == 2:
        return np.repeat(img[:, :, None], 3, axis=2)
    return np.ascontiguousarray(img[:, :, 2::-1])


def read_depth(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None or img.ndim != 2:
        raise SynthError(f"{path}: cannot read a single-channel depth image")
    return img


def depth_to_mm(raw: np.ndarray, scale_to_mm: float) -> np.ndarray:
    mm = np.rint(raw.astype(np.float64) * scale_to_mm)
    return np.clip(mm, 0, 65535).astype(np.uint16)


#: a cam_R_m2c further than this from orthonormal (max |R^T R - I|) is not a rotation: refused
ROTATION_REFUSE = 0.1


def project_rotation(R: np.ndarray) -> np.ndarray:
    """The nearest rotation to ``R`` in the Frobenius norm (SVD: U V^T, det +1)."""
    U, _, Vt = np.linalg.svd(R)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt


def pose_from_bop(gt: dict, where: str, notes: dict | None = None) -> np.ndarray:
    """T_cam_obj (metres) of one ``scene_gt`` entry. Public annotations are not exactly
    orthonormal (rounded, fitted): R is projected onto SO(3); the original deviation
    (``det``, ``max |R^T R - I|``) goes into ``notes`` when given. A mirror, or a matrix further than
    :data:`ROTATION_REFUSE` from orthonormal, is refused."""
    try:
        R = np.asarray(gt["cam_R_m2c"], float).reshape(3, 3)     # row-major
        t = np.asarray(gt["cam_t_m2c"], float).reshape(3) / 1000.0   # mm -> m
    except (KeyError, ValueError, TypeError, OverflowError):
        raise SynthError(f"{where}: needs cam_R_m2c (9 numbers) and cam_t_m2c (3 numbers)") from None
    if not (np.isfinite(R).all() and np.isfinite(t).all()):
        raise SynthError(f"{where}: cam_R_m2c / cam_t_m2c hold non-finite numbers (NaN or infinity)")
    err = float(np.abs(R.T @ R - np.eye(3)).max())
    det = float(np.linalg.det(R))
    if err > ROTATION_REFUSE or det <= 0:
        raise SynthError(f"{where}: cam_R_m2c is not a rotation (det {det:.4g}, max |R^T R - I| "
                         f"{err:.3g})")
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = (project_rotation(R) if err > 0 else R), t
    if notes is not None and err > 0:
        notes.update({"det": round(det, 9), "orthonormality_error": round(err, 9),
                      "projection_change": round(float(np.abs(T[:3, :3] - R).max()), 9)})
    return T


def _camera(cam: dict, where: str) -> tuple[np.ndarray, float]:
    """(K, depth_scale) of one image; a K without a positive finite focal length, or a depth
    scale that is not a finite number > 0 (0 would make every depth pixel 0), is refused."""
    try:
        K = np.asarray(cam["cam_K"], float).reshape(3, 3)           # row-major
        depth_scale = float(cam.get("depth_scale", 1.0))
    except (ValueError, TypeError, OverflowError):
        raise SynthError(f"{where}: cam_K must be 9 numbers and depth_scale a number") from None
    if not np.isfinite(K).all() or not (K[0, 0] > 0 and K[1, 1] > 0):
        raise SynthError(f"{where}: cam_K: fx and fy must be finite and > 0, got {K[0, 0]:g}, {K[1, 1]:g}")
    if not (np.isfinite(depth_scale) and depth_scale > 0):
        raise SynthError(f"{where}: depth_scale: must be a finite number > 0 (raw depth x depth_scale = mm), "
                         f"got {depth_scale:g}")
    return K, depth_scale


def _obj_id(gt, where: str) -> int:
    oid = gt.get("obj_id") if isinstance(gt, dict) else None
    if not isinstance(oid, int) or isinstance(oid, bool) or not 1 <= oid <= 65535:
        raise SynthError(f"{where}: obj_id: must be an integer in 1..65535, got {str(oid)[:40]!r}")
    return oid


def plan(source: Path) -> list[tuple[Path, int]]:
    """(scene folder, image id) of every image, in order."""
    out = []
    for sc in scene_folders(source):
        gt = _json(sc / "scene_gt.json")
        bad = [k for k in gt if not k.isdigit()]
        if bad:
            raise SynthError(f"{sc / 'scene_gt.json'}: image ids are the keys, digits only; got {str(bad[:1] or gt)[:40]}")
        if not all(isinstance(v, list) for v in gt.values()):
            raise SynthError(f"{sc / 'scene_gt.json'}: each image's entry is a list of object annotations")
        out.extend((sc, int(k)) for k in sorted(gt, key=int))
    return out


def load_models(models_dir: Path, ids: set[int], names: dict | None = None) -> dict[int, SourceModel]:
    """``models/obj_OBJID.ply`` (mm) of every id; named ``obj_OBJID`` unless ``names`` (an
    export's record) gives the layout name."""
    from synth.assets.checks import check_name
    info = _json(models_dir / "models_info.json")
    names = names or {}
    out = {}
    for i in sorted(ids):
        if str(i) not in info:
            raise SynthError(f"{models_dir / 'models_info.json'}: no entry for obj_id {i}")
        ply = models_dir / f"obj_{i:06d}.ply"
        if not ply.is_file():
            raise SynthError(f"{ply}: model file not found (obj_id {i})")
        name = names.get(str(i))
        name = check_name(name, f"{EXPORT_FILE}: objects.{i}", "object name") if name else f"obj_{i:06d}"
        out[i] = SourceModel(i, name, ply, scale=0.001)
    return out


def _distortion(cam: dict, where: str) -> list[float]:
    """``cam_dist_coeffs`` (an extra key ``synth export bop --keep-distortion`` writes: OpenCV order), else []."""
    d = cam.get("cam_dist_coeffs")
    if d is None:
        return []
    try:
        out = [float(x) for x in d]
    except (TypeError, ValueError):
        raise SynthError(f"{where}: cam_dist_coeffs: must be a list of numbers") from None
    if len(out) not in (4, 5, 8) or not all(np.isfinite(out)):
        raise SynthError(f"{where}: cam_dist_coeffs: needs 4, 5 or 8 finite OpenCV coefficients, got {len(out)}")
    return out


def _layout_frame(record: dict | None, sc: Path, im: int) -> tuple[str, int] | None:
    """(layout scene, frame) the export took BOP image ``im`` of scene ``sc`` from."""
    if record is None:
        return None
    src = record["frames"].get(sc.name, {}).get(str(im))
    if not isinstance(src, str) or src.count("/") != 2:
        return None
    scene, _, stem = src.split("/")
    return (scene, int(stem)) if stem.isdigit() else None


def frames(items: list[tuple[Path, int]], prefix: str, record: dict | None = None):
    cache: dict[Path, tuple[dict, dict]] = {}
    for sc, im in items:
        if sc not in cache:
            cache[sc] = (_json(sc / "scene_camera.json"), _json(sc / "scene_gt.json"))
        cams, gts = cache[sc]
        where = f"{sc / 'scene_camera.json'}: image {im}"
        cam = cams.get(str(im))
        if cam is None or "cam_K" not in cam:
            raise SynthError(f"{where}: no cam_K")
        K, depth_scale = _camera(cam, where)
        dist = _distortion(cam, where)
        rgb_path = _image(sc, im)
        depth_path = sc / "depth" / f"{im:06d}.png"
        color = read_color(rgb_path)
        depth = depth_to_mm(read_depth(depth_path), depth_scale)
        poses, masks, gt_ids, dropped, notes = {}, {}, {}, [], {}
        for g, gt in enumerate(gts[str(im)]):
            oid = _obj_id(gt, f"{sc / 'scene_gt.json'}: image {im}, gt {g}")
            if oid in poses:
                dropped.append({"gt_id": g, "obj_id": oid})
                continue
            note: dict = {}
            poses[oid] = pose_from_bop(gt, f"{sc / 'scene_gt.json'}: image {im}, gt {g}", note)
            if note:
                note["where"] = f"{sc / 'scene_gt.json'}: image {im}, gt {g}"
                notes[oid] = {"rotation": note}
            gt_ids[str(oid)] = g
            mp = sc / "mask_visib" / f"{im:06d}_{g:06d}.png"
            if mp.is_file():
                m = cv2.imread(str(mp), cv2.IMREAD_UNCHANGED)
                if m is not None:
                    masks[oid] = (m.reshape(m.shape[:2]) if m.ndim == 3 else m) > 0
        src = {"format": "bop", "file": str(rgb_path.relative_to(sc.parent)), "scene_id": int(sc.name)
               if sc.name.isdigit() else sc.name, "im_id": im, "depth_scale": depth_scale, "gt_ids": gt_ids}
        if dropped:
            src["dropped_instances"] = dropped
        back = _layout_frame(record, sc, im)
        if back is not None:
            src["exported_from"] = f"{back[0]}/data/{back[1]:05d}"
            name = back[0]
        else:
            name = f"{prefix}_{int(sc.name):06d}" if sc.name.isdigit() else f"{prefix}_{sc.name}"
        yield SourceFrame(name, color, depth, K, dist, poses, src, masks=masks, notes=notes)


def open_source(source: Path, models: Path | None, select, split: str | None = None):
    """(frames iterator, models, fingerprint) for ``synth import bop``: ``source`` is a scene
    folder, a split folder, or a BOP dataset root (its split ``split``, by default the only one)."""
    source = resolve_source(Path(source), split)
    items = select(plan(source))
    ids = set()
    gts: dict[Path, dict] = {}
    for sc, im in items:
        if sc not in gts:
            gts[sc] = _json(sc / "scene_gt.json")
        gt = gts[sc]
        ids.update(_obj_id(g, f"{sc / 'scene_gt.json'}: image {im}, gt {k}") for k, g in enumerate(gt[str(im)]))
    mdir = find_models(source, models)
    split_dir = source if not (source / "scene_gt.json").is_file() else source.parent
    record = export_record(split_dir)
    split_name = split_dir.name.lower()
    prefix = "bop_synthetic" if ("pbr" in split_name or "synt" in split_name) else "bop"   # DTTD routes by the word
    names = record.get("objects") if record and isinstance(record.get("objects"), dict) else None
    return frames(items, prefix, record), load_models(mdir, ids, names), {
        "format": "bop", "source": str(source.resolve()), "models": str(mdir.resolve()), "frames": len(items),
        "split": split_dir.name, "dataset": split_dir.parent.name, "from_export": record is not None,
        **({"sensor": record["sensor"]} if record and isinstance(record.get("sensor"), str) else {})}
