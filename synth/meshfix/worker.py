"""PyMeshLab steps, run only inside a child process.

``pymeshlab`` is imported inside the functions here, never at module import time: it
bundles Embree like ``bpy`` does, so importing it into the main process would break a
later ``import bpy``; and after one failed filter a MeshSet can raise ``std::bad_alloc``
on every later call, so a failed step ends the child (see :mod:`synth.meshfix.child`).

Meshes cross the process boundary as :class:`MeshState` (plain numpy arrays).
"""

from __future__ import annotations

import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np


@dataclass
class MeshState:
    """A triangle mesh in transit: positions, faces, optional wedge UVs (F*3, 2)."""

    vertices: np.ndarray
    faces: np.ndarray
    wedge_uv: np.ndarray | None = None


@dataclass
class StepRecord:
    name: str
    seconds: float
    ok: bool
    info: dict[str, Any] = field(default_factory=dict)
    error: str | None = None


@dataclass
class StepsResult:
    state: MeshState
    records: list[StepRecord]
    failed_at: int | None  # index in the requested step list, None when all ran


# ----------------------------------------------------------------- helpers


def _pml():
    import pymeshlab  # noqa: PLC0415 - child process only

    return pymeshlab


def _add_state(ms, state: MeshState) -> None:
    pml = _pml()
    kwargs = {}
    if state.wedge_uv is not None:
        kwargs["w_tex_coords_matrix"] = np.ascontiguousarray(state.wedge_uv, dtype=np.float64)
    ms.add_mesh(pml.Mesh(np.ascontiguousarray(state.vertices, dtype=np.float64),
                         np.ascontiguousarray(state.faces, dtype=np.int32), **kwargs))


def _state(ms, keep_uv: bool = True) -> MeshState:
    m = ms.current_mesh()
    m.compact()
    uv = m.wedge_tex_coord_matrix() if (keep_uv and m.has_wedge_tex_coord()) else None
    return MeshState(m.vertex_matrix().copy(), m.face_matrix().astype(np.int64), None if uv is None else uv.copy())


def _replace(ms, state: MeshState) -> None:
    ms.clear()
    _add_state(ms, state)


def _write_textured_obj(path: Path, state: MeshState, texture_png: str) -> None:
    """An OBJ MeshLab reads with valid wedge texture indices (arrays alone do not set them)."""
    from synth.meshfix.io import write_obj

    flat = np.ascontiguousarray(state.wedge_uv.reshape(-1, 2), dtype=np.float64)
    keys, inverse = np.unique(flat.view(np.complex128).reshape(-1), return_inverse=True)
    uv = np.stack([keys.real, keys.imag], axis=1)
    write_obj(path, state.vertices, state.faces, uv, inverse.reshape(-1, 3), texture_png)


def _topology(ms) -> dict[str, Any]:
    return dict(ms.get_topological_measures())


def _self_intersections(ms) -> int:
    ms.compute_selection_by_self_intersections_per_face()
    n = int(ms.current_mesh().selected_face_number())
    ms.set_selection_none()
    return n


def _percentage(value: float):
    return _pml().PercentageValue(float(value))


# ------------------------------------------------------------------ steps
# Each step takes the MeshSet and its parameters and returns an info dict.


def step_clean_duplicates(ms, **_: Any) -> dict[str, Any]:
    before = ms.current_mesh().face_number()
    ms.meshing_remove_duplicate_faces()
    ms.meshing_remove_null_faces()
    ms.meshing_remove_duplicate_vertices()
    ms.meshing_remove_unreferenced_vertices()
    return {"faces_removed": int(before - ms.current_mesh().face_number())}


