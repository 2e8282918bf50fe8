"""The OpenCL build of the compositor (the stages of :mod:`clvox.compositor`: kernels/compositor/
project.cl, binning.cl, composite.cl; the sorts of :mod:`clvox.sorting`)."""
from __future__ import annotations

import time
import weakref

import numpy as np
import pyopencl as cl
import pyopencl.cltypes as ct

from ..checks import positive_int
from ..cl import Launcher, StageTimes, launcher
from ..errors import InputError, MemoryBudgetError
from ..resampling import device_arrays, slice_stats
from ..types.camera import Camera, Light, camera_vectors
from ..types.image import Image
from ..types.slices import Slices
from ..sorting.numpy import stable_order
from .common import (MIN_TILE, SHADINGS, ChordTable, Shading, ShadowMap, blend_outlines, block_edges, chord_table,
                     default_max_entries, entry_bound_camera, shadow_map_geometry, slab_box, voxel_colors)

SCAN_ROUNDS = 8
ENTRY_GROUPS = 1024  # work-groups of tile_entry_bound at most
FOOTPRINT_MARGIN = 0.5  # pixels the eye's rects are widened by: the silhouette's footprint (slab_chord)
_device_tables: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()  # ChordTable -> {context id: array}


def device_chord_table(lz: Launcher, ct: ChordTable):
    """The chord table's device copy on ``lz``'s context (uploaded once; an array keeps its
    context alive, so the id names one context while the entry lives)."""
    per_context = _device_tables.setdefault(ct, {})
    key = id(lz.context)
    if key not in per_context:
        per_context[key] = lz.upload(ct.table, pooled=False)
    return per_context[key]


def shading_vectors(sh: Shading, light: Light) -> list[np.ndarray]:
    """The four float4 shading arguments of ``composite_tiles``."""
    rgb = np.asarray(light.color) * light.intensity
    return [ct.make_float4(sh.specular, sh.exponent, sh.diffuse, sh.t_min),
            ct.make_float4(*light.to_light, light.ambient),
            ct.make_float4(*rgb, 0.0), ct.make_float4(*sh.background)]


