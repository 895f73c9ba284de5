"""Real datasets in without surprises: YCB-Video without ``classes.txt``, sparse ``points.xyz``,
point-only models, non-orthonormal BOP rotations, a BOP root and the export/import round trip,
and ``synth check``'s tolerance taken from the capture's sensor.

Every fixture is written in its format from generated frames (the ground truth), with the
statistics of the real data it stands for reproduced as each docstring says."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import trimesh

from conftest import ASYMMETRIC, synth, write_spec
from dttd_rules import read_dataset
from test_import import gen_frames, make_bop, make_ycbv, names_of

from synth.dataset.importers.ycbv import YCBV_CLASSES

#: points per object in YCB-Video's models/NAME/points.xyz
YCBV_POINTS = 2621


def ycbv_without_class_list(gen: Path, root: Path, points_only: bool = False, n_points: int | None = None) -> Path:
    """YCB-Video as downloaded without ``image_sets/classes.txt``: model folders carry YCB-Video's
    class names (class index k -> ``YCBV_CLASSES[k - 1]``). ``points_only``: ``points.xyz`` and no
    mesh; ``n_points``: that many points sampled uniformly on the mesh surface (YCB-Video ships
    2,621 per object, a spacing of millimetres)."""
    src = make_ycbv(gen, root)
    shutil.rmtree(src / "image_sets")
    names = names_of(gen)
    for i, n in enumerate(names, start=1):
        d = src / "models" / n
        if n_points is not None:
            mesh = trimesh.load(d / "textured.obj", force="mesh", process=False)
            pts, _ = trimesh.sample.sample_surface(mesh, n_points, seed=i)
            np.savetxt(d / "points.xyz", pts, fmt="%.6f")
        if points_only:
            for f in d.iterdir():
                if f.name != "points.xyz":
                    f.unlink()
        d.rename(src / "models" / YCBV_CLASSES[i - 1])
    return src


def test_ycbv_without_classes_txt_uses_the_public_class_list(gen, tmp_path):
    src = ycbv_without_class_list(gen, tmp_path / "YCB_Video_Dataset")
    out = tmp_path / "imp"
    res = synth("import", "ycbv", src, "--out", out)
    assert "imported 2 frames (ycbv)" in res.stdout and "sensor asus_xtion" in res.stdout
    got = list(read_dataset(out))
    truth = list(gen_frames(gen))
    for (meta, _, _, _), fr in zip(truth, got):
        for o in fr["objects"]:
            assert o["name"] == YCBV_CLASSES[o["id"] - 1]
            T = np.array(meta["object_poses"][str(o["id"])])
            assert np.abs(o["t"] - T[:3, 3]).max() < 1e-9
    # a cls_indexes entry whose class has no model folder: one line naming the meta.mat and the class
    cid = truth[0][0]["objects"][0]
    shutil.rmtree(src / "models" / YCBV_CLASSES[cid - 1])
    r = synth("import", "ycbv", src, "--out", tmp_path / "o2", check=False)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert f"000001-meta.mat: cls_indexes: class {cid} ({YCBV_CLASSES[cid - 1]}" in r.stderr, r.stderr
    assert not (tmp_path / "o2").exists()


def test_sparse_points_are_splatted_by_their_spacing(gen, tmp_path):
    """YCB-Video's point-only models: 2,621 points per object. Projected one pixel each they
    cannot cover a mask; splatted by their spacing they do. Point-only models give no label IoU
    (nothing to render): null with the reason, not 0."""
    from synth.dataset.checks import check_frame, coverage, point_spacing, project_points
    from synth.dataset.layout import DTTDReader
    src = ycbv_without_class_list(gen, tmp_path / "ycbv", points_only=True, n_points=YCBV_POINTS)
    out = tmp_path / "imp"
    synth("import", "ycbv", src, "--out", out)
    m = json.loads((out / "data/ycbv_0048/data/00000_meta.json").read_text())
    for q in m["quality"].values():
        assert q["label_iou"] is None and "points-only" in q["label_iou_reason"]
        assert q["residual_median_mm"] < 1.0          # to the points' local plane: no spacing bias
    rep = synth("import", "ycbv", src, "--out", out, "--report", tmp_path / "r.json")
    assert all(r["iou_mean"] is None for r in json.loads((tmp_path / "r.json").read_text())["objects"])
    assert "nan" not in rep.stdout.lower()
    r = DTTDReader(out)
    sc = r.scenes()[0]
    res = check_frame(r, sc, 0)
    meta = r.frame_meta(sc, 0)
    label = r.read(sc, 0)["label"]
    one_px = []
    for oid, v in res.items():
        pts = r.points(r.name_of(oid))
        assert len(pts) == YCBV_POINTS
        one_px.append(coverage(label, oid, project_points(pts, meta.object_poses[oid], meta.intrinsic, []), 1))
        assert v["coverage"] >= 0.99 and v["splat_px"][1] >= 2, v
        assert v["median_mm"] < 1.5, v                # point-to-local-plane
        assert 1.0 < v["spacing_mm"] < 20.0 and v["spacing_mm"] == pytest.approx(point_spacing(pts) * 1000)
    print("coverage with 1 px points:", np.round(one_px, 3), "splatted:", [round(v["coverage"], 4) for v in res.values()])
    assert min(one_px) < 0.9                           # what the fixed 1 px radius gave
    chk = synth("check", out, check=False)
    assert chk.returncode == 0, chk.stdout
    assert "points splatted by their spacing" in chk.stdout and "tolerance:" in chk.stdout and "PASS" in chk.stdout


def _rotation_noise(R: np.ndarray, rng, size: float) -> np.ndarray:
    """R times (I + E), E symmetric with entries ~ size: a non-orthonormal 'rotation' as rounded
    and fitted public annotations have (LM-O: det up to a few 1e-3 off 1)."""
    E = rng.normal(0, size, (3, 3))
    return R @ (np.eye(3) + (E + E.T) / 2)


def test_bop_rotations_are_projected_onto_so3(gen, tmp_path):
    rng = np.random.default_rng(2)
    truth = {(k, oid): np.array(meta["object_poses"][str(oid)]) for k, (meta, *_r) in enumerate(gen_frames(gen))
             for oid in meta["objects"]}
    bad = {}
    for key, T in truth.items():
        P = T.copy()
        P[:3, :3] = _rotation_noise(T[:3, :3], rng, 1.5e-3)
        bad[key] = P
    dets = [np.linalg.det(P[:3, :3]) for P in bad.values()]
    assert max(abs(d - 1) for d in dets) > 1e-3                 # as LM-O's
    src = make_bop(gen, tmp_path / "bop", poses=bad)
    out = tmp_path / "imp"
    res = synth("import", "bop", src, "--out", out)
    assert "warning" not in res.stderr                          # below 1e-2: recorded, not warned
    for k, fr in enumerate(read_dataset(out)):
        m = json.loads((out / f"data/bop_synthetic_000002/data/{k:05d}_meta.json").read_text())
        for o in fr["objects"]:
            R = o["R"]
            assert np.abs(R.T @ R - np.eye(3)).max() < 1e-12 and abs(np.linalg.det(R) - 1) < 1e-12
            assert np.abs(R - truth[(k, o["id"])][:3, :3]).max() < 5e-3     # the nearest rotation
            q = m["quality"][str(o["id"])]["rotation"]
            assert q["det"] == pytest.approx(np.linalg.det(bad[(k, o["id"])][:3, :3]), abs=1e-8)
            assert 0 < q["orthonormality_error"] < 1e-2
    # a larger deviation is projected as well, and warned about, naming the file, image and gt
    worse = {}
    for key, T in truth.items():
        P = T.copy()
        P[:3, :3] = T[:3, :3] @ np.diag([1.01, 0.995, 1.0])      # max |R^T R - I| = 0.0201
        worse[key] = P
    src2 = make_bop(gen, tmp_path / "bop2", poses=worse)
    res = synth("import", "bop", src2, "--out", tmp_path / "imp2")
    warns = [line for line in res.stderr.splitlines() if "warning" in line]
    assert len(warns) == len(truth), res.stderr
    assert "scene_gt.json: image 3, gt 0: rotation not orthonormal" in warns[0] and "projected onto SO(3)" in warns[0]
    assert f"{len(truth)} warning(s)" in res.stdout


@pytest.fixture(scope="module")
def gen_two(tmp_path_factory):
    """Two scenes x 2 frames with DTTD's lens distortion (the export/import round trip)."""
    d = tmp_path_factory.mktemp("two")
    spec = write_spec(d / "g.yaml", {"dataset": {"name": "rt", "scenes": 2, "frames_per_scene": 2},
                                     "objects": [{"assets": ASYMMETRIC, "count": [2, 3]}]})
    synth("generate", spec, "--out", d / "gen", "--quiet", "--workers", "1")
    return d / "gen"


