"""What every worker runs, whatever the executor: a warm producer that renders batches of frames.

A task is a pure function of (spec, seed, scene, frames): the worker renders each frame that is
not complete on disk yet, writes it atomically into the final layout (meta last) and returns,
per frame, the ids in its label image and the sha256 of every file written. Start-up (assets,
renderer, sensor) is paid once per worker, not per task.

A job may hold several datasets (the variants of a sweep, :class:`WorkerConfig` ``parts``); a
task names its variant and any worker renders any variant. The worker keeps the producers of
the last :data:`PRODUCERS_KEPT` variants it rendered (sampler, distortion maps), and shares
between variants what does not depend on the swept fields: the asset library (same asset
sources), the renderer with its uploaded meshes, textures and environment maps (same backend,
render settings and depth range) and the sensor model with its geometry (same sensor name and
parameters) - so the switch to the next variant, or back to an
earlier one for a retry, costs no new start-up in the common case.
"""

from __future__ import annotations

import ctypes
import hashlib
import json
import os
import signal
import socket
import sys
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass, field

import cv2

from synth import determinism
from synth.dataset.layout import DTTDWriter, scene_name
from synth.dataset.reproducible import TOLERANT_COLOUR, fingerprint
from synth.errors import SynthError
from synth.pipeline import FrameProducer, load_library, renderer_for, renderer_key
from synth.sensors import create_sensor
from synth.spec import parse_spec

# Test hook: "scene:frame[,scene:frame...]" frames whose rendering raises (a task that always
# fails). The coordinator reads it and passes it to the workers (they may run on other hosts).
FAULT_ENV = "SYNTH_INJECT_FAULT"
# Producers (one per variant) a worker keeps warm; older ones are closed (bounded memory).
PRODUCERS_KEPT = 3


@dataclass
class WorkerConfig:
    """``parts``: variant label -> (spec JSON, output folder); ``first``: the variant a worker
    starts warm on (a plain dataset is the one part ``""``)."""

    name: str
    parts: dict[str, tuple[str, str]]
    first: str = ""
    threads: int = 1
    faults: list[tuple[str | None, int, int]] = field(default_factory=list)

    @classmethod
    def single(cls, spec_json: str, name: str, out: str, **kw) -> "WorkerConfig":
        return cls(name, {"": (spec_json, out)}, "", **kw)


@dataclass
class TaskSpec:
    id: int
    scene: int
    frames: list[int]
    variant: str = ""


@dataclass
class TaskResult:
    id: int
    frames: list[dict]            # scene, frame, objects, files, written
    timings: list[dict]           # per frame, stage -> seconds
    rss_mb: float
    host: str
    pid: int
    worker_frames: int = 0        # frames this worker has rendered since it started
    variant: str = ""
    seconds: float = 0.0          # the task's time in the worker (a variant switch included)


def parse_faults(text: str | None) -> list[tuple[str | None, int, int]]:
    """``scene:frame`` (every variant) or ``variant:scene:frame`` (the variant's label or its
    number, e.g. ``002``), comma-separated."""
    out = []
    for part in (text or "").split(","):
        if part.strip():
            bits = part.strip().split(":")
            v = bits[0] if len(bits) == 3 else None
            out.append((v, int(bits[-2]), int(bits[-1])))
    return out


def _fault_hits(faults, variant: str, scene: int, frame: int) -> bool:
    return any(s == scene and f == frame and (v is None or variant == v or variant.startswith(v + "_"))
               for v, s, f in faults)


def rss_mb() -> float:
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024
    except OSError:
        pass
    return 0.0


def keep_freed_memory() -> bool:
    """Keep freed heap memory in this (worker) process instead of returning it to the OS.

    A frame allocates and frees ~100 MB of images (the Azure Kinect model: render read-backs,
    the depth view, the ToF planes, the transform's buffers). glibc's defaults trim the heap
    after each frame, so the next frame takes the same pages back through page faults, each
    zero-filled by the kernel: ~1,900 faults and 2.5-3 ms of kernel time per Azure Kinect frame,
    ~750 for an ideal one. A fixed mmap threshold (32 MiB) and a 1 GiB trim threshold keep them
    mapped (~450 faults; peak RSS +30 MB). glibc only; elsewhere nothing changes."""
    try:
        libc = ctypes.CDLL("libc.so.6")
        M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3
        return bool(libc.mallopt(M_MMAP_THRESHOLD, 32 << 20) and libc.mallopt(M_TRIM_THRESHOLD, 1 << 30))
    except (OSError, AttributeError):
        return False


class _Part:
    """One variant's warm state in a worker: its spec, producer and writer."""

    def __init__(self, spec, producer, writer, renderer_key: str, sensor_key: str):
        self.spec, self.producer, self.writer = spec, producer, writer
        self.renderer_key, self.sensor_key = renderer_key, sensor_key


