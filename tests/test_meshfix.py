"""Tests of `synth repair` / `synth add-object` (synth.meshfix) on real and generated scans.

Every repair runs through the real command line (`python -m synth.cli`) in a fresh
process; assertions are on measured numbers: the written OBJ is re-read and checked
independently of the report (manifoldness, winding, components, UVs, volume), distances
and texture PSNR come from the report and are cross-checked where cheap.
"""

from __future__ import annotations

import json
import os
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from synth.meshfix.io import load_obj
from synth.meshfix.mesh import (
    ScanMesh, connected_components, edge_stats, sample_surface, signed_volume, weld,
)
from synth.meshfix.synthetic import Defects, box_mesh, can_mesh, make_box_scan, make_can_scan

pytestmark = pytest.mark.slow      # mesh repair of real and generated scans in child processes: not in the everyday `-m "not slow"` set

ROOT = Path(__file__).resolve().parents[1]
PY = str(ROOT / ".venv" / "bin" / "python") if (ROOT / ".venv" / "bin" / "python").exists() else sys.executable


def sample_meshes() -> Path:
    """PyMeshLab's bundled real scans, found without importing pymeshlab here."""
    out = subprocess.run([PY, "-c", "import pymeshlab, os; print(os.path.dirname(pymeshlab.__file__))"],
                         capture_output=True, text=True, check=True)
    return Path(out.stdout.strip()) / "tests" / "sample_meshes"


def synth_cli(*args: str | Path) -> subprocess.CompletedProcess:
    return subprocess.run([PY, "-m", "synth.cli", *map(str, args)], cwd=ROOT, capture_output=True,
                          text=True, timeout=300)


def repair(src: Path, out: Path, *extra: str) -> dict:
    proc = synth_cli("repair", src, "--out", out, *extra)
    assert proc.returncode == 0, proc.stderr
    return json.loads((out / "report.json").read_text())


def check_output_mesh(out: Path, name: str) -> ScanMesh:
    """Re-read the written OBJ and check the closed-manifold contract independently."""
    for f in (f"{name}.obj", f"{name}.mtl", f"{name}.png", "points.xyz", "model_info.json",
              "report.json", "before_after.png"):
        assert (out / f).is_file(), f
    mesh = load_obj(out / f"{name}.obj")
    assert mesh.texture is not None and mesh.wedge_uv is not None  # every face has UVs
    assert mesh.wedge_uv.shape == (mesh.n_faces, 3, 2)
    assert np.isfinite(mesh.wedge_uv).all() and mesh.wedge_uv.min() >= 0 and mesh.wedge_uv.max() <= 1
    welded, _ = weld(mesh)
    es = edge_stats(welded.faces)
    assert es["boundary_edges"] == 0 and es["non_manifold_edges"] == 0
    assert es["consistently_oriented"]
    n_comp, _ = connected_components(welded.faces, welded.n_vertices)
    assert n_comp == 1
    assert signed_volume(welded.vertices, welded.faces) > 0
    return welded


def check_report_topology(rep: dict) -> None:
    o = rep["output"]
    assert o["watertight"] and o["two_manifold"] and o["consistently_oriented"]
    assert o["components"] == 1 and o["boundary_edges"] == 0 and o["holes"] == 0
    assert o["non_manifold_edges"] == 0 and o["non_manifold_vertices"] == 0
    assert o["self_intersecting_faces"] == 0
    assert o["volume"] > 0
    assert all(rep["acceptance"].values()), rep["acceptance"]


def exact_distances(points: np.ndarray, mesh: ScanMesh) -> np.ndarray:
    """Exact point-to-surface distances (trimesh + rtree), independent of synth's code."""
    import trimesh

    tm = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False)
    _, d, _ = trimesh.proximity.closest_point(tm, points)
    return d


def bbox_rel_error(rep: dict) -> np.ndarray:
    """Per-axis bbox error of output vs input (mapped by input_to_output), / input diagonal."""
    i, o = rep["input"], rep["output"]
    diag = i["diagonal"]
    lo = np.abs(np.subtract(o["bbox_min"], i["bbox_min"]))
    hi = np.abs(np.subtract(o["bbox_max"], i["bbox_max"]))
    return np.maximum(lo, hi) / diag


# --------------------------------------------------------------- generated scans


def repaired_scan(tmp_path_factory, name, make, seed, faces, points, **kw):
    """A generated scan (``make``) in a fresh folder, repaired into its ``out`` folder: scan, out, report."""
    folder = tmp_path_factory.mktemp(name)
    scan = make(folder, np.random.default_rng(seed), **kw)
    out = folder / "out"
    return scan, out, repair(scan.path, out, "--target-faces", str(faces), "--texture-size", "512", "--points", str(points))


@pytest.fixture(scope="module")
def can_scan(tmp_path_factory):
    """Polycam-like can: mm, absolute texture paths, table, fragments, all defects."""
    return repaired_scan(tmp_path_factory, "can", make_can_scan, 7, 4000, 5000, units="mm")


def test_can_scan_is_closed_manifold_and_textured(can_scan):
    scan, out, rep = can_scan
    # the input really had every defect
    i = rep["input"]
    assert i["components"] > 1 and i["boundary_edges"] > 100
    assert i["non_manifold_edges"] > 0 and i["non_manifold_vertices"] > 0
    assert i["self_intersecting_faces"] > 0 and not i["consistently_oriented"]
    steps = {s["name"]: s for s in rep["steps"]}
    assert steps["weld_uv_seams"]["info"]["vertices_merged"] > 100
    assert steps["clean_duplicates"]["info"]["faces_removed"] >= 25
    check_report_topology(rep)
    welded = check_output_mesh(out, "can")
    assert abs(welded.n_faces - 4000) <= 0.05 * 4000
    assert rep["texture"]["psnr_db"] >= 28
    assert rep["deviation_input_to_output"]["mean_rel_diag"] <= 0.002
    assert rep["new_surface_area"] > 0.8 * np.pi * 0.04**2  # the big hole underneath was capped