@pytest.mark.slow
@pytest.mark.parametrize("keep", [False, True])
def test_export_import_round_trip_keeps_names_scenes_distortion(gen_two, tmp_path, keep):
    """`synth export bop DIR --out B` then `synth import bop B` (the dataset root): object names,
    the two scenes, poses within 1e-6 m, and the distortion with --keep-distortion."""
    bop = tmp_path / "bop"
    synth("export", "bop", gen_two, "--out", bop, "--quiet", *(["--keep-distortion"] if keep else []))
    assert len(list((bop / "train_pbr").iterdir())) == 1          # both scenes packed into one BOP scene
    out = tmp_path / "back"
    res = synth("import", "bop", bop, "--out", out)
    assert "imported 4 frames (bop)" in res.stdout
    src_lines = (gen_two / "train_data_list.txt").read_text().split() + \
        (gen_two / "test_data_list.txt").read_text().split()
    got = {f["line"]: f for f in read_dataset(out)}
    truth = {f["line"]: f for f in read_dataset(gen_two)}
    assert sorted(got) == sorted(truth) == sorted(src_lines)        # the same scenes and frames
    for line, fr in got.items():
        t = truth[line]
        if keep:
            assert np.allclose(fr["distortion"], t["distortion"]) and len(fr["distortion"]) == 8
            assert (fr["depth"] == t["depth"]).all()
        else:
            assert fr["distortion"].size == 0
        tobj = {o["id"]: o for o in t["objects"]}
        assert sorted(tobj) == sorted(o["id"] for o in fr["objects"])
        for o in fr["objects"]:
            assert o["name"] == tobj[o["id"]]["name"]
            assert np.abs(o["t"] - tobj[o["id"]]["t"]).max() < 1e-6
            assert np.abs(o["R"] - tobj[o["id"]]["R"]).max() < 1e-6
    chk = synth("check", out, check=False)
    assert chk.returncode == 0, chk.stdout
    # a root with two splits: --split picks, without it one line says which are there
    shutil.copytree(bop / "train_pbr", bop / "test")
    r = synth("import", "bop", bop, "--out", tmp_path / "o2", check=False)
    assert r.returncode == 2 and "splits test, train_pbr; choose one with --split" in r.stderr
    assert synth("import", "bop", bop, "--split", "train_pbr", "--out", tmp_path / "o3").returncode == 0


