"""Generated Polycam-like scans with known ground truth, for tests and the benchmark.

A scan is a textured can (cylinder) or box, exported the way phone-scan apps do:
vertices split along UV seams, and optionally every defect seen on real exports
(see the reference notes on phone scans):

* the support table baked in and fused to the object's bottom rim,
* a big hole underneath (the bottom was never seen), a few small holes,
* floating fragments, duplicate faces, non-manifold edges (fins) and vertices
  (bow-ties), needle (zero-area) faces, a face crossing the wall (self-intersection),
* mm units, absolute texture paths from the scanning machine in the MTL, extra
  texture maps with non-standard keys, or a Y-up GLB.

The realistic corpus - fragmented scans with hundreds of charts, holes and fragments,
calibrated against a real Polycam export - is :mod:`synth.meshfix.scan_corpus`, which
builds on the writers here (a module of its own to keep both under 600 lines).

All randomness goes through the ``numpy.random.Generator`` passed in.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from PIL import Image


@dataclass
class Defects:
    support: bool = True
    bottom_hole: bool = True
    small_holes: int = 3
    fragments: int = 3
    duplicate_faces: int = 30
    fins: int = 3
    bowties: int = 2
    needles: int = 5
    crossing_face: bool = True


@dataclass
class Scan:
    path: Path
    #: the clean object, metres, Z up (before defects and unit/axis changes)
    true_min: np.ndarray
    true_max: np.ndarray
    faces: int
    defects: Defects = field(default_factory=Defects)


def texture_image(size: int = 512) -> np.ndarray:
    """A smooth, colourful pattern (so a re-bake can be judged by PSNR)."""
    y, x = np.mgrid[0:size, 0:size] / size
    r = 128 + 100 * np.sin(2 * np.pi * 3 * x)
    g = 128 + 100 * np.cos(2 * np.pi * 2 * y)
    b = 128 + 80 * np.sin(2 * np.pi * 2 * (x + y))
    return np.clip(np.stack([r, g, b], -1), 0, 255).astype(np.uint8)


def _grid(nu: int, nv: int) -> np.ndarray:
    """Triangles of an (nu+1) x (nv+1) vertex grid, row-major."""
    i, j = np.mgrid[0:nu, 0:nv]
    a = (i * (nv + 1) + j).ravel()
    b, c, d = a + nv + 1, a + 1, a + nv + 2
    return np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)])


class _Builder:
    """Accumulates per-UV-split vertices (position + uv) and faces."""

    def __init__(self) -> None:
        self.pos: list[np.ndarray] = []
        self.uv: list[np.ndarray] = []
        self.faces: list[np.ndarray] = []
        self.n = 0

    def add(self, pos: np.ndarray, uv: np.ndarray, faces: np.ndarray) -> np.ndarray:
        idx = np.arange(self.n, self.n + len(pos))
        self.pos.append(pos)
        self.uv.append(uv)
        self.faces.append(faces + self.n)
        self.n += len(pos)
        return idx

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return np.concatenate(self.pos), np.concatenate(self.uv), np.concatenate(self.faces)


def can_mesh(radius: float = 0.04, height: float = 0.12, n_theta: int = 128, n_z: int = 48,
             n_r: int = 12, support: bool = True, bottom: bool = False,
             table_radius: float = 0.16, table_rings: int = 10) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict]:
    """A UV-split can; optional table annulus sharing the bottom rim positions."""
    bld = _Builder()
    th = np.linspace(0, 2 * np.pi, n_theta + 1)  # seam column duplicated
    z = np.linspace(0, height, n_z + 1)
    T, Z = np.meshgrid(th, z, indexing="ij")
    side = np.stack([radius * np.cos(T), radius * np.sin(T), Z], -1).reshape(-1, 3)
    side_uv = np.stack([T / (2 * np.pi), 0.5 + 0.5 * Z / height], -1).reshape(-1, 2) * [1.0, 1.0]
    side_uv[:, 1] = 0.5 + 0.45 * (side_uv[:, 1] - 0.5) / 0.5
    bld.add(side, side_uv, _grid(n_theta, n_z))  # outward winding

    def cap(zc: float, flip: bool, u0: float) -> None:
        r = np.linspace(0, radius, n_r + 1)[1:]
        R, TT = np.meshgrid(r, th[:-1], indexing="ij")
        pts = np.stack([R * np.cos(TT), R * np.sin(TT), np.full_like(R, zc)], -1).reshape(-1, 3)
        pts = np.vstack([[0, 0, zc], pts])
        uvc = np.stack([u0 + 0.22 * (1 + pts[:, 0] / radius), 0.22 * (1 + pts[:, 1] / radius)], -1)
        faces = []
        for k in range(n_theta):  # centre fan
            faces.append([0, 1 + k, 1 + (k + 1) % n_theta])
        for ring in range(n_r - 1):
            for k in range(n_theta):
                a = 1 + ring * n_theta + k
                b = 1 + ring * n_theta + (k + 1) % n_theta
                c, d = a + n_theta, b + n_theta
                faces += [[a, c, d], [a, d, b]]
        f = np.array(faces)
        bld.add(pts, uvc, f[:, ::-1] if flip else f)

    cap(height, False, 0.0)
    if bottom:
        cap(0.0, True, 0.5)
    info = {"object_faces": sum(len(f) for f in bld.faces)}
    if support:
        rr = np.linspace(radius, table_radius, table_rings + 1)
        R, TT = np.meshgrid(rr, th, indexing="ij")
        pts = np.stack([R * np.cos(TT), R * np.sin(TT), np.zeros_like(R)], -1).reshape(-1, 3)
        uvt = np.stack([0.55 + 0.4 * (R / table_radius) * 0.5 * (1 + np.cos(TT)),
                        0.02 + 0.2 * (R / table_radius) * 0.5 * (1 + np.sin(TT))], -1).reshape(-1, 2)
        # rows are rings; the first ring coincides with the can's bottom rim
        f = _grid(table_rings, n_theta)
        bld.add(pts, uvt, f)
    v, uv, f = bld.arrays()
    return v, uv, f, info


def box_mesh(size: tuple[float, float, float] = (0.10, 0.07, 0.05), n: int = 24
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict]:
    """A UV-split box: each side its own grid and its own tile of a 3x2 atlas."""
    bld = _Builder()
    sx, sy, sz = (s / 2 for s in size)
    half = np.array([sx, sy, sz])
    tiles = [(0, 0), (1, 0), (2, 0), (0, 1), (1, 1), (2, 1)]
    t = 0
    for axis in range(3):
        for sign in (-1.0, 1.0):
            a1, a2 = [k for k in range(3) if k != axis]
            s, r = np.meshgrid(np.linspace(-1, 1, n + 1), np.linspace(-1, 1, n + 1), indexing="ij")
            p = np.zeros((n + 1, n + 1, 3))
            p[..., axis] = sign * half[axis]
            p[..., a1] = s * half[a1]
            p[..., a2] = r * half[a2]
            tu, tv = tiles[t]
            t += 1
            uv = np.stack([(tu + 0.05 + 0.45 * (s + 1)) / 3, (tv + 0.05 + 0.45 * (r + 1)) / 2], -1)
            f = _grid(n, n)
            # outward winding: normal of (a1 x a2) points along +axis for cyclic order
            cyclic = (a1, a2) in ((1, 2), (2, 0), (0, 1))
            if (sign > 0) != cyclic:
                f = f[:, [0, 2, 1]]
            bld.add(p.reshape(-1, 3), uv.reshape(-1, 2), f)
    v, uv, f = bld.arrays()
    v[:, 2] += sz  # stand on z = 0
    return v, uv, f, {"object_faces": len(f)}


def add_defects(v: np.ndarray, uv: np.ndarray, f: np.ndarray, d: Defects, rng: np.random.Generator,
                object_faces: int, hole_region: tuple[float, float] = (0.2, 0.8)
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Apply the scan defects to a UV-split mesh (object faces come first in ``f``)."""
    v, uv, f = v.copy(), uv.copy(), f.copy()
    obj = np.arange(object_faces)
    centroids = v[f].mean(1)
    zlo, zhi = v[:, 2].min(), v[:, 2].max()
    span = np.ptp(v[f[obj]].reshape(-1, 3), axis=0)
    scale = float(np.linalg.norm(span))
    remove = np.zeros(len(f), dtype=bool)
    # small holes: a few faces around random side points
    zc = (centroids[:, 2] - zlo) / max(zhi - zlo, 1e-9)
    side = obj[(zc[obj] > hole_region[0]) & (zc[obj] < hole_region[1])]
    for _ in range(d.small_holes):
        c = centroids[rng.choice(side)]
        near = np.argsort(np.linalg.norm(centroids[obj] - c, axis=1))[:6]
        remove[obj[near]] = True
    extra_v: list[np.ndarray] = []
    extra_uv: list[np.ndarray] = []
    extra_f: list[list[int]] = []
    n0 = len(v)

    def new_vertex(p: np.ndarray) -> int:
        extra_v.append(p)
        extra_uv.append(np.array([0.5, 0.5]))
        return n0 + len(extra_v) - 1

    kept_side = side[~remove[side]]
    # fins (third face on an edge) and needles (zero-area face on an edge)
    for k in range(d.fins + d.needles):
        a, b, _ = f[rng.choice(kept_side)]
        mid = (v[a] + v[b]) / 2
        if k < d.fins:
            out = mid - np.array([0, 0, v[:, 2].mean()]) * [0, 0, 1]
            normal = np.array([mid[0], mid[1], 0.0])
            normal /= np.linalg.norm(normal) + 1e-12
            extra_f.append([a, b, new_vertex(mid + 0.04 * scale * normal + 0 * out)])
        else:
            extra_f.append([a, b, new_vertex(mid)])
    # bow-ties: two new triangles touching the surface at one vertex only
    for _ in range(d.bowties):
        w = f[rng.choice(kept_side)][0]
        nrm = np.array([v[w][0], v[w][1], 0.0])
        nrm /= np.linalg.norm(nrm) + 1e-12
        up = np.array([0, 0, 1.0])
        p1 = new_vertex(v[w] + 0.03 * scale * nrm + 0.01 * scale * up)
        p2 = new_vertex(v[w] + 0.03 * scale * nrm - 0.01 * scale * up)
        extra_f.append([w, p1, p2])
    # one triangle crossing the wall near an existing vertex
    if d.crossing_face:
        w = f[rng.choice(kept_side)][0]
        nrm = np.array([v[w][0], v[w][1], 0.0])
        nrm /= np.linalg.norm(nrm) + 1e-12
        tang = np.cross([0, 0, 1.0], nrm)
        p1 = new_vertex(v[w] + 0.03 * scale * nrm + 0.03 * scale * tang)
        p2 = new_vertex(v[w] - 0.03 * scale * nrm + 0.03 * scale * tang)
        extra_f.append([w, p1, p2])
    faces = f[~remove]
    if d.duplicate_faces:
        faces = np.vstack([faces, faces[rng.choice(len(faces), d.duplicate_faces, replace=False)]])
    # floating fragments: small closed tetrahedra away from the object
    for _ in range(d.fragments):
        centre = v[f[obj]].reshape(-1, 3).mean(0) + rng.normal(size=3) * 0.1 * scale
        centre += np.sign(rng.normal(size=3)) * 0.6 * scale * np.array([1, 1, 0])
        s = 0.02 * scale
        ids = [new_vertex(centre + s * np.array(o)) for o in ((1, 1, 1), (1, -1, -1), (-1, 1, -1), (-1, -1, 1))]
        a, b, c, e = ids
        extra_f += [[a, b, c], [a, c, e], [a, e, b], [b, e, c]]
    if extra_v:
        v = np.vstack([v, np.array(extra_v)])
        uv = np.vstack([uv, np.array(extra_uv)])
    if extra_f:
        faces = np.vstack([faces, np.array(extra_f)])
    return v, uv, faces


