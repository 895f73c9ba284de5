"""Reconstruction of fragmented scans from their oriented points.

A real phone scan can arrive as hundreds of charts with small gaps and overlaps
between them (issue 30): nothing to stitch, and filling hundreds of holes one by one
is slow and breaks.  This path does not need the fragments to fit together:

1. the support plane is already removed (:mod:`synth.meshfix.support`); its
   footprint - where the object stood - becomes a *cap*: points on the plane inside
   the concave hull of the object's lowest band, facing down;
2. area-uniform samples of the object with their face normals (the charts of a scan
   are consistently wound) plus the cap points go into a screened Poisson
   reconstruction (PyMeshLab, in the child process), which is closed by construction;
   the largest component is kept (low-density trimming is done by keeping only the
   surface the points support as one piece: trimming faces would reopen it);
3. it is decimated to the face target and handed to the repair loop;
4. candidates (octree depths) are compared by their *measured* mean deviation from
   the scan, and the best clean one is kept.

The texture is re-projected from the original charts afterwards by the usual
re-parametrise (xatlas) and bake step.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from synth.meshfix import worker
from synth.meshfix.child import ChildError
from synth.meshfix.mesh import (
    ScanMesh, connected_components, edge_stats, face_areas, face_normals, sample_surface,
)
from synth.meshfix.topology import fix_loop, is_clean
from synth.meshfix.worker import MeshState

#: a scan with at least this many components after fragment removal is rebuilt from
#: its points rather than stitched (a scan that stitches has a handful)
FRAGMENTED_COMPONENTS = 12


def fragmentation(obj: ScanMesh) -> tuple[bool, dict[str, Any]]:
    """Whether the object part of a scan is fragmented, with the figures that say so."""
    n, _ = connected_components(obj.faces, obj.n_vertices)
    es = edge_stats(obj.faces)
    info = {"components": int(n), "boundary_edges": int(es["boundary_edges"]),
            "threshold_components": FRAGMENTED_COMPONENTS}
    return n >= FRAGMENTED_COMPONENTS, info


@dataclass
class Footprint:
    """Where the object stood on the support plane: a shapely polygon in the plane basis."""

    centre: np.ndarray
    basis: np.ndarray  # (3, 2)
    normal: np.ndarray  # towards the object
    polygon: Any
    points: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))

    def as_tuple(self) -> tuple:
        return (self.centre, self.basis, self.normal, self.polygon)


def support_footprint(obj: ScanMesh, point: np.ndarray, normal: np.ndarray, spacing: float,
                      band: float = 0.015) -> Footprint | None:
    """The concave hull of the object's lowest band (``band`` of the diagonal above the
    plane) projected onto the plane, filled with cap points ``spacing`` apart."""
    import shapely  # noqa: PLC0415 - GEOS loads only on this path (as in cap.py)

    normal = np.asarray(normal, float) / np.linalg.norm(normal)
    basis = np.linalg.svd(np.eye(3) - np.outer(normal, normal))[0][:, :2]
    height = (obj.vertices - point) @ normal
    low = obj.vertices[height < band * obj.diagonal() + height.min()]
    if len(low) < 10:
        return None
    centre = np.asarray(point, float)
    q = (low - centre) @ basis
    hull = shapely.concave_hull(shapely.MultiPoint(q), ratio=0.4)
    if hull.geom_type != "Polygon" or hull.area <= 0:
        return None
    minx, miny, maxx, maxy = hull.bounds
    gx, gy = np.meshgrid(np.arange(minx, maxx, spacing), np.arange(miny, maxy, spacing))
    gx, gy = gx.ravel(), gy.ravel()
    inside = shapely.contains_xy(hull, gx, gy)
    pts = centre + np.stack([gx[inside], gy[inside]], 1) @ basis.T
    return Footprint(centre, basis, normal, hull, pts)


def oriented_points(obj: ScanMesh, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Area-uniform surface samples with their (outward) face normals."""
    pts, fi, _ = sample_surface(obj.vertices, obj.faces, n, rng)
    return pts, face_normals(obj.vertices, obj.faces)[fi]