def test_can_scan_units_support_and_frame(can_scan):
    scan, out, rep = can_scan
    assert rep["units"]["scale_to_metres"] == 0.001 and "mm" in rep["units"]["input_units"]
    assert rep["support_removed"]["found"]
    assert abs(abs(rep["support_removed"]["normal"][2]) - 1) < 1e-3
    assert rep["fragments_removed"]["removed_components"] == 3
    # object, not table: true can is 80 x 80 x 120 mm
    ext = np.array(rep["output"]["extents"])
    np.testing.assert_allclose(ext, [0.08, 0.08, 0.12], rtol=0.005)
    # input_to_output: mm -> m, recentred at the bbox centre (can spans z 0..120 mm)
    t = np.array(rep["input_to_output"])
    np.testing.assert_allclose(t[:3, :3], 0.001 * np.eye(3), atol=1e-12)
    np.testing.assert_allclose(t[:3, 3], [0, 0, -0.06], atol=5e-4)
    info = json.loads((out / "model_info.json").read_text())
    assert info["suggested_symmetry"] == "cylinder"
    assert info["symmetries_continuous"][0]["axis"] == [0.0, 0.0, 1.0]
    assert info["faces"] == rep["output"]["faces"]
    assert abs(info["diameter"] - np.hypot(0.08, 0.12)) < 0.002
    np.testing.assert_allclose(info["centre"], 0, atol=1e-9)


def test_can_points_lie_on_output_surface(can_scan):
    _, out, rep = can_scan
    pts = np.loadtxt(out / "points.xyz")
    assert pts.shape == (5000, 3)
    mesh = load_obj(out / "can.obj")
    d = exact_distances(pts, mesh)
    assert d.max() < 1e-5  # points.xyz is written with 1 um precision
    # and the output lies on the true can (r = 40 mm, z in [-60, 60] mm after recentring)
    r = np.hypot(pts[:, 0], pts[:, 1])
    on_side = np.abs(pts[:, 2]) < 0.055
    assert np.abs(r[on_side] - 0.04).mean() < 2e-4


def test_can_deviation_cross_check(can_scan, tmp_path):
    """Independent check of the reported input->output mean distance."""
    scan, out, rep = can_scan
    result = load_obj(out / "can.obj")
    v, _, f, info = can_mesh(support=False, bottom=True)
    truth, _ = weld(ScanMesh(v - [0, 0, 0.06], f))
    pts, _, _ = sample_surface(truth.vertices, truth.faces, 20000, np.random.default_rng(0))
    d = exact_distances(pts, result)
    diag = np.linalg.norm([0.08, 0.08, 0.12])
    assert d.mean() <= 0.002 * diag
    assert np.percentile(d, 95) <= 0.01 * diag


@pytest.fixture(scope="module")
def box_glb(tmp_path_factory):
    """Y-up GLB box, closed but for small holes; seams, duplicates, fins, bow-ties, fragments."""
    return repaired_scan(tmp_path_factory, "box", make_box_scan, 3, 3000, 2000, fmt="glb")


def test_box_glb_y_up_to_z_up(box_glb):
    scan, out, rep = box_glb
    check_report_topology(rep)
    welded = check_output_mesh(out, "box")
    assert abs(welded.n_faces - 3000) <= 150
    assert "Y-up" in rep["units"]["axes"]
    np.testing.assert_allclose(rep["output"]["extents"], [0.10, 0.07, 0.05], rtol=0.005)
    t = np.array(rep["input_to_output"])
    np.testing.assert_allclose(t[:3, :3], [[1, 0, 0], [0, 0, -1], [0, 1, 0]], atol=1e-12)
    assert not rep["support_removed"]["found"]  # a box bottom is not a table
    # the input's bbox includes fragments and fins; the object's true bbox is kept:
    lo = np.array(rep["output"]["bbox_min"]) - t[:3, :3] @ [0, 0, 0] - t[:3, 3]
    np.testing.assert_allclose(lo, [-0.05, -0.035, 0.0], atol=0.005 * np.linalg.norm([0.1, 0.07, 0.05]))
    # closed but for small holes: no invented surface
    assert rep["deviation_output_to_input"]["p95_rel_diag"] <= 0.01
    assert rep["deviation_input_to_output"]["mean_rel_diag"] <= 0.002
    assert rep["texture"]["psnr_db"] >= 28
    assert rep["new_surface_area"] < 0.01 * rep["output"]["area"]
    info = json.loads((out / "model_info.json").read_text())
    assert info["suggested_symmetry"] == "box" and len(info["symmetries_discrete"]) == 3


def test_forced_alpha_wrap_fallback(box_glb, tmp_path):
    """The fallback path on its own: alpha wrap, decimate, re-bake; same contract."""
    scan, _, _ = box_glb
    rep = repair(scan.path, tmp_path / "w", "--target-faces", "3000", "--texture-size", "512",
                 "--close-method", "wrap", "--name", "boxw")
    assert rep["repair_method"].startswith("alpha wrap")
    check_report_topology(rep)
    welded = check_output_mesh(tmp_path / "w", "boxw")
    assert abs(welded.n_faces - 3000) <= 150
    assert rep["deviation_input_to_output"]["mean_rel_diag"] <= 0.002
    assert rep["deviation_output_to_input"]["p95_rel_diag"] <= 0.01
    assert rep["texture"]["psnr_db"] >= 28
    np.testing.assert_allclose(rep["output"]["extents"], [0.10, 0.07, 0.05], atol=0.003)


