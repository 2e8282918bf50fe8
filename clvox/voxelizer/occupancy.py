"""Voxelizer stage 1 on an OpenCL device (kernels/voxelizer/occupancy.cl), shared by the OpenCL
build (:mod:`.opencl`) and the GL build (:mod:`.gl`), so both allocate the same blocks: per slice
and pass the blocks its fragments can land in and its pixel count, the exclusive scan of the
flags (the page table) and the number of blocks to allocate.

Tunables, chosen per device (:class:`Tuning`): work-group sizes (GPU 128 for the rasterizer, 256
for scans and reductions; CPU 64), pixels per rasterizer work-item (GPU 8, CPU 64: the CPU
amortises the per-slice setup over longer runs, the GPU wants many short items), scan items per
work-item (16) and the largest launch (2^24 work-items; bigger passes loop).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pyopencl as cl

from ..cl import launcher
from ..resampling import device_arrays
from ..types.grid import GridSpec
from ..types.raster import PassRaster, RasterSettings
from ..types.slices import FIELDS, Slices
from .common import MemoryEstimate, memory_estimate

F4, I4 = np.float32, np.int32
GRID_PARAMS = np.dtype([("ox", F4), ("oy", F4), ("oz", F4), ("inv_h", F4), ("hx", F4), ("hy", F4), ("hz", F4),
                        ("cull_margin", F4), ("nx", I4), ("ny", I4), ("nz", I4), ("bshift", I4), ("cx", I4),
                        ("cy", I4), ("cz", I4), ("scale", I4), ("block_w", F4), ("inv_pix", F4)])


def grid_params(spec: GridSpec, raster_scale: int) -> np.void:
    """The ``grid_params`` struct of kernels/voxelizer/grid_params.cl for ``spec`` (a numpy
    structured scalar of :data:`GRID_PARAMS`; float32 values of :class:`PassRaster`)."""
    pr = PassRaster.of(spec, raster_scale)
    g = np.zeros((), GRID_PARAMS)
    g["ox"], g["oy"], g["oz"] = pr.origin
    g["hx"], g["hy"], g["hz"] = pr.hi
    g["nx"], g["ny"], g["nz"] = spec.shape
    g["cx"], g["cy"], g["cz"] = spec.coarse_shape
    g["inv_h"], g["cull_margin"], g["block_w"], g["inv_pix"] = pr.inv_h, pr.cull_margin, pr.block_w, pr.inv_pix
    g["bshift"], g["scale"] = spec.block_size.bit_length() - 1, raster_scale
    return g[()]


@dataclass(frozen=True)
class Tuning:
    """Launch parameters of the voxelizer on one device (see the module docstring)."""

    local: int
    scan_local: int
    scan_per_item: int
    pixels_per_item: int
    reduce_local: int
    max_items: int = 1 << 24

    @classmethod
    def of(cls, rt) -> "Tuning":
        cap = int(rt.device.max_work_group_size)
        if rt.is_gpu:
            return cls(min(128, cap), min(256, cap), 16, 8, min(256, cap))
        return cls(min(64, cap), min(64, cap), 16, 64, min(64, cap))


class OccupancyStage:
    """Stage 1 on one device: the slices on the device, the scan, the occupancy kernel and the
    memory a grid needs there (``limits``: device name, global memory, largest allocation, bytes).
    Buffers the memory estimate counts are allocated apart from the pool of :mod:`clvox.cl.launch`
    and released as soon as they are done with."""

    def __init__(self, slices: Slices, settings: RasterSettings, device, upload: bool = False) -> None:
        self.lz = lz = launcher(device)
        self.rt = rt = lz.rt
        self.slices, self.settings = slices, settings
        self.tune = Tuning.of(rt)
        ext = rt.device.extensions.split()
        self.int64_atomics = "cl_khr_int64_base_atomics" in ext and "cl_khr_int64_extended_atomics" in ext
        self.exact_div = bool(rt.device.single_fp_config & cl.device_fp_config.CORRECTLY_ROUNDED_DIVIDE_SQRT)
        self.options = ("-cl-fp32-correctly-rounded-divide-sqrt",) if self.exact_div else ()
        self.defines = {**settings.rule_set.defines(), **({"CLVOX_INT64_ATOMICS": None} if self.int64_atomics else {})}
        self.build = {"defines": self.defines, "options": self.options}  # of every voxelizer kernel
        self.limits = (rt.name, int(rt.device.global_mem_size), int(rt.device.max_mem_alloc_size))
        self._dev = None
        self.counts = None  # per pass, the pixel count of every slice (device uint32), set by occupancy()
        self.upload = upload  # upload the slices from their host copy (another device has the Slices' cache)
        self.index = 0  # the device's position in devices=

    def zeros(self, nbytes: int):
        """A zeroed buffer of its own (not pooled: the memory estimate counts it) of max(nbytes, 4) bytes."""
        buf = self.lz.buffer(nbytes, pooled=False)
        self.lz.fill(buf, np.uint32(0), max(4, int(nbytes)))
        return buf

    def slice_buffers(self) -> dict:
        """The slices' fields, the yarn colours and the profile textures on the device."""
        if self._dev is None:
            lz = self.lz
            if self.upload:
                dev = {name: lz.upload(self.slices.field(name), pooled=False) for name in FIELDS}
            else:
                dev = device_arrays(self.slices, self.rt)
            color = np.ascontiguousarray(self.slices.yarn_color, dtype=np.float32)
            prof = self.slices.profile
            self._dev = dict(dev)
            self._dev["yarn_color"] = lz.upload(color if color.size else np.zeros(3, np.float32), pooled=False)
            self._dev["tex_density"] = lz.upload(prof.density, pooled=False)
            self._dev["tex_albedo"] = lz.upload(prof.albedo, pooled=False)
        return self._dev

    def memory(self, spec: GridSpec, n_blocks: int) -> MemoryEstimate:
        return memory_estimate(spec, n_blocks, len(self.slices), self.settings, self.slices.profile.shape,
                               len(self.slices.yarn_color))

    def within(self, est: MemoryEstimate, budget: int) -> bool:
        _, global_mem, max_alloc = self.limits
        return est.total <= budget and est.total <= global_mem and est.largest[1] <= max_alloc

    # -- scan -----------------------------------------------------------------------------------
    def scan(self, values, n: int):
        """Exclusive prefix sums (ulong buffer of n + 1) of n uint values in ``values``, and the total."""
        lz, t = self.lz, self.tune
        out = lz.buffer(8 * (n + 1), pooled=False)
        if n == 0:
            lz.fill(out, np.uint64(0), 8)
            return out, 0
        tile = t.scan_local * t.scan_per_item
        n_tiles = -(-n // tile)
        sums = lz.buffer(8 * n_tiles)
        local = cl.LocalMemory(8 * t.scan_local)
        lz.launch("voxelizer/occupancy", "scan_tile_sums", n_tiles * t.scan_local, t.scan_local, values, np.uint64(n),
                  np.uint32(t.scan_per_item), sums, local, **self.build)
        lz.launch("voxelizer/occupancy", "scan_tile_offsets", t.scan_local, t.scan_local, sums, np.uint32(n_tiles),
                  local, **self.build)
        lz.launch("voxelizer/occupancy", "scan_tiles", n_tiles * t.scan_local, t.scan_local, values, np.uint64(n),
                  np.uint32(t.scan_per_item), sums, out, local, **self.build)
        return out, int(lz.read(out, np.uint64, 1, offset=n)[0])

    # -- occupancy ------------------------------------------------------------------------------
    def occupancy(self, spec: GridSpec, footprint: bool = False) -> dict:
        """Run the occupancy kernel: flags, per-pass pixel counts (in ``self.counts``), live slices,
        scanned offsets of the flags (the page table); with ``footprint``, each slice's block box
        (n_passes x n x 6 int32) in the buffer ``"footprint"``."""
        n = len(self.slices)
        n_passes = len(self.settings.pass_axes)
        cx, cy, cz = spec.coarse_shape
        cells = cx * cy * cz
        flags = self.zeros(4 * cells)
        if self.counts is None:
            self.counts = [self.lz.buffer(4 * max(1, n), pooled=False) for _ in range(n_passes)]
        live = self.zeros(4)
        foot = self.lz.buffer(6 * 4 * n_passes * max(1, n), pooled=False) if footprint else None
        if n:
            d = self.slice_buffers()
            axes = list(self.settings.pass_axes) + [0] * (3 - n_passes)
            self.lz.launch("voxelizer/occupancy", "occupancy", n, self.tune.local, d["centers"].data,
                           d["frames"].data, d["radius"].data, np.uint32(n),
                           grid_params(spec, self.settings.raster_scale), np.int32(n_passes),
                           *(np.int32(a) for a in axes), np.int32(self.settings.dominant),
                           np.int32(self.settings.extrapolates), *(self.counts + self.counts[:1] * (3 - n_passes)),
                           flags, live, foot, **self.build)
        offsets, n_blocks = self.scan(flags, cells)
        n_live = int(self.lz.read(live, np.uint32, 1)[0])
        live.release()
        occ = {"flags": flags, "offsets": offsets, "n_blocks": n_blocks, "cells": cells, "live": n_live}
        if footprint:
            occ["footprint"] = foot
        return occ

    def pixel_counts(self) -> np.ndarray:
        """(n_passes, N) uint32: each pass's pixel count of every slice, from the last :meth:`occupancy`."""
        n = len(self.slices)
        counts = np.zeros((len(self.settings.pass_axes), n), np.uint32)
        if n:
            for c, buf in zip(counts, self.counts):
                self.lz.copy(c, buf)
        return counts

    def count_blocks(self, spec: GridSpec, keep: bool = False) -> int:
        """The blocks the occupancy of ``spec`` allocates; with ``keep`` its device buffers stay in
        ``slices.memo`` for :meth:`kept_occupancy` (a later run on these slices and this device)."""
        occ = self.occupancy(spec)
        if keep:
            release_kept(self.slices, self.rt, spec)
            self.slices.memo[self._memo_key(spec)] = {**occ, "counts": self.counts, "runtime": self.rt}
            self.counts = None  # the kept buffers are the memo's; the next occupancy makes new ones
        else:
            occ["flags"].release()
            occ["offsets"].release()
        return occ["n_blocks"]

    def kept_occupancy(self, spec: GridSpec) -> dict | None:
        """The occupancy of ``spec`` that :meth:`count_blocks` kept for these slices, settings and
        device (taken out of ``slices.memo``; its pixel counts become ``self.counts``), or None."""
        key = self._memo_key(spec)
        occ = self.slices.memo.get(key)
        if occ is None or occ["runtime"] is not self.rt:
            return None
        del self.slices.memo[key]
        for buf in self.counts or ():
            buf.release()
        self.counts = occ.pop("counts")
        return occ

    def _memo_key(self, spec: GridSpec) -> tuple:
        return ("occupancy", id(self.rt), spec, self.settings)  # the record holds the runtime itself


def release_kept(slices: Slices, runtime=None, spec: GridSpec | None = None, keep: GridSpec | None = None) -> None:
    """Drop the occupancies kept in ``slices.memo`` (on ``runtime``, of grid ``spec``, where given),
    except that of grid ``keep``, releasing their device buffers."""
    for key in [k for k in slices.memo if k[0] == "occupancy"]:
        _, _, s, _ = key
        if (runtime is None or slices.memo[key]["runtime"] is runtime) and (spec is None or s == spec) and s != keep:
            occ = slices.memo.pop(key)
            for buf in [occ["flags"], occ["offsets"], *occ["counts"]]:
                buf.release()
