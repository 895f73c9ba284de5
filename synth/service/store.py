"""The service's job store: one folder per job under ``ROOT/jobs/``, the state read back from disk.

```
ROOT/jobs/<id>/
  job.json          state, options, totals, timestamps, error (written atomically on each change)
  spec.yaml         the validated spec with the options applied and asset paths made absolute
  frames.log        completed frames in the order the server saw them, one "<seq> <scene>/<frame>" a line
  generate.log      the child's stdout and stderr
  dataset/          the `synth generate` output (the unified layout)
  contact_sheet.png the latest contact sheet (synth.preview), from the frames written so far
                    (every 30 s while the job runs) and when the job ends
```

Each running job is a ``synth generate`` child process in its own process group (cancel and
restart signal the whole group, workers included) with a parent-death signal, so it stops when
the server dies. Progress comes from the disk: a frame is complete once its ``_meta.json``
exists. A restarted server reads every ``job.json`` back; a job that was running is started
again into the same folder and resumes after its complete frames (``generate`` skips them).
``frames.log`` gives each frame a stable sequence number, so ``frames?after=K`` and SSE
clients can resume where they were across restarts.
"""

from __future__ import annotations

import ctypes
import json
import math
import os
import secrets
import signal
import subprocess
import sys
import threading
import time
from dataclasses import asdict
from pathlib import Path

from synth.confinement import ENV as CONFINE_ENV, child_env, read_text
from synth.dataset.layout import meta_frame
from synth.errors import SynthError
from synth.fileio import atomic_write_text, ensure_dir
from synth.service.records import MAX_FRAMES_LOG_BYTES, TERMINAL, FrameEntry, JobRecord, QueueFull, read_record

POLL_S = 0.05


