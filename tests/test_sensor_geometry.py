"""Azure Kinect depth-camera geometry against real devices, and depth -> colour alignment.

Calibrations and WFOV frames: shared/data/azure_kinect/ (two real devices, MIT). Alignment is
checked through the real pipeline pieces: raster render of the depth camera's own view, the
ToF model and the SDK-style transformation into the distorted 1280x720 colour camera.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from synth.errors import SynthError
from synth.render import create_renderer
from synth.scene import COLOUR, Material, Pass, Surface
from synth.sensors import SENSORS, create_sensor
from synth.pipeline import sense
from synth.sensors.calibration import (DEVICE_A_DEPTH_PARAMS, DEVICE_A_R_COLOUR_DEPTH, DEVICE_A_T_COLOUR_DEPTH,
                                       load_calibration, rotation_angle_deg)
from synth.calibrate.report import _scene, clean_frame, colour_camera

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "azure_kinect"
if not DATA.is_dir():
    DATA = Path("/work/shared/data/azure_kinect")
need_data = pytest.mark.skipif(not DATA.is_dir(), reason="shared/data/azure_kinect not available")

MODES = {"azure_kinect_nfov_unbinned": (640, 576), "azure_kinect_nfov_binned": (320, 288),
         "azure_kinect_wfov_binned": (512, 512), "azure_kinect_wfov_unbinned": (1024, 1024)}


@pytest.fixture(scope="module")
def renderer():
    r = create_renderer("raster")
    yield r
    r.close()


def ray_angle(cam, u, v):
    x, y = cam.undistort_normalized(np.atleast_1d((u - cam.cx) / cam.fx), np.atleast_1d((v - cam.cy) / cam.fy))
    r = np.stack([x, y, np.ones_like(x)], -1)
    return r / np.linalg.norm(r, axis=-1, keepdims=True)


def angle(a, b):
    return float(np.degrees(np.arccos(np.clip(np.sum(a * b), -1, 1))))


# --- calibration and per-mode intrinsics -----------------------------------------------------
@need_data
def test_defaults_are_device_a_factory_calibration():
    cal = load_calibration(DATA / "device_a_calibration.json")
    assert np.allclose(cal.depth_params, DEVICE_A_DEPTH_PARAMS)
    assert np.allclose(cal.R_colour_depth.ravel(), DEVICE_A_R_COLOUR_DEPTH)
    assert np.allclose(cal.t_colour_depth, DEVICE_A_T_COLOUR_DEPTH)
    # README: depth -> colour is ~4.9 deg about x and (-32.1, -2.2, 3.9) mm
    assert abs(rotation_angle_deg(cal.R_colour_depth) - 4.9) < 0.2
    assert np.allclose(cal.t_colour_depth * 1000, (-32.1, -2.2, 3.9), atol=0.1)
    s = create_sensor("azure_kinect_nfov_unbinned")
    assert np.allclose(s.T_colour_depth, cal.T_colour_depth)


@need_data
def test_device_b_with_bom_parses_and_can_be_selected():
    path = DATA / "device_b_calibration.json"
    assert path.read_bytes()[:3] == b"\xef\xbb\xbf"
    cal = load_calibration(path)
    assert 4 < rotation_angle_deg(cal.R_colour_depth) < 7
    assert np.linalg.norm(cal.t_colour_depth) == pytest.approx(0.032, abs=0.002)
    s = create_sensor("azure_kinect_nfov_unbinned", calibration_file=str(path))
    assert np.allclose(s.t, cal.t_colour_depth)


@pytest.mark.parametrize("name", list(MODES))
def test_mode_resolutions_and_sdk_intrinsics(name):
    s = create_sensor(name)
    cam = s.depth_camera
    assert (cam.width, cam.height) == MODES[name]
    cx, cy, fx, fy = DEVICE_A_DEPTH_PARAMS[:4]
    binned = 512 if name.endswith("_binned") else 1024
    crop = {"nfov": (192, 180), "wfov": (0, 0)}[name.split("_")[2]]
    crop = tuple(c * binned // 1024 for c in crop)
    assert cam.fx == pytest.approx(fx * binned) and cam.fy == pytest.approx(fy * binned)
    assert cam.cx == pytest.approx(cx * binned - crop[0] - 0.5)
    assert cam.cy == pytest.approx(cy * binned - crop[1] - 0.5)
    # OpenCV order (k1, k2, p1, p2, k3..k6): p1 is the SDK's last parameter
    assert cam.distortion[2] == DEVICE_A_DEPTH_PARAMS[13] and cam.distortion[3] == DEVICE_A_DEPTH_PARAMS[12]


@need_data
@pytest.mark.parametrize("device", ["device_a", "device_b"])
def test_nfov_field_of_view_matches_published(device):
    s = create_sensor("azure_kinect_nfov_unbinned", calibration_file=str(DATA / f"{device}_calibration.json"))
    cam, g = s.depth_camera, s.geometry
    W, H = cam.width, cam.height
    # published 75 x 65 deg: hexagon points at the left/right borders, flat edges on top/bottom rows
    horiz = angle(ray_angle(cam, -0.5, H / 2 - 0.5)[0], ray_angle(cam, W - 0.5, H / 2 - 0.5)[0])
    vert = angle(ray_angle(cam, W / 2 - 0.5, -0.5)[0], ray_angle(cam, W / 2 - 0.5, H - 0.5)[0])
    assert horiz == pytest.approx(75, abs=3)
    assert vert == pytest.approx(65, abs=2)
    m = g.mask
    # The illuminated hexagon (flat top/bottom, centred on the principal point in ray space, as the
    # WFOV circle is on the real frames) is wider than the image: the left and right borders clip it,
    # so part of each side column is lit; the four corners are cut off diagonally.
    cy = int(round(cam.cy))
    assert m[cy, 0] and m[cy, W - 1] and m[0, W // 2] and m[H - 1, W // 2]
    assert 0.25 < m[:, 0].mean() < 0.75 and 0.25 < m[:, W - 1].mean() < 0.75
    assert not m[0, 0] and not m[0, W - 1] and not m[H - 1, 0] and not m[H - 1, W - 1]  # corners cut
    assert 0.85 < m.mean() < 0.95
    # its vertices lie beyond the side borders: tan(44 deg) > the borders' tan at the principal row
    x = g.rays[cy, :, 0]
    assert np.tan(np.radians(88.0 / 2)) > max(-x[0], x[-1])
    # symmetric about the principal point in ray space: mirrored rays have the same mask value
    from synth.sensors.tof import hexagon_mask
    xs, ys = g.rays[..., 0][g.mask], g.rays[..., 1][g.mask]
    assert hexagon_mask(-xs, -ys, 88.0, 80.0, 0.5).all()


@need_data
def test_wfov_circle_matches_real_frames():
    """Real WFOV 2x2 binned frames (board at ~0.25 m): valid depth lies inside our illumination
    circle (120 deg, which is also where the lens model's metric radius ends - the SDK cannot
    unproject beyond it), and reaches its edge; the IR image is dark outside it."""
    s = create_sensor("azure_kinect_wfov_binned", calibration_file=str(DATA / "device_b_calibration.json"))
    g = s.geometry
    for name in ("collect_depth16-0.png", "depth_eval_depth16.png"):
        d = cv2.imread(str(DATA / "wfov_board" / name), cv2.IMREAD_UNCHANGED)
        assert d.shape == (512, 512) and d.dtype == np.uint16
        valid = d > 0
        inside = valid & g.mask
        assert inside.sum() / valid.sum() >= 0.985
        ys, xs = np.nonzero(valid & g.mask)
        ang = np.degrees(np.arccos(1.0 / g.ray_norm[ys, xs]))
        assert np.percentile(ang, 99.5) > 58.5          # the real data fills the circle to its edge
    ir = cv2.imread(str(DATA / "wfov_board" / "collect_ir16-0.png"), cv2.IMREAD_UNCHANGED).astype(float)
    ring_out = ~g.mask & (g.ray_norm > 0)
    assert np.median(ir[g.mask]) > 3 * max(np.median(ir[ring_out]), 1.0)


@need_data
def test_real_wfov_board_is_planar_through_our_depth_model():
    """Back-projecting the real board with the parsed calibration gives a plane (mm residuals):
    the per-mode intrinsics and the distortion order are right."""
    s = create_sensor("azure_kinect_wfov_binned", calibration_file=str(DATA / "device_b_calibration.json"))
    g = s.geometry
    d = cv2.imread(str(DATA / "wfov_board" / "depth_eval_depth16.png"), cv2.IMREAD_UNCHANGED).astype(float) / 1000
    board = (d > 0.2) & (d < 0.3) & g.mask
    board = cv2.erode(board.astype(np.uint8), np.ones((9, 9), np.uint8))
    board = cv2.connectedComponents(board)[1]
    board = board == board[220, 256]                  # the board, not the table below it

    def rms(rays):
        P = rays[board] * d[board][:, None]
        c = P.mean(0)
        vt = np.linalg.svd(P - c, full_matrices=False)[2]
        return float(np.sqrt(np.mean(((P - c) @ vt[2]) ** 2))), len(P)

    ours, n = rms(g.rays)
    cam = g.camera
    u, v = np.meshgrid(np.arange(512.0), np.arange(512.0))
    pinhole, _ = rms(np.dstack([(u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy, np.ones_like(u)]))
    assert n > 20000
    assert ours < 0.0015 and ours < pinhole


# --- alignment in the colour camera ----------------------------------------------------------
def wall_scene(cam, z=1.0, reflectivity=0.5, plate=None):
    """A wall perpendicular to the colour camera's axis at Z = z; optionally a plate in front."""
    surfaces = []
    T = np.diag([1.0, -1.0, -1.0, 1.0])
    T[:3, 3] = (0, 0, z)
    surfaces.append(Surface("wall", T, (10.0, 10.0), None, material=Material(specular=0.0, reflectivity_ir=reflectivity)))
    if plate is not None:
        zp, w = plate
        Tp = T.copy()
        Tp[:3, 3] = (0, 0, zp)
        surfaces.append(Surface("plate", Tp, (w, w), None, material=Material(specular=0.0, reflectivity_ir=reflectivity)))
    return _scene(cam, surfaces)


