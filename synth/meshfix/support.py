"""Finding and removing the support surface (table, floor) a scan bakes in, and
floating fragments.

The support is the plane with the most coplanar surface area whose coplanar faces
reach well outside the footprint of the rest of the mesh (a table skirt), with the
object on one side of it.  A box's own bottom face is coplanar too but lies inside the
footprint, so it is kept.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from synth.meshfix.mesh import ScanMesh, connected_components, face_areas, face_normals


@dataclass
class SupportResult:
    found: bool
    normal: list[float] | None = None
    offset: float | None = None
    faces_removed: int = 0
    area_removed: float = 0.0
    outside_fraction: float = 0.0


def _inliers(c: np.ndarray, n: np.ndarray, point: np.ndarray, normal: np.ndarray, tol: float,
             cos_max: float) -> np.ndarray:
    return (np.abs((c - point) @ normal) < tol) & (np.abs(n @ normal) > cos_max)


def find_support(mesh: ScanMesh, rng: np.random.Generator, hypotheses: int = 96
                 ) -> tuple[np.ndarray, np.ndarray, float, np.ndarray] | None:
    """Return (point, normal towards the object, outside fraction, faces to remove) or None."""
    v, f = mesh.vertices, mesh.faces
    area = face_areas(v, f)
    total = area.sum()
    if total <= 0 or len(f) < 50:
        return None
    n = face_normals(v, f)
    c = v[f].mean(axis=1)
    diag = mesh.diagonal()
    tol = max(0.004 * diag, 2e-4)
    cos_max = np.cos(np.radians(20))
    picks = rng.choice(len(f), size=min(hypotheses, len(f)), replace=False, p=area / total)
    # score hypotheses on an area-weighted subsample of faces (fast on big scans)
    sub = rng.choice(len(f), size=min(20_000, len(f)), replace=True, p=area / total)
    scored = []
    for i in picks:
        inl = _inliers(c[sub], n[sub], c[i], n[i], tol, cos_max)
        scored.append((total * inl.mean(), i))
    scored.sort(reverse=True)
    tried: list[tuple[np.ndarray, np.ndarray]] = []
    for score, i in scored:
        if score < 0.05 * total or len(tried) >= 4:
            break
        point, normal = c[i], n[i]
        if any(abs(np.dot(normal, tn)) > cos_max and abs(np.dot(point - tp, tn)) < 2 * tol
               for tp, tn in tried):
            continue
        tried.append((point, normal))
        inl = _inliers(c, n, point, normal, tol, cos_max)
        # refine: area-weighted least-squares plane through the inlier centroids
        w = area[inl]
        centre = (c[inl] * w[:, None]).sum(0) / w.sum()
        _, _, vt = np.linalg.svd((c[inl] - centre) * np.sqrt(w)[:, None], full_matrices=False)
        normal = vt[2] if np.dot(vt[2], normal) >= 0 else -vt[2]
        point = centre
        inl = _inliers(c, n, point, normal, tol, cos_max)
        d = (c - point) @ normal
        rest = ~inl
        if rest.sum() < 20:
            continue
        above = area[rest & (d > tol)].sum()
        below = area[rest & (d < -tol)].sum()
        if below > above:
            normal, d = -normal, -d
            above, below = below, above
        if below > 0.15 * (above + below):
            continue  # the plane cuts through the object: not a support
        obj = rest & (d > tol)
        basis = np.linalg.svd(np.eye(3) - np.outer(normal, normal))[0][:, :2]
        pts = v[np.unique(f[obj])] @ basis
        if len(pts) < 4:
            continue
        from scipy.spatial import ConvexHull, QhullError

        try:
            hull = ConvexHull(pts)
        except QhullError:
            continue
        q = c[inl] @ basis
        # inside the footprint's convex hull (half-plane test), with a tolerance
        inside = (q @ hull.equations[:, :2].T + hull.equations[:, 2] <= tol).all(axis=1)
        outside_fraction = float(area[inl][~inside].sum() / area[inl].sum())
        if outside_fraction < 0.25:
            continue  # coplanar faces within the footprint: the object's own face
        # the plane, anything under it, and the flat-ish fillet where object meets table
        remove = inl | (d < -tol) | ((d < tol) & (np.abs(n @ normal) > np.cos(np.radians(45))))
        return point, normal, outside_fraction, remove
    return None


def remove_support(mesh: ScanMesh, rng: np.random.Generator) -> tuple[ScanMesh, SupportResult]:
    found = find_support(mesh, rng)
    if found is None:
        return mesh, SupportResult(found=False)
    point, normal, outside, remove = found
    area = face_areas(mesh.vertices, mesh.faces)
    out = mesh.subset_faces(~remove)
    return out, SupportResult(True, normal.tolist(), float(point @ normal), int(remove.sum()),
                              float(area[remove].sum()), outside)


def remove_fragments(mesh: ScanMesh, min_fraction: float = 0.1, gap: float = 0.01
                     ) -> tuple[ScanMesh, dict[str, float]]:
    """Drop floating fragments: groups of components with less than ``min_fraction``
    of the largest group's area.  Components closer than ``gap`` x the diagonal to each
    other form one group: a fragmented scan's charts (small gaps along their seams)
    stay together, pieces floating away from the object go."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components as graph_components
    from scipy.spatial import cKDTree

    n, labels = connected_components(mesh.faces, mesh.n_vertices)
    if n <= 1:
        return mesh, {"components": n, "removed_components": 0, "faces_removed": 0, "area_removed": 0.0}
    vert_label = np.full(mesh.n_vertices, -1)
    vert_label[mesh.faces.reshape(-1)] = np.repeat(labels, 3)
    used = np.flatnonzero(vert_label >= 0)
    pairs = cKDTree(mesh.vertices[used]).query_pairs(gap * mesh.diagonal(), output_type="ndarray")
    a, b = vert_label[used[pairs[:, 0]]], vert_label[used[pairs[:, 1]]]
    link = a != b
    graph = coo_matrix((np.ones(int(link.sum())), (a[link], b[link])), shape=(n, n))
    _, group = graph_components(graph, directed=False)
    area = face_areas(mesh.vertices, mesh.faces)
    group_area = np.bincount(group[labels], weights=area, minlength=int(group.max()) + 1)
    keep_group = group_area >= min_fraction * group_area.max()
    keep = keep_group[group[labels]]
    return mesh.subset_faces(keep), {
        "components": n, "groups": int(len(group_area)), "removed_components": int((~keep_group[group]).sum()),
        "faces_removed": int((~keep).sum()), "area_removed": float(area[~keep].sum())}
