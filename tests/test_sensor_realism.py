"""Azure Kinect NFOV unbinned: the behaviours a real device shows, each on a rendered scene.

Scenes are plain planes / plates / corners rendered with the raster backend through the
sensor's own depth-camera view (``synth.pipeline.render_depth_view``), then the time-of-flight model
(``noisy_depth``) in the depth camera's image: near range and saturation, the illuminator
shadow, correlated noise, the soft validity threshold, edge invalidation against distance,
850 nm reflectivity of dark prints, the illumination mask, wiggling and multipath.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from synth.pipeline import render_depth_view
from synth.render import create_renderer
from synth.scene import DEFAULT_IR_CURVE, Material, Surface
from synth.sensors import create_sensor
from synth.calibrate.report import _scene, colour_camera, edge_target, plane_target

NAME = "azure_kinect_nfov_unbinned"
# the previous build's defaults, where a behaviour is compared with them
OLD = dict(sigma_1m_mm=1.5, noise_exponent=1.0, noise_correlation_px=0.0, saturation=1500.0,
           validity_threshold=1.0, validity_spread=0.0, min_range_m=0.5, wiggle_mm=1.5, edge_distance_exponent=1.0,
           edge_gap_m=0.15, emitter_baseline_m=0.0, multipath_scale_ratio=1)


@pytest.fixture(scope="module")
def renderer():
    r = create_renderer("raster")
    yield r
    r.close()


CAM = colour_camera(320)


def tof(sensor, scene, renderer, seed=0, view=None):
    view = view or render_depth_view(sensor, scene, renderer)
    return view, sensor.noisy_depth(view, np.random.default_rng(seed))


def centre(a, half=20, sensor=None):
    H, W = a.shape[:2]
    cy, cx = (H // 2, W // 2) if sensor is None else (int(sensor.depth_camera.cy), int(sensor.depth_camera.cx))
    return a[cy - half:cy + half, cx - half:cx + half]


def plane(sensor, d, r, a=0):
    return plane_target(CAM, sensor.T_colour_depth, d, a, r)[0]


# 1 + 3 -----------------------------------------------------------------------------------------
def test_near_range_is_limited_by_saturation_not_a_fixed_cut(renderer):
    s = create_sensor(NAME)
    valid = {}
    for d, r in ((0.3, 0.3), (0.22, 0.2), (0.3, 0.95), (0.35, 0.5), (0.32, 0.9)):
        v, t = tof(s, plane(s, d, r), renderer)
        valid[d, r] = float((centre(t.depth_m, sensor=s) > 0).mean())
        assert t.reasons["range"] == 0
    # a mid-bright surface keeps its depth well below the published 0.5 m (down to ~0.2 m) ...
    assert valid[0.3, 0.3] > 0.95 and valid[0.22, 0.2] > 0.95 and valid[0.35, 0.5] > 0.95, valid
    # ... white glaze / paper at ~0.3 m saturates and reads 0
    assert valid[0.3, 0.95] < 0.05 and valid[0.32, 0.9] < 0.05, valid
    v, t = tof(s, plane(s, 0.3, 0.95), renderer)
    assert t.reasons["saturated"] > 0.3 * np.count_nonzero(v.Z)
    # the previous model cut everything below 0.5 m
    old = create_sensor(NAME, **OLD)
    assert (centre(tof(old, plane(old, 0.3, 0.3), renderer)[1].depth_m, sensor=old) > 0).mean() == 0


def test_saturation_to_dropout_ratio_is_in_the_hundreds():
    s = create_sensor(NAME)
    ratio = s.params.saturation / s.params.validity_threshold
    assert 100 <= ratio < 1000
    # the distance below which a 100 % head-on target saturates (on axis): beyond 0.26 m now
    d_sat = np.sqrt(s.tof.gain * 1.0 / s.params.saturation)
    assert 0.3 < d_sat < 0.5
    assert np.sqrt(s.tof.gain / OLD["saturation"]) < 0.26


# 2 ---------------------------------------------------------------------------------------------
def _bands(s, renderer, fg, bg, rows=60):
    """Invalid-pixel run widths just outside the plate's left and right edges (depth image, px)."""
    scene, _, _, _ = edge_target(CAM, s.T_colour_depth, fg, bg, reflectivity=0.5, width=0.2)
    view = render_depth_view(s, scene, renderer)
    cy = int(s.depth_camera.cy)
    widths = {"left": [], "right": [], "px_per_tan": []}
    for seed in range(3):
        out = s.noisy_depth(view, np.random.default_rng(seed)).depth_m
        for r in range(cy - rows // 2, cy + rows // 2):
            plate = np.flatnonzero(np.abs(view.Z[r] - fg) < 0.01)
            lo, hi = plate.min(), plate.max()
            row = out[r]
            x = s.geometry.rays[r, :, 0]
            widths["px_per_tan"].append(1.0 / (x[lo] - x[lo - 1]))    # local scale (lens distortion)
            # left edge: invalid run on the background side (u < lo) plus the plate's own band
            u, n = lo - 1, 0
            while row[u] == 0:
                n, u = n + 1, u - 1
            widths["left"].append(n)
            u, n = hi + 1, 0
            while row[u] == 0:
                n, u = n + 1, u + 1
            widths["right"].append(n)
    return {k: float(np.mean(v)) for k, v in widths.items()}


def test_illuminator_shadow_follows_the_parallax(renderer):
    for b in (0.01, 0.03):
        s = create_sensor(NAME, emitter_baseline_m=b)
        for fg, bg in ((0.8, 2.0), (1.0, 3.0)):
            w = _bands(s, renderer, fg, bg)
            f = w["px_per_tan"]                  # ~ fx near the centre, less towards the border (distortion)
            parallax = f * b * (1 / fg - 1 / bg)
            # emitter at +x: the shadow lies on the side of the edge away from it (left of the plate)
            assert w["left"] == pytest.approx(parallax, abs=1.6), (b, fg, bg, w, parallax)
            assert w["right"] <= 1.5, w
            if b == 0.03:
                assert w["left"] > 3 * max(w["right"], 1.0), w
    # the emitter on the other side mirrors the shadow
    w = _bands(create_sensor(NAME, emitter_baseline_m=-0.03), renderer, 1.0, 3.0)
    assert w["right"] == pytest.approx(w["px_per_tan"] * 0.03 * (1 - 1 / 3), abs=1.6) and w["left"] <= 1.5, w
    # no baseline: symmetric narrow bands (the previous model)
    w = _bands(create_sensor(NAME, emitter_baseline_m=0.0), renderer, 1.0, 3.0)
    assert abs(w["left"] - w["right"]) <= 0.5 and w["left"] <= 1.5, w


def test_emitter_side_from_the_device_geometry(renderer):
    """Unset, the emitter sits on the far side of the depth camera from the colour camera (both
    shared calibrations: colour at +32 mm x, emitter at -x), so the default model's shadow band of
    a near plate before a wall lies on the plate's +u side, as in real NFOV frames; a calibration
    with the colour camera on the other side moves it; a set baseline is used as given."""
    DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "azure_kinect"
    DATA = DATA if DATA.is_dir() else Path("/work/shared/data/azure_kinect")
    for dev in ("device_a", "device_b"):
        s = create_sensor(NAME, calibration_file=str(DATA / f"{dev}_calibration.json"))
        assert (-(s.R.T @ s.t))[0] > 0.02 and s.tof.emitter_baseline_m == -0.01, dev
    s = create_sensor(NAME)
    assert create_sensor(NAME, t_colour_depth=list(-s.t)).tof.emitter_baseline_m == 0.01
    assert create_sensor(NAME, emitter_baseline_m=0.02).tof.emitter_baseline_m == 0.02
    w = _bands(s, renderer, 0.8, 2.0)
    assert w["right"] == pytest.approx(w["px_per_tan"] * 0.01 * (1 / 0.8 - 1 / 2.0), abs=1.6), w
    assert w["right"] > 2 * max(w["left"], 1.0), w


def test_shadow_is_counted_and_a_plane_casts_none(renderer):
    s = create_sensor(NAME, emitter_baseline_m=0.03)
    assert tof(s, plane(s, 1.0, 0.5, 60), renderer)[1].reasons["shadow"] == 0      # grazing plane: no self-shadow
    scene, _, _, _ = edge_target(CAM, s.T_colour_depth, 1.0, 3.0)
    assert tof(s, scene, renderer)[1].reasons["shadow"] > 300


# 4 ---------------------------------------------------------------------------------------------
def _noise_stats(s, view, reps=16, half=60):
    g = s.geometry
    stack = np.stack([centre(s.noisy_depth(view, np.random.default_rng(i)).depth_m, half, s) for i in range(reps)])
    stack = stack * 1000.0
    assert (stack > 0).all()
    std = float(stack.std(axis=0, ddof=1).mean())
    res = stack - stack.mean(axis=0)

    def rho(lag):
        a, b = res[:, :, :-lag], res[:, :, lag:]
        return float((a * b).mean() / np.sqrt((a * a).mean() * (b * b).mean()))
    return std, rho(1), rho(3)


def test_noise_is_spatially_correlated_and_lower_per_pixel(renderer):
    s = create_sensor(NAME)
    view = render_depth_view(s, plane(s, 1.0, 0.5), renderer)
    std, r1, r3 = _noise_stats(s, view)
    # 1.0 mm at 1 m (50 %): the previous model's 1.5 mm was 1.3-2.5x noisier than the real device;
    # quantisation to mm adds ~0.08 mm^2
    assert 0.9 <= std <= 1.15, std
    # Gaussian correlation of sigma 1 px: rho(1) = exp(-1/4) = 0.78, rho(3) = exp(-9/4) = 0.11
    assert 0.6 <= r1 <= 0.85 and r3 <= 0.25, (r1, r3)
    wide = create_sensor(NAME, noise_correlation_px=2.0)
    std2, r1w, r3w = _noise_stats(wide, view)
    assert abs(std2 - std) < 0.1 and r1w > 0.85 and 0.4 < r3w < 0.7, (std2, r1w, r3w)
    white = create_sensor(NAME, noise_correlation_px=0.0)
    _, r1o, r3o = _noise_stats(white, view)
    assert abs(r1o) < 0.1 and abs(r3o) < 0.1
    old_std = _noise_stats(create_sensor(NAME, **OLD), view)[0]
    assert old_std > 1.4 * std
    # farther: grows more slowly than the shot-noise model (1.3x lower at 0.8 m, 2.5x at 2.5 m)
    far = render_depth_view(s, plane(s, 2.5, 0.5), renderer)
    std_far = _noise_stats(s, far)[0]
    old_far = _noise_stats(create_sensor(NAME, **OLD), far)[0]
    assert 1.3 < std_far < 2.0 and old_far / std_far > 2.0, (std_far, old_far)


# 5 ---------------------------------------------------------------------------------------------
def _valid_vs_signal(s, renderer, d=3.0):
    refl = np.geomspace(0.02, 0.5, 14)
    out = []
    for r in refl:
        v, t = tof(s, plane(s, d, float(r)), renderer)
        out.append(float((centre(t.depth_m, 40, s) > 0).mean()))
    return refl, np.array(out)


def _span(refl, frac, lo=0.1, hi=0.9):
    """Ratio of the signals (reflectivities) at which the valid share crosses lo and hi."""
    return float(np.interp(hi, frac, refl) / np.interp(lo, frac, refl))


def test_validity_rises_smoothly_over_a_3x_signal_range(renderer):
    refl, frac = _valid_vs_signal(create_sensor(NAME), renderer)
    assert np.all(np.diff(frac) >= -0.03) and frac[0] < 0.1 and frac[-1] > 0.99
    assert 2.5 <= _span(refl, frac) <= 4.5, (refl, frac)
    refl, frac = _valid_vs_signal(create_sensor(NAME, **OLD), renderer)
    assert _span(refl, frac) < 1.5


# 6 ---------------------------------------------------------------------------------------------
def _edge_drop(s, renderer, fg, gap, reps=3):
    """Mean count of mixed edge pixels the depth engine's filter drops (plate before a wall)."""
    scene, _, _, _ = edge_target(CAM, s.T_colour_depth, fg, fg + gap)
    view = render_depth_view(s, scene, renderer)
    return float(np.mean([s.noisy_depth(view, np.random.default_rng(i)).reasons["mixed_pixel"] for i in range(reps)]))


def test_edge_invalidation_is_rebalanced_with_distance(renderer):
    new, old = create_sensor(NAME, emitter_baseline_m=0.0), create_sensor(NAME, **OLD)
    # far, medium steps (8-10 cm at 2.5 m): far fewer dropped than before
    for gap in (0.08, 0.10):
        assert _edge_drop(new, renderer, 2.5, gap) < 0.5 * _edge_drop(old, renderer, 2.5, gap)
    # still more at a far than at a near edge of the same gap; a wall close behind keeps its edge
    share = lambda d, gap: _edge_drop(new, renderer, d, gap) / _edge_drop(new, renderer, d, 3.0)  # noqa: E731
    assert share(2.5, 0.15) > 1.5 * share(1.0, 0.15)
    assert _edge_drop(new, renderer, 1.0, 0.05) < 0.05 * _edge_drop(new, renderer, 1.0, 2.0)
    # near, large gaps: the invalid band is wider than before (the illuminator's shadow adds to it)
    wide = _bands(create_sensor(NAME), renderer, 0.6, 2.0)
    narrow = _bands(create_sensor(NAME, **OLD), renderer, 0.6, 2.0)
    # (on the plate's +u side: the default emitter sits at -x, away from the colour camera)
    assert wide["right"] >= narrow["right"] + 2, (wide, narrow)


# 7 ---------------------------------------------------------------------------------------------
def test_visibly_black_print_keeps_its_depth(renderer, tmp_path):
    import cv2
    black = tmp_path / "black.png"
    cv2.imwrite(str(black), np.full((8, 8, 3), 36, np.uint8))       # sRGB 36: linear albedo ~0.02
    s = create_sensor(NAME)
    T = np.eye(4)
    T[:3, 3] = (0.0, 0.0, 2.5)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])                           # facing the camera
    print_ = Surface("print", s.T_colour_depth @ T, (4.0, 4.0), black, material=Material(specular=0.0))
    view, t = tof(s, _scene(CAM, [print_]), renderer)
    ir = centre(view.ir, sensor=s)
    assert np.allclose(ir, DEFAULT_IR_CURVE((36 / 255) ** 2), atol=0.02)    # compressed: ~0.3, not 0.02
    assert (centre(t.depth_m, sensor=s) > 0).mean() > 0.95
    # the raw visible albedo (an explicit 850 nm value equal to it) drops the print at 2.5 m
    dark = Surface("print", s.T_colour_depth @ T, (4.0, 4.0), black,
                   material=Material(specular=0.0, reflectivity_ir=(36 / 255) ** 2))
    view, t = tof(s, _scene(CAM, [dark]), renderer)
    assert (centre(t.depth_m, sensor=s) > 0).mean() < 0.05


