"""The main job: spec -> sampled frames -> render -> distort -> sensor -> DTTD-layout dataset.

:class:`FrameProducer` makes one frame's :class:`~synth.dataset.FrameRecord` from
``(scene, frame)`` alone, so any frame can be re-rendered by itself, by any process on any
machine. :func:`generate` runs a job through the render farm (render_farm/: an executor's
long-lived workers - local processes or Ray actors - write their frames themselves,
atomically, meta last; a ledger in the folder records every task; the lists and scene metas
are then assembled from what is on disk). A rerun into the same folder skips complete
frames; a folder holding other content, or whose inputs changed, is refused.
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path
from typing import Callable

import cv2
import numpy as np

from synth.assets import AssetLibrary
from synth.dataset import layout
from synth.dataset.layout import FrameRecord, FrameTruth, Visibility
from synth.render import create_renderer
from synth.render.base import render_views
from synth.sampling.frame import FrameSampler
from synth.sampling.rng import frame_rng
from synth.sensors import CleanFrame, create_sensor
from synth.sensors.camera import Distorter
from synth.errors import SynthError
from synth.scene import Pass
from synth.spec import Spec

STAGES = ("sampling", "render", "distortion", "sensor", "record", "encode", "write")


def load_library(spec: Spec, name: str) -> AssetLibrary:
    try:
        lib = AssetLibrary.load(spec.asset_library)
    except SynthError as exc:
        raise SynthError(f"{name}: asset_library: {exc}" if spec.asset_library else str(exc)) from None
    for i, folder in enumerate(spec.asset_folders):
        try:
            lib = lib.add_folder(folder)
        except SynthError as exc:
            raise SynthError(f"{name}: asset_folders[{i}]: {exc}") from None
    return lib


def scene_name(spec: Spec, s: int) -> str:
    """``<dataset.name>_synthetic_<NNNNN>``: DTTD's loaders route frames whose list line contains
    "synthetic" to synthetic-only augmentation (real backgrounds pasted behind the label mask), so
    every generated scene carries the word (once: a dataset name that has it is used as it is)."""
    name = spec.dataset.name
    return f"{name}_{s:05d}" if "synthetic" in name.lower() else f"{name}_synthetic_{s:05d}"


def scene_index(spec: Spec, folder: str) -> int | None:
    """The scene number of a scene folder named by :func:`scene_name` (None for any other name)."""
    prefix = scene_name(spec, 0)[:-5]
    tail = folder[len(prefix):]
    # five digits, more from scene 100000 on (``{s:05d}``), never a padded longer number
    ok = folder.startswith(prefix) and tail.isdigit() and (len(tail) == 5 or (len(tail) > 5 and tail[0] != "0"))
    return int(tail) if ok else None


def is_test_scene(spec: Spec, s: int) -> bool:
    """Whether scene ``s`` is in the test list (the layout's split rule)."""
    return layout.is_test_scene(s, spec.dataset.test_fraction)


def camera_name(spec: Spec) -> str:
    return spec.camera.preset if spec.camera.preset != "custom" else "custom"


class FrameProducer:
    """One worker's long-lived state: sampler, renderer, sensor, distortion maps."""

    def __init__(self, spec: Spec, name: str, library: AssetLibrary | None = None, renderer=None, sensor=None):
        """``renderer``: one to share (a farm worker's, made by :func:`renderer_for` with the
        same backend, render settings and depth range); it then outlives :meth:`close`.
        ``sensor``: one to share, made from the same sensor name and parameters."""
        self.spec = spec
        self.library = library or load_library(spec, name)
        self.sampler = FrameSampler(spec, self.library, name)
        self.distorter = Distorter(self.sampler.camera)
        self.sensor = create_sensor(spec.sensor.name, spec.sensor.params) if sensor is None else sensor
        self.sensor_uses_clean_depth = bool(getattr(self.sensor, "uses_clean_depth", True))
        self.owns_renderer = renderer is None
        self.renderer = renderer_for(spec) if renderer is None else renderer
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
        # the clean colour-camera depth only where the sensor reads it (the Azure Kinect model
        # delivers its own transformed depth and reads the clean one only for motion blur)
        depth = d.nearest(out.depth) if self.sensor_uses_clean_depth else None
        rgb, ids = d.colour(out.rgb), d.nearest(out.ids)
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
        t.update(sampling=t1 - t0, render=t2 - t1, distortion=t3 - t2, sensor=t4 - t3,
                 record=time.perf_counter() - t4)     # labels, pixel counts, boxes, the truth record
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
        truth = None
        if spec.outputs.extra_meta:
            vis, boxes, names = {}, {}, {}
            slices = find_objects(ids.astype(np.uint8) if n_inst < 255 else ids, max_label=n_inst)
            for o in scene.objects:
                n = int(counts[o.instance_id])
                names[o.class_id] = o.name
                if n == 0:
                    continue
                sy, sx = slices[o.instance_id - 1]
                boxes[o.class_id] = (sx.start, sy.start, sx.stop - sx.start, sy.stop - sy.start)
                vis[o.class_id] = Visibility(n, fractions.get(o.instance_id))
            truth = FrameTruth(
                camera_pose=scene.T_world_cam, object_names=names, visibility=vis, bbox_visible=boxes,
                seed={"spec_seed": scene.seed, "scene": scene.scene_index, "frame": scene.frame_index},
                lighting={"preset": scene.lighting_preset,
                          "lights": [{"direction": list(L.direction), "colour": list(L.colour),
                                      "intensity": L.intensity, "kelvin": L.kelvin} for L in scene.lights],
                          "ambient": scene.environment.ambient,
                          "environment": scene.environment.image.stem if scene.environment.image else None},
                sensor=sensor_extra or None)
        amodal_cls = {lut[i]: m for i, m in amodal.items()} if spec.outputs.amodal_masks else {}
        cam = self.sampler.camera
        return FrameRecord(scene_name(spec, scene.scene_index), scene.frame_index, rgb, depth_mm, label, poses,
                           cam.K, list(cam.distortion), {}, amodal_cls, spec.outputs.jpeg_quality,
                           present=sorted(present), truth=truth)

    def close(self):
        if self.owns_renderer:
            self.renderer.close()


def renderer_key(spec: Spec) -> str:
    """What a renderer is built from (:func:`renderer_for`): specs with the same key can share one."""
    import json
    return json.dumps([spec.backend, spec.render.model_dump(mode="json"), spec.camera.znear, spec.camera.zfar])


def renderer_for(spec: Spec):
    return create_renderer(spec.backend, settings=spec.render, znear=spec.camera.znear, zfar=spec.camera.zfar)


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
# The run layer (executors, ledger, retries, finalising) lives in render_farm/; generate() is
# its entry point for the CLI and library callers.

def check_spec(spec: Spec, name: str) -> tuple[AssetLibrary, FrameSampler]:
    """Everything that can be checked without rendering: assets, textures, maps, backend, sensor."""
    from synth.render.base import BACKENDS
    from synth.sensors import SENSORS
    library = load_library(spec, name)
    if library.missing:                 # one line; the spec may select the rest
        print(f"synth: note: {library.root}: {len(library.missing)} object(s) of the id table have no mesh file and "
              f"are left out: {', '.join(sorted(library.missing))}", file=sys.stderr)
    sampler = FrameSampler(spec, library, name)
    if spec.backend not in BACKENDS:
        raise SynthError(f"{name}: backend: unknown renderer {spec.backend!r} (choose from {', '.join(BACKENDS)})")
    if spec.sensor.name not in SENSORS:
        raise SynthError(f"{name}: sensor.name: unknown sensor {spec.sensor.name!r} "
                         f"(choose from {', '.join(SENSORS)})")
    try:
        create_sensor(spec.sensor.name, spec.sensor.params)
    except SynthError as exc:
        raise SynthError(f"{name}: {exc}") from None
    from synth.sampling.background import check_background_images
    check_background_images(spec, sampler, name)
    check_models(sampler, name)
    workers_that_fit(spec, name, sampler.camera)
    return library, sampler


def check_models(sampler: FrameSampler, name: str) -> None:
    """Load every model the spec can place once (textures decoded, geometry checked) - the
    bundled library is checked by its own tests; models from user folders were checked as
    they were added."""
    from synth.assets.checks import check_model
    from synth.assets.registry import BUNDLED
    seen = set()
    for gi, (pool, _) in enumerate(sampler.groups):
        for a in pool:
            if a.mesh_path in seen or Path(a.mesh_path).resolve().is_relative_to(BUNDLED.resolve()):
                continue
            seen.add(a.mesh_path)
            try:
                check_model(a.mesh_path)
            except SynthError as exc:
                raise SynthError(f"{name}: objects[{gi}]: asset '{a.name}': {exc}") from None


# Peak memory of one worker (measured on the raster backend: ~320 MB at 512x512, ~1060 MB at
# 2048x2048 with four objects): a fixed part plus ~190 bytes per colour pixel (render buffers,
# distortion maps, sensor images, encoders), plus the depth camera's fixed-size buffers.
WORKER_BASE_MB = {"ideal": 350.0}
WORKER_BASE_MB_SENSOR = 550.0
WORKER_BYTES_PER_PIXEL = 200.0
MEMORY_ENV = "SYNTH_MEMORY_MB"       # memory synth may plan with (default: the machine's MemAvailable)


def worker_memory_mb(spec: Spec, camera) -> float:
    base = WORKER_BASE_MB.get(spec.sensor.name, WORKER_BASE_MB_SENSOR)
    objects = sum(g.count[1] for g in spec.objects)
    per_px = WORKER_BYTES_PER_PIXEL + (2.0 * objects if (spec.outputs.visibility or spec.outputs.amodal_masks) else 0)
    return base + per_px * camera.width * camera.height / 1e6


def available_memory_mb() -> float | None:
    import os
    env = os.environ.get(MEMORY_ENV)
    if env:
        try:
            return float(env)
        except ValueError:
            raise SynthError(f"{MEMORY_ENV}: expected a number of MB, got {env!r}") from None
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return None


def workers_that_fit(spec: Spec, name: str, camera, wanted: int | None = None) -> int:
    """How many workers the machine's memory holds at the spec's resolution (at least one, else
    a one-line refusal naming camera.resolution and what fits)."""
    import os
    wanted = wanted or os.cpu_count() or 1
    avail = available_memory_mb()
    if avail is None:
        return wanted
    need = worker_memory_mb(spec, camera)
    fit = int(0.9 * avail // need)
    if fit < 1:
        mp = max(0.0, (0.9 * avail - (need - WORKER_BYTES_PER_PIXEL * camera.width * camera.height / 1e6))
                 / WORKER_BYTES_PER_PIXEL)
        raise SynthError(f"{name}: camera.resolution: {camera.width}x{camera.height} needs about {need / 1024:.1f} GB "
                         f"per worker, {avail / 1024:.1f} GB is available (about {mp:.1f} megapixels fit)")
    return min(wanted, fit)


def generate(spec: Spec, name: str, out: str | Path, frames: int | None = None, workers: int | None = None,
             progress: bool | Callable | None = True, executor: str = "local", address: str | None = None,
             **options) -> "RunSummary":
    """Render ``spec`` into ``out`` (resuming what is there). ``progress``: True for the CLI's bar
    on stderr, a callable to receive :class:`render_farm.job.Progress` after each change, or
    False/None. ``options``: batch, max_attempts, backoff_s, recycle_frames, memory_limit_mb
    (see :func:`render_farm.job.run_parts`). Quarantined tasks are in the summary (not raised)."""
    from render_farm.job import Part
    return generate_parts(name, [Part("", spec, Path(out))], out, frames, workers, progress, executor, address,
                          **options)[""]


def generate_parts(name: str, parts: list, root: str | Path, frames: int | None = None, workers: int | None = None,
                   progress: bool | Callable | None = True, executor: str = "local", address: str | None = None,
                   on_part_done: Callable | None = None, **options) -> dict:
    """:func:`generate` for one job of several datasets (:class:`render_farm.job.Part`, e.g. the
    variants of a sweep; the ledger in ``root``): label -> RunSummary."""
    from render_farm.job import run_parts
    if executor == "local":        # local workers share this machine's memory (the largest variant decides)
        from synth.sampling.frame import camera_from_spec
        need = []
        for p in parts:
            cam = camera_from_spec(p.spec.camera)
            need.append((workers_that_fit(p.spec, name, cam, workers), p.spec, cam))
        fit, spec, cam = min(need, key=lambda x: x[0])
        if fit < (workers or os.cpu_count() or 1):
            print(f"synth: note: {cam.width}x{cam.height} needs about {worker_memory_mb(spec, cam) / 1024:.1f} GB per "
                  f"worker; running {fit} worker(s) ({available_memory_mb() / 1024:.1f} GB available)", file=sys.stderr)
            workers = fit
    callback = progress if callable(progress) else (_ProgressBar() if progress else None)
    try:
        return run_parts(name, parts, Path(root), frames=frames, workers=workers, executor=executor, address=address,
                         progress=callback, on_part_done=on_part_done, **options)
    finally:
        if isinstance(callback, _ProgressBar):
            callback.close()


class _ProgressBar:
    """The CLI's consumer of progress: a tqdm bar on stderr."""

    def __init__(self):
        self.bar = None

    def __call__(self, p) -> None:
        if self.bar is None:
            from tqdm import tqdm
            self.bar = tqdm(total=p.total, initial=p.done, unit="frame", dynamic_ncols=True, file=sys.stderr,
                            smoothing=0.1, bar_format="{l_bar}{bar}| {n_fmt}/{total_fmt} "
                                                      "[{elapsed}<{remaining}, {rate_fmt}]{postfix}")
        if p.done > self.bar.n:
            self.bar.update(p.done - self.bar.n)
        post = f"{p.workers} workers" + (f", {p.failed_tasks} retrying" if p.failed_tasks else "") + \
            (f", {p.quarantined} quarantined" if p.quarantined else "")
        self.bar.set_postfix_str(post, refresh=False)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def __getattr__(name):           # RunSummary and plan_frames moved to render_farm.job
    if name in ("RunSummary", "plan_frames", "Progress"):
        import render_farm.job
        return getattr(render_farm.job, name)
    raise AttributeError(name)
