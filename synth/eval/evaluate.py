"""`synth eval`: score pose estimates against a dataset's ground truth.

Ground truth is a dataset in the unified layout (frames numbered as ``synth export bop`` numbers
them: the g-th frame in layout order is ``scene_id = g // chunk``, ``im_id = g % chunk``) or a
BOP dataset (``scene_gt.json`` of each scene folder of a split). Estimates are BOP's CSV
(``scene_id,im_id,obj_id,score,R,t,time``; R row-major, t in mm) or a JSON list of the same
fields. Each ground-truth instance takes the best-scoring estimate of its (scene, image, object);
instances without one are failures.

An estimate whose R is not a rotation is refused, naming its row: a mirror (det < 0), a zero or
scaled matrix would otherwise score as a pose (a mirrored R can reach ADD-S AUC 96 on a
symmetric object). R must satisfy max |R^T R - I| <= ROTATION_TOLERANCE and det R > 0 (six
printed decimals, as BOP's CSV writes them, are well inside); NaN or infinity anywhere in a row
(R, t, score, time) is refused the same way.
"""

from __future__ import annotations

import csv
import io
import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from synth.confinement import read_text
from synth.errors import SynthError
from synth.eval import metrics


@dataclass
class ObjectModel:
    obj_id: int
    name: str
    points: np.ndarray          # (P, 3) metres, object frame
    diameter: float             # metres
    symmetric: bool


@dataclass
class GroundTruth:
    """Instances as arrays: keys (N, 3) = scene_id, im_id, obj_id; poses (N, 4, 4) metres."""

    keys: np.ndarray
    poses: np.ndarray
    models: dict[int, ObjectModel]
    source: str = ""


@dataclass
class Estimates:
    keys: np.ndarray            # (M, 3)
    scores: np.ndarray          # (M,)
    R: np.ndarray               # (M, 3, 3)
    t: np.ndarray               # (M, 3) metres
    times: np.ndarray           # (M,) seconds (-1 = unknown)


# --- loading ------------------------------------------------------------------------------------

def _subsample(pts: np.ndarray, n: int) -> np.ndarray:
    if n and len(pts) > n:
        idx = np.random.default_rng(0).choice(len(pts), n, replace=False)
        return pts[np.sort(idx)]
    return pts


def load_ground_truth(root: str | Path, *, n_points: int = 500, chunk: int = 1000, split: str | None = None,
                      frames: str = "all") -> GroundTruth:
    root = Path(root)
    if (root / "models" / "models_info.json").is_file() and not (root / "classes.txt").is_file():
        return _load_bop(root, n_points, split)
    return _load_layout(root, n_points, chunk, frames)


def _load_layout(root: Path, n_points: int, chunk: int, frames: str) -> GroundTruth:
    from synth.dataset.bop import bop_image_id
    from synth.dataset.layout import layout_frames
    from synth.dataset.layout import DTTDReader, list_line
    from synth.dataset.objects import diameter, model_info, object_table, points, symmetries
    reader = DTTDReader(root)
    table = object_table(root)
    all_frames = layout_frames(reader)
    if frames in ("train", "test"):
        keep = set(reader.list_file(frames))
        if not keep:
            raise SynthError(f"{root / (frames + '_data_list.txt')}: missing or empty list")
    keys, poses, used = [], [], set()
    for g, (scene, f) in enumerate(all_frames):
        if frames in ("train", "test") and list_line(scene, f) not in keep:
            continue
        sid, im = bop_image_id(g, chunk)
        meta = reader.meta(scene, f)
        for oid in sorted(int(i) for i in meta["objects"]):
            keys.append((sid, im, oid))
            poses.append(np.asarray(meta["object_poses"][str(oid)], float))
            used.add(oid)
    models = {}
    for oid in sorted(used):
        name = table.get(oid)
        if name is None:
            raise SynthError(f"{root}: object id {oid} of the frames is not in the object list")
        pts = points(root, name)
        info = model_info(root, name)
        diam = float(info["diameter"]) if info.get("diameter") else diameter(pts)
        models[oid] = ObjectModel(oid, name, _subsample(pts, n_points), diam, symmetries(info, pts).symmetric)
    return GroundTruth(np.asarray(keys, np.int64).reshape(-1, 3), np.asarray(poses).reshape(-1, 4, 4), models,
                       str(root))


