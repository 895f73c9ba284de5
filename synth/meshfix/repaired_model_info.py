"""``model_info.json`` of a repaired object: the one ModelInfo (:mod:`synth.assets.model_info`)
plus the repair's figures and a symmetry suggestion."""

from __future__ import annotations

from typing import Any

import numpy as np

from synth.meshfix.mesh import ScanMesh, sample_surface
from synth.meshfix.report import MeshMetrics


def model_info(mesh: ScanMesh, metrics: MeshMetrics, rng: np.random.Generator) -> dict[str, Any]:
    """The repaired model's ``model_info.json``: :func:`synth.assets.model_info.compute_model_info`
    (extents, diameter, resting poses - as for every model) plus the repair's own figures and the
    suggested symmetry."""
    from synth.assets.model_info import compute_model_info

    v = mesh.vertices[np.unique(mesh.faces)]
    lo, hi = v.min(0), v.max(0)
    sym = suggest_symmetry(mesh, rng)
    info = compute_model_info(mesh.vertices, mesh.faces, symmetry=sym["suggested_symmetry"])
    info = info.with_(symmetries_continuous=sym.get("symmetries_continuous"),
                      symmetries_discrete=sym.get("symmetries_discrete"),
                      extra={"units": "m", "frame": "Z up, origin at the bounding-box centre",
                             "centre": ((lo + hi) / 2).tolist(), "vertices": metrics.vertices,
                             "area": metrics.area, "volume": metrics.volume,
                             "suggested_symmetry": sym["suggested_symmetry"]})
    return info.to_json()


def suggest_symmetry(mesh: ScanMesh, rng: np.random.Generator, samples: int = 6000,
                     tol: float = 0.01) -> dict[str, Any]:
    """Suggest cylinder (continuous about X, Y or Z) or box symmetry from the shape alone."""
    from scipy.spatial import cKDTree

    pts, _, _ = sample_surface(mesh.vertices, mesh.faces, samples, rng)
    lo, hi = pts.min(0), pts.max(0)
    centre = (lo + hi) / 2
    p = pts - centre
    diag = float(np.linalg.norm(hi - lo))
    tree = cKDTree(p)

    def rot(axis: int, deg: float) -> np.ndarray:
        a = np.radians(deg)
        c, s = np.cos(a), np.sin(a)
        i, j = [k for k in range(3) if k != axis]
        r = np.eye(3)
        r[i, i], r[i, j], r[j, i], r[j, j] = c, -s, s, c
        return r

    def err(r: np.ndarray) -> float:
        return float(tree.query(p @ r.T)[0].mean() / diag)

    for axis in (2, 0, 1):
        if all(err(rot(axis, a)) < tol for a in (23.0, 60.0, 90.0, 137.0)):
            vec = [0.0, 0.0, 0.0]
            vec[axis] = 1.0
            return {"suggested_symmetry": "cylinder",
                    "symmetries_continuous": [{"axis": vec, "offset": centre.tolist()}]}
    # box: the surface lies on its bounding box
    d_face = np.minimum(np.abs(p - (lo - centre)), np.abs(p - (hi - centre))).min(axis=1)
    if d_face.mean() / diag < tol / 2:
        discrete = []
        for axis in range(3):
            if err(rot(axis, 180.0)) < tol:
                m = np.eye(4)
                m[:3, :3] = rot(axis, 180.0)
                m[:3, 3] = centre - m[:3, :3] @ centre
                discrete.append(np.round(m, 9).reshape(-1).tolist())
        return {"suggested_symmetry": "box", "symmetries_discrete": discrete}
    return {"suggested_symmetry": "none"}