# 8 ---------------------------------------------------------------------------------------------
def test_illumination_mask_on_a_rendered_wall(renderer):
    s = create_sensor(NAME)
    view, t = tof(s, plane(s, 1.0, 0.6), renderer)
    d, cy = t.depth_m > 0, int(s.depth_camera.cy)
    H, W = d.shape
    # the hexagon is clipped by the side borders: a run of the outer columns is lit around the
    # principal point's row; the corners are dark
    assert d[cy - 40:cy + 40, 0].mean() > 0.9 and d[cy - 40:cy + 40, W - 1].mean() > 0.9
    assert not d[:20, :20].any() and not d[-20:, -20:].any() and not d[:20, -20:].any() and not d[-20:, :20].any()
    assert 0.85 < d.mean() < 0.95
    assert np.array_equal(d, d & s.geometry.mask)


# 9 ---------------------------------------------------------------------------------------------
def test_wiggling_error_is_small(renderer):
    quiet = dict(temporal_noise=False, bias_mm=0.0, multipath=False, validity_spread=0.0)
    errs = []
    for d in np.linspace(0.8, 1.2, 9):
        s = create_sensor(NAME, **quiet)
        view, t = tof(s, plane(s, float(d), 0.5), renderer)
        c = centre(t.depth_m, 5, s)
        z = centre(view.Z, 5, s)
        errs.append(float(np.mean(c - z)) * 1000)
    amp = (max(errs) - min(errs)) / 2
    assert amp <= 0.6, errs                   # 0.3 mm wiggle (+ mm quantisation); the previous 1.5 mm
    assert create_sensor(NAME).params.wiggle_mm * 5 == pytest.approx(OLD["wiggle_mm"])


