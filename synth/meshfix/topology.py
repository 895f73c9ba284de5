"""Making the mesh closed, two-manifold and on its face budget: the repair loop, the
alpha-wrap fallback (with its projection back onto the scanned surface) and the
screened-Poisson last resort; and the measures that decide when that is done.

Every PyMeshLab call goes through a :class:`~synth.meshfix.child.ChildRunner`.
"""

from __future__ import annotations

import time
from typing import Any, Callable

import numpy as np

from synth.meshfix import worker
from synth.meshfix.child import ChildRunner
from synth.meshfix.mesh import (
    ScanMesh, boundary_loops, closest_points, connected_components, edge_stats, signed_volume,
)
from synth.meshfix.report import MeshMetrics, Step
from synth.meshfix.worker import MeshState


class Timer:
    """Collects named step timings for the report."""

    def __init__(self, progress: Callable[[str], None] | None = None) -> None:
        self.steps: list[Step] = []
        self.progress = progress

    def stage(self, text: str) -> None:
        """Announce a stage of the repair (the CLI prints it as a progress line)."""
        if self.progress is not None:
            self.progress(text)

    def add(self, name: str, seconds: float, info: dict[str, Any] | None = None,
            ok: bool = True, error: str | None = None) -> None:
        self.steps.append(Step(name, round(seconds, 4), ok, info or {}, error))

    def run(self, name: str, fn, *args, **kwargs):
        t0 = time.perf_counter()
        result = fn(*args, **kwargs)
        info = result[1] if isinstance(result, tuple) and len(result) == 2 and isinstance(result[1], dict) else {}
        self.add(name, time.perf_counter() - t0, info)
        return result


def mesh_metrics(runner: ChildRunner, mesh: ScanMesh | MeshState) -> MeshMetrics:
    v, f = (mesh.vertices, mesh.faces)
    topo = runner.call(worker.measure, MeshState(v, f))
    es = edge_stats(f)
    n_comp, _ = connected_components(f, len(v))
    used = v[np.unique(f)]
    lo, hi = used.min(0), used.max(0)
    two_manifold = bool(topo["is_mesh_two_manifold"])
    watertight = two_manifold and es["boundary_edges"] == 0 and es["non_manifold_edges"] == 0
    holes = boundary_loops(f)
    return MeshMetrics(
        faces=int(len(f)), vertices=int(len(np.unique(f))), components=int(n_comp),
        boundary_edges=int(es["boundary_edges"]), holes=holes,
        non_manifold_edges=int(es["non_manifold_edges"]),
        non_manifold_vertices=int(topo["non_two_manifold_vertices"]),
        self_intersecting_faces=int(topo["self_intersecting_faces"]),
        two_manifold=two_manifold, watertight=bool(watertight),
        consistently_oriented=bool(es["consistently_oriented"]),
        genus=int(topo["genus"]) if topo.get("genus", -1) >= 0 else None,
        area=float(topo["surface_area"]),
        volume=float(signed_volume(v, f)) if watertight else None,
        bbox_min=lo.tolist(), bbox_max=hi.tolist(), extents=(hi - lo).tolist(),
        diagonal=float(np.linalg.norm(hi - lo)))


def is_clean(m: MeshMetrics) -> bool:
    return (m.watertight and m.two_manifold and m.components == 1 and m.self_intersecting_faces == 0
            and m.non_manifold_vertices == 0 and m.consistently_oriented)


def add_records(timer: Timer, records: list[worker.StepRecord]) -> None:
    for r in records:
        timer.add(r.name, r.seconds, r.info, r.ok, r.error)


def problems(m: MeshMetrics) -> str:
    bits = []
    if m.boundary_edges:
        bits.append(f"{m.boundary_edges} boundary edges")
    if m.non_manifold_edges or m.non_manifold_vertices:
        bits.append(f"{m.non_manifold_edges} non-manifold edges, {m.non_manifold_vertices} vertices")
    if m.self_intersecting_faces:
        bits.append(f"{m.self_intersecting_faces} self-intersecting faces")
    if m.components != 1:
        bits.append(f"{m.components} components")
    if not m.consistently_oriented:
        bits.append("inconsistent winding")
    return ", ".join(bits) or "unknown"


