"""The render farm with real processes and a real Ray: executors agree byte for byte, the ledger
survives kills, failing tasks are retried and quarantined, workers die with their coordinator,
a two-node cluster shares a job, and the four faults of the old run layer stay fixed.

Kept small: 3 scenes x 8 frames at 160x90, Ray started with 1-2 CPUs and shut down by each test.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pytest

from conftest import REPO, synth, write_spec
from render_farm.ledger import SCHEMA_VERSION

pytestmark = pytest.mark.slow      # real Ray clusters and killed coordinators: not in the everyday `-m "not slow"` set

FARM = {"dataset": {"scenes": 3, "frames_per_scene": 8}, "camera": {"resolution": [160, 90]}}
N = 24


def frame_files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.glob("data/*/data/[0-9]*"))}


def index_files(root: Path) -> dict[str, bytes]:
    names = ["train_data_list.txt", "test_data_list.txt", "classes.txt"]
    out = {n: (root / n).read_bytes() for n in names}
    out.update({str(p.relative_to(root)): p.read_bytes() for p in sorted(root.glob("data/*/scene_meta.yaml"))})
    return out


def assert_same(a: Path, b: Path) -> None:
    fa, fb = frame_files(a), frame_files(b)
    assert len(fa) == N * 4 and fa.keys() == fb.keys()
    assert [k for k in fa if fa[k] != fb[k]] == []
    assert index_files(a) == index_files(b)


def ledger(root: Path, sql: str, args=()) -> list:
    con = sqlite3.connect(f"file:{root / 'synth_ledger.sqlite'}?mode=ro", uri=True, timeout=30)
    try:
        return con.execute(sql, args).fetchall()
    finally:
        con.close()


def popen(spec: Path, out: Path, *extra: str, env: dict | None = None) -> subprocess.Popen:
    e = dict(os.environ)
    e.update(env or {})
    return subprocess.Popen([sys.executable, "-m", "synth.cli", "generate", str(spec), "--out", str(out), "--quiet",
                             *extra], cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=e)


def wait_frames(out: Path, n: int, proc: subprocess.Popen, timeout: float = 180) -> None:
    end = time.time() + timeout
    while time.time() < end and len(list(out.glob("data/*/data/*_meta.json"))) < n:
        assert proc.poll() is None, proc.communicate()
        time.sleep(0.05)


def proc_table() -> dict[int, tuple[int, str]]:
    out = {}
    for name in os.listdir("/proc"):
        if name.isdigit():
            try:
                rest = Path(f"/proc/{name}/stat").read_text().rsplit(")", 1)[1].split()
                out[int(name)] = (int(rest[1]), rest[19])
            except (OSError, IndexError):
                pass
    return out


def descendants(pid: int) -> dict[int, str]:
    t = proc_table()
    out, stack = {}, [pid]
    while stack:
        p = stack.pop()
        for c, (pp, st) in t.items():
            if pp == p and c not in out:
                out[c] = st
                stack.append(c)
    return out


def alive(noted: dict[int, str]) -> list[int]:
    t = proc_table()
    return [p for p, st in noted.items() if p in t and t[p][1] == st and
            Path(f"/proc/{p}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"]


@pytest.fixture(scope="module")
def farm_spec(tmp_path_factory) -> Path:
    return write_spec(tmp_path_factory.mktemp("spec") / "farm.yaml", FARM)


@pytest.fixture(scope="module")
def reference(farm_spec, tmp_path_factory) -> Path:
    """The uninterrupted local run everything is compared with."""
    out = tmp_path_factory.mktemp("ref") / "ref"
    synth("generate", farm_spec, "--out", out, "--workers", "2", "--quiet")
    return out


def test_ray_output_identical_to_local_and_status(farm_spec, reference, tmp_path):
    out = tmp_path / "ray"
    p = synth("generate", farm_spec, "--out", out, "--executor", "ray", "--workers", "2", "--recycle-frames", "6",
              "--quiet")
    assert f"wrote {N} frames" in p.stdout and "on 2 ray workers" in p.stdout
    assert_same(reference, out)
    st = json.loads(synth("status", out, "--json").stdout)
    assert st["state"] == "done" and st["executor"] == "ray" and st["done"] == st["planned"] == N
    assert st["tasks"] == {"done": st["tasks"]["done"]} and st["frames_in_ledger"] == N
    # recycled after 6 frames: more workers than slots, each retired with its reason
    retired = [w for w in st["workers"] if w["state"] == "retired"]
    assert retired and all("recycled after" in w["reason"] for w in retired)
    # the ledger's checksums are the files' bytes
    import hashlib
    for scene, frame, files in ledger(out, "SELECT scene, frame, files FROM frames"):
        for name, h in json.loads(files).items():
            assert hashlib.sha256((out / "data" / scene / "data" / name).read_bytes()).hexdigest() == h


@pytest.mark.parametrize("executor", ["local", "ray"])
def test_kill9_coordinator_workers_die_and_rerun_is_identical(farm_spec, reference, tmp_path, executor):
    out = tmp_path / "out"
    proc = popen(farm_spec, out, "--executor", executor, "--workers", "2")
    wait_frames(out, 4, proc)
    # both workers up (a Ray worker can start after the first one has written its frames)
    end = time.time() + 120
    while len(workers := ledger(out, "SELECT pid FROM workers WHERE state IN ('idle', 'busy')")) < 2 \
            and time.time() < end:
        assert proc.poll() is None, proc.communicate()
        time.sleep(0.05)
    assert len(workers) == 2
    noted = descendants(proc.pid)                 # workers, and Ray's own processes
    assert {w[0] for w in workers} <= set(noted)
    os.kill(proc.pid, signal.SIGKILL)             # the coordinator only
    proc.wait()
    end = time.time() + 20
    while time.time() < end and alive(noted):
        time.sleep(0.2)
    assert alive(noted) == [], [Path(f"/proc/{p}/cmdline").read_bytes()[:80] for p in alive(noted)]
    t0 = time.time()
    proc.communicate(timeout=20)                  # nobody holds the pipe: a piped run does not hang
    assert time.time() - t0 < 20
    st = json.loads(synth("status", out, "--json").stdout)
    assert st["state"] == "killed" and st["written"] < N    # the ledger records a frame when its task ends
    done = len(list(out.glob("data/*/data/*_meta.json")))
    other = "ray" if executor == "local" else "local"          # resume with the other executor
    p = synth("generate", farm_spec, "--out", out, "--executor", other, "--workers", "2", "--quiet")
    assert f"({done} already complete)" in p.stdout
    assert_same(reference, out)
    assert not list(out.rglob(".*.tmp*"))


def test_kill_one_ray_worker_task_is_retried(farm_spec, reference, tmp_path):
    out = tmp_path / "out"
    proc = popen(farm_spec, out, "--executor", "ray", "--workers", "2", "--batch", "8")
    end = time.time() + 180
    busy = []
    while time.time() < end and not busy:
        try:
            busy = ledger(out, "SELECT t.id, w.pid FROM tasks t JOIN workers w ON t.worker = w.id "
                               "WHERE t.state='running'")
        except sqlite3.OperationalError:          # not created yet
            pass
        time.sleep(0.05)
    assert busy, proc.communicate()
    task, pid = busy[0]
    time.sleep(0.3)
    os.kill(pid, signal.SIGKILL)                  # one Ray worker, mid-task
    out_, err = proc.communicate(timeout=300)
    assert proc.returncode == 0, err
    assert_same(reference, out)
    lost = ledger(out, "SELECT id, reason FROM workers WHERE state='lost'")
    assert len(lost) == 1 and "died" in lost[0][1]
    attempts = ledger(out, "SELECT attempt, error FROM attempts WHERE task=? ORDER BY attempt", (task,))
    assert len(attempts) == 2 and attempts[0][1] and attempts[1][1] is None
    assert ledger(out, "SELECT state FROM tasks WHERE id=?", (task,)) == [("done",)]


def test_always_failing_task_is_quarantined_rest_completes(farm_spec, reference, tmp_path):
    out = tmp_path / "out"
    p = synth("generate", farm_spec, "--out", out, "--workers", "2", "--batch", "3", "--quiet", check=False,
              env={"SYNTH_INJECT_FAULT": "1:3"})
    assert p.returncode == 1, p.stderr
    assert "1 task(s) quarantined" in p.stderr and "t_synthetic_00001 frames 3-5 (3 attempts)" in p.stderr
    assert "injected fault at scene 1 frame 3" in p.stderr and "Traceback" not in p.stderr
    assert f"wrote {N - 3} frames" in p.stdout
    assert ledger(out, "SELECT state, attempts FROM tasks WHERE state != 'done'") == [("quarantined", 3)]
    assert len(ledger(out, "SELECT * FROM attempts WHERE error LIKE 'RuntimeError: injected%'")) == 3
    # the index lists every complete frame; the scene's num_frames stops at the gap
    lists = (out / "train_data_list.txt").read_text().split() + (out / "test_data_list.txt").read_text().split()
    assert len(lists) == N - 3 and "t_synthetic_00001/data/00003" not in lists and "t_synthetic_00001/data/00006" in lists
    assert "num_frames: 3" in (out / "data" / "t_synthetic_00001" / "scene_meta.yaml").read_text()
    st = synth("status", out).stdout
    assert "QUARANTINED t_synthetic_00001 frames 3-5 after 3 attempt(s)" in st
    p = synth("generate", farm_spec, "--out", out, "--workers", "2", "--quiet")   # the fault is gone
    assert "wrote 3 frames" in p.stdout
    assert_same(reference, out)


def test_two_node_cluster_shares_a_job(farm_spec, reference, tmp_path):
    from ray.cluster_utils import Cluster
    cluster = Cluster(initialize_head=True, connect=False, head_node_args={"num_cpus": 1})
    try:
        cluster.add_node(num_cpus=1)
        cluster.wait_for_nodes()
        out = tmp_path / "out"
        p = synth("generate", farm_spec, "--out", out, "--executor", "ray", "--address", cluster.address,
                  "--batch", "4", "--quiet")
        assert "on 2 ray workers" in p.stdout
        nodes = ledger(out, "SELECT w.node, COUNT(*) FROM frames f JOIN workers w ON f.worker = w.id "
                            "GROUP BY w.node")
        assert len(nodes) == 2 and sum(n for _, n in nodes) == N and all(n > 0 for _, n in nodes)
        st = json.loads(synth("status", out, "--json").stdout)
        assert st["address"] == cluster.address and len(st["nodes"]) == 2
        assert_same(reference, out)
    finally:
        cluster.shutdown()


def test_edited_asset_is_refused_naming_the_file(tmp_path):
    lib = tmp_path / "lib"
    shutil.copytree(REPO / "assets", lib, ignore=shutil.ignore_patterns("readme", "environments", "textures"))
    spec = write_spec(tmp_path / "s.yaml", dict(FARM, asset_library=str(lib)))
    out = tmp_path / "out"
    synth("generate", spec, "--out", out, "--frames", "2", "--quiet")
    before = frame_files(out)
    model = lib / "objects" / "mustard" / "mustard.obj"
    model.write_text(model.read_text() + "# edited\n")
    p = synth("generate", spec, "--out", out, "--quiet", check=False)
    assert p.returncode == 2 and p.stderr.count("\n") == 1 and "Traceback" not in p.stderr
    assert f"{model.resolve()}: changed since" in p.stderr
    assert frame_files(out) == before


def test_fewer_frames_or_scenes_keep_the_whole_index(farm_spec, reference, tmp_path):
    out = tmp_path / "out"
    shutil.copytree(reference, out)
    p = synth("generate", farm_spec, "--out", out, "--frames", "5", "--quiet")
    assert "wrote 0 frames (5 already complete)" in p.stdout
    assert index_files(out) == index_files(reference)
    synth("generate", farm_spec, "--out", out, "--scenes", "1", "--quiet")
    assert index_files(out) == index_files(reference)
    assert all(f"num_frames: 8" in (out / "data" / f"t_synthetic_{s:05d}" / "scene_meta.yaml").read_text() for s in range(3))


def test_concurrent_starts_one_writer(farm_spec, reference, tmp_path):
    # started at the same moment: the folder lock lets one write at a time
    out = tmp_path / "same"
    procs = [popen(farm_spec, out, "--workers", "1") for _ in range(2)]
    res = [(p.wait(300), p.communicate()) for p in procs]
    codes = sorted(r[0] for r in res)
    assert codes in ([0, 0], [0, 2]), res
    for code, (_, err) in res:
        if code == 2:
            assert err.count("\n") == 1 and "another synth run is writing into this folder" in err
    assert_same(reference, out)
    assert ledger(out, "SELECT COUNT(*) FROM frames") == [(N,)]
    # a second start while the first runs is refused, and the first goes on
    out = tmp_path / "busy"
    first = popen(farm_spec, out, "--workers", "1", "--scenes", "30")      # long enough to be caught running
    wait_frames(out, 1, first)
    p = synth("generate", farm_spec, "--out", out, "--quiet", check=False)
    assert p.returncode == 2 and "another synth run is writing into this folder" in p.stderr, (p.stdout, p.stderr)
    assert first.poll() is None
    first.send_signal(signal.SIGINT)
    first.communicate(timeout=60)
    ref = frame_files(reference)
    assert all(ref[k] == v for k, v in frame_files(out).items() if k in ref)


def test_only_temporaries_of_gone_writers_are_removed(farm_spec, reference, tmp_path):
    from synth.fileio import HOST
    out = tmp_path / "out"
    shutil.copytree(reference, out)
    d = out / "data" / "t_synthetic_00000" / "data"
    live = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    try:
        names = {"live": f".00000_color.jpg.tmp.{HOST}.{live.pid}.ab12cd34",
                 "dead": f".00001_color.jpg.tmp.{HOST}.{dead.pid}.ab12cd34",
                 "remote_fresh": ".00002_color.jpg.tmp.otherhost.4242.ab12cd34",
                 "remote_old": ".00003_color.jpg.tmp.otherhost.4243.ab12cd34",
                 "old_format": ".00004_color.jpg.tmp999999"}
        for n in names.values():
            (d / n).write_bytes(b"half a file")
        old = time.time() - 3600
        os.utime(d / names["remote_old"], (old, old))
        synth("generate", farm_spec, "--out", out, "--quiet")
        left = {k for k, n in names.items() if (d / n).exists()}
        assert left == {"live", "remote_fresh"}
    finally:
        live.kill()
        live.wait()
    for k in ("live", "remote_fresh"):
        (d / names[k]).unlink()
    assert_same(reference, out)


def test_status_while_running_and_memory_recycling(farm_spec, reference, tmp_path):
    out = tmp_path / "out"
    proc = popen(farm_spec, out, "--workers", "2", "--batch", "2", "--memory-limit-mb", "1")
    wait_frames(out, 4, proc)
    st = json.loads(synth("status", out, "--json").stdout)
    assert st["state"] == "running" and 4 <= st["done"] < N and st["planned"] == N
    assert st["coordinator"]["pid"] == proc.pid and st["frames_per_s"] > 0
    assert "frames" in synth("status", out).stdout
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 0, err
    st = json.loads(synth("status", out, "--json").stdout)
    assert st["state"] == "done" and st["done"] == N and st["eta_s"] is None
    retired = [w for w in st["workers"] if w["state"] == "retired"]
    assert len(retired) >= N // 2 - 2 and all("MB resident (limit 1 MB)" in w["reason"] for w in retired)
    assert_same(reference, out)


def test_progress_reaches_a_callback(tmp_path):
    from render_farm.run import generate
    from synth.spec import load_spec
    spec = load_spec(write_spec(tmp_path / "p.yaml", FARM))
    seen = []
    s = generate(spec, "p.yaml", tmp_path / "out", frames=6, workers=2, progress=seen.append, batch=2)
    assert s.written == 6 and s.ok and s.executor == "local" and s.workers == 2
    assert seen and seen[0].done == 0 and seen[-1].done == seen[-1].total == 6
    assert [p.done for p in seen] == sorted(p.done for p in seen) and seen[-1].rate > 0 and seen[-1].eta == 0
    again = []
    generate(spec, "p.yaml", tmp_path / "out", frames=6, progress=again.append)      # all complete: one report
    assert [(p.done, p.skipped, p.written) for p in again] == [(6, 6, 0)]


def test_version1_ledger_is_upgraded_when_resumed(farm_spec, reference, tmp_path):
    """A folder whose ledger a version-1 coordinator wrote (before sweeps were one job: no variant
    columns, no variants table) is read by status as it is and upgraded in place by a resume."""
    out = tmp_path / "out"
    synth("generate", farm_spec, "--out", out, "--frames", "5", "--workers", "1", "--quiet")
    con = sqlite3.connect(out / "synth_ledger.sqlite")
    con.executescript("""
        DROP TABLE variants; DROP INDEX frames_run;
        ALTER TABLE tasks DROP COLUMN variant;
        CREATE TABLE frames_v1 (
            scene TEXT NOT NULL, frame INTEGER NOT NULL, run INTEGER, task INTEGER, worker TEXT, host TEXT,
            written REAL, objects TEXT NOT NULL, files TEXT NOT NULL, PRIMARY KEY (scene, frame));
        INSERT INTO frames_v1 SELECT scene, frame, run, task, worker, host, written, objects, files FROM frames;
        DROP TABLE frames; ALTER TABLE frames_v1 RENAME TO frames;
        UPDATE meta SET value='1' WHERE key='schema_version';""")
    con.close()
    st = json.loads(synth("status", out, "--json").stdout)
    assert st["state"] == "done" and st["done"] == st["frames_in_ledger"] == 5 and st["variant"] is None
    p = synth("generate", farm_spec, "--out", out, "--workers", "2", "--quiet")
    assert f"wrote {N - 5} frames (5 already complete)" in p.stdout
    assert_same(reference, out)
    assert ledger(out, "SELECT value FROM meta WHERE key='schema_version'") == [(str(SCHEMA_VERSION),)]
    assert ledger(out, "SELECT variant, COUNT(*), COUNT(DISTINCT run) FROM frames GROUP BY variant") == [("", N, 2)]
    assert ledger(out, "SELECT variant, planned, skipped, written, state FROM variants") == [("", N, 5, N - 5, "done")]
    st = json.loads(synth("status", out, "--json").stdout)
    assert st["state"] == "done" and st["done"] == st["planned"] == N and st["frames_in_ledger"] == N
