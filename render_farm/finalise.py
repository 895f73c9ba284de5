"""A folder finalised from what is on disk: lists and ``scene_meta.yaml`` of every complete
frame (any writer, any run), and the frames an attempt left complete, read back for the ledger."""

from __future__ import annotations

import hashlib
from pathlib import Path

from render_farm.ledger import Ledger
from synth.dataset.layout import (DTTDWriter, camera_name, complete_frames, frame_files, is_test_scene, list_line,
                                  read_frame_objects, scene_index)
from synth.spec.plan import FramePlan


def complete_in_plan(root: str | Path, spec, plan: FramePlan) -> int:
    """How many frames of ``plan`` are complete on disk: one pass over the scene folders that
    exist (cost scales with what is on disk, not with the plan)."""
    data = Path(root) / "data"
    if not data.is_dir():
        return 0
    n = 0
    for d in data.iterdir():
        s = scene_index(spec, d.name) if d.is_dir() else None
        if s is None or s * plan.F >= plan.n:
            continue
        for f in complete_frames(d / "data"):
            if f < plan.F and s * plan.F + f < plan.n:
                n += 1
    return n


def finalise(root: str | Path, spec, ledger: Ledger | None = None, variant: str = "") -> tuple[int, int]:
    """Lists and ``scene_meta.yaml`` for every complete frame in the folder (any writer, any
    run): lists name every complete frame; a scene's ``num_frames`` counts its complete frames
    from 00000 without a gap. Objects come from the ledger, else from each frame's meta.
    ``variant``: the folder's variant in a sweep's ledger. Returns (scenes, frames) indexed."""
    writer = DTTDWriter(root)
    known = ledger.frame_objects(variant) if ledger is not None else {}
    data = Path(root) / "data"
    train, test = [], []
    n_frames = n_scenes = 0
    scenes = sorted(p.name for p in data.iterdir() if p.is_dir()) if data.is_dir() else []
    for sc in scenes:
        s_index = scene_index(spec, sc)
        if s_index is None:
            continue
        fdir = writer.frame_dir(sc)
        complete = complete_frames(fdir)
        if not complete:
            continue
        objs: set[int] = set()
        for f in complete:
            o = known.get((sc, f))
            if o is None:
                o = read_frame_objects(fdir, f)
            objs.update(int(i) for i in o)
        n = 0
        while n < len(complete) and complete[n] == n:
            n += 1
        writer.write_scene_meta(sc, camera_name(spec), n, sorted(objs))
        (test if is_test_scene(s_index, spec.dataset.test_fraction) else train).extend(list_line(sc, f) for f in complete)
        n_scenes += 1
        n_frames += len(complete)
    writer.write_lists(train, test)
    return n_scenes, n_frames


def frames_on_disk(writer: DTTDWriter, scene_name: str, frames: list[int]) -> list[dict]:
    """Ledger entries for frames complete on disk (read back: objects and file hashes)."""
    out = []
    d = writer.frame_dir(scene_name)
    for f in frames:
        if not writer.is_complete(scene_name, f):
            continue
        files = {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in frame_files(d, f)}
        objects = read_frame_objects(d, f)
        out.append({"scene": scene_name, "frame": f, "objects": objects, "files": files})
    return out
