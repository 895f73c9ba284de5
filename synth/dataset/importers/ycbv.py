"""YCB-Video-style frames -> the layout.

Conventions followed (YCB-Video / PoseCNN):
- per frame ``NNNNNN-color.png``, ``NNNNNN-depth.png`` (uint16; raw / ``factor_depth`` = metres),
  ``NNNNNN-label.png`` (per-pixel class index, 0 = background) and ``NNNNNN-meta.mat`` with
  ``poses`` (3x4xN, [R|t] object -> camera, metres), ``cls_indexes`` (N, 1-based indices into the
  class list), ``intrinsic_matrix`` (3x3) and ``factor_depth``.
- the class list is ``classes.txt`` (one name per line, line 1 = class 1): in the models folder,
  or ``image_sets/classes.txt`` beside it; without one, YCB-Video's own 21 classes
  (:data:`YCBV_CLASSES`, fixed and public: ``002_master_chef_can`` = 1 ... ``061_foam_brick`` = 21).
  Every ``cls_indexes`` entry must name a class with a model folder. The layout keeps the class
  indices as its ids.
- models: ``models/NAME/`` with ``points.xyz`` (metres) and/or a mesh (``textured.obj``,
  ``NAME.obj``, any OBJ/PLY; metres). Without a mesh, labels come from the label image only
  and the residual is measured to the local plane of the model points (PCA of 8 neighbours).
SOURCE is one video folder (``data/0048``), a folder of them (``data/``), or the dataset root.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from synth.dataset.importers.bop import depth_to_mm, read_color, read_depth
from synth.dataset.importers.common import SourceFrame, SourceModel
from synth.errors import SynthError

MESH_NAMES = ("textured.obj", "textured_simple.obj")

#: YCB-Video's class list (PoseCNN's ``image_sets/classes.txt``): class index = position + 1.
YCBV_CLASSES = ("002_master_chef_can", "003_cracker_box", "004_sugar_box", "005_tomato_soup_can",
                "006_mustard_bottle", "007_tuna_fish_can", "008_pudding_box", "009_gelatin_box",
                "010_potted_meat_can", "011_banana", "019_pitcher_base", "021_bleach_cleanser", "024_bowl",
                "025_mug", "035_power_drill", "036_wood_block", "037_scissors", "040_large_marker",
                "051_large_clamp", "052_extra_large_clamp", "061_foam_brick")


def videos(source: Path) -> list[Path]:
    source = Path(source)
    if not source.is_dir():
        raise SynthError(f"{source}: YCB-Video source folder not found")
    if any(source.glob("*-meta.mat")):
        return [source]
    base = source / "data" if (source / "data").is_dir() else source
    vids = sorted(p for p in base.iterdir() if p.is_dir() and any(p.glob("*-meta.mat")))
    if not vids:
        raise SynthError(f"{source}: no YCB-Video frames (NNNNNN-meta.mat)")
    return vids


def plan(source: Path) -> list[Path]:
    """The ``-meta.mat`` file of every frame, in order."""
    return [m for v in videos(source) for m in sorted(v.glob("*-meta.mat"))]


def find_models(source: Path, models: Path | None) -> Path:
    s = Path(source).resolve()
    cands = [Path(models)] if models is not None else [p / "models" for p in (s, s.parent, s.parent.parent)]
    for c in cands:
        if c.is_dir():
            return c
    raise SynthError(f"{cands[0]}: YCB-Video models folder not found (give --models DIR)")


def read_classes(models_dir: Path, source: Path) -> tuple[list[str], str]:
    """(class names, where they came from): a ``classes.txt`` where one is given, else
    YCB-Video's own list (``"builtin"``)."""
    s = Path(source).resolve()
    for c in (models_dir / "classes.txt", models_dir.parent / "image_sets" / "classes.txt",
              s / "image_sets" / "classes.txt", s.parent / "image_sets" / "classes.txt",
              s.parent.parent / "image_sets" / "classes.txt"):
        if c.is_file():
            names = [n.strip() for n in c.read_text().splitlines() if n.strip()]
            if not names:
                raise SynthError(f"{c}: the class list is empty")
            return names, str(c.resolve())
    return list(YCBV_CLASSES), "builtin"


