"""The GL build of the voxelizer: the paper's OpenGL pipeline (sections 3.3-3.5, Fig. 6) as a
reference backend, ``clvox.voxelize(..., backend="gl")``.

Pipeline, per grid:

1. occupancy and page table: the OpenCL occupancy stage, :mod:`clvox.voxelizer.occupancy` (the same kernel,
   so GL and OpenCL allocate the same blocks by construction); its per-pass pixel counts say which
   slices each pass draws (culled slices, and in ``axes="dominant"`` the slices of other axes, are
   not drawn).
2. one instanced draw of the slice quads per pass axis (instance = slice; per-instance attributes
   centre, frame rows, radius, cos/sin of the twist step, spacing, yarn colour; two triangles
   (c0, c1, c2), (c0, c2, c3) by an index buffer, ``glDrawElementsInstanced``), orthographic along
   the pass axis, depth test, culling and blending off, into a framebuffer without attachments of
   ``msaa`` samples (GL 4.3 ``ARB_framebuffer_no_attachments``: the fragment shader does the
   work); a memory barrier after each pass. Interpolation: ``center`` plain varyings,
   ``centroid`` centroid varyings, ``sample`` per-sample shading.
3. the fragment shader (``kernels/voxelizer/voxelize.frag``) composes into the block pool with atomics,
   in one of two layouts: ``"bindless"`` (the paper's: one r32ui 3D image per block, handles in a
   buffer; needs ``GL_ARB_bindless_texture``) or ``"buffer"`` (a coarse integer 3D texture of block
   indices and one shader storage buffer per channel; everywhere, e.g. Mesa llvmpipe). A buffer
   layout pool larger than GL_MAX_SHADER_STORAGE_BLOCK_SIZE per channel is drawn chunk by chunk.
4. download and compaction on the host: blocks without a hit are dropped (the pool order of
   :func:`clvox.types.grid.compaction_order`, as the OpenCL backend leaves it), fixed-point sums become
   float32 means with the same float operations as the OpenCL ``finalize_sums`` kernel; if a voxel
   received more fragments than 16 fraction bits hold, the draws run again with fewer bits, the
   rule of the OpenCL backend.

Exactness. Corners and window coordinates are computed with the OpenCL kernel's float32
operations (``precise``); the viewport is (-V/2, -V/2, V, V) with V a power of two, so GL's
viewport transform returns exactly the window coordinate the vertex shader computed, and GL
snaps it to 1/256 pixel as the OpenCL side does. What GL does differently by nature: it
interpolates varyings (world position, texture coordinate) with its own plane equations, it
orders fragments as it likes (``density="last"``), and its fill rule and centroid rule are the
implementation's (see :mod:`clvox.gl.probe` and docs/gl.md).

Tiles. The raster is drawn in tiles of T x T pixels, one draw per tile (a single tile unless the
raster is wider than T): T is a power of two with T <= GL_MAX_FRAMEBUFFER_WIDTH/HEIGHT and a
viewport of V = 4T <= GL_MAX_VIEWPORT_DIMS, placed at (-2T, -2T) so that the tile's pixels
[0, T)^2 sit in its middle. The tile origin is an integer subtracted from the window coordinate,
exact in float32. No vertex of a slice that reaches into the tile lies outside the viewport as
long as a slice spans at most T pixels (checked): GL then clips nothing, which matters because
clipping splits triangles, and with MSAA every piece of a split pixel is a fragment of its own.
GL evaluates varyings relative to the window origin, so their rounding (not the coverage)
changes with the tile.
"""
from __future__ import annotations

import ctypes
import dataclasses
import time
from functools import lru_cache

import numpy as np

from ..checks import one_of
from ..errors import DeviceError, InputError, MemoryBudgetError
from ..files import kernel_dir
from ..gl.context import create_context, gl_function, has_extension, renderer
from ..types.grid import GridSpec, SparseGrid, compaction_order
from ..types.raster import (PassRaster, RasterSettings, fixed_point_bits, fixed_point_headroom, pass_plane, rerun_bits,
                            rule_set, rules_for_renderer)
from ..types.slices import Slices
from ..types.stats import VoxelizeStats
from .common import check_memory, compact_table, empty_fields, slice_curvature
from .occupancy import OccupancyStage
from .pages import aligned_zeros

