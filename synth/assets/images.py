"""Image assets: textures and HDR environment maps, loaded once per process."""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

import numpy as np

from synth.confinement import check_file, read_bytes
from synth.errors import SynthError

MAX_IMAGE_BYTES = 512 << 20          # one texture or environment file
MAX_IMAGE_PIXELS = 1 << 28           # 16k x 16k: what a declared size may be before anything is decoded


def check_image_header(data: np.ndarray, path: Path) -> None:
    """Refuse a PNG whose header declares more than MAX_IMAGE_PIXELS pixels, or a chunk that runs
    past the end of the file, before the decoder allocates what it declares."""
    b = memoryview(data).cast("B")
    if bytes(b[:8]) != b"\x89PNG\r\n\x1a\n":
        return
    if len(b) < 33:
        raise SynthError(f"{path}: truncated PNG (no complete header)")
    w, h = int.from_bytes(b[16:20], "big"), int.from_bytes(b[20:24], "big")
    if w * h > MAX_IMAGE_PIXELS:
        raise SynthError(f"{path}: PNG declares {w} x {h} pixels (at most {MAX_IMAGE_PIXELS})")
    pos = 8
    while pos + 8 <= len(b):
        n = int.from_bytes(b[pos:pos + 4], "big")
        if pos + 12 + n > len(b) + 4096:        # far past the end: what a decoder would allocate for
            raise SynthError(f"{path}: PNG chunk {bytes(b[pos + 4:pos + 8])!r} at byte {pos} declares {n} bytes; "
                             f"the file holds {len(b) - pos - 12} after it (truncated or corrupt)")
        if bytes(b[pos + 4:pos + 8]) == b"IEND" or pos + 12 + n > len(b):
            break                               # a short truncation is the decoder's to report
        pos += 12 + n


@lru_cache(maxsize=64)
def load_texture(path: Path) -> np.ndarray:
    """(H, W, 3) uint8 RGB, row 0 = top."""
    import cv2
    data = np.frombuffer(read_bytes(path, str(path), MAX_IMAGE_BYTES), np.uint8)
    check_image_header(data, path)
    img = cv2.imdecode(data, cv2.IMREAD_COLOR) if len(data) else None
    if img is None:
        raise SynthError(f"{path}: cannot read texture image")
    return np.ascontiguousarray(img[:, :, ::-1])


@lru_cache(maxsize=16)
def load_hdr(path: Path) -> np.ndarray:
    """(H, W, 3) float32 linear radiance of an equirectangular EXR."""
    import OpenEXR
    check_file(path, str(path), MAX_IMAGE_BYTES)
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
