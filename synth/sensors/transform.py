"""Depth image -> colour camera, the way the Azure Kinect SDK computes "transformed depth".

Every depth pixel is unprojected with the depth camera's model (precomputed undistorted rays),
moved into the colour camera with the depth -> colour extrinsics and projected with the colour
camera's model *including its lens distortion*. Each 2x2 block of depth pixels becomes a quad
of two triangles rasterised into the colour image with barycentric (screen-space linear)
interpolation of colour-camera Z and a z-buffer keeping the nearest surface. Quads with two or
more invalid corners are dropped; a quad with exactly one invalid corner keeps the triangle of
its three valid corners. There is no discontinuity test, so across valid edges triangles
stretch, exactly like the SDK.

With the frame's clean colour-camera depth (``CleanFrame.depth``: the colour render's, already
distorted into the colour image - what :meth:`AzureKinect.process` passes) the default path is a
hybrid with the same result (:mod:`_gather`, numba): every colour pixel looks up where its own
surface point lies in the depth image (its undistorted ray precomputed in the depth frame, the
depth lens applied in compiled code) and interpolates the SDK's triangle there (abc or bdc,
barycentric in depth-pixel space, to first order moved to where the colour ray meets the
measured surface), kept when it agrees with the clean point within ``tol_abs + tol_rel * Z``
(else the colour camera's surface is hidden from the depth camera). Blocks with an invalid
corner, across a depth step (max - min of the corners > ``smooth_rel`` x min) or within
``see_through_px`` of an invalid pixel on the side the colour camera looks past it are
rasterised as below and composited by the z-buffer rule. On rendered DTTD frames it matches the
forward transform on >= 99.97 % of the valid masks and within 0.5 mm on >= 99.94 % of the pixels
valid in both (tests/test_sensor_transform_gather.py). ``force_forward`` (or no clean depth, or no
depth camera model) rasterises every block: the reference.

The forward path rasterises in compiled code (`_quad_raster`, numba): fixed-point (1/256 px)
exact-integer edge functions with the same tie rule as the GPU, ~15-19 ms per 1280x720 frame on
one core. The reference path (``force_gl``, or when numba is missing) is one OpenGL draw
(moderngl; the raster backend's context when there is one, else a private headless context;
either is set up on the first draw, so the compiled path creates no GL objects) of a triangle
list built per frame from the validity mask with four precomputed index tables; the two agree
pixel for pixel. The distortion is applied through a cached pinhole -> distorted lookup table
sampled bilinearly, which matches the exact model to well below 0.01 px.
"""

from __future__ import annotations

import os

import cv2
import numpy as np

from synth import camera as _camera
from synth.sensors import table_cache
from synth.sensors.base import depth_to_mm
from synth.camera import CameraModel, flat_blocks, normalised_rows, render_setup, row_blocks, undistorted_grid

VERT = """
#version 330
uniform vec2 size;
uniform float zfar;
in vec3 in_v;            // colour pixel u, v (distorted), colour-camera Z (m)
out float v_z;
void main() {
    v_z = in_v.z;
    gl_Position = vec4((in_v.x + 0.5) / size.x * 2.0 - 1.0, (in_v.y + 0.5) / size.y * 2.0 - 1.0,
                       in_v.z / zfar * 2.0 - 1.0, 1.0);
}
"""

FRAG = """
#version 330
in float v_z;
out float f_z;
void main() { f_z = v_z; }
"""

_SOURCES = (__file__, _camera.__file__)   # the code that computes the cached tables
LUT_MARGIN = 24   # pinhole pixels beyond the colour image's cover where the lookup table still holds


