"""What a GL implementation does where the GL specification leaves it free: measured, not assumed.

- ``sample_positions``: ``glGetMultisamplefv(GL_SAMPLE_POSITION)`` for every sample count the
  context offers (:func:`clvox.gl.context.supported_sample_counts`), in a framebuffer with a
  colour attachment, and (:meth:`Prober.positions`) in the attachment-less one the voxelizer
  draws into; the two orders can differ (NVIDIA's 16x).
- ``coverage_positions``: where the samples of each coverage mask bit (``gl_SampleMaskIn``) lie,
  measured from coverage alone: half-planes whose edges sweep each pixel in steps of 1/64 pixel,
  between the positions of a 1/64 lattice (no ties), tell each bit's x and y. This, not what
  GL reports, is what the other probes and the OpenCL rule sets use.
- ``fill_rule``: which edges own the samples that lie exactly on them. Triangles with vertices on
  a 1/16-pixel lattice (so that edges pass exactly through sample positions) are drawn into a
  small framebuffer without attachments; the fragment shader ORs ``gl_SampleMaskIn`` into a
  buffer per pixel. The coverage is compared with exact integer edge functions under each of
  the four rules "an edge owns its samples when the interior lies to its right/left (a left/right
  edge), or for a horizontal edge above/below it (a bottom/top edge)", in GL window coordinates
  (origin lower left, y up). The rule with no mismatch is the implementation's.
- ``centroid_rule``: where ``centroid`` varyings of partially covered pixels are evaluated; each
  pixel's value is matched against the candidates "the first covered sample (lowest index)",
  "the last covered sample", "the mean of the covered samples" and "the pixel centre". The
  triangles' vertices lie on the 1/256 lattice, so that snapping moves none: an implementation
  that interpolates from the snapped vertices (NVIDIA) gives the same values as one that does not.
- ``snapping``: how vertex window coordinates are rounded (to 1/256 pixel, nearest even, is what
  clvox assumes): random triangles off the lattice against the model under several roundings.
- ``center_extrapolates``: whether plain varyings of partially covered pixels are taken at the
  pixel centre even when it lies outside the primitive.

Drawing uses the voxelizer's viewport (-V/2, -V/2, V, V) with V a power of two, so window
coordinates are exactly the ones the vertex shader writes.
"""
from __future__ import annotations

import numpy as np

from .context import sample_positions, supported_sample_counts

SIZE = 8        # framebuffer pixels per side
VIEWPORT = 32   # V: window = ndc * V / 2
LATTICE = 16    # vertices on a 1/16-pixel lattice (sample positions of 1x-16x lie on it)
SWEEP = 64      # coverage_positions: edge steps per pixel (positions of up to 32x lie on the 1/SWEEP lattice)
RULES = {"left-bottom": (True, True), "left-top": (True, False), "right-bottom": (False, True),
         "right-top": (False, False)}

_VS = f"""#version 430
in vec2 win;
out vec2 wp;
centroid out vec2 wc;
void main() {{ wp = win; wc = win; gl_Position = vec4(win * (2.0 / {VIEWPORT}.0), 0.0, 1.0); }}
"""
_FS = f"""#version 430
layout(std430, binding = 0) buffer Mask {{ uint mask[]; }};
layout(std430, binding = 1) buffer Count {{ uint count[]; }};
layout(std430, binding = 2) buffer Centroid {{ vec2 centroid_pos[]; }};
layout(std430, binding = 3) buffer Center {{ vec2 center_pos[]; }};
in vec2 wp;
centroid in vec2 wc;
void main() {{
    ivec2 p = ivec2(gl_FragCoord.xy);
    if (p.x >= {SIZE} || p.y >= {SIZE}) return;
    int i = p.y * {SIZE} + p.x;
    atomicOr(mask[i], uint(gl_SampleMaskIn[0]));
    atomicAdd(count[i], 1u);
    centroid_pos[i] = wc;
    center_pos[i] = wp;
}}
"""


