"""The unified layout (DTTD's), owned by this one module: writer and reader.

```
ROOT/
  classes.txt                      one object name per line; id = line number
  train_data_list.txt, test_data_list.txt   "<scene>/data/<NNNNN>"
  objects/<name>/<name>.obj (+ .mtl, texture), points.xyz, model_info.json
  cameras/<camera>/intrinsic.txt, distortion.txt
  data/<scene>/scene_meta.yaml     cam_scale 0.001, camera, num_frames, objects
  data/<scene>/data/NNNNN_color.jpg | _depth.png | _label.png | _meta.json
  synth_run.json                   what produced the folder (refuses foreign reruns)
```
``NNNNN_meta.json`` holds DTTD's four keys with their exact meaning - ``objects`` (ids present
in the label image), ``object_poses`` (``{"<id>": T_cam_obj}``, OpenCV axes, metres),
``intrinsic`` (3x3) and ``distortion`` (OpenCV coefficients, ``[]`` for pinhole) - plus extra
ground truth under other keys. A frame is complete once its meta file exists: it is written last.
The writer takes a :class:`FrameRecord`, whoever produced it: a renderer or a real capture.
"""

from __future__ import annotations

import fcntl
import json
import os
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np
import yaml

from synth.assets.checks import check_name, model_references
from synth.confinement import read_text, read_yaml_mapping
from synth.dataset.encode import encode_jpeg, encode_png  # noqa: F401  (the layout's encoders)
from synth.fileio import (atomic_copy, atomic_write_bytes, atomic_write_text, ensure_dir, parse_temporary,
                              temporary_owner_alive)
from synth.errors import SynthError
from synth.library_format import JPEG_QUALITY, object_table, read_classes  # noqa: F401  (the layout's readers of them)

if TYPE_CHECKING:  # the assets package reads classes.txt through this module
    from synth.assets.model_info import ModelInfo
    from synth.spec import Spec

CAM_SCALE = 0.001
DTTD_KEYS = ("objects", "object_poses", "intrinsic", "distortion")


@dataclass
class Visibility:
    visible_pixels: int                       # labelled pixels
    visible_fraction: float | None = None     # visible / unoccluded pixels (BOP's visib_fract)

    def to_json(self) -> dict:
        d: dict[str, Any] = {"visible_pixels": self.visible_pixels}
        if self.visible_fraction is not None:
            d["visible_fraction"] = self.visible_fraction
        return d


@dataclass
class FrameTruth:
    """Ground truth beyond DTTD's four keys (extra keys of ``NNNNN_meta.json`` that DTTD's
    loaders ignore). Every field is optional: a real capture knows fewer of them."""

    camera_pose: np.ndarray | None = None                 # T_world_cam (4x4)
    object_names: dict[int, str] | None = None
    visibility: dict[int, Visibility] | None = None       # objects with visible pixels
    bbox_visible: dict[int, tuple[int, int, int, int]] | None = None   # x, y, w, h of the labels
    seed: dict[str, int] | None = None                    # spec_seed, scene, frame
    lighting: dict[str, Any] | None = None                # preset, lights, ambient, environment
    sensor: dict[str, Any] | None = None                  # what the sensor model reports

    KEYS = ("camera_pose", "object_names", "visibility", "bbox_visible", "seed", "lighting", "sensor")

    def to_json(self) -> dict:
        out: dict[str, Any] = {}
        if self.camera_pose is not None:
            out["camera_pose"] = np.asarray(self.camera_pose).tolist()
        if self.object_names is not None:
            out["object_names"] = {str(k): v for k, v in self.object_names.items()}
        if self.visibility is not None:
            out["visibility"] = {str(k): v.to_json() for k, v in self.visibility.items()}
        if self.bbox_visible is not None:
            out["bbox_visible"] = {str(k): list(v) for k, v in self.bbox_visible.items()}
        for k in ("seed", "lighting", "sensor"):
            if getattr(self, k) is not None:
                out[k] = getattr(self, k)
        return out

    @classmethod
    def from_json(cls, d: dict) -> "FrameTruth | None":
        if not any(k in d for k in cls.KEYS):
            return None
        ints = lambda m: {int(k): v for k, v in m.items()} if m is not None else None   # noqa: E731
        vis = d.get("visibility")
        return cls(camera_pose=np.asarray(d["camera_pose"], float) if "camera_pose" in d else None,
                   object_names=ints(d.get("object_names")),
                   visibility=None if vis is None else {int(k): Visibility(v["visible_pixels"], v.get("visible_fraction"))
                                                        for k, v in vis.items()},
                   bbox_visible={int(k): tuple(v) for k, v in d["bbox_visible"].items()} if "bbox_visible" in d else None,
                   seed=d.get("seed"), lighting=d.get("lighting"), sensor=d.get("sensor"))


