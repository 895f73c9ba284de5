"""Exact per-ray rendering on the CPU (numba) of views without colour: a sensor's depth camera.

A depth camera with a real lens (the Azure Kinect's ToF camera) has a ray per pixel that no
pinhole shares. The OpenGL path renders a pinhole covering the lens and the consumer resamples it
(nearest pixel, then a tangent-plane correction onto the ray); llvmpipe shades ~1.5x the pixels
the lens has. Here each pixel's own ray (``View.rays``) is intersected with the scene's triangles
directly, by homogeneous rasterisation (Olano and Greer 1997): for a ray ``r = (x, y, 1)`` from
the camera centre, the edge functions ``E_i(r) = (v_j x v_k) . r`` of a triangle (camera-frame
vertices ``v``) are linear in ``(x, y)``; the ray meets the triangle in front of the camera exactly
when all three have the sign of ``det(v0, v1, v2)``; the hit's Z is ``det / sum(E)`` and its
perspective-correct barycentrics are ``E_i / sum(E)``. No clipping is needed (triangles crossing
the camera plane included); the near and far planes are the z-test's bounds, as in OpenGL.

Candidate pixels of a triangle come from a table of the rays binned on a grid of the normalised
image plane (per cell the range of pixel rows and columns whose rays fall in it): conservative
for any lens, however distorted. A second pass shades each pixel's nearest triangle once: its
instance id, its interpolated vertex normal (unit, turned to face the camera, as the OpenGL
programs do) and its 850 nm reflectivity: the material's ``reflectivity_ir``, else the view's
curve (:class:`synth.scene.IRCurve`) of the texture's visible albedo - hue, value scale, sRGB
squared, channel mean, the OpenGL programs' statements - at the texel of the mip level of the
pixel's footprint (the level as OpenGL picks it, from the analytic texel footprint of the pixel's
ray step on the surface instead of 2x2 finite differences; the nearest texel of that level, as
NEAREST_MIPMAP_NEAREST, where the OpenGL programs filter bilinearly: the 850 nm signal of a texel
of 0.7-1.4 pixels needs no filtering, and it saves a sixth of the pass). Without a hue shift the
albedo comes from a linear-light pyramid (mean of the squared sRGB channels, box-filtered level to
level), so a level's texel is the mean linear albedo of its footprint.

Written by hand: Open3D's RaycastingScene (Embree) could cast the rays, but it returns hit ids
only - the shading (texture pyramids, mip levels, the IR curve, facing normals) would still be
ours - and the ray tests here are the small part (~3 ms of ~9 ms on one core for a 640x576
Azure Kinect NFOV frame of the DTTD scenes: ray tests ~3, shading ~5, set-up ~1.5: a scene's items
are gathered once and each frame only moves them into the camera, in one compiled pass), where
llvmpipe's pinhole render of the same view (780x703 pixels) plus the resampling took ~32-37 (same
process, alternating; BENCHMARKS.md "Sensor speed, parts 5 and 8").
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

from synth.assets.mesh import vertex_colours_to_texture
from synth.render.base import hue_matrix
from synth.camera import row_blocks

CELL_PX = 2.0          # ray-table cell size, in pixels at the lens centre


class RayGrid:
    """Per-pixel rays of one view and their binning table (built once per ray image)."""

    def __init__(self, rays: np.ndarray):
        """``rays``: (H, W, 2) normalised undistorted coordinates (x, y) of each pixel's ray;
        NaN where the view needs no ray (outside a sensor's mask)."""
        x = np.ascontiguousarray(rays[..., 0], np.float64)
        y = np.ascontiguousarray(rays[..., 1], np.float64)
        self.x, self.y = x, y
        self.H, self.W = H, W = x.shape
        ok = np.isfinite(x) & np.isfinite(y)
        if not ok.any():
            raise ValueError("a ray view needs at least one finite ray")
        # The set-up works in row blocks (a fresh worker pays for every MB of new memory): the
        # extent, the finite row steps for their median, and the per-pixel step (np.gradient of
        # each block with a row of halo: the same differences as over the whole image).
        blocks = row_blocks(H, W)
        x0 = y0 = np.inf
        x1 = y1 = -np.inf
        steps = []
        for b in blocks:
            xb, yb, okb = x[b], y[b], ok[b]
            if okb.any():
                xs, ys = xb[okb], yb[okb]
                x0, x1, y0, y1 = min(x0, xs.min()), max(x1, xs.max()), min(y0, ys.min()), max(y1, ys.max())
            dx = np.abs(np.diff(np.where(okb, xb, np.nan), axis=1))
            steps.append(dx[np.isfinite(dx)])
        steps = np.concatenate(steps)
        # cell size: CELL_PX pixels of the finest ray spacing along the rows
        step = float(np.median(steps, overwrite_input=True)) if steps.size else (x1 - x0 + 1e-9)
        del steps
        cell = CELL_PX * step
        nx = max(1, int(np.ceil((x1 - x0) / cell)) + 1)
        ny = max(1, int(np.ceil((y1 - y0) / cell)) + 1)
        self.ext = np.array([x0, y0, cell, nx, ny], np.float64)
        self.table = _bin_rays(x, y, ok, x0, y0, cell, nx, ny)
        # the ray step per pixel (normalised units, for the texture footprint)
        self.step = np.empty((H, W), np.float64)
        for b in blocks:
            a, e = max(b.start - 1, 0), min(b.stop + 1, H)
            okb = ok[b]
            gx = np.gradient(np.where(okb, x[b], 0.0), axis=1)
            gy = np.gradient(np.where(ok[a:e], y[a:e], 0.0), axis=0)[b.start - a:b.stop - a]
            self.step[b] = np.where(okb, np.maximum(np.abs(gx), np.abs(gy)), 0.0)


@njit(cache=True, nogil=True)
def _bin_rays(x, y, ok, x0, y0, cell, nx, ny):
    """(ny, nx, 4) int32: per cell the min/max pixel row and column of the rays in it (-1: none)."""
    t = np.full((ny, nx, 4), -1, np.int32)
    H, W = x.shape
    for i in range(H):
        for j in range(W):
            if not ok[i, j]:
                continue
            cx = int((x[i, j] - x0) / cell)
            cy = int((y[i, j] - y0) / cell)
            if t[cy, cx, 0] < 0:
                t[cy, cx, 0] = i
                t[cy, cx, 1] = i
                t[cy, cx, 2] = j
                t[cy, cx, 3] = j
            else:
                t[cy, cx, 0] = min(t[cy, cx, 0], i)
                t[cy, cx, 1] = max(t[cy, cx, 1], i)
                t[cy, cx, 2] = min(t[cy, cx, 2], j)
                t[cy, cx, 3] = max(t[cy, cx, 3], j)
    return t


@njit(cache=True, nogil=True)
def _box(P, t, znear, ext, table, H, W):
    """Pixel rows r0..r1 and columns c0..c1 that can see triangle ``t`` (r0 > r1: none): the part
    of it beyond the near plane, projected, its normalised bounding box looked up in the table."""
    bx0 = np.inf
    bx1 = -np.inf
    by0 = np.inf
    by1 = -np.inf
    n = 0
    for k in range(3):
        a = P[t, k]
        b = P[t, (k + 1) % 3]
        ina = a[2] >= znear
        inb = b[2] >= znear
        if ina:
            px = a[0] / a[2]
            py = a[1] / a[2]
            bx0 = min(bx0, px)
            bx1 = max(bx1, px)
            by0 = min(by0, py)
            by1 = max(by1, py)
            n += 1
        if ina != inb:
            s = (znear - a[2]) / (b[2] - a[2])
            px = (a[0] + s * (b[0] - a[0])) / znear
            py = (a[1] + s * (b[1] - a[1])) / znear
            bx0 = min(bx0, px)
            bx1 = max(bx1, px)
            by0 = min(by0, py)
            by1 = max(by1, py)
            n += 1
    if n == 0:
        return 1, 0, 1, 0
    x0, y0, cell = ext[0], ext[1], ext[2]
    nx, ny = int(ext[3]), int(ext[4])
    ci0 = max(0, int(np.floor((bx0 - x0) / cell)))
    ci1 = min(nx - 1, int(np.floor((bx1 - x0) / cell)))
    cj0 = max(0, int(np.floor((by0 - y0) / cell)))
    cj1 = min(ny - 1, int(np.floor((by1 - y0) / cell)))
    r0 = H
    r1 = -1
    c0 = W
    c1 = -1
    for cy in range(cj0, cj1 + 1):
        for cx in range(ci0, ci1 + 1):
            if table[cy, cx, 0] >= 0:
                r0 = min(r0, table[cy, cx, 0])
                r1 = max(r1, table[cy, cx, 1])
                c0 = min(c0, table[cy, cx, 2])
                c1 = max(c1, table[cy, cx, 3])
    return r0, r1, c0, c1


TILE_ROWS = 16   # rows of the surfaces' tiled pass: x, y, 1/Z and triangle rows of a tile stay in L2


@njit(cache=True, nogil=True)
def raycast(P, E, quad, x, y, ext, table, znear, zfar, wbuf, tri, wnew):
    """Nearest triangle per pixel ray. ``P``: (T, 3, 3) camera-frame vertices; ``E``: (T, 11)
    edge-function coefficients (a_i, b_i, c_i for i = 0..2, then det, then twice the area);
    ``quad[t]``: triangles t = (v0, v1, v2) and t + 1 = (v0, v2, v3) are one planar convex quad (a
    surface), tested together: its four outer edges, then the diagonal picks the triangle.
    Writes 1/Z (``wbuf``, 0: nothing; 1/Z = sum(E) / det is linear in the ray, so the loop has no
    division) and the triangle index (``tri``, -1: nothing). ``wnew``: (W,) scratch.

    The models' triangles are drawn one after another; the surfaces (the trailing quads: walls,
    floor, table, each covering much of the view) in row tiles of ``TILE_ROWS``, every quad per
    tile, so that the rows they share are read from memory once instead of once per quad. Each
    pixel still meets the triangles in index order: the same result as one after another."""
    H, W = x.shape
    wnear, wfar = 1.0 / znear, 1.0 / zfar
    T = P.shape[0]
    q0 = T                                  # the trailing quads start here
    while q0 >= 2 and quad[q0 - 2]:
        q0 -= 2
    t = 0
    c = np.empty(18)                        # one triangle's coefficients (_unit)
    while t < q0:
        u, r0, r1, k0, k1 = _unit(P, E, quad, t, T, znear, ext, table, H, W, c)
        if u >= 0:
            _rows(c, t, u, r0, r1, k0, k1, x, y, wbuf, tri, wnew, wnear, wfar)
        t = max(u, t) + 1
    # the quads: their set-up once, then tile by tile
    n = 0
    units = np.empty((T - q0, 6), np.int64)
    coef = np.empty((T - q0, 18))
    t = q0
    while t < T:
        u, r0, r1, k0, k1 = _unit(P, E, quad, t, T, znear, ext, table, H, W, coef[n])
        if u >= 0 and r0 <= r1 and k0 <= k1:
            units[n, 0], units[n, 1], units[n, 2], units[n, 3], units[n, 4], units[n, 5] = t, u, r0, r1, k0, k1
            n += 1
        t = max(u, t) + 1
    for a in range(0, H, TILE_ROWS):
        b = min(H, a + TILE_ROWS) - 1
        for m in range(n):
            r0 = max(units[m, 2], a)
            r1 = min(units[m, 3], b)
            if r0 <= r1:
                _rows(coef[m], units[m, 0], units[m, 1], r0, r1, units[m, 4], units[m, 5], x, y, wbuf, tri, wnew,
                      wnear, wfar)


@njit(cache=True, nogil=True, inline="always")
def _unit(P, E, quad, t, T, znear, ext, table, H, W, c):
    """Triangle ``t`` (or the quad t, t + 1) for :func:`_rows`: the index of its last triangle
    (-1: degenerate, skip t) and its box r0..r1 x k0..k1; its 18 coefficients into ``c``."""
    det = E[t, 9]
    if det == 0.0:
        return -1, 1, 0, 1, 0
    pair = quad[t] and t + 1 < T and E[t + 1, 9] != 0.0 and (E[t + 1, 9] > 0) == (det > 0)
    s = 1.0 / det                                  # edge values / det: >= 0 inside, in front
    a0, b0, c0 = s * E[t, 0], s * E[t, 1], s * E[t, 2]
    a1, b1, c1 = s * E[t, 3], s * E[t, 4], s * E[t, 5]
    a2, b2, c2 = s * E[t, 6], s * E[t, 7], s * E[t, 8]
    r0, r1, k0, k1 = _box(P, t, znear, ext, table, H, W)
    u = t
    if pair:
        # the quad: outer edges v1v2 (e0 of t), v0v1 (e2 of t), v2v3 (e0 of t+1), v3v0 (e1 of t+1);
        # the diagonal v2v0 (e1 of t) >= 0: triangle t, else t + 1
        u = t + 1
        d0, f0, g0 = s * E[u, 0], s * E[u, 1], s * E[u, 2]
        d1, f1, g1 = s * E[u, 3], s * E[u, 4], s * E[u, 5]
        q0, q1, p0, p1 = _box(P, u, znear, ext, table, H, W)
        r0, r1, k0, k1 = min(r0, q0), max(r1, q1), min(k0, p0), max(k1, p1)
        da, db, dc = a1, b1, c1
    else:                                          # a triangle: its third edge twice, no diagonal
        d0, f0, g0 = a1, b1, c1
        d1, f1, g1 = a1, b1, c1
        da, db, dc = 0.0, 0.0, 1.0
    c[0], c[1], c[2], c[3], c[4], c[5] = a0, b0, c0, a2, b2, c2
    c[6], c[7], c[8], c[9], c[10], c[11] = d0, f0, g0, d1, f1, g1
    c[12], c[13], c[14] = a0 + a1 + a2, b0 + b1 + b2, c0 + c1 + c2      # A, B, C: 1/Z's
    c[15], c[16], c[17] = da, db, dc
    return u, r0, r1, k0, k1


@njit(cache=True, nogil=True, inline="always")
def _rows(c, t, u, r0, r1, k0, k1, x, y, wbuf, tri, wnew, wnear, wfar):
    """Triangle (or quad) ``t``..``u`` with coefficients ``c`` (:func:`_unit`) over rows r0..r1,
    columns k0..k1."""
    a0, b0, c0, a2, b2, c2, d0, f0, g0 = c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7], c[8]
    d1, f1, g1, A, B, C, da, db, dc = c[9], c[10], c[11], c[12], c[13], c[14], c[15], c[16], c[17]
    ti = np.int32(t)
    ui = np.int32(u)
    n = k1 - k0 + 1
    for i in range(r0, r1 + 1):
        xr = x[i, k0:k1 + 1]
        yr = y[i, k0:k1 + 1]
        wr = wbuf[i, k0:k1 + 1]
        tr = tri[i, k0:k1 + 1]
        # straight-line loops that store one array each, so that LLVM vectorises them
        for j in range(n):                          # the new 1/Z, the old one where the ray misses
            xx = xr[j]
            yy = yr[j]
            e0 = a0 * xx + b0 * yy + c0
            e2 = a2 * xx + b2 * yy + c2
            h0 = d0 * xx + f0 * yy + g0
            h1 = d1 * xx + f1 * yy + g1
            w = A * xx + B * yy + C                 # 1/Z of the hit; NaN rays fail every test
            ok = (min(min(e0, e2), min(h0, h1)) >= 0.0) & (w <= wnear) & (w >= wfar) & (w > wr[j])
            wnew[j] = w if ok else wr[j]
        for j in range(n):                          # the triangle of the pair where it is nearer
            tid = ti if da * xr[j] + db * yr[j] + dc >= 0.0 else ui
            tr[j] = tid if wnew[j] != wr[j] else tr[j]
        for j in range(n):
            wr[j] = wnew[j]


