"""The fast path: a lean single-pass rasteriser (moderngl over EGL).

One draw pass writes three render targets at once - textured, lit colour (Lambert plus a
Blinn-Phong highlight, linear-light shading, sRGB out), camera Z in metres (float32) and the
instance id (uint16) - so ids and depth come from the same rasterisation as the colour, never
from a threshold. An environment pass then fills only the empty pixels with the equirect map.
Amodal masks, when asked for, are one coverage-only draw per object, scissored to the object's
projected box. On a machine without a GPU this runs on Mesa's llvmpipe; with an NVIDIA GPU
and its EGL driver the same code runs on the GPU.

Light that the objects block (``render.shadows``, off by default: it costs): before the colour pass, one
orthographic depth map per light (up to MAX_LIGHTS) of the objects, looked up with
percentage-closer soft shadows whose penumbra grows with the light's angular size (Cycles' sun
angle, ``render.blender.sun_angle_deg``) and the blocker's distance; the table, floor and walls
receive shadows but cast none. Contact darkening (``render.ambient_occlusion``, on by default: cheap):
screen-space ambient occlusion from the Z target after the colour pass, applied to each pixel's
ambient share only (the colour pass writes that share into the colour target's alpha). Both are
colour-only: depth, ids, normals, IR and every depth-camera view are the same bytes with them on
or off. Image-based light (``render.ibl``, off by default): the ambient term of every surface is
the environment map's irradiance in the direction of its world normal, from 9 spherical-harmonic
terms of the map (:func:`environment_sh`, once per map; rotated per scene), normalised as Cycles
lights with the same map (a uniform map gives the old flat ambient). Against Cycles:
scripts/bench_photoreal.py, BENCHMARKS.md "Photorealism".

Per-vertex colours (:attr:`MeshData.vertex_colours`, a model without a texture): a vertex
attribute, sRGB-encoded, interpolated across the face like a texel's value and decoded the same
way (squared), so a vertex colour c shades exactly as a texel c; the per-ray depth views
(:mod:`synth.render.raycast`) read them baked into a texture
(:func:`synth.assets.mesh.vertex_colours_to_texture`).
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np

from synth.assets.images import environment_ldr, load_texture
from synth.assets.mesh import MeshData, load_mesh
from synth.geometry import invert
from synth.render.base import RenderOutput, check_passes, hue_matrix, object_bbox_pixels, opengl_projection
from synth.scene import COLOUR, DEFAULT_IR_CURVE, FrameScene, IRCurve, Pass
from synth.camera import CameraModel

MAX_LIGHTS = 4

VERT = """
#version 330
uniform mat4 M;          // object -> camera (OpenCV)
uniform mat4 P;
uniform vec2 uv_scale;
in vec3 in_pos; in vec3 in_nrm; in vec2 in_uv; in vec3 in_col;
out vec3 v_pos; out vec3 v_nrm; out vec2 v_uv; out vec3 v_col;
void main() {
    vec4 pc = M * vec4(in_pos, 1.0);
    v_pos = pc.xyz;
    v_nrm = mat3(M) * in_nrm;
    v_col = in_col;                 // sRGB-encoded vertex colour: interpolated like a texel's value
    v_uv = vec2(in_uv.x * uv_scale.x, 1.0 - in_uv.y * uv_scale.y);   // image row 0 = top (v = 1)
    gl_Position = P * pc;
}
"""

# What the colour and the depth-only programs share: the surface's uniforms and inputs, its
# visible colour, the normal facing the camera and the 850 nm reflectivity - one text spliced
# into both, so both compute them by the same statements ('precise': no contraction into fused
# multiply-adds, so the two programs' IR is bit-identical; test_passes_share_one_rasterisation).
SURFACE = """
uniform float ir_floor, ir_ceiling, ir_gamma;   // the view's visible-albedo -> 850 nm curve (synth.scene.IRCurve)
uniform sampler2D tex;
uniform bool use_tex;
uniform bool use_vcol;          // per-vertex colours (MeshData.vertex_colours), when no texture
uniform vec3 base_colour;
uniform uint obj_id;
uniform float value_scale;
uniform mat3 hue;
uniform float ir_reflectivity;
in vec3 v_pos; in vec3 v_nrm; in vec2 v_uv; in vec3 v_col;
vec3 surface_rgb() { return use_tex ? texture(tex, v_uv).rgb : (use_vcol ? v_col : base_colour); }
vec3 facing_normal() {
    vec3 n = normalize(v_nrm);
    if (dot(n, normalize(-v_pos)) < 0.0) n = -n;
    return n;
}
// 850 nm: the material's value, else the view's curve of the visible albedo
float reflectivity_850(vec3 tex_rgb) {
    precise float refl = ir_reflectivity;
    if (ir_reflectivity < 0.0) {
        precise vec3 a_ir = clamp(hue * tex_rgb * value_scale, 0.0, 1.0);
        a_ir = a_ir * a_ir;
        refl = ir_floor + (ir_ceiling - ir_floor) * pow(dot(a_ir, vec3(0.3333)), ir_gamma);
    }
    return refl;
}
"""

# The colour program is compiled per renderer with only the effects its spec switches on
# (render.shadows -> SHADOWS, render.ibl -> IBL): llvmpipe runs both sides of a branch under a
# mask, so an effect switched off by a uniform alone still cost its full shading (the DTTD spec's
# render stage 41 -> 101 ms a frame with every effect off).
FRAG_TEMPLATE = """
#version 400
#define SHADOWS %%d
#define IBL %%d
%s
uniform int n_lights;
uniform vec3 light_dir[%d];     // camera frame, from light towards the scene
uniform vec3 light_col[%d];     // colour x intensity
uniform vec3 ambient;
#if IBL
uniform bool use_sh;             // image-based diffuse light (render.ibl): irradiance from 9 SH terms
uniform vec3 sh[9];              // world-frame SH coefficients, pre-multiplied by the cosine lobe's A_l / pi
uniform mat3 R_wc;               // camera -> world rotation (the SH lookup's normal)
#endif
uniform float spec_strength;
uniform float shininess;
uniform float exposure;
uniform bool want_aux;
#if SHADOWS
// shadow maps (synth.render.raster: _shadow_maps): one orthographic depth map per light over the
// objects' bounding sphere; n_shadow = 0: none
uniform int n_shadow;
uniform mat4 shadow_mat[%d];     // camera frame -> map coordinates [0, 1]^3 (depth linear)
uniform sampler2DShadow shadow_cmp[%d];   // the map, compared and bilinear (2x2 PCF per tap)
uniform sampler2D shadow_raw[%d];         // the same map, raw depths (blocker search)
uniform float shadow_uv_m;       // metres per unit of map x/y (the sphere's diameter)
uniform float shadow_z_m;        // metres per unit of map depth
uniform float shadow_texel;      // one texel, in map units
uniform float light_tan;         // tan of the light's angular radius (penumbra growth)
const vec2 DISK[16] = vec2[](
    vec2(-0.9465, -0.1484), vec2(-0.7431, 0.5353), vec2(-0.5879, -0.7625), vec2(-0.4013, 0.1327),
    vec2(-0.2553, 0.8951), vec2(-0.1655, -0.3826), vec2(0.0379, 0.4708), vec2(0.0821, -0.9164),
    vec2(0.1796, -0.0455), vec2(0.2940, 0.8428), vec2(0.3880, -0.5164), vec2(0.5037, 0.3114),
    vec2(0.6468, -0.1212), vec2(0.6953, 0.6854), vec2(0.8529, -0.4887), vec2(0.9712, 0.1575));
