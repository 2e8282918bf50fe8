"""The paper's own preview in OpenGL (section 4), with the slab rule of docs/compositor.md:
slabs sorted on the host and drawn back to front as instanced boxes with GL alpha blending, a
fragment shader cutting each pixel's ray with the slab.

It implements the maths of ``kernels/compositor/slab.cl`` and ``composite.cl`` with GL's own
machinery, so that the two can be compared image to image (``tests/compositor/test_gl_preview.py``):

- order: the same float32 keys (squared eye distance; orthographic: view depth), a stable
  ascending sort, drawn in reverse (back to front) with ``glBlendFunc(ONE, ONE_MINUS_SRC_ALPHA)``
  on premultiplied fragments: exactly the reverse of the compositor's front-to-back order;
- coverage: the slab's box (the 8 corners of ``project_slices``, widened across the axis by
  ``FOOTPRINT_REACH`` pixels at the slab's far depth for the anti-aliased footprint) is
  rasterized without multisampling, fragments at pixel centres; of its faces only those the pixel's ray leaves by
  make fragments (a convex box has one per ray; GL's fill rule shares their edges), with depth
  clamping on so that no face is clipped: the shader cuts the ray to near <= t <= far itself;
- the chord: the same footprint across the silhouette (``cover``, the ray shifted to the covered
  part's middle; the per-pixel steps from ``u_cam``), cylinder, planes (:func:`clvox.compositor.common.slab_planes`, computed on
  the host), chord table (a 3D ``R32F`` texture read with ``texelFetch``, linear along the line in
  the shader), opacity, shading point, twist and fiber tangent, from the ray's origin and
  direction at ``gl_FragCoord`` instead of the kernels' affine coefficients;
- texture: ``texelFetch`` of the nearest texel with clamp to edge, the compositor's formula;
- shading: the same Kajiya-Kay expression, E = normalize(eye - fragment) (orthographic: -forward);
- shadows: the same deep opacity map, built in two light passes: the first chord's entry z0 with
  ``GL_MIN`` blending into R32F, then the four layer sums with additive blending into RGBA32F;
  the main pass reads it with ``texelFetch`` and the same bilinear weighting and chord light.

Differences: GL blends every slab (no early termination: at most ``t_min`` = 1e-4 apart) and
does not compute the ``depth`` layer (it is left at +inf). Both projections are flipped in y so
that GL's framebuffer rows are the image's rows (row 0 at the top).
"""
from __future__ import annotations

import time

import numpy as np

from ..checks import one_of
from ..errors import InputError
from ..gl.context import create_context
from ..resampling import slice_stats
from ..types.camera import Camera, Light, camera_vectors
from ..types.image import Image
from ..types.slices import Slices
from .common import (DEFAULT_OPACITY, SHADINGS, camera_affine, chord_table, default_shadow_size,
                     shadow_map_geometry, slab_box, slab_planes, sort_keys)

NO_HIT = 3.0e38
GL_DEPTH_CLAMP = 0x864F
FOOTPRINT_REACH = 1.0  # pixels the eye's boxes are widened by across the axis (the footprint's half pixel, linearised)

_VERTEX = """
#version 430
in vec3 in_corner;  // (+-1, +-1, 0: the near face, 1: the far one)
in vec3 in_face;    // outward normal of the box face, in the slab's frame
in vec3 in_center, in_side, in_up, in_fwd, in_ras, in_color;  // ras: radius, alpha, spacing
in vec4 in_plane;   // near plane (w.xyz, hp)
in float in_zfar;
uniform mat4 u_viewproj;
uniform vec4 u_cam[5];  // camera_vectors (kernels/compositor/camera.cl)
uniform float u_margin; // pixels the box is widened by across the axis: the footprint's reach
flat out vec3 v_c, v_s, v_u, v_n, v_color, v_face;
flat out vec4 v_plane;
flat out float v_r, v_zfar, v_omega;
void main() {
    float r = in_ras.x;
    float zlo = -(in_plane.w + length(in_plane.xy)) / in_plane.z;
    float z = in_corner.z > 0.5 ? in_zfar : zlo;
    // a pixel's world size at the slab's farthest depth (orthographic: everywhere)
    float far_z = dot(in_center - u_cam[0].xyz, u_cam[3].xyz) + r * length(vec3(1.0, 1.0, max(-zlo, in_zfar)));
    float pixel = 2.0 * u_cam[2].w / u_cam[4].y * (u_cam[0].w != 0.0 ? 1.0 : max(far_z, u_cam[3].w));
    float side = r + u_margin * pixel;
    vec3 p = in_center + side * (in_corner.x * in_side + in_corner.y * in_up) + r * z * in_fwd;
    v_c = in_center; v_s = in_side; v_u = in_up; v_n = in_fwd; v_color = in_color;
    v_face = in_face.x * in_side + in_face.y * in_up + in_face.z * in_fwd;
    v_plane = in_plane;
    v_r = r;
    v_zfar = in_zfar;
    v_omega = in_ras.y / (in_ras.z / r);
    gl_Position = u_viewproj * vec4(p, 1.0);
}
"""

