"""Determinism (same frame twice, 1 vs 2 workers, --frames prefix) and resumable, refusing runs."""

from __future__ import annotations

import filecmp
import os
import signal
import subprocess
import sys
import time
from pathlib import Path


import pytest

from conftest import REPO, synth, write_spec
from synth.assets import AssetLibrary
from synth.pipeline import FrameProducer
from synth.spec import load_spec

pytestmark = pytest.mark.slow      # whole jobs run twice, killed and resumed: not in the everyday `-m "not slow"` set

FRAME_FILES = ("_color.jpg", "_depth.png", "_label.png", "_meta.json")


def frame_files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.glob("data/*/data/[0-9]*"))}


def test_one_vs_two_workers_identical_bytes(tmp_path, small_spec):
    synth("generate", small_spec, "--out", tmp_path / "a", "--workers", "1", "--quiet")
    synth("generate", small_spec, "--out", tmp_path / "b", "--workers", "2", "--quiet")
    a, b = frame_files(tmp_path / "a"), frame_files(tmp_path / "b")
    assert len(a) == 2 * 3 * 4 and a.keys() == b.keys()
    assert all(a[k] == b[k] for k in a)
    for name in ("train_data_list.txt", "test_data_list.txt", "classes.txt"):
        assert filecmp.cmp(tmp_path / "a" / name, tmp_path / "b" / name, shallow=False)


def test_same_frame_twice_and_alone(small_spec):
    spec = load_spec(small_spec)
    p = FrameProducer(spec, "small.yaml", AssetLibrary.load())
    later = p.produce(1, 2)                       # rendered alone, out of order
    p.produce(0, 0)
    again = p.produce(1, 2)
    p.close()
    assert (later.label == again.label).all() and (later.depth_mm == again.depth_mm).all()
    assert (later.color == again.color).all() and later.meta() == again.meta()


def test_frames_cap_is_a_prefix_of_the_full_run(tmp_path, small_spec):
    synth("generate", small_spec, "--out", tmp_path / "full", "--quiet")
    synth("generate", small_spec, "--out", tmp_path / "cap", "--frames", "4", "--quiet")
    full, cap = frame_files(tmp_path / "full"), frame_files(tmp_path / "cap")
    assert len(cap) == 4 * 4
    assert all(full[k] == v for k, v in cap.items())
    # the first scene is complete, the second holds frame 0 only
    lists = (tmp_path / "cap" / "train_data_list.txt").read_text() + (tmp_path / "cap" / "test_data_list.txt").read_text()
    assert sorted(lists.split()) == ["t_synthetic_00000/data/00000", "t_synthetic_00000/data/00001", "t_synthetic_00000/data/00002",
                                     "t_synthetic_00001/data/00000"]


def test_resume_after_kill_loses_nothing(tmp_path):
    spec = write_spec(tmp_path / "long.yaml", {"dataset": {"scenes": 3, "frames_per_scene": 8}})
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-m", "synth.cli", "generate", str(spec), "--out", str(out),
                             "--workers", "2", "--quiet"], cwd=REPO, start_new_session=True,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    while time.time() < deadline and len(list(out.rglob("*_meta.json"))) < 5:
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGKILL)          # the whole job, workers included, mid-write
    proc.wait()
    done_before = len(list(out.rglob("*_meta.json")))
    assert 5 <= done_before < 24
    (out / "data" / "t_synthetic_00000" / "data" / ".00000_color.jpg.tmp999999").write_bytes(b"half a fil")  # as if cut
    p = synth("generate", spec, "--out", out, "--quiet")
    assert f"({done_before} already complete)" in p.stdout
    assert not list(out.rglob(".*.tmp*"))                       # no debris of the killed run
    synth("generate", spec, "--out", tmp_path / "clean", "--quiet")
    a, b = frame_files(out), frame_files(tmp_path / "clean")
    assert a.keys() == b.keys() and all(a[k] == b[k] for k in a)
    assert (out / "train_data_list.txt").read_text() == (tmp_path / "clean" / "train_data_list.txt").read_text()


