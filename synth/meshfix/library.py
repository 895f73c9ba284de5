"""Adding a repaired object to an asset library folder.

Library format (shared with the asset registry)::

    LIBRARY/
      classes.txt            one object name per line; id = 1-based line number
      objects/<name>/        <name>.obj, <name>.mtl, texture, points.xyz, model_info.json

An object is copied into ``objects/.tmp-*`` inside the library and renamed into place,
then its name is appended to ``classes.txt`` (rewritten atomically), under a lock file.
"""

from __future__ import annotations

import fcntl
import json
import os
import shutil
import tempfile
from pathlib import Path

from synth.dataset.layout import DTTDWriter
from synth.dataset.layout import read_classes as _read_classes
from synth.errors import SynthError

REQUIRED = ("points.xyz", "model_info.json")
NAME_CHARS = set("abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789_-.")


def read_classes(library: Path) -> list[str]:
    """The library's class list (none yet without a classes.txt)."""
    return _read_classes(library, required=False)


def _object_name(src: Path) -> str:
    info_path = src / "model_info.json"
    try:
        info = json.loads(info_path.read_text())
    except (OSError, ValueError) as exc:
        raise SynthError(f"{info_path}: cannot read model_info.json ({exc})") from None
    name = info.get("name")
    if not name:
        objs = sorted(src.glob("*.obj"))
        if len(objs) != 1:
            raise SynthError(f"{info_path}: name: missing, and {src} does not hold exactly one .obj")
        name = objs[0].stem
    return str(name)


def add_object(src: Path, library: Path, name: str | None = None) -> tuple[int, str]:
    """Copy a repair output folder into ``library`` under ``name``; return (id, name)."""
    src, library = Path(src), Path(library)
    if not src.is_dir():
        raise SynthError(f"{src}: no such directory (expected a 'synth repair' output)")
    for req in REQUIRED:
        if not (src / req).is_file():
            raise SynthError(f"{src / req}: missing (expected a 'synth repair' output)")
    old_name = _object_name(src)
    name = name or old_name
    if not name or set(name) - NAME_CHARS or name.startswith("."):
        raise SynthError(f"--name: '{name}' must use letters, digits, '_', '-' or '.'")
    if not (src / f"{old_name}.obj").is_file():
        raise SynthError(f"{src / (old_name + '.obj')}: missing mesh file")
    if library.exists() and not library.is_dir():
        raise SynthError(f"{library}: --library exists and is not a directory")
    (library / "objects").mkdir(parents=True, exist_ok=True)
    with open(library / ".lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        classes = read_classes(library)
        if name in classes or (library / "objects" / name).exists():
            raise SynthError(f"{library / 'classes.txt'}: name: '{name}' is already in the library "
                             f"(id {classes.index(name) + 1 if name in classes else '?'}); choose another --name")
        tmp = Path(tempfile.mkdtemp(prefix=".tmp-", dir=library / "objects"))
        try:
            for item in src.iterdir():
                if not item.is_file() or item.name in ("report.json", "before_after.png"):
                    continue
                target = item.name
                if item.stem == old_name and item.suffix in (".obj", ".mtl", ".png"):
                    target = f"{name}{item.suffix}"
                shutil.copy2(item, tmp / target)
            _rename_material_refs(tmp, old_name, name)
            info_path = tmp / "model_info.json"
            info = json.loads(info_path.read_text())
            info["name"] = name
            info_path.write_text(json.dumps(info, indent=2) + "\n")
            os.rename(tmp, library / "objects" / name)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        new_classes = classes + [name]
        DTTDWriter(library).write_classes(new_classes)          # atomically, as every class list
    return len(new_classes), name


def _rename_material_refs(folder: Path, old: str, new: str) -> None:
    """Point the copied OBJ at the renamed MTL and the MTL at the renamed texture."""
    if old == new:
        return
    obj = folder / f"{new}.obj"
    mtl = folder / f"{new}.mtl"
    if obj.is_file():
        text = obj.read_text()
        obj.write_text(text.replace(f"mtllib {old}.mtl", f"mtllib {new}.mtl", 1))
    if mtl.is_file():
        mtl.write_text(mtl.read_text().replace(f"map_Kd {old}.png", f"map_Kd {new}.png"))
