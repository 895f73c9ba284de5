"""Compiled (numba) single-pass kernels of the sensor model's per-pixel steps.

Each kernel does in one pass over the image what the numpy versions did in many (one
temporary array and one memory pass per operation): the same float32 operations in the same
order, so results agree with the numpy formulation to the last bit or, where a libm function
differs from numpy's vectorised one, to within one float32 ulp. Written by hand because no
library fuses these steps; numba is already a pinned dependency (the depth -> colour rasteriser).
"""

from __future__ import annotations

import numpy as np
from numba import njit

_CHUNK = 2048      # pixels per block of the ToF kernels' loops (their scratch arrays stay in L1)


RGB_BLOCK = 48     # values per block of the colour noise loop: 16 pixels of 3 channels (a whole number of both)


@njit(cache=True, nogil=True, error_model="numpy")
def rgb_noise(rgb, gain, fw, read2, pool, off, sign, out):
    """The colour pipeline's exposure / white balance and shot + read noise in one pass
    (``synth.sensors.rgb.apply_rgb``): y = rint(min(x gain[c], 255)), then
    out = uint8(clip(y + sigma(y) pool[off + k] sign + 0.5, 0, 255)) (``pool``: int16 normals x 4096,
    ``sign`` +-1/4096, :func:`synth.sensors.tof.pool_draw`). C-contiguous (H, W, 3) uint8.
    :func:`rgb_value` and :func:`rgb_sigma` are the arithmetic; the numpy path tabulates the same
    float32 operations (``synth.sensors.rgb.rgb_tables``).

    Arithmetic instead of table look-ups: over blocks of ``RGB_BLOCK`` values (whole pixels) LLVM
    vectorises it, square roots and division included (the look-ups stayed scalar: LLVM emits no
    gathers here). No fastmath (synth/determinism.py): every operation is IEEE float32, in numpy's
    order, so the numpy path's tables give the same bytes, on every instruction set."""
    n = rgb.size
    f = rgb.reshape(n)
    o = out.reshape(n)
    p = pool[off:off + n]
    B = RGB_BLOCK
    g = np.empty(B, np.float32)
    for k in range(B):
        g[k] = gain[k % 3]
    nb = n // B
    for b in range(nb):
        fb = f[b * B:(b + 1) * B]
        ob = o[b * B:(b + 1) * B]
        pb = p[b * B:(b + 1) * B]
        for k in range(B):
            ob[k] = _noisy(rgb_value(fb[k], g[k]), np.float32(pb[k]) * sign, fw, read2)
    for q in range(nb * B, n):
        o[q] = _noisy(rgb_value(f[q], gain[q % 3]), np.float32(p[q]) * sign, fw, read2)
    return out


@njit(cache=True, nogil=True, inline="always")
def rgb_value(x, gain):
    """The exposure / white balance of 8-bit sRGB value ``x`` (gamma 2): sqrt(lin x gain^2) in
    8 bits, rint(min(x gain, 255)) (``gain``: float32 sqrt of the linear-light gain)."""
    return np.rint(min(np.float32(x) * gain, np.float32(255.0)))


@njit(cache=True, nogil=True, inline="always")
def rgb_sigma(y, fw, read2):
    """Shot + read noise std at 8-bit value ``y`` (float32): electrons e = lin fw (``fw``: full well /
    gain), sigma_lin = sqrt(e + read^2) / fw, in 8-bit sRGB sigma_lin / (2 sqrt(lin)) (the gamma's
    slope, held below 1 at black by the square root of sigma_lin), at most 255."""
    v = y * np.float32(1.0 / 255.0)
    sl = np.sqrt(v * v * fw + read2) / fw
    den = max(max(v, np.float32(0.5) * np.sqrt(sl)), np.float32(1e-6))
    return min(sl / (np.float32(2.0) * den), np.float32(1.0)) * np.float32(255.0)


@njit(cache=True, nogil=True, inline="always")
def _noisy(y, z, fw, read2):
    x = y + rgb_sigma(y, fw, read2) * z + np.float32(0.5)
    return np.uint8(min(max(x, np.float32(0.0)), np.float32(255.0)))


@njit(cache=True, nogil=True, inline="always")
def mm_row(z, out):
    """One row of :func:`depth_mm` (``z`` float32 metres -> ``out`` uint16 millimetres)."""
    k = np.float32(1000.0)
    for j in range(z.shape[0]):
        m = np.rint(z[j] * k)
        if m <= 65535 and np.isfinite(m):
            out[j] = np.uint16(np.int32(m) & 0xFFFF)   # negatives wrap as numpy's cast does
        else:
            out[j] = np.uint16(0)


