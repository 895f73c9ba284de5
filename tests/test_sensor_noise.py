"""Azure Kinect NFOV unbinned noise against the published envelope, through the real pipeline.

One `run_report` (planes at 0.5-4.5 m x reflectivity 0.15/0.5/0.95, incidence 30/60/75 deg,
two plate-before-wall edges; 50 noise repetitions each at the full 1280x720 colour camera) is
shared by the assertions below, plus the CLI, determinism, colour effects and iPhone LiDAR.
"""

from __future__ import annotations

import json
from types import SimpleNamespace

import numpy as np
import pytest

from conftest import synth
from synth.pipeline import render_depth_view
from synth.render import create_renderer
from synth.scene import Light
from synth.sensors import create_sensor
from synth.pipeline import sense
from synth.calibrate.report import clean_frame, colour_camera, edge_target, plane_target, run_report

IN_RANGE = (0.5, 0.7, 1.0, 1.5, 2.0, 3.0, 3.5)


@pytest.fixture(scope="module")
def renderer():
    r = create_renderer("raster")
    yield r
    r.close()


@pytest.fixture(scope="module")
def report(renderer, tmp_path_factory):
    out = tmp_path_factory.mktemp("report")
    rep = run_report("azure_kinect_nfov_unbinned", out, width=1280, reps=50, plots=True, renderer=renderer)
    rep["_dir"] = out
    return rep


def plane(rep, d, r, a=0):
    (p,) = [p for p in rep["planes"] if p["distance_m"] == d and p["reflectivity"] == r and p["incidence_deg"] == a]
    return p


def edge(rep, fg, bg):
    (e,) = [e for e in rep["edges"] if e["foreground_m"] == fg and e["background_m"] == bg]
    return e


def test_report_files_and_layout(report):
    d = report["_dir"]
    data = json.loads((d / "report.json").read_text())
    assert data["sensor"] == "azure_kinect_nfov_unbinned"
    assert len(data["planes"]) == 8 * 3 + 3 and len(data["edges"]) == 2
    for p in data["planes"]:
        assert set(p) >= {"distance_m", "reflectivity", "incidence_deg", "std_mm", "bias_mm", "valid_fraction"}
    for e in data["edges"]:
        assert set(e) >= {"foreground_m", "background_m", "band_invalid_fraction", "flying_fraction"}
    for png in ("noise_vs_distance.png", "invalid_vs_reflectivity_incidence.png", "edge_profiles.png",
                "example_depth.png"):
        assert (d / png).stat().st_size > 5000


@pytest.mark.parametrize("d", IN_RANGE)
@pytest.mark.parametrize("r", (0.15, 0.5, 0.95))
def test_published_envelope(report, d, r):
    p = plane(report, d, r)
    assert p["std_mm"] is not None and p["std_mm"] <= 17.0, p
    assert abs(p["bias_mm"]) < 11.0 + 0.001 * d * 1000, p
    if r >= 0.5:
        assert p["valid_fraction"] >= 0.99, p


def test_beyond_the_range_a_dark_target_fades_out(report):
    # soft validity threshold: a 15 % target is valid in range and fades out beyond it
    assert plane(report, 3.5, 0.15)["valid_fraction"] >= 0.95
    assert 0.05 < plane(report, 4.5, 0.15)["valid_fraction"] < 0.9


def test_noise_grows_with_distance_and_darkness(report):
    stds = [plane(report, d, 0.5)["std_mm"] for d in IN_RANGE]
    assert all(a < b for a, b in zip(stds, stds[1:])), stds
    assert 0.5 <= plane(report, 1.0, 0.5)["std_mm"] <= 3.0
    assert plane(report, 1.0, 0.15)["std_mm"] >= 1.5 * plane(report, 1.0, 0.95)["std_mm"]


def test_grazing_incidence_is_noisier(report):
    s = [plane(report, 1.0, 0.5, a)["std_mm"] for a in (0, 30, 60, 75)]
    assert all(a < b for a, b in zip(s, s[1:])), s


