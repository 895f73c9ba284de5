"""`synth export bop` and `synth export coco` on a real small generated dataset.

The BOP export is read back by a reader written here from the format document
(shared/reference/bop-format.md), not with the writer's code: file names, JSON keys, units.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from conftest import synth, write_spec

DIST8 = 8


# --- a BOP reader, from the format document ---------------------------------------------------

def read_json(p: Path):
    return json.loads(p.read_text())


def read_bop(root: Path, split: str) -> dict:
    """Everything of a BOP dataset: camera, models info, per scene per image the gt and images."""
    out = {"camera": read_json(root / "camera.json"), "models_info": read_json(root / "models" / "models_info.json"),
           "scenes": {}}
    for sdir in sorted((root / split).iterdir()):
        assert sdir.is_dir() and len(sdir.name) == 6 and sdir.name.isdigit(), sdir
        cams = read_json(sdir / "scene_camera.json")
        gts = read_json(sdir / "scene_gt.json")
        infos = read_json(sdir / "scene_gt_info.json")
        coco = read_json(sdir / "scene_gt_coco.json")
        assert set(cams) == set(gts) == set(infos)
        images = {}
        for im_key in sorted(gts, key=int):
            im = int(im_key)
            rgb = sdir / "rgb" / f"{im:06d}.jpg"
            if not rgb.is_file():
                rgb = sdir / "rgb" / f"{im:06d}.png"
            depth = cv2.imread(str(sdir / "depth" / f"{im:06d}.png"), cv2.IMREAD_UNCHANGED)
            assert depth is not None and depth.dtype == np.uint16
            colour = cv2.imread(str(rgb), cv2.IMREAD_COLOR)
            assert colour is not None
            c = cams[im_key]
            K = np.array(c["cam_K"], float).reshape(3, 3)
            gt = []
            assert len(gts[im_key]) == len(infos[im_key])
            for gt_id, (g, inf) in enumerate(zip(gts[im_key], infos[im_key])):
                m = cv2.imread(str(sdir / "mask" / f"{im:06d}_{gt_id:06d}.png"), cv2.IMREAD_UNCHANGED)
                mv = cv2.imread(str(sdir / "mask_visib" / f"{im:06d}_{gt_id:06d}.png"), cv2.IMREAD_UNCHANGED)
                assert m is not None and mv is not None
                assert set(np.unique(m)) <= {0, 255} and set(np.unique(mv)) <= {0, 255}
                T = np.eye(4)
                T[:3, :3] = np.array(g["cam_R_m2c"], float).reshape(3, 3)
                T[:3, 3] = np.array(g["cam_t_m2c"], float) / 1000.0      # mm -> m
                gt.append({"obj_id": int(g["obj_id"]), "T": T, "info": inf, "mask": m > 0, "mask_visib": mv > 0})
            images[im] = {"K": K, "depth_mm": depth.astype(np.float64) * c["depth_scale"], "rgb": colour,
                          "cam": c, "gt": gt}
        out["scenes"][int(sdir.name)] = {"images": images, "coco": coco, "dir": sdir}
    return out


def project(pts_m: np.ndarray, T: np.ndarray, K: np.ndarray, dist=None) -> np.ndarray:
    rvec, _ = cv2.Rodrigues(T[:3, :3])
    uv, _ = cv2.projectPoints(pts_m, rvec, T[:3, 3], K, np.asarray(dist, float) if dist else None)
    return uv.reshape(-1, 2)


def load_bop_model_points(root: Path, obj_id: int, n: int = 20000) -> np.ndarray:
    import trimesh
    mesh = trimesh.load(root / "models" / f"obj_{obj_id:06d}.ply", force="mesh", process=False)
    pts, _ = trimesh.sample.sample_surface(mesh, n, seed=0)
    return np.asarray(pts) / 1000.0                                         # mm -> m


def reprojection_checks(root: Path, g: dict, K, dist=None):
    """Model points under the gt pose land on the amodal mask and cover the visible mask."""
    pts = load_bop_model_points(root, g["obj_id"])
    uv = np.rint(project(pts, g["T"], K, dist)).astype(int)
    H, W = g["mask"].shape
    ok = (uv[:, 0] >= 0) & (uv[:, 0] < W) & (uv[:, 1] >= 0) & (uv[:, 1] < H)
    hit = np.zeros((H, W), np.uint8)
    hit[uv[ok, 1], uv[ok, 0]] = 1
    hit = cv2.dilate(hit, np.ones((3, 3), np.uint8)).astype(bool)
    am = cv2.dilate(g["mask"].astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    if g["mask_visib"].sum() >= 30:
        assert hit[g["mask_visib"]].mean() >= 0.99, "projected model does not cover the visible mask"
    if ok.sum() >= 30:
        assert am[uv[ok, 1], uv[ok, 0]].mean() >= 0.99, "projected model falls outside the amodal mask"


# --- fixtures ---------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("exp")
    spec = write_spec(d / "spec.yaml", {"outputs": {"visibility": True, "amodal_masks": True}})
    synth("generate", spec, "--out", d / "ds", "--workers", "1", "--quiet")
    return d / "ds"


def layout_frames(ds: Path):
    return [(sc.name, int(p.name[:5])) for sc in sorted((ds / "data").iterdir())
            for p in sorted((sc / "data").glob("*_meta.json"))]


def frame_files(ds: Path, scene: str, f: int):
    d = ds / "data" / scene / "data"
    meta = json.loads((d / f"{f:05d}_meta.json").read_text())
    label = cv2.imread(str(d / f"{f:05d}_label.png"), cv2.IMREAD_UNCHANGED)
    depth = cv2.imread(str(d / f"{f:05d}_depth.png"), cv2.IMREAD_UNCHANGED)
    amodal = {i: cv2.imread(str(d / f"{f:05d}_amodal_{i}.png"), cv2.IMREAD_UNCHANGED) > 0
              for i in meta["objects"] if (d / f"{f:05d}_amodal_{i}.png").is_file()}
    return meta, label, depth, amodal


def check_keep_distortion_export(ds: Path, bop: Path, chunk: int, reference_amodal: Path):
    b = read_bop(bop, "train_pbr")
    frames = layout_frames(ds)
    n_images = sum(len(s["images"]) for s in b["scenes"].values())
    assert n_images == len(frames) == 6
    assert sorted(b["scenes"]) == list(range((len(frames) + chunk - 1) // chunk))
    checked = 0
    for g_index, (scene, f) in enumerate(frames):
        sid, im = divmod(g_index, chunk)
        img = b["scenes"][sid]["images"][im]
        meta, label, depth, _ = frame_files(ds, scene, f)
        _, _, _, amodal = frame_files(reference_amodal, scene, f)
        assert np.array_equal(img["depth_mm"], depth.astype(np.float64))        # mm, unchanged
        np.testing.assert_allclose(img["K"], np.array(meta["intrinsic"]), atol=1e-9)
        assert img["cam"]["cam_dist_coeffs"] == pytest.approx(meta["distortion"])
        assert [g["obj_id"] for g in img["gt"]] == sorted(meta["objects"])
        if "camera_pose" in meta:                                               # world -> camera, mm
            T_wc = np.array(meta["camera_pose"])
            R = np.array(img["cam"]["cam_R_w2c"]).reshape(3, 3)
            np.testing.assert_allclose(R, T_wc[:3, :3].T, atol=1e-9)
            np.testing.assert_allclose(np.array(img["cam"]["cam_t_w2c"]), -T_wc[:3, :3].T @ T_wc[:3, 3] * 1000,
                                       atol=1e-6)
        for g in img["gt"]:
            oid = g["obj_id"]
            np.testing.assert_allclose(g["T"], np.array(meta["object_poses"][str(oid)]), atol=1e-9)
            assert np.array_equal(g["mask_visib"], label == oid)                 # pixel for pixel
            assert np.array_equal(g["mask"], amodal[oid])                        # the amodal pass
            inf = g["info"]
            assert inf["px_count_visib"] == int(g["mask_visib"].sum())
            assert inf["px_count_all"] == int(g["mask"].sum())
            assert inf["px_count_valid"] == int((g["mask"] & (depth > 0)).sum())
            assert inf["visib_fract"] == pytest.approx(g["mask_visib"].sum() / g["mask"].sum(), abs=1e-12)
            assert 0.0 < inf["visib_fract"] <= 1.0
            ys, xs = np.nonzero(g["mask_visib"])
            assert inf["bbox_visib"] == [xs.min(), ys.min(), xs.max() - xs.min() + 1, ys.max() - ys.min() + 1]
            reprojection_checks(bop, g, img["K"], meta["distortion"])
            checked += 1
    assert checked >= 12
    return b


def test_bop_export_keep_distortion_matches_label_and_amodal_pass(dataset, tmp_path):
    bop = tmp_path / "bop"
    synth("export", "bop", dataset, "--out", bop, "--keep-distortion", "--chunk", "4", "--quiet")
    b = check_keep_distortion_export(dataset, bop, 4, dataset)
    assert len(b["scenes"][0]["images"]) == 4 and len(b["scenes"][1]["images"]) == 2
    # camera.json and models
    cam = b["camera"]
    assert {"fx", "fy", "cx", "cy", "width", "height", "depth_scale"} <= set(cam) and cam["depth_scale"] == 1.0
    assert (cam["width"], cam["height"]) == (320, 180)
    import trimesh
    classes = (dataset / "classes.txt").read_text().split()
    assert sorted(int(k) for k in b["models_info"]) == list(range(1, len(classes) + 1))
    for oid, info in b["models_info"].items():
        mesh = trimesh.load(bop / "models" / f"obj_{int(oid):06d}.ply", process=False)
        v = np.asarray(mesh.vertices)
        assert mesh.vertex_normals.shape == v.shape
        lo, hi = v.min(0), v.max(0)
        np.testing.assert_allclose([info["min_x"], info["min_y"], info["min_z"]], lo, atol=1e-3)
        np.testing.assert_allclose([info["size_x"], info["size_y"], info["size_z"]], hi - lo, atol=1e-3)
        d = np.sqrt(((v[:, None] - v[None]) ** 2).sum(-1)).max() if len(v) < 4000 else None
        if d is not None:
            assert info["diameter"] == pytest.approx(d, abs=1e-3)
        # millimetres: the layout's model in metres x 1000, same origin
        name = classes[int(oid) - 1]
        src = trimesh.load(dataset / "objects" / name / f"{name}.obj", force="mesh", process=False)
        np.testing.assert_allclose(lo, np.asarray(src.vertices).min(0) * 1000, atol=1e-2)
        layout_info = json.loads((dataset / "objects" / name / "model_info.json").read_text())
        if layout_info.get("symmetry") == "cylinder":
            (s,) = info["symmetries_continuous"]
            ax = int(np.argmax(np.abs(s["axis"])))
            other = [k for k in range(3) if k != ax]
            size = [info["size_x"], info["size_y"], info["size_z"]]
            assert size[other[0]] == pytest.approx(size[other[1]], rel=0.02)
        elif layout_info.get("symmetry") == "box":
            assert len(info["symmetries_discrete"]) == 3
            for m in info["symmetries_discrete"]:
                M = np.array(m).reshape(4, 4)
                np.testing.assert_allclose(M[:3, :3] @ M[:3, :3].T, np.eye(3), atol=1e-9)
        else:
            assert "symmetries_continuous" not in info and "symmetries_discrete" not in info
    tex = (bop / "models" / "obj_000001.ply").read_bytes()[:400]
    assert b"comment TextureFile obj_000001.png" in tex and (bop / "models" / "obj_000001.png").is_file()
    # the scene's COCO file: RLE of the visible masks
    from pycocotools import mask as mask_utils
    for s in b["scenes"].values():
        for a in s["coco"]["annotations"]:
            img = s["images"][a["image_id"]]
            g = [g for g in img["gt"] if g["obj_id"] == a["category_id"]][0]
            assert np.array_equal(mask_utils.decode(a["segmentation"]).astype(bool), g["mask_visib"])


def test_bop_export_renders_missing_amodal_masks_exactly(dataset, tmp_path):
    """A dataset without amodal files (as an imported capture): the exporter renders them from
    the models at the poses, and gets the pipeline's own amodal pass pixel for pixel."""
    bare = tmp_path / "bare"
    shutil.copytree(dataset, bare, ignore=shutil.ignore_patterns("*_amodal_*.png"))
    assert not list(bare.rglob("*_amodal_*"))
    bop = tmp_path / "bop"
    out = synth("export", "bop", bare, "--out", bop, "--keep-distortion", "--chunk", "1000", "--quiet")
    assert "amodal masks rendered for 6 frames" in out.stdout
    check_keep_distortion_export(bare, bop, 1000, dataset)


