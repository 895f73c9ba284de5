"""The raster backend's per-ray depth-camera views (synth.render.raycast) against the OpenGL pinhole
render resampled onto the same rays, and against analytic geometry."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from synth.render.base import render_views
from synth.scene import Pass
from synth.sensors import create_sensor
from synth.sensors.azure_kinect import DEPTH_VIEW
from synth.calibrate.report import colour_camera, plane_target
from test_sensor_geometry import renderer  # noqa: F401 (a fixture)

PASSES = frozenset({Pass.NORMALS, Pass.IR})


def both_views(sensor, scene, renderer):
    """The depth camera's view through the OpenGL pinhole (resampled) and at its own rays."""
    v = sensor.views(scene)[DEPTH_VIEW]
    gl = renderer.render(scene, v.camera, T_world_cam=v.T_world_cam, passes=PASSES, ir_curve=v.ir_curve)
    rays = render_views(renderer, scene, {DEPTH_VIEW: v})[DEPTH_VIEW]
    assert gl.rays is None and rays.rays is v.rays          # the raster backend took the per-ray path
    return sensor.depth_view(gl), sensor.depth_view(rays)


def dttd_scenes(n, hue=0.0):
    from synth.pipeline import load_library
    from synth.sampling.frame import FrameSampler
    from synth.spec import load_spec
    spec = load_spec("scene_specs/dttd_synthetic.yaml")
    sampler = FrameSampler(spec, load_library(spec, "dttd"), "dttd")
    for k in range(n):
        sc = sampler.frame(k, k % 3)
        if hue:
            sc = dataclasses.replace(sc, objects=tuple(dataclasses.replace(o, material=dataclasses.replace(
                o.material, hue_shift=hue)) for o in sc.objects))
        yield sc


@pytest.mark.parametrize("hue", [0.0, 0.3])
def test_per_ray_view_equals_the_resampled_pinhole_render(renderer, hue):
    """Same pixels, Z to well below a millimetre off silhouettes, same normals, the same 850 nm
    reflectivity (the textured no-hue path filters the albedo in linear light, OpenGL in sRGB; the
    hue-shift path is the OpenGL programs' statements) on DTTD scenes with walls, floor, table,
    textured objects and surfaces crossing the camera plane."""
    sensor = create_sensor("azure_kinect_nfov_unbinned")
    for sc in dttd_scenes(3, hue):
        a, b = both_views(sensor, sc, renderer)
        va, vb = a.Z > 0, b.Z > 0
        assert va.mean() > 0.85
        assert (va != vb).mean() < 1e-3
        both = va & vb
        dz = np.abs(a.Z - b.Z)[both]
        assert np.mean(dz < 1e-4) > 0.97 and np.mean(dz < 1e-3) > 0.99     # off silhouettes: exact
        cos = np.sum(a.normals * b.normals, -1)[both]
        assert np.percentile(cos, 1) > 0.999
        dir_ = np.abs(a.ir - b.ir)[both]
        assert np.median(dir_) < 0.005 and np.mean(dir_ < 0.05) > 0.95      # texture detail: mip choice
        assert np.abs(a.ir[both].mean() - b.ir[both].mean()) < 0.01


def test_per_ray_view_is_exact_on_a_tilted_plane(renderer):
    """Every ray's Z is the ray-plane intersection (no resampling, no tangent-plane step): a plane
    1.2 m along the depth camera's axis turned 35 deg, to 10 micrometres at every pixel it covers."""
    sensor = create_sensor("azure_kinect_nfov_unbinned")
    scene, _ = plane_target(colour_camera(640), sensor.T_colour_depth, 1.2, 35.0, 0.5)
    _, b = both_views(sensor, scene, renderer)
    g = sensor.geometry
    a = np.radians(35.0)
    n = np.array([np.sin(a), 0.0, -np.cos(a)])     # the plane n . P = n . (0, 0, 1.2) in the depth frame
    Z = (n @ np.array([0.0, 0.0, 1.2])) / (g.rays.astype(np.float64) @ n)
    hit = b.Z > 0
    assert hit.sum() > 0.8 * g.mask.sum()
    assert np.abs(b.Z[hit] - Z[hit]).max() < 1e-5
    assert np.allclose(b.ir[hit], 0.5)
    assert np.abs(np.abs(b.normals[hit] @ n) - 1).max() < 1e-5


