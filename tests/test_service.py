"""The rendering service through real HTTP against a real `synth serve` process (loopback only)."""

from __future__ import annotations

import json
import os
import stat
import threading
import time
from pathlib import Path

import cv2
import httpx
import numpy as np
import pytest

from conftest import synth
from service_helpers import Server, group_alive, spec_yaml, wait_for
from synth.client import ServiceError
from synth.dataset import DTTDReader

pytestmark = pytest.mark.slow      # a real server, killed and restarted: not in the everyday `-m "not slow"` set


@pytest.fixture(scope="module")
def assets_root(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("assets")
    tex = root / "textures"
    tex.mkdir()
    img = np.zeros((32, 32, 3), np.uint8)
    img[::4] = (200, 120, 40)
    cv2.imwrite(str(tex / "stripes.png"), img)
    outside = tmp_path_factory.mktemp("outside")
    (outside / "secret.png").write_bytes((tex / "stripes.png").read_bytes())
    os.symlink(outside, root / "escape")            # a link out of the root
    return root


@pytest.fixture(scope="module")
def server(tmp_path_factory, assets_root):
    srv = Server(tmp_path_factory.mktemp("srv") / "root", "--assets-root", assets_root,
                 "--max-body-bytes", "65536", "--max-frames", "500").start()
    yield srv
    srv.stop()


def test_one_server_per_root(server):
    p = synth("serve", "--root", server.root, "--port", "0", check=False, timeout=60)
    assert p.returncode == 2 and f"served by another synth serve (pid {server.proc.pid})" in p.stderr


def test_token_file_and_auth(server):
    st = (server.root / "token").stat()
    assert stat.S_IMODE(st.st_mode) == 0o600 and len(server.token) >= 32
    assert httpx.get(server.url + "/v1/health").json() == {"ok": True}
    for headers in ({}, {"Authorization": "Bearer wrong-token"}, {"Authorization": "Basic " + server.token}):
        for method, path in (("GET", "/v1/jobs"), ("POST", "/v1/jobs"), ("GET", "/v1/schema"),
                             ("GET", "/v1/openapi.json"), ("GET", "/v1/jobs/x/files/job.json"),
                             ("DELETE", "/v1/jobs/x")):
            r = httpx.request(method, server.url + path, headers=headers)
            assert r.status_code == 401, (method, path, headers)
            assert r.headers["content-type"] == "application/json" and set(r.json()) == {"error"}
    c = server.client()
    api = c.http.get("/v1/openapi.json").json()
    assert {"/v1/jobs", "/v1/jobs/{jid}", "/v1/jobs/{jid}/events", "/v1/jobs/{jid}/frames",
            "/v1/jobs/{jid}/files/{path}", "/v1/schema"} <= set(api["paths"])
    from synth.spec.schema import Spec
    assert c.schema() == json.loads(json.dumps(Spec.model_json_schema()))


def test_bad_specs_are_422_with_field(server):
    c = server.client()
    cases = [({"dataset": {"scenes": 0}}, "dataset.scenes"),
             ({"objects": [{"assets": "all", "count": [5, 2]}]}, "objects[0].count"),
             ({"camera": {"resoluton": [3, 3]}}, "camera.resoluton"),
             ({"objects": [{"assets": ["no_such_object"]}]}, "objects[0].assets[0]")]
    for over, field in cases:
        with pytest.raises(ServiceError) as e:
            c.submit(spec_yaml(over))
        assert e.value.status == 422 and e.value.field == field, (over, e.value)
        assert field in e.value.message and "\n" not in e.value.message
    # raw YAML body, and a syntax error
    r = c.http.post("/v1/jobs", content=b"dataset: {scenes: [", headers={"content-type": "application/yaml"})
    assert r.status_code == 422 and "line 1" in r.json()["error"]
    with pytest.raises(ServiceError) as e:
        c.submit(spec_yaml(), frames=0)
    assert e.value.status == 422 and e.value.field == "frames"
    with pytest.raises(ServiceError) as e:              # over the server's --max-frames 500
        c.submit(spec_yaml({"dataset": {"scenes": 200}}))
    assert e.value.status == 422 and e.value.field == "frames" and "limit of 500" in e.value.message
    assert c.jobs() == []                              # nothing was queued


def test_asset_paths_confined_to_roots(server, assets_root, tmp_path):
    c = server.client()
    outside = tmp_path / "elsewhere"
    outside.mkdir()
    refused = [
        ({"asset_folders": [str(outside)]}, "asset_folders[0]", "outside the asset roots"),
        ({"asset_folders": ["/etc"]}, "asset_folders[0]", "outside the asset roots"),
        ({"asset_library": str(assets_root / "textures" / ".." / "..")}, "asset_library", "'..'"),
        ({"background": {"textures": ["../outside"]}}, "background.textures[0]", "'..'"),
        ({"background": {"textures": ["escape"]}}, "background.textures[0]", "symlink"),
        ({"background": {"textures": [str(assets_root / "escape")]}}, "background.textures[0]", "symlink"),
        ({"background": {"environment": ["studio", "escape/secret.png"]}}, "background.environment[1]", "symlink"),
        ({"sensor": {"name": "azure_kinect_nfov_unbinned", "params_file": "/etc/hostname"}}, "sensor.params_file",
         "outside the asset roots"),
        ({"sensor": {"name": "azure_kinect_nfov_unbinned", "params_file": "escape/p.yaml"}}, "sensor.params_file",
         "symlink"),
    ]
    for over, field, why in refused:
        with pytest.raises(ServiceError) as e:
            c.submit(spec_yaml(over))
        assert e.value.status == 422 and e.value.field == field and why in e.value.message, (over, e.value)
    # inside the root (relative to it, or absolute) is accepted and written absolute into the job's spec
    jid = c.submit(spec_yaml({"dataset": {"scenes": 1, "frames_per_scene": 1},
                              "background": {"textures": ["textures"], "environment": ["studio"]}}))
    import yaml
    spec = yaml.safe_load(c.file(jid, "spec.yaml"))
    assert spec["background"]["textures"] == [str((assets_root / "textures").resolve())]
    assert c.wait(jid, timeout=300)["state"] == "done"
    # a sensor parameter file inside the root is inlined into the job's spec, as `synth validate` does
    (assets_root / "params.yaml").write_text("noise_exponent: 0.75\n")
    jid2 = c.submit(spec_yaml({"dataset": {"scenes": 1, "frames_per_scene": 1},
                               "sensor": {"name": "azure_kinect_nfov_unbinned", "params_file": "params.yaml"}}))
    spec2 = yaml.safe_load(c.file(jid2, "spec.yaml"))
    assert spec2["sensor"]["params"]["noise_exponent"] == 0.75 and "params_file" not in spec2["sensor"]
    c.cancel(jid2)
    # the job's files are confined to its folder
    for bad in ("../../token", "dataset/../../../token", "%2e%2e/%2e%2e/token"):
        r = c.http.get(f"/v1/jobs/{jid}/files/{bad}")
        assert r.status_code == 404 and server.token not in r.text


def test_body_over_limit_is_413(server):
    c = server.client()
    big = spec_yaml() + "#" + "x" * 70000 + "\n"
    r = c.http.post("/v1/jobs", content=big.encode(), headers={"content-type": "application/yaml"})
    assert r.status_code == 413 and "limit" in r.json()["error"]

    def chunks():                                     # no Content-Length: counted as it streams
        for _ in range(20):
            yield b"#" + b"y" * 8191
    r = c.http.post("/v1/jobs", content=chunks(), headers={"content-type": "application/yaml"})
    assert r.status_code == 413


def test_job_events_frames_download(server, tmp_path):
    c = server.client()
    jid = c.submit(spec_yaml(), name="small.yaml")
    t0 = time.monotonic()
    frame_events, progress = [], []
    for ev in c.events(jid, timeout=300):
        if ev.event == "frame":
            frame_events.append(ev.data["id"])
        elif ev.event == "progress":
            progress.append(ev.data["frames_done"])
    st = c.status(jid)
    assert st["state"] == "done" and st["frames_done"] == st["frames_total"] == 6, st
    assert st["frames_per_second"] > 0 and time.monotonic() - t0 < 300
    want = [f"t_synthetic_{s:05d}/{f:05d}" for s in range(2) for f in range(3)]
    assert sorted(frame_events) == want and len(frame_events) == 6          # each exactly once
    assert progress == sorted(progress) and progress[-1] == 6
    page = c.frames(jid, after=0)
    assert [e["seq"] for e in page["frames"]] == [1, 2, 3, 4, 5, 6] and page["complete"]
    assert [e["id"] for e in page["frames"]] == frame_events                # the same order as the events
    assert [e["id"] for e in c.frames(jid, after=4)["frames"]] == frame_events[4:]
    # resume the event stream after frame 3: only the rest
    rest = [e.data["id"] for e in c.events(jid, after=3, timeout=60) if e.event == "frame"]
    assert rest == frame_events[3:]
    # a file, byte for byte; then the whole dataset, readable as one
    e0 = page["frames"][0]
    on_disk = server.root / "jobs" / jid / e0["files"]["depth"]
    assert c.file(jid, e0["files"]["depth"]) == on_disk.read_bytes()
    out = c.download(jid, "dataset", tmp_path / "ds")
    r = DTTDReader(out)
    assert len(r.list_file("train")) + len(r.list_file("test")) == 6
    fr = r.read("t_synthetic_00001", 2)
    assert fr["depth"].dtype == np.uint16 and (fr["label"] > 0).sum() > 100
    # the same spec rendered by `synth generate` gives the same bytes
    (tmp_path / "s.yaml").write_text(spec_yaml())
    synth("generate", tmp_path / "s.yaml", "--out", tmp_path / "ref", "--quiet", "--workers", "1")
    for rel in ("data/t_synthetic_00001/data/00002_depth.png", "data/t_synthetic_00000/data/00000_meta.json", "train_data_list.txt"):
        assert (out / rel).read_bytes() == (tmp_path / "ref" / rel).read_bytes(), rel
    # the contact sheet of the finished job (synth.preview)
    wait_for(lambda: c.status(jid)["contact_sheet"], 30, "the contact sheet")
    sheet = cv2.imdecode(np.frombuffer(c.file(jid, "contact_sheet.png"), np.uint8), cv2.IMREAD_COLOR)
    assert sheet.shape[1] == 3 * 320 and sheet.std() > 10


def test_cancel_mid_run(server):
    c = server.client()
    jid = c.submit(spec_yaml({"dataset": {"scenes": 40}}))          # 120 frames: minutes of work
    for ev in c.events(jid, timeout=300):
        if ev.event == "frame":
            break
    pgid = json.loads((server.root / "jobs" / jid / "job.json").read_text())["pgid"]
    assert group_alive(pgid)
    t0 = time.monotonic()
    st = c.cancel(jid)
    assert time.monotonic() - t0 < 8 and st["state"] == "cancelled"
    assert not group_alive(pgid)                                   # the child and its workers are gone
    n = st["frames_done"]
    assert 1 <= n < 120
    time.sleep(1.0)
    assert c.status(jid)["frames_done"] == n and c.status(jid)["state"] == "cancelled"
    ends = [e for e in c.events(jid, timeout=30) if e.event == "end"]
    assert ends and ends[0].data["state"] == "cancelled"
    # complete frames stay valid: every file there and readable, and they are indexed
    ds = server.root / "jobs" / jid / "dataset"
    for e in c.frames(jid)["frames"]:
        for rel in e["files"].values():
            assert (server.root / "jobs" / jid / rel).stat().st_size > 0
    lists = DTTDReader(ds).list_file("train") + DTTDReader(ds).list_file("test")
    assert 0 < len(lists) <= n


def test_two_concurrent_submissions_complete(server):
    c1, c2 = server.client(), server.client()
    ids: list = [None, None]

    def go(i, c, seed):
        ids[i] = c.submit(spec_yaml({"dataset": {"scenes": 1, "seed": seed}}))
    ts = [threading.Thread(target=go, args=(0, c1, 1)), threading.Thread(target=go, args=(1, c2, 2))]
    for t in ts:
        t.start()
    for t in ts:
        t.join(60)
    assert all(ids) and ids[0] != ids[1]
    states = [c1.wait(j, timeout=300) for j in ids]
    assert [s["state"] for s in states] == ["done", "done"] and [s["frames_done"] for s in states] == [3, 3]
    listed = {j["id"]: j["state"] for j in c1.jobs()}
    assert listed[ids[0]] == listed[ids[1]] == "done"


def test_cli_submit_and_jobs(server, tmp_path):
    spec = tmp_path / "cli.yaml"
    spec.write_text(spec_yaml({"dataset": {"scenes": 1, "frames_per_scene": 2}}))
    env = {"SYNTH_TOKEN": server.token}
    p = synth("submit", spec, "--server", server.url, "--wait", env=env, timeout=300)
    jid = p.stdout.split()[0]
    assert f"job {jid} done: 2/2 frames" in p.stdout
    p = synth("jobs", "--server", server.url, env=env)
    assert any(line.startswith(jid) and "done" in line for line in p.stdout.splitlines())
    p = synth("jobs", "--server", server.url, env={"SYNTH_TOKEN": "nope"}, check=False)
    assert p.returncode == 2 and "401" in p.stderr and "Traceback" not in p.stderr


def test_sigkill_and_restart_resumes(tmp_path):
    srv = Server(tmp_path / "root").start()
    try:
        c = srv.client()
        done_id = c.submit(spec_yaml({"dataset": {"scenes": 1}}))
        assert c.wait(done_id, timeout=300)["state"] == "done"
        before = (srv.root / "jobs" / done_id / "dataset" / "train_data_list.txt").read_bytes()
        jid = c.submit(spec_yaml({"dataset": {"scenes": 8}}))          # 24 frames
        wait_for(lambda: c.status(jid)["frames_done"] >= 2, 300, "two frames")
        queued = c.submit(spec_yaml({"dataset": {"scenes": 1, "seed": 5}}))
        pgid = json.loads((srv.root / "jobs" / jid / "job.json").read_text())["pgid"]
        srv.kill()
        wait_for(lambda: not group_alive(pgid), 20, "the job's process group to stop with the server")
        srv.start()
        c = srv.client()
        jobs = {j["id"]: j for j in c.jobs()}
        assert set(jobs) == {done_id, jid, queued}
        assert jobs[done_id]["state"] == "done" and jobs[done_id]["frames_done"] == 3
        assert (srv.root / "jobs" / done_id / "dataset" / "train_data_list.txt").read_bytes() == before
        assert jobs[jid]["frames_done"] >= 2 and jobs[jid]["state"] in ("queued", "running")
        # and a graceful stop (SIGTERM) while it renders again: its processes stop, it resumes once more
        n = jobs[jid]["frames_done"]
        wait_for(lambda: c.status(jid)["frames_done"] > n, 300, "the resumed job to render")
        pgid = json.loads((srv.root / "jobs" / jid / "job.json").read_text())["pgid"]
        srv.terminate()
        assert not group_alive(pgid)
        srv.start()
        c = srv.client()
        st = c.wait(jid, timeout=400)
        assert st["state"] == "done" and st["frames_done"] == 24 and st["resumed"] == 2, st
        ids = [e["id"] for e in c.frames(jid)["frames"]]
        assert sorted(ids) == sorted(set(ids)) and len(ids) == 24          # no frame lost or doubled
        assert c.wait(queued, timeout=300)["state"] == "done"
        r = DTTDReader(srv.root / "jobs" / jid / "dataset")
        assert len(r.list_file("train")) + len(r.list_file("test")) == 24
    finally:
        srv.stop()


def test_failures_from_the_farm_ledger(tmp_path):
    """--executor passes through to generate; a task that always fails is quarantined by the farm
    and the job ends failed, listing it, while the other frames are complete."""
    srv = Server(tmp_path / "root", "--executor", "local", env={"SYNTH_INJECT_FAULT": "1:1"}).start()
    try:
        c = srv.client()
        jid = c.submit(spec_yaml())                                     # 2 scenes x 3 frames
        st = c.wait(jid, timeout=300)
        assert st["state"] == "failed" and st["frames_done"] == 5 and len(st["failures"]) == 1, st
        assert st["executor"] == "local"
        assert any(f.startswith("quarantined t_synthetic_00001 frames") and "after 3 attempt(s)" in f and "injected fault" in f
                   for f in st["failures"]), st["failures"]
        ids = sorted(e["id"] for e in c.frames(jid)["frames"])
        assert ids == [f"t_synthetic_{s:05d}/{f:05d}" for s in range(2) for f in range(3) if (s, f) != (1, 1)]
    finally:
        srv.stop()


def test_yaml_body_checked_like_validate(server):
    c = server.client()
    r = c.http.post("/v1/jobs", content=b"dataset:\n  scenes: 1\ndataset:\n  scenes: 2\n",
                    headers={"content-type": "application/yaml"})
    assert r.status_code == 422 and "dataset" in r.json()["error"] and "line" in r.json()["error"]
    bomb = "a: &a [x, x, x, x, x, x, x, x, x, x]\n" + "".join(
        f"{chr(98 + i)}: &{chr(98 + i)} [" + ", ".join([f"*{chr(97 + i)}"] * 10) + "]\n" for i in range(6))
    r = c.http.post("/v1/jobs", content=bomb.encode(), headers={"content-type": "application/yaml"})
    assert r.status_code == 422 and "alias" in r.json()["error"]


def test_queue_limit_is_429(tmp_path):
    srv = Server(tmp_path / "root", "--max-queued", "1").start()
    try:
        c = srv.client()
        running = c.submit(spec_yaml({"dataset": {"scenes": 40}}))
        wait_for(lambda: c.status(running)["state"] == "running", 60, "the first job to start")
        queued = c.submit(spec_yaml({"dataset": {"scenes": 1}}))
        with pytest.raises(ServiceError) as e:
            c.submit(spec_yaml({"dataset": {"scenes": 1}}))
        assert e.value.status == 429 and "queue full" in e.value.message
        assert [j["state"] for j in c.jobs()] == ["running", "queued"]
        assert c.cancel(queued)["state"] == "cancelled" and c.cancel(running)["state"] == "cancelled"
        assert c.submit(spec_yaml({"dataset": {"scenes": 1}}))             # room again
    finally:
        srv.stop()


def test_serve_bad_input_is_one_line(tmp_path):
    import socket
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        p = synth("serve", "--root", tmp_path / "r", "--port", port, check=False, timeout=60)
    assert p.returncode == 2 and f"--port {port}: cannot listen" in p.stderr and "Traceback" not in p.stderr
    (tmp_path / "file").write_text("x")
    p = synth("serve", "--root", tmp_path / "r2", "--token-file", tmp_path / "missing", check=False, timeout=60)
    assert p.returncode == 2 and "--token-file" in p.stderr and len(p.stderr.strip().splitlines()) == 1
    p = synth("serve", "--root", tmp_path / "r3", "--assets-root", tmp_path / "file", check=False, timeout=60)
    assert p.returncode == 2 and "--assets-root: not a folder" in p.stderr
