"""What a physics engine needs of a model: collision shapes, mass and surface properties, and the
interpenetration of models at given poses (the check of physically placed scenes).

Collision shapes (:func:`collision_shape`) come in three kinds, chosen from the mesh itself:

* ``box``: the model fills its bounding box (a cuboid): one box primitive;
* ``cylinder``: the model fills the circular cylinder about one of its axes: a cylinder primitive
  (about its model x, y or z axis);
* ``hull``: the model is convex (its volume is its hull's): its convex hull;
* ``parts``: anything else: a convex decomposition by CoACD, computed once per mesh and cached
  under :func:`synth.fileio.cache_dir` ``/collision/`` beside the cached model infos, keyed by the
  mesh file's content hash and the decomposition settings (a changed file is decomposed again).

Shapes are in the unscaled model frame; :meth:`CollisionShape.scaled` scales them.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from synth.errors import SynthError
from synth.fileio import atomic_write_text, cache_dir, ensure_dir

# kg/m^3 by ``material`` (model_info.json); packaged groceries are mostly air in cardboard or tin
DENSITY = {"default": 400.0, "cardboard": 250.0, "food": 600.0, "can": 1000.0, "plastic": 950.0,
           "wood": 600.0, "metal": 7800.0, "glass": 2500.0}
# CoACD settings: part of the cache key (different settings are a different decomposition)
COACD = {"threshold": 0.05, "max_convex_hull": 8, "preprocess_mode": "off", "resolution": 1000,
         "mcts_iterations": 60, "mcts_max_depth": 2, "mcts_nodes": 10, "seed": 0}
CONVEX_TOLERANCE = 0.01          # volume within 1 % of the hull's: convex
BOX_TOLERANCE = 0.005            # hull within 0.5 % of the bounding box: a box
CYLINDER_TOLERANCE = 0.01        # hull within 1 % of the circumscribed cylinder: a cylinder
SHAPE_VERSION = 2                # part of the cache key: bump when the shapes computed change


@dataclass(frozen=True)
class CollisionShape:
    kind: str                                   # box | cylinder | hull | parts
    parts: tuple[np.ndarray, ...]               # convex parts' vertices (hull, parts); box, cylinder: the hull's
    centre: np.ndarray                          # box or cylinder centre
    half_extents: np.ndarray                    # box half sizes; cylinder: (radius, half length, 0)
    volume: float                               # of the model (m^3)
    centre_of_mass: np.ndarray                  # of the model, uniform density
    axis: int = 2                               # cylinder: its axis (0, 1, 2: model x, y, z)

    def scaled(self, s: float) -> "CollisionShape":
        if s == 1.0:
            return self
        return CollisionShape(self.kind, tuple(p * s for p in self.parts), self.centre * s, self.half_extents * s,
                              self.volume * s ** 3, self.centre_of_mass * s, self.axis)


@dataclass(frozen=True)
class PhysicalProperties:
    mass: float                                 # kg
    friction: float
    restitution: float


def _mesh(path: Path):
    import trimesh
    from synth.assets.mesh import read_model
    m = read_model(path)
    return trimesh.Trimesh(np.asarray(m.vertices, np.float64), np.asarray(m.faces), process=True)


def _volume_and_centre(tm) -> tuple[float, np.ndarray]:
    if tm.is_watertight and tm.volume > 0:
        return float(tm.volume), np.asarray(tm.center_mass, float)
    hull = tm.convex_hull                       # open or inward-wound meshes: the hull's
    return float(hull.volume), np.asarray(hull.center_mass, float)


def collision_shape(mesh_path: Path) -> CollisionShape:
    """The collision shape of a model file (unscaled), cached by the file's content hash."""
    from synth.confinement import read_bytes
    data = read_bytes(mesh_path, str(mesh_path))
    settings = json.dumps([SHAPE_VERSION, COACD], sort_keys=True).encode()
    key = hashlib.sha256(data + settings).hexdigest()[:32]
    path = cache_dir() / "collision" / f"{key}.json"
    if path.is_file():
        try:
            return _from_json(json.loads(path.read_text()))
        except (OSError, ValueError, KeyError, TypeError):
            pass                                # a damaged cache entry is computed again
    shape = _compute(_mesh(mesh_path), mesh_path)
    try:
        ensure_dir(path.parent)
        atomic_write_text(path, json.dumps(_to_json(shape)) + "\n")
    except SynthError:
        pass                                    # an unwritable cache only costs the recomputation
    return shape


