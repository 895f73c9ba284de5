"""Image assets: textures and HDR environment maps, loaded once per process."""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

import numpy as np

from synth.errors import SynthError


@lru_cache(maxsize=64)
def load_texture(path: Path) -> np.ndarray:
    """(H, W, 3) uint8 RGB, row 0 = top."""
    import cv2
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise SynthError(f"{path}: cannot read texture image")
    return np.ascontiguousarray(img[:, :, ::-1])


@lru_cache(maxsize=16)
def load_hdr(path: Path) -> np.ndarray:
    """(H, W, 3) float32 linear radiance of an equirectangular EXR."""
    import OpenEXR
    try:
        with OpenEXR.File(str(path)) as f:
            ch = f.channels()
            if "RGB" in ch:
                img = np.asarray(ch["RGB"].pixels, np.float32)
            else:
                img = np.stack([np.asarray(ch[c].pixels, np.float32) for c in "RGB"], -1)
    except Exception as exc:
        raise SynthError(f"{path}: cannot read environment map ({exc})") from None
    return np.nan_to_num(img, nan=0.0, posinf=0.0)


@lru_cache(maxsize=16)
def environment_ldr(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """A display-referred (uint8 sRGB) version for raster backgrounds, and the map's mean colour
    (linear, normalised to max 1) used to tint ambient light. LDR images are used as they are."""
    if path.suffix.lower() != ".exr":
        ldr = load_texture(path)
        lin = (ldr.astype(np.float32) / 255.0) ** 2.2
        mean = lin.reshape(-1, 3).mean(0)
        return ldr, (mean / max(mean.max(), 1e-6)).astype(np.float32)
    hdr = load_hdr(path)
    lum = hdr @ np.array([0.2126, 0.7152, 0.0722], np.float32)
    key = float(np.exp(np.mean(np.log(lum + 1e-4))))
    x = hdr * (0.3 / max(key, 1e-6))
    x = x / (1 + x)                       # Reinhard
    srgb = np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(np.maximum(x, 0), 1 / 2.4) - 0.055)
    mean = hdr.reshape(-1, 3).mean(0)
    return (np.clip(srgb * 255 + 0.5, 0, 255).astype(np.uint8), (mean / max(mean.max(), 1e-6)).astype(np.float32))
