"""The in-memory mesh the repair pipeline passes between its steps.

A :class:`ScanMesh` is a triangle mesh with *per-corner* ("wedge") texture
coordinates: positions are shared between faces, UVs are not, so a closed scan that an
exporter split along its UV seams is closed again once its duplicate positions are
welded.  Colour comes from one RGB texture image (``texture``), from per-vertex colours
(``vertex_colors``), or from neither (a constant grey is baked in that case).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from synth.assets.mesh import sample_surface  # noqa: F401  (the one sampler; re-exported for the repair steps)


@dataclass
class ScanMesh:
    """A triangle mesh with optional wedge UVs, texture and vertex colours.

    Attributes:
        vertices: (V, 3) float64 positions.
        faces: (F, 3) int64 vertex indices.
        wedge_uv: (F, 3, 2) float64 texture coordinates per face corner, or None.
        texture: (H, W, 3) uint8 RGB image the UVs index (origin bottom-left, OBJ
            convention: v = 0 is the last image row), or None.
        vertex_colors: (V, 3) uint8 RGB colours, or None.
        notes: loader remarks (resolved texture paths, ignored maps) for the report.
    """

    vertices: np.ndarray
    faces: np.ndarray
    wedge_uv: np.ndarray | None = None
    texture: np.ndarray | None = None
    vertex_colors: np.ndarray | None = None
    notes: list[str] = field(default_factory=list)
    #: why a texture the file names could not be used (loaded untextured), or None
    texture_problem: str | None = None

    @property
    def n_faces(self) -> int:
        return int(len(self.faces))

    @property
    def n_vertices(self) -> int:
        return int(len(self.vertices))

    def bbox(self) -> tuple[np.ndarray, np.ndarray]:
        used = self.vertices[np.unique(self.faces)] if len(self.faces) else self.vertices
        return used.min(axis=0), used.max(axis=0)

    def diagonal(self) -> float:
        lo, hi = self.bbox()
        return float(np.linalg.norm(hi - lo))

    def copy(self) -> "ScanMesh":
        return replace(
            self,
            vertices=self.vertices.copy(),
            faces=self.faces.copy(),
            wedge_uv=None if self.wedge_uv is None else self.wedge_uv.copy(),
            vertex_colors=None if self.vertex_colors is None else self.vertex_colors.copy(),
            notes=list(self.notes),
        )

    def transformed(self, matrix: np.ndarray) -> "ScanMesh":
        """This mesh with its vertices mapped by a 4x4 similarity transform."""
        out = self.copy()
        out.vertices = self.vertices @ matrix[:3, :3].T + matrix[:3, 3]
        if np.linalg.det(matrix[:3, :3]) < 0:  # a reflection flips the winding
            out.faces = out.faces[:, ::-1].copy()
            if out.wedge_uv is not None:
                out.wedge_uv = out.wedge_uv[:, ::-1].copy()
        return out

    def subset_faces(self, keep: np.ndarray) -> "ScanMesh":
        """The mesh restricted to the faces where ``keep`` is True, compacted."""
        keep = np.asarray(keep, dtype=bool)
        faces = self.faces[keep]
        used, inverse = np.unique(faces, return_inverse=True)
        out = self.copy()
        out.vertices = self.vertices[used]
        out.faces = inverse.reshape(-1, 3).astype(np.int64)
        out.wedge_uv = None if self.wedge_uv is None else self.wedge_uv[keep]
        out.vertex_colors = None if self.vertex_colors is None else self.vertex_colors[used]
        return out


def face_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    tri = vertices[faces]
    return 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)


def face_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    tri = vertices[faces]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    length = np.linalg.norm(n, axis=1, keepdims=True)
    return n / np.maximum(length, 1e-300)


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals."""
    tri = vertices[faces]
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    vn = np.zeros_like(vertices)
    for k in range(3):
        np.add.at(vn, faces[:, k], fn)
    return vn / np.maximum(np.linalg.norm(vn, axis=1, keepdims=True), 1e-300)


def weld(mesh: ScanMesh, tolerance: float | None = None) -> tuple[ScanMesh, int]:
    """Merge vertices with equal positions, keeping the per-corner UVs.

    Positions are snapped to a grid of ``tolerance`` (default: 1e-7 of the bounding-box
    diagonal) before comparison, so float noise from exporters does not keep seams
    open.  Returns the welded mesh and the number of vertices merged away.
    """
    if tolerance is None:
        tolerance = max(mesh.diagonal() * 1e-7, 1e-12)
    keys = np.round(mesh.vertices / tolerance).astype(np.int64)
    _, first, inverse = np.unique(keys, axis=0, return_index=True, return_inverse=True)
    inverse = inverse.reshape(-1)
    out = mesh.copy()
    out.vertices = mesh.vertices[first]
    out.faces = inverse[mesh.faces]
    if mesh.vertex_colors is not None:
        out.vertex_colors = mesh.vertex_colors[first]
    return out, int(mesh.n_vertices - len(first))