_COMMON = """
#version 430
flat in vec3 v_c, v_s, v_u, v_n, v_color, v_face;
flat in vec4 v_plane;
flat in float v_r, v_zfar, v_omega;
uniform vec4 u_cam[5];      // camera_vectors (kernels/compositor/camera.cl)
uniform sampler3D u_chords; // the chord table: (NS + 1) x NQ x ANGLES
uniform float u_kappa;

struct Chord { float tau, ta, tb, cover; vec3 o, d, shift; };  // shift: the footprint's (world)

void camera_ray(vec2 pix, out vec3 o, out vec3 d) {
    vec3 right = u_cam[1].xyz, up = u_cam[2].xyz, fwd = u_cam[3].xyz;
    float sx = u_cam[1].w, sy = u_cam[2].w;
    vec3 off = up * sy - right * sx + right * (2.0 * sx / u_cam[4].x) * pix.x + up * (-2.0 * sy / u_cam[4].y) * pix.y;
    if (u_cam[0].w != 0.0) { o = u_cam[0].xyz + off; d = fwd; }
    else { o = u_cam[0].xyz; d = fwd + off; }
}

float cumulative(ivec2 line, int ns, float s) {
    float f = clamp((s + 1.0) * (0.5 * float(ns)), 0.0, float(ns));
    int i = min(int(f), ns - 1);
    return mix(texelFetch(u_chords, ivec3(i, line), 0).r, texelFetch(u_chords, ivec3(i + 1, line), 0).r, f - float(i));
}

float mean_density(float phi, float q, float sa, float sb) {
    ivec3 size = textureSize(u_chords, 0);
    int ns = size.x - 1, nq = size.y, na = size.z;
    float turns = floor(phi);
    phi -= turns;
    bool flip = (int(turns) & 1) == 1;
    int k = int(floor(phi * float(na) + 0.5));
    if (k >= na) { k -= na; flip = !flip; }
    if (flip) { float t = sa; sa = -sb; sb = -t; q = -q; }
    int j = clamp(int(floor((q + 1.0) * (0.5 * float(nq)))), 0, nq - 1);
    float mid = 0.5 * (sa + sb), w = max(0.5 * (sb - sa), 1.0 / float(ns));
    return (cumulative(ivec2(j, k), ns, mid + w) - cumulative(ivec2(j, k), ns, mid - w)) / (2.0 * w);
}

bool clip_half_space(float v0, float vd, inout float lo, inout float hi) {
    if (vd > 0.0) lo = max(lo, -v0 / vd);
    else if (vd < 0.0) hi = min(hi, -v0 / vd);
    else if (v0 < 0.0) return false;
    return true;
}

vec3 local_point(vec3 p) { vec3 q = p - v_c; return vec3(dot(v_s, q), dot(v_u, q), dot(v_n, q)) / v_r; }

// dq per pixel step, the ray's origin moving by do and its direction by dd (slab_chord of slab.cl).
float q_step(float ux, float uy, float k, vec3 do_, vec3 dd) {
    return (dot(v_u, do_) * ux - dot(v_s, do_) * uy + k * (uy * dot(v_s, dd) - ux * dot(v_u, dd))) / v_r;
}

// The chord of the slab along this fragment's ray (slab_chord of kernels/compositor/slab.cl; with
// footprint, over the pixel's footprint across the silhouette).
bool slab_chord(bool footprint, out Chord ch) {
    camera_ray(gl_FragCoord.xy, ch.o, ch.d);
    if (dot(v_face, ch.d) <= 0.0) return false;  // one fragment per ray: the face it leaves by
    vec3 p0 = local_point(ch.o), pd = vec3(dot(v_s, ch.d), dot(v_u, ch.d), dot(v_n, ch.d)) / v_r;
    float a = pd.x * pd.x + pd.y * pd.y;
    bool axial = a <= 1e-12 * (a + pd.z * pd.z);
    float root = sqrt(a), inv = axial ? 0.0 : 1.0 / root;
    float ux = axial ? 1.0 : pd.x * inv, uy = axial ? 0.0 : pd.y * inv;
    float q = p0.y * ux - p0.x * uy, s0 = p0.x * ux + p0.y * uy;
    ch.cover = 1.0;
    ch.shift = vec3(0.0);
    if (footprint && a >= 0.25 * (a + pd.z * pd.z)) {  // 30 degrees or more to the axis (slab_chord)
        vec3 step_x = u_cam[1].xyz * (2.0 * u_cam[1].w / u_cam[4].x), step_y = u_cam[2].xyz * (-2.0 * u_cam[2].w / u_cam[4].y);
        bool ortho = u_cam[0].w != 0.0;
        vec3 zero = vec3(0.0);
        float k = s0 * inv;
        float gx = q_step(ux, uy, k, ortho ? step_x : zero, ortho ? zero : step_x);
        float gy = q_step(ux, uy, k, ortho ? step_y : zero, ortho ? zero : step_y);
        float half_g = 0.5 * sqrt(gx * gx + gy * gy);
        if (half_g > 0.0) {
            float lo = max(q - half_g, -1.0), hi = min(q + half_g, 1.0);
            if (!(hi > lo)) return false;
            float dq = 0.5 * (lo + hi) - q;
            ch.cover = min((hi - lo) / (2.0 * half_g), 1.0);
            p0.x -= dq * uy;
            p0.y += dq * ux;
            q += dq;
            ch.shift = (v_r * dq) * (ux * v_u - uy * v_s);
        }
    }
    if (!(abs(q) < 1.0)) return false;
    float h = sqrt(1.0 - q * q);
    float lo = u_cam[3].w, hi = u_cam[4].z;
    if (axial) { if (!(abs(s0) < h)) return false; }
    else { lo = max(lo, (-h - s0) * inv); hi = min(hi, (h - s0) * inv); }
    if (!clip_half_space(v_zfar - p0.z, -pd.z, lo, hi)) return false;
    if (!clip_half_space(dot(v_plane.xyz, p0) + v_plane.w, dot(v_plane.xyz, pd), lo, hi)) return false;
    if (!(hi > lo)) return false;
    float dt = hi - lo, step = axial ? 0.0 : root;
    float turn = v_omega * (p0.z + 0.5 * (lo + hi) * pd.z);
    float rho = mean_density(atan(uy, ux) / 3.14159265358979 - turn / 3.14159265358979, q, s0 + lo * step,
                             s0 + hi * step);
    ch.tau = u_kappa * rho * dt * sqrt(a + pd.z * pd.z);
    ch.ta = lo;
    ch.tb = hi;
    return ch.tau > 0.0;
}

float opacity_of(float tau) { return tau < 1e-3 ? tau * (1.0 - tau * (0.5 - tau / 6.0)) : 1.0 - exp(-tau); }
"""