@njit(cache=True, nogil=True)
def depth_mm(z, out):
    """Metres -> uint16 millimetres, rounded (``synth.sensors.base.depth_to_mm``): 0 stays 0,
    beyond 65.535 m or not finite becomes 0."""
    for i in range(z.shape[0]):
        mm_row(z[i], out[i])
    return out


@njit(cache=True, nogil=True)
def depth_view(depth, normals, ir_in, have_ir, idx_r, idx_c, xr, yr, rays, mask, Z, N, ir):
    """Nearest resampling of the depth camera's pinhole render (Z, normals, IR) onto its
    distorted pixels, with the depth moved onto each exact ray through the local tangent plane
    (``AzureKinect.depth_view``). ``idx_r/idx_c``: render pixel per depth pixel (-1: none);
    without an IR image, reflectivity 0.5 wherever there is depth."""
    H, W = idx_r.shape
    one = np.float32(1.0)
    thr = np.float32(0.05)
    for i in range(H):
        for j in range(W):
            r = idx_r[i, j]
            c = idx_c[i, j]
            if r < 0:
                Z[i, j] = 0
                N[i, j, 0] = 0
                N[i, j, 1] = 0
                N[i, j, 2] = 0
                ir[i, j] = 0
                continue
            zr = depth[r, c]
            n0 = normals[r, c, 0]
            n1 = normals[r, c, 1]
            n2 = normals[r, c, 2]
            if have_ir:
                ir[i, j] = ir_in[r, c]
            else:
                ir[i, j] = np.float32(0.5) if zr > 0 else np.float32(0.0)
            N[i, j, 0] = n0
            N[i, j, 1] = n1
            N[i, j, 2] = n2
            num = n0 * xr[i, j] + n1 * yr[i, j] + n2
            den = n0 * rays[i, j, 0] + n1 * rays[i, j, 1] + n2
            z = zr
            if zr > 0 and abs(den) > thr:
                corr = num / den
                if abs(corr - one) < thr:
                    z = zr * corr
            Z[i, j] = z if mask[i, j] else np.float32(0.0)


@njit(cache=True, nogil=True, error_model="numpy")
def tof_signal(Z, normals, refl, mask, ray_norm, ux, uy, uz, sgeom, present, d, iz, S, nx, ny):
    """Time of flight, first pass (``synth.sensors.tof.simulate_tof``): presence, radial
    distance, 1/Z and the returned signal S = refl |cos i| / Z^2 x gain cos^2(ray) vignetting;
    the normals' x and y as contiguous planes for the multipath filters. C-contiguous arrays;
    per block of ``_CHUNK`` pixels one straight-line loop per output (vectorised, see
    :func:`tof_measure`)."""
    n = Z.size
    z1 = Z.reshape(n)
    n3 = normals.reshape(3 * n)
    r1 = refl.reshape(n)
    m1 = mask.reshape(n)
    rn1 = ray_norm.reshape(n)
    ux1 = ux.reshape(n)
    uy1 = uy.reshape(n)
    uz1 = uz.reshape(n)
    sg1 = sgeom.reshape(n)
    p1 = present.reshape(n)
    d1 = d.reshape(n)
    iz1 = iz.reshape(n)
    S1 = S.reshape(n)
    nx1 = nx.reshape(n)
    ny1 = ny.reshape(n)
    eps = np.float32(1e-6)
    one = np.float32(1.0)
    zero = np.float32(0.0)
    for b in range(0, n, _CHUNK):
        e = min(b + _CHUNK, n)
        m = e - b
        zb = z1[b:e]
        nb = n3[3 * b:3 * e]
        pb = p1[b:e]
        izb = iz1[b:e]
        mb = m1[b:e]
        db = d1[b:e]
        rnb = rn1[b:e]
        nxb = nx1[b:e]
        nyb = ny1[b:e]
        Sb = S1[b:e]
        rb = r1[b:e]
        uxb = ux1[b:e]
        uyb = uy1[b:e]
        uzb = uz1[b:e]
        sgb = sg1[b:e]
        for j in range(m):
            pb[j] = (zb[j] > 0) & mb[j]
        for j in range(m):
            db[j] = zb[j] * rnb[j]
        for j in range(m):
            v = one / max(zb[j], eps)
            izb[j] = v * (one if pb[j] else zero)
        for j in range(m):
            nxb[j] = nb[3 * j]
        for j in range(m):
            nyb[j] = nb[3 * j + 1]
        for j in range(m):
            cosi = nb[3 * j] * uxb[j]
            cosi = cosi + nb[3 * j + 1] * uyb[j]
            cosi = cosi + nb[3 * j + 2] * uzb[j]
            cosi = abs(cosi)
            v = izb[j]
            s = rb[j] * cosi
            s = s * v
            s = s * v
            Sb[j] = s * sgb[j]