def simulate(sensor, scene, renderer, seed=0):
    clean = clean_frame(scene, renderer)
    out = sense(sensor, scene, clean, renderer, np.random.default_rng(seed), np.random.default_rng(seed + 1))
    return out, clean


def test_plane_reads_z_at_the_corners_wfov(renderer):
    cam = colour_camera(1280)
    s = create_sensor("azure_kinect_wfov_binned")
    out, _ = simulate(s, wall_scene(cam, 1.0), renderer)
    d = out.depth_mm.astype(float)
    assert out.depth_mm.shape == (720, 1280) and out.depth_mm.dtype == np.uint16
    for v, u in ((0, 0), (0, 1279), (719, 0), (719, 1279), (360, 640)):
        patch = d[max(v - 6, 0):v + 7, max(u - 6, 0):u + 7]
        assert (patch > 0).mean() > 0.8, (u, v)
        assert abs(np.median(patch[patch > 0]) - 1000) <= 5, (u, v, np.median(patch[patch > 0]))


def test_plane_z_depth_nfov_and_zero_outside_depth_fov(renderer):
    cam = colour_camera(1280)
    s = create_sensor("azure_kinect_nfov_unbinned")
    out, _ = simulate(s, wall_scene(cam, 1.0), renderer)
    d = out.depth_mm.astype(float)
    inside = d > 0
    # colour FoV (92 deg) is wider than NFOV's (75 deg): both side borders are outside the depth view
    assert not inside[:, :40].any() and not inside[:, -40:].any()
    assert inside[300:420, 500:780].mean() > 0.99
    v = d[inside]
    assert abs(np.median(v) - 1000) <= 4 and np.percentile(np.abs(v - 1000), 99) < 15
    # the farthest-off-axis valid pixels still read Z (their ray length would be > 1.15 m)
    cols = np.flatnonzero(inside.any(0))
    edge = d[:, cols[:8]]
    assert abs(np.median(edge[edge > 0]) - 1000) <= 5


