"""`synth repair` on the realistic corpus of fragmented phone scans (issue 30) and the
honest-report cases: generated scans from :mod:`synth.meshfix.scan_corpus` (hundreds of
charts with gaps and overlaps, hundreds of holes, fused with the table), repaired
through the real command line; the procedural mustard bottle (768 faces).

No timed assertions: the subprocess timeout is only a hang guard.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from synth.meshfix.io import load_scan
from synth.meshfix.mesh import weld
from synth.meshfix.scan_corpus import CorpusParams, make_fragmented_scan, scan_statistics

pytestmark = pytest.mark.slow      # the fragmented-scan corpus, rebuilt by Poisson reconstruction: not in the everyday `-m "not slow"` set

ROOT = Path(__file__).resolve().parents[1]
PY = str(ROOT / ".venv" / "bin" / "python") if (ROOT / ".venv" / "bin" / "python").exists() else sys.executable


def synth_cli(*args) -> subprocess.CompletedProcess:
    return subprocess.run([PY, "-m", "synth.cli", *map(str, args)], cwd=ROOT, capture_output=True, text=True,
                          timeout=600)


def check_clean_report(rep: dict) -> None:
    o = rep["output"]
    assert o["watertight"] and o["two_manifold"] and o["consistently_oriented"], o
    assert o["components"] == 1 and o["boundary_edges"] == 0 and o["self_intersecting_faces"] == 0
    assert o["non_manifold_edges"] == 0 and o["non_manifold_vertices"] == 0 and o["volume"] > 0
    assert rep["deviation_input_to_output"]["mean_rel_diag"] <= 0.002
    assert rep["deviation_output_to_input"]["p95_rel_diag"] <= 0.01
    assert rep["texture"]["psnr_db"] is not None and rep["texture"]["psnr_db"] >= 28
    assert all(rep["acceptance"].values()) and rep["acceptance_failed"] == []


def method_agrees(rep: dict, returncode: int) -> None:
    """`repair_method` says 'not clean' exactly when the output fields say so, with the
    same figures; the exit status agrees with the acceptance."""
    o = rep["output"]
    clean = (o["watertight"] and o["components"] == 1 and o["self_intersecting_faces"] == 0
             and o["non_manifold_vertices"] == 0 and o["consistently_oriented"])
    assert ("not clean" in rep["repair_method"]) == (not clean), rep["repair_method"]
    if "self-intersecting" in rep["repair_method"]:
        assert f"{o['self_intersecting_faces']} self-intersecting faces" in rep["repair_method"]
    assert returncode == (0 if all(rep["acceptance"].values()) else 3)
    assert bool(rep["acceptance_failed"]) == (not all(rep["acceptance"].values()))


@pytest.fixture(scope="module")
def shoe(tmp_path_factory):
    folder = tmp_path_factory.mktemp("fragshoe")
    scan = make_fragmented_scan(folder, np.random.default_rng(3), "shoe", 0.30, "glb")
    out = folder / "out"
    proc = synth_cli("repair", scan.path, "--out", out, "--texture-size", "1024", "--points", "2000", "--progress")
    return scan, out, proc


def test_corpus_scan_is_fragmented_like_a_real_export(shoe):
    """The generated shoe is as broken as the measured Polycam export (same order of
    magnitude in every figure the issue gives)."""
    scan, _, _ = shoe
    raw, _ = load_scan(scan.path, 2_000_000, False)
    mesh, _ = weld(raw)
    st = scan_statistics(mesh.vertices, mesh.faces, np.random.default_rng(0))
    assert 90_000 <= st["faces"] <= 140_000
    # the largest chart: 9 % of the faces on the real export; lognormal chart weights make
    # it seed-dependent (8 % at seed 0, 24 % at seed 3)
    assert 250 <= st["components"] <= 800 and st["largest_component_faces"] < 0.3 * st["faces"]
    assert 300 <= st["boundary_loops"] <= 1000 and st["boundary_edges"] >= 8000
    assert st["longest_loops"][0] >= 100
    assert 0.3 <= st["plane_share"] <= 0.5


def test_fragmented_shoe_rebuilt_and_meets_acceptance(shoe):
    scan, out, proc = shoe
    assert proc.returncode == 0, proc.stderr
    rep = json.loads((out / "report.json").read_text())
    assert rep["input"]["components"] >= 250 and rep["input"]["holes"] >= 300
    assert rep["repair_method"].startswith("reconstruction from oriented points")
    assert rep["reconstruction"]["candidates"] and rep["support_removed"]["found"]
    check_clean_report(rep)
    method_agrees(rep, proc.returncode)
    assert abs(rep["output"]["faces"] - 25_000) <= 0.05 * 25_000
    # a progress line per named step of the rebuild
    for text in ("rebuild from oriented points", "screened Poisson", "parametrize (xatlas)"):
        assert any(text in ln for ln in proc.stderr.splitlines()), proc.stderr
    # the object's own extents (Y-up GLB -> Z-up), not the table's
    np.testing.assert_allclose(rep["output"]["extents"], scan.true_max - scan.true_min,
                               atol=0.01 * np.linalg.norm(scan.true_max - scan.true_min))


@pytest.mark.parametrize("shape,size,fmt", [("box", 0.055, "glb"), ("vase", 0.40, "obj")])
def test_fragmented_corpus_shapes(tmp_path, shape, size, fmt):
    """Smallest and largest object of the corpus (5.5 cm GLB, 40 cm OBJ in metres), at
    40k faces to keep the suite short."""
    scan = make_fragmented_scan(tmp_path, np.random.default_rng(5), shape, size, fmt,
                                params=CorpusParams(faces=40_000, texture_size=1024))
    out = tmp_path / "out"
    extra = ["--units", "m"] if fmt == "obj" else []
    proc = synth_cli("repair", scan.path, "--out", out, "--target-faces", "8000", "--texture-size", "512",
                     "--points", "1000", *extra)
    assert proc.returncode == 0, proc.stderr
    rep = json.loads((out / "report.json").read_text())
    assert rep["repair_method"].startswith("reconstruction from oriented points")
    check_clean_report(rep)
    method_agrees(rep, proc.returncode)


def _mustard(folder: Path) -> Path:
    """The procedural mustard bottle of scripts/make_assets.py (768 faces, a lathe)."""
    sys.path.insert(0, str(ROOT / "scripts"))
    try:
        import make_assets as ma
    finally:
        sys.path.pop(0)
    name, kind, dims, colours, text = next(o for o in ma.OBJECTS if o[0] == "mustard")
    V, UV, F, tex = ma.build_object(name, kind, dims, colours, text, np.random.default_rng(0))
    ma.write_obj(folder / "mustard.obj", "mustard", V, UV, F)
    tex.save(folder / "mustard.png")
    return folder / "mustard.obj"


def test_mustard_report_fields_agree_and_faces_do_not_explode(tmp_path):
    """Issue 30: the 768-face mustard grew to 24,986 faces, and `method` named 8
    self-intersecting faces while the field said 0."""
    src = _mustard(tmp_path)
    out = tmp_path / "out"
    proc = synth_cli("repair", src, "--out", out, "--units", "m", "--points", "1000")
    rep = json.loads((out / "report.json").read_text())
    method_agrees(rep, proc.returncode)
    assert rep["input"]["faces"] == 768
    grown = rep["output"]["faces"] / rep["input"]["faces"]
    assert grown <= 10, grown
    # the default target (25,000) was lowered, and a line says why
    assert rep["settings"]["target_faces"] == 25_000 and rep["settings"]["target_faces_used"] < 25_000
    lines = [ln for ln in proc.stderr.splitlines() if ln.startswith("synth: warning:")]
    assert len(lines) == 1 and "more than 10x the object's 768 faces" in lines[0], proc.stderr
    assert any("more than 10x" in w for w in rep["warnings"])
    assert proc.returncode == 0, proc.stderr
    check_clean_report(rep)
