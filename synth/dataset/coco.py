"""COCO instance annotations of a dataset in the unified layout (``synth export coco``).

Segmentations are run-length encoded by pycocotools (the reference implementation every COCO
reader uses), areas and boxes come from the same library, so a consumer decodes exactly the
masks that were written.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from synth.dataset.amodal import AmodalSource
from synth.dataset.layout import frame_file, layout_frames
from synth.errors import SynthError
from synth.fileio import atomic_write_text, ensure_dir


def rle(mask: np.ndarray) -> dict:
    """COCO RLE (``counts`` as text) of a 0/1 mask."""
    from pycocotools import mask as mask_utils
    r = mask_utils.encode(np.asfortranarray(mask.astype(np.uint8)))
    r["counts"] = r["counts"].decode("ascii")
    return r


def rle_stats(r: dict) -> tuple[int, list[float]]:
    """Area (pixels) and bounding box [x, y, w, h] of an RLE, by pycocotools."""
    from pycocotools import mask as mask_utils
    rr = dict(r, counts=r["counts"].encode("ascii"))
    return int(mask_utils.area(rr)), [float(v) for v in mask_utils.toBbox(rr)]


def annotation(ann_id: int, image_id: int, category_id: int, visible: np.ndarray,
               amodal: np.ndarray | None = None) -> dict:
    seg = rle(visible)
    area, bbox = rle_stats(seg)
    ann = {"id": int(ann_id), "image_id": int(image_id), "category_id": int(category_id), "iscrowd": 0,
           "area": area, "bbox": bbox, "segmentation": seg}
    if amodal is not None:
        aseg = rle(amodal)
        aarea, abox = rle_stats(aseg)
        ann.update(segmentation_amodal=aseg, area_amodal=aarea, bbox_amodal=abox)
    return ann


def categories(table: dict[int, str]) -> list[dict]:
    return [{"id": int(i), "name": n, "supercategory": "object"} for i, n in sorted(table.items())]


@dataclass
class CocoSummary:
    images: int
    annotations: int
    seconds: float
    out: Path


def export_coco(src: str | Path, out: str | Path, *, amodal: bool = False, frames: int | None = None,
                backend: str = "raster", progress: bool = False) -> CocoSummary:
    """Write COCO instances for every complete frame of the layout dataset ``src`` to ``out``.

    Images are the layout's colour images as they are (``file_name`` relative to ``src``).
    Annotations: one per object present in a frame, ``segmentation`` = RLE of its label pixels.
    With ``amodal``, ``segmentation_amodal`` (+ ``area_amodal``, ``bbox_amodal``) holds the
    amodal mask: the dataset's own amodal pass where it has one, else rendered from the models
    at the poses.
    """
    from synth.dataset.layout import DTTDReader, frame_stem
    from synth.dataset.objects import object_table
    src, out = Path(src), Path(out)
    t0 = time.perf_counter()
    reader = DTTDReader(src)
    table = object_table(src)
    todo = layout_frames(reader, frames)
    if not todo:
        raise SynthError(f"{src}: no complete frames to export")
    if out.is_dir():
        raise SynthError(f"{out}: is a folder; --out names the COCO JSON file")
    amodal_src = AmodalSource(src, table, backend) if amodal else None
    images, anns = [], []
    try:
        it = _bar(todo, progress)
        for image_id, (scene, f) in enumerate(it, start=1):
            d = src / "data" / scene / "data"
            label = cv2.imread(str(d / frame_file("label", f)), cv2.IMREAD_UNCHANGED)
            if label is None:
                raise SynthError(f"{d / frame_file('label', f)}: missing or unreadable label image")
            meta = reader.meta(scene, f)
            H, W = label.shape
            images.append({"id": image_id, "file_name": f"data/{scene}/data/{frame_file('color', f)}", "width": int(W),
                           "height": int(H), "scene": scene, "frame": int(f)})
            objs = sorted(int(i) for i in meta["objects"])
            am = amodal_src.masks(scene, f, meta, W, H) if amodal_src is not None else {}
            for oid in objs:
                if oid not in table:
                    raise SynthError(f"{d / frame_file('meta', f)}: objects: id {oid} is not in the object list")
                anns.append(annotation(len(anns) + 1, image_id, oid, label == oid, am.get(oid)))
    finally:
        if amodal_src is not None:
            amodal_src.close()
    doc = {"info": {"description": f"COCO instances of {src.name} (synth export coco)",
                    "version": "1.0"},
           "images": images, "annotations": anns, "categories": categories(table)}
    if out.parent != Path(""):
        ensure_dir(out.parent)
    atomic_write_text(out, json.dumps(doc) + "\n")
    return CocoSummary(len(images), len(anns), time.perf_counter() - t0, out)


def _bar(items, enabled: bool):
    if not enabled:
        return items
    import sys
    from tqdm import tqdm
    return tqdm(items, unit="frame", file=sys.stderr, dynamic_ncols=True)
