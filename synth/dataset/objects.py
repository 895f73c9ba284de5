"""Object tables and model data of a dataset in the unified layout, as the exporters and the
evaluation read them: ids and names, points, model info, symmetries."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from synth.assets.model_info import diameter  # noqa: F401  (one implementation; re-exported)
from synth.errors import SynthError
from synth.library_format import object_table, read_object_ids  # noqa: F401  (re-exported)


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