def test_foreign_folder_refused(tmp_path, small_spec):
    out = tmp_path / "out"
    synth("generate", small_spec, "--out", out, "--frames", "1", "--quiet")
    before = frame_files(out)
    other = write_spec(tmp_path / "other.yaml", {"dataset": {"seed": 99}})
    p = synth("generate", other, "--out", out, "--quiet", check=False)
    assert p.returncode == 2 and "holds the output of a different spec" in p.stderr
    assert p.stderr.count("\n") == 1
    assert frame_files(out) == before
    junk = tmp_path / "junk"
    junk.mkdir()
    (junk / "notes.txt").write_text("mine")
    p = synth("generate", small_spec, "--out", junk, "--quiet", check=False)
    assert p.returncode == 2 and "not empty and was not written by synth" in p.stderr
    assert sorted(x.name for x in junk.iterdir()) == ["notes.txt"]
    # the same spec with more scenes extends the same dataset
    more = write_spec(tmp_path / "small.yaml", {"dataset": {"scenes": 3}})
    p = synth("generate", more, "--out", out, "--frames", "2", "--quiet")
    assert "(1 already complete)" in p.stdout


def test_unwritable_output_is_one_line(tmp_path, small_spec):
    target = tmp_path / "file"
    target.write_text("x")
    p = synth("generate", small_spec, "--out", target / "sub", "--quiet", check=False)
    assert p.returncode == 2 and p.stderr.count("\n") == 1 and "Traceback" not in p.stderr


def test_full_disk_is_one_line(tmp_path):
    # a disk that fills up mid-frame: a file-size limit makes writes fail with EFBIG/ENOSPC
    code = ("import resource,sys;resource.setrlimit(resource.RLIMIT_FSIZE,(20000,20000));"
            "import signal;signal.signal(signal.SIGXFSZ,signal.SIG_IGN);"
            "from synth.cli import main;sys.exit(main(sys.argv[1:]))")
    spec = write_spec(tmp_path / "s.yaml")
    p = subprocess.run([sys.executable, "-c", code, "generate", str(spec), "--out", str(tmp_path / "o"),
                        "--workers", "1", "--quiet"], cwd=REPO, capture_output=True, text=True)
    assert p.returncode == 2, p.stderr
    assert p.stderr.count("\n") == 1 and "write failed" in p.stderr or "no space" in p.stderr
    assert not list((tmp_path / "o").rglob(".*.tmp*"))


def test_ctrl_c_stops_workers_and_resumes(tmp_path):
    spec = write_spec(tmp_path / "int.yaml", {"dataset": {"scenes": 3, "frames_per_scene": 8}})
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-m", "synth.cli", "generate", str(spec), "--out", str(out),
                             "--workers", "2", "--quiet"], cwd=REPO, start_new_session=True,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 120
    while time.time() < deadline and len(list(out.rglob("*_meta.json"))) < 3:
        time.sleep(0.05)
    proc.send_signal(signal.SIGINT)              # the main process only, as a shell's Ctrl-C
    _, err = proc.communicate(timeout=60)        # no hang waiting for workers
    assert proc.returncode == 130 and "synth: interrupted" in err
    left = ""
    for _ in range(50):                          # workers (and multiprocessing's helper) exit
        left = subprocess.run(["ps", "-o", "pid=,stat=,args=", "-g", str(proc.pid)], capture_output=True,
                              text=True).stdout.strip()
        if not left:
            break
        time.sleep(0.1)
    assert not left, left
    done = len(list(out.rglob("*_meta.json")))
    p = synth("generate", spec, "--out", out, "--quiet")
    assert f"({done} already complete)" in p.stdout
    assert len(list(out.rglob("*_meta.json"))) == 24 and not list(out.rglob(".*.tmp*"))
