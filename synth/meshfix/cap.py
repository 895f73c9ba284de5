"""Closing the hole a removed support leaves with a flat cap, and telling an open scan
from a closed one with holes.

Removing the table from a phone scan leaves one large boundary loop near the support
plane (the object's underside, never seen by the camera).  MeshLab's hole filler
triangulates such a loop in 3D and, on a non-convex footprint, creates
self-intersections; a constrained Delaunay triangulation of the loop projected onto
the support plane (GEOS, through shapely) is a valid triangulation of the footprint by
construction, and lifting it back onto the loop's own 3D vertices adds surface only
where the table was.  No interior (Steiner) vertices are added, so the lift is exact.

An *open* scan (a single-view range scan, a surface with its back missing) has a
boundary loop as long as the object and far from planar: no cap or hole filler can
close it without inventing the missing half, which is detected up front
(:func:`open_surface`) so that ``synth repair`` can refuse in seconds.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class Loop:
    """A boundary loop: vertex indices in the direction the mesh's faces use its edges."""

    vertices: np.ndarray
    perimeter: float


def boundary_cycles(faces: np.ndarray, vertices: np.ndarray) -> list[Loop]:
    """Ordered simple boundary loops of a mesh, longest first.  Loops through a vertex
    with more than one boundary edge in or out (a non-manifold boundary vertex) are
    left out: they are not a simple polygon to cap."""
    if len(faces) == 0:
        return []
    directed = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]).astype(np.int64)
    n = int(faces.max()) + 1
    und = np.sort(directed, axis=1)
    _, inverse, counts = np.unique(und[:, 0] * n + und[:, 1], return_inverse=True, return_counts=True)
    b = directed[counts[inverse.reshape(-1)] == 1]
    if len(b) == 0:
        return []
    out_deg = np.bincount(b[:, 0], minlength=n)
    in_deg = np.bincount(b[:, 1], minlength=n)
    nxt = {int(a): int(c) for a, c in b.tolist()}
    bad = set(np.flatnonzero((out_deg > 1) | (in_deg > 1)).tolist())
    loops: list[Loop] = []
    seen: set[int] = set()
    for start in nxt:
        if start in seen:
            continue
        cycle = [start]
        seen.add(start)
        ok = start not in bad
        cur = nxt[start]
        while cur != start and cur not in seen and cur in nxt:
            ok = ok and cur not in bad
            seen.add(cur)
            cycle.append(cur)
            cur = nxt[cur]
        if not ok or cur != start or len(cycle) < 3:
            continue
        idx = np.array(cycle, dtype=np.int64)
        p = vertices[idx]
        loops.append(Loop(idx, float(np.linalg.norm(p - np.roll(p, -1, axis=0), axis=1).sum())))
    loops.sort(key=lambda lp: -lp.perimeter)
    return loops