def test_texture_pyramid_is_the_squared_mean_box_filtered_and_appends_past_its_reservation():
    """A texture's albedo pyramid, built in row blocks into the packed buffer, equals the whole-image
    formula (mean of the squared sRGB channels, INTER_AREA halving, uint16); a buffer whose
    reservation is too small doubles and keeps what it held."""
    import cv2

    from synth.render.raycast import _SQUARES, RayCaster, _Growing
    rng = np.random.default_rng(3)
    imgs = [rng.integers(0, 256, (300, 200, 3), dtype=np.uint8), rng.integers(0, 256, (64, 64, 3), dtype=np.uint8)]
    rc = RayCaster(None, None)
    rc._alb = _Growing(np.uint16, reserve=1000)          # smaller than the first level: it has to grow
    for k, img in enumerate(imgs):
        assert rc._texture(("t", k), img) == k
        assert rc._texture(("t", k), img) == k           # once per key
    buf = rc._alb.view()
    for t, img in enumerate(imgs):
        lv = cv2.transform(_SQUARES[img], np.full((1, 3), 1 / 3, np.float32))
        for k in range(rc._nlev[t]):
            off, w, h = rc._levels[t, k]
            if k:
                lv = cv2.resize(lv, (int(w), int(h)), interpolation=cv2.INTER_AREA)
            want = np.rint(np.clip(lv, 0, 1) * 65535).astype(np.uint16)
            assert np.array_equal(buf[off:off + w * h].reshape(h, w), want), (t, k)
    assert rc._nlev[0] == 9 and rc._levels[0, 8, 1:].tolist() == [1, 1]     # 300x200 ... 1x1
    assert buf.size == sum(int(rc._levels[t, k, 1] * rc._levels[t, k, 2]) for t in range(2) for k in range(rc._nlev[t]))


def test_ray_pass_buffers_come_back_clean_and_an_interrupted_view_does_not_leak():
    """shade resets the ray pass's 1/Z and triangle rows once it has read them, so the next view
    starts clean without a fill: a caster that rendered other views (or was interrupted after its
    ray pass, leaving the buffers dirty) gives a fresh caster's bytes."""
    from synth.render import create_renderer
    sensor = create_sensor("azure_kinect_nfov_unbinned")
    scenes = list(dttd_scenes(3))
    r1, r2 = create_renderer("raster"), create_renderer("raster")
    try:
        def view(r, sc):
            v = sensor.views(sc)[DEPTH_VIEW]
            return render_views(r, sc, {DEPTH_VIEW: v})[DEPTH_VIEW]
        for sc in scenes[:2]:
            view(r1, sc)
        caster = r1._rays
        wbuf, tri = caster._buf
        assert caster._buf_clean and not wbuf.any() and (tri == -1).all()
        wbuf[::7] = 1e9                                  # as after an exception between the passes
        tri[::5] = 3
        caster._buf_clean = False
        a, b = view(r1, scenes[2]), view(r2, scenes[2])
        for x, y in ((a.depth, b.depth), (a.normals, b.normals), (a.ir, b.ir), (a.ids, b.ids)):
            assert np.array_equal(x, y)
        assert (a.depth > 0).mean() > 0.85
    finally:
        r1.close()
        r2.close()


def test_mip_level_from_exponent_bits_equals_the_threshold_comparisons():
    """shade's mip level from rho2's exponent bits counts the same thresholds 2 x 4^(k-1) that
    rho2 exceeds as the comparisons do: at every power of two, its neighbours, random values over
    140 decades, 0, -0, negatives, infinities and NaN, for several top levels."""
    import math
    from numba import njit
    from synth.render.raycast import MAX_LEVELS, _mip_level

    @njit
    def both(vals, tops, out):
        bits = vals.view(np.int64)
        for i in range(vals.size):
            for t in range(tops.size):
                lev, th2 = 0, 2.0
                for _ in range(MAX_LEVELS - 1):
                    lev += 1 if vals[i] > th2 else 0
                    th2 *= 4.0
                out[i, t, 0] = min(lev, tops[t])
                out[i, t, 1] = _mip_level(bits[i], tops[t])

    rng = np.random.default_rng(0)
    vals = [np.exp(rng.uniform(-160, 160, 20000))]
    for k in range(-1074, 1024):
        x = math.ldexp(1.0, k)
        vals.append([x, np.nextafter(x, 0), np.nextafter(x, np.inf), -x])
    vals.append([0.0, -0.0, np.inf, -np.inf, np.nan])
    vals = np.concatenate([np.asarray(v, np.float64).ravel() for v in vals])
    out = np.empty((vals.size, 5, 2), np.int64)
    both(vals, np.array([0, 3, 10, 15, 20]), out)
    assert np.array_equal(out[..., 0], out[..., 1])
    assert set(np.unique(out[..., 0])) == set(range(16))
