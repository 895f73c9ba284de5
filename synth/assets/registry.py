"""The asset registry: resolves object names and ids (``classes.txt`` order) to models.

A *library* is a folder in the unified layout - ``classes.txt`` plus ``objects/<name>/``
holding ``<name>.obj`` (or .glb/.ply), ``points.xyz`` and ``model_info.json``. The bundled
library is ``assets/`` in the repository. Any user folder of OBJ/GLB/PLY models (loose files
or one sub-folder per model) can be added on top; such models get ids after the library's,
and their surface samples and model info are computed on load.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from synth.assets.model_info import ModelInfo
from synth.confinement import MAX_TEXT_BYTES, check_confined, check_file, read_bytes, read_text
from synth.errors import SynthError
from synth.fileio import atomic_write_text, cache_dir, ensure_dir
from synth.library_format import read_classes, read_object_ids

REPO_ROOT = Path(__file__).resolve().parents[2]
BUNDLED = REPO_ROOT / "assets"
MODEL_SUFFIXES = (".obj", ".glb", ".gltf", ".ply")


@dataclass(frozen=True)
class Asset:
    id: int
    name: str
    mesh_path: Path
    points_path: Path | None
    info: ModelInfo = field(hash=False, compare=False)    # of the model as stored (unscaled)
    scale: float = 1.0

    @property
    def diameter(self) -> float:
        return float(self.info.diameter) * self.scale

    @property
    def extents(self) -> np.ndarray:
        return np.asarray(self.info.extents, float) * self.scale

    @property
    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(min, max) corners of the scaled model's bounding box."""
        return np.asarray(self.info.min, float) * self.scale, np.asarray(self.info.max, float) * self.scale

    def points(self) -> np.ndarray:
        if self.points_path is not None and self.points_path.is_file():
            return np.loadtxt(self.points_path, dtype=np.float64).reshape(-1, 3) * self.scale
        from synth.assets.mesh import model_points
        return model_points(self.mesh_path, self.scale)

    def stable_poses(self) -> list[tuple[np.ndarray, float]]:
        """Resting poses (T_support_obj with the support plane at z=0) and their probabilities."""
        out = []
        for p in self.info.stable_poses:
            T = p.rigid()                           # stored rounded: make it a rotation again
            T[:3, 3] *= self.scale
            out.append((T, float(p.probability)))
        return out


def cached_model_info(mesh: Path) -> ModelInfo:
    """Model info of a mesh without a ``model_info.json`` (DTTD's objects/ folder): computed once,
    cached under :func:`cache_dir` by the mesh file's content hash (a changed file is recomputed)."""
    import hashlib
    from synth.assets.mesh import compute_model_info, load_mesh
    h = hashlib.sha256(read_bytes(mesh, str(mesh))).hexdigest()[:32]
    path = cache_dir() / "model_info" / f"{h}.json"
    if path.is_file():
        try:
            return ModelInfo.from_json(json.loads(path.read_text()))
        except (OSError, ValueError, KeyError, TypeError):
            pass                                # a damaged cache entry is recomputed
    from synth.assets.checks import check_model
    check_model(mesh)
    info = compute_model_info(load_mesh(mesh))
    try:
        ensure_dir(path.parent)
        atomic_write_text(path, json.dumps(info.to_json()) + "\n")
    except SynthError:
        pass                                    # an unwritable cache only costs the recomputation
    return info


def read_model_info(path: Path) -> ModelInfo:
    """A library's ``model_info.json``; corrupt or mistyped is one SynthError naming the file and field."""
    try:
        d = json.loads(read_text(path, str(path), MAX_TEXT_BYTES))
    except ValueError as exc:
        raise SynthError(f"{path}: not valid JSON ({exc})") from None
    if not isinstance(d, dict):
        raise SynthError(f"{path}: must hold a JSON object, not {type(d).__name__}")
    for key, n in (("diameter", 0), ("extents", 3), ("min", 3), ("max", 3)):
        v = d.get(key)
        vals = [v] if n == 0 else v
        if v is None and key != "diameter":
            continue
        if not isinstance(vals, list) or (n and len(vals) != n) or not all(
                isinstance(x, (int, float)) and not isinstance(x, bool) and np.isfinite(x) for x in vals):
            raise SynthError(f"{path}: {key}: expected {'a finite number' if n == 0 else f'{n} finite numbers'}, "
                             f"got {str(v)[:80]!r}")
    if not d["diameter"] > 0:
        raise SynthError(f"{path}: diameter: must be > 0, got {d['diameter']}")
    try:
        info = ModelInfo.from_json(d)
        for p in info.stable_poses:
            if p.T.shape != (4, 4) or not np.isfinite(p.T).all() or not 0 <= float(p.probability) <= 1:
                raise ValueError("a pose is a finite 4x4 T with a probability in [0, 1]")
    except (KeyError, TypeError, ValueError) as exc:
        raise SynthError(f"{path}: stable_poses: {type(exc).__name__}: {exc}") from None
    return info


def _find_model(folder: Path, name: str) -> Path | None:
    for suf in MODEL_SUFFIXES:
        p = folder / f"{name}{suf}"
        if p.is_file():
            return p
    models = sorted(p for p in folder.iterdir() if p.suffix.lower() in MODEL_SUFFIXES)
    return models[0] if models else None


