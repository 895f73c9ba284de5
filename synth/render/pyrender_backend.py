"""pyrender backend: pyrender's PBR shading (offscreen, Mesa EGL/OSMesa on the CPU, EGL on a GPU).

Kept as the reference raster renderer: the same scene, the same camera model and the same
ground-truth conventions as the fast :mod:`synth.render.raster` path, with pyrender's
metallic-roughness shading for colour. Exact ids need one change to pyrender: its EGL path
always renders into a 4x multisampled framebuffer, whose resolve blends segmentation colours
and depths along edges; this backend makes that framebuffer single-sampled, so every pixel's
id and depth come from exactly one surface. Per-vertex colours go in as COLOR_0, with one
change to pyrender's fragment shader (:func:`_vertex_colour_shaders`): the interpolated colour,
sRGB-encoded, is decoded like a texel and multiplies the base colour (stock pyrender multiplies
the lit colour, highlight included, by it), so a vertex colour c renders as a texel c.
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
            self._r._renderer._program_cache = self.pyrender.shader_program.ShaderProgramCache(
                shader_dir=_vertex_colour_shaders())
            self._size = (w, h)
        return self._r

    def _mesh(self, path: Path, material, surface: tuple | None = None):
        """A pyrender mesh per (model or surface, material); cached."""
        from PIL import Image
        key = (path, material, surface)
        if key in self._meshes:
            return self._meshes[key]
        pr = self.pyrender
        vcol = None
        if surface is None:
            m = load_mesh(path)
            V, F, uv, N, tex, colour = m.vertices, m.faces, m.uv, m.normals, m.texture, m.colour
            if tex is None and m.vertex_colours is not None:
                # sRGB-encoded, hue and value as a texture's texels get them; the patched shader
                # (_vertex_colour_shaders) decodes the interpolated value as it decodes a texel
                vcol = np.clip(m.vertex_colours.astype(np.float32) @ hue_matrix(material.hue_shift).T
                               * material.value_scale, 0, 255) / 255.0
                vcol = np.hstack([vcol, np.ones((len(vcol), 1))]).astype(np.float32)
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
        elif vcol is not None:
            texture, base = None, [1.0, 1.0, 1.0, 1.0]
        else:
            texture = None
            base = list(np.clip(np.asarray(colour) @ hue_matrix(material.hue_shift).T * material.value_scale, 0, 1)) + [1.0]
        mat = pr.MetallicRoughnessMaterial(baseColorFactor=base, baseColorTexture=texture, metallicFactor=0.0,
                                           roughnessFactor=float(material.roughness), doubleSided=True)
        prim = pr.Primitive(positions=V, normals=N, texcoord_0=uv, color_0=vcol, indices=F, material=mat)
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


_SHADER_DIR = None


def _vertex_colour_shaders() -> str:
    """pyrender's shaders with COLOR_0 made the base colour's: stock pyrender multiplies the whole
    lit colour (specular highlight included) by the linear vertex colour; here the interpolated
    vertex colour, sRGB-encoded, is decoded with the texture's srgb_to_linear and multiplies the
    base colour, so a vertex colour c shades exactly as a texel c. A copy in a temporary
    directory, made once per process (pyrender reads its shaders from files); the other shaders
    are pyrender's own, unchanged."""
    global _SHADER_DIR
    if _SHADER_DIR is None:
        import shutil
        import tempfile
        import pyrender
        src = Path(pyrender.__file__).parent / "shaders"
        dst = Path(tempfile.mkdtemp(prefix="synth_pyrender_shaders_"))
        for f in src.iterdir():
            shutil.copy(f, dst / f.name)
        frag = (src / "mesh.frag").read_text()
        tex = ("    base_color = base_color * srgb_to_linear(texture(material.base_color_texture, uv_0));\n"
               "#endif\n")
        lit = "#ifdef COLOR_0_LOC\n    color *= color_multiplier;\n#endif\n"
        if frag.count(tex) != 1 or frag.count(lit) != 1:
            raise RuntimeError("pyrender's mesh.frag is not the one synth patches for vertex colours")
        frag = frag.replace(tex, tex + "#ifdef COLOR_0_LOC\n    base_color = base_color * "
                            "srgb_to_linear(color_multiplier);\n#endif\n").replace(lit, "")
        (dst / "mesh.frag").write_text(frag)
        _SHADER_DIR = str(dst)
    return _SHADER_DIR


def _single_sample(prr) -> None:
    """Make pyrender's 'multisample' framebuffer single-sampled (exact ids and depth)."""
    if getattr(prr, "_synth_single_sample", False):
        return
    orig = prr.glRenderbufferStorageMultisample

    def storage(target, samples, fmt, w, h):
        return orig(target, 0, fmt, w, h)

    prr.glRenderbufferStorageMultisample = storage
    prr._synth_single_sample = True
