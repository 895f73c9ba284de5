"""Which files synth may read on behalf of a spec, and how much of each.

Every file a spec leads to - models and the files they pull in (MTL, textures, glTF buffers),
library tables, texture and environment images, calibration and parameter files - is opened
through :func:`check_file` or :func:`read_bytes`/:func:`read_text`. They refuse, before anything is
opened, what is not a regular file (a FIFO would block the open, ``/dev/zero`` never ends), a file
over its declared bound, and, when reads are *confined*, a path that does not resolve - after
symlinks - inside the read roots.

Reads are confined by the service: in the server while it validates a submission
(:func:`confined`), and in the ``synth generate`` child it starts (``$SYNTH_READ_ROOTS``, the roots
joined by ``os.pathsep``). A refusal names the field and the path as the spec wrote it and says
nothing about what lies outside the roots (whether it exists, is a file, is readable).
"""

from __future__ import annotations

import contextvars
import os
import stat
from contextlib import contextmanager
from pathlib import Path

import yaml

from synth.errors import SynthError

ENV = "SYNTH_READ_ROOTS"
MAX_FILE_BYTES = 1 << 30          # no input file synth reads is larger (a model, an EXR, a table)
MAX_TEXT_BYTES = 64 << 20         # JSON / YAML / CSV / calibration files

_roots: contextvars.ContextVar[tuple[Path, ...] | None] = contextvars.ContextVar("synth_read_roots", default=None)


class OutsideRoots(SynthError):
    """A path that resolves outside the read roots."""


def read_roots() -> tuple[Path, ...] | None:
    """The roots reads are confined to (resolved), or None when reads are not confined."""
    roots = _roots.get()
    if roots is not None:
        return roots
    env = os.environ.get(ENV)
    if env is None:
        return None
    return tuple(Path(os.path.realpath(r)) for r in env.split(os.pathsep) if r)


@contextmanager
def confined(roots):
    """Confine the reads of this thread (and the code it calls) to ``roots``."""
    token = _roots.set(tuple(Path(os.path.realpath(r)) for r in roots))
    try:
        yield
    finally:
        _roots.reset(token)


def child_env(roots) -> dict[str, str]:
    """The environment entry that confines a child process's reads to ``roots``."""
    return {ENV: os.pathsep.join(str(Path(os.path.realpath(r))) for r in roots)}


def inside(path: str | os.PathLike, roots) -> bool:
    real = Path(os.path.realpath(path))
    return any(real == r or r in real.parents for r in roots)


def check_confined(path: str | os.PathLike, where: str) -> None:
    """Refuse ``path`` when reads are confined and it resolves outside the roots (nothing is opened)."""
    roots = read_roots()
    if roots is not None and ("\x00" in str(path) or not inside(path, roots)):
        raise OutsideRoots(f"{where}: {str(path)!r} is outside the server's asset roots")


def check_file(path: str | os.PathLike, where: str, max_bytes: int = MAX_FILE_BYTES, confine: bool = True) -> Path:
    """``path`` as a Path once it is known to be confined (unless ``confine`` is False: a file the
    user names on the command line, not a spec), a regular file and at most ``max_bytes``."""
    if confine:
        check_confined(path, where)
    p = Path(path)
    try:
        st = os.stat(p)
    except FileNotFoundError:
        raise SynthError(f"{where}: cannot read {p}: no such file") from None
    except (OSError, ValueError) as exc:
        raise SynthError(f"{where}: cannot read {p} ({getattr(exc, 'strerror', None) or exc})") from None
    _check_stat(st, p, where, max_bytes)
    return p


def _check_stat(st: os.stat_result, p: Path, where: str, max_bytes: int) -> None:
    if stat.S_ISDIR(st.st_mode):
        raise SynthError(f"{where}: {p} is a folder, not a file")
    if not stat.S_ISREG(st.st_mode):
        raise SynthError(f"{where}: {p} is not a regular file (a FIFO, socket or device)")
    if st.st_size > max_bytes:
        raise SynthError(f"{where}: {p} holds {st.st_size} bytes; at most {max_bytes} are read")


def check_dir(path: str | os.PathLike, where: str) -> Path:
    """``path`` once it is known to be confined and a folder."""
    check_confined(path, where)
    p = Path(path)
    if not p.is_dir():
        raise SynthError(f"{where}: folder not found: {p}")
    return p


