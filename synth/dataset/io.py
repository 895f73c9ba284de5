"""Atomic file writes: a temporary file beside the target, then a rename.

A reader never sees half a file; an interrupted write leaves only a hidden ``.tmp`` that the
next run ignores and overwrites. A full disk or a missing permission becomes one SynthError
line naming the file.
"""

from __future__ import annotations

import errno
import os
import shutil
from pathlib import Path

from synth.errors import SynthError


def _tmp(path: Path) -> Path:
    return path.with_name(f".{path.name}.tmp{os.getpid()}")


def atomic_write_bytes(path: Path, data: bytes) -> None:
    tmp = _tmp(path)
    try:
        with open(tmp, "wb") as f:
            f.write(data)
        os.replace(tmp, path)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise _io_error(path, exc) from None


def atomic_write_text(path: Path, text: str) -> None:
    atomic_write_bytes(path, text.encode())


def atomic_copy(src: Path, dst: Path) -> None:
    tmp = _tmp(dst)
    try:
        shutil.copyfile(src, tmp)
        os.replace(tmp, dst)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise _io_error(dst, exc) from None


def _io_error(path: Path, exc: OSError) -> SynthError:
    if exc.errno == errno.ENOSPC:
        return SynthError(f"{path}: no space left on device while writing")
    if exc.errno in (errno.EACCES, errno.EPERM, errno.EROFS):
        return SynthError(f"{path}: cannot write ({exc.strerror})")
    return SynthError(f"{path}: write failed ({exc.strerror or exc})")


def ensure_dir(path: Path) -> None:
    try:
        path.mkdir(parents=True, exist_ok=True)
    except FileExistsError:
        raise SynthError(f"{path}: exists and is not a folder") from None
    except OSError as exc:
        raise _io_error(path, exc) from None