def step_remove_needles(ms, ratio: float = 1e-6, **_: Any) -> dict[str, Any]:
    """Drop faces whose area is tiny relative to their longest edge squared (slivers)."""
    st = _state(ms)
    tri = st.vertices[st.faces]
    e = np.stack([tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 1], tri[:, 0] - tri[:, 2]], 1)
    longest2 = (e**2).sum(-1).max(1)
    area2 = np.linalg.norm(np.cross(e[:, 0], -e[:, 2]), axis=1)
    bad = area2 <= ratio * np.maximum(longest2, 1e-300)
    if bad.any():
        keep = ~bad
        uv = None if st.wedge_uv is None else st.wedge_uv.reshape(-1, 3, 2)[keep].reshape(-1, 2)
        _replace(ms, MeshState(st.vertices, st.faces[keep], uv))
        ms.meshing_remove_unreferenced_vertices()
    return {"faces_removed": int(bad.sum())}


def step_remove_flaps(ms, rounds: int = 3, **_: Any) -> dict[str, Any]:
    """Drop faces hanging on by one edge (two or three boundary edges): fins on a
    non-manifold edge, bow-tie wings, stray triangles.  MeshLab's non-manifold-edge
    repair may otherwise delete the surface face and keep the fin."""
    removed = 0
    for _ in range(rounds):
        st = _state(ms)
        f = st.faces
        if len(f) == 0:
            break
        e = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1).astype(np.int64)
        _, inv, counts = np.unique(e[:, 0] * (int(f.max()) + 1) + e[:, 1], return_inverse=True,
                                   return_counts=True)
        boundary = (counts[inv.reshape(-1)] == 1).reshape(3, -1).sum(0)
        bad = boundary >= 2
        if not bad.any():
            break
        keep = ~bad
        uv = None if st.wedge_uv is None else st.wedge_uv.reshape(-1, 3, 2)[keep].reshape(-1, 2)
        _replace(ms, MeshState(st.vertices, f[keep], uv))
        ms.meshing_remove_unreferenced_vertices()
        removed += int(bad.sum())
    return {"faces_removed": removed}


def step_repair_non_manifold(ms, **_: Any) -> dict[str, Any]:
    removed = 0
    for _ in range(4):
        topo = _topology(ms)
        if topo["non_two_manifold_edges"] == 0 and topo["non_two_manifold_vertices"] == 0:
            break
        before = ms.current_mesh().face_number()
        ms.meshing_repair_non_manifold_edges(method="Remove Faces")
        ms.meshing_repair_non_manifold_vertices(vertdispratio=0)
        ms.meshing_remove_unreferenced_vertices()
        removed += before - ms.current_mesh().face_number()
    topo = _topology(ms)
    return {"faces_removed": int(removed), "non_manifold_edges_left": int(topo["non_two_manifold_edges"]),
            "non_manifold_vertices_left": int(topo["non_two_manifold_vertices"])}


def step_remove_self_intersections(ms, rounds: int = 3, dilate: int = 0, **_: Any) -> dict[str, Any]:
    """Delete self-intersecting faces (and ``dilate`` rings around them, so that the hole
    left behind is re-triangulated differently when it is closed again)."""
    removed = 0
    found = 0
    for _ in range(rounds):
        ms.compute_selection_by_self_intersections_per_face()
        n = int(ms.current_mesh().selected_face_number())
        found = found or n
        if n == 0:
            break
        for _ in range(dilate):
            ms.apply_selection_dilatation()
        n = int(ms.current_mesh().selected_face_number())
        ms.meshing_remove_selected_faces()
        ms.meshing_remove_unreferenced_vertices()
        removed += n
        step_repair_non_manifold(ms)
    return {"self_intersecting_faces_found": int(found), "faces_removed": int(removed)}


def step_keep_large_components(ms, min_fraction: float = 0.1, **_: Any) -> dict[str, Any]:
    """Keep components with at least ``min_fraction`` of the largest one's area."""
    from synth.meshfix.mesh import connected_components, face_areas

    st = _state(ms)
    n, labels = connected_components(st.faces, len(st.vertices))
    if n <= 1:
        return {"components": n, "faces_removed": 0}
    area = np.bincount(labels, weights=face_areas(st.vertices, st.faces), minlength=n)
    keep_comp = area >= min_fraction * area.max()
    keep = keep_comp[labels]
    uv = None if st.wedge_uv is None else st.wedge_uv.reshape(-1, 3, 2)[keep].reshape(-1, 2)
    _replace(ms, MeshState(st.vertices, st.faces[keep], uv))
    ms.meshing_remove_unreferenced_vertices()
    return {"components": n, "components_kept": int(keep_comp.sum()), "faces_removed": int((~keep).sum())}


