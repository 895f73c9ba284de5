"""The compiled (numba) depth -> colour rasterisation is the OpenGL one, pixel for pixel."""

from __future__ import annotations

import numpy as np

from synth.pipeline import render_depth_view
from synth.sensors import _quad_raster as q
from test_sensor_geometry import renderer, tiny_transform  # noqa: F401 (renderer is a fixture)


def both_rasterisers(tr, depth):
    """The OpenGL draw and the compiled rasteriser on the very same projected vertices."""
    verts, valid = tr.vertices(depth)
    gl = tr._draw(verts, tr.triangles(valid))
    U, V, Z = (np.ascontiguousarray(verts[:, k].reshape(tr.h, tr.w)) for k in range(3))
    U, V = (np.round(np.nan_to_num(x) * q.SUBPIXEL).astype(np.int32) for x in (U, V))  # fixed point, as GL
    return gl, q.raster_blocks(U, V, Z, valid, tr.colour.height, tr.colour.width)


def test_compiled_matches_opengl_on_blocks_and_ties(renderer):
    tr, _ = tiny_transform(renderer.ctx)   # vertices exactly on pixel centres: every edge is a tie
    rng = np.random.default_rng(3)
    for k in range(8):
        d = np.ones((9, 9), np.float32) + (0 if k == 0 else rng.uniform(0, 2, (9, 9)).astype(np.float32))
        d[rng.random((9, 9)) < 0.12 * k] = 0              # invalid corners: patched and dropped blocks
        gl, nb = both_rasterisers(tr, d)
        assert ((gl > 0) == (nb > 0)).all()               # same coverage, OpenGL's tie rule included
        assert np.abs(gl - nb).max() < 1e-5               # same interpolated Z (metres)
    assert int((tr(np.ones((9, 9), np.float32)) > 0).sum()) == 32 * 32


def test_compiled_matches_opengl_on_a_rendered_edge(renderer):
    from synth.sensors import create_sensor
    from synth.calibrate.report import colour_camera, edge_target
    sensor = create_sensor("azure_kinect_nfov_unbinned")
    cam = colour_camera(640)
    scene, _, _, _ = edge_target(cam, sensor.T_colour_depth, 1.0, 3.0)
    view = render_depth_view(sensor, scene, renderer)
    depth = sensor.noisy_depth(view, np.random.default_rng(0)).depth_m
    tr = sensor.transform_for(cam, renderer.gl_context())
    gl, nb = both_rasterisers(tr, depth)
    assert (gl > 0).mean() > 0.3
    assert ((gl > 0) != (nb > 0)).mean() < 1e-4
    both = (gl > 0) & (nb > 0)
    assert np.mean(np.abs(gl - nb)[both] < 1e-4) > 0.9999
    # and the whole compiled path (projection included) against the OpenGL path
    tr.force_gl = True
    ref = tr(depth)
    tr.force_gl = False
    out = tr(depth)
    assert ((ref > 0) != (out > 0)).mean() < 1e-4
    assert np.mean(np.abs(ref - out)[(ref > 0) & (out > 0)] < 1e-3) > 0.999   # within 1 mm


def test_block_rasteriser_equals_two_triangles_on_ties_and_folds():
    """A full block drawn as one quad (shared edge tested once) gives the same bytes as its two
    triangles drawn one after the other - on vertices on pixel centres and half-pixel positions
    (ties on every kind of edge), folded and zero-area blocks included."""
    rng = np.random.default_rng(11)
    for k in range(40):
        h, w = 7, 9
        step = (128, 256, 37)[k % 3]                       # half-pixel, pixel-centre and odd fixed-point grids
        U = (rng.integers(0, 16 * 256 // step, (h, w)) * step).astype(np.int32)
        V = (rng.integers(0, 12 * 256 // step, (h, w)) * step).astype(np.int32)
        if k % 4 == 0:                                     # a regular grid, as the SDK's blocks mostly are
            U = (np.arange(w)[None, :] * 384 + rng.integers(-40, 40, (h, w))).astype(np.int32)
            V = (np.arange(h)[:, None] * 384 + rng.integers(-40, 40, (h, w))).astype(np.int32)
        Z = rng.uniform(0.5, 3.0, (h, w)).astype(np.float32)
        valid = rng.random((h, w)) > 0.1
        ref = q.raster_blocks(U, V, Z, valid, 16, 20, False)
        out = q.raster_blocks(U, V, Z, valid, 16, 20, True)
        assert (ref > 0).sum() > 0
        assert np.array_equal(ref, out)
