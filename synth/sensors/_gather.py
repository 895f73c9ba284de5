"""Compiled (numba) hybrid depth -> colour transform: gather per colour pixel, rasterise the rest.

The SDK's transform (:mod:`synth.sensors._quad_raster`) draws every 2x2 block of depth pixels
(a b / c d) as triangles abc + bdc into the colour image with a z-buffer. A triangle of valid
corners on a smooth surface covers exactly the colour pixels whose own surface point (the
colour render's clean depth) the depth camera sees inside it. So each colour pixel is
*gathered*: its clean point is moved into the depth camera and projected with the depth lens
(rational model, in compiled code) to a sub-pixel depth position; the SDK's triangle there (abc
or bdc: the split along b-c) gives the colour-camera Z by barycentric interpolation of its
corners (Z_c = z * rr2 + t2, as on the forward path), corrected to first order to where the
colour ray meets the measured surface (noise and bias move the measured point a fraction of a
pixel along the epipolar line; the triangle's gradient carries Z along). The value is kept
when it agrees with the clean point's Z within ``tol_abs + tol_rel * Z``: otherwise the colour
camera's surface is hidden from the depth camera there (or the triangle has an invalid corner)
and the gather gives nothing.

Rasterised as before, and composited with the z-buffer rule (nearest wins): blocks with an
invalid corner (one-invalid-corner triangles, e.g. acd, are not the SDK's split), blocks across
a depth step (max - min > ``smooth_rel`` x min: the SDK's stretched "bridges"), and blocks within
``see_px`` depth pixels of an invalid pixel on the side the colour camera looks past it (there
the colour camera's surface may be invalid in depth - an edge band, a dark object - while the
forward transform shows the surface behind it, which no clean point names). A rasterised block
is gathered too where its triangles pass the test; both give the same value, nearest wins.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from synth.sensors._fused import mm_row
from synth.sensors._quad_raster import _block, _project


BIG = 1e4   # depth and Z of an invalid depth pixel in the gather's table: any weight on it fails the test


@njit(cache=True, error_model="numpy")
def prepare(depth, r0, r1, r2, t, lut, lfx, lfy, lcx, lcy, fx, fy, cx, cy, distorted, H, W, margin, smooth_rel,
            see_px, see_right, D, G, near, flags, U, V, valid, blocks, zb):
    """Per frame: the tables ``D``, ``G`` (measured depth-camera Z and colour-camera Z of every depth
    pixel, BIG where invalid); ``near`` ((h, w) int8): 1 where an invalid pixel lies within
    ``see_px`` along the row on the see-through side (to the right with ``see_right``, else to
    the left), the pixel itself included; block flags into ``flags`` ((h-1, w-1) int8; 0: fewer
    than three valid corners, 1: smooth - four valid corners whose depth max - min <=
    ``smooth_rel`` x min, further than ``see_px`` from an invalid pixel -, 2: rasterised); the
    rasterised blocks drawn into ``zb`` ((H, W) float32 zeros), their corners projected exactly
    as :func:`~synth.sensors._quad_raster.project_depth` does. ``U``, ``V``, ``valid`` ((h, w)) and
    ``blocks`` (((h-1) (w-1)) int32) are scratch. Returns the number of rasterised blocks. Each
    vectorisable inner loop stores one array (more defeat LLVM's run-time alias checks)."""
    h, w = depth.shape
    t2 = t[2]
    zmin = np.float32(1e-3)
    zero = np.float32(0)
    big = np.float32(BIG)
    for i in range(h):
        for j in range(w):
            z = depth[i, j]
            D[i, j] = z if (z > zero) & (z * r2[i, j] + t2 > zmin) else big
        for j in range(w):
            G[i, j] = depth[i, j] * r2[i, j] + t2 if D[i, j] < big else big
    lim = np.float32(BIG / 2)
    zero8 = np.int8(0)
    for i in range(h):      # whether an invalid pixel lies within see_px on the see-through side (SIMD passes)
        for j in range(w):
            valid[i, j] = D[i, j] > lim            # scratch here: the invalid pixels
        for j in range(w):
            near[i, j] = np.int8(valid[i, j])
        for k in range(1, see_px + 1):
            if see_right:
                for j in range(w - k):
                    near[i, j] |= np.int8(valid[i, j + k])
            else:
                for j in range(k, w):
                    near[i, j] |= np.int8(valid[i, j - k])
        for j in range(w):
            valid[i, j] = False
    nb = 0
    for i in range(h - 1):
        for j in range(w - 1):
            da = D[i, j]
            db = D[i, j + 1]
            dc = D[i + 1, j]
            dd = D[i + 1, j + 1]
            n = np.int8(da < lim) + np.int8(db < lim) + np.int8(dc < lim) + np.int8(dd < lim)
            lo = min(min(da, db), min(dc, dd))
            hi = max(max(da, db), max(dc, dd))
            far_ = (near[i, j + see_right] | near[i + 1, j + see_right]) == zero8
            flags[i, j] = np.int8(0) if n < 3 else (np.int8(1) if (hi - lo <= smooth_rel * lo) & far_ else np.int8(2))
        for j in range(w - 1):
            if flags[i, j] == 2:
                blocks[nb] = i * (w - 1) + j
                nb += 1
                valid[i, j] = True          # "needs projecting" until the projection pass below
                valid[i, j + 1] = True
                valid[i + 1, j] = True
                valid[i + 1, j + 1] = True
    for i in range(h):
        for j in range(w):
            if valid[i, j]:
                U[i, j], V[i, j], _, valid[i, j] = _project(depth[i, j], r0[i, j], r1[i, j], r2[i, j], t, lut,
                                                            lfx, lfy, lcx, lcy, fx, fy, cx, cy, distorted, H, W,
                                                            margin)
    w1 = w - 1
    for k in range(nb):
        _block(blocks[k] // w1, blocks[k] % w1, U, V, G, valid, zb, True)   # G = Z at valid corners
    return nb


@njit(cache=True, error_model="numpy", inline="always")
def _depth_xy(zc, q0, q1, q2, c):
    """A colour pixel's clean point (Z ``zc``, depth-frame ray ``q*``) -> the depth camera's
    distorted pixel coordinates and its depth-camera Z (``c``: see :func:`gather`)."""
    one = np.float32(1)
    two = np.float32(2)
    zd = zc * q2 - c[2]
    iz = one / (zd if zd > np.float32(1e-3) else one)
    x = (zc * q0 - c[0]) * iz
    y = (zc * q1 - c[1]) * iz
    k1, k2, p1, p2, k3, k4, k5, k6 = c[3], c[4], c[5], c[6], c[7], c[8], c[9], c[10]
    r2 = x * x + y * y
    radial = (one + r2 * (k1 + r2 * (k2 + r2 * k3))) / (one + r2 * (k4 + r2 * (k5 + r2 * k6)))
    xy = x * y
    pu = c[11] * (x * radial + two * p1 * xy + p2 * (r2 + two * x * x)) + c[13]
    pv = c[12] * (y * radial + p1 * (r2 + two * y * y) + two * p2 * xy) + c[14]
    return pu, pv, zd


@njit(cache=True, error_model="numpy")
def gather(clean, q0, q1, q2, ju, jv, c, G, zb, row, mm, have_mm):
    """Gather every triangle of valid corners into ``zb`` (already holding the rasterised blocks).

    ``clean``: (H, W) clean colour-camera Z (0 = nothing); ``q0, q1, q2``: (H, W) each colour
    pixel's undistorted ray (x, y, 1) rotated into the depth frame; ``ju, jv``: (H, W) int16, the
    derivative of its depth position (px) along the ray with colour Z, x Z^2, in units of
    ``c[19]``; ``c`` (float32): s = R^T t (3; a colour-frame point P is R^T P - s in the depth
    frame), the depth lens's 8 OpenCV rational coefficients, its fx, fy, cx, cy, tol_abs, tol_rel,
    the depth image's h, w, the unit of ju, jv. ``G``: (h w,) the colour-camera Z table of
    :func:`prepare` (BIG where invalid); ``row``: (7, W) float32 scratch; with ``have_mm``, each
    finished row of ``zb`` is instead written to ``mm`` ((H, W) uint16) as millimetres
    (:func:`synth.sensors.base.depth_to_mm`'s arithmetic) while it is in cache, and reset to 0
    (``zb`` is then the caller's scratch, clean for its next frame). A gathered Z is kept
    where it (before and after the first-order step) is within tol_abs + tol_rel x Z of the clean
    point's colour-camera Z - the same test as on depth-camera Z to within the cameras' ~5 deg
    relative tilt - and is nearer than what ``zb`` holds. Per colour row, two SIMD loops (each
    storing one array: depth column and row interleaved, clean Z or -1 = none) and the scalar branch-free
    look-up (LLVM finds no profitable vector gathers on this CPU)."""
    H, W = clean.shape
    h, w = np.int64(c[17]), np.int64(c[18])
    tol_abs, tol_rel = c[15], c[16]
    one = np.float32(1)
    zero = np.float32(0)
    wm = np.float32(w - 1)
    hm = np.float32(h - 1)
    F = row[0:4].reshape(-1)     # per colour pixel: fu, fv, kb, k3 (flat indices into G as exact floats; kb -1: none)
    Q = row[4:7].reshape(-1)     # per colour pixel: G at k3, kb, kc
    fw = np.float32(w)
    fw1 = np.float32(w + 1)
    jscale = c[19]
    for v in range(H):
        for u in range(W):        # one array stored (interleaved): it vectorises
            zc = clean[v, u]
            pu, pv, zd = _depth_xy(zc, q0[v, u], q1[v, u], q2[v, u], c)
            ok = (zc > zero) & (zd > np.float32(1e-3)) & (pu >= zero) & (pu < wm) & (pv >= zero) & (pv < hm)
            pu = pu if ok else zero
            pv = pv if ok else zero
            j = np.float32(np.int32(pu))
            i = np.float32(np.int32(pv))
            fu = pu - j
            fv = pv - i
            # the SDK's split along b-c: abc where fu + fv <= 1, else bdc (its third corner a or d)
            upf = np.float32(one - (fu + fv) < zero)
            kb = i * fw + j + one
            F[4 * u] = fu
            F[4 * u + 1] = fv
            F[4 * u + 2] = kb if ok else -one
            F[4 * u + 3] = kb - one + upf * fw1
        lo = W
        hi = 0
        for u in range(W):        # the look-ups (scalar; long runs of none at the row's ends: predictable)
            kbf = F[4 * u + 2]
            if kbf < zero:
                continue
            lo = min(lo, u)
            hi = u + 1
            kb = np.int64(kbf)
            Q[3 * u] = G[np.int64(F[4 * u + 3])]
            Q[3 * u + 1] = G[kb]
            Q[3 * u + 2] = G[kb + w - 1]
        if lo < hi:      # slices: a loop from 0 vectorises (from lo, numba's index wrap-around defeats it)
            _row_z(clean[v, lo:hi], F[4 * lo:4 * hi], Q[3 * lo:3 * hi], ju[v, lo:hi], jv[v, lo:hi], zb[v, lo:hi],
                   jscale, tol_abs, tol_rel)
        if have_mm:                # zb is scratch: written out, then reset for the next frame
            zr = zb[v]
            mm_row(zr, mm[v])
            for u in range(W):
                zr[u] = zero


@njit(cache=True, error_model="numpy")
def _row_z(clean, F, Q, ju, jv, zb, jscale, tol_abs, tol_rel):
    """One row's span of :func:`gather`: the triangle's Z, its first-order step, the test, the z-buffer.
    No fastmath (as in every kernel: synth/determinism.py): LLVM vectorises it with IEEE division
    and no FMA contraction, so the bytes are the scalar loop's on every instruction set."""
    zero = np.float32(0)
    one = np.float32(1)
    for u in range(clean.shape[0]):        # one array stored: it vectorises
        zc = clean[u]
        fu = F[4 * u]
        fv = F[4 * u + 1]
        kbf = F[4 * u + 2]
        act = kbf >= zero
        up = F[4 * u + 3] > kbf
        upf = np.float32(up)
        g3 = Q[3 * u]
        gb = Q[3 * u + 1]
        gc = Q[3 * u + 2]
        # the triangle's Z is linear, g3 + gu au + gv av from its corner a (abc) or d (bdc),
        # (au, av) = (fu, fv) or (fu - 1, fv - 1)
        gu = g3 - gc if up else gb - g3
        gv = g3 - gb if up else gc - g3
        z0 = g3 + gu * (fu - upf) + gv * (fv - upf)
        # first order towards where the colour ray meets the measured surface: the measured point
        # at this position lies (z0 - zc) off the clean one, which moves its position along the
        # ray's epipolar curve by (z0 - zc) (ju, jv) / zc^2 (depth px); the triangle's gradient
        # carries the interpolated Z along (the SDK's forward draw takes it at that point)
        zz = zc * zc if act else one
        z = z0 + jscale * (gu * np.float32(ju[u]) + gv * np.float32(jv[u])) * (z0 - zc) / zz
        old = zb[u]
        tol = tol_abs + tol_rel * zc
        take = act & (abs(z0 - zc) <= tol) & (abs(z - zc) <= tol) & ((old == zero) | (z < old))
        zb[u] = z if take else old
