"""`synth import` (bop, ycbv, capture) end to end: fixtures written in each format's documented
conventions from generated frames, imported through the real CLI, read back with a reader built
from DTTD's loading rules, and checked in millimetres, degrees and IoU."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import trimesh
import yaml
from scipy.io import savemat
from scipy.spatial.transform import Rotation

from conftest import ASYMMETRIC, PINHOLE, synth, write_spec
from dttd_rules import cloud_to_model_mm, read_dataset

pytestmark = pytest.mark.slow      # generated datasets imported back, ICP included: not in the everyday `-m "not slow"` set


@pytest.fixture(scope="module")
def gen_free(tmp_path_factory):
    """DTTD's synthetic test frames: free-floating objects kept apart, uniform rotations, fixed camera.
    (Depth-only ICP cannot see a slide along an edge whose end is hidden - by the image border or a
    neighbour - so tabletop clusters are not where its accuracy is defined.)"""
    d = tmp_path_factory.mktemp("impfree")
    spec = write_spec(d / "g.yaml", {"dataset": {"name": "g", "scenes": 1, "frames_per_scene": 3},
                                     "camera": PINHOLE, "objects": [{"assets": ASYMMETRIC, "count": [2, 3]}],
                                     "placement": {"mode": "free", "volume": {"center": [0, 0, 0.75],
                                                                             "extent": [0.1, 0.05, 0.06]},
                                                   "mix": {"single": 0, "apart": 1, "cluttered": 0}},
                                     "camera_motion": {"mode": "fixed"}})
    synth("generate", spec, "--out", d / "gen", "--quiet", "--workers", "1")
    return d / "gen"


def gen_frames(gen: Path):
    for sc in sorted(p.name for p in (gen / "data").iterdir()):
        for m in sorted((gen / "data" / sc / "data").glob("*_meta.json")):
            stem = m.name[:5]
            base = m.parent / stem
            yield (json.loads(m.read_text()), cv2.imread(f"{base}_color.jpg"),
                   cv2.imread(f"{base}_depth.png", cv2.IMREAD_UNCHANGED), cv2.imread(f"{base}_label.png", cv2.IMREAD_UNCHANGED))


def names_of(gen: Path) -> list[str]:
    return (gen / "classes.txt").read_text().split()


def perturb(T, rng, dt=0.01, ddeg=3.0):
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    d = rng.normal(size=3)
    d /= np.linalg.norm(d)
    P = np.array(T, float).copy()
    P[:3, :3] = Rotation.from_rotvec(np.radians(ddeg) * axis).as_matrix() @ P[:3, :3]
    P[:3, 3] += dt * d
    return P


def make_bop(gen: Path, root: Path, depth_scale: float = 0.1, poses=None, im_ids=(3, 8, 11)) -> Path:
    """A BOP dataset written from the format document: PLY models in mm, row-major R, t in mm,
    depth x depth_scale = mm, 6-digit image ids, mask_visib per GT."""
    names = names_of(gen)
    (root / "models").mkdir(parents=True)
    info = {}
    for i, n in enumerate(names, start=1):
        mesh = trimesh.load(gen / "objects" / n / f"{n}.obj", force="mesh", process=False)
        mesh.apply_scale(1000.0)
        mesh.export(root / "models" / f"obj_{i:06d}.ply")
        lo, hi = mesh.bounds
        info[str(i)] = {"diameter": float(np.linalg.norm(hi - lo)), "min_x": lo[0], "min_y": lo[1], "min_z": lo[2],
                        "size_x": hi[0] - lo[0], "size_y": hi[1] - lo[1], "size_z": hi[2] - lo[2]}
    (root / "models" / "models_info.json").write_text(json.dumps(info))
    sc = root / "train_pbr" / "000002"
    for sub in ("rgb", "depth", "mask_visib"):
        (sc / sub).mkdir(parents=True)
    cams, gts = {}, {}
    for k, (meta, color, depth, label) in enumerate(gen_frames(gen)):
        im = im_ids[k]
        cams[str(im)] = {"cam_K": np.array(meta["intrinsic"]).reshape(-1).tolist(), "depth_scale": depth_scale}
        gts[str(im)] = []
        for g, oid in enumerate(meta["objects"]):
            T = np.array(meta["object_poses"][str(oid)]) if poses is None else poses[(k, oid)]
            gts[str(im)].append({"obj_id": oid, "cam_R_m2c": T[:3, :3].reshape(-1).tolist(),
                                 "cam_t_m2c": (T[:3, 3] * 1000).tolist()})
            cv2.imwrite(str(sc / "mask_visib" / f"{im:06d}_{g:06d}.png"), ((label == oid) * 255).astype(np.uint8))
        cv2.imwrite(str(sc / "rgb" / f"{im:06d}.png"), color)
        cv2.imwrite(str(sc / "depth" / f"{im:06d}.png"), np.rint(depth / depth_scale).astype(np.uint16))
    (sc / "scene_camera.json").write_text(json.dumps(cams))
    (sc / "scene_gt.json").write_text(json.dumps(gts))
    return root / "train_pbr"


def label_iou(a, b, oid):
    return np.count_nonzero((a == oid) & (b == oid)) / max(np.count_nonzero((a == oid) | (b == oid)), 1)


def test_bop_round_trip(gen, tmp_path):
    """BOP fixture from generated frames -> import: same poses (1e-6 m), labels IoU >= 0.99,
    synth check passes, the DTTD-rule reader reads it, PBR scenes are named synthetic."""
    src = make_bop(gen, tmp_path / "bop")
    out = tmp_path / "imported"
    res = synth("import", "bop", src, "--out", out, "--report", tmp_path / "rep.json")
    assert "imported 2 frames (bop)" in res.stdout
    truth = list(gen_frames(gen))
    got = list(read_dataset(out))
    assert len(got) == 2 and all(f["synthetic"] for f in got)        # train_pbr: DTTD's synthetic route
    assert [f["line"] for f in got] == ["bop_synthetic_000002/data/00000", "bop_synthetic_000002/data/00001"]
    for (meta, _, depth, label), fr in zip(truth, got):
        assert (fr["depth"] == depth).all()                          # raw x 0.1 = mm, back to uint16 mm
        assert np.allclose(fr["K"], meta["intrinsic"]) and fr["distortion"].size == 0
        assert sorted(o["id"] for o in fr["objects"]) == meta["objects"]
        for o in fr["objects"]:
            T = np.array(meta["object_poses"][str(o["id"])])
            assert np.abs(o["t"] - T[:3, 3]).max() < 1e-6 and np.abs(o["R"] - T[:3, :3]).max() < 1e-6
            assert label_iou(fr["label"], label, o["id"]) >= 0.99
            assert cloud_to_model_mm(o) < 1.5
    imeta = json.loads((out / "data/bop_synthetic_000002/data/00001_meta.json").read_text())
    assert imeta["source"]["format"] == "bop" and imeta["source"]["im_id"] == 8
    assert imeta["source"]["file"] == "000002/rgb/000008.png"
    for oid, q in imeta["quality"].items():
        assert q["mask_iou"] >= 0.99 and q["residual_median_mm"] <= 1.0, (oid, q)
    ids = (out / "objects" / "objectids.csv").read_text().splitlines()
    assert ids[0] == "id,name" and all(line.split(",")[1].startswith("obj_") for line in ids[1:])
    first = ids[1].split(",")
    assert first[1] == f"obj_{int(first[0]):06d}"
    pts = np.loadtxt(out / "objects" / first[1] / "points.xyz")
    assert pts.shape == (50000, 3) and np.ptp(pts, axis=0).max() < 0.5          # metres, not mm
    chk = synth("check", out, check=False)
    assert chk.returncode == 0, chk.stdout + chk.stderr
    rep = json.loads((tmp_path / "rep.json").read_text())
    assert rep["frames"] == 2 and not rep["flagged"]
    assert "resid med" in res.stdout


def test_bop_visibility_rule_and_occluder(gen, tmp_path):
    """A measured surface more than --visib-delta in front of the model is an occluder: not labelled."""
    src = make_bop(gen, tmp_path / "bop", depth_scale=1.0)
    im = src / "000002" / "depth" / "000003.png"
    d = cv2.imread(str(im), cv2.IMREAD_UNCHANGED)
    meta = next(gen_frames(gen))[0]
    label = next(gen_frames(gen))[3]
    oid = meta["objects"][0]
    ys, xs = np.nonzero(label == oid)
    y0, x0 = int(np.median(ys)), int(np.median(xs))
    box = (slice(y0 - 3, y0 + 3), slice(x0 - 3, x0 + 3))
    assert (label[box] == oid).all()
    d[box] = d[box] - 40                       # a thin occluder 40 mm in front of the object
    cv2.imwrite(str(im), d)
    out = tmp_path / "imp"
    synth("import", "bop", src, "--out", out)
    lab = cv2.imread(str(out / "data/bop_synthetic_000002/data/00000_label.png"), cv2.IMREAD_UNCHANGED)
    assert (lab[box] == 0).all()               # occluded pixels are not labelled
    assert label_iou(lab, label, oid) > 0.95   # the rest is
    out2 = tmp_path / "imp2"                   # a tolerance larger than the occluder keeps them
    synth("import", "bop", src, "--out", out2, "--visib-delta", "50")
    lab2 = cv2.imread(str(out2 / "data/bop_synthetic_000002/data/00000_label.png"), cv2.IMREAD_UNCHANGED)
    assert (lab2[box] == oid).all()


def test_bop_bad_input_is_one_line(gen, tmp_path):
    src = make_bop(gen, tmp_path / "bop")
    one = synth("import", "bop", src, "--out", tmp_path / "one", "--frames", "1:2")      # the second image only
    assert "imported 1 frames" in one.stdout
    m = json.loads((tmp_path / "one/data/bop_synthetic_000002/data/00000_meta.json").read_text())
    assert m["source"]["im_id"] == 8
    r = synth("import", "bop", src, "--out", tmp_path / "o", "--frames", "x", check=False)
    assert r.returncode == 2 and "--frames" in r.stderr
    gt = src / "000002" / "scene_gt.json"
    gt.write_text(gt.read_text()[:-5])
    r = synth("import", "bop", src, "--out", tmp_path / "o", check=False)
    assert r.returncode == 2 and "scene_gt.json: not valid JSON" in r.stderr and "Traceback" not in r.stderr
    r = synth("import", "bop", tmp_path / "nothing", "--out", tmp_path / "o", check=False)
    assert r.returncode == 2 and "nothing: BOP source folder not found" in r.stderr
    assert not (tmp_path / "o").exists()


def make_ycbv(gen: Path, root: Path, factor_depth: float = 10000.0) -> Path:
    """YCB-Video-style frames: -color/-depth/-label PNGs, -meta.mat with 3x4xN poses,
    1-based cls_indexes, intrinsic_matrix, factor_depth; models/NAME/{textured.obj, points.xyz}."""
    names = names_of(gen)
    (root / "image_sets").mkdir(parents=True)
    (root / "image_sets" / "classes.txt").write_text("".join(n + "\n" for n in names))
    for n in names:
        d = root / "models" / n
        d.mkdir(parents=True)
        for f in (gen / "objects" / n).iterdir():
            shutil.copy(f, d / ("textured.obj" if f.name == f"{n}.obj" else f.name))
    vid = root / "data" / "0048"
    vid.mkdir(parents=True)
    for k, (meta, color, depth, label) in enumerate(gen_frames(gen)):
        stem = f"{k + 1:06d}"
        ids = meta["objects"]
        poses = np.stack([np.array(meta["object_poses"][str(i)])[:3, :4] for i in ids], -1)
        savemat(vid / f"{stem}-meta.mat", {"poses": poses, "cls_indexes": np.array(ids, np.float64).reshape(-1, 1),
                                           "intrinsic_matrix": np.array(meta["intrinsic"]),
                                           "factor_depth": np.array([[factor_depth]])})
        cv2.imwrite(str(vid / f"{stem}-color.png"), color)
        cv2.imwrite(str(vid / f"{stem}-depth.png"), np.rint(depth * factor_depth / 1000).astype(np.uint16))
        cv2.imwrite(str(vid / f"{stem}-label.png"), label.astype(np.uint8))
    return root


def test_ycbv_import(gen, tmp_path):
    src = make_ycbv(gen, tmp_path / "YCB_Video_Dataset")
    out = tmp_path / "imported"
    res = synth("import", "ycbv", src, "--out", out)
    assert "imported 2 frames (ycbv)" in res.stdout
    truth = list(gen_frames(gen))
    got = list(read_dataset(out))
    assert [f["line"] for f in got] == ["ycbv_0048/data/00000", "ycbv_0048/data/00001"]
    assert not any(f["synthetic"] for f in got)
    for (meta, _, depth, label), fr in zip(truth, got):
        assert (fr["depth"] == depth).all()                   # raw / factor_depth metres -> mm
        assert (fr["label"] == label).all()                   # the source's label image, ids kept
        for o in fr["objects"]:
            T = np.array(meta["object_poses"][str(o["id"])])
            assert np.abs(o["t"] - T[:3, 3]).max() < 1e-9 and np.abs(o["R"] - T[:3, :3]).max() < 1e-9
            assert o["name"] == names_of(gen)[o["id"] - 1]    # 1-based class index
            assert cloud_to_model_mm(o) < 1.5
    m = json.loads((out / "data/ycbv_0048/data/00000_meta.json").read_text())
    assert m["source"]["cls_indexes"] == truth[0][0]["objects"] and m["source"]["factor_depth"] == 10000.0
    for q in m["quality"].values():
        assert q["label_iou"] >= 0.99 and q["residual_median_mm"] <= 1.0
    assert synth("check", out, check=False).returncode == 0


def test_icp_refine_recovers_perturbed_poses(gen_free, tmp_path):
    """Poses perturbed by 1 cm / 3 deg come back to within 2 mm / 0.5 deg with --refine icp;
    a correction above the bound is not applied and is reported."""
    rng = np.random.default_rng(5)
    truth = {(k, oid): np.array(meta["object_poses"][str(oid)])
             for k, (meta, *_rest) in enumerate(gen_frames(gen_free)) for oid in meta["objects"]}
    bad = {key: perturb(T, rng) for key, T in truth.items()}
    src = make_bop(gen_free, tmp_path / "bop", poses=bad)
    out = tmp_path / "refined"
    res = synth("import", "bop", src, "--out", out, "--refine", "icp")
    errs, cut = [], []
    for k, fr in enumerate(read_dataset(out)):
        q = json.loads((out / f"data/bop_synthetic_000002/data/{k:05d}_meta.json").read_text())["quality"]
        for o in fr["objects"]:
            T = truth[(k, o["id"])]
            dt = np.linalg.norm(o["t"] - T[:3, 3]) * 1000
            dr = np.degrees(Rotation.from_matrix(o["R"] @ T[:3, :3].T).magnitude())
            m = o["mask"]
            at_border = bool(m[0].any() or m[-1].any() or m[:, 0].any() or m[:, -1].any())
            assert q[str(o["id"])].get("at_border", False) == at_border          # reported per object
            (cut if at_border else errs).append((dt, dr))
    errs = np.array(errs)
    print("ICP residual errors (mm, deg):", errs.round(3).tolist(), "cut by the border:", np.round(cut, 3).tolist())
    # an object cut by the image border can slide out of view unseen by depth: reported, not asserted
    assert len(errs) >= 4
    assert errs[:, 0].max() < 2.0 and errs[:, 1].max() < 0.5, errs
    # bound: a 5 mm limit rejects the ~10 mm corrections, and says so
    out2 = tmp_path / "bounded"
    res = synth("import", "bop", src, "--out", out2, "--refine", "icp", "--icp-max-mm", "5")
    m = json.loads((out2 / "data/bop_synthetic_000002/data/00000_meta.json").read_text())
    rejected = 0
    for oid, q in m["quality"].items():
        assert q["icp"]["applied"] is (q["icp"]["translation_mm"] <= 5 and q["icp"]["rotation_deg"] <= 5)
        if not q["icp"]["applied"] and oid in m["object_poses"]:
            assert np.allclose(np.array(m["object_poses"][oid]), bad[(0, int(oid))], atol=1e-9)   # kept as annotated
            rejected += 1
    assert rejected >= 1 and "ICP rej" in res.stdout


def test_capture_import_recovers_offset_and_poses(tmp_path):
    """A rendered orbit written as a DTTD-style capture: camera (rig) poses in a mocap CSV at
    120 Hz (frames at 15 Hz), a known time offset of 23.7 ms, noise, a rig-to-camera extrinsic,
    mm and wxyz and microseconds as declared in the manifest. The import recovers the offset to
    within one mocap sample and every object pose to within 2 mm / 0.5 deg."""
    from synth.pipeline import load_library
    from synth.sampling.frame import FrameSampler
    from synth.sampling.rng import scene_rng
    from synth.sampling.views import orbit_view
    from synth.spec import load_spec

    spec_path = write_spec(tmp_path / "orbit.yaml", {
        "dataset": {"name": "orb", "scenes": 1, "frames_per_scene": 8},
        "objects": [{"assets": ASYMMETRIC, "count": [2, 3]}],
        "camera_motion": {"mode": "orbit", "distance": [0.7, 0.8], "height": [0.35, 0.45], "sweep_deg": 20}})
    gen = tmp_path / "gen"
    synth("generate", spec_path, "--out", gen, "--quiet", "--workers", "1")
    spec = load_spec(spec_path)
    sampler = FrameSampler(spec, load_library(spec, "orbit.yaml"), "orbit.yaml")
    target = sampler.scene(0).target

    def T_world_cam(f: float) -> np.ndarray:
        return orbit_view(spec.camera_motion, target, f, 8, scene_rng(spec.dataset.seed, 0, "camera"))

    metas = [json.loads((gen / f"data/orb_synthetic_00000/data/{f:05d}_meta.json").read_text()) for f in range(8)]
    assert np.allclose(T_world_cam(3), metas[3]["camera_pose"], atol=1e-12)      # the continuous path
    T_world_obj = {}
    for m in metas:
        for oid in m["objects"]:
            T_world_obj[int(oid)] = np.array(m["camera_pose"]) @ np.array(m["object_poses"][str(oid)])

    cap = tmp_path / "capture"
    (cap / "color").mkdir(parents=True)
    (cap / "depth").mkdir()
    fps, rate, offset, t0 = 15.0, 120.0, 0.0237, 1.0
    rows = ["frame,timestamp_us"]
    for f in range(8):
        shutil.copy(gen / f"data/orb_synthetic_00000/data/{f:05d}_color.jpg", cap / "color" / f"{100 + f:06d}.jpg")
        shutil.copy(gen / f"data/orb_synthetic_00000/data/{f:05d}_depth.png", cap / "depth" / f"{100 + f:06d}.png")
        rows.append(f"{100 + f},{round((t0 + f / fps) * 1e6)}")
    (cap / "frames.csv").write_text("\n".join(rows) + "\n")
    T_rig_cam = np.eye(4)
    T_rig_cam[:3, :3] = Rotation.from_euler("xyz", [8, -5, 90], degrees=True).as_matrix()
    T_rig_cam[:3, 3] = [0.04, -0.03, 0.02]
    rng = np.random.default_rng(3)
    lines = ["time,x_mm,y_mm,z_mm,qw,qx,qy,qz"]
    for k in range(int(0.6 * rate), int(1.8 * rate)):
        tau = k / rate                                    # mocap clock = frame clock + offset
        T = T_world_cam((tau - offset - t0) * fps) @ np.linalg.inv(T_rig_cam)
        q = (Rotation.from_rotvec(np.radians(0.02) * rng.normal(size=3)) * Rotation.from_matrix(T[:3, :3])).as_quat()
        x = T[:3, 3] * 1000 + rng.normal(0, 0.2, 3)
        lines.append(f"{tau:.6f}," + ",".join(f"{v:.4f}" for v in x) + f",{q[3]:.8f},{q[0]:.8f},{q[1]:.8f},{q[2]:.8f}")
    (cap / "mocap.csv").write_text("\n".join(lines) + "\n")
    for oid in T_world_obj:
        name = metas[0]["object_names"][str(oid)] if str(oid) in metas[0]["object_names"] else \
            next(m["object_names"][str(oid)] for m in metas if str(oid) in m["object_names"])
        shutil.copytree(gen / "objects" / name, cap / "models" / name)
    K = np.array(metas[0]["intrinsic"])
    manifest = {
        "version": 1, "scene": "kitchen_0001",
        "camera": {"name": "az_camera1", "intrinsic": K.tolist(), "distortion": metas[0]["distortion"]},
        "frames": {"list": "frames.csv", "color": "color/{frame:06d}.jpg", "depth": "depth/{frame:06d}.png",
                   "depth_unit_mm": 1.0, "time_unit": "us"},
        "mocap": {"file": "mocap.csv", "time_unit": "s", "translation_unit": "mm", "quaternion_order": "wxyz"},
        "rig_to_camera": T_rig_cam.tolist(),
        "estimate_time_offset": {"range": [-0.05, 0.08], "step": 0.004},
        "objects": [{"id": oid, "name": next(m["object_names"][str(oid)] for m in metas if str(oid) in m["object_names"]),
                     "T_world_obj": T.tolist()} for oid, T in sorted(T_world_obj.items())],
        "models": "models"}
    (cap / "capture.yaml").write_text(yaml.safe_dump(manifest, sort_keys=False))
    out = tmp_path / "imported"
    res = synth("import", "capture", cap, "--out", out, "--report", tmp_path / "rep.json")
    rep = json.loads((tmp_path / "rep.json").read_text())
    print(res.stdout)
    assert abs(rep["time_offset"] - offset) < 1 / rate, rep["time_offset"]
    assert rep["time_offset_from"] == "estimated"
    got = list(read_dataset(out))
    assert len(got) == 8 and {f["scene_meta"]["camera"] for f in got} == {"az_camera1"}
    assert got[0]["line"] == "kitchen_0001/data/00000" and len(got[0]["distortion"]) == 8
    worst = (0.0, 0.0)
    for f, fr in enumerate(got):
        assert sorted(o["id"] for o in fr["objects"]) == metas[f]["objects"]
        for o in fr["objects"]:
            T = np.array(metas[f]["object_poses"][str(o["id"])])
            dt = np.linalg.norm(o["t"] - T[:3, 3]) * 1000
            dr = np.degrees(Rotation.from_matrix(o["R"] @ T[:3, :3].T).magnitude())
            worst = (max(worst[0], dt), max(worst[1], dr))
            assert cloud_to_model_mm(o) < 3.0
    print("capture: offset error ms", (rep["time_offset"] - offset) * 1000, "worst pose error mm/deg", worst)
    assert worst[0] < 2.0 and worst[1] < 0.5, worst
    m = json.loads((out / "data/kitchen_0001/data/00003_meta.json").read_text())
    assert m["source"]["format"] == "capture" and m["source"]["file"] == "color/000103.jpg"
    assert synth("check", out, check=False).returncode == 0


def test_round_trip_through_the_bop_exporter(gen, tmp_path):
    """A generated set exported by `synth export bop` and imported back: the same poses (1e-6 m)
    and labels (IoU >= 0.99), depth to the millimetre."""
    bop = tmp_path / "bop"
    synth("export", "bop", gen, "--out", bop, "--quiet")
    out = tmp_path / "back"
    synth("import", "bop", bop / "train_pbr", "--out", out)
    truth = list(gen_frames(gen))
    got = list(read_dataset(out))
    assert len(got) == len(truth) == 2 and all(f["synthetic"] for f in got)
    for (meta, _, depth, label), fr in zip(truth, got):
        assert (fr["depth"] == depth).all()
        assert sorted(o["id"] for o in fr["objects"]) == meta["objects"]
        for o in fr["objects"]:
            T = np.array(meta["object_poses"][str(o["id"])])
            assert np.abs(o["t"] - T[:3, 3]).max() < 1e-6 and np.abs(o["R"] - T[:3, :3]).max() < 1e-6
            assert label_iou(fr["label"], label, o["id"]) >= 0.99
    m = json.loads(next((out / "data").glob("*/data/00000_meta.json")).read_text())
    assert all(q["mask_iou"] >= 0.99 for q in m["quality"].values())   # the exporter's mask_visib
    assert synth("check", out, check=False).returncode == 0


def test_outlier_frame_is_flagged(gen, tmp_path):
    """An annotation 4 cm off in one frame stands out in the closing table."""
    poses = {(k, oid): np.array(meta["object_poses"][str(oid)]) for k, (meta, *_r) in enumerate(gen_frames(gen))
             for oid in meta["objects"]}
    k, oid = sorted(poses)[-1]
    poses[(k, oid)] = poses[(k, oid)].copy()
    poses[(k, oid)][:3, 3] += [0.04, 0.0, 0.0]
    src = make_bop(gen, tmp_path / "bop", poses=poses)
    res = synth("import", "bop", src, "--out", tmp_path / "o")
    flags = [line for line in res.stdout.splitlines() if "FLAG" in line]
    assert len(flags) == 1 and f"/{k:05d} object {oid}:" in flags[0], res.stdout


def test_capture_manifest_errors_are_one_line(tmp_path):
    cap = tmp_path / "cap"
    cap.mkdir()
    (cap / "capture.yaml").write_text("version: 1\ncamera: {intrinsic: [[1, 0], [0, 1]]}\n")
    r = synth("import", "capture", cap, "--out", tmp_path / "o", check=False)
    assert r.returncode == 2 and "capture.yaml: camera.intrinsic: must be a 3x3 matrix" in r.stderr
    assert "Traceback" not in r.stderr and not (tmp_path / "o").exists()


def test_import_resumes_and_refuses_other_content(gen, tmp_path):
    src = make_bop(gen, tmp_path / "bop")
    out = tmp_path / "o"
    synth("import", "bop", src, "--out", out)
    meta = out / "data/bop_synthetic_000002/data/00001_meta.json"
    first = meta.read_bytes()
    meta.unlink()                                    # as if killed before the last frame completed
    m0 = (out / "data/bop_synthetic_000002/data/00000_meta.json").stat().st_mtime_ns
    res = synth("import", "bop", src, "--out", out)
    assert meta.read_bytes() == first                # redone identically
    assert (out / "data/bop_synthetic_000002/data/00000_meta.json").stat().st_mtime_ns == m0   # kept
    assert "imported 2 frames" in res.stdout and "resid med" in res.stdout
    r = synth("import", "bop", src, "--out", out, "--visib-delta", "30", check=False)
    assert r.returncode == 2 and "different" in r.stderr
