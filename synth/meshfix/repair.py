"""``synth repair``: turn a phone scan into a closed, textured, metric object model.

The repair is a sequence of named steps (:class:`_Repair`), each taking and returning
typed data: load -> weld UV-seam duplicates -> degenerate-input check -> units and
axes -> remove the support surface and floating fragments -> open-surface check ->
clean (duplicate and degenerate faces, non-manifold edges/vertices,
self-intersections, orientation) -> decimate keeping UVs -> flat cap in the support
plane -> close the remaining holes (repair loop; alpha-wrap fallback projected back
onto the scan; Poisson last resort) -> re-parametrise with xatlas and re-bake the
texture from the original -> recentre -> write -> measure -> acceptance.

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
from typing import Any, Callable

import numpy as np
from PIL import Image

from synth.errors import SynthError
from synth.meshfix import worker
from synth.meshfix.cap import footprint_distance, open_surface, planar_caps
from synth.meshfix.child import ChildError, ChildRunner
from synth.meshfix.io import DEFAULT_MAX_FACES, load_scan, write_obj
from synth.meshfix.mesh import ScanMesh, sample_surface, signed_volume, weld
from synth.meshfix.repaired_model_info import model_info, suggest_symmetry  # noqa: F401 - re-exported
from synth.meshfix.normalise import axes_matrix, check_degenerate, choose_units  # noqa: F401 - re-exported
from synth.meshfix.reconstruct import fragmentation, rebuild
from synth.meshfix.report import Deviation, MeshMetrics, RepairReport, TextureError
from synth.meshfix.support import SupportResult, remove_fragments, remove_support
from synth.meshfix.texture import bake_positions, parametrize, texture_error  # noqa: F401 - re-exported
from synth.meshfix.topology import (
    Timer, add_records, finish_topology, is_clean, mesh_metrics, problems, recentred,
)
from synth.meshfix.worker import MeshState

NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")
#: Exit status of ``synth repair`` when the outputs were written but an acceptance
#: criterion failed (2 is a user error with nothing written).
EXIT_BELOW_ACCEPTANCE = 3
#: Acceptance limits (relative to the object's bounding-box diagonal, dB).
MEAN_DEVIATION_MAX, P95_DEVIATION_MAX, PSNR_MIN = 0.002, 0.01, 28.0
#: the output never has more than this many times the object's faces (a finer mesh of
#: the same shape adds no detail); a larger --target-faces is lowered, with a warning
GROWTH_MAX = 10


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
    #: an open surface (single-view range scan): "refuse" (one line, seconds) or
    #: "shell" (a thin closed shell around it: alpha wrap without projection)
    open_scan: str = "refuse"
    #: a missing/unreadable texture is an error (else: untextured model and a warning)
    require_texture: bool = False
    #: called with a short text at the start of each stage
    progress: Callable[[str], None] | None = None


@dataclass
class RepairResult:
    out_dir: Path
    name: str
    report: RepairReport
    timings: dict[str, float] = field(default_factory=dict)

    @property
    def passed(self) -> bool:
        return all(self.report.acceptance.values())


def _deviation(d: np.ndarray, diag: float) -> Deviation:
    return Deviation(float(d.mean()), float(np.percentile(d, 95)), float(d.max()), int(len(d)),
                     float(d.mean() / diag), float(np.percentile(d, 95) / diag), float(d.max() / diag))


# ------------------------------------------------------------------ main entry


def repair(input_path: Path, out_dir: Path, name: str | None = None,
           options: RepairOptions | None = None) -> RepairResult:
    """Run the whole repair; write into a temp dir beside ``out_dir`` and rename at the end.

    The outputs are written whether or not the result meets its acceptance
    (``RepairResult.passed``); user errors raise :class:`SynthError` and leave nothing."""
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
    r = _Repair(input_path, out, work, name, opts)
    mesh, kind = r.load()
    mesh, t_norm = r.normalise(mesh, kind)
    texture_png = r.stage_texture(mesh)
    with ChildRunner() as runner:
        r.runner = runner
        obj, support = r.isolate_object(mesh)
        r.check_open_surface(obj, support)
        input_metrics = r.measure_input(mesh)
        state = r.rebuild(obj, support)
        if state is None:  # not fragmented: stitch what is there
            state = r.clean_and_decimate(obj, texture_png)
            state = r.cap_support_hole(state, support)
            state = r.close_holes(state)
            state = r.finish_topology(state)
        verts, faces, uv, uv_faces = r.retexture(state, obj, texture_png)
        t_centre, result = r.recentre(verts, faces, uv, uv_faces)
        output_metrics = r.write(result)
        measures = r.measure(mesh.transformed(t_centre), obj.transformed(t_centre), result, output_metrics,
                             t_centre)
        input_metrics.bbox_min = (np.array(input_metrics.bbox_min) + t_centre[:3, 3]).tolist()
        input_metrics.bbox_max = (np.array(input_metrics.bbox_max) + t_centre[:3, 3]).tolist()
        r.render(mesh.transformed(t_centre), result)
    return r.report(input_metrics, output_metrics, measures, t_centre @ t_norm, obj.transformed(t_centre))


@dataclass
class _Measures:
    dev_io: Deviation
    dev_oi: Deviation
    dev_o_obj: Deviation
    unsupported: float
    texture: TextureError


class _Repair:
    """The steps of one repair and what they hand each other (besides their results):
    options, timings, notes, warnings, the random stream and the PyMeshLab child."""

    def __init__(self, input_path: Path, out: Path, work: Path, name: str, opts: RepairOptions) -> None:
        self.input_path, self.out, self.work, self.name, self.opts = input_path, out, work, name, opts
        self.fname = input_path.name
        self.t_start = time.perf_counter()
        self.rng = np.random.default_rng(opts.seed)
        self.timer = Timer(opts.progress)
        self.notes: list[str] = []
        self.warnings: list[str] = []
        self.runner: ChildRunner  # set once the child is up
        self.units: dict[str, Any] = {}
        self.support_info: dict[str, Any] = {}
        self.frag_info: dict[str, Any] = {}
        self.cap_info: dict[str, Any] = {"loops_capped": 0}
        self.footprints: list = []  # capped footprints (support plane inside the loop)
        self.open_info: dict[str, Any] = {}
        self.new_area = 0.0
        self.method = "clean + decimate + close holes"
        self.target = opts.target_faces  # lowered for a much smaller input (see isolate_object)
        self.rebuild_info: dict[str, Any] = {}

    # -- input
    def load(self) -> tuple[ScanMesh, str]:
        self.timer.stage(f"load {self.fname}")
        raw, kind = self.timer.run("load", load_scan, self.input_path, self.opts.max_faces,
                                   self.opts.require_texture)
        self.notes.extend(raw.notes)
        if raw.texture_problem:
            self.warnings.append(f"{raw.texture_problem}; repaired the geometry untextured (flat grey"
                                 f"{', vertex colours kept' if raw.vertex_colors is not None else ''}); "
                                 "pass --require-texture to refuse instead")
        t0 = time.perf_counter()
        mesh, merged = weld(raw)
        self.timer.add("weld_uv_seams", time.perf_counter() - t0,
                       {"vertices_merged": merged, "vertices_before": raw.n_vertices})
        return mesh, kind

    def normalise(self, mesh: ScanMesh, kind: str) -> tuple[ScanMesh, np.ndarray]:
        """Units to metres, axes to Z-up. Returns the mesh and the 4x4 applied."""
        t0 = time.perf_counter()
        diag_file = mesh.diagonal()
        if diag_file <= 0:
            raise SynthError(f"{self.fname}: vertices: all vertices coincide (zero size)")
        scale, unit_note = choose_units(diag_file, kind, self.opts.units, self.fname)
        t_norm = axes_matrix(kind)
        t_norm[:3, :3] *= scale
        self.units = {"input_units": unit_note, "scale_to_metres": scale,
                      "axes": "Y-up glTF rotated to Z-up" if kind == "gltf" else "Z-up (as stored)",
                      "input_diagonal_file_units": diag_file}
        self.timer.add("units_axes", time.perf_counter() - t0, self.units)
        check_degenerate(mesh, self.fname)
        return mesh.transformed(t_norm), t_norm

    def stage_texture(self, mesh: ScanMesh) -> str | None:
        if mesh.texture is None:
            return None
        path = str(self.work / "source_texture.png")
        Image.fromarray(mesh.texture).save(path, compress_level=1)
        return path

    def isolate_object(self, mesh: ScanMesh) -> tuple[ScanMesh, SupportResult | None]:
        """Remove the support surface (unless kept) and floating fragments."""
        support: SupportResult | None = None
        self.support_info = {"found": False, "skipped": self.opts.keep_support}
        obj = mesh
        if not self.opts.keep_support:
            self.timer.stage("find and remove the support surface")
            t0 = time.perf_counter()
            obj, support = remove_support(mesh, self.rng)
            self.support_info = dict(support.__dict__)
            self.timer.add("remove_support", time.perf_counter() - t0, self.support_info)
        obj, self.frag_info = self.timer.run("remove_fragments", remove_fragments, obj)
        if obj.n_faces == 0:
            raise SynthError(f"{self.fname}: faces: nothing left after removing the support surface")
        if self.target > GROWTH_MAX * obj.n_faces:
            self.target = max(100, GROWTH_MAX // 2 * obj.n_faces)
            self.warnings.append(
                f"--target-faces {self.opts.target_faces:,} is more than {GROWTH_MAX}x the object's "
                f"{obj.n_faces:,} faces; aiming at {self.target:,} instead (more faces would add no detail)")
        return obj, support if support is not None and support.found else None

    def check_open_surface(self, obj: ScanMesh, support: SupportResult | None) -> None:
        """An open surface (one side of an object) is refused in one line, or closed
        into a thin shell with ``--open-scan shell``."""
        t0 = time.perf_counter()
        is_open, self.open_info = open_surface(obj.faces, obj.vertices, obj.diagonal())
        self.open_info["open"] = is_open
        self.timer.add("check_open_surface", time.perf_counter() - t0, self.open_info)
        if is_open and self.opts.open_scan != "shell":
            raise SynthError(
                f"{self.fname}: surface: an open scan, not a solid with holes (boundary of "
                f"{self.open_info['longest_boundary_edges']:,} edges, "
                f"{self.open_info['longest_boundary_rel_diag']:.1f}x the diagonal, not flat; "
                f"{self.open_info['vector_area_ratio'] * 100:.0f} % of the area faces one way): closing it "
                "would invent its unseen side; pass --open-scan shell for a thin closed shell around it")

    @property
    def shell(self) -> bool:
        return bool(self.open_info.get("open")) and self.opts.open_scan == "shell"

    def measure_input(self, mesh: ScanMesh) -> MeshMetrics:
        self.timer.stage("measure the input")
        t0 = time.perf_counter()
        metrics = mesh_metrics(self.runner, mesh)
        self.timer.add("measure_input", time.perf_counter() - t0)
        return metrics

    # -- topology
    def rebuild(self, obj: ScanMesh, support: SupportResult | None) -> MeshState | None:
        """A fragmented scan (hundreds of charts with gaps and overlaps) is rebuilt from its
        oriented points (:mod:`synth.meshfix.reconstruct`); None: stitch it instead."""
        fragmented, info = fragmentation(obj)
        self.timer.add("check_fragmentation", 0.0, {**info, "fragmented": fragmented})
        if not fragmented or self.shell or self.opts.close_method == "wrap":
            return None
        self.timer.stage(f"fragmented scan ({info['components']:,} components): rebuild from oriented points")
        built = rebuild(self.runner, self.timer, obj, support, self.target, self.rng, MEAN_DEVIATION_MAX)
        if built is None:
            self.notes.append("fragmented scan: no reconstruction could be built; stitched instead")
            return None
        self.method, self.rebuild_info = built.method, built.info
        if built.footprint is not None:
            self.footprints = [built.footprint.as_tuple()]
            self.cap_info = {"loops_capped": 0, "footprint_area": float(built.footprint.polygon.area),
                             "cap_points": int(len(built.footprint.points)),
                             "how": "oriented points on the support plane inside the footprint, "
                                    "part of the reconstruction"}
        return built.state

    def clean_and_decimate(self, obj: ScanMesh, texture_png: str | None) -> MeshState:
        """Clean, then decimate (keeping UVs where there is a texture) before any hole is
        filled (filled holes have no UVs); UVs are dropped after."""
        self.timer.stage(f"clean and decimate ({obj.n_faces:,} faces -> {self.target:,})")
        state = MeshState(obj.vertices, obj.faces, None if obj.wedge_uv is None else obj.wedge_uv.reshape(-1, 2))
        steps: list[tuple[str, dict[str, Any]]] = [
            ("clean_duplicates", {}), ("remove_needles", {}), ("remove_flaps", {}),
            ("repair_non_manifold", {}), ("remove_flaps", {}),
            ("remove_self_intersections", {}), ("keep_large_components", {"min_fraction": 0.1}),
            ("orient", {}),
        ]
        target = self.target
        fallbacks: dict[str, tuple[str, dict[str, Any]]] = {}
        accept = max(2, target // 1000)  # a few self-intersections are left to the repair loop
        if obj.n_faces > target:
            if state.wedge_uv is not None and texture_png is not None:
                steps.append(("decimate_texture", {"target": target, "texture_png": texture_png,
                                                   "workdir": str(self.work), "accept": accept}))
                fallbacks["decimate_texture"] = ("decimate", {"target": target, "accept": accept})
            else:
                steps.append(("decimate", {"target": target, "accept": accept}))
        steps.append(("drop_uv", {}))
        state, records = self.runner.run_steps(state, steps, fallbacks)
        add_records(self.timer, records)
        return state

    def cap_support_hole(self, state: MeshState, support: SupportResult | None) -> MeshState:
        """Flat constrained triangulation of the large planar loops (the underside the
        support left open), lifted onto the loop's own vertices."""
        if self.shell:
            return state
        self.timer.stage("cap the underside in the support plane")
        t0 = time.perf_counter()
        diag = float(np.linalg.norm(np.ptp(state.vertices, axis=0)))
        point = normal = None
        if support is not None:
            normal = np.asarray(support.normal)
            point = normal * support.offset
        cap = planar_caps(state.vertices, state.faces, diag, point, normal)
        self.cap_info = {"loops_capped": cap.loops_capped, "loop_edges": cap.loop_edges,
                         "new_faces": int(len(cap.faces)), "new_area": cap.area, "skipped": cap.skipped}
        self.footprints = cap.footprints
        self.timer.add("cap_support_plane", time.perf_counter() - t0, self.cap_info)
        if not len(cap.faces):
            return state
        self.new_area += cap.area
        self.method = "clean + decimate + planar cap + close holes"
        return MeshState(state.vertices, np.vstack([state.faces, cap.faces]))

    def close_holes(self, state: MeshState) -> MeshState:
        if self.shell:
            return state
        self.timer.stage("close the remaining holes")
        state, records = self.runner.run_steps(state, [("close_holes", {})])
        add_records(self.timer, records)
        self.new_area += sum(r.info.get("new_area", 0.0) for r in records if r.ok)
        return state

    def finish_topology(self, state: MeshState) -> MeshState:
        state, self.method, extra = finish_topology(
            self.runner, self.timer, state, self.target, self.method,
            force_wrap=self.opts.close_method == "wrap" or self.shell, shell=self.shell)
        self.new_area += extra
        return state

    # -- texture, frame, outputs
    def retexture(self, state: MeshState, obj: ScanMesh, texture_png: str | None
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Outward winding, new xatlas charts, the original colour baked onto them."""
        faces = state.faces
        if signed_volume(state.vertices, faces) < 0:
            faces = faces[:, ::-1].copy()
        verts = state.vertices
        self.timer.stage("parametrize (xatlas) and bake the texture")
        t0 = time.perf_counter()
        pos_faces, uv, uv_faces = parametrize(verts, faces, self.opts.texture_size)
        self.timer.add("parametrize_xatlas", time.perf_counter() - t0, {"uv_vertices": int(len(uv))})
        faces = pos_faces
        t0 = time.perf_counter()
        bake_verts, snap_info = bake_positions(verts, faces, obj, self.rng)
        uv_vertices = np.zeros((len(uv), 3))
        uv_vertices[uv_faces] = bake_verts[faces]
        self.tex_path = self.out / f"{self.name}.png"
        source = MeshState(obj.vertices, obj.faces, None if obj.wedge_uv is None else obj.wedge_uv.reshape(-1, 2))
        try:
            bake_info = self.runner.call(worker.bake_texture, source, texture_png, obj.vertex_colors,
                                         uv_vertices, uv_faces, uv, self.opts.texture_size,
                                         str(self.tex_path), str(self.work))
        except ChildError as exc:
            raise SynthError(f"{self.fname}: texture: re-baking failed ({exc})") from None
        self.timer.add("bake_texture", time.perf_counter() - t0, {**bake_info, **snap_info})
        return verts, faces, uv, uv_faces

    def recentre(self, verts: np.ndarray, faces: np.ndarray, uv: np.ndarray, uv_faces: np.ndarray
                 ) -> tuple[np.ndarray, ScanMesh]:
        """Bounding-box centre to the origin. Returns the 4x4 applied and the result."""
        used = verts[np.unique(faces)]
        centre = (used.min(0) + used.max(0)) / 2
        t_centre = np.eye(4)
        t_centre[:3, 3] = -centre
        texture = np.asarray(Image.open(self.tex_path).convert("RGB"))
        self._uv = (uv, uv_faces)
        return t_centre, ScanMesh(recentred(verts, faces), faces, uv[uv_faces], texture)

    def write(self, result: ScanMesh) -> MeshMetrics:
        self.timer.stage("write the model")
        t0 = time.perf_counter()
        uv, uv_faces = self._uv
        write_obj(self.out / f"{self.name}.obj", result.vertices, result.faces, uv, uv_faces, self.tex_path.name)
        pts, _, _ = sample_surface(result.vertices, result.faces, self.opts.points, self.rng)
        np.savetxt(self.out / "points.xyz", pts, fmt="%.6f")
        metrics = mesh_metrics(self.runner, result)
        info = model_info(result, metrics, self.rng)
        info["name"] = self.name
        (self.out / "model_info.json").write_text(json.dumps(info, indent=2) + "\n")
        self.timer.add("write", time.perf_counter() - t0)
        return metrics

    def measure(self, scan: ScanMesh, obj: ScanMesh, result: ScanMesh, metrics: MeshMetrics,
                t_centre: np.ndarray) -> _Measures:
        """Deviation both ways and the texture error, in the output frame.

        input -> output: from the object (scan without support and fragments);
        output -> input: to the scan as seen (support included) and to the support
        plane inside each footprint that was capped (the table surface the object
        stood on: a cap adds surface only there); output -> object alone is reported
        beside it."""
        self.timer.stage("measure deviation and texture error")
        t0 = time.perf_counter()
        diag = obj.diagonal()
        n = self.opts.deviation_samples
        p_in, _, _ = sample_surface(obj.vertices, obj.faces, n, self.rng)
        p_out, f_out, b_out = sample_surface(result.vertices, result.faces, n, self.rng)
        d_in_out = self.runner.call(worker.point_distances, p_in, MeshState(result.vertices, result.faces))
        d_out_obj = self.runner.call(worker.point_distances, p_out, MeshState(obj.vertices, obj.faces))
        d_out_scan = d_out_obj
        if scan.n_faces != obj.n_faces:
            d_out_scan = self.runner.call(worker.point_distances, p_out, MeshState(scan.vertices, scan.faces))
        if self.footprints:
            shifted = [(c + t_centre[:3, 3], b, n, poly) for c, b, n, poly in self.footprints]
            d_out_scan = np.minimum(d_out_scan, footprint_distance(p_out, shifted))
        unsupported = float((d_out_obj > 0.005 * diag).mean() * metrics.area)
        tex = texture_error(obj, result, p_out, f_out, b_out, 0.005 * diag)
        self.timer.add("measure_output", time.perf_counter() - t0)
        return _Measures(_deviation(d_in_out, diag), _deviation(d_out_scan, diag), _deviation(d_out_obj, diag),
                         unsupported, tex)

    def render(self, scan: ScanMesh, result: ScanMesh) -> None:
        if not self.opts.render:
            return
        from synth.meshfix.render import before_after

        self.timer.stage("render before/after")
        t0 = time.perf_counter()
        before_after(scan, result, self.out / "before_after.png", self.rng)
        self.timer.add("render_before_after", time.perf_counter() - t0)

    def report(self, input_metrics: MeshMetrics, output: MeshMetrics, m: _Measures,
               input_to_output: np.ndarray, obj: ScanMesh) -> RepairReport:
        acceptance, failed = _acceptance(output, m, self.target)
        # the method names what was written: its problems are those of the output measured
        method = self.method if is_clean(output) else f"{self.method} (not clean: {problems(output)})"
        lo, hi = obj.bbox()
        rep = RepairReport(
            input_file=str(self.input_path), output_name=self.name,
            settings={"target_faces": self.opts.target_faces, "target_faces_used": self.target,
                      "texture_size": self.opts.texture_size,
                      "points": self.opts.points, "keep_support": self.opts.keep_support,
                      "units": self.opts.units, "seed": self.opts.seed, "open_scan": self.opts.open_scan,
                      "require_texture": self.opts.require_texture},
            units=self.units, input_to_output=input_to_output.tolist(),
            input=input_metrics, output=output,
            deviation_input_to_output=m.dev_io, deviation_output_to_input=m.dev_oi,
            deviation_reference=(
                "input->output: samples of the input without the removed support and fragments; "
                "output->input: distances to the input as scanned (support included) or to the support "
                "plane inside a capped footprint (where the object stood on the table), whichever is "
                "nearer; deviation_output_to_object: to the object alone; all mapped by input_to_output; "
                "relative values divide by the object's bounding-box diagonal"),
            reference_bbox={"min": lo.tolist(), "max": hi.tolist()},
            texture=m.texture, new_surface_area=float(self.new_area), unsupported_surface_area=m.unsupported,
            support_removed=self.support_info, fragments_removed=self.frag_info, repair_method=method,
            acceptance=acceptance, steps=self.timer.steps,
            total_seconds=round(time.perf_counter() - self.t_start, 3), notes=self.notes,
            acceptance_failed=failed, warnings=self.warnings, deviation_output_to_object=m.dev_o_obj,
            support_cap=self.cap_info, open_surface=self.open_info, reconstruction=self.rebuild_info)
        (self.out / "report.json").write_text(json.dumps(rep.to_json(), indent=2) + "\n")
        return rep


def _acceptance(o: MeshMetrics, m: _Measures, target: int) -> tuple[dict[str, bool], list[str]]:
    """Each criterion's verdict, and for the failed ones a short text with the figures."""
    psnr = m.texture.psnr_db
    checks = {
        "closed_two_manifold": (is_clean(o), f"not a closed two-manifold single-component mesh ({problems(o)})"),
        "volume_positive": (bool((o.volume or 0) > 0), f"volume {o.volume}"),
        "mean_input_to_output_le_0.2pct_diag": (
            m.dev_io.mean_rel_diag <= MEAN_DEVIATION_MAX,
            f"mean deviation {m.dev_io.mean_rel_diag * 100:.3f} % of the diagonal > {MEAN_DEVIATION_MAX * 100:g} %"),
        "p95_output_to_input_le_1pct_diag": (
            m.dev_oi.p95_rel_diag <= P95_DEVIATION_MAX,
            f"p95 output->input {m.dev_oi.p95_rel_diag * 100:.3f} % of the diagonal > {P95_DEVIATION_MAX * 100:g} %"),
        "face_count_within_5pct": (abs(o.faces - target) <= 0.05 * target,
                                   f"{o.faces:,} faces, target {target:,} +-5 %"),
        "texture_psnr_ge_28db": (psnr is None or psnr >= PSNR_MIN, f"texture PSNR {psnr or 0:.1f} dB < {PSNR_MIN:g} dB"),
    }
    return {k: bool(ok) for k, (ok, _) in checks.items()}, [text for ok, text in checks.values() if not ok]
