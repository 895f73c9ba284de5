"""`synth sensor-fit`: frames rendered by the model itself with known non-default parameters are
fitted back within 15 % on each fitted parameter (the visible-albedo -> 850 nm curve from a capture
with colour frames); the real WFOV frames run end to end; the fitted params.yaml is usable in a
spec (`sensor: {name, params_file}`) and its curve reaches the renderer's IR pass."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from conftest import synth, write_spec
from synth.pipeline import render_depth_view
from synth.render import create_renderer
from synth.scene import Material, Surface
from synth.sensors import create_sensor
from synth.calibrate.fit import IR_COUNTS_PER_UNIT
from synth.calibrate.report import _scene, colour_camera

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "azure_kinect"
if not DATA.is_dir():
    DATA = Path("/work/shared/data/azure_kinect")
NAME = "azure_kinect_nfov_unbinned"
TRUE = {"noise_exponent": 0.8, "sigma_1m_mm": 1.6, "noise_correlation_px": 1.8, "validity_threshold": 0.9, "validity_spread": 0.5,
        "saturation": 150.0, "edge_gap_m": 0.3, "edge_distance_exponent": 1.0, "emitter_baseline_m": 0.02,
        "ir_floor": 0.1, "ir_ceiling": 0.7, "ir_gamma": 0.8}
CURVE = ("ir_floor", "ir_ceiling", "ir_gamma")
# the colour frames: known light (exposure and white balance fixed), so the white level is known
COLOUR_PARAMS = {"exposure_jitter": 0.0, "wb_jitter": 0.0}
ALBEDOS = (0.01, 0.018, 0.033, 0.06, 0.11, 0.2, 0.35, 0.64)   # mean linear visible albedo of the patches
STEP_DEPTHS = (0.6, 1.0, 0.7, 1.4, 1.1, 2.0, 1.8, 1.3, 1.5, 0.9, 0.5, 0.8)


def strips_scene(sensor, n=48, z=0.3):
    """A wall at 0.3 m of vertical strips whose 850 nm reflectivity runs from 0.001 to 1: the
    returned signal spans the validity threshold and the saturation level (the strips span the
    0.54 m the depth camera sees at 0.3 m)."""
    refl = np.geomspace(0.001, 1.0, n)
    w = 0.54 / n
    out = []
    for i, r in enumerate(refl):
        T = np.eye(4)
        T[:3, :3] = np.diag([1.0, -1.0, -1.0])
        T[:3, 3] = (-0.27 + (i + 0.5) * w, 0.0, z)
        out.append(Surface(f"s{i}", sensor.T_colour_depth @ T, (w, 1.0), None,
                           material=Material(specular=0.0, reflectivity_ir=float(r))))
    return _scene(colour_camera(320), out)


def steps_scene(sensor, depths=STEP_DEPTHS, t=0.55):
    """Side-by-side vertical panels at 0.5-2 m, each covering the same angle: depth steps of 0.2-0.9 m
    at every distance, half of them with the near panel on the emitter's side (a shadow beside it).
    Reflectivity ~ z^2 keeps the signal alike on every panel, well above threshold, below saturation."""
    n = len(depths)
    w = 2 * t / n
    out = []
    for i, z in enumerate(depths):
        T = np.eye(4)
        T[:3, :3] = np.diag([1.0, -1.0, -1.0])
        T[:3, 3] = ((-t + (i + 0.5) * w) * z, 0.0, z)
        out.append(Surface(f"p{i}", sensor.T_colour_depth @ T, (w * z * 1.02, 2.0 * z), None,
                           material=Material(specular=0.0, reflectivity_ir=float(0.12 * z * z))))
    return _scene(colour_camera(320), out)


def patches_scene(sensor, z=0.8):
    """A wall at 0.8 m of 4 x 2 textureless patches, one per visible albedo of ALBEDOS (the raster
    backend's grey 0.6 x value_scale, squared to linear), without reflectivity_ir: their 850 nm
    reflectivity is the sensor's curve, applied by the renderer's IR pass. Lit head-on by one
    light plus ambient, so the colour camera sees every patch under the same irradiance."""
    out = []
    for i, a in enumerate(ALBEDOS):
        T = np.eye(4)
        T[:3, :3] = np.diag([1.0, -1.0, -1.0])
        T[:3, 3] = (-0.36 + (i % 4 + 0.5) * 0.18, -0.16 + (i // 4 + 0.5) * 0.16, z)
        out.append(Surface(f"a{i}", sensor.T_colour_depth @ T, (0.18, 0.16), None,
                           material=Material(specular=0.0, value_scale=float(np.sqrt(a) / 0.6))))
    return _scene(colour_camera(320), out)


def white_level(scene) -> float:
    """The linear colour value of albedo 1 in the raster render of ``scene``'s patches: ambient plus
    the light's cos(incidence) (the patches face the depth camera, tilted by the extrinsics)."""
    n = scene.surfaces[0].T_world_surface[:3, 2]
    L = scene.lights[0]
    return scene.environment.ambient + L.intensity * abs(float(n @ np.asarray(L.direction)))


def write_capture(folder: Path, frames: int = 8, scene=strips_scene, colour: bool = False, params=None):
    """Depth + IR frames of ``scene`` through the model (TRUE parameters); with ``colour``, also the
    colour frames: the raster render in the calibration's colour camera (distorted), through the
    sensor's colour effects (noise; exposure and white balance fixed)."""
    from synth.sensors.calibration import load_calibration
    from synth.camera import Distorter
    from synth.sensors.rgb import apply_rgb
    folder.mkdir(parents=True)
    s = create_sensor(NAME, **(TRUE | (params or {})), **COLOUR_PARAMS)
    sc = scene(s)
    r = create_renderer("raster")
    try:
        view = render_depth_view(s, sc, r)
        if colour:
            cam = load_calibration(DATA / "device_a_calibration.json").colour_camera(640, 360)
            rgb = Distorter(cam).colour(r.render(sc, cam.render_camera()).rgb)
    finally:
        r.close()
    for i in range(frames):
        t = s.noisy_depth(view, np.random.default_rng([7, i]))
        cv2.imwrite(str(folder / f"frame{i:02d}_depth.png"), np.rint(t.depth_m * 1000).astype(np.uint16))
        ir = np.clip(np.where(view.Z > 0, t.amplitude, 0) * IR_COUNTS_PER_UNIT, 0, 65535)
        cv2.imwrite(str(folder / f"frame{i:02d}_ir.png"), np.rint(ir).astype(np.uint16))
        if colour:
            c, _ = apply_rgb(sc, rgb, s.rgb, np.random.default_rng([8, i]))
            cv2.imwrite(str(folder / f"frame{i:02d}_color.png"), c[..., ::-1])
    shutil.copy(DATA / "device_a_calibration.json", folder / "calibration.json")


@pytest.fixture(scope="module")
def fitted(tmp_path_factory):
    d = tmp_path_factory.mktemp("fit")
    write_capture(d / "captures" / "strips")
    write_capture(d / "captures" / "steps", scene=steps_scene)
    write_capture(d / "captures" / "patches", scene=patches_scene, colour=True)
    W = white_level(patches_scene(create_sensor(NAME)))
    # synth's raster colour is encoded with gamma 2; the light is known, hence the white level
    synth("sensor-fit", d / "captures", "--sensor", NAME, "--out", d / "out", "--colour-gamma", "2",
          "--white-level", f"{W:.6f}", "--ir-counts-per-unit", str(IR_COUNTS_PER_UNIT))
    return d


def test_model_frames_fit_back_within_15_percent(fitted):
    params = yaml.safe_load((fitted / "out" / "params.yaml").read_text())
    assert params["name"] == NAME
    got = params["params"]
    for key, true in TRUE.items():
        assert got[key] == pytest.approx(true, rel=0.15), (key, got[key], true)
    rep = json.loads((fitted / "out" / "report.json").read_text())
    assert set(TRUE) <= set(rep["fitted"]) and rep["not_identifiable"] == {}
    sc = next(s for s in rep["scenes"] if s["name"].startswith("strips"))
    assert sc["real"]["frames"] == 8
    # sim vs real: the fitted model reproduces the real statistics, the default one does not
    for key in ("valid_fraction", "sigma_1m_mm", "noise_correlation_px"):
        real, fit, dflt = sc["real"][key], sc["fitted"][key], sc["default"][key]
        assert abs(fit - real) < 0.15 * real and abs(dflt - real) > abs(fit - real), (key, real, fit, dflt)
    # the steps scene: the shadow prediction lies on the unlit pixels; the edge profile of the fitted
    # model follows the real one at the edge, the default's does not
    st = next(s for s in rep["scenes"] if s["name"].startswith("steps"))
    names = [sc["name"] for sc in rep["scenes"]]          # the shadow entries follow the scenes
    assert rep["edge_and_shadow"]["shadow"][names.index(st["name"])]["shadow_iou"] > 0.6
    real, fit, dflt = (st[k]["edge_profile"]["invalid"][:2] for k in ("real", "fitted", "default"))
    err = lambda a: sum(abs(x - y) for x, y in zip(a, real))
    # (by 1.5x: with the default emitter on -x since issue 27 the default's profile is nearer the
    # truth than before, measured 0.051 fitted vs 0.091 default)
    assert err(fit) < 0.06 and err(dflt) > 1.5 * err(fit), (real, fit, dflt)
    assert st["real"]["causes"]["shadow"] > 0.01 and st["real"]["causes"]["edge"] > 0.005
    for png in ("scene0_depth_and_masks.png", "validity_and_noise.png", "edge_profile.png", "invalid_causes.png",
                "reflectivity_curve.png"):
        assert (fitted / "out" / png).stat().st_size > 5000


def test_reflectivity_curve_from_colour(fitted):
    """The curve comes from the one scene with colour frames, registered to the depth camera (the
    registration check finds no better shift), over all eight albedo levels; the fitted curve
    follows the real points, the default one does not. Without the white level the same points
    identify the floor and the exponent, and ir_ceiling is named with the reason."""
    from synth.calibrate import fit_ir
    rep = json.loads((fitted / "out" / "report.json").read_text())
    c = rep["reflectivity_curve"]
    assert [s["name"].split(":")[0] for s in c["scenes"]] == ["patches"]
    assert sorted(n.split(":")[0] for n in c["scenes_without_colour"]) == ["steps", "strips"]
    reg = c["scenes"][0]["registration"]
    assert reg["correlation"] > 0.9 and max(map(abs, reg["best_shift_px"])) <= 1
    b = c["bins"][0]
    assert len(b["albedo"]) >= len(ALBEDOS) and c["albedo_span_decades"] > 1.5
    assert c["rms_log_residual"] < 0.02 < 0.2 < c["rms_log_residual_default"]
    # the same real points, without the white level (linear colour in place of the albedo): once as
    # they are, once as two scenes whose colour frames differ in exposure by 2x (each its own scale)
    a = np.repeat(np.array(b["albedo"]) * c["white_level"], b["pixels"])
    r = np.repeat(b["reflectivity"], b["pixels"])
    for groups in ([(a, r)], [(a, r), (0.5 * a, r)]):
        res = fit_ir.fit_curve(groups, None)
        assert set(res["fitted"]) == {"ir_floor", "ir_gamma"}, res["not_identifiable"]
        assert "--white-level" in res["not_identifiable"]["ir_ceiling"]
        for key in res["fitted"]:
            assert res["fitted"][key] == pytest.approx(TRUE[key], rel=0.15), key
    s1, s2 = res["curve_scale"]
    assert s2 / s1 == pytest.approx(2 ** TRUE["ir_gamma"], rel=0.05)


def test_curve_reaches_the_ir_pass():
    """The sensor's curve is the depth view's: the raster IR pass gives each patch the curve of its
    albedo (default and non-default curve); a material's reflectivity_ir still overrides it."""
    from dataclasses import replace
    r = create_renderer("raster")
    try:
        for params in ({}, {k: TRUE[k] for k in CURVE}):
            s = create_sensor("azure_kinect_nfov_binned", **params)
            sc = patches_scene(s)
            assert s.views(sc)["depth_camera"].ir_curve == s.params.ir_curve
            want = np.array([s.params.ir_curve(a) for a in ALBEDOS])
            v = render_depth_view(s, sc, r)
            got = np.unique(v.ir[v.Z > 0])
            dist = np.abs(got[:, None] - want[None, :])
            assert dist.min(axis=1).max() < 1e-3 and dist.min(axis=0).max() < 1e-3, (params, got, want)
            first = replace(sc.surfaces[0], material=Material(value_scale=0.5, reflectivity_ir=0.42))
            v2 = render_depth_view(s, replace(sc, surfaces=(first,) + sc.surfaces[1:]), r)
            got2 = np.unique(v2.ir[v2.Z > 0])
            assert np.abs(got2 - 0.42).min() < 1e-6 and np.abs(got2 - want[0]).min() > 1e-3
    finally:
        r.close()


def test_params_file_in_a_spec(fitted, tmp_path):
    from synth.spec.load import load_spec
    spec = write_spec(tmp_path / "s.yaml", {"sensor": {"name": NAME, "params_file": str(fitted / "out" / "params.yaml"),
                                                      "params": {"bias_mm": 2.0}}})
    s = load_spec(spec)
    assert s.sensor.params.sigma_1m_mm == pytest.approx(1.6, rel=0.15) and s.sensor.params.bias_mm == 2.0
    # the fitted curve is the spec's sensor's, and so the depth view's
    for key in CURVE:
        assert getattr(s.sensor.params, key) == pytest.approx(TRUE[key], rel=0.15), key
    sensor = create_sensor(NAME, s.sensor.params)
    assert sensor.views(patches_scene(sensor))["depth_camera"].ir_curve.gamma == s.sensor.params.ir_gamma
    bad = write_spec(tmp_path / "b.yaml", {"sensor": {"name": NAME, "params_file": "nope.yaml"}})
    p = synth("validate", bad, check=False)
    assert p.returncode == 2 and "sensor.params_file" in p.stderr and "not found" in p.stderr
    other = write_spec(tmp_path / "o.yaml", {"sensor": {"name": "azure_kinect_wfov_binned",
                                                        "params_file": str(fitted / "out" / "params.yaml")}})
    p = synth("validate", other, check=False)
    assert p.returncode == 2 and "holds parameters of 'azure_kinect_nfov_unbinned'" in p.stderr


def test_real_wfov_frames_end_to_end(tmp_path):
    p = synth("sensor-fit", DATA / "wfov_board", "--sensor", "azure_kinect_wfov_binned", "--out", tmp_path / "o")
    assert "wrote" in p.stdout
    rep = json.loads((tmp_path / "o" / "report.json").read_text())
    real = rep["scenes"][0]["real"]
    # the real 512x512 frames: ~37 % valid (board at ~0.25 m inside the circle), validity rises over a few x of IR
    assert 0.2 < real["valid_fraction"] < 0.6
    assert 50 < real["threshold_ir"] < 250 and 0.05 < real["validity_spread"] < 1.0
    assert "saturation_lower_bound" in real
    # the board frames hold no shadow and no edge drop: those parameters are named as not identifiable
    why = rep["not_identifiable"]
    assert {"edge_gap_m", "edge_distance_exponent", "emitter_baseline_m", *CURVE} <= set(why)
    assert "not identifiable" in why["emitter_baseline_m"] and "not identifiable" in why["edge_gap_m"]
    # collect_color-0.png is a colour frame of the scene, but the calibration found beside the frames
    # (device_a) does not line it up with the IR: the registration check rejects it (best match ~8 px off)
    reg = rep["reflectivity_curve"]["scenes"][0]["registration"]
    assert max(map(abs, reg["best_shift_px"])) >= 4 and reg["best_correlation"] > reg["correlation"] + 0.3
    assert all("misregistered" in why[k] for k in CURVE) and not set(CURVE) & set(rep["fitted"])
    assert set(real["causes"]) == {"shadow", "edge", "low_ir", "saturated", "other"}
    assert (tmp_path / "o" / "edge_profile.png").stat().st_size > 5000
    # the IR scale comes from this capture (its 50 %-validity IR), not from another mode; the
    # threshold it is set by is then kept at default, with the reason
    assert "this capture's 50 %-validity IR" in rep["ir_scale"]["source"]
    assert rep["ir_scale"]["value"] == pytest.approx(real["threshold_ir"] / 0.58, rel=0.05)
    par = rep["parameters"]
    assert par["validity_threshold"]["verdict"] == "kept at default" and "IR scale" in par["validity_threshold"]["reason"]
    assert "validity_threshold" not in rep["fitted"]
    # noise at 1 m inside the published band (random error <= 17 mm), with its evidence; the two
    # frames are averages of several (README), so the temporal figure is well below a raw frame's
    s = par["sigma_1m_mm"]
    assert s["verdict"] == "fitted" and 0.05 < s["value"] <= 17.0 and s["pixels"] > 10000 and s["std_error"] < 0.1 * s["value"]
    # the closure check: the fitted model on the twin gives back every fitted statistic within 25 %
    c = rep["closure"]
    assert c["passed"] and {r["statistic"] for r in c["statistics"] if r["gates"]} >= {"noise_std_mm", "validity_spread"}
    assert all(r["relative_error"] <= 0.25 for r in c["statistics"] if r["gates"])
    params = yaml.safe_load((tmp_path / "o" / "params.yaml").read_text())["params"]
    create_sensor("azure_kinect_wfov_binned", **params)          # usable as is
    bad = synth("sensor-fit", DATA / "wfov_board", "--sensor", NAME, "--out", tmp_path / "x", check=False)
    assert bad.returncode == 2 and "choose the sensor of that depth mode" in bad.stderr


def test_real_wfov_frames_without_colour(tmp_path):
    """The same real frames without their colour image: the curve is named "no colour frames"."""
    cap = tmp_path / "board"
    cap.mkdir()
    for f in (DATA / "wfov_board").glob("*.png"):
        if "color" not in f.name:
            shutil.copy(f, cap / f.name)
    synth("sensor-fit", cap, "--sensor", "azure_kinect_wfov_binned", "--out", tmp_path / "o", "--no-plots",
          "--calibration", DATA / "device_a_calibration.json")
    rep = json.loads((tmp_path / "o" / "report.json").read_text())
    assert all(rep["not_identifiable"][k] == "no colour frames" for k in CURVE)
    assert not (tmp_path / "o" / "reflectivity_curve.png").exists()
    params = yaml.safe_load((tmp_path / "o" / "params.yaml").read_text())["params"]
    assert not set(CURVE) & set(params)
    # a colour image that is not 8-bit colour: one line naming the file, exit 2, nothing written
    cv2.imwrite(str(cap / "collect_color-0.png"), np.zeros((72, 128), np.uint16))
    p = synth("sensor-fit", cap, "--sensor", "azure_kinect_wfov_binned", "--out", tmp_path / "bad",
              "--calibration", DATA / "device_a_calibration.json", check=False)
    assert p.returncode == 2 and "collect_color-0.png: expected an 8-bit colour image" in p.stderr
    assert len(p.stderr.strip().splitlines()) == 1 and not (tmp_path / "bad").exists()


def test_spec_sets_the_curve(tmp_path):
    """`synth generate` with the curve set in the spec: with a curve dark at 850 nm (reflectivity
    <= 0.001) the objects (no reflectivity_ir of their own) return too little signal and lose their
    depth, while the spec's background reflectivity_ir still overrides the curve for the table,
    which keeps depth."""
    from synth.dataset import DTTDReader
    spec = write_spec(tmp_path / "dark.yaml", {
        "sensor": {"name": "azure_kinect_nfov_binned", "params": {"ir_floor": 0.0005, "ir_ceiling": 0.001}},
        "background": {"reflectivity_ir": {"table": 0.5}},
        "dataset": {"scenes": 1, "frames_per_scene": 1, "test_fraction": 0.0}})
    synth("generate", spec, "--out", tmp_path / "out", "--workers", "1", "--quiet")
    r = DTTDReader(tmp_path / "out")
    sc = next(iter(r.scenes()))
    fr = r.read(sc, next(iter(r.frames(sc))))
    objects = fr["label"] > 0
    assert objects.mean() > 0.02
    valid_obj, valid_bg = (fr["depth"][objects] > 0).mean(), (fr["depth"][~objects] > 0).mean()
    assert valid_obj < 0.03 and valid_bg > 0.2, (valid_obj, valid_bg)
    sensor = fr["meta"]["sensor"]            # in the depth camera: most pixels dropped for low signal
    cam = sensor["depth_camera"]
    assert sensor["depth_invalid_px"]["low_signal"] > 0.4 * cam["width"] * cam["height"]


def cut_holes(folder: Path, n: int = 40, seed: int = 3) -> float:
    """Cut ``n`` round holes (radius 3-15 px; depth and IR 0, as where the device returns nothing)
    into every frame of a capture folder, the way real frames hold holes next to valid surface;
    returns the share of pixels cut."""
    rng = np.random.default_rng(seed)
    depths = sorted(folder.glob("*_depth.png"))
    H, W = cv2.imread(str(depths[0]), cv2.IMREAD_UNCHANGED).shape
    yy, xx = np.mgrid[0:H, 0:W]
    hole = np.zeros((H, W), bool)
    for _ in range(n):
        cy, cx, r = rng.integers(0, H), rng.integers(0, W), rng.integers(3, 16)
        hole |= (yy - cy) ** 2 + (xx - cx) ** 2 < r * r
    for dp in depths:
        ip = dp.with_name(dp.name.replace("_depth", "_ir"))
        for p in (dp, ip):
            img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
            img[hole] = 0
            cv2.imwrite(str(p), img)
    return float(hole.mean())


@pytest.mark.slow
def test_single_frame_with_holes_keeps_the_noise(tmp_path):
    """One frame of depth steps at 0.5-2 m with 40 holes cut in (the real single-frame case: holes
    and edges beside valid surface): the noise comes from the valid pixels about robust local
    planes, away from holes and edges, corrected through the twin, so the fitted sigma_1m_mm and
    noise_correlation_px lie within 15 % of the truth; the verdicts carry their evidence, and
    the closure check compares the same single-frame statistic on real and simulated frames."""
    # the panels' signal is alike, so the noise's signal dependence cannot be read here: rendered with
    # the default noise_exponent, which the fit then keeps
    write_capture(tmp_path / "cap" / "steps", frames=1, scene=steps_scene,
                  params={"noise_exponent": create_sensor(NAME).tof.noise_exponent})
    assert 0.02 < cut_holes(tmp_path / "cap" / "steps") < 0.2
    p = synth("sensor-fit", tmp_path / "cap", "--sensor", NAME, "--out", tmp_path / "o", "--no-plots",
              "--ir-counts-per-unit", str(IR_COUNTS_PER_UNIT))
    assert p.returncode == 0
    rep = json.loads((tmp_path / "o" / "report.json").read_text())
    for key in ("sigma_1m_mm", "noise_correlation_px"):
        v = rep["parameters"][key]
        assert v["verdict"] == "fitted" and v["pixels"] > 10000 and 0 < v["std_error"] < 0.05 * v["value"], v
        assert v["value"] == pytest.approx(TRUE[key], rel=0.15), (key, v)
    assert rep["scenes"][0]["real"]["noise_method"].startswith("spatial")
    assert rep["scenes"][0]["fitted"]["frames"] == 1
    # the signal lies far above threshold and below saturation here: named, not fitted
    par = rep["parameters"]
    assert par["validity_threshold"]["verdict"] == "not identifiable" and "IR bins" in par["validity_threshold"]["reason"]
    assert par["saturation"]["verdict"] == "kept at default" and "lower bound" in par["saturation"]["reason"]
    assert not {"validity_threshold", "saturation"} & set(rep["fitted"])
    # the panels' signal is alike by design (reflectivity ~ z^2): the noise's signal dependence is named
    ne = par["noise_exponent"]
    assert ne["verdict"] == "not identifiable" and "in q" in ne["reason"] and "noise_exponent" not in rep["fitted"]
    c = rep["closure"]
    assert c["passed"] and {r["statistic"] for r in c["statistics"]} >= {"valid_fraction", "noise_std_mm"}


@pytest.mark.slow
def test_closure_failure_exits_3(tmp_path):
    """Two scenes whose noise differs 2x (no single sigma_1m_mm reproduces both): the fit writes its
    files, the closure check fails, and the command exits 3 with one line naming the worst
    statistic."""
    write_capture(tmp_path / "cap" / "a", frames=3, scene=steps_scene)
    write_capture(tmp_path / "cap" / "b", frames=3, scene=steps_scene, params={"sigma_1m_mm": 4 * TRUE["sigma_1m_mm"]})
    p = synth("sensor-fit", tmp_path / "cap", "--sensor", NAME, "--out", tmp_path / "o", "--no-plots",
              "--ir-counts-per-unit", str(IR_COUNTS_PER_UNIT), check=False)
    assert p.returncode == 3, p.stderr
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and "closure fails" in lines[0] and "noise_std_mm" in lines[0], lines
    rep = json.loads((tmp_path / "o" / "report.json").read_text())
    assert not rep["closure"]["passed"] and rep["closure"]["worst"]["statistic"] == "noise_std_mm"
    assert (tmp_path / "o" / "params.yaml").exists()


def test_params_file_outside_the_envelope_is_refused(tmp_path):
    """A params file whose saturation lies below the signal of a 95 % plane at 1 m (no valid depth on
    the sensor's own calibration target) is refused by validate and generate, naming the file and
    the field; ``params_file_unchecked: true`` is the explicit override. An in-envelope file passes."""
    bad = tmp_path / "bad.yaml"
    G = create_sensor(NAME).tof.gain
    bad.write_text(yaml.safe_dump({"name": NAME, "params": {"saturation": round(0.7 * G, 2)}}))
    spec = write_spec(tmp_path / "s.yaml", {"sensor": {"name": NAME, "params_file": str(bad)}})
    for cmd in (("validate", spec), ("generate", spec, "--out", tmp_path / "out", "--workers", "1", "--quiet")):
        p = synth(*cmd, check=False)
        lines = p.stderr.strip().splitlines()
        assert p.returncode == 2 and len(lines) == 1, (cmd, p.stderr)
        assert "sensor.params_file bad.yaml: params.saturation" in lines[0] and "95 % plane at 1 m" in lines[0]
    assert not (tmp_path / "out").exists() or not any((tmp_path / "out").rglob("*.png"))
    ok = write_spec(tmp_path / "o.yaml", {"sensor": {"name": NAME, "params_file": str(bad),
                                                     "params_file_unchecked": True}})
    assert synth("validate", ok, check=False).returncode == 0
    good = tmp_path / "good.yaml"
    good.write_text(yaml.safe_dump({"name": NAME, "params": {"saturation": round(3 * G, 2), "sigma_1m_mm": 1.2}}))
    assert synth("validate", write_spec(tmp_path / "g.yaml", {"sensor": {"name": NAME, "params_file": str(good)}}),
                 check=False).returncode == 0


@pytest.mark.slow
def test_colour_unlike_the_ir_is_not_used(tmp_path):
    """The patches capture with its colour frames mirrored left-right: the colour no longer follows
    the IR reflectivity (the albedo order runs against it), the registration check names it and
    the curve keeps its defaults, each named with the reason."""
    cap = tmp_path / "cap" / "patches"
    write_capture(cap, frames=2, scene=patches_scene, colour=True)
    for f in cap.glob("*_color.png"):
        cv2.imwrite(str(f), cv2.imread(str(f))[:, ::-1].copy())
    synth("sensor-fit", tmp_path / "cap", "--sensor", NAME, "--out", tmp_path / "o", "--no-plots",
          "--colour-gamma", "2", "--ir-counts-per-unit", str(IR_COUNTS_PER_UNIT), check=False)
    rep = json.loads((tmp_path / "o" / "report.json").read_text())
    reg = rep["reflectivity_curve"]["scenes"][0]["registration"]
    assert reg["correlation"] < 0.5, reg
    for k in CURVE:
        v = rep["parameters"][k]
        assert v["verdict"] == "not identifiable" and ("correlate only" in v["reason"] or "misregistered" in v["reason"])
    assert not set(CURVE) & set(rep["fitted"])
