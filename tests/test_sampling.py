"""Placement, camera motion, lights and seeding, asserted in metres and degrees."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from conftest import SMALL, merge
from synth.assets import AssetLibrary
from synth.geometry import invert, random_rotation
from synth.sampling.frame import FrameSampler
from synth.sampling.lights import PRESETS
from synth.sampling.placement import collides
from synth.spec import parse_spec

LIB = AssetLibrary.load()


def sampler(over):
    return FrameSampler(parse_spec(merge(SMALL, over), "t.yaml"), LIB, "t.yaml")


def meshes():
    out = {}
    for a in LIB:
        m = trimesh.load(a.mesh_path, force="mesh", process=False)
        out[a.id] = trimesh.Trimesh(m.vertices, m.faces, process=True)
    return out


MESHES = meshes()


def world_vertices(o):
    V = MESHES[o.class_id].vertices * o.scale
    return V @ o.T_world_obj[:3, :3].T + o.T_world_obj[:3, 3]


def no_interpenetration(objs) -> bool:
    """No vertex of one model lies inside another (exact, on the real meshes)."""
    for a in objs:
        for b in objs:
            if a is b:
                continue
            p = world_vertices(a)
            Tb = invert(b.T_world_obj)
            local = (p @ Tb[:3, :3].T + Tb[:3, 3]) / b.scale
            if MESHES[b.class_id].contains(local).any():
                return False
    return True


def test_tabletop_rests_on_the_table_collision_free():
    s = sampler({"dataset": {"scenes": 12}, "objects": [{"assets": "all", "count": [4, 6]}],
                 "placement": {"mode": "tabletop", "spread": 0.2}})
    n = 0
    for sc in range(12):
        fr = s.frame(sc, 0)
        assert len(fr.objects) >= 3
        table = next(x for x in fr.surfaces if x.name == "table")
        for o in fr.objects:
            V = world_vertices(o)
            assert abs(V[:, 2].min()) < 1e-3                 # resting on z = 0, not hovering or sunk
            assert (np.abs(V[:, :2]) <= np.array(table.size) / 2).all()
            n += 1
        for i, a in enumerate(fr.objects):
            for b in fr.objects[i + 1:]:
                assert not collides(LIB.resolve(a.class_id, "x"), a.T_world_obj, LIB.resolve(b.class_id, "x"),
                                    b.T_world_obj, 0.0)
        assert no_interpenetration(fr.objects)
        # the assortment is static over the scene
        fr2 = s.frame(sc, 2)
        assert all(np.array_equal(a.T_world_obj, b.T_world_obj) for a, b in zip(fr.objects, fr2.objects))
    assert n >= 40


@pytest.mark.parametrize("kind", ["single", "apart", "cluttered"])
def test_free_mode_mixes(kind):
    mix = {"single": 0.0, "apart": 0.0, "cluttered": 0.0, kind: 1.0}
    s = sampler({"dataset": {"scenes": 1, "frames_per_scene": 25}, "objects": [{"assets": "all", "count": [3, 4]}],
                 "placement": {"mode": "free", "mix": mix, "volume": {"center": [0, 0, 0.7], "extent": [0.3, 0.3, 0.3]}},
                 "camera_motion": {"mode": "fixed"}})
    gaps = []
    for f in range(25):
        fr = s.frame(0, f)
        if kind == "single":
            assert len(fr.objects) == 1
        else:
            assert len(fr.objects) >= 2
        T_cw = invert(fr.T_world_cam)
        for o in fr.objects:
            t = (T_cw @ o.T_world_obj)[:3, 3]
            assert np.all(np.abs(t - [0, 0, 0.7]) <= 0.3 + 1e-9)   # DTTD's volume, camera frame
        assert no_interpenetration(fr.objects)
        c = [o.T_world_obj[:3, 3] for o in fr.objects]
        if len(c) > 1:
            gaps.append(min(np.linalg.norm(a - b) for i, a in enumerate(c) for b in c[i + 1:]))
    if kind == "cluttered":
        assert np.median(gaps) < 0.2          # objects touch or nearly so
    if kind == "apart":
        assert np.median(gaps) > 0.2


def test_uniform_rotations():
    rng = np.random.default_rng(0)
    R = np.stack([random_rotation(rng) for _ in range(20000)])
    assert np.abs(R.mean(0)).max() < 0.02                     # Haar: E[R] = 0
    angle = np.degrees(np.arccos(np.clip((np.trace(R, axis1=1, axis2=2) - 1) / 2, -1, 1)))
    # the angle density of a uniform rotation is (1 - cos t) / pi: mean 90 + 2/pi rad
    assert abs(angle.mean() - (90 + np.degrees(2 / np.pi))) < 1.0


def test_random_views_on_the_shell():
    s = sampler({"dataset": {"scenes": 3, "frames_per_scene": 20},
                 "camera_motion": {"mode": "random_views", "distance": [0.7, 1.5], "elevation_deg": [20, 50],
                                   "roll_deg": [-10, 10], "look_jitter": 0.0}})
    for sc in range(3):
        target = s.scene(sc).target
        for f in range(20):
            T = s.frame(sc, f).T_world_cam
            eye, z = T[:3, 3], T[:3, 2]
            d = np.linalg.norm(target - eye)
            assert 0.7 - 1e-9 <= d <= 1.5 + 1e-9
            el = np.degrees(np.arcsin((eye - target)[2] / d))
            assert 20 - 1e-6 <= el <= 50 + 1e-6
            assert np.allclose(z, (target - eye) / d, atol=1e-9)   # looks at the assortment
            roll = np.degrees(np.arcsin(np.clip(T[2, 0] / np.cos(np.radians(el)), -1, 1)))  # image x vs horizon
            assert abs(roll) <= 10 + 1e-6


def test_orbit_is_a_smooth_half_circle():
    s = sampler({"dataset": {"scenes": 2, "frames_per_scene": 30},
                 "camera_motion": {"mode": "orbit", "distance": [1.0, 1.0], "height": [0.5, 0.5], "sweep_deg": 180}})
    target = s.scene(1).target
    eyes = np.array([s.frame(1, f).T_world_cam[:3, 3] for f in range(30)])
    rel = eyes - target
    assert np.allclose(np.linalg.norm(rel, axis=1), 1.0) and np.allclose(rel[:, 2], 0.5)
    az = np.unwrap(np.arctan2(rel[:, 1], rel[:, 0]))
    assert np.degrees(abs(az[-1] - az[0])) == pytest.approx(180, abs=1e-6)
    assert np.allclose(np.diff(az), np.diff(az)[0])          # constant angular step


def test_seeding_independent_of_order_and_other_frames():
    a = sampler({"dataset": {"scenes": 5, "frames_per_scene": 4}})
    b = sampler({"dataset": {"scenes": 50, "frames_per_scene": 4}})  # more scenes: same frames
    late = a.frame(4, 3)
    for sc in range(5):
        for f in range(4):
            a.frame(sc, f)
    again = a.frame(4, 3)
    other = b.frame(4, 3)
    for x in (again, other):
        assert np.array_equal(late.T_world_cam, x.T_world_cam)
        assert [o.class_id for o in late.objects] == [o.class_id for o in x.objects]
        assert all(np.array_equal(p.T_world_obj, q.T_world_obj) for p, q in zip(late.objects, x.objects))
    c = sampler({"dataset": {"scenes": 5, "frames_per_scene": 4, "seed": 12}})
    assert not np.array_equal(c.frame(4, 3).T_world_cam, late.T_world_cam)


def test_lighting_presets_order():
    means = {}
    for p in ("normal", "dim", "dark"):
        s = sampler({"dataset": {"scenes": 30}, "lighting": {"preset": p}})
        irr = [sum(L.intensity * np.sqrt(len(s.scene(i).lights)) for L in s.scene(i).lights) for i in range(30)]
        means[p] = np.mean(irr)
        amb = [s.scene(i).environment.ambient for i in range(30)]
        assert min(amb) >= PRESETS[p]["ambient"][0] and max(amb) <= PRESETS[p]["ambient"][1]
    assert means["normal"] > 2 * means["dim"] > 2 * means["dark"]


def test_user_asset_folder_obj_glb_ply(tmp_path):
    box = trimesh.creation.box((0.05, 0.08, 0.12))
    box.export(tmp_path / "userbox.ply")
    cyl = trimesh.creation.cylinder(0.03, 0.1, sections=24)
    cyl.export(tmp_path / "usercan.glb")
    d = tmp_path / "bottle"
    d.mkdir()
    trimesh.creation.capsule(0.12, 0.03).export(d / "model.obj")
    lib = LIB.add_folder(tmp_path)
    assert lib.names[-3:] == ["bottle", "userbox", "usercan"]      # path order
    assert [lib.resolve(n, "x").id for n in lib.names[-3:]] == [11, 12, 13]
    ub = lib.resolve("userbox", "x")
    assert np.allclose(sorted(ub.extents), [0.05, 0.08, 0.12], atol=1e-6)
    assert ub.stable_poses() and len(ub.points()) == 50000
