"""Domain-randomisation sweeps: variants along chosen fields, each a dataset of its own."""

from __future__ import annotations

import json


from conftest import synth, write_spec
from synth.dataset import DTTDReader


def test_sweep_renders_each_variant(tmp_path):
    spec = write_spec(tmp_path / "sw.yaml", {"dataset": {"scenes": 1, "frames_per_scene": 2},
                                             "sweep": {"lighting.preset": ["normal", "dark"],
                                                       "camera.resolution": [[160, 90], [192, 108]]}})
    assert "sweep of 4 variants" in synth("validate", spec).stdout
    synth("generate", spec, "--out", tmp_path / "out", "--quiet")
    index = json.loads((tmp_path / "out" / "sweep.json").read_text())["variants"]
    assert [v["values"] for v in index] == [
        {"lighting.preset": "normal", "camera.resolution": [160, 90]},
        {"lighting.preset": "normal", "camera.resolution": [192, 108]},
        {"lighting.preset": "dark", "camera.resolution": [160, 90]},
        {"lighting.preset": "dark", "camera.resolution": [192, 108]}]
    bright = {}
    for v in index:
        r = DTTDReader(tmp_path / "out" / v["folder"])
        fr = r.read(r.scenes()[0], 0)
        assert fr["color"].shape[1] == v["values"]["camera.resolution"][0]
        assert fr["meta"]["lighting"]["preset"] == v["values"]["lighting.preset"]
        bright[(v["values"]["lighting.preset"], fr["color"].shape[1])] = fr["color"].mean()
        poses = fr["meta"]["object_poses"]
        if v is index[0]:
            first = poses
        else:                                    # same seed: the variants differ only in what is swept
            assert poses == first
    assert bright[("normal", 160)] > 2 * bright[("dark", 160)]
    # rerun resumes every variant
    assert synth("generate", spec, "--out", tmp_path / "out", "--quiet").stdout.count("(2 already complete)") == 4


def test_bad_sweeps(tmp_path):
    for over, msg in (({"sweep": {"lighting.nope": [1]}}, "sweep.lighting.nope: no such field"),
                      ({"sweep": {"dataset.scenes": [1, 0]}}, "(in sweep variant 1: dataset.scenes=0)"),
                      ({"sweep": {"lighting.preset": []}}, "sweep: lighting.preset: needs at least one value")):
        spec = write_spec(tmp_path / "b.yaml", over)
        p = synth("generate", spec, "--out", tmp_path / "o", check=False)
        assert p.returncode == 2 and msg in p.stderr and p.stderr.count("\n") == 1, p.stderr
        assert not (tmp_path / "o").exists()
