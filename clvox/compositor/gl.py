"""The paper's own preview in OpenGL (section 4): slices sorted on the host and drawn back to
front as instanced quads with GL alpha blending and the Kajiya-Kay fragment shader.

It implements the maths of ``kernels/compositor/composite.cl`` with GL's own machinery, so that the two can
be compared image to image (``tests/compositor/test_gl_preview.py``):

- order: the same float32 keys (squared eye distance; orthographic: view depth), a stable
  ascending sort, drawn in reverse (back to front) with ``glBlendFunc(ONE, ONE_MINUS_SRC_ALPHA)``
  on premultiplied fragments: exactly the reverse of the compositor's front-to-back order;
- coverage and interpolation: GL rasterization without multisampling, fragments at pixel
  centres, local slice coordinates interpolated perspective-correctly, near/far clipping;
- texture: ``texelFetch`` of the nearest texel with clamp to edge, the compositor's formula;
- shading: the same Kajiya-Kay expression, E = normalize(eye - fragment) (orthographic: -forward);
- shadows: the same deep opacity map, built in two light passes: the first-hit depth z0 with
  ``GL_MIN`` blending into R32F, then the four layer sums with additive blending into RGBA32F;
  the main pass reads it with ``texelFetch`` and the same bilinear weighting.

Differences: GL blends every slice (no early termination: at most ``t_min`` = 1e-4 apart) and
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
from ..types.camera import Camera, Light
from ..types.image import Image
from ..types.slices import Slices
from .common import SHADINGS, camera_affine, shadow_map_geometry, sort_keys

NO_HIT = 3.0e38

_VERTEX = """
#version 430
in vec2 in_corner;
in vec3 in_center, in_side, in_up, in_fwd, in_ras, in_color;
uniform mat4 u_viewproj;
out vec2 v_local;
out vec3 v_world;
flat out vec3 v_ta, v_tb, v_tc, v_n, v_color;
void main() {
    float r = in_ras.x, ca = 1.0 - cos(in_ras.y), sa = sin(in_ras.y);
    vec3 p = in_center + r * (in_corner.x * in_side + in_corner.y * in_up);
    v_local = in_corner;
    v_world = p;
    v_ta = r * (ca * in_side + sa * in_up);
    v_tb = r * (ca * in_up - sa * in_side);
    v_tc = in_ras.z * in_fwd;
    v_n = in_fwd;
    v_color = in_color;
    gl_Position = u_viewproj * vec4(p, 1.0);
}
"""

_COMMON = """
#version 430
in vec2 v_local;
in vec3 v_world;
flat in vec3 v_ta, v_tb, v_tc, v_n, v_color;
uniform sampler2D u_tex;
vec4 profile_texel() {
    ivec2 size = textureSize(u_tex, 0);
    int col = clamp(int(floor((v_local.x * 0.5 + 0.5) * float(size.x))), 0, size.x - 1);
    int row = clamp(int(floor((v_local.y * 0.5 + 0.5) * float(size.y))), 0, size.y - 1);
    return texelFetch(u_tex, ivec2(col, row), 0);
}
"""

_SHADE = _COMMON + """
uniform vec4 u_ks_p_kd;      // specular, exponent, diffuse
uniform vec4 u_to_light;     // L, ambient
uniform vec3 u_light_rgb;
uniform vec3 u_eye, u_fwd;
uniform int u_ortho, u_mode, u_shadows, u_shadow_size;
uniform float u_delta;
uniform vec4 u_lmap[3];
uniform sampler2D u_z0, u_layers;
out vec4 frag;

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

float shadow_transmittance(vec3 p) {
    float lx = dot(u_lmap[0].xyz, p) + u_lmap[0].w - 0.5;
    float ly = dot(u_lmap[1].xyz, p) + u_lmap[1].w - 0.5;
    float lz = dot(u_lmap[2].xyz, p) + u_lmap[2].w;
    float fx = floor(lx), fy = floor(ly), wx = lx - fx, wy = ly - fy;
    int s = u_shadow_size;
    int ix = int(clamp(fx, -1.0, float(s))), iy = int(clamp(fy, -1.0, float(s)));
    int x0 = clamp(ix, 0, s - 1), x1 = clamp(ix + 1, 0, s - 1), y0 = clamp(iy, 0, s - 1), y1 = clamp(iy + 1, 0, s - 1);
    float s00 = exp(-layer_tau(ivec2(x0, y0), lz)), s10 = exp(-layer_tau(ivec2(x1, y0), lz));
    float s01 = exp(-layer_tau(ivec2(x0, y1), lz)), s11 = exp(-layer_tau(ivec2(x1, y1), lz));
    return mix(mix(s00, s10, wx), mix(s01, s11, wx), wy);
}

