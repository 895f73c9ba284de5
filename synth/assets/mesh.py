"""Loading models into flat arrays every renderer can upload, plus derived model data."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from synth.confinement import check_confined, check_file, read_bytes
from synth.errors import SynthError


@dataclass(frozen=True)
class MeshData:
    """Triangle soup ready for rasterisation; object frame, metres."""

    vertices: np.ndarray     # (N, 3) float32
    normals: np.ndarray      # (N, 3) float32
    uv: np.ndarray           # (N, 2) float32 (zeros when untextured)
    faces: np.ndarray        # (M, 3) uint32
    texture: np.ndarray | None  # (H, W, 3) uint8, row 0 = top of the image (v = 1)
    colour: tuple[float, float, float] = (0.7, 0.7, 0.7)  # when neither texture nor vertex colours
    # (N, 3) uint8 sRGB per-vertex colours, or None. Every backend interpolates them linearly
    # across each face in the sRGB encoding, as it filters a texture's sRGB texels, then decodes
    # to linear light the way it decodes a texel: a vertex colour c renders as a texel c would.
    # A model with a texture has no vertex colours here (the texture wins, load_mesh).
    vertex_colours: np.ndarray | None = None


def read_model(path: str | Path):
    """A model file as trimesh reads it (one mesh, unprocessed: the vertices as stored); a missing,
    unreadable or faceless file is one SynthError naming it."""
    import trimesh
    path = Path(path)
    check_confined(path, str(path))
    if not path.is_file():
        raise SynthError(f"{path}: model file not found")
    check_file(path, str(path))
    try:
        mesh = trimesh.load(path, force="mesh", process=False, resolver=_confined_resolver(path))
    except SynthError:
        raise
    except Exception as exc:  # trimesh raises many types for broken files
        raise SynthError(f"{path}: cannot read model ({type(exc).__name__}: {exc})") from None
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise SynthError(f"{path}: model has no faces")
    return mesh


def _confined_resolver(path: Path):
    """trimesh's resolver for the files a model pulls in (MTL, textures, glTF buffers), reading each
    through :func:`synth.confinement.read_bytes`: confined, regular files only, bounded."""
    from trimesh.resolvers import FilePathResolver

    class Confined(FilePathResolver):
        def get(self, name: str):
            for candidate in (name.strip(), name.strip().lstrip("/"), os.path.split(name)[-1]):
                try:
                    p = self.absolute(candidate)
                except ValueError:
                    continue
                if p.exists():
                    return read_bytes(p, f"{path}: {name}")
            raise FileNotFoundError(name)

    return Confined(str(path))


def load_mesh(path: str | Path, scale: float = 1.0) -> MeshData:
    import trimesh
    path = Path(path)
    mesh = read_model(path)
    V = np.asarray(mesh.vertices, np.float64) * scale
    F = np.asarray(mesh.faces, np.uint32)
    texture, uv, colour = None, np.zeros((len(V), 2), np.float32), (0.7, 0.7, 0.7)
    vis = mesh.visual
    if isinstance(vis, trimesh.visual.TextureVisuals) and vis.uv is not None and len(vis.uv) == len(V):
        uv = np.asarray(vis.uv, np.float32)
        img = getattr(vis.material, "image", None) or getattr(vis.material, "baseColorTexture", None)
        if img is not None:
            texture = np.asarray(img.convert("RGB"))
        else:
            c = getattr(vis.material, "diffuse", None)
            if c is None:
                c = getattr(vis.material, "baseColorFactor", None)
            if c is not None:
                colour = tuple(float(x) / 255.0 for x in np.asarray(c)[:3])
    vertex_colours = None
    if texture is None and hasattr(vis, "vertex_colors") and vis.kind == "vertex":
        # per-vertex colours (a BOP/Linemod PLY's red green blue): kept per vertex, interpolated
        # across the faces by the renderers (a texture, when the model has one, wins)
        vertex_colours = np.ascontiguousarray(np.asarray(vis.vertex_colors)[:, :3], np.uint8)
    normals = np.asarray(mesh.vertex_normals, np.float32)
    return MeshData(V.astype(np.float32), normals, uv, F, texture, colour, vertex_colours)


def vertex_colours_to_texture(mesh: MeshData, cell: int = 16, margin: int = 6) -> MeshData:
    """``mesh`` with its vertex colours baked into a texture: each face a right triangle in its own
    ``cell`` x ``cell`` texel square, its corners on the centres of texels ``margin`` texels in from
    the square's sides, and every texel of the square the face's linear colour function there
    (extrapolated past the triangle, so filtering near its edges reads the same plane). The vertices
    are split per face. Exact up to the uint8 rounding of the texels under bilinear filtering at mip
    levels L with 1.5 * 2**L <= ``margin`` (beyond, the neighbouring squares bleed in). The
    reference the renderers' vertex colours are measured against (tests/test_vertex_colours.py)
    and what the per-ray renderer (synth.render.raycast, which reads textures only) shades."""
    if mesh.vertex_colours is None:
        raise ValueError("mesh has no vertex colours")
    if cell - 2 * margin < 2:
        raise ValueError("cell too small for its margin")
    F = mesh.faces.astype(np.int64)
    M = len(F)
    side = int(np.ceil(np.sqrt(M)))
    size = side * cell
    C = mesh.vertex_colours.astype(np.float64)[F]            # (M, 3 corners, 3)
    # texel (i, j) of a square, centre (i + 0.5, j + 0.5): corner 0 at texel (margin, margin), 1 at
    # (cell-1-margin, margin), 2 at (margin, cell-1-margin); colour C0 + a (C1 - C0) + b (C2 - C0)
    k = (np.arange(cell) - margin) / (cell - 1 - 2 * margin)
    a, b = k[None, :], k[:, None]                              # (row b, column a)
    cells = (C[:, 0, None, None] + a[None, ..., None] * (C[:, 1] - C[:, 0])[:, None, None]
             + b[None, ..., None] * (C[:, 2] - C[:, 0])[:, None, None])
    cells = np.clip(np.rint(cells), 0, 255).astype(np.uint8)   # (M, cell, cell, 3)
    tex = np.zeros((side * side, cell, cell, 3), np.uint8)
    tex[:M] = cells
    tex = tex.reshape(side, side, cell, cell, 3).transpose(0, 2, 1, 3, 4).reshape(size, size, 3)
    f = np.arange(M)
    x0, y0 = (f % side) * cell, (f // side) * cell              # the cell's top-left texel
    lo, hi = margin + 0.5, cell - margin - 0.5
    px = np.stack([x0 + lo, x0 + hi, x0 + lo], 1)               # (M, 3) texel-space x of the corners
    py = np.stack([y0 + lo, y0 + lo, y0 + hi], 1)
    uv = np.stack([px / size, 1.0 - py / size], -1).reshape(-1, 2).astype(np.float32)  # row 0 at v = 1
    return MeshData(mesh.vertices[F].reshape(-1, 3), mesh.normals[F].reshape(-1, 3), uv,
                    np.arange(3 * M, dtype=np.uint32).reshape(M, 3), tex, mesh.colour, None)


def sample_surface(vertices: np.ndarray, faces: np.ndarray, n: int,
                   rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Area-uniform surface samples: (points (n, 3), face index (n,), barycentrics (n, 3)).

    The one surface sampler (``points.xyz``, mesh repair's metrics and symmetry tests)."""
    tri = np.asarray(vertices, np.float64)[faces]
    areas = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    total = areas.sum()
    if total <= 0:
        raise ValueError("mesh has no area")
    face_idx = rng.choice(len(tri), size=n, p=areas / total)
    r1 = np.sqrt(rng.random(n))
    r2 = rng.random(n)
    bary = np.stack([1 - r1, r1 * (1 - r2), r1 * r2], axis=1)
    return np.einsum("ij,ijk->ik", bary, tri[face_idx]), face_idx, bary


MODEL_POINTS = 50_000   # samples in a points.xyz made for a model that came without one


def model_points(path: str | Path, scale: float = 1.0) -> np.ndarray:
    """The surface samples (n, 3, metres) standing in for a model's missing ``points.xyz``: the
    same :data:`MODEL_POINTS` area-uniform samples (seed 0) wherever they are made - the asset
    registry, the layout's ``models/``, the importers."""
    mesh = load_mesh(path, scale)
    return sample_surface(mesh.vertices, mesh.faces, MODEL_POINTS, np.random.default_rng(0))[0]


def compute_model_info(mesh: MeshData) -> "ModelInfo":
    """The :class:`~synth.assets.model_info.ModelInfo` of a loaded model (full precision)."""
    from synth.assets.model_info import compute_model_info as compute
    return compute(mesh.vertices.astype(np.float64), mesh.faces)
