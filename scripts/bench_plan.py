"""How a job's start scales with the size of its frame plan (issue 10): a `synth generate` of
SCENES x 1 frame at 64x36 (whole plan, no --frames, 1 worker) is watched until 2 frames are
complete; reported are the seconds until then, the coordinator's peak RSS (VmHWM) and the
tasks/bytes in the ledger; then it is interrupted (Ctrl-C). Median of --runs.

    python scripts/bench_plan.py --scenes 50 1000000 --runs 3 [--repo PATH]

--repo runs another checkout's code (e.g. a worktree of the commit before the change).
"""

from __future__ import annotations

import argparse
import json
import shutil
import signal
import sqlite3
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import yaml

SPEC = {"version": 1, "dataset": {"name": "t", "frames_per_scene": 1, "seed": 11},
        "camera": {"preset": "azure_kinect_720p", "resolution": [64, 36]}, "sensor": "ideal", "backend": "raster",
        "objects": [{"assets": "all", "count": [3, 4]}], "placement": {"mode": "tabletop", "spread": 0.2},
        "camera_motion": {"mode": "random_views", "distance": [0.6, 0.9], "elevation_deg": [30, 60]}}


def _sigint_default() -> None:
    """The child's Ctrl-C as in an interactive shell, even when this script was started with SIGINT
    ignored (in the background of a non-interactive shell): each run ends with one."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def once(repo: Path, scenes: int, timeout_s: float = 240.0) -> dict:
    """One start of a SCENES x 1 frame plan: seconds until 2 frames are complete, the
    coordinator's peak RSS (MB), the ledger's tasks, planned frames and bytes."""
    d = Path(tempfile.mkdtemp(prefix="bench_plan_"))
    try:
        spec = d / "s.yaml"
        spec.write_text(yaml.safe_dump({**SPEC, "dataset": {**SPEC["dataset"], "scenes": scenes}}))
        out = d / "out"
        t0 = time.perf_counter()
        p = subprocess.Popen([sys.executable, "-m", "synth.cli", "generate", str(spec), "--out", str(out), "--quiet",
                              "--workers", "1"], cwd=repo, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                             preexec_fn=_sigint_default)
        try:
            while len(list(out.glob("data/*/data/*_meta.json"))) < 2:
                if p.poll() is not None or time.perf_counter() - t0 > timeout_s:
                    p.kill()
                    raise SystemExit(f"bench_plan: {scenes} scenes: no 2 frames ({p.communicate()[1].strip()})")
                time.sleep(0.05)
            r = {"scenes": scenes, "seconds": time.perf_counter() - t0}
            r["hwm_mb"] = next(int(line.split()[1]) / 1024 for line in
                               Path(f"/proc/{p.pid}/status").read_text().splitlines() if line.startswith("VmHWM:"))
            con = sqlite3.connect(f"file:{out / 'synth_ledger.sqlite'}?mode=ro", uri=True, timeout=30)
            r["tasks"] = con.execute("SELECT COUNT(*) FROM tasks").fetchone()[0]
            r["planned"] = con.execute("SELECT planned FROM runs").fetchone()[0]
            con.close()
            p.send_signal(signal.SIGINT)
            p.communicate(timeout=120)
        finally:
            if p.poll() is None:
                p.kill()
                p.communicate()
        r["ledger_bytes"] = sum(f.stat().st_size for f in out.glob("synth_ledger*"))
        return r
    finally:
        shutil.rmtree(d, ignore_errors=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenes", type=int, nargs="+", default=[50, 1_000_000])
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--repo", type=Path, default=Path(__file__).resolve().parents[1])
    ap.add_argument("--json", type=Path, help="also write every run's figures here")
    a = ap.parse_args()
    print("| frames planned | s until 2 frames (runs; median) | coordinator peak RSS MB (median) | ledger tasks | ledger bytes |")
    print("|---|---|---|---|---|")
    runs = []
    for n in a.scenes:
        rs = [once(a.repo, n) for _ in range(a.runs)]
        runs += rs
        secs = [r["seconds"] for r in rs]
        print(f"| {n:,} | {', '.join(f'{s:.1f}' for s in secs)} (**{statistics.median(secs):.1f}**) | "
              f"**{statistics.median(r['hwm_mb'] for r in rs):.0f}** | {rs[-1]['tasks']:,} | "
              f"{rs[-1]['ledger_bytes']:,} |", flush=True)
    if a.json:
        a.json.write_text(json.dumps(runs, indent=1))


if __name__ == "__main__":
    main()
