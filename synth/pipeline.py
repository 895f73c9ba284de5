"""The main job: spec -> sampled frames -> render -> distort -> sensor -> DTTD-layout dataset.

:class:`FrameProducer` makes one frame's :class:`~synth.dataset.FrameRecord` from
``(scene, frame)`` alone, so any frame can be re-rendered by itself. :func:`generate` runs
many frames on a pool of worker processes, each with one long-lived renderer; each worker
writes its frames itself (atomically, meta last), and the main process tracks progress,
then writes the per-scene metadata and the train/test lists. A rerun into the same folder
skips complete frames; a folder holding other content is refused.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from synth import __version__
from synth.assets import AssetLibrary
from synth.dataset.layout import DTTDReader, DTTDWriter, FrameRecord
from synth.render import create_renderer
from synth.render.base import render_views
from synth.sampling.frame import FrameSampler
from synth.sampling.placement import asset_scales
from synth.sampling.rng import frame_rng
from synth.sensors import CleanFrame, create_sensor
from synth.sensors.camera import Distorter
from synth.errors import SynthError
from synth.scene import Pass
from synth.spec import Spec, content_fingerprint, parse_spec

STAGES = ("sampling", "render", "distortion", "sensor", "encode", "write")


def load_library(spec: Spec, name: str) -> AssetLibrary:
    lib = AssetLibrary.load(spec.asset_library)
    for folder in spec.asset_folders:
        lib = lib.add_folder(folder)
    return lib


def scene_name(spec: Spec, s: int) -> str:
    return f"{spec.dataset.name}_{s:05d}"


def is_test_scene(spec: Spec, s: int) -> bool:
    """The split is by scene (scenes are independent random draws, so every k-th is as good as
    any): exactly ``test_fraction`` of any prefix of scenes, stable when a set is extended."""
    f = spec.dataset.test_fraction
    return int(np.floor((s + 1) * f + 1e-9)) > int(np.floor(s * f + 1e-9))


def camera_name(spec: Spec) -> str:
    return spec.camera.preset if spec.camera.preset != "custom" else "custom"


class FrameProducer:
    """One worker's long-lived state: sampler, renderer, sensor, distortion maps."""

    def __init__(self, spec: Spec, name: str, library: AssetLibrary | None = None):
        self.spec = spec
        self.library = library or load_library(spec, name)
        self.sampler = FrameSampler(spec, self.library, name)
        self.distorter = Distorter(self.sampler.camera)
        self.sensor = create_sensor(spec.sensor.name, **spec.sensor.params)
        self.renderer = create_renderer(spec.backend, settings=spec.render, znear=spec.camera.znear,
                                        zfar=spec.camera.zfar)
        self.gl_context = self.renderer.gl_context()    # shared with the sensor where the backend has one

    def produce(self, s: int, f: int, timings: dict | None = None) -> FrameRecord:
        spec = self.spec
        t = {} if timings is None else timings
        t0 = time.perf_counter()
        scene = self.sampler.frame(s, f)
        t1 = time.perf_counter()
        passes = {Pass.RGB} | ({Pass.AMODAL} if (spec.outputs.visibility or spec.outputs.amodal_masks) else set())
        out = self.renderer.render(scene, self.distorter.source, passes=frozenset(passes))
        t2 = time.perf_counter()
        d = self.distorter
        rgb, depth, ids = d.colour(out.rgb), d.nearest(out.depth), d.nearest(out.ids)
        # visible fractions are taken where both masks were rendered (the pinhole image)
        fractions = _visible_fractions(out.ids, out.amodal)
        amodal = {i: d.nearest(m) for i, m in out.amodal.items()} if spec.outputs.amodal_masks else {}
        t3 = time.perf_counter()
        views = render_views(self.renderer, scene, self.sensor.views(scene))   # e.g. its depth camera
        sensed = self.sensor.simulate(scene, CleanFrame(rgb, depth, ids), views,
                                      frame_rng(spec.dataset.seed, s, f, "sensor"),
                                      frame_rng(spec.dataset.seed, s, f, "rgb"), gl_context=self.gl_context)
        t4 = time.perf_counter()
        rec = self._record(scene, sensed.rgb, sensed.depth_mm, ids, amodal, fractions, sensed.extra)
        t.update(sampling=t1 - t0, render=t2 - t1, distortion=t3 - t2, sensor=t4 - t3)
        return rec

    def _record(self, scene, rgb, depth_mm, ids, amodal, fractions, sensor_extra) -> FrameRecord:
        from scipy.ndimage import find_objects
        spec = self.spec
        n_inst = len(scene.objects)
        lut = np.zeros(n_inst + 1, np.uint16)
        for o in scene.objects:
            lut[o.instance_id] = o.class_id
        label = np.take(lut, ids)
        poses = {o.class_id: scene.T_cam_obj(o) for o in scene.objects}
        counts = count_ids(ids, n_inst)
        present = [int(lut[i]) for i in range(1, n_inst + 1) if counts[i] > 0]
        extra: dict = {}
        if spec.outputs.extra_meta:
            vis, boxes, names = {}, {}, {}
            slices = find_objects(ids.astype(np.uint8) if n_inst < 255 else ids, max_label=n_inst)
            for o in scene.objects:
                n = int(counts[o.instance_id])
                names[str(o.class_id)] = o.name
                if n == 0:
                    continue
                sy, sx = slices[o.instance_id - 1]
                boxes[str(o.class_id)] = [sx.start, sy.start, sx.stop - sx.start, sy.stop - sy.start]
                entry = {"visible_pixels": n}
                if o.instance_id in fractions:
                    entry["visible_fraction"] = fractions[o.instance_id]
                vis[str(o.class_id)] = entry
            extra = {
                "camera_pose": scene.T_world_cam.tolist(),
                "object_names": names,
                "visibility": vis,
                "bbox_visible": boxes,
                "seed": {"spec_seed": scene.seed, "scene": scene.scene_index, "frame": scene.frame_index},
                "lighting": {"preset": scene.lighting_preset,
                             "lights": [{"direction": list(L.direction), "colour": list(L.colour),
                                         "intensity": L.intensity, "kelvin": L.kelvin} for L in scene.lights],
                             "ambient": scene.environment.ambient,
                             "environment": scene.environment.image.stem if scene.environment.image else None},
            }
            if sensor_extra:
                extra["sensor"] = sensor_extra
        amodal_cls = {lut[i]: m for i, m in amodal.items()} if spec.outputs.amodal_masks else {}
        cam = self.sampler.camera
        return FrameRecord(scene_name(spec, scene.scene_index), scene.frame_index, rgb, depth_mm, label, poses,
                           cam.K, list(cam.distortion), extra, amodal_cls, spec.outputs.jpeg_quality,
                           present=sorted(present))

    def close(self):
        self.renderer.close()