def test_edges(report):
    far, near = edge(report, 1.0, 3.0), edge(report, 1.0, 1.05)
    # the colour-aligned depth a user gets, and the depth camera's own image before the transform
    for image in (lambda e: e, lambda e: e["depth_camera_image"]):
        assert image(far)["band_invalid_fraction"] >= 0.5, far
        assert image(near)["band_invalid_fraction"] <= 0.05, near
        # big gaps: mixed pixels are dropped; a wall close behind: the edge is kept and each kept
        # pixel reads its dominant surface (the depth engine's filter), so no flying pixels either way
        assert image(far)["flying_fraction"] < 0.01, far
        assert image(near)["band_pixels"] >= 50 and image(far)["band_pixels"] >= 50
    # in the depth camera's image the kept edge pixels read a surface; in the colour-aligned depth the
    # SDK's triangles may interpolate across the kept 5 cm step (whether the 1-px colour band lands on
    # that ramp depends on the sub-pixel position of the edge), never beyond the two surfaces
    assert near["depth_camera_image"]["flying_fraction"] < 0.01, near
    prof = np.array(near["profile"]["mean_mm"], float)
    assert np.nanmin(prof) > 1000 - 10 and np.nanmax(prof) < 1050 * 1.01 + 10


def test_phase_mixed_edges_fly(renderer):
    """`mixed_depth: phase_mix` keeps the raw AMCW phasor mix of kept edge pixels: flying pixels."""
    kw = dict(width=1280, reps=8, plots=False, renderer=renderer, distances=(), reflectivities=(), incidences=(),
              edges=((1.0, 1.05),))
    mixed = run_report("azure_kinect_nfov_unbinned", None, params={"mixed_depth": "phase_mix"}, **kw)["edges"][0]
    dominant = run_report("azure_kinect_nfov_unbinned", None, **kw)["edges"][0]
    assert mixed["depth_camera_image"]["flying_fraction"] > 0.5, mixed
    assert dominant["depth_camera_image"]["flying_fraction"] < 0.02, dominant
    # the same edge pixels are dropped either way: mixing changes depth, not validity
    assert mixed["depth_camera_image"]["band_invalid_fraction"] == dominant["depth_camera_image"]["band_invalid_fraction"]


