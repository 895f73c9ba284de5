"""Compiled (numba) rasterisation of the SDK's 2x2-block triangles into the colour image.

Same rule as the OpenGL path in :mod:`synth.sensors.transform`: every 2x2 block of depth
pixels (a b / c d) gives triangles abc and bdc when all four corners are valid, the triangle of
the other three when exactly one is invalid, nothing otherwise; a colour pixel centre inside a
triangle (OpenGL's top-left rule on its edges) receives the screen-space linear interpolation
of the corners' colour-camera Z, and a z-buffer keeps the nearest. Vertices are snapped to
1/256 px and edge functions evaluated in exact integer arithmetic, as llvmpipe does, so even
ties agree with the OpenGL path. About 10 ms per 1280x720 frame on one CPU core, where
llvmpipe's triangle set-up costs ~0.15 us for each of ~700k triangles (~70 ms).
"""

from __future__ import annotations

import numpy as np
from numba import njit

SUBPIXEL = 256.0    # llvmpipe snaps window coordinates to 1/256 pixel (8 sub-pixel bits)


@njit(cache=True, inline="always")
def _tl(ax, ay, bx, by):
    """Whether edge a->b of a counter-clockwise triangle (x right, y up) is a top or a left
    edge: pixel centres exactly on such an edge belong to the triangle (the tie rule Mesa's
    rasteriser applies; the caller passes y = -v so that it agrees with the OpenGL path)."""
    return (ay == by and bx < ax) or by < ay


@njit(cache=True, inline="always")
def _tri(u0, v0, z0, u1, v1, z1, u2, v2, z2, zb):
    """Rasterise one triangle into the z-buffer. u, v: fixed point, 1/256 px (exact edge
    functions and ties, as in llvmpipe); z: colour-camera Z."""
    H, W = zb.shape
    u0, v0, u1, v1, u2, v2 = np.int64(u0), np.int64(v0), np.int64(u1), np.int64(v1), np.int64(u2), np.int64(v2)
    ymin = max((min(v0, v1, v2) + 255) >> 8, 0)
    ymax = min(max(v0, v1, v2) >> 8, H - 1)
    if ymin > ymax:
        return
    xmin = max((min(u0, u1, u2) + 255) >> 8, 0)
    xmax = min(max(u0, u1, u2) >> 8, W - 1)
    if xmin > xmax:
        return
    v0, v1, v2 = -v0, -v1, -v2
    area = (u1 - u0) * (v2 - v0) - (u2 - u0) * (v1 - v0)
    if area == 0:
        return
    if area < 0:
        u1, v1, z1, u2, v2, z2 = u2, v2, z2, u1, v1, z1
        area = -area
    t0 = _tl(u1, v1, u2, v2)
    t1 = _tl(u2, v2, u0, v0)
    t2 = _tl(u0, v0, u1, v1)
    inv = 1.0 / area
    for row in range(ymin, ymax + 1):
        y = -row * 256
        for xi in range(xmin, xmax + 1):
            x = xi * 256
            e0 = (u2 - u1) * (y - v1) - (v2 - v1) * (x - u1)
            if e0 < 0 or (e0 == 0 and not t0):
                continue
            e1 = (u0 - u2) * (y - v2) - (v0 - v2) * (x - u2)
            if e1 < 0 or (e1 == 0 and not t1):
                continue
            e2 = area - e0 - e1
            if e2 < 0 or (e2 == 0 and not t2):
                continue
            z = (e0 * z0 + e1 * z1 + e2 * z2) * inv
            old = zb[row, xi]
            if old == 0.0 or z < old:
                zb[row, xi] = z


@njit(cache=True, inline="always")
def _setup(u0, v0, z0, u1, v1, z1, u2, v2, z2, area):
    """_tri's set-up of a triangle of non-zero ``area`` (v already negated): counter-clockwise
    order, positive area, the tie rule of each edge as a bias (an edge value e passes when
    e - bias >= 0: bias 0 on a top/left edge, 1 otherwise; exact in integers) and 1 / area."""
    if area < 0:
        u1, v1, z1, u2, v2, z2 = u2, v2, z2, u1, v1, z1
        area = -area
    return (u0, v0, z0, u1, v1, z1, u2, v2, z2, area,
            np.int64(0 if _tl(u1, v1, u2, v2) else 1), np.int64(0 if _tl(u2, v2, u0, v0) else 1),
            np.int64(0 if _tl(u0, v0, u1, v1) else 1), 1.0 / area)


