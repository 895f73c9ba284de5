#!/usr/bin/env python
"""Benchmark of the Blender (Cycles) backend: speed at 1280x720, agreement with the raster
backend, and worker memory over a long run.

    .venv/bin/python scripts/bench_blender.py speed  --frames 5            # default preset, 1280x720
    .venv/bin/python scripts/bench_blender.py speed  --frames 5 --per-scene 6
    .venv/bin/python scripts/bench_blender.py memory --frames 1000 --res 160 90

``speed`` renders ``--frames`` frames of different scenes (after one warm-up frame) at the
default preset, with the raster backend on the same FrameScene, and reports seconds per
frame (wall and process CPU), the per-object label IoU and the share of pixels valid in both
depth maps that agree within 1 mm. ``memory`` renders a long run in one warm worker (a new
scene every few frames: surfaces, textures, environment, lights, objects all swap) with the
pipeline's passes and prints the resident set size at frame 100 and at the end.
Results go to stdout as JSON lines (``--json FILE`` appends them to a file too).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from synth.assets import AssetLibrary  # noqa: E402
from synth.render.base import create_renderer  # noqa: E402
from synth.sampling.frame import FrameSampler  # noqa: E402
from synth.scene import Pass  # noqa: E402
from synth.spec.schema import Spec  # noqa: E402


def rss_mb() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    return float("nan")


def make_spec(w: int, h: int, scenes: int, fps: int, blender: dict) -> Spec:
    return Spec.model_validate({
        "dataset": {"name": "bench", "scenes": scenes, "frames_per_scene": fps, "seed": 2024},
        "camera": {"resolution": [w, h]},
        "render": {"blender": blender},
    })


def emit(rec: dict, path: str | None):
    line = json.dumps(rec)
    print(line, flush=True)
    if path:
        with open(path, "a") as f:
            f.write(line + "\n")


def agreement(a, b, scene) -> dict:
    ious = []
    for o in scene.objects:
        ma, mb = a.ids == o.instance_id, b.ids == o.instance_id
        u = (ma | mb).sum()
        if u:
            ious.append(float((ma & mb).sum() / u))
    both = (a.depth > 0) & (b.depth > 0)
    within = float((np.abs(a.depth - b.depth)[both] < 1e-3).mean()) if both.any() else float("nan")
    return {"min_iou": min(ious) if ious else float("nan"), "depth_1mm": within,
            "mean_rgb_raster": float(a.rgb.mean()), "mean_rgb_blender": float(b.rgb.mean())}


def speed(args):
    w, h = args.res or (1280, 720)
    k = args.per_scene
    spec = make_spec(w, h, args.frames // k + 1, k, json.loads(args.blender))
    sampler = FrameSampler(spec, AssetLibrary.load(), "bench")
    kw = dict(settings=spec.render, znear=spec.camera.znear, zfar=spec.camera.zfar)
    raster = create_renderer("raster", **kw)
    blender = create_renderer("blender", **kw)
    walls, cpus = [], []
    for s in range(args.frames + 1):
        scene = sampler.frame(s // k, s % k)
        t, c = time.perf_counter(), time.process_time()
        b = blender.render(scene, sampler.camera)
        wall, cpu = time.perf_counter() - t, time.process_time() - c
        a = raster.render(scene, sampler.camera)
        rec = {"bench": "speed", "frame": s, "res": [w, h], "warmup": s == 0, "wall_s": round(wall, 3),
               "cpu_s": round(cpu, 3), "stages": {k: round(v, 3) for k, v in b.timings.items()},
               "load1": os.getloadavg()[0], **agreement(a, b, scene)}
        emit(rec, args.json)
        if s:
            walls.append(wall)
            cpus.append(cpu)
    emit({"bench": "speed-summary", "res": [w, h], "device": blender.device, "frames": len(walls), "per_scene": k,
          "preset": spec.render.blender.model_dump(), "mean_wall_s": round(float(np.mean(walls)), 3),
          "median_wall_s": round(float(np.median(walls)), 3), "mean_cpu_s": round(float(np.mean(cpus)), 3),
          "cpu_cores": os.cpu_count()}, args.json)
    blender.close()


def memory(args):
    w, h = args.res or (160, 90)
    per_scene = 4
    spec = make_spec(w, h, (args.frames + per_scene - 1) // per_scene, per_scene, json.loads(args.blender))
    sampler = FrameSampler(spec, AssetLibrary.load(), "bench")
    blender = create_renderer("blender", settings=spec.render, znear=spec.camera.znear, zfar=spec.camera.zfar)
    passes = frozenset({Pass.RGB, Pass.AMODAL})
    marks = {}
    t0 = time.perf_counter()
    for i in range(args.frames):
        scene = sampler.frame(i // per_scene, i % per_scene)
        blender.render(scene, sampler.camera, passes=passes)
        n = i + 1
        if n in (1, 10, 100) or n % args.every == 0 or n == args.frames:
            marks[n] = rss_mb()
            emit({"bench": "memory", "frame": n, "rss_mb": round(marks[n], 1),
                  "elapsed_s": round(time.perf_counter() - t0, 1)}, args.json)
    ref = marks.get(100)
    last = marks[args.frames]
    emit({"bench": "memory-summary", "res": [w, h], "frames": args.frames, "rss_100_mb": ref,
          "rss_last_mb": round(last, 1),
          "growth_pct": None if ref is None else round(100 * (last - ref) / ref, 2),
          "s_per_frame": round((time.perf_counter() - t0) / args.frames, 3)}, args.json)
    blender.close()


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("what", choices=["speed", "memory"])
    ap.add_argument("--frames", type=int, default=None)
    ap.add_argument("--res", type=int, nargs=2, default=None, metavar=("W", "H"))
    ap.add_argument("--every", type=int, default=100, help="memory: RSS sample interval (frames)")
    ap.add_argument("--per-scene", type=int, default=1,
                    help="speed: frames per scene (1: every frame a new scene; more: views of one scene)")
    ap.add_argument("--blender", default="{}", help="BlenderOptions overrides as JSON")
    ap.add_argument("--json", default=None, help="append the JSON lines to this file")
    args = ap.parse_args()
    if args.frames is None:
        args.frames = 4 if args.what == "speed" else 1000
    (speed if args.what == "speed" else memory)(args)


if __name__ == "__main__":
    main()
