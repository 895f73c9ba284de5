"""Re-parametrisation (xatlas) and the texture-error measure of ``synth repair``."""

from __future__ import annotations

import numpy as np

from synth.meshfix.mesh import ScanMesh, closest_points, sample_texture, surface_colors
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
