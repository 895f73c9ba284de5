"""`synth status DIR`: a job's state read from its ledger (while it runs, from another process,
or after). Read-only: never takes the folder's lock, never writes.

A sweep's variants are one job with one ledger in the sweep's folder: :func:`read_variants`
gives each variant's progress from it, and :func:`read_status` of a variant's sub-folder reads
that ledger for the one variant."""

from __future__ import annotations

import json
import sqlite3
import time
from pathlib import Path

from render_farm.ledger import LEDGER_FILE, Ledger
from synth.errors import SynthError


def _variant_of(root: Path) -> tuple[Path, str] | None:
    """(the sweep's folder, the variant) when ``root`` is a variant of a sweep whose one ledger
    is in the parent folder."""
    parent = root.resolve().parent
    led = Ledger.open_readonly(parent)
    if led is None:
        return None
    try:
        row = led.db.execute("SELECT variant FROM variants WHERE folder=? ORDER BY run DESC LIMIT 1",
                             (root.resolve().name,)).fetchone()
    except sqlite3.DatabaseError:
        row = None
    finally:
        led.close()
    return (parent, row[0]) if row is not None else None


def _latest_run(db, root: Path):
    from synth.fileio import HOST, pid_alive
    run = db.execute("SELECT * FROM runs ORDER BY id DESC LIMIT 1").fetchone()
    if run is None:
        raise SynthError(f"{root}: the ledger holds no run yet")
    run = dict(run)
    state = run["state"]
    if state == "running" and run["host"] == HOST and not pid_alive(run["pid"]):
        state = "killed"                     # its coordinator is gone without a word
    return run, state


