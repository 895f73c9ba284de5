"""Pose error metrics as DTTD (after PoseCNN) and the BOP toolkit compute them.

- ADD: mean distance between the model points under the true and the estimated pose.
- ADD-S: mean distance from each point under the true pose to the *nearest* point under the
  estimated pose (a KD-tree over the model points, queried in the model frame).
- ADD(S): ADD-S for symmetric objects, ADD for the others.
- AUC: area under accuracy-vs-threshold over an absolute [0, 0.1] m, as PoseCNN's YCB-Video
  toolbox (``VOCap``): distances above 0.1 m are failures, the curve is the running share of
  sorted distances (with the precision-envelope step of VOC), the area is normalised by 0.1
  and reported x100.
- the share under 2 cm, and BOP's recall: error < 0.1 x the object's diameter.
All distances in metres; missing estimates are ``inf`` (failures everywhere).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

AUC_MAX = 0.1          # m
UNDER = 0.02           # m


def _chunks(n: int, size: int):
    for i in range(0, n, size):
        yield slice(i, min(i + size, n))


def add(pts: np.ndarray, R_gt: np.ndarray, t_gt: np.ndarray, R_est: np.ndarray, t_est: np.ndarray,
        chunk: int = 2048) -> np.ndarray:
    """ADD of N poses of one object: ``pts`` (P, 3), rotations (N, 3, 3), translations (N, 3)."""
    out = np.empty(len(R_gt))
    for s in _chunks(len(R_gt), chunk):
        dR = R_gt[s] - R_est[s]
        diff = np.matmul(pts[None], dR.transpose(0, 2, 1)) + (t_gt[s] - t_est[s])[:, None, :]
        out[s] = np.sqrt((diff * diff).sum(-1)).mean(1)
    return out


def adds(pts: np.ndarray, R_gt: np.ndarray, t_gt: np.ndarray, R_est: np.ndarray, t_est: np.ndarray,
         tree: cKDTree | None = None, chunk: int = 2048) -> np.ndarray:
    """ADD-S of N poses of one object: for each point under the true pose, the distance to the
    nearest point under the estimated pose - found in the model frame, in one KD-tree."""
    tree = tree or cKDTree(pts)
    out = np.empty(len(R_gt))
    for s in _chunks(len(R_gt), chunk):
        # q = R_est^T (R_gt p + t_gt - t_est): the true points seen in the estimated model frame
        cam = np.matmul(pts[None], R_gt[s].transpose(0, 2, 1)) + (t_gt[s] - t_est[s])[:, None, :]
        q = np.matmul(cam, R_est[s])                  # rows: (R_est^T c)^T = c^T R_est
        d, _ = tree.query(q.reshape(-1, 3), k=1, workers=1)
        out[s] = d.reshape(q.shape[:2]).mean(1)
    return out


def auc(distances: np.ndarray, max_distance: float = AUC_MAX) -> float:
    """PoseCNN's accuracy-threshold AUC, x100 (YCB-Video toolbox ``VOCap`` x 10 x 100)."""
    d = np.asarray(distances, float)
    n = len(d)
    if n == 0:
        return 0.0
    d = np.sort(np.where(d > max_distance, np.inf, d))
    acc = np.arange(1, n + 1) / n
    finite = np.isfinite(d)
    rec, prec = d[finite], acc[finite]
    if not len(rec):
        return 0.0
    mrec = np.concatenate([[0.0], rec, [max_distance]])
    mpre = np.concatenate([[0.0], prec, [prec[-1]]])
    mpre = np.maximum.accumulate(mpre)
    i = np.flatnonzero(mrec[1:] != mrec[:-1]) + 1
    return float(np.sum((mrec[i] - mrec[i - 1]) * mpre[i]) / max_distance * 100.0)


def curve(distances: np.ndarray, thresholds: np.ndarray) -> np.ndarray:
    """Share (0-1) of distances <= each threshold."""
    d = np.sort(np.asarray(distances, float))
    if not len(d):
        return np.zeros(len(thresholds))
    return np.searchsorted(d, thresholds, side="right") / len(d)


def summary(distances: np.ndarray, diameter: float) -> dict:
    """AUC (x100), share < 2 cm (%), BOP recall < 0.1 x diameter (%), mean of the finite (mm)."""
    d = np.asarray(distances, float)
    n = len(d)
    fin = d[np.isfinite(d)]
    return {"auc": auc(d), "under_2cm": float(100.0 * np.mean(d < UNDER)) if n else 0.0,
            "recall_0.1d": float(100.0 * np.mean(d < 0.1 * diameter)) if n else 0.0,
            "mean_mm": float(fin.mean() * 1000.0) if len(fin) else None}
