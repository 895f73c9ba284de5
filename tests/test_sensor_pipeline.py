"""The Azure Kinect model end to end in `synth generate`: a DTTD loader still recovers the
geometry from the noisy, colour-aligned depth (synth.dataset.checks), and spec errors in the
sensor's parameters come back as one line naming the field."""

from __future__ import annotations

import json

import numpy as np
import pytest

from conftest import synth, write_spec
from synth.dataset import DTTDReader
from synth.dataset.checks import check_frame


@pytest.fixture(scope="module")
def kinect_run(tmp_path_factory):
    d = tmp_path_factory.mktemp("kinect")
    spec = write_spec(d / "k.yaml", {
        "camera": {"resolution": [1280, 720]},
        "sensor": "azure_kinect_nfov_unbinned",
        "dataset": {"scenes": 1, "frames_per_scene": 2, "test_fraction": 0.0},
        "camera_motion": {"mode": "random_views", "distance": [0.95, 1.05], "elevation_deg": [30, 50]},
        "objects": [{"assets": "all", "count": [3, 4]}],
    })
    synth("generate", spec, "--out", d / "out", "--workers", "1", "--quiet")
    return DTTDReader(d / "out"), d / "out"


def test_dttd_geometry_check_holds_with_noisy_depth(kinect_run):
    r, root = kinect_run
    checked = 0
    for sc in r.scenes():
        for f in r.frames(sc):
            fr = r.read(sc, f)
            depth = fr["depth"]
            assert depth.dtype == np.uint16 and depth.shape == (720, 1280)
            assert (depth == 0).mean() > 0.1          # outside the NFOV hexagon, shadows, invalid pixels
            meta = json.loads((root / "data" / sc / "data" / f"{f:05d}_meta.json").read_text())
            assert meta.get("sensor", {}).get("model") == "azure_kinect_nfov_unbinned" or "sensor" not in meta
            for oid, res in check_frame(r, sc, f).items():
                if res["pixels"] < 200:
                    continue
                assert res["median_mm"] <= 3.0, (sc, f, oid, res)
                checked += 1
    assert checked >= 3


def test_sensor_param_errors_in_a_spec(tmp_path):
    spec = write_spec(tmp_path / "bad.yaml", {"sensor": {"name": "azure_kinect_wfov_binned",
                                                         "params": {"sigma_1m_mm": -1}}})
    p = synth("validate", spec, check=False)
    assert p.returncode == 2
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and "sensor.params.sigma_1m_mm: input should be greater than 0, got -1" in lines[0], p.stderr
    spec = write_spec(tmp_path / "bad2.yaml", {"sensor": {"name": "azure_kinect_nfov_unbinned",
                                                          "params": {"no_such": 1}}})
    p = synth("validate", spec, check=False)
    assert p.returncode == 2 and "sensor.params.no_such: unknown field" in p.stderr


def test_per_object_reflectivity_reaches_the_depth_sensor(tmp_path):
    """`objects[].reflectivity_ir` sets the 850 nm reflectivity the ToF model sees: a near-black
    object at ~1 m returns too little signal and loses its depth, a bright one keeps it."""
    import cv2

    from synth.assets import AssetLibrary
    from synth.render import create_renderer
    from synth.sampling.frame import FrameSampler
    from synth.sensors import create_sensor
    from synth.pipeline import sense
    from synth.calibrate.report import clean_frame
    from synth.spec.load import load_spec
    base = {"camera": {"resolution": [640, 360]}, "dataset": {"scenes": 1, "frames_per_scene": 1},
            "placement": {"mode": "tabletop"}, "background": {"walls_probability": 0.0},
            "camera_motion": {"mode": "random_views", "distance": [1.0, 1.0], "elevation_deg": [40, 40]}}
    lib = AssetLibrary.load()
    sensor = create_sensor("azure_kinect_nfov_unbinned")
    r = create_renderer("raster")
    try:
        valid = {}
        for refl in (0.003, 0.9):
            spec = load_spec(write_spec(tmp_path / f"r{refl}.yaml", base | {"objects": [
                {"assets": ["cheez-it_box", "cereal_box"], "count": 2, "reflectivity_ir": refl}]}))
            scene = FrameSampler(spec, lib, "r.yaml").frame(0, 0)
            assert {o.material.reflectivity_ir for o in scene.objects} == {refl}
            clean = clean_frame(scene, r)
            out = sense(sensor, scene, clean, r, np.random.default_rng(0), np.random.default_rng(1))
            obj = cv2.erode((clean.ids > 0).astype(np.uint8), np.ones((9, 9), np.uint8)).astype(bool)
            assert obj.sum() > 500
            valid[refl] = float((out.depth_mm[obj] > 0).mean())
        assert valid[0.003] < 0.05 and valid[0.9] > 0.9, valid
    finally:
        r.close()
    bad = write_spec(tmp_path / "bad.yaml", base | {"objects": [{"assets": "all", "count": 1, "reflectivity_ir": 1.5}]})
    p = synth("validate", bad, check=False)
    assert p.returncode == 2 and "objects[0].reflectivity_ir" in p.stderr and "[0, 1]" in p.stderr, p.stderr
    two = write_spec(tmp_path / "two.yaml", base | {"objects": [
        {"assets": ["mustard"], "count": 1, "reflectivity_ir": 0.2},
        {"assets": ["mustard", "spam_can"], "count": 1, "reflectivity_ir": 0.8}]})
    p = synth("validate", two, check=False)
    assert p.returncode == 2 and "objects[1].reflectivity_ir: asset 'mustard' already has [0.2, 0.2]" in p.stderr, p.stderr