@dataclass(eq=False)
class FrameMeta:
    """A frame's ``NNNNN_meta.json``, typed: DTTD's four keys with their exact meaning, the
    synthetic ground truth (:class:`FrameTruth`) and any other keys a producer added (``extra``)."""

    objects: list[int]                        # ids present in the label image
    object_poses: dict[int, np.ndarray]       # id -> T_cam_obj (4x4, OpenCV, metres)
    intrinsic: np.ndarray                     # 3x3
    distortion: list[float]                   # OpenCV order, [] = pinhole
    truth: FrameTruth | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    def to_json(self) -> dict:
        meta = {
            "objects": [int(i) for i in self.objects],
            "object_poses": {str(i): np.asarray(self.object_poses[i], float).tolist() for i in self.objects},
            "intrinsic": np.asarray(self.intrinsic, float).tolist(),
            "distortion": [float(d) for d in self.distortion],
        }
        if self.truth is not None:
            meta.update(self.truth.to_json())
        meta.update(self.extra)
        return meta

    def encode(self) -> bytes:
        return (json.dumps(self.to_json(), indent=1, allow_nan=False) + "\n").encode()

    @classmethod
    def from_json(cls, d: dict, where: str = "meta") -> "FrameMeta":
        missing = [k for k in DTTD_KEYS if k not in d]
        if missing:
            raise SynthError(f"{where}: missing {', '.join(missing)}")
        try:
            meta = cls([int(i) for i in d["objects"]],
                       {int(k): np.asarray(v, float) for k, v in d["object_poses"].items()},
                       np.asarray(d["intrinsic"], float), [float(x) for x in d["distortion"]],
                       FrameTruth.from_json(d), {k: v for k, v in d.items() if k not in DTTD_KEYS and k not in FrameTruth.KEYS})
        except (TypeError, ValueError, AttributeError, KeyError, OverflowError) as exc:
            raise SynthError(f"{where}: malformed objects / object_poses / intrinsic / distortion "
                             f"({type(exc).__name__}: {str(exc)[:120]})") from None
        return meta

    def name(self, oid: int) -> str:
        """The object's name where the frame records it, else its id as text."""
        names = self.truth.object_names if self.truth is not None else None
        names = names if names is not None else {int(k): v for k, v in self.extra.get("object_names", {}).items()}
        return names.get(int(oid), str(oid))

    def __eq__(self, other) -> bool:
        return isinstance(other, FrameMeta) and self.to_json() == other.to_json()


@dataclass
class FrameRecord:
    """One frame in the unified layout, independent of its source."""

    scene: str
    frame: int
    color: np.ndarray                 # (H, W, 3) uint8 RGB
    depth_mm: np.ndarray              # (H, W) uint16, 0 = no depth
    label: np.ndarray                 # (H, W) uint16 class ids, 0 = background
    poses: dict[int, np.ndarray]      # class id -> T_cam_obj (4x4, metres, OpenCV)
    intrinsic: np.ndarray             # 3x3
    distortion: list[float]           # OpenCV order, [] = pinhole
    extra: dict[str, Any] = field(default_factory=dict)   # meta keys beyond DTTD's and the truth's
    amodal: dict[int, np.ndarray] = field(default_factory=dict)   # class id -> uint8 0/1 mask
    present: list[int] | None = None    # ids in the label image, when the producer already knows them
    truth: FrameTruth | None = None     # synthetic ground truth beyond DTTD's keys

    def objects(self) -> list[int]:
        """Ids present in the label image (fully hidden objects are dropped, as in DTTD)."""
        if self.present is None:
            ids = np.flatnonzero(np.bincount(self.label.ravel(), minlength=1))
            self.present = [int(i) for i in ids if i != 0 and int(i) in self.poses]
        return self.present

    def frame_meta(self) -> FrameMeta:
        objs = self.objects()
        return FrameMeta(objs, {i: self.poses[i] for i in objs}, self.intrinsic, list(self.distortion), self.truth,
                         self.extra)

    def meta(self) -> dict:
        """The meta file's JSON."""
        return self.frame_meta().to_json()


