"""``synth repair``: turn a phone scan into a closed, textured, metric object model.

Order (see docs/reference on phone scans): load -> weld UV-seam duplicates -> units and
axes -> remove the support surface and floating fragments -> clean (duplicate and
degenerate faces, non-manifold edges/vertices, self-intersections, orientation) ->
decimate keeping UVs -> close all holes (alpha-wrap fallback) -> re-parametrise with
xatlas and re-bake the texture from the original -> recentre -> write and measure.

PyMeshLab only runs in a child process (:mod:`synth.meshfix.child`).
"""

from __future__ import annotations

import json
import os
import re
import shutil
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image

from synth.errors import SynthError
from synth.meshfix import worker
from synth.meshfix.child import ChildError, ChildRunner
from synth.meshfix.io import DEFAULT_MAX_FACES, load_scan, write_obj
from synth.meshfix.mesh import (
    ScanMesh, boundary_loops, closest_points, connected_components, edge_stats, sample_surface,
    sample_texture, signed_volume, surface_colors, vertex_normals, weld,
)
from synth.meshfix.report import Deviation, MeshMetrics, RepairReport, Step, TextureError
from synth.meshfix.support import remove_fragments, remove_support
from synth.meshfix.worker import MeshState

#: Plausible bounding-box diagonal of a hand-held object, metres.
MIN_DIAG_M, MAX_DIAG_M = 0.01, 1.5
UNIT_SCALES = {"m": 1.0, "cm": 0.01, "mm": 0.001}
NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")


@dataclass
class RepairOptions:
    target_faces: int = 25_000
    texture_size: int = 2048
    points: int = 50_000
    keep_support: bool = False
    units: str = "auto"
    max_faces: int = DEFAULT_MAX_FACES
    seed: int = 0
    deviation_samples: int = 30_000
    render: bool = True
    #: "auto": fill holes, alpha wrap only where that fails; "wrap": always alpha wrap
    close_method: str = "auto"


@dataclass
class RepairResult:
    out_dir: Path
    name: str
    report: RepairReport
    timings: dict[str, float] = field(default_factory=dict)


class _Timer:
    """Collects named step timings for the report."""

    def __init__(self) -> None:
        self.steps: list[Step] = []

    def add(self, name: str, seconds: float, info: dict[str, Any] | None = None,
            ok: bool = True, error: str | None = None) -> None:
        self.steps.append(Step(name, round(seconds, 4), ok, info or {}, error))

    def run(self, name: str, fn, *args, **kwargs):
        t0 = time.perf_counter()
        result = fn(*args, **kwargs)
        info = result[1] if isinstance(result, tuple) and len(result) == 2 and isinstance(result[1], dict) else {}
        self.add(name, time.perf_counter() - t0, info)
        return result


# ------------------------------------------------------------------ units and axes


def choose_units(diag: float, kind: str, units: str, fname: str) -> tuple[float, str]:
    """Scale to metres from the size, or an error when no unit gives a plausible size."""
    def plausible(d: float) -> bool:
        return MIN_DIAG_M <= d <= MAX_DIAG_M

    if units != "auto":
        scale = UNIT_SCALES[units]
        if not plausible(diag * scale):
            raise SynthError(
                f"{fname}: size: bounding-box diagonal {diag * scale:.4g} m in {units} is implausible "
                f"for a hand-held object (expected {MIN_DIAG_M * 100:g} cm..{MAX_DIAG_M:g} m)")
        return scale, f"{units} (given)"
    if kind == "gltf":
        if not plausible(diag):
            raise SynthError(
                f"{fname}: size: glTF is metric but the bounding-box diagonal is {diag:.4g} m, implausible "
                f"for a hand-held object (expected {MIN_DIAG_M * 100:g} cm..{MAX_DIAG_M:g} m)")
        return 1.0, "m (glTF)"
    if plausible(diag):
        return 1.0, "m (size)"
    candidates = [(u, s) for u, s in UNIT_SCALES.items() if u != "m" and plausible(diag * s)]
    if not candidates:
        raise SynthError(
            f"{fname}: size: bounding-box diagonal {diag:.4g} (file units) is implausible for a "
            f"hand-held object in m, cm or mm (expected {MIN_DIAG_M * 100:g} cm..{MAX_DIAG_M:g} m); "
            "check the file or pass --units")
    # both cm and mm can fit: take the one nearer a typical scanned object (~15 cm)
    unit, scale = min(candidates, key=lambda us: abs(np.log(diag * us[1] / 0.15)))
    return scale, f"{unit} (detected from size)"


