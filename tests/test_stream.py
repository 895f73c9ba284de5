"""FrameStream: frames of a running job, each exactly once, in a reproducible order; splits."""

from __future__ import annotations

import threading

import cv2
import numpy as np
import pytest

from service_helpers import Server, spec_yaml
from synth.dataset import DTTDReader
from synth.stream import FrameStream


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    srv = Server(tmp_path_factory.mktemp("stream") / "root").start()
    yield srv
    srv.stop()


def _all_ids(ds) -> list[str]:
    r = DTTDReader(ds)
    return sorted(x.replace("/data/", "/") for x in r.list_file("train") + r.list_file("test"))


def test_stream_of_a_running_job_exactly_once(server):
    c = server.client()
    jid = c.submit(spec_yaml({"dataset": {"scenes": 4}}))                # 12 frames
    got, states = [], []
    for fr in FrameStream(c, jid, timeout=300):
        if not got:
            states.append(c.status(jid)["state"])
        got.append(fr)
    assert states == ["running"]                          # the first frame came while the job rendered
    st = c.status(jid)
    assert st["state"] == "done"
    ds = server.root / "jobs" / jid / "dataset"
    ids = [f["id"] for f in got]
    assert ids == _all_ids(ds) and len(set(ids)) == 12    # every frame once, in plan order (no shuffle)
    # the arrays are the dataset's: depth in metres, labels, poses, intrinsics, distortion
    fr = got[5]
    sc, f = fr["id"].split("/")
    d = ds / "data" / sc / "data"
    depth_mm = cv2.imread(str(d / f"{f}_depth.png"), cv2.IMREAD_UNCHANGED)
    assert fr["depth"].dtype == np.float32 and np.array_equal(fr["depth"], depth_mm.astype(np.float32) * 0.001)
    assert np.array_equal(fr["label"], cv2.imread(str(d / f"{f}_label.png"), cv2.IMREAD_UNCHANGED))
    meta = DTTDReader(ds).meta(sc, int(f))
    assert fr["color"].shape == (180, 320, 3) and fr["intrinsic"].shape == (3, 3)
    assert len(fr["distortion"]) == 8 and np.allclose(fr["distortion"], meta["distortion"])
    assert set(fr["poses"]) == set(meta["objects"]) and np.allclose(fr["poses"][meta["objects"][0]],
                                                                   meta["object_poses"][str(meta["objects"][0])])
    # the finished folder reads the same, and the shuffled order is reproducible from the seed,
    # the same over HTTP and from the folder
    a = [f["id"] for f in FrameStream(c, jid, shuffle_buffer=5, seed=3)]
    b = [f["id"] for f in FrameStream(ds, shuffle_buffer=5, seed=3)]
    other = [f["id"] for f in FrameStream(ds, shuffle_buffer=5, seed=4)]
    assert a == b and sorted(a) == ids and a != ids and other != a


def test_two_consumers_split_a_running_job(server):
    c = server.client()
    jid = c.submit(spec_yaml({"dataset": {"scenes": 3, "seed": 21}}))    # 9 frames
    out: dict[int, list[str]] = {}
    errors = []

    def consume(k):
        try:
            out[k] = [f["id"] for f in FrameStream(server.client(), jid, shuffle_buffer=3, seed=1, shard=(k, 2),
                                                   timeout=300)]
        except Exception as exc:   # reported below
            errors.append(exc)
    ts = [threading.Thread(target=consume, args=(k,)) for k in (0, 1)]
    for t in ts:
        t.start()
    for t in ts:
        t.join(320)
    assert not errors and set(out) == {0, 1}
    ds = server.root / "jobs" / jid / "dataset"
    assert not set(out[0]) & set(out[1])                                  # no frame twice
    assert sorted(out[0] + out[1]) == _all_ids(ds)                        # and none missing
    assert len(out[0]) == 5 and len(out[1]) == 4


def test_torch_dataloader_workers_split(server, tmp_path):
    torch = pytest.importorskip("torch")           # torch is optional: only where it is installed
    c = server.client()
    jid = c.submit(spec_yaml({"dataset": {"scenes": 2, "seed": 8}}))
    stream = FrameStream(c, jid, timeout=300)
    loader = torch.utils.data.DataLoader(stream, batch_size=None, num_workers=2,
                                         collate_fn=lambda fr: fr["id"])
    ids = list(loader)
    assert sorted(ids) == _all_ids(server.root / "jobs" / jid / "dataset") and len(set(ids)) == 6


def test_example_training_script_on_a_running_job(server, tmp_path):
    import re
    import subprocess
    import sys

    from conftest import REPO
    spec = tmp_path / "train.yaml"
    spec.write_text(spec_yaml({"dataset": {"scenes": 4, "seed": 31}}))
    p = subprocess.run([sys.executable, str(REPO / "scripts" / "example_stream_train.py"), "--server", server.url,
                        "--spec", str(spec), "--log-every", "4"], capture_output=True, text=True, timeout=300,
                       env={**__import__("os").environ, "SYNTH_TOKEN": server.token})
    assert p.returncode == 0, p.stderr[-2000:]
    m = re.search(r"trained on (\d+) frames: first mse ([\d.]+), last mse ([\d.]+)", p.stdout)
    assert m and int(m.group(1)) == 12, p.stdout
    assert float(m.group(3)) < float(m.group(2))          # the regressor learns from the streamed frames


def _in_forked_child(c, q):
    inherited = c._http
    fresh = c.http
    q.put((inherited is not None, fresh is not inherited, len(c.schema()) > 0))


def test_a_forked_worker_gets_its_own_connection_pool(server):
    """A DataLoader worker forked after the parent used its Client must not read the parent's
    sockets (two processes on one connection got each other's responses: a frame's PNG where a
    JSON page was expected, 1 run in 2 of test_torch_dataloader_workers_split under load)."""
    import multiprocessing
    c = server.client()
    parent_pool = c.http
    assert c.jobs() is not None                 # the parent's pool holds a live connection now
    ctx = multiprocessing.get_context("fork")
    q = ctx.Queue()
    p = ctx.Process(target=_in_forked_child, args=(c, q))
    p.start()
    got = q.get(timeout=120)
    p.join(120)
    assert got == (True, True, True) and p.exitcode == 0
    assert c.http is parent_pool and c.jobs() is not None   # the parent keeps its own, still working
