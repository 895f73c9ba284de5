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


@njit(cache=True, nogil=True)
def rgb_noise(rgb, lut, sig_lut, pool, off, sign, out):
    """out = clip(lut[rgb] + sig_lut[lut[rgb]] * pool[off:] * sign + 0.5, 0, 255) as uint8:
    the colour pipeline's exposure / white-balance table, then shot + read noise from the
    tabulated standard deviation (``synth.sensors.rgb.apply_rgb``). C-contiguous (H, W, 3)."""
    H, W, C = rgb.shape
    n = H * W
    f = rgb.reshape(n, C)
    o = out.reshape(n, C)
    half = np.float32(0.5)
    lo = np.float32(0.0)
    hi = np.float32(255.0)
    for q in range(n):
        k = off + q * C
        for c in range(C):
            v = lut[f[q, c], c]
            x = np.float32(v) + sig_lut[v] * (pool[k + c] * sign)
            x = x + half
            o[q, c] = np.uint8(min(max(x, lo), hi))
    return out


@njit(cache=True, nogil=True)
def depth_mm(z, out):
    """Metres -> uint16 millimetres, rounded (``synth.sensors.base.depth_to_mm``): 0 stays 0,
    beyond 65.535 m or not finite becomes 0."""
    H, W = z.shape
    k = np.float32(1000.0)
    for i in range(H):
        for j in range(W):
            m = np.rint(z[i, j] * k)
            if m <= 65535 and np.isfinite(m):
                out[i, j] = np.uint16(np.int32(m) & 0xFFFF)   # negatives wrap as numpy's cast does
            else:
                out[i, j] = np.uint16(0)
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


@njit(cache=True, nogil=True)
def tof_signal(Z, normals, refl, mask, ray_norm, ux, uy, uz, sgeom, present, d, iz, S, nx, ny):
    """Time of flight, first pass (``synth.sensors.tof.simulate_tof``): presence, radial
    distance, 1/Z and the returned signal S = refl |cos i| / Z^2 x gain cos^2(ray) vignetting;
    the normals' x and y as contiguous planes for the multipath filters."""
    H, W = Z.shape
    eps = np.float32(1e-6)
    one = np.float32(1.0)
    for i in range(H):
        for j in range(W):
            z = Z[i, j]
            p = z > 0 and mask[i, j]
            present[i, j] = p
            d[i, j] = z * ray_norm[i, j]
            a = normals[i, j, 0]
            b = normals[i, j, 1]
            c = normals[i, j, 2]
            nx[i, j] = a
            ny[i, j] = b
            cosi = a * ux[i, j]
            cosi = cosi + b * uy[i, j]
            cosi = cosi + c * uz[i, j]
            cosi = abs(cosi)
            v = one / max(z, eps)
            v = v * (one if p else np.float32(0.0))
            iz[i, j] = v
            s = refl[i, j] * cosi
            s = s * v
            s = s * v
            S[i, j] = s * sgeom[i, j]


@njit(cache=True, nogil=True)
def tof_shadow(x, iz, baseline, tol, present, S, shadow):
    """The illuminator shadow (``synth.sensors.tof.illuminator_shadow``) along each row, masked by
    presence; the signal of shadowed pixels set to 0. Returns the number of shadowed pixels."""
    H, W = iz.shape
    b = np.float32(baseline)
    n = 0
    for i in range(H):
        if baseline > 0:            # occluders to the right: running minimum from the right
            m = np.float32(np.inf)
            for j in range(W - 1, -1, -1):
                q = x[i, j] - b * iz[i, j]
                s = m < q - tol and present[i, j]
                shadow[i, j] = s
                if s:
                    S[i, j] = 0
                    n += 1
                if q < m:
                    m = q
        else:
            m = np.float32(-np.inf)
            for j in range(W):
                q = x[i, j] - b * iz[i, j]
                s = m > q + tol and present[i, j]
                shadow[i, j] = s
                if s:
                    S[i, j] = 0
                    n += 1
                if q > m:
                    m = q
    return n


@njit(cache=True, nogil=True)
def tof_measure(S, d, d_out, cos_ray, present, shadow, have_shadow, bias0, wiggle, sinw, have_wiggle, mp_bias, conc,
                conc_k, big, big_k, have_big, have_mp, mp_invalid, cn, corr_norm, have_corr, pool, off, sign, n_px, amb, amp_noise, temporal,
                expo_half, k_ref, k_mm, thr, have_thr, thr0, saturation, min_range, max_range, have_max, out, amp, counts):
    """Time of flight, last pass: measured amplitude (amplitude noise), temporal depth noise on
    the systematic error (offset, wiggling, multipath), the soft per-pixel validity threshold,
    saturation and range, quantisation to mm; ``counts``: present, low signal (outside the
    shadow), saturated, range, multipath. Same float32 operations as the numpy formulation."""
    H, W = S.shape
    eps = np.float32(1e-6)
    k = 0
    milli = np.float32(1e-3)
    thousand = np.float32(1000.0)
    for i in range(H):
        for j in range(W):
            s = S[i, j]
            SB = np.sqrt(s + amb)
            n1 = pool[off + n_px + k] * sign
            Sm = s + (amp_noise * SB) * n1
            amp[i, j] = Sm
            if have_wiggle:
                bias = bias0 + wiggle * sinw[i, j]
            else:
                bias = bias0
            mpv = False
            if have_mp:
                cv = conc[i, j] * conc_k              # the concavity: box filters scaled, min, clip to [0, 1]
                if have_big:
                    cv = min(cv, big[i, j] * big_k)
                cv = min(max(cv, np.float32(0.0)), np.float32(1.0))
                bias = bias + mp_bias * cv
                mpv = cv > mp_invalid
            if temporal:
                rel = SB / max(s, eps)
                if expo_half:
                    rel = np.sqrt(rel * k_ref)
                sigma = k_mm * rel
                if have_corr:
                    nz = (sign * cn[i, j]) * corr_norm
                else:
                    nz = pool[off + k] * sign
                err = bias + sigma * nz
            else:
                err = bias + np.float32(0.0)
            dd = d_out[i, j]
            zn = (dd + err * milli) * cos_ray[i, j]
            if have_thr:
                t = thr[i, j]
            else:
                t = thr0
            low = Sm < t
            sat = Sm > saturation
            p = present[i, j]
            dr = d[i, j]
            rb = dr < min_range
            if have_max:
                rb = rb or dr > max_range
            bad = (not p) or low or sat or rb or mpv
            v = np.rint(zn * thousand)
            if v < 0:
                v = np.float32(0.0)
            elif v > 65535:
                v = np.float32(65535.0)
            v = v * milli
            out[i, j] = np.float32(0.0) if bad else v
            if p:
                counts[0] += 1
                if low and not (have_shadow and shadow[i, j]):
                    counts[1] += 1
                if sat:
                    counts[2] += 1
                if rb:
                    counts[3] += 1
                if mpv:
                    counts[4] += 1
            k += 1


@njit(cache=True, nogil=True)
def tof_edge_mask(h2, v2, iz, thr, present, edge):
    """Edge pixels: max(|h2|, |v2|) > thr * 1/Z where there is a return (the second differences
    of 1/Z from cv2.filter2D). Returns their count."""
    H, W = iz.shape
    n = 0
    for i in range(H):
        for j in range(W):
            e = max(abs(h2[i, j]), abs(v2[i, j])) > thr * iz[i, j] and present[i, j]
            edge[i, j] = e
            if e:
                n += 1
    return n
