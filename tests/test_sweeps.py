"""Domain-randomisation sweeps: variants along chosen fields, each a dataset of its own."""

from __future__ import annotations

import json

import cv2
import numpy as np

from conftest import synth, write_spec
from synth.dataset import DTTDReader


def overview_rows(img) -> int:
    """Rows of an overview sheet: each ends in a 2 px white line across its label panel."""
    col = img[:, 2, :].min(axis=1) == 255
    return int(col.sum()) // 2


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
    # the manifest: counts, timings, summary statistics per variant; a sheet per variant, one overview
    for v in index:
        assert v["frames"] == {"complete": 2, "written": 2, "skipped": 0, "quarantined": 0}
        assert v["timing"]["render_s"] > 0 and v["timing"]["wall_s"] >= v["timing"]["render_s"]
        sm = v["summary"]
        assert sm["frames"] == 2 and sm["visibility"]["instances"] >= 2 and 0.9 < sm["depth_validity"] <= 1.0
        assert len(sm["colour"]["objects_mean"]) == 3
        sheet = cv2.imread(str(tmp_path / "out" / v["sheet"]))
        assert sheet is not None and sheet.shape[1] == 3 * 320          # 2 frames on a 3-column sheet
    dark = [v["summary"]["colour"]["background_mean"] for v in index if v["values"]["lighting.preset"] == "dark"]
    normal = [v["summary"]["colour"]["background_mean"] for v in index if v["values"]["lighting.preset"] == "normal"]
    assert np.mean(normal) > 2 * np.mean(dark)
    ov = cv2.imread(str(tmp_path / "out" / "overview.png"))
    assert overview_rows(ov) == 4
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


RANDOM = {"mode": "random", "variants": 6, "seed": 5,
          "axes": {"lighting.intensity": [0.3, 3.0],
                   "materials.hue_jitter": {"choices": [0, 0.02, 0.05]},
                   "camera_motion.elevation_deg": {"choices": [[30, 40], [40, 50], [50, 60]]},
                   "materials.roughness": {"log_uniform": [0.1, 0.9]}},
          "zip": [["materials.hue_jitter", "camera_motion.elevation_deg"]]}


def _files(root):
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*"))
            if p.is_file() and "/data/" in p.as_posix() and p.parent.name == "data"}


def test_random_sweep_same_seed_same_frames(tmp_path):
    from synth.spec import load_spec
    from synth.spec.sweeps import expand
    tiny = {"dataset": {"scenes": 1, "frames_per_scene": 1}, "camera": {"resolution": [96, 54]}, "sweep": RANDOM}
    spec = write_spec(tmp_path / "r.yaml", tiny)
    assert "sweep of 6 variants" in synth("validate", spec).stdout
    variants = expand(load_spec(spec), "r.yaml")
    vals = [v for _, v, _ in variants]
    assert len(vals) == 6 and len({v["lighting.intensity"] for v in vals}) == 6
    for v in vals:
        assert 0.3 <= v["lighting.intensity"] <= 3.0 and 0.1 <= v["materials.roughness"] <= 0.9
        # zipped: hue_jitter and elevation move together (the same draw picks the same index)
        assert [0, 0.02, 0.05].index(v["materials.hue_jitter"]) == \
            [[30, 40], [40, 50], [50, 60]].index(v["camera_motion.elevation_deg"])
    assert vals == [v for _, v, _ in expand(load_spec(spec), "r.yaml")]      # same seed, same draws
    other = write_spec(tmp_path / "o.yaml", {**tiny, "sweep": {**RANDOM, "seed": 6}})
    assert [v for _, v, _ in expand(load_spec(other), "o.yaml")] != vals
    for out in ("a", "b"):
        synth("generate", spec, "--out", tmp_path / out, "--quiet", "--workers", "1")
    index = json.loads((tmp_path / "a" / "sweep.json").read_text())["variants"]
    assert [v["values"] for v in index] == vals
    a, b = _files(tmp_path / "a"), _files(tmp_path / "b")
    assert len(a) >= 6 * 4 and a == b                                   # byte-identical frames on rerun
    colours = {k: v for k, v in a.items() if k.endswith("_color.jpg")}
    assert len(set(colours.values())) == 6                              # and the variants differ
    ov = cv2.imread(str(tmp_path / "a" / "overview.png"))
    assert overview_rows(ov) == 6
    assert (tmp_path / "a" / "overview.png").read_bytes() == (tmp_path / "b" / "overview.png").read_bytes()
    assert len(list((tmp_path / "a" / "sheets").glob("*.png"))) == 6


