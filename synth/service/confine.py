"""Confinement of the paths a spec submitted over HTTP may name.

A spec names folders and files in every field the schema marks as a path (``SpecPath``:
``asset_library``, ``asset_folders``, ``background.textures``, ``background.environment`` where an
entry is not one of the bundled map names, ``sensor.params.calibration_file``, ...) and in
``sensor.params_file``. Over HTTP
each must lie inside one of the server's ``--assets-root`` folders: a relative path is taken
relative to the first root; ``..`` is refused outright; an absolute path must be inside a root;
and the path is resolved through symlinks before the check, so a link pointing out of a root is
refused too. Accepted paths are rewritten to their resolved absolute form in the job's spec, so
the child process reads exactly what was checked.

That checks the paths the spec names. The files they lead to - models, the MTL files and textures
a model pulls in, library tables, images - are confined where they are opened
(:mod:`synth.confinement`): the server validates a submission with reads confined to
:func:`read_roots`, and its ``synth generate`` children run with ``$SYNTH_READ_ROOTS`` set to them.
"""

from __future__ import annotations

import copy
import os
from pathlib import Path

from synth.assets.registry import BUNDLED
from synth.confinement import dotted, spec_paths
from synth.errors import SynthError


class PathRefused(SynthError):
    def __init__(self, name: str, field: str, message: str):
        super().__init__(f"{name}: {field}: {message}")
        self.field = field


def _bundled_env_names() -> set[str]:
    return {p.stem for p in (BUNDLED / "environments").glob("*.exr")}


def confine_path(value: str, roots: list[Path], name: str, field: str) -> str:
    if not isinstance(value, str) or not value:
        raise PathRefused(name, field, "must be a non-empty path")
    if "\x00" in value:
        raise PathRefused(name, field, "path holds a NUL byte")
    p = Path(value)
    if ".." in p.parts:
        raise PathRefused(name, field, f"{value!r}: '..' is not allowed in paths submitted to the service")
    if not roots:
        raise PathRefused(name, field, f"{value!r}: this server accepts no asset paths (start it with --assets-root)")
    real_roots = [Path(os.path.realpath(r)) for r in roots]
    target = p if p.is_absolute() else real_roots[0] / p
    real = Path(os.path.realpath(target))
    for r in real_roots:
        if real == r or r in real.parents:
            return str(real)
    lexical = Path(os.path.normpath(target if p.is_absolute() else Path(roots[0]) / p))
    inside = any(lexical == Path(r) or Path(r) in lexical.parents for r in list(roots) + real_roots)
    why = "resolves (through a symlink) outside the asset roots" if inside else "is outside the asset roots"
    raise PathRefused(name, field, f"{value!r} {why} ({', '.join(map(str, roots))})")


def read_roots(roots: list[Path]) -> list[Path]:
    """What the server and its jobs may read on a spec's behalf: the asset roots and the bundled assets."""
    return [*roots, BUNDLED]


def confine_params_file(data: dict, roots: list[Path], name: str) -> dict:
    """``sensor.params_file`` is read before the spec is parsed: confined and made absolute first."""
    sensor = data.get("sensor")
    if isinstance(sensor, dict) and "params_file" in sensor:
        data = copy.deepcopy(data)
        data["sensor"]["params_file"] = confine_path(sensor["params_file"], roots, name, "sensor.params_file")
    return data


def confine_spec(spec, roots: list[Path], name: str) -> dict:
    """The spec's mapping with every path field (every :class:`SpecPath` of the schema, wherever it
    is: the spec, the sensor's parameters, anything added later) checked and made absolute;
    PathRefused naming the field otherwise. Nothing is opened."""
    data = spec.model_dump(mode="json")
    known = None
    for keys, value, marker in spec_paths(spec):
        if marker.names:
            known = _bundled_env_names() if known is None else known
            if value in known:
                continue
        target = data
        for k in keys[:-1]:
            target = target[k]
        target[keys[-1]] = confine_path(value, roots, name, dotted(keys))
    return data
