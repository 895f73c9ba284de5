"""DTTD's object ids end to end: objects/objectids.csv in every dataset, a library's own id table
(sparse ids) kept in labels, meta and objectids.csv, and DTTD's own objects/ folder (objectids.csv,
NAME/NAME.obj + MTL + texture, points.xyz, no model_info.json) usable as asset_library as it is."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np

from conftest import REPO, synth, write_spec
from dttd_rules import cloud_to_model_mm, read_dataset

# bundled stand-in -> DTTD name and id (sparse: 15, 17, 18; 19 is listed but has no scan)
DTTD_LIB = {15: ("cereal_box", "pear"), 17: ("cheez-it_box", "pocky_pink_modified"),
            18: ("mustard", "pocky_red_modified")}


def make_dttd_objects(folder: Path) -> Path:
    """A folder laid out as DTTD's objects/: objectids.csv beside NAME/ folders, no model info."""
    folder.mkdir(parents=True)
    rows = ["id,name"]
    for oid, (src, name) in sorted(DTTD_LIB.items()):
        s, d = REPO / "assets" / "objects" / src, folder / name
        d.mkdir()
        obj = (s / f"{src}.obj").read_text().replace(f"mtllib {src}.mtl", f"mtllib {name}.mtl")
        (d / f"{name}.obj").write_text(obj)
        shutil.copy(s / f"{src}.mtl", d / f"{name}.mtl")
        shutil.copy(s / f"{src}.png", d / f"{src}.png")
        shutil.copy(s / "points.xyz", d / "points.xyz")
        rows.append(f"{oid},{name}")
    rows.append("19,pocky_white_modified")
    (folder / "pocky_white_modified").mkdir()
    (folder / "objectids.csv").write_text("\n".join(rows) + "\n")
    return folder


def snapshot(folder: Path) -> dict[str, int]:
    return {p.relative_to(folder).as_posix(): p.stat().st_mtime_ns for p in folder.rglob("*")}


def test_dttd_objects_folder_as_library_keeps_sparse_ids(tmp_path):
    lib = make_dttd_objects(tmp_path / "dttd" / "objects")
    before = snapshot(lib)
    spec = write_spec(tmp_path / "s.yaml", {"asset_library": str(lib),
                                            "objects": [{"assets": "all", "count": [3, 3]}],
                                            "dataset": {"scenes": 2, "frames_per_scene": 2}})
    cache = tmp_path / "cache"
    env = {"SYNTH_CACHE_DIR": str(cache)}
    v = synth("validate", spec, env=env)
    notes = [line for line in v.stderr.splitlines() if "no mesh file" in line]
    assert len(notes) == 1 and "pocky_white_modified" in notes[0] and "1 object(s)" in notes[0]
    out = tmp_path / "out"
    synth("generate", spec, "--out", out, "--quiet", "--workers", "1", env=env)
    assert snapshot(lib) == before                              # nothing written into the user's folder
    assert len(list((cache / "model_info").glob("*.json"))) == 3   # computed once, cached outside it
    ids = (out / "objects" / "objectids.csv").read_text().splitlines()
    assert ids == ["id,name", "15,pear", "17,pocky_pink_modified", "18,pocky_red_modified"]
    assert (out / "classes.txt").read_text().split() == ["pear", "pocky_pink_modified", "pocky_red_modified"]
    seen = set()
    frames = list(read_dataset(out))
    assert len(frames) == 4 and all(f["synthetic"] for f in frames)       # scene names carry "synthetic"
    for fr in frames:
        assert set(np.unique(fr["label"])) - {0} <= {15, 17, 18}
        assert set(np.unique(fr["label"])) - {0} == {o["id"] for o in fr["objects"]}
        for o in fr["objects"]:
            seen.add(o["id"])
            assert o["name"] == DTTD_LIB[o["id"]][1]
            assert cloud_to_model_mm(o) < 3.0                  # poses, intrinsics, distortion, depth agree
    assert seen == {15, 17, 18}
    assert {i for fr in frames for i in fr["scene_meta"]["objects"]} == {15, 17, 18}
    meta = json.loads(next((out / "data").glob("*/data/00000_meta.json")).read_text())
    assert set(meta["object_names"]) <= {"15", "17", "18"} and set(meta["object_poses"]) <= {"15", "17", "18"}
    chk = synth("check", out, check=False)
    assert chk.returncode == 0, chk.stdout
    info = json.loads(synth("info", out, "--json").stdout)
    assert [(o["id"], o["name"]) for o in info["objects"]] == [(i, n) for i, (_, n) in sorted(DTTD_LIB.items())]
    assert sum(o["frames"] for o in info["objects"]) == sum(len(f["objects"]) for f in frames)
    # a second run reuses the cache (same three files), and selecting the missing object is one clear line
    bad = write_spec(tmp_path / "bad.yaml", {"asset_library": str(lib),
                                             "objects": [{"assets": ["pear", "pocky_white_modified"], "count": 1}]})
    r = synth("validate", bad, check=False, env=env)
    assert r.returncode == 2 and "pocky_white_modified" in r.stderr and "no mesh file" in r.stderr
    assert "Traceback" not in r.stderr
    assert len(list((cache / "model_info").glob("*.json"))) == 3
    # by id works too
    ok = write_spec(tmp_path / "byid.yaml", {"asset_library": str(lib), "objects": [{"assets": [17, 18], "count": 2}]})
    synth("validate", ok, env=env)


def test_generated_set_has_objectids_and_is_read_by_dttd_rules(tmp_path, small_spec):
    out = tmp_path / "out"
    synth("generate", small_spec, "--out", out, "--quiet", "--workers", "1", "--frames", "2")
    names = (out / "classes.txt").read_text().split()
    assert (out / "objects" / "objectids.csv").read_text().splitlines() == \
        ["id,name"] + [f"{i},{n}" for i, n in enumerate(names, start=1)]
    frames = list(read_dataset(out))
    assert len(frames) == 2 and all(f["line"].startswith("t_synthetic_") for f in frames)
    for fr in frames:
        assert fr["scene_meta"]["cam_scale"] == 0.001 and len(fr["distortion"]) == 8
        for o in fr["objects"]:
            assert cloud_to_model_mm(o) < 3.0
