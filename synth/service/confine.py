"""Confinement of the paths a spec submitted over HTTP may name.

A spec names folders and files in ``asset_library``, ``asset_folders``, ``background.textures``,
``background.environment`` (where an entry is not one of the bundled map names) and
``sensor.params_file``. Over HTTP
each must lie inside one of the server's ``--assets-root`` folders: a relative path is taken
relative to the first root; ``..`` is refused outright; an absolute path must be inside a root;
and the path is resolved through symlinks before the check, so a link pointing out of a root is
refused too. Accepted paths are rewritten to their resolved absolute form in the job's spec, so
the child process reads exactly what was checked.
"""

from __future__ import annotations

import os
from pathlib import Path

from synth.errors import SynthError


class PathRefused(SynthError):
    def __init__(self, name: str, field: str, message: str):
        super().__init__(f"{name}: {field}: {message}")
        self.field = field


def _bundled_env_names() -> set[str]:
    from synth.sampling.background import BUNDLED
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


def confine_spec(data: dict, roots: list[Path], name: str) -> dict:
    """A copy of the spec mapping with every path checked and made absolute; PathRefused otherwise."""
    import copy
    data = copy.deepcopy(data)
    if data.get("asset_library") is not None:
        data["asset_library"] = confine_path(data["asset_library"], roots, name, "asset_library")
    folders = data.get("asset_folders")
    if isinstance(folders, list):
        data["asset_folders"] = [confine_path(v, roots, name, f"asset_folders[{i}]") for i, v in enumerate(folders)]
    sensor = data.get("sensor")
    if isinstance(sensor, dict) and "params_file" in sensor:
        data["sensor"]["params_file"] = confine_path(sensor["params_file"], roots, name, "sensor.params_file")
    bg = data.get("background")
    if isinstance(bg, dict):
        if isinstance(bg.get("textures"), list):
            bg["textures"] = [confine_path(v, roots, name, f"background.textures[{i}]")
                              for i, v in enumerate(bg["textures"])]
        env = bg.get("environment")
        if isinstance(env, list):
            known = _bundled_env_names()
            bg["environment"] = [v if isinstance(v, str) and v in known else
                                 confine_path(v, roots, name, f"background.environment[{i}]")
                                 for i, v in enumerate(env)]
    return data