def load_models(models_dir: Path, classes: list[str], ids: dict[int, Path], classes_from: str = "builtin"
                ) -> dict[int, SourceModel]:
    """The model of every class index in ``ids`` (index -> the first meta.mat naming it)."""
    out = {}
    which = "YCB-Video's class list (no classes.txt given)" if classes_from == "builtin" else classes_from
    for i in sorted(ids):
        if not 1 <= i <= len(classes):
            raise SynthError(f"{ids[i]}: cls_indexes: class {i} is outside {which} (1..{len(classes)})")
        name = classes[i - 1]
        d = models_dir / name
        if not d.is_dir():
            raise SynthError(f"{ids[i]}: cls_indexes: class {i} ({name}, from {which}) has no model folder "
                             f"{d}")
        mesh = next((d / n for n in MESH_NAMES + (f"{name}.obj", f"{name}.ply") if (d / n).is_file()), None)
        if mesh is None:
            mesh = next(iter(sorted(p for p in d.iterdir() if p.suffix.lower() in (".obj", ".ply"))), None)
        pts = d / "points.xyz"
        if mesh is None and not pts.is_file():
            raise SynthError(f"{d}: neither points.xyz nor a mesh (class {i})")
        out[i] = SourceModel(i, name, mesh, 1.0, pts if pts.is_file() else None)
    return out


def read_meta(path: Path) -> dict:
    from scipy.io import loadmat
    try:
        m = loadmat(str(path))
    except Exception as exc:
        raise SynthError(f"{path}: cannot read MAT file ({type(exc).__name__}: {exc})") from None
    for k in ("poses", "cls_indexes", "intrinsic_matrix", "factor_depth"):
        if k not in m:
            raise SynthError(f"{path}: {k}: missing")
    cls = np.asarray(m["cls_indexes"]).astype(np.int64).ravel()
    poses = np.asarray(m["poses"], float)
    if poses.ndim == 2:
        poses = poses[:, :, None]
    if poses.shape[:2] != (3, 4) or poses.shape[2] != len(cls):
        raise SynthError(f"{path}: poses: expected 3x4x{len(cls)}, got {'x'.join(map(str, poses.shape))}")
    return {"cls": cls, "poses": poses, "K": np.asarray(m["intrinsic_matrix"], float).reshape(3, 3),
            "factor_depth": float(np.asarray(m["factor_depth"]).ravel()[0])}


def ids_in(metas: list[Path]) -> dict[int, Path]:
    """Every class index the frames name -> the first meta.mat naming it."""
    out: dict[int, Path] = {}
    for p in metas:
        for c in read_meta(p)["cls"]:
            out.setdefault(int(c), p)
    return out


def frames(metas: list[Path], prefix: str):
    for mp in metas:
        stem = mp.name[: -len("-meta.mat")]
        base = mp.parent
        meta = read_meta(mp)
        color = read_color(base / f"{stem}-color.png")
        depth = depth_to_mm(read_depth(base / f"{stem}-depth.png"), 1000.0 / meta["factor_depth"])
        lab_path = base / f"{stem}-label.png"
        label = None
        if lab_path.is_file():
            label = cv2.imread(str(lab_path), cv2.IMREAD_UNCHANGED)
            if label is None or label.ndim != 2:
                raise SynthError(f"{lab_path}: cannot read a single-channel label image")
            label = label.astype(np.uint16)
        poses = {}
        for k, c in enumerate(meta["cls"]):
            T = np.eye(4)
            T[:3, :4] = meta["poses"][:, :, k]
            poses[int(c)] = T
        src = {"format": "ycbv", "file": f"{base.name}/{stem}-color.png", "video": base.name, "frame": stem,
               "factor_depth": meta["factor_depth"], "cls_indexes": [int(c) for c in meta["cls"]]}
        yield SourceFrame(f"{prefix}_{base.name}", color, depth, meta["K"], [], poses, src, label=label)


def open_source(source: Path, models: Path | None, select):
    source = Path(source)
    metas = select(plan(source))
    mdir = find_models(source, models)
    classes, classes_from = read_classes(mdir, source)
    ids = ids_in(metas)
    prefix = "ycbv_synthetic" if "syn" in Path(source).resolve().name.lower() else "ycbv"
    return frames(metas, prefix), load_models(mdir, classes, ids, classes_from), {
        "format": "ycbv", "source": str(source.resolve()), "models": str(mdir.resolve()), "frames": len(metas),
        "classes": classes_from}
