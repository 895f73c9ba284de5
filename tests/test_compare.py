"""`synth compare`: the same statistics on two datasets; a ToF-modelled set against a clean one
must show what the sensor model does (invalid depth, an edge band, plane noise), in numbers."""

from __future__ import annotations

import json

import cv2

from conftest import synth, write_spec


def test_compare_tof_against_clean(tmp_path):
    spec = write_spec(tmp_path / "c.yaml", {"dataset": {"scenes": 1, "frames_per_scene": 2}})
    synth("generate", spec, "--out", tmp_path / "clean", "--quiet", "--workers", "1")
    synth("generate", spec, "--out", tmp_path / "tof", "--quiet", "--workers", "1",
          "--sensor", "azure_kinect_nfov_unbinned")
    res = synth("compare", tmp_path / "tof", tmp_path / "clean", "--out", tmp_path / "rep")
    rep = json.loads((tmp_path / "rep" / "report.json").read_text())
    real, syn = rep["real"], rep["synthetic"]
    assert real["frames"] == syn["frames"] == 2
    assert syn["depth_validity"]["overall"] == 1.0                      # clean depth on every object pixel
    assert 0.5 < real["depth_validity"]["overall"] < 0.99              # the ToF model drops some
    assert syn["edge_band"]["width_px"] < 0.05 < 0.3 < real["edge_band"]["width_px"]
    assert syn["plane_noise"]["median_mm"] < 0.6                       # mm quantisation only (~0.29 mm)
    assert real["plane_noise"]["median_mm"] > 2 * syn["plane_noise"]["median_mm"]
    assert real["plane_noise"]["patches"] > 100 and syn["plane_noise"]["patches"] > 100
    # same scenes, same poses: pose and visibility statistics agree exactly
    assert real["poses"] == syn["poses"] and real["visibility"] == syn["visibility"]
    assert set(real["depth_validity"]["by_object"]) == set(syn["depth_validity"]["by_object"])
    assert abs(sum(real["colour"]["luminance_hist_objects"]) - 1) < 1e-3
    png = cv2.imread(str(tmp_path / "rep" / "compare.png"))
    assert png is not None and png.shape[0] > 500 and png.shape[1] > 1000
    assert "plane noise (median)" in res.stdout
    bad = synth("compare", tmp_path / "nope", tmp_path / "clean", "--out", tmp_path / "rep2", check=False)
    assert bad.returncode == 2 and "nope" in bad.stderr and "Traceback" not in bad.stderr
