"""DTTD-style captures (colour + depth frames, a motion-capture rig on the camera, objects
annotated once in the world) -> the layout.

The input folder is described by a manifest, ``capture.yaml`` (see README.md beside this file):

```yaml
version: 1
scene: kitchen_0001                 # layout scene name (default: the folder's name)
camera: {name: az_camera1, intrinsic: [[fx, 0, cx], [0, fy, cy], [0, 0, 1]], distortion: [],
         sensor: azure_kinect}     # optional: the depth sensor (synth check's tolerance)
frames: {list: frames.csv, color: "color/{frame:05d}.jpg", depth: "depth/{frame:05d}.png",
         depth_unit_mm: 1.0, time_unit: s}          # frames.csv: frame,timestamp
mocap: {file: mocap.csv, time_unit: s, translation_unit: m, quaternion_order: xyzw}
                                    # mocap.csv: timestamp,tx,ty,tz,q..: T_world_rig at the mocap's own rate
rig_to_camera: [[...4x4...]]        # T_rig_cam, metres: the colour camera's pose in the rig frame
time_offset: 0.0                    # seconds; mocap time = frame time + time_offset
estimate_time_offset: {range: [-0.1, 0.1], step: 0.004}     # optional: search it (overrides time_offset)
objects: [{id: 5, name: clam_can, T_world_obj: [[...4x4...]]}]  # each object's pose, once, world frame, metres
models: models                      # NAME/NAME.obj (metres) [+ points.xyz]; --models overrides
```
Per frame: ``T_world_rig`` at the frame's time (+ offset) is interpolated from the mocap samples
(quaternion slerp, linear translation), ``T_world_cam = T_world_rig @ T_rig_cam`` and
``T_cam_obj = inv(T_world_cam) @ T_world_obj``. The offset search maximises the agreement of
measured depth with the rendered models (mean clipped |depth - model| over rendered pixels).
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from synth.dataset.importers.bop import depth_to_mm, read_color, read_depth
from synth.dataset.importers.common import SourceFrame, SourceModel
from synth.assets.checks import check_name
from synth.confinement import read_text, read_yaml_mapping
from synth.errors import SynthError
from synth.geometry import invert

TIME_UNITS = {"s": 1.0, "ms": 1e-3, "us": 1e-6, "ns": 1e-9}
LENGTH_UNITS = {"m": 1.0, "mm": 1e-3, "cm": 1e-2}


def _matrix(v, where: str, shape=(4, 4)) -> np.ndarray:
    try:
        a = np.asarray(v, float)
    except (TypeError, ValueError, OverflowError):
        a = None
    if a is None or a.shape != shape:
        raise SynthError(f"{where}: must be a {shape[0]}x{shape[1]} matrix")
    if not np.isfinite(a).all():
        raise SynthError(f"{where}: holds non-finite numbers (NaN or infinity)")
    if shape == (4, 4):
        R = a[:3, :3]
        if not np.allclose(R @ R.T, np.eye(3), atol=1e-4) or np.linalg.det(R) < 0 or not np.allclose(a[3], [0, 0, 0, 1]):
            raise SynthError(f"{where}: not a rigid transform (rotation part not orthonormal)")
    return a


def _csv(path: Path, where: str) -> list[list[str]]:
    if not path.exists():
        raise SynthError(f"{path}: file not found ({where})")
    try:
        text = read_text(path, f"{where} {path.name}", confine=False)
        rows = [r for r in csv.reader(text.splitlines()) if r and not r[0].startswith("#")]
    except csv.Error as exc:
        raise SynthError(f"{path}: {where}: not a CSV table ({exc})") from None
    if rows and not _is_number(rows[0][0]):
        rows = rows[1:]                 # header
    return rows


def _number(v, where: str, positive: bool = False) -> float:
    """A finite number (> 0 when ``positive``) from a manifest field; else one line naming it."""
    if isinstance(v, bool) or not isinstance(v, (int, float, str)):
        raise SynthError(f"{where}: must be a number, got {str(v)[:80]!r}")
    try:
        x = float(v)
    except (ValueError, OverflowError):
        raise SynthError(f"{where}: must be a number, got {str(v)[:80]!r}") from None
    if not np.isfinite(x) or (positive and not x > 0):
        raise SynthError(f"{where}: must be a finite number{' > 0' if positive else ''}, got {x}")
    return x


def _is_number(s: str) -> bool:
    try:
        float(s)
        return True
    except ValueError:
        return False


class Manifest:
    def __init__(self, folder: Path):
        self.folder = Path(folder)
        path = self.folder / "capture.yaml" if self.folder.is_dir() else self.folder
        if path.name != "capture.yaml" and not path.is_file():
            raise SynthError(f"{path}: capture manifest not found")
        if self.folder.is_file():
            self.folder = path.parent
        self.path = path
        m = read_yaml_mapping(path, "capture manifest not found", "must be a mapping")
        self.raw = m
        p = str(path)
        cam = self._get(m, "camera", dict)
        self.camera_name = check_name(cam.get("name", "capture"), f"{p}: camera.name", "camera name")
        self.K = _matrix(cam.get("intrinsic"), f"{p}: camera.intrinsic", (3, 3))
        if not (np.isfinite(self.K).all() and self.K[0, 0] > 0 and self.K[1, 1] > 0):
            raise SynthError(f"{p}: camera.intrinsic: fx and fy must be finite and > 0")
        self.sensor = cam.get("sensor")
        if self.sensor is not None and not isinstance(self.sensor, str):
            raise SynthError(f"{p}: camera.sensor: must be a sensor name (kinect_v1, azure_kinect, ...)")
        dist = cam.get("distortion", [])
        self.distortion = [_number(x, f"{p}: camera.distortion") for x in (dist if isinstance(dist, list) else [dist])]
        if len(self.distortion) not in (0, 4, 5, 8):
            raise SynthError(f"{p}: camera.distortion: needs 0, 4, 5 or 8 OpenCV coefficients")
        fr = self._get(m, "frames", dict)
        self.frame_list = self.folder / str(fr.get("list", "frames.csv"))
        self.color_pattern = str(fr.get("color", "color/{frame:05d}.jpg"))
        self.depth_pattern = str(fr.get("depth", "depth/{frame:05d}.png"))
        self.depth_unit_mm = _number(fr.get("depth_unit_mm", 1.0), f"{p}: frames.depth_unit_mm", positive=True)
        self.frame_time_unit = self._unit(fr.get("time_unit", "s"), TIME_UNITS, "frames.time_unit")
        mc = self._get(m, "mocap", dict)
        self.mocap_file = self.folder / str(mc.get("file", "mocap.csv"))
        self.mocap_time_unit = self._unit(mc.get("time_unit", "s"), TIME_UNITS, "mocap.time_unit")
        self.mocap_length = self._unit(mc.get("translation_unit", "m"), LENGTH_UNITS, "mocap.translation_unit")
        self.quat_order = str(mc.get("quaternion_order", "xyzw"))
        if self.quat_order not in ("xyzw", "wxyz"):
            raise SynthError(f"{p}: mocap.quaternion_order: must be xyzw or wxyz")
        self.T_rig_cam = _matrix(m.get("rig_to_camera", np.eye(4).tolist()), f"{p}: rig_to_camera")
        self.time_offset = _number(m.get("time_offset", 0.0), f"{p}: time_offset")
        est = m.get("estimate_time_offset")
        self.estimate = None
        if est is not None:
            if not isinstance(est, dict) or len(est.get("range", [])) != 2:
                raise SynthError(f"{p}: estimate_time_offset: needs range: [min, max] (seconds)")
            lo, hi = (_number(x, f"{p}: estimate_time_offset.range") for x in est["range"])
            step = _number(est.get("step", 0.002), f"{p}: estimate_time_offset.step", positive=True)
            if (hi - lo) / step > 100000:
                raise SynthError(f"{p}: estimate_time_offset: {(hi - lo) / step:.3g} steps; at most 100000")
            if not lo < hi or step <= 0:
                raise SynthError(f"{p}: estimate_time_offset: range must be increasing and step > 0")
            self.estimate = (lo, hi, step)
        objs = self._get(m, "objects", list)
        self.objects = {}
        for k, o in enumerate(objs):
            w = f"{p}: objects[{k}]"
            if not isinstance(o, dict) or "id" not in o or "name" not in o:
                raise SynthError(f"{w}: needs id, name and T_world_obj")
            oid = o["id"]
            if not isinstance(oid, int) or isinstance(oid, bool) or not 1 <= oid <= 65535:
                raise SynthError(f"{w}.id: must be an integer in 1..65535, got {oid!r}")
            self.objects[oid] = (check_name(o["name"], f"{w}.name"), _matrix(o.get("T_world_obj"), f"{w}.T_world_obj"))
        self.models = self.folder / str(m.get("models", "models"))
        self.scene = check_name(m.get("scene", self.folder.resolve().name), f"{p}: scene", "scene name")

    def _get(self, m, key, kind):
        v = m.get(key)
        if not isinstance(v, kind):
            raise SynthError(f"{self.path}: {key}: missing or not a {'mapping' if kind is dict else 'list'}")
        return v

    def _unit(self, v, table, where):
        if v not in table:
            raise SynthError(f"{self.path}: {where}: must be one of {', '.join(table)}")
        return table[v]


class Trajectory:
    """T_world_rig(t) from mocap samples: slerp for rotation, linear for translation."""

    def __init__(self, m: Manifest):
        from scipy.spatial.transform import Rotation, Slerp
        rows = _csv(m.mocap_file, "mocap.file")
        try:
            a = np.array([[float(x) for x in r[:8]] for r in rows])
        except ValueError:
            raise SynthError(f"{m.mocap_file}: every row needs timestamp,tx,ty,tz and four quaternion numbers") from None
        if a.ndim != 2 or a.shape[1] != 8 or len(a) < 2:
            raise SynthError(f"{m.mocap_file}: needs at least 2 rows of timestamp,tx,ty,tz,q1,q2,q3,q4")
        a = a[np.argsort(a[:, 0])]
        self.t = a[:, 0] * m.mocap_time_unit
        if np.any(np.diff(self.t) <= 0):
            raise SynthError(f"{m.mocap_file}: timestamps must be distinct")
        self.xyz = a[:, 1:4] * m.mocap_length
        q = a[:, 4:8] if m.quat_order == "xyzw" else a[:, [5, 6, 7, 4]]
        self._slerp = Slerp(self.t, Rotation.from_quat(q / np.linalg.norm(q, axis=1, keepdims=True)))
        self.period = float(np.median(np.diff(self.t)))
        self.file = m.mocap_file

    def pose(self, t: float) -> np.ndarray:
        if not self.t[0] <= t <= self.t[-1]:
            raise SynthError(f"{self.file}: time {t:.4f} s lies outside the mocap recording "
                             f"({self.t[0]:.4f}..{self.t[-1]:.4f} s)")
        T = np.eye(4)
        T[:3, :3] = self._slerp([t]).as_matrix()[0]
        T[:3, 3] = [np.interp(t, self.t, self.xyz[:, k]) for k in range(3)]
        return T


def frame_table(m: Manifest) -> list[tuple[int, float]]:
    rows = _csv(m.frame_list, "frames.list")
    try:
        out = [(int(r[0]), float(r[1]) * m.frame_time_unit) for r in rows]
    except (ValueError, IndexError):
        raise SynthError(f"{m.frame_list}: every row needs frame,timestamp") from None
    if not out:
        raise SynthError(f"{m.frame_list}: no frames")
    return out


def load_models(m: Manifest, models: Path | None) -> dict[int, SourceModel]:
    mdir = Path(models) if models is not None else m.models
    out = {}
    for oid, (name, _) in sorted(m.objects.items()):
        d = mdir / name
        mesh = next((d / f"{name}{s}" for s in (".obj", ".ply", ".glb") if (d / f"{name}{s}").is_file()), None)
        if mesh is None:
            raise SynthError(f"{d / (name + '.obj')}: model file not found (object {oid})")
        pts = d / "points.xyz"
        out[oid] = SourceModel(oid, name, mesh, 1.0, pts if pts.is_file() else None)
    return out


def object_poses(m: Manifest, traj: Trajectory, t_frame: float, offset: float) -> dict[int, np.ndarray]:
    T_world_cam = traj.pose(t_frame + offset) @ m.T_rig_cam
    T_cam_world = invert(T_world_cam)
    return {oid: T_cam_world @ T_wo for oid, (_, T_wo) in m.objects.items()}


def _read(m: Manifest, frame: int) -> tuple[np.ndarray, np.ndarray, Path]:
    cp = m.folder / m.color_pattern.format(frame=frame)
    dp = m.folder / m.depth_pattern.format(frame=frame)
    return read_color(cp), depth_to_mm(read_depth(dp), m.depth_unit_mm), cp


def estimate_offset(m: Manifest, traj: Trajectory, table, models, backend: str = "raster",
                    n_frames: int = 8, clip_mm: float = 30.0) -> tuple[float, list[tuple[float, float]]]:
    """The time offset that makes measured depth agree best with the models rendered at the
    interpolated poses: a grid over the manifest's range, then a finer grid around the best."""
    from synth.dataset.importers.common import ModelRenderer, camera_model
    lo, hi, step = m.estimate
    pick = [table[i] for i in np.linspace(0, len(table) - 1, min(n_frames, len(table))).round().astype(int)]
    data = [(t, _read(m, f)[1]) for f, t in pick]
    rend = ModelRenderer(models, backend)
    H, W = data[0][1].shape
    cam = camera_model(m.K, m.distortion, W, H)
    scores: list[tuple[float, float]] = []

    def score(off: float) -> float:
        total, n = 0.0, 0
        for t, depth in data:
            try:
                poses = object_poses(m, traj, t, off)
            except SynthError:
                return float("inf")
            ids, zr = rend.render(cam, poses)
            sel = ids > 0
            if not sel.any():
                continue
            d = depth[sel].astype(np.float64)
            r = np.where(d > 0, np.abs(d - zr[sel] * 1000.0), clip_mm)
            total += float(np.minimum(r, clip_mm).sum())
            n += int(sel.sum())
        s = total / n if n else float("inf")
        scores.append((off, s))
        return s

    try:
        grid = np.arange(lo, hi + step / 2, step)
        best = min(grid, key=score)
        fine = np.arange(best - step, best + step + 1e-12, step / 8)
        best = min(fine, key=score)
    finally:
        rend.close()
    return float(best), sorted(scores)


def open_source(source: Path, models: Path | None, select, backend: str = "raster"):
    m = Manifest(Path(source))
    traj = Trajectory(m)
    table = select(frame_table(m))
    mods = load_models(m, models)
    offset, how = m.time_offset, "manifest"
    if m.estimate is not None:
        offset, _ = estimate_offset(m, traj, table, mods, backend)
        how = "estimated"

    def frames():
        for f, t in table:
            color, depth, cp = _read(m, f)
            poses = object_poses(m, traj, t, offset)
            T_wc = traj.pose(t + offset) @ m.T_rig_cam
            src = {"format": "capture", "file": str(cp.relative_to(m.folder)), "frame": f, "timestamp": t,
                   "time_offset": offset, "time_offset_from": how}
            yield SourceFrame(m.scene, color, depth, m.K, m.distortion, poses, src,
                              extra={"camera_pose": T_wc.tolist()})

    fp = {"format": "capture", "source": str(m.folder.resolve()), "frames": len(table), "time_offset": offset,
          **({"sensor": m.sensor} if m.sensor else {})}
    return frames(), mods, fp, {"time_offset": offset, "time_offset_from": how, "mocap_period": traj.period,
                                "camera_name": m.camera_name}