def _compute(tm, where: Path) -> CollisionShape:
    volume, com = _volume_and_centre(tm)
    hull = tm.convex_hull
    lo, hi = tm.bounds
    box_volume = float(np.prod(hi - lo))
    if box_volume <= 0 or hull.volume <= 0:
        raise SynthError(f"{where}: the model is flat (no volume): it cannot be simulated")
    if hull.volume >= (1 - BOX_TOLERANCE) * box_volume:
        corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
        return CollisionShape("box", (corners,), (lo + hi) / 2, (hi - lo) / 2, volume, com)
    hv = np.asarray(hull.vertices, float)
    for k in range(3):
        i, j = (k + 1) % 3, (k + 2) % 3
        c = (lo + hi) / 2
        r = float(np.max(np.hypot(hv[:, i] - c[i], hv[:, j] - c[j])))
        length = float(hi[k] - lo[k])
        if abs((hi[i] - lo[i]) - (hi[j] - lo[j])) <= 0.01 * (hi[i] - lo[i]) and \
                hull.volume >= (1 - CYLINDER_TOLERANCE) * np.pi * r * r * length:
            return CollisionShape("cylinder", (hv,), c, np.array([r, length / 2, 0.0]), volume, com, k)
    if volume >= (1 - CONVEX_TOLERANCE) * hull.volume:
        return CollisionShape("hull", (np.asarray(hull.vertices, float),), np.zeros(3), np.zeros(3), volume, com)
    import coacd
    coacd.set_log_level("error")
    parts = coacd.run_coacd(coacd.Mesh(np.asarray(tm.vertices), np.asarray(tm.faces)), **COACD)
    verts = tuple(np.asarray(v, float) for v, _f in parts if len(v) >= 4)
    if not verts:
        verts = (np.asarray(hull.vertices, float),)
    return CollisionShape("parts", verts, np.zeros(3), np.zeros(3), volume, com)


def _to_json(s: CollisionShape) -> dict:
    return {"kind": s.kind, "parts": [p.tolist() for p in s.parts], "centre": s.centre.tolist(),
            "half_extents": s.half_extents.tolist(), "volume": s.volume, "centre_of_mass": s.centre_of_mass.tolist(),
            "axis": s.axis}


def _from_json(d: dict) -> CollisionShape:
    return CollisionShape(str(d["kind"]), tuple(np.asarray(p, float).reshape(-1, 3) for p in d["parts"]),
                          np.asarray(d["centre"], float), np.asarray(d["half_extents"], float), float(d["volume"]),
                          np.asarray(d["centre_of_mass"], float), int(d["axis"]))


def physical_properties(info, volume: float, where: str, friction: float, restitution: float) -> PhysicalProperties:
    """Mass (``mass`` in kg, else ``density`` in kg/m^3, else the density of ``material``, times the
    volume), friction and restitution of a model, from its model info's keys where it has them
    (``where`` names the file in errors), else the given defaults."""
    ex = info.extra

    def number(key, lo, hi):
        v = ex.get(key)
        if v is None:
            return None
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not lo <= v <= hi:
            raise SynthError(f"{where}: {key}: must be a number in [{lo:g}, {hi:g}], got {v!r}")
        return float(v)

    material = ex.get("material", "default")
    if material not in DENSITY:
        raise SynthError(f"{where}: material: unknown {material!r} (known: {', '.join(DENSITY)})")
    mass = number("mass", 1e-6, 1e4)
    density = number("density", 1.0, 1e5)
    if mass is None:
        mass = volume * (density if density is not None else DENSITY[material])
    fr = number("friction", 0.0, 10.0)
    re = number("restitution", 0.0, 1.0)
    return PhysicalProperties(max(mass, 1e-6), friction if fr is None else fr, restitution if re is None else re)


def penetration_depth(mesh_a, T_a: np.ndarray, points_a: np.ndarray, mesh_b, T_b: np.ndarray,
                      points_b: np.ndarray) -> float:
    """How deep two models at poses ``T_a``, ``T_b`` (world from model) interpenetrate (m; 0 when
    they do not): the deepest of either model's surface samples inside the other model, measured
    to the other's surface. ``mesh_*``: watertight trimeshes in the model frames (scaled);
    ``points_*``: their surface samples (model frames)."""
    def depth(mesh, T_m, pts, T_p):
        if mesh is None:                 # only models with a volume take part
            return 0.0
        T = np.linalg.inv(T_m) @ T_p
        p = pts @ T[:3, :3].T + T[:3, 3]
        lo, hi = mesh.bounds
        p = p[np.all((p >= lo) & (p <= hi), axis=1)]
        if not len(p):
            return 0.0
        inside = mesh.contains(p)
        if not inside.any():
            return 0.0
        _, d, _ = mesh.nearest.on_surface(p[inside])
        return float(np.max(d))
    return max(depth(mesh_b, T_b, points_a, T_a), depth(mesh_a, T_a, points_b, T_b))


def solid(mesh_path: Path, scale: float = 1.0):
    """The model as a watertight trimesh (scaled), for :func:`penetration_depth`: the mesh where it
    is watertight, else its convex hull."""
    tm = _mesh(mesh_path)
    tm.apply_scale(scale)
    return tm if tm.is_watertight and tm.volume > 0 else tm.convex_hull


def parts_obj(shape: CollisionShape) -> Path:
    """The convex parts as one OBJ file, one object per part (what PyBullet reads as a compound of
    convex hulls), cached under the collision cache by the parts' content."""
    text = []
    base = 1
    for i, v in enumerate(shape.parts):
        text.append(f"o part{i}")
        text += [f"v {x!r} {y!r} {z!r}" for x, y, z in v.tolist()]
        from scipy.spatial import ConvexHull
        for f in ConvexHull(v).simplices:
            text.append("f " + " ".join(str(base + int(k)) for k in f))
        base += len(v)
    body = "\n".join(text) + "\n"
    path = cache_dir() / "collision" / f"{hashlib.sha256(body.encode()).hexdigest()[:32]}.obj"
    if not path.is_file():
        ensure_dir(path.parent)
        atomic_write_text(path, body)
    return path