def read_bytes(path: str | os.PathLike, where: str, max_bytes: int = MAX_FILE_BYTES, confine: bool = True) -> bytes:
    """The bytes of a confined regular file of at most ``max_bytes`` (checked on the open file too,
    so a file swapped for a FIFO or grown after the check is still refused)."""
    p = check_file(path, where, max_bytes, confine)
    try:
        fd = os.open(p, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0))
    except OSError as exc:
        raise SynthError(f"{where}: cannot read {p} ({exc.strerror or exc})") from None
    with os.fdopen(fd, "rb") as f:
        _check_stat(os.fstat(fd), p, where, max_bytes)
        try:
            data = f.read(max_bytes + 1)
        except OSError as exc:
            raise SynthError(f"{where}: cannot read {p} ({exc.strerror or exc})") from None
    if len(data) > max_bytes:
        raise SynthError(f"{where}: {p} holds more than {max_bytes} bytes")
    return data


def read_text(path: str | os.PathLike, where: str, max_bytes: int = MAX_TEXT_BYTES,
              encoding: str = "utf-8-sig", confine: bool = True) -> str:
    """The text of a confined regular file; a file that is not text is one SynthError."""
    data = read_bytes(path, where, max_bytes, confine)
    if b"\x00" in data:
        raise SynthError(f"{where}: {Path(path)} is not a text file (it holds NUL bytes)")
    try:
        return data.decode(encoding)
    except UnicodeDecodeError as exc:
        raise SynthError(f"{where}: {Path(path)} is not {encoding.split('-')[0].upper()} text "
                         f"(byte {exc.start})") from None


class SpecPath:
    """``Annotated[str, SpecPath()]``: a spec field that names a file or folder. The service
    confines every such field (:func:`spec_paths` finds them; a test makes sure every string field
    of the schema is either one or declared not to be a path). ``names``: a value may instead be
    one of a fixed set of bundled names (``background.environment``)."""

    def __init__(self, names: bool = False):
        self.names = names

    def __repr__(self):
        return f"SpecPath(names={self.names})"


def read_yaml_mapping(path: str | os.PathLike, missing: str, not_mapping: str) -> dict:
    """A YAML file that must hold a mapping (read unconfined: a folder the command was pointed at),
    each failure one line naming the file: ``missing`` when it does not exist, ``not_mapping``
    when it holds something else."""
    p = Path(path)
    if not p.exists():
        raise SynthError(f"{p}: {missing}")
    try:
        data = yaml.safe_load(read_text(p, str(p), confine=False))
    except yaml.YAMLError as exc:
        raise SynthError(f"{p}: not valid YAML ({str(exc).splitlines()[0]})") from None
    if not isinstance(data, dict):
        raise SynthError(f"{p}: {not_mapping}")
    return data


def _marker(tp) -> SpecPath | None:
    import typing
    if typing.get_origin(tp) is typing.Annotated:
        for m in getattr(tp, "__metadata__", ()):
            if isinstance(m, SpecPath):
                return m
    for a in typing.get_args(tp):
        found = _marker(a)
        if found is not None:
            return found
    return None


def field_marker(finfo) -> SpecPath | None:
    """The SpecPath of a pydantic field (on the field itself or inside its type), or None."""
    for m in finfo.metadata:
        if isinstance(m, SpecPath):
            return m
    return _marker(finfo.annotation)


def spec_paths(model, prefix: tuple = ()) -> list[tuple[tuple, str, SpecPath]]:
    """Every (key path, value, marker) of a validated pydantic model whose field is a SpecPath;
    a key path is a tuple of field names and list indices."""
    from pydantic import BaseModel
    out = []

    def walk(value, keys, marker):
        if isinstance(value, BaseModel):
            out.extend(spec_paths(value, keys))
        elif isinstance(value, (list, tuple)):
            for i, v in enumerate(value):
                walk(v, keys + (i,), marker)
        elif isinstance(value, str) and marker is not None:
            out.append((keys, value, marker))

    for fname, finfo in type(model).model_fields.items():
        value, marker = getattr(model, fname), field_marker(finfo)
        if isinstance(value, str) and value in _literals(finfo.annotation):
            continue                        # a keyword of the field ("all", "none"), not a path
        walk(value, prefix + (fname,), marker)
    return out


def _literals(tp) -> set:
    import typing
    if typing.get_origin(tp) is typing.Literal:
        return set(typing.get_args(tp))
    return set().union(*(_literals(a) for a in typing.get_args(tp))) if typing.get_args(tp) else set()


def dotted(keys: tuple) -> str:
    """('background', 'textures', 0) -> 'background.textures[0]'."""
    s = ""
    for k in keys:
        s += f"[{k}]" if isinstance(k, int) else (f".{k}" if s else k)
    return s