def test_grazing_far_dark_surface_loses_signal(renderer):
    """At 3 m, 75 deg and 15 % reflectivity the return falls below the validity threshold."""
    rep = run_report("azure_kinect_nfov_unbinned", None, width=640, reps=4, plots=False, renderer=renderer,
                     distances=(3.0,), reflectivities=(0.15,), incidences=(), edges=())
    head_on = rep["planes"][0]["valid_fraction"]
    s = create_sensor("azure_kinect_nfov_unbinned")
    cam = colour_camera(640)
    scene, _ = plane_target(cam, s.T_colour_depth, 3.0, 75, 0.15)
    view = render_depth_view(s, scene, renderer)
    tof = s.noisy_depth(view, np.random.default_rng(0))
    g = s.geometry
    centre = view.Z[g.camera.height // 2 - 20:g.camera.height // 2 + 20, g.camera.width // 2 - 20:g.camera.width // 2 + 20]
    valid = tof.depth_m[g.camera.height // 2 - 20:g.camera.height // 2 + 20, g.camera.width // 2 - 20:g.camera.width // 2 + 20] > 0
    assert (centre > 0).all()
    assert head_on > 0.9 and valid.mean() < 0.5       # soft threshold: fading, most of it lost


def test_multipath_in_a_concave_corner(renderer):
    """Two walls meeting at 90 deg, corner towards the camera's far side: the corner gets invalid /
    biased pixels, a single flat wall does not."""
    from synth.scene import Material, Surface
    from synth.calibrate.report import _scene
    s = create_sensor("azure_kinect_nfov_unbinned")
    cam = colour_camera(640)
    surfaces = []
    for sign in (-1, 1):
        a = np.radians(45) * sign
        n = np.array([-np.sin(a), 0.0, -np.cos(a)])       # both normals face the camera, converging
        z = n
        y = np.array([0.0, 1.0, 0.0])
        x = np.cross(y, z)
        T = np.eye(4)
        T[:3, :3] = np.stack([x, y, z], 1)
        T[:3, 3] = np.array([0, 0, 1.5]) + np.cross(y, n) * sign * -0.5
        surfaces.append(Surface(f"w{sign}", s.T_colour_depth @ T, (1.0, 2.0), None,
                                material=Material(specular=0.0, reflectivity_ir=0.6)))
    scene = _scene(cam, surfaces)
    view = render_depth_view(s, scene, renderer)
    tof = s.noisy_depth(view, np.random.default_rng(1))
    assert tof.reasons["multipath"] > 100
    flat, _ = plane_target(cam, s.T_colour_depth, 1.5, 0, 0.6)
    tof2 = s.noisy_depth(render_depth_view(s, flat, renderer), np.random.default_rng(1))
    assert tof2.reasons["multipath"] == 0


def test_deterministic_from_generators_and_switches(renderer):
    cam = colour_camera(640)
    s = create_sensor("azure_kinect_nfov_unbinned")
    scene, _, _, _ = edge_target(cam, s.T_colour_depth, 1.0, 3.0)
    clean = clean_frame(scene, renderer)
    run = lambda sensor, a, b: sense(sensor, scene, clean, renderer, np.random.default_rng(a), np.random.default_rng(b))
    o1, o2, o3 = run(s, 1, 2), run(s, 1, 2), run(s, 3, 4)
    assert np.array_equal(o1.depth_mm, o2.depth_mm) and np.array_equal(o1.rgb, o2.rgb)
    assert not np.array_equal(o1.depth_mm, o3.depth_mm) and not np.array_equal(o1.rgb, o3.rgb)
    json.dumps(o1.extra)                                    # goes into meta.json
    quiet = create_sensor("azure_kinect_nfov_unbinned", temporal_noise=False, edge_filter=False, multipath=False,
                          bias_mm=0.0, wiggle_mm=0.0, rgb_effects=False, amplitude_noise=0.0,
                          validity_spread=0.0)
    q1, q2 = run(quiet, 1, 2), run(quiet, 5, 6)
    assert np.array_equal(q1.depth_mm, q2.depth_mm) and np.array_equal(q1.rgb, clean.rgb)


def test_rgb_noise_follows_lighting(renderer):
    import dataclasses
    cam = colour_camera(320)
    s = create_sensor("azure_kinect_nfov_unbinned", exposure_jitter=0.0, wb_jitter=0.0)
    scene, _ = plane_target(cam, s.T_colour_depth, 1.0, 0, 0.5)
    clean = clean_frame(scene, renderer)
    grey = np.full_like(clean.rgb, 120)
    from synth.sensors.rgb import apply_rgb
    normal, e1 = apply_rgb(scene, grey, s.rgb, np.random.default_rng(0))
    dim_scene = dataclasses.replace(scene, lighting_preset="dark", lights=(Light((0, 0, 1), (1, 1, 1), 0.2),))
    dark, e2 = apply_rgb(dim_scene, grey, s.rgb, np.random.default_rng(0))
    assert e2["analogue_gain"] > e1["analogue_gain"]
    assert dark.astype(float).std() > 1.5 * normal.astype(float).std() > 0
    blur = create_sensor("azure_kinect_nfov_unbinned", motion_blur_px=9, motion_blur_angle_deg=0.0, read_noise_e=0.0,
                         full_well_e=1e9, exposure_jitter=0.0, wb_jitter=0.0)
    bars = np.zeros_like(clean.rgb)
    bars[:, ::8] = 255
    out, extra = apply_rgb(scene, bars, blur.rgb, np.random.default_rng(0))
    assert extra["motion_blur"]["length_px"] == 9
    assert out[:, 100:200].std(axis=1).mean() < 0.5 * bars[:, 100:200].std(axis=1).mean()   # smeared along rows
    assert np.allclose(out[:, 100:200].std(axis=0), out[:, 100:200].std(axis=0)[0], atol=2)  # not along columns


@pytest.mark.parametrize("gain, jitter", [(1.0, 0.05), (6.5, 0.2)])
def test_rgb_noise_kernel_equals_numpy_tables(gain, jitter):
    """The compiled colour pass (arithmetic, vectorised) gives the numpy path's bytes (tables of the
    same float32 arithmetic through cv2.LUT) on every 8-bit value of every channel, and its noise
    has the model's standard deviation: sigma_lin / (2 sqrt(lin)) in 8 bits."""
    import synth.sensors.rgb as rgbm
    from synth.sensors.rgb import apply_rgb, rgb_tables
    from synth.sensors.tof import _POOL_SCALE
    if rgbm._fused is None:
        pytest.skip("numba is not installed")
    s = create_sensor("azure_kinect_nfov_unbinned", exposure_jitter=jitter, wb_jitter=jitter)
    scene = SimpleNamespace(lights=(), environment=SimpleNamespace(ambient=1.25 / gain), lighting_preset="normal",
                            T_cam_next=None)          # what apply_rgb reads of a frame: its light
    img = np.ascontiguousarray(np.broadcast_to(np.arange(256, dtype=np.uint8)[:, None, None], (256, 601, 3)))
    img[:, :, 1] = img[::-1, :, 1]                   # every value in every channel, in another order in one
    fused, extra = apply_rgb(scene, img, s.rgb, np.random.default_rng(3))
    kernel = rgbm._fused
    rgbm._fused = None
    try:
        ref, extra2 = apply_rgb(scene, img, s.rgb, np.random.default_rng(3))
    finally:
        rgbm._fused = kernel
    assert extra == extra2 and abs(extra["analogue_gain"] - gain) < 1e-3
    assert np.array_equal(fused, ref)
    # the noise about each value's exposed level: its std is the tabulated sigma (601 samples a value)
    wb = np.array(extra["white_balance"])
    gains = np.sqrt(extra["exposure"] * wb).astype(np.float32)
    lut, sig = rgb_tables(gains, np.float32(s.rgb.full_well_e / extra["analogue_gain"]),
                          np.float32(s.rgb.read_noise_e ** 2))
    for c in range(3):
        for x in (40, 128, 200):
            y = lut[x, c]
            if 10 < y < 245:
                got = fused[img[:, 0, c] == x, :, c].astype(float)
                # (the gains from the rounded record: y may be one off where x gain is near a half)
                assert abs(got.mean() - x * gains[c]) < 0.6 and abs(got.std() / sig[y] - 1) < 0.2, (c, x, y, sig[y])
    assert _POOL_SCALE == 4096


def test_iphone_lidar_is_low_resolution_and_aligned(renderer):
    cam = colour_camera(640)
    s = create_sensor("iphone_lidar")
    T_cd = np.eye(4)
    scene, plane = plane_target(cam, T_cd, 1.2, 20, 0.5)
    clean = clean_frame(scene, renderer)
    out = sense(s, scene, clean, renderer, np.random.default_rng(0), np.random.default_rng(1))
    d = out.depth_mm
    assert d.shape == clean.depth.shape and d.dtype == np.uint16
    assert out.extra["depth_resolution"] == [256, 192]
    # blocky: runs of equal values along rows (640 / 256 = 2.5 px per depth sample)
    same = (d[:, 1:] == d[:, :-1]).mean()
    assert same > 0.5
    v = (d > 0) & (clean.depth > 0)
    err = d[v].astype(float) - clean.depth[v] * 1000
    assert abs(np.median(err)) < 3 and np.std(err) < 25


def test_cli_sensor_report(tmp_path):
    p = synth("sensor-report", "--sensor", "azure_kinect_wfov_binned", "--out", tmp_path / "r", "--width", "320",
              "--reps", "3", "--no-plots")
    data = json.loads((tmp_path / "r" / "report.json").read_text())
    assert data["sensor"] == "azure_kinect_wfov_binned" and len(data["planes"]) == 27
    bad = synth("sensor-report", "--sensor", "azure_kinect_nfov_unbinned", "--out", tmp_path / "x",
                "--params", '{"sigma_1m_mm": "x"}', check=False)
    assert bad.returncode == 2
    assert bad.stderr.strip().splitlines() == ["synth: error: sensor.params.sigma_1m_mm: input should be a valid number, got 'x'"]
    bad = synth("sensor-report", "--sensor", "nope", "--out", tmp_path / "x", check=False)
    assert bad.returncode == 2 and "unknown sensor" in bad.stderr
