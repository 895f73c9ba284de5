"""Object tables and model data of a dataset in the unified layout, as the exporters and the
evaluation read them: ids and names, points, model info, symmetries."""

from __future__ import annotations

import csv
import io
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from synth.assets.model_info import diameter  # noqa: F401  (one implementation; re-exported)
from synth.confinement import read_text
from synth.errors import SynthError


def read_object_ids(csv_path: str | Path) -> dict[int, str]:
    """An ``objectids.csv`` ("id,name" header, then one "ID,NAME" row per object) as {id: name}."""
    csv_path = Path(csv_path)
    out: dict[int, str] = {}
    try:
        rows = list(csv.reader(io.StringIO(read_text(csv_path, str(csv_path)), newline="")))
    except csv.Error as exc:
        raise SynthError(f"{csv_path}: not a CSV table ({exc})") from None
    for n, row in enumerate(rows, start=1):
        if not row or (n == 1 and row[0].strip().lower() == "id"):
            continue
        try:
            i = int(row[0])
        except ValueError:
            raise SynthError(f"{csv_path}: line {n}: id {row[0]!r} is not an integer") from None
        if len(row) < 2 or not row[1].strip():
            raise SynthError(f"{csv_path}: line {n}: id {i} has no name")
        if i < 1 or i > 65535 or i in out:
            raise SynthError(f"{csv_path}: line {n}: id {i} is {'repeated' if i in out else 'outside 1..65535'}")
        out[i] = row[1].strip()
    return out


def object_table(root: str | Path) -> dict[int, str]:
    """Layout object id -> name: ``objects/objectids.csv`` ("id,name") where the dataset has one
    (ids need not be consecutive), else ``classes.txt`` (id = line number)."""
    root = Path(root)
    csv_path = root / "objects" / "objectids.csv"
    if csv_path.is_file():
        return read_object_ids(csv_path)
    from synth.dataset.layout import read_classes
    if not (root / "classes.txt").is_file():
        raise SynthError(f"{root}: not a dataset in the unified layout (no classes.txt or objects/objectids.csv)")
    return dict(enumerate(read_classes(root), start=1))


def model_file(root: str | Path, name: str) -> Path | None:
    d = Path(root) / "objects" / name
    for suf in (".obj", ".ply", ".glb", ".gltf"):
        if (d / f"{name}{suf}").is_file():
            return d / f"{name}{suf}"
    return None


def model_info(root: str | Path, name: str) -> dict:
    p = Path(root) / "objects" / name / "model_info.json"
    if p.is_file():
        try:
            return json.loads(p.read_text())
        except json.JSONDecodeError as exc:
            raise SynthError(f"{p}: not valid JSON ({exc.msg}, line {exc.lineno})") from None
    return {}


def points(root: str | Path, name: str) -> np.ndarray:
    p = Path(root) / "objects" / name / "points.xyz"
    if not p.is_file():
        raise SynthError(f"{p}: model points not found")
    try:
        pts = np.loadtxt(p, dtype=np.float64, ndmin=2)[:, :3]
    except ValueError as exc:
        raise SynthError(f"{p}: unreadable points ({exc})") from None
    if not len(pts):
        raise SynthError(f"{p}: no points")
    return pts


def _rot180(axis: int) -> np.ndarray:
    r = -np.eye(3)
    r[axis, axis] = 1.0
    return r


@dataclass(frozen=True)
class Symmetries:
    """Symmetries in BOP's form, in metres: continuous ``(axis, offset)`` and discrete 4x4."""

    continuous: tuple[tuple[tuple[float, float, float], tuple[float, float, float]], ...] = ()
    discrete: tuple[np.ndarray, ...] = ()

    @property
    def symmetric(self) -> bool:
        return bool(self.continuous or self.discrete)


def symmetries(info: dict, pts: np.ndarray | None = None) -> Symmetries:
    """The symmetries a model info declares.

    Explicit ``symmetries_continuous`` / ``symmetries_discrete`` (BOP's keys, metres) win; else
    the registry's ``symmetry`` label: ``cylinder`` = continuous about the bounding box axis
    whose two cross-extents are the most equal, through the box centre; ``box`` = the three
    180-degree turns about the box centre's axes; ``none`` (or no key) = not symmetric.
    """
    cont, disc = [], []
    for s in info.get("symmetries_continuous") or []:
        cont.append((tuple(float(v) for v in s["axis"]), tuple(float(v) for v in s.get("offset", (0, 0, 0)))))
    for m in info.get("symmetries_discrete") or []:
        disc.append(np.asarray(m, float).reshape(4, 4))
    if cont or disc:
        return Symmetries(tuple(cont), tuple(disc))
    label = str(info.get("symmetry", "none")).lower()
    if label not in ("cylinder", "box"):
        return Symmetries()
    if "min" in info and "max" in info:
        lo, hi = np.asarray(info["min"], float), np.asarray(info["max"], float)
    elif pts is not None:
        lo, hi = pts.min(0), pts.max(0)
    else:
        return Symmetries()
    centre, ext = (lo + hi) / 2, hi - lo
    if label == "cylinder":
        def spread(a):
            i, j = [k for k in range(3) if k != a]
            return abs(ext[i] - ext[j]) / max(ext[i], ext[j], 1e-12)
        axis = min(range(3), key=spread)
        vec = [0.0, 0.0, 0.0]
        vec[axis] = 1.0
        return Symmetries(((tuple(vec), tuple(float(c) for c in centre)),))
    mats = []
    for axis in range(3):
        m = np.eye(4)
        m[:3, :3] = _rot180(axis)
        m[:3, 3] = centre - m[:3, :3] @ centre
        mats.append(m)
    return Symmetries(discrete=tuple(mats))