def write_obj_scan(path: Path, v: np.ndarray, uv: np.ndarray, f: np.ndarray, texture: np.ndarray,
                   absolute_paths: bool = True) -> None:
    """OBJ + MTL + texture, positions and UVs split like a scanner export."""
    path = Path(path)
    tex_name = f"{path.stem}_texture.png"
    Image.fromarray(texture).save(path.parent / tex_name)
    ref = f"/Users/scanner/Polycam/exports/2024-05-01/{tex_name}" if absolute_paths else tex_name
    (path.with_suffix(".mtl")).write_text(
        "# Polycam-like export\nnewmtl material_0\nKa 1 1 1\nKd 1 1 1\nKs 0 0 0\nillum 1\n"
        f"map_Kd {ref}\n"
        + ("norm C:\\Users\\scanner\\normal.png\nmap_Pr /Users/scanner/roughness.png\n" if absolute_paths else ""))
    with open(path, "w") as fh:
        fh.write(f"mtllib {path.stem}.mtl\no scan\n")
        np.savetxt(fh, v, fmt="v %.6f %.6f %.6f")
        np.savetxt(fh, uv, fmt="vt %.6f %.6f")
        fh.write("usemtl material_0\n")
        ff = f + 1
        np.savetxt(fh, np.stack([ff[:, 0], ff[:, 0], ff[:, 1], ff[:, 1], ff[:, 2], ff[:, 2]], 1),
                   fmt="f %d/%d %d/%d %d/%d")


