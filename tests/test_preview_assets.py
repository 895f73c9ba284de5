"""The preview contact sheet, user assets through a whole run, and reproducible bundled assets."""

from __future__ import annotations

import filecmp
import subprocess
import sys

import cv2
import numpy as np
import trimesh

from conftest import REPO, synth, write_spec


def test_preview_contact_sheet(tmp_path, small_spec):
    out = tmp_path / "sheet.png"
    p = synth("preview", small_spec, "--out", out, "--frames", "6")
    assert "preview of 6 frames" in p.stdout
    img = cv2.imread(str(out))
    assert img.shape == (2 * 360, 3 * 640, 3)
    assert img.std() > 20                         # not blank: frames, overlays and depth insets


def test_user_models_render_end_to_end(tmp_path):
    models = tmp_path / "models"
    models.mkdir()
    box = trimesh.creation.box((0.06, 0.09, 0.15))
    box.visual.vertex_colors = np.tile([200, 40, 40, 255], (len(box.vertices), 1))
    box.export(models / "red_box.ply")
    spec = write_spec(tmp_path / "u.yaml", {"asset_folders": [str(models)],
                                            "objects": [{"assets": ["red_box"], "count": 1},
                                                        {"assets": ["mustard"], "count": 1}],
                                            "dataset": {"scenes": 1, "frames_per_scene": 2}})
    synth("generate", spec, "--out", tmp_path / "out", "--quiet")
    classes = (tmp_path / "out" / "classes.txt").read_text().split()
    assert classes[-1] == "red_box" and len(classes) == 11
    from synth.dataset import DTTDReader
    from synth.dataset.checks import check_frame
    r = DTTDReader(tmp_path / "out")
    res = check_frame(r, r.scenes()[0], 0)
    assert 11 in res and res[11]["coverage"] >= 0.99 and res[11]["median_mm"] <= 1.0
    fr = r.read(r.scenes()[0], 0)
    red = fr["color"][fr["label"] == 11].astype(float).mean(0)
    assert red[0] > red[1] + 20 and red[0] > red[2] + 20       # its vertex colours were rendered
    assert np.loadtxt(tmp_path / "out" / "objects" / "red_box" / "points.xyz").shape == (50000, 3)


def test_bundled_assets_are_reproducible(tmp_path):
    subprocess.run([sys.executable, str(REPO / "scripts" / "make_assets.py"), "--out", str(tmp_path)], check=True,
                   capture_output=True, cwd=REPO)
    for name in ("cereal_box", "pink_expo_marker", "mustard"):
        for f in (f"{name}.obj", f"{name}.png", "points.xyz", "model_info.json"):
            assert filecmp.cmp(tmp_path / "objects" / name / f, REPO / "assets" / "objects" / name / f,
                               shallow=False), f
    assert (tmp_path / "classes.txt").read_text() == (REPO / "assets" / "classes.txt").read_text()
    # the two markers share geometry and differ in texture, as in DTTD
    a = REPO / "assets" / "objects"
    assert (a / "black_expo_marker" / "black_expo_marker.obj").read_text().split("o ")[1].split("\n", 1)[1] == \
        (a / "pink_expo_marker" / "pink_expo_marker.obj").read_text().split("o ")[1].split("\n", 1)[1].replace(
            "pink_expo_marker", "black_expo_marker")
    assert not filecmp.cmp(a / "black_expo_marker" / "black_expo_marker.png",
                           a / "pink_expo_marker" / "pink_expo_marker.png", shallow=False)


def test_user_environment_image_shows_behind_the_scene(tmp_path):
    env = tmp_path / "sky.png"
    img = np.zeros((64, 128, 3), np.uint8)
    img[:] = (40, 90, 200)                                   # BGR on disk: an orange-free blue sky
    cv2.imwrite(str(env), img)
    spec = write_spec(tmp_path / "e.yaml", {"background": {"environment": [str(env)], "walls_probability": 0.0,
                                                           "floor": False},
                                            "camera_motion": {"elevation_deg": [10, 15]},
                                            "dataset": {"scenes": 1, "frames_per_scene": 1}})
    synth("generate", spec, "--out", tmp_path / "out", "--quiet")
    from synth.dataset import DTTDReader
    r = DTTDReader(tmp_path / "out")
    fr = r.read(r.scenes()[0], 0)
    empty = fr["depth"] == 0
    assert empty.mean() > 0.2                                # the sky shows where there is no geometry
    seen = fr["color"][empty].astype(float).mean(0)          # RGB
    assert np.abs(seen - [200, 90, 40]).max() < 12
    assert (fr["label"][empty] == 0).all()


def test_object_scale_reaches_renders_models_and_points(tmp_path):
    spec = write_spec(tmp_path / "s.yaml", {"objects": [{"assets": ["mustard"], "count": 1, "scale": 1.5},
                                                        {"assets": ["cereal_box"], "count": 1}],
                                            "dataset": {"scenes": 1, "frames_per_scene": 2}})
    synth("generate", spec, "--out", tmp_path / "out", "--quiet")
    from synth.dataset import DTTDReader
    from synth.dataset.checks import check_frame
    import json
    root = tmp_path / "out"
    info = json.loads((root / "objects" / "mustard" / "model_info.json").read_text())
    orig = json.loads((REPO / "assets" / "objects" / "mustard" / "model_info.json").read_text())
    assert np.allclose(info["extents"], np.array(orig["extents"]) * 1.5)
    pts = np.loadtxt(root / "objects" / "mustard" / "points.xyz")
    assert np.allclose(np.ptp(pts, axis=0), np.array(orig["extents"]) * 1.5, atol=2e-3)
    mesh = trimesh.load(root / "objects" / "mustard" / "mustard.obj", force="mesh")
    assert np.allclose(mesh.extents, np.array(orig["extents"]) * 1.5, atol=1e-5)
    r = DTTDReader(root)
    for f in (0, 1):
        res = check_frame(r, r.scenes()[0], f)
        assert res[7]["coverage"] >= 0.99 and res[7]["median_mm"] <= 1.0, res   # the written model fits