_SHADE = _COMMON + """
uniform sampler2D u_tex;
uniform vec4 u_ks_p_kd;      // specular, exponent, diffuse
uniform vec4 u_to_light;     // L, ambient
uniform vec3 u_light_rgb;
uniform int u_mode, u_shadows, u_shadow_size;
uniform float u_delta;
uniform vec4 u_lmap[3];
uniform sampler2D u_z0, u_layers;
out vec4 frag;
const float LIT_DEPTH = 1.0;

float layer_tau(ivec2 t, float z) {
    float first = texelFetch(u_z0, t, 0).r;
    if (!(z > first) || first >= 1.0e38) return 0.0;
    float d = (z - first) / u_delta;
    vec4 a = texelFetch(u_layers, t, 0);
    if (d >= 4.0) return a.w;
    if (d >= 3.0) return mix(a.z, a.w, d - 3.0);
    if (d >= 2.0) return mix(a.y, a.z, d - 2.0);
    if (d >= 1.0) return mix(a.x, a.y, d - 1.0);
    return a.x * d;
}

float shadow_depth(vec3 p) {
    float lx = dot(u_lmap[0].xyz, p) + u_lmap[0].w - 0.5;
    float ly = dot(u_lmap[1].xyz, p) + u_lmap[1].w - 0.5;
    float lz = dot(u_lmap[2].xyz, p) + u_lmap[2].w;
    float fx = floor(lx), fy = floor(ly), wx = lx - fx, wy = ly - fy;
    int s = u_shadow_size;
    int ix = int(clamp(fx, -1.0, float(s))), iy = int(clamp(fy, -1.0, float(s)));
    int x0 = clamp(ix, 0, s - 1), x1 = clamp(ix + 1, 0, s - 1), y0 = clamp(iy, 0, s - 1), y1 = clamp(iy + 1, 0, s - 1);
    return mix(mix(layer_tau(ivec2(x0, y0), lz), layer_tau(ivec2(x1, y0), lz), wx),
               mix(layer_tau(ivec2(x0, y1), lz), layer_tau(ivec2(x1, y1), lz), wx), wy);
}

float ratio(float x) { return abs(x) < 1e-3 ? 1.0 - 0.5 * x : (1.0 - exp(-x)) / x; }
float shaded_part(float tau, float u0, float u1, float a0, float g) {
    return tau * exp(-tau * u0 - a0) * (u1 - u0) * ratio((tau + g) * (u1 - u0));
}
float chord_light(float ta, float tb, float tau, float a) {
    float lo = ta - LIT_DEPTH, hi = tb - LIT_DEPTH, g = hi - lo, f;
    if (lo <= 0.0 && hi <= 0.0) return 1.0;
    if (lo >= 0.0 && hi >= 0.0) f = shaded_part(tau, 0.0, 1.0, lo, g);
    else {
        float u = -lo / g;
        if (lo < 0.0) f = (1.0 - exp(-tau * u)) + shaded_part(tau, u, 1.0, 0.0, g);
        else f = shaded_part(tau, 0.0, u, lo, g) + exp(-tau * u) - exp(-tau);
    }
    return clamp(f / a, 0.0, 1.0);
}

void main() {
    Chord ch;
    if (!slab_chord(true, ch)) discard;
    float a = opacity_of(ch.tau);
    float g = ch.tau < 1e-2 ? 0.5 - ch.tau / 12.0 : 1.0 / ch.tau - 1.0 / a + 1.0;
    float ts = ch.ta + g * (ch.tb - ch.ta);
    vec3 p = ch.o + ts * ch.d, l3 = local_point(p + ch.shift);
    float turn = v_omega * l3.z, c = cos(turn), sn = sin(turn);
    vec2 pp = vec2(c * l3.x + sn * l3.y, c * l3.y - sn * l3.x);
    ivec2 size = textureSize(u_tex, 0);
    int col = clamp(int(floor((pp.x * 0.5 + 0.5) * float(size.x))), 0, size.x - 1);
    int row = clamp(int(floor((pp.y * 0.5 + 0.5) * float(size.y))), 0, size.y - 1);
    vec3 albedo = texelFetch(u_tex, ivec2(col, row), 0).rgb * v_color;
    float to_far = max(v_zfar - l3.z, 0.0), to_near = max(dot(v_plane.xyz, l3) + v_plane.w, 0.0);
    float lam = to_far + to_near > 0.0 ? to_far / (to_far + to_near) : 0.0;
    vec3 t = normalize((lam * v_plane.x - v_omega * l3.y) * v_s + (lam * v_plane.y + v_omega * l3.x) * v_u
                       + (1.0 - lam + lam * v_plane.z) * v_n);
    vec3 e = u_cam[0].w != 0.0 ? -u_cam[3].xyz : normalize(u_cam[0].xyz - p);
    float shadow = u_shadows != 0 ? chord_light(shadow_depth(ch.o + ch.ta * ch.d), shadow_depth(ch.o + ch.tb * ch.d),
                                                ch.tau, a) : 1.0;
    vec3 colr;
    if (u_mode == 0) {
        vec3 l = u_to_light.xyz;
        float tl = dot(t, l), te = dot(t, e);
        float sin_tl = sqrt(max(0.0, 1.0 - tl * tl)), sin_te = sqrt(max(0.0, 1.0 - te * te));
        float cone = max(0.0, sin_tl * sin_te - tl * te);
        float spec = cone > 0.0 ? pow(cone, u_ks_p_kd.y) : 0.0;
        vec3 lit = u_light_rgb * shadow;
        colr = albedo * (u_to_light.w + u_ks_p_kd.z * sin_tl * lit) + u_ks_p_kd.x * spec * lit;
    } else if (u_mode == 1) {
        colr = albedo;
    } else {
        colr = abs(t);
    }
    frag = vec4(colr, 1.0) * (ch.cover * a);
}
"""