void main() {
    vec4 texel = profile_texel();
    float a = texel.a;
    if (!(a > 0.0)) discard;
    vec3 albedo = texel.rgb * v_color;
    vec3 t = v_local.x * v_ta + v_local.y * v_tb + v_tc;
    float l2 = dot(t, t);
    t = l2 > 1e-30 ? t * inversesqrt(l2) : v_n;
    vec3 e = u_ortho != 0 ? -u_fwd : normalize(u_eye - v_world);
    float shadow = u_shadows != 0 ? shadow_transmittance(v_world) : 1.0;
    vec3 col;
    if (u_mode == 0) {
        vec3 l = u_to_light.xyz;
        float tl = dot(t, l), te = dot(t, e);
        float sin_tl = sqrt(max(0.0, 1.0 - tl * tl)), sin_te = sqrt(max(0.0, 1.0 - te * te));
        float cone = max(0.0, sin_tl * sin_te - tl * te);
        float spec = cone > 0.0 ? pow(cone, u_ks_p_kd.y) : 0.0;
        vec3 lit = u_light_rgb * shadow;
        col = albedo * (u_to_light.w + u_ks_p_kd.z * sin_tl * lit) + u_ks_p_kd.x * spec * lit;
    } else if (u_mode == 1) {
        col = albedo;
    } else {
        col = abs(t);
    }
    frag = vec4(col * a, a);
}
"""

_SHADOW_Z0 = _COMMON + """
uniform vec3 u_eye, u_fwd;
out vec4 frag;
void main() {
    if (!(profile_texel().a > 0.0)) discard;
    frag = vec4(dot(v_world - u_eye, u_fwd), 0.0, 0.0, 0.0);
}
"""

_SHADOW_LAYERS = _COMMON + """
uniform vec3 u_eye, u_fwd;
uniform float u_delta;
uniform sampler2D u_z0;
out vec4 frag;
void main() {
    float a = profile_texel().a;
    if (!(a > 0.0)) discard;
    float z = dot(v_world - u_eye, u_fwd);
    float first = texelFetch(u_z0, ivec2(gl_FragCoord.xy), 0).r;
    float sigma = -log(1.0 - min(a, 0.999999));
    vec4 bound = first + u_delta * vec4(1.0, 2.0, 3.0, 4.0);
    frag = sigma * vec4(lessThan(vec4(z), bound));
}
"""

_ATTRS = ("in_center", "in_side", "in_up", "in_fwd", "in_ras", "in_color")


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
        self.corners = self.ctx.buffer(np.array([-1, -1, 1, -1, -1, 1, 1, 1], np.float32).tobytes())

    def _vao(self, prog, inst):
        fmt, names = [], []
        for name in _ATTRS:
            if name in prog:
                fmt.append("3f")
                names.append(name)
            else:
                fmt.append("12x")
        return self.ctx.vertex_array(prog, [(self.corners, "2f", "in_corner"), (inst, " ".join(fmt) + "/i", *names)])

    @staticmethod
    def _set(prog, name, value):
        if name in prog:
            prog[name].value = value

    def _draw(self, prog, inst, n, cam: Camera, target, clear, blend, equation):
        mgl = self.mgl
        fbo = self.ctx.framebuffer(color_attachments=[target])
        fbo.use()
        self.ctx.viewport = (0, 0, cam.width, cam.height)
        fbo.clear(*clear)
        self.ctx.disable(mgl.DEPTH_TEST | mgl.CULL_FACE)
        self.ctx.enable(mgl.BLEND)
        self.ctx.blend_func = blend
        self.ctx.blend_equation = equation
        prog["u_viewproj"].write(_flipped_viewproj(cam).T.astype(np.float32).tobytes())
        if n:
            vao = self._vao(prog, inst)
            vao.render(mgl.TRIANGLE_STRIP, instances=n)
            vao.release()
        self.ctx.finish()
        fbo.release()

    def render(self, slices: Slices, camera: Camera, light: Light | None = None, *, shading: str = "kajiya-kay",
               shadows: bool = True, background=(0.0, 0.0, 0.0, 0.0), specular: float = 0.3, exponent: float = 32.0,
               diffuse: float = 1.0, shadow_size: int = 512, shadow_delta: float | None = None) -> Image:
        mgl = self.mgl
        light = light or Light()
        one_of("shading", shading, SHADINGS)
        bg = np.asarray(background, np.float64).reshape(-1)
        bg = np.append(bg, 1.0) if bg.shape == (3,) else bg
        t0 = time.perf_counter()
        n = len(slices)
        order = np.argsort(sort_keys(slices, camera), kind="stable")[::-1] if n else np.zeros(0, np.int64)
        inst_data = self._instances(slices)
        inst = self.ctx.buffer(inst_data[order].tobytes() if n else np.zeros(18, np.float32).tobytes())
        th, tw = slices.profile.shape
        tex = self.ctx.texture((tw, th), 4, slices.profile.rgba().astype(np.float32).tobytes(), dtype="f4")
        tex.filter = (mgl.NEAREST, mgl.NEAREST)
        timings = {"sort": time.perf_counter() - t0}
        z0_tex = self.ctx.texture((1, 1), 1, np.full(1, NO_HIT, np.float32).tobytes(), dtype="f4")
        layers_tex = self.ctx.texture((1, 1), 4, np.zeros(4, np.float32).tobytes(), dtype="f4")
        lmap = np.zeros((3, 4))
        smap = None
        if shadows and n:
            t0 = time.perf_counter()
            stats = slice_stats(slices)
            smap = shadow_map_geometry(stats.lo, stats.hi, stats.max_radius, light, int(shadow_size), shadow_delta)
            lmap = camera_affine(smap.camera)
            z0_tex.release()
            layers_tex.release()
            z0_tex, layers_tex = self._shadow_map(slices, inst_data, smap, tex)
            timings["shadows"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        p = self.shade
        tex.use(0)
        z0_tex.use(1)
        layers_tex.use(2)
        for name, unit in (("u_tex", 0), ("u_z0", 1), ("u_layers", 2)):
            self._set(p, name, unit)
        self._set(p, "u_ks_p_kd", (float(specular), float(exponent), float(diffuse), 0.0))
        self._set(p, "u_to_light", (*map(float, light.to_light), float(light.ambient)))
        self._set(p, "u_light_rgb", tuple(float(c) * light.intensity for c in light.color))
        self._set(p, "u_eye", tuple(map(float, camera.eye)))
        self._set(p, "u_fwd", tuple(map(float, camera.basis()[2])))
        self._set(p, "u_ortho", int(camera.projection == "orthographic"))
        self._set(p, "u_mode", SHADINGS[shading])
        self._set(p, "u_shadows", int(smap is not None))
        self._set(p, "u_shadow_size", int(smap.size if smap else 1))
        self._set(p, "u_delta", float(smap.delta if smap else 1.0))
        if "u_lmap" in p:
            p["u_lmap"].write(lmap.astype(np.float32).tobytes())
        w, h = camera.width, camera.height
        target = self.ctx.texture((w, h), 4, dtype="f4")
        pre = (bg[0] * bg[3], bg[1] * bg[3], bg[2] * bg[3], bg[3])
        self._draw(p, inst, n, camera, target, pre, (mgl.ONE, mgl.ONE_MINUS_SRC_ALPHA), mgl.FUNC_ADD)
        rgba = np.frombuffer(target.read(), np.float32).reshape(h, w, 4).copy()
        timings["compositing"] = time.perf_counter() - t0
        for obj in (target, tex, z0_tex, layers_tex, inst):
            obj.release()
        bg_a = bg[3]
        trans = np.where(bg_a < 1, (1 - rgba[..., 3]) / max(1 - bg_a, 1e-12), 0.0)
        coverage = np.clip(1 - trans, 0, 1) if bg_a < 1 else np.full((h, w), np.nan, np.float32)
        return Image(rgba, np.full((h, w), np.inf, np.float32), coverage, timings=timings)

    @staticmethod
    def _instances(slices: Slices) -> np.ndarray:
        n = len(slices)
        if n == 0:
            return np.zeros((0, 18), np.float32)
        f = slices.frames
        ras = np.stack([slices.radius, slices.alpha, slices.spacing], axis=1)
        return np.ascontiguousarray(np.concatenate(
            [slices.centers, f[:, 0], f[:, 1], f[:, 2], ras, slices.yarn_color[slices.yarn]], axis=1), np.float32)

    def _shadow_map(self, slices, inst_data, smap, tex):
        mgl = self.mgl
        cam = smap.camera
        s = smap.size
        inst = self.ctx.buffer(inst_data.tobytes())
        tex.use(0)
        z0 = self.ctx.texture((s, s), 1, dtype="f4")
        for prog in (self.z0, self.layers):
            self._set(prog, "u_tex", 0)
            self._set(prog, "u_eye", tuple(map(float, cam.eye)))
            self._set(prog, "u_fwd", tuple(map(float, cam.basis()[2])))
        self._draw(self.z0, inst, len(slices), cam, z0, (NO_HIT, 0, 0, 0), (mgl.ONE, mgl.ONE), mgl.MIN)
        layers = self.ctx.texture((s, s), 4, dtype="f4")
        z0.use(1)
        self._set(self.layers, "u_z0", 1)
        self._set(self.layers, "u_delta", float(smap.delta))
        self._draw(self.layers, inst, len(slices), cam, layers, (0, 0, 0, 0), (mgl.ONE, mgl.ONE), mgl.FUNC_ADD)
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