def test_bop_export_undistorted(dataset, tmp_path):
    bop = tmp_path / "bop"
    synth("export", "bop", dataset, "--out", bop, "--quiet")
    b = read_bop(bop, "train_pbr")
    assert "dist_coeffs" not in b["camera"]
    readme = (bop / "README.md").read_text()
    assert "undistorted" in readme
    frames = layout_frames(dataset)
    sdir = b["scenes"][0]["dir"]
    valid_img = cv2.imread(str(sdir / "valid_region.png"), cv2.IMREAD_UNCHANGED) > 0
    for im, (scene, f) in enumerate(frames):
        img = b["scenes"][0]["images"][im]
        meta, label, depth, amodal = frame_files(dataset, scene, f)
        assert "cam_dist_coeffs" not in img["cam"]
        K = np.array(meta["intrinsic"], float)
        H, W = label.shape
        # the documented resampling: nearest source pixel of cv2's undistortion map onto the same K
        mx, my = cv2.initUndistortRectifyMap(K, np.array(meta["distortion"]), None, K, (W, H), cv2.CV_32FC1)
        valid = (mx >= 0) & (mx <= W - 1) & (my >= 0) & (my <= H - 1)
        assert np.array_equal(valid, valid_img)
        iy = np.clip(np.rint(my).astype(int), 0, H - 1)
        ix = np.clip(np.rint(mx).astype(int), 0, W - 1)
        assert np.array_equal(img["depth_mm"], np.where(valid, depth[iy, ix], 0))
        for g in img["gt"]:
            oid = g["obj_id"]
            assert np.array_equal(g["mask_visib"], (label[iy, ix] == oid) & valid)
            assert np.array_equal(g["mask"], amodal[oid][iy, ix] & valid)
            assert g["info"]["visib_fract"] == pytest.approx(g["mask_visib"].sum() / g["mask"].sum(), abs=1e-12)
            reprojection_checks(bop, g, img["K"], None)                      # pinhole now
        deep = cv2.erode((~valid).astype(np.uint8), np.ones((17, 17), np.uint8)).astype(bool)
        assert (~valid).sum() > 0 and (img["rgb"][deep] <= 2).all()   # black (JPEG rings at the edge)