def test_bad_random_axes(tmp_path):
    base = {"dataset": {"scenes": 1, "frames_per_scene": 1}}
    R0 = {"mode": "random", "variants": 6, "seed": 5}
    for sweep, msg in (
            ({**R0, "axes": {"materials.hue_jitter": [0.0, 0.9]}}, "materials.hue_jitter"),
            ({**R0, "axes": {"materials.nope": [0, 1]}}, "sweep.materials.nope: no such field"),
            ({**R0, "axes": {"lighting.intensity": [3, 1]}}, "sweep: axes.lighting.intensity: range [3, 1] has lo > hi"),
            ({**R0, "axes": {"lighting.intensity": {"log_uniform": [0, 1]}}}, "log_uniform needs lo > 0"),
            ({**RANDOM, "variants": 0}, "sweep: variants: must be an integer in 1..1000"),
            ({**RANDOM, "zip": [["lighting.intensity", "nope.x"]]}, "sweep: zip: 'nope.x' is not one of the axes"),
            ({"mode": "grid", "axes": {"lighting.preset": ["dim", "dark"], "materials.hue_jitter": [0]},
              "zip": [["lighting.preset", "materials.hue_jitter"]]}, "need the same number of values")):
        spec = write_spec(tmp_path / "b.yaml", {**base, "sweep": sweep})
        p = synth("generate", spec, "--out", tmp_path / "o", check=False)
        assert p.returncode == 2 and msg in p.stderr and p.stderr.count("\n") == 1, (msg, p.stderr)
        assert not (tmp_path / "o").exists()
    # the variant is named: hue_jitter 0.9 is out of bounds (le 0.5) in some variant
    spec = write_spec(tmp_path / "b.yaml", {**base, "sweep": {**R0, "axes": {"materials.hue_jitter": [0.0, 0.9]}}})
    p = synth("validate", spec, check=False)
    assert p.returncode == 2 and "(in sweep variant " in p.stderr and ": materials.hue_jitter=" in p.stderr, p.stderr


def test_zipped_grid(tmp_path):
    from synth.spec import load_spec
    from synth.spec.sweeps import expand
    spec = write_spec(tmp_path / "z.yaml", {"sweep": {
        "mode": "grid", "axes": {"lighting.preset": ["normal", "dim", "dark"], "materials.hue_jitter": [0, 0.02, 0.05],
                                 "materials.roughness": [0.2, 0.8]},
        "zip": [["lighting.preset", "materials.hue_jitter"]]}})
    vals = [v for _, v, _ in expand(load_spec(spec), "z.yaml")]
    assert vals[:3] == [{"lighting.preset": "normal", "materials.hue_jitter": 0, "materials.roughness": 0.2},
                        {"lighting.preset": "normal", "materials.hue_jitter": 0, "materials.roughness": 0.8},
                        {"lighting.preset": "dim", "materials.hue_jitter": 0.02, "materials.roughness": 0.2}]
    assert len(vals) == 6


def test_killed_sweep_resumes(tmp_path):
    import os
    import signal
    import subprocess
    import sys
    import time
    from conftest import REPO
    # 18 frames a variant, so that variant 1 is still rendering when its first frame appears
    over = {"dataset": {"scenes": 6, "frames_per_scene": 3}, "camera": {"resolution": [96, 54]},
            "sweep": {"mode": "random", "variants": 3, "seed": 2, "axes": {"lighting.intensity": [0.5, 2.0]}}}
    spec = write_spec(tmp_path / "k.yaml", over)
    synth("generate", spec, "--out", tmp_path / "ref", "--quiet", "--workers", "1")
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-m", "synth.cli", "generate", str(spec), "--out", str(out), "--quiet",
                             "--workers", "1"], cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    end = time.time() + 300
    while time.time() < end and not list(out.glob("001_*/data/*/data/*_meta.json")):
        time.sleep(0.02)
    os.killpg(proc.pid, signal.SIGKILL)          # coordinator and workers, mid-variant 1
    proc.wait()
    st = json.loads(synth("status", out, "--json").stdout)
    states = [v["state"] for v in st["variants"]]
    assert states[0] == "done" and states[1] in ("killed", "running") and states[2] == "pending", states
    assert st["complete"] == 1 and st["variants"][0]["done"] == 18
    p = synth("generate", spec, "--out", out, "--quiet", "--workers", "1")
    lines = [ln for ln in p.stdout.splitlines() if ln.startswith("synth: wrote")]
    assert len(lines) == 3 and "wrote 0 frames (18 already complete)" in lines[0]    # variant 0 kept
    assert "(0 already complete)" in lines[2]                                       # variant 2 rendered now
    assert _files(out) == _files(tmp_path / "ref") and len(_files(out)) >= 3 * 18 * 4
    st = json.loads(synth("status", out, "--json").stdout)
    assert st["complete"] == 3 and [v["done"] for v in st["variants"]] == [18, 18, 18]
    index = json.loads((out / "sweep.json").read_text())["variants"]
    assert [v["frames"]["complete"] for v in index] == [18, 18, 18]
    assert overview_rows(cv2.imread(str(out / "overview.png"))) == 3
