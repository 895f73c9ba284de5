"""The unified (DTTD) layout, byte for byte where it matters, and the shared writer."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import yaml

from conftest import synth, write_spec
from synth.dataset import DTTDReader, DTTDWriter, FrameRecord
from synth.dataset.layout import encode_png


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    d = tmp_path_factory.mktemp("layout")
    spec = write_spec(d / "lay.yaml", {"outputs": {"amodal_masks": True}, "dataset": {"scenes": 4, "test_fraction": 0.25}})
    synth("generate", spec, "--out", d / "out", "--quiet")
    return d / "out"


def test_root_files(demo):
    classes = (demo / "classes.txt").read_text().splitlines()
    assert classes[:3] == ["mac_cheese", "tomato_can", "cereal_box"] and len(classes) == 10
    train = (demo / "train_data_list.txt").read_text().split()
    test = (demo / "test_data_list.txt").read_text().split()
    assert len(train) == 9 and len(test) == 3                      # split by scene: 1 of 4 scenes
    assert {x.split("/")[0] for x in test} == {"t_synthetic_00003"}
    assert all(x.count("/") == 2 and x.split("/")[1] == "data" and len(x.split("/")[2]) == 5 for x in train + test)
    for name in classes:
        d = demo / "objects" / name
        pts = np.loadtxt(d / "points.xyz")
        assert pts.shape == (50000, 3)
        info = json.loads((d / "model_info.json").read_text())
        assert abs(np.ptp(pts, axis=0) - np.array(info["extents"])).max() < 0.003   # metres, centred
        assert (d / f"{name}.obj").is_file() and (d / f"{name}.mtl").is_file() and (d / f"{name}.png").is_file()
    assert len((demo / "cameras" / "azure_kinect_720p" / "distortion.txt").read_text().split()) == 8


def test_scene_and_frame_files(demo):
    r = DTTDReader(demo)
    for sc in r.scenes():
        sm = yaml.safe_load((demo / "data" / sc / "scene_meta.yaml").read_text())
        assert sm["cam_scale"] == 0.001 and sm["camera"] == "azure_kinect_720p" and sm["num_frames"] == 3
        seen = set()
        for f in range(3):
            stem = demo / "data" / sc / "data" / f"{f:05d}"
            meta = json.loads(stem.with_name(f"{f:05d}_meta.json").read_text())
            assert list(meta)[:4] == ["objects", "object_poses", "intrinsic", "distortion"]
            label = cv2.imread(str(stem.with_name(f"{f:05d}_label.png")), cv2.IMREAD_UNCHANGED)
            depth = cv2.imread(str(stem.with_name(f"{f:05d}_depth.png")), cv2.IMREAD_UNCHANGED)
            color = cv2.imread(str(stem.with_name(f"{f:05d}_color.jpg")), cv2.IMREAD_UNCHANGED)
            assert label.dtype == np.uint16 and depth.dtype == np.uint16 and color.dtype == np.uint8
            assert color.shape == (180, 320, 3)
            present = sorted(int(i) for i in np.unique(label) if i)
            assert meta["objects"] == present                      # ids present in the label image
            assert sorted(map(int, meta["object_poses"])) == present
            for i in present:
                T = np.array(meta["object_poses"][str(i)])
                assert T.shape == (4, 4) and np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-9)
                assert 0.3 < T[2, 3] < 1.5                         # metres in front of the camera
                vis = meta["visibility"][str(i)]
                assert vis["visible_pixels"] == int((label == i).sum())
                assert 0 < vis["visible_fraction"] <= 1
                amodal = cv2.imread(str(stem.with_name(f"{f:05d}_amodal_{i}.png")), cv2.IMREAD_UNCHANGED)
                assert ((label == i) <= (amodal > 0)).mean() > 0.999  # visible is inside amodal
                x, y, w, h = meta["bbox_visible"][str(i)]
                ys, xs = np.nonzero(label == i)
                assert (x, y, x + w - 1, y + h - 1) == (xs.min(), ys.min(), xs.max(), ys.max())
            # depth wherever there is an object, and where the background geometry is
            assert (depth[label > 0] > 0).all()
            assert meta["seed"] == {"spec_seed": 11, "scene": int(sc[-5:]), "frame": f}
            seen |= set(present)
        assert sm["objects"] == sorted(seen)


def test_writer_takes_a_real_capture_record(tmp_path):
    """A real annotated capture (any source) goes through the same writer unchanged."""
    w = DTTDWriter(tmp_path / "real", jpeg_quality=95)
    w.claim({"content": "real-capture-import"})
    w.write_classes(["mustard"])
    rng = np.random.default_rng(0)
    yy, xx = np.mgrid[0:72, 0:128]
    color = np.stack([xx * 2, yy * 3, 255 - xx], -1).astype(np.uint8)
    depth = rng.integers(600, 1400, (72, 128)).astype(np.uint16)
    label = np.zeros((72, 128), np.uint16)
    label[20:40, 30:60] = 1
    T = np.eye(4)
    T[:3, 3] = [0.01, -0.02, 0.9]
    K = np.array([[100.0, 0, 64], [0, 100.0, 36], [0, 0, 1]])
    rec = FrameRecord("az_capture_0001", 0, color, depth, label, {1: T}, K, [0.1, -0.2, 0.0, 0.0, 0.05, 0, 0, 0],
                      extra={"source": "mocap"})
    w.write_frame(rec)
    w.write_scene_meta("az_capture_0001", "az_camera1", 1, [1])
    r = DTTDReader(tmp_path / "real")
    fr = r.read("az_capture_0001", 0)
    assert (fr["depth"] == depth).all() and (fr["label"] == label).all()
    assert fr["meta"]["objects"] == [1] and fr["meta"]["source"] == "mocap"
    assert np.allclose(fr["meta"]["object_poses"]["1"], T) and fr["scene_meta"]["camera"] == "az_camera1"
    assert np.abs(fr["color"].astype(int) - color).mean() < 2  # JPEG q95 of a smooth image


def test_png_encoder_is_standard_and_lossless():
    from PIL import Image
    import io
    rng = np.random.default_rng(1)
    for img in (rng.integers(0, 65535, (37, 53)).astype(np.uint16), rng.integers(0, 3, (20, 7)).astype(np.uint8)):
        for sparse in (False, True):
            data = encode_png(img, sparse)
            assert (np.array(Image.open(io.BytesIO(data))) == img).all()
            assert (cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED) == img).all()


def test_info_command(demo):
    p = synth("info", demo)
    assert "12 frames in 4 scenes (train 9, test 3)" in p.stdout
    info = json.loads(synth("info", demo, "--json").stdout)
    assert info["resolution"] == [320, 180] and len(info["distortion"]) == 8
    assert sum(o["frames"] for o in info["objects"]) >= 12 * 3


def test_scaled_model_keeps_vertex_colours_and_texture(tmp_path):
    """objects/<name>/ of a scaled model: the same mesh scaled, per-vertex colours and the
    texture (coordinates, material, image) kept; model info scaled with it, poses included."""
    import trimesh
    from synth.assets import AssetLibrary
    from synth.assets.mesh import load_mesh
    v = np.array([[0, 0, 0], [0.1, 0, 0], [0.1, 0.1, 0], [0, 0.1, 0.05]], float)
    cols = np.array([[255, 0, 0, 255], [0, 255, 0, 255], [0, 0, 255, 255], [9, 90, 200, 255]], np.uint8)
    trimesh.Trimesh(v, [[0, 1, 2], [0, 2, 3], [0, 3, 1], [1, 3, 2]], vertex_colors=cols,
                    process=False).export(tmp_path / "painted.obj")
    w = DTTDWriter(tmp_path / "out")
    w.write_object("painted", tmp_path / "painted.obj", None, None, scale=2.0)
    back = trimesh.load(tmp_path / "out" / "objects" / "painted" / "painted.obj", process=False)
    assert np.allclose(back.vertices, 2 * v) and np.array_equal(back.visual.vertex_colors, cols)
    tin = AssetLibrary.load().resolve("tomato_can", "test")
    w.write_object(tin.name, tin.mesh_path, tin.points_path, tin.info, scale=1.1)
    d = tmp_path / "out" / "objects" / "tomato_can"
    a, b = load_mesh(tin.mesh_path, 1.1), load_mesh(d / "tomato_can.obj")
    assert np.array_equal(a.vertices, b.vertices) and np.array_equal(a.uv, b.uv)
    assert np.array_equal(a.texture, b.texture)
    info = json.loads((d / "model_info.json").read_text())
    assert info["scale_applied"] == 1.1 and info["extents"] == pytest.approx([e * 1.1 for e in tin.info.extents])
    assert info["stable_poses"][0]["T"][2][3] == pytest.approx(tin.info.stable_poses[0].T[2, 3] * 1.1)


def test_a_model_without_points_gets_the_same_samples_everywhere(tmp_path):
    """An importer's model given as a mesh only (no points.xyz) used to crash (the surface sampler was
    called with the mesh as its vertices); the registry, the importers and the layout now all take
    the same samples, on the model's surface, in metres."""
    from pathlib import Path

    from synth.assets.mesh import MODEL_POINTS, load_mesh, model_points
    from synth.dataset.importers.common import SourceModel
    obj = Path(__file__).resolve().parents[1] / "assets/objects/mac_cheese/mac_cheese.obj"
    pts = SourceModel(id=1, name="mac_cheese", mesh_path=obj, scale=0.5).points()
    assert pts.shape == (MODEL_POINTS, 3)
    np.testing.assert_array_equal(pts, model_points(obj, 0.5))
    mesh = load_mesh(obj, 0.5)
    lo, hi = mesh.vertices.min(0), mesh.vertices.max(0)
    assert np.all(pts >= lo - 1e-6) and np.all(pts <= hi + 1e-6)
    assert np.allclose(pts.min(0), lo, atol=2e-3) and np.allclose(pts.max(0), hi, atol=2e-3)
