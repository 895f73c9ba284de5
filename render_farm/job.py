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

import hashlib
import json
import operator
import os
import socket
import time
from collections import deque
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from render_farm.executors import Event, create_executor
from render_farm.ledger import Ledger, TaskRow
from render_farm.worker import FAULT_ENV, TaskSpec, WorkerConfig, parse_faults
from synth import __version__
from synth.errors import SynthError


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
    startup_s: float = 0.0        # until the first worker held a warm renderer (Ray start-up included)
    hosts: list[str] = field(default_factory=list)
    quarantined: list[dict] = field(default_factory=list)   # scene, frames, attempts, error, variant
    worker_s: float = 0.0         # the summed time workers spent on its tasks
    # frames written twice whose files differ beyond the dataset's guarantee (synth.dataset.reproducible)
    conflicts: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.quarantined and not self.conflicts


# --- inputs and the run record ---------------------------------------------------------------

def input_files(library, sampler) -> list[Path]:
    """Every file whose content decides the frames or objects/: each asset's model, material,
    textures, points and model info; the background textures; the environment maps."""
    files: list[Path] = []
    for a in library:
        files.append(a.mesh_path)
        if a.mesh_path.suffix.lower() == ".obj":
            mtl = a.mesh_path.with_suffix(".mtl")
            if mtl.is_file():
                files.append(mtl)
                for line in mtl.read_text(errors="replace").splitlines():
                    parts = line.split()
                    if parts and parts[0].lower().startswith("map_") and (a.mesh_path.parent / parts[-1]).is_file():
                        files.append(a.mesh_path.parent / parts[-1])
        for extra in (a.points_path, a.mesh_path.parent / "model_info.json"):
            if extra is not None and extra.is_file():
                files.append(extra)
    for pool in sampler.pools.values():
        files.extend(pool)
    files.extend(sampler.envs)
    seen, out = set(), []
    for f in files:
        r = Path(f).resolve()
        if r not in seen:
            seen.add(r)
            out.append(r)
    return out


def _input_key(path: Path) -> str:
    from synth.assets.registry import BUNDLED
    try:
        return "bundled:" + path.relative_to(BUNDLED.resolve()).as_posix()
    except ValueError:
        return str(path)


def hash_inputs(files: list[Path]) -> dict[str, str]:
    out = {}
    for f in files:
        h = hashlib.sha256()
        with open(f, "rb") as fh:
            for chunk in iter(lambda: fh.read(1 << 20), b""):
                h.update(chunk)
        out[_input_key(f)] = h.hexdigest()
    return dict(sorted(out.items()))


def run_fingerprint(spec, name: str, library, sampler) -> dict:
    from synth.spec import content_fingerprint
    return {"content": content_fingerprint(spec), "spec": name, "synth": __version__,
            "spec_json": spec.model_dump(mode="json"), "inputs": hash_inputs(input_files(library, sampler))}


# --- planning --------------------------------------------------------------------------------

class FramePlan:
    """The frames a run covers, in order: the first ``n`` of the set, (scene, frame) by
    arithmetic - a sequence (``len``, indexing, iteration) that is never built as a list, so a
    plan of a million frames costs no more memory than one of two."""

    def __init__(self, frames_per_scene: int, n: int):
        self.F, self.n = frames_per_scene, n

    def __len__(self) -> int:
        return self.n

    def __getitem__(self, g: int) -> tuple[int, int]:
        g = operator.index(g)            # numpy integers too (the contact sheet indexes with them)
        if g < 0:
            g += self.n
        if not 0 <= g < self.n:
            raise IndexError(g)
        return g // self.F, g % self.F

    def __iter__(self):
        return (divmod(g, self.F) for g in range(self.n))


def plan_frames(spec, frames: int | None) -> FramePlan:
    F = spec.dataset.frames_per_scene
    total = spec.dataset.scenes * F
    n = total if frames is None else min(frames, total)
    return FramePlan(F, n)


