"""The fast raster path and pyrender behind one interface give the same ground truth.

Each backend runs in its own process through the real CLI (two OpenGL stacks in one process
do not mix), on the same spec and seed.
"""

from __future__ import annotations

import json

import cv2
import numpy as np

from conftest import synth, write_spec


def test_raster_and_pyrender_same_labels_and_depth(tmp_path):
    spec = write_spec(tmp_path / "b.yaml", {"camera": {"resolution": [480, 270]},
                                            "dataset": {"scenes": 2, "frames_per_scene": 2}})
    for backend in ("raster", "pyrender"):
        synth("generate", spec, "--out", tmp_path / backend, "--backend", backend, "--workers", "1", "--quiet")
    n_px = agree = 0
    for meta_a in sorted((tmp_path / "raster").glob("data/*/data/*_meta.json")):
        rel = meta_a.relative_to(tmp_path / "raster")
        meta_b = tmp_path / "pyrender" / rel
        a, b = json.loads(meta_a.read_text()), json.loads(meta_b.read_text())
        for key in ("objects", "object_poses", "intrinsic", "distortion", "camera_pose"):
            assert a[key] == b[key], key
        stem = str(meta_a)[: -len("_meta.json")]
        stem_b = str(meta_b)[: -len("_meta.json")]
        la = cv2.imread(stem + "_label.png", cv2.IMREAD_UNCHANGED)
        lb = cv2.imread(stem_b + "_label.png", cv2.IMREAD_UNCHANGED)
        da = cv2.imread(stem + "_depth.png", cv2.IMREAD_UNCHANGED).astype(int)
        db = cv2.imread(stem_b + "_depth.png", cv2.IMREAD_UNCHANGED).astype(int)
        agree += int((la == lb).sum())
        n_px += la.size
        assert (la != lb).sum() <= 5                     # identical but for a rare tie on an edge
        both = (da > 0) & (db > 0)
        assert ((da > 0) == (db > 0)).mean() > 0.9999
        assert np.abs(da - db)[both].max() <= 1          # millimetres
        # the colour differs (PBR vs Lambert/Blinn-Phong) but shows the same scene
        # (texture filtering differs, so compare 15x15-pixel cells, above the texel aliasing)
        ca = cv2.resize(cv2.imread(stem + "_color.jpg"), (32, 18), interpolation=cv2.INTER_AREA).astype(float)
        cb = cv2.resize(cv2.imread(stem_b + "_color.jpg"), (32, 18), interpolation=cv2.INTER_AREA).astype(float)
        assert np.abs(ca - cb).mean() < 12, np.abs(ca - cb).mean()   # grey levels of 255
    assert agree / n_px > 0.99999
