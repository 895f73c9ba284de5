"""Model info (``model_info.json``): one typed record, one function that computes it.

:func:`compute_model_info` is the only place extents, diameter and resting poses are computed -
for the bundled library (``scripts/make_assets.py``), for models the registry loads without a
``model_info.json`` and for ``synth repair``'s output. :class:`ModelInfo` converts to and from
JSON (a file read and written again keeps its bytes: keys keep their order, unknown keys are
kept as they are) and scales (:meth:`ModelInfo.scaled`: every length, the resting poses'
translations and the symmetries' offsets).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

# The order of the keys of a freshly computed record (a record read from JSON keeps its file's).
_ORDER = ("name", "diameter", "extents", "min", "max", "faces", "symmetry", "stable_poses",
          "symmetries_continuous", "symmetries_discrete")
SYMMETRY_LABELS = ("none", "cylinder", "box")


@dataclass(frozen=True)
class StablePose:
    """A resting pose: ``T`` = T_support_obj (4x4; the support plane is z = 0), its probability."""

    T: np.ndarray
    probability: float

    def rigid(self) -> np.ndarray:
        """``T`` with its rotation made orthonormal again (files store it rounded)."""
        T = np.array(self.T, float)
        U, _, Vt = np.linalg.svd(T[:3, :3])
        T[:3, :3] = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
        return T


@dataclass(frozen=True)
class ModelInfo:
    """A model's size, resting poses and symmetries, in metres, in the model's own frame."""

    diameter: float | None                  # None only when read from a file that lacks it
    extents: tuple[float, float, float] | None
    min: tuple[float, float, float] | None = None
    max: tuple[float, float, float] | None = None
    stable_poses: tuple[StablePose, ...] = ()
    symmetry: str | None = None                       # the registry's label: none / cylinder / box
    symmetries_continuous: tuple[dict, ...] | None = None   # BOP's form: {"axis": [..], "offset": [..] (m)}
    symmetries_discrete: tuple[tuple[float, ...], ...] | None = None   # BOP's form: flat 4x4, metres
    name: str | None = None
    faces: int | None = None
    extra: dict[str, Any] = field(default_factory=dict)   # every other key, as it came
    key_order: tuple[str, ...] = ()                        # the key order of the JSON it came from

    # --- JSON -------------------------------------------------------------------------------------
    @classmethod
    def from_json(cls, d: dict) -> "ModelInfo":
        known = {k: d[k] for k in _ORDER if k in d}
        poses = tuple(StablePose(np.asarray(p["T"], float), p["probability"]) for p in known.get("stable_poses", []))
        cont = known.get("symmetries_continuous")
        disc = known.get("symmetries_discrete")
        return cls(
            diameter=d.get("diameter"), extents=tuple(d["extents"]) if "extents" in d else None,
            min=tuple(d["min"]) if "min" in d else None, max=tuple(d["max"]) if "max" in d else None,
            stable_poses=poses, symmetry=d.get("symmetry"),
            symmetries_continuous=None if cont is None else tuple(dict(s) for s in cont),
            symmetries_discrete=None if disc is None else tuple(tuple(m) for m in disc),
            name=d.get("name"), faces=d.get("faces"),
            extra={k: v for k, v in d.items() if k not in _ORDER}, key_order=tuple(d))

    def to_json(self) -> dict:
        values: dict[str, Any] = {
            "name": self.name, "diameter": self.diameter, "extents": list(self.extents),
            "min": None if self.min is None else list(self.min), "max": None if self.max is None else list(self.max),
            "faces": self.faces, "symmetry": self.symmetry,
            "stable_poses": [{"T": np.asarray(p.T).tolist(), "probability": p.probability} for p in self.stable_poses],
            "symmetries_continuous": None if self.symmetries_continuous is None
            else [dict(s) for s in self.symmetries_continuous],
            "symmetries_discrete": None if self.symmetries_discrete is None
            else [list(m) for m in self.symmetries_discrete],
        }
        values = {k: v for k, v in values.items() if v is not None}
        if not self.stable_poses and self.key_order and "stable_poses" not in self.key_order:
            del values["stable_poses"]                      # a file without the key stays without it
        values.update(self.extra)
        order = [k for k in self.key_order if k in values] + [k for k in (*_ORDER, *self.extra) if k in values]
        return {k: values[k] for k in dict.fromkeys(order)}

    # --- derived ----------------------------------------------------------------------------------
    def with_(self, **changes) -> "ModelInfo":
        return replace(self, **changes)

    def scaled(self, s: float) -> "ModelInfo":
        """The info of the model scaled by ``s`` (lengths, pose translations, symmetry offsets;
        ``area`` and ``volume`` where present), recording ``scale_applied``."""
        if s == 1.0:
            return self
        vec = lambda v: None if v is None else tuple(x * s for x in v)   # noqa: E731
        num = lambda x: None if x is None else x * s                      # noqa: E731
        poses = []
        for p in self.stable_poses:
            T = np.array(p.T, float)
            T[:3, 3] *= s
            poses.append(StablePose(T, p.probability))
        cont = None if self.symmetries_continuous is None else tuple(
            dict(c, offset=[x * s for x in c["offset"]]) if "offset" in c else dict(c)
            for c in self.symmetries_continuous)
        disc = None if self.symmetries_discrete is None else tuple(
            tuple(x * s if i in (3, 7, 11) else x for i, x in enumerate(m)) for m in self.symmetries_discrete)
        extra = dict(self.extra)
        extra["scale_applied"] = s
        for k, p in (("centre", 1), ("area", 2), ("volume", 3)):
            if k in extra:
                extra[k] = [x * s for x in extra[k]] if isinstance(extra[k], list) else extra[k] * s ** p
        return replace(self, diameter=num(self.diameter), extents=vec(self.extents), min=vec(self.min),
                       max=vec(self.max), stable_poses=tuple(poses), symmetries_continuous=cont,
                       symmetries_discrete=disc, extra=extra)


def diameter(points: np.ndarray) -> float:
    """Largest distance between two points (over their convex hull's vertices, in blocks)."""
    from scipy.spatial import ConvexHull
    pts = np.asarray(points, np.float64)
    try:
        hv = pts[ConvexHull(pts).vertices]
    except Exception:  # flat or degenerate point sets
        hv = pts
    best = 0.0
    for i in range(0, len(hv), 512):            # blocks keep memory small for big hulls
        d = ((hv[i:i + 512, None, :] - hv[None, :, :]) ** 2).sum(-1)
        best = max(best, float(d.max()))
    return float(np.sqrt(best))


def stable_poses(vertices: np.ndarray, faces: np.ndarray, min_probability: float = 0.02,
                 most: int = 8) -> list[tuple[np.ndarray, float]]:
    """Resting poses on a plane (T_support_obj, plane z = 0) with their probabilities, most
    likely first (trimesh's quasi-static drop on the convex hull); none for degenerate hulls."""
    import trimesh
    V = np.asarray(vertices, np.float64)
    if not len(V) or not np.isfinite(V).all():
        return []
    tm = trimesh.Trimesh(V, faces, process=True)   # merged copy: the hull needs topology
    # trimesh's drop loops without end on a degenerate hull or a centre of mass outside it
    # (inward-wound, open or flat meshes): rest the convex hull on its own centre of mass, and
    # give up (no poses; the sampler then rests the box) when the hull has no volume.
    import warnings

    try:
        with warnings.catch_warnings(), np.errstate(all="ignore"):
            warnings.simplefilter("ignore")
            return _rest(tm, V, trimesh, min_probability, most)
    except Exception:
        return []


def _rest(tm, V, trimesh, min_probability, most):
    hull = tm.convex_hull
    size = float(np.linalg.norm(V.max(0) - V.min(0)))
    if not (size > 0 and hull.volume > 1e-6 * size ** 3 and np.isfinite(hull.center_mass).all()):
        return []
    cm = tm.center_mass
    if tm.volume > 0 and np.isfinite(cm).all() and hull.contains([cm])[0]:
        poses, probs = trimesh.poses.compute_stable_poses(tm, n_samples=1, threshold=0.0)
    else:
        poses, probs = trimesh.poses.compute_stable_poses(hull, center_mass=hull.center_mass, n_samples=1,
                                                          threshold=0.0)
    return [(p, float(q)) for p, q in zip(poses, probs) if q > min_probability][:most]


def compute_model_info(vertices: np.ndarray, faces: np.ndarray, *, name: str | None = None,
                       symmetry: str | None = None, digits: int | None = None) -> ModelInfo:
    """Extents, bounds, diameter, face count and resting poses of a triangle mesh (metres).

    ``digits``: round lengths (and pose matrices) to that many decimals, probabilities to
    ``digits - 2`` (for files kept in the repository); None keeps full precision.
    """
    V = np.asarray(vertices, np.float64)
    F = np.asarray(faces)
    used = V[np.unique(F)] if len(F) else V
    lo, hi = used.min(0), used.max(0)
    rnd = (lambda x: float(x)) if digits is None else (lambda x: round(float(x), digits))   # noqa: E731
    poses = tuple(StablePose(p if digits is None else np.round(p, digits), q if digits is None else round(q, digits - 2))
                  for p, q in stable_poses(V, F))
    return ModelInfo(diameter=rnd(diameter(used)), extents=tuple(rnd(e) for e in hi - lo),
                     min=tuple(rnd(e) for e in lo), max=tuple(rnd(e) for e in hi), stable_poses=poses,
                     symmetry=symmetry, name=name, faces=int(len(F)))
