"""`synth status DIR`: a job's state read from its ledger (while it runs, from another process,
or after). Read-only: never takes the folder's lock, never writes."""

from __future__ import annotations

import json
import sqlite3
import time
from pathlib import Path

from render_farm.ledger import LEDGER_FILE, Ledger
from synth.errors import SynthError


def read_status(root: Path) -> dict:
    """The latest run's progress, throughput, ETA, workers, hosts and failures as a dict."""
    from synth.dataset.io import HOST, pid_alive
    if not root.is_dir():
        raise SynthError(f"{root}: no such folder")
    led = Ledger.open_readonly(root)
    if led is None:
        raise SynthError(f"{root}: no job ledger ({LEDGER_FILE}); not a folder written by `synth generate`")
    try:
        db = led.db
        run = db.execute("SELECT * FROM runs ORDER BY id DESC LIMIT 1").fetchone()
        if run is None:
            raise SynthError(f"{root}: the ledger holds no run yet")
        run = dict(run)
        state = run["state"]
        if state == "running" and run["host"] == HOST and not pid_alive(run["pid"]):
            state = "killed"                     # its coordinator is gone without a word
        rid = run["id"]
        tasks = {r["state"]: r["n"] for r in db.execute(
            "SELECT state, COUNT(*) AS n FROM tasks WHERE run=? GROUP BY state", (rid,))}
        written = db.execute("SELECT COUNT(*), MIN(written), MAX(written) FROM frames WHERE run=?", (rid,)).fetchone()
        n_written, t_first, t_last = written[0], written[1], written[2]
        end = run["finished"] or time.time()
        elapsed = max(0.0, end - run["started"])
        # throughput over the last minute while running (the recent rate), else the whole run's
        if state == "running":
            recent = db.execute("SELECT COUNT(*) FROM frames WHERE run=? AND written>=?", (rid, end - 60)).fetchone()[0]
            span = min(60.0, max(1e-6, end - run["started"]))
            rate = recent / span
        else:
            rate = n_written / elapsed if elapsed > 0 else 0.0
        done = run["skipped"] + n_written
        left = max(0, run["planned"] - done)
        workers = [dict(r) for r in db.execute(
            "SELECT id, host, node, pid, device, state, frames, rss_mb, reason FROM workers WHERE run=? ORDER BY started",
            (rid,))]
        running = [dict(r) for r in db.execute(
            "SELECT id, scene_name, frames, worker, host, started, attempts FROM tasks WHERE run=? AND state='running'",
            (rid,))]
        failed = [dict(r) for r in db.execute(
            "SELECT scene_name, frames, attempts, state, error FROM tasks WHERE run=? AND state IN "
            "('failed', 'quarantined') ORDER BY id", (rid,))]
        for r in running + failed:
            r["frames"] = json.loads(r["frames"])
        total_frames = db.execute("SELECT COUNT(*) FROM frames").fetchone()[0]
        return {
            "folder": str(root), "run": rid, "state": state, "executor": run["executor"], "address": run["address"],
            "coordinator": {"host": run["host"], "pid": run["pid"]},
            "planned": run["planned"], "done": done, "skipped": run["skipped"], "written": n_written,
            "left": left, "elapsed_s": round(elapsed, 2), "frames_per_s": round(rate, 3),
            "eta_s": round(left / rate, 1) if rate > 0 and left and state == "running" else None,
            "tasks": tasks, "workers": workers, "hosts": sorted({w["host"] for w in workers if w["host"]}),
            "nodes": sorted({w["node"] for w in workers if w["node"]}),
            "running": running, "failures": failed, "frames_in_ledger": total_frames,
            "runs": db.execute("SELECT COUNT(*) FROM runs").fetchone()[0],
        }
    except sqlite3.OperationalError as exc:
        if "no such table" in str(exc):
            raise SynthError(f"{root}: the job is starting (its ledger holds no run yet)") from None
        raise SynthError(f"{root / LEDGER_FILE}: unreadable ledger ({exc})") from None
    except sqlite3.DatabaseError as exc:
        raise SynthError(f"{root / LEDGER_FILE}: unreadable ledger ({exc})") from None
    finally:
        led.close()


def format_status(st: dict) -> str:
    eta = f", ETA {_dur(st['eta_s'])}" if st["eta_s"] is not None else ""
    lines = [f"{st['folder']}: run {st['run']} {st['state']} ({st['executor']}"
             + (f" at {st['address']}" if st["address"] else "") + f"; coordinator pid {st['coordinator']['pid']} on "
             f"{st['coordinator']['host']})",
             f"  frames {st['done']}/{st['planned']} ({st['skipped']} complete before, {st['written']} written, "
             f"{st['left']} left) in {_dur(st['elapsed_s'])}, {st['frames_per_s']:.2f} frames/s{eta}",
             "  tasks " + ", ".join(f"{k} {v}" for k, v in sorted(st["tasks"].items()))]
    live = [w for w in st["workers"] if w["state"] in ("idle", "busy", "starting")]
    lines.append(f"  workers {len(live)} up on {len({w['host'] for w in live})} host(s): "
                 + ", ".join(f"{w['id']} {w['host']} pid {w['pid']} {w['device']} {w['state']} {w['frames']} frames"
                             + (f" {w['rss_mb']:.0f} MB" if w["rss_mb"] else "") for w in live))
    gone = [w for w in st["workers"] if w["state"] in ("retired", "lost")]
    if gone:
        lines.append("  replaced: " + ", ".join(f"{w['id']} ({w['state']}: {w['reason']})" for w in gone))
    for t in st["running"]:
        lines.append(f"  running {t['scene_name']} frames {t['frames'][0]}-{t['frames'][-1]} on {t['worker']} "
                     f"({t['host']}), attempt {t['attempts']}")
    for t in st["failures"]:
        lines.append(f"  {t['state'].upper()} {t['scene_name']} frames {t['frames'][0]}-{t['frames'][-1]} after "
                     f"{t['attempts']} attempt(s): {t['error']}")
    return "\n".join(lines)


def _dur(s: float) -> str:
    s = float(s)
    return f"{s:.1f} s" if s < 120 else f"{s / 60:.1f} min" if s < 7200 else f"{s / 3600:.1f} h"
