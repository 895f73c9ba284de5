"""``placement: {mode: physics}``: real PyBullet drops, measured on the models at the poses written.

Interpenetration is measured on the models themselves (their watertight meshes and surface
samples, :func:`synth.assets.collision.penetration_depth`), not on the engine's collision shapes.
"""

from __future__ import annotations

import itertools
import json
import time
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree

from conftest import SMALL, merge, synth, write_spec
from synth.assets.collision import collision_shape, penetration_depth, solid
from synth.errors import SynthError
from synth.pipeline import load_library
from synth.sampling.frame import FrameSampler
from synth.sampling.physics import sinking
from synth.spec.schema import Spec

TEN = [{"assets": "all", "count": 10}]


def sampler(placement: dict, objects=TEN, **over) -> FrameSampler:
    spec = Spec.model_validate(merge({"objects": objects, "placement": {"mode": "physics", **placement}}, over))
    return FrameSampler(spec, load_library(spec, "t.yaml"), "t.yaml")


def world_points(p, step=5):
    pts = p.asset.points()[::step]
    return pts @ p.T_world_obj[:3, :3].T + p.T_world_obj[:3, 3]


def contacts(placed):
    """Deepest pairwise interpenetration (m) of the models at their poses."""
    solids = {p.asset.name: solid(p.asset.mesh_path, p.asset.scale) for p in placed}
    pts = {p.asset.name: p.asset.points()[::5] for p in placed}
    return max(penetration_depth(solids[a.asset.name], a.T_world_obj, pts[a.asset.name], solids[b.asset.name],
                                 b.T_world_obj, pts[b.asset.name]) for a, b in itertools.combinations(placed, 2))


def test_pile_of_ten_stacks_without_interpenetration():
    s = sampler({"support": "table", "pile": True})
    setup = s.scene(0)
    placed = setup.placed
    assert len(placed) == 10 and setup.simulation.settled
    assert contacts(placed) <= 0.002                                   # <= 2 mm between any two models
    support = setup.simulation.support
    assert max(sinking(world_points(p), support) for p in placed) <= 0.002
    # some object rests on another: its lowest point well above the table, touching another model
    clouds = {p.asset.name: world_points(p, 2) for p in placed}
    on_top = []
    for p in placed:
        low = clouds[p.asset.name][:, 2].min()
        if low < 0.03:
            continue
        tree = cKDTree(clouds[p.asset.name])
        gap = min(tree.query(clouds[q.asset.name])[0].min() for q in placed if q is not p)
        if gap < 0.004:
            on_top.append((p.asset.name, round(low * 1000), round(gap * 1000, 1)))
    assert on_top, "no object rests on another"


def test_bin_holds_all_ten_inside_its_walls():
    s = sampler({"support": "container", "container": {"size": [0.5, 0.4, 0.2], "wall_thickness": 0.01}})
    setup = s.scene(1)
    placed, rep = setup.placed, setup.simulation
    assert len(placed) + len(rep.removed) == 10 and len(placed) >= 8
    inner = np.array([0.25 - 0.01, 0.2 - 0.01])
    for p in placed:
        pts = world_points(p)
        below_rim = pts[:, 2] < 0.2                    # above the rim an object may lean out over it
        assert np.all(np.abs(pts[below_rim, :2]) <= inner + 0.002), p.asset.name     # inside the walls
        assert np.all(np.abs(p.T_world_obj[:2, 3]) < inner)
        assert pts[:, 2].min() >= 0.01 - 0.002                                  # on or above the bottom
    assert contacts(placed) <= 0.002
    assert max(sinking(world_points(p), rep.support) for p in placed) <= 0.002
    assert any(s.name.startswith("container_") for s in setup.surfaces)         # the bin is drawn


def test_same_seed_same_bits_whatever_came_before():
    a = sampler({"support": "container"})
    b = sampler({"support": "container"})
    b.scene(1)                                     # another scene simulated first in this "worker"
    pa, pb = a.scene(0).placed, b.scene(0).placed
    assert [p.asset.name for p in pa] == [p.asset.name for p in pb]
    assert all(np.array_equal(x.T_world_obj, y.T_world_obj) for x, y in zip(pa, pb))
    assert a.scene(0).simulation.to_json() == b.scene(0).simulation.to_json()
    # the frames of a scene share its resting poses; the camera moves
    f0, f1 = a.frame(0, 0), a.frame(0, 1)
    assert all(np.array_equal(o.T_world_obj, q.T_world_obj) for o, q in zip(f0.objects, f1.objects))
    assert not np.array_equal(f0.T_world_cam, f1.T_world_cam)


def test_a_support_too_small_is_one_line_naming_the_scene_and_does_not_hang():
    s = sampler({"support": "table", "physics": {"redrops": 1, "max_time": 2.0}},
                objects=[{"assets": ["cereal_box", "tomato_can", "mustard"], "count": 3}],
                background={"table": {"size_x": 0.01, "size_y": 0.01}})
    t = time.monotonic()
    with pytest.raises(SynthError) as e:
        s.scene(3)
    assert time.monotonic() - t < 300                           # a hang guard, not a timing
    msg = str(e.value)
    assert "\n" not in msg and msg.startswith("t.yaml: scene 3: placement: no object could be settled on the table")
    assert "fell off the table" in msg and "after 2 drops" in msg