def axes_matrix(kind: str) -> np.ndarray:
    """Rotation to Z-up: glTF is Y-up (x, y, z) -> (x, -z, y); OBJ/PLY are taken as Z-up."""
    m = np.eye(4)
    if kind == "gltf":
        m[:3, :3] = [[1, 0, 0], [0, 0, -1], [0, 1, 0]]
    return m


# ----------------------------------------------------------------------- metrics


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


def _deviation(d: np.ndarray, diag: float) -> Deviation:
    return Deviation(float(d.mean()), float(np.percentile(d, 95)), float(d.max()), int(len(d)),
                     float(d.mean() / diag), float(np.percentile(d, 95) / diag), float(d.max() / diag))


# ------------------------------------------------------------------ main entry


def repair(input_path: Path, out_dir: Path, name: str | None = None,
           options: RepairOptions | None = None) -> RepairResult:
    """Run the whole repair; write into a temp dir beside ``out_dir`` and rename at the end."""
    opts = options or RepairOptions()
    input_path = Path(input_path)
    out_dir = Path(out_dir)
    name = name or re.sub(r"[^A-Za-z0-9_.-]+", "_", input_path.stem).strip("._-") or "object"
    if not NAME_RE.match(name):
        raise SynthError(f"--name: '{name}' must be 1-64 letters, digits, '_', '-' or '.'")
    if opts.target_faces < 100:
        raise SynthError(f"--target-faces: {opts.target_faces} is too small (at least 100)")
    if not 64 <= opts.texture_size <= 8192:
        raise SynthError(f"--texture-size: {opts.texture_size} must be within 64..8192")
    if opts.points < 1:
        raise SynthError(f"--points: {opts.points} must be positive")
    if out_dir.exists() and not out_dir.is_dir():
        raise SynthError(f"{out_dir}: --out exists and is not a directory")
    if out_dir.is_dir() and any(out_dir.iterdir()) and not (out_dir / "report.json").is_file():
        raise SynthError(f"{out_dir}: --out is a non-empty directory that is not a previous repair output")
    parent = out_dir.resolve().parent
    if not parent.is_dir():
        raise SynthError(f"{out_dir}: --out: parent directory {parent} does not exist")

    tmp = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.tmp-", dir=parent))
    work = Path(tempfile.mkdtemp(prefix="synth-meshfix-"))
    try:
        try:
            report = _repair_into(input_path, tmp, work, name, opts)
        except ChildError as exc:  # a crash inside PyMeshLab: still one line, exit 2
            raise SynthError(f"{input_path.name}: repair: mesh processing failed ({exc})") from None
        _swap_into_place(tmp, out_dir)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return RepairResult(out_dir, name, report, {s.name: s.seconds for s in report.steps})


def _swap_into_place(tmp: Path, out_dir: Path) -> None:
    if out_dir.exists():
        old = out_dir.with_name(f".{out_dir.name}.old-{os.getpid()}")
        os.rename(out_dir, old)
        os.rename(tmp, out_dir)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.rename(tmp, out_dir)