const vec2 SEARCH[5] = vec2[](vec2(0.0), vec2(-0.7, -0.7), vec2(0.7, -0.7), vec2(-0.7, 0.7), vec2(0.7, 0.7));
// Fraction of light i reaching camera-frame point p (normal n, n.l = ndl): percentage-closer
// soft shadows - the mean depth of the blockers found next to the point or (lights whose size spans
// more than 2 texels over the depth to the map's front) at 4 points of a disk of that radius, then
// 8 bilinear compare taps in a disk of the
// penumbra that blocker distance gives (at least 1.5 texels: anti-aliased hard edges). Bias: a
// normal offset of one texel plus a slope-scaled depth bias (the filter's radius times tan of the
// incidence angle): no acne on curved scans, no visible gap at contacts (~1 mm at 1 m).
float shadow_vis(int i, vec3 p, vec3 n, float ndl) {
    float texel_m = shadow_texel * shadow_uv_m;
    vec4 s = shadow_mat[i] * vec4(p + n * texel_m, 1.0);
    if (s.x <= 0.0 || s.y <= 0.0 || s.x >= 1.0 || s.y >= 1.0 || s.z <= 0.0) return 1.0;
    float tan_i = min(sqrt(max(1.0 - ndl * ndl, 0.0)) / max(ndl, 0.05), 8.0);
    float search = max(light_tan * s.z * shadow_z_m / shadow_uv_m, 2.0 * shadow_texel);
    float zsearch = s.z - (search + shadow_texel) * tan_i * shadow_uv_m / shadow_z_m;
    // blockers: the 2x2 texels around the point (one gather; most points find none and stop here),
    // and where those hold none but the point lies within the light's reach of a blocker, 4 more
    vec4 g = textureGather(shadow_raw[i], s.xy);
    vec4 hit = vec4(lessThan(g, vec4(zsearch)));
    float nb = dot(hit, vec4(1.0));
    float zb = dot(hit, g);
    if (nb == 0.0 && search > 2.0 * shadow_texel) {
        for (int k = 1; k < 5; ++k) {
            float d = texture(shadow_raw[i], s.xy + SEARCH[k] * search).r;
            if (d < zsearch) { zb += d; nb += 1.0; }
        }
    }
    if (nb == 0.0) return 1.0;
    zb /= nb;
    float r = max(light_tan * (s.z - zb) * shadow_z_m / shadow_uv_m, 1.5 * shadow_texel);
    float zr = s.z - (shadow_texel + (r + shadow_texel) * tan_i) * shadow_uv_m / shadow_z_m;
    float lit = 0.0;
    for (int k = 0; k < 16; k += 2) lit += texture(shadow_cmp[i], vec3(s.xy + DISK[k] * r, zr));
    return lit / 8.0;
}
#endif
layout(location = 0) out vec4 f_col;
layout(location = 1) out float f_depth;
layout(location = 2) out uint f_id;
layout(location = 3) out vec4 f_aux;    // normal (xyz) and IR reflectivity (w), when bound
void main() {
    vec3 tex_rgb = surface_rgb();
    vec3 albedo = clamp(hue * tex_rgb * value_scale, 0.0, 1.0);
    albedo = albedo * albedo;                      // sRGB -> linear (gamma 2)
    vec3 n = facing_normal();
    vec3 v = normalize(-v_pos);
    vec3 amb = ambient * albedo;
#if IBL
    if (use_sh) {
        vec3 w = R_wc * n;
        vec3 e = sh[0] + sh[1] * w.y + sh[2] * w.z + sh[3] * w.x + sh[4] * (w.x * w.y) + sh[5] * (w.y * w.z)
               + sh[6] * (3.0 * w.z * w.z - 1.0) + sh[7] * (w.x * w.z) + sh[8] * (w.x * w.x - w.y * w.y);
        amb = max(e, vec3(0.0)) * albedo;
    }
#endif
    vec3 c = amb;
    for (int i = 0; i < n_lights; ++i) {
        vec3 l = -light_dir[i];
        float ndl = max(dot(n, l), 0.0);
        if (ndl <= 0.0) continue;
        vec3 h = normalize(l + v);
        // energy-normalised Blinn-Phong; F0 = 0.08 x specular (Blender's convention: 0.5 -> 0.04)
        float spec = 0.08 * spec_strength * (shininess + 8.0) / 8.0 * pow(max(dot(n, h), 0.0), shininess);
#if SHADOWS
        float vis = i < n_shadow ? shadow_vis(i, v_pos, n, ndl) : 1.0;
#else
        float vis = 1.0;
#endif
        c += light_col[i] * (ndl * vis) * (albedo + spec);
    }
    // alpha: the ambient share of the pixel's light, for the ambient-occlusion pass
    float lum = dot(c, vec3(0.2126, 0.7152, 0.0722));
    float share = lum > 0.0 ? clamp(dot(amb, vec3(0.2126, 0.7152, 0.0722)) / lum, 0.0, 1.0) : 0.0;
    f_col = vec4(sqrt(clamp(c * exposure, 0.0, 1.0)), share);   // linear -> sRGB (gamma 2)
    f_depth = v_pos.z;
    f_id = obj_id;
    // the reflectivity is skipped when no normal/IR target is bound (want_aux false)
    f_aux = vec4(n, want_aux ? reflectivity_850(tex_rgb) : ir_reflectivity);
}
""" % (SURFACE, MAX_LIGHTS, MAX_LIGHTS, MAX_LIGHTS, MAX_LIGHTS, MAX_LIGHTS)


def colour_shader(shadows: bool, ibl: bool) -> str:
    """The colour program's fragment shader with the effects compiled in or out."""
    return FRAG_TEMPLATE % (int(shadows), int(ibl))


