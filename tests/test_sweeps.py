"""Domain-randomisation sweeps: variants along chosen fields, each a dataset of its own."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from conftest import synth, write_spec
from synth.dataset import DTTDReader

pytestmark = pytest.mark.slow      # sweeps rendered as farm jobs, Ray included: not in the everyday `-m "not slow"` set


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
    from synth.spec.load import expand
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
    from synth.spec.load import expand
    spec = write_spec(tmp_path / "z.yaml", {"sweep": {
        "mode": "grid", "axes": {"lighting.preset": ["normal", "dim", "dark"], "materials.hue_jitter": [0, 0.02, 0.05],
                                 "materials.roughness": [0.2, 0.8]},
        "zip": [["lighting.preset", "materials.hue_jitter"]]}})
    vals = [v for _, v, _ in expand(load_spec(spec), "z.yaml")]
    assert vals[:3] == [{"lighting.preset": "normal", "materials.hue_jitter": 0, "materials.roughness": 0.2},
                        {"lighting.preset": "normal", "materials.hue_jitter": 0, "materials.roughness": 0.8},
                        {"lighting.preset": "dim", "materials.hue_jitter": 0.02, "materials.roughness": 0.2}]
    assert len(vals) == 6


def _ledger(root, sql, args=()):
    import sqlite3
    con = sqlite3.connect(f"file:{root / 'synth_ledger.sqlite'}?mode=ro", uri=True, timeout=30)
    try:
        return con.execute(sql, args).fetchall()
    finally:
        con.close()


def _frame_count(root):
    return {v.name: len(list(v.glob("data/*/data/*_meta.json"))) for v in sorted(root.iterdir())
            if v.is_dir() and v.name[:3].isdigit()}


KILL = {"dataset": {"scenes": 6, "frames_per_scene": 3}, "camera": {"resolution": [96, 54]},
        "sweep": {"mode": "random", "variants": 3, "seed": 2, "axes": {"lighting.intensity": [0.5, 2.0]}}}


def test_killed_sweep_resumes(tmp_path):
    """All variants are one job: a SIGKILL of the whole process group leaves several variants partly
    done; a rerun resumes them all together, byte-identical. (In the killed run a task of variant 0
    fails and waits for its retry while the shared workers go on with variant 1, so variant 0 is
    still incomplete when variant 1's first frames appear.)"""
    import os
    import signal
    import subprocess
    import sys
    import time
    from conftest import REPO
    spec = write_spec(tmp_path / "k.yaml", KILL)
    synth("generate", spec, "--out", tmp_path / "ref", "--quiet", "--workers", "2", "--batch", "2")
    out = tmp_path / "out"
    env = dict(os.environ, SYNTH_INJECT_FAULT="000:1:0")
    proc = subprocess.Popen([sys.executable, "-m", "synth.cli", "generate", str(spec), "--out", str(out), "--quiet",
                             "--workers", "2", "--batch", "2", "--max-attempts", "5"], cwd=REPO, env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    end = time.time() + 300
    while time.time() < end and not list(out.glob("001_*/data/*/data/*_meta.json")):
        time.sleep(0.02)
    os.killpg(proc.pid, signal.SIGKILL)          # coordinator and workers, in variant 1
    proc.wait()
    on_disk = list(_frame_count(out).values())
    assert len(on_disk) >= 2 and 0 < on_disk[0] <= 16 and 0 < on_disk[1] < 18, on_disk     # both partly done
    st = json.loads(synth("status", out, "--json").stdout)
    states = [v["state"] for v in st["variants"]]
    assert st["job"]["state"] == "killed" and states[:2] == ["killed", "killed"], states
    assert states[2] in ("killed", "pending"), states
    failed = _ledger(out, "SELECT t.variant, COUNT(*) FROM attempts a JOIN tasks t ON a.task = t.id WHERE "
                          "a.error LIKE '%injected fault at scene 1 frame 0%' GROUP BY t.variant")
    assert len(failed) == 1 and failed[0][0] == st["variants"][0]["variant"] and failed[0][1] >= 1
    for v, n in zip(st["variants"], on_disk + [0]):     # the ledger records a task's frames when it ends
        assert v["planned"] == 18 and v["done"] <= n
    text = synth("status", out).stdout
    assert "sweep of 3 variants" in text and "killed" in text and "/18 frames" in text
    p = synth("generate", spec, "--out", out, "--quiet", "--workers", "2", "--batch", "2")
    lines = [ln for ln in p.stdout.splitlines() if ln.startswith("synth: wrote")]
    assert len(lines) == 3
    kept = [int(ln.split("(")[1].split()[0]) for ln in lines]      # "(N already complete)", variant by variant
    assert sorted(kept) == sorted((on_disk + [0])[:3])
    assert _files(out) == _files(tmp_path / "ref") and len(_files(out)) >= 3 * 18 * 4
    st = json.loads(synth("status", out, "--json").stdout)
    assert st["complete"] == 3 and [v["done"] for v in st["variants"]] == [18, 18, 18]
    assert st["job"]["runs"] == 2 and st["job"]["state"] == "done"
    index = json.loads((out / "sweep.json").read_text())["variants"]
    assert [v["frames"]["complete"] for v in index] == [18, 18, 18]
    assert overview_rows(cv2.imread(str(out / "overview.png"))) == 3
    assert [p.name for p in out.rglob("synth_ledger*")] == ["synth_ledger.sqlite"]


def test_sweep_is_one_job_one_ledger_status_per_variant(tmp_path):
    """A 4-variant sweep: one ledger in the sweep's folder (none in the variants'), its rows per
    variant, one run, workers shared by the variants; status per variant, also of one variant's folder."""
    over = {"dataset": {"scenes": 2, "frames_per_scene": 2}, "camera": {"resolution": [96, 54]},
            "sweep": {"lighting.preset": ["normal", "dark"], "materials.hue_jitter": [0.0, 0.05]}}
    spec = write_spec(tmp_path / "one.yaml", over)
    out = tmp_path / "out"
    p = synth("generate", spec, "--out", out, "--workers", "2", "--batch", "1", "--quiet")
    assert p.stdout.count("synth: wrote 4 frames (0 already complete)") == 4
    assert [q.relative_to(out).as_posix() for q in out.rglob("synth_ledger*")] == ["synth_ledger.sqlite"]
    labels = [v["variant"] for v in json.loads((out / "sweep.json").read_text())["variants"]]
    assert len(labels) == 4
    assert _ledger(out, "SELECT variant, folder, planned, skipped, written, state FROM variants ORDER BY rowid") == \
        [(lb, lb, 4, 0, 4, "done") for lb in labels]
    assert _ledger(out, "SELECT variant, COUNT(*) FROM frames GROUP BY variant ORDER BY variant") == \
        [(lb, 4) for lb in labels]
    assert _ledger(out, "SELECT variant, COUNT(*), SUM(frames_done) FROM tasks GROUP BY variant ORDER BY variant") == \
        [(lb, 4, 4) for lb in labels]                                  # --batch 1: a task per frame
    assert _ledger(out, "SELECT COUNT(*), MIN(workers) FROM runs") == [(1, 2)]
    assert len(_ledger(out, "SELECT id FROM workers")) == 2             # one executor start for the whole sweep
    spans = _ledger(out, "SELECT worker, COUNT(DISTINCT variant) FROM tasks GROUP BY worker")
    assert len(spans) == 2 and max(n for _, n in spans) >= 2            # a worker renders several variants
    for lb in labels:                                                   # the ledger's checksums are the files' bytes
        import hashlib
        for scene, frame, files in _ledger(out, "SELECT scene, frame, files FROM frames WHERE variant=?", (lb,)):
            for name, h in json.loads(files).items():
                assert hashlib.sha256((out / lb / "data" / scene / "data" / name).read_bytes()).hexdigest() == h
        assert (out / lb / "synth_run.json").is_file() and (out / lb / "objects").is_dir()
        assert len((out / lb / "train_data_list.txt").read_text().split()) + \
            len((out / lb / "test_data_list.txt").read_text().split()) == 4
    st = json.loads(synth("status", out, "--json").stdout)
    assert st["complete"] == 4 and st["job"]["runs"] == 1 and st["job"]["workers"] == 2
    assert [(v["state"], v["done"], v["planned"], v["written"]) for v in st["variants"]] == [("done", 4, 4, 4)] * 4
    assert all(v["worker_s"] > 0 for v in st["variants"])
    text = synth("status", out).stdout
    assert text.count(": done 4/4 frames") == 4 and "one job: run 1 done (local, 2 workers" in text
    one = json.loads(synth("status", out / labels[2], "--json").stdout)   # a variant's folder: its part of the job
    assert one["variant"] == labels[2] and one["state"] == "done" and one["done"] == one["planned"] == 4
    assert one["frames_in_ledger"] == 4 and one["tasks"] == {"done": 4}
    assert "frames 4/4" in synth("status", out / labels[2]).stdout
    m = json.loads((out / "sweep.json").read_text())
    assert m["job"]["executor"] == "local" and m["job"]["workers"] == 2 and "worker_s" in m["timing_basis"]
    for v in m["variants"]:
        t = v["timing"]
        assert t["worker_s"] > 0 and t["render_s"] > 0 and t["wall_s"] >= t["render_s"] and t["workers"] == 2


def test_sweep_quarantine_names_the_variant(tmp_path):
    """A frame that always fails in variant 2 only: the sweep exits 1 naming that variant's task;
    the other variants are complete; status shows the variant failed; a rerun completes it."""
    over = {"dataset": {"scenes": 1, "frames_per_scene": 3}, "camera": {"resolution": [96, 54]},
            "sweep": {"lighting.intensity": [0.6, 1.0, 1.4]}}
    spec = write_spec(tmp_path / "q.yaml", over)
    out = tmp_path / "out"
    p = synth("generate", spec, "--out", out, "--workers", "2", "--batch", "1", "--max-attempts", "2", "--quiet",
              check=False, env={"SYNTH_INJECT_FAULT": "002:0:1"})
    assert p.returncode == 1 and "Traceback" not in p.stderr, p.stderr
    labels = [v["variant"] for v in json.loads((out / "sweep.json").read_text())["variants"]]
    assert "1 task(s) quarantined" in p.stderr and p.stderr.count("quarantined") == 1
    assert f"sweep variant {labels[2]}: t_synthetic_00000 frames 1-1 (2 attempts)" in p.stderr, p.stderr
    assert "injected fault at scene 0 frame 1" in p.stderr
    assert _frame_count(out) == {labels[0]: 3, labels[1]: 3, labels[2]: 2}
    index = {v["variant"]: v for v in json.loads((out / "sweep.json").read_text())["variants"]}
    assert [index[lb]["frames"]["quarantined"] for lb in labels] == [0, 0, 1]
    assert _ledger(out, "SELECT variant, state, attempts FROM tasks WHERE state != 'done'") == \
        [(labels[2], "quarantined", 2)]
    st = json.loads(synth("status", out, "--json").stdout)
    assert [v["state"] for v in st["variants"]] == ["done", "done", "failed"] and st["job"]["state"] == "failed"
    assert f"QUARANTINED t_synthetic_00000 frames 1-1 after 2 attempt(s)" in synth("status", out).stdout
    p = synth("generate", spec, "--out", out, "--workers", "2", "--quiet")        # the fault is gone
    assert p.stdout.count("synth: wrote 0 frames (3 already complete)") == 2 and "wrote 1 frames (2 already" in p.stdout
    assert _frame_count(out) == {lb: 3 for lb in labels}


def test_sweep_ray_once_identical_to_local(tmp_path):
    """--executor ray: Ray starts once for the whole sweep (one run, two actors for three variants,
    each rendering tasks of several variants), and the frames are byte-identical to the local run."""
    over = {"dataset": {"scenes": 2, "frames_per_scene": 2}, "camera": {"resolution": [96, 54]},
            "sweep": {"mode": "random", "variants": 3, "seed": 4, "axes": {"lighting.intensity": [0.5, 2.0]}}}
    spec = write_spec(tmp_path / "r.yaml", over)
    synth("generate", spec, "--out", tmp_path / "local", "--workers", "2", "--quiet")
    p = synth("generate", spec, "--out", tmp_path / "ray", "--executor", "ray", "--workers", "2", "--batch", "1",
              "--quiet")
    lines = [ln for ln in p.stdout.splitlines() if ln.startswith("synth: wrote")]
    assert len(lines) == 3 and all("on 2 ray workers" in ln for ln in lines)
    assert len({ln.split("first up after ")[1].split()[0] for ln in lines}) == 1   # one start-up, shared
    out = tmp_path / "ray"
    assert _ledger(out, "SELECT COUNT(*), executor, workers FROM runs") == [(1, "ray", 2)]
    workers = _ledger(out, "SELECT id FROM workers")
    assert sorted(w for (w,) in workers) == ["ray-1", "ray-2"]
    spans = _ledger(out, "SELECT worker, COUNT(DISTINCT variant) FROM tasks GROUP BY worker")
    assert len(spans) == 2 and max(n for _, n in spans) >= 2
    a, b = _files(tmp_path / "local"), _files(out)
    assert len(a) == 3 * 4 * 4 and a == b
    assert (tmp_path / "local" / "overview.png").read_bytes() == (out / "overview.png").read_bytes()
    assert json.loads((out / "sweep.json").read_text())["job"]["executor"] == "ray"
