"""Generated *fragmented* phone scans: the realistic corpus for ``synth repair``.

:mod:`synth.meshfix.synthetic` makes clean table scans (one component, a few holes).
Real phone exports are far more broken; this module reproduces what one measured
Polycam export of a shoe on a table had (issue 30) and the reference notes describe:

* the object fused to its support plane (the table's first ring shares the object's
  bottom row), the plane carrying a set share of the area (``plane_share``),
* the surface (object and table) cut into hundreds of texture charts along seams, each
  chart its own vertices, moved by a small random vector (``seam_gap`` of the
  diagonal) so neighbouring charts leave small gaps and overlaps, some charts losing
  a ring of faces along their border,
* hundreds of holes of all sizes (radii log-uniform), a few at the contact between the
  object and the table,
* floating fragments (small copies of surface patches away from the object), thin
  sliver triangles hanging on chart borders, scan noise along the normal,
* one texture atlas with one tile per chart; the colour is a smooth function of the 3D
  position (so a re-bake can be judged), the table a different pattern.

Calibration (how the defaults were chosen; :func:`scan_statistics` measures a scan,
``scripts/bench_meshfix.py --corpus`` prints it for the whole corpus and BENCHMARKS.md
records it).  The measured export had about 108k faces, 439 connected components (the
largest 9 % of the faces), 579 boundary loops with 16k boundary edges (longest loops
about 1,100 / 350 / 310 edges) and 41 % of its area in the table plane.  The defaults
were tuned by generating, measuring and adjusting: ``faces`` 100k before the holes
(1.35x that is meshed, the holes take the rest), ``charts_per_100_faces`` 0.27 (plus
the fragments and the pieces holes cut off, that gives the component count),
``holes_per_1000_faces`` 1.7 with radii log-uniform in 0.2-2.5 % of the diagonal plus
eight contact holes of 1-3 % and three of 3-5 % (the loop count and the long loops),
``plane_share`` 0.38 of the meshed area (the holes remove more of the object than of the
table; measured afterwards 0.36-0.45 depending on the shape).  Measured on the shoe at
seed 0: 112k faces, 438 components (largest 8.7k faces), 538 loops, 24.7k boundary
edges (more than the real 16k: Voronoi chart borders on a triangle grid are staircases),
longest loops 312 / 208 / 171 (shorter than the real export's: its longest loop is the
table's ragged outer edge), plane share 0.41.  None of the issue's figures is a target
inside the code: the generator takes counts and shares as inputs.

All randomness goes through the ``numpy.random.Generator`` passed in.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
from scipy.spatial import cKDTree

from synth.meshfix.synthetic import Scan, shoe_outline, write_glb_scan, write_obj_scan

#: shape name -> (outline r(theta) for a unit size, profile [(radius scale, height)] for a unit size)
Outline = Callable[[np.ndarray], np.ndarray]


def _superellipse(theta: np.ndarray, a: float, b: float, p: float) -> np.ndarray:
    c, s = np.abs(np.cos(theta)), np.abs(np.sin(theta))
    return 1.0 / ((c / a) ** p + (s / b) ** p) ** (1.0 / p)


SHAPES: dict[str, tuple[Outline, list[tuple[float, float]]]] = {
    # footprint length 1: a shoe, walls bulging, a dome on top
    "shoe": (lambda t: shoe_outline(t, 1.0),
             [(1.0, 0.0), (1.05, 0.12), (1.02, 0.26), (0.85, 0.36), (0.5, 0.42), (0.0, 0.44)]),
    # height 1: a can with a rim
    "can": (lambda t: np.full_like(t, 0.33),
            [(1.0, 0.0), (1.0, 0.96), (0.92, 1.0), (0.0, 1.0)]),
    # a rounded box (superellipse footprint), height = its size
    "box": (lambda t: _superellipse(t, 0.5, 0.35, 6.0),
            [(1.0, 0.0), (1.0, 0.45), (0.92, 0.5), (0.0, 0.5)]),
    # a bottle: body, shoulder, neck, cap
    "bottle": (lambda t: _superellipse(t, 0.25, 0.16, 2.0),
               [(1.0, 0.0), (1.0, 0.55), (0.8, 0.72), (0.35, 0.82), (0.33, 0.96), (0.0, 1.0)]),
    # a vase: wide belly, narrow waist, flared lip (closed by a lid)
    "vase": (lambda t: np.full_like(t, 0.18),
             [(1.0, 0.0), (1.5, 0.3), (0.9, 0.7), (1.1, 0.95), (0.0, 1.0)]),
    # a lobed toy: three lobes, a dome
    "toy": (lambda t: 0.4 * (1 + 0.22 * np.cos(3 * t)),
            [(1.0, 0.0), (1.08, 0.2), (0.9, 0.45), (0.45, 0.62), (0.0, 0.66)]),
}


@dataclass
class CorpusParams:
    faces: int = 100_000
    plane_share: float = 0.38
    charts_per_100_faces: float = 0.27
    holes_per_1000_faces: float = 1.7
    hole_radius: tuple[float, float] = (0.002, 0.025)  # of the diagonal, log-uniform
    contact_holes: int = 8
    large_contact_holes: int = 3  # radius 3-5 % of the diagonal, over the contact line
    fragments: int = 30
    slivers: int = 60
    seam_gap: float = 0.0008  # chart displacement, of the diagonal
    border_loss: float = 0.12  # share of charts losing their border ring
    noise: float = 0.0003  # of the diagonal, along the normal
    texture_size: int = 2048


def solid_on_table(shape: str, size: float, faces: int, plane_share: float
                   ) -> tuple[np.ndarray, np.ndarray, int]:
    """Welded object (open underneath) fused with a table annulus: vertices, faces
    (object first, outward / up), the number of object faces.  ``size`` is the
    object's largest extent in metres."""
    outline, profile = SHAPES[shape]
    prof = np.array(profile, float)
    th_fine = np.linspace(0, 2 * np.pi, 721)
    r_fine = outline(th_fine)
    extent = max(2 * r_fine.max() * prof[:, 0].max(), prof[:, 1].max())
    scale = size / extent
    r_fine, prof = r_fine * scale, prof * [1.0, scale]
    rmean = r_fine.mean()
    seg = np.hypot(np.diff(prof[:, 0]) * rmean, np.diff(prof[:, 1]))
    arclen = seg.sum()
    perimeter = float(np.sum(np.hypot(np.diff(r_fine * np.cos(th_fine)), np.diff(r_fine * np.sin(th_fine)))))
    obj_area = perimeter * arclen * 0.8
    fp_area = 0.5 * np.trapz(r_fine**2, th_fine)
    # table annulus out to (1 + q) x the footprint: its area is plane_share of the total
    table_area = plane_share / (1 - plane_share) * obj_area
    q = np.sqrt(1 + table_area / fp_area) - 1
    h = np.sqrt(2 * (obj_area + table_area) / faces)
    n_theta = max(24, int(perimeter / h))
    n_prof = max(4, int(arclen / h))
    n_rings = max(2, int(q * rmean / h / 1.6))
    th = np.linspace(0, 2 * np.pi, n_theta, endpoint=False)
    r0 = outline(th) * scale
    # profile resampled by arc length, apex excluded (a fan closes it)
    s = np.interp(np.linspace(0, arclen, n_prof + 1), np.concatenate([[0], np.cumsum(seg)]), np.arange(len(prof)))
    k0 = np.floor(s).astype(int).clip(0, len(prof) - 2)
    w = s - k0
    rs = prof[k0, 0] * (1 - w) + prof[k0 + 1, 0] * w
    zs = prof[k0, 1] * (1 - w) + prof[k0 + 1, 1] * w
    rows = n_prof if rs[-1] < 1e-9 else n_prof + 1
    T, RS = np.meshgrid(th, rs[:rows], indexing="ij")
    R = r0[:, None] * RS
    Z = np.broadcast_to(zs[:rows], R.shape)
    grid = np.stack([R * np.cos(T), R * np.sin(T), Z], -1).reshape(-1, 3)
    apex = np.array([[0.0, 0.0, zs[-1]]])
    verts = [grid, apex]
    i, k = np.mgrid[0:n_theta, 0:rows - 1]
    a = i * rows + k
    b = ((i + 1) % n_theta) * rows + k
    f_obj = [np.stack([a, b, b + 1], -1).reshape(-1, 3), np.stack([a, b + 1, a + 1], -1).reshape(-1, 3)]
    apex_id = n_theta * rows
    ii = np.arange(n_theta)
    f_obj.append(np.stack([ii * rows + rows - 1, ((ii + 1) % n_theta) * rows + rows - 1,
                           np.full(n_theta, apex_id)], 1))
    f_obj = np.concatenate(f_obj)
    # table rings: ring 0 is the object's bottom row
    n0 = apex_id + 1
    qq = np.linspace(0, q, n_rings + 1)[1:]
    T3, Q3 = np.meshgrid(th, qq, indexing="ij")
    R3 = r0[:, None] * (1 + Q3)
    verts.append(np.stack([R3 * np.cos(T3), R3 * np.sin(T3), np.zeros_like(R3)], -1).reshape(-1, 3))
    ring = np.zeros((n_theta, n_rings + 1), int)
    ring[:, 0] = np.arange(n_theta) * rows
    ring[:, 1:] = n0 + np.arange(n_theta * n_rings).reshape(n_theta, n_rings)
    i, k = np.mgrid[0:n_theta, 0:n_rings]
    a, b = ring[i, k], ring[(i + 1) % n_theta, k]
    c, d = ring[i, k + 1], ring[(i + 1) % n_theta, k + 1]
    f_tab = np.concatenate([np.stack([a, c, d], -1).reshape(-1, 3), np.stack([a, d, b], -1).reshape(-1, 3)])
    v = np.concatenate(verts)
    # outward winding: a wall face's normal points away from the axis; table faces up
    t = v[f_obj[0]]
    nrm = np.cross(t[1] - t[0], t[2] - t[0])
    if np.dot(nrm[:2], t.mean(0)[:2]) < 0:
        f_obj = f_obj[:, ::-1]
    t = v[f_tab[0]]
    if np.cross(t[1] - t[0], t[2] - t[0])[2] < 0:
        f_tab = f_tab[:, ::-1]
    return v, np.concatenate([f_obj, f_tab]), len(f_obj)