class AssetLibrary:
    """Assets by id and by name."""

    def __init__(self, assets: list[Asset], root: Path | None = None):
        self.root = root
        self.missing: dict[str, str] = {}        # name -> why it was left out (no mesh file)
        self._by_id = {a.id: a for a in assets}
        self._by_name = {a.name: a for a in assets}

    @classmethod
    def load(cls, root: str | Path | None = None) -> "AssetLibrary":
        """A library folder: ``classes.txt`` + ``objects/`` (ids = line numbers), or one with an id
        table ``objects/objectids.csv`` (its ids, consecutive or not), or DTTD's own ``objects/``
        folder as it is (``objectids.csv`` beside the ``NAME/`` folders, no model info: computed once
        and cached outside the folder, see :func:`cached_model_info`). Objects of an id table whose
        mesh file is missing are left out and listed in :attr:`missing`."""
        root = Path(root) if root is not None else BUNDLED
        check_confined(root, "asset_library")
        for table in (root / "classes.txt", root / "objects" / "objectids.csv", root / "objectids.csv"):
            if table.exists() or table.is_symlink():
                check_file(table, str(table), MAX_TEXT_BYTES)
        classes = root / "classes.txt"
        missing: dict[str, str] = {}
        if (root / "objects" / "objectids.csv").is_file() or (root / "objectids.csv").is_file():
            table_file = root / "objects" / "objectids.csv"
            objects_dir = root / "objects"
            if not table_file.is_file():
                table_file, objects_dir = root / "objectids.csv", root
            entries = sorted(read_object_ids(table_file).items())
        else:
            if not classes.is_file():
                raise SynthError(f"{classes}: asset library has no classes.txt (nor objects/objectids.csv)")
            table_file, objects_dir = None, root / "objects"
            entries = list(enumerate(read_classes(root), start=1))
        assets = []
        from synth.assets.checks import check_name
        for i, name in entries:
            check_name(name, f"{table_file or classes}: id {i}" if table_file else f"{classes}: line {i}")
            folder = objects_dir / name
            mesh = _find_model(folder, name) if folder.is_dir() else None
            if table_file is not None and mesh is None:     # an id table may list objects not scanned yet
                missing[name] = f"id {i}: no mesh file in {folder}"
                continue
            if not folder.is_dir():
                raise SynthError(f"{classes}: line {i}: object '{name}' has no folder {folder}")
            if mesh is None:
                raise SynthError(f"{folder}: no model file ({', '.join(MODEL_SUFFIXES)})")
            check_confined(mesh, str(mesh))
            info_path = folder / "model_info.json"
            info = read_model_info(info_path) if info_path.is_file() else cached_model_info(mesh)
            pts = folder / "points.xyz"
            if pts.is_file():
                check_file(pts, str(pts))
            assets.append(Asset(i, name, mesh, pts if pts.is_file() else None, info))
        if not assets:
            raise SynthError(f"{table_file or classes}: no object of the library has a mesh file")
        lib = cls(assets, root)
        lib.missing = missing
        return lib

    def add_folder(self, folder: str | Path) -> "AssetLibrary":
        """A new library with every model under ``folder`` appended (ids continue)."""
        from synth.assets.mesh import compute_model_info, load_mesh
        folder = Path(folder)
        check_confined(folder, "asset_folders")
        if not folder.is_dir():
            raise SynthError(f"{folder}: asset folder not found")
        files = sorted(p for p in folder.rglob("*") if p.suffix.lower() in MODEL_SUFFIXES)
        if not files:
            raise SynthError(f"{folder}: no OBJ/GLB/PLY models in asset folder")
        assets = list(self._by_id.values())
        next_id = max(self._by_id, default=0) + 1
        from synth.assets.checks import check_model, check_name
        for f in files:
            name = f.stem if f.parent == folder else f.parent.name
            check_name(name, str(f))
            if name in self._by_name or any(a.name == name for a in assets):
                raise SynthError(f"{f}: asset name '{name}' is already in the library")
            check_model(f)
            info = compute_model_info(load_mesh(f))
            pts = f.parent / "points.xyz"
            assets.append(Asset(next_id, name, f, pts if pts.is_file() else None, info))
            next_id += 1
        lib = AssetLibrary(assets, self.root)
        lib.missing = dict(self.missing)
        return lib

    def with_scale(self, asset: Asset, scale: float) -> Asset:
        return Asset(asset.id, asset.name, asset.mesh_path, asset.points_path, asset.info, scale)

    def resolve(self, ref: str | int, where: str) -> Asset:
        a = self._by_id.get(ref) if isinstance(ref, int) else self._by_name.get(ref)
        if a is None and ref in self.missing:
            raise SynthError(f"{where}: asset {ref!r} is in the library's id table but has no mesh file "
                             f"({self.missing[ref]})")
        if a is None:
            known = ", ".join(self._by_name)
            raise SynthError(f"{where}: unknown asset {ref!r} (known: {known})")
        return a

    def __iter__(self):
        return iter(sorted(self._by_id.values(), key=lambda a: a.id))

    def __len__(self):
        return len(self._by_id)

    @property
    def names(self) -> list[str]:
        return [a.name for a in self]
