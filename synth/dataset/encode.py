"""Image encoders of the layout's files: greyscale PNG (depth, labels, masks) and JPEG (colour)."""

from __future__ import annotations

import struct
import zlib

import cv2
import numpy as np


def _png_chunk(tag: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data) & 0xFFFFFFFF)


def encode_png(img: np.ndarray, sparse: bool = False) -> bytes:
    """A standard greyscale PNG (8- or 16-bit), encoded fast.

    Depth is smooth, so every row gets PNG's "Up" filter; labels and masks are mostly runs of
    one value, so they go unfiltered. The deflate stream comes from ISA-L (level 1) where it is
    installed - several times faster than zlib for the same size - else from zlib level 1.
    Any PNG reader (OpenCV, Pillow, DTTD's loaders) decodes it bit-exactly.
    """
    if img.ndim != 2 or img.dtype not in (np.uint8, np.uint16):
        raise TypeError("encode_png takes a 2-D uint8 or uint16 image")
    h, w = img.shape
    raw = (img.astype(">u2") if img.dtype == np.uint16 else img).view(np.uint8).reshape(h, -1)
    rows = np.empty((h, raw.shape[1] + 1), np.uint8)
    if sparse:
        rows[:, 0] = 0
        rows[:, 1:] = raw
    else:
        rows[:, 0] = 2
        rows[0, 1:] = raw[0]
        np.subtract(raw[1:], raw[:-1], out=rows[1:, 1:])
    ihdr = struct.pack(">IIBBBBB", w, h, 16 if img.dtype == np.uint16 else 8, 0, 0, 0, 0)
    return (b"\x89PNG\r\n\x1a\n" + _png_chunk(b"IHDR", ihdr) + _png_chunk(b"IDAT", _deflate(rows.tobytes()))
            + _png_chunk(b"IEND", b""))


try:
    from isal import isal_zlib as _fast_zlib

    def _deflate(data: bytes) -> bytes:
        return _fast_zlib.compress(data, 1)
except ImportError:  # pragma: no cover - isal is a pinned dependency
    def _deflate(data: bytes) -> bytes:
        return zlib.compress(data, 1)


def encode_jpeg(rgb: np.ndarray, quality: int) -> bytes:
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise RuntimeError("JPEG encoding failed")
    return buf.tobytes()
