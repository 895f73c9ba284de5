"""Geometry is asserted, not assumed: what a DTTD loader recovers from the written files.

Projecting each object's points.xyz with the written pose, intrinsic and distortion covers its
label pixels; back-projected depth (cv2.undistortPoints, then X = (u - cx) / fx * Z) lies on
the model surface.
"""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from conftest import synth, write_spec
from synth.dataset import DTTDReader
from synth.dataset.checks import check_frame
from synth.camera import AZURE_KINECT_720P, CameraModel, Distorter


@pytest.fixture(scope="module")
def full_res(tmp_path_factory):
    d = tmp_path_factory.mktemp("full")
    spec = write_spec(d / "full.yaml", {"camera": {"resolution": [1280, 720]},
                                        "dataset": {"scenes": 2, "frames_per_scene": 2},
                                        "objects": [{"assets": "all", "count": [4, 5]}]})
    synth("generate", spec, "--out", d / "out", "--workers", "2", "--quiet")
    return DTTDReader(d / "out")


def test_full_resolution_distorted_geometry(full_res):
    r = full_res
    checked = 0
    for sc in r.scenes():
        for f in r.frames(sc):
            fr = r.read(sc, f)
            assert fr["label"].shape == (720, 1280) and fr["label"].dtype == np.uint16
            assert fr["depth"].dtype == np.uint16 and fr["color"].shape == (720, 1280, 3)
            assert len(fr["meta"]["distortion"]) == 8
            assert np.allclose(fr["meta"]["intrinsic"], CameraModel(**AZURE_KINECT_720P).K)
            for oid, res in check_frame(r, sc, f).items():
                if res["pixels"] < 50:
                    continue
                assert res["coverage"] >= 0.99, (sc, f, oid, res)
                assert res["median_mm"] <= 1.0, (sc, f, oid, res)
                checked += 1
    assert checked >= 8


def test_pinhole_writes_empty_distortion_and_exact_geometry(tmp_path):
    spec = write_spec(tmp_path / "pin.yaml", {"camera": {"distortion": []}})
    synth("generate", spec, "--out", tmp_path / "out", "--workers", "1", "--quiet")
    r = DTTDReader(tmp_path / "out")
    sc = r.scenes()[0]
    meta = json.loads((tmp_path / "out" / "data" / sc / "data" / "00000_meta.json").read_text())
    assert meta["distortion"] == []
    for res in check_frame(r, sc, 0).values():
        if res["pixels"] >= 30:
            assert res["coverage"] >= 0.99 and res["median_mm"] <= 1.0, res


def test_distortion_ignored_would_be_wrong(full_res):
    """The control: a loader that ignored the 8 coefficients would be off by many pixels."""
    r = full_res
    sc = r.scenes()[0]
    fr = r.read(sc, 0)
    K = np.array(fr["meta"]["intrinsic"])
    pts = np.array([[5.0, 5.0], [1275.0, 715.0]]).reshape(-1, 1, 2)
    und = cv2.undistortPoints(pts, K, np.array(fr["meta"]["distortion"]), P=K).reshape(-1, 2)
    assert np.abs(und - pts.reshape(-1, 2)).max() > 10


def test_distortion_model_round_trip_and_remap_values():
    cam = CameraModel(**AZURE_KINECT_720P)
    rng = np.random.default_rng(0)
    x, y = rng.uniform(-1.0, 1.0, 5000), rng.uniform(-0.6, 0.6, 5000)
    xd, yd = cam.distort_normalized(x, y)
    xu, yu = cam.undistort_normalized(xd, yd)
    assert np.abs(xu - x).max() < 1e-10 and np.abs(yu - y).max() < 1e-10
    # agrees with OpenCV's projection
    P = np.stack([x, y, np.ones_like(x)], -1)
    uv, _ = cv2.projectPoints(P, np.zeros(3), np.zeros(3), cam.K, np.array(cam.distortion))
    assert np.abs(uv.reshape(-1, 2) - cam.project(P)).max() < 1e-6
    # nearest remap never invents values (ids and depths only move)
    d = Distorter(cam)
    src = rng.integers(0, 7, (d.source.height, d.source.width)).astype(np.uint16)
    out = d.nearest(src)
    assert out.shape == (720, 1280) and set(np.unique(out)) <= set(np.unique(src))
    # every output pixel samples inside the pinhole render
    dep = np.full((d.source.height, d.source.width), 1.0, np.float32)
    assert (d.nearest(dep) == 1.0).all()


def test_check_command_passes_and_catches_wrong_geometry(tmp_path, small_spec):
    out = tmp_path / "out"
    synth("generate", small_spec, "--out", out, "--quiet")
    p = synth("check", out, "--max-mm", "1.0")
    assert "label coverage by projected points.xyz min" in p.stdout and "FAIL" not in p.stdout
    # a frame whose poses are off by 5 mm sideways (what a bad annotation or a wrong axis does)
    meta_path = sorted(out.glob("data/*/data/00001_meta.json"))[0]
    meta = json.loads(meta_path.read_text())
    for T in meta["object_poses"].values():
        T[0][3] += 0.005
    meta_path.write_text(json.dumps(meta))
    p = synth("check", out, "--frames", "100", "--max-mm", "1.0", check=False)
    assert p.returncode == 1 and "FAIL" in p.stdout and meta_path.parent.parent.name in p.stdout
