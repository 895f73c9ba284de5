"""`synth sensor-fit`: frames rendered by the model itself with known non-default parameters are
fitted back within 15 % on each fitted parameter; the real WFOV frames run end to end; the
fitted params.yaml is usable in a spec (`sensor: {name, params_file}`)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from conftest import synth, write_spec
from synth.render import create_renderer
from synth.scene import Material, Surface
from synth.sensors import create_sensor
from synth.sensors.fit import IR_COUNTS_PER_UNIT
from synth.sensors.report import _scene, colour_camera

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "azure_kinect"
if not DATA.is_dir():
    DATA = Path("/work/shared/data/azure_kinect")
NAME = "azure_kinect_nfov_unbinned"
TRUE = {"sigma_1m_mm": 1.6, "noise_correlation_px": 1.8, "validity_threshold": 0.9, "validity_spread": 0.5,
        "saturation": 150.0, "edge_gap_m": 0.3, "edge_distance_exponent": 1.0, "emitter_baseline_m": 0.02}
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


def write_capture(folder: Path, frames: int = 8, scene=strips_scene):
    folder.mkdir(parents=True)
    s = create_sensor(NAME, **TRUE)
    r = create_renderer("raster")
    try:
        view = s.render_view(scene(s), r)
    finally:
        r.close()
    for i in range(frames):
        t = s.noisy_depth(view, np.random.default_rng([7, i]))
        cv2.imwrite(str(folder / f"frame{i:02d}_depth.png"), np.rint(t.depth_m * 1000).astype(np.uint16))
        ir = np.clip(np.where(view.Z > 0, t.amplitude, 0) * IR_COUNTS_PER_UNIT, 0, 65535)
        cv2.imwrite(str(folder / f"frame{i:02d}_ir.png"), np.rint(ir).astype(np.uint16))
    shutil.copy(DATA / "device_a_calibration.json", folder / "calibration.json")


@pytest.fixture(scope="module")
def fitted(tmp_path_factory):
    d = tmp_path_factory.mktemp("fit")
    write_capture(d / "captures" / "strips")
    write_capture(d / "captures" / "steps", scene=steps_scene)
    synth("sensor-fit", d / "captures", "--sensor", NAME, "--out", d / "out")
    return d


def test_model_frames_fit_back_within_15_percent(fitted):
    params = yaml.safe_load((fitted / "out" / "params.yaml").read_text())
    assert params["name"] == NAME
    got = params["params"]
    for key, true in TRUE.items():
        assert got[key] == pytest.approx(true, rel=0.15), (key, got[key], true)
    rep = json.loads((fitted / "out" / "report.json").read_text())
    assert set(TRUE) <= set(rep["fitted"]) and set(rep["not_identifiable"]) == {"IR reflectivity curve"}
    sc = next(s for s in rep["scenes"] if s["name"].startswith("strips"))
    assert sc["real"]["frames"] == 8
    # sim vs real: the fitted model reproduces the real statistics, the default one does not
    for key in ("valid_fraction", "sigma_1m_mm", "noise_correlation_px"):
        real, fit, dflt = sc["real"][key], sc["fitted"][key], sc["default"][key]
        assert abs(fit - real) < 0.15 * real and abs(dflt - real) > abs(fit - real), (key, real, fit, dflt)
    # the steps scene: the shadow prediction lies on the unlit pixels; the edge profile of the fitted
    # model follows the real one at the edge, the default's does not
    st = next(s for s in rep["scenes"] if s["name"].startswith("steps"))
    assert rep["edge_and_shadow"]["shadow"][0]["shadow_iou"] > 0.6
    real, fit, dflt = (st[k]["edge_profile"]["invalid"][:2] for k in ("real", "fitted", "default"))
    err = lambda a: sum(abs(x - y) for x, y in zip(a, real))
    assert err(fit) < 0.06 and err(dflt) > 2 * err(fit), (real, fit, dflt)
    assert st["real"]["causes"]["shadow"] > 0.01 and st["real"]["causes"]["edge"] > 0.005
    for png in ("scene0_depth_and_masks.png", "validity_and_noise.png", "edge_profile.png", "invalid_causes.png"):
        assert (fitted / "out" / png).stat().st_size > 5000


def test_params_file_in_a_spec(fitted, tmp_path):
    from synth.spec.load import load_spec
    spec = write_spec(tmp_path / "s.yaml", {"sensor": {"name": NAME, "params_file": str(fitted / "out" / "params.yaml"),
                                                      "params": {"bias_mm": 2.0}}})
    s = load_spec(spec)
    assert s.sensor.params.sigma_1m_mm == pytest.approx(1.6, rel=0.15) and s.sensor.params.bias_mm == 2.0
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
    assert {"edge_gap_m", "edge_distance_exponent", "emitter_baseline_m", "IR reflectivity curve"} <= set(why)
    assert "not identifiable" in why["emitter_baseline_m"] and "not identifiable" in why["edge_gap_m"]
    assert set(real["causes"]) == {"shadow", "edge", "low_ir", "saturated", "other"}
    assert (tmp_path / "o" / "edge_profile.png").stat().st_size > 5000
    params = yaml.safe_load((tmp_path / "o" / "params.yaml").read_text())["params"]
    create_sensor("azure_kinect_wfov_binned", **params)          # usable as is
    bad = synth("sensor-fit", DATA / "wfov_board", "--sensor", NAME, "--out", tmp_path / "x", check=False)
    assert bad.returncode == 2 and "choose the sensor of that depth mode" in bad.stderr