def _input_path(key: str) -> str:
    """An input file's name as the run record keys it ("bundled:objects/x/x.obj" or absolute)."""
    if key.startswith("bundled:"):
        from synth.assets.registry import BUNDLED
        return str(BUNDLED / key[len("bundled:"):])
    return key


RUN_FILE = "synth_run.json"
SWEEP_FILE = "sweep.json"


def is_test_scene(index: int, test_fraction: float) -> bool:
    """The train/test split, by scene (scenes are independent random draws, so every k-th is as
    good as any): exactly ``test_fraction`` of any prefix of scenes, stable when a set is extended."""
    return int(np.floor((index + 1) * test_fraction + 1e-9)) > int(np.floor(index * test_fraction + 1e-9))


# --- names of a generated dataset's scenes and camera (from its spec) ---------------------------

def scene_name(spec: "Spec", s: int) -> str:
    """``<dataset.name>_synthetic_<NNNNN>``: DTTD's loaders route frames whose list line contains
    "synthetic" to synthetic-only augmentation (real backgrounds pasted behind the label mask), so
    every generated scene carries the word (once: a dataset name that has it is used as it is)."""
    name = spec.dataset.name
    return f"{name}_{s:05d}" if "synthetic" in name.lower() else f"{name}_synthetic_{s:05d}"


def scene_index(spec: "Spec", folder: str) -> int | None:
    """The scene number of a scene folder named by :func:`scene_name` (None for any other name)."""
    prefix = scene_name(spec, 0)[:-5]
    tail = folder[len(prefix):]
    # five digits, more from scene 100000 on (``{s:05d}``), never a padded longer number
    ok = folder.startswith(prefix) and tail.isdigit() and (len(tail) == 5 or (len(tail) > 5 and tail[0] != "0"))
    return int(tail) if ok else None


def camera_name(spec: "Spec") -> str:
    return spec.camera.preset if spec.camera.preset != "custom" else "custom"


def list_line(scene: str, frame: int) -> str:
    """A frame's line in ``train_data_list.txt`` / ``test_data_list.txt``."""
    return f"{scene}/data/{frame_stem(frame)}"


def parse_list_line(line: str) -> tuple[str, int]:
    """(scene, frame) of a list-file line."""
    scene, _, stem = line.strip().rpartition("/data/")
    if not scene or not stem.isdigit():
        raise SynthError(f"list line {line.strip()!r}: expected '<scene>/data/<NNNNN>'")
    return scene, int(stem)


def holds_run(folder: str | Path) -> bool:
    """Whether ``folder`` holds a dataset written by ``synth generate`` (its run record)."""
    return (Path(folder) / RUN_FILE).is_file()


def holds_sweep(folder: str | Path) -> bool:
    return (Path(folder) / SWEEP_FILE).is_file()


def write_sweep_index(folder: str | Path, spec_name: str, variants: list[dict], **extra) -> None:
    """``sweep.json``: the spec and each variant's label, swept values and sub-folder (``extra``:
    more top-level keys, e.g. the job's)."""
    atomic_write_text(Path(folder) / SWEEP_FILE,
                      json.dumps({"spec": spec_name, **extra, "variants": variants}, indent=1) + "\n")


def read_sweep_index(folder: str | Path) -> dict:
    return json.loads((Path(folder) / SWEEP_FILE).read_text())


def layout_frames(reader, frames: int | None = None) -> list[tuple[str, int]]:
    """Complete frames of a layout dataset in export order: scenes sorted, frames ascending."""
    out = [(sc, f) for sc in reader.scenes() for f in reader.frames(sc)]
    if not out:                 # frames written, scene metadata not (yet): still exportable
        d = reader.root / "data"
        scenes = sorted(p.name for p in d.iterdir() if (p / "data").is_dir()) if d.is_dir() else []
        out = [(sc, f) for sc in scenes for f in reader.frames(sc)]
    return out if frames is None else out[:frames]


def frame_stem(frame: int) -> str:
    return f"{frame:05d}"