@pytest.fixture(scope="module")
def gen_far(tmp_path_factory):
    """Clean frames at Linemod-Occluded's range (objects 0.9-1.1 m) and its camera halved
    (Kinect v1: 640x480, fx 572 -> 320x240, fx 286)."""
    d = tmp_path_factory.mktemp("far")
    cam = {"preset": "custom", "resolution": [320, 240], "fx": 286.0, "fy": 286.0, "cx": 159.5, "cy": 119.5,
           "distortion": []}
    spec = write_spec(d / "g.yaml", {"dataset": {"name": "far", "scenes": 1, "frames_per_scene": 3, "seed": 4},
                                     "camera": cam, "objects": [{"assets": ASYMMETRIC, "count": [3, 4]}],
                                     "camera_motion": {"distance": [0.9, 1.1]}})
    synth("generate", spec, "--out", d / "gen", "--quiet", "--workers", "1")
    return d / "gen"


#: Kinect v1's disparity step (1/8 px) in depth at 1 m: z^2 / (f b) / 8, f = 580 px, b = 7.5 cm
KINECT_V1_STEP_1M_MM = 1000.0 / (580.0 * 0.075) / 8
#: annotation vs depth along the viewing ray (mm), chosen so the fixture's per-object medians
#: spread like LM-O's real frame (the surface distance is this times the cosine of the view angle)
LMO_OFFSET_MM = 4.5