def _load_bop(root: Path, n_points: int, split: str | None) -> GroundTruth:
    import trimesh
    splits = [p for p in sorted(root.iterdir()) if p.is_dir() and p.name != "models"
              and any((s / "scene_gt.json").is_file() for s in p.iterdir() if s.is_dir())]
    if split is not None:
        splits = [p for p in splits if p.name == split]
    if len(splits) != 1:
        raise SynthError(f"{root}: BOP dataset with splits {', '.join(p.name for p in splits) or 'none'}; "
                         "name one with --split")
    infos = json.loads((root / "models" / "models_info.json").read_text())
    keys, poses = [], []
    for sdir in sorted(p for p in splits[0].iterdir() if (p / "scene_gt.json").is_file()):
        sid = int(sdir.name)
        for im, gts in json.loads((sdir / "scene_gt.json").read_text()).items():
            for g in gts:
                T = np.eye(4)
                T[:3, :3] = np.asarray(g["cam_R_m2c"], float).reshape(3, 3)
                T[:3, 3] = np.asarray(g["cam_t_m2c"], float) / 1000.0
                keys.append((sid, int(im), int(g["obj_id"])))
                poses.append(T)
    models = {}
    for oid in sorted({k[2] for k in keys}):
        info = infos.get(str(oid))
        ply = root / "models" / f"obj_{oid:06d}.ply"
        if info is None or not ply.is_file():
            raise SynthError(f"{root / 'models'}: no model or models_info entry for obj_id {oid}")
        mesh = trimesh.load(ply, force="mesh", process=False)
        pts, _ = trimesh.sample.sample_surface(mesh, max(n_points, 1) if n_points else 50000, seed=0)
        sym = bool(info.get("symmetries_continuous") or info.get("symmetries_discrete"))
        models[oid] = ObjectModel(oid, f"obj_{oid:06d}", np.asarray(pts, float) / 1000.0,
                                  float(info["diameter"]) / 1000.0, sym)
    return GroundTruth(np.asarray(keys, np.int64).reshape(-1, 3), np.asarray(poses).reshape(-1, 4, 4), models,
                       str(root))


ROTATION_TOLERANCE = 1e-3


def check_rotation(R: np.ndarray, where: str) -> np.ndarray:
    """R when it is a proper rotation (see the module's rule); else one SynthError naming ``where``."""
    err = float(np.abs(R.T @ R - np.eye(3)).max())
    det = float(np.linalg.det(R))
    if not (err <= ROTATION_TOLERANCE and det > 0):
        kind = "a mirror (det < 0)" if det < 0 and err <= ROTATION_TOLERANCE else "not orthonormal"
        raise SynthError(f"{where}: R is not a rotation: {kind}, det {det:.4g}, max |R^T R - I| {err:.3g} "
                         f"(at most {ROTATION_TOLERANCE:g})")
    return R


def _floats(text, n: int, where: str) -> list[float]:
    vals = text if isinstance(text, (list, tuple)) else str(text).replace(",", " ").split()
    try:
        out = [float(v) for v in np.asarray(vals, dtype=object).reshape(-1)]
    except (TypeError, ValueError):
        raise SynthError(f"{where}: expected {n} numbers") from None
    if len(out) != n or not all(np.isfinite(out)):
        raise SynthError(f"{where}: expected {n} finite numbers, got {len(out)}")
    return out


