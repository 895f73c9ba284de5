"""What every worker runs, whatever the executor: a warm producer that renders batches of frames.

A task is a pure function of (spec, seed, scene, frames): the worker renders each frame that is
not complete on disk yet, writes it atomically into the final layout (meta last) and returns,
per frame, the ids in its label image and the sha256 of every file written. Start-up (assets,
renderer, sensor) is paid once per worker, not per task.
"""

from __future__ import annotations

import hashlib
import json
import os
import socket
import threading
import time
from dataclasses import dataclass, field

from synth.errors import SynthError

# Test hook: "scene:frame[,scene:frame...]" frames whose rendering raises (a task that always
# fails). The coordinator reads it and passes it to the workers (they may run on other hosts).
FAULT_ENV = "SYNTH_INJECT_FAULT"


@dataclass
class WorkerConfig:
    spec_json: str
    name: str
    out: str
    threads: int = 1
    faults: list[tuple[int, int]] = field(default_factory=list)


@dataclass
class TaskSpec:
    id: int
    scene: int
    frames: list[int]


@dataclass
class TaskResult:
    id: int
    frames: list[dict]            # scene, frame, objects, files, written
    timings: list[dict]           # per frame, stage -> seconds
    rss_mb: float
    host: str
    pid: int
    worker_frames: int = 0        # frames this worker has rendered since it started


def parse_faults(text: str | None) -> list[tuple[int, int]]:
    out = []
    for part in (text or "").split(","):
        if part.strip():
            s, f = part.split(":")
            out.append((int(s), int(f)))
    return out


def rss_mb() -> float:
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024
    except OSError:
        pass
    return 0.0


class BatchRenderer:
    """One worker's warm state and the task function."""

    def __init__(self, cfg: WorkerConfig):
        os.environ["LP_NUM_THREADS"] = str(cfg.threads)       # llvmpipe: one thread per worker
        import cv2
        cv2.setNumThreads(cfg.threads)
        from synth.dataset.layout import DTTDWriter
        from synth.pipeline import FrameProducer
        from synth.spec import parse_spec
        self.cfg = cfg
        try:
            self.spec = parse_spec(json.loads(cfg.spec_json), cfg.name)
            self.producer = FrameProducer(self.spec, cfg.name)
        except SynthError:
            raise
        except Exception as exc:
            raise SynthError(f"{cfg.name}: backend {self.spec.backend if hasattr(self, 'spec') else '?'!r} failed "
                             f"to start in a worker: {type(exc).__name__}: {exc}") from None
        self.writer = DTTDWriter(cfg.out)
        self.faults = set(map(tuple, cfg.faults))
        self.host = socket.gethostname()
        self.frames_done = 0

    def run(self, task: TaskSpec) -> TaskResult:
        from synth.pipeline import scene_name
        name = scene_name(self.spec, task.scene)
        frames, timings = [], []
        for f in task.frames:
            if self.writer.is_complete(name, f):        # written by an earlier attempt
                continue
            if (task.scene, f) in self.faults:
                raise RuntimeError(f"injected fault at scene {task.scene} frame {f} ({FAULT_ENV})")
            t: dict = {}
            rec = self.producer.produce(task.scene, f, t)
            t0 = time.perf_counter()
            files = self.writer.encode(rec)
            t1 = time.perf_counter()
            self.writer.write_frame(rec, files)
            t["encode"], t["write"] = t1 - t0, time.perf_counter() - t1
            frames.append({"scene": name, "frame": f, "objects": rec.objects(), "written": time.time(),
                           "files": {n: hashlib.sha256(data).hexdigest() for n, data in files}})
            timings.append(t)
            self.frames_done += 1
        return TaskResult(task.id, frames, timings, rss_mb(), self.host, os.getpid(), self.frames_done)

    def close(self) -> None:
        self.producer.close()


def die_with_parent(parent_pid: int) -> None:
    """End this process when the coordinator ends, even by kill -9: the kernel's parent-death
    signal (Linux), and a watchdog thread for anything that escapes it (re-parenting)."""
    try:
        import ctypes
        import signal
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, signal.SIGKILL)                  # PR_SET_PDEATHSIG
    except Exception:       # not Linux: the watchdog alone
        pass
    if os.getppid() != parent_pid:                     # the parent died before prctl took effect
        os._exit(1)

    def watch():
        while True:
            if os.getppid() != parent_pid:
                os._exit(1)
            time.sleep(0.5)
    threading.Thread(target=watch, name="synth-parent-watchdog", daemon=True).start()


def local_worker_main(conn, cfg: WorkerConfig, parent_pid: int, recycle_frames: int | None,
                      memory_limit_mb: float | None) -> None:
    """A local pool worker: receive TaskSpecs on ``conn``, answer ("done", TaskResult, retire)
    or ("error", text); first message ("ready", pid, host) or ("start_error", text)."""
    die_with_parent(parent_pid)
    import signal
    signal.signal(signal.SIGINT, signal.SIG_IGN)       # Ctrl-C is the coordinator's to handle
    try:
        worker = BatchRenderer(cfg)
    except SynthError as exc:
        conn.send(("start_error", str(exc)))
        return
    except Exception as exc:
        conn.send(("start_error", f"{cfg.name}: a worker failed to start: {type(exc).__name__}: {exc}"))
        return
    conn.send(("ready", os.getpid(), worker.host))
    while True:
        try:
            task = conn.recv()
        except EOFError:
            break
        if task is None:
            break
        try:
            res = worker.run(task)
        except SynthError as exc:              # bad input or environment (full disk): ends the job
            conn.send(("error", str(exc), True))
            continue
        except Exception as exc:
            conn.send(("error", f"{type(exc).__name__}: {exc}", False))
            continue
        retire = _retire_reason(worker.frames_done, res.rss_mb, recycle_frames, memory_limit_mb)
        conn.send(("done", res, retire))
        if retire:
            break
    worker.close()


def _retire_reason(frames: int, rss: float, recycle_frames: int | None, memory_limit_mb: float | None) -> str | None:
    if recycle_frames and frames >= recycle_frames:
        return f"recycled after {frames} frames"
    if memory_limit_mb and rss > memory_limit_mb:
        return f"recycled at {rss:.0f} MB resident (limit {memory_limit_mb:.0f} MB)"
    return None
