"""File I/O of the ground floor: atomic writes (a temporary file beside the target, then a rename)
and where computed data is cached.

A reader never sees half a file; an interrupted write leaves only a hidden temporary
``.<name>.tmp.<host>.<pid>.<token>`` beside the target. The name says who wrote it, so a later
run (on any machine sharing the folder) removes only temporaries whose writer is gone
(:func:`temporary_owner_alive`), never the in-flight files of a live worker. A full disk or a
missing permission becomes one SynthError line naming the file.
"""

from __future__ import annotations

import errno
import os
import re
import secrets
import shutil
import socket
import time
from pathlib import Path

from synth.errors import SynthError


HOST = re.sub(r"[^A-Za-z0-9_-]", "-", socket.gethostname())[:64] or "host"
_TMP_RE = re.compile(r"^\.(?P<target>.+)\.tmp(?:\.(?P<host>[A-Za-z0-9_-]+)\.(?P<pid>\d+)\.(?P<token>[0-9a-f]+)"
                     r"|(?P<oldpid>\d+))$")
# A temporary written on another machine whose owner cannot be asked is stale after this long
# (a frame's files are written in milliseconds; only a dead writer leaves one this old).
REMOTE_STALE_S = 15 * 60


def temporary_path(path: Path) -> Path:
    return path.with_name(f".{path.name}.tmp.{HOST}.{os.getpid()}.{secrets.token_hex(4)}")


def parse_temporary(name: str) -> tuple[str, int] | None:
    """(host, pid) of a temporary's writer from its file name; None if it is not a temporary.
    Names of older versions (``.x.tmp<pid>``) are read as written on this host."""
    m = _TMP_RE.match(name)
    if m is None:
        return None
    if m.group("oldpid"):
        return HOST, int(m.group("oldpid"))
    return m.group("host"), int(m.group("pid"))


def pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    try:                                  # a zombie has exited: its files are orphans
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except (OSError, IndexError):
        return True


def temporary_owner_alive(path: Path, live: set[tuple[str, int]] = frozenset()) -> bool:
    """Whether the process that is writing temporary ``path`` may still be running: on this host
    asked by pid; on another host only ``live`` (host, pid) pairs known to the caller count,
    else the file's age decides."""
    owner = parse_temporary(path.name)
    if owner is None:
        return True
    host, pid = owner
    if host == HOST:
        return pid_alive(pid)
    if owner in live:
        return True
    try:
        return time.time() - path.stat().st_mtime < REMOTE_STALE_S
    except FileNotFoundError:
        return False


# Test hook (like render_farm's SYNTH_INJECT_FAULT): comma-separated file-name patterns
# (fnmatch) whose atomic writes fail as on a full disk (ENOSPC), in every process of a run.
DISK_FULL_ENV = "SYNTH_INJECT_DISK_FULL"


def _injected_disk_full(path: Path) -> bool:
    pats = os.environ.get(DISK_FULL_ENV)
    if not pats:
        return False
    from fnmatch import fnmatch
    return any(p and fnmatch(path.name, p) for p in pats.split(","))


def atomic_write_bytes(path: Path, data: bytes) -> None:
    tmp = temporary_path(path)
    try:
        with open(tmp, "wb") as f:
            if _injected_disk_full(path):
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(tmp))
            f.write(data)
        os.replace(tmp, path)
    except OSError as exc:
        _discard(tmp)
        raise _io_error(path, exc) from None


def save_figure(fig, path: Path, dpi: int) -> None:
    """A matplotlib figure as a PNG at ``path``, written atomically; the figure is closed."""
    import io

    import matplotlib.pyplot as plt
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    plt.close(fig)
    atomic_write_bytes(Path(path), buf.getvalue())


def atomic_write_text(path: Path, text: str) -> None:
    atomic_write_bytes(path, text.encode())


def atomic_copy(src: Path, dst: Path) -> None:
    tmp = temporary_path(dst)
    try:
        shutil.copyfile(src, tmp)
        os.replace(tmp, dst)
    except OSError as exc:
        _discard(tmp)
        raise _io_error(dst, exc) from None


def _discard(tmp: Path) -> None:
    """Remove a temporary after a failed write; on a read-only filesystem (where the write failed
    in the first place) or a vanished folder there is nothing to remove, and that is no new error."""
    try:
        tmp.unlink(missing_ok=True)
    except OSError:
        pass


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


def cache_dir() -> Path:
    """Where computed data is cached (model info, sensor tables; never inside a user's
    library): ``$SYNTH_CACHE_DIR``, else ``$XDG_CACHE_HOME/synth``, else ``~/.cache/synth``."""
    if os.environ.get("SYNTH_CACHE_DIR"):
        return Path(os.environ["SYNTH_CACHE_DIR"])
    base = Path(os.environ["XDG_CACHE_HOME"]) if os.environ.get("XDG_CACHE_HOME") else Path.home() / ".cache"
    return base / "synth"