def load_estimates(path: str | Path) -> Estimates:
    path = Path(path)
    if not path.exists():
        raise SynthError(f"{path}: predictions file not found")
    text = read_text(path, str(path), confine=False)
    rows: list[tuple[str, dict]] = []
    if path.suffix.lower() == ".json":
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise SynthError(f"{path}: not valid JSON ({exc.msg}, line {exc.lineno})") from None
        if isinstance(data, dict) and "predictions" in data:
            data = data["predictions"]
        if not isinstance(data, list):
            raise SynthError(f"{path}: expected a list of predictions")
        rows = [(f"{path}: prediction {i}", r) for i, r in enumerate(data)]
    else:
        reader = csv.DictReader(io.StringIO(text, newline=""))
        need = {"scene_id", "im_id", "obj_id", "score", "R", "t"}
        try:
            if reader.fieldnames is None or not need <= {h.strip() for h in reader.fieldnames}:
                raise SynthError(f"{path}: line 1: expected the BOP header scene_id,im_id,obj_id,score,R,t,time")
            rows = [(f"{path}: line {i}", {k.strip(): v for k, v in r.items() if isinstance(k, str)})
                    for i, r in enumerate(reader, start=2)]
        except csv.Error as exc:
            raise SynthError(f"{path}: line {reader.line_num}: not a CSV row ({exc})") from None
    M = len(rows)
    keys = np.zeros((M, 3), np.int64)
    scores, times = np.zeros(M), np.full(M, -1.0)
    R, t = np.zeros((M, 3, 3)), np.zeros((M, 3))
    for i, (where, r) in enumerate(rows):
        if not isinstance(r, dict):
            raise SynthError(f"{where}: expected an object with scene_id, im_id, obj_id, score, R, t")
        try:
            keys[i] = (int(r["scene_id"]), int(r["im_id"]), int(r["obj_id"]))
            scores[i] = float(r.get("score", 1.0))
            times[i] = float(r.get("time", -1) if r.get("time", "") not in ("", None) else -1)
        except KeyError as exc:
            raise SynthError(f"{where}: missing field {exc.args[0]}") from None
        except (TypeError, ValueError, OverflowError):
            raise SynthError(f"{where}: scene_id, im_id, obj_id must be integers and score, time numbers") from None
        if not (np.isfinite(scores[i]) and np.isfinite(times[i])):
            raise SynthError(f"{where}: score and time must be finite numbers")
        R[i] = check_rotation(np.asarray(_floats(r.get("R"), 9, f"{where}: R"), float).reshape(3, 3), where)
        t[i] = np.asarray(_floats(r.get("t"), 3, f"{where}: t"), float) / 1000.0     # mm -> m
    return Estimates(keys, scores, R, t, times)


# --- scoring ------------------------------------------------------------------------------------

@dataclass
class Report:
    per_object: dict
    mean: dict
    all: dict
    instances: dict
    curves: dict
    counts: dict
    config: dict
    seconds: float = 0.0

    def to_json(self, include_instances: bool = True) -> dict:
        d = {"config": self.config, "counts": self.counts, "per_object": self.per_object,
             "mean_over_objects": self.mean, "all_instances": self.all, "curves": self.curves}
        if include_instances:
            d["instances"] = self.instances
        return d


METRICS = ("ADD", "ADD-S", "ADD(S)")
THRESHOLDS = np.linspace(0.0, metrics.AUC_MAX, 101)


def match(gt: GroundTruth, est: Estimates) -> np.ndarray:
    """For each gt instance, the index of its best-scoring estimate (-1: none)."""
    best: dict[tuple, int] = {}
    for i, k in enumerate(map(tuple, est.keys.tolist())):
        j = best.get(k)
        if j is None or est.scores[i] > est.scores[j]:
            best[k] = i
    return np.array([best.get(k, -1) for k in map(tuple, gt.keys.tolist())], np.int64)


def evaluate(gt: GroundTruth, est: Estimates, config: dict | None = None) -> Report:
    t0 = time.perf_counter()
    idx = match(gt, est)
    n = len(gt.keys)
    d_add, d_adds = np.full(n, np.inf), np.full(n, np.inf)
    for oid, model in gt.models.items():
        sel = np.flatnonzero((gt.keys[:, 2] == oid) & (idx >= 0))
        if not len(sel):
            continue
        Rg, tg = gt.poses[sel, :3, :3], gt.poses[sel, :3, 3]
        Re, te = est.R[idx[sel]], est.t[idx[sel]]
        d_add[sel] = metrics.add(model.points, Rg, tg, Re, te)
        d_adds[sel] = metrics.adds(model.points, Rg, tg, Re, te)
    sym = np.array([gt.models[k].symmetric for k in gt.keys[:, 2].tolist()], bool) if n else np.zeros(0, bool)
    d_mixed = np.where(sym, d_adds, d_add)
    diam = np.array([gt.models[k].diameter for k in gt.keys[:, 2].tolist()], float)
    dists = {"ADD": d_add, "ADD-S": d_adds, "ADD(S)": d_mixed}

    def block(mask):
        return {m: metrics.summary(dists[m][mask], diam[mask]) for m in METRICS}

    per_object, curves = {}, {}
    for oid, model in sorted(gt.models.items()):
        mask = gt.keys[:, 2] == oid
        per_object[str(oid)] = {"name": model.name, "symmetric": model.symmetric, "diameter_m": model.diameter,
                                "instances": int(mask.sum()), "estimated": int((idx[mask] >= 0).sum()),
                                **block(mask)}
        curves[str(oid)] = {m: metrics.curve(dists[m][mask], THRESHOLDS).round(6).tolist() for m in METRICS}
    mean = {m: {k: (float(np.mean([per_object[o][m][k] for o in per_object
                                   if per_object[o][m][k] is not None])) if per_object else 0.0)
                for k in ("auc", "under_2cm", "recall_0.1d")} for m in METRICS}
    everything = block(np.ones(n, bool))
    inst = {"scene_id": gt.keys[:, 0].tolist(), "im_id": gt.keys[:, 1].tolist(), "obj_id": gt.keys[:, 2].tolist(),
            "ADD_mm": [None if not np.isfinite(v) else round(v * 1000, 6) for v in d_add],
            "ADD-S_mm": [None if not np.isfinite(v) else round(v * 1000, 6) for v in d_adds]}
    gt_keys = set(map(tuple, gt.keys.tolist()))
    counts = {"gt_instances": n, "estimates": int(len(est.keys)), "matched": int((idx >= 0).sum()),
              "missing": int((idx < 0).sum()),
              "unmatched_estimates": int(sum(1 for k in map(tuple, est.keys.tolist()) if k not in gt_keys))}
    cfg = {"thresholds_m": [0.0, metrics.AUC_MAX], "under": metrics.UNDER, "bop_recall": "error < 0.1 x diameter",
           **(config or {})}
    return Report(per_object, mean, everything, inst, {"thresholds_m": THRESHOLDS.round(6).tolist(), **curves},
                  counts, cfg, time.perf_counter() - t0)