def test_bop_export_workers_write_the_same_bytes(dataset, tmp_path):
    synth("export", "bop", dataset, "--out", tmp_path / "one", "--chunk", "4", "--quiet")
    synth("export", "bop", dataset, "--out", tmp_path / "two", "--chunk", "4", "--workers", "2", "--quiet")
    files = sorted(p.relative_to(tmp_path / "one") for p in (tmp_path / "one").rglob("*") if p.is_file())
    assert files == sorted(p.relative_to(tmp_path / "two") for p in (tmp_path / "two").rglob("*") if p.is_file())
    assert len(files) > 60
    for f in files:
        if f.name == "synth_export.json" or f.name == "README.md":
            continue
        assert (tmp_path / "one" / f).read_bytes() == (tmp_path / "two" / f).read_bytes(), f


def test_export_bad_input_is_one_line_and_leaves_nothing(dataset, tmp_path):
    p = synth("export", "bop", tmp_path / "nothing", "--out", tmp_path / "o", check=False)
    assert p.returncode == 2 and "Traceback" not in p.stderr and len(p.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "o").exists()
    busy = tmp_path / "busy"
    busy.mkdir()
    (busy / "x").write_text("x")
    p = synth("export", "bop", dataset, "--out", busy, check=False)
    assert p.returncode == 2 and "not an empty folder" in p.stderr and "Traceback" not in p.stderr
    assert sorted(x.name for x in busy.iterdir()) == ["x"]
    assert not [x for x in tmp_path.iterdir() if ".partial" in x.name]


