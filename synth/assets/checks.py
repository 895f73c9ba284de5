"""What a model, its textures and its name must satisfy before anything is rendered from it.

``synth validate`` and ``synth generate`` both run these (through the registry and
``check_spec``), so a model that would render wrong - untextured because its texture is
missing or corrupt, inside-out, flat, degenerate, at absurd coordinates - or a name that
would write outside the output folder is refused with one line naming the file.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np

from synth.assets.images import MAX_IMAGE_BYTES, check_image_header
from synth.confinement import check_confined, inside, read_bytes
from synth.errors import SynthError

MAX_COORDINATE = 1e5          # model units (a millimetre model of a 100 m object still fits)
_NAME = re.compile(r"^[^\x00-\x1f\x7f/\\,\"]+$")    # ',' and '"' would break objectids.csv's "id,name" rows


def check_name(name: str, where: str, what: str = "object name") -> str:
    """An object, class, scene or camera name is one safe path component: no separators, no
    ``.``/``..``, no control characters, not hidden, at most 128 characters."""
    if not isinstance(name, str) or not name or not _NAME.match(name) or name in (".", "..") \
            or name.startswith(".") or name != name.strip() or len(name) > 128:
        raise SynthError(f"{where}: invalid {what} {str(name)[:200]!r} (one folder name: no '/', '\\', ',', '\"', '..', control "
                         f"characters, leading dot or surrounding spaces; at most 128 characters)")
    return name


def _reference(model: Path, declared_in: Path, ref: str, what: str) -> Path:
    """The file a model's ``ref`` names (relative to the declaring file's folder), refused unless
    it resolves - after symlinks - inside the model's folder (where the loader looks) and, when reads
    are confined, inside the read roots; nothing outside is opened or described."""
    where = f"{model}: {what}"
    if "\x00" in ref or Path(ref).is_absolute() or ".." in Path(ref).parts:
        raise SynthError(f"{where}: {ref!r} is not a path inside the model's folder (absolute paths and '..' "
                         f"are refused; put the file beside the model)")
    target = declared_in.parent / ref
    if not inside(target, [Path(os.path.realpath(model.parent))]):
        raise SynthError(f"{where}: {ref!r} resolves (through a symlink) outside the model's folder")
    check_confined(target, where)
    return target


def model_references(path: Path) -> list[tuple[str, Path, str, Path]]:
    """Every file an OBJ pulls in: (keyword, declaring file, name as written, path) for each
    ``mtllib`` and each texture map of its materials; each one confined (see :func:`_reference`).
    A missing material file is an error; a missing texture is listed (check_textures names it)."""
    path = Path(path)
    if path.suffix.lower() != ".obj":
        return []
    out = []
    text = read_bytes(path, str(path)).decode("latin-1")       # a binary OBJ is the loader's to refuse
    mtls = [line.split(None, 1)[1].strip() for line in text.splitlines()
            if line.startswith("mtllib") and len(line.split(None, 1)) == 2]
    for m in mtls:
        mtl = _reference(path, path, m, f"material file {m} (mtllib)")
        if not mtl.is_file():
            raise SynthError(f"{path}: material file {m} (mtllib) is missing")
        out.append(("mtllib", path, m, mtl))
        for line in read_bytes(mtl, f"{path}: material file {m}").decode("latin-1").splitlines():
            parts = line.split()
            if parts and parts[0].lower().startswith("map_") and len(parts) > 1:
                out.append((parts[0], mtl, parts[-1],
                            _reference(path, mtl, parts[-1], f"texture {parts[-1]} ({parts[0]} in {mtl.name})")))
    return out


def obj_textures(path: Path) -> list[tuple[Path, str, Path]]:
    """(material file, map keyword, texture path) for every texture an OBJ's materials name."""
    return [(decl, key, p) for key, decl, _, p in model_references(path) if key != "mtllib"]


def check_textures(path: Path) -> None:
    """Every texture an OBJ's material names exists and decodes (else the model would render
    untextured and the dataset would ship a dangling map)."""
    if path.suffix.lower() != ".obj":
        return
    import cv2
    for mtl, key, tex in obj_textures(path):
        what = f"{path}: texture {tex.name} ({key} in {mtl.name})"
        if not tex.exists():
            raise SynthError(f"{what} is missing")
        data = np.frombuffer(read_bytes(tex, what, MAX_IMAGE_BYTES), np.uint8)
        check_image_header(data, tex)
        if not len(data) or cv2.imdecode(data, cv2.IMREAD_UNCHANGED) is None:
            raise SynthError(f"{what} cannot be read (corrupt or not an image)")


def check_geometry(path: Path, vertices: np.ndarray, faces: np.ndarray) -> None:
    """A solid the samplers can rest on a table and the renderers draw: finite, sane coordinates,
    surface area, a hull with volume, and faces wound outwards."""
    V = np.asarray(vertices, np.float64)
    F = np.asarray(faces, np.int64)
    if not np.isfinite(V).all():
        raise SynthError(f"{path}: model has non-finite vertex coordinates (NaN or infinity)")
    used = V[np.unique(F)] if len(F) else V
    if np.abs(used).max(initial=0.0) > MAX_COORDINATE:
        raise SynthError(f"{path}: model coordinates reach {np.abs(used).max():.3g} (at most {MAX_COORDINATE:g} "
                         f"model units; scale it with objects[].scale or repair it)")
    if len(F) < 4:
        raise SynthError(f"{path}: model has {len(F)} face(s); a solid needs at least 4 (synth repair can close it)")
    tri = V[F]
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    area = 0.5 * float(np.linalg.norm(cross, axis=1).sum())
    size = float(np.linalg.norm(used.max(0) - used.min(0)))
    if not area > 1e-12 * max(size, 1e-12) ** 2 or size <= 0:
        raise SynthError(f"{path}: model has no surface area (all faces degenerate)")
    from scipy.spatial import ConvexHull
    try:
        hull = ConvexHull(used)
        hull_volume = float(hull.volume)
    except Exception:                       # Qhull: coplanar / collinear points
        hull_volume = 0.0
    if not hull_volume > 1e-6 * size ** 3:
        raise SynthError(f"{path}: model is flat (no volume): it cannot rest on a table or be seen as a solid")
    signed = float(np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum()) / 6.0
    if signed < -0.1 * hull_volume:
        raise SynthError(f"{path}: model's faces are wound inwards (negative volume): it would render inside "
                         f"out; flip its faces or run synth repair")


def check_model(path: Path) -> None:
    """Read a model once (full precision, as the renderers' loader reads it) and check its
    textures and geometry."""
    from synth.assets.mesh import read_model
    path = Path(path)
    check_confined(path, str(path))
    if not path.is_file():
        raise SynthError(f"{path}: model file not found")
    check_textures(path)
    mesh = read_model(path)
    check_geometry(path, mesh.vertices, mesh.faces)