def read_status(root: Path) -> dict:
    """The latest run's progress, throughput, ETA, workers, hosts and failures as a dict (of the
    whole job; for a sweep variant's sub-folder, of that variant, from the sweep's ledger)."""
    if not root.is_dir():
        raise SynthError(f"{root}: no such folder")
    led = Ledger.open_readonly(root)
    variant = None
    if led is None:
        found = _variant_of(root)
        if found is None:
            raise SynthError(f"{root}: no job ledger ({LEDGER_FILE}); not a folder written by `synth generate`")
        variant = found[1]
        led = Ledger.open_readonly(found[0])
    # the tasks and frames of the job, or of its one variant
    vf, va = ("", ()) if variant is None else (" AND variant=?", (variant,))
    try:
        db = led.db
        run, state = _latest_run(db, root)
        rid = run["id"]
        if variant is not None:
            v = db.execute("SELECT * FROM variants WHERE run=? AND variant=?", (rid, variant)).fetchone()
            if v is None:
                raise SynthError(f"{root}: the sweep's latest run does not cover this variant")
            run["planned"], run["skipped"] = v["planned"], v["skipped"]
            if state not in ("running", "killed") or v["state"] in ("done", "failed"):
                state = v["state"]
            elif v["state"] == "pending":
                state = "pending"
        tasks = {r["state"]: r["n"] for r in db.execute(
            "SELECT state, COUNT(*) AS n FROM tasks WHERE run=?" + vf + " GROUP BY state", (rid, *va))}
        written = db.execute("SELECT COUNT(*), MIN(written), MAX(written) FROM frames WHERE run=?" + vf,
                             (rid, *va)).fetchone()
        n_written, t_first, t_last = written[0], written[1], written[2]
        end = run["finished"] or time.time()
        elapsed = max(0.0, end - run["started"])
        # throughput over the last minute while running (the recent rate), else the whole run's
        if state == "running":
            recent = db.execute("SELECT COUNT(*) FROM frames WHERE run=? AND written>=?" + vf,
                                (rid, end - 60, *va)).fetchone()[0]
            span = min(60.0, max(1e-6, end - run["started"]))
            rate = recent / span
        else:
            rate = n_written / elapsed if elapsed > 0 else 0.0
        done = run["skipped"] + n_written
        left = max(0, run["planned"] - done)
        workers = [dict(r) for r in db.execute(
            "SELECT id, host, node, pid, device, state, frames, rss_mb, reason FROM workers WHERE run=? ORDER BY started",
            (rid,))]
        vcol = ", variant" if _has_variants(db) else ", '' AS variant"
        running = [dict(r) for r in db.execute(
            "SELECT id, scene_name, frames, worker, host, started, attempts" + vcol + " FROM tasks WHERE run=? AND "
            "state='running'" + vf, (rid, *va))]
        failed = [dict(r) for r in db.execute(
            "SELECT scene_name, frames, attempts, state, error" + vcol + " FROM tasks WHERE run=? AND state IN "
            "('failed', 'quarantined')" + vf + " ORDER BY id", (rid, *va))]
        for r in running + failed:
            r["frames"] = json.loads(r["frames"])
        total_frames = db.execute("SELECT COUNT(*) FROM frames WHERE 1=1" + vf, va).fetchone()[0]
        return {
            "folder": str(root), "run": rid, "state": state, "variant": variant, "executor": run["executor"],
            "address": run["address"],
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


def _has_variants(db) -> bool:
    return any(r[1] == "variant" for r in db.execute("PRAGMA table_info(tasks)"))


def read_variants(root: Path) -> dict | None:
    """Each variant's progress in a sweep's one ledger (``root``: the sweep's folder), from the
    latest run: state (``pending``, ``running``, ``killed`` - its coordinator died -, ``done``,
    ``failed`` - quarantined tasks -, ``interrupted``), frames done/planned, written, the
    variant's rate, failed or quarantined tasks. None when ``root`` holds no such ledger."""
    led = Ledger.open_readonly(root)
    if led is None:
        return None
    try:
        db = led.db
        if not db.execute("SELECT 1 FROM sqlite_master WHERE name='variants'").fetchone():
            return None
        run, state = _latest_run(db, root)
        rid, now = run["id"], time.time()
        written = {v: n for v, n in db.execute("SELECT variant, COUNT(*) FROM frames WHERE run=? GROUP BY variant",
                                                (rid,))}
        failures = {}
        for r in db.execute("SELECT variant, scene_name, frames, attempts, state, error FROM tasks WHERE run=? AND "
                            "state IN ('failed', 'quarantined') ORDER BY id", (rid,)):
            failures.setdefault(r["variant"], []).append({**dict(r), "frames": json.loads(r["frames"])})
        rows = []
        for v in db.execute("SELECT * FROM variants WHERE run=? ORDER BY rowid", (rid,)):
            st = v["state"]
            if state == "killed" and st == "running":
                st = "killed"
            n = written.get(v["variant"], 0)
            span = ((v["finished"] or now) - v["started"]) if v["started"] else 0.0
            rows.append({"variant": v["variant"], "folder": v["folder"], "state": st, "planned": v["planned"],
                         "skipped": v["skipped"], "written": n, "done": v["skipped"] + n,
                         "frames_per_s": round(n / span, 3) if span > 0 else 0.0,
                         "worker_s": round(v["worker_s"] or 0.0, 3), "failures": failures.get(v["variant"], [])})
        return {"run": rid, "state": state, "executor": run["executor"], "workers": run["workers"],
                "coordinator": {"host": run["host"], "pid": run["pid"]}, "planned": run["planned"],
                "runs": db.execute("SELECT COUNT(*) FROM runs").fetchone()[0], "variants": rows}
    except sqlite3.OperationalError as exc:
        if "no such table" in str(exc):
            return None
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
        lines.append(f"  {t['state'].upper()} " + (f"{t['variant']}: " if t.get("variant") else "")
                     + f"{t['scene_name']} frames {t['frames'][0]}-{t['frames'][-1]} after "
                     f"{t['attempts']} attempt(s): {t['error']}")
    return "\n".join(lines)


def _dur(s: float) -> str:
    s = float(s)
    return f"{s:.1f} s" if s < 120 else f"{s / 60:.1f} min" if s < 7200 else f"{s / 3600:.1f} h"