def test_coco_export_rle_decodes_to_visible_masks(dataset, tmp_path):
    from pycocotools import mask as mask_utils
    out = tmp_path / "coco.json"
    synth("export", "coco", dataset, "--out", out, "--amodal", "--quiet")
    doc = json.loads(out.read_text())
    classes = (dataset / "classes.txt").read_text().split()
    assert [c["id"] for c in doc["categories"]] == list(range(1, len(classes) + 1))
    assert [c["name"] for c in doc["categories"]] == classes
    assert len({i["id"] for i in doc["images"]}) == len(doc["images"]) == 6
    assert len({a["id"] for a in doc["annotations"]}) == len(doc["annotations"])
    images = {i["id"]: i for i in doc["images"]}
    n = 0
    for a in doc["annotations"]:
        img = images[a["image_id"]]
        assert (dataset / img["file_name"]).is_file()
        stem = img["file_name"][:-len("_color.jpg")]
        label = cv2.imread(str(dataset / f"{stem}_label.png"), cv2.IMREAD_UNCHANGED)
        m = mask_utils.decode(a["segmentation"]).astype(bool)
        assert m.shape == (img["height"], img["width"])
        assert np.array_equal(m, label == a["category_id"])
        assert a["area"] == int(m.sum()) and a["iscrowd"] == 0
        ys, xs = np.nonzero(m)
        assert a["bbox"] == [xs.min(), ys.min(), xs.max() - xs.min() + 1, ys.max() - ys.min() + 1]
        amodal = cv2.imread(str(dataset / f"{stem}_amodal_{a['category_id']}.png"), cv2.IMREAD_UNCHANGED) > 0
        assert np.array_equal(mask_utils.decode(a["segmentation_amodal"]).astype(bool), amodal)
        n += 1
    assert n >= 12
