"""A file cache of per-pixel set-up tables: arrays that depend only on a camera's calibration and a
sensor's parameters (the depth camera's rays and mask, the colour lens's distortion table, the
depth -> colour gather's per-colour-pixel constants), and the noise models' pool of normals.

A fresh worker building them pays ~0.6 s before its first Azure Kinect frame, most of it for new
memory (on these VMs every MB of fresh anonymous memory costs ~10 ms, BENCHMARKS.md part 10). A
cached table is instead mapped copy-on-write from a file: the page cache, which every worker of the
machine shares, is read without new memory. Same bytes either way.

The key names everything that decides the bytes: the table's kind and inputs (as ``repr``), this
module's format version, numpy's version, and the SHA-256 of the source files that compute it (an
edit of any of them rebuilds the table). A file's header lists its arrays and the CRC-32 of the
data; a file that is damaged or does not match is removed and rebuilt, an unwritable cache folder
only costs the build. Writes are atomic (a temporary beside the target, renamed into place), so
workers starting together may each build a table, and one of them wins.

``ENABLED = False`` (or ``SYNTH_TABLE_CACHE=0``) builds every table in memory.
"""

from __future__ import annotations

import hashlib
import json
import os
import zlib
from functools import lru_cache
from pathlib import Path
from typing import Callable

import numpy as np

from synth.fileio import cache_dir, temporary_path

ENABLED = os.environ.get("SYNTH_TABLE_CACHE", "1") != "0"
FORMAT = 1
_MAGIC = b"SYNTHTBL"
_ALIGN = 64


@lru_cache(maxsize=None)
def _source_digest(paths: tuple[str, ...]) -> str:
    h = hashlib.sha256()
    for p in paths:
        h.update(Path(p).read_bytes())
    return h.hexdigest()


def folder() -> Path:
    return cache_dir() / "sensor_tables"


def path_for(kind: str, key, sources: tuple[str, ...]) -> Path:
    """The cache file of table ``kind`` for inputs ``key`` computed by the code in ``sources``."""
    h = hashlib.sha256(repr((kind, key, FORMAT, np.__version__, _source_digest(tuple(sources)))).encode())
    return folder() / f"{kind}-{h.hexdigest()[:32]}.tbl"


def cached(kind: str, key, sources: tuple[str, ...], build: Callable[[], dict[str, np.ndarray]]
           ) -> dict[str, np.ndarray]:
    """The arrays ``build()`` returns, from the cache file when there is a valid one (read-mostly
    views of a copy-on-write mapping: writing to one changes this process's copy only), else built
    and stored."""
    if not ENABLED:
        return build()
    try:
        path = path_for(kind, key, sources)
    except (OSError, RuntimeError):
        return build()
    arrays = load(path)
    if arrays is None:
        arrays = build()
        store(path, arrays)
    return arrays


def load(path: Path) -> dict[str, np.ndarray] | None:
    """A cache file's arrays, checked (magic, header, sizes, CRC-32); None when absent or invalid
    (an invalid file is removed)."""
    try:
        with open(path, "rb") as f:
            head = f.read(16)
            if len(head) < 16 or head[:8] != _MAGIC:
                raise ValueError("not a table file")
            meta = json.loads(f.read(int.from_bytes(head[8:], "little")))
        buf = np.memmap(path, np.uint8, mode="c")
        start, end = int(meta["start"]), int(meta["end"])
        if end != buf.size or zlib.crc32(memoryview(buf[start:end])) != int(meta["crc"]):
            raise ValueError("size or CRC mismatch")
        out = {}
        for name, (dtype, shape, off) in meta["arrays"].items():
            n = int(np.prod(shape, dtype=np.int64)) * np.dtype(dtype).itemsize
            if off < start or off + n > end:
                raise ValueError(f"array {name} outside the data")
            out[name] = np.asarray(buf[off:off + n]).view(dtype).reshape(shape)
        return out
    except FileNotFoundError:
        return None
    except (OSError, ValueError, KeyError, TypeError):
        try:
            path.unlink()
        except OSError:
            pass
        return None


def store(path: Path, arrays: dict[str, np.ndarray]) -> None:
    """Write ``arrays`` (each stored C-contiguous) atomically; errors only skip the cache."""
    tmp = None
    try:
        layout, off = {}, 0
        for name, a in arrays.items():
            layout[name] = (a.dtype.str, list(a.shape), off)
            off += -(-a.nbytes // _ALIGN) * _ALIGN
        size = off

        def header(start):
            return json.dumps({"arrays": {k: (d, s, start + o) for k, (d, s, o) in layout.items()},
                               "start": start, "end": start + size, "crc": crc}).encode()
        crc = 0
        for name, a in arrays.items():          # the CRC of the data region, padding included
            b = np.ascontiguousarray(a)
            crc = zlib.crc32(memoryview(b).cast("B"), crc)
            pad = -(-b.nbytes // _ALIGN) * _ALIGN - b.nbytes
            crc = zlib.crc32(bytes(pad), crc)
        start = -(-(16 + len(header(1 << 40))) // _ALIGN) * _ALIGN   # room for the widest header
        meta = header(start)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = temporary_path(path)
        with open(tmp, "wb") as f:
            f.write(_MAGIC + len(meta).to_bytes(8, "little") + meta)
            f.write(bytes(start - 16 - len(meta)))
            for a in arrays.values():
                b = np.ascontiguousarray(a)
                f.write(memoryview(b).cast("B"))
                f.write(bytes(-(-b.nbytes // _ALIGN) * _ALIGN - b.nbytes))
        os.replace(tmp, path)
    except (OSError, RuntimeError, ValueError):
        if tmp is not None:
            tmp.unlink(missing_ok=True)
