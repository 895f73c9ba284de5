"""The frame producer: spec -> sampled frame -> render -> distort -> sensor -> a frame record.

:class:`FrameProducer` makes one frame's :class:`~synth.dataset.FrameRecord` from
``(scene, frame)`` alone, so any frame can be re-rendered by itself, by any process on any
machine. Running many of them is the render farm's business (``render_farm/``: its
``run.generate`` is the entry point of a job).
"""

from __future__ import annotations

import time

import cv2
import numpy as np

from synth.assets import AssetLibrary
from synth.dataset.layout import FrameRecord, FrameTruth, Visibility, scene_name
from synth.render import create_renderer
from synth.render.base import render_views
from synth.sampling.frame import FrameSampler
from synth.sampling.rng import frame_rng
from synth.sensors import CleanFrame, SensorOutput, create_sensor
from synth.camera import Distorter
from synth.errors import SynthError
from synth.scene import FrameScene, Pass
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


def sense(sensor, scene: FrameScene, clean: CleanFrame, renderer, rng_depth: np.random.Generator,
          rng_rgb: np.random.Generator) -> SensorOutput:
    """A sensor's output for one frame, its extra views rendered through ``renderer`` (the backend
    interface only; the backend's GL context shared where it offers one) - what the pipeline does."""
    return sensor.simulate(scene, clean, render_views(renderer, scene, sensor.views(scene)), rng_depth, rng_rgb,
                           gl_context=renderer.gl_context())


def render_depth_view(sensor, scene: FrameScene, renderer):
    """A depth sensor's clean view of ``scene`` (its :meth:`views` rendered through ``renderer``,
    then read by its ``depth_view``)."""
    (out,) = render_views(renderer, scene, sensor.views(scene)).values()
    return sensor.depth_view(out)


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
        extra = {}
        if spec.placement.mode == "physics":      # what the scene's drop did (the same in all its frames)
            extra["placement"] = self.sampler.scene(scene.scene_index).simulation.to_json()
        return FrameRecord(scene_name(spec, scene.scene_index), scene.frame_index, rgb, depth_mm, label, poses,
                           cam.K, list(cam.distortion), extra, amodal_cls, present=sorted(present), truth=truth)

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