def test_objects_that_fall_off_are_dropped_again_then_removed_and_recorded():
    s = sampler({"support": "table", "physics": {"redrops": 1}}, objects=[{"assets": "all", "count": 6}],
                background={"table": {"size_x": 0.2, "size_y": 0.2}})
    setup = s.scene(0)
    rep = setup.simulation.to_json()
    kept = {p.asset.name for p in setup.placed}
    assert len(kept) + len(rep["removed"]) == 6 and kept and rep["removed"]
    assert set(rep["removed"].values()) == {"fell off the table"} and not kept & set(rep["removed"])
    assert all(rep["redropped"][n] == 1 for n in rep["removed"])       # each dropped twice before removal
    for p in setup.placed:                                             # what is kept lies on the 20 cm top
        assert np.all(np.abs(p.T_world_obj[:2, 3]) < 0.1) and world_points(p)[:, 2].min() > -0.002


def test_spec_errors_name_the_field(tmp_path):
    with pytest.raises(SynthError, match=r"t.yaml: placement.support: 'table' needs a table"):
        sampler({"support": "table"}, background={"table": None})
    bad = write_spec(tmp_path / "bad.yaml", {"placement": {"mode": "physics", "support": "container",
                                                           "container": {"size": [0.1, 0.1, 0.1],
                                                                         "wall_thickness": 0.06}}})
    p = synth("validate", bad, check=False)
    assert p.returncode != 0 and "placement.container" in p.stderr and "bad.yaml" in p.stderr
    assert len(p.stderr.strip().splitlines()) == 1


def test_collision_shapes_fit_the_models_and_are_cached(tmp_path, monkeypatch):
    monkeypatch.setenv("SYNTH_CACHE_DIR", str(tmp_path))
    root = Path(__file__).resolve().parents[1] / "assets" / "objects"
    kinds = {n: collision_shape(root / n / f"{n}.obj").kind for n in ("cereal_box", "tomato_can", "mustard")}
    assert kinds == {"cereal_box": "box", "tomato_can": "cylinder", "mustard": "parts"}
    files = sorted(p.name for p in (tmp_path / "collision").iterdir())
    assert len(files) == 3 and all(f.endswith(".json") for f in files)
    again = collision_shape(root / "mustard" / "mustard.obj")            # from the cache: same parts
    assert len(again.parts) >= 2


PHYS = merge(SMALL, {"dataset": {"scenes": 2, "frames_per_scene": 2},
                     "objects": [{"assets": "all", "count": 6}],
                     "placement": {"mode": "physics", "support": "container"},
                     "camera_motion": {"elevation_deg": [50, 80]}})


@pytest.mark.slow
def test_one_vs_two_workers_check_and_bop_export_exact(tmp_path):
    from test_export import read_bop, reprojection_checks
    spec = write_spec(tmp_path / "phys.yaml", base=PHYS)
    synth("generate", spec, "--out", tmp_path / "a", "--workers", "1", "--batch", "1", "--quiet")
    synth("generate", spec, "--out", tmp_path / "b", "--workers", "2", "--batch", "1", "--quiet")
    files = lambda r: {str(p.relative_to(r)): p.read_bytes() for p in sorted(r.glob("data/*/data/[0-9]*"))}  # noqa
    a, b = files(tmp_path / "a"), files(tmp_path / "b")
    assert len(a) == 2 * 2 * 4 and a == b
    meta = json.loads(a["data/t_synthetic_00000/data/00000_meta.json"])
    assert meta["placement"]["mode"] == "physics" and meta["placement"]["support"] == "container"
    out = synth("check", tmp_path / "a")
    assert "physics: 2 scenes" in out.stdout
    worst = float(out.stdout.split("interpenetrate by at most ")[1].split(" mm")[0])
    assert worst <= 2.0
    bop = tmp_path / "bop"
    synth("export", "bop", tmp_path / "a", "--out", bop, "--keep-distortion", "--chunk", "100", "--quiet")
    bb = read_bop(bop, "train_pbr")
    images = [im for _, sc in sorted(bb["scenes"].items()) for _, im in sorted(sc["images"].items())]
    assert len(images) == 4
    import cv2
    for g_index, im in enumerate(images):
        scene, f = divmod(g_index, 2)
        d = tmp_path / "a" / "data" / f"t_synthetic_{scene:05d}" / "data"
        m = json.loads((d / f"{f:05d}_meta.json").read_text())
        label = cv2.imread(str(d / f"{f:05d}_label.png"), cv2.IMREAD_UNCHANGED)
        assert [g["obj_id"] for g in im["gt"]] == sorted(m["objects"])
        for g in im["gt"]:
            np.testing.assert_allclose(g["T"], np.array(m["object_poses"][str(g["obj_id"])]), atol=1e-9)
            assert np.array_equal(g["mask_visib"], label == g["obj_id"])
            reprojection_checks(bop, g, im["K"], m["distortion"])
