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
import pyopencl.array as cla

from ..cl import get_runtime, round_up
from ..resampling import device_arrays
from ..types.grid import GridSpec
from ..types.raster import PassRaster, RasterSettings
from ..types.slices import FIELDS, Slices
from .common import MemoryEstimate, memory_estimate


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
    memory a grid needs there (``limits``: device name, global memory, largest allocation, bytes)."""

    def __init__(self, slices: Slices, settings: RasterSettings, device, upload: bool = False) -> None:
        self.cl, self.round_up = cl, round_up
        self.rt = rt = get_runtime(device)
        self.slices, self.settings = slices, settings
        self.tune = Tuning.of(rt)
        ext = rt.device.extensions.split()
        self.int64_atomics = "cl_khr_int64_base_atomics" in ext and "cl_khr_int64_extended_atomics" in ext
        self.exact_div = bool(rt.device.single_fp_config & cl.device_fp_config.CORRECTLY_ROUNDED_DIVIDE_SQRT)
        self.options = ("-cl-fp32-correctly-rounded-divide-sqrt",) if self.exact_div else ()
        self.defines = {"CLVOX_INT64_ATOMICS": None} if self.int64_atomics else None
        self.limits = (rt.name, int(rt.device.global_mem_size), int(rt.device.max_mem_alloc_size))
        self._dev = None
        self._counts = None
        self.upload = upload  # upload the slices from their host copy (another device has the Slices' cache)
        self.index = 0  # the device's position in devices=

    # -- helpers --------------------------------------------------------------------------------
    def _k(self, program: str, name: str):
        return self.rt.kernel(program, name, self.defines, self.options)

    def _buf(self, nbytes: int, host: np.ndarray | None = None):
        cl = self.cl
        mf = cl.mem_flags
        if host is not None:
            return cl.Buffer(self.rt.context, mf.READ_WRITE | mf.USE_HOST_PTR, hostbuf=host)
        return cl.Buffer(self.rt.context, mf.READ_WRITE, max(4, int(nbytes)))

    def _zeros(self, nbytes: int):
        buf = self._buf(nbytes)
        self.cl.enqueue_fill_buffer(self.rt.queue, buf, np.uint32(0), 0, max(4, int(nbytes)))
        return buf

    def _slice_buffers(self) -> dict:
        if self._dev is None:
            if self.upload:
                dev = {}
                for name in FIELDS:
                    flat = np.ascontiguousarray(self.slices.field(name)).reshape(-1)
                    dev[name] = (cla.to_device(self.rt.queue, flat) if flat.size
                                 else cla.empty(self.rt.queue, 1, flat.dtype))
            else:
                dev = device_arrays(self.slices, self.rt)
            color = np.ascontiguousarray(self.slices.yarn_color, dtype=np.float32).reshape(-1)
            prof = self.slices.profile
            self._dev = dict(dev)
            q = self.rt.queue
            self._dev["yarn_color"] = cla.to_device(q, color if color.size else np.zeros(3, np.float32))
            self._dev["tex_density"] = cla.to_device(q, prof.density.reshape(-1))
            self._dev["tex_albedo"] = cla.to_device(q, prof.albedo.reshape(-1))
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
        cl, q, t = self.cl, self.rt.queue, self.tune
        out = self._buf(8 * (n + 1))
        if n == 0:
            cl.enqueue_fill_buffer(q, out, np.uint64(0), 0, 8)
            return out, 0
        tile = t.scan_local * t.scan_per_item
        n_tiles = -(-n // tile)
        sums = self._buf(8 * n_tiles)
        local = cl.LocalMemory(8 * t.scan_local)
        self._k("voxelizer/occupancy", "scan_tile_sums")(q, (n_tiles * t.scan_local,), (t.scan_local,), values,
                                               np.uint64(n), np.uint32(t.scan_per_item), sums, local)
        self._k("voxelizer/occupancy", "scan_tile_offsets")(q, (t.scan_local,), (t.scan_local,), sums, np.uint32(n_tiles),
                                                  local)
        self._k("voxelizer/occupancy", "scan_tiles")(q, (n_tiles * t.scan_local,), (t.scan_local,), values, np.uint64(n),
                                           np.uint32(t.scan_per_item), sums, out, local)
        total = np.zeros(1, np.uint64)
        cl.enqueue_copy(q, total, out, src_offset=8 * n)
        return out, int(total[0])

    # -- occupancy ------------------------------------------------------------------------------
    def occupancy(self, spec: GridSpec, footprint: bool = False) -> dict:
        """Run the occupancy kernel: flags, per-pass pixel counts (in ``self._counts``), live slices,
        scanned offsets of the flags (the page table); with ``footprint``, each slice's block box
        (n_passes x n x 6 int32) in the buffer ``"footprint"``."""
        cl, q = self.cl, self.rt.queue
        n = len(self.slices)
        n_passes = len(self.settings.pass_axes)
        cx, cy, cz = spec.coarse_shape
        cells = cx * cy * cz
        flags = self._zeros(4 * cells)
        if self._counts is None:
            self._counts = [self._buf(4 * max(1, n)) for _ in range(n_passes)]
        live = self._zeros(4)
        foot = self._buf(6 * 4 * n_passes * max(1, n)) if footprint else None
        if n:
            d = self._slice_buffers()
            pr = PassRaster.of(spec, self.settings.raster_scale)
            axes = list(self.settings.pass_axes) + [0] * (3 - n_passes)
            local = self.tune.local
            self._k("voxelizer/occupancy", "occupancy")(
                q, (self.round_up(n, local),), (local,), d["centers"].data, d["frames"].data, d["radius"].data,
                np.uint32(n), *pr.origin, pr.inv_h, *(np.int32(v) for v in spec.shape), *pr.hi, pr.cull_margin,
                np.int32(spec.block_size.bit_length() - 1), np.int32(cx), np.int32(cy), np.int32(cz), pr.block_w,
                pr.inv_pix, np.int32(self.settings.raster_scale), np.int32(n_passes), *(np.int32(a) for a in axes),
                np.int32(self.settings.dominant), np.int32(self.settings.extrapolates),
                *(self._counts + self._counts[:1] * (3 - n_passes)), flags, live, foot)
        offsets, n_blocks = self.scan(flags, cells)
        n_live = np.zeros(1, np.uint32)
        cl.enqueue_copy(q, n_live, live)
        occ = {"flags": flags, "offsets": offsets, "n_blocks": n_blocks, "cells": cells, "live": int(n_live[0])}
        if footprint:
            occ["footprint"] = foot
        return occ

    def count_blocks(self, spec: GridSpec) -> int:
        return self.occupancy(spec)["n_blocks"]