def connected_components(faces: np.ndarray, n_vertices: int) -> tuple[int, np.ndarray]:
    """Face components (faces sharing a vertex are connected): (count, label per face)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components as cc

    if len(faces) == 0:
        return 0, np.zeros(0, dtype=np.int64)
    f = np.arange(len(faces)).repeat(3)
    # faces and vertices as the two halves of one bipartite graph
    n = len(faces) + n_vertices
    rows = np.concatenate([f, len(faces) + faces.reshape(-1)])
    cols = np.concatenate([len(faces) + faces.reshape(-1), f])
    square = coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(n, n)).tocsr()
    _, labels = cc(square, directed=False)
    face_labels = labels[: len(faces)]
    _, face_labels = np.unique(face_labels, return_inverse=True)
    return int(face_labels.max() + 1), face_labels


def edge_stats(faces: np.ndarray) -> dict[str, int | bool]:
    """Counts from the undirected and directed edges of a triangle list.

    Returns boundary edges (used by one face), non-manifold edges (more than two),
    and whether the winding is consistent (every interior edge is traversed once in
    each direction).
    """
    if len(faces) == 0:
        return {"boundary_edges": 0, "non_manifold_edges": 0, "consistently_oriented": True}
    directed = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]).astype(np.int64)
    undirected = np.sort(directed, axis=1)
    n = int(faces.max()) + 1
    _, counts = np.unique(undirected[:, 0] * n + undirected[:, 1], return_counts=True)
    _, dcounts = np.unique(directed[:, 0] * n + directed[:, 1], return_counts=True)
    return {
        "boundary_edges": int((counts == 1).sum()),
        "non_manifold_edges": int((counts > 2).sum()),
        "consistently_oriented": bool((dcounts == 1).all()),
    }


def boundary_loops(faces: np.ndarray) -> int:
    """Number of holes: connected components of the boundary-edge graph (edges used by
    one face).  Works on non-manifold meshes too (touching loops count as one)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components as cc

    if len(faces) == 0:
        return 0
    e = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1).astype(np.int64)
    n = int(faces.max()) + 1
    keys, counts = np.unique(e[:, 0] * n + e[:, 1], return_counts=True)
    b = keys[counts == 1]
    if len(b) == 0:
        return 0
    a, c = b // n, b % n
    used, inv = np.unique(np.concatenate([a, c]), return_inverse=True)
    m = len(used)
    graph = coo_matrix((np.ones(len(b)), (inv[: len(b)], inv[len(b):])), shape=(m, m))
    return int(cc(graph, directed=False)[0])


def signed_volume(vertices: np.ndarray, faces: np.ndarray) -> float:
    tri = vertices[faces]
    return float(np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum() / 6.0)