def shadow_width(depth_mm, clean_depth, plate_z, row):
    """Zero run on the colour image row right of the plate's silhouette, and left of it."""
    fg = (clean_depth[row] > 0) & (clean_depth[row] < plate_z + 0.05)
    cols = np.flatnonzero(fg)
    right, left = cols.max() + 1, cols.min() - 1
    d = depth_mm[row]
    wr = 0
    while right + wr < d.size and d[right + wr] == 0:
        wr += 1
    wl = 0
    while left - wl >= 0 and d[left - wl] == 0:
        wl += 1
    return wr, wl


def test_occlusion_shadow_grows_with_gap_and_baseline(renderer):
    cam = colour_camera(1280)
    widths = {}
    base = create_sensor("azure_kinect_nfov_unbinned").t
    for key, wall, scale in (("near_wall", 1.0, 1), ("far_wall", 1.5, 1), ("far_wall_2x_baseline", 1.5, 2)):
        # the transform's occlusion band alone: the emitter's own shadow (on the same +u side since the
        # emitter sits at -x, away from the colour camera) is off here
        s = create_sensor("azure_kinect_nfov_unbinned", t_colour_depth=list(base * scale), emitter_baseline_m=0.0)
        sc = wall_scene(cam, wall, plate=(0.6, 0.2))
        out, clean = simulate(s, sc, renderer)
        rows = range(340, 400, 10)
        w = [shadow_width(out.depth_mm, clean.depth, 0.6, r) for r in rows]
        widths[key] = (np.median([x[0] for x in w]), np.median([x[1] for x in w]))
        expected = cam.fx * np.linalg.norm(base[:2] * scale) * (1 / 0.6 - 1 / wall)
        # the band is on the side away from the depth camera (it sits at -x): the right side
        # (plus 1-3 px of mixed-pixel invalidation at the silhouette)
        assert expected - 2 <= widths[key][0] <= expected + 6, (key, widths[key], expected)
        assert widths[key][1] <= 3, (key, widths[key])
    assert widths["near_wall"][0] < widths["far_wall"][0] < widths["far_wall_2x_baseline"][0]


