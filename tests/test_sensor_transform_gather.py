"""The hybrid (gather) depth -> colour transform gives the forward (SDK) transform's result on
rendered scenes: DTTD frames through the pipeline's own steps and the report's edge targets."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from synth.pipeline import render_depth_view
from synth.render.base import render_views
from synth.sampling.rng import frame_rng
from synth.scene import Pass
from synth.sensors import create_sensor
from synth.calibrate.report import clean_frame, colour_camera, edge_target
from test_sensor_geometry import renderer  # noqa: F401 (a fixture)

ROOT = Path(__file__).resolve().parents[1]


def compare(tr, depth, clean):
    """(valid-mask agreement, share of both-valid pixels within 0.5 mm, share of all pixels whose
    validity differs further than 2 px from a clean-depth silhouette or a hole of the forward result)."""
    fwd = tr(depth)                       # no clean depth: every block rasterised (the reference)
    tr.force_forward = True
    assert np.array_equal(tr(depth, clean), fwd)
    tr.force_forward = False
    gat = tr(depth, clean)
    assert tr.last["rasterised_blocks"] > 0
    from synth.sensors.base import depth_to_mm      # the millimetres the gather writes row by row
    mm = tr(depth, clean, mm=True)
    assert mm.dtype == np.uint16 and np.array_equal(mm, depth_to_mm(gat))
    assert tr._zb_clean and not tr._zb.any()         # its scratch z-buffer comes back zeroed
    tr._zb[::3] = 7.0                                # as after an interrupted call
    tr._zb_clean = False
    assert np.array_equal(tr(depth, clean, mm=True), mm)
    assert np.array_equal(tr(depth, mm=True), depth_to_mm(fwd))
    vf, vg = fwd > 0, gat > 0
    both = vf & vg
    assert both.mean() > 0.2
    err = np.abs(fwd - gat)[both]
    edge = np.zeros(clean.shape, bool)    # clean silhouettes: steps > 3 % or nothing beside something
    for ax in (0, 1):
        a, b = clean, np.roll(clean, 1, axis=ax)
        step = np.abs(a - b) > 0.03 * np.maximum(a, b)
        edge |= step | np.roll(step, -1, axis=ax)
    edge |= ~vf
    near = cv2.distanceTransform((~edge).astype(np.uint8), cv2.DIST_L2, 3) <= 2.0
    diff = vf != vg
    return float((~diff).mean()), float((err < 5e-4).mean()), float((diff & ~near).mean())


def test_gather_equals_forward_on_dttd_frames():
    """Frames of scene_specs/dttd_synthetic.yaml (objects, table, walls; normal/dim/dark light):
    the colour render's depth and the depth camera's ToF image exactly as the pipeline makes them."""
    from synth.pipeline import FrameProducer
    from synth.spec.load import load_spec
    spec = load_spec(ROOT / "scene_specs" / "dttd_synthetic.yaml")
    fp = FrameProducer(spec, "dttd")
    try:
        sensor = fp.sensor
        assert sensor.uses_clean_depth
        tr = sensor.transform_for(fp.sampler.camera, fp.gl_context)
        for s, f in ((0, 0), (3, 7), (5, 0)):
            scene = fp.sampler.frame(s, f)
            out = fp.renderer.render(scene, fp.distorter.source, passes=frozenset({Pass.RGB}))
            clean = fp.distorter.nearest(out.depth)
            view = sensor.depth_view(render_views(fp.renderer, scene, sensor.views(scene))["depth_camera"])
            depth = sensor.noisy_depth(view, frame_rng(spec.dataset.seed, s, f, "sensor")).depth_m
            mask, value, local = compare(tr, depth, clean)
            assert mask >= 0.999, (s, f, mask)        # measured 0.9997-0.99996 on 12 frames
            assert value >= 0.999, (s, f, value)      # measured 0.99943-0.99993
            assert local < 1e-4, (s, f, local)        # the differences sit at silhouettes and holes
    finally:
        fp.close()


@pytest.mark.parametrize("fg, bg", [(1.0, 3.0), (1.0, 1.05), (0.5, 1.5)])
def test_gather_equals_forward_on_edge_targets(renderer, fg, bg):  # noqa: F811
    """The report's plate-before-wall targets: a large step (bridges and the occlusion shadow), a
    5 cm step (kept, stretched triangles) and a near plate (wide parallax)."""
    sensor = create_sensor("azure_kinect_nfov_unbinned")
    cam = colour_camera(1280)
    scene, _, _, _ = edge_target(cam, sensor.T_colour_depth, fg, bg)
    clean = clean_frame(scene, renderer).depth
    view = render_depth_view(sensor, scene, renderer)
    tr = sensor.transform_for(cam, renderer.gl_context())
    for seed in range(2):
        depth = sensor.noisy_depth(view, np.random.default_rng(seed)).depth_m
        mask, value, local = compare(tr, depth, clean)
        assert mask >= 0.999 and value >= 0.999 and local < 1e-4, (fg, bg, seed, mask, value, local)


def test_pipeline_step_passes_the_clean_depth(renderer):  # noqa: F811
    """AzureKinect.process hands CleanFrame.depth to the transform (gather path); the delivered
    millimetres match the forward transform's on the plate and the wall."""
    from synth.sensors.base import depth_to_mm
    sensor = create_sensor("azure_kinect_nfov_unbinned")
    cam = colour_camera(640)
    scene, _, _, _ = edge_target(cam, sensor.T_colour_depth, 1.0, 3.0)
    clean = clean_frame(scene, renderer)
    view = render_depth_view(sensor, scene, renderer)
    out = sensor.process(scene, clean, view, np.random.default_rng(4), np.random.default_rng(5), rgb=False)
    tr = sensor.transform_for(cam)
    assert tr.last["rasterised_blocks"] > 0                     # the gather path ran
    ref = depth_to_mm(sensor.to_colour(sensor.noisy_depth(view, np.random.default_rng(4)).depth_m, cam))
    a, b = out.depth_mm.astype(int), ref.astype(int)
    assert ((a > 0) == (b > 0)).mean() >= 0.999
    both = (a > 0) & (b > 0)
    assert (np.abs(a - b)[both] <= 1).mean() >= 0.999


def test_compiled_depth_lens_is_the_camera_model():
    """The gather's depth position (compiled rational lens) against CameraModel's numpy model."""
    from synth.sensors import _gather
    sensor = create_sensor("azure_kinect_nfov_unbinned")
    cam = colour_camera(320)
    tr = sensor.transform_for(cam)
    tr._gather_setup()
    (q0, q1, q2, *_), c, _ = tr._g
    rng = np.random.default_rng(0)
    dc = sensor.depth_camera
    s = sensor.R.T @ sensor.t
    n = 0
    for _ in range(300):
        v, u, zc = rng.integers(0, cam.height), rng.integers(0, cam.width), rng.uniform(0.3, 4.0)
        pu, pv, zd = _gather._depth_xy(np.float32(zc), q0[v, u], q1[v, u], q2[v, u], c)
        P = zc * np.array([q0[v, u], q1[v, u], q2[v, u]], float) - s
        xd, yd = dc.distort_normalized(P[0] / P[2], P[1] / P[2])
        if not (0 <= dc.fx * xd + dc.cx < dc.width and 0 <= dc.fy * yd + dc.cy < dc.height):
            continue
        n += 1
        assert abs(pu - (dc.fx * xd + dc.cx)) < 2e-3 and abs(pv - (dc.fy * yd + dc.cy)) < 2e-3
        assert abs(zd - P[2]) < 1e-5
    assert n > 100