def test_ply_vertex_colours_and_keep_support(tmp_path):
    """PLY with vertex colours, a can on a table kept with --keep-support (cm units)."""
    import trimesh

    v, uv, f, _ = can_mesh(n_theta=64, n_z=24, n_r=6, support=False, bottom=False)
    mesh, _ = weld(ScanMesh(v * 100.0, f))  # cm
    colors = np.clip(np.stack([128 + 100 * np.cos(np.arctan2(mesh.vertices[:, 1], mesh.vertices[:, 0])),
                               128 + 8 * mesh.vertices[:, 2] - 40, np.full(mesh.n_vertices, 90.0)], 1), 0, 255)
    tm = trimesh.Trimesh(mesh.vertices, mesh.faces, vertex_colors=colors.astype(np.uint8), process=False)
    src = tmp_path / "colored_can.ply"
    tm.export(str(src))
    rep = repair(src, tmp_path / "out", "--target-faces", "2000", "--texture-size", "256", "--keep-support")
    check_report_topology(rep)
    check_output_mesh(tmp_path / "out", "colored_can")
    assert rep["units"]["scale_to_metres"] == 0.01
    assert rep["support_removed"] == {"found": False, "skipped": True}
    assert rep["texture"]["psnr_db"] >= 28
    assert (bbox_rel_error(rep) <= 0.005).all()


# ------------------------------------------------------------------ real scans


def test_bunny10k_textured_real_scan(tmp_path):
    """PyMeshLab's textured bunny (10k faces, 5 holes, cm): default texture size."""
    src = sample_meshes() / "bunny10k_textured.obj"
    # 25 file units: 25 cm in cm or 2.5 cm in mm - ambiguous, so the units are given
    rep = repair(src, tmp_path / "bunny", "--target-faces", "8000", "--name", "bunny", "--units", "cm")
    check_report_topology(rep)
    welded = check_output_mesh(tmp_path / "bunny", "bunny")
    assert abs(welded.n_faces - 8000) <= 400
    assert rep["input"]["holes"] == 5 and rep["input"]["boundary_edges"] == 109
    assert rep["units"]["scale_to_metres"] == 0.01
    assert (bbox_rel_error(rep) <= 0.005).all()
    assert rep["deviation_input_to_output"]["mean_rel_diag"] <= 0.002
    assert rep["deviation_output_to_input"]["p95_rel_diag"] <= 0.01
    assert rep["texture"]["psnr_db"] >= 28
    assert 0 < rep["new_surface_area"] < 0.05 * rep["output"]["area"]
    from PIL import Image

    assert Image.open(tmp_path / "bunny" / "bunny.png").size == (2048, 2048)
    names = [s["name"] for s in rep["steps"]]
    assert names.index("decimate_texture") < names.index("close_holes") < names.index("parametrize_xatlas")


def test_face000_open_range_scan_refused_in_seconds(tmp_path):
    """A real single-view range scan is an open surface: one line naming the option,
    exit 2, nothing written, in seconds (not a long repair ending in a failure)."""
    import time

    src = sample_meshes() / "rangemaps" / "face000.ply"
    t0 = time.perf_counter()
    proc = synth_cli("repair", src, "--out", tmp_path / "face", "--units", "mm")
    seconds = time.perf_counter() - t0
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in proc.stderr, proc.stderr
    assert "face000.ply: surface: an open scan" in lines[0] and "--open-scan shell" in lines[0]
    assert not (tmp_path / "face").exists()
    assert seconds < 60, seconds  # load + weld + support search only (a few s on a quiet machine)


def test_face000_range_scan_as_thin_shell(tmp_path):
    """A real range scan: 166k faces, 22 components, non-manifold vertices, open surface;
    --open-scan shell closes it into a thin shell that meets the acceptance."""
    src = sample_meshes() / "rangemaps" / "face000.ply"
    rep = repair(src, tmp_path / "face", "--target-faces", "10000", "--texture-size", "256",
                 "--units", "mm", "--open-scan", "shell")
    assert rep["input"]["faces"] == 166259 and rep["input"]["non_manifold_vertices"] > 0
    assert rep["open_surface"]["open"] and rep["repair_method"].startswith("thin closed shell")
    check_report_topology(rep)
    welded = check_output_mesh(tmp_path / "face", "face000")
    assert abs(welded.n_faces - 10000) <= 500
    assert rep["deviation_input_to_output"]["mean_rel_diag"] <= 0.002
    assert rep["deviation_output_to_input"]["p95_rel_diag"] <= 0.01
    assert rep["texture"]["psnr_db"] is None  # no colour in the input: constant texture


# ------------------------------------------------------------------ bad input


def _ply_header_claiming(path: Path, faces: int) -> None:
    header = (f"ply\nformat binary_little_endian 1.0\nelement vertex 3\nproperty float x\n"
              f"property float y\nproperty float z\nelement face {faces}\n"
              "property list uchar int vertex_indices\nend_header\n").encode()
    body = struct.pack("<9f", 0, 0, 0, 1, 0, 0, 0, 1, 0) + struct.pack("<B3i", 3, 0, 1, 2)
    path.write_bytes(header + body)


