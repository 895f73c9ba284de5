"""Frames for training, as they are rendered: :class:`FrameStream`.

```python
from synth.client import Client
from synth.stream import FrameStream
for fr in FrameStream(Client(url, token), job_id, shuffle_buffer=64, seed=0):
    fr["color"], fr["depth"], fr["label"], fr["poses"], fr["intrinsic"], fr["distortion"]
```

A stream reads a job of a running service (it yields frames while the job renders and ends
when the job has ended and every complete frame was yielded) or a dataset folder on disk.
Each complete frame is yielded exactly once. The order is reproducible: frames are taken in
the job's plan order (a frame that completes early waits for the ones before it; when the job
ends, whatever completed is released in plan order), then shuffled through a buffer of
``shuffle_buffer`` frames by a generator seeded with ``seed``, so the same seed over the same
set of frames gives the same sequence whatever the render timing.

A stream over a service rides through a restart of the server (killed, restarted, the job
resumed): a request that cannot reach it, or a 502/503 answer, is retried with exponential
backoff (0.2 s doubling to 5 s) for up to ``reconnect_s`` seconds without an answer, then the
frame list is read again from the start and every frame already yielded is skipped, so each
frame is yielded exactly once and the order stays the job's plan order (and the shuffle the
seed's) whatever the restarts. ``reconnects`` counts them.

Splitting: ``shard=(k, n)`` yields the frames whose plan index is ``k`` mod ``n``; under a
PyTorch ``DataLoader`` with workers (when torch is installed, ``FrameStream`` is a
``torch.utils.data.IterableDataset``), each worker additionally takes its own share. Shares
are disjoint and cover every frame. torch is not a dependency.
"""

from __future__ import annotations

import heapq
import json
import time
from pathlib import Path
from typing import Iterator

import cv2
import numpy as np

from synth.dataset.layout import CAM_SCALE, FrameMeta, META_GLOB, frame_file, frame_stem, meta_frame

try:  # optional: usable as a torch IterableDataset where torch exists
    from torch.utils.data import IterableDataset as _Base
    from torch.utils.data import get_worker_info as _worker_info
except ImportError:  # pragma: no cover - depends on the environment
    _Base = object

    def _worker_info():
        return None


def decode_frame(color: bytes, depth: bytes, label: bytes, meta: bytes, cam_scale: float = CAM_SCALE) -> dict:
    """A frame's files as arrays: colour RGB uint8, depth float32 metres (0 = none), label uint16,
    poses {class id: 4x4 float64}, intrinsic 3x3, distortion (k,) and the meta record."""
    bgr = cv2.imdecode(np.frombuffer(color, np.uint8), cv2.IMREAD_COLOR)
    d = cv2.imdecode(np.frombuffer(depth, np.uint8), cv2.IMREAD_UNCHANGED)
    lab = cv2.imdecode(np.frombuffer(label, np.uint8), cv2.IMREAD_UNCHANGED)
    m = json.loads(meta)
    fm = FrameMeta.from_json(m)                      # the layout's reading of the meta record
    return {"color": bgr[:, :, ::-1].copy(), "depth": d.astype(np.float32) * np.float32(cam_scale), "label": lab,
            "objects": np.asarray(fm.objects, np.int64),
            "poses": {int(k): np.asarray(v, np.float64) for k, v in fm.object_poses.items()},
            "intrinsic": np.asarray(fm.intrinsic, np.float64),
            "distortion": np.asarray(fm.distortion, np.float64), "meta": m}


