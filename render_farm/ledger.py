"""The job ledger: an SQLite database (WAL mode) in the output folder, ``synth_ledger.sqlite``.

It is the durable record of a job: every task (a batch of frames of one scene), its state and
attempts, every frame written (by which worker on which host, with the sha256 of each file) and
every worker. Only the coordinator writes it; any other process may read it while a job runs
(``synth status``, the HTTP service): WAL mode lets readers see the last committed state without
blocking the writer. Readers on the coordinator's host only - SQLite's WAL needs shared memory,
so the ledger is not for network filesystems; workers on other machines never touch it.

Schema (version 3; ``meta.schema_version``) - a stable contract for other readers:

One ledger holds one job: a dataset (its folder's ``synth_ledger.sqlite``) or every variant of a
sweep (``SWEEP_DIR/synth_ledger.sqlite``; the variants' sub-folders hold none). ``variant`` is
the variant's label (its sub-folder's name; ``''`` for a plain dataset) in every table that has it.

``meta(key, value)``
    ``schema_version``, ``fingerprint`` (the run record, JSON; a plain dataset only - each
    variant's is its folder's ``synth_run.json``), ``spec`` (spec name), ``out`` (the job's folder),
    ``sweep`` (``1`` for a sweep's ledger).
``runs(id, started, finished, executor, address, host, pid, workers, planned, skipped, state,
exit_status)``
    One row per ``synth generate`` into the folder (one executor start: Ray starts once per run,
    whatever the number of variants). ``state``: ``running``, ``done``,
    ``failed`` (tasks quarantined), ``interrupted`` (an error or Ctrl-C), or ``running`` left
    behind by a killed coordinator (``pid`` is no longer alive). ``planned``: frames this run
    asked for; ``skipped``: those already complete when it started (all variants together).
    Times are Unix seconds.
``variants(run, variant, folder, planned, skipped, written, state, started, finished, worker_s)``
    Per run, one row per dataset of the job (one with ``variant=''`` for a plain dataset).
    ``state``: ``pending`` (no task started yet, also after a run that ended before it),
    ``running``, ``done`` (every planned frame settled and the folder finalised), ``failed``
    (finalised with quarantined tasks) or ``interrupted`` (started; the run ended by an error or
    Ctrl-C); ``written``: frames this run wrote; ``worker_s``: the summed time
    workers spent on its tasks; ``started``/``finished``: its first task's start, its finalising.
``tasks(id, run, scene, scene_name, frames, state, attempts, not_before, worker, host, pid,
started, finished, frames_done, error, rss_mb, variant)``
    ``frames``: JSON list of frame indices. ``state``: ``pending``, ``running`` (``worker``,
    ``host``, ``pid``, ``started``), ``done`` (``frames_done``), ``failed`` (``error``; retried at
    ``not_before``, exponential backoff) or ``quarantined`` (failed ``attempts`` times; the job
    exits non-zero listing it); ``superseded``: left unfinished by an earlier run, whose
    frames a later run planned again. ``rss_mb``: the worker's resident memory when it finished.
``attempts(task, attempt, worker, host, started, finished, error)``
    Every try of every task; ``error`` NULL for a success.
``frames(scene, frame, run, task, worker, host, written, objects, files, variant, colour)``
    Every complete frame known to the ledger (key: variant, scene, frame): ``objects`` the JSON
    list of ids in its label image, ``files`` JSON ``{file name: sha256}``, ``colour`` the colour
    image's fingerprint (``synth.dataset.reproducible.fingerprint``) for backends whose colour is
    guaranteed within a tolerance only (Blender), else NULL.
``conflicts(run, variant, scene, frame, file, reason, first_worker, first_host, worker, host, recorded)``
    A frame written a second time (a retry after a worker thought lost, a resume) whose files
    differ beyond what the dataset guarantees (``synth.dataset.reproducible``): one row per
    file, ``reason`` saying how; the run exits non-zero naming them.
``workers(id, run, executor, host, node, pid, device, started, last_seen, frames, rss_mb, state,
reason)``
    ``node``: the Ray node id (the host name for local workers); ``device``: ``cpu`` or
    ``gpu<N>``. ``state``: ``starting``, ``idle``, ``busy``, ``retired`` (recycled: ``reason`` says frames or
    memory), ``lost`` (died; its task is retried) or ``stopped``. A worker renders tasks of any
    variant of its job.

Version 1 (before sweeps were one job) had no ``variant`` columns and no ``variants`` table,
version 2 no ``frames.colour`` and no ``conflicts``; the coordinator upgrades such a ledger in
place when it resumes the folder.
"""