def _vertex_normals(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    t = v[f]
    fn = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
    vn = np.zeros_like(v)
    for k in range(3):
        np.add.at(vn, f[:, k], fn)
    return vn / np.maximum(np.linalg.norm(vn, axis=1, keepdims=True), 1e-300)


def _charts(centroids: np.ndarray, area: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """Chart label per face: a multiplicatively weighted Voronoi partition (lognormal
    weights give the spread of chart sizes of a real atlas)."""
    seeds = centroids[rng.choice(len(centroids), n, replace=False, p=area / area.sum())]
    weight = np.exp(rng.normal(0.0, 0.55, n)).astype(np.float32)
    labels = np.empty(len(centroids), np.int64)
    for s in range(0, len(centroids), 8192):
        c = centroids[s:s + 8192].astype(np.float32)
        d = ((c[:, None, :] - seeds[None].astype(np.float32)) ** 2).sum(-1) / weight[None] ** 2
        labels[s:s + 8192] = d.argmin(1)
    return labels


def _discs(centroids: np.ndarray, centres: np.ndarray, radii: np.ndarray) -> np.ndarray:
    tree = cKDTree(centroids)
    hit = np.zeros(len(centroids), bool)
    for c, r in zip(centres, radii):
        hit[tree.query_ball_point(c, r)] = True
    return hit


def _split_charts(v: np.ndarray, f: np.ndarray, labels: np.ndarray, gap: float,
                  rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Every chart its own vertices, moved by a small random vector (gaps and overlaps)."""
    key = labels[:, None] * len(v) + f
    uniq, inv = np.unique(key.reshape(-1), return_inverse=True)
    nv = v[uniq % len(v)]
    n_charts = int(labels.max()) + 1
    shift = rng.normal(size=(n_charts, 3))
    shift *= (gap * rng.uniform(0.3, 1.0, n_charts) / np.linalg.norm(shift, axis=1))[:, None]
    nv = nv + shift[uniq // len(v)]
    return nv, inv.reshape(-1, 3)


def _atlas(v: np.ndarray, f: np.ndarray, labels: np.ndarray, size: int, colour: Callable[[np.ndarray], np.ndarray]
           ) -> tuple[np.ndarray, np.ndarray]:
    """One planar-projected tile per chart, shelf-packed; the texture painted from the
    3D colour function at the chart points under the texels.  Returns per-vertex UV and
    the image."""
    n = int(labels.max()) + 1
    vert_chart = np.zeros(len(v), np.int64)
    vert_chart[f.reshape(-1)] = np.repeat(labels, 3)
    order = np.argsort(vert_chart, kind="stable")
    bounds = np.searchsorted(vert_chart[order], np.arange(n + 1))
    frames, rects = [], []
    for k in range(n):
        idx = order[bounds[k]:bounds[k + 1]]
        p = v[idx]
        centre = p.mean(0) if len(p) else np.zeros(3)
        basis = np.linalg.svd(p - centre, full_matrices=False)[2][:2] if len(p) >= 3 else np.eye(3)[:2]
        q = (p - centre) @ basis.T if len(p) else np.zeros((0, 2))
        lo = q.min(0) if len(q) else np.zeros(2)
        hi = q.max(0) if len(q) else np.zeros(2)
        frames.append((idx, centre, basis, q, lo))
        rects.append(np.maximum(hi - lo, 1e-6))
    rects = np.array(rects)
    margin = 3.0 / size
    scale = np.sqrt(0.6 / (rects[:, 0] * rects[:, 1]).sum())
    while True:  # shelf packing, tallest first; shrink until it fits
        place, x, y, shelf = {}, margin, margin, 0.0
        for k in np.argsort(-rects[:, 1]):
            w, h = rects[k] * scale
            if x + w + margin > 1:
                x, y, shelf = margin, y + shelf + margin, 0.0
            place[k] = (x, y)
            x, shelf = x + w + margin, max(shelf, h)
        if y + shelf + margin <= 1:
            break
        scale *= 0.95
    uv = np.zeros((len(v), 2))
    img = np.full((size, size, 3), 128, np.uint8)
    for k, (idx, centre, basis, q, lo) in enumerate(frames):
        x0, y0 = place[k]
        uv[idx] = [x0, y0] + (q - lo) * scale
        w, h = rects[k] * scale
        cols = np.arange(int(x0 * size) - 1, int(np.ceil((x0 + w) * size)) + 2).clip(0, size - 1)
        rows = np.arange(int(y0 * size) - 1, int(np.ceil((y0 + h) * size)) + 2).clip(0, size - 1)
        U, V = np.meshgrid((cols + 0.5) / size, (rows + 0.5) / size)
        plane = np.stack([(U - x0) / scale + lo[0], (V - y0) / scale + lo[1]], -1).reshape(-1, 2)
        # lifted onto the chart itself, not its plane (a chart bent over a box edge lies
        # well off its plane): the nearest chart vertex in the plane plus the in-plane offset
        if len(q):
            _, near = cKDTree(q).query(plane)
            pts = v[idx][near] + (plane - q[near]) @ basis
        else:
            pts = centre + plane @ basis
        img[size - 1 - rows[:, None], cols[None, :]] = colour(pts).reshape(len(rows), len(cols), 3)
    return uv, img


def smooth_colour(diag: float) -> Callable[[np.ndarray], np.ndarray]:
    """A smooth colour field over space (period about half the diagonal)."""
    k = 2 * np.pi / (0.5 * diag)

    def colour(p: np.ndarray) -> np.ndarray:
        r = 128 + 100 * np.sin(k * p[:, 0] + 0.3)
        g = 128 + 100 * np.cos(k * (0.7 * p[:, 1] + 0.4 * p[:, 2]))
        b = 128 + 80 * np.sin(k * (0.5 * p[:, 0] - 0.8 * p[:, 2]) + 1.0)
        return np.clip(np.stack([r, g, b], 1), 0, 255).astype(np.uint8)

    return colour


def fragment_scan(v: np.ndarray, f: np.ndarray, n_obj: int, p: CorpusParams, rng: np.random.Generator
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Break a welded object-on-table mesh like a phone scan (see the module text):
    returns vertices, faces, per-vertex UV (every chart its own vertices) and texture."""
    obj_pts = v[f[:n_obj]].reshape(-1, 3)
    diag = float(np.linalg.norm(np.ptp(obj_pts, axis=0)))
    v = v + _vertex_normals(v, f) * rng.normal(0.0, p.noise * diag, (len(v), 1))
    tri = v[f]
    centroids = tri.mean(1)
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    n_faces = len(f)
    # holes of all sizes (a quarter on the table), and where the object meets the table
    n_holes = int(p.holes_per_1000_faces * n_faces / 1000)
    on_obj = rng.random(n_holes) < 0.75
    pool_obj, pool_tab = np.arange(n_obj), np.arange(n_obj, n_faces)
    picks = np.where(on_obj, rng.choice(pool_obj, n_holes), rng.choice(pool_tab, n_holes))
    radii = diag * np.exp(rng.uniform(*np.log(p.hole_radius), n_holes))
    foot = np.flatnonzero(np.abs(v[:, 2]) < 1e-9 * diag + 1e-12)
    foot = foot[np.isin(foot, f[:n_obj])]
    n_contact = p.contact_holes + p.large_contact_holes
    contact = v[rng.choice(foot, n_contact)] if len(foot) and n_contact else np.zeros((0, 3))
    n_large = min(p.large_contact_holes, len(contact))
    c_radii = diag * np.exp(np.concatenate([rng.uniform(np.log(0.03), np.log(0.05), n_large),
                                            rng.uniform(np.log(0.01), np.log(0.03), len(contact) - n_large)]))
    remove = _discs(centroids, np.vstack([centroids[picks], contact]), np.concatenate([radii, c_radii]))
    n_charts = max(2, int(p.charts_per_100_faces * n_faces / 100))
    labels = _charts(centroids, area, n_charts, rng)
    # some charts lose the ring of faces along their border (a gap to the next chart)
    vert_label = np.full(len(v), -1)
    border_v = np.zeros(len(v), bool)
    for k in range(3):
        prev = vert_label[f[:, k]]
        border_v[f[prev >= 0, k]] |= prev[prev >= 0] != labels[prev >= 0]
        vert_label[f[:, k]] = labels
    for k in range(3):  # a second pass catches vertices whose last writer matched
        border_v[f[:, k]] |= vert_label[f[:, k]] != labels
    lossy = rng.random(n_charts) < p.border_loss
    remove |= lossy[labels] & border_v[f].any(1)
    is_obj = np.arange(n_faces) < n_obj
    keep = ~remove
    f, labels, is_obj = f[keep], labels[keep], is_obj[keep]
    nv, nf = _split_charts(v, f, labels, p.seam_gap * diag, rng)
    nv, nf, labels = _add_fragments(nv, nf, labels, is_obj, diag, p, rng)
    nv, nf, labels = _add_slivers(nv, nf, labels, p.slivers, rng)
    uv, img = _atlas(nv, nf, labels, p.texture_size, smooth_colour(diag))
    return nv, nf, uv, img


def _add_fragments(v: np.ndarray, f: np.ndarray, labels: np.ndarray, is_obj: np.ndarray, diag: float,
                   p: CorpusParams, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Floating fragments: small copies of object patches, 5-15 % of the diagonal away."""
    centroids = v[f].mean(1)
    obj_faces = np.flatnonzero(is_obj)
    new_v, new_f, new_l = [v], [f], [labels]
    n = len(v)
    top = int(labels.max()) + 1
    for k in range(p.fragments):
        c = centroids[rng.choice(obj_faces)]
        near = np.flatnonzero(np.linalg.norm(centroids - c, axis=1) < diag * rng.uniform(0.005, 0.02))
        if len(near) == 0:
            continue
        used, inv = np.unique(f[near], return_inverse=True)
        direction = rng.normal(size=3)
        direction[2] = abs(direction[2])
        offset = direction / np.linalg.norm(direction) * diag * rng.uniform(0.05, 0.15)
        new_v.append(v[used] + offset)
        new_f.append(inv.reshape(-1, 3) + n)
        new_l.append(np.full(len(near), top + k))
        n += len(used)
    return np.concatenate(new_v), np.concatenate(new_f), np.concatenate(new_l)


def _add_slivers(v: np.ndarray, f: np.ndarray, labels: np.ndarray, count: int, rng: np.random.Generator
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Thin triangles hanging on boundary edges (what a mesher leaves along a seam)."""
    directed = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    opposite = np.concatenate([f[:, 2], f[:, 0], f[:, 1]])
    owner = np.tile(np.arange(len(f)), 3)
    und = np.sort(directed, axis=1)
    _, inv, counts = np.unique(und[:, 0] * len(v) + und[:, 1], return_inverse=True, return_counts=True)
    boundary = np.flatnonzero(counts[inv.reshape(-1)] == 1)
    if len(boundary) == 0 or count == 0:
        return v, f, labels
    pick = rng.choice(boundary, min(count, len(boundary)), replace=False)
    a, b = directed[pick, 0], directed[pick, 1]
    mid = (v[a] + v[b]) / 2
    out = mid - v[opposite[pick]]
    length = np.linalg.norm(v[b] - v[a], axis=1, keepdims=True)
    tip = mid + out / np.maximum(np.linalg.norm(out, axis=1, keepdims=True), 1e-12) * 0.04 * length
    ids = len(v) + np.arange(len(pick))
    return (np.vstack([v, tip]), np.vstack([f, np.stack([b, a, ids], 1)]),
            np.concatenate([labels, labels[owner[pick]]]))


#: the corpus of the acceptance: shape, largest extent (m), file format
CORPUS: tuple[tuple[str, float, str], ...] = (
    ("shoe", 0.30, "glb"), ("can", 0.12, "obj"), ("box", 0.055, "glb"), ("bottle", 0.20, "glb"),
    ("vase", 0.40, "obj"), ("toy", 0.15, "glb"),
)


def make_fragmented_scan(folder: Path, rng: np.random.Generator, shape: str = "shoe", size: float = 0.3,
                         fmt: str = "glb", name: str | None = None, params: CorpusParams | None = None) -> Scan:
    """A fragmented phone scan of ``shape`` (``size`` m largest extent) on a table;
    GLB (Y-up, metres) or OBJ (metres)."""
    p = params or CorpusParams()
    v, f, n_obj = solid_on_table(shape, size, int(p.faces * 1.35), p.plane_share)
    obj = v[f[:n_obj]].reshape(-1, 3)
    lo, hi = obj.min(0), obj.max(0)
    v, f, uv, img = fragment_scan(v, f, n_obj, p, rng)
    path = Path(folder) / f"{name or shape}.{fmt}"
    if fmt == "glb":
        write_glb_scan(path, v, uv, f, img)
    else:
        write_obj_scan(path, v, uv, f, img, absolute_paths=False)
    return Scan(path, lo, hi, len(f))


def scan_statistics(vertices: np.ndarray, faces: np.ndarray, rng: np.random.Generator) -> dict:
    """What the calibration compares (on the welded scan): components, the largest
    one's share of the faces, boundary loops and edges, the longest loops, and the
    share of the area in the support plane (as :func:`~synth.meshfix.support.find_support`
    finds it)."""
    from synth.meshfix.cap import boundary_cycles
    from synth.meshfix.mesh import ScanMesh, boundary_loops, connected_components, edge_stats, face_areas
    from synth.meshfix.support import find_support

    n, labels = connected_components(faces, len(vertices))
    loops = boundary_cycles(faces, vertices)
    sizes = sorted((len(lp.vertices) for lp in loops), reverse=True)
    area = face_areas(vertices, faces)
    found = find_support(ScanMesh(vertices, faces), rng)
    plane = 0.0
    if found is not None:
        point, normal, _, _ = found
        c = vertices[faces].mean(1)
        plane = float(area[np.abs((c - point) @ normal) < 0.004 * np.linalg.norm(np.ptp(vertices, axis=0))].sum()
                      / area.sum())
    return {"faces": int(len(faces)), "components": int(n),
            "largest_component_faces": int(np.bincount(labels).max()),
            "boundary_loops": boundary_loops(faces), "boundary_edges": int(edge_stats(faces)["boundary_edges"]),
            "longest_loops": sizes[:3], "median_loop": int(np.median(sizes)) if sizes else 0,
            "plane_share": round(plane, 3)}