def test_registry_and_parameter_errors():
    for name in list(MODES) + ["ideal", "iphone_lidar"]:
        assert name in SENSORS
    with pytest.raises(SynthError, match=r"^sensor\.params\.nope: unknown field"):
        create_sensor("azure_kinect_nfov_unbinned", nope=1)
    with pytest.raises(SynthError, match=r"^sensor\.params\.sigma_1m_mm: input should be a valid number"):
        create_sensor("azure_kinect_wfov_binned", sigma_1m_mm="high")
    with pytest.raises(SynthError, match=r"^sensor\.params\.edge_gap_m: input should be greater than 0"):
        create_sensor("azure_kinect_nfov_binned", edge_gap_m=0)
    with pytest.raises(SynthError, match=r"^sensor\.params\.mixed_depth: input should be 'dominant' or 'phase_mix'"):
        create_sensor("azure_kinect_nfov_unbinned", mixed_depth="average")
    with pytest.raises(SynthError, match=r"^sensor\.params\.t_colour_depth: list should have at least 3 items"):
        create_sensor("azure_kinect_nfov_unbinned", t_colour_depth=[1, 2])
    with pytest.raises(SynthError, match=r"^sensor\.params\.R_colour_depth: not a rotation"):
        create_sensor("azure_kinect_nfov_unbinned", R_colour_depth=[[1, 0, 0], [0, 1, 0], [0, 0, 2]])
    with pytest.raises(SynthError, match=r"^sensor\.params\.calibration_file: cannot read"):
        create_sensor("azure_kinect_nfov_unbinned", calibration_file="/nonexistent.json")
    with pytest.raises(SynthError, match=r"^sensor\.params\.upsample"):
        create_sensor("iphone_lidar", upsample="cubic")
    with pytest.raises(SynthError, match=r"^sensor\.params\.depth_camera\.fx: input should be greater than 0"):
        create_sensor("azure_kinect_nfov_unbinned", depth_camera={"fx": -1})
    s = create_sensor("azure_kinect_nfov_unbinned", depth_camera={"fx": 500.0, "distortion": []})
    assert s.depth_camera.fx == 500.0 and s.depth_camera.is_pinhole and s.geometry.mask.any()
    with pytest.raises(SynthError) as e:
        create_sensor("azure_kinect_nfov_unbinned", jpeg_quality=101)
    assert "\n" not in str(e.value)


# --- the SDK's 2x2-block rule, on a tiny synthetic depth image -------------------------------
def tiny_transform(ctx, t=(0.0, 0.0, 0.0)):
    from synth.camera import CameraModel
    from synth.sensors.transform import DepthToColour
    h = w = 9                                   # depth pixels at x, y = (i - 4) / 10
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    rays = np.dstack([(xx - 4) / 10, (yy - 4) / 10, np.ones_like(xx)]).astype(np.float32)
    colour = CameraModel(41, 41, 40.0, 40.0, 20.0, 20.0, ())   # 4 colour px per depth px
    return DepthToColour(rays, np.eye(3), np.asarray(t, float), colour, ctx=ctx), colour


def colour_px(i, j):
    """Colour pixel of depth pixel (row i, col j) at any depth with t = 0."""
    return 20 + 4 * (i - 4), 20 + 4 * (j - 4)


