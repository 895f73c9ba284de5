"""Service overhead and event latency: a job submitted over HTTP vs the same `synth generate`.

    python scripts/bench_service.py [--spec scene_specs/dttd_synthetic.yaml] [--frames 120]
                                    [--workers 2] [--sensor ideal] [--repeats 3]

Each repeat runs the plain command (`synth generate SPEC --out ... --frames N --workers W`)
and the same job through a `synth serve` on a free loopback port (submit -> `end` event),
alternating which goes first. Both are timed end to end (process start-up included: the
service runs the very same command as a child), and each one's own summary line gives the
frames/s of the rendering itself. Event latency: for every `frame` event, the time it reached
the client minus the modification time of the frame's ``_meta.json`` (written last, so the
moment the frame became complete; same machine, same clock). Medians are printed.
"""

from __future__ import annotations

import argparse
import json
import re
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "tests"))

FPS = re.compile(r"= ([\d.]+) frames/s")


def run_generate(spec: Path, out: Path, frames: int, workers: int, sensor: str | None) -> tuple[float, float]:
    cmd = [sys.executable, "-m", "synth.cli", "generate", str(spec), "--out", str(out), "--frames", str(frames),
           "--workers", str(workers), "--quiet"] + (["--sensor", sensor] if sensor else [])
    t0 = time.perf_counter()
    p = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=3600)
    wall = time.perf_counter() - t0
    if p.returncode:
        raise SystemExit(f"generate failed: {p.stderr[-2000:]}")
    return wall, float(FPS.search(p.stdout).group(1))


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of one process (the server itself, not its job children)."""
    import os
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def run_job(srv, spec: Path, frames: int, sensor: str | None) -> tuple[float, float, list[float], float, float]:
    c = srv.client()
    cpu0 = cpu_seconds(srv.proc.pid)
    t0 = time.perf_counter()
    jid = c.submit(spec, frames=frames, sensor=sensor)
    lat = []
    job_dir = srv.root / "jobs" / jid
    for ev in c.events(jid, timeout=3600):
        if ev.event == "frame":
            now = time.time()
            lat.append(now - (job_dir / ev.data["files"]["meta"]).stat().st_mtime)
        elif ev.event == "end":
            break
    wall = time.perf_counter() - t0
    st = c.status(jid)
    if st["state"] != "done" or st["frames_done"] != frames:
        raise SystemExit(f"job ended {st['state']} with {st['frames_done']}/{frames} frames: {st['error']}")
    log = (job_dir / "generate.log").read_text()
    child_s = st["finished"] - st["started"]        # the child's own run, launch to exit seen
    return wall, float(FPS.search(log).group(1)), lat, wall - child_s, cpu_seconds(srv.proc.pid) - cpu0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--spec", default=str(REPO / "scene_specs" / "dttd_synthetic.yaml"))
    ap.add_argument("--frames", type=int, default=120)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--sensor", default="ideal")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--json", help="also write the figures here")
    a = ap.parse_args()
    from service_helpers import Server
    tmp = Path(tempfile.mkdtemp(prefix="bench_service_"))
    srv = Server(tmp / "root", "--workers", str(a.workers))     # (after the helper's --workers 1: it wins)
    gen_wall, gen_fps, job_wall, job_fps, lat, overhead, server_cpu = [], [], [], [], [], [], []
    try:
        srv.start()
        for i in range(a.repeats):
            order = ("gen", "job") if i % 2 == 0 else ("job", "gen")
            for what in order:
                if what == "gen":
                    out = tmp / f"gen{i}"
                    w, f = run_generate(Path(a.spec), out, a.frames, a.workers, a.sensor)
                    gen_wall.append(w)
                    gen_fps.append(f)
                    shutil.rmtree(out, ignore_errors=True)
                else:
                    w, f, ls, ov, cpu = run_job(srv, Path(a.spec), a.frames, a.sensor)
                    job_wall.append(w)
                    job_fps.append(f)
                    lat += ls
                    overhead.append(ov)
                    server_cpu.append(cpu)
                print(f"repeat {i} {what}: {w:.2f} s wall, {f:.2f} frames/s rendering", flush=True)
    finally:
        srv.stop()
        shutil.rmtree(tmp, ignore_errors=True)
    med = statistics.median
    lat_ms = sorted(x * 1000 for x in lat)
    res = {
        "frames": a.frames, "workers": a.workers, "repeats": a.repeats,
        "generate_wall_s": med(gen_wall), "job_wall_s": med(job_wall),
        "generate_fps_end_to_end": a.frames / med(gen_wall), "job_fps_end_to_end": a.frames / med(job_wall),
        "generate_fps_rendering": med(gen_fps), "job_fps_rendering": med(job_fps),
        "event_latency_ms_median": med(lat_ms), "event_latency_ms_p95": lat_ms[int(0.95 * (len(lat_ms) - 1))],
        "event_latency_ms_max": lat_ms[-1],
    }
    # pairs run back to back share the machine's load best: the median of their ratios
    res["end_to_end_ratio_pairs"] = med([g / j for g, j in zip(gen_wall, job_wall)])
    res["rendering_ratio_pairs"] = med([j / g for g, j in zip(gen_fps, job_fps)])
    res["service_overhead_s"] = med(overhead)            # submit->end minus the child's own run
    res["service_overhead_share"] = med([o / w for o, w in zip(overhead, job_wall)])
    res["server_cpu_s_per_job"] = med(server_cpu)        # the server's own CPU while a job ran
    res["server_cpu_share_of_one_core"] = med([c / w for c, w in zip(server_cpu, job_wall)])
    print(json.dumps(res, indent=1))
    if a.json:
        Path(a.json).write_text(json.dumps(res, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