def fix_loop(runner: ChildRunner, timer: Timer, state: MeshState, target: int, rounds: int,
              tag: str) -> tuple[MeshState, float, MeshMetrics]:
    """Alternate repairs (self-intersections, holes) and size fixes until clean and on target."""
    extra_area = 0.0
    m = mesh_metrics(runner, state)
    for attempt in range(rounds):
        if is_clean(m) and abs(m.faces - target) <= 0.03 * target:
            break
        if is_clean(m):
            steps = ([("decimate", {"target": target})] if m.faces > target else
                     [("subdivide", {"target": target}), ("decimate", {"target": target})])
        else:
            last = attempt == rounds - 1
            steps = [("remove_self_intersections", {"dilate": attempt}), ("repair_non_manifold", {}),
                     ("remove_flaps", {}), ("keep_large_components", {"min_fraction": 1.0}), ("orient", {}),
                     ("close_holes", {}),
                     # last round: close what the guarded filler left open, then re-check
                     *([("close_holes", {"guard": False})] if last else [])]
        state, records = runner.run_steps(state, steps)
        add_records(timer, [_rename(r, f"{r.name}#{tag}{attempt + 1}") for r in records])
        extra_area += sum(r.info.get("new_area", 0.0) for r in records if r.name.startswith("close_holes") and r.ok)
        m = mesh_metrics(runner, state)
    return state, extra_area, m


def on_target(m: MeshMetrics, target: int, tol: float = 0.05) -> bool:
    return is_clean(m) and abs(m.faces - target) <= tol * target


def finish_topology(runner: ChildRunner, timer: Timer, state: MeshState, target: int, method: str,
                    force_wrap: bool = False, shell: bool = False) -> tuple[MeshState, str, float]:
    """Make the closed mesh clean and at the target size, falling back to an alpha wrap
    (projected back onto the surface it wraps, unless ``shell``: a thin shell around an
    open surface must keep its thickness) and then to a screened Poisson reconstruction."""
    closed_state = state
    extra_area = 0.0
    fixed = state
    if not force_wrap:
        timer.stage("repair loop (self-intersections, holes, face count)")
        fixed, extra_area, m = fix_loop(runner, timer, state, target, 3, "fix")
        if on_target(m, target):
            return fixed, method, extra_area

    # fallback: alpha wrap of the hole-closed surface (closed, two-manifold, no
    # self-intersections by construction), then decimate to the target.  Decimating a
    # wrap by much more than ~3x creates self-intersections (measured), so a probe wrap
    # at alpha 2 % sets a finer alpha whose wrap is about 3x the target.
    timer.stage("alpha wrap " + ("(thin shell around the open surface)" if shell else "fallback"))
    probe_alpha, probe_offset = 2.0, 0.1
    probe, records = runner.run_steps(closed_state, [
        ("alpha_wrap", {"alpha_pct": probe_alpha, "offset_pct": probe_offset})])
    add_records(timer, records)
    candidates: list[tuple[float, float, MeshState | None]] = []
    if all(r.ok for r in records):
        fine = float(np.clip(probe_alpha * np.sqrt(len(probe.faces) / (3.0 * target)), 0.5, probe_alpha))
        if fine < 0.9 * probe_alpha:
            candidates.append((round(fine, 2), round(0.05 * fine, 3), None))
        candidates.append((probe_alpha, probe_offset, probe))
    for alpha, offset, wrapped in candidates:
        steps: list[tuple[str, dict[str, Any]]] = [("decimate", {"target": target}), ("orient", {})]
        if wrapped is None:
            steps.insert(0, ("alpha_wrap", {"alpha_pct": alpha, "offset_pct": offset}))
            wrapped = closed_state
        wrapped, records = runner.run_steps(wrapped, steps)
        add_records(timer, records)
        if not all(r.ok for r in records):
            continue
        wrapped, _, m = fix_loop(runner, timer, wrapped, target, 3, f"wrap{alpha}-")
        if on_target(m, target):
            label = f"alpha wrap (alpha {alpha}% of diagonal, offset {offset}%)"
            if shell:
                return wrapped, f"thin closed shell around the open surface: {label}", extra_area
            if len(closed_state.faces):
                timer.stage("project the wrap back onto the scanned surface")
                t0 = time.perf_counter()
                reference = ScanMesh(closed_state.vertices, closed_state.faces)
                wrapped, info = project_onto(runner, wrapped, reference, max_move=(alpha + 2 * offset) / 100)
                timer.add("project_wrap", time.perf_counter() - t0, info)
                if info.get("moved"):
                    label += ", projected back onto the scan"
            return wrapped, f"alpha wrap fallback: {label}", extra_area

    # last resort: screened Poisson reconstruction of the hole-closed surface
    timer.stage("screened Poisson fallback")
    rebuilt, records = runner.run_steps(closed_state, [
        ("poisson", {"depth": 8}), ("keep_large_components", {"min_fraction": 1.0}),
        ("decimate", {"target": target}), ("orient", {})])
    add_records(timer, records)
    if all(r.ok for r in records):
        rebuilt, _, m = fix_loop(runner, timer, rebuilt, target, 3, "poisson-")
        if on_target(m, target):
            return rebuilt, "screened Poisson fallback", extra_area
    return fixed, method, extra_area


