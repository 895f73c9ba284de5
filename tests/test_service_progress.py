"""What the service shows while a job runs: a contact sheet of the frames already written (no
error in the log for a job whose scene_meta.yaml is not written yet), and an ETA from observed
throughput only - none while nothing but start-up has been observed."""

from __future__ import annotations

import time

import cv2
import numpy as np
import pytest

from service_helpers import Server, spec_yaml


@pytest.mark.slow
def test_running_job_shows_a_contact_sheet_and_an_observed_eta(tmp_path):
    srv = Server(tmp_path / "root").start()
    try:
        c = srv.client()
        jid = c.submit(spec_yaml({"dataset": {"scenes": 8, "seed": 3}, "camera": {"resolution": [640, 360]}}))
        progress, sheet = [], None
        for ev in c.events(jid, timeout=600):
            if ev.event != "progress":
                continue
            progress.append((time.monotonic(), ev.data))
            if sheet is None and ev.data["state"] == "running":
                st = c.status(jid)
                if st["contact_sheet"] and st["state"] == "running":
                    sheet = (st["frames_done"], c.file(jid, st["contact_sheet"]))
        end = time.monotonic()
        assert c.status(jid)["state"] == "done"
        assert sheet is not None, "no contact sheet while the job ran"
        img = cv2.imdecode(np.frombuffer(sheet[1], np.uint8), cv2.IMREAD_COLOR)
        assert img is not None and img.shape[0] > 50 and img.std() > 5        # a picture, not a blank
        assert "contact sheet of" not in srv.read_log(), srv.read_log()[-2000:]
        # the ETA: none before throughput was observed (after the first frames), then close to the truth
        running = [(t, d) for t, d in progress if d["state"] == "running"]
        first = next((t, d) for t, d in running if d["eta_seconds"] is not None)
        assert all(d["eta_seconds"] is None for t, d in running if d["frames_done"] == 0)
        took = end - first[0]
        print(f"first ETA {first[1]['eta_seconds']} s at {first[1]['frames_done']} frames; the rest took {took:.1f} s")
        assert first[1]["eta_seconds"] < 4 * took + 10, (first, took)
    finally:
        srv.stop()
