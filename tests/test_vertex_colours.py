"""Issue 28 item 5, exact vertex colours: a model with per-vertex colours (a Linemod/BOP PLY's
``red green blue``) renders with them interpolated across each face, in all three backends -
within 2/255 of the same model with its colours baked into a texture, and without the speckle
the old one-texel-per-vertex strip texture made (the Linemod driller came out black and white).

The models (tests/vertex_colour_scene.py): an icosphere of radius 50 mm coloured linearly by
position, written as BOP-style binary PLYs in millimetres (scale 0.001). Each backend renders in
its own process (two OpenGL stacks do not mix in one), at 128x96."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from synth.assets.mesh import load_mesh, vertex_colours_to_texture
from vertex_colour_scene import RADIUS_MM, position_colours, write_models

HERE = Path(__file__).resolve().parent


def _interior(ids: np.ndarray) -> np.ndarray:
    """The object's pixels, the mask eroded by 2 px (no silhouette pixels)."""
    return cv2.erode((ids > 0).astype(np.uint8), np.ones((5, 5), np.uint8)) > 0


def _neighbour_steps(img: np.ndarray, inside: np.ndarray) -> np.ndarray:
    a = img.astype(int)
    dx = np.abs(np.diff(a, axis=1))[inside[:, 1:] & inside[:, :-1]]
    dy = np.abs(np.diff(a, axis=0))[inside[1:] & inside[:-1]]
    return np.concatenate([dx.ravel(), dy.ravel()])


def test_load_mesh_keeps_vertex_colours(tmp_path):
    """A PLY's vertex colours, binary (BOP) or ASCII, come per vertex, exact: no texture, and the
    baked texture holds each face's corner colours at its corners' texel centres."""
    import trimesh
    smooth, split, obj = write_models(tmp_path)
    ico = trimesh.creation.icosphere(subdivisions=3, radius=RADIUS_MM)
    want = position_colours(np.asarray(ico.vertices, np.float32))
    m = load_mesh(smooth, 0.001)
    assert m.texture is None and np.array_equal(m.vertex_colours, want)
    assert np.allclose(m.vertices, np.asarray(ico.vertices) * 0.001, atol=1e-7)
    ascii_ply = tmp_path / "tet.ply"
    ascii_ply.write_text("ply\nformat ascii 1.0\nelement vertex 4\nproperty float x\nproperty float y\n"
                         "property float z\nproperty uchar red\nproperty uchar green\nproperty uchar blue\n"
                         "element face 4\nproperty list uchar int vertex_indices\nend_header\n"
                         "0 0 0 255 0 0\n10 0 0 0 255 0\n0 10 0 0 0 255\n0 0 10 9 90 200\n"
                         "3 0 2 1\n3 0 1 3\n3 0 3 2\n3 1 2 3\n")
    t = load_mesh(ascii_ply, 0.001)
    assert t.texture is None
    assert t.vertex_colours.tolist() == [[255, 0, 0], [0, 255, 0], [0, 0, 255], [9, 90, 200]]
    baked = vertex_colours_to_texture(t, cell=16, margin=6)
    size = baked.texture.shape[0]
    px = np.floor(baked.uv[:, 0] * size).astype(int)
    py = np.floor((1.0 - baked.uv[:, 1]) * size).astype(int)
    assert np.array_equal(baked.texture[py, px], t.vertex_colours[t.faces.ravel()])
    assert baked.vertex_colours is None and len(baked.vertices) == 3 * len(t.faces)


def _render(backend: str, d: Path) -> dict:
    r = subprocess.run([sys.executable, str(HERE / "vertex_colour_scene.py"), backend, str(d)],
                       capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr[-3000:]
    return dict(np.load(d / f"{backend}.npz"))


BACKENDS = ["raster", "pyrender", pytest.param("blender", marks=pytest.mark.blender)]


@pytest.mark.parametrize("backend", BACKENDS)
def test_vertex_colours_render_as_their_texture(backend, tmp_path):
    """Measured (128x96, interior pixels; levels of 255): raster max 2 / mean 0.35, pyrender
    max 2 / mean 0.31, Blender (Cycles, 4 samples) max 1 / mean 0.07. Neighbouring-pixel steps on
    the smooth sphere: max 20 / 17 / 16, 99th percentile 11 / 9 / 10."""
    if backend == "blender":
        pytest.importorskip("bpy")
    out = _render(backend, tmp_path)
    assert np.array_equal(out["vc_ids"], out["tex_ids"])
    inside = _interior(out["vc_ids"])
    assert inside.sum() > 2000
    diff = np.abs(out["vc"].astype(int) - out["tex"].astype(int))[inside]
    print(f"{backend}: vertex colours vs texture: max {diff.max()}, mean {diff.mean():.3f}")
    assert diff.max() <= 2 and diff.mean() < 0.6
    # the colours are really there: the sphere spans the gradient (not one flat colour)
    rgb = out["vc"][inside].astype(int)
    assert (rgb.max(0) - rgb.min(0)).min() > 60
    # no speckle: on the smooth (shared-vertex) sphere a pixel's step to its neighbour stays within
    # the colour gradient's (2.55 levels/mm per channel; a pixel spans ~2 mm face-on, up to ~4x that
    # at the eroded silhouette) plus the shading's; the strip texture jumped ~100 levels
    steps = _neighbour_steps(out["smooth"], _interior(out["smooth_ids"]))
    print(f"{backend}: neighbour steps max {steps.max()}, p99 {np.percentile(steps, 99)}")
    assert steps.max() <= 24 and np.percentile(steps, 99) <= 12
    if backend == "raster":
        # the 850 nm pass of a depth view follows the colours too: OpenGL, and per ray (numba)
        for k in ("ir_gl", "ir_rays"):
            d = np.abs(out["vc_" + k] - out["tex_" + k])[inside]
            print(f"raster IR {k}: max {d.max():.4f}")
            assert d.max() < 0.01


def test_bop_export_keeps_vertex_colours(tmp_path):
    """``export bop`` writes a vertex-coloured model's own colours as red green blue (it used to
    write the strip texture's coordinates)."""
    import shutil

    from synth.dataset.bop import export_models
    smooth, _, _ = write_models(tmp_path)
    d = tmp_path / "layout" / "objects" / "sphere"
    d.mkdir(parents=True)
    m = load_mesh(smooth, 0.001)
    shutil.copy(smooth, d / "sphere.ply")
    export_models(tmp_path / "layout", tmp_path / "models", {1: "sphere"})
    back = load_mesh(tmp_path / "models" / "obj_000001.ply")
    assert back.texture is None and np.array_equal(back.vertex_colours, m.vertex_colours)
    assert b"red" in (tmp_path / "models" / "obj_000001.ply").read_bytes()[:600]
