"""Import speed and ICP accuracy: a generated set (free-floating asymmetric objects, clean depth,
pinhole) is exported with `synth export bop`, its poses perturbed by 1 cm / 3 deg, and imported
back with and without `--refine icp`. Prints frames/s of each import and the pose errors after ICP.

    .venv/bin/python scripts/bench_import.py [--frames 12] [--res 640 360] [--repeats 3]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import yaml
from scipy.spatial.transform import Rotation

REPO = Path(__file__).resolve().parents[1]


def synth(*args):
    subprocess.run([sys.executable, "-m", "synth.cli", *map(str, args)], cwd=REPO, check=True,
                   stdout=subprocess.DEVNULL)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=12)
    ap.add_argument("--res", type=int, nargs=2, default=(640, 360))
    ap.add_argument("--repeats", type=int, default=3)
    a = ap.parse_args()
    W, H = a.res
    f = 300.0 * W / 320
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        spec = {"version": 1, "dataset": {"name": "b", "scenes": 1, "frames_per_scene": a.frames, "seed": 3},
                "camera": {"preset": "custom", "resolution": [W, H], "fx": f, "fy": f, "cx": W / 2 - 0.5,
                           "cy": H / 2 - 0.5, "distortion": []},
                "sensor": "ideal", "objects": [{"assets": ["cereal_box", "cheez-it_box", "pop-tarts_box", "mustard"],
                                                "count": [2, 3]}],
                "placement": {"mode": "free", "volume": {"center": [0, 0, 0.65], "extent": [0.12, 0.06, 0.08]},
                              "mix": {"single": 0, "apart": 1, "cluttered": 0}},
                "camera_motion": {"mode": "fixed"}}
        (tmp / "s.yaml").write_text(yaml.safe_dump(spec))
        synth("generate", tmp / "s.yaml", "--out", tmp / "gen", "--quiet", "--workers", "1")
        synth("export", "bop", tmp / "gen", "--out", tmp / "bop", "--quiet")
        gt_file = next((tmp / "bop" / "train_pbr").glob("*/scene_gt.json"))
        gt = json.loads(gt_file.read_text())
        truth, rng = {}, np.random.default_rng(0)
        for im, objs in gt.items():
            for g in objs:
                R = np.array(g["cam_R_m2c"]).reshape(3, 3)
                t = np.array(g["cam_t_m2c"])
                truth[(int(im), g["obj_id"])] = (R, t)
                ax = rng.normal(size=3)
                d = rng.normal(size=3)
                g["cam_R_m2c"] = (Rotation.from_rotvec(np.radians(3) * ax / np.linalg.norm(ax)).as_matrix() @ R).ravel().tolist()
                g["cam_t_m2c"] = (t + 10.0 * d / np.linalg.norm(d)).tolist()
        gt_file.write_text(json.dumps(gt))
        times = {"plain": [], "icp": []}
        for r in range(a.repeats):
            for kind in times:
                out = tmp / f"{kind}{r}"
                t0 = time.perf_counter()
                synth("import", "bop", tmp / "bop" / "train_pbr", "--out", out, *(["--refine", "icp"] if kind == "icp" else []))
                times[kind].append(time.perf_counter() - t0)
        errs = []
        ims = sorted(int(k) for k in gt)
        for k, im in enumerate(ims):
            meta = json.loads(next((tmp / "icp0" / "data").glob(f"*/data/{k:05d}_meta.json")).read_text())
            for oid, T in meta["object_poses"].items():
                R, t = truth[(im, int(oid))]
                T = np.array(T)
                errs.append((np.linalg.norm(T[:3, 3] * 1000 - t),
                             np.degrees(Rotation.from_matrix(T[:3, :3] @ R.T).magnitude())))
        errs = np.array(errs)
        n = len(ims)
        print(f"{n} frames {W}x{H}, {len(errs)} objects; median of {a.repeats} runs (whole command, incl. start-up):")
        for kind, v in times.items():
            print(f"  import {kind:5s}: {np.median(v):.1f} s = {n / np.median(v):.2f} frames/s")
        print(f"  ICP from 1 cm / 3 deg: translation error median {np.median(errs[:, 0]):.3f} mm, max "
              f"{errs[:, 0].max():.3f} mm; rotation median {np.median(errs[:, 1]):.4f} deg, max {errs[:, 1].max():.4f} deg; "
              f"{int(((errs[:, 0] < 2) & (errs[:, 1] < 0.5)).sum())}/{len(errs)} within 2 mm / 0.5 deg")
        for (dt, dr), (k, oid) in zip(errs, [(k, o) for k, im in enumerate(ims) for o in json.loads(next(
                (tmp / "icp0" / "data").glob(f"*/data/{k:05d}_meta.json")).read_text())["object_poses"]]):
            if dt >= 2 or dr >= 0.5:
                q = json.loads(next((tmp / "icp0" / "data").glob(f"*/data/{k:05d}_meta.json")).read_text())["quality"][oid]
                print(f"    frame {k} object {oid}: {dt:.2f} mm {dr:.3f} deg, {q['labelled_pixels']} labelled px, icp {q.get('icp')}")


if __name__ == "__main__":
    main()
