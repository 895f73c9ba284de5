"""Benchmark of `synth eval`: 10,000 pose estimates of 500-point models (target < 10 s, one core).

    taskset -c 0 python scripts/bench_eval.py [--n 10000] [--points 500] [--repeats 3]
    python scripts/bench_eval.py --gt out/dttd1000     # end to end on a generated dataset's ground truth

Ground truth: 1,000 images x the 10 bundled objects (500 points each from their points.xyz,
symmetry from their model info); estimates: ground truth perturbed by ~1 cm / ~5 degrees,
written to and parsed back from a BOP CSV. Prints the median wall and CPU time of the metric
computation (ADD, ADD-S with a KD-tree, AUCs, curves) and the wall time of CSV parsing +
computation. On a shared machine the CPU time is the one-core figure (wall time includes waiting).
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402
from scipy.spatial.transform import Rotation  # noqa: E402

from synth.assets.registry import BUNDLED  # noqa: E402
from synth.dataset.objects import model_info, object_table, points, symmetries  # noqa: E402
from synth.eval.evaluate import GroundTruth, ObjectModel, evaluate, load_estimates  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=10000)
    ap.add_argument("--points", type=int, default=500)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--gt", help="time loading this dataset's ground truth + CSV + metrics instead")
    a = ap.parse_args()
    if a.gt:
        return end_to_end(a)
    rng = np.random.default_rng(0)
    table = object_table(BUNDLED)
    models = {}
    for oid, name in table.items():
        pts = points(BUNDLED, name)
        info = model_info(BUNDLED, name)
        models[oid] = ObjectModel(oid, name, pts[rng.choice(len(pts), a.points, replace=False)],
                                  float(info["diameter"]), symmetries(info, pts).symmetric)
    ids = sorted(models)
    keys = np.array([(g // (1000 * len(ids)), (g // len(ids)) % 1000, ids[g % len(ids)]) for g in range(a.n)])
    poses = np.tile(np.eye(4), (a.n, 1, 1))
    poses[:, :3, :3] = Rotation.random(a.n, random_state=1).as_matrix()
    poses[:, :3, 3] = rng.uniform([-0.3, -0.2, 0.7], [0.3, 0.2, 1.5], (a.n, 3))
    gt = GroundTruth(keys, poses, models)
    dR = Rotation.from_rotvec(rng.normal(size=(a.n, 3)) * np.radians(5)).as_matrix()
    R_est = poses[:, :3, :3] @ dR
    t_est = poses[:, :3, 3] + rng.normal(size=(a.n, 3)) * 0.01
    with tempfile.TemporaryDirectory() as tmp:
        csv = Path(tmp) / "est.csv"
        lines = ["scene_id,im_id,obj_id,score,R,t,time"]
        for k, R, t in zip(keys, R_est, t_est):
            lines.append(f"{k[0]},{k[1]},{k[2]},1.0,{' '.join(f'{v:.9f}' for v in R.ravel())},"
                         f"{' '.join(f'{v:.6f}' for v in t * 1000)},-1")
        csv.write_text("\n".join(lines) + "\n")
        compute, total, cpu = [], [], []
        for _ in range(a.repeats):
            t0 = time.perf_counter()
            est = load_estimates(csv)
            t1, c1 = time.perf_counter(), time.process_time()
            rep = evaluate(gt, est)
            t2, c2 = time.perf_counter(), time.process_time()
            compute.append(t2 - t1)
            cpu.append(c2 - c1)
            total.append(t2 - t0)
    print(json.dumps({"estimates": a.n, "points": a.points, "objects": len(models),
                      "cpu_affinity": sorted(os.sched_getaffinity(0)),
                      "metrics_wall_s_median": round(float(np.median(compute)), 3),
                      "metrics_wall_s_all": [round(x, 3) for x in compute],
                      "metrics_cpu_s_median": round(float(np.median(cpu)), 3),
                      "csv_plus_metrics_s_median": round(float(np.median(total)), 3),
                      "ADD(S)_auc_all": round(rep.all["ADD(S)"]["auc"], 2)}, indent=1))


def end_to_end(a) -> None:
    from synth.eval.evaluate import load_ground_truth
    rng = np.random.default_rng(0)
    t0 = time.perf_counter()
    gt = load_ground_truth(a.gt, n_points=a.points)
    t1 = time.perf_counter()
    n = len(gt.keys)
    dR = Rotation.from_rotvec(rng.normal(size=(n, 3)) * np.radians(5)).as_matrix()
    R_est = gt.poses[:, :3, :3] @ dR
    t_est = gt.poses[:, :3, 3] + rng.normal(size=(n, 3)) * 0.01
    with tempfile.TemporaryDirectory() as tmp:
        csv = Path(tmp) / "est.csv"
        lines = ["scene_id,im_id,obj_id,score,R,t,time"]
        lines += [f"{k[0]},{k[1]},{k[2]},1.0,{' '.join(f'{v:.9f}' for v in R.ravel())},"
                  f"{' '.join(f'{v:.6f}' for v in t * 1000)},-1" for k, R, t in zip(gt.keys, R_est, t_est)]
        csv.write_text("\n".join(lines) + "\n")
        t2 = time.perf_counter()
        rep = evaluate(gt, load_estimates(csv))
        t3 = time.perf_counter()
    print(json.dumps({"gt": a.gt, "instances": n, "load_gt_s": round(t1 - t0, 2), "csv_plus_metrics_s": round(t3 - t2, 2),
                      "ADD(S)_auc_all": round(rep.all["ADD(S)"]["auc"], 2)}, indent=1))


if __name__ == "__main__":
    main()
