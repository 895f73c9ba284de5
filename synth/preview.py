"""``synth preview``: a contact sheet of a few frames with label overlay and projected pose axes."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from synth.dataset.checks import project_points
from synth.fileio import atomic_write_bytes
from synth.dataset.layout import FrameMeta, META_GLOB, meta_frame
from synth.pipeline import FrameProducer
from synth.spec import Spec
from synth.spec.plan import plan_frames

PALETTE = np.array([[0, 0, 0]] + [[int(c) for c in cv2.cvtColor(np.uint8([[[h, 220, 255]]]), cv2.COLOR_HSV2RGB)[0, 0]]
                                  for h in range(0, 180, 13)], np.uint8)


def annotate(rgb: np.ndarray, label: np.ndarray, meta: FrameMeta, axis_len: float = 0.05) -> np.ndarray:
    img = rgb.copy()
    lab = label.astype(int)
    colours = PALETTE[np.where(lab > 0, 1 + (lab - 1) % (len(PALETTE) - 1), 0)]
    m = lab > 0
    img[m] = (0.55 * img[m] + 0.45 * colours[m]).astype(np.uint8)
    edges = cv2.morphologyEx(m.astype(np.uint8), cv2.MORPH_GRADIENT, np.ones((3, 3), np.uint8)) > 0
    img[edges] = 255
    for oid in meta.objects:
        T = meta.object_poses[oid]
        pts = np.array([[0, 0, 0], [axis_len, 0, 0], [0, axis_len, 0], [0, 0, axis_len]], float)
        uv = project_points(pts, T, meta.intrinsic, meta.distortion).astype(int)
        for k, col in zip(range(1, 4), ((255, 0, 0), (0, 255, 0), (0, 80, 255))):
            cv2.line(img, tuple(uv[0]), tuple(uv[k]), col, 2, cv2.LINE_AA)
        name = meta.name(oid)
        cv2.putText(img, name, tuple(uv[0] + [4, -4]), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1,
                    cv2.LINE_AA)
    return img


def _tile(rgb: np.ndarray, label: np.ndarray, depth_mm: np.ndarray, meta: FrameMeta, caption: str,
          tile_w: int) -> np.ndarray:
    """One contact-sheet tile: label overlay and pose axes, depth inset bottom right."""
    img = annotate(rgb, label, meta)
    depth = depth_mm.astype(np.float32)
    dv = np.zeros_like(img)
    valid = depth > 0
    if valid.any():
        lo, hi = np.percentile(depth[valid], [1, 99])
        norm = np.clip((depth - lo) / max(hi - lo, 1), 0, 1)
        dv = cv2.applyColorMap((255 - norm * 255).astype(np.uint8), cv2.COLORMAP_TURBO)[:, :, ::-1]
        dv[~valid] = 0
    h = int(img.shape[0] * tile_w / img.shape[1])
    tile = cv2.resize(img, (tile_w, h), interpolation=cv2.INTER_AREA)
    iw, ih = tile_w // 3, h // 3           # depth inset, bottom right
    tile[h - ih:, tile_w - iw:] = cv2.resize(dv, (iw, ih), interpolation=cv2.INTER_NEAREST)
    cv2.putText(tile, caption, (8, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 0), 2)
    return tile


def _write_sheet(tiles: list[np.ndarray], out: Path, cols: int) -> None:
    while len(tiles) % cols:
        tiles.append(np.zeros_like(tiles[0]))
    rows = [np.hstack(tiles[i:i + cols]) for i in range(0, len(tiles), cols)]
    sheet = np.vstack(rows)
    ok, buf = cv2.imencode(".png", sheet[:, :, ::-1])
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(out, buf.tobytes())


def contact_sheet(spec: Spec, name: str, out: Path, n: int = 6, cols: int = 3, tile_w: int = 640) -> None:
    prod = FrameProducer(spec, name)
    tasks = plan_frames(spec, None)
    idx = np.linspace(0, len(tasks) - 1, min(n, len(tasks))).round().astype(int)
    tiles = []
    for i in idx:
        s, f = tasks[i]
        rec = prod.produce(s, f)
        tiles.append(_tile(rec.color, rec.label, rec.depth_mm, rec.frame_meta(), f"scene {s} frame {f}", tile_w))
    prod.close()
    _write_sheet(tiles, out, cols)


def dataset_contact_sheet(root: Path, out: Path, frames: list[tuple[str, int]] | None = None, n: int = 6,
                          cols: int = 3, tile_w: int = 320) -> None:
    """A contact sheet of frames already written to a dataset folder (complete frames only; the
    service shows one per job). ``frames``: (scene, frame) pairs to pick from, default all."""
    from synth.dataset.layout import DTTDReader
    r = DTTDReader(root)
    if frames is None:
        d = Path(root) / "data"
        frames = sorted((p.parent.parent.name, meta_frame(p.name)) for p in d.glob(f"*/data/{META_GLOB}"))
    if not frames:
        return
    _write_sheet(dataset_tiles(r, frames, n, tile_w), Path(out), cols)


def dataset_tiles(reader, frames: list[tuple[str, int]], n: int, tile_w: int) -> list[np.ndarray]:
    """Tiles of ``n`` frames spread evenly over ``frames`` ((scene, frame) pairs of ``reader``'s set)."""
    idx = np.linspace(0, len(frames) - 1, min(n, len(frames))).round().astype(int)
    tiles = []
    for i in idx:
        sc, f = frames[i]
        fr = reader.images(sc, f)           # no scene_meta.yaml needed: a running job's frames too
        tiles.append(_tile(fr["color"], fr["label"], fr["depth"], reader.frame_meta(sc, f), f"{sc} {f}", tile_w))
    return tiles