LAYOUTS = ("auto", "buffer", "bindless")
CHANNELS = ("hits", "density", "albedo_r", "albedo_g", "albedo_b", "m_xx", "m_yy", "m_zz", "m_xy", "m_xz", "m_yz")
COUNTER_SLOTS = 32
GL_R32UI = 0x8236
GL_READ_WRITE = 0x88BA
GL_TRUE = 1
GL_SHADER_STORAGE_BUFFER_OFFSET_ALIGNMENT = 0x90DF
F = np.float32


@lru_cache(maxsize=None)
def _shader_source(name: str) -> str:
    return (kernel_dir() / "voxelizer" / name).read_text()


def _with_defines(source: str, defines: dict) -> str:
    """``source`` with a ``#define`` per entry after its ``#version`` line, and the
    ``INTERPOLATION`` placeholder replaced by ``defines["INTERPOLATION"]`` (a GLSL qualifier or "")."""
    head, rest = source[:source.index("#version")], source[source.index("#version"):]
    version, body = rest.split("\n", 1)
    interp = defines.get("INTERPOLATION", "")
    body = body.replace("INTERPOLATION ", f"{interp} " if interp else "")
    defs = "".join(f"#define {k} {v}\n" for k, v in defines.items() if k != "INTERPOLATION")
    return f"{head}{version}\n{defs}{body}"


def _is_pow2(n: int) -> bool:
    return n > 0 and not n & (n - 1)


