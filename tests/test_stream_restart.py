"""A FrameStream that survives the server: SIGKILL mid-job while a consumer process reads the
job's frames, restart on the same port; the consumer gets every frame exactly once, in the
order an undisturbed stream gives, and exits 0. The same through torch's DataLoader with 2
workers (torch is an optional extra: ``pip install .[torch]``; CI installs it)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time

import pytest

from conftest import REPO
from service_helpers import Server, group_alive, spec_yaml, wait_for
from synth.dataset import DTTDReader
from synth.stream import FrameStream

SCENES = 10                     # 30 frames at 640x360: far from done when the consumer has its first
JOB = {"scenes": SCENES}
CAMERA = {"resolution": [640, 360]}


def _all_ids(ds) -> list[str]:
    r = DTTDReader(ds)
    return sorted(x.replace("/data/", "/") for x in r.list_file("train") + r.list_file("test"))


class Consumer:
    """tests/stream_consumer.py as a subprocess, its lines collected as they come."""

    def __init__(self, srv: Server, jid: str, *args: str):
        self.proc = subprocess.Popen([sys.executable, str(REPO / "tests" / "stream_consumer.py"), srv.url, jid,
                                      *args], cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                     env={**os.environ, "SYNTH_TOKEN": srv.token})
        self.lines: list[str] = []
        self._t = threading.Thread(target=self._read, daemon=True)
        self._t.start()

    def _read(self):
        for line in self.proc.stdout:
            self.lines.append(line.strip())

    def ids(self) -> list[str]:
        return [x for x in self.lines if x and not x.startswith("done ")]

    def finish(self, timeout: float) -> tuple[int, str]:
        try:
            rc = self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            raise
        self._t.join(10)
        return rc, self.proc.stderr.read()


def _kill_restart(srv: Server, c, jid: str, consumer: Consumer, min_seen: int) -> int:
    """SIGKILL the server once the consumer has ``min_seen`` frames and the job is mid-way; wait
    until the job's processes are gone, then start it again on the same port. Returns the
    frames the job had when it was killed."""
    wait_for(lambda: len(consumer.ids()) >= min_seen, 300, f"the consumer's first {min_seen} frames")
    done = c.status(jid)["frames_done"]
    assert done < SCENES * 3, "the job ended before the kill: nothing would be tested"
    pgid = json.loads((srv.root / "jobs" / jid / "job.json").read_text())["pgid"]
    port = srv.port
    srv.kill()
    wait_for(lambda: not group_alive(pgid), 20, "the job's process group to stop with the server")
    time.sleep(1.0)                       # the consumer meets a dead server for a while
    srv.start(port=port)
    return done


@pytest.mark.slow
def test_stream_survives_sigkill_and_restart(tmp_path):
    srv = Server(tmp_path / "root").start()
    try:
        c = srv.client()
        jid = c.submit(spec_yaml({"dataset": {**JOB, "seed": 41}, "camera": CAMERA}))
        consumer = Consumer(srv, jid, "--shuffle", "4", "--seed", "2")
        killed_at = _kill_restart(srv, c, jid, consumer, 1)
        rc, err = consumer.finish(600)
        assert rc == 0, err[-2000:]
        c = srv.client()
        st = c.status(jid)
        assert st["state"] == "done" and st["resumed"] >= 1, st
        ds = srv.root / "jobs" / jid / "dataset"
        ids = consumer.ids()
        assert len(ids) == len(set(ids)) == SCENES * 3 and sorted(ids) == _all_ids(ds)    # each exactly once
        # the same order as an undisturbed stream with that seed (over the finished folder)
        assert ids == [f["id"] for f in FrameStream(ds, shuffle_buffer=4, seed=2)]
        n_reconnects = int(consumer.lines[-1].split()[-1])
        assert consumer.lines[-1].startswith(f"done {SCENES * 3} ") and n_reconnects >= 1
        print(f"killed at {killed_at} frames; consumer reconnected {n_reconnects} time(s); {len(ids)} frames once each")
    finally:
        srv.stop()


@pytest.mark.slow
def test_dataloader_with_two_workers_survives_sigkill_and_restart(tmp_path):
    pytest.importorskip("torch")
    srv = Server(tmp_path / "root").start()
    try:
        c = srv.client()
        jid = c.submit(spec_yaml({"dataset": {**JOB, "seed": 43}, "camera": CAMERA}))
        consumer = Consumer(srv, jid, "--workers", "2", "--shuffle", "3", "--seed", "5")
        killed_at = _kill_restart(srv, c, jid, consumer, 1)
        rc, err = consumer.finish(600)
        assert rc == 0, err[-2000:]
        ds = srv.root / "jobs" / jid / "dataset"
        ids = consumer.ids()
        assert len(ids) == len(set(ids)) == SCENES * 3 and sorted(ids) == _all_ids(ds)
        # reproducible: an undisturbed DataLoader over the finished job gives the same sequence
        again = Consumer(srv, jid, "--workers", "2", "--shuffle", "3", "--seed", "5")
        rc2, err2 = again.finish(300)
        assert rc2 == 0, err2[-2000:]
        assert again.ids() == ids
        print(f"killed at {killed_at} frames; {len(ids)} frames once each over 2 workers, order reproduced")
    finally:
        srv.stop()