def sample_texture(texture: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear RGB lookup (float, 0..255) of ``uv`` (n, 2) in an OBJ-convention texture."""
    h, w = texture.shape[:2]
    u = np.mod(uv[:, 0], 1.0) * w - 0.5
    v = (1.0 - np.mod(uv[:, 1], 1.0)) * h - 0.5
    x0 = np.floor(u).astype(np.int64)
    y0 = np.floor(v).astype(np.int64)
    fx = (u - x0)[:, None]
    fy = (v - y0)[:, None]
    x0c, x1c = np.clip(x0, 0, w - 1), np.clip(x0 + 1, 0, w - 1)
    y0c, y1c = np.clip(y0, 0, h - 1), np.clip(y0 + 1, 0, h - 1)
    img = texture.astype(np.float64)
    top = img[y0c, x0c] * (1 - fx) + img[y0c, x1c] * fx
    bottom = img[y1c, x0c] * (1 - fx) + img[y1c, x1c] * fx
    return top * (1 - fy) + bottom * fy


def surface_colors(mesh: ScanMesh, face_idx: np.ndarray, bary: np.ndarray) -> np.ndarray:
    """RGB (float 0..255) of surface points given by face index and barycentrics."""
    if mesh.texture is not None and mesh.wedge_uv is not None:
        uv = np.einsum("ij,ijk->ik", bary, mesh.wedge_uv[face_idx])
        return sample_texture(mesh.texture, uv)
    if mesh.vertex_colors is not None:
        col = mesh.vertex_colors[mesh.faces[face_idx]].astype(np.float64)
        return np.einsum("ij,ijk->ik", bary, col)
    return np.full((len(face_idx), 3), 128.0)


def closest_points(
    points: np.ndarray, vertices: np.ndarray, faces: np.ndarray, k: int = 24,
    rng: np.random.Generator | None = None, oversample: int = 4,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Closest points on a triangle mesh (exact distance to the candidate triangles).

    Candidates are the faces of the ``k`` nearest surface samples (every face's
    centroid plus ``oversample`` area-uniform samples per face, so large triangles are
    found too; use 1 for dense meshes); the exact
    point-triangle distance is evaluated for each, vectorised.
    Returns (distance (n,), face index (n,), barycentrics (n, 3)).
    """
    from scipy.spatial import cKDTree

    rng = rng or np.random.default_rng(0)
    tri = vertices[faces]
    extra, extra_f, _ = sample_surface(vertices, faces, max(oversample * len(faces), 60_000), rng)
    tree = cKDTree(np.vstack([tri.mean(axis=1), extra]))
    owner = np.concatenate([np.arange(len(faces)), extra_f])
    k = min(k, len(owner))
    _, cand = tree.query(points, k=k)
    cand = owner[cand.reshape(len(points), k)]
    best_d = np.full(len(points), np.inf)
    best_f = np.zeros(len(points), dtype=np.int64)
    best_b = np.zeros((len(points), 3))
    for j in range(k):
        f = cand[:, j]
        b = _closest_bary(points, tri[f])
        q = np.einsum("ij,ijk->ik", b, tri[f])
        d = np.linalg.norm(points - q, axis=1)
        better = d < best_d
        best_d[better], best_f[better], best_b[better] = d[better], f[better], b[better]
    return best_d, best_f, best_b


def _closest_bary(p: np.ndarray, tri: np.ndarray) -> np.ndarray:
    """Barycentrics of the closest point on each triangle (Ericson, vectorised)."""
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    ab, ac, ap = b - a, c - a, p - a
    d1 = np.einsum("ij,ij->i", ab, ap)
    d2 = np.einsum("ij,ij->i", ac, ap)
    bp = p - b
    d3 = np.einsum("ij,ij->i", ab, bp)
    d4 = np.einsum("ij,ij->i", ac, bp)
    cp = p - c
    d5 = np.einsum("ij,ij->i", ab, cp)
    d6 = np.einsum("ij,ij->i", ac, cp)
    n = len(p)
    out = np.zeros((n, 3))
    done = np.zeros(n, dtype=bool)

    def put(mask: np.ndarray, bary: np.ndarray) -> None:
        m = mask & ~done
        out[m] = bary[m]
        done[m] = True

    eps = 1e-300
    ones = np.ones(n)
    zeros = np.zeros(n)
    put((d1 <= 0) & (d2 <= 0), np.stack([ones, zeros, zeros], 1))
    put((d3 >= 0) & (d4 <= d3), np.stack([zeros, ones, zeros], 1))
    put((d6 >= 0) & (d5 <= d6), np.stack([zeros, zeros, ones], 1))
    vc = d1 * d4 - d3 * d2
    v = d1 / np.where(np.abs(d1 - d3) > eps, d1 - d3, eps)
    put((vc <= 0) & (d1 >= 0) & (d3 <= 0), np.stack([1 - v, v, zeros], 1))
    vb = d5 * d2 - d1 * d6
    w = d2 / np.where(np.abs(d2 - d6) > eps, d2 - d6, eps)
    put((vb <= 0) & (d2 >= 0) & (d6 <= 0), np.stack([1 - w, zeros, w], 1))
    va = d3 * d6 - d5 * d4
    den = (d4 - d3) + (d5 - d6)
    w2 = (d4 - d3) / np.where(np.abs(den) > eps, den, eps)
    put((va <= 0) & ((d4 - d3) >= 0) & ((d5 - d6) >= 0), np.stack([zeros, 1 - w2, w2], 1))
    denom = va + vb + vc
    denom = np.where(np.abs(denom) > eps, denom, eps)
    vv = vb / denom
    ww = vc / denom
    put(np.ones(n, dtype=bool), np.stack([1 - vv - ww, vv, ww], 1))
    return out
