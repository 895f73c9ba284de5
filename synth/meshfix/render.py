"""``before_after.png``: a software point-splat render of input and result.

No OpenGL: dense coloured surface samples are projected orthographically and z-buffered
with numpy, shaded with a headlight.  Holes show as background, so a person sees what
the repair closed, removed and re-textured.  Takes well under a second.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw

from synth.meshfix.mesh import ScanMesh, face_normals, sample_surface, surface_colors

VIEWS_DEG = ((0.0, 20.0), (90.0, 20.0), (200.0, 35.0), (45.0, -60.0))  # azimuth, elevation


def _rotation(azimuth: float, elevation: float) -> np.ndarray:
    a, e = np.radians(azimuth), np.radians(elevation)
    rz = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    rx = np.array([[1, 0, 0], [0, np.cos(e), -np.sin(e)], [0, np.sin(e), np.cos(e)]])
    # camera looks along +y of the rotated frame; z is up in the image
    return rx @ rz


def render_views(mesh: ScanMesh, centre: np.ndarray, radius: float, rng: np.random.Generator,
                 size: int = 256, samples: int = 250_000) -> list[np.ndarray]:
    pts, fidx, bary = sample_surface(mesh.vertices, mesh.faces, samples, rng)
    col = surface_colors(mesh, fidx, bary)
    nrm = face_normals(mesh.vertices, mesh.faces)[fidx]
    images = []
    for az, el in VIEWS_DEG:
        r = _rotation(az, el)
        p = (pts - centre) @ r.T
        n = nrm @ r.T
        x = ((p[:, 0] / radius) * 0.5 + 0.5) * (size - 1)
        y = ((-p[:, 2] / radius) * 0.5 + 0.5) * (size - 1)
        depth = p[:, 1]
        ok = (x >= 0) & (x < size) & (y >= 0) & (y < size)
        pix = y[ok].astype(np.int64) * size + x[ok].astype(np.int64)
        order = np.argsort(depth[ok], kind="stable")  # nearest (smallest y) first
        pix_sorted = pix[order]
        _, first = np.unique(pix_sorted, return_index=True)
        chosen = order[first]
        shade = 0.35 + 0.65 * np.abs(n[ok][chosen, 1])
        img = np.full((size * size, 3), 255.0)
        img[pix[chosen]] = col[ok][chosen] * shade[:, None]
        images.append(np.clip(img.reshape(size, size, 3), 0, 255).astype(np.uint8))
    return images


def before_after(before: ScanMesh, after: ScanMesh, path: Path, rng: np.random.Generator,
                 size: int = 256, labels: tuple[str, str] = ("input", "repaired")) -> None:
    """Write a 2-row image: input views on top, result views below (same camera).

    Both meshes must be in the same frame (the input mapped by ``input_to_output``).
    """
    lo_all = np.minimum(before.vertices.min(0), after.vertices.min(0))
    hi_all = np.maximum(before.vertices.max(0), after.vertices.max(0))
    centre = (after.vertices.min(0) + after.vertices.max(0)) / 2
    radius = 0.55 * float(np.linalg.norm(hi_all - lo_all)) or 1.0
    rows = [render_views(m, centre, radius, rng, size) for m in (before, after)]
    canvas = Image.new("RGB", (size * len(VIEWS_DEG), size * 2), "white")
    draw = ImageDraw.Draw(canvas)
    for r, row in enumerate(rows):
        for c, im in enumerate(row):
            canvas.paste(Image.fromarray(im), (c * size, r * size))
        draw.text((4, r * size + 4), labels[r], fill=(200, 0, 0))
    canvas.save(path)
