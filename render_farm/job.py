"""The coordinator: one job (spec -> dataset folder, or every variant of a sweep -> its
sub-folders) over an executor's workers.

1. Check the spec (nothing is written for a bad one); take the folder's exclusive lock and
   claim it (a folder of another spec, or whose input files changed, is refused); remove the
   temporaries of writers that are gone; write classes, objects/ and cameras/.
2. Plan: every frame of the set (or the first ``--frames``) not complete on disk, in tasks of
   up to ``batch`` frames of one scene. Frames on disk are the truth; the ledger records how
   they got there, so a rerun continues whatever executor ran before.
3. Run: idle workers get tasks; a task that raises is retried after a backoff (1, 2, 4 ... s),
   and quarantined after ``max_attempts``; a worker that dies is replaced and its task retried.
   Frames a failed attempt completed are kept. Progress goes to a callback.
4. Finalise from what is on disk (:func:`finalise`): lists and scene metas for every complete
   frame in the folder, also when the run ends by an error or Ctrl-C.

A sweep is one job of several :class:`Part` s (:func:`run_parts`): every variant's folder is
claimed and planned as above, the tasks of all variants go through one queue (variant by
variant) to one set of workers started once, one ledger in the sweep's folder records them
(each task and frame names its variant), and each variant is finalised as soon as its frames
are settled, so its folder is a complete dataset while the next variants render.
"""

from __future__ import annotations

import json
import os
import shutil
import time
from collections import deque
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from render_farm.executors import Event, create_executor
from render_farm.finalise import complete_in_plan, finalise, frames_on_disk
from render_farm.inputs import run_fingerprint
from render_farm.ledger import LEDGER_FILE, Ledger, TaskRow
from render_farm.preflight import check_spec
from render_farm.worker import FAULT_ENV, TaskSpec, WorkerConfig, parse_faults
from synth.fileio import HOST
from synth.dataset.layout import DTTDWriter, camera_name, scene_name, write_object_table
from synth.errors import SynthError
from synth.pipeline import STAGES
from synth.sampling.placement import asset_scales
from synth.spec.plan import FramePlan, plan_frames


@dataclass
class Progress:
    """What a progress consumer (the CLI bar, the HTTP service) is told after each change."""

    total: int                  # frames this run covers (complete ones included)
    done: int                   # complete now
    skipped: int                # already complete when the run started
    written: int                # written by this run
    failed_tasks: int           # tasks waiting for a retry
    quarantined: int            # tasks given up
    workers: int                # workers up
    elapsed: float              # seconds since the run started
    rate: float                 # frames written per second by this run
    eta: float | None           # seconds left at that rate


@dataclass
class RunSummary:
    written: int = 0
    skipped: int = 0
    seconds: float = 0.0
    stage_ms: dict = field(default_factory=dict)
    out: Path | None = None
    executor: str = "local"
    workers: int = 0
    startup_s: float = 0.0        # until the first frame was written (Ray start-up, kernels, tables included)
    hosts: list[str] = field(default_factory=list)
    quarantined: list[dict] = field(default_factory=list)   # scene, frames, attempts, error, variant
    worker_s: float = 0.0         # the summed time workers spent on its tasks
    # frames written twice whose files differ beyond the dataset's guarantee (synth.dataset.reproducible)
    conflicts: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.quarantined and not self.conflicts


# --- planning --------------------------------------------------------------------------------

