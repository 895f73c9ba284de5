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
    assert len(lines) == 1 and "sensor.params.sigma_1m_mm: must be > 0" in lines[0], p.stderr
    spec = write_spec(tmp_path / "bad2.yaml", {"sensor": {"name": "azure_kinect_nfov_unbinned",
                                                          "params": {"no_such": 1}}})
    p = synth("validate", spec, check=False)
    assert p.returncode == 2 and "sensor.params.no_such: unknown parameter" in p.stderr