def project_onto(runner: ChildRunner, state: MeshState, reference: ScanMesh, max_move: float,
                 clearance: float = 1e-4, rounds: int = 8) -> tuple[MeshState, dict[str, Any]]:
    """Move the vertices of a clean (wrapped) mesh towards their closest points of the
    scanned surface, keeping the mesh free of self-intersections.

    An alpha wrap lies ``offset`` outside the scan and bridges concavities narrower
    than ``alpha``; each vertex closer to the scan than ``max_move`` (a fraction of the
    reference diagonal) moves along its closest-point direction to ``clearance`` x the
    diagonal from it - not onto it: the two sides of a thin part would then touch,
    and whether touching faces intersect flips with rounding (measured: 20 faces after
    recentring a mesh that tested clean).  Where faces intersect, the vertices of those
    faces (and their neighbours) go back to their wrapped positions, repeated until the
    mesh is clean again; if it never is, nothing is moved."""
    diag = reference.diagonal()
    v0 = state.vertices
    d, f, b = closest_points(v0, reference.vertices, reference.faces, oversample=1)
    target = np.einsum("ij,ijk->ik", b, reference.vertices[reference.faces[f]])
    keep = clearance * diag
    movable = (d <= max_move * diag) & (d > keep)
    v = v0.copy()
    v[movable] = target[movable] + (v0[movable] - target[movable]) * (keep / d[movable])[:, None]
    reverted = 0
    n0 = _unit_normals(v0, state.faces)

    def revert(faces_idx: np.ndarray) -> int:
        ring = np.isin(state.faces, np.unique(state.faces[faces_idx])).any(1)
        back = np.unique(state.faces[ring])
        count = int(movable[back].sum())
        movable[back] = False
        v[back] = v0[back]
        return count

    # vertices that land (almost) on the same point - a reference vertex or edge is the
    # closest point of several - touch without sharing a vertex; MeshLab's float32
    # copy then decides by rounding whether their faces intersect (measured: clean in
    # one frame, 14 intersecting faces after recentring)
    from scipy.spatial import cKDTree

    pairs = cKDTree(v).query_pairs(0.3 * keep, output_type="ndarray")
    if len(pairs):
        close = np.unique(pairs)
        reverted += revert(np.flatnonzero(np.isin(state.faces, close).any(1)))

    for _ in range(rounds):
        # fold-overs first: a face turned by more than 60 degrees, or degenerate, overlaps
        # its neighbours in a way the intersection test may or may not see
        n1 = _unit_normals(v, state.faces)
        folded = np.flatnonzero(np.einsum("ij,ij->i", n0, n1) < 0.5)
        if len(folded):
            reverted += revert(folded)
            continue
        # tested where the output will be: recentred at its bounding-box centre, the same
        # arithmetic as the repair's recentring (the verdict on faces a hair apart depends on it)
        here = MeshState(recentred(v, state.faces), state.faces)
        m = mesh_metrics(runner, here)
        if is_clean(m):
            return MeshState(v, state.faces), {"moved": int(movable.sum()), "reverted": reverted,
                                               "mean_move": float(d[movable].mean()) if movable.any() else 0.0}
        bad = runner.call(worker.self_intersecting_faces, here)
        if len(bad) == 0:
            break
        reverted += revert(bad)
    return state, {"moved": 0, "reverted": reverted, "note": "projection kept creating self-intersections"}


def recentred(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    """``v`` with the bounding-box centre of the used vertices at the origin."""
    used = v[np.unique(f)]
    return v - (used.min(0) + used.max(0)) / 2


def _unit_normals(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    """Face normals scaled to unit length; zero for a degenerate face (so it counts as turned)."""
    t = v[f]
    n = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
    length = np.linalg.norm(n, axis=1, keepdims=True)
    return np.where(length > 0, n / np.maximum(length, 1e-300), 0.0)


def _rename(r: worker.StepRecord, name: str) -> worker.StepRecord:
    r.name = name
    return r