def kinect_v1_capture(gen: Path, root: Path, seed: int, pose_error_mm: float = 0.0) -> Path:
    """An LM-O-like capture in BOP format (``lmo/test/``) from clean frames. The depth gets Kinect
    v1 noise as characterised for structured light (Khoshelham & Elberink 2012): Gaussian, sigma
    growing with the square of the distance (4 cm at 5 m: 1.6 mm at 1 m), then the disparity's
    1/8-px steps (2.9 mm at 1 m). Each annotation sits LMO_OFFSET_MM off the depth along the viewing ray,
    in front or behind (LM-O's depth and annotations disagree by a few millimetres: its import
    gave median 2.5 mm over the objects, worst 3.4 mm; this fixture reproduces that spread, and
    the test prints it). ``pose_error_mm``: one object's pose moved that much further along the ray."""
    rng = np.random.default_rng(seed)
    poses = {}
    frames = list(gen_frames(gen))
    for k, (meta, *_r) in enumerate(frames):
        for oid in meta["objects"]:
            T = np.array(meta["object_poses"][str(oid)])
            t = T[:3, 3]
            sign = rng.choice([-1.0, 1.0])
            extra = pose_error_mm if (k, oid) == (0, frames[0][0]["objects"][0]) else 0.0
            T[:3, 3] = t + sign * (LMO_OFFSET_MM + extra) / 1000.0 * t / np.linalg.norm(t)
            poses[(k, oid)] = T
    src = make_bop(gen, root / "lmo", poses=poses, depth_scale=1.0)
    split = src.rename(src.parent / "test")
    for p in sorted((split / "000002" / "depth").iterdir()):
        d = cv2.imread(str(p), cv2.IMREAD_UNCHANGED).astype(np.float64)
        z = d / 1000.0
        noisy = d + rng.normal(size=d.shape) * 1.6 * z ** 2
        step = KINECT_V1_STEP_1M_MM * z ** 2
        noisy = np.where(d > 0, np.round(noisy / np.maximum(step, 1e-9)) * step, 0)
        cv2.imwrite(str(p), np.rint(noisy).astype(np.uint16))
    return split.parent


@pytest.mark.slow
def test_check_holds_a_real_capture_to_its_sensor(gen_far, tmp_path):
    """The LM-O-like capture passes within Kinect v1's tolerance (it fails a render's 3 mm), and
    the same capture with one pose 5 mm off fails on that object alone."""
    src = kinect_v1_capture(gen_far, tmp_path / "ok", seed=1)
    out = tmp_path / "imp"
    res = synth("import", "bop", src, "--out", out)
    assert "sensor kinect_v1 (BOP dataset lmo)" in res.stdout
    chk = synth("check", out, check=False)
    print(chk.stdout)
    assert chk.returncode == 0, chk.stdout
    assert "tolerance: 3.00 mm + 0.6745 sigma(z) (sensor kinect_v1" in chk.stdout and "PASS" in chk.stdout
    strict = synth("check", out, "--sensor", "ideal", check=False)     # held to a render's 3 mm it fails
    print(strict.stdout)
    assert strict.returncode == 1 and "tolerance: 3.00 mm (sensor ideal, --sensor" in strict.stdout
    bad = kinect_v1_capture(gen_far, tmp_path / "bad", seed=1, pose_error_mm=5.0)
    out2 = tmp_path / "imp_bad"
    synth("import", "bop", bad, "--out", out2)
    chk2 = synth("check", out2, check=False)
    print(chk2.stdout)
    assert chk2.returncode == 1 and "FAIL" in chk2.stdout
    fails = [line for line in chk2.stdout.splitlines() if line.strip().startswith("FAIL ")]
    assert len(fails) == 1 and "/00000 object" in fails[0] and "tolerance" in fails[0], chk2.stdout
