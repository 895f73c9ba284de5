"""Small, exact geometry helpers shared by every stage.

Conventions used throughout synth:
- World frame: Z up, metres.
- Camera frame: OpenCV (x right, y down, z forward), metres.
- Poses are 4x4 float64 homogeneous transforms named ``T_a_b`` (maps b-frame points into a).
"""

from __future__ import annotations

import numpy as np


def make_transform(R: np.ndarray | None = None, t: np.ndarray | None = None) -> np.ndarray:
    T = np.eye(4)
    if R is not None:
        T[:3, :3] = R
    if t is not None:
        T[:3, 3] = t
    return T


def invert(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid transform."""
    R, t = T[:3, :3], T[:3, 3]
    Ti = np.eye(4)
    Ti[:3, :3] = R.T
    Ti[:3, 3] = -R.T @ t
    return Ti


def transform_points(T: np.ndarray, pts: np.ndarray) -> np.ndarray:
    return pts @ T[:3, :3].T + T[:3, 3]


def look_at(eye: np.ndarray, target: np.ndarray, up=(0.0, 0.0, 1.0), roll: float = 0.0) -> np.ndarray:
    """T_world_cam for an OpenCV camera at ``eye`` looking at ``target``.

    ``roll`` (radians) rotates the image about the optical axis (positive = clockwise in the image).
    """
    eye = np.asarray(eye, float)
    z = np.asarray(target, float) - eye
    z /= np.linalg.norm(z)
    up = np.asarray(up, float)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-9:  # looking straight along up: pick any perpendicular
        x = np.cross(z, np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0]))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z], axis=1)
    if roll:
        c, s = np.cos(roll), np.sin(roll)
        R = R @ np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return make_transform(R, eye)


def axis_angle(axis, angle: float) -> np.ndarray:
    axis = np.asarray(axis, float)
    axis = axis / np.linalg.norm(axis)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * (K @ K)


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    """A rotation drawn uniformly (Haar measure) on SO(3): scipy's ``Rotation.random``."""
    from scipy.spatial.transform import Rotation
    return Rotation.random(random_state=rng).as_matrix()


_AXES = {"x": (1.0, 0.0, 0.0), "y": (0.0, 1.0, 0.0), "z": (0.0, 0.0, 1.0)}


def rotation_about_axes(rng: np.random.Generator, axes: list[str]) -> np.ndarray:
    """Uniform angles about the named object axes, composed in order."""
    R = np.eye(3)
    for a in axes:
        R = R @ axis_angle(_AXES[a], rng.uniform(0.0, 2.0 * np.pi))
    return R


def kelvin_to_rgb(kelvin: float) -> np.ndarray:
    """Linear RGB (max channel 1) of a black body, Tanner Helland's fit (1000-40000 K)."""
    t = np.clip(kelvin, 1000.0, 40000.0) / 100.0
    r = 255.0 if t <= 66 else 329.698727446 * (t - 60) ** -0.1332047592
    g = 99.4708025861 * np.log(t) - 161.1195681661 if t <= 66 else 288.1221695283 * (t - 60) ** -0.0755148492
    b = 255.0 if t >= 66 else (0.0 if t <= 19 else 138.5177312231 * np.log(t - 10) - 305.0447927307)
    rgb = np.clip(np.array([r, g, b]) / 255.0, 0.0, 1.0)
    return rgb / rgb.max()


def obb_overlap(c1, R1, h1, c2, R2, h2, margin: float = 0.0) -> bool:
    """Separating-axis test for two oriented boxes (centres, rotations, half extents)."""
    h1 = np.asarray(h1) + margin / 2
    h2 = np.asarray(h2) + margin / 2
    R = R1.T @ R2
    t = R1.T @ (np.asarray(c2) - np.asarray(c1))
    absR = np.abs(R) + 1e-9
    for i in range(3):
        if abs(t[i]) > h1[i] + absR[i] @ h2:
            return False
    for j in range(3):
        if abs(t @ R[:, j]) > h1 @ absR[:, j] + h2[j]:
            return False
    for i in range(3):
        for j in range(3):
            i1, i2 = (i + 1) % 3, (i + 2) % 3
            j1, j2 = (j + 1) % 3, (j + 2) % 3
            ra = h1[i1] * absR[i2, j] + h1[i2] * absR[i1, j]
            rb = h2[j1] * absR[i, j2] + h2[j2] * absR[i, j1]
            if abs(t[i2] * R[i1, j] - t[i1] * R[i2, j]) > ra + rb:
                return False
    return True