def write_glb_scan(path: Path, v: np.ndarray, uv: np.ndarray, f: np.ndarray, texture: np.ndarray) -> None:
    """A Y-up GLB with one textured primitive, like Polycam's."""
    import trimesh

    y_up = np.stack([v[:, 0], v[:, 2], -v[:, 1]], 1)
    material = trimesh.visual.material.PBRMaterial(baseColorTexture=Image.fromarray(texture))
    visual = trimesh.visual.TextureVisuals(uv=uv, material=material)
    mesh = trimesh.Trimesh(y_up, f, visual=visual, process=False)
    mesh.export(str(path))


def make_can_scan(folder: Path, rng: np.random.Generator, name: str = "can", units: str = "mm",
                  defects: Defects | None = None, n_theta: int = 128, n_z: int = 48,
                  texture_size: int = 512) -> Scan:
    d = defects or Defects()
    v, uv, f, info = can_mesh(n_theta=n_theta, n_z=n_z, support=d.support, bottom=not d.bottom_hole)
    true_min, true_max = np.array([-0.04, -0.04, 0.0]), np.array([0.04, 0.04, 0.12])
    v, uv, f = add_defects(v, uv, f, d, rng, info["object_faces"])
    v = v * {"m": 1.0, "cm": 100.0, "mm": 1000.0}[units]
    path = Path(folder) / f"{name}.obj"
    write_obj_scan(path, v, uv, f, texture_image(texture_size))
    return Scan(path, true_min, true_max, len(f), d)