def complete_in_plan(root: str | Path, spec, plan: FramePlan) -> int:
    """How many frames of ``plan`` are complete on disk: one pass over the scene folders that
    exist (cost scales with what is on disk, not with the plan)."""
    from synth.pipeline import scene_index
    data = Path(root) / "data"
    if not data.is_dir():
        return 0
    n = 0
    for d in data.iterdir():
        s = scene_index(spec, d.name) if d.is_dir() else None
        if s is None or s * plan.F >= plan.n:
            continue
        for p in (d / "data").glob("[0-9][0-9][0-9][0-9][0-9]_meta.json"):
            f = int(p.name[:5])
            if f < plan.F and s * plan.F + f < plan.n:
                n += 1
    return n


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


# --- finalising from disk --------------------------------------------------------------------

def finalise(root: str | Path, spec, ledger: Ledger | None = None, variant: str = "") -> tuple[int, int]:
    """Lists and ``scene_meta.yaml`` for every complete frame in the folder (any writer, any
    run): lists name every complete frame; a scene's ``num_frames`` counts its complete frames
    from 00000 without a gap. Objects come from the ledger, else from each frame's meta.
    ``variant``: the folder's variant in a sweep's ledger. Returns (scenes, frames) indexed."""
    from synth.dataset.layout import DTTDWriter, list_line
    from synth.pipeline import camera_name, is_test_scene, scene_index
    writer = DTTDWriter(root)
    known = ledger.frame_objects(variant) if ledger is not None else {}
    data = Path(root) / "data"
    train, test = [], []
    n_frames = n_scenes = 0
    scenes = sorted(p.name for p in data.iterdir() if p.is_dir()) if data.is_dir() else []
    for sc in scenes:
        s_index = scene_index(spec, sc)
        if s_index is None:
            continue
        fdir = writer.frame_dir(sc)
        complete = sorted(int(p.name[:5]) for p in fdir.glob("[0-9][0-9][0-9][0-9][0-9]_meta.json"))
        if not complete:
            continue
        objs: set[int] = set()
        for f in complete:
            o = known.get((sc, f))
            if o is None:
                o = json.loads((fdir / f"{f:05d}_meta.json").read_text())["objects"]
            objs.update(int(i) for i in o)
        n = 0
        while n < len(complete) and complete[n] == n:
            n += 1
        writer.write_scene_meta(sc, camera_name(spec), n, sorted(objs))
        (test if is_test_scene(spec, s_index) else train).extend(list_line(sc, f) for f in complete)
        n_scenes += 1
        n_frames += len(complete)
    writer.write_lists(train, test)
    return n_scenes, n_frames


def _frames_on_disk(writer, scene_name: str, frames: list[int]) -> list[dict]:
    """Ledger entries for frames complete on disk (read back: objects and file hashes)."""
    out = []
    d = writer.frame_dir(scene_name)
    for f in frames:
        if not writer.is_complete(scene_name, f):
            continue
        stem = f"{f:05d}"
        files = {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(d.glob(f"{stem}_*"))}
        objects = json.loads((d / f"{stem}_meta.json").read_text())["objects"]
        out.append({"scene": scene_name, "frame": f, "objects": objects, "files": files})
    return out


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
    from contextlib import ExitStack
    from synth.dataset.io import HOST
    from synth.dataset.layout import DTTDWriter, write_object_table
    from synth.pipeline import camera_name, check_spec, scene_name
    from synth.sampling.placement import asset_scales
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
    from render_farm.ledger import LEDGER_FILE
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
    from synth.pipeline import STAGES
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
    import shutil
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
    from synth.pipeline import scene_name
    t_start = time.perf_counter()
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
                    if not job.startup_s:
                        job.startup_s = time.perf_counter() - t_start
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
                kept = _frames_on_disk(p.writer, task.scene_name, task.frames)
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