def step_orient(ms, **_: Any) -> dict[str, Any]:
    ms.meshing_re_orient_faces_coherently()
    return {}


#: Quadric-collapse settings tried in turn until one leaves no self-intersections; which
#: one works depends on the mesh (measured: planar quadrics help on wrapped boxes and
#: hurt on cylinders).
DECIMATION_VARIANTS: tuple[dict[str, Any], ...] = (
    {"planarquadric": False},
    {"planarquadric": True},
    {"planarquadric": False, "optimalplacement": False},
    {"planarquadric": False, "preservenormal": True},
)


def _decimate_best(ms, collapse: Callable[..., None], base: dict[str, Any],
                   accept: int = 0) -> dict[str, Any]:
    """Run ``collapse`` with each variant on a copy until the result has at most
    ``accept`` self-intersecting faces; keep the best result."""
    pml = _pml()
    source = ms.current_mesh()
    best: tuple[int, int, Any] | None = None
    for k, variant in enumerate(DECIMATION_VARIANTS):
        trial = pml.MeshSet()
        trial.add_mesh(source)
        collapse(trial, **{**base, **variant})
        trial.meshing_remove_unreferenced_vertices()
        n_self = _self_intersections(trial)
        if best is None or n_self < best[0]:
            best = (n_self, k, trial.current_mesh())
        if n_self <= accept:
            break
    assert best is not None
    ms.clear()
    ms.add_mesh(best[2])
    return {"variant": DECIMATION_VARIANTS[best[1]], "self_intersecting_faces": best[0]}


def step_decimate_texture(ms, target: int, texture_png: str, workdir: str, accept: int = 0,
                          **_: Any) -> dict[str, Any]:
    """Quadric edge collapse that keeps UV seams; needs a mesh MeshLab loaded from OBJ."""
    st = _state(ms)
    before = len(st.faces)
    if before <= target:
        return {"skipped": "already at or below target", "faces": before}
    if st.wedge_uv is None:
        raise ValueError("no texture coordinates")
    path = Path(workdir) / "decimate_in.obj"
    _write_textured_obj(path, st, texture_png)
    ms.clear()
    ms.load_new_mesh(str(path))
    info = _decimate_best(
        ms, lambda m, **kw: m.meshing_decimation_quadric_edge_collapse_with_texture(**kw),
        dict(targetfacenum=int(target), qualitythr=0.3, extratcoordw=1.0, preserveboundary=True,
             boundaryweight=1.0, optimalplacement=True), accept)
    return {"faces_before": before, "faces": int(ms.current_mesh().face_number()), **info}


def step_decimate(ms, target: int, preserve_topology: bool = True, accept: int = 0,
                  **_: Any) -> dict[str, Any]:
    """Quadric edge collapse without texture constraints (UVs are re-made later)."""
    before = ms.current_mesh().face_number()
    info: dict[str, Any] = {}
    if before > target:
        info = _decimate_best(
            ms, lambda m, **kw: m.meshing_decimation_quadric_edge_collapse(**kw),
            dict(targetfacenum=int(target), qualitythr=0.3, preserveboundary=True, boundaryweight=1.0,
                 preservetopology=bool(preserve_topology), optimalplacement=True, autoclean=True),
            accept)
    return {"faces_before": int(before), "faces": int(ms.current_mesh().face_number()), **info}