@njit(cache=True, nogil=True)
def tof_shadow(x, iz, baseline, tol, present, S, shadow):
    """The illuminator shadow (``synth.sensors.tof.illuminator_shadow``) along each row, masked by
    presence; the signal of shadowed pixels set to 0. Returns the number of shadowed pixels.

    Per block of four rows: the emitter-side coordinates q = x - b/Z and q -+ tol in straight
    (vectorised) loops, then the four rows' scans side by side (each scan is a chain of compares:
    four independent chains overlap), then the shadow rows, their count and S = 0 in straight
    loops. The same float32 operations and comparisons as the one-row scan."""
    H, W = iz.shape
    b = np.float32(baseline)
    right = baseline > 0            # occluders to the right: running minimum from the right
    zero = np.float32(0.0)
    q = np.empty((4, W), np.float32)
    qt = np.empty((4, W), np.float32)
    hs = np.empty((4, W), np.bool_)
    q0, q1, q2, q3 = q[0], q[1], q[2], q[3]
    t0, t1, t2, t3 = qt[0], qt[1], qt[2], qt[3]
    h0, h1, h2, h3 = hs[0], hs[1], hs[2], hs[3]
    n = 0
    for i in range(0, H, 4):
        nr = min(4, H - i)          # rows past the image repeat its last row into the scratch only
        for g in range(4):
            ii = min(i + g, H - 1)
            xr = x[ii]
            zr = iz[ii]
            qr = q[g]
            tr = qt[g]
            if right:
                for j in range(W):
                    v = xr[j] - b * zr[j]
                    qr[j] = v
                    tr[j] = v - tol
            else:
                for j in range(W):
                    v = xr[j] - b * zr[j]
                    qr[j] = v
                    tr[j] = v + tol
        p0 = present[i]
        p1 = present[min(i + 1, H - 1)]
        p2 = present[min(i + 2, H - 1)]
        p3 = present[min(i + 3, H - 1)]
        if right:
            m0 = m1 = m2 = m3 = np.float32(np.inf)
            for j in range(W - 1, -1, -1):
                h0[j] = (m0 < t0[j]) & p0[j]
                h1[j] = (m1 < t1[j]) & p1[j]
                h2[j] = (m2 < t2[j]) & p2[j]
                h3[j] = (m3 < t3[j]) & p3[j]
                m0 = q0[j] if q0[j] < m0 else m0
                m1 = q1[j] if q1[j] < m1 else m1
                m2 = q2[j] if q2[j] < m2 else m2
                m3 = q3[j] if q3[j] < m3 else m3
        else:
            m0 = m1 = m2 = m3 = np.float32(-np.inf)
            for j in range(W):
                h0[j] = (m0 > t0[j]) & p0[j]
                h1[j] = (m1 > t1[j]) & p1[j]
                h2[j] = (m2 > t2[j]) & p2[j]
                h3[j] = (m3 > t3[j]) & p3[j]
                m0 = q0[j] if q0[j] > m0 else m0
                m1 = q1[j] if q1[j] > m1 else m1
                m2 = q2[j] if q2[j] > m2 else m2
                m3 = q3[j] if q3[j] > m3 else m3
        for g in range(nr):
            hr = hs[g]
            sr = shadow[i + g]
            Sr = S[i + g]
            c = 0
            for j in range(W):
                v = hr[j]
                sr[j] = v
                Sr[j] = zero if v else Sr[j]
                c += v
            n += c
    return n