_SHADOW_Z0 = _COMMON + """
out vec4 frag;
void main() {
    Chord ch;
    if (!slab_chord(false, ch)) discard;
    frag = vec4(ch.ta, 0.0, 0.0, 0.0);
}
"""

_SHADOW_LAYERS = _COMMON + """
uniform float u_delta;
uniform sampler2D u_z0;
out vec4 frag;
void main() {
    Chord ch;
    if (!slab_chord(false, ch)) discard;
    float first = texelFetch(u_z0, ivec2(gl_FragCoord.xy), 0).r;
    vec4 bound = first + u_delta * vec4(1.0, 2.0, 3.0, 4.0);
    frag = ch.tau * clamp((bound - ch.ta) / (ch.tb - ch.ta), 0.0, 1.0);
}
"""

_ATTRS = (("in_center", 3), ("in_side", 3), ("in_up", 3), ("in_fwd", 3), ("in_ras", 3), ("in_color", 3),
          ("in_plane", 4), ("in_zfar", 1))
_INSTANCE_FLOATS = sum(k for _, k in _ATTRS)


def _box() -> np.ndarray:
    """(36, 6) float32: per vertex of the slab box's 12 triangles its corner (+-1, +-1, 0 or 1) and
    the outward normal of its face (in the slab's frame)."""
    out = []
    for axis in range(3):
        for sign in (-1.0, 1.0):
            normal = np.zeros(3)
            normal[axis] = sign
            others = [a for a in range(3) if a != axis]
            quad = []
            for i, j in ((-1, -1), (1, -1), (1, 1), (-1, 1)):
                c = np.zeros(3)
                c[axis], c[others[0]], c[others[1]] = sign, i, j
                quad.append(c)
            for k in (0, 1, 2, 0, 2, 3):
                corner = quad[k].copy()
                corner[2] = (corner[2] + 1) / 2  # Z: 0 near face, 1 far face
                out.append(np.concatenate([corner, normal]))
    return np.asarray(out, np.float32)