@njit(cache=True, nogil=True, inline="always")
def _albedo(cr, cg, cb, hue, k, vs):
    """The OpenGL programs' mean linear albedo: clamp(hue x rgb x value_scale)^2, channel mean."""
    r = (hue[k, 0, 0] * cr + hue[k, 0, 1] * cg + hue[k, 0, 2] * cb) * vs
    g = (hue[k, 1, 0] * cr + hue[k, 1, 1] * cg + hue[k, 1, 2] * cb) * vs
    b = (hue[k, 2, 0] * cr + hue[k, 2, 1] * cg + hue[k, 2, 2] * cb) * vs
    r = min(max(r, 0.0), 1.0)
    g = min(max(g, 0.0), 1.0)
    b = min(max(b, 0.0), 1.0)
    return (r * r + g * g + b * b) * 0.3333


@njit(cache=True, nogil=True, inline="always")
def _ir_curve(acc, floor_, span, gamma):
    """The view's visible-albedo -> 850 nm curve: floor + (ceiling - floor) acc^gamma (a square root
    for the default gamma 0.5; the plain-albedo loops of :func:`shade` spell it out per gamma)."""
    return floor_ + span * (np.sqrt(acc) if gamma == 0.5 else acc ** gamma)


@njit(cache=True, nogil=True, error_model="numpy")
def _texel_index(U, V, Q, off, w, h, iw, ih, rep):
    """Flat texel index ``Q`` of texture coordinates ``U``, ``V`` at one mip level (offset ``off``,
    size ``w`` x ``h``, inverse sizes ``iw``, ``ih``; ``rep``: wrapped into [0, w) x [0, h) first)."""
    w1 = w - 1
    h1 = h - 1
    for m in range(U.shape[0]):
        su = U[m] * w
        sv = V[m] * h
        if rep:                                     # wrap into [0, w) (no integer modulo)
            su -= np.floor(su * iw) * w
            sv -= np.floor(sv * ih) * h
        Q[m] = off + min(max(int(sv), 0), h1) * w + min(max(int(su), 0), w1)