@njit(cache=True, inline="always")
def _quad(ua, va, za, ub, vb, zb_, uc, vc, zc, ud, vd, zd, zb):
    """Triangles abc and bdc of one block, exactly as _tri(abc) then _tri(bdc) draw them, ~10 %
    faster. When both have the same orientation, a and d lie on opposite sides of their shared
    edge b-c and each pixel centre of the block's box belongs to at most one of them: it is tested
    against that edge once (the tie rule gives a centre on the edge to exactly one triangle) and
    then against its own triangle only, with _tri's integer edge values, tie rule and
    interpolation. Otherwise (a zero-area or folded block) both triangles are drawn by _tri."""
    H, W = zb.shape
    ua, va, ub, vb = np.int64(ua), np.int64(va), np.int64(ub), np.int64(vb)
    uc, vc, ud, vd = np.int64(uc), np.int64(vc), np.int64(ud), np.int64(vd)
    ymin = max((min(min(va, vb), min(vc, vd)) + 255) >> 8, 0)
    ymax = min(max(max(va, vb), max(vc, vd)) >> 8, H - 1)
    if ymin > ymax:
        return
    xmin = max((min(min(ua, ub), min(uc, ud)) + 255) >> 8, 0)
    xmax = min(max(max(ua, ub), max(uc, ud)) >> 8, W - 1)
    if xmin > xmax:
        return
    na, nb, nc, nd = -va, -vb, -vc, -vd
    A1 = (ub - ua) * (nc - na) - (uc - ua) * (nb - na)
    A2 = (ud - ub) * (nc - nb) - (uc - ub) * (nd - nb)
    if A1 == 0 or A2 == 0 or (A1 > 0) != (A2 > 0):
        _tri(ua, va, za, ub, vb, zb_, uc, vc, zc, zb)
        _tri(ub, vb, zb_, ud, vd, zd, uc, vc, zc, zb)
        return
    p0, q0, y0_, p1, q1, y1_, p2, q2, y2_, ar, b0, b1, b2, iv = _setup(ua, na, za, ub, nb, zb_, uc, nc, zc, A1)
    r0, s0, x0_, r1, s1, x1_, r2, s2, x2_, br, c0, c1, c2, jv = _setup(ub, nb, zb_, ud, nd, zd, uc, nc, zc, A2)
    sg = np.int64(1) if A1 > 0 else np.int64(-1)
    tb = np.int64(0 if (_tl(ub, nb, uc, nc) if A1 > 0 else _tl(uc, nc, ub, nb)) else 1)
    for row in range(ymin, ymax + 1):
        y = -row * 256
        for xi in range(xmin, xmax + 1):
            x = xi * 256
            e = sg * ((uc - ub) * (y - nb) - (nc - nb) * (x - ub))
            t = e - tb >= 0
            u0 = p0 if t else r0
            v0 = q0 if t else s0
            u1 = p1 if t else r1
            v1 = q1 if t else s1
            u2 = p2 if t else r2
            v2 = q2 if t else s2
            k0 = b0 if t else c0
            k1 = b1 if t else c1
            k2 = b2 if t else c2
            area = ar if t else br
            e0 = (u2 - u1) * (y - v1) - (v2 - v1) * (x - u1)
            e1 = (u0 - u2) * (y - v2) - (v0 - v2) * (x - u2)
            e2 = area - e0 - e1
            if ((e0 - k0) | (e1 - k1) | (e2 - k2)) >= 0:
                z0 = y0_ if t else x0_
                z1 = y1_ if t else x1_
                z2 = y2_ if t else x2_
                inv = iv if t else jv
                z = (e0 * z0 + e1 * z1 + e2 * z2) * inv
                old = zb[row, xi]
                if old == 0.0 or z < old:
                    zb[row, xi] = z


@njit(cache=True, inline="always")
def _block(i, j, U, V, Z, valid, zb, quads):
    """Block (i, j) (corners a b / c d = (i, j) (i, j+1) / (i+1, j) (i+1, j+1)) into the z-buffer:
    abc + bdc when all four corners are valid, the triangle of the three valid ones when one is
    not, nothing otherwise."""
    a = valid[i, j]
    b = valid[i, j + 1]
    c = valid[i + 1, j]
    d = valid[i + 1, j + 1]
    n = int(a) + int(b) + int(c) + int(d)
    if n < 3:
        return
    ua, va, za = U[i, j], V[i, j], Z[i, j]
    ub, vb, zb_ = U[i, j + 1], V[i, j + 1], Z[i, j + 1]
    uc, vc, zc = U[i + 1, j], V[i + 1, j], Z[i + 1, j]
    ud, vd, zd = U[i + 1, j + 1], V[i + 1, j + 1], Z[i + 1, j + 1]
    if n == 4:
        if quads:
            _quad(ua, va, za, ub, vb, zb_, uc, vc, zc, ud, vd, zd, zb)
        else:
            _tri(ua, va, za, ub, vb, zb_, uc, vc, zc, zb)
            _tri(ub, vb, zb_, ud, vd, zd, uc, vc, zc, zb)
    elif not d:
        _tri(ua, va, za, ub, vb, zb_, uc, vc, zc, zb)
    elif not a:
        _tri(ub, vb, zb_, ud, vd, zd, uc, vc, zc, zb)
    elif not b:
        _tri(ua, va, za, ud, vd, zd, uc, vc, zc, zb)
    else:
        _tri(ua, va, za, ub, vb, zb_, ud, vd, zd, zb)


