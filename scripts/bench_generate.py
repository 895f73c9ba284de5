#!/usr/bin/env python
"""Benchmark the main job: frames/s and per-stage milliseconds for a spec at full resolution.

    .venv/bin/python scripts/bench_generate.py [--spec scene_specs/dttd_synthetic.yaml]
        [--frames 300] [--runs 3] [--workers 1 2] [--backend raster]

Each run renders the first N frames of the spec into a fresh folder through the real CLI
(`synth generate ... --frames N --workers W`), all four files per frame written. Prints the
median over runs of frames/s (wall clock of the whole command, start-up included, and of the
rendering loop alone) and of the per-stage medians the workers report (sampling, render,
distortion, sensor, encode, write), then the time 20,000 frames would take.
"""

from __future__ import annotations

import argparse
import platform
import re
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def run_once(spec: str, frames: int, workers: int, backend: str | None, extra: list[str]) -> dict:
    out = Path(tempfile.mkdtemp(prefix="synth-bench-"))
    cmd = [sys.executable, "-m", "synth.cli", "generate", spec, "--out", str(out / "ds"), "--frames", str(frames),
           "--workers", str(workers), "--quiet", *extra]
    if backend:
        cmd += ["--backend", backend]
    t0 = time.perf_counter()
    p = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    size = sum(f.stat().st_size for f in (out / "ds" / "data").rglob("*") if f.is_file()) if p.returncode == 0 else 0
    shutil.rmtree(out, ignore_errors=True)
    if p.returncode != 0:
        raise SystemExit(p.stderr)
    # "... in 7.7 s = 1.30 frames/s on 2 local workers, first up after 3.6 s; per frame ms: ..."
    m = re.search(r"in ([\d.]+) s = ([\d.]+) frames/s[^;]*; per frame ms: (.*)", p.stdout)
    if m is None:
        raise SystemExit(f"bench_generate: no summary line in the CLI's output: {p.stdout.strip()[-300:]!r}")
    stages = {k: float(v) for k, v in (x.strip().rsplit(" ", 1) for x in m.group(3).split(","))}
    return {"wall": wall, "loop_fps": float(m.group(2)), "wall_fps": frames / wall, "stages": stages,
            "bytes_per_frame": size / frames}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--spec", default="scene_specs/dttd_synthetic.yaml")
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--backend")
    ap.add_argument("--sensor")
    args = ap.parse_args()
    extra = ["--sensor", args.sensor] if args.sensor else []
    print(f"# {args.spec}, first {args.frames} frames, {args.runs} runs each; {cpu_name()}, "
          f"{__import__('os').cpu_count()} cores; {time.strftime('%Y-%m-%d')}")
    for w in args.workers:
        runs = [run_once(args.spec, args.frames, w, args.backend, extra) for _ in range(args.runs)]
        med = lambda k: statistics.median(r[k] for r in runs)  # noqa: E731
        stages = {k: statistics.median(r["stages"][k] for r in runs) for k in runs[0]["stages"]}
        per20k = 20000 / med("loop_fps") / 60
        print(f"workers={w}: {med('loop_fps'):.2f} frames/s rendering loop (runs: "
              f"{', '.join('%.2f' % r['loop_fps'] for r in runs)}), {med('wall_fps'):.2f} frames/s whole command; "
              f"20,000 frames ~ {per20k:.1f} min; {med('bytes_per_frame') / 1e6:.2f} MB/frame")
        print("  per-frame ms in a worker (median): " + ", ".join(f"{k} {v:.1f}" for k, v in stages.items()))


if __name__ == "__main__":
    main()