@njit(cache=True, nogil=True, error_model="numpy")
def tof_measure(S, d, d_out, cos_ray, present, shadow, have_shadow, bias0, wiggle, sinw, have_wiggle, mp_bias, conc,
                conc_k, big, big_k, have_big, have_mp, mp_invalid, cn, corr_norm, have_corr, pool, off, sign, n_px, amb, amp_noise, temporal,
                expo_half, k_ref, k_mm, thr_lut, have_thr, thr0, saturation, min_range, max_range, have_max, out, amp, counts):
    """Time of flight, last pass: measured amplitude (amplitude noise), temporal depth noise on
    the systematic error (offset, wiggling, multipath), the soft per-pixel validity threshold,
    saturation and range, quantisation to mm; ``counts``: present, low signal (outside the
    shadow), saturated, range, multipath. Same float32 operations as the numpy formulation.
    ``thr_lut`` (with ``have_thr``): the per-pixel log-normal factor of the threshold median ``thr0``
    as a table over the pool's int16 values (index value + 32768; the frame's third block of
    ``n_px`` pool values, ``synth.sensors.tof._threshold_table``).

    Written for LLVM's loop vectoriser: C-contiguous arrays as 1-D views; every optional input is
    a valid array of the frame's size (its flag says whether it is used), so each loop is
    straight-line (flags select, nothing branches, counts are local sums); the work is split,
    per block of ``_CHUNK`` pixels, into five loops that each store one array and read at most
    eight (more would exceed LLVM's limit of eight run-time alias checks and leave it scalar)."""
    n = S.size
    s1 = S.reshape(n)
    d1 = d.reshape(n)
    do1 = d_out.reshape(n)
    cr1 = cos_ray.reshape(n)
    pr1 = present.reshape(n)
    sh1 = shadow.reshape(n)
    sw1 = sinw.reshape(n)
    co1 = conc.reshape(n)
    bg1 = big.reshape(n)
    cn1 = cn.reshape(n)
    o1 = out.reshape(n)
    a1 = amp.reshape(n)
    a_pool = pool[off + n_px:off + n_px + n]
    t_pool = pool[off:off + n]
    h_pool = pool[off + 2 * n_px:off + 2 * n_px + n]
    eps = np.float32(1e-6)
    milli = np.float32(1e-3)
    thousand = np.float32(1000.0)
    zero = np.float32(0.0)
    onef = np.float32(1.0)
    top = np.float32(65535.0)
    cvs = np.empty(_CHUNK, np.float32)     # clipped concavity
    ers = np.empty(_CHUNK, np.float32)     # depth error (mm)
    bads = np.empty(_CHUNK, np.bool_)      # invalid (before the edge step)
    ths = np.empty(_CHUNK, np.float32)     # the threshold's log-normal factor (table look-up)
    c0 = 0
    c1 = 0
    c2 = 0
    c3 = 0
    c4 = 0
    for b in range(0, n, _CHUNK):
        m = min(_CHUNK, n - b)
        e = b + m
        sb = s1[b:e]
        ab = a1[b:e]
        apb = a_pool[b:e]
        cob = co1[b:e]
        bgb = bg1[b:e]
        swb = sw1[b:e]
        cnb = cn1[b:e]
        tpb = t_pool[b:e]
        hpb = h_pool[b:e]
        prb = pr1[b:e]
        shb = sh1[b:e]
        db = d1[b:e]
        dob = do1[b:e]
        crb = cr1[b:e]
        ob = o1[b:e]
        for j in range(m):                 # amplitude noise: the measured signal
            s = sb[j]
            SB = np.sqrt(s + amb)
            ab[j] = s + (amp_noise * SB) * (np.float32(apb[j]) * sign)
        for j in range(m):                 # the concavity: box filters scaled, min, clip to [0, 1]
            cv = cob[j] * conc_k
            cb = min(cv, bgb[j] * big_k)
            cv = cb if have_big else cv
            cvs[j] = min(max(cv, zero), onef)
        for j in range(m):                 # systematic error + temporal noise (mm)
            s = sb[j]
            SB = np.sqrt(s + amb)
            bw = bias0 + wiggle * swb[j]
            bias = bw if have_wiggle else bias0
            bm = bias + mp_bias * cvs[j]
            bias = bm if have_mp else bias
            rel = SB / max(s, eps)
            rh = np.sqrt(rel * k_ref)
            rel = rh if expo_half else rel
            sigma = k_mm * rel
            nzc = (sign * cnb[j]) * corr_norm
            nzw = np.float32(tpb[j]) * sign
            nz = nzc if have_corr else nzw
            e2 = sigma * nz
            ers[j] = bias + (e2 if temporal else zero)
        if have_thr:
            for j in range(m):             # the look-up on its own (a gather: the loops below stay vectorised)
                ths[j] = thr_lut[np.int32(hpb[j]) + 32768]
        for j in range(m):                 # validity and the reason counts
            Sm = ab[j]
            t = (ths[j] * thr0) if have_thr else thr0      # the log-normal factor x the median thr0
            low = Sm < t
            sat = Sm > saturation
            p = prb[j]
            dr = db[j]
            rb = (dr < min_range) | (have_max & (dr > max_range))
            mpv = (cvs[j] > mp_invalid) & have_mp
            bads[j] = (~p) | low | sat | rb | mpv
            c0 += p
            c1 += p & low & ~(have_shadow & shb[j])
            c2 += p & sat
            c3 += p & rb
            c4 += p & mpv
        for j in range(m):                 # depth along the ray, quantised to mm
            zn = (dob[j] + ers[j] * milli) * crb[j]
            v = np.rint(zn * thousand)
            v = zero if v < zero else v
            v = top if v > top else v
            v = v * milli
            ob[j] = zero if bads[j] else v
    counts[0] += c0
    counts[1] += c1
    counts[2] += c2
    counts[3] += c3
    counts[4] += c4