# A frame's files, one table (as the BOP toolkit's path templates): kind -> name template.
FRAME_FILES = {
    "color": "{stem}_color.jpg",
    "depth": "{stem}_depth.png",
    "label": "{stem}_label.png",
    "amodal": "{stem}_amodal_{obj}.png",       # the full silhouette of object id ``obj``
    "meta": "{stem}_meta.json",                # written last: its presence marks the frame complete
}
META_GLOB = "[0-9][0-9][0-9][0-9][0-9]_meta.json"     # the meta files of a scene's frames folder


def meta_frame(name: str) -> int | None:
    """The frame number of a meta file's name (``NNNNN_meta.json``), None for any other name."""
    suffix = FRAME_FILES["meta"].format(stem="")
    head = name[:-len(suffix)] if name.endswith(suffix) else ""
    return int(head) if head.isdigit() and len(head) >= 5 else None


def frame_file(kind: str, frame: int, obj: int | None = None) -> str:
    """The file name of a frame's ``kind`` (a key of :data:`FRAME_FILES`)."""
    return FRAME_FILES[kind].format(stem=frame_stem(frame), obj=obj)


def complete_frames(frame_dir: str | Path) -> list[int]:
    """The frames of a scene's frames folder (``data/<scene>/data``) that are complete (have a
    meta file), ascending."""
    return sorted(int(p.name[:5]) for p in Path(frame_dir).glob(META_GLOB))


def frame_files(frame_dir: str | Path, frame: int) -> list[Path]:
    """Every file of one frame in its folder, by name."""
    return sorted(Path(frame_dir).glob(f"{frame_stem(frame)}_*"))


def read_frame_objects(frame_dir: str | Path, frame: int) -> list[int]:
    """The object ids a complete frame's meta lists."""
    return json.loads((Path(frame_dir) / frame_file("meta", frame)).read_text())["objects"]


def _scaled_model(path: Path, scale: float, name: str) -> dict[str, bytes]:
    """The model scaled by ``scale`` (poses in the layout stay rigid), written by trimesh with
    what it holds - texture coordinates, materials and their images, per-vertex colours,
    normals: file name -> bytes (an OBJ comes with its .mtl and textures, named for ``name``)."""
    import trimesh
    mesh = trimesh.load(path, force="mesh", process=False)     # as load_mesh reads it
    mesh.apply_scale(scale)
    suffix = path.suffix.lower()
    if suffix == ".obj":
        from trimesh.exchange.obj import export_obj
        text, files = export_obj(mesh, include_color=True, include_texture=True, return_texture=True,
                                 mtl_name=f"{name}.mtl")
        return {f"{name}.obj": text.encode(), **files}
    return {f"{name}{path.suffix}": mesh.export(file_type=suffix.lstrip("."))}


