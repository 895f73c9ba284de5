"""A reader written from DTTD's loaders' reading rules (shared/reference/dttd-layout.md), not from
synth's own reader: objects/objectids.csv (row[0] id, row[1] name, then objects/NAME/points.xyz),
the two list files, every data/*/scene_meta.yaml, per frame _color.jpg, uint16 _depth.png and
_label.png, the four meta keys, and back-projection with cv2.undistortPoints(pts, K, dist, P=K)."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import cv2
import numpy as np
import yaml


def load_objects(root: Path) -> dict[int, tuple[str, np.ndarray]]:
    out = {}
    with open(root / "objects" / "objectids.csv") as fh:          # FileNotFoundError if missing, as DTTD
        rows = list(csv.reader(fh))
    for row in rows[1:]:
        oid, name = int(row[0]), row[1]
        out[oid] = (name, np.loadtxt(root / "objects" / name / "points.xyz"))
    return out


def read_dataset(root: Path, max_frames: int = 1000):
    """Yield one dict per list line, as a DTTD training loader would build it."""
    root = Path(root)
    objects = load_objects(root)
    scene_metas = {p.parent.name: yaml.safe_load(p.read_text()) for p in sorted((root / "data").glob("*/scene_meta.yaml"))}
    lines = []
    for split in ("train", "test"):
        lines += [(split, x.strip()) for x in (root / f"{split}_data_list.txt").read_text().splitlines() if x.strip()]
    for split, line in lines[:max_frames]:
        scene, _, fid = line.split("/")
        base = root / "data" / scene / "data" / fid
        color = cv2.imread(f"{base}_color.jpg")
        depth = cv2.imread(f"{base}_depth.png", cv2.IMREAD_UNCHANGED)
        label = cv2.imread(f"{base}_label.png", cv2.IMREAD_UNCHANGED)
        meta = json.loads(Path(f"{base}_meta.json").read_text())
        assert color is not None and color.dtype == np.uint8 and color.ndim == 3
        assert depth.dtype == np.uint16 and label.dtype == np.uint16
        sm = scene_metas[scene]
        K = np.array(meta["intrinsic"], float)
        dist = np.array(meta["distortion"], float)
        objs = []
        for oid in meta["objects"]:
            oid = int(oid)
            name, pts = objects[oid]
            T = np.array(meta["object_poses"][str(oid)], float)
            R, t = T[0:3, 0:3], T[0:3, 3]
            v, u = np.nonzero((label == oid) & (depth > 0))
            uv = np.stack([u, v], -1).astype(np.float64).reshape(-1, 1, 2)
            if len(dist):
                uv = cv2.undistortPoints(uv, K, dist, P=K)
            uv = uv.reshape(-1, 2)
            z = depth[v, u] * sm["cam_scale"]
            cloud = np.stack([(uv[:, 0] - K[0, 2]) / K[0, 0] * z, (uv[:, 1] - K[1, 2]) / K[1, 1] * z, z], -1)
            objs.append({"id": oid, "name": name, "R": R, "t": t, "cloud": cloud, "points": pts,
                         "mask": label == oid})
        yield {"split": split, "line": line, "synthetic": "synthetic" in line, "scene_meta": sm,
               "color": color, "depth": depth, "label": label, "K": K, "distortion": dist, "objects": objs}


def cloud_to_model_mm(obj) -> float:
    """Median distance (mm) of the back-projected cloud, in the object frame, to the nearest model point."""
    from scipy.spatial import cKDTree
    if not len(obj["cloud"]):
        return float("nan")
    p = (obj["cloud"] - obj["t"]) @ obj["R"]
    d, _ = cKDTree(obj["points"]).query(p)
    return float(np.median(d) * 1000)