# case -> (file written, its content, what the one error line says); the error names that file
_BAD_FILES = {
    "empty": ("empty.obj", "", "empty file"),
    "not_a_mesh": ("notmesh.obj", "hello, this is not a mesh\n", "no 'v' lines"),
    "no_faces": ("nofaces.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\n", "no faces"),
    "single_triangle": ("one.obj", "v 0 0 0\nv 0.1 0 0\nv 0 0.1 0\nf 1 2 3\n", "faces: only 1 face with area"),
    "all_degenerate": ("flat.obj", "v 0 0 0\nv 0.05 0 0\nv 0.1 0 0\nv 0.15 0 0\nf 1 2 3\nf 2 3 4\n",
                       "faces: all 2 faces are degenerate"),
    "ambiguous_units": ("amb.obj", "v 0 0 0\nv 30 0 0\nv 0 30 0\nv 0 0 30\nf 1 3 2\nf 1 2 4\nf 1 4 3\nf 2 3 4\n",
                        "units: ambiguous"),
    "implausible_size": ("giant.obj", "v 0 0 0\nv 1e6 0 0\nv 0 1e6 0\nf 1 2 3\n", "implausible"),
    "unsupported": ("mesh.stl", "solid x\nendsolid x\n", "unsupported extension"),
    "bad_glb": ("garbage.glb", b"\x00\x01binary junk" * 10, "not a glTF"),
}


def _bad_inputs(tmp: Path) -> dict[str, tuple[Path, str]]:
    cases: dict[str, tuple[Path, str]] = {"missing": (tmp / "nope.obj", "no such file")}
    for case, (name, content, expect) in _BAD_FILES.items():
        path = tmp / name
        if isinstance(content, bytes):
            path.write_bytes(content)
        else:
            path.write_text(content)
        cases[case] = (path, expect)
    (tmp / "notex.mtl").write_text("newmtl m\nmap_Kd /Volumes/scan/missing_texture.jpg\n")
    (tmp / "notex.obj").write_text("mtllib notex.mtl\nv 0 0 0\nv 0.1 0 0\nv 0 0.1 0\nvt 0 0\nvt 1 0\nvt 0 1\n"
                                   "usemtl m\nf 1/1 2/2 3/3\n")
    cases["missing_texture"] = (tmp / "notex.mtl", "map_Kd: texture '/Volumes/scan/missing_texture.jpg' not found")
    _ply_header_claiming(tmp / "huge.ply", 5_000_000)
    cases["five_million_faces"] = (tmp / "huge.ply", "5,000,000 faces")
    return cases


@pytest.mark.parametrize("case", ["missing", "empty", "not_a_mesh", "no_faces", "missing_texture",
                                  "single_triangle", "all_degenerate", "ambiguous_units",
                                  "five_million_faces", "implausible_size", "unsupported", "bad_glb"])
def test_bad_input_one_line_exit_2_nothing_written(tmp_path, case):
    named, expect = _bad_inputs(tmp_path)[case]
    src = tmp_path / "notex.obj" if case == "missing_texture" else named  # the error names the MTL
    out = tmp_path / "result"
    before = set(os.listdir(tmp_path))
    extra = ["--require-texture"] if case == "missing_texture" else []
    proc = synth_cli("repair", src, "--out", out, *extra)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in proc.stderr, proc.stderr
    assert lines[0].startswith("synth: error: ")
    assert named.name in lines[0] and expect in lines[0], lines[0]
    assert not out.exists()
    assert set(os.listdir(tmp_path)) == before  # no temp dir left beside DIR


def test_five_million_face_file_refused_before_loading(tmp_path):
    """A real (numpy-written) 5M-face binary PLY is refused from its header, quickly."""
    import time

    n = 5_000_000
    path = tmp_path / "big.ply"
    header = (f"ply\nformat binary_little_endian 1.0\nelement vertex 3\nproperty float x\n"
              f"property float y\nproperty float z\nelement face {n}\n"
              "property list uchar int vertex_indices\nend_header\n").encode()
    faces = np.zeros(n, dtype=[("n", "u1"), ("i", "<i4", 3)])
    faces["n"] = 3
    faces["i"] = [0, 1, 2]
    with open(path, "wb") as fh:
        fh.write(header)
        fh.write(np.array([0, 0, 0, 0.1, 0, 0, 0, 0.1, 0], "<f4").tobytes())
        fh.write(faces.tobytes())
    t0 = time.perf_counter()
    proc = synth_cli("repair", path, "--out", tmp_path / "o")
    assert proc.returncode == 2 and "5,000,000 faces" in proc.stderr
    assert time.perf_counter() - t0 < 10


# --------------------------------------------------------------------- library