FRAG = colour_shader(True, True)

DEPTH_FRAG = """
#version 400
// A sensor's depth-camera view: FRAG without the lighting and the colour target (Z, id and,
// when bound, the normal and 850 nm reflectivity, by the same SURFACE statements as FRAG's).
%s
layout(location = 0) out float f_depth;
layout(location = 1) out uint f_id;
layout(location = 2) out vec4 f_aux;
void main() {
    f_depth = v_pos.z;
    f_id = obj_id;
    f_aux = vec4(facing_normal(), reflectivity_850(surface_rgb()));
}
""" % SURFACE

ENV_VERT = """
#version 330
in vec2 in_xy;
void main() { gl_Position = vec4(in_xy, 1.0, 1.0); }
"""

ENV_FRAG = """
#version 330
uniform sampler2D env;
uniform bool use_env;
uniform vec3 flat_colour;
uniform mat3 R_wc;
uniform vec4 intr;        // fx, fy, cx, cy
uniform float rot;
uniform float strength;
out vec4 f_col;
void main() {
    // alpha 0: no ambient share for the ambient-occlusion pass to darken
    if (!use_env) { f_col = vec4(flat_colour, 0.0); return; }
    vec2 uv = gl_FragCoord.xy - 0.5;
    vec3 d = R_wc * vec3((uv.x - intr.z) / intr.x, (uv.y - intr.w) / intr.y, 1.0);
    d = normalize(d);
    float lon = atan(d.y, d.x) - rot;
    float lat = asin(clamp(d.z, -1.0, 1.0));
    vec2 t = vec2(fract(0.5 - lon / 6.28318530718), 0.5 - lat / 3.14159265359);
    f_col = vec4(clamp(texture(env, t).rgb * strength, 0.0, 1.0), 0.0);
}
"""

# Ambient occlusion, screen space, in two full-screen passes after the colour pass. AO_FRAG, at half
# resolution (each texel at the even full-resolution pixel): the camera-frame point and normal from
# the Z target (the normal from the neighbours of nearer depth: no smearing across silhouettes), then
# 8 samples on a spiral of AO_RADIUS_M metres, each the sine of its elevation above the tangent
# plane with a smooth fall-off - the cosine-weighted share of the sky hidden by nearby geometry
# (McGuire et al. 2011, "The Alchemy screen-space ambient obscurance algorithm", in its normalised
# form). The spiral's rotation follows a 2x2 texel pattern that AO_COMPOSITE's bilinear tap, placed
# between four texels, averages out. AO_COMPOSITE darkens the ambient share of each pixel (the
# colour pass's alpha) only: direct light is the shadow maps' business. Both run only in the image
# rectangle of the objects' boxes grown by the AO radius (the rest is copied): the contact
# darkening of the objects is what is asked for; the corners of the room stay without.
AO_FRAG = """
#version 400
uniform sampler2D depth;      // full resolution
uniform vec4 intr;            // fx, fy, cx, cy
uniform float radius_m;
uniform float strength;
out float f_ao;
vec3 at(ivec2 q) {
    float z = texelFetch(depth, q, 0).r;
    return vec3((float(q.x) - intr.z) / intr.x * z, (float(q.y) - intr.w) / intr.y * z, z);
}
void main() {
    ivec2 h = ivec2(gl_FragCoord.xy);
    ivec2 q = 2 * h;
    ivec2 hi = textureSize(depth, 0) - 1;
    vec3 P = at(q);
    if (P.z <= 0.0) { f_ao = 1.0; return; }
    vec3 a = at(min(q + ivec2(1, 0), hi)) - P, b = P - at(max(q - ivec2(1, 0), ivec2(0)));
    vec3 c = at(min(q + ivec2(0, 1), hi)) - P, d = P - at(max(q - ivec2(0, 1), ivec2(0)));
    vec3 dx = abs(a.z) < abs(b.z) ? a : b;
    vec3 dy = abs(c.z) < abs(d.z) ? c : d;
    vec3 N = normalize(cross(dx, dy));
    if (dot(N, P) > 0.0) N = -N;
    float r_px = radius_m * intr.x / P.z;
    float phi = 1.57079632679 * (float((h.y & 1) * 2 + ((h.x ^ h.y) & 1)) + 0.5);
    float r2 = radius_m * radius_m;
    float occ = 0.0;
    for (int k = 0; k < 8; ++k) {
        float t = (float(k) + 0.5) / 8.0;
        float ang = phi + t * 21.9911485751;          // three and a half turns
        ivec2 qs = clamp(q + ivec2(round(vec2(cos(ang), sin(ang)) * (t * r_px + 1.0))), ivec2(0), hi);
        vec3 S = at(qs);
        if (S.z <= 0.0) continue;
        vec3 v = S - P;
        float vv = dot(v, v);
        float f = max(1.0 - vv / r2, 0.0);
        occ += f * f * max(dot(v, N) * inversesqrt(vv + 1e-8) - 0.05, 0.0);
    }
    f_ao = clamp(1.0 - strength * occ / 8.0, 0.0, 1.0);
}
"""

AO_COMPOSITE = """
#version 400
uniform sampler2D col;        // the colour pass: sRGB (gamma 2) rgb, ambient share in alpha
uniform sampler2D ao;         // half resolution, bilinear
out vec4 f_out;
void main() {
    ivec2 q = ivec2(gl_FragCoord.xy);
    vec4 c = texelFetch(col, q, 0);
    if (c.a <= 0.0) { f_out = vec4(c.rgb, 1.0); return; }     // no ambient share (the background)
    // texel k sits at pixel 2k; a quarter texel off the pixel's own position, so that every pixel's
    // bilinear tap mixes the four rotations of a 2x2 block
    float occ = texture(ao, (vec2(q) * 0.5 + 0.75) / vec2(textureSize(ao, 0))).r;
    f_out = vec4(sqrt(c.rgb * c.rgb * (1.0 - c.a * (1.0 - occ))), 1.0);
}
"""

# ambient-occlusion parameters: the radius of the neighbourhood that hides the sky (metres), and
# the strength of the estimate (set once against Cycles' contact darkening on the plain-table
# scene of scripts/bench_photoreal.py; BENCHMARKS.md "Photorealism")
AO_RADIUS_M = 0.1
AO_STRENGTH = 3.0
SHADOW_SIZE = 512      # texels per side of a light's shadow map
AO_UNIT = 2 + 2 * MAX_LIGHTS    # the ambient-occlusion passes' first texture unit (after the shadow maps)