def default_batch(spec, todo: int, workers: int) -> int:
    """Frames per task: a scene (the sampler's per-scene setup is then built once), at most
    enough that every worker gets about four tasks (a short job still spreads)."""
    per_worker = max(1, -(-todo // (4 * max(1, workers))))
    return max(1, min(spec.dataset.frames_per_scene, per_worker, 32))


def plan_tasks(todo, batch: int):
    """Tasks (scene, frames) of up to ``batch`` consecutive frames of one scene, yielded as the
    (lazy) ``todo`` of (scene, frame) is consumed."""
    cur: tuple[int, list[int]] | None = None
    for s, f in todo:
        if cur is not None and cur[0] == s and len(cur[1]) < batch:
            cur[1].append(f)
        else:
            if cur is not None:
                yield cur
            cur = (s, [f])
    if cur is not None:
        yield cur


# --- the job ---------------------------------------------------------------------------------

@dataclass
class Part:
    """One dataset of a job: the whole run (label ``""``) or one sweep variant (its label, its
    sub-folder ``out``). A job of several parts has one ledger, one executor start and one set of
    workers; every task names its part's label."""

    label: str
    spec: object
    out: Path
    # filled in by the job
    writer: object = None
    planned: "FramePlan | None" = None
    todo: object = None
    n_todo: int = 0
    settled: int = 0             # frames of n_todo written, or given up (quarantined), so far
    finalised: bool = False
    started: float | None = None    # its first task's dispatch (perf_counter)
    last: float | None = None       # its last task's end
    worker_s: float = 0.0
    summary: RunSummary | None = None
    stage_times: dict = field(default_factory=dict)


def run_parts(name: str, parts: list[Part], root: str | Path, frames: int | None = None, workers: int | None = None,
              executor: str = "local", address: str | None = None, batch: int | None = None,
              max_attempts: int = 3, backoff_s: float = 1.0, recycle_frames: int | None = None,
              memory_limit_mb: float | None = None, progress: Callable[[Progress], None] | None = None,
              on_part_done: Callable[[Part], None] | None = None) -> dict[str, RunSummary]:
    """One job over ``parts`` (a dataset, or every variant of a sweep), its ledger in ``root``:
    one executor start, workers shared by all parts, tasks of all parts in one queue (in part
    order). Each part's folder is claimed and finalised from disk as soon as its frames are
    settled, then ``on_part_done(part)`` is called (``part.summary`` is its result: frames
    written/skipped, quarantined tasks; ``seconds`` its span from first task to last, and
    ``worker_s`` the summed worker time of its tasks). Returns label -> RunSummary."""
    root = Path(root)
    if max_attempts < 1:
        raise SynthError("--max-attempts: must be >= 1")
    sweep = not (len(parts) == 1 and parts[0].out == root)
    checked = [check_spec(p.spec, name) for p in parts]          # before anything is written
    ex = create_executor(executor, address)      # an unknown executor is refused before writing too
    prints = [run_fingerprint(p.spec, name, lib, sampler) for p, (lib, sampler) in zip(parts, checked)]
    with ExitStack() as stack:
        if sweep:                                # the job's folder (the ledger's): one job at a time
            stack.enter_context(DTTDWriter(root).lock())
        for p, (library, sampler), fingerprint in zip(parts, checked, prints):
            p.writer = writer = DTTDWriter(p.out)
            before = _start_snapshot(p.out)          # taken before the lock creates the folder
            stack.enter_context(writer.lock())
            stack.enter_context(_undone_if_start_fails(writer, p.out, before))
            writer.claim(fingerprint)
            writer.remove_stale_temporaries()       # only those whose writer is gone
            write_object_table(writer, {a.id: a.name for a in library})   # classes.txt + objects/objectids.csv
            scales = asset_scales(sampler.groups)
            for a in library:
                writer.write_object(a.name, a.mesh_path, a.points_path, a.info, scale=scales.get(a.id, 1.0))
            cam = sampler.camera
            writer.write_camera(camera_name(p.spec), cam.K, list(cam.distortion))
            p.planned = plan_frames(p.spec, frames)
            skipped = complete_in_plan(p.out, p.spec, p.planned)
            p.n_todo = len(p.planned) - skipped
            # The frames left, lazily: a fresh folder needs no look at the disk per frame.
            p.todo = _frames_left(p, skipped, scene_name)
            p.summary = RunSummary(skipped=skipped, out=p.out, executor=executor)
        if sweep:
            stack.enter_context(_ledger_undone_if_start_fails(root, parts))
        ledger = Ledger.open(root)
        try:
            meta = dict(spec=name, out=str(root.resolve()))
            if sweep:
                meta["sweep"] = "1"
            else:
                meta["fingerprint"] = json.dumps(prints[0], sort_keys=True)
            ledger.set_meta(**meta)
            planned = sum(len(p.planned) for p in parts)
            run = ledger.start_run(executor, address, HOST, os.getpid(), planned, sum(p.summary.skipped for p in parts))
            ledger.add_variants(run, [(p.label, _rel(p.out, root), len(p.planned), p.summary.skipped)
                                      for p in parts])
            job = RunSummary(skipped=sum(p.summary.skipped for p in parts), out=root, executor=executor)
            state, status = "interrupted", 130
            try:
                _dispatch(name, parts, ex, ledger, run, workers, batch, max_attempts, backoff_s, recycle_frames,
                          memory_limit_mb, progress, job, planned, on_part_done)
                state, status = ("done", 0) if job.ok else ("failed", 1)
            except SynthError:
                state, status = "interrupted", 2
                raise
            finally:
                try:
                    for p in parts:             # after an error or Ctrl-C too: the index covers what is on disk
                        if not p.finalised:
                            ended = state != "interrupted"      # every task done or quarantined
                            _finish_part(p, ledger, run, job, on_part_done if ended else None, ended,
                                         whole=not sweep)
                except SynthError:
                    if state == "interrupted":   # the run's own error is on its way: report that one
                        pass                     # (e.g. a full disk names the frame, not the list after it)
                    else:
                        raise
                finally:
                    ledger.finish_run(run, state, status)
        finally:
            ledger.close(checkpoint=True)
    return {p.label: p.summary for p in parts}


def _rel(folder: Path, root: Path) -> str:
    try:
        return folder.relative_to(root).as_posix()
    except ValueError:
        return str(folder)


@contextmanager
def _ledger_undone_if_start_fails(root: Path, parts: list[Part]):
    """A sweep whose start fails before any frame of any variant leaves no ledger behind (the
    variants' folders are undone by :func:`_undone_if_start_fails`)."""
    existed = (root / LEDGER_FILE).exists()
    try:
        yield
    except Exception:
        if not existed and not any(p.writer.has_frames() for p in parts):
            for suffix in ("", "-wal", "-shm", "-journal"):
                (root / (LEDGER_FILE + suffix)).unlink(missing_ok=True)
        raise


def _frames_left(p: Part, skipped: int, scene_name):
    return (t for t in p.planned if not (skipped and p.writer.is_complete(scene_name(p.spec, t[0]), t[1])))


def _finish_part(p: Part, ledger: Ledger, run: int, job: RunSummary, on_done, complete: bool,
                 whole: bool = False) -> None:
    """Finalise a part's folder from disk and complete its summary: its frames are settled
    (``complete``: each written or quarantined), or the job is ending by an error or Ctrl-C."""
    p.finalised = True
    s = p.summary
    s.workers, s.startup_s, s.hosts = job.workers, job.startup_s, list(job.hosts)
    if whole:                                    # a plain dataset: the whole run, start-up included
        s.seconds = job.seconds
    else:                                        # a variant: its first task's start to its last's end
        s.seconds = (p.last - p.started) if p.started is not None and p.last is not None else 0.0
    s.worker_s = p.worker_s
    s.stage_ms = {k: 1000 * float(np.median(p.stage_times[k])) for k in STAGES if p.stage_times.get(k)}
    p.stage_times = {}                           # its medians are kept (a sweep's memory stays bounded)
    s.quarantined = ledger.quarantined(run, p.label)
    finalise(p.out, p.spec, ledger, p.label)
    if complete:
        state = "failed" if s.quarantined else "done"
    else:                                        # the job ended by an error or Ctrl-C
        state = "interrupted" if p.started is not None else "pending"
    ledger.variant_finished(run, p.label, state, s.written, p.worker_s)
    if on_done is not None:
        on_done(p)


# Tasks enter the ledger in chunks of this many as the queue runs low (never the whole plan).
TASK_CHUNK = 256
# Stage timings (the summary's medians) are kept for this many most recent frames.
STAGE_SAMPLES = 10_000


def _start_snapshot(out: Path) -> tuple[Path | None, set[str]]:
    """(the topmost folder of ``out``'s path that does not exist yet, or None; the names in
    ``out`` when it exists)."""
    p, top = out.absolute(), None
    while not p.exists() and p != p.parent:
        p, top = p.parent, p
    return top, (set(os.listdir(out)) if top is None and out.is_dir() else set())


@contextmanager
def _undone_if_start_fails(writer, out: Path, snapshot: tuple[Path | None, set[str]]):
    """A start that fails (a renderer that cannot be built, a worker that dies starting, a full
    disk before the first frame) leaves the folder as it was: no folder when there was none,
    only what was there before otherwise. A folder holding any complete frame is kept whole.
    Entered holding the folder's lock; ``snapshot``: :func:`_start_snapshot` before it."""
    created, before = snapshot
    try:
        yield
    except Exception:
        if not writer.has_frames():
            _undo_start(out, created, before)
        raise


def _undo_start(out: Path, created: Path | None, before: set[str]) -> None:
    """Remove what a failed start wrote (best effort: the run's own error is what gets reported)."""
    try:
        if created is not None:
            shutil.rmtree(created, ignore_errors=True)
            return
        for name in set(os.listdir(out)) - before:
            p = out / name
            if p.is_dir() and not p.is_symlink():
                shutil.rmtree(p, ignore_errors=True)
            else:
                p.unlink(missing_ok=True)
    except OSError:
        pass


def _dispatch(name, parts: list[Part], ex, ledger: Ledger, run: int, workers, batch, max_attempts, backoff_s,
              recycle_frames, memory_limit_mb, progress, job: RunSummary, total: int, on_part_done) -> None:
    t_start = time.perf_counter()
    t_wall = time.time()               # frames carry the wall time they were written at
    n_quarantined = 0
    early = len(parts) > 1                # a sweep: each variant is finalised as soon as its frames settle
    by_label = {p.label: p for p in parts}

    def report(n_workers: int, failed: int) -> None:
        if progress is None:
            return
        el = time.perf_counter() - t_start
        rate = job.written / el if el > 0 else 0.0
        left = total - job.skipped - job.written
        progress(Progress(total, job.skipped + job.written, job.skipped, job.written, failed,
                          n_quarantined, n_workers, el, rate, left / rate if rate > 0 else None))

    def settle(p: Part, n: int) -> None:
        p.settled += n
        if early and not p.finalised and p.settled >= p.n_todo:
            p.last = time.perf_counter()
            _finish_part(p, ledger, run, job, on_part_done, True)

    n_todo = sum(p.n_todo for p in parts)
    if early:
        for p in parts:
            if p.n_todo <= 0:
                settle(p, 0)
    if n_todo <= 0:
        report(0, 0)
        job.seconds = 0.0
        return
    faults = parse_faults(os.environ.get(FAULT_ENV))
    first = next(p for p in parts if p.n_todo > 0)
    cfg = WorkerConfig(name, {p.label: (json.dumps(p.spec.model_dump(mode="json")), str(p.out)) for p in parts},
                       first.label, faults=faults)
    want = max(1, min(workers or os.cpu_count() or 1, n_todo))

    def plan():
        """(part, scene, frames) of every part in order, made lazily as the queue needs them."""
        for p in parts:
            if p.n_todo > 0:
                b = batch or default_batch(p.spec, p.n_todo, want)
                for sc, fs in plan_tasks(p.todo, b):
                    yield p, sc, fs

    pending = plan()
    tasks: dict[int, TaskRow] = {}       # tasks in the queue, in flight or waiting for a retry
    queue: deque[TaskRow] = deque()

    def refill() -> bool:
        """Top the queue up from the plan; False once the plan is used up."""
        nonlocal pending
        if pending is None:
            return False
        if len(queue) >= 2 * want:
            return True
        chunk = []
        for p, sc, fs in pending:
            chunk.append((sc, scene_name(p.spec, sc), fs, p.label))
            if len(chunk) >= TASK_CHUNK:
                break
        if chunk:
            rows = ledger.add_tasks(run, chunk)
            tasks.update((t.id, t) for t in rows)
            queue.extend(rows)
        if len(chunk) < TASK_CHUNK:
            pending = None
        return bool(chunk) or pending is not None

    refill()
    retry: list[tuple[float, TaskRow]] = []
    idle: list[str] = []
    up: dict[str, Event] = {}
    in_flight: dict[int, str] = {}
    try:
        n = ex.start(cfg, want, recycle_frames, memory_limit_mb)
        ledger.set_run_workers(run, n)
        job.workers = n
        report(0, 0)
        while queue or retry or in_flight or refill():
            refill()
            now = time.time()
            for item in [r for r in retry if r[0] <= now]:
                retry.remove(item)
                queue.append(item[1])
            while idle and queue:
                t, w = queue.popleft(), idle.pop(0)
                ledger.task_started(t, w, up[w].host, up[w].pid)
                p = by_label[t.variant]
                if p.started is None:
                    p.started = time.perf_counter()
                    ledger.variant_started(run, p.label)
                    ex.warm_on(p.label)
                in_flight[t.id] = w
                ex.submit(w, TaskSpec(t.id, t.scene, list(t.frames), t.variant))
            wait = 0.5 if not retry else max(0.01, min(0.5, min(r[0] for r in retry) - time.time()))
            events = ex.poll(wait)
            for ev in events:
                if ev.kind == "ready":
                    up[ev.worker] = ev
                    idle.append(ev.worker)
                    ledger.worker_up(run, ev.worker, ex.name, ev.host, ev.node, ev.pid, ev.device)
                    if ev.host and ev.host not in job.hosts:
                        job.hosts.append(ev.host)
                    continue
                task = tasks.get(ev.task) if ev.task is not None else None
                if task is not None:
                    in_flight.pop(task.id, None)
                p = by_label[task.variant] if task is not None else None
                if ev.kind == "done":
                    res = ev.result
                    if not job.startup_s and res.frames:       # "first up": the first frame on disk
                        job.startup_s = max(min(f.get("written", time.time()) for f in res.frames) - t_wall, 1e-3)
                    job.conflicts += ledger.frames_written(run, task.id, ev.worker, res.host, res.frames, task.variant,
                                                           p.spec.backend)
                    ledger.task_done(task, len(res.frames), ev.worker, res.rss_mb)
                    tasks.pop(task.id, None)
                    job.written += len(res.frames)
                    p.summary.written += len(res.frames)
                    p.worker_s += res.seconds
                    for t in res.timings:
                        for k, v in t.items():
                            p.stage_times.setdefault(k, deque(maxlen=STAGE_SAMPLES)).append(v)
                    if ev.retired:
                        ledger.worker_down(ev.worker, "retired", ev.retired)
                        up.pop(ev.worker, None)
                    else:
                        idle.append(ev.worker)
                    settle(p, len(task.frames))
                    continue
                # "failed" (the task raised) or "lost" (the worker died)
                if ev.kind == "lost":
                    ledger.worker_down(ev.worker, "lost", ev.error or "died")
                    up.pop(ev.worker, None)
                    if ev.worker in idle:
                        idle.remove(ev.worker)
                else:
                    idle.append(ev.worker)
                if task is None:
                    continue
                if ev.kind == "failed" and ev.fatal:
                    raise SynthError(ev.error)
                kept = frames_on_disk(p.writer, task.scene_name, task.frames)
                if kept:                     # frames the failed attempt completed stay
                    job.conflicts += ledger.frames_written(run, task.id, ev.worker, up.get(ev.worker, ev).host, kept,
                                                           task.variant, p.spec.backend)
                    job.written += len(kept)
                    p.summary.written += len(kept)
                    done_f = {k["frame"] for k in kept}
                    ledger.task_pending(task, [f for f in task.frames if f not in done_f])
                if not task.frames:
                    ledger.task_done(task, len(kept), ev.worker, None)
                    tasks.pop(task.id, None)
                    settle(p, len(kept))
                    continue
                if task.attempts >= max_attempts:
                    ledger.task_failed(task, ev.error, True, 0)
                    tasks.pop(task.id, None)
                    n_quarantined += 1
                    settle(p, len(kept) + len(task.frames))
                else:
                    at = time.time() + backoff_s * 2 ** (task.attempts - 1)
                    ledger.task_failed(task, ev.error, False, at)
                    retry.append((at, task))
                    settle(p, len(kept))
            if events:
                report(len(up), len(retry))
    finally:
        ex.shutdown()
        job.seconds = time.perf_counter() - t_start
    job.quarantined = ledger.quarantined(run)