@njit(cache=True, nogil=True, inline="always")
def _mip_level(bits, top):
    """The mip level of a footprint whose squared size rho2 (float64) has the bits ``bits``: the
    number of thresholds 2 x 4^(k-1), k = 1 .. MAX_LEVELS - 1, that rho2 exceeds, at most ``top``.
    The thresholds are powers of two, so the count follows from rho2's exponent E (rho2 in
    [2^E, 2^(E+1))): rho2 > 2^(2k-1) for every k <= E // 2, and for k = (E + 1) / 2 (E odd) where the
    mantissa is not zero - the same count as the comparisons, in a few integer operations that
    vectorise."""
    E = ((bits >> 52) & 0x7FF) - 1023
    mant = (bits & 0xFFFFFFFFFFFFF) != 0
    lev = (E >> 1) + np.int64((E & 1) == 1 and mant)
    lev = 0 if (E == 1024 and mant) or bits < 0 else lev    # NaN, negative: no comparison holds
    return max(min(lev, min(top, MAX_LEVELS - 1)), 0)


@njit(cache=True, nogil=True, error_model="numpy")
def shade(tri, x, y, step, E, NRM, FLAT, LIN, GRAD, NG, item, it_tex, it_repeat, it_col, it_vs, it_hue, it_plain,
           it_ir, it_id, albbuf, rgbbuf, levels, ilevels, nlev, curve, Z, N, IR, IDS, wbuf):
    """Per pixel with a triangle: Z, id, facing unit normal and 850 nm reflectivity (see module);
    0 where none. Each row is taken in runs of pixels on one triangle (runs along a row share
    one): with sum(E) = A x + B y + C, Z = det / sum(E), and every interpolated quantity (normal,
    texture coordinates) is (its linear numerator in the ray) / sum(E): ``LIN`` (T, 5, 3) holds the
    numerators' (x, y, 1) coefficients of n_x, n_y, n_z, u, v. A run is shaded in straight-line
    loops (each storing one array, so LLVM vectorises them): 1/sum(E), Z, normals, the mip level
    of each pixel's footprint, the texture coordinates, the texel index (per segment of one
    level, with that level's constants), then the texel reads. Each row of ``tri`` and of the ray
    pass's 1/Z buffer ``wbuf`` is reset (-1, 0) once shaded, for the next view."""
    H, W = tri.shape
    floor_, ceil_, gamma = curve[0], curve[1], curve[2]
    span = ceil_ - floor_
    INV = np.empty(W)
    LEV = np.empty(W, np.int64)
    RHO = np.empty(W)                       # the footprints' squared sizes, and their bits
    RB = RHO.view(np.int64)
    Q = np.empty(W, np.int64)
    U = np.empty(W)
    V = np.empty(W)
    for i in range(H):
        trow = tri[i]
        j = 0
        while j < W:
            t = trow[j]
            j1 = j + 1
            if t < 0:                               # a run without a triangle: zeros
                while j1 < W and trow[j1] < 0:
                    j1 += 1
                Z[i, j:j1] = 0
                N[i, j:j1] = 0
                IR[i, j:j1] = 0
                IDS[i, j:j1] = 0
                j = j1
                continue
            while j1 < W and trow[j1] == t:
                j1 += 1
            n = j1 - j
            e = E[t]
            A, B, C = e[0] + e[3] + e[6], e[1] + e[4] + e[7], e[2] + e[5] + e[8]
            det, two_a = e[9], e[10]
            k = item[t]
            xr = x[i, j:j1]
            yr = y[i, j:j1]
            for m in range(n):
                INV[m] = 1.0 / (A * xr[m] + B * yr[m] + C)
            zr = Z[i, j:j1]
            for m in range(n):
                zr[m] = np.float32(det * INV[m])
            nr = N[i, j:j1]
            if FLAT[t]:
                nxc, nyc, nzc = NRM[t, 0, 0], NRM[t, 0, 1], NRM[t, 0, 2]
                for m in range(n):
                    s = -1.0 if nxc * xr[m] + nyc * yr[m] + nzc > 0.0 else 1.0
                    nr[m, 0] = np.float32(s * nxc)
                    nr[m, 1] = np.float32(s * nyc)
                    nr[m, 2] = np.float32(s * nzc)
            else:
                nxa, nxb, nxc = LIN[t, 0, 0], LIN[t, 0, 1], LIN[t, 0, 2]
                nya, nyb, nyc = LIN[t, 1, 0], LIN[t, 1, 1], LIN[t, 1, 2]
                nza, nzb, nzc = LIN[t, 2, 0], LIN[t, 2, 1], LIN[t, 2, 2]
                for m in range(n):
                    xx = xr[m]
                    yy = yr[m]
                    nx = nxa * xx + nxb * yy + nxc
                    ny = nya * xx + nyb * yy + nyc
                    nz = nza * xx + nzb * yy + nzc
                    nn = nx * nx + ny * ny + nz * nz
                    rn = 1.0 / np.sqrt(nn) if nn > 0 else 1.0
                    nx, ny, nz = nx * rn, ny * rn, nz * rn
                    s = -1.0 if nx * xx + ny * yy + nz > 0.0 else 1.0
                    nr[m, 0] = np.float32(s * nx)
                    nr[m, 1] = np.float32(s * ny)
                    nr[m, 2] = np.float32(s * nz)
            IDS[i, j:j1] = it_id[k]
            refl0 = it_ir[k]
            tx = it_tex[k]
            ir = IR[i, j:j1]
            if refl0 >= 0.0:
                ir[:] = np.float32(refl0)
            elif tx < 0:
                ir[:] = np.float32(_ir_curve(_albedo(it_col[k, 0], it_col[k, 1], it_col[k, 2], it_hue, k, it_vs[k]),
                                             floor_, span, gamma))
            else:
                vs = it_vs[k]
                plain = it_plain[k]
                ua, ub, uc = LIN[t, 3, 0], LIN[t, 3, 1], LIN[t, 3, 2]
                va, vb, vc = LIN[t, 4, 0], LIN[t, 4, 1], LIN[t, 4, 2]
                g00, g01, g02 = GRAD[t, 0, 0], GRAD[t, 0, 1], GRAD[t, 0, 2]
                g10, g11, g12 = GRAD[t, 1, 0], GRAD[t, 1, 1], GRAD[t, 1, 2]
                gnx, gny = NG[t, 0], NG[t, 1]
                rep = it_repeat[k]
                top = nlev[tx] - 1
                sr = step[i, j:j1]
                for m in range(n):          # the footprint's mip level (OpenGL's rule, see the module)
                    xx = xr[m]
                    yy = yr[m]
                    inv = INV[m]
                    z = det * inv
                    q = two_a * inv
                    ps = z * sr[m]
                    gr0 = g00 * xx + g01 * yy + g02
                    gr1 = g10 * xx + g11 * yy + g12
                    fx_ = gnx * q
                    fy_ = gny * q
                    du = g00 - gr0 * fx_
                    dv = g10 - gr1 * fx_
                    rho2 = du * du + dv * dv
                    du = g01 - gr0 * fy_
                    dv = g11 - gr1 * fy_
                    RHO[m] = max(rho2, du * du + dv * dv) * (ps * ps)
                for m in range(n):          # the level from rho2's exponent bits (see _mip_level)
                    LEV[m] = _mip_level(RB[m], top)
                for m in range(n):
                    U[m] = (ua * xr[m] + ub * yr[m] + uc) * INV[m]
                for m in range(n):
                    V[m] = (va * xr[m] + vb * yr[m] + vc) * INV[m]
                m0 = 0
                while m0 < n:               # segments of one level: its constants, a straight loop
                    l0 = LEV[m0]
                    m1 = m0 + 1
                    while m1 < n and LEV[m1] == l0:
                        m1 += 1
                    _texel_index(U[m0:m1], V[m0:m1], Q[m0:m1], levels[tx, l0, 0], levels[tx, l0, 1],
                                 levels[tx, l0, 2], ilevels[tx, l0, 0], ilevels[tx, l0, 1], rep)
                    m0 = m1
                if plain:
                    sc = (1.0 / 65535.0)
                    if gamma == 0.5:
                        for m in range(n):
                            acc = min(albbuf[Q[m]] * sc * vs * vs, 1.0)
                            ir[m] = np.float32(floor_ + span * np.sqrt(acc))
                    else:
                        for m in range(n):
                            acc = min(albbuf[Q[m]] * sc * vs * vs, 1.0)
                            ir[m] = np.float32(floor_ + span * acc ** gamma)
                else:
                    for m in range(n):
                        q00 = Q[m] * 3
                        acc = _albedo(rgbbuf[q00] * (1.0 / 255.0), rgbbuf[q00 + 1] * (1.0 / 255.0),
                                      rgbbuf[q00 + 2] * (1.0 / 255.0), it_hue, k, vs)
                        ir[m] = np.float32(_ir_curve(acc, floor_, span, gamma))
            j = j1
        wrow = wbuf[i]
        for j in range(W):
            trow[j] = -1
        for j in range(W):
            wrow[j] = 0.0


