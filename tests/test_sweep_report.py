"""synth sweep-report: a sweep's variants ranked by distance to a real dataset's statistics."""

from __future__ import annotations

import json

import cv2

from conftest import synth, write_spec

NOISY = {"dataset": {"scenes": 1, "frames_per_scene": 2, "seed": 3},
         "camera": {"resolution": [160, 90]},
         "sensor": {"name": "iphone_lidar", "params": {"sigma_mm": 1.5, "sigma_per_m_mm": 0,
                                                       "depth_width": 160, "depth_height": 90}}}


def test_noise_sweep_ranks_the_known_noise_first(tmp_path):
    # the "real" data: rendered with a known noise scale (1.5 mm) and other scenes (another seed)
    real = write_spec(tmp_path / "real.yaml", NOISY)
    synth("generate", real, "--out", tmp_path / "real", "--quiet", "--workers", "1")
    sweep = write_spec(tmp_path / "sw.yaml", {**NOISY, "dataset": {**NOISY["dataset"], "seed": 4},
                                              "sweep": {"sensor.params.sigma_mm": [0.5, 4.0, 1.5]}})
    synth("generate", sweep, "--out", tmp_path / "sw", "--quiet", "--workers", "1")
    p = synth("sweep-report", tmp_path / "sw", "--real", tmp_path / "real")
    assert "closest 002_sigma_mm=1.5" in p.stdout
    rep = json.loads((tmp_path / "sw" / "report" / "report.json").read_text())
    assert rep["ranking"][0] == "002_sigma_mm=1.5" and rep["ranking"][1] == "000_sigma_mm=0.5"
    by = {v["values"]["sensor.params.sigma_mm"]: v for v in rep["variants"]}
    # per statistic: the plane noise is what the variants differ in, measured near the scale
    assert abs(by[1.5]["statistics"]["plane_noise_mm"] - rep["real_statistics"]["plane_noise_mm"]) < 0.3
    assert by[1.5]["distance"]["plane_noise_mm"] < 0.2 < by[0.5]["distance"]["plane_noise_mm"] \
        < by[4.0]["distance"]["plane_noise_mm"]
    assert by[1.5]["combined"] < by[0.5]["combined"] < by[4.0]["combined"]
    # the combined is the documented mean of the per-statistic distances
    d = [x for x in by[4.0]["distance"].values() if x is not None]
    assert abs(by[4.0]["combined"] - sum(d) / len(d)) < 1e-12
    img = cv2.imread(str(tmp_path / "sw" / "report" / "report.png"))
    assert img is not None and img.shape[0] > 300 and img.shape[1] > 600
    # one statistic only
    p = synth("sweep-report", tmp_path / "sw", "--real", tmp_path / "real", "--stats", "plane_noise_mm",
              "--out", tmp_path / "rep2")
    rep2 = json.loads((tmp_path / "rep2" / "report.json").read_text())
    assert rep2["ranking"] == ["002_sigma_mm=1.5", "000_sigma_mm=0.5", "001_sigma_mm=4.0"]
    # bad input: one line, exit 2
    for args, msg in (((tmp_path / "real", "--real", tmp_path / "real"), "not a sweep folder"),
                      ((tmp_path / "sw", "--real", tmp_path / "nope"), "--real:"),
                      ((tmp_path / "sw", "--real", tmp_path / "real", "--stats", "colour"), "--stats: unknown")):
        p = synth("sweep-report", *args, check=False)
        assert p.returncode == 2 and msg in p.stderr and p.stderr.count("\n") == 1, p.stderr
