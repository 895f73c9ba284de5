"""Time the Azure Kinect sensor model per 1280x720 frame on one core.

Steps timed separately (medians of --runs): the depth camera's render (not part of the sensor
budget), the time-of-flight noise (target <= 15 ms) and the depth -> colour transformation
(``transform``: the gather path with the clean colour depth, as the pipeline runs it;
``transform_forward``: every block rasterised, the reference; timed alternately), plus the
colour effects. The scene is a plate 1 m in front of a wall at 3 m (many discontinuity pixels)
seen by the DTTD colour camera (1280x720, rational distortion).

``--dttd N``: instead, N frames of scene_specs/dttd_synthetic.yaml are made once (clean colour
depth and ToF depth exactly as the pipeline makes them) and only the transform is replayed on
them, gather and forward alternating in one process; prints medians and the two paths'
agreement (valid masks; values within 0.5 mm).

    LP_NUM_THREADS=1 python scripts/bench_sensor.py [--sensor NAME] [--runs 15] [--json OUT] [--dttd 6]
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

from synth.pipeline import render_depth_view
from synth.render import create_renderer  # noqa: E402
from synth.sensors import create_sensor  # noqa: E402
from synth.pipeline import sense  # noqa: E402
from synth.calibrate.report import clean_frame, colour_camera, edge_target  # noqa: E402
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
    ap.add_argument("--check", action="store_true", help="only check that the compiled kernels give the same "
                    "bytes as the numpy formulations (ToF with three parameter sets, depth view, colour noise, mm) and "
                    "the transform's block rasteriser the per-triangle one")
    ap.add_argument("--dttd", type=int, default=0, help="replay the transform on N DTTD frames (gather vs forward)")
    ap.add_argument("--steps", type=int, default=0, help="time every step of the pipeline's sensor stage on N "
                    "frames of dttd_synthetic.yaml (the first 3 excluded), as FrameProducer.produce runs them")
    a = ap.parse_args(argv)
    if a.check:
        return check(a.sensor)
    cv2.setNumThreads(1)
    if a.dttd:
        return replay(a.sensor, a.dttd, a.runs, a.json)
    if a.steps:
        return steps(a.sensor, a.steps, a.json)
    sensor = create_sensor(a.sensor)
    renderer = create_renderer("raster")
    cam = colour_camera(1280)
    scene, _, _, _ = edge_target(cam, sensor.T_colour_depth, 1.0, 3.0)
    clean = clean_frame(scene, renderer)
    tr = sensor.transform_for(cam, renderer.gl_context())
    times = {"render_depth_view": [], "tof_noise": [], "transform": [], "transform_forward": [], "rgb": [],
             "simulate_total": []}
    for i in range(a.runs + 2):
        rng = np.random.default_rng(i)
        t0 = time.perf_counter()
        view = render_depth_view(sensor, scene, renderer)
        t1 = time.perf_counter()
        tof = simulate_tof(sensor.geometry, view.Z, view.normals, view.ir, sensor.tof, rng)
        t2 = time.perf_counter()
        zc = tr(tof.depth_m, clean.depth)
        t3 = time.perf_counter()
        tr(tof.depth_m)
        t3b = time.perf_counter()
        apply_rgb(scene, clean.rgb, sensor.rgb, rng)
        t4 = time.perf_counter()
        sense(sensor, scene, clean, renderer, rng, rng)
        t5 = time.perf_counter()
        if i >= 2:   # warm-up: shader compilation, caches
            for k, dt in zip(times, (t1 - t0, t2 - t1, t3 - t2, t3b - t3, t4 - t3b, t5 - t4)):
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


def steps(sensor_name: str, n: int, json_out) -> int:
    """Median ms of each step of a frame with this sensor, in one process: the colour render and its
    distortion (shared with the ideal sensor), then the sensor stage's own steps."""
    from synth.pipeline import FrameProducer
    from synth.render.base import render_views
    from synth.sampling.rng import frame_rng
    from synth.scene import Pass
    from synth.spec.load import load_spec, with_overrides
    try:
        from render_farm.worker import keep_freed_memory
        keep_freed_memory()                               # as a farm worker does
    except ImportError:  # pragma: no cover
        pass
    spec = load_spec(os.path.join(os.path.dirname(__file__), "..", "scene_specs", "dttd_synthetic.yaml"))
    spec = with_overrides(spec, "dttd_synthetic", sensor=sensor_name)
    fp = FrameProducer(spec, "dttd_synthetic")
    sensor, d = fp.sensor, fp.distorter
    names = ("colour_render", "distortion", "depth_camera_view", "depth_view", "tof", "transform_mm", "rgb")
    times = {k: [] for k in names}
    seed = spec.dataset.seed
    for k in range(n):
        s_, f = k // 10, k % 10
        scene = fp.sampler.frame(s_, f)
        t = [time.perf_counter()]
        out = fp.renderer.render(scene, d.source, passes=frozenset({Pass.RGB}))
        t.append(time.perf_counter())
        rgb, clean_depth = d.colour(out.rgb), d.nearest(out.depth)
        t.append(time.perf_counter())
        rendered = render_views(fp.renderer, scene, sensor.views(scene))["depth_camera"]
        t.append(time.perf_counter())
        view = sensor.depth_view(rendered)
        t.append(time.perf_counter())
        tof = sensor.noisy_depth(view, frame_rng(seed, s_, f, "sensor"))
        t.append(time.perf_counter())
        # the transform and the millimetres in one step, as AzureKinect.process runs them
        sensor.to_colour(tof.depth_m, scene.camera, fp.gl_context, clean_depth, mm=True)
        t.append(time.perf_counter())
        apply_rgb(scene, rgb, sensor.rgb, frame_rng(seed, s_, f, "rgb"), clean_depth)
        t.append(time.perf_counter())
        if k >= 3:
            for name, a, b in zip(names, t, t[1:]):
                times[name].append((b - a) * 1e3)
    med = {k: round(float(np.median(v)), 2) for k, v in times.items()}
    med["sensor_total"] = round(sum(med[k] for k in names[2:]), 2)
    res = {"sensor": sensor_name, "cpu": cpu_model(), "date": time.strftime("%Y-%m-%d"), "frames": n,
           "LP_NUM_THREADS": os.environ.get("LP_NUM_THREADS"), "median_ms": med}
    print(json.dumps(res, indent=1))
    if json_out:
        with open(json_out, "w") as fh:
            json.dump(res, fh, indent=1)
    fp.close()
    return 0


