"""Colour motion blur along the camera's path (orbit frames): blur length from the camera's
rotation and translation with per-pixel parallax, measured on rendered-free synthetic edges, and
the sampler's frame-to-frame camera motion for orbits."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from conftest import synth, write_spec
from synth.errors import SynthError
from synth.sensors import create_sensor
from synth.calibrate.report import colour_camera, plane_target
from synth.sensors.rgb import apply_rgb, camera_motion_flow


def _still(**kw):
    """Colour effects with everything but the blur switched off."""
    return create_sensor("azure_kinect_nfov_unbinned", read_noise_e=0.0, full_well_e=1e12, exposure_jitter=0.0,
                         wb_jitter=0.0, **kw)


def _yaw(theta):
    T = np.eye(4)
    T[:3, :3] = [[np.cos(theta), 0, np.sin(theta)], [0, 1, 0], [-np.sin(theta), 0, np.cos(theta)]]
    return T


def _ramp_width(profile):
    """10-90 % rise width (px, linear interpolation) of a monotone step profile."""
    p = (profile - profile.min()) / (profile.max() - profile.min())
    x = np.arange(len(p), dtype=float)
    return float(np.interp(0.9, p, x) - np.interp(0.1, p, x))


def test_blur_length_follows_camera_rotation():
    cam = colour_camera(640)
    s = _still(motion_blur_shutter=0.5)
    scene, _ = plane_target(cam, s.T_colour_depth, 1.0, 0, 0.5)
    theta = 0.05                                          # yaw over one frame interval
    scene = dataclasses.replace(scene, T_cam_next=_yaw(theta))
    H, W = cam.height, cam.width
    img = np.full((H, W, 3), 40, np.uint8)
    img[:, W // 2:] = 200                                # a vertical edge through the centre
    img[H // 2 + 20:, :W // 4] = 200                     # and a horizontal one on the left
    depth = np.ones((H, W), np.float32)
    out, extra = apply_rgb(scene, img, s.rgb, np.random.default_rng(0), depth)
    L = 2 * cam.fx * np.tan(theta * 0.5 / 2)             # path length at the centre: 2 fx tan(shutter/2 x theta)
    row = out[H // 2, W // 2 - 20:W // 2 + 20, 1].astype(float)
    assert abs(_ramp_width(row) - 0.8 * L) < 0.6, (_ramp_width(row), L)
    mb = extra["motion_blur"]                               # off-axis pixels move further (1 + x^2, distortion)
    assert L < mb["median_px"] < mb["max_px"] < 2.5 * L and mb["samples"] >= mb["max_px"], mb
    col = out[H // 2:H // 2 + 40, W // 8, 1].astype(float)  # the horizontal edge: yaw moves it sideways only
    assert _ramp_width(col) < 1.0
    untouched = apply_rgb(scene, img, _still().rgb, np.random.default_rng(0), depth)[0]
    assert np.array_equal(untouched, img)                   # shutter 0: no blur


def test_translation_blur_has_parallax():
    cam = colour_camera(640)
    T = np.eye(4)
    T[0, 3] = 0.02                                          # 2 cm sideways per frame interval
    depth = np.full((cam.height, cam.width), 0.5, np.float32)
    depth[:, cam.width // 2:] = 2.0
    F = camera_motion_flow(cam, depth, T, 1.0)
    v = cam.height // 2
    near, far = F[v, cam.width // 2 - 5, 0], F[v, cam.width // 2 + 5, 0]
    assert near == pytest.approx(-cam.fx * 0.02 / 0.5, rel=0.01)   # fx b / Z, against the motion
    assert far == pytest.approx(-cam.fx * 0.02 / 2.0, rel=0.01)
    assert np.abs(F[v, cam.width // 2 - 5:cam.width // 2 + 5, 1]).max() < 1e-3


def test_sampler_gives_orbit_frames_their_camera_motion(tmp_path):
    from synth.assets import AssetLibrary
    from synth.sampling.frame import FrameSampler
    from synth.spec.load import load_spec
    lib = AssetLibrary.load()
    spec = load_spec(write_spec(tmp_path / "o.yaml", {
        "camera": {"resolution": [160, 90]}, "dataset": {"scenes": 1, "frames_per_scene": 7},
        "camera_motion": {"mode": "orbit", "sweep_deg": 90}, "placement": {"mode": "tabletop"},
        "objects": [{"assets": "all", "count": [1, 2]}]}))
    fs = FrameSampler(spec, lib, "o.yaml")
    a, b = fs.frame(0, 2), fs.frame(0, 3)
    step = np.linalg.inv(a.T_world_cam) @ b.T_world_cam
    assert np.allclose(a.T_cam_next, step, atol=1e-9)
    angle = np.degrees(np.arccos((np.trace(a.T_cam_next[:3, :3]) - 1) / 2))
    assert angle == pytest.approx(90 / 6, abs=1e-6)         # one orbit step: sweep / (frames - 1)
    views = load_spec(write_spec(tmp_path / "v.yaml", {"camera": {"resolution": [160, 90]},
                                                       "objects": [{"assets": "all", "count": 1}]}))
    assert FrameSampler(views, lib, "v.yaml").frame(0, 0).T_cam_next is None


def test_orbit_blur_end_to_end_and_errors(tmp_path):
    base = {"camera": {"resolution": [320, 180]}, "dataset": {"scenes": 1, "frames_per_scene": 4, "test_fraction": 0},
            "camera_motion": {"mode": "orbit", "sweep_deg": 60, "distance": [0.9, 0.9]},
            "placement": {"mode": "tabletop"}, "objects": [{"assets": "all", "count": [2, 2]}]}
    outs = {}
    for shutter in (0.0, 0.3):
        spec = write_spec(tmp_path / f"s{shutter}.yaml", base | {"sensor": {
            "name": "azure_kinect_nfov_unbinned", "params": {"motion_blur_shutter": shutter, "read_noise_e": 0.0,
                                                             "full_well_e": 1e12, "exposure_jitter": 0.0,
                                                             "wb_jitter": 0.0}}})
        synth("generate", spec, "--out", tmp_path / f"o{shutter}", "--workers", "1", "--quiet", "--frames", "1")
        outs[shutter] = tmp_path / f"o{shutter}"
    from synth.dataset import DTTDReader
    r0, r1 = DTTDReader(outs[0.0]), DTTDReader(outs[0.3])
    sc = next(iter(r0.scenes()))
    img0, img1 = r0.read(sc, 0)["color"].astype(float), r1.read(sc, 0)["color"].astype(float)
    meta = json.loads(next((outs[0.3] / "data" / sc / "data").glob("*_meta.json")).read_text())
    mb = meta["sensor"]["rgb"]["motion_blur"]
    # 60 deg over 3 intervals, shutter 0.3: the camera turns 6 deg during the exposure
    assert mb["shutter"] == 0.3 and mb["max_px"] > 5
    grad = lambda im: np.abs(np.diff(im, axis=1)).mean()
    assert grad(img1) < 0.8 * grad(img0)                    # visibly smeared
    with pytest.raises(SynthError, match=r"^sensor\.params\.motion_blur_shutter: input should be less than or equal to 1, got 1\.5"):
        create_sensor("azure_kinect_nfov_unbinned", motion_blur_shutter=1.5)