def test_asset_and_background_reflectivity_reach_the_depth_sensor(tmp_path):
    """An asset's own 850 nm value (``reflectivity_ir`` in its model_info.json) and the spec's
    ``background.reflectivity_ir`` (table / floor / walls) set what the ToF model sees."""
    import shutil

    import cv2

    from synth.assets import AssetLibrary
    from synth.assets.registry import BUNDLED
    from synth.errors import SynthError
    from synth.render import create_renderer
    from synth.render.base import render_views
    from synth.sampling.frame import FrameSampler
    from synth.sensors import create_sensor
    from synth.calibrate.report import clean_frame
    from synth.spec.load import load_spec
    root = tmp_path / "lib"
    (root / "objects").mkdir(parents=True)
    (root / "classes.txt").write_text("cereal_box\n")
    shutil.copytree(BUNDLED / "objects" / "cereal_box", root / "objects" / "cereal_box")
    info_path = root / "objects" / "cereal_box" / "model_info.json"
    info = json.loads(info_path.read_text())
    base = {"camera": {"resolution": [640, 360]}, "dataset": {"scenes": 1, "frames_per_scene": 1},
            "placement": {"mode": "tabletop"}, "objects": [{"assets": ["cereal_box"], "count": 1}],
            "camera_motion": {"mode": "random_views", "distance": [1.0, 1.0], "elevation_deg": [40, 40]}}
    sensor = create_sensor("azure_kinect_nfov_unbinned")
    r = create_renderer("raster")
    try:
        def run(refl_obj, bg):
            info_path.write_text(json.dumps(info | {"reflectivity_ir": refl_obj}))
            spec = load_spec(write_spec(tmp_path / "s.yaml", base | {"background": {
                "walls_probability": 0.0, "reflectivity_ir": {"table": bg, "floor": bg}}}))
            scene = FrameSampler(spec, AssetLibrary.load(root), "s.yaml").frame(0, 0)
            assert {o.material.reflectivity_ir for o in scene.objects} == {refl_obj}
            assert {sf.material.reflectivity_ir for sf in scene.surfaces} == {bg}
            clean = clean_frame(scene, r)
            out = sensor.simulate(scene, clean, render_views(r, scene, sensor.views(scene)), np.random.default_rng(0),
                                  np.random.default_rng(1))
            obj = cv2.erode((clean.ids > 0).astype(np.uint8), np.ones((9, 9), np.uint8)).astype(bool)
            table = cv2.erode(((clean.ids == 0) & (clean.depth > 0)).astype(np.uint8), np.ones((9, 9), np.uint8)).astype(bool)
            assert obj.sum() > 300 and table.sum() > 3000
            return float((out.depth_mm[obj] > 0).mean()), float((out.depth_mm[table] > 0).mean())
        dark_obj, bright_bg = run(0.003, 0.9)
        bright_obj, dark_bg = run(0.9, 0.003)
        # (background pixels include the SDK transform's occlusion shadows and grazing far table)
        assert dark_obj < 0.05 and bright_obj > 0.9 and dark_bg < 0.05 and bright_bg > 0.6
        info_path.write_text(json.dumps(info | {"reflectivity_ir": 1.7}))
        spec = load_spec(write_spec(tmp_path / "s.yaml", base))
        with pytest.raises(SynthError, match=r"model_info.json: reflectivity_ir: must be a number in \[0, 1\]"):
            FrameSampler(spec, AssetLibrary.load(root), "s.yaml")
    finally:
        r.close()
