"""The Blender (Cycles) backend: same ground truth as the raster backend, real CLI end to end.

bpy holds one scene per process, so the module shares one warm renderer. Small resolution and
few samples keep this to about a minute on a 2-core CPU.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("bpy")

from synth.assets import AssetLibrary  # noqa: E402
from synth.geometry import make_transform  # noqa: E402
from synth.render.base import create_renderer  # noqa: E402
from synth.sampling.frame import FrameSampler  # noqa: E402
from synth.scene import Environment, FrameScene, Light, Pass, Surface  # noqa: E402
from synth.camera import CameraModel  # noqa: E402
from synth.spec.schema import Spec  # noqa: E402

pytestmark = pytest.mark.slow      # Cycles renders: not in the everyday `-m "not slow"` set

REPO = Path(__file__).resolve().parents[1]
SPEC = {
    "dataset": {"name": "bltest", "scenes": 2, "frames_per_scene": 2, "seed": 11},
    "camera": {"resolution": [320, 180]},
    "render": {"blender": {"samples": 2}},
}


@pytest.fixture(scope="module")
def spec():
    return Spec.model_validate(SPEC)


@pytest.fixture(scope="module")
def renderers(spec):
    kw = dict(settings=spec.render, znear=spec.camera.znear, zfar=spec.camera.zfar)
    raster = create_renderer("raster", **kw)
    blender = create_renderer("blender", **kw)
    yield raster, blender
    blender.close()
    raster.close()


def _iou(a, b):
    u = (a | b).sum()
    return 1.0 if u == 0 else (a & b).sum() / u


@pytest.mark.parametrize("s,f,shaded", [(0, 0, True), (1, 1, False)])
def test_ground_truth_matches_raster(spec, renderers, s, f, shaded):
    """Labels, depth, amodal masks (and normals/IR) agree with the raster backend on one FrameScene.
    ``shaded``: the truth render keeps the materials (IR AOV), else it runs under an override."""
    raster, blender = renderers
    sampler = FrameSampler(spec, AssetLibrary.load(), "bltest")
    scene = sampler.frame(s, f)
    cam = sampler.camera
    passes = frozenset({Pass.RGB, Pass.AMODAL, Pass.NORMALS, Pass.IR} if shaded else {Pass.RGB, Pass.AMODAL})
    a = raster.render(scene, cam, passes=frozenset({Pass.RGB, Pass.AMODAL, Pass.NORMALS, Pass.IR}))
    b = blender.render(scene, cam, passes=passes)
    assert b.rgb.shape == (cam.height, cam.width, 3) and b.rgb.dtype == np.uint8
    assert b.depth.dtype == np.float32 and b.ids.dtype == np.uint16
    assert set(np.unique(b.ids)) <= {0} | {o.instance_id for o in scene.objects}
    for o in scene.objects:
        ma, mb = a.ids == o.instance_id, b.ids == o.instance_id
        if ma.sum() + mb.sum() > 0:
            assert _iou(ma, mb) >= 0.98, (o.name, ma.sum(), mb.sum())
        am, bm = a.amodal[o.instance_id] > 0, b.amodal[o.instance_id] > 0
        assert _iou(am, bm) >= 0.98, ("amodal", o.name)
        assert not (mb & ~bm).any()                      # visible part lies inside the amodal mask
    both = (a.depth > 0) & (b.depth > 0)
    assert both.sum() > 0.5 * both.size
    assert (np.abs(a.depth - b.depth)[both] < 1e-3).mean() >= 0.99
    assert ((a.depth > 0) != (b.depth > 0)).mean() < 0.01
    if shaded:
        dots = (a.normals * b.normals).sum(-1)[both]
        assert np.median(dots) > 0.99
        assert np.all(b.ir[b.depth == 0] == 0) and 0.0 < b.ir[both].mean() < 1.0
        assert np.median(np.abs(a.ir - b.ir)[both]) < 0.08     # gamma 2 (raster) vs 2.2 (here)
    else:
        assert b.normals is None and b.ir is None
        # the raw object-index pass holds exact integers, also on silhouette edges
        from synth.render.blender_readback import _channel
        blender._set_mode("truth")
        raw = _channel(blender._render_file(blender._out_gt, 1), "index", None)
        assert np.array_equal(raw, np.rint(raw))
        edges = (np.abs(np.diff(b.ids.astype(int), axis=1)) > 0).sum()
        assert edges > 0
    # roughly the raster look: mean brightness within 25 %
    assert abs(b.rgb.mean() - a.rgb.mean()) < 0.25 * a.rgb.mean()


def test_planar_depth_and_intrinsics(renderers):
    """Z pass is camera Z (not ray length) on a tilted plane; principal point and fx != fy honoured."""
    _, blender = renderers
    cam = CameraModel(160, 120, 150.0, 140.0, 70.3, 66.8)
    # a plane through (0, 0, 1.5) (camera frame = world here) tilted 30 degrees about x
    ang = np.radians(30)
    R = np.array([[1, 0, 0], [0, np.cos(ang), -np.sin(ang)], [0, np.sin(ang), np.cos(ang)]]) @ np.diag([1, -1, -1])
    plane = Surface("wall_0", make_transform(R, [0.0, 0.0, 1.5]), (6.0, 6.0), None)
    scene = FrameScene(0, 0, 0, cam, np.eye(4), (), (plane,), (Light((0, 0, 1), (1, 1, 1), 1.0),),
                       Environment(None))
    out = blender.render(scene, cam)
    u, v = np.meshgrid(np.arange(cam.width), np.arange(cam.height))
    x, y = (u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy
    n = R[:, 2]
    z = 1.5 * n[2] / (n[0] * x + n[1] * y + n[2])       # ray-plane intersection, camera Z
    assert (out.depth > 0).all()
    assert np.abs(out.depth - z).max() < 1e-4
    assert (out.ids == 0).all()


def test_ir_curve_of_the_view(renderers):
    """The IR AOV applies the curve it is handed (a sensor's View.ir_curve) to the visible albedo
    (Cycles linearises with gamma 2.2, raster with 2), and a material's reflectivity_ir overrides it."""
    from synth.scene import IRCurve, Material
    raster, blender = renderers
    cam = CameraModel(96, 64, 80.0, 80.0, 47.5, 31.5)
    walls = tuple(Surface(f"wall_{i}", make_transform(np.diag([1.0, -1.0, -1.0]), [-0.5 + 0.5 * i, 0.0, 1.0]),
                          (0.5, 1.0), None, material=Material(specular=0.0, value_scale=vs, reflectivity_ir=rir))
                  for i, (vs, rir) in enumerate(((1.0, None), (0.5, None), (1.0, 0.42))))
    scene = FrameScene(0, 0, 0, cam, np.eye(4), (), walls, (Light((0, 0, 1), (1, 1, 1), 1.0),), Environment(None))
    for curve in (IRCurve(), IRCurve(0.1, 0.6, 1.0)):
        for r, gamma in ((raster, 2.0), (blender, 2.2)):
            ir = r.render(scene, cam, passes=frozenset({Pass.IR}), ir_curve=curve).ir
            got = [float(np.median(ir[:, c])) for c in (19, 48, 77)]
            want = [curve((0.6 * vs) ** gamma) for vs in (1.0, 0.5)] + [0.42]
            assert np.allclose(got, want, atol=2e-3), (r.name, curve, got, want)


def test_warm_worker_reuses_data(spec, renderers):
    """Scenes come and go; Blender's datablock counts stay bounded (no orphan growth)."""
    _, blender = renderers
    import bpy
    sampler = FrameSampler(spec, AssetLibrary.load(), "bltest")
    counts = []
    for k in range(6):
        blender.render(sampler.frame(k % 2, k % 2), sampler.camera)
        counts.append((len(bpy.data.meshes), len(bpy.data.images), len(bpy.data.materials),
                       len(bpy.data.objects)))
    assert counts[-1] == counts[1], counts


def test_mesh_cache_evicts_with_its_images(spec, renderers, monkeypatch):
    import bpy

    import synth.render.blender_scene as mod
    _, blender = renderers
    monkeypatch.setattr(mod, "MAX_MESHES", 1)
    sampler = FrameSampler(spec, AssetLibrary.load(), "bltest")
    for s in (0, 1, 0):
        scene = sampler.frame(s, 0)
        out = blender.render(scene, sampler.camera)
        assert len(blender._meshes) == len(scene.objects)
        textures = [im for im in bpy.data.images if im.name.startswith("tex_")]
        assert len(textures) == len(blender._meshes)
        assert {o.instance_id for o in scene.objects} == set(np.unique(out.ids)) - {0}


def test_cli_generate_end_to_end(tmp_path):
    spec_path = tmp_path / "spec.json"
    spec_path.write_text(json.dumps(SPEC))
    out = tmp_path / "ds"
    exe = Path(sys.executable).with_name("synth")
    cmd = [str(exe) if exe.exists() else "synth", "generate", str(spec_path), "--out", str(out),
           "--backend", "blender", "--frames", "2", "--workers", "1", "--quiet"]
    r = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    assert r.stderr.count("blender backend") == 1          # device line, once per worker
    import cv2
    labels = sorted(out.glob("data/*/data/*_label.png"))
    depths = sorted(out.glob("data/*/data/*_depth.png"))
    colours = sorted(out.glob("data/*/data/*_color.jpg"))
    assert len(labels) == len(depths) == len(colours) == 2
    lab = cv2.imread(str(labels[0]), cv2.IMREAD_UNCHANGED)
    dep = cv2.imread(str(depths[0]), cv2.IMREAD_UNCHANGED)
    assert lab.shape[:2] == (180, 320) and dep.shape[:2] == (180, 320)
    assert lab.max() > 0 and dep.max() > 0
