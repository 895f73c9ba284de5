"""Blender backend, pass read-back: one Cycles render into multilayer EXRs (compositor File
Output nodes; the Viewer image reads back as zeros in background mode) and the passes out of
them as arrays - depth, object index, normals, the ``ir`` AOV and the beauty image."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import numpy as np

from synth.errors import SynthError

BACKGROUND_DEPTH = 1e9   # Cycles writes ~1e10 where a camera ray escapes


def render_exr(bpy, scene, tmp: Path, node, seed: int) -> dict[str, np.ndarray]:
    """Render ``scene`` once (seeded) and read the EXR that File Output ``node`` wrote into ``tmp``."""
    scene.cycles.seed = seed
    for p in tmp.glob("*.exr"):
        p.unlink()
    with _quiet_stdout():
        bpy.ops.render.render(write_still=False)
    files = sorted(tmp.glob(f"{node.name}*.exr"))
    if not files:
        raise SynthError(f"blender: Cycles wrote no {node.name} EXR (compositor output missing)")
    data = read_exr(files[-1])
    for p in files:
        p.unlink()
    return data


def read_exr(path: str | Path) -> dict[str, np.ndarray]:
    """All channels of a (multilayer) EXR as float32 arrays, row 0 = top."""
    import OpenEXR
    with OpenEXR.File(str(path), separate_channels=True) as f:
        return {name: np.asarray(ch.pixels, np.float32) for name, ch in f.channels().items()}


def _srgb_encode(lin: np.ndarray) -> np.ndarray:
    x = np.clip(lin, 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)


class _quiet_stdout:
    """Blender prints per-tile progress to fd 1 from C; keep the worker's stdout clean."""

    def __enter__(self):
        sys.stdout.flush()
        self.saved = os.dup(1)
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, 1)
        os.close(devnull)

    def __exit__(self, *exc):
        os.dup2(self.saved, 1)
        os.close(self.saved)


def _channel(data: dict, layer: str, shape) -> np.ndarray:
    for name, arr in data.items():
        if name == layer or name.startswith(layer + ".") or name.endswith("." + layer) or f".{layer}." in name:
            if name.split(".")[-1] in ("V", "X", "R", "Z", layer) or name == layer:
                return arr if shape is None else arr.reshape(shape)
    raise SynthError(f"blender: pass {layer!r} missing from the EXR (has {sorted(data)})")


def _channels(data: dict, layer: str, comps: str, shape) -> np.ndarray:
    out = []
    for c in comps:
        hit = [a for n, a in data.items() if (n.startswith(layer + ".") or f".{layer}." in n) and n.endswith("." + c)]
        if not hit:
            raise SynthError(f"blender: pass {layer}.{c} missing from the EXR (has {sorted(data)})")
        out.append(hit[0].reshape(shape))
    return np.stack(out, -1)