class GLVoxelizer:
    """A headless GL 4.3 context with the voxelizer's programs (one per layout, interpolation and
    density mode, built on first use)."""

    def __init__(self, ctx=None) -> None:
        self.ctx = ctx if ctx is not None else create_context(430)
        self.renderer = renderer(self.ctx)
        self.bindless = has_extension(self.ctx, "GL_ARB_bindless_texture")
        info = self.ctx.info
        vp = info["GL_MAX_VIEWPORT_DIMS"]
        fb = (info.get("GL_MAX_FRAMEBUFFER_WIDTH", vp[0]), info.get("GL_MAX_FRAMEBUFFER_HEIGHT", vp[1]))
        lo = info.get("GL_VIEWPORT_BOUNDS_RANGE", (-2 * max(vp), 2 * max(vp) - 1))[0]
        tile = 1
        while 8 * tile <= min(vp) and 2 * tile <= min(fb) and -4 * tile >= lo:
            tile *= 2
        self.max_tile = tile
        self.max_ssbo_bytes = int(info.get("GL_MAX_SHADER_STORAGE_BLOCK_SIZE", 2**27))
        self.max_3d = int(info.get("GL_MAX_3D_TEXTURE_SIZE", 2048))
        with self.ctx:
            self.ssbo_align = _get_integer(GL_SHADER_STORAGE_BUFFER_OFFSET_ALIGNMENT) or 256
        self.bindless_variant = None
        self._programs = {}
        self._quad = None

    # -- programs -------------------------------------------------------------------------------
    def layout(self, layout: str) -> str:
        one_of("GL layout", layout, LAYOUTS)
        if layout == "auto":
            return "bindless" if self.bindless else "buffer"
        if layout == "bindless" and not self.bindless:
            raise DeviceError(f"{self.renderer} has no GL_ARB_bindless_texture: the bindless layout is not available; "
                              f"use layout='buffer'")
        return layout

    def program(self, layout: str, settings: RasterSettings):
        interp = {"center": "", "centroid": "centroid", "sample": "sample"}[settings.interpolation]
        key = (layout, interp, settings.density)
        prog = self._programs.get(key)
        if prog is not None:
            return prog
        defines = {"INTERPOLATION": interp, "DENSITY_MODE": settings.density_code}
        vert = _with_defines(_shader_source("voxelize.vert"), defines)
        if layout == "buffer":
            prog = self.ctx.program(vertex_shader=vert, fragment_shader=_with_defines(
                _shader_source("voxelize.frag"), {**defines, "LAYOUT_BINDLESS": 0}))
        else:
            errors = []
            variants = sorted((0, 1, 2), key=lambda v: v != self.bindless_variant)  # the last that compiled first
            for variant in variants:
                frag = _with_defines(_shader_source("voxelize.frag"),
                                     {**defines, "LAYOUT_BINDLESS": 1, "BINDLESS_VARIANT": variant})
                try:
                    prog = self.ctx.program(vertex_shader=vert, fragment_shader=frag)
                except Exception as exc:  # moderngl raises plain Errors with the compiler's log
                    errors.append(f"variant {variant}: {exc}")
                    continue
                self.bindless_variant = variant
                break
            if prog is None:
                raise DeviceError(f"{self.renderer} did not compile the bindless voxel shader: " + "; ".join(errors))
        self._programs[key] = prog
        return prog

    def _quad_buffers(self):
        if self._quad is None:
            corners = np.array([(-1, -1), (1, -1), (1, 1), (-1, 1)], F)
            index = np.array([0, 1, 2, 0, 2, 3], np.int32)
            self._quad = (self.ctx.buffer(corners.tobytes()), self.ctx.buffer(index.tobytes()))
        return self._quad

    # -- the draws ------------------------------------------------------------------------------
    def voxelize(self, slices: Slices, spec: GridSpec, settings: RasterSettings, page_table: np.ndarray,
                 pass_slices: list[np.ndarray], layout: str = "auto",
                 tile: int | None = None) -> tuple[np.ndarray, dict, dict]:
        """Draw every pass into a pool of the blocks of ``page_table`` and compose the grid.

        ``page_table`` int32 (cz, cy, cx) (-1 empty); ``pass_slices[p]`` the indices of the slices
        pass p draws, in order. The draws use 16 fixed-point fraction bits; if a voxel received
        more fragments than that holds, they run again with fewer (the OpenCL backend's rule).
        Returns (page table of the blocks some fragment hit, their fields (density, albedo,
        moments, hits; see :mod:`clvox.types.grid`), stats): stats has ``fragments`` (fragment shader
        invocations: every covered pixel of a triangle, or covered sample), ``fragments_lost`` (in
        an unallocated block), ``pixels`` (raster pixels over the passes), ``layout``, ``tiles``,
        ``pool_chunks``, ``fixed_point_bits``, ``max_hits`` and the seconds of upload, draw (the
        last run) and collect (download and composition).
        """
        with self.ctx:  # several GL contexts may live in one process: make this one current
            return self._voxelize(slices, spec, settings, page_table, pass_slices, layout, tile)

    def _voxelize(self, slices, spec, settings, page_table, pass_slices, layout, tile):
        import moderngl

        layout = self.layout(layout)
        ctx = self.ctx
        n_blocks = int(np.count_nonzero(page_table >= 0))
        b = spec.block_size
        tile = self.max_tile if tile is None else int(tile)
        if not _is_pow2(tile) or tile > self.max_tile:
            raise InputError(f"GL raster tile must be a power of two <= {self.max_tile}, got {tile}")
        self._check_limits(spec, layout, n_blocks)
        if len(slices):
            span = 2.0 * np.sqrt(2.0) * float(slices.radius.max()) * settings.raster_scale / spec.voxel_size + 2
            if span > tile:
                raise InputError(f"slices of radius {float(slices.radius.max()):g} span {span:.0f} raster pixels, more "
                                 f"than the GL tile of {tile} pixels ({self.renderer}); GL would clip them and split "
                                 f"their fragments: use a coarser voxel_size or a lower raster_scale")
        if n_blocks == 0:  # nothing can land anywhere: no draws (the OpenCL backend does the same)
            empty = empty_fields(b)
            stats = {"fragments": 0, "fragments_lost": 0, "layout": layout, "pool_chunks": 0, "pool_voxels": 0,
                     "fixed_point_bits": fixed_point_bits(0), "max_hits": 0, "pixels": 0, "tiles": 0,
                     "instances_drawn": 0}
            return np.full(page_table.shape, -1, np.int32), empty, stats
        prog = self.program(layout, settings)
        timings = {}
        t0 = time.perf_counter()
        res = []
        try:
            pool = self._make_pool(layout, spec, n_blocks, res)
            pt = ctx.texture3d(tuple(spec.coarse_shape), 1, np.ascontiguousarray(page_table, np.int32).tobytes(),
                               dtype="i4")
            pt.filter = (moderngl.NEAREST, moderngl.NEAREST)
            res.append(pt)
            prof = slices.profile
            th, tw = prof.shape
            tex_d = ctx.texture((tw, th), 1, np.ascontiguousarray(prof.density, F).tobytes(), dtype="f4")
            tex_a = ctx.texture((tw, th), 3, np.ascontiguousarray(prof.albedo, F).tobytes(), dtype="f4")
            for t in (tex_d, tex_a):
                t.filter = (moderngl.NEAREST, moderngl.NEAREST)
                res.append(t)
            counters = ctx.buffer(reserve=4 * 4 * COUNTER_SLOTS)
            res.append(counters)
            instances = _instance_data(slices)
            ctx.finish()
            timings["upload"] = time.perf_counter() - t0

            pr = PassRaster.of(spec, settings.raster_scale)
            prog["origin"].value = tuple(float(v) for v in pr.origin)
            prog["inv_h"].value = float(pr.inv_h)
            prog["inv_pix"].value = float(pr.inv_pix)
            prog["shape"].value = tuple(int(v) for v in spec.shape)
            prog["bshift"].value = b.bit_length() - 1
            prog["tex_size"].value = (float(tw), float(th))
            prog["tex_step"].value = (float(F(2.0 / tw)), float(F(2.0 / th)))
            for name, value in (("pass_mask", settings.pass_mask), ("cov_unit", float(settings.coverage_unit)),
                                ("single_sample", int(settings.msaa == 1))):
                if name in prog:  # the coverage uniforms are compiled out of the other density modes
                    prog[name].value = value
            tex_d.use(0)
            tex_a.use(1)
            pt.use(2)
            for unit, name in enumerate(("tex_density", "tex_albedo", "page_table")):
                if name in prog:
                    prog[name].value = unit
            chunks = self._chunks(layout, spec, n_blocks)

            bits = fixed_point_bits(0)
            draw = self._draw(prog, layout, pool, counters, chunks, spec, settings, pass_slices, instances, tile, bits)
            t0 = time.perf_counter()
            hits = self._read_hits(layout, pool, spec, n_blocks)
            max_hits = int(hits.max()) if hits.size else 0
            if max_hits > fixed_point_headroom(bits):
                bits = rerun_bits(max_hits)
                self._clear_pool(layout, pool, spec)
                draw = self._draw(prog, layout, pool, counters, chunks, spec, settings, pass_slices, instances, tile,
                                  bits)
                t0 = time.perf_counter()
                hits = self._read_hits(layout, pool, spec, n_blocks)
            order = compaction_order(hits.reshape(n_blocks, -1).any(axis=1))
            fields = self._collect(layout, pool, spec, hits, order, bits, settings.density)
            c = np.frombuffer(counters.read(), np.uint32).reshape(COUNTER_SLOTS, 4).astype(np.int64).sum(axis=0)
            timings["collect"] = time.perf_counter() - t0
        finally:
            for r in res:  # deleting a texture also makes its image handles non-resident
                r.release()
        stats = {"fragments": int(c[0]), "fragments_lost": int(c[1]), "layout": layout, "pool_chunks": len(chunks),
                 "pool_voxels": n_blocks * b**3, "fixed_point_bits": bits, "max_hits": max_hits, **draw,
                 **{f"time_{k}": v for k, v in timings.items()}}
        return compact_table(page_table, order, n_blocks), fields, stats

    def _draw(self, prog, layout: str, pool: dict, counters, chunks, spec: GridSpec, settings: RasterSettings,
              pass_slices, instances: np.ndarray, tile: int, bits: int) -> dict:
        """One instanced draw per pass axis (per tile and pool chunk), composing with ``bits``."""
        import moderngl

        ctx = self.ctx
        corner_buf, index_buf = self._quad_buffers()
        counters.clear()
        counters.bind_to_storage_buffer(11)
        if layout == "bindless":
            for binding, buf in pool["bindings"]:
                buf.bind_to_storage_buffer(binding)
        prog["fix_scale"].value = float(2.0**bits)
        ctx.disable(moderngl.DEPTH_TEST | moderngl.CULL_FACE | moderngl.BLEND)
        samples = 0 if settings.msaa == 1 else settings.msaa
        b3 = spec.block_size**3
        t0 = time.perf_counter()
        pixels, n_tiles, drawn = 0, 0, 0
        last_idx, vao, inst_buf = None, None, None
        try:
            for p, axis in enumerate(settings.pass_axes):
                idx = pass_slices[p]
                u, v = pass_plane(axis)
                w, h = spec.shape[u] * settings.raster_scale, spec.shape[v] * settings.raster_scale
                pixels += w * h
                if not len(idx):
                    continue
                if last_idx is None or not np.array_equal(idx, last_idx):
                    if vao is not None:
                        vao.release()
                        inst_buf.release()
                    inst_buf = ctx.buffer(instances[idx].tobytes())
                    names = ["center", "side", "up", "fwd", "params", "color"]
                    bend = "bend" in prog  # compiled out of the density modes other than "coverage"
                    vao = ctx.vertex_array(prog, [(corner_buf, "2f", "corner"),
                                                  (inst_buf, "3f 3f 3f 3f 4f 3f " + ("3f/i" if bend else "12x/i"),
                                                   *names, *(["bend"] if bend else []))],
                                           index_buffer=index_buf, index_element_size=4)
                    last_idx = idx
                fbo = ctx.empty_framebuffer((min(w, tile), min(h, tile)), samples=samples)
                fbo.use()
                ctx.viewport = (-2 * tile, -2 * tile, 4 * tile, 4 * tile)
                prog["plane"].value = (u, v)
                if "axis" in prog:
                    prog["axis"].value = axis
                prog["ndc_scale"].value = 0.5 / tile
                for ty in range(0, h, tile):
                    for tx in range(0, w, tile):
                        ctx.scissor = (0, 0, min(tile, w - tx), min(tile, h - ty))
                        prog["tile_origin"].value = (float(tx), float(ty))
                        for k, (first, count) in enumerate(chunks):
                            self._bind_chunk(prog, layout, pool, first, count, b3, k == 0)
                            vao.render(moderngl.TRIANGLES, instances=len(idx))
                        n_tiles += 1
                ctx.scissor = None
                ctx.memory_barrier(moderngl.SHADER_STORAGE_BARRIER_BIT | moderngl.SHADER_IMAGE_ACCESS_BARRIER_BIT)
                fbo.release()
                drawn += len(idx)
            ctx.memory_barrier(moderngl.ALL_BARRIER_BITS)  # before reading buffers and images back
            ctx.finish()
        finally:
            if vao is not None:
                vao.release()
                inst_buf.release()
        return {"pixels": pixels, "tiles": n_tiles, "instances_drawn": drawn, "time_draw": time.perf_counter() - t0}

    def _chunks(self, layout: str, spec: GridSpec, n_blocks: int) -> list[tuple[int, int]]:
        """(first block, blocks) of each pool chunk the draws compose into, one after the other:
        the buffer layout binds each channel's range of at most GL_MAX_SHADER_STORAGE_BLOCK_SIZE
        bytes (128 MiB on llvmpipe: 1024 blocks of 32^3), so a larger pool takes one draw per
        chunk (each skips the fragments of other chunks); the bindless layout takes one."""
        if layout == "bindless" or not n_blocks:
            return [(0, max(1, n_blocks))]
        block_bytes = 4 * spec.block_size**3
        step = max(1, -(-self.ssbo_align // block_bytes))
        per = self.max_ssbo_bytes // block_bytes // step * step
        if per < 1:
            raise MemoryBudgetError(f"a block of {spec.block_size}^3 voxels needs {block_bytes} bytes per channel, "
                                    f"more than {self.renderer}'s GL_MAX_SHADER_STORAGE_BLOCK_SIZE = "
                                    f"{self.max_ssbo_bytes} bytes; use a smaller block_size")
        return [(first, min(per, n_blocks - first)) for first in range(0, n_blocks, per)]

    @staticmethod
    def _bind_chunk(prog, layout: str, pool: dict, first: int, count: int, b3: int, counting: bool) -> None:
        if layout == "buffer":
            for binding, buf in pool["bindings"]:
                buf.bind_to_storage_buffer(binding, offset=4 * first * b3, size=4 * count * b3)
        for name, value in (("block_first", first), ("block_count", count), ("counting", int(counting))):
            if name in prog:
                prog[name].value = value

    def _check_limits(self, spec: GridSpec, layout: str, n_blocks: int) -> None:
        cx, cy, cz = spec.coarse_shape
        if max(cx, cy, cz) > self.max_3d:
            raise InputError(f"the page table of {cx}x{cy}x{cz} blocks exceeds {self.renderer}'s largest 3D texture "
                             f"({self.max_3d}); use a larger block_size")
        b = spec.block_size
        if layout == "bindless" and len(CHANNELS) * b > self.max_3d:
            raise InputError(f"block_size {b} needs block images of depth {len(CHANNELS) * b}, more than "
                             f"{self.renderer}'s largest 3D texture ({self.max_3d})")

    def _make_pool(self, layout: str, spec: GridSpec, n_blocks: int, res: list) -> dict:
        import moderngl

        ctx = self.ctx
        b = spec.block_size
        if layout == "buffer":
            n_vox = max(1, n_blocks * b**3)
            bufs = []
            for i in range(len(CHANNELS)):
                buf = ctx.buffer(reserve=4 * n_vox)
                buf.clear()
                bufs.append((i, buf))
                res.append(buf)
            return {"bindings": bufs}
        get_handle = _gl("glGetImageHandleARB", ctypes.c_uint64, ctypes.c_uint, ctypes.c_int, ctypes.c_ubyte,
                         ctypes.c_int, ctypes.c_uint)
        resident = _gl("glMakeImageHandleResidentARB", None, ctypes.c_uint64, ctypes.c_uint)
        zeros = bytes(4 * b * b * b * len(CHANNELS))
        images, handles = [], np.zeros(max(1, n_blocks), np.uint64)
        for i in range(n_blocks):
            img = ctx.texture3d((b, b, b * len(CHANNELS)), 1, zeros, dtype="u4")
            img.filter = (moderngl.NEAREST, moderngl.NEAREST)  # an integer texture is complete only so
            handles[i] = get_handle(img.glo, 0, GL_TRUE, 0, GL_R32UI)
            if not handles[i]:
                raise DeviceError(f"{self.renderer} gave no image handle for block {i}")
            resident(int(handles[i]), GL_READ_WRITE)
            images.append(img)
        res.extend(images)
        hbuf = ctx.buffer(handles.tobytes())
        res.append(hbuf)
        return {"bindings": [(0, hbuf)], "images": images, "handles": handles}

    def _read_hits(self, layout: str, pool: dict, spec: GridSpec, n_blocks: int) -> np.ndarray:
        """The hit counts of every allocated block, uint32 (n_blocks, B, B, B)."""
        b = spec.block_size
        if layout == "buffer":
            hits = aligned_zeros((n_blocks, b, b, b), np.uint32)
            if n_blocks:
                pool["bindings"][0][1].read_into(hits, size=hits.nbytes)
            return hits
        pool["data"] = data = np.empty((n_blocks, len(CHANNELS), b, b, b), np.uint32)
        for i, img in enumerate(pool["images"]):
            img.read_into(data[i])
        return np.ascontiguousarray(data[:, 0])

    def _clear_pool(self, layout: str, pool: dict, spec: GridSpec) -> None:
        if layout == "buffer":
            for _, buf in pool["bindings"]:
                buf.clear()
        else:
            zeros = bytes(4 * spec.block_size**3 * len(CHANNELS))
            for img in pool["images"]:
                img.write(zeros)

    def _collect(self, layout: str, pool: dict, spec: GridSpec, hits: np.ndarray, idx: np.ndarray, bits: int,
                 density_mode: str) -> dict:
        """The fields of the blocks ``idx`` (old pool indices, in their new order): each channel is
        read once (the buffer layout: run by run of consecutive blocks, into one scratch array) and
        only its voxels with a hit are converted."""
        b3 = spec.block_size**3
        hits = hits if np.array_equal(idx, np.arange(len(hits))) else np.ascontiguousarray(hits[idx])
        if layout == "buffer":
            bufs = dict(zip(CHANNELS, (buf for _, buf in pool["bindings"])))
            runs = _runs(idx)
            scratch = aligned_zeros(len(idx) * b3, np.uint32)

            def fetch(name: str, into: np.ndarray | None = None) -> np.ndarray:
                out = scratch if into is None else into
                for start, first, count in runs:
                    bufs[name].read_into(out, size=4 * count * b3, offset=4 * first * b3, write_offset=4 * start * b3)
                return out
        else:
            data = pool.pop("data")

            def fetch(name: str, into: np.ndarray | None = None) -> np.ndarray:
                ch = data[idx, CHANNELS.index(name)].reshape(-1)
                if into is None:
                    return ch
                into[:] = ch
                return into

        return compose(hits, fetch, bits, density_mode)


def _runs(idx: np.ndarray) -> list[tuple[int, int, int]]:
    """Runs of consecutive values in sorted ``idx``: (position in idx, first value, length)."""
    if not len(idx):
        return []
    breaks = np.flatnonzero(np.diff(idx) != 1) + 1
    starts = np.concatenate([[0], breaks])
    ends = np.concatenate([breaks, [len(idx)]])
    return [(int(s), int(idx[s]), int(e - s)) for s, e in zip(starts, ends)]


def _gl(name: str, restype, *argtypes):
    return gl_function(name, restype, *argtypes)


def _get_integer(pname: int) -> int:
    n = ctypes.c_int(0)
    _gl("glGetIntegerv", None, ctypes.c_uint, ctypes.POINTER(ctypes.c_int))(pname, ctypes.byref(n))
    return n.value


def _instance_data(slices: Slices) -> np.ndarray:
    """(N, 22) float32 per-instance attributes: centre, side, up, forward, (radius, cos alpha,
    sin alpha, spacing), yarn colour, curvature vector (:func:`.common.slice_curvature`). cos and
    sin are rounded once from float64."""
    n = len(slices)
    out = np.empty((n, 22), F)
    if not n:
        return out
    out[:, 0:3] = slices.centers
    out[:, 3:12] = slices.frames.reshape(n, 9)
    a = slices.alpha.astype(np.float64)
    out[:, 12] = slices.radius
    out[:, 13] = np.cos(a).astype(F)
    out[:, 14] = np.sin(a).astype(F)
    out[:, 15] = slices.spacing
    color = slices.yarn_color
    out[:, 16:19] = color[slices.yarn] if len(color) else 0.0
    out[:, 19:22] = slice_curvature(slices.centers, slices.frames, slices.yarn, slices.spacing)
    return out


_VOXELIZER: GLVoxelizer | None = None


def get_voxelizer() -> GLVoxelizer:
    """The process's GL voxelizer (one headless context, created on first use)."""
    global _VOXELIZER
    if _VOXELIZER is None:
        _VOXELIZER = GLVoxelizer()
    return _VOXELIZER


def renderer_rules(rules: str | None = None) -> str:
    """The name of the rule set (:data:`clvox.types.raster.RULE_SETS`) the GL build follows: its
    renderer's. ``rules`` naming another one is an error; a renderer the table lacks is taken to
    follow ``rules`` (default :data:`clvox.types.raster.DEFAULT_RULES`), which bench/gl_probe.py checks."""
    name = get_voxelizer().renderer
    try:
        own = rules_for_renderer(name).name
    except InputError:
        return rule_set(rules).name
    if rules is not None and rule_set(rules).name != own:
        raise InputError(f"rules={rules!r}: the GL build follows the rules of its renderer {name}, rule set {own!r}")
    return own


# --------------------------------------------------------------------------------------------
# Composition on the host, with the OpenCL finalize kernel's float operations


def compose(hits: np.ndarray, fetch, bits: int, density_mode: str) -> dict:
    """Pool fields (density, albedo, moments, hits) from the hit counts (n, B, B, B) and the raw
    channels, ``fetch(name)`` giving channel ``name`` (see :data:`CHANNELS`) of the same blocks as a
    flat uint32 array (``fetch(name, into)`` writes it into ``into``). Fixed-point sums become means
    as the OpenCL ``finalize_sums`` kernel computes them, (float(sum) * 2^-bits) / float(hits),
    0 where no fragment hit ("coverage" densities: float(sum) * 2^-bits); "last" and "max"
    densities are float bits already."""
    shape = hits.shape
    h = hits.reshape(-1)
    nz = np.flatnonzero(h)
    fn = h[nz].astype(F)
    inv = F(2.0**-bits)

    def mean(name: str, signed: bool = False) -> np.ndarray:
        raw = fetch(name)[nz]
        return (raw.view(np.int32) if signed else raw).astype(F) * inv / fn

    if density_mode in ("mean", "coverage"):
        density = aligned_zeros(len(h), F)
        density[nz] = mean("density") if density_mode == "mean" else fetch("density")[nz].astype(F) * inv
    else:
        density = aligned_zeros(len(h), np.uint32)
        fetch("density", density)
        density = density.view(F)
    albedo = aligned_zeros((len(h), 3), F)
    vals = np.empty((len(nz), 3), F)
    for c, name in enumerate(("albedo_r", "albedo_g", "albedo_b")):
        vals[:, c] = mean(name)
    albedo[nz] = vals
    moments = aligned_zeros((len(h), 6), F)
    vals = np.empty((len(nz), 6), F)
    for c, name in enumerate(("m_xx", "m_yy", "m_zz", "m_xy", "m_xz", "m_yz")):
        vals[:, c] = mean(name, signed=c >= 3)
    moments[nz] = vals
    return {"density": density.reshape(shape), "albedo": albedo.reshape(shape + (3,)),
            "moments": moments.reshape(shape + (6,)), "hits": hits}


class GLEngine:
    """The engine behind ``clvox.voxelize(..., backend="gl")``: OpenCL occupancy on ``device``,
    GL rasterization and composition (``layout`` "auto", "buffer" or "bindless")."""

    def __init__(self, slices: Slices, settings: RasterSettings, device=None, layout: str = "auto",
                 tile: int | None = None) -> None:
        self.slices, self.settings = slices, settings
        self.occ = OccupancyStage(slices, _occupancy_settings(settings), device)
        self.gl = get_voxelizer()
        self.layout = self.gl.layout(layout)
        self.tile = tile

    def count_blocks(self, spec: GridSpec) -> int:
        return self.occ.count_blocks(spec)

    def memory(self, spec: GridSpec, n_blocks: int):
        return self.occ.memory(spec, n_blocks)

    def within(self, est, budget: int) -> bool:
        return self.occ.within(est, budget)

    def plan(self, spec: GridSpec) -> tuple[np.ndarray, list[np.ndarray], int]:
        """(page table (cz, cy, cx), per-pass slice indices, live slices) from the OpenCL occupancy."""
        occ = self.occ.occupancy(spec)
        cx, cy, cz = spec.coarse_shape
        flags = self.occ.lz.read(occ["flags"], np.uint32, occ["cells"])
        counts = self.occ.pixel_counts()
        occ["flags"].release()
        occ["offsets"].release()
        flagged = flags != 0
        table = np.where(flagged, np.cumsum(flagged) - 1, -1).astype(np.int32).reshape(cz, cy, cx)
        return table, [np.flatnonzero(c) for c in counts], occ["live"]

    def run(self, spec: GridSpec, budget: int | None) -> SparseGrid:
        settings = self.settings
        check_memory(self.memory(spec, 0), spec, 0, budget, self.occ.limits)
        t0 = time.perf_counter()
        table, pass_slices, live = self.plan(spec)
        t_occ = time.perf_counter() - t0
        n_blocks = int(np.count_nonzero(table >= 0))
        check_memory(self.memory(spec, n_blocks), spec, n_blocks, budget, self.occ.limits)
        t0 = time.perf_counter()
        page_table, fields, stats = self.gl.voxelize(self.slices, spec, settings, table, pass_slices, self.layout,
                                                     self.tile)
        t_raster = time.perf_counter() - t0
        meta = VoxelizeStats.of("gl", self.gl.renderer, spec, len(self.slices), settings,
                                occupancy_device=self.occ.rt.name, slices_rasterized=live, blocks_allocated=n_blocks,
                                blocks_kept=int(np.count_nonzero(page_table >= 0)),
                                fragments_composed=int(fields["hits"].sum(dtype=np.int64)), **stats,
                                time_occupancy=t_occ, time_rasterize=t_raster)
        if self.gl.bindless_variant is not None and stats["layout"] == "bindless":
            meta.extra["bindless_variant"] = self.gl.bindless_variant
        return SparseGrid(spec, page_table, fields, meta)


def _occupancy_settings(settings: RasterSettings) -> RasterSettings:
    """The settings of the occupancy stage, which does not depend on the density mode, with
    density "max": its memory estimate (44 bytes a pool voxel) is then the GL pool's (11 channels
    of 32 bits), which holds no 64-bit "last" keys."""
    return dataclasses.replace(settings, density="max")