def count_ids(ids: np.ndarray, n: int) -> np.ndarray:
    """Pixel count of each id 0..n in a uint16 id image (a histogram, fast for few ids)."""
    if n < 255:
        hist = cv2.calcHist([ids.astype(np.uint8)], [0], None, [256], [0, 256])
        return hist[: n + 1, 0].astype(np.int64)
    return np.bincount(ids.ravel(), minlength=n + 1)


def _visible_fractions(ids: np.ndarray, amodal: dict[int, np.ndarray]) -> dict[int, float]:
    """Visible / unoccluded pixel count per instance (BOP's visib_fract), from one image."""
    if not amodal:
        return {}
    counts = count_ids(ids, max(amodal))
    out = {}
    for i, m in amodal.items():
        full = int(np.count_nonzero(m))
        out[i] = round(min(int(counts[i]) / full, 1.0), 6) if full else 0.0
    return out


# --- the job ---------------------------------------------------------------------------------

@dataclass
class RunSummary:
    written: int = 0
    skipped: int = 0
    seconds: float = 0.0
    stage_ms: dict = field(default_factory=dict)
    out: Path | None = None


def plan_frames(spec: Spec, frames: int | None) -> list[tuple[int, int]]:
    F = spec.dataset.frames_per_scene
    total = spec.dataset.scenes * F
    n = total if frames is None else min(frames, total)
    return [(g // F, g % F) for g in range(n)]


_WORKER: dict = {}


def _init_worker(spec_json: str, name: str, out: str, threads: int):
    os.environ["LP_NUM_THREADS"] = str(threads)   # llvmpipe: one thread per worker process
    try:
        import cv2
        cv2.setNumThreads(threads)
        spec = parse_spec(json.loads(spec_json), name)
        _WORKER["producer"] = FrameProducer(spec, name)
        _WORKER["writer"] = DTTDWriter(out)
    except Exception as exc:  # reported on the first task, as one line
        _WORKER["error"] = exc if isinstance(exc, SynthError) else SynthError(
            f"{name}: backend {json.loads(spec_json)['backend']!r} failed to start in a worker: "
            f"{type(exc).__name__}: {exc}")


def _render_one(task: tuple[int, int]):
    if "error" in _WORKER:
        raise _WORKER["error"]
    return _produce_and_write(_WORKER["producer"], _WORKER["writer"], *task)


def _produce_and_write(producer: FrameProducer, writer: DTTDWriter, s: int, f: int):
    t: dict = {}
    rec = producer.produce(s, f, t)
    t0 = time.perf_counter()
    files = writer.encode(rec)
    t1 = time.perf_counter()
    writer.write_frame(rec, files)
    t["encode"], t["write"] = t1 - t0, time.perf_counter() - t1
    return s, f, rec.objects(), t


def check_spec(spec: Spec, name: str) -> tuple[AssetLibrary, FrameSampler]:
    """Everything that can be checked without rendering: assets, textures, maps, backend, sensor."""
    from synth.render.base import BACKENDS
    from synth.sensors import SENSORS
    library = load_library(spec, name)
    sampler = FrameSampler(spec, library, name)
    if spec.backend not in BACKENDS:
        raise SynthError(f"{name}: backend: unknown renderer {spec.backend!r} (choose from {', '.join(BACKENDS)})")
    if spec.sensor.name not in SENSORS:
        raise SynthError(f"{name}: sensor.name: unknown sensor {spec.sensor.name!r} "
                         f"(choose from {', '.join(SENSORS)})")
    try:
        create_sensor(spec.sensor.name, **spec.sensor.params)
    except SynthError as exc:
        raise SynthError(f"{name}: {exc}") from None
    return library, sampler


def generate(spec: Spec, name: str, out: str | Path, frames: int | None = None, workers: int | None = None,
             progress: bool = True) -> RunSummary:
    out = Path(out)
    library, sampler = check_spec(spec, name)    # before anything is written
    writer = DTTDWriter(out)
    fingerprint = {"content": content_fingerprint(spec), "spec": name, "synth": __version__,
                   "spec_json": spec.model_dump(mode="json")}
    if writer.claim(fingerprint):
        writer.remove_stale_temporaries()       # left by a run that was killed mid-write
    writer.write_classes(library.names)
    scales = asset_scales(sampler.groups)
    for a in library:
        writer.write_object(a.name, a.mesh_path, a.points_path, a.info, scale=scales.get(a.id, 1.0))
    cam = sampler.camera
    writer.write_camera(camera_name(spec), cam.K, list(cam.distortion))

    tasks = plan_frames(spec, frames)
    todo = [t for t in tasks if not writer.is_complete(scene_name(spec, t[0]), t[1])]
    summary = RunSummary(skipped=len(tasks) - len(todo), out=out)
    objects_seen: dict[int, dict[int, list[int]]] = {}
    pending = set(todo)
    done = DTTDReader(out)
    for s, f in tasks:
        if (s, f) not in pending:
            objects_seen.setdefault(s, {})[f] = done.meta(scene_name(spec, s), f)["objects"]
    workers = workers or os.cpu_count() or 1
    workers = max(1, min(workers, len(todo) or 1))
    stage_times: dict[str, list[float]] = {k: [] for k in STAGES}
    bar = _progress(len(tasks), summary.skipped, progress)
    t_start = time.perf_counter()
    try:
        for s, f, objs, t in _run(spec, name, out, todo, workers, library):
            objects_seen.setdefault(s, {})[f] = objs
            for k, v in t.items():
                stage_times.setdefault(k, []).append(v)
            summary.written += 1
            bar.update(1)
    finally:
        bar.close()
        summary.seconds = time.perf_counter() - t_start
        _finish(spec, writer, tasks, objects_seen)
    summary.stage_ms = {k: 1000 * float(np.median(v)) for k, v in stage_times.items() if v}
    return summary


def _run(spec, name, out, todo, workers, library):
    if not todo:
        return
    if workers == 1:
        producer, writer = FrameProducer(spec, name, library), DTTDWriter(out)
        try:
            for s, f in todo:
                yield _produce_and_write(producer, writer, s, f)
        finally:
            producer.close()
        return
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
    from concurrent.futures.process import BrokenProcessPool
    spec_json = json.dumps(spec.model_dump(mode="json"))
    # A worker that fails to start (or dies) breaks the pool: the run stops with an error
    # instead of hanging; complete frames stay, and a rerun resumes after them.
    with ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn"), initializer=_init_worker,
                             initargs=(spec_json, name, str(out), 1)) as pool:
        queue = iter(todo)
        running = set()
        try:
            for task in queue:
                running.add(pool.submit(_render_one, task))
                if len(running) >= 2 * workers:
                    done, running = wait(running, return_when=FIRST_COMPLETED)
                    for fut in done:
                        yield fut.result()
            for fut in running:
                yield fut.result()
        except BrokenProcessPool:
            raise SynthError("generate: a worker process died (out of memory, or the renderer failed to start); "
                             "complete frames are kept - rerun the same command to resume") from None
        except BaseException:               # Ctrl-C, an error in a frame: stop the workers now
            for fut in running:
                fut.cancel()
            _stop_workers(pool)
            raise


def _stop_workers(pool) -> None:
    """Terminate a pool's worker processes (a frame being written is lost, never half-kept:
    its files are temporaries until renamed, and the next run deletes them)."""
    for proc in list(getattr(pool, "_processes", {}).values()):
        proc.terminate()
    pool.shutdown(wait=False, cancel_futures=True)


def _finish(spec: Spec, writer: DTTDWriter, tasks, objects_seen) -> None:
    """Scene metadata and lists for every complete, contiguous run of frames from 00000."""
    train, test = [], []
    F = spec.dataset.frames_per_scene
    for s in sorted({s for s, _ in tasks}):
        seen = objects_seen.get(s, {})
        n = 0
        while n < F and n in seen:
            n += 1
        if n == 0:
            continue
        sc = scene_name(spec, s)
        objs = sorted({i for f in range(n) for i in seen[f]})
        writer.write_scene_meta(sc, camera_name(spec), n, objs)
        (test if is_test_scene(spec, s) else train).extend(f"{sc}/data/{f:05d}" for f in range(n))
    writer.write_lists(train, test)


class _NoBar:
    def update(self, n):
        pass

    def close(self):
        pass


def _progress(total: int, done: int, enabled: bool):
    if not enabled:
        return _NoBar()
    from tqdm import tqdm
    return tqdm(total=total, initial=done, unit="frame", dynamic_ncols=True, file=sys.stderr,
                smoothing=0.1, bar_format="{l_bar}{bar}| {n_fmt}/{total_fmt} [{elapsed}<{remaining}, {rate_fmt}]")