from __future__ import annotations

import json
import sqlite3
import time
from dataclasses import dataclass
from pathlib import Path

from synth.dataset.reproducible import differences

LEDGER_FILE = "synth_ledger.sqlite"
SCHEMA_VERSION = 3

_SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS runs (
    id INTEGER PRIMARY KEY, started REAL NOT NULL, finished REAL, executor TEXT NOT NULL, address TEXT,
    host TEXT NOT NULL, pid INTEGER NOT NULL, workers INTEGER, planned INTEGER NOT NULL,
    skipped INTEGER NOT NULL, state TEXT NOT NULL, exit_status INTEGER);
CREATE TABLE IF NOT EXISTS tasks (
    id INTEGER PRIMARY KEY, run INTEGER NOT NULL, scene INTEGER NOT NULL, scene_name TEXT NOT NULL,
    frames TEXT NOT NULL, state TEXT NOT NULL, attempts INTEGER NOT NULL DEFAULT 0,
    not_before REAL NOT NULL DEFAULT 0, worker TEXT, host TEXT, pid INTEGER, started REAL, finished REAL,
    frames_done INTEGER NOT NULL DEFAULT 0, error TEXT, rss_mb REAL, variant TEXT NOT NULL DEFAULT '');
CREATE TABLE IF NOT EXISTS attempts (
    task INTEGER NOT NULL, attempt INTEGER NOT NULL, worker TEXT, host TEXT, started REAL, finished REAL,
    error TEXT, PRIMARY KEY (task, attempt));
CREATE TABLE IF NOT EXISTS frames (
    scene TEXT NOT NULL, frame INTEGER NOT NULL, run INTEGER, task INTEGER, worker TEXT, host TEXT,
    written REAL, objects TEXT NOT NULL, files TEXT NOT NULL, variant TEXT NOT NULL DEFAULT '', colour TEXT,
    PRIMARY KEY (variant, scene, frame));
CREATE TABLE IF NOT EXISTS conflicts (
    run INTEGER NOT NULL, variant TEXT NOT NULL, scene TEXT NOT NULL, frame INTEGER NOT NULL, file TEXT NOT NULL,
    reason TEXT NOT NULL, first_worker TEXT, first_host TEXT, worker TEXT, host TEXT, recorded REAL NOT NULL);
CREATE TABLE IF NOT EXISTS variants (
    run INTEGER NOT NULL, variant TEXT NOT NULL, folder TEXT NOT NULL, planned INTEGER NOT NULL,
    skipped INTEGER NOT NULL, written INTEGER NOT NULL DEFAULT 0, state TEXT NOT NULL, started REAL,
    finished REAL, worker_s REAL NOT NULL DEFAULT 0, PRIMARY KEY (run, variant));
CREATE TABLE IF NOT EXISTS workers (
    id TEXT PRIMARY KEY, run INTEGER NOT NULL, executor TEXT NOT NULL, host TEXT, node TEXT, pid INTEGER,
    device TEXT, started REAL NOT NULL, last_seen REAL NOT NULL, frames INTEGER NOT NULL DEFAULT 0, rss_mb REAL,
    state TEXT NOT NULL, reason TEXT);
"""
_INDEXES = """
CREATE INDEX IF NOT EXISTS tasks_state ON tasks (run, state);
CREATE INDEX IF NOT EXISTS frames_run ON frames (run, variant);
"""


def _upgrade_v1(conn: sqlite3.Connection) -> None:
    """A version-1 ledger (no variants): add the ``variant`` columns ('' - a plain dataset)."""
    cols = {r[1] for r in conn.execute("PRAGMA table_info(tasks)")}
    if "variant" not in cols:
        conn.execute("ALTER TABLE tasks ADD COLUMN variant TEXT NOT NULL DEFAULT ''")
    cols = {r[1] for r in conn.execute("PRAGMA table_info(frames)")}
    if "variant" not in cols:                   # the key changes: the table is rebuilt
        conn.executescript("""