def replay(sensor_name: str, n: int, runs: int, json_out) -> int:
    """The transform alone on ``n`` DTTD frames: gather and forward alternating, medians over all."""
    from synth.pipeline import FrameProducer
    from synth.render.base import render_views
    from synth.sampling.rng import frame_rng
    from synth.scene import Pass
    from synth.spec.load import load_spec, with_overrides
    spec = load_spec(os.path.join(os.path.dirname(__file__), "..", "scene_specs", "dttd_synthetic.yaml"))
    spec = with_overrides(spec, "dttd_synthetic", sensor=sensor_name)
    fp = FrameProducer(spec, "dttd_synthetic")
    sensor = fp.sensor
    frames = []
    for k in range(n):
        s, f = k // 2, 7 * (k % 2)
        scene = fp.sampler.frame(s, f)
        out = fp.renderer.render(scene, fp.distorter.source, passes=frozenset({Pass.RGB}))
        view = sensor.depth_view(render_views(fp.renderer, scene, sensor.views(scene))["depth_camera"])
        frames.append((sensor.noisy_depth(view, frame_rng(spec.dataset.seed, s, f, "sensor")).depth_m,
                       fp.distorter.nearest(out.depth)))
    tr = sensor.transform_for(fp.sampler.camera, fp.gl_context)
    gat, fwd, agree = [], [], []
    for r in range(runs + 1):
        for depth, clean in frames:
            t0 = time.perf_counter()
            a = tr(depth, clean)
            t1 = time.perf_counter()
            b = tr(depth)
            t2 = time.perf_counter()
            if r:
                gat.append((t1 - t0) * 1e3)
                fwd.append((t2 - t1) * 1e3)
            else:
                both = (a > 0) & (b > 0)
                agree.append(((a > 0) == (b > 0)).mean())
                agree.append(float((np.abs(a - b)[both] < 5e-4).mean()))
    fp.close()
    res = {"sensor": sensor_name, "cpu": cpu_model(), "date": time.strftime("%Y-%m-%d"), "frames": n, "runs": runs,
           "median_ms": {"transform_gather": round(float(np.median(gat)), 2),
                         "transform_forward": round(float(np.median(fwd)), 2)},
           "min_ms": {"transform_gather": round(float(np.min(gat)), 2),
                      "transform_forward": round(float(np.min(fwd)), 2)},
           "mask_agreement_min": round(float(min(agree[0::2])), 6),
           "values_within_0.5mm_min": round(float(min(agree[1::2])), 6)}
    print(json.dumps(res, indent=1))
    if json_out:
        with open(json_out, "w") as f:
            json.dump(res, f, indent=1)
    return 0


