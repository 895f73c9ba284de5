#!/usr/bin/env python
"""Benchmark ``synth repair`` on a ~100k-face textured phone-scan-like input.

``--corpus`` runs the realistic corpus of fragmented scans (``synth.meshfix.scan_corpus``:
six shapes, 5.5-40 cm, ~100k faces each; their calibration statistics are printed
first) and PyMeshLab's sample meshes, each ``--runs`` times, one row per scan.
Otherwise it generates a Polycam-like scan (``--scan can``: a can in mm with an OBJ+MTL and absolute
texture paths; ``--scan shoe``: a GLB of a shoe-like object with a non-convex footprint
fused with the table; both with UV seams, fragments, holes, duplicate and non-manifold
faces; see ``synth.meshfix.synthetic``) or uses ``--input``, runs the real CLI several
times in fresh processes and prints the median wall and CPU time, the acceptance
figures and the median per-step timings from ``report.json``.  A run below acceptance
(exit 3) is reported, not hidden.

    .venv/bin/python scripts/bench_meshfix.py --runs 5 [--scan shoe|fragmented] [-- extra repair options]
    .venv/bin/python scripts/bench_meshfix.py --corpus --runs 3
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


def run_once(src: Path, out: Path, args, extra: list[str]) -> tuple[float, float, int, dict]:
    """One repair in a fresh process: wall, CPU (all its processes), exit status, report."""
    t0 = time.perf_counter()
    ru0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    proc = subprocess.run(
        [sys.executable, "-m", "synth.cli", "repair", str(src), "--out", str(out),
         "--target-faces", str(args.target_faces), "--texture-size", str(args.texture_size), *extra],
        cwd=ROOT, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    ru1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (ru1.ru_utime - ru0.ru_utime) + (ru1.ru_stime - ru0.ru_stime)
    if proc.returncode not in (0, 3):
        raise RuntimeError(proc.stderr.strip())
    return wall, cpu, proc.returncode, json.loads((out / "report.json").read_text())


def summary(report: dict, code: int) -> str:
    psnr = report["texture"]["psnr_db"]
    o = report["output"]
    return (f"{o['faces']} faces, {o['components']} comp., {o['self_intersecting_faces']} self-int., "
            f"{'closed' if o['watertight'] else 'OPEN'}, mean dev "
            f"{report['deviation_input_to_output']['mean_rel_diag'] * 100:.3f} % diag, p95 out->in "
            f"{report['deviation_output_to_input']['p95_rel_diag'] * 100:.3f} % diag, PSNR "
            f"{'-' if psnr is None else f'{psnr:.1f}'} dB, method: {report['repair_method']}, acceptance "
            + ("passed" if code == 0 else "FAILED: " + "; ".join(report.get("acceptance_failed", []))))


def machine_line() -> str:
    return (f"machine: {cpu_model()}, {os.cpu_count()} cores, load average "
            f"{' '.join(f'{x:.2f}' for x in os.getloadavg())}, {time.strftime('%Y-%m-%d %H:%M')}")


def bench_one(src: Path, tmp_path: Path, args, extra: list[str]) -> int:
    walls: list[float] = []
    cpus: list[float] = []
    steps: dict[str, list[float]] = {}
    for i in range(args.runs):
        wall, cpu, code, report = run_once(src, tmp_path / f"out{i}", args, extra)
        walls.append(wall)
        cpus.append(cpu)
        for s in report["steps"]:
            steps.setdefault(s["name"], []).append(s["seconds"])
        print(f"run {i + 1}: {wall:.2f} s wall, {cpu:.2f} s CPU, {report['total_seconds']:.2f} s in the repair, "
              + summary(report, code))
    print(f"\n{machine_line()}")
    print(f"median wall time over {args.runs} runs: {statistics.median(walls):.2f} s "
          f"(min {min(walls):.2f}, max {max(walls):.2f})")
    print(f"median CPU time (user+sys, all processes of a run): {statistics.median(cpus):.2f} s")
    print("median per-step seconds:")
    for name, vals in sorted(steps.items(), key=lambda kv: -statistics.median(kv[1])):
        print(f"  {name:36s} {statistics.median(vals):7.3f}")
    return 0


def sample_mesh_cases() -> list[tuple[str, Path, list[str]]]:
    out = subprocess.run([sys.executable, "-c", "import pymeshlab, os; print(os.path.dirname(pymeshlab.__file__))"],
                         capture_output=True, text=True, check=True)
    d = Path(out.stdout.strip()) / "tests" / "sample_meshes"
    return [("bunny10k_textured", d / "bunny10k_textured.obj", ["--units", "cm"]),
            ("bunny", d / "bunny.obj", ["--units", "cm"]), ("cow", d / "cow.obj", ["--units", "cm"]),
            ("airplane", d / "airplane.obj", ["--units", "cm"]), ("bone", d / "bone.ply", ["--units", "m"]),
            ("face000", d / "rangemaps" / "face000.ply", ["--open-scan", "shell"])]


def bench_corpus(tmp_path: Path, args) -> int:
    from synth.meshfix.io import load_scan
    from synth.meshfix.mesh import weld
    from synth.meshfix.scan_corpus import CORPUS, make_fragmented_scan, scan_statistics

    cases: list[tuple[str, Path, list[str]]] = []
    print("corpus calibration statistics (welded input):")
    for k, (shape, size, fmt) in enumerate(CORPUS):
        scan = make_fragmented_scan(tmp_path, np.random.default_rng(args.seed + k), shape, size, fmt)
        raw, _ = load_scan(scan.path, 2_000_000, False)
        mesh, _ = weld(raw)
        st = scan_statistics(mesh.vertices, mesh.faces, np.random.default_rng(0))
        print(f"  {shape} {size * 100:.1f} cm {fmt}: " + ", ".join(f"{k2} {v}" for k2, v in st.items()))
        cases.append((f"{shape} {size * 100:.1f} cm", scan.path, ["--units", "m"] if fmt == "obj" else []))
    if not args.no_samples:
        cases += sample_mesh_cases()
    if args.only:
        cases = [c for c in cases if any(c[0].startswith(o) for o in args.only)]
    print(f"\n{machine_line()}\n")
    failed = 0
    for name, src, extra in cases:
        try:
            runs = [run_once(src, tmp_path / f"out-{name.replace(' ', '_')}-{i}", args, [*extra, *args.extra])
                    for i in range(args.runs)]
        except RuntimeError as exc:  # refused (exit 2): one row saying so
            failed += 1
            print(f"{name}: refused: {exc}", flush=True)
            continue
        wall = statistics.median(r[0] for r in runs)
        cpu = statistics.median(r[1] for r in runs)
        _, _, code, report = runs[-1]
        failed += code != 0
        print(f"{name}: median {wall:.1f} s wall, {cpu:.1f} s CPU over {args.runs} run(s); "
              f"input {report['input']['faces']} faces, {report['input']['components']} comp., "
              f"{report['input']['holes']} loops; " + summary(report, code), flush=True)
    print(f"\n{machine_line()}")
    return 1 if failed else 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--input", type=Path, help="scan to repair (default: generate a ~100k-face one)")
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--target-faces", type=int, default=25_000)
    ap.add_argument("--texture-size", type=int, default=2048)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--scan", choices=("can", "shoe", "fragmented"), default="can",
                    help="generated scan (without --input); fragmented: the corpus shoe")
    ap.add_argument("--corpus", action="store_true", help="the whole corpus and PyMeshLab's sample meshes")
    ap.add_argument("--no-samples", action="store_true", help="with --corpus: skip PyMeshLab's sample meshes")
    ap.add_argument("--only", nargs="+", help="with --corpus: only the cases whose names start so")
    ap.add_argument("extra", nargs="*", help="further `synth repair` options (after --)")
    args = ap.parse_args()

    with tempfile.TemporaryDirectory(prefix="bench-meshfix-") as tmp:
        tmp_path = Path(tmp)
        if args.corpus:
            return bench_corpus(tmp_path, args)
        if args.input is not None:
            src = args.input
        elif args.scan == "fragmented":
            from synth.meshfix.scan_corpus import make_fragmented_scan

            scan = make_fragmented_scan(tmp_path, np.random.default_rng(args.seed), "shoe", 0.30, "glb")
            src = scan.path
        elif args.scan == "shoe":
            from synth.meshfix.synthetic import make_shoe_scan

            scan = make_shoe_scan(tmp_path, np.random.default_rng(args.seed), name="shoe100k")
            src = scan.path
        else:
            from synth.meshfix.synthetic import make_can_scan

            scan = make_can_scan(tmp_path, np.random.default_rng(args.seed), name="scan100k",
                                 n_theta=560, n_z=80, texture_size=2048)
            src = scan.path
        if args.input is None:
            print(f"generated {src.name}: {scan.faces} faces")
        return bench_one(src, tmp_path, args, args.extra)


if __name__ == "__main__":
    raise SystemExit(main())