BEGIN IMMEDIATE;
CREATE TABLE frames_v2 (
    scene TEXT NOT NULL, frame INTEGER NOT NULL, run INTEGER, task INTEGER, worker TEXT, host TEXT,
    written REAL, objects TEXT NOT NULL, files TEXT NOT NULL, variant TEXT NOT NULL DEFAULT '',
    PRIMARY KEY (variant, scene, frame));
INSERT INTO frames_v2 (scene, frame, run, task, worker, host, written, objects, files)
    SELECT scene, frame, run, task, worker, host, written, objects, files FROM frames;
DROP TABLE frames;
ALTER TABLE frames_v2 RENAME TO frames;
COMMIT;""")
    cols = {r[1] for r in conn.execute("PRAGMA table_info(frames)")}
    if "colour" not in cols:                    # version 2: no colour fingerprints
        conn.execute("ALTER TABLE frames ADD COLUMN colour TEXT")


@dataclass
class TaskRow:
    id: int
    scene: int
    scene_name: str
    frames: list[int]
    attempts: int
    variant: str = ""


class Ledger:
    """The coordinator's handle (reads and writes); :meth:`open_readonly` for other processes."""

    def __init__(self, path: Path, conn: sqlite3.Connection):
        self.path = path
        self.db = conn

    @classmethod
    def open(cls, root: str | Path) -> "Ledger":
        path = Path(root) / LEDGER_FILE
        try:
            conn = sqlite3.connect(path, timeout=30, isolation_level=None, check_same_thread=False)
            conn.execute("PRAGMA journal_mode=WAL")
            conn.execute("PRAGMA synchronous=NORMAL")
            conn.executescript(_SCHEMA)
            _upgrade_v1(conn)
            conn.executescript(_INDEXES)
            conn.execute("INSERT OR REPLACE INTO meta VALUES ('schema_version', ?)", (str(SCHEMA_VERSION),))
        except sqlite3.Error as exc:
            from synth.errors import SynthError
            raise SynthError(f"{path}: ledger write failed ({exc})") from None
        return cls(path, conn)

    @classmethod
    def open_readonly(cls, root: str | Path) -> "Ledger | None":
        path = Path(root) / LEDGER_FILE
        if not path.is_file():
            return None
        conn = sqlite3.connect(f"file:{path}?mode=ro", uri=True, timeout=30, isolation_level=None)
        conn.row_factory = sqlite3.Row
        return cls(path, conn)

    def close(self, checkpoint: bool = False) -> None:
        """``checkpoint``: fold the WAL back in and leave one file (the job is over)."""
        if checkpoint:
            try:
                self.db.execute("PRAGMA journal_mode=DELETE")
            except sqlite3.OperationalError:      # a reader holds it open: stays in WAL, still fine
                pass
        self.db.close()

    # --- writes (coordinator) ------------------------------------------------------------------
    def _tx(self):
        return _Tx(self.db)

    def set_meta(self, **values) -> None:
        with self._tx():
            for k, v in values.items():
                self.db.execute("INSERT OR REPLACE INTO meta VALUES (?, ?)",
                                (k, v if isinstance(v, str) else json.dumps(v, sort_keys=True)))

    def start_run(self, executor: str, address: str | None, host: str, pid: int, planned: int, skipped: int) -> int:
        with self._tx():
            # an earlier run's unfinished tasks (its coordinator died, or was stopped): this run
            # plans their frames again from what is on disk
            self.db.execute("UPDATE tasks SET state='superseded' WHERE state IN ('running', 'pending', 'failed')")
            self.db.execute("UPDATE workers SET state='stopped', reason='coordinator gone' "
                            "WHERE state IN ('starting', 'idle', 'busy')")
            self.db.execute("UPDATE runs SET state='interrupted' WHERE state='running'")
            self.db.execute("UPDATE variants SET state='interrupted' WHERE state IN ('pending', 'running')")
            cur = self.db.execute("INSERT INTO runs (started, executor, address, host, pid, planned, skipped, state) "
                                  "VALUES (?, ?, ?, ?, ?, ?, ?, 'running')",
                                  (time.time(), executor, address, host, pid, planned, skipped))
            return int(cur.lastrowid)

    def set_run_workers(self, run: int, workers: int) -> None:
        with self._tx():
            self.db.execute("UPDATE runs SET workers=? WHERE id=?", (workers, run))

    def finish_run(self, run: int, state: str, exit_status: int) -> None:
        with self._tx():
            self.db.execute("UPDATE runs SET finished=?, state=?, exit_status=? WHERE id=?",
                            (time.time(), state, exit_status, run))
            self.db.execute("UPDATE workers SET state='stopped' WHERE run=? AND state IN ('starting','idle','busy')",
                            (run,))
            self.db.execute("UPDATE variants SET state='interrupted' WHERE run=? AND state='running'", (run,))

    def add_variants(self, run: int, rows: list[tuple[str, str, int, int]]) -> None:
        """``rows``: (variant, folder, planned, skipped) of every dataset of the run."""
        with self._tx():
            self.db.executemany("INSERT OR REPLACE INTO variants (run, variant, folder, planned, skipped, state) "
                                "VALUES (?, ?, ?, ?, ?, 'pending')", [(run, *r) for r in rows])

    def variant_started(self, run: int, variant: str) -> None:
        with self._tx():
            self.db.execute("UPDATE variants SET state='running', started=? WHERE run=? AND variant=?",
                            (time.time(), run, variant))

    def variant_finished(self, run: int, variant: str, state: str, written: int, worker_s: float) -> None:
        with self._tx():
            self.db.execute("UPDATE variants SET state=?, finished=?, written=?, worker_s=? WHERE run=? AND variant=?",
                            (state, time.time(), written, worker_s, run, variant))

    def add_tasks(self, run: int, tasks: list[tuple[int, str, list[int]]], variant: str = "") -> list[TaskRow]:
        """``tasks``: (scene, scene name, frames) or (scene, scene name, frames, variant)."""
        rows = []
        with self._tx():
            for t in tasks:
                scene, name, frames = t[:3]
                v = t[3] if len(t) > 3 else variant
                cur = self.db.execute("INSERT INTO tasks (run, scene, scene_name, frames, state, variant) "
                                      "VALUES (?, ?, ?, ?, 'pending', ?)", (run, scene, name, json.dumps(frames), v))
                rows.append(TaskRow(int(cur.lastrowid), scene, name, list(frames), 0, v))
        return rows

    def task_started(self, task: TaskRow, worker: str, host: str | None, pid: int | None) -> None:
        now = time.time()
        with self._tx():
            self.db.execute("UPDATE tasks SET state='running', attempts=attempts+1, worker=?, host=?, pid=?, "
                            "started=?, error=NULL WHERE id=?", (worker, host, pid, now, task.id))
            self.db.execute("INSERT OR REPLACE INTO attempts (task, attempt, worker, host, started) "
                            "VALUES (?, ?, ?, ?, ?)", (task.id, task.attempts + 1, worker, host, now))
            self.db.execute("UPDATE workers SET state='busy', last_seen=? WHERE id=?", (now, worker))
        task.attempts += 1

    def frames_written(self, run: int, task: int | None, worker: str | None, host: str | None,
                       frames: list[dict], variant: str = "", backend: str = "") -> list[str]:
        """``frames``: dicts with scene, frame, objects, files (name -> sha256), optionally colour
        (the colour fingerprint). A frame the ledger knows already is compared with its earlier
        write under the dataset's guarantee (``synth.dataset.reproducible``, by ``backend``):
        returns the conflicts, one line per file, and records them."""
        now = time.time()
        conflicts = []
        with self._tx():
            for fr in frames:
                old = self.db.execute("SELECT files, colour, worker, host FROM frames WHERE variant=? AND scene=? "
                                      "AND frame=?", (variant, fr["scene"], fr["frame"])).fetchone()
                if old is not None:
                    for line in differences(json.loads(old[0]), fr["files"], backend, old[1], fr.get("colour")):
                        name, reason = line.split(": ", 1)
                        self.db.execute("INSERT INTO conflicts VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                                        (run, variant, fr["scene"], fr["frame"], name, reason, old[2], old[3],
                                         worker, host, now))
                        where = f"sweep variant {variant}: " if variant else ""
                        conflicts.append(f"{where}{fr['scene']}/{name}: {reason} (first by {old[2]} on {old[3]}, "
                                         f"again by {worker} on {host})")
                self.db.execute("INSERT OR REPLACE INTO frames (scene, frame, run, task, worker, host, written, "
                                "objects, files, variant, colour) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                                (fr["scene"], fr["frame"], run, task, worker, host, fr.get("written", now),
                                 json.dumps(fr["objects"]), json.dumps(fr["files"], sort_keys=True), variant,
                                 fr.get("colour") or (old[1] if old is not None else None)))
        return conflicts

    def conflicts(self, run: int | None = None) -> list[dict]:
        """Recorded conflicts (of one run, or all)."""
        cur = self.db.execute("SELECT run, variant, scene, frame, file, reason, first_worker, first_host, worker, "
                              "host FROM conflicts WHERE (? IS NULL OR run=?) ORDER BY rowid", (run, run))
        keys = ("run", "variant", "scene", "frame", "file", "reason", "first_worker", "first_host", "worker", "host")
        return [dict(zip(keys, r)) for r in cur]

    def task_done(self, task: TaskRow, frames_done: int, worker: str, rss_mb: float | None) -> None:
        now = time.time()
        with self._tx():
            self.db.execute("UPDATE tasks SET state='done', finished=?, frames_done=?, rss_mb=? WHERE id=?",
                            (now, frames_done, rss_mb, task.id))
            self.db.execute("UPDATE attempts SET finished=? WHERE task=? AND attempt=?", (now, task.id, task.attempts))
            self.db.execute("UPDATE workers SET state='idle', last_seen=?, frames=frames+?, rss_mb=COALESCE(?, rss_mb) "
                            "WHERE id=?", (now, frames_done, rss_mb, worker))

    def task_failed(self, task: TaskRow, error: str, quarantine: bool, retry_at: float) -> None:
        now = time.time()
        with self._tx():
            self.db.execute("UPDATE tasks SET state=?, finished=?, error=?, not_before=? WHERE id=?",
                            ("quarantined" if quarantine else "failed", now, error, retry_at, task.id))
            self.db.execute("UPDATE attempts SET finished=?, error=? WHERE task=? AND attempt=?",
                            (now, error, task.id, task.attempts))

    def task_pending(self, task: TaskRow, frames: list[int]) -> None:
        with self._tx():
            self.db.execute("UPDATE tasks SET state='pending', frames=? WHERE id=?", (json.dumps(frames), task.id))
        task.frames = list(frames)

    def worker_up(self, run: int, worker: str, executor: str, host: str | None, node: str | None, pid: int | None,
                  device: str | None) -> None:
        now = time.time()
        with self._tx():
            self.db.execute("INSERT OR REPLACE INTO workers (id, run, executor, host, node, pid, device, started, "
                            "last_seen, state) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, 'idle')",
                            (worker, run, executor, host, node, pid, device, now, now))

    def worker_down(self, worker: str, state: str, reason: str) -> None:
        with self._tx():
            self.db.execute("UPDATE workers SET state=?, reason=?, last_seen=? WHERE id=?",
                            (state, reason, time.time(), worker))

    # --- reads (anyone) ------------------------------------------------------------------------
    def meta(self) -> dict:
        return {k: v for k, v in self.db.execute("SELECT key, value FROM meta")}

    def frame_objects(self, variant: str = "") -> dict[tuple[str, int], list[int]]:
        return {(s, f): json.loads(o) for s, f, o in self.db.execute(
            "SELECT scene, frame, objects FROM frames WHERE variant=?", (variant,))}

    def quarantined(self, run: int, variant: str | None = None) -> list[dict]:
        """The run's quarantined tasks (of one variant, or all), each naming its variant."""
        cur = self.db.execute("SELECT scene_name, frames, attempts, error, variant FROM tasks WHERE run=? AND "
                              "state='quarantined' AND (? IS NULL OR variant=?) ORDER BY id", (run, variant, variant))
        return [{"scene": s, "frames": json.loads(f), "attempts": a, "error": e, "variant": v}
                for s, f, a, e, v in cur]


class _Tx:
    """BEGIN IMMEDIATE ... COMMIT: each ledger update is one atomic transaction."""

    def __init__(self, db: sqlite3.Connection):
        self.db = db

    def __enter__(self):
        self.db.execute("BEGIN IMMEDIATE")

    def __exit__(self, exc_type, exc, _tb):
        try:
            self.db.execute("ROLLBACK" if exc_type else "COMMIT")
        except sqlite3.Error as err:
            exc_type, exc = type(err), err
        if exc_type is not None and issubclass(exc_type, sqlite3.Error):
            from synth.errors import SynthError
            path = self.db.execute("PRAGMA database_list").fetchone()[2]
            raise SynthError(f"{path}: ledger write failed ({exc})") from None
        return False