MAX_LEVELS = 16
_SQUARES = (np.arange(256, dtype=np.float32) / np.float32(255.0)) ** 2      # sRGB value -> linear (gamma 2)


class _Growing:
    """An append-only 1-D array (textures arrive one by one).

    Its capacity is reserved up front as address space (``np.zeros`` of that size is one lazily
    mapped region: a page costs memory only once written), so appending never copies what is
    there. Growing by doubling instead cost 130-220 ms at each step that copied 8-32 MB into fresh
    pages (BENCHMARKS.md part 10), paid at scene starts when a new model's texture arrived. Past
    the reservation it doubles as before."""

    RESERVE = 1 << 28                            # texels: 512 MiB of address space as uint16

    def __init__(self, dtype, reserve: int = RESERVE):
        self._a = np.zeros(reserve, dtype)
        self.size = 0

    def extend(self, v: np.ndarray) -> None:
        if self.size + v.size > self._a.size:
            a = np.zeros(max(2 * self._a.size, self.size + v.size), self._a.dtype)
            a[:self.size] = self._a[:self.size]
            self._a = a
        self._a[self.size:self.size + v.size] = v            # (cast to the buffer's dtype, as astype does)
        self.size += v.size

    def view(self) -> np.ndarray:
        return self._a[:max(self.size, 1)]


