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

``--against REV``: this tree's throughput relative to git revision REV's (an old commit, ``main``),
the same way - warm-up, then alternating pairs of runs, each side through its own tree's CLI (REV
checked out into a temporary git worktree). The question "what did this change cost" answered in
one run: ``--against HEAD~3 --sensor ideal`` (default ``--target`` 0.97: within 3 %).
"""

from __future__ import annotations

import argparse
import contextlib
import os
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
             tree: Path = ROOT) -> dict:
    """One ``synth generate`` through ``tree``'s code (this checkout, or another revision's)."""
    out = Path(tempfile.mkdtemp(prefix="synth-bench-"))
    cmd = [sys.executable, "-m", "synth.cli", "generate", spec, "--out", str(out / "ds"), "--frames", str(frames),
           "--workers", str(workers), "--quiet", *extra]
    if backend:
        cmd += ["--backend", backend]
    env = dict(os.environ, PYTHONPATH=str(tree))
    t0 = time.perf_counter()
    p = subprocess.run(cmd, cwd=tree, capture_output=True, text=True, env=env)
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
    ap.add_argument("--against", metavar="REV", help="this tree's throughput relative to git revision REV's")
    ap.add_argument("--target", type=float, help="--compare / --against: the median loop ratio to meet "
                                                 "(default 0.70 / 0.97)")
    args = ap.parse_args()
    if args.compare and args.against:
        raise SystemExit("bench_generate: --compare and --against: one at a time")
    if args.compare:
        args.target = 0.70 if args.target is None else args.target
        a, b = args.compare
        raise SystemExit(compare(args, (a, ROOT, ["--sensor", a]), (b, ROOT, ["--sensor", b])))
    if args.against:
        args.target = 0.97 if args.target is None else args.target
        extra = ["--sensor", args.sensor] if args.sensor else []
        with revision_tree(args.against) as old:
            raise SystemExit(compare(args, (args.against, old, extra), ("this tree", ROOT, extra)))
    extra = ["--sensor", args.sensor] if args.sensor else []
    print(f"# {args.spec}, first {args.frames} frames, {args.runs} runs each; {cpu_name()}, "
          f"{os.cpu_count()} cores; {time.strftime('%Y-%m-%d')}")
    for w in args.workers:
        runs = [run_once(args.spec, args.frames, w, args.backend, extra) for _ in range(args.runs)]
        med = lambda k: statistics.median(r[k] for r in runs)  # noqa: E731
        stages = {k: statistics.median(r["stages"][k] for r in runs) for k in runs[0]["stages"]}
        per20k = 20000 / med("loop_fps") / 60
        print(f"workers={w}: {med('loop_fps'):.2f} frames/s rendering loop (runs: "
              f"{', '.join('%.2f' % r['loop_fps'] for r in runs)}), {med('wall_fps'):.2f} frames/s whole command; "
              f"20,000 frames ~ {per20k:.1f} min; {med('bytes_per_frame') / 1e6:.2f} MB/frame")
        print("  per-frame ms in a worker (median): " + ", ".join(f"{k} {v:.1f}" for k, v in stages.items()))


@contextlib.contextmanager
def revision_tree(rev: str):
    """A temporary git worktree of ``rev`` (removed afterwards)."""
    tmp = Path(tempfile.mkdtemp(prefix="synth-bench-rev-")) / "tree"
    subprocess.run(["git", "worktree", "add", "--detach", "-q", str(tmp), rev], cwd=ROOT, check=True)
    try:
        yield tmp
    finally:
        subprocess.run(["git", "worktree", "remove", "--force", str(tmp)], cwd=ROOT)
        shutil.rmtree(tmp.parent, ignore_errors=True)


def compare(args, side_a: tuple[str, Path, list[str]], side_b: tuple[str, Path, list[str]]) -> int:
    """Median ratio B / A of frames/s over alternating pairs of runs; each side (label, tree, CLI args)."""
    a, b = side_a[0], side_b[0]
    sides = {a: side_a, b: side_b}
    w = args.workers[-1]                              # the default [1, 2]: 2
    print(f"# {args.spec}, first {args.frames} frames, {w} workers, {args.pairs} pairs {a} / {b}; {cpu_name()}, "
          f"{os.cpu_count()} cores; load {os.getloadavg()[0]:.1f}; {time.strftime('%Y-%m-%d %H:%M')}")
    for s in (a, b):                                   # warm-up: kernels compiled or loaded, assets cached
        run_once(args.spec, 8, w, args.backend, sides[s][2], sides[s][1])
    loop, whole = [], []
    for i in range(args.pairs):
        # the order alternates (A B, B A, ...): a drift of the machine's speed during the set biases
        # the A-first pairs one way and the B-first pairs the other, instead of every pair the same way
        order = (a, b) if i % 2 == 0 else (b, a)
        runs = {s: run_once(args.spec, args.frames, w, args.backend, sides[s][2], sides[s][1]) for s in order}
        ra, rb = runs[a], runs[b]
        loop.append(rb["loop_fps"] / ra["loop_fps"])
        whole.append(rb["wall_fps"] / ra["wall_fps"])
        print(f"pair {i + 1} ({'A B' if i % 2 == 0 else 'B A'}): {a} {ra['loop_fps']:.2f}, {b} {rb['loop_fps']:.2f} frames/s rendering loop = "
              f"{loop[-1]:.3f} (whole command {ra['wall_fps']:.2f} / {rb['wall_fps']:.2f} = {whole[-1]:.3f}); "
              f"{b} worker ms: " + ", ".join(f"{k} {v:.1f}" for k, v in rb["stages"].items()))
    ml, mw = statistics.median(loop), statistics.median(whole)
    ok = ml >= args.target
    print(f"median ratio {b} / {a}: {ml:.4f} rendering loop (pairs {min(loop):.3f}-{max(loop):.3f}), {mw:.4f} whole "
          f"command; target {args.target:.2f}: {'met' if ok else 'NOT met'}; load {os.getloadavg()[0]:.1f}")
    return 0 if ok else 1


if __name__ == "__main__":
    main()