class FrameStream(_Base):
    def __init__(self, source, job_id: str | None = None, shuffle_buffer: int = 0, seed: int = 0,
                 shard: tuple[int, int] = (0, 1), poll_s: float = 0.2, timeout: float | None = None,
                 reconnect_s: float = 300.0):
        """``source``: a :class:`synth.client.Client` (with ``job_id``) or a dataset folder.
        ``reconnect_s``: how long to keep retrying an unreachable server before giving up."""
        k, n = shard
        if n < 1 or not 0 <= k < n:
            raise ValueError(f"shard: {shard!r}: need 0 <= k < n")
        if shuffle_buffer < 0:
            raise ValueError("shuffle_buffer: must be >= 0")
        if not isinstance(source, (str, Path)) and job_id is None:
            raise ValueError("job_id: needed when reading from a service")
        self.source, self.job_id = source, job_id
        self.shuffle_buffer, self.seed, self.shard = shuffle_buffer, seed, (k, n)
        self.poll_s, self.timeout = poll_s, timeout
        if not reconnect_s >= 0:
            raise ValueError("reconnect_s: must be >= 0")
        self.reconnect_s = reconnect_s
        self.reconnects = 0

    # --- which share this iterator yields ---------------------------------------------------
    def _share(self) -> tuple[int, int]:
        k, n = self.shard
        w = _worker_info()
        if w is None or w.num_workers <= 1:
            return k, n
        return k * w.num_workers + w.id, n * w.num_workers

    def __iter__(self) -> Iterator[dict]:
        k, n = self._share()
        ordered = self._ordered(k, n)
        rng = np.random.default_rng([self.seed, k, n])
        if self.shuffle_buffer <= 1:
            yield from ordered
            return
        buf: list[dict] = []
        for fr in ordered:
            buf.append(fr)
            if len(buf) >= self.shuffle_buffer:
                i = int(rng.integers(len(buf)))
                buf[i], buf[-1] = buf[-1], buf[i]
                yield buf.pop()
        while buf:
            i = int(rng.integers(len(buf)))
            buf[i], buf[-1] = buf[-1], buf[i]
            yield buf.pop()

    # --- frames in plan order ---------------------------------------------------------------
    def _ordered(self, k: int, n: int) -> Iterator[dict]:
        if isinstance(self.source, (str, Path)):
            yield from self._from_folder(Path(self.source), k, n)
        else:
            yield from self._from_job(k, n)

    def _from_folder(self, root: Path, k: int, n: int) -> Iterator[dict]:
        metas = sorted((root / "data").glob(f"*/data/{META_GLOB}"))
        if not metas:
            from synth.errors import SynthError
            raise SynthError(f"{root}: no complete frames (not a dataset in the unified layout?)")
        for i, p in enumerate(metas):      # sorted scene/frame names are the plan order
            if i % n != k:
                continue
            f = meta_frame(p.name)
            d = p.parent
            fr = decode_frame(*((d / frame_file(k, f)).read_bytes() for k in ("color", "depth", "label")), p.read_bytes())
            fr["id"] = f"{d.parent.name}/{frame_stem(f)}"
            fr["index"] = i
            yield fr

    def _retrying(self, call, *args):
        """``call(*args)``, retried with backoff while the server is unreachable or restarting
        (502/503); True as second value when it had to reconnect."""
        from synth.errors import ConnectionLost, SynthError
        delay, first_fail, lost = 0.2, None, False
        while True:
            try:
                return call(*args), lost
            except SynthError as exc:          # the client's ConnectionLost, or its ServiceError (.status)
                if not isinstance(exc, ConnectionLost) and getattr(exc, "status", None) not in (502, 503):
                    raise
                now = time.monotonic()
                first_fail = first_fail if first_fail is not None else now
                if now - first_fail > self.reconnect_s:
                    raise
                lost = True
                time.sleep(delay)
                delay = min(delay * 2, 5.0)

    def _from_job(self, k: int, n: int) -> Iterator[dict]:
        c, job = self.source, self.job_id
        deadline = None if self.timeout is None else time.monotonic() + self.timeout
        after = 0
        pending: list[tuple[int, str, dict]] = []    # heap of (plan index, id, entry) not yet yielded
        next_index = k                               # the next plan index of this share
        seen: set[str] = set()                       # listed (pending or yielded): never twice
        while True:
            page, lost = self._retrying(c.frames, job, after)
            if lost:
                # a restarted server: read its list again from the start; what was seen is skipped
                self.reconnects += 1
                if after:
                    after = 0
                    continue
            for e in page["frames"]:
                after = e["seq"]
                if e["index"] % n != k or e["id"] in seen:
                    continue
                seen.add(e["id"])
                heapq.heappush(pending, (e["index"], e["id"], e))
            ended = page["complete"]
            while pending and (ended or pending[0][0] == next_index):
                idx, _, e = pending[0]
                fr, lost = self._retrying(self._fetch, e)
                self.reconnects += lost
                heapq.heappop(pending)
                next_index = idx + n
                yield fr
            if ended and not pending:
                return
            if page["frames"] and len(page["frames"]) >= 1000:
                continue                              # more pages waiting: no sleep
            if deadline is not None and time.monotonic() > deadline:
                raise TimeoutError(f"job {job}: stream did not end within {self.timeout} s")
            time.sleep(self.poll_s)

    def _fetch(self, e: dict) -> dict:
        c, job, f = self.source, self.job_id, e["files"]
        fr = decode_frame(c.file(job, f["color"]), c.file(job, f["depth"]), c.file(job, f["label"]),
                          c.file(job, f["meta"]))
        fr["id"] = e["id"]
        fr["index"] = e["index"]
        return fr