def step_subdivide(ms, target: int, **_: Any) -> dict[str, Any]:
    """Midpoint subdivision (no shape change) until the mesh has at least ``target`` faces."""
    before = ms.current_mesh().face_number()
    rounds = 0
    while ms.current_mesh().face_number() < target and rounds < 4:
        ms.meshing_surface_subdivision_midpoint(iterations=1, threshold=_percentage(0.0))
        rounds += 1
    return {"faces_before": int(before), "faces": int(ms.current_mesh().face_number()), "rounds": rounds}


def step_close_holes(ms, guard: bool = True, **_: Any) -> dict[str, Any]:
    """Close every hole, also the large one where the object stood; report the new area.

    ``guard``: MeshLab's "prevent self-intersections" check (holes it cannot close
    cleanly are left open); the caller re-checks self-intersections either way."""
    topo = _topology(ms)
    boundary = int(topo["boundary_edges"])
    if boundary == 0:
        return {"holes": 0, "new_area": 0.0}
    area_before = float(ms.get_geometric_measures()["surface_area"])
    ms.set_selection_none()
    ms.meshing_close_holes(maxholesize=boundary + 1, newfaceselected=True, selfintersection=bool(guard),
                           refinehole=False)
    new_faces = int(ms.current_mesh().selected_face_number())
    ms.set_selection_none()
    area_after = float(ms.get_geometric_measures()["surface_area"])
    after = _topology(ms)
    return {"holes": int(topo["number_holes"]), "boundary_edges": boundary, "new_faces": new_faces,
            "new_area": max(0.0, area_after - area_before),
            "boundary_edges_left": int(after["boundary_edges"])}


def step_alpha_wrap(ms, alpha_pct: float, offset_pct: float, **_: Any) -> dict[str, Any]:
    """CGAL alpha wrap: always closed, two-manifold and free of self-intersections."""
    area_before = float(ms.get_geometric_measures()["surface_area"])
    ms.generate_alpha_wrap(alpha=_percentage(alpha_pct), offset=_percentage(offset_pct))
    st = _state(ms, keep_uv=False)
    _replace(ms, st)
    area_after = float(ms.get_geometric_measures()["surface_area"])
    return {"faces": int(len(st.faces)), "alpha_pct": alpha_pct, "offset_pct": offset_pct,
            "area_change": area_after - area_before}


def step_poisson(ms, depth: int = 9, **_: Any) -> dict[str, Any]:
    ms.compute_normal_per_vertex()
    ms.generate_surface_reconstruction_screened_poisson(depth=int(depth), preclean=True)
    st = _state(ms, keep_uv=False)
    _replace(ms, st)
    return {"faces": int(len(st.faces))}


def step_drop_uv(ms, **_: Any) -> dict[str, Any]:
    _replace(ms, _state(ms, keep_uv=False))
    return {}


STEPS: dict[str, Callable[..., dict[str, Any]]] = {
    name[len("step_"):]: fn for name, fn in globals().items() if name.startswith("step_")
}


# ------------------------------------------------------------ entry points


def run_steps(state: MeshState, steps: list[tuple[str, dict[str, Any]]]) -> StepsResult:
    """Run ``steps`` in order on ``state``; stop at the first failing filter.

    A failure is reported, not raised: the caller keeps the state reached so far and
    continues in a fresh process, because this one may now be unusable.
    """
    pml = _pml()
    ms = pml.MeshSet()
    _add_state(ms, state)
    records: list[StepRecord] = []
    for i, (name, params) in enumerate(steps):
        t0 = time.perf_counter()
        snapshot = _state(ms)
        try:
            info = STEPS[name](ms, **params)
            records.append(StepRecord(name, time.perf_counter() - t0, True, info))
        except Exception as exc:  # pymeshlab raises PyMeshLabException, RuntimeError, ...
            records.append(StepRecord(name, time.perf_counter() - t0, False, {},
                                      f"{type(exc).__name__}: {exc}".splitlines()[0]))
            return StepsResult(snapshot, records, i)
    return StepsResult(_state(ms), records, None)


