"""The frame plan is arithmetic, never a list (issue 10): a dataset at the schema's frame limit
starts at once, and the ledger holds only the tasks handed out so far (bounded chunks), so the
coordinator's memory does not grow with the frame count. And a start that fails (a renderer
that cannot be built) leaves nothing behind: no folder when there was none, only what was
there before otherwise. And a full disk is reported at the write that failed first.
"""

from __future__ import annotations

import json
import sqlite3
import subprocess
import sys
from pathlib import Path

from conftest import REPO, synth, write_spec

from render_farm.job import TASK_CHUNK
from synth.spec.plan import plan_frames
from synth.spec.schema import MAX_FRAMES

TINY = {"dataset": {"frames_per_scene": 1}, "camera": {"resolution": [64, 36]}}


def _ledger(root: Path, sql: str) -> list:
    con = sqlite3.connect(f"file:{root / 'synth_ledger.sqlite'}?mode=ro", uri=True, timeout=30)
    try:
        return con.execute(sql).fetchall()
    finally:
        con.close()


def test_plan_is_arithmetic():
    class D:
        frames_per_scene, scenes = 7, MAX_FRAMES // 7

    class S:
        dataset = D
    plan = plan_frames(S, None)
    assert len(plan) == 7 * (MAX_FRAMES // 7) and plan[0] == (0, 0) and plan[8] == (1, 1)
    assert plan[-1] == (MAX_FRAMES // 7 - 1, 6) and list(plan_frames(S, 9)) == [(0, f) for f in range(7)] + [(1, 0), (1, 1)]


def test_a_dataset_at_the_frame_limit_starts_at_once_in_bounded_memory(tmp_path):
    huge = write_spec(tmp_path / "huge.yaml", {**TINY, "dataset": {"scenes": MAX_FRAMES, "frames_per_scene": 1}})
    small = write_spec(tmp_path / "small.yaml", {**TINY, "dataset": {"scenes": 50, "frames_per_scene": 1}})
    # --frames 2 of a million-scene set: two frames, a plan of two.
    r = synth("generate", huge, "--out", tmp_path / "two", "--frames", "2", "--workers", "1", "--quiet")
    assert len(list((tmp_path / "two").glob("data/*/data/*_meta.json"))) == 2, r.stderr
    assert _ledger(tmp_path / "two", "SELECT planned FROM runs") == [(2,)]
    # The whole million-frame plan against a 50-frame one (scripts/bench_plan.py, one run each):
    # same coordinator memory, and the ledger holds one chunk of tasks, not a million.
    figures = tmp_path / "bench.json"
    subprocess.run([sys.executable, str(REPO / "scripts" / "bench_plan.py"), "--scenes", "50", str(MAX_FRAMES),
                    "--runs", "1", "--json", str(figures)], cwd=REPO, check=True, capture_output=True, timeout=600)
    s, h = json.loads(figures.read_text())
    assert s["tasks"] == 50 and h["tasks"] <= 2 * TASK_CHUNK, (s, h)
    assert (s["planned"], h["planned"]) == (50, MAX_FRAMES)
    assert h["hwm_mb"] < s["hwm_mb"] + 30, (s, h)          # a listed plan costs > 100 MB here
    print(f"coordinator peak RSS {s['hwm_mb']:.0f} MB (50 frames) vs {h['hwm_mb']:.0f} MB ({MAX_FRAMES} frames); "
          f"2 frames after {s['seconds']:.1f} s vs {h['seconds']:.1f} s")


# glvnd finds no EGL vendor: the raster backend cannot create its context in the worker (a real
# failed start; validation in the coordinator does not need a GL context and passes).
NO_EGL = {"__EGL_VENDOR_LIBRARY_FILENAMES": "/nonexistent/egl_vendor.json"}


def _listing(root: Path) -> dict[str, bytes | None]:
    return {str(p.relative_to(root)): (p.read_bytes() if p.is_file() else None) for p in sorted(root.rglob("*"))}


def test_a_failed_renderer_start_leaves_nothing_behind(tmp_path):
    spec = write_spec(tmp_path / "s.yaml", TINY)
    # a folder that did not exist (nor its parent): none afterwards
    out = tmp_path / "new" / "out"
    r = synth("generate", spec, "--out", out, "--workers", "1", "--quiet", check=False, env=NO_EGL)
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1 and "failed to start in a worker" in lines[0], r.stderr
    assert "Traceback" not in r.stderr and not (tmp_path / "new").exists()
    # an empty folder that existed: still there, still empty; the corrected run then uses it
    empty = tmp_path / "empty"
    empty.mkdir()
    r = synth("generate", spec, "--out", empty, "--workers", "1", "--quiet", check=False, env=NO_EGL)
    assert r.returncode == 2 and list(empty.iterdir()) == [], r.stderr
    synth("generate", spec, "--out", empty, "--workers", "1", "--quiet")
    assert len(list(empty.glob("data/*/data/*_meta.json"))) == 2      # SMALL: 2 scenes x 1 frame
    # a folder holding frames is kept whole by a failed start (resume with more frames)
    more = write_spec(tmp_path / "more.yaml", {**TINY, "dataset": {"scenes": 2, "frames_per_scene": 1}})
    done = tmp_path / "done"
    synth("generate", more, "--out", done, "--frames", "1", "--workers", "1", "--quiet")
    frames_before = {k: v for k, v in _listing(done).items() if k.startswith("data/") and v is not None}
    r = synth("generate", more, "--out", done, "--workers", "1", "--quiet", check=False, env=NO_EGL)
    assert r.returncode == 2, r.stderr
    after = _listing(done)
    assert all(after.get(k) == v for k, v in frames_before.items()) and (done / "synth_run.json").is_file()


def test_a_full_disk_names_the_frame_not_the_lists_written_after_it(tmp_path):
    """The disk fills at frame 1 (SYNTH_INJECT_DISK_FULL: writes of these names fail with
    ENOSPC); finalising then fails writing the lists too. The one line names the frame's file -
    the first failure - not train_data_list.txt; the frame before it is kept and a rerun
    with space resumes to the full set."""
    spec = write_spec(tmp_path / "s.yaml", {**TINY, "dataset": {"scenes": 1, "frames_per_scene": 3}})
    out = tmp_path / "out"
    r = synth("generate", spec, "--out", out, "--workers", "1", "--quiet", check=False,
              env={"SYNTH_INJECT_DISK_FULL": "00001_depth.png,*_data_list.txt"})
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1 and "Traceback" not in r.stderr, r.stderr
    assert "00001_depth.png: no space left on device" in lines[0] and "data_list" not in lines[0], lines
    assert [p.name for p in out.glob("data/*/data/*_meta.json")] == ["00000_meta.json"]
    assert not list(out.rglob(".*.tmp*"))                    # no temporary left behind
    synth("generate", spec, "--out", out, "--workers", "1", "--quiet")
    assert len((out / "train_data_list.txt").read_text().splitlines()) == 3
    synth("check", out)
