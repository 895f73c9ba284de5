"""Depth image -> colour camera, the way the Azure Kinect SDK computes "transformed depth".

Every depth pixel is unprojected with the depth camera's model (precomputed undistorted rays),
moved into the colour camera with the depth -> colour extrinsics and projected with the colour
camera's model *including its lens distortion*. Each 2x2 block of depth pixels becomes a quad
of two triangles rasterised into the colour image with barycentric (screen-space linear)
interpolation of colour-camera Z and a z-buffer keeping the nearest surface. Quads with two or
more invalid corners are dropped; a quad with exactly one invalid corner keeps the triangle of
its three valid corners. There is no discontinuity test, so across valid edges triangles
stretch, exactly like the SDK.

The default path rasterises in compiled code (`_quad_raster`, numba): fixed-point (1/256 px)
exact-integer edge functions with the same tie rule as the GPU, ~15 ms per 1280x720 frame on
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

from synth.sensors.camera import CameraModel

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

LUT_MARGIN = 24   # pinhole pixels beyond the colour image's cover where the lookup table still holds


class _DistortLUT:
    """Pinhole pixel coordinates (of ``cam.render_camera()`` extended) -> distorted pixel coordinates."""

    def __init__(self, cam: CameraModel):
        pin = cam.render_camera()
        m = LUT_MARGIN
        self.fx, self.fy = pin.fx, pin.fy
        self.cx, self.cy = pin.cx + m, pin.cy + m
        w, h = pin.width + 2 * m, pin.height + 2 * m
        u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
        xd, yd = cam.distort_normalized((u - self.cx) / self.fx, (v - self.cy) / self.fy)
        self.map = np.dstack([cam.fx * xd + cam.cx, cam.fy * yd + cam.cy]).astype(np.float32)
        self.size = (w, h)

    def __call__(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Normalised pinhole coordinates (2-D arrays) -> (H, W, 2) distorted pixels, NaN outside."""
        mx = (x * self.fx + self.cx).astype(np.float32)
        my = (y * self.fy + self.cy).astype(np.float32)
        return cv2.remap(self.map, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                         borderValue=(np.nan, np.nan, np.nan, np.nan))


_LUTS: dict[CameraModel, _DistortLUT] = {}


def _own_context():
    """A private headless context for backends without a moderngl one (pyrender makes its own
    context current before each render; Blender has none)."""
    import moderngl
    os.environ.setdefault("EGL_PLATFORM", "surfaceless")
    return moderngl.create_context(standalone=True, backend="egl")


try:  # compiled rasterisation: ~10x faster than llvmpipe's triangle set-up for ~700k tiny triangles
    from synth.sensors import _quad_raster as _compiled
except ImportError:  # pragma: no cover - numba is a pinned dependency
    _compiled = None


class DepthToColour:
    """Transforms depth images of one depth camera into one colour camera (both fixed)."""

    force_gl = False      # True: always the OpenGL path (kept as the reference implementation)

    def __init__(self, rays: np.ndarray, R_colour_depth: np.ndarray, t_colour_depth: np.ndarray,
                 colour: CameraModel, ctx=None, zfar: float = 30.0):
        """``rays``: (H, W, 3) float32 depth-camera rays (x, y, 1) with Z = 1 (undistorted)."""
        self.h, self.w = rays.shape[:2]
        self.colour = colour
        self.zfar = zfar
        R = np.asarray(R_colour_depth, np.float64)
        self.t = np.asarray(t_colour_depth, np.float64).astype(np.float32)
        rr = rays.reshape(-1, 3).astype(np.float64) @ R.T
        self.rr = [np.ascontiguousarray(rr[:, i].reshape(self.h, self.w), np.float32) for i in range(3)]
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

    def __call__(self, depth_m: np.ndarray) -> np.ndarray:
        """Depth-camera Z (metres, 0 = invalid) -> colour-camera Z (metres, 0 = no depth)."""
        if _compiled is not None and not self.force_gl:
            return self._compiled(depth_m)
        verts, valid = self.vertices(depth_m)
        tris = self.triangles(valid)
        return self._draw(verts, tris)

    def _compiled(self, depth_m: np.ndarray) -> np.ndarray:
        """The same transformation as the OpenGL draw, rasterised by compiled code (numba)."""
        c = self.colour
        z = np.ascontiguousarray(depth_m, np.float32)
        if self.lut is None:
            lut, lfx, lfy, lcx, lcy = np.zeros((2, 2, 2), np.float32), 1.0, 1.0, 0.0, 0.0
        else:
            lut, lfx, lfy, lcx, lcy = self.lut.map, self.lut.fx, self.lut.fy, self.lut.cx, self.lut.cy
        U, V, Z, valid = _compiled.project_depth(z, self.rr[0], self.rr[1], self.rr[2], self.t, lut, lfx, lfy,
                                                 lcx, lcy, c.fx, c.fy, c.cx, c.cy, self.lut is not None,
                                                 c.height, c.width, 3.0)
        return _compiled.raster_blocks(U, V, Z, valid, c.height, c.width)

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