@njit(cache=True, nogil=True, inline="always")
def _edge_px(r, u, dn, pr, jl, j, jr, thr):
    """One pixel of :func:`tof_edge_mask` (columns jl, j, jr clamped to the row)."""
    m2 = np.float32(-2.0)
    h = (r[jl] + m2 * r[j]) + r[jr]
    v = (u[j] + m2 * r[j]) + dn[j]
    return (max(abs(h), abs(v)) > thr * r[j]) & pr[j]


@njit(cache=True, nogil=True, error_model="numpy")
def tof_edge_mask(iz, thr, present, edge):
    """Edge pixels: max(|h2|, |v2|) > thr * 1/Z where there is a return; h2, v2: the horizontal
    and vertical second differences of 1/Z, computed here as ``cv2.filter2D`` with [1, -2, 1] and
    BORDER_REPLICATE computes them: ``(left + -2 centre) + right`` gives cv2's bits (checked on DTTD
    frames and random arrays over six decades; ``scripts/bench_sensor.py --check`` compares the whole
    ToF output with the numpy formulation, which calls cv2). Returns their count. C-contiguous
    arrays; one vectorised loop per row."""
    H, W = iz.shape
    c = 0
    for i in range(H):
        r, u, dn, er = iz[i], iz[max(i - 1, 0)], iz[min(i + 1, H - 1)], edge[i]
        pr = present[i]
        er[0] = _edge_px(r, u, dn, pr, 0, 0, min(1, W - 1), thr)
        for j in range(1, W - 1):
            er[j] = _edge_px(r, u, dn, pr, j - 1, j, j + 1, thr)
        if W > 1:
            er[W - 1] = _edge_px(r, u, dn, pr, W - 2, W - 1, W - 1, thr)
        for j in range(W):
            c += er[j]
    return c


@njit(cache=True, nogil=True, inline="always")
def _div_px(xr, yu, yd, okr, jl, j, jr):
    """One pixel of :func:`tof_divergence` (columns jl, j, jr clamped to the row)."""
    h = np.float32(0.5)
    m = np.float32(-0.5)
    z = np.float32(0.0)
    return (((z + m * xr[jl]) + h * xr[jr]) + ((z + m * yu[j]) + h * yd[j])) * np.float32(okr[j])


_NB_DR = np.array([0, 0, 1, -1, 1, -1, 1, -1], np.int64)     # the 8-neighbours in _mix_edge_pixels' order
_NB_DC = np.array([1, -1, 0, 0, 1, -1, -1, 1], np.int64)