class OpenCLPreview:
    """The OpenCL pipeline on one runtime; the stages are described in :mod:`clvox.compositor`."""

    def __init__(self, device=None, tile: int | None = None) -> None:
        self.lz = lz = launcher(device)
        self.rt = lz.rt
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
        self.defines = {"TILE": self.tile, "TILE_SHIFT": self.tile_shift, "SCAN_ROUNDS": SCAN_ROUNDS}

    def max_entries(self, requested) -> int:
        if requested is not None:
            return min(positive_int("max_entries", requested), 2**31 - 1)
        dev = self.rt.device
        return default_max_entries(dev.global_mem_size, dev.max_mem_alloc_size)

    # -- stages -------------------------------------------------------------------------------
    def yarn_ends(self, dev, n, n_yarns):
        """Per yarn the index of its first and last slice (``yarn_ends``, kernels/compositor/project.cl)."""
        lz = self.lz
        first, last = lz.empty(n_yarns, np.int32), lz.empty(n_yarns, np.int32)
        for a in (first, last):
            lz.fill(a.data, np.int32(-1), a.nbytes)
        if n:
            lz.launch("compositor/project", "yarn_ends", n, self.local, dev["yarn"].data, np.int32(n), first.data,
                      last.data, defines=self.defines)
        return first, last

    def project(self, dev, n, ends, cam_buf, margin=FOOTPRINT_MARGIN):
        """Per slice its pixel rect (widened by ``margin`` pixels), sort key and slab planes
        (``project_slices``)."""
        lz = self.lz
        rects, keys = lz.empty(4 * n, np.int32), lz.empty(n, np.float32)
        planes = (lz.empty(4 * max(n, 1), np.float32), lz.empty(max(n, 1), np.float32))  # near (w, hp), z_far
        if n:
            lz.launch("compositor/project", "project_slices", n, self.local, dev["centers"].data, dev["frames"].data,
                      dev["radius"].data, dev["spacing"].data, dev["yarn"].data, ends[0].data, ends[1].data,
                      np.int32(n), cam_buf, np.float32(margin), rects.data, keys.data, planes[0].data,
                      planes[1].data, defines=self.defines)
        return rects, keys, planes

    def group_count(self, n):
        return (n + self.local * SCAN_ROUNDS - 1) // (self.local * SCAN_ROUNDS)

    def count(self, rects, order, mode, n, band):
        """Per work-group totals of the entry counts (host, uint64) and their sum."""
        lz = self.lz
        groups = self.group_count(n)
        sums = lz.empty(groups, np.uint64)
        lz.launch("compositor/binning", "count_reduce", groups * self.local, self.local, rects.data, order.data,
                  np.int32(mode), np.int32(n), np.int32(band[0]), np.int32(band[1]), sums.data,
                  cl.LocalMemory(8 * self.local), defines=self.defines)
        host = lz.read(sums.data, np.uint64, groups)
        return host, int(host.sum(dtype=np.uint64))

    def scan(self, rects, order, mode, n, band, group_sums, keys_in=None, out_ids=None, out_keys=None,
             offsets=None):
        lz = self.lz
        groups = len(group_sums)
        first = np.concatenate([[0], np.cumsum(group_sums, dtype=np.uint64)[:-1]]).astype(np.uint32)
        dummy = {dt: lz.empty(1, dt) for dt in (np.float32, np.int32, np.uint32)}
        pick = lambda a, dtype: (dummy[dtype] if a is None else a).data  # noqa: E731
        lz.launch("compositor/binning", "scan_scatter", groups * self.local, self.local, rects.data, order.data,
                  np.int32(mode), np.int32(n), np.int32(band[0]), np.int32(band[1]), lz.upload(first).data,
                  pick(keys_in, np.float32), pick(out_ids, np.int32), pick(out_keys, np.float32),
                  pick(offsets, np.uint32), cl.LocalMemory(4 * self.local), defines=self.defines)

    def compact(self, rects, keys, n):
        """Visible slices (ids in slice order) and their keys."""
        lz = self.lz
        dummy = lz.empty(1, np.int32)
        if n == 0:
            return lz.empty(1, np.int32), lz.empty(1, np.float32), 0
        sums, n_vis = self.count(rects, dummy, 0, n, (0, 0))
        ids, vkeys = lz.empty(n_vis, np.int32), lz.empty(n_vis, np.float32)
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

    def bin_band(self, rects, order, n, band, sums, total, tiles_x, sort, times: StageTimes):
        """Entries of one band, sorted by (tile, depth), and the band's tile ranges; the stages
        ``binning`` and ``sort`` of ``times`` gain their events."""
        lz = self.lz
        tiles = int(tiles_x) * int(band[1] - band[0])
        with lz.stage(times, "binning"):
            offsets = lz.empty(n, np.uint32)
            self.scan(rects, order, 1, n, band, sums, offsets=offsets)
            tile_keys, tile_values = lz.empty(total, np.uint32), lz.empty(total, np.int32)
            lz.launch("compositor/binning", "duplicate_entries", n, self.local, rects.data, order.data, np.int32(n),
                      np.int32(band[0]), np.int32(band[1]), np.int32(tiles_x), offsets.data, tile_keys.data,
                      tile_values.data, defines=self.defines)
        with lz.stage(times, "sort"):
            if total > 1:
                tile_keys, tile_values = sort_pairs(lz, tile_keys, tile_values, sort, total,
                                                    key_bits=max(1, (tiles - 1).bit_length()))
        with lz.stage(times, "binning"):
            ranges = lz.zeros(2 * tiles, np.int32)
            lz.launch("compositor/binning", "tile_ranges", total, self.local, tile_keys.data, np.int32(total),
                      ranges.data, defines=self.defines)
        return tile_values, ranges

    # -- the frame ----------------------------------------------------------------------------
    def render(self, slices: Slices, camera: Camera, light: Light, sh: Shading, *, shadows, shadow_size, shadow_delta,
               grid, overlay, aovs, sort, max_entries) -> Image:
        lz = self.lz
        times = StageTimes()
        timings = {}
        limit = self.max_entries(max_entries)
        n = len(slices)
        with lz.stage(times, "upload"):
            dev = device_arrays(slices, self.rt) if n else None
            tex = lz.upload(slices.profile.rgba())
            th, tw = slices.profile.shape
            colors = lz.upload(np.ascontiguousarray(slices.yarn_color, np.float32))
            ends = self.yarn_ends(dev, n, len(slices.yarn_color))
            ct_host = chord_table(slices.profile)
            chords = (device_chord_table(lz, ct_host).data, _int4(*ct_host.shape),
                      np.float32(ct_host.kappa(sh.opacity)))

        shadow_args = [lz.constant(np.zeros((3, 4))), lz.empty(1, np.float32), lz.empty(4, np.float32),
                       np.int32(1), np.float32(1.0)]
        defines = {**self.defines, "SHADING": SHADINGS[sh.mode]}
        with lz.stage(times, "shadows"):
            if shadows and n:
                stats = slice_stats(slices, self.rt)
                smap = shadow_map_geometry(*slab_box(stats), stats.max_radius, light, shadow_size, shadow_delta)
                z0, layers = self.shadow_pass(dev, n, ends, smap, chords, sort, limit)
                shadow_args = [lz.constant(smap.world_to_light()), z0, layers, np.int32(smap.size),
                               np.float32(smap.delta)]
                defines["SHADOWS"] = None

        grid_args = [lz.empty(1, np.int32), _int4(1, 1, 1), _float4(0, 0, 0, 1), _int4(1, 1, 1), np.int32(0),
                     lz.empty(4, np.uint8)]
        if "orientation" in overlay:
            defines["OVERLAY_ORIENTATION"] = None
            cx, cy, cz = grid.spec.coarse_shape
            grid_args = [lz.upload(grid.page_table), _int4(cx, cy, cz), _float4(*grid.origin, grid.voxel_size),
                         _int4(*grid.shape), np.int32(grid.block_size.bit_length() - 1), lz.upload(voxel_colors(grid))]
        if aovs:
            defines["AOVS"] = None

        w, h = camera.width, camera.height
        out_rgba, out_depth, out_cov = lz.empty(4 * w * h, np.float32), lz.empty(w * h, np.float32), \
            lz.empty(w * h, np.float32)
        out_albedo = lz.empty(4 * w * h if aovs else 4, np.float32)
        out_shadow = lz.empty(w * h if aovs else 1, np.float32)
        cam_buf = lz.constant(camera_vectors(camera))
        tiles_x, tiles_y = -(-w // self.tile), -(-h // self.tile)

        with lz.stage(times, "distances"):
            if n:
                rects, keys, planes = self.project(dev, n, ends, cam_buf)
                ids, vkeys, n_vis = self.compact(rects, keys, n)
            else:
                rects, ids, vkeys, n_vis = lz.empty(4, np.int32), lz.empty(1, np.int32), lz.empty(1, np.float32), 0
                planes = (lz.empty(4, np.float32), lz.empty(1, np.float32))
        with lz.stage(times, "sort"):
            if n_vis > 1:
                vkeys, ids = sort_pairs(lz, vkeys, ids, sort, n_vis)
        timings["visible_slices"] = n_vis

        entries = 0
        for y0, y1, sums, total in (self.bands(rects, ids, n_vis, tiles_y, limit) if n_vis
                                    else [(0, tiles_y, None, 0)]):
            if total:
                values, ranges = self.bin_band(rects, ids, n_vis, (y0, y1), sums, total, tiles_x, sort, times)
            else:
                values, ranges = lz.empty(1, np.int32), lz.zeros(2 * tiles_x * (y1 - y0), np.int32)
            entries += total
            with lz.stage(times, "compositing"):
                lz.launch("compositor/composite", "composite_tiles", (tiles_x * self.tile, (y1 - y0) * self.tile),
                          (self.tile, self.tile), dev["centers"].data if n else tex.data,
                          dev["frames"].data if n else tex.data, dev["radius"].data if n else tex.data,
                          dev["alpha"].data if n else tex.data, dev["spacing"].data if n else tex.data,
                          dev["yarn"].data if n else tex.data, planes[0].data, planes[1].data, colors.data,
                          tex.data, np.int32(tw), np.int32(th),
                          *chords, cam_buf, rects.data, values.data, ranges.data, np.int32(y0), np.int32(tiles_x),
                          *shading_vectors(sh, light), shadow_args[0], shadow_args[1].data, shadow_args[2].data,
                          shadow_args[3], shadow_args[4], grid_args[0].data, grid_args[1], grid_args[2],
                          grid_args[3], grid_args[4], grid_args[5].data, out_rgba.data, out_depth.data,
                          out_cov.data, out_albedo.data, out_shadow.data, defines=defines)
        timings["entries"] = entries

        with lz.stage(times, "download"):
            rgba = lz.read(out_rgba.data, np.float32, 4 * w * h).reshape(h, w, 4)
            depth = lz.read(out_depth.data, np.float32, w * h).reshape(h, w)
            cov = lz.read(out_cov.data, np.float32, w * h).reshape(h, w)
            extra = {}
            if aovs:
                extra["albedo"] = lz.read(out_albedo.data, np.float32, 4 * w * h).reshape(h, w, 4)
                extra["shadow"] = lz.read(out_shadow.data, np.float32, w * h).reshape(h, w)
        if "blocks" in overlay:
            t0 = time.perf_counter()
            rgba = blend_outlines(rgba, self.edge_mask(grid, camera, cam_buf, out_depth))
            timings["overlay"] = time.perf_counter() - t0
        stages = dict.fromkeys(("distances", "sort", "binning", "compositing", "shadows"), 0.0)
        return Image(rgba, depth, cov, timings={**stages, **times.seconds(), **timings}, aovs=extra)

    def shadow_pass(self, dev, n, ends, smap: ShadowMap, chords, sort, limit):
        """The deep opacity map of ``smap``: (z0, layers) device arrays of size^2 (and 4 size^2)."""
        lz = self.lz
        size = smap.size
        cam_buf = lz.constant(camera_vectors(smap.camera))
        rects, keys, planes = self.project(dev, n, ends, cam_buf, margin=0.0)
        ids, _, n_vis = self.compact(rects, keys, n)
        tiles = -(-size // self.tile)
        z0, layers = lz.empty(size * size, np.float32), lz.empty(4 * size * size, np.float32)
        inner = StageTimes()  # the light pass's binning and sort count as shadows, not as the frame's
        for y0, y1, sums, total in (self.bands(rects, ids, n_vis, tiles, limit) if n_vis else [(0, tiles, None, 0)]):
            if total:
                values, ranges = self.bin_band(rects, ids, n_vis, (y0, y1), sums, total, tiles, sort, inner)
            else:
                values, ranges = lz.empty(1, np.int32), lz.zeros(2 * tiles * (y1 - y0), np.int32)
            lz.launch("compositor/composite", "shadow_tiles", (tiles * self.tile, (y1 - y0) * self.tile),
                      (self.tile, self.tile), dev["centers"].data, dev["frames"].data, dev["radius"].data,
                      dev["alpha"].data, dev["spacing"].data, planes[0].data, planes[1].data, *chords,
                      cam_buf, rects.data, values.data, ranges.data, np.int32(y0),
                      np.int32(tiles), np.float32(smap.delta), z0.data, layers.data, defines=self.defines)
        return z0, layers

    def edge_mask(self, grid, camera, cam_buf, depth):
        lz = self.lz
        edges = block_edges(grid)
        w, h = camera.width, camera.height
        mask = lz.zeros(w * h, np.int32)
        if len(edges):
            ends = lz.upload(edges)
            lz.launch("compositor/composite", "draw_edges", len(edges), self.local, ends.data, np.int32(len(edges)),
                      cam_buf, depth.data, np.float32(2 * grid.voxel_size), mask.data, defines=self.defines)
        return lz.read(mask.data, np.int32, w * h).reshape(h, w)


def tile_entry_bound_opencl(slices: Slices, camera: Camera, runtime=None) -> int:
    """The (tile, slice) entries a preview of ``slices`` can need, reduced on the device they live
    on (or ``runtime``'s): ``tile_entry_bound`` of kernels/compositor/project.cl, partial sums per
    work-group added on the host."""
    lz = launcher(runtime if runtime is not None else slices.runtime)
    dev = device_arrays(slices, lz.rt)
    n = len(slices)
    local = 256 if lz.rt.is_gpu else 64
    groups = int(max(1, min(ENTRY_GROUPS, -(-n // (local * 64)))))
    perspective, scale, tiles_x, tiles_y = entry_bound_camera(camera)
    partial = lz.empty(groups, np.float32)
    lz.launch("compositor/project", "tile_entry_bound", groups * local, local, dev["centers"].data,
              dev["radius"].data, np.uint32(n), _float4(*camera.eye), _float4(*camera.basis()[2]),
              np.int32(perspective), np.float32(scale), np.float32(camera.near), np.float32(MIN_TILE),
              np.float32(tiles_x), np.float32(tiles_y), partial.data, cl.LocalMemory(4 * local))
    return int(lz.read(partial.data, np.float32, groups).astype(np.float64).sum())


def _int4(*v):
    return ct.make_int4(*(int(x) for x in (*v, 0, 0, 0)[:4]))


def _float4(*v):
    return ct.make_float4(*(float(x) for x in (*v, 0, 0, 0)[:4]))


def sort_pairs(lz: Launcher, keys, values, sort: str, n: int, key_bits: int | None = None):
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
    hk, hv = lz.read(keys.data, keys.dtype, n), lz.read(values.data, values.dtype, n)
    order = stable_order(hk, key_bits)
    return lz.upload(hk[order]), lz.upload(hv[order])