def make_box_scan(folder: Path, rng: np.random.Generator, name: str = "box",
                  defects: Defects | None = None, n: int = 24, fmt: str = "glb") -> Scan:
    d = defects or Defects(support=False, bottom_hole=False)
    v, uv, f, info = box_mesh(n=n)
    v, uv, f = add_defects(v, uv, f, d, rng, info["object_faces"])
    path = Path(folder) / f"{name}.{fmt}"
    if fmt == "glb":
        write_glb_scan(path, v, uv, f, texture_image(512))
    else:
        write_obj_scan(path, v, uv, f, texture_image(512))
    return Scan(path, np.array([-0.05, -0.035, 0.0]), np.array([0.05, 0.035, 0.05]), len(f), d)


def shoe_outline(theta: np.ndarray, length: float = 0.26) -> np.ndarray:
    """Radius of a shoe-like footprint: elongated along x, pinched at the waist (not
    convex: the curvature changes sign near theta = +-90 degrees)."""
    a = length / 2 / (1.4 * 1.12)
    return a * (1 + 0.4 * np.cos(2 * theta)) * (1 + 0.12 * np.cos(theta))


def shoe_mesh(n_theta: int = 256, n_wall: int = 48, n_top: int = 48, table_rings: int = 8,
              support: bool = True, length: float = 0.26) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict]:
    """A UV-split shoe-like solid open underneath, optionally fused with a table.

    The footprint is non-convex (:func:`shoe_outline`), the walls bulge outwards and
    the top is a dome rising towards the heel; rows of the wall grid start at the
    footprint on z = 0, where the table's first ring shares their positions (the
    object "stands" on the table, as in a phone scan of an object on a table)."""
    bld = _Builder()
    th = np.linspace(0, 2 * np.pi, n_theta + 1)  # seam column duplicated
    r0 = shoe_outline(th, length)
    height = 0.07 + 0.05 * (1 - np.cos(th)) / 2  # heel (theta = pi) higher than the toe

    # walls: s in [0, 1] from the footprint to the rim of the top
    s = np.linspace(0, 1, n_wall + 1)
    T, S = np.meshgrid(th, s, indexing="ij")
    R = np.repeat(r0[:, None], n_wall + 1, 1) * (1 + 0.06 * np.sin(np.pi * S))
    Z = np.repeat(height[:, None], n_wall + 1, 1) * S
    wall = np.stack([R * np.cos(T), R * np.sin(T), Z], -1).reshape(-1, 3)
    wall_uv = np.stack([T / (2 * np.pi), 0.25 + 0.4 * S], -1).reshape(-1, 2)
    bld.add(wall, wall_uv, _grid(n_theta, n_wall))

    # top: rings shrinking from the wall rim to a small ring, then a fan to the centre
    t = np.linspace(0, 1, n_top + 1)
    T2, U = np.meshgrid(th[:-1], t, indexing="ij")
    rho = np.cos(U * np.pi / 2 * 0.97)
    R2 = np.repeat(r0[:-1, None], n_top + 1, 1) * rho
    # heights blend from the rim (heel higher than toe) to one height at the centre
    Z2 = (np.repeat(height[:-1, None], n_top + 1, 1) * (1 - U) + height.mean() * U
          + 0.025 * np.sin(U * np.pi / 2))
    top = np.stack([R2 * np.cos(T2), R2 * np.sin(T2), Z2], -1)  # (n_theta, n_top+1, 3)
    centre = np.array([0.0, 0.0, top[:, -1, 2].mean() + 0.002])
    pts = np.vstack([centre, top.transpose(1, 0, 2).reshape(-1, 3)])  # rings, each n_theta long
    top_uv = np.stack([0.5 + 0.45 * pts[:, 0] / (length / 2), 0.82 + 0.17 * pts[:, 1] / (length / 3.2)], -1)
    faces = [[0, 1 + n_top * n_theta + k, 1 + n_top * n_theta + (k + 1) % n_theta] for k in range(n_theta)]
    for ring in range(n_top):
        for k in range(n_theta):
            a = 1 + ring * n_theta + k
            b = 1 + ring * n_theta + (k + 1) % n_theta
            c, d = a + n_theta, b + n_theta
            faces += [[a, b, d], [a, d, c]]
    bld.add(pts, top_uv, np.array(faces))
    info = {"object_faces": sum(len(f) for f in bld.faces)}

    if support:
        q = np.linspace(0, 1.0, table_rings + 1)
        T3, Q = np.meshgrid(th, q, indexing="ij")
        R3 = np.repeat(r0[:, None], table_rings + 1, 1) * (1 + Q)
        tab = np.stack([R3 * np.cos(T3), R3 * np.sin(T3), np.zeros_like(R3)], -1).reshape(-1, 3)
        tab_uv = np.stack([0.02 + 0.96 * T3 / (2 * np.pi), 0.02 + 0.18 * Q], -1).reshape(-1, 2)
        bld.add(tab, tab_uv, _grid(n_theta, table_rings)[:, ::-1])
    v, uv, f = bld.arrays()
    return v, uv, f, info