MASK_FRAG = """
#version 330
uniform int slot;          // 0..7: which channel of the two targets this object owns
layout(location = 0) out vec4 f_a;
layout(location = 1) out vec4 f_b;
void main() {
    vec4 one = vec4(equal(ivec4(0, 1, 2, 3), ivec4(slot % 4)));
    f_a = slot < 4 ? one : vec4(0.0);
    f_b = slot < 4 ? vec4(0.0) : one;
}
"""


def environment_sh(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """What the SH irradiance of an environment map needs, computed once per map: its linear
    radiance (the EXR's, or a PNG/JPEG's sRGB as gamma 2.2 - the map Cycles lights with) on a
    64x32 grid, each cell's longitude and latitude (rotation 0, the environment pass's mapping)
    and solid angle, and the map's peak mean channel (Cycles' normalisation, blender_scene)."""
    import cv2
    from synth.assets.images import load_hdr
    if path.suffix.lower() == ".exr":
        lin = load_hdr(path)
    else:
        lin = (load_texture(path).astype(np.float32) / 255.0) ** 2.2
    peak = float(max(lin.reshape(-1, 3).mean(0).max(), 1e-6))
    small = cv2.resize(lin, (64, 32), interpolation=cv2.INTER_AREA).astype(np.float64)
    ty = (np.arange(32) + 0.5) / 32
    tx = (np.arange(64) + 0.5) / 64
    lat = np.pi * (0.5 - ty)[:, None] * np.ones((1, 64))
    lon = (np.pi * (1.0 - 2.0 * tx))[None, :] * np.ones((32, 1))
    dA = (2 * np.pi / 64) * (np.pi / 32) * np.cos(lat)
    return small, np.stack([lon, lat], -1), dA * (1.0 / peak)


def sh_irradiance(env_sh, rotation: float, level: float) -> np.ndarray:
    """(9, 3) coefficients whose polynomial in the world normal (FRAG's ``sh``) is ``level`` x the
    map's irradiance / pi, normalised as Cycles lights with it (uniform map: ``level``)."""
    L, lonlat, dA = env_sh
    lon = lonlat[..., 0] + rotation
    lat = lonlat[..., 1]
    x, y, z = np.cos(lat) * np.cos(lon), np.cos(lat) * np.sin(lon), np.sin(lat)
    Y = [np.full_like(x, 0.282095), 0.488603 * y, 0.488603 * z, 0.488603 * x, 1.092548 * x * y,
         1.092548 * y * z, 0.315392 * (3 * z * z - 1), 1.092548 * x * z, 0.546274 * (x * x - y * y)]
    A = [np.pi] + [2 * np.pi / 3] * 3 + [np.pi / 4] * 5
    # the basis constants of the polynomials FRAG evaluates (its terms carry none)
    c = np.array([0.282095, 0.488603, 0.488603, 0.488603, 1.092548, 1.092548, 0.315392, 1.092548, 0.546274])
    out = np.zeros((9, 3))
    for k in range(9):
        out[k] = A[k] / np.pi * c[k] * (Y[k][..., None] * L * dA[..., None]).sum((0, 1))
    return out * level


def _egl_context(device: str):
    import moderngl
    if device == "cpu":
        os.environ.setdefault("EGL_PLATFORM", "surfaceless")
    return moderngl.create_context(standalone=True, backend="egl")


def _cached(store: dict, key, load):
    if key not in store:
        store[key] = load(key)
    return store[key]


class RasterRenderer:
    """Single-pass MRT rasteriser. One instance per worker process."""

    name = "raster"
    passes = frozenset(Pass)
    ray_views = True         # views without colour at given per-pixel rays: on the CPU (synth.render.raycast)

    def __init__(self, settings=None, znear: float = 0.05, zfar: float = 20.0):
        self.ctx = _egl_context(settings.device if settings is not None else "auto")
        self.device = self.ctx.info.get("GL_RENDERER", "unknown")
        self.znear, self.zfar = znear, zfar
        ctx = self.ctx
        self.shadows = settings is None or settings.shadows
        self.ibl = settings is None or settings.ibl
        self.ambient_occlusion = settings is None or settings.ambient_occlusion
        self.prog = ctx.program(vertex_shader=VERT, fragment_shader=colour_shader(self.shadows, self.ibl))
        self.env_prog = ctx.program(vertex_shader=ENV_VERT, fragment_shader=ENV_FRAG)
        self.mask_prog = ctx.program(vertex_shader=VERT, fragment_shader=MASK_FRAG)
        self.depth_prog = ctx.program(vertex_shader=VERT, fragment_shader=DEPTH_FRAG)
        self.ao_prog = ctx.program(vertex_shader=ENV_VERT, fragment_shader=AO_FRAG)
        self.ao_comp_prog = ctx.program(vertex_shader=ENV_VERT, fragment_shader=AO_COMPOSITE)
        self.settings = settings
        self._shadow = None      # the lights' shadow maps, made on the first frame with shadows
        # texture units: 0 surface, 1 environment, 2.. shadow maps (compared), then raw; AO 12..14
        if self.shadows:
            self.prog["shadow_cmp"].value = tuple(range(2, 2 + MAX_LIGHTS))
            self.prog["shadow_raw"].value = tuple(range(2 + MAX_LIGHTS, 2 + 2 * MAX_LIGHTS))
        tri = np.array([-1, -1, 3, -1, -1, 3], np.float32)
        tri_buf = ctx.buffer(tri.tobytes())
        self.env_vao = ctx.vertex_array(self.env_prog, [(tri_buf, "2f", "in_xy")])
        self.ao_vao = ctx.vertex_array(self.ao_prog, [(tri_buf, "2f", "in_xy")])
        self.ao_comp_vao = ctx.vertex_array(self.ao_comp_prog, [(tri_buf, "2f", "in_xy")])
        quad = MeshData(
            vertices=np.array([[-.5, -.5, 0], [.5, -.5, 0], [.5, .5, 0], [-.5, .5, 0]], np.float32),
            normals=np.tile(np.array([0, 0, 1], np.float32), (4, 1)),
            uv=np.array([[0, 0], [1, 0], [1, 1], [0, 1]], np.float32),
            faces=np.array([[0, 1, 2], [0, 2, 3]], np.uint32), texture=None)
        self._quad = self._upload(quad)
        self._meshes: dict[Path, tuple] = {}
        self._loaded: dict[Path, MeshData] = {}
        self._images: dict[Path, np.ndarray] = {}
        self._textures: dict[Path, object] = {}
        self._envs: dict[Path, tuple] = {}
        self._fb_size = None
        self._rays = None        # the CPU per-ray renderer, made on the first per-ray view

    # --- resources -----------------------------------------------------------------------
    def _upload(self, m: MeshData):
        ctx = self.ctx
        vcol = m.vertex_colours is not None and m.texture is None
        col = m.vertex_colours / 255.0 if vcol else np.zeros((len(m.vertices), 3))
        data = np.hstack([m.vertices, m.normals, m.uv, col]).astype(np.float32)
        vbo = ctx.buffer(data.tobytes())
        ibo = ctx.buffer(m.faces.astype(np.uint32).tobytes())
        fmt = [(vbo, "3f 3f 2f 3f", "in_pos", "in_nrm", "in_uv", "in_col")]
        vao = ctx.vertex_array(self.prog, fmt, index_buffer=ibo, index_element_size=4)
        mvao = ctx.vertex_array(self.mask_prog, [(vbo, "3f 32x", "in_pos")], index_buffer=ibo,
                                index_element_size=4)
        dvao = ctx.vertex_array(self.depth_prog, fmt, index_buffer=ibo, index_element_size=4)
        tex = self._texture_from(m.texture) if m.texture is not None else None
        lo, hi = m.vertices.min(0), m.vertices.max(0)
        corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
        return vao, mvao, tex, m.colour, corners, dvao, vcol

    def _texture_from(self, img: np.ndarray, repeat: bool = False):
        import moderngl
        t = self.ctx.texture((img.shape[1], img.shape[0]), 3, np.ascontiguousarray(img).tobytes())
        t.build_mipmaps()
        t.filter = (moderngl.LINEAR_MIPMAP_NEAREST, moderngl.LINEAR)
        t.repeat_x = t.repeat_y = repeat
        return t

    def _mesh(self, path: Path):
        if path not in self._meshes:
            self._meshes[path] = self._upload(self._mesh_data(path))
        return self._meshes[path]

    def _mesh_data(self, path: Path):
        """A model's arrays, loaded once for both the OpenGL upload and the per-ray renderer."""
        return _cached(self._loaded, path, load_mesh)

    def _surface_texture(self, path: Path):
        if path not in self._textures:
            self._textures[path] = self._texture_from(self._image(path), repeat=True)
        return self._textures[path]

    def _image(self, path: Path):
        """A surface texture's pixels, decoded once for both the OpenGL upload and the per-ray renderer."""
        return _cached(self._images, path, load_texture)

    def _env(self, path: Path):
        if path not in self._envs:
            ldr, mean = environment_ldr(path)
            t = self._texture_from(ldr, repeat=True)
            self._envs[path] = (t, mean)
        return self._envs[path]

    def _framebuffers(self, w: int, h: int, aux: bool):
        key = (w, h, aux)
        if self._fb_size != key:
            # Kept per size: a sensor's depth camera view alternates with the colour view every
            # frame, and re-creating (and leaking) the targets each time would cost both.
            sets = self.__dict__.setdefault("_fb_sets", {})
            if key not in sets:
                ctx = self.ctx
                fb = {"col": ctx.texture((w, h), 4), "dep": ctx.texture((w, h), 1, dtype="f4"),
                      "ids": ctx.texture((w, h), 1, dtype="u2"), "zbuf": ctx.depth_renderbuffer((w, h))}
                targets = [fb["col"], fb["dep"], fb["ids"]]
                if aux:
                    fb["aux"] = ctx.texture((w, h), 4, dtype="f4")
                    targets.append(fb["aux"])
                fb["fbo"] = ctx.framebuffer(color_attachments=targets, depth_attachment=fb["zbuf"])
                fb["env_fbo"] = ctx.framebuffer(color_attachments=[fb["col"]], depth_attachment=fb["zbuf"])
                fb["masks"] = [ctx.renderbuffer((w, h), 4) for _ in range(2)]
                fb["mask_fbo"] = ctx.framebuffer(color_attachments=fb["masks"])
                fb["ao"] = ctx.texture(((w + 1) // 2, (h + 1) // 2), 1)
                fb["ao"].repeat_x = fb["ao"].repeat_y = False
                fb["ao_fbo"] = ctx.framebuffer(color_attachments=[fb["ao"]])
                fb["out"] = ctx.renderbuffer((w, h), 4)
                fb["out_fbo"] = ctx.framebuffer(color_attachments=[fb["out"]])
                if len(sets) >= 4:                       # release the oldest other size
                    old = sets.pop(next(k for k in sets if k != self._fb_size))
                    for o in old.values():
                        for x in (o if isinstance(o, list) else [o]):
                            x.release()
                sets[key] = fb
            for name, obj in sets[key].items():
                setattr(self, name, obj)
            self._fb_size = key

    # --- rendering -----------------------------------------------------------------------
    def render(self, scene: FrameScene, camera: CameraModel, *, T_world_cam: np.ndarray | None = None,
               passes: frozenset[Pass] = COLOUR, ir_curve: IRCurve = DEFAULT_IR_CURVE,
               rays: np.ndarray | None = None) -> RenderOutput:
        t0 = time.perf_counter()
        passes = check_passes(passes, self.passes, self.name)
        if rays is not None:
            return self._ray_view(scene, rays, T_world_cam, passes, ir_curve, t0)
        ctx = self.ctx
        ctx.__enter__()          # current again, should a private context (a consumer's) have been made current
        W, H = camera.width, camera.height
        aux = Pass.NORMALS in passes or Pass.IR in passes
        if aux:
            self._ir_curve(ir_curve)
        if Pass.RGB not in passes and Pass.AMODAL not in passes:
            return self._render_depth_view(scene, camera, T_world_cam, aux, t0)
        self._framebuffers(W, H, aux)
        T_wc = scene.T_world_cam if T_world_cam is None else T_world_cam
        T_cw = invert(T_wc)
        shade = Pass.RGB in passes              # a depth-camera view needs no lighting
        prog = self.prog
        n_shadow = self._shadow_maps(scene, T_wc) if shade and self.shadows else 0
        if self.shadows:
            prog["n_shadow"].value = n_shadow
        P = opengl_projection(camera, self.znear, self.zfar)
        prog["P"].write(P.T.astype("f4").tobytes())
        self.mask_prog["P"].write(P.T.astype("f4").tobytes())
        env_tex, env_mean = self._env(scene.environment.image) if scene.environment.image else (None, np.ones(3))
        # lights in the camera frame
        n = min(len(scene.lights), MAX_LIGHTS)
        dirs = np.zeros((MAX_LIGHTS, 3), np.float32)
        cols = np.zeros((MAX_LIGHTS, 3), np.float32)
        for i, L in enumerate(scene.lights[:n]):
            dirs[i] = T_cw[:3, :3] @ np.asarray(L.direction)
            cols[i] = np.asarray(L.colour) * L.intensity
        prog["n_lights"].value = n if shade else 0
        prog["light_dir"].write(dirs.tobytes())
        prog["light_col"].write(cols.tobytes())
        prog["ambient"].value = tuple((env_mean * scene.environment.ambient).tolist())
        ibl = shade and scene.environment.image is not None and self.ibl
        if self.ibl:
            prog["use_sh"].value = ibl
        if ibl:
            env_sh = _cached(self.__dict__.setdefault("_env_sh", {}), scene.environment.image, environment_sh)
            prog["sh"].write(sh_irradiance(env_sh, scene.environment.rotation, scene.environment.ambient)
                             .astype("f4").tobytes())
            prog["R_wc"].write(T_wc[:3, :3].T.astype("f4").tobytes())
        prog["exposure"].value = scene.exposure
        prog["want_aux"].value = aux

        self._draw_scene(self.fbo, W, H, scene, T_cw)
        if n_shadow:
            # the compare samplers off their units again: a consumer drawing in this context after
            # the render (the sensor's depth -> colour transform) must find its textures' own state
            ctx.clear_samplers(2, 2 + MAX_LIGHTS)

        # environment behind everything: only where the depth buffer is still empty
        occlusion = shade and self.ambient_occlusion
        if shade:
            self._environment(camera, T_wc, scene, env_tex)
            if occlusion:
                occlusion = self._ambient_occlusion(camera, scene, T_cw)
        t1 = time.perf_counter()

        rgb = None
        if shade:
            fbo = self.out_fbo if occlusion else self.env_fbo
            rgb = np.frombuffer(fbo.read(components=3, attachment=0), np.uint8).reshape(H, W, 3)
        depth = np.frombuffer(self.dep.read(), np.float32).reshape(H, W).copy()
        ids = np.frombuffer(self.ids.read(), np.uint16).reshape(H, W)
        out = RenderOutput(rgb, depth, ids)
        if aux:
            a = np.frombuffer(self.aux.read(), np.float32).reshape(H, W, 4)
            out.normals, out.ir = a[..., :3].copy(), a[..., 3].copy()
        if Pass.AMODAL in passes:
            out.amodal = self._amodal(scene, camera, T_cw)
        out.timings = {"draw": t1 - t0, "readback": time.perf_counter() - t1}
        return out

    def _ir_curve(self, curve: IRCurve) -> None:
        """The IR pass's visible-albedo -> 850 nm curve: uniforms of both programs (set on change)."""
        if getattr(self, "_curve", None) != curve:
            for prog in (self.prog, self.depth_prog):
                prog["ir_floor"].value = curve.floor
                prog["ir_ceiling"].value = curve.ceiling
                prog["ir_gamma"].value = curve.gamma
            self._curve = curve

    def _depth_targets(self, w: int, h: int, aux: bool) -> dict:
        """A depth-camera view's own lean targets: Z (float32), ids and, when asked, the normal +
        IR target - no colour buffer, no amodal targets (kept per size, like the colour view's)."""
        sets = self.__dict__.setdefault("_depth_fb_sets", {})
        key = (w, h, aux)
        if key not in sets:
            ctx = self.ctx
            fb = {"dep": ctx.texture((w, h), 1, dtype="f4"), "ids": ctx.texture((w, h), 1, dtype="u2"),
                  "zbuf": ctx.depth_renderbuffer((w, h))}
            targets = [fb["dep"], fb["ids"]]
            if aux:
                fb["aux"] = ctx.texture((w, h), 4, dtype="f4")
                targets.append(fb["aux"])
            fb["fbo"] = ctx.framebuffer(color_attachments=targets, depth_attachment=fb["zbuf"])
            if len(sets) >= 4:
                for o in sets.pop(next(iter(sets))).values():
                    o.release()
            sets[key] = fb
        return sets[key]

    def _render_depth_view(self, scene: FrameScene, camera: CameraModel, T_world_cam, aux: bool,
                           t0: float) -> RenderOutput:
        """A view without colour (a sensor's depth camera): the depth-only program (no lighting,
        no colour target, no environment pass), read straight into fresh arrays (no copies)."""
        W, H = camera.width, camera.height
        fb = self._depth_targets(W, H, aux)
        T_wc = scene.T_world_cam if T_world_cam is None else T_world_cam
        T_cw = invert(T_wc)
        P = opengl_projection(camera, self.znear, self.zfar)
        prog = self.depth_prog
        prog["P"].write(P.T.astype("f4").tobytes())
        self._draw_scene(fb["fbo"], W, H, scene, T_cw, prog=prog)
        t1 = time.perf_counter()
        depth = np.empty((H, W), np.float32)
        fb["dep"].read_into(depth)
        ids = np.empty((H, W), np.uint16)
        fb["ids"].read_into(ids)
        out = RenderOutput(None, depth, ids)
        if aux:
            a = np.empty((H, W, 4), np.float32)
            fb["aux"].read_into(a)
            out.normals, out.ir = a[..., :3], a[..., 3]       # views of one read-back (float32, writable)
        out.timings = {"draw": t1 - t0, "readback": time.perf_counter() - t1}
        return out

    def _ray_view(self, scene: FrameScene, rays: np.ndarray, T_world_cam, passes, ir_curve, t0: float) -> RenderOutput:
        """A view without colour at the exact per-pixel ``rays`` (a depth camera's lens): rendered
        on the CPU by :mod:`synth.render.raycast` (no pinhole, no resampling), in the rays' grid."""
        if Pass.RGB in passes or Pass.AMODAL in passes:
            raise ValueError("raster: a per-ray view renders depth, ids, normals and IR only")
        if self._rays is None:
            from synth.render.raycast import RayCaster
            self._rays = RayCaster(self._mesh_data, self._image)
        T_wc = scene.T_world_cam if T_world_cam is None else T_world_cam
        Z, ids, N, ir = self._rays.render(scene, rays, invert(T_wc), ir_curve, self.znear, self.zfar)
        out = RenderOutput(None, Z, ids, rays=rays)
        if Pass.NORMALS in passes:
            out.normals = N
        if Pass.IR in passes:
            out.ir = ir
        out.timings = {"draw": time.perf_counter() - t0, "readback": 0.0}
        return out

    def _environment(self, camera, T_wc, scene, env_tex):
        import moderngl
        ctx = self.ctx
        self.env_fbo.use()
        ctx.depth_func = "<="
        ep = self.env_prog
        ep["use_env"].value = env_tex is not None
        ep["flat_colour"].value = (0.0, 0.0, 0.0)
        if env_tex is not None:
            env_tex.use(1)
            ep["env"].value = 1
            ep["R_wc"].write(T_wc[:3, :3].T.astype("f4").tobytes())
            ep["intr"].value = (camera.fx, camera.fy, camera.cx, camera.cy)
            ep["rot"].value = scene.environment.rotation
            ep["strength"].value = scene.environment.strength * scene.exposure
        ctx.depth_mask = False
        self.env_vao.render(moderngl.TRIANGLES)
        ctx.depth_mask = True

    def _shadow_maps(self, scene: FrameScene, T_wc: np.ndarray) -> int:
        """Render one depth map per light (up to MAX_LIGHTS) and set the colour program's shadow
        uniforms; returns how many maps were made. Casters are the objects (the table, floor and
        walls receive shadows but cast none): each map is an orthographic view along the light's
        direction of the objects' bounding sphere, depth linear across the sphere's diameter, so a
        texel is the same size everywhere (~1 mm for DTTD's clusters at SHADOW_SIZE 512)."""
        import moderngl
        n = min(len(scene.lights), MAX_LIGHTS)
        if n == 0 or not scene.objects:
            return 0
        ctx = self.ctx
        if self._shadow is None:
            maps, cmps = [], []
            for _ in range(MAX_LIGHTS):
                t = ctx.depth_texture((SHADOW_SIZE, SHADOW_SIZE))
                t.compare_func = ""
                t.filter = (moderngl.NEAREST, moderngl.NEAREST)
                t.repeat_x = t.repeat_y = False
                maps.append(t)
                cmps.append(ctx.sampler(repeat_x=False, repeat_y=False, filter=(moderngl.LINEAR, moderngl.LINEAR),
                                        compare_func="<=", texture=t))
            fbos = [ctx.framebuffer(depth_attachment=t) for t in maps]
            self._shadow = (maps, cmps, fbos)
        maps, cmps, fbos = self._shadow
        items, pts = [], []
        for o in scene.objects:
            _, mvao, _, _, corners, _, _ = self._mesh(o.mesh_path)
            M = o.T_world_obj @ np.diag([o.scale, o.scale, o.scale, 1.0])
            items.append((mvao, M))
            pts.append(corners @ M[:3, :3].T + M[:3, 3])
        pts = np.vstack(pts)
        centre = (pts.min(0) + pts.max(0)) / 2
        R = float(np.linalg.norm(pts - centre, axis=1).max()) * 1.02 + 1e-3
        G = np.array([[2, 0, 0, -1], [0, 2, 0, -1], [0, 0, 2, -1], [0, 0, 0, 1]], float)   # [0,1]^3 -> NDC
        mats = np.zeros((MAX_LIGHTS, 4, 4), np.float32)
        mp = self.mask_prog
        mp["P"].write(G.T.astype("f4").tobytes())
        ctx.enable(moderngl.DEPTH_TEST)
        ctx.disable(moderngl.CULL_FACE)
        ctx.depth_func = "<"
        # (no ctx.viewport here: moderngl keeps a viewport per framebuffer and would change the one
        # bound last, a colour or mask target; each map's framebuffer.use() sets its own, full size)
        for i, L in enumerate(scene.lights[:n]):
            d = np.asarray(L.direction, float)
            d /= max(np.linalg.norm(d), 1e-12)
            a = np.array([1.0, 0, 0]) if abs(d[0]) < 0.9 else np.array([0, 1.0, 0])
            x = np.cross(a, d)
            x /= np.linalg.norm(x)
            y = np.cross(d, x)
            Mm = np.eye(4)                     # world -> map coordinates in [0, 1]^3
            Mm[:3, :3] = np.stack([x, y, d]) / (2 * R)
            Mm[:3, 3] = 0.5 - Mm[:3, :3] @ centre
            fbos[i].use()
            fbos[i].clear(depth=1.0)
            for mvao, M in items:
                mp["M"].write((Mm @ M).T.astype("f4").tobytes())
                mvao.render()
            mats[i] = Mm @ T_wc
        for i in range(MAX_LIGHTS):
            cmps[i].use(2 + i)
            maps[i].use(2 + MAX_LIGHTS + i)
        p = self.prog
        p["shadow_mat"].write(np.ascontiguousarray(mats.transpose(0, 2, 1)).tobytes())
        p["shadow_uv_m"].value = 2 * R
        p["shadow_z_m"].value = 2 * R
        p["shadow_texel"].value = 1.0 / SHADOW_SIZE
        angle = self.settings.blender.sun_angle_deg if self.settings is not None else 1.0
        p["light_tan"].value = float(np.tan(np.radians(angle) / 2))
        return n

    def _ambient_occlusion(self, camera, scene: FrameScene, T_cw: np.ndarray) -> bool:
        """The two ambient-occlusion passes (AO_FRAG, AO_COMPOSITE) into ``out``, in the rectangle
        of the objects' projected boxes grown by the AO radius (the rest of ``out`` a copy of the
        colour target); False (nothing done, ``col`` is the image) when no object is in view."""
        import moderngl
        ctx = self.ctx
        W, H = camera.width, camera.height
        boxes = []
        for o in scene.objects:
            corners = self._mesh(o.mesh_path)[4]
            M = T_cw @ o.T_world_obj @ np.diag([o.scale, o.scale, o.scale, 1.0])
            pc = corners @ M[:3, :3].T + M[:3, 3]
            box = object_bbox_pixels(pc, camera)
            if box is not None:
                grow = int(np.ceil(AO_RADIUS_M * camera.fx / max(pc[:, 2].min(), self.znear))) + 2
                boxes.append((box[0] - grow, box[1] - grow, box[0] + box[2] + grow, box[1] + box[3] + grow))
        if not boxes:
            return False
        x0, y0 = max(min(b[0] for b in boxes), 0) & ~1, max(min(b[1] for b in boxes), 0) & ~1
        x1, y1 = min(max(b[2] for b in boxes), W), min(max(b[3] for b in boxes), H)
        ctx.copy_framebuffer(self.out_fbo, self.env_fbo)
        ctx.disable(moderngl.DEPTH_TEST)
        try:
            self.ao_fbo.use()
            ctx.viewport = (0, 0, *self.ao.size)
            ctx.scissor = (x0 // 2, y0 // 2, (x1 - x0 + 3) // 2, (y1 - y0 + 3) // 2)
            self.dep.use(AO_UNIT)
            ap = self.ao_prog
            ap["depth"].value = AO_UNIT
            ap["intr"].value = (camera.fx, camera.fy, camera.cx, camera.cy)
            ap["radius_m"].value = AO_RADIUS_M
            ap["strength"].value = AO_STRENGTH
            self.ao_vao.render(moderngl.TRIANGLES)
            ctx.scissor = None
            self.out_fbo.use()
            ctx.viewport = (0, 0, *self.out.size)
            ctx.scissor = (x0, y0, x1 - x0, y1 - y0)
            self.col.use(AO_UNIT + 1)
            self.ao.use(AO_UNIT + 2)
            cp = self.ao_comp_prog
            cp["col"].value, cp["ao"].value = AO_UNIT + 1, AO_UNIT + 2
            self.ao_comp_vao.render(moderngl.TRIANGLES)
        finally:
            ctx.scissor = None
            ctx.enable(moderngl.DEPTH_TEST)
        return True

    def _draw_scene(self, fbo, W: int, H: int, scene: FrameScene, T_cw: np.ndarray, prog=None) -> None:
        """Clear ``fbo`` and draw the objects, then the table, floor and walls, depth test on: objects
        first, so the test rejects hidden background fragments before they are shaded (most of the
        frame is background). ``prog``: the depth-only program with its lean vertex arrays (a depth
        camera's view); None: the colour program."""
        import moderngl
        ctx = self.ctx
        fbo.use()
        ctx.viewport = (0, 0, W, H)
        fbo.clear(0.0, 0.0, 0.0, 0.0, depth=1.0)
        ctx.enable(moderngl.DEPTH_TEST)
        ctx.disable(moderngl.CULL_FACE)
        ctx.depth_func = "<"
        lean = prog is not None
        for o in scene.objects:
            vao, _, tex, colour, _, dvao, vcol = self._mesh(o.mesh_path)
            self._draw(dvao if lean else vao, T_cw @ o.T_world_obj @ np.diag([o.scale, o.scale, o.scale, 1.0]),
                       tex, colour, o.instance_id, o.material, prog=prog, vcol=vcol)
        quad = self._quad[5 if lean else 0]
        for s in scene.surfaces:
            S = np.diag([s.size[0], s.size[1], 1.0, 1.0])
            self._draw(quad, T_cw @ s.T_world_surface @ S, self._surface_texture(s.texture) if s.texture else None,
                       (0.6, 0.6, 0.6), 0, s.material, uv_scale=(s.size[0] / s.tile_m, s.size[1] / s.tile_m),
                       prog=prog)

    def _draw(self, vao, M, tex, colour, obj_id, material, uv_scale=(1.0, 1.0), prog=None, vcol=False):
        p = self.prog if prog is None else prog
        p["M"].write(M.T.astype("f4").tobytes())
        p["uv_scale"].value = uv_scale
        p["use_tex"].value = tex is not None
        p["use_vcol"].value = bool(vcol)
        if tex is not None:
            tex.use(0)
            p["tex"].value = 0
        p["base_colour"].value = tuple(colour)
        p["obj_id"].value = obj_id
        if p is self.prog:                      # lighting: the colour program only
            p["spec_strength"].value = material.specular
            p["shininess"].value = 2.0 / max(material.roughness ** 4, 1e-3) - 2.0 + 1.0
        p["value_scale"].value = material.value_scale
        p["hue"].write(hue_matrix(material.hue_shift).T.astype("f4").tobytes())
        p["ir_reflectivity"].value = -1.0 if material.reflectivity_ir is None else material.reflectivity_ir
        vao.render()

    def _amodal(self, scene, camera, T_cw) -> dict[int, np.ndarray]:
        """Coverage masks of every object, ignoring occlusion: one pass per 8 objects.

        Each object writes 255 into its own channel of two RGBA8 targets with MAX blending (a
        union, whatever the object's own overdraw), clipped to the union of the objects'
        projected boxes; one read-back per pass.
        """
        import moderngl
        ctx = self.ctx
        W, H = camera.width, camera.height
        out: dict[int, np.ndarray] = {}
        items = []
        for o in scene.objects:
            _, mvao, _, _, corners, _, _ = self._mesh(o.mesh_path)
            M = T_cw @ o.T_world_obj @ np.diag([o.scale, o.scale, o.scale, 1.0])
            box = object_bbox_pixels(corners @ M[:3, :3].T + M[:3, 3], camera)
            if box is None:
                out[o.instance_id] = np.zeros((H, W), np.uint8)
            else:
                items.append((o.instance_id, mvao, M, box))
        if not items:
            return out
        self.mask_fbo.use()
        ctx.disable(moderngl.DEPTH_TEST)
        ctx.enable(moderngl.BLEND)
        ctx.blend_equation = moderngl.MAX
        ctx.blend_func = moderngl.ONE, moderngl.ONE
        try:
            for k in range(0, len(items), 8):
                group = items[k:k + 8]
                x0 = min(b[0] for *_, b in group)
                y0 = min(b[1] for *_, b in group)
                x1 = max(b[0] + b[2] for *_, b in group)
                y1 = max(b[1] + b[3] for *_, b in group)
                view = (x0, y0, x1 - x0, y1 - y0)
                ctx.scissor = view
                self.mask_fbo.clear(0.0, 0.0, 0.0, 0.0)
                for slot, (_, mvao, M, _) in enumerate(group):
                    self.mask_prog["M"].write(M.T.astype("f4").tobytes())
                    self.mask_prog["slot"].value = slot
                    mvao.render()
                planes = [np.frombuffer(self.mask_fbo.read(viewport=view, components=4, attachment=a), np.uint8)
                          .reshape(view[3], view[2], 4) for a in (0, 1)]
                for slot, (iid, *_rest) in enumerate(group):
                    mask = np.zeros((H, W), np.uint8)
                    mask[y0:y1, x0:x1] = planes[slot // 4][..., slot % 4] > 0
                    out[iid] = mask
        finally:
            ctx.scissor = None
            ctx.disable(moderngl.BLEND)
            ctx.blend_equation = moderngl.FUNC_ADD
            ctx.enable(moderngl.DEPTH_TEST)
        return out

    def gl_context(self):
        """The backend's EGL context (made current by every render; a consumer drawing in it after a
        render needs no switch)."""
        return self.ctx

    def close(self) -> None:
        self.ctx.release()
