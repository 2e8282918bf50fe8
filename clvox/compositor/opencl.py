"""The OpenCL build of the compositor (the stages of :mod:`clvox.compositor`: kernels/compositor/
project.cl, binning.cl, composite.cl; the sorts of :mod:`clvox.sorting`)."""
from __future__ import annotations

import time

import numpy as np
import pyopencl as cl
import pyopencl.array as cla
import pyopencl.cltypes as ct
import pyopencl.tools as clt

from ..cl import get_runtime, round_up
from ..errors import InputError, MemoryBudgetError
from ..resampling import device_arrays
from ..types.camera import Camera, Light, camera_vectors
from ..types.image import Image
from ..types.slices import Slices
from ..sorting.numpy import stable_order
from .common import (SHADINGS, Shading, ShadowMap, blend_outlines, block_edges, shadow_map_geometry,
                     voxel_colors)

SCAN_ROUNDS = 8


def shading_vectors(sh: Shading, light: Light) -> list[np.ndarray]:
    """The four float4 shading arguments of ``composite_tiles``."""
    rgb = np.asarray(light.color) * light.intensity
    return [ct.make_float4(sh.specular, sh.exponent, sh.diffuse, sh.t_min),
            ct.make_float4(*light.to_light, light.ambient),
            ct.make_float4(*rgb, 0.0), ct.make_float4(*sh.background)]