def test_transform_blocks_one_invalid_corner_is_patched_two_dropped(renderer):
    tr, _ = tiny_transform(renderer.ctx)
    z = np.ones((9, 9), np.float32)
    full = tr(z)
    v0, u0 = colour_px(0, 0)
    v1, u1 = colour_px(8, 8)
    assert np.allclose(full[v0:v1, u0:u1], 1.0)   # (GL fill rule: the far hull edge is open)
    assert (full[:v0] == 0).all() and (full[:, u1 + 1:] == 0).all()      # nothing outside the depth view
    # one invalid corner at (4, 4): the four blocks around it keep their triangle away from it
    z1 = z.copy()
    z1[4, 4] = 0
    out = tr(z1)
    v, u = colour_px(4, 4)
    assert out[v, u] == 0                                     # at the invalid vertex
    assert abs(out[v - 3, u - 3] - 1.0) < 1e-6                # near the opposite corner (3, 3): kept
    assert out[v - 1, u - 1] == 0                             # in the dropped half of block (3, 3)
    assert (out > 0).sum() > (full > 0).sum() - 40
    # two invalid corners in one block: that block (and its neighbours sharing both) is dropped
    z2 = z.copy()
    z2[4, 4] = z2[4, 5] = 0
    out2 = tr(z2)
    vb, ub = colour_px(3, 4)
    assert (out2[vb + 1:vb + 4, ub + 1:ub + 4] == 0).all()   # inside block (3, 4) (corners c, d invalid)
    tr.release()


def test_transform_z_buffer_keeps_the_nearest_and_reports_colour_z(renderer):
    tr, colour = tiny_transform(renderer.ctx, t=(0.1, 0.0, 0.0))
    z = np.full((9, 9), 2.0, np.float32)
    z[:, :5] = 0.5                                             # near half on the left
    out = tr(z)
    # the near half moves right by f * 0.1 / 0.5 = 8 px, the far half by 2 px: they overlap
    covered_near = slice(20 + 4 * (0 - 4) + 8, 20 + 4 * (4 - 4) + 8)
    rows = slice(colour_px(0, 0)[0], colour_px(8, 8)[0])
    assert np.allclose(out[rows, covered_near], 0.5, atol=1e-5)
    far = out[rows, 20 + 4 * 2 + 2 + 2:20 + 4 * 4 + 2]
    assert np.allclose(far[far > 0], 2.0, atol=1e-5) and (far > 0).all()
    tr.release()


def test_backend_without_normals_or_ir_passes(renderer):
    """A backend that cannot render the normals/ir passes (and shares no GL context) still works:
    the depth view's optional passes are left out, normals come from the depth, reflectivity 0.5."""
    class Bare:
        name = "bare"
        passes = frozenset({Pass.RGB, Pass.AMODAL})
        seen = []

        def render(self, scene, camera, *, T_world_cam=None, passes=COLOUR):
            self.seen.append(passes)
            return renderer.render(scene, camera, T_world_cam=T_world_cam, passes=passes)

        def gl_context(self):
            return None

    cam = colour_camera(640)
    s = create_sensor("azure_kinect_nfov_unbinned")
    scene = wall_scene(cam, 1.0)
    clean = clean_frame(scene, renderer)
    out = sense(s, scene, clean, Bare(), np.random.default_rng(0), np.random.default_rng(1))
    assert Bare.seen == [frozenset()]                # the depth view: no colour, no normals/ir
    d = out.depth_mm.astype(float)
    assert (d > 0).mean() > 0.5 and abs(np.median(d[d > 0]) - 1000) <= 4


def test_passes_are_checked_at_render_time(renderer):
    cam = colour_camera(160)
    scene = wall_scene(cam, 1.0)
    with pytest.raises(TypeError, match="Pass"):
        renderer.render(scene, cam.render_camera(), passes=frozenset({"normals"}))
    plain = renderer.render(scene, cam.render_camera(), passes=frozenset())
    assert plain.rgb is None and (plain.depth > 0).all()
    from synth.render import create_renderer
    pyr = create_renderer("pyrender")
    try:
        with pytest.raises(SynthError, match="cannot render pass"):
            pyr.render(scene, cam.render_camera(), passes=frozenset({Pass.NORMALS}))
        lean = pyr.render(scene, cam.render_camera(), passes=frozenset())
        assert lean.rgb is None and np.allclose(lean.depth, plain.depth, atol=1e-4)
    finally:
        pyr.close()


def test_transform_with_a_private_context_in_a_fresh_process():
    """Backends without a moderngl context (pyrender, Blender) get a private one."""
    import subprocess
    import sys
    code = ("import sys; sys.path.insert(0, 'tests'); import numpy as np; "
            "from test_sensor_geometry import tiny_transform; tr, _ = tiny_transform(None); "
            "a = tr(np.ones((9, 9), np.float32)); b = tr(np.full((9, 9), 2.0, np.float32)); "
            "print(int((a > 0).sum()), float(b.max())); tr.release()")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60,
                       cwd=Path(__file__).resolve().parents[1])
    assert p.returncode == 0, p.stderr[-2000:]
    n, zmax = p.stdout.split()
    assert int(n) == 32 * 32 and float(zmax) == pytest.approx(2.0)