def test_add_object_and_register(tmp_path, box_glb):
    _, out, _ = box_glb
    lib = tmp_path / "library"
    proc = synth_cli("add-object", out, "--library", lib)
    assert proc.returncode == 0, proc.stderr
    assert (lib / "classes.txt").read_text().splitlines() == ["box"]
    obj_dir = lib / "objects" / "box"
    for f in ("box.obj", "box.mtl", "box.png", "points.xyz", "model_info.json"):
        assert (obj_dir / f).is_file()
    # duplicate refused, library unchanged
    proc = synth_cli("add-object", out, "--library", lib)
    assert proc.returncode == 2 and "already in the library" in proc.stderr
    assert (lib / "classes.txt").read_text().splitlines() == ["box"]
    # a second name: id 2, files renamed and the OBJ/MTL references follow
    proc = synth_cli("add-object", out, "--library", lib, "--name", "box_b")
    assert proc.returncode == 0 and "id 2" in proc.stdout
    assert (lib / "classes.txt").read_text().splitlines() == ["box", "box_b"]
    b = lib / "objects" / "box_b"
    assert "mtllib box_b.mtl" in (b / "box_b.obj").read_text()
    assert "map_Kd box_b.png" in (b / "box_b.mtl").read_text()
    assert json.loads((b / "model_info.json").read_text())["name"] == "box_b"
    mesh = load_obj(b / "box_b.obj")
    assert mesh.texture is not None and mesh.n_faces > 2000
    assert not [p for p in (lib / "objects").iterdir() if p.name.startswith(".tmp")]
    # the shared library format: the asset registry resolves both objects by name and id
    registry = pytest.importorskip("synth.assets.registry")
    loaded = registry.AssetLibrary.load(lib)
    asset = loaded.resolve("box_b", "test")
    assert asset.id == 2 and asset.mesh_path == b / "box_b.obj"
    assert abs(asset.diameter - np.linalg.norm([0.1, 0.07, 0.05])) < 0.002
    assert asset.points().shape == (2000, 3)


def test_repair_register_flag(tmp_path):
    rng = np.random.default_rng(11)
    scan = make_box_scan(tmp_path, rng, name="crate", fmt="obj",
                         defects=Defects(support=False, bottom_hole=False, small_holes=2, fragments=0,
                                         duplicate_faces=5, fins=0, bowties=0, needles=2, crossing_face=False))
    lib = tmp_path / "lib"
    lib.mkdir()
    (lib / "classes.txt").write_text("mug\n")
    (lib / "objects" / "mug").mkdir(parents=True)
    proc = synth_cli("repair", scan.path, "--out", tmp_path / "crate_out", "--target-faces", "2000",
                     "--texture-size", "256", "--register", lib)
    assert proc.returncode == 0, proc.stderr
    assert "id 2" in proc.stdout
    rep = json.loads((tmp_path / "crate_out" / "report.json").read_text())
    check_report_topology(rep)
    assert (bbox_rel_error(rep) <= 0.005).all()  # closed but for small holes: bbox kept
    assert rep["deviation_output_to_input"]["p95_rel_diag"] <= 0.01
    assert (lib / "classes.txt").read_text().splitlines() == ["mug", "crate"]
    assert (lib / "objects" / "crate" / "crate.obj").is_file()


# ---------------------------------------------------------------- unit-level


def test_weld_closes_uv_seams():
    v, uv, f, _ = box_mesh(n=8)
    raw = ScanMesh(v, f)
    assert edge_stats(f)["boundary_edges"] > 0
    welded, merged = weld(raw)
    assert merged > 0
    assert edge_stats(welded.faces)["boundary_edges"] == 0
    assert connected_components(welded.faces, welded.n_vertices)[0] == 1


def test_choose_units():
    from synth.errors import SynthError
    from synth.meshfix.repair import choose_units

    assert choose_units(0.3, "obj", "auto", "a.obj")[0] == 1.0
    assert choose_units(8.0, "obj", "auto", "a.obj")[0] == 0.01  # 8 cm in cm (8 mm is not plausible)
    assert choose_units(150.0, "obj", "auto", "a.obj")[0] == 0.001  # 15 cm in mm (1.5 m is unusual)
    assert choose_units(16.5, "obj", "auto", "a.obj")[0] == 0.01  # 16.5 cm in cm (16.5 mm is unusual)
    assert choose_units(25.0, "obj", "cm", "a.obj")[0] == 0.01
    # near the boundaries between guesses: a 2 cm object in mm, a 0.8 m object in cm,
    # 1.2 (m or cm): both readings are plausible sizes - ask, never silently scale by 10
    for diag, units in ((20.0, "--units cm or --units mm"), (80.0, "--units cm or --units mm"),
                        (1.2, "--units m or --units cm")):
        with pytest.raises(SynthError, match="units: ambiguous") as err:
            choose_units(diag, "obj", "auto", "a.obj")
        assert units in str(err.value) and "\n" not in str(err.value)
    with pytest.raises(SynthError, match="glTF is metric"):
        choose_units(150.0, "gltf", "auto", "a.glb")
    with pytest.raises(SynthError, match="implausible"):
        choose_units(0.0001, "obj", "auto", "a.obj")


def test_support_detection_keeps_closed_box_and_finds_table():
    from synth.meshfix.support import find_support

    rng = np.random.default_rng(0)
    v, uv, f, _ = box_mesh(n=10)
    box, _ = weld(ScanMesh(v, f))
    assert find_support(box, rng) is None
    v, uv, f, _ = can_mesh(n_theta=48, n_z=12, n_r=4, support=True)
    can, _ = weld(ScanMesh(v, f))
    found = find_support(can, rng)
    assert found is not None
    point, normal, outside, remove = found
    assert abs(normal[2]) > 0.999 and abs(point[2]) < 1e-6 and outside > 0.5