def poisson_surface(points: np.ndarray, normals: np.ndarray, depth: int, target: int) -> dict[str, Any]:
    """Child process: screened Poisson of the oriented points (Open3D: about 10x faster
    than PyMeshLab's filter on 2 cores, measured 11 s against 116 s at depth 8), the
    largest component, duplicate/non-manifold clean-up and quadric decimation to
    ``target`` (the variant with the fewest self-intersections, PyMeshLab)."""
    import open3d as o3d  # noqa: PLC0415 - heavy optional dependency, child process only

    t0 = time.perf_counter()
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.ascontiguousarray(points, dtype=np.float64)))
    cloud.normals = o3d.utility.Vector3dVector(np.ascontiguousarray(normals, dtype=np.float64))
    mesh, _ = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(cloud, depth=int(depth), scale=1.1,
                                                                        linear_fit=False, n_threads=2)
    mesh.remove_duplicated_vertices()
    mesh.remove_degenerate_triangles()
    v, f = np.asarray(mesh.vertices).copy(), np.asarray(mesh.triangles).astype(np.int64)
    t_poisson = time.perf_counter() - t0
    raw_faces = len(f)
    n, labels = connected_components(f, len(v))
    if n > 1:
        f = f[labels == np.bincount(labels).argmax()]
    pml = worker._pml()
    ms = pml.MeshSet()
    worker._add_state(ms, MeshState(v, f))
    ms.meshing_remove_unreferenced_vertices()
    clean = worker.step_repair_non_manifold(ms)
    t0 = time.perf_counter()
    info = worker.step_decimate(ms, target=target, accept=max(2, target // 1000))
    return {"state": worker._state(ms, keep_uv=False), "poisson_faces": int(raw_faces), "components": int(n),
            "repair_non_manifold": clean, "poisson_seconds": round(t_poisson, 3),
            "decimate_seconds": round(time.perf_counter() - t0, 3), "decimate": info}


@dataclass
class Rebuilt:
    state: MeshState
    method: str
    info: dict[str, Any]
    footprint: Footprint | None


def _candidate(runner, points: np.ndarray, normals: np.ndarray, depth: int, target: int,
               probe: np.ndarray, diag: float) -> tuple[MeshState, dict[str, Any]]:
    out = runner.call(poisson_surface, points, normals, depth, target)
    state = out.pop("state")
    d = runner.call(worker.point_distances, probe, state)
    out.update({"depth": depth, "faces": int(len(state.faces)), "probe_mean_rel_diag": float(d.mean() / diag),
                "probe_p95_rel_diag": float(np.percentile(d, 95) / diag)})
    return state, out


def rebuild(runner, timer, obj: ScanMesh, support, target: int, rng: np.random.Generator,
            mean_limit: float, depths: tuple[int, ...] = (7, 8), points: int = 60_000) -> Rebuilt | None:
    """Screened Poisson candidates of the object's oriented points and the support cap,
    the first whose measured mean deviation (input samples to the candidate) is within
    half of ``mean_limit`` of the diagonal, else the lowest of all; then the repair loop.
    None when no candidate could be built (the caller stitches instead)."""
    t0 = time.perf_counter()
    diag = obj.diagonal()
    pts, nrm = oriented_points(obj, points, rng)
    spacing = float(np.sqrt(face_areas(obj.vertices, obj.faces).sum() / points))
    footprint = None
    if support is not None:
        normal = np.asarray(support.normal)
        footprint = support_footprint(obj, normal * support.offset, normal, spacing)
    if footprint is not None and len(footprint.points):
        pts = np.vstack([pts, footprint.points])
        nrm = np.vstack([nrm, np.repeat(-footprint.normal[None], len(footprint.points), 0)])
    probe, _, _ = sample_surface(obj.vertices, obj.faces, 10_000, rng)
    timer.add("oriented_points", time.perf_counter() - t0,
              {"object_points": points, "cap_points": 0 if footprint is None else int(len(footprint.points)),
               "cap_area": 0.0 if footprint is None else float(footprint.polygon.area)})
    best: tuple[float, MeshState, dict[str, Any]] | None = None
    tried = []
    for depth in depths:
        timer.stage(f"screened Poisson reconstruction (octree depth {depth}) and decimation")
        t0 = time.perf_counter()
        try:
            state, info = _candidate(runner, pts, nrm, depth, target, probe, diag)
        except ChildError as exc:  # e.g. Open3D missing or out of memory: the next candidate
            timer.add(f"poisson_depth{depth}", time.perf_counter() - t0, {"depth": depth}, ok=False, error=str(exc))
            tried.append({"depth": depth, "error": str(exc)})
            continue
        timer.add(f"poisson_depth{depth}", time.perf_counter() - t0, info)
        tried.append(info)
        if best is None or info["probe_mean_rel_diag"] < best[0]:
            best = (info["probe_mean_rel_diag"], state, info)
        if info["probe_mean_rel_diag"] <= 0.5 * mean_limit and info["probe_p95_rel_diag"] <= 2 * mean_limit:
            break
    if best is None:
        return None
    _, state, info = best
    timer.stage("repair loop on the reconstruction (self-intersections, face count)")
    state, _, m = fix_loop(runner, timer, state, target, 3, "rebuild")
    method = (f"reconstruction from oriented points (fragmented scan): screened Poisson, octree depth "
              f"{info['depth']}, chosen by measured mean deviation of {len(tried)} candidate(s)"
              + (", with a cap in the support plane" if footprint is not None else "")
              + ("" if is_clean(m) else " (repair loop did not make it clean)"))
    return Rebuilt(state, method, {"candidates": tried, "chosen_depth": info["depth"]}, footprint)