def _flipped_viewproj(cam: Camera) -> np.ndarray:
    flip = np.diag([1.0, -1.0, 1.0, 1.0])
    return flip @ cam.projection_matrix() @ cam.view_matrix()


class GLPreview:
    """A GL context with the preview's programs; :meth:`render` draws one frame."""

    def __init__(self, ctx=None) -> None:
        import moderngl

        self.mgl = moderngl
        self.ctx = ctx or create_context(430)
        self.shade = self.ctx.program(vertex_shader=_VERTEX, fragment_shader=_SHADE)
        self.z0 = self.ctx.program(vertex_shader=_VERTEX, fragment_shader=_SHADOW_Z0)
        self.layers = self.ctx.program(vertex_shader=_VERTEX, fragment_shader=_SHADOW_LAYERS)
        self.box = self.ctx.buffer(_box().tobytes())

    def _vao(self, prog, inst):
        fmt, names = [], []
        for name, k in _ATTRS:
            if name in prog:
                fmt.append(f"{k}f")
                names.append(name)
            else:
                fmt.append(f"{4 * k}x")
        return self.ctx.vertex_array(prog, [(self.box, "3f 3f", "in_corner", "in_face"),
                                            (inst, " ".join(fmt) + "/i", *names)])

    @staticmethod
    def _set(prog, name, value):
        if name in prog:
            prog[name].value = value

    def _draw(self, prog, inst, n, cam: Camera, target, clear, blend, equation, margin=0.0):
        mgl = self.mgl
        fbo = self.ctx.framebuffer(color_attachments=[target])
        fbo.use()
        self.ctx.viewport = (0, 0, cam.width, cam.height)
        fbo.clear(*clear)
        self.ctx.disable(mgl.DEPTH_TEST | mgl.CULL_FACE)
        self.ctx.enable(mgl.BLEND)
        self.ctx.enable_direct(GL_DEPTH_CLAMP)
        self.ctx.blend_func = blend
        self.ctx.blend_equation = equation
        prog["u_viewproj"].write(_flipped_viewproj(cam).T.astype(np.float32).tobytes())
        prog["u_cam"].write(camera_vectors(cam).tobytes())
        self._set(prog, "u_margin", margin)
        if n:
            vao = self._vao(prog, inst)
            vao.render(mgl.TRIANGLES, instances=n)
            vao.release()
        self.ctx.finish()
        fbo.release()

    def render(self, slices: Slices, camera: Camera, light: Light | None = None, *, shading: str = "kajiya-kay",
               shadows: bool = True, background=(0.0, 0.0, 0.0, 0.0), specular: float = 0.3, exponent: float = 32.0,
               diffuse: float = 1.0, shadow_size: int | None = None, shadow_delta: float | None = None,
               opacity: float = DEFAULT_OPACITY) -> Image:
        mgl = self.mgl
        light = light or Light()
        one_of("shading", shading, SHADINGS)
        if shadow_size is None:
            shadow_size = default_shadow_size(camera.width, camera.height)
        bg = np.asarray(background, np.float64).reshape(-1)
        bg = np.append(bg, 1.0) if bg.shape == (3,) else bg
        t0 = time.perf_counter()
        n = len(slices)
        ok = (slices.radius > 0) & (slices.spacing > 0) if n else np.zeros(0, bool)
        index = np.flatnonzero(ok)
        order = index[np.argsort(sort_keys(slices, camera)[index], kind="stable")[::-1]]
        inst_data = self._instances(slices)
        m = len(order)
        inst = self.ctx.buffer(inst_data[order].tobytes() if m else np.zeros(_INSTANCE_FLOATS, np.float32).tobytes())
        th, tw = slices.profile.shape
        tex = self.ctx.texture((tw, th), 4, slices.profile.rgba().astype(np.float32).tobytes(), dtype="f4")
        tex.filter = (mgl.NEAREST, mgl.NEAREST)
        ct = chord_table(slices.profile)
        na, nq, ns = ct.shape
        chords = self.ctx.texture3d((ns + 1, nq, na), 1, ct.table.tobytes(), dtype="f4")
        chords.filter = (mgl.NEAREST, mgl.NEAREST)
        kappa = ct.kappa(opacity)
        timings = {"sort": time.perf_counter() - t0}
        z0_tex = self.ctx.texture((1, 1), 1, np.full(1, NO_HIT, np.float32).tobytes(), dtype="f4")
        layers_tex = self.ctx.texture((1, 1), 4, np.zeros(4, np.float32).tobytes(), dtype="f4")
        lmap = np.zeros((3, 4))
        smap = None
        if shadows and m:
            t0 = time.perf_counter()
            stats = slice_stats(slices)
            smap = shadow_map_geometry(*slab_box(stats), stats.max_radius, light, int(shadow_size), shadow_delta)
            lmap = camera_affine(smap.camera)
            z0_tex.release()
            layers_tex.release()
            z0_tex, layers_tex = self._shadow_map(inst_data[index], smap, chords, kappa)
            timings["shadows"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        p = self.shade
        tex.use(0)
        z0_tex.use(1)
        layers_tex.use(2)
        chords.use(3)
        for name, unit in (("u_tex", 0), ("u_z0", 1), ("u_layers", 2), ("u_chords", 3)):
            self._set(p, name, unit)
        self._set(p, "u_kappa", float(kappa))
        self._set(p, "u_ks_p_kd", (float(specular), float(exponent), float(diffuse), 0.0))
        self._set(p, "u_to_light", (*map(float, light.to_light), float(light.ambient)))
        self._set(p, "u_light_rgb", tuple(float(c) * light.intensity for c in light.color))
        self._set(p, "u_mode", SHADINGS[shading])
        self._set(p, "u_shadows", int(smap is not None))
        self._set(p, "u_shadow_size", int(smap.size if smap else 1))
        self._set(p, "u_delta", float(smap.delta if smap else 1.0))
        if "u_lmap" in p:
            p["u_lmap"].write(lmap.astype(np.float32).tobytes())
        w, h = camera.width, camera.height
        target = self.ctx.texture((w, h), 4, dtype="f4")
        pre = (bg[0] * bg[3], bg[1] * bg[3], bg[2] * bg[3], bg[3])
        self._draw(p, inst, m, camera, target, pre, (mgl.ONE, mgl.ONE_MINUS_SRC_ALPHA), mgl.FUNC_ADD,
                   margin=FOOTPRINT_REACH)
        rgba = np.frombuffer(target.read(), np.float32).reshape(h, w, 4).copy()
        timings["compositing"] = time.perf_counter() - t0
        for obj in (target, tex, chords, z0_tex, layers_tex, inst):
            obj.release()
        bg_a = bg[3]
        trans = np.where(bg_a < 1, (1 - rgba[..., 3]) / max(1 - bg_a, 1e-12), 0.0)
        coverage = np.clip(1 - trans, 0, 1) if bg_a < 1 else np.full((h, w), np.nan, np.float32)
        return Image(rgba, np.full((h, w), np.inf, np.float32), coverage, timings=timings)

    @staticmethod
    def _instances(slices: Slices) -> np.ndarray:
        n = len(slices)
        if n == 0:
            return np.zeros((0, _INSTANCE_FLOATS), np.float32)
        f = slices.frames
        ras = np.stack([slices.radius, slices.alpha, slices.spacing], axis=1)
        near, z_far = slab_planes(slices, np.float32)
        return np.ascontiguousarray(np.concatenate(
            [slices.centers, f[:, 0], f[:, 1], f[:, 2], ras, slices.yarn_color[slices.yarn], near, z_far[:, None]],
            axis=1), np.float32)

    def _shadow_map(self, inst_data, smap, chords, kappa):
        mgl = self.mgl
        cam = smap.camera
        s = smap.size
        inst = self.ctx.buffer(inst_data.tobytes())
        chords.use(3)
        z0 = self.ctx.texture((s, s), 1, dtype="f4")
        for prog in (self.z0, self.layers):
            self._set(prog, "u_chords", 3)
            self._set(prog, "u_kappa", float(kappa))
        self._draw(self.z0, inst, len(inst_data), cam, z0, (NO_HIT, 0, 0, 0), (mgl.ONE, mgl.ONE), mgl.MIN)
        layers = self.ctx.texture((s, s), 4, dtype="f4")
        z0.use(1)
        self._set(self.layers, "u_z0", 1)
        self._set(self.layers, "u_delta", float(smap.delta))
        self._draw(self.layers, inst, len(inst_data), cam, layers, (0, 0, 0, 0), (mgl.ONE, mgl.ONE), mgl.FUNC_ADD)
        inst.release()
        for t in (z0, layers):
            t.filter = (mgl.NEAREST, mgl.NEAREST)
        return z0, layers


_shared: dict = {}


def gl_preview(slices: Slices, camera: Camera, light: Light | None = None, **kw) -> Image:
    """Render ``slices`` with the GL build (a shared context per process); options as
    :meth:`GLPreview.render`, a subset of :func:`clvox.preview`'s."""
    if not isinstance(slices, Slices):
        raise InputError(f"gl_preview needs clvox.Slices, got {type(slices).__name__}")
    if "gl" not in _shared:
        _shared["gl"] = GLPreview()
    return _shared["gl"].render(slices, camera, light, **kw)