class DTTDWriter:
    """Writes the unified layout under ``root``. Safe to use from several processes at once:
    every file is written atomically, and each frame's files are written by one process."""

    RUN_FILE = RUN_FILE

    def __init__(self, root: str | Path, jpeg_quality: int = JPEG_QUALITY):
        self.root = Path(root)
        self.jpeg_quality = int(jpeg_quality)      # the writer's option, not a per-frame field

    # --- dataset level ----------------------------------------------------------------------
    @contextmanager
    def lock(self):
        """Hold the folder's exclusive lock (``flock`` on the folder itself, so nothing is left
        behind) for a run: a second run into the same folder is refused, however close their
        starts. One line names the folder; the ledger says which run holds it."""
        if self.root.exists() and not self.root.is_dir():
            raise SynthError(f"{self.root}: output path exists and is not a folder")
        ensure_dir(self.root)
        fd = os.open(self.root, os.O_RDONLY | os.O_DIRECTORY)
        try:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                raise SynthError(f"{self.root}: another synth run is writing into this folder "
                                 f"(see `synth status {self.root}`); wait for it or choose another --out") from None
            yield
        finally:
            os.close(fd)

    def claim(self, fingerprint: dict) -> bool:
        """Take ownership of ``root`` for a run; True if resuming an earlier run of the same content.

        Call it holding :meth:`lock`. A folder holding another spec's output (or anything else)
        is refused, never mixed; so is one whose input files (``fingerprint["inputs"]``: key ->
        sha256 of every model, texture and environment map) changed since, naming the file.
        """
        run = self.root / self.RUN_FILE
        if self.root.exists() and not self.root.is_dir():
            raise SynthError(f"{self.root}: output path exists and is not a folder")
        if run.is_file():
            try:
                old = json.loads(run.read_text())
            except (json.JSONDecodeError, UnicodeDecodeError):
                old = None
            if not isinstance(old, dict):
                raise SynthError(f"{run}: unreadable run record (not a JSON object written by synth); remove the "
                                 f"folder or choose another --out")
            if old.get("content") != fingerprint.get("content") and self._only_a_start():
                # Only a start that failed before any frame (a bad backend, a crash): nothing to keep.
                self._clear_start()
                return self.claim(fingerprint)
            if old.get("content") != fingerprint.get("content"):
                raise SynthError(f"{self.root}: holds the output of a different spec "
                                 f"({old.get('spec', '?')}, content {old.get('content')}); choose another --out")
            before, now = old.get("inputs"), fingerprint.get("inputs")
            if before is not None and now is not None and before != now:
                changed = sorted(k for k in before.keys() & now.keys() if before[k] != now[k])
                if changed:
                    raise SynthError(f"{_input_path(changed[0])}: changed since {self.root} was written "
                                     f"(sha256 {before[changed[0]][:12]} -> {now[changed[0]][:12]})"
                                     + (f" with {len(changed) - 1} more file(s)" if len(changed) > 1 else "")
                                     + "; restore it or choose another --out")
                gone, new = sorted(before.keys() - now.keys()), sorted(now.keys() - before.keys())
                raise SynthError(f"{_input_path((gone or new)[0])}: "
                                 + ("no longer used" if gone else "newly used")
                                 + f" by the spec since {self.root} was written; restore the inputs or choose "
                                   "another --out")
            return True
        if self.root.is_dir() and any(p for p in self.root.iterdir() if not p.name.startswith(".")):
            raise SynthError(f"{self.root}: folder is not empty and was not written by synth; choose another --out")
        ensure_dir(self.root)
        atomic_write_text(run, json.dumps(fingerprint, indent=1, sort_keys=True, allow_nan=False) + "\n")
        return False

    def has_frames(self) -> bool:
        """Whether any frame is complete in the folder (its meta, written last, is there)."""
        return next(iter((self.root / "data").glob("*/data/*_meta.json")), None) is not None

    # What a run writes before its first frame; a folder holding only these is a failed start.
    START_FILES = ("classes.txt", "objects", "cameras", "data", "train_data_list.txt", "test_data_list.txt",
                   "synth_ledger.sqlite", "synth_ledger.sqlite-wal", "synth_ledger.sqlite-shm",
                   "synth_ledger.sqlite-journal")

    def _only_a_start(self) -> bool:
        return not self.has_frames() and all(p.name in self.START_FILES + (self.RUN_FILE,)
                                             for p in self.root.iterdir())

    def _clear_start(self) -> None:
        """Remove a failed start (see START_FILES) - called holding the lock, only when
        :meth:`_only_a_start` holds, so no frame and nothing else is ever removed."""
        import shutil
        for name in self.START_FILES:
            p = self.root / name
            if p.is_dir():
                shutil.rmtree(p)
            elif p.exists():
                p.unlink()
        (self.root / self.RUN_FILE).unlink(missing_ok=True)

    def remove_stale_temporaries(self, live: set[tuple[str, int]] = frozenset()) -> int:
        """Delete the hidden temporary files of writes that never finished (a killed run) - only
        those whose writer is gone; a live worker's in-flight files stay (see synth/fileio.py)."""
        n = 0
        for p in self.root.rglob(".*.tmp*"):
            if p.is_file() and parse_temporary(p.name) is not None and not temporary_owner_alive(p, live):
                p.unlink(missing_ok=True)
                n += 1
        return n

    def write_classes(self, names: list[str]) -> None:
        atomic_write_text(self.root / "classes.txt", "".join(n + "\n" for n in names))

    def write_object_ids(self, ids: dict[int, str]) -> None:
        """``objects/objectids.csv`` - the id table DTTD's loaders read ("id,name", ids as in the
        labels and meta; they need not be consecutive)."""
        ensure_dir(self.root / "objects")
        atomic_write_text(self.root / "objects" / "objectids.csv",
                          "id,name\n" + "".join(f"{int(i)},{ids[i]}\n" for i in sorted(ids)))

    def write_object(self, name: str, mesh_path: Path, points_path: Path | None, info: "ModelInfo | dict | None",
                     scale: float = 1.0) -> None:
        """Copy a model (with its .mtl and textures) into objects/<name>/, plus points and info
        (scaled by ``scale``).

        Without a points file, 50,000 surface samples are drawn (seeded) from the model.
        """
        d = self.root / "objects" / name
        if d.resolve().parent != (self.root / "objects").resolve() or name in ("", ".", ".."):
            raise SynthError(f"{name!r}: object name is not one folder name; nothing is written outside {self.root}")
        ensure_dir(d)
        src = Path(mesh_path)
        files = [src]
        if scale != 1.0:
            if not (d / f"{name}{src.suffix}").exists():
                model = _scaled_model(src, scale, name)
                for fname in sorted(model, key=lambda n: n == f"{name}{src.suffix}"):
                    atomic_write_bytes(d / fname, model[fname])   # the model last: it marks the object complete
            files = []
        elif src.suffix.lower() == ".obj":
            # every file the OBJ pulls in (confined to its folder), at the relative path its
            # declaring file names, so the copy's mtllib and maps resolve as the original's do
            files += [(p, ref) for key, decl, ref, p in model_references(src) if p.is_file()]
        for f in files:
            f, rel = f if isinstance(f, tuple) else (f, f"{name}{f.suffix}")
            dst = d / rel
            if not dst.exists():
                ensure_dir(dst.parent)
                atomic_copy(f, dst)
        if not (d / "points.xyz").exists():
            if points_path is not None and scale == 1.0:
                atomic_copy(Path(points_path), d / "points.xyz")
            else:
                from synth.assets.mesh import model_points
                pts = (np.loadtxt(points_path).reshape(-1, 3) * scale if points_path is not None else
                       model_points(src, scale))
                atomic_write_text(d / "points.xyz", "\n".join(f"{x:.6f} {y:.6f} {z:.6f}" for x, y, z in pts) + "\n")
        if info is not None and not (d / "model_info.json").exists():
            if isinstance(info, dict):
                from synth.assets.model_info import ModelInfo
                info = ModelInfo.from_json(info)
            atomic_write_text(d / "model_info.json", json.dumps(info.scaled(scale).to_json(), indent=1, allow_nan=False) + "\n")

    def write_camera(self, name: str, K: np.ndarray, distortion: list[float]) -> None:
        d = self.root / "cameras" / check_name(name, f"{self.root}: camera", "camera name")
        ensure_dir(d)
        atomic_write_text(d / "intrinsic.txt", "\n".join(" ".join(f"{v:.8f}" for v in row) for row in K) + "\n")
        atomic_write_text(d / "distortion.txt", " ".join(f"{v:.8f}" for v in distortion) + "\n")

    def scene_dir(self, scene: str) -> Path:
        """``data/<scene>``: every writer goes through here, so a scene name taken from an input
        file (a capture's manifest, a BOP folder) can never write outside the output."""
        return self.root / "data" / check_name(scene, f"{self.root}: scene", "scene name")

    def write_scene_meta(self, scene: str, camera: str, num_frames: int, objects: list[int]) -> None:
        check_name(camera, f"{self.root}: scene {scene}: camera", "camera name")
        d = self.scene_dir(scene)
        ensure_dir(d)
        meta = {"cam_scale": CAM_SCALE, "camera": camera, "num_frames": int(num_frames),
                "objects": sorted(int(i) for i in objects)}
        atomic_write_text(d / "scene_meta.yaml", yaml.safe_dump(meta, sort_keys=False))

    def write_lists(self, train: list[str], test: list[str]) -> None:
        atomic_write_text(self.root / "train_data_list.txt", "".join(x + "\n" for x in train))
        atomic_write_text(self.root / "test_data_list.txt", "".join(x + "\n" for x in test))

    # --- frame level ------------------------------------------------------------------------
    def frame_dir(self, scene: str) -> Path:
        return self.scene_dir(scene) / "data"

    def is_complete(self, scene: str, frame: int) -> bool:
        return (self.frame_dir(scene) / frame_file("meta", frame)).is_file()

    def encode(self, rec: FrameRecord) -> list[tuple[str, bytes]]:
        """The frame's files in write order; meta last (its presence marks the frame complete)."""
        f = rec.frame
        files = [
            (frame_file("color", f), encode_jpeg(rec.color, self.jpeg_quality)),
            (frame_file("depth", f), encode_png(rec.depth_mm)),
            (frame_file("label", f), encode_png(rec.label, sparse=True)),
        ]
        for cid, mask in sorted(rec.amodal.items()):
            files.append((frame_file("amodal", f, cid), encode_png((mask > 0).astype(np.uint8) * 255, sparse=True)))
        files.append((frame_file("meta", f), rec.frame_meta().encode()))
        return files

    def write_frame(self, rec: FrameRecord, encoded: list[tuple[str, bytes]] | None = None) -> None:
        d = self.frame_dir(rec.scene)
        ensure_dir(d)
        for name, data in encoded if encoded is not None else self.encode(rec):
            atomic_write_bytes(d / name, data)


