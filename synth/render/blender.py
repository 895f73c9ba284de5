"""The photoreal path: Cycles through the ``bpy`` module (Blender 4.5 LTS), same ground truth.

One :class:`BlenderRenderer` per worker process holds one warm Blender scene. Meshes are built
from :func:`synth.assets.mesh.load_mesh` arrays (the very geometry the raster backend draws),
so labels and depth agree with it to the pixel. Per frame only poses, lights, materials,
surfaces and the world change; ``use_persistent_data`` keeps Cycles' scene between renders.

A frame is two Cycles renders of the same scene:

* the *beauty* render: ``samples`` paths per pixel, Blackman-Harris pixel filter, adaptive
  sampling, OIDN denoising - the RGB image;
* the *truth* render: one path per pixel through the pixel centre (pixel filter width 0.01,
  no bounces, no denoising) - planar depth (Cycles' Z pass is camera Z for a perspective
  camera), the object index pass (``pass_index`` = instance id), the normal pass and an
  ``ir`` AOV. Cycles writes depth and the index from the first sample only, so with the
  sample on the pixel centre they are exact, never blended across edges - the same pixel
  centre the raster backend samples.

Both are read back from multilayer EXRs written by compositor File Output nodes (the Viewer
image reads back as zeros in background mode). Amodal masks are truth renders restricted to
the object's projected box (render border) with every other object hidden from camera rays.
The backend is four modules: this one (the renderer: what a frame's renders are, amodal masks),
:mod:`synth.render.blender_scene` (scene building: node graphs, caches, per-frame sync),
:mod:`synth.render.blender_device` (device selection) and :mod:`synth.render.blender_readback`
(EXR pass read-back). See ``synth/render/BLENDER.md``.
"""

from __future__ import annotations

import shutil
import sys
import tempfile
import time
from collections import OrderedDict
from pathlib import Path

import numpy as np

from synth.errors import SynthError
from synth.geometry import invert
from synth.render.base import RenderOutput, check_passes, object_bbox_pixels
from synth.render.blender_device import choose_device
from synth.render.blender_readback import BACKGROUND_DEPTH, _channel, _channels, _srgb_encode, render_exr
from synth.render.blender_scene import BlenderScene, _object_matrix
from synth.scene import COLOUR, DEFAULT_IR_CURVE, FrameScene, IRCurve, Pass
from synth.camera import CameraModel