def measure(state: MeshState) -> dict[str, Any]:
    """Topological and geometric measures plus the number of self-intersecting faces."""
    pml = _pml()
    ms = pml.MeshSet()
    _add_state(ms, state)
    topo = _topology(ms)
    geo = dict(ms.get_geometric_measures())
    topo["self_intersecting_faces"] = _self_intersections(ms)
    topo["surface_area"] = float(geo.get("surface_area", 0.0))
    topo["volume_meshlab"] = geo.get("mesh_volume")
    return topo


def self_intersecting_faces(state: MeshState) -> np.ndarray:
    """Indices of the faces MeshLab finds intersecting another face."""
    pml = _pml()
    ms = pml.MeshSet()
    _add_state(ms, state)
    ms.compute_selection_by_self_intersections_per_face()
    return np.flatnonzero(ms.current_mesh().face_selection_array()).astype(np.int64)


def point_distances(points: np.ndarray, target: MeshState) -> np.ndarray:
    """Unsigned distance from each point to the surface of ``target`` (exact, grid-accelerated)."""
    pml = _pml()
    ms = pml.MeshSet()
    ms.add_mesh(pml.Mesh(np.ascontiguousarray(points, dtype=np.float64)))
    _add_state(ms, target)
    ms.set_current_mesh(0)
    ms.compute_scalar_by_distance_from_another_mesh_per_vertex(
        measuremesh=0, refmesh=1, signeddist=False, maxdist=_percentage(100.0))
    return np.abs(ms.mesh(0).vertex_scalar_array().copy())


def bake_texture(
    source: MeshState,
    source_texture_png: str | None,
    source_vertex_colors: np.ndarray | None,
    target_vertices: np.ndarray,
    target_faces: np.ndarray,
    target_uv: np.ndarray,
    size: int,
    out_png: str,
    workdir: str,
) -> dict[str, Any]:
    """Re-bake the original colour onto the re-parametrised mesh (closest-point transfer).

    ``target_uv`` is per target vertex (xatlas output).  Writes ``out_png``.
    """
    pml = _pml()
    ms = pml.MeshSet()
    t0 = time.perf_counter()
    if source_texture_png is not None and source.wedge_uv is not None:
        path = Path(workdir) / "bake_source.obj"
        _write_textured_obj(path, source, source_texture_png)
        ms.load_new_mesh(str(path))
        attribute = "Texture Color"
    else:
        colors = np.full((len(source.vertices), 4), 0.5)
        if source_vertex_colors is not None:
            colors[:, :3] = source_vertex_colors[:, :3] / 255.0
        colors[:, 3] = 1.0
        ms.add_mesh(pml.Mesh(np.ascontiguousarray(source.vertices, dtype=np.float64),
                             np.ascontiguousarray(source.faces, dtype=np.int32), v_color_matrix=colors))
        attribute = "Vertex Color"
    ms.add_mesh(pml.Mesh(
        np.ascontiguousarray(target_vertices, dtype=np.float64),
        np.ascontiguousarray(target_faces, dtype=np.int32),
        v_tex_coords_matrix=np.ascontiguousarray(target_uv, dtype=np.float64),
        w_tex_coords_matrix=np.ascontiguousarray(target_uv[target_faces].reshape(-1, 2), dtype=np.float64)))
    ms.transfer_attributes_to_texture_per_vertex(
        sourcemesh=0, targetmesh=1, attributeenum=attribute, upperbound=_percentage(5.0),
        textname=Path(out_png).name, textw=int(size), texth=int(size), overwrite=False, pullpush=True)
    ms.mesh(1).texture(0).save(out_png)
    return {"attribute": attribute, "seconds": time.perf_counter() - t0}


def safe_call(fn: Callable[..., Any], *args: Any, **kwargs: Any) -> tuple[bool, Any]:
    """Call ``fn``; return (True, result) or (False, one-line error)."""
    try:
        return True, fn(*args, **kwargs)
    except Exception as exc:
        last = traceback.format_exception_only(type(exc), exc)[-1].strip()
        return False, last.splitlines()[0]