class _DistortLUT:
    """Pinhole pixel coordinates (of ``cam.render_camera()`` extended) -> distorted pixel coordinates."""

    def __init__(self, cam: CameraModel):
        pin = cam.render_camera()
        m = LUT_MARGIN
        self.fx, self.fy = pin.fx, pin.fy
        self.cx, self.cy = pin.cx + m, pin.cy + m
        w, h = pin.width + 2 * m, pin.height + 2 * m
        self.map = table_cache.cached("distort_lut", (cam, m), _SOURCES, lambda: {"map": self._table(cam, w, h)})["map"]
        self.size = (w, h)

    def _table(self, cam: CameraModel, w: int, h: int) -> np.ndarray:
        # in row blocks straight into the float32 table (no full-size float64 planes)
        out = np.empty((h, w, 2), np.float32)
        for s in row_blocks(h, w):
            xd, yd = cam.distort_normalized(*normalised_rows(w, h, self.fx, self.fy, self.cx, self.cy, s))
            out[s, :, 0] = cam.fx * xd + cam.cx
            out[s, :, 1] = cam.fy * yd + cam.cy
        return out

    def __call__(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Normalised pinhole coordinates (2-D arrays) -> (H, W, 2) distorted pixels, NaN outside."""
        mx = (x * self.fx + self.cx).astype(np.float32)
        my = (y * self.fy + self.cy).astype(np.float32)
        return cv2.remap(self.map, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                         borderValue=(np.nan, np.nan, np.nan, np.nan))


_LUTS: dict[CameraModel, _DistortLUT] = {}


_NO_MM = np.zeros((1, 1), np.uint16)      # the gather's millimetre output when only metres are asked for


def _own_context():
    """A private headless context for backends without a moderngl one (pyrender makes its own
    context current before each render; Blender has none)."""
    import moderngl
    os.environ.setdefault("EGL_PLATFORM", "surfaceless")
    return moderngl.create_context(standalone=True, backend="egl")


try:  # compiled rasterisation: ~10x faster than llvmpipe's triangle set-up for ~700k tiny triangles
    from synth.sensors import _gather
    from synth.sensors import _quad_raster as _compiled
except ImportError:  # pragma: no cover - numba is a pinned dependency
    _compiled = _gather = None


class DepthToColour:
    """Transforms depth images of one depth camera into one colour camera (both fixed)."""

    force_gl = False      # True: always the OpenGL path (kept as the reference implementation)
    force_forward = False  # True: rasterise every block even when the clean colour depth is given
    smooth_rel = np.float32(0.03)  # a block is gathered when max - min of its corners' depth <= this x min
    tol_abs = 0.015       # a gathered value needs the measured depth-camera Z within
    tol_rel = 0.01        # tol_abs + tol_rel x Z (m) of the clean point's
    see_through_px = 8    # blocks this close (depth px) to an invalid pixel, on the side the colour camera looks
                          # past it, are rasterised: they can show through an invalid surface the colour camera sees

    def __init__(self, rays: np.ndarray, R_colour_depth: np.ndarray, t_colour_depth: np.ndarray,
                 colour: CameraModel, ctx=None, zfar: float = 30.0, depth_camera: CameraModel | None = None):
        """``rays``: (H, W, 3) float32 depth-camera rays (x, y, 1) with Z = 1 (undistorted);
        ``depth_camera``: the model whose pixel centres those rays are (needed by the gather path:
        without it every block is rasterised)."""
        self.h, self.w = rays.shape[:2]
        self.colour = colour
        self.zfar = zfar
        if depth_camera is not None and (depth_camera.height, depth_camera.width) != (self.h, self.w):
            raise ValueError(f"depth camera {depth_camera.width}x{depth_camera.height} does not match the rays "
                             f"{self.w}x{self.h}")
        self.depth_camera = depth_camera
        self._g = None           # the gather path's per-colour-pixel constants and scratch (first use)
        self.last = {}           # the last gather call's block and pixel counts
        self._zb = None          # the gather's z-buffer when only millimetres are asked for (kept zeroed)
        self._zb_clean = False
        self.R = R = np.asarray(R_colour_depth, np.float64)
        self.t = np.asarray(t_colour_depth, np.float64).astype(np.float32)
        # the rays rotated into the colour frame, in blocks (the same float64 product, no full-size copies)
        flat = rays.reshape(-1, 3)
        self.rr = [np.empty((self.h, self.w), np.float32) for _ in range(3)]
        rr_flat = [a.reshape(-1) for a in self.rr]
        for s in flat_blocks(len(flat)):
            rr = flat[s].astype(np.float64) @ R.T
            for i in range(3):
                rr_flat[i][s] = rr[:, i]
        if colour.is_pinhole:
            self.lut = None
        else:
            if colour not in _LUTS:
                _LUTS[colour] = _DistortLUT(colour)
            self.lut = _LUTS[colour]
        self._own = ctx is None
        self.ctx = ctx           # the OpenGL path's context; a private one is made on its first use
        self._gl = False         # its program and buffers: set up on the OpenGL path's first draw only

    def _current(self):
        """A private context is made current before every use (moderngl issues calls to whatever
        context is current); a shared one (the raster backend's) already is. The GL objects are
        created here on first use: the compiled path never needs them."""
        if self.ctx is None:
            self.ctx = _own_context()
        if self._own:
            self.ctx.__enter__()
        if not self._gl:
            self._gl_setup()
            self._gl = True

    def _gl_setup(self):
        ctx = self.ctx
        W, H = self.colour.width, self.colour.height
        self.prog = ctx.program(vertex_shader=VERT, fragment_shader=FRAG)
        self.prog["size"].value = (float(W), float(H))
        self.prog["zfar"].value = self.zfar
        n = self.h * self.w
        self.vbo = ctx.buffer(reserve=n * 12)
        self.ibo = ctx.buffer(reserve=(self.h - 1) * (self.w - 1) * 2 * 12)
        self.vao = ctx.vertex_array(self.prog, [(self.vbo, "3f", "in_v")], index_buffer=self.ibo,
                                    index_element_size=4)
        self.tex = ctx.texture((W, H), 1, dtype="f4")
        self.zb = ctx.depth_renderbuffer((W, H))
        self.fbo = ctx.framebuffer(color_attachments=[self.tex], depth_attachment=self.zb)

    def vertices(self, depth_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(H*W, 3) float32 colour (u, v, Z) per depth pixel and its validity (H, W)."""
        z = depth_m.astype(np.float32, copy=False)
        X = z * self.rr[0] + self.t[0]
        Y = z * self.rr[1] + self.t[1]
        Z = z * self.rr[2] + self.t[2]
        valid = (z > 0) & (Z > 1e-3)
        iz = np.where(valid, 1.0 / np.where(valid, Z, 1.0), 0.0).astype(np.float32)
        x, y = X * iz, Y * iz
        out = np.empty((self.h, self.w, 3), np.float32)
        if self.lut is None:
            c = self.colour
            out[..., 0] = c.fx * x + c.cx
            out[..., 1] = c.fy * y + c.cy
        else:
            out[..., :2] = self.lut(x, y)
            valid &= ~np.isnan(out[..., 0])
        out[..., 2] = Z
        # cull vertices well outside the colour image (a quad is ~1.5 px: 3 px keeps every quad
        # that can cover an image pixel; stretched triangles reaching in from far outside are lost)
        m = 3.0
        W, H = self.colour.width, self.colour.height
        valid &= (out[..., 0] > -m) & (out[..., 0] < W - 1 + m) & (out[..., 1] > -m) & (out[..., 1] < H - 1 + m)
        return out.reshape(-1, 3), valid

    def triangles(self, valid: np.ndarray) -> np.ndarray:
        """(n, 3) uint32 vertex indices: per 2x2 block (a b / c d) abc + bdc when all four are
        valid; with one invalid corner the triangle of the other three; else nothing."""
        W = self.w
        a, b = valid[:-1, :-1], valid[:-1, 1:]
        c, d = valid[1:, :-1], valid[1:, 1:]
        ab = a & b
        dc = d & c
        all4 = ab & dc
        three = ((ab & (c | d)) | (dc & (a | b))) & ~all4     # exactly one invalid corner
        out = []
        q = np.flatnonzero(all4).astype(np.uint32)
        ia = q + q // np.uint32(W - 1)                        # block index -> index of corner a
        t = np.empty((2 * len(q), 3), np.uint32)
        t[0::2, 0], t[0::2, 1], t[0::2, 2] = ia, ia + 1, ia + W                 # abc
        t[1::2, 0], t[1::2, 1], t[1::2, 2] = ia + 1, ia + W + 1, ia + W         # bdc
        out.append(t)
        if three.any():
            q = np.flatnonzero(three).astype(np.uint32)
            ia = q + q // np.uint32(W - 1)
            A, B, C, D = (m.ravel()[q] for m in (a, b, c, d))
            for m, tri in ((~D, (ia, ia + 1, ia + W)), (~A, (ia + 1, ia + W + 1, ia + W)),
                           (~B, (ia, ia + W + 1, ia + W)), (~C, (ia, ia + 1, ia + W + 1))):
                if m.any():
                    out.append(np.stack([x[m] for x in tri], -1))
        return np.concatenate(out) if len(out) > 1 else out[0]

    def __call__(self, depth_m: np.ndarray, clean_depth: np.ndarray | None = None, *, mm: bool = False) -> np.ndarray:
        """Depth-camera Z (metres, 0 = invalid) -> colour-camera Z (metres, 0 = no depth).
        ``clean_depth``: the frame's clean colour-camera Z (the colour render's, distorted into the
        colour image; 0 = nothing): with it (and the depth camera model) smooth blocks are gathered;
        without it every block is rasterised. ``mm``: return uint16 millimetres instead
        (:func:`~synth.sensors.base.depth_to_mm` of the metres; the gather writes them row by row)."""
        if _compiled is not None and not self.force_gl:
            if clean_depth is not None and self.depth_camera is not None and not self.force_forward:
                return self._gathered(depth_m, clean_depth, mm)
            z = self._compiled(depth_m)
        else:
            verts, valid = self.vertices(depth_m)
            z = self._draw(verts, self.triangles(valid))
        return depth_to_mm(z) if mm else z

    def _compiled(self, depth_m: np.ndarray) -> np.ndarray:
        """The same transformation as the OpenGL draw, rasterised by compiled code (numba)."""
        c = self.colour
        z = np.ascontiguousarray(depth_m, np.float32)
        lut, lfx, lfy, lcx, lcy = self._lut_args()
        U, V, Z, valid = _compiled.project_depth(z, self.rr[0], self.rr[1], self.rr[2], self.t, lut, lfx, lfy,
                                                 lcx, lcy, c.fx, c.fy, c.cx, c.cy, self.lut is not None,
                                                 c.height, c.width, 3.0)
        return _compiled.raster_blocks(U, V, Z, valid, c.height, c.width)

    def _lut_args(self):
        if self.lut is None:
            return np.zeros((2, 2, 2), np.float32), 1.0, 1.0, 0.0, 0.0
        return self.lut.map, self.lut.fx, self.lut.fy, self.lut.cx, self.lut.cy

    def _gather_setup(self):
        """Per colour pixel, everything that does not depend on depth: its undistorted ray rotated
        into the depth frame (a colour-frame point Z * ray is Z * q - s there); the depth lens;
        per-frame scratch."""
        c, dc = self.colour, self.depth_camera
        key = (c, dc, self.R.tolist(), self.t.tolist(), self.tol_abs, self.tol_rel, self.h, self.w)
        t = table_cache.cached("gather", key, _SOURCES, self._gather_tables)
        h, w = self.h, self.w
        f32 = np.float32
        scratch = (np.empty((h, w), f32), np.empty((h, w), f32),   # D, G
                   np.empty((h, w), np.int8), np.empty((h - 1, w - 1), np.int8),        # near, flags
                   np.zeros((h, w), np.int32), np.zeros((h, w), np.int32), np.zeros((h, w), np.bool_),  # U, V, valid
                   np.empty((h - 1) * (w - 1), np.int32), np.zeros((7, c.width), f32))  # blocks, row
        self._g = ((t["q0"], t["q1"], t["q2"], t["j0"], t["j1"]), t["consts"], scratch)

    def _gather_tables(self) -> dict[str, np.ndarray]:
        c, dc = self.colour, self.depth_camera
        n = c.width * c.height
        Rt = self.R.T.astype(np.float32)
        q = tuple(np.empty((c.height, c.width), np.float32) for _ in range(3))
        # d(depth position)/d(colour Z) along each colour ray, x colour Z^2 (about constant along the
        # ray): central difference of the exact projection at 1 m. In blocks of pixels (the float64
        # Jacobian is kept whole: its scale is its maximum)
        s_ = self.R.T @ self.t.astype(np.float64)
        j = [np.empty(n), np.empty(n)]
        qf = [a.reshape(-1) for a in q]
        if c.is_pinhole:
            xs, ys = (a.reshape(-1) for a in undistorted_grid(c))
        else:                                    # undistorted_grid(c), a block at a time
            pin, mx, my = render_setup(c)
            mx, my = mx.reshape(-1), my.reshape(-1)
        for s in flat_blocks(n):
            if c.is_pinhole:
                x, y = xs[s], ys[s]
            else:
                x = (mx[s] - np.float32(pin.cx)) / np.float32(pin.fx)
                y = (my[s] - np.float32(pin.cy)) / np.float32(pin.fy)
            for k in range(3):
                qf[k][s] = Rt[k, 0] * x + Rt[k, 1] * y + Rt[k, 2]
            pos = []
            for zc in (1.0 - 1e-3, 1.0 + 1e-3):
                P = [zc * qf[k][s].astype(np.float64) - s_[k] for k in range(3)]
                xd, yd = dc.distort_normalized(P[0] / P[2], P[1] / P[2])
                pos.append((dc.fx * xd, dc.fy * yd))
            for k in range(2):
                j[k][s] = (pos[1][k] - pos[0][k]) / 2e-3
        jscale = max(float(np.abs(j[0]).max()), float(np.abs(j[1]).max()), 1e-6) / 32000   # int16 fixed point
        j16 = tuple(np.empty((c.height, c.width), np.int16) for _ in range(2))
        for k in range(2):
            for s in flat_blocks(n):
                j16[k].reshape(-1)[s] = np.rint(j[k][s] / jscale)
        consts = np.concatenate([self.R.T @ self.t.astype(np.float64), dc._dist8(), [dc.fx, dc.fy, dc.cx, dc.cy],
                                 [self.tol_abs, self.tol_rel, self.h, self.w, jscale]]).astype(np.float32)
        return {"q0": q[0], "q1": q[1], "q2": q[2], "j0": j16[0], "j1": j16[1], "consts": consts}

    def _gathered(self, depth_m: np.ndarray, clean_depth: np.ndarray, mm: bool = False) -> np.ndarray:
        """The hybrid path (:mod:`synth.sensors._gather`): smooth blocks gathered per colour pixel
        from the clean colour depth, every other block rasterised; nearest wins."""
        c = self.colour
        if clean_depth.shape != (c.height, c.width):
            raise ValueError(f"clean depth {clean_depth.shape} is not the colour image's {(c.height, c.width)}")
        if self._g is None:
            self._gather_setup()
        q, consts, (D, G, near, flags, U, V, valid, blocks, row) = self._g
        z = np.ascontiguousarray(depth_m, np.float32)
        if mm:      # the z-buffer is scratch: the gather leaves it zeroed (reset here after an interruption)
            if self._zb is None:
                self._zb = np.zeros((c.height, c.width), np.float32)
            elif not self._zb_clean:
                self._zb.fill(0.0)
            zb = self._zb
            self._zb_clean = False
        else:
            zb = np.zeros((c.height, c.width), np.float32)
        nb = _gather.prepare(z, self.rr[0], self.rr[1], self.rr[2], self.t, *self._lut_args(), c.fx, c.fy, c.cx,
                             c.cy, self.lut is not None, c.height, c.width, 3.0, self.smooth_rel,
                             self.see_through_px, self.t[0] < 0, D, G, near, flags, U, V, valid, blocks, zb)
        out = np.empty((c.height, c.width), np.uint16) if mm else _NO_MM
        _gather.gather(np.ascontiguousarray(clean_depth, np.float32), *q, consts, G.reshape(-1), zb, row, out, mm)
        if mm:
            self._zb_clean = True
        self.last = {"rasterised_blocks": int(nb)}
        return out if mm else zb

    def _draw(self, verts, tris) -> np.ndarray:
        import moderngl
        self._current()
        ctx = self.ctx
        self.vbo.write(verts.tobytes())          # invalid (NaN) vertices are never referenced
        if len(tris):
            self.ibo.write(tris.tobytes())
        self.fbo.use()
        W, H = self.colour.width, self.colour.height
        ctx.viewport = (0, 0, W, H)
        self.fbo.clear(0.0, 0.0, 0.0, 0.0, depth=1.0)
        ctx.enable(moderngl.DEPTH_TEST)
        ctx.disable(moderngl.CULL_FACE)
        ctx.depth_func = "<"
        if len(tris):
            self.vao.render(moderngl.TRIANGLES, vertices=len(tris) * 3)
        return np.frombuffer(self.tex.read(), np.float32).reshape(H, W)

    def release(self):
        if not self._gl:
            if self._own and self.ctx is not None:
                self.ctx.release()
            return
        self._current()
        for o in (self.vao, self.vbo, self.ibo, self.fbo, self.tex, self.zb, self.prog):
            o.release()
        self._gl = False
        if self._own:
            self.ctx.release()