class BlenderRenderer(BlenderScene):
    """Cycles backend. One instance (one warm Blender scene) per worker process."""

    name = "blender"
    passes = frozenset(Pass)

    def __init__(self, settings=None, znear: float = 0.05, zfar: float = 20.0):
        from synth.spec.schema import BlenderOptions, RenderSettings
        self.settings = settings if settings is not None else RenderSettings()
        self.opts: BlenderOptions = self.settings.blender
        self.znear, self.zfar = znear, zfar
        if "pymeshlab" in sys.modules:
            raise SynthError("backend 'blender': bpy cannot be imported after pymeshlab in the same process")
        try:
            import bpy
        except ImportError as exc:
            raise SynthError(f"backend 'blender' needs the bpy module ({exc})") from None
        self.bpy = bpy
        bpy.ops.wm.read_factory_settings(use_empty=True)
        self.scene = bpy.context.scene
        self.device = choose_device(bpy, self.settings.device)
        print(f"synth: blender backend (Cycles, bpy {bpy.app.version_string}) on {self.device}",
              file=sys.stderr, flush=True)
        shm = Path("/dev/shm")
        self.tmp = Path(tempfile.mkdtemp(prefix="synth_blender_", dir=shm if shm.is_dir() else None))
        self._meshes: OrderedDict[tuple, object] = OrderedDict()    # (path, k) -> bpy object
        self._textures: OrderedDict[Path, object] = OrderedDict()
        self._envs: OrderedDict[Path, tuple] = OrderedDict()
        self._surfaces: dict[str, object] = {}
        self._suns: list = []
        self._setup_scene()

    def _render_file(self, node, seed: int) -> dict[str, np.ndarray]:
        return render_exr(self.bpy, self.scene, self.tmp, node, seed)

    def render(self, scene: FrameScene, camera: CameraModel, *, T_world_cam: np.ndarray | None = None,
               passes: frozenset[Pass] = COLOUR, ir_curve: IRCurve = DEFAULT_IR_CURVE) -> RenderOutput:
        passes = check_passes(passes, self.passes, self.name)
        t0, c0 = time.perf_counter(), time.process_time()
        T_wc = np.asarray(scene.T_world_cam if T_world_cam is None else T_world_cam, float)
        W, H = camera.width, camera.height
        self._sync(scene, camera, T_wc, ir_curve)
        sc = self.scene
        sc.render.use_border = False
        seed = int(scene.seed + 7919 * scene.frame_index + 104729 * scene.scene_index) % (2**31 - 1)
        t1 = time.perf_counter()

        self._set_mode("truth", shaded=Pass.IR in passes)
        gt = self._render_file(self._out_gt, seed)
        t3 = time.perf_counter()
        depth = _channel(gt, "depth", (H, W))
        index = _channel(gt, "index", (H, W))
        valid = (depth > 0) & (depth < BACKGROUND_DEPTH) & (depth <= self.zfar * 1.001)
        ids = np.where(valid, np.rint(index), 0).astype(np.uint16)
        depth = np.where(valid, depth, 0.0).astype(np.float32)
        out = RenderOutput(None, depth, ids)
        if Pass.NORMALS in passes or Pass.IR in passes:
            nw = _channels(gt, "normal", "XYZ", (H, W))
            R_cw = invert(T_wc)[:3, :3]
            n = nw @ R_cw.T                                    # world -> OpenCV camera frame
            n /= np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-12)
            # face the viewer, like the raster backend
            fx, fy, cx, cy = camera.fx, camera.fy, camera.cx, camera.cy
            u, v = np.meshgrid(np.arange(W), np.arange(H))
            ray = np.stack([(u - cx) / fx, (v - cy) / fy, np.ones_like(u, float)], -1)
            n = np.where((np.sum(n * ray, -1) > 0)[..., None], -n, n)
            out.normals = np.where(valid[..., None], n, 0.0).astype(np.float32)
            out.ir = np.where(valid, _channel(gt, "ir", (H, W)), 0.0).astype(np.float32)
        if Pass.AMODAL in passes:
            self._set_mode("truth")
            out.amodal = self._amodal(scene, camera, T_wc, seed)
        t4 = time.perf_counter()
        # wall seconds per stage, plus the process CPU seconds (all Cycles threads) of the frame
        out.timings = {"sync": t1 - t0, "truth": t3 - t1, "amodal": t4 - t3}
        if Pass.RGB in passes:                    # the path-traced image only when colour is wanted
            out.rgb = self._render_beauty(scene, camera, seed)
            out.timings["beauty"] = time.perf_counter() - t4
        out.timings["cpu"] = time.process_time() - c0
        return out

    def _render_beauty(self, scene: FrameScene, camera: CameraModel, seed: int) -> np.ndarray:
        """The RGB image (sRGB uint8) of the frame ``render`` has just set up."""
        self.scene.render.use_border = False
        self._set_mode("beauty")
        beauty = self._render_file(self._out_rgb, seed)
        lin = _channels(beauty, "rgb", "RGB", (camera.height, camera.width))
        return (_srgb_encode(lin * scene.exposure) * 255.0 + 0.5).astype(np.uint8)

    def _amodal(self, scene: FrameScene, camera: CameraModel, T_wc: np.ndarray, seed: int) -> dict[int, np.ndarray]:
        """Full silhouettes: truth renders with the surfaces and all other objects hidden from camera
        rays, cropped to the projected boxes (render border). Objects whose boxes are disjoint cannot
        cover each other, so they share one render."""
        sc = self.scene
        W, H = camera.width, camera.height
        T_cw = invert(T_wc)
        live = [ob for ob in self._meshes.values() if not ob.hide_render]
        surfaces = [ob for ob in self._surfaces.values() if not ob.hide_render]
        out = {o.instance_id: np.zeros((H, W), np.uint8) for o in scene.objects}
        items = []
        for o in scene.objects:
            me = next(ob for ob in live if ob.get("synth_id") == o.instance_id)
            corners = np.asarray(me["synth_corners"], float).reshape(-1, 3)
            M = T_cw @ _object_matrix(o)
            box = object_bbox_pixels(corners @ M[:3, :3].T + M[:3, 3], camera)
            if box is not None:
                items.append((o.instance_id, me, box))
        groups: list[list] = []
        for it in items:
            for g in groups:
                if not any(_overlap(it[2], other[2]) for other in g):
                    g.append(it)
                    break
            else:
                groups.append([it])
        if not groups:
            return out
        for ob in surfaces:
            ob.visible_camera = False
        try:
            for g in groups:
                members = {id(it[1]) for it in g}
                for ob in live:
                    ob.visible_camera = id(ob) in members
                x0 = min(it[2][0] for it in g)
                y0 = min(it[2][1] for it in g)
                x1 = max(it[2][0] + it[2][2] for it in g)
                y1 = max(it[2][1] + it[2][3] for it in g)
                r = sc.render
                r.use_border = r.use_crop_to_border = True
                r.border_min_x, r.border_max_x = x0 / W, x1 / W
                r.border_min_y, r.border_max_y = 1 - y1 / H, 1 - y0 / H
                idx = _channel(self._render_file(self._out_gt, seed), "index", None)
                # the crop covers whole pixels of the border; rows count from the bottom
                bh, bw = idx.shape
                bx = int(round(r.border_min_x * W))
                by = H - (int(round(r.border_min_y * H)) + bh)
                ids = np.rint(idx).astype(np.int64)
                for iid, _, (x, y, w, h) in g:
                    sub = (ids == iid).astype(np.uint8)
                    m = out[iid]
                    m[by:by + bh, bx:bx + bw] = sub[: H - by, : W - bx]
                    m[:y] = 0                       # keep strictly to the object's own box
                    m[y + h:] = 0
                    m[:, :x] = 0
                    m[:, x + w:] = 0
        finally:
            sc.render.use_border = False
            sc.render.use_crop_to_border = False
            for ob in live:
                ob.visible_camera = True
            for ob in surfaces:
                ob.visible_camera = True
        return out

    def gl_context(self):
        return None          # Cycles renders without a GL context to share

    def close(self) -> None:
        try:
            self.bpy.ops.wm.read_factory_settings(use_empty=True)
        except Exception:
            pass
        shutil.rmtree(self.tmp, ignore_errors=True)


def _overlap(a, b) -> bool:
    return a[0] < b[0] + b[2] and b[0] < a[0] + a[2] and a[1] < b[1] + b[3] and b[1] < a[1] + a[3]