@njit(cache=True, nogil=True, error_model="numpy")
def tof_mix_edges(e, Z, d, S, f, phase_mix, d_out, gapm, de):
    """The sparse edge step of ``synth.sensors.tof._mix_edge_pixels`` at the flat indices ``e``
    (unique): each pixel's most different 8-neighbour (signed gap, first of the largest in the
    order right, left, down, up, down-right, up-left, down-left, up-right; nothing behind: an
    infinite gap), its footprint mix with share ``f`` (drawn by the caller) written into ``S``
    and (``phase_mix``) the mixed depth into ``d_out``; per edge pixel the gap |best| (0 when
    nothing is behind) into ``gapm`` and its radial distance into ``de``. The same float32
    operations in the same order as the numpy version (the drop probability's exp and pow stay
    in numpy: its vectorised transcendental functions are not libm's)."""
    H, W = Z.shape
    zf = Z.reshape(H * W)
    d1 = d.reshape(H * W)
    S1 = S.reshape(H * W)
    do1 = d_out.reshape(H * W)
    inf = np.float32(np.inf)
    zero = np.float32(0.0)
    one = np.float32(1.0)
    tiny = np.float32(1e-12)
    for q in range(e.shape[0]):
        idx = e[q]
        r = idx // W
        c = idx - r * W
        z0 = zf[idx]
        best = zero
        for k in range(8):
            dr = _NB_DR[k]
            dc = _NB_DC[k]
            rr = min(max(r + dr, 0), H - 1)
            cc = min(max(c + dc, 0), W - 1)
            zn = zf[rr * W + cc]
            gap = (zn - z0) if zn > 0 else inf
            if abs(gap) > abs(best):
                best = gap
        empty = not np.isfinite(best)
        dq = d1[idx]
        Sq = S1[idx]
        ratio = one if empty else (z0 + best) / z0
        A_o = zero if empty else Sq / (ratio * ratio)
        fq = f[q]
        g = one - fq
        if phase_mix:
            d_other = dq * ratio
            w = (g * A_o) / ((fq * Sq + g * A_o) + tiny)
            do1[idx] = dq + w * (d_other - dq)
        S1[idx] = fq * Sq + g * A_o
        gapm[q] = zero if empty else abs(best)
        de[q] = dq


@njit(cache=True, nogil=True, inline="always")
def _ok_px(vp, ve, jl, j, jr, one):
    """One pixel of :func:`tof_divergence`'s mask (columns jl, j, jr clamped to the row)."""
    return ((vp[jl] & vp[j]) & vp[jr]) & (((ve[jl] | ve[j]) | ve[jr]) ^ one)


@njit(cache=True, nogil=True, error_model="numpy")
def tof_divergence(nx, ny, present, edge, have_edge, div):
    """The divergence of the normals for the multipath measure (``synth.sensors.tof._concavity``)
    times its mask ``ok``: what ``cv2.filter2D`` with [-0.5, 0, 0.5] along x on nx plus along y
    on ny (BORDER_REPLICATE), then ``*= ok`` computes, with cv2's bits (its sum is
    ``(0 + -0.5 left) + 0.5 right``; checked on DTTD frames and random arrays with signed zeros and
    subnormals - with non-finite normals only NaN payloads may differ; ``scripts/bench_sensor.py
    --check`` compares the whole ToF output with the numpy formulation, which calls cv2).
    ``ok`` is made here too: ``present`` eroded by 3x3 and, with ``have_edge``, not ``edge``
    dilated by 3x3, as ``cv2.erode`` / ``cv2.dilate`` with their default border (pixels outside
    the image ignored) give it; a clamped row or column index repeats an image pixel, which the
    3x3 AND / OR ignores just as cv2 ignores the outside. C-contiguous arrays; vectorised loops
    per row."""
    H, W = nx.shape
    vp = np.empty(W, np.uint8)      # the column's 3 rows ANDed (present) / ORed (edge), 0/1
    ve = np.zeros(W, np.uint8)
    okr = np.empty(W, np.uint8)
    one = np.uint8(1)
    for i in range(H):
        pu, pc, pd = present[max(i - 1, 0)], present[i], present[min(i + 1, H - 1)]
        for j in range(W):
            vp[j] = (np.uint8(pu[j]) & np.uint8(pc[j])) & np.uint8(pd[j])
        if have_edge:
            eu, ec, ed = edge[max(i - 1, 0)], edge[i], edge[min(i + 1, H - 1)]
            for j in range(W):
                ve[j] = (np.uint8(eu[j]) | np.uint8(ec[j])) | np.uint8(ed[j])
        okr[0] = _ok_px(vp, ve, 0, 0, min(1, W - 1), one)
        for j in range(1, W - 1):
            okr[j] = _ok_px(vp, ve, j - 1, j, j + 1, one)
        if W > 1:
            okr[W - 1] = _ok_px(vp, ve, W - 2, W - 1, W - 1, one)
        xr, yu, yd, dr = nx[i], ny[max(i - 1, 0)], ny[min(i + 1, H - 1)], div[i]
        dr[0] = _div_px(xr, yu, yd, okr, 0, 0, min(1, W - 1))
        for j in range(1, W - 1):
            dr[j] = _div_px(xr, yu, yd, okr, j - 1, j, j + 1)
        if W > 1:
            dr[W - 1] = _div_px(xr, yu, yd, okr, W - 2, W - 1, W - 1)