def test_multi_material_obj_rerun_and_refuse_foreign_dir(tmp_path):
    """Two textured materials are tiled into one texture; rerunning into a previous
    output replaces it; a non-empty foreign --out is refused."""
    from PIL import Image

    from synth.meshfix.synthetic import texture_image

    v, uv, f, _ = box_mesh(n=12)
    half = len(f) // 2
    Image.fromarray(texture_image(128)).save(tmp_path / "a.png")
    Image.fromarray(255 - texture_image(128)).save(tmp_path / "b.png")
    (tmp_path / "two.mtl").write_text("newmtl A\nmap_Kd a.png\nnewmtl B\nmap_Kd -s 1 1 1 b.png\n")
    ff = f + 1
    rows = [f"f {a}/{a} {b}/{b} {c}/{c}" for a, b, c in ff]
    (tmp_path / "two.obj").write_text(
        "mtllib two.mtl\n" + "".join(f"v {x} {y} {z}\n" for x, y, z in v)
        + "".join(f"vt {a} {b}\n" for a, b in uv) + "usemtl A\n" + "\n".join(rows[:half])
        + "\nusemtl B\n" + "\n".join(rows[half:]) + "\n")
    mesh = load_obj(tmp_path / "two.obj")
    assert mesh.texture.shape == (128, 256, 3)
    out = tmp_path / "out"
    rep = repair(tmp_path / "two.obj", out, "--target-faces", "1200", "--texture-size", "256")
    check_report_topology(rep)
    assert rep["texture"]["psnr_db"] >= 28
    rep2 = repair(tmp_path / "two.obj", out, "--target-faces", "1000", "--texture-size", "256")
    assert abs(rep2["output"]["faces"] - 1000) <= 50
    assert sorted(p.name for p in tmp_path.iterdir() if p.name.startswith(".")) == []
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "keep.txt").write_text("mine")
    proc = synth_cli("repair", tmp_path / "two.obj", "--out", foreign)
    assert proc.returncode == 2 and "not a previous repair output" in proc.stderr
    assert (foreign / "keep.txt").read_text() == "mine"