class Job:
    """A job's record plus what the server keeps in memory while it runs."""

    def __init__(self, folder: Path, rec: JobRecord):
        self.folder = folder
        self.rec = rec
        self.frames: list[FrameEntry] = []
        self._known: set[tuple[str, int]] = set()
        self._scene_done: set[str] = set()
        self.proc: subprocess.Popen | None = None
        self.launch_time: float | None = None
        self.frames_at_launch = 0
        self.exited = threading.Event()
        self.cancel_requested = False
        self._log_fh = None
        self.broken = False
        self.ledger: dict | None = None        # render_farm's view of the job (synth status), when present
        self._ledger_read = 0.0

    @property
    def settled(self) -> bool:
        """Terminal and no process left: no frame will be added any more."""
        return self.rec.state in TERMINAL and self.proc is None

    @property
    def dataset(self) -> Path:
        return self.folder / "dataset"

    def save(self) -> None:
        if self.broken:
            return                              # a broken record is kept as found, for its owner to look at
        atomic_write_text(self.folder / "job.json", json.dumps(asdict(self.rec), indent=1) + "\n")

    # --- frames ---------------------------------------------------------------------------
    def load_frames_log(self) -> None:
        p = self.folder / "frames.log"
        if not p.is_file():
            return
        text = read_text(p, str(p), MAX_FRAMES_LOG_BYTES, confine=False)
        for n, line in enumerate(text.splitlines(keepends=True), start=1):
            if not line.endswith("\n"):          # a line torn by a kill: the rescan adds it again
                break
            parts = line.split()
            try:
                seq, (sc, fr), seen = int(parts[0]), parts[1].rsplit("/", 1), float(parts[2])
                if len(parts) != 3 or seq != len(self.frames) + 1 or not fr.isdigit() or not math.isfinite(seen):
                    raise ValueError
            except (ValueError, IndexError):
                raise SynthError(f"{p}: line {n}: not a frame record 'SEQ SCENE/FRAME TIME' in sequence "
                                 f"({line.strip()[:80]!r})") from None
            self._add(sc, int(fr), seen, log=False)
        if not text.endswith("\n") and text:
            # rewrite without the torn tail so later appends start on a fresh line
            atomic_write_text(p, "".join(f"{e.seq} {e.id} {e.seen:.3f}\n" for e in self.frames))

    def _index(self, scene: str, frame: int) -> int:
        try:
            s = int(scene.rsplit("_", 1)[1])
        except (IndexError, ValueError):
            s = 0
        return s * self.rec.frames_per_scene + frame

    def _add(self, scene: str, frame: int, seen: float, log: bool = True) -> FrameEntry | None:
        if (scene, frame) in self._known:
            return None
        e = FrameEntry(len(self.frames) + 1, scene, frame, self._index(scene, frame), seen)
        if log:
            with open(self.folder / "frames.log", "a") as fh:
                fh.write(f"{e.seq} {e.id} {e.seen:.3f}\n")
        self._known.add((scene, frame))
        self.frames.append(e)
        return e

    def scan(self) -> int:
        """Add the frames that became complete on disk since the last scan; returns how many."""
        data = self.dataset / "data"
        if not data.is_dir():
            return 0
        F = self.rec.frames_per_scene
        found = []
        try:
            scenes = sorted(os.listdir(data))
        except OSError:
            return 0
        for sc in scenes:
            if sc in self._scene_done or sc.startswith("."):
                continue
            try:
                names = os.listdir(data / sc / "data")
            except OSError:
                continue
            have = 0
            for n in names:
                f = meta_frame(n)
                if f is not None:
                    have += 1
                    if (sc, f) not in self._known:
                        found.append((self._index(sc, f), sc, f))
            if have >= F:
                self._scene_done.add(sc)
        now = time.time()
        n = 0
        for _, sc, f in sorted(found):
            if self._add(sc, f, now) is not None:
                n += 1
        return n

    def read_ledger(self, every_s: float = 1.0) -> None:
        """Refresh the farm ledger's status (failed/quarantined tasks, workers, hosts), at most
        every ``every_s`` seconds; frames themselves are counted from the disk."""
        now = time.time()
        if now - self._ledger_read < every_s:
            return
        self._ledger_read = now
        try:
            from render_farm.ledger import LEDGER_FILE
            from render_farm.status import read_status
        except ImportError:
            return
        if not (self.dataset / LEDGER_FILE).is_file():
            return
        try:
            self.ledger = read_status(self.dataset)
        except Exception:                      # a ledger being created; next time
            pass

    def failures(self) -> list[str]:
        out, errors = [], []
        for t in (self.ledger or {}).get("failures", []):
            fr = t.get("frames") or [0]
            out.append(f"{t['state']} {t['scene_name']} frames {fr[0]}-{fr[-1]} after {t['attempts']} "
                       f"attempt(s): {t['error']}")
            errors.append(str(t["error"]))
        if self.rec.error and not any(e in self.rec.error for e in errors):   # not the same failure again
            out.append(self.rec.error)
        return out

    # --- what the API shows -----------------------------------------------------------------
    def to_json(self) -> dict:
        r = self.rec
        done = len(self.frames)
        fps = None
        eta = None
        if r.state == "running" and self.launch_time is not None:
            # throughput as observed since this launch's first frame (start-up - kernels, tables,
            # the first scene - is not throughput): none until frames came after the first ones
            observed = self.frames[self.frames_at_launch:]
            if observed:
                first = observed[0].seen
                later = sum(1 for e in observed if e.seen > first)
                dt = time.time() - first
                if later and dt > 0:
                    fps = later / dt
                    eta = max(r.total - done, 0) / fps
        elif r.state in TERMINAL and r.started and r.finished and r.finished > r.started and done:
            fps = done / (r.finished - r.started)
        failures = self.failures()
        led = self.ledger or {}
        workers = [{"id": w["id"], "host": w["host"], "state": w["state"], "frames": w["frames"]}
                   for w in led.get("workers", []) if w.get("state") in ("idle", "busy", "starting")]
        return {"id": r.id, "spec": r.spec_name, "state": r.state, "frames_done": done, "frames_total": r.total,
                "frames_per_second": round(fps, 3) if fps is not None else None,
                "eta_seconds": round(eta, 1) if eta is not None else None, "failures": failures,
                "error": r.error, "created": r.created, "started": r.started, "finished": r.finished,
                "options": r.options, "resumed": max(r.launches - 1, 0),
                "executor": led.get("executor"), "workers": workers, "hosts": led.get("hosts", []),
                "contact_sheet": "contact_sheet.png" if (self.folder / "contact_sheet.png").is_file() else None}


def _new_id() -> str:
    return time.strftime("%Y%m%d-%H%M%S", time.gmtime()) + "-" + secrets.token_hex(3)