def _plane(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    centre = points.mean(0)
    _, _, vt = np.linalg.svd(points - centre, full_matrices=False)
    return centre, vt[2]


def _basis(normal: np.ndarray) -> np.ndarray:
    """Two orthonormal in-plane axes (columns) with (e1, e2, normal) right-handed."""
    a = np.eye(3)[int(np.argmin(np.abs(normal)))]
    e1 = np.cross(normal, a)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(normal, e1)
    return np.stack([e1, e2], 1)


def boundary_groups(faces: np.ndarray, vertices: np.ndarray) -> list[tuple[np.ndarray, float, int]]:
    """Connected groups of boundary edges (works on non-manifold meshes too), longest
    first: (vertex indices, total edge length, edge count)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    if len(faces) == 0:
        return []
    e = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1).astype(np.int64)
    n = int(faces.max()) + 1
    keys, counts = np.unique(e[:, 0] * n + e[:, 1], return_counts=True)
    b = keys[counts == 1]
    if len(b) == 0:
        return []
    a, c = b // n, b % n
    used, inv = np.unique(np.concatenate([a, c]), return_inverse=True)
    m = len(used)
    graph = coo_matrix((np.ones(len(b)), (inv[: len(b)], inv[len(b):])), shape=(m, m))
    k, labels = connected_components(graph, directed=False)
    length = np.linalg.norm(vertices[a] - vertices[c], axis=1)
    edge_label = labels[inv[: len(b)]]
    per = np.bincount(edge_label, weights=length, minlength=k)
    cnt = np.bincount(edge_label, minlength=k)
    groups = [(used[labels == i], float(per[i]), int(cnt[i])) for i in range(k)]
    groups.sort(key=lambda g: -g[1])
    return groups


def open_surface(faces: np.ndarray, vertices: np.ndarray, diag: float) -> tuple[bool, dict]:
    """Whether the mesh is an open surface (one side of an object) rather than a solid
    with holes.

    Two measured properties: the *vector area* ratio |sum of a_i n_i| / sum of a_i,
    0 for a closed surface and the hole's projected area over the total area for a
    solid with a hole (a can open underneath 0.14, a box missing a face 0.2), 0.72 for
    the single-view range scan face000; and the flatness of the longest boundary.  Open
    means a ratio of at least 0.4 and a longest boundary that bends out of its best
    plane by more than 2 % of its extent (no flat cap fits; closing it would invent
    the unseen side)."""
    tri = vertices[faces]
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    total = float(np.linalg.norm(cross, axis=1).sum()) or 1e-300
    ratio = float(np.linalg.norm(cross.sum(0)) / total)
    groups = boundary_groups(faces, vertices)
    info: dict = {"vector_area_ratio": round(ratio, 4), "boundary_edges": int(sum(g[2] for g in groups))}
    if not groups:
        return False, info
    idx, perimeter, n_edges = groups[0]
    p = vertices[idx]
    centre, normal = _plane(p)
    q = (p - centre) @ _basis(normal)
    extent = float(np.linalg.norm(np.ptp(q, axis=0))) or 1e-12
    bend = float(np.abs((p - centre) @ normal).max() / extent)
    info.update({"longest_boundary_edges": n_edges, "longest_boundary_rel_diag": round(perimeter / diag, 3),
                 "longest_boundary_out_of_plane_rel": round(bend, 4)})
    return bool(ratio >= 0.4 and bend > 0.02), info


@dataclass
class CapResult:
    faces: np.ndarray  # (k, 3) new faces into the same vertex array
    loops_capped: int
    loop_edges: list[int]
    area: float
    skipped: list[str]
    #: the capped footprints: (centre, in-plane basis (3, 2), normal, shapely Polygon in that basis)
    footprints: list = field(default_factory=list)


def footprint_distance(points: np.ndarray, footprints: list) -> np.ndarray:
    """Distance of each point to the nearest capped footprint (the support plane inside
    the loop it capped); inf for points whose projection falls outside every one."""
    import shapely

    d = np.full(len(points), np.inf)
    for centre, basis, normal, poly in footprints:
        q = (points - centre) @ basis
        inside = shapely.contains_xy(poly, q[:, 0], q[:, 1])
        d[inside] = np.minimum(d[inside], np.abs((points[inside] - centre) @ normal))
    return d


def planar_caps(vertices: np.ndarray, faces: np.ndarray, diag: float,
                support_point: np.ndarray | None = None, support_normal: np.ndarray | None = None,
                min_perimeter_rel: float = 0.3, flat_rel: float = 0.02) -> CapResult:
    """Flat constrained triangulations for the large loops that lie in a plane.

    A loop qualifies when it is long (``min_perimeter_rel`` x diagonal) and flat:
    within ``flat_rel`` x its extent of its best plane, or, when a support was removed,
    within 1 % of the diagonal of the support plane (then the support normal is the
    projection direction).  The projected loop must be a simple polygon; the
    triangles are oriented against the loop's direction so the winding stays
    consistent with the mesh."""
    import shapely
    from shapely.geometry import Polygon

    loops = boundary_cycles(faces, vertices)
    out: list[np.ndarray] = []
    footprints: list = []
    skipped: list[str] = []
    edges: list[int] = []
    area = 0.0
    for loop in loops:
        if loop.perimeter < min_perimeter_rel * diag or len(loop.vertices) < 3:
            continue
        p = vertices[loop.vertices]
        centre, normal = _plane(p)
        normal_used = normal
        flat = False
        if support_normal is not None and support_point is not None:
            sn = np.asarray(support_normal, float)
            if np.abs((p - support_point) @ sn).max() <= 0.01 * diag:
                flat, normal_used, centre = True, sn, p.mean(0)
        if not flat:
            q0 = (p - centre) @ _basis(normal)
            extent = float(np.linalg.norm(np.ptp(q0, axis=0))) or 1e-12
            flat = np.abs((p - centre) @ normal).max() <= flat_rel * extent
        if not flat:
            skipped.append(f"loop of {len(loop.vertices)} edges is not flat")
            continue
        basis = _basis(normal_used)
        q = (p - centre) @ basis
        poly = Polygon(q)
        if not poly.is_valid or poly.area <= 0:
            skipped.append(f"loop of {len(loop.vertices)} edges projects to a self-overlapping polygon")
            continue
        tris = shapely.get_parts(shapely.constrained_delaunay_triangles(poly))
        coords = shapely.get_coordinates(tris).reshape(len(tris), -1, 2)[:, :3]
        lookup = {(float(x), float(y)): i for i, (x, y) in enumerate(q.tolist())}
        try:
            local = np.array([[lookup[(float(x), float(y))] for x, y in t] for t in coords.tolist()])
        except KeyError:
            skipped.append(f"loop of {len(loop.vertices)} edges: triangulation added vertices")
            continue
        if len(local) != len(loop.vertices) - 2:
            skipped.append(f"loop of {len(loop.vertices)} edges: incomplete triangulation")
            continue
        # the loop runs in the mesh's edge direction; the cap must run against it
        loop_ccw = _signed_area(q) > 0
        t2 = q[local]
        ccw = ((t2[:, 1, 0] - t2[:, 0, 0]) * (t2[:, 2, 1] - t2[:, 0, 1])
               - (t2[:, 1, 1] - t2[:, 0, 1]) * (t2[:, 2, 0] - t2[:, 0, 0])) > 0
        flip = ccw == loop_ccw
        local[flip] = local[flip][:, ::-1]
        tri = loop.vertices[local]
        out.append(tri)
        footprints.append((centre, basis, np.asarray(normal_used, float), poly))
        edges.append(len(loop.vertices))
        t3 = vertices[tri]
        area += float(np.linalg.norm(np.cross(t3[:, 1] - t3[:, 0], t3[:, 2] - t3[:, 0]), axis=1).sum() / 2)
    new = np.concatenate(out) if out else np.zeros((0, 3), dtype=np.int64)
    return CapResult(new, len(out), edges, area, skipped, footprints)


def _signed_area(q: np.ndarray) -> float:
    x, y = q[:, 0], q[:, 1]
    return float((x * np.roll(y, -1) - np.roll(x, -1) * y).sum() / 2)