# --- output -------------------------------------------------------------------------------------

def table(rep: Report) -> str:
    head = (f"{'id':>4} {'object':20s} {'sym':3s} {'n':>6} {'est':>6} | {'ADD':>6} {'ADD-S':>6} {'ADD(S)':>6} | "
            f"{'ADD-S':>6} {'ADD(S)':>6} | {'ADD(S)':>6}")
    sub = (f"{'':>4} {'':20s} {'':3s} {'':>6} {'':>6} | {'AUC [0, 0.1] m, x100':^20} | "
           f"{'% < 2 cm':^13} | {'% <0.1d':>6}")
    lines = [sub, head, "-" * len(head)]

    def row(label, name, sym, n, e, r):
        return (f"{label:>4} {name[:20]:20s} {sym:3s} {n:>6} {e:>6} | {r['ADD']['auc']:6.2f} {r['ADD-S']['auc']:6.2f} "
                f"{r['ADD(S)']['auc']:6.2f} | {r['ADD-S']['under_2cm']:6.2f} {r['ADD(S)']['under_2cm']:6.2f} | "
                f"{r['ADD(S)']['recall_0.1d']:6.2f}")
    for oid, r in rep.per_object.items():
        lines.append(row(oid, r["name"], "yes" if r["symmetric"] else "no", r["instances"], r["estimated"], r))
    lines.append("-" * len(head))
    lines.append(row("", "mean over objects", "", "", "", rep.mean))
    lines.append(row("", "all instances", "", rep.counts["gt_instances"], rep.counts["matched"], rep.all))
    return "\n".join(lines)


def plot(rep: Report, path: Path) -> None:
    """Accuracy-vs-threshold curves (ADD, ADD-S) per object, one panel each."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    objs = list(rep.per_object)
    cols = min(4, max(1, len(objs)))
    rows = max(1, (len(objs) + cols - 1) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3.2 * cols, 2.6 * rows), squeeze=False, sharex=True, sharey=True)
    x = np.asarray(rep.curves["thresholds_m"]) * 100
    for ax, oid in zip(axes.ravel(), objs):
        r = rep.per_object[oid]
        for m, style in (("ADD", "-"), ("ADD-S", "--")):
            ax.plot(x, np.asarray(rep.curves[oid][m]) * 100, style, label=f"{m} AUC {r[m]['auc']:.1f}")
        ax.set_title(f"{oid} {r['name']}" + (" (sym)" if r["symmetric"] else ""), fontsize=9)
        ax.set_xlim(0, 10)
        ax.set_ylim(0, 100)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="lower right")
    for ax in axes.ravel()[len(objs):]:
        ax.axis("off")
    for ax in axes[-1]:
        ax.set_xlabel("threshold (cm)")
    for ax in axes[:, 0]:
        ax.set_ylabel("accuracy (%)")
    fig.tight_layout()
    from synth.fileio import atomic_write_bytes
    import io
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90)
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())
