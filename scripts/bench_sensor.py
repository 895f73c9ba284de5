"""Time the Azure Kinect sensor model per 1280x720 frame on one core.

Steps timed separately (medians of --runs): the depth camera's render (not part of the sensor
budget), the time-of-flight noise (target <= 15 ms) and the depth -> colour transformation
(target <= 15 ms), plus the colour effects. The scene is a plate 1 m in front of a wall at 3 m
(many discontinuity pixels) seen by the DTTD colour camera (1280x720, rational distortion).

    LP_NUM_THREADS=1 python scripts/bench_sensor.py [--sensor NAME] [--runs 15] [--json OUT]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time

os.environ.setdefault("LP_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from synth.render import create_renderer  # noqa: E402
from synth.sensors import create_sensor  # noqa: E402
from synth.sensors.base import sense  # noqa: E402
from synth.sensors.report import clean_frame, colour_camera, edge_target  # noqa: E402
from synth.sensors.tof import simulate_tof  # noqa: E402
from synth.sensors.rgb import apply_rgb  # noqa: E402


def cpu_model() -> str:
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True).stdout
        for line in out.splitlines():
            if line.startswith("Model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sensor", default="azure_kinect_nfov_unbinned")
    ap.add_argument("--runs", type=int, default=15)
    ap.add_argument("--json", default=None)
    a = ap.parse_args(argv)
    cv2.setNumThreads(1)
    sensor = create_sensor(a.sensor)
    renderer = create_renderer("raster")
    cam = colour_camera(1280)
    scene, _, _, _ = edge_target(cam, sensor.T_colour_depth, 1.0, 3.0)
    clean = clean_frame(scene, renderer)
    tr = sensor.transform_for(cam, renderer.gl_context())
    times = {"render_depth_view": [], "tof_noise": [], "transform": [], "rgb": [], "simulate_total": []}
    for i in range(a.runs + 2):
        rng = np.random.default_rng(i)
        t0 = time.perf_counter()
        view = sensor.render_view(scene, renderer)
        t1 = time.perf_counter()
        tof = simulate_tof(sensor.geometry, view.Z, view.normals, view.ir, sensor.tof, rng)
        t2 = time.perf_counter()
        zc = tr(tof.depth_m)
        t3 = time.perf_counter()
        apply_rgb(scene, clean.rgb, sensor.rgb, rng)
        t4 = time.perf_counter()
        sense(sensor, scene, clean, renderer, rng, rng)
        t5 = time.perf_counter()
        if i >= 2:   # warm-up: shader compilation, caches
            for k, dt in zip(times, (t1 - t0, t2 - t1, t3 - t2, t4 - t3, t5 - t4)):
                times[k].append(dt * 1e3)
    res = {"sensor": a.sensor, "cpu": cpu_model(), "date": time.strftime("%Y-%m-%d"), "runs": a.runs,
           "gl_renderer": getattr(renderer, "device", "?"), "LP_NUM_THREADS": os.environ.get("LP_NUM_THREADS"),
           "depth_resolution": [sensor.depth_camera.width, sensor.depth_camera.height],
           "colour_resolution": [cam.width, cam.height], "valid_colour_px": int((zc > 0).sum()),
           "median_ms": {k: round(float(np.median(v)), 2) for k, v in times.items()},
           "min_ms": {k: round(float(np.min(v)), 2) for k, v in times.items()}}
    print(json.dumps(res, indent=1))
    if a.json:
        with open(a.json, "w") as f:
            json.dump(res, f, indent=1)
    renderer.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