def _json_object(p: Path) -> dict:
    """A JSON object file of a dataset; missing, corrupt or another type is one SynthError."""
    if not p.exists():
        raise SynthError(f"{p}: missing (the dataset is damaged: a frame's file was deleted)")
    try:
        d = json.loads(read_text(p, str(p), confine=False))
    except ValueError as exc:
        raise SynthError(f"{p}: not valid JSON ({exc}); the dataset is damaged") from None
    if not isinstance(d, dict):
        raise SynthError(f"{p}: expected a JSON object, got {type(d).__name__}")
    return d


def write_object_table(writer: DTTDWriter, ids: dict[int, str]) -> None:
    """``classes.txt`` (names in id order) and ``objects/objectids.csv`` (the ids themselves)."""
    writer.write_classes([ids[i] for i in sorted(ids)])
    writer.write_object_ids(ids)


class DTTDReader:
    """Reads the unified layout the way DTTD's loaders do."""

    def __init__(self, root: str | Path):
        self.root = Path(root)
        if not (self.root / "classes.txt").is_file():
            raise SynthError(f"{self.root}: not a dataset in the unified layout (no classes.txt)")
        self.classes = read_classes(self.root)
        self.object_ids = object_table(self.root)     # objects/objectids.csv, else classes.txt line numbers

    def name_of(self, oid: int) -> str:
        return self.object_ids[int(oid)]

    def scenes(self) -> list[str]:
        d = self.root / "data"
        return sorted(p.name for p in d.iterdir() if (p / "scene_meta.yaml").is_file()) if d.is_dir() else []

    def scene_meta(self, scene: str) -> dict:
        return read_yaml_mapping(self.root / "data" / scene / "scene_meta.yaml",
                                 "missing (the scene's meta; the dataset is damaged)",
                                 "expected a mapping (cam_scale, camera, num_frames, objects)")

    def frames(self, scene: str) -> list[int]:
        return complete_frames(self.root / "data" / scene / "data")

    def list_file(self, split: str) -> list[str]:
        p = self.root / f"{split}_data_list.txt"
        return [x.strip() for x in p.read_text().splitlines() if x.strip()] if p.is_file() else []

    def frame_meta(self, scene: str, frame: int) -> FrameMeta:
        """A frame's ``NNNNN_meta.json``, typed."""
        return FrameMeta.from_json(self.meta(scene, frame), f"{self.root}/data/{scene}/data/{frame_file('meta', frame)}")

    def meta(self, scene: str, frame: int) -> dict:
        """A frame's ``NNNNN_meta.json`` alone (no images), as JSON; a missing, corrupt or
        non-object file is one SynthError naming it."""
        return _json_object(self.root / "data" / scene / "data" / frame_file("meta", frame))

    def images(self, scene: str, frame: int) -> dict:
        """A frame's colour (RGB), depth and label images alone: readable as soon as the frame is
        complete, before its scene's ``scene_meta.yaml`` is written (a running job)."""
        d = self.root / "data" / scene / "data"
        color = cv2.imread(str(d / frame_file("color", frame)), cv2.IMREAD_COLOR)
        depth = cv2.imread(str(d / frame_file("depth", frame)), cv2.IMREAD_UNCHANGED)
        label = cv2.imread(str(d / frame_file("label", frame)), cv2.IMREAD_UNCHANGED)
        return {"color": color[:, :, ::-1] if color is not None else None, "depth": depth, "label": label}

    def read(self, scene: str, frame: int) -> dict:
        return {**self.images(scene, frame), "meta": self.meta(scene, frame), "scene_meta": self.scene_meta(scene)}

    def points(self, name: str) -> np.ndarray:
        return np.loadtxt(self.root / "objects" / name / "points.xyz").reshape(-1, 3)