def _groove(s, depth=0.015, half_width=0.015, z=1.0):
    """A wall with a small 90 deg V-groove 3 cm wide (a dent: concave bottom, convex rims) along y."""
    surfaces = []

    def add(name, centre_xyz, normal, size):
        n = np.asarray(normal, float)
        n /= np.linalg.norm(n)
        y = np.array([0.0, 1.0, 0.0])
        x = np.cross(y, n)
        T = np.eye(4)
        T[:3, :3] = np.stack([x, y, n], 1)
        T[:3, 3] = centre_xyz
        surfaces.append(Surface(name, s.T_colour_depth @ T, size, None,
                                material=Material(specular=0.0, reflectivity_ir=0.6)))
    add("left", (-half_width - 0.5, 0, z), (0, 0, -1), (1.0, 2.0))
    add("right", (half_width + 0.5, 0, z), (0, 0, -1), (1.0, 2.0))
    fw = float(np.hypot(half_width, depth))
    for sgn in (-1, 1):       # facets from the rims (x = +-w, z) to the bottom (0, z + depth)
        nrm = (-sgn * depth, 0.0, -half_width)
        add(f"facet{sgn}", (sgn * half_width / 2, 0, z + depth / 2), nrm, (fw, 2.0))
    return _scene(CAM, surfaces)


def test_multipath_only_at_concave_corners_not_small_bumps(renderer):
    new, old = create_sensor(NAME), create_sensor(NAME, **OLD)
    groove = _groove(new)
    n_new = np.mean([tof(new, groove, renderer, seed)[1].reasons["multipath"] for seed in range(2)])
    n_old = np.mean([tof(old, groove, renderer, seed)[1].reasons["multipath"] for seed in range(2)])
    assert n_old > 50 and n_new < 0.05 * n_old, (n_new, n_old)
    # the kept groove reads its depth (small multipath bias only)
    view, t = tof(new, groove, renderer)
    ok = (t.depth_m > 0) & (view.Z > 0)
    assert np.median(np.abs(t.depth_m[ok] - view.Z[ok])) < 0.004
