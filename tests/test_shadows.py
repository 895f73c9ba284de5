"""The raster backend's shadows and ambient occlusion (render.shadows, render.ambient_occlusion)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from conftest import merge
from synth.assets import AssetLibrary
from synth.geometry import invert
from synth.render import create_renderer
from synth.sampling.frame import FrameSampler
from synth.spec import parse_spec

# one box on a plain grey table, one light 40 degrees up, no walls, a uniform sky
PLAIN = {
    "version": 1,
    "dataset": {"name": "plain", "scenes": 6, "frames_per_scene": 1, "seed": 3},
    "camera": {"preset": "azure_kinect_720p", "resolution": [320, 180], "distortion": []},
    "sensor": "ideal",
    "objects": [{"assets": ["cheez-it_box"], "count": 1}],
    "placement": {"mode": "tabletop", "spread": 0.05},
    "camera_motion": {"mode": "random_views", "distance": [0.6, 0.7], "elevation_deg": [60, 75]},
    "background": {"table": {"size_x": 1.2, "size_y": 0.8}, "walls_probability": 0.0,
                   "environment": "none"},
    "lighting": {"count": 1, "intensity": 0.9, "ambient": 0.3, "elevation_deg": 40, "kelvin": 5500},
}


def plain_spec(tmp_path, over: dict):
    (tmp_path / "grey").mkdir(exist_ok=True)
    cv2.imwrite(str(tmp_path / "grey" / "grey.png"), np.full((16, 16, 3), 150, np.uint8))
    return parse_spec(merge(merge(PLAIN, {"background": {"textures": [str(tmp_path / "grey")]}}), over), "p.yaml")


def renders(spec, scene_index: int):
    sampler = FrameSampler(spec, AssetLibrary.load(), "p.yaml")
    r = create_renderer("raster", settings=spec.render)
    fr = sampler.frame(scene_index, 0)
    out = r.render(fr, sampler.camera)
    r.close()
    return fr, sampler.camera, out


def expected_shadow(fr, camera, lib_mesh) -> np.ndarray:
    """The box's shadow on the table, by geometry: its triangles projected along the light onto
    the table plane, then into the camera (a mask of the image)."""
    L = np.asarray(fr.lights[0].direction)
    table = next(s for s in fr.surfaces if s.name == "table")
    h = table.T_world_surface[2, 3]
    o = fr.objects[0]
    V = lib_mesh.vertices.astype(float) * o.scale @ o.T_world_obj[:3, :3].T + o.T_world_obj[:3, 3]
    Vt = V - L[None] * ((V[:, 2] - h) / L[2])[:, None]
    T = invert(fr.T_world_cam)
    pc = Vt @ T[:3, :3].T + T[:3, 3]
    uv = pc[:, :2] / pc[:, 2:3] * [camera.fx, camera.fy] + [camera.cx, camera.cy]
    mask = np.zeros((camera.height, camera.width), np.uint8)
    pts = np.round(uv[lib_mesh.faces] * 16).astype(np.int32)
    for tri in pts:                     # one at a time: fillPoly's contours would cancel where they overlap
        cv2.fillConvexPoly(mask, tri, 1, lineType=cv2.LINE_8, shift=4)
    return mask > 0


def table_top(fr, camera, depth: np.ndarray) -> np.ndarray:
    """The pixels that see the table top (world z = 0), not the floor past its edge."""
    v, u = np.mgrid[0:camera.height, 0:camera.width]
    z_w = (fr.T_world_cam[2, 0] * (u - camera.cx) / camera.fx + fr.T_world_cam[2, 1] * (v - camera.cy) / camera.fy
           + fr.T_world_cam[2, 2]) * depth + fr.T_world_cam[2, 3]
    return (depth > 0) & (np.abs(z_w) < 1e-3)


def test_cast_shadow_falls_where_the_geometry_puts_it(tmp_path):
    """With shadows on (and AO off), the table darkens exactly inside the box's shadow polygon
    (projected along the light): IoU >= 0.85 against the geometric mask, the depth and label
    images byte-identical to the render without shadows."""
    from synth.assets.mesh import load_mesh
    on = plain_spec(tmp_path, {"render": {"shadows": True, "ambient_occlusion": False}})
    off = plain_spec(tmp_path, {"render": {"shadows": False, "ambient_occlusion": False}})
    checked = 0
    for s in range(6):
        fr, cam, a = renders(on, s)
        _, _, b = renders(off, s)
        assert np.array_equal(a.depth, b.depth) and np.array_equal(a.ids, b.ids)
        table = (a.ids == 0) & table_top(fr, cam, a.depth)
        want = expected_shadow(fr, cam, load_mesh(fr.objects[0].mesh_path)) & table
        if want.sum() < 150:            # the shadow hides behind the box from this view
            continue
        la = a.rgb.astype(float).mean(-1)
        lb = b.rgb.astype(float).mean(-1)
        dark = table & (la < 0.85 * lb)
        iou = (dark & want).sum() / (dark | want).sum()
        assert iou >= 0.85, (s, iou)
        # deep inside the shadow, only the ambient light is left: ~the ambient share of the sky
        core = cv2.erode(want.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
        ratio = (la[core] / lb[core]) ** 2
        assert np.median(ratio) < 0.5
        checked += 1
    assert checked >= 2


def test_ambient_occlusion_darkens_contacts_only(tmp_path):
    """AO (shadows off) darkens the table beside the box and leaves it unchanged (within one
    level of rounding) beyond the AO radius; geometry and labels untouched."""
    on = plain_spec(tmp_path, {"render": {"shadows": False, "ambient_occlusion": True}})
    off = plain_spec(tmp_path, {"render": {"shadows": False, "ambient_occlusion": False}})
    fr, cam, a = renders(on, 0)
    _, _, b = renders(off, 0)
    assert np.array_equal(a.depth, b.depth) and np.array_equal(a.ids, b.ids)
    obj = (a.ids > 0).astype(np.uint8)
    table = (a.ids == 0) & (a.depth > 0)
    near = (cv2.dilate(obj, np.ones((7, 7), np.uint8)) > 0) & table
    from synth.render.raster import AO_RADIUS_M
    reach = int(np.ceil(AO_RADIUS_M * cam.fx / a.depth[a.ids > 0].min())) + 4      # the AO radius, in pixels
    far = (cv2.dilate(obj, np.ones((2 * reach + 1, 2 * reach + 1), np.uint8)) == 0) & table
    la, lb = a.rgb.astype(float).mean(-1), b.rgb.astype(float).mean(-1)
    assert np.abs(a.rgb.astype(int) - b.rgb.astype(int))[far].max() <= 1
    # linear light: the ambient share (~1/4 of the table's light here) loses a good part of itself
    assert ((la[near] / lb[near]) ** 2).mean() < 0.975


@pytest.mark.parametrize("flag, default", [("shadows", False), ("ambient_occlusion", True), ("ibl", False)])
def test_switch_defaults(flag, default):
    """On by default only what keeps the raster throughput (BENCHMARKS.md, "Photorealism")."""
    spec = parse_spec(PLAIN, "p.yaml")
    assert getattr(spec.render, flag) is default


def test_effects_leave_no_state_behind():
    """A frame rendered again after others, with shadows and AO on, is the same bytes - colour and
    amodal masks (a viewport set while the wrong framebuffer was bound once emptied the masks of
    every frame after the first)."""
    from conftest import SMALL
    from synth.scene import Pass
    spec = parse_spec(merge(SMALL, {"camera": {"distortion": []},
                                    "render": {"shadows": True, "ambient_occlusion": True, "ibl": True}}), "t.yaml")
    sampler = FrameSampler(spec, AssetLibrary.load(), "t.yaml")
    r = create_renderer("raster", settings=spec.render)
    passes = frozenset({Pass.RGB, Pass.AMODAL})
    first = r.render(sampler.frame(1, 2), sampler.camera, passes=passes)
    r.render(sampler.frame(0, 0), sampler.camera, passes=passes)
    again = r.render(sampler.frame(1, 2), sampler.camera, passes=passes)
    r.close()
    assert np.array_equal(first.rgb, again.rgb)
    assert first.amodal.keys() == again.amodal.keys()
    assert all(np.array_equal(first.amodal[k], again.amodal[k]) and first.amodal[k].any() for k in first.amodal)


def env_spec(tmp_path, image: np.ndarray, ibl: bool):
    cv2.imwrite(str(tmp_path / "env.png"), image[:, :, ::-1])
    return plain_spec(tmp_path, {"render": {"ibl": ibl, "shadows": False, "ambient_occlusion": False},
                                 "background": {"environment": [str(tmp_path / "env.png")]},
                                 "lighting": {"intensity": 0.0, "ambient": 1.0}})


def test_ibl_of_a_uniform_map_is_the_flat_ambient(tmp_path):
    """render.ibl: a uniform environment map gives every normal the same irradiance, the flat
    ambient of the map's mean colour that render.ibl=false uses (within one level of rounding)."""
    img = np.full((64, 128, 3), (120, 140, 160), np.uint8)
    _, _, a = renders(env_spec(tmp_path, img, True), 0)
    _, _, b = renders(env_spec(tmp_path, img, False), 0)
    assert np.abs(a.rgb.astype(int) - b.rgb.astype(int)).max() <= 1


def test_ibl_takes_the_colour_of_the_sky_above(tmp_path):
    """A map blue above the horizon and orange below: with IBL the table top (normal up) is lit
    blue - its blue/red ratio far above the flat ambient's, which mixes both halves."""
    img = np.zeros((64, 128, 3), np.uint8)
    img[:32] = (60, 90, 230)
    img[32:] = (230, 120, 40)
    fr, cam, a = renders(env_spec(tmp_path, img, True), 0)
    _, _, b = renders(env_spec(tmp_path, img, False), 0)
    top = (a.ids == 0) & table_top(fr, cam, a.depth)
    ratio = lambda im: im[top][:, 2].astype(float).mean() / max(im[top][:, 0].astype(float).mean(), 1)  # noqa: E731
    assert ratio(a.rgb) > 1.5 * ratio(b.rgb)
    assert ratio(a.rgb) > 1.5