def make_shoe_scan(folder: Path, rng: np.random.Generator, name: str = "shoe", fmt: str = "glb",
                   defects: Defects | None = None, n_theta: int = 512, n_wall: int = 56, n_top: int = 46,
                   noise: float = 1.5e-4, texture_size: int = 2048) -> Scan:
    """A Polycam-like scan of a shoe on a table: non-convex footprint fused with the
    table plane, open underneath, scan noise (``noise`` m, the same at every copy of a
    UV-split position), ~110k faces at the defaults, a texture; GLB (Y-up, metres) or
    OBJ (metres)."""
    d = defects or Defects(small_holes=3, fragments=3, duplicate_faces=30, fins=2, bowties=2, needles=5,
                           crossing_face=False)
    v, uv, f, info = shoe_mesh(n_theta=n_theta, n_wall=n_wall, n_top=n_top, support=d.support)
    if noise > 0:
        # the same offset at every copy of a position; at most a fifth of the smallest
        # triangle altitude around it (noise must not fold the mesh: a scan's own
        # self-intersections are a separate defect)
        _, inverse = np.unique(np.round(v, 9), axis=0, return_inverse=True)
        inverse = inverse.reshape(-1)
        tri = v[f]
        edge = np.linalg.norm(tri - np.roll(tri, 1, axis=1), axis=2).max(1)
        altitude = np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1) / edge
        local = np.full(inverse.max() + 1, np.inf)
        np.minimum.at(local, inverse[f.reshape(-1)], np.repeat(altitude, 3))
        jitter = rng.normal(size=(inverse.max() + 1, 3)) * np.minimum(noise, 0.2 * local)[:, None]
        v = v + jitter[inverse]
    obj = v[f[: info["object_faces"]]].reshape(-1, 3)
    lo, hi = obj.min(0), obj.max(0)
    v, uv, f = add_defects(v, uv, f, d, rng, info["object_faces"], hole_region=(0.3, 0.6))
    path = Path(folder) / f"{name}.{fmt}"
    if fmt == "glb":
        write_glb_scan(path, v, uv, f, texture_image(texture_size))
    else:
        write_obj_scan(path, v, uv, f, texture_image(texture_size), absolute_paths=False)
    return Scan(path, lo, hi, len(f), d)