class OpenCLPreview:
    """The OpenCL pipeline on one runtime; the stages are described in :mod:`clvox.compositor`."""

    def __init__(self, device=None, tile: int | None = None) -> None:
        self.rt = get_runtime(device)
        dev = self.rt.device
        # 16 x 16 tiles on GPUs (a work-group of 256 per tile); 8 x 8 on CPUs and small devices,
        # where a sub-pixel slice then costs 64 pixel tests instead of 256 (measured faster on PoCL)
        if tile is None:
            tile = 16 if self.rt.is_gpu and dev.max_work_group_size >= 256 else 8
        if tile not in (8, 16) or tile * tile > dev.max_work_group_size:
            raise InputError(f"tile must be 8 or 16 pixels with tile^2 <= {dev.max_work_group_size}, got {tile!r}")
        self.tile = tile
        self.tile_shift = self.tile.bit_length() - 1
        self.local = min(256, 1 << (int(dev.max_work_group_size).bit_length() - 1))
        self.pool = _memory_pool(self.rt)
        self.defines = {"TILE": self.tile, "TILE_SHIFT": self.tile_shift, "SCAN_ROUNDS": SCAN_ROUNDS}

    # -- small helpers ------------------------------------------------------------------------
    def empty(self, n, dtype):
        return cla.empty(self.rt.queue, max(1, int(n)), dtype, allocator=self.pool)

    def zeros(self, n, dtype):
        a = self.empty(n, dtype)
        a.fill(0)
        return a

    def upload(self, host):
        host = np.ascontiguousarray(host)
        if host.size == 0:
            return self.empty(1, host.dtype)
        return cla.to_device(self.rt.queue, host, allocator=self.pool)

    def constant(self, host):
        return cl.Buffer(self.rt.context, cl.mem_flags.READ_ONLY | cl.mem_flags.COPY_HOST_PTR,
                         hostbuf=np.ascontiguousarray(host, dtype=np.float32))

    def kernel(self, program, name, extra=None):
        return self.rt.kernel(program, name, {**self.defines, **(extra or {})})

    def launch(self, program, name, n, *args, extra=None):
        if n > 0:
            self.kernel(program, name, extra)(self.rt.queue, (round_up(n, self.local),), (self.local,), *args)

    def max_entries(self, requested) -> int:
        if requested is not None:
            if int(requested) < 1:
                raise InputError(f"max_entries must be a positive integer, got {requested!r}")
            return min(int(requested), 2**31 - 1)
        dev = self.rt.device
        # an entry costs a key and a value, twice over in the sort, plus the sort's scratch
        return int(max(2**20, min(dev.max_mem_alloc_size // 4, dev.global_mem_size // 48, 2**31 - 1)))

    # -- stages -------------------------------------------------------------------------------
    def project(self, dev, n, cam_buf):
        rects = self.empty(4 * n, np.int32)
        keys = self.empty(n, np.float32)
        self.launch("compositor/project", "project_slices", n, dev["centers"].data, dev["frames"].data, dev["radius"].data,
                    np.int32(n), cam_buf, rects.data, keys.data)
        return rects, keys

    def group_count(self, n):
        return (n + self.local * SCAN_ROUNDS - 1) // (self.local * SCAN_ROUNDS)

    def count(self, rects, order, mode, n, band):
        """Per work-group totals of the entry counts (host, uint64) and their sum."""
        groups = self.group_count(n)
        sums = self.empty(groups, np.uint64)
        k = self.kernel("compositor/binning", "count_reduce")
        k(self.rt.queue, (groups * self.local,), (self.local,), rects.data, order.data, np.int32(mode), np.int32(n),
          np.int32(band[0]), np.int32(band[1]), sums.data, cl.LocalMemory(8 * self.local))
        host = sums.get()[:groups]
        return host, int(host.sum(dtype=np.uint64))

    def scan(self, rects, order, mode, n, band, group_sums, keys_in=None, out_ids=None, out_keys=None,
             offsets=None):
        groups = len(group_sums)
        first = np.concatenate([[0], np.cumsum(group_sums, dtype=np.uint64)[:-1]]).astype(np.uint32)
        dummy_f = self.empty(1, np.float32)
        dummy_i = self.empty(1, np.int32)
        dummy_u = self.empty(1, np.uint32)
        k = self.kernel("compositor/binning", "scan_scatter")
        pick = lambda a, dummy: (dummy if a is None else a).data  # noqa: E731
        k(self.rt.queue, (groups * self.local,), (self.local,), rects.data, order.data, np.int32(mode), np.int32(n),
          np.int32(band[0]), np.int32(band[1]), self.upload(first).data, pick(keys_in, dummy_f),
          pick(out_ids, dummy_i), pick(out_keys, dummy_f), pick(offsets, dummy_u), cl.LocalMemory(4 * self.local))

    def compact(self, rects, keys, n):
        """Visible slices (ids in slice order) and their keys."""
        dummy = self.empty(1, np.int32)
        if n == 0:
            return self.empty(1, np.int32), self.empty(1, np.float32), 0
        sums, n_vis = self.count(rects, dummy, 0, n, (0, 0))
        ids, vkeys = self.empty(n_vis, np.int32), self.empty(n_vis, np.float32)
        if n_vis:
            self.scan(rects, dummy, 0, n, (0, 0), sums, keys_in=keys, out_ids=ids, out_keys=vkeys)
        return ids, vkeys, n_vis

    def bands(self, rects, order, n, tiles_y, limit):
        """Bands of tile rows (y0, y1, group sums, entries) whose entries fit ``limit``, top to bottom."""
        pending = [(0, tiles_y)]
        while pending:
            y0, y1 = pending.pop(0)
            sums, total = self.count(rects, order, 1, n, (y0, y1))
            if total <= limit:
                yield y0, y1, sums, total
            elif y1 - y0 == 1:
                raise MemoryBudgetError(
                    f"one row of {self.tile}-pixel tiles receives {total} slice entries, more than max_entries = "
                    f"{limit}; render a smaller image, move the camera away from the cloth or raise max_entries")
            else:
                mid = (y0 + y1) // 2
                pending[:0] = [(y0, mid), (mid, y1)]

    def bin_band(self, rects, order, n, band, sums, total, tiles_x, sort, timings):
        """Entries of one band, sorted by (tile, depth), and the band's tile ranges."""
        t0 = time.perf_counter()
        tiles = int(tiles_x) * int(band[1] - band[0])
        offsets = self.empty(n, np.uint32)
        self.scan(rects, order, 1, n, band, sums, offsets=offsets)
        tile_keys, tile_values = self.empty(total, np.uint32), self.empty(total, np.int32)
        self.launch("compositor/binning", "duplicate_entries", n, rects.data, order.data, np.int32(n), np.int32(band[0]),
                    np.int32(band[1]), np.int32(tiles_x), offsets.data, tile_keys.data, tile_values.data)
        self.rt.queue.finish()
        t1 = time.perf_counter()
        if total > 1:
            tile_keys, tile_values = sort_pairs(tile_keys, tile_values, sort, total,
                                                key_bits=max(1, (tiles - 1).bit_length()))
        self.rt.queue.finish()
        t2 = time.perf_counter()
        ranges = self.zeros(2 * tiles, np.int32)
        self.launch("compositor/binning", "tile_ranges", total, tile_keys.data, np.int32(total), ranges.data)
        self.rt.queue.finish()
        timings["binning"] += (t1 - t0) + (time.perf_counter() - t2)
        timings["sort"] += t2 - t1
        return tile_values, ranges

    def bounds(self, dev, n):
        groups = 64
        partial = self.empty(7 * groups, np.float32)
        k = self.kernel("compositor/project", "slice_bounds")
        k(self.rt.queue, (groups * self.local,), (self.local,), dev["centers"].data, dev["frames"].data,
          dev["radius"].data, np.int32(n), partial.data, cl.LocalMemory(4 * self.local))
        p = partial.get()[:7 * groups].reshape(groups, 7)
        return p[:, :3].min(axis=0).astype(np.float64), p[:, 3:6].max(axis=0).astype(np.float64), float(p[:, 6].max())

    # -- the frame ----------------------------------------------------------------------------
    def render(self, slices: Slices, camera: Camera, light: Light, sh: Shading, *, shadows, shadow_size, shadow_delta,
               grid, overlay, aovs, sort, max_entries) -> Image:
        q = self.rt.queue
        timings = {"distances": 0.0, "sort": 0.0, "binning": 0.0, "compositing": 0.0, "shadows": 0.0}
        limit = self.max_entries(max_entries)
        n = len(slices)
        t0 = time.perf_counter()
        dev = device_arrays(slices, self.rt) if n else None
        tex = self.upload(slices.profile.rgba().reshape(-1, 4))
        th, tw = slices.profile.shape
        colors = self.upload(np.ascontiguousarray(slices.yarn_color, np.float32).reshape(-1))
        q.finish()
        timings["upload"] = time.perf_counter() - t0

        shadow_args = [self.constant(np.zeros((3, 4))), self.empty(1, np.float32), self.empty(4, np.float32),
                       np.int32(1), np.float32(1.0)]
        defines = {"SHADING": SHADINGS[sh.mode]}
        if shadows and n:
            t0 = time.perf_counter()
            lo, hi, rmax = self.bounds(dev, n)
            smap = shadow_map_geometry(lo, hi, rmax, light, shadow_size, shadow_delta)
            z0, layers = self.shadow_pass(dev, n, smap, tex, tw, th, sort, limit, timings)
            shadow_args = [self.constant(smap.world_to_light()), z0, layers, np.int32(smap.size),
                           np.float32(smap.delta)]
            defines["SHADOWS"] = None
            q.finish()
            timings["shadows"] = time.perf_counter() - t0

        grid_args = [self.empty(1, np.int32), _int4(1, 1, 1), _float4(0, 0, 0, 1), _int4(1, 1, 1), np.int32(0),
                     self.empty(4, np.uint8)]
        if "orientation" in overlay:
            defines["OVERLAY_ORIENTATION"] = None
            cx, cy, cz = grid.spec.coarse_shape
            grid_args = [self.upload(grid.page_table.reshape(-1)), _int4(cx, cy, cz),
                         _float4(*grid.origin, grid.voxel_size), _int4(*grid.shape),
                         np.int32(grid.block_size.bit_length() - 1), self.upload(voxel_colors(grid).reshape(-1))]
        if aovs:
            defines["AOVS"] = None

        w, h = camera.width, camera.height
        out_rgba, out_depth, out_cov = self.empty(4 * w * h, np.float32), self.empty(w * h, np.float32), \
            self.empty(w * h, np.float32)
        out_albedo = self.empty(4 * w * h if aovs else 4, np.float32)
        out_shadow = self.empty(w * h if aovs else 1, np.float32)
        cam_buf = self.constant(camera_vectors(camera))
        tiles_x, tiles_y = -(-w // self.tile), -(-h // self.tile)

        t0 = time.perf_counter()
        if n:
            rects, keys = self.project(dev, n, cam_buf)
            ids, vkeys, n_vis = self.compact(rects, keys, n)
        else:
            rects, ids, vkeys, n_vis = self.empty(4, np.int32), self.empty(1, np.int32), self.empty(1, np.float32), 0
        q.finish()
        timings["distances"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        if n_vis > 1:
            vkeys, ids = sort_pairs(vkeys, ids, sort, n_vis)
        q.finish()
        timings["sort"] += time.perf_counter() - t0
        timings["visible_slices"] = n_vis

        comp = self.kernel("compositor/composite", "composite_tiles", defines)
        entries = 0
        for y0, y1, sums, total in (self.bands(rects, ids, n_vis, tiles_y, limit) if n_vis
                                    else [(0, tiles_y, None, 0)]):
            if total:
                values, ranges = self.bin_band(rects, ids, n_vis, (y0, y1), sums, total, tiles_x, sort, timings)
            else:
                values, ranges = self.empty(1, np.int32), self.zeros(2 * tiles_x * (y1 - y0), np.int32)
            entries += total
            t0 = time.perf_counter()
            comp(q, (tiles_x * self.tile, (y1 - y0) * self.tile), (self.tile, self.tile),
                 dev["centers"].data if n else tex.data, dev["frames"].data if n else tex.data,
                 dev["radius"].data if n else tex.data, dev["alpha"].data if n else tex.data,
                 dev["spacing"].data if n else tex.data, dev["yarn"].data if n else tex.data, colors.data,
                 tex.data, np.int32(tw), np.int32(th), cam_buf, rects.data, values.data, ranges.data,
                 np.int32(y0), np.int32(tiles_x), *shading_vectors(sh, light),
                 shadow_args[0], shadow_args[1].data, shadow_args[2].data, shadow_args[3], shadow_args[4],
                 grid_args[0].data, grid_args[1], grid_args[2], grid_args[3], grid_args[4], grid_args[5].data,
                 out_rgba.data, out_depth.data, out_cov.data, out_albedo.data, out_shadow.data)
            q.finish()
            timings["compositing"] += time.perf_counter() - t0
        timings["entries"] = entries

        t0 = time.perf_counter()
        rgba = out_rgba.get()[:4 * w * h].reshape(h, w, 4)
        depth = out_depth.get()[:w * h].reshape(h, w)
        cov = out_cov.get()[:w * h].reshape(h, w)
        extra = {}
        if aovs:
            extra["albedo"] = out_albedo.get()[:4 * w * h].reshape(h, w, 4)
            extra["shadow"] = out_shadow.get()[:w * h].reshape(h, w)
        timings["download"] = time.perf_counter() - t0
        if "blocks" in overlay:
            t0 = time.perf_counter()
            rgba = blend_outlines(rgba, self.edge_mask(grid, camera, cam_buf, out_depth))
            timings["overlay"] = time.perf_counter() - t0
        return Image(rgba, depth, cov, timings=timings, aovs=extra)

    def shadow_pass(self, dev, n, smap: ShadowMap, tex, tw, th, sort, limit, timings):
        """The deep opacity map of ``smap``: (z0, layers) device arrays of size^2 (and 4 size^2)."""
        size = smap.size
        cam_buf = self.constant(camera_vectors(smap.camera))
        rects, keys = self.project(dev, n, cam_buf)
        ids, _, n_vis = self.compact(rects, keys, n)
        tiles = -(-size // self.tile)
        z0, layers = self.empty(size * size, np.float32), self.empty(4 * size * size, np.float32)
        k = self.kernel("compositor/composite", "shadow_tiles")
        scratch = {"binning": 0.0, "sort": 0.0}
        for y0, y1, sums, total in (self.bands(rects, ids, n_vis, tiles, limit) if n_vis else [(0, tiles, None, 0)]):
            if total:
                values, ranges = self.bin_band(rects, ids, n_vis, (y0, y1), sums, total, tiles, sort, scratch)
            else:
                values, ranges = self.empty(1, np.int32), self.zeros(2 * tiles * (y1 - y0), np.int32)
            k(self.rt.queue, (tiles * self.tile, (y1 - y0) * self.tile), (self.tile, self.tile), dev["centers"].data,
              dev["frames"].data, dev["radius"].data, tex.data, np.int32(tw), np.int32(th), cam_buf, rects.data,
              values.data, ranges.data, np.int32(y0), np.int32(tiles), np.float32(smap.delta), z0.data, layers.data)
        return z0, layers

    def edge_mask(self, grid, camera, cam_buf, depth):
        edges = block_edges(grid)
        w, h = camera.width, camera.height
        mask = self.zeros(w * h, np.int32)
        if len(edges):
            ends = self.upload(edges.reshape(-1))
            self.launch("compositor/composite", "draw_edges", len(edges), ends.data, np.int32(len(edges)), cam_buf, depth.data,
                        np.float32(2 * grid.voxel_size), mask.data)
        return mask.get()[:w * h].reshape(h, w)


def _int4(*v):
    return ct.make_int4(*(int(x) for x in (*v, 0, 0, 0)[:4]))


def _float4(*v):
    return ct.make_float4(*(float(x) for x in (*v, 0, 0, 0)[:4]))


_pools: dict = {}


def _memory_pool(rt):
    """A pyopencl memory pool per runtime: per-frame buffers are reused, not reallocated."""
    key = id(rt)
    pool = _pools.get(key)
    if pool is None or pool[0] is not rt:
        pool = _pools[key] = (rt, clt.MemoryPool(clt.ImmediateAllocator(rt.queue)))
    return pool[1]


def sort_pairs(keys, values, sort: str, n: int, key_bits: int | None = None):
    """Stable sort of device (keys, values) of length ``n`` (arrays may be longer; the tail is
    ignored). ``"radix"``: :func:`clvox.sorting.radix_sort` on the device; ``"numpy"``: the host
    reference, ``np.argsort(kind="stable")`` of the same keys (keys restricted to ``key_bits``,
    as the radix sort does)."""
    k, v = keys[:n], values[:n]
    if sort == "radix":
        try:
            from ..sorting import radix_sort
        except ImportError:
            raise InputError("sort='radix' needs clvox.sorting, which this build lacks; pass sort='numpy'") from None
        return radix_sort(k, v, key_bits=key_bits)
    hk, hv = k.get(), v.get()
    order = stable_order(hk, key_bits)
    q = keys.queue
    return cla.to_device(q, np.ascontiguousarray(hk[order])), cla.to_device(q, np.ascontiguousarray(hv[order]))
