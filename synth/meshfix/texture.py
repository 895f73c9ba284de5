"""Re-parametrisation (xatlas) and the texture-error measure of ``synth repair``."""

from __future__ import annotations

import numpy as np

from synth.meshfix.mesh import ScanMesh, closest_points, sample_texture, surface_colors, vertex_normals
from synth.meshfix.report import TextureError


def parametrize(vertices: np.ndarray, faces: np.ndarray, texture_size: int
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """xatlas charts and packing. Returns (faces into ``vertices``, uv (U,2), uv faces (F,3))."""
    import xatlas

    atlas = xatlas.Atlas()
    atlas.add_mesh(vertices.astype(np.float32), faces.astype(np.uint32))
    chart = xatlas.ChartOptions()
    chart.max_iterations = 1
    # a bound on the chart area: on a smooth closed reconstruction the unbounded charting
    # and packing took 27 s for 25k faces (400 charts), bounded 2.5 s (117 charts, 70 %
    # of the atlas used instead of 83 %); measured on 2 loaded cores
    tri = vertices[faces]
    total = 0.5 * float(np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1).sum())
    chart.max_chart_area = total / 40
    pack = xatlas.PackOptions()
    pack.resolution = int(texture_size)
    pack.padding = 2
    pack.bilinear = True
    pack.bruteForce = False
    atlas.generate(chart_options=chart, pack_options=pack)
    vmapping, indices, uvs = atlas[0]
    pos_faces = vmapping[indices].astype(np.int64)
    return pos_faces, uvs.astype(np.float64), indices.astype(np.int64)


def texture_error(reference: ScanMesh, result: ScanMesh, points: np.ndarray, faces_idx: np.ndarray,
                  bary: np.ndarray, max_dist: float) -> TextureError:
    """PSNR of the baked colour against the original at result surface points that lie
    on the original surface (within ``max_dist``); hole caps have no original colour."""
    if reference.texture is None and reference.vertex_colors is None:
        return TextureError(None, None, 0, "input has no colour; a constant grey texture was written")
    got = sample_texture(result.texture, np.einsum("ij,ijk->ik", bary, result.wedge_uv[faces_idx]))
    d, rf, rb = closest_points(points, reference.vertices, reference.faces, k=12, oversample=1)
    ok = d <= max_dist
    if ok.sum() == 0:
        return TextureError(None, None, 0, "no result point lies on the input surface")
    want = surface_colors(reference, rf[ok], rb[ok])
    mse = float(((got[ok] - want) ** 2).mean())
    psnr = 99.0 if mse <= 1e-10 else 10 * np.log10(255.0**2 / mse)
    return TextureError(float(psnr), float(np.sqrt(mse)), int(ok.sum()),
                        "RGB 0..255 at result surface points on the input surface")


def bake_positions(verts: np.ndarray, faces: np.ndarray, obj: ScanMesh, rng: np.random.Generator
                   ) -> tuple[np.ndarray, dict]:
    """Where the texture transfer looks from: each vertex snapped onto the original
    surface (MeshLab's transfer picks wrong colours for a target lying just outside the
    source, e.g. an alpha wrap's offset), then a hair inside it (on or just outside a
    flat source region it returns wrong texels, just inside it is right).  A vertex whose
    snap would fold or collapse one of its faces (turned by more than 60 degrees) stays
    where it is, as the wrap's projection does.  (Tried against the rebuilt 5.5 cm box's
    22 dB - 4 % of its surface baked as uniform, too dark patches -: no change; the
    cause there is still open.)"""
    diag = obj.diagonal()
    d_snap, f_snap, b_snap = closest_points(verts, obj.vertices, obj.faces, k=12, rng=rng, oversample=1)
    snapped = np.einsum("ij,ijk->ik", b_snap, obj.vertices[obj.faces[f_snap]])
    snap = d_snap < 0.01 * diag
    n0 = _unit_normals(verts, faces)
    kept_back = 0
    for _ in range(3):
        bake = np.where(snap[:, None], snapped, verts)
        folded = np.einsum("ij,ij->i", n0, _unit_normals(bake, faces)) < 0.5
        if not folded.any():
            break
        back = np.unique(faces[folded])
        kept_back += int(snap[back].sum())
        snap[back] = False
    bake = np.where(snap[:, None], snapped, verts)
    bake = bake - vertex_normals(bake, faces) * (2e-4 * diag)
    return bake, {"snapped_vertices": int(snap.sum()), "snap_reverted": kept_back}


def _unit_normals(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    t = v[f]
    n = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
    length = np.linalg.norm(n, axis=1, keepdims=True)
    return np.where(length > 0, n / np.maximum(length, 1e-300), 0.0)