class BatchRenderer:
    """One worker's warm state (a producer per recently rendered variant) and the task function."""

    def __init__(self, cfg: WorkerConfig):
        keep_freed_memory()                                   # a worker is a process of its own
        numerics = determinism.status()
        if not numerics["pinned"]:         # its frames may differ from other machines' (synth/determinism.py)
            print(f"synth: warning: worker numerics not pinned to {numerics['profile']}: "
                  + "; ".join(numerics["notes"]), file=sys.stderr, flush=True)
        os.environ["LP_NUM_THREADS"] = str(cfg.threads)       # llvmpipe: one thread per worker
        cv2.setNumThreads(cfg.threads)
        self.cfg = cfg
        self.parts: OrderedDict[str, _Part] = OrderedDict()   # least recently used first
        self.libraries: dict[str, object] = {}               # asset sources (JSON) -> AssetLibrary
        self.renderers: dict[str, object] = {}               # pipeline.renderer_key -> renderer
        self.sensors: dict[str, object] = {}                 # sensor name and parameters (JSON) -> sensor
        self.faults = list(map(tuple, cfg.faults))
        self.host = socket.gethostname()
        self.frames_done = 0
        self.part(cfg.first)                                 # warm on the first variant (start errors now)

    def part(self, variant: str) -> _Part:
        """The variant's producer: kept from an earlier task, else built (the oldest one closed)."""
        if variant in self.parts:
            self.parts.move_to_end(variant)
            return self.parts[variant]
        cfg = self.cfg
        if variant not in cfg.parts:
            raise SynthError(f"{cfg.name}: no sweep variant {variant!r} in this job")
        spec_json, out = cfg.parts[variant]
        spec = None
        try:
            spec = parse_spec(json.loads(spec_json), cfg.name)
            key = json.dumps([spec.asset_library, [str(f) for f in spec.asset_folders]])
            if key not in self.libraries:
                self.libraries[key] = load_library(spec, cfg.name)
            rkey = renderer_key(spec)
            if rkey not in self.renderers:
                self.renderers[rkey] = renderer_for(spec)
            skey = json.dumps(spec.sensor.model_dump(mode="json"), sort_keys=True)      # name and parameters
            if skey not in self.sensors:
                self.sensors[skey] = create_sensor(spec.sensor.name, spec.sensor.params)
            producer = FrameProducer(spec, cfg.name, self.libraries[key], self.renderers[rkey], self.sensors[skey])
        except SynthError:
            raise
        except Exception as exc:
            raise SynthError(f"{cfg.name}: backend {spec.backend if spec is not None else '?'!r} failed "
                             f"to start in a worker: {type(exc).__name__}: {exc}") from None
        self.parts[variant] = p = _Part(spec, producer, DTTDWriter(out, spec.outputs.jpeg_quality), rkey, skey)
        while len(self.parts) > PRODUCERS_KEPT:
            _, old = self.parts.popitem(last=False)
            old.producer.close()
            if all(q.renderer_key != old.renderer_key for q in self.parts.values()):
                self.renderers.pop(old.renderer_key).close()     # no kept variant renders with it
            if all(q.sensor_key != old.sensor_key for q in self.parts.values()):
                self.sensors.pop(old.sensor_key)
        return p

    def run(self, task: TaskSpec) -> TaskResult:
        t_start = time.perf_counter()
        part = self.part(task.variant)
        name = scene_name(part.spec, task.scene)
        frames, timings = [], []
        for f in task.frames:
            if part.writer.is_complete(name, f):        # written by an earlier attempt
                continue
            if _fault_hits(self.faults, task.variant, task.scene, f):
                raise RuntimeError(f"injected fault at scene {task.scene} frame {f} ({FAULT_ENV})")
            t: dict = {}
            rec = part.producer.produce(task.scene, f, t)
            t0 = time.perf_counter()
            files = part.writer.encode(rec)
            t1 = time.perf_counter()
            part.writer.write_frame(rec, files)
            t["encode"], t["write"] = t1 - t0, time.perf_counter() - t1
            entry = {"scene": name, "frame": f, "objects": rec.objects(), "written": time.time(),
                     "files": {n: hashlib.sha256(data).hexdigest() for n, data in files}}
            if part.spec.backend in TOLERANT_COLOUR:   # colour exact only within a tolerance: its fingerprint
                entry["colour"] = fingerprint(rec.color)
            frames.append(entry)
            timings.append(t)
            self.frames_done += 1
        return TaskResult(task.id, frames, timings, rss_mb(), self.host, os.getpid(), self.frames_done,
                          task.variant, time.perf_counter() - t_start)

    def close(self) -> None:
        for p in self.parts.values():
            p.producer.close()
        for r in self.renderers.values():
            r.close()
        self.parts.clear()
        self.renderers.clear()
        self.sensors.clear()


def die_with_parent(parent_pid: int) -> None:
    """End this process when the coordinator ends, even by kill -9: the kernel's parent-death
    signal (Linux), and a watchdog thread for anything that escapes it (re-parenting)."""
    try:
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