class Prober:
    """Draws triangles given in window coordinates and reads back per-pixel coverage."""

    def __init__(self, ctx) -> None:
        self.ctx = ctx
        with ctx:
            self.prog = ctx.program(vertex_shader=_VS, fragment_shader=_FS)

    def positions(self, samples: int) -> dict:
        """What GL reports while the probe's attachment-less framebuffer of ``samples`` samples is
        bound (the kind the voxelizer draws into): ``{"gl_samples": GL_SAMPLES, "positions": the
        sample positions, or None where GL_SAMPLES is not ``samples``}``. (llvmpipe reports
        GL_SAMPLES 0 there although it rasterizes with the samples asked for; the coverage probes
        show which positions it uses.)"""
        with self.ctx:
            return self._positions(samples)

    def _positions(self, samples: int) -> dict:
        import ctypes

        from .context import GL_SAMPLE_POSITION, GL_SAMPLES, gl_function

        fbo = self.ctx.empty_framebuffer((SIZE, SIZE), samples=0 if samples == 1 else samples)
        try:
            fbo.use()
            n = ctypes.c_int(0)
            get = gl_function("glGetIntegerv", None, ctypes.c_uint, ctypes.POINTER(ctypes.c_int))
            get(GL_SAMPLES, ctypes.byref(n))
            if samples == 1 or n.value != samples:
                return {"gl_samples": n.value, "positions": None}
            fn = gl_function("glGetMultisamplefv", None, ctypes.c_uint, ctypes.c_uint, ctypes.POINTER(ctypes.c_float))
            out = []
            for i in range(samples):
                v = (ctypes.c_float * 2)()
                fn(GL_SAMPLE_POSITION, i, v)
                out.append([v[0], v[1]])
            return {"gl_samples": n.value, "positions": out}
        finally:
            fbo.release()

    def coverage_positions(self, samples: int) -> np.ndarray:
        """(samples, 2) positions in pixels of the samples of coverage mask bits 0, 1, ... in the
        probe's attachment-less framebuffer (the module docstring says how); cached per count."""
        cache = self.__dict__.setdefault("_coverage", {})
        if samples not in cache:
            cache[samples] = np.stack([self._sweep(samples, axis) for axis in (0, 1)], axis=1)
        return cache[samples]

    def _sweep(self, samples: int, axis: int) -> np.ndarray:
        """Per mask bit, its coordinate along ``axis`` (0 x, 1 y): the pixels (2i, 2j) each get a
        rectangle that covers the pixel from the edge at (m + 1/2) / SWEEP on (m = -1 ... SWEEP - 1)
        and 2/256 pixel beyond its other sides (the odd rows and columns keep neighbours apart);
        a bit is set in as many of them as the steps below its coordinate, SWEEP x + 1."""
        cells = [(2 * i, 2 * j) for j in range(SIZE // 2) for i in range(SIZE // 2)]
        steps = list(range(-1, SWEEP))
        hits = np.zeros(samples, np.int64)
        pad = 2 / 256
        for first in range(0, len(steps), len(cells)):
            tris, where = [], []
            for (px, py), m in zip(cells, steps[first:first + len(cells)]):
                lo = (m + 0.5) / SWEEP
                x0, x1, y0, y1 = (px + lo, px + 1 + pad, py - pad, py + 1 + pad) if axis == 0 else \
                    (px - pad, px + 1 + pad, py + lo, py + 1 + pad)
                tris += [(x0, y0), (x1, y0), (x1, y1), (x0, y0), (x1, y1), (x0, y1)]
                where.append((px, py))
            mask = self.draw(np.array(tris), samples)["mask"]
            for px, py in where:
                hits += (int(mask[py, px]) >> np.arange(samples)) & 1
        return (hits - 1) / SWEEP

    def draw(self, triangles, samples: int) -> dict:
        """Per pixel (SIZE x SIZE, row 0 at the bottom): OR of the sample masks, number of
        fragments, last centroid and centre varyings (window coordinates); ``triangles``:
        (3k, 2) or (k, 3, 2) window coordinates."""
        with self.ctx:
            return self._draw(triangles, samples)

    def _draw(self, triangles, samples: int) -> dict:
        import moderngl

        ctx = self.ctx
        n = SIZE * SIZE
        bufs = [ctx.buffer(reserve=4 * n), ctx.buffer(reserve=4 * n), ctx.buffer(reserve=8 * n),
                ctx.buffer(reserve=8 * n)]
        for i, b in enumerate(bufs):
            b.clear()
            b.bind_to_storage_buffer(i)
        fbo = ctx.empty_framebuffer((SIZE, SIZE), samples=0 if samples == 1 else samples)
        vb = ctx.buffer(np.asarray(triangles, np.float32).reshape(-1, 2).tobytes())
        vao = ctx.vertex_array(self.prog, [(vb, "2f", "win")])
        try:
            fbo.use()
            ctx.viewport = (-VIEWPORT // 2, -VIEWPORT // 2, VIEWPORT, VIEWPORT)
            ctx.disable(moderngl.DEPTH_TEST | moderngl.CULL_FACE | moderngl.BLEND)
            vao.render(moderngl.TRIANGLES)
            ctx.memory_barrier()
            ctx.finish()
            out = {"mask": np.frombuffer(bufs[0].read(), np.uint32).reshape(SIZE, SIZE).copy(),
                   "count": np.frombuffer(bufs[1].read(), np.uint32).reshape(SIZE, SIZE).copy(),
                   "centroid": np.frombuffer(bufs[2].read(), np.float32).reshape(SIZE, SIZE, 2).copy(),
                   "center": np.frombuffer(bufs[3].read(), np.float32).reshape(SIZE, SIZE, 2).copy()}
        finally:
            for r in (vao, vb, fbo, *bufs):
                r.release()
        return out


SNAPS = {  # window coordinate (pixels) -> integer in 1/256 pixel
    "nearest-even 1/256": lambda v: np.rint(np.asarray(v, np.float64) * 256),
    "nearest-up 1/256": lambda v: np.floor(np.asarray(v, np.float64) * 256 + 0.5),
    "truncate 1/256": lambda v: np.floor(np.asarray(v, np.float64) * 256),
    "nearest-even 1/16": lambda v: np.rint(np.asarray(v, np.float64) * 16) * 16,
}


def model_coverage(tri: np.ndarray, positions: np.ndarray, left: bool, bottom: bool,
                   snap: str = "nearest-even 1/256") -> np.ndarray:
    """Sample masks (SIZE, SIZE) of triangle ``tri`` (3, 2) (window coordinates) by exact
    integer edge functions on vertices snapped by ``snap`` (see SNAPS), samples at ``positions``
    (n, 2) within each pixel; an edge owns its samples when it is a left (``left``) or right edge,
    and, when horizontal, a bottom (``bottom``) or top edge."""
    q = 256
    X = SNAPS[snap](np.asarray(tri)[:, 0]).astype(np.int64)
    Y = SNAPS[snap](np.asarray(tri)[:, 1]).astype(np.int64)
    P = np.rint(np.asarray(positions, np.float64) * q).astype(np.int64)
    px, py = np.meshgrid(np.arange(SIZE), np.arange(SIZE))
    mask = np.zeros((SIZE, SIZE), np.uint32)
    d = (X[1] - X[0]) * (Y[2] - Y[0]) - (Y[1] - Y[0]) * (X[2] - X[0])
    if d == 0:
        return mask
    sg = 1 if d > 0 else -1
    for k, (sx, sy) in enumerate(P):
        x, y = px * q + sx, py * q + sy
        inside = np.ones((SIZE, SIZE), bool)
        for e in range(3):
            x0, y0, x1, y1 = X[e], Y[e], X[(e + 1) % 3], Y[(e + 1) % 3]
            a, b = -(y1 - y0) * sg, (x1 - x0) * sg  # E = a (x - x0) + b (y - y0), > 0 inside
            E = a * (x - x0) + b * (y - y0)
            owns = (a > 0 if left else a < 0) or (a == 0 and (b > 0 if bottom else b < 0))
            inside &= (E > 0) | ((E == 0) & owns)
        mask |= inside.astype(np.uint32) << np.uint32(k)
    return mask


def _tie_triangles(rng, n: int, positions: np.ndarray) -> list[np.ndarray]:
    """Triangles on the lattice, in both windings: axis-aligned right triangles whose legs pass
    through sample rows and columns (exact ties), and general ones (ties on slanted edges)."""
    out = []
    grid = SIZE * LATTICE
    for i in range(n):
        if i % 2 == 0:
            (x0, y0), (x1, y1) = rng.integers(0, SIZE, (2, 2)) + positions[rng.integers(0, len(positions), 2)]
            tri = np.array([(x0, y0), (x1, y0), (x1, y1)])
        else:
            tri = rng.integers(0, grid, (3, 2)) / LATTICE
        out.append(tri[::-1] if rng.random() < 0.5 else tri)
    return out


def fill_rule(ctx, samples: int, n_triangles: int = 120, seed: int = 0, prober: Prober | None = None) -> dict:
    """The fill rule of ``ctx`` at ``samples`` samples: ``{"rule": name or None, "mismatches":
    {rule: triangles whose coverage differs}, "triangles": n, "tie_samples": samples on edges}``."""
    prober = prober or Prober(ctx)
    pos = prober.coverage_positions(samples)
    rng = np.random.default_rng(seed)
    bad = {name: 0 for name in RULES}
    ties = 0
    for tri in _tie_triangles(rng, n_triangles, pos):
        got = prober.draw(tri, samples)["mask"]
        masks = {name: model_coverage(tri, pos, *rule) for name, rule in RULES.items()}
        ties += int(sum(np.count_nonzero(masks[name] != masks["left-bottom"]) for name in RULES))
        for name, m in masks.items():
            bad[name] += int(not np.array_equal(got, m))
    exact = [name for name, v in bad.items() if v == 0]
    return {"rule": exact[0] if len(exact) == 1 else None, "mismatches": bad, "triangles": n_triangles,
            "pixels_where_rules_differ": ties}


def snapping(ctx, samples: int, rule: tuple[bool, bool], n_triangles: int = 120, seed: int = 3,
             prober: Prober | None = None) -> dict:
    """How vertex window coordinates are snapped: triangles with vertices on a 1/1024-pixel
    lattice (a quarter of them exactly half-way between two 1/256 steps) are compared with the
    model under each of :data:`SNAPS` and the fill rule ``rule`` (left, bottom):
    ``{"consistent": [names with no mismatch], "mismatches": {name: triangles}}``."""
    prober = prober or Prober(ctx)
    pos = prober.coverage_positions(samples)
    rng = np.random.default_rng(seed)
    bad = {name: 0 for name in SNAPS}
    for i in range(n_triangles):
        tri = rng.integers(0, SIZE * 1024, (3, 2)) / 1024.0
        if i % 4 == 0:
            tri = (np.floor(tri * 256) + 0.5) / 256
        got = prober.draw(tri, samples)["mask"]
        for name in SNAPS:
            bad[name] += int(not np.array_equal(got, model_coverage(tri, pos, *rule, snap=name)))
    return {"consistent": [name for name, v in bad.items() if v == 0], "mismatches": bad, "triangles": n_triangles}


TOLERANCE = 1e-3  # pixels: a varying at a candidate point (candidates lie 1/16 pixel or more apart)


def _on_subpixels(tri: np.ndarray) -> np.ndarray:
    """``tri`` with its vertices moved to the nearest 1/256 pixel, where snapping leaves them."""
    return np.rint(np.asarray(tri, np.float64) * 256) / 256


def centroid_rule(ctx, samples: int, n_triangles: int = 150, seed: int = 1, prober: Prober | None = None) -> dict:
    """Where centroid varyings of partially covered pixels are evaluated: ``{"rule": name or
    None, "matches": {candidate: pixels}, "partial_pixels": n, "full_pixels_at_centre": bool}``.
    The candidates: ``first covered sample``, ``last covered sample``, ``mean of covered samples``,
    ``pixel centre``; a pixel counts for every candidate it matches (to 1e-4 pixel)."""
    prober = prober or Prober(ctx)
    pos = prober.coverage_positions(samples)
    rng = np.random.default_rng(seed)
    names = ("first covered sample", "last covered sample", "mean of covered samples", "pixel centre")
    matches = {k: 0 for k in names}
    partial, full_ok, full = 0, 0, 0
    allmask = (1 << samples) - 1
    for _ in range(n_triangles):
        out = prober.draw(_on_subpixels(rng.uniform(0, SIZE, (3, 2))), samples)
        for py, px in zip(*np.nonzero(out["mask"])):
            if out["count"][py, px] != 1:
                continue  # two triangles shared the pixel: the stored varying is either one's
            m = int(out["mask"][py, px])
            got = out["centroid"][py, px].astype(np.float64) - (px, py)
            if m == allmask:
                full += 1
                full_ok += bool(np.allclose(got, 0.5, atol=TOLERANCE))
                continue
            partial += 1
            cov = [k for k in range(samples) if m >> k & 1]
            cands = (pos[cov[0]], pos[cov[-1]], pos[cov].mean(axis=0), np.array([0.5, 0.5]))
            for name, c in zip(names, cands):
                matches[name] += bool(np.allclose(got, c, atol=TOLERANCE))
    rule = next((k for k in names if partial and matches[k] == partial), None)
    return {"rule": rule, "matches": matches, "partial_pixels": partial,
            "full_pixels_at_centre": full_ok == full, "full_pixels": full}


def center_extrapolates(ctx, samples: int, n_triangles: int = 60, seed: int = 2,
                        prober: Prober | None = None) -> dict:
    """Whether plain varyings are taken at the pixel centre in every fragment (also where the
    centre lies outside the triangle): ``{"at_centre": bool, "pixels": n, "centre_outside": n}``."""
    prober = prober or Prober(ctx)
    rng = np.random.default_rng(seed)
    ok, n, outside = True, 0, 0
    for _ in range(n_triangles):
        tri = _on_subpixels(rng.uniform(0, SIZE, (3, 2)))
        out = prober.draw(tri, samples)
        for py, px in zip(*np.nonzero(out["mask"])):
            if out["count"][py, px] != 1:
                continue
            n += 1
            got = out["center"][py, px].astype(np.float64)
            ok &= bool(np.allclose(got, (px + 0.5, py + 0.5), atol=TOLERANCE))
            outside += int(not model_coverage(tri, np.array([[0.5, 0.5]]), True, True)[py, px])
    return {"at_centre": bool(ok), "pixels": n, "centre_outside": outside}


def probe(ctx) -> dict:
    """Everything above for every sample count ``ctx`` offers (1 = no multisampling)."""
    from .context import renderer

    prober = Prober(ctx)
    counts = supported_sample_counts(ctx)
    out = {"renderer": renderer(ctx), "version": ctx.info.get("GL_VERSION"), "sample_counts": counts,
           "sample_positions": {}, "fill_rule": {}, "centroid": {}, "center": {}}
    for s in counts:
        out["sample_positions"][str(s)] = sample_positions(ctx, s).tolist()
        out.setdefault("no_attachment_framebuffer", {})[str(s)] = prober.positions(s)
        out.setdefault("coverage_positions", {})[str(s)] = prober.coverage_positions(s).tolist()
        out["fill_rule"][str(s)] = fr = fill_rule(ctx, s, prober=prober)
        if fr["rule"] is not None:
            out.setdefault("snapping", {})[str(s)] = snapping(ctx, s, RULES[fr["rule"]], prober=prober)
        if s > 1:
            out["centroid"][str(s)] = centroid_rule(ctx, s, prober=prober)
            out["center"][str(s)] = center_extrapolates(ctx, s, prober=prober)
    return out