@njit(cache=True)
def raster_blocks(U, V, Z, valid, H, W, quads=True):
    """(h, w) fixed-point colour coordinates U, V (int32, 1/256 px) and Z of every depth pixel,
    its validity -> (H, W) colour-camera Z, 0 = none. ``quads=False``: a full block's two
    triangles drawn one after the other by _tri (the reference of _quad; the same bytes)."""
    zb = np.zeros((H, W), np.float32)
    h, w = U.shape
    for i in range(h - 1):
        for j in range(w - 1):
            _block(i, j, U, V, Z, valid, zb, quads)
    return zb


@njit(cache=True)
def raster_listed(U, V, Z, valid, blocks, n, zb):
    """:func:`raster_blocks` for the first ``n`` blocks of ``blocks`` (flat block indices
    i * (w - 1) + j) only, into the z-buffer ``zb``."""
    w1 = U.shape[1] - 1
    for k in range(n):
        _block(blocks[k] // w1, blocks[k] % w1, U, V, Z, valid, zb, True)


@njit(cache=True, inline="always")
def _project(z, r0, r1, r2, t, lut, lfx, lfy, lcx, lcy, fx, fy, cx, cy, distorted, H, W, margin):
    """One depth pixel (Z ``z``, rotated ray ``r0, r1, r2``) -> (U, V fixed point, colour Z, valid)."""
    Zc = z * r2 + t[2]
    if not (z > 0 and Zc > 1e-3):
        return np.int32(0), np.int32(0), Zc, False
    x = (z * r0 + t[0]) / Zc
    y = (z * r1 + t[1]) / Zc
    if distorted:
        lh, lw = lut.shape[0], lut.shape[1]
        mx = x * lfx + lcx
        my = y * lfy + lcy
        x0 = int(np.floor(mx))
        y0 = int(np.floor(my))
        if x0 < 0 or y0 < 0 or x0 + 1 >= lw or y0 + 1 >= lh:
            return np.int32(0), np.int32(0), Zc, False
        ax = mx - x0
        ay = my - y0
        u = ((1 - ax) * (1 - ay) * lut[y0, x0, 0] + ax * (1 - ay) * lut[y0, x0 + 1, 0]
             + (1 - ax) * ay * lut[y0 + 1, x0, 0] + ax * ay * lut[y0 + 1, x0 + 1, 0])
        v = ((1 - ax) * (1 - ay) * lut[y0, x0, 1] + ax * (1 - ay) * lut[y0, x0 + 1, 1]
             + (1 - ax) * ay * lut[y0 + 1, x0, 1] + ax * ay * lut[y0 + 1, x0 + 1, 1])
    else:
        u = fx * x + cx
        v = fy * y + cy
    if u > -margin and u < W - 1 + margin and v > -margin and v < H - 1 + margin:
        # OpenGL's fixed-point vertex snapping
        return np.int32(np.round(u * SUBPIXEL)), np.int32(np.round(v * SUBPIXEL)), Zc, True
    return np.int32(0), np.int32(0), Zc, False


@njit(cache=True)
def project_depth(depth, r0, r1, r2, t, lut, lfx, lfy, lcx, lcy, fx, fy, cx, cy, distorted, H, W, margin):
    """Depth-camera Z -> colour-camera pixel (u, v) and Z for every depth pixel, and validity.

    Pixel coordinates come out in fixed point (int32, 1/256 px), snapped like OpenGL's, so exact
    ties on triangle edges (pixel centres on an edge) fall the same way as on the OpenGL path.

    ``r*`` are the depth rays rotated into the colour frame, ``t`` the depth -> colour
    translation; with ``distorted`` the colour lens is applied through ``lut`` (pinhole pixel ->
    distorted pixel, sampled bilinearly like cv2.remap), else the pinhole intrinsics.
    """
    h, w = depth.shape
    U = np.zeros((h, w), np.int32)
    V = np.zeros((h, w), np.int32)
    Z = np.empty((h, w), np.float32)
    valid = np.zeros((h, w), np.bool_)
    for i in range(h):
        for j in range(w):
            U[i, j], V[i, j], Z[i, j], valid[i, j] = _project(depth[i, j], r0[i, j], r1[i, j], r2[i, j], t, lut,
                                                              lfx, lfy, lcx, lcy, fx, fy, cx, cy, distorted, H, W,
                                                              margin)
    return U, V, Z, valid
