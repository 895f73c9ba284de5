"""`synth eval` on known perturbations of ground truth, and on a hand-computed toy set."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import yaml
from scipy.spatial.transform import Rotation

from conftest import synth, write_spec


def write_csv(path: Path, rows) -> Path:
    lines = ["scene_id,im_id,obj_id,score,R,t,time"]
    for sid, im, oid, score, R, t in rows:
        lines.append(f"{sid},{im},{oid},{score},{' '.join(f'{v:.12g}' for v in np.ravel(R))},"
                     f"{' '.join(f'{v:.12g}' for v in np.ravel(t))},-1")
    path.write_text("\n".join(lines) + "\n")
    return path


def write_json(path: Path, rows) -> Path:
    path.write_text(json.dumps([{"scene_id": s, "im_id": i, "obj_id": o, "score": sc, "R": np.ravel(R).tolist(),
                                 "t": np.ravel(t).tolist(), "time": -1} for s, i, o, sc, R, t in rows]))
    return path


def run_eval(pred: Path, gt: Path, out: Path, *extra) -> dict:
    p = synth("eval", pred, "--gt", gt, "--out", out, *extra)
    assert "ADD(S)" in p.stdout and "all instances" in p.stdout      # the terminal table
    assert (out / "curves.png").stat().st_size > 5000
    return json.loads((out / "report.json").read_text())


# --- a hand-made toy layout: one object, five frames -------------------------------------------

def toy_layout(root: Path, pts: np.ndarray, poses: list[np.ndarray], symmetry: str = "none",
               diameter: float = 0.4) -> Path:
    (root / "objects" / "toy").mkdir(parents=True)
    (root / "classes.txt").write_text("toy\n")
    np.savetxt(root / "objects" / "toy" / "points.xyz", pts, fmt="%.9f")
    (root / "objects" / "toy" / "model_info.json").write_text(json.dumps(
        {"diameter": diameter, "symmetry": symmetry, "min": pts.min(0).tolist(), "max": pts.max(0).tolist()}))
    d = root / "data" / "toy_00000" / "data"
    d.mkdir(parents=True)
    (root / "data" / "toy_00000" / "scene_meta.yaml").write_text(yaml.safe_dump(
        {"cam_scale": 0.001, "camera": "simulated", "num_frames": len(poses), "objects": [1]}))
    for f, T in enumerate(poses):
        (d / f"{f:05d}_meta.json").write_text(json.dumps({"objects": [1], "object_poses": {"1": T.tolist()},
                                                          "intrinsic": np.eye(3).tolist(), "distortion": []}))
    return root


def random_pose(rng) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.random(random_state=rng.integers(1 << 31)).as_matrix()
    T[:3, 3] = [rng.uniform(-0.2, 0.2), rng.uniform(-0.2, 0.2), rng.uniform(0.6, 1.2)]
    return T


def test_toy_auc_matches_hand_computation(tmp_path):
    rng = np.random.default_rng(1)
    pts = rng.uniform(-0.05, 0.05, (40, 3))
    poses = [random_pose(rng) for _ in range(5)]
    gt = toy_layout(tmp_path / "toy", pts, poses, diameter=0.4)
    # pure translations of known length: ADD = the offset exactly; frame 4 has no estimate
    offsets = [0.01, 0.03, 0.05, 0.2]
    rows = []
    for f, off in enumerate(offsets):
        d = rng.normal(size=3)
        d *= off / np.linalg.norm(d)
        rows.append((0, f, 1, 1.0, poses[f][:3, :3], (poses[f][:3, 3] + d) * 1000))
    rows.append((0, 0, 1, 0.1, np.eye(3), [0, 0, 0]))        # a worse-scoring duplicate: ignored
    rep = run_eval(write_csv(tmp_path / "p.csv", rows), gt, tmp_path / "rep", "--points", "0")
    r = rep["per_object"]["1"]
    # by hand: n = 5; finite sorted within 0.1 m: 0.01, 0.03, 0.05 with accuracy 1/5, 2/5, 3/5;
    # area = 0.01*0.2 + 0.02*0.4 + 0.02*0.6 + (0.1-0.05)*0.6 = 0.052; / 0.1 x 100 = 52.0
    assert r["ADD"]["auc"] == pytest.approx(52.0, abs=1e-6)
    assert r["ADD(S)"]["auc"] == pytest.approx(52.0, abs=1e-6)        # not symmetric: ADD(S) = ADD
    assert r["ADD"]["under_2cm"] == pytest.approx(20.0, abs=1e-9)     # 1 of 5
    assert r["ADD"]["recall_0.1d"] == pytest.approx(40.0, abs=1e-9)   # < 0.04 m: 2 of 5
    assert rep["counts"] == {"gt_instances": 5, "estimates": 5, "matched": 4, "missing": 1, "unmatched_estimates": 0}
    np.testing.assert_allclose(rep["instances"]["ADD_mm"][:4], np.array(offsets) * 1000, atol=1e-6)
    assert rep["instances"]["ADD_mm"][4] is None
    # the same through the JSON form
    rep2 = run_eval(write_json(tmp_path / "p.json", rows), gt, tmp_path / "rep2", "--points", "0")
    assert rep2["per_object"]["1"]["ADD"]["auc"] == pytest.approx(52.0, abs=1e-6)


def test_adds_is_the_nearest_point_mean(tmp_path):
    """ADD-S from the KD-tree equals the brute-force definition; ADD-S <= ADD."""
    rng = np.random.default_rng(2)
    pts = rng.uniform(-0.05, 0.05, (300, 3))
    poses = [random_pose(rng) for _ in range(5)]
    gt = toy_layout(tmp_path / "toy", pts, poses, symmetry="box")
    rows, est = [], []
    for f, T in enumerate(poses):
        dR = Rotation.from_rotvec(rng.normal(size=3) * 0.2).as_matrix()
        R, t = T[:3, :3] @ dR, T[:3, 3] + rng.normal(size=3) * 0.01
        rows.append((0, f, 1, 1.0, R, t * 1000))
        est.append((R, t))
    rep = run_eval(write_csv(tmp_path / "p.csv", rows), gt, tmp_path / "rep", "--points", "0")
    for f, (T, (R, t)) in enumerate(zip(poses, est)):
        a = pts @ T[:3, :3].T + T[:3, 3]
        b = pts @ R.T + t
        add = np.linalg.norm(a - b, axis=1).mean()
        adds = np.sqrt(((a[:, None] - b[None]) ** 2).sum(-1)).min(1).mean()
        assert rep["instances"]["ADD_mm"][f] == pytest.approx(add * 1000, abs=1e-6)
        assert rep["instances"]["ADD-S_mm"][f] == pytest.approx(adds * 1000, abs=1e-6)
        assert adds <= add
    assert rep["per_object"]["1"]["symmetric"] is True
    assert rep["per_object"]["1"]["ADD(S)"] == rep["per_object"]["1"]["ADD-S"]
    # --symmetric overrides the model info's marks
    rep = run_eval(tmp_path / "p.csv", gt, tmp_path / "rep2", "--points", "0", "--symmetric", "none")
    assert rep["per_object"]["1"]["symmetric"] is False
    assert rep["per_object"]["1"]["ADD(S)"] == rep["per_object"]["1"]["ADD"]


# --- perturbed ground truth of a generated dataset ----------------------------------------------

@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("ev")
    spec = write_spec(d / "spec.yaml", {"dataset": {"scenes": 2, "frames_per_scene": 4},
                                        "objects": [{"assets": "all", "count": [5, 6]}]})
    synth("generate", spec, "--out", d / "ds", "--workers", "1", "--quiet")
    return d / "ds"


def gt_instances(ds: Path):
    """(scene_id, im_id, obj_id, T) in export order, read straight from the meta files."""
    out = []
    frames = [p for sc in sorted((ds / "data").iterdir()) for p in sorted((sc / "data").glob("*_meta.json"))]
    for g, p in enumerate(frames):
        meta = json.loads(p.read_text())
        for oid in sorted(meta["objects"]):
            out.append((g // 1000, g % 1000, oid, np.array(meta["object_poses"][str(oid)])))
    return out


def test_one_cm_along_x_gives_ten_mm(dataset, tmp_path):
    inst = gt_instances(dataset)
    rows = [(s, i, o, 1.0, T[:3, :3], (T[:3, 3] + [0.01, 0, 0]) * 1000) for s, i, o, T in inst]
    rep = run_eval(write_csv(tmp_path / "p.csv", rows), dataset, tmp_path / "rep")
    assert rep["counts"]["missing"] == 0 and rep["counts"]["matched"] == len(inst)
    np.testing.assert_allclose(rep["instances"]["ADD_mm"], 10.0, atol=1e-6)
    # ADD-S is a nearest-point distance: never above the 10 mm shift (points slide along the surface)
    assert max(rep["instances"]["ADD-S_mm"]) <= 10.0 + 1e-6
    assert min(rep["instances"]["ADD-S_mm"]) > 0.0
    for oid, r in rep["per_object"].items():
        assert r["ADD"]["mean_mm"] == pytest.approx(10.0, abs=1e-6)
        assert r["ADD"]["under_2cm"] == 100.0
        # every distance is 0.01 m. PoseCNN's VOCap takes, at each new distance, the accuracy of the
        # first sample there: 1/n on (0, 0.01], then 1 on (0.01, 0.1]: (0.01/n + 0.09) / 0.1 x 100
        n = r["instances"]
        assert r["ADD"]["auc"] == pytest.approx(90.0 + 10.0 / n, abs=1e-6)
        if not r["symmetric"]:
            assert r["ADD(S)"]["mean_mm"] == pytest.approx(10.0, abs=1e-6)
    assert len(rep["per_object"]) >= 6
    assert any(r["symmetric"] for r in rep["per_object"].values())
    assert any(not r["symmetric"] for r in rep["per_object"].values())


def test_rotation_about_symmetry_axis(dataset, tmp_path):
    inst = gt_instances(dataset)
    classes = (dataset / "classes.txt").read_text().split()
    rows, kinds = [], {}
    for s, i, o, T in inst:
        name = classes[o - 1]
        info = json.loads((dataset / "objects" / name / "model_info.json").read_text())
        lo, hi = np.array(info["min"]), np.array(info["max"])
        c, ext = (lo + hi) / 2, hi - lo
        kinds[o] = info["symmetry"]
        if info["symmetry"] == "cylinder":       # the axis whose cross-section is round
            axis = int(np.argmin([abs(ext[1] - ext[2]), abs(ext[0] - ext[2]), abs(ext[0] - ext[1])]))
            ang = np.pi / 2
        elif info["symmetry"] == "box":
            axis, ang = 2, np.pi
        else:
            rows.append((s, i, o, 1.0, T[:3, :3], T[:3, 3] * 1000))
            continue
        Ra = Rotation.from_rotvec(np.eye(3)[axis] * ang).as_matrix()
        S = np.eye(4)
        S[:3, :3], S[:3, 3] = Ra, c - Ra @ c          # rotation about the axis through the centre
        E = T @ S
        rows.append((s, i, o, 1.0, E[:3, :3], E[:3, 3] * 1000))
    rep = run_eval(write_csv(tmp_path / "p.csv", rows), dataset, tmp_path / "rep", "--points", "0")
    seen = set()
    for oid, r in rep["per_object"].items():
        kind = kinds[int(oid)]
        if kind == "none":
            assert r["ADD"]["mean_mm"] == pytest.approx(0.0, abs=1e-6)
            continue
        seen.add(kind)
        assert r["symmetric"] is True
        # ~0: what is left is the spacing of the 50,000 surface samples (about 1 mm on the cereal box)
        assert r["ADD-S"]["mean_mm"] < 1.5, (oid, r["ADD-S"])
        assert r["ADD"]["mean_mm"] > 10 * r["ADD-S"]["mean_mm"] and r["ADD"]["mean_mm"] > 5.0, (oid, r["ADD"])
        assert r["ADD(S)"]["auc"] > 98.0 and r["ADD(S)"]["under_2cm"] == 100.0
    assert seen == {"cylinder", "box"}


def test_missing_estimates_are_failures_and_bop_gt_agrees(dataset, tmp_path):
    inst = gt_instances(dataset)
    rows = [(s, i, o, 1.0, T[:3, :3], T[:3, 3] * 1000) for s, i, o, T in inst]
    dropped = rows[::3]
    kept = [r for r in rows if not any(r is d for d in dropped)]
    rep = run_eval(write_csv(tmp_path / "p.csv", kept), dataset, tmp_path / "rep")
    assert rep["counts"]["missing"] == len(dropped)
    for oid, r in rep["per_object"].items():
        n, k = r["instances"], r["estimated"]
        assert r["ADD"]["auc"] == pytest.approx(100.0 * k / n, abs=1e-6)   # exact poses: AUC = share present
        assert r["ADD(S)"]["recall_0.1d"] == pytest.approx(100.0 * k / n, abs=1e-9)
    # the same estimates scored on the BOP export of the dataset (numbered the same way)
    synth("export", "bop", dataset, "--out", tmp_path / "bop", "--keep-distortion", "--quiet")
    rep_bop = run_eval(tmp_path / "p.csv", tmp_path / "bop", tmp_path / "rep_bop")
    assert rep_bop["counts"] == rep["counts"]
    for oid, r in rep["per_object"].items():
        assert rep_bop["per_object"][oid]["ADD"]["auc"] == pytest.approx(r["ADD"]["auc"], abs=1e-6)
        assert rep_bop["per_object"][oid]["symmetric"] == r["symmetric"]


def test_eval_bad_input_one_line(dataset, tmp_path):
    bad = tmp_path / "bad.csv"
    bad.write_text("scene_id,im_id,obj_id,score,R,t,time\n0,0,1,1.0,1 0 0 0 1 0 0 0,0 0 0,-1\n")
    p = synth("eval", bad, "--gt", dataset, check=False)
    assert p.returncode == 2 and "Traceback" not in p.stderr
    assert "bad.csv: line 2: R" in p.stderr and len(p.stderr.strip().splitlines()) == 1
    p = synth("eval", tmp_path / "none.csv", "--gt", dataset, check=False)
    assert p.returncode == 2 and "not found" in p.stderr