# a surface: the unit square of the OpenGL path's quad as triangles (0, 1, 2) and (0, 2, 3)
_QUAD_F = np.array([[0, 1, 2], [0, 2, 3]], np.int64)
_QUAD_P = np.array([[-.5, -.5, 0], [.5, -.5, 0], [.5, .5, 0], [-.5, .5, 0]], np.float64)[_QUAD_F]
_QUAD_NF = np.tile(np.array([0, 0, 1], np.float64), (2, 3, 1))
_QUAD_UVF = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], np.float64)[_QUAD_F]
_PAIR = np.array([True, False])


@dataclass
class _Geometry:
    V: np.ndarray            # (T, 3, 3) model-frame vertices per triangle
    N: np.ndarray            # (T, 3, 3) vertex normals per triangle
    UV: np.ndarray | None    # (T, 3, 2) texture coordinates (OpenGL convention: row 0 at t = 0)
    tex: int                 # texture index, -1: none
    colour: tuple


class RayCaster:
    """A backend's CPU per-ray renderer: its meshes and textures (mip pyramids) kept in memory,
    the binning tables of the ray images it has seen."""

    def __init__(self, load_mesh, load_texture):
        self._load_mesh, self._load_texture = load_mesh, load_texture
        self._meshes: dict = {}
        self._tex_index: dict = {}
        self._tex_rgb: list[np.ndarray] = []     # level 0 of each texture (sRGB)
        self._alb = _Growing(np.uint16)           # every albedo level, packed
        self._levels = np.zeros((256, MAX_LEVELS, 3), np.int64)
        self._nlev = np.ones(256, np.int64)
        self._rgb = None
        self._grids: dict[int, tuple[np.ndarray, RayGrid]] = {}
        self._buf = None          # the ray pass's own 1/Z and triangle images, reused frame to frame
        self._buf_clean = False   # shade left them reset (-1, 0): the next view need not fill them
        self._size_rows: dict[int, np.ndarray] = {}
        self._items = None        # (key, _Items) of the last scene

    def _sizes(self, tex: int, n: int) -> np.ndarray:
        """(n, 2) level-0 size (w, h) of texture ``tex`` (1, 1 without one), per triangle."""
        row = self._size_rows.get(tex)
        if row is None:
            lv = self._tex_rgb[tex] if tex >= 0 else None
            row = self._size_rows[tex] = np.array([(lv.shape[1], lv.shape[0]) if lv is not None else (1, 1)], float)
        return np.broadcast_to(row, (n, 2))

    # --- resources -----------------------------------------------------------------------
    def _texture(self, key, img: np.ndarray) -> int:
        """Index of a texture: its linear-light albedo pyramid (mean of the squared sRGB channels,
        box-filtered level to level like OpenGL's, uint16), appended to the packed buffer; its sRGB
        pyramid is built only once a hue shift needs it (:meth:`_rgb_buffer`)."""
        if key not in self._tex_index:
            import cv2
            rgb0 = np.ascontiguousarray(img[..., :3], np.uint8)
            # level 0 in row blocks: the squared channels as float32 are 12 bytes a texel, and a
            # 1024x1024 texture's 12 MB temporary in fresh pages cost ~150 ms (BENCHMARKS.md part 10)
            h, w = rgb0.shape[:2]
            alb = [np.empty((h, w), np.float32)]
            third, step = np.full((1, 3), 1.0 / 3.0, np.float32), max(1, (1 << 15) // w)
            for r in range(0, h, step):
                alb[0][r:r + step] = cv2.transform(_SQUARES[rgb0[r:r + step]], third).reshape(-1, w)
            while max(alb[-1].shape[:2]) > 1 and len(alb) < MAX_LEVELS:
                h, w = alb[-1].shape[:2]
                alb.append(cv2.resize(alb[-1], (max(1, w // 2), max(1, h // 2)), interpolation=cv2.INTER_AREA))
            t = len(self._tex_rgb)
            if t == len(self._nlev):                       # more textures than the tables hold
                self._levels = np.concatenate([self._levels, np.zeros_like(self._levels)])
                self._nlev = np.concatenate([self._nlev, np.ones_like(self._nlev)])
            for k, a in enumerate(alb):                    # to uint16 in place (the levels are built)
                self._levels[t, k] = (self._alb.size, a.shape[1], a.shape[0])        # offset in texels
                np.clip(a, 0, 1, out=a)
                a *= 65535
                self._alb.extend(np.rint(a, out=a).reshape(-1))
            self._nlev[t] = len(alb)
            self._tex_rgb.append(rgb0)
            self._tex_index[key] = t
        return self._tex_index[key]

    def _rgb_buffer(self) -> np.ndarray:
        """The sRGB pyramids of every texture, packed like the albedo ones (built on first need)."""
        n = len(self._tex_rgb)
        if self._rgb is None or self._rgb[0] != n:
            import cv2
            buf = np.zeros(3 * self._alb.size, np.uint8)
            for t, img in enumerate(self._tex_rgb):
                lv = img
                for k in range(self._nlev[t]):
                    off, w, h = self._levels[t, k]
                    if k:
                        lv = cv2.resize(lv, (int(w), int(h)), interpolation=cv2.INTER_AREA)
                    buf[3 * off:3 * (off + w * h)] = lv.reshape(-1)
            self._rgb = (n, buf)
        return self._rgb[1]

    def _tables(self):
        """Per texture and level: (texel offset, width, height), their inverse sizes, level counts."""
        n = max(1, len(self._tex_rgb))
        table = self._levels[:n]
        itable = np.ones((n, MAX_LEVELS, 2))
        itable[..., 0] = 1.0 / np.maximum(table[..., 1], 1)
        itable[..., 1] = 1.0 / np.maximum(table[..., 2], 1)
        return table, itable, self._nlev[:n]

    def _mesh(self, path):
        """A model as per-triangle arrays (gathered once): vertices, normals and OpenGL-convention
        texture coordinates (T, 3, k), its texture index and colour."""
        if path not in self._meshes:
            m = self._load_mesh(path)
            if m.vertex_colours is not None and m.texture is None:
                # vertex colours: this renderer's shading reads textures, so it reads them baked
                # into one (each face its own 8x8 texel square; its nearest texel, at mip levels
                # 0 and 1: within a third of a face's colour range, where OpenGL filters)
                m = vertex_colours_to_texture(m, cell=8, margin=2)
            tex = self._texture(("mesh", path), m.texture) if m.texture is not None else -1
            F = np.asarray(m.faces, np.int64)
            uv = np.asarray(m.uv, np.float64)
            self._meshes[path] = _Geometry(np.asarray(m.vertices, np.float64)[F], np.asarray(m.normals, np.float64)[F],
                                           np.stack([uv[:, 0], 1.0 - uv[:, 1]], -1)[F], tex, tuple(m.colour))
        return self._meshes[path]

    def grid(self, rays: np.ndarray) -> RayGrid:
        hit = self._grids.get(id(rays))
        if hit is None or hit[0] is not rays:
            if len(self._grids) >= 8:
                self._grids.pop(next(iter(self._grids)))
            hit = self._grids[id(rays)] = (rays, RayGrid(rays))
        return hit[1]

    # --- one view ------------------------------------------------------------------------
    def _static(self, scene) -> "_Items | None":
        """The frame's items in model space and their per-item tables, kept while the scene's items
        (models, surfaces, their materials and tiling) stay the same - the frames of one scene
        differ only in the poses, which :meth:`render` applies per frame."""
        key = (tuple((o.mesh_path, o.instance_id, o.material) for o in scene.objects),
               tuple((s.texture, tuple(s.size), s.tile_m, s.material) for s in scene.surfaces))
        if self._items is not None and self._items[0] == key:
            return self._items[1]
        V, NM, UV, item, quad, sizes, rows = [], [], [], [], [], [], []

        def add(geo, repeat, colour, inst, material, uv=None):
            n = len(geo.V)
            V.append(geo.V)
            NM.append(geo.N)
            UV.append(geo.UV if uv is None else uv)
            item.append(np.full(n, len(rows), np.int64))
            quad.append(_PAIR if uv is not None else np.zeros(n, np.bool_))
            rows.append((geo.tex, repeat, colour, material.value_scale, hue_matrix(material.hue_shift),
                         -1.0 if material.reflectivity_ir is None else material.reflectivity_ir, inst))
            sizes.append(self._sizes(geo.tex, n))

        for o in scene.objects:
            geo = self._mesh(o.mesh_path)
            add(geo, False, geo.colour, o.instance_id, o.material)
        for s in scene.surfaces:
            tex = self._texture(("surface", s.texture), self._load_texture(s.texture)) if s.texture else -1
            su, sv = s.size[0] / s.tile_m, s.size[1] / s.tile_m
            add(_Geometry(_QUAD_P, _QUAD_NF, None, tex, (0.6, 0.6, 0.6)), True, (0.6, 0.6, 0.6), 0,
                s.material, uv=(_QUAD_UVF * (su, -sv) + (0.0, 1.0)))
        items = None
        if rows:
            k = len(rows)
            it_hue = np.array([r[4] for r in rows], np.float64).reshape(k, 3, 3)
            it_tex = np.array([r[0] for r in rows], np.int64)
            # no hue shift (an identity diagonal): the albedo from the linear-light pyramid
            it_plain = np.all(it_hue[:, [0, 1, 2], [0, 1, 2]] == 1.0, axis=1)
            items = _Items(np.ascontiguousarray(np.concatenate(V)), np.ascontiguousarray(np.concatenate(NM)),
                           np.ascontiguousarray(np.concatenate(UV)), np.concatenate(item), np.concatenate(quad),
                           np.ascontiguousarray(np.concatenate(sizes)), it_tex,
                           np.array([r[1] for r in rows], np.bool_),
                           np.array([r[2] for r in rows], np.float64).reshape(k, 3),
                           np.array([r[3] for r in rows], np.float64), it_hue, it_plain,
                           np.array([r[5] for r in rows], np.float64), np.array([r[6] for r in rows], np.uint16),
                           bool(np.any((it_tex >= 0) & ~it_plain)))
        self._items = (key, items)
        return items

    def render(self, scene, rays: np.ndarray, T_cw: np.ndarray, ir_curve, znear: float, zfar: float):
        """Z (float32, 0: nothing), ids (uint16), normals (H, W, 3) and 850 nm reflectivity of
        ``scene`` along ``rays`` seen from camera pose ``T_cw`` (world -> camera)."""
        g = self.grid(rays)
        it = self._static(scene)
        H, W = g.H, g.W
        if it is None:
            return (np.zeros((H, W), np.float32), np.zeros((H, W), np.uint16), np.zeros((H, W, 3), np.float32),
                    np.zeros((H, W), np.float32))
        # per item, model -> camera: the same products as the OpenGL path's model-view matrices
        M = np.empty((len(it.tex), 4, 4))
        k = 0
        for o in scene.objects:
            M[k] = T_cw @ o.T_world_obj @ np.diag([o.scale, o.scale, o.scale, 1.0])
            k += 1
        for s in scene.surfaces:
            M[k] = T_cw @ s.T_world_surface @ np.diag([s.size[0], s.size[1], 1.0, 1.0])
            k += 1
        T = len(it.item)
        P = np.empty((T, 3, 3))
        NRM = np.empty((T, 3, 3))
        E = np.zeros((T, 11))
        GRAD = np.zeros((T, 2, 3))
        NG = np.zeros((T, 3))
        LIN = np.empty((T, 5, 3))
        flat = np.empty(T, np.bool_)
        _camera_triangles(it.V, it.N, it.UV, it.item, M, it.sizes, P, NRM, E, GRAD, NG, LIN, flat)
        # the ray pass's buffers: shade resets each row once it has read it (while the row is in
        # cache), so they come back clean; after an interrupted call they are reset here
        if self._buf is None or self._buf[0].shape != (H, W):
            self._buf = (np.zeros((H, W)), np.full((H, W), -1, np.int32))
        elif not self._buf_clean:
            self._buf[0].fill(0.0)
            self._buf[1].fill(-1)
        wbuf, tri = self._buf
        self._buf_clean = False
        raycast(P, E, it.quad, g.x, g.y, g.ext, g.table, float(znear), float(zfar), wbuf, tri, np.empty(W))
        table, itable, nlev = self._tables()
        rgb = self._rgb_buffer() if it.need_rgb else np.zeros(3, np.uint8)
        curve = np.array([ir_curve.floor, ir_curve.ceiling, ir_curve.gamma], np.float64)
        Z = np.empty((H, W), np.float32)             # shade writes every pixel (0 where no triangle)
        N = np.empty((H, W, 3), np.float32)
        IR = np.empty((H, W), np.float32)
        IDS = np.empty((H, W), np.uint16)
        shade(tri, g.x, g.y, g.step, E, NRM, flat, LIN, GRAD, NG, it.item, it.tex, it.rep, it.col, it.vs, it.hue,
              it.plain, it.ir, it.ids, self._alb.view(), rgb, table, itable, nlev, curve, Z, N, IR, IDS, wbuf)
        self._buf_clean = True
        return Z, IDS, N, IR


@dataclass
class _Items:
    """A scene's items for the ray pass: model-space triangles (T, 3, k) with their item index and
    texture sizes, and per item (k,) its texture, tiling, colour, value scale, hue matrix, whether
    the hue is unshifted, its 850 nm override (-1: none) and instance id."""
    V: np.ndarray
    N: np.ndarray
    UV: np.ndarray
    item: np.ndarray
    quad: np.ndarray
    sizes: np.ndarray
    tex: np.ndarray
    rep: np.ndarray
    col: np.ndarray
    vs: np.ndarray
    hue: np.ndarray
    plain: np.ndarray
    ir: np.ndarray
    ids: np.ndarray
    need_rgb: bool                 # a textured item with a hue shift: the sRGB pyramids are read


@njit(cache=True, nogil=True)
def _camera_triangles(V, NM, UV, item, M, size, P, NRM, E, GRAD, NG, LIN, FLAT):
    """Per triangle: its camera-frame vertices and vertex normals (``M[item]`` applied; a normal
    whose three vertices agree is a face normal - ``FLAT`` - and is made unit), then
    :func:`_triangle_constants` and ``LIN`` (T, 5, 3): the (x, y, 1) coefficients of the
    interpolants' numerators sum_i E_i(r) a_i for a = n_x, n_y, n_z, u, v."""
    T = V.shape[0]
    for t in range(T):
        m = M[item[t]]
        for v in range(3):
            x, y, z = V[t, v, 0], V[t, v, 1], V[t, v, 2]
            a, b, c = NM[t, v, 0], NM[t, v, 1], NM[t, v, 2]
            for r in range(3):
                P[t, v, r] = x * m[r, 0] + y * m[r, 1] + z * m[r, 2] + m[r, 3]
                NRM[t, v, r] = a * m[r, 0] + b * m[r, 1] + c * m[r, 2]
        same = True
        for v in range(1, 3):
            for r in range(3):
                if not abs(NRM[t, v, r] - NRM[t, 0, r]) < 1e-12:
                    same = False
        n0, n1, n2 = NRM[t, 0, 0], NRM[t, 0, 1], NRM[t, 0, 2]
        ln = np.sqrt(n0 * n0 + n1 * n1 + n2 * n2)
        FLAT[t] = same and ln > 0
        if FLAT[t]:
            for v in range(3):
                for r in range(3):
                    NRM[t, v, r] /= ln
    _triangle_constants(P, UV, size, E, GRAD, NG)
    for t in range(T):
        for a in range(5):
            for c in range(3):
                s = 0.0
                for i in range(3):
                    s += E[t, 3 * i + c] * (NRM[t, i, a] if a < 3 else UV[t, i, a - 3])
                LIN[t, a, c] = s


@njit(cache=True, nogil=True)
def _triangle_constants(P, UV, size, E, GRAD, NG):
    """Per triangle: edge-function coefficients (T, 11: e_0, e_1, e_2 = v_j x v_k, det, 2 area), the
    texel-coordinate gradient on its plane (T, 2, 3; texels of the texture's level 0 per metre:
    GRAD [a b n] = [dT_1 dT_2 0] for its edges a, b and unit normal n) and its unit normal."""
    T = P.shape[0]
    for t in range(T):
        x0, y0, z0 = P[t, 0, 0], P[t, 0, 1], P[t, 0, 2]
        x1, y1, z1 = P[t, 1, 0], P[t, 1, 1], P[t, 1, 2]
        x2, y2, z2 = P[t, 2, 0], P[t, 2, 1], P[t, 2, 2]
        ax, ay, az = x1 - x0, y1 - y0, z1 - z0
        bx, by, bz = x2 - x0, y2 - y0, z2 - z0
        nx, ny, nz = ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx
        nl = np.sqrt(nx * nx + ny * ny + nz * nz)
        if nl <= 1e-20:
            continue                                   # degenerate: never drawn (det stays 0)
        E[t, 0], E[t, 1], E[t, 2] = y1 * z2 - z1 * y2, z1 * x2 - x1 * z2, x1 * y2 - y1 * x2      # v1 x v2
        E[t, 3], E[t, 4], E[t, 5] = y2 * z0 - z2 * y0, z2 * x0 - x2 * z0, x2 * y0 - y2 * x0      # v2 x v0
        E[t, 6], E[t, 7], E[t, 8] = y0 * z1 - z0 * y1, z0 * x1 - x0 * z1, x0 * y1 - y0 * x1      # v0 x v1
        E[t, 9] = x0 * E[t, 0] + y0 * E[t, 1] + z0 * E[t, 2]
        E[t, 10] = nl
        nx, ny, nz = nx / nl, ny / nl, nz / nl
        NG[t, 0], NG[t, 1], NG[t, 2] = nx, ny, nz
        # rows of the inverse of [a b n] (columns): (b x n, n x a, a x b) / det([a b n])
        d = ax * (by * nz - bz * ny) - bx * (ay * nz - az * ny) + nx * (ay * bz - az * by)
        if d == 0.0:
            continue
        i0 = ((by * nz - bz * ny) / d, (bz * nx - bx * nz) / d, (bx * ny - by * nx) / d)
        i1 = ((ny * az - nz * ay) / d, (nz * ax - nx * az) / d, (nx * ay - ny * ax) / d)
        for c in range(2):
            d1 = (UV[t, 1, c] - UV[t, 0, c]) * size[t, c]
            d2 = (UV[t, 2, c] - UV[t, 0, c]) * size[t, c]
            GRAD[t, c, 0] = d1 * i0[0] + d2 * i1[0]
            GRAD[t, c, 1] = d1 * i0[1] + d2 * i1[1]
            GRAD[t, c, 2] = d1 * i0[2] + d2 * i1[2]