def test_parent_process_never_imports_pymeshlab():
    code = ("import sys, synth.meshfix.cli, synth.meshfix.repair, synth.meshfix.worker, "
            "synth.meshfix.child; assert 'pymeshlab' not in sys.modules, 'pymeshlab imported'")
    proc = subprocess.run([PY, "-c", code], cwd=ROOT, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr


def test_failed_step_continues_in_fresh_child_with_fallback():
    """A failing step ends its child; the fallback runs in a new one from the last state."""
    from synth.meshfix.child import ChildRunner
    from synth.meshfix.worker import MeshState

    v, _, f, _ = can_mesh(n_theta=48, n_z=16, n_r=4, support=False, bottom=True)
    mesh, _ = weld(ScanMesh(v, f))
    dup = np.vstack([mesh.faces, mesh.faces[:10]])
    state = MeshState(mesh.vertices, dup)  # no UVs: decimate_texture must fail
    with ChildRunner() as runner:
        out, records = runner.run_steps(
            state,
            [("clean_duplicates", {}), ("decimate_texture", {"target": 800, "texture_png": "x.png",
                                                             "workdir": "/tmp"}), ("orient", {})],
            fallbacks={"decimate_texture": ("decimate", {"target": 800})})
        assert runner.restarts == 1
    assert [r.name for r in records] == ["clean_duplicates", "decimate_texture", "decimate", "orient"]
    assert [r.ok for r in records] == [True, False, True, True]
    assert "no texture coordinates" in records[1].error
    assert records[0].info["faces_removed"] == 10
    assert abs(len(out.faces) - 800) <= 40


def test_before_after_image_shows_both(can_scan):
    from PIL import Image

    _, out, _ = can_scan
    img = np.asarray(Image.open(out / "before_after.png").convert("RGB")).astype(int)
    assert img.shape == (512, 1024, 3)
    top, bottom = img[:256], img[256:]
    ink = lambda a: (a.sum(-1) < 700).mean()  # noqa: E731 - non-white fraction
    assert ink(top) > 0.05 and ink(bottom) > 0.02
    assert ink(top) > ink(bottom)  # the table is gone in the repaired row


# ------------------------------------------- missing texture, exit status, progress


def _box_obj(folder: Path, name: str, texture: np.ndarray | None, map_kd: str, n: int = 10) -> Path:
    """A closed UV-split box as OBJ+MTL; the texture (if any) saved as ``map_kd``."""
    from PIL import Image

    v, uv, f, _ = box_mesh(n=n)
    if texture is not None:
        Image.fromarray(texture).save(folder / map_kd)
    (folder / f"{name}.mtl").write_text(f"newmtl m\nKd 1 1 1\nmap_Kd {map_kd}\n")
    ff = f + 1
    (folder / f"{name}.obj").write_text(
        f"mtllib {name}.mtl\n" + "".join(f"v {x} {y} {z}\n" for x, y, z in v)
        + "".join(f"vt {a} {b}\n" for a, b in uv) + "usemtl m\n"
        + "".join(f"f {a}/{a} {b}/{b} {c}/{c}\n" for a, b, c in ff))
    return folder / f"{name}.obj"


def test_missing_texture_repairs_untextured_with_one_warning(tmp_path):
    src = _box_obj(tmp_path, "scan", None, "/Users/scanner/Polycam/texture_0.jpg")
    out = tmp_path / "out"
    proc = synth_cli("repair", src, "--out", out, "--target-faces", "1200", "--texture-size", "128")
    assert proc.returncode == 0, proc.stderr
    warnings = [ln for ln in proc.stderr.splitlines() if ln.startswith("synth: warning: ")]
    assert len(warnings) == 1 and len(proc.stderr.strip().splitlines()) == 1, proc.stderr
    assert "scan.mtl: map_Kd: texture '/Users/scanner/Polycam/texture_0.jpg' not found" in warnings[0]
    assert "--require-texture" in warnings[0]
    rep = json.loads((out / "report.json").read_text())
    check_report_topology(rep)
    assert rep["warnings"] == [warnings[0][len("synth: warning: "):]]
    assert rep["texture"]["psnr_db"] is None  # nothing to compare against
    check_output_mesh(out, "scan")  # a consistent model: every face has UVs into the PNG
    from synth.meshfix.mesh import sample_texture

    model = load_obj(out / "scan.obj")
    assert model.texture.shape == (128, 128, 3)
    colour = sample_texture(model.texture, model.wedge_uv.mean(axis=1))  # at every face centre
    assert np.abs(colour - 127.5).max() <= 2.0  # flat grey
    assert (bbox_rel_error(rep) <= 0.005).all()
    # --require-texture restores the refusal: one line, exit 2, nothing written
    proc = synth_cli("repair", src, "--out", tmp_path / "strict", "--require-texture")
    assert proc.returncode == 2 and len(proc.stderr.strip().splitlines()) == 1
    assert "map_Kd: texture '/Users/scanner/Polycam/texture_0.jpg' not found" in proc.stderr
    assert not (tmp_path / "strict").exists()


def test_unreadable_texture_is_a_warning_too(tmp_path):
    src = _box_obj(tmp_path, "scan", None, "texture_0.png")
    (tmp_path / "texture_0.png").write_bytes(b"\x89PNG\r\n\x1a\n truncated")
    proc = synth_cli("repair", src, "--out", tmp_path / "out", "--target-faces", "1200",
                     "--texture-size", "128")
    assert proc.returncode == 0, proc.stderr
    assert "cannot read texture 'texture_0.png'" in proc.stderr and "--require-texture" in proc.stderr
    assert json.loads((tmp_path / "out" / "report.json").read_text())["texture"]["psnr_db"] is None


def test_below_acceptance_exit_status_and_one_line(tmp_path):
    """A result below its acceptance (here: a noise texture baked at 64x64 cannot reach
    28 dB) is written and reported, the command names the failed criterion with its
    figure and exits 3; --allow-below-acceptance exits 0 and still says so."""
    noise = np.random.default_rng(0).integers(0, 256, (512, 512, 3), dtype=np.uint8)
    src = _box_obj(tmp_path, "noisy", noise, "noisy.png")
    out = tmp_path / "out"
    proc = synth_cli("repair", src, "--out", out, "--target-faces", "1200", "--texture-size", "64")
    assert proc.returncode == 3, proc.stderr
    lines = [ln for ln in proc.stderr.strip().splitlines()]
    assert len(lines) == 1 and lines[0].startswith("synth: below acceptance: texture PSNR "), lines
    rep = json.loads((out / "report.json").read_text())
    psnr = rep["texture"]["psnr_db"]
    assert psnr < 28 and f"texture PSNR {psnr:.1f} dB < 28 dB" in lines[0] and "exit 3" in lines[0]
    assert rep["acceptance"]["texture_psnr_ge_28db"] is False
    assert rep["acceptance_failed"] == [f"texture PSNR {psnr:.1f} dB < 28 dB"]
    summary = json.loads(proc.stdout.strip().splitlines()[-1])
    assert summary["acceptance"] == "failed" and summary["watertight"] is True
    check_output_mesh(out, "noisy")  # every output is there
    proc = synth_cli("repair", src, "--out", out, "--target-faces", "1200", "--texture-size", "64",
                     "--allow-below-acceptance", "--progress")
    assert proc.returncode == 0, proc.stderr
    assert "synth: below acceptance: texture PSNR" in proc.stderr
    # --progress: a line per stage, with the elapsed time
    stages = [ln for ln in proc.stderr.splitlines() if ln.startswith("synth repair: [")]
    assert len(stages) >= 8 and any("bake the texture" in ln for ln in stages), proc.stderr


def test_summary_never_claims_watertight_with_self_intersections():
    from synth.meshfix.repair import _acceptance, _Measures
    from synth.meshfix.report import Deviation, MeshMetrics, TextureError

    m = MeshMetrics(faces=1000, vertices=502, components=1, boundary_edges=0, holes=0, non_manifold_edges=0,
                    non_manifold_vertices=0, self_intersecting_faces=2, two_manifold=True, watertight=True,
                    consistently_oriented=True, genus=0, area=1.0, volume=0.1, bbox_min=[0, 0, 0],
                    bbox_max=[1, 1, 1], extents=[1, 1, 1], diagonal=1.7)
    dev = Deviation(0.0043, 0.01, 0.02, 100, 0.0043, 0.006, 0.012)
    acc, failed = _acceptance(m, _Measures(dev, dev, dev, 0.0, TextureError(30.0, 1.0, 10)), 1000)
    assert acc["closed_two_manifold"] is False and acc["mean_input_to_output_le_0.2pct_diag"] is False
    assert failed == ["not a closed two-manifold single-component mesh (2 self-intersecting faces)",
                      "mean deviation 0.430 % of the diagonal > 0.2 %"]


# ------------------------------------------------------- object scanned on a table


def _outline_area(length: float = 0.26) -> float:
    from synth.meshfix.synthetic import shoe_outline

    th = np.linspace(0, 2 * np.pi, 20001)
    return float(0.5 * np.trapz(shoe_outline(th, length) ** 2, th))


@pytest.fixture(scope="module")
def shoe_scan(tmp_path_factory):
    """Polycam-like GLB of a shoe on a table: 113k faces, 2048^2 texture, non-convex
    footprint fused with the table plane, open underneath, scan noise, defects."""
    from synth.meshfix.synthetic import make_shoe_scan

    folder = tmp_path_factory.mktemp("shoe")
    scan = make_shoe_scan(folder, np.random.default_rng(1))
    out = folder / "out"
    rep = repair(scan.path, out, "--target-faces", "25000", "--texture-size", "1024", "--points", "5000")
    return scan, out, rep


def test_table_scan_capped_in_the_support_plane(shoe_scan):
    scan, out, rep = shoe_scan
    assert rep["input"]["faces"] >= 100_000 and scan.faces >= 100_000
    assert rep["support_removed"]["found"] and abs(rep["support_removed"]["normal"][2]) > 0.999
    cap = rep["support_cap"]
    assert cap["loops_capped"] == 1 and cap["loop_edges"][0] > 300 and not cap["skipped"]
    # the cap covers the footprint (the table where the shoe stood), nothing more
    assert abs(cap["new_area"] - _outline_area()) <= 0.05 * _outline_area()
    assert "planar cap" in rep["repair_method"] and "wrap" not in rep["repair_method"]
    check_report_topology(rep)  # closed, two-manifold, one component, no self-intersections
    welded = check_output_mesh(out, "shoe")
    assert abs(welded.n_faces - 25000) <= 0.05 * 25000
    assert rep["deviation_input_to_output"]["mean_rel_diag"] <= 0.002
    assert rep["deviation_output_to_input"]["p95_rel_diag"] <= 0.01
    # the cap is invented surface as far as the object alone is concerned: reported
    assert rep["deviation_output_to_object"]["p95_rel_diag"] > 0.01
    assert rep["texture"]["psnr_db"] >= 28
    # object, not table: the shoe's own extents (Y-up GLB -> Z-up)
    np.testing.assert_allclose(rep["output"]["extents"], scan.true_max - scan.true_min,
                               atol=0.005 * np.linalg.norm(scan.true_max - scan.true_min))


def test_planar_cap_of_a_non_convex_loop_is_valid():
    """Unit level: the cap of the shoe's open underside (non-convex footprint) closes
    it with consistent winding, facing down, adding exactly the footprint's area."""
    from synth.meshfix.cap import planar_caps
    from synth.meshfix.synthetic import shoe_mesh

    v, _, f, _ = shoe_mesh(n_theta=256, n_wall=16, n_top=12, support=False)
    mesh, _ = weld(ScanMesh(v, f))
    assert edge_stats(mesh.faces)["boundary_edges"] == 256
    cap = planar_caps(mesh.vertices, mesh.faces, mesh.diagonal(), np.zeros(3), np.array([0, 0, 1.0]))
    assert cap.loops_capped == 1 and len(cap.faces) == 254
    closed = np.vstack([mesh.faces, cap.faces])
    es = edge_stats(closed)
    assert es["boundary_edges"] == 0 and es["non_manifold_edges"] == 0 and es["consistently_oriented"]
    tri = mesh.vertices[cap.faces]
    normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    assert (normals[:, 2] < 0).all()  # outward = down
    assert abs(cap.area - _outline_area()) < 0.01 * _outline_area()  # polygonal footprint ~ outline
    assert signed_volume(mesh.vertices, closed) > 0


def test_open_surface_detection_on_generated_shapes():
    from synth.meshfix.cap import open_surface
    from synth.meshfix.synthetic import shoe_mesh

    v, _, f, _ = shoe_mesh(n_theta=128, n_wall=12, n_top=10, support=False)
    mesh, _ = weld(ScanMesh(v, f))
    is_open, info = open_surface(mesh.faces, mesh.vertices, mesh.diagonal())
    assert not is_open and info["longest_boundary_out_of_plane_rel"] < 0.01  # flat: capped
    # one side of a sphere cut by a wavy line: an open sheet, like a range scan
    th, ph = np.meshgrid(np.linspace(0, 2 * np.pi, 65)[:-1], np.linspace(0.05, 1.2, 20), indexing="ij")
    ph = ph * (1 + 0.25 * np.sin(3 * th)) ** (ph / 1.2)
    p = np.stack([np.sin(ph) * np.cos(th), np.sin(ph) * np.sin(th), np.cos(ph)], -1).reshape(-1, 3) * 0.1
    i, j = np.mgrid[0:64, 0:19]
    a, b, c, d = i * 20 + j, ((i + 1) % 64) * 20 + j, i * 20 + j + 1, ((i + 1) % 64) * 20 + j + 1
    faces = np.concatenate([np.stack([a, b, d], -1).reshape(-1, 3), np.stack([a, d, c], -1).reshape(-1, 3)])
    sheet = ScanMesh(p, faces)
    is_open, info = open_surface(sheet.faces, sheet.vertices, sheet.diagonal())
    assert is_open and info["vector_area_ratio"] > 0.4 and info["longest_boundary_out_of_plane_rel"] > 0.02


def test_table_scan_forced_alpha_wrap_meets_acceptance(shoe_scan, tmp_path):
    """The fallback alone on the table scan: alpha wrap, projected back onto the
    surface it wraps - closed, clean and within the deviation targets too."""
    scan, _, _ = shoe_scan
    rep = repair(scan.path, tmp_path / "w", "--target-faces", "25000", "--texture-size", "512",
                 "--points", "2000", "--close-method", "wrap", "--name", "shoew")
    assert rep["repair_method"].startswith("alpha wrap fallback") and "projected back" in rep["repair_method"]
    steps = {s["name"]: s for s in rep["steps"]}
    assert steps["project_wrap"]["info"]["moved"] > 1000
    check_report_topology(rep)
    check_output_mesh(tmp_path / "w", "shoew")
    assert rep["deviation_input_to_output"]["mean_rel_diag"] <= 0.002
    assert rep["deviation_output_to_input"]["p95_rel_diag"] <= 0.01
