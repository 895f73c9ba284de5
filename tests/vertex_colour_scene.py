"""The vertex-colour test's models and frame (tests/test_vertex_colours.py), importable by its
per-backend child processes (two OpenGL stacks do not mix in one process).

``python tests/vertex_colour_scene.py BACKEND DIR`` writes the models into DIR, renders the
vertex-coloured sphere and its texture-baked twin with BACKEND, and saves DIR/BACKEND.npz."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

RADIUS_MM = 50.0
SCALE = 0.001            # the models are in millimetres, as BOP's
SIZE = (128, 96)


def position_colours(V: np.ndarray) -> np.ndarray:
    """uint8 sRGB colours of the vertices, linear in their position (a smooth gradient)."""
    return np.clip(np.rint((V / RADIUS_MM * 0.5 + 0.5) * 255), 0, 255).astype(np.uint8)


def write_bop_ply(path: Path, V, N, C, F) -> None:
    """A binary PLY laid out as BOP's models: x y z nx ny nz (float) red green blue (uchar),
    faces as uchar-counted int lists."""
    head = ("ply\nformat binary_little_endian 1.0\n"
            f"element vertex {len(V)}\n"
            "property float x\nproperty float y\nproperty float z\n"
            "property float nx\nproperty float ny\nproperty float nz\n"
            "property uchar red\nproperty uchar green\nproperty uchar blue\n"
            f"element face {len(F)}\nproperty list uchar int vertex_indices\nend_header\n")
    vt = np.dtype([("p", "<f4", 3), ("n", "<f4", 3), ("c", "u1", 3)])
    v = np.empty(len(V), vt)
    v["p"], v["n"], v["c"] = V, N, C
    ft = np.dtype([("k", "u1"), ("i", "<i4", 3)])
    f = np.empty(len(F), ft)
    f["k"], f["i"] = 3, F
    path.write_bytes(head.encode() + v.tobytes() + f.tobytes())


def write_models(d: Path) -> tuple[Path, Path, Path]:
    """The vertex-coloured icosphere as BOP-style PLYs in millimetres - shared vertices (smooth
    normals, as BOP's models) and split per face (flat normals) - and the split one with its
    colours baked into a texture (OBJ + PNG; split, as a per-face texture needs, so both compared
    models have the same flat normals)."""
    import trimesh
    from PIL import Image

    from synth.assets.mesh import load_mesh, vertex_colours_to_texture
    ico = trimesh.creation.icosphere(subdivisions=3, radius=RADIUS_MM)
    V, F = np.asarray(ico.vertices, np.float32), np.asarray(ico.faces)
    smooth, split = d / "sphere_vc.ply", d / "sphere_vc_split.ply"
    write_bop_ply(smooth, V, np.asarray(ico.vertex_normals, np.float32), position_colours(V), F)
    fn = np.repeat(np.asarray(ico.face_normals, np.float32), 3, 0)
    write_bop_ply(split, V[F].reshape(-1, 3), fn, position_colours(V)[F].reshape(-1, 3),
                  np.arange(3 * len(F)).reshape(-1, 3))
    baked = vertex_colours_to_texture(load_mesh(split), cell=16, margin=6)
    mesh = trimesh.Trimesh(baked.vertices, baked.faces, process=False,
                           visual=trimesh.visual.TextureVisuals(uv=baked.uv, image=Image.fromarray(baked.texture)))
    obj = d / "sphere_tex" / "sphere_tex.obj"
    obj.parent.mkdir(exist_ok=True)
    mesh.export(obj)
    return smooth, split, obj


def frame(mesh_path: Path):
    from synth.camera import CameraModel
    from synth.geometry import axis_angle, make_transform
    from synth.scene import Environment, FrameScene, Light, Material, ObjectInstance
    w, h = SIZE
    cam = CameraModel(w, h, 150.0, 150.0, (w - 1) / 2, (h - 1) / 2)
    obj = ObjectInstance(1, 1, "sphere", mesh_path, make_transform(axis_angle([1, 1, 0], 0.6), [0.0, 0.0, 0.25]),
                         scale=SCALE, material=Material(roughness=0.6, specular=0.3))
    return FrameScene(0, 0, 0, cam, np.eye(4), (obj,), (),
                      (Light((0.3, 0.5, 1.0), (1.0, 1.0, 1.0), 2.0),), Environment(None, ambient=0.3))


def render(backend: str, d: Path) -> None:
    from synth.render.base import create_renderer
    from synth.scene import Pass
    from synth.spec.schema import Spec
    smooth, split, obj = write_models(d)
    spec = Spec.model_validate({"render": {"blender": {"samples": 4}}})
    r = create_renderer(backend, settings=spec.render, znear=spec.camera.znear, zfar=spec.camera.zfar)
    try:
        out = {}
        for key, path in (("vc", split), ("tex", obj), ("smooth", smooth)):
            f = frame(path)
            o = r.render(f, f.camera, passes=frozenset({Pass.RGB}))
            out[key], out[key + "_ids"] = o.rgb, o.ids
        if backend == "raster":     # the 850 nm pass of a depth view: OpenGL, and per ray (numba)
            for key, path in (("vc", split), ("tex", obj)):
                f = frame(path)
                out[key + "_ir_gl"] = r.render(f, f.camera, passes=frozenset({Pass.IR})).ir
                out[key + "_ir_rays"] = r.render(f, f.camera, passes=frozenset({Pass.IR}),
                                                 rays=_pinhole_rays(f.camera)).ir
    finally:
        r.close()
    np.savez(d / f"{backend}.npz", **out)


def _pinhole_rays(cam) -> np.ndarray:
    u, v = np.meshgrid(np.arange(cam.width), np.arange(cam.height))
    return np.stack([(u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy], -1)


if __name__ == "__main__":
    render(sys.argv[1], Path(sys.argv[2]))