def _set_pdeathsig() -> None:     # runs in the child between fork and exec
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGINT)   # PR_SET_PDEATHSIG
    except OSError:
        pass


def group_alive(pgid: int) -> bool:
    """Whether any process of the process group ``pgid`` is still alive."""
    try:
        os.killpg(pgid, 0)
        return True
    except (ProcessLookupError, PermissionError):
        return False


class JobStore:
    """Jobs under ``root/jobs``; one scheduler thread starts queued jobs and watches running ones."""

    def __init__(self, root: Path, max_running: int = 1, workers: int | None = None,
                 generate_args: list[str] | None = None, read_roots: list[Path] | None = None):
        self.root = Path(root)
        self.read_roots = read_roots        # None: the children's reads are not confined
        self.jobs_dir = self.root / "jobs"
        ensure_dir(self.jobs_dir)
        self.max_running = max_running
        self.workers = workers
        self.generate_args = list(generate_args or [])
        self.lock = threading.RLock()
        self.jobs: dict[str, Job] = {}
        self._creating = 0                      # submissions past the queue check, not yet in jobs
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._sheets: dict[str, tuple] = {}     # job id -> (time, frames, thread) of its last contact sheet
        self._load()

    # --- durability -------------------------------------------------------------------------
    def _load(self) -> None:
        import shutil
        for d in self.jobs_dir.glob(".*.tmp"):     # a submission cut short: never visible, removed
            shutil.rmtree(d, ignore_errors=True)
        for d in sorted(self.jobs_dir.iterdir()):
            if d.name.startswith("."):
                continue
            p = d / "job.json"
            if not p.is_file():
                continue                      # a submission that never finished writing
            try:
                rec = read_record(p, d.name)
                job = Job(d, rec)
                job.load_frames_log()
            except SynthError as exc:         # kept as it is, listed as broken, never resumed or rewritten
                job = Job(d, JobRecord(id=d.name, spec_name="?", state="broken", error=str(exc)))
                job.broken = True
                print(f"synth: warning: job {d.name} is broken: {exc}", file=sys.stderr, flush=True)
                self.jobs[d.name] = job
                continue
            job.scan()
            job.read_ledger(every_s=0)
            if rec.state == "running":
                self._kill_leftover(job)
                rec.state = "queued"          # started again first (oldest first): it resumes
                rec.pgid = None
                job.save()
            elif rec.pgid:                    # cancelled while the server died: make sure it stopped
                self._kill_leftover(job)
                rec.pgid = None
                rec.finished = rec.finished or time.time()
                job.save()
            self.jobs[rec.id] = job

    def _kill_leftover(self, job: Job) -> None:
        """A child of a server that was killed may still run: stop its group before resuming."""
        pgid = job.rec.pgid
        if not pgid or not group_alive(pgid):
            return
        try:
            cmd = Path(f"/proc/{pgid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            cmd = ""
        if str(job.folder) not in cmd:
            return                             # the id was reused by an unrelated process
        os.killpg(pgid, signal.SIGKILL)
        deadline = time.time() + 10
        while group_alive(pgid) and time.time() < deadline:
            time.sleep(0.05)

    # --- submission -------------------------------------------------------------------------
    def create(self, spec_name: str, spec_yaml: str, total: int, frames_per_scene: int, dataset_name: str,
               options: dict, max_queued: int | None = None) -> Job:
        """A new queued job; QueueFull when ``max_queued`` jobs are queued or being created (the
        check and the reservation are one step under the lock, so concurrent submissions cannot
        all pass the check before any of them is counted)."""
        with self.lock:
            if max_queued is not None and self.count("queued") + self._creating >= max_queued:
                raise QueueFull(f"queue full: {max_queued} jobs already queued; retry later")
            self._creating += 1
        try:
            return self._create(spec_name, spec_yaml, total, frames_per_scene, dataset_name, options)
        finally:
            with self.lock:
                self._creating -= 1

    def _create(self, spec_name: str, spec_yaml: str, total: int, frames_per_scene: int, dataset_name: str,
                options: dict) -> Job:
        jid = _new_id()
        folder = self.jobs_dir / jid
        tmp = self.jobs_dir / f".{jid}.tmp"
        ensure_dir(tmp)
        atomic_write_text(tmp / "spec.yaml", spec_yaml)
        rec = JobRecord(id=jid, spec_name=spec_name, created=time.time(), total=total,
                        frames_per_scene=frames_per_scene, dataset_name=dataset_name, options=options)
        job = Job(tmp, rec)
        job.save()
        os.replace(tmp, folder)               # the job appears whole or not at all
        job.folder = folder
        with self.lock:
            self.jobs[jid] = job
        return job

    def get(self, jid: str) -> Job | None:
        with self.lock:
            return self.jobs.get(jid)

    def list(self) -> list[Job]:
        with self.lock:
            return sorted(self.jobs.values(), key=lambda j: (j.rec.created, j.rec.id))

    def count(self, state: str) -> int:
        with self.lock:
            return sum(1 for j in self.jobs.values() if j.rec.state == state)

    # --- cancel -----------------------------------------------------------------------------
    def cancel(self, job: Job, grace_s: float = 5.0) -> None:
        """Queued: cancelled at once. Running: SIGINT to the whole group (generate stops its
        workers and indexes the complete frames), SIGKILL after ``grace_s``."""
        with self.lock:
            if job.rec.state in TERMINAL:
                return
            job.cancel_requested = True
            if job.rec.state == "queued":
                job.rec.state, job.rec.finished = "cancelled", time.time()
                job.save()
                return
            job.rec.state = "cancelled"        # persisted first: a restart must not resume it
            job.save()
            proc = job.proc
        if proc is None:
            return
        pgid = proc.pid
        deadline = time.time() + grace_s
        self._signal_group(pgid, signal.SIGINT)
        job.exited.wait(grace_s)
        while group_alive(pgid) and time.time() < deadline:     # the workers follow their coordinator
            time.sleep(0.05)
        if group_alive(pgid):
            self._signal_group(pgid, signal.SIGKILL)
            end = time.time() + 10
            while group_alive(pgid) and time.time() < end:
                time.sleep(0.05)
        job.exited.wait(10)

    @staticmethod
    def _signal_group(pgid: int, sig: int) -> None:
        try:
            os.killpg(pgid, sig)
        except (ProcessLookupError, PermissionError):
            pass

    # --- the scheduler ----------------------------------------------------------------------
    def start(self) -> None:
        self._thread = threading.Thread(target=self._loop, name="synth-jobs", daemon=True)
        self._thread.start()

    def stop(self, timeout: float = 15.0) -> None:
        """Server shutdown: interrupt running children (they stay 'running' on disk and resume
        at the next start), then stop the scheduler."""
        self._stop.set()
        if self._thread:
            self._thread.join(5)
        with self.lock:
            running = [j for j in self.jobs.values() if j.proc is not None and j.proc.poll() is None]
        for j in running:
            self._signal_group(j.proc.pid, signal.SIGINT)
        deadline = time.time() + timeout
        for j in running:
            pgid = j.proc.pid
            try:
                j.proc.wait(max(0.1, deadline - time.time()))
            except subprocess.TimeoutExpired:
                pass
            while group_alive(pgid) and time.time() < deadline:     # its workers follow it
                time.sleep(0.05)
            if group_alive(pgid):
                self._signal_group(pgid, signal.SIGKILL)
                j.proc.wait(5)
            j.scan()
            if j._log_fh:
                j._log_fh.close()

    def _loop(self) -> None:
        last_sheet: dict[str, float] = {}
        while not self._stop.is_set():
            try:
                self._tick(last_sheet)
            except Exception as exc:  # keep serving; the error shows in the server log
                print(f"synth serve: scheduler error: {type(exc).__name__}: {exc}", file=sys.stderr)
            self._stop.wait(POLL_S)

    def _tick(self, last_sheet: dict) -> None:
        with self.lock:
            running = [j for j in self.jobs.values() if j.proc is not None]
        for j in running:
            j.scan()
            j.read_ledger()
            rc = j.proc.poll()
            if rc is None:
                self._maybe_sheet(j, last_sheet)
                continue
            j.scan()
            j.read_ledger(every_s=0)
            self._finished(j, rc)
        with self.lock:
            n_running = sum(1 for j in self.jobs.values() if j.proc is not None)
            queued = sorted((j for j in self.jobs.values() if j.rec.state == "queued"),
                            key=lambda j: (j.rec.created, j.rec.id))
            for j in queued[: max(self.max_running - n_running, 0)]:
                self._launch(j)

    SHEET_EVERY_S = 30.0

    def _maybe_sheet(self, job: Job, last: dict | None = None) -> None:
        """While a job runs, its contact sheet is redone every 30 s when new frames came (in a
        thread of its own: the scheduler keeps polling)."""
        last = self._sheets
        n = len(job.frames)
        prev_t, prev_n, worker = last.get(job.rec.id, (0.0, 0, None))
        if not n or n == prev_n or time.time() - prev_t < self.SHEET_EVERY_S or (worker and worker.is_alive()):
            return
        t = threading.Thread(target=_contact_sheet, args=(job,), name="synth-sheet", daemon=True)
        last[job.rec.id] = (time.time(), n, t)
        t.start()

    def _command(self, job: Job) -> list[str]:
        cmd = [sys.executable, "-m", "synth.cli", "generate", str(job.folder / "spec.yaml"),
               "--out", str(job.dataset), "--quiet"]
        if job.rec.options.get("frames") is not None:
            cmd += ["--frames", str(job.rec.options["frames"])]
        if self.workers:
            cmd += ["--workers", str(self.workers)]
        return cmd + self.generate_args

    def _launch(self, job: Job) -> None:
        import synth
        env = dict(os.environ)
        pkg_root = str(Path(synth.__file__).resolve().parents[1])
        env["PYTHONPATH"] = pkg_root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
        env.pop(CONFINE_ENV, None)
        if self.read_roots is not None:     # the job reads only what its spec was allowed to name
            env.update(child_env([*self.read_roots, job.folder]))
        job._log_fh = open(job.folder / "generate.log", "ab")
        job.exited.clear()
        try:
            job.proc = subprocess.Popen(self._command(job), cwd=job.folder, env=env, stdin=subprocess.DEVNULL,
                                        stdout=job._log_fh, stderr=subprocess.STDOUT, start_new_session=True,
                                        preexec_fn=_set_pdeathsig)
        except OSError as exc:              # the job fails, saying why; the scheduler carries on
            job._log_fh.close()
            job._log_fh = None
            job.rec.state, job.rec.finished = "failed", time.time()
            job.rec.error = f"cannot start synth generate ({self._command(job)[0]}): {exc.strerror or exc}"
            job.save()
            job.exited.set()
            return
        job.launch_time = time.time()
        job.frames_at_launch = len(job.frames)
        r = job.rec
        r.state, r.pgid, r.launches = "running", job.proc.pid, r.launches + 1
        r.started = r.started or job.launch_time
        r.error = r.exit_code = None
        job.save()

    def _finished(self, job: Job, rc: int) -> None:
        with self.lock:
            job.proc = None
            if job._log_fh:
                job._log_fh.close()
                job._log_fh = None
            r = job.rec
            r.exit_code, r.finished, r.pgid = rc, time.time(), None
            done = len(job.frames)
            if job.cancel_requested or r.state == "cancelled":
                r.state = "cancelled"
            elif rc == 0 and done >= r.total:
                r.state = "done"
            else:
                r.state = "failed"
                r.error = _last_error(job.folder / "generate.log") or (
                    f"generate exited with status {rc} after {done} of {r.total} frames")
            job.save()
        if done:
            prev = self._sheets.get(job.rec.id)
            if prev and prev[2] and prev[2].is_alive():
                prev[2].join(60)                # a periodic sheet must not land after the final one
            _contact_sheet(job)
        job.exited.set()


def _last_error(log: Path) -> str | None:
    try:
        lines = log.read_text(errors="replace").splitlines()
    except OSError:
        return None
    for line in reversed(lines):
        if line.startswith("synth: error:"):
            return line[len("synth: error:"):].strip()
    for line in reversed(lines):
        if line.strip():
            return line.strip()[:500]
    return None


def _contact_sheet(job: Job) -> None:
    """The latest contact sheet of a job's complete frames, by the preview code (never fatal)."""
    try:
        from synth.preview import dataset_contact_sheet
        dataset_contact_sheet(job.dataset, job.folder / "contact_sheet.png",
                              [(e.scene, e.frame) for e in sorted(job.frames, key=lambda e: e.index)])
    except Exception as exc:
        print(f"synth serve: contact sheet of {job.rec.id}: {type(exc).__name__}: {exc}", file=sys.stderr)
