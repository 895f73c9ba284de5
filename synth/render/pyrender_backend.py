"""pyrender backend: pyrender's PBR shading (offscreen, Mesa EGL/OSMesa on the CPU, EGL on a GPU).

Kept as the reference raster renderer: the same scene, the same camera model and the same
ground-truth conventions as the fast :mod:`synth.render.raster` path, with pyrender's
metallic-roughness shading for colour. Exact ids need one change to pyrender: its EGL path
always renders into a 4x multisampled framebuffer, whose resolve blends segmentation colours
and depths along edges; this backend makes that framebuffer single-sampled, so every pixel's
id and depth come from exactly one surface.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from synth.assets.images import environment_ldr, load_texture
from synth.assets.mesh import load_mesh
from synth.render.base import RenderOutput, check_passes, environment_background, hue_matrix
from synth.scene import COLOUR, DEFAULT_IR_CURVE, FrameScene, IRCurve, Pass
from synth.camera import CameraModel

OPENCV_TO_OPENGL = np.diag([1.0, -1.0, -1.0, 1.0])


def _pick_platform(requested: str) -> str:
    if requested != "auto":
        return requested
    import importlib.metadata
    import ctypes.util
    ver = tuple(int(x) for x in importlib.metadata.version("PyOpenGL").split(".")[:3])
    # OSMesa is faster on the CPU, but PyOpenGL < 3.1.10 cannot drive it; EGL works everywhere.
    if ver >= (3, 1, 10) and ctypes.util.find_library("OSMesa") and not os.environ.get("NVIDIA_VISIBLE_DEVICES"):
        return "osmesa"
    return "egl"


class PyrenderRenderer:
    name = "pyrender"
    passes = frozenset({Pass.RGB, Pass.AMODAL})     # no normals/IR pass: consumers derive or default them

    def __init__(self, settings=None, znear: float = 0.05, zfar: float = 20.0, platform: str | None = None):
        platform = platform or os.environ.get("SYNTH_PYRENDER_PLATFORM", "auto")
        os.environ.setdefault("PYOPENGL_PLATFORM", _pick_platform(platform))
        import pyrender
        import pyrender.renderer as prr
        _single_sample(prr)
        self.pyrender = pyrender
        self.platform = os.environ["PYOPENGL_PLATFORM"]
        self.znear, self.zfar = znear, zfar
        self._r = None
        self._size = None
        self._meshes: dict = {}

    def _renderer(self, w: int, h: int):
        if self._size != (w, h):
            if self._r is not None:
                self._r.delete()
            self._r = self.pyrender.OffscreenRenderer(w, h)
            self._size = (w, h)
        return self._r

    def _mesh(self, path: Path, material, surface: tuple | None = None):
        """A pyrender mesh per (model or surface, material); cached."""
        from PIL import Image
        key = (path, material, surface)
        if key in self._meshes:
            return self._meshes[key]
        pr = self.pyrender
        if surface is None:
            m = load_mesh(path)
            V, F, uv, N, tex, colour = m.vertices, m.faces, m.uv, m.normals, m.texture, m.colour
        else:
            sx, sy, tile = surface
            V = np.array([[-sx / 2, -sy / 2, 0], [sx / 2, -sy / 2, 0], [sx / 2, sy / 2, 0], [-sx / 2, sy / 2, 0]],
                         np.float32)
            F = np.array([[0, 1, 2], [0, 2, 3]], np.uint32)
            uv = np.array([[0, 0], [sx / tile, 0], [sx / tile, sy / tile], [0, sy / tile]], np.float32)
            N = np.tile(np.array([0, 0, 1], np.float32), (4, 1))
            tex = load_texture(path) if path is not None else None
            colour = (0.6, 0.6, 0.6)
        if tex is not None:
            img = np.clip(tex.astype(np.float32) @ hue_matrix(material.hue_shift).T * material.value_scale, 0, 255)
            texture = pr.Texture(source=Image.fromarray(img.astype(np.uint8)), source_channels="RGB")
            base = [1.0, 1.0, 1.0, 1.0]
        else:
            texture = None
            base = list(np.clip(np.asarray(colour) @ hue_matrix(material.hue_shift).T * material.value_scale, 0, 1)) + [1.0]
        mat = pr.MetallicRoughnessMaterial(baseColorFactor=base, baseColorTexture=texture, metallicFactor=0.0,
                                           roughnessFactor=float(material.roughness), doubleSided=True)
        prim = pr.Primitive(positions=V, normals=N, texcoord_0=uv, indices=F, material=mat)
        mesh = pr.Mesh([prim])
        self._meshes[key] = mesh
        return mesh

    def render(self, scene: FrameScene, camera: CameraModel, *, T_world_cam: np.ndarray | None = None,
               passes: frozenset[Pass] = COLOUR, ir_curve: IRCurve = DEFAULT_IR_CURVE) -> RenderOutput:
        # ir_curve is accepted for the interface's sake: this backend has no IR pass (check_passes
        # refuses one; the sensor then assumes reflectivity 0.5, synth.sensors.azure_kinect)
        passes = check_passes(passes, self.passes, self.name)
        pr = self.pyrender
        W, H = camera.width, camera.height
        T_wc = scene.T_world_cam if T_world_cam is None else T_world_cam
        env_mean = np.ones(3)
        bg = np.zeros(3)
        if scene.environment.image is not None:
            ldr, env_mean = environment_ldr(scene.environment.image)
            bg = ldr.reshape(-1, 3).mean(0) / 255.0
        amb = env_mean * scene.environment.ambient
        s = pr.Scene(bg_color=[*bg, 1.0], ambient_light=amb)
        cam = pr.IntrinsicsCamera(camera.fx, camera.fy, camera.cx + 0.5, camera.cy + 0.5, self.znear, self.zfar)
        s.add(cam, pose=T_wc @ OPENCV_TO_OPENGL)
        for L in scene.lights:
            d = -np.asarray(L.direction, float)       # towards the light
            z = d / np.linalg.norm(d)
            x = np.cross([0.0, 0.0, 1.0], z)
            x = x / np.linalg.norm(x) if np.linalg.norm(x) > 1e-6 else np.array([1.0, 0.0, 0.0])
            pose = np.eye(4)
            pose[:3, :3] = np.stack([x, np.cross(z, x), z], 1)
            s.add(pr.DirectionalLight(color=np.asarray(L.colour), intensity=np.pi * L.intensity * scene.exposure),
                  pose=pose)
        seg = {}
        for srf in scene.surfaces:
            node = s.add(self._mesh(srf.texture, srf.material, (srf.size[0], srf.size[1], srf.tile_m)),
                         pose=srf.T_world_surface)
            seg[node] = 0
        for o in scene.objects:
            node = s.add(self._mesh(o.mesh_path, o.material), pose=o.T_world_obj @ np.diag([o.scale] * 3 + [1.0]))
            seg[node] = o.instance_id
        r = self._renderer(W, H)
        if Pass.RGB in passes:
            rgb, depth = r.render(s, flags=pr.RenderFlags.NONE)
            rgb = np.array(rgb[..., :3])
        else:                                     # no colour: no shading either
            rgb, depth = None, r.render(s, flags=pr.RenderFlags.DEPTH_ONLY)
        seg_map = {n: _id_colour(i) for n, i in seg.items()}
        ids_rgb, _ = r.render(s, flags=pr.RenderFlags.SEG, seg_node_map=seg_map)
        ids = (ids_rgb[..., 0].astype(np.uint16) | (ids_rgb[..., 1].astype(np.uint16) << 8))
        if rgb is not None and scene.environment.image is not None:   # the environment where nothing was drawn
            empty = depth == 0
            if empty.any():
                bg_img = environment_background(camera, T_wc, ldr, scene.environment.rotation,
                                                scene.environment.strength * scene.exposure)
                rgb[empty] = bg_img[empty]
        out = RenderOutput(rgb, depth.astype(np.float32), ids)
        if Pass.AMODAL in passes:
            for o in scene.objects:
                s1 = pr.Scene(bg_color=[0, 0, 0, 1])
                s1.add(cam, pose=T_wc @ OPENCV_TO_OPENGL)
                n1 = s1.add(self._mesh(o.mesh_path, o.material), pose=o.T_world_obj @ np.diag([o.scale] * 3 + [1.0]))
                m, _ = r.render(s1, flags=pr.RenderFlags.SEG, seg_node_map={n1: (255, 255, 255)})
                out.amodal[o.instance_id] = (m[..., 0] > 0).astype(np.uint8)
        return out

    def gl_context(self):
        return None          # pyrender's context is its own (PyOpenGL, not moderngl)

    def close(self) -> None:
        if self._r is not None:
            self._r.delete()
            self._r = None


def _id_colour(i: int) -> tuple[int, int, int]:
    return (i & 255, (i >> 8) & 255, 0)


def _single_sample(prr) -> None:
    """Make pyrender's 'multisample' framebuffer single-sampled (exact ids and depth)."""
    if getattr(prr, "_synth_single_sample", False):
        return
    orig = prr.glRenderbufferStorageMultisample

    def storage(target, samples, fmt, w, h):
        return orig(target, 0, fmt, w, h)

    prr.glRenderbufferStorageMultisample = storage
    prr._synth_single_sample = True
