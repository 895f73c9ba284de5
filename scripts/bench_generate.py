#!/usr/bin/env python
"""Benchmark the main job: frames/s and per-stage milliseconds for a spec at full resolution.

    .venv/bin/python scripts/bench_generate.py [--spec scene_specs/dttd_synthetic.yaml]
        [--frames 300] [--runs 3] [--workers 1 2] [--backend raster] [--sensor NAME]
    .venv/bin/python scripts/bench_generate.py --compare ideal azure_kinect_nfov_unbinned
        [--frames 800] [--pairs 4] [--workers 2] [--target 0.70]

Each run renders the first N frames of the spec into a fresh folder through the real CLI
(`synth generate ... --frames N --workers W`), all four files per frame written. Prints the
median over runs of frames/s (wall clock of the whole command, start-up included, and of the
rendering loop alone) and of the per-stage medians the workers report (sampling, render,
distortion, sensor, record, encode, write), then the time 20,000 frames would take.

``--compare A B``: the throughput of sensor B relative to sensor A in the same run (issue 15's
target: the Azure Kinect model at >= 70 % of the ideal-depth throughput). First a short warm-up
run of each (numba compiles or loads its kernels' cache, the page cache holds the assets), then
``--pairs`` pairs of runs, A B, B A, A B, ... (the machine's speed drifts between runs, so a pair's
two runs are neighbours, and the alternating order cancels a steady drift): each pair's ratio of
rendering-loop frames/s and of whole-command frames/s, their medians, and whether the median loop
ratio meets ``--target`` (exit status 1 when not).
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


def run_once(spec: str, frames: int, workers: int, backend: str | None, extra: list[str],
             tree: str | None = None) -> dict:
    """One CLI run; ``tree``: the source tree to run (another checkout's root, first on PYTHONPATH)."""
    import os
    env = dict(os.environ, PYTHONPATH=str(Path(tree).resolve()) if tree else str(ROOT))
    out = Path(tempfile.mkdtemp(prefix="synth-bench-"))
    cmd = [sys.executable, "-m", "synth.cli", "generate", spec, "--out", str(out / "ds"), "--frames", str(frames),
           "--workers", str(workers), "--quiet", *extra]
    if backend:
        cmd += ["--backend", backend]
    t0 = time.perf_counter()
    p = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, env=env)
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
    ap.add_argument("--compare", nargs=2, metavar=("A", "B"), help="sensor B's throughput relative to A's")
    ap.add_argument("--pairs", type=int, default=4)
    ap.add_argument("--target", type=float, default=0.70, help="--compare: the median loop ratio to meet")
    ap.add_argument("--baseline", metavar="TREE", help="another checkout (e.g. `git archive OLD | tar -x -C DIR`): "
                    "pairs of runs, baseline and this tree, alternating, per --sensor given by --sensors")
    ap.add_argument("--sensors", nargs="+", default=["ideal"], help="--baseline: the sensors to compare under")
    args = ap.parse_args()
    if args.compare:
        raise SystemExit(compare(args))
    if args.baseline:
        raise SystemExit(against_baseline(args))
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


def against_baseline(args) -> int:
    """This tree's frames/s relative to the baseline tree's, per sensor: a warm-up run of each, then
    --pairs pairs (baseline first, then this tree first, alternating), the median loop ratio."""
    w = args.workers[-1]
    print(f"# {args.spec}, first {args.frames} frames, {w} workers, {args.pairs} pairs baseline {args.baseline} / "
          f"this tree; {cpu_name()}, {__import__('os').cpu_count()} cores; {time.strftime('%Y-%m-%d %H:%M')}")
    worst = None
    for sensor in args.sensors:
        extra = ["--sensor", sensor]
        for t in (args.baseline, None):
            run_once(args.spec, 8, w, args.backend, extra, t)
        ratios, fps = [], {"base": [], "new": []}
        for i in range(args.pairs):
            order = (args.baseline, None) if i % 2 == 0 else (None, args.baseline)
            runs = {t: run_once(args.spec, args.frames, w, args.backend, extra, t) for t in order}
            b, n = runs[args.baseline]["loop_fps"], runs[None]["loop_fps"]
            fps["base"].append(b)
            fps["new"].append(n)
            ratios.append(n / b)
            print(f"{sensor} pair {i + 1}: baseline {b:.2f}, this tree {n:.2f} frames/s rendering loop = {n / b:.3f}")
        m = statistics.median(ratios)
        worst = m if worst is None else min(worst, m)
        print(f"{sensor}: median baseline {statistics.median(fps['base']):.2f}, this tree "
              f"{statistics.median(fps['new']):.2f} frames/s; median ratio {m:.3f} "
              f"(pairs {min(ratios):.3f}-{max(ratios):.3f})")
    return 0 if worst >= args.target else 1


def compare(args) -> int:
    a, b = args.compare
    w = args.workers[-1]                              # the default [1, 2]: 2
    print(f"# {args.spec}, first {args.frames} frames, {w} workers, {args.pairs} pairs {a} / {b}; {cpu_name()}, "
          f"{__import__('os').cpu_count()} cores; {time.strftime('%Y-%m-%d %H:%M')}")
    for s in (a, b):                                   # warm-up: kernels compiled or loaded, assets cached
        run_once(args.spec, 8, w, args.backend, ["--sensor", s])
    loop, whole = [], []
    for i in range(args.pairs):
        # the order alternates (A B, B A, ...): a drift of the machine's speed during the set biases
        # the A-first pairs one way and the B-first pairs the other, instead of every pair the same way
        order = (a, b) if i % 2 == 0 else (b, a)
        runs = {s: run_once(args.spec, args.frames, w, args.backend, ["--sensor", s]) for s in order}
        ra, rb = runs[a], runs[b]
        loop.append(rb["loop_fps"] / ra["loop_fps"])
        whole.append(rb["wall_fps"] / ra["wall_fps"])
        print(f"pair {i + 1} ({'A B' if i % 2 == 0 else 'B A'}): {a} {ra['loop_fps']:.2f}, {b} {rb['loop_fps']:.2f} frames/s rendering loop = "
              f"{loop[-1]:.3f} (whole command {ra['wall_fps']:.2f} / {rb['wall_fps']:.2f} = {whole[-1]:.3f}); "
              f"{b} worker ms: " + ", ".join(f"{k} {v:.1f}" for k, v in rb["stages"].items()))
    ml, mw = statistics.median(loop), statistics.median(whole)
    ok = ml >= args.target
    print(f"median ratio {b} / {a}: {ml:.4f} rendering loop (pairs {min(loop):.3f}-{max(loop):.3f}), {mw:.4f} whole "
          f"command; target {args.target:.2f}: {'met' if ok else 'NOT met'}")
    return 0 if ok else 1


if __name__ == "__main__":
    main()