def _repair_into(input_path: Path, out: Path, work: Path, name: str, opts: RepairOptions) -> RepairReport:
    t_start = time.perf_counter()
    rng = np.random.default_rng(opts.seed)
    timer = _Timer()
    notes: list[str] = []
    fname = input_path.name

    # -- load, weld
    raw, kind = timer.run("load", load_scan, input_path, opts.max_faces)
    notes.extend(raw.notes)
    t0 = time.perf_counter()
    mesh, merged = weld(raw)
    timer.add("weld_uv_seams", time.perf_counter() - t0, {"vertices_merged": merged,
                                                           "vertices_before": raw.n_vertices})

    # -- units and axes
    t0 = time.perf_counter()
    diag_file = mesh.diagonal()
    if diag_file <= 0:
        raise SynthError(f"{fname}: vertices: all vertices coincide (zero size)")
    scale, unit_note = choose_units(diag_file, kind, opts.units, fname)
    t_norm = axes_matrix(kind)
    t_norm[:3, :3] *= scale
    mesh = mesh.transformed(t_norm)
    units = {"input_units": unit_note, "scale_to_metres": scale,
             "axes": "Y-up glTF rotated to Z-up" if kind == "gltf" else "Z-up (as stored)",
             "input_diagonal_file_units": diag_file}
    timer.add("units_axes", time.perf_counter() - t0, units)

    texture_png: str | None = None
    if mesh.texture is not None:
        texture_png = str(work / "source_texture.png")
        Image.fromarray(mesh.texture).save(texture_png, compress_level=1)

    with ChildRunner() as runner:
        t0 = time.perf_counter()
        input_metrics = mesh_metrics(runner, mesh)
        timer.add("measure_input", time.perf_counter() - t0)

        # -- support surface and fragments
        support_info: dict[str, Any] = {"found": False, "skipped": opts.keep_support}
        if not opts.keep_support:
            t0 = time.perf_counter()
            obj, sup = remove_support(mesh, rng)
            support_info = {k: v for k, v in sup.__dict__.items()}
            timer.add("remove_support", time.perf_counter() - t0, support_info)
        else:
            obj = mesh
        obj, frag_info = timer.run("remove_fragments", remove_fragments, obj)
        if obj.n_faces == 0:
            raise SynthError(f"{fname}: faces: nothing left after removing the support surface")

        # -- clean, decimate, close holes (PyMeshLab, child process)
        state = MeshState(obj.vertices, obj.faces,
                          None if obj.wedge_uv is None else obj.wedge_uv.reshape(-1, 2))
        clean_steps: list[tuple[str, dict[str, Any]]] = [
            ("clean_duplicates", {}), ("remove_needles", {}), ("remove_flaps", {}),
            ("repair_non_manifold", {}), ("remove_flaps", {}),
            ("remove_self_intersections", {}), ("keep_large_components", {"min_fraction": 0.1}),
            ("orient", {}),
        ]
        target = opts.target_faces
        fallbacks: dict[str, tuple[str, dict[str, Any]]] = {}
        # a few self-intersections after the first decimation are left to the repair loop
        accept = max(2, target // 1000)
        if obj.n_faces > target:
            if state.wedge_uv is not None and texture_png is not None:
                clean_steps.append(("decimate_texture", {"target": target, "texture_png": texture_png,
                                                         "workdir": str(work), "accept": accept}))
                fallbacks["decimate_texture"] = ("decimate", {"target": target, "accept": accept})
            else:
                clean_steps.append(("decimate", {"target": target, "accept": accept}))
        clean_steps += [("drop_uv", {}), ("close_holes", {})]
        state, records = runner.run_steps(state, clean_steps, fallbacks)
        _add_records(timer, records)
        new_area = sum(r.info.get("new_area", 0.0) for r in records if r.name == "close_holes" and r.ok)
        method = "clean + decimate + close holes"

        state, method, extra_area = _finish_topology(runner, timer, state, target, method,
                                                     force_wrap=opts.close_method == "wrap")
        new_area += extra_area
        result_metrics = mesh_metrics(runner, state)
        if not is_clean(result_metrics):
            raise SynthError(f"{fname}: repair: could not produce a closed two-manifold mesh "
                             f"({_problems(result_metrics)})")

        # orientation: outward normals, positive volume
        faces = state.faces
        if signed_volume(state.vertices, faces) < 0:
            faces = faces[:, ::-1].copy()
        verts = state.vertices

        # -- re-parametrise and re-bake
        t0 = time.perf_counter()
        pos_faces, uv, uv_faces = parametrize(verts, faces, opts.texture_size)
        timer.add("parametrize_xatlas", time.perf_counter() - t0, {"uv_vertices": int(len(uv))})
        faces = pos_faces
        tex_path = out / f"{name}.png"
        t0 = time.perf_counter()
        # Bake from vertices snapped onto the original surface: MeshLab's transfer picks
        # wrong colours for a target lying just outside the source (an alpha wrap's offset).
        d_snap, f_snap, b_snap = closest_points(verts, obj.vertices, obj.faces, rng=rng, oversample=1)
        bake_verts = verts.copy()
        snap = d_snap < 0.01 * obj.diagonal()
        bake_verts[snap] = np.einsum("ij,ijk->ik", b_snap[snap], obj.vertices[obj.faces[f_snap[snap]]])
        # ... and on a surface point exactly: a hair inside (measured: on or just outside a
        # flat source region the transfer returns wrong texels, just inside it is right)
        bake_verts -= vertex_normals(bake_verts, faces) * (2e-4 * obj.diagonal())
        uv_vertices = np.zeros((len(uv), 3))
        uv_vertices[uv_faces] = bake_verts[faces]
        try:
            bake_info = runner.call(
                worker.bake_texture,
                MeshState(obj.vertices, obj.faces, None if obj.wedge_uv is None else obj.wedge_uv.reshape(-1, 2)),
                texture_png, obj.vertex_colors, uv_vertices, uv_faces, uv, opts.texture_size,
                str(tex_path), str(work))
        except ChildError as exc:
            raise SynthError(f"{fname}: texture: re-baking failed ({exc})") from None
        timer.add("bake_texture", time.perf_counter() - t0, bake_info)

        # -- recentre at the bounding-box centre
        lo, hi = verts[np.unique(faces)].min(0), verts[np.unique(faces)].max(0)
        centre = (lo + hi) / 2
        t_centre = np.eye(4)
        t_centre[:3, 3] = -centre
        input_to_output = t_centre @ t_norm
        verts = verts - centre
        obj_out = obj.transformed(t_centre)
        mesh_out = mesh.transformed(t_centre)
        texture = np.asarray(Image.open(tex_path).convert("RGB"))
        result = ScanMesh(verts, faces, uv[uv_faces], texture)

        # -- write
        t0 = time.perf_counter()
        write_obj(out / f"{name}.obj", verts, faces, uv, uv_faces, tex_path.name)
        pts, _, _ = sample_surface(verts, faces, opts.points, rng)
        np.savetxt(out / "points.xyz", pts, fmt="%.6f")
        output_metrics = mesh_metrics(runner, result)
        info = model_info(result, output_metrics, rng)
        info["name"] = name
        (out / "model_info.json").write_text(json.dumps(info, indent=2) + "\n")
        timer.add("write", time.perf_counter() - t0)

        # -- measure: deviation, texture error
        t0 = time.perf_counter()
        diag_ref = obj_out.diagonal()  # the object's size, without support and fragments
        p_in, _, _ = sample_surface(obj_out.vertices, obj_out.faces, opts.deviation_samples, rng)
        p_out, f_out, b_out = sample_surface(verts, faces, opts.deviation_samples, rng)
        d_in_out = runner.call(worker.point_distances, p_in, MeshState(verts, faces))
        d_out_in = runner.call(worker.point_distances, p_out, MeshState(obj_out.vertices, obj_out.faces))
        dev_io, dev_oi = _deviation(d_in_out, diag_ref), _deviation(d_out_in, diag_ref)
        unsupported = float((d_out_in > 0.005 * diag_ref).mean() * output_metrics.area)
        tex_err = texture_error(obj_out, result, p_out, f_out, b_out, 0.005 * diag_ref)
        timer.add("measure_output", time.perf_counter() - t0)

        # input metrics in the output frame (recentred)
        input_metrics.bbox_min = (np.array(input_metrics.bbox_min) - centre).tolist()
        input_metrics.bbox_max = (np.array(input_metrics.bbox_max) - centre).tolist()

        if opts.render:
            from synth.meshfix.render import before_after

            t0 = time.perf_counter()
            before_after(mesh_out, result, out / "before_after.png", rng)
            timer.add("render_before_after", time.perf_counter() - t0)

    acceptance = {
        "closed_two_manifold": is_clean(output_metrics),
        "volume_positive": bool((output_metrics.volume or 0) > 0),
        "mean_input_to_output_le_0.2pct_diag": dev_io.mean_rel_diag <= 0.002,
        "face_count_within_5pct": abs(output_metrics.faces - target) <= 0.05 * target,
        "texture_psnr_ge_28db": tex_err.psnr_db is None or tex_err.psnr_db >= 28.0,
    }
    report = RepairReport(
        input_file=str(input_path), output_name=name,
        settings={"target_faces": target, "texture_size": opts.texture_size, "points": opts.points,
                  "keep_support": opts.keep_support, "units": opts.units, "seed": opts.seed},
        units=units, input_to_output=input_to_output.tolist(),
        input=input_metrics, output=output_metrics,
        deviation_input_to_output=dev_io, deviation_output_to_input=dev_oi,
        deviation_reference=("input surface without the removed support and fragments, mapped by "
                             "input_to_output; relative values divide by the input bounding-box diagonal"),
        reference_bbox={"min": obj_out.bbox()[0].tolist(), "max": obj_out.bbox()[1].tolist()},
        texture=tex_err, new_surface_area=float(new_area), unsupported_surface_area=unsupported,
        support_removed=support_info, fragments_removed=frag_info, repair_method=method,
        acceptance=acceptance, steps=timer.steps,
        total_seconds=round(time.perf_counter() - t_start, 3), notes=notes)
    (out / "report.json").write_text(json.dumps(report.to_json(), indent=2) + "\n")
    return report


def _add_records(timer: _Timer, records: list[worker.StepRecord]) -> None:
    for r in records:
        timer.add(r.name, r.seconds, r.info, r.ok, r.error)


def _problems(m: MeshMetrics) -> str:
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


def _fix_loop(runner: ChildRunner, timer: _Timer, state: MeshState, target: int, rounds: int,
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
        _add_records(timer, [_rename(r, f"{r.name}#{tag}{attempt + 1}") for r in records])
        extra_area += sum(r.info.get("new_area", 0.0) for r in records if r.name.startswith("close_holes") and r.ok)
        m = mesh_metrics(runner, state)
    return state, extra_area, m


def _finish_topology(runner: ChildRunner, timer: _Timer, state: MeshState, target: int,
                     method: str, force_wrap: bool = False) -> tuple[MeshState, str, float]:
    """Make the closed mesh clean and at the target size, falling back to an alpha wrap."""
    closed_state = state
    extra_area = 0.0
    fixed = state
    if not force_wrap:
        fixed, extra_area, m = _fix_loop(runner, timer, state, target, 3, "fix")
        if is_clean(m) and abs(m.faces - target) <= 0.05 * target:
            return fixed, method, extra_area

    # fallback: alpha wrap of the hole-closed surface (closed, two-manifold, no
    # self-intersections by construction), then decimate to the target.  Decimating a
    # wrap by much more than ~3x creates self-intersections (measured), so a probe wrap
    # at alpha 2 % sets a finer alpha whose wrap is about 3x the target.
    probe_alpha, probe_offset = 2.0, 0.1
    probe, records = runner.run_steps(closed_state, [
        ("alpha_wrap", {"alpha_pct": probe_alpha, "offset_pct": probe_offset})])
    _add_records(timer, records)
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
        _add_records(timer, records)
        if not all(r.ok for r in records):
            continue
        wrapped, _, m = _fix_loop(runner, timer, wrapped, target, 3, f"wrap{alpha}-")
        if is_clean(m) and abs(m.faces - target) <= 0.05 * target:
            return wrapped, f"alpha wrap fallback (alpha {alpha}% of diagonal, offset {offset}%)", extra_area

    # last resort: screened Poisson reconstruction of the hole-closed surface
    rebuilt, records = runner.run_steps(closed_state, [
        ("poisson", {"depth": 8}), ("keep_large_components", {"min_fraction": 1.0}),
        ("decimate", {"target": target}), ("orient", {})])
    _add_records(timer, records)
    if all(r.ok for r in records):
        rebuilt, _, m = _fix_loop(runner, timer, rebuilt, target, 3, "poisson-")
        if is_clean(m) and abs(m.faces - target) <= 0.05 * target:
            return rebuilt, "screened Poisson fallback", extra_area
    return fixed, method, extra_area


def _rename(r: worker.StepRecord, name: str) -> worker.StepRecord:
    r.name = name
    return r


# ------------------------------------------------------------------ texture


def parametrize(vertices: np.ndarray, faces: np.ndarray, texture_size: int
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """xatlas charts and packing. Returns (faces into ``vertices``, uv (U,2), uv faces (F,3))."""
    import xatlas

    atlas = xatlas.Atlas()
    atlas.add_mesh(vertices.astype(np.float32), faces.astype(np.uint32))
    chart = xatlas.ChartOptions()
    chart.max_iterations = 1
    pack = xatlas.PackOptions()
    pack.resolution = int(texture_size)
    pack.padding = 2
    pack.bilinear = True
    pack.bruteForce = False
    atlas.generate(chart_options=chart, pack_options=pack)
    vmapping, indices, uvs = atlas[0]
    pos_faces = vmapping[indices].astype(np.int64)
    return pos_faces, uvs.astype(np.float64), indices.astype(np.int64)


def texture_error(reference: ScanMesh, result: ScanMesh, points: np.ndarray, faces_idx: np.ndarray,
                  bary: np.ndarray, max_dist: float) -> TextureError:
    """PSNR of the baked colour against the original at result surface points that lie
    on the original surface (within ``max_dist``); hole caps have no original colour."""
    if reference.texture is None and reference.vertex_colors is None:
        return TextureError(None, None, 0, "input has no colour; a constant grey texture was written")
    got = sample_texture(result.texture, np.einsum("ij,ijk->ik", bary, result.wedge_uv[faces_idx]))
    d, rf, rb = closest_points(points, reference.vertices, reference.faces, oversample=1)
    ok = d <= max_dist
    if ok.sum() == 0:
        return TextureError(None, None, 0, "no result point lies on the input surface")
    want = surface_colors(reference, rf[ok], rb[ok])
    mse = float(((got[ok] - want) ** 2).mean())
    psnr = 99.0 if mse <= 1e-10 else 10 * np.log10(255.0**2 / mse)
    return TextureError(float(psnr), float(np.sqrt(mse)), int(ok.sum()),
                        "RGB 0..255 at result surface points on the input surface")


# ---------------------------------------------------------------- model info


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