def check(sensor_name: str) -> int:
    """Compiled kernels (synth.sensors._fused) against the numpy formulations, byte for byte."""
    import synth.sensors.azure_kinect as ak
    import synth.sensors.rgb as rgbm
    from synth.sensors import _fused
    from synth.sensors.base import depth_to_mm
    from synth.sensors.tof import simulate_tof_numpy
    sensor = create_sensor(sensor_name)
    renderer = create_renderer("raster")
    cam = colour_camera(1280)
    bad = []
    p0 = sensor.tof
    variants = [p0, p0.model_copy(update=dict(mixed_depth="phase_mix", emitter_baseline_m=-0.02, noise_exponent=1.0,
                                              max_range_m=2.0, min_range_m=0.8, saturation=149.3)),
                p0.model_copy(update=dict(temporal_noise=False, validity_spread=0.0, wiggle_mm=0.0, shadow=False,
                                          noise_correlation_px=0.0, multipath=False, edge_filter=False))]
    for near, far in ((0.35, 1.2), (1.0, 3.0)):
        scene, _, _, _ = edge_target(cam, sensor.T_colour_depth, near, far)
        clean = clean_frame(scene, renderer)
        out = render_views_of(sensor, scene, renderer)
        v1 = sensor.depth_view(out)
        ak._fused = None
        try:
            v2 = sensor.depth_view(out)
        finally:
            ak._fused = _fused
        for x, y, what in ((v1.Z, v2.Z, "Z"), (v1.normals, v2.normals, "normals"), (v1.ir, v2.ir, "ir")):
            if not np.array_equal(x, y):
                bad.append(f"depth view {what} at {near}/{far} m")
        for k, p in enumerate(variants):
            a = simulate_tof(sensor.geometry, v1.Z, v1.normals, v1.ir, p, np.random.default_rng(k))
            b = simulate_tof_numpy(sensor.geometry, v1.Z, v1.normals, v1.ir, p, np.random.default_rng(k))
            if not (np.array_equal(a.depth_m, b.depth_m) and np.array_equal(a.amplitude, b.amplitude)
                    and a.reasons == b.reasons):
                bad.append(f"tof variant {k} at {near}/{far} m")
            if not np.array_equal(depth_to_mm(a.depth_m), _mm_numpy(a.depth_m)):
                bad.append(f"depth_to_mm at {near}/{far} m")
            if not _quads_equal_triangles(sensor, cam, renderer, a.depth_m):
                bad.append(f"transform's block rasteriser at {near}/{far} m")
        x, _ = apply_rgb(scene, clean.rgb, sensor.rgb, np.random.default_rng(7))
        rgbm._fused = None
        try:
            y, _ = apply_rgb(scene, clean.rgb, sensor.rgb, np.random.default_rng(7))
        finally:
            rgbm._fused = _fused
        if not np.array_equal(x, y):
            bad.append(f"colour noise at {near}/{far} m")
    renderer.close()
    print("compiled kernels == numpy: " + ("OK" if not bad else "DIFFER: " + "; ".join(bad)))
    return 1 if bad else 0


def _quads_equal_triangles(sensor, cam, renderer, depth_m) -> bool:
    """The transform's rasteriser drawing full blocks as quads == drawing their two triangles."""
    from synth.sensors import _quad_raster as q
    tr = sensor.transform_for(cam, renderer.gl_context())
    c, lut = tr.colour, tr.lut
    P = q.project_depth(np.ascontiguousarray(depth_m, np.float32), tr.rr[0], tr.rr[1], tr.rr[2], tr.t, lut.map,
                        lut.fx, lut.fy, lut.cx, lut.cy, c.fx, c.fy, c.cx, c.cy, True, c.height, c.width, 3.0)
    return np.array_equal(q.raster_blocks(*P, c.height, c.width, True), q.raster_blocks(*P, c.height, c.width, False))


def render_views_of(sensor, scene, renderer):
    from synth.render.base import render_views
    return render_views(renderer, scene, sensor.views(scene))[ak_view()]


def ak_view() -> str:
    from synth.sensors.azure_kinect import DEPTH_VIEW
    return DEPTH_VIEW


def _mm_numpy(depth_m):
    mm = np.rint(depth_m * 1000.0)
    mm[(mm > 65535) | ~np.isfinite(mm)] = 0
    return mm.astype(np.uint16)


if __name__ == "__main__":
    sys.exit(main())
