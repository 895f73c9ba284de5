#!/usr/bin/env python
"""Benchmark ``synth repair`` on a ~100k-face textured phone-scan-like input.

Generates a Polycam-like scan (``--scan can``: a can in mm with an OBJ+MTL and absolute
texture paths; ``--scan shoe``: a GLB of a shoe-like object with a non-convex footprint
fused with the table; both with UV seams, fragments, holes, duplicate and non-manifold
faces; see ``synth.meshfix.synthetic``) or uses ``--input``, runs the real CLI several
times in fresh processes and prints the median wall and CPU time, the acceptance
figures and the median per-step timings from ``report.json``.  A run below acceptance
(exit 3) is reported, not hidden.

    .venv/bin/python scripts/bench_meshfix.py --runs 5 [--scan shoe] [-- extra repair options]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def cpu_model() -> str:
    try:
        for line in subprocess.run(["lscpu"], capture_output=True, text=True).stdout.splitlines():
            if line.startswith("Model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--input", type=Path, help="scan to repair (default: generate a ~100k-face one)")
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--target-faces", type=int, default=25_000)
    ap.add_argument("--texture-size", type=int, default=2048)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--scan", choices=("can", "shoe"), default="can", help="generated scan (without --input)")
    ap.add_argument("extra", nargs="*", help="further `synth repair` options (after --)")
    args = ap.parse_args()

    with tempfile.TemporaryDirectory(prefix="bench-meshfix-") as tmp:
        tmp_path = Path(tmp)
        if args.input is None and args.scan == "shoe":
            from synth.meshfix.synthetic import make_shoe_scan

            scan = make_shoe_scan(tmp_path, np.random.default_rng(args.seed), name="shoe100k")
            src = scan.path
            print(f"generated {src.name}: {scan.faces} faces, 2048x2048 texture")
        elif args.input is None:
            from synth.meshfix.synthetic import make_can_scan

            scan = make_can_scan(tmp_path, np.random.default_rng(args.seed), name="scan100k",
                                 n_theta=560, n_z=80, texture_size=2048)
            src = scan.path
            print(f"generated {src.name}: {scan.faces} faces, 2048x2048 texture")
        else:
            src = args.input
        walls: list[float] = []
        cpus: list[float] = []
        steps: dict[str, list[float]] = {}
        for i in range(args.runs):
            out = tmp_path / f"out{i}"
            t0 = time.perf_counter()
            ru0 = resource.getrusage(resource.RUSAGE_CHILDREN)
            proc = subprocess.run(
                [sys.executable, "-m", "synth.cli", "repair", str(src), "--out", str(out),
                 "--target-faces", str(args.target_faces), "--texture-size", str(args.texture_size),
                 *args.extra],
                cwd=ROOT, capture_output=True, text=True)
            wall = time.perf_counter() - t0
            ru1 = resource.getrusage(resource.RUSAGE_CHILDREN)
            cpu = (ru1.ru_utime - ru0.ru_utime) + (ru1.ru_stime - ru0.ru_stime)
            if proc.returncode not in (0, 3):
                print(proc.stderr, file=sys.stderr)
                return proc.returncode
            report = json.loads((out / "report.json").read_text())
            walls.append(wall)
            cpus.append(cpu)
            for s in report["steps"]:
                steps.setdefault(s["name"], []).append(s["seconds"])
            psnr = report["texture"]["psnr_db"]
            o = report["output"]
            print(f"run {i + 1}: {wall:.2f} s wall, {cpu:.2f} s CPU, {report['total_seconds']:.2f} s pipeline, "
                  f"{o['faces']} faces, {o['self_intersecting_faces']} self-intersecting, "
                  f"mean dev {report['deviation_input_to_output']['mean'] * 1000:.3f} mm "
                  f"({report['deviation_input_to_output']['mean_rel_diag'] * 100:.3f} % diag), "
                  f"p95 out->in {report['deviation_output_to_input']['p95_rel_diag'] * 100:.3f} % diag, "
                  f"PSNR {'-' if psnr is None else f'{psnr:.1f}'} dB, method: {report['repair_method']}, "
                  f"acceptance {'passed' if proc.returncode == 0 else 'FAILED: ' + '; '.join(report.get('acceptance_failed', []))}")
        print(f"\nmachine: {cpu_model()}, {os.cpu_count()} cores, load average "
              f"{' '.join(f'{x:.2f}' for x in os.getloadavg())}")
        print(f"median wall time over {args.runs} runs: {statistics.median(walls):.2f} s "
              f"(min {min(walls):.2f}, max {max(walls):.2f})")
        print(f"median CPU time (user+sys, all processes of a run): {statistics.median(cpus):.2f} s")
        print("median per-step seconds:")
        for name, vals in sorted(steps.items(), key=lambda kv: -statistics.median(kv[1])):
            print(f"  {name:28s} {statistics.median(vals):7.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
