#!/usr/bin/env python
"""Benchmark the render farm: ray vs local throughput, Ray start-up, per-worker memory.

    .venv/bin/python scripts/bench_farm.py throughput [--frames 300] [--runs 3] [--workers 2]
    .venv/bin/python scripts/bench_farm.py startup [--runs 3] [--workers 2]
    .venv/bin/python scripts/bench_farm.py memory [--frames 10000] [--executor ray] [--resolution 320 180]
    .venv/bin/python scripts/bench_farm.py sweep [--runs 3] [--variants 4] [--frames 2] [--executor ray] \
        [--before OLD_TREE]
    .venv/bin/python scripts/bench_farm.py switch [--variants 6] [--sensor ideal] [--resolution 320 180]

throughput: `synth generate scene_specs/dttd_synthetic.yaml --frames N` with `--executor local`
and `--executor ray` back to back (alternating, each into a fresh folder), wall clock of the
whole command; prints the medians and their ratio.
startup: the seconds from `ray.init` (a Ray started here) to every actor holding a warm
renderer, and the same for the local pool; then `ray.shutdown`.
memory: one long run; each worker's resident memory after each task, read from the job
ledger (tasks.rss_mb); prints the series' warm-up value, final value and drift.
sweep: `synth generate` of a random sweep (--variants x --frames at 96x54) with this tree's code
and, when --before names another source tree (e.g. `git archive REV | tar -x -C DIR`), with
that one, alternating, each into a fresh folder: wall clock of the whole command and the CPU
seconds of the processes it waited for (RUSAGE_CHILDREN); prints medians and their ratio.
switch: one worker (render_farm.worker.BatchRenderer, in this process) of a job of --variants
variants (lighting.intensity swept) renders 3 frames of each variant in turn; the CPU seconds
of each variant's first frame (the switch included) against the median of the others.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sqlite3
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
SPEC = "scene_specs/dttd_synthetic.yaml"


def run(executor: str, frames: int, workers: int, extra: list[str] = ()) -> tuple[float, Path, float, float]:
    """(wall s of the command, folder, job s after the checks, s until the first worker was up)"""
    out = Path(tempfile.mkdtemp(prefix="synth-farm-bench-")) / "ds"
    cmd = [sys.executable, "-m", "synth.cli", "generate", SPEC, "--out", str(out), "--frames", str(frames),
           "--workers", str(workers), "--executor", executor, "--quiet", *extra]
    t0 = time.perf_counter()
    p = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if p.returncode != 0:
        raise SystemExit(p.stderr)
    import re
    m = re.search(r"in ([\d.]+) s = .*first up after ([\d.]+) s", p.stdout)
    return wall, out, float(m.group(1)), float(m.group(2))


def throughput(a) -> None:
    walls = {"local": [], "ray": []}
    steady = {"local": [], "ray": []}
    for i in range(a.runs):
        for ex in (("local", "ray") if i % 2 == 0 else ("ray", "local")):
            wall, out, job, up = run(ex, a.frames, a.workers)
            shutil.rmtree(out.parent, ignore_errors=True)
            walls[ex].append(wall)
            steady[ex].append(a.frames / (job - up))
            print(f"run {i + 1} {ex}: {wall:.1f} s wall = {a.frames / wall:.2f} frames/s; first worker up after "
                  f"{up:.1f} s, then {a.frames / (job - up):.2f} frames/s", flush=True)
    m = {k: statistics.median(v) for k, v in walls.items()}
    st = {k: statistics.median(v) for k, v in steady.items()}
    print(json.dumps({"frames": a.frames, "workers": a.workers, "wall_s": walls, "median_wall_s": m,
                      "wall_fps": {k: a.frames / v for k, v in m.items()}, "ray_over_local_wall": m["local"] / m["ray"],
                      "steady_fps": steady, "median_steady_fps": st,
                      "ray_over_local_steady": st["ray"] / st["local"]}))


def sweep(a) -> None:
    import resource
    import yaml
    tmp = Path(tempfile.mkdtemp(prefix="synth-sweep-bench-"))
    spec = yaml.safe_load((ROOT / SPEC).read_text())
    spec["camera"]["resolution"] = [96, 54]
    spec["dataset"].update(scenes=1, frames_per_scene=a.frames)
    spec["sweep"] = {"mode": "random", "variants": a.variants, "seed": 3, "axes": {"lighting.intensity": [0.5, 2.0]}}
    (tmp / "sweep.yaml").write_text(yaml.safe_dump(spec))
    trees = {"after": ROOT} | ({"before": Path(a.before).resolve()} if a.before else {})
    res = {k: {"wall_s": [], "cpu_s": []} for k in trees}
    for i in range(a.runs):
        for name in (list(trees) if i % 2 == 0 else list(trees)[::-1]):
            out = tmp / f"{name}{i}"
            cmd = [sys.executable, "-m", "synth.cli", "generate", str(tmp / "sweep.yaml"), "--out", str(out),
                   "--workers", str(a.workers), "--executor", a.executor, "--quiet"]
            r0, t0 = resource.getrusage(resource.RUSAGE_CHILDREN), time.perf_counter()
            p = subprocess.run(cmd, cwd=trees[name], capture_output=True, text=True)
            wall, r1 = time.perf_counter() - t0, resource.getrusage(resource.RUSAGE_CHILDREN)
            if p.returncode != 0:
                raise SystemExit(p.stderr)
            res[name]["wall_s"].append(round(wall, 2))
            res[name]["cpu_s"].append(round(r1.ru_utime + r1.ru_stime - r0.ru_utime - r0.ru_stime, 2))
            print(name, res[name]["wall_s"][-1], "s wall", res[name]["cpu_s"][-1], "s cpu", flush=True)
            shutil.rmtree(out, ignore_errors=True)
    med = {k: {m: statistics.median(v[m]) for m in v} for k, v in res.items()}
    out = {"variants": a.variants, "frames": a.frames, "executor": a.executor, "workers": a.workers, "runs": res,
           "median": med}
    if "before" in med:
        out["after_over_before_wall"] = med["after"]["wall_s"] / med["before"]["wall_s"]
    print(json.dumps(out))
    shutil.rmtree(tmp, ignore_errors=True)


def switch(a) -> None:
    import yaml
    from render_farm.worker import BatchRenderer, TaskSpec, WorkerConfig
    from synth.spec import parse_spec
    base = yaml.safe_load((ROOT / SPEC).read_text())
    base["camera"]["resolution"] = list(a.resolution)
    base["sensor"] = a.sensor
    tmp = Path(tempfile.mkdtemp(prefix="synth-switch-bench-"))
    parts = {}
    for i in range(a.variants):
        base["lighting"]["intensity"] = 0.5 + 0.3 * i
        spec = parse_spec(json.loads(json.dumps(base)), "switch")
        parts[f"{i:03d}"] = (json.dumps(spec.model_dump(mode="json")), str(tmp / f"{i:03d}"))
    w = BatchRenderer(WorkerConfig("switch", parts, "000"))
    first, warm = [], []
    for v in parts:
        for f in range(3):
            t0 = time.process_time()
            w.run(TaskSpec(0, 0, [f], v))
            (first if f == 0 else warm).append(round(time.process_time() - t0, 4))
    w.close()
    shutil.rmtree(tmp, ignore_errors=True)
    print(json.dumps({"sensor": a.sensor, "resolution": a.resolution, "first_frame_cpu_s": first,
                      "median_switch_cpu_s": statistics.median(first[1:]), "median_warm_cpu_s": statistics.median(warm)}))


def startup(a) -> None:
    import ray
    from render_farm.executors import LocalExecutor, RayExecutor
    from render_farm.worker import WorkerConfig
    from synth.spec import load_spec
    spec = load_spec(ROOT / SPEC)
    cfg = WorkerConfig.single(json.dumps(spec.model_dump(mode="json")), "dttd_synthetic.yaml", tempfile.mkdtemp())
    res = {"ray_init": [], "ray_ready": [], "local_ready": []}
    for _ in range(a.runs):
        for name, ex in (("ray", RayExecutor()), ("local", LocalExecutor())):
            t0 = time.perf_counter()
            if name == "ray":
                ray.init(address="local", num_cpus=a.workers, include_dashboard=False, log_to_driver=False, configure_logging=False)
                res["ray_init"].append(time.perf_counter() - t0)
            n, ready = ex.start(cfg, a.workers, None, None), 0
            while ready < n:
                ready += sum(e.kind == "ready" for e in ex.poll(1.0))
            res[f"{name}_ready"].append(time.perf_counter() - t0)
            ex.shutdown()
            if name == "ray":
                ray.shutdown()
    print(json.dumps({"workers": a.workers, "seconds": res,
                      "median_s": {k: statistics.median(v) for k, v in res.items()}}))


def memory(a) -> None:
    tmp = Path(tempfile.mkdtemp(prefix="synth-farm-mem-"))
    import yaml
    spec = yaml.safe_load((ROOT / SPEC).read_text())
    spec["camera"]["resolution"] = list(a.resolution)
    spec["sensor"] = a.sensor
    (tmp / "mem.yaml").write_text(yaml.safe_dump(spec))
    out = tmp / "ds"
    t0 = time.perf_counter()
    p = subprocess.run([sys.executable, "-m", "synth.cli", "generate", str(tmp / "mem.yaml"), "--out", str(out),
                        "--frames", str(a.frames), "--workers", str(a.workers), "--executor", a.executor, "--quiet"],
                       cwd=ROOT, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if p.returncode != 0:
        raise SystemExit(p.stderr)
    con = sqlite3.connect(out / "synth_ledger.sqlite")
    rows = con.execute("SELECT worker, finished, frames_done, rss_mb FROM tasks WHERE state='done' "
                       "ORDER BY finished").fetchall()
    per: dict[str, list] = {}
    for w, _, n, rss in rows:
        per.setdefault(w, []).append((n, rss))
    report = {}
    for w, series in per.items():
        frames, rss = 0, []
        for n, r in series:
            frames += n
            rss.append((frames, r))
        warm = [r for f, r in rss if f >= a.warmup]
        report[w] = {"frames": frames, "rss_first": rss[0][1], "rss_after_warmup": warm[0] if warm else None,
                     "rss_max_after_warmup": max(warm) if warm else None, "rss_last": rss[-1][1],
                     "drift_after_warmup": (rss[-1][1] / warm[0] - 1) if warm else None,
                     "series_every_10th": [(f, round(r, 1)) for f, r in rss[::10]]}
    shutil.rmtree(tmp, ignore_errors=True)
    print(json.dumps({"frames": a.frames, "executor": a.executor, "resolution": a.resolution, "wall_s": wall,
                      "warmup_frames": a.warmup, "workers": report}, indent=1))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="what", required=True)
    t = sub.add_parser("throughput")
    t.add_argument("--frames", type=int, default=300)
    t.add_argument("--runs", type=int, default=3)
    t.add_argument("--workers", type=int, default=2)
    s = sub.add_parser("startup")
    s.add_argument("--runs", type=int, default=3)
    s.add_argument("--workers", type=int, default=2)
    m = sub.add_parser("memory")
    m.add_argument("--frames", type=int, default=10000)
    m.add_argument("--workers", type=int, default=2)
    m.add_argument("--executor", default="ray")
    m.add_argument("--resolution", type=int, nargs=2, default=[320, 180])
    m.add_argument("--sensor", default="ideal")
    m.add_argument("--warmup", type=int, default=500, help="frames per worker counted as warm-up")
    w = sub.add_parser("sweep")
    w.add_argument("--runs", type=int, default=3)
    w.add_argument("--variants", type=int, default=4)
    w.add_argument("--frames", type=int, default=2, help="frames per variant")
    w.add_argument("--workers", type=int, default=2)
    w.add_argument("--executor", default="ray")
    w.add_argument("--before", help="another source tree to run the same sweep with (the code before a change)")
    c = sub.add_parser("switch")
    c.add_argument("--variants", type=int, default=6)
    c.add_argument("--sensor", default="ideal")
    c.add_argument("--resolution", type=int, nargs=2, default=[320, 180])
    a = ap.parse_args()
    {"throughput": throughput, "startup": startup, "memory": memory, "sweep": sweep, "switch": switch}[a.what](a)


if __name__ == "__main__":
    main()
